"""Under-base depth camera: intrinsics, depth -> raw height map (numpy/jax), mjx.ray vs mj_ray, occlusion."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gaphl.perception import camera
from gaphl.sim import grid
from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc
from gaphl.sim.robot import robot_xml_path

CFG = camera.CameraConfig()  # 64 x 32
INTR = camera.intrinsics_from_config(CFG)
CAM_POS, CAM_MAT = camera.default_extrinsics([0.0, 0.0, -rc.DEPTH_CAMERA_BELOW_BASE_M])
IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0], np.float32)


def _quat_from_euler(roll, pitch, yaw):
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.array([roll, pitch, yaw]), "xyz")  # extrinsic x, then y, then z
    return q.astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# pure math


def test_intrinsics_give_paper_footprint_at_standing_height():
    assert CFG.nominal_camera_height_m == rc.DEPTH_CAMERA_HEIGHT_M
    np.testing.assert_allclose(INTR.fx_px, 64 * 0.74505 / 2.0)  # 23.8416 px
    np.testing.assert_allclose(INTR.fy_px, 32 * 0.74505 / 1.0)
    np.testing.assert_allclose(camera.footprint_at_height_m(INTR, 0.74505), (2.0, 1.0))
    rays = camera.pixel_rays_cam(INTR)
    assert rays.shape == (32, 64, 3)
    # outermost pixel centres are half a pixel inside the 1.0 m x-half-footprint at the nominal height
    np.testing.assert_allclose(rays[0, -1, 0] * 0.74505, 1.0 - 2.0 / 64 / 2, rtol=1e-6)
    np.testing.assert_allclose(rays[0, 0, 1] * 0.74505, -(0.5 - 1.0 / 32 / 2), rtol=1e-6)


def test_site_extrinsics_match_downward_convention():
    pos, mat = camera.extrinsics_from_model(mujoco.MjModel.from_xml_path(str(robot_xml_path())))
    np.testing.assert_allclose(pos, CAM_POS, atol=1e-7)
    np.testing.assert_allclose(mat, CAM_MAT, atol=1e-7)


def test_heights_are_clipped_to_the_policy_range():
    lo, hi = grid.HEIGHT_RANGE_M
    assert (lo, hi) == (-1.5, 0.5)
    np.testing.assert_allclose(grid.clip_heights(np.array([-2.84, -0.84, 0.7], np.float32)),
                               [-1.5, -0.84, 0.5])
    np.testing.assert_allclose(np.asarray(grid.clip_heights(jnp.array([-3.0, 0.1]))), [-1.5, 0.1])
    # a pit (2 m below the terrain) and a tread seen by the camera: the pit cell reads the floor of the range
    pts = np.array([[0.0, 0.0, -2.84], [0.3, 0.0, -0.64]], np.float32)
    h, mask = camera.points_to_heightmap(pts, np.array([True, True]))
    cells = np.argwhere(mask)
    assert len(cells) == 2
    np.testing.assert_allclose(sorted(h[mask]), [-1.5, -0.64], atol=1e-6)
    assert np.all(h[~mask] == 0.0)


def test_flat_depth_gives_constant_height_every_cell():
    depth = np.full((32, 64), 0.74505, np.float32)
    h, mask = camera.depth_to_heightmap(depth, INTR, CAM_POS, CAM_MAT, IDENTITY_QUAT)
    assert mask.all()  # 64 x 32 samples every 5 cm cell at standing height
    np.testing.assert_allclose(h, -(0.74505 + 0.0906), atol=1e-6)
    h, mask = camera.depth_to_heightmap(np.zeros_like(depth), INTR, CAM_POS, CAM_MAT, IDENTITY_QUAT)
    assert not mask.any() and (h == 0).all()


def test_single_point_lands_in_hand_computed_cell():
    depth = np.zeros((32, 64), np.float32)
    depth[10, 40] = 0.5  # u = 40.5, v = 10.5
    x_cam = (40.5 - 32) / INTR.fx_px * 0.5
    y_cam = (10.5 - 16) / INTR.fy_px * 0.5
    # camera x = base x, camera y = -base y, camera z = -base z
    ix = int(np.floor((x_cam + 0.625) / 0.05))
    iy = int(np.floor((-y_cam + 0.425) / 0.05))
    h, mask = camera.depth_to_heightmap(depth, INTR, CAM_POS, CAM_MAT, IDENTITY_QUAT)
    assert mask.sum() == 1 and mask[ix, iy]
    np.testing.assert_allclose(h[ix, iy], -0.5 - 0.0906, atol=1e-6)
    # base yawed by +90 deg: the yaw-aligned grid is unchanged (the map is egocentric)
    h2, mask2 = camera.depth_to_heightmap(depth, INTR, CAM_POS, CAM_MAT, _quat_from_euler(0, 0, np.pi / 2))
    np.testing.assert_array_equal(mask2, mask)
    np.testing.assert_allclose(h2, h, atol=1e-6)


def _flat_ground_depth(base_z, quat):
    """Analytic depth of the plane z = 0 seen by the camera of a base at (0, 0, base_z)
    with orientation quat."""
    base_mat = camera.quat_to_mat(quat.astype(np.float64))
    cam_p = np.array([0, 0, base_z]) + base_mat @ CAM_POS
    cam_m = base_mat @ CAM_MAT
    rays = camera.pixel_rays_cam(INTR).astype(np.float64)  # z = 1 in the camera frame
    dz_world = rays @ cam_m[2]  # world-z component per unit depth
    return (-cam_p[2] / dz_world).astype(np.float32)


@pytest.mark.parametrize("roll_pitch_yaw", [(0.1, 0.0, 0.0), (0.0, -0.15, 0.7), (0.05, 0.08, -2.5)])
def test_tilted_base_flat_ground_is_gravity_aligned(roll_pitch_yaw):
    quat = _quat_from_euler(*roll_pitch_yaw)
    depth = _flat_ground_depth(0.9, quat)
    h, mask = camera.depth_to_heightmap(depth, INTR, CAM_POS, CAM_MAT, quat)
    assert mask.mean() > 0.95
    np.testing.assert_allclose(h[mask], -0.9, atol=1e-5)


def test_numpy_and_jax_agree():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.5, (32, 64)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.2] = 0.0
    quat = _quat_from_euler(0.07, -0.05, 1.1)
    h_np, m_np = camera.depth_to_heightmap(depth, INTR, CAM_POS, CAM_MAT, quat)
    fn = jax.jit(lambda d, p, m, q: camera.depth_to_heightmap(d, INTR, p, m, q))
    h_j, m_j = fn(jnp.asarray(depth), jnp.asarray(CAM_POS), jnp.asarray(CAM_MAT), jnp.asarray(quat))
    assert isinstance(h_np, np.ndarray) and h_np.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(m_j), m_np)
    np.testing.assert_allclose(np.asarray(h_j), h_np, atol=1e-6)
    assert m_np.sum() > 50


def test_depth_noise_statistics_and_dropouts():
    cfg = camera.DepthNoiseConfig(pixel_dropout_prob=0.1, edge_dropout_prob=1.0)
    np.testing.assert_allclose(camera.depth_sigma_m(2.0, cfg), 0.001 + 0.002 + 0.008)
    depth = jnp.full((64, 64), 2.0).at[:, 32:].set(1.0)  # one vertical depth edge
    noisy = np.asarray(camera.apply_depth_noise(jax.random.PRNGKey(0), depth, cfg))
    left = noisy[:, 2:30][noisy[:, 2:30] > 0]
    assert abs(left.std() - 0.011) < 0.0015 and abs(left.mean() - 2.0) < 0.002
    assert 0.07 < (noisy[:, 2:30] == 0).mean() < 0.13  # random dropout
    assert (noisy[:, 31:33] == 0).all()  # both sides of the edge dropped
    clean = camera.apply_depth_noise(jax.random.PRNGKey(0), depth,
                                     camera.DepthNoiseConfig(0, 0, 0, 0, 0.05, 0))
    np.testing.assert_array_equal(np.asarray(clean), np.asarray(depth))


def test_augmentation_bias_and_dropout():
    cfg = camera.HeightmapAugmentConfig(height_bias_std_m=0.02, cell_dropout_prob=0.25)
    h = jnp.full(grid.HEIGHTMAP_SHAPE, -0.8)
    out, mask = camera.augment_heightmap(jax.random.PRNGKey(1), h, jnp.ones(grid.HEIGHTMAP_SHAPE, bool), cfg)
    out, mask = np.asarray(out), np.asarray(mask)
    assert 0.18 < 1 - mask.mean() < 0.32 and (out[~mask] == 0).all()
    bias = out[mask] + 0.8
    assert np.ptp(bias) < 1e-6 and 0 < abs(bias[0]) < 0.1  # one bias per frame
    pos, mat = camera.perturb_extrinsics(jax.random.PRNGKey(2), CAM_POS, CAM_MAT, cfg)
    np.testing.assert_allclose(np.asarray(mat) @ np.asarray(mat).T, np.eye(3), atol=1e-5)
    assert 0 < np.abs(np.asarray(pos) - CAM_POS).max() < 0.05


# ---------------------------------------------------------------------------------------------- ray casting


def _scene(boxes: T.Terrain, joint_qpos: dict[str, float], base_pos, base_quat):
    """Robot + the terrain's unparked boxes (group 0) + the pit-floor plane, posed; -> (MjModel, MjData)."""
    spec = mujoco.MjSpec.from_file(str(robot_xml_path()))
    parked = np.asarray(T.is_parked(boxes))
    for i in np.nonzero(~parked)[0]:
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX,
                                size=np.asarray(boxes.box_half_size[i], float),
                                pos=np.asarray(boxes.box_pos[i], float), group=rc.GEOM_GROUP_TERRAIN,
                                rgba=[0.5, 0.5, 0.5, 1])
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[50, 50, 1], pos=[0, 0, T.PIT_FLOOR_Z_M],
                            group=rc.GEOM_GROUP_TERRAIN, rgba=[0.3, 0.3, 0.3, 1])
    m = spec.compile()
    d = mujoco.MjData(m)
    d.qpos[:3], d.qpos[3:7] = base_pos, base_quat
    for name, q in zip(rc.JOINT_NAMES, rc.DEFAULT_POSE_RAD, strict=True):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        d.qpos[m.jnt_qposadr[jid]] = joint_qpos.get(name, q)
    mujoco.mj_forward(m, d)
    return m, d


