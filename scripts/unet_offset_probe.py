"""Is the camera's per-frame offset observable from the frame's absolute level? (issue #32, the level channel)

Per frame of a stage-02 dataset: the offset = median over valid support cells (ground truth above the clip
floor) of raw - ground truth (the per-frame bias, the extrinsic error's height part, the mean depth noise),
and the level = median of the valid raw cells (``terrain_z - base_z``). The U-Net's input is centred per
frame, so it sees no level; this prints, per terrain type, the spread of the true ground level, E|offset|, and
what is left of it after a linear fit on the level alone (a lower bound on what a network given the level
can remove):

    python scripts/unet_offset_probe.py --dataset-dir artifacts/bg/unet_paper_walk/02_pit_carving/dataset
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gaphl.perception import dataset
from gaphl.sim import grid


def offsets(raw: np.ndarray, mask: np.ndarray, gt: np.ndarray, min_cells: int = 20):
    """-> (offset_m, level_m, gt_level_m) per frame; NaN with fewer than ``min_cells`` valid support cells."""
    n = len(raw)
    out = np.full((3, n), np.nan)
    support = mask & (gt > grid.HEIGHT_RANGE_M[0] + 1e-3)  # above the clip floor: not a pit
    for i in range(n):
        v = support[i]
        if v.sum() >= min_cells:
            out[:, i] = (np.median(raw[i][v] - gt[i][v]), np.median(raw[i][mask[i]]), np.median(gt[i][v]))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset-dir", type=Path, required=True)
    a = p.parse_args()
    frames, meta, _ = dataset.load_dataset_dir(str(a.dataset_dir))
    mask = frames["height_mask"] > 0.5
    gt = grid.clip_heights(frames["height_gt"])
    off, level, gt_level = offsets(np.where(mask, frames["height_raw"], 0.0), mask, gt)
    names = meta["terrain_type_names"]
    print("| terrain | frames | ground level std cm | E abs offset cm | after a linear fit on the level cm "
          "| corr(level, offset) |")
    print("| --- | --- | --- | --- | --- | --- |")
    ok = np.isfinite(off)
    types = frames["terrain_type"]
    for name, sel in [("all", ok), *((names[t], ok & (types == t)) for t in np.unique(types))]:
        x, y = level[sel], off[sel]
        design = np.stack([x, np.ones_like(x)], 1)
        resid = y - design @ np.linalg.lstsq(design, y, rcond=None)[0]
        print(f"| {name} | {int(sel.sum())} | {100 * gt_level[sel].std():.2f} | "
              f"{100 * np.abs(y).mean():.2f} | {100 * np.abs(resid).mean():.2f} | "
              f"{np.corrcoef(x, y)[0, 1]:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
