"""Terrain tiles, evaluation courses and the ground-truth height map (against mujoco.mj_ray)."""

import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gaphl.sim import grid, scene
from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc
from gaphl.sim.robot import robot_xml

LEVELS = (0, T.NUM_LEVELS // 2, T.NUM_LEVELS - 1)


@pytest.fixture(scope="session")
def generate():
    return jax.jit(T.generate_tile)


@pytest.fixture(scope="session")
def all_tiles(generate):
    """{(type, level): Terrain} for every type and level (one jit compile, traced type/level)."""
    key = jax.random.PRNGKey(3)
    return {
        (name, lv): generate(jax.random.fold_in(key, 100 * ti + lv), ti, lv)
        for ti, name in enumerate(T.TERRAIN_TYPES) for lv in range(T.NUM_LEVELS)
    }


def height(ter, x, y):
    return float(T.terrain_height_at(ter, jnp.array([x, y], jnp.float32)))


def test_every_type_and_level_gives_finite_boxes_inside_the_tile(all_tiles):
    for (name, lv), ter in all_tiles.items():
        pos, half = np.asarray(ter.box_pos), np.asarray(ter.box_half_size)
        assert pos.shape == half.shape == (T.MAX_BOXES, 3), (name, lv)
        assert np.isfinite(pos).all() and np.isfinite(half).all(), (name, lv)
        assert (half > 0).all(), (name, lv)
        parked = np.asarray(T.is_parked(ter))
        tile = ~parked[: -T.NUM_APRON_BOXES]
        assert tile.sum() >= 1, (name, lv)
        lo, hi = pos - half, pos + half
        body = slice(0, T.MAX_BOXES - T.NUM_APRON_BOXES)
        assert (lo[body][tile, :2] >= -T.TILE_HALF_M - 1e-5).all(), (name, lv)
        assert (hi[body][tile, :2] <= T.TILE_HALF_M + 1e-5).all(), (name, lv)
        # columns stand on the floor
        np.testing.assert_allclose(lo[body][tile, 2], T.PIT_FLOOR_Z_M, atol=1e-5)
        # the apron frames the tile at z = 0
        apron_top = hi[-T.NUM_APRON_BOXES:, 2]
        np.testing.assert_allclose(apron_top, 0.0, atol=1e-6)
        for x, y in ((4.5, 0.0), (-4.5, 2.0), (0.0, 9.0), (7.0, -7.0)):
            assert height(ter, x, y) == pytest.approx(0.0, abs=1e-6), (name, lv, x, y)


def test_tile_geometry_numbers(all_tiles):
    hard = T.NUM_LEVELS - 1
    # flat
    assert height(all_tiles["flat", 0], 1.3, -2.2) == pytest.approx(0.0, abs=1e-6)
    # stairs: 6 risers of 0.05 + 0.18 * d m, treads 0.30 m from the 1.25 m platform half-width
    for lv, h in ((0, 0.05), (hard, 0.23)):
        up, down = all_tiles["pyramid_stairs_up", lv], all_tiles["pyramid_stairs_down", lv]
        assert height(up, 0.0, 0.0) == pytest.approx(-6 * h, abs=1e-5)
        assert height(down, 0.0, 0.0) == pytest.approx(6 * h, abs=1e-5)
        assert height(up, 1.40, 0.0) == pytest.approx(-5 * h, abs=1e-5)  # first tread, 1.25..1.55
        assert height(down, -0.3, 1.70) == pytest.approx(4 * h, abs=1e-5)  # second tread, 1.55..1.85
        assert height(down, 2.60, 2.60) == pytest.approx(1 * h, abs=1e-5)  # fifth tread, corner
        assert height(up, -3.5, 0.2) == pytest.approx(0.0, abs=1e-6)  # outer tread 2.75..4.0
    assert T.tile_difficulty_params("pyramid_stairs_up", hard)["step_height_m"] >= 0.23 - 1e-9
    # gaps: 1 m platform half-width, gap w, 1 m ring, gap w, ground
    for lv, w in ((0, 0.10), (hard, 0.55)):
        g = all_tiles["gaps", lv]
        assert height(g, 0.9, 0.0) == pytest.approx(0.0, abs=1e-6)
        assert height(g, 1.0 + w / 2, 0.3) == pytest.approx(T.PIT_FLOOR_Z_M)
        assert height(g, 0.2, -(1.0 + w + 0.5)) == pytest.approx(0.0, abs=1e-6)
        assert height(g, -(2.0 + 1.5 * w), 0.0) == pytest.approx(T.PIT_FLOOR_Z_M)
        assert height(g, 3.9, 3.9) == pytest.approx(0.0, abs=1e-6)
    assert T.tile_difficulty_params("gaps", hard)["gap_width_m"] >= 0.5
    # stepping stones, hardest: stones 0.4 m on a 0.75 m pitch, platform half-width 0.95 m
    s = all_tiles["stepping_stones", hard]
    assert height(s, 0.94, 0.0) == pytest.approx(0.0, abs=1e-6)
    assert height(s, 1.0, 0.0) == pytest.approx(T.PIT_FLOOR_Z_M)  # the 0.35 m gap after the platform
    assert abs(height(s, 1.5, 0.0)) <= 0.04 + 1e-6  # stone centred at 2 * 0.75 m, top jitter +-4 cm
    assert height(s, 1.5 + 0.21, 0.0) == pytest.approx(T.PIT_FLOOR_Z_M)
    # rough: 0.5 m blocks, spread 0.12 m at the hardest level, one height per block
    r = all_tiles["rough", hard]
    tops = np.asarray(r.box_pos[:-4, 2] + r.box_half_size[:-4, 2])
    assert tops.max() - tops.min() <= 0.12 + 1e-6 and tops.max() - tops.min() > 0.09
    assert height(r, 0.1, 0.1) == pytest.approx(height(r, 0.4, 0.4), abs=1e-7)
    r0 = all_tiles["rough", 0]
    tops0 = np.asarray(r0.box_pos[:-4, 2] + r0.box_half_size[:-4, 2])
    assert tops0.max() - tops0.min() <= 0.02 + 1e-6


def test_generator_jits_and_vmaps_with_traced_type_and_level(generate):
    types = jnp.array([0, 1, 2, 3, 4, 5, 2, 4])
    levels = jnp.array([9, 3, 9, 9, 2, 7, 0, 9])
    keys = jax.random.split(jax.random.PRNGKey(0), len(types))
    batch = jax.jit(jax.vmap(T.generate_tile))(keys, types, levels)
    assert batch.box_pos.shape == (8, T.MAX_BOXES, 3)
    for i in range(len(types)):
        one = generate(keys[i], int(types[i]), int(levels[i]))
        np.testing.assert_allclose(batch.box_pos[i], one.box_pos, atol=1e-6)
        np.testing.assert_allclose(batch.box_half_size[i], one.box_half_size, atol=1e-6)
    # different keys give different rough tiles, same key the same
    a = generate(keys[0], 1, 5)
    b = generate(keys[1], 1, 5)
    assert not np.allclose(a.box_pos, b.box_pos)
    np.testing.assert_array_equal(generate(keys[0], 1, 5).box_pos, a.box_pos)


def _ray_model(ter):
    """Native MuJoCo model: the Oli robot + pit floor + every box of ``ter``."""
    return mujoco.MjModel.from_xml_string(scene.full_terrain_scene_xml(robot_xml(), ter))


def _mj_ray_heights(m, d, cells_xy):
    group = np.zeros(6, np.uint8)
    group[rc.GEOM_GROUP_TERRAIN] = 1  # terrain only: the robot's geoms are in other groups
    geomid = np.zeros(1, np.int32)
    out = np.empty(cells_xy.shape[:-1])
    top = 10.0
    for idx in np.ndindex(*cells_xy.shape[:-1]):
        x, y = cells_xy[idx]
        dist = mujoco.mj_ray(m, d, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]), group, 1, -1, geomid)
        assert dist >= 0, (idx, x, y)
        out[idx] = top - dist
    return out


