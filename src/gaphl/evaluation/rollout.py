"""Stage 04's rollouts in MJX: scripted courses, the batch of envs (scenarios x rollouts), the batched rollout
(optionally through the depth camera and the U-Net), one cell's judgement, the first success / failure
videos of a cell, and the adaptive-gait trace (``gaphl.evaluation.protocol`` judges and tabulates; this
module produces the per-step records it judges and picks a cell's envs and steps out of them)."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core import fileio, rotations
from gaphl.core import stage_io as sio
from gaphl.evaluation import protocol, video
from gaphl.perception import camera
from gaphl.rl import recipes
from gaphl.sim import acting, control
from gaphl.sim import env as env_lib
from gaphl.sim import terrain as T
from gaphl.sim.commands import steer_to_heading
from gaphl.sim.robot import constants as rc


def scenario_terrain(s: protocol.Scenario, stair_steps: int) -> T.Terrain:
    if s.terrain == "stairs":
        direction = "forward" if s.command_vx_m_s >= 0 else "backward"
        return T.eval_stairs(s.step_height_m, stair_steps, direction=direction)
    if s.terrain == "side_stairs":
        return T.eval_stairs(s.step_height_m, stair_steps, direction="left" if s.command_vy_m_s >= 0
                             else "right")
    if s.terrain == "flat":
        return T.eval_flat(length_m=max(20.0, 1.5 * s.command_vx_m_s * s.duration_s))
    if s.terrain == "gap":
        return T.eval_gap(s.gap_width_m, direction="forward" if s.command_vx_m_s >= 0 else "backward")
    raise ValueError(f"unknown scenario terrain {s.terrain!r} (flat, stairs, side_stairs, gap)")


@dataclasses.dataclass(frozen=True, eq=False)  # arrays: no field-wise ==
class ScenarioBatch:
    """One batch of N = scenarios x rollouts envs: env ``e`` runs scenario ``cell_of_env[e]`` on its course,
    shifted by a random start offset (``box_pos``, ``box_half`` (N, M, 3), ``command`` (N, 3): JAX arrays;
    ``direction`` (N, 2) the unit travel direction, ``cell_of_env`` (N,): numpy). Scenario ``i`` is judged
    over its first ``steps[i]`` control steps; the rollout runs ``num_steps`` (the longest)."""

    box_pos: jax.Array
    box_half: jax.Array
    command: jax.Array
    direction: np.ndarray
    cell_of_env: np.ndarray
    steps: tuple[int, ...]
    num_steps: int

    @property
    def num_envs(self) -> int:
        return len(self.cell_of_env)


def scenario_batch(scenarios: list[protocol.Scenario], num_rollouts: int, stair_steps: int,
                   rng: np.random.Generator, max_duration_s: float, ctrl_dt_s: float) -> ScenarioBatch:
    """``num_rollouts`` envs per scenario (in order); each course shifted along the travel direction and
    laterally by uniform offsets in +-``start_offset_m`` (drawn from ``rng``, two per env). A scenario lasts
    its ``duration_s``, at most ``max_duration_s`` (0: no cap)."""
    durations = [min(s.duration_s, max_duration_s) if max_duration_s > 0 else s.duration_s for s in scenarios]
    box_pos, box_half, command, direction, cell_of_env = [], [], [], [], []
    for i, s in enumerate(scenarios):
        ter = scenario_terrain(s, stair_steps)
        d = np.array([s.command_vx_m_s, s.command_vy_m_s], np.float64)
        d = d / np.linalg.norm(d)
        for _ in range(num_rollouts):
            # random start: shift the course along the travel direction (+-start_offset) and laterally
            along, lateral = rng.uniform(-s.start_offset_m, s.start_offset_m, 2)
            shift = along * d + lateral * np.array([-d[1], d[0]])
            box_pos.append(np.asarray(ter.box_pos) - np.array([shift[0], shift[1], 0.0], np.float32))
            box_half.append(np.asarray(ter.box_half_size))
            command.append([s.command_vx_m_s, s.command_vy_m_s, 0.0])
            direction.append(d)
            cell_of_env.append(i)
    return ScenarioBatch(box_pos=jnp.asarray(np.stack(box_pos), jnp.float32),
                         box_half=jnp.asarray(np.stack(box_half), jnp.float32),
                         command=jnp.asarray(np.array(command), jnp.float32),
                         direction=np.stack(direction), cell_of_env=np.array(cell_of_env),
                         steps=tuple(int(round(d / ctrl_dt_s)) for d in durations),
                         num_steps=int(round(max(durations) / ctrl_dt_s)))


def policy_envs(policies: dict, cam_cfg: camera.CameraConfig, backend: str = "mjx",
                joint_limit_timeconst_s: float = 0.0) -> dict[str, tuple[env_lib.GaphlEnv, camera.DepthRig]]:
    """method -> (env, depth camera rig) of the MDP its policy was trained in (``policy_env_config`` of its
    ``config``) on the physics ``backend``; one env and rig per distinct MDP among the policies.
    ``joint_limit_timeconst_s`` > 0 replaces that MDP's hard-stop stiffness (``EnvConfig``'s field)."""
    by_config, out = {}, {}
    for method, policy in policies.items():
        env_cfg = policy_env_config(policy.config)
        if joint_limit_timeconst_s:
            env_cfg = dataclasses.replace(env_cfg, joint_limit_timeconst_s=joint_limit_timeconst_s)
        if repr(env_cfg) not in by_config:
            env = env_lib.GaphlEnv(env_cfg, backend=backend)
            by_config[repr(env_cfg)] = (env, camera.make_rig(env.mj_model, cam_cfg))
        out[method] = by_config[repr(env_cfg)]
    return out


def held_heading(command: jax.Array, base_quat: jax.Array, spawn_yaw_rad: jax.Array, cfg: env_lib.EnvConfig,
                 heading_hold_per_s: float) -> jax.Array:
    """Commands (N, 3) with the yaw rate of training's heading controller (``steer_to_heading`` of
    ``gaphl.sim.commands`` at full ranges, gain ``heading_hold_per_s``) holding each env's spawn heading;
    unchanged when the gain is 0 (stage 04's fixed commands hold the yaw rate)."""
    if heading_hold_per_s <= 0.0:
        return command
    hold = dataclasses.replace(cfg, heading_command=True, heading_control_stiffness=heading_hold_per_s)
    yaw = jax.vmap(rotations.quat_yaw)(base_quat)
    return jax.vmap(lambda c, target, y: steer_to_heading(c, target, y, hold))(
        command, spawn_yaw_rad, yaw)


def make_rollout(env: env_lib.GaphlEnv, actor, unet_apply, rig, heading_hold_per_s: float = 0.0):
    """jit(rollout)(actor_arrays, unet_params, use_unet () bool, keys (N,2), box_pos (N,M,3),
    box_half (N,M,3), commands (N,T,3), step_key (2,)) -> per-step records ``{name: [N, T, ...]}``
    (``commands[:, t]``: the command during step t; fixed for the scenarios, scripted for the gait trace).

    ``actor(actor_arrays, obs)`` is a policy's action mean (``checkpoint.Policy.actor``); with ``use_unet``
    the policy sees the U-Net's reconstruction from the depth camera instead of the env's ``height_noisy``.
    Policy, U-Net weights and mode are arguments, so one compiled program serves every (method, mode) of
    one env and actor shape (``unet_apply`` None: no U-Net in the program, ``use_unet`` must be False).
    ``heading_hold_per_s`` > 0 steers each command's yaw rate back to the spawn heading
    (:func:`held_heading`)."""
    cfg = env.cfg
    kp, kd = jnp.asarray(env.kp), jnp.asarray(env.kd)
    qadr, dadr = jnp.asarray(env.joint_qpos_adr), jnp.asarray(env.joint_dof_adr)

    def through_unet(state, key, unet_params):
        keys = jax.random.split(key, state.obs["o_pro"].shape[0])
        frame = camera.capture(rig, env.physics, state.pipeline_state,
                               T.Terrain(state.info["box_pos"], state.info["box_half_size"]), keys)
        height, _ = unet_apply(unet_params, frame["height_raw"], frame["height_mask"])
        return {**state.obs, "height_noisy": height.reshape(height.shape[0], -1)}

    def perceive(state, key, unet_params, use_unet):
        if unet_apply is None:
            return state.obs
        return jax.lax.cond(use_unet, lambda: through_unet(state, key, unet_params), lambda: state.obs)

    def rollout(actor_arrays, unet_params, use_unet, keys, box_pos, box_half, commands, step_key):
        """``keys`` reset the envs; ``step_key`` (a key of its own, never one of ``keys``) drives the
        per-step sensor noise."""
        state = env.reset_with_terrain(keys, box_pos, box_half, commands[:, 0])

        def record(nxt, action):
            data = nxt.pipeline_state
            q, qd = data.qpos[:, qadr], data.qvel[:, dadr]
            q_target = env_lib.joint_targets(action, env.default_pose, cfg.action_scale_rad)
            base = nxt.info["base_pos"]
            terrain = T.Terrain(nxt.info["box_pos"], nxt.info["box_half_size"])
            ground = jax.vmap(T.terrain_height_at)(terrain, base[:, :2])
            quat = nxt.info["base_quat"]
            past_stop = nxt.metrics["measure/past_joint_stop"] > 0
            gravity = jax.vmap(rotations.quat_rotate_inv,
                               in_axes=(0, None))(quat, jnp.array([0.0, 0.0, -1.0]))
            return {
                "base_pos_m": base,
                "base_height_above_terrain_m": base[:, 2] - ground,
                "projected_gravity": gravity,
                # measured by the env (no reward scale can switch it off): -1 m during a thigh/shin contact
                "body_clearance_m": env_lib.body_clearance_m(nxt.metrics),
                "leg_contact": nxt.metrics["measure/leg_contact_count"] > 0,  # which part (judge_rollouts)
                # the terminal step's metrics survive the auto-reset (its joint record does not): a stop
                # passed there, and whether the env ended the episode for a cause the judge counts itself
                "past_stop": past_stop,
                "terminated_explained": (nxt.done > 0) & env_lib.judged_termination(
                    cfg, past_stop, nxt.metrics["measure/leg_contact_count"] > 0),
                "joint_pos_rad": q,
                "demanded_torque_nm": control.pd_demanded_torque(q, qd, q_target, kp, kd),
                "terminated": (nxt.done > 0) & (nxt.info["truncation"] == 0),
                "done": nxt.done > 0,  # an episode ended (terminated or truncated)
                "gait_frequency_hz": nxt.info["gait_frequency_hz"],
                "base_quat_wxyz": quat,  # with base_pos_m and joint_pos_rad: the full qpos (videos)
            }

        def set_command(st, x):
            command = held_heading(x[0], st.info["base_quat"], st.info["spawn_yaw_rad"], cfg,
                                   heading_hold_per_s)
            return st.replace(info={**st.info, "command": command})

        def policy(st, x):
            return actor(actor_arrays, perceive(st, x[1], unet_params, use_unet))

        steps = (jnp.swapaxes(commands, 0, 1), jax.random.split(step_key, commands.shape[1]))
        _, recs = acting.generate_unroll(env, state, policy, steps, record=record, set_input=set_command)
        return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), recs)  # [N, T, ...]

    return jax.jit(rollout)


