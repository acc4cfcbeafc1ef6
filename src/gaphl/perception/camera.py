"""The under-base depth camera: pinhole model, MJX ray-cast depth, D435i-like noise, depth -> raw height map.

Paper Sec. III-E / IV-B-2: a depth camera on the underside of the base looks straight down, covering about
2.0 m (base x) x 1.0 m (base y) of ground at standing height. A depth frame is turned into a gravity-aligned
point cloud (intrinsics + extrinsics + base orientation), the points inside the 1.2 m x 0.8 m window are
binned into the ``grid.py`` cells = the *raw height map* with holes (legs occlude the ground) + a mask.

Frames and conventions
----------------------
* Camera frame (OpenCV): ``z_c`` is the optical axis, ``x_c`` points along increasing image column ``u``,
  ``y_c`` along increasing image row ``v``. Mounted under the base: ``z_c = -z_base`` (down),
  ``x_c = +x_base`` (forward), ``y_c = -y_base`` (right). So a depth image ``(height_px, width_px)`` shown
  with ``imshow`` is a top-down view with the robot's forward to the right and its left side at the top;
  columns span the 2.0 m footprint, rows the 1.0 m one.
* Depth is the z-distance along the optical axis in metres (as the RealSense reports it), not the ray
  length. Invalid pixels (no hit, beyond ``max_depth_m``, closer than ``min_depth_m``, dropouts) are 0.
* Extrinsics: camera position in the base (pelvis) frame ``cam_pos_base_m (3,)`` and the rotation matrix
  ``cam_mat_base (3, 3)`` whose columns are the camera axes expressed in the base frame.
* Base orientation: MuJoCo quaternion ``(w, x, y, z)`` of the base in the world (on the robot: the IMU).

Raw height map (``depth_to_heightmap``): value ``terrain_z - base_z`` of the *highest* point falling into a
cell (max per cell: the visible top surface; on flat ground it equals the ground truth exactly), cells with no
point are 0.0 with mask False. This function is pure and works on numpy arrays (deploy runtime, no jax
needed at call time) and on jax arrays (jit/vmap in the collection), with identical results.

Resolution: the default 64 x 32 pixels gives ~3.1 cm ground spacing at standing height, denser than the
5 cm grid, so every unoccluded cell gets at least one point on flat ground. 32 x 16 (6.25 cm spacing, the
smoke profile) is 4x cheaper but leaves sampling holes in about a third of the cells even without occlusion.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.core.rotations import array_module as _xp
from gaphl.core.rotations import axis_angle_to_mat, quat_to_mat, rot_z, yaw_of_mat
from gaphl.sim import grid
from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc

# ----------------------------------------------------------------------------------------------------------
# Configs
# ----------------------------------------------------------------------------------------------------------

# Camera axes in the base frame, as columns: x_c = +x_b, y_c = -y_b, z_c = -z_b (looking straight down).
DOWNWARD_CAM_MAT_BASE = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The simulated under-base depth camera (geometry and range; noise is separate)."""

    width_px: int = 64
    """Image columns, along base x (forward)."""
    height_px: int = 32
    """Image rows, along base y (rows run from the robot's left to its right)."""
    footprint_x_m: float = 2.0
    """Ground footprint along base x at ``nominal_camera_height_m`` (paper: 2.0 m)."""
    footprint_y_m: float = 1.0
    """Ground footprint along base y at ``nominal_camera_height_m`` (paper: 1.0 m)."""
    nominal_camera_height_m: float = rc.DEPTH_CAMERA_HEIGHT_M
    """Camera height above flat ground when the robot stands; fixes the intrinsics with the footprint."""
    min_depth_m: float = 0.1
    """Closer returns (e.g. a thigh right in front of the lens) are invalid (0)."""
    max_depth_m: float = 3.0
    """Farther returns and misses are invalid (0)."""
    pit_carve_depth_m: float = 0.0
    """0 = off. Else: a cell with no return of its own that a ray passed through more than this far below the
    nominal ground plane (``nominal_camera_height_m`` under the camera) reads as a pit: the clip floor
    ``grid.HEIGHT_RANGE_M[0]``, mask 1 (``points_to_heightmap``). Pit floors 2 m down mostly project outside
    the window or are hidden by the stones, so without it a pit is a hole, like a leg."""


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels; pixel (v, u) has its centre at (u + 0.5, v + 0.5)."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int
    carve_below_camera_m: float = 0.0
    """Pit carving (``CameraConfig.pit_carve_depth_m``): the plane this far below the camera; 0 = off."""


