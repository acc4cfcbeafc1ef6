"""gaphl.rl.training_run (stage 01's bookkeeping) against hand-computed values: steps/s and ETA, the progress
line, the start choice, the per-iteration log on resume, the policy metadata and the method summary, the child
command line (nested configs as dotted flags). No JAX program is compiled."""

import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gaphl.rl import training_run as run


def test_throughput_counts_steps_since_the_last_update_without_pauses():
    speed = run.Throughput(steps_per_iteration=16, t_block=100.0, it_block=0)
    assert math.isnan(speed.steps_per_s)
    assert speed.update(now=102.0, done_it=1) == 8.0  # 16 steps in 2 s
    speed.pause(3.0)  # a 3 s checkpoint save: t_block 102 -> 105
    assert speed.update(now=110.0, done_it=3) == 6.4  # 2 x 16 steps in 110 - 105 = 5 s
    assert speed.update(now=120.0, done_it=3) == 6.4  # no new iteration: unchanged
    assert speed.minutes_for(30) == 1.25  # 30 x 16 / 6.4 = 75 s


def test_next_checkpoint():
    assert run.next_checkpoint(1, 500, 8000) == 500
    assert run.next_checkpoint(500, 500, 8000) == 500  # at a checkpoint: 0 iterations to go
    assert run.next_checkpoint(7999, 500, 8000) == 8000
    assert run.next_checkpoint(7501, 500, 7600) == 7600  # the last iteration always checkpoints


def test_progress_line_formats_numbers_and_dashes_missing_ones():
    m = {"episode_return": 1.23456, "terrain_level/teacher": 2.5, "terrain_level/student": None,
         "student_ratio": 0.25, "kl": 0.012345, "learning_rate": 0.000123, "probe/tracking_lin_vel": 0.5,
         "probe/air_time_s": None, "probe/episode_distance_m": 3.14159}
    line = run.progress_line("sts", 20, 8000, 123456.7, m, eta_min=12.345, checkpoint_min=0.04)
    assert line == ("[sts] it 20/8000 | 123,457 steps/s | ep_return 1.235 | level T 2.50 S - | "
                    "lambda 0.250 | kl 0.0123 lr 1.23e-04 | track 0.50 air - s dist 3.14 m | ETA 12.3 min, "
                    "next checkpoint 0.0 min")


def test_setup_line_names_the_measured_estimate():
    gpu = run.setup_line("cts", 4096, 1, "gpu", custom_env=False, cache_dir=None)
    assert gpu.startswith("[cts] building the env for 4096 envs on 1 gpu device(s)")
    assert run.SETUP_ESTIMATES["gpu"] in gpu and "cache (off)" in gpu
    assert "a custom env (--env-factory)" in run.setup_line("sts", 4, 1, "cpu", custom_env=True,
                                                            cache_dir="/c")
    assert "no measured estimate for this platform" in run.setup_line("sts", 4, 1, "tpu", False, "/c")


def _fake_checkpoint(folder: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "meta.json").write_text("{}")
    return folder


def test_choose_start_prefers_resume_then_a_newer_transfer_then_init_from_then_the_policy(tmp_path):
    ckpt = tmp_path / "ckpt" / "sts"
    init, pol = tmp_path / "walk_flat", tmp_path / "policies"
    assert run.choose_start(ckpt, True, None, None, "sts") == ("fresh", None)  # nothing there yet
    assert run.choose_start(ckpt, True, init, pol, "sts") == ("transfer", init / "sts")
    assert run.choose_start(ckpt, False, None, pol, "sts") == ("policy", pol / "sts")
    full = _fake_checkpoint(ckpt / "iter_00000002")
    _fake_checkpoint(ckpt / "transfer" / "iter_00000002")
    assert run.choose_start(ckpt, True, init, pol, "sts") == ("resume", full)  # as new as the transfer one
    assert run.choose_start(ckpt, False, init, pol, "sts") == ("transfer", init / "sts")  # no --resume
    # carried from another machine without the env batch
    _fake_checkpoint(ckpt / "transfer" / "iter_00000003")
    assert run.choose_start(ckpt, True, init, pol, "sts") == ("transfer", ckpt)


def test_start_state_fresh_keeps_the_state_and_a_missing_transfer_says_how_to_make_it(tmp_path):
    state = object()
    assert run.start_state(state, "sts", "fresh", None) is state
    with pytest.raises(SystemExit,
                       match=r"no transfer checkpoint in .*walk_flat/sts/transfer; train that run"):
        run.start_state(state, "sts", "transfer", tmp_path / "walk_flat" / "sts")


