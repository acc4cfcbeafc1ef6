"""Stage 03's evaluation and report: per-frame test metrics, the loss-ablation table in the paper's units
beside the paper's numbers (Table III), the reconstruction figure (titled by what its frames really show), and
the single-frame inference latency (a timing: it goes to run_info/)."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import stage_io as sio
from gaphl.perception import unet, unet_analysis
from gaphl.sim import grid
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

    With > 1 seed: mean and std over seeds of each seed's value; with one seed: the value of all selected
    frames and the std over consecutive test batches of ``batch_size`` selected frames. Dice is pooled (sums
    of intersection / probabilities / targets) per group.
    """

    def values(f: dict, sel: np.ndarray) -> dict[str, float]:
        dice = unet.dice_from_sums(*(f[k][sel].sum() for k in ("dice_intersection", "dice_sum_probs",
                                                               "dice_sum_targets")))
        return {"mae_cm": float(f["mae_cm"][sel].mean()), "bce": float(f["bce"][sel].mean()),
                "dice": 100.0 * float(dice)}

    if len(per_seed) > 1:
        groups = [values(f, select) for f in per_seed]
        centre = {k: float(np.mean([g[k] for g in groups])) for k in ("mae_cm", "bce", "dice")}
    else:  # the value of all selected frames (not the mean of unequal batches), the spread over the batches
        idx = np.flatnonzero(select)
        groups = [values(per_seed[0], idx[i:i + batch_size]) for i in range(0, len(idx), batch_size)]
        centre = values(per_seed[0], idx)
    out: dict = {k: [centre[k], float(np.std([g[k] for g in groups]))] for k in ("mae_cm", "bce", "dice")}
    out["num_frames"] = int(select.sum())
    return out


