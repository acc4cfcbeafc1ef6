"""Box terrain: curriculum tiles, scripted evaluation courses and the ground-truth height map.

MJX's JAX backend cannot ray-cast or collide heightfields cheaply, so every terrain is a fixed-size list of
``MAX_BOXES`` axis-aligned boxes (a :class:`Terrain`: ``box_pos (M, 3)`` centres and ``box_half_size (M, 3)``
half-extents, world frame, metres). A terrain is *data*: each environment keeps its own arrays in its state, a
curriculum swaps them at reset inside ``jax.jit``/``vmap`` without recompiling, and ``gaphl.sim.scene`` copies
the few boxes nearest to the robot into the MJX model's collision slots every control step.

Geometry conventions (every generator follows them):

* A tile is ``TILE_SIZE_M`` x ``TILE_SIZE_M`` (8 m, IsaacLab's sub-terrain size) centred at the world origin,
  which is the env's spawn point. Rows of IsaacLab's curriculum grid are levels ``0..NUM_LEVELS-1`` (harder
  going up), columns are ``TERRAIN_TYPES``; here a (type, level) pair plus a PRNG key gives one tile.
* Walkable surfaces are the *top faces* of boxes whose bottoms sit on the pit floor ``PIT_FLOOR_Z_M``
  (a static MuJoCo plane at -2 m in the scene). The boxes of one tile never overlap in xy (stairs and gap
  rings are split into 4 strips each), so the few boxes near a foot are the ones that matter for contact.
  Where no box covers a point (gaps, the space between stepping stones) the surface is the pit floor.
* The tile's outer border is at z = 0 for every type, and every terrain ends with ``NUM_APRON_BOXES`` = 4
  "apron" boxes (top at z = 0, ``APRON_WIDTH_M`` wide) framing the tile, so a robot walking off its tile keeps
  walking on flat ground instead of falling into the void.
* Unused boxes are *parked*: centre ``(0, 0, PARK_Z_M)`` (-50 m), half-size ``PARK_HALF_SIZE_M`` (1 cm). They
  lie far below the pit floor, so they never raise the height map, never touch the robot, and slot selection
  (which ranks boxes by xy distance) skips them explicitly (:func:`is_parked`).

Terrain types (``d = level / (NUM_LEVELS - 1)`` in [0, 1] is the difficulty):

| type | geometry | difficulty |
| --- | --- | --- |
| ``flat`` | one 8 m x 8 m box, top at 0 | none |
| ``rough`` | 16 x 16 grid of 0.5 m blocks, random tops in [-H/2, H/2] | H = 0.02 + 0.10 d m (step <= 12 cm) |
| ``stepping_stones`` | spawn platform (the central 3 x 3 lattice cells), square stones on an 11 x 11 lattice over the pit | stone 1.0 -> 0.4 m wide, gap 0.05 -> 0.35 m, top jitter +-4 d cm |
| ``gaps`` | 2 m x 2 m platform, gap ring, 1 m ground ring, gap ring, ground to the border | gap 0.10 -> 0.55 m wide |
| ``pyramid_stairs_up`` | pit-shaped (inverted) pyramid: spawn platform at -6 h, 6 risers *up* to the border at 0 | h = 0.05 -> 0.23 m, tread 0.30 m |
| ``pyramid_stairs_down`` | pyramid: spawn platform at +6 h, 6 risers *down* to the border at 0 | h = 0.05 -> 0.23 m, tread 0.30 m |

"up"/"down" name what a robot walking outward from its spawn point does (IsaacLab's
``pyramid_stairs_inv`` / ``pyramid_stairs``). The stair platform is 2.5 m wide, the 5 inner treads 0.30 m, the
outer tread (the border ring) 1.25 m.

Evaluation courses (:func:`eval_stairs`, :func:`eval_gap`) use the same format and the same apron idea: flat
ground at z = 0 around a straight course that starts ``EVAL_RUNUP_M`` (1 m) from the spawn point.
"""  # noqa: E501 (markdown table rows cannot wrap)

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.sim import grid

