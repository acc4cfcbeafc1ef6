"""What the terrain curriculum's rule gives a perfect command follower: the odds of promotion and demotion
under a recipe's command distribution, with no physics.

    python scripts/curriculum_odds.py --recipe walk_terrain_v3_noclock walk_terrain_v4_noclock \
        --tracking 1.0 0.85

A point robot follows the env's own commands exactly (``gaphl.sim.commands``: the draw at reset and every
``command_resample_s``, standing commands, the heading controller when ``EnvConfig.heading_command``),
scaled by ``--tracking`` (the share of the commanded velocity it achieves), from a random yaw, for one
episode; the episode is then judged by the env's own rule (``env.update_terrain_level``, IsaacLab's
``terrain_levels_vel``: promoted beyond half a tile from the spawn point, demoted under half the commanded
distance). A skill-independent ceiling: where a perfect walker is demoted more often than promoted, the
levels fall whatever the policy can climb. Seconds on a CPU.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from gaphl.core.rotations import yaw_rotate_inv
from gaphl.rl import recipes
from gaphl.sim import commands
from gaphl.sim import env as env_lib


def odds(cfg: env_lib.EnvConfig, key: jax.Array, num_episodes: int = 20_000, tracking: float = 1.0,
         progress: float = 1.0) -> dict[str, float]:
    """{promoted, demoted, distance_m_mean}: shares over ``num_episodes`` point-robot episodes of ``cfg``."""
    steps, resample, dt = cfg.episode_steps, cfg.command_resample_steps, cfg.ctrl_dt_s

    def episode(k):
        k_yaw, k_cmd, k_run = jax.random.split(k, 3)
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        command = commands.sample_command(k_cmd, cfg, progress)
        command, target = commands.follow_heading(jax.random.fold_in(k_cmd, 1), True, command, 0.0, yaw, cfg,
                                                  progress)

        def step(carry, t):
            xy, yaw, command, target, speed_sum = carry
            k_t = jax.random.fold_in(k_run, t)
            new = (t > 0) & (t % resample == 0)
            command = jnp.where(new, commands.sample_command(k_t, cfg, progress), command)
            command, target = commands.follow_heading(jax.random.fold_in(k_t, 1), new, command, target, yaw,
                                                      cfg, progress)
            v_world = yaw_rotate_inv(-yaw, jnp.array([command[0], command[1], 0.0]))[:2]
            xy = xy + tracking * v_world * dt
            yaw = yaw + tracking * command[2] * dt
            return (xy, yaw, command, target, speed_sum + jnp.linalg.norm(command[:2])), None

        init = (jnp.zeros(2), yaw, command, target, jnp.float32(0.0))
        (xy, _, _, _, speed_sum), _ = jax.lax.scan(step, init, jnp.arange(steps))
        distance = jnp.linalg.norm(xy)
        level = env_lib.update_terrain_level(jnp.int32(5), distance, speed_sum / steps, k_run,
                                             cfg.episode_length_s)
        return distance, level

    distance, level = jax.jit(jax.vmap(episode))(jax.random.split(key, num_episodes))
    return {"promoted": float(jnp.mean(level > 5)), "demoted": float(jnp.mean(level < 5)),
            "distance_m_mean": float(jnp.mean(distance))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", nargs="+", default=["walk_terrain_v3_noclock", "walk_terrain_v4_noclock"])
    ap.add_argument("--tracking", type=float, nargs="+", default=[1.0, 0.85])
    ap.add_argument("--episodes", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    print("| recipe | heading commands | tracking | promoted | demoted | distance m (mean) |")
    print("|---|---|---|---|---|---|")
    for name in a.recipe:
        cfg = recipes.get(name).env
        for tracking in a.tracking:
            r = odds(cfg, jax.random.PRNGKey(a.seed), a.episodes, tracking)
            print(f"| {name} | {cfg.heading_command} | {tracking} | {r['promoted']:.3f} | "
                  f"{r['demoted']:.3f} | {r['distance_m_mean']:.2f} |")


if __name__ == "__main__":
    main()
