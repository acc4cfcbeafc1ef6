"""The paper-scale U-Net run (issue #32) on whatever machine there is, as a chain of resumable calls.

1. Stage 02 at the paper profile's flags (10 k frames, 100 envs) with the current best policy (its teacher
   rolls out) into ``<work-dir>/02`` (written to a temp dir, renamed when done; skipped when it is there).
   The policy: ``--policies-dir`` if given, else the policy folder written from the transfer checkpoint of
   ``--policy-run`` (default ``checkpoints/walk_terrain_h200`` as committed at the collect commit, in its
   worktree: iteration 2662, which walks on flat ground and crosses part of the terrain; HEAD may hold a
   later policy; session 13's runs used ``walk_flat_v2_noclock_h100``):
   ``arms restore`` and stage 01 resumed with no further iteration (native backend, 16 envs), into
   ``<work-dir>/policy``.
   The same collection again with only the paper's noise terms on (``scripts/unet_camera_terms.py flags``)
   into ``<work-dir>/02_paper_terms``: the same frames, the second test set of issue #32 item 3.
2. Stage 03 at the paper profile's flags on the first dataset, with ``--checkpoint-dir
   <work-dir>/03_checkpoints --resume --max-minutes M``, called again while it exits 75 (stopped at a
   checkpoint: every finished (variant, seed) and the running one's last evaluation are kept). Each call
   rebuilds the report from the finished runs and publishes it (``--publish-dir``), saying which runs are
   missing; then ``scripts/unet_camera_terms.py eval`` writes ``<publish-dir>/reconstruction_camera_terms.md``
   from them.
3. The next settings (issue #32: a paper-size run short of the paper's MAE starts the next setting's run),
   each the full model (variant ``ours``) with the paper's other settings, into its own checkpoint folder:
   ``more_frames`` (stage 02 again with seed 1 for ``--more-frames`` more frames on the native backend, the
   CPU's (about twice as fast; the backends agree by the parity tests), ``<work-dir>/02_more``,
   all of them training frames beside the first dataset's train split, ``--extra-train-dataset-dirs``;
   validation and test stay the first dataset's, so the comparison with the table's Ours is paired on the
   same 991 test frames; the measured train / validation gap of Ours seed 0, 3.65 vs 5.24 cm, says the
   10 k frames limit it) and ``pit_carving`` (``--next-pit-carve-depth-m``, stage 02 with pit carving on,
   ``<work-dir>/02_pit_carving``), and ``more_frames_pit_carving`` (both: the pit-carving dataset plus a
   second collection with pit carving on, ``<work-dir>/02_more_pit_carving``). ``--steps`` orders them
   (``NAME:0`` = seed 0 only; a later step with every seed continues the same folder). Each setting's seed 0
   ran in session 13 (results/experiments/); ``table_more_frames_pit_carving`` is Table III (the four
   variants x 3 seeds, seed-major) at the best of them, into its own checkpoint folder and
   ``--table-publish-dir`` (session 14; 3 of its 12 runs). ``level_channel`` is the full model at that
   setting with the network's level channel (``UNetConfig.level_channel``: the frame's absolute level, which
   carries the base-height prior against the camera's per-frame offset), paired with that table's Ours on the
   same test frames; ``table_level_channel`` the table at it (continuing the
   level_channel folder), with its camera-terms page (a second carved test set with only the paper's terms,
   ``<work-dir>/02_pit_carving_paper_terms``). ``level_more_frames``: the full model at the level-channel
   setting with a third carved collection (seed 2, ``--more-frames-2`` frames) in the training split too
   (the level-channel run fits its training frames at 2.60 cm against 3.60 on test: the pits, 10.3 vs 15.9
   cm, are overfit). ``level_more_frames_8000steps``: the same at an 8000-step cap (with 88 k training
   frames the 4000 x 128 samples see each frame about 6 times; the runs end at the cap with the validation
   MAE still falling), the default's first step since session 15; any ``level_more_frames_<N>steps`` is the
   same at an N-step cap (session 16: 16000, the 8000-step run ended at its cap with validation falling), and
   ``table_level_more_frames_<N>steps`` the table at it (continuing that folder).
   ``level_stones<K>k_<N>steps`` (session 17): that at an N-step cap plus K k carved frames of stepping stones
   only (seed 3; the stones are the one type the 8000-step model fits far better on its training frames than
   on test), the default's third step.

The stages run from a git worktree of ``--commit`` (default HEAD) under ``<work-dir>/code/<sha>`` (stage 02
from the one that collected the first dataset, ``collect_commit.txt``: the same rollouts), never from the
shared checkout, so edits that others make there meanwhile do not reach the running chain, and the report
names the commit it ran. Re-running the same command continues from what is on disk (a second copy while
one runs exits at once: a lock); a later commit continues the same checkpoint folder as long as the settings
match (stage 03 refuses otherwise). The flags of both stages come from ``python -m gaphl.pipeline args
--profile paper`` of that commit.
Finished runs outlive the checkout (issue #32: a later session continues them; ``artifacts/`` does not survive
a fresh clone): after every stage-03 call the chain copies each checkpoint folder's ``identity.json`` and its
finished runs (about 0.9 MB each; not the running run's state) into ``--keep-dir`` (default
``checkpoints/unet_paper``, tracked: commit it), and before a step trains it copies back what the work dir
lacks (``--keep-now`` only copies, for a commit while the chain runs; ``--keep-now --keep-progress`` also the
running run's progress file, 2.8 MB, for a session that ends mid-run: a 16000-step run is longer than a
session's CPU, and the next session continues it from there; the chain removes it once the run finishes).
Beside them it keeps ``collect_commit.txt`` (a fresh clone collects with that commit) and each dataset's
``checksums.json``: a recollected dataset that differs from the kept one is an error naming both (the kept
runs were trained on other frames), never a silent mix.
The stages run in this script's process group, so ``kill -STOP -<pgid>`` pauses the whole chain and
``kill -CONT -<pgid>`` continues it (a pause only shortens the current call's ``--max-minutes``; the stopping
rule counts steps, not time). The pgid is written to ``--pgid-file``.

Usage (detached, survives the shell; the command a later session re-runs to carry on):
    setsid nice -n 10 .venv/bin/python scripts/unet_paper_chain.py >> artifacts/bg/unet.log 2>&1 < /dev/null &
"""

