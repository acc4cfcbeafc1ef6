"""Contact and foothold sensing of one env (pure JAX): what GaphlEnv reads off the stepped physics and the
terrain.

| function | gives |
| --- | --- |
| :func:`contact_forces` | world contact force on each foot (decoded from the constraint forces) and the undesired-contact count |
| :func:`feet_kinematics` | foot site positions, linear and angular velocities, yaw |
| :func:`foot_height` | sole height above the terrain under each foot |
| :func:`hold_dist_sq` | distance of each foot to its tread centre and whether an edge is in reach (``rewards.feet_hold``) |
| :func:`sole_grid`, :func:`sole_unevenness` | 3 x 3 sole sample points; the depth below the highest one (``r_D``) |

The lookup tables (geom -> foot, geom -> undesired index) are built once from the model (``model_ids``).
"""  # noqa: E501 (markdown table rows cannot wrap)

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc


def contact_forces(data, foot_of_geom: np.ndarray, undesired_of_geom: np.ndarray, num_undesired: int
                   ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(foot force (2, 3) world, on the robot, N; undesired contact count ()) of an mjx ``data`` with
    pyramidal cones and condim-3 contacts. ``foot_of_geom`` (ngeom,): 0 left, 1 right, -1 other;
    ``undesired_of_geom`` (ngeom,): index among the ``num_undesired`` undesired geoms, -1 other."""
    c = data._impl.contact
    efc = data._impl.efc_force
    addr = c.efc_address
    valid = addr >= 0
    a = jnp.where(valid, addr, 0)
    p = efc[a[:, None] + jnp.arange(4)[None, :]]  # (C, 4) pyramid
    fn = jnp.sum(p, axis=-1)
    ft1 = (p[:, 0] - p[:, 1]) * c.friction[:, 0]
    ft2 = (p[:, 2] - p[:, 3]) * c.friction[:, 1]
    f_local = jnp.stack([fn, ft1, ft2], axis=-1) * valid[:, None]
    f_world = jnp.einsum("ci,cij->cj", f_local, c.frame)  # force of geom1 on geom2
    g1, g2 = c.geom[:, 0], c.geom[:, 1]
    foot2 = jnp.asarray(foot_of_geom)[g2]
    foot1 = jnp.asarray(foot_of_geom)[g1]
    force = jnp.zeros((2, 3))
    for f in range(2):
        w = (foot2 == f).astype(jnp.float32) - (foot1 == f).astype(jnp.float32)
        force = force.at[f].set(jnp.sum(w[:, None] * f_world, axis=0))
    active = valid & (c.dist < 0.0)
    und = jnp.maximum(jnp.asarray(undesired_of_geom)[g1], jnp.asarray(undesired_of_geom)[g2])
    mask = active & (und >= 0)
    hit = jnp.zeros(num_undesired).at[jnp.where(mask, und, 0)].max(mask.astype(jnp.float32))
    return force, jnp.sum(hit)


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


__all__ = ["contact_forces", "feet_kinematics", "foot_height", "hold_dist_sq", "sole_grid", "sole_unevenness"]
