"""Where a U-Net's edge BCE comes from (issue #32: the paper reports 0.08, ours is about 0.19).

The test BCE is the mean over every cell of every test frame of the binary cross-entropy of the edge head's
probability against the edge target (``unet.frame_metrics``). This splits that sum: by the target (edge
cells, the rest), by what the camera saw (mask 1: measured, 0: occluded), by terrain type, and for each part
its share of the cells, its mean BCE and the BCE it carries (its sum over all the test cells). Beside it two
references a reader can weigh the number against: the BCE of the constant predictor at the test split's edge
rate (the entropy of that rate: what the number would be with no information), and the BCE the same
predictions would have if they were thresholded at 0.5 (a hard edge map: calibration, not skill). A share
of edge cells well above the paper's implied one makes the same skill read as a larger BCE.

    python scripts/unet_edge_bce.py \
        --unet-dir checkpoints/unet_paper/03_level_stones60k_32000steps/runs/ours_seed0/unet \
        --dataset-dir artifacts/bg/unet_paper_walk/02_pit_carving/dataset
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

from gaphl.perception import unet, unet_training
from gaphl.perception.unet_report import predict_batched

EPS = 1e-7  # the probability clip of unet.frame_metrics


def cell_bce(probs: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per-cell BCE (nats) of probabilities against {0, 1} targets, clipped as ``unet.frame_metrics``."""
    p = np.clip(np.asarray(probs, np.float64), EPS, 1.0 - EPS)
    t = np.asarray(target, np.float64)
    return -(t * np.log(p) + (1.0 - t) * np.log(1.0 - p))


def entropy_nats(rate: float) -> float:
    """BCE of the constant predictor ``rate`` against targets whose mean is ``rate`` (its entropy, nats)."""
    r = min(max(rate, EPS), 1.0 - EPS)
    return float(-(r * np.log(r) + (1.0 - r) * np.log(1.0 - r)))


def bce_rows(probs: np.ndarray, target: np.ndarray, mask: np.ndarray, terrain_type: np.ndarray,
             type_names: tuple[str, ...]) -> list[dict]:
    """Rows of (part, share of cells %, mean BCE, BCE carried = the part's sum / all cells, edge rate %) for
    all cells, edge / non-edge targets, measured / occluded cells and each terrain type present; arrays
    (N, H, W) except ``terrain_type`` (N,)."""
    bce = cell_bce(probs, target)
    t, seen = np.asarray(target) > 0.5, np.asarray(mask) > 0.5
    types = np.broadcast_to(np.asarray(terrain_type)[:, None, None], bce.shape)
    parts = [("all cells", np.ones(bce.shape, bool)), ("edge target", t), ("not edge", ~t),
             ("measured (mask 1)", seen), ("occluded (mask 0)", ~seen),
             ("edge target, occluded", t & ~seen), ("not edge, occluded", ~t & ~seen)]
    parts += [(f"type {name}", types == i) for i, name in enumerate(type_names)]
    rows = []
    for name, sel in parts:
        if not sel.any():
            continue
        rows.append({"part": name, "cells_pct": 100 * float(sel.mean()), "mean_bce": float(bce[sel].mean()),
                     "carried_bce": float(bce[sel].sum() / bce.size),
                     "edge_rate_pct": 100 * float(t[sel].mean())})
    return rows


def predict_edges(apply_fn, params, config: unet.UNetConfig, d: dict, batch_size: int = 128) -> np.ndarray:
    """Edge probabilities (N, 25, 17) of ``d``'s raw maps: the edge head, or (no_edge) the soft edge map of
    the predicted height, as ``unet.frame_metrics`` scores them."""
    def probs(p, r, m):
        height, logits = apply_fn(p, r, m)
        return jax.nn.sigmoid(logits) if config.edge_head else unet.soft_edge_probability(height, config)
    return predict_batched(jax.jit(probs), params, d, batch_size)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--unet-dir", type=Path, required=True)
    p.add_argument("--dataset-dir", type=Path, required=True)
    p.add_argument("--json", type=Path, default=None, help="also write the rows and references here")
    a = p.parse_args()
    apply_fn, params, config = unet.load_unet(a.unet_dir)
    splits, names, source, _ = unet_training.load_splits(a.dataset_dir, 0, config.edge_jump_threshold_m)
    d = splits["test"]
    probs = predict_edges(apply_fn, params, config, d)
    target = d["edge_target"]
    rows = bce_rows(probs, target, d["mask"], d["terrain_type"], names)
    rate = float(np.mean(target))
    refs = {"frames": int(len(target)), "edge_rate_pct": 100 * rate,
            "constant_predictor_bce": entropy_nats(rate),
            "hard_threshold_error_pct": 100 * float(np.mean((probs > 0.5) != (target > 0.5))),
            "mean_probability": float(np.mean(probs)), "data": source, "unet": str(a.unet_dir)}
    print(f"test split of {source}: {refs['frames']} frames; edge target {refs['edge_rate_pct']:.1f} % of "
          f"the cells (threshold {config.edge_jump_threshold_m * 100:g} cm)")
    print(f"BCE {rows[0]['mean_bce']:.3f}; the constant predictor at that rate "
          f"{refs['constant_predictor_bce']:.3f}; "
          f"mean probability {refs['mean_probability']:.3f}; cells misclassified at 0.5: "
          f"{refs['hard_threshold_error_pct']:.1f} %")
    print("| part | cells | edge rate | mean BCE | BCE carried |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['part']} | {r['cells_pct']:.1f} % | {r['edge_rate_pct']:.1f} % | {r['mean_bce']:.3f} | "
              f"{r['carried_bce']:.3f} |")
    if a.json is not None:
        a.json.write_text(json.dumps({"references": refs, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
