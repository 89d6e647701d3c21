"""Joint trajectory of a planned TCP path: IK on one branch, then timing within the speed limits.

The path keeps the DMP's timing, i.e. the demonstrated speed profile. Only where some joint
would exceed its speed limit is the path slowed down, locally, by the least factor that brings
every joint within ``speed_fraction`` of its limit, the factor easing in and out at
``SCALE_RATE_PER_S`` (the original slowed every replan ×3 regardless, bug 11). Elsewhere, and
in particular at the start, the timing is the DMP's own: a plan that continues a moving arm
keeps its velocity there. A factor above ``max_time_scale`` means a jump (a branch flip or a
near-singular stretch), which is reported rather than crawled through.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common import kinematics
from services.common.robot_model import RobotModel


@dataclass(frozen=True)
class JointPath:
    """Joint trajectory of a TCP path.

    Attributes
    ----------
    times_s : (N,) s from 0: the path's times, slowed where a joint would be too fast.
    positions : (N, 6) rad; NaN rows where unreachable.
    time_scale : ≥ 1, the largest local slow-down applied.
    ok : every point reachable and every step within the speed limits.
    unreachable_indices : (K,) int.
    message : "" when ok, else what failed, with indices.
    """

    times_s: np.ndarray
    positions: np.ndarray
    time_scale: float
    ok: bool
    unreachable_indices: np.ndarray
    message: str


#: How fast the local slow-down may change, per second of path time (from ×1 to ×1.5 over
#: 0.25 s): a joint's speed then changes by at most about twice its speed per second.
SCALE_RATE_PER_S = 2.0


def step_scales(model: RobotModel, times_s: np.ndarray, positions: np.ndarray, start_q: np.ndarray,
                speed_fraction: float = 1.0) -> np.ndarray:
    """How many times slower each step must run to keep every joint within speed_fraction of
    its limit.

    Parameters
    ----------
    times_s : (N,) s; positions : (N, 6) rad, finite; start_q : (6,) rad, the point before
        positions[0], reached over the first interval.

    Returns
    -------
    (N,) ≥ 0: step i runs from point i − 1 (start_q for i = 0) to point i.
    """
    dt = np.diff(times_s, prepend=times_s[0] - (times_s[1] - times_s[0]))
    steps = np.abs(np.diff(positions, axis=0, prepend=start_q[None]))
    return (steps / (model.velocity_limit_rad_s * speed_fraction)).max(axis=1) / dt


def slowed_times(times_s: np.ndarray, scales: np.ndarray, rate_per_s: float = SCALE_RATE_PER_S) -> np.ndarray:
    """The path's times with each step stretched by the least factor ≥ max(1, scales) that
    changes by at most ``rate_per_s`` per second: (N,) s, from times_s[0].

    The factor is the upper envelope of cones of slope ``rate_per_s`` over every step's need, so
    it is 1 wherever no need is near and the speed profile eases into and out of a slow stretch.
    """
    # A hair more than the need, so that rounding never leaves a binding step a few ulp above
    # the limit (the bridge refuses a step above it).
    need = np.maximum(scales * (1.0 + 1e-9), 1.0)
    t = np.asarray(times_s, dtype=float)
    if not np.any(need > 1.0):      # nothing to slow down: the factor is 1 everywhere
        return t.copy()
    ahead = np.maximum.accumulate(need + rate_per_s * t) - rate_per_s * t
    behind = np.maximum.accumulate((need - rate_per_s * t)[::-1])[::-1] + rate_per_s * t
    factor = np.maximum(ahead, behind)
    return t[0] + np.concatenate([[0.0], np.cumsum(np.diff(t) * factor[1:])])


def limited_times(model: RobotModel, times_s: np.ndarray, positions: np.ndarray, start_q: np.ndarray,
                  speed_fraction: float = 1.0) -> tuple[np.ndarray, float, int]:
    """The path's times slowed where a joint would be too fast (:func:`step_scales`,
    :func:`slowed_times`), the largest slow-down a step needs and that step's index."""
    scales = step_scales(model, times_s, positions, start_q, speed_fraction)
    worst = int(np.argmax(scales))
    return slowed_times(times_s, scales), float(scales[worst]), worst


def joint_path(model: RobotModel, times_s: np.ndarray, poses: np.ndarray, start_q: np.ndarray,
               speed_fraction: float = 1.0, max_time_scale: float = 4.0) -> JointPath:
    """IK of a TCP path from the measured joints, timed within the joint speed limits.

    Parameters
    ----------
    model : RobotModel
    times_s : (N,) s, increasing, N ≥ 2.
    poses : (N, 7) TCP poses in base_link.
    start_q : (6,) rad, the measured joints.
    speed_fraction : fraction of each joint's speed limit allowed (0, 1].
    max_time_scale : largest slow-down accepted.
    """
    if not 0.0 < speed_fraction <= 1.0:
        raise ValueError(f"speed_fraction must lie in (0, 1], got {speed_fraction}")
    if not max_time_scale >= 1.0:
        raise ValueError(f"max_time_scale must be >= 1, got {max_time_scale}")
    times_s = np.asarray(times_s, dtype=float)
    ik = kinematics.path_ik(model, times_s, poses, start_q)
    if len(ik.unreachable_indices):
        return JointPath(times_s, ik.positions, 1.0, False, ik.unreachable_indices,
                         ik.message)
    times, scale, worst = limited_times(model, times_s, ik.positions, np.asarray(start_q, float), speed_fraction)
    if scale > max_time_scale:
        return JointPath(times_s, ik.positions, 1.0, False, np.zeros(0, dtype=int),
                         f"joint step {worst} needs the path slowed ×{scale:.1f} to stay within "
                         f"{speed_fraction:.0%} of the joint speed limits (at most ×{max_time_scale:g} "
                         "accepted): a jump in the IK branch")
    return JointPath(times, ik.positions, max(scale, 1.0), True, np.zeros(0, dtype=int), "")
