"""The monitor reacting while the arm still moves: stop, plan a continuation, splice it in.

The executive runs against the real bridge controller (follower, validation) over the fake UR,
on one simulated clock, with the real demo trajectory; the planner is a stand-in that answers
with the rest of the running path from the requested start (the obstacle is moved away before
the answer, so the answer passes the re-check). No Zenoh.
"""

from __future__ import annotations

import time
import types

import numpy as np
import pytest

import schemas
from services.bridge.base import SimulatedClock
from services.bridge.controller import BridgeConfig, BridgeController
from services.bridge.fakes import FakeUrRobot
from services.bridge.ur_rtde_bridge import UrRtdeArm, UrRtdeConfig
from services.common import collision, kinematics
from services.common.link_geometry import RobotCollisionModel
from services.common.motion import Path, coast, limit_ratios
from services.common.robot_model import load_robot
from services.monitor.executive import BridgeCommand, Executive, Inputs, MonitorConfig, PlanQuery
from services.monitor.scenarios import Box, load_demo_trajectory

ALIVE = {"sim", "perception", "planner"}
PERIOD_NS = 8_000_000
FRAME_TICKS = 4  # one obstacle frame every 4 control ticks (31 Hz)
BRIDGE = BridgeConfig()


@pytest.fixture(scope="module")
def world():
    model = load_robot()
    demo = load_demo_trajectory()
    return model, RobotCollisionModel(model), demo, kinematics.tcp_poses(model, demo.positions)


class BridgeCell:
    """The executive in front of a real bridge controller; the clock advances by ticks."""

    def __init__(self, world, bridge_config: BridgeConfig = BRIDGE, **config):
        self.model, collision_model, self.demo, self.tcp = world
        self.clock = SimulatedClock(float("inf"), start_ns=10**18)
        robot = FakeUrRobot(self.clock, initial_q_rad=self.demo.positions[0])
        arm = UrRtdeArm(UrRtdeConfig(host="fake-ur", retry_delay_s=0.0), modules=(robot.rtde_control, robot.rtde_receive),
                        sleep=lambda s: None)
        arm.connect()
        self.bridge = BridgeController(arm, self.model, bridge_config, source_alive=lambda s: True,
                                       source_heartbeat_age_ns=lambda: 0)
        self.ex = Executive(MonitorConfig(**config), self.model, collision_model,
                            bridge_config.follower_config(arm.control_period_s))
        self.states: list[schemas.JointState] = []
        self.sent: list[schemas.Command] = []
        self.plan_requests: list[schemas.PlanRequest] = []
        self.obstacles: list[schemas.Obstacle] = []
        self.frame_seq = 0
        self.tick()
        ack, actions = self.ex.start(schemas.ExecuteRequest(trajectory=self.demo), self.states[-1], self.clock.now_ns())
        assert ack.ok, ack.error
        self.carry_out(actions)

    def tick(self, commands=()):
        acks, state = self.bridge.tick(list(commands), stamp_ns=self.clock.now_ns())
        self.states.append(state)
        self.clock.sleep_until_ns(self.clock.now_ns() + PERIOD_NS)
        return acks

    def carry_out(self, actions) -> None:
        for action in actions:
            if isinstance(action, BridgeCommand):
                self.sent.append(action.command)
                (ack,) = self.tick([action.command])
                self.ex.on_command_ack(action.command, ack, self.clock.now_ns())
            elif isinstance(action, PlanQuery):
                self.plan_requests.append(action.request)

    def frame(self, state_age_ns: int | None = None, ticks: int = FRAME_TICKS) -> None:
        """A few control ticks, then one obstacle frame into the executive (``state_age_ns``:
        the newest state arrived that long ago, not at its stamp)."""
        for _ in range(ticks):
            self.tick()
        self.frame_seq += 1
        now = self.clock.now_ns()
        obstacle_set = schemas.ObstacleSet(seq=self.frame_seq, source_stamp_ns=now - 20_000_000, obstacles=self.obstacles)
        received_ns = None if state_age_ns is None else now - state_age_ns
        actions, self.status = self.ex.step(Inputs(now, self.states[-1], obstacle_set, True, set(ALIVE),
                                                   state_received_ns=received_ns))
        self.carry_out(actions)

    def answer(self, request: schemas.PlanRequest, kink_rad_s: float = 0.0) -> None:
        """The stand-in planner: the running path onward from the requested start, on the
        request's own timing (its demo is that path's TCP from the first point after it);
        ``kink_rad_s`` shifts the shoulder after the first point so that the first step
        moves it that much faster than the arm."""
        k = int(np.argmin(np.linalg.norm(self.tcp[:, :3] - request.demo.poses[1, :3], axis=1)))
        t = np.asarray(request.demo.times, dtype=float)
        # The demo is the path sampled at the plan's step from its point k on: the path there.
        path_times = np.asarray(self.demo.times) - self.demo.times[k] + t[1]
        # (on the bridge's motion model: the spline of the recording)
        spline = Path(path_times - path_times[0], np.asarray(self.demo.positions), self.model.limits)
        onward = np.array([spline.at(time_s - path_times[0])[0] for time_s in t[1:]])
        q = np.vstack([request.start, onward + np.array([kink_rad_s * t[1], 0, 0, 0, 0, 0])])
        response = schemas.PlanResponse(status="ok", path=schemas.CartesianPath(times=t, poses=kinematics.tcp_poses(self.model, q)),
                                        trajectory=schemas.JointTrajectory(times=t, positions=q), min_clearance_m=0.05)
        self.carry_out(self.ex.on_plan(response, schemas.ObstacleSet(obstacles=self.obstacles), self.states[-1],
                                       self.clock.now_ns()))

    def run_until_triggered(self, max_frames=400, state_age_ns: int | None = None) -> int:
        for _ in range(max_frames):
            self.frame(state_age_ns)
            if any(c.action == "stop" for c in self.sent):
                return len(self.states) - 1
        raise AssertionError(f"no stop; events {self.ex.stats.events}")


