"""A stage's command line from a test: in this process (``run_in_process``: the stage file as ``__main__``
with its argv, the way ``python stages/NN_x.py ARGV`` runs it) or as a fresh interpreter (``run_subprocess``).

A fresh interpreter spends 6-10 s of a 2-core CPU importing jax, mujoco.mjx and jax2onnx before the stage
reads its first flag; the tests of a stage's early errors (missing, corrupt or misplaced inputs, bad flags)
run in process and keep one subprocess case each where the exit status of the real command is the point.
"""

from __future__ import annotations

import contextlib
import io
import runpy
import subprocess
import sys
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_subprocess(script: Path, *argv, timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(script), *map(str, argv)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout_s)


def run_in_process(script: Path, *argv) -> subprocess.CompletedProcess:
    """``python <script> <argv>`` in this process: ``sys.argv`` set, stdout / stderr captured, the
    ``SystemExit`` code as the return code (an uncaught exception: code 1 and its traceback in stderr, as the
    interpreter would print it)."""
    args = [str(script), *map(str, argv)]
    out, err, code = io.StringIO(), io.StringIO(), 0
    saved = sys.argv
    sys.argv = args
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(str(script), run_name="__main__")
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except Exception:  # noqa: BLE001 - reported like the interpreter's own handler would
                traceback.print_exc()
                code = 1
    finally:
        sys.argv = saved
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())
