"""Same seed and inputs -> the same artifact hashes: stage 01 (slow; stages 02-05 are checked on the smoke
run's own artifacts in tests/test_smoke_pipeline.py, which is part of `make test`).

A forced rebuild of stage 01 at smoke size must give byte-identical ``policies/`` and ``curves/``: nothing
run-specific (wall times, steps/s, host, TensorBoard event-file names) may sit in a declared output; those go
to the stage's ``run_info/``, which the runner keeps unhashed. Equal output hashes mean every downstream key
is unchanged, so stages 02-05 stay cached after the rebuild.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # two smoke trainings of stage 01: ~5 min each on the 2-core CPU (cold cache)

REPO = pathlib.Path(__file__).resolve().parents[1]
STAGE = "01_train_teacher_student"


def _run_stage01(artifacts: pathlib.Path, *extra: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "gaphl.pipeline", "run", "--profile", "smoke",
                           "--artifacts-dir",
                           str(artifacts), "--stage", STAGE, *extra], cwd=REPO, capture_output=True,
                          text=True,
                          timeout=2400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((artifacts / "smoke" / STAGE / "latest" / "manifest.json").read_text())


def test_forced_rebuild_of_stage01_reproduces_its_output_hashes(tmp_path):
    before = _run_stage01(tmp_path)
    after = _run_stage01(tmp_path, "--force")
    assert after["key"] == before["key"]
    for out, record in before["outputs"].items():
        changed = sorted(f for f, r in record["files"].items()
                         if after["outputs"][out]["files"].get(f, {}).get("sha256") != r["sha256"])
        added = sorted(set(after["outputs"][out]["files"]) - set(record["files"]))
        assert after["outputs"][out]["sha256"] == record["sha256"], f"{out}: changed {changed}, added {added}"
