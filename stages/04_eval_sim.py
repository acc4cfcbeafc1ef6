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

Protocol (``gaphl.evaluation``): each rollout spawns at a random offset before a scripted course with a fixed
command, nominal physics (no randomization, no pushes), and is judged by ``evaluation.judge_rollouts``:
success = travelled ``distance_m`` along the command without a fall, an env termination (torso/head/arm
contact), a thigh/shin contact with the terrain (a knee hitting a step), a joint-limit or sustained
torque-limit violation. Policies are the deployable students (``Policy.student``) in two perception modes:

* ``height_noisy``: the training distribution, the env's noisy ground-truth height map;
* ``unet``: the deployed loop, all in MJX: under-base depth camera (``gaphl.camera.capture``, legs occlude)
  -> raw height map with holes -> U-Net height head -> policy. This goes beyond the paper's sim results.

``--publish-dir`` copies the table and figures into ``results/<profile>/`` after success.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from gaphl import camera, checkpoint, evaluation, recipes, unet, video
from gaphl import env as env_lib
from gaphl import terrain as T
from gaphl.cli import to_jsonable, write_json
from gaphl.robot import constants as rc

MODES = ("height_noisy", "unet")
ALL_SCENARIOS = evaluation.FLAT_SCENARIOS + evaluation.PAPER_SCENARIOS + evaluation.EXTRA_SCENARIOS


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    policies_dir: Path = Path("artifacts/smoke/01_train_teacher_student/latest/policies")
    """Stage 01's policies/ folder (one subfolder per method)."""
    unet_dir: Path = Path("artifacts/smoke/03_train_unet/latest/unet")
    """Stage 03's unet/ folder (one subfolder per variant)."""
    curves_dir: Path | None = None
    """Stage 01's curves/ folder (per-method metrics.jsonl) for the terrain-level figure; None: skip it."""
    seed: int = 0
    """RNG seed for start offsets and sensor noise."""
    num_rollouts: int = 256
    """Rollouts per (scenario, method, mode) cell (paper profile: >= 256)."""
    scenarios: tuple[str, ...] = tuple(s.name for s in ALL_SCENARIOS)
    """Scenario names from gaphl.evaluation (FLAT_SCENARIOS + PAPER_SCENARIOS + EXTRA_SCENARIOS)."""
    actors: tuple[str, ...] = ("student",)
    """Acting paths to judge: student (the deployable policy) and/or teacher (privileged; its cells are labelled
    <method>_teacher and use the ground-truth height map, so modes do not apply to it)."""
    modes: tuple[str, ...] = MODES
    """Perception modes: height_noisy (training distribution) and/or unet (depth -> U-Net -> policy)."""
    unet_variant: str = "ours"
    """U-Net folder under --unet-dir used by the unet mode."""
    camera_width_px: int = 64
    """Depth camera width; must equal the camera stage 02 collected the U-Net's data with."""
    camera_height_px: int = 32
    """Depth camera height."""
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
    --modes; teachers: height_gt) to eval/videos/<scenario>__<method>__<mode>__{success,failure}.mp4 and a .png
    contact sheet; skipped with one line when no headless GL backend works (gaphl.video.pick_backend)."""
    video_every: int = 2
    """Render every n-th control step (2 = 25 fps video, half the render time)."""
    video_max_cells: int = 0
    """Render videos for at most this many (scenario, method) cells (0: all; the smoke profile renders one)."""
    publish_dir: Path | None = None
    """Copy success.md and the figures here after success (e.g. results/paper); None: don't."""


def scenario_terrain(s: evaluation.Scenario, stair_steps: int) -> T.Terrain:
    if s.terrain == "stairs":
        direction = "forward" if s.command_vx_m_s >= 0 else "backward"
        return T.eval_stairs(s.step_height_m, stair_steps, direction=direction)
    if s.terrain == "side_stairs":
        return T.eval_stairs(s.step_height_m, stair_steps, direction="left" if s.command_vy_m_s >= 0 else "right")
    if s.terrain == "flat":
        return T.eval_flat(length_m=max(20.0, 1.5 * s.command_vx_m_s * s.duration_s))
    if s.terrain == "gap":
        return T.eval_gap(s.gap_width_m, direction="forward" if s.command_vx_m_s >= 0 else "backward")
    raise ValueError(f"unknown scenario terrain {s.terrain!r} (flat, stairs, side_stairs, gap)")


