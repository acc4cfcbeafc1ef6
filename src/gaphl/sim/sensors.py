"""The env's sensors (pure JAX, one env): the observation dict of ``gaphl.sim.observations`` read off the
physics state and the measured quantities, its noisy copies and the proprio history.

``o_pro`` and ``o_pri`` are assembled by their layouts (``O.O_PRO_LAYOUT``, ``O.O_PRI_LAYOUT``); the gait
signals are zero without the gait clock (``EnvConfig.gait_clock_enabled`` False).

Noise: ``o_pro_noisy`` = ``o_pro`` + Gaussian noise per entry (std per part, :func:`o_pro_noise_std`: base
angular velocity, projected gravity, joint positions and velocities; command, previous action and gait
signals are exact). ``height_noisy`` = ``height_gt`` + the episode's constant vertical offset
(:func:`episode_height_offset_m`, a camera calibration error) + Gaussian noise per cell; a dropped cell
(probability ``height_dropout_prob``) reads the flat-ground value -STANDING_BASE_HEIGHT_M. With
``EnvConfig.observation_noise_enabled`` False both are the clean values and the offset is 0.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core.rotations import quat_rotate_inv
from gaphl.sim import gait
from gaphl.sim import observations as O
from gaphl.sim.robot import constants as rc

if TYPE_CHECKING:
    from gaphl.sim.env import EnvConfig


def observe(data, info: dict, height_gt: jnp.ndarray, torque: jnp.ndarray, joint_acc: jnp.ndarray,
            foot_force: jnp.ndarray, foot_height: jnp.ndarray, base_height: jnp.ndarray, key: jax.Array, *,
            joint_qpos_adr: np.ndarray, joint_dof_adr: np.ndarray, default_pose_rad: jnp.ndarray,
            cfg: EnvConfig) -> tuple[dict[str, jnp.ndarray], jnp.ndarray]:
    """(observation dict, the new history (H, 106)) of one env: ``data`` (mjx) and ``info`` give the
    proprio parts, the rest the privileged ones (torque N m, joint acc rad/s^2, foot force (2, 3) N, foot
    height (2,) m, base height () m) and ``height_gt`` (425,); ``key`` draws the noise."""
    quat = data.qpos[3:7]
    q = data.qpos[joint_qpos_adr]
    qd = data.qvel[joint_dof_adr]
    ang_vel = data.qvel[3:6]
    gravity = quat_rotate_inv(quat, jnp.array([0.0, 0.0, -1.0]))
    gait_sig = gait.gait_signals(info["gait_phase"], info["gait_frequency_hz"])
    if not cfg.gait_clock_enabled:
        gait_sig = jnp.zeros(3)
    o_pro = O.assemble(O.O_PRO_LAYOUT, {
        "command": info["command"], "base_ang_vel": ang_vel, "projected_gravity": gravity,
        "joint_pos_minus_default": q - default_pose_rad, "joint_vel": qd,
        "previous_action": info["prev_action"], "gait": gait_sig}, jnp.concatenate)
    o_pri = O.assemble(O.O_PRI_LAYOUT, {
        "base_lin_vel": quat_rotate_inv(quat, data.qvel[0:3]), "joint_torque": torque, "joint_acc": joint_acc,
        "foot_force": foot_force, "foot_height": foot_height, "base_height": base_height}, jnp.concatenate)
    o_pro_noisy, height_noisy = add_noise(key, o_pro, height_gt, info["height_offset_m"], cfg)
    history = jnp.concatenate([info["history"][1:], o_pro_noisy[None]], axis=0)
    obs = {"o_pro": o_pro, "o_pro_noisy": o_pro_noisy, "o_pri": o_pri, "height_gt": height_gt,
           "height_noisy": height_noisy, "o_his": history.reshape(-1)}
    return obs, history


# ------------------------------------------------------------------------------------------------------ noise
def o_pro_noise_std(cfg: EnvConfig) -> np.ndarray:
    """(106,) float32 Gaussian std per ``o_pro`` entry (``O.O_PRO_LAYOUT`` units), 0 on the exact parts."""
    sd = np.zeros(O.O_PRO_SIZE, np.float32)
    sl = O.O_PRO_SLICES
    sd[sl["base_ang_vel"]] = cfg.noise_ang_vel_rad_s
    sd[sl["projected_gravity"]] = cfg.noise_gravity
    sd[sl["joint_pos_minus_default"]] = cfg.noise_joint_pos_rad
    sd[sl["joint_vel"]] = cfg.noise_joint_vel_rad_s
    return sd


def episode_height_offset_m(key: jax.Array, cfg: EnvConfig) -> jnp.ndarray:
    """The episode's constant height-map offset (), m: U(+-``noise_height_offset_m``), 0 without noise."""
    if not cfg.observation_noise_enabled:
        return jnp.float32(0.0)
    return jax.random.uniform(key, (), minval=-1.0, maxval=1.0) * cfg.noise_height_offset_m


def add_noise(key: jax.Array, o_pro: jnp.ndarray, height_gt: jnp.ndarray, height_offset_m: jnp.ndarray,
              cfg: EnvConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(``o_pro_noisy`` (106,), ``height_noisy`` (425,)) of one step's clean observations."""
    k = jax.random.split(key, 4)
    if not cfg.observation_noise_enabled:
        return o_pro, height_gt
    o_pro_noisy = o_pro + jnp.asarray(o_pro_noise_std(cfg)) * jax.random.normal(k[0], o_pro.shape)
    drop = jax.random.uniform(k[1], height_gt.shape) < cfg.height_dropout_prob
    height_noisy = height_gt + height_offset_m + cfg.noise_height_m * jax.random.normal(k[2], height_gt.shape)
    return o_pro_noisy, jnp.where(drop, -rc.STANDING_BASE_HEIGHT_M, height_noisy)


__all__ = ["add_noise", "episode_height_offset_m", "o_pro_noise_std", "observe"]
