"""scripts/unet_gross_errors.py: the gross cells' share of the MAE, their pit-truth and occluded shares, by
hand on two frames of four cells."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("unet_gross_errors", ROOT / "scripts" / "unet_gross_errors.py")
gross = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gross)


def test_gross_rows_by_hand():
    gt = np.array([[[0.0, 0.0, 0.0, 0.0]], [[-1.5, 0.0, 0.0, 0.0]]])     # frame 1: one pit cell
    pred = np.array([[[0.0, 0.0, 0.0, 0.3]], [[-0.9, 0.1, 0.0, 0.0]]])   # a 30 cm and a 60 cm gross cell
    mask = np.array([[[1, 1, 1, 0]], [[1, 1, 1, 1]]], np.float32)        # the first one unseen
    rows = gross.gross_rows(pred, gt, mask, np.array([0, 1]), ("flat", "gaps", "stairs"), gross_m=0.2)
    by = {r["type"]: r for r in rows}
    assert list(by) == ["flat", "gaps", "all"]                           # types absent are left out
    np.testing.assert_allclose([by["flat"][k] for k in ("mae_cm", "gross_cells_pct", "gross_carry_cm",
                                                        "gross_pit_truth_pct", "gross_occluded_pct")],
                               [7.5, 25.0, 7.5, 0.0, 100.0])
    np.testing.assert_allclose([by["gaps"][k] for k in ("mae_cm", "gross_carry_cm", "gross_pit_truth_pct",
                                                        "gross_occluded_pct")], [17.5, 15.0, 100.0, 0.0])
    keys = ("frames", "mae_cm", "gross_cells_pct", "gross_carry_cm", "gross_pit_truth_pct",
            "gross_occluded_pct")
    np.testing.assert_allclose([by["all"][k] for k in keys], [2, 12.5, 25.0, 11.25, 50.0, 50.0])
