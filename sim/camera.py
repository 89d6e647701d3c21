"""A D435-like depth camera on a fixed mount, rendered by pybullet in a separate process.

Why a process: pybullet's CPU renderer (ER_TINY_RENDERER) holds the GIL for the whole frame
(about 30 ms at 848×480, 12–20 ms at 424×240 on the 2-core machines here), which would stall
the 125 Hz control loop sharing the interpreter. :class:`DepthRenderer` therefore spawns a
worker with its own pybullet client and its own copy of the cell; each frame it is sent a
:class:`~sim.world.WorldSnapshot` (the joints and obstacle poses, a few hundred bytes) and sends
back the depth image. The worker draws the robot with its collision meshes, which the depth
image needs and which render about a third faster than the visual meshes, decimated to a
third of their triangles (a third faster again, :data:`RENDER_TRIANGLE_SHARE`).

Depth: the OpenGL depth buffer d ∈ [0, 1] of a perspective projection with clip planes n, f
gives the distance along the optical axis z = f n / (f − (f − n) d). The clip planes are set
wider than the sensor's range so that nothing in range is clipped; pixels outside
[min_range_m, max_range_m] read 0, as a RealSense reports "no depth".

Frames: ``camera_to_base`` is the optical frame (z forward, x right, y down) in base_link.
The projection is built from the intrinsics (fx, fy from the field of view and image size,
principal point at the image centre), so deprojecting pixel (u, v) with depth z by
x = (u − cx) z / fx, y = (v − cy) z / fy recovers the point.
"""

from __future__ import annotations

import copy
import math
import multiprocessing
import multiprocessing.connection
import os
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pybullet

import schemas
from services.common.transforms import invert_transform, matrix_to_quat, pose_to_matrix, quat_normalize

from .world import SimWorld, WorldConfig, WorldSnapshot

DEPTH_MODES: dict[str, tuple[int, int]] = {
    "848x480": (848, 480),
    "640x480": (640, 480),
    "424x240": (424, 240),
}

# Optical frame (x right, y down, z forward) → OpenGL camera frame (x right, y up, z back).
_OPTICAL2GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _look_at_pose(eye_m, target_m) -> tuple[float, ...]:
    """Optical-frame pose at ``eye_m`` whose z axis points at ``target_m``, image x level."""
    eye_m = np.asarray(eye_m, dtype=float)
    z = np.asarray(target_m, dtype=float) - eye_m
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    return tuple(eye_m) + tuple(matrix_to_quat(R))


# In front of the table, above it, looking down at the workspace (the thesis mounts the camera
# on a height- and pitch-adjustable stand fixed to the robot base, facing the workspace).
DEFAULT_CAMERA_POSE: tuple[float, ...] = _look_at_pose((0.0, 1.35, 0.75), (-0.05, 0.25, 0.05))


@dataclass(frozen=True)
class NoiseSpec:
    """Depth noise: Gaussian with sigma proportional to depth, and random dropouts.

    Attributes
    ----------
    sigma_per_m : float
        Standard deviation per metre of depth (0.002 = 2 mm at 1 m).
    dropout_fraction : float
        Fraction of valid pixels set to 0 (no depth) each frame, in [0, 1).
    seed : int
        Seed of the noise stream (frames are reproducible for a given seed and order).
    """

    sigma_per_m: float = 0.002
    dropout_fraction: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma_per_m) and self.sigma_per_m >= 0.0):
            raise ValueError(f"noise.sigma_per_m: expected >= 0, got {self.sigma_per_m}")
        if not (0.0 <= self.dropout_fraction < 1.0):
            raise ValueError(f"noise.dropout_fraction: expected in [0, 1), got {self.dropout_fraction}")


