"""Stage 04: success ratios in MJX (paper Sec. IV-C/D/E), with the full perception loop.

Inputs:  ``--policies-dir`` (stage 01: one policy folder per method), ``--unet-dir`` (stage 03: U-Net
         folders), ``--curves-dir`` (stage 01: per-method ``metrics.jsonl``).
Outputs (under ``--out-dir``):
  ``eval/success.json``         every cell: scenario x method x perception mode -> n, successes, ratio, 95 %
                                Wilson interval, failure reasons, mean distance
  ``eval/success.md``           the table, with provenance
  ``eval/success_<mode>.png``   bar charts like the paper's success-ratio figure
  ``eval/gait_trace.png/.json`` commanded vx and post-processed gait frequency over flat -> stairs up ->
                                turn -> stairs down (the paper's "adaptive gait" figure) and its raw series
  ``eval/videos/``              MP4 + contact sheet of the first success / failure per (scenario, method)
  ``eval/terrain_level.png``    terrain level during training for every method (the paper's Fig. 5)
  ``config.json``, ``metrics.json``

Protocol (``gaphl.evaluation.protocol``): each rollout spawns at a random offset before a scripted course with
a fixed command, nominal physics (no randomization, no pushes), and is judged by ``protocol.judge_rollouts``
(the env batch, rollouts, judging per cell, videos, gait trace: ``gaphl.evaluation.rollout``): success =
travelled ``distance_m`` along the command without a fall, an env termination (torso/head/arm contact), a
thigh/shin contact with the terrain (a knee hitting a step), a joint-limit or sustained torque-limit
violation. Policies are the deployable students (``Policy.student``) in two perception modes:

* ``height_noisy``: the training distribution, the env's noisy ground-truth height map;
* ``unet``: the deployed loop, all inside the env (either backend): under-base depth camera
  (``gaphl.perception.camera.capture``, legs occlude) -> raw height map with holes -> U-Net height head ->
  policy. This goes beyond the paper's sim results.

The depth camera of the ``unet`` mode is the one stage 02 collected the U-Net's data with, read from the U-Net
folder (``gaphl.perception.unet.unet_camera``); there is no camera flag to disagree with it. Timings go to
``run_info/`` (unhashed); ``eval/success.json`` holds settings but no paths, so a rebuild on the same inputs
is byte-identical. ``publish.json`` lists the table and figures for the runner's ``--publish``
(``eval.publish_dir``); ``--publish-dir`` copies them when the stage is run by hand.
"""

from __future__ import annotations

# isort: off
import gaphl.core.quiet_mjx  # noqa: F401  (first: drops mujoco.mjx's "Failed to import warp" lines)
# isort: on

import dataclasses
import time
from pathlib import Path
from typing import Literal

import jax
import numpy as np

from gaphl.core import stage_io as sio
from gaphl.core.cli import to_jsonable
from gaphl.evaluation import protocol
from gaphl.evaluation import rollout as er
from gaphl.perception import camera, unet
from gaphl.rl import checkpoint
from gaphl.sim import env as env_lib

