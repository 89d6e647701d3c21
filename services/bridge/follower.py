"""The trajectory follower: a pure, time-stepped state machine producing 125 Hz joint setpoints.

The follower walks a ``ValidatedTrajectory`` along its own time axis ``s`` (seconds of
trajectory time) with the shared motion model (services/common/motion.py, which the monitor
predicts with): the trajectory is a C2 cubic spline in ``s`` (:class:`~services.common.motion.Path`),
``(s, rate, rate_accel)`` moves by a jerk-limited ruckig step every period
(:class:`~services.common.motion.RateWalker`: rate 1 while executing, 0 at rest), and the
setpoint is the path's state there passed through the joint filter
(:class:`~services.common.motion.JointFilter`: ruckig with the robot's velocity, acceleration
and jerk limits), so every setpoint is continuous in position, velocity and acceleration and
within the limits. Stopping and resuming only change where the rate heads:

- ``start`` begins at rest at the trajectory's first point and ramps the rate to 1
  (``resume_accel_rad_s2`` per joint), and the walk brakes to rest at the last point.
- ``stop`` (a pause) and ``halt`` (a safety stop) bring the rate to 0 along the path, so the
  arm stays on the path the monitor checked (``stop_decel_rad_s2`` per joint, a category-2
  stop: controlled, on the path); ``resume`` ramps it back to 1 from where it is.
- The speed factor (:meth:`TrajectoryFollower.set_speed_factor`, the monitor's speed and
  separation monitoring) caps the rate while executing: the walk brakes or ramps to it with
  the same limits, and a factor of 0 holds the arm at rest on the path, still ``executing``.
- The setpoint may leave the path only where the path itself breaks the limits; more than
  its tracking tolerance on any joint (per joint, rad) from the path's nearest point around ``s`` (lagging
  or leading along the path is not leaving it) is a safety stop (mode ``stopped``, the reason
  names the joint and the distance).

A spliced ``execute`` (:meth:`TrajectoryFollower.splice`) hands over to a new trajectory
when the running one reaches a given trajectory time, keeping the rate and its acceleration:
the new trajectory starts at that point with the running path's velocity there, so the path's
velocity carries on, the filter keeps the setpoints' acceleration continuous, and the rate
then ramps to 1 as on resume. :func:`services.common.motion.coast` predicts where the follower
will be, for whoever plans such a continuation. A continuation that comes after the arm has
passed its hand-over point may still be taken at once where the arm joins it
(:meth:`TrajectoryFollower.late_hand_over`, :meth:`TrajectoryFollower.hand_over_now`), when the
bridge finds it close enough (services/bridge/controller.py).

Modes are the contract's JointState modes: ``idle`` (nothing to follow, or the trajectory has
finished), ``executing``, ``paused`` (stopped on command mid-trajectory, resumable), ``stopped``
(safety stop; not resumable: send a new trajectory), ``freedrive`` and ``fault`` (latched).
"""

from __future__ import annotations

import logging

import numpy as np

from schemas import JOINT_NAMES
from services.common.motion import JointFilter, MotionConfig, Path, RateWalker
from services.common.trajectory_validation import ValidatedTrajectory

log = logging.getLogger(__name__)

_ACTIVE_MODES = ("executing", "paused", "stopped")
#: Step of the search for where a late continuation joins the arm (:meth:`TrajectoryFollower.late_hand_over`),
#: s of trajectory time: at the paths' joint speeds of about 1 rad/s, within half a mrad of the nearest point.
LATE_STEP_S = 0.001


