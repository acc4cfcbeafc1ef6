"""Stage 03: train the U-Net height-map reconstructor and its loss ablation (paper Sec. III-E, Table III).

Inputs:  ``--dataset-dir`` = stage 02's ``dataset/`` (``depth.mcap`` + ``splits.json``, read by
         gaphl.dataset),
         or ``--synthetic-frames N`` (> 0) to train on ``gaphl.unet.synthetic_frames`` instead (no simulator).
Outputs (under ``--out-dir``):
  ``unet/<variant>/``            self-describing U-Net folder (``gaphl.unet.load_unet``) of the first seed
  ``unet/<variant>/seed_<s>/``   every seed's folder when more than one seed is trained
  ``report/reconstruction.md``   test-split table (overall + per terrain type) beside the paper's numbers
  ``report/reconstruction.png``  depth / raw / reconstructed / ground truth / edge map: frontal stairs, gap,
                                 side-facing stairs (titled by what the chosen frames really show:
                                 ``gaphl.unet_report``)
  ``report/error_map.png``       mean |error| per cell of every variant and both baselines, occlusion rate per
                                 cell
  ``report/curves/``             ``<variant>_seed<s>.jsonl`` (loss and validation metrics per evaluation)
  ``config.json``, ``metrics.json``, ``publish.json``; ``run_info/`` (unhashed): TensorBoard logs, steps/s,
  single-frame inference latency
The U-Net folder's metadata carries the dataset's camera (``extra.camera``), which stages 04/05 read.
``publish.json`` lists the report, its two figures and ``run_info/latency.md`` (as
``reconstruction_latency.md``) for the runner's ``--publish`` (into ``unet.publish_dir``); ``--publish-dir
DIR`` copies them when run by hand. Data columns and training loop: ``gaphl.perception.unet_training``; test
metrics, tables and figures: ``gaphl.perception.unet_report``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from gaphl.core import stage_io as sio
from gaphl.deploy import export
from gaphl.perception import dataset, unet, unet_training
from gaphl.perception.unet_analysis import mean_error_map_cm
from gaphl.perception.unet_report import FIELDS, breakdown_context, score_frames, summarize, write_report
from gaphl.sim import grid
from gaphl.sim.grid import HEIGHTMAP_SHAPE


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    dataset_dir: Path | None = None
    """Stage 02's dataset folder (depth.mcap + splits.json)."""
    synthetic_frames: int = 0
    """If > 0: ignore --dataset-dir and use this many synthetic frames (split 80/10/10), for tests."""
    variants: tuple[str, ...] = ("ours", "only_dice", "only_bce", "no_edge")
    """Loss variants to train: any of ours, only_dice, only_bce, no_edge."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds per variant; with > 1 seed the table's +- is over seeds, else over test batches."""
    features: tuple[int, ...] = (16, 32, 64)
    """U-Net channels per level, finest first."""
    lambda_edge: float = 0.5
    """Weight of the edge loss against the normalized L1 height loss."""
    height_scale_m: float = 0.1
    """Normalization scale of heights (network units = metres / this)."""
    edge_jump_threshold_m: float = 0.04
    """Sobel height-jump threshold of the edge targets (metres)."""
    height_edge_weight: float = 0.0
    """L1 weight of edge-target cells is 1 + this (0: the paper's plain L1; gaphl.unet.UNetConfig)."""
    num_steps: int = 4000
    """Optimizer steps per (variant, seed)."""
    batch_size: int = 64
    """Frames per optimizer step."""
    learning_rate: float = 2e-3
    """Peak AdamW learning rate (warm-up 5 %, cosine decay to 5 %)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    flip_augment: bool = True
    """Mirror frames left/right (iy -> 16 - iy) with probability 0.5 during training."""
    eval_every: int = 250
    """Evaluate on the validation split every this many steps; the best-validation-MAE weights are kept."""
    eval_batch_size: int = 256
    """Frames per evaluation batch (the per-batch spread gives the table's +- with one seed)."""
    near_edge_width_cells: int = 1
    """Error breakdown: a cell is near-edge within this many cells (Chebyshev) of an edge-target cell."""
    publish_dir: str = ""
    """If non-empty, copy the report (reconstruction.md, its figures, the latency) into this folder."""


# ----------------------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------------------


def load_splits(args: Args) -> tuple[dict[str, dict[str, np.ndarray]], tuple[str, ...], str, dict | None]:
    """-> ({split: columns (``gaphl.perception.unet_training``)}, terrain type names, the data's name (no
    path: ``stage 02 dataset <mcap sha256 prefix>``), the dataset's camera or None)."""
    if args.synthetic_frames > 0:
        splits, names = unet_training.synthetic_splits(args.synthetic_frames)
        return splits, names, f"synthetic ({args.synthetic_frames} frames)", None
    sio.require(args.dataset_dir is not None,
                "pass --dataset-dir (stage 02's dataset/) or --synthetic-frames N",
                fix=sio.rerun_command("03_train_unet"))
    frames, meta, episodes = sio.load_input(dataset.load_dataset_dir, args.dataset_dir, "02_collect_depth")
    sums = json.loads((args.dataset_dir / dataset.CHECKSUMS_FILE).read_text())
    splits, names = unet_training.dataset_splits(frames, meta, episodes)
    camera_meta = (meta.get("config") or {}).get("camera")
    return splits, names, f"stage 02 dataset {sums[dataset.DATASET_FILE][:12]}", camera_meta


def validate_split(name: str, d: dict[str, np.ndarray], source: str) -> dict[str, np.ndarray]:
    """Check shapes / finiteness, zero the holes; raise naming the split, the field and the fix."""
    for k in FIELDS:
        if k not in d or d[k].shape[1:] != HEIGHTMAP_SHAPE:
            raise sio.ExpectedError(f"{source} split {name!r}: field {k!r} missing or not (N, 25, 17); "
                             f"re-run stage 02_collect_depth")
    if len(d["gt_height"]) == 0:
        raise sio.ExpectedError(f"{source} split {name!r} is empty; collect more episodes in stage 02")
    if not np.all(np.isfinite(d["gt_height"])):
        raise sio.ExpectedError(f"{source} split {name!r}: gt_height has NaN/inf; re-run stage 02")
    mask = (np.asarray(d["mask"]) > 0.5).astype(np.float32)
    raw = np.where(mask > 0, np.nan_to_num(np.asarray(d["raw_height"], np.float32), nan=0.0), 0.0)
    if not np.all(np.isfinite(raw)):
        raise sio.ExpectedError(f"{source} split {name!r}: raw_height has inf on valid cells; "
                                "re-run stage 02")
    # heights in the policy's clipped range (grid.HEIGHT_RANGE_M); datasets from before the clip are mapped
    # into it here (idempotent for newer ones). The raw map's calibration bias may push a valid cell just past
    # a bound.
    raw = np.where(mask > 0, grid.clip_heights(raw), 0.0)
    out = dict(d)
    out.update(raw_height=raw.astype(np.float32), mask=mask,
               gt_height=grid.clip_heights(np.asarray(d["gt_height"], np.float32)))
    return out


def main(args: Args) -> None:
    for v in args.variants:
        sio.require(v in unet.VARIANTS, f"unknown --variants {v!r} (choose from {unet.VARIANTS})",
                    fix="pass --variants " + " ".join(unet.VARIANTS))
    args.out_dir.mkdir(parents=True, exist_ok=True)
    sio.write_config(args.out_dir, args)
    report_dir = sio.fresh_output_dir(args.out_dir / "report")
    raw_splits, type_names, source, camera_meta = load_splits(args)
    splits = {s: validate_split(s, raw_splits[s], source) for s in ("train", "val", "test")}
    for d in splits.values():
        d["edge_target"] = unet.edge_targets(d["gt_height"], args.edge_jump_threshold_m)
    print("frames: " + ", ".join(f"{s} {len(d['gt_height'])}" for s, d in splits.items())
          + f"; edge cells {100 * splits['train']['edge_target'].mean():.1f} %")

    test = splits["test"]
    ctx = breakdown_context(test, args.near_edge_width_cells, float(np.mean(splits["train"]["gt_height"])))
    results: dict[str, dict] = {}  # variant -> {"per_seed": [per-frame metrics + "cells" of each seed]}
    best_models: dict[str, tuple] = {}
    error_maps: dict[str, np.ndarray] = {}
    # ---- ALGO LOGIC: every (variant, seed) trained, tested on the test split and saved
    for variant in args.variants:
        config = unet.UNetConfig(features=args.features, variant=variant, lambda_edge=args.lambda_edge,
                                 height_scale_m=args.height_scale_m,
                                 default_centre_m=float(np.mean(splits["train"]["gt_height"])),
                                 edge_jump_threshold_m=args.edge_jump_threshold_m,
                                 height_edge_weight=args.height_edge_weight)
        apply_fn, metrics_fn = unet.make_apply_fn(config), unet.make_metrics_fn(config)
        per_seed = []
        for seed in args.seeds:
            params = unet_training.train(
                config, splits, seed, metrics_fn, num_steps=args.num_steps, batch_size=args.batch_size,
                learning_rate=args.learning_rate, weight_decay=args.weight_decay,
                flip_augment=args.flip_augment, eval_every=args.eval_every,
                eval_batch_size=args.eval_batch_size,
                curve_path=report_dir / "curves" / f"{variant}_seed{seed}.jsonl",
                run_info_dir=sio.run_info_dir(args.out_dir))
            frames, pred = score_frames(apply_fn, metrics_fn, params, test, ctx["groups"],
                                        args.eval_batch_size)
            extra = {"variant": variant, "seed": seed, "test_mae_cm": float(frames["mae_cm"].mean()),
                     "dataset": source, "num_steps": args.num_steps, "camera": camera_meta}
            if seed == args.seeds[0]:
                unet.save_unet(args.out_dir / "unet" / variant, params, config, extra)
                best_models[variant] = (apply_fn, params, config)
                error_maps[variant] = mean_error_map_cm(pred, test["gt_height"])
            if len(args.seeds) > 1:
                unet.save_unet(args.out_dir / "unet" / variant / f"seed_{seed}", params, config, extra)
            per_seed.append(frames)
            t = summarize([frames], np.ones(len(frames["mae_cm"]), bool), len(frames["mae_cm"]))
            print(f"[{variant} seed {seed}] test MAE {t['mae_cm'][0]:.2f} cm  BCE {t['bce'][0]:.3f}  "
                  f"Dice {t['dice'][0]:.2f}e-2")
        results[variant] = {"per_seed": per_seed}

    # -------------------------------------------------------------------------------------------------
    # Report
    # -------------------------------------------------------------------------------------------------
    latency = write_report(args, report_dir, source, splits, type_names, results, ctx, best_models,
                           error_maps, export.onnx_latency_ms)
    if args.publish_dir:
        written = sio.publish(args.out_dir, Path(args.publish_dir))
        print(f"published {', '.join(str(p) for p in written)}")
    print(f"report: {report_dir / 'reconstruction.md'} (figures beside it); single-frame inference median "
          f"{latency['jax']['median_ms']:.2f} ms (jax, {latency['jax']['device']}), "
          f"{latency['onnxruntime_cpu']['median_ms']:.2f} ms (onnxruntime CPU)", flush=True)


if __name__ == "__main__":
    sio.run(main, Args)
