"""Paired comparison of hand-run stage-03 outputs on the same test frames (this experiment's table).

usage: PYTHONPATH=src python results/experiments/2026-12-18_unet_cpu_settings/compare.py \
         BASE_RUN:BASE_DATASET OTHER_RUN:OTHER_DATASET ...   (run = a stage-03 out dir, dataset = stage 02's)
Per-frame MAE (cm, all cells) of each run's unet/<variant>/ on its own dataset's test split, paired to the
first run's frames (the datasets must hold the same frames: same stage-02 seed and size), Wilcoxon
signed-rank.
"""

import json
import sys
from pathlib import Path

import numpy as np

from gaphl.perception import dataset, unet, unet_analysis
from gaphl.perception.unet_report import predict
from gaphl.sim import grid


def per_frame_mae(run: Path, data: Path) -> tuple[str, np.ndarray]:
    frames, _, episodes = dataset.load_dataset_dir(str(data))
    idx = dataset.split_frame_indices(frames["episode_id"], episodes, "test")
    mask = frames["height_mask"][idx].astype(np.float32)
    raw = np.where(mask > 0, grid.clip_heights(frames["height_raw"][idx]), 0.0).astype(np.float32)
    d = {"raw_height": raw,
         "mask": mask, "gt_height": grid.clip_heights(frames["height_gt"][idx])}
    variant = json.loads((run / "config.json").read_text())["variants"][0]
    apply_fn, params, _ = unet.load_unet(run / "unet" / variant)
    pred = predict(apply_fn, params, d, 256)
    return variant, 100 * np.abs(pred - d["gt_height"]).mean(axis=(1, 2))


runs = [tuple(Path(p) for p in a.split(":")) for a in sys.argv[1:]]
_, base = per_frame_mae(*runs[0])
print(f"| run | variant | test MAE cm | diff vs {runs[0][0].name} cm | p Wilcoxon |")
print("| --- | --- | --- | --- | --- |")
for run, data in runs:
    variant, mae = per_frame_mae(run, data)
    r = unet_analysis.paired_test(mae, base)
    print(f"| {run.name} | {variant} | {mae.mean():.2f} | {r['mean_diff']:+.2f} | {r['p_wilcoxon']:.1e} |")
