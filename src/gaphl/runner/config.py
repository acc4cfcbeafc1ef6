"""pipeline.yaml: its constants, parsing and validation, and the resolution of a stage's params."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import shlex
from collections.abc import Mapping
from typing import Any

import yaml

# RUN_INFO_DIR: <artifact>/run_info/ (timings, host, TensorBoard), never hashed;
# PUBLISH_LIST: <artifact>/publish.json
from gaphl.core.stage_io import PUBLISH_LIST, RUN_INFO_DIR

PROFILES = ("smoke", "cpu", "gpu", "paper", "walk")
TOP_LEVEL_KEYS = ("params", "stages", "profiles")
STAGE_KEYS = ("cmd", "deps", "params", "outs", "desc", "resumable")
VERSIONED_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax")
MANIFEST_NAME = "manifest.json"
PARAMS_NAME = "params.json"
LOG_NAME = "stage.log"
PUBLISH_PARAM = "publish_dir"  # a stage param the runner keeps for itself (run --publish), not a stage input
LATEST_NAME = "latest"
FAILED_LOG_NAME = "failed.log"  # stage.log of the last failed run, next to the artifacts
MAX_CHANGES_SHOWN = 6  # a stale stage's reason names at most this many changed key parts ("and N more")
LOCK_NAME = ".lock"  # artifacts/<profile>/.lock: the run lock (fcntl.flock) and its holder's pid, cmd, start
LOCK_WAIT_S = 1.0  # a command retries this long before refusing (status holds the lock for a moment)
LOCKED_EXIT_CODE = 3  # run / clean refused: another process holds the profile's lock
STOP_GRACE_S = 10.0  # after SIGINT to a stage's process group, SIGKILL follows this much later
_TEMP_DIR_RE = re.compile(r"^\.(?:tmp|trash)-.+-(\d+)$")  # .tmp-<key>-<pid>, .trash-<name>-<pid>
_CACHE: dict[str, Any] = {}  # per-process: library versions, device info


class PipelineError(Exception):
    """A problem with pipeline.yaml, an artifact or a stage run; the message names it and the fix."""


STOPPED_EXIT_CODE = 75
"""EX_TEMPFAIL: a resumable stage stopped at a checkpoint (its ``--max-minutes``); the runner keeps the
checkpoint, caches nothing and exits with this code; the same command again continues the stage."""


class StageStopped(PipelineError):
    """A resumable stage exited with STOPPED_EXIT_CODE: not a failure, the run continues on the next call."""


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
    desc: str = ""
    resumable: bool = False
    """The stage takes ``--checkpoint-dir DIR --resume`` (and ``--max-minutes``) and exits 75 when it stops at
    a checkpoint: the runner gives it a checkpoint dir kept per cache key across calls (``.resume-<key>``)."""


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
        raise PipelineError(f"no stage named {name!r} in {self.path}; stages: "
                            f"{[s.name for s in self.stages]}")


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


@dataclasses.dataclass(frozen=True)
class _Locator:
    """Builds the ``PipelineError`` of a problem at a key path of one pipeline file,
    ``<path>:<line>: message``, with the line of the longest prefix of the key path the file has (none if
    no prefix is there)."""

    path: pathlib.Path
    lines: Mapping[tuple[str, ...], int]

    def fail(self, message: str, *key_path: str) -> PipelineError:
        line = None
        for n in range(len(key_path), 0, -1):
            if tuple(key_path[:n]) in self.lines:
                line = self.lines[tuple(key_path[:n])]
                break
        where = f"{self.path}:{line}" if line is not None else str(self.path)
        return PipelineError(f"{where}: {message}")


def _read_pipeline_yaml(path: pathlib.Path) -> tuple[Any, _Locator]:
    """The parsed YAML of the pipeline file and the locator of its keys' lines."""
    if not path.is_file():
        raise PipelineError(f"{path}: pipeline file not found (run from the repo root or pass --file)")
    text = path.read_text()
    try:
        node = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise PipelineError(f"{path}: not valid YAML: {err}") from err
    return data, _Locator(path, _key_lines(node) if node is not None else {})


def _check_top_level(data: Any, where: _Locator) -> None:
    if not isinstance(data, dict):
        raise where.fail("top level must be a mapping with keys params, stages, profiles")
    for key in data:
        if key not in TOP_LEVEL_KEYS:
            raise where.fail(f"unknown top-level key {key!r} (allowed: {', '.join(TOP_LEVEL_KEYS)})",
                             str(key))


