"""Forward and inverse kinematics of the UR arms, vectorised over configurations and poses.

Forward kinematics chains the URDF joint origins with numpy (one batched product per joint),
checked against pinocchio in the tests. Inverse kinematics is the closed form of the UR
geometry derived directly in the URDF's frames (base_link, z up; no DH table, no base
rotation to undo):

* the wrist-3 centre ``P3 = p_tool0 - d6 z_tool0`` lies at height-independent distance ``d4``
  (the sum of the shoulder/elbow/wrist y offsets) from the plane of the arm, which gives the
  two shoulder solutions ``q1``;
* ``z_tool0`` is wrist_2's y axis, ``cos q5 = y_shoulder · z_tool0`` gives the two wrist
  solutions, and ``q2 + q3 + q4`` and ``q6`` follow from the tool axes;
* the planar two-link problem of the wrist-2 centre gives the two elbow solutions.

Where the closed form degenerates (wrist singularity ``sin q5 ≈ 0``: only ``q4 + q6`` is
determined, so ``q6`` is taken from a seed; at the shoulder and elbow boundaries the
``asin``/``acos`` arguments reach ±1), every solution is checked by forward kinematics and
refined by a damped Newton iteration, or rejected. The check uses the UR chain's FK in closed
form (``_fk_error_sq``: tool0 in the shoulder frame from the sines and cosines of q2, q2 + q3,
q2 + q3 + q4, q5, q6), the same transform as the chained joint frames to 1e-11 (the URDF
rounds its quarter turns to 1e-9 rad), in a fifth of the numpy operations.

Everything runs on whole paths at once and the cost is numpy's per-call overhead (about a
microsecond an operation at 500 poses) more than arithmetic, so the code counts operations:
contiguous rows, one operation for several rows where it can, no tiny-array numpy.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from services.common.robot_model import RobotModel
from services.common.transforms import invert_transform, matrix_to_pose

# |sin q5| below this: q6 is not determined by the pose and comes from the seed.
_WRIST_SINGULAR_SIN = 1e-6
# asin/acos arguments up to this far beyond ±1 are boundary poses (clipped, then checked).
_BOUNDARY_SLACK = 1e-9
# A solution whose FK misses the pose by more than this (m, rad) is refined...
_REFINE_TOL = 1e-10
# ...and rejected if still above this after refinement.
_ACCEPT_TOL = 1e-8
_NEWTON_ITERATIONS = 8
_NEWTON_DAMPING = 1e-9
# Relative slack on the joint speed check (float rounding of the path's timing).
_SPEED_SLACK = 1e-9
_TWO_PI = 2.0 * np.pi
# Guards a denominator that is zero only where the result is rejected anyway.
_TINY = 1e-300
# Per branch bit: the sign of the branch's square root, and the shoulder's half turn.
_BIT_SIGN = np.array([1.0, -1.0])
_BIT_HALF_TURN = np.array([0.0, np.pi])

# Branch labels of ik_all's 8 solutions: (shoulder, wrist, elbow) bits, solution k = 4s + 2w + e.
_ALL_SHOULDER = np.array([0, 0, 0, 0, 1, 1, 1, 1])
_ALL_WRIST = np.array([0, 0, 1, 1, 0, 0, 1, 1])
_ALL_ELBOW = np.array([0, 1, 0, 1, 0, 1, 0, 1])


# Rotation columns of a quaternion (x, y, z, w) times its squared norm, as a quadratic form:
# entry (column c, row r) is sum of _QUATERNION_TO_COLUMNS[3c + r, 4a + b] q_a q_b.
def _quaternion_form() -> np.ndarray:
    x, y, z, w = range(4)
    terms = [  # column x, then y, then z; each (coefficient, a, b) of q_a q_b
        [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)], [(2, x, y), (2, w, z)], [(2, x, z), (-2, w, y)],
        [(2, x, y), (-2, w, z)], [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)], [(2, y, z), (2, w, x)],
        [(2, x, z), (2, w, y)], [(2, y, z), (-2, w, x)], [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)],
    ]
    form = np.zeros((9, 16))
    for entry, entry_terms in enumerate(terms):
        for coefficient, a, b in entry_terms:
            form[entry, 4 * a + b] = coefficient
    return form


_QUATERNION_TO_COLUMNS = _quaternion_form()

# Columns of a frame turned by a rotation about its own axis: about x turns (y, z), about
# y turns (z, x), about z turns (x, y).
_TURNED_COLUMNS = ((1, 2), (2, 0), (0, 1))


@dataclass(frozen=True)
class _Chain:
    """Per-model constants of the kinematics."""

    origins: np.ndarray        # (6, 4, 4) parent link → joint frame at q = 0
    axes: np.ndarray           # (6, 3) joint axes (coordinate axes, checked)
    turned_columns: tuple[tuple[int, int], ...]  # per joint, see _TURNED_COLUMNS
    wrist_32tool0: np.ndarray  # (4, 4)
    wrist_32tcp: np.ndarray    # (4, 4)
    tcp2tool0: np.ndarray      # (4, 4)
    wrist_32gripper: np.ndarray | None  # (4, 4), None without a gripper
    arm_plane: np.ndarray      # (2, 10) cos and sin of the joint sums → wrist-3 centre, see _fk_error_sq
    # UR geometry (m), see the module docstring.
    d1: float
    d4: float
    d5: float
    d6: float
    l2: float
    l3: float


@functools.lru_cache(maxsize=16)
def _chain(model: RobotModel) -> _Chain:
    geometry = _ur_geometry(model)
    axes = np.asarray(model.joint_axes, dtype=float)
    gripper = None
    if "gripper" in model.collision_link_names:
        gripper = model.wrist_32tool0 @ model.tool02gripper
    d5, l2, l3 = geometry["d5"], geometry["l2"], geometry["l3"]
    # Rows x and z of the wrist-3 centre in the shoulder frame (height d1 left out) over
    # cos(q2, q23, q234, q5, q6) then sin(...): l2 c2 + l3 c23 - d5 s234 and
    # -l2 s2 - l3 s23 - d5 c234.
    arm_plane = np.zeros((2, 10))
    arm_plane[0, [0, 1, 7]] = l2, l3, -d5
    arm_plane[1, [5, 6, 2]] = -l2, -l3, -d5
    return _Chain(origins=np.asarray(model.joint_origins, dtype=float), axes=axes,
                  arm_plane=arm_plane,
                  turned_columns=tuple(_TURNED_COLUMNS[int(np.argmax(a))] for a in axes),
                  wrist_32tool0=model.wrist_32tool0,
                  wrist_32tcp=model.wrist_32tool0 @ model.tool02tcp,
                  tcp2tool0=invert_transform(model.tool02tcp), wrist_32gripper=gripper,
                  **geometry)


def _ur_geometry(model: RobotModel) -> dict[str, float]:
    """The UR parameters of the URDF chain; ValueError if the chain is not UR-shaped."""
    o = np.asarray(model.joint_origins)
    y, z = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    ry90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    rx_90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    eye = np.eye(3)
    params = dict(d1=o[0, 2, 3], l2=o[2, 2, 3], l3=o[3, 2, 3], d5=o[5, 2, 3],
                  d4=o[1, 1, 3] + o[2, 1, 3] + o[4, 1, 3], d6=model.wrist_32tool0[1, 3])
    expected = [
        (eye, [0, 0, params["d1"]]), (ry90, [0, o[1, 1, 3], 0]), (eye, [0, o[2, 1, 3], params["l2"]]),
        (ry90, [0, 0, params["l3"]]), (eye, [0, o[4, 1, 3], 0]), (eye, [0, 0, params["d5"]]),
    ]
    shaped = all(np.allclose(o[i, :3, :3], r, atol=1e-9) and np.allclose(o[i, :3, 3], t, atol=1e-12)
                 for i, (r, t) in enumerate(expected))
    shaped &= np.allclose(np.asarray(model.joint_axes), [z, y, y, y, z, y], atol=1e-12)
    shaped &= np.allclose(model.wrist_32tool0[:3, :3], rx_90, atol=1e-9)
    shaped &= np.allclose(model.wrist_32tool0[:3, 3], [0, params["d6"], 0], atol=1e-12)
    if not shaped:
        raise ValueError(f"{model.urdf_path} is not a UR-shaped chain; the analytic IK does not apply")
    return {k: float(v) for k, v in params.items()}


def ur_geometry(model: RobotModel) -> dict[str, float]:
    """The UR link lengths d1, d4, d5, d6, l2, l3 (m) of the model's chain (module docstring);
    ValueError if the chain is not UR-shaped."""
    return _ur_geometry(model)


# --------------------------------------------------------------------------- forward kinematics
#
# Internally a transform is kept in "column layout": an array (4, 3, N) holding, for N poses,
# the columns x, y, z and the translation of the upper 3 rows. Every elementwise step then
# runs on contiguous (N,) rows, and a product with a constant 4 × 4 is one (4, 4) @ (4, 3N)
# matrix product.


def _as_configurations(q: np.ndarray) -> tuple[np.ndarray, bool]:
    """(N, 6) or (6,) joint positions → contiguous (6, N) and whether the input was one."""
    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    q2 = q[None] if single else q
    if q2.ndim != 2 or q2.shape[1] != 6:
        raise ValueError(f"joint positions must have shape (6,) or (N, 6), got {q.shape}")
    if not np.all(np.isfinite(q2)):
        raise ValueError("joint positions contain NaN or inf")
    return np.ascontiguousarray(q2.T), single


def _times(columns: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Column-layout transforms (4, 3, N) times a constant (4, 4): (4, 3, N)."""
    n = columns.shape[2]
    return (transform.T @ columns.reshape(4, 3 * n)).reshape(4, 3, n)


