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
a fixed command, nominal physics (no randomization, no pushes), and is judged by
``evaluation.judge_rollouts``:
success = travelled ``distance_m`` along the command without a fall, an env termination (torso/head/arm
contact), a thigh/shin contact with the terrain (a knee hitting a step), a joint-limit or sustained
torque-limit violation. Policies are the deployable students (``Policy.student``) in two perception modes:

* ``height_noisy``: the training distribution, the env's noisy ground-truth height map;
* ``unet``: the deployed loop, all in MJX: under-base depth camera (``gaphl.perception.camera.capture``, legs
  occlude) -> raw height map with holes -> U-Net height head -> policy. This goes beyond the paper's sim
  results.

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

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import stage_io as sio
from gaphl.core.cli import to_jsonable, write_json
from gaphl.evaluation import protocol, video
from gaphl.evaluation import rollout as er
from gaphl.perception import camera, unet
from gaphl.rl import checkpoint
from gaphl.sim import env as env_lib
from gaphl.sim.robot import constants as rc

MODES = ("height_noisy", "unet")
ALL_SCENARIOS = protocol.FLAT_SCENARIOS + protocol.PAPER_SCENARIOS + protocol.EXTRA_SCENARIOS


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
    num_rollouts: int = 256
    """Rollouts per (scenario, method, mode) cell (paper profile: >= 256)."""
    scenarios: tuple[str, ...] = tuple(s.name for s in ALL_SCENARIOS)
    """Scenario names from gaphl.evaluation.protocol (FLAT_SCENARIOS + PAPER_SCENARIOS + EXTRA_SCENARIOS)."""
    actors: tuple[str, ...] = ("student",)
    """Acting paths to judge: student (the deployable policy) and/or teacher (privileged; its cells are
    labelled <method>_teacher and use the ground-truth height map, so modes do not apply to it)."""
    modes: tuple[str, ...] = MODES
    """Perception modes: height_noisy (training distribution) and/or unet (depth -> U-Net -> policy)."""
    unet_variant: str = "ours"
    """U-Net folder under --unet-dir used by the unet mode."""
    max_duration_s: float = 0.0
    """Cap on every scenario's duration (0: the scenario's own; smoke profile shortens it)."""
    distance_scale: float = 1.0
    """Scale on every scenario's success distance (smoke profile shortens it with the duration)."""
    stair_steps: int = 6
    """Risers per flight of the stair courses."""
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
    """Render videos for at most this many (scenario, method) cells (0: all; the smoke
    profile renders one)."""
    publish_dir: Path | None = None
    """Copy success.md and the figures here after success (e.g. results/paper); None: don't."""