def fix_check_time(monkeypatch, check_s: float) -> None:
    """Every check the executive runs takes check_s on its clock: set, not measured, so that a
    cold first check on a busy machine does not change the leads a test sees."""
    from services.monitor import checks, executive

    clock = types.SimpleNamespace(s=0.0)
    check = checks.first_collision_ahead

    def timed(*args, **kwargs):
        clock.s += check_s
        return check(*args, **kwargs)

    monkeypatch.setattr(checks, "first_collision_ahead", timed)
    monkeypatch.setattr(executive, "time", types.SimpleNamespace(perf_counter=lambda: clock.s, time_ns=time.time_ns))


@pytest.fixture(autouse=True)
def steady_check_time(monkeypatch):
    fix_check_time(monkeypatch, 0.001)


def place_box_ahead(cell: BridgeCell, fraction=0.45) -> None:
    index = int(len(cell.demo.times) * fraction)
    cell.obstacles = [Box(7, np.full(3, 0.1), cell.tcp[index, :3]).as_obstacle()]


def test_a_tool_collision_is_answered_by_a_spliced_continuation_without_coming_to_rest(world):
    cell = BridgeCell(world)
    place_box_ahead(cell)
    trigger = cell.run_until_triggered()
    assert cell.ex.state == "replanning" and [c.action for c in cell.sent] == ["execute", "stop"]
    (request,) = cell.plan_requests
    assert cell.ex.config.plan_timeout_s_for(request) == MonitorConfig().plan_timeout_s == 2.0
    at_trigger = cell.states[trigger]
    assert at_trigger.mode == "paused" and 0.0 < at_trigger.trajectory_rate < 1.0
    # The continuation starts on the running path, ahead of the arm, with the path's velocity.
    times, positions = np.asarray(cell.demo.times), np.asarray(cell.demo.positions)
    splice_at_s, lead_s = cell.ex._splice.at_s, cell.ex._splice.lead_s
    # Before any plan: the state's age (a period here) + 1.25 x the guess of 40 ms + a period,
    # in whole periods, cut where the decelerating arm would fall below 5 % of the path's speed.
    assert 0.04 <= lead_s <= 0.008 + 1.25 * MonitorConfig().first_plan_round_trip_s + 2 * 0.008 + 1e-9
    assert splice_at_s > at_trigger.trajectory_time_s
    q_at, velocity_at, _ = Path(times, positions, cell.model.limits).at(splice_at_s)  # the bridge's motion model
    np.testing.assert_allclose(request.start, q_at, atol=1e-12)
    np.testing.assert_allclose(request.start_velocity, velocity_at, atol=1e-12)
    np.testing.assert_allclose(request.demo.poses[-1], cell.tcp[-1], atol=1e-12)
    # The rest of the 8 ms recording goes to the planner at 0.02 s, the plan at 0.01 s.
    step_s = MonitorConfig().replan_dt_s
    assert request.dt == MonitorConfig().splice_dt_s and np.all(np.diff(request.demo.times) > 0.0)
    assert abs(len(request.demo.times) - request.demo.times[-1] / step_s) <= 2
    np.testing.assert_allclose(request.demo.times[-1], times[-1] - splice_at_s, atol=1e-12)

    cell.tick()  # the planner takes a control period
    cell.obstacles = []
    cell.answer(request)
    splice = cell.sent[-1]
    assert splice.action == "execute" and splice.splice_from == "demo" and splice.splice_at_s == splice_at_s
    assert cell.ex.state == "avoiding" and cell.ex.stats.splices == 1
    while cell.states[-1].trajectory_id == "demo":
        cell.frame()
    handed_over = len(cell.states) - 1
    # The new motion starts within the lead (plus a frame of ticks, and the run-on of the
    # latest stop: a jerk-limited brake from the next tick gets there that much later) of the
    # stop, never at rest.
    assert (handed_over - trigger) * PERIOD_NS <= (lead_s + 2 * 0.008 + FRAME_TICKS * 0.008) * 1e9
    on_demo = [s.trajectory_rate for s in cell.states[trigger:handed_over + 1] if s.trajectory_id == "demo"]
    assert min(on_demo) >= 0.05  # splice_min_rate
    # After the hand-over the braking carries on until the ramp turns it (the acceleration is
    # continuous), but the arm never comes to rest.
    assert min(s.trajectory_rate for s in cell.states[trigger:handed_over + 1]) > 0.0
    assert cell.states[-1].trajectory_id == "demo~avoid1" and cell.states[-1].mode == "executing"
    # Through stop and hand-over the arm stays within the robot's velocity, acceleration and
    # jerk limits (finite differences of the positions the fake UR reached, a setpoint a tick).
    q = np.array([s.position for s in cell.states[trigger - 5:handed_over + 20]])
    assert max(limit_ratios(q, 0.008, cell.model.limits).values()) <= 1.0 + 1e-6
    for _ in range(600):
        cell.frame()
        if cell.ex.state == "idle":
            break
    assert cell.ex.state == "idle" and cell.states[-1].trajectory_id == "demo~avoid1"
    cell.tick()  # a state is measured at the start of its tick: the last setpoint shows next
    # (the fake UR coasts a few µrad on servoStop with the last step's speed)
    np.testing.assert_allclose(cell.states[-1].position, positions[-1], atol=1e-4)


