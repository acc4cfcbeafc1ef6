"""Mirror maps: involution, hand-checked entries, and the physics-state mirror."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.sim import grid, mirror
from gaphl.sim.robot import constants as rc


def random_obs(key, history_length=3):
    k = jax.random.split(key, 5)
    return {
        "o_pro": jax.random.normal(k[0], (2, 106)),
        "o_pro_noisy": jax.random.normal(k[1], (2, 106)),
        "o_pri": jax.random.normal(k[2], (2, 74)),
        "height_gt": jax.random.normal(k[3], (2, 425)),
        "height_noisy": jax.random.normal(k[3], (2, 425)),
        "o_his": jax.random.normal(k[4], (2, history_length * 106)),
    }


def test_layout_sizes():
    assert mirror.O_PRO_SIZE == 106 and mirror.O_PRI_SIZE == 74


def test_mirror_twice_is_identity():
    obs = random_obs(jax.random.PRNGKey(0))
    twice = mirror.mirror_obs(mirror.mirror_obs(obs))
    for key in obs:
        np.testing.assert_array_equal(twice[key], obs[key])
    a = jax.random.normal(jax.random.PRNGKey(1), (5, 32))
    np.testing.assert_array_equal(mirror.mirror_action(mirror.mirror_action(a)), a)


def test_o_pro_entries():
    s = mirror.O_PRO_SLICES
    x = np.zeros(106, np.float32)
    x[s["command"]] = [1.0, 0.2, 0.5]
    x[s["base_ang_vel"]] = [0.1, 0.2, 0.3]
    x[s["projected_gravity"]] = [0.1, 0.2, -0.9]
    jp = x[s["joint_pos_minus_default"]]
    jp[rc.JOINT_NAMES.index("left_hip_roll")] = 0.3
    jp[rc.JOINT_NAMES.index("left_knee")] = 0.7
    jp[rc.JOINT_NAMES.index("waist_yaw")] = 0.4
    x[s["joint_pos_minus_default"]] = jp
    x[s["previous_action"].stop - 1] = 0.9  # gait frequency action
    x[s["gait"]] = [1.1, 0.6, 0.8]
    m = np.asarray(mirror.mirror_obs({"o_pro": jnp.asarray(x)})["o_pro"])
    np.testing.assert_allclose(m[s["command"]], [1.0, -0.2, -0.5])
    np.testing.assert_allclose(m[s["base_ang_vel"]], [-0.1, 0.2, -0.3])
    np.testing.assert_allclose(m[s["projected_gravity"]], [0.1, -0.2, -0.9])
    mj = m[s["joint_pos_minus_default"]]
    assert mj[rc.JOINT_NAMES.index("right_hip_roll")] == pytest.approx(-0.3)
    assert mj[rc.JOINT_NAMES.index("right_knee")] == pytest.approx(0.7)
    assert mj[rc.JOINT_NAMES.index("left_knee")] == 0.0
    assert mj[rc.JOINT_NAMES.index("waist_yaw")] == pytest.approx(-0.4)
    assert m[s["previous_action"].stop - 1] == pytest.approx(0.9)
    np.testing.assert_allclose(m[s["gait"]], [1.1, -0.6, -0.8])


def test_o_pri_feet_swap_and_height_map_flip():
    s = mirror.O_PRI_SLICES
    x = np.zeros(74, np.float32)
    x[s["base_lin_vel"]] = [0.5, 0.3, 0.1]
    x[s["foot_force"]] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    x[s["foot_height"]] = [0.1, 0.2]
    x[s["base_height"]] = [0.8]
    m = np.asarray(mirror.mirror_obs({"o_pri": jnp.asarray(x)})["o_pri"])
    np.testing.assert_allclose(m[s["base_lin_vel"]], [0.5, -0.3, 0.1])
    np.testing.assert_allclose(m[s["foot_force"]], [4.0, -5.0, 6.0, 1.0, -2.0, 3.0])
    np.testing.assert_allclose(m[s["foot_height"]], [0.2, 0.1])
    np.testing.assert_allclose(m[s["base_height"]], [0.8])
    h = np.arange(grid.NUM_CELLS, dtype=np.float32)
    hm = np.asarray(mirror.mirror_obs({"height_gt": jnp.asarray(h)})["height_gt"]).reshape(
        grid.HEIGHTMAP_SHAPE)
    h2 = h.reshape(grid.HEIGHTMAP_SHAPE)
    assert hm[3, 0] == h2[3, 16] and hm[0, 8] == h2[0, 8]  # left edge <- right edge, centre column fixed


def test_unknown_key_raises():
    with pytest.raises(KeyError, match="no mirror map"):
        mirror.mirror_obs({"o_new": jnp.zeros(3)})


def test_mirror_qpos_qvel():
    nq, nv = 7 + 31, 6 + 31
    qa = np.arange(7, nq)
    da = np.arange(6, nv)
    qpos = jax.random.normal(jax.random.PRNGKey(2), (nq,))
    qvel = jax.random.normal(jax.random.PRNGKey(3), (nv,))
    qm, vm = mirror.mirror_qpos_qvel(qpos, qvel, qa, da)
    np.testing.assert_allclose(qm[:7], qpos[:7] * jnp.array([1, -1, 1, 1, -1, 1, -1]), rtol=1e-6)
    np.testing.assert_allclose(vm[:6], qvel[:6] * jnp.array([1, -1, 1, -1, 1, -1]), rtol=1e-6)
    np.testing.assert_allclose(qm[7:], mirror.mirror_joints(qpos[7:]), rtol=1e-6)
    q2, v2 = mirror.mirror_qpos_qvel(qm, vm, qa, da)
    np.testing.assert_allclose(q2, qpos, rtol=1e-6)
    np.testing.assert_allclose(v2, qvel, rtol=1e-6)
