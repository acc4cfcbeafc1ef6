"""gaphl.core.rotations and gaphl.sim.control against hand-computed rotations and
torques, in numpy and in JAX."""

import math

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gaphl.core import rotations
from gaphl.sim import control


def quat_about(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


@pytest.mark.parametrize("xp", [np, jnp])
def test_rotating_x_by_90_deg_about_z(xp):
    q = xp.asarray(quat_about([0, 0, 1], math.pi / 2), xp.float32)
    np.testing.assert_allclose(rotations.quat_rotate(q, xp.asarray([1.0, 0, 0])), [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(rotations.quat_rotate_inv(q, xp.asarray([0, 1.0, 0])), [1, 0, 0], atol=1e-6)
    assert float(rotations.quat_yaw(q)) == pytest.approx(math.pi / 2, abs=1e-6)
    np.testing.assert_allclose(rotations.yaw_rotate_inv(xp.float32(math.pi / 2), xp.asarray([0, 2.0, 3.0])),
                               [2, 0, 3], atol=1e-6)
    assert isinstance(rotations.quat_rotate(q, xp.asarray([1.0, 0, 0])), np.ndarray if xp is np
                      else jnp.ndarray)


def test_quat_to_mat_matches_mujoco_and_normalises():
    q = np.array([0.9, 0.1, -0.3, 0.2])
    want = np.zeros(9)
    mujoco.mju_quat2Mat(want, q / np.linalg.norm(q))
    np.testing.assert_allclose(rotations.quat_to_mat(q), want.reshape(3, 3), atol=1e-12)
    np.testing.assert_allclose(rotations.quat_to_mat(2.0 * q), want.reshape(3, 3), atol=1e-12)


def test_projected_gravity_and_tilt_of_a_30_deg_roll():
    q = quat_about([1, 0, 0], math.radians(30))
    # rolled by +30 deg about x: world down seen from the body is (0, -sin 30, -cos 30)
    np.testing.assert_allclose(rotations.projected_gravity(q), [0, -0.5, -math.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(rotations.quat_rotate_inv(q, np.array(rotations.GRAVITY_DIRECTION)),
                               rotations.projected_gravity(q), atol=1e-12)
    assert rotations.tilt_rad(q) == pytest.approx(math.radians(30), abs=1e-9)
    assert rotations.tilt_rad(np.array([1.0, 0, 0, 0])) == 0.0


def test_array_module_follows_the_inputs():
    assert rotations.array_module(np.zeros(3), 1.0) is np
    assert rotations.array_module(np.zeros(3), jnp.zeros(3)) is jnp


@pytest.mark.parametrize("xp", [np, jnp])
def test_pd_torque_by_hand(xp):
    """kp 100, kd 2: joint 0 at 0.1 rad short of target moving at 1 rad/s -> 100*0.1 - 2*1 = 8 N m; joint 1
    asks 100*0.5 = 50 N m, clipped to its 20 N m limit."""
    q, qd, tgt = xp.asarray([0.0, 0.0]), xp.asarray([1.0, 0.0]), xp.asarray([0.1, 0.5])
    kp, kd, lim = xp.asarray([100.0, 100.0]), xp.asarray([2.0, 2.0]), xp.asarray([30.0, 20.0])
    np.testing.assert_allclose(control.pd_demanded_torque(q, qd, tgt, kp, kd), [8.0, 50.0], rtol=1e-6)
    np.testing.assert_allclose(control.pd_torque(q, qd, tgt, kp, kd, lim), [8.0, 20.0], rtol=1e-6)


def test_quat_yaw_of_a_batch_laid_out_along_the_last_axis():
    """(4, N) in, (N,) out: what stage 03 needs for its (N, 4) frames as ``quat_yaw(q.T)``."""
    yaws = np.array([-2.0, -0.3, 0.0, 1.2, 3.0])
    q = np.stack([quat_about([0, 0, 1], y) for y in yaws])  # (5, 4)
    np.testing.assert_allclose(rotations.quat_yaw(q.T), yaws, atol=1e-12)


def test_world_yaw_rate_of_a_body_frame_angular_velocity_by_hand():
    # pitched 90 deg about y: the body x axis points down (world -z), so a body-frame roll rate of 2 rad/s is
    # a world yaw rate of -2; a body z rate is world +x, no yaw
    q = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])
    np.testing.assert_allclose(rotations.world_yaw_rate(q, np.array([2.0, 0.0, 0.0])), -2.0, atol=1e-12)
    np.testing.assert_allclose(rotations.world_yaw_rate(q, np.array([0.0, 0.0, 3.0])), 0.0, atol=1e-12)
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(rotations.world_yaw_rate(identity, np.array([0.1, 0.2, 0.3])), 0.3)
