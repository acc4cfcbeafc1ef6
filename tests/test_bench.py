"""bench/multi_gpu.py and bench/gpu_suites.py: the case flags, the report from run summaries, the suites."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_multi_gpu_case_flags_and_report(tmp_path):
    mg = _load("multi_gpu")
    assert mg.case_flags("2", 4096, 4) == ["--methods", "sts", "--ppo.num-envs", "8192",
                                           "--devices-per-method", "2"]
    assert mg.case_flags("8", 4096, 4) is None  # the host has 4
    assert mg.case_flags("side", 1024, 4)[-2:] == ["--ppo.num-envs", "1024"]
    for n, sps in (("1", 100_000.0), ("2", 180_000.0)):
        (tmp_path / n / "run_info").mkdir(parents=True)
        (tmp_path / n / "run_info" / "summary.json").write_text(json.dumps(
            {"methods": {"sts": {"env_steps_per_s": sps, "device_kind": "H100", "compile_s": 60.0}}}))
    text = mg.report(tmp_path, 4096, 20)
    assert "| 1 | 4096 | H100 | 100,000 | 100,000 | 1.00 | 60 |" in text
    assert "| 2 | 8192 | H100 | 180,000 | 90,000 | 0.90 | 60 |" in text  # 180k / 2 / 100k
    assert "--ppo.num-envs" in " ".join(mg.stage_argv("gpu"))  # the runner's nested flags


def test_gpu_suites_name_existing_scripts():
    gs = _load("gpu_suites")
    for cmds in gs.SUITES.values():
        for argv, _ in cmds:
            assert (ROOT / argv[0]).is_file(), argv[0]
    assert gs.main(["--list"]) == 0
