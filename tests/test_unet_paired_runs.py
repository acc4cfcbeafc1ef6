"""scripts/unet_paired_runs.py against hand-made per-frame metrics."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("unet_paired_runs", ROOT / "scripts" / "unet_paired_runs.py")
paired = importlib.util.module_from_spec(spec)
spec.loader.exec_module(paired)


def _run(mae_cm, pit_sum_m):
    n = len(mae_cm)
    run = {"frames/mae_cm": np.asarray(mae_cm, float), "frames/offset_free_mae_cm": np.asarray(mae_cm) / 2}
    for g in paired.GROUPS:
        run[f"cells/{g}_sum"] = np.asarray(pit_sum_m, float)
        run[f"cells/{g}_count"] = np.full(n, 10.0)
    return run


def test_group_mae_is_cell_pooled_in_cm_and_episodes_are_averaged_first():
    # frame 0: 10 cells summing to 0.5 m, frame 1: 10 cells summing to 1.5 m -> 2.0 m / 20 cells = 10 cm
    run = _run([1.0, 3.0], [0.5, 1.5])
    assert paired.group_mae_cm(run, "pit", np.array([True, True])) == 10.0
    assert paired.group_mae_cm(run, "pit", np.array([False, True])) == 15.0
    means = paired.episode_means(np.array([1.0, 3.0, 5.0]), np.array([7, 7, 2]))
    np.testing.assert_allclose(means, [5.0, 2.0])  # episodes in sorted order: 2, then 7
    a, b = _run([2.0, 2.0, 4.0, 4.0], [0.1] * 4), _run([1.0, 1.5, 3.0, 3.5], [0.1] * 4)
    rows = paired.paired_rows(a, b, np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1]), ["flat", "rough"])
    assert rows[0].startswith("| all cells | 4 | 3.00 | 2.25 | -0.75 |") and "(2 episodes)" in rows[0]
    assert rows[-1].startswith("| rough | 2 (1 ep.) | 4.00 | 3.25 | -0.75 |")
