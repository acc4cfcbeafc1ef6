"""Control steps per second of the full GaphlEnv (obs, rewards, randomization, auto-reset) vs bare MJX
physics.

Both run ``num_envs`` envs for ``num_steps`` control steps inside one jitted ``lax.scan``; bare physics is
``decimation`` x ``mjx.step`` with PD torques and the terrain slots applied once (the work the env cannot
avoid), on the same scene model. Prints a markdown table row; overhead = env time / physics time - 1.

    python bench/env_throughput.py --num-envs 4096 --num-steps 50
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import tyro
from mujoco import mjx

from gaphl.sim import env as env_lib
from gaphl.sim import scene
from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc
from gaphl.sim.robot import pd_torque


@dataclass(frozen=True)
class Args:
    num_envs: int = 32
    """Parallel envs."""
    num_steps: int = 20
    """Control steps per timed run."""
    repeats: int = 3
    """Timed runs (the best is reported)."""
    json_out: str = ""
    """Optional path for the numbers as JSON."""


def timed(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile + warm up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main(args: Args) -> None:
    env = env_lib.GaphlEnv(env_lib.default_config())
    keys = jax.random.split(jax.random.PRNGKey(0), args.num_envs)
    state = jax.jit(env.reset)(keys)

    # ---- full env
    @jax.jit
    def env_run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (args.num_envs, 32), minval=-0.5, maxval=0.5)
            return env.step(s, a), ()
        s, _ = jax.lax.scan(body, state, jax.random.split(key, args.num_steps))
        return s.reward

    # ---- bare physics: same model, slots filled once, PD every substep
    tile = T.generate_tile(jax.random.PRNGKey(0), 0, 0)
    slot_pos, slot_size = scene.select_slots(tile, jnp.zeros((1, 2)), env.cfg.num_slots)
    model = scene.apply_slots(env.mjx_model, slot_pos, slot_size)
    data = state.pipeline_state
    kp, kd = jnp.asarray(rc.KP_NM_PER_RAD), jnp.asarray(rc.KD_NM_S_PER_RAD)
    act_idx = jnp.asarray(env.actuator_joint_index)

    def phys_one(d, q_target):
        def sub(d, _):
            q = d.qpos[env.joint_qpos_adr]
            qd = d.qvel[env.joint_dof_adr]
            tau = pd_torque(q, qd, q_target, kp, kd, env.torque_limit)
            return mjx.step(model, d.replace(ctrl=tau[act_idx])), ()
        d, _ = jax.lax.scan(sub, d, None, length=env.cfg.decimation)
        return d

    @jax.jit
    def phys_run(data, key):
        def body(d, k):
            a = jax.random.uniform(k, (args.num_envs, 31), minval=-0.5, maxval=0.5)
            return jax.vmap(phys_one)(d, env.default_pose + 0.25 * a), ()
        d, _ = jax.lax.scan(body, data, jax.random.split(key, args.num_steps))
        return d.qpos

    key = jax.random.PRNGKey(1)
    t_env = timed(env_run, state, key, repeats=args.repeats)
    t_phys = timed(phys_run, data, key, repeats=args.repeats)
    n = args.num_envs * args.num_steps
    result = {
        "device": jax.devices()[0].device_kind, "num_envs": args.num_envs, "num_steps": args.num_steps,
        "env_steps_per_s": n / t_env, "physics_steps_per_s": n / t_phys, "overhead": t_env / t_phys - 1.0,
    }
    print("| device | envs | env ctrl steps/s | bare physics ctrl steps/s | env overhead |")
    print("| --- | --- | --- | --- | --- |")
    print(f"| {result['device']} | {args.num_envs} | {result['env_steps_per_s']:.0f} | "
          f"{result['physics_steps_per_s']:.0f} | {100 * result['overhead']:.1f}% |")
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main(tyro.cli(Args))
