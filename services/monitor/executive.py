"""The monitor's executive: one state machine that keeps the running trajectory safe.

Pure and time-injected: :meth:`Executive.step` takes the newest inputs (joint state, obstacle
set, which services are alive, the time) and returns the actions to carry out (commands to the
bridge, a plan request) plus the MonitorStatus to publish. The node (node.py) wires it to
Zenoh and feeds back the answers (:meth:`on_command_ack`, :meth:`on_plan`).

Decisions (ARCHITECTURE.md §4, issue 7):

- Any mode: perception older than ``perception_max_age_ms`` or a missing liveliness token of
  perception, planner or the robot bridge → stop (``stale_input``). Monitoring resumes when
  the inputs are back; the arm resumes on its own only in mode ``avoid``.
- ``avoid``: the tool or gripper will collide within ``trigger_distance_m`` of path travel →
  stop at once and, while the arm decelerates along its path, ask for an avoiding plan that
  leaves the path further along the predicted stop (as far as the plan round trips seen need,
  with the path's velocity there), re-check it against the newest obstacles and splice it in
  (the bridge hands over when the arm gets there, SCHEMAS.md Changes 12). The predictions
  are the bridge's own motion model (services/common/motion.py). A plan that comes after the
  arm has passed its hand-over point is still sent while the arm moves: the bridge joins it at
  once where the arm is when that is close (SCHEMAS.md Changes 38). One the bridge refuses
  (once) is asked for again from further along the braking path while the arm still moves. When that cannot work (the arm is nearly at rest, the collision comes
  before the hand-over point, the plan fails) it replans at rest from the measured pose
  instead. Either way the
  answer is re-checked and executed (``avoiding``); obstacles that keep moving trigger further
  replans. An arm that rests inside the planner's clearance (an obstacle appeared next to it)
  gets a plan that escapes first (PlanResponse ``escape_s``): while that part runs the state is
  ``escaping`` and it is checked for contact only (it starts near the obstacle), the rest with
  the margin as always. When the planner answers that no escape exists, the arm waits
  (``waiting``, the planner's reason in the status), asks again every ``replan_retry_s`` and
  logs the reason once, not at every retry. Another link will collide → stop and, from rest,
  ask once for a plan (the planner's whole-arm detour, services/planner/whole_arm.py), which
  runs like an avoidance; when there is none, wait; resume once the rest of the path has been
  clear for ``clear_frames_to_resume`` frames. The goal covered →
  ``target_blocked``, wait, resume when uncovered.
- ``safe_stop``: ``motion_detected`` → stop; resume only on a ``resume`` command.
- The bridge's JointState says what runs (issue 15): while it reports ``executing``, the
  monitor is never ``idle`` and checks that trajectory (the run's, or the one a pending splice
  leaves) from the bridge's own index. A held run (stopping, waiting, ...) the bridge executes
  anyway is stopped again; a trajectory the monitor did not send (another client's, or one a
  lost answer hides) is stopped at once (``stopping``, its id in the status, a log line saying
  why) and the run it replaced is abandoned. A run ends only when the bridge reports its
  trajectory idle at the last point. So that a state is never about an older trajectory of the
  same name, a request whose id is the bridge's current trajectory's runs as ``<id>#<n>``.
- A robot bridge that restarted (its Heartbeat's ``started_ns``, ``Inputs.robot_started_ns``,
  changed) holds nothing of the run, and a simulator resets its arm: the run is abandoned
  (``idle``, the status's ``reason`` and a log line say why), never resumed nor replanned on
  the new process, and the old process's last joint state is ignored.
- MonitorStatus ``reason``: the text of the newest event while the state is the one it led to.
- An ExecuteRequest is validated as the bridge would (services/common/trajectory_validation.py,
  with the bridge's limits, against the newest measured joints) before it is acked; it is
  refused while the bridge executes anything.
- The bridge safety-stopped the run's trajectory (JointState mode ``stopped``: its command
  source's token was gone, or a command was rejected while moving): that is not resumable, so
  once the arm is at rest the run is abandoned (``idle``; send it again). The bridge paused it
  by itself (``paused`` without a stop of ours: our heartbeat, the MonitorStatus, came too
  late): ``waiting``, resumed as after stale input.
- Stopping is the safe reaction, so it follows the first ``debounce_frames`` detections
  (default one frame: the camera's frame period is the latency budget). Committing to a detour
  is confirmed at rest: the replan uses the check of the newest frame, and a detection that
  has gone by then resumes the original path. Debouncing counts frames; nothing sleeps.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

import schemas
from services.common import kinematics
from services.common.motion import MotionConfig, Path, coast
from services.common.prediction import PredictionParams
from services.common.repeats import Repeats
from services.common.trajectory_validation import ValidationLimits, validate_trajectory
from services.planner.core import split_params

from . import checks
from .ssm import FactorFilter, SsmAssessment, SsmParams, assess

log = logging.getLogger(__name__)

#: Services whose absence stops the arm, by the role they play; any one name of a role counts
#: (the simulator is the robot bridge of a simulated cell).
REQUIRED_ROLES: dict[str, tuple[str, ...]] = {
    "perception": ("perception",),
    "planner": ("planner",),
    "robot": ("bridge", "sim"),
}


#: States in which the arm may be moving under the current run: a new request must wait.
MOVING_STATES = ("clear", "avoiding", "stopping", "escaping", "ssm_stopped")

#: Execution modes with speed and separation monitoring (services/monitor/ssm.py).
SSM_MODES = ("ssm", "avoid_ssm")

#: The speed factor goes to the bridge when it changed by this much, or reached 0 or 1.
SPEED_FACTOR_STEP = 0.05

#: States in which the run must not move: a bridge executing it anyway is stopped again.
HELD_STATES = ("stopping", "replanning", "waiting", "target_blocked", "safe_stop", "stale_input")


@dataclass(frozen=True)
class MonitorConfig:
    """Monitor settings (the service config file's ``monitor`` section).

    Attributes
    ----------
    trigger_distance_m : float
        React when the first collision lies within this much path travel of the colliding body
        (the original's collision threshold, 0.25 m).
    debounce_frames : int
        Consecutive obstacle frames that must predict a collision before stopping
        (the original used 5 and then slept 5 s; we never sleep).
    clear_frames_to_resume : int
        Consecutive clear obstacle frames before an automatic resume.
    horizon_s : float or None
        Check only this far ahead along the trajectory's timing (None: all of the rest) — the
        original author's open wish.
    clearance_margin_m : float
        Obstacles closer than this to a link count as a collision (sensor and tracking error).
        It must stay below the planner's clearance (3 cm): an avoiding path that passes at
        the planner's clearance must not count as colliding again.
    perception_max_age_ms : float
        Obstacle sets older than this (their depth frame's stamp against the robot's clock,
        :meth:`Inputs.robot_now_ns`) are stale.
    state_max_age_ms : float
        A joint state that arrived longer ago than this is stale (the node counts only states
        whose stamp advanced as arrived).
    heartbeat_max_age_ms : float
        A service whose Heartbeat (``P/heartbeat/<service>``, sent every 0.1 s; the node
        watches the planner's and the robot bridge's, sim or bridge) arrived longer ago than
        this counts as absent (the node applies it to ``Inputs.alive``).
    progress_window : int
        How many points ahead of the last index the progress search looks.
    replan_retry_s : float
        After a failed plan, wait this long (or as long as the plan took, when longer) before
        asking again; after
        the bridge refused a run's first trajectory, wait this long before sending it again.
    execute_attempts : int
        How often a run's first trajectory is sent while the bridge refuses it (its command
        source not heard yet, a stale state): then the run is abandoned, saying why.
    rest_speed_rad_s : float
        Joint speeds below this count as at rest (plans start from a resting arm).
    splice_lead_s : float or None
        Least time ahead on the predicted stop at which an avoiding plan leaves the running
        path, s (None: always plan at rest). The lead used is the newest state's age once the
        triggering frame is checked, plus ``splice_round_trip_factor`` × the median of the last
        five plan round trips (from then until the re-checked answer can go to the bridge),
        plus one control period (the command's way to the bridge and the tick it waits for);
        at least this and at most ``splice_lead_max_s``. The median, not the slowest: one slow
        plan would otherwise delay the next reactions, and a plan later than the lead only
        falls back to planning at rest.
    splice_round_trip_factor : float
        How much longer than the median round trip a plan is given (>= 1). A late plan costs
        a stop and a plan from rest (about 150 ms more). In the simulated 2-core cell, 1.25
        missed the splice in 3 of 20 box drops with a median reaction of 88-96 ms, 1.5 in 1 of
        10 with 108 ms (BENCHMARKS.md).
    splice_lead_max_s : float
        Longest lead: beyond it the arm is nearly at rest and planning at rest costs little.
    splice_min_rate : float
        The hand-over point is no later than where the arm still moves at this share of the
        path's speed; when that leaves less than ``splice_lead_s``, the plan starts from rest.
    first_plan_round_trip_s : float
        Plan round trip assumed for the splice lead until one has been measured, s. The first
        plans of a cell are often its slowest (a simulated cell on a 2-core machine: 30-120 ms
        from the decision, later ones mostly 20-45 ms), yet a longer guess did not help: the
        first box drop missed the splice in 3 of 10 cells with 0.04 s and in 8 of 13 with
        0.06 s (in a slower hour). Rather short than long: a late hand-over leaves the detour
        less room, so its first step can jump in velocity (which the bridge refuses); a plan
        later than the lead falls back to planning at rest.
    replan_dt_s : float
        Time step of the avoiding plans asked for from rest, s; the rest of the path goes to the
        planner sampled no finer, for continuations too. Twice the planner's default (0.01 s),
        a fifth of the original's Cartesian DMP step (0.1 s): half the points make the plan
        come about twice as soon, and the bridge interpolates between them.
    predict_obstacles : bool
        Check each waypoint ahead against the obstacles with a reliable velocity where they
        will be at its time, with a margin growing with that time
        (:mod:`services.common.prediction`, its default PredictionParams); False: every
        obstacle where it was seen.
    plan_timeout_s : float
        How long a continuation of the moving arm is waited for, s (it is useless long before).
    rest_plan_timeout_s : float
        How long a plan from rest is waited for, s: the arm is held meanwhile, and the
        planner's whole-arm search (its ``whole_arm_budget_s``, 4 s) takes seconds where no
        tool detour passes. Longer than that budget, so that the answer is not lost and asked
        for again while the planner still works on it.
    splice_dt_s : float
        Time step of the continuations of a moving arm, s. Finer: the first step must carry
        the arm's velocity on (the bridge allows 0.1 rad/s of difference), and a detour that
        bends away right after the hand-over changes the first step's velocity by about dt²
        (at 0.02 s the bridge refused about a third of them in the simulated cell).
    """

    trigger_distance_m: float = 0.25
    debounce_frames: int = 1
    clear_frames_to_resume: int = 3
    horizon_s: float | None = None
    clearance_margin_m: float = 0.02
    perception_max_age_ms: float = 200.0
    state_max_age_ms: float = 150.0
    heartbeat_max_age_ms: float = 500.0
    progress_window: int = 200
    replan_retry_s: float = 0.2
    execute_attempts: int = 5
    rest_speed_rad_s: float = 1e-3
    splice_lead_s: float | None = 0.04
    splice_lead_max_s: float = 0.15
    splice_round_trip_factor: float = 1.25
    splice_min_rate: float = 0.05
    first_plan_round_trip_s: float = 0.04
    replan_dt_s: float = 0.02
    splice_dt_s: float = 0.01
    plan_timeout_s: float = 2.0
    rest_plan_timeout_s: float = 6.0
    predict_obstacles: bool = True
    # Speed and separation monitoring (modes ssm, avoid_ssm): the protective separation
    # distance's terms and the factor's shaping (services/monitor/ssm.py, SsmParams).
    ssm: SsmParams = SsmParams()

    def __post_init__(self):
        for name in ("trigger_distance_m", "perception_max_age_ms", "state_max_age_ms", "heartbeat_max_age_ms",
                     "replan_retry_s", "replan_dt_s", "splice_dt_s", "first_plan_round_trip_s",
                     "plan_timeout_s", "rest_plan_timeout_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"monitor.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("debounce_frames", "clear_frames_to_resume", "progress_window", "execute_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"monitor.{name}: expected >= 1, got {getattr(self, name)}")
        if self.splice_lead_s is not None and not self.splice_lead_max_s >= self.splice_lead_s:
            raise ValueError(f"monitor.splice_lead_max_s: expected >= splice_lead_s ({self.splice_lead_s} s), "
                             f"got {self.splice_lead_max_s}")
        for name in ("horizon_s", "splice_lead_s"):
            value = getattr(self, name)
            if value is not None and not value > 0.0:
                raise ValueError(f"monitor.{name}: expected > 0 s or null, got {value}")
        if not self.splice_round_trip_factor >= 1.0:
            raise ValueError(f"monitor.splice_round_trip_factor: expected >= 1, got {self.splice_round_trip_factor}")
        if not 0.0 < self.splice_min_rate <= 1.0:
            raise ValueError(f"monitor.splice_min_rate: expected a share in (0, 1], got {self.splice_min_rate}")

    def plan_timeout_s_for(self, request: schemas.PlanRequest) -> float:
        """How long ``request``'s answer is waited for, s: a plan from rest (no start
        velocity) may take the whole-arm search's seconds, a continuation may not."""
        return self.rest_plan_timeout_s if request.start_velocity is None else self.plan_timeout_s


@dataclass
class BridgeCommand:
    """Send this Command to the robot bridge; answer with :meth:`Executive.on_command_ack`."""

    command: schemas.Command


@dataclass
class PlanQuery:
    """Ask the planner; answer with :meth:`Executive.on_plan`."""

    request: schemas.PlanRequest


def demo_at_step(times_s: np.ndarray, poses: np.ndarray, step_s: float) -> schemas.CartesianPath:
    """The rest of a path as a planner's demo, sampled no finer than the plan's step.

    Parameters
    ----------
    times_s : (N,) s, increasing, from 0.
    poses : (N, 7) TCP poses (x, y, z, qx, qy, qz, qw) at those times.
    step_s : s, the plan's time step.

    Returns
    -------
    The first point at or after every multiple of ``step_s``, and the last point: learning
    from every point of an 8 ms recording would only cost the planner time.
    """
    keep = np.unique(np.searchsorted(times_s, np.arange(0.0, times_s[-1], step_s) - 1e-9))
    keep = np.append(keep[keep < len(times_s) - 1], len(times_s) - 1)
    return schemas.CartesianPath(times=times_s[keep], poses=poses[keep])


@dataclass
class Inputs:
    """The newest value of every input at one step."""

    now_ns: int
    joint_state: schemas.JointState | None
    obstacles: schemas.ObstacleSet | None
    new_obstacles: bool  # the obstacle set arrived since the last step
    alive: set[str]
    # Wall clock when joint_state arrived; None: at its stamp (bridge and monitor share a clock).
    state_received_ns: int | None = None
    # When the robot bridge's process started (its Heartbeat's started_ns); None: not heard yet.
    robot_started_ns: int | None = None

    def state_age_ns(self) -> int:
        """How long ago the newest joint state arrived (0 without one)."""
        js = self.joint_state
        if js is None:
            return 0
        return self.now_ns - (js.stamp_ns if self.state_received_ns is None else self.state_received_ns)

    def robot_now_ns(self) -> int:
        """The robot's clock now: the newest joint state's stamp plus the time since it arrived.

        Obstacle sets carry the stamp of their depth frame, taken on the clock of the cell
        (a simulator's clock runs behind the wall clock whenever it cannot keep up), so their
        age is measured on that clock, not on the monitor's.
        """
        js = self.joint_state
        return self.now_ns if js is None else js.stamp_ns + self.state_age_ns()


@dataclass
class Run:
    """The trajectory being executed and its book-keeping."""

    request: schemas.ExecuteRequest
    trajectory: schemas.JointTrajectory
    tcp_poses: np.ndarray  # (N, 7) TCP along the trajectory
    base_id: str = ""  # the id the run was sent as; its avoidance plans are <base_id>~avoid<n>
    escape_end: int = 0  # the trajectory escapes the clearance up to this point (0: no escape)
    index: int = 0
    replans: int = 0
    started_ns: int = 0
    taken: bool = False  # the bridge has taken one of the run's trajectories
    execute_refusals: int = 0  # of the run's first trajectory, before the bridge took one
    execute_again_ns: int = 0  # when to send it again after a refusal


@dataclass
class Splice:
    """An avoiding plan asked for (then sent) as the continuation of the running trajectory."""

    trajectory: schemas.JointTrajectory  # the running trajectory it leaves
    tcp_poses: np.ndarray                # (N, 7) its TCP poses
    index: int                           # the run's progress when it was asked for
    escape_end: int                      # the run's escape end on it
    at_s: float                          # trajectory time of the hand-over
    lead_s: float                        # how long after the stop the arm was predicted there
    stopped: bool = False                # a stop went out before a state showed the hand-over


@dataclass
class Stats:
    """Counters the demo and the benchmark report."""

    replans: int = 0
    splices: int = 0  # of the replans, those sent as a continuation of the moving arm
    failed_plans: int = 0
    stops: int = 0
    resumes: int = 0
    first_detection_source_ns: int = 0  # stamp of the depth frame of the first reaction
    first_stop_sent_ns: int = 0
    first_avoid_sent_ns: int = 0
    events: list = field(default_factory=list)


class Executive:
    """The monitor's state machine (see the module docstring)."""

    def __init__(self, config: MonitorConfig, robot_model, collision_model,
                 follower: MotionConfig = MotionConfig(), limits: ValidationLimits = ValidationLimits()):
        """``follower``: the bridge's stop and resume limits (its config's ``bridge`` section),
        used to predict where a stopping arm will be; ``limits``: the bridge's validation
        limits, which an ExecuteRequest must pass before it is acked."""
        self.config = config
        self.follower = follower
        self.limits = limits
        self.model = robot_model
        self.collision_model = collision_model
        self.state = "idle"
        self.run: Run | None = None
        self.stats = Stats()
        self.last_collision: checks.PathCollision | None = None
        self.last_check_ms = 0.0
        self._hits_in_a_row = 0
        self._clear_in_a_row = 0
        self._awaiting: str = ""  # "", "stop", "plan", "execute", "resume"
        self._resume_on_command = False
        self._next_plan_ns = 0
        self._trajectory_ids = itertools.count(1)
        self._last_obstacles_stamp = -1
        self._splice: Splice | None = None
        self._splice_again = False  # a continuation was refused: ask once more while the arm still moves
        self._plan_asked_ns = 0
        self._plan_awaited: schemas.PlanRequest | None = None  # the request whose answer counts
        # The newest state of a trajectory the bridge executes that the monitor did not send
        # (being stopped), and the (state, trajectory) of the last held run stopped again.
        self._foreign: schemas.JointState | None = None
        self._held_restop: tuple[str, str] = ("", "")
        self._stop_answered_ns = -1  # when the bridge last took a stop (the node's clock)
        self._refusals = Repeats()  # the same refusal in a row (a stop retried while the router is away)
        self._no_escape = Repeats()  # the planner's "no escape" answers in a row, and the newest's text
        self._stuck = ""
        self._link_detour_due = False  # another link's collision: ask the planner once, from rest
        self._path_cache: tuple | None = None  # (trajectory, its motion-model Path)
        # Plan round trips seen (s), for the splice lead (config.first_plan_round_trip_s until one is).
        self._plan_round_trips_s: collections.deque = collections.deque(maxlen=5)
        # The robot bridge's process start seen last, and (stamp, seq) of the last state of the
        # process it replaced (that state is not of the running bridge: it is ignored).
        self._robot_started_ns: int | None = None
        self._gone_state: tuple[int, int] | None = None
        # MonitorStatus.reason: the newest event's text while the state is the one it led to.
        self._events_seen = 0
        self._reason = ("", "")  # (state, text)
        # Speed and separation monitoring: the factor's filter, the newest assessment, and the
        # factor the bridge has (None: unknown, sent again with the next frame).
        self._ssm_filter = FactorFilter(config.ssm)
        self.last_ssm: SsmAssessment | None = None
        self._ssm_sent: float | None = None

    # ----------------------------------------------------------------------------- requests

    def start(self, request: schemas.ExecuteRequest, joint_state: schemas.JointState | None, now_ns: int):
        """Accept an ExecuteRequest: returns (Ack, actions).

        Refused (``Ack.ok`` false, saying why) while a run may be moving or the bridge executes
        anything, without a joint state, and when the trajectory breaks a rule of the bridge's
        validation (against the newest measured joints). A held run (waiting, blocked, stopped)
        is replaced.
        """
        if self.run is not None and self.state in MOVING_STATES:
            return schemas.Ack(ok=False, error=f"busy: trajectory {self.run.trajectory.id!r} is {self.state}; stop it first"), []
        if joint_state is not None and (joint_state.stamp_ns, joint_state.seq) == self._gone_state:
            joint_state = None  # the last state of a bridge that has since restarted
        if joint_state is None:
            return schemas.Ack(ok=False, error="no joint state from the robot yet"), []
        if joint_state.mode == "executing":
            return schemas.Ack(ok=False, error=f"busy: the bridge is executing {joint_state.trajectory_id!r}; stop it first"), []
        trajectory = request.trajectory
        try:
            validate_trajectory(trajectory, self.model, joint_state.position, self.limits)
        except ValueError as e:
            return schemas.Ack(ok=False, error=str(e)), []
        try:  # the run's plans carry them: refused now, not at the first replan
            split_params(dict(request.params))
        except ValueError as e:
            return schemas.Ack(ok=False, error=f"params: {e}"), []
        trajectory_id = self._unambiguous_id(trajectory.id, joint_state)
        if trajectory_id != trajectory.id:
            trajectory = dataclasses.replace(trajectory, id=trajectory_id)
            if request.trajectory.id:
                self._log_event(now_ns, f"trajectory {request.trajectory.id!r} runs as {trajectory_id!r}: the bridge's "
                                        f"last trajectory has its id")
        self.run = Run(
            request=request, trajectory=trajectory, base_id=trajectory_id,
            tcp_poses=kinematics.tcp_poses(self.model, np.asarray(trajectory.positions)), started_ns=now_ns,
        )
        self._path_of(trajectory)  # the motion model's path, for a reaction's prediction
        self._hits_in_a_row = self._clear_in_a_row = 0
        self._resume_on_command = False
        self._splice = self._plan_awaited = self._foreign = None
        self._splice_again = False
        self._ssm_filter, self.last_ssm = FactorFilter(self.config.ssm), None  # held until assessed
        self.last_collision = None
        self._stuck = ""
        self._no_escape.end()
        self.state = "clear"
        self._awaiting = "execute"
        return schemas.Ack(ok=True), [BridgeCommand(schemas.Command(action="execute", trajectory=trajectory, reason="monitor: execute request",
                                                                    speed_factor=self._execute_speed_factor(self.run)))]

    def _unambiguous_id(self, wanted: str, joint_state: schemas.JointState) -> str:
        """``wanted`` (``run-<n>`` when empty), or ``<wanted>#<n>`` when it is the id of the
        bridge's current trajectory: the bridge's states must never be about two trajectories."""
        trajectory_id = wanted or f"run-{next(self._trajectory_ids)}"
        while trajectory_id == joint_state.trajectory_id:
            trajectory_id = f"{wanted}#{next(self._trajectory_ids)}" if wanted else f"run-{next(self._trajectory_ids)}"
        return trajectory_id

    def command(self, command: schemas.Command):
        """An operator's stop/resume through the monitor: returns (Ack, actions)."""
        if command.action == "stop":
            if self.run is None:  # nothing of ours runs, but whatever the bridge does stops
                return schemas.Ack(ok=True), [self._stop("operator stop")]
            self._resume_on_command = True
            self.state = "waiting" if self.run.request.mode != "safe_stop" else "safe_stop"
            return schemas.Ack(ok=True), [self._stop("operator stop")]
        if command.action == "resume":
            if self.run is None or self.state not in ("safe_stop", "waiting", "stale_input"):
                return schemas.Ack(ok=False, error=f"nothing to resume (state {self.state})"), []
            self._resume_on_command = False
            self.state = "clear"
            self.stats.resumes += 1
            self._awaiting = "resume"
            return schemas.Ack(ok=True), [BridgeCommand(schemas.Command(action="resume", reason="operator resume"))]
        return schemas.Ack(ok=False, error=f"monitor/command takes stop or resume, got {command.action!r}"), []

    # ----------------------------------------------------------------------------- the loop

    def step(self, inputs: Inputs) -> tuple[list, schemas.MonitorStatus]:
        actions: list = []
        self._note_robot_start(inputs)
        run = self.run
        js = inputs.joint_state
        if js is not None and (js.stamp_ns, js.seq) == self._gone_state:
            js = None  # the last word of a bridge that has since restarted
        obstacles = inputs.obstacles
        perception_age_ms = None
        if obstacles is not None:
            perception_age_ms = (inputs.robot_now_ns() - obstacles.source_stamp_ns) * 1e-6
        if js is not None and js.mode == "executing" and js.trajectory_id not in self._known_ids():
            actions += self._stop_foreign(inputs, js)
        elif run is not None and js is not None:
            run.index = self._progress(run, js)
            actions += self._decide(inputs, run, js, obstacles, perception_age_ms)
        elif self._foreign is not None and js is not None and self._at_rest(js):
            self._log_event(inputs.now_ns, f"the bridge stopped {self._foreign.trajectory_id!r} ({js.mode})")
            self._foreign = None
            self.state = "idle"
        return actions, self._status(perception_age_ms)

    def _note_robot_start(self, inputs: Inputs) -> None:
        """A robot bridge that restarted (its process's start time changed) holds nothing of the
        run, and its arm may have been reset (a simulator starts from its scene's pose): the run
        is abandoned, never resumed nor replanned on it, and the status says why (``idle``)."""
        started_ns, previous_ns = inputs.robot_started_ns, self._robot_started_ns
        if started_ns is None or started_ns == previous_ns:
            return
        self._robot_started_ns = started_ns
        if previous_ns is None:
            return
        js = inputs.joint_state
        self._gone_state = None if js is None else (js.stamp_ns, js.seq)
        if self.run is None and self._foreign is None:
            self._log_event(inputs.now_ns, "the robot bridge restarted (no run was active)")
            return
        what = repr(self.run.trajectory.id) if self.run is not None else f"the stop of {self._foreign.trajectory_id!r}"
        text = (f"the robot bridge restarted (a new process, started {(started_ns - previous_ns) * 1e-9:.1f} s after "
                f"the previous one): run {what} abandoned, not resumed on the restarted bridge")
        log.warning("%s", text)
        self.run = None
        self._foreign = None
        self._splice = self._plan_awaited = None
        self._awaiting = ""
        self.last_collision = None
        self.state = "idle"
        self._log_event(inputs.now_ns, text)

    def _known_ids(self) -> tuple[str, ...]:
        """The trajectories the bridge may execute under the run: the run's, and the one a
        pending splice leaves."""
        if self.run is None:
            return ()
        return (self.run.trajectory.id,) + ((self._splice.trajectory.id,) if self._splice is not None else ())

    def _stop_foreign(self, inputs: Inputs, js: schemas.JointState) -> list:
        """The bridge executes a trajectory the monitor did not send: stop it, say why, and
        abandon the run it replaced (the bridge no longer holds it)."""
        now_ns = inputs.now_ns
        first = self._foreign is None or self._foreign.trajectory_id != js.trajectory_id
        if first:
            lost = f"; run {self.run.trajectory.id!r} abandoned" if self.run is not None else ""
            text = (f"the bridge executes {js.trajectory_id!r} (point {js.trajectory_index}), which the monitor did not "
                    f"send: stopping it{lost}")
            log.warning("%s", text)
            self._log_event(now_ns, text)
        self._foreign = js
        self.run = None
        self._splice = self._plan_awaited = None
        self.last_collision = None
        self.state = "stopping"
        if not first and not self._after_stop_answered(inputs):
            return []  # a state from before the bridge took our stop
        return [self._stop(f"monitor: {js.trajectory_id!r} is not a trajectory the monitor sent")]

    def _after_stop_answered(self, inputs: Inputs) -> bool:
        """The newest state arrived after the bridge answered our last stop (a bridge answers
        before it publishes the state of that tick, so earlier ones cannot show the stop)."""
        return inputs.now_ns - inputs.state_age_ns() >= self._stop_answered_ns

    def _decide(self, inputs, run, js, obstacles, perception_age_ms) -> list:
        cfg = self.config
        mode = run.request.mode
        if js.mode == "fault":
            self.state = "idle"
            self._log_event(inputs.now_ns, "bridge fault: run abandoned")
            self.run = None
            return []
        if self._awaiting in ("execute", "resume") and js.mode in ("executing",) and js.trajectory_id == run.trajectory.id:
            self._awaiting = ""
            self._splice = None  # handed over
        self._settle_stopped_splice(inputs, run, js)
        if self._finished(run, js):
            self._log_event(inputs.now_ns, "trajectory finished")
            self.state = "idle"
            self.run = None
            return []
        if self._stopped_by_bridge(run, js):
            # A safety stop of the bridge's own (its command source's token was gone, a
            # command was rejected while moving) cannot be resumed: the run is over.
            self._log_event(inputs.now_ns, f"the bridge safety-stopped {js.trajectory_id!r}: run abandoned")
            self.state = "idle"
            self.run = None
            self._splice = None
            return []
        if self._paused_by_bridge(run, js):
            # The bridge paused the run by itself (no heartbeat of ours in time): held as after
            # stale input, it resumes on our command (in mode safe_stop the operator's).
            self._log_event(inputs.now_ns, f"the bridge paused {js.trajectory_id!r} by itself: waiting")
            self.state = "waiting"
            self._awaiting = ""
            self._splice = None  # a splice it shows the new trajectory of was handed over
            self._resume_on_command = mode == "safe_stop"
            self._clear_in_a_row = 0

        missing = self._missing_roles(inputs.alive, mode)
        stale = []
        if missing:
            stale.append("no " + ", ".join(missing))
        if mode != "none":
            if perception_age_ms is None:
                stale.append("no obstacle set yet")
            elif perception_age_ms > cfg.perception_max_age_ms:
                stale.append(f"obstacles {perception_age_ms:.0f} ms old")
            elif perception_age_ms < -cfg.perception_max_age_ms:
                # A stamp from the future is no proof of a fresh view (a wrong clock, or a forged
                # set): as untrustworthy as an old one.
                stale.append(f"obstacles stamped {-perception_age_ms:.0f} ms in the future")
        state_age_ms = inputs.state_age_ns() * 1e-6
        if state_age_ms > cfg.state_max_age_ms:
            stale.append(f"joint state {state_age_ms:.0f} ms old")
        if stale:
            reason = "stale input: " + "; ".join(stale)
            if self.state != "stale_input":
                self._log_event(inputs.now_ns, reason)
            self.state = "stale_input"
            return [self._stop(reason)] if self._moving(js) else []
        if self.state == "stale_input":
            self.state = "waiting"  # an operator's stop before the stale input still holds
            self._resume_on_command = self._resume_on_command or mode == "safe_stop"
        if js.mode == "executing" and self.state in HELD_STATES and self._after_stop_answered(inputs):
            # The monitor holds the run, yet the bridge moves it (a stop lost or refused, or
            # another client's resume): stop it again.
            if self._held_restop != (self.state, js.trajectory_id):
                self._held_restop = (self.state, js.trajectory_id)
                self._log_event(inputs.now_ns, f"the bridge executes {js.trajectory_id!r} while the run is held "
                                               f"({self.state}): stop again")
            return [self._stop(f"monitor: {js.trajectory_id!r} is held ({self.state})")]
        self._held_restop = ("", "")

        if not run.taken and self.state == "waiting" and not self._awaiting:
            return self._execute_again(inputs, run, js)
        if mode == "none":
            return self._resume_if(js, run, allowed=not self._resume_on_command, reason="inputs back")
        if mode == "safe_stop":
            return self._safe_stop(inputs, run, js, obstacles)
        if mode == "ssm":
            return self._ssm(inputs, run, js, obstacles, perception_age_ms)
        if mode == "avoid_ssm":
            return self._avoid(inputs, run, js, obstacles) + self._ssm(inputs, run, js, obstacles, perception_age_ms)
        return self._avoid(inputs, run, js, obstacles)

    def _safe_stop(self, inputs, run, js, obstacles) -> list:
        if obstacles.motion_detected and inputs.new_obstacles:
            if self.state != "safe_stop":
                self._log_event(inputs.now_ns, "motion detected: safe stop")
                self._note_first_reaction(obstacles, inputs.now_ns)
            self.state = "safe_stop"
            self._resume_on_command = True
            return [self._stop("movement detection safe stop")] if self._moving(js) else []
        if self.state in ("safe_stop", "waiting"):
            return []
        self.state = "clear"
        return []

    def _ssm(self, inputs, run, js, obstacles, perception_age_ms: float) -> list:
        """Speed and separation monitoring (modes ``ssm`` and ``avoid_ssm``, services/monitor/ssm.py).

        Every obstacle frame: the speed factor at the measured pose, from the trajectory's
        nominal velocity there, goes to the bridge (Command ``speed``) when it changed by
        ``SPEED_FACTOR_STEP`` or reached 0 or 1. A run starts held (factor 0) until its first
        assessment. In mode ``ssm`` the state is ``ssm_stopped`` while the factor is 0 (the arm
        held at the protective distance, still executing in the bridge) and ``clear`` otherwise,
        and a run paused by the bridge or by stale input resumes once its inputs are back (as in
        mode ``none``), after the speed command of a fresh frame. An assessment that fails holds
        the arm (factor 0), saying why.
        """
        actions = []
        if not inputs.new_obstacles:
            return actions
        on_run = js.trajectory_id == run.trajectory.id and js.trajectory_time_s is not None
        at_s = js.trajectory_time_s if on_run else float(run.trajectory.times[min(run.index, len(run.trajectory.times) - 1)])
        t0 = time.perf_counter()
        try:
            nominal = self._path_of(run.trajectory).at(min(at_s, float(run.trajectory.times[-1])))[1]
            assessment = assess(self.collision_model, js.position, nominal, obstacles.obstacles, perception_age_ms * 1e-3,
                                self.config.ssm, self.follower)
        except ValueError as e:
            assessment = SsmAssessment(factor=0.0, separation_m=None, protective_distance_m=None)
            if line := self._refusals.note(f"speed and separation: {e}: hold"):
                self._log_event(inputs.now_ns, line)
        if run.request.mode == "ssm":
            self.last_check_ms = (time.perf_counter() - t0) * 1e3
        factor = self._ssm_filter.update(assessment, inputs.now_ns * 1e-9)
        self.last_ssm = assessment
        if run.request.mode == "ssm" and self.state in ("clear", "ssm_stopped"):
            state = "ssm_stopped" if self._ssm_filter.stopped else "clear"  # (not while rising from 0)
            if state != self.state:
                self.state = state
                where = ("" if assessment.separation_m is None else
                         f"{assessment.link or 'the arm'} {assessment.separation_m:.3f} m from obstacle "
                         f"{assessment.obstacle_id}, protective distance {assessment.protective_distance_m:.3f} m")
                self._log_event(inputs.now_ns, f"protective stop: {where}" if state == "ssm_stopped"
                                else f"clear of the protective distance: {where}")
        sent = self._ssm_sent
        if sent is None or abs(factor - sent) >= SPEED_FACTOR_STEP or (factor != sent and factor in (0.0, 1.0)):
            self._ssm_sent = factor
            actions.append(BridgeCommand(schemas.Command(action="speed", speed_factor=factor,
                                                         reason="monitor: speed and separation")))
        if run.request.mode == "ssm":
            actions += self._resume_if(js, run, allowed=not self._resume_on_command, reason="inputs back")
        return actions

    def _execute_speed_factor(self, run: Run) -> float | None:
        """The speed factor an execute of ``run`` starts with: in modes ``ssm`` and ``avoid_ssm``
        the newest one (0 before the first assessment), else None (full speed)."""
        if run.request.mode not in SSM_MODES:
            return None
        self._ssm_sent = self._ssm_filter.factor
        return self._ssm_sent

    def _avoid(self, inputs, run, js, obstacles) -> list:
        cfg = self.config
        if not inputs.new_obstacles and not self._acts_between_frames(inputs, js):
            return []  # decisions are per obstacle frame; states in between change nothing
        if self.state == "escaping" and run.index >= run.escape_end:
            self.state = "avoiding"
            self._log_event(inputs.now_ns, f"escaped: out of the clearance at point {run.escape_end}, avoiding")
        t0 = time.perf_counter()
        collision = self._collision_ahead(run.trajectory, run.index, run.escape_end, obstacles.obstacles, cfg.horizon_s,
                                          age_s=(inputs.robot_now_ns() - obstacles.source_stamp_ns) * 1e-9)
        self.last_check_ms = (time.perf_counter() - t0) * 1e3
        # The check took its time (a few ms, tens in a slow spell of the host): the state is that
        # much older when a plan is asked for, and the plan's round trip starts after it.
        checked_ns = int(self.last_check_ms * 1e6)
        self.last_collision = collision
        triggering = collision is not None and collision.distance_along_path_m <= cfg.trigger_distance_m
        if inputs.new_obstacles:
            if triggering:
                self._hits_in_a_row += 1
                self._clear_in_a_row = 0
            else:
                self._clear_in_a_row += 1
                self._hits_in_a_row = 0
        confirmed = triggering and self._hits_in_a_row >= cfg.debounce_frames

        if self.state in ("clear", "avoiding", "escaping"):
            if not confirmed:
                return []
            self._note_first_reaction(obstacles, inputs.now_ns)
            if collision.covers_goal:
                self.state = "target_blocked"
                self._log_event(inputs.now_ns, f"goal covered by obstacle {collision.obstacle_id}")
            elif collision.is_tool:
                self.state = "stopping"
                frame_age_ms = (inputs.robot_now_ns() - obstacles.source_stamp_ns) * 1e-6
                self._log_event(inputs.now_ns, f"tool collision ahead ({collision.link}, obstacle {collision.obstacle_id}, "
                                               f"{collision.distance_along_path_m:.3f} m; its frame {frame_age_ms:.0f} ms old, "
                                               f"checked in {self.last_check_ms:.1f} ms): replan")
                stop = self._stop(f"collision ahead: {collision.link}")
                query = self._splice_query(run, js, inputs.state_age_ns() + checked_ns, obstacles, collision)
                return [stop] if query is None else [stop, *self._ask_for_plan(query, inputs.now_ns + checked_ns)]
            else:
                # Another link: stop, and from rest ask once for a whole-arm detour; the arm waits
                # when there is none (a failed plan falls back to waiting, below).
                self.state = "stopping"
                self._link_detour_due = True
                self._log_event(inputs.now_ns, f"{collision.link} collision ahead (obstacle {collision.obstacle_id}): "
                                               "stop, ask for a whole-arm detour")
            return [self._stop(f"collision ahead: {collision.link}")]

        if self.state == "stopping":
            if self._splice_again and self._awaiting == "" and self._splice is None:
                self._splice_again = False
                if triggering and collision.is_tool and (asked := self._ask_again_further_along(
                        run, js, obstacles, inputs.now_ns + checked_ns, "the bridge refused the continuation",
                        state_age_ns=inputs.state_age_ns() + checked_ns)):
                    return asked
            if not self._at_rest(js) or self._awaiting == "stop" or (self._splice is not None and self._splice.stopped):
                return []  # plan from where the arm comes to rest (and on the trajectory it rests on)
            self.state = "replanning"
        if self.state == "replanning":
            if self._awaiting == "plan" or inputs.now_ns < self._next_plan_ns:
                return []
            link_detour, self._link_detour_due = self._link_detour_due, False
            if not triggering or not (collision.is_tool or link_detour):
                # The way cleared (or only another link is in it, asked about once): carry on as before.
                self.state = "waiting" if triggering else "clear"
                return self._resume_if(js, run, allowed=not triggering, reason="path clear again")
            if collision.covers_goal:
                self.state = "target_blocked"
                return []
            return self._ask_for_plan(PlanQuery(self._plan_request(run, js, obstacles)), inputs.now_ns + checked_ns)

        if self.state in ("waiting", "target_blocked"):
            if triggering:
                if collision.covers_goal:
                    self.state = "target_blocked"
                elif collision.is_tool and not self._resume_on_command:
                    # The obstacle is in the tool's way: go around it (after no escape, at the retry).
                    if not self._stuck or inputs.now_ns >= self._next_plan_ns:
                        self.state = "replanning"
                else:
                    self.state = "waiting"
                return []
            if self._clear_in_a_row >= cfg.clear_frames_to_resume and not self._resume_on_command:
                return self._resume_if(js, run, allowed=True, reason="path clear")
            return []
        return []

    # ----------------------------------------------------------------------------- answers

    def on_command_ack(self, command: schemas.Command, ack: schemas.Ack | None, now_ns: int) -> None:
        """The bridge's answer (None: no answer in time)."""
        if command.action == "stop" and ack is not None and ack.ok:
            self._stop_answered_ns = now_ns  # states that arrived before this predate the stop
        if command.action == "speed":
            if ack is None or not ack.ok:
                self._ssm_sent = None  # sent again with the next frame
                if line := self._refusals.note(f"bridge refused speed: {'no answer' if ack is None else ack.error}"):
                    self._log_event(now_ns, line)
            return
        if self._awaiting in ("stop", "execute", "resume") and command.action in ("stop", "execute", "resume"):
            if ack is not None and ack.ok:
                self._refusals.end()
                if command.action == "stop":
                    self._awaiting = ""
                elif command.action == "execute" and self.run is not None:
                    self.run.taken = True
                return
            self._awaiting = ""
            why = "no answer" if ack is None else ack.error
            if line := self._refusals.note(f"bridge refused {command.action}: {why}"):
                self._log_event(now_ns, line)
            if command.splice_at_s is not None:
                # The bridge paused on the running trajectory: ask once more for a continuation
                # from further along the stop while the arm moves, else plan again at rest.
                self._restore_spliced_run()
                self.state = "stopping"
                self._splice_again = True
            elif self.run is not None and command.action == "execute" and not self.run.taken:
                # The bridge holds nothing of the run, so there is nothing to resume: the
                # trajectory is sent again (:meth:`_execute_again`), a few times at the most.
                self.run.execute_refusals += 1
                if self.run.execute_refusals >= self.config.execute_attempts:
                    self._log_event(now_ns, f"the bridge refused the run's trajectory {self.run.execute_refusals} "
                                            f"times ({why}): run abandoned")
                    self.state = "idle"
                    self.run = None
                    return
                self.state = "waiting"
                self.run.execute_again_ns = now_ns + int(self.config.replan_retry_s * 1e9)
            elif self.run is not None and command.action in ("execute", "resume"):
                # An avoidance the bridge refused is planned again; anything else waits.
                self.state = "replanning" if self.state == "avoiding" else "waiting"
                self._next_plan_ns = now_ns + int(self.config.replan_retry_s * 1e9)

    def on_plan(self, response: schemas.PlanResponse | None, obstacles: schemas.ObstacleSet | None, js, now_ns: int,
                request: schemas.PlanRequest | None = None) -> list:
        """The planner's answer (None: no answer in time) to ``request`` (None: the one
        awaited): re-check it, then execute it (spliced into the moving arm when it was asked
        for as a continuation). The answer to an earlier request (a stopped or replaced run's)
        changes nothing."""
        if request is not None and request is not self._plan_awaited:
            self._log_event(now_ns, "a plan answer came for an earlier request: ignored")
            return []
        self._plan_awaited = None
        t0 = time.perf_counter()
        asked_ns = self._plan_asked_ns  # (a plan that came too late to splice asks again)
        continuation = self._splice is not None
        actions = self._take_plan(response, obstacles, js, now_ns)
        if response is not None and asked_ns and continuation:
            # Until the re-checked answer can go to the bridge: what a splice lead must cover.
            self._plan_round_trips_s.append((now_ns - asked_ns) * 1e-9 + time.perf_counter() - t0)
        return actions

    def _take_plan(self, response: schemas.PlanResponse | None, obstacles: schemas.ObstacleSet | None, js, now_ns: int) -> list:
        if self._awaiting != "plan":
            return []  # the run was stopped, replaced or abandoned while the plan was made
        self._awaiting = ""
        splice, self._splice = self._splice, None
        run = self.run
        if run is None or self.state != "replanning":
            return []
        # A continuation that cannot be used leaves the arm decelerating: plan again from rest.
        fallback = "stopping" if splice is not None else "replanning"
        if response is None or response.status != "ok":
            self.stats.failed_plans += 1
            why = "no answer" if response is None else f"{response.status}: {response.message}"
            if response is None or not response.no_escape:
                self._log_event(now_ns, f"plan failed ({why})")
            # As long again as the failed plan took, at least: a whole-arm search of seconds
            # asked for back to back would keep a core of a small host busy for nothing.
            took_s = 0.0 if response is None else response.compute_ms * 1e-3
            self._next_plan_ns = now_ns + int(max(self.config.replan_retry_s, took_s) * 1e9)
            goal_blocked = response is not None and response.status == "goal_in_obstacle"
            self.state = "target_blocked" if goal_blocked else fallback
            if response is not None and response.no_escape:
                self._no_escape_answer(response.message, now_ns)
            return []
        trajectory = dataclasses.replace(response.trajectory, id=f"{run.base_id}~avoid{run.replans + 1}")
        escape_end = 0 if response.escape_s is None else min(
            int(np.searchsorted(trajectory.times, response.escape_s - 1e-9)), len(trajectory.times) - 1)
        # Bug 8 of the original: the avoiding motion ran without a re-check. Check it against
        # the newest obstacles, from its start, before it moves anything.
        recheck = self._collision_ahead(trajectory, 0, escape_end, obstacles.obstacles if obstacles else [], None)
        if recheck is not None:
            self.stats.failed_plans += 1
            self._log_event(now_ns, f"plan rejected by the re-check ({recheck.link} hits obstacle {recheck.obstacle_id} at point {recheck.index})")
            self._next_plan_ns = now_ns + int(self.config.replan_retry_s * 1e9)
            self.state = fallback
            return []
        if splice is not None and not self._can_still_splice(splice, js):
            where = "" if js is None else f"; the arm is at {js.trajectory_time_s} s of {js.trajectory_id!r}"
            late = f"plan came too late to splice at {splice.at_s:.3f} s (planned in {response.compute_ms:.1f} ms{where})"
            return self._ask_again_further_along(run, js, obstacles, now_ns, late)
        run.trajectory = trajectory
        run.tcp_poses = response.path.poses
        run.index = 0
        run.escape_end = escape_end
        self._path_of(trajectory)  # built now, not when the next reaction is in a hurry
        run.replans += 1
        self.stats.replans += 1
        self.state = "escaping" if escape_end else "avoiding"
        self._stuck = ""
        self._no_escape.end()
        self._awaiting = "execute"
        self._hits_in_a_row = self._clear_in_a_row = 0
        if not self.stats.first_avoid_sent_ns:
            self.stats.first_avoid_sent_ns = time.time_ns()
        if splice is None:
            what = f"escape then avoidance ({response.message})" if escape_end else "avoidance"
            self._log_event(now_ns, f"executing {what} {trajectory.id} ({len(trajectory.times)} points, "
                                    f"clearance {response.min_clearance_m})")
            return [BridgeCommand(schemas.Command(action="execute", trajectory=trajectory, reason="monitor: avoidance",
                                                  speed_factor=self._execute_speed_factor(run)))]
        self._splice = splice  # until the bridge hands over (or refuses)
        self.stats.splices += 1
        self._log_event(now_ns, f"splicing avoidance {trajectory.id} at {splice.at_s:.3f} s of {splice.trajectory.id}, "
                                f"{splice.lead_s * 1e3:.0f} ms into the stop ({len(trajectory.times)} points, "
                                f"clearance {response.min_clearance_m})")
        return [BridgeCommand(schemas.Command(action="execute", trajectory=trajectory, reason="monitor: avoidance",
                                              splice_from=splice.trajectory.id, splice_at_s=splice.at_s))]

    # ----------------------------------------------------------------------------- helpers

    def _collision_ahead(self, trajectory: schemas.JointTrajectory, index: int, escape_end: int, obstacles,
                         horizon_s: float | None, age_s: float = 0.0) -> checks.PathCollision | None:
        """The first collision on ``trajectory`` from point ``index``: within the margin, but
        before ``escape_end`` (the escape out of the clearance, which starts near the obstacle
        and moves away) only contact counts. Moving obstacles are predicted (``age_s``: how old
        their data is) unless ``predict_obstacles`` is off."""
        margin_m = self.config.clearance_margin_m
        predicted = {"prediction": PredictionParams() if self.config.predict_obstacles else None, "age_s": age_s}
        if index < escape_end:
            contact = checks.first_collision_ahead(self.collision_model, trajectory, index, obstacles, margin_m=0.0,
                                                   horizon_points=escape_end - index, **predicted)
            if contact is not None:
                return contact
            index = escape_end
        return checks.first_collision_ahead(self.collision_model, trajectory, index, obstacles, margin_m=margin_m,
                                            horizon_s=horizon_s, **predicted)

    def _no_escape_answer(self, message: str, now_ns: int) -> None:
        """The planner says the resting arm cannot leave the clearance: wait, the reason in the
        status, logged once (and then every ``Repeats.every``-th time), asked again at the retry."""
        self.state = "waiting"
        self._stuck = message
        # Counted by a fixed text: the reason's distances change with every obstacle frame.
        if line := self._no_escape.note("no escape, waiting"):
            self._log_event(now_ns, f"{line}: {message}")

    def _plan_request(self, run: Run, js: schemas.JointState, obstacles: schemas.ObstacleSet) -> schemas.PlanRequest:
        """The rest of the demonstrated Cartesian path, from the measured pose, as a demo."""
        i = min(run.index, len(run.trajectory.times) - 1)
        times = np.asarray(run.trajectory.times[i:]) - run.trajectory.times[i]
        poses = np.array(run.tcp_poses[i:], dtype=float)
        if len(times) < 2:
            times, poses = np.array([0.0, 0.1]), np.vstack([poses[-1], poses[-1]])
        return schemas.PlanRequest(
            kind="avoid", demo=demo_at_step(times, poses, self.config.replan_dt_s),
            start=np.asarray(js.position, dtype=float), start_pose=np.asarray(js.tcp_pose, dtype=float),
            goal=poses[-1], obstacles=list(obstacles.obstacles), dt=self.config.replan_dt_s,
            params=dict(run.request.params),
        )

    def _splice_query(self, run: Run, js: schemas.JointState, state_age_ns: int, obstacles: schemas.ObstacleSet,
                      collision: checks.PathCollision) -> PlanQuery | None:
        """A plan request for the continuation of the moving arm (the splice it is for is kept
        in ``_splice``), or None when the arm must come to rest first (module docstring)."""
        cfg = self.config
        if (cfg.splice_lead_s is None or js.mode not in ("executing", "paused") or js.trajectory_id != run.trajectory.id
                or js.trajectory_time_s is None or not js.trajectory_rate):
            return None
        times = np.asarray(run.trajectory.times, dtype=float)
        path = self._path_of(run.trajectory)
        # Two predictions of the stop with the bridge's motion model (services/common/motion.py),
        # from this state alone (its stamp is the bridge's clock, which a simulator's runs
        # behind the wall clock, so it is not compared with now):
        # - the earliest: the stop acts at the tick after this state. Braking from there the
        #   arm must still move (at splice_min_rate or more) when it reaches the hand-over point.
        # - the latest: the arm runs on for the state's age and one more tick (the command's
        #   way to the bridge), then brakes: it reaches the hand-over point soonest, so the
        #   lead (the time the plan has) is counted along this one. A paused arm (the stop
        #   already acts: a continuation asked for again) brakes in both.
        braking = js.mode == "paused"
        now = (js.trajectory_time_s, js.trajectory_rate, js.trajectory_rate_accel or 0.0)
        period_s = self.follower.control_period_s
        limit = now
        while True:
            after = coast(path, *limit, 0.0, self.follower, period_s)
            if after[1] < cfg.splice_min_rate or after[0] >= times[-1]:
                break
            limit = after
        s_limit = limit[0]
        run_on_s = (math.ceil(state_age_ns * 1e-9 / period_s) + 1) * period_s
        at = coast(path, *now, 0.0 if braking else now[1], self.follower, run_on_s)
        lead_s = run_on_s
        seen = self._plan_round_trips_s
        round_trip_s = float(np.median(seen)) if seen else cfg.first_plan_round_trip_s
        wanted_s = state_age_ns * 1e-9 + cfg.splice_round_trip_factor * round_trip_s + period_s
        wanted_s = min(max(wanted_s, cfg.splice_lead_s), cfg.splice_lead_max_s)
        # As far along as wanted, but no later than s_limit: a plan that comes sooner than
        # feared is still in time.
        while lead_s < wanted_s - 1e-9:
            after = coast(path, *at, 0.0, self.follower, period_s)
            if after[0] > s_limit:
                break
            at, lead_s = after, lead_s + period_s
        at_s = at[0]
        k = int(np.searchsorted(times, at_s, side="right"))  # first point after the hand-over
        if (lead_s < cfg.splice_lead_s or at_s > s_limit or k >= len(times) - 2
                or (collision is not None and at_s >= times[collision.index])):
            return None
        q_at, velocity_at, _ = path.at(at_s)
        pose_at = kinematics.tcp_poses(self.model, q_at)
        rest_times = times[k:] - at_s
        keep = rest_times > 1e-6  # a point at the hand-over itself is the new start
        demo = demo_at_step(np.concatenate([[0.0], rest_times[keep]]),
                            np.vstack([pose_at, np.asarray(run.tcp_poses[k:])[keep]]), cfg.replan_dt_s)
        self._splice = Splice(trajectory=run.trajectory, tcp_poses=run.tcp_poses, index=run.index,
                              escape_end=run.escape_end, at_s=float(at_s), lead_s=lead_s)
        return PlanQuery(schemas.PlanRequest(
            kind="avoid", demo=demo, start=q_at, start_pose=pose_at, start_velocity=velocity_at,
            goal=demo.poses[-1], obstacles=list(obstacles.obstacles), dt=cfg.splice_dt_s,
            params=dict(run.request.params),
        ))

    def _ask_again_further_along(self, run: Run, js: schemas.JointState | None, obstacles: schemas.ObstacleSet | None,
                                 now_ns: int, why: str, state_age_ns: int = 0) -> list:
        """A continuation came too late or was refused: ask for one from further along the
        braking path while the arm still moves (the motion model predicts where), else plan
        again from rest."""
        query = None
        if js is not None and obstacles is not None:
            query = self._splice_query(run, js, state_age_ns, obstacles, self.last_collision)
        if query is None:
            self._log_event(now_ns, f"{why}: plan again from rest")
            self.state = "stopping"
            return []
        self._log_event(now_ns, f"{why}: ask again from {self._splice.at_s:.3f} s, further along the stop")
        return self._ask_for_plan(query, now_ns)

    def _ask_for_plan(self, query: PlanQuery, asked_ns: int) -> list:
        """Send ``query`` and await its answer; its round trip counts from ``asked_ns``."""
        self.state = "replanning"
        self._awaiting = "plan"
        self._plan_awaited = query.request
        self._plan_asked_ns = asked_ns
        return [query]

    def _path_of(self, trajectory: schemas.JointTrajectory) -> Path:
        """The motion model's path of ``trajectory`` (the last one's is kept: a reaction asks
        for it while the stop waits)."""
        if self._path_cache is None or self._path_cache[0] is not trajectory:
            self._path_cache = (trajectory, Path(np.asarray(trajectory.times, dtype=float),
                                                 np.asarray(trajectory.positions, dtype=float), self.model.limits))
        return self._path_cache[1]

    def _can_still_splice(self, splice: Splice, js: schemas.JointState | None) -> bool:
        """The arm is still on the spliced-from trajectory and moving: the bridge hands over at
        the splice point, or, when the arm has passed it, at once where the arm joins the
        continuation if that is close enough (SCHEMAS.md, Changes 38), and refuses otherwise
        (then :meth:`on_command_ack` asks again from further along)."""
        return (js is not None and js.trajectory_id == splice.trajectory.id and js.mode in ("executing", "paused")
                and bool(js.trajectory_rate))

    def _settle_stopped_splice(self, inputs: Inputs, run: Run, js: schemas.JointState) -> None:
        """A stop went out with a splice pending: the arm on the continuation means the bridge
        had handed over (the run keeps it); a state after the stop's answer still on the older
        trajectory means the stop came first (the run goes back to it)."""
        splice = self._splice
        if splice is None or not splice.stopped:
            return
        if js.trajectory_id == run.trajectory.id:
            self._splice = None
            self._log_event(inputs.now_ns, f"the stop met {run.trajectory.id!r} already handed over: it holds that")
        elif js.trajectory_id == splice.trajectory.id and self._awaiting != "stop" and self._after_stop_answered(inputs):
            self._restore_spliced_run()

    def _restore_spliced_run(self) -> None:
        """Back to the trajectory the arm is still on (a splice not handed over)."""
        splice, self._splice = self._splice, None
        if splice is not None and self.run is not None and self.run.trajectory is not splice.trajectory:
            self.run.trajectory, self.run.tcp_poses, self.run.index = splice.trajectory, splice.tcp_poses, splice.index
            self.run.escape_end = splice.escape_end
            self.run.replans -= 1
            self.stats.replans -= 1
            self.stats.splices -= 1

    def _progress(self, run: Run, js: schemas.JointState) -> int:
        if js.trajectory_id == run.trajectory.id and js.trajectory_index >= 0:
            # The bridge knows where it is on our trajectory: check from there, even if that
            # is behind an earlier state (a progress ahead of the arm would leave path unchecked).
            return min(js.trajectory_index, len(run.trajectory.times) - 1)
        return checks.progress_index(run.trajectory.positions, js.position, run.index, self.config.progress_window)

    def _finished(self, run: Run, js: schemas.JointState) -> bool:
        """The bridge reports the run's trajectory idle at its last point (no state of an older
        trajectory can: the run's id is never the one the bridge had when it was sent)."""
        return (
            js.mode == "idle"
            and js.trajectory_id == run.trajectory.id
            and js.trajectory_index >= len(run.trajectory.times) - 1
        )

    def _stopped_by_bridge(self, run: Run, js: schemas.JointState) -> bool:
        """The bridge holds the run's trajectory (or the one a splice leaves) in ``stopped``,
        at rest, and no command of ours is on its way that would change that."""
        if js.mode != "stopped" or not self._at_rest(js):
            return False
        if self._splice is not None and js.trajectory_id == self._splice.trajectory.id:
            return True  # the splice can never be handed over
        return self._awaiting == "" and js.trajectory_id == run.trajectory.id

    def _paused_by_bridge(self, run: Run, js: schemas.JointState) -> bool:
        """The bridge holds the run's trajectory paused while the monitor lets it run, and no
        stop of ours asked for it (an execute of ours it took, then paused, counts)."""
        return (js.mode == "paused" and js.trajectory_id == run.trajectory.id
                and self.state in ("clear", "avoiding", "escaping") and self._awaiting in ("", "execute"))

    def _missing_roles(self, alive: set[str], mode: str) -> list[str]:
        roles = REQUIRED_ROLES if mode in ("avoid", "avoid_ssm") else {k: v for k, v in REQUIRED_ROLES.items() if k != "planner"}
        if mode == "none":
            roles = {"robot": REQUIRED_ROLES["robot"]}
        return [role for role, names in roles.items() if not any(n in alive for n in names)]

    def _moving(self, js: schemas.JointState) -> bool:
        """Executing, or about to: an execute or resume of ours was taken (its answer comes
        before the bridge's state shows it), or a paused arm with a splice pending starts at the
        hand-over."""
        return js.mode == "executing" or self._awaiting in ("execute", "resume")

    def _acts_between_frames(self, inputs: Inputs, js: schemas.JointState) -> bool:
        """A joint state alone can move the avoidance on only when a stopping arm has come to
        rest or a plan retry has fallen due (the check is skipped otherwise: it would run at
        the bridge's rate while a plan is awaited, taking the CPU from the plan)."""
        if self.state == "stopping":
            return self._awaiting != "stop" and (self._at_rest(js) or self._splice_again)
        return self.state == "replanning" and self._awaiting != "plan" and inputs.now_ns >= self._next_plan_ns

    def _at_rest(self, js: schemas.JointState) -> bool:
        """Stopped and no longer decelerating (the bridge reports paused at once)."""
        return js.mode != "executing" and float(np.max(np.abs(js.velocity))) <= self.config.rest_speed_rad_s

    def _stop(self, reason: str) -> BridgeCommand:
        self.stats.stops += 1
        if self._splice is not None and self._awaiting in ("", "execute"):
            # The stop cancels a splice the bridge has not handed over, but it may have: the
            # states after the stop's answer tell (:meth:`_settle_stopped_splice`).
            self._splice.stopped = True
        elif self._awaiting == "plan":  # and a plan asked for: a new one starts where the arm rests
            self._splice = self._plan_awaited = None
            if self.state == "replanning":
                self.state = "stopping"
        self._awaiting = "stop"
        if not self.stats.first_stop_sent_ns:
            self.stats.first_stop_sent_ns = time.time_ns()
        return BridgeCommand(schemas.Command(action="stop", reason=reason))

    def _execute_again(self, inputs: Inputs, run: Run, js: schemas.JointState) -> list:
        """Send a run's first trajectory again after the bridge refused it, once
        ``replan_retry_s`` has passed and the arm rests where the trajectory starts (else the
        run is abandoned: the trajectory no longer fits the arm)."""
        if inputs.now_ns < run.execute_again_ns or js.mode == "executing":
            return []
        try:
            validate_trajectory(run.trajectory, self.model, js.position, self.limits)
        except ValueError as e:
            self._log_event(inputs.now_ns, f"the run's trajectory no longer starts at the arm ({e}): run abandoned")
            self.state, self.run = "idle", None
            return []
        self._log_event(inputs.now_ns, f"execute again (refused {run.execute_refusals} times)")
        self.state = "clear"
        self._awaiting = "execute"
        return [BridgeCommand(schemas.Command(action="execute", trajectory=run.trajectory,
                                              reason="monitor: execute request, sent again",
                                              speed_factor=self._execute_speed_factor(run)))]

    def _resume_if(self, js, run, allowed: bool, reason: str) -> list:
        if not allowed or js.mode != "paused" or js.trajectory_id != run.trajectory.id:
            return []
        self.stats.resumes += 1
        self._awaiting = "resume"
        self.state = ("escaping" if run.index < run.escape_end else "avoiding") if run.replans else "clear"
        self._stuck = ""
        self._log_event(js.stamp_ns, f"resume: {reason}")
        return [BridgeCommand(schemas.Command(action="resume", reason=reason))]

    def _note_first_reaction(self, obstacles: schemas.ObstacleSet, now_ns: int) -> None:
        if not self.stats.first_detection_source_ns:
            self.stats.first_detection_source_ns = obstacles.source_stamp_ns

    def _log_event(self, now_ns: int, text: str) -> None:
        log.info("%s", text)
        self.stats.events.append((now_ns, self.state, text))

    def _status(self, perception_age_ms: float | None) -> schemas.MonitorStatus:
        collision = None
        if self.last_collision is not None and self.run is not None:
            c = self.last_collision
            collision = schemas.CollisionInfo(
                index=int(c.index), link=c.link, obstacle_id=int(c.obstacle_id),
                distance_m=float(c.distance_along_path_m), point=np.asarray(c.point, dtype=float),
            )
        trajectory_id, index = (self.run.trajectory.id, self.run.index) if self.run else ("", -1)
        if self._foreign is not None:  # what is being stopped
            trajectory_id, index = self._foreign.trajectory_id, self._foreign.trajectory_index
        if len(self.stats.events) > self._events_seen:
            self._events_seen = len(self.stats.events)
            self._reason = (self.state, self.stats.events[-1][2])
        elif self._reason[0] != self.state:
            self._reason = ("", "")  # the state changed since: the text is about an earlier one
        return schemas.MonitorStatus(
            state=self.state,
            trajectory_id=trajectory_id,
            current_index=index,
            collision=collision,
            perception_age_ms=perception_age_ms,
            check_ms=self.last_check_ms,
            reason=self._stuck if self._stuck and self.state == "waiting" else (
                self._reason[1] if self._reason[0] == self.state else ""),
            **self._ssm_status(),
        )

    def _ssm_status(self) -> dict:
        """MonitorStatus's speed and separation fields: set while a run of mode ``ssm`` or
        ``avoid_ssm`` has been assessed, None otherwise."""
        if self.run is None or self.run.request.mode not in SSM_MODES or self.last_ssm is None:
            return {}
        return dict(separation_m=self.last_ssm.separation_m, protective_distance_m=self.last_ssm.protective_distance_m,
                    speed_factor=self._ssm_filter.factor)
