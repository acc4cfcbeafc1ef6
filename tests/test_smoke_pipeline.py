"""The real five-stage pipeline, smoke profile, end to end through the runner (what `make smoke` does).

One session-scoped run into a temporary artifacts folder (hermetic: a developer's artifacts/ is untouched),
then one test per stage checking its declared outputs with the library's own readers, and a second run that
must be a full cache hit. This is the CI proof that every stage runs; the numbers it produces mean nothing
(3 PPO iterations, a few hundred frames). It also checks that the run writes nothing under version control
(no --publish: results/ is untouched) and that a forced rebuild of stages 02-05 on the same inputs reproduces
their output hashes, so everything downstream stays cached.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
STAGES = ("01_train_teacher_student", "02_collect_depth", "03_train_unet", "04_eval_sim", "05_export_deploy")


def _runner(artifacts: pathlib.Path, timeout_s: float, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "gaphl.pipeline", "run", "--profile", "smoke", "--artifacts-dir",
         str(artifacts),
         *extra], cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


def _start(artifacts: pathlib.Path, log: pathlib.Path, *extra: str) -> subprocess.Popen:
    """``_runner`` without waiting, stdout and stderr into ``log`` (no pipe to fill while
    another runner is read)."""
    with open(log, "w") as f:
        return subprocess.Popen(
            [sys.executable, "-m", "gaphl.pipeline", "run", "--profile", "smoke", "--artifacts-dir",
             str(artifacts),
             *extra], cwd=REPO, stdout=f, stderr=subprocess.STDOUT, text=True)


def _git_status() -> str | None:
    """``git status --porcelain`` of the repo (None outside a git checkout)."""
    proc = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=REPO,
                          capture_output=True,
                          text=True)
    return proc.stdout if proc.returncode == 0 else None


def _results_files() -> dict[str, int]:
    return {p.relative_to(REPO).as_posix(): p.stat().st_mtime_ns for p in (REPO / "results").rglob("*")
            if p.is_file()}


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> tuple[pathlib.Path, subprocess.CompletedProcess, dict, dict]:
    artifacts = tmp_path_factory.mktemp("smoke_artifacts")
    before = {"git": _git_status(), "results": _results_files()}
    proc = _runner(artifacts, timeout_s=2400)
    if proc.returncode != 0:
        pytest.fail("smoke pipeline failed (rc "
                    f"{proc.returncode}):\n{proc.stdout[-6000:]}\n{proc.stderr[-6000:]}")
    after = {"git": _git_status(), "results": _results_files()}
    return artifacts / "smoke", proc, before, after


@pytest.fixture(scope="session")
def smoke(smoke_run) -> pathlib.Path:
    return smoke_run[0]


def test_smoke_run_writes_nothing_under_version_control(smoke_run):
    _, _, before, after = smoke_run
    assert after["results"] == before["results"], ("the smoke run wrote into results/ (tracked) "
                                                   "without --publish")
    if before["git"] is not None:  # other edits may be in progress; the run itself must add no change
        assert after["git"] == before["git"]


def test_smoke_run_prints_no_warp_warning_and_ends_with_the_summary(smoke_run):
    _, proc, _, _ = smoke_run
    out = proc.stdout + proc.stderr  # every stage imports gaphl.core.quiet_mjx first
    assert "Failed to import warp" not in out and "Failed to import mujoco_warp" not in out
    assert "No artists with labels" not in out
    tail = proc.stdout[proc.stdout.index("\nresults:\n"):]
    for needle in ("05_export_deploy/deploy: ", "04_eval_sim/eval: ", "figures (", "nothing published"):
        assert needle in tail, needle


def _out(smoke: pathlib.Path, stage: str) -> pathlib.Path:
    latest = smoke / stage / "latest"
    assert latest.exists(), f"{stage} has no latest artifact"
    manifest = json.loads((latest / "manifest.json").read_text())
    assert manifest["outputs"], f"{stage} manifest lists no outputs"
    return latest


def test_stage01_writes_a_loadable_student_policy(smoke):
    from gaphl.rl import checkpoint

    out = _out(smoke, "01_train_teacher_student")
    policy = checkpoint.load_policy(out / "policies" / "sts")
    sizes = policy.config["obs_sizes"]
    obs = {k: np.zeros((2, sizes[k]), np.float32) for k in ("o_his", "height_noisy", "o_pro_noisy")}
    action = np.asarray(policy.student(obs))
    assert action.shape == (2, 32) and np.all(np.isfinite(action))
    assert (out / "curves" / "sts" / "metrics.jsonl").is_file()
    html = (out / "curves" / "sts" / "report.html").read_text()  # the training dashboard
    for title in ("return", "episode length", "terrain level", "velocity tracking", "air time", "action std",
                  "learning rate", "KL",
                  "student share", "env steps/s"):
        assert title.lower() in html.lower(), title


def test_stage02_dataset_reads_back_with_splits(smoke):
    from gaphl.perception import dataset

    out = _out(smoke, "02_collect_depth")
    frames, meta, splits = dataset.load_dataset_dir(out / "dataset")
    n = len(frames["episode_id"])
    assert n >= 100
    assert frames["height_gt"].shape == (n, 25, 17) and frames["height_raw"].shape == (n, 25, 17)
    assert np.all(np.isfinite(frames["height_gt"]))
    assert 0.2 < frames["height_mask"].mean() < 1.0  # holes exist (legs, dropout), most cells seen


def test_stage03_unet_reconstructs_finite_maps(smoke):
    from gaphl.perception import unet

    out = _out(smoke, "03_train_unet")
    apply_fn, params, _ = unet.load_unet(out / "unet" / "ours")
    height, edges = apply_fn(params, np.zeros((1, 25, 17), np.float32) - 0.8, np.ones((1, 25, 17), bool))
    assert height.shape == (1, 25, 17) and np.all(np.isfinite(np.asarray(height)))


def test_stage04_writes_the_success_table_and_figures(smoke):
    from gaphl.evaluation import protocol

    out = _out(smoke, "04_eval_sim") / "eval"
    cells = json.loads((out / "success.json").read_text())["cells"]
    names = {s.name for s in protocol.FLAT_SCENARIOS + protocol.PAPER_SCENARIOS + protocol.EXTRA_SCENARIOS}
    assert {c["scenario"] for c in cells} == names
    assert {c["mode"] for c in cells} == {"height_noisy", "unet"}
    assert all(c["n"] == 2 and 0.0 <= c["ci_low"] <= c["ratio"] <= c["ci_high"] <= 1.0 for c in cells)
    # one compiled rollout serves both modes (policy, U-Net and mode are its arguments)
    log = (_out(smoke, "04_eval_sim") / "stage.log").read_text()
    assert log.count("compiling the student rollout") == 1, log
    for f in ("success.md", "success_height_noisy.png", "success_unet.png", "gait_trace.png",
              "terrain_level.png"):
        assert (out / f).is_file(), f
    from gaphl.evaluation import video

    # one cell's first failure (smoke: video_max_cells 1): MP4 + contact sheet
    if video.pick_backend() is not None:
        assert list((out / "videos").glob("*.mp4")) and list((out / "videos").glob("*.png"))


def test_stage05_bundle_carries_the_dataset_camera_and_describes_its_tensors(smoke):
    from gaphl.deploy import bundle as B
    from gaphl.perception import dataset

    out = _out(smoke, "05_export_deploy")
    cfg = B.load_bundle(out / "deploy")
    _, meta, _ = dataset.load_dataset_dir(_out(smoke, "02_collect_depth") / "dataset")
    camera = meta["config"]["camera"]  # stage 02 -> dataset metadata -> U-Net folder -> deploy.json
    assert (cfg.camera_width_px, cfg.camera_height_px) == (camera["width_px"],
                                                           camera["height_px"]) == (64, 32)
    tensors = json.loads((out / "deploy" / "deploy.json").read_text())["tensors"]
    action = tensors[cfg.policy_onnx]["outputs"]["action"]
    assert action["shape"] == [1, 32] and set(action["layout"]) == {"[0:31]", "[31]"}
    assert tensors[cfg.policy_onnx]["inputs"]["o_his"]["shape"] == [1, cfg.history_length * 106]
    for f in (out / "deploy").iterdir():
        assert f.stat().st_mode & 0o044 == 0o044, f"{f} is not world-readable"


def test_second_run_is_a_full_cache_hit(smoke):
    proc = _runner(smoke.parent, timeout_s=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert " $ " not in proc.stdout, "a stage re-ran although nothing changed:\n" + proc.stdout[-3000:]


def test_forced_rebuild_of_stages_02_to_05_reproduces_their_output_hashes(smoke, tmp_path):
    """Same inputs -> byte-identical outputs (no wall time, pid, temp path or host inside a hashed output), so
    a rebuild leaves everything downstream cached. Stage 01 is checked in test_reproducible.py (slow).

    The rebuild runs as two runners at once, each on its own copy of the artifacts: 02 + 03, and 04 + 05 (they
    read only 01's and 03's outputs, cached in the copy). On the 2-core CPU this module is the suite's
    critical path and the rest of the suite is done by now, so the second core takes half of the rebuild. A
    plain run on each copy afterwards must rebuild nothing (on the first: 02 and 03 reproduced, so 04 and 05
    stay cached)."""
    groups = (STAGES[1:3], STAGES[3:])

    def hashes(root: pathlib.Path, stages) -> dict[str, dict]:
        return {s: json.loads((root / s / "latest" / "manifest.json").read_text())["outputs"] for s in stages}

    before = hashes(smoke, STAGES[1:])
    runs = []  # (copy, its stages, its runner)
    for i, group in enumerate(groups):
        copy = tmp_path / f"copy{i}"
        shutil.copytree(smoke.parent, copy, symlinks=True)
        args = [a for s in group for a in ("--stage", s)]
        runs.append((copy, group, _start(copy, tmp_path / f"rebuild{i}.log", *args, "--force")))
    after = {}
    for i, (copy, group, proc) in enumerate(runs):
        assert proc.wait(timeout=1800) == 0, (tmp_path / f"rebuild{i}.log").read_text()[-6000:]
        after.update(hashes(copy / "smoke", group))
    for stage in STAGES[1:]:
        for out, record in before[stage].items():
            changed = sorted(f for f in record["files"] if after[stage][out]["files"].get(f, {}).get("sha256")
                             != record["files"][f]["sha256"])
            assert after[stage][out]["sha256"] == record["sha256"], f"{stage}/{out} changed: {changed}"
    procs = [_start(copy, tmp_path / f"again{i}.log") for i, (copy, _, _) in enumerate(runs)]
    for i, proc in enumerate(procs):
        out = (tmp_path / f"again{i}.log")
        assert proc.wait(timeout=600) == 0 and " $ " not in out.read_text(), out.read_text()[-3000:]


@pytest.mark.slow
def test_stages_02_and_04_on_mjx_from_the_smoke_outputs(smoke, tmp_path):
    """The smoke profile runs stages 02 and 04 on the native backend (the CPU's fast one); their MJX path, the
    one a GPU runs, from the same policies and U-Net: a dataset that reads back, and a success table."""
    from gaphl.perception import dataset

    def stage(name: str, *argv) -> None:
        proc = subprocess.run([sys.executable, str(REPO / "stages" / f"{name}.py"), *map(str, argv)],
                              cwd=REPO, capture_output=True, text=True, timeout=1800)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    policies = _out(smoke, "01_train_teacher_student") / "policies"
    stage("02_collect_depth", "--out-dir", tmp_path / "02", "--backend", "mjx", "--num-envs", "2",
          "--num-frames", "20", "--policies-dir", policies)
    frames, _, _ = dataset.load_dataset_dir(tmp_path / "02" / "dataset")
    assert frames["depth_m"].shape[0] == 20 and np.isfinite(frames["height_gt"]).all()
    stage("04_eval_sim", "--out-dir", tmp_path / "04", "--backend", "mjx", "--policies-dir", policies,
          "--unet-dir", _out(smoke, "03_train_unet") / "unet", "--scenarios", "flat_forward_0.5",
          "--num-rollouts", "2", "--max-duration-s", "1.0", "--no-trace", "--video-max-cells", "0")
    cells = json.loads((tmp_path / "04" / "eval" / "success.json").read_text())["cells"]
    assert {c["mode"] for c in cells} == {"height_noisy", "unet"} and all(c["n"] == 2 for c in cells)
