"""Stage 03's error breakdown against hand-computed values: the nearest-valid-neighbour fill, the base-plane
baseline, near-edge cells, per-group pooled MAE, the per-cell error map and the paired significance test."""

import math

import numpy as np
import pytest
from scipy import stats

from gaphl import unet_analysis as ua

NAN = np.nan


def test_nearest_fill_takes_the_nearest_valid_cell():
    # column 0 is a hole; each hole has exactly one valid cell at distance 1: (0,1)=1, (1,1)=4, (2,1)=8
    raw = np.array([[[NAN, 1, 2], [NAN, 4, 5], [NAN, 8, 9]]], np.float32)
    mask = np.isfinite(raw).astype(np.float32)
    out = ua.nearest_fill(np.nan_to_num(raw), mask, empty_value_m=-0.9)
    np.testing.assert_array_equal(out, [[[1, 1, 2], [4, 4, 5], [8, 8, 9]]])
    # distance > 1: [3, _, _, 7] -> [3, 3, 7, 7]; a frame with no valid cell -> the empty value
    row = np.array([[[3.0, 0, 0, 7]], [[0, 0, 0, 0]]], np.float32)
    row_mask = np.array([[[1, 0, 0, 1]], [[0, 0, 0, 0]]], np.float32)
    np.testing.assert_allclose(ua.nearest_fill(row, row_mask, -0.9), [[[3, 3, 7, 7]], [[-0.9] * 4]], rtol=1e-6)


def test_base_plane_is_the_median_of_the_valid_cells():
    raw = np.array([[[1.0, 2.0, 100.0], [0.0, 3.0, 0.0]]], np.float32)   # a 100 m outlier, two holes
    mask = np.array([[[1, 1, 1], [0, 1, 0]]], np.float32)
    out = ua.base_plane(raw, mask, empty_value_m=-0.9)
    np.testing.assert_array_equal(out, np.full((1, 2, 3), 2.5))  # median(1, 2, 100, 3) = 2.5
    assert ua.base_plane(raw, np.zeros_like(mask), -0.9)[0, 0, 0] == pytest.approx(-0.9)


def test_near_edge_cells_dilate_within_each_frame():
    edge = np.zeros((2, 5, 5), np.float32)
    edge[0, 2, 2] = 1.0
    near = ua.near_edge_cells(edge, width_cells=1)
    assert near[0].sum() == 9 and near[0, 1:4, 1:4].all() and not near[1].any()  # 3x3 block, frame 2 untouched
    assert ua.near_edge_cells(edge, width_cells=2)[0].sum() == 25
    np.testing.assert_array_equal(ua.near_edge_cells(edge, width_cells=0), edge > 0)


def test_group_sums_pool_to_a_cell_weighted_mae():
    gt = np.zeros((2, 1, 4))
    pred = np.array([[[0.01, 0.02, 0.03, 0.04]], [[0.10, 0.0, 0.0, 0.0]]])
    mask = np.array([[[1, 1, 0, 0]], [[0, 1, 1, 1]]])
    near = np.array([[[1, 0, 0, 0]], [[0, 0, 0, 0]]], bool)
    sums = ua.cell_error_sums(pred, gt, ua.cell_groups(mask, near))
    np.testing.assert_allclose(sums["occluded_sum"], [0.07, 0.10])
    np.testing.assert_array_equal(sums["occluded_count"], [2, 1])
    # occluded cells: (3 + 4 + 10) cm / 3 cells; visible (1 + 2 + 0 + 0 + 0) / 5; all 20 / 8
    assert ua.pooled_mae_cm(sums, "occluded") == pytest.approx(17 / 3)
    assert ua.pooled_mae_cm(sums, "visible") == pytest.approx(3 / 5)
    assert ua.pooled_mae_cm(sums, "all") == pytest.approx(20 / 8)
    assert ua.pooled_mae_cm(sums, "near_edge") == pytest.approx(1.0)
    assert ua.pooled_mae_cm(sums, "flat", np.array([False, True])) == pytest.approx(10 / 4)
    assert math.isnan(ua.pooled_mae_cm(sums, "near_edge", np.array([False, True])))
    np.testing.assert_allclose(ua.mean_error_map_cm(pred, gt), [[5.5, 1.0, 1.5, 2.0]])


def test_paired_test_hand_computed():
    b = np.zeros(6)
    a = np.arange(1.0, 7.0)            # every difference positive: exact two-sided Wilcoxon p = 2 / 2^6
    r = ua.paired_test(a, b)
    assert r["p_wilcoxon"] == pytest.approx(2 / 64)
    assert r["mean_diff"] == pytest.approx(3.5) and r["num_pairs"] == 6
    t = 3.5 / (np.std(a, ddof=1) / math.sqrt(6))   # paired t = mean / (sd / sqrt n) = 4.583, 5 dof
    assert t == pytest.approx(4.5826, rel=1e-4)
    assert r["p_ttest"] == pytest.approx(2 * stats.t.sf(t, 5))
    same = ua.paired_test(a, a)
    assert math.isnan(same["p_wilcoxon"]) and same["mean_diff"] == 0.0
    with pytest.raises(ValueError):
        ua.paired_test(a, a[:3])


def test_ordering_tests_sort_by_mean_and_pair_neighbours():
    per_frame = {"x": np.full((2, 3), 3.0), "y": np.full((2, 3), 1.0), "z": np.array([[2.0, 2.1, 1.9], [2, 2, 2]])}
    rows = ua.ordering_tests(per_frame)
    assert [(r["better"], r["worse"]) for r in rows] == [("y", "z"), ("z", "x")]
    assert rows[0]["num_pairs"] == 6 and rows[0]["mean_diff"] == pytest.approx(-1.0)