from __future__ import annotations

import argparse
import datetime
import fcntl
import functools
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STOPPED = 75  # a resumable stage stopped at a checkpoint (gaphl.runner.config.STOPPED_EXIT_CODE)


def log(msg: str) -> None:
    stamp = datetime.datetime.now().isoformat(timespec="seconds")
    print(f"[chain {stamp}] {msg}", flush=True)


def worktree(commit: str, code_root: Path) -> Path:
    """A detached git worktree of ``commit`` under ``code_root/<sha>`` (made once)."""
    sha = subprocess.run(["git", "rev-parse", commit], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    tree = code_root / sha[:12]
    if not (tree / "pipeline.yaml").is_file():
        code_root.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), sha], cwd=ROOT, check=True)
    return tree


def code_tree(a, commit: str) -> Path:
    """The code a stage runs: a git worktree of ``commit`` (:func:`worktree`), or with ``--code-here`` this
    checkout itself (a device machine's copy has no git history)."""
    return ROOT if getattr(a, "code_here", "") else worktree(commit, a.work_dir / "code")


def code_commit(a, tree: Path) -> str:
    """The commit ``tree`` holds, with its newline: ``--code-here``'s SHA, else :func:`tree_commit`."""
    return f"{a.code_here}\n" if getattr(a, "code_here", "") else tree_commit(tree)


def tree_commit(tree: Path) -> str:
    """The commit a worktree holds (``git rev-parse HEAD`` there, with its newline)."""
    return subprocess.run(["git", "rev-parse", "HEAD"], cwd=tree, capture_output=True, text=True,
                          check=True).stdout


def code_env(tree: Path) -> dict[str, str]:
    """The stages' environment: ``tree``'s package first, then whatever PYTHONPATH held (a device machine's
    wheels are installed into a --target folder named there)."""
    path = [str(tree / "src"), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path), "PYTHONUNBUFFERED": "1"}


def profile_args(tree: Path, stage: str, profile: str) -> list[str]:
    argv = [sys.executable, "-m", "gaphl.pipeline", "args", "--profile", profile, "--stage", stage]
    out = subprocess.run(argv, cwd=tree, env=code_env(tree), capture_output=True, text=True, check=True)
    return out.stdout.split()


