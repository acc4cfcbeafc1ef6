"""Can a policy earn its next curriculum level? Full training episodes on one tile type, level by level.

    python scripts/curriculum_probe.py artifacts/ab5/walk_terrain_clear/01/policies/sts \\
        --terrain pyramid_stairs_up --levels 0 1 2 3 4 --envs-per-level 8 --vx 0.5 --backend native

Rolls the policy's teacher (or ``--actor student``) out on the curriculum's own tiles
(``terrain.generate_tile`` at each level, spawned at the tile centre with a random yaw, nominal physics) for
one whole training episode (the env config's ``episode_length_s``) under a fixed forward command, and judges
each episode by the curriculum's rule (``env.update_terrain_level``, IsaacLab's ``terrain_levels_vel``):
promoted when the base ends farther than half a tile (4 m) from its spawn point, demoted when it walked less
than half the commanded distance. Per level it prints the promoted / demoted / fallen shares, the distance
from the spawn point and the base's highest rise above its start (stairs up: 6 risers to climb). CPU is fine:
one compile, then about a minute per 1000 control steps of 40 envs on 2 cores.

``--commands training`` replaces the fixed command by the training episode itself (``GaphlEnv.reset_from``
with ``fixed`` False: the env draws the tile at the level, the spawn, the domain randomization, the pushes and
its commands, resampled every ``command_resample_s``), judged against each episode's own mean commanded speed
as the env's rule is; ``--heading on|off`` sets ``EnvConfig.heading_command`` for it (the drawn yaw rate held,
or steered to a drawn heading): the promotion odds of the policy itself under either command distribution.
``--stochastic`` samples the actions as the trainer's rollouts do (the mean plus the policy's ``log_std``
noise), where the default rolls out the action mean (the deployed policy).

Beside the verdict, the stage-04 safety judge the curriculum does not apply: the share of episodes in which a
joint went past its hard stop by more than stage 04's ``joint_limit_margin_rad`` (0.05 rad) before the
episode's end, the worst overshoot and the joint and stop that failed most (``right_ankle_pitch>hi``), and
the share of episodes in which a thigh or shin touched the terrain (stage 04's leg body-contact failure). A
stop passed at the step an env's stop termination ended the episode counts too (the env's measure of that
step; its joint record is the reset robot's), so "fell" then includes those episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import compile_cache
from gaphl.evaluation import rollout as er
from gaphl.rl import checkpoint
from gaphl.sim import env as env_lib
from gaphl.sim import terminations
from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc


def first_end_step(done: np.ndarray) -> np.ndarray:
    """(N,) the step of each env's first done before the last step, else the last step (``done`` (T, N))."""
    done = np.asarray(done, bool)
    return np.where(done[:-1].any(0), done[:-1].argmax(0), done.shape[0] - 1)


def judge_episodes(base_xy_m: np.ndarray, done: np.ndarray, command_speed_m_s: float, episode_length_s: float,
                   tile_size_m: float = T.TILE_SIZE_M) -> dict[str, np.ndarray]:
    """The curriculum's verdict on N episodes: ``base_xy_m`` (T, N, 2), the base before control step t,
    ``done`` (T, N), the episode ended by step t (then ``base_xy_m[t + 1]`` is the next episode's) -> per env
    ``distance_m`` (from the first position to the one before the first done step), ``fell`` (a done before
    the last step), ``promoted`` (distance > half a tile), ``demoted`` (not promoted and distance <
    half the commanded distance: ``0.5 * v * episode_length_s``)."""
    done = np.asarray(done, bool)
    steps, n = done.shape
    fell = done[:-1].any(0)
    end = first_end_step(done)
    xy = np.asarray(base_xy_m, np.float64)
    distance = np.linalg.norm(xy[end, np.arange(n)] - xy[0], axis=-1)
    promoted = distance > tile_size_m / 2
    demoted = ~promoted & (distance < 0.5 * command_speed_m_s * episode_length_s)
    return {"distance_m": distance, "fell": fell, "promoted": promoted, "demoted": demoted, "end_step": end}


