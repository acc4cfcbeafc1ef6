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
DIR`` copies them when run by hand.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tensorboardX import SummaryWriter

from gaphl.core import rotations
from gaphl.core import stage_io as sio
from gaphl.deploy import export
from gaphl.perception import dataset, unet
from gaphl.perception.unet_analysis import cell_error_sums, mean_error_map_cm, offset_free_mae_cm
from gaphl.perception.unet_report import FIELDS, breakdown_context, evaluate, predict, summarize, write_report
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
    """-> ({split: {raw_height, mask, gt_height (N,25,17), terrain_type, terrain_level (N,) int, yaw_rad (N,)}
    (+ depth_m (N,H,W) in test)}, type names,
    the data's name (no path: ``stage 02 dataset <mcap sha256 prefix>``), the dataset's camera or None)."""
    if args.synthetic_frames > 0:
        d = unet.synthetic_frames(np.random.default_rng(12345), args.synthetic_frames)
        n = args.synthetic_frames
        d["terrain_level"] = np.zeros(n, np.int32)
        cut = {"train": slice(0, int(0.8 * n)), "val": slice(int(0.8 * n), int(0.9 * n)),
               "test": slice(int(0.9 * n), n)}
        splits = {s: {k: v[c] for k, v in d.items()} for s, c in cut.items()}
        return splits, unet.SYNTHETIC_TERRAIN_TYPES, f"synthetic ({n} frames)", None
    sio.require(args.dataset_dir is not None,
                "pass --dataset-dir (stage 02's dataset/) or --synthetic-frames N",
                fix=sio.rerun_command("03_train_unet"))
    frames, meta, episodes = sio.load_input(dataset.load_dataset_dir, args.dataset_dir, "02_collect_depth")
    sums = json.loads((args.dataset_dir / dataset.CHECKSUMS_FILE).read_text())
    source = f"stage 02 dataset {sums[dataset.DATASET_FILE][:12]}"
    q = frames["base_quat_wxyz"]
    yaw = rotations.quat_yaw(q.T)
    columns = {"raw_height": frames["height_raw"], "mask": frames["height_mask"].astype(np.float32),
               "gt_height": frames["height_gt"], "terrain_type": frames["terrain_type"].astype(np.int32),
               "terrain_level": frames["terrain_level"].astype(np.int32), "yaw_rad": yaw.astype(np.float32)}
    splits = {}
    for name in ("train", "val", "test"):
        idx = dataset.split_frame_indices(frames["episode_id"], episodes, name)
        splits[name] = {k: v[idx] for k, v in columns.items()}
    test_idx = dataset.split_frame_indices(frames["episode_id"], episodes, "test")
    splits["test"]["depth_m"] = frames["depth_m"][test_idx]
    names = tuple(meta["terrain_type_names"])
    max_type = int(frames["terrain_type"].max(initial=0))
    if len(names) <= max_type:  # unlabeled types: name them by their index
        names = names + tuple(str(i) for i in range(len(names), max_type + 1))
    return splits, names, source, (meta.get("config") or {}).get("camera")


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
    for variant in args.variants:
        config = unet.UNetConfig(features=args.features, variant=variant, lambda_edge=args.lambda_edge,
                                 height_scale_m=args.height_scale_m,
                                 default_centre_m=float(np.mean(splits["train"]["gt_height"])),
                                 edge_jump_threshold_m=args.edge_jump_threshold_m,
                                 height_edge_weight=args.height_edge_weight)
        apply_fn, metrics_fn = unet.make_apply_fn(config), unet.make_metrics_fn(config)
        per_seed = []
        for seed in args.seeds:
            params, curve_path = train_one(args, config, splits, seed, metrics_fn)
            frames = evaluate(metrics_fn, params, test, args.eval_batch_size)
            pred = predict(apply_fn, params, test, args.eval_batch_size)
            frames["cells"] = cell_error_sums(pred, test["gt_height"], ctx["groups"])
            frames["offset_free_mae_cm"] = offset_free_mae_cm(pred, test["gt_height"])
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
                           error_maps,
                           export.onnx_latency_ms)
    if args.publish_dir:
        written = sio.publish(args.out_dir, Path(args.publish_dir))
        print(f"published {', '.join(str(p) for p in written)}")
    print(f"report: {report_dir / 'reconstruction.md'} (figures beside it); single-frame inference median "
          f"{latency['jax']['median_ms']:.2f} ms (jax, {latency['jax']['device']}), "
          f"{latency['onnxruntime_cpu']['median_ms']:.2f} ms (onnxruntime CPU)", flush=True)

