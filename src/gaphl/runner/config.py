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
                raise fail(f"stage {name!r}: unknown key {key!r} (allowed: {', '.join(STAGE_KEYS)})", *at,
                           key)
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
            raise fail(f"stage {name!r}: two upstream outputs share a name {up_outs}; "
                       "--<out>-dir would clash",
                       *at, "deps")
        script = _script_of(cmd)
        if script is not None and script not in lists["deps"]:
            raise fail(f"stage {name!r}: its script {script!r} must be listed in its deps", *at, "deps")
        raw_stages[name] = Stage(name=name, cmd=cmd, deps=lists["deps"], params=lists["params"],
                                 outs=lists["outs"], upstream=tuple(upstream), script=script,
                                 line=lines.get(at, 0), desc=str(spec.get("desc") or ""),
                                 resumable=bool(spec.get("resumable", False)))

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
            raise fail("'auto' is reserved (it picks paper or smoke from the JAX platform)", "profiles",
                       profile)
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
        raise PipelineError(f"unknown profile {profile!r}; {pipeline.path} defines "
                            f"{sorted(pipeline.profiles)}")
    overrides = pipeline.profiles[profile]
    resolved: dict[str, Any] = {}
    for ref in stage.params:
        group, _, leaf = ref.partition(".")
        for leaf_name in [leaf] if leaf else list(pipeline.params[group]):
            resolved[leaf_name] = overrides.get(f"{group}.{leaf_name}", pipeline.params[group][leaf_name])
    return resolved


