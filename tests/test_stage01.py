"""Stage 01 end to end: the fake env through the script (outputs, --max-minutes stop, --resume, reproducible
bytes, methods side by side on two devices), the nested ppo / network flags and the child command line, and
the smoke profile through the pipeline runner with GaphlEnv (slow: MJX compile)."""

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gaphl.rl import checkpoint
from gaphl.rl import training_run as run

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--env-factory", "fake_env:make_env", "--ppo.num-envs", "4", "--ppo.unroll-length", "4",
        "--ppo.num-epochs",
        "1", "--ppo.num-minibatches", "2", "--ppo.gate-start-iteration", "1", "--ppo.gate-ramp-iterations",
        "1",
        "--log-every", "1", "--network.pri-encoder-hidden", "8", "--network.pro-encoder-hidden", "8",
        "--network.per-encoder-hidden", "8", "--network.head-hidden", "8", "--network.critic-hidden", "8",
        "--network.pri-latent-dim", "4", "--network.per-latent-dim", "4", "--methods", "sts"]


def _run(out, *extra, env_extra=None):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "tests") + os.pathsep + os.environ.get("PYTHONPATH", ""),
           **(env_extra or {})}
    return subprocess.run([sys.executable, str(ROOT / "stages" / "01_train_teacher_student.py"), "--out-dir",
                           str(out),
                           *TINY, *extra], env=env, capture_output=True, text=True, timeout=900)


