"""Stage 03's error breakdown against hand-computed values: the nearest-valid-neighbour fill, the base-plane
baseline, near-edge cells, per-group pooled MAE, the per-cell error map and the paired significance test."""

import math

import numpy as np
import pytest
from scipy import stats

from gaphl.perception import unet_analysis

NAN = np.nan


def test_nearest_fill_takes_the_nearest_valid_cell():
    # column 0 is a hole; each hole has exactly one valid cell at distance 1: (0,1)=1, (1,1)=4, (2,1)=8
    raw = np.array([[[NAN, 1, 2], [NAN, 4, 5], [NAN, 8, 9]]], np.float32)
    mask = np.isfinite(raw).astype(np.float32)
    out = unet_analysis.nearest_fill(np.nan_to_num(raw), mask, empty_value_m=-0.9)
    np.testing.assert_array_equal(out, [[[1, 1, 2], [4, 4, 5], [8, 8, 9]]])
    # distance > 1: [3, _, _, 7] -> [3, 3, 7, 7]; a frame with no valid cell -> the empty value
    row = np.array([[[3.0, 0, 0, 7]], [[0, 0, 0, 0]]], np.float32)
    row_mask = np.array([[[1, 0, 0, 1]], [[0, 0, 0, 0]]], np.float32)
    np.testing.assert_allclose(unet_analysis.nearest_fill(row, row_mask, -0.9),
                               [[[3, 3, 7, 7]], [[-0.9] * 4]], rtol=1e-6)


def test_base_plane_is_the_median_of_the_valid_cells():
    raw = np.array([[[1.0, 2.0, 100.0], [0.0, 3.0, 0.0]]], np.float32)   # a 100 m outlier, two holes
    mask = np.array([[[1, 1, 1], [0, 1, 0]]], np.float32)
    out = unet_analysis.base_plane(raw, mask, empty_value_m=-0.9)
    np.testing.assert_array_equal(out, np.full((1, 2, 3), 2.5))  # median(1, 2, 100, 3) = 2.5
    assert unet_analysis.base_plane(raw, np.zeros_like(mask), -0.9)[0, 0, 0] == pytest.approx(-0.9)


def test_near_edge_cells_dilate_within_each_frame():
    edge = np.zeros((2, 5, 5), np.float32)
    edge[0, 2, 2] = 1.0
    near = unet_analysis.near_edge_cells(edge, width_cells=1)
    # 3x3 block, frame 2 untouched
    assert near[0].sum() == 9 and near[0, 1:4, 1:4].all() and not near[1].any()
    assert unet_analysis.near_edge_cells(edge, width_cells=2)[0].sum() == 25
    np.testing.assert_array_equal(unet_analysis.near_edge_cells(edge, width_cells=0), edge > 0)


def test_group_sums_pool_to_a_cell_weighted_mae():
    gt = np.zeros((2, 1, 4))
    pred = np.array([[[0.01, 0.02, 0.03, 0.04]], [[0.10, 0.0, 0.0, 0.0]]])
    mask = np.array([[[1, 1, 0, 0]], [[0, 1, 1, 1]]])
    near = np.array([[[1, 0, 0, 0]], [[0, 0, 0, 0]]], bool)
    # one visible cell 20 cm off: an artifact
    raw = np.array([[[0.0, 0.2, 0.0, 0.0]], [[0.0, 0.0, 0.0, 0.05]]])
    groups = unet_analysis.cell_groups(mask, near, raw, gt, artifact_threshold_m=0.1)
    np.testing.assert_array_equal(groups["artifact"], [[[0, 1, 0, 0]], [[0, 0, 0, 0]]])
    sums = unet_analysis.cell_error_sums(pred, gt, groups)
    assert unet_analysis.pooled_mae_cm(sums, "artifact") == pytest.approx(2.0)
    np.testing.assert_allclose(sums["occluded_sum"], [0.07, 0.10])
    np.testing.assert_array_equal(sums["occluded_count"], [2, 1])
    # occluded cells: (3 + 4 + 10) cm / 3 cells; visible (1 + 2 + 0 + 0 + 0) / 5; all 20 / 8
    assert unet_analysis.pooled_mae_cm(sums, "occluded") == pytest.approx(17 / 3)
    assert unet_analysis.pooled_mae_cm(sums, "visible") == pytest.approx(3 / 5)
    assert unet_analysis.pooled_mae_cm(sums, "all") == pytest.approx(20 / 8)
    assert unet_analysis.pooled_mae_cm(sums, "near_edge") == pytest.approx(1.0)
    assert unet_analysis.pooled_mae_cm(sums, "flat", np.array([False, True])) == pytest.approx(10 / 4)
    assert math.isnan(unet_analysis.pooled_mae_cm(sums, "near_edge", np.array([False, True])))
    np.testing.assert_allclose(unet_analysis.mean_error_map_cm(pred, gt), [[5.5, 1.0, 1.5, 2.0]])