def test_a_plan_a_little_late_for_its_hand_over_is_joined_at_once_where_the_arm_is(world):
    """The arm has passed the hand-over point, still braking, when the continuation comes: the
    monitor sends it anyway and the bridge hands over at once at the continuation's point
    nearest the arm (SCHEMAS Changes 38): spliced, never at rest, within the limits."""
    cell = BridgeCell(world, first_plan_round_trip_s=0.02)
    place_box_ahead(cell)
    cell.run_until_triggered()
    (first,) = cell.plan_requests
    first_at_s = cell.ex._splice.at_s
    while cell.states[-1].trajectory_time_s <= first_at_s + 0.01:  # the planner is slow: the arm passes it
        cell.tick()
    passed = cell.states[-1]
    assert passed.mode == "paused" and passed.trajectory_rate > 0.0
    cell.obstacles = []  # (so that the stand-in's answer passes the re-check)
    cell.answer(first)
    splice = cell.sent[-1]
    assert splice.splice_at_s == first_at_s and len(cell.plan_requests) == 1 and cell.ex.stats.splices == 1
    joined = cell.states[-1]  # the tick that carried the command
    assert joined.trajectory_id == "demo~avoid1" and joined.mode == "executing"
    # Joined about as far along the continuation as the arm had come past the hand-over point.
    past_s = passed.trajectory_time_s - first_at_s
    assert 0.5 * past_s < joined.trajectory_time_s < 2 * past_s + 0.02
    states_before = len(cell.states)
    for _ in range(100):
        cell.tick()
    # The braking at the hand-over turns into the ramp up without waiting: jerk-limited, the
    # low rate of a late join may touch 0 for a tick or two on the way, never more.
    rates = [s.trajectory_rate for s in cell.states[states_before - 1:]]
    assert sum(rate == 0.0 for rate in rates) <= 2 and rates[30] > joined.trajectory_rate
    q = np.array([s.position for s in cell.states[states_before - 40:]])
    assert max(limit_ratios(q, 0.008, cell.model.limits).values()) <= 1.0 + 1e-6


