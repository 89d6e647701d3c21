"""The monitor's state machine on the real demo trajectory, with scripted inputs (no Zenoh)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import schemas
from services.common import kinematics
from services.common.link_geometry import RobotCollisionModel
from services.common.robot_model import load_robot
from services.monitor.executive import BridgeCommand, Executive, Inputs, MonitorConfig, PlanQuery
from services.monitor.scenarios import Box, load_demo_trajectory

ALIVE = {"sim", "perception", "planner"}
T0 = 10**18


@pytest.fixture(scope="module")
def world():
    model = load_robot()
    demo = load_demo_trajectory()
    return model, RobotCollisionModel(model), demo, kinematics.tcp_poses(model, demo.positions)


def make(world, **config):
    model, collision_model, demo, tcp = world
    return Executive(MonitorConfig(**config), model, collision_model)


class Cell:
    """Scripted inputs: the arm follows the executive's commands instantly."""

    def __init__(self, world, executive, mode="avoid"):
        self.model, _, self.demo, self.tcp = world
        self.ex = executive
        self.now = T0
        self.index = 0
        self.mode = "idle"
        self.trajectory = None
        self.obstacles: list[schemas.Obstacle] = []
        self.motion = False
        self.obstacle_seq = 0
        self.alive = set(ALIVE)
        self.cell_clock_lag_ns = 0  # how far the cell's clock (stamps) runs behind the monitor's
        self.state_delay_ns = 0  # how long ago the newest joint state arrived
        ack, actions = executive.start(schemas.ExecuteRequest(trajectory=self.demo, mode=mode), self.state(), self.now)
        assert ack.ok, ack.error
        self.apply(actions)

    def state(self) -> schemas.JointState:
        traj = self.trajectory
        q = traj.positions[self.index] if traj is not None else self.demo.positions[0]
        velocity = np.full(6, 0.2) if self.mode == "executing" else np.zeros(6)
        return schemas.JointState(stamp_ns=self.now - self.cell_clock_lag_ns - self.state_delay_ns, position=q, velocity=velocity, tcp_pose=kinematics.tcp_poses(self.model, q),
                                  mode=self.mode, trajectory_id=traj.id if traj is not None else "",
                                  trajectory_index=self.index if traj is not None else -1)

    def apply(self, actions) -> list:
        sent = []
        for action in actions:
            if isinstance(action, BridgeCommand):
                c = action.command
                sent.append(c.action)
                if c.action == "execute":
                    self.trajectory, self.index, self.mode = c.trajectory, 0, "executing"
                elif c.action == "stop":
                    self.mode = "paused"
                elif c.action == "resume":
                    self.mode = "executing"
                self.ex.on_command_ack(c, schemas.Ack(ok=True), self.now)
            elif isinstance(action, PlanQuery):
                sent.append("plan")
                self.plan_request = action.request
        return sent

    def step(self, advance: int = 0, new_frame: bool = True, age_ms: float = 30.0) -> list:
        self.now += 33_000_000
        if self.mode == "executing":
            self.index = min(self.index + advance, len(self.trajectory.times) - 1)
            if self.index == len(self.trajectory.times) - 1:
                self.mode = "idle"
        if new_frame:
            self.obstacle_seq += 1
        cell_now_ns = self.now - self.cell_clock_lag_ns
        obstacle_set = schemas.ObstacleSet(seq=self.obstacle_seq, source_stamp_ns=cell_now_ns - int(age_ms * 1e6),
                                           obstacles=self.obstacles, motion_detected=self.motion)
        actions, self.status = self.ex.step(Inputs(self.now, self.state(), obstacle_set, new_frame, set(self.alive),
                                                   state_received_ns=self.now - self.state_delay_ns))
        return self.apply(actions)


def box_at(tcp, index, size=0.1, offset=(0.0, 0.0, 0.0)) -> schemas.Obstacle:
    return Box(7, np.full(3, size), tcp[index, :3] + np.asarray(offset)).as_obstacle()


