"""scripts/curriculum_probe.py's verdict is the curriculum's rule: promoted beyond half a tile, demoted under
half the commanded distance, a fall judged at the last step before it."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("curriculum_probe", ROOT / "scripts" / "curriculum_probe.py")
probe = importlib.util.module_from_spec(spec)
spec.loader.exec_module(probe)


def test_judge_episodes_by_hand():
    steps = 5
    xy = np.zeros((steps, 3, 2))
    xy[:, 0, 0] = np.linspace(0.0, 4.5, steps)        # walks 4.5 m: promoted
    xy[:, 1, 1] = np.linspace(0.0, 3.0, steps)        # 3 m sideways in full: neither (needs < 2.5 to demote)
    xy[:, 2, 0] = [0.0, 1.0, 2.0, 2.4, 0.0]           # falls in step 3 (then reset): judged at 2.4
    done = np.zeros((steps, 3), bool)
    done[3, 2] = True
    done[-1, :] = True                                # the time limit at the last step is not a fall
    v = probe.judge_episodes(xy, done, command_speed_m_s=0.25, episode_length_s=20.0, tile_size_m=8.0)
    np.testing.assert_allclose(v["distance_m"], [4.5, 3.0, 2.4])
    assert v["fell"].tolist() == [False, False, True]
    assert v["promoted"].tolist() == [True, False, False]
    assert v["demoted"].tolist() == [False, False, True]   # 2.4 < 0.5 * 0.25 * 20 = 2.5
    assert v["end_step"].tolist() == [4, 4, 3]
    # --commands training: each episode against its own mean commanded speed (a stand command never demotes)
    w = probe.judge_episodes(xy, done, command_speed_m_s=np.array([0.5, 0.4, 0.0]), episode_length_s=20.0,
                             tile_size_m=8.0)
    assert w["demoted"].tolist() == [False, True, False]   # 3.0 < 0.5 * 0.4 * 20 = 4; 2.4 < 0 is not
    assert probe.first_end_step(done).tolist() == [4, 4, 3]