def make_rollout(env: env_lib.GaphlEnv, policy_fn, mode: str, unet_apply, unet_params, rig, num_steps: int):
    """jit(rollout)(keys (N,2), box_pos (N,M,3), box_half (N,M,3), command (N,3)) -> per-step records."""
    cfg = env.cfg
    kp, kd = jnp.asarray(env.kp), jnp.asarray(env.kd)
    qadr, dadr = jnp.asarray(env.joint_qpos_adr), jnp.asarray(env.joint_dof_adr)

    def perceive(state, key):
        if mode != "unet":
            return state.obs
        def one(data, box_pos, box_half, k):
            return camera.capture(rig, env.mjx_model, data, T.Terrain(box_pos, box_half), k)
        keys = jax.random.split(key, state.obs["o_pro"].shape[0])
        frame = jax.vmap(one)(state.pipeline_state, state.info["box_pos"], state.info["box_half_size"], keys)
        height, _ = unet_apply(unet_params, frame["height_raw"], frame["height_mask"])
        return {**state.obs, "height_noisy": height.reshape(height.shape[0], -1)}

    def rollout(keys, box_pos, box_half, command):
        state = env.reset_with_terrain(keys, box_pos, box_half, command)

        def step(carry, key):
            state = carry
            action = policy_fn(perceive(state, key))
            nxt = env.step(state, action)
            data = nxt.pipeline_state
            q, qd = data.qpos[:, qadr], data.qvel[:, dadr]
            q_target = env.default_pose + cfg.action_scale_rad * action[:, : rc.NUM_JOINTS]
            base = nxt.info["base_pos"]
            terrain = T.Terrain(nxt.info["box_pos"], nxt.info["box_half_size"])
            ground = jax.vmap(T.terrain_height_at)(terrain, base[:, :2])
            quat = nxt.info["base_quat"]
            gravity = jax.vmap(env_lib.quat_rotate_inv, in_axes=(0, None))(quat, jnp.array([0.0, 0.0, -1.0]))
            rec = {
                "base_pos_m": base,
                "base_height_above_terrain_m": base[:, 2] - ground,
                "projected_gravity": gravity,
                # thigh/shin contact with the terrain (the env's undesired-contact term is non-zero)
                "body_clearance_m": jnp.where(nxt.metrics["reward/undesired_contacts"] != 0, -1.0, 1.0),
                "joint_pos_rad": q,
                "demanded_torque_nm": kp * (q_target - q) - kd * qd,
                "terminated": (nxt.done > 0) & (nxt.info["truncation"] == 0),
                "gait_frequency_hz": nxt.info["gait_frequency_hz"],
                "base_quat_wxyz": quat,  # with base_pos_m and joint_pos_rad: the full qpos (videos)
            }
            return nxt, rec

        _, recs = jax.lax.scan(step, state, jax.random.split(keys[0], num_steps))
        return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), recs)  # [N, T, ...]

    return jax.jit(rollout)