def test_heightmap_matches_mj_ray_on_every_type(all_tiles):
    rng = np.random.default_rng(0)
    hm_fn = jax.jit(T.heightmap)
    for name, lv in itertools.product(T.TERRAIN_TYPES, LEVELS):
        ter = all_tiles[name, lv]
        m = _ray_model(ter)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        for _ in range(3):
            xy = rng.uniform(-3.8, 3.8, size=2)
            base = np.array([xy[0], xy[1], height(ter, *xy) + 0.85 + rng.uniform(-0.1, 0.1)], np.float32)
            yaw = np.float32(rng.uniform(-np.pi, np.pi))
            hm = np.asarray(hm_fn(ter, jnp.asarray(base), jnp.asarray(yaw)))
            assert hm.shape == grid.HEIGHTMAP_SHAPE
            cells = np.asarray(T.heightmap_cells_world_xy(jnp.asarray(base), jnp.asarray(yaw)))
            ref = _mj_ray_heights(m, d, cells) - base[2]
            np.testing.assert_allclose(hm, ref, atol=1e-3, err_msg=f"{name} level {lv} base {base} yaw {yaw}")


def test_heightmap_axes_follow_the_grid_convention():
    ter = T.eval_stairs(0.15, 4)  # risers at x = 1.0, 1.3, 1.6 (treads 0.15, 0.30, 0.45), platform from 1.9
    base_z = 0.9
    hm = np.asarray(T.heightmap(ter, jnp.array([0.65, 0.0, base_z]), jnp.float32(0.0)))
    assert hm[24, 8] == pytest.approx(0.15 - base_z, abs=1e-6)  # +0.6 m ahead -> x = 1.25
    assert hm[0, 8] == pytest.approx(-base_z, abs=1e-6)  # 0.6 m behind
    assert hm[20, 0] == pytest.approx(0.15 - base_z, abs=1e-6)  # x = 1.05, right edge of the patch
    # facing backwards (yaw = pi) at x = 1.25: index 0 (behind the base) is at world x = 1.85
    hm = np.asarray(T.heightmap(ter, jnp.array([1.25, 0.0, base_z]), jnp.float32(np.pi)))
    assert hm[0, 8] == pytest.approx(0.45 - base_z, abs=1e-5)
    assert hm[24, 8] == pytest.approx(-base_z, abs=1e-5)
    # yaw = +pi/2: base x points to world +y; iy = 0 (base right, -0.4 m) is world +x
    hm = np.asarray(T.heightmap(ter, jnp.array([0.65, 0.0, base_z]), jnp.float32(np.pi / 2)))
    assert hm[12, 0] == pytest.approx(0.15 - base_z, abs=1e-5)  # world x = 1.05
    assert hm[12, 16] == pytest.approx(-base_z, abs=1e-5)  # world x = 0.25


