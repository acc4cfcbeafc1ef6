"""Is the student's gap to the teacher its map's noise? Stage 04's cells with the student on a clean map.

Stage 04 judges the student on the env's noisy height map (``height_noisy``: per-cell Gaussian
``noise_height_m``, a per-episode offset ``noise_height_offset_m``, cell dropout ``height_dropout_prob``) and
the teacher on ground truth. This rolls the student out twice on the same courses, keys and seed: once as
stage 04 does, once with those three height-map terms at 0 (its proprioception noise unchanged), and prints
both rows. If the clean map closes most of the gap to the teacher, the map's noise (and what the student makes
of it) costs the successes; if not, the student's policy does.

    python scripts/student_clean_map.py artifacts/ab7/walk_terrain_stiff_stop/01/policies \
        --scenarios stairs15_backward_0.5 stairs20_forward_0.5 gap40_forward_0.5
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from gaphl.evaluation import protocol
from gaphl.evaluation import rollout as er
from gaphl.perception import camera
from gaphl.rl import checkpoint
from gaphl.sim import env as env_lib

CLEAN_MAP = {"noise_height_m": 0.0, "noise_height_offset_m": 0.0, "height_dropout_prob": 0.0}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policies_dir", type=Path, help="stage 01's policies/ (its sts/ is rolled out)")
    p.add_argument("--scenarios", nargs="+", default=[s.name for s in protocol.PAPER_SCENARIOS])
    p.add_argument("--num-rollouts", type=int, default=128)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    policy = checkpoint.load_policy(a.policies_dir / "sts")
    scenarios = [protocol.scenario_named(s) for s in a.scenarios]
    ctrl_dt = env_lib.default_config().ctrl_dt_s
    batch = er.scenario_batch(scenarios, a.num_rollouts, 6, np.random.default_rng(a.seed), 0.0, ctrl_dt)
    rollouts = er.Rollouts.seeded(batch, a.seed)
    noisy_cfg = er.policy_env_config(policy.config)
    for label, cfg in (("noisy map (stage 04)", noisy_cfg),
                       ("clean map", dataclasses.replace(noisy_cfg, **CLEAN_MAP))):
        env = env_lib.GaphlEnv(cfg, backend="native")
        rig = camera.make_rig(env.mj_model, camera.CameraConfig())
        recs = rollouts.run(env, rig, policy, "student", False, "sts")
        for i, s in enumerate(scenarios):
            summary, _ = er.judge_cell(recs, batch, i, s, 1.0, ctrl_dt, "sts", "height_noisy")
            print(f"student, {label:20s} {s.name:24s} {summary['successes']:3d}/{summary['n']}  "
                  f"{summary['reasons']}", flush=True)


if __name__ == "__main__":
    main()