@dataclass(frozen=True)
class CameraSpec:
    """The simulated sensor: mode, mount and range.

    Attributes
    ----------
    mode : str
        One of :data:`DEPTH_MODES` (D435 depth modes).
    pose : (7,) tuple
        Optical frame in base_link ``[x, y, z, qx, qy, qz, qw]``.
    hfov_deg, vfov_deg : float
        Field of view (D435 depth: 87° × 58°).
    min_range_m, max_range_m : float
        Valid depth range; outside it pixels read 0.
    depth_scale_m : float
        Metres per depth unit (1 mm).
    noise : NoiseSpec or None
        None renders ideal depth.
    frame_id : str
        Name of the optical frame in the DepthFrames (the real bridge's by default).
    """

    mode: str = "424x240"
    pose: tuple[float, ...] = DEFAULT_CAMERA_POSE
    hfov_deg: float = 87.0
    vfov_deg: float = 58.0
    min_range_m: float = 0.3
    max_range_m: float = 3.0
    depth_scale_m: float = 0.001
    noise: NoiseSpec | None = None
    frame_id: str = "camera_depth_optical_frame"

    def __post_init__(self) -> None:
        if self.mode not in DEPTH_MODES:
            raise ValueError(f"camera.mode: expected one of {sorted(DEPTH_MODES)}, got {self.mode!r}")
        pose = np.asarray(self.pose, dtype=float)
        if pose.shape != (7,) or not np.all(np.isfinite(pose)) or abs(np.linalg.norm(pose[3:]) - 1) > 1e-3:
            raise ValueError(f"camera.pose: expected [x, y, z, qx, qy, qz, qw] with a unit quaternion, got {self.pose}")
        for name in ("hfov_deg", "vfov_deg"):
            if not (0.0 < getattr(self, name) < 180.0):
                raise ValueError(f"camera.{name}: expected in (0, 180), got {getattr(self, name)}")
        if not (0.0 < self.min_range_m < self.max_range_m):
            raise ValueError(f"camera range: expected 0 < min < max, got {self.min_range_m}, {self.max_range_m}")
        if self.max_range_m / self.depth_scale_m > np.iinfo(np.uint16).max:
            raise ValueError(f"camera.depth_scale_m: {self.depth_scale_m} cannot code {self.max_range_m} m in 16 bits")
        object.__setattr__(self, "pose", tuple(float(v) for v in np.concatenate([pose[:3], quat_normalize(pose[3:])])))

    @property
    def width(self) -> int:
        return DEPTH_MODES[self.mode][0]

    @property
    def height(self) -> int:
        return DEPTH_MODES[self.mode][1]

    @property
    def fx(self) -> float:
        return self.width / 2 / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def fy(self) -> float:
        return self.height / 2 / math.tan(math.radians(self.vfov_deg) / 2)

    @property
    def cx(self) -> float:
        """Principal point column in pixel-index coordinates (pixel u covers [u − ½, u + ½])."""
        return (self.width - 1) / 2

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2

    @property
    def camera2base(self) -> np.ndarray:
        """(4, 4) optical frame → base_link."""
        return pose_to_matrix(np.asarray(self.pose))

    @property
    def clip_near_m(self) -> float:
        # Render closer than the sensor's range so near objects are not clipped away (and
        # whatever is behind them shown instead); those pixels are then zeroed.
        return self.min_range_m / 4

    @property
    def clip_far_m(self) -> float:
        return self.max_range_m * 1.25


