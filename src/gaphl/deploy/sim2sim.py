"""Sim-to-sim: the deploy runtime (ONNX + numpy) driving native MuJoCo (not MJX).

Per control tick (``cfg.ctrl_dt_s``): the under-base depth image is ray-cast on the CPU with
``mujoco.mj_multiRay`` from the camera pose given by the *bundle's* extrinsics (rays hit every geom except the
pelvis, so the legs occlude the ground as on the robot); the proprioception is read from ``qpos``/``qvel``
(base orientation = the IMU quaternion, local angular velocity = the gyro); ``DeployRuntime.step`` returns PD
targets, and the torque-limited PD law runs at every physics step (``model.opt.timestep``, the robot's 1 kHz
motor loop in sim).

Courses: ``"flat"`` (one large box, top at z = 0) and ``"stairs"`` (``terrain.eval_stairs(0.15 m)``: up, a
platform, down). The robot spawns at the origin facing +x in the default pose with the feet on the ground.
Reported per episode: forward distance walked (base x displacement), whether it fell (base less than
``fall_base_height_m`` above the terrain under it, or tilted more than ``fall_tilt_rad``), the time of the
fall, and the per-tick runtime latency.

The terrain/scene builders import jax (terrain data are JAX arrays); the control loop itself does not.
"""

from __future__ import annotations

import dataclasses
import time

import mujoco
import numpy as np

from gaphl.core import rotations
from gaphl.deploy.runtime import DeployRuntime, Proprio, pd_torque
from gaphl.sim import terminations

COURSES = ("flat", "stairs")
STAIR_STEP_HEIGHT_M = 0.15
STAIR_NUM_STEPS = 6


@dataclasses.dataclass(frozen=True)
class Sim2SimConfig:
    course: str = "flat"
    """One of COURSES."""
    duration_s: float = 10.0
    """Episode length (stops early on a fall)."""
    command: tuple[float, float, float] = (0.5, 0.0, 0.0)
    """(v_x m/s, v_y m/s, yaw rate rad/s), constant over the episode."""
    fall_base_height_m: float = terminations.FALL_MIN_BASE_HEIGHT_M
    """Fall when the base is less than this above the terrain below it."""
    fall_tilt_rad: float = terminations.FALL_MAX_TILT_RAD
    """Fall when the base z axis tilts more than this from vertical."""
    precision: str = "fp32"
    """Which ONNX files the runtime uses: fp32 or fp16."""


@dataclasses.dataclass(frozen=True)
class Sim2SimResult:
    course: str
    distance_m: float
    """Base x displacement from the spawn point (m), at the end or at the fall."""
    fell: bool
    time_s: float
    """Simulated time until the end of the episode or the fall."""
    num_ticks: int
    tick_latency_ms_mean: float
    tick_latency_ms_p99: float
    mean_gait_frequency_hz: float
    mean_valid_cell_fraction: float
    """Mean fraction of raw height-map cells the camera measured."""

    def to_json_dict(self) -> dict:
        return dataclasses.asdict(self)


def course_model_xml(course: str) -> str:
    """MJCF text of robot + pit floor + every terrain box of the course (native MuJoCo, no slots)."""
    import jax.numpy as jnp

    from gaphl.sim import scene
    from gaphl.sim import terrain as T
    from gaphl.sim.robot import robot_xml

    if course == "flat":
        terr = T.Terrain(jnp.array([[0.0, 0.0, -0.5]]), jnp.array([[50.0, 50.0, 0.5]]))
    elif course == "stairs":
        terr = T.eval_stairs(STAIR_STEP_HEIGHT_M, STAIR_NUM_STEPS, direction="forward")
    else:
        raise ValueError(f"unknown course {course!r}; expected one of {COURSES}")
    return scene.full_terrain_scene_xml(robot_xml(), terr)


class DepthRayCaster:
    """CPU depth camera: one ``mj_multiRay`` per frame from the camera pose (base pose x bundle extrinsics)."""

    def __init__(self, model: mujoco.MjModel, runtime: DeployRuntime, base_body_id: int):
        cfg, intr = runtime.cfg, runtime.intr
        u = (np.arange(intr.width_px) + 0.5 - intr.cx_px) / intr.fx_px
        v = (np.arange(intr.height_px) + 0.5 - intr.cy_px) / intr.fy_px
        uu, vv = np.meshgrid(u, v, indexing="xy")
        rays = np.stack([uu, vv, np.ones_like(uu)], axis=-1).reshape(-1, 3)
        norm = np.linalg.norm(rays, axis=-1)
        self.rays_cam_unit = rays / norm[:, None]
        self.inv_norm = 1.0 / norm
        self.shape = (intr.height_px, intr.width_px)
        self.cam_pos_base = np.asarray(cfg.camera_pos_in_base_m, np.float64)
        self.cam_mat_base = np.asarray(cfg.camera_rot_in_base, np.float64).reshape(3, 3)
        self.min_depth_m, self.max_depth_m = cfg.camera_min_depth_m, cfg.camera_max_depth_m
        self.model, self.base_body_id = model, base_body_id
        n = len(norm)
        self._geomid = np.zeros(n, np.int32)
        self._dist = np.zeros(n, np.float64)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """Depth (H, W) float32 along the optical axis, 0 = invalid (miss / out of range)."""
        base_pos, base_mat = data.xpos[self.base_body_id], data.xmat[self.base_body_id].reshape(3, 3)
        cam_pos = base_pos + base_mat @ self.cam_pos_base
        vec = self.rays_cam_unit @ (base_mat @ self.cam_mat_base).T
        mujoco.mj_multiRay(self.model, data, cam_pos, vec.reshape(-1), None, 1, self.base_body_id,
                           self._geomid, self._dist, None, len(self._dist), self.max_depth_m * 2.0)
        depth = self._dist * self.inv_norm
        ok = (self._dist >= 0) & (depth >= self.min_depth_m) & (depth <= self.max_depth_m)
        return np.where(ok, depth, 0.0).astype(np.float32).reshape(self.shape)


