"""The per-profile run lock (``artifacts/<profile>/.lock``) and the temp dirs that killed
runners left behind."""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import pathlib
import shlex
import sys
import time
from collections.abc import Iterator, Mapping
from typing import Any

from gaphl.runner.cache import _remove, stage_dir
from gaphl.runner.config import _TEMP_DIR_RE, LOCK_NAME, LOCK_WAIT_S, Pipeline, PipelineError

# RUN_INFO_DIR: <artifact>/run_info/ (timings, host, TensorBoard), never hashed;
# PUBLISH_LIST: <artifact>/publish.json


class ProfileLocked(PipelineError):
    """Another process holds ``artifacts/<profile>/.lock``; ``holder`` is its JSON (pid, cmd, started_utc)."""

    def __init__(self, lock_path: pathlib.Path, holder: Mapping[str, Any]):
        self.holder = dict(holder)
        super().__init__(f"{lock_path.parent} is locked by {describe_holder(holder)}; wait for it to finish "
                         f"or stop it (kill {holder.get('pid', '<pid>')})")


def describe_holder(holder: Mapping[str, Any]) -> str:
    """``pid 123 (`python -m gaphl.pipeline run --profile smoke`, since
    2025-01-01T10:00:00+00:00)``, one line."""
    if not holder.get("pid"):
        return "a process that has not written its details yet"
    cmd = str(holder.get("cmd", "?")).replace("\n", "\\n")
    cmd = cmd if len(cmd) <= 200 else cmd[:197] + "..."
    return f"pid {holder['pid']} (`{cmd}`, since {holder.get('started_utc', '?')})"


def _read_holder(fd: int) -> dict[str, Any]:
    try:
        holder = json.loads(os.pread(fd, 1 << 16, 0).decode() or "{}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return holder if isinstance(holder, dict) else {}


def acquire_profile_lock(profile_dir: pathlib.Path, wait_s: float = LOCK_WAIT_S) -> int:
    """Take the advisory lock ``<profile_dir>/.lock`` (``fcntl.flock``, exclusive) and write this process's
    pid, command line and start time into it; returns the fd (pass it to ``release_profile_lock``).

    Retries for ``wait_s`` (another command may hold it for a moment), then raises ``ProfileLocked``
    naming the holder. The kernel drops the lock when the holder exits, however it exits.
    """
    profile_dir.mkdir(parents=True, exist_ok=True)
    path = profile_dir / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # no O_TRUNC: the holder's details stay readable
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() >= deadline:
                holder = _read_holder(fd)
                os.close(fd)
                raise ProfileLocked(path, holder) from None
            time.sleep(0.05)
        except BaseException:
            os.close(fd)
            raise
    argv = getattr(sys, "orig_argv", sys.argv)
    holder = {"pid": os.getpid(), "cmd": shlex.join(argv),
              "started_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
    return fd


def release_profile_lock(fd: int) -> None:
    """Clear the holder's details, then drop the lock."""
    try:
        os.ftruncate(fd, 0)
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


@contextlib.contextmanager
def profile_lock(profile_dir: pathlib.Path, wait_s: float = LOCK_WAIT_S) -> Iterator[None]:
    """``with profile_lock(artifacts / profile):`` holds the profile's run lock (see
    ``acquire_profile_lock``)."""
    fd = acquire_profile_lock(profile_dir, wait_s)
    try:
        yield
    finally:
        release_profile_lock(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def stale_temp_dirs(pipeline: Pipeline, profile: str,
                    artifacts: pathlib.Path) -> list[tuple[str, pathlib.Path, int]]:
    """``(stage, dir, pid)`` of every ``.tmp-<key>-<pid>`` (and ``.trash-...-<pid>``) dir of the profile whose
    runner ``pid`` is no longer alive: left by a runner that was killed (SIGKILL, power loss)."""
    stale = []
    for stage in pipeline.stages:
        root = stage_dir(artifacts, profile, stage.name)
        if not root.is_dir():
            continue
        for child in sorted(root.iterdir()):
            match = _TEMP_DIR_RE.match(child.name)
            if match is None or child.is_symlink() or not child.is_dir():
                continue
            pid = int(match.group(1))
            if pid > 0 and pid != os.getpid() and not _pid_alive(pid):
                stale.append((stage.name, child, pid))
    return stale


def sweep_stale_temp_dirs(pipeline: Pipeline, profile: str, artifacts: pathlib.Path, log=print) -> int:
    """Remove the ``stale_temp_dirs`` (one log line each); call with the profile lock
    held. Returns how many."""
    stale = stale_temp_dirs(pipeline, profile, artifacts)
    for stage_name, path, pid in stale:
        _remove(path)
        log(f"[{stage_name}] removed stale temp dir {path} (its runner, pid {pid}, is no longer running)")
    return len(stale)


