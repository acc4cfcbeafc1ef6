"""scripts/report_train.py on tiny hand-made stage-01 folders: the run_info/ layout (device and wall time in
run_info/summary.json, steps/s and setup times in run_info/<method>/timings.jsonl) and the old one (all of it
in metrics.json and the metrics rows, as in the runs committed under results/ and checkpoints/)."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("report_train", ROOT / "scripts" / "report_train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(r) + "\n" for r in obj) if isinstance(obj, list) else json.dumps(obj)
    path.write_text(text)


def _rows(n: int, **extra_first) -> list[dict]:
    rows = [{"iteration": i, "env_steps": 16 * i, "episode_return": 0.5 * i, "kl": 0.01}
            for i in range(1, n + 1)]
    rows[0].update(extra_first)
    return rows


def test_new_layout_reads_run_info(tmp_path):
    out = tmp_path / "01"
    _write(out / "metrics.json", {"methods": {"sts": {"iterations": 3, "env_steps": 48}}, "complete": True})
    _write(out / "curves" / "sts" / "metrics.jsonl", _rows(3))
    _write(out / "run_info" / "summary.json",
           {"wall_s": 125.4, "methods": {"sts": {"device_kind": "NVIDIA H100 80GB HBM3", "wall_s": 120.0}}})
    _write(out / "run_info" / "sts" / "timings.jsonl", [
        {"iteration": 1, "wall_s": 33.0, "env_setup_s": 10.0, "compile_s": 20.5, "first_iteration_s": 1.5,
         "env_steps_per_s": 100.0},
        {"iteration": 2, "wall_s": 34.0, "env_steps_per_s": 300.0},
        {"iteration": 3, "wall_s": 35.0, "env_steps_per_s": 200.0}])
    (out / "curves" / "reward.png").write_bytes(b"png")
    md = tmp_path / "res" / "run.md"
    assert _script().main([str(out), "--out", str(md), "--title", "T"]) == 0
    text = md.read_text()
    assert "Device: `NVIDIA H100 80GB HBM3`; stage wall time 125 s; complete: True." in text
    # median of 100, 300, 200 = 200; 10.0 + 20.5 + 1.5 = 32 s
    assert ("3 iterations, 48 env steps; env steps/s (training, incl. the update) median 200; "
            "compile + first iteration 32 s.") in text
    assert "| 3 | 48 | 1.500 |" in text
    assert (
        tmp_path / "res" / "run_reward.png").read_bytes() == b"png" and "![reward](run_reward.png)" in text


def test_old_layout_falls_back_to_metrics_json_and_the_rows(tmp_path):
    out = tmp_path / "01"
    _write(out / "metrics.json", {"device": "cuda:0 NVIDIA H200", "wall_s": 600.6, "complete": False,
                                  "methods": {"sts": {"iterations": 4, "env_steps": 64}}})
    rows = _rows(4, wall_s=145.6, env_steps_per_s=None, compile_and_first_iteration_s=145.6)
    for r, sps in zip(rows[1:], (1000.0, 3000.0, 2000.0), strict=True):
        r.update(wall_s=150.0, env_steps_per_s=sps)
    _write(out / "curves" / "sts" / "metrics.jsonl", rows)
    md = tmp_path / "old.md"
    assert _script().main([str(out), "--out", str(md)]) == 0
    text = md.read_text()
    assert "Device: `cuda:0 NVIDIA H200`; stage wall time 601 s; complete: False." in text
    assert "median 2000; compile + first iteration 146 s." in text  # median of 1000, 3000, 2000


def test_two_methods_on_one_device_kind_name_it_once_and_missing_timings_read_as_dashes(tmp_path):
    s = _script()
    out = tmp_path / "01"
    _write(out / "run_info" / "summary.json", {"wall_s": 9.0, "methods": {
        "sts": {"device_kind": "cpu"}, "cts": {"device_kind": "cpu"}, "baseline": {"device_kind": "TPU v4"}}})
    assert s.device_and_wall(out, {"device": "old", "wall_s": 1.0}) == ("cpu, TPU v4", 9.0)
    assert s.method_speed(out, "sts", _rows(2)) == (None, None)