def run_episode(runtime: DeployRuntime, sim_cfg: Sim2SimConfig, model: mujoco.MjModel | None = None,
                record_ticks: int = 0) -> tuple[Sim2SimResult, list[dict]]:
    """One episode of ``sim_cfg.course`` with ``runtime`` (reset at the start).

    Returns the result and, for the first ``record_ticks`` ticks, what the runtime fed and got: dicts with
    ``o_his`` (H*106,), ``height`` (425,), ``o_pro`` (106,), ``action`` (32,), ``height_m``, ``raw_height_m``,
    ``mask`` (25, 17), ``depth_m`` (H, W).
    """
    from gaphl.sim.robot import constants as rc

    cfg = runtime.cfg
    model = model if model is not None else mujoco.MjModel.from_xml_string(course_model_xml(sim_cfg.course))
    data = mujoco.MjData(model)
    joint_qpos = np.array([model.jnt_qposadr[model.joint(name).id] for name in cfg.joint_names])
    joint_dof = np.array([model.jnt_dofadr[model.joint(name).id] for name in cfg.joint_names])
    act_of_joint = np.array([model.actuator(name).id for name in cfg.joint_names])
    base_id = model.body(rc.BASE_BODY).id
    physics_dt_s = float(model.opt.timestep)
    decimation = int(round(cfg.ctrl_dt_s / physics_dt_s))
    if decimation < 1 or abs(decimation * physics_dt_s - cfg.ctrl_dt_s) > 1e-9:
        raise ValueError(f"ctrl_dt_s {cfg.ctrl_dt_s} is not a multiple of the physics step {physics_dt_s}")

    data.qpos[:3] = (0.0, 0.0, rc.STANDING_BASE_HEIGHT_M)
    data.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    data.qpos[joint_qpos] = cfg.default_pose_rad
    mujoco.mj_forward(model, data)
    caster = DepthRayCaster(model, runtime, base_id)
    runtime.reset()
    x0 = float(data.qpos[0])
    down = np.array([0.0, 0.0, -1.0])
    terrain_group = np.zeros(6, np.uint8)
    terrain_group[rc.GEOM_GROUP_TERRAIN] = 1
    geomid = np.zeros(1, np.int32)
    command = np.asarray(sim_cfg.command, np.float32)
    num_ticks = int(round(sim_cfg.duration_s / cfg.ctrl_dt_s))
    latencies, freqs, valid, recorded = [], [], [], []
    fell = False
    tick = 0
    for tick in range(num_ticks):
        proprio = Proprio(
            command=command,
            base_ang_vel_rad_s=data.qvel[3:6].astype(np.float32),
            base_quat_wxyz=data.qpos[3:7].astype(np.float32),
            joint_pos_rad=data.qpos[joint_qpos].astype(np.float32),
            joint_vel_rad_s=data.qvel[joint_dof].astype(np.float32),
        )
        depth = caster.render(data)
        t0 = time.perf_counter()
        out = runtime.step(depth, proprio)
        latencies.append(time.perf_counter() - t0)
        freqs.append(runtime.state.gait_frequency_hz)
        valid.append(float(np.mean(out.mask)))
        if tick < record_ticks:
            recorded.append({"o_his": out.o_his, "height": out.height_m.reshape(-1), "o_pro": out.o_pro,
                             "action": out.action, "height_m": out.height_m, "raw_height_m": out.raw_height_m,
                             "mask": out.mask, "depth_m": depth})
        for _ in range(decimation):
            tau = pd_torque(cfg, out.q_target_rad, data.qpos[joint_qpos], data.qvel[joint_dof])
            data.ctrl[act_of_joint] = tau
            mujoco.mj_step(model, data)
        if not np.all(np.isfinite(data.qpos)):
            fell = True
            break
        base_pos = data.qpos[:3].copy()
        ground = mujoco.mj_ray(model, data, base_pos, down, terrain_group, 1, base_id, geomid)
        height_above = ground if ground >= 0 else np.inf
        tilt = rotations.tilt_rad(data.qpos[3:7])
        if height_above < sim_cfg.fall_base_height_m or tilt > sim_cfg.fall_tilt_rad:
            fell = True
            break
    lat_ms = np.asarray(latencies) * 1e3
    x_end = float(data.qpos[0]) if np.isfinite(data.qpos[0]) else x0
    result = Sim2SimResult(
        course=sim_cfg.course,
        distance_m=x_end - x0,
        fell=fell,
        time_s=(tick + 1) * cfg.ctrl_dt_s,
        num_ticks=tick + 1,
        tick_latency_ms_mean=float(lat_ms.mean()),
        tick_latency_ms_p99=float(np.percentile(lat_ms, 99)),
        mean_gait_frequency_hz=float(np.mean(freqs)),
        mean_valid_cell_fraction=float(np.mean(valid)),
    )
    return result, recorded