TERRAIN_TYPES: tuple[str, ...] = (
    "flat", "rough", "stepping_stones", "gaps", "pyramid_stairs_up", "pyramid_stairs_down",
)
NUM_TERRAIN_TYPES = len(TERRAIN_TYPES)
NUM_LEVELS = 10  # IsaacLab's terrain-curriculum rows
TILE_SIZE_M = 8.0  # IsaacLab's sub-terrain size
TILE_HALF_M = TILE_SIZE_M / 2

PIT_FLOOR_Z_M = -2.0  # the static floor plane; the surface wherever no box is
PARK_Z_M = -50.0  # centre height of parked (unused) boxes
PARK_HALF_SIZE_M = 0.01
APRON_WIDTH_M = 12.0  # flat ground framing a tile, beyond its border
NUM_APRON_BOXES = 4

ROUGH_BLOCK_M = 0.5
ROUGH_GRID = int(round(TILE_SIZE_M / ROUGH_BLOCK_M))  # 16
ROUGH_HEIGHT_MIN_M, ROUGH_HEIGHT_MAX_M = 0.02, 0.12  # full top-to-top spread

STONE_LATTICE = 11  # stones per side (enough for the smallest pitch, 0.75 m)
STONE_WIDTH_EASY_M, STONE_WIDTH_HARD_M = 1.0, 0.4
STONE_GAP_EASY_M, STONE_GAP_HARD_M = 0.05, 0.35
STONE_JITTER_HARD_M = 0.04

GAP_WIDTH_EASY_M, GAP_WIDTH_HARD_M = 0.10, 0.55
GAP_PLATFORM_HALF_M = 1.0
GAP_RING_WIDTH_M = 1.0  # ground ring between the two gaps

STAIR_HEIGHT_EASY_M, STAIR_HEIGHT_HARD_M = 0.05, 0.23
STAIR_TREAD_M = 0.30
STAIR_NUM_RISERS = 6
STAIR_PLATFORM_HALF_M = 1.25

EVAL_RUNUP_M = 1.0  # distance from the spawn point to the first edge of an evaluation course
EVAL_HALF_WIDTH_M = 2.0  # half-width of a straight stair course (sideways: its half-length)
EVAL_PLATFORM_M = 2.0  # top platform length of the up-then-down staircase

MAX_BOXES = ROUGH_GRID * ROUGH_GRID + NUM_APRON_BOXES  # 260, the largest tile (rough)


class Terrain(NamedTuple):
    """A terrain: ``MAX_BOXES`` axis-aligned boxes in the world frame (a JAX pytree; leading batch dims
    allowed).

    box_pos: (..., M, 3) box centres, metres.
    box_half_size: (..., M, 3) half-extents, metres (parked boxes: ``PARK_HALF_SIZE_M``).
    """

    box_pos: jax.Array
    box_half_size: jax.Array


# ------------------------------------------------------------------------------------------------------------
# Building blocks (pure jnp; all shapes static)
# ------------------------------------------------------------------------------------------------------------


def _column_boxes(x_min, x_max, y_min, y_max, top_z):
    """Boxes spanning [x_min, x_max] x [y_min, y_max] x [PIT_FLOOR_Z_M, top_z]; args broadcast to (N,)."""
    x_min, x_max, y_min, y_max, top_z = jnp.broadcast_arrays(
        *(jnp.asarray(v, jnp.float32) for v in (x_min, x_max, y_min, y_max, top_z))
    )
    pos = jnp.stack([(x_min + x_max) / 2, (y_min + y_max) / 2, (top_z + PIT_FLOOR_Z_M) / 2], axis=-1)
    half = jnp.stack([(x_max - x_min) / 2, (y_max - y_min) / 2, (top_z - PIT_FLOOR_Z_M) / 2], axis=-1)
    return pos.reshape(-1, 3), half.reshape(-1, 3)


