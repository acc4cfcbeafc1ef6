"""Stage I/O shared by stages 02-05: one-line errors, config/metrics/run-info writing, atomic figures,
publishing.

A stage imports ``gaphl.core.quiet_mjx`` before anything else of gaphl (it silences MJX's "Failed to import
warp" lines); this module itself imports neither jax nor mujoco, so the runner uses it too (``publish``).

Layout of a stage's ``--out-dir`` (the runner's artifact):

- the declared outputs (``pipeline.yaml`` ``outs``): hashed by the runner; nothing run-specific goes in them
  (no wall times, host names, pids, temp or absolute paths), so a rebuild on the same inputs is
  byte-identical;
- ``run_info/`` (``RUN_INFO_DIR``): wall times, throughput, device, TensorBoard event files; kept in the
  artifact, never hashed (the runner records it in the manifest as ``unhashed``);
- ``config.json`` (the resolved ``Args``, paths relative to the out dir's parent where possible) and
  ``metrics.json``: beside the outputs, unhashed;
- ``publish.json`` (``PUBLISH_LIST``): which artifact files ``python -m gaphl.pipeline run --publish`` copies
  into the stage's ``publish_dir`` (relative paths on both sides).

Errors: ``ExpectedError(what, path, fix)`` is a failure the user can fix (a missing or corrupt input, a bad
flag, an output path that is a file); ``run(main, Args)`` prints it as one line
``error: <what>: <path>; fix: <command>`` and exits 2. Anything else keeps its traceback.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import pathlib
import re
import shutil
import sys
from collections.abc import Callable, Iterator, Mapping
from typing import Any, TypeVar

from gaphl.core import compile_cache, fileio
from gaphl.core.fileio import to_jsonable
from gaphl.core.fileio import write_json_atomic as write_json

RUN_INFO_DIR = "run_info"
PUBLISH_LIST = "publish.json"
EXPECTED_EXIT_CODE = 2
# artifacts/<profile>/<stage>/<key or .tmp-...>/<out>: where a runner-built input lives
_ARTIFACT_PATH = re.compile(r"artifacts/(?P<profile>[\w.-]+)/(?P<stage>\d\d_\w+)/")

T = TypeVar("T")


# ----------------------------------------------------------------------------------------------------
# one-line errors
# ----------------------------------------------------------------------------------------------------


class ExpectedError(Exception):
    """A failure the user can fix: ``what`` is wrong with ``path``; ``fix`` is the exact
    command that fixes it."""

    def __init__(self, what: str, path: str | os.PathLike | None = None, fix: str | None = None):
        self.what, self.path, self.fix = what, None if path is None else os.fspath(path), fix
        super().__init__(self.line())

    def line(self) -> str:
        text = self.what.replace("\n", " ")
        if self.path is not None:
            text += f": {self.path}"
        if self.fix:
            text += f"; fix: {self.fix}"
        return text


def rerun_command(stage: str, path: str | os.PathLike | None = None, force: bool = False) -> str:
    """The runner command that (re)builds ``stage``; the profile is read from an ``artifacts/<profile>/``
    path, else ``smoke``. ``force``: rebuild even if the runner thinks it is cached."""
    match = _ARTIFACT_PATH.search(pathlib.Path(path).resolve().as_posix() + "/") if path is not None else None
    profile = match.group("profile") if match else "smoke"
    return f"python -m gaphl.pipeline run --profile {profile} --stage {stage}" + (" --force" if force else "")


def load_input(loader: Callable[..., T], path: str | os.PathLike, upstream_stage: str, *args: Any) -> T:
    """``loader(path, *args)``; a missing path or the library's own corrupt-input errors
    (``FileNotFoundError``, ``ValueError``, ``RuntimeError`` subclasses raised by the readers) become one
    ``ExpectedError`` naming the path and the command that rebuilds it (``upstream_stage`` forced: its cached
    copy is what is broken)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ExpectedError(f"input missing (build it with stage {upstream_stage})", path,
                            rerun_command(upstream_stage, path))
    try:
        return loader(path, *args)
    except (FileNotFoundError, ValueError, RuntimeError, OSError, KeyError) as err:
        # the library's own hint is replaced by the fix below
        message = str(err).split("\n")[0].split("; ")[0]
        raise ExpectedError(f"input is incomplete or corrupt ({message})", path,
                            rerun_command(upstream_stage, path, force=True)) from err


