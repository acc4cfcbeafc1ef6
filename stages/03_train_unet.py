"""Stage 03: train the U-Net height-map reconstructor and its loss ablation (paper Sec. III-E, Table III).

Inputs:  ``--dataset-dir`` = stage 02's ``dataset/`` (``depth.mcap`` + ``splits.json``, read by gaphl.dataset),
         or ``--synthetic-frames N`` (> 0) to train on ``gaphl.unet.synthetic_frames`` instead (no simulator).
Outputs (under ``--out-dir``):
  ``unet/<variant>/``            self-describing U-Net folder (``gaphl.unet.load_unet``) of the first seed
  ``unet/<variant>/seed_<s>/``   every seed's folder when more than one seed is trained
  ``report/reconstruction.md``   test-split table (overall + per terrain type) beside the paper's numbers
  ``report/reconstruction.png``  raw / reconstructed / ground truth: frontal stairs, gap, side-facing stairs
  ``report/curves/``             ``<variant>_seed<s>.jsonl`` + TensorBoard logs
  ``config.json``, ``metrics.json``
With ``--publish-dir DIR`` (non-empty) the report and figure are also copied to ``DIR/reconstruction.md`` and
``DIR/../figures/reconstruction.png`` after success (the paper profile publishes to ``results/paper``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro
from tensorboardX import SummaryWriter
from tqdm import trange

from gaphl import dataset, grid, unet
from gaphl.cli import to_jsonable
from gaphl.grid import HEIGHTMAP_SHAPE

PAPER_TABLE = {  # Table "Ablation of loss terms": (BCE, Dice x1e-2, MAE cm) as (mean, std)
    "ours": ((0.08, 0.03), (1.81, 0.31), (2.64, 0.12)),
    "only_dice": ((0.62, 0.25), (2.03, 0.29), (2.98, 0.18)),
    "only_bce": ((0.18, 0.08), (2.15, 0.21), (2.91, 0.18)),
    "no_edge": ((0.41, 0.24), (2.79, 0.04), (3.58, 0.22)),
}
PAPER_NAMES = {"ours": "Ours", "only_dice": "only-Dice", "only_bce": "only-BCE", "no_edge": "w/o edge branch"}


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    dataset_dir: Path | None = None
    """Stage 02's dataset folder (depth.mcap + splits.json)."""
    synthetic_frames: int = 0
    """If > 0: ignore --dataset-dir and use this many synthetic frames (split 80/10/10), for tests."""
    variants: tuple[str, ...] = ("ours",)
    """Loss variants to train: any of ours, only_dice, only_bce, no_edge."""
    seeds: tuple[int, ...] = (0,)
    """Training seeds per variant; with > 1 seed the table's +- is over seeds, else over test batches."""
    features: tuple[int, ...] = (16, 32, 64)
    """U-Net channels per level, finest first."""
    lambda_edge: float = 0.5
    """Weight of the edge loss against the normalized L1 height loss."""
    height_scale_m: float = 0.1
    """Normalization scale of heights (network units = metres / this)."""
    edge_jump_threshold_m: float = 0.04
    """Sobel height-jump threshold of the edge targets (metres)."""
    num_steps: int = 3000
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
    publish_dir: str = ""
    """If non-empty, copy reconstruction.md here and reconstruction.png to <publish_dir>/../figures/."""


# ----------------------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------------------
FIELDS = ("raw_height", "mask", "gt_height")


