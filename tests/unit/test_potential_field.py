"""Coupling fields: the thesis terms with bugs 1, 2, 12 fixed, the clearance detours, boxes, params."""

from __future__ import annotations

import math

import fcl
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import schemas
from services.common.link_geometry import RobotCollisionModel
from services.common.robot_model import load_robot
from services.common.transforms import quat_to_matrix
from services.planner.core import arm_reach, cube_obstacle, tool_boxes
from services.planner.dmp import CartesianDMP, DMPParams
from services.planner.potential_field import (
    TCP_POINT, ClearanceField, FieldParams, ObstacleBox, ThesisField, ToolBoxes, box_from_obstacle, tool_clearance,
)
from services.planner.thesis_scenarios import (
    CUBE_SIZES_M, OBSTACLE_ABOVE, OBSTACLE_BELOW, deviation_from, load_demo, reference_demo,
)

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # tool pointing down


def _thesis(boxes, **overrides):
    field = ThesisField(boxes, FieldParams(mode="thesis").with_overrides(overrides), tau_s=1.0)
    return field.bind(np.arange(3) * 0.01, np.tile(DOWN, (3, 1)))


def test_params_overrides_by_name_and_unknown_names_are_refused():
    p = FieldParams().with_overrides({"margin_m": 0.06, "gamma_np": 10.0})
    assert (p.margin_m, p.gamma_np) == (0.06, 10.0)
    with pytest.raises(ValueError, match=r"\['gama_np', 'nope'\]"):
        FieldParams().with_overrides({"gama_np": 1.0, "nope": 2})
    with pytest.raises(ValueError, match="margin_m"):
        FieldParams(margin_m=-0.1)
    with pytest.raises(ValueError, match="mode"):
        FieldParams(mode="apf")
    with pytest.raises(ValueError, match="directions"):
        FieldParams(directions=2.5)
    with pytest.raises(ValueError, match="lateral_speed_m_s"):
        FieldParams(lateral_speed_m_s=0.0)
    with pytest.raises(ValueError, match="mode 'clearance'"):
        ClearanceField([], FieldParams(mode="thesis"))


def _pose(position, rotation=None):
    q = (Rotation.identity() if rotation is None else rotation).as_quat()
    return np.concatenate([np.asarray(position, float), q])[None]


def test_tool_clearance_of_a_point_is_its_exact_box_distance():
    box = ObstacleBox.axis_aligned([0.0, 0.0, 0.0], [0.2, 0.4, 0.6])
    points = [[0.3, 0.0, 0.0], [0.2, 0.3, 0.0], [0.2, 0.3, 0.4], [0.0, 0.0, 0.25], [0.1, 0.0, 0.0]]
    distance = [tool_clearance(_pose(p), TCP_POINT, [box])[0] for p in points]
    assert distance == pytest.approx([0.2, math.hypot(0.1, 0.1), math.sqrt(3 * 0.01), -0.05, 0.0])


def test_tool_clearance_of_boxes_is_a_lower_bound_of_their_distance():
    """Seeded random boxes: never above fcl's exact distance, equal when a face separates them,
    and negative exactly when they overlap."""
    rng = np.random.default_rng(7)
    obstacle_size = np.array([0.2, 0.1, 0.3])
    obstacle = fcl.CollisionObject(fcl.Box(*obstacle_size), fcl.Transform())
    box = ObstacleBox.axis_aligned(np.zeros(3), obstacle_size)
    tool = ToolBoxes.from_boxes([(np.array([0.0, 0.0, 0.05]), np.eye(3), np.array([0.07, 0.02, 0.1]))])
    exact_count = 0
    for _ in range(300):
        rotation = Rotation.random(random_state=rng)
        position = rng.uniform(-0.4, 0.4, 3)
        pose = _pose(position, rotation)
        bound = tool_clearance(pose, tool, [box])[0]
        centre = position + rotation.as_matrix() @ tool.centers[0]
        body = fcl.CollisionObject(fcl.Box(*(2 * tool.half_extents[0])), fcl.Transform(rotation.as_matrix(), centre))
        result = fcl.DistanceResult()
        exact = fcl.distance(body, obstacle, fcl.DistanceRequest(), result)
        overlap = fcl.collide(body, obstacle, fcl.CollisionRequest(), fcl.CollisionResult()) > 0
        assert (bound < 0.0) == overlap
        if not overlap:
            assert bound <= exact + 1e-9
            exact_count += bound > exact - 1e-6
    assert exact_count > 30