def _ring_boxes(inner_half, outer_half, top_z):
    """A square ring centred at the origin between half-widths inner < outer as 4 non-overlapping strips.

    Args broadcast to (R,); returns (4R, 3) centres and half-sizes (north, south, east, west per ring).
    """
    a, b, z = jnp.broadcast_arrays(*(jnp.asarray(v, jnp.float32) for v in (inner_half, outer_half, top_z)))
    north = _column_boxes(-b, b, a, b, z)
    south = _column_boxes(-b, b, -b, -a, z)
    east = _column_boxes(a, b, -a, a, z)
    west = _column_boxes(-b, -a, -a, a, z)
    pos = jnp.stack([north[0], south[0], east[0], west[0]], axis=1).reshape(-1, 3)
    half = jnp.stack([north[1], south[1], east[1], west[1]], axis=1).reshape(-1, 3)
    return pos, half


def _apron_boxes(x_min, x_max, y_min, y_max):
    """4 boxes (top at z = 0) framing the rectangle [x_min, x_max] x [y_min, y_max], APRON_WIDTH_M wide."""
    w = APRON_WIDTH_M
    return _join([
        _column_boxes(x_min - w, x_max + w, y_max, y_max + w, 0.0),
        _column_boxes(x_min - w, x_max + w, y_min - w, y_min, 0.0),
        _column_boxes(x_max, x_max + w, y_min, y_max, 0.0),
        _column_boxes(x_min - w, x_min, y_min, y_max, 0.0),
    ])


def _join(parts):
    return jnp.concatenate([p[0] for p in parts]), jnp.concatenate([p[1] for p in parts])


def _park(pos, half, keep):
    """Parks the boxes where ``keep`` (N,) is False."""
    keep = keep[:, None]
    pos = jnp.where(keep, pos, jnp.array([0.0, 0.0, PARK_Z_M], jnp.float32))
    half = jnp.where(keep, half, jnp.float32(PARK_HALF_SIZE_M))
    return pos, half


def _finish(parts) -> Terrain:
    """Concatenates tile boxes, pads with parked boxes to MAX_BOXES - 4 and appends the tile's apron."""
    pos, half = _join(parts)
    n = pos.shape[0]
    n_tile = MAX_BOXES - NUM_APRON_BOXES
    if n > n_tile:
        raise ValueError(f"terrain has {n} boxes, more than the {n_tile} allowed (MAX_BOXES - apron)")
    pad_pos = jnp.broadcast_to(jnp.array([0.0, 0.0, PARK_Z_M], jnp.float32), (n_tile - n, 3))
    pad_half = jnp.full((n_tile - n, 3), PARK_HALF_SIZE_M, jnp.float32)
    apron = _apron_boxes(-TILE_HALF_M, TILE_HALF_M, -TILE_HALF_M, TILE_HALF_M)
    return Terrain(
        jnp.concatenate([pos, pad_pos, apron[0]]).astype(jnp.float32),
        jnp.concatenate([half, pad_half, apron[1]]).astype(jnp.float32),
    )


def _lerp(easy, hard, difficulty):
    return easy + (hard - easy) * difficulty


# ------------------------------------------------------------------------------------------------------------
# Curriculum tiles
# ------------------------------------------------------------------------------------------------------------


def _tile_flat(key, difficulty):
    del key, difficulty
    return [_column_boxes(-TILE_HALF_M, TILE_HALF_M, -TILE_HALF_M, TILE_HALF_M, 0.0)]


def _tile_rough(key, difficulty):
    spread_m = _lerp(ROUGH_HEIGHT_MIN_M, ROUGH_HEIGHT_MAX_M, difficulty)
    edges = jnp.linspace(-TILE_HALF_M, TILE_HALF_M, ROUGH_GRID + 1)
    gx, gy = jnp.meshgrid(edges[:-1], edges[:-1], indexing="ij")
    tops = (jax.random.uniform(key, gx.shape) - 0.5) * spread_m
    return [_column_boxes(gx, gx + ROUGH_BLOCK_M, gy, gy + ROUGH_BLOCK_M, tops)]


