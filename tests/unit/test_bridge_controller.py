"""The bridge controller over the real UR adapter and fake RTDE objects: Acks, modes, safety."""

import importlib.util
import re

import numpy as np
import pytest

import schemas
from services.bridge.base import SimulatedClock
from services.bridge.controller import BridgeConfig, BridgeController
from services.bridge.fakes import READY_Q_RAD, FakeUrRobot
from services.bridge.ur_rtde_bridge import UrRtdeArm, UrRtdeConfig, import_ur_rtde
from services.common import kinematics
from services.common.heartbeat import ControlSilence, Freshness
from services.common.motion import Path, coast, limit_ratios
from services.common.robot_model import load_robot

MODEL = load_robot()
PERIOD_NS = 8_000_000
CONFIG = BridgeConfig(stop_decel_rad_s2=4.0)
DELTA = np.array([0.4, -0.2, 0.3, 0.2, -0.4, 0.6])  # rad over the ramp


class Cell:
    """A fake UR behind UrRtdeArm, a controller, and a simulated clock ticked by hand.

    The command source is alive and sends a heartbeat stamped with the clock every tick
    until ``beating`` is cleared (``heartbeat_stamp_ns`` overrides the stamp). Its arrival is
    timed on a fake real-time clock ``wall_ns`` that advances ``wall_step_ns`` per tick, as
    the node's ``ControlSilence`` does it."""

    def __init__(self, config=CONFIG, **robot_options):
        self.clock = SimulatedClock(float("inf"), start_ns=0)
        self.robot = FakeUrRobot(self.clock, **robot_options)
        self.arm = UrRtdeArm(
            UrRtdeConfig(host="fake-ur", retry_delay_s=0.0),
            modules=(self.robot.rtde_control, self.robot.rtde_receive),
            sleep=lambda s: None,
        )
        self.arm.connect()
        self.alive = {"monitor"}
        self.beating = True
        self.heartbeat_stamp_ns = None
        self.wall_ns = 0
        self.wall_step_ns = PERIOD_NS
        self.heartbeat = Freshness(lambda: self.wall_ns)
        self.silence = ControlSilence(self.heartbeat, PERIOD_NS)
        self.controller = BridgeController(self.arm, MODEL, config, source_alive=lambda s: s in self.alive,
                                           source_heartbeat_age_ns=self.silence.silence_ns)
        self.states = []

    def tick(self, *commands):
        if self.beating:
            stamp_ns = self.clock.now_ns() if self.heartbeat_stamp_ns is None else self.heartbeat_stamp_ns
            self.heartbeat.observe(stamp_ns)
        self.silence.tick()
        acks, state = self.controller.tick(list(commands), stamp_ns=self.clock.now_ns())
        self.states.append(state)
        self.clock.sleep_until_ns(self.clock.now_ns() + PERIOD_NS)
        self.wall_ns += self.wall_step_ns
        return acks[0] if len(acks) == 1 else acks

    def run(self, ticks):
        for _ in range(ticks):
            self.tick()
        return self.states[-1]

    def run_until(self, predicate, max_ticks=5000):
        for _ in range(max_ticks):
            self.tick()
            if predicate(self.states[-1]):
                return self.states[-1]
        raise AssertionError(f"condition not reached in {max_ticks} ticks; last mode {self.states[-1].mode}")

    def positions(self):
        return np.array([s.position for s in self.states])


def ramp(start=READY_Q_RAD, duration_s=2.0, dt=0.01, trajectory_id="ramp"):
    times = np.arange(0.0, duration_s + 1e-9, dt)
    u = times / duration_s
    shape = 3 * u**2 - 2 * u**3  # starts and ends at rest
    return schemas.JointTrajectory(id=trajectory_id, times=times, positions=np.asarray(start) + shape[:, None] * DELTA)


def execute(trajectory):
    return schemas.Command(action="execute", trajectory=trajectory)


def command(action):
    return schemas.Command(action=action)