def test_pit_cells_are_the_ground_truth_at_the_clip_floor():
    """pit = gt at grid.HEIGHT_RANGE_M[0] (-1.5 m: no support); support = the rest; they pool separately."""
    gt = np.array([[[-1.5, -1.4995, -1.49, -0.84]]])
    pred = np.array([[[-0.84, -1.5, -1.5, -0.80]]])
    groups = unet_analysis.cell_groups(np.ones_like(gt), np.zeros(gt.shape, bool), gt, gt)
    np.testing.assert_array_equal(groups["pit"], [[[1, 1, 0, 0]]])
    np.testing.assert_array_equal(groups["support"], ~groups["pit"])
    sums = unet_analysis.cell_error_sums(pred, gt, groups)
    # pit: (66 + 0.05) cm / 2 cells; support: (1 + 4) cm / 2
    assert unet_analysis.pooled_mae_cm(sums, "pit") == pytest.approx(66.05 / 2)
    assert unet_analysis.pooled_mae_cm(sums, "support") == pytest.approx(5 / 2)


def test_paired_test_hand_computed():
    b = np.zeros(6)
    a = np.arange(1.0, 7.0)            # every difference positive: exact two-sided Wilcoxon p = 2 / 2^6
    r = unet_analysis.paired_test(a, b)
    assert r["p_wilcoxon"] == pytest.approx(2 / 64)
    assert r["mean_diff"] == pytest.approx(3.5) and r["num_pairs"] == 6
    t = 3.5 / (np.std(a, ddof=1) / math.sqrt(6))   # paired t = mean / (sd / sqrt n) = 4.583, 5 dof
    assert t == pytest.approx(4.5826, rel=1e-4)
    assert r["p_ttest"] == pytest.approx(2 * stats.t.sf(t, 5))
    same = unet_analysis.paired_test(a, a)
    assert math.isnan(same["p_wilcoxon"]) and same["mean_diff"] == 0.0
    with pytest.raises(ValueError):
        unet_analysis.paired_test(a, a[:3])


def test_ordering_tests_sort_by_mean_and_pair_neighbours():
    per_frame = {"x": np.full((2, 3), 3.0), "y": np.full((2, 3), 1.0),
                 "z": np.array([[2.0, 2.1, 1.9], [2, 2, 2]])}
    rows = unet_analysis.ordering_tests(per_frame)
    assert [(r["better"], r["worse"]) for r in rows] == [("y", "z"), ("z", "x")]
    assert rows[0]["num_pairs"] == 6 and rows[0]["mean_diff"] == pytest.approx(-1.0)


def test_offset_free_mae_removes_the_frame_median():
    gt = np.zeros((1, 1, 5))
    pred = np.array([[[0.02, 0.02, 0.02, 0.02, 0.12]]])   # a 2 cm offset everywhere + one 10 cm bump
    # offset gone, the bump stays
    np.testing.assert_allclose(unet_analysis.offset_free_mae_cm(pred, gt), [10 / 5])