def _stage():
    spec = importlib.util.spec_from_file_location("stage01", ROOT / "stages" / "01_train_teacher_student.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["stage01"] = module  # dataclasses look the module up while building Args
    spec.loader.exec_module(module)
    return module


def _files(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_stage01_fake_env_stop_resume_and_outputs(tmp_path):
    ckpt = tmp_path / "ckpt"
    # --max-minutes 0.0001: stops after the first iteration with a checkpoint, exit 75
    r = _run(tmp_path / "a", "--num-iterations", "3", "--checkpoint-dir", str(ckpt), "--max-minutes",
             "0.0001")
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
    assert rows[-1]["student_ratio"] == 0.5 and "reward/tracking" in rows[
        -1] and "loss/reconstruction" in rows[-1]
    assert (out / "curves" / "reward.png").is_file() and (out / "curves" / "terrain_level.png").is_file()
    policy = checkpoint.load_policy(out / "policies" / "sts")
    assert policy.config["iteration"] == 3 and policy.has_teacher


@pytest.mark.slow
def test_stage01_smoke_profile_through_runner(tmp_path):
    r = subprocess.run([sys.executable, "-m", "gaphl.pipeline", "run", "--profile", "smoke", "--stage",
                        "01_train_teacher_student", "--artifacts-dir", str(tmp_path / "artifacts")],
                       cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    # not the repo's artifacts/
    latest = tmp_path / "artifacts" / "smoke" / "01_train_teacher_student" / "latest"
    for method in json.loads((latest / "metrics.json").read_text())["methods"]:
        assert checkpoint.load_policy(latest / "policies" / method).student


def test_stage01_stops_on_divergence_and_keeps_the_good_checkpoint(tmp_path):
    """~35 s on the 2-core CPU (three tiny fake-env runs), so it runs in `make test`. Also: the same run twice
    gives the same policies/ and curves/ bytes (timings only in run_info/), and its progress lines are
    numbers."""
    ckpt = tmp_path / "ckpt"
    r = _run(tmp_path / "a", "--num-iterations", "3", "--checkpoint-dir", str(ckpt), "--max-minutes",
             "0.0001")
    assert r.returncode == 75, r.stdout + r.stderr
    assert "[sts] building the env for 4 envs on 1 cpu device(s)" in r.stdout  # a line before the silent part
    assert "compiling the training step for 4 envs on 1 cpu device(s)" in r.stdout
    progress = [line for line in r.stdout.splitlines() if line.startswith("[sts] it 1/3")]
    assert len(progress) == 1 and "nan" not in progress[0] and " steps/s" in progress[0], r.stdout
    again = _run(tmp_path / "a2", "--num-iterations", "3", "--checkpoint-dir", str(tmp_path / "ckpt2"),
                 "--max-minutes", "0.0001")
    assert again.returncode == 75, again.stdout + again.stderr
    for out in ("policies", "curves"):
        assert _files(tmp_path / "a" / out) == _files(tmp_path / "a2" / out), out
    rows = [json.loads(x)
            for x in (tmp_path / "a" / "curves" / "sts" / "metrics.jsonl").read_text().splitlines()]
    assert rows and not any(k in row for row in rows for k in ("wall_s", "env_steps_per_s"))
    timing = json.loads((tmp_path / "a" / "run_info" / "sts" / "timings.jsonl").read_text().splitlines()[0])
    assert timing["iteration"] == 1 and timing["env_steps_per_s"] > 0 and timing["compile_s"] > 0
    assert list((tmp_path / "a" / "run_info" / "sts" / "tb").iterdir())  # TensorBoard events outside curves/
    good = checkpoint.list_checkpoints(ckpt / "sts")
    assert [p.name for p in good] == ["iter_00000001"]

    # the checkpoints (the run log metrics.jsonl beside them gets the diverged row, for diagnosis)
    def saved():
        return sorted((p.relative_to(ckpt), p.stat().st_size) for p in ckpt.rglob("*")
                      if p.is_file() and p.name != "metrics.jsonl")

    before = saved()
    # the same run resumed on an env whose rewards are NaN: a clear error, no new checkpoint, no policy
    r = _run(tmp_path / "b", "--num-iterations", "3", "--checkpoint-dir", str(ckpt), "--resume",
             "--env-factory", "fake_env:make_nan_env")
    assert r.returncode != 0
    assert "training diverged at iteration 2" in r.stderr and "iter_00000001" in r.stderr
    assert "--resume" in r.stderr
    assert saved() == before
    rows = [json.loads(x) for x in (ckpt / "sts" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["iteration"] == 2 and rows[-1]["loss/total"] is None
    assert not (tmp_path / "b" / "policies").exists()


def test_ppo_and_network_configs_are_nested_flags_and_recipes_refuse_contradictions():
    """Every PPOConfig / NetworkConfig field is a flag (``--ppo.*``, ``--network.*``),
    with one source: the config."""
    import tyro

    from gaphl.rl import networks, ppo

    s01 = _stage()
    args = tyro.cli(s01.Args, args=["--out-dir", "x", "--ppo.discount", "0.5", "--network.head-hidden", "3"])
    assert args.ppo == ppo.PPOConfig(discount=0.5) and args.network == networks.NetworkConfig(
        head_hidden=(3,))
    assert run.ppo_config(args.ppo, "paper", "cts") == ppo.PPOConfig(method="cts", discount=0.5)
    assert run.network_config(args.network, "paper").head_hidden == (3,)
    assert run.ppo_config(args.ppo, "walk_flat", "sts").curriculum == "performance"  # the recipe's field
    with pytest.raises(ValueError, match=r"--ppo.obs-std-eps 0.5 contradicts recipe 'walk_flat'"):
        run.ppo_config(ppo.PPOConfig(obs_std_eps=0.5), "walk_flat", "sts")
    with pytest.raises(ValueError, match=r"--network.init-noise-std 0.3 contradicts recipe 'walk_flat'"):
        run.network_config(networks.NetworkConfig(init_noise_std=0.3), "walk_flat")
    with pytest.raises(ValueError, match="set by --methods"):
        run.ppo_config(ppo.PPOConfig(method="cts"), "paper", "sts")


def test_child_argv_parses_back_to_the_same_args_for_one_method(tmp_path):
    import tyro

    s01 = _stage()
    from gaphl.rl import networks, ppo

    args = s01.Args(out_dir=tmp_path, methods=("sts", "cts"), ppo=ppo.PPOConfig(num_envs=16),
                    network=networks.NetworkConfig(head_hidden=(8, 8)), resume=True,
                    env_factory="fake_env:make_env")
    argv = s01.child_argv(args, "cts", tmp_path / "ck")
    assert argv[argv.index("--ppo.num-envs") + 1] == "16" and "--network.head-hidden" in argv
    child = tyro.cli(s01.Args, args=argv[2:])
    assert child == dataclasses.replace(args, methods=("cts",), checkpoint_dir=tmp_path / "ck", worker=True)


@pytest.mark.slow
def test_methods_side_by_side_on_two_devices_give_the_sequential_outputs(tmp_path):
    """Two fake CPU devices: sts and baseline in two child processes at once == one after another (~80 s)."""
    two = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    r = _run(tmp_path / "con", "--num-iterations", "2", "--methods", "sts", "baseline", env_extra=two)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "2 methods on 2 device groups of 1: one process each" in r.stdout
    r = _run(tmp_path / "seq", "--num-iterations", "2", "--methods", "sts", "baseline",
             "--no-concurrent-methods",
             env_extra=two)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    for out in ("policies", "curves", "metrics.json"):
        a, b = tmp_path / "con" / out, tmp_path / "seq" / out
        assert (_files(a) == _files(b)) if a.is_dir() else a.read_bytes() == b.read_bytes(), out
    assert set(json.loads((tmp_path / "con" / "metrics.json").read_text())["methods"]) == {"sts", "baseline"}
