"""Issue #18: stage-01 env steps/s of `sts` data parallel over N devices at a fixed per-device batch, and the
four methods side by side (one device each) -> results/bench/multi_gpu.md.

    python bench/multi_gpu.py                      # N = 1 2 4 8 (those the host has) and `side` (4+ devices)
    python bench/multi_gpu.py 1 2 --iterations 20 --per-device-envs 4096 [--out $OUT] [-- <stage-01 flags>]

Each case is one stage-01 run (the gpu profile's flags from pipeline.yaml, recipe paper) for --iterations
iterations; the table takes env steps/s of its last logged block (training incl. the update, without the
compile) from the run's run_info/summary.json. Flags after `--` go to every run (e.g. the tests' fake env).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from gaphl.core.cli import params_to_argv, split_passthrough
from gaphl.core.fileio import write_text_atomic
from gaphl.runner.config import load_pipeline, resolve_params, stage_inputs

ROOT = Path(__file__).resolve().parents[1]
STAGE = "01_train_teacher_student"
REPORT = ROOT / "results" / "bench" / "multi_gpu.md"


def stage_argv(profile: str = "gpu") -> list[str]:
    """The runner's stage-01 flags for ``profile`` (what `make stage STAGE=01 PROFILE=gpu` would pass)."""
    pipeline = load_pipeline(ROOT / "pipeline.yaml")
    stage = pipeline.stage(STAGE)
    return params_to_argv(stage_inputs(resolve_params(pipeline, stage, profile)))


def case_flags(case: str, per_device_envs: int, num_devices: int) -> list[str] | None:
    """Stage-01 flags of one case (``"side"`` or a device count), None when the host has too few devices."""
    if case == "side":
        return ["--methods", "sts", "cts", "baseline", "sts_nogait", "--ppo.num-envs", str(per_device_envs)]
    n = int(case)
    if n > num_devices:
        return None
    return ["--methods", "sts", "--ppo.num-envs", str(per_device_envs * n), "--devices-per-method", str(n)]


def summary(work: Path, case: str) -> dict | None:
    p = work / case / "run_info" / "summary.json"
    return json.loads(p.read_text()) if p.is_file() else None


def report(work: Path, per_device_envs: int, iterations: int) -> str:
    """The markdown table of every case that finished (N rows against N = 1; the side-by-side section)."""
    lines = [
        "# Multi-GPU stage-01 throughput (issue #18)",
        "",
        f"`python bench/multi_gpu.py`: stage 01 (gpu profile flags, recipe paper) for {iterations} "
        f"iterations, {per_device_envs} envs per device; env steps/s of the last logged block of iterations "
        "(training incl. the update, without the compile; each run's run_info/summary.json).",
        "",
        "## One method (sts) data parallel over N devices",
        "",
        "| N | num_envs | device | env steps/s | per device | per device vs N=1 | compile s |",
        "|---|---|---|---|---|---|---|",
    ]
    base = None
    for n in (1, 2, 4, 8):
        s = summary(work, str(n))
        if not s:
            continue
        t = s["methods"]["sts"]
        sps = t["env_steps_per_s"]
        base = sps if n == 1 else base
        eff = f"{sps / n / base:.2f}" if base else "-"
        lines.append(
            f"| {n} | {per_device_envs * n} | {t['device_kind']} | {sps:,.0f} | {sps / n:,.0f} | {eff} | "
            f"{t['compile_s']:.0f} |"
        )
    s = summary(work, "side")
    if s:
        lines += [
            "",
            "## The four methods side by side, one device each",
            "",
            f"Stage wall time {s['wall_s']:.0f} s for all four "
            f"({s['concurrent_device_groups']} device groups).",
            "",
            "| method | devices | env steps/s | compile s | wall s |",
            "|---|---|---|---|---|",
        ]
        for m, t in s["methods"].items():
            visible = (
                f"CUDA_VISIBLE_DEVICES={t['cuda_visible_devices']}: " if t.get("cuda_visible_devices") else ""
            )
            lines.append(
                f"| {m} | {visible}{', '.join(t['devices'])} ({t['device_kind']}) | "
                f"{t['env_steps_per_s']:,.0f} | {t['compile_s']:.0f} | {t['wall_s']:.0f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv, extra = split_passthrough(argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "cases", nargs="*", help="device counts and/or 'side' (default: 1 2 4 8 that fit, side on 4+)"
    )
    ap.add_argument("--per-device-envs", type=int, default=4096)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--work", type=Path, default=ROOT / "artifacts" / "bench_multi")
    ap.add_argument("--out", type=Path, help="also copy the report and the log here")
    a = ap.parse_args(argv)
    import jax

    ndev = jax.local_device_count()
    cases = a.cases or [str(n) for n in (1, 2, 4, 8) if n <= ndev] + (["side"] if ndev >= 4 else [])
    a.work.mkdir(parents=True, exist_ok=True)
    log = a.work / "bench.log"
    base = stage_argv()
    with open(log, "a") as f:
        f.write(
            f"== {ndev} device(s), {a.per_device_envs} envs per device, {a.iterations} iterations: {cases}\n"
        )
        for case in cases:
            flags = case_flags(case, a.per_device_envs, ndev)
            if flags is None:
                f.write(f"== skip N={case}: only {ndev} device(s)\n")
                continue
            shutil.rmtree(a.work / case, ignore_errors=True)
            cmd = [
                sys.executable,
                str(ROOT / "stages" / f"{STAGE}.py"),
                "--out-dir",
                str(a.work / case),
                *base,
                "--num-iterations",
                str(a.iterations),
                "--log-every",
                "10",
                "--checkpoint-every",
                "100000",
                *flags,
                *extra,
            ]
            f.write("== " + " ".join(cmd) + "\n")
            f.flush()
            rc = subprocess.call(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
            f.write(f"== {case}: exit {rc}\n")
            f.flush()
    text = report(a.work, a.per_device_envs, a.iterations)
    write_text_atomic(REPORT, text)
    print(text)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPORT, a.out / REPORT.name)
        shutil.copy(log, a.out / log.name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
