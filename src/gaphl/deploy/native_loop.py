"""The one native-MuJoCo control loop: the deploy runtime driving a ``mujoco.MjModel`` (not MJX).

Used by sim-to-sim (``gaphl.deploy.sim2sim``), the play viewer / recorder (``gaphl.evaluation.play``) and, for
the spawn pose, the video renderer (``gaphl.evaluation.video.standing_qpos``).

    loop = NativeLoop(model, runtime)          # joint addresses, decimation check, CPU depth camera
    loop.reset(base_z_m)                       # spawn pose: origin, facing +x, default pose; runtime reset
    tick = loop.tick(command)                  # depth -> runtime -> PD at every physics step -> fall check
    tick.out, tick.depth_m, tick.runtime_s, tick.fell

Per control tick (``runtime.cfg.ctrl_dt_s``): the under-base depth image is ray-cast on the CPU with
``mujoco.mj_multiRay`` from the camera pose given by the *bundle's* extrinsics (rays hit every geom except the
pelvis, so the legs occlude the ground as on the robot); the proprioception is read from ``qpos``/``qvel``
(base orientation = the base quaternion, local angular velocity = ``qvel[3:6]``); ``DeployRuntime.step``
returns PD targets, and the torque-limited PD law (``runtime.pd_torque``'s, with the bundle's gains and
limits) runs at every physics step (``model.opt.timestep``, the robot's motor loop in sim) in MuJoCo's
position actuators: the stepping code of the env's native backend (``gaphl.sim.mujoco_pd``: the loop steps a
PD copy of the model it is given, ``loop.model``, one ``mj_step(nstep=decimation)`` per tick, MuJoCo's
auto-reset off). A tick in which MuJoCo raises a warning (a blow-up) leaves a NaN ``qpos``: a fall, never a
silent jump back to ``qpos0``. A fall is
:func:`gaphl.sim.terminations.fallen` on the base height above the terrain (a ray straight down onto the
terrain geoms; nothing under the base: no fall) and the base orientation, or a non-finite ``qpos``.

No JAX here (numpy + mujoco + the runtime).
"""

from __future__ import annotations

import dataclasses
import time

import mujoco
import numpy as np

from gaphl.core import rotations
from gaphl.deploy.runtime import DeployRuntime, Proprio, TickOutput
from gaphl.sim import mujoco_pd, terminations
from gaphl.sim.robot import constants as rc


def joint_qpos_addresses(model: mujoco.MjModel, joint_names) -> np.ndarray:
    """(J,) the ``qpos`` index of each named (hinge) joint."""
    return np.array([model.jnt_qposadr[model.joint(name).id] for name in joint_names])


def control_decimation(ctrl_dt_s: float, physics_dt_s: float) -> int:
    """Physics steps per control tick; ValueError unless ``ctrl_dt_s`` is a whole
    multiple of ``physics_dt_s``."""
    decimation = int(round(ctrl_dt_s / physics_dt_s))
    if decimation < 1 or abs(decimation * physics_dt_s - ctrl_dt_s) > 1e-9:
        raise ValueError(f"ctrl_dt_s {ctrl_dt_s} is not a multiple of the physics step {physics_dt_s}")
    return decimation


def spawn_qpos(model: mujoco.MjModel, joint_names, default_pose_rad, base_z_m: float) -> np.ndarray:
    """(nq,) ``model.qpos0`` with the base at (0, 0, ``base_z_m``) facing +x, upright, and the named joints at
    ``default_pose_rad``."""
    qpos = np.array(model.qpos0, np.float64)
    qpos[:3] = (0.0, 0.0, base_z_m)
    qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    qpos[joint_qpos_addresses(model, joint_names)] = default_pose_rad
    return qpos


class DepthRayCaster:
    """CPU depth camera: one ``mj_multiRay`` per frame from the camera pose (base pose x
    bundle extrinsics)."""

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


@dataclasses.dataclass(frozen=True)
class Tick:
    """What one control tick of :class:`NativeLoop` did."""

    out: TickOutput
    """The runtime's output (PD targets, action, height maps, observations)."""
    depth_m: np.ndarray
    """(H, W) the depth frame the runtime was fed."""
    runtime_s: float
    """Wall time of ``runtime.step`` (s)."""
    fell: bool
    """The robot has fallen after this tick's physics steps (:meth:`NativeLoop.fallen`)."""
    leg_contact: bool = False
    """A thigh or shin touches the terrain after this tick's physics steps
    (:meth:`NativeLoop.leg_on_terrain`)."""


