"""Running one stage: its argv, its process group, the temp dir, the manifest and the
rename into the cache."""

from __future__ import annotations

import ast
import datetime
import json
import os
import pathlib
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from typing import Any

from gaphl.core.cli import flag_name, params_to_argv, to_jsonable
from gaphl.runner.cache import StageState, _point_latest, _remove, stage_dir
from gaphl.runner.config import (
    _CACHE,
    FAILED_LOG_NAME,
    LOG_NAME,
    MANIFEST_NAME,
    PARAMS_NAME,
    STOP_GRACE_S,
    STOPPED_EXIT_CODE,
    Pipeline,
    PipelineError,
    Stage,
    StageStopped,
    resolve_params,
    stage_inputs,
)
from gaphl.runner.hashing import file_records, tree_hash

# RUN_INFO_DIR: <artifact>/run_info/ (timings, host, TensorBoard), never hashed;
# PUBLISH_LIST: <artifact>/publish.json


def script_args_fields(script: pathlib.Path) -> list[str] | None:
    """Field names of the module-level ``class Args`` dataclass of a stage script, read with ``ast``
    (nothing is imported). None if the script has no ``Args`` class or cannot be parsed."""
    try:
        tree = ast.parse(script.read_text(), filename=str(script))
    except (OSError, SyntaxError, ValueError):
        return None
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == "Args":
            return [n.target.id for n in node.body if isinstance(n, ast.AnnAssign)
                    and isinstance(n.target, ast.Name)]
    return None


def args_mismatches(pipeline: Pipeline, stage: Stage, profile: str) -> list[str]:
    """Flags the runner would pass that the stage script's ``Args`` does not declare (empty if none, or if
    the script has no ``Args`` class to check against). Names the flag and where to fix it."""
    if stage.script is None or not (pipeline.root / stage.script).is_file():
        return []
    fields = script_args_fields(pipeline.root / stage.script)
    if fields is None:
        return []
    wanted = ["out_dir", *stage_inputs(resolve_params(pipeline, stage, profile)),
              *(f"{out}_dir" for _, out in stage.upstream)]
    def source(name: str) -> str:
        return "its upstream deps" if name.endswith("_dir") and name != "out_dir" else "pipeline.yaml params"

    return [f"{flag_name(name)}: {stage.script} has no Args field {name.split('.')[0]!r} (it comes from "
            f"{source(name)}; rename one side)" for name in wanted if name.split(".")[0] not in fields]


def _git_sha(root: pathlib.Path) -> str | None:
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (sha + ("-dirty" if dirty else "")) if sha else None


_DEVICE_PROBE = (
    "import json, jax; d = jax.devices()[0]; print(json.dumps({'backend': jax.default_backend(), "
    "'platform': d.platform, 'device_kind': d.device_kind, 'device_count': jax.device_count()}))"
)


