"""The IK's FK check: closed-form UR forward kinematics against the chained URDF joints."""

from __future__ import annotations

import numpy as np
import pytest

from services.common import kinematics
from services.common.kinematics import tcp_transforms
from services.common.robot_model import MODELS, RobotConfig, load_robot


def _chained_tool0(chain, q_t):
    """tool0 (4, 3, M) by chaining the URDF joint frames (the FK tested against pinocchio)."""
    return kinematics._times(kinematics._joint_frames(chain, q_t)[5], chain.wrist_32tool0)


def _shoulder_targets(tool0, q1):
    return kinematics._shoulder_frame_targets(tool0, np.cos(q1)[None], np.sin(q1)[None])[:, :, 0]


@pytest.mark.parametrize("name", MODELS)
def test_closed_form_fk_reproduces_the_chained_urdf_fk(name):
    chain = kinematics._chain(load_robot(RobotConfig(model=name)))
    q_t = np.random.default_rng(3).uniform(-9.0, 9.0, size=(6, 2000))
    tool0 = _chained_tool0(chain, q_t)
    position_sq, rotation_sq = kinematics._fk_error_sq(chain, q_t, _shoulder_targets(tool0, q_t[0]))
    # The URDF writes the quarter turns rounded to 1e-9 rad (5e-12 off); nothing else differs.
    assert np.sqrt(position_sq).max() < 1e-10
    assert np.sqrt(rotation_sq).max() < 1e-10


@pytest.mark.parametrize("name", MODELS)
def test_closed_form_fk_error_is_the_pose_error_of_other_joints(name):
    chain = kinematics._chain(load_robot(RobotConfig(model=name)))
    rng = np.random.default_rng(4)
    q_t = rng.uniform(-np.pi, np.pi, size=(6, 500))
    target_q = q_t + rng.normal(scale=1e-3, size=q_t.shape)
    target_q[0] = q_t[0]                    # the targets are turned by the checked q1
    target = _chained_tool0(chain, target_q)
    position_sq, rotation_sq = kinematics._fk_error_sq(chain, q_t, _shoulder_targets(target, q_t[0]))
    difference = target - _chained_tool0(chain, q_t)
    np.testing.assert_allclose(position_sq, np.einsum("rm,rm->m", difference[3], difference[3]),
                               rtol=1e-6, atol=1e-18)
    np.testing.assert_allclose(rotation_sq, np.einsum("krm,krm->m", difference[::2], difference[::2]),
                               rtol=1e-6, atol=1e-18)
    assert position_sq.min() > 1e-12 and rotation_sq.min() > 1e-12


def test_cos_sin_matches_numpy_including_half_turns():
    angles = np.concatenate([np.random.default_rng(5).uniform(-20.0, 20.0, 5000),
                             np.pi * np.arange(-6, 7), np.pi * (np.arange(-6, 7) + 0.5), [1e-300, -0.0]])
    cos_sin = kinematics._cos_sin(angles)
    np.testing.assert_allclose(cos_sin[0], np.cos(angles), rtol=0, atol=1e-15)
    np.testing.assert_allclose(cos_sin[1], np.sin(angles), rtol=0, atol=1e-15)


def test_check_refines_a_solution_the_closed_form_would_miss():
    model = load_robot()
    chain = kinematics._chain(model)
    q = np.array([[0.4, -1.3, 1.6, -1.9, -1.4, 2.0], [-2.1, -0.7, -1.2, 2.2, 0.9, -0.4]]).T
    tool0 = _chained_tool0(chain, q)
    corrupted = q.copy()
    corrupted[2, 0] += 1e-7             # a slightly wrong elbow: 30 nm at the tool, above tolerance
    targets = _shoulder_targets(tool0, corrupted[0])
    checked, ok = kinematics._check_and_refine(chain, tool0, targets, corrupted, np.array([True, True]))
    assert ok.all()
    assert abs(checked[2, 0] - q[2, 0]) < 1e-9           # refined back onto the pose
    np.testing.assert_array_equal(checked[:, 1], corrupted[:, 1])   # the exact one is untouched
    reached = tcp_transforms(model, checked.T)
    np.testing.assert_allclose(reached, tcp_transforms(model, q.T), atol=1e-10)
