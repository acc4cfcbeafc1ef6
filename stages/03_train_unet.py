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
  ``report/curves.png``          validation MAE over the steps of every run
  ``config.json``, ``metrics.json``, ``publish.json``; ``run_info/`` (unhashed): TensorBoard logs, steps/s,
  single-frame inference latency, ``reconstruction_published.md`` (the report + the machine, commit, command)
Run by run (``gaphl.perception.unet_runs``): each (variant, seed) is finished into ``--checkpoint-dir``
(default ``<out-dir>/checkpoints``, removed when complete; the runner passes its per-cache-key resume dir,
pipeline.yaml ``resumable: true``) as it goes; with ``--resume`` the finished ones are taken from there and a
stopped one continues from its last evaluation. ``--max-minutes`` stops at the next evaluation: the report of
the finished runs (naming the missing ones) is written and the stage exits 75, so the runner caches nothing
and ``python -m gaphl.pipeline run --stage 03 --max-minutes M`` again continues.
The U-Net folder's metadata carries the dataset's camera (``extra.camera``), which stages 04/05 read.
``publish.json`` lists the report, its two figures and ``run_info/latency.md`` (as
``reconstruction_latency.md``) for the runner's ``--publish`` (into ``unet.publish_dir``); ``--publish-dir
DIR`` copies them when run by hand. Data columns and training loop: ``gaphl.perception.unet_training``; test
metrics, tables and figures: ``gaphl.perception.unet_report``.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np

from gaphl.core import stage_io as sio
from gaphl.deploy import export
from gaphl.perception import unet, unet_runs, unet_training
from gaphl.perception.unet_report import breakdown_context, write_report


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    dataset_dir: Path | None = None
    """Stage 02's dataset folder (depth.mcap + splits.json)."""
    extra_train_dataset_dirs: tuple[Path, ...] = ()
    """More stage-02 dataset folders (the same camera) whose every frame joins the training split; validation
    and test stay --dataset-dir's. A departure from the paper's 10 k frames (README, "Departures from the
    paper"): the training-set size setting of issue #32. Default none (the paper)."""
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
    level_channel: bool = False
    """Give the network the frame's absolute level as a third input channel (gaphl.unet.UNetConfig; issue
    #32: the per-frame offset of the camera model that centring hides). Default off (the paper names no
    normalization)."""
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
    plateau_rel_improvement: float = 0.0
    """Stopping rule: stop a run when its best val MAE of the last ``plateau_window_fraction * num_steps``
    steps is not this much (relative) below the best before (checked at every evaluation; 0: train to
    num_steps)."""
    plateau_window_fraction: float = 0.25
    """The stopping rule's window, a fraction of num_steps (the step cap)."""
    publish_dir: str = ""
    """If non-empty, copy the report (reconstruction.md, its figures, the latency) into this folder."""
    checkpoint_dir: Path | None = None
    """Finished runs and the running one's state (gaphl.perception.unet_runs); default
    <out-dir>/checkpoints."""
    resume: bool = False
    """Take the finished runs from --checkpoint-dir and continue a stopped one (else start over)."""
    max_minutes: float = 0.0
    """Stop at the next evaluation after this many minutes, write the report of the finished runs, exit 75."""


# the Args that do not change what a finished run holds (not part of the checkpoint folder's identity)
NOT_IDENTITY = ("out_dir", "checkpoint_dir", "resume", "max_minutes", "publish_dir", "variants", "seeds",
                "near_edge_width_cells", "extra_train_dataset_dirs")  # extra data: by checksum, in "dataset"
# settings added after checkpoint folders were written: at these values (their defaults) they are left out of
# the identity, so that those folders continue
ADDED_AT_DEFAULT = {"level_channel": False}


def run_identity(args: Args) -> dict:
    """The settings every run of a checkpoint folder shares (``unet_runs.RunStore``'s identity, less the
    dataset)."""
    return {k: v for k, v in dataclasses.asdict(args).items()
            if k not in NOT_IDENTITY and not (k in ADDED_AT_DEFAULT and v == ADDED_AT_DEFAULT[k])}