def _mj_ray_depth(m, d, geomgroup=None):
    """Reference depth image by mujoco.mj_ray, one call per pixel, same rays as the camera."""
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, rc.BASE_BODY)
    cam_p, cam_m = camera.camera_pose_world(d.xpos[base], d.xmat[base].reshape(3, 3), CAM_POS, CAM_MAT)
    rays = camera.pixel_rays_cam(INTR).reshape(-1, 3).astype(np.float64)
    norms = np.linalg.norm(rays, axis=-1)
    gg = None if geomgroup is None else np.asarray(geomgroup, np.uint8)
    geomid = np.zeros(1, np.int32)
    dist = np.array([mujoco.mj_ray(m, d, cam_p, cam_m @ (r / n), gg, 1, base, geomid)
                     for r, n in zip(rays, norms, strict=True)])
    depth = dist / norms
    ok = (dist >= 0) & (depth >= CFG.min_depth_m) & (depth <= CFG.max_depth_m)
    return np.where(ok, depth, 0.0).reshape(INTR.height_px, INTR.width_px)


STAND = np.array([0.0, 0.0, rc.STANDING_BASE_HEIGHT_M])


def _standing_on(tile: T.Terrain, x: float, y: float) -> np.ndarray:
    """Base position standing at world (x, y) on the tile's surface."""
    z = float(T.terrain_height_at(tile, jnp.array([x, y], jnp.float32)))
    return np.array([x, y, z + rc.STANDING_BASE_HEIGHT_M])