def test_a_plan_too_late_for_its_hand_over_is_asked_again_further_along_the_stop_and_spliced(world):
    """A late continuation the bridge will not join (here: it takes none, ``splice_late_tolerance_rad``
    0) is refused, and the monitor asks again from further along the stop."""
    cell = BridgeCell(world, bridge_config=BridgeConfig(splice_late_tolerance_rad=0.0), first_plan_round_trip_s=0.02)
    place_box_ahead(cell)
    cell.run_until_triggered()
    (first,) = cell.plan_requests
    first_at_s = cell.ex._splice.at_s
    while cell.states[-1].trajectory_time_s <= first_at_s:  # the planner is slow: the arm passes it
        cell.tick()
    assert cell.states[-1].mode == "paused" and cell.states[-1].trajectory_rate > 0.0
    cell.obstacles = []  # (so that the stand-in's answers pass the re-check)
    cell.answer(first)
    refusal = cell.sent[-1]
    assert refusal.splice_at_s == first_at_s
    place_box_ahead(cell)  # still in the way
    cell.frame(ticks=1)  # the next state
    cell.obstacles = []
    assert len(cell.plan_requests) == 2 and cell.ex.state == "replanning", cell.ex.stats.events
    assert any("bridge refused execute: cannot splice" in text and "past it" in text for _, _, text in cell.ex.stats.events)
    assert any("ask again from" in text for _, _, text in cell.ex.stats.events)
    second_at_s = cell.ex._splice.at_s
    assert second_at_s > cell.states[-1].trajectory_time_s > first_at_s
    # Asked for where the motion model says the braking arm will be: on the path, at its velocity.
    q_at, velocity_at, _ = Path(np.asarray(cell.demo.times), np.asarray(cell.demo.positions), cell.model.limits).at(second_at_s)
    np.testing.assert_allclose(cell.plan_requests[1].start, q_at, atol=1e-12)
    np.testing.assert_allclose(cell.plan_requests[1].start_velocity, velocity_at, atol=1e-12)
    cell.tick()
    cell.answer(cell.plan_requests[1])
    splice = cell.sent[-1]
    assert splice.splice_at_s == second_at_s and cell.ex.stats.splices == 1
    states_before = len(cell.states)
    while cell.states[-1].trajectory_id == "demo":
        cell.tick()
    # Handed over while still moving (never planned from rest), within the robot's limits.
    assert cell.states[-1].trajectory_id == "demo~avoid1" and cell.states[-1].mode == "executing"
    assert min(s.trajectory_rate for s in cell.states[states_before:]) > 0.0
    q = np.array([s.position for s in cell.states[states_before - 30:]])
    assert max(limit_ratios(q, 0.008, cell.model.limits).values()) <= 1.0 + 1e-6


