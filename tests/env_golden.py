"""The env's golden rollout: 8 control steps of 4 envs from fixed keys and fixed actions, recorded by the code
before the step was split into named steps (``tests/fixtures/env_golden.npz``); ``test_env.py`` replays it.

The batch covers every branch of the step: env 0 starts rolled 1.4 rad so it falls on the first step (termination,
auto-reset with the curriculum), env 1 starts 3 steps before its timeout (truncation), env 2 runs at a
penalty scale of 0.3, env 3 on stairs; the types are (flat, stairs_up, stairs_down, gaps) at level 5.

Regenerate (only when a behaviour change is intended): ``PYTHONPATH=src python tests/env_golden.py``.
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.sim import terrain as T

GOLDEN_PATH = pathlib.Path(__file__).parent / "fixtures" / "env_golden.npz"
N_ENVS, N_STEPS = 4, 8


def rollout(env, reset_from, step) -> dict[str, np.ndarray]:
    """{name: array stacked over steps} of obs, reward, done, metrics and the float/int info leaves."""
    zeros = jnp.zeros((T.MAX_BOXES, 3))
    state = reset_from(jax.random.split(jax.random.PRNGKey(11), N_ENVS), jnp.asarray([0, 1, 2, 3]), 5, zeros, zeros,
                       jnp.zeros(3), 0.0, False)
    data = state.pipeline_state
    state = state.replace(
        pipeline_state=data.replace(qpos=data.qpos.at[0, 3:7].set(jnp.array([np.cos(0.7), np.sin(0.7), 0.0, 0.0]))),
        info={**state.info,
              "step_count": state.info["step_count"].at[1].set(env.cfg.episode_steps - 3),
              "penalty_scale": state.info["penalty_scale"].at[2].set(0.3)})
    actions = 0.5 * jax.random.normal(jax.random.PRNGKey(12), (N_STEPS, N_ENVS, env.action_size))
    rows: dict[str, list] = {}
    for t in range(N_STEPS):
        state = step(state, actions[t])
        leaves = {"reward": state.reward, "done": state.done, "qpos": state.pipeline_state.qpos,
                  "qvel": state.pipeline_state.qvel}
        leaves.update({f"obs/{k}": v for k, v in state.obs.items()})
        leaves.update({f"metrics/{k}": v for k, v in state.metrics.items()})
        leaves.update({f"info/{k}": v for k, v in state.info.items() if k != "randomization"})
        for k, v in leaves.items():
            rows.setdefault(k, []).append(np.asarray(v))
    return {k: np.stack(v) for k, v in rows.items()}


if __name__ == "__main__":
    from gaphl.sim import env as env_lib

    env = env_lib.GaphlEnv(env_lib.default_config())
    out = rollout(env, jax.jit(env.reset_from), jax.jit(env.step))
    GOLDEN_PATH.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(GOLDEN_PATH, **out)
    print(f"wrote {GOLDEN_PATH}: {len(out)} arrays, done per step {out['done'].sum(axis=1).tolist()}")
