"""The egocentric height-map grid shared by terrain (ground truth), camera (raw map), U-Net and policy.

The paper's patch: 1.2 m (forward, base x) x 0.8 m (lateral, base y) at 5 cm -> 25 x 17 = 425 cells.
The grid is gravity-aligned and rotated by the base *yaw* only (roll/pitch do not tilt it).

Array convention (everyone uses it): a height map is an array of shape ``HEIGHTMAP_SHAPE = (25, 17)``
indexed ``[ix, iy]``; ``ix`` runs along base-yaw x from back (-0.6 m) to front (+0.6 m), ``iy`` along base-yaw
y from right (-0.4 m) to left (+0.4 m). Flattened vectors (425,) use C order of that array.

Value convention: ``terrain_z_world(cell) - base_z_world`` in metres (negative, about -0.84 m standing on
flat ground), so the same quantity is measurable on the real robot from the camera alone. What the policy,
the U-Net and the dataset see is clipped to ``HEIGHT_RANGE_M`` (``clip_heights``); ``terrain.heightmap``
itself is the exact, unclipped surface (tested against ``mujoco.mj_ray``).
"""

from __future__ import annotations

import numpy as np

CELL_SIZE_M = 0.05
NUM_X = 25  # forward
NUM_Y = 17  # lateral
HEIGHTMAP_SHAPE = (NUM_X, NUM_Y)
NUM_CELLS = NUM_X * NUM_Y  # 425
LENGTH_X_M = CELL_SIZE_M * (NUM_X - 1)  # 1.2 m between the outer cell centres
LENGTH_Y_M = CELL_SIZE_M * (NUM_Y - 1)  # 0.8 m
HEIGHT_RANGE_M = (-1.5, 0.5)
"""Observed heights are clipped to this range of ``terrain_z - base_z`` (m): IsaacLab's height scan
(``base_z - hit_z - 0.5`` clipped to +-1) in this grid's convention. Standing on flat ground reads about
-0.84, so the floor is ~0.66 m below the feet: a pit under stepping stones or a gap (2 m deep,
``terrain.PIT_FLOOR_Z_M``) reads -1.5 m ("no support") instead of ~-2.8, and that depth carries no
information a foothold needs while it would dominate an L1 reconstruction loss."""


def cell_centres_base_xy() -> np.ndarray:
    """Cell centres in the yaw-aligned base frame, shape (25, 17, 2), metres."""
    xs = (np.arange(NUM_X) - (NUM_X - 1) / 2) * CELL_SIZE_M
    ys = (np.arange(NUM_Y) - (NUM_Y - 1) / 2) * CELL_SIZE_M
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx, gy], axis=-1).astype(np.float32)


def clip_heights(height):
    """Clip heights (any shape, numpy or jax) to ``HEIGHT_RANGE_M``; numpy in -> numpy out."""
    lo, hi = HEIGHT_RANGE_M
    if isinstance(height, np.ndarray) or np.isscalar(height):
        return np.clip(height, lo, hi).astype(np.float32)
    import jax.numpy as jnp

    return jnp.clip(height, lo, hi)