def _to_columns(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) → column layout (4, 3, N)."""
    return np.ascontiguousarray(T[:, :3, :].transpose(2, 1, 0))


def _pose_columns(poses_t: np.ndarray) -> np.ndarray:
    """Poses, transposed (7, N) ``[x, y, z, qx, qy, qz, qw]``, contiguous → column layout (4, 3, N).

    The same transform as ``transforms.pose_to_matrix``, written straight into the column
    layout: the rotation is a quadratic form of the quaternion divided by its squared norm, so
    all nine entries are one (9, 16) @ (16, N) product of the quaternion's outer products.
    """
    quat = poses_t[3:]
    outer = (quat[:, None] * quat[None]).reshape(16, -1)
    out = np.empty((4, 3, poses_t.shape[1]))
    np.divide(_QUATERNION_TO_COLUMNS @ outer, np.einsum("kn,kn->n", quat, quat),
              out=out[:3].reshape(9, -1))
    out[3] = poses_t[:3]
    return out


def _to_matrices(columns: np.ndarray) -> np.ndarray:
    """Column layout (..., 4, 3, N) → (N, ..., 4, 4)."""
    lead = columns.shape[:-3]
    n = columns.shape[-1]
    out = np.zeros((n,) + lead + (4, 4))
    out[..., :3, :] = np.moveaxis(columns, -1, 0).swapaxes(-1, -2)
    out[..., 3, 3] = 1.0
    return out


def _joint_frames(chain: _Chain, q_t: np.ndarray) -> np.ndarray:
    """base_link → joint i frames of (6, N) configurations, column layout (6, 4, 3, N).

    Each frame is the previous one times the joint origin, then turned about its coordinate
    axis by q_i, which only mixes two columns.
    """
    c, s = np.cos(q_t), np.sin(q_t)
    n = q_t.shape[1]
    frames = np.empty((6, 4, 3, n))
    frames[0] = chain.origins[0, :3, :].T[:, :, None]
    for i, (a, b) in enumerate(chain.turned_columns):
        if i:
            np.matmul(chain.origins[i].T, frames[i - 1].reshape(4, 3 * n),
                      out=frames[i].reshape(4, 3 * n))
        col_a, col_b = frames[i, a], frames[i, b]
        s_a, s_b = s[i] * col_a, s[i] * col_b
        col_a *= c[i]
        col_a += s_b
        col_b *= c[i]
        col_b -= s_a
    return frames


def tcp_transforms(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """base_link → TCP transforms.

    Parameters
    ----------
    model : RobotModel
    q : (6,) or (N, 6) joint positions, rad.

    Returns
    -------
    (4, 4) or (N, 4, 4)
    """
    chain = _chain(model)
    q_t, single = _as_configurations(q)
    out = _to_matrices(_times(_joint_frames(chain, q_t)[5], chain.wrist_32tcp))
    return out[0] if single else out


def tcp_poses(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """TCP poses ``[x, y, z, qx, qy, qz, qw]`` in base_link: q (6,) or (N, 6) → (7,) or (N, 7)."""
    return matrix_to_pose(tcp_transforms(model, q))


def link_transforms(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """base_link → link frame of every collision link.

    Parameters
    ----------
    model : RobotModel
    q : (N, 6) joint positions, rad ((6,) gives (L, 4, 4)).

    Returns
    -------
    (N, L, 4, 4) in the order of ``model.collision_link_names``: base_link (identity), the six
    moving links, then the gripper box centre frame when a gripper is fitted.
    """
    out = columns_to_transforms(link_columns(model, q))
    return out[0] if np.ndim(q) == 1 else out


def link_columns(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """The frames of :func:`link_transforms` in column layout: q (N, 6) or (6,) rad →
    (L, 4, 3, N), per link the columns x, y, z and the origin of the rotation rows, each over
    the N configurations (contiguous rows, for callers that transform points at every
    configuration)."""
    chain = _chain(model)
    q_t, _ = _as_configurations(q)
    n = q_t.shape[1]
    frames = np.empty((len(model.collision_link_names), 4, 3, n))
    frames[0] = np.eye(4)[:, :3, None]
    frames[1:7] = _joint_frames(chain, q_t)
    if chain.wrist_32gripper is not None:
        frames[7] = _times(frames[6], chain.wrist_32gripper)
    return frames


def columns_to_transforms(columns: np.ndarray) -> np.ndarray:
    """Column layout (..., 4, 3, N) (:func:`link_columns`) → homogeneous (N, ..., 4, 4)."""
    return _to_matrices(columns)


# --------------------------------------------------------------------------- analytic IK


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles in [-π, π]."""
    return angle - _TWO_PI * np.rint(angle * (1.0 / _TWO_PI))


