"""scripts/reward_audit.py: the per-second normalization and the recipe's reward definition, by hand."""

import dataclasses
import importlib.util
import pathlib

import numpy as np

from gaphl.rl import recipes

ROOT = pathlib.Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("reward_audit", ROOT / "scripts" / "reward_audit.py")
audit = importlib.util.module_from_spec(spec)
spec.loader.exec_module(audit)


def test_per_second_sums_alive_steps_over_alive_time():
    metric = np.array([[0.02, 0.04], [0.02, 0.04], [0.02, 9.0]])  # (T=3, N=2); env 1 dies after step 2
    alive = np.array([[1, 1], [1, 1], [1, 0]], bool)
    # env 0: 0.06 over 3 x 0.02 s = 1.0 /s; env 1: 0.08 over 2 x 0.02 s = 2.0 /s (the dead step's 9.0 ignored)
    np.testing.assert_allclose(audit.per_second(metric, alive, 0.02), [1.0, 2.0])


def test_scored_config_takes_only_the_reward_definition_of_the_recipe():
    base = recipes.get("walk_flat").env
    cfg = audit.scored_config(dataclasses.replace(base, action_scale_rad=0.123), "walk_flat_v2")
    v2 = recipes.get("walk_flat_v2").env
    assert cfg.reward_scales == v2.reward_scales and cfg.gait_rewards_need_progress
    assert cfg.action_scale_rad == 0.123 and cfg.pd_gains == base.pd_gains  # the policy's MDP otherwise