def _parse_params(params_raw: Any, where: _Locator) -> dict[str, dict[str, Any]]:
    """``params``: groups of flat ``{leaf: value}`` mappings."""
    if not isinstance(params_raw, dict):
        raise where.fail("'params' must map group names to {leaf: value} mappings", "params")
    for group, leaves in params_raw.items():
        if not isinstance(leaves, dict | type(None)):
            raise where.fail(f"params group {group!r} must be a mapping of leaf names to values", "params",
                             group)
        for leaf, value in (leaves or {}).items():
            if isinstance(value, dict):
                raise where.fail(f"param {group}.{leaf}: nested mappings are not supported", "params", group,
                                 leaf)
    return {str(g): dict(leaves or {}) for g, leaves in params_raw.items()}


def _stage_fields(name: str, spec: Any, where: _Locator) -> tuple[str, dict[str, tuple[str, ...]]]:
    """A stage's ``cmd`` and its ``deps``/``params``/``outs`` lists, after checking its keys, their types and
    that every output is a plain, unreserved name."""
    at = ("stages", name)
    if not isinstance(spec, dict):
        raise where.fail(f"stage {name!r} must be a mapping with cmd, deps, params, outs", *at)
    for key in spec:
        if key not in STAGE_KEYS:
            raise where.fail(f"stage {name!r}: unknown key {key!r} (allowed: {', '.join(STAGE_KEYS)})", *at,
                             key)
    cmd = spec.get("cmd")
    if not isinstance(cmd, str) or not cmd.strip():
        raise where.fail(f"stage {name!r}: 'cmd' must be a non-empty string", *at, "cmd")
    lists = {}
    for key in ("deps", "params", "outs"):
        value = spec.get(key) or []
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise where.fail(f"stage {name!r}: {key!r} must be a list of strings", *at, key)
        lists[key] = tuple(value)
    if not lists["outs"]:
        raise where.fail(f"stage {name!r}: declares no 'outs'", *at)
    for i, out in enumerate(lists["outs"]):
        if "/" in out or out in (MANIFEST_NAME, PARAMS_NAME, LOG_NAME, RUN_INFO_DIR, PUBLISH_LIST) \
                or out.startswith("."):
            raise where.fail(f"stage {name!r}: output name {out!r} must be a plain name, not a path or "
                             f"a reserved file", *at, "outs", str(i))
    return cmd, lists


def _check_stage_params(name: str, refs: tuple[str, ...], params: Mapping[str, Mapping[str, Any]],
                        where: _Locator) -> None:
    """Every ``group`` or ``group.leaf`` a stage names exists, and no leaf name comes from two groups."""
    at = ("stages", name)
    seen_leaves: dict[str, str] = {}
    for i, ref in enumerate(refs):
        group, _, leaf = ref.partition(".")
        if group not in params:
            raise where.fail(f"stage {name!r}: param {ref!r} names unknown group {group!r} "
                             f"(groups under params: {sorted(params)})", *at, "params", str(i))
        leaves = [leaf] if leaf else list(params[group])
        if leaf and leaf not in params[group]:
            raise where.fail(f"stage {name!r}: unknown param {ref!r} (params.{group} has "
                             f"{sorted(params[group])})", *at, "params", str(i))
        for leaf_name in leaves:
            if leaf_name in seen_leaves and seen_leaves[leaf_name] != group:
                raise where.fail(f"stage {name!r}: leaf name {leaf_name!r} comes from both "
                                 f"{seen_leaves[leaf_name]!r} and {group!r}; argv would be ambiguous",
                                 *at, "params", str(i))
            seen_leaves[leaf_name] = group


def _stage_upstream(name: str, deps: tuple[str, ...], stages_raw: Mapping[Any, Any], stage_names: list[str],
                    where: _Locator) -> tuple[tuple[str, str], ...]:
    """The ``(stage, out)`` pairs among a stage's deps (each a declared output of another stage, with distinct
    out names); every other dep must be a path inside the repo."""
    at = ("stages", name)
    upstream = []
    for i, dep in enumerate(deps):
        head, _, out = dep.partition("/")
        if head in stage_names:
            up_spec = stages_raw[head] if isinstance(stages_raw[head], dict) else {}
            if not out or out not in (up_spec.get("outs") or []):
                raise where.fail(f"stage {name!r}: dep {dep!r} names an output that stage {head!r} does not "
                                 f"declare (its outs: {up_spec.get('outs') or []})", *at, "deps", str(i))
            if head == name:
                raise where.fail(f"stage {name!r} depends on its own output {dep!r}", *at, "deps", str(i))
            upstream.append((head, out))
        elif pathlib.PurePosixPath(dep).is_absolute() or ".." in pathlib.PurePosixPath(dep).parts:
            raise where.fail(f"stage {name!r}: dep {dep!r} must be a path inside the repo", *at, "deps",
                             str(i))
    up_outs = [out for _, out in upstream]
    if len(set(up_outs)) != len(up_outs):
        raise where.fail(f"stage {name!r}: two upstream outputs share a name {up_outs}; "
                         "--<out>-dir would clash",
                         *at, "deps")
    return tuple(upstream)