def test_execute_reaches_the_final_joints_and_reports_progress():
    cell = Cell()
    trajectory = ramp()
    ack = cell.tick(execute(trajectory))
    assert ack.ok and ack.error == ""
    assert cell.states[-1].mode == "executing" and cell.states[-1].trajectory_id == "ramp"
    cell.run_until(lambda s: s.mode == "idle")
    final = cell.run(1)  # a state is measured at the start of its tick: the last setpoint shows next
    np.testing.assert_allclose(final.position, trajectory.positions[-1], atol=1e-9)
    assert final.trajectory_id == "ramp" and final.trajectory_index == len(trajectory.times) - 1
    indices = [s.trajectory_index for s in cell.states]
    assert indices == sorted(indices) and len(set(indices)) > 100  # the index advances monotonically
    np.testing.assert_allclose(final.tcp_pose, kinematics.tcp_poses(MODEL, final.position), atol=1e-12)
    assert cell.robot.calls[-1] == "servoStop(4)"  # servo mode ended once at rest


def test_invalid_trajectory_gets_an_error_ack_and_nothing_moves():
    cell = Cell()
    trajectory = ramp()
    trajectory.positions[30, 1] = np.nan
    ack = cell.tick(execute(trajectory))
    assert not ack.ok and "positions[30] shoulder_lift_joint is nan" in ack.error
    cell.run(50)
    np.testing.assert_array_equal(cell.positions(), np.tile(READY_Q_RAD, (51, 1)))
    assert {s.mode for s in cell.states} == {"idle"}


@pytest.mark.parametrize("mutate, message", [
    (lambda t: t.positions.__setitem__((slice(None), 2), np.linspace(1.5708, 3.5, len(t.times))), "outside the joint limits"),
    (lambda t: t.positions.__setitem__((slice(100, None), 0), t.positions[100:, 0] + 0.1), "rad/s, above the allowed"),
    (lambda t: t.positions.__setitem__(slice(None), t.positions + 0.05), "the trajectory must start where the arm is"),
])
def test_every_validation_rule_refuses_without_motion(mutate, message):
    cell = Cell()
    trajectory = ramp()
    mutate(trajectory)
    ack = cell.tick(execute(trajectory))
    assert not ack.ok and message in ack.error
    cell.run(20)
    np.testing.assert_array_equal(cell.states[-1].position, READY_Q_RAD)


def test_stop_holds_within_the_bound_and_resume_finishes():
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(120)  # near the middle of the ramp, at speed
    at_stop = cell.states[-1]
    speed = np.abs(at_stop.velocity)
    assert cell.tick(command("stop")).ok
    assert cell.states[-1].mode == "paused"
    rest = cell.run_until(lambda s: np.all(s.velocity == 0.0))
    stop_ticks = len(cell.states) - cell.states.index(at_stop) - 1
    # The rate brakes at stop_decel_rad_s2 per joint with its jerk ramp (a/j more), then the
    # setpoint filter settles within its lookahead (services/common/motion.py).
    settle_s = CONFIG.stop_decel_rad_s2 / CONFIG.ramp_jerk_rad_s3 + CONFIG.follower_config(0.008).lookahead_s
    assert stop_ticks <= np.ceil((speed.max() / CONFIG.stop_decel_rad_s2 + settle_s) / 0.008) + 2
    distance = np.abs(rest.position - at_stop.position)
    assert np.all(distance <= speed * speed.max() / (2 * CONFIG.stop_decel_rad_s2) + speed * (settle_s + 0.008 * 2) + 1e-9)
    held = cell.run(100)
    np.testing.assert_array_equal(held.position, rest.position)  # holds
    assert held.mode == "paused" and 0 < held.trajectory_index < len(trajectory.times) - 1

    assert cell.tick(command("resume")).ok
    cell.run_until(lambda s: s.mode == "idle")
    final = cell.run(1)
    np.testing.assert_allclose(final.position, trajectory.positions[-1], atol=1e-9)
    # The arm (the fake UR reaches each setpoint) keeps within the robot's limits throughout.
    assert max(limit_ratios(cell.positions(), 0.008, MODEL.limits).values()) <= 1.0 + 1e-6


def test_command_source_vanishing_stops_the_arm_for_good():
    cell = Cell()
    cell.tick(execute(ramp()))
    cell.run(100)
    cell.alive.clear()
    state = cell.run(1)
    assert state.mode == "stopped"
    rest = cell.run_until(lambda s: np.all(s.velocity == 0.0), max_ticks=200)
    assert rest.mode == "stopped"
    ack = cell.tick(command("resume"))
    assert not ack.ok and "command source 'monitor' vanished" in ack.error
    cell.alive.add("monitor")
    assert not cell.tick(command("resume")).ok  # a safety stop is never resumed
    assert cell.tick(execute(ramp(start=rest.position, trajectory_id="replan"))).ok


