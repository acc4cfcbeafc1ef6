"""Recipe arms side by side on one device: an A/B(/C) of stage 01 in one call, then the winner carried on.

Device time is scarce, so arms that are compared must share one call and one GPU: each arm is its own stage-01
process (same seed, env count and budget, its own ``--recipe``) with ``1/K`` of the GPU memory
(``XLA_PYTHON_CLIENT_MEM_FRACTION``), all started at once. Every arm keeps its state in ``<work>/<arm>/``
(transfer checkpoints, metrics, policy folder), so the next call on a warm machine resumes it from ``/tmp``;
``--keep-best K`` continues only the K arms that track best so far.

    python -m gaphl.rl.arms run --work /tmp/ab --arms walk_flat walk_flat_v2 walk_flat_v2_noclock \\
        --minutes 6 --diag --report results/train/walk_ab.md -- --ppo.num-envs 4096 --checkpoint-every 50
    python -m gaphl.rl.arms run --work /tmp/ab --keep-best 1 --minutes 7 --diag ...
    python -m gaphl.rl.arms report --work /tmp/ab --out results/train/walk_ab.md
    python -m gaphl.rl.arms pack --work /tmp/ab --out $OUT   # report, logs, policies, best arm's checkpoint
    python -m gaphl.rl.arms unpack --files <files_at> --work artifacts/ab   # here: back into a work folder
    python -m gaphl.rl.arms save --work artifacts/ab --arm walk_flat_v2 --dest checkpoints/walk_flat_v2_h100
    python -m gaphl.rl.arms restore --src checkpoints/walk_flat_v2_h100 --work /tmp/ab --arm walk_flat_v2

An arm is ``NAME`` (the recipe of that name) or ``NAME=RECIPE``. Flags after ``--`` go to every arm's
stage 01. The report puts the arms' walking probes side by side at equal env steps: raw ``tracking_lin_vel``
on the training command distribution, episode distance, air time per touchdown and survival (``probe/*`` of
stage 01's metrics), and, with ``--diag``, each policy's forward speed under a fixed 0.5 m/s command
(``scripts/gait_diag.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from collections.abc import Sequence
from pathlib import Path

from gaphl.core.cli import split_passthrough
from gaphl.core.fileio import write_json_atomic, write_text_atomic

ROOT = Path(__file__).resolve().parents[3]
STAGE01 = ROOT / "stages" / "01_train_teacher_student.py"
GAIT_DIAG = ROOT / "scripts" / "gait_diag.py"
EXIT_STOPPED_EARLY = 75  # training_run.EXIT_STOPPED_EARLY (not imported: this module stays free of JAX)
METHOD = "sts"
PROBES = (
    ("probe/tracking_lin_vel", "tracking", "{:.3f}"),
    ("probe/episode_distance_m", "distance m", "{:.2f}"),
    ("probe/touchdown_air_time_s", "air time s", "{:.3f}"),
    ("probe/survival", "survival", "{:.3f}"),
    ("episode_length", "episode steps", "{:.0f}"),
    ("action_std", "action std", "{:.3f}"),
)
"""(metrics key, column, format) of the report's per-iteration table."""
LEVEL_KEYS = (("terrain_level/all", "terrain level"), ("terrain_level/pyramid_stairs_up", "stairs-up level"))
"""(metrics key, label) of the curriculum columns and panel: the mean level of the terrain curriculum (0-9)
over all envs and over the stairs-up tiles, the skill the paper's stairs cells ask for."""
SCORE_KEY = "probe/tracking_lin_vel"
SCORE_ROWS = 5
"""An arm's score: the mean raw tracking of its last SCORE_ROWS logged iterations (the flat acceptance asks
>= 0.75 of it on the training command distribution)."""


@dataclasses.dataclass(frozen=True)
class Arm:
    name: str
    recipe: str

    @staticmethod
    def parse(text: str) -> Arm:
        name, _, recipe = text.partition("=")
        if not name or "/" in name:
            raise ValueError(f"arm {text!r}: expected NAME or NAME=RECIPE")
        return Arm(name, recipe or name)


