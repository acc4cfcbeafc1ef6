"""How well a policy tracks the yaw-rate command in its own training env, binned by the commanded yaw rate.

    python scripts/yaw_probe.py <policy folder>/sts [--actor teacher] [--envs 32] [--steps 400]

Rolls the policy out in the MDP it was trained in (its policy.json's env config: training commands, the
heading controller, the curriculum's first levels) on the native backend and prints, per band of |commanded
yaw rate|, the share of live steps, the rms error (commanded minus world-z yaw rate, rad/s) and what the
paper's tracking_ang_vel exp(-4 e^2) and a sharper exp(-16 e^2) pay there. CPU: one compile (~1 min on 2
cores), then seconds.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

import gaphl.core.quiet_mjx  # noqa: F401  (first of gaphl: drops mujoco.mjx's "Failed to import warp" lines)
from gaphl.core import compile_cache, rotations
from gaphl.rl import checkpoint, recipes
from gaphl.sim import env as env_lib

BANDS_RAD_S = ((0.0, 0.1), (0.1, 0.3), (0.3, 0.6), (0.6, float("inf")))


def yaw_error_table(cmd: np.ndarray, err: np.ndarray, sharpness=(4.0, 16.0)) -> list[dict]:
    """Per band of |cmd| (``BANDS_RAD_S``, rad/s) and for all steps: share of the steps, rms ``err`` and mean
    exp(-k err^2) for each k in ``sharpness``; ``cmd``, ``err`` (K,) over the live steps."""
    rows = []
    for lo, hi in (*BANDS_RAD_S, (0.0, float("inf"))):
        m = (np.abs(cmd) >= lo) & (np.abs(cmd) < hi)
        e = err[m]
        row = {"band_rad_s": [lo, hi], "share": float(m.mean()),
               "rms_error_rad_s": float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")}
        row.update({f"exp_{k:g}": float(np.exp(-k * e ** 2).mean()) if e.size else float("nan")
                    for k in sharpness})
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy_dir")
    ap.add_argument("--actor", choices=("teacher", "student"), default="teacher")
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    compile_cache.enable()
    policy = checkpoint.load_policy(a.policy_dir)
    env = env_lib.GaphlEnv(recipes.policy_env_config(policy.config), backend="native")
    act = policy.teacher if a.actor == "teacher" else policy.student

    @jax.jit
    def run(key):
        def step(s, _):
            nxt = env.step(s, act(s.obs))
            quat, w = nxt.pipeline_state.qpos[:, 3:7], nxt.pipeline_state.qvel[:, 3:6]
            wz = jax.vmap(rotations.world_yaw_rate)(quat, w)
            return nxt, {"cmd": nxt.info["command"][:, 2], "wz": wz, "done": nxt.done}

        return jax.lax.scan(step, env.reset(jax.random.split(key, a.envs)), None, length=a.steps)[1]

    rec = jax.device_get(run(jax.random.PRNGKey(a.seed)))
    alive = ~np.maximum.accumulate(np.asarray(rec["done"]).astype(bool), axis=0)
    cmd = np.asarray(rec["cmd"])[alive]
    print(json.dumps(yaw_error_table(cmd, cmd - np.asarray(rec["wz"])[alive]), indent=1))


if __name__ == "__main__":
    main()