@dataclasses.dataclass(frozen=True)
class DepthNoiseConfig:
    """D435i-like depth noise. sigma(z) = base + linear z + quadratic z^2 (m); all zeros -> noise-free."""

    sigma_base_m: float = 0.001
    """Depth-independent noise std."""
    sigma_linear: float = 0.001
    """Std per metre of depth."""
    sigma_quadratic_per_m: float = 0.002
    """Std per metre^2 of depth (stereo error grows with z^2)."""
    pixel_dropout_prob: float = 0.01
    """Probability that any valid pixel is invalid (0)."""
    edge_threshold_m: float = 0.05
    """A pixel whose 4-neighbour depth jumps by more than this is an edge pixel."""
    edge_dropout_prob: float = 0.5
    """Probability that an edge pixel is invalid (stereo matching fails at depth discontinuities)."""


@dataclasses.dataclass(frozen=True)
class HeightmapAugmentConfig:
    """Extra noise on raw maps 'to mimic sensor artifacts and calibration errors' (paper IV-B-2)."""

    extrinsic_pos_std_m: float = 0.01
    """Per-frame std of the camera position error used when projecting (calibration error)."""
    extrinsic_rot_std_rad: float = 0.01745
    """Per-frame std of the camera rotation error (axis-angle components), ~1 deg."""
    height_bias_std_m: float = 0.02
    """Per-frame constant offset added to every valid cell."""
    cell_dropout_prob: float = 0.05
    """Probability that a valid cell becomes a hole."""


def intrinsics_from_config(cfg: CameraConfig) -> CameraIntrinsics:
    """Pinhole intrinsics such that the image covers the configured footprint at the nominal height."""
    if cfg.width_px < 2 or cfg.height_px < 2:
        raise ValueError(f"camera resolution {cfg.width_px}x{cfg.height_px} too small; use at least 2x2")
    if cfg.nominal_camera_height_m <= 0 or cfg.footprint_x_m <= 0 or cfg.footprint_y_m <= 0:
        raise ValueError(f"camera footprint/height must be positive, got {cfg}")
    return CameraIntrinsics(
        fx_px=cfg.width_px * cfg.nominal_camera_height_m / cfg.footprint_x_m,
        fy_px=cfg.height_px * cfg.nominal_camera_height_m / cfg.footprint_y_m,
        cx_px=cfg.width_px / 2.0,
        cy_px=cfg.height_px / 2.0,
        width_px=cfg.width_px,
        height_px=cfg.height_px,
        carve_below_camera_m=cfg.nominal_camera_height_m + cfg.pit_carve_depth_m if cfg.pit_carve_depth_m > 0
        else 0.0,
    )


