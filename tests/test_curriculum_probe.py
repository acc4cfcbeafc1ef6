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


def test_past_stops_by_hand():
    from gaphl.sim.robot import constants as rc

    j = rc.JOINT_NAMES.index("right_ankle_pitch")
    lo, hi = (float(x) for x in rc.JOINT_RANGE_RAD[j])
    q = np.zeros((4, 3, len(rc.JOINT_NAMES)))
    q[1, 0, j] = hi + 0.08                       # env 0: 0.08 rad past the upper stop at step 1
    q[2, 1, j] = lo - 0.03                       # env 1: 0.03 past the lower one: within stage 04's margin
    q[3, 2, j] = hi + 0.30                       # env 2: past it only after its episode ended (step 2)
    out = probe.past_stops(q, rc.JOINT_RANGE_RAD, end_step=np.array([3, 3, 2]), margin_rad=0.05)
    np.testing.assert_allclose(out["overshoot_rad"], [0.08, 0.03, 0.0], atol=1e-6)
    assert out["past_stop"].tolist() == [True, False, False]
    assert out["stop"].tolist() == ["right_ankle_pitch>hi", "right_ankle_pitch<lo", ""]
    target = np.zeros_like(q)
    target[1, 0, j] = hi + 0.2                   # env 0: the target past the same stop at its worst step
    target[2, 1, j] = lo + 0.1                   # env 1: inside the range: the load pushed it past
    target[3, 2, j] = hi + 0.5                   # env 2: never past a stop within its episode
    out = probe.past_stops(q, rc.JOINT_RANGE_RAD, np.array([3, 3, 2]), 0.05, joint_target_rad=target)
    assert out["commanded"].tolist() == [True, False, False]
    assert probe.most_common(np.array(["a<lo", "b>hi", "b>hi", "a<lo", "c>hi"])) == "a<lo"  # tie: the first
    assert probe.most_common(np.array([], dtype=str)) == ""


def test_touched_before_end_by_hand():
    touch = np.zeros((4, 3), bool)
    touch[1, 0] = True                           # env 0: a shin at step 1, inside its episode
    touch[3, 2] = True                           # env 2: only after its episode ended at step 2
    assert probe.touched_before_end(touch, np.array([3, 3, 2])).tolist() == [True, False, False]