@pytest.mark.parametrize("handed_over", [True, False])
def test_a_stop_sent_with_a_splice_pending_holds_the_trajectory_the_arm_is_on(world, handed_over):
    """The monitor stops again after sending a splice but before any state shows the hand-over.
    The bridge may have handed over already (it pauses on the continuation) or not (the stop
    cancels the splice, it pauses on the older trajectory): the states after the stop's answer
    tell which, and once the way is clear that one is resumed and the run finishes. (CI's
    box_crossing failure: the monitor kept the trajectory the arm had left, called the way
    clear and left the arm standing.)"""
    cell = BridgeCell(world)
    place_box_ahead(cell)
    cell.run_until_triggered()
    (request,) = cell.plan_requests
    cell.tick()
    cell.obstacles = []
    cell.answer(request)
    assert cell.sent[-1].splice_at_s is not None and cell.ex.state == "avoiding"
    before = cell.states[-1]
    while handed_over and cell.states[-1].trajectory_id == "demo":
        cell.tick()  # the bridge hands over; the monitor has not seen a state of it yet
    # A frame with the state from before the hand-over and a box on the continuation, 12 cm on.
    poses = np.asarray(cell.ex.run.tcp_poses)[:, :3]
    travelled_m = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses, axis=0), axis=1))])
    cell.obstacles = [Box(8, np.full(3, 0.06), poses[np.searchsorted(travelled_m, 0.12)]).as_obstacle()]
    now = cell.clock.now_ns()
    cell.carry_out(cell.ex.step(Inputs(now, before, schemas.ObstacleSet(seq=99, source_stamp_ns=now, obstacles=cell.obstacles),
                                       True, set(ALIVE), state_received_ns=now - 1_000_000))[0])
    assert cell.sent[-1].action == "stop", cell.ex.stats.events
    held = "demo~avoid1" if handed_over else "demo"
    assert cell.states[-1].trajectory_id == held
    cell.obstacles = []
    cell.frame()
    assert cell.ex.run.trajectory.id == held and cell.ex.stats.splices == int(handed_over)
    assert any("already handed over" in text for _, _, text in cell.ex.stats.events) == handed_over
    for _ in range(800):
        cell.frame()
        if cell.ex.state == "idle":
            break
    assert cell.ex.state == "idle", (cell.ex.state, [e[1:] for e in cell.ex.stats.events[-6:]], cell.states[-1])
    assert cell.states[-1].trajectory_id == held and cell.states[-1].mode == "idle"
    np.testing.assert_allclose(cell.states[-1].position, cell.demo.positions[-1], atol=1e-3)


def test_a_continuation_the_bridge_refuses_falls_back_to_a_plan_from_rest(world):
    cell = BridgeCell(world)
    place_box_ahead(cell)
    cell.run_until_triggered()
    (request,) = cell.plan_requests
    cell.obstacles = []
    cell.answer(request, kink_rad_s=0.3)  # its first step does not carry the arm's velocity on
    refused = cell.sent[-1]
    assert refused.splice_at_s is not None and cell.ex.state == "stopping"
    assert cell.ex.run.trajectory.id == "demo" and cell.ex.stats.splices == 0
    # (refused by the shared validation's acceleration limit, or by the splice's velocity check)
    assert any("bridge refused execute: trajectory 'demo~avoid1'" in text for _, _, text in cell.ex.stats.events)
    assert cell.states[-1].mode == "paused"  # resumable, not a latched safety stop
    # At rest, with the box gone, the original path simply resumes.
    place_box_ahead(cell)
    cell.obstacles = []
    for _ in range(100):
        cell.frame()
        if cell.sent[-1].action == "resume":
            break
    assert cell.sent[-1].action == "resume" and cell.ex.state == "clear"
    assert len(cell.plan_requests) == 1


def test_a_refused_continuation_is_asked_for_again_further_along_the_stop(world):
    """The bridge refuses a continuation while the arm still brakes and the box is still
    ahead: the monitor asks once more for one from further along the stop (not from rest),
    and that one is spliced in while the arm still moves."""
    cell = BridgeCell(world)
    place_box_ahead(cell)
    cell.run_until_triggered()
    (first,) = cell.plan_requests
    first_at_s = cell.ex._splice.at_s
    cell.obstacles = []  # (so that the stand-in's answer passes the re-check)
    cell.answer(first, kink_rad_s=0.3)
    assert cell.sent[-1].splice_at_s is not None and cell.ex.state == "stopping"
    place_box_ahead(cell)
    cell.frame()
    assert len(cell.plan_requests) == 2 and cell.ex.state == "replanning", cell.ex.stats.events[-3:]
    second = cell.plan_requests[1]
    assert second.start_velocity is not None and cell.ex._splice.at_s > first_at_s
    assert any("the bridge refused the continuation: ask again from" in text for _, _, text in cell.ex.stats.events)
    cell.obstacles = []
    cell.answer(second)
    assert cell.sent[-1].splice_at_s == cell.ex._splice.at_s and cell.ex.stats.splices == 1
    states_before = len(cell.states)
    while cell.states[-1].trajectory_id == "demo":
        cell.tick()
    assert cell.states[-1].trajectory_id == "demo~avoid1" and cell.states[-1].mode == "executing"
    assert min(s.trajectory_rate for s in cell.states[states_before:]) > 0.0  # never at rest