def call(tree: Path, argv: list[str]) -> int:
    log(f"$ (cd {tree}) " + shlex.join(argv))
    # same process group: STOP/CONT of the group reach it
    return subprocess.call(argv, cwd=tree, env=code_env(tree))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work-dir", type=Path, default=ROOT / "artifacts" / "bg" / "unet_paper_walk")
    # (absolute paths throughout: the stages run with the worktree as their cwd)
    p.add_argument("--policies-dir", type=Path, default=None,
                   help="a policy folder to collect with (default: written from --policy-run)")
    p.add_argument("--policy-run", type=Path, default=None,
                   help="a run folder (arms save) whose transfer checkpoint gives the policy (default: "
                   "checkpoints/walk_terrain_h200 as committed at the collect commit, iteration 2662; HEAD's "
                   "folder may hold a later checkpoint)")
    p.add_argument("--policy-recipe", default="walk_terrain_v2_noclock",
                   help="--policy-run's recipe (the policy folder's env config)")
    p.add_argument("--profile", default="paper")
    p.add_argument("--commit", default="HEAD", help="the code the stages run (a git worktree of it)")
    p.add_argument("--collect-commit", default="",
                   help="the code stage 02 runs (default: the one that collected <work-dir>/02, recorded in "
                   "collect_commit.txt, else --commit), so that every dataset holds the same rollouts")
    p.add_argument("--max-minutes", type=float, default=40.0, help="per stage-03 call")
    p.add_argument("--publish-dir", default="results/paper", help="'' to publish nothing")
    p.add_argument("--steps", nargs="+",
                   default=["level_more_frames_8000steps:0", "level_more_frames_16000steps:0",
                            "level_stones60k_16000steps:0", "level_stones60k_32000steps:0",
                            "level_stones60k_32000steps_edge2:0", "table_level_stones60k_32000steps"],
                   help="what to run, in order: table (the 4 variants x 3 seeds), more_frames, pit_carving, "
                   "more_frames_pit_carving, table_more_frames_pit_carving (the 4 variants x 3 seeds at the "
                   "best setting), level_channel (the full model at it with the level channel), "
                   "table_level_channel (the table at it), level_more_frames (the full model at it with "
                   "--more-frames-2 more carved training frames), level_more_frames_<N>steps (the same, "
                   "an N-step cap), table_level_more_frames_<N>steps (the table at it, in its folder), "
                   "level_stones<K>k_<N>steps (that plus K k frames of stepping stones only), "
                   "table_level_stones<K>k_<N>steps (the table at it, in its folder); "
                   "NAME:0,1 = those seeds only (each step is skipped when complete)")
    p.add_argument("--more-frames", type=int, default=20_000,
                   help="more_frames: the second collection's frame count (all training frames)")
    p.add_argument("--more-frames-publish-dir",
                   default="results/experiments/2026-12-22_unet_paper_more_frames")
    p.add_argument("--both-publish-dir",
                   default="results/experiments/2026-12-22_unet_paper_more_frames_pit_carving")
    p.add_argument("--next-pit-carve-depth-m", type=float, default=0.3,
                   help="pit_carving: the carve depth (0: skip the step)")
    p.add_argument("--next-publish-dir", default="results/experiments/2026-12-21_unet_paper_pit_carving")
    p.add_argument("--keep-dir", default="checkpoints/unet_paper",
                   help="tracked copy of the finished runs and dataset checksums ('' to keep none)")
    p.add_argument("--table-publish-dir",
                   default="results/experiments/2026-12-22_unet_paper_table_more_frames_pit_carving")
    p.add_argument("--level-publish-dir", default="results/experiments/2026-12-22_unet_paper_level_channel")
    p.add_argument("--table-level-publish-dir",
                   default="results/experiments/2026-12-22_unet_paper_table_level_channel")
    p.add_argument("--more-frames-2", type=int, default=60_000,
                   help="level_more_frames: the third collection's frame count (seed 2, all training frames)")
    p.add_argument("--level-more-frames-publish-dir",
                   default="results/experiments/2026-12-22_unet_paper_level_more_frames")
    p.add_argument("--keep-now", action="store_true",
                   help="only copy every checkpoint folder of the work dir into --keep-dir (e.g. before a "
                   "commit while the chain runs; files are written whole) and exit")
    p.add_argument("--keep-progress", action="store_true",
                   help="with --keep-now: also the running runs' progress files (2.8 MB each; for a session "
                   "that ends mid-run: the next continues the run); a kept one goes once its run finishes")
    p.add_argument("--pgid-file", type=Path, default=ROOT / "artifacts" / "bg" / "unet.pgid")
    p.add_argument("--code-here", default="", metavar="SHA",
                   help="run every stage from this checkout, which holds commit SHA, not from git worktrees "
                   "(a device machine's copy has no git history: artifacts/gpu_src/SHA); needs --policy-run "
                   "or --policies-dir, and a --keep-dir and --work-dir of its own (its datasets are this "
                   "machine's collections)")
    p.add_argument("--collect-flags", default="",
                   help="more stage-02 flags for every collection, e.g. '--compression none' where the "
                   "zstandard package is missing")
    p.add_argument("--stones-publish-tag", default="2026-12-22_unet_paper",
                   help="the level_stones steps publish to results/experiments/<tag>_[table_]<step>")
    a = p.parse_args(argv)
    a.work_dir = a.work_dir.resolve()
    a.collect_flags = shlex.split(a.collect_flags)
    return a


