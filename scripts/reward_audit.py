"""What each recipe's reward pays a behaviour: per term, per second, under a fixed forward command.

    python scripts/reward_audit.py checkpoints/walk_flat_student_h200/policies/sts \\
        --recipes walk_flat walk_flat_v2 walk_flat_v2_noclock --vx 0.5 --seconds 4 --envs 4 \\
        --json results/train/reward_audit_it341.json

Two behaviours side by side in one batch, in the MDP the policy was trained in (its policy.json's env config,
on stage 04's flat course, nominal physics), scored by each recipe's reward terms (its ``reward_scales``,
``only_positive_rewards`` and ``gait_rewards_need_progress``; everything else stays the policy's):
``policy`` (the policy's teacher, deterministic) and ``zero_action`` (PD towards the default pose; with the
soft gains of the walk recipes the robot falls forward within a second, so it is no standing baseline).
Penalties are scaled by ``--penalty-scale`` (the walk recipes train at 0.1 until their curriculum advances).
Each term is ``reward/<term>`` of the env's metrics (scale x raw x ctrl_dt) summed over an env's steps up to
and including the one that ends its episode (so a fall's termination penalty counts) and divided by that time,
i.e. reward per second. CPU is fine: one compile per recipe.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import compile_cache
from gaphl.evaluation import rollout as er
from gaphl.rl import checkpoint, recipes
from gaphl.sim import env as env_lib
from gaphl.sim import terrain as T

REWARD_FIELDS = ("reward_scales", "only_positive_rewards", "gait_rewards_need_progress")
"""The EnvConfig fields that define what a recipe pays (copied from the audited recipe)."""


def scored_config(policy_cfg: env_lib.EnvConfig, recipe: str) -> env_lib.EnvConfig:
    """The policy's MDP with ``recipe``'s reward definition."""
    r = recipes.get(recipe).env
    return dataclasses.replace(policy_cfg, **{f: getattr(r, f) for f in REWARD_FIELDS})


def per_second(metric: np.ndarray, alive: np.ndarray, dt_s: float) -> np.ndarray:
    """(T, N) per-step contributions -> (N,) reward per second over each env's alive steps."""
    steps = np.maximum(alive.sum(0), 1)
    return (metric * alive).sum(0) / (steps * dt_s)


def audit(policy_dir: str, recipe: str, vx: float, seconds: float, envs: int, penalty_scale: float) -> dict:
    policy = checkpoint.load_policy(policy_dir)
    cfg = scored_config(er.policy_env_config(policy.config), recipe)
    env = env_lib.GaphlEnv(cfg)
    ter = T.eval_flat(length_m=max(20.0, 2 * vx * seconds))
    steps = int(round(seconds / cfg.ctrl_dt_s))
    n = 2 * envs  # envs [0, envs): the policy; [envs, 2 envs): zero action
    zero = jnp.arange(n) >= envs
    cmd = jnp.broadcast_to(jnp.array([vx, 0.0, 0.0], jnp.float32), (n, 3))

    @jax.jit
    def run(key):
        boxes = (jnp.broadcast_to(ter.box_pos, (n,) + ter.box_pos.shape),
                 jnp.broadcast_to(ter.box_half_size, (n,) + ter.box_half_size.shape))
        state = env.reset_with_terrain(jax.random.split(key, n), *boxes, cmd)
        state = state.replace(info=env_lib.set_curriculum(state.info, "penalty_scale", penalty_scale))

        def step(state, _):
            action = jnp.where(zero[:, None], 0.0, policy.teacher(state.obs))
            nxt = env.step(state, action)
            rec = {k: v for k, v in nxt.metrics.items() if k.startswith("reward/")}
            return nxt, {**rec, "done": nxt.done, "x_m": nxt.info["base_pos"][:, 0]}

        return jax.lax.scan(step, state, None, length=steps)[1]

    rec = jax.device_get(run(jax.random.PRNGKey(0)))
    done = np.asarray(rec.pop("done")).astype(bool)
    ended_before = np.maximum.accumulate(np.concatenate([np.zeros_like(done[:1]), done[:-1]]), axis=0)
    alive = ~ended_before  # every step up to and including the one that ends the episode (its penalty counts)
    x = np.asarray(rec.pop("x_m"))
    before_end = ~np.maximum.accumulate(done, axis=0)  # the done step already holds the next episode's pose
    last = np.maximum(before_end.sum(0) - 1, 0)
    speed = (x[last, np.arange(n)] - x[0]) / (np.maximum(before_end.sum(0), 1) * cfg.ctrl_dt_s)
    out = {"recipe": recipe, "vx_m_s": vx, "seconds": seconds, "penalty_scale": penalty_scale,
           "behaviours": {}}
    for name, rows in (("policy", slice(0, envs)), ("zero_action", slice(envs, n))):
        terms = {k.removeprefix("reward/"):
                 float(per_second(np.asarray(v), alive, cfg.ctrl_dt_s)[rows].mean())
                 for k, v in sorted(rec.items())}
        terms = {k: v for k, v in terms.items() if v != 0.0}
        out["behaviours"][name] = {
            "fell_share": float(done[:, rows].any(0).mean()),
            "speed_m_s": float(speed[rows].mean()),
            "sum_per_s": float(sum(terms.values())),
            "terms_per_s": terms,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy_dir")
    ap.add_argument("--recipes", nargs="+", default=["walk_flat", "walk_flat_v2"])
    ap.add_argument("--vx", type=float, default=0.5, help="commanded forward speed (m/s)")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--envs", type=int, default=4, help="envs per behaviour")
    ap.add_argument("--penalty-scale", type=float, default=0.1)
    ap.add_argument("--json", help="also write the results here")
    a = ap.parse_args()
    compile_cache.enable()
    results = [audit(a.policy_dir, r, a.vx, a.seconds, a.envs, a.penalty_scale) for r in a.recipes]
    for res in results:
        for name, b in res["behaviours"].items():
            top = sorted(b["terms_per_s"].items(), key=lambda kv: -abs(kv[1]))[:8]
            print(f"{res['recipe']:<22} {name:<11} sum {b['sum_per_s']:+.3f}/s  "
                  f"speed {b['speed_m_s']:+.3f} m/s  fell {b['fell_share']:.2f}  "
                  + ", ".join(f"{k} {v:+.3f}" for k, v in top))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"policy_dir": a.policy_dir, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