def test_breakdown_over_two_seeds_renders_the_ordering_and_the_baselines():
    from gaphl.perception import unet_report

    rng = np.random.default_rng(0)
    n = 12
    gt = np.full((n, 25, 17), -0.9, np.float32)
    gt[:, 15:] = -1.2                                           # a 30 cm drop ahead
    mask = (rng.random(gt.shape) > 0.3).astype(np.float32)
    d = {"gt_height": gt, "raw_height": np.where(mask > 0, gt, 0.0), "mask": mask,
         "edge_target": np.zeros_like(gt), "terrain_type": np.arange(n) % 2,
         "terrain_level": np.arange(n) % 3}
    d["edge_target"][:, 14:16] = 1.0
    ctx = unet_report.breakdown_context(d, 1, -0.9)
    results = {}
    for v, err in (("ours", 0.01), ("no_edge", 0.03)):
        per_seed = []
        for s in range(2):
            pred = gt + err + 0.001 * s
            per_seed.append({"mae_cm": 100 * np.abs(pred - gt).mean(axis=(1, 2)),
                             "cells": unet_analysis.cell_error_sums(pred, gt, ctx["groups"]),
                             "offset_free_mae_cm": unet_analysis.offset_free_mae_cm(pred, gt)})
        results[v] = {"per_seed": per_seed}
    b = unet_report.summarize_breakdown(results, d, ctx, ("flat", "gaps"))
    assert b["groups"]["all"]["ours"]["all"][0] == pytest.approx(1.05, rel=1e-4)   # mean of 1.0 and 1.1 cm
    assert b["groups"]["all"]["ours"]["all"][1] == pytest.approx(0.05, rel=1e-3)   # std over the two seeds
    # raw = truth there
    assert b["groups"]["all"]["nearest_fill"]["visible"][0] == pytest.approx(0.0, abs=1e-6)
    assert [(r["better"], r["worse"], r["num_pairs"]) for r in b["ordering"]] == [("ours", "no_edge", 2 * n)]
    assert b["ordering"][0]["p_wilcoxon"] < 1e-3
    assert b["offset_free_mae_cm"]["ours"][0] == pytest.approx(0.0, abs=1e-4)     # a pure offset
    text = "\n".join(unet_report.render_breakdown(b, 1, 2))
    assert "| Ours | w/o edge branch |" in text and "| yes |" in text
    assert "level 2" in text and "type gaps" in text
    # a partial run (issue #32): ours has seeds 0, 1, no_edge only seed 1; the ordering pairs seed 1 only
    results["no_edge"] = {"per_seed": results["no_edge"]["per_seed"][1:], "seeds": [1]}
    b = unet_report.summarize_breakdown(results, d, ctx, ("flat", "gaps"))
    assert b["ordering_seeds"] == [1] and b["ordering"][0]["num_pairs"] == n


def test_summarize_one_seed_is_the_value_of_all_frames_not_the_mean_of_unequal_batches():
    from gaphl.perception import unet_report

    f = {"mae_cm": np.array([1.0, 2.0, 6.0]), "bce": np.zeros(3), "dice_intersection": np.ones(3),
         "dice_sum_probs": np.ones(3), "dice_sum_targets": np.ones(3)}
    t = unet_report.summarize([f], np.ones(3, bool), batch_size=2)
    assert t["mae_cm"][0] == pytest.approx(3.0)             # (1 + 2 + 6) / 3, not (1.5 + 6) / 2
    assert t["mae_cm"][1] == pytest.approx(2.25)            # std of the batch values 1.5 and 6
    two = unet_report.summarize([f, {**f, "mae_cm": f["mae_cm"] + 1}], np.ones(3, bool), batch_size=2)
    assert two["mae_cm"] == pytest.approx([3.5, 0.5])       # mean and std over the two seeds