def main(args: Args) -> int:
    for v in args.variants:
        sio.require(v in unet.VARIANTS, f"unknown --variants {v!r} (choose from {unet.VARIANTS})",
                    fix="pass --variants " + " ".join(unet.VARIANTS))
    over_budget = unet_runs.deadline(args.max_minutes)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    sio.write_config(args.out_dir, args)
    report_dir = sio.fresh_output_dir(args.out_dir / "report")
    splits, type_names, source, camera_meta = unet_training.load_splits(
        args.dataset_dir, args.synthetic_frames, args.edge_jump_threshold_m, args.extra_train_dataset_dirs)
    print("frames: " + ", ".join(f"{s} {len(d['gt_height'])}" for s, d in splits.items())
          + f"; edge cells {100 * splits['train']['edge_target'].mean():.1f} %")
    centre_m = float(np.mean(splits["train"]["gt_height"]))
    ctx = breakdown_context(splits["test"], args.near_edge_width_cells, centre_m)
    configs = {v: unet.UNetConfig(features=args.features, variant=v, lambda_edge=args.lambda_edge,
                                  height_scale_m=args.height_scale_m, default_centre_m=centre_m,
                                  edge_jump_threshold_m=args.edge_jump_threshold_m,
                                  height_edge_weight=args.height_edge_weight,
                                  level_channel=args.level_channel) for v in args.variants}
    identity = run_identity(args)
    checkpoint_dir = args.checkpoint_dir or args.out_dir / "checkpoints"
    store = unet_runs.RunStore(checkpoint_dir, {**identity, "dataset": source}, resume=args.resume)
    train_kwargs = {k: getattr(args, k) for k in (
        "num_steps", "batch_size", "learning_rate", "weight_decay", "flip_augment", "eval_every",
        "eval_batch_size", "plateau_rel_improvement", "plateau_window_fraction")}
    # ---- ALGO LOGIC: every (variant, seed) trained (or taken from the checkpoint folder), tested and saved
    finished, missing = unet_runs.train_runs(
        store, args.variants, args.seeds, configs, splits, ctx,
        {**train_kwargs, "run_info_dir": sio.run_info_dir(args.out_dir)}, args.eval_batch_size,
        {"dataset": source, "num_steps": args.num_steps, "camera": camera_meta}, over_budget)
    if not finished:
        print(f"--max-minutes reached before any run finished; {len(missing)} runs left in {checkpoint_dir}")
        return unet_runs.STOPPED_EXIT_CODE
    # ---- the declared outputs, from the finished runs: U-Net folders (a variant's first finished seed at
    # unet/<variant>/, every seed under seed_<s>/ when several are asked for) and the curves
    results, best_models, error_maps = {}, {}, {}
    sio.fresh_output_dir(args.out_dir / "unet")
    for run in finished:
        folder = args.out_dir / "unet" / run.variant
        if run.variant not in best_models:
            shutil.copytree(run.unet_dir, folder, dirs_exist_ok=True)
            best_models[run.variant] = unet.load_unet(folder)
            error_maps[run.variant] = run.error_map()
        if len(args.seeds) > 1:
            shutil.copytree(run.unet_dir, folder / f"seed_{run.seed}")
        results.setdefault(run.variant, {"per_seed": [], "seeds": []})["per_seed"].append(run.frames())
        results[run.variant]["seeds"].append(run.seed)
        curve = report_dir / "curves" / f"{unet_runs.run_name(run.variant, run.seed)}.jsonl"
        curve.parent.mkdir(exist_ok=True)
        curve.write_text(run.curve_text())

    # -------------------------------------------------------------------------------------------------
    # Report
    # -------------------------------------------------------------------------------------------------
    runs = {"finished": [r.summary() for r in finished], "missing": [unet_runs.run_name(*m) for m in missing]}
    latency = write_report(args, report_dir, source, splits, type_names, results, ctx, best_models,
                           error_maps, export.onnx_latency_ms, runs)
    if args.publish_dir:
        written = sio.publish(args.out_dir, Path(args.publish_dir))
        print(f"published {', '.join(str(p) for p in written)}")
    print(f"report: {report_dir / 'reconstruction.md'} (figures beside it); single-frame inference median "
          f"{latency['jax']['median_ms']:.2f} ms (jax, {latency['jax']['device']}), "
          f"{latency['onnxruntime_cpu']['median_ms']:.2f} ms (onnxruntime CPU)", flush=True)
    if missing:
        print(f"stopped with {len(finished)} of {len(finished) + len(missing)} runs finished; the same "
              f"command with --resume --checkpoint-dir {checkpoint_dir} continues", flush=True)
        return unet_runs.STOPPED_EXIT_CODE
    if args.checkpoint_dir is None:
        shutil.rmtree(checkpoint_dir, ignore_errors=True)  # not a declared output; only needed to resume
    return 0


if __name__ == "__main__":
    sio.run(main, Args)