class Rollouts:
    """Stage 04's rollouts of one ``ScenarioBatch`` (reset ``keys``, sensor-noise ``step_key``): one compiled
    ``make_rollout`` program per (env, actor shape), reused by every method and mode that fits it."""

    @classmethod
    def seeded(cls, batch: ScenarioBatch, seed: int, unet_apply=None, unet_params=None,
               heading_hold_per_s: float = 0.0) -> Rollouts:
        """Stage 04's keys for ``seed``: one reset key per env and one sensor-noise key, from
        ``PRNGKey(seed)``, so every tool that rolls out a batch with the same seed replays stage 04's."""
        reset_key, step_key = jax.random.split(jax.random.PRNGKey(seed))
        return cls(unet_apply, unet_params, batch, jax.random.split(reset_key, batch.num_envs), step_key,
                   heading_hold_per_s)

    def __init__(self, unet_apply, unet_params, batch: ScenarioBatch, keys: jax.Array, step_key: jax.Array,
                 heading_hold_per_s: float = 0.0):
        self.unet_apply, self.unet_params = unet_apply, unet_params
        self.heading_hold_per_s = heading_hold_per_s
        self.batch, self.keys, self.step_key = batch, keys, step_key
        # the scenarios as a course: each env's fixed command at every step
        self.scenarios = (batch.box_pos, batch.box_half,
                          jnp.repeat(batch.command[:, None], batch.num_steps, axis=1))
        self.programs = {}

    def run(self, env: env_lib.GaphlEnv, rig, policy, actor: str, use_unet: bool, label: str,
            course: tuple | None = None) -> dict:
        """The records (numpy, ``make_rollout``) of ``policy``'s ``actor`` (student / teacher) in ``env``
        on the batch's scenarios, or on ``course`` = (box_pos, box_half, commands (n, T, 3)) for the batch's
        first n envs (n = N and T = the scenarios' steps: their program)."""
        key, fn, arrays = policy.actor(actor)
        course = self.scenarios if course is None else course
        n, steps = course[2].shape[:2]
        if (id(env), key, steps) not in self.programs:
            self.programs[id(env), key, steps] = make_rollout(env, fn, self.unet_apply, rig,
                                                              self.heading_hold_per_s)
            sio.compiling(f"the {actor} rollout of {label} ({n} envs x {steps} steps; one program for every "
                          "method and mode of this MDP)", "2 min")
        rollout = self.programs[id(env), key, steps]
        keys = self.keys[:n]  # a course for fewer envs: the first envs' reset keys
        return jax.device_get(rollout(arrays, self.unet_params, use_unet, keys, *course, self.step_key))


