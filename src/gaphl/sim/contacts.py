"""Contact and foothold sensing of one env (pure JAX): what GaphlEnv reads off the stepped physics and the
terrain.

| function | gives |
| --- | --- |
| :func:`contact_forces` | world contact force on each foot and the undesired-contact count, from ``cfrc_ext`` |
| :func:`feet_kinematics` | foot site positions, linear and angular velocities, yaw |
| :func:`foot_height` | sole height above the terrain under each foot |
| :func:`hold_dist_sq` | distance of each foot to its tread centre and whether an edge is in reach (``rewards.feet_hold``) |
| :func:`sole_grid`, :func:`sole_unevenness` | 3 x 3 sole sample points; the depth below the highest one (``r_D``) |

The body ids (feet, undesired-contact bodies) are looked up once from the model (``model_ids``).
"""  # noqa: E501 (markdown table rows cannot wrap)

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc

UNDESIRED_CONTACT_FORCE_N = 1.0
"""An undesired-contact body (thigh, shin) touches something when its external force exceeds this, N."""


def contact_forces(cfrc_ext: jnp.ndarray, foot_bodies: np.ndarray, undesired_bodies: np.ndarray
                   ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(foot force (2, 3) world, on the robot, N; undesired contact count ()) from ``cfrc_ext`` (nbody, 6):
    the external spatial force on each body ([torque, force], world orientation), which both physics
    backends compute (``native.require_cfrc_ext``). A foot's force is the sum of its contact forces (feet
    carry no applied force); an undesired body (one geom each, ``model_ids.UNDESIRED_CONTACT_GEOMS``) counts
    when its force exceeds ``UNDESIRED_CONTACT_FORCE_N``."""
    foot_force = cfrc_ext[jnp.asarray(foot_bodies), 3:6]
    undesired = jnp.linalg.norm(cfrc_ext[jnp.asarray(undesired_bodies), 3:6], axis=-1)
    return foot_force, jnp.sum(undesired > UNDESIRED_CONTACT_FORCE_N).astype(jnp.float32)


def feet_kinematics(data, foot_sites: np.ndarray, foot_bodies: np.ndarray, base_body: int):
    """Foot site positions (2, 3), linear (2, 3) and angular (2, 3) world velocities, foot yaw (2,)."""
    pos = data.site_xpos[foot_sites]
    cvel = data.cvel[foot_bodies]  # (2, 6) [rot, lin] at subtree_com of the root
    ang = cvel[:, :3]
    lin = cvel[:, 3:] + jnp.cross(ang, pos - data.subtree_com[base_body][None])
    mat = data.site_xmat[foot_sites].reshape(2, 3, 3)
    yaw = jnp.arctan2(mat[:, 1, 0], mat[:, 0, 0])
    return pos, lin, ang, yaw


def foot_height(local: T.Terrain, foot_pos: jnp.ndarray) -> jnp.ndarray:
    """(2,) foot sole height above the terrain under it."""
    return foot_pos[:, 2] - T.terrain_height_at(local, foot_pos[:, :2])


def hold_dist_sq(local: T.Terrain, foot_xy: jnp.ndarray, search_m: float, search_points: int,
                 edge_height_m: float
                 ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(2,) squared distance of each foot to its tread centre (see rewards.feet_hold) and (2,) 1.0 where a
    terrain edge (a height step > ``edge_height_m``) lies within ``search_m`` of the foot (``search_points``
    per direction)."""
    s = jnp.linspace(search_m / search_points, search_m, search_points)
    dirs = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    pts = foot_xy[:, None, None, :] + dirs[None, :, None, :] * s[None, None, :, None]  # (2, 4, S, 2)
    h = T.terrain_height_at(local, pts)
    h0 = T.terrain_height_at(local, foot_xy)  # (2,)
    edge = jnp.abs(h - h0[:, None, None]) > edge_height_m
    first = jnp.where(edge, s[None, None, :], search_m)
    d = jnp.min(first, axis=-1)  # (2, 4): +x, -x, +y, -y
    off_x = (d[:, 0] - d[:, 1]) / 2
    off_y = (d[:, 2] - d[:, 3]) / 2
    return off_x ** 2 + off_y ** 2, jnp.any(edge, axis=(1, 2)).astype(jnp.float32)


def sole_grid() -> np.ndarray:
    """(9, 2) sole sample points in the foot frame (3 x 3 over the sole rectangle, inset 1 cm)."""
    hx, hy = rc.SOLE_LENGTH_M / 2 - 0.01, rc.SOLE_WIDTH_M / 2 - 0.01
    xs, ys = np.meshgrid([-hx, 0.0, hx], [-hy, 0.0, hy], indexing="ij")
    return np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(np.float32)


def sole_unevenness(local: T.Terrain, foot_xy: jnp.ndarray, foot_yaw: jnp.ndarray, sole_points: np.ndarray
                    ) -> jnp.ndarray:
    """(2,) r_D: sum over the ``sole_points`` (``sole_grid``) of the depth below the
    highest (each clipped at 0.2 m)."""
    o = jnp.asarray(sole_points)
    c, s = jnp.cos(foot_yaw)[:, None], jnp.sin(foot_yaw)[:, None]
    px = foot_xy[:, None, 0] + c * o[None, :, 0] - s * o[None, :, 1]
    py = foot_xy[:, None, 1] + s * o[None, :, 0] + c * o[None, :, 1]
    h = T.terrain_height_at(local, jnp.stack([px, py], axis=-1))  # (2, 9)
    return jnp.sum(jnp.clip(jnp.max(h, axis=-1, keepdims=True) - h, 0.0, 0.2), axis=-1)


__all__ = ["UNDESIRED_CONTACT_FORCE_N", "contact_forces",
           "feet_kinematics", "foot_height", "hold_dist_sq", "sole_grid", "sole_unevenness"]