def main() -> int:
    a = parse_args()
    if os.getpgrp() != os.getpid():
        os.setpgrp()  # its own group, so the pgid names this chain and its stages only
    a.work_dir.mkdir(parents=True, exist_ok=True)
    if a.keep_now:
        for folder in sorted(a.work_dir.glob("*_checkpoints")):
            keep_runs(a, folder.name.removesuffix("_checkpoints"), back=False)
        return 0
    lock = (a.work_dir / "chain.lock").open("w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        log(f"another chain holds {a.work_dir / 'chain.lock'}; pgid in {a.pgid_file}")
        return 3
    a.pgid_file.parent.mkdir(parents=True, exist_ok=True)
    a.pgid_file.write_text(f"{os.getpgrp()}\n")
    log(f"pgid {os.getpgrp()} (pause: kill -STOP -{os.getpgrp()}; continue: kill -CONT -{os.getpgrp()})")

    if a.code_here and a.policy_run is None and a.policies_dir is None:
        log("--code-here needs --policy-run or --policies-dir (no git history to take the default from)")
        return 2
    tree = code_tree(a, a.commit)
    record = a.work_dir / "collect_commit.txt"
    kept_record = ROOT / a.keep_dir / "collect_commit.txt" if a.keep_dir else None
    if not record.is_file() and kept_record is not None and kept_record.is_file():
        shutil.copy2(kept_record, record)  # a fresh clone: the commit the kept runs' data came from
    recorded = record.read_text().strip() if record.is_file() else a.commit
    collect_tree = code_tree(a, a.collect_commit or recorded)
    if not record.is_file():
        record.write_text(code_commit(a, collect_tree))
    if kept_record is not None and not kept_record.is_file():
        kept_record.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(record, kept_record)
    log(f"code: {tree} (commit {a.code_here or tree.name}); stage 02: {collect_tree}")
    if a.policy_run is None:  # the run as committed with the code that collects: the same rollouts
        a.policy_run = collect_tree / "checkpoints" / "walk_terrain_h200"
    if a.policies_dir is None and (rc := export_policy(collect_tree, a)):
        return rc
    terms = subprocess.run([sys.executable, "scripts/unet_camera_terms.py", "flags"], cwd=tree,
                           env=code_env(tree), capture_output=True, text=True, check=True).stdout.split()
    main_data, paper_terms = a.work_dir / "02", a.work_dir / "02_paper_terms"
    for folder, extra in ((main_data, []), (paper_terms, terms)):
        if (rc := collect(collect_tree, a, folder, extra)) != 0:
            return rc

    a.paper_terms_flags = terms
    steps = {"table": lambda seeds: train(tree, a, main_data, "03", a.publish_dir,
                                          seed_flags(seeds),
                                          after=camera_terms(tree, a, "03", main_data, paper_terms,
                                                             a.publish_dir)),
             "more_frames": lambda seeds: more_frames(tree, collect_tree, a, main_data, seeds),
             "pit_carving": lambda seeds: pit_carving(tree, collect_tree, a, seeds),
             "more_frames_pit_carving": lambda seeds: more_frames_pit_carving(tree, collect_tree, a, seeds),
             "table_more_frames_pit_carving":
                 lambda seeds: more_frames_pit_carving(tree, collect_tree, a, seeds, table=True),
             "level_channel": lambda seeds: more_frames_pit_carving(tree, collect_tree, a, seeds, level=True),
             "level_more_frames": lambda seeds: level_more_frames(tree, collect_tree, a, seeds),
             "table_level_channel":
                 lambda seeds: more_frames_pit_carving(tree, collect_tree, a, seeds, table=True, level=True)}
    for step in a.steps:
        name, _, seeds = step.partition(":")
        if (cap := step_cap(name)) is not None:
            steps[name] = functools.partial(level_more_frames, tree, collect_tree, a, table=cap[0],
                                            num_steps=cap[1])
        if (stones := stones_step(name)) is not None:
            steps[name] = functools.partial(level_stones, tree, collect_tree, a, *stones[1:], table=stones[0],
                                            edge=stones_edge(name))
        if name not in steps:
            log(f"unknown step {name!r} (choose from {sorted(steps)})")
            return 2
        log(f"step {step}")
        if (rc := steps[name](seeds.split(",") if seeds else [])) != 0:
            return rc
    return 0


def step_cap(name: str) -> tuple[bool, int] | None:
    """``level_more_frames_<N>steps`` -> (False, N); ``table_level_more_frames_<N>steps`` -> (True, N) (the
    four variants x the profile's seeds at that setting); anything else -> None."""
    match = re.fullmatch(r"(table_)?level_more_frames_([1-9][0-9]*)steps", name)
    return None if match is None else (match.group(1) is not None, int(match.group(2)))


STONES_STEP = r"(table_)?level_stones([1-9][0-9]*)k_([1-9][0-9]*)steps(?:_edge([0-9]+(?:p[0-9]+)?))?"


def stones_step(name: str) -> tuple[bool, int, int] | None:
    """``level_stones<K>k_<N>steps`` -> (False, K * 1000 frames, N steps); ``table_level_stones<K>k_<N>steps``
    -> (True, ...) (the four variants x the profile's seeds at that setting); either with ``_edge<L>`` (L
    like 2 or 1p5) the same at ``--lambda-edge`` L (:func:`stones_edge`); anything else -> None."""
    match = re.fullmatch(STONES_STEP, name)
    return None if match is None else (match.group(1) is not None, 1000 * int(match.group(2)),
                                       int(match.group(3)))


def stones_edge(name: str) -> str:
    """A stones step's ``_edge<L>`` token (``"1p5"``), '' without one (the profile's lambda_edge)."""
    match = re.fullmatch(STONES_STEP, name)
    return "" if match is None or match.group(4) is None else match.group(4)


def level_stones(tree: Path, collect_tree: Path, a, stone_frames: int, num_steps: int,
                 seeds: list[str], table: bool = False, edge: str = "") -> int:
    """``level_more_frames`` at an N-step cap plus a fourth carved training collection of stepping stones only
    (seed 3, ``stone_frames`` frames, stage 02 ``--terrain-types stepping_stones``): the full model. Why: at
    8000 steps the stones are the one type the model fits far better on its training frames than on test
    (4.9 against 10.3 cm; `scripts/unet_gross_errors.py`), and they carry 1.3 of the 3.19 cm. Stage 02's
    terrain flag is younger than the collect commit, so this collection runs at the chain's ``--commit``,
    recorded beside its checksums (``<keep-dir>/datasets/<folder>.commit.txt``) and reused from there in a
    fresh clone: the same frames again. ``table``: the four variants at it, continuing the same folder (its
    Ours seed 0 is the table's), published to ``2026-12-22_unet_paper_table_<name>`` with its camera-terms
    page. ``edge`` (``"2"``, ``"1p5"``): the same at that ``--lambda-edge``, in its own folder
    (``..._edge<edge>``): issue #32's BCE, whose occluded cells carry half of it (section 7 of
    results/paper/reconstruction_settings.md)."""
    if a.next_pit_carve_depth_m <= 0:
        return 0
    more = level_collections(a)
    if (rc := collect_carved(collect_tree, a, more)):
        return rc
    stones = a.work_dir / f"02_stones{stone_frames // 1000}k_pit_carving"
    stones_tree = pinned_tree(a, stones.name, tree)
    if (rc := collect(stones_tree, a, stones, ["--seed", "3", "--num-frames", str(stone_frames), "--backend",
                                               "native", "--terrain-types", "stepping_stones",
                                               *carve_flags(a)])):
        return rc
    name = f"level_stones{stone_frames // 1000}k_{num_steps}steps" + (f"_edge{edge}" if edge else "")
    tag = getattr(a, "stones_publish_tag", "2026-12-22_unet_paper")
    flags = {**ours(seeds), "--level-channel": [], "--num-steps": [str(num_steps)],
             "--extra-train-dataset-dirs": [str(f / "dataset") for f in (*(m for m, _, _ in more), stones)],
             **({"--lambda-edge": [edge.replace("p", ".")]} if edge else {})}
    carve = a.work_dir / "02_pit_carving"
    if not table:
        publish = str(Path(a.level_more_frames_publish_dir).parent / f"{tag}_{name}")
        return train(tree, a, carve, f"03_{name}", publish, flags)
    del flags["--variants"]
    publish = str(Path(a.level_more_frames_publish_dir).parent / f"{tag}_table_{name}")
    carve_terms = a.work_dir / "02_pit_carving_paper_terms"
    if (rc := collect(collect_tree, a, carve_terms, [*carve_flags(a), *a.paper_terms_flags])):
        return rc
    return train(tree, a, carve, f"03_{name}", publish, flags,
                 after=camera_terms(tree, a, f"03_{name}", carve, carve_terms, publish))


def pinned_tree(a, folder_name: str, default: Path) -> Path:
    """The worktree of the commit recorded for a collection, ``<keep-dir>/datasets/<folder_name>.commit.txt``,
    else ``default``, whose commit is recorded there."""
    if not a.keep_dir:
        return default
    record = ROOT / a.keep_dir / "datasets" / f"{folder_name}.commit.txt"
    if record.is_file():
        return code_tree(a, record.read_text().strip())
    record.parent.mkdir(parents=True, exist_ok=True)
    record.write_text(code_commit(a, default))
    return default


def seed_flags(seeds: list[str]) -> dict[str, list[str]]:
    """Stage-03 override of the seeds (none: the profile's)."""
    return {"--seeds": seeds} if seeds else {}


def ours(seeds: list[str]) -> dict[str, list[str]]:
    """Stage-03 overrides of a next setting: the full model only, at ``seeds`` (default the profile's)."""
    return {"--variants": ["ours"], **seed_flags(seeds)}


def more_data(collect_tree: Path, a, folder: Path, extra: list[str]) -> int:
    """The second collection of the data-size settings (seed 1, ``--more-frames`` frames, native backend)."""
    return collect(collect_tree, a, folder, ["--seed", "1", "--num-frames", str(a.more_frames), "--backend",
                                             "native", *extra])


def more_frames(tree: Path, collect_tree: Path, a, main_data: Path, seeds: list[str]) -> int:
    """The data-size setting: ``--more-frames`` frames of a second collection (seed 1) join the training
    split; validation and test stay the first dataset's."""
    more = a.work_dir / "02_more"
    if (rc := more_data(collect_tree, a, more, [])):
        return rc
    return train(tree, a, main_data, "03_more_frames", a.more_frames_publish_dir,
                 {**ours(seeds), "--extra-train-dataset-dirs": [str(more / "dataset")]})


def carve_flags(a) -> list[str]:
    return ["--camera.pit-carve-depth-m", str(a.next_pit_carve_depth_m)]


def pit_carving(tree: Path, collect_tree: Path, a, seeds: list[str]) -> int:
    """The pit-carving setting: a dataset collected with ``--camera.pit-carve-depth-m``."""
    if a.next_pit_carve_depth_m <= 0:
        return 0
    carve = a.work_dir / "02_pit_carving"
    if (rc := collect(collect_tree, a, carve, carve_flags(a))):
        return rc
    return train(tree, a, carve, "03_pit_carving", a.next_publish_dir, ours(seeds))


def more_frames_pit_carving(tree: Path, collect_tree: Path, a, seeds: list[str], table: bool = False,
                            level: bool = False) -> int:
    """Both settings at once: the pit-carving dataset plus a second collection with pit carving on (the full
    model; ``table``: the four variants, Table III at this setting; ``level``: with the network's level
    channel, ``--level-channel``)."""
    if a.next_pit_carve_depth_m <= 0:
        return 0
    carve = a.work_dir / "02_pit_carving"
    if (rc := collect_carved(collect_tree, a, [(a.work_dir / "02_more_pit_carving", "1", a.more_frames)])):
        return rc
    extra = {"--extra-train-dataset-dirs": [str(a.work_dir / "02_more_pit_carving" / "dataset")]}
    if level:
        extra["--level-channel"] = []
    name = "level_channel" if level else "more_frames_pit_carving"
    publish = {(False, False): a.both_publish_dir, (True, False): a.table_publish_dir,
               (False, True): a.level_publish_dir, (True, True): a.table_level_publish_dir}[table, level]
    if table:  # with the second test set of item 3: the carved frames again with only the paper's terms
        carve_terms = a.work_dir / "02_pit_carving_paper_terms"
        if (rc := collect(collect_tree, a, carve_terms, [*carve_flags(a), *a.paper_terms_flags])):
            return rc
        # (the level-channel table continues the level_channel step's folder: variants and seeds are not
        # part of a checkpoint folder's identity, so its Ours seed 0 is the table's)
        folder = "03_level_channel" if level else f"03_table_{name}"
        return train(tree, a, carve, folder, publish, {**seed_flags(seeds), **extra},
                     after=camera_terms(tree, a, folder, carve, carve_terms, publish))
    return train(tree, a, carve, f"03_{name}", publish, {**ours(seeds), **extra})


def level_collections(a) -> list[tuple[Path, str, int]]:
    """The carved training collections beside the pit-carving dataset of the ``level_more_frames`` settings:
    ``(folder, seed, frames)`` of the second (seed 1) and the third (seed 2)."""
    return [(a.work_dir / "02_more_pit_carving", "1", a.more_frames),
            (a.work_dir / "02_more2_pit_carving", "2", a.more_frames_2)]


def collect_carved(collect_tree: Path, a, more: list[tuple[Path, str, int]]) -> int:
    """The pit-carving dataset (``<work-dir>/02_pit_carving``, the profile's seed and size) and each further
    carved training collection ``(folder, seed, frames)`` (native backend) -> the first failing exit code,
    else 0."""
    if (rc := collect(collect_tree, a, a.work_dir / "02_pit_carving", carve_flags(a))):
        return rc
    for folder, seed, frames in more:
        flags = ["--seed", seed, "--num-frames", str(frames), "--backend", "native", *carve_flags(a)]
        if (rc := collect(collect_tree, a, folder, flags)):
            return rc
    return 0


def camera_terms(tree: Path, a, name: str, data: Path, terms_data: Path, publish_dir: str):
    """The ``after`` of a table step: ``scripts/unet_camera_terms.py eval`` of ``<name>_checkpoints``'s
    finished runs on ``data``'s test split and on ``terms_data``'s (the same frames with only the paper's
    noise terms) into ``<publish_dir>/reconstruction_camera_terms.md`` (None when nothing is published)."""
    if not publish_dir:
        return None

    def run() -> None:
        call(tree, [sys.executable, "scripts/unet_camera_terms.py", "eval", "--checkpoint-dir",
                    str(a.work_dir / f"{name}_checkpoints"), "--dataset-dir", str(data / "dataset"),
                    "--paper-terms-dataset-dir", str(terms_data / "dataset"), "--out",
                    str(ROOT / publish_dir / "reconstruction_camera_terms.md")])
    return run


def level_more_frames(tree: Path, collect_tree: Path, a, seeds: list[str], num_steps: int = 0,
                      table: bool = False) -> int:
    """The level-channel setting with a third collection (seed 2, ``--more-frames-2`` carved frames, native
    backend) in the training split beside the second: the full model; validation and test stay the carved
    dataset's (paired with ``level_channel``). ``num_steps``: another step cap than the profile's (its own
    checkpoint folder, ``03_level_more_frames_<N>steps``); ``table`` (with ``num_steps``): the four variants
    at it, continuing that folder (its Ours seed 0 is the table's), published to
    ``<--table-level-publish-dir's parent>/2026-12-22_unet_paper_table_level_more_frames_<N>steps`` with its
    camera-terms page."""
    if a.next_pit_carve_depth_m <= 0:
        return 0
    carve = a.work_dir / "02_pit_carving"
    more = level_collections(a)
    if (rc := collect_carved(collect_tree, a, more)):
        return rc
    flags = {**ours(seeds), "--extra-train-dataset-dirs": [str(folder / "dataset") for folder, _, _ in more],
             "--level-channel": []}
    if num_steps:
        folder = f"03_level_more_frames_{num_steps}steps"
        flags["--num-steps"] = [str(num_steps)]
        if not table:
            return train(tree, a, carve, folder, f"{a.level_more_frames_publish_dir}_{num_steps}steps", flags)
        del flags["--variants"]
        publish = str(Path(a.table_level_publish_dir).parent
                      / f"2026-12-22_unet_paper_table_level_more_frames_{num_steps}steps")
        carve_terms = a.work_dir / "02_pit_carving_paper_terms"
        if (rc := collect(collect_tree, a, carve_terms, [*carve_flags(a), *a.paper_terms_flags])):
            return rc
        return train(tree, a, carve, folder, publish, flags,
                     after=camera_terms(tree, a, folder, carve, carve_terms, publish))
    return train(tree, a, carve, "03_level_more_frames", a.level_more_frames_publish_dir, flags)


def export_policy(tree: Path, a) -> int:
    """``<work-dir>/policy/policies``: the policy folder of ``--policy-run``'s transfer checkpoint (stage 01
    resumed from it for no further iteration; the networks and normalizer as saved), unless it is there; sets
    ``a.policies_dir``."""
    out = a.work_dir / "policy"
    a.policies_dir = out / "01" / "policies"
    if (a.policies_dir / "sts" / "policy.json").is_file():
        return 0
    shutil.rmtree(out, ignore_errors=True)
    arm = f"policy={a.policy_recipe}"
    rc = call(tree, [sys.executable, "-m", "gaphl.rl.arms", "restore", "--src", str(a.policy_run.resolve()),
                     "--work", str(out / "arms"), "--arm", arm])
    saved = sorted((out / "arms" / "policy" / "ckpt" / "sts" / "transfer").glob("iter_*"))
    if rc or not saved:
        log(f"no transfer checkpoint restored from {a.policy_run} (exit {rc})")
        return rc or 4
    iteration = int(saved[-1].name.removeprefix("iter_"))
    rc = call(tree, [sys.executable, "stages/01_train_teacher_student.py", "--out-dir", str(out / "01"),
                     "--recipe", a.policy_recipe, "--methods", "sts", "--checkpoint-dir",
                     str(out / "arms" / "policy" / "ckpt"), "--resume", "--backend", "native",
                     "--ppo.num-envs", "16", "--num-iterations", str(iteration)])
    if rc or not (a.policies_dir / "sts" / "policy.json").is_file():
        log(f"stage 01 wrote no policy from {a.policy_run} (exit {rc})")
        return rc or 4
    log(f"policy: {a.policies_dir} ({a.policy_run.name}, iteration {iteration})")
    return 0


def collect(tree: Path, a, folder: Path, extra: list[str]) -> int:
    """Stage 02 at the profile's flags (+ ``extra``) into ``folder`` unless it is there (temp dir, rename)."""
    if (folder / "dataset" / "checksums.json").is_file():
        return check_kept_dataset(a, folder)
    tmp = a.work_dir / f".{folder.name}-tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    rc = call(tree, [sys.executable, "stages/02_collect_depth.py", "--out-dir", str(tmp), "--policies-dir",
                     str(a.policies_dir.resolve()), *profile_args(tree, "02", a.profile), *extra,
                     *getattr(a, "collect_flags", [])])
    if rc != 0:
        log(f"stage 02 failed (exit {rc}); re-run this command after fixing it")
        return rc
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)
    log(f"dataset: {folder / 'dataset'}")
    return check_kept_dataset(a, folder)


