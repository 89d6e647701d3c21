"""The bridge's control core: commands, safety and the arm, one tick at a time (no Zenoh here).

``BridgeController.tick(commands, stamp_ns)`` runs one control period: read the arm, answer
each command with an Ack, apply the safety rules (ARCHITECTURE.md §4), send the follower's
setpoint, and return the JointState to publish. The node (node.py) calls it at the arm's
control period from a single thread; everything here is deterministic given the arm's answers.

Safety rules as implemented:

- ``execute`` is validated (services/common/trajectory_validation.py, the monitor's rules too) against the measured joints before anything moves;
  the follower accepts only validated trajectories.
- Every rejected command stops a moving arm (a category-2 stop along the path, mode
  ``stopped``), and answers ``Ack(ok=False, error=<why>)``; a rejected command at rest moves
  nothing. A rejected splice pauses instead (same stop, but resumable): it continues a
  trajectory that was itself validated and is usually refused only for coming too late.
- A spliced ``execute`` (SCHEMAS.md, Changes 12) is validated against the running path's point
  at the hand-over time instead of the measured joints, and its start (the velocity of its
  spline, services/common/motion.py) must carry on with the running path's velocity there,
  or a share of it no smaller than the arm's speed share when it gets there (the follower
  then walks the new trajectory that much faster), or smaller by no more than a joint
  velocity step of ``splice_velocity_tolerance_rad_s`` at the hand-over (Changes 36: the
  follower then takes it at its own speed). One that comes after the moving arm has passed
  the hand-over point is taken at once where the arm joins it, when that is within
  ``splice_late_tolerance_rad`` of the arm and the velocity step within the tolerance
  (Changes 38).
- The trajectory belongs to ``command_source`` (default the monitor): ``execute`` and
  ``resume`` are refused while its liveliness token is absent, and an executing or paused
  trajectory is stopped the tick its token disappears.
- The command source must also show that its decision loop runs: its heartbeat (the monitor's
  MonitorStatus, services/common/heartbeat.py) must have arrived with an advancing stamp
  within ``command_source_max_silence_ms``. ``execute`` and ``resume`` are refused while it
  is older, and an executing trajectory is paused (the stop along the path, mode ``paused``)
  the tick it gets older: a hung or stopped monitor, or a router that forwards nothing, stops
  the arm within that limit instead of the Zenoh lease. It stays paused until the source,
  heard again, sends ``resume`` (the bridge never resumes by itself); if the source's token
  vanishes meanwhile, the rule above makes it a safety stop.
- An arm fault (protective stop, lost connection) or any unexpected exception latches mode
  ``fault`` and stops the arm; the bridge must be restarted to move again.

- ``speed`` (extension v1.28) sets the follower's speed factor (the monitor's speed and
  separation monitoring): the walk along an executing trajectory heads for that share of its
  nominal speed, 0 holding it at rest on the path. A factor outside [0, 1] is refused (and, as
  every rejected command, stops a moving arm).

The JointState says why the arm is ``paused``, ``stopped`` or in ``fault`` (its ``reason``:
the stop command's reason, the rule that stopped it, the fault).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

import schemas
from services.common import kinematics
from services.common.motion import MotionConfig, Path
from services.common.trajectory_validation import ValidationLimits, validate_trajectory

from .base import ArmReading, RobotArm
from .follower import TrajectoryFollower

log = logging.getLogger(__name__)

#: Where a late splice's continuation is searched for the arm: its first this many times the
#: trajectory time the arm has passed the hand-over point by, plus LATE_SEARCH_MIN_S (the new
#: trajectory may start slower than the braking arm's path).
LATE_SEARCH_FACTOR = 4.0
LATE_SEARCH_MIN_S = 0.05


@dataclass(frozen=True)
class BridgeConfig:
    """Bridge settings (the ``bridge`` section of a service config file).

    Attributes
    ----------
    command_source : str
        Service whose liveliness token owns the executing trajectory (``P/alive/<name>``).
    velocity_fraction : float
        Share of the joint velocity limits a trajectory step may use.
    start_tolerance_rad : float
        Largest per-joint distance between a trajectory's first point and the measured joints.
    stop_decel_rad_s2 : float
        Joint deceleration of every stop (along the path; also the arm's own stop at rest).
    resume_accel_rad_s2 : float
        Joint acceleration of the ramp up to speed on start and resume.
    ramp_jerk_rad_s3 : float
        Joint jerk of the stop and resume ramps (the setpoints' jerk is also bounded by the
        robot's limits, ``RobotModel.limits``).
    tracking_tolerance_m : float
        Largest displacement at the tool that a setpoint's distance from the checked path may
        cause before the follower safety-stops, m (per joint: this over the joint's lever arm,
        :func:`tracking_tolerances_rad`). 0.03 m, the planner's clearance: the planner's timing
        bounds velocity and acceleration but not jerk, and the jerk-limited filter leaves its
        avoiding plans' setpoints up to ~0.05 rad off the path at a wrist (measured in the
        box-drop scenarios).
    ack_timeout_s : float
        How long a command waits for the control loop before it is answered with an error.
    splice_velocity_tolerance_rad_s : float
        Largest per-joint difference between a spliced trajectory's start velocity and the
        running path's velocity at the hand-over point, scaled by the best share (0.1 rad/s:
        what one 10 ms trajectory step changes at 10 rad/s^2).
    splice_late_tolerance_rad : float
        A splice that comes after the moving arm has passed its hand-over point is taken at
        once where the arm joins the new trajectory, when that point is at most this far from
        the arm's on every joint, rad, and the velocity step within the tolerance above (0.005:
        about 2.5 mm at a 0.5 m lever, a sixth of ``tracking_tolerance_m``; a continuation
        leaves the braking path by about half its acceleration difference times the lateness
        squared, so this takes plans some 30 ms late; 0: refuse every late splice).
    command_source_max_silence_ms : float
        Longest silence of the command source's heartbeat while a trajectory executes, ms (in
        real time and in control ticks both, node.py; the monitor publishes one every 20-30 ms
        from its decision loop).
    """

    command_source: str = "monitor"
    velocity_fraction: float = 1.0
    start_tolerance_rad: float = 0.01
    stop_decel_rad_s2: float = 5.0
    resume_accel_rad_s2: float = 2.0
    ramp_jerk_rad_s3: float = 50.0
    tracking_tolerance_m: float = 0.03
    ack_timeout_s: float = 1.0
    splice_velocity_tolerance_rad_s: float = 0.1
    splice_late_tolerance_rad: float = 0.005
    command_source_max_silence_ms: float = 100.0

    def __post_init__(self):
        schemas.keys.alive("swerve", self.command_source)  # ValueError unless one key chunk
        for name in ("ack_timeout_s", "splice_velocity_tolerance_rad_s", "command_source_max_silence_ms", "tracking_tolerance_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if not self.splice_late_tolerance_rad >= 0.0:
            raise ValueError(f"splice_late_tolerance_rad: expected >= 0, got {self.splice_late_tolerance_rad}")
        self.validation_limits()  # the other fields are checked where they are used
        self.follower_config(0.008)

    def validation_limits(self) -> ValidationLimits:
        return ValidationLimits(velocity_fraction=self.velocity_fraction, start_tolerance_rad=self.start_tolerance_rad)

    def follower_config(self, control_period_s: float) -> MotionConfig:
        """The motion model's settings: the bridge's follower walks with them, the monitor
        predicts with them."""
        return MotionConfig(
            control_period_s=control_period_s,
            stop_decel_rad_s2=self.stop_decel_rad_s2,
            resume_accel_rad_s2=self.resume_accel_rad_s2,
            ramp_jerk_rad_s3=self.ramp_jerk_rad_s3,
        )


def tracking_tolerances_rad(model, tolerance_m: float) -> np.ndarray:
    """(6,) rad: how far each joint may turn off the path before the tool, or any point of the
    gripper, could move ``tolerance_m``. Each joint's lever arm is bounded by the lengths of the
    chain after it plus the tool (the joints' offsets, tool0, the TCP and half the gripper's
    width): conservative at any pose."""
    offsets_m = np.linalg.norm(np.asarray(model.joint_origins, dtype=float)[:, :3, 3], axis=1)
    tool_m = (np.linalg.norm(np.asarray(model.wrist_32tool0)[:3, 3]) + np.linalg.norm(np.asarray(model.tool02tcp)[:3, 3])
              + 0.5 * np.linalg.norm(np.asarray(model.gripper_box_size_m)[:2]))
    lever_m = np.array([offsets_m[j + 1:].sum() for j in range(len(offsets_m))]) + tool_m
    return tolerance_m / lever_m


class BridgeController:
    """Drives one connected arm.

    Parameters
    ----------
    arm : RobotArm
        Connected; read once here (its first reading must succeed).
    model : services.common.robot_model.RobotModel
    config : BridgeConfig
    source_alive : callable
        ``source_alive(service) -> bool``: is that service's liveliness token present. Called
        every tick, so it must be cheap (node.py passes ``AliveWatcher.is_alive``).
    source_heartbeat_age_ns : callable
        ``source_heartbeat_age_ns() -> int | None``: how long the command source has been
        silent, ns: since its newest heartbeat with an advancing stamp (None: none yet). Called
        every tick (node.py passes ``heartbeat.ControlSilence.silence_ns``).
    """

    def __init__(self, arm: RobotArm, model, config: BridgeConfig, source_alive: Callable[[str], bool],
                 source_heartbeat_age_ns: Callable[[], int | None]):
        self.arm = arm
        self.model = model
        self.config = config
        self.follower = TrajectoryFollower(config.follower_config(arm.control_period_s), model.limits,
                                           tracking_tolerances_rad(model, config.tracking_tolerance_m))
        self._limits = config.validation_limits()
        self._source_alive = source_alive
        self._source_heartbeat_age_ns = source_heartbeat_age_ns
        self._servoing = False
        self._reading = self._checked(arm.read())

    @property
    def mode(self) -> str:
        return self.follower.mode

    @property
    def moving(self) -> bool:
        return self.follower.moving

    @property
    def servoing(self) -> bool:
        """The arm is under servo control (it leaves it the tick after the last setpoint)."""
        return self._servoing

    def tick(self, commands: Sequence[schemas.Command], stamp_ns: int) -> tuple[list[schemas.Ack], schemas.JointState]:
        """One control period.

        Returns
        -------
        acks : list of schemas.Ack
            One per command, in order.
        state : schemas.JointState
            The measured state (the last good reading if this tick's read failed), with the
            mode after this tick.
        """
        acks: list[schemas.Ack] = []
        try:
            self._read()
            for command in commands:
                acks.append(self._handle(command))
            self._watch_source()
            self._drive()
        except Exception as e:  # any internal error: stop and latch the fault
            log.exception("bridge control tick failed")
            self._fail(f"internal error: {type(e).__name__}: {e}")
        acks += [schemas.Ack(ok=False, error=f"bridge fault: {self.follower.reason}") for _ in commands[len(acks):]]
        return acks, self._state(stamp_ns)

    def halt(self, reason: str) -> None:
        """Safety-stop a moving arm along its path (used when the bridge shuts down)."""
        self.follower.halt(reason)

    def _checked(self, reading: ArmReading) -> ArmReading:
        for name in ("q_rad", "qd_rad_s"):
            value = np.asarray(getattr(reading, name), dtype=float)
            if value.shape != (6,) or not np.all(np.isfinite(value)):
                raise ValueError(f"arm reading {name}: expected 6 finite values, got {value.tolist()}")
        return reading

    def _read(self) -> None:
        if self.follower.mode == "fault":
            try:  # keep publishing the newest state the arm gives, but never act on it
                self._reading = self._checked(self.arm.read())
            except Exception:
                pass
            return
        self._reading = self._checked(self.arm.read())
        if self._reading.fault:
            self._fail(f"arm: {self._reading.fault}")

    def _handle(self, command: schemas.Command) -> schemas.Ack:
        try:
            self._apply(command)
        except ValueError as e:
            if self.follower.moving and command.splice_at_s is not None:
                self.follower.stop(f"rejected splice: {e}")
            elif self.follower.moving:
                self.follower.halt(f"rejected {command.action}: {e}")
            return schemas.Ack(ok=False, error=str(e))
        return schemas.Ack(ok=True)

    def _apply(self, command: schemas.Command) -> None:
        action = command.action
        mode = self.follower.mode
        if mode == "fault" and action not in ("stop", "freedrive_off"):
            raise ValueError(f"cannot {action}: the bridge is in fault ({self.follower.reason}); restart it")
        if action == "execute":
            if mode == "freedrive":
                raise ValueError("cannot execute in free-drive: send freedrive_off first")
            self._require_source(action)
            if command.splice_at_s is not None:
                self._splice(command)
            else:
                trajectory = validate_trajectory(command.trajectory, self.model, self._reading.q_rad, self._limits)
                self.follower.start(trajectory, self._reading.q_rad,
                                    1.0 if command.speed_factor is None else command.speed_factor)
        elif action == "stop":
            self.follower.stop(command.reason or "stop command")
        elif action == "resume":
            if mode == "paused":
                self._require_source(action)
            self.follower.resume()
        elif action == "freedrive_on":
            self.follower.set_freedrive(True)  # refuses while moving
            self._end_servo()
            self.arm.set_freedrive(True)
        elif action == "freedrive_off":
            if mode == "freedrive":
                self.arm.set_freedrive(False)
            self.follower.set_freedrive(False)
        elif action == "speed":
            if command.speed_factor is None:
                raise ValueError("cannot set the speed: action 'speed' needs a speed_factor in [0, 1], got nil")
            self.follower.set_speed_factor(command.speed_factor)
        else:
            raise ValueError(f"unknown action {action!r}; expected one of {', '.join(schemas.COMMAND_ACTIONS)}")

    def _splice(self, command: schemas.Command) -> None:
        running = self.follower.trajectory_id
        if running != command.splice_from:
            raise ValueError(f"cannot splice onto {command.splice_from!r}: the arm follows {running!r} in mode {self.follower.mode}")
        late = self.follower.has_passed(command.splice_at_s)
        rate_there = None if late else self.follower.check_splice_point(command.splice_at_s)
        q_at, velocity_at, _ = self.follower.path.at(command.splice_at_s)
        trajectory = validate_trajectory(command.trajectory, self.model, q_at, self._limits)
        path = Path(trajectory.times_s, trajectory.positions_rad, self.model.limits)  # one spline per splice: in the tick
        if late:
            self._splice_late(command, trajectory, path)
        else:
            self._splice_ahead(command, trajectory, path, rate_there, velocity_at)
        if command.speed_factor is not None:
            self.follower.set_speed_factor(command.speed_factor)

    def _splice_late(self, command: schemas.Command, trajectory, path: Path) -> None:
        """The arm has passed the hand-over point but still moves: take the continuation at once
        where the arm joins it, if it is that close in position and velocity (Changes 38)."""
        passed_s = self.follower.trajectory_time_s - command.splice_at_s
        s_new, rate, offset_rad, step_rad_s = self.follower.late_hand_over(path, LATE_SEARCH_FACTOR * passed_s + LATE_SEARCH_MIN_S)
        where = (f"cannot splice at {command.splice_at_s:.3f} s: the arm is at {self.follower.trajectory_time_s:.3f} s "
                 f"of {self.follower.trajectory_id!r}, past it, and")
        j = int(np.argmax(offset_rad))
        tolerance = self.config.splice_late_tolerance_rad
        if offset_rad[j] > tolerance:
            raise ValueError(f"{where} {offset_rad[j]:.4f} rad from the new trajectory's nearest point at "
                             f"{self.model.joint_names[j]} (tolerance {tolerance} rad)")
        j = int(np.argmax(step_rad_s))
        tolerance = self.config.splice_velocity_tolerance_rad_s
        if step_rad_s[j] > tolerance:
            raise ValueError(f"{where} {self.model.joint_names[j]} would change speed by {step_rad_s[j]:.3f} rad/s "
                             f"joining the new trajectory at {s_new:.3f} s (tolerance {tolerance} rad/s)")
        self.follower.hand_over_now(trajectory, path, s_new, rate)
        log.info("late splice: %r joined at %.3f s of %r, %.3f s past the hand-over point (%.4f rad off)",
                 trajectory.id, s_new, command.splice_from, passed_s, float(offset_rad.max()))

    def _splice_ahead(self, command: schemas.Command, trajectory, path: Path, rate_there: float,
                      velocity_at: np.ndarray) -> None:
        speed_share, rate_excess = 1.0, 0.0
        if len(trajectory.times_s) > 1:
            # The new trajectory may start slower along the same direction (its timing slowed
            # near the start): the follower then walks it faster by the same share.
            first_velocity = path.at(0.0)[1]
            path_speed_sq = float(velocity_at @ velocity_at)
            if path_speed_sq > 1e-12:
                speed_share = float(np.clip(first_velocity @ velocity_at / path_speed_sq, 1e-3, 1.0))
            tolerance = self.config.splice_velocity_tolerance_rad_s
            jump = np.abs(first_velocity - speed_share * velocity_at)
            j = int(np.argmax(jump))
            if jump[j] > tolerance:
                raise ValueError(
                    f"trajectory {trajectory.id!r}: it starts moving {self.model.joint_names[j]} at "
                    f"{first_velocity[j]:.3f} rad/s, the running path at {command.splice_at_s:.3f} s at "
                    f"{velocity_at[j]:.3f} rad/s × {speed_share:.2f} (tolerance {tolerance} rad/s)")
            if rate_there > speed_share:
                # The braking arm gets there a little faster than the new trajectory starts (its
                # timing eased in at a limit): the follower takes the new one at its own speed,
                # a velocity step the joint filter smooths within the limits, held to the same
                # tolerance.
                step = np.abs(first_velocity - rate_there * velocity_at)
                if step.max() > tolerance:
                    raise ValueError(
                        f"cannot splice at {command.splice_at_s:.3f} s: the arm gets there at {rate_there:.2f} of the "
                        f"path's speed, the new trajectory starts at {speed_share:.2f} of it: "
                        f"{self.model.joint_names[int(np.argmax(step))]} would change speed by {step.max():.3f} rad/s "
                        f"at the hand-over (tolerance {tolerance} rad/s)")
                rate_excess = rate_there - speed_share
        self.follower.splice(trajectory, command.splice_at_s, speed_share, rate_excess, path)

    def command_source_problem(self) -> str:
        """Why commands from the command source would be refused now ("" when it is alive and
        its heartbeat fresh); the node says it in its Heartbeat's ``state``."""
        source = self.config.command_source
        if not self._source_alive(source):
            return f"the command source {source!r} is not alive (no liveliness token alive/{source})"
        return self._source_silence()

    def _require_source(self, action: str) -> None:
        problem = self.command_source_problem()
        if problem:
            raise ValueError(f"cannot {action}: {problem}; it must stay up and keep publishing while its trajectory runs")

    def _source_silence(self) -> str:
        """Why the command source's heartbeat is too old ("" when it is fresh)."""
        age_ns = self._source_heartbeat_age_ns()
        limit_ms = self.config.command_source_max_silence_ms
        if age_ns is not None and age_ns <= limit_ms * 1e6:
            return ""
        source = self.config.command_source
        age = "none received yet" if age_ns is None else f"the newest {age_ns * 1e-6:.0f} ms ago"
        return f"no heartbeat from the command source {source!r} within {limit_ms:g} ms ({age})"

    def _watch_source(self) -> None:
        source = self.config.command_source
        if self.follower.mode in ("executing", "paused") and not self._source_alive(source):
            self.follower.halt(f"command source {source!r} vanished (liveliness token alive/{source} gone)")
            log.warning("stopping: %s", self.follower.reason)
        elif self.follower.mode == "executing" and (silence := self._source_silence()):
            self.follower.stop(silence)
            log.warning("stopping trajectory %r: %s", self.follower.trajectory_id, silence)

    def _drive(self) -> None:
        setpoint = self.follower.step()
        if setpoint is not None:
            self.arm.servo(setpoint)
            self._servoing = True
        else:
            self._end_servo()

    def _end_servo(self) -> None:
        if self._servoing:
            self._servoing = False
            self.arm.stop(self.config.stop_decel_rad_s2)

    def _fail(self, reason: str) -> None:
        if self.follower.mode == "fault":
            return
        log.error("fault: %s", reason)
        self.follower.fault(reason)
        self._servoing = False
        try:
            self.arm.stop(self.config.stop_decel_rad_s2)
        except Exception:
            log.exception("stopping the arm after the fault failed")

    def _state(self, stamp_ns: int) -> schemas.JointState:
        q = np.asarray(self._reading.q_rad, dtype=float)
        return schemas.JointState(
            stamp_ns=int(stamp_ns),
            names=list(self.model.joint_names),
            position=q.copy(),
            velocity=np.asarray(self._reading.qd_rad_s, dtype=float).copy(),
            tcp_pose=kinematics.tcp_poses(self.model, q),
            mode=self.follower.mode,
            trajectory_id=self.follower.trajectory_id,
            trajectory_index=self.follower.trajectory_index,
            trajectory_time_s=self.follower.trajectory_time_s,
            trajectory_rate=self.follower.rate if self.follower.trajectory_id else None,
            trajectory_rate_accel=self.follower.rate_accel if self.follower.trajectory_id else None,
            reason=self.follower.reason if self.follower.mode in ("paused", "stopped", "fault") else "",
        )
