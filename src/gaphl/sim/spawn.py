"""Where an episode starts (pure JAX, one env): the spawn heading and position on the tile, the base pose
above the terrain there, and the initial joint pose.

A generated episode spawns at a uniform yaw in [-pi, pi) and uniform xy within ``EnvConfig.spawn_xy_noise_m``
of the tile centre, with ``EnvConfig.initial_joint_noise_rad`` of uniform joint noise (when randomization is
on); a fixed episode (``reset_with_terrain``: the eval) spawns at the origin with its given yaw and the
default pose.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gaphl.sim.robot import constants as rc

SPAWN_CLEARANCE_M = 0.01
"""The base spawns this far above its standing height over the terrain under it."""


def spawn_yaw_xy(k_yaw: jax.Array, k_xy: jax.Array, fixed: jnp.ndarray, yaw_rad, xy_noise_m: float
                 ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(yaw (), rad; spawn xy (2,), m): random, or where ``fixed`` ``yaw_rad`` (None: 0) at the origin."""
    yaw_random = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
    yaw_rad = jnp.where(fixed, jnp.float32(0.0) if yaw_rad is None else yaw_rad, yaw_random)
    spawn_xy = jax.random.uniform(k_xy, (2,), minval=-xy_noise_m, maxval=xy_noise_m)
    return yaw_rad, jnp.where(fixed, 0.0, spawn_xy)


def base_pose(spawn_xy: jnp.ndarray, yaw_rad: jnp.ndarray, ground_z_m: jnp.ndarray
              ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(base position (3,), m; base quaternion (4,), wxyz): standing height (plus ``SPAWN_CLEARANCE_M``) over
    the ground at ``spawn_xy``, heading ``yaw_rad``, upright."""
    base_pos = jnp.concatenate([spawn_xy, (ground_z_m + rc.STANDING_BASE_HEIGHT_M + SPAWN_CLEARANCE_M)[None]])
    quat = jnp.array([jnp.cos(yaw_rad / 2), 0.0, 0.0, jnp.sin(yaw_rad / 2)])
    return base_pos, quat


def initial_joint_pos_rad(key: jax.Array, default_pose_rad: jnp.ndarray, fixed: jnp.ndarray, noise_rad: float,
                          enabled: bool) -> jnp.ndarray:
    """(31,) joint positions: the default pose, plus U(+-``noise_rad``) per joint when ``enabled`` and not
    ``fixed``."""
    if not enabled:
        return default_pose_rad
    noise = jax.random.uniform(key, default_pose_rad.shape, minval=-1.0, maxval=1.0) * noise_rad
    return default_pose_rad + jnp.where(fixed, 0.0, noise)


__all__ = ["SPAWN_CLEARANCE_M", "base_pose", "initial_joint_pos_rad", "spawn_yaw_xy"]