def require(condition: bool, what: str, path: str | os.PathLike | None = None,
            fix: str | None = None) -> None:
    """Raise ``ExpectedError(what, path, fix)`` unless ``condition``."""
    if not condition:
        raise ExpectedError(what, path, fix)


def fresh_output_dir(path: pathlib.Path) -> pathlib.Path:
    """An empty output dir at ``path``: a plain file there is refused (one line, with the ``rm``); an existing
    dir is replaced (no stale file from an earlier run survives next to the new ones). Returns ``path``."""
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise ExpectedError("output path exists and is not a directory", path, f"rm {path}")
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


def run(main: Callable[[Any], int | None], args_type: type, argv: list[str] | None = None) -> None:
    """A stage's ``__main__``: turn on the persistent compilation cache, parse ``Args`` with tyro, call
    ``main`` (a non-zero int it returns is the exit status); an ``ExpectedError`` prints ``error: ...`` (one
    line, stderr) and exits 2. Other errors keep the traceback."""
    import tyro

    compile_cache.enable()
    printed = io.StringIO()
    try:
        with contextlib.redirect_stderr(printed):
            args = tyro.cli(args_type, args=argv)
    except SystemExit as err:  # a usage error (tyro draws a box over several lines): one line; --help as is
        if err.code in (0, None):
            sys.stderr.write(printed.getvalue())
        else:
            print(f"error: {_usage_error_line(printed.getvalue())}", file=sys.stderr, flush=True)
        raise SystemExit(err.code) from None
    sys.stderr.write(printed.getvalue())
    try:
        rc = main(args)
    except ExpectedError as err:
        print(f"error: {err.line()}", file=sys.stderr, flush=True)
        raise SystemExit(EXPECTED_EXIT_CODE) from None
    if isinstance(rc, int) and rc:
        raise SystemExit(rc)  # a stage's own exit status (stage 01: 75 = stopped early, call again)


def _usage_error_line(text: str) -> str:
    """tyro's boxed usage error -> ``<its lines joined>; fix: <the --help line it names>``."""
    rows = [line.strip().strip("│╭╮╰╯").strip(" ─") for line in text.splitlines()]
    # a separator row: rich draws it with "─", or with ASCII "-" on a stream it does not trust with UTF-8
    rows = [row for row in rows if row and not set(row) <= set("-─+|")]
    script = next((row.split()[-2] for row in rows if row.endswith("--help") and len(row.split()) > 1), None)
    body = [row for row in rows if "helptext" not in row and "--help" not in row]
    title = body[0] if body else "bad command line"
    detail = [row.rstrip(":") for row in body[1:3] if row != title]
    fix = f"; fix: see `{script} --help`" if script else ""
    return "; ".join(detail or [title]) + fix


def compiling(what: str, cpu_estimate: str) -> None:
    """One line before a long JAX compile: what is compiled and how long it took (``cpu_estimate``, measured
    in a smoke run on the project's 2-core CPU shared with other jobs; seconds once the persistent cache holds
    it)."""
    where = compile_cache.cache_dir()
    cached = f"; seconds once {where} holds it" if where is not None else ""
    print(f"compiling {what}: ~{cpu_estimate} on a 2-core CPU{cached}", flush=True)


# ----------------------------------------------------------------------------------------------------
# writing outputs
# ----------------------------------------------------------------------------------------------------