def _tile_stepping_stones(key, difficulty):
    width = _lerp(STONE_WIDTH_EASY_M, STONE_WIDTH_HARD_M, difficulty)
    pitch = width + _lerp(STONE_GAP_EASY_M, STONE_GAP_HARD_M, difficulty)
    idx = jnp.arange(STONE_LATTICE) - (STONE_LATTICE - 1) / 2
    cx, cy = jnp.meshgrid(idx * pitch, idx * pitch, indexing="ij")
    cx, cy = cx.reshape(-1), cy.reshape(-1)
    tops = (jax.random.uniform(key, cx.shape) * 2 - 1) * STONE_JITTER_HARD_M * difficulty
    stones = _column_boxes(cx - width / 2, cx + width / 2, cy - width / 2, cy + width / 2, tops)
    inside_tile = (jnp.abs(cx) + width / 2 <= TILE_HALF_M) & (jnp.abs(cy) + width / 2 <= TILE_HALF_M)
    # the platform replaces the central 3 x 3 stones, so its edge is one stone gap from the next stones
    i, j = jnp.meshgrid(idx, idx, indexing="ij")
    on_platform = (jnp.abs(i.reshape(-1)) <= 1) & (jnp.abs(j.reshape(-1)) <= 1)
    p = pitch + width / 2
    platform = _column_boxes(-p, p, -p, p, 0.0)
    return [platform, _park(*stones, inside_tile & ~on_platform)]


def _tile_gaps(key, difficulty):
    del key
    gap = _lerp(GAP_WIDTH_EASY_M, GAP_WIDTH_HARD_M, difficulty)
    p = GAP_PLATFORM_HALF_M
    platform = _column_boxes(-p, p, -p, p, 0.0)
    inner = jnp.stack([p + gap, p + 2 * gap + GAP_RING_WIDTH_M])
    outer = jnp.stack([p + gap + GAP_RING_WIDTH_M, jnp.float32(TILE_HALF_M)])
    return [platform, _ring_boxes(inner, outer, 0.0)]


def _stair_rings(step_height_m, sign):
    """Platform + STAIR_NUM_RISERS rings; level k (0 = platform) has top sign * (N - k) * step height."""
    n = STAIR_NUM_RISERS
    p = STAIR_PLATFORM_HALF_M
    k = jnp.arange(1, n + 1)
    inner = p + (k - 1) * STAIR_TREAD_M
    outer = jnp.where(k == n, TILE_HALF_M, p + k * STAIR_TREAD_M)
    tops = sign * (n - k) * step_height_m
    platform = _column_boxes(-p, p, -p, p, sign * n * step_height_m)
    return [platform, _ring_boxes(inner, outer, tops)]


def _tile_stairs_up(key, difficulty):
    del key
    return _stair_rings(_lerp(STAIR_HEIGHT_EASY_M, STAIR_HEIGHT_HARD_M, difficulty), -1.0)


def _tile_stairs_down(key, difficulty):
    del key
    return _stair_rings(_lerp(STAIR_HEIGHT_EASY_M, STAIR_HEIGHT_HARD_M, difficulty), 1.0)


_TILE_BUILDERS = (
    _tile_flat, _tile_rough, _tile_stepping_stones, _tile_gaps, _tile_stairs_up, _tile_stairs_down,
)
assert len(_TILE_BUILDERS) == NUM_TERRAIN_TYPES


def generate_tile(key: jax.Array, terrain_type: jax.Array | int, level: jax.Array | int) -> Terrain:
    """One curriculum tile centred at the origin; pure JAX, ``type``/``level`` may be traced (jit/vmap safe).

    Args:
      key: PRNG key (used by ``rough`` and ``stepping_stones``).
      terrain_type: int index into ``TERRAIN_TYPES``, scalar (clipped into range).
      level: int in ``0..NUM_LEVELS-1``, scalar (clipped into range).
    Returns:
      Terrain with ``box_pos``, ``box_half_size`` of shape (MAX_BOXES, 3).
    """
    level = jnp.clip(jnp.asarray(level), 0, NUM_LEVELS - 1)
    difficulty = level.astype(jnp.float32) / (NUM_LEVELS - 1)
    terrain_type = jnp.clip(jnp.asarray(terrain_type, jnp.int32), 0, NUM_TERRAIN_TYPES - 1)
    branches = [lambda k, d, b=b: tuple(_finish(b(k, d))) for b in _TILE_BUILDERS]
    pos, half = jax.lax.switch(terrain_type, branches, key, difficulty)
    return Terrain(pos, half)