MODES = ("height_noisy", "unet")
SCENARIO_NAMES = tuple(s.name for s in protocol.NAMED_SCENARIOS)


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    policies_dir: Path | None = None
    """Stage 01's policies/ folder (one subfolder per method; the runner passes it)."""
    unet_dir: Path | None = None
    """Stage 03's unet/ folder (one subfolder per variant; the runner passes it)."""
    curves_dir: Path | None = None
    """Stage 01's curves/ folder (per-method metrics.jsonl) for the terrain-level figure; None: skip it."""
    seed: int = 0
    """RNG seed for start offsets and sensor noise."""
    backend: Literal["mjx", "native"] = "mjx"
    """Physics (gaphl.sim.physics): mjx or native (mujoco.batch on the CPU; same MDP, agree to float32)."""
    num_rollouts: int = 256
    """Rollouts per (scenario, method, mode) cell (paper profile: >= 256)."""
    scenarios: tuple[str, ...] = SCENARIO_NAMES
    """Scenario names from gaphl.evaluation.protocol (FLAT_, PAPER_ and EXTRA_SCENARIOS), or ladder cells
    ``stairs<H cm>_<forward|backward>_<v>`` / ``gap<W cm>_forward_<v>`` (protocol.scenario_named)."""
    actors: tuple[str, ...] = ("student",)
    """Acting paths to judge: student (the deployable policy) and/or teacher (privileged; its cells are
    labelled <method>_teacher and use the ground-truth height map, so modes do not apply to it)."""
    modes: tuple[str, ...] = MODES
    """Perception modes: height_noisy (training distribution) and/or unet (depth -> U-Net -> policy)."""
    unet_variant: str = "ours"  # the U-Net folder under --unet-dir that the unet mode uses
    max_duration_s: float = 0.0
    """Cap on every scenario's duration (0: the scenario's own; smoke profile shortens it)."""
    distance_scale: float = 1.0
    """Scale on every scenario's success distance (smoke profile shortens it with the duration)."""
    stair_steps: int = 6
    """Risers per flight of the stair courses."""
    joint_limit_timeconst_s: float = 0.0
    """Hard-stop solref time constant (s) of every env (EnvConfig.joint_limit_timeconst_s); 0: the policy's"""
    heading_hold_per_s: float = 0.0  # > 0: the yaw rate steers to the spawn heading (er.held_heading; 0.5)
    trace: bool = True
    """Record the gait-adaptation trace (flat -> stairs up -> turn -> stairs down) of the first method."""
    trace_duration_s: float = 24.0
    """Length of the gait trace."""
    videos: bool = True
    """Render the first success and the first failure of every (scenario, method) cell (students: the first of
    --modes; teachers: height_gt) to eval/videos/<scenario>__<method>__<mode>__{success,failure}.mp4 and a
    .png contact sheet; skipped with one line when no headless GL backend works
    (gaphl.evaluation.video.pick_backend)."""
    video_every: int = 2
    """Render every n-th control step (2 = 25 fps video, half the render time)."""
    video_max_cells: int = 0
    """Render videos for at most this many (scenario, method) cells (0: all; the smoke profile: one)."""
    publish_dir: Path | None = None
    """Copy success.md and the figures here after success (e.g. results/paper); None: don't."""


