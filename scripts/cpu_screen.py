"""The CPU screen of the walking recipes (issue #31): stage 01 on the native backend with the lean CPU
learner, every arm side by side with the same settings, resumable to the profile's iteration count.

Each arm is ``gaphl.rl.arms``' stage-01 process (same seed, env count, learner and budget; its own
``--recipe``), with the flags of pipeline.yaml's ``cpu_native`` profile (the one definition of the CPU
learner) and one native thread each, so two arms share a 2-core machine evenly. Run it again with the same
``--work`` to continue every arm from its checkpoint; ``arms report`` tabulates them at equal env steps.

    python scripts/cpu_screen.py --work artifacts/screen_native --arms walk_flat walk_flat_v2 --minutes 60
    python -m gaphl.rl.arms report --work artifacts/screen_native --out results/train/walk_screen_native.md

Its process group id goes to ``<work>/screen.pgid``: ``kill -STOP -<pgid>`` pauses the screen (for a
benchmark on an idle machine), ``kill -CONT -<pgid>`` continues it; the wall-clock budget keeps counting.
"""

from __future__ import annotations

import argparse
import os
import subprocess
from pathlib import Path

from gaphl.core.cli import params_to_argv
from gaphl.core.fileio import write_text_atomic
from gaphl.rl import arms
from gaphl.runner.config import load_pipeline, resolve_params, stage_inputs

ROOT = Path(__file__).resolve().parents[1]
PROFILE = "cpu_native"
ARM_FLAGS = ("seed", "recipe", "methods")
"""Stage-01 params the arms driver sets itself (per arm or for all)."""


def learner_flags(profile: str = PROFILE, native_threads: int = 1) -> list[str]:
    """Stage 01's flags under ``profile`` without the ones the arms driver sets, plus the native thread
    count."""
    pipeline = load_pipeline(ROOT / "pipeline.yaml")
    params = stage_inputs(resolve_params(pipeline, pipeline.stage("01_train_teacher_student"), profile))
    params = {k: v for k, v in params.items() if k not in ARM_FLAGS}
    return [*params_to_argv(params), "--native-threads", str(native_threads)]


def git_sha() -> str:
    out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    return out.stdout.strip() or "unknown"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--arms", nargs="+", required=True, help="NAME or NAME=RECIPE (gaphl.rl.arms)")
    p.add_argument("--minutes", type=float, required=True, help="each arm's --max-minutes in this call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", default=PROFILE)
    a = p.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    write_text_atomic(a.work / "screen.pgid", f"{os.getpgrp()}\n")
    threads = max(1, (os.cpu_count() or 2) // len(a.arms))
    flags = learner_flags(a.profile, threads)
    print(f"[screen] {len(a.arms)} arms, {threads} native thread(s) each: {' '.join(flags)}", flush=True)
    codes = arms.run_arms(a.work, [arms.Arm.parse(s) for s in a.arms], a.minutes, a.seed, flags,
                          arms.provenance(git_sha()), gpu_share=0.9)
    return 0 if all(c in (0, arms.EXIT_STOPPED_EARLY) for c in codes.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
