"""A/B table and figure of stage-01 runs on the same step budget (results/train/walk.md).

    python scripts/compare_runs.py --run paper=PATH/metrics.jsonl --run walk=PATH/metrics.jsonl \\
        --out results/train/walk_screen.md --title "..." [--points 8]

For each run, the walking probes at matched env-step points (the nearest logged iteration at or below each
point, up to the shortest run) and a figure of the probes over env steps beside --out. Every number comes from
the metrics.jsonl files given.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

CTRL_DT_S = 0.02
PROBES = (  # key, label, per-second factor
    ("probe/reward_unclipped", "unclipped reward /s", 1 / CTRL_DT_S),
    ("probe/ang_vel_xy_sq", "raw |w_xy|^2 (rad^2/s^2)", 1.0),
    ("probe/air_time_s", "air time at touchdown (s)", 1.0),
    ("reward/tracking_lin_vel", "tracking_lin_vel /s", 1 / CTRL_DT_S),
    ("probe/tracking_lin_vel", "raw tracking_lin_vel", 1.0),
    ("probe/episode_distance_m", "episode distance (m)", 1.0),
    ("episode_length", "episode length (steps)", 1.0),
    ("action_std", "action std", 1.0),
)


def load(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def value(r: dict, key: str, factor: float):
    v = r.get(key)
    return None if v is None or not math.isfinite(v) else v * factor


def fmt(v):
    return "-" if v is None else f"{v:.3f}"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", action="append", required=True, help="LABEL=path/to/metrics.jsonl")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", default="A/B")
    ap.add_argument("--note", default="")
    ap.add_argument("--points", type=int, default=8)
    a = ap.parse_args()
    runs = {}
    for spec in a.run:
        label, _, path = spec.partition("=")
        runs[label] = load(Path(path))
    budget = min(rs[-1]["env_steps"] for rs in runs.values())
    points = [budget * (i + 1) / a.points for i in range(a.points)]
    lines = [f"# {a.title}", ""] + ([a.note, ""] if a.note else [])
    desc = ", ".join(f"`{k}` ({len(v)} iterations, {v[-1]['env_steps']:,} env steps)"
                     for k, v in runs.items())
    lines += [f"Runs: {desc}; "
              f"compared up to {budget:,.0f} env steps (the shortest run).", ""]
    head = ["env steps", "run", *[p[1] for p in PROBES]]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for pt in points:
        for label, rs in runs.items():
            r = max((x for x in rs if x["env_steps"] <= pt), key=lambda x: x["env_steps"], default=rs[0])
            lines.append("| " + " | ".join([f"{r['env_steps']:,}", label,
                                            *[fmt(value(r, k, f)) for k, _, f in PROBES]])
                         + " |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    for ax, (key, label, factor) in zip(axes.ravel(), PROBES, strict=True):
        for name, rs in runs.items():
            pts = [(r["env_steps"], value(r, key, factor)) for r in rs if value(r, key, factor) is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), label=name)
        if not ax.lines:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("env steps", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    png = a.out.with_suffix(".png")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    lines += ["", f"![probes]({png.name})", ""]
    a.out.write_text("\n".join(lines) + "\n")
    print(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
