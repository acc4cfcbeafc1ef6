"""Summarize a stage-01 output folder as a markdown table (for results/train/): progress of every method.

    python scripts/report_train.py artifacts/gpu_run/01 --out results/train/gpu.md --title "..." [--rows 12]

Reads ``metrics.json`` and ``curves/<method>/metrics.jsonl``; copies ``curves/*.png`` beside ``--out``
(prefixed with the out file's stem). Every number comes from those files.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path


def fmt(v, nd=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


CTRL_DT_S = 0.02  # per-step metrics -> per second of sim


def probe_table(rows: list[dict], picks: list[int]) -> list[str]:
    """Walking probes (gaphl.env.PROBE_METRICS, gaphl.ppo): per second of sim where it is a rate."""
    if not rows or not any("probe/reward_unclipped" in r for r in rows):
        return []
    types = sorted({k.split("/", 1)[1] for r in rows for k in r if k.startswith("terrain_level/")} -
                   {"teacher", "student", "all"})
    head = ["iteration", "env steps", "unclipped reward /s", "raw |w_xy|^2", "air time s", "tracking_lin_vel /s",
            "episode distance m", "walked > 4 m", "survival /24 steps", "curriculum", "penalty factor",
            *[f"level {t}" for t in types]]
    out = ["Walking probes:", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i in picks:
        r = rows[i]
        def per_s(k, r=r):
            return None if r.get(k) is None else r[k] / CTRL_DT_S

        vals = [str(r["iteration"]), f"{r['env_steps']:,}", fmt(per_s("probe/reward_unclipped")),
                fmt(r.get("probe/ang_vel_xy_sq")), fmt(r.get("probe/air_time_s")),
                fmt(per_s("reward/tracking_lin_vel")), fmt(r.get("probe/episode_distance_m"), 2),
                fmt(r.get("probe/walked_4m_share"), 2), fmt(r.get("probe/survival")),
                fmt(r.get("curriculum_progress"), 2), fmt(r.get("penalty_scale"), 2),
                *[fmt(r.get(f"terrain_level/{t}"), 2) for t in types]]
        out.append("| " + " | ".join(vals) + " |")
    return out + [""]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("stage_out", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", default="Stage 01 training record")
    ap.add_argument("--rows", type=int, default=12)
    ap.add_argument("--note", default="")
    a = ap.parse_args()

    summary = json.loads((a.stage_out / "metrics.json").read_text())
    lines = [f"# {a.title}", ""]
    if a.note:
        lines += [a.note, ""]
    lines += [f"Device: `{summary.get('device')}`; stage wall time {fmt(summary.get('wall_s'), 0)} s; "
              f"complete: {summary.get('complete')}.", ""]
    for method, s in summary["methods"].items():
        rows = [json.loads(x) for x in (a.stage_out / "curves" / method / "metrics.jsonl").read_text().splitlines() if x]
        sps = [r["env_steps_per_s"] for r in rows if r.get("env_steps_per_s") and math.isfinite(r["env_steps_per_s"])]
        compile_s = next((r["compile_and_first_iteration_s"] for r in rows if "compile_and_first_iteration_s" in r), None)
        lines += [f"## {method}", "",
                  f"{s['iterations']} iterations, {s['env_steps']:,} env steps; env steps/s (training, incl. the "
                  f"update) median {fmt(sorted(sps)[len(sps) // 2] if sps else None, 0)}; compile + first iteration "
                  f"{fmt(compile_s, 0)} s.", "",
                  "| iteration | env steps | episode return | episode length (steps) | terrain level teacher | "
                  "terrain level student | student share | KL | learning rate | action std |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        n = len(rows)
        picks = sorted({0, n - 1, *(round(i * (n - 1) / max(a.rows - 1, 1)) for i in range(a.rows))}) if n else []
        for i in picks:
            r = rows[i]
            lines.append(f"| {r['iteration']} | {r['env_steps']:,} | {fmt(r.get('episode_return'))} | "
                         f"{fmt(r.get('episode_length'), 1)} | {fmt(r.get('terrain_level/teacher'), 2)} | "
                         f"{fmt(r.get('terrain_level/student'), 2)} | {fmt(r.get('student_ratio'), 2)} | "
                         f"{fmt(r.get('kl'), 4)} | {fmt(r.get('learning_rate'), 6)} | {fmt(r.get('action_std'), 3)} |")
        lines.append("")
        lines += probe_table(rows, picks)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    for png in sorted((a.stage_out / "curves").glob("*.png")):
        dst = a.out.parent / f"{a.out.stem}_{png.name}"
        shutil.copyfile(png, dst)
        lines.append(f"![{png.stem}]({dst.name})")
    tmp = a.out.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(a.out)
    print(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
