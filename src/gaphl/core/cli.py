"""Stage command lines: a params dict -> tyro argv, and the stage's resolved Args -> JSON.

The runner (``gaphl.pipeline``) resolves each stage's params from ``pipeline.yaml`` into a flat dict of
``{leaf_field_name: value}`` and calls the stage as ``<cmd> --out-dir <dir> <params_to_argv(params)>``.
The argv follows tyro's conventions for a frozen ``Args`` dataclass:

| value            | argv                                   |
| ---------------- | -------------------------------------- |
| ``True``/``False`` | ``--flag`` / ``--no-flag``            |
| int, float, str  | ``--name value`` (floats as ``repr``)  |
| list / tuple     | ``--name v1 v2 v3`` (space-separated)  |
| ``None``         | omitted (the dataclass default applies) |

Field names are converted to kebab case (``num_envs`` -> ``--num-envs``), as tyro does by default. A dotted
name addresses a field of a config dataclass nested one level in ``Args`` (``camera.width_px`` ->
``--camera.width-px``, tyro's flag for ``Args.camera.width_px``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

from gaphl.core.fileio import to_jsonable, write_json_atomic

write_json = write_json_atomic
"""``cli.write_json`` is :func:`gaphl.core.fileio.write_json_atomic` (kept: stages and
the runner import it)."""

__all__ = ["flag_name", "params_to_argv", "split_passthrough", "to_jsonable", "write_json"]


def flag_name(field_name: str) -> str:
    """``num_envs`` -> ``--num-envs``, ``camera.width_px`` -> ``--camera.width-px`` (tyro's default flags for
    a dataclass field and for a field of a nested config dataclass; one level of nesting)."""
    parts = field_name.split(".")
    if len(parts) > 2 or not all(p and p.replace("_", "a").replace("-", "a").isalnum() for p in parts):
        raise ValueError(f"not a valid Args field name: {field_name!r} (a leaf, or <nested config>.<leaf>)")
    return "--" + field_name.replace("_", "-")


def _scalar_to_str(name: str, value: Any) -> str:
    if isinstance(value, bool):
        raise ValueError(f"param {name!r}: a bool inside a list cannot be passed to tyro; use a scalar bool")
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"param {name!r}: non-finite float {value!r}")
        return repr(value)
    if isinstance(value, int | str):
        return str(value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise ValueError(
        f"param {name!r}: unsupported value type {type(value).__name__} ({value!r}); "
        "params must be bool, int, float, str, a list of those, or null"
    )


def params_to_argv(params: Mapping[str, Any]) -> list[str]:
    """Flat params dict -> argv list for a tyro-parsed Args dataclass (see the module table).

    Keys keep their order. Raises ``ValueError`` naming the key for nested dicts, NaN/inf and other
    values tyro cannot parse.
    """
    argv: list[str] = []
    for name, value in params.items():
        flag = flag_name(name)
        if value is None:
            continue
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, list | tuple):
            argv.append(flag)
            argv.extend(_scalar_to_str(name, v) for v in value)
        elif isinstance(value, Mapping):
            raise ValueError(f"param {name!r}: nested mappings are not supported; use flat leaf names")
        else:
            argv.extend([flag, _scalar_to_str(name, value)])
    return argv


def split_passthrough(argv: Sequence[str] | None = None) -> tuple[list[str], list[str]]:
    """``(own, passed_on)``: a command line split at its first ``--`` (``sys.argv[1:]`` when ``argv`` is
    None); what follows ``--`` goes to the commands a driver starts (``gaphl.rl.arms``,
    ``bench/multi_gpu.py``)."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    if "--" not in args:
        return args, []
    i = args.index("--")
    return args[:i], args[i + 1:]