def test_box_from_obstacle_is_tight_for_rotated_boxes():
    cube = box_from_obstacle(cube_obstacle([0.1, 0.2, 0.3], 0.2))
    assert np.allclose(cube.half_extents, 0.1) and np.allclose(cube.center, [0.1, 0.2, 0.3])
    # A 0.4 × 0.05 × 0.05 bar turned 45° about z: its AABB is 0.32 × 0.32, the PCA box is exact.
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    local = np.array([[x, y, z] for x in (-0.2, 0.2) for y in (-0.025, 0.025) for z in (-0.025, 0.025)])
    verts = local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    bar = schemas.Obstacle(id=3, centroid=np.zeros(3), aabb_min=verts.min(0), aabb_max=verts.max(0),
                           vertices=verts.astype("<f4"), faces=np.zeros((0, 3), "<i4"))
    box = box_from_obstacle(bar)
    assert np.allclose(np.sort(box.half_extents), [0.025, 0.025, 0.2], atol=1e-6)
    # Every vertex inside (on) the box: clearance 0, never positive.
    assert max(tool_clearance(_pose(v), TCP_POINT, [box])[0] for v in verts) <= 1e-6


def test_tool_boxes_contain_the_gripper_and_wrist_3_hulls():
    model = load_robot()
    collision_model = RobotCollisionModel(model)
    tool = tool_boxes(model, collision_model)
    assert len(tool.centers) == 2  # wrist_3 and gripper; the gripper box contains the TCP
    for name, link2tool0 in (("gripper", model.tool02gripper), ("wrist_3_link", np.linalg.inv(model.wrist_32tool0))):
        hull = collision_model.links[list(collision_model.link_names).index(name)].hull_vertices
        link2tcp = np.linalg.inv(model.tool02tcp) @ link2tool0
        points = hull @ link2tcp[:3, :3].T + link2tcp[:3, 3]
        local = np.einsum("jki,jnk->jni", tool.rotations, points[None] - tool.centers[:, None])
        inside = np.all(np.abs(local) <= tool.half_extents[:, None] + 1e-9, axis=2)
        assert inside.any(axis=0).all(), name


@pytest.mark.parametrize("v", [[0.2, 0.0, 0.0], [0.1, 0.1, 0.05], [0.0, 0.0, -0.3]])
def test_thesis_rotation_is_exactly_a_quarter_turn(v):
    """Bug 1: the push is ⊥ v with magnitude γ|v|·(angle terms), not mostly along v."""
    box = ObstacleBox.axis_aligned([0.3, 0.1, 0.2], [0.1, 0.1, 0.1])
    coupling = _thesis([box], gamma_np=0.0, gamma_d=0.0, size_slope=0.0, size_intercept=1.0)
    x = np.array([0.0, 0.0, 0.0])
    a = np.array(coupling.acceleration(x.tolist(), v, 0))
    v = np.array(v)
    to_centroid = box.centroid - x
    theta = math.acos(np.dot(to_centroid, v) / (np.linalg.norm(to_centroid) * np.linalg.norm(v)))
    expected = 200.0 * theta * math.exp(-4.0 * theta) * math.exp(-2.0 * np.linalg.norm(to_centroid)) * np.linalg.norm(v)
    assert abs(np.dot(a, v)) < 1e-12 * np.linalg.norm(a) * np.linalg.norm(v) + 1e-15
    assert np.linalg.norm(a) == pytest.approx(expected, rel=1e-9)
    # In the plane of v and the centroid direction, away from the obstacle.
    assert abs(np.dot(a, np.cross(to_centroid, v))) < 1e-9
    assert np.dot(a, to_centroid) < 0.0


def test_thesis_size_scaling_uses_each_axis_extent():
    """Bug 2: z is scaled by the z extent (the original used the y extent)."""
    box = ObstacleBox.axis_aligned([0.3, 0.0, 0.0], [0.1, 0.3, 0.5])
    plain = np.array(_thesis([box], size_slope=0.0, size_intercept=1.0).acceleration([0, 0, 0.05], [0.2, 0.05, 0.05], 0))
    scaled = np.array(_thesis([box]).acceleration([0, 0, 0.05], [0.2, 0.05, 0.05], 0))
    assert scaled / plain == pytest.approx(2.0 * np.array([0.1, 0.3, 0.5]) + 0.4)


