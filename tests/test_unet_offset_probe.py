"""scripts/unet_offset_probe.py's per-frame offset and level against hand-made frames."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("unet_offset_probe", ROOT / "scripts" / "unet_offset_probe.py")
probe = importlib.util.module_from_spec(spec)
spec.loader.exec_module(probe)


def test_offset_is_the_median_raw_error_on_support_cells_and_pits_are_left_out():
    gt = np.full((2, 25, 17), -0.84)
    gt[:, :5] = -1.5  # pit rows (the clip floor): not support
    raw = gt + 0.03
    raw[:, :5] = -0.2  # a leg seen over the pit: would move the offset if pits counted
    mask = np.ones_like(gt, bool)
    mask[1] = False
    mask[1, 10:12] = True  # 34 valid cells, all support
    off, level, gt_level = probe.offsets(raw, mask, gt)
    np.testing.assert_allclose(off, [0.03, 0.03], atol=1e-9)
    np.testing.assert_allclose(gt_level, [-0.84, -0.84])
    # level = median of every valid raw cell: frame 0 has 340 cells at -0.81 and 85 at -0.2
    np.testing.assert_allclose(level, [-0.81, -0.81], atol=1e-9)
    few = mask.copy()
    few[1] = False
    few[1, 10, :10] = True  # 10 support cells < 20
    assert np.isnan(probe.offsets(raw, few, gt)[0][1])
