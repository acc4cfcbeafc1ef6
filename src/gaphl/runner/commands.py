"""``run``, ``status``, ``clean`` and the command line (``python -m gaphl.pipeline``)."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shlex
import shutil
import signal
import sys
from collections.abc import Mapping, Sequence

from gaphl.core.cli import params_to_argv

# RUN_INFO_DIR: <artifact>/run_info/ (timings, host, TensorBoard), never hashed;
# PUBLISH_LIST: <artifact>/publish.json
from gaphl.core.stage_io import publish
from gaphl.runner.cache import (
    StageState,
    _inspect_one,
    _latest,
    _point_latest,
    _remove,
    inspect_stages,
    stage_dir,
)
from gaphl.runner.config import (
    LATEST_NAME,
    LOCK_NAME,
    LOCKED_EXIT_CODE,
    PROFILES,
    PUBLISH_PARAM,
    STOPPED_EXIT_CODE,
    Pipeline,
    PipelineError,
    StageStopped,
    load_pipeline,
    resolve_params,
    stage_inputs,
)
from gaphl.runner.execute import RESUME_PREFIX, args_mismatches, device_info, run_stage
from gaphl.runner.lock import ProfileLocked, describe_holder, profile_lock, sweep_stale_temp_dirs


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
            force: bool = False, log=print, publish_results: bool = False, max_minutes: float = 0.0) -> int:
    """Bring the selected stages (all by default) and their upstream up to date. Returns an exit code.

    Holds the profile's lock throughout (``ProfileLocked`` if another run or a clean holds it) and first
    removes the temp dirs that killed runners left behind. ``max_minutes`` > 0 is passed to resumable stages
    (pipeline.yaml ``resumable: true``): one that stops at a checkpoint ends the run with exit 75, and the
    same command again continues it (a time-limited GPU machine runs a long stage as a chain of such calls).
    """
    if profile not in pipeline.profiles:
        raise PipelineError(f"unknown profile {profile!r}; {pipeline.path} defines "
                            f"{sorted(pipeline.profiles)}")
    selected = select_stages(pipeline, stages) if stages else [s.name for s in pipeline.stages]
    with profile_lock(artifacts / profile):
        sweep_stale_temp_dirs(pipeline, profile, artifacts, log=log)
        return _run_selected(pipeline, profile, artifacts, selected, force, log, publish_results, max_minutes)


def _run_selected(pipeline: Pipeline, profile: str, artifacts: pathlib.Path, selected: Sequence[str],
                  force: bool, log, publish_results: bool = False, max_minutes: float = 0.0) -> int:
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
        if stage.desc:
            log(f"[{stage.name}] {stage.desc}")
        mismatches = args_mismatches(pipeline, stage, profile)
        if mismatches:
            log(f"[{stage.name}] cannot run: the runner's flags do not match the script's Args:\n  "
                + "\n  ".join(mismatches))
            return 1
        upstream_dirs = {out: done[up].artifact / out for up, out in stage.upstream}
        try:
            artifact = run_stage(pipeline, state, profile, artifacts, upstream_dirs, log=log,
                                 max_minutes=max_minutes)
        except StageStopped as err:
            log(f"[{stage.name}] {err}")
            log(f"pipeline ({profile}): stopped at {stage.name} (ran {ran or 'none'}, cached "
                f"{hits or 'none'})")
            return STOPPED_EXIT_CODE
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
        lines.append(f"published ({len(published)} files): "
                     + ", ".join(sorted({_shown(p.parent) for p in published})))
    elif not publish_requested:
        lines.append("nothing published (add --publish, or make reproduce PUBLISH=1, to copy tables "
                     "and figures into results/<profile>/)")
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


def cmd_args(pipeline: Pipeline, profile: str, stage: str, log=print) -> int:
    """One line: the stage's parameter flags under ``profile``, shell-quoted (no --out-dir, no upstream dirs),
    e.g. ``python stages/03_train_unet.py --out-dir D --dataset-dir X
    $(python -m gaphl.pipeline args --profile paper --stage 03)``."""
    (name,) = select_stages(pipeline, [stage])
    params = stage_inputs(resolve_params(pipeline, pipeline.stage(name), profile))
    log(shlex.join(params_to_argv(params)))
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
            if child.name.startswith(RESUME_PREFIX):  # a stopped run's checkpoint: the next run continues it
                log(f"[{stage.name}] kept {child.name} (a stopped run's checkpoint; `clean "
                    "--all` removes it)")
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
    common.add_argument("--profile", default="auto",
                        help=f"one of auto, {', '.join(PROFILES)} (default auto: "
                        "paper if JAX sees a GPU, else smoke)")
    common.add_argument("--file", default="pipeline.yaml", help="pipeline file (its dir is the repo root)")
    common.add_argument("--artifacts-dir", default=None, help="default: <root>/artifacts")
    parser = argparse.ArgumentParser(prog="python -m gaphl.pipeline",
                                     description="The cached stage runner (DVC-like): run, status, "
                                                 "clean; profiles "
                                     f"{', '.join(PROFILES)} and auto (pipeline.yaml).")
    sub = parser.add_subparsers(dest="command", required=True)
    helps = {"run": "bring stages up to date (cached ones are skipped)", "status": "cached / stale / missing "
             "per stage", "clean": "remove temp dirs and artifacts that 'latest' does not point to",
             "args": "print the flags the runner passes one stage under the profile (to run its script by "
             "hand)"}
    for name, help_text in helps.items():
        p = sub.add_parser(name, parents=[common], help=help_text)
        if name == "run":
            p.add_argument("--stage", action="append", default=[], help="stage name or NN (repeatable)")
            p.add_argument("--force", action="store_true", help="rerun the selected stages even if cached")
            p.add_argument("--max-minutes", type=float, default=0.0,
                           help="stop a resumable stage (stage 01) at a "
                           "checkpoint after this many minutes: exit 75, and the same command continues it")
            p.add_argument("--publish", action="store_true",
                           help="copy each stage's tables and figures into its "
                           "publish_dir (pipeline.yaml; results/<profile>/); without it nothing "
                           "under version control is written")
        if name == "clean":
            p.add_argument("--all", action="store_true", help="remove all artifacts of the profile")
        if name == "args":
            p.add_argument("--stage", required=True, help="stage name or NN")
    args = parser.parse_args(argv)
    try:
        pipeline = load_pipeline(args.file)
        artifacts = pathlib.Path(args.artifacts_dir) if args.artifacts_dir else pipeline.root / "artifacts"
        profile = pick_profile(args.profile)
        if profile not in pipeline.profiles:
            raise PipelineError(f"unknown profile {profile!r}; {pipeline.path} defines "
                                f"{sorted(pipeline.profiles)}")
        if args.command == "run":
            signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
            # The stage runs in its own session, so a closing terminal's SIGHUP reaches only the runner, which
            # then stops it; under `nohup` (SIGHUP ignored) both keep running, as before.
            if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:
                signal.signal(signal.SIGHUP, _sigterm_as_interrupt)
            # A process started in the background of a non-interactive shell (`(make reproduce &)`, measured)
            # inherits SIGINT as *ignored*, and Python then installs no KeyboardInterrupt handler: kill -INT
            # would be lost and the stage would finish. Ask for it explicitly (the stages we launch then get
            # the default disposition back at exec).
            signal.signal(signal.SIGINT, signal.default_int_handler)
            return cmd_run(pipeline, profile, artifacts, args.stage, args.force, publish_results=args.publish,
                           max_minutes=args.max_minutes)
        if args.command == "args":
            return cmd_args(pipeline, profile, args.stage)
        if args.command == "status":
            return cmd_status(pipeline, profile, artifacts)
        return cmd_clean(pipeline, profile, artifacts, args.all)
    except ProfileLocked as err:
        print(f"error: {err}", file=sys.stderr)
        return LOCKED_EXIT_CODE
    except PipelineError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