def test_thesis_terms_are_finite_at_zero_velocity_and_head_on():
    """Bug 12: no NaN when v = 0 or when v points straight at the centroid."""
    box = ObstacleBox.axis_aligned([0.3, 0.0, 0.0], [0.1, 0.1, 0.1])
    coupling = _thesis([box])
    assert coupling.acceleration([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0) == (0.0, 0.0, 0.0)
    a = np.array(coupling.acceleration([0.0, 0.0, 0.0], [0.2, 0.0, 0.0], 0))
    assert np.all(np.isfinite(a)) and np.linalg.norm(a) > 0.0
    assert abs(a[0]) < 1e-12  # still ⊥ v


def test_reference_scenario_with_the_intended_quarter_turn():
    """original-system.md: over the cube's top by about 7 cm, at most about 0.20 m from the demo,
    and an overshoot of the goal x to about 0.60; within about 1.4 mm without an obstacle."""
    t, poses = reference_demo()
    v0 = np.gradient(poses[:, :3], t, axis=0)[0]
    dmp = CartesianDMP.learn(t, poses, DMPParams(n_basis=50, bases_per_s=0.0))
    free = dmp.rollout(poses[0], poses[-1], 10.0, 0.01, start_velocity_m_s=v0)
    within = free.times_s <= 10.0
    assert deviation_from(free.poses[within, :3], poses[:, :3]).max() < 2.5e-3
    box = ObstacleBox.axis_aligned([-0.1, 0.4, 0.25], [0.3, 0.3, 0.3])
    out = dmp.rollout(poses[0], poses[-1], 10.0, 0.01, ThesisField([box], FieldParams(mode="thesis"), tau_s=10.0),
                      start_velocity_m_s=v0)
    assert 0.05 < out.poses[:, 2].max() - 0.4 < 0.09
    assert tool_clearance(out.poses, TCP_POINT, [box]).min() > 0.0
    assert 0.15 < deviation_from(out.poses[:, :3], poses[:, :3]).max() < 0.25
    assert out.poses[:, 0].max() > 0.55


@pytest.fixture(scope="module")
def demo():
    model = load_robot()
    return load_demo("pick_and_place_1", model), tool_boxes(model, RobotCollisionModel(model)), arm_reach(model)


def _detours(d, tool, boxes, reach=None, **overrides):
    """The clearance field's candidate rollouts of a demo (Cartesian part, best first)."""
    tau = float(d.times_s[-1])
    dmp = CartesianDMP.learn(d.times_s, d.poses, DMPParams(stiffness=(3.0 * tau) ** 2))
    field = ClearanceField(boxes, FieldParams().with_overrides(overrides), tool, reach)
    return dmp.rollouts(d.poses[0], d.poses[-1], tau, 0.01, field)


@pytest.mark.parametrize("centre", [OBSTACLE_BELOW, OBSTACLE_ABOVE])
@pytest.mark.parametrize("size", CUBE_SIZES_M)
def test_one_clearance_parameter_set_clears_small_and_large_cubes(demo, centre, size):
    """The default field keeps the tool (gripper, wrist_3, TCP) ≥ 3 cm from cubes of 0.1–0.3 m
    with every candidate it returns, starts exactly at the start, reaches the goal within 1 mm,
    and detours little (Cartesian part, on a real pick-and-place demo)."""
    d, tool, _ = demo
    box = ObstacleBox.axis_aligned(centre, [size] * 3)
    assert tool_clearance(d.poses, tool, [box]).min() < 0.0  # the demo goes through it
    rollouts, detours = _detours(d, tool, [box])
    assert len(rollouts) >= 3 and np.all(np.diff(detours.amplitudes_m) >= 0.0)  # least detour first
    for out in rollouts:
        assert out.converged
        assert tool_clearance(out.poses, tool, [box]).min() >= 0.03
        assert np.abs(out.poses[0, :3] - d.poses[0, :3]).max() < 1e-12
        assert np.linalg.norm(out.poses[-1, :3] - d.poses[-1, :3]) < 1e-3
    # Little detour: the best path leaves the demo by at most the cube's size plus the tool and margin.
    assert deviation_from(rollouts[0].poses[:, :3], d.poses[:, :3]).max() < size + 0.12


def test_detour_velocities_are_the_derivative_of_the_path(demo):
    d, tool, _ = demo
    rollouts, _ = _detours(d, tool, [ObstacleBox.axis_aligned(OBSTACLE_ABOVE, [0.2] * 3)])
    for out in rollouts[:3]:
        numeric = np.gradient(out.poses[:, :3], out.times_s, axis=0)
        assert np.abs(numeric[1:-1] - out.linear_velocities_m_s[1:-1]).max() < 5e-3


def test_detours_stay_within_the_reach_and_above_the_table(demo):
    d, tool, reach = demo
    box = ObstacleBox.axis_aligned(OBSTACLE_ABOVE, [0.3] * 3)
    free_reach = _wrist_radius(d.poses, reach).max()
    unlimited, _ = _detours(d, tool, [box])
    limited, detours = _detours(d, tool, [box], reach)
    assert len(limited) < len(unlimited) and "leave the reach" in detours.dropped
    for out in limited:
        assert _wrist_radius(out.poses, reach).max() <= max(reach.radius_m, free_reach) + 1e-6
    lowest_free = _lowest(d.poses, tool).min()
    for out in unlimited:
        assert _lowest(out.poses, tool).min() >= min(0.0, lowest_free) - 1e-3


def _wrist_radius(poses, reach):
    wrist = poses[:, :3] + quat_to_matrix(poses[:, 3:]) @ reach.wrist_in_tcp
    return np.linalg.norm(wrist - reach.centre, axis=1)


def _lowest(poses, tool):
    centres, axes = tool.in_base(poses)
    return (centres[..., 2] - np.einsum("nbk,bk->nb", np.abs(axes[:, :, 2, :]), tool.half_extents)).min(axis=1)


def test_clearance_field_leaves_a_path_far_from_obstacles_alone(demo):
    d, tool, _ = demo
    box = ObstacleBox.axis_aligned([0.0, -0.4, 0.1], [0.1, 0.1, 0.1])  # behind the robot
    tau = float(d.times_s[-1])
    dmp = CartesianDMP.learn(d.times_s, d.poses)
    free = dmp.rollout(d.poses[0], d.poses[-1], tau, 0.01)
    (out,), _ = dmp.rollouts(d.poses[0], d.poses[-1], tau, 0.01, ClearanceField([box], FieldParams(), tool))
    assert np.array_equal(out.poses, free.poses)


def test_clearance_field_handles_two_obstacles_at_once(demo):
    d, tool, _ = demo
    boxes = [ObstacleBox.axis_aligned(OBSTACLE_BELOW, [0.1] * 3),
             ObstacleBox.axis_aligned([0.15, 0.35, 0.25], [0.1] * 3)]
    rollouts, _ = _detours(d, tool, boxes)
    assert rollouts
    for out in rollouts:
        assert out.converged
        for box in boxes:
            assert tool_clearance(out.poses, tool, [box]).min() >= 0.03


def test_candidates_are_built_on_demand_and_move_the_free_path_only_within_their_ramps(demo):
    """The candidate rollouts are a sequence (len, index from either end, slices, IndexError);
    each is the free rollout plus its detour, which is exactly zero outside its ramps and
    plateau."""
    d, tool, _ = demo
    tau = float(d.times_s[-1])
    dmp = CartesianDMP.learn(d.times_s, d.poses, DMPParams(stiffness=(3.0 * tau) ** 2))
    free = dmp.rollout(d.poses[0], d.poses[-1], tau, 0.01)
    rollouts, detours = _detours(d, tool, [ObstacleBox.axis_aligned(OBSTACLE_BELOW, [0.1] * 3)])
    assert len(rollouts) == len(detours) >= 2
    assert rollouts[-1] is rollouts[len(rollouts) - 1] and [r.times_s[-1] for r in rollouts[:2]] == \
        [rollouts[0].times_s[-1], rollouts[1].times_s[-1]]
    with pytest.raises(IndexError):
        rollouts[len(rollouts)]
    for k in range(len(detours)):
        displacement, velocity = detours.candidate(k)
        (t_in, t_out), (ramp_in, ramp_out) = detours.plateaus_s[k], detours.ramps_s[k]
        outside = (detours.times_s < t_in - ramp_in) | (detours.times_s > t_out + ramp_out)
        assert outside.any() and not displacement[outside].any() and not velocity[outside].any()
        assert np.linalg.norm(displacement, axis=1).max() == pytest.approx(detours.amplitudes_m[k], rel=1e-9)
        n = min(len(free.times_s), len(rollouts[k].times_s))
        moved = rollouts[k].poses[:n, :3] - free.poses[:n, :3]
        assert np.abs(moved - displacement[:n]).max() < 1e-12
