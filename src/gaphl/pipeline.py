"""The cached stage runner: ``python -m gaphl.pipeline run|status|clean`` (DVC-like semantics).

``pipeline.yaml`` (next to this repo's ``src/``) declares

- ``params:``   groups of stage settings, ``{group: {leaf_field_name: value}}``;
- ``stages:``   per stage ``cmd``, ``deps`` (files/dirs, and upstream outputs written ``<stage>/<out>``),
                ``params`` (group names or dotted ``group.leaf`` keys) and ``outs`` (output names);
- ``profiles:`` ``{profile: {"group.leaf": value}}`` overrides (``smoke``, ``cpu``, ``gpu``, ``paper``).

A stage is called as ``<cmd> --out-dir <tmp> --<leaf> <value>... --<upstream-out>-dir <path>...`` with
``python`` in ``cmd`` replaced by the running interpreter (``sys.executable``), cwd = the repo root.

Publishing: a param named ``publish_dir`` is never passed to the stage and is not part of its key. With
``run --publish`` the runner copies the files a stage listed in ``<artifact>/publish.json`` into that dir
(relative to the root) once the stage is up to date, cached or not; without ``--publish`` nothing outside
the artifacts folder is written (``make test`` and ``make reproduce`` leave the git tree clean).

Unhashed: only the declared ``outs`` are hashed. Everything else a stage writes beside them (``run_info/``
with wall times, throughput, device and TensorBoard logs; ``config.json``, ``metrics.json``,
``publish.json``) is kept in the artifact and listed in the manifest under ``unhashed``, so a rebuild on
the same inputs reproduces the output hashes and downstream stays cached.

Cache key: sha256 of the JSON of the *key parts*: ``cmd``, ``script`` (hash of the stage's script),
``deps`` (hash of every other file/dir dep), ``imports`` (``{path: sha256}`` of the files of a package dep,
e.g. ``src/gaphl``, that the script imports transitively: ``import_closure``), ``params`` (resolved
values), ``upstream`` (sha256 of each upstream output, from its verified manifest) and ``versions``
(python, jax, jaxlib, mujoco, mujoco-mjx, brax, flax). Device, host, wall time and git SHA are recorded in
the manifest but are not part of the key (the same code on CPU and GPU shares a key within a profile).

Layout: ``artifacts/<profile>/<stage>/<key>/{<outs>..., manifest.json, params.json, stage.log}`` and
``artifacts/<profile>/<stage>/latest`` -> ``<key>`` (a relative symlink, replaced atomically) pointing
at the last good artifact. A stage runs into ``.tmp-<key>-<pid>/`` and is renamed to ``<key>/`` only
when it exits 0 and wrote every declared output; otherwise (a crash, Ctrl-C, a missing output) the temp
dir is removed and ``latest`` keeps pointing at the previous good artifact. The stage runs in its own
process group; the runner stops that group when it is interrupted (SIGINT, SIGTERM, SIGHUP) or fails, and
on Linux the kernel kills the stage if the runner itself is killed.

Locking: ``run`` and ``clean`` hold ``artifacts/<profile>/.lock`` (``fcntl.flock``; the file names the
holder's pid, command and start time). A second ``run`` or a ``clean`` of a locked profile exits with
code 3 and one line naming the holder; ``status`` prints a ``locked by`` line. ``run`` and ``status`` remove
(one line each) the temp dirs whose runner pid is no longer alive.

Output verification: the manifest records, per output file, its size, mtime and sha256.
``run`` re-hashes every file of an artifact fully (streaming sha256: 0.21 s for a 100 MB file on the CI
CPU) before trusting it as a cache hit or as an upstream input; ``status`` is cheaper: it re-hashes only
files whose size or mtime changed since the manifest was written (a same-size, same-mtime in-place edit
is caught by ``run``). A failed run's log is kept as ``artifacts/<profile>/<stage>/failed.log``.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import datetime
import fcntl
import hashlib
import importlib.metadata
import json
import os
import pathlib
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import yaml

from gaphl.cli import flag_name, params_to_argv, to_jsonable

# RUN_INFO_DIR: <artifact>/run_info/ (timings, host, TensorBoard), never hashed; PUBLISH_LIST: <artifact>/publish.json
from gaphl.stage_io import PUBLISH_LIST, RUN_INFO_DIR, publish

PROFILES = ("smoke", "cpu", "gpu", "paper")
TOP_LEVEL_KEYS = ("params", "stages", "profiles")
STAGE_KEYS = ("cmd", "deps", "params", "outs", "desc")
VERSIONED_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax")
MANIFEST_NAME = "manifest.json"
PARAMS_NAME = "params.json"
LOG_NAME = "stage.log"
PUBLISH_PARAM = "publish_dir"  # a stage param the runner keeps for itself (run --publish), not a stage input
LATEST_NAME = "latest"
FAILED_LOG_NAME = "failed.log"  # stage.log of the last failed run, next to the artifacts
HASH_CHUNK_BYTES = 1 << 20
MAX_CHANGES_SHOWN = 6  # a stale stage's reason names at most this many changed key parts ("and N more")
LOCK_NAME = ".lock"  # artifacts/<profile>/.lock: the run lock (fcntl.flock) and its holder's pid, cmd, start
LOCK_WAIT_S = 1.0  # a command retries this long before refusing (status holds the lock for a moment)
LOCKED_EXIT_CODE = 3  # run / clean refused: another process holds the profile's lock
STOP_GRACE_S = 10.0  # after SIGINT to a stage's process group, SIGKILL follows this much later
_TEMP_DIR_RE = re.compile(r"^\.(?:tmp|trash)-.+-(\d+)$")  # .tmp-<key>-<pid>, .trash-<name>-<pid>
_CACHE: dict[str, Any] = {}  # per-process: library versions, device info


class PipelineError(Exception):
    """A problem with pipeline.yaml, an artifact or a stage run; the message names it and the fix."""


# ----------------------------------------------------------------------------------------------------
# pipeline.yaml
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of pipeline.yaml.

    ``deps`` are paths relative to the root; ``upstream`` holds the ``(stage, out)`` pairs among them.
    ``script`` is the ``.py`` file named in ``cmd`` (relative to the root), or None for a non-Python cmd.
    """

    name: str
    cmd: str
    deps: tuple[str, ...]
    params: tuple[str, ...]
    outs: tuple[str, ...]
    upstream: tuple[tuple[str, str], ...]
    script: str | None
    line: int