def judge_cell(recs: dict, batch: ScenarioBatch, index: int, s: protocol.Scenario, distance_scale: float,
               ctrl_dt_s: float, label: str, mode: str) -> tuple[dict, dict]:
    """Judge scenario ``index``'s envs of one run over their first ``batch.steps[index]`` control steps
    (success distance ``s.distance_m * distance_scale``) -> (the cell's summary: ``protocol.summarize`` +
    scenario, method (``label``), mode, mean distance and gait frequency; ``protocol.judge_rollouts``'
    per-rollout arrays)."""
    sel, steps = batch.cell_of_env == index, batch.steps[index]
    crit = protocol.SuccessCriteria(distance_m=s.distance_m * distance_scale, ctrl_dt_s=ctrl_dt_s)
    judged = protocol.judge_rollouts(
        base_pos_m=recs["base_pos_m"][sel, :steps],
        base_height_above_terrain_m=recs["base_height_above_terrain_m"][sel, :steps],
        projected_gravity=recs["projected_gravity"][sel, :steps],
        body_clearance_m=recs["body_clearance_m"][sel, :steps],
        joint_pos_rad=recs["joint_pos_rad"][sel, :steps],
        joint_range_rad=np.asarray(rc.JOINT_RANGE_RAD),
        demanded_torque_nm=recs["demanded_torque_nm"][sel, :steps],
        torque_limit_nm=np.asarray(rc.TORQUE_LIMIT_NM),
        direction_xy=batch.direction[sel], criteria=crit,
        terminated=recs["terminated"][sel, :steps],
        leg_contact=recs["leg_contact"][sel, :steps] if "leg_contact" in recs else None,
        past_stop=recs["past_stop"][sel, :steps] if "past_stop" in recs else None,
        explained=recs["terminated_explained"][sel, :steps] if "terminated_explained" in recs else None)
    summary = protocol.summarize(judged["success"], judged["reason"])
    summary.update(scenario=s.name, method=label, mode=mode,
                   mean_distance_m=float(np.mean(judged["distance_m"])),
                   mean_gait_frequency_hz=float(np.mean(recs["gait_frequency_hz"][sel, :steps])),
                   joint_limit_joints=joint_limit_counts(judged["joint_limit_joint"],
                                                         judged["joint_limit_side"]),
                   torque_limit_joints=joint_limit_counts(judged["torque_limit_joint"]),
                   body_contact_parts=protocol.contact_part_counts(judged["contact_part"]),
                   body_contact_walked_on=int(np.sum(judged["walked_on"])))
    return summary, judged


