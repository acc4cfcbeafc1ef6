"""The egocentric height-map grid shared by terrain (ground truth), camera (raw map), U-Net and policy.

The paper's patch: 1.2 m (forward, base x) x 0.8 m (lateral, base y) at 5 cm -> 25 x 17 = 425 cells.
The grid is gravity-aligned and rotated by the base *yaw* only (roll/pitch do not tilt it).

Array convention (everyone uses it): a height map is an array of shape ``HEIGHTMAP_SHAPE = (25, 17)``
indexed ``[ix, iy]``; ``ix`` runs along base-yaw x from back (-0.6 m) to front (+0.6 m), ``iy`` along base-yaw
y from right (-0.4 m) to left (+0.4 m). Flattened vectors (425,) use C order of that array.

Value convention: ``terrain_z_world(cell) - base_z_world`` in metres (negative, about -0.9 m standing on
flat ground), so the same quantity is measurable on the real robot from the camera alone.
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


def cell_centres_base_xy() -> np.ndarray:
    """Cell centres in the yaw-aligned base frame, shape (25, 17, 2), metres."""
    xs = (np.arange(NUM_X) - (NUM_X - 1) / 2) * CELL_SIZE_M
    ys = (np.arange(NUM_Y) - (NUM_Y - 1) / 2) * CELL_SIZE_M
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx, gy], axis=-1).astype(np.float32)