def test_near_rest_or_with_splicing_off_it_plans_from_rest(world):
    cell = BridgeCell(world, splice_lead_s=None)
    place_box_ahead(cell)
    cell.run_until_triggered()
    assert cell.ex.state == "stopping" and cell.plan_requests == []
    for _ in range(100):
        cell.frame()
        if cell.plan_requests:
            break
    (request,) = cell.plan_requests
    assert request.start_velocity is None
    np.testing.assert_allclose(request.start, cell.states[-1].position, atol=1e-9)
    # (the filtered stop ends within a control period, not on its tick: the last step is slow)
    assert np.all(np.abs(cell.states[-1].velocity) <= MonitorConfig().rest_speed_rad_s)
    # A plan from rest may take the whole-arm search's seconds: it is waited for longer, and
    # its round trip is not one a continuation's lead must cover.
    assert cell.ex.config.plan_timeout_s_for(request) == MonitorConfig().rest_plan_timeout_s == 6.0
    for _ in range(50):
        cell.tick()
    cell.obstacles = []  # (the stand-in's answer is the path it was on)
    cell.answer(request)
    assert cell.ex.state == "avoiding" and len(cell.ex._plan_round_trips_s) == 0, cell.ex.stats.events


def test_the_real_planner_answers_a_box_dropped_ahead_with_a_splice_the_bridge_accepts(world):
    """A box appears 0.2 m clear of the moving arm on its path; the real planner's continuation
    keeps the arm's velocity (the bridge would refuse a first step 0.1 rad/s off), is spliced
    in, and the arm then follows it clear of the box to the goal."""
    from services.planner import core

    model, collision_model, demo, tcp = world
    cell = BridgeCell(world)
    while cell.states[-1].trajectory_time_s < 2.2:
        cell.frame()
    spheres = collision_model.sphere_centers(cell.states[-1].position[None])[0]
    clear_of_arm = np.min(np.linalg.norm(spheres[None] - tcp[:, None, :3], axis=2) - collision_model.sphere_radii, axis=1)
    landing = cell.states[-1].trajectory_index + int(np.argmax(clear_of_arm[cell.states[-1].trajectory_index:] > 0.2))
    cell.obstacles = [Box(1, np.full(3, 0.1), tcp[landing, :3]).as_obstacle()]
    cell.run_until_triggered(max_frames=5)
    (request,) = cell.plan_requests
    response = core.plan(request, model, collision_model)
    assert response.status == "ok", response.message
    cell.carry_out(cell.ex.on_plan(response, schemas.ObstacleSet(obstacles=cell.obstacles), cell.states[-1], cell.clock.now_ns()))
    assert cell.sent[-1].splice_at_s is not None and cell.ex.stats.splices == 1, cell.ex.stats.events
    for _ in range(600):
        cell.frame()
        if cell.ex.state == "idle":
            break
    assert cell.ex.state == "idle" and cell.states[-1].trajectory_id == "demo~avoid1", cell.ex.stats.events
    before_hand_over = [s.trajectory_rate for s in cell.states if s.trajectory_id == "demo" and s.trajectory_time_s > 2.2]
    assert min(before_hand_over) >= 0.05  # it never came to rest (splice_min_rate)
    executed = np.array([s.position for s in cell.states])
    check = collision.check_trajectory(collision_model, executed, collision.prepare_obstacles(cell.obstacles), margin_m=0.0)
    assert check.first_hit is None and check.min_clearance_m > 0.02


