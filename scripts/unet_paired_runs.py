"""Two finished stage-03 runs on the same test frames, paired (issue #32's settings, one against another).

Reads each run's ``test_frames.npz`` (``unet_runs``: per-frame metrics and cell sums, in the order of the
dataset's test split; no inference) and the dataset's episode ids and terrain types, and prints a markdown
table: all-cells MAE, offset-free MAE, the pit / support / occluded / flat cell groups, per terrain type, and
two paired tests of B - A: Wilcoxon over the test frames (the report's test; it treats frames as
independent) and Wilcoxon over the test *episodes'* mean differences (frames 0.1 s apart in one episode see
much the same terrain, so this is the conservative one).

    python scripts/unet_paired_runs.py \\
        --a table=checkpoints/unet_paper/03_table_more_frames_pit_carving/runs/ours_seed0 \\
        --b level=checkpoints/unet_paper/03_level_channel/runs/ours_seed0 \\
        --dataset-dir artifacts/bg/unet_paper_walk/02_pit_carving/dataset
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gaphl.perception import dataset, unet_analysis

GROUPS = ("pit", "support", "occluded", "flat")


def load_run(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "test_frames.npz") as z:
        return {k: z[k] for k in z.files}


def group_mae_cm(run: dict[str, np.ndarray], group: str, sel: np.ndarray) -> float:
    """Cell-pooled MAE of ``group`` over the frames ``sel`` (cm; the stored cell sums are metres)."""
    count = run[f"cells/{group}_count"][sel].sum()
    return float(100.0 * run[f"cells/{group}_sum"][sel].sum() / count) if count else float("nan")


def episode_means(values: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    return np.array([values[episodes == e].mean() for e in np.unique(episodes)])


def paired_rows(a: dict, b: dict, episodes: np.ndarray, types: np.ndarray, names: list[str]) -> list[str]:
    mae_a, mae_b = a["frames/mae_cm"], b["frames/mae_cm"]
    frames = unet_analysis.paired_test(mae_b, mae_a)
    per_episode = unet_analysis.paired_test(episode_means(mae_b, episodes), episode_means(mae_a, episodes))
    every = np.ones(len(mae_a), bool)
    rows = [f"| all cells | {len(mae_a)} | {mae_a.mean():.2f} | {mae_b.mean():.2f} | "
            f"{frames['mean_diff']:+.2f} | {frames['p_wilcoxon']:.1e} | {per_episode['p_wilcoxon']:.1e} "
            f"({len(np.unique(episodes))} episodes) |",
            f"| offset-free | {len(mae_a)} | {a['frames/offset_free_mae_cm'].mean():.2f} | "
            f"{b['frames/offset_free_mae_cm'].mean():.2f} | "
            f"{(b['frames/offset_free_mae_cm'] - a['frames/offset_free_mae_cm']).mean():+.2f} | | |"]
    for g in GROUPS:
        ga, gb = group_mae_cm(a, g, every), group_mae_cm(b, g, every)
        rows.append(f"| {g} cells | {len(mae_a)} | {ga:.2f} | {gb:.2f} | {gb - ga:+.2f} | | |")
    for t in np.unique(types):
        sel = types == t
        test = unet_analysis.paired_test(mae_b[sel], mae_a[sel])
        n_ep = len(np.unique(episodes[sel]))
        rows.append(f"| {names[t]} | {int(sel.sum())} ({n_ep} ep.) | {mae_a[sel].mean():.2f} | "
                    f"{mae_b[sel].mean():.2f} | {test['mean_diff']:+.2f} | {test['p_wilcoxon']:.1e} | |")
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--a", required=True, help="NAME=RUN_FOLDER (a runs/<variant>_seed<s> folder)")
    p.add_argument("--b", required=True, help="NAME=RUN_FOLDER, compared against --a")
    p.add_argument("--dataset-dir", type=Path, required=True, help="the dataset both runs were tested on")
    a = p.parse_args()
    (name_a, run_a), (name_b, run_b) = (x.split("=", 1) for x in (a.a, a.b))
    frames, meta, splits = dataset.load_dataset_dir(str(a.dataset_dir))
    idx = dataset.split_frame_indices(frames["episode_id"], splits, "test")
    ra, rb = load_run(Path(run_a)), load_run(Path(run_b))
    for name, r in ((name_a, ra), (name_b, rb)):
        if len(r["frames/mae_cm"]) != len(idx):
            raise SystemExit(f"{name}: {len(r['frames/mae_cm'])} test frames, the dataset's test split has "
                             f"{len(idx)}: not the same test frames")
    print(f"| MAE cm | frames | {name_a} | {name_b} | {name_b} - {name_a} | Wilcoxon p (frames) | "
          "Wilcoxon p (episode means) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for row in paired_rows(ra, rb, frames["episode_id"][idx], frames["terrain_type"][idx],
                           list(meta["terrain_type_names"])):
        print(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