@pytest.fixture(scope="session")
def render_fn():
    """One jitted renderer (robot geoms via mjx.ray + terrain via terrain.ray_distance) shared by tests."""
    from mujoco import mjx

    def render(m, d, geomgroup, with_terrain: T.Terrain | None):
        mx = mjx.put_model(m)
        dx = mjx.put_data(m, d)
        base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, rc.BASE_BODY)
        fn = jax.jit(lambda dx_,
                     t: camera.render_depth(mx, dx_, CFG, INTR, CAM_POS, CAM_MAT, base, geomgroup, t))
        return np.asarray(fn(dx, with_terrain))

    return render


@pytest.fixture(scope="session")
def stairs():
    return T.generate_tile(jax.random.PRNGKey(0), T.TERRAIN_TYPES.index("pyramid_stairs_down"), 9)


def test_mjx_ray_matches_mj_ray_on_stairs(render_fn, stairs):
    """Same camera rays: mjx.ray over every geom (robot + boxes + plane) equals mj_ray; and the camera's
    split path (robot by mjx.ray, full tile by terrain.ray_distance) equals it too."""
    quat = _quat_from_euler(0.03, -0.05, 0.4)
    m, d = _scene(stairs, {"left_hip_pitch": -0.6, "right_knee": 1.0}, _standing_on(stairs, 1.1, 0.3), quat)
    ref = _mj_ray_depth(m, d)
    assert (ref > 0).mean() > 0.75 and np.ptp(ref[ref > 0]) > 0.3  # stairs and legs in view
    all_geoms = render_fn(m, d, (), None)
    np.testing.assert_allclose(all_geoms, ref, atol=2e-5)
    split = render_fn(m, d, camera.ROBOT_GEOMGROUP, stairs)
    np.testing.assert_allclose(split, ref, atol=2e-5)


def _flat_tile():
    return T.generate_tile(jax.random.PRNGKey(0), 0, 0)


