"""Benchmark of the monitor's collision check: a 500-waypoint trajectory against 10 obstacles.

The trajectory is a real free-drive demonstration (pick_and_place_1) resampled to 500
waypoints; the obstacles are convex hulls of 30-60 random points, 6-14 cm across: one across
the path, two near misses (1-5 cm from the arm at their closest), seven elsewhere in the
workspace at least 5 cm from every link along the whole trajectory. Every moving link and the
gripper are checked.

Ours (:func:`services.common.collision.check_trajectory` on a trajectory prepared once, the
obstacles prepared per call as the monitor does per ObstacleSet):

* ``first_hit``: the monitor's question, the first colliding waypoint (stop_at_first);
* ``all_waypoints``: every waypoint decided (stop_at_first=False);
* ``all_waypoints_exact_clearance``: the same plus the exact minimum clearance per link;
* ``monitor_first_collision_ahead``: the executive's call (first hit from the current index,
  the goal check, the collision distance along the path), trajectory geometry cached.

Peers, in the same process and run:

* ``naive_fcl_mesh``: per waypoint, every link's URDF collision mesh (fcl BVH; the gripper
  as an fcl Box) against every obstacle mesh (fcl BVH) with ``fcl.collide``, every waypoint;
* ``naive_fcl_mesh_first_hit``: the same loop stopped at the first colliding waypoint;
* ``brute_fcl_hull``: fcl GJK distance between the convex hulls ours uses for every
  (waypoint, link, obstacle).

Quality figures (against references computed untimed): agreement of ours with the hull
overlap reference (the hulls' triangles, fcl BVH collide, plus containment), per waypoint;
the first colliding index of ours, the reference and the mesh peer; mesh-peer collisions ours
misses (must be 0: the hull contains the mesh); the error of our minimum clearance per link
against the brute-force GJK distances.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import time
import types

import fcl
import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from services.common import kinematics
from services.common import resources
from services.common.collision import check_trajectory, prepare_obstacles, prepare_trajectory
from services.common.link_geometry import RobotCollisionModel, fcl_transform
from services.common.robot_model import load_robot
from services.monitor import checks

from .browser import browser_missing
from .common import HostStallMeter, process_cpu_s

N_WAYPOINTS = 500
N_OBSTACLES = 10
DEMO = "pick_and_place_1"
SEED = 3


def demo_trajectory(n_waypoints: int = N_WAYPOINTS) -> np.ndarray:
    """The demo's joint positions resampled uniformly in time: (n_waypoints, 6) rad."""
    demo = np.load(resources.recording(DEMO))
    times, positions = demo["times"], demo["positions"]
    resampled = np.linspace(times[0], times[-1], n_waypoints)
    return np.column_stack([np.interp(resampled, times, positions[:, j]) for j in range(6)])


def hull_obstacle(obstacle_id: int, center: np.ndarray, size_m: float,
                  rng: np.random.Generator) -> types.SimpleNamespace:
    """A convex hull of 30-60 random points in a cube of edge size_m around center, with the
    fields of schemas.Obstacle that the check reads."""
    points = center + rng.uniform(-0.5, 0.5, (int(rng.integers(30, 61)), 3)) * size_m
    vertices = points[ConvexHull(points).vertices]
    return types.SimpleNamespace(id=obstacle_id, vertices=vertices.astype(np.float32),
                                 faces=ConvexHull(vertices).simplices.astype(np.int32))