def joint_limit_counts(joint_index: np.ndarray, side: np.ndarray | None = None) -> dict[str, int]:
    """``judge_rollouts``' joint_limit_joint (or torque_limit_joint) -> {joint name: rollouts that failed on
    it}, most first; with its ``joint_limit_side`` the name says the stop: ``right_ankle_pitch>hi`` (past the
    upper), ``...<lo``."""
    joint_index = np.asarray(joint_index)
    side = np.zeros_like(joint_index) if side is None else np.asarray(side)
    names = [rc.JOINT_NAMES[int(j)] + {1: ">hi", -1: "<lo", 0: ""}[int(sd)]
             for j, sd in zip(joint_index, side, strict=True) if j >= 0]
    return dict(Counter(names).most_common())  # ties in the order of first appearance


def write_cell_videos(folder: Path, label: str, mode: str, s: protocol.Scenario, judged: dict, recs: dict,
                      sel: np.ndarray, steps: int, box_pos, box_half, env, ctrl_dt: float,
                      every: int) -> list[Path]:
    """The first success and the first failure of one (scenario, method, mode) cell -> MP4 + contact sheet.

    A success plays until 1 s after the goal; a failure until the env terminated (the next step already
    shows the auto-reset robot) or the end of the scenario."""
    rows = np.nonzero(sel)[0]  # env indices of this cell; judged's arrays are over these rows
    d = np.array([s.command_vx_m_s, s.command_vy_m_s]) / np.hypot(s.command_vx_m_s, s.command_vy_m_s)
    written = []
    for kind, cand in (("success", np.nonzero(judged["success"])[0]),
                       ("failure", np.nonzero(~judged["success"])[0])):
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
        # 1 s moving average: one gait cycle, so fore-aft rocking cancels
        k = min(int(round(1.0 / ctrl_dt)), end)
        speed = np.convolve(speed, np.ones(k) / k, mode="same")
        freq = recs["gait_frequency_hz"][e, :end]
        result = f"{protocol.REASON_NAMES[int(judged['reason'][j])]}, {judged['distance_m'][j]:.2f} m"
        overlay = [f"{label} / {mode} / {s.name}\n"
                   f"cmd vx {s.command_vx_m_s:+.2f} vy {s.command_vy_m_s:+.2f} m/s | speed "
                   f"{speed[t]:+.2f} m/s\ngait {freq[t]:.2f} Hz | t {t * ctrl_dt:.1f} s | result: {result}"
                   for t in range(end)]
        stem = f"{s.name}__{label}__{mode}__{kind}"  # no with_suffix: scenario names contain dots
        mp4 = video.render_rollout(None, qpos, folder / f"{stem}.mp4", fps=1.0 / ctrl_dt, overlay=overlay,
                                   box_pos=np.asarray(box_pos[e]), box_half_size=np.asarray(box_half[e]),
                                   every=every)
        written += [mp4, video.contact_sheet(mp4, folder / f"{stem}.png")]
    return written


