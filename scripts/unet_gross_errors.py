"""Where a U-Net's MAE comes from: the few cells that are grossly wrong, per terrain type (issue #32's "why").

A cell is *gross* when its |error| exceeds ``--gross-cm`` (default 20 cm: far beyond the camera model's noise
and a stair riser; in practice a pit predicted as support or a stone predicted as a pit, the two differing by
about 60 cm). Per terrain type of the test split it prints the MAE, the share of gross cells, the share of the
MAE they carry, and of the gross cells the share whose truth is a pit (``unet_analysis.cell_groups``: the
clip floor) and the share the camera did not see (mask 0). Gross cells that carry most of a type's MAE and sit
where the camera saw nothing say a single frame cannot tell there whether a stone or a pit is under the leg:
more steps or a wider net do not remove that part.

    python scripts/unet_gross_errors.py \
        --unet-dir checkpoints/unet_paper/03_level_more_frames_8000steps/runs/ours_seed0/unet \
        --dataset-dir artifacts/bg/unet_paper_walk/02_pit_carving/dataset
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gaphl.perception import unet, unet_analysis, unet_training
from gaphl.perception.unet_report import predict


def gross_rows(pred_m: np.ndarray, gt_m: np.ndarray, mask: np.ndarray, terrain_type: np.ndarray,
               type_names: tuple[str, ...], gross_m: float = 0.2) -> list[dict]:
    """Per terrain type present (and ``all``): frames, MAE cm, gross cells (share of the cells, % ),
    the cm of the type's MAE they carry, and of them the pit-truth and occluded shares (%).
    ``pred_m``, ``gt_m``, ``mask`` (N, H, W); ``terrain_type`` (N,)."""
    err = np.abs(np.asarray(pred_m, np.float64) - np.asarray(gt_m, np.float64))
    groups = unet_analysis.cell_groups(mask, np.zeros(err.shape, bool), gt_m, gt_m)
    gross = err > gross_m
    types = np.asarray(terrain_type)
    rows = []
    selections = [(n, types == t) for t, n in enumerate(type_names)] + [("all", np.ones(len(types), bool))]
    for name, sel in selections:
        if not sel.any():
            continue
        e, g = err[sel], gross[sel]
        n_gross = max(int(g.sum()), 1)
        rows.append({"type": name, "frames": int(sel.sum()), "mae_cm": 100 * float(e.mean()),
                     "gross_cells_pct": 100 * float(g.mean()),
                     "gross_carry_cm": 100 * float((e * g).sum() / e.size),
                     "gross_pit_truth_pct": 100 * float((g & groups["pit"][sel]).sum()) / n_gross,
                     "gross_occluded_pct": 100 * float((g & groups["occluded"][sel]).sum()) / n_gross})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--unet-dir", type=Path, required=True)
    p.add_argument("--dataset-dir", type=Path, required=True)
    p.add_argument("--gross-cm", type=float, default=20.0)
    a = p.parse_args()
    splits, names, _, _ = unet_training.load_splits(a.dataset_dir, 0, unet.UNetConfig().edge_jump_threshold_m)
    apply_fn, params, _ = unet.load_unet(a.unet_dir)
    d = splits["test"]
    pred = predict(apply_fn, params, d, 128)
    print(f"test split, {len(pred)} frames; gross: |error| > {a.gross_cm:g} cm")
    print("| terrain | frames | MAE cm | gross cells | MAE carried by them cm | of them pit truth | of them "
          "occluded |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in gross_rows(pred, d["gt_height"], d["mask"], d["terrain_type"], names, a.gross_cm / 100):
        print(f"| {r['type']} | {r['frames']} | {r['mae_cm']:.2f} | {r['gross_cells_pct']:.1f} % | "
              f"{r['gross_carry_cm']:.2f} | {r['gross_pit_truth_pct']:.0f} % | "
              f"{r['gross_occluded_pct']:.0f} % |")


if __name__ == "__main__":
    main()