def tile_difficulty_params(terrain_type: str, level: int) -> dict[str, float]:
    """The headline geometry numbers of a tile (for logs, figures and tests), metres."""
    d = min(max(level, 0), NUM_LEVELS - 1) / (NUM_LEVELS - 1)
    if terrain_type == "flat":
        return {}
    if terrain_type == "rough":
        return {"rough_spread_m": _lerp(ROUGH_HEIGHT_MIN_M, ROUGH_HEIGHT_MAX_M, d)}
    if terrain_type == "stepping_stones":
        return {"stone_width_m": _lerp(STONE_WIDTH_EASY_M, STONE_WIDTH_HARD_M, d),
                "stone_gap_m": _lerp(STONE_GAP_EASY_M, STONE_GAP_HARD_M, d)}
    if terrain_type == "gaps":
        return {"gap_width_m": _lerp(GAP_WIDTH_EASY_M, GAP_WIDTH_HARD_M, d)}
    if terrain_type in ("pyramid_stairs_up", "pyramid_stairs_down"):
        return {"step_height_m": _lerp(STAIR_HEIGHT_EASY_M, STAIR_HEIGHT_HARD_M, d), "tread_m": STAIR_TREAD_M}
    raise ValueError(f"unknown terrain type {terrain_type!r}; expected one of {TERRAIN_TYPES}")


# ------------------------------------------------------------------------------------------------------------
# Scripted evaluation courses
# ------------------------------------------------------------------------------------------------------------

_DIRECTIONS = {"forward": (1.0, 0.0), "backward": (-1.0, 0.0), "left": (0.0, 1.0), "right": (0.0, -1.0)}


def _course_along(segments, direction: str) -> Terrain:
    """Builds a straight course from segments (start_m, end_m, top_z) along ``direction`` (see eval_stairs).

    Along-course coordinate s in [start, end], across-course |t| <= EVAL_HALF_WIDTH_M; the rest of the world
    (behind the spawn point, the sides, past the end) is apron ground at z = 0.
    """
    if direction not in _DIRECTIONS:
        raise ValueError(f"unknown direction {direction!r}; expected one of {tuple(_DIRECTIONS)}")
    ux, uy = _DIRECTIONS[direction]
    s0 = np.array([s[0] for s in segments], np.float32)
    s1 = np.array([s[1] for s in segments], np.float32)
    z = np.array([s[2] for s in segments], np.float32)
    w = EVAL_HALF_WIDTH_M
    # map (s, t) rectangles to world xy rectangles
    if ux != 0:
        xa, xb = (s0, s1) if ux > 0 else (-s1, -s0)
        boxes = _column_boxes(xa, xb, -w, w, z)
        ext = (min(xa.min(), xb.min()), max(xa.max(), xb.max()), -w, w)
    else:
        ya, yb = (s0, s1) if uy > 0 else (-s1, -s0)
        boxes = _column_boxes(-w, w, ya, yb, z)
        ext = (-w, w, min(ya.min(), yb.min()), max(ya.max(), yb.max()))
    pos, half = boxes
    n_tile = MAX_BOXES - NUM_APRON_BOXES
    pad_pos = jnp.broadcast_to(jnp.array([0.0, 0.0, PARK_Z_M], jnp.float32), (n_tile - pos.shape[0], 3))
    pad_half = jnp.full((n_tile - pos.shape[0], 3), PARK_HALF_SIZE_M, jnp.float32)
    apron = _apron_boxes(*ext)
    return Terrain(jnp.concatenate([pos, pad_pos, apron[0]]), jnp.concatenate([half, pad_half, apron[1]]))


