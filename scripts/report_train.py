"""Summarize a stage-01 output folder as a markdown table (for results/train/): progress of every method.

    python scripts/report_train.py artifacts/gpu_run/01 --out results/train/gpu.md --title "..." [--rows 12]

Reads ``metrics.json`` and ``curves/<method>/metrics.jsonl`` (the curves), ``run_info/summary.json`` (device
and wall time: ``methods[m].device_kind``, ``wall_s``) and ``run_info/<method>/timings.jsonl``
(``env_steps_per_s``; "compile + first iteration" = ``env_setup_s + compile_s + first_iteration_s`` of its
first row). Older runs (committed under results/ and checkpoints/) kept these in ``metrics.json`` (``device``,
``wall_s``) and in the metrics rows (``env_steps_per_s``, ``compile_and_first_iteration_s``): read there when
run_info/ lacks them. Copies ``curves/*.png`` beside ``--out`` (prefixed with the out file's stem). Every
number comes from those files.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path

from gaphl.core.fileio import write_text_atomic


def fmt(v, nd=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


CTRL_DT_S = 0.02  # per-step metrics -> per second of sim


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.is_file() else []


def _finite(v) -> bool:
    return isinstance(v, int | float) and math.isfinite(v)


def device_and_wall(stage_out: Path, summary: dict) -> tuple[str | None, float | None]:
    """(device, stage wall time s): run_info/summary.json (the methods' device kinds, distinct, in order),
    else the old metrics.json keys ``device`` / ``wall_s``."""
    path = stage_out / "run_info" / "summary.json"
    info = json.loads(path.read_text()) if path.is_file() else {}
    kinds = [t.get("device_kind") for t in info.get("methods", {}).values() if t.get("device_kind")]
    device = ", ".join(dict.fromkeys(kinds)) if kinds else summary.get("device")
    wall = info.get("wall_s", summary.get("wall_s"))
    return device, wall


def method_speed(stage_out: Path, method: str, rows: list[dict]) -> tuple[float | None, float | None]:
    """(median env steps/s, compile + first iteration s) of one method: run_info/<method>/timings.jsonl, else
    the old metrics rows' ``env_steps_per_s`` / ``compile_and_first_iteration_s``."""
    timings = read_jsonl(stage_out / "run_info" / method / "timings.jsonl")
    sps = [t["env_steps_per_s"] for t in timings if _finite(t.get("env_steps_per_s"))
           and t["env_steps_per_s"] > 0]
    if not sps:
        sps = [r["env_steps_per_s"] for r in rows if _finite(r.get("env_steps_per_s"))
               and r["env_steps_per_s"] > 0]
    parts = [timings[0].get(k) for k in ("env_setup_s", "compile_s", "first_iteration_s")] if timings else []
    if parts and all(_finite(p) for p in parts):
        compile_s = sum(parts)
    else:
        compile_s = next((r["compile_and_first_iteration_s"] for r in rows
                          if _finite(r.get("compile_and_first_iteration_s"))), None)
    return (sorted(sps)[len(sps) // 2] if sps else None), compile_s


def probe_table(rows: list[dict], picks: list[int]) -> list[str]:
    """Walking probes (gaphl.sim.env.PROBE_METRICS, gaphl.rl.ppo): per second of sim where it is a rate."""
    if not rows or not any("probe/reward_unclipped" in r for r in rows):
        return []
    types = sorted({k.split("/", 1)[1] for r in rows for k in r if k.startswith("terrain_level/")} -
                   {"teacher", "student", "all"})
    head = ["iteration", "env steps", "unclipped reward /s", "raw |w_xy|^2", "air time s",
            "tracking_lin_vel /s",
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("stage_out", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", default="Stage 01 training record")
    ap.add_argument("--rows", type=int, default=12)
    ap.add_argument("--note", default="")
    a = ap.parse_args(argv)

    summary = json.loads((a.stage_out / "metrics.json").read_text())
    lines = [f"# {a.title}", ""]
    if a.note:
        lines += [a.note, ""]
    device, wall_s = device_and_wall(a.stage_out, summary)
    lines += [f"Device: `{device}`; stage wall time {fmt(wall_s, 0)} s; complete: {summary.get('complete')}.",
              ""]
    for method, s in summary["methods"].items():
        rows = read_jsonl(a.stage_out / "curves" / method / "metrics.jsonl")
        sps, compile_s = method_speed(a.stage_out, method, rows)
        lines += [f"## {method}", "",
                  f"{s['iterations']} iterations, {s['env_steps']:,} env steps; env steps/s "
                  f"(training, incl. the update) median {fmt(sps, 0)}; compile + first iteration "
                  f"{fmt(compile_s, 0)} s.", "",
                  "| iteration | env steps | episode return | episode length (steps) | terrain "
                  "level teacher | terrain level student | student share | KL | learning rate | action std |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        n = len(rows)
        picks = sorted({0, n - 1,
                        *(round(i * (n - 1) / max(a.rows - 1, 1)) for i in range(a.rows))}) if n else []
        for i in picks:
            r = rows[i]
            lines.append(f"| {r['iteration']} | {r['env_steps']:,} | {fmt(r.get('episode_return'))} | "
                         f"{fmt(r.get('episode_length'), 1)} | {fmt(r.get('terrain_level/teacher'), 2)} | "
                         f"{fmt(r.get('terrain_level/student'), 2)} | {fmt(r.get('student_ratio'), 2)} | "
                         f"{fmt(r.get('kl'), 4)} | {fmt(r.get('learning_rate'), 6)} | "
                         f"{fmt(r.get('action_std'), 3)} |")
        lines.append("")
        lines += probe_table(rows, picks)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    for png in sorted((a.stage_out / "curves").glob("*.png")):
        dst = a.out.parent / f"{a.out.stem}_{png.name}"
        shutil.copyfile(png, dst)
        lines.append(f"![{png.stem}]({dst.name})")
    write_text_atomic(a.out, "\n".join(lines) + "\n")
    print(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
