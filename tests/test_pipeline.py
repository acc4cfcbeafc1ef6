"""The cached runner (gaphl.pipeline) and params -> argv (gaphl.core.cli), on the fixture pipeline
tests/fixtures/pipeline (a_gen -> b_mid -> c_report, tiny argparse scripts, no jax)."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Sequence

import pytest
import tyro
import yaml

from gaphl import pipeline as pl
from gaphl.core.cli import params_to_argv

REPO = pathlib.Path(__file__).resolve().parents[1]
FIXTURE = REPO / "tests" / "fixtures" / "pipeline"
STAGES = ["a_gen", "b_mid", "c_report"]


@pytest.fixture
def repo(tmp_path: pathlib.Path) -> pathlib.Path:
    """A fresh copy of the fixture pipeline (its own artifacts/ dir)."""
    root = tmp_path / "repo"
    shutil.copytree(FIXTURE, root, ignore=shutil.ignore_patterns("artifacts", "__pycache__"))
    return root


def run(
    root: pathlib.Path, *stages: str, force: bool = False, profile: str = "smoke"
) -> tuple[int, list[str]]:
    lines: list[str] = []
    pipeline = pl.load_pipeline(root / "pipeline.yaml")
    rc = pl.cmd_run(pipeline, profile, root / "artifacts", stages, force=force, log=lines.append)
    return rc, lines


def ran(lines: list[str]) -> list[str]:
    """Stage names the runner actually launched (it logs `[name] $ <argv>` before each launch)."""
    return [line.split("]")[0][1:] for line in lines if "] $ " in line]


def status(root: pathlib.Path, profile: str = "smoke") -> dict[str, pl.StageState]:
    pipeline = pl.load_pipeline(root / "pipeline.yaml")
    return pl.inspect_stages(pipeline, profile, root / "artifacts", full_verify=False)


def set_override(root: pathlib.Path, key: str, value, profile: str = "smoke") -> None:
    path = root / "pipeline.yaml"
    data = yaml.safe_load(path.read_text())
    data["profiles"][profile][key] = value
    path.write_text(yaml.safe_dump(data, sort_keys=False))


def latest(root: pathlib.Path, stage: str) -> pathlib.Path:
    return (root / "artifacts" / "smoke" / stage / "latest").resolve()


# ---------------------------------------------------------------------------------------------------
# params -> argv
# ---------------------------------------------------------------------------------------------------


def test_params_to_argv_follows_tyro_conventions():
    argv = params_to_argv({"num_envs": 8, "lr": 1e-05, "use_gate": False, "render": True,
                           "sizes": [3, 4], "names": [], "bias": -0.5, "checkpoint": None, "method": "sts"})
    assert argv == ["--num-envs", "8", "--lr", "1e-05", "--no-use-gate", "--render", "--sizes", "3", "4",
                    "--names", "--bias", "-0.5", "--method", "sts"]


def test_params_to_argv_round_trips_through_tyro():
    @dataclasses.dataclass(frozen=True)
    class Args:
        num_envs: int = 4
        lr: float = 3e-4
        use_gate: bool = True
        sizes: tuple[int, ...] = (1, 2)
        bias: float = 0.0
        method: str = "ts"

    params = {"num_envs": 8, "lr": 0.1, "use_gate": False, "sizes": [3, 4, 5], "bias": -0.5, "method": "sts"}
    args = tyro.cli(Args, args=params_to_argv(params))
    assert args == Args(num_envs=8, lr=0.1, use_gate=False, sizes=(3, 4, 5), bias=-0.5, method="sts")


@pytest.mark.parametrize("bad", [{"x": {"nested": 1}}, {"x": float("nan")}, {"x": [True]}])
def test_params_to_argv_rejects_values_tyro_cannot_parse(bad):
    with pytest.raises(ValueError, match="'x'"):
        params_to_argv(bad)


# ---------------------------------------------------------------------------------------------------
# caching
# ---------------------------------------------------------------------------------------------------


def test_first_run_builds_all_and_second_run_is_a_cache_hit(repo):
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == STAGES
    # smoke: size 3, seed 0 -> values 0 1 2; b scales by 2 -> 0 2 4; c sums -> 6.
    assert (latest(repo, "a_gen") / "data" / "values.txt").read_text() == "0 1 2\n"
    assert json.loads((latest(repo, "c_report") / "report.json").read_text()) == {
        "title": "fixture", "sum": 6.0}
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == []
    assert sum("cached" in line for line in lines if line.startswith("[")) == 3
    assert all(s.status == "cached" for s in status(repo).values())


def test_manifest_records_key_parts_params_and_output_hashes(repo):
    run(repo)
    artifact = latest(repo, "b_mid")
    manifest = json.loads((artifact / "manifest.json").read_text())
    assert manifest["key"] == artifact.name == pl.key_of(manifest["key_parts"])
    parts = manifest["key_parts"]
    assert parts["params"] == {"scale": 2.0, "fail": False, "sleep_s": 0.0, "seed": 0}
    assert json.loads((artifact / "params.json").read_text()) == parts["params"]
    script_sha = hashlib.sha256((repo / "stages" / "b_mid.py").read_bytes()).hexdigest()
    assert parts["script"] == hashlib.sha256(f"\0{script_sha}\n".encode()).hexdigest()
    assert set(parts["deps"]) == {"lib"}
    assert set(parts["versions"]) == {"python", "jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax"}
    # upstream hash = a_gen's recorded output hash; output hash = sha256 over (path, file sha256).
    a_manifest = json.loads((latest(repo, "a_gen") / "manifest.json").read_text())
    assert parts["upstream"] == {"data": a_manifest["outputs"]["data"]["sha256"]}
    file_sha = hashlib.sha256(b"0 2 4\n").hexdigest()
    assert manifest["outputs"]["mid"]["files"]["values.txt"]["sha256"] == file_sha
    assert manifest["outputs"]["mid"]["sha256"] == hashlib.sha256(
        f"values.txt\0{file_sha}\n".encode()).hexdigest()
    assert {"wall_time_s", "host", "device", "git_sha"} <= set(manifest)
    assert manifest["device"]["backend"] == "cpu"
    assert (artifact / "stage.log").read_text().startswith("b_mid started")


def test_changing_a_middle_param_reruns_that_stage_and_downstream(repo):
    run(repo)
    set_override(repo, "mid.scale", 3.0)
    states = status(repo)
    assert states["a_gen"].status == "cached"
    assert states["b_mid"].status == "stale" and states["b_mid"].reason == "changed: params.scale"
    assert states["c_report"].status == "stale" and "upstream b_mid is stale" in states["c_report"].reason
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == ["b_mid", "c_report"]
    assert json.loads((latest(repo, "c_report") / "report.json").read_text())["sum"] == 9.0
    # Going back to the old value is a cache hit on the old artifacts (no rerun).
    set_override(repo, "mid.scale", 2.0)
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == []
    assert json.loads((latest(repo, "c_report") / "report.json").read_text())["sum"] == 6.0


def test_same_output_from_a_changed_stage_keeps_downstream_cached(repo):
    run(repo)
    set_override(repo, "mid.sleep_s", 0.01)  # b reruns but writes the same bytes -> c's key is unchanged
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == ["b_mid"]


def test_editing_a_stage_script_invalidates_only_it_and_downstream(repo):
    run(repo)
    with open(repo / "stages" / "c_report.py", "a") as f:
        f.write("# an edit\n")
    assert status(repo)["c_report"].reason == "changed: script"
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == ["c_report"]


def test_editing_the_library_invalidates_every_stage(repo):
    run(repo)
    (repo / "lib" / "constants.txt").write_text("changed\n")
    assert status(repo)["a_gen"].reason == "changed: deps.lib"
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == STAGES


def test_profiles_have_separate_artifacts(repo):
    run(repo)
    rc, lines = run(repo, profile="gpu")
    assert rc == 0 and ran(lines) == STAGES
    gpu_values = (repo / "artifacts" / "gpu" / "a_gen" / "latest" / "data" / "values.txt").read_text()
    assert gpu_values == "0 1 2 3 4\n"


def test_stage_selection_runs_upstream_but_not_downstream_and_force_reruns(repo):
    rc, lines = run(repo, "b_mid")
    assert rc == 0 and ran(lines) == ["a_gen", "b_mid"]
    rc, lines = run(repo, "b_mid", force=True)
    assert rc == 0 and ran(lines) == ["b_mid"]


# ---------------------------------------------------------------------------------------------------
# corruption and failures
# ---------------------------------------------------------------------------------------------------


def test_corrupted_output_is_detected_and_rebuilt(repo):
    run(repo)
    values = latest(repo, "a_gen") / "data" / "values.txt"
    values.write_text("9 9 9\n")  # same size, different bytes
    states = status(repo)
    assert states["a_gen"].status == "corrupt" and "hash mismatch" in states["a_gen"].reason
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == ["a_gen"]  # rebuilt bytes are identical -> b, c stay cached
    assert any("corrupt" in line and "hash mismatch" in line and "rebuilding" in line for line in lines)
    assert values.read_text() == "0 1 2\n"


def test_same_size_same_mtime_corruption_is_caught_by_run(repo):
    run(repo)
    values = latest(repo, "a_gen") / "data" / "values.txt"
    stat = values.stat()
    values.write_text("7 7 7\n")
    os.utime(values, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert status(repo)["a_gen"].status == "cached"  # status trusts (size, mtime): documented
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == ["a_gen"]


def test_deleted_output_and_corrupt_manifest_are_rebuilt(repo):
    run(repo)
    (latest(repo, "c_report") / "manifest.json").write_text("{not json")
    assert "corrupt JSON" in status(repo)["c_report"].reason
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == ["c_report"]
    shutil.rmtree(latest(repo, "b_mid") / "mid")
    states = status(repo)
    assert states["b_mid"].status == "corrupt" and "output 'mid' is missing" in states["b_mid"].reason
    assert states["c_report"].reason == "upstream b_mid is corrupt"
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == ["b_mid"]  # same bytes again -> c_report's key is unchanged


def test_failing_stage_leaves_no_artifact_and_previous_good_one_is_served(repo):
    run(repo)
    good = latest(repo, "b_mid")
    set_override(repo, "mid.fail", True)
    rc, lines = run(repo)
    assert rc == 1 and ran(lines) == ["b_mid"]  # c does not run after b fails
    assert any("failed with exit code 1" in line for line in lines)
    b_dir = repo / "artifacts" / "smoke" / "b_mid"
    assert sorted(p.name for p in b_dir.iterdir()) == sorted([good.name, "latest", "failed.log"])
    assert latest(repo, "b_mid") == good
    assert "failing on purpose" in (b_dir / "failed.log").read_text()
    assert status(repo)["b_mid"].status == "stale"


def test_failing_stage_on_first_run_leaves_nothing(repo):
    set_override(repo, "mid.fail", True)
    rc, lines = run(repo)
    assert rc == 1 and ran(lines) == ["a_gen", "b_mid"]
    b_dir = repo / "artifacts" / "smoke" / "b_mid"
    assert [p.name for p in b_dir.iterdir()] == ["failed.log"]
    assert status(repo)["b_mid"].status == "missing"


def test_missing_declared_output_is_a_failure(repo):
    data = yaml.safe_load((repo / "pipeline.yaml").read_text())
    data["stages"]["c_report"]["outs"] = ["report.json", "plot.png"]
    (repo / "pipeline.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    rc, lines = run(repo)
    assert rc == 1 and any("did not write its declared outputs ['plot.png']" in line for line in lines)
    assert not (repo / "artifacts" / "smoke" / "c_report" / "latest").exists()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_removes_the_temp_dir_and_keeps_the_previous_artifact(repo, sig):
    run(repo)
    good = latest(repo, "b_mid")
    set_override(repo, "mid.sleep_s", 30.0)
    proc = subprocess.Popen([sys.executable, "-m", "gaphl.pipeline", "run", "--profile", "smoke"], cwd=repo,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:
        if "b_mid started" in line:
            break
    time.sleep(0.2)
    # The runner answers within its 10 s grace for the stage. Twice, under the full 2-worker `make test`
    # on a loaded 2-core box, the first signal was lost and the 30 s stage finished (cause not found; the
    # runner now installs its SIGINT handler explicitly). A user presses Ctrl-C again, so resend up to 3
    # times: a runner that ignores the signal still fails this test.
    for _ in range(3):
        proc.send_signal(sig)
        try:
            out = proc.communicate(timeout=15)[0]
            break
        except subprocess.TimeoutExpired:
            continue
    else:
        proc.kill()
        out = proc.communicate()[0]
    assert proc.returncode == 130, out
    assert "interrupted" in out
    b_dir = repo / "artifacts" / "smoke" / "b_mid"
    assert not [p for p in b_dir.iterdir() if p.name.startswith(".tmp-")]
    assert latest(repo, "b_mid") == good


def test_missing_script_stops_the_run_with_a_clear_message(repo):
    (repo / "stages" / "c_report.py").unlink()
    assert status(repo)["c_report"].status == "not implemented"
    rc, lines = run(repo)
    assert rc == 2 and ran(lines) == ["a_gen", "b_mid"]
    assert "[c_report] not implemented: stages/c_report.py does not exist yet" in lines[-1]


def test_flags_missing_from_the_scripts_args_stop_the_run_before_launch(repo):
    (repo / "stages" / "c_report.py").write_text(
        "import dataclasses\nimport pathlib\n\n\n@dataclasses.dataclass(frozen=True)\nclass Args:\n"
        "    out_dir: pathlib.Path\n    mid_dir: pathlib.Path\n    heading: str = 'x'\n")
    pipeline = pl.load_pipeline(repo / "pipeline.yaml")
    assert pl.args_mismatches(pipeline, pipeline.stage("c_report"), "smoke") == [
        "--title: stages/c_report.py has no Args field 'title' "
        "(it comes from pipeline.yaml params; rename one side)"]
    rc, lines = run(repo)
    assert rc == 1 and ran(lines) == ["a_gen", "b_mid"]
    assert "cannot run: the runner's flags do not match the script's Args" in lines[-1]


# ---------------------------------------------------------------------------------------------------
# bad pipeline files
# ---------------------------------------------------------------------------------------------------


GOOD = (FIXTURE / "pipeline.yaml").read_text()


@pytest.mark.parametrize(
    ("old", "new", "message", "line_text"),
    [
        ("profiles:", "extras: 1\nprofiles:", "unknown top-level key 'extras'", "extras: 1"),
        ("    outs: [mid]", "    outs: [mid]\n    output: [x]", "unknown key 'output'", "    output: [x]"),
        ("deps: [stages/a_gen.py, lib]", "deps: [stages/a_gen.py, lib, c_report/report.json]",
         "a_gen -> c_report -> b_mid -> a_gen", "  a_gen:"),
        ("lib, b_mid/mid]", "lib, b_mid/middle]",
         "dep 'b_mid/middle' names an output that stage 'b_mid' does not declare", None),
        ("    gen.size: 3", "    gen.sise: 3", "profile 'smoke': unknown param 'gen.sise'",
         "    gen.sise: 3"),
        ("    gen.size: 3", "    gen.size: three", "does not match the type of params.gen.size",
         "    gen.size"),
        ("params: [mid, gen.seed]", "params: [mid, gen.sed]", "unknown param 'gen.sed'", None),
        ("params: [report]", "params: [reports]", "unknown group 'reports'", None),
        ("deps: [stages/c_report.py, lib, b_mid/mid]", "deps: [lib, b_mid/mid]",
         "its script 'stages/c_report.py' must be listed in its deps", None),
    ],
)
def test_bad_pipeline_files_name_the_problem_and_line(tmp_path, old, new, message, line_text):
    assert old in GOOD
    text = GOOD.replace(old, new, 1)
    path = tmp_path / "pipeline.yaml"
    path.write_text(text)
    with pytest.raises(pl.PipelineError) as err:
        pl.load_pipeline(path)
    assert message in str(err.value)
    if line_text is not None:
        line = next(i for i, t in enumerate(text.splitlines(), 1) if t.startswith(line_text))
        assert f"{path}:{line}:" in str(err.value)


def test_unknown_profile_and_stage_are_errors(repo, capsys):
    assert pl.main(["status", "--profile", "laptop", "--file", str(repo / "pipeline.yaml")]) == 1
    assert "unknown profile 'laptop'" in capsys.readouterr().err
    assert pl.main(
        ["run", "--profile", "smoke", "--stage", "z_none", "--file", str(repo / "pipeline.yaml")]) == 1
    assert "--stage 'z_none' matches no stage" in capsys.readouterr().err


def test_clean_keeps_latest_and_removes_superseded_artifacts(repo):
    run(repo)
    old_c = latest(repo, "c_report")
    set_override(repo, "report.title", "second")
    run(repo)
    c_dir = repo / "artifacts" / "smoke" / "c_report"
    (c_dir / ".tmp-deadbeef-1").mkdir()  # left by a killed runner
    assert old_c.exists() and len([p for p in c_dir.iterdir() if p.is_dir() and not p.is_symlink()]) == 3
    pipeline = pl.load_pipeline(repo / "pipeline.yaml")
    assert pl.cmd_clean(pipeline, "smoke", repo / "artifacts", remove_all=False, log=lambda _: None) == 0
    assert sorted(p.name for p in c_dir.iterdir()) == sorted([latest(repo, "c_report").name, "latest"])
    assert json.loads((latest(repo, "c_report") / "report.json").read_text())["title"] == "second"


# ---------------------------------------------------------------------------------------------------
# the real pipeline.yaml
# ---------------------------------------------------------------------------------------------------


def test_status_runs_on_the_real_pipeline(tmp_path):
    out = subprocess.run([sys.executable, "-m", "gaphl.pipeline", "status", "--profile", "smoke",
                          "--artifacts-dir", str(tmp_path)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    names = ["01_train_teacher_student", "02_collect_depth", "03_train_unet", "04_eval_sim",
             "05_export_deploy"]
    lines = [line.split() for line in out.stdout.splitlines()[1:]]
    assert [line[0] for line in lines] == names
    for line in lines:
        assert line[1] in ("cached", "stale", "missing", "not", "corrupt", "broken"), line


def test_real_pipeline_declares_the_contracted_stages_and_profiles():
    pipeline = pl.load_pipeline(REPO / "pipeline.yaml")
    assert set(pipeline.profiles) == {"smoke", "cpu", "cpu_native", "gpu", "paper", "walk"}
    assert pipeline.stage("02_collect_depth").upstream == (("01_train_teacher_student", "policies"),)
    assert pipeline.stage("03_train_unet").upstream == (("02_collect_depth", "dataset"),)
    assert set(pipeline.stage("05_export_deploy").upstream) == {("01_train_teacher_student", "policies"),
                                                                 ("03_train_unet", "unet")}
    assert set(pipeline.stage("04_eval_sim").upstream) == {("01_train_teacher_student", "policies"),
                                                           ("01_train_teacher_student", "curves"),
                                                           ("03_train_unet", "unet")}
    for stage in pipeline.stages:
        assert "src/gaphl" in stage.deps and stage.script in stage.deps


@pytest.mark.parametrize("profile", ["smoke", "cpu", "cpu_native", "gpu", "paper", "walk"])
def test_real_stage_scripts_accept_every_flag_the_runner_passes(profile):
    pipeline = pl.load_pipeline(REPO / "pipeline.yaml")
    problems = {s.name: pl.args_mismatches(pipeline, s, profile) for s in pipeline.stages}
    assert all(not p for p in problems.values()), problems


def test_stage_numbers_select_real_stages():
    pipeline = pl.load_pipeline(REPO / "pipeline.yaml")
    assert pl.select_stages(pipeline, ["03", "01_train_teacher_student"]) == ["03_train_unet",
                                                                            "01_train_teacher_student"]


def test_auto_profile_picks_smoke_on_cpu():
    messages: list[str] = []
    assert pl.pick_profile("auto", log=messages.append) == "smoke"
    assert "'cpu'" in messages[0] and "'smoke'" in messages[0]
    assert pl.pick_profile("paper", log=messages.append) == "paper"


# ---------------------------------------------------------------------------------------------------
# import closure: a package dep (src/gaphl) counts only the modules a stage imports
# ---------------------------------------------------------------------------------------------------


CLOSURE_FILES = {
    "pipeline.yaml": """\
        params:
          p: {seed: 0}
        stages:
          a_train:
            cmd: python stages/a_train.py
            deps: [stages/a_train.py, src/gaphl]
            params: [p]
            outs: [out.txt]
          b_deploy:
            cmd: python stages/b_deploy.py
            deps: [stages/b_deploy.py, src/gaphl]
            params: [p]
            outs: [out.txt]
        profiles:
          smoke: {}
        """,
    "stages/a_train.py": """\
        import argparse, pathlib, sys
        sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "src"))
        from gaphl import env
        parser = argparse.ArgumentParser()
        parser.add_argument("--out-dir", type=pathlib.Path, required=True)
        parser.add_argument("--seed", type=int, required=True)
        args = parser.parse_args()
        (args.out_dir / "out.txt").write_text(f"{env.STEP + args.seed}\\n")
        """,
    "stages/b_deploy.py": """\
        import argparse, pathlib, sys
        sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "src"))
        import gaphl.deploy.runtime


        def never_called():
            from gaphl import late  # a function-level import counts too


        parser = argparse.ArgumentParser()
        parser.add_argument("--out-dir", type=pathlib.Path, required=True)
        parser.add_argument("--seed", type=int, required=True)
        args = parser.parse_args()
        (args.out_dir / "out.txt").write_text(f"{gaphl.deploy.runtime.TICKS + args.seed}\\n")
        """,
    "src/gaphl/__init__.py": '"""A fake gaphl."""\n',
    "src/gaphl/env.py": "from . import robot\nfrom .robot import constants\n\n"
                        "STEP = constants.N + len(robot.__name__)\n",
    "src/gaphl/robot/__init__.py": "from gaphl.robot.constants import N  # noqa: F401\n",
    "src/gaphl/robot/constants.py": "N = 3\n",
    "src/gaphl/robot/body.xml": "<mujoco/>\n",
    "src/gaphl/robot/README.md": "docs, read by no code\n",
    "src/gaphl/deploy/__init__.py": "",
    "src/gaphl/deploy/runtime.py": "from .. import env\n"
                                   "from ..robot import N  # N is a name, not a module\n\n"
                                   "TICKS = env.STEP * N\n",
    "src/gaphl/late.py": "",
    "src/gaphl/unused.py": "",
}
CLOSURE_A = ["src/gaphl/__init__.py", "src/gaphl/env.py", "src/gaphl/robot/__init__.py",
             "src/gaphl/robot/body.xml", "src/gaphl/robot/constants.py"]
CLOSURE_B = sorted([*CLOSURE_A, "src/gaphl/deploy/__init__.py", "src/gaphl/deploy/runtime.py",
                    "src/gaphl/late.py"])


@pytest.fixture
def closure_repo(tmp_path: pathlib.Path) -> pathlib.Path:
    """A tiny project with a fake ``src/gaphl``: a_train imports gaphl.env, b_deploy gaphl.deploy.runtime."""
    root = tmp_path / "closure"
    for rel, text in CLOSURE_FILES.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(textwrap.dedent(text))
    return root


def test_import_closure_follows_absolute_relative_and_function_level_imports(closure_repo):
    closure_a = pl.import_closure(closure_repo, "stages/a_train.py", "src/gaphl")
    closure_b = pl.import_closure(closure_repo, "stages/b_deploy.py", "src/gaphl")
    assert list(closure_a) == CLOSURE_A  # sorted; README.md (docs) and unused.py are in neither
    assert list(closure_b) == CLOSURE_B
    assert closure_a["src/gaphl/env.py"] == hashlib.sha256(
        (closure_repo / "src/gaphl/env.py").read_bytes()).hexdigest()


def test_editing_a_module_one_stage_does_not_import_keeps_that_stage_cached(closure_repo):
    rc, lines = run(closure_repo)
    assert rc == 0 and ran(lines) == ["a_train", "b_deploy"]
    manifest = json.loads((latest(closure_repo, "b_deploy") / "manifest.json").read_text())
    assert list(manifest["key_parts"]["imports"]) == CLOSURE_B and manifest["key_parts"]["deps"] == {}

    with open(closure_repo / "src/gaphl/deploy/runtime.py", "a") as f:
        f.write("# an edit\n")
    states = status(closure_repo)
    assert states["a_train"].status == "cached"
    assert states["b_deploy"].status == "stale"
    assert states["b_deploy"].reason == "changed: imports.src/gaphl/deploy/runtime.py"
    rc, lines = run(closure_repo)
    assert rc == 0 and ran(lines) == ["b_deploy"]

    (closure_repo / "src/gaphl/unused.py").write_text("X = 1\n")
    (closure_repo / "src/gaphl/robot/README.md").write_text("edited docs\n")
    assert all(s.status == "cached" for s in status(closure_repo).values())

    (closure_repo / "src/gaphl/robot/body.xml").write_text("<mujoco model='edited'/>\n")  # package data
    assert {s.reason for s in status(closure_repo).values()} == {"changed: imports.src/gaphl/robot/body.xml"}
    with open(closure_repo / "src/gaphl/env.py", "a") as f:
        f.write("from gaphl import unused\n")  # a new import joins both closures
    assert status(closure_repo)["a_train"].reason == ("changed: imports.src/gaphl/env.py, "
                                                      "imports.src/gaphl/robot/body.xml, "
                                                      "imports.src/gaphl/unused.py")
    rc, lines = run(closure_repo)
    assert rc == 0 and ran(lines) == ["a_train", "b_deploy"]


def test_a_long_list_of_changed_files_is_cut_short_in_the_reason(closure_repo):
    run(closure_repo)
    for rel in CLOSURE_B:
        with open(closure_repo / rel, "a") as f:
            f.write("<!-- edit -->\n" if rel.endswith(".xml") else "# an edit\n")
    shown = [f"imports.{rel}" for rel in CLOSURE_B[:pl.MAX_CHANGES_SHOWN - 1]]
    assert status(closure_repo)["b_deploy"].reason == f"changed: {', '.join(shown)}, and 3 more"


def test_real_training_stage_does_not_depend_on_the_deploy_runtime():
    closure_01 = pl.import_closure(REPO, "stages/01_train_teacher_student.py", "src/gaphl")
    closure_05 = pl.import_closure(REPO, "stages/05_export_deploy.py", "src/gaphl")
    assert "src/gaphl/sim/env.py" in closure_01 and "src/gaphl/sim/robot/oli.xml" in closure_01
    assert "src/gaphl/deploy/runtime.py" not in closure_01 and "src/gaphl/pipeline.py" not in closure_01
    assert "src/gaphl/deploy/runtime.py" in closure_05
    pipeline = pl.load_pipeline(REPO / "pipeline.yaml")
    parts = pl.key_parts(pipeline, pipeline.stage("01_train_teacher_student"), "smoke", {})
    assert parts["imports"] == closure_01 and "src/gaphl" not in parts["deps"]


# ---------------------------------------------------------------------------------------------------
# the per-profile run lock
# ---------------------------------------------------------------------------------------------------


HOLD_LOCK = """\
import pathlib, sys, time
from gaphl import pipeline as pl
with pl.profile_lock(pathlib.Path(sys.argv[1])):
    print("locked", flush=True)
    time.sleep(60)
