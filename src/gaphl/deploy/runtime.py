"""The 50 Hz reference runtime: numpy + onnxruntime, no JAX in this module.

One tick (every ``ctrl_dt_s`` = 20 ms) takes a depth frame and proprioception and returns PD targets:

1. raw height map + mask from the depth frame (``gaphl.perception.camera.depth_to_heightmap``, the function
   the dataset stage uses, called on numpy arrays), using the base orientation from the IMU;
2. U-Net (ONNX) -> reconstructed height map (25, 17), metres, ``terrain_z - base_z``;
3. ``o_pro`` (106,) assembled from the proprioception, the previous action and the gait clock *before* this
   tick's action (the env's order: the observation at t carries a_{t-1} and the phase after a_{t-1});
   ``o_his`` = the last ``history_length`` o_pro frames, oldest first, including the current one;
4. policy (ONNX, normalization inside) on raw ``(o_his, height, o_pro)`` -> action (32,);
5. gait post-processing of ``action[31]`` (scale, clip, moving average) and the phase advance;
6. PD targets ``q_target = default_pose + action_scale * action[:31]`` (the PD law itself runs at the
   physics / motor rate outside: :func:`pd_torque`).

At reset (``initial_state``) the history is filled with the first o_pro, the previous action is zero, the
phase 0 and the filter buffer holds the nominal frequency.

Note: ``gaphl.perception.camera`` currently imports jax at module level (its functions pick numpy or jax by
input type); the runtime calls only its numpy path.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from gaphl.core import layout, rotations
from gaphl.deploy.bundle import DeployConfig, load_bundle
from gaphl.sim import control


@dataclasses.dataclass(frozen=True)
class Proprio:
    """Robot measurements of one tick (joint order = DeployConfig.joint_names)."""

    command: np.ndarray
    """(3,) commanded (v_x m/s, v_y m/s, yaw rate rad/s)."""
    base_ang_vel_rad_s: np.ndarray
    """(3,) gyro, base (IMU) frame."""
    base_quat_wxyz: np.ndarray
    """(4,) base orientation in the world (IMU), MuJoCo (w, x, y, z)."""
    joint_pos_rad: np.ndarray
    """(31,) measured joint positions."""
    joint_vel_rad_s: np.ndarray
    """(31,) measured joint velocities."""


@dataclasses.dataclass(frozen=True)
class RuntimeState:
    """Everything carried from one tick to the next."""

    history: np.ndarray
    """(H, 106) last o_pro frames, oldest first (empty (0, 106) before the first tick)."""
    prev_action: np.ndarray
    """(32,) last policy action (policy space)."""
    phase: float
    """Global gait phase in [0, 1) (left leg; right = phase + 0.5)."""
    gait_frequency_hz: float
    """Filtered gait frequency that produced ``phase`` (the f of the gait observation)."""
    gait_buffer_hz: np.ndarray
    """(N,) clipped frequencies of the last N ticks, oldest first (moving-average filter)."""
    tick: int


@dataclasses.dataclass(frozen=True)
class TickOutput:
    q_target_rad: np.ndarray
    """(31,) PD position targets."""
    action: np.ndarray
    """(32,) raw policy action."""
    height_m: np.ndarray
    """(25, 17) U-Net height map."""
    raw_height_m: np.ndarray
    """(25, 17) raw camera height map (0 in holes)."""
    mask: np.ndarray
    """(25, 17) bool, raw map validity."""
    o_pro: np.ndarray
    """(106,) the observation fed this tick."""
    o_his: np.ndarray
    """(H * 106,) the history fed this tick, oldest first."""
    timings_s: dict
    """Wall time per part of the tick: heightmap, unet, policy, total."""


# ---------------------------------------------------------------------------------------------------------
# Pure numpy pieces (tested against gaphl.sim.gait / the env)
# ---------------------------------------------------------------------------------------------------------
# world (0, 0, -1) in the base frame; the name stays for callers
projected_gravity = rotations.projected_gravity


def initial_state(cfg: DeployConfig) -> RuntimeState:
    """State at reset: empty history (filled by the first tick), zero action, phase 0, nominal frequency."""
    f0 = cfg.gait_nominal_frequency_hz
    return RuntimeState(
        history=np.zeros((0, cfg.o_pro_dim), np.float32),
        prev_action=np.zeros(len(cfg.joint_names) + 1, np.float32),
        phase=0.0,
        gait_frequency_hz=f0,
        gait_buffer_hz=np.full(cfg.gait_filter_window, f0, np.float32),
        tick=0,
    )


def assemble_o_pro(cfg: DeployConfig, proprio: Proprio, prev_action: np.ndarray, gait_frequency_hz: float,
                   phase: float) -> np.ndarray:
    """o_pro (106,) = per-segment ``scale * [command, ang vel, gravity, q - default, qd,
    a_{t-1}, (f, sin, cos)]``."""
    ang = 2.0 * np.pi * phase
    parts = {
        "command": proprio.command,
        "base_ang_vel": proprio.base_ang_vel_rad_s,
        "projected_gravity": rotations.projected_gravity(np.asarray(proprio.base_quat_wxyz, np.float64)),
        "joint_pos_minus_default": np.asarray(proprio.joint_pos_rad) - np.asarray(cfg.default_pose_rad),
        "joint_vel": proprio.joint_vel_rad_s,
        "previous_action": prev_action,
        "gait": (np.array([gait_frequency_hz, np.sin(ang), np.cos(ang)]) if cfg.gait_clock_observed
                 else np.zeros(3)),
    }
    scales = dict(zip(cfg.o_pro_segment_names, cfg.o_pro_segment_scales, strict=True))
    scaled = {name: np.float32(scales[name]) * np.asarray(v, np.float32) for name, v in parts.items()}
    o_pro_layout = tuple(zip(cfg.o_pro_segment_names, cfg.o_pro_segment_sizes, strict=True))
    return layout.assemble(o_pro_layout, scaled).astype(np.float32)


def push_history(history: np.ndarray, o_pro: np.ndarray, history_length: int) -> np.ndarray:
    """Append ``o_pro`` to the (h, D) history (oldest first) and keep the last H; an empty history is filled
    with H copies of ``o_pro`` (the reset convention)."""
    if history.shape[0] == 0:
        return np.repeat(o_pro[None], history_length, axis=0)
    return np.concatenate([history[1:], o_pro[None]], axis=0)


def post_process_gait(cfg: DeployConfig, action_f: float, buffer_hz: np.ndarray, phase: float
                      ) -> tuple[float, float, np.ndarray]:
    """numpy twin of ``gaphl.sim.gait.process_gait_action``: scale, clip, moving average, phase advance.

    Returns (new_phase, filtered_frequency_hz, new_buffer (N,)).
    """
    a_f = float(action_f) if cfg.gait_action_enabled else 0.0
    f_raw = cfg.gait_nominal_frequency_hz + cfg.gait_frequency_scale_hz * a_f
    f_clip = float(np.clip(f_raw, cfg.gait_frequency_min_hz, cfg.gait_frequency_max_hz))
    buffer_hz = np.concatenate([buffer_hz[1:], np.array([f_clip], np.float32)]).astype(np.float32)
    f_hz = float(np.mean(buffer_hz))
    return float(np.mod(phase + cfg.ctrl_dt_s * f_hz, 1.0)), f_hz, buffer_hz


def action_to_targets(cfg: DeployConfig, action: np.ndarray) -> np.ndarray:
    """Joint PD targets (31,) = default_pose + action_scale * action[:31]."""
    n = len(cfg.joint_names)
    return (np.asarray(cfg.default_pose_rad, np.float32)
            + np.asarray(cfg.action_scale_rad, np.float32) * np.asarray(action[:n], np.float32))


def pd_torque(cfg: DeployConfig, q_target_rad: np.ndarray, q_rad: np.ndarray,
              qd_rad_s: np.ndarray) -> np.ndarray:
    """Torque-limited PD (31,) with the bundle's gains: ``gaphl.sim.control.pd_torque``, the env's law."""
    return control.pd_torque(np.asarray(q_rad), np.asarray(qd_rad_s), np.asarray(q_target_rad),
                             np.asarray(cfg.kp_nm_per_rad), np.asarray(cfg.kd_nm_s_per_rad),
                             np.asarray(cfg.torque_limit_nm))


def camera_intrinsics(cfg: DeployConfig):
    """gaphl.perception.camera.CameraIntrinsics from the bundle (pit carving included)."""
    from gaphl.perception.camera import CameraIntrinsics

    return CameraIntrinsics(fx_px=cfg.camera_fx_px, fy_px=cfg.camera_fy_px, cx_px=cfg.camera_cx_px,
                            cy_px=cfg.camera_cy_px, width_px=cfg.camera_width_px,
                            height_px=cfg.camera_height_px,
                            carve_below_camera_m=cfg.camera_carve_below_camera_m)


# ---------------------------------------------------------------------------------------------------------
# The runtime
# ---------------------------------------------------------------------------------------------------------
class DeployRuntime:
    """ONNX sessions + state. ``step(depth, proprio)`` once per ``ctrl_dt_s``;
    ``reset()`` before an episode."""

    def __init__(self, bundle_dir: str | os.PathLike, precision: str = "fp32", num_threads: int = 1,
                 verify_checksums: bool = True):
        import onnxruntime as ort

        from gaphl.perception import camera

        if precision not in ("fp32", "fp16"):
            raise ValueError(f"precision={precision!r}; use 'fp32' or 'fp16'")
        self.bundle_dir = Path(bundle_dir)
        self.cfg = load_bundle(bundle_dir, verify_checksums=verify_checksums)
        cfg = self.cfg
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = num_threads
        opts.inter_op_num_threads = 1
        pol = cfg.policy_onnx if precision == "fp32" else cfg.policy_fp16_onnx
        un = cfg.unet_onnx if precision == "fp32" else cfg.unet_fp16_onnx
        self.policy = ort.InferenceSession(str(self.bundle_dir / pol), opts,
                                           providers=["CPUExecutionProvider"])
        self.unet = ort.InferenceSession(str(self.bundle_dir / un), opts, providers=["CPUExecutionProvider"])
        self._depth_to_heightmap = camera.depth_to_heightmap
        self.intr = camera_intrinsics(cfg)
        self.cam_pos_base_m = np.asarray(cfg.camera_pos_in_base_m, np.float32)
        self.cam_mat_base = np.asarray(cfg.camera_rot_in_base, np.float32).reshape(3, 3)
        self.state = initial_state(cfg)

    def reset(self) -> None:
        self.state = initial_state(self.cfg)

    def reconstruct(self, depth_m: np.ndarray,
                    base_quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth (H, W) -> (height_m (25, 17) from the U-Net, raw (25, 17), mask (25, 17) bool)."""
        depth_m = np.asarray(depth_m, np.float32)
        if not np.all(np.isfinite(depth_m)):
            raise ValueError("depth frame contains NaN/inf; invalid pixels must be 0 (RealSense convention)")
        raw, mask = self._depth_to_heightmap(depth_m, self.intr, self.cam_pos_base_m, self.cam_mat_base,
                                             np.asarray(base_quat_wxyz, np.float32))
        raw = np.asarray(raw, np.float32)
        mask = np.asarray(mask, bool)
        n_raw, n_mask = self.cfg.unet_input_names
        (height,) = self.unet.run(None, {n_raw: raw[None], n_mask: mask[None].astype(np.float32)})
        return height[0], raw, mask

    def step(self, depth_m: np.ndarray, proprio: Proprio) -> TickOutput:
        """One 20 ms tick. Updates ``self.state``; returns the PD targets and diagnostics."""
        t0 = time.perf_counter()
        height, raw, mask = self.reconstruct(depth_m, proprio.base_quat_wxyz)
        t1 = time.perf_counter()
        out = self.act(height, proprio)
        t2 = time.perf_counter()
        timings = {"heightmap_unet": t1 - t0, "policy": t2 - t1, "total": t2 - t0}
        return dataclasses.replace(out, raw_height_m=raw, mask=mask, timings_s=timings)

    def act(self, height_m: np.ndarray, proprio: Proprio) -> TickOutput:
        """The policy half of a tick, from a (25, 17) height map (e.g. ground truth in tests)."""
        cfg, s = self.cfg, self.state
        o_pro = assemble_o_pro(cfg, proprio, s.prev_action, s.gait_frequency_hz, s.phase)
        history = push_history(s.history, o_pro, cfg.history_length)
        n_his, n_height, n_pro = cfg.policy_input_names
        feeds = {n_his: history.reshape(1, -1), n_height: np.asarray(height_m, np.float32).reshape(1, -1),
                 n_pro: o_pro[None]}
        (action,) = self.policy.run(None, feeds)
        action = action[0].astype(np.float32)
        if not np.all(np.isfinite(action)):
            raise FloatingPointError(f"policy output is not finite at tick {s.tick}: {action}")
        phase, f_hz, buffer_hz = post_process_gait(cfg, action[-1], s.gait_buffer_hz, s.phase)
        self.state = RuntimeState(history=history, prev_action=action, phase=phase, gait_frequency_hz=f_hz,
                                  gait_buffer_hz=buffer_hz, tick=s.tick + 1)
        return TickOutput(q_target_rad=action_to_targets(cfg, action), action=action,
                          height_m=np.asarray(height_m),
                          raw_height_m=np.zeros(0), mask=np.zeros(0, bool), o_pro=o_pro,
                          o_his=history.reshape(-1), timings_s={})