def avoiding_plan(cell: Cell) -> schemas.PlanResponse:
    """A stand-in planner answer: the rest of the demo from the measured joints (collision-free
    once the test has moved the obstacle away)."""
    rest = cell.demo.positions[cell.index:]
    times = cell.demo.times[cell.index:] - cell.demo.times[cell.index]
    poses = kinematics.tcp_poses(cell.model, rest)
    return schemas.PlanResponse(status="ok", path=schemas.CartesianPath(times=times, poses=poses),
                                trajectory=schemas.JointTrajectory(times=times, positions=rest), min_clearance_m=0.05)


def test_clear_path_runs_to_the_end(world):
    cell = Cell(world, make(world))
    assert cell.mode == "executing" and cell.ex.state == "clear"
    for _ in range(400):
        assert "stop" not in cell.step(advance=10)
        if cell.ex.state == "idle":
            break
    assert cell.ex.state == "idle" and cell.ex.run is None


def test_tool_collision_ahead_stops_replans_from_the_measured_pose_and_executes(world):
    cell = Cell(world, make(world))
    _, _, demo, tcp = world
    target = len(demo.times) // 2
    cell.obstacles = [box_at(tcp, target)]
    sent = []
    for _ in range(400):
        sent += cell.step(advance=5)
        if "stop" in sent:
            break
    assert cell.ex.state == "stopping" and cell.status.collision is not None
    assert cell.status.collision.link == "gripper" and cell.status.collision.distance_m <= 0.25
    assert cell.index < target
    sent = cell.step()
    assert sent == ["plan"] and cell.ex.state == "replanning"
    request = cell.plan_request
    np.testing.assert_allclose(request.start, demo.positions[cell.index])
    np.testing.assert_allclose(request.demo.poses[0], tcp[cell.index])
    np.testing.assert_allclose(request.goal, tcp[-1])
    assert len(request.obstacles) == 1
    # The planner's answer is re-checked against the newest obstacles: with the box still on
    # this (unchanged) path, it is rejected and nothing moves.
    assert cell.apply(cell.ex.on_plan(avoiding_plan(cell), schemas.ObstacleSet(obstacles=cell.obstacles), cell.state(), cell.now)) == []
    assert cell.mode == "paused" and cell.ex.stats.failed_plans == 1
    # An answer that clears the (moved) obstacle is executed.
    cell.obstacles = [box_at(tcp, target, offset=(0.0, 0.0, 0.6))]
    sent = cell.apply(cell.ex.on_plan(avoiding_plan(cell), schemas.ObstacleSet(obstacles=cell.obstacles), cell.state(), cell.now))
    assert sent == ["execute"] and cell.ex.state == "avoiding" and "~avoid1" in cell.trajectory.id