class NativeLoop:
    """The deploy runtime driving native MuJoCo: ``reset(base_z_m)``, then ``tick(command)`` per control
    period.

    ``runtime`` is a :class:`DeployRuntime` (or anything with its ``cfg``, ``intr``, ``state``, ``reset()``
    and ``step(depth, proprio)``); joints are matched to the model by ``runtime.cfg.joint_names``. The fall
    thresholds default to ``gaphl.sim.terminations``'.
    """

    def __init__(self, model: mujoco.MjModel, runtime: DeployRuntime,
                 fall_min_base_height_m: float = terminations.FALL_MIN_BASE_HEIGHT_M,
                 fall_max_tilt_rad: float = terminations.FALL_MAX_TILT_RAD):
        cfg = runtime.cfg
        self.act_of_joint = np.array([model.actuator(name).id for name in cfg.joint_names])
        if len(set(self.act_of_joint.tolist())) != model.nu:
            raise ValueError(f"the model has {model.nu} actuators; the bundle drives "
                             f"{len(self.act_of_joint)}")
        per_actuator = np.zeros((3, model.nu))  # torque limit, kp, kd in actuator order
        per_actuator[:, self.act_of_joint] = (cfg.torque_limit_nm, cfg.kp_nm_per_rad, cfg.kd_nm_s_per_rad)
        model = mujoco_pd.pd_model(model, per_actuator[0])
        mujoco_pd.set_pd_gains(model.actuator_gainprm, model.actuator_biasprm, per_actuator[1],
                               per_actuator[2])
        self.model, self.data, self.runtime = model, mujoco.MjData(model), runtime
        self.fall_min_base_height_m, self.fall_max_tilt_rad = fall_min_base_height_m, fall_max_tilt_rad
        self.joint_qpos = joint_qpos_addresses(model, cfg.joint_names)
        self.joint_dof = np.array([model.jnt_dofadr[model.joint(name).id] for name in cfg.joint_names])
        self.base_id = model.body(rc.BASE_BODY).id
        self.decimation = control_decimation(cfg.ctrl_dt_s, float(model.opt.timestep))
        self.caster = DepthRayCaster(model, runtime, self.base_id)
        self._terrain_group = np.zeros(6, np.uint8)
        self._terrain_group[rc.GEOM_GROUP_TERRAIN] = 1
        self._leg_geoms = np.array([model.geom(name).id for name in rc.LEG_CONTACT_GEOMS])
        self._terrain_geom = model.geom_group == rc.GEOM_GROUP_TERRAIN

    def reset(self, base_z_m: float = rc.STANDING_BASE_HEIGHT_M) -> None:
        """Robot to the spawn pose (:func:`spawn_qpos`, zero velocity), kinematics
        current, runtime state reset."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = spawn_qpos(self.model, self.runtime.cfg.joint_names,
                                       self.runtime.cfg.default_pose_rad,
                                       base_z_m)
        mujoco.mj_forward(self.model, self.data)
        self.runtime.reset()

    def proprio(self, command) -> Proprio:
        """The runtime's measurements of the current state, with the commanded (v_x, v_y, yaw rate)."""
        d = self.data
        return Proprio(command=np.array(command, np.float32),
                       base_ang_vel_rad_s=d.qvel[3:6].astype(np.float32),
                       base_quat_wxyz=d.qpos[3:7].astype(np.float32),
                       joint_pos_rad=d.qpos[self.joint_qpos].astype(np.float32),
                       joint_vel_rad_s=d.qvel[self.joint_dof].astype(np.float32))

    def tick(self, command) -> Tick:
        """One control period: proprio + depth -> ``runtime.step`` -> ``decimation`` PD
        physics steps -> fall check."""
        m, d = self.model, self.data
        proprio = self.proprio(command)
        depth = self.caster.render(d)
        t0 = time.perf_counter()
        out = self.runtime.step(depth, proprio)
        runtime_s = time.perf_counter() - t0
        d.ctrl[self.act_of_joint] = out.q_target_rad  # the PD actuators' targets (gaphl.sim.mujoco_pd)
        warnings = mujoco_pd.warning_count(d)
        mujoco.mj_step(m, d, nstep=self.decimation)
        if mujoco_pd.warning_count(d) > warnings:  # a blow-up (auto-reset is off): a fall, not a reset
            d.qpos[:] = np.nan
        return Tick(out=out, depth_m=depth, runtime_s=runtime_s, fell=self.fallen(),
                    leg_contact=self.leg_on_terrain())

    def leg_on_terrain(self) -> bool:
        """A contact of a thigh or shin geom (``rc.LEG_CONTACT_GEOMS``) with a terrain geom (group
        ``rc.GEOM_GROUP_TERRAIN``) in the current state: stage 04's leg contact."""
        pairs = self.data.contact.geom[:self.data.ncon]
        leg, terrain = np.isin(pairs, self._leg_geoms), self._terrain_geom[pairs]
        return bool(np.any((leg[:, 0] & terrain[:, 1]) | (leg[:, 1] & terrain[:, 0])))

    def base_height_above_terrain_m(self) -> float:
        """Distance from the base straight down to the terrain geoms (m); ``inf`` when nothing is under it."""
        geomid = np.zeros(1, np.int32)
        dist = mujoco.mj_ray(self.model, self.data, self.data.qpos[:3].copy(), np.array([0.0, 0.0, -1.0]),
                             self._terrain_group, 1, self.base_id, geomid)
        return dist if dist >= 0 else np.inf

    def fallen(self) -> bool:
        """A non-finite ``qpos``, or :func:`terminations.fallen` on the base height and orientation."""
        if not np.all(np.isfinite(self.data.qpos)):
            return True
        gravity = rotations.projected_gravity(self.data.qpos[3:7])
        return bool(terminations.fallen(self.base_height_above_terrain_m(), gravity,
                                        self.fall_min_base_height_m,
                                        self.fall_max_tilt_rad))
