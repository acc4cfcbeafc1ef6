"""gaphl.evaluation.video: headless rendering of a recorded qpos sequence -> MP4 and a
contact sheet (no MJX, ~10 s)."""

import cv2
import numpy as np
import pytest

from gaphl.evaluation import video
from gaphl.sim import terrain as T

NUM_FRAMES = 20
W, H = 480, 320
FLAT_POS = np.array([[0.0, 0.0, -0.5]] + [[0.0, 0.0, T.PARK_Z_M]] * 3, np.float32)  # one real box, 3 parked
FLAT_HALF = np.array([[5.0, 5.0, 0.5]] + [[T.PARK_HALF_SIZE_M] * 3] * 3, np.float32)


@pytest.fixture(scope="module")
def backend():
    name = video.pick_backend()
    if name is None:
        pytest.skip(video.NO_BACKEND_MESSAGE)
    return name


@pytest.fixture(scope="module")
def flat_model():
    return video.render_model_with_terrain(FLAT_POS, FLAT_HALF)


@pytest.fixture(scope="module")
def standing_mp4(backend, flat_model, tmp_path_factory):
    qpos = np.tile(video.standing_qpos(flat_model), (NUM_FRAMES, 1))
    qpos[:, 0] = np.linspace(0.0, 0.4, NUM_FRAMES)  # slides forward 0.4 m (the camera follows)
    overlay = [f"cmd vx 0.50 m/s | step {i}" for i in range(NUM_FRAMES)]
    path = tmp_path_factory.mktemp("video") / "stand.mp4"
    out = video.render_rollout(None, qpos, path, overlay=overlay, width=W, height=H,
                               box_pos=FLAT_POS, box_half_size=FLAT_HALF)
    return out


def orange_pixels(frame_rgb: np.ndarray) -> int:
    """The robot's legs are orange (rgba 0.85 0.45 0.2); terrain is grey and the sky blue-grey."""
    f = frame_rgb.astype(int)
    return int(np.sum((f[..., 0] - f[..., 2] > 60) & (f[..., 0] > 100)))


def test_render_model_skips_parked_boxes(flat_model):
    import mujoco

    names = [mujoco.mj_id2name(flat_model, mujoco.mjtObj.mjOBJ_GEOM, i) or ""
             for i in range(flat_model.ngeom)]
    assert sum(n.startswith("terrain_box") for n in names) == 1
    assert flat_model.vis.global_.offwidth >= W and flat_model.vis.global_.offheight >= H


def test_probe_rejects_unknown_backend():
    works, err = video.probe_backend("no_such_backend", timeout_s=60)
    assert not works and err


def test_mismatched_overlay_is_an_error(flat_model):
    qpos = np.tile(video.standing_qpos(flat_model), (3, 1))
    with pytest.raises(ValueError, match="overlay"):
        video.render_frames(flat_model, qpos, overlay=["a", "b"])


def test_mp4_opens_with_frame_count_size_and_robot(standing_mp4):
    cap = cv2.VideoCapture(str(standing_mp4))
    assert cap.isOpened()
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(50.0)
    cap.release()
    frames, fps = video.read_mp4(standing_mp4)
    assert frames.shape == (NUM_FRAMES, H, W, 3) and fps == pytest.approx(50.0)
    assert standing_mp4.stat().st_size < 1_000_000
    first = frames[0]
    assert first.std() > 10.0  # not a uniform frame
    assert orange_pixels(first) > 300  # the legs are in view (tracking camera)
    assert orange_pixels(frames[-1]) > 300
    assert np.sum(np.all(first[:24, :260] > 230, axis=-1)) > 20  # the white overlay text, top left


def test_every_subsamples_frames_and_keeps_real_time(backend, flat_model, tmp_path):
    qpos = np.tile(video.standing_qpos(flat_model), (10, 1))
    path = video.render_rollout(flat_model, qpos, tmp_path / "sub.mp4", fps=50, every=5, width=160,
                                height=120)
    frames, fps = video.read_mp4(path)
    assert frames.shape == (2, 120, 160, 3) and fps == pytest.approx(10.0)


def test_contact_sheet_grid(standing_mp4, tmp_path):
    # 20 frames at 50 fps, one tile per 0.1 s -> frames 0, 5, 10, 15: 4 tiles, 3 columns -> 2 rows
    png = video.contact_sheet(standing_mp4, tmp_path / "sheet.png", every_s=0.1, cols=3, tile_width=240)
    sheet = cv2.imread(str(png))
    assert sheet.shape == (2 * 160, 3 * 240, 3)
    assert sheet[:160, :240].std() > 10.0 and np.all(sheet[160:, 240:] == 0)  # last row: 1 tile + 2 empty
    frames, _ = video.read_mp4(standing_mp4)
    full = video.contact_sheet(frames, tmp_path / "full.png", every_s=1.0, fps=50, cols=6, tile_width=None)
    assert cv2.imread(str(full)).shape == (H, 6 * W, 3)  # one tile (t = 0) in a row of 6