def test_iteration_log_continues_the_run_log_and_keeps_timings_apart(tmp_path):
    log_path, info, curves = tmp_path / "ckpt" / "metrics.jsonl", tmp_path / "run_info", tmp_path / "curves"
    log_path.parent.mkdir()
    info.mkdir()
    old = [{"iteration": i, "env_steps": 16 * i, "loss": 1.0 / i, "wall_s": 9.0} for i in (1, 2, 3)]
    log_path.write_text("".join(json.dumps(r) + "\n" for r in old))
    with run.IterationLog(log_path, info, start_iteration=2, title="t", ctrl_dt_s=0.02) as log:
        # resumed at iteration 2: row 3 (not in the checkpoint) is dropped, wall_s (an old log's key) too
        assert log.rows == [{"iteration": 1, "env_steps": 16, "loss": 1.0},
                            {"iteration": 2, "env_steps": 32, "loss": 0.5}]
        log.add({"iteration": 3, "env_steps": 48, "loss": 0.25},
                {"iteration": 3, "wall_s": 7.5, "env_steps_per_s": 8.0})
        log.tensorboard(3)
        log.write_dashboard(eta_s=60.0)
    assert [json.loads(x)["loss"] for x in log_path.read_text().splitlines()] == [1.0, 0.5, 0.25]
    assert [json.loads(x) for x in (info / "timings.jsonl").read_text().splitlines()] == [
        {"iteration": 3, "wall_s": 7.5, "env_steps_per_s": 8.0}]
    assert "ETA 1.0 min" in (info / "report.html").read_text()
    assert list((info / "tb").iterdir())
    rows = log.write_curves(curves)
    assert rows == [json.loads(x) for x in (curves / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3] and not any("wall_s" in r for r in rows)
    assert "wall 0.1 min" in (info / "report.html").read_text()  # 7.5 s: the live one keeps its timings
    assert "wall -" in (curves / "report.html").read_text()  # the cached one has none
    assert run.with_timings([{"iteration": 1, "a": 1}, {"iteration": 2}],
                            [{"iteration": 2, "wall_s": 3.0}]) == [
        {"iteration": 1, "a": 1}, {"iteration": 2, "wall_s": 3.0}]


def test_jsonable_metrics_and_reproducible_rows():
    assert run.jsonable_metrics({"a": np.float32(0.5), "b": float("nan"), "c": np.inf, "d": 3}) == {
        "a": 0.5, "b": None, "c": None, "d": 3.0}
    assert run.reproducible({"iteration": 4, "wall_s": 1.0, "compile_s": 2.0,
                             "kl": 0.1}) == {"iteration": 4, "kl": 0.1}


def test_policy_metadata_and_method_result():
    state = SimpleNamespace(iteration=np.int32(3), env_steps=np.int64(48))
    assert run.policy_metadata(state, 7, "walk_flat", {"gains": (1.0, 2.0), "dir": Path("x")}) == {
        "iteration": 3, "env_steps": 48, "seed": 7, "recipe": "walk_flat",
        "env_config": {"gains": [1.0, 2.0], "dir": "x"}}
    device = SimpleNamespace(device_kind="NVIDIA H100 80GB HBM3")
    timings = [{"iteration": 1, "env_steps_per_s": 100.0}, {"iteration": 2},
               {"iteration": 3, "env_steps_per_s": 250.0}]
    last = {"episode_return": 1.5, "student_ratio": 0.5, "kl": 0.01}
    r = run.method_result(state, 4, last, timings, {"env_setup_s": 1.0, "compile_s": 2.0}, [device], 12.0,
                          True)
    assert r["summary"] == {"iterations": 3, "env_steps": 48, "complete": False, "episode_return": 1.5,
                            "episode_length": None, "terrain_level/teacher": None,
                            "terrain_level/student": None,
                            "terrain_level/all": None, "student_ratio": 0.5}
    assert r["timing"]["env_steps_per_s"] == 250.0 and r["timing"]["device_kind"] == "NVIDIA H100 80GB HBM3"
    assert (r["timing"]["env_setup_s"], r["timing"]["compile_s"], r["timing"]["wall_s"]) == (1.0, 2.0, 12.0)
    assert r["stopped_early"] is True
    assert run.method_result(state, 3, {}, [], {"env_setup_s": 0.0, "compile_s": 0.0}, [device], 1.0,
                             False)["summary"]["complete"]


@dataclasses.dataclass(frozen=True)
class _Net:
    head_hidden: tuple[int, ...] = (64,)
    critic_hidden: tuple[int, ...] = (64,)


@dataclasses.dataclass(frozen=True)
class _Args:
    out_dir: Path
    methods: tuple[str, ...] = ("sts", "cts")
    seed: int = 0
    network: _Net = _Net()
    checkpoint_dir: Path | None = None
    resume: bool = False
    worker: bool = False


def test_child_argv_passes_only_the_changed_values_nested_ones_dotted(tmp_path):
    args = _Args(out_dir=tmp_path / "out", seed=3, network=_Net(head_hidden=(8, 8)), resume=True)
    assert run.changed_params(args) == {"out_dir": tmp_path / "out", "seed": 3, "network.head_hidden": (8, 8),
                                        "resume": True}
    argv = run.child_argv(args, "cts", tmp_path / "ck", script=Path("stages/x.py"))
    assert argv == [sys.executable, str(Path("stages/x.py").resolve()), "--out-dir", str(tmp_path / "out"),
                    "--seed", "3", "--network.head-hidden", "8", "8", "--resume", "--methods", "cts",
                    "--checkpoint-dir", str(tmp_path / "ck"), "--worker"]


def test_load_factory_and_divergence_error(tmp_path):
    def default():
        return None

    assert run.load_factory("", default) is default
    assert run.load_factory("os.path:join", default) is os.path.join
    with pytest.raises(ValueError, match="must be 'module:function'"):
        run.load_factory("os.path", default)
    text = run.divergence_error("sts", 7, "loss/total is nan", tmp_path / "m.jsonl", tmp_path)
    assert "diverged at iteration 7: loss/total is nan" in text and "(none yet)" in text
    assert f"--resume --checkpoint-dir {tmp_path}" in text


def test_plot_curves_writes_both_figures_and_no_temp_file(tmp_path):
    run.plot_curves(tmp_path, {"sts": [{"iteration": 1, "episode_return": 2.0, "terrain_level/teacher": 1.0}],
                               "baseline": []})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reward.png", "terrain_level.png"]


def test_continue_curriculum_resets_the_envs_at_the_saved_levels(capsys):
    """Env i goes on at saved pair i mod N_saved (another num_envs keeps the distribution); an env without a
    curriculum, or without one of the saved types, keeps its fresh episodes and says why."""
    import dataclasses as dc
    from types import SimpleNamespace

    import jax
    import jax.numpy as jnp

    def reset_from(keys, types, levels, box_pos, box_half, command, yaw, fixed):  # jitted by the caller
        return {"types": types, "levels": levels, "fixed": fixed, "envs": jnp.int32(keys.shape[0])}

    @dc.dataclass(frozen=True)
    class State:
        episode_length: jax.Array
        key: jax.Array
        env_state: object = "fresh"

        def replace(self, **kw):
            return dc.replace(self, **kw)

    env = SimpleNamespace(cfg=SimpleNamespace(curriculum_enabled=True), terrain_type_ids=jnp.array([1, 4, 5]),
                          reset_from=reset_from)
    saved = {"terrain_type": np.array([4, 1], np.int32), "terrain_level": np.array([6, 2], np.int32)}
    state = State(jnp.zeros(5), jax.random.PRNGKey(0))
    out = run.continue_curriculum(state, env, saved, "sts").env_state
    assert np.asarray(out["types"]).tolist() == [4, 1, 4, 1, 4]  # env i <- saved pair i mod 2
    assert np.asarray(out["levels"]).tolist() == [6, 2, 6, 2, 6]
    assert not bool(out["fixed"]) and int(out["envs"]) == 5  # new tiles drawn at those levels, one key each
    assert "mean 4.40 over 5 envs (2 saved)" in capsys.readouterr().out  # (6 + 2 + 6 + 2 + 6) / 5
    other_types = SimpleNamespace(cfg=env.cfg, terrain_type_ids=jnp.array([0]), reset_from=reset_from)
    assert run.continue_curriculum(state, other_types, saved, "sts") is state
    flat = SimpleNamespace(cfg=SimpleNamespace(curriculum_enabled=False),
                           terrain_type_ids=env.terrain_type_ids, reset_from=reset_from)
    assert run.continue_curriculum(state, flat, saved, "sts") is state
    assert capsys.readouterr().out.count("fresh levels") == 2
