"""One motion model for the bridge, the simulator and the monitor: how the arm walks a trajectory.

The bridge's follower (services/bridge/follower.py, which the simulator runs too: sim/ drives
the bridge's ``run_bridge``) and the monitor's splice prediction (services/monitor/executive.py)
both use this module, so what the monitor predicts is what the bridge does.

Three parts:

- :class:`Path`: a validated trajectory as a C2 cubic spline in its own time ``s`` (seconds of
  trajectory time, not-a-knot ends): position, velocity and acceleration along it are
  continuous, and it passes through every point of the trajectory.
- :class:`RateWalker`: the walk along the path. The follower's state on the path is
  ``(s, rate, rate_accel)``: where it is, ``ds/dt`` (1 at nominal speed, 0 at rest) and
  ``d²s/dt²``. Every control period a one-degree-of-freedom **ruckig** step moves it, jerk-limited:
  heading for the end of the path at ``target_rate`` (executing, resuming: it ramps up, cruises,
  and brakes to rest at the last point), or for rate 0 (a stop: it brakes and holds where it
  comes to rest, on the path). Where the path is too fast or too curved for the robot's limits
  at rate 1 (a recorded demonstration's jolts), the rate is capped there
  (:meth:`Path.rate_cap`): the walk slows down along the path instead of leaving it. Its limits come from the joints: since a joint's velocity is
  ``dq/ds · rate``, bounding ``d²s/dt²`` by ``a_j / |dq_j/ds|`` (and the rate's jerk by
  ``j_j / |dq_j/ds|``) bounds every joint's share from the ramp by ``a_j`` (``j_j``), with
  ``|dq/ds|`` the largest over the segment at ``s`` and the next one. :func:`coast` is that walk
  without a follower: the monitor's prediction of where a stopping arm will be.
- :class:`JointFilter`: the online filter that makes every setpoint respect the robot's velocity,
  acceleration and jerk limits (:class:`services.common.robot_limits.JointLimits`): per joint,
  a **ruckig** step from the last setpoint's (position, velocity, acceleration) towards the
  walk's state ``lookahead_s`` ahead on the path (position, ``dq/ds · rate``,
  ``d²q/ds² · rate² + dq/ds · rate_accel``, the ramp's own prediction,
  :meth:`RateWalker.predict`), reaching it then when the limits allow, as close as they allow
  otherwise. The setpoints are therefore continuous in position, velocity and acceleration
  whatever the path does (a splice onto another path, a stop, a resume), within the velocity
  and acceleration limits, and their jerk is bounded by the jerk limit.

The arm stays on the checked path because the reference is always a point of the path (a stop
is a walk along it, never a straight-line brake); where the filter cannot follow the reference
exactly (a trajectory faster than the limits, a velocity step at a splice), its distance from
the path is the tracking error, which the follower bounds each tick (``tracking_tolerance_rad``)
with a safety stop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, RuckigError, Trajectory
from scipy.interpolate import CubicSpline

#: Path speeds (rad per second of trajectory time) below this count as a path at rest.
_REST_PATH_SPEED_RAD_S = 1e-9
#: Largest rate acceleration (1/s²) and jerk (1/s³) where the path rests (no joint moves).
_MAX_RATE_ACCEL_1_S2 = 100.0
_MAX_RATE_JERK_1_S3 = 1e4
_OK = (Result.Working, Result.Finished)
#: Limits a retried ruckig calculation uses, as a share of the real ones (:func:`_calculate`).
_RETRY_SHARE = 1.0 - 1e-6
#: Share of a joint's acceleration limit the path's own curvature may take at the capped rate
#: (the rest is the ramps' and the filter's).
CURVATURE_SHARE = 0.5
#: Share of a joint's jerk limit the path's own jerk may take at the capped rate, that jerk taken
#: over ``JERK_WINDOW_S`` of trajectory time (as the setpoint filter's lookahead smooths it).
JERK_SHARE = 0.5
JERK_WINDOW_S = 0.05
#: How far ahead (trajectory time, s) a rate cap of the path acts: the walk brakes to it in time.
RATE_CAP_WINDOW_S = 0.3
#: Joint velocity (rad/s) and acceleration (rad/s²) below which the filtered arm is at rest.
_REST_RAD_S = 1e-9
_REST_RAD_S2 = 1e-7


@dataclass(frozen=True)
class MotionConfig:
    """Timing and the ramps of the walk along a path.

    Attributes
    ----------
    control_period_s : float
        One setpoint per period (0.008 s: the UR's 125 Hz).
    stop_decel_rad_s2 : float
        Largest joint deceleration a stop (pause, safety stop, the end of the path) adds to the
        walk. At 5 rad/s² a joint at 1 rad/s stops within about 0.25 s (with the jerk ramp) and
        0.13 rad. The setpoint filter, reaching the braking walk ``lookahead_s`` ahead, brakes
        harder for a few ticks: up to about 1.5 × this (measured over stops at every tick of a
        cosine move), within the robot's acceleration limit.
    resume_accel_rad_s2 : float
        Largest joint acceleration the ramp back to speed adds (resume, start).
    ramp_jerk_rad_s3 : float
        Largest joint jerk the ramps add (50 rad/s³: an eighth of the UR3's default 400 rad/s³ jerk limit).
    tracking_tolerance_rad : float
        Largest distance of a setpoint from the path, per joint, before the follower stops
        (the trajectory's start may lie ``start_tolerance_rad`` (0.01) from the arm); the bridge
        gives the follower a per-joint tolerance instead (BridgeConfig.tracking_tolerance_m).
    lookahead_s : float
        How far ahead on the walk the joint filter takes its reference (0.1 s, servoJ's
        default lookahead): long enough to smooth a recorded demonstration's noise.
    """

    control_period_s: float = 0.008
    stop_decel_rad_s2: float = 5.0
    resume_accel_rad_s2: float = 2.0
    ramp_jerk_rad_s3: float = 50.0
    tracking_tolerance_rad: float = 0.03
    lookahead_s: float = 0.1

    def __post_init__(self):
        for name in ("control_period_s", "stop_decel_rad_s2", "resume_accel_rad_s2", "ramp_jerk_rad_s3",
                     "tracking_tolerance_rad", "lookahead_s"):
            value = getattr(self, name)
            if not 0.0 < value < float("inf"):
                raise ValueError(f"{name}: expected a finite number > 0, got {value}")


def _calculate(otg: Ruckig, inp: InputParameter, out: Trajectory) -> Result:
    """``otg.calculate``, once more with limits a millionth tighter when ruckig fails on an edge
    case (it does, for example, on a rest-to-rest move whose time-optimal profile just reaches
    the acceleration limit); the result (an error result when both fail)."""
    try:
        result = otg.calculate(inp, out)
    except RuckigError:
        result = Result.Error
    if result in _OK:
        return result
    jerk, accel, decel = inp.max_jerk, inp.max_acceleration, inp.min_acceleration
    inp.max_jerk = [v * _RETRY_SHARE for v in jerk]
    inp.max_acceleration = [v * _RETRY_SHARE for v in accel]
    if decel is not None:
        inp.min_acceleration = [v * _RETRY_SHARE for v in decel]
    try:
        result = otg.calculate(inp, out)
    except RuckigError:
        result = Result.Error
    finally:
        inp.max_jerk, inp.max_acceleration = jerk, accel
        if decel is not None:
            inp.min_acceleration = decel
    return result


class Path:
    """A trajectory as a C2 cubic spline through its points, in its own time.

    Parameters
    ----------
    times_s : (N,) s, from 0, strictly increasing (a validated trajectory's).
    positions_rad : (N, 6) rad.
    limits : services.common.robot_limits.JointLimits
        The robot's: where following the path at rate 1 would need more than
        ``CURVATURE_SHARE`` of a joint's acceleration limit (``|d²q/ds²| · rate²``) or more
        than its velocity limit, the walk's rate is capped (:meth:`rate_cap`), from
        ``RATE_CAP_WINDOW_S`` of trajectory time before on, so that it slows down in time.
    """

    def __init__(self, times_s: np.ndarray, positions_rad: np.ndarray, limits):
        times_s = np.asarray(times_s, dtype=float)
        positions_rad = np.asarray(positions_rad, dtype=float)
        if times_s.ndim != 1 or len(times_s) == 0 or positions_rad.shape != (len(times_s), 6):
            raise ValueError(f"a path needs times (N,) and positions (N, 6), got {list(times_s.shape)} and "
                             f"{list(positions_rad.shape)}")
        self.times_s = times_s
        self.positions_rad = positions_rad
        self.duration_s = float(times_s[-1])
        if len(times_s) == 1:
            self._knots = np.array([0.0, 1.0])
            self._coeffs = np.zeros((4, 1, 6))
            self._coeffs[3, 0] = positions_rad[0]
        else:
            spline = CubicSpline(times_s, positions_rad, axis=0, bc_type="not-a-knot")
            self._knots = np.asarray(spline.x, dtype=float)
            self._coeffs = np.ascontiguousarray(spline.c)  # (4, N-1, 6), highest power first
        segment_speed = self._segment_speed_bounds()
        # The bound over a segment and the next one (a control period may cross a knot).
        self._speed_bound = np.maximum(segment_speed, np.vstack([segment_speed[1:], segment_speed[-1:]]))
        c3, c2 = self._coeffs[0], self._coeffs[1]
        segment_accel = np.maximum(np.abs(2 * c2), np.abs(6 * c3 * np.diff(self._knots)[:, None] + 2 * c2))
        # The jerk as the setpoint filter sees it: the change of d²q/ds² over its lookahead.
        knot_accel = np.vstack([2 * c2, 6 * c3[-1:] * np.diff(self._knots)[-1:, None] + 2 * c2[-1:]])
        later = np.column_stack([np.interp(self._knots[:-1] + JERK_WINDOW_S, self._knots, knot_accel[:, j]) for j in range(6)])
        segment_jerk = np.abs(later - knot_accel[:-1]) / JERK_WINDOW_S
        with np.errstate(divide="ignore"):
            cap = np.minimum(np.minimum(np.sqrt(CURVATURE_SHARE * np.asarray(limits.acceleration_rad_s2) / segment_accel),
                                        np.cbrt(JERK_SHARE * np.asarray(limits.jerk_rad_s3) / segment_jerk)),
                             np.asarray(limits.velocity_rad_s) / segment_speed).min(axis=1)
        self._rate_cap = _window_min(np.minimum(cap, 1.0), self._knots, RATE_CAP_WINDOW_S)

    def _segment_speed_bounds(self) -> np.ndarray:
        """(N-1, 6) the largest |dq/ds| over each segment (exact for a cubic)."""
        c3, c2, c1 = self._coeffs[0], self._coeffs[1], self._coeffs[2]
        h = np.diff(self._knots)[:, None]
        start, end = np.abs(c1), np.abs((3 * c3 * h + 2 * c2) * h + c1)
        with np.errstate(divide="ignore", invalid="ignore"):
            vertex = np.where(c3 != 0.0, -c2 / (3 * c3), -1.0)
        inside = (vertex > 0.0) & (vertex < h)
        t = np.where(inside, vertex, 0.0)
        peak = np.where(inside, np.abs((3 * c3 * t + 2 * c2) * t + c1), 0.0)
        return np.maximum(np.maximum(start, end), peak)

    def _segment(self, s: float) -> int:
        k = int(np.searchsorted(self._knots, s, side="right")) - 1
        return min(max(k, 0), len(self._knots) - 2)

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The path at trajectory time ``s`` (clamped to the path).

        Returns
        -------
        q_rad : (6,) rad; dq_ds : (6,) rad/s; d2q_ds2 : (6,) rad/s² (per second of trajectory
        time: the joint velocity and acceleration at rate 1).
        """
        s = min(max(float(s), 0.0), self.duration_s)
        k = self._segment(s)
        t = s - self._knots[k]
        c3, c2, c1, c0 = self._coeffs[:, k]
        return ((c3 * t + c2) * t + c1) * t + c0, (3 * c3 * t + 2 * c2) * t + c1, 6 * c3 * t + 2 * c2

    def positions_at(self, s: np.ndarray) -> np.ndarray:
        """(M, 6) rad, the path's positions at the (M,) trajectory times ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self._knots, s, side="right") - 1, 0, len(self._knots) - 2)
        t = (s - self._knots[k])[:, None]
        c3, c2, c1, c0 = (self._coeffs[i, k] for i in range(4))
        return ((c3 * t + c2) * t + c1) * t + c0

    def distance_rad(self, q_rad: np.ndarray, s: float, window_s: float, samples: int = 17) -> np.ndarray:
        """(6,) rad, per joint, how far ``q_rad`` is from the path point nearest to it (largest
        joint difference) among ``samples`` points of ``[s - window_s, s + window_s]``: the
        distance from the path near ``s``, whether the arm lags or leads along it."""
        points = self.positions_at(s + np.linspace(-window_s, window_s, samples))
        q_rad = np.asarray(q_rad, dtype=float)
        best = int(np.argmin(np.abs(points - q_rad).max(axis=1)))
        # Between the samples: the nearest point of the chords next to the nearest sample.
        candidates = [points[best]]
        for a, b in ((points[max(best - 1, 0)], points[best]), (points[best], points[min(best + 1, samples - 1)])):
            chord = b - a
            length_sq = float(chord @ chord)
            if length_sq > 0.0:
                candidates.append(a + float(np.clip((q_rad - a) @ chord / length_sq, 0.0, 1.0)) * chord)
        off = np.abs(np.array(candidates) - q_rad)
        return off[int(np.argmin(off.max(axis=1)))]

    def speed_bound(self, s: float) -> np.ndarray:
        """(6,) rad/s, the largest |dq/ds| over the segment at ``s`` and the next one."""
        return self._speed_bound[self._segment(s)]

    def rate_cap(self, s: float) -> float:
        """The highest rate in (0, 1] the path allows from ``s`` over the next
        ``RATE_CAP_WINDOW_S`` of trajectory time (1 for a path within the limits)."""
        return float(self._rate_cap[self._segment(s)])


def _window_min(values: np.ndarray, knots: np.ndarray, window_s: float) -> np.ndarray:
    """(M,) for each segment k, the minimum of ``values`` over the segments starting before
    ``knots[k] + window_s`` (a sparse table over power-of-two spans)."""
    m = len(values)
    last = np.maximum(np.searchsorted(knots[:m], knots[:m] + window_s, side="left") - 1, np.arange(m))
    spans = [values]
    while (1 << len(spans)) <= int(np.max(last - np.arange(m))) + 1:
        prev, step = spans[-1], 1 << (len(spans) - 1)
        spans.append(np.minimum(prev, np.concatenate([prev[step:], prev[-1:].repeat(step)])))
    start = np.arange(m)
    length = last - start + 1
    level = np.floor(np.log2(length)).astype(int)
    out = np.empty(m)
    for lv in np.unique(level):
        rows = level == lv
        table = spans[lv]
        out[rows] = np.minimum(table[start[rows]], table[last[rows] - (1 << lv) + 1])
    return out


class RateWalker:
    """The jerk-limited walk of ``(s, rate, rate_accel)`` along a :class:`Path` (module docstring).

    Deterministic: the same state, path and config give the same step (the bridge and the
    monitor's prediction agree exactly).
    """

    def __init__(self, config: MotionConfig):
        self.config = config
        self._otg = Ruckig(1)
        self._input = InputParameter(1)
        self._output = Trajectory(1)
        self._from = (0.0, 0.0, 0.0)  # (s, the path's end, target rate) of the last step
        self._resting = True

    def step(self, path: Path, s: float, rate: float, rate_accel: float, target_rate: float) -> tuple[float, float, float]:
        """One control period: the new ``(s, rate, rate_accel)``.

        ``target_rate`` > 0: head for the path's end, at most at that rate, and come to rest
        there; 0: come to rest as soon as the limits allow. ``s`` never goes back nor past the end.
        """
        cfg = self.config
        self._from = (s, path.duration_s, target_rate)
        self._resting = rate == 0.0 and rate_accel == 0.0 and (target_rate == 0.0 or s >= path.duration_s)
        if self._resting:
            return s, 0.0, 0.0
        speed = path.speed_bound(s)
        moving = speed > _REST_PATH_SPEED_RAD_S
        if np.any(moving):
            inverse = 1.0 / speed[moving]
            up = min(cfg.resume_accel_rad_s2 * float(inverse.min()), _MAX_RATE_ACCEL_1_S2)
            down = min(cfg.stop_decel_rad_s2 * float(inverse.min()), _MAX_RATE_ACCEL_1_S2)
            jerk = min(cfg.ramp_jerk_rad_s3 * float(inverse.min()), _MAX_RATE_JERK_1_S3)
        else:
            up = down = _MAX_RATE_ACCEL_1_S2
            jerk = _MAX_RATE_JERK_1_S3
        inp = self._input
        inp.current_position = [s]
        inp.current_velocity = [rate]
        inp.current_acceleration = [rate_accel]
        inp.max_acceleration = [up]
        inp.min_acceleration = [-down]
        inp.max_jerk = [jerk]
        inp.target_acceleration = [0.0]
        inp.target_velocity = [0.0]
        if target_rate > 0.0:
            inp.control_interface = ControlInterface.Position
            inp.target_position = [path.duration_s]
            inp.max_velocity = [min(float(target_rate), path.rate_cap(s))]
        else:
            inp.control_interface = ControlInterface.Velocity
            inp.max_velocity = [max(rate, 1.0)]
        result = _calculate(self._otg, inp, self._output)
        if result not in _OK:
            raise ValueError(f"the rate ramp failed ({result.name}) at s = {s:.4f} s, rate {rate:.4f}, "
                             f"rate acceleration {rate_accel:.4f}")
        return self._sample(cfg.control_period_s)

    def predict(self, ahead_s: float) -> tuple[float, float, float]:
        """``(s, rate, rate_accel)`` ``ahead_s`` after the state the last :meth:`step` returned,
        along the same ramp (the limits as they were there)."""
        s, _, _ = self._from
        if self._resting:
            return s, 0.0, 0.0
        return self._sample(self.config.control_period_s + ahead_s)

    def _sample(self, time_s: float) -> tuple[float, float, float]:
        s, end_s, target_rate = self._from
        new_s, new_rate, new_accel = (float(v[0]) for v in self._output.at_time(time_s))
        if self._output.duration <= time_s:  # the ramp has ended by then: exactly
            new_rate = new_accel = 0.0
            if target_rate > 0.0:
                new_s = end_s
        if new_rate <= 0.0:  # at rest by then: never walk backwards
            new_rate, new_accel = 0.0, (max(new_accel, 0.0) if target_rate > 0.0 and new_s < end_s else 0.0)
        return min(max(new_s, s), end_s), new_rate, new_accel


def coast(path: Path, s: float, rate: float, rate_accel: float, target_rate: float, config: MotionConfig,
          duration_s: float) -> tuple[float, float, float]:
    """Where a follower at ``(s, rate, rate_accel)`` heading for ``target_rate`` is after ``duration_s``.

    Parameters
    ----------
    path : Path
        The trajectory being followed.
    s : float
        Trajectory time now, s.
    rate, rate_accel : float
        ds/dt (1 nominal) and d²s/dt² (1/s) now.
    target_rate : float
        The rate it heads for (0 when stopping; see :meth:`RateWalker.step`).
    config : MotionConfig
        The follower's period and ramps (the bridge's).
    duration_s : float
        How far ahead, s (whole control periods, rounded up); ``inf``: until the follower
        comes to rest or reaches the end.

    Returns
    -------
    (s, rate, rate_accel) after ``duration_s``.
    """
    walker = RateWalker(config)
    remaining_s = duration_s - 1e-9 * config.control_period_s
    while remaining_s > 0.0 and not (rate == 0.0 and rate_accel == 0.0 and (target_rate == 0.0 or s >= path.duration_s)):
        s, rate, rate_accel = walker.step(path, s, rate, rate_accel, target_rate)
        remaining_s -= config.control_period_s
    return s, rate, rate_accel


class JointFilter:
    """The online filter of the setpoints: every step within the joint limits (module docstring).

    Each joint is one ruckig degree of freedom heading for the reference state ``lookahead_s``
    ahead (as a servoJ lookahead does): reaching it in exactly that time when the limits allow
    (then the setpoints follow a smooth path within a few mrad of the trajectory's), as
    close as they allow otherwise. Joints are filtered independently: a joint the limits slow
    does not drag the others off the path.

    Parameters
    ----------
    limits : services.common.robot_limits.JointLimits
        Velocity, acceleration and jerk limits per joint (position limits are the validation's).
    control_period_s : float
    lookahead_s : float
        How far ahead of the setpoint the reference is taken, s.
    """

    def __init__(self, limits, control_period_s: float, lookahead_s: float):
        self.velocity_limit_rad_s = np.asarray(limits.velocity_rad_s, dtype=float)
        self.acceleration_limit_rad_s2 = np.asarray(limits.acceleration_rad_s2, dtype=float)
        self.control_period_s = float(control_period_s)
        self.lookahead_s = float(lookahead_s)
        self._joints = []
        for j in range(6):
            inp = InputParameter(1)
            inp.max_velocity = [float(self.velocity_limit_rad_s[j])]
            inp.max_acceleration = [float(self.acceleration_limit_rad_s2[j])]
            inp.max_jerk = [float(limits.jerk_rad_s3[j])]
            inp.minimum_duration = self.lookahead_s  # reach the reference when it is there
            self._joints.append((Ruckig(1), inp, Trajectory(1)))
        self.position_rad: np.ndarray | None = None
        self.velocity_rad_s = np.zeros(6)
        self.acceleration_rad_s2 = np.zeros(6)
        self._held: tuple[np.ndarray, float] | None = None  # (a reference at rest, time along the ramps to it)

    def reset(self, q_rad: np.ndarray | None) -> None:
        """At rest at ``q_rad`` (None: no state, the next :meth:`reset` must give one)."""
        self.position_rad = None if q_rad is None else np.array(q_rad, dtype=float)
        self.velocity_rad_s = np.zeros(6)
        self.acceleration_rad_s2 = np.zeros(6)
        self._held = None

    @property
    def at_rest(self) -> bool:
        return not (np.any(self.velocity_rad_s) or np.any(self.acceleration_rad_s2))

    def step(self, q_rad: np.ndarray, qd_rad_s: np.ndarray, qdd_rad_s2: np.ndarray) -> np.ndarray:
        """The next setpoint (6,) rad, heading for the reference state ``lookahead_s`` ahead
        (position, velocity, acceleration; beyond the velocity or acceleration limits it is
        clipped to them)."""
        qd_rad_s = np.clip(qd_rad_s, -self.velocity_limit_rad_s, self.velocity_limit_rad_s)
        qdd_rad_s2 = np.clip(qdd_rad_s2, -self.acceleration_limit_rad_s2, self.acceleration_limit_rad_s2)
        target = np.concatenate([np.asarray(q_rad, dtype=float), qd_rad_s, qdd_rad_s2])
        new = np.empty((3, 6))
        if self._held is not None and np.array_equal(target, self._held[0]) and not np.any(target[6:]):
            # A reference at rest: carry on along the ramps already planned towards it, so
            # that the arm arrives (re-planning every period would only approach it).
            self._held = (target, self._held[1] + self.control_period_s)
            for j, (_, _, out) in enumerate(self._joints):
                (new[0, j],), (new[1, j],), (new[2, j],) = out.at_time(self._held[1])
            return self._take(new)
        self._held = (target, self.control_period_s)
        p, v, a = self.position_rad, self.velocity_rad_s, self.acceleration_rad_s2
        for j, (otg, inp, out) in enumerate(self._joints):
            inp.current_position = [p[j]]
            inp.current_velocity = [v[j]]
            inp.current_acceleration = [a[j]]
            inp.target_position = [float(q_rad[j])]
            inp.target_velocity = [float(qd_rad_s[j])]
            inp.target_acceleration = [float(qdd_rad_s2[j])]
            result = _calculate(otg, inp, out)
            if result not in _OK:
                raise ValueError(f"the setpoint filter failed ({result.name}) for joint {j} from {p[j]:.6f} rad, "
                                 f"{v[j]:.6f} rad/s, {a[j]:.6f} rad/s² towards {float(q_rad[j]):.6f} rad")
            (new[0, j],), (new[1, j],), (new[2, j],) = out.at_time(self.control_period_s)
        return self._take(new)

    def _take(self, new: np.ndarray) -> np.ndarray:
        """The new (3, 6) state (position, velocity, acceleration): the setpoint."""
        self.position_rad, self.velocity_rad_s, self.acceleration_rad_s2 = new[0].copy(), new[1].copy(), new[2].copy()
        if np.all(np.abs(self.velocity_rad_s) < _REST_RAD_S) and np.all(np.abs(self.acceleration_rad_s2) < _REST_RAD_S2):
            self.velocity_rad_s[:] = 0.0  # rounding left over from a completed stop
            self.acceleration_rad_s2[:] = 0.0
        return self.position_rad.copy()


def limit_ratios(positions_rad: np.ndarray, period_s: float, limits) -> dict[str, float]:
    """How close setpoints sent every ``period_s`` come to the joint limits, by finite differences.

    Parameters
    ----------
    positions_rad : (M, 6) rad, consecutive setpoints (or measured positions) of a servo loop.
    period_s : float
    limits : services.common.robot_limits.JointLimits

    Returns
    -------
    dict ``velocity``, ``acceleration``, ``jerk``: the largest |difference| / limit over joints
    and samples (≤ 1 within the limits; 0 with too few samples).
    """
    q = np.asarray(positions_rad, dtype=float)
    out = {}
    for order, (name, limit) in enumerate((("velocity", limits.velocity_rad_s), ("acceleration", limits.acceleration_rad_s2),
                                           ("jerk", limits.jerk_rad_s3)), start=1):
        if len(q) <= order:
            out[name] = 0.0
            continue
        out[name] = float((np.abs(np.diff(q, n=order, axis=0)) / period_s ** order / np.asarray(limit)).max())
    return out


#: A published state later than this many control periods after the one before may hide a lost
#: one (a lost setpoint would fake a jump): :func:`executed_limit_ratios` splits the run there.
_GAP_PERIODS = 1.5


def executed_limit_ratios(stamps_ns: np.ndarray, positions_rad: np.ndarray, period_s: float, limits,
                          min_run: int = 4) -> tuple[dict[str, float], float]:
    """:func:`limit_ratios` of the joint states a bridge published, one per control period.

    The follower advances by exactly one ``period_s`` per tick, so consecutive states are
    consecutive setpoints whatever the wall clock's jitter; where two stamps lie more than
    1.5 periods apart a state may have been lost on the way, and the run is split there.

    Parameters
    ----------
    stamps_ns : (M,) int ns, the states' stamps, increasing (duplicates are dropped).
    positions_rad : (M, 6) rad, their positions.
    period_s : float, the bridge's control period.
    limits : services.common.robot_limits.JointLimits
    min_run : runs shorter than this are not checked.

    Returns
    -------
    ratios : dict ``velocity``, ``acceleration``, ``jerk``, the largest over the runs (≤ 1
        within the limits).
    checked_fraction : float, the share of the states in runs that were checked (a low one
        means many lost states: the check saw little).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    q = np.asarray(positions_rad, dtype=float)
    if len(stamps) == 0:
        return {"velocity": 0.0, "acceleration": 0.0, "jerk": 0.0}, 0.0
    keep = np.concatenate([[True], np.diff(stamps) > 0])
    stamps, q = stamps[keep], q[keep]
    breaks = np.flatnonzero(np.diff(stamps) > _GAP_PERIODS * period_s * 1e9) + 1
    runs = [run for run in np.split(q, breaks) if len(run) >= min_run]
    ratios = {"velocity": 0.0, "acceleration": 0.0, "jerk": 0.0}
    for run in runs:
        for name, value in limit_ratios(run, period_s, limits).items():
            ratios[name] = max(ratios[name], value)
    return ratios, sum(len(run) for run in runs) / len(stamps)
