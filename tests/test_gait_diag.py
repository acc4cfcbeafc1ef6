"""scripts/gait_diag.py's swing apex: the highest sole point of each whole air phase, by hand."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("gait_diag", ROOT / "scripts" / "gait_diag.py")
gait_diag = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gait_diag)


def test_swing_apex_takes_each_whole_air_phase_while_alive():
    # one env, two feet, 8 steps
    z = np.zeros((8, 1, 2))
    air = np.zeros((8, 1, 2), bool)
    air[1:4, 0, 0] = True              # left: a whole swing, apex 0.09
    z[1:4, 0, 0] = [0.03, 0.09, 0.04]
    air[5:8, 0, 0] = True              # left again: still in the air at the end -> not whole
    z[5:8, 0, 0] = 0.2
    air[0:2, 0, 1] = True              # right: already in the air at t = 0 -> not whole
    z[0:2, 0, 1] = 0.3
    air[3:5, 0, 1] = True              # right: whole, apex 0.05
    z[3:5, 0, 1] = [0.05, 0.02]
    alive = np.ones((8, 1), bool)
    np.testing.assert_allclose(np.sort(gait_diag.swing_apex_m(z, air, alive)), [0.05, 0.09])
    alive[5:] = False                  # fell at t = 5: the right foot's swing never landed alive
    np.testing.assert_allclose(gait_diag.swing_apex_m(z, air, alive), [0.09])


def _yaw_quat(yaw_rad):
    return np.stack([np.cos(yaw_rad / 2), 0 * yaw_rad, 0 * yaw_rad, np.sin(yaw_rad / 2)], -1)


def test_heading_drift_up_to_each_envs_last_live_step():
    # two envs, 11 steps of 0.1 s: env 0 turns 10 deg per step through +-180 (unwrapped: 100 deg in all) and
    # slides 0.2 m sideways; env 1 turns -5 deg per step but is done at step 5, so its last live step is 4
    t = np.arange(11)
    yaw = np.radians(np.stack([175 + 10 * t, -5 * t], 1))            # (T, N)
    quat = _yaw_quat(yaw)
    pos = np.zeros((11, 2, 3))
    pos[:, 0, 1] = 0.02 * t
    pos[:, 1, 1] = -0.1 * t
    out = gait_diag.heading_drift(quat, pos, np.array([11, 5]), 0.1)
    # env 0: 100 deg over 1.0 s; env 1: -20 deg over 0.4 s, 0.4 m
    np.testing.assert_allclose(out["yaw_change_deg_abs_mean"], (100 + 20) / 2, atol=1e-6)
    np.testing.assert_allclose(out["yaw_rate_deg_s_abs_mean"], (100 / 1.0 + 20 / 0.4) / 2, atol=1e-6)
    np.testing.assert_allclose(out["lateral_m_abs_mean"], (0.2 + 0.4) / 2, atol=1e-9)


spec2 = importlib.util.spec_from_file_location("yaw_probe", ROOT / "scripts" / "yaw_probe.py")
yaw_probe = importlib.util.module_from_spec(spec2)
spec2.loader.exec_module(yaw_probe)


def test_yaw_error_table_bins_by_the_commanded_yaw_rate():
    cmd = np.array([0.0, 0.05, 0.2, -0.5, 0.9])
    err = np.array([0.1, -0.1, 0.3, 0.0, 0.5])
    rows = yaw_probe.yaw_error_table(cmd, err)
    assert [r["share"] for r in rows] == [0.4, 0.2, 0.2, 0.2, 1.0]
    np.testing.assert_allclose(rows[0]["rms_error_rad_s"], 0.1)
    np.testing.assert_allclose(rows[0]["exp_4"], np.exp(-0.04))
    np.testing.assert_allclose(rows[0]["exp_16"], np.exp(-0.16))
    np.testing.assert_allclose(rows[2]["exp_16"], 1.0)                      # |cmd| 0.5: no error
    np.testing.assert_allclose(rows[4]["rms_error_rad_s"], np.sqrt(np.mean(err ** 2)))
