"""Pit carving in the deploy bundle (issue #32, item 2): deploy.json carries the carve plane of the camera the
U-Net was trained with, and the runtime builds the raw map with the same intrinsics, so the same pits."""

import numpy as np
import pytest

from gaphl.deploy import bundle as B
from gaphl.deploy import runtime
from gaphl.deploy.export import default_deploy_config
from gaphl.perception import camera
from gaphl.sim import grid


def _bundle(tmp_path, cam):
    cfg = default_deploy_config(history_length=5, action_scale_rad=0.25, camera_config=cam)
    tmp_path.mkdir()
    for i, rel in enumerate(cfg.onnx_files):
        (tmp_path / rel).write_bytes(f"file {i}".encode())
    B.write_deploy_json(tmp_path, cfg)
    return B.load_bundle(tmp_path)


def test_the_runtime_carves_the_pits_the_training_camera_carves(tmp_path):
    cam = camera.CameraConfig(pit_carve_depth_m=0.3)
    cfg = _bundle(tmp_path / "on", cam)
    assert cfg.camera_carve_below_camera_m == pytest.approx(cam.nominal_camera_height_m + 0.3)
    assert runtime.camera_intrinsics(cfg) == camera.intrinsics_from_config(cam)  # the stage-02 intrinsics
    # flat ground with a pit 2 m deep in front: its floor falls outside the map; the rays crossing the carve
    # plane mark the cells in between as the clip floor
    depth = np.full((cam.height_px, cam.width_px), cam.nominal_camera_height_m, np.float32)
    depth[:, 40:] = cam.nominal_camera_height_m + 2.0
    pose = (np.asarray(cfg.camera_pos_in_base_m, np.float32),
            np.asarray(cfg.camera_rot_in_base, np.float32).reshape(3, 3), np.array([1, 0, 0, 0], np.float32))
    raw, mask = camera.depth_to_heightmap(depth, runtime.camera_intrinsics(cfg), *pose)
    off = _bundle(tmp_path / "off", camera.CameraConfig())
    assert off.camera_carve_below_camera_m == 0.0
    raw0, mask0 = camera.depth_to_heightmap(depth, runtime.camera_intrinsics(off), *pose)
    carved = mask & ~mask0
    assert carved.any() and np.all(raw[carved] == np.float32(grid.HEIGHT_RANGE_M[0]))
    np.testing.assert_array_equal(raw[mask0], raw0[mask0])  # cells with a return of their own: unchanged


def test_a_bundle_written_before_the_field_loads_with_carving_off():
    d = default_deploy_config(history_length=5, action_scale_rad=0.25).to_json_dict()
    del d["camera_carve_below_camera_m"]
    assert B.DeployConfig.from_json_dict(d).camera_carve_below_camera_m == 0.0
