"""File writes that a crash cannot leave half-done, and file hashes: the one place for both.

Every writer here writes a temporary file in the target's own folder (so the rename stays on one
filesystem) and then ``os.replace``-s it over the target: a reader sees the old file or the new one,
never a truncated one. Parent folders are created. Files are made ``0o644`` (``mkstemp`` makes
``0o600``; artifacts and deploy bundles are read by other users).

| function             | writes                                                          |
| -------------------- | --------------------------------------------------------------- |
| ``write_atomic``       | whatever ``write(tmp_path)`` writes (e.g. ``onnx.save_model``)  |
| ``write_text_atomic``  | a str                                                         |
| ``write_json_atomic``  | ``to_jsonable(obj)`` as indented JSON plus a final newline    |
| ``save_figure_atomic`` | a matplotlib figure (format from the path's suffix)           |
| ``sha256_file``        | (reads) the hex sha256 of a file's bytes, streamed in 1 MiB blocks |
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import tempfile
from collections.abc import Callable, Mapping
from typing import Any

FILE_MODE = 0o644
"""Permissions of every file written here."""

_CHUNK_BYTES = 1 << 20


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of the file's bytes (streamed, 1 MiB at a time)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_CHUNK_BYTES), b""):
            digest.update(block)
    return digest.hexdigest()


def to_jsonable(obj: Any) -> Any:
    """Dataclasses, mappings, tuples, paths and numpy/jax scalars/arrays -> plain JSON types (recursively)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "tolist"):  # numpy / jax arrays and scalars
        return obj.tolist()
    return obj


def write_atomic(path: str | os.PathLike, write: Callable[[str], None]) -> pathlib.Path:
    """Call ``write(tmp_path)`` for a temp file next to ``path``, then rename it over ``path``.

    The temp file keeps ``path``'s suffix (matplotlib picks the format from it) and is removed if
    ``write`` raises, so a failed write leaves neither a partial target nor a stray temp file.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Write ``text`` to ``path`` atomically as UTF-8; returns the path."""
    return write_atomic(path, lambda tmp: pathlib.Path(tmp).write_text(text, encoding="utf-8"))


def write_json_atomic(path: str | os.PathLike, obj: Any, *, sort_keys: bool = False) -> pathlib.Path:
    """Write ``to_jsonable(obj)`` to ``path`` atomically as 2-space-indented JSON ending in a newline."""
    return write_text_atomic(path, json.dumps(to_jsonable(obj), indent=2, sort_keys=sort_keys) + "\n")


def save_figure_atomic(fig, path: str | os.PathLike, **savefig_kwargs) -> pathlib.Path:
    """``fig.savefig`` to ``path`` atomically (format from ``path``'s suffix unless ``format=`` is given)."""
    fmt = savefig_kwargs.pop("format", pathlib.Path(path).suffix.lstrip(".") or None)
    return write_atomic(path, lambda tmp: fig.savefig(tmp, format=fmt, **savefig_kwargs))
