"""Videos of recorded rollouts: headless MuJoCo rendering -> MP4 (OpenCV), plus a contact-sheet PNG.

    backend = video.pick_backend()            # "egl" / "osmesa" / None (then print NO_BACKEND_MESSAGE, skip)
    video.render_rollout(mj_model, qpos, "walk.mp4", overlay=lines, box_pos=pos, box_half_size=half)
    video.contact_sheet("walk.mp4", "walk.png")  # one frame per second in a grid

Rendering replays recorded generalized positions (``qpos`` [T, nq]: set ``data.qpos``, ``mj_forward``, draw):
no physics runs, so any recording of the robot's qpos (MJX rollouts, sim-to-sim, the play viewer) renders
the same way. The camera tracks the base body (``pelvis``) from behind-left.

GL backend. MuJoCo's ``mujoco.Renderer`` takes its OpenGL backend from ``MUJOCO_GL`` *when ``import mujoco``
runs*, which in this project is long before a video is wanted (every gaphl module imports mujoco), and its
default (GLFW) needs a display. So :func:`pick_backend` probes the headless backends in subprocesses (a
backend that crashes cannot take the caller down) and :class:`OffscreenRenderer` opens the chosen backend's
GL context itself and then makes the same calls ``mujoco.Renderer`` makes (MjrContext, mjv_updateScene,
mjr_render, mjr_readPixels). Nothing here sets an environment variable of the calling process.

Terrain. The env's MJX model holds only K terrain slots (``gaphl.sim.scene``); a rollout's full box list is
data (``box_pos`` / ``box_half_size`` [M, 3]). :func:`render_model_with_terrain` builds a render-only model
with every non-parked box as a static geom (``scene.full_terrain_scene_xml``); the robot, and so the qpos
layout, is the same as the env's.
"""

from __future__ import annotations

import functools
import importlib
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import mujoco
import numpy as np

from gaphl.core.fileio import write_atomic
from gaphl.deploy import native_loop
from gaphl.sim.robot import constants as rc

HEADLESS_BACKENDS = ("egl", "osmesa")
"""Tried in this order when MUJOCO_GL is not set."""
NO_BACKEND_MESSAGE = ("video: skipped, no headless OpenGL backend works here (MUJOCO_GL=egl and osmesa both "
                      "failed); on Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri (EGL) "
                      "or libosmesa6")