def test_eval_courses():
    h = 0.20
    for direction, (ux, uy) in (("forward", (1, 0)), ("backward", (-1, 0)), ("left", (0, 1)),
                                ("right", (0, -1))):
        ter = T.eval_stairs(h, 5, 0.3, direction)
        at = lambda s, t=0.0, ter=ter, ux=ux, uy=uy: height(ter, ux * s - uy * t, uy * s + ux * t)
        assert at(0.0) == pytest.approx(0.0, abs=1e-6)
        assert at(-1.5) == pytest.approx(0.0, abs=1e-6)  # behind the spawn point: ground / apron
        assert at(1.15) == pytest.approx(h, abs=1e-5)
        assert at(2.05, 1.5) == pytest.approx(4 * h, abs=1e-5)  # last tread before the platform
        assert at(3.0) == pytest.approx(5 * h, abs=1e-5)  # top platform 2.2 .. 4.2
        assert at(4.35) == pytest.approx(4 * h, abs=1e-5)  # first tread down
        length = T.eval_stairs_length_m(5, 0.3)
        assert length == pytest.approx(1.0 + 8 * 0.3 + 2.0)
        assert at(length - 0.05) == pytest.approx(h, abs=1e-5)
        assert at(length + 0.05) == pytest.approx(0.0, abs=1e-6)
        assert at(3.0, 2.5) == pytest.approx(0.0, abs=1e-6)  # beside the course
    side = T.eval_stairs_sideways(0.15, 3, side="left")
    assert height(side, 0.0, 1.1) == pytest.approx(0.15, abs=1e-5)
    gap = T.eval_gap(0.46)
    assert height(gap, 0.99, 0.0) == pytest.approx(0.0, abs=1e-6)
    assert height(gap, 1.01, 1.9) == pytest.approx(T.PIT_FLOOR_Z_M)
    assert height(gap, 1.45, -1.9) == pytest.approx(T.PIT_FLOOR_Z_M)
    assert height(gap, 1.47, 0.0) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="direction"):
        T.eval_stairs(0.15, 3, direction="up")
    with pytest.raises(ValueError, match="num_steps"):
        T.eval_stairs(0.15, 0)
    with pytest.raises(ValueError, match="width_m"):
        T.eval_gap(-0.1)