def load_splits(args: Args) -> tuple[dict[str, dict[str, np.ndarray]], tuple[str, ...]]:
    """-> ({split: {raw_height, mask, gt_height (N,25,17), terrain_type (N,) int, yaw_rad (N,)}}, type names)."""
    if args.synthetic_frames > 0:
        d = unet.synthetic_frames(np.random.default_rng(12345), args.synthetic_frames)
        n = args.synthetic_frames
        cut = {"train": slice(0, int(0.8 * n)), "val": slice(int(0.8 * n), int(0.9 * n)), "test": slice(int(0.9 * n), n)}
        return {s: {k: v[c] for k, v in d.items()} for s, c in cut.items()}, unet.SYNTHETIC_TERRAIN_TYPES
    if args.dataset_dir is None:
        raise SystemExit("03_train_unet: pass --dataset-dir (stage 02's dataset/) or --synthetic-frames N")
    try:
        frames, meta, episodes = dataset.load_dataset_dir(str(args.dataset_dir))
    except dataset.DatasetError as e:
        raise SystemExit(f"03_train_unet: {e}") from e
    q = frames["base_quat_wxyz"]
    yaw = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
    columns = {"raw_height": frames["height_raw"], "mask": frames["height_mask"].astype(np.float32),
               "gt_height": frames["height_gt"], "terrain_type": frames["terrain_type"].astype(np.int32),
               "yaw_rad": yaw.astype(np.float32)}
    splits = {}
    for name in ("train", "val", "test"):
        idx = dataset.split_frame_indices(frames["episode_id"], episodes, name)
        splits[name] = {k: v[idx] for k, v in columns.items()}
    names = tuple(meta["terrain_type_names"])
    max_type = int(frames["terrain_type"].max(initial=0))
    if len(names) <= max_type:  # unlabeled types: name them by their index
        names = names + tuple(str(i) for i in range(len(names), max_type + 1))
    return splits, names


def validate_split(name: str, d: dict[str, np.ndarray], source: str) -> dict[str, np.ndarray]:
    """Check shapes / finiteness, zero the holes; raise naming the split, the field and the fix."""
    for k in FIELDS:
        if k not in d or d[k].shape[1:] != HEIGHTMAP_SHAPE:
            raise SystemExit(f"03_train_unet: {source} split {name!r}: field {k!r} missing or not (N, 25, 17); "
                             f"re-run stage 02_collect_depth")
    if len(d["gt_height"]) == 0:
        raise SystemExit(f"03_train_unet: {source} split {name!r} is empty; collect more episodes in stage 02")
    if not np.all(np.isfinite(d["gt_height"])):
        raise SystemExit(f"03_train_unet: {source} split {name!r}: gt_height has NaN/inf; re-run stage 02")
    mask = (np.asarray(d["mask"]) > 0.5).astype(np.float32)
    raw = np.where(mask > 0, np.nan_to_num(np.asarray(d["raw_height"], np.float32), nan=0.0), 0.0)
    if not np.all(np.isfinite(raw)):
        raise SystemExit(f"03_train_unet: {source} split {name!r}: raw_height has inf on valid cells; re-run stage 02")
    # heights in the policy's clipped range (grid.HEIGHT_RANGE_M); datasets from before the clip are mapped into
    # it here (idempotent for newer ones). The raw map's calibration bias may push a valid cell just past a bound.
    raw = np.where(mask > 0, grid.clip_heights(raw), 0.0)
    out = dict(d)
    out.update(raw_height=raw.astype(np.float32), mask=mask,
               gt_height=grid.clip_heights(np.asarray(d["gt_height"], np.float32)))
    return out