def scenario(collision_model: RobotCollisionModel, positions: np.ndarray, seed: int = SEED):
    """The 10 obstacles described in the module docstring."""
    rng = np.random.default_rng(seed)
    trajectory = prepare_trajectory(collision_model, positions)
    tcp = kinematics.tcp_transforms(collision_model.model, positions)[:, :3, 3]

    def clearance(obstacle) -> float:
        return check_trajectory(collision_model, trajectory, [obstacle], 0.0,
                                stop_at_first=False).min_clearance_m

    obstacles = [hull_obstacle(0, tcp[int(0.8 * len(tcp))], 0.10, rng)]
    while len(obstacles) < 3:
        # Slide an obstacle out from a path point until it clears the arm by 1-5 cm.
        anchor = tcp[int(rng.integers(len(tcp) // 5, 3 * len(tcp) // 5))]
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        size_m = rng.uniform(0.06, 0.12)
        for offset_m in np.arange(0.05, 0.6, 0.01):
            candidate = hull_obstacle(len(obstacles), anchor + offset_m * direction, size_m, rng)
            gap_m = clearance(candidate)
            if gap_m >= 0.01:
                if gap_m <= 0.05:
                    obstacles.append(candidate)
                break
    while len(obstacles) < N_OBSTACLES:
        center = rng.uniform([-0.5, -0.3, 0.05], [0.5, 0.6, 0.7])
        candidate = hull_obstacle(len(obstacles), center, rng.uniform(0.06, 0.14), rng)
        if clearance(candidate) >= 0.05:
            obstacles.append(candidate)
    return obstacles


class NaiveMeshChecker:
    """Per waypoint, every link mesh BVH against every obstacle BVH with fcl.collide."""

    def __init__(self, collision_model: RobotCollisionModel, obstacles) -> None:
        model = collision_model.model
        self.model = model
        self.links = np.flatnonzero(model.moving_link_mask)
        self.link_objects = []
        for l in self.links:
            name = model.collision_link_names[l]
            if name in model.collision_mesh_paths:
                mesh = trimesh.load(model.collision_mesh_paths[name], force="mesh")
                geometry = _bvh(mesh.vertices, mesh.faces)
            else:
                geometry = fcl.Box(*model.gripper_box_size_m)
            self.link_objects.append(fcl.CollisionObject(geometry, fcl.Transform()))
        self.obstacle_objects = [
            fcl.CollisionObject(_bvh(o.vertices, o.faces), fcl.Transform()) for o in obstacles]

    def colliding(self, positions: np.ndarray, stop_at_first: bool) -> np.ndarray:
        """(N,) bool per waypoint (False after the first hit with stop_at_first)."""
        out = np.zeros(len(positions), dtype=bool)
        request = fcl.CollisionRequest()
        for w, q in enumerate(positions):
            link2base = kinematics.link_transforms(self.model, q)
            for l, link_object in zip(self.links, self.link_objects):
                link_object.setTransform(fcl_transform(link2base[l]))
                for obstacle_object in self.obstacle_objects:
                    if fcl.collide(link_object, obstacle_object, request, fcl.CollisionResult()):
                        out[w] = True
                        break
                if out[w]:
                    break
            if out[w] and stop_at_first:
                break
        return out


def brute_hull_distances(collision_model: RobotCollisionModel, trajectory, prepared) -> np.ndarray:
    """fcl GJK signed distance between the hulls of every (waypoint, moving link, obstacle):
    (N, L, O) m."""
    geometries = collision_model.fcl_geometries()
    links = np.flatnonzero(collision_model.model.moving_link_mask)
    request = fcl.DistanceRequest(enable_signed_distance=True)
    out = np.empty((len(trajectory.positions), len(links), len(prepared)))
    for li, l in enumerate(links):
        link_object = fcl.CollisionObject(geometries[l], fcl.Transform())
        for w in range(len(trajectory.positions)):
            link_object.setTransform(fcl_transform(trajectory.link2base[w, l]))
            for o, obstacle in enumerate(prepared):
                out[w, li, o] = fcl.distance(link_object, obstacle.fcl_object, request,
                                             fcl.DistanceResult())
    return out


def hull_overlaps(collision_model: RobotCollisionModel, trajectory, prepared,
                  gjk_distances: np.ndarray) -> np.ndarray:
    """Reference per waypoint: some link hull overlaps some obstacle hull, decided on their
    triangles (fcl BVH collide) or, where GJK claims a penetration the triangles do not show,
    by a vertex of one inside the other. (N,) bool."""
    links = np.flatnonzero(collision_model.model.moving_link_mask)
    meshes = collision_model.fcl_meshes()
    planes = [ConvexHull(collision_model.links[l].hull_vertices).equations for l in links]
    obstacle_meshes = [fcl.CollisionObject(_bvh(o.vertices, o.faces), fcl.Transform())
                       for o in prepared]
    out = np.zeros(len(trajectory.positions), dtype=bool)
    for w in range(len(trajectory.positions)):
        for li, l in enumerate(links):
            T = trajectory.link2base[w, l]
            mesh = fcl.CollisionObject(meshes[l], fcl_transform(T))
            for o, obstacle in enumerate(prepared):
                if fcl.collide(mesh, obstacle_meshes[o], fcl.CollisionRequest(),
                               fcl.CollisionResult()):
                    out[w] = True
                elif gjk_distances[w, li, o] < 0.0:
                    vertex = T[:3, :3] @ collision_model.links[l].hull_vertices[0] + T[:3, 3]
                    local = T[:3, :3].T @ (obstacle.vertices[0] - T[:3, 3])
                    out[w] |= bool(np.all(obstacle.plane_normals @ vertex <= obstacle.plane_offsets)
                                   or np.all(planes[li][:, :3] @ local + planes[li][:, 3] <= 0.0))
    return out


def _bvh(vertices: np.ndarray, faces: np.ndarray) -> fcl.BVHModel:
    model = fcl.BVHModel()
    model.beginModel(len(vertices), len(faces))
    model.addSubModel(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int32))
    model.endModel()
    return model


def _median_ms(function, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times)), result


#: The window after a drop in which a host stall disturbs the reaction (the slowest reactions,
#: a plan from rest, take about 400 ms).
REACTION_WINDOW_S = 0.5


#: Drops in a row with the browser closed, then as many with it open, and so on: the two
#: conditions side by side through the same hour of the machine.
BROWSER_BLOCK = 5
#: How long the console's CPU share is measured with the arm at rest (s).
CONSOLE_IDLE_S = 10.0
#: The console's status panel once its page is connected to a live cell.
CONSOLE_READY = r"^monitor: ?\S+"


def _show_console(viewer, url: str, page_open: bool) -> None:
    if page_open:
        viewer.show(url, CONSOLE_READY)
    else:
        viewer.hide()


def reaction_latency(runs: int, browser: bool = False, browser_cpu_share: float = 0.0) -> dict:
    """In the simulator: from the stamp of the first depth frame showing a box dropped onto
    the path, to the stop reaching the bridge (its JointState turns ``paused``) and to the
    avoiding trajectory starting (its JointState executes ``~avoid``). A whole cell of real
    processes, ``runs`` drops, medians: of all drops, and of those during whose reaction no
    process of this machine was held up (:class:`HostStallMeter` in this process: a shared VM
    sometimes stops everything for 100-400 ms, and a drop caught by that measures the host).

    ``browser``: the cell runs the operator console too, and a headless Chromium shows it for
    every other block of BROWSER_BLOCK drops (closed for the others), so the figures with and
    without a browser come from the same run; the console's CPU share is measured per drop
    (drawing the moving arm) and for CONSOLE_IDLE_S at rest, with and without the page open.
    ``browser_cpu_share``: the browser's processes are capped at that share of one core (a
    browser on another, slow machine: services/bench/browser.py; 0: not capped). The two
    conditions are compared by Mann-Whitney U (:func:`with_against_without`).
    """
    import tempfile
    from pathlib import Path

    from services.common.loopback import free_port
    from services.monitor.scenarios import SCENARIOS

    from .browser import CpuQuota, HeadlessBrowser
    from .cell import Cell

    url = f"http://127.0.0.1:{free_port()}" if browser else None
    console_cpu: list[float] = []  # per drop, share of one core
    browser_cpu: list[float] = []  # per drop, share of one core
    idle_cpu: dict[str, float] = {}
    quota = CpuQuota(browser_cpu_share) if browser and browser_cpu_share > 0 else None
    with tempfile.TemporaryDirectory() as logs, HostStallMeter() as meter, quota or contextlib.nullcontext():
        cell = Cell(Path(logs), console_http=url.removeprefix("http://") if url else None)
        viewer = None
        try:
            cell.runner.wait_for_cell(timeout_s=90.0)
            if browser:
                console = cell.procs["console"].pid
                viewer = HeadlessBrowser(quota)
            reports, shown = [], []
            for drop in range(runs):
                page_open = browser and (drop // BROWSER_BLOCK) % 2 == 1
                if viewer is not None and page_open != (shown[-1] if shown else False):
                    _show_console(viewer, url, page_open)
                cpu0, t0 = (process_cpu_s(console), time.monotonic()) if browser else (0.0, 0.0)
                drawn0 = viewer.cpu_s() if viewer is not None else 0.0
                reports.append(cell.runner.run(SCENARIOS["box_dropped"]))
                if browser:
                    console_cpu.append((process_cpu_s(console) - cpu0) / (time.monotonic() - t0))
                    browser_cpu.append((viewer.cpu_s() - drawn0) / (time.monotonic() - t0))
                shown.append(page_open)
            if viewer is not None:
                for page_open in (False, True):
                    _show_console(viewer, url, page_open)
                    cpu0, t0 = process_cpu_s(console), time.monotonic()
                    time.sleep(CONSOLE_IDLE_S)
                    idle_cpu["page_open" if page_open else "no_page"] = (process_cpu_s(console) - cpu0) / (time.monotonic() - t0)
        finally:
            if viewer is not None:
                viewer.close()
            cell.close()
    stalls = [meter.stalls_ms(r.event_wall_ns, r.event_wall_ns + int(REACTION_WINDOW_S * 1e9)) for r in reports]
    result = reaction_summary(reports, stalls)
    result["limit_ratios_max"] = {name: max(r.limit_ratios[name] for r in reports) for name in reports[0].limit_ratios}
    result["limits_checked_fraction_min"] = min(r.limits_checked_fraction for r in reports)
    if browser:
        for page_open, name in ((False, "without_browser"), (True, "with_browser")):
            picked = [i for i, s in enumerate(shown) if s == page_open]
            result[name] = {**reaction_summary([reports[i] for i in picked], [stalls[i] for i in picked]),
                            "console_cpu_share_median": float(np.median([console_cpu[i] for i in picked])),
                            "browser_cpu_share_median": float(np.median([browser_cpu[i] for i in picked]))}
        result["with_against_without"] = with_against_without(result["with_browser"], result["without_browser"])
        result["console_cpu_share_at_rest"] = idle_cpu
        result["browser_block"] = BROWSER_BLOCK
        # The cap the browser ran under (None: none asked for, or no CPU cgroup could be made).
        result["browser_cpu_share_cap"] = quota.share if quota is not None and quota.path is not None else None
    return result


#: A difference with a larger Mann-Whitney p-value than this is within the run's noise.
NOISE_P = 0.05


def with_against_without(with_page: dict, without_page: dict) -> dict:
    """The reactions with the page open against those without (two :func:`reaction_summary`
    results of one run): per figure (stop, avoiding motion) both medians, their difference and
    the two-sided Mann-Whitney U p-value; ``within_noise`` when no figure's p is below NOISE_P.
    """
    from scipy.stats import mannwhitneyu

    figures = {}
    for figure in ("stop_ms", "avoid_start_ms"):
        a = [v for v in with_page[figure] if v is not None]
        b = [v for v in without_page[figure] if v is not None]
        p = float(mannwhitneyu(a, b, alternative="two-sided").pvalue) if a and b else None
        figures[figure] = {"with_median": float(np.median(a)) if a else None,
                           "without_median": float(np.median(b)) if b else None,
                           "difference_ms": float(np.median(a) - np.median(b)) if a and b else None, "p": p}
    return {**figures, "within_noise": all(f["p"] is not None and f["p"] >= NOISE_P for f in figures.values())}


def reaction_summary(reports, stalls) -> dict:
    """Medians, counts and the 95th percentile of the reactions of ``reports`` (Scenario
    Reports of box drops), with ``stalls`` (per report, the host stalls within its reaction)."""
    undisturbed = [r for r, s in zip(reports, stalls) if not s]

    def median_ms(values):
        values = [v for v in values if v is not None]
        return float(np.median(values)) if values else None

    avoid_ms = [r.avoid_latency_ms for r in reports if r.avoid_latency_ms is not None]
    return {
        "runs": len(reports),
        "stop_median_ms": median_ms([r.stop_latency_ms for r in reports]),
        "avoid_start_median_ms": median_ms([r.avoid_latency_ms for r in reports]),
        "undisturbed_runs": len(undisturbed),
        "stop_median_undisturbed_ms": median_ms([r.stop_latency_ms for r in undisturbed]),
        "avoid_start_median_undisturbed_ms": median_ms([r.avoid_latency_ms for r in undisturbed]),
        "stop_ms": [r.stop_latency_ms for r in reports],
        "avoid_start_ms": [r.avoid_latency_ms for r in reports],
        "host_stalls_ms": [[round(ms) for ms in s] for s in stalls],  # per drop, within its reaction
        "spliced": [r.avoid_spliced for r in reports],  # the avoiding motion took over a moving arm
        # Issue 17's goal: every reaction spliced, none planned from rest (None: no avoidance).
        "spliced_count": sum(r.avoid_spliced is True for r in reports),
        "planned_from_rest_count": sum(r.avoid_spliced is False for r in reports),
        "avoid_start_p95_ms": float(np.percentile(avoid_ms, 95)) if avoid_ms else None,
        "contacts": int(sum(r.contacts for r in reports)),
        "finished": int(sum(r.finished for r in reports)),
        "unfinished_states": [r.states for r in reports if not r.finished],  # what held them
    }


def _drop_count(text: str) -> int:
    count = int(text)
    if count < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {count}")
    return count


class _BrowserAvailable(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=False, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        if browser_missing():
            parser.error(f"{option_string} needs {', '.join(browser_missing())} (make setup installs them)")
        setattr(namespace, self.dest, True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--drops", type=_drop_count, default=DROPS, metavar="N",
                        help=f"box drops in the reaction-latency run (default {DROPS})")
    parser.add_argument("--browser", action=_BrowserAvailable,
                        help="run the console too, a headless Chromium showing it for every other "
                             f"{BROWSER_BLOCK} drops: reactions and the console's CPU with and without it")
    parser.add_argument("--browser-cpu-share", type=_cpu_share, default=BROWSER_CPU_SHARE, metavar="SHARE",
                        help="cap the browser's processes at this share of one core, a browser on a slow "
                             f"machine elsewhere (default {BROWSER_CPU_SHARE}; 0: uncapped, on the cell's cores)")


#: The browser's cap in the benchmark: a quarter of one core (a slow laptop's software renderer).
BROWSER_CPU_SHARE = 0.25


def _cpu_share(text: str) -> float:
    share = float(text)
    if not 0.0 <= share <= os.cpu_count():
        raise argparse.ArgumentTypeError(f"expected a share of one core in [0, {os.cpu_count()}], got {share}")
    return share


#: Issue 17's count of box drops for the reaction figures.
DROPS = 50


def run(quick: bool = False, drops: int = DROPS, browser: bool = False,
        browser_cpu_share: float = BROWSER_CPU_SHARE) -> dict:
    """Run the benchmark; ``quick`` repeats less and skips the simulator's reaction latency
    (the end-to-end tests run that scenario); ``drops`` box drops for it, ``browser`` with the
    console open for every other block of them, capped at ``browser_cpu_share`` of one core
    (:func:`reaction_latency`)."""
    repeats, peer_repeats = (5, 1) if quick else (51, 3)
    model = load_robot()
    collision_model = RobotCollisionModel(model)
    positions = demo_trajectory()
    obstacles = scenario(collision_model, positions)

    prepare_ms, trajectory = _median_ms(lambda: prepare_trajectory(collision_model, positions),
                                        repeats)

    def ours(stop_at_first: bool, exact_clearance: bool):
        return check_trajectory(collision_model, trajectory, prepare_obstacles(obstacles), 0.0,
                                stop_at_first=stop_at_first, exact_clearance=exact_clearance)

    first_ms, first = _median_ms(lambda: ours(True, False), repeats)
    message = types.SimpleNamespace(id="bench", times=np.linspace(0.0, 10.0, len(positions)),
                                    positions=positions)
    checks.trajectory_geometry(collision_model, message)
    monitor_ms, _ = _median_ms(lambda: checks.first_collision_ahead(
        collision_model, message, 0, obstacles), repeats)
    all_ms, every = _median_ms(lambda: ours(False, False), repeats)
    exact_ms, exact = _median_ms(lambda: ours(False, True), repeats)

    naive = NaiveMeshChecker(collision_model, obstacles)
    naive_ms, naive_colliding = _median_ms(lambda: naive.colliding(positions, False), peer_repeats)
    naive_first_ms, _ = _median_ms(lambda: naive.colliding(positions, True), peer_repeats)
    prepared = prepare_obstacles(obstacles)
    brute_ms, brute = _median_ms(lambda: brute_hull_distances(collision_model, trajectory,
                                                              prepared), peer_repeats)
    truth = hull_overlaps(collision_model, trajectory, prepared, brute)
    brute_link_min = np.maximum(brute.min(axis=(0, 2)), 0.0)
    ours_link_min = np.array(list(exact.link_min_clearance_m.values()))

    def first_index(flags: np.ndarray) -> int:
        return int(np.argmax(flags)) if flags.any() else -1

    peers = {
        "naive_fcl_mesh": {"median_ms": naive_ms, "waypoints_decided": N_WAYPOINTS},
        "naive_fcl_mesh_first_hit": {"median_ms": naive_first_ms},
        "brute_fcl_hull": {"median_ms": brute_ms, "narrow_phase_count": int(brute.size)},
    }
    return {
        "area": "monitor",
        "scenario": {"demo": DEMO, "waypoints": N_WAYPOINTS, "obstacles": N_OBSTACLES,
                     "links": int(model.moving_link_mask.sum()), "margin_m": 0.0},
        "median_ms": all_ms,
        "first_hit_ms": first_ms,
        "monitor_first_collision_ahead_ms": monitor_ms,
        "all_waypoints_exact_clearance_ms": exact_ms,
        "prepare_trajectory_ms": prepare_ms,
        "narrow_phase_count": {"first_hit": first.narrow_phase_count,
                               "all_waypoints": every.narrow_phase_count,
                               "all_waypoints_exact_clearance": exact.narrow_phase_count},
        "peers": peers,
        "speedup_vs_best_peer": min(naive_ms, brute_ms) / all_ms,
        "speedup_vs_naive_mesh": naive_ms / all_ms,
        "first_hit_speedup_vs_naive_mesh_first_hit": naive_first_ms / first_ms,
        "quality": {
            "false_negatives_vs_hull": int(np.sum(truth & ~every.colliding)),
            "false_positives_vs_hull": int(np.sum(~truth & every.colliding)),
            "mesh_collisions_missed": int(np.sum(naive_colliding & ~every.colliding)),
            "hull_only_waypoints": int(np.sum(every.colliding & ~naive_colliding)),
            "first_index": {"ours": first.first_hit.index if first.first_hit else -1,
                            "hull_reference": first_index(truth),
                            "naive_fcl_mesh": first_index(naive_colliding)},
            "first_hit_link": first.first_hit.link if first.first_hit else "",
            "colliding_waypoints": int(every.colliding.sum()),
            "max_clearance_error_m": float(np.max(np.abs(ours_link_min - brute_link_min))),
        },
        "reaction_latency": None if quick else reaction_latency(drops, browser, browser_cpu_share),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "python": platform.python_version()},
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
