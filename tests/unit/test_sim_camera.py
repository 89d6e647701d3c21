"""The simulated depth camera: intrinsics, depth conversion, noise, and rendered geometry."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import open3d
import pytest

from services.common.robot_model import load_robot, pybullet_urdf_path
from services.common.transforms import invert_transform, transform_points
from sim.camera import (
    CameraSpec,
    DepthRenderer,
    RENDER_TRIANGLE_SHARE,
    NoiseSpec,
    _SceneRenderer,
    depth_buffer_to_m,
    depth_render_urdf,
    depth_to_units,
    make_depth_frame,
    projection_matrix,
)
from sim.world import ObstacleSpec, WorldConfig, WorldSnapshot

Q_AWAY = np.array([np.pi, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])  # arm swung behind the base
BOX = ObstacleSpec(1, "box", [0.2, 0.2, 0.2], [-0.1, 0.35, 0.25, 0, 0, 0, 1])
SPHERE = ObstacleSpec(2, "sphere", [0.16] * 3, [0.25, 0.45, 0.2, 0, 0, 0, 1])


@pytest.fixture(scope="module")
def world_config():
    model = load_robot()
    return WorldConfig(pybullet_urdf_path(model), tuple(model.joint_names))


def pixel_of(spec: CameraSpec, point_base: np.ndarray) -> tuple[int, int]:
    p = transform_points(invert_transform(spec.camera2base), point_base)
    return int(round(spec.fx * p[0] / p[2] + spec.cx)), int(round(spec.fy * p[1] / p[2] + spec.cy))


def deproject(spec: CameraSpec, depth_units: np.ndarray, u: int, v: int) -> np.ndarray:
    z = depth_units[v, u] * spec.depth_scale_m
    return transform_points(spec.camera2base, np.array([(u - spec.cx) * z / spec.fx, (v - spec.cy) * z / spec.fy, z]))


def box_signed_distance(spec: ObstacleSpec, p: np.ndarray) -> float:
    q = np.abs(p - spec.pose[:3]) - spec.size_m / 2
    return float(np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0))


@pytest.mark.parametrize("mode, width, height", [("848x480", 848, 480), ("640x480", 640, 480), ("424x240", 424, 240)])
def test_intrinsics_come_from_the_d435_field_of_view(mode, width, height):
    spec = CameraSpec(mode=mode)
    assert (spec.width, spec.height) == (width, height)
    assert math.degrees(2 * math.atan(width / 2 / spec.fx)) == pytest.approx(87.0)
    assert math.degrees(2 * math.atan(height / 2 / spec.fy)) == pytest.approx(58.0)
    assert (spec.cx, spec.cy) == ((width - 1) / 2, (height - 1) / 2)


def test_bad_camera_specs_name_the_field():
    with pytest.raises(ValueError, match="camera.mode"):
        CameraSpec(mode="1280x720")
    with pytest.raises(ValueError, match="camera.pose"):
        CameraSpec(pose=(0, 0, 1, 0, 0, 0, 3))
    with pytest.raises(ValueError, match="noise.dropout_fraction"):
        NoiseSpec(dropout_fraction=1.5)


def test_depth_buffer_inverts_the_projection():
    spec = CameraSpec()
    P = projection_matrix(spec)
    z_m = np.array([0.1, 0.3, 1.0, 2.5, 3.7])
    clip = P @ np.stack([np.zeros(5), np.zeros(5), -z_m, np.ones(5)])  # OpenGL camera looks along -z
    buffer = 0.5 * (clip[2] / clip[3]) + 0.5
    np.testing.assert_allclose(depth_buffer_to_m(buffer, spec.clip_near_m, spec.clip_far_m), z_m, rtol=1e-9)


def test_units_are_millimetres_and_zero_outside_the_range():
    spec = CameraSpec()
    units = depth_to_units(np.array([[0.2, 0.3, 1.2345, 3.0, 3.2]]), spec)
    assert units.dtype == np.uint16
    assert units.tolist() == [[0, 300, 1234, 3000, 0]]


def test_noise_is_seeded_depth_proportional_and_drops_pixels():
    spec = CameraSpec(noise=NoiseSpec(sigma_per_m=0.01, dropout_fraction=0.1, seed=3))
    depth_m = np.full((200, 200), 2.0)
    a = depth_to_units(depth_m, spec, np.random.default_rng(3))
    b = depth_to_units(depth_m, spec, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    valid = a > 0
    assert valid.mean() == pytest.approx(0.9, abs=0.01)
    assert np.std(a[valid] * spec.depth_scale_m) == pytest.approx(0.02, rel=0.05)  # 0.01 per m at 2 m
    with pytest.raises(ValueError, match="rng"):
        depth_to_units(depth_m, spec)


def test_render_urdf_draws_the_collision_geometry_with_a_share_of_its_triangles(world_config, tmp_path):
    path = depth_render_urdf(world_config.urdf_path, str(tmp_path))
    decimated = 0
    for link in ET.parse(path).getroot().findall("link"):
        visual = link.findall("visual/geometry")
        collision = link.findall("collision/geometry")
        assert len(visual) == len(collision)
        for drawn, shape in zip(visual, collision):
            mesh, original = drawn.find("mesh"), shape.find("mesh")
            if original is None:  # boxes are drawn as they are
                assert ET.tostring(drawn) == ET.tostring(shape)
                continue
            assert Path(mesh.get("filename")).parent == tmp_path
            full = open3d.io.read_triangle_mesh(original.get("filename"))
            fewer = open3d.io.read_triangle_mesh(mesh.get("filename"))
            assert len(fewer.triangles) == round(RENDER_TRIANGLE_SHARE * len(full.triangles))
            if link.get("name") != "base_link":  # (the base loses a 3 cm feature on the table)
                # Both ways within the perception's 1 cm voxel at the 99th percentile.
                assert surface_gap_m(full, fewer) < 0.01 and surface_gap_m(fewer, full) < 0.01
            decimated += 1
    assert decimated == 7  # base to wrist 3


def surface_gap_m(sampled, surface) -> float:
    """99th percentile of the distance from points sampled on one mesh to the other's surface."""
    scene = open3d.t.geometry.RaycastingScene()
    scene.add_triangles(open3d.t.geometry.TriangleMesh.from_legacy(surface))
    points = np.asarray(sampled.sample_points_uniformly(4000).points, dtype=np.float32)
    return float(np.percentile(scene.compute_distance(open3d.core.Tensor(points)).numpy(), 99))