def write_cell_videos(folder: Path, label: str, mode: str, s: evaluation.Scenario, judged: dict, recs: dict,
                      sel: np.ndarray, steps: int, box_pos, box_half, env, ctrl_dt: float, every: int) -> list[Path]:
    """The first success and the first failure of one (scenario, method, mode) cell -> MP4 + contact sheet.

    A success plays until 1 s after the goal; a failure until the env terminated (the next step already
    shows the auto-reset robot) or the end of the scenario."""
    rows = np.nonzero(sel)[0]  # env indices of this cell; judged's arrays are over these rows
    d = np.array([s.command_vx_m_s, s.command_vy_m_s]) / np.hypot(s.command_vx_m_s, s.command_vy_m_s)
    written = []
    for kind, cand in (("success", np.nonzero(judged["success"])[0]), ("failure", np.nonzero(~judged["success"])[0])):
        if not cand.size:
            continue
        j = int(cand[0])
        e = int(rows[j])
        if kind == "success":
            end = min(steps, int(judged["steps_to_goal"][j]) + int(round(1.0 / ctrl_dt)))
        else:
            term = np.nonzero(recs["terminated"][e, :steps])[0]
            end = int(term[0]) if term.size else steps
        end = max(end, 2)
        base = recs["base_pos_m"][e, :end]
        qpos = np.zeros((end, env.mj_model.nq), np.float32)
        qpos[:, 0:3] = base
        qpos[:, 3:7] = recs["base_quat_wxyz"][e, :end]
        qpos[:, env.joint_qpos_adr] = recs["joint_pos_rad"][e, :end]
        speed = np.gradient((base[:, :2] - base[:1, :2]) @ d, ctrl_dt)  # along the command direction
        k = min(int(round(1.0 / ctrl_dt)), end)  # 1 s moving average: one gait cycle, so fore-aft rocking cancels
        speed = np.convolve(speed, np.ones(k) / k, mode="same")
        freq = recs["gait_frequency_hz"][e, :end]
        result = f"{evaluation.REASON_NAMES[int(judged['reason'][j])]}, {judged['distance_m'][j]:.2f} m"
        overlay = [f"{label} / {mode} / {s.name}\n"
                   f"cmd vx {s.command_vx_m_s:+.2f} vy {s.command_vy_m_s:+.2f} m/s | speed {speed[t]:+.2f} m/s\n"
                   f"gait {freq[t]:.2f} Hz | t {t * ctrl_dt:.1f} s | result: {result}" for t in range(end)]
        stem = f"{s.name}__{label}__{mode}__{kind}"  # no with_suffix: scenario names contain dots
        mp4 = video.render_rollout(None, qpos, folder / f"{stem}.mp4", fps=1.0 / ctrl_dt, overlay=overlay,
                                   box_pos=np.asarray(box_pos[e]), box_half_size=np.asarray(box_half[e]),
                                   every=every)
        written += [mp4, video.contact_sheet(mp4, folder / f"{stem}.png")]
    return written


def gait_trace_course(stair_steps: int, duration_s: float, ctrl_dt_s: float):
    """Flat run-up -> 15 cm stairs up -> turn on the platform -> back down the same stairs.

    Returns (terrain, command [T, 3]): stand 1 s, walk 0.5 m/s, turn at 1 rad/s for pi s on the platform
    (timed from the course geometry at the commanded speed), walk 0.5 m/s again (down the same flight)."""
    terrain = T.eval_stairs(0.15, stair_steps, direction="forward")
    n = int(round(duration_s / ctrl_dt_s))
    t = np.arange(n) * ctrl_dt_s
    up_done_m = T.EVAL_RUNUP_M + stair_steps * T.STAIR_TREAD_M + 0.8  # onto the platform
    t_walk0, speed = 1.0, 0.5
    t_turn0 = t_walk0 + up_done_m / speed
    t_turn1 = t_turn0 + np.pi
    cmd = np.zeros((n, 3), np.float32)
    walking = (t >= t_walk0) & ((t < t_turn0) | (t >= t_turn1))
    cmd[walking, 0] = speed
    cmd[(t >= t_turn0) & (t < t_turn1), 2] = 1.0
    return terrain, cmd


