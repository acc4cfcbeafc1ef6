"""Velocity commands (vx, vy in m/s in the yaw frame, yaw rate in rad/s), pure JAX: their ranges under the
command curriculum, the draw at reset and every ``command_resample_s``, and the stand-command test.

A drawn command is uniform in the ranges of :func:`command_ranges`, and zero (stand still) with probability
``EnvConfig.standing_fraction``. With ``EnvConfig.heading_command`` (IsaacLab's ``UniformVelocityCommand``
with ``heading_command=True``, ``rel_heading_envs=1.0``: ``isaaclab_tasks/.../locomotion/velocity/
velocity_env_cfg.py``) a target heading is drawn with it and the yaw-rate component is, at every control step,
the P controller ``clip(heading_control_stiffness * wrap(target - yaw), yaw range)``
(:func:`steer_to_heading`): the robot turns to a heading, then walks straight, so the distance it covers grows
with the episode as the terrain curriculum's rule assumes (a constant yaw rate walks a circle of radius v /
w).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from gaphl.core.rotations import wrap_to_pi

if TYPE_CHECKING:
    from gaphl.sim.env import EnvConfig


def command_ranges(cfg: EnvConfig, progress) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(low (3,), high (3,)) of the command ranges at curriculum ``progress`` in [0, 1] (vx, vy, yaw): the
    full ranges without ``command_curriculum``, else interpolated from the ``command_easy_*`` ranges."""
    lo = jnp.array([cfg.command_vx_m_s[0], cfg.command_vy_m_s[0], cfg.command_yaw_rad_s[0]])
    hi = jnp.array([cfg.command_vx_m_s[1], cfg.command_vy_m_s[1], cfg.command_yaw_rad_s[1]])
    if not cfg.command_curriculum:
        return lo, hi
    easy_lo = jnp.array([cfg.command_easy_vx_m_s[0], cfg.command_easy_vy_m_s[0],
                         cfg.command_easy_yaw_rad_s[0]])
    easy_hi = jnp.array([cfg.command_easy_vx_m_s[1], cfg.command_easy_vy_m_s[1],
                         cfg.command_easy_yaw_rad_s[1]])
    p = jnp.clip(jnp.asarray(progress, jnp.float32), 0.0, 1.0)
    return easy_lo + p * (lo - easy_lo), easy_hi + p * (hi - easy_hi)


def sample_command(key: jax.Array, cfg: EnvConfig, progress=1.0) -> jnp.ndarray:
    """One command (3,) at curriculum ``progress``: uniform in the ranges, zero with ``standing_fraction``."""
    k = jax.random.split(key, 4)
    lo, hi = command_ranges(cfg, progress)
    cmd = jax.random.uniform(k[0], (3,), minval=lo, maxval=hi)
    stand = jax.random.uniform(k[1]) < cfg.standing_fraction
    return jnp.where(stand, 0.0, cmd)


def sample_heading_rad(key: jax.Array) -> jnp.ndarray:
    """A target heading () uniform in [-pi, pi) (IsaacLab's ``ranges.heading``), rad."""
    return jax.random.uniform(key, (), minval=-jnp.pi, maxval=jnp.pi)


def steer_to_heading(command: jnp.ndarray, heading_target_rad, yaw_rad, cfg: EnvConfig, progress=1.0,
                     active=True) -> jnp.ndarray:
    """``command`` (3,) with its yaw rate from the heading controller when ``cfg.heading_command`` and
    ``active`` (traced bool: not a fixed command) and the command moves (a stand command, all zero, stays
    zero): ``clip(cfg.heading_control_stiffness * wrap(target - yaw), yaw range at progress)``. Unchanged
    otherwise."""
    if not cfg.heading_command:
        return command
    lo, hi = command_ranges(cfg, progress)
    error = wrap_to_pi(jnp.asarray(heading_target_rad) - jnp.asarray(yaw_rad))
    yaw_rate = jnp.clip(cfg.heading_control_stiffness * error, lo[2], hi[2])
    moving = jnp.any(command[:2] != 0.0)
    return jnp.where(jnp.asarray(active) & moving, command.at[2].set(yaw_rate), command)


def follow_heading(key: jax.Array, redraw, command: jnp.ndarray, heading_target_rad, yaw_rad, cfg: EnvConfig,
                   progress=1.0, active=True) -> tuple[jnp.ndarray, jnp.ndarray]:
    """One control step of the heading command: a new target from ``key`` where ``redraw`` (traced bool: a
    command was drawn), then :func:`steer_to_heading` -> (command, target). Without
    ``cfg.heading_command`` (the paper's preset) both come back unchanged and nothing is drawn."""
    if not cfg.heading_command:
        return command, jnp.asarray(heading_target_rad, jnp.float32)
    target = jnp.where(redraw, sample_heading_rad(key), heading_target_rad)
    return steer_to_heading(command, target, yaw_rad, cfg, progress, active), target


def is_standing(command: jnp.ndarray, threshold: float) -> jnp.ndarray:
    """Bool (): a stand command, |v_cmd_xy| and |yaw rate| both below ``threshold``
    (``EnvConfig.standing_speed_threshold``)."""
    return (jnp.linalg.norm(command[:2]) < threshold) & (jnp.abs(command[2]) < threshold)


__all__ = ["command_ranges", "follow_heading", "is_standing", "sample_command", "sample_heading_rad",
           "steer_to_heading", "wrap_to_pi"]