def render_report(args, source: str, splits: dict, table: dict, per_type: dict,
                  seeds_per_variant: dict[str, int] | None = None) -> str:
    """The markdown report of stage 03 (``args``: its Args; ``source``: which data, with no run-specific
    path).

    Timings (inference latency, steps/s) are not in it: they go to the stage's ``run_info/`` (unhashed)."""
    def pm(x: list[float], digits: int = 2) -> str:
        return f"{x[0]:.{digits}f} ± {x[1]:.{digits}f}"

    batches = f"test batches of {args.eval_batch_size} frames"
    counts = set((seeds_per_variant or {}).values()) or {len(args.seeds)}
    spread = ("seeds" if min(counts) > 1 else batches) if len(counts) == 1 else (
        f"the finished seeds of each variant ({batches} where it has one)")
    lines = [
        "# Height-map reconstruction: loss ablation (paper Table III)", "",
        f"Data: {source}; frames train {len(splits['train']['gt_height'])}, val "
        f"{len(splits['val']['gt_height'])}, test {len(splits['test']['gt_height'])}. Steps "
        f"{args.num_steps}, batch {args.batch_size}, lambda_edge {args.lambda_edge}, features "
        f"{list(args.features)}, seeds {list(args.seeds)}. Mean ± std over {spread}.", "",
        "Edge targets: Sobel height jump >= "
        f"{args.edge_jump_threshold_m * 100:.0f} cm (cells on both sides of a step). The w/o-edge "
        "variant has no edge head; its BCE/Dice are computed on a soft Sobel edge map of its "
        "predicted height.", "",
        "Metrics: MAE = mean |height error| over all 425 cells of every test frame (cm); BCE = mean "
        "per-cell binary cross-entropy of the edge probability; Dice = 1 - soft Dice coefficient with the "
        "intersection and sums pooled over the whole test split (smooth 1), shown x1e-2. The paper defines "
        "neither its BCE nor its Dice (Table III: lower is better, Dice x1e-2), so only its MAE is certainly "
        "the same quantity.", "",
        "Settings behind this run and their measured effects (CPU, small scale): "
        "results/paper/reconstruction_settings.md.", "",
        "| Variant | BCE (ours) | BCE (paper) | Dice x1e-2 (ours) | Dice x1e-2 (paper) | MAE cm (ours) | MAE "
        "cm (paper) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for v, t in table.items():
        (pb, pd, pm_) = PAPER_TABLE[v]
        lines.append(f"| {PAPER_NAMES[v]} | {pm(t['bce'], 3)} | {pb[0]:.2f} ± {pb[1]:.2f} | "
                     f"{pm(t['dice'])} | {pd[0]:.2f} ± {pd[1]:.2f} | {pm(t['mae_cm'])} | {pm_[0]:.2f} ± "
                     f"{pm_[1]:.2f} |")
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
                     f"{'better' if mae < 2.64 else 'not better'} (different data: our simulator "
                     "and camera).")
    lines += ["", "## Per terrain type (test split)", "",
              "| Variant | Terrain | frames | MAE cm | BCE | Dice x1e-2 |",
              "| --- | --- | --- | --- | --- | --- |"]
    for v, types in per_type.items():
        for name, t in types.items():
            lines.append(f"| {PAPER_NAMES[v]} | {name} | {t['num_frames']} | {pm(t['mae_cm'])} | "
                         f"{pm(t['bce'], 3)} | {pm(t['dice'])} |")
    lines += ["", "Single-frame inference latency: see the stage's run_info/latency.json (paper: ~11 ms "
                  "on a Jetson "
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


# a frame "shows" stairs or a gap when its ground truth has a height jump at least this big
RELIEF_MIN_M = 0.04
MIN_COLOUR_RANGE_M = 0.2  # the reconstruction figure's colour scale spans at least this much height


def pick_reconstruction_examples(d: dict, type_names: tuple[str, ...]) -> list[tuple[str, int]]:
    """Three distinct test frames for the reconstruction figure, with titles that say what they show.

    Wanted: frontal stairs (height changes along x, forward), a gap, side-facing stairs (changes along y). A
    wanted kind that the split does not hold (no frame of that terrain type with a jump >= ``RELIEF_MIN_M``)
    is replaced by the remaining frame with the most relief, titled by its terrain type and ``(flat)`` if it
    has none, so a title never promises terrain the frame does not show.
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
    """Depth / raw / reconstructed / ground truth / edge map for the frames of
    ``pick_reconstruction_examples``.

    The edge column is the edge head's probability (``no_edge``: the soft Sobel edge of the predicted height)
    with the ground-truth edge cells outlined. ``d["depth_m"]`` (N, H, W) is optional (synthetic data has
    none)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = pick_reconstruction_examples(d, type_names)
    idx = np.array([i for _, i in picks])
    pred, logits = apply_fn(params, jnp.asarray(d["raw_height"][idx]), jnp.asarray(d["mask"][idx]))
    edge = jax.nn.sigmoid(logits) if config.edge_head else unet.soft_edge_probability(pred, config)
    pred, edge = np.asarray(pred), np.asarray(edge)
    depth = d.get("depth_m")
    fig, axes = plt.subplots(len(picks), 5, figsize=(15, 3 * len(picks)), constrained_layout=True,
                             squeeze=False)
    for r, (label, i) in enumerate(picks):
        gt = d["gt_height"][i]
        raw = np.where(d["mask"][i] > 0, d["raw_height"][i], np.nan)
        vmin, vmax = float(gt.min()), float(gt.max())
        # a flat frame: a centimetre-wide colour scale would show noise only
        if vmax - vmin < MIN_COLOUR_RANGE_M:
            mid = 0.5 * (vmin + vmax)
            vmin, vmax = mid - MIN_COLOUR_RANGE_M / 2, mid + MIN_COLOUR_RANGE_M / 2
        ax = axes[r, 0]
        if depth is not None and sio.say_if_empty(ax, depth[i].size > 0, "depth image"):
            # camera image: columns = base x (forward right), rows = base y (left on top); 0 = invalid
            ax.imshow(np.where(depth[i] > 0, depth[i], np.nan), cmap="cividis")
        else:
            sio.say_if_empty(ax, False, "depth image (synthetic data)")
        ax.set_title("depth (forward = right)", fontsize=8)
        for c, (title, img) in enumerate((("raw (holes white)", raw), ("reconstructed", pred[r]),
                                          ("ground truth", gt)), start=1):
            ax = axes[r, c]
            # rows = ix (back -> front) shown bottom -> top; columns = iy shown left side on the left
            im = ax.imshow(img[:, ::-1], origin="lower", vmin=vmin, vmax=vmax, cmap="viridis")
            mae = f" (MAE {100 * np.abs(pred[r] - gt).mean():.1f} cm)" if c == 2 else ""
            ax.set_title(f"{title}{mae}", fontsize=8)
        ax = axes[r, 4]
        ax.imshow(edge[r][:, ::-1], origin="lower", vmin=0, vmax=1, cmap="gray_r")
        ax.contour(d["edge_target"][i][:, ::-1], levels=[0.5], colors="red", linewidths=0.8)
        ax.set_title("edge probability (red: truth)", fontsize=8)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
        axes[r, 0].set_ylabel(label.replace("; ", ";\n"), fontsize=8)
        fig.colorbar(im, ax=axes[r, 1:4], shrink=0.8, label="terrain_z - base_z (m)")
    fig.suptitle(f"U-Net reconstruction ({config.variant}); maps: up = forward, left = robot's left")
    sio.save_figure(fig, path, dpi=110)


# ----------------------------------------------------------------------------------------------------------
# Error breakdown (gaphl.perception.unet_analysis): where the error is, against the two baselines
# ----------------------------------------------------------------------------------------------------------
BASELINE_NAMES = {"nearest_fill": "nearest-valid fill of the raw map",
                  "base_plane": "base plane (median raw)"}


def predict(apply_fn, params, d: dict, batch_size: int) -> np.ndarray:
    """Predicted heights (N, 25, 17) metres of ``d``'s raw maps (fixed-size batches, last one padded)."""
    return predict_batched(jax.jit(lambda p, r, m: apply_fn(p, r, m)[0]), params, d, batch_size)


def predict_batched(f, params, d: dict, batch_size: int) -> np.ndarray:
    """``f(params, raw, mask)`` (jitted, per-frame outputs) over ``d``'s raw maps in fixed-size batches (the
    last one padded with its last frame, so one program serves every batch) -> the N frames' outputs."""
    n, out = len(d["gt_height"]), []
    for start in range(0, n, batch_size):
        raw, mask = d["raw_height"][start:start + batch_size], d["mask"][start:start + batch_size]
        pad = batch_size - len(raw)
        if pad:
            raw, mask = (np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in (raw, mask))
        out.append(np.asarray(f(params, raw, mask))[: batch_size - pad])
    return np.concatenate(out)


def score_frames(apply_fn, metrics_fn, params, d: dict, groups: dict, batch_size: int
                 ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """(per-frame metrics of ``evaluate`` + "cells" (each frame's error sums per cell group, ``groups`` of
    ``breakdown_context``) and "offset_free_mae_cm", the predicted heights (N, 25, 17) m) of one model."""
    frames = evaluate(metrics_fn, params, d, batch_size)
    pred = predict(apply_fn, params, d, batch_size)
    frames["cells"] = unet_analysis.cell_error_sums(pred, d["gt_height"], groups)
    frames["offset_free_mae_cm"] = unet_analysis.offset_free_mae_cm(pred, d["gt_height"])
    return frames, pred


def breakdown_context(d: dict, near_edge_width_cells: int, empty_value_m: float) -> dict:
    """The test split's cell groups and the two baselines' per-frame error sums and per-frame MAE (cm)."""
    groups = unet_analysis.cell_groups(d["mask"],
                                       unet_analysis.near_edge_cells(d["edge_target"], near_edge_width_cells),
                                  d["raw_height"], d["gt_height"])
    base = {"nearest_fill": unet_analysis.nearest_fill(d["raw_height"], d["mask"], empty_value_m),
            "base_plane": unet_analysis.base_plane(d["raw_height"], d["mask"], empty_value_m)}
    return {"groups": groups, "width": near_edge_width_cells,
            "baseline_offset_free": {k: unet_analysis.offset_free_mae_cm(p, d["gt_height"])
                                     for k, p in base.items()},
            "baselines": {k: unet_analysis.cell_error_sums(p, d["gt_height"], groups)
                          for k, p in base.items()},
            "baseline_maps": {k: unet_analysis.mean_error_map_cm(p, d["gt_height"]) for k, p in base.items()}}


def group_table(cell_sums: list[dict], select: np.ndarray | None = None) -> dict[str, list[float]]:
    """{group: [mean, std]} over seeds of each seed's cell-pooled MAE (cm) in the selected frames."""
    vals = {g: [unet_analysis.pooled_mae_cm(s, g, select) for s in cell_sums] for g in unet_analysis.GROUPS}
    return {g: [float(np.mean(v)), float(np.std(v))] for g, v in vals.items()}


def summarize_breakdown(results: dict, d: dict, ctx: dict, type_names: tuple[str, ...]) -> dict:
    """Everything the report's breakdown sections show, JSON-ready (also written to metrics.json).

    ``results``: variant -> {"per_seed": [frame metrics + "cells": cell_error_sums], "seeds": [their seeds]
    (default 0, 1, ...)}. The ordering test pairs the seeds every variant has (a partial run may have more
    seeds of one variant than of another)."""
    terrain, level = np.asarray(d["terrain_type"]), np.asarray(d["terrain_level"])
    rows = {v: [f["cells"] for f in r["per_seed"]] for v, r in results.items()}
    rows.update({k: [s] for k, s in ctx["baselines"].items()})
    slices = {"all": None}
    slices.update({f"type {type_names[t]}": terrain == t for t in np.unique(terrain)})
    slices.update({f"level {int(lv)}": level == lv for lv in np.unique(level)})
    out = {"groups": {name: {v: group_table(s, sel) for v, s in rows.items()}
                      for name, sel in slices.items()},
           "cells_per_frame": {g: float(np.mean(np.sum(ctx["groups"][g], axis=(1, 2))))
                               for g in unet_analysis.GROUPS},
           "frames_per_slice": {name: int(len(terrain) if sel is None else sel.sum())
                                for name, sel in slices.items()}}
    seeds = {v: list(r.get("seeds", range(len(r["per_seed"])))) for v, r in results.items()}
    common = sorted(set.intersection(*(set(s) for s in seeds.values())))
    mae = {v: np.stack([f["mae_cm"] for f, s in zip(r["per_seed"], seeds[v], strict=True) if s in common])
           for v, r in results.items()} if common else {}
    out["ordering_seeds"] = common
    off = {v: [float(f["offset_free_mae_cm"].mean()) for f in r["per_seed"]] for v, r in results.items()}
    off.update({k: [float(v.mean())] for k, v in ctx["baseline_offset_free"].items()})
    out["offset_free_mae_cm"] = {v: [float(np.mean(x)), float(np.std(x))] for v, x in off.items()}
    out["ordering"] = unet_analysis.ordering_tests(mae) if len(mae) > 1 else []
    # Ours vs each baseline, per frame, in the occluded cells (each seed paired to the same frames)
    if "ours" in results:
        occ = np.stack([100 * f["cells"]["occluded_sum"] / np.maximum(f["cells"]["occluded_count"], 1)
                        for f in results["ours"]["per_seed"]])
        out["ours_vs_baselines_occluded"] = {
            k: unet_analysis.paired_test(occ,
                                         np.tile(100 * s["occluded_sum"] / np.maximum(s["occluded_count"], 1),
                                                 (len(occ), 1))) for k, s in ctx["baselines"].items()}
    return out


def render_breakdown(b: dict, width_cells: int, num_seeds: int) -> list[str]:
    """Markdown lines of the breakdown sections (``b`` from ``summarize_breakdown``)."""
    def name(v: str) -> str:
        return PAPER_NAMES.get(v) or f"baseline: {BASELINE_NAMES[v]}"

    spread = "over seeds" if num_seeds > 1 else "one seed: no spread"
    cpf = b["cells_per_frame"]
    lines = ["", "## Where the error is (test split)", "",
             f"Cell-pooled MAE in cm (mean ± std {spread}; baselines are deterministic). Occluded = mask "
             f"0 in the raw map ({cpf['occluded']:.0f} of 425 cells per frame on average); near-edge = "
             f"within {width_cells} cell(s) of an edge-target cell ({cpf['near_edge']:.0f} per frame); flat "
             "= the rest. Artifact = visible cells whose raw value is > "
             f"{100 * unet_analysis.ARTIFACT_THRESHOLD_M:.0f} cm off the truth (the camera sees the legs; "
             f"{cpf['artifact']:.0f} per frame). Pit = the ground truth at the clip floor "
             f"({grid.HEIGHT_RANGE_M[0]:.1f} m: no support, the pit under stepping stones or a gap; "
             f"{cpf['pit']:.0f} per frame), support = the rest. The nearest-fill row's visible column is "
             "the raw map's own error.", "",
             "| Model | all | occluded | visible | artifact | near-edge | flat | pit | support |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for v, t in b["groups"]["all"].items():
        lines.append(f"| {name(v)} | "
                     + " | ".join(f"{t[g][0]:.2f} ± {t[g][1]:.2f}" for g in unet_analysis.GROUPS) + " |")
    if "ours" in b["groups"]["all"]:
        t, share = b["groups"]["all"]["ours"], cpf["pit"] / grid.NUM_CELLS
        pit_cm, support_cm = share * t["pit"][0], (1 - share) * t["support"][0]
        lines += ["", f"Of Ours' {t['all'][0]:.2f} cm, the pit cells ({100 * share:.1f} % of the cells) "
                      f"carry {pit_cm:.2f} cm and the support cells {support_cm:.2f} cm (a group's share of "
                      "the all-cells MAE)."]
    lines += ["", "Offset-free MAE (a diagnostic: each frame's median error removed first, so a constant "
                  "offset of the "
              "whole frame, such as the camera's per-frame calibration bias, does not count): " + "; ".join(
                  f"{name(v)} {t[0]:.2f} cm" for v, t in b["offset_free_mae_cm"].items()) + "."]
    ob = b.get("ours_vs_baselines_occluded", {})
    if ob:
        lines += ["", "Ours against the baselines in the occluded cells, per frame (paired over seeds x "
                      "test frames, Wilcoxon signed-rank): " + "; ".join(
                          f"{BASELINE_NAMES[k]}: Ours {r['mean_diff']:+.2f} cm, p = {r['p_wilcoxon']:.1e}"
                          for k, r in ob.items()) + "."]
        ours_occ, nn_occ = b["groups"]["all"]["ours"]["occluded"][0], b["groups"]["all"]["nearest_fill"][
            "occluded"][0]
        lines.append(f"Occluded-cell MAE of Ours / nearest-valid fill = {ours_occ / nn_occ:.2f} "
                     f"(acceptance: at most 0.5).")
    lines += ["", "### Per terrain type and level (MAE cm: all cells / occluded cells)", "",
              "| Slice | frames | " + " | ".join(name(v) for v in b["groups"]["all"]) + " |",
              "| --- | --- | " + " | ".join("---" for _ in b["groups"]["all"]) + " |"]
    for sl, rows in b["groups"].items():
        if sl == "all":
            continue
        lines.append(f"| {sl} | {b['frames_per_slice'][sl]} | " + " | ".join(
            f"{t['all'][0]:.2f} / {t['occluded'][0]:.2f}" for t in rows.values()) + " |")
    if b["ordering"]:
        lines += ["", "## Is the MAE ordering significant?", "",
                  "Adjacent variants in the order of their mean test MAE; per-frame MAE paired over seeds "
                  f"{b.get('ordering_seeds', [])} x test frames ({b['ordering'][0]['num_pairs']} pairs). "
                  "p < 0.05 (Wilcoxon signed-rank, two-sided) = told apart.",
                  "", "| better | worse | mean diff cm | p Wilcoxon | p paired t | told apart |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for r in b["ordering"]:
            apart = "yes" if r["p_wilcoxon"] < 0.05 else "no"
            lines.append(f"| {name(r['better'])} | {name(r['worse'])} | {r['mean_diff']:+.3f} | "
                         f"{r['p_wilcoxon']:.1e} | {r['p_ttest']:.1e} | {apart} |")
    lines += ["", "![mean error per cell](error_map.png)"]
    return lines


def error_map_figure(path, maps: dict[str, np.ndarray], occlusion_rate: np.ndarray) -> None:
    """Mean |error| per cell (cm) of each model + the occlusion rate per cell, top-down (up = forward); every
    panel has its own colour scale (0 to its 99th percentile)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [*maps.items(), ("occluded fraction", occlusion_rate)]
    fig, axes = plt.subplots(1, len(panels), figsize=(2.6 * len(panels), 3.6), constrained_layout=True,
                             squeeze=False)
    for ax, (title, img) in zip(axes[0], panels, strict=True):
        occ = title == "occluded fraction"
        # each panel its own scale (legs: 50 cm)
        vmax = 1.0 if occ else max(float(np.percentile(img, 99)), 1e-3)
        im = ax.imshow(img[:, ::-1], origin="lower", vmin=0, vmax=vmax, cmap="gray_r" if occ else "magma")
        label = title if occ else (f"{PAPER_NAMES.get(title) or BASELINE_NAMES[title]}\nmean "
                                   f"{img.mean():.2f} cm")
        ax.set_title(label, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, shrink=0.7, label="fraction" if occ else "mean |error| (cm)")
    fig.suptitle("Test split: mean height error per cell (up = forward, left = robot's left)", fontsize=9)
    sio.save_figure(fig, path, dpi=110)


def latency_markdown(latency: dict, config) -> str:
    """The single-frame latency note published beside the report (a timing: written from run_info/)."""
    j, o = latency["jax"], latency["onnxruntime_cpu"]
    return "\n".join([
        "# U-Net single-frame latency (batch 1, height head)", "",
        f"Network: features {list(config.features)}, variant {config.variant}. Run-specific (this "
        "machine, this run).",
        "", "| runtime | median ms | p99 ms |", "| --- | --- | --- |",
        f"| jax.jit on {j['device']} | {j['median_ms']:.3f} | {j['p99_ms']:.3f} |",
        f"| {o['device']} | {o['median_ms']:.3f} | {o['p99_ms']:.3f} |", "",
        "Paper: about 11 ms per frame on a Jetson Orin NX (50 Hz control loop).", ""])


def render_runs(runs: dict, args) -> list[str]:
    """Markdown lines: the training runs (steps, what stopped each, best step) and the missing ones."""
    n_all = len(runs["finished"]) + len(runs["missing"])
    window = args.plateau_window_fraction * args.num_steps
    rule = (f"stop when the best validation MAE of the last {window:g} steps "
            f"({100 * args.plateau_window_fraction:.0f} % of the cap) is not "
            f"{100 * args.plateau_rel_improvement:.1f} % below the best before (checked every "
            f"{args.eval_every} steps), capped at {args.num_steps} steps"
            if args.plateau_rel_improvement > 0 else f"{args.num_steps} steps")
    lines = ["", "## Training runs", "",
             f"{len(runs['finished'])} of {n_all} (variant, seed) runs finished. Stopping rule: {rule}; the "
             "weights of the best validation MAE are kept. Learning rate: warm-up 5 %, cosine decay over the "
             "step cap.", "", "| run | steps | stopped by | best val MAE cm | at step |",
             "| --- | --- | --- | --- | --- |"]
    for r in runs["finished"]:
        lines.append(f"| {PAPER_NAMES[r['variant']]} seed {r['seed']} | {r['steps']} | {r['stopped_by']} | "
                     f"{r['best_val_mae_cm']:.2f} | {r['best_step']} |")
    if runs["missing"]:
        lines += ["", f"**Missing runs ({len(runs['missing'])}):** {', '.join(runs['missing'])}. The tables "
                      "above are over the finished runs only (a variant's ± is over its finished seeds). "
                      "Continue with the same command (`--resume` and the same `--checkpoint-dir`, or "
                      "`python -m gaphl.pipeline run --stage 03 --max-minutes M`)."]
    return lines + ["", "![validation curves](curves.png)"]


def curves_figure(path, curves_dir) -> None:
    """Validation MAE over the steps of every run (one line per (variant, seed) curve file)."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for i, f in enumerate(sorted(Path(curves_dir).glob("*.jsonl"))):
        rows = [json.loads(x) for x in f.read_text().splitlines() if x.strip()]
        variant = f.stem.rsplit("_seed", 1)[0]
        ax.plot([r["step"] for r in rows], [r["val_mae_cm"] for r in rows], marker=".",
                color=f"C{list(PAPER_NAMES).index(variant) if variant in PAPER_NAMES else i}",
                label=f"{PAPER_NAMES.get(variant, variant)} seed {f.stem.rsplit('_seed', 1)[1]}")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("validation MAE (cm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    sio.save_figure(fig, path, dpi=110)


_REPO = Path(__file__).resolve().parents[3]  # the checkout (or worktree) this code runs from


def git(*cmd: str) -> str:
    """``git cmd`` in the checkout this code runs from ('' when there is no git or no checkout)."""
    import subprocess

    try:
        return subprocess.run(["git", *cmd], cwd=_REPO, capture_output=True, text=True,
                              timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def code_commit() -> str:
    """The commit of the code that runs (with ``+dirty`` for uncommitted changes to tracked files), or ''."""
    sha = git("rev-parse", "HEAD")
    return sha + ("+dirty" if sha and git("status", "--porcelain", "--untracked-files=no") else "")


def provenance_markdown(runs: dict) -> str:
    """The published report's last section: the machine, the commit and the command of this call, the commit
    each finished run was trained at (run-specific, so only in the published copy, never in the hashed
    report)."""
    import os
    import platform
    import shlex
    import sys

    repo = _REPO

    info = Path("/proc/cpuinfo")
    cpu = next((line.split(":", 1)[1].strip() for line in info.read_text().splitlines()
                if line.startswith("model name")), "") if info.is_file() else platform.processor()
    dev = jax.devices()[0]
    dirty = " (with uncommitted changes)" if git("status", "--porcelain", "--untracked-files=no") else ""
    return "\n".join([
        "", "## This run", "",
        f"- Machine: {dev.platform} ({dev.device_kind}); {os.cpu_count()} CPU cores "
        f"({cpu or 'unknown CPU'}); host {platform.node()}.",
        f"- Commit: {git('rev-parse', 'HEAD') or 'unknown'}{dirty}.",
        f"- Command (from the repository root): `python "
        f"{shlex.join([os.path.relpath(os.path.abspath(sys.argv[0]), repo), *sys.argv[1:]])}`",
        f"- Runs finished: {len(runs['finished'])} of {len(runs['finished']) + len(runs['missing'])}; "
        "trained at: " + "; ".join(f"{PAPER_NAMES[r['variant']]} seed {r['seed']} "
                                   f"{(r.get('commit') or 'not recorded')[:12]}" for r in runs["finished"])
        + ".", ""])


def write_report(args, report_dir, source: str, splits: dict, type_names: tuple[str, ...], results: dict,
                 ctx: dict, best_models: dict, error_maps: dict, onnx_latency, runs: dict) -> dict:
    """Stage 03's report: tables, breakdown, figures, metrics.json, latency (run_info/), publish.json ->
    latency.

    ``results``: variant -> {"per_seed": [per-frame metrics + "cells"]} of its finished runs;
    ``best_models``: variant -> (apply_fn, params, config) of its first finished seed; ``error_maps``: variant
    -> its mean error per cell (25, 17) cm; ``onnx_latency(apply_fn, params, config)`` times the exported
    height head (``gaphl.deploy.export``); ``runs``: {"finished": [run summaries], "missing": [names]}."""
    out_dir, test = args.out_dir, splits["test"]
    terrain = test["terrain_type"]
    table = {v: summarize(r["per_seed"], np.ones_like(terrain, bool), args.eval_batch_size)
             for v, r in results.items()}
    per_type = {v: {type_names[t]: summarize(r["per_seed"], terrain == t, args.eval_batch_size)
                    for t in np.unique(terrain)} for v, r in results.items()}
    breakdown = summarize_breakdown(results, test, ctx, type_names)
    first = best_models[next(v for v in args.variants if v in best_models)]
    latency = {"jax": cpu_latency_ms(*first), "onnxruntime_cpu": onnx_latency(*first)}
    sio.write_run_info(out_dir, "latency", latency)
    (sio.run_info_dir(out_dir) / "latency.md").write_text(latency_markdown(latency, first[2]))
    report = render_report(args, source, splits, table, per_type,
                           {v: len(r["per_seed"]) for v, r in results.items()})
    report += "\n".join(render_breakdown(breakdown, args.near_edge_width_cells,
                                         min(len(r["per_seed"]) for r in results.values())))
    report += "\n" + "\n".join(render_runs(runs, args)) + "\n"
    (report_dir / "reconstruction.md").write_text(report)
    curves_figure(report_dir / "curves.png", report_dir / "curves")
    (sio.run_info_dir(out_dir) / "reconstruction_published.md").write_text(report + provenance_markdown(runs))
    reconstruction_figure(report_dir / "reconstruction.png", test, type_names, *first)
    error_map_figure(report_dir / "error_map.png", {**error_maps, **ctx["baseline_maps"]},
                     ctx["groups"]["occluded"].mean(axis=0))
    # the commit a run was trained at is provenance (the published copy), not part of the hashed outputs
    hashed_runs = {**runs, "finished": [{k: v for k, v in r.items() if k != "commit"}
                                        for r in runs["finished"]]}
    sio.write_metrics(out_dir, {"variants": table, "per_terrain": per_type, "breakdown": breakdown,
                                "num_frames": {s: int(len(d["gt_height"])) for s, d in splits.items()},
                                "dataset": source, "runs": hashed_runs, "complete": not runs["missing"]})
    sio.write_publish_list(out_dir, {"run_info/reconstruction_published.md": "reconstruction.md",
                                          "report/reconstruction.png": "reconstruction.png",
                                          "report/error_map.png": "error_map.png",
                                          "report/curves.png": "reconstruction_curves.png",
                                          "run_info/latency.md": "reconstruction_latency.md"})
    return latency