class CellVideos:
    """Stage 04's videos: the first success and failure (``write_cell_videos``) of every cell whose mode is
    ``first_mode`` (students) or ``height_gt`` (teachers), for at most ``max_cells`` cells (0: all); off,
    with one line saying so, when ``enabled`` but no headless GL backend works."""

    def __init__(self, folder: Path, enabled: bool, first_mode: str, max_cells: int, every: int):
        self.folder, self.first_mode, self.max_cells, self.every = folder, first_mode, max_cells, every
        self.on = enabled and video.pick_backend() is not None
        if enabled and not self.on:
            print(f"[eval] {video.NO_BACKEND_MESSAGE}", flush=True)
        self.cells = 0

    def write(self, label: str, mode: str, batch: ScenarioBatch, index: int, s: protocol.Scenario,
              judged: dict, recs: dict, env, ctrl_dt_s: float) -> None:
        """The videos of scenario ``index``'s cell of one run, if it gets any; one line per file."""
        if not self.on or mode not in (self.first_mode, "height_gt") or 0 < self.max_cells <= self.cells:
            return
        self.cells += 1
        for f in write_cell_videos(self.folder, label, mode, s, judged, recs, batch.cell_of_env == index,
                                   batch.steps[index], batch.box_pos, batch.box_half, env, ctrl_dt_s,
                                   self.every):
            print(f"[eval] video {f}", flush=True)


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


