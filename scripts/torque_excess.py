"""How far past its torque limit a policy's failing joint is, in stage 04's torque-limit failures.

Stage 04 fails a rollout whose PD law demands more than some joint's torque limit for more than
``SuccessCriteria.max_torque_saturation_s`` in a row, and names the joint saturated longest in that run
(``torque_limit_joint``). This rolls out the same cells (native backend, the actor's stage-04 mode) and, per
named joint, prints the demanded torque's excess over the limit across the failing run (mean, median, max),
the demand's sign and the share of the run the joint itself was saturated: the numbers a torque-limit
penalty's weight is set against (results/train/walk.md, session 21).

    python scripts/torque_excess.py artifacts/ab8/walk_terrain_leg/01/policies \
        --scenarios stairs10_forward_0.5 gap40_forward_0.5 --actor teacher
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from gaphl.evaluation import protocol
from gaphl.evaluation import rollout as er
from gaphl.perception import camera
from gaphl.rl import checkpoint
from gaphl.sim import env as env_lib
from gaphl.sim.robot import constants as rc


def failing_run_excess(demanded_nm: np.ndarray, limit_nm: np.ndarray, joint: int,
                       max_run_steps: int) -> tuple[float, float, float, float]:
    """One rollout's [T, J] demanded torques and its failing ``joint`` -> (mean and max excess of that joint
    over its limit across the first run of more than ``max_run_steps`` steps in which some joint saturated (N
    m, 0 where it was within), the demand's sign at the run's end, the share of the run the joint itself
    saturated). The run is the one ``protocol.judge_rollouts`` fails (``protocol.saturation_too_long``)."""
    saturated = (np.abs(demanded_nm) > limit_nm).any(axis=-1)
    too_long = protocol.saturation_too_long(saturated[None], max_run_steps)[0]
    if not too_long.any():
        raise ValueError("no saturation run longer than the criterion: not a torque-limit failure")
    t = int(too_long.argmax())
    seg = demanded_nm[t - max_run_steps:t + 1, joint]
    excess = np.maximum(np.abs(seg) - limit_nm[joint], 0.0)
    return (float(excess.mean()), float(excess.max()), float(np.sign(seg[-1])),
            float(np.mean(np.abs(seg) > limit_nm[joint])))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policies_dir", type=Path, help="stage 01's policies/ (its sts/ is rolled out)")
    p.add_argument("--scenarios", nargs="+", default=["stairs10_forward_0.5", "gap40_forward_0.5"])
    p.add_argument("--actor", choices=("teacher", "student"), default="teacher")
    p.add_argument("--num-rollouts", type=int, default=128)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    policies = {"sts": checkpoint.load_policy(a.policies_dir / "sts")}
    scenarios = [protocol.scenario_named(s) for s in a.scenarios]
    ctrl_dt = env_lib.default_config().ctrl_dt_s
    batch = er.scenario_batch(scenarios, a.num_rollouts, 6, np.random.default_rng(a.seed), 0.0, ctrl_dt)
    env, rig = er.policy_envs(policies, camera.CameraConfig(), "native", 0.0)["sts"]
    rollouts = er.Rollouts.seeded(batch, a.seed)
    label, mode = ("sts_teacher", "height_gt") if a.actor == "teacher" else ("sts", "height_noisy")
    recs = rollouts.run(env, rig, policies["sts"], a.actor, False, label)
    limit = np.asarray(rc.TORQUE_LIMIT_NM)
    max_run = int(math.floor(protocol.SuccessCriteria().max_torque_saturation_s / ctrl_dt))
    for i, s in enumerate(scenarios):
        summary, judged = er.judge_cell(recs, batch, i, s, 1.0, ctrl_dt, label, mode)
        tau = recs["demanded_torque_nm"][batch.cell_of_env == i, :batch.steps[i]]
        print(f"{s.name} ({label}, {mode}): {summary['successes']}/{summary['n']}, torque-limit failures "
              f"{summary['reasons']['torque_limit']}")
        fails = np.nonzero(judged["reason"] == protocol.TORQUE_LIMIT)[0]
        by_joint: dict[int, list] = {}
        for b in fails:
            j = int(judged["torque_limit_joint"][b])
            by_joint.setdefault(j, []).append(failing_run_excess(tau[b], limit, j, max_run))
        for j, rows in sorted(by_joint.items(), key=lambda kv: -len(kv[1])):
            e = np.array(rows)
            print(f"  {rc.JOINT_NAMES[j]} (limit {limit[j]:.0f} N m): {len(e)} rollouts, excess over the "
                  f"failing run mean {e[:, 0].mean():.1f} N m (median {np.median(e[:, 0]):.1f}), max "
                  f"{e[:, 1].mean():.1f}; demand sign {e[:, 2].mean():+.2f}; saturated on "
                  f"{100 * e[:, 3].mean():.0f} % of the run")


if __name__ == "__main__":
    main()