def test_execute_refused_while_the_command_source_is_absent():
    cell = Cell()
    cell.alive.clear()
    ack = cell.tick(execute(ramp()))
    assert not ack.ok and "command source 'monitor' is not alive" in ack.error
    assert cell.run(10).mode == "idle"


def test_a_stale_heartbeat_pauses_an_executing_arm_until_the_source_resumes_it():
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(100)
    cell.beating = False  # the last heartbeat arrived at the start of the last tick
    silent = [cell.tick() or cell.states[-1] for _ in range(14)]
    # 100 ms = 12.5 ticks: executing while the newest heartbeat is 8 ... 96 ms old, stopping at 104 ms
    assert [s.mode for s in silent[:12]] == ["executing"] * 12
    assert silent[12].mode == "paused" and silent[13].mode == "paused"
    assert cell.controller.follower.reason == (
        "no heartbeat from the command source 'monitor' within 100 ms (the newest 104 ms ago)")
    rest = cell.run_until(lambda s: np.all(s.velocity == 0.0), max_ticks=200)
    speeds = [np.abs(s.velocity).max() for s in cell.states[cell.states.index(silent[13]):]]
    assert np.all(np.diff(speeds) <= 1e-9)  # braking from the tick it was noticed
    ack = cell.tick(command("resume"))
    assert not ack.ok and re.fullmatch(
        r"cannot resume: no heartbeat from the command source 'monitor' within 100 ms \(the newest \d+ ms ago\); "
        r"it must stay up and keep publishing while its trajectory runs", ack.error), ack.error
    ack = cell.tick(execute(ramp(start=rest.position, trajectory_id="other")))
    assert not ack.ok and ack.error.startswith("cannot execute: no heartbeat from the command source 'monitor'")
    cell.beating = True
    held = cell.run(50)  # a fresh heartbeat alone moves nothing
    np.testing.assert_array_equal(held.position, rest.position)
    assert held.mode == "paused" and held.trajectory_id == "ramp"
    assert cell.tick(command("resume")).ok
    cell.run_until(lambda s: s.mode == "idle")
    np.testing.assert_allclose(cell.run(1).position, trajectory.positions[-1], atol=1e-9)


def test_a_paused_arm_whose_source_vanishes_is_stopped_for_good():
    cell = Cell()
    cell.tick(execute(ramp()))
    cell.run(100)
    cell.beating = False
    assert cell.run_until(lambda s: s.mode != "executing", max_ticks=20).mode == "paused"
    cell.alive.clear()
    assert cell.run(1).mode == "stopped"
    cell.alive.add("monitor")
    cell.beating = True
    cell.run(5)
    ack = cell.tick(command("resume"))
    assert not ack.ok and "nothing to resume in mode stopped" in ack.error


def test_fresh_heartbeats_keep_the_arm_executing():
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    for i in range(len(trajectory.times) * 2):
        cell.beating = i % 12 == 0  # every 96 ms
        cell.tick()
        if cell.states[-1].mode != "executing":
            break
    assert cell.states[-1].mode == "idle" and {s.mode for s in cell.states[:-1]} == {"executing"}
    np.testing.assert_allclose(cell.run(1).position, trajectory.positions[-1], atol=1e-9)


def test_a_heartbeat_whose_stamp_does_not_advance_is_no_heartbeat():
    cell = Cell()
    cell.tick(execute(ramp()))
    cell.run(50)
    cell.heartbeat_stamp_ns = cell.clock.now_ns() - PERIOD_NS  # the last tick's, repeated every tick
    state = cell.run_until(lambda s: s.mode != "executing", max_ticks=50)
    assert state.mode == "paused" and len(cell.states) == 51 + 13
    assert "no heartbeat from the command source 'monitor' within 100 ms" in cell.controller.follower.reason