def policy_env_config(policy_config: dict) -> env_lib.EnvConfig:
    """The env a policy is judged in: the MDP it was trained in (recipes.policy_env_config) on the scripted
    courses (recipes.eval_env_config), no terrain curriculum, and none of the terminations whose cause the
    judge counts itself (``env_lib.judged_termination``: a joint past its stop, a thigh or shin at the
    terrain, a joint saturated too long): the judge fails the rollout at the same step, and what the robot
    does after it (walked on, a fall) stays visible, as in the deploy runtime, where nothing ends an
    episode."""
    cfg = recipes.eval_env_config(recipes.policy_env_config(policy_config))
    return dataclasses.replace(cfg, curriculum_enabled=False, terminate_past_joint_stop=False,
                               terminate_leg_contact=False, terminate_torque_saturation=False)


def gait_trace(rollouts: Rollouts, env: env_lib.GaphlEnv, rig, policy, ter: T.Terrain,
               cmd: np.ndarray) -> dict:
    """``policy``'s student on the trace course with the time-varying command ``cmd`` [T, 3] ->
    per-step series (lists) of the batch's first env. When the course lasts as long as the scenarios, every
    env of the batch runs it (their compiled program, no second compile); otherwise one env does (a program
    of its own either way, and no records of envs nobody reads)."""
    n = rollouts.batch.num_envs if len(cmd) == rollouts.batch.num_steps else 1
    course = (jnp.broadcast_to(ter.box_pos, (n, *ter.box_pos.shape)),
              jnp.broadcast_to(ter.box_half_size, (n, *ter.box_half_size.shape)),
              jnp.broadcast_to(jnp.asarray(cmd), (n, *cmd.shape)))
    rec = rollouts.run(env, rig, policy, "student", False, "the gait trace", course)
    t = np.arange(len(cmd)) * env.cfg.ctrl_dt_s
    return {"time_s": t.tolist(), "command_vx_m_s": np.asarray(cmd[:, 0]).tolist(),
            "command_yaw_rad_s": np.asarray(cmd[:, 2]).tolist(),
            "gait_frequency_hz": rec["gait_frequency_hz"][0].tolist(),
            "base_x_m": rec["base_pos_m"][0, :, 0].tolist(),
            "base_z_m": rec["base_pos_m"][0, :, 2].tolist(),
            "done": rec["done"][0].astype(bool).tolist()}


def write_gait_trace(out_dir: Path, rollouts: Rollouts, env: env_lib.GaphlEnv, rig, policy, method: str,
                     stair_steps: int, duration_s: float, ctrl_dt_s: float) -> None:
    """The adaptive-gait trace of one policy (``gait_trace`` on ``gait_trace_course``) ->
    ``gait_trace.json`` (its series and the method) and ``gait_trace.png`` in ``out_dir``."""
    ter, cmd = gait_trace_course(stair_steps, duration_s, ctrl_dt_s)
    series = gait_trace(rollouts, env, rig, policy, ter, cmd)
    series["method"] = method
    fileio.write_json_atomic(out_dir / "gait_trace.json", series)
    protocol.plot_gait_trace(series, out_dir / "gait_trace.png")
