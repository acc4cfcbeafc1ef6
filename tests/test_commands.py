"""Heading commands (EnvConfig.heading_command, IsaacLab's): the P controller by hand, the env carrying it at
reset and at every step, and the terrain curriculum's odds for a perfect walker with and without it."""

import dataclasses
import importlib.util
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.rl import recipes
from gaphl.sim import commands
from gaphl.sim import env as env_lib

ROOT = Path(__file__).resolve().parents[1]
HEADING = dataclasses.replace(env_lib.default_config(), heading_command=True)  # full yaw range (-1, 1)


def test_steer_to_heading_by_hand():
    cmd = jnp.array([0.5, 0.0, 0.7])
    np.testing.assert_allclose(commands.steer_to_heading(cmd, 1.0, 0.2, HEADING), [0.5, 0.0, 0.4], atol=1e-6)
    # error 3.0 - (-3.0) = 6.0 wraps to 6 - 2 pi = -0.283: turn the short way
    np.testing.assert_allclose(commands.steer_to_heading(cmd, 3.0, -3.0, HEADING)[2], 0.5 * (6 - 2 * np.pi),
                               atol=1e-5)
    # clipped at the yaw range, 1 rad/s
    np.testing.assert_allclose(commands.steer_to_heading(cmd, 3.0, 0.0, HEADING)[2], 1.0)
    # a stand command stays zero; a fixed command and the preset (off) are left alone
    np.testing.assert_array_equal(commands.steer_to_heading(jnp.zeros(3), 1.0, 0.0, HEADING), 0.0)
    np.testing.assert_array_equal(commands.steer_to_heading(cmd, 1.0, 0.2, HEADING, active=False), cmd)
    np.testing.assert_array_equal(commands.steer_to_heading(cmd, 1.0, 0.2, env_lib.default_config()), cmd)
    # the command curriculum's yaw range at progress 0 is (-0.3, 0.3)
    easy = dataclasses.replace(HEADING, command_curriculum=True)
    np.testing.assert_allclose(commands.steer_to_heading(cmd, 1.0, 0.2, easy, progress=0.0)[2], 0.3)


def test_wrap_to_pi():
    np.testing.assert_allclose(commands.wrap_to_pi(jnp.array([0.0, np.pi + 0.1, -np.pi - 0.1, 7.0])),
                               [0.0, -np.pi + 0.1, np.pi - 0.1, 7.0 - 2 * np.pi], atol=1e-6)


def test_curriculum_odds_a_perfect_walker_is_promoted_only_with_heading_commands():
    spec = importlib.util.spec_from_file_location("curriculum_odds", ROOT / "scripts" / "curriculum_odds.py")
    odds = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(odds)
    key = jax.random.PRNGKey(0)
    yaw_rate = odds.odds(recipes.get("walk_terrain_v3_noclock").env, key, num_episodes=2000)
    heading = odds.odds(recipes.get("walk_terrain_v4_noclock").env, key, num_episodes=2000)
    # measured at 20 k episodes: 0.346 / 0.584 and 0.749 / 0.119
    assert yaw_rate["demoted"] > yaw_rate["promoted"] + 0.15
    assert heading["promoted"] > 0.65 and heading["demoted"] < 0.2


@pytest.fixture(scope="module")
def heading_env():
    env = env_lib.GaphlEnv(HEADING)
    return env, jax.jit(env.reset)


def test_env_steers_at_reset_and_every_step(heading_env):
    env, reset = heading_env
    state = reset(jax.random.split(jax.random.PRNGKey(3), 8))
    info = state.info
    cmd, target, yaw = (np.asarray(info[k]) for k in ("command", "heading_target_rad", "spawn_yaw_rad"))
    moving = np.any(cmd[:, :2] != 0, axis=1)
    assert moving.sum() >= 4 and np.all(np.abs(target) <= np.pi) and np.ptp(target) > 0.1
    want = np.clip(0.5 * ((target - yaw + np.pi) % (2 * np.pi) - np.pi), -1.0, 1.0)
    np.testing.assert_allclose(cmd[moving, 2], want[moving], atol=1e-5)
    # one step's info update (no resampling at step 1): the yaw rate follows the new yaw
    one = jax.tree_util.tree_map(lambda x: x[int(np.argmax(moving))], info)
    act = types.SimpleNamespace(gait_phase=0.0, gait_frequency_hz=1.0, gait_filter_hz=one["gait_filter_hz"],
                                action=one["prev_action"])
    m = types.SimpleNamespace(torque=one["prev_torque"], lin_vel_world=jnp.zeros(3), air_time_s=jnp.zeros(2),
                              contact_time_s=jnp.zeros(2), base_pos=one["base_pos"], quat=one["base_quat"],
                              yaw=one["heading_target_rad"] - 0.4, torque_saturation_steps=jnp.int32(0),
                              reward_inputs=types.SimpleNamespace(yaw_error_mean_rad_s=jnp.float32(0.07)))
    nxt = env._next_info(one, one["rng"], jax.random.PRNGKey(9), act, m, one["randomization"],
                         jnp.bool_(False))
    np.testing.assert_allclose(nxt["command"][2], 0.2, atol=1e-5)
    np.testing.assert_array_equal(nxt["command"][:2], one["command"][:2])
    np.testing.assert_array_equal(nxt["heading_target_rad"], one["heading_target_rad"])
    np.testing.assert_allclose(nxt["yaw_error_mean_rad_s"], 0.07)  # the step's measured EMA carried on
