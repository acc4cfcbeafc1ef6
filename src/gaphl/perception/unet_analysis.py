"""Where the U-Net's height error is, against what a reconstructor must beat (stage 03's error breakdown).

Pure numpy/scipy functions on (N, 25, 17) maps in the grid's convention (``terrain_z - base_z``, metres):

* Baselines that need no training, computed from the raw map + mask alone:
  ``nearest_fill`` (every hole takes the value of its nearest valid cell, Euclidean in cells) and
  ``base_plane`` (the whole map is one level plane at the median of the frame's valid cells: "the robot stands
  on flat ground"). A U-Net that does not beat both, by a wide margin in the occluded cells, is not
  reconstructing.
* Cell groups: occluded (mask 0) vs visible, artifact (visible, but the raw value is off by > 10 cm: the
  camera sees the robot's own legs as terrain), near-edge (within ``width`` cells of an edge target cell,
  Chebyshev) vs flat, pit (the ground truth at the clip floor ``grid.HEIGHT_RANGE_M[0]``: no support, a pit
  under stepping stones or a gap) vs support.
* ``cell_error_sums``: per-frame sums of |error| and cell counts per group, so any set of frames (a terrain
  type, a level, a seed) pools to a cell-weighted MAE with ``pooled_mae_cm``.
* ``paired_test``: the Wilcoxon signed-rank test (and a paired t-test) of two variants' per-frame MAE,
  paired over seeds x test frames.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, stats

from gaphl.sim import grid

GROUPS = ("all", "occluded", "visible", "artifact", "near_edge", "flat", "pit", "support")
ARTIFACT_THRESHOLD_M = 0.1  # a visible cell whose raw value is this far from the truth (legs, edge mixing)
PIT_TOLERANCE_M = 1e-3  # a ground-truth cell this close to the clip floor is a pit (no support)


def nearest_fill(raw_height_m: np.ndarray, mask: np.ndarray, empty_value_m: float) -> np.ndarray:
    """Fill every hole with its nearest valid cell, (N, 25, 17) -> (N, 25, 17) float32.

    Nearest = smallest Euclidean distance in cells (``scipy.ndimage.distance_transform_edt``; ties go to the
    cell scipy's transform picks). Valid cells keep their value; a frame without any valid cell becomes
    ``empty_value_m`` everywhere.
    """
    raw = np.asarray(raw_height_m, np.float32)
    valid = np.asarray(mask) > 0.5
    out = np.empty_like(raw)
    for n in range(raw.shape[0]):
        if not valid[n].any():
            out[n] = empty_value_m
            continue
        ix, iy = ndimage.distance_transform_edt(~valid[n], return_distances=False, return_indices=True)
        out[n] = raw[n][ix, iy]
    return out


def base_plane(raw_height_m: np.ndarray, mask: np.ndarray, empty_value_m: float) -> np.ndarray:
    """One level plane per frame at the median of its valid cells, (N, 25, 17) -> (N, 25, 17) float32.

    A frame without any valid cell becomes ``empty_value_m`` everywhere.
    """
    raw = np.asarray(raw_height_m, np.float32)
    valid = np.asarray(mask) > 0.5
    level = np.array([np.median(r[v]) if v.any() else empty_value_m for r, v in zip(raw, valid, strict=True)],
                     np.float32)
    return np.broadcast_to(level[:, None, None], raw.shape).copy()


def near_edge_cells(edge_target: np.ndarray, width_cells: int = 1) -> np.ndarray:
    """Cells within ``width_cells`` (Chebyshev distance) of an edge-target cell, (N, 25, 17) -> bool.

    ``width_cells`` = 0 gives the edge cells themselves.
    """
    edge = np.asarray(edge_target) > 0.5
    if width_cells <= 0:
        return edge
    structure = np.zeros((1, 3, 3), bool)
    structure[0] = True  # dilate within each frame, never across frames
    return ndimage.binary_dilation(edge, structure=structure, iterations=width_cells)


def cell_groups(mask: np.ndarray, near_edge: np.ndarray, raw_height_m: np.ndarray, gt_m: np.ndarray,
                artifact_threshold_m: float = ARTIFACT_THRESHOLD_M) -> dict[str, np.ndarray]:
    """Boolean (N, 25, 17) selections of ``GROUPS``: all, occluded (mask 0), visible, artifact (visible but
    ``|raw - gt| > artifact_threshold_m``: a leg or foot seen by the camera, a cell straddling a step),
    near_edge, flat (not near an edge), pit (``gt_m`` at the clip floor ``grid.HEIGHT_RANGE_M[0]``: no
    support), support (the rest)."""
    visible = np.asarray(mask) > 0.5
    near = np.asarray(near_edge, bool)
    artifact = visible & (np.abs(np.asarray(raw_height_m) - np.asarray(gt_m)) > artifact_threshold_m)
    pit = np.asarray(gt_m) <= grid.HEIGHT_RANGE_M[0] + PIT_TOLERANCE_M
    return {"all": np.ones_like(visible), "occluded": ~visible, "visible": visible, "artifact": artifact,
            "near_edge": near, "flat": ~near, "pit": pit, "support": ~pit}


def cell_error_sums(pred_m: np.ndarray, gt_m: np.ndarray,
                    groups: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-frame |pred - gt| sums (metres) and cell counts per group: ``{"<g>_sum": (N,),
    "<g>_count": (N,)}``."""
    err = np.abs(np.asarray(pred_m, np.float64) - np.asarray(gt_m, np.float64))
    out = {}
    for g, sel in groups.items():
        out[f"{g}_sum"] = np.sum(err * sel, axis=(1, 2))
        out[f"{g}_count"] = np.sum(sel, axis=(1, 2)).astype(np.int64)
    return out


def pooled_mae_cm(sums: dict[str, np.ndarray], group: str, select: np.ndarray | None = None) -> float:
    """Cell-weighted MAE (cm) of ``group`` over the selected frames (all if None); NaN
    when no cell is in it."""
    s, c = sums[f"{group}_sum"], sums[f"{group}_count"]
    if select is not None:
        s, c = s[select], c[select]
    total = int(np.sum(c))
    return float(100.0 * np.sum(s) / total) if total else float("nan")


def mean_error_map_cm(pred_m: np.ndarray, gt_m: np.ndarray) -> np.ndarray:
    """Mean |pred - gt| per cell over the frames, (N, 25, 17) -> (25, 17) cm."""
    return 100.0 * np.mean(np.abs(np.asarray(pred_m, np.float64) - np.asarray(gt_m, np.float64)), axis=0)


def offset_free_mae_cm(pred_m: np.ndarray, gt_m: np.ndarray) -> np.ndarray:
    """Per-frame MAE (cm) after removing the frame's median error, (N, 25, 17) -> (N,).

    A diagnostic, not the table's metric: it separates the shape of the reconstruction from a constant offset
    of the whole frame (the camera's per-frame calibration bias is not observable from one frame).
    """
    err = np.asarray(pred_m, np.float64) - np.asarray(gt_m, np.float64)
    med = np.median(err.reshape(len(err), -1), axis=1)[:, None, None]
    return 100.0 * np.mean(np.abs(err - med), axis=(1, 2))


def paired_test(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Paired comparison of two variants' per-frame MAE (same frames, same seeds, flattened in the same
    order).

    Returns the mean difference ``a - b`` (cm), the Wilcoxon signed-rank two-sided p-value (zero differences
    dropped: scipy's ``zero_method="wilcox"``), the paired t-test's two-sided p-value and the number of pairs.
    A p-value is NaN when every difference is zero.
    """
    a, b = np.ravel(np.asarray(a, np.float64)), np.ravel(np.asarray(b, np.float64))
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"paired_test: need two non-empty arrays of the same size, got {a.shape} "
                         f"and {b.shape}")
    d = a - b
    if not np.any(d != 0):
        return {"mean_diff": 0.0, "p_wilcoxon": float("nan"), "p_ttest": float("nan"),
                "num_pairs": int(a.size)}
    p_w = float(stats.wilcoxon(a, b, zero_method="wilcox", alternative="two-sided").pvalue)
    p_t = float(stats.ttest_rel(a, b).pvalue) if np.std(d) > 0 else 0.0
    return {"mean_diff": float(np.mean(d)), "p_wilcoxon": p_w, "p_ttest": p_t, "num_pairs": int(a.size)}


def ordering_tests(per_frame: dict[str, np.ndarray]) -> list[dict]:
    """Adjacent pairs of the variants sorted by mean per-frame value, each with ``paired_test``.

    ``per_frame``: variant -> (num_seeds, num_frames) values (e.g. MAE cm). Returns, best first,
    ``[{"better", "worse", **paired_test(better, worse)}, ...]`` (len = variants - 1).
    """
    order = sorted(per_frame, key=lambda v: float(np.mean(per_frame[v])))
    return [{"better": a, "worse": b, **paired_test(per_frame[a], per_frame[b])}
            for a, b in zip(order[:-1], order[1:], strict=True)]
