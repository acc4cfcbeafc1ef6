"""Cache keys, artifact layout (``<stage>/<key>/``, ``latest``), manifests, verification
and a stage's status."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import os
import pathlib
import platform
import shutil
from collections.abc import Mapping
from typing import Any

from gaphl.core.cli import to_jsonable
from gaphl.runner.config import (
    _CACHE,
    LATEST_NAME,
    MANIFEST_NAME,
    MAX_CHANGES_SHOWN,
    VERSIONED_PACKAGES,
    Pipeline,
    PipelineError,
    Stage,
    resolve_params,
    stage_inputs,
)
from gaphl.runner.hashing import _walk_files, dep_hash, import_closure, is_package_dep, sha256_file

# RUN_INFO_DIR: <artifact>/run_info/ (timings, host, TensorBoard), never hashed;
# PUBLISH_LIST: <artifact>/publish.json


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