# ----------------------------------------------------------------------------------------------------------
# ALGO LOGIC: training (device-resident data, chunks of steps in lax.scan)
# ----------------------------------------------------------------------------------------------------------
def train_one(args: Args, config: unet.UNetConfig, splits: dict, seed: int, metrics_fn) -> tuple[dict, Path]:
    key = jax.random.PRNGKey(seed)
    key, init_key = jax.random.split(key)
    params = unet.init_params(config, init_key)
    schedule = optax.warmup_cosine_decay_schedule(0.0, args.learning_rate, max(1, args.num_steps // 20),
                                                  max(2, args.num_steps), args.learning_rate * 0.05)
    optimizer = optax.chain(optax.clip_by_global_norm(1.0),
                            optax.adamw(schedule, weight_decay=args.weight_decay))
    opt_state = optimizer.init(params)
    step_fn = unet.make_train_step(config, optimizer)
    train = {k: jnp.asarray(splits["train"][k]) for k in (*FIELDS, "edge_target")}
    num_train = train["gt_height"].shape[0]

    @jax.jit
    def train_step(params, opt_state, key, train):
        """One step on a random batch (with a random left-right flip of every map)."""
        k_idx, k_flip = jax.random.split(key)
        idx = jax.random.randint(k_idx, (args.batch_size,), 0, num_train)
        flip = jax.random.bernoulli(k_flip, 0.5 if args.flip_augment else 0.0, (args.batch_size, 1, 1))
        batch = {n: jnp.where(flip, v[idx][:, :, ::-1], v[idx]) for n, v in train.items()}
        return step_fn(params, opt_state, batch)

    def train_chunk(params, opt_state, key, num_active):
        """``num_active`` steps of ``train_step`` (step i uses the i-th of ``chunk`` keys split from ``key``).

        A Python loop over one jitted step, not a ``lax.scan``: XLA:CPU runs the convolutions inside a while
        loop ~18x slower (measured on the 2-core CPU: 3.2 s vs 0.18 s per step); on a GPU the per-step
        dispatch costs well under a millisecond. ``train`` is an argument of the jitted step, not a closure,
        so the training split is not baked into the program as constants. Losses stay on the device until the
        chunk ends."""
        keys = jax.random.split(key, chunk)
        loss_sum, aux_sum = jnp.float32(0.0), None
        for i in range(num_active):
            params, opt_state, loss, aux = train_step(params, opt_state, keys[i], train)
            loss_sum = loss_sum + loss
            aux_sum = aux if aux_sum is None else jax.tree_util.tree_map(jnp.add, aux_sum, aux)
        aux_mean = jax.tree_util.tree_map(lambda x: x / num_active, aux_sum)
        return params, opt_state, loss_sum / num_active, aux_mean

    curve_dir = args.out_dir / "report" / "curves"
    curve_dir.mkdir(parents=True, exist_ok=True)
    curve_path = curve_dir / f"{config.variant}_seed{seed}.jsonl"
    # TensorBoard event files carry the time and host in their names: run-specific, so in run_info/ (unhashed)
    writer = SummaryWriter(str(sio.run_info_dir(args.out_dir) / "tb" / f"{config.variant}_seed{seed}"))
    speed_log = (sio.run_info_dir(args.out_dir) / f"steps_per_s_{config.variant}_seed{seed}.jsonl").open("w")
    best_mae, best_params = np.inf, params
    chunk = max(1, min(args.eval_every, args.num_steps))
    t0, done = time.time(), 0
    sio.compiling(f"the U-Net training step ({config.variant}, batch {args.batch_size}, features "
                  f"{list(config.features)})", "10 s")
    with curve_path.open("w") as log, speed_log:
        for _ in range(0, args.num_steps, chunk):
            n = min(chunk, args.num_steps - done)
            key, sub = jax.random.split(key)
            params, opt_state, loss, aux = train_chunk(params, opt_state, sub, n)
            done += n
            loss = float(loss)
            if not np.isfinite(loss):
                raise SystemExit(f"03_train_unet: loss became {loss} at step {done} ({config.variant}, "
                                 f"seed {seed}); lower --learning-rate")
            val = evaluate(metrics_fn, params, splits["val"], args.eval_batch_size)
            val_dice = unet.dice_from_sums(val["dice_intersection"].sum(), val["dice_sum_probs"].sum(),
                                           val["dice_sum_targets"].sum())
            row = {"step": done, "loss": loss, **{k: float(v) for k, v in aux.items()},
                   "val_mae_cm": float(val["mae_cm"].mean()), "val_bce": float(val["bce"].mean()),
                   "val_dice": float(val_dice)}
            steps_per_s = done / (time.time() - t0)
            log.write(json.dumps(row) + "\n")
            speed_log.write(json.dumps({"step": done, "steps_per_s": steps_per_s}) + "\n")
            for k, v in {**row, "steps_per_s": steps_per_s}.items():
                if k != "step":
                    writer.add_scalar(k, v, done)
            if row["val_mae_cm"] < best_mae:
                best_mae, best_params = row["val_mae_cm"], params
            print(f"[{config.variant} seed {seed}] step {done}/{args.num_steps} loss {loss:.4f} val MAE "
                  f"{row['val_mae_cm']:.2f} cm  {steps_per_s:.1f} steps/s", flush=True)
    writer.close()
    return best_params, curve_path


if __name__ == "__main__":
    sio.run(main, Args)