def arm_dirs(work: Path, arm: Arm) -> dict[str, Path]:
    base = work / arm.name
    return {"base": base, "out": base / "01", "ckpt": base / "ckpt", "log": base / "train.log"}


def stage01_argv(work: Path, arm: Arm, minutes: float, seed: int, extra: Sequence[str]) -> list[str]:
    d = arm_dirs(work, arm)
    return [
        sys.executable,
        str(STAGE01),
        "--out-dir",
        str(d["out"]),
        "--recipe",
        arm.recipe,
        "--methods",
        METHOD,
        "--seed",
        str(seed),
        "--checkpoint-dir",
        str(d["ckpt"]),
        "--resume",
        "--max-minutes",
        str(minutes),
        *extra,
    ]


def memory_fraction(num_arms: int, gpu_share: float = 0.9) -> str:
    """Each arm's share of the GPU memory: ``gpu_share`` split evenly. The default leaves 10 % to the driver
    and the other processes' overhead; less leaves room for another job on the same GPU: stages 02-03)."""
    if not 0.0 < gpu_share <= 1.0:
        raise ValueError(f"gpu_share must be in (0, 1], got {gpu_share}")
    return f"{gpu_share / max(num_arms, 1):.3f}"


def read_rows(work: Path, arm: Arm) -> list[dict]:
    """The arm's metrics rows (one per iteration, continued across resumes); [] before its first iteration."""
    path = arm_dirs(work, arm)["ckpt"] / METHOD / "metrics.jsonl"
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            rows.append(json.loads(line))
    return rows


def last_values(rows: Sequence[dict], key: str, n: int = SCORE_ROWS) -> list[float]:
    """``key`` of the last ``n`` logged rows that have it."""
    return [r[key] for r in rows if r.get(key) is not None][-n:]


def score(rows: Sequence[dict]) -> float:
    """Mean SCORE_KEY over the last SCORE_ROWS rows that have it (-inf without any)."""
    vals = last_values(rows, SCORE_KEY)
    return sum(vals) / len(vals) if vals else float("-inf")


def keep_best(work: Path, arms: Sequence[Arm], k: int) -> list[Arm]:
    """The k arms with the highest :func:`score` (ties keep the given order); all of them when k <= 0."""
    if k <= 0 or k >= len(arms):
        return list(arms)
    ranked = sorted(arms, key=lambda a: -score(read_rows(work, a)))
    return ranked[:k]


def load_state(work: Path) -> dict:
    path = work / "arms.json"
    return json.loads(path.read_text()) if path.is_file() else {"arms": [], "calls": []}


def run_arms(
    work: Path,
    arms: Sequence[Arm],
    minutes: float,
    seed: int,
    extra: Sequence[str],
    provenance: dict,
    gpu_share: float = 0.9,
) -> dict[str, int]:
    """Start every arm's stage 01 at once, wait for all; arm name -> exit status (0 done, 75 stopped at
    its --max-minutes checkpoint, else failed: its train.log says why)."""
    procs = {}
    for arm in arms:
        d = arm_dirs(work, arm)
        d["base"].mkdir(parents=True, exist_ok=True)
        argv = stage01_argv(work, arm, minutes, seed, extra)
        env = {
            **os.environ,
            "XLA_PYTHON_CLIENT_MEM_FRACTION": memory_fraction(len(arms), gpu_share),
            "PYTHONUNBUFFERED": "1",
        }
        log = open(d["log"], "a")  # noqa: SIM115 (closed after the process ends)
        log.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n")
        log.flush()
        procs[arm.name] = (
            subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT),
            log,
            argv,
        )
        print(f"[arms] {arm.name}: recipe {arm.recipe}, log {d['log']}", flush=True)
    codes = {}
    for name, (proc, log, _) in procs.items():
        codes[name] = proc.wait()
        log.close()
        print(f"[arms] {name}: exit {codes[name]}", flush=True)
    state = load_state(work)
    known = {a["name"] for a in state["arms"]}
    state["arms"] += [dataclasses.asdict(a) for a in arms if a.name not in known]
    state["calls"].append(
        {
            **provenance,
            "arms": [a.name for a in arms],
            "minutes": minutes,
            "gpu_share": gpu_share,
            "seed": seed,
            "extra": list(extra),
            "exit": codes,
            "commands": {n: " ".join(p[2]) for n, p in procs.items()},
            "env_steps": {a.name: (read_rows(work, a) or [{}])[-1].get("env_steps", 0) for a in arms},
        }
    )
    write_json_atomic(work / "arms.json", state)
    return codes