def main(args: Args) -> None:
    for v in args.variants:
        if v not in unet.VARIANTS:
            raise SystemExit(f"03_train_unet: unknown variant {v!r}; choose from {unet.VARIANTS}")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "config.json").write_text(json.dumps(to_jsonable(args), indent=2))
    report_dir = args.out_dir / "report"
    report_dir.mkdir(exist_ok=True)
    source = "synthetic" if args.synthetic_frames > 0 else str(args.dataset_dir)
    raw_splits, type_names = load_splits(args)
    splits = {s: validate_split(s, raw_splits[s], source) for s in ("train", "val", "test")}
    for d in splits.values():
        d["edge_target"] = unet.edge_targets(d["gt_height"], args.edge_jump_threshold_m)
    print("frames: " + ", ".join(f"{s} {len(d['gt_height'])}" for s, d in splits.items())
          + f"; edge cells {100 * splits['train']['edge_target'].mean():.1f} %")

    results: dict[str, dict] = {}  # variant -> {"per_seed": [...], "frames": per-frame metrics of seed 0}
    best_models: dict[str, tuple] = {}
    for variant in args.variants:
        config = unet.UNetConfig(features=args.features, variant=variant, lambda_edge=args.lambda_edge,
                                 height_scale_m=args.height_scale_m,
                                 default_centre_m=float(np.mean(splits["train"]["gt_height"])),
                                 edge_jump_threshold_m=args.edge_jump_threshold_m)
        apply_fn, metrics_fn = unet.make_apply_fn(config), unet.make_metrics_fn(config)
        per_seed = []
        for seed in args.seeds:
            params, curve_path = train_one(args, config, splits, seed, metrics_fn)
            frames = evaluate(metrics_fn, params, splits["test"], args.eval_batch_size)
            extra = {"variant": variant, "seed": seed, "test_mae_cm": float(frames["mae_cm"].mean()),
                     "dataset": source, "num_steps": args.num_steps}
            if seed == args.seeds[0]:
                unet.save_unet(args.out_dir / "unet" / variant, params, config, extra)
                best_models[variant] = (apply_fn, params, config)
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
    terrain = splits["test"]["terrain_type"]
    table = {v: summarize(r["per_seed"], np.ones_like(terrain, bool), args.eval_batch_size)
             for v, r in results.items()}
    per_type = {v: {type_names[t]: summarize(r["per_seed"], terrain == t, args.eval_batch_size)
                    for t in np.unique(terrain)} for v, r in results.items()}
    latency = cpu_latency_ms(*best_models[args.variants[0]])
    report = render_report(args, source, splits, table, per_type, latency)
    (report_dir / "reconstruction.md").write_text(report)
    figure_path = report_dir / "reconstruction.png"
    plot_figure(figure_path, splits["test"], type_names, *best_models[args.variants[0]])
    metrics = {"variants": table, "per_terrain": per_type, "latency_ms_cpu": latency,
               "num_frames": {s: int(len(d["gt_height"])) for s, d in splits.items()}, "dataset": source}
    (args.out_dir / "metrics.json").write_text(json.dumps(to_jsonable(metrics), indent=2))
    if args.publish_dir:
        pub = Path(args.publish_dir)
        (pub.parent / "figures").mkdir(parents=True, exist_ok=True)
        pub.mkdir(parents=True, exist_ok=True)
        for src, dst in ((report_dir / "reconstruction.md", pub / "reconstruction.md"),
                         (figure_path, pub.parent / "figures" / "reconstruction.png")):
            shutil.copyfile(src, dst.with_suffix(dst.suffix + ".tmp"))
            os.replace(dst.with_suffix(dst.suffix + ".tmp"), dst)
        print(f"published reconstruction.md to {pub} and the figure to {pub.parent / 'figures'}")
    print(report)


