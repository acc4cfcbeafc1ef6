"""What the camera model costs the U-Net (issue #32, item 3): which noise terms of stage 02's camera the paper
specifies and which are ours, and the MAE of the trained models on a second test set collected with only the
paper's terms on (evaluation only, no retraining).

The paper (Sec. IV-B-2) renders a virtual depth camera and says only that, after each depth image is turned
into a raw height map, "additional noise is injected to mimic sensor artifacts and calibration errors". It
names two kinds of term and gives no form or value. Our reading, term by term (``NOISE_TERMS``): the
extrinsic (camera-pose) error is the paper's calibration error, the cell dropout its sensor artifacts; the
D435i-like depth-image noise, the pixel and edge dropout and the per-frame height bias are ours. The second
test set is stage 02 with the same seed (the same rollouts, poses and ground truth: the camera's key is not
the env's) and every term that is ours set to 0 (``paper_terms_only_flags``).
"""

from __future__ import annotations

import numpy as np

from gaphl.perception import unet, unet_report
from gaphl.perception.camera import DepthNoiseConfig, HeightmapAugmentConfig
from gaphl.perception.unet_analysis import nearest_fill, offset_free_mae_cm

# stage 02 flag key -> (the paper's name for it, or None when the term is ours; what it is)
NOISE_TERMS: dict[str, tuple[str | None, str]] = {
    "noise.sigma_base_m": (None, "depth-image noise std, constant part (D435i-like sigma(z))"),
    "noise.sigma_linear": (None, "depth-image noise std per metre of depth"),
    "noise.sigma_quadratic_per_m": (None, "depth-image noise std per metre^2 of depth"),
    "noise.pixel_dropout_prob": (None, "a valid depth pixel is dropped"),
    "noise.edge_dropout_prob": (None, "a depth pixel at a depth jump is dropped (stereo matching fails)"),
    "augment.extrinsic_pos_std_m": ("calibration errors", "per-frame camera position error"),
    "augment.extrinsic_rot_std_rad": ("calibration errors", "per-frame camera rotation error"),
    "augment.height_bias_std_m": (None, "per-frame offset of every valid cell (one frame cannot observe it)"),
    "augment.cell_dropout_prob": ("sensor artifacts", "a valid raw-map cell becomes a hole"),
}


def term_value(key: str) -> float:
    """The stage-02 default of a ``NOISE_TERMS`` key (the full noise model's value)."""
    group, field = key.split(".")
    return float(getattr({"noise": DepthNoiseConfig(), "augment": HeightmapAugmentConfig()}[group], field))


def paper_terms_only_flags() -> list[str]:
    """Stage 02 flags that turn off every term that is ours (``--noise.sigma-base-m 0`` ...)."""
    out = []
    for key, (paper, _) in NOISE_TERMS.items():
        if paper is None:
            out += ["--" + key.replace("_", "-"), "0"]
    return out


def evaluate_runs(runs, tests: dict[str, dict], batch_size: int = 256) -> dict:
    """Per-frame test MAE and offset-free MAE (cm) of every finished run (``unet_runs.FinishedRun``) on each
    test split of ``tests`` ({name: validated test columns with edge_target}) and of the nearest-valid fill
    -> {"runs": {run name: {test: {"mae_cm", "offset_free_mae_cm"}}}, "nearest_fill": {test: {...}}}."""
    out: dict = {"runs": {}, "nearest_fill": {}}
    for name, d in tests.items():
        fill = nearest_fill(d["raw_height"], d["mask"], float(np.mean(d["gt_height"])))
        out["nearest_fill"][name] = {
            "mae_cm": float(100 * np.abs(fill - d["gt_height"]).mean()),
            "offset_free_mae_cm": float(offset_free_mae_cm(fill, d["gt_height"]).mean())}
    for run in runs:
        apply_fn, params, config = unet.load_unet(run.unet_dir)
        metrics_fn = unet.make_metrics_fn(config)
        row = out["runs"].setdefault(f"{run.variant}_seed{run.seed}",
                                     {"variant": run.variant, "seed": run.seed})
        for name, d in tests.items():
            frames = unet_report.evaluate(metrics_fn, params, d, batch_size)
            pred = unet_report.predict(apply_fn, params, d, batch_size)
            row[name] = {"mae_cm": float(frames["mae_cm"].mean()),
                         "offset_free_mae_cm": float(offset_free_mae_cm(pred, d["gt_height"]).mean())}
    return out


def render(result: dict, tests: dict[str, str], raw_err_cm: dict[str, float], header: list[str]) -> str:
    """The markdown page: the terms table, then MAE / offset-free MAE per variant (mean ± std over its
    finished seeds) on each test set. ``tests``: {test name: its description}; ``raw_err_cm``: the raw map's
    mean |error| on its valid cells per test set (stage 02's metrics)."""
    lines = [*header, "", "## The camera model's noise terms", "",
             "| term (stage 02 flag) | value in the full model | the paper | what it is |",
             "| --- | --- | --- | --- |"]
    for key, (paper, what) in NOISE_TERMS.items():
        whose = paper or "**ours** (off in the paper-terms set)"
        lines.append(f"| `{key}` | {term_value(key):g} | {whose} | {what} |")
    names = list(tests)
    lines += ["", "## MAE of the same trained models on both test sets (cm)", "",
              "The paper-comparable MAE is the full noise model's (first column). Offset-free MAE: each "
              "frame's median error removed first (a diagnostic, not the table's metric).", ""]
    lines += [f"- **{n}**: {desc} (raw map |error| on valid cells {raw_err_cm.get(n, float('nan')):.2f} cm)"
              for n, desc in tests.items()]
    cols = [f"{c} ({n})" for n in names for c in ("MAE", "offset-free MAE")]
    lines += ["", "| model | seeds | " + " | ".join(cols) + " |", "| --- | --- |" + " --- |" * len(cols)]
    by_variant: dict[str, list[dict]] = {}
    for row in result["runs"].values():
        by_variant.setdefault(row["variant"], []).append(row)
    for variant, rows in by_variant.items():
        cells = []
        for n in names:
            for k in ("mae_cm", "offset_free_mae_cm"):
                v = [r[n][k] for r in rows]
                cells.append(f"{np.mean(v):.2f} ± {np.std(v):.2f}")
        lines.append(f"| {unet_report.PAPER_NAMES[variant]} | {', '.join(str(r['seed']) for r in rows)} | "
                     + " | ".join(cells) + " |")
    fill = result["nearest_fill"]
    lines.append("| nearest-valid fill of the raw map | - | " + " | ".join(
        f"{fill[n][k]:.2f}" for n in names for k in ("mae_cm", "offset_free_mae_cm")) + " |")
    return "\n".join(lines) + "\n"
