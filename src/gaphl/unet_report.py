"""Stage 03's evaluation and report: per-frame test metrics, the loss-ablation table in the paper's units beside
the paper's numbers (Table III), and the single-frame inference latency (a timing: it goes to run_info/)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from gaphl import unet
from gaphl.grid import HEIGHTMAP_SHAPE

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