def _cos_sin(angle: np.ndarray) -> np.ndarray:
    """cos and sin of angles (...) rad, stacked (2, ...), through t = tan(angle / 2).

    cos = (1 - t²) / (1 + t²), sin = 2t / (1 + t²), within 3e-16 of np.cos and np.sin: numpy
    2.x has a SIMD tan but calls libm for double cos and sin, so this is 2-3x faster from a
    few hundred angles on. (At angle = ±π, t is about 1.6e16, finite.)
    """
    t = np.tan(angle * 0.5)
    out = np.empty((2,) + t.shape)
    np.multiply(t, t, out=out[0])
    inverse = 1.0 / (1.0 + out[0])
    np.subtract(1.0, out[0], out=out[0])
    out[0] *= inverse
    np.multiply(t, 2.0 * inverse, out=out[1])
    return out


def _clip_unit(x: np.ndarray) -> np.ndarray:
    """x clipped to [-1, 1] (two ufuncs: np.clip's dispatch costs more at these sizes)."""
    return np.minimum(np.maximum(x, -1.0), 1.0)


def _shoulder_frame_targets(tool0: np.ndarray, c1: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """tool0's x axis, z axis and origin in the shoulder frames of q1 (base_link turned by q1
    about z): tool0 (4, 3, N), cos and sin of q1 (S, N) → (3 components, 3 vectors, S, N)."""
    vectors = tool0[[0, 2, 3], :, None]                       # (3 vectors, 3 components, 1, N)
    out = np.empty((3, 3) + c1.shape)
    np.multiply(c1, vectors[:, 0], out=out[0])
    out[0] += s1 * vectors[:, 1]
    np.multiply(c1, vectors[:, 1], out=out[1])
    out[1] -= s1 * vectors[:, 0]
    out[2] = vectors[:, 2]
    return out


def _analytic(chain: _Chain, tool0: np.ndarray, shoulder: np.ndarray, wrist: np.ndarray,
              elbow: np.ndarray, q6_seed: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form solutions of chosen branches.

    Parameters
    ----------
    tool0 : (4, 3, N) base_link → tool0, column layout.
    shoulder, wrist, elbow : branch bits of the K solutions wanted per pose, each (K,) or (1,)
        (broadcast; a single shoulder or elbow bit saves work).
    q6_seed : (N,) q6 used where the wrist is singular.

    Returns
    -------
    q : (6, K, N) rad, not wrapped (q1 within [-2π, 3π/2], q4 within ±3π, the others in
        [-π, π]), finite but meaningless where ``exists`` is False.
    exists : (K, N) bool. singular : (K, N) bool, |sin q5| below the singularity threshold.
    targets : (3, 3, S, N) ``_shoulder_frame_targets`` of the returned q1, S = 1 for a single
        shoulder bit, else K.
    Solutions are not yet checked by FK.
    """
    shoulder_sign, wrist_sign, elbow_sign = (_BIT_SIGN[b][:, None] for b in (shoulder, wrist, elbow))
    z_t, p = tool0[2], tool0[3]
    p3 = p - chain.d6 * z_t                                  # wrist-3 centre
    # At r = 0 the ratio is huge (unreachable) rather than a division by zero.
    ratio = chain.d4 / np.maximum(np.hypot(p3[0], p3[1]), _TINY)
    reach_shoulder = np.abs(ratio) <= 1.0 + _BOUNDARY_SLACK
    # q1 such that the wrist-3 centre is d4 off the arm plane, sin(psi - q1) = d4 / r:
    # psi - alpha (shoulder 0) or psi - π + alpha (shoulder 1).
    psi = np.arctan2(p3[1], p3[0])
    alpha = np.arcsin(_clip_unit(ratio))
    q1 = (psi - _BIT_HALF_TURN[shoulder][:, None]) - shoulder_sign * alpha
    targets = _shoulder_frame_targets(tool0, np.cos(q1), np.sin(q1))
    (x_sx, z_sx, p_sx), (x_sy, z_sy, _), (x_sz, z_sz, p_sz) = targets

    # z_tool0 is wrist_2's y axis; in the shoulder frame it is (s5 c234, c5, -s5 s234).
    c5 = z_sy
    s5 = wrist_sign * np.hypot(z_sx, z_sz)
    singular = np.abs(s5) < _WRIST_SINGULAR_SIN
    inverse_s5 = 1.0 / np.where(singular, 1.0, s5)           # no 0/0 at an exact singularity
    c234, s234 = z_sx * inverse_s5, -z_sz * inverse_s5
    q234 = np.arctan2(s234, c234)
    # q6 from the tool x axis, (s6 s234 - c5 c6 c234, s5 c6, c5 c6 s234 + s6 c234).
    q6 = np.arctan2(s234 * x_sx + c234 * x_sz, c5 * (s234 * x_sz - c234 * x_sx) + s5 * x_sy)

    if singular.any():
        # Only q4 + q6 is fixed by the pose: take q6 from the seed, derive q234 from it.
        branch, pose = np.nonzero(singular)
        x_s, z_s, _ = np.broadcast_to(targets, (3, 3) + singular.shape)[:, :, branch, pose].swapaxes(0, 1)
        c5s = np.broadcast_to(c5, singular.shape)[branch, pose]
        q6s = q6_seed[pose]
        c6, s6 = np.cos(q6s), np.sin(q6s)
        x_w2 = c6 * x_s - s6 * np.cross(z_s, x_s, axis=0)      # the tool y axis is z × x
        x_w1 = c5s * x_w2 - s5[branch, pose] * z_s
        q6[branch, pose] = q6s
        q234[branch, pose] = np.arctan2(x_w1[2], -x_w1[0])
        c234, s234 = np.cos(q234), np.sin(q234)

    # Planar two-link problem of the wrist-2 centre W = P3 - d5 z_w1 in the arm plane.
    x = (p_sx - chain.d6 * z_sx) + chain.d5 * s234
    zp = (chain.d1 - p3[2]) - chain.d5 * c234
    c3 = (x * x + zp * zp - (chain.l2 ** 2 + chain.l3 ** 2)) * (0.5 / (chain.l2 * chain.l3))
    reach_elbow = np.abs(c3) <= 1.0 + _BOUNDARY_SLACK
    c3 = _clip_unit(c3)
    q3 = elbow_sign * np.arccos(c3)
    s3 = elbow_sign * np.sqrt(1.0 - c3 * c3)
    q2 = np.arctan2(zp, x) - np.arctan2(chain.l3 * s3, chain.l2 + chain.l3 * c3)

    q = np.empty((6,) + q2.shape)   # q2 depends on every branch bit
    q[0] = q1
    q[1] = q2
    q[2] = q3
    np.subtract(q234 - q2, q3, out=q[3])
    q[4] = np.arctan2(s5, c5)
    q[5] = q6
    return q, reach_shoulder & reach_elbow, singular, targets


def _branch_of(chain: _Chain, q: np.ndarray) -> tuple[int, int]:
    """(shoulder, elbow) branch bits of a configuration (6,), as _analytic numbers them.

    Shoulder 0 puts the wrist-3 centre on the +x side of the shoulder frame
    (l2 cos q2 + l3 cos(q2 + q3) - d5 sin(q2 + q3 + q4) >= 0); elbow 0 has sin q3 >= 0.
    """
    q2, q3, q4 = float(q[1]), float(q[2]), float(q[3])
    reach = chain.l2 * math.cos(q2) + chain.l3 * math.cos(q2 + q3) - chain.d5 * math.sin(q2 + q3 + q4)
    return int(reach < 0.0), int(math.sin(q3) < 0.0)


def _pose_error(chain: _Chain, tool0: np.ndarray, q_t: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Error of configurations q_t (6, M) against target tool0 poses (4, 3, M).

    Returns the twist error (6, M) [position (m); rotation vector (rad)], the position error
    norm (M,), the rotation angle (M,), and the joint frames (6, 4, 3, M).
    """
    frames = _joint_frames(chain, q_t)
    reached = _times(frames[5], chain.wrist_32tool0)
    dp = tool0[3] - reached[3]
    # target R · reached Rᵀ = Σ_k t_k r_kᵀ: trace Σ t_k·r_k, axis·sin(angle) = ½ Σ r_k × t_k.
    cos_angle = 0.5 * (np.einsum("krm,krm->m", tool0[:3], reached[:3]) - 1.0)
    axis_sin = 0.5 * np.cross(reached[:3], tool0[:3], axis=1).sum(axis=0)
    sin_angle = np.sqrt(np.einsum("rm,rm->m", axis_sin, axis_sin))
    angle = np.arctan2(sin_angle, cos_angle)
    scale = np.where(sin_angle > 1e-12, angle / np.maximum(sin_angle, 1e-12), 1.0)
    twist = np.concatenate([dp, axis_sin * scale])
    return twist, np.sqrt(np.einsum("rm,rm->m", dp, dp)), angle, frames


def _refine(chain: _Chain, tool0: np.ndarray, q_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Damped Newton on the tool0 pose from q_t (6, M): refined q_t and accepted (M,) bool."""
    q_t = q_t.copy()
    for _ in range(_NEWTON_ITERATIONS):
        twist, pos_err, rot_err, frames = _pose_error(chain, tool0, q_t)
        todo = (pos_err > _REFINE_TOL) | (rot_err > _REFINE_TOL)
        if not np.any(todo):
            break
        axes = np.einsum("ik,ikrm->irm", chain.axes, frames[:, :3])             # (6, 3, M)
        lever = _times(frames[5], chain.wrist_32tool0)[3] - frames[:, 3]         # (6, 3, M)
        jac = np.concatenate([np.cross(axes, lever, axis=1), axes], axis=1)       # (6 q, 6, M)
        jac = jac.transpose(2, 1, 0)                                              # (M, 6, 6 q)
        jt = jac.swapaxes(1, 2)
        step = np.linalg.solve(jt @ jac + _NEWTON_DAMPING * np.eye(6), jt @ twist.T[..., None])
        q_t[:, todo] += step[todo, :, 0].T
    _, pos_err, rot_err, _ = _pose_error(chain, tool0, q_t)
    return q_t, (pos_err <= _ACCEPT_TOL) & (rot_err <= _ACCEPT_TOL)


def _fk_error_sq(chain: _Chain, q_t: np.ndarray, targets: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Squared error of the tool0 poses of configurations q_t (6, M) against targets.

    ``targets`` (3, 3, M) are the tool0 targets' x axis, z axis and origin turned into the
    shoulder frame of q_t's q1 (``_shoulder_frame_targets``, from cos and sin of that q1).
    Forward kinematics in closed form there, the same transform as chaining the joint frames
    (``_joint_frames``; the tests compare them) in a fifth of the numpy operations: tool0 has

    * z axis ``(s5 c234, c5, -s5 s234)``,
    * x axis ``(s6 s234 - c5 c6 c234, s5 c6, c5 c6 s234 + s6 c234)``,
    * origin ``(l2 c2 + l3 c23 - d5 s234, d4, d1 - l2 s2 - l3 s23 - d5 c234) + d6 z``,

    with ``c23 = cos(q2 + q3)``, ``c234 = cos(q2 + q3 + q4)``.

    Returns
    -------
    position_sq : (M,) m², squared distance of the tool0 origins.
    rotation_sq : (M,) |Δx|² + |Δz|² of the x and z axes, at least 4 sin²(θ / 2) of the
        rotation error θ (the Frobenius norm over all three axes is 8 sin²(θ / 2)).
    """
    m = q_t.shape[1]
    angles = q_t[1:].copy()
    angles[1] += angles[0]
    angles[2] += angles[1]
    trig = _cos_sin(angles).reshape(10, m)
    _, _, c234, c5, c6, _, _, s234, s5, s6 = trig
    fk = np.empty((3, 3, m))                     # [component, vector: x axis, z axis, origin]
    c5c6 = c5 * c6
    np.subtract(s6 * s234, c5c6 * c234, out=fk[0, 0])
    np.multiply(s5, c6, out=fk[1, 0])
    np.add(c5c6 * s234, s6 * c234, out=fk[2, 0])
    np.multiply(s5, c234, out=fk[0, 1])
    fk[1, 1] = c5
    np.multiply(s5, s234, out=fk[2, 1])
    np.negative(fk[2, 1], out=fk[2, 1])
    plane = chain.arm_plane @ trig
    np.add(plane[0], chain.d6 * fk[0, 1], out=fk[0, 2])
    np.add(chain.d6 * c5, chain.d4, out=fk[1, 2])
    np.add(plane[1], chain.d6 * fk[2, 1], out=fk[2, 2])
    fk[2, 2] += chain.d1
    fk -= targets
    squared = np.einsum("cvm,cvm->vm", fk, fk)
    return squared[2], squared[0] + squared[1]


def _check_and_refine(chain: _Chain, tool0: np.ndarray, targets: np.ndarray, q_t: np.ndarray,
                      exists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FK-check solutions q_t (6, M) for tool0 targets (4, 3, M); refine the inexact ones.

    ``targets`` (3, 3, M) are the same targets in the shoulder frames of q_t (see
    ``_fk_error_sq``). Returns q_t (refined columns replaced) and ok (M,): exists and FK within
    tolerance.
    """
    ok = exists.copy()
    rows = np.nonzero(exists)[0]
    if rows.size == 0:
        return q_t, ok
    all_rows = rows.size == exists.size
    position_sq, rotation_sq = _fk_error_sq(chain, q_t if all_rows else q_t[:, rows],
                                            targets if all_rows else targets[:, :, rows])
    inexact = (position_sq > _REFINE_TOL ** 2) | (rotation_sq > _REFINE_TOL ** 2)
    if inexact.any():
        refine_rows = rows[inexact]
        refined, accepted = _refine(chain, tool0[:, :, refine_rows], q_t[:, refine_rows])
        q_t = q_t.copy()
        q_t[:, refine_rows] = _wrap(refined)
        ok[refine_rows] = accepted
    return q_t, ok


def _as_targets(base2tcp: np.ndarray) -> np.ndarray:
    T = np.asarray(base2tcp, dtype=float)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"TCP transforms must have shape (4, 4) or (N, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("TCP transforms contain NaN or inf")
    rot = T[:, :3, :3]
    if not np.allclose(rot @ np.swapaxes(rot, 1, 2), np.eye(3), atol=1e-6):
        raise ValueError("TCP transforms have rotation parts that are not orthonormal")
    return T


def _all_solutions(chain: _Chain, tool0: np.ndarray, q6_seed: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The 8 branches of tool0 poses (4, 3, N), FK-checked: q (N, 8, 6), valid (N, 8)."""
    n = tool0.shape[2]
    q, exists, _, targets = _analytic(chain, tool0, _ALL_SHOULDER, _ALL_WRIST, _ALL_ELBOW, q6_seed)
    tool0_per_solution = np.broadcast_to(tool0[:, :, None, :], (4, 3, 8, n)).reshape(4, 3, 8 * n)
    flat_q, flat_ok = _check_and_refine(chain, tool0_per_solution, targets.reshape(3, 3, 8 * n),
                                        q.reshape(6, 8 * n), exists.reshape(-1))
    return _wrap(flat_q.reshape(6, 8, n).transpose(2, 1, 0)), flat_ok.reshape(8, n).T


def ik_all(model: RobotModel, base2tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All closed-form IK solutions of TCP poses.

    Parameters
    ----------
    model : RobotModel
    base2tcp : (N, 4, 4) base_link → TCP.

    Returns
    -------
    solutions : (N, 8, 6) rad in [-π, π]; solution ``k = 4 s + 2 w + e`` is the shoulder (s),
        wrist (w: sign of q5) and elbow (e: sign of q3) branch; NaN where invalid.
    valid : (N, 8) bool, the solution exists and its FK reproduces the pose.
        At a wrist singularity q6 is set to 0 (any q6 works there with q4 adjusted).
    """
    chain = _chain(model)
    tool0 = _to_columns(_as_targets(base2tcp) @ chain.tcp2tool0)
    q, valid = _all_solutions(chain, tool0, np.zeros(tool0.shape[2]))
    q = np.where(valid[..., None], q, np.nan)
    return q, valid


def _unwrap_into_limits(model: RobotModel, q: np.ndarray, seed: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Shift each joint of q (..., 6) by 2πk to the nearest of seed (..., 6) inside the limits.

    Returns the shifted q and (...) bool: every joint inside its limits.
    """
    lower, upper = model.position_lower_rad, model.position_upper_rad
    out = q + _TWO_PI * np.rint((seed - q) / _TWO_PI)
    out = np.where(out > upper, out - _TWO_PI, out)
    out = np.where(out < lower, out + _TWO_PI, out)
    inside = np.all((out >= lower) & (out <= upper), axis=-1)
    return out, inside


def ik_nearest(model: RobotModel, base2tcp: np.ndarray, seed_q: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per pose, the IK solution closest to a seed.

    Parameters
    ----------
    model : RobotModel
    base2tcp : (N, 4, 4) base_link → TCP.
    seed_q : (6,) or (N, 6) rad.

    Returns
    -------
    q : (N, 6) rad, each joint unwrapped by 2πk toward the seed and inside the limits (NaN
        rows where no solution exists). ok : (N,) bool.
    At a wrist singularity the seed's q6 is kept.
    """
    chain = _chain(model)
    tool0 = _to_columns(_as_targets(base2tcp) @ chain.tcp2tool0)
    n = tool0.shape[2]
    seed = np.asarray(seed_q, dtype=float)
    if seed.shape not in ((6,), (n, 6)):
        raise ValueError(f"seed_q must have shape (6,) or ({n}, 6), got {seed.shape}")
    if not np.all(np.isfinite(seed)):
        raise ValueError("seed_q contains NaN or inf")
    seed = np.broadcast_to(seed, (n, 6))
    q, valid = _all_solutions(chain, tool0, np.ascontiguousarray(seed[:, 5]))
    q, inside = _unwrap_into_limits(model, q, seed[:, None, :])
    valid = valid & inside
    distance = np.where(valid, np.sum((q - seed[:, None, :]) ** 2, axis=2), np.inf)
    best = np.argmin(distance, axis=1)
    rows = np.arange(n)
    ok = valid[rows, best]
    return np.where(ok[:, None], q[rows, best], np.nan), ok


# --------------------------------------------------------------------------- path IK


@dataclass
class PathIKResult:
    """Joint trajectory of a Cartesian path.

    Attributes
    ----------
    positions : (N, 6) rad; rows of unreachable points are NaN.
    ok : True when every point is reachable on the branch and no step is too fast.
    unreachable_indices : (K,) int, points with no solution on the branch or outside the
        joint limits once unwrapped continuously from the start.
    jump_indices : (J,) int, points i whose step from i - 1 (from start_q for i = 0) exceeds a
        joint speed limit at the path's timing.
    message : "" when ok, else what failed and where.
    """

    positions: np.ndarray
    ok: bool
    unreachable_indices: np.ndarray
    jump_indices: np.ndarray
    message: str


def _track_labels(candidates: np.ndarray, usable: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Continuity tracking of two candidates per point.

    Each point takes the usable candidate nearest to the previous point's choice (the first
    point: nearest to ``start``). Each step is one of four maps of the label {0, 1}: keep,
    swap, or a constant; the label of every point follows from the last constant step before
    it and the parity of the swaps since, all without a loop over points.

    Parameters
    ----------
    candidates : (6, 2, M) solutions, rad (any turn: distances are taken modulo 2π).
    usable : (2, M) bool, at least one True per point.
    start : (6,)

    Returns
    -------
    (M,) int label (0 or 1) per point, always a usable one.
    """
    m = candidates.shape[2]
    # The first point in plain Python: numpy costs more than the arithmetic on 2 x 6 numbers.
    start_q = start.tolist()
    d_start = [sum(math.remainder(a - b, _TWO_PI) ** 2 for a, b in zip(candidate, start_q))
               if is_usable else math.inf
               for candidate, is_usable in zip(candidates[:, :, 0].T.tolist(), usable[:, 0].tolist())]
    first = int(d_start[1] < d_start[0])
    labels = np.empty(m, dtype=np.intp)
    labels[0] = first
    if m == 1:
        return labels
    # d[l, l', j]: distance from label l at point j to label l' at point j + 1 over q5 and q6
    # (a wrist flip negates q5 and turns q6 by π; q1 is common to both candidates).
    wrist = candidates[4:]
    gap = _wrap(wrist[:, :, None, :-1] - wrist[:, None, :, 1:])
    d = np.where(usable[None, :, 1:], np.einsum("jabm,jabm->abm", gap, gap), np.inf)
    to_one = d[:, 1] < d[:, 0]                        # (2, M - 1): next label from label 0, 1
    constant = to_one[0] == to_one[1]
    parity = np.logical_xor.accumulate(to_one[0] > to_one[1])   # of the swaps up to each step
    last_constant = np.maximum.accumulate(np.where(constant, np.arange(m - 1), -1))
    anchor = np.maximum(last_constant, 0)
    base = np.where(last_constant >= 0, to_one[0, anchor] ^ parity[anchor], bool(first))
    labels[1:] = base ^ parity
    return labels


def _index_summary(indices: np.ndarray, limit: int = 10) -> str:
    shown = ", ".join(str(int(i)) for i in indices[:limit])
    more = f", … ({len(indices)} in all)" if len(indices) > limit else ""
    return f"[{shown}{more}]"


def _validate_path(times_s: np.ndarray, poses: np.ndarray, start_q: np.ndarray, model: RobotModel
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked (times (N,), poses transposed to a contiguous (7, N), start_q (6,))."""
    times = np.asarray(times_s, dtype=float)
    poses = np.asarray(poses, dtype=float)
    start = np.asarray(start_q, dtype=float)
    if times.ndim != 1 or times.shape[0] < 2:
        raise ValueError(f"times_s must have shape (N,) with N >= 2, got {times.shape}")
    if poses.shape != (times.shape[0], 7):
        raise ValueError(f"poses must have shape ({times.shape[0]}, 7), got {poses.shape}")
    if start.shape != (6,):
        raise ValueError(f"start_q must have shape (6,), got {start.shape}")
    # Strided rows would make every elementwise op on the poses several times slower.
    poses_t = np.ascontiguousarray(poses.T)
    for name, a in (("times_s", times), ("poses", poses_t), ("start_q", start)):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} contains NaN or inf")
    if (times[1:] <= times[:-1]).any():
        raise ValueError(f"times_s must increase strictly, got a step of {np.diff(times).min()} s")
    norm_sq = np.einsum("kn,kn->n", poses_t[3:], poses_t[3:])
    if ((norm_sq < (1.0 - 1e-3) ** 2) | (norm_sq > (1.0 + 1e-3) ** 2)).any():
        norm_error = np.abs(np.sqrt(norm_sq) - 1.0)
        bad = np.nonzero(norm_error > 1e-3)[0]
        raise ValueError(f"pose quaternions must have unit norm; indices {_index_summary(bad)} "
                         f"are off by up to {norm_error.max():.3g}")
    if ((start < model.position_lower_rad) | (start > model.position_upper_rad)).any():
        raise ValueError(f"start_q {start.tolist()} is outside the joint limits")
    return times, poses_t, start


def path_ik(model: RobotModel, times_s: np.ndarray, poses: np.ndarray, start_q: np.ndarray
            ) -> PathIKResult:
    """Joint trajectory of a TCP path on one IK branch, continuous from the measured joints.

    The shoulder and elbow branches are those of ``start_q``; the wrist branch follows the
    path continuously (q5 changes sign only through the wrist singularity, where q6 is
    continued from the previous points). Joints are unwrapped continuously from ``start_q``,
    so multi-turn wrists (wrist_3 at 9 rad) come out as they were measured.

    Parameters
    ----------
    model : RobotModel
    times_s : (N,) s, strictly increasing, N >= 2.
    poses : (N, 7) TCP poses ``[x, y, z, qx, qy, qz, qw]`` in base_link.
    start_q : (6,) rad, the measured joints (inside the limits).

    Returns
    -------
    PathIKResult. No point is skipped: unreachable points and steps faster than the joint
    speed limits are listed by index and make ``ok`` False.
    """
    times, poses_t, start = _validate_path(times_s, poses, start_q, model)
    chain = _chain(model)
    n = times.shape[0]
    tool0 = _times(_pose_columns(poses_t), chain.tcp2tool0)
    shoulder, elbow = _branch_of(chain, start)
    shoulder_bit, wrist_bits, elbow_bit = np.array([shoulder]), np.array([0, 1]), np.array([elbow])

    # Both wrist branches of the start's (shoulder, elbow) branch at every point; one q1, so
    # one set of shoulder-frame targets for both.
    cand, exists, singular, targets = _analytic(chain, tool0, shoulder_bit, wrist_bits, elbow_bit,
                                                np.full(n, start[5]))
    targets = targets[:, :, 0]
    usable = exists & ~singular
    resolved = usable[0] | usable[1]
    chosen = np.zeros((6, n))
    if resolved.all():
        labels = _track_labels(cand, usable, start)
        chosen = np.where(labels == 0, cand[:, 0], cand[:, 1])
    elif resolved.any():
        regular = np.nonzero(resolved)[0]
        labels = _track_labels(cand[:, :, regular], usable[:, regular], start)
        chosen[:, regular] = cand[:, labels, regular]
    # Wrist-singular points: q6 continued from the previous two points (rare: a loop is fine).
    for i in np.nonzero((exists[0] | exists[1]) & ~resolved)[0]:
        previous = chosen[:, i - 1] if i > 0 and resolved[i - 1] else start
        q6_seed = previous[5]
        if i > 1 and resolved[i - 2] and resolved[i - 1]:
            q6_seed = previous[5] + _wrap(previous[5] - chosen[5, i - 2])
        c, e, _, t = _analytic(chain, tool0[:, :, i:i + 1], shoulder_bit, wrist_bits, elbow_bit,
                               np.array([q6_seed]))
        distance = np.where(e[:, 0], np.sum(_wrap(c[:, :, 0] - previous[:, None]) ** 2, 0), np.inf)
        chosen[:, i] = c[:, int(np.argmin(distance)), 0]
        targets[:, :, i] = t[:, :, 0, 0]
        resolved[i] = True

    chosen, checked = _check_and_refine(chain, tool0, targets, chosen, resolved)
    no_solution = np.flatnonzero(~checked)

    # Continuous unwrapping from start_q over the solved points, in path order; (6, N) here.
    joints = np.full((6, n), np.nan)
    if no_solution.size < n:
        solved = chosen if no_solution.size == 0 else chosen[:, checked]
        steps = np.empty_like(solved)
        np.subtract(solved[:, 0], start, out=steps[:, 0])
        np.subtract(solved[:, 1:], solved[:, :-1], out=steps[:, 1:])
        unwrapped = np.cumsum(_wrap(steps), axis=1)
        unwrapped += start[:, None]
        if no_solution.size == 0:
            joints = unwrapped
        else:
            joints[:, checked] = unwrapped
    beyond = ((joints < model.position_lower_rad[:, None])
              | (joints > model.position_upper_rad[:, None])).any(axis=0)
    outside = np.flatnonzero(beyond)
    if outside.size:
        joints[:, outside] = np.nan
    unreachable = np.union1d(no_solution, outside) if outside.size else no_solution

    jumps = _speed_jumps(model, times, joints, start)
    positions = np.ascontiguousarray(joints.T)
    ok = unreachable.size == 0 and jumps.size == 0
    message = ""
    if not ok:
        parts = []
        if no_solution.size:
            parts.append(f"{no_solution.size} of {n} points unreachable on the start branch "
                         f"(shoulder {shoulder}, elbow {elbow}) at indices "
                         f"{_index_summary(no_solution)}")
        if outside.size:
            parts.append(f"{outside.size} points outside the joint limits at indices "
                         f"{_index_summary(outside)}")
        if jumps.size:
            parts.append(f"joint speed above the limit at {jumps.size} steps, indices "
                         f"{_index_summary(jumps)}")
        message = "path_ik: " + "; ".join(parts)
    return PathIKResult(positions, ok, unreachable, jumps, message)


def _speed_jumps(model: RobotModel, times: np.ndarray, joints: np.ndarray, start: np.ndarray
                 ) -> np.ndarray:
    """Indices i whose step from i - 1 (start_q for i = 0, over the first interval) is faster
    than a joint speed limit; joints (6, N) rad, NaN columns never count as a jump."""
    dt = np.empty_like(times)
    dt[0] = times[1] - times[0]
    np.subtract(times[1:], times[:-1], out=dt[1:])
    steps = np.empty_like(joints)
    np.subtract(joints[:, 0], start, out=steps[:, 0])
    np.subtract(joints[:, 1:], joints[:, :-1], out=steps[:, 1:])
    np.abs(steps, out=steps)
    limit = (model.velocity_limit_rad_s * (1.0 + _SPEED_SLACK))[:, None] * dt
    return np.flatnonzero((steps > limit).any(axis=0))