def test_ray_distance_matches_mj_ray_for_slanted_rays(all_tiles):
    rng = np.random.default_rng(1)
    group = np.zeros(6, np.uint8)
    group[rc.GEOM_GROUP_TERRAIN] = 1
    geomid = np.zeros(1, np.int32)
    for name in ("stepping_stones", "pyramid_stairs_down", "gaps"):
        ter = all_tiles[name, T.NUM_LEVELS - 1]
        m = _ray_model(ter)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        origins = np.concatenate([rng.uniform(-3, 3, (64, 2)), rng.uniform(1.5, 2.5, (64, 1))], axis=1)
        dirs = np.concatenate([rng.uniform(-0.7, 0.7, (64, 2)), -np.ones((64, 1))], axis=1)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        got = np.asarray(T.ray_distance(ter, jnp.asarray(origins, jnp.float32),
                                        jnp.asarray(dirs, jnp.float32)))
        ref = np.array([mujoco.mj_ray(m, d, o, v, group, 1, -1, geomid)
                        for o, v in zip(origins, dirs, strict=True)])
        np.testing.assert_allclose(got, ref, atol=1e-3, err_msg=name)


def test_the_local_boxes_hold_every_box_in_reach(all_tiles):
    """``measure.local_terrain`` (the env's height map and foot queries) keeps NUM_LOCAL_BOXES boxes: on every
    type and level no point has more boxes within LOCAL_REACH_M, so the local height map equals the full
    tile's (heights at 4,000 random points per tile)."""
    from gaphl.sim import measure

    @jax.jit
    def check(tile, key):
        xy = jax.random.uniform(key, (4000, 2), minval=-4.0, maxval=4.0)
        gap = jnp.abs(xy[:, None] - tile.box_pos[None, :, :2]) - tile.box_half_size[None, :, :2]
        gap = jnp.maximum(gap, 0.0)
        near = (jnp.linalg.norm(gap, axis=-1) <= measure.LOCAL_REACH_M) & ~T.is_parked(tile)[None]
        offsets = jax.random.uniform(jax.random.fold_in(key, 1), (4000, 2), minval=-0.9, maxval=0.9)
        local = jax.vmap(lambda p: measure.local_terrain(tile, p))(xy)
        h_local = jax.vmap(T.terrain_height_at)(local, xy + offsets)
        h_full = T.terrain_height_at(tile, xy + offsets)
        return jnp.max(jnp.sum(near, axis=1)), jnp.max(jnp.abs(h_local - h_full))

    worst = 0
    for (name, lv), tile in all_tiles.items():
        count, err = check(tile, jax.random.PRNGKey(lv))
        worst = max(worst, int(count))
        assert float(err) == 0.0, (name, lv)
    assert 25 <= worst <= measure.NUM_LOCAL_BOXES  # rough at its densest: 37 measured
