"""The GPU benchmark suites, each one device call's worth of `bench/` scripts with their arguments.

    python bench/gpu_suites.py physics        # ~9.5 min, H100: 1024 / 4096 / 8192 envs, slot sweep at 4096
    python bench/gpu_suites.py physics-more   # ~4 min: the max_contact_points row + per-phase step breakdown
    python bench/gpu_suites.py throughput     # ~8 min: solver-row cuts + training steps/s per recipe
    python bench/gpu_suites.py --list

Every suite writes its reports into results/bench/ (each report names its device and date) and a log per
command into --log-dir; with --out (e.g. $OUT on a device call) the reports and logs are copied there too.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
B = "bench"
SUITES: dict[str, list[tuple[list[str], str | None]]] = {
    "physics": [
        (
            [
                f"{B}/physics_throughput.py",
                "--num-envs",
                "1024",
                "4096",
                "8192",
                "--slot-sweep",
                "0",
                "4",
                "8",
                "--slot-sweep-envs",
                "4096",
                "--repeats",
                "2",
                "--no-variants",
                "--control-steps",
                "50",
                "--out",
                "results/bench/physics_gpu.md",
            ],
            "results/bench/physics_gpu.md",
        )
    ],
    "physics-more": [
        (
            [
                f"{B}/physics_throughput.py",
                "--num-envs",
                "--slot-sweep",
                "--slot-sweep-envs",
                "4096",
                "--repeats",
                "2",
                "--control-steps",
                "50",
                "--out",
                "results/bench/physics_gpu_variants.md",
            ],
            "results/bench/physics_gpu_variants.md",
        ),
        ([f"{B}/step_breakdown.py", "--num-envs", "4096", "--slot-counts", "0", "4"], None),
    ],
    "throughput": [
        (
            [
                f"{B}/physics_throughput.py",
                "--num-envs",
                "--slot-sweep",
                "--slot-sweep-envs",
                "4096",
                "--no-variants",
                "--control-steps",
                "50",
                "--repeats",
                "2",
                "--row-cut-labels",
                "default",
                "condim 1 + legs_waist",
                "condim 1 + legs_waist + ls 5",
                "--out",
                "results/bench/physics_rowcuts_gpu.md",
            ],
            "results/bench/physics_rowcuts_gpu.md",
        ),
        (
            [
                f"{B}/train_throughput.py",
                "--num-envs",
                "4096",
                "--iterations",
                "5",
                "--cases",
                "paper",
                "walk_flat",
                "walk_flat+cuts",
                "walk_terrain",
                "walk_terrain+cuts",
                "--out",
                "results/bench/train_gpu.md",
            ],
            "results/bench/train_gpu.md",
        ),
    ],
}
"""suite -> [(script argv, the report it writes or None)]."""


def run_suite(name: str, log_dir: Path, out: Path | None) -> int:
    """Run the suite's commands in order (each logged); the first failure's exit status, else 0."""
    log_dir.mkdir(parents=True, exist_ok=True)
    status = 0
    for i, (argv, report) in enumerate(SUITES[name]):
        log = log_dir / f"{name}_{i}.log"
        print(f"== {name} [{i}]: python {' '.join(argv)} (log {log})", flush=True)
        with open(log, "w") as f:
            rc = subprocess.call([sys.executable, *argv], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        print(log.read_text()[-3000:], flush=True)
        status = status or rc
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            shutil.copy(log, out / log.name)
            if report and (ROOT / report).is_file():
                shutil.copy(ROOT / report, out / Path(report).name)
    return status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("suite", nargs="?", choices=sorted(SUITES))
    ap.add_argument("--list", action="store_true", help="print the suites and their commands")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "artifacts" / "bench_logs")
    ap.add_argument("--out", type=Path, help="also copy the reports and logs here (a device call's $OUT)")
    a = ap.parse_args(argv)
    if a.list or not a.suite:
        for name, cmds in SUITES.items():
            print(name)
            for argv_, _ in cmds:
                print("   python " + " ".join(argv_))
        return 0
    return run_suite(a.suite, a.log_dir, a.out)


if __name__ == "__main__":
    raise SystemExit(main())