def test_a_stall_of_the_bridge_itself_is_not_the_sources_silence():
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(50)
    cell.beating = False
    cell.wall_ns += 300_000_000  # the bridge's process was not scheduled: no tick, nothing received
    assert cell.run(2).mode == "executing"  # 300 ms old in real time, but only 2 ticks since
    cell.beating = True  # what came meanwhile is read
    cell.run_until(lambda s: s.mode != "executing")
    assert cell.states[-1].mode == "idle"
    np.testing.assert_allclose(cell.run(1).position, trajectory.positions[-1], atol=1e-9)


def test_a_burst_of_ticks_is_not_silence_until_real_time_passes_too():
    cell = Cell()
    cell.tick(execute(ramp()))
    cell.run(50)
    cell.beating = False
    cell.wall_step_ns = 0  # a simulated clock catching up: ticks without real time passing
    assert cell.run(30).mode == "executing"  # 240 ms of ticks, 0 ms of real time
    cell.wall_step_ns = PERIOD_NS
    silent = [cell.tick() or cell.states[-1].mode for _ in range(14)]
    assert silent == ["executing"] * 12 + ["paused"] * 2  # now real time too: stopped at 104 ms
    assert cell.controller.follower.reason == (
        "no heartbeat from the command source 'monitor' within 100 ms (the newest 104 ms ago)")


def test_execute_refused_before_the_first_heartbeat():
    cell = Cell(config=BridgeConfig(command_source_max_silence_ms=250.0))
    cell.beating = False
    ack = cell.tick(execute(ramp()))
    assert not ack.ok and ack.error == (
        "cannot execute: no heartbeat from the command source 'monitor' within 250 ms (none received yet); "
        "it must stay up and keep publishing while its trajectory runs")
    assert cell.run(10).mode == "idle"


def test_a_paused_arm_stays_paused_without_heartbeat_and_resumes_only_with_one():
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(100)
    cell.tick(command("stop"))
    cell.beating = False
    rest = cell.run_until(lambda s: np.all(s.velocity == 0.0), max_ticks=200)
    held = cell.run(50)
    assert held.mode == "paused"
    np.testing.assert_array_equal(held.position, rest.position)
    ack = cell.tick(command("resume"))
    assert not ack.ok and "cannot resume: no heartbeat from the command source 'monitor'" in ack.error
    assert cell.states[-1].mode == "paused"
    cell.beating = True
    assert cell.tick(command("resume")).ok
    cell.run_until(lambda s: s.mode == "idle")
    np.testing.assert_allclose(cell.run(1).position, trajectory.positions[-1], atol=1e-9)


def test_heartbeat_limit_must_be_positive():
    with pytest.raises(ValueError, match="command_source_max_silence_ms: expected > 0, got 0"):
        BridgeConfig(command_source_max_silence_ms=0)


def test_a_rejected_command_while_moving_stops_the_arm():
    cell = Cell()
    cell.tick(execute(ramp()))
    cell.run(100)
    bad = ramp(start=cell.states[-1].position)
    bad.positions[5, 4] = np.inf
    ack = cell.tick(execute(bad))
    assert not ack.ok and "wrist_2_joint is inf" in ack.error
    assert cell.states[-1].mode == "stopped"
    assert "rejected execute" in cell.controller.follower.reason
    rest = cell.run_until(lambda s: np.all(s.velocity == 0.0), max_ticks=200)
    assert rest.trajectory_id == "ramp"  # the old one was stopped, the bad one never started


def test_freedrive_records_motion_and_ends_in_idle():
    cell = Cell()
    assert cell.tick(command("freedrive_on")).ok
    assert cell.robot.teach and "teachMode" in cell.robot.calls
    state = cell.run(125)
    assert state.mode == "freedrive" and state.trajectory_id == "" and state.trajectory_index == -1
    assert np.max(np.abs(state.position - READY_Q_RAD)) > 0.1  # the hand moved it
    assert not cell.tick(execute(ramp(start=state.position))).ok  # no execution in free-drive
    assert cell.tick(command("freedrive_off")).ok
    assert not cell.robot.teach and cell.states[-1].mode == "idle"


def test_freedrive_refused_while_executing_stops_the_arm():
    cell = Cell()
    cell.tick(execute(ramp()))
    cell.run(50)
    ack = cell.tick(command("freedrive_on"))
    assert not ack.ok and "while moving" in ack.error
    assert cell.states[-1].mode == "stopped" and not cell.robot.teach


