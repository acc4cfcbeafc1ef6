"""Stage 03 run by run (issue #32): every (variant, seed) is finished into a checkpoint folder as it goes, so
a stopped stage continues where it stopped and the report is built from whatever runs are finished.

Layout of the checkpoint folder (the runner's per-cache-key resume dir, or ``--checkpoint-dir``):

- ``identity.json``: the settings and data every run in it was trained with (``--resume`` with other
  settings is an error naming the keys that differ).
- ``runs/<variant>_seed<s>/``: a finished run: ``unet/`` (``gaphl.perception.unet.save_unet``),
  ``test_frames.npz`` (per-frame test metrics and cell error sums, the mean error map), ``curve.jsonl``,
  ``summary.json``; built in a temp folder and renamed, so a kill leaves the whole run or none of it.
- ``progress/<variant>_seed<s>.npz``: the running run's whole training state at its last evaluation
  (``unet_training.save_progress``, atomic); removed when the run finishes.

Runs go seed-major (every variant's seed 0, then seed 1, ...), so a partial result is a whole table at
fewer seeds. ``over_budget()`` is checked at each evaluation of a run and before the next run starts (not
before the first one: every call makes progress).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from gaphl.core import fileio
from gaphl.core import stage_io as sio
from gaphl.perception import unet, unet_training
from gaphl.perception.unet_analysis import GROUPS, mean_error_map_cm
from gaphl.perception.unet_report import code_commit, score_frames

STOPPED_EXIT_CODE = 75  # EX_TEMPFAIL, as stage 01: stopped at a checkpoint, call again (gaphl.runner)
IDENTITY_FILE = "identity.json"
SUMMARY_FILE = "summary.json"


def run_name(variant: str, seed: int) -> str:
    return f"{variant}_seed{seed}"


def deadline(max_minutes: float) -> Callable[[], bool]:
    """``over_budget()``: true once ``max_minutes`` (> 0) have passed since this call; never for 0."""
    t0 = time.monotonic()
    return lambda: max_minutes > 0 and (time.monotonic() - t0) / 60.0 >= max_minutes


@dataclasses.dataclass(frozen=True)
class FinishedRun:
    """A finished (variant, seed) in the checkpoint folder."""

    variant: str
    seed: int
    folder: Path

    @property
    def unet_dir(self) -> Path:
        return self.folder / "unet"

    def frames(self) -> dict:
        """Per-frame test metrics (``unet_report.score_frames``) with their ``cells`` sums."""
        with np.load(self.folder / "test_frames.npz") as z:
            frames = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("frames/")}
            frames["cells"] = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("cells/")}
        return frames

    def missing_groups(self) -> list[str]:
        """The cell groups of ``unet_analysis.GROUPS`` its ``test_frames.npz`` has no sums of (a run finished
        by an older version of the breakdown)."""
        with np.load(self.folder / "test_frames.npz") as z:
            return [g for g in GROUPS if f"cells/{g}_sum" not in z.files]

    def error_map(self) -> np.ndarray:
        with np.load(self.folder / "test_frames.npz") as z:
            return z["error_map_cm"]

    def curve_text(self) -> str:
        return (self.folder / "curve.jsonl").read_text()

    def summary(self) -> dict:
        return json.loads((self.folder / SUMMARY_FILE).read_text())


class RunStore:
    """The checkpoint folder of one stage-03 configuration (see the module docstring)."""

    def __init__(self, root: Path, identity: dict, resume: bool):
        self.root = Path(root)
        self.runs, self.progress = self.root / "runs", self.root / "progress"
        ident_file = self.root / IDENTITY_FILE
        if not resume:
            for p in (self.runs, self.progress, ident_file):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        elif ident_file.is_file():
            old = json.loads(ident_file.read_text())
            new = json.loads(json.dumps(fileio.to_jsonable(identity)))
            differ = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            sio.require(not differ, "the checkpoint folder was trained with other settings "
                        f"({', '.join(differ)}); its runs cannot be continued", self.root,
                        fix=f"rm -r {self.root} (start over) or pass the settings it was trained with")
        self.runs.mkdir(parents=True, exist_ok=True)
        self.progress.mkdir(parents=True, exist_ok=True)
        for stale in self.runs.glob(".*"):  # a run killed while being moved into place
            shutil.rmtree(stale, ignore_errors=True)
        fileio.write_json_atomic(ident_file, identity)

    def rescore(self, run: FinishedRun, test: dict, groups: dict, batch_size: int) -> FinishedRun:
        """Score ``run``'s saved U-Net on ``test`` again and rewrite its ``test_frames.npz`` (atomic) with the
        cell sums of every group in ``groups``: a run finished before a group existed gets it, the same
        weights give the same per-frame metrics."""
        apply_fn, params, config = unet.load_unet(run.unet_dir)
        frames, _ = score_frames(apply_fn, unet.make_metrics_fn(config), params, test, groups, batch_size)
        arrays = {f"frames/{k}": v for k, v in frames.items() if k != "cells"}
        arrays.update({f"cells/{k}": v for k, v in frames["cells"].items()})
        error_map = run.error_map()
        fileio.write_atomic(run.folder / "test_frames.npz",
                            lambda tmp: np.savez(tmp, error_map_cm=error_map, **arrays))
        return run

    def finished(self, variant: str, seed: int) -> FinishedRun | None:
        folder = self.runs / run_name(variant, seed)
        return FinishedRun(variant, seed, folder) if (folder / SUMMARY_FILE).is_file() else None

    def progress_path(self, variant: str, seed: int) -> Path:
        return self.progress / f"{run_name(variant, seed)}.npz"

    def save_run(self, variant: str, seed: int, params, config: unet.UNetConfig, extra: dict, frames: dict,
                 error_map_cm: np.ndarray, rows: list[dict], summary: dict) -> FinishedRun:
        """Write a finished run (temp folder, then one rename) and drop its progress file."""
        final = self.runs / run_name(variant, seed)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=self.runs))
        try:
            unet.save_unet(tmp / "unet", params, config, extra)
            arrays = {f"frames/{k}": v for k, v in frames.items() if k != "cells"}
            arrays.update({f"cells/{k}": v for k, v in frames["cells"].items()})
            np.savez(tmp / "test_frames.npz", error_map_cm=error_map_cm, **arrays)
            (tmp / "curve.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
            (tmp / SUMMARY_FILE).write_text(json.dumps({"variant": variant, "seed": seed, **summary},
                                                       indent=2))
            shutil.rmtree(final, ignore_errors=True)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.progress_path(variant, seed).unlink(missing_ok=True)
        return FinishedRun(variant, seed, final)


def list_finished(root: Path) -> list[FinishedRun]:
    """Every finished run in a checkpoint folder, by variant then seed."""
    out = []
    for summary in sorted(Path(root).glob(f"runs/*/{SUMMARY_FILE}")):
        meta = json.loads(summary.read_text())
        out.append(FinishedRun(meta["variant"], int(meta["seed"]), summary.parent))
    return sorted(out, key=lambda r: (unet.VARIANTS.index(r.variant), r.seed))


def train_runs(store: RunStore, variants: Sequence[str], seeds: Sequence[int], configs: dict, splits: dict,
               ctx: dict, train_kwargs: dict, eval_batch_size: int, extra: dict,
               over_budget: Callable[[], bool]) -> tuple[list[FinishedRun], list[tuple[str, int]]]:
    """Train (or take from ``store``) every (variant, seed), seed-major, until ``over_budget()``.

    ``configs``: variant -> UNetConfig; ``train_kwargs``: ``unet_training.train``'s keyword settings (without
    the progress and budget ones); ``ctx``: ``unet_report.breakdown_context`` of the test split; ``extra``:
    what every U-Net folder's metadata carries besides variant, seed and test MAE. -> (finished runs, the
    (variant, seed) pairs still missing)."""
    finished, missing, stopped, trained = [], [], False, False
    fns = {v: (unet.make_apply_fn(configs[v]), unet.make_metrics_fn(configs[v])) for v in variants}
    for seed in seeds:
        for variant in variants:
            run = store.finished(variant, seed)
            if run is not None and (absent := run.missing_groups()):
                print(f"[{variant} seed {seed}] scoring the finished run's cell groups "
                      f"{', '.join(absent)} (finished before they existed)", flush=True)
                run = store.rescore(run, splits["test"], ctx["groups"], eval_batch_size)
            if run is None and not stopped:
                stopped = trained and over_budget()  # every call trains at least one evaluation's steps
            if run is None and not stopped:
                apply_fn, metrics_fn = fns[variant]
                trained = True
                try:
                    params, rows, summary = unet_training.train(
                        configs[variant], splits, seed, metrics_fn, **train_kwargs,
                        progress_path=store.progress_path(variant, seed), over_budget=over_budget)
                except unet_training.Stopped as stop:
                    print(f"--max-minutes reached: {stop}", flush=True)
                    stopped = True
                else:
                    frames, pred = score_frames(apply_fn, metrics_fn, params, splits["test"], ctx["groups"],
                                                eval_batch_size)
                    meta = {"variant": variant, "seed": seed, "test_mae_cm": float(frames["mae_cm"].mean()),
                            **extra}
                    run = store.save_run(variant, seed, params, configs[variant], meta, frames,
                                         mean_error_map_cm(pred, splits["test"]["gt_height"]), rows,
                                         {**summary, "commit": code_commit()})
                    print(f"[{variant} seed {seed}] test MAE {meta['test_mae_cm']:.2f} cm after "
                          f"{summary['steps']} steps ({summary['stopped_by']}); saved {run.folder}",
                          flush=True)
            if run is None:
                missing.append((variant, seed))
            else:
                finished.append(run)
    return finished, missing