@dataclasses.dataclass(frozen=True)
class Pipeline:
    """A validated pipeline.yaml: stages in topological order (upstream first)."""

    path: pathlib.Path
    root: pathlib.Path
    params: Mapping[str, Mapping[str, Any]]
    stages: tuple[Stage, ...]
    profiles: Mapping[str, Mapping[str, Any]]

    def stage(self, name: str) -> Stage:
        for stage in self.stages:
            if stage.name == name:
                return stage
        raise PipelineError(f"no stage named {name!r} in {self.path}; stages: {[s.name for s in self.stages]}")


def _key_lines(node: yaml.Node, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], int]:
    """1-based line of every mapping key in a composed YAML tree, keyed by its path of keys."""
    lines: dict[tuple[str, ...], int] = {}
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            path = (*prefix, str(key_node.value))
            lines[path] = key_node.start_mark.line + 1
            lines.update(_key_lines(value_node, path))
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            path = (*prefix, str(index))
            lines[path] = item.start_mark.line + 1
            lines.update(_key_lines(item, path))
    return lines


def _script_of(cmd: str) -> str | None:
    """The first ``*.py`` token of a command (the stage script), or None."""
    for token in shlex.split(cmd):
        if token.endswith(".py"):
            return token
    return None


def load_pipeline(path: str | os.PathLike) -> Pipeline:
    """Parse and validate pipeline.yaml; raise ``PipelineError`` naming the problem, key and line."""
    path = pathlib.Path(path).resolve()
    if not path.is_file():
        raise PipelineError(f"{path}: pipeline file not found (run from the repo root or pass --file)")
    text = path.read_text()
    try:
        node = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise PipelineError(f"{path}: not valid YAML: {err}") from err
    lines = _key_lines(node) if node is not None else {}

    def fail(message: str, *key_path: str) -> PipelineError:
        line = None
        for n in range(len(key_path), 0, -1):
            if tuple(key_path[:n]) in lines:
                line = lines[tuple(key_path[:n])]
                break
        where = f"{path}:{line}" if line is not None else str(path)
        return PipelineError(f"{where}: {message}")

    if not isinstance(data, dict):
        raise fail("top level must be a mapping with keys params, stages, profiles")
    for key in data:
        if key not in TOP_LEVEL_KEYS:
            raise fail(f"unknown top-level key {key!r} (allowed: {', '.join(TOP_LEVEL_KEYS)})", str(key))
    params_raw = data.get("params") or {}
    stages_raw = data.get("stages") or {}
    profiles_raw = data.get("profiles") or {}
    if not isinstance(params_raw, dict):
        raise fail("'params' must map group names to {leaf: value} mappings", "params")
    for group, leaves in params_raw.items():
        if not isinstance(leaves, dict | type(None)):
            raise fail(f"params group {group!r} must be a mapping of leaf names to values", "params", group)
        for leaf, value in (leaves or {}).items():
            if isinstance(value, dict):
                raise fail(f"param {group}.{leaf}: nested mappings are not supported", "params", group, leaf)
    params = {str(g): dict(leaves or {}) for g, leaves in params_raw.items()}

    if not isinstance(stages_raw, dict) or not stages_raw:
        raise fail("'stages' must be a non-empty mapping of stage names", "stages")
    stage_names = [str(s) for s in stages_raw]
    raw_stages: dict[str, Stage] = {}
    for name, spec in stages_raw.items():
        name = str(name)
        at = ("stages", name)
        if not isinstance(spec, dict):
            raise fail(f"stage {name!r} must be a mapping with cmd, deps, params, outs", *at)
        for key in spec:
            if key not in STAGE_KEYS:
                raise fail(f"stage {name!r}: unknown key {key!r} (allowed: {', '.join(STAGE_KEYS)})", *at, key)
        cmd = spec.get("cmd")
        if not isinstance(cmd, str) or not cmd.strip():
            raise fail(f"stage {name!r}: 'cmd' must be a non-empty string", *at, "cmd")
        lists = {}
        for key in ("deps", "params", "outs"):
            value = spec.get(key) or []
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise fail(f"stage {name!r}: {key!r} must be a list of strings", *at, key)
            lists[key] = tuple(value)
        if not lists["outs"]:
            raise fail(f"stage {name!r}: declares no 'outs'", *at)
        for i, out in enumerate(lists["outs"]):
            if "/" in out or out in (MANIFEST_NAME, PARAMS_NAME, LOG_NAME, RUN_INFO_DIR, PUBLISH_LIST) \
                    or out.startswith("."):
                raise fail(f"stage {name!r}: output name {out!r} must be a plain name, not a path or "
                           f"a reserved file", *at, "outs", str(i))
        seen_leaves: dict[str, str] = {}
        for i, ref in enumerate(lists["params"]):
            group, _, leaf = ref.partition(".")
            if group not in params:
                raise fail(f"stage {name!r}: param {ref!r} names unknown group {group!r} "
                           f"(groups under params: {sorted(params)})", *at, "params", str(i))
            leaves = [leaf] if leaf else list(params[group])
            if leaf and leaf not in params[group]:
                raise fail(f"stage {name!r}: unknown param {ref!r} (params.{group} has "
                           f"{sorted(params[group])})", *at, "params", str(i))
            for leaf_name in leaves:
                if leaf_name in seen_leaves and seen_leaves[leaf_name] != group:
                    raise fail(f"stage {name!r}: leaf name {leaf_name!r} comes from both "
                               f"{seen_leaves[leaf_name]!r} and {group!r}; argv would be ambiguous",
                               *at, "params", str(i))
                seen_leaves[leaf_name] = group
        upstream = []
        for i, dep in enumerate(lists["deps"]):
            head, _, out = dep.partition("/")
            if head in stage_names:
                up_spec = stages_raw[head] if isinstance(stages_raw[head], dict) else {}
                if not out or out not in (up_spec.get("outs") or []):
                    raise fail(f"stage {name!r}: dep {dep!r} names an output that stage {head!r} does not "
                               f"declare (its outs: {up_spec.get('outs') or []})", *at, "deps", str(i))
                if head == name:
                    raise fail(f"stage {name!r} depends on its own output {dep!r}", *at, "deps", str(i))
                upstream.append((head, out))
            elif pathlib.PurePosixPath(dep).is_absolute() or ".." in pathlib.PurePosixPath(dep).parts:
                raise fail(f"stage {name!r}: dep {dep!r} must be a path inside the repo", *at, "deps", str(i))
        up_outs = [out for _, out in upstream]
        if len(set(up_outs)) != len(up_outs):
            raise fail(f"stage {name!r}: two upstream outputs share a name {up_outs}; --<out>-dir would clash",
                       *at, "deps")
        script = _script_of(cmd)
        if script is not None and script not in lists["deps"]:
            raise fail(f"stage {name!r}: its script {script!r} must be listed in its deps", *at, "deps")
        raw_stages[name] = Stage(name=name, cmd=cmd, deps=lists["deps"], params=lists["params"],
                                 outs=lists["outs"], upstream=tuple(upstream), script=script,
                                 line=lines.get(at, 0))

    # Topological order (upstream first), stable in declaration order; report a cycle by its path.
    ordered: list[Stage] = []
    state: dict[str, str] = {}

    def visit(name: str, trail: list[str]) -> None:
        if state.get(name) == "done":
            return
        if state.get(name) == "visiting":
            cycle = trail[trail.index(name):] + [name]
            raise fail(f"dependency cycle (x -> y: x needs y's output): {' -> '.join(cycle)}",
                       "stages", name)
        state[name] = "visiting"
        for up, _ in raw_stages[name].upstream:
            visit(up, [*trail, name])
        state[name] = "done"
        ordered.append(raw_stages[name])

    for name in stage_names:
        visit(name, [])

    if not isinstance(profiles_raw, dict):
        raise fail("'profiles' must map profile names to {group.leaf: value} overrides", "profiles")
    profiles: dict[str, dict[str, Any]] = {}
    for profile, overrides in profiles_raw.items():
        profile = str(profile)
        if profile == "auto":
            raise fail("'auto' is reserved (it picks paper or smoke from the JAX platform)", "profiles", profile)
        if not isinstance(overrides, dict | type(None)):
            raise fail(f"profile {profile!r} must be a mapping of dotted keys to values", "profiles", profile)
        for key, value in (overrides or {}).items():
            group, _, leaf = str(key).partition(".")
            if group not in params or leaf not in params[group]:
                raise fail(f"profile {profile!r}: unknown param {key!r} (declare it under params.{group} "
                           "first)", "profiles", profile, str(key))
            default = params[group][leaf]
            if not _same_kind(default, value):
                raise fail(f"profile {profile!r}: {key} = {value!r} ({type(value).__name__}) does not match "
                           f"the type of params.{key} = {default!r} ({type(default).__name__})",
                           "profiles", profile, str(key))
        profiles[profile] = dict(overrides or {})
    return Pipeline(path=path, root=path.parent, params=params, stages=tuple(ordered), profiles=profiles)


