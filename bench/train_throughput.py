"""Training throughput (rollout + PPO update) of stage 01's jitted iteration, per recipe and row-cut setting.

For each case: build the env of ``--recipe`` with the EnvConfig overrides of the case, jit
``ppo.make_train_iteration`` at ``--num-envs``, run two iterations (both compile; timed apart as "first
calls"), then time ``--iterations`` iterations; separately time the rollout alone (the same env steps with
zero actions, no networks) so the update's share of an iteration is measured, not guessed. Prints a markdown
table with the ratio of every case's env steps/s to the first case's (``--out`` writes it too).

    python bench/train_throughput.py --num-envs 64 --iterations 2                                # CPU
    python bench/train_throughput.py --num-envs 4096 --iterations 10 --cases paper walk_terrain
    walk_terrain+cuts
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import tyro

from gaphl.core import compile_cache
from gaphl.core.fileio import write_text_atomic
from gaphl.rl import networks, ppo, recipes
from gaphl.sim import env as env_lib
from gaphl.sim import mirror

CUTS = {"leg_contact_condim": 1, "hard_joint_limits": "legs_waist", "ls_iterations": 5}
"""EnvConfig settings of the ``+cuts`` cases (results/bench/physics.md, row-cut table)."""


@dataclasses.dataclass(frozen=True)
class Args:
    cases: tuple[str, ...] = ("paper", "walk_flat", "walk_flat+cuts", "walk_terrain", "walk_terrain+cuts")
    """<recipe>[+cuts] per case; the first is the ratios' baseline"""
    num_envs: int = 64
    iterations: int = 3
    """timed iterations after the compile"""
    unroll_length: int = 24
    num_minibatches: int = 4
    out: str = ""


def case_env(case: str) -> env_lib.GaphlEnv:
    name, _, extra = case.partition("+")
    cfg = recipes.get(name).env
    if extra == "cuts":
        cfg = dataclasses.replace(cfg, **CUTS)
    elif extra:
        raise ValueError(f"case {case!r}: only '+cuts' is known")
    return env_lib.GaphlEnv(cfg)


def measure(case: str, args: Args) -> dict:
    env = case_env(case)
    recipe = recipes.get(case.partition("+")[0])
    cfg = recipes.apply(recipe, "ppo", ppo.PPOConfig(num_envs=args.num_envs, unroll_length=args.unroll_length,
                                                     num_minibatches=args.num_minibatches), ppo.PPOConfig())
    net = recipes.apply(recipe, "network", networks.NetworkConfig(), networks.NetworkConfig())
    state = ppo.init_training_state(env, cfg, net, jax.random.PRNGKey(0))
    it = jax.jit(ppo.make_train_iteration(env, cfg, net, mirror.mirror_obs, mirror.mirror_action),
                 donate_argnums=0)
    t0 = time.perf_counter()
    state, m = it(state)
    jax.block_until_ready(m["kl"])
    # the second call compiles again (the first state's leaves differ in weak type/layout)
    state, m = it(state)
    jax.block_until_ready(m["kl"])
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.iterations):
        state, m = it(state)
    jax.block_until_ready(m["kl"])
    iter_s = (time.perf_counter() - t0) / args.iterations

    @jax.jit
    def rollout(env_state):
        zeros = jnp.zeros((args.num_envs, env.action_size))
        return jax.lax.scan(lambda s, _: (env.step(s, zeros), None), env_state, None,
                            length=args.unroll_length)[0]

    es = rollout(state.env_state)
    jax.block_until_ready(es.reward)
    t0 = time.perf_counter()
    for _ in range(args.iterations):
        es = rollout(es)
    jax.block_until_ready(es.reward)
    roll_s = (time.perf_counter() - t0) / args.iterations
    steps = args.num_envs * args.unroll_length
    d = jax.tree_util.tree_leaves(state.env_state.pipeline_state._impl.efc_J)[0]
    return {"case": case, "env_steps_per_s": steps / iter_s, "iteration_s": iter_s, "rollout_s": roll_s,
            "update_share": max(0.0, 1.0 - roll_s / iter_s), "compile_s": compile_s,
            "efc_rows": int(d.shape[1])}


def main(args: Args) -> str:
    compile_cache.enable()
    dev = jax.devices()[0]
    lines = [f"Device: {dev.platform.upper()} {dev.device_kind}; jax {jax.__version__}; "
             f"{args.num_envs} envs x {args.unroll_length} steps per iteration, {args.iterations} timed "
             f"iterations after the compile; +cuts = {CUTS}.", "",
             "| case | efc rows | env steps/s | ratio | iteration s | rollout s (zero actions) | "
             "update share | first call s |", "|---|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    base = None
    for case in args.cases:
        r = measure(case, args)
        base = base or r["env_steps_per_s"]
        lines.append(f"| {case} | {r['efc_rows']} | {r['env_steps_per_s']:,.0f} | "
                     f"{r['env_steps_per_s'] / base:.2f} | {r['iteration_s']:.3f} | {r['rollout_s']:.3f} | "
                     f"{r['update_share']:.2f} | {r['compile_s']:.0f} |")
        print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    if args.out:
        write_text_atomic(args.out, text)
    return text


if __name__ == "__main__":
    main(tyro.cli(Args))