def run_diag(work: Path, arms: Sequence[Arm], vx: float = 0.5, gpu_share: float = 0.9) -> None:
    """scripts/gait_diag.py on every arm's policy folder at once (forward speed under a fixed ``vx``
    command)."""
    procs = []
    for arm in arms:
        d = arm_dirs(work, arm)
        policy = d["out"] / "policies" / METHOD
        if not policy.is_dir():
            continue
        out = d["base"] / "gait_diag.json"
        argv = [
            sys.executable,
            str(GAIT_DIAG),
            str(policy),
            "--vx",
            str(vx),
            "--seconds",
            "6",
            "--envs",
            "8",
            "--json",
            str(out),
        ]
        env = {**os.environ, "XLA_PYTHON_CLIENT_MEM_FRACTION": memory_fraction(len(arms), gpu_share)}
        log = open(d["base"] / "gait_diag.log", "w")  # noqa: SIM115
        procs.append((subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT), log))
    for proc, log in procs:
        proc.wait()
        log.close()


def _at_steps(rows: Sequence[dict], steps: int) -> dict | None:
    for r in rows:
        if r.get("env_steps") == steps:
            return r
    return None


def report(work: Path, every: int = 0) -> str:
    """Markdown: provenance, the arms side by side at equal env steps, their scores and gait_diag figures."""
    state = load_state(work)
    arms = [Arm(**a) for a in state["arms"]]
    rows = {a.name: read_rows(work, a) for a in arms}
    lines = ["# Recipe arms side by side (`python -m gaphl.rl.arms`)", ""]
    for i, call in enumerate(state["calls"], 1):
        lines.append(
            f"- call {i}: {call.get('device', '?')}, commit {call.get('git_sha', '?')}, "
            f"{call['minutes']} min, arms {', '.join(call['arms'])}, seed {call['seed']}, "
            f"exit {call['exit']}, env steps after it {call['env_steps']}"
        )
    if state["calls"]:
        first = state["calls"][0]["commands"]
        lines += ["", "Commands (first call):", ""] + [f"- `{cmd}`" for cmd in first.values()]
    lines += [
        "",
        "## Walking probes at equal env steps",
        "",
        "Training-rollout probes of stage 01 (`probe/*`, on the training command distribution); one row per "
        "logged iteration that every arm reached (an arm that was dropped by `--keep-best` ends earlier).",
        "",
    ]
    common = sorted(set.intersection(*[{r["env_steps"] for r in rs} for rs in rows.values()])) if rows else []
    every = every or max(1, len(common) // 20)
    header = (
        "| env steps (M) | " + " | ".join(f"{a.name}: {col}" for a in arms for _, col, _ in PROBES) + " |"
    )
    lines += [header, "|" + "---|" * (1 + len(arms) * len(PROBES))]
    picked = common[::every] + ([common[-1]] if common and common[-1] not in common[::every] else [])
    for steps in picked:
        cells = []
        for a in arms:
            r = _at_steps(rows[a.name], steps) or {}
            cells += [fmt.format(r[k]) if r.get(k) is not None else "-" for k, _, fmt in PROBES]
        lines.append(f"| {steps / 1e6:.1f} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Where each arm stands",
        "",
        "| arm | recipe | iterations | env steps (M) | score (tracking, last 5) "
        + "".join(f"| {label} (last {SCORE_ROWS}) " for _, label in LEVEL_KEYS)
        + "| gait_diag 0.5 m/s: forward m/s | step Hz | swing cm |",
        "|---|---|---|---|---|" + "---|" * len(LEVEL_KEYS) + "---|---|---|",
    ]
    for a in arms:
        last = rows[a.name][-1] if rows[a.name] else {}
        diag = _read_diag(work, a)
        lines.append(
            f"| {a.name} | {a.recipe} | {last.get('iteration', 0)} | {last.get('env_steps', 0) / 1e6:.1f} | "
            f"{score(rows[a.name]):.3f} | "
            + "".join(f"{last_mean(rows[a.name], key)} | " for key, _ in LEVEL_KEYS)
            + f"{diag.get('forward_speed_m_s', '-')} | "
            f"{diag.get('step_rate_hz', '-')} | {diag.get('swing_height_cm', '-')} |"
        )
    return "\n".join(lines) + "\n"


def last_mean(rows: Sequence[dict], key: str, n: int = SCORE_ROWS) -> str:
    """The mean of ``key`` over the last ``n`` logged rows that have it, 2 decimals; "-" if none has it."""
    vals = last_values(rows, key, n)
    return f"{sum(vals) / len(vals):.2f}" if vals else "-"


def _read_diag(work: Path, arm: Arm) -> dict:
    path = arm_dirs(work, arm)["base"] / "gait_diag.json"
    if not path.is_file():
        return {}
    d = json.loads(path.read_text())
    pick = {
        "forward_speed_m_s": d.get("speed_m_s_mean"),
        "step_rate_hz": d.get("touchdowns_per_foot_s"),
        "swing_height_cm": d.get("swing_height_cm"),
    }
    return {k: (f"{v:.3f}" if isinstance(v, float) else v) for k, v in pick.items() if v is not None}


def plot(work: Path, out_png: Path) -> None:
    """Tracking, episode distance and the terrain levels (all: solid, stairs up: dashed) against env steps,
    one colour per arm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gaphl.core.fileio import save_figure_atomic

    state = load_state(work)
    fig, axes = plt.subplots(1, 3, figsize=(16, 4))
    for i, a in enumerate(Arm(**x) for x in state["arms"]):
        rs = read_rows(work, a)
        steps = [r["env_steps"] / 1e6 for r in rs]
        panels = [(axes[0], "probe/tracking_lin_vel", "-"), (axes[1], "probe/episode_distance_m", "-")]
        panels += [(axes[2], key, ls) for (key, _), ls in zip(LEVEL_KEYS, ("-", "--"), strict=True)]
        for ax, key, ls in panels:
            ax.plot(steps, [float("nan") if r.get(key) is None else r[key] for r in rs], ls=ls, color=f"C{i}",
                    label=a.name if ls == "-" else None)
    titles = ("raw tracking_lin_vel", "episode distance (m)",
              "terrain level: all (solid), stairs up (dashed)")
    for ax, title in zip(axes, titles, strict=True):
        ax.set_xlabel("env steps (M)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    save_figure_atomic(fig, out_png)
    plt.close(fig)


PART_BYTES = 15 * 2**20  # a device call returns files of at most 16 MiB each


def split_parts(blob: Path) -> list[Path]:
    """``blob`` -> ``<blob>.part00``, ``.part01`` ... of at most :data:`PART_BYTES` each; removes ``blob``."""
    data = blob.read_bytes()
    blob.unlink()
    parts = []
    for i in range(0, max(len(data), 1), PART_BYTES):
        parts.append(blob.with_name(f"{blob.name}.part{i // PART_BYTES:02d}"))
        parts[-1].write_bytes(data[i : i + PART_BYTES])
    return parts


def join_parts(files: Path, name: str) -> bytes | None:
    """The inverse of :func:`split_parts`: ``files/name`` whole, or its parts in order; None when neither."""
    if (files / name).exists():
        return (files / name).read_bytes()
    parts = sorted(files.glob(f"{name}.part*"))
    return b"".join(p.read_bytes() for p in parts) if parts else None


def pack(work: Path, out: Path, every_checkpoint: bool = False) -> list[Path]:
    """What comes back from a device call (<= 8 files of <= 16 MiB): report + figure, the arms' policies,
    metrics and logs in one archive, and the best arm's newest transfer checkpoint (``every_checkpoint``:
    every arm's), both in 15 MiB parts (``unpack`` joins them and restores the checkpoints where ``run``
    resumes them)."""
    from gaphl.rl import checkpoint

    out.mkdir(parents=True, exist_ok=True)
    state = load_state(work)
    arms = [Arm(**a) for a in state["arms"]]
    files = [out / "arms_report.md"]
    write_text_atomic(files[0], report(work))
    plot(work, out / "arms_report.png")
    files.append(out / "arms_report.png")
    with tarfile.open(out / "arms.tgz", "w:gz") as tar:
        tar.add(work / "arms.json", arcname="arms.json")
        for a in arms:
            d = arm_dirs(work, a)
            for p in (
                d["log"],
                d["base"] / "gait_diag.json",
                d["base"] / "gait_diag.log",
                d["ckpt"] / METHOD / "metrics.jsonl",
                d["ckpt"] / METHOD / "recipe.json",
                d["out"] / "policies",
                d["out"] / "metrics.json",
            ):
                if p.exists():
                    tar.add(p, arcname=str(p.relative_to(work)))
    files += split_parts(out / "arms.tgz")
    best = keep_best(work, arms, 1)[0] if arms else None
    # the transfer checkpoints (no env batch): what --resume continues on another machine
    chosen = arms if every_checkpoint else [best] if best is not None else []
    latest = {a.name: checkpoint.latest_transfer_checkpoint(arm_dirs(work, a)["ckpt"] / METHOD)
              for a in chosen}
    latest = {name: path for name, path in latest.items() if path is not None}
    if latest:
        blob = out / "best_ckpt.tgz"
        with tarfile.open(blob, "w:gz") as tar:
            for path in latest.values():
                tar.add(path, arcname=str(path.relative_to(work)))
        files += split_parts(blob)
    if best is not None and best.name in latest:
        write_text_atomic(out / "best_arm.txt", f"{best.name} {latest[best.name].name}\n")
        files.append(out / "best_arm.txt")
    return files


def unpack(files: Path, work: Path) -> None:
    """The inverse of :func:`pack`: a call's returned files -> ``work`` (arms.json, logs, metrics, policies
    and the best arm's transfer checkpoint), ready for ``run --work WORK`` on a fresh machine or for
    committing."""
    work.mkdir(parents=True, exist_ok=True)
    if join_parts(files, "arms.tgz") is None:
        raise SystemExit(f"arms unpack: no arms.tgz (or arms.tgz.part*) in {files}")
    for name in ("arms.tgz", "best_ckpt.tgz"):
        data = join_parts(files, name)
        if data is not None:
            with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
                tar.extractall(work, filter="data")


def save(work: Path, arm_name: str, dest: Path, checkpoint_tgz: bool = True, policy: bool = True) -> Path:
    """An arm -> a committed run folder ``dest`` (what the next session restores): its newest transfer
    checkpoint as ``ckpt_transfer_iter<N>.tgz``, its policy folder, its metrics (gzip) and the arms' report.
    Replaces what ``dest`` held (one checkpoint per run folder). The device call carries the whole tracked
    tree (64 MiB with the wheels), so a run folder may leave out the checkpoint (a finished policy nobody
    resumes: ``checkpoint_tgz=False``) or the policy folder (the checkpoint holds the same networks and the
    next call writes the policy again: ``policy=False``); returns the checkpoint, or the policy folder."""
    from gaphl.rl import checkpoint

    if not (checkpoint_tgz or policy):
        raise SystemExit("arms save: nothing to save (both the checkpoint and the policy left out)")
    arm = next((Arm(**a) for a in load_state(work)["arms"] if a["name"] == arm_name), None)
    if arm is None:
        raise SystemExit(f"arms save: no arm {arm_name!r} in {work}/arms.json")
    d = arm_dirs(work, arm)
    latest = checkpoint.latest_transfer_checkpoint(d["ckpt"] / METHOD)
    if checkpoint_tgz and latest is None:
        raise SystemExit(
            f"arms save: {arm_name} has no transfer checkpoint under {d['ckpt'] / METHOD}/transfer"
        )
    if policy and not (d["out"] / "policies").is_dir():
        raise SystemExit(f"arms save: {arm_name} has no policy folder {d['out'] / 'policies'}")
    dest.mkdir(parents=True, exist_ok=True)
    for old in dest.glob("ckpt_transfer_iter*.tgz"):
        old.unlink()
    shutil.rmtree(dest / "policies", ignore_errors=True)
    metrics = d["ckpt"] / METHOD / "metrics.jsonl"
    (dest / "metrics.jsonl.gz").write_bytes(gzip.compress(metrics.read_bytes(), mtime=0))
    write_text_atomic(dest / "arms_report.md", report(work))
    if policy:
        shutil.copytree(d["out"] / "policies", dest / "policies")
    if not checkpoint_tgz:
        return dest / "policies"
    it = int(latest.name.split("_")[-1])
    with tarfile.open(dest / f"ckpt_transfer_iter{it}.tgz", "w:gz") as tar:
        tar.add(latest, arcname=f"ckpt/{METHOD}/transfer/{latest.name}")
    return dest / f"ckpt_transfer_iter{it}.tgz"


def restore(src: Path, work: Path, arm: Arm) -> None:
    """A committed run folder (``save``'s output) -> ``work/<arm>/`` so ``run --arms <arm>`` resumes it."""
    from gaphl.rl import checkpoint

    d = arm_dirs(work, arm)
    tgz = sorted(src.glob("ckpt_transfer_iter*.tgz"))
    if not tgz:
        raise SystemExit(f"arms restore: no ckpt_transfer_iter*.tgz in {src}")
    d["base"].mkdir(parents=True, exist_ok=True)
    with tarfile.open(tgz[-1]) as tar:
        tar.extractall(d["base"], filter="data")
    _place_curriculum(src, checkpoint.latest_transfer_checkpoint(d["ckpt"] / METHOD))
    (d["ckpt"] / METHOD / "metrics.jsonl").write_bytes(
        gzip.decompress((src / "metrics.jsonl.gz").read_bytes())
    )
    shutil.rmtree(d["out"] / "policies", ignore_errors=True)
    if (src / "policies").is_dir():  # a checkpoint-only folder: the first call writes the policy again
        shutil.copytree(src / "policies", d["out"] / "policies")
    state = load_state(work)
    if arm.name not in {a["name"] for a in state["arms"]}:
        state["arms"].append(dataclasses.asdict(arm))
    write_json_atomic(work / "arms.json", state)


def _place_curriculum(src: Path, transfer: Path | None) -> None:
    """A run folder's own ``curriculum.npz`` (rebuilt by ``scripts/curriculum_from_metrics.py`` for a
    checkpoint that predates the file) into the restored transfer checkpoint that lacks one; the
    checkpoint's own file wins."""
    from gaphl.rl import checkpoint

    f = src / checkpoint.CURRICULUM_FILE
    if transfer is None or not f.is_file() or (transfer / checkpoint.CURRICULUM_FILE).is_file():
        return
    checkpoint.transfer_curriculum(f.parent)  # a malformed file is an error here, not on the device
    shutil.copy2(f, transfer / checkpoint.CURRICULUM_FILE)
    print(f"arms restore: terrain levels from {f} (the checkpoint predates its own)", flush=True)


def provenance(git_sha: str) -> dict:
    device = "cpu"
    try:
        smi = subprocess.run(
            ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=20,
        )
        if smi.returncode == 0 and smi.stdout.strip():
            device = smi.stdout.strip().splitlines()[0]
    except (OSError, subprocess.TimeoutExpired):
        pass
    return {
        "device": device,
        "git_sha": git_sha or os.environ.get("GAPHL_GIT_SHA", "unknown"),
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def main(argv: Sequence[str] | None = None) -> int:
    argv, extra = split_passthrough(argv)
    ap = argparse.ArgumentParser(prog="python -m gaphl.rl.arms", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train the arms side by side (resuming each from <work>/<arm>/)")
    r.add_argument("--work", type=Path, required=True)
    r.add_argument("--arms", nargs="*", default=None, help="NAME or NAME=RECIPE; default: the arms of <work>")
    r.add_argument("--minutes", type=float, required=True, help="each arm's --max-minutes")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--keep-best", type=int, default=0, help="continue only the K best-tracking arms (0: all)")
    r.add_argument("--diag", action="store_true", help="gait_diag every trained arm's policy afterwards")
    r.add_argument("--git-sha", default="")
    r.add_argument(
        "--gpu-share", type=float, default=0.9, help="GPU memory all arms together may take (split evenly)"
    )
    r.add_argument("--report", type=Path, help="also write the report here")
    for name in ("report", "pack"):
        p = sub.add_parser(name)
        p.add_argument("--work", type=Path, required=True)
        p.add_argument("--out", type=Path, required=True)
        if name == "pack":
            p.add_argument("--every-checkpoint", action="store_true",
                           help="return every arm's newest transfer checkpoint, not only the best arm's")
    b = sub.add_parser("best", help="print the best-tracking arm's name and its policy folder")
    b.add_argument("--work", type=Path, required=True)
    sv = sub.add_parser(
        "save", help="an arm -> a committed run folder (transfer checkpoint, policy, metrics)"
    )
    sv.add_argument("--work", type=Path, required=True)
    sv.add_argument("--arm", required=True)
    sv.add_argument("--dest", type=Path, required=True)
    sv.add_argument("--no-checkpoint", action="store_true",
                    help="leave the transfer checkpoint out (a finished policy; keeps the carry small)")
    sv.add_argument("--no-policy", action="store_true",
                    help="leave the policy folder out (the checkpoint holds the same networks)")
    rs = sub.add_parser("restore", help="a committed run folder -> <work>/<arm>/ (then `run` resumes it)")
    rs.add_argument("--src", type=Path, required=True)
    rs.add_argument("--work", type=Path, required=True)
    rs.add_argument("--arm", required=True, help="NAME or NAME=RECIPE")
    u = sub.add_parser("unpack", help="a call's returned files (pack's output) -> a work folder")
    u.add_argument("--files", type=Path, required=True)
    u.add_argument("--work", type=Path, required=True)
    a = ap.parse_args(argv)
    if a.cmd == "best":
        recorded = [Arm(**x) for x in load_state(a.work)["arms"]]
        if not recorded:
            ap.error(f"no arms recorded in {a.work}/arms.json")
        best = keep_best(a.work, recorded, 1)[0]
        print(best.name, arm_dirs(a.work, best)["out"] / "policies")
        return 0
    if a.cmd == "save":
        print(save(a.work, a.arm, a.dest, checkpoint_tgz=not a.no_checkpoint, policy=not a.no_policy))
        return 0
    if a.cmd == "restore":
        restore(a.src, a.work, Arm.parse(a.arm))
        return 0
    if a.cmd == "unpack":
        unpack(a.files, a.work)
        return 0
    if a.cmd == "report":
        write_text_atomic(a.out, report(a.work))
        plot(a.work, a.out.with_suffix(".png"))
        print(a.out.read_text())
        return 0
    if a.cmd == "pack":
        for f in pack(a.work, a.out, a.every_checkpoint):
            print(f"{f}  {f.stat().st_size / 2**20:.1f} MiB")
        return 0
    known = [Arm(**x) for x in load_state(a.work)["arms"]]
    arms = [Arm.parse(t) for t in a.arms] if a.arms else known
    if not arms:
        ap.error(f"no arms given and none recorded in {a.work}/arms.json")
    arms = keep_best(a.work, arms, a.keep_best)
    if a.keep_best:
        print(
            "[arms] scores: "
            + ", ".join(f"{x.name} {score(read_rows(a.work, x)):.3f}" for x in known or arms)
            + f" -> continuing {[x.name for x in arms]}",
            flush=True,
        )
    codes = run_arms(a.work, arms, a.minutes, a.seed, extra, provenance(a.git_sha), a.gpu_share)
    if a.diag:
        run_diag(a.work, arms, gpu_share=a.gpu_share)
    if a.report:
        write_text_atomic(a.report, report(a.work))
    print(report(a.work), flush=True)
    failed = {n: c for n, c in codes.items() if c not in (0, EXIT_STOPPED_EARLY)}
    if failed:
        print(f"[arms] failed: {failed} (see <work>/<arm>/train.log)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