"""


@pytest.fixture
def locked_profile(repo):
    """A child process holding ``artifacts/smoke/.lock`` of ``repo`` (through the runner's own helper)."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(repo / "artifacts" / "smoke")],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "locked\n"
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_a_second_run_on_a_locked_profile_exits_naming_the_holder(repo, locked_profile, capsys):
    rc = pl.main(["run", "--profile", "smoke", "--file", str(repo / "pipeline.yaml")])
    err = capsys.readouterr().err
    assert rc == pl.LOCKED_EXIT_CODE == 3
    assert err.count("\n") == 1 and err.startswith("error: ") and "is locked by" in err
    assert f"pid {locked_profile.pid} (" in err and "pl.profile_lock" in err  # its command line, one line
    assert not (repo / "artifacts" / "smoke" / "a_gen").exists()  # nothing ran
    with pytest.raises(pl.ProfileLocked):
        run(repo)


def test_clean_refuses_and_status_names_the_holder_while_a_run_holds_the_lock(repo, capsys):
    run(repo)
    before = sorted(p.relative_to(repo) for p in (repo / "artifacts").rglob("*"))
    proc = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(repo / "artifacts" / "smoke")],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "locked\n"
        for extra in ([], ["--all"]):
            assert pl.main(
                ["clean", "--profile", "smoke", "--file", str(repo / "pipeline.yaml"), *extra]) == 3
            assert f"is locked by pid {proc.pid} (" in capsys.readouterr().err
        assert sorted(p.relative_to(repo) for p in (repo / "artifacts").rglob("*")) == before
        assert pl.main(["status", "--profile", "smoke", "--file", str(repo / "pipeline.yaml")]) == 0
        out = capsys.readouterr().out.splitlines()
        assert out[1].startswith(f"  locked by pid {proc.pid} (") and len(out) == 5
    finally:
        proc.kill()
        proc.wait()
    # The kernel drops the lock with its holder: clean now works, and status prints no lock line.
    assert pl.main(["clean", "--profile", "smoke", "--file", str(repo / "pipeline.yaml")]) == 0
    assert pl.main(["status", "--profile", "smoke", "--file", str(repo / "pipeline.yaml")]) == 0
    assert "locked" not in capsys.readouterr().out