def main(args: Args) -> None:
    t_start = time.time()
    for flag, values, allowed in (("modes", args.modes, MODES),
                                  ("actors", args.actors, ("student", "teacher"))):
        bad = [v for v in values if v not in allowed]
        sio.require(not bad, f"unknown --{flag} {bad} (choose from {list(allowed)})",
                    fix=f"pass --{flag} {' '.join(allowed)}")
    scenarios = [protocol.scenario_named(s) for s in args.scenarios]
    bad = [name for name, s in zip(args.scenarios, scenarios, strict=True) if s is None]
    sio.require(not bad, f"unknown --scenarios {bad} (choose from {list(SCENARIO_NAMES)}, or a ladder cell "
                "such as stairs10_forward_0.5 or gap30_forward_0.5)", fix="pass --scenarios flat_forward_0.5")
    out = sio.fresh_output_dir(args.out_dir / "eval")

    # ---- inputs
    run_cmd = sio.rerun_command("04_eval_sim")
    sio.require(args.policies_dir is not None, "pass --policies-dir (stage 01's policies/)", fix=run_cmd)
    sio.require(args.policies_dir.is_dir(), "policies folder missing (build it with stage 01)",
                args.policies_dir, sio.rerun_command("01_train_teacher_student", args.policies_dir))
    methods = sorted(p.name for p in args.policies_dir.iterdir() if (p / "policy.json").is_file())
    sio.require(bool(methods), "no policy folder (<method>/policy.json) in", args.policies_dir,
                sio.rerun_command("01_train_teacher_student", args.policies_dir, force=True))
    policies = {m: sio.load_input(checkpoint.load_policy, args.policies_dir / m, "01_train_teacher_student")
                for m in methods}
    unet_apply, unet_params, cam_cfg = None, None, camera.CameraConfig()  # without the unet mode
    if "unet" in args.modes:
        sio.require(args.unet_dir is not None, "the unet mode needs --unet-dir (stage 03 unet/)", fix=run_cmd)
        unet_path = args.unet_dir / args.unet_variant
        unet_apply, unet_params, _ = sio.load_input(unet.load_unet, unet_path, "03_train_unet")
        cam_cfg = camera.CameraConfig(**(unet.unet_camera(unet_path) or {}))  # the camera of the U-Net's data

    # ---- one batch of N = scenarios x rollouts envs per (method, mode)
    ctrl_dt = env_lib.default_config().ctrl_dt_s
    batch = er.scenario_batch(scenarios, args.num_rollouts, args.stair_steps,
                              np.random.default_rng(args.seed), args.max_duration_s, ctrl_dt)
    print(f"[eval] {len(methods)} methods x {len(args.modes)} modes x {len(scenarios)} scenarios x "
          f"{args.num_rollouts} rollouts, {batch.num_steps} control steps each", flush=True)

    # ---- every (method, actor, mode): one jitted rollout of the whole batch, judged cell by cell
    runs = [(m, a, mode) for m in methods for a in args.actors
            for mode in (args.modes if a == "student" else ("height_gt",))
            if a == "student" or policies[m].has_teacher]
    videos = er.CellVideos(out / "videos", args.videos, args.modes[0], args.video_max_cells, args.video_every)
    envs = er.policy_envs(policies, cam_cfg, args.backend, args.joint_limit_timeconst_s)  # env + rig per MDP
    cells, timing = [], {}
    rollouts = er.Rollouts.seeded(batch, args.seed, unet_apply, unet_params, args.heading_hold_per_s)
    for method, actor, mode in runs:
        label = method if actor == "student" else f"{method}_teacher"
        t0, (env, rig) = time.time(), envs[method]
        recs = rollouts.run(env, rig, policies[method], actor, mode == "unet", label)
        timing[f"{label}/{mode}_s"] = wall = time.time() - t0
        for i, s in enumerate(scenarios):
            summary, judged = er.judge_cell(recs, batch, i, s, args.distance_scale, ctrl_dt, label, mode)
            cells.append(summary)
            print(f"[eval] {protocol.cell_line(summary)}", flush=True)
            videos.write(label, mode, batch, i, s, judged, recs, env, ctrl_dt)
        print(f"[eval] {label} / {mode}: {batch.num_envs} envs x {batch.num_steps} steps in {wall:.1f} s "
              "(incl. compile)", flush=True)

    # ---- tables (success.json holds no run-specific paths), gait trace, terrain levels
    provenance = {m: {k: policies[m].config.get(k) for k in ("method", "iteration", "env_steps", "recipe")}
                  for m in methods}
    settings = {k: v for k, v in to_jsonable(args).items() if not k.endswith("_dir")}
    protocol.write_success(out, cells, provenance, str(jax.devices()[0].device_kind), settings)
    metrics = {"num_cells": len(cells), "cells": cells}
    trace_methods = [m for m in methods if policies[m].config.get("method") != "sts_nogait"]
    if args.trace and trace_methods:  # first gait-enabled method, its student
        m = "sts" if "sts" in trace_methods else trace_methods[0]
        er.write_gait_trace(out, rollouts, *envs[m], policies[m], m, args.stair_steps, args.trace_duration_s,
                            ctrl_dt)
        metrics["gait_trace_method"] = m
    if args.curves_dir is not None and args.curves_dir.is_dir():
        protocol.plot_terrain_levels(args.curves_dir, out / "terrain_level.png")

    timing["wall_time_s"] = time.time() - t_start
    sio.write_run_info(args.out_dir, "timing", timing)
    sio.write_config(args.out_dir, args)
    sio.write_metrics(args.out_dir, metrics)
    published = ("success.md", "success_height_noisy.png", "success_unet.png", "gait_trace.png",
                 "gait_trace.json", "terrain_level.png", "success.json")
    sio.write_publish_list(args.out_dir, {f"eval/{f}": f for f in published})
    if args.publish_dir is not None:
        print(f"[eval] published {len(sio.publish(args.out_dir, args.publish_dir))} files to "
              f"{args.publish_dir}", flush=True)


if __name__ == "__main__":
    sio.run(main, Args)
