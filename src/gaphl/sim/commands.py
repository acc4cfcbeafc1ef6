"""Velocity commands (vx, vy in m/s in the yaw frame, yaw rate in rad/s), pure JAX: their ranges under the
command curriculum, the draw at reset and every ``command_resample_s``, and the stand-command test.

A drawn command is uniform in the ranges of :func:`command_ranges`, and zero (stand still) with probability
``EnvConfig.standing_fraction``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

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


def is_standing(command: jnp.ndarray, threshold: float) -> jnp.ndarray:
    """Bool (): a stand command, |v_cmd_xy| and |yaw rate| both below ``threshold``
    (``EnvConfig.standing_speed_threshold``)."""
    return (jnp.linalg.norm(command[:2]) < threshold) & (jnp.abs(command[2]) < threshold)


__all__ = ["command_ranges", "is_standing", "sample_command"]