def test_the_decimated_arm_renders_at_the_same_depth_but_at_its_silhouette(world_config, tmp_path):
    spec = CameraSpec(mode="424x240")
    q_over_table = np.array([0.0, -1.2, 1.2, -1.5, -1.5, 0.0])
    images = {}
    for share in (1.0, RENDER_TRIANGLE_SHARE):
        (tmp_path / str(share)).mkdir()
        renderer = _SceneRenderer(world_config, spec, str(tmp_path / str(share)), triangle_share=share)
        try:
            images[share] = [renderer.render(WorldSnapshot(0, q, ())).astype(float) for q in (q_over_table, Q_AWAY)]
        finally:
            renderer.close()
    (full, full_away), (fewer, _) = images[1.0], images[RENDER_TRIANGLE_SHARE]
    arm = full != full_away  # pixels the arm over the table changes
    assert arm.sum() > 1000
    off_mm = np.abs(fewer - full)[arm] * spec.depth_scale_m * 1e3
    assert np.mean(off_mm > 5.0) < 0.05  # the silhouette a pixel off (3 % measured)


@pytest.fixture(scope="module")
def renderer(world_config, tmp_path_factory):
    r = _SceneRenderer(world_config, CameraSpec(mode="424x240"), str(tmp_path_factory.mktemp("urdf")))
    try:
        yield r
    finally:
        r.close()


def test_rendered_box_and_sphere_surfaces_are_at_their_depth(renderer):
    spec = renderer.spec
    depth = renderer.render(WorldSnapshot(0, Q_AWAY, (BOX, SPHERE)))
    u, v = pixel_of(spec, BOX.pose[:3])
    assert abs(box_signed_distance(BOX, deproject(spec, depth, u, v))) < 0.006
    u, v = pixel_of(spec, SPHERE.pose[:3])
    point = deproject(spec, depth, u, v)
    assert abs(np.linalg.norm(point - SPHERE.pose[:3]) - 0.08) < 0.006


def test_rendered_table_top_is_at_z_zero_and_nothing_beyond_reads_zero(renderer):
    spec = renderer.spec
    depth = renderer.render(WorldSnapshot(0, Q_AWAY, ()))
    u, v = pixel_of(spec, np.array([0.3, 0.6, 0.0]))  # table, in front of the robot
    assert deproject(spec, depth, u, v)[2] == pytest.approx(0.0, abs=0.004)
    assert depth[0, 0] == 0  # the top corner looks past the table into nothing


def test_render_process_gives_the_same_image_as_in_process(world_config, renderer):
    snapshot = WorldSnapshot(0, Q_AWAY, (BOX,))
    process = DepthRenderer(world_config, renderer.spec)
    try:
        np.testing.assert_array_equal(process.render(snapshot), renderer.render(snapshot))
    finally:
        process.close()


def test_depth_frame_message_carries_intrinsics_and_mount():
    spec = CameraSpec(mode="640x480")
    frame = make_depth_frame(spec, np.zeros((480, 640), np.uint16), 123)
    frame.check()
    assert (frame.width, frame.height, frame.stamp_ns, frame.depth_scale) == (640, 480, 123, 0.001)
    np.testing.assert_allclose(frame.camera_to_base, spec.camera2base)
    # The default mount looks at the workspace: its optical axis points down toward the table.
    assert frame.camera_to_base[2, 2] < -0.3
