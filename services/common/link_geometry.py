"""Collision geometry of the robot's links: convex hulls for python-fcl and covering spheres.

Every collision body of :attr:`RobotModel.collision_link_names` (the URDF collision mesh of each
arm link, the gripper box) gets

* its **convex hull** (trimesh/qhull), optionally padded outward by ``padding_m``: the hull is
  dilated by a polyhedron that contains the ball of radius ``padding_m`` (Minkowski sum with a
  circumscribed icosphere), so every point of the true ``padding_m`` offset lies inside it and
  no hull point lies farther out than ``padding_m / _PAD_INRADIUS`` (≈ 1.07 × padding);
* a few **covering spheres** whose union contains the whole hull solid, not only its vertices.
  The hull is cut by a grid of planes along its principal axes, with cells about as large as
  the body is thin (a slab chain along an arm link, a plate of cells across the flat gripper);
  each cell's piece of the hull is a convex polytope, and its sphere is the minimum enclosing
  ball of that polytope's vertices. Padding adds ``padding_m / _PAD_INRADIUS`` to every radius,
  which covers the padded hull exactly (the Minkowski sum of the covered solid).

Because the spheres cover the solid, ``|c - o| - r`` over a link's spheres is a valid lower
bound of the link's distance to anything, which is what the vectorised broad phase of
:mod:`services.common.collision` and the perception self-filter rely on.

Geometry is built once per (robot model, padding) and shared; the unpadded hull and cover of a
mesh file are built once per process.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import fcl
import numpy as np
import trimesh
from scipy.optimize import linprog, minimize
from scipy.spatial import ConvexHull, HalfspaceIntersection

from services.common import kinematics
from services.common.robot_model import RobotModel

# The padding polyhedron: an icosphere (42 vertices) scaled so that its inscribed sphere has
# radius 1; its vertices then lie at 1 / _PAD_INRADIUS ≈ 1.07.
_PAD_ICOSPHERE = trimesh.creation.icosphere(subdivisions=1)
_PAD_INRADIUS = float(np.min(np.einsum(
    "ij,ij->i", _PAD_ICOSPHERE.face_normals, _PAD_ICOSPHERE.vertices[_PAD_ICOSPHERE.faces[:, 0]])))
_PAD_DIRECTIONS = np.asarray(_PAD_ICOSPHERE.vertices) / _PAD_INRADIUS

# Cover cells are never smaller than this (keeps the sphere count bounded for thin bodies).
_MIN_CELL_SIZE_M = 0.02
# A cell piece thinner than this (Chebyshev radius) is a sliver of the hull's boundary that
# the neighbouring cells' spheres already contain; it gets no sphere of its own.
_MIN_CELL_INRADIUS_M = 1e-7
# Radii are rounded up by this so float rounding never leaves a vertex outside.
_RADIUS_SLACK_M = 1e-9


@dataclass(frozen=True)
class LinkGeometry:
    """Collision geometry of one body, in its link frame.

    Attributes
    ----------
    name : the collision link name.
    hull_vertices : (V, 3) m, convex hull of the collision mesh, padded.
    hull_faces : (F, 3) int, outward-oriented triangles of the hull.
    sphere_centers : (S, 3) m.
    sphere_radii : (S,) m; the spheres' union contains the whole (padded) hull.
    """

    name: str
    hull_vertices: np.ndarray
    hull_faces: np.ndarray
    sphere_centers: np.ndarray
    sphere_radii: np.ndarray


class RobotCollisionModel:
    """Link hulls and covering spheres of a robot, posed at joint configurations.

    Parameters
    ----------
    model : RobotModel
    padding_m : float, ≥ 0, outward offset of every body (m).

    Attributes
    ----------
    model : RobotModel
    padding_m : float
    links : list of LinkGeometry in the order of ``model.collision_link_names``.
    link_names : tuple of str, the same order.
    sphere_link_index : (S_total,) int, the link of every sphere.
    sphere_radii : (S_total,) m.
    sphere_centers_local : (S_total, 3) m, every sphere's centre in its link frame.
    link_sphere_slices : per link, the slice of its (contiguous) spheres in the S_total axis.
    """

    def __init__(self, model: RobotModel, padding_m: float = 0.0) -> None:
        padding_m = float(padding_m)
        if not np.isfinite(padding_m) or padding_m < 0.0:
            raise ValueError(f"padding_m must be finite and >= 0, got {padding_m}")
        self.model = model
        self.padding_m = padding_m
        self.links = list(_robot_link_geometry(model, padding_m))
        self.link_names = tuple(link.name for link in self.links)
        self.sphere_link_index = np.concatenate(
            [np.full(len(link.sphere_radii), i) for i, link in enumerate(self.links)])
        self.sphere_radii = np.concatenate([link.sphere_radii for link in self.links])
        self.sphere_centers_local = np.concatenate([link.sphere_centers for link in self.links])
        # Spheres of one link are contiguous: one (3N, 4) @ (4, S_l) product per link.
        bounds = np.cumsum([0] + [len(link.sphere_radii) for link in self.links])
        self.link_sphere_slices = tuple(slice(a, b) for a, b in zip(bounds[:-1], bounds[1:]))
        self._homogeneous_centers = [
            np.vstack([link.sphere_centers.T, np.ones(len(link.sphere_radii))])
            for link in self.links]
        self._fcl_geometries = _robot_fcl_geometries(model, padding_m)
        self._fcl_meshes = _robot_fcl_meshes(model, padding_m)

    def link_transforms(self, q: np.ndarray) -> np.ndarray:
        """base_link → link frames: q (N, 6) rad → (N, L, 4, 4); (6,) → (L, 4, 4)."""
        return kinematics.link_transforms(self.model, q)

    def sphere_centers(self, q: np.ndarray) -> np.ndarray:
        """Covering sphere centres in base_link: q (N, 6) rad → (N, S_total, 3) m."""
        q = np.asarray(q, dtype=float)
        if q.ndim != 2:
            raise ValueError(f"sphere_centers needs q of shape (N, 6), got {q.shape}")
        return self.sphere_centers_from_transforms(self.link_transforms(q))

    def sphere_centers_from_transforms(self, link2base: np.ndarray) -> np.ndarray:
        """Sphere centres from link transforms: (N, L, 4, 4) → (N, S_total, 3) m."""
        n = link2base.shape[0]
        out = np.empty((n, len(self.sphere_radii), 3))
        for i, (spheres, centers) in enumerate(zip(self.link_sphere_slices,
                                                    self._homogeneous_centers)):
            rows = link2base[:, i, :3, :].reshape(-1, 4) @ centers
            out[:, spheres] = rows.reshape(n, 3, -1).transpose(0, 2, 1)
        return out

    def sphere_centers_from_columns(self, link_columns: np.ndarray) -> np.ndarray:
        """Sphere centres, sphere-major, from link frames in column layout
        (``kinematics.link_columns``): (L, 4, 3, N) → (S_total, 3, N) m."""
        n = link_columns.shape[3]
        out = np.empty((len(self.sphere_radii), 3, n))
        for link, (spheres, centers) in enumerate(zip(self.link_sphere_slices, self._homogeneous_centers)):
            np.matmul(centers.T, link_columns[link].reshape(4, 3 * n), out=out[spheres].reshape(-1, 3 * n))
        return out

    def fcl_geometries(self) -> list:
        """One shared ``fcl.Convex`` per link (its padded hull, link frame)."""
        return list(self._fcl_geometries)

    def fcl_meshes(self) -> list:
        """One shared ``fcl.BVHModel`` per link: the triangles of its padded hull, link frame
        (slower than the Convex, but exact where GJK on a large hull is not)."""
        return list(self._fcl_meshes)

    def fcl_objects(self, q: np.ndarray) -> list:
        """One ``fcl.CollisionObject`` per link, posed at the configuration q (6,) rad."""
        q = np.asarray(q, dtype=float)
        if q.shape != (6,):
            raise ValueError(f"fcl_objects needs one configuration of shape (6,), got {q.shape}")
        return [fcl.CollisionObject(geometry, fcl_transform(T))
                for geometry, T in zip(self._fcl_geometries, self.link_transforms(q))]


def fcl_transform(A2B: np.ndarray) -> fcl.Transform:
    """A (4, 4) homogeneous transform as an ``fcl.Transform``."""
    return fcl.Transform(np.ascontiguousarray(A2B[:3, :3]), np.ascontiguousarray(A2B[:3, 3]))


def fcl_convex(vertices: np.ndarray, faces: np.ndarray) -> fcl.Convex:
    """An ``fcl.Convex`` of a convex polytope: vertices (V, 3) m, triangles (F, 3) int."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int32)
    fcl_faces = np.hstack([np.full((len(faces), 1), 3, dtype=np.int32), faces]).ravel()
    return fcl.Convex(vertices, len(faces), fcl_faces)