def default_extrinsics(cam_pos_base_m: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(cam_pos_base_m (3,), cam_mat_base (3, 3)) for a camera at ``cam_pos_base_m`` looking straight down."""
    return np.asarray(cam_pos_base_m, np.float32).reshape(3), np.asarray(DOWNWARD_CAM_MAT_BASE, np.float32)


def pixel_rays_cam(intr: CameraIntrinsics) -> np.ndarray:
    """Un-normalised ray directions in the camera frame with z = 1, shape (height_px, width_px, 3)."""
    u = (np.arange(intr.width_px) + 0.5 - intr.cx_px) / intr.fx_px
    v = (np.arange(intr.height_px) + 0.5 - intr.cy_px) / intr.fy_px
    uu, vv = np.meshgrid(u, v, indexing="xy")  # (H, W)
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------
# Depth -> gravity-aligned point cloud -> raw height map (the deploy runtime's function)
# ----------------------------------------------------------------------------------------------------------


def depth_to_points_yaw_frame(depth_m, intr: CameraIntrinsics, cam_pos_base_m, cam_mat_base, base_quat_wxyz):
    """Back-project a depth image into the gravity-aligned, yaw-rotated base frame.

    Args:
      depth_m: (H, W) depth along the optical axis, 0 = invalid.
      intr: pinhole intrinsics matching (H, W).
      cam_pos_base_m: (3,) camera position in the base frame.
      cam_mat_base: (3, 3) camera axes (columns) in the base frame.
      base_quat_wxyz: (4,) base orientation in the world.
    Returns:
      points (H*W, 3) relative to the base origin: x, y along the base heading, z = world z - base z;
      valid (H*W,) bool.
    """
    xp = _xp(depth_m, cam_pos_base_m, cam_mat_base, base_quat_wxyz)
    if depth_m.shape != (intr.height_px, intr.width_px):
        raise ValueError(f"depth image has shape {depth_m.shape}, intrinsics expect "
                         f"{(intr.height_px, intr.width_px)}")
    rays = xp.asarray(pixel_rays_cam(intr)).reshape(-1, 3)
    depth = xp.reshape(depth_m, (-1,)).astype(xp.float32)
    valid = depth > 0
    pts_cam = rays * depth[:, None]
    pts_base = pts_cam @ xp.asarray(cam_mat_base, xp.float32).T + xp.asarray(cam_pos_base_m, xp.float32)
    base_mat = quat_to_mat(xp.asarray(base_quat_wxyz, xp.float32))
    yaw_mat = rot_z(yaw_of_mat(base_mat))
    # world-relative (gravity aligned) then undo the heading: p_yaw = Rz(yaw)^T R_wb p_base
    to_yaw = yaw_mat.T @ base_mat
    pts_yaw = pts_base @ to_yaw.T
    return pts_yaw, valid


def _bin_max(xp, xy, valid, value):
    """Max of ``value`` per grid cell of the points ``xy`` (N, 2) -> (NUM_CELLS,), -inf where no point."""
    half_x = grid.LENGTH_X_M / 2 + grid.CELL_SIZE_M / 2
    half_y = grid.LENGTH_Y_M / 2 + grid.CELL_SIZE_M / 2
    ix = xp.floor((xy[:, 0] + half_x) / grid.CELL_SIZE_M).astype(xp.int32)
    iy = xp.floor((xy[:, 1] + half_y) / grid.CELL_SIZE_M).astype(xp.int32)
    inside = valid & (ix >= 0) & (ix < grid.NUM_X) & (iy >= 0) & (iy < grid.NUM_Y)
    flat = xp.where(inside, ix * grid.NUM_Y + iy, grid.NUM_CELLS)  # dummy bin for outside points
    z = xp.where(inside, value, -xp.inf).astype(xp.float32)
    if xp is np:
        best = np.full(grid.NUM_CELLS + 1, -np.inf, np.float32)
        np.maximum.at(best, flat, z)
    else:
        best = jnp.full(grid.NUM_CELLS + 1, -jnp.inf, jnp.float32).at[flat].max(z)
    return best[: grid.NUM_CELLS]


def points_to_heightmap(points_yaw, valid, cam_yaw=None, carve_z_m=None):
    """Bin yaw-frame points into the 25 x 17 grid, max height per cell (+ optional pit carving).

    Args:
      points_yaw: (N, 3) points, x/y in the yaw-aligned base frame, z = terrain z - base z.
      valid: (N,) bool.
      cam_yaw, carve_z_m: pit carving (both or neither): the camera position (3,) in the same frame and the
        plane z (same frame). A cell without a point of its own where a ray from ``cam_yaw`` to a valid point
        below ``carve_z_m`` crosses that plane reads ``grid.HEIGHT_RANGE_M[0]`` with mask True.
    Returns:
      height (25, 17) float32 (0 where empty; else clipped to grid.HEIGHT_RANGE_M), mask (25, 17) bool.
    """
    xp = _xp(points_yaw, valid)
    best = _bin_max(xp, points_yaw[:, :2], valid, points_yaw[:, 2])
    mask = xp.isfinite(best)
    height = xp.where(mask, grid.clip_heights(best), 0.0).astype(xp.float32)
    if carve_z_m is not None:
        deep = valid & (points_yaw[:, 2] < carve_z_m)
        t = (carve_z_m - cam_yaw[2]) / xp.where(deep, points_yaw[:, 2] - cam_yaw[2], -1.0)
        crossing = cam_yaw[None, :2] + t[:, None] * (points_yaw[:, :2] - cam_yaw[None, :2])
        carved = xp.isfinite(_bin_max(xp, crossing, deep, xp.zeros_like(t))) & ~mask
        height = xp.where(carved, xp.float32(grid.HEIGHT_RANGE_M[0]), height).astype(xp.float32)
        mask = mask | carved
    return xp.reshape(height, grid.HEIGHTMAP_SHAPE), xp.reshape(mask, grid.HEIGHTMAP_SHAPE)


def depth_to_heightmap(depth_m, intr: CameraIntrinsics, cam_pos_base_m, cam_mat_base, base_quat_wxyz):
    """Depth image -> raw egocentric height map with holes (the paper's H^raw) and its validity mask.

    Pure function of (depth, intrinsics, extrinsics, base orientation); numpy in -> numpy out, jax in -> jax
    out (jit/vmap-able). Shapes: depth (H, W) -> height (25, 17) float32 [terrain_z - base_z, 0 in holes],
    mask (25, 17) bool.
    """
    pts, valid = depth_to_points_yaw_frame(depth_m, intr, cam_pos_base_m, cam_mat_base, base_quat_wxyz)
    if not intr.carve_below_camera_m:
        return points_to_heightmap(pts, valid)
    xp = _xp(depth_m, cam_pos_base_m, cam_mat_base, base_quat_wxyz)
    base_mat = quat_to_mat(xp.asarray(base_quat_wxyz, xp.float32))
    cam_yaw = (rot_z(yaw_of_mat(base_mat)).T @ base_mat) @ xp.asarray(cam_pos_base_m, xp.float32)
    return points_to_heightmap(pts, valid, cam_yaw, cam_yaw[2] - intr.carve_below_camera_m)


# ----------------------------------------------------------------------------------------------------------
# Ray casting (simulation)
# ----------------------------------------------------------------------------------------------------------


def camera_pose_world(base_pos_w, base_mat_w, cam_pos_base_m, cam_mat_base):
    """Camera position (3,) and axes (3, 3) in the world from the base pose and the extrinsics."""
    return base_pos_w + base_mat_w @ cam_pos_base_m, base_mat_w @ cam_mat_base


def ray_dirs_world(intr: CameraIntrinsics, cam_mat_w):
    """Unit ray directions in the world (H*W, 3) and the factor 1/|ray_cam| turning ray length into depth."""
    rays = jnp.asarray(pixel_rays_cam(intr)).reshape(-1, 3)
    norm = jnp.linalg.norm(rays, axis=-1)
    return (rays / norm[:, None]) @ cam_mat_w.T, 1.0 / norm


def ray_distances_to_depth(dist, inv_norm, cfg: CameraConfig, intr: CameraIntrinsics):
    """Ray lengths (H*W,) (-1 = miss) -> depth image (H, W), invalid = 0 (miss or out of range)."""
    depth = dist * inv_norm
    ok = (dist >= 0) & (depth >= cfg.min_depth_m) & (depth <= cfg.max_depth_m)
    return jnp.where(ok, depth, 0.0).astype(jnp.float32).reshape(intr.height_px, intr.width_px)


def with_terrain_hits(dist, terrain: T.Terrain | None, cam_pos_w, vecs):
    """Ray lengths (R,) (-1 = miss) with the boxes and pit floor of ``terrain`` ((M, 3) arrays) hit too."""
    if terrain is None:
        return dist
    dist_t = T.ray_distance(terrain, jnp.broadcast_to(cam_pos_w, vecs.shape), vecs)  # inf = miss
    best = jnp.minimum(jnp.where(dist < 0, jnp.inf, dist), dist_t)
    return jnp.where(jnp.isinf(best), -1.0, best)


def render_depth(
    m,
    d,
    cfg: CameraConfig,
    intr: CameraIntrinsics,
    cam_pos_base_m,
    cam_mat_base,
    base_body_id: int,
    geomgroup: Sequence[int] = (),
    terrain: T.Terrain | None = None,
):
    """Noise-free depth image (H, W) of one MJX state at the poses it holds (``d.xpos``, ``d.geom_xpos``).

    Rays hit the model geoms selected by ``geomgroup`` (MuJoCo's 6-group mask; empty = all) except those of
    ``base_body_id`` (the camera's own body), so the legs occlude the ground. If ``terrain`` ((M, 3) arrays)
    is given, rays also hit all its boxes and the pit floor through ``terrain.ray_distance``: use it with
    ``geomgroup=ROBOT_GEOMGROUP`` because the model's collision slots hold only the boxes nearest the feet,
    while the camera sees the whole 2 m x 1 m footprint. jit/vmap-able (static: cfg, intr, ids, geomgroup).
    :func:`capture` takes the env's frames through the physics backend instead.
    """
    cam_pos_w, cam_mat_w = camera_pose_world(
        d.xpos[base_body_id], d.xmat[base_body_id], jnp.asarray(cam_pos_base_m), jnp.asarray(cam_mat_base)
    )
    vecs, inv_norm = ray_dirs_world(intr, cam_mat_w)
    from gaphl.sim import physics  # local: numpy-only users of this module (deploy runtime) never load mjx

    dist = physics.mjx_ray_distances(m, d, jnp.broadcast_to(cam_pos_w, vecs.shape), vecs, tuple(geomgroup),
                                     base_body_id)
    return ray_distances_to_depth(with_terrain_hits(dist, terrain, cam_pos_w, vecs), inv_norm, cfg, intr)


def extrinsics_from_model(mj_model) -> tuple[np.ndarray, np.ndarray]:
    """(cam_pos_base_m (3,), cam_mat_base (3, 3)) of the ``DEPTH_CAMERA_SITE`` site in its (base) body frame.

    The site's axes are the camera axes (z = optical axis, pointing down at the default pose).
    """
    import mujoco

    sid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, rc.DEPTH_CAMERA_SITE)
    if sid < 0:
        raise ValueError(f"model has no site {rc.DEPTH_CAMERA_SITE!r}; regenerate "
                         "src/gaphl/sim/robot/oli.xml")
    body = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_BODY, int(mj_model.site_bodyid[sid]))
    if body != rc.BASE_BODY:
        raise ValueError(f"site {rc.DEPTH_CAMERA_SITE!r} is on body {body!r}, expected {rc.BASE_BODY!r}")
    mat = quat_to_mat(np.asarray(mj_model.site_quat[sid], np.float64))
    return mj_model.site_pos[sid].astype(np.float32), mat.astype(np.float32)


def geomgroup_mask(groups: Sequence[int]) -> tuple[int, ...]:
    """MuJoCo's 6-entry geom-group inclusion mask with the given groups enabled."""
    return tuple(1 if g in groups else 0 for g in range(6))


# Rays against the robot's own bodies only (legs, feet, arms); terrain comes from terrain.ray_distance.
ROBOT_GEOMGROUP = geomgroup_mask((rc.GEOM_GROUP_ROBOT_COLLISION, rc.GEOM_GROUP_ROBOT_BODY))


# ----------------------------------------------------------------------------------------------------------
# Noise and augmentation (jax)
# ----------------------------------------------------------------------------------------------------------


def depth_sigma_m(depth_m, cfg: DepthNoiseConfig):
    """Depth noise std (m) at depth z: base + linear z + quadratic z^2."""
    return cfg.sigma_base_m + cfg.sigma_linear * depth_m + cfg.sigma_quadratic_per_m * depth_m**2


def edge_pixels(depth_m, threshold_m: float):
    """(H, W) bool: a 4-neighbour differs by more than ``threshold_m`` (invalid neighbours count as edges)."""
    p = jnp.pad(depth_m, 1, mode="edge")
    c = p[1:-1, 1:-1]
    jumps = [jnp.abs(c - p[:-2, 1:-1]), jnp.abs(c - p[2:, 1:-1]), jnp.abs(c - p[1:-1, :-2]),
             jnp.abs(c - p[1:-1, 2:])]
    return jnp.any(jnp.stack(jumps) > threshold_m, axis=0)


def apply_depth_noise(key, depth_m, cfg: DepthNoiseConfig):
    """Noisy depth (H, W): Gaussian sigma(z), random and edge dropouts; invalid pixels stay/become 0."""
    k_noise, k_drop, k_edge = jax.random.split(key, 3)
    valid = depth_m > 0
    noisy = depth_m + depth_sigma_m(depth_m, cfg) * jax.random.normal(k_noise, depth_m.shape)
    drop = jax.random.uniform(k_drop, depth_m.shape) < cfg.pixel_dropout_prob
    drop |= edge_pixels(depth_m,
                        cfg.edge_threshold_m) & (jax.random.uniform(k_edge,
                                                                    depth_m.shape) < cfg.edge_dropout_prob)
    keep = valid & ~drop & (noisy > 0)
    return jnp.where(keep, noisy, 0.0).astype(jnp.float32)


def perturb_extrinsics(key, cam_pos_base_m, cam_mat_base, cfg: HeightmapAugmentConfig):
    """Calibration error: a random small offset of the camera position (3,) and rotation (3, 3)."""
    k_pos, k_rot = jax.random.split(key)
    pos = jnp.asarray(cam_pos_base_m) + cfg.extrinsic_pos_std_m * jax.random.normal(k_pos, (3,))
    rot = axis_angle_to_mat(cfg.extrinsic_rot_std_rad * jax.random.normal(k_rot, (3,)))
    return pos, rot @ jnp.asarray(cam_mat_base)


def augment_heightmap(key, height, mask, cfg: HeightmapAugmentConfig):
    """Per-frame height bias on valid cells and random cell dropout. (25, 17) in -> (25, 17) out."""
    k_bias, k_drop = jax.random.split(key)
    bias = cfg.height_bias_std_m * jax.random.normal(k_bias, ())
    mask = mask & (jax.random.uniform(k_drop, mask.shape) >= cfg.cell_dropout_prob)
    return jnp.where(mask, height + bias, 0.0).astype(jnp.float32), mask


def raw_heightmap_augmented(key, depth_m, intr: CameraIntrinsics, cam_pos_base_m, cam_mat_base,
                            base_quat_wxyz,
                            cfg: HeightmapAugmentConfig):
    """Training input: project with perturbed extrinsics, then bias + cell dropout. -> (25, 17), (25, 17)."""
    k_ext, k_map = jax.random.split(key)
    pos, mat = perturb_extrinsics(k_ext, cam_pos_base_m, cam_mat_base, cfg)
    height, mask = depth_to_heightmap(depth_m, intr, pos, mat, base_quat_wxyz)
    return augment_heightmap(k_map, height, mask, cfg)


def footprint_at_height_m(intr: CameraIntrinsics, camera_height_m: float) -> tuple[float, float]:
    """Ground footprint (along base x, along base y) in metres of a downward camera at a given height."""
    return (intr.width_px * camera_height_m / intr.fx_px, intr.height_px * camera_height_m / intr.fy_px)


# ----------------------------------------------------------------------------------------------------------
# The rig: everything needed to take a frame in simulation (collection, evaluation with the U-Net)
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DepthRig:
    """Camera + noise + mounting on a model's base body; hashable, so it can be closed over in ``jax.jit``."""

    camera: CameraConfig
    noise: DepthNoiseConfig
    intrinsics: CameraIntrinsics
    cam_pos_base_m: tuple[float, float, float]
    cam_mat_base: tuple[tuple[float, float, float], ...]
    base_body_id: int


def make_rig(mj_model, camera_cfg: CameraConfig = CameraConfig(), noise: DepthNoiseConfig = DepthNoiseConfig()
             ) -> DepthRig:
    """The depth rig of a scene model (``scene.load_scene`` or the bare robot): site
    extrinsics, base body id."""
    import mujoco

    pos, mat = extrinsics_from_model(mj_model)
    base = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, rc.BASE_BODY)
    return DepthRig(camera=camera_cfg, noise=noise, intrinsics=intrinsics_from_config(camera_cfg),
                    cam_pos_base_m=tuple(float(v) for v in pos),
                    cam_mat_base=tuple(tuple(float(v) for v in row) for row in mat), base_body_id=int(base))


CAPTURE_NUM_BOXES = 64
"""Terrain boxes nearest the base that ``capture`` ray-casts (they cover the 2 m x 1 m footprint; measured:
identical depth to the full 260-box tile on all six terrain types at level 9, up to the tile edge)."""


class RobotRays(Protocol):
    """What :func:`capture` needs of a physics backend (``gaphl.sim.physics``)."""

    def ray(self, data, pnt, vec, geomgroup: Sequence[int], bodyexclude: int) -> jax.Array:
        """(N, R) ray lengths (-1 = miss) from ``pnt`` along ``vec`` (N, R, 3) to the geoms of N env states
        placed by their ``qpos``."""


def capture(rig: DepthRig, physics: RobotRays, data, terrain: T.Terrain, keys,
            augment: HeightmapAugmentConfig | None = None) -> dict:
    """One simulated frame of each of N envs (every leaf batched; ``keys`` (N, 2)).

    The frame is of the state ``data.qpos`` (the camera at the base pose of the free joint, the robot's geoms
    where that ``qpos`` places them): depth is ray-cast against the robot's geoms through the physics
    backend (``physics.ray``: ``mjx.ray`` or ``mujoco.batch``'s ``ray``, camera body excluded) and against the
    full terrain tile (``terrain.ray_distance``), then corrupted by ``rig.noise``; the raw map is projected
    with the nominal extrinsics (``augment=None``, the deploy-time function) or with the
    calibration/bias/dropout augmentation. Returns, per env, ``depth_m`` (H, W) noisy, ``depth_clean_m``
    (H, W), ``height_raw`` (25, 17), ``height_mask`` (25, 17) bool, ``base_pos_m`` (3,), ``base_quat_wxyz``
    (4,).
    """
    pos = jnp.asarray(rig.cam_pos_base_m, jnp.float32)
    mat = jnp.asarray(rig.cam_mat_base, jnp.float32)
    base_pos, base_quat = data.qpos[:, 0:3], data.qpos[:, 3:7]  # the base's free joint
    base_quat = base_quat / jnp.linalg.norm(base_quat, axis=-1, keepdims=True)  # as kinematics normalize it

    def rays(p, q):
        cam_pos_w, cam_mat_w = camera_pose_world(p, quat_to_mat(q), pos, mat)
        return (cam_pos_w, *ray_dirs_world(rig.intrinsics, cam_mat_w))

    cam_pos_w, vecs, inv_norm = jax.vmap(rays)(base_pos, base_quat)
    robot = physics.ray(data, jnp.broadcast_to(cam_pos_w[:, None], vecs.shape), vecs, ROBOT_GEOMGROUP,
                        rig.base_body_id)

    def frame(dist, cam_pos_w, vecs, inv_norm, base_pos, base_quat, terrain, key):
        k_noise, k_aug = jax.random.split(key)
        if terrain.box_pos.shape[0] > CAPTURE_NUM_BOXES:  # the nearest boxes only: 4x fewer ray-box tests
            from gaphl.sim import scene  # scene imports mujoco/mjx; keep camera's numpy path free of it

            terrain = T.Terrain(*scene.select_slots(terrain, base_pos[None, :2], CAPTURE_NUM_BOXES))
        dist = with_terrain_hits(dist, terrain, cam_pos_w, vecs)
        clean = ray_distances_to_depth(dist, inv_norm, rig.camera, rig.intrinsics)
        noisy = apply_depth_noise(k_noise, clean, rig.noise)
        if augment is None:
            height, mask = depth_to_heightmap(noisy, rig.intrinsics, pos, mat, base_quat)
        else:
            height, mask = raw_heightmap_augmented(k_aug, noisy, rig.intrinsics, pos, mat, base_quat, augment)
        return {"depth_m": noisy, "depth_clean_m": clean, "height_raw": height, "height_mask": mask,
                "base_pos_m": base_pos, "base_quat_wxyz": base_quat}

    return jax.vmap(frame)(robot, cam_pos_w, vecs, inv_norm, base_pos, base_quat, terrain, keys)