def eval_stairs(step_height_m: float, num_steps: int, tread_m: float = STAIR_TREAD_M,
                direction: str = "forward") -> Terrain:
    """A straight staircase: ``num_steps`` up, a ``EVAL_PLATFORM_M`` top platform, ``num_steps`` down.

    The robot spawns at the origin facing +x. The course starts behind the spawn point (ground at z = 0 from
    -EVAL_RUNUP_M - 1 m) and its first riser is ``EVAL_RUNUP_M`` ahead along ``direction``: ``"forward"`` (+x,
    walk forwards), ``"backward"`` (-x, walk backwards), ``"left"`` (+y) / ``"right"`` (-y): sideways stairs.
    Riser k (1-based) is at s = EVAL_RUNUP_M + (k - 1) * tread_m going up; the descent mirrors it. After the
    last riser down there is 3 m of ground at z = 0, then apron. Course width 2 * EVAL_HALF_WIDTH_M (4 m).
    Use :func:`eval_stairs_length_m` for the along-course distance to the end of the descent.
    Returns a Terrain of (MAX_BOXES, 3) arrays.
    """
    if num_steps < 1 or step_height_m <= 0 or tread_m <= 0:
        raise ValueError(f"eval_stairs needs num_steps >= 1, step_height_m > 0, tread_m > 0; got "
                         f"{num_steps}, {step_height_m}, {tread_m}")
    segments = [(-EVAL_RUNUP_M - 1.0, EVAL_RUNUP_M, 0.0)]
    s = EVAL_RUNUP_M
    for k in range(1, num_steps):
        segments.append((s, s + tread_m, k * step_height_m))
        s += tread_m
    segments.append((s, s + EVAL_PLATFORM_M, num_steps * step_height_m))
    s += EVAL_PLATFORM_M
    for k in range(num_steps - 1, 0, -1):
        segments.append((s, s + tread_m, k * step_height_m))
        s += tread_m
    segments.append((s, s + 3.0, 0.0))
    if len(segments) > MAX_BOXES - NUM_APRON_BOXES:
        raise ValueError(f"eval_stairs with {num_steps} steps needs too many boxes (max {MAX_BOXES - 4})")
    return _course_along(segments, direction)


def eval_stairs_length_m(num_steps: int, tread_m: float = STAIR_TREAD_M) -> float:
    """Along-course distance from the spawn point to the foot of the last riser of :func:`eval_stairs`."""
    return EVAL_RUNUP_M + 2 * (num_steps - 1) * tread_m + EVAL_PLATFORM_M