def test_a_finished_run_leaves_the_lock_free_and_empty(repo):
    run(repo)
    lock = repo / "artifacts" / "smoke" / ".lock"
    assert lock.read_text() == ""
    with pl.profile_lock(lock.parent, wait_s=0):
        assert json.loads(lock.read_text())["pid"] == os.getpid()


# ---------------------------------------------------------------------------------------------------
# temp dirs of killed runners
# ---------------------------------------------------------------------------------------------------


def dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_status_and_run_remove_temp_dirs_whose_runner_is_gone(repo):
    run(repo)
    b_dir = repo / "artifacts" / "smoke" / "b_mid"
    gone = b_dir / f".tmp-0123456789abcdef-{dead_pid()}"
    (gone / "mid").mkdir(parents=True)
    (gone / "mid" / "values.txt").write_text("half written")
    alive = b_dir / f".tmp-fedcba9876543210-{os.getppid()}"  # a live pid: a run in progress elsewhere
    alive.mkdir()
    lines: list[str] = []
    pipeline = pl.load_pipeline(repo / "pipeline.yaml")
    assert pl.cmd_status(pipeline, "smoke", repo / "artifacts", log=lines.append) == 0
    assert lines[0] == (f"[b_mid] removed stale temp dir {gone} "
                        f"(its runner, pid {gone.name.rsplit('-', 1)[1]}, is no longer running)")
    assert lines[1].startswith("profile smoke") and not gone.exists() and alive.exists()
    assert not [p for p in b_dir.iterdir() if p.name.startswith(".trash-")]

    gone = repo / "artifacts" / "smoke" / "c_report" / f".tmp-0123456789abcdef-{dead_pid()}"
    gone.mkdir()
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == [] and not gone.exists() and alive.exists()
    assert lines[0].startswith(f"[c_report] removed stale temp dir {gone} (its runner, pid ")