class TrajectoryFollower:
    """Produces one setpoint per ``step()`` and answers the commands' state changes.

    Parameters
    ----------
    config : MotionConfig
        Period and ramps (the bridge's).
    limits : services.common.robot_limits.JointLimits
        The robot's joint limits (``RobotModel.limits``), which every setpoint respects.

    Commands that cannot apply in the current mode raise ValueError saying why; nothing
    changes then.
    """

    def __init__(self, config: MotionConfig, limits, tracking_tolerance_rad: np.ndarray | None = None):
        self.config = config
        self._limits = limits
        # (6,) rad: per joint (the bridge derives it from a distance at the tool), else the config's
        self._tolerance_rad = np.broadcast_to(
            np.asarray(config.tracking_tolerance_rad if tracking_tolerance_rad is None else tracking_tolerance_rad, float),
            (len(JOINT_NAMES),))
        self._walker = RateWalker(config)
        self._filter = JointFilter(limits, config.control_period_s, config.lookahead_s)
        self._mode = "idle"
        self._trajectory: ValidatedTrajectory | None = None
        self._path: Path | None = None
        self._s = 0.0
        self._rate = 0.0
        self._rate_accel = 0.0
        self._target_rate = 0.0
        self._splice: tuple[ValidatedTrajectory, Path, float, float] | None = None  # (next, its path, at s, share)
        self._speed_factor = 1.0  # the rate executing heads for
        self.reason = ""

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def trajectory_id(self) -> str:
        """Id of the current or last trajectory; "" when none (or after free-drive)."""
        return self._trajectory.id if self._trajectory is not None else ""

    @property
    def trajectory_index(self) -> int:
        """Index of the last trajectory point passed; -1 when no trajectory."""
        if self._trajectory is None:
            return -1
        times = self._trajectory.times_s
        return int(min(np.searchsorted(times, self._s, side="right") - 1, len(times) - 1))

    @property
    def trajectory_time_s(self) -> float | None:
        """Where the follower is on its trajectory (s of trajectory time); None without one."""
        return self._s if self._trajectory is not None else None

    @property
    def path(self) -> Path:
        """The current trajectory's path (ValueError without one)."""
        if self._path is None:
            raise ValueError("no trajectory")
        return self._path

    @property
    def splice_pending(self) -> bool:
        """A spliced trajectory waits for its hand-over point."""
        return self._splice is not None

    @property
    def moving(self) -> bool:
        """True while setpoints still move: the walk along the trajectory, or the filter settling."""
        return self._mode in _ACTIVE_MODES and (self._rate > 0.0 or self._target_rate > 0.0 or self._rate_accel != 0.0
                                                or not self._filter.at_rest)

    @property
    def rate(self) -> float:
        """Trajectory seconds per real second: 1 at nominal speed, 0 at rest."""
        return self._rate

    @property
    def speed_factor(self) -> float:
        """The rate an executing trajectory heads for, [0, 1] (1 unless the monitor scales it)."""
        return self._speed_factor

    def set_speed_factor(self, factor: float) -> None:
        """Walk at ``factor`` of the trajectory's nominal speed from now on: [0, 1], 0 holds the
        arm at rest on its path (mode stays ``executing``). Kept across pauses and splices; a
        plain :meth:`start` sets it anew. ValueError for a factor outside [0, 1] or not finite."""
        factor = float(factor)
        if not 0.0 <= factor <= 1.0:
            raise ValueError(f"speed_factor: expected a finite factor in [0, 1], got {factor}")
        self._speed_factor = factor
        if self._mode == "executing" and not (self._s >= self._path.duration_s and self._rate == 0.0):
            self._target_rate = factor

    @property
    def rate_accel(self) -> float:
        """d(rate)/dt, 1/s (0 at a steady rate)."""
        return self._rate_accel

    def start(self, trajectory: ValidatedTrajectory, q_rad: np.ndarray | None = None, speed_factor: float = 1.0) -> None:
        """Follow ``trajectory`` from its first point, from rest up to ``speed_factor`` [0, 1] of
        its nominal speed (:meth:`set_speed_factor`).

        ``q_rad`` (6,) rad: where the arm is (the validation checked that the trajectory starts
        within its tolerance); default the trajectory's first point. A filter still moving
        (an execute while moving) carries on from its own state.
        """
        if not isinstance(trajectory, ValidatedTrajectory):
            raise ValueError(f"the follower executes only validated trajectories, got {type(trajectory).__name__}")
        if self._mode in ("freedrive", "fault"):
            raise ValueError(f"cannot execute in mode {self._mode}{self._because()}")
        speed_factor = float(speed_factor)
        if not 0.0 <= speed_factor <= 1.0:
            raise ValueError(f"speed_factor: expected a finite factor in [0, 1], got {speed_factor}")
        path = Path(trajectory.times_s, trajectory.positions_rad, self._limits)
        if self._filter.position_rad is None or self._filter.at_rest:
            self._filter.reset(trajectory.positions_rad[0] if q_rad is None else q_rad)
        self._trajectory, self._path = trajectory, path
        self._s = self._rate = self._rate_accel = 0.0
        self._target_rate = self._speed_factor = speed_factor
        self._mode = "executing"
        self._splice = None
        self.reason = ""

    def splice(self, trajectory: ValidatedTrajectory, at_s: float, speed_share: float = 1.0,
               rate_excess: float = 0.0, path: Path | None = None) -> None:
        """Hand over to ``trajectory`` when the running one reaches trajectory time ``at_s``.

        ``path``: ``trajectory``'s :class:`Path` when the caller has built it already.
        The caller has checked that ``trajectory`` starts at the running path's point at
        ``at_s`` with ``speed_share`` (0, 1] of the path's velocity there (see the module
        docstring); the hand-over divides the rate by it, so the joint velocity carries on,
        and caps it at 1: an arm that gets there up to ``rate_excess`` faster than
        ``speed_share`` (a velocity step the caller has judged small) takes the new
        trajectory at its own speed.
        Raises ValueError when the follower is not moving along a trajectory, has passed
        ``at_s``, comes to rest before it (so an accepted splice is always reached: :func:`coast`
        is this walk), or would get there faster than ``speed_share + rate_excess`` of the
        path's speed.
        """
        if not isinstance(trajectory, ValidatedTrajectory):
            raise ValueError(f"the follower executes only validated trajectories, got {type(trajectory).__name__}")
        if not 0.0 < speed_share <= 1.0:
            raise ValueError(f"speed_share: expected a share in (0, 1], got {speed_share}")
        if not 0.0 <= rate_excess < 1.0:
            raise ValueError(f"rate_excess: expected a share in [0, 1), got {rate_excess}")
        rate_there = self.check_splice_point(at_s)
        if rate_there > speed_share + rate_excess + 1e-9:
            raise ValueError(f"cannot splice at {at_s:.3f} s: the arm gets there at {rate_there:.2f} of the path's speed, "
                             f"the new trajectory starts at {speed_share:.2f} of it")
        if path is None:
            path = Path(trajectory.times_s, trajectory.positions_rad, self._limits)
        self._splice = (trajectory, path, float(at_s), float(speed_share))

    def check_splice_point(self, at_s: float) -> float:
        """The rate at which the arm, moving along its trajectory, will reach ``at_s``; raise
        ValueError if it will not."""
        if self._mode not in _ACTIVE_MODES or self._rate == 0.0 and self._target_rate == 0.0:
            raise ValueError(f"cannot splice in mode {self._mode} at rest: send a plain execute")
        running = self._trajectory
        if not self._s < at_s < running.duration_s:
            raise ValueError(f"cannot splice at {at_s:.3f} s: the arm is at {self._s:.3f} s of {running.id!r} "
                             f"({running.duration_s:.3f} s long)")
        s, rate, accel = self._s, self._rate, self._rate_accel
        while s < at_s:
            if rate == 0.0 and accel == 0.0:
                raise ValueError(f"cannot splice at {at_s:.3f} s: the arm comes to rest at {s:.3f} s first")
            s, rate, accel = self._walker.step(self._path, s, rate, accel, self._target_rate)
        return rate

    def has_passed(self, at_s: float) -> bool:
        """The arm still moves along its trajectory and has passed trajectory time ``at_s`` (a
        hand-over point there comes too late: :meth:`late_hand_over`)."""
        return self._mode in _ACTIVE_MODES and self._rate > 0.0 and self._s >= at_s

    def late_hand_over(self, path: Path, search_s: float) -> tuple[float, float, np.ndarray, np.ndarray]:
        """Where the moving arm would join ``path`` now: a continuation planned from a point of
        its own path that it has already passed (the plan came late).

        The point of ``path``'s first ``search_s`` (trajectory time) nearest to the arm's point on
        its own path (sampled every ``LATE_STEP_S``), and the rate there that carries the arm's
        velocity on best (its projection onto the new path's direction, within [0, 1]).

        Returns
        -------
        s_new : float
            s, where on ``path``.
        rate : float
            The rate to walk ``path`` at from there.
        offset_rad : (6,) rad
            Per joint, the new path's point against the arm's.
        velocity_step_rad_s : (6,) rad/s
            Per joint, the new path's velocity at that rate against the arm's.
        """
        q_arm, dq_ds, _ = self._path.at(self._s)
        velocity_arm = dq_ds * self._rate
        grid = np.arange(0.0, min(search_s, path.duration_s) + 1e-12, LATE_STEP_S)
        points = path.positions_at(grid)
        best = int(np.argmin(np.abs(points - q_arm).max(axis=1)))
        _, dq_new, _ = path.at(grid[best])
        speed_sq = float(dq_new @ dq_new)
        rate = float(np.clip(velocity_arm @ dq_new / speed_sq, 0.0, 1.0)) if speed_sq > 1e-12 else 0.0
        return float(grid[best]), rate, np.abs(points[best] - q_arm), np.abs(dq_new * rate - velocity_arm)

    def hand_over_now(self, trajectory: ValidatedTrajectory, path: Path, s_new: float, rate: float) -> None:
        """Take ``trajectory`` (its ``path``) at ``s_new`` and ``rate`` now (:meth:`late_hand_over`
        says where): the filter carries the setpoints' position, velocity and acceleration on
        from the arm's, and the rate ramps to the speed factor as on resume."""
        if not isinstance(trajectory, ValidatedTrajectory):
            raise ValueError(f"the follower executes only validated trajectories, got {type(trajectory).__name__}")
        if not self.moving:
            raise ValueError(f"cannot splice in mode {self._mode} at rest: send a plain execute")
        ratio = rate / self._rate if self._rate > 0.0 else 0.0
        self._take_over(trajectory, path, s_new, rate, self._rate_accel * ratio)

    def stop(self, reason: str = "") -> None:
        """Pause: decelerate along the path and hold; ``resume`` continues. No-op unless executing.
        Cancels a pending splice."""
        self._splice = None
        if self._mode == "executing":
            self._mode = "paused"
            self._target_rate = 0.0
            self.reason = reason

    def halt(self, reason: str) -> None:
        """Safety stop: decelerate along the path and hold; the rest is dropped. No-op when idle."""
        self._splice = None
        if self._mode in ("executing", "paused"):
            self._mode = "stopped"
            self._target_rate = 0.0
            self.reason = reason

    def resume(self) -> None:
        """Continue a paused trajectory, ramping back to nominal speed. No-op while executing."""
        if self._mode == "executing":
            return
        if self._mode != "paused":
            hint = ": the safety stop dropped the trajectory, send a new one" if self._mode == "stopped" else ""
            raise ValueError(f"nothing to resume in mode {self._mode}{self._because()}{hint}")
        self._mode = "executing"
        self._target_rate = self._speed_factor
        self.reason = ""

    def set_freedrive(self, on: bool) -> None:
        """Enter free-drive (only at rest; drops any held trajectory) or leave it (to idle)."""
        if not on:
            if self._mode == "freedrive":
                self._mode = "idle"
            return
        if self._mode == "fault":
            raise ValueError(f"cannot enter free-drive in mode fault{self._because()}")
        if self.moving:
            raise ValueError(f"cannot enter free-drive while moving (mode {self._mode}): stop first")
        self._mode = "freedrive"
        self._trajectory = self._path = None
        self._drop_motion()
        self.reason = ""

    def fault(self, reason: str) -> None:
        """Latch the fault mode: no more setpoints until the bridge is restarted."""
        self._mode = "fault"
        self._drop_motion()
        self.reason = reason

    def _drop_motion(self) -> None:
        """No walk, no splice, and the filter forgets the arm (it may be moved by hand or by a stop)."""
        self._rate = self._rate_accel = self._target_rate = 0.0
        self._splice = None
        self._filter.reset(None)

    def step(self) -> np.ndarray | None:
        """Advance one control period.

        Returns
        -------
        np.ndarray or None
            (6,) rad, the setpoint for this tick; None when there is nothing to servo (idle,
            at rest, free-drive, fault).
        """
        if not self.moving:
            return None
        s, self._rate, self._rate_accel = self._walker.step(self._path, self._s, self._rate, self._rate_accel,
                                                            self._target_rate)
        # The reference ahead, on the running walk (past a pending hand-over: on the new path).
        reference = self._reference(*self._walker.predict(self.config.lookahead_s))
        if self._splice is not None and s >= self._splice[2]:
            self._hand_over(s)
        else:
            self._s = s
        setpoint = self._filter.step(*reference)
        off = np.abs(setpoint - self._path.at(self._s)[0])
        if np.any(off > self._tolerance_rad):  # maybe only lagging or leading along the path
            off = self._path.distance_rad(setpoint, self._s, self.config.lookahead_s * max(self._rate, 0.1))
        j = int(np.argmax(off / self._tolerance_rad))
        if off[j] > self._tolerance_rad[j] and self._mode in ("executing", "paused"):
            self.halt(f"tracking: the setpoint is {off[j]:.4f} rad off the path at {JOINT_NAMES[j]} near "
                      f"{self._s:.3f} s of {self._trajectory.id!r} (tolerance {self._tolerance_rad[j]:.4f} rad): "
                      f"the trajectory breaks the joint limits")
            log.warning("safety stop: %s", self.reason)
        if self._s >= self._path.duration_s and self._rate == 0.0:
            self._target_rate = 0.0
            self._splice = None
            if self._mode in ("executing", "paused") and self._filter.at_rest:
                self._mode = "idle"
        return setpoint

    def _reference(self, s: float, rate: float, rate_accel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The path's (position, velocity, acceleration) where the walk will be at ``s`` (on the
        spliced trajectory past a pending hand-over)."""
        path = self._path
        if self._splice is not None and s >= self._splice[2]:
            _, path, at_s, share = self._splice
            s, rate, rate_accel = (s - at_s) / share, min(rate / share, 1.0), rate_accel / share
        q, dq_ds, d2q_ds2 = path.at(s)
        return q, dq_ds * rate, d2q_ds2 * rate ** 2 + dq_ds * rate_accel

    def _hand_over(self, s: float) -> None:
        """Switch to the spliced trajectory; the time past the hand-over point carries over."""
        trajectory, path, at_s, speed_share = self._splice
        # The new trajectory starts at speed_share of the old path's speed: walk it that much
        # faster, at most at its own speed (the arm gets there at most rate_excess faster).
        self._take_over(trajectory, path, min((s - at_s) / speed_share, trajectory.duration_s),
                        min(self._rate / speed_share, 1.0), self._rate_accel / speed_share)

    def _take_over(self, trajectory: ValidatedTrajectory, path: Path, s: float, rate: float, rate_accel: float) -> None:
        self._splice = None
        self._trajectory, self._path = trajectory, path
        self._s, self._rate, self._rate_accel = s, rate, rate_accel
        self._mode = "executing"
        self._target_rate = self._speed_factor
        self.reason = ""

    def _because(self) -> str:
        return f" ({self.reason})" if self.reason else ""
