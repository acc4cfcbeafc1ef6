"""Rebuild a run folder's terrain levels for a transfer checkpoint that predates ``curriculum.npz``.

    python scripts/curriculum_from_metrics.py checkpoints/walk_terrain_head_h100 \\
        --recipe walk_terrain_v4_limits_noclock --num-envs 4096

A transfer checkpoint saved since session 18 carries every env's terrain type and level, and a run started
from it goes on at those levels (``training_run.continue_curriculum``). Older ones (iteration 5121 of
``walk_terrain_head_h100``) restart the curriculum at levels 0-2, which cost about 300 iterations (3-4 device
minutes) to climb back in session 18. This writes ``<run>/curriculum.npz`` from what the run did log: the
``terrain_level/<type>`` means of the metrics row at the checkpoint's iteration
(``checkpoint.curriculum_from_level_means``; the recipe gives the tile types and their weights), and
``<run>/curriculum_provenance.json`` beside it (source row, means, rule). ``arms restore`` puts it into the
restored checkpoint (``arms._place_curriculum``); a checkpoint with its own file keeps that one.
"""

from __future__ import annotations

import argparse
import gzip
import json
import re
from pathlib import Path

import numpy as np

from gaphl.core.fileio import write_atomic, write_json_atomic
from gaphl.rl import checkpoint, recipes


def checkpoint_iteration(run: Path) -> int:
    """The iteration of the run folder's (newest) ``ckpt_transfer_iter<N>.tgz``."""
    tgz = sorted(run.glob("ckpt_transfer_iter*.tgz"))
    if not tgz:
        raise SystemExit(f"{run}: no ckpt_transfer_iter*.tgz")
    return int(re.fullmatch(r"ckpt_transfer_iter(\d+)\.tgz", tgz[-1].name).group(1))


def level_means(run: Path, iteration: int, types: tuple[str, ...]) -> dict[str, float]:
    """``terrain_level/<type>`` of the metrics row at ``iteration`` (``<run>/metrics.jsonl.gz``)."""
    rows = [json.loads(line) for line in gzip.open(run / "metrics.jsonl.gz", "rt") if line.strip()]
    row = next((r for r in rows if r.get("iteration") == iteration), None)
    if row is None:
        raise SystemExit(f"{run}/metrics.jsonl.gz: no row at iteration {iteration}")
    means = {t: row.get(f"terrain_level/{t}") for t in dict.fromkeys(types)}
    if any(v is None for v in means.values()):
        raise SystemExit(f"{run}: iteration {iteration} logs no level for "
                         f"{sorted(t for t, v in means.items() if v is None)}")
    return means


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a run folder of `arms save` (transfer tgz + metrics.jsonl.gz)")
    ap.add_argument("--recipe", required=True, help="the recipe whose tile types the levels are for")
    ap.add_argument("--num-envs", type=int, default=4096, help="envs of the run that goes on (4096 on a GPU)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if (args.run / checkpoint.CURRICULUM_FILE).exists():
        raise SystemExit(f"{args.run / checkpoint.CURRICULUM_FILE} exists; remove it to rebuild it")
    types = tuple(recipes.get(args.recipe).env.terrain_types)
    iteration = checkpoint_iteration(args.run)
    means = level_means(args.run, iteration, types)
    out = checkpoint.curriculum_from_level_means(types, means, args.num_envs, args.seed)
    write_atomic(args.run / checkpoint.CURRICULUM_FILE, lambda tmp: np.savez(tmp, **out))
    write_json_atomic(args.run / "curriculum_provenance.json", {
        "source": f"metrics.jsonl.gz, iteration {iteration}: terrain_level/<type> (teacher envs' means)",
        "recipe": args.recipe, "num_envs": args.num_envs, "seed": args.seed, "level_means": means,
        "rebuilt_mean": float(out["terrain_level"].mean()),
        "rule": "env i on terrain_types[i mod K]; per type floor(m) and floor(m)+1 in the shares giving "
                "mean m (checkpoint.curriculum_from_level_means); the spread within a type is not logged, "
                "not restored",
    })
    print(f"wrote {args.run / checkpoint.CURRICULUM_FILE}: {args.num_envs} envs, mean level "
          f"{out['terrain_level'].mean():.2f} (iteration {iteration}: "
          + ", ".join(f"{t} {m:.2f}" for t, m in means.items()) + ")")


if __name__ == "__main__":
    main()
