"""What the camera model costs (issue #32, item 3): the trained U-Nets of a stage-03 checkpoint folder on the
full-noise test split and on the same frames collected with only the paper's noise terms on (evaluation only;
gaphl.perception.unet_camera_terms says which terms are whose).

    python scripts/unet_camera_terms.py flags     # stage 02's flags for the paper-terms dataset
    python scripts/unet_camera_terms.py eval --checkpoint-dir artifacts/bg/unet_paper_walk/03_checkpoints \\
        --dataset-dir artifacts/bg/unet_paper_walk/02/dataset \\
        --paper-terms-dataset-dir artifacts/bg/unet_paper_walk/02_paper_terms/dataset \\
        --out results/paper/reconstruction_camera_terms.md

Both datasets come from stage 02 with the same seed and flags apart from the noise terms, so their test splits
are the same frames (checked: the ground truth must be identical).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

from gaphl.core import fileio
from gaphl.perception import unet_camera_terms, unet_runs, unet_training

ROOT = Path(__file__).resolve().parents[1]


def raw_error_cm(dataset_dir: Path) -> float:
    metrics = json.loads((dataset_dir.parent / "metrics.json").read_text())
    return 100.0 * float(metrics["raw_abs_err_m_valid_cells"])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("flags", help="print stage 02's flags for the paper-terms dataset")
    e = sub.add_parser("eval", help="evaluate every finished run on both test splits")
    e.add_argument("--checkpoint-dir", type=Path, required=True)
    e.add_argument("--dataset-dir", type=Path, required=True, help="the full noise model's dataset")
    e.add_argument("--paper-terms-dataset-dir", type=Path, required=True)
    e.add_argument("--edge-jump-threshold-m", type=float, default=0.04)
    e.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    if a.command == "flags":
        print(" ".join(unet_camera_terms.paper_terms_only_flags()))
        return 0
    runs = unet_runs.list_finished(a.checkpoint_dir)
    if not runs:
        print(f"no finished run in {a.checkpoint_dir} yet")
        return 0
    tests = {}
    folders = {"full noise model": a.dataset_dir, "paper's terms only": a.paper_terms_dataset_dir}
    for name, folder in folders.items():
        splits, _, _, _ = unet_training.load_splits(folder, 0, a.edge_jump_threshold_m)
        tests[name] = splits["test"]
    full, paper = tests.values()
    if full["gt_height"].shape != paper["gt_height"].shape or not np.array_equal(full["gt_height"],
                                                                                  paper["gt_height"]):
        raise SystemExit("the two datasets' test splits are not the same frames: collect both with the same "
                         "seed and flags apart from the noise terms")
    result = unet_camera_terms.evaluate_runs(runs, tests)
    sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                         text=True).stdout.strip()
    script = os.path.relpath(os.path.abspath(sys.argv[0]), ROOT)
    header = ["# What the camera model costs the U-Net (issue #32, item 3)", "",
              f"Evaluation only (no retraining) of the {len(runs)} finished stage-03 runs in "
              f"`{os.path.relpath(a.checkpoint_dir, ROOT)}` on {len(full['gt_height'])} test frames, the "
              "same frames collected twice by stage 02 (same seed, rollouts and ground truth): once with the "
              "full noise model (the one the models were trained on, the paper-comparable MAE) and once with "
              "only the terms the paper names (`python scripts/unet_camera_terms.py flags`). Reading of the "
              "paper and the terms: `gaphl.perception.unet_camera_terms`.", "",
              f"Machine: {os.cpu_count()}-core CPU ({platform.machine()}). Commit {sha or 'unknown'}. "
              f"Command: `python {shlex.join([script, *sys.argv[1:]])}`"]
    raw = {name: raw_error_cm(folder) for name, folder in folders.items()}
    descs = {"full noise model": "stage 02's default camera (every term of the table)",
             "paper's terms only": "only the terms the paper names (the rest 0)"}
    fileio.write_text_atomic(a.out, unet_camera_terms.render(result, descs, raw, header))
    fileio.write_json_atomic(a.out.with_suffix(".json"), result)
    print(f"wrote {a.out} ({len(runs)} runs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