# ----------------------------------------------------------------------------------------------------------
# ALGO LOGIC: training (device-resident data, chunks of steps in lax.scan)
# ----------------------------------------------------------------------------------------------------------
def train_one(args: Args, config: unet.UNetConfig, splits: dict, seed: int, metrics_fn) -> tuple[dict, Path]:
    key = jax.random.PRNGKey(seed)
    key, init_key = jax.random.split(key)
    params = unet.init_params(config, init_key)
    schedule = optax.warmup_cosine_decay_schedule(0.0, args.learning_rate, max(1, args.num_steps // 20),
                                                  max(2, args.num_steps), args.learning_rate * 0.05)
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=args.weight_decay))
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
        dispatch costs well under a millisecond. ``train`` is an argument of the jitted step, not a closure, so
        the training split is not baked into the program as constants. Losses stay on the device until the
        chunk ends."""
        keys = jax.random.split(key, chunk)
        loss_sum, aux_sum = jnp.float32(0.0), None
        for i in range(num_active):
            params, opt_state, loss, aux = train_step(params, opt_state, keys[i], train)
            loss_sum = loss_sum + loss
            aux_sum = aux if aux_sum is None else jax.tree_util.tree_map(jnp.add, aux_sum, aux)
        return params, opt_state, loss_sum / num_active, jax.tree_util.tree_map(lambda x: x / num_active, aux_sum)

    curve_dir = args.out_dir / "report" / "curves"
    curve_dir.mkdir(parents=True, exist_ok=True)
    curve_path = curve_dir / f"{config.variant}_seed{seed}.jsonl"
    writer = SummaryWriter(str(curve_dir / "tb" / f"{config.variant}_seed{seed}"))
    best_mae, best_params = np.inf, params
    chunk = max(1, min(args.eval_every, args.num_steps))
    t0, done = time.time(), 0
    with curve_path.open("w") as log:
        for _ in trange(0, args.num_steps, chunk, desc=f"{config.variant} seed {seed}"):
            n = min(chunk, args.num_steps - done)
            key, sub = jax.random.split(key)
            params, opt_state, loss, aux = train_chunk(params, opt_state, sub, n)
            done += n
            loss = float(loss)
            if not np.isfinite(loss):
                raise SystemExit(f"03_train_unet: loss became {loss} at step {done} ({config.variant}, seed {seed}); "
                                 f"lower --learning-rate")
            val = evaluate(metrics_fn, params, splits["val"], args.eval_batch_size)
            val_dice = unet.dice_from_sums(val["dice_intersection"].sum(), val["dice_sum_probs"].sum(),
                                           val["dice_sum_targets"].sum())
            row = {"step": done, "loss": loss, **{k: float(v) for k, v in aux.items()},
                   "val_mae_cm": float(val["mae_cm"].mean()), "val_bce": float(val["bce"].mean()),
                   "val_dice": float(val_dice), "steps_per_s": done / (time.time() - t0)}
            log.write(json.dumps(row) + "\n")
            for k, v in row.items():
                if k != "step":
                    writer.add_scalar(k, v, done)
            if row["val_mae_cm"] < best_mae:
                best_mae, best_params = row["val_mae_cm"], params
            print(f"step {done} loss {loss:.4f} val MAE {row['val_mae_cm']:.2f} cm  {row['steps_per_s']:.0f} steps/s")
    writer.close()
    return best_params, curve_path


def evaluate(metrics_fn, params, d: dict, batch_size: int) -> dict[str, np.ndarray]:
    """Per-frame metrics (N,) each: mae_cm, bce, dice (fixed-size batches, last one padded: one compile)."""
    n = len(d["gt_height"])
    out: dict[str, list] = {}
    for start in range(0, n, batch_size):
        sl = slice(start, min(n, start + batch_size))
        arrays = [d[k][sl] for k in (*FIELDS, "edge_target")]
        pad = batch_size - (sl.stop - sl.start)
        arrays = [np.concatenate([a, np.repeat(a[-1:], pad, 0)]) if pad else a for a in arrays]
        m = metrics_fn(params, *arrays)
        for k, v in m.items():
            out.setdefault(k, []).append(np.asarray(v)[: sl.stop - sl.start])
    return {k: np.concatenate(v) for k, v in out.items()}


def summarize(per_seed: list[dict], select: np.ndarray, batch_size: int) -> dict[str, list[float]]:
    """{metric: [mean, std]} in table units (MAE cm, BCE, Dice x1e-2) over the selected test frames.

    With > 1 seed: mean and std over seeds of each seed's value; with one seed: over consecutive test batches
    of ``batch_size`` selected frames. Dice is pooled (sums of intersection / probabilities / targets) per group.
    """

    def values(f: dict, sel: np.ndarray) -> dict[str, float]:
        dice = unet.dice_from_sums(*(f[k][sel].sum() for k in ("dice_intersection", "dice_sum_probs",
                                                               "dice_sum_targets")))
        return {"mae_cm": float(f["mae_cm"][sel].mean()), "bce": float(f["bce"][sel].mean()),
                "dice": 100.0 * float(dice)}

    if len(per_seed) > 1:
        groups = [values(f, select) for f in per_seed]
    else:
        idx = np.flatnonzero(select)
        groups = [values(per_seed[0], idx[i:i + batch_size]) for i in range(0, len(idx), batch_size)]
    out: dict = {k: [float(np.mean([g[k] for g in groups])), float(np.std([g[k] for g in groups]))]
                 for k in ("mae_cm", "bce", "dice")}
    out["num_frames"] = int(select.sum())
    return out


def cpu_latency_ms(apply_fn, params, config, repeats: int = 200) -> dict[str, float]:
    """Jitted single-frame inference latency on the default device (median, p99), milliseconds."""
    f = jax.jit(lambda p, r, m: apply_fn(p, r, m)[0])
    raw = jnp.full((1, *HEIGHTMAP_SHAPE), -0.9, jnp.float32)
    mask = jnp.ones((1, *HEIGHTMAP_SHAPE), jnp.float32)
    f(params, raw, mask).block_until_ready()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f(params, raw, mask).block_until_ready()
        times.append(1e3 * (time.perf_counter() - t))
    return {"median_ms": float(np.median(times)), "p99_ms": float(np.percentile(times, 99)),
            "device": str(jax.devices()[0].platform)}


def render_report(args: Args, source: str, splits: dict, table: dict, per_type: dict, latency: dict) -> str:
    def pm(x: list[float], digits: int = 2) -> str:
        return f"{x[0]:.{digits}f} ± {x[1]:.{digits}f}"

    spread = "seeds" if len(args.seeds) > 1 else f"test batches of {args.eval_batch_size} frames"
    lines = [
        "# Height-map reconstruction: loss ablation (paper Table III)", "",
        f"Data: {source}; frames train {len(splits['train']['gt_height'])}, val {len(splits['val']['gt_height'])}, "
        f"test {len(splits['test']['gt_height'])}. Steps {args.num_steps}, batch {args.batch_size}, "
        f"lambda_edge {args.lambda_edge}, features {list(args.features)}, seeds {list(args.seeds)}. "
        f"Mean ± std over {spread}.", "",
        "Edge targets: Sobel height jump >= "
        f"{args.edge_jump_threshold_m * 100:.0f} cm (cells on both sides of a step). The w/o-edge variant has no "
        "edge head; its BCE/Dice are computed on a soft Sobel edge map of its predicted height.", "",
        "| Variant | BCE (ours) | BCE (paper) | Dice x1e-2 (ours) | Dice x1e-2 (paper) | MAE cm (ours) | MAE cm (paper) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for v, t in table.items():
        (pb, pd, pm_) = PAPER_TABLE[v]
        lines.append(f"| {PAPER_NAMES[v]} | {pm(t['bce'], 3)} | {pb[0]:.2f} ± {pb[1]:.2f} | {pm(t['dice'])} | "
                     f"{pd[0]:.2f} ± {pd[1]:.2f} | {pm(t['mae_cm'])} | {pm_[0]:.2f} ± {pm_[1]:.2f} |")
    lines += ["", "## Ordering", ""]
    for metric, name in (("mae_cm", "MAE"), ("bce", "BCE"), ("dice", "Dice")):
        order = sorted(table, key=lambda v: table[v][metric][0])
        paper_idx = {"bce": 0, "dice": 1, "mae_cm": 2}[metric]
        paper_order = sorted(table, key=lambda v: PAPER_TABLE[v][paper_idx][0])
        same = "same as" if order == paper_order else "differs from"
        lines.append(f"- {name}: ours {' < '.join(PAPER_NAMES[v] for v in order)} "
                     f"({same} the paper's {' < '.join(PAPER_NAMES[v] for v in paper_order)}).")
    if "ours" in table:
        mae = table["ours"]["mae_cm"][0]
        lines.append(f"- Full model test MAE {mae:.2f} cm vs the paper's 2.64 cm: "
                     f"{'better' if mae < 2.64 else 'not better'} (different data: our simulator and camera).")
    lines += ["", "## Per terrain type (test split)", "",
              "| Variant | Terrain | frames | MAE cm | BCE | Dice x1e-2 |", "| --- | --- | --- | --- | --- | --- |"]
    for v, types in per_type.items():
        for name, t in types.items():
            lines.append(f"| {PAPER_NAMES[v]} | {name} | {t['num_frames']} | {pm(t['mae_cm'])} | {pm(t['bce'], 3)} | "
                         f"{pm(t['dice'])} |")
    lines += ["", f"Single-frame jitted inference ({args.variants[0]}) on {latency['device']}: median "
              f"{latency['median_ms']:.2f} ms, p99 {latency['p99_ms']:.2f} ms (paper: ~11 ms on a Jetson Orin NX).",
              "", "![reconstruction](reconstruction.png)", ""]
    return "\n".join(lines)


def pick_examples(d: dict, type_names: tuple[str, ...]) -> list[tuple[str, int]]:
    """Frames for the figure: frontal stairs, a gap, side-facing stairs, chosen by terrain type and edge direction.

    Frontal/side is decided from the GT gradient: frontal = height changes along x (forward), side = along y.
    """
    gt = d["gt_height"]
    gx = np.abs(np.diff(gt, axis=1)).sum(axis=(1, 2))  # along ix (forward)
    gy = np.abs(np.diff(gt, axis=2)).sum(axis=(1, 2))  # along iy (lateral)
    names = np.array([type_names[t] for t in d["terrain_type"]])
    stairs = np.char.find(names.astype(str), "stairs") >= 0
    gaps = np.char.find(names.astype(str), "gap") >= 0
    picks = []
    for label, sel, score in (("frontal stairs", stairs, gx - 2 * gy), ("gap", gaps, gx + gy),
                              ("side-facing stairs", stairs, gy - 2 * gx)):
        cand = np.flatnonzero(sel)
        if len(cand) == 0:
            cand = np.arange(len(gt))
        picks.append((label, int(cand[np.argmax(score[cand])])))
    return picks


def plot_figure(path: Path, d: dict, type_names: tuple[str, ...], apply_fn, params, config) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = pick_examples(d, type_names)
    idx = np.array([i for _, i in picks])
    pred, _ = apply_fn(params, jnp.asarray(d["raw_height"][idx]), jnp.asarray(d["mask"][idx]))
    pred = np.asarray(pred)
    fig, axes = plt.subplots(3, 3, figsize=(9, 9), constrained_layout=True)
    for r, (label, i) in enumerate(picks):
        gt = d["gt_height"][i]
        raw = np.where(d["mask"][i] > 0, d["raw_height"][i], np.nan)
        vmin, vmax = float(gt.min()), float(gt.max()) + 1e-3
        for c, (title, img) in enumerate((("raw", raw), ("reconstructed", pred[r]), ("ground truth", gt))):
            ax = axes[r, c]
            # rows = ix (back -> front) shown bottom -> top; columns = iy shown left side on the left
            im = ax.imshow(img[:, ::-1], origin="lower", vmin=vmin, vmax=vmax, cmap="viridis")
            ax.set_title(f"{label}: {title}" + (f" (MAE {100 * np.abs(pred[r] - gt).mean():.1f} cm)" if c == 1 else ""),
                         fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(im, ax=axes[r, :], shrink=0.8, label="terrain_z - base_z (m)")
    fig.suptitle(f"U-Net reconstruction ({config.variant}); up = forward, left = robot's left")
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


if __name__ == "__main__":
    main(tyro.cli(Args))