def main(args: Args) -> None:
    t_start = time.time()
    by_name = {s.name: s for s in ALL_SCENARIOS}
    for flag, values, allowed in (("modes", args.modes, MODES),
                                  ("actors", args.actors, ("student", "teacher")),
                                  ("scenarios", args.scenarios, tuple(by_name))):
        bad = [v for v in values if v not in allowed]
        sio.require(not bad, f"unknown --{flag} {bad} (choose from {list(allowed)})",
                    fix=f"pass --{flag} {' '.join(allowed)}")
    scenarios = [by_name[s] for s in args.scenarios]
    out = sio.fresh_output_dir(args.out_dir / "eval")

    # ---- inputs
    run_cmd = sio.rerun_command("04_eval_sim")
    sio.require(args.policies_dir is not None, "pass --policies-dir (stage 01's policies/)", fix=run_cmd)
    sio.require(args.policies_dir.is_dir(), "policies folder missing (build it with stage 01)",
                args.policies_dir,
                sio.rerun_command("01_train_teacher_student", args.policies_dir))
    methods = sorted(p.name for p in args.policies_dir.iterdir() if (p / "policy.json").is_file())
    sio.require(bool(methods), "no policy folder (<method>/policy.json) in", args.policies_dir,
                sio.rerun_command("01_train_teacher_student", args.policies_dir, force=True))
    policies = {m: sio.load_input(checkpoint.load_policy, args.policies_dir / m, "01_train_teacher_student")
                for m in methods}
    unet_apply = unet_params = None
    cam_cfg = camera.CameraConfig()
    if "unet" in args.modes:
        sio.require(args.unet_dir is not None, "the unet mode needs --unet-dir (stage 03's unet/)",
                    fix=run_cmd)
        unet_path = args.unet_dir / args.unet_variant
        unet_apply, unet_params, _ = sio.load_input(unet.load_unet, unet_path, "03_train_unet")
        cam_cfg = camera.CameraConfig(**(unet.unet_camera(unet_path) or {}))  # the camera of the U-Net's data

    # ---- one batch of N = scenarios x rollouts envs per (method, mode)
    rng = np.random.default_rng(args.seed)
    base_env_cfg = env_lib.default_config()
    ctrl_dt = base_env_cfg.ctrl_dt_s
    durations = [min(s.duration_s, args.max_duration_s) if args.max_duration_s > 0 else s.duration_s
                 for s in scenarios]
    num_steps = int(round(max(durations) / ctrl_dt))
    n = args.num_rollouts
    box_pos, box_half, command, direction, cell_of_env = [], [], [], [], []
    for i, s in enumerate(scenarios):
        ter = er.scenario_terrain(s, args.stair_steps)
        d = np.array([s.command_vx_m_s, s.command_vy_m_s], np.float64)
        d = d / np.linalg.norm(d)
        for _ in range(n):
            # random start: shift the course along the travel direction (+-start_offset) and laterally
            along, lateral = rng.uniform(-s.start_offset_m, s.start_offset_m, 2)
            shift = along * d + lateral * np.array([-d[1], d[0]])
            box_pos.append(np.asarray(ter.box_pos) - np.array([shift[0], shift[1], 0.0], np.float32))
            box_half.append(np.asarray(ter.box_half_size))
            command.append([s.command_vx_m_s, s.command_vy_m_s, 0.0])
            direction.append(d)
            cell_of_env.append(i)
    box_pos = jnp.asarray(np.stack(box_pos), jnp.float32)
    box_half = jnp.asarray(np.stack(box_half), jnp.float32)
    command = jnp.asarray(np.array(command), jnp.float32)
    direction = np.stack(direction)
    cell_of_env = np.array(cell_of_env)
    reset_key, step_key = jax.random.split(jax.random.PRNGKey(args.seed))
    keys = jax.random.split(reset_key, len(cell_of_env))
    print(f"[eval] {len(methods)} methods x {len(args.modes)} modes x {len(scenarios)} scenarios x "
          f"{n} rollouts, {num_steps} control steps each", flush=True)

    envs = {}
    cells = []
    timing: dict[str, float] = {}
    trace_envs = {}
    runs = [(m, a, mode) for m in methods for a in args.actors
            for mode in (args.modes if a == "student" else ("height_gt",))
            if a == "student" or policies[m].has_teacher]
    videos_on = args.videos and video.pick_backend() is not None
    if args.videos and not videos_on:
        print(f"[eval] {video.NO_BACKEND_MESSAGE}", flush=True)
    video_cells = 0
    for method, actor, mode in runs:
        env_cfg = er.policy_env_config(policies[method].config)
        key = repr(env_cfg)
        if key not in envs:  # one env (and camera rig) per distinct MDP among the policies
            env = env_lib.GaphlEnv(env_cfg)
            envs[key] = (env, camera.make_rig(env.mj_model, cam_cfg))
        env, rig = envs[key]
        trace_envs.setdefault(method, env)
        label = method if actor == "student" else f"{method}_teacher"
        policy_fn = policies[method].student if actor == "student" else policies[method].teacher
        t0 = time.time()
        rollout = er.make_rollout(env, policy_fn, mode, unet_apply, unet_params, rig, num_steps)
        sio.compiling(f"the {mode} rollout of {label} ({len(cell_of_env)} envs x {num_steps} steps)",
                      "2 min" if mode == "unet" else "1.5 min")
        recs = jax.device_get(rollout(keys, box_pos, box_half, command, step_key))
        wall = time.time() - t0
        timing[f"{label}/{mode}_s"] = wall
        for i, s in enumerate(scenarios):
            sel = cell_of_env == i
            steps_i = int(round(durations[i] / ctrl_dt))
            crit = protocol.SuccessCriteria(distance_m=s.distance_m * args.distance_scale, ctrl_dt_s=ctrl_dt)
            judged = protocol.judge_rollouts(
                base_pos_m=recs["base_pos_m"][sel, :steps_i],
                base_height_above_terrain_m=recs["base_height_above_terrain_m"][sel, :steps_i],
                projected_gravity=recs["projected_gravity"][sel, :steps_i],
                body_clearance_m=recs["body_clearance_m"][sel, :steps_i],
                joint_pos_rad=recs["joint_pos_rad"][sel, :steps_i],
                joint_range_rad=np.asarray(rc.JOINT_RANGE_RAD),
                demanded_torque_nm=recs["demanded_torque_nm"][sel, :steps_i],
                torque_limit_nm=np.asarray(rc.TORQUE_LIMIT_NM),
                direction_xy=direction[sel], criteria=crit,
                terminated=recs["terminated"][sel, :steps_i])
            summary = protocol.summarize(judged["success"], judged["reason"])
            summary.update(scenario=s.name, method=label, mode=mode,
                           mean_distance_m=float(np.mean(judged["distance_m"])),
                           mean_gait_frequency_hz=float(np.mean(recs["gait_frequency_hz"][sel, :steps_i])))
            cells.append(summary)
            print(f"[eval] {label:11s} {mode:12s} {s.name:28s} {summary['successes']:4d}/{summary['n']:<4d} "
                  f"= {summary['ratio']:.3f} [{summary['ci_low']:.3f}, {summary['ci_high']:.3f}]  "
                  f"dist {summary['mean_distance_m']:.2f} m  reasons {summary['reasons']}", flush=True)
            if videos_on and mode in (args.modes[0], "height_gt") and (
                    args.video_max_cells <= 0 or video_cells < args.video_max_cells):
                video_cells += 1
                for f in er.write_cell_videos(out / "videos", label, mode, s, judged, recs, sel, steps_i,
                                              box_pos,
                                           box_half, env, ctrl_dt, args.video_every):
                    print(f"[eval] video {f}", flush=True)
        print(f"[eval] {label} / {mode}: {len(cell_of_env)} envs x {num_steps} steps in {wall:.1f} s "
              f"(incl. compile)", flush=True)

    provenance = {m: {k: policies[m].config.get(k) for k in ("method", "iteration", "env_steps", "recipe")}
                  for m in methods}
    settings = {k: v for k, v in to_jsonable(args).items() if not k.endswith("_dir")}  # no run-specific paths
    device = str(jax.devices()[0].device_kind)
    write_json(out / "success.json",
               {"cells": cells, "provenance": provenance, "device": device, "args": settings})
    (out / "success.md").write_text(protocol.success_table_markdown(cells, provenance, device))
    protocol.plot_success_bars(cells, out)

    # ---- gait-adaptation trace (first gait-enabled method, first mode)
    metrics = {"num_cells": len(cells), "cells": cells}
    trace_methods = [m for m in methods if policies[m].config.get("method") != "sts_nogait"]
    if args.trace and trace_methods:
        m = "sts" if "sts" in trace_methods else trace_methods[0]
        env = trace_envs[m]
        ter, cmd = er.gait_trace_course(args.stair_steps, args.trace_duration_s, ctrl_dt)
        series = er.gait_trace(env, policies[m].student, ter, cmd, args.seed)
        series["method"] = m
        write_json(out / "gait_trace.json", series)
        protocol.plot_gait_trace(series, out / "gait_trace.png")
        metrics["gait_trace_method"] = m
    if args.curves_dir is not None and args.curves_dir.is_dir():
        protocol.plot_terrain_levels(args.curves_dir, out / "terrain_level.png")

    timing["wall_time_s"] = time.time() - t_start
    sio.write_run_info(args.out_dir, "timing", timing)
    sio.write_config(args.out_dir, args)
    sio.write_metrics(args.out_dir, metrics)
    published = ("success.md", "success_height_noisy.png", "success_unet.png", "gait_trace.png",
                 "gait_trace.json",
                 "terrain_level.png", "success.json")
    sio.write_publish_list(args.out_dir, {f"eval/{f}": f for f in published})
    if args.publish_dir is not None:
        print(f"[eval] published {len(sio.publish(args.out_dir, args.publish_dir))} files to "
              f"{args.publish_dir}",
              flush=True)


if __name__ == "__main__":
    sio.run(main, Args)
