"""How well a trained U-Net fits its own training frames against held-out ones (issue #32's "why").

For one U-Net folder (stage 03's ``unet/<variant>`` or a checkpoint folder's ``runs/<run>/unet``) and the
stage-02 dataset it was trained on, prints per split (train, val, test; at most ``--max-frames`` frames each)
the MAE over all cells, over the pit cells (ground truth at the clip floor: no support) and over the rest,
and the terrain types of those frames. A training MAE far below the validation one says the data, not the
network's capacity, limits the model.

    python scripts/unet_fit_gap.py \
        --unet-dir artifacts/bg/unet_paper_walk/03_checkpoints/runs/ours_seed0/unet \
        --dataset-dir artifacts/bg/unet_paper_walk/02/dataset
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gaphl.perception import unet, unet_analysis, unet_training
from gaphl.perception.unet_report import predict


def fit_table(unet_dir: Path, dataset_dir: Path, max_frames: int, batch_size: int = 128) -> list[dict]:
    """One row per split: frames, MAE cm over all / pit / support cells, frames per terrain type."""
    splits, names, _, _ = unet_training.load_splits(dataset_dir, 0, unet.UNetConfig().edge_jump_threshold_m)
    apply_fn, params, _ = unet.load_unet(unet_dir)
    rows = []
    for name in ("train", "val", "test"):
        d = {k: v[:max_frames] for k, v in splits[name].items()}
        err_cm = 100.0 * np.abs(predict(apply_fn, params, d, batch_size) - d["gt_height"])
        groups = unet_analysis.cell_groups(d["mask"], np.zeros(err_cm.shape, bool), d["raw_height"],
                                           d["gt_height"])
        types = np.bincount(d["terrain_type"], minlength=len(names))
        pit_cm = float(err_cm[groups["pit"]].mean()) if groups["pit"].any() else float("nan")
        rows.append({"split": name, "frames": len(err_cm), "mae_cm": float(err_cm.mean()),
                     "pit_mae_cm": pit_cm,
                     "support_mae_cm": float(err_cm[groups["support"]].mean()),
                     "pit_cells": float(groups["pit"].mean()),
                     "types": {names[t]: int(n) for t, n in enumerate(types) if n}})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--unet-dir", type=Path, required=True)
    p.add_argument("--dataset-dir", type=Path, required=True)
    p.add_argument("--max-frames", type=int, default=1500, help="per split (the first ones)")
    a = p.parse_args()
    print("| split | frames | MAE cm | pit cells | pit MAE cm | support MAE cm | frames per type |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in fit_table(a.unet_dir, a.dataset_dir, a.max_frames):
        types = ", ".join(f"{k} {v}" for k, v in r["types"].items())
        print(f"| {r['split']} | {r['frames']} | {r['mae_cm']:.2f} | {100 * r['pit_cells']:.1f} % | "
              f"{r['pit_mae_cm']:.2f} | {r['support_mae_cm']:.2f} | {types} |")


if __name__ == "__main__":
    main()
