"""Expected failures of the stage entry points are one line: what is wrong, which path, the command that
fixes it.

Each case runs the stage's command (the stage file as ``__main__`` with its argv, through the stages'
``gaphl.core.stage_io.run`` wrapper) on inputs that are missing, corrupt or in the way, and checks that stderr
is exactly one ``error: ...`` line with exit code 2 (the runner's own errors: exit 1) and no traceback. Where
the fix is cheap (``rm`` of a file in the way) it is run and the same command then gets past that problem.
All of these fail before any JAX compile. They run in this process (``runpy``), since a fresh interpreter
spends 6-10 s importing jax, mujoco.mjx and jax2onnx for each (about 150 s of the suite on 2 cores);
``test_the_real_command_line_exits_2_with_one_line`` runs one case as a subprocess, the way a user types it.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import stage_cli

from gaphl.perception import dataset
from gaphl.rl import checkpoint

ROOT = Path(__file__).resolve().parents[1]
RERUN = re.compile(r"fix: (python -m gaphl\.pipeline run --profile smoke --stage (\d\d_\w+)( --force)?)$")


def _subprocess_stage(name: str, *argv: str) -> subprocess.CompletedProcess:
    return stage_cli.run_subprocess(ROOT / "stages" / f"{name}.py", *argv)


def _stage(name: str, *argv: str) -> subprocess.CompletedProcess:
    return stage_cli.run_in_process(ROOT / "stages" / f"{name}.py", *argv)


def _one_line_error(proc: subprocess.CompletedProcess, code: int = 2) -> str:
    """The single ``error:`` line of a failed command (asserting exit code, no traceback, nothing else)."""
    assert proc.returncode == code, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: "), lines[0]
    return lines[0]


def _corrupt_policy(folder: Path) -> Path:
    """A policy folder with a valid policy.json but a weights file that is not an npz (numpy's pickle
    path)."""
    folder.mkdir(parents=True)
    (folder / "policy.json").write_text(json.dumps({"format": checkpoint.POLICY_FORMAT}))
    (folder / "weights.npz").write_bytes(b"not an npz archive")
    (folder / "normalizer.npz").write_bytes(b"")
    return folder


def test_stage04_missing_policies_dir_is_one_line_naming_stage01(tmp_path):
    line = _one_line_error(_stage("04_eval_sim", "--out-dir", tmp_path / "out",
                                  "--policies-dir", tmp_path / "nope", "--unet-dir", tmp_path / "nope"))
    assert f"policies folder missing (build it with stage 01): {tmp_path / 'nope'};" in line
    assert RERUN.search(line).group(2) == "01_train_teacher_student"


def test_stage04_corrupt_policy_is_one_line_without_numpys_pickle_hint(tmp_path):
    _corrupt_policy(tmp_path / "policies" / "sts")
    line = _one_line_error(_stage("04_eval_sim", "--out-dir", tmp_path / "out",
                                  "--policies-dir", tmp_path / "policies",
                                  "--unet-dir", tmp_path / "nope", "--modes", "height_noisy"))
    assert "input is incomplete or corrupt" in line and str(tmp_path / "policies" / "sts") in line
    assert RERUN.search(line).groups()[1:] == ("01_train_teacher_student", " --force")


def test_stage04_unknown_mode_is_one_line_with_the_valid_flag(tmp_path):
    line = _one_line_error(_stage("04_eval_sim", "--out-dir", tmp_path / "out", "--modes", "lidar"))
    assert line == ("error: unknown --modes ['lidar'] (choose from ['height_noisy', 'unet']); "
                    "fix: pass --modes height_noisy unet")


def test_stage04_unknown_scenario_is_one_line_naming_the_ladder_cells(tmp_path):
    line = _one_line_error(_stage("04_eval_sim", "--out-dir", tmp_path / "out", "--scenarios",
                                  "flat_forward_0.5", "stairs10_sideways_0.5"))
    assert line.startswith("error: unknown --scenarios ['stairs10_sideways_0.5'] "
                           "(choose from ['flat_forward_0.5',")
    assert line.endswith("or a ladder cell such as stairs10_forward_0.5 or gap30_forward_0.5); "
                         "fix: pass --scenarios flat_forward_0.5")


def test_the_real_command_line_exits_2_with_one_line(tmp_path):
    """The in-process runs above stand for this: a fresh interpreter, the stage file, its exit status."""
    proc = _subprocess_stage("04_eval_sim", "--out-dir", tmp_path / "out", "--modes", "lidar")
    assert _one_line_error(proc) == _one_line_error(_stage("04_eval_sim", "--out-dir", tmp_path / "out",
                                                           "--modes", "lidar"))


def test_stage05_unknown_flag_is_one_line_pointing_at_help(tmp_path):
    line = _one_line_error(_stage("05_export_deploy", "--out-dir", tmp_path, "--camera-width-px", "16"))
    assert line == ("error: Unrecognized options: --camera-width-px, 16; fix: see "
                    f"`{ROOT / 'stages' / '05_export_deploy.py'} --help`")


def test_stage05_deploy_as_a_plain_file_is_refused_and_the_printed_rm_fixes_it(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "deploy").write_text("in the way")
    argv = ("--out-dir", out, "--policies-dir", tmp_path / "policies", "--unet-dir", tmp_path / "unet")
    line = _one_line_error(_stage("05_export_deploy", *argv))
    assert line == (f"error: output path exists and is not a directory: {out / 'deploy'}; "
                    f"fix: rm {out / 'deploy'}")
    subprocess.run(shlex.split(line.split("fix: ")[1]), check=True)  # the printed fix, as printed
    line = _one_line_error(_stage("05_export_deploy", *argv))  # past that problem: now the missing policy
    assert "input missing (build it with stage 01_train_teacher_student)" in line
    assert (out / "deploy").is_dir() and not any((out / "deploy").iterdir())  # a fresh, empty dir


def test_stage05_replaces_an_existing_deploy_dir_so_no_stale_file_survives(tmp_path):
    out = tmp_path / "out"
    (out / "deploy").mkdir(parents=True)
    (out / "deploy" / "stale.onnx").write_text("from an older export")
    _one_line_error(_stage("05_export_deploy", "--out-dir", out, "--policies-dir", tmp_path / "policies",
                           "--unet-dir", tmp_path / "unet"))
    assert not (out / "deploy" / "stale.onnx").exists()


def test_stage03_nonexistent_dataset_dir_names_stage02_not_a_checksum_file(tmp_path):
    line = _one_line_error(_stage("03_train_unet", "--out-dir", tmp_path / "out",
                                  "--dataset-dir", tmp_path / "none"))
    assert line == (f"error: input missing (build it with stage 02_collect_depth): {tmp_path / 'none'}; fix: "
                    "python -m gaphl.pipeline run --profile smoke --stage 02_collect_depth")
    assert "checksum" not in line


def test_stage03_corrupt_dataset_is_one_line_with_a_forced_rebuild(tmp_path):
    folder = tmp_path / "dataset"
    folder.mkdir()
    (folder / dataset.DATASET_FILE).write_bytes(b"flipped bytes")
    (folder / dataset.CHECKSUMS_FILE).write_text(json.dumps({dataset.DATASET_FILE: "0" * 64}))
    line = _one_line_error(_stage("03_train_unet", "--out-dir", tmp_path / "out", "--dataset-dir", folder))
    assert "input is incomplete or corrupt" in line and "does not match checksums.json" in line
    assert RERUN.search(line).groups()[1:] == ("02_collect_depth", " --force")


def test_stage02_unknown_terrain_type_is_one_line_with_the_valid_flag(tmp_path):
    line = _one_line_error(_stage("02_collect_depth", "--out-dir", tmp_path / "out", "--zero-actions",
                                  "--terrain-types", "stepping_stones", "lava"))
    assert line == ("error: unknown --terrain-types ['lava'] (choose from ['flat', 'rough', "
                    "'stepping_stones', 'gaps', 'pyramid_stairs_up', 'pyramid_stairs_down']); fix: pass "
                    "--terrain-types flat rough stepping_stones gaps pyramid_stairs_up pyramid_stairs_down")


def test_stage02_missing_policy_folder_is_one_line(tmp_path):
    line = _one_line_error(_stage("02_collect_depth", "--out-dir", tmp_path / "out", "--policies-dir",
                                  tmp_path / "policies"))
    assert ("input missing (build it with stage 01_train_teacher_student): "
            f"{tmp_path / 'policies' / 'sts'}") in line


@pytest.mark.parametrize("argv, message", [
    (["run", "--profile", "smoke", "--stage", "99"], "--stage '99' matches no stage"),
    (["run", "--profile", "nope"], "unknown profile 'nope'"),
])
def test_runner_errors_are_one_line(tmp_path, argv, message):
    proc = subprocess.run([sys.executable, "-m", "gaphl.pipeline", *argv, "--artifacts-dir", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert message in _one_line_error(proc, code=1)


def test_printed_rerun_commands_name_real_stages_with_the_runners_syntax():
    from gaphl import pipeline as pl
    from gaphl.core import stage_io as sio

    command = sio.rerun_command("02_collect_depth",
                                ROOT / "artifacts" / "cpu" / "02_collect_depth" / "k" / "dataset", force=True)
    assert command == "python -m gaphl.pipeline run --profile cpu --stage 02_collect_depth --force"
    pipeline = pl.load_pipeline(ROOT / "pipeline.yaml")
    assert pl.select_stages(pipeline, [shlex.split(command)[7]]) == ["02_collect_depth"]
    assert "cpu" in pipeline.profiles


def test_a_usage_box_with_an_ascii_separator_is_one_line_too():
    """rich draws tyro's box separator with ASCII dashes on a stream it does not trust with UTF-8."""
    from gaphl.core import stage_io as sio

    box = ("╭─ Unrecognized options ─────────╮\n│ Unrecognized options: --y, 2   │\n"
           "│ ------------------------------ │\n│ For full helptext, run s.py --help │\n"
           "╰────────────────────────────────╯\n")
    assert sio._usage_error_line(box) == "Unrecognized options: --y, 2; fix: see `s.py --help`"
    assert sio._usage_error_line(box.replace("-" * 30, "─" * 30)) == sio._usage_error_line(box)