def fcl_bvh(vertices: np.ndarray, faces: np.ndarray) -> fcl.BVHModel:
    """An ``fcl.BVHModel`` of a triangle mesh: vertices (V, 3) m, triangles (F, 3) int."""
    model = fcl.BVHModel()
    model.beginModel(len(vertices), len(faces))
    model.addSubModel(np.ascontiguousarray(vertices, dtype=np.float64),
                      np.ascontiguousarray(faces, dtype=np.int32))
    model.endModel()
    return model


def padded_hull(vertices: np.ndarray, padding_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Convex hull of points, dilated so that it contains their ``padding_m`` offset.

    Parameters
    ----------
    vertices : (V, 3) m, V ≥ 4 points not all in one plane.
    padding_m : float ≥ 0.

    Returns
    -------
    hull_vertices : (H, 3) m
    hull_faces : (F, 3) int, outward-oriented.
    """
    points = np.asarray(vertices, dtype=float)
    if padding_m > 0.0:
        points = (points[:, None, :] + padding_m * _PAD_DIRECTIONS[None]).reshape(-1, 3)
    hull = trimesh.convex.convex_hull(points)
    return np.asarray(hull.vertices, dtype=float), np.asarray(hull.faces, dtype=np.int64)


def sphere_cover(hull_vertices: np.ndarray,
                 cell_size_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Spheres whose union contains the convex hull of ``hull_vertices``.

    Parameters
    ----------
    hull_vertices : (V, 3) m.
    cell_size_m : edge of the grid cells along the principal axes; default: the body's
        thinnest principal extent (not below 2 cm).

    Returns
    -------
    centers : (S, 3) m
    radii : (S,) m
    """
    points = np.asarray(hull_vertices, dtype=float)
    hull = ConvexHull(points)
    # Triangulated coplanar facets repeat one plane; drop the repeats.
    planes = np.unique(np.round(hull.equations, 12), axis=0)
    normals, offsets = planes[:, :3], -planes[:, 3]

    mean = points.mean(axis=0)
    _, eigenvectors = np.linalg.eigh((points - mean).T @ (points - mean))
    axes = eigenvectors[:, ::-1].T                       # rows: principal axes, longest first
    coords = (points - mean) @ axes.T
    low, high = coords.min(axis=0), coords.max(axis=0)
    extents = high - low
    if cell_size_m is None:
        cell_size_m = max(float(extents.min()), _MIN_CELL_SIZE_M)
    counts = np.maximum(1, np.round(extents / cell_size_m).astype(int))
    cuts = [low[i] + extents[i] * np.linspace(0.0, 1.0, counts[i] + 1) for i in range(3)]

    centers, radii = [], []
    for cell in np.ndindex(*counts):
        cell_normals = [normals]
        cell_offsets = [offsets]
        for axis, k in enumerate(cell):
            cell_normals.append(np.stack([axes[axis], -axes[axis]]))
            cell_offsets.append(np.array([cuts[axis][k + 1] + mean @ axes[axis],
                                          -(cuts[axis][k] + mean @ axes[axis])]))
        piece = _polytope_vertices(np.concatenate(cell_normals), np.concatenate(cell_offsets))
        if piece is None:
            continue
        center, radius = _enclosing_ball(piece)
        centers.append(center)
        radii.append(radius)
    return np.array(centers), np.array(radii)


def box_vertices(size_m: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) m of a box of extents ``size_m`` (3,) centred at the origin."""
    half = 0.5 * np.asarray(size_m, dtype=float)
    return np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T * half


def _polytope_vertices(normals: np.ndarray, offsets: np.ndarray) -> np.ndarray | None:
    """Vertices of ``{x : normals x <= offsets}``, or None when it has (almost) no interior."""
    norms = np.linalg.norm(normals, axis=1)
    # Chebyshev centre: the interior point qhull's halfspace intersection needs.
    lp = linprog(np.array([0.0, 0.0, 0.0, -1.0]), A_ub=np.column_stack([normals, norms]),
                 b_ub=offsets, bounds=[(None, None)] * 3 + [(0.0, None)], method="highs")
    if lp.status != 0 or lp.x[3] < _MIN_CELL_INRADIUS_M:
        return None
    return HalfspaceIntersection(np.column_stack([normals, -offsets]), lp.x[:3]).intersections


def _enclosing_ball(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Near-minimal ball containing all points: centre (3,), radius (exact max distance)."""
    start = 0.5 * (points.min(axis=0) + points.max(axis=0))
    x0 = np.append(start, np.max(np.sum((points - start) ** 2, axis=1)))
    constraint = {
        "type": "ineq",
        "fun": lambda x: x[3] - np.sum((points - x[:3]) ** 2, axis=1),
        "jac": lambda x: np.column_stack([2.0 * (points - x[:3]), np.ones(len(points))]),
    }
    result = minimize(lambda x: x[3], x0, jac=lambda x: np.array([0.0, 0.0, 0.0, 1.0]),
                      constraints=[constraint], method="SLSQP",
                      options={"maxiter": 200, "ftol": 1e-14})
    # The optimiser only places the centre; the radius is measured, so the ball always
    # contains every point even if SLSQP stopped early.
    center = result.x[:3] if np.all(np.isfinite(result.x)) else start
    radius = float(np.sqrt(np.max(np.sum((points - center) ** 2, axis=1)))) + _RADIUS_SLACK_M
    return center, radius


@functools.lru_cache(maxsize=None)
def _unpadded_mesh_geometry(mesh_path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    try:
        mesh = trimesh.load(mesh_path, force="mesh")
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot load collision mesh {mesh_path}") from e
    return _unpadded_geometry(np.asarray(mesh.vertices, dtype=float))


@functools.lru_cache(maxsize=None)
def _unpadded_box_geometry(size_m: tuple[float, float, float]):
    return _unpadded_geometry(box_vertices(np.array(size_m)))


def _unpadded_geometry(vertices: np.ndarray):
    hull_vertices, hull_faces = padded_hull(vertices, 0.0)
    centers, radii = sphere_cover(hull_vertices)
    return hull_vertices, hull_faces, centers, radii


def _link_geometry(name: str, unpadded, padding_m: float) -> LinkGeometry:
    hull_vertices, hull_faces, centers, radii = unpadded
    if padding_m > 0.0:
        hull_vertices, hull_faces = padded_hull(hull_vertices, padding_m)
        radii = radii + padding_m / _PAD_INRADIUS
    arrays = [np.array(a) for a in (hull_vertices, hull_faces, centers, radii)]
    for a in arrays:
        a.setflags(write=False)
    return LinkGeometry(name, *arrays)


@functools.lru_cache(maxsize=None)
def _robot_link_geometry(model: RobotModel, padding_m: float) -> tuple[LinkGeometry, ...]:
    links = []
    for name in model.collision_link_names:
        if name in model.collision_mesh_paths:
            unpadded = _unpadded_mesh_geometry(model.collision_mesh_paths[name])
        else:
            # The one body without a mesh is the gripper box, centred in its own frame.
            unpadded = _unpadded_box_geometry(tuple(float(v) for v in model.gripper_box_size_m))
        links.append(_link_geometry(name, unpadded, padding_m))
    return tuple(links)


@functools.lru_cache(maxsize=None)
def _robot_fcl_geometries(model: RobotModel, padding_m: float) -> tuple:
    return tuple(fcl_convex(link.hull_vertices, link.hull_faces)
                 for link in _robot_link_geometry(model, padding_m))


@functools.lru_cache(maxsize=None)
def _robot_fcl_meshes(model: RobotModel, padding_m: float) -> tuple:
    return tuple(fcl_bvh(link.hull_vertices, link.hull_faces)
                 for link in _robot_link_geometry(model, padding_m))
