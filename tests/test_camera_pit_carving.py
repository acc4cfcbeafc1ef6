"""Pit carving (``CameraConfig.pit_carve_depth_m``): a hole that a ray passed through well below the ground
reads as a pit (the clip floor), hand-computed on two points; off by default (the old raw map, bit for
bit)."""

import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.perception import camera
from gaphl.sim import grid


def _points():
    # camera at the base origin; a return 2 m down at x = 0.4 m, and one on a stone at x = 0.1 m, 0.9 m down
    return np.array([[0.4, 0.0, -2.0], [0.1, 0.0, -0.9]], np.float32), np.array([True, True])


def test_a_ray_below_the_plane_carves_the_cell_it_crosses_the_plane_in():
    pts, valid = _points()
    cam = np.zeros(3, np.float32)
    h, m = camera.points_to_heightmap(pts, valid, cam, -1.0)
    # the 2 m ray crosses z = -1 at t = 0.5: x = 0.2 m -> ix = floor((0.2 + 0.625) / 0.05) = 16, iy = 8
    # direct cells: x = 0.4 -> ix 20 (clipped to -1.5), x = 0.1 -> ix 14 (-0.9)
    assert set(zip(*np.nonzero(m), strict=True)) == {(16, 8), (20, 8), (14, 8)}
    assert h[16, 8] == pytest.approx(grid.HEIGHT_RANGE_M[0]) and h[20, 8] == pytest.approx(-1.5)
    assert h[14, 8] == pytest.approx(-0.9)
    # a point of its own wins over carving: a stone top at the crossing cell keeps its height
    pts2 = np.concatenate([pts, [[0.2, 0.0, -0.85]]]).astype(np.float32)
    h2, _ = camera.points_to_heightmap(pts2, np.array([True] * 3), cam, -1.0)
    assert h2[16, 8] == pytest.approx(-0.85)
    # jax agrees with numpy
    hj, mj = camera.points_to_heightmap(jnp.asarray(pts), jnp.asarray(valid), jnp.asarray(cam), -1.0)
    np.testing.assert_array_equal(np.asarray(mj), m)
    np.testing.assert_allclose(np.asarray(hj), h)


def test_carving_is_off_by_default_and_set_from_the_config():
    pts, valid = _points()
    h, m = camera.points_to_heightmap(pts, valid)
    assert m.sum() == 2 and not m[16, 8]
    assert camera.intrinsics_from_config(camera.CameraConfig()).carve_below_camera_m == 0.0
    cfg = camera.CameraConfig(pit_carve_depth_m=0.3)
    assert camera.intrinsics_from_config(cfg).carve_below_camera_m == pytest.approx(
        cfg.nominal_camera_height_m + 0.3)


def test_depth_to_heightmap_carves_a_pit_under_a_level_camera():
    cfg = camera.CameraConfig(width_px=16, height_px=8, pit_carve_depth_m=0.3)
    intr = camera.intrinsics_from_config(cfg)
    pos, mat = camera.default_extrinsics((0.0, 0.0, -0.1))
    depth = np.full((8, 16), 2.8, np.float32)          # every pixel sees a floor 2.8 m below the lens
    h, m = camera.depth_to_heightmap(depth, intr, pos, mat, np.array([1.0, 0, 0, 0], np.float32))
    h0, m0 = camera.depth_to_heightmap(depth, camera.intrinsics_from_config(camera.CameraConfig(16, 8)), pos,
                                       mat,
                                       np.array([1.0, 0, 0, 0], np.float32))
    assert m.sum() > m0.sum()                           # holes between the sparse far returns become pits
    np.testing.assert_allclose(h[m & ~m0], grid.HEIGHT_RANGE_M[0])
    np.testing.assert_array_equal(h[m0], h0[m0])        # cells with returns are unchanged