def _parse_stage(name: str, spec: Any, stages_raw: Mapping[Any, Any], stage_names: list[str],
                 params: Mapping[str, Mapping[str, Any]], where: _Locator) -> Stage:
    """One validated stage of ``stages`` (``stage_names``: all of them as strings; its upstream stages need
    not be parsed yet)."""
    cmd, lists = _stage_fields(name, spec, where)
    _check_stage_params(name, lists["params"], params, where)
    upstream = _stage_upstream(name, lists["deps"], stages_raw, stage_names, where)
    script = _script_of(cmd)
    if script is not None and script not in lists["deps"]:
        raise where.fail(f"stage {name!r}: its script {script!r} must be listed in its deps", "stages", name,
                         "deps")
    return Stage(name=name, cmd=cmd, deps=lists["deps"], params=lists["params"], outs=lists["outs"],
                 upstream=upstream, script=script, line=where.lines.get(("stages", name), 0),
                 desc=str(spec.get("desc") or ""), resumable=bool(spec.get("resumable", False)))


def _topological_order(stages: Mapping[str, Stage], where: _Locator) -> list[Stage]:
    """The stages upstream first, stable in declaration order; a cycle is reported by its path."""
    ordered: list[Stage] = []
    state: dict[str, str] = {}

    def visit(name: str, trail: list[str]) -> None:
        if state.get(name) == "done":
            return
        if state.get(name) == "visiting":
            cycle = trail[trail.index(name):] + [name]
            raise where.fail(f"dependency cycle (x -> y: x needs y's output): {' -> '.join(cycle)}",
                             "stages", name)
        state[name] = "visiting"
        for up, _ in stages[name].upstream:
            visit(up, [*trail, name])
        state[name] = "done"
        ordered.append(stages[name])

    for name in stages:
        visit(name, [])
    return ordered


def _parse_profiles(profiles_raw: Any, params: Mapping[str, Mapping[str, Any]],
                    where: _Locator) -> dict[str, dict[str, Any]]:
    """``profiles``: per profile, ``{group.leaf: value}`` overrides of declared params of a matching type."""
    if not isinstance(profiles_raw, dict):
        raise where.fail("'profiles' must map profile names to {group.leaf: value} overrides", "profiles")
    profiles: dict[str, dict[str, Any]] = {}
    for profile, overrides in profiles_raw.items():
        profile = str(profile)
        if profile == "auto":
            raise where.fail("'auto' is reserved (it picks paper or smoke from the JAX platform)", "profiles",
                             profile)
        if not isinstance(overrides, dict | type(None)):
            raise where.fail(f"profile {profile!r} must be a mapping of dotted keys to values", "profiles",
                             profile)
        for key, value in (overrides or {}).items():
            group, _, leaf = str(key).partition(".")
            if group not in params or leaf not in params[group]:
                raise where.fail(f"profile {profile!r}: unknown param {key!r} (declare it under "
                                 f"params.{group} first)", "profiles", profile, str(key))
            default = params[group][leaf]
            if not _same_kind(default, value):
                raise where.fail(f"profile {profile!r}: {key} = {value!r} ({type(value).__name__}) does not "
                                 f"match the type of params.{key} = {default!r} ({type(default).__name__})",
                                 "profiles", profile, str(key))
        profiles[profile] = dict(overrides or {})
    return profiles


def load_pipeline(path: str | os.PathLike) -> Pipeline:
    """Parse and validate pipeline.yaml; raise ``PipelineError`` naming the problem, key and line."""
    path = pathlib.Path(path).resolve()
    data, where = _read_pipeline_yaml(path)
    _check_top_level(data, where)
    params = _parse_params(data.get("params") or {}, where)
    stages_raw = data.get("stages") or {}
    if not isinstance(stages_raw, dict) or not stages_raw:
        raise where.fail("'stages' must be a non-empty mapping of stage names", "stages")
    stage_names = [str(s) for s in stages_raw]
    stages: dict[str, Stage] = {}
    for name, spec in stages_raw.items():
        stages[str(name)] = _parse_stage(str(name), spec, stages_raw, stage_names, params, where)
    ordered = _topological_order(stages, where)
    profiles = _parse_profiles(data.get("profiles") or {}, params, where)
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
        raise PipelineError(f"unknown profile {profile!r}; {pipeline.path} defines "
                            f"{sorted(pipeline.profiles)}")
    overrides = pipeline.profiles[profile]
    resolved: dict[str, Any] = {}
    for ref in stage.params:
        group, _, leaf = ref.partition(".")
        for leaf_name in [leaf] if leaf else list(pipeline.params[group]):
            resolved[leaf_name] = overrides.get(f"{group}.{leaf_name}", pipeline.params[group][leaf_name])
    return resolved