def eval_stairs_sideways(step_height_m: float, num_steps: int, tread_m: float = STAIR_TREAD_M,
                         side: str = "left") -> Terrain:
    """Sideways stairs: :func:`eval_stairs` laid along the robot's left (+y) or right (-y)."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return eval_stairs(step_height_m, num_steps, tread_m, direction=side)


def eval_flat(length_m: float = 20.0, direction: str = "forward") -> Terrain:
    """Flat ground at z = 0: a ``length_m`` course from behind the spawn point, apron around it (the walking
    scenarios of stage 04). Returns a Terrain of (MAX_BOXES, 3) arrays."""
    if length_m <= 0:
        raise ValueError(f"eval_flat needs length_m > 0, got {length_m}")
    return _course_along([(-EVAL_RUNUP_M - 1.0, length_m, 0.0)], direction)


def eval_gap(width_m: float, direction: str = "forward") -> Terrain:
    """A single gap of ``width_m`` across a 4 m wide course, its near edge ``EVAL_RUNUP_M`` ahead.

    Ground at z = 0 on both sides (3 m beyond the far edge, then apron); the gap is open to the pit floor.
    Returns a Terrain of (MAX_BOXES, 3) arrays.
    """
    if width_m <= 0:
        raise ValueError(f"eval_gap needs width_m > 0, got {width_m}")
    segments = [(-EVAL_RUNUP_M - 1.0, EVAL_RUNUP_M, 0.0),
                (EVAL_RUNUP_M + width_m, EVAL_RUNUP_M + width_m + 3.0, 0.0)]
    # beside the 4 m course (|t| > EVAL_HALF_WIDTH_M) the apron is ground, so the gap is a 4 m wide trench
    return _course_along(segments, direction)


# ------------------------------------------------------------------------------------------------------------
# Queries: height at points, height map
# ------------------------------------------------------------------------------------------------------------


def is_parked(terrain: Terrain) -> jax.Array:
    """(..., M) bool: True for parked (unused) boxes."""
    return terrain.box_pos[..., 2] + terrain.box_half_size[..., 2] < PIT_FLOOR_Z_M - 1.0


def terrain_height_at(terrain: Terrain, xy: jax.Array) -> jax.Array:
    """Surface height (world z, metres) at world points ``xy`` (..., 2) -> (...).

    The top of the highest box whose xy footprint contains the point (closed intervals), else PIT_FLOOR_Z_M.
    ``terrain`` arrays are (M, 3) (vmap for batches).
    """
    lo = terrain.box_pos[:, :2] - terrain.box_half_size[:, :2]
    hi = terrain.box_pos[:, :2] + terrain.box_half_size[:, :2]
    top = terrain.box_pos[:, 2] + terrain.box_half_size[:, 2]
    p = xy[..., None, :]
    inside = jnp.all((p >= lo) & (p <= hi), axis=-1)  # (..., M)
    return jnp.maximum(jnp.max(jnp.where(inside, top, -jnp.inf), axis=-1), PIT_FLOOR_Z_M)


def heightmap_cells_world_xy(base_pos_xyz: jax.Array, base_yaw: jax.Array) -> jax.Array:
    """World xy of the height-map cell centres for a base at ``base_pos_xyz`` (3,) with
    yaw (rad) -> (25, 17, 2)."""
    cells = jnp.asarray(grid.cell_centres_base_xy())
    c, s = jnp.cos(base_yaw), jnp.sin(base_yaw)
    wx = base_pos_xyz[0] + c * cells[..., 0] - s * cells[..., 1]
    wy = base_pos_xyz[1] + s * cells[..., 0] + c * cells[..., 1]
    return jnp.stack([wx, wy], axis=-1)


def heightmap(terrain: Terrain, base_pos_xyz: jax.Array, base_yaw: jax.Array) -> jax.Array:
    """Ground-truth egocentric height map (25, 17) per ``gaphl.sim.grid``: ``terrain_z - base_z`` at each
    cell.

    Args:
      terrain: Terrain with (M, 3) arrays (vmap for batches).
      base_pos_xyz: (3,) base position, world frame, metres.
      base_yaw: () base yaw, rad (the grid ignores roll and pitch).
    Returns:
      (25, 17) float32 heights relative to the base; where no box covers a cell, PIT_FLOOR_Z_M - base_z.
    """
    xy = heightmap_cells_world_xy(base_pos_xyz, base_yaw)
    return terrain_height_at(terrain, xy) - base_pos_xyz[2]


def ray_distance(terrain: Terrain, origin_xyz: jax.Array, direction_xyz: jax.Array) -> jax.Array:
    """Distance along unit rays to the terrain (all M boxes and the pit-floor plane); pure JAX slab test.

    A terrain-only depth camera for the full box list (``mjx.ray`` sees only the collision slots).
    origin_xyz: (..., 3); direction_xyz: (..., 3) unit vectors. Returns (...) distances (inf if no hit).
    """
    o = origin_xyz[..., None, :]
    dvec = direction_xyz[..., None, :]
    lo = terrain.box_pos - terrain.box_half_size
    hi = terrain.box_pos + terrain.box_half_size
    inv = 1.0 / jnp.where(jnp.abs(dvec) < 1e-12, 1e-12, dvec)
    t1, t2 = (lo - o) * inv, (hi - o) * inv
    t_near = jnp.max(jnp.minimum(t1, t2), axis=-1)
    t_far = jnp.min(jnp.maximum(t1, t2), axis=-1)
    hit = (t_far >= jnp.maximum(t_near, 0.0)) & ~is_parked(terrain)
    t_box = jnp.min(jnp.where(hit, jnp.maximum(t_near, 0.0), jnp.inf), axis=-1)
    dz = direction_xyz[..., 2]
    t_floor = jnp.where(dz < -1e-12, (PIT_FLOOR_Z_M - origin_xyz[..., 2]) / jnp.where(dz < -1e-12, dz, -1.0),
                        jnp.inf)
    t_floor = jnp.where(t_floor >= 0, t_floor, jnp.inf)
    return jnp.minimum(t_box, t_floor)