def test_protective_stop_latches_fault():
    cell = Cell()
    cell.tick(execute(ramp()))
    cell.run(50)
    cell.robot.protective_stop()
    state = cell.run(1)
    assert state.mode == "fault"
    assert cell.controller.follower.reason == "arm: protective stop"
    ack = cell.tick(execute(ramp(start=state.position)))
    assert not ack.ok and "fault (arm: protective stop)" in ack.error
    assert cell.run(10).mode == "fault"


def test_lost_connection_is_a_fault():
    cell = Cell()
    cell.robot.disconnect_robot()
    assert cell.run(1).mode == "fault"
    assert cell.controller.follower.reason == "arm: RTDE connection to fake-ur lost"


def test_an_internal_error_faults_and_answers_the_remaining_commands():
    cell = Cell()
    cell.tick(execute(ramp()))

    def broken(q_rad):
        raise RuntimeError("servo link broken")

    cell.arm.servo = broken
    acks = cell.tick(command("stop"), command("resume"))
    assert acks[0].ok  # handled before the error
    assert cell.states[-1].mode == "fault"
    assert "internal error: RuntimeError: servo link broken" in cell.controller.follower.reason
    acks = cell.tick(command("resume"), command("stop"))
    assert not acks[0].ok and acks[1].ok  # stop is always accepted


def test_connection_is_retried_then_fails_naming_the_host():
    clock = SimulatedClock(float("inf"), start_ns=0)
    robot = FakeUrRobot(clock, fail_connects=2)
    sleeps = []
    arm = UrRtdeArm(UrRtdeConfig(host="10.0.0.7", connect_attempts=3), (robot.rtde_control, robot.rtde_receive), sleeps.append)
    arm.connect()
    assert len(sleeps) == 2 and robot.connected

    robot = FakeUrRobot(clock, fail_connects=5)
    arm = UrRtdeArm(UrRtdeConfig(host="10.0.0.7", connect_attempts=3), (robot.rtde_control, robot.rtde_receive), lambda s: None)
    with pytest.raises(ConnectionError, match="UR at 10.0.0.7: no RTDE connection after 3 attempts") as info:
        arm.connect()
    assert isinstance(info.value.__cause__, RuntimeError)


@pytest.mark.skipif(importlib.util.find_spec("rtde_control") is not None, reason="ur_rtde is installed")
def test_missing_ur_rtde_says_how_to_install_it():
    with pytest.raises(ImportError, match=r"pip install 'swerve\[real\]'"):
        import_ur_rtde()


def spliced(cell, trajectory, at_s, bend=np.array([0.0, 0.3, -0.3, 0.0, 0.0, 0.0]), trajectory_id="avoid"):
    """An execute that leaves `trajectory` at `at_s` with its velocity there and bends away."""
    times = np.asarray(trajectory.times)
    q_at = np.array([np.interp(at_s, times, trajectory.positions[:, j]) for j in range(6)])
    k = int(np.searchsorted(times, at_s, side="right") - 1)
    velocity = (trajectory.positions[k + 1] - trajectory.positions[k]) / (times[k + 1] - times[k])
    t = np.arange(0.0, 1.0 + 1e-9, 0.01)[:, None]  # 1 s long: t is also the share of it
    positions = q_at + t * velocity * (1 - t) ** 2 + (3 * t**2 - 2 * t**3) * bend * 0.5
    return schemas.Command(action="execute", trajectory=schemas.JointTrajectory(id=trajectory_id, times=t[:, 0], positions=positions),
                           splice_from=trajectory.id, splice_at_s=at_s)