def device_info() -> dict[str, Any]:
    """JAX's default backend, first device's platform and kind, device count (cached per process).

    Probed in a short child interpreter, never in the runner itself: initialising a GPU backend here
    would preallocate GPU memory for the runner's whole lifetime and starve the stages it launches.
    """
    if "_device" not in _CACHE:
        try:
            out = subprocess.run([sys.executable, "-c", _DEVICE_PROBE], capture_output=True, text=True,
                                 timeout=300, env={**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"})
            info = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else None
        except (OSError, subprocess.SubprocessError, json.JSONDecodeError, IndexError):
            info, out = None, None
        if info is None:
            reason = (out.stderr.strip().splitlines()
                      or ["no output"])[-1] if out is not None else "probe failed"
            info = {"backend": "unknown", "platform": "unknown", "device_kind": f"jax failed: {reason}",
                    "device_count": 0}
        _CACHE["_device"] = info
    return _CACHE["_device"]


def build_argv(stage: Stage, params: Mapping[str, Any], out_dir: pathlib.Path,
               upstream_dirs: Mapping[str, pathlib.Path]) -> list[str]:
    """``<cmd> --out-dir <dir> <params> --<out>-dir <path>...`` with ``python`` -> ``sys.executable``."""
    cmd = shlex.split(stage.cmd)
    if cmd[0] in ("python", "python3"):
        cmd[0] = sys.executable
    argv = [*cmd, "--out-dir", str(out_dir), *params_to_argv(params)]
    for out, path in upstream_dirs.items():
        argv += [flag_name(out) + "-dir", str(path)]
    return argv


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _stop_stage(proc: subprocess.Popen) -> None:
    """Stop a stage's process group: SIGINT (the stage sees Ctrl-C), SIGKILL after ``STOP_GRACE_S`` or at
    a second Ctrl-C; then SIGKILL to whatever of the group is left (processes the stage spawned)."""
    if proc.poll() is None:
        _signal_group(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=STOP_GRACE_S)
        except (subprocess.TimeoutExpired, KeyboardInterrupt):
            _signal_group(proc.pid, signal.SIGKILL)
            proc.wait()
    _signal_group(proc.pid, signal.SIGKILL)


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_runner():
    """A ``preexec_fn`` that makes the kernel SIGKILL the stage when the runner dies (Linux
    ``PR_SET_PDEATHSIG``), so a runner killed with SIGKILL leaves no stage running; None elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    runner_pid = os.getpid()

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != runner_pid:  # the runner died before prctl took effect
            os._exit(1)

    return preexec


RESUME_PREFIX = ".resume-"


def resume_dir(artifacts: pathlib.Path, profile: str, stage_name: str, key: str) -> pathlib.Path:
    """A resumable stage's checkpoint dir for one cache key: kept when the stage stops at a checkpoint (exit
    75), so the next run of the same key continues it; removed once the stage completes."""
    return stage_dir(artifacts, profile, stage_name) / f"{RESUME_PREFIX}{key}"


def run_stage(pipeline: Pipeline, state: StageState, profile: str, artifacts: pathlib.Path,
              upstream_dirs: Mapping[str, pathlib.Path], log=print, max_minutes: float = 0.0) -> pathlib.Path:
    """Run one stage into a temp dir, verify its outs, write manifest + params, rename into the cache.

    Returns the artifact dir. On a non-zero exit, missing outputs or Ctrl-C, removes the temp dir and
    raises ``PipelineError`` (``KeyboardInterrupt`` is re-raised); ``latest`` is left untouched. A
    ``resumable`` stage also gets ``--checkpoint-dir <resume dir> --resume`` (and ``--max-minutes`` when
    ``max_minutes`` > 0); its exit 75 raises ``StageStopped`` with the checkpoint kept. The stage
    runs in its own process group, which is stopped (``_stop_stage``) on any exception in the runner.
    """
    stage, key, parts = state.stage, state.key, state.parts
    stage_root = stage_dir(artifacts, profile, stage.name)
    stage_root.mkdir(parents=True, exist_ok=True)
    tmp = stage_root / f".tmp-{key}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    argv = build_argv(stage, parts["params"], tmp, upstream_dirs)
    resume = resume_dir(artifacts, profile, stage.name, key) if stage.resumable else None
    if resume is not None:
        if resume.is_dir() and any(resume.iterdir()):
            log(f"[{stage.name}] continuing from the checkpoint of an earlier stopped run: {resume}")
        resume.mkdir(parents=True, exist_ok=True)
        argv += ["--checkpoint-dir", str(resume), "--resume"]
        if max_minutes > 0:
            argv += ["--max-minutes", str(max_minutes)]
    log(f"[{stage.name}] $ {shlex.join(argv)}")
    start = time.monotonic()
    proc = None
    try:
        with open(tmp / LOG_NAME, "wb") as log_file:
            # Unbuffered child so its output (tqdm bars included) streams live; read1 returns partial lines.
            env = {**os.environ, "PYTHONUNBUFFERED": "1"}
            # Its own session and process group, so the runner can stop the stage with everything it spawned.
            proc = subprocess.Popen(argv, cwd=pipeline.root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True, preexec_fn=_die_with_runner())
            for chunk in iter(lambda: proc.stdout.read1(1 << 16), b""):
                sys.stdout.buffer.write(chunk)
                sys.stdout.flush()
                log_file.write(chunk)
            returncode = proc.wait()
        wall_time_s = time.monotonic() - start
        if resume is not None and returncode == STOPPED_EXIT_CODE:
            raise StageStopped(f"stage {stage.name} stopped at a checkpoint after {wall_time_s:.1f} "
                               "s (exit 75); nothing was cached; run the same command again to continue "
                               f"from {resume}")
        if returncode != 0:
            raise PipelineError(f"stage {stage.name} failed with exit code {returncode} after "
                                f"{wall_time_s:.1f} s (log kept in {stage_root / FAILED_LOG_NAME}); no "
                                f"artifact was written and the previous good one (if any) is still served")
        missing = [out for out in stage.outs if not (tmp / out).exists()]
        if missing:
            raise PipelineError(f"stage {stage.name} exited 0 but did not write its declared "
                                f"outputs {missing} under --out-dir; fix the script or the 'outs' in "
                                f"{pipeline.path}:{stage.line}")
        outputs = {}
        for out in stage.outs:
            records = file_records(tmp / out)
            outputs[out] = {"sha256": tree_hash(records), "files": records}
        manifest = {
            "stage": stage.name,
            "profile": profile,
            "key": key,
            "key_parts": parts,
            "outputs": outputs,
            # kept in the artifact, outside every hash: run_info/ (timings, host,
            # TensorBoard), config, metrics
            "unhashed": sorted(p.name for p in tmp.iterdir() if p.name not in stage.outs
                               and p.name != LOG_NAME)
                        + [LOG_NAME, MANIFEST_NAME, PARAMS_NAME],
            "argv": [str(a) for a in argv],
            "wall_time_s": round(wall_time_s, 3),
            "host": platform.node(),
            "device": device_info(),
            "git_sha": _git_sha(pipeline.root),
            "finished_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        (tmp / PARAMS_NAME).write_text(json.dumps(to_jsonable(parts["params"]), indent=2) + "\n")
        (tmp / MANIFEST_NAME).write_text(json.dumps(to_jsonable(manifest), indent=2) + "\n")
        final = stage_root / key
        _remove(final)
        os.replace(tmp, final)
        _point_latest(stage_root, key)
        if resume is not None:  # complete: the checkpoints of the stopped runs are no longer needed
            shutil.rmtree(resume, ignore_errors=True)
        log(f"[{stage.name}] done in {wall_time_s:.1f} s -> {final}")
        return final
    except BaseException:
        if proc is not None:
            _stop_stage(proc)
        if (tmp / LOG_NAME).exists():
            os.replace(tmp / LOG_NAME, stage_root / FAILED_LOG_NAME)
        shutil.rmtree(tmp, ignore_errors=True)
        raise