def main(args: Args) -> None:
    t_start = time.time()
    out = args.out_dir / "eval"
    out.mkdir(parents=True, exist_ok=True)
    for m in args.modes:
        if m not in MODES:
            raise ValueError(f"--modes: unknown mode {m!r}; choose from {MODES}")
    by_name = {s.name: s for s in ALL_SCENARIOS}
    for a in args.actors:
        if a not in ("student", "teacher"):
            raise ValueError(f"--actors: unknown {a!r}; choose student and/or teacher")
    unknown = [s for s in args.scenarios if s not in by_name]
    if unknown:
        raise ValueError(f"--scenarios: unknown {unknown}; choose from {sorted(by_name)}")
    scenarios = [by_name[s] for s in args.scenarios]

    # ---- inputs
    if not args.policies_dir.is_dir():
        raise FileNotFoundError(f"{args.policies_dir} does not exist: run stage 01 first "
                                "(python -m gaphl.pipeline run --stage 01_train_teacher_student)")
    methods = sorted(p.name for p in args.policies_dir.iterdir() if (p / "policy.json").is_file())
    if not methods:
        raise FileNotFoundError(f"{args.policies_dir} holds no policy folder (policy.json); re-run stage 01")
    policies = {m: checkpoint.load_policy(args.policies_dir / m) for m in methods}
    unet_apply = unet_params = None
    if "unet" in args.modes:
        unet_apply, unet_params, _ = unet.load_unet(args.unet_dir / args.unet_variant)

    # ---- one batch of N = scenarios x rollouts envs per (method, mode)
    rng = np.random.default_rng(args.seed)
    base_env_cfg = env_lib.default_config()
    ctrl_dt = base_env_cfg.ctrl_dt_s
    durations = [min(s.duration_s, args.max_duration_s) if args.max_duration_s > 0 else s.duration_s for s in scenarios]
    num_steps = int(round(max(durations) / ctrl_dt))
    n = args.num_rollouts
    box_pos, box_half, command, direction, cell_of_env = [], [], [], [], []
    for i, s in enumerate(scenarios):
        ter = scenario_terrain(s, args.stair_steps)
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
    keys = jax.random.split(jax.random.PRNGKey(args.seed), len(cell_of_env))
    print(f"[eval] {len(methods)} methods x {len(args.modes)} modes x {len(scenarios)} scenarios x {n} rollouts, "
          f"{num_steps} control steps each", flush=True)

    envs = {}
    cells = []
    trace_envs = {}
    runs = [(m, a, mode) for m in methods for a in args.actors for mode in (args.modes if a == "student" else ("height_gt",))
            if a == "student" or policies[m].has_teacher]
    videos_on = args.videos and video.pick_backend() is not None
    if args.videos and not videos_on:
        print(f"[eval] {video.NO_BACKEND_MESSAGE}", flush=True)
    video_cells = 0
    for method, actor, mode in runs:
        env_cfg = policy_env_config(policies[method].config)
        key = repr(env_cfg)
        if key not in envs:
            envs[key] = env_lib.GaphlEnv(env_cfg)
        env = envs[key]
        trace_envs.setdefault(method, env)
        rig = camera.make_rig(env.mj_model, camera.CameraConfig(width_px=args.camera_width_px,
                                                                height_px=args.camera_height_px))
        label = method if actor == "student" else f"{method}_teacher"
        policy_fn = policies[method].student if actor == "student" else policies[method].teacher
        t0 = time.time()
        rollout = make_rollout(env, policy_fn, mode, unet_apply, unet_params, rig, num_steps)
        recs = jax.device_get(rollout(keys, box_pos, box_half, command))
        wall = time.time() - t0
        for i, s in enumerate(scenarios):
            sel = cell_of_env == i
            steps_i = int(round(durations[i] / ctrl_dt))
            crit = evaluation.SuccessCriteria(distance_m=s.distance_m * args.distance_scale, ctrl_dt_s=ctrl_dt)
            judged = evaluation.judge_rollouts(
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
            summary = evaluation.summarize(judged["success"], judged["reason"])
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
                for f in write_cell_videos(out / "videos", label, mode, s, judged, recs, sel, steps_i, box_pos,
                                           box_half, env, ctrl_dt, args.video_every):
                    print(f"[eval] video {f}", flush=True)
        print(f"[eval] {label} / {mode}: {len(cell_of_env)} envs x {num_steps} steps in {wall:.1f} s "
              f"(incl. compile)", flush=True)

    provenance = {m: {k: policies[m].config.get(k) for k in ("method", "iteration", "env_steps", "recipe")}
                  for m in methods}
    write_json(out / "success.json", {"cells": cells, "provenance": provenance,
                                      "device": str(jax.devices()[0].device_kind), "args": to_jsonable(args)})
    (out / "success.md").write_text(evaluation.success_table_markdown(cells, provenance, str(jax.devices()[0].device_kind)))
    evaluation.plot_success_bars(cells, out)

    # ---- gait-adaptation trace (first gait-enabled method, first mode)
    metrics = {"num_cells": len(cells), "cells": cells}
    trace_methods = [m for m in methods if policies[m].config.get("method") != "sts_nogait"]
    if args.trace and trace_methods:
        m = "sts" if "sts" in trace_methods else trace_methods[0]
        env = trace_envs[m]
        ter, cmd = gait_trace_course(args.stair_steps, args.trace_duration_s, ctrl_dt)
        series = gait_trace(env, policies[m].student, ter, cmd, args.seed)
        series["method"] = m
        write_json(out / "gait_trace.json", series)
        evaluation.plot_gait_trace(series, out / "gait_trace.png")
        metrics["gait_trace_method"] = m
    if args.curves_dir is not None and args.curves_dir.is_dir():
        evaluation.plot_terrain_levels(args.curves_dir, out / "terrain_level.png")

    metrics["wall_time_s"] = time.time() - t_start
    write_json(args.out_dir / "config.json", to_jsonable(args))
    write_json(args.out_dir / "metrics.json", metrics)
    if args.publish_dir is not None:
        args.publish_dir.mkdir(parents=True, exist_ok=True)
        for f in ("success.md", "success_height_noisy.png", "success_unet.png", "gait_trace.png",
                  "gait_trace.json", "terrain_level.png", "success.json"):
            if (out / f).is_file():
                shutil.copy2(out / f, args.publish_dir / f)
        print(f"[eval] published to {args.publish_dir}", flush=True)


def policy_env_config(policy_config: dict) -> env_lib.EnvConfig:
    """The env a policy is judged in: the MDP it was trained in (recipes.policy_env_config) on the scripted
    courses (recipes.eval_env_config), no terrain curriculum."""
    return dataclasses.replace(recipes.eval_env_config(recipes.policy_env_config(policy_config)),
                               curriculum_enabled=False)


def gait_trace(env: env_lib.GaphlEnv, policy_fn, ter: T.Terrain, cmd: np.ndarray, seed: int) -> dict:
    """One env on the trace course with a time-varying command -> per-step series (lists)."""
    cmd = jnp.asarray(cmd)

    @jax.jit
    def run(key):
        state = env.reset_with_terrain(key[None], ter.box_pos[None], ter.box_half_size[None], cmd[:1])

        def step(state, c):
            state = state.replace(info={**state.info, "command": c[None]})
            nxt = env.step(state, policy_fn(state.obs))
            rec = {"gait_frequency_hz": nxt.info["gait_frequency_hz"][0], "base_pos_m": nxt.info["base_pos"][0],
                   "done": nxt.done[0]}
            return nxt, rec

        return jax.lax.scan(step, state, cmd)[1]

    rec = jax.device_get(run(jax.random.PRNGKey(seed)))
    t = np.arange(len(cmd)) * env.cfg.ctrl_dt_s
    return {"time_s": t.tolist(), "command_vx_m_s": np.asarray(cmd[:, 0]).tolist(),
            "command_yaw_rad_s": np.asarray(cmd[:, 2]).tolist(),
            "gait_frequency_hz": np.asarray(rec["gait_frequency_hz"]).tolist(),
            "base_x_m": np.asarray(rec["base_pos_m"][:, 0]).tolist(),
            "base_z_m": np.asarray(rec["base_pos_m"][:, 2]).tolist(),
            "done": np.asarray(rec["done"]).astype(bool).tolist()}


if __name__ == "__main__":
    main(tyro.cli(Args))
