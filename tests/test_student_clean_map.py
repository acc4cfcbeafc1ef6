"""scripts/student_clean_map.py turns off exactly the height map's noise terms of the env config."""

import dataclasses
import importlib.util
from pathlib import Path

from gaphl.sim import env as env_lib

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("student_clean_map", ROOT / "scripts" / "student_clean_map.py")
clean = importlib.util.module_from_spec(spec)
spec.loader.exec_module(clean)


def test_clean_map_zeroes_the_three_height_terms_and_nothing_else():
    cfg = env_lib.default_config()
    assert all(getattr(cfg, k) > 0 for k in clean.CLEAN_MAP)  # each is on by default
    off = dataclasses.replace(cfg, **clean.CLEAN_MAP)
    assert all(getattr(off, k) == 0 for k in clean.CLEAN_MAP)
    assert off.observation_noise_enabled and off.noise_joint_vel_rad_s == cfg.noise_joint_vel_rad_s
    assert dataclasses.replace(off, **{k: getattr(cfg, k) for k in clean.CLEAN_MAP}) == cfg