def past_stops(joint_pos_rad: np.ndarray, joint_range_rad: np.ndarray, end_step: np.ndarray,
               margin_rad: float, joint_target_rad: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """``joint_pos_rad`` (T, N, J) against ``joint_range_rad`` (J, 2) up to each env's ``end_step`` (N,) ->
    ``overshoot_rad`` (N,) the largest distance past a stop (0 if never past one), ``past_stop`` (N,) it
    exceeds ``margin_rad`` (stage 04's joint-limit failure), ``stop`` (N,) the joint and stop of the largest
    overshoot (``<joint>>hi`` / ``<joint><lo``; "" when not past a stop). With the PD targets of the same
    steps, ``joint_target_rad`` (T, N, J), also ``commanded`` (N,): at that step the joint's target lay past
    the same stop, so the policy drove the joint into it (else the load pushed it there against a target
    inside the range; False when not past a stop)."""
    q = np.asarray(joint_pos_rad, np.float64)
    hi = np.asarray(joint_range_rad, np.float64)[:, 1]
    steps = np.arange(q.shape[0])[:, None] <= np.asarray(end_step)[None]       # (T, N)
    over = terminations.joint_stop_overshoot(q, np.asarray(joint_range_rad, np.float64)) * steps[..., None]
    worst = over.max(axis=(0, 2))
    joint = over.max(axis=0).argmax(axis=-1)
    t_worst = over.max(axis=2).argmax(axis=0)
    upper = q[t_worst, np.arange(q.shape[1]), joint] > hi[joint]
    stop = np.array([f"{rc.JOINT_NAMES[j]}{'>hi' if u else '<lo'}" if w > 0 else ""
                     for j, u, w in zip(joint, upper, worst, strict=True)])
    out = {"overshoot_rad": worst, "past_stop": worst > margin_rad, "stop": stop}
    if joint_target_rad is not None:
        lo = np.asarray(joint_range_rad, np.float64)[:, 0]
        target = np.asarray(joint_target_rad, np.float64)[t_worst, np.arange(q.shape[1]), joint]
        out["commanded"] = (worst > 0) & np.where(upper, target > hi[joint], target < lo[joint])
    return out


def touched_before_end(touch: np.ndarray, end_step: np.ndarray) -> np.ndarray:
    """(N,) ``touch`` (T, N) (a thigh/shin at the terrain, a stop passed) at some step up to each env's
    ``end_step``."""
    touch = np.asarray(touch, bool)
    return (touch & (np.arange(touch.shape[0])[:, None] <= np.asarray(end_step)[None])).any(0)


def most_common(names: np.ndarray) -> str:
    """The most frequent name (the first of a tie, in order of appearance); "" for none."""
    top = Counter(str(x) for x in names).most_common(1)
    return top[0][0] if top else ""


def level_table(terrain: str, level_list: list[int], levels: np.ndarray, per_env: dict) -> list[dict]:
    """Print the per-level markdown table of the per-env figures (the verdict, the rise, the stops) and
    return its rows."""
    print("| level | geometry | promoted | demoted | fell | distance m (mean, min) | base rise m (mean) "
          "| past a stop (> 0.05 rad) | overshoot rad (mean) | stop most passed | of those, target past it "
          "| leg contact |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for level in level_list:
        m = levels == level
        geometry = ", ".join(f"{k} {v:.3f}" for k, v in T.tile_difficulty_params(terrain, level).items())
        row = {"level": level, "geometry": geometry, "envs": int(m.sum()),
               **{k: float(per_env[k][m].mean()) for k in ("promoted", "demoted", "fell", "past_stop",
                                                            "leg_contact")},
               "distance_m_mean": float(per_env["distance_m"][m].mean()),
               "distance_m_min": float(per_env["distance_m"][m].min()),
               "base_rise_m_mean": float(per_env["rise_m"][m].mean()),
               "overshoot_rad_mean": float(per_env["overshoot_rad"][m].mean()),
               "stop_most_passed": most_common(per_env["stop"][m & per_env["past_stop"]])}
        past = m & per_env["past_stop"]
        row["target_past_stop"] = float(per_env["commanded"][past].mean()) if past.any() else None
        rows.append(row)
        print(f"| {level} | {geometry or '-'} | {row['promoted']:.2f} | {row['demoted']:.2f} | "
              f"{row['fell']:.2f} | {row['distance_m_mean']:.2f}, {row['distance_m_min']:.2f} | "
              f"{row['base_rise_m_mean']:.3f} | {row['past_stop']:.2f} | {row['overshoot_rad_mean']:.3f} | "
              f"{row['stop_most_passed'] or '-'} | "
              f"{'-' if row['target_past_stop'] is None else format(row['target_past_stop'], '.2f')} | "
              f"{row['leg_contact']:.2f} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy_dir")
    ap.add_argument("--terrain", default="pyramid_stairs_up", choices=T.TERRAIN_TYPES)
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--envs-per-level", type=int, default=8)
    ap.add_argument("--vx", type=float, default=0.5, help="commanded forward speed (m/s)")
    ap.add_argument("--seconds", type=float, default=0.0, help="episode length (0: the env config's)")
    ap.add_argument("--actor", choices=("teacher", "student"), default="teacher")
    ap.add_argument("--backend", choices=("mjx", "native"), default="native", help="the env's physics")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--commands", choices=("fixed", "training"), default="fixed",
                    help="fixed: --vx forward on the tile at the centre; training: the env's own episode")
    ap.add_argument("--heading", choices=("policy", "on", "off"), default="policy",
                    help="EnvConfig.heading_command for --commands training (policy: as trained)")
    ap.add_argument("--stochastic", action="store_true",
                    help="sample actions with the policy's exploration noise (the trainer's rollouts)")
    ap.add_argument("--joint-limit-timeconst-s", type=float, default=0.0,
                    help="EnvConfig.joint_limit_timeconst_s of the rollouts (0: as trained)")
    ap.add_argument("--json", help="also write the per-level figures here")
    a = ap.parse_args()
    compile_cache.enable()

    policy = checkpoint.load_policy(a.policy_dir)
    cfg = er.policy_env_config(policy.config)
    if a.heading != "policy":
        cfg = dataclasses.replace(cfg, heading_command=a.heading == "on")
    if a.joint_limit_timeconst_s:
        cfg = dataclasses.replace(cfg, joint_limit_timeconst_s=a.joint_limit_timeconst_s)
    env = env_lib.GaphlEnv(cfg, backend=a.backend)
    act = policy.teacher if a.actor == "teacher" else policy.student
    seconds = a.seconds or cfg.episode_length_s
    steps = int(round(seconds / cfg.ctrl_dt_s))
    type_index = T.TERRAIN_TYPES.index(a.terrain)
    levels = np.repeat(np.asarray(a.levels, np.int32), a.envs_per_level)
    n = levels.size

    @jax.jit
    def run(key):
        k_tile, k_yaw, k_reset, k_noise_all = jax.random.split(key, 4)
        tiles = jax.vmap(lambda k, lv: T.generate_tile(k, type_index, lv))(jax.random.split(k_tile, n),
                                                                           jnp.asarray(levels))
        yaw = jax.random.uniform(k_yaw, (n,), minval=-jnp.pi, maxval=jnp.pi)
        command = jnp.broadcast_to(jnp.array([a.vx, 0.0, 0.0], jnp.float32), (n, 3))
        fixed = a.commands == "fixed"  # fixed: the given tile and command (reset_with_terrain's episode)
        type_level = (0, 0) if fixed else (type_index, jnp.asarray(levels))
        state = env.reset_from(jax.random.split(k_reset, n), *type_level, tiles.box_pos, tiles.box_half_size,
                               command, yaw, fixed)

        def step(state, k_noise):
            action = act(state.obs)
            if a.stochastic:
                action = action + jnp.exp(policy.params["log_std"]) * jax.random.normal(k_noise, action.shape)
            nxt = env.step(state, action)
            return nxt, {"base_pos": state.info["base_pos"], "done": nxt.done,
                         "joint_pos": nxt.pipeline_state.qpos[:, env.joint_qpos_adr],
                         "joint_target": env_lib.joint_targets(action, env.default_pose,
                                                               cfg.action_scale_rad),
                         "speed": jnp.linalg.norm(state.info["command"][:, :2], axis=-1),
                         "leg_contact": nxt.metrics["measure/leg_contact_count"] > 0,
                         # the terminal step's metrics survive the auto-reset, its joints do not
                         "past_stop": nxt.metrics["measure/past_joint_stop"] > 0}

        return jax.lax.scan(step, state, jax.random.split(k_noise_all, steps))[1]

    rec = jax.device_get(run(jax.random.PRNGKey(a.seed)))
    pos = np.asarray(rec["base_pos"])                               # (T, N, 3)
    speed = a.vx
    if a.commands == "training":
        upto = np.arange(steps)[:, None] <= first_end_step(rec["done"])[None]
        speed = (rec["speed"] * upto).sum(0) / upto.sum(0)
    verdict = judge_episodes(pos[..., :2], rec["done"], speed, seconds)
    rise_m = np.array([pos[: verdict["end_step"][i] + 1, i, 2].max() - pos[0, i, 2] for i in range(n)])
    stops = past_stops(rec["joint_pos"], rc.JOINT_RANGE_RAD, verdict["end_step"],
                       terminations.JOINT_STOP_MARGIN_RAD, rec["joint_target"])
    commands = (f"command {a.vx} m/s forward" if a.commands == "fixed" else
                f"training commands (heading_command {cfg.heading_command})")
    commands += ", sampled actions" if a.stochastic else ", action means"
    print(f"{a.terrain}, {a.actor}, {commands}, {seconds:.0f} s episodes, {a.envs_per_level} "
          f"envs a level, backend {a.backend}")
    stops["past_stop"] = stops["past_stop"] | touched_before_end(rec["past_stop"], verdict["end_step"])
    legs = touched_before_end(rec["leg_contact"], verdict["end_step"])
    per_env = {**verdict, **stops, "rise_m": rise_m, "leg_contact": legs}
    rows = level_table(a.terrain, a.levels, levels, per_env)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"terrain": a.terrain, "actor": a.actor, "commands": a.commands,
                       "heading_command": cfg.heading_command, "stochastic": a.stochastic,
                       "command_vx_m_s": a.vx, "seconds": seconds,
                       "backend": a.backend, "policy_dir": a.policy_dir,
                       "joint_limit_timeconst_s": cfg.joint_limit_timeconst_s, "levels": rows}, f, indent=1)


if __name__ == "__main__":
    main()
