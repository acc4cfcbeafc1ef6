"""Stage 04 on every arm of an A/B, and the table that compares them (the CPU side of a device call).

After ``python -m gaphl.rl.arms unpack``, each arm's policy is in ``<work>/<arm>/01/policies``. This runs
stage 04 on each (``--backend native``, the walking cells of every session's table: flat, the paper's four
cells and the 10 cm stairs, teacher and student, 128 rollouts a cell, ``--seed 1``) into
``<work>/<arm>/04``, and with ``--unet-dir`` the student through the full loop on the paper's four cells
into ``<work>/<arm>/04_unet``; an arm whose stage-04 folder holds a ``success.json`` is not run again. Then
it prints one table, successes of each cell as teacher / student per arm, and the totals of the six cells,
the torque-limit failures and the leg contacts (results/train/walk.md, session 21, by hand before this).

    python -m gaphl.rl.arms_eval --work artifacts/ab9 \
        --baseline 5735=results/train/walk_terrain_stiff_stop_h100_eval_128.json \
        [--unet-dir artifacts/bg/unet_paper_walk/03_level_stones60k_32000steps/unet]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from gaphl.rl import arms

ROOT = Path(__file__).resolve().parents[3]
CELLS = ("flat_forward_0.5", "stairs15_backward_0.5", "stairs20_forward_0.5", "stairs20_forward_0.8",
         "gap40_forward_0.5", "stairs10_forward_0.5")
PAPER_CELLS = CELLS[1:5]


def stage04_argv(policies_dir: Path, out_dir: Path, num_rollouts: int, seed: int,
                 unet_dir: Path | None = None, heading_hold_per_s: float = 0.0) -> list[str]:
    """Stage 04's command line: teacher + student on ``CELLS`` (noisy map), or with ``unet_dir`` the student
    through the full loop on ``PAPER_CELLS``; ``heading_hold_per_s`` > 0 holds the spawn heading."""
    argv = [sys.executable, str(ROOT / "stages" / "04_eval_sim.py"), "--out-dir", str(out_dir),
            "--policies-dir", str(policies_dir), "--backend", "native", "--num-rollouts", str(num_rollouts),
            "--seed", str(seed), "--no-trace", "--no-videos", "--heading-hold-per-s", str(heading_hold_per_s)]
    if unet_dir is None:
        return [*argv, "--scenarios", *CELLS, "--actors", "teacher", "student", "--modes", "height_noisy"]
    return [*argv, "--unet-dir", str(unet_dir), "--scenarios", *PAPER_CELLS, "--actors", "student",
            "--modes", "unet"]


def comparison_table(results: dict[str, list[dict]]) -> str:
    """{column name: stage-04 cells (success.json's "cells")} -> a markdown table: successes per scenario as
    teacher / student (``-`` where a column lacks one), then the totals over the scenarios, the torque-limit
    failures and the body-contact failures on a leg."""
    def count(cells: list[dict], scenario: str | None, teacher: bool, what: str) -> int | None:
        rows = [c for c in cells if c["method"].endswith("_teacher") == teacher
                and (scenario is None or c["scenario"] == scenario)]
        if not rows:
            return None
        if what == "successes":
            return sum(c["successes"] for c in rows)
        if what == "torque_limit":
            return sum(c["reasons"].get("torque_limit", 0) for c in rows)
        return sum(c.get("body_contact_parts", {}).get("leg", 0) for c in rows)

    def pair(cells: list[dict], scenario: str | None, what: str = "successes") -> str:
        t, s = (count(cells, scenario, teacher, what) for teacher in (True, False))
        return f"{'-' if t is None else t} / {'-' if s is None else s}"

    names = list(results)
    scenarios = list(dict.fromkeys(c["scenario"] for cells in results.values() for c in cells))
    lines = ["| cell (teacher / student) | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for sc in scenarios:
        lines.append(f"| {sc} | " + " | ".join(pair(results[n], sc) for n in names) + " |")
    for label, what in (("all cells", "successes"), ("torque-limit failures", "torque_limit"),
                        ("leg contacts", "leg")):
        lines.append(f"| {label} | " + " | ".join(pair(results[n], None, what) for n in names) + " |")
    return "\n".join(lines)


def load_cells(folder: Path) -> list[dict]:
    """A stage-04 output folder (or its eval/, or a success.json kept elsewhere) -> its cells."""
    if folder.is_file():
        path = folder
    else:
        path = folder / "eval" / "success.json" if (folder / "eval").is_dir() else folder / "success.json"
    return json.loads(path.read_text())["cells"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gaphl.rl.arms_eval", description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--num-rollouts", type=int, default=128)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--unet-dir", type=Path, default=None, help="also the full loop (stage 03's unet/)")
    ap.add_argument("--heading-hold-per-s", type=float, default=0.0,
                    help="stage 04's --heading-hold-per-s (0.5: the spawn heading held as in training); the "
                    "runs go to <arm>/04_hold*")
    ap.add_argument("--baseline", action="append", default=[], metavar="NAME=PATH",
                    help="a stage-04 folder or success.json judged before (e.g. the kept policy's, "
                    "results/train/walk_terrain_stiff_stop_h100_eval_128.json) as a first column")
    a = ap.parse_args(argv)
    recorded = [arms.Arm(**x) for x in arms.load_state(a.work)["arms"]]
    if not recorded:
        ap.error(f"no arms recorded in {a.work}/arms.json (run `python -m gaphl.rl.arms unpack` first)")
    results = {name: load_cells(Path(d)) for name, _, d in (b.partition("=") for b in a.baseline)}
    for arm in recorded:
        policies = arms.arm_dirs(a.work, arm)["out"] / "policies"
        for sub, unet_dir in (("04", None), ("04_unet", a.unet_dir)):
            if sub == "04_unet" and unet_dir is None:
                continue
            out = a.work / arm.name / (sub.replace("04", "04_hold") if a.heading_hold_per_s else sub)
            if not (out / "eval" / "success.json").is_file():
                rc = subprocess.call(stage04_argv(policies, out, a.num_rollouts, a.seed, unet_dir,
                                                  a.heading_hold_per_s))
                if rc != 0:
                    print(f"[arms_eval] stage 04 failed for {arm.name} ({sub}): exit {rc}", file=sys.stderr)
                    return rc
            results[f"{arm.name}{' (U-Net)' if unet_dir else ''}"] = load_cells(out)
    print(comparison_table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
