"""Stage 03's evaluation and report: per-frame test metrics, the loss-ablation table in the paper's units beside
the paper's numbers (Table III), the reconstruction figure (titled by what its frames really show), and the
single-frame inference latency (a timing: it goes to run_info/)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import stage_io as sio
from gaphl.perception import unet
from gaphl.sim.grid import HEIGHTMAP_SHAPE

FIELDS = ("raw_height", "mask", "gt_height")  # the U-Net's inputs and target, as stage 03's splits name them

PAPER_TABLE = {  # Table "Ablation of loss terms": (BCE, Dice x1e-2, MAE cm) as (mean, std)
    "ours": ((0.08, 0.03), (1.81, 0.31), (2.64, 0.12)),
    "only_dice": ((0.62, 0.25), (2.03, 0.29), (2.98, 0.18)),
    "only_bce": ((0.18, 0.08), (2.15, 0.21), (2.91, 0.18)),
    "no_edge": ((0.41, 0.24), (2.79, 0.04), (3.58, 0.22)),
}
PAPER_NAMES = {"ours": "Ours", "only_dice": "only-Dice", "only_bce": "only-BCE", "no_edge": "w/o edge branch"}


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


def render_report(args, source: str, splits: dict, table: dict, per_type: dict) -> str:
    """The markdown report of stage 03 (``args``: its Args; ``source``: which data, with no run-specific path).

    Timings (inference latency, steps/s) are not in it: they go to the stage's ``run_info/`` (unhashed)."""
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
    lines += ["", "Single-frame inference latency: see the stage's run_info/latency.json (paper: ~11 ms on a Jetson "
              "Orin NX).", "", "![reconstruction](reconstruction.png)", ""]
    return "\n".join(lines)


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


RELIEF_MIN_M = 0.04  # a frame "shows" stairs or a gap when its ground truth has a height jump at least this big
MIN_COLOUR_RANGE_M = 0.2  # the reconstruction figure's colour scale spans at least this much height


def pick_reconstruction_examples(d: dict, type_names: tuple[str, ...]) -> list[tuple[str, int]]:
    """Three distinct test frames for the reconstruction figure, with titles that say what they show.

    Wanted: frontal stairs (height changes along x, forward), a gap, side-facing stairs (changes along y). A
    wanted kind that the split does not hold (no frame of that terrain type with a jump >= ``RELIEF_MIN_M``) is
    replaced by the remaining frame with the most relief, titled by its terrain type and ``(flat)`` if it has
    none, so a title never promises terrain the frame does not show.
    """
    gt = np.asarray(d["gt_height"])
    jump_x = np.abs(np.diff(gt, axis=1)).max(axis=(1, 2), initial=0.0)  # along ix (forward)
    jump_y = np.abs(np.diff(gt, axis=2)).max(axis=(1, 2), initial=0.0)  # along iy (lateral)
    relief = np.maximum(jump_x, jump_y)
    names = np.array([type_names[t] for t in d["terrain_type"]]).astype(str)
    stairs, gaps = np.char.find(names, "stairs") >= 0, np.char.find(names, "gap") >= 0
    wanted = (("frontal stairs", stairs & (jump_x >= RELIEF_MIN_M) & (jump_x >= jump_y), jump_x),
              ("gap", gaps & (relief >= RELIEF_MIN_M), relief),
              ("side-facing stairs", stairs & (jump_y >= RELIEF_MIN_M) & (jump_y > jump_x), jump_y))
    picks: list[tuple[str, int]] = []
    used: set[int] = set()
    for label, ok, score in wanted:
        cand = [i for i in np.flatnonzero(ok) if i not in used]
        if cand:
            i = int(max(cand, key=lambda j: score[j]))
            picks.append((f"{label} ({names[i]})", i))
        else:
            rest = [i for i in range(len(gt)) if i not in used] or list(range(len(gt)))
            i = int(max(rest, key=lambda j: relief[j]))
            flat = relief[i] < RELIEF_MIN_M and "flat" not in names[i]
            shown = names[i] + (" (flat here)" if flat else "")
            picks.append((f"no {label} in the test split; {shown}", i))
        used.add(picks[-1][1])
    return picks


def reconstruction_figure(path, d: dict, type_names: tuple[str, ...], apply_fn, params, config) -> None:
    """Raw / reconstructed / ground truth for the frames of ``pick_reconstruction_examples`` (stage 03)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = pick_reconstruction_examples(d, type_names)
    idx = np.array([i for _, i in picks])
    pred, _ = apply_fn(params, jnp.asarray(d["raw_height"][idx]), jnp.asarray(d["mask"][idx]))
    pred = np.asarray(pred)
    fig, axes = plt.subplots(len(picks), 3, figsize=(9, 3 * len(picks)), constrained_layout=True, squeeze=False)
    for r, (label, i) in enumerate(picks):
        gt = d["gt_height"][i]
        raw = np.where(d["mask"][i] > 0, d["raw_height"][i], np.nan)
        vmin, vmax = float(gt.min()), float(gt.max())
        if vmax - vmin < MIN_COLOUR_RANGE_M:  # a flat frame: a centimetre-wide colour scale would show noise only
            mid = 0.5 * (vmin + vmax)
            vmin, vmax = mid - MIN_COLOUR_RANGE_M / 2, mid + MIN_COLOUR_RANGE_M / 2
        for c, (title, img) in enumerate((("raw", raw), ("reconstructed", pred[r]), ("ground truth", gt))):
            ax = axes[r, c]
            # rows = ix (back -> front) shown bottom -> top; columns = iy shown left side on the left
            im = ax.imshow(img[:, ::-1], origin="lower", vmin=vmin, vmax=vmax, cmap="viridis")
            mae = f" (MAE {100 * np.abs(pred[r] - gt).mean():.1f} cm)" if c == 1 else ""
            ax.set_title(f"{title}{mae}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[r, 0].set_ylabel(label.replace("; ", ";\n"), fontsize=8)
        fig.colorbar(im, ax=axes[r, :], shrink=0.8, label="terrain_z - base_z (m)")
    fig.suptitle(f"U-Net reconstruction ({config.variant}); up = forward, left = robot's left")
    sio.save_figure(fig, path, dpi=110)
