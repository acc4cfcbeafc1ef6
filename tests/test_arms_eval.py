"""gaphl.rl.arms_eval: stage 04's command per arm and the A/B table, on hand-made stage-04 cells."""

import json
import sys

import pytest

from gaphl.rl import arms_eval


def _cell(scenario, method, successes, torque=0, leg=0):
    return {"scenario": scenario, "method": method, "mode": "height_noisy", "successes": successes, "n": 128,
            "reasons": {"success": successes, "torque_limit": torque, "body_contact": leg},
            "body_contact_parts": {"leg": leg, "upper_body": 0}}


def test_stage04_argv_noisy_map_and_full_loop(tmp_path):
    argv = arms_eval.stage04_argv(tmp_path / "pol", tmp_path / "04", 128, 1)
    assert argv[0] == sys.executable and argv[1].endswith("stages/04_eval_sim.py")
    i = argv.index("--scenarios")
    assert argv[i + 1:i + 7] == list(arms_eval.CELLS) and argv[i + 7] == "--actors"
    assert argv[argv.index("--modes") + 1] == "height_noisy" and argv[argv.index("--seed") + 1] == "1"
    loop = arms_eval.stage04_argv(tmp_path / "pol", tmp_path / "04_unet", 64, 2, tmp_path / "unet")
    assert loop[loop.index("--unet-dir") + 1] == str(tmp_path / "unet")
    assert loop[loop.index("--actors") + 1:loop.index("--actors") + 2] == ["student"]
    assert loop[loop.index("--modes") + 1] == "unet" and "flat_forward_0.5" not in loop
    assert argv[argv.index("--heading-hold-per-s") + 1] == "0.0"  # the paper's fixed command by default
    held = arms_eval.stage04_argv(tmp_path / "pol", tmp_path / "04_hold", 128, 1, heading_hold_per_s=0.5)
    assert held[held.index("--heading-hold-per-s") + 1] == "0.5"


def test_comparison_table_sums_teacher_and_student_apart():
    a = [_cell("flat_forward_0.5", "sts_teacher", 128), _cell("flat_forward_0.5", "sts", 120),
         _cell("gap40_forward_0.5", "sts_teacher", 90, torque=5, leg=20),
         _cell("gap40_forward_0.5", "sts", 80, torque=1, leg=30)]
    b = [_cell("gap40_forward_0.5", "sts", 70, torque=2, leg=40)]  # a full-loop column: student only
    lines = arms_eval.comparison_table({"A": a, "B (U-Net)": b}).splitlines()
    assert lines[0] == "| cell (teacher / student) | A | B (U-Net) |"
    assert "| flat_forward_0.5 | 128 / 120 | - / - |" in lines
    assert "| gap40_forward_0.5 | 90 / 80 | - / 70 |" in lines
    assert "| all cells | 218 / 200 | - / 70 |" in lines
    assert "| torque-limit failures | 5 / 1 | - / 2 |" in lines
    assert "| leg contacts | 20 / 30 | - / 40 |" in lines


def test_main_reads_judged_arms_without_running_stage04(tmp_path, monkeypatch, capsys):
    work = tmp_path / "ab"
    work.mkdir()
    (work / "arms.json").write_text(json.dumps({"arms": [{"name": "x", "recipe": "r"}], "calls": []}))
    (work / "x" / "04" / "eval").mkdir(parents=True)
    (work / "x" / "04" / "eval" / "success.json").write_text(
        json.dumps({"cells": [_cell("flat_forward_0.5", "sts", 7)]}))
    monkeypatch.setattr(arms_eval.subprocess, "call", lambda *a, **k: pytest.fail("stage 04 ran again"))
    assert arms_eval.main(["--work", str(work)]) == 0
    assert "| flat_forward_0.5 | - / 7 |" in capsys.readouterr().out


def test_baseline_can_be_a_kept_success_json(tmp_path):
    path = tmp_path / "kept_eval.json"
    path.write_text(json.dumps({"cells": [_cell("gap40_forward_0.5", "sts", 3)]}))
    assert arms_eval.load_cells(path)[0]["successes"] == 3
    (tmp_path / "04").mkdir()
    (tmp_path / "04" / "success.json").write_text(path.read_text())
    assert arms_eval.load_cells(tmp_path / "04") == arms_eval.load_cells(path)
