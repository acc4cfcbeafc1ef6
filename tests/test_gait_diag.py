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