def projection_matrix(spec: CameraSpec) -> np.ndarray:
    """(4, 4) OpenGL projection of the camera's intrinsics and clip planes."""
    n, f = spec.clip_near_m, spec.clip_far_m
    return np.array(
        [
            [2 * spec.fx / spec.width, 0.0, 0.0, 0.0],
            [0.0, 2 * spec.fy / spec.height, 0.0, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def view_matrix(spec: CameraSpec, base2world: np.ndarray) -> np.ndarray:
    """(4, 4) world → OpenGL camera frame."""
    gl2world = base2world @ spec.camera2base @ _OPTICAL2GL
    return invert_transform(gl2world)


def depth_buffer_to_m(buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Metric depth along the optical axis from an OpenGL depth buffer.

    Parameters
    ----------
    buffer : (H, W) array in [0, 1]
    near_m, far_m : float
        The projection's clip planes.

    Returns
    -------
    (H, W) float array, m; ``far_m`` where nothing was drawn (buffer 1).
    """
    buffer = np.asarray(buffer, dtype=np.float64)
    return far_m * near_m / (far_m - (far_m - near_m) * buffer)


def depth_to_units(
    depth_m: np.ndarray, spec: CameraSpec, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Sensor output: noise (if ``spec.noise`` and ``rng``), range gate, 16-bit units.

    Parameters
    ----------
    depth_m : (H, W) float array, m.
    spec : CameraSpec
    rng : numpy Generator for the noise, required when ``spec.noise`` is set.

    Returns
    -------
    (H, W) uint16 array in units of ``spec.depth_scale_m``; 0 = no depth.
    """
    depth_m = np.array(depth_m, dtype=np.float64)
    valid = (depth_m >= spec.min_range_m) & (depth_m <= spec.max_range_m)
    if spec.noise is not None:
        if rng is None:
            raise ValueError("rng: a noisy camera needs a random generator, got None")
        depth_m += rng.standard_normal(depth_m.shape) * spec.noise.sigma_per_m * depth_m
        valid &= rng.random(depth_m.shape) >= spec.noise.dropout_fraction
        valid &= (depth_m >= spec.min_range_m) & (depth_m <= spec.max_range_m)
    units = np.zeros(depth_m.shape, dtype=np.uint16)
    units[valid] = np.rint(depth_m[valid] / spec.depth_scale_m).astype(np.uint16)
    return units


#: Share of each collision mesh's triangles the depth render keeps. The UR3's collision meshes
#: have 39 k triangles; a 424×240 frame of them took 14.2 ms, of quadric-decimated copies with
#: 50 / 35 / 25 % of them 10.6 / 9.4 / 8.7 ms, their depth more than 5 mm off at 1 / 3 / 5 % of
#: the arm's pixels (its silhouette a pixel off).
RENDER_TRIANGLE_SHARE = 0.35


def depth_render_urdf(urdf_path: str, out_dir: str, triangle_share: float = RENDER_TRIANGLE_SHARE) -> str:
    """A copy of a URDF whose visual geometry is its collision geometry, meshes decimated.

    The depth image only needs the shapes, and the collision meshes have far fewer triangles
    than the visual ones; the render draws ``triangle_share`` of them (quadric decimation, so
    the shape is kept where the triangles are dense). Mesh paths must already be absolute
    (see ``services.common.robot_model.pybullet_urdf_path``).

    Returns
    -------
    str
        Path of the new URDF inside ``out_dir``, beside the decimated meshes.
    """
    if not 0.0 < triangle_share <= 1.0:
        raise ValueError(f"triangle_share: expected a share in (0, 1], got {triangle_share}")
    root = ET.parse(urdf_path).getroot()
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
        for collision in link.findall("collision"):
            visual = ET.SubElement(link, "visual")
            for child in collision:
                visual.append(copy.deepcopy(child))
            for mesh in visual.iter("mesh"):
                mesh.set("filename", decimated_mesh(mesh.get("filename"), out_dir, triangle_share))
    out_path = Path(out_dir) / f"depth_{Path(urdf_path).name}"
    out_path.write_text(ET.tostring(root, encoding="unicode"))
    return str(out_path)


def decimated_mesh(mesh_path: str, out_dir: str, triangle_share: float) -> str:
    """Path of an STL copy of ``mesh_path`` in ``out_dir`` with ``triangle_share`` of its
    triangles (at least 64); the mesh itself when that leaves it as it is."""
    import open3d  # here, not at the top: only the render process decimates

    mesh = open3d.io.read_triangle_mesh(mesh_path)
    target = max(64, int(round(len(mesh.triangles) * triangle_share)))
    if target >= len(mesh.triangles):
        return mesh_path
    simplified = mesh.simplify_quadric_decimation(target)
    simplified.compute_triangle_normals()  # STL stores one normal per triangle
    out_path = Path(out_dir) / f"{Path(mesh_path).stem}_{target}.stl"
    if not open3d.io.write_triangle_mesh(str(out_path), simplified):
        raise RuntimeError(f"depth render: cannot write the decimated mesh {out_path}")
    return str(out_path)


class _SceneRenderer:
    """Renders depth images of a mirrored world; runs inside the render process."""

    def __init__(self, world_config: WorldConfig, spec: CameraSpec, urdf_dir: str,
                 triangle_share: float = RENDER_TRIANGLE_SHARE):
        render_urdf = depth_render_urdf(world_config.urdf_path, urdf_dir, triangle_share)
        self.world = SimWorld(replace(world_config, urdf_path=render_urdf, gui=False))
        self.spec = spec
        # pybullet takes column-major (OpenGL) flattened matrices.
        self._view = view_matrix(spec, self.world.base2world).T.flatten().tolist()
        self._projection = projection_matrix(spec).T.flatten().tolist()
        self._rng = None if spec.noise is None else np.random.default_rng(spec.noise.seed)

    def render(self, snapshot: WorldSnapshot) -> np.ndarray:
        """(H, W) uint16 depth units of the world in ``snapshot``."""
        self.world.apply_snapshot(snapshot)
        _, _, _, depth_buffer, _ = pybullet.getCameraImage(
            self.spec.width,
            self.spec.height,
            viewMatrix=self._view,
            projectionMatrix=self._projection,
            renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_NO_SEGMENTATION_MASK,
            shadow=0,
            physicsClientId=self.world.client_id,
        )
        buffer = np.reshape(depth_buffer, (self.spec.height, self.spec.width))
        depth_m = depth_buffer_to_m(buffer, self.spec.clip_near_m, self.spec.clip_far_m)
        return depth_to_units(depth_m, self.spec, self._rng)

    def close(self) -> None:
        self.world.close()


#: Scheduling niceness of the render process (Linux: 0 normal, 19 lowest).
RENDER_NICENESS = 10


def _lower_priority() -> None:
    """Make the render process take only the CPU the stack (control loop, perception, monitor,
    planner) leaves: a real D435 computes depth on its own chip. With Linux's autogroup
    scheduling a process's niceness only counts within its session's group, so the worker
    leads a session of its own (it still exits when its pipe closes) and sets that group's
    niceness too."""
    os.setsid()
    os.nice(RENDER_NICENESS)
    try:
        with open("/proc/self/autogroup", "w") as group:
            group.write(str(RENDER_NICENESS))
    except OSError:
        pass  # no autogroup scheduling here: the process's niceness is what counts


def _render_worker(conn: multiprocessing.connection.Connection, world_config: WorldConfig, spec: CameraSpec) -> None:
    """Render process main: answer each snapshot with the depth image's bytes until EOF."""
    _lower_priority()
    with tempfile.TemporaryDirectory(prefix="swerve_render_") as urdf_dir:
        try:
            renderer = _SceneRenderer(world_config, spec, urdf_dir)
        except Exception as e:  # report why the worker cannot start, then exit
            conn.send(("error", f"{type(e).__name__}: {e}"))
            return
        conn.send(("ready", ""))
        try:
            while True:
                try:
                    snapshot = conn.recv()
                except EOFError:
                    return
                conn.send_bytes(renderer.render(snapshot).tobytes())
        finally:
            renderer.close()


class DepthRenderer:
    """A spawned render process with its own pybullet copy of the cell.

    ``render`` blocks in a pipe read, which releases the GIL, so the caller's other threads
    (the control loop) keep running while the frame is drawn.
    """

    def __init__(self, world_config: WorldConfig, spec: CameraSpec, start_timeout_s: float = 60.0):
        self.spec = spec
        context = multiprocessing.get_context("spawn")  # never fork a process holding a zenoh session
        self._conn, child_conn = context.Pipe()
        self._process = context.Process(
            target=_render_worker, args=(child_conn, world_config, spec), name="swerve-sim-render", daemon=True
        )
        self._process.start()
        child_conn.close()
        self._lock = threading.Lock()
        if not self._conn.poll(start_timeout_s):
            self.close()
            raise RuntimeError(f"depth renderer: the render process did not start within {start_timeout_s} s")
        try:
            status, message = self._conn.recv()
        except EOFError as e:
            self.close()
            raise RuntimeError("depth renderer: the render process exited while starting") from e
        if status != "ready":
            self.close()
            raise RuntimeError(f"depth renderer: the render process failed to start: {message}")

    def render(self, snapshot: WorldSnapshot, timeout_s: float = 10.0) -> np.ndarray:
        """(H, W) uint16 depth units of ``snapshot``. Raises RuntimeError if the worker fails."""
        with self._lock:
            try:
                self._conn.send(snapshot)
                if not self._conn.poll(timeout_s):
                    raise RuntimeError(f"depth renderer: no frame within {timeout_s} s")
                data = self._conn.recv_bytes()
            except (EOFError, OSError) as e:
                raise RuntimeError("depth renderer: the render process is gone") from e
        return np.frombuffer(data, dtype=np.uint16).reshape(self.spec.height, self.spec.width)

    def close(self) -> None:
        """Stop the render process (it exits at the pipe's end of file); idempotent."""
        if self._conn.closed:
            return
        self._conn.close()
        self._process.join(timeout=5.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=5.0)


def make_depth_frame(spec: CameraSpec, depth_units: np.ndarray, stamp_ns: int) -> schemas.DepthFrame:
    """The DepthFrame message of one rendered image."""
    return schemas.DepthFrame(
        stamp_ns=int(stamp_ns),
        frame_id=spec.frame_id,
        width=spec.width,
        height=spec.height,
        depth=depth_units,
        depth_scale=spec.depth_scale_m,
        fx=spec.fx,
        fy=spec.fy,
        cx=spec.cx,
        cy=spec.cy,
        camera_to_base=spec.camera2base,
    )


class SimCamera:
    """The simulator's DepthCamera: frames of the live world at ``rate_hz`` of simulated time.

    Parameters
    ----------
    world : SimWorld
        The simulating world (snapshots are taken from it).
    renderer : DepthRenderer
        A started render process holding a copy of that world; closed by :meth:`close`.
    rate_hz : float
        Frames per simulated second. When rendering is slower, frames come as fast as they
        render, each stamped with the simulated time of its snapshot.
    clock : object with ``now_ns()`` and ``time_factor``
        The simulator's clock (``services.bridge.base.SimulatedClock``).
    """

    def __init__(self, world: SimWorld, renderer: DepthRenderer, rate_hz: float, clock):
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"camera rate_hz: expected > 0, got {rate_hz}")
        self.spec = renderer.spec
        self.rate_hz = float(rate_hz)
        self._world = world
        self._renderer: DepthRenderer | None = renderer
        self._clock = clock
        self._next_due_ns: int | None = None

    def connect(self) -> None:
        """The render process is started by DepthRenderer; refused after close."""
        if self._renderer is None:
            raise RuntimeError("SimCamera.connect: the camera is closed")

    def read(self, timeout_s: float) -> schemas.DepthFrame | None:
        """Wait for the next frame time (simulated), render the world then; None on timeout."""
        if self._renderer is None:
            raise RuntimeError("SimCamera.read: the camera is closed")
        period_ns = int(round(1e9 / self.rate_hz))
        now_ns = self._clock.now_ns()
        if self._next_due_ns is None:
            self._next_due_ns = now_ns
        deadline_wall_s = time.monotonic() + timeout_s
        while now_ns < self._next_due_ns:
            remaining_wall_s = deadline_wall_s - time.monotonic()
            if remaining_wall_s <= 0.0:
                return None
            # Simulated time runs time_factor times faster than the wall clock.
            wait_s = (self._next_due_ns - now_ns) * 1e-9 / self._clock.time_factor
            time.sleep(min(max(wait_s, 0.0005), remaining_wall_s))
            now_ns = self._clock.now_ns()
        snapshot = self._world.snapshot()
        # Next slot on the frame grid after now: a slow render skips slots, it does not queue them.
        missed = (now_ns - self._next_due_ns) // period_ns
        self._next_due_ns += (missed + 1) * period_ns
        depth_units = self._renderer.render(snapshot)
        return make_depth_frame(self.spec, depth_units, snapshot.stamp_ns)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