def portable(obj: Any, out_dir: pathlib.Path) -> Any:
    """``to_jsonable(obj)`` with every path string under ``out_dir``'s parent made relative to it (no temp or
    absolute paths in written configs)."""
    base = pathlib.Path(out_dir).resolve().parent

    def rel(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: rel(v) for k, v in value.items()}
        if isinstance(value, list):
            return [rel(v) for v in value]
        if isinstance(value, str) and (value.startswith("/") or value.startswith(".")) and os.sep in value:
            resolved = pathlib.Path(value).resolve()
            if resolved.is_relative_to(base):
                return resolved.relative_to(base).as_posix()
        return value

    return rel(to_jsonable(obj))


def write_config(out_dir: pathlib.Path, args: Any) -> pathlib.Path:
    """``<out_dir>/config.json``: the resolved ``Args`` (``portable`` paths)."""
    return write_json(pathlib.Path(out_dir) / "config.json", portable(dataclasses.asdict(args), out_dir))


def write_metrics(out_dir: pathlib.Path, metrics: Mapping[str, Any]) -> pathlib.Path:
    """``<out_dir>/metrics.json``."""
    return write_json(pathlib.Path(out_dir) / "metrics.json", metrics)


def run_info_dir(out_dir: pathlib.Path) -> pathlib.Path:
    """``<out_dir>/run_info/`` (created): the place for anything run-specific (never hashed)."""
    path = pathlib.Path(out_dir) / RUN_INFO_DIR
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_run_info(out_dir: pathlib.Path, name: str, obj: Mapping[str, Any]) -> pathlib.Path:
    """``<out_dir>/run_info/<name>.json`` (wall times, throughput, device)."""
    return write_json(run_info_dir(out_dir) / f"{name}.json", obj)


def save_figure(fig, path: pathlib.Path, dpi: int = 100) -> pathlib.Path:
    """Save a matplotlib figure atomically (temp file + rename) with no run-specific
    metadata, and close it."""
    import matplotlib.pyplot as plt

    path = pathlib.Path(path)
    try:
        return fileio.save_figure_atomic(fig, path, dpi=dpi, metadata={"Software": None}
                                         if path.suffix == ".png" else None)
    finally:
        plt.close(fig)


def say_if_empty(ax, has_data: bool, what: str) -> bool:
    """Write ``no data: <what>`` across an axes that has nothing to show; returns ``has_data``."""
    if not has_data:
        ax.text(0.5, 0.5, f"no data: {what}", ha="center", va="center", transform=ax.transAxes, fontsize=9,
                color="0.4")
    return has_data


@contextlib.contextmanager
def quiet_stderr() -> Iterator[None]:
    """Swallow what a library prints to Python's stderr inside the block (progress bars)."""
    with contextlib.redirect_stderr(io.StringIO()):
        yield


# ----------------------------------------------------------------------------------------------------
# publishing (only with the runner's --publish, or a stage's own --publish-dir)
# ----------------------------------------------------------------------------------------------------


def write_publish_list(out_dir: pathlib.Path, files: Mapping[str, str]) -> pathlib.Path:
    """``<out_dir>/publish.json``: ``{artifact-relative source: publish-dir-relative destination}``; only
    files that exist are listed."""
    out_dir = pathlib.Path(out_dir)
    present = {src: dst for src, dst in files.items() if (out_dir / src).is_file()}
    return write_json(out_dir / PUBLISH_LIST, present)


def publish(artifact: pathlib.Path, publish_dir: pathlib.Path) -> list[pathlib.Path]:
    """Copy the files listed in ``<artifact>/publish.json`` into ``publish_dir`` (atomic per file); returns
    the written paths. An artifact without the list publishes nothing."""
    artifact, publish_dir = pathlib.Path(artifact), pathlib.Path(publish_dir)
    listing = artifact / PUBLISH_LIST
    if not listing.is_file():
        return []
    written = []
    for src, dst in json.loads(listing.read_text()).items():
        target = (publish_dir / dst).resolve()
        fileio.write_atomic(target, lambda tmp, src=src: shutil.copyfile(artifact / src, tmp))
        written.append(target)
    return written