# ---------------------------------------------------------------------------------------------------
# the stage's process group
# ---------------------------------------------------------------------------------------------------


SPAWN_PIPELINE = """\
params:
  g: {sleep_s: 60.0}
stages:
  spawn:
    cmd: python stages/spawn.py
    deps: [stages/spawn.py]
    params: [g]
    outs: [done.txt]
profiles:
  smoke: {}
"""
SPAWN_STAGE = """\
import argparse, os, pathlib, subprocess, sys, time
parser = argparse.ArgumentParser()
parser.add_argument("--out-dir", type=pathlib.Path, required=True)
parser.add_argument("--sleep-s", type=float, required=True)
args = parser.parse_args()
helper_code = \
("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); print('ready', flush=True); "
               "time.sleep(60)")  # deaf to Ctrl-C: only the runner's SIGKILL to the group stops it
helper = subprocess.Popen([sys.executable, "-c", helper_code], stdout=subprocess.PIPE, text=True)
assert helper.stdout.readline() == "ready\\n"
print(f"pids {os.getpid()} {helper.pid}", flush=True)
time.sleep(args.sleep_s)
(args.out_dir / "done.txt").write_text("done\\n")
"""


def is_running(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie (an orphan's zombie may wait for a busy init)."""
    try:
        stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def wait_gone(pids: Sequence[int], timeout_s: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(is_running(pid) for pid in pids):
        time.sleep(0.05)
    return [pid for pid in pids if is_running(pid)]


@pytest.fixture
def spawning_runner(tmp_path):
    """A runner (``python -m gaphl.pipeline run``) whose stage started a helper process: (runner, stage pid,
    helper pid, artifacts dir). Whatever is left of the stage's process group is killed at the end."""
    root = tmp_path / "spawn"
    (root / "stages").mkdir(parents=True)
    (root / "pipeline.yaml").write_text(SPAWN_PIPELINE)
    (root / "stages" / "spawn.py").write_text(SPAWN_STAGE)
    runner = subprocess.Popen([sys.executable, "-m", "gaphl.pipeline", "run", "--profile", "smoke"], cwd=root,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stage_pid, seen = None, []
    try:
        for line in runner.stdout:
            seen.append(line)
            if line.startswith("pids "):
                stage_pid, helper_pid = map(int, line.split()[1:])
                break
        assert stage_pid is not None, "the stage never started:\n" + "".join(seen)
        yield runner, stage_pid, helper_pid, root / "artifacts"
    finally:
        runner.kill()
        runner.communicate()
        if stage_pid is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(stage_pid, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_stage_has_its_own_process_group_and_sigterm_stops_all_of_it(spawning_runner):
    runner, stage_pid, helper_pid, artifacts = spawning_runner
    assert os.getpgid(stage_pid) == stage_pid != os.getpgid(runner.pid)
    assert os.getpgid(helper_pid) == stage_pid
    runner.send_signal(signal.SIGTERM)
    out = runner.communicate(timeout=30)[0]
    assert runner.returncode == 130 and "interrupted" in out, out
    assert wait_gone([stage_pid, helper_pid]) == []
    assert not [p for p in (artifacts / "smoke" / "spawn").iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
def test_a_runner_killed_by_sigkill_takes_its_stage_along_and_status_sweeps_the_temp_dir(spawning_runner):
    runner, stage_pid, helper_pid, artifacts = spawning_runner
    runner.kill()
    runner.communicate(timeout=30)
    assert wait_gone([stage_pid]) == []  # the kernel's parent-death signal; the helper is not covered
    spawn_dir = artifacts / "smoke" / "spawn"
    (tmp,) = [p for p in spawn_dir.iterdir() if p.name.startswith(".tmp-")]
    assert tmp.name.endswith(f"-{runner.pid}")
    lines: list[str] = []
    pipeline = pl.load_pipeline(artifacts.parent / "pipeline.yaml")
    assert pl.cmd_status(pipeline, "smoke", artifacts, log=lines.append) == 0
    assert lines[0] == (f"[spawn] removed stale temp dir {tmp} "
                        f"(its runner, pid {runner.pid}, is no longer running)")
    assert not tmp.exists()


# ---------------------------------------------------------------------------------------------------
# publishing, run_info (unhashed), dotted keys, the closing summary
# ---------------------------------------------------------------------------------------------------

# the fixture's c_report, also writing a run-specific run_info/ (never hashed) and a publish list
_REPORT_WITH_RUN_INFO = (FIXTURE / "stages" / "c_report.py").read_text() + '''
import time
(args.out_dir / "run_info").mkdir()
(args.out_dir / "run_info" / "timing.json").write_text(json.dumps({"t": time.time_ns()}))
(args.out_dir / "publish.json").write_text(json.dumps({"report.json": "sub/report.json"}))
'''


def _publishing_repo(repo: pathlib.Path) -> pathlib.Path:
    """The fixture with a c_report that writes run_info/ (a wall clock) and publish.json, and a
    publish_dir."""
    (repo / "stages" / "c_report.py").write_text(_REPORT_WITH_RUN_INFO)
    data = yaml.safe_load((repo / "pipeline.yaml").read_text())
    data["params"]["report"]["publish_dir"] = "results/fx"
    (repo / "pipeline.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return repo


def test_publish_dir_is_not_passed_and_nothing_is_published_without_publish(repo):
    _publishing_repo(repo)
    rc, lines = run(repo)
    assert rc == 0 and ran(lines) == STAGES
    argv_line = next(line for line in lines if line.startswith("[c_report] $ "))
    assert "--publish-dir" not in argv_line
    manifest = json.loads((latest(repo, "c_report") / "manifest.json").read_text())
    assert manifest["key_parts"]["params"] == {"title": "fixture"}
    assert not (repo / "results").exists()
    assert any(line.startswith("nothing published") for line in lines)


def test_publish_copies_the_listed_files_even_when_cached(repo):
    _publishing_repo(repo)
    run(repo)
    lines: list[str] = []
    pipeline = pl.load_pipeline(repo / "pipeline.yaml")
    rc = pl.cmd_run(pipeline, "smoke", repo / "artifacts", log=lines.append, publish_results=True)
    assert rc == 0 and ran(lines) == []  # all cached, published anyway
    published = repo / "results" / "fx" / "sub" / "report.json"
    assert published.read_bytes() == (latest(repo, "c_report") / "report.json").read_bytes()
    assert "[c_report] --publish: copied 1 files to results/fx" in lines


def test_run_info_is_kept_but_unhashed_so_a_forced_rebuild_keeps_the_hashes(repo):
    _publishing_repo(repo)
    run(repo)
    before = json.loads((latest(repo, "c_report") / "manifest.json").read_text())
    rc, lines = run(repo, "c_report", force=True)
    assert rc == 0 and ran(lines) == ["c_report"]
    after = json.loads((latest(repo, "c_report") / "manifest.json").read_text())
    assert (latest(repo, "c_report") / "run_info" / "timing.json").is_file()
    assert "run_info" in after["unhashed"] and "publish.json" in after["unhashed"]
    assert after["outputs"]["report.json"]["sha256"] == before["outputs"]["report.json"]["sha256"]
    assert set(after["outputs"]) == {"report.json"}


def test_closing_summary_lists_every_output_through_latest(repo):
    rc, lines = run(repo)
    assert rc == 0
    start = lines.index("results:")
    shown = lines[start + 1:start + 4]
    assert [line.split(":")[0].strip() for line in shown] == [
        "a_gen/data", "b_mid/mid", "c_report/report.json"]
    assert shown[2].endswith(str(pathlib.Path("smoke") / "c_report" / "latest" / "report.json"))


@dataclasses.dataclass(frozen=True)
class _Camera:
    width_px: int = 64
    max_depth_m: float = 3.0


@dataclasses.dataclass(frozen=True)
class _NestedArgs:
    seed: int = 0
    camera: _Camera = _Camera()


def test_dotted_param_addresses_a_nested_config_through_tyro():
    Args, Camera = _NestedArgs, _Camera
    argv = params_to_argv({"seed": 1, "camera.width_px": 16, "camera.max_depth_m": 2.5})
    assert argv == ["--seed", "1", "--camera.width-px", "16", "--camera.max-depth-m", "2.5"]
    assert tyro.cli(Args, args=argv) == Args(seed=1, camera=Camera(width_px=16, max_depth_m=2.5))
    with pytest.raises(SystemExit):  # an unknown nested field is an error, not silently dropped
        tyro.cli(Args, args=["--camera.widht-px", "16"])
    with pytest.raises(ValueError, match="nested config"):
        params_to_argv({"a.b.c": 1})


def test_args_check_accepts_dotted_keys_of_a_nested_field_and_names_a_missing_one(repo):
    data = yaml.safe_load((repo / "pipeline.yaml").read_text())
    data["params"]["report"]["camera.width_px"] = 16
    (repo / "pipeline.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    (repo / "stages" / "c_report.py").write_text(
        "import dataclasses\n@dataclasses.dataclass\nclass Args:\n    out_dir: str\n    mid_dir: str\n"
        "    title: str\n")
    pipeline = pl.load_pipeline(repo / "pipeline.yaml")
    problems = pl.args_mismatches(pipeline, pipeline.stage("c_report"), "smoke")
    assert problems == ["--camera.width-px: stages/c_report.py has no Args field 'camera' (it comes from "
                        "pipeline.yaml params; rename one side)"]


def test_a_stage_that_runs_is_introduced_by_its_desc(repo):
    data = yaml.safe_load((repo / "pipeline.yaml").read_text())
    data["stages"]["a_gen"]["desc"] = "make the numbers"
    (repo / "pipeline.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    rc, lines = run(repo, "a_gen")
    assert rc == 0 and "[a_gen] make the numbers" in lines
    assert lines.index("[a_gen] make the numbers") < next(i for i, line in enumerate(lines) if "] $ " in line)


# ---------------------------------------------------------------------------------------------------
# resumable stages (exit 75 = stopped at a checkpoint)
# ---------------------------------------------------------------------------------------------------
RESUMABLE_STAGE = '''\
"""Counts to --steps, one step per call when --max-minutes is set (then exit 75), keeping the count in
--checkpoint-dir; writes out/count.txt when done."""
import argparse
import pathlib
import sys

p = argparse.ArgumentParser()
p.add_argument("--out-dir", type=pathlib.Path, required=True)
p.add_argument("--steps", type=int, required=True)
p.add_argument("--checkpoint-dir", type=pathlib.Path, required=True)
p.add_argument("--resume", action="store_true")
p.add_argument("--max-minutes", type=float, default=0.0)
a = p.parse_args()
state = a.checkpoint_dir / "count"
n = int(state.read_text()) if a.resume and state.exists() else 0
while n < a.steps:
    n += 1
    state.write_text(str(n))
    if a.max_minutes > 0 and n < a.steps:
        print(f"stopped at {n}")
        sys.exit(75)
(a.out_dir / "out").mkdir()
(a.out_dir / "out" / "count.txt").write_text(str(n))
'''


def test_a_resumable_stage_that_stops_at_a_checkpoint_continues_on_the_next_run(tmp_path):
    root = tmp_path / "repo"
    (root / "stages").mkdir(parents=True)
    (root / "stages" / "r.py").write_text(RESUMABLE_STAGE)
    (root / "pipeline.yaml").write_text(
        "params:\n  r:\n    steps: 3\nstages:\n  r_train:\n    cmd: python stages/r.py\n"
        "    deps: [stages/r.py]\n    params: [r]\n    outs: [out]\n    resumable: true\n"
        "profiles:\n  smoke: {}\n")
    pipeline = pl.load_pipeline(root / "pipeline.yaml")
    assert pipeline.stage("r_train").resumable

    def go(max_minutes):
        lines = []
        return pl.cmd_run(pipeline, "smoke", root / "artifacts", (), log=lines.append,
                          max_minutes=max_minutes), lines

    rc, lines = go(1.0)
    assert rc == 75 and any("stopped at a checkpoint" in x and "run the same command again" in x
                            for x in lines)
    stage_root = root / "artifacts" / "smoke" / "r_train"
    resume = [p for p in stage_root.iterdir() if p.name.startswith(".resume-")]
    assert len(resume) == 1 and (resume[0] / "count").read_text() == "1"
    assert not (stage_root / "latest").exists()  # nothing cached
    assert pl.cmd_clean(pipeline, "smoke", root / "artifacts", False, log=lambda _: None) == 0
    assert resume[0].is_dir()  # clean keeps a stopped run's checkpoint
    rc, lines = go(1.0)
    assert rc == 75 and any("continuing from the checkpoint" in x for x in lines)
    assert (resume[0] / "count").read_text() == "2"
    rc, lines = go(0.0)  # no limit: finishes from 2, caches, drops the checkpoint
    assert rc == 0 and (stage_root / "latest" / "out" / "count.txt").read_text() == "3"
    assert not resume[0].exists()
    rc, lines = go(1.0)
    assert rc == 0 and ran(lines) == []  # cached now


def test_args_prints_a_stages_flags_for_a_profile(repo, capsys):
    """`python -m gaphl.pipeline args --stage N`: the flags the runner would pass (to run the script by
    hand)."""
    rc = pl.main(["args", "--file", str(repo / "pipeline.yaml"), "--profile", "gpu", "--stage", "a_gen"])
    assert rc == 0 and capsys.readouterr().out.split() == ["--seed", "0", "--size", "5"]