def check_kept_dataset(a, folder: Path) -> int:
    """Compare ``folder``'s dataset checksums with the kept ones (keep them when none are): 0 when they agree
    or nothing is kept, else 4 with the reason logged."""
    if not a.keep_dir:
        return 0
    kept = ROOT / a.keep_dir / "datasets" / f"{folder.name}.checksums.json"
    mine = (folder / "dataset" / "checksums.json").read_text()
    if not kept.is_file():
        kept.parent.mkdir(parents=True, exist_ok=True)
        kept.write_text(mine)
        return 0
    if kept.read_text() != mine:
        log(f"dataset {folder / 'dataset'} differs from the one the kept runs were trained on ({kept}): "
            "the collection did not reproduce its frames; move the kept folder aside (its runs stay valid "
            "for their own data) or collect with the recorded commit (collect_commit.txt)")
        return 4
    return 0


def progress_steps(path: Path) -> int:
    """The steps a stage-03 progress file (``unet_training.save_progress``) has done; -1 if none or
    unreadable (a corrupt file is neither kept nor restored)."""
    try:
        with np.load(path) as z:
            return int(json.loads(bytes(z["meta_json"]).decode())["done"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return -1


def keep_progress(src: Path, dst: Path, back: bool, carry: bool) -> None:
    """The running runs' progress files (``<folder>/progress/<run>.npz``, 2.8 MB each: four copies of the
    weights) between a work checkpoint folder and its kept copy. Kept only when ``carry`` (``--keep-now
    --keep-progress``: a session that ends mid-run commits it, so the next one continues the run instead of
    restarting it), because the kept folder travels with every device call's 64 MiB working tree; restored
    (``back``) when the target has neither the finished run nor a progress file as far on; a kept progress
    file whose run is finished there is removed."""
    for f in sorted((src / "progress").glob("[!.]*.npz")) if back or carry else []:
        target, steps = dst / "progress" / f.name, progress_steps(f)
        if (dst / "runs" / f.stem / "summary.json").is_file() or progress_steps(target) >= steps:
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{f.name}-copy")
        shutil.copy2(f, tmp)
        os.replace(tmp, target)
        log(f"{'restored' if back else 'kept'} the progress of {f.stem} ({steps} steps) -> {target}")
    kept = src if back else dst
    for f in sorted((kept / "progress").glob("[!.]*.npz")):
        if (kept / "runs" / f.stem / "summary.json").is_file():
            f.unlink()
            log(f"{f}: its run is finished; progress file removed")
    if (kept / "progress").is_dir() and not any((kept / "progress").iterdir()):
        (kept / "progress").rmdir()


def keep_runs(a, name: str, back: bool) -> None:
    """Copy checkpoint folder ``<work-dir>/<name>_checkpoints`` to ``<keep-dir>/<name>`` (``back``: the
    other way): its identity and every finished run the target lacks (run folders are written whole, by a
    rename), and the running runs' progress files as ``keep_progress`` says (only with
    ``a.keep_progress``)."""
    if not a.keep_dir:
        return
    work, kept = a.work_dir / f"{name}_checkpoints", ROOT / a.keep_dir / name
    src, dst = (kept, work) if back else (work, kept)
    if not (src / "identity.json").is_file():
        return
    (dst / "runs").mkdir(parents=True, exist_ok=True)
    if not (dst / "identity.json").is_file() or not back:
        shutil.copy2(src / "identity.json", dst / "identity.json")
    for run in sorted((src / "runs").glob("[!.]*")):
        if not (dst / "runs" / run.name / "summary.json").is_file():
            tmp = dst / "runs" / f".{run.name}-copy"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(run, tmp)
            shutil.rmtree(dst / "runs" / run.name, ignore_errors=True)
            os.replace(tmp, dst / "runs" / run.name)
            log(f"{'restored' if back else 'kept'} {run.name} of {name} -> {dst}")
    keep_progress(src, dst, back, carry=getattr(a, "keep_progress", False))


def train(tree: Path, a, data: Path, name: str, publish_dir: str, overrides: dict[str, list[str]],
          after=None) -> int:
    """Stage 03 on ``data``'s dataset into ``<work-dir>/<name>`` (checkpoints ``<name>_checkpoints``) with the
    profile's flags (``overrides`` replace some), called again while it exits 75; ``after()`` after each
    call that wrote a report. -> 0 when complete, else the failing exit code."""
    flags: dict[str, list[str]] = {}
    for tok in profile_args(tree, "03", a.profile):
        if tok.startswith("--"):
            key = tok
            flags[key] = []
        else:
            flags[key].append(tok)
    flags.update(overrides)
    publish = ["--publish-dir", str(ROOT / publish_dir)] if publish_dir else []
    # a step that completed with these flags is not called again (its report and published pages stay as they
    # were written; delete the marker to rebuild them)
    marker = a.work_dir / f"{name}.complete"
    done_before = marker.read_text().splitlines() if marker.is_file() else []
    key = shlex.join(t for k, v in sorted(flags.items()) for t in (k, *v))
    if key in done_before:
        log(f"{name}: complete with these settings ({marker}); skipped")
        return 0
    keep_runs(a, name, back=True)
    while True:
        t0 = time.monotonic()
        rc = call(tree, [sys.executable, "stages/03_train_unet.py", "--out-dir", str(a.work_dir / name),
                         "--dataset-dir", str(data / "dataset"), "--checkpoint-dir",
                         str(a.work_dir / f"{name}_checkpoints"), "--resume", "--max-minutes",
                         str(a.max_minutes), *publish, *(t for k, v in flags.items() for t in (k, *v))])
        log(f"stage 03 ({name}) exited {rc} after {(time.monotonic() - t0) / 60:.1f} min")
        keep_runs(a, name, back=False)
        if rc in (0, STOPPED) and after is not None:
            after()
        if rc == 0:
            log(f"{name} complete: every (variant, seed) is trained and the report is final")
            marker.write_text("".join(f"{line}\n" for line in [*done_before, key]))
            return 0
        if rc != STOPPED:
            log("stage 03 failed; re-run this command after fixing it (finished runs are kept)")
            return rc


if __name__ == "__main__":
    raise SystemExit(main())
