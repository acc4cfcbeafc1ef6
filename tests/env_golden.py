"""The env's golden rollout: 8 control steps of 4 envs from fixed keys and fixed actions, recorded by the code
before the step was split into named steps (``tests/fixtures/env_golden.npz``); ``test_env.py`` replays it.

The batch covers every branch of the step: env 0 starts rolled 1.4 rad so it falls on the first step
(termination, auto-reset with the curriculum), env 1 starts 3 steps before its timeout (truncation), env 2
runs at a penalty scale of 0.3, env 3 on stairs; the types are (flat, stairs_up, stairs_down, gaps) at level
5.

Regenerate (only when a behaviour change is intended): ``PYTHONPATH=src python tests/env_golden.py``.

Tolerances (:data:`TOLERANCES`, :func:`assert_matches`) come from the physics, not from one machine. Another
CPU's XLA fuses and orders float32 operations differently; contact dynamics amplify that rounding over 8
steps. Measured by perturbing qvel by one float32 ulp (relative 6e-8, Gaussian) before every step, 4 seeds
(``python tests/env_golden.py --sensitivity``), the largest deviation after 8 steps was: positions 3.6e-6 m,
velocities 1.2e-4 rad/s, applied torque 1.4e-3 N m, joint acceleration and contact force see the table below,
rewards 2e-6 per step. A second 2-core machine differed from the recording by 1.7e-6 in qpos, this one by
1.2e-4 in qvel and 0.04 N in o_pri: the same sizes. Each tolerance is >= 10 x the measured spread and still
catches a 1e-3 change of the actions (``test_env.py``). Values the physics does not touch (done flags, step
counts, RNG keys) compare exactly; the float32 values computed outside the physics (terrain boxes,
commands, spawn pose, curricula, the actions drawn from keys) within rounding (:data:`ROUNDING`: one ulp
under another fusion).
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.sim import observations as O
from gaphl.sim import terrain as T

GOLDEN_PATH = pathlib.Path(__file__).parent / "fixtures" / "env_golden.npz"
N_ENVS, N_STEPS = 4, 8


EXACT = (0.0, 0.0)
KINEMATIC = (1e-5, 5e-5)  # m, rad: ulp spread 3.6e-6
VELOCITY = (1e-5, 2e-3)  # m/s, rad/s: ulp spread 1.2e-4
REWARD = (1e-4, 1e-5)  # per-step reward and probe values: ulp spread 2e-6 (ang_vel_xy_sq 2.5e-4 at 26: rtol)
ROUNDING = (1e-6, 1e-7)  # float32 arithmetic outside the physics (terrain boxes, commands, spawn, curricula):
# one ulp apart under another fusion (XLA's optimization level 0 in the test suite: 6e-8 m, 1.5e-8 m/s)
CLOCK = (0.0, 1e-6)  # contact timers (multiples of ctrl_dt: a contact flip moves them 0.02 s), the gait clock

TOLERANCES: dict[str, tuple[float, float]] = {
    "done": EXACT, "info/truncation": EXACT, "info/step_count": EXACT, "info/terrain_level": EXACT,
    "info/terrain_type": EXACT, "metrics/terrain_level": EXACT, "info/command": ROUNDING,
    "info/command_fixed": EXACT,
    "info/command_speed_sum": ROUNDING, "info/box_pos": ROUNDING, "info/box_half_size": ROUNDING,
    "info/rng": EXACT,
    "info/spawn_xy": ROUNDING, "info/spawn_yaw_rad": ROUNDING, "info/height_offset_m": ROUNDING,
    "info/penalty_scale": ROUNDING, "metrics/penalty_scale": ROUNDING, "info/curriculum_progress": ROUNDING,
    "info/prev_action": ROUNDING, "info/prev_prev_action": ROUNDING, "metrics/reward/termination": ROUNDING,
    "metrics/probe/touchdowns": EXACT,
    "info/foot_air_time_s": CLOCK, "info/foot_contact_time_s": CLOCK,
    "metrics/probe/touchdown_air_time_s": CLOCK,
    "info/gait_phase": CLOCK, "info/gait_frequency_hz": CLOCK, "info/gait_filter_hz": CLOCK,
    "qpos": KINEMATIC, "info/base_pos": KINEMATIC, "info/base_quat": KINEMATIC, "obs/height_gt": KINEMATIC,
    "obs/height_noisy": KINEMATIC, "info/episode_distance_m": KINEMATIC,
    "metrics/probe/episode_distance_m": KINEMATIC,
    "qvel": VELOCITY, "obs/o_pro": VELOCITY, "obs/o_pro_noisy": VELOCITY, "obs/o_his": VELOCITY,
    "info/history": VELOCITY, "info/prev_base_lin_vel": VELOCITY,
    "info/prev_torque": (1e-4, 2e-2),  # N m: ulp spread 1.4e-3
    "reward": REWARD,
}
"""key -> (rtol, atol); ``metrics/reward/*`` and ``metrics/probe/*`` not named here are REWARD, ``obs/o_pri``
is checked per part (:data:`O_PRI_TOLERANCES`)."""

O_PRI_TOLERANCES: dict[str, tuple[float, float]] = {
    "base_lin_vel": VELOCITY,
    "joint_torque": (1e-4, 2e-2),  # N m
    "joint_acc": (1e-4, 1.0),  # rad/s^2 (finite difference of velocities over 20 ms: 50 x their spread)
    "foot_force": (1e-4, 1.0),  # N, contact forces up to 2.3 kN: ulp spread 0.05
    "foot_height": KINEMATIC, "base_height": KINEMATIC,
}


def tolerance(key: str) -> tuple[float, float]:
    """(rtol, atol) of a recorded key; a key without one is an error (a new quantity needs its tolerance)."""
    if key in TOLERANCES:
        return TOLERANCES[key]
    if key.startswith(("metrics/reward/", "metrics/probe/")):
        return REWARD
    raise KeyError(f"tests/env_golden.py: no tolerance for {key!r}; add it to TOLERANCES with its "
                   "measured spread")


def assert_matches(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    """Every recorded key of ``want`` within its tolerance in ``got`` (AssertionError names the key)."""
    for name, w in want.items():
        g = np.asarray(got[name])
        if name == "obs/o_pri":
            for part, sl in O.layout_slices(O.O_PRI_LAYOUT).items():
                rtol, atol = O_PRI_TOLERANCES[part]
                np.testing.assert_allclose(g[..., sl], w[..., sl], rtol=rtol, atol=atol,
                                           err_msg=f"{name}[{part}]")
            continue
        rtol, atol = tolerance(name)
        if (rtol, atol) == EXACT:
            np.testing.assert_array_equal(g, w, err_msg=name)
        else:
            np.testing.assert_allclose(g, w, rtol=rtol, atol=atol, err_msg=name)


def rollout(env, reset_from, step, action_offset: float = 0.0) -> dict[str, np.ndarray]:
    """{name: array stacked over steps} of obs, reward, done, metrics and the float/int info leaves
    (``action_offset`` is added to every action: the tolerance test's behaviour change)."""
    zeros = jnp.zeros((T.MAX_BOXES, 3))
    state = reset_from(jax.random.split(jax.random.PRNGKey(11), N_ENVS), jnp.asarray([0, 1, 2, 3]), 5, zeros,
                       zeros,
                       jnp.zeros(3), 0.0, False)
    data = state.pipeline_state
    state = state.replace(
        pipeline_state=data.replace(qpos=data.qpos.at[0,
                                                      3:7].set(jnp.array([np.cos(0.7), np.sin(0.7), 0.0,
                                                                          0.0]))),
        info={**state.info,
              "step_count": state.info["step_count"].at[1].set(env.cfg.episode_steps - 3),
              "penalty_scale": state.info["penalty_scale"].at[2].set(0.3)})
    actions = 0.5 * jax.random.normal(jax.random.PRNGKey(12),
                                      (N_STEPS, N_ENVS, env.action_size)) + action_offset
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


def sensitivity(env, reset_from, step, seeds: int = 4) -> dict[str, float]:
    """key (o_pri by part) -> the largest |deviation| after 8 steps when qvel is perturbed by one float32 ulp
    before every step, over ``seeds`` perturbations: the spread rounding alone produces."""
    base = rollout(env, reset_from, step)
    worst: dict[str, float] = {}
    for seed in range(seeds):
        key = jax.random.PRNGKey(100 + seed)

        def perturbed(state, action, key=key):
            d = state.pipeline_state
            k = jax.random.fold_in(key, state.info["step_count"][0])
            qvel = d.qvel * (1 + 6e-8 * jax.random.normal(k, d.qvel.shape))
            return step(state.replace(pipeline_state=d.replace(qvel=qvel)), action)

        got = rollout(env, reset_from, perturbed)
        for k, v in base.items():
            parts = O.layout_slices(O.O_PRI_LAYOUT) if k == "obs/o_pri" else {"": slice(None)}
            for part, sl in parts.items():
                name = f"{k}[{part}]" if part else k
                dev = float(np.max(np.abs(got[k][..., sl].astype(np.float64) - v[..., sl])))
                worst[name] = max(worst.get(name, 0.0), dev)
    return worst


if __name__ == "__main__":
    import sys

    from gaphl.sim import env as env_lib

    env = env_lib.GaphlEnv(env_lib.default_config())
    if "--sensitivity" in sys.argv:
        for name, dev in sorted(sensitivity(env, jax.jit(env.reset_from), jax.jit(env.step)).items()):
            print(f"{name:45s} {dev:.2e}")
        sys.exit(0)
    out = rollout(env, jax.jit(env.reset_from), jax.jit(env.step))
    GOLDEN_PATH.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(GOLDEN_PATH, **out)
    print(f"wrote {GOLDEN_PATH}: {len(out)} arrays, done per step {out['done'].sum(axis=1).tolist()}")
