"""Stage 02 end to end: fails clearly without a policy; a smoke collection writes a
valid, verified dataset."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import stage_cli

from gaphl.core import fileio
from gaphl.perception import dataset
from gaphl.sim import grid

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "stages" / "02_collect_depth.py"


def _run(*argv: str, timeout_s: float = 1800) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/gaphl/jax_cache"))
    return subprocess.run([sys.executable, str(SCRIPT), *argv], capture_output=True, text=True, env=env,
                          timeout=timeout_s, cwd=ROOT)


def test_without_policy_fails_clearly(tmp_path):
    r = stage_cli.run_in_process(SCRIPT, "--out-dir", str(tmp_path / "out"))
    assert r.returncode != 0
    assert "needs a trained policy" in r.stderr and "--policies-dir" in r.stderr


def test_missing_policy_method_names_folder(tmp_path):
    (tmp_path / "policies" / "cts").mkdir(parents=True)
    r = stage_cli.run_in_process(SCRIPT, "--out-dir", str(tmp_path / "out"), "--policies-dir",
                                 str(tmp_path / "policies"))
    assert r.returncode != 0
    assert "policies/sts" in r.stderr and "cts" in r.stderr


@pytest.mark.slow
def test_smoke_collection_writes_verified_dataset(tmp_path):
    out = tmp_path / "out"
    r = _run("--out-dir", str(out), "--zero-actions", "--num-envs", "2", "--num-frames", "30",
             "--reset-every-steps", "25")
    assert r.returncode == 0, r.stderr[-3000:]
    d = out / "dataset"
    frames, meta, splits = dataset.load_dataset_dir(str(d))
    assert meta["num_frames"] == 30 and frames["depth_m"].shape == (30, 32, 64)
    assert frames["height_raw"].shape == (30, *grid.HEIGHTMAP_SHAPE)
    # 15 frames per env; all envs respawn every 25 control steps = 5 frames -> 3 tiles x 2 envs (+ falls)
    assert len(np.unique(frames["episode_id"])) >= 6
    assert frames["episode_id"][:2].tolist() == [0, 1] and set(frames["episode_id"][10:12]).isdisjoint({0, 1})
    eps = set(splits["train"]) | set(splits["val"]) | set(splits["test"])
    assert eps == set(np.unique(frames["episode_id"]).tolist())
    assert all(splits[k] for k in ("train", "val", "test"))
    # frames are 10 Hz: consecutive frames of one env are 100 ms apart
    t = frames["sim_time_ns"][frames["env_id"] == 0]
    assert np.all(np.diff(t) == 100_000_000)
    # ground truth: the robot stands ~0.83 m above the terrain under it; depth sees the ground
    assert np.all(frames["height_gt"][:, 12, 8] < -0.5)
    assert (frames["depth_m"] > 0).mean() > 0.5
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["num_frames"] == 30 and metrics["mcap_sha256"] == fileio.sha256_file(
        str(d / dataset.DATASET_FILE))
    assert (d / "depth_frames.png").stat().st_size > 10_000
    # a damaged file is rejected by the checksum before it is parsed
    with open(d / dataset.DATASET_FILE, "r+b") as f:
        f.seek(1000)
        f.write(b"\x00" * 16)
    with pytest.raises(dataset.DatasetError, match="sha256"):
        dataset.load_dataset_dir(str(d))