@pytest.mark.parametrize("speed_share", [1.0, 0.8])
def test_a_splice_during_the_stop_hands_over_without_a_velocity_jump(speed_share):
    """A continuation with the path's velocity, or with 0.8 of it along the same direction
    (the follower then walks it 1/0.8 as fast)."""
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(100)
    assert cell.tick(command("stop")).ok
    state = cell.states[-1]
    assert state.mode == "paused" and 0.0 < state.trajectory_rate < 1.0
    # Where the braking arm has slowed well below 0.8 of the path's speed, before its rest.
    path = Path(np.asarray(trajectory.times), np.asarray(trajectory.positions), MODEL.limits)
    now = (state.trajectory_time_s, state.trajectory_rate, state.trajectory_rate_accel)
    rest_s = coast(path, *now, 0.0, CONFIG.follower_config(0.008), float("inf"))[0]
    command_sent = spliced(cell, trajectory, now[0] + 0.6 * (rest_s - now[0]))
    command_sent.trajectory.times = command_sent.trajectory.times / speed_share
    ack = cell.tick(command_sent)
    assert ack.ok, ack.error
    assert cell.states[-1].trajectory_id == "ramp" and cell.states[-1].mode == "paused"
    assert cell.run_until(lambda s: s.trajectory_id == "avoid").mode == "executing"
    cell.run_until(lambda s: s.mode == "idle")
    final = cell.run(1)
    np.testing.assert_allclose(final.position, command_sent.trajectory.positions[-1], atol=1e-9)
    # Position, velocity and acceleration continuous through the hand-over: within the limits.
    assert max(limit_ratios(cell.positions(), 0.008, MODEL.limits).values()) <= 1.0 + 1e-6


@pytest.mark.parametrize("excess, accepted", [(0.02, True), (0.5, False)])
def test_a_splice_the_braking_arm_reaches_faster_than_it_starts_is_taken_within_the_tolerance(excess, accepted):
    """The continuation's timing eased in, so it starts at a share of the path's speed a little
    below the braking arm's there: the follower takes it at its own speed, a velocity step
    within the bridge's splice tolerance (accepted, within the limits, finished); a step beyond
    it is refused, saying so (the reaction bench: 3 of 50 reactions planned from rest after a
    refusal for 0.74 against 0.71)."""
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(100)
    assert cell.tick(command("stop")).ok
    at_s = cell.states[-1].trajectory_time_s + 0.05
    rate_there = cell.controller.follower.check_splice_point(at_s)
    share = rate_there - excess
    assert 0.0 < share < rate_there < 1.0
    command_sent = spliced(cell, trajectory, at_s)
    command_sent.trajectory.times = command_sent.trajectory.times / share
    path = Path(np.asarray(trajectory.times), np.asarray(trajectory.positions), MODEL.limits)
    step_rad_s = float(np.max(np.abs((rate_there - share) * path.at(at_s)[1])))
    assert (step_rad_s <= CONFIG.splice_velocity_tolerance_rad_s) == accepted
    ack = cell.tick(command_sent)
    if not accepted:
        assert not ack.ok and "would change speed by" in ack.error and "tolerance 0.1 rad/s" in ack.error, ack.error
        assert cell.states[-1].mode == "paused" and cell.states[-1].trajectory_id == "ramp"
        return
    assert ack.ok, ack.error
    assert cell.run_until(lambda s: s.trajectory_id == "avoid").mode == "executing"
    cell.run_until(lambda s: s.mode == "idle")
    np.testing.assert_allclose(cell.run(1).position, command_sent.trajectory.positions[-1], atol=1e-9)
    assert max(limit_ratios(cell.positions(), 0.008, MODEL.limits).values()) <= 1.0 + 1e-6


@pytest.mark.parametrize("mutate, message", [
    (lambda c: setattr(c, "splice_from", "other"), "cannot splice onto 'other'"),
    (lambda c: c.trajectory.positions.__setitem__(slice(None), c.trajectory.positions + 0.05), "must start where the arm is"),
    # 0.12 rad/s faster on every joint from the start: no acceleration inside the trajectory
    # (the shared validation passes it), but a velocity jump at the hand-over.
    (lambda c: c.trajectory.positions.__setitem__(slice(None), c.trajectory.positions + 0.12 * c.trajectory.times[:, None]),
     "rad/s × 1.00 (tolerance 0.1 rad/s)"),
])
def test_a_refused_splice_pauses_the_arm_resumably(mutate, message):
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(100)
    command_sent = spliced(cell, trajectory, cell.states[-1].trajectory_time_s + 0.1)
    mutate(command_sent)
    ack = cell.tick(command_sent)
    assert not ack.ok and message in ack.error
    assert cell.states[-1].mode == "paused" and cell.states[-1].trajectory_id == "ramp"
    cell.run_until(lambda s: np.all(s.velocity == 0.0), max_ticks=200)
    assert cell.tick(command("resume")).ok
    cell.run_until(lambda s: s.mode == "idle")
    np.testing.assert_allclose(cell.run(1).position, trajectory.positions[-1], atol=1e-9)