def test_flat_ground_without_legs_equals_ground_truth(render_fn):
    """Legs out of view (rays see terrain only): the raw map equals terrain.heightmap in every cell."""
    flat = _flat_tile()
    quat = _quat_from_euler(0.02, 0.04, 0.9)
    m, d = _scene(flat, {}, STAND + [0.3, -0.2, 0.02], quat)
    depth = render_fn(m, d, camera.geomgroup_mask(()), flat)  # no model geom, only the tile
    h, mask = camera.depth_to_heightmap(depth, INTR, CAM_POS, CAM_MAT, quat)
    gt = np.asarray(T.heightmap(flat, jnp.asarray(d.qpos[:3], jnp.float32), 0.9))
    assert mask.all()
    np.testing.assert_allclose(h, gt, atol=1e-5)


def test_stairs_without_legs_match_ground_truth_off_edges(render_fn, stairs):
    quat = _quat_from_euler(0.0, 0.0, 0.3)
    base = _standing_on(stairs, 1.45, 0.2)
    m, d = _scene(stairs, {}, base, quat)
    depth = render_fn(m, d, camera.geomgroup_mask(()), stairs)
    h, mask = camera.depth_to_heightmap(depth, INTR, CAM_POS, CAM_MAT, quat)
    gt = np.asarray(T.heightmap(stairs, jnp.asarray(base, jnp.float32), 0.3))
    # cells whose centre and 4 corners lie on one tread (no riser inside the cell)
    corners = [(0, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)]
    heights = [np.asarray(T.heightmap(stairs, jnp.asarray(base + [0.0249 * cx * np.cos(0.3) - 0.0249 * cy
                                                                         * np.sin(0.3),
                                                                  0.0249 * cx * np.sin(0.3)
                                                                         + 0.0249 * cy * np.cos(0.3), 0.0],
                                                                        jnp.float32), 0.3))
               for cx, cy in corners]
    uniform = np.ptp(np.stack(heights), axis=0) < 1e-6
    assert uniform.sum() > 300 and np.ptp(gt) > 0.2  # the window spans at least one riser
    # holes: a riser hides a strip of the lower tread behind it, and the lateral footprint shrinks to
    # ~0.7 m on the upper tread (closer to the camera), so its outermost cells fall outside the image
    assert mask[uniform].mean() > 0.8
    ok = uniform & mask
    np.testing.assert_allclose(h[ok], gt[ok], atol=1e-4)


def test_default_pose_legs_occlude_the_cells_they_should(render_fn):
    flat = _flat_tile()
    m, d = _scene(flat, {}, STAND + [0.0, 0.0, 0.0], IDENTITY_QUAT)
    depth = render_fn(m, d, camera.ROBOT_GEOMGROUP, flat)
    h, mask = camera.depth_to_heightmap(depth, INTR, CAM_POS, CAM_MAT, IDENTITY_QUAT)
    ground = -rc.STANDING_BASE_HEIGHT_M
    sees_ground = mask & (np.abs(h - ground) < 2e-3)
    # reference occlusion: mj_ray from the camera to each cell's centre and corners, robot geoms only
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, rc.BASE_BODY)
    cam_p, _ = camera.camera_pose_world(d.xpos[base], d.xmat[base].reshape(3, 3), CAM_POS, CAM_MAT)
    gg = np.asarray(camera.ROBOT_GEOMGROUP, np.uint8)
    geomid = np.zeros(1, np.int32)
    blocked = np.zeros((5, *grid.HEIGHTMAP_SHAPE), bool)
    for k, (cx, cy) in enumerate([(0, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)]):
        for (ix, iy), c in np.ndenumerate(grid.cell_centres_base_xy()[..., 0]):
            target = np.array([c + 0.024 * cx, grid.cell_centres_base_xy()[ix, iy, 1] + 0.024 * cy, 0.0])
            vec = target - cam_p
            dist = mujoco.mj_ray(m, d, cam_p, vec / np.linalg.norm(vec), gg, 1, base, geomid)
            blocked[k, ix, iy] = 0 <= dist < np.linalg.norm(vec) - 1e-3
    fully_hidden, fully_visible = blocked.all(0), ~blocked.any(0)
    assert fully_hidden.sum() >= 8  # the feet and shins hide a real patch of ground
    assert not sees_ground[fully_hidden].any()
    assert sees_ground[fully_visible].all()
    # and with the robot's geoms excluded those same cells are ground again
    depth_free = render_fn(m, d, camera.geomgroup_mask(()), flat)
    h_free, mask_free = camera.depth_to_heightmap(depth_free, INTR, CAM_POS, CAM_MAT, IDENTITY_QUAT)
    assert mask_free.all() and np.allclose(h_free, ground, atol=1e-5)
