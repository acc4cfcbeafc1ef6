"""What a policy's legs do on flat ground: speed, step rate, swing height, contact flicker, gait frequency.

    python scripts/gait_diag.py checkpoints/walk_flat_student_h200/policies/sts --vx 0.5 --seconds 6 --envs 8

Rolls the policy's teacher (or ``--actor student``) out in the MJX env it was trained in (its policy.json's
env config, on stage 04's flat course, nominal physics), with a fixed forward command, and prints per-second
figures a person can compare against a walking gait (0.5 m/s, ~1 Hz per leg, swing ~8-10 cm), and how far
the heading drifts under the held yaw rate of 0 (stage 04's fixed command: the yaw change over the episode
and the sideways drift). CPU is fine: one compile (~1-2 min on 2 cores), then a few seconds.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import compile_cache, rotations
from gaphl.evaluation import rollout as er
from gaphl.rl import checkpoint
from gaphl.sim import env as env_lib
from gaphl.sim import terrain as T


def swing_apex_m(foot_z_m: np.ndarray, in_air: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """Apex sole height of every completed air phase (lift-off to touch-down, both while alive): ``foot_z_m``
    and ``in_air`` (T, N, 2), ``alive`` (T, N) -> (K,) metres."""
    apex = []
    T, N, F = foot_z_m.shape
    for i in range(N):
        for f in range(F):
            start = None
            for t in range(T):
                if not alive[t, i]:
                    break
                if in_air[t, i, f] and start is None:
                    start = t
                elif not in_air[t, i, f] and start is not None:
                    if start > 0:  # an air phase already under way at t = 0 is not a whole step
                        apex.append(foot_z_m[start:t, i, f].max())
                    start = None
    return np.asarray(apex, np.float64)


def heading_drift(quat: np.ndarray, pos: np.ndarray, first_done: np.ndarray, dt: float) -> dict:
    """Yaw change and sideways drift of every env up to its last live step: ``quat`` (T, N, 4) wxyz, ``pos``
    (T, N, 3), ``first_done`` (N,) -> mean |yaw change| deg, mean |yaw rate| deg/s, mean |lateral| m (the
    world y, the command being +x)."""
    n = quat.shape[1]
    last = np.maximum(first_done - 1, 0)
    yaw = np.unwrap(rotations.quat_yaw(np.moveaxis(quat, -1, 0)), axis=0)  # (T, N)
    dyaw = np.array([yaw[last[i], i] - yaw[0, i] for i in range(n)])
    lateral = np.array([pos[last[i], i, 1] - pos[0, i, 1] for i in range(n)])
    return {"yaw_change_deg_abs_mean": float(np.degrees(np.abs(dyaw)).mean()),
            "yaw_rate_deg_s_abs_mean": float((np.degrees(np.abs(dyaw)) / np.maximum(last * dt, dt)).mean()),
            "lateral_m_abs_mean": float(np.abs(lateral).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy_dir")
    ap.add_argument("--vx", type=float, default=0.5, help="commanded forward speed (m/s)")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--actor", choices=("teacher", "student"), default="teacher")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--backend", choices=("mjx", "native"), default="mjx", help="the env's physics")
    a = ap.parse_args()
    compile_cache.enable()

    policy = checkpoint.load_policy(a.policy_dir)
    cfg = er.policy_env_config(policy.config)  # the env stage 04 judges this policy in
    env = env_lib.GaphlEnv(cfg, backend=a.backend)
    act = policy.teacher if a.actor == "teacher" else policy.student
    ter = T.eval_flat(length_m=max(20.0, 2 * a.vx * a.seconds))
    steps = int(round(a.seconds / cfg.ctrl_dt_s))
    cmd = jnp.array([a.vx, 0.0, 0.0], jnp.float32)

    @jax.jit
    def run(key):
        keys = jax.random.split(key, a.envs)
        n = a.envs
        state = env.reset_with_terrain(keys, jnp.broadcast_to(ter.box_pos, (n,) + ter.box_pos.shape),
                                       jnp.broadcast_to(ter.box_half_size, (n,) + ter.box_half_size.shape),
                                       jnp.broadcast_to(cmd, (n, 3)))

        def step(state, _):
            action = act(state.obs)
            nxt = env.step(state, action)
            info = nxt.info
            return nxt, {"base_pos": info["base_pos"], "base_quat": nxt.pipeline_state.qpos[:, 3:7],
                         "done": nxt.done, "gait_hz": info["gait_frequency_hz"],
                         "action": action, "foot_air_time_s": info["foot_air_time_s"],
                         "foot_z_m": nxt.pipeline_state.site_xpos[..., env.foot_sites, 2]}

        return jax.lax.scan(step, state, None, length=steps)[1]

    rec = jax.device_get(run(jax.random.PRNGKey(0)))
    print("recorded:", {k: np.shape(v) for k, v in rec.items()})
    dt = cfg.ctrl_dt_s
    done = np.asarray(rec["done"]).astype(bool)                     # (T, N)
    alive = ~np.maximum.accumulate(done, axis=0)
    pos = np.asarray(rec["base_pos"])                                # (T, N, 3)
    first_done = np.where(done.any(0), done.argmax(0), steps)
    dist = np.array([pos[max(t - 1, 0), i, 0] - pos[0, i, 0] for i, t in enumerate(first_done)])
    out = {"command_vx_m_s": a.vx, "seconds": a.seconds, "envs": a.envs,
           "fell_share": float(done.any(0).mean()),
           "distance_m_mean": float(dist.mean()), "speed_m_s_mean": float((dist / (first_done * dt)).mean()),
           "gait_frequency_hz_mean": float(np.asarray(rec["gait_hz"])[alive].mean()),
           "action_abs_mean": float(np.abs(np.asarray(rec["action"]))[alive].mean())}
    air = np.asarray(rec["foot_air_time_s"])                         # (T, N, 2): 0 while in contact
    c = air == 0
    td = (c[1:] & ~c[:-1]) & alive[1:, :, None]                      # touchdown: air -> contact
    out["touchdowns_per_foot_s"] = float(td.sum() / (alive[1:].sum() * 2) / dt)
    out["stance_share"] = float(c[alive].mean())
    air_at_td = air[:-1][td]
    out["air_time_at_touchdown_s_mean"] = float(air_at_td.mean()) if air_at_td.size else 0.0
    out["air_time_at_touchdown_s_p90"] = float(np.percentile(air_at_td, 90)) if air_at_td.size else 0.0
    out["both_feet_air_share"] = float((~c).all(-1)[alive].mean())
    # the course's top is z = 0, so a foot site's z is its sole height above the ground
    apex = swing_apex_m(np.asarray(rec["foot_z_m"]), ~c, alive)
    out["swing_height_cm"] = float(100 * apex.mean()) if apex.size else 0.0
    out["swing_height_cm_p90"] = float(100 * np.percentile(apex, 90)) if apex.size else 0.0
    out.update(heading_drift(np.asarray(rec["base_quat"]), pos, first_done, dt))
    print(json.dumps(out, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
