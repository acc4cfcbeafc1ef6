"""Stage 01 end to end: the fake env through the script (outputs, --max-minutes stop, --resume), and the
smoke profile through the pipeline runner with GaphlEnv (slow: MJX compile)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gaphl import checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--env-factory", "fake_env:make_env", "--num-envs", "4", "--unroll-length", "4", "--num-epochs", "1",
        "--num-minibatches", "2", "--gate-start-iteration", "1", "--gate-ramp-iterations", "1", "--log-every", "1",
        "--pri-encoder-hidden", "8", "--pro-encoder-hidden", "8", "--per-encoder-hidden", "8", "--head-hidden", "8",
        "--critic-hidden", "8", "--pri-latent-dim", "4", "--per-latent-dim", "4", "--methods", "sts"]


def _run(out, *extra):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "tests") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, str(ROOT / "stages" / "01_train_teacher_student.py"), "--out-dir", str(out),
                           *TINY, *extra], env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_stage01_fake_env_stop_resume_and_outputs(tmp_path):
    ckpt = tmp_path / "ckpt"
    # --max-minutes 0.0001: stops after the first iteration with a checkpoint, exit 75
    r = _run(tmp_path / "a", "--num-iterations", "3", "--checkpoint-dir", str(ckpt), "--max-minutes", "0.0001")
    assert r.returncode == 75, r.stdout + r.stderr
    assert [p.name for p in checkpoint.list_checkpoints(ckpt / "sts")] == ["iter_00000001"]
    r = _run(tmp_path / "b", "--num-iterations", "3", "--checkpoint-dir", str(ckpt), "--resume")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "resumed from" in r.stdout
    out = tmp_path / "b"
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["complete"] and summary["methods"]["sts"]["iterations"] == 3
    rows = [json.loads(x) for x in (out / "curves" / "sts" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert rows[-1]["student_ratio"] == 0.5 and "reward/tracking" in rows[-1] and "loss/reconstruction" in rows[-1]
    assert (out / "curves" / "reward.png").is_file() and (out / "curves" / "terrain_level.png").is_file()
    policy = checkpoint.load_policy(out / "policies" / "sts")
    assert policy.config["iteration"] == 3 and policy.has_teacher


@pytest.mark.slow
def test_stage01_smoke_profile_through_runner(tmp_path):
    r = subprocess.run([sys.executable, "-m", "gaphl.pipeline", "run", "--profile", "smoke", "--stage",
                        "01_train_teacher_student"], cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    latest = ROOT / "artifacts" / "smoke" / "01_train_teacher_student" / "latest"
    for method in json.loads((latest / "metrics.json").read_text())["methods"]:
        assert checkpoint.load_policy(latest / "policies" / method).student


def test_stage01_stops_on_divergence_and_keeps_the_good_checkpoint(tmp_path):
    """~25 s on the 2-core CPU (two tiny fake-env runs), so it runs in `make test`."""
    ckpt = tmp_path / "ckpt"
    r = _run(tmp_path / "a", "--num-iterations", "3", "--checkpoint-dir", str(ckpt), "--max-minutes", "0.0001")
    assert r.returncode == 75, r.stdout + r.stderr
    good = checkpoint.list_checkpoints(ckpt / "sts")
    assert [p.name for p in good] == ["iter_00000001"]
    def saved():  # the checkpoints (the run log metrics.jsonl beside them gets the diverged row, for diagnosis)
        return sorted((p.relative_to(ckpt), p.stat().st_size) for p in ckpt.rglob("*")
                      if p.is_file() and p.name != "metrics.jsonl")

    before = saved()
    # the same run resumed on an env whose rewards are NaN: a clear error, no new checkpoint, no policy
    r = _run(tmp_path / "b", "--num-iterations", "3", "--checkpoint-dir", str(ckpt), "--resume",
             "--env-factory", "fake_env:make_nan_env")
    assert r.returncode != 0
    assert "training diverged at iteration 2" in r.stderr and "iter_00000001" in r.stderr and "--resume" in r.stderr
    assert saved() == before
    rows = [json.loads(x) for x in (ckpt / "sts" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["iteration"] == 2 and rows[-1]["loss/total"] is None
    assert not (tmp_path / "b" / "policies").exists()