def test_while_a_plan_is_awaited_only_new_obstacle_frames_are_checked(world, monkeypatch):
    from services.monitor import checks

    cell = Cell(world, make(world))
    _, _, demo, tcp = world
    cell.obstacles = [box_at(tcp, len(demo.times) // 2)]
    for _ in range(400):
        if "stop" in cell.step(advance=5):
            break
    assert cell.step() == ["plan"] and cell.ex.state == "replanning"
    calls = []
    real_check = checks.first_collision_ahead
    monkeypatch.setattr(checks, "first_collision_ahead", lambda *a, **k: calls.append(1) or real_check(*a, **k))
    for _ in range(5):
        assert cell.step(new_frame=False) == []  # joint states alone, at the bridge's rate
    assert calls == [] and cell.ex.state == "replanning"
    assert cell.step(new_frame=True) == [] and len(calls) == 1  # a new frame is still checked


def test_other_link_collision_stops_then_resumes_when_clear(world):
    model, collision_model, demo, tcp = world
    cell = Cell(world, make(world, clear_frames_to_resume=3))
    link2base = kinematics.link_transforms(model, demo.positions)
    forearm = list(model.collision_link_names).index("forearm_link")
    index = len(demo.times) // 3
    point = (link2base[index, forearm] @ np.array([0, 0, 0.12, 1.0]))[:3]
    cell.obstacles = [Box(3, np.full(3, 0.06), point).as_obstacle()]
    sent = []
    for _ in range(400):
        sent += cell.step(advance=5)
        if "stop" in sent:
            break
    assert cell.ex.state == "waiting", cell.ex.stats.events
    assert cell.status.collision.link != "gripper"
    assert "resume" not in cell.step() + cell.step()  # still blocked: stays put
    cell.obstacles = []
    sent = cell.step() + cell.step()
    assert "resume" not in sent  # two clear frames are not yet enough
    assert cell.step() == ["resume"] and cell.mode == "executing"


def test_covered_goal_is_target_blocked_and_never_replanned(world):
    _, _, demo, tcp = world
    cell = Cell(world, make(world))
    cell.obstacles = [box_at(tcp, len(demo.times) - 1, size=0.12)]
    sent = []
    for _ in range(600):
        sent += cell.step(advance=5)
        if "stop" in sent:
            break
    assert cell.ex.state == "target_blocked"
    for _ in range(5):
        assert "plan" not in cell.step() and "execute" not in cell.step()


def test_stale_perception_stops_and_missing_planner_token_stops(world):
    cell = Cell(world, make(world))
    cell.step(advance=5)
    assert cell.step(advance=5, age_ms=250.0) == ["stop"]
    assert cell.ex.state == "stale_input" and cell.status.perception_age_ms == pytest.approx(250.0)
    cell.step()  # fresh again: the arm resumes by itself in mode avoid
    cell.step()
    assert cell.mode == "executing"
    cell.alive.discard("planner")
    assert cell.step(advance=5) == ["stop"] and cell.ex.state == "stale_input"


def test_ages_are_measured_on_the_cells_clock_when_it_runs_behind_the_monitors(world):
    cell = Cell(world, make(world))
    cell.cell_clock_lag_ns = 500_000_000  # a simulator that fell half a second behind
    assert cell.step(advance=5, age_ms=30.0) == []
    assert cell.ex.state == "clear" and cell.status.perception_age_ms == pytest.approx(30.0)
    assert cell.step(advance=5, age_ms=250.0) == ["stop"] and cell.ex.state == "stale_input"
    cell.step()
    cell.step()
    assert cell.mode == "executing"
    # The robot's clock goes on from the newest state by the time since it arrived: a silent
    # bridge makes both the state and the obstacles old.
    cell.state_delay_ns = 160_000_000
    assert cell.step(advance=5, age_ms=30.0) == ["stop"]
    assert cell.status.perception_age_ms == pytest.approx(30.0)
    assert "joint state 160 ms old" in cell.ex.stats.events[-1][2]


def test_safe_stop_mode_stops_on_motion_and_resumes_only_on_command(world):
    cell = Cell(world, make(world), mode="safe_stop")
    cell.step(advance=5)
    cell.motion = True
    assert cell.step(advance=5) == ["stop"] and cell.ex.state == "safe_stop"
    cell.motion = False
    for _ in range(10):
        assert cell.step() == []
    ack, actions = cell.ex.command(schemas.Command(action="resume"))
    assert ack.ok and cell.apply(actions) == ["resume"] and cell.mode == "executing"


def test_a_second_request_is_refused_while_moving_and_replaces_a_held_run(world):
    cell = Cell(world, make(world))
    other = schemas.ExecuteRequest(trajectory=dataclasses.replace(cell.demo, id="other"))
    ack, actions = cell.ex.start(other, cell.state(), cell.now)
    assert not ack.ok and "busy" in ack.error and actions == []
    ack, actions = cell.ex.command(schemas.Command(action="stop"))
    assert ack.ok and cell.apply(actions) == ["stop"] and cell.ex.state == "waiting"
    ack, actions = cell.ex.start(other, cell.state(), cell.now)
    assert ack.ok and cell.apply(actions) == ["execute"] and cell.trajectory.id == "other"