_GL_MODULES = {"egl": "mujoco.egl", "osmesa": "mujoco.osmesa", "glfw": "mujoco.glfw", "glx": "mujoco.glfw"}
_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><light pos="0 0 3"/><geom type="box" size=".1 .1 .1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 64, 64)
r.update_scene(d)
px = r.render()
r.close()
assert px.shape == (64, 64, 3) and px.any(), "blank frame"
print("ok")
"""

CAMERA_DISTANCE_M = 3.2
CAMERA_AZIMUTH_DEG = -35.0
"""Looking along +x turned 35 deg to the right: the camera sits behind the robot and to its left."""
CAMERA_ELEVATION_DEG = -18.0
FONT = cv2.FONT_HERSHEY_SIMPLEX


# ---------------------------------------------------------------------------------------------------------
# GL backend
# ---------------------------------------------------------------------------------------------------------
def probe_backend(name: str, timeout_s: float = 60.0) -> tuple[bool, str]:
    """Renders one 64x64 frame with ``MUJOCO_GL=name`` in a fresh interpreter. Returns
    (works, last error line)."""
    env = {**os.environ, "MUJOCO_GL": name}
    env.pop("PYOPENGL_PLATFORM", None)  # let mujoco.egl / mujoco.osmesa pick theirs
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return False, f"timed out after {timeout_s:g} s"
    if proc.returncode == 0 and proc.stdout.strip().endswith("ok"):
        return True, ""
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    return False, lines[-1] if lines else f"exit code {proc.returncode}"


@functools.lru_cache(maxsize=1)
def pick_backend() -> str | None:
    """The MuJoCo GL backend videos render with: ``MUJOCO_GL`` if set (and it works), else the first of
    ``HEADLESS_BACKENDS`` that renders a frame in a subprocess; None if none does. Cached per process."""
    wanted = os.environ.get("MUJOCO_GL", "").strip().lower()
    for name in (wanted,) if wanted else HEADLESS_BACKENDS:
        if name in _GL_MODULES and probe_backend(name)[0]:
            return name
    return None


class OffscreenRenderer:
    """RGB frames of a model in an offscreen buffer of the given GL backend (what ``mujoco.Renderer`` does,
    with the backend chosen at construction instead of at ``import mujoco``). Use as a context manager."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int, backend: str):
        self._gl = self._ctx = None  # close() is safe if a step below raises
        if backend not in _GL_MODULES:
            raise ValueError(f"unknown GL backend {backend!r}; expected one of {sorted(_GL_MODULES)}")
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(f"{width}x{height} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offwidth}x{model.vis.global_.offheight} (<visual><global "
                             "offwidth/offheight>)")
        self.model, self.width, self.height = model, width, height
        self._gl = importlib.import_module(_GL_MODULES[backend]).GLContext(width, height)
        self._gl.make_current()
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        # shadow maps over a 30 m scene: stripes, and slow
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.option = mujoco.MjvOption()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.zeros((height, width, 3), np.uint8)

    def render(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> np.ndarray:
        """(H, W, 3) uint8 RGB of ``data`` (kinematics must be current: call mj_forward first)."""
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self.option, None, camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self.scene)
        mujoco.mjr_render(self._rect, self.scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> OffscreenRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------------
# Models and camera
# ---------------------------------------------------------------------------------------------------------
def render_model_with_terrain(box_pos: np.ndarray, box_half_size: np.ndarray, width: int = 640,
                              height: int = 480) -> mujoco.MjModel:
    """Robot + pit floor + every non-parked box of (box_pos, box_half_size) [M, 3] as static geoms, for video.

    Render-only touches: the terrain gets a 0.5 m checker (on flat ground a tracking camera shows motion only
    through it), a sky gradient, no MSAA (half the time per frame on a CPU rasterizer), and an offscreen
    buffer of at least ``width`` x ``height``. The qpos layout is the env's (only the robot has joints)."""
    import xml.etree.ElementTree as ET

    from gaphl.sim import scene
    from gaphl.sim import terrain as T
    from gaphl.sim.robot import robot_xml

    ter = T.Terrain(np.asarray(box_pos, np.float32).reshape(-1, 3),
                    np.asarray(box_half_size, np.float32).reshape(-1, 3))
    root = ET.fromstring(scene.full_terrain_scene_xml(robot_xml(), ter))
    asset = root.find("asset")
    ET.SubElement(asset, "texture", name="render_checker", type="2d", builtin="checker", width="64",
                  height="64",
                  rgb1="0.55 0.58 0.62", rgb2="0.42 0.45 0.5")
    ET.SubElement(asset, "texture", type="skybox", builtin="gradient", width="16", height="256",
                  rgb1="0.55 0.7 0.85", rgb2="0.1 0.12 0.15")
    for mat in asset.iter("material"):
        if mat.get("name") == scene.TERRAIN_MATERIAL:
            mat.attrib.update(texture="render_checker", texrepeat="2 2", texuniform="true")
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    model.vis.quality.offsamples = 0
    return model


def tracking_camera(model: mujoco.MjModel, body: str = rc.BASE_BODY) -> mujoco.MjvCamera:
    """A camera that follows ``body`` from behind-left (world-fixed orientation, see CAMERA_* constants)."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = model.body(body).id
    cam.distance = CAMERA_DISTANCE_M
    cam.azimuth = CAMERA_AZIMUTH_DEG
    cam.elevation = CAMERA_ELEVATION_DEG
    return cam


def standing_qpos(model: mujoco.MjModel) -> np.ndarray:
    """(nq,) the robot standing at the origin in the default pose (feet on z = 0): the
    native loop's spawn pose."""
    return native_loop.spawn_qpos(model, rc.JOINT_NAMES, rc.DEFAULT_POSE_RAD, rc.STANDING_BASE_HEIGHT_M)


def draw_text(frame: np.ndarray, lines: str | Sequence[str], scale: float = 0.45, bottom: bool = False
              ) -> np.ndarray:
    """Draws text lines (a str may hold several, separated by newlines) at the top (or bottom) left, white on
    a dark outline so they read on sky and on ground. In place; returns ``frame``."""
    if isinstance(lines, str):
        lines = lines.split("\n")
    step = int(round(22 * scale / 0.45))
    y = frame.shape[0] - 8 - step * (len(lines) - 1) if bottom else 18
    for line in lines:
        for dx, dy in ((-1, -1), (-1, 1), (1, -1), (1, 1), (0, 0)):  # a 1-px dark outline, then the text
            color = (255, 255, 255) if dx == dy == 0 else (0, 0, 0)
            cv2.putText(frame, line, (8 + dx, y + dy), FONT, scale, color, 1, cv2.LINE_AA)
        y += step
    return frame


# ---------------------------------------------------------------------------------------------------------
# Rollout -> MP4 -> contact sheet
# ---------------------------------------------------------------------------------------------------------
def render_frames(mj_model: mujoco.MjModel | None, qpos: np.ndarray, overlay: Sequence[str] | None = None,
                  width: int = 480, height: int = 320, box_pos: np.ndarray | None = None,
                  box_half_size: np.ndarray | None = None, every: int = 1) -> np.ndarray:
    """RGB frames (N, H, W, 3) uint8 of ``qpos[::every]``; see :func:`render_rollout` for the arguments."""
    backend = pick_backend()
    if backend is None:
        raise RuntimeError(NO_BACKEND_MESSAGE)
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2:
        raise ValueError(f"qpos must be [T, nq], got shape {qpos.shape}")
    if overlay is not None and len(overlay) != len(qpos):
        raise ValueError(f"overlay has {len(overlay)} entries for {len(qpos)} frames (one per qpos row)")
    if box_pos is not None:
        model = render_model_with_terrain(box_pos, box_half_size, width, height)
    elif mj_model is not None:
        model = mj_model
    else:
        raise ValueError("pass mj_model (whose geoms are drawn) or box_pos/box_half_size (terrain boxes)")
    if (mj_model is not None and mj_model.nq != model.nq) or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos has {qpos.shape[1]} columns, the render model nq = {model.nq}")
    data = mujoco.MjData(model)
    cam = tracking_camera(model)
    frames = []
    with OffscreenRenderer(model, width, height, backend) as renderer:
        for t in range(0, len(qpos), max(1, int(every))):
            data.qpos[:] = qpos[t]
            mujoco.mj_forward(model, data)
            frame = renderer.render(data, cam)
            if overlay is not None and overlay[t]:
                draw_text(frame, overlay[t])
            frames.append(frame)
    return np.stack(frames) if frames else np.zeros((0, height, width, 3), np.uint8)


def write_mp4(frames: np.ndarray, path_mp4: str | os.PathLike, fps: float) -> Path:
    """(N, H, W, 3) RGB uint8 -> MP4 (fourcc mp4v)."""
    path = Path(path_mp4)
    path.parent.mkdir(parents=True, exist_ok=True)
    n, h, w, _ = frames.shape
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot open an mp4v writer for {path}")
    try:
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def render_rollout(mj_model: mujoco.MjModel | None, qpos: np.ndarray, path_mp4: str | os.PathLike,
                   fps: float = 50.0, overlay: Sequence[str] | None = None, width: int = 480,
                   height: int = 320,
                   box_pos: np.ndarray | None = None, box_half_size: np.ndarray | None = None,
                   every: int = 1) -> Path:
    """Replays recorded generalized positions and writes an MP4.

    Args:
      mj_model: the model ``qpos`` belongs to; its geoms are drawn unless ``box_pos`` is given (then it is
        only checked for the same nq and may be None).
      qpos: [T, nq] one row per control step (``fps`` rows per second).
      path_mp4: output file (folders are created).
      fps: rate of the qpos rows; the video plays in real time at ``fps / every``.
      overlay: one text per row ("" for none; newlines split lines), drawn at the top left.
      width, height: video size (480x320 keeps a 12 s clip at about 1 MB).
      box_pos, box_half_size: [M, 3] terrain boxes of this rollout (parked ones skipped); see
        :func:`render_model_with_terrain`.
      every: render every ``every``-th row.
    Raises RuntimeError(NO_BACKEND_MESSAGE) when :func:`pick_backend` finds no backend; check it first.
    """
    frames = render_frames(mj_model, qpos, overlay, width, height, box_pos, box_half_size, every)
    return write_mp4(frames, path_mp4, fps / max(1, int(every)))


def read_mp4(path_mp4: str | os.PathLike) -> tuple[np.ndarray, float]:
    """(frames (N, H, W, 3) RGB uint8, fps) of a video file."""
    cap = cv2.VideoCapture(str(path_mp4))
    if not cap.isOpened():
        raise FileNotFoundError(f"cannot open video {path_mp4}")
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    cap.release()
    if not frames:
        raise ValueError(f"{path_mp4} holds no frames")
    return np.stack(frames), fps


def contact_sheet(frames: np.ndarray | str | os.PathLike, path_png: str | os.PathLike, every_s: float = 1.0,
                  fps: float | None = None, cols: int = 6, tile_width: int | None = 240) -> Path:
    """A PNG grid of one frame every ``every_s`` seconds (first frame at t = 0), labelled with its time.

    Args:
      frames: (N, H, W, 3) RGB uint8, or the path of a video (its fps is read from the file).
      fps: frame rate of ``frames`` (default 50; for a video path the file's rate unless given).
      cols: tiles per row; rows = ceil(tiles / cols); unused cells are black.
      tile_width: tiles are resized to this width (aspect kept); None keeps the frame size.
    """
    if isinstance(frames, (str, os.PathLike)):
        frames, file_fps = read_mp4(frames)
        fps = fps or file_fps
    fps = fps or 50.0
    frames = np.asarray(frames)
    idx = np.arange(0, len(frames), max(1, int(round(every_s * fps))))
    h, w = frames.shape[1:3]
    tw, th = (w, h) if tile_width is None else (int(tile_width), int(round(h * tile_width / w)))
    rows = int(np.ceil(len(idx) / cols))
    sheet = np.zeros((rows * th, cols * tw, 3), np.uint8)
    for k, i in enumerate(idx):
        tile = frames[i] if (tw, th) == (w, h) else cv2.resize(frames[i], (tw, th),
                                                               interpolation=cv2.INTER_AREA)
        tile = draw_text(tile.copy(), f"t = {i / fps:.1f} s", scale=0.4, bottom=True)
        r, c = divmod(k, cols)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = tile
    path = Path(path_png)

    def write_png(tmp: str) -> None:
        if not cv2.imwrite(tmp, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
            raise RuntimeError(f"OpenCV could not write {path}")

    return write_atomic(path, write_png)