def stage_inputs(params: Mapping[str, Any]) -> dict[str, Any]:
    """The params a stage receives (its key part): all but ``PUBLISH_PARAM``, which the runner keeps."""
    return {k: v for k, v in params.items() if k != PUBLISH_PARAM}


def _same_kind(default: Any, value: Any) -> bool:
    """Whether a profile override is type-compatible with the default (ints may override floats; null
    matches anything)."""
    if default is None or value is None:
        return True
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, int | float)
    return isinstance(value, type(default))


def resolve_params(pipeline: Pipeline, stage: Stage, profile: str) -> dict[str, Any]:
    """The stage's ``{leaf: value}`` after applying the profile's overrides, in declaration order."""
    if profile not in pipeline.profiles:
        raise PipelineError(f"unknown profile {profile!r}; {pipeline.path} defines {sorted(pipeline.profiles)}")
    overrides = pipeline.profiles[profile]
    resolved: dict[str, Any] = {}
    for ref in stage.params:
        group, _, leaf = ref.partition(".")
        for leaf_name in [leaf] if leaf else list(pipeline.params[group]):
            resolved[leaf_name] = overrides.get(f"{group}.{leaf_name}", pipeline.params[group][leaf_name])
    return resolved


# ----------------------------------------------------------------------------------------------------
# hashing
# ----------------------------------------------------------------------------------------------------