def test_the_splice_lead_follows_the_measured_plan_round_trips_not_the_first_guess(world):
    cell = BridgeCell(world, first_plan_round_trip_s=0.1)
    place_box_ahead(cell, fraction=0.35)
    cell.run_until_triggered()
    asked_ns = cell.clock.now_ns()
    guessed_lead_s = cell.ex._splice.lead_s
    (request,) = cell.plan_requests
    cell.tick()  # the planner answers in a control period or two
    cell.obstacles = []
    cell.answer(request)
    round_trip_s = (cell.clock.now_ns() - asked_ns) * 1e-9 + 2 * PERIOD_NS * 1e-9  # an upper bound
    while cell.states[-1].trajectory_id == "demo":
        cell.frame()
    place_box_ahead(cell, fraction=0.6)  # short of the goal
    sent = len(cell.sent)
    for _ in range(400):
        cell.frame()
        if any(c.action == "stop" for c in cell.sent[sent:]):
            break
    assert len(cell.plan_requests) == 2 and cell.ex._splice is not None, (cell.ex.state, cell.ex.stats.events, [c.action for c in cell.sent])
    assert cell.ex._splice.lead_s <= max(0.04, 0.008 + 1.25 * round_trip_s + 0.008) + 0.008 + 1e-9  # whole periods
    assert cell.ex._splice.lead_s < guessed_lead_s  # the guess of 0.1 s asked for more


def test_an_older_state_moves_the_hand_over_on_by_its_age_and_it_is_reached_by_the_earliest_stop(world):
    splices = {}
    for age_ms in (0, 16):
        # A short first guess, so the lead stays short of where the braking arm gets too slow.
        cell = BridgeCell(world, first_plan_round_trip_s=0.02)
        place_box_ahead(cell)
        trigger = cell.run_until_triggered(state_age_ns=age_ms * 1_000_000)
        assert cell.ex._splice is not None, cell.ex.stats.events
        splices[age_ms] = cell.ex._splice
        state = cell.states[trigger - 1]  # the newest state the executive had (the same in both)
    # The state's age has gone by before the plan is asked for: the plan is given the same time,
    # so the lead counted from the state is that much longer (in whole control periods).
    assert splices[16].lead_s >= splices[0].lead_s + 0.016 - 0.008 - 1e-9
    assert splices[16].at_s > splices[0].at_s
    # However soon the stop acts, the arm still moves where it is handed over: braking from
    # the state at once, it passes the hand-over point at 5 % of the path's speed or more.
    path = Path(np.asarray(cell.demo.times), np.asarray(cell.demo.positions), cell.model.limits)
    s, rate, rate_accel = state.trajectory_time_s, state.trajectory_rate, 0.0
    while s < splices[16].at_s:
        s, rate, rate_accel = coast(path, s, rate, rate_accel, 0.0, cell.ex.follower, 0.008)
        assert rate >= 0.05


@pytest.mark.parametrize("settings, message", [
    ({"splice_round_trip_factor": 0.9}, "monitor.splice_round_trip_factor: expected >= 1, got 0.9"),
    ({"splice_lead_s": 0.2}, r"monitor.splice_lead_max_s: expected >= splice_lead_s \(0.2 s\), got 0.15"),
    ({"splice_min_rate": 0.0}, r"monitor.splice_min_rate: expected a share in \(0, 1\], got 0.0"),
])
def test_splice_settings_out_of_range_are_refused_with_the_reason(settings, message):
    with pytest.raises(ValueError, match=message):
        MonitorConfig(**settings)


def test_a_slow_check_of_the_triggering_frame_counts_in_the_lead(world, monkeypatch):
    """The arm moves on while the check runs (tens of ms in a slow spell of the host): the
    hand-over point moves on by the check's time, the plan keeps its time."""
    splices = {}
    for check_s in (0.0, 0.015):
        fix_check_time(monkeypatch, check_s)
        cell = BridgeCell(world, first_plan_round_trip_s=0.02)
        place_box_ahead(cell, fraction=0.4)
        cell.run_until_triggered()
        assert cell.ex._splice is not None, cell.ex.stats.events
        assert cell.ex.last_check_ms == pytest.approx(check_s * 1e3)
        splices[check_s] = cell.ex._splice
        monkeypatch.undo()
    fast, slow = splices[0.0], splices[0.015]
    assert slow.lead_s >= fast.lead_s + 0.015 - 0.008 - 1e-9  # in whole control periods
    assert slow.at_s > fast.at_s