@pytest.mark.parametrize("passed_s, accepted", [(0.02, True), (0.3, False)])
def test_a_splice_the_braking_arm_has_passed_is_joined_at_once_when_it_is_close(passed_s, accepted):
    """The continuation comes after the arm passed its hand-over point (SCHEMAS Changes 38):
    a little late, the arm joins it at once at its nearest point (executing, within the
    limits, finished at its end); far past, its nearest point is too far from the arm: refused,
    saying how far, and the arm pauses resumably on its trajectory."""
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(100)
    assert cell.tick(command("stop")).ok
    cell.run(2)
    braking = cell.states[-1]
    assert braking.mode == "paused" and braking.trajectory_rate > 0.0
    command_sent = spliced(cell, trajectory, braking.trajectory_time_s - passed_s)
    ack = cell.tick(command_sent)
    if not accepted:
        assert not ack.ok and "past it" in ack.error and "rad from the new trajectory's nearest point" in ack.error, ack.error
        assert "(tolerance 0.005 rad)" in ack.error
        rest = cell.run_until(lambda s: np.all(s.velocity == 0.0), max_ticks=200)
        assert rest.mode == "paused" and rest.trajectory_id == "ramp"
        assert cell.tick(command("resume")).ok
        cell.run_until(lambda s: s.mode == "idle")
        np.testing.assert_allclose(cell.run(1).position, trajectory.positions[-1], atol=1e-9)
        return
    assert ack.ok, ack.error
    joined = cell.states[-1]
    assert joined.trajectory_id == "avoid" and joined.mode == "executing"
    assert 0.5 * passed_s < joined.trajectory_time_s < 2 * passed_s  # about as far along as the arm had come past
    cell.run_until(lambda s: s.mode == "idle")
    np.testing.assert_allclose(cell.run(1).position, command_sent.trajectory.positions[-1], atol=1e-9)
    assert max(limit_ratios(cell.positions(), 0.008, MODEL.limits).values()) <= 1.0 + 1e-6


def test_a_bridge_that_joins_no_late_splice_refuses_one_just_past():
    cell = Cell(BridgeConfig(stop_decel_rad_s2=4.0, splice_late_tolerance_rad=0.0))
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(100)
    assert cell.tick(command("stop")).ok
    ack = cell.tick(spliced(cell, trajectory, cell.states[-1].trajectory_time_s - 0.001))
    assert not ack.ok and "past it" in ack.error and "(tolerance 0.0 rad)" in ack.error, ack.error
    assert cell.states[-1].mode == "paused" and cell.states[-1].trajectory_id == "ramp"


def test_a_splice_at_rest_is_refused_and_moves_nothing():
    cell = Cell()
    trajectory = ramp()
    cell.tick(execute(trajectory))
    cell.run(60)
    cell.tick(command("stop"))
    rest = cell.run_until(lambda s: np.all(s.velocity == 0.0), max_ticks=200)
    ack = cell.tick(spliced(cell, trajectory, rest.trajectory_time_s + 0.05))
    assert not ack.ok and "at rest" in ack.error
    held = cell.run(20)
    np.testing.assert_array_equal(held.position, rest.position)
    assert held.mode == "paused"


def test_the_tracking_tolerance_per_joint_moves_the_tool_at_most_the_distance_at_any_pose():
    from services.bridge.controller import tracking_tolerances_rad
    from services.common import kinematics
    from services.common.robot_model import RobotConfig, load_robot

    model = load_robot(RobotConfig())
    tolerance_rad = tracking_tolerances_rad(model, 0.03)
    assert np.all(np.diff(tolerance_rad) > 0)  # the further out a joint, the shorter its lever
    rng = np.random.default_rng(7)
    worst_m = 0.0
    for q in rng.uniform(-np.pi, np.pi, size=(200, 6)):
        for j in range(6):
            turned = q.copy()
            turned[j] += tolerance_rad[j]
            moved = kinematics.tcp_poses(model, np.stack([q, turned]))
            worst_m = max(worst_m, float(np.linalg.norm(moved[1, :3] - moved[0, :3])))
    assert 0.01 < worst_m <= 0.03