def sha256_file(path: pathlib.Path) -> str:
    """Streaming sha256 of a file (1 MiB chunks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(HASH_CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


def _walk_files(path: pathlib.Path) -> list[pathlib.Path]:
    """Files under a dir, sorted, skipping caches (``__pycache__``, ``*.pyc``, ``*.egg-info``)."""
    files = []
    for p in sorted(path.rglob("*")):
        rel = p.relative_to(path).parts
        if any(part == "__pycache__" or part.endswith(".egg-info") for part in rel) or p.suffix == ".pyc":
            continue
        if p.is_file():
            files.append(p)
    return files


def file_records(path: pathlib.Path) -> dict[str, dict[str, Any]]:
    """``{relative posix path: {size, mtime_ns, sha256}}`` for a file ("" key) or every file of a dir."""
    files = [path] if path.is_file() else _walk_files(path)
    records = {}
    for f in files:
        stat = f.stat()
        rel = "" if f == path else f.relative_to(path).as_posix()
        records[rel] = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": sha256_file(f)}
    return records


def tree_hash(records: Mapping[str, Mapping[str, Any]]) -> str:
    """One sha256 over the (path, content hash) pairs of ``file_records`` (sizes/mtimes excluded)."""
    digest = hashlib.sha256()
    for rel in sorted(records):
        digest.update(f"{rel}\0{records[rel]['sha256']}\n".encode())
    return digest.hexdigest()


def dep_hash(root: pathlib.Path, dep: str) -> str | None:
    """Content hash of a file or dir dep, or None if it does not exist."""
    path = root / dep
    if not path.exists():
        return None
    return tree_hash(file_records(path))


# ----------------------------------------------------------------------------------------------------
# import closure: which files of a package dep a stage's script can load
# ----------------------------------------------------------------------------------------------------


DOC_SUFFIXES = (".md", ".rst")  # files in a package dir that no code reads (everything else non-.py is data)


def is_package_dep(root: pathlib.Path, dep: str) -> bool:
    """Whether a dep is a Python package dir (it has an ``__init__.py``), e.g. ``src/gaphl``."""
    return (root / dep / "__init__.py").is_file()


def _package_location(package_dir: pathlib.Path) -> tuple[pathlib.Path, str]:
    """``(import root, dotted name)`` of a package dir: ``src/gaphl/deploy`` -> ``(src, "gaphl.deploy")``."""
    parts = [package_dir.name]
    parent = package_dir.parent
    while (parent / "__init__.py").is_file():
        parts.insert(0, parent.name)
        parent = parent.parent
    return parent, ".".join(parts)


def _module_file(import_root: pathlib.Path, dotted: str) -> pathlib.Path | None:
    """The file that ``import <dotted>`` loads from ``import_root`` (a package's ``__init__.py`` wins over a
    same-named ``.py``, as in Python's own finder), or None (a name that is not a module, e.g. a function)."""
    base = import_root.joinpath(*dotted.split("."))
    for candidate in (base / "__init__.py", base.with_name(base.name + ".py")):
        if candidate.is_file():
            return candidate
    return None


def _imported_names(source: bytes, module: str | None, is_package: bool) -> set[str]:
    """Dotted names a module may import, anywhere in it (functions, ``try`` and ``if`` blocks included).

    ``from a.b import c`` yields ``a.b`` and ``a.b.c`` (``c`` may be a submodule; the caller drops names
    that are not files). Relative imports are resolved against ``module`` (None for a stage script, which
    cannot use them). An unparsable file yields nothing: the file itself is still hashed.
    """
    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return set()
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                if module is None:
                    continue
                package = module.split(".") if is_package else module.split(".")[:-1]
                package = package[:len(package) - (node.level - 1)] if node.level > 1 else package
                base = ".".join([*package, *([node.module] if node.module else [])])
            if not base:
                continue
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
    return names


def _package_data(package_dir: pathlib.Path) -> list[pathlib.Path]:
    """Non-Python files a package ships beside its modules (``robot/oli.xml``): every file in its dir and
    in its non-package subdirs, except docs (``DOC_SUFFIXES``), dotfiles and caches."""
    data = []
    for path in sorted(package_dir.iterdir()):
        if path.name.startswith(".") or path.name == "__pycache__":
            continue
        if path.is_file() and path.suffix not in (".py", ".pyc", *DOC_SUFFIXES):
            data.append(path)
        elif path.is_dir() and not (path / "__init__.py").is_file():
            data += [f for f in _walk_files(path) if f.suffix not in DOC_SUFFIXES
                     and not any(part.startswith(".") for part in f.relative_to(path).parts)]
    return data


def import_closure(root: pathlib.Path, script: str, package_dep: str) -> dict[str, str]:
    """``{path: sha256}`` (paths relative to ``root``, sorted) of the files under the package dir
    ``package_dep`` that ``script`` imports, directly or through the package's own modules.

    Found with ``ast`` (nothing is imported): ``import p.x``, ``from p import x``, ``from p.x import y`` and
    relative imports inside the package. Importing ``p.x.y`` also loads ``p/__init__.py`` and
    ``p/x/__init__.py``; every imported package brings its data files (``_package_data``). Not seen:
    dynamic imports (``importlib.import_module``) and ``python -m p.x`` subprocesses.
    """
    package_dir = root / package_dep
    import_root, package_name = _package_location(package_dir)
    files: dict[pathlib.Path, str] = {}  # file -> sha256
    todo: list[tuple[bytes, str | None, bool]] = [((root / script).read_bytes(), None, False)]
    while todo:
        source, module, is_package = todo.pop()
        for name in _imported_names(source, module, is_package):
            if name != package_name and not name.startswith(package_name + "."):
                continue
            parts = name.split(".")
            for n in range(len(package_name.split(".")), len(parts) + 1):  # p, p.x, p.x.y: each one loads
                dotted = ".".join(parts[:n])
                path = _module_file(import_root, dotted)
                if path is None or path in files:
                    continue
                data = path.read_bytes()
                files[path] = hashlib.sha256(data).hexdigest()
                todo.append((data, dotted, path.name == "__init__.py"))
                if path.name == "__init__.py":
                    for extra in _package_data(path.parent):
                        files[extra] = sha256_file(extra)
    by_name = {path.relative_to(root).as_posix(): digest for path, digest in files.items()}
    return {name: by_name[name] for name in sorted(by_name)}


# ----------------------------------------------------------------------------------------------------
# key parts, artifacts, verification
# ----------------------------------------------------------------------------------------------------


def library_versions() -> dict[str, str]:
    """Installed versions of python and ``VERSIONED_PACKAGES`` (``"absent"`` if not installed)."""
    if "_versions" not in _CACHE:
        versions = {"python": platform.python_version()}
        for package in VERSIONED_PACKAGES:
            try:
                versions[package] = importlib.metadata.version(package)
            except importlib.metadata.PackageNotFoundError:
                versions[package] = "absent"
        _CACHE["_versions"] = versions
    return dict(_CACHE["_versions"])


def key_of(parts: Mapping[str, Any]) -> str:
    """The cache key: first 16 hex digits of sha256 over the canonical JSON of the key parts."""
    blob = json.dumps(to_jsonable(parts), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def diff_parts(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """Dotted names of the key parts that differ (``params.num_envs``, ``script``, ``upstream.policies``)."""
    changed = []
    for part in sorted(set(old) | set(new)):
        a, b = old.get(part), new.get(part)
        if isinstance(a, dict) and isinstance(b, dict):
            changed += [f"{part}.{k}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif a != b:
            changed.append(part)
    return changed


def stage_dir(artifacts: pathlib.Path, profile: str, stage: str) -> pathlib.Path:
    return artifacts / profile / stage


def read_manifest(artifact: pathlib.Path) -> dict[str, Any]:
    """Load ``<artifact>/manifest.json``; ``PipelineError`` naming the file if missing or corrupt."""
    path = artifact / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise PipelineError(f"{path}: missing; the artifact is incomplete (it will be rebuilt)") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise PipelineError(f"{path}: corrupt JSON ({err}); the artifact will be rebuilt") from err
    if not isinstance(manifest, dict) or not {"key", "key_parts", "outputs"} <= set(manifest):
        raise PipelineError(f"{path}: missing key/key_parts/outputs; the artifact will be rebuilt")
    return manifest


def verify_artifact(artifact: pathlib.Path, manifest: Mapping[str, Any], full: bool) -> str | None:
    """None if every declared output matches the manifest, else a message saying what differs.

    ``full=True`` re-hashes every file; ``full=False`` re-hashes only files whose size or mtime changed.
    """
    for out, record in manifest["outputs"].items():
        out_path = artifact / out
        if not out_path.exists():
            return f"output {out!r} is missing ({out_path})"
        files = [out_path] if out_path.is_file() else _walk_files(out_path)
        current = {("" if f == out_path else f.relative_to(out_path).as_posix()): f for f in files}
        expected = record["files"]
        if set(current) != set(expected):
            extra, gone = sorted(set(current) - set(expected)), sorted(set(expected) - set(current))
            return f"output {out!r} has different files (added {extra[:3]}, removed {gone[:3]})"
        for rel, f in current.items():
            want = expected[rel]
            stat = f.stat()
            if stat.st_size != want["size"]:
                return f"output {out!r}: {f} has size {stat.st_size}, manifest says {want['size']}"
            if (full or stat.st_mtime_ns != want["mtime_ns"]) and sha256_file(f) != want["sha256"]:
                return f"output {out!r}: {f} does not match its sha256 in the manifest (hash mismatch)"
    return None


@dataclasses.dataclass(frozen=True)
class StageState:
    """What the runner knows about a stage for one profile before running it.

    ``status``: ``cached`` | ``stale`` (``reason`` says which key parts changed) | ``missing`` |
    ``corrupt`` (``reason`` says which output differs) | ``not implemented`` (script missing) |
    ``broken`` (a file dep is missing). When an upstream stage is not cached its output hashes, hence
    this stage's key, are unknown: then ``key`` is None and the status is ``stale`` or ``missing``.
    """

    stage: Stage
    status: str
    reason: str
    key: str | None
    parts: Mapping[str, Any] | None
    artifact: pathlib.Path | None


def _latest(artifacts: pathlib.Path, profile: str, stage: str) -> pathlib.Path | None:
    link = stage_dir(artifacts, profile, stage) / LATEST_NAME
    if not link.is_symlink() and not link.exists():
        return None
    target = link.resolve()
    return target if target.is_dir() else None


def key_parts(pipeline: Pipeline, stage: Stage, profile: str,
              upstream_hashes: Mapping[str, str]) -> dict[str, Any]:
    """The key parts of a stage (see the module docstring); deps that are stage outputs are excluded.

    A dep that is a package dir (``src/gaphl``) of a stage with a Python script is replaced by the
    script's import closure in that package (``imports``); other file/dir deps are hashed whole (``deps``).
    """
    file_deps = [d for d in stage.deps if d.partition("/")[0] not in {s.name for s in pipeline.stages}]
    deps, imports = {}, {}
    for dep in file_deps:
        if dep == stage.script:
            continue
        if stage.script is not None and is_package_dep(pipeline.root, dep):
            imports.update(import_closure(pipeline.root, stage.script, dep))
            continue
        digest = dep_hash(pipeline.root, dep)
        if digest is None:
            raise PipelineError(f"stage {stage.name!r}: dep {dep!r} does not exist under {pipeline.root} "
                                f"({pipeline.path}:{stage.line})")
        deps[dep] = digest
    return {
        "cmd": stage.cmd,
        "script": dep_hash(pipeline.root, stage.script) if stage.script else None,
        "deps": deps,
        "imports": dict(sorted(imports.items())),
        "params": stage_inputs(resolve_params(pipeline, stage, profile)),
        "upstream": dict(upstream_hashes),
        "versions": library_versions(),
    }


def inspect_stages(pipeline: Pipeline, profile: str, artifacts: pathlib.Path,
                   full_verify: bool) -> dict[str, StageState]:
    """Status of every stage in topological order, without running anything."""
    states: dict[str, StageState] = {}
    for stage in pipeline.stages:
        states[stage.name] = _inspect_one(pipeline, stage, profile, artifacts, states, full_verify)
    return states


def _inspect_one(pipeline: Pipeline, stage: Stage, profile: str, artifacts: pathlib.Path,
                 states: Mapping[str, StageState], full_verify: bool) -> StageState:
    if stage.script is not None and not (pipeline.root / stage.script).is_file():
        return StageState(stage, "not implemented", f"{stage.script} does not exist yet", None, None, None)
    upstream_hashes = {}
    for up, out in stage.upstream:
        up_state = states[up]
        if up_state.status != "cached":
            built = _latest(artifacts, profile, stage.name) is not None
            return StageState(stage, "stale" if built else "missing", f"upstream {up} is {up_state.status}",
                              None, None, None)
        manifest = read_manifest(up_state.artifact)
        upstream_hashes[out] = manifest["outputs"][out]["sha256"]
    try:
        parts = key_parts(pipeline, stage, profile, upstream_hashes)
    except PipelineError as err:
        return StageState(stage, "broken", str(err), None, None, None)
    key = key_of(parts)
    artifact = stage_dir(artifacts, profile, stage.name) / key
    if (artifact / MANIFEST_NAME).exists():
        try:
            manifest = read_manifest(artifact)
            problem = verify_artifact(artifact, manifest, full=full_verify)
        except (PipelineError, KeyError, TypeError) as err:
            problem = str(err) if isinstance(err, PipelineError) else f"malformed manifest ({err!r})"
        if problem is None:
            return StageState(stage, "cached", key, key, parts, artifact)
        return StageState(stage, "corrupt", problem, key, parts, artifact)
    latest = _latest(artifacts, profile, stage.name)
    if latest is None:
        return StageState(stage, "missing", "never built for this profile", key, parts, None)
    try:
        old_parts = read_manifest(latest)["key_parts"]
        changed = diff_parts(old_parts, parts)
        shown = changed if len(changed) <= MAX_CHANGES_SHOWN else [
            *changed[:MAX_CHANGES_SHOWN - 1], f"and {len(changed) - MAX_CHANGES_SHOWN + 1} more"]
        reason = "changed: " + ", ".join(shown) if changed else "key scheme changed"
    except PipelineError as err:
        reason = str(err)
    return StageState(stage, "stale", reason, key, parts, None)


# ----------------------------------------------------------------------------------------------------
# running a stage
# ----------------------------------------------------------------------------------------------------


def script_args_fields(script: pathlib.Path) -> list[str] | None:
    """Field names of the module-level ``class Args`` dataclass of a stage script, read with ``ast``
    (nothing is imported). None if the script has no ``Args`` class or cannot be parsed."""
    try:
        tree = ast.parse(script.read_text(), filename=str(script))
    except (OSError, SyntaxError, ValueError):
        return None
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == "Args":
            return [n.target.id for n in node.body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)]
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
    return [f"{flag_name(name)}: {stage.script} has no Args field {name.split('.')[0]!r} (it comes from "
            f"{'its upstream deps' if name.endswith('_dir') and name != 'out_dir' else 'pipeline.yaml params'}"
            f"; rename one side)" for name in wanted if name.split(".")[0] not in fields]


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
            reason = (out.stderr.strip().splitlines() or ["no output"])[-1] if out is not None else "probe failed"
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


def _point_latest(stage_root: pathlib.Path, key: str) -> None:
    tmp_link = stage_root / f".{LATEST_NAME}-{os.getpid()}"
    if tmp_link.is_symlink() or tmp_link.exists():
        tmp_link.unlink()
    tmp_link.symlink_to(key)
    os.replace(tmp_link, stage_root / LATEST_NAME)


def _remove(path: pathlib.Path) -> None:
    """Remove a dir by renaming it aside first, so a half-deleted tree never sits under a key name."""
    if not path.exists():
        return
    aside = path.with_name(f".trash-{path.name}-{os.getpid()}")
    os.replace(path, aside)
    shutil.rmtree(aside, ignore_errors=True)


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


def run_stage(pipeline: Pipeline, state: StageState, profile: str, artifacts: pathlib.Path,
              upstream_dirs: Mapping[str, pathlib.Path], log=print) -> pathlib.Path:
    """Run one stage into a temp dir, verify its outs, write manifest + params, rename into the cache.

    Returns the artifact dir. On a non-zero exit, missing outputs or Ctrl-C, removes the temp dir and
    raises ``PipelineError`` (``KeyboardInterrupt`` is re-raised); ``latest`` is left untouched. The stage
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
        if returncode != 0:
            raise PipelineError(f"stage {stage.name} failed with exit code {returncode} after {wall_time_s:.1f} s "
                                f"(log kept in {stage_root / FAILED_LOG_NAME}); no artifact was written and "
                                f"the previous good one (if any) is still served")
        missing = [out for out in stage.outs if not (tmp / out).exists()]
        if missing:
            raise PipelineError(f"stage {stage.name} exited 0 but did not write its declared outputs {missing} "
                                f"under --out-dir; fix the script or the 'outs' in {pipeline.path}:{stage.line}")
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
            # kept in the artifact, outside every hash: run_info/ (timings, host, TensorBoard), config, metrics
            "unhashed": sorted(p.name for p in tmp.iterdir() if p.name not in stage.outs and p.name != LOG_NAME)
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
        log(f"[{stage.name}] done in {wall_time_s:.1f} s -> {final}")
        return final
    except BaseException:
        if proc is not None:
            _stop_stage(proc)
        if (tmp / LOG_NAME).exists():
            os.replace(tmp / LOG_NAME, stage_root / FAILED_LOG_NAME)
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ----------------------------------------------------------------------------------------------------
# the per-profile run lock and stale temp dirs
# ----------------------------------------------------------------------------------------------------


class ProfileLocked(PipelineError):
    """Another process holds ``artifacts/<profile>/.lock``; ``holder`` is its JSON (pid, cmd, started_utc)."""

    def __init__(self, lock_path: pathlib.Path, holder: Mapping[str, Any]):
        self.holder = dict(holder)
        super().__init__(f"{lock_path.parent} is locked by {describe_holder(holder)}; wait for it to finish "
                         f"or stop it (kill {holder.get('pid', '<pid>')})")


def describe_holder(holder: Mapping[str, Any]) -> str:
    """``pid 123 (`python -m gaphl.pipeline run --profile smoke`, since 2025-01-01T10:00:00+00:00)``, one line."""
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
    """``with profile_lock(artifacts / profile):`` holds the profile's run lock (see ``acquire_profile_lock``)."""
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


def stale_temp_dirs(pipeline: Pipeline, profile: str, artifacts: pathlib.Path) -> list[tuple[str, pathlib.Path, int]]:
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
    """Remove the ``stale_temp_dirs`` (one log line each); call with the profile lock held. Returns how many."""
    stale = stale_temp_dirs(pipeline, profile, artifacts)
    for stage_name, path, pid in stale:
        _remove(path)
        log(f"[{stage_name}] removed stale temp dir {path} (its runner, pid {pid}, is no longer running)")
    return len(stale)


# ----------------------------------------------------------------------------------------------------
# commands
# ----------------------------------------------------------------------------------------------------


def pick_profile(profile: str, log=print) -> str:
    """``auto`` -> ``paper`` if JAX's first device is a GPU else ``smoke`` (printing why); others as is."""
    if profile != "auto":
        return profile
    device = device_info()
    platform_name = device["platform"]
    chosen = "paper" if platform_name == "gpu" else "smoke"
    log(f"--profile auto: JAX's first device is {device['device_kind']!r}, platform {platform_name!r} "
        f"-> profile {chosen!r}"
        + ("" if chosen == "paper" else " (paper-scale training needs a GPU; use --profile paper to force)"))
    return chosen


def select_stages(pipeline: Pipeline, names: Sequence[str]) -> list[str]:
    """Resolve ``--stage`` values (full names or their ``NN`` number prefix) to stage names."""
    selected = []
    for name in names:
        matches = [s.name for s in pipeline.stages if s.name == name or s.name.split("_")[0] == name]
        if len(matches) != 1:
            raise PipelineError(f"--stage {name!r} matches {matches or 'no stage'}; stages: "
                                f"{[s.name for s in pipeline.stages]}")
        selected.append(matches[0])
    return selected


def _with_upstream(pipeline: Pipeline, names: Sequence[str]) -> set[str]:
    needed: set[str] = set()
    todo = list(names)
    while todo:
        name = todo.pop()
        if name not in needed:
            needed.add(name)
            todo += [up for up, _ in pipeline.stage(name).upstream]
    return needed


def cmd_run(pipeline: Pipeline, profile: str, artifacts: pathlib.Path, stages: Sequence[str] = (),
            force: bool = False, log=print, publish_results: bool = False) -> int:
    """Bring the selected stages (all by default) and their upstream up to date. Returns an exit code.

    Holds the profile's lock throughout (``ProfileLocked`` if another run or a clean holds it) and first
    removes the temp dirs that killed runners left behind.
    """
    if profile not in pipeline.profiles:
        raise PipelineError(f"unknown profile {profile!r}; {pipeline.path} defines {sorted(pipeline.profiles)}")
    selected = select_stages(pipeline, stages) if stages else [s.name for s in pipeline.stages]
    with profile_lock(artifacts / profile):
        sweep_stale_temp_dirs(pipeline, profile, artifacts, log=log)
        return _run_selected(pipeline, profile, artifacts, selected, force, log, publish_results)


def _run_selected(pipeline: Pipeline, profile: str, artifacts: pathlib.Path, selected: Sequence[str],
                  force: bool, log, publish_results: bool = False) -> int:
    needed = _with_upstream(pipeline, selected)
    forced = set(selected) if force else set()
    done: dict[str, StageState] = {}
    ran, hits = [], []
    for stage in pipeline.stages:
        if stage.name not in needed:
            continue
        state = _inspect_one(pipeline, stage, profile, artifacts, done, full_verify=True)
        if state.status == "not implemented":
            log(f"[{stage.name}] not implemented: {stage.script} does not exist yet. Stopping here "
                f"(cached so far: {hits or 'none'}, ran: {ran or 'none'}).")
            return 2
        if state.status == "broken" or state.key is None:
            log(f"[{stage.name}] cannot run: {state.reason}")
            return 1
        if state.status == "cached" and stage.name not in forced:
            if _latest(artifacts, profile, stage.name) != state.artifact.resolve():
                _point_latest(stage_dir(artifacts, profile, stage.name), state.key)
            log(f"[{stage.name}] cached {state.key} ({state.artifact})")
            hits.append(stage.name)
            done[stage.name] = state
            continue
        if state.status == "corrupt":
            log(f"[{stage.name}] cached artifact {state.artifact} is corrupt: {state.reason}; rebuilding")
        elif stage.name in forced:
            log(f"[{stage.name}] --force: rerunning")
        else:
            log(f"[{stage.name}] {state.status}: {state.reason}; running")
        mismatches = args_mismatches(pipeline, stage, profile)
        if mismatches:
            log(f"[{stage.name}] cannot run: the runner's flags do not match the script's Args:\n  "
                + "\n  ".join(mismatches))
            return 1
        upstream_dirs = {out: done[up].artifact / out for up, out in stage.upstream}
        try:
            artifact = run_stage(pipeline, state, profile, artifacts, upstream_dirs, log=log)
        except PipelineError as err:
            log(f"[{stage.name}] {err}")
            return 1
        except KeyboardInterrupt:
            log(f"[{stage.name}] interrupted; temp dir removed, previous good artifact kept")
            return 130
        ran.append(stage.name)
        done[stage.name] = dataclasses.replace(state, status="cached", artifact=artifact)
    log(f"pipeline ({profile}): ran {ran or 'none'}, cached {hits or 'none'}")
    published = _publish_all(pipeline, profile, done, log) if publish_results else []
    for line in summary_lines(pipeline, profile, artifacts, done, published, publish_results):
        log(line)
    return 0


def _publish_all(pipeline: Pipeline, profile: str, done: Mapping[str, StageState], log) -> list[pathlib.Path]:
    written = []
    for name, state in done.items():
        target = resolve_params(pipeline, state.stage, profile).get(PUBLISH_PARAM)
        if not target:
            continue
        files = publish(state.artifact, pipeline.root / target)
        log(f"[{name}] --publish: copied {len(files)} files to {target}")
        written += files
    return written


def _shown(path: pathlib.Path) -> str:
    """A path relative to the working dir when it is under it (shorter lines), else absolute."""
    try:
        return str(path.relative_to(pathlib.Path.cwd()))
    except ValueError:
        return str(path)


def summary_lines(pipeline: Pipeline, profile: str, artifacts: pathlib.Path, done: Mapping[str, StageState],
                  published: Sequence[pathlib.Path], publish_requested: bool) -> list[str]:
    """The closing summary: every stage's outputs (through its stable ``latest`` link), then the figures
    (``*.png``), videos (``*.mp4``), reports (``*.md``) in them, and what was published."""
    lines = ["results:"]
    figures, videos, reports = [], [], []
    for name, state in done.items():
        latest = stage_dir(artifacts, profile, name) / LATEST_NAME
        for out in state.stage.outs:
            lines.append(f"  {name}/{out}: {_shown(latest / out)}")
            out_dir = latest / out
            if out_dir.is_dir():
                figures += sorted(out_dir.rglob("*.png"))
                videos += sorted(out_dir.rglob("*.mp4"))
                reports += sorted(out_dir.rglob("*.md"))
    for title, paths in (("figures", figures), ("videos", videos), ("reports", reports)):
        if paths:
            lines.append(f"{title} ({len(paths)}):")
            lines += [f"  {_shown(p)}" for p in paths]
    if published:
        lines.append(f"published ({len(published)} files): " + ", ".join(sorted({_shown(p.parent) for p in published})))
    elif not publish_requested:
        lines.append("nothing published (add --publish, or make reproduce PUBLISH=1, to copy tables and figures "
                     "into results/<profile>/)")
    return lines


def cmd_status(pipeline: Pipeline, profile: str, artifacts: pathlib.Path, log=print) -> int:
    """Print one line per stage: cached / stale (what changed) / missing / corrupt / not implemented.

    Unless a run holds the profile's lock (then a ``locked by`` line names it), first removes the temp dirs
    that killed runners left behind (one line each).
    """
    holder = None
    if (artifacts / profile).is_dir():
        try:
            with profile_lock(artifacts / profile, wait_s=0.2):
                sweep_stale_temp_dirs(pipeline, profile, artifacts, log=log)
        except ProfileLocked as err:
            holder = err.holder
        except PermissionError:  # someone else's read-only artifacts: report without sweeping
            pass
    states = inspect_stages(pipeline, profile, artifacts, full_verify=False)
    width = max(len(name) for name in states)
    log(f"profile {profile} ({artifacts / profile})")
    if holder is not None:
        log(f"  locked by {describe_holder(holder)}")
    for name, state in states.items():
        detail = f"{state.key}" if state.status == "cached" else state.reason
        log(f"  {name:<{width}}  {state.status:<15}  {detail}")
        for problem in args_mismatches(pipeline, state.stage, profile):
            log(f"  {'':<{width}}  {'! args':<15}  {problem}")
    return 0


def cmd_clean(pipeline: Pipeline, profile: str, artifacts: pathlib.Path, remove_all: bool, log=print) -> int:
    """Remove temp dirs and every artifact that ``latest`` does not point to (``--all``: everything).

    Holds the profile's lock (``ProfileLocked`` while a run holds it, so a running stage's temp dir is
    never removed).
    """
    profile_dir = artifacts / profile
    if not profile_dir.is_dir():
        log(f"clean ({profile}): nothing to remove ({profile_dir} does not exist)")
        return 0
    with profile_lock(profile_dir):
        if remove_all:
            for child in sorted(profile_dir.iterdir()):
                if child.name == LOCK_NAME:
                    continue
                if child.is_dir() and not child.is_symlink():
                    _remove(child)
                else:
                    child.unlink()
            log(f"removed {profile_dir}")
            return 0
        return _clean_superseded(pipeline, profile, artifacts, log)


def _clean_superseded(pipeline: Pipeline, profile: str, artifacts: pathlib.Path, log) -> int:
    removed = 0
    for stage in pipeline.stages:
        root = stage_dir(artifacts, profile, stage.name)
        if not root.is_dir():
            continue
        latest = _latest(artifacts, profile, stage.name)
        for child in root.iterdir():
            if child.name == LATEST_NAME or (latest is not None and child.resolve() == latest):
                continue
            if child.is_dir():
                shutil.rmtree(child, ignore_errors=True)
                removed += 1
    log(f"clean ({profile}): removed {removed} artifact/temp dirs not pointed to by 'latest'")
    return 0


def _sigterm_as_interrupt(signum, frame) -> None:
    """SIGTERM (``timeout``, a batch scheduler) and SIGHUP (the terminal closed) clean up like Ctrl-C: the
    stage's process group is stopped, the temp dir removed, exit 130."""
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: Sequence[str] | None = None) -> int:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--profile", default="auto", help=f"one of auto, {', '.join(PROFILES)} (default auto: "
                        "paper if JAX sees a GPU, else smoke)")
    common.add_argument("--file", default="pipeline.yaml", help="pipeline file (its dir is the repo root)")
    common.add_argument("--artifacts-dir", default=None, help="default: <root>/artifacts")
    parser = argparse.ArgumentParser(prog="python -m gaphl.pipeline", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    helps = {"run": "bring stages up to date (cached ones are skipped)", "status": "cached / stale / missing "
             "per stage", "clean": "remove temp dirs and artifacts that 'latest' does not point to"}
    for name, help_text in helps.items():
        p = sub.add_parser(name, parents=[common], help=help_text)
        if name == "run":
            p.add_argument("--stage", action="append", default=[], help="stage name or NN (repeatable)")
            p.add_argument("--force", action="store_true", help="rerun the selected stages even if cached")
            p.add_argument("--publish", action="store_true", help="copy each stage's tables and figures into its "
                           "publish_dir (pipeline.yaml; results/<profile>/); without it nothing under version "
                           "control is written")
        if name == "clean":
            p.add_argument("--all", action="store_true", help="remove all artifacts of the profile")
    args = parser.parse_args(argv)
    try:
        pipeline = load_pipeline(args.file)
        artifacts = pathlib.Path(args.artifacts_dir) if args.artifacts_dir else pipeline.root / "artifacts"
        profile = pick_profile(args.profile)
        if profile not in pipeline.profiles:
            raise PipelineError(f"unknown profile {profile!r}; {pipeline.path} defines {sorted(pipeline.profiles)}")
        if args.command == "run":
            signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
            # The stage runs in its own session, so a closing terminal's SIGHUP reaches only the runner, which
            # then stops it; under `nohup` (SIGHUP ignored) both keep running, as before.
            if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:
                signal.signal(signal.SIGHUP, _sigterm_as_interrupt)
            # A process started in the background of a non-interactive shell (`(make reproduce &)`, measured)
            # inherits SIGINT as *ignored*, and Python then installs no KeyboardInterrupt handler: kill -INT would
            # be lost and the stage would finish. Ask for it explicitly (the stages we launch then get the default
            # disposition back at exec).
            signal.signal(signal.SIGINT, signal.default_int_handler)
            return cmd_run(pipeline, profile, artifacts, args.stage, args.force, publish_results=args.publish)
        if args.command == "status":
            return cmd_status(pipeline, profile, artifacts)
        return cmd_clean(pipeline, profile, artifacts, args.all)
    except ProfileLocked as err:
        print(f"error: {err}", file=sys.stderr)
        return LOCKED_EXIT_CODE
    except PipelineError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
