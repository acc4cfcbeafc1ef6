"""A tiny batched, auto-resetting point-mass env with GaphlEnv's observation dict (for trainer tests).

The mass lives in the plane; action[0:2] is an acceleration (the other 30 action dims only enter a small
action penalty). The task is to track a commanded planar velocity. Observation sizes follow
docs/architecture.md (o_pro 106, o_pro_noisy 106, o_pri 74, height_gt/height_noisy 425,
o_his H * 106), metrics carry ``reward/<term>`` and ``terrain_level``, ``info["truncation"]`` marks timeouts.
Mirror maps reflect y (command y, velocity y, action[1], height-map columns).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State

O_PRO, O_PRI, N_CELLS, ACT = 106, 74, 425, 32
DT_S = 0.1


class PointMassEnv:
    """Batched env: ``reset(keys (N, 2)) -> State``, ``step(State, action (N, 32)) -> State``."""

    def __init__(self, history_length: int = 3, episode_length: int = 16, max_level: int = 5):
        self.history_length = history_length
        self.episode_length = episode_length
        self.max_level = max_level

    # ------------------------------------------------------------ single env
    def _obs(self, ps, key):
        cmd, vel, pos, prev = ps["cmd"], ps["vel"], ps["pos"], ps["prev_action"]
        o_pro = jnp.zeros((O_PRO,)).at[0:2].set(cmd).at[3:5].set(vel).at[40:72].set(prev)
        o_pro = o_pro.at[103].set(1.0).at[104].set(jnp.sin(ps["t"])).at[105].set(jnp.cos(ps["t"]))
        o_pri = jnp.zeros((O_PRI,)).at[0:2].set(vel).at[2:4].set(pos).at[73].set(0.9)
        k1, k2 = jax.random.split(key)
        noisy = o_pro + 0.01 * jax.random.normal(k1, (O_PRO,))
        xs = jnp.linspace(-0.6, 0.6, 25)[:, None] + pos[0]
        height = (-0.9 + 0.02 * ps["level"] * jnp.sin(4.0 * xs) * jnp.ones((1, 17))).reshape(-1)
        his = jnp.concatenate([ps["his"][1:], noisy[None]], axis=0)
        obs = {
            "o_pro": o_pro, "o_pro_noisy": noisy, "o_pri": o_pri, "height_gt": height,
            "height_noisy": height + 0.01 * jax.random.normal(k2, (N_CELLS,)), "o_his": his.reshape(-1),
        }
        return obs, his

    def _reset_one(self, key, level):
        k_cmd, k_obs, k_next = jax.random.split(key, 3)
        ps = {
            "pos": jnp.zeros(2), "vel": jnp.zeros(2),
            "cmd": jax.random.uniform(k_cmd, (2,), minval=-1.0, maxval=1.0),
            "prev_action": jnp.zeros(ACT), "t": jnp.float32(0.0), "level": jnp.float32(level),
            "his": jnp.zeros((self.history_length, O_PRO)), "rng": k_next, "err_sum": jnp.float32(0.0),
        }
        obs, his = self._obs(ps, k_obs)
        ps["his"] = his
        zero = jnp.float32(0.0)
        metrics = {"reward/tracking": zero, "reward/action_rate": zero, "terrain_level": ps["level"]}
        return State(pipeline_state=ps, obs=obs, reward=zero, done=zero, metrics=metrics,
                     info={"truncation": zero})

    def _step_one(self, state: State, action):
        ps = dict(state.pipeline_state)
        acc = jnp.clip(action[:2], -2.0, 2.0)
        ps["vel"] = 0.9 * ps["vel"] + DT_S * 5.0 * acc
        ps["pos"] = ps["pos"] + DT_S * ps["vel"]
        ps["prev_action"] = action
        ps["t"] = ps["t"] + 1.0
        err = jnp.sum(jnp.square(ps["vel"] - ps["cmd"]))
        ps["err_sum"] = ps["err_sum"] + err
        r_track = jnp.exp(-err / 0.25)
        r_rate = -0.001 * jnp.sum(jnp.square(action))
        reward = r_track + r_rate
        terminated = jnp.any(jnp.abs(ps["pos"]) > 3.0)
        timeout = ps["t"] >= self.episode_length
        done = jnp.logical_or(terminated, timeout)
        # Curriculum on reset: level up on a good episode, down on a fall.
        good = ps["err_sum"] / ps["t"] < 0.1
        new_level = jnp.where(terminated, ps["level"] - 1, jnp.where(good, ps["level"] + 1, ps["level"]))
        new_level = jnp.clip(new_level, 0, self.max_level)
        key, k_obs, k_reset = jax.random.split(ps["rng"], 3)
        ps["rng"] = key
        obs, his = self._obs(ps, k_obs)
        ps["his"] = his
        metrics = {"reward/tracking": r_track, "reward/action_rate": r_rate, "terrain_level": ps["level"]}
        stepped = State(pipeline_state=ps, obs=obs, reward=reward, done=done.astype(jnp.float32),
                        metrics=metrics,
                        info={"truncation": jnp.logical_and(timeout, ~terminated).astype(jnp.float32)})
        fresh = self._reset_one(k_reset, new_level)
        fresh = fresh.replace(reward=stepped.reward, done=stepped.done, info=stepped.info,
                              metrics={**fresh.metrics, "reward/tracking": r_track,
                                       "reward/action_rate": r_rate})
        return jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), fresh, stepped)

    # ------------------------------------------------------------ batched
    def reset(self, keys) -> State:
        return jax.vmap(lambda k: self._reset_one(k, 0.0))(keys)

    def step(self, state: State, action) -> State:
        return jax.vmap(self._step_one)(state, action)


def mirror_obs(obs):
    """Reflect y: command y, velocity y, previous-action y, position y, height-map columns."""
    def flip_pro(x):
        return x.at[..., 1].multiply(-1.0).at[..., 4].multiply(-1.0).at[..., 41].multiply(-1.0)

    def flip_height(h):
        return h.reshape(h.shape[:-1] + (25, 17))[..., ::-1].reshape(h.shape)

    his = obs["o_his"]
    his_m = flip_pro(his.reshape(his.shape[:-1] + (-1, O_PRO))).reshape(his.shape)
    return {
        "o_pro": flip_pro(obs["o_pro"]), "o_pro_noisy": flip_pro(obs["o_pro_noisy"]),
        "o_pri": obs["o_pri"].at[..., 1].multiply(-1.0).at[..., 3].multiply(-1.0),
        "height_gt": flip_height(obs["height_gt"]), "height_noisy": flip_height(obs["height_noisy"]),
        "o_his": his_m,
    }


def mirror_action(a):
    return a.at[..., 1].multiply(-1.0)


def make_env(num_envs: int, gait_action_enabled: bool = True, gait_clock_enabled: bool = True,
             recipe: str = "paper", backend: str = "mjx"):
    """Stage 01 ``--env-factory fake_env:make_env`` hook (the gait flags and the backend have no effect)."""
    del num_envs, gait_action_enabled, gait_clock_enabled, recipe, backend
    return PointMassEnv(), mirror_obs, mirror_action


class NaNRewardEnv(PointMassEnv):
    """PointMassEnv whose reward is NaN: a diverging run for stage 01's divergence check."""

    def step(self, state: State, action) -> State:
        nxt = super().step(state, action)
        return nxt.replace(reward=jnp.full_like(nxt.reward, jnp.nan))


def make_nan_env(num_envs: int, gait_action_enabled: bool = True, gait_clock_enabled: bool = True,
                 recipe: str = "paper", backend: str = "mjx"):
    """Stage 01 ``--env-factory fake_env:make_nan_env`` hook."""
    del num_envs, gait_action_enabled, gait_clock_enabled, recipe, backend
    return NaNRewardEnv(), mirror_obs, mirror_action
