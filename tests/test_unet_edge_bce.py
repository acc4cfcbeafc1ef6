"""scripts/unet_edge_bce.py's split of the test BCE, on hand-made maps with hand-computed values."""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("unet_edge_bce", ROOT / "scripts" / "unet_edge_bce.py")
edge_bce = importlib.util.module_from_spec(spec)
spec.loader.exec_module(edge_bce)


def test_parts_carry_their_share_of_the_mean():
    # two frames of 1 x 2 cells: frame 0 (type 0) an edge seen at p 0.5 and a non-edge occluded at p 0.1;
    # frame 1 (type 1) a non-edge seen at p 0 (clipped: ~0 nats) and an edge occluded at p 0.9
    probs = np.array([[[0.5, 0.1]], [[0.0, 0.9]]])
    target = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    mask = np.array([[[1.0, 0.0]], [[1.0, 0.0]]])
    rows = {r["part"]: r for r in edge_bce.bce_rows(probs, target, mask, np.array([0, 1]), ("a", "b"))}
    b_edge_seen, b_occ_not, b_occ_edge = math.log(2), -math.log(0.9), -math.log(0.9)
    total = (b_edge_seen + b_occ_not + b_occ_edge) / 4
    assert rows["all cells"]["mean_bce"] == pytest.approx(total, abs=1e-6)
    assert rows["edge target"]["cells_pct"] == 50 and rows["edge target"]["edge_rate_pct"] == 100
    assert rows["edge target"]["mean_bce"] == pytest.approx((b_edge_seen + b_occ_edge) / 2)
    assert rows["occluded (mask 0)"]["carried_bce"] == pytest.approx((b_occ_not + b_occ_edge) / 4)
    assert rows["type a"]["carried_bce"] == pytest.approx((b_edge_seen + b_occ_not) / 4)
    parts = ("edge target", "not edge")
    assert sum(rows[p]["carried_bce"] for p in parts) == pytest.approx(rows["all cells"]["mean_bce"])


def test_constant_predictor_bce_is_the_entropy_of_the_rate():
    assert edge_bce.entropy_nats(0.5) == pytest.approx(math.log(2))
    rate = 0.169
    target = (np.arange(1000) < 169).astype(float)
    assert edge_bce.entropy_nats(rate) == pytest.approx(edge_bce.cell_bce(np.full(1000, rate), target).mean())
