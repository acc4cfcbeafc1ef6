"""Play an exported policy in native MuJoCo: an interactive viewer, or a headless MP4.

    python -m gaphl.evaluation.play --policy artifacts/smoke/05_export_deploy/latest/deploy            #
    viewer python -m gaphl.evaluation.play --policy <bundle> --terrain stairs --level 7 --record walk.mp4
    --seconds 5

``--policy`` (alias ``--bundle``) is a *deploy bundle*: stage 05's ``deploy/`` folder (deploy.json + ONNX), or
stage 05's output folder holding it. The loop is the robot's: ``gaphl.deploy.runtime.DeployRuntime``
(numpy + onnxruntime: depth -> U-Net -> policy -> PD targets) driving native MuJoCo in
``gaphl.deploy.native_loop.NativeLoop`` (CPU depth camera, PD law at every physics step, fall check), the loop
``sim2sim.run_episode`` runs. A stage 01
policy folder has no ONNX graphs and no U-Net; export it with stage 05 first (the error says how).

Viewer keys (``mujoco.viewer.launch_passive``, 50 Hz real time): up/down change the forward command by
0.1 m/s, left/right the yaw rate by 0.1 rad/s (left = turn left), R resets the robot, T cycles the terrain
(``PLAY_TERRAINS``; the viewer reopens on the new model). MuJoCo's viewer also binds R (reflections) and T
(transparency) to render toggles. The overlay shows the command, the measured speed and the gait frequency.
A fall (``gaphl.sim.terminations.fallen`` with sim2sim's thresholds) resets the robot and counts it. Without a
display the viewer cannot open; ``main`` then prints one line pointing to ``--record`` and returns 2.

Terrains: ``flat`` (sim2sim's flat ground), ``stairs`` (the straight up-platform-down course of
``terrain.eval_stairs``, riser height of the curriculum's stairs at ``--level``; level 5 = 15 cm, sim2sim's),
and the curriculum tiles ``rough``, ``stepping_stones``, ``gaps``, ``pyramid_stairs_up/down`` at ``--level``.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

import gaphl.core.quiet_mjx  # noqa: F401  (first of gaphl: drops mujoco.mjx's "Failed to import warp" lines)
from gaphl.core import rotations
from gaphl.deploy import native_loop, sim2sim
from gaphl.deploy.runtime import DeployRuntime, TickOutput
from gaphl.sim.robot import constants as rc

PLAY_TERRAINS = ("flat", "stairs", "rough", "stepping_stones", "gaps", "pyramid_stairs_up",
                 "pyramid_stairs_down")
STAIR_COURSE_STEPS = sim2sim.STAIR_NUM_STEPS
VX_STEP_M_S = 0.1
YAW_STEP_RAD_S = 0.1
VX_LIMIT_M_S = 1.5
"""Keys stop at +-this (the env trains on vx in [-1, 1] m/s)."""
YAW_LIMIT_RAD_S = 1.5
"""Keys stop at +-this (the env trains on yaw rates in [-1, 1] rad/s)."""
SPEED_FILTER_S = 0.5
"""Time constant of the measured-speed low-pass shown in the overlay."""
SPAWN_FOOTPRINT_M = 0.2
"""The robot spawns this far (xy) clear of the highest terrain point under it."""

# GLFW key codes, as mujoco.viewer's key_callback receives them (letters arrive upper case).
KEY_RIGHT, KEY_LEFT, KEY_DOWN, KEY_UP = 262, 263, 264, 265
KEY_R, KEY_T = ord("R"), ord("T")

HEADLESS_HINT = ("play: no display for the interactive viewer (DISPLAY is unset or GLFW cannot "
                 "open a window); run headless instead: python -m gaphl.evaluation.play --policy <bundle> "
                 "--record out.mp4 --seconds 5")


@dataclasses.dataclass(frozen=True)
class Args:
    policy: Annotated[Path, tyro.conf.arg(aliases=("--bundle",))]
    """Deploy bundle: stage 05's deploy/ folder (deploy.json + ONNX) or stage 05's output folder."""
    terrain: str = "flat"
    """flat, stairs, rough, stepping_stones, gaps, pyramid_stairs_up or pyramid_stairs_down (PLAY_TERRAINS);
    T cycles through them in the viewer."""
    level: int = 5
    """Curriculum level 0..9 of the terrain (stairs: riser height; level 5 = 15 cm)."""
    record: Path | None = None
    """Write an MP4 here instead of opening the viewer (headless)."""
    seconds: float = 5.0
    """Length of the --record clip (simulated time)."""
    vx_m_s: float = 0.5
    """Initial forward command."""
    seed: int = 0
    """PRNG seed of the random tiles (rough, stepping stones)."""
    precision: str = "fp32"
    """Which ONNX files the runtime uses: fp32 or fp16."""


# ---------------------------------------------------------------------------------------------------------
# Inputs: bundle and terrain
# ---------------------------------------------------------------------------------------------------------
def resolve_bundle(path: str | os.PathLike) -> Path:
    """The deploy bundle folder behind ``path`` (the bundle itself or stage 05's output folder).

    Raises SystemExit with what to do for a stage 01 policy folder or a path without a bundle."""
    p = Path(path)
    for cand in (p, p / "deploy"):
        if (cand / "deploy.json").is_file():
            return cand
    if (p / "policy.json").is_file() or (p / "policies").is_dir():
        raise SystemExit(f"play: {p} is a stage 01 policy folder; play runs the exported deploy bundle (ONNX "
                         "policy + U-Net, the robot's runtime). Export it with stage 05 (make stage "
                         "STAGE=05) and pass --policy artifacts/<profile>/05_export_deploy/latest/deploy")
    raise SystemExit(f"play: no deploy bundle (deploy.json) in {p} or {p / 'deploy'}; run stage 05 "
                     "(make stage STAGE=05) and pass its deploy/ folder")


def play_terrain(name: str, level: int, seed: int = 0):
    """(terrain.Terrain of numpy arrays, spawn base height m) of a PLAY_TERRAINS entry."""
    import jax
    import jax.numpy as jnp

    from gaphl.sim import terrain as T

    if name not in PLAY_TERRAINS:
        raise ValueError(f"unknown terrain {name!r}; choose from {PLAY_TERRAINS}")
    if name == "flat":
        ter = T.eval_flat(30.0)
    elif name == "stairs":
        step_m = T.tile_difficulty_params("pyramid_stairs_up", level)["step_height_m"]
        ter = T.eval_stairs(step_m, STAIR_COURSE_STEPS, direction="forward")
    else:
        ter = T.generate_tile(jax.random.key(seed), T.TERRAIN_TYPES.index(name), level)
    s = np.linspace(-SPAWN_FOOTPRINT_M, SPAWN_FOOTPRINT_M, 5)
    xy = jnp.asarray(np.stack(np.meshgrid(s, s), -1).reshape(-1, 2), jnp.float32)
    ground = float(jnp.max(T.terrain_height_at(ter, xy)))
    return T.Terrain(np.asarray(ter.box_pos),
                     np.asarray(ter.box_half_size)), ground + rc.STANDING_BASE_HEIGHT_M


# ---------------------------------------------------------------------------------------------------------
# The loop (no window: the viewer and the recorder drive it)
# ---------------------------------------------------------------------------------------------------------
class PlayLoop:
    """Keys -> command; ``tick()`` = one control period of the deploy runtime driving native MuJoCo.

    ``runtime`` is a :class:`DeployRuntime` (or anything with its ``cfg``, ``intr``, ``state``, ``reset()``
    and ``step(depth, proprio)``). After a terrain change (key T) ``model``/``data`` are new objects and
    ``model_changed`` is True until the caller clears it (the viewer must reopen on the new model).
    """

    def __init__(self, runtime: DeployRuntime, terrain: str = "flat", level: int = 5,
                 command: tuple[float, float, float] = (0.5, 0.0, 0.0), seed: int = 0,
                 fall: sim2sim.Sim2SimConfig | None = None):
        self.runtime, self.level, self.seed = runtime, int(level), int(seed)
        self.fall = fall if fall is not None else sim2sim.Sim2SimConfig()  # its fall_* thresholds
        self.command = np.asarray(command, np.float32).copy()
        self.falls = 0
        self.model_changed = False
        self.last: TickOutput | None = None
        self.set_terrain(terrain)

    # ---- terrain / reset
    def set_terrain(self, name: str) -> None:
        """Builds the scene of terrain ``name`` (robot + every box, with video's render
        touches) and resets."""
        from gaphl.evaluation import video

        ter, self.spawn_z_m = play_terrain(name, self.level, self.seed)
        self.terrain_name, self.terrain = name, ter
        self.native = native_loop.NativeLoop(video.render_model_with_terrain(ter.box_pos, ter.box_half_size),
                                             self.runtime, self.fall.fall_base_height_m,
                                             self.fall.fall_tilt_rad)
        self.model, self.data, self.base_id = self.native.model, self.native.data, self.native.base_id
        self.model_changed = True
        self.reset()

    def reset(self) -> None:
        """Robot back to the spawn pose (origin, facing +x, default pose), runtime state and clock to zero."""
        self.native.reset(self.spawn_z_m)
        self.time_s = 0.0
        self.measured = np.zeros(3)  # filtered (v_x, v_y heading frame m/s, yaw rate rad/s)
        self.last = None

    # ---- keys
    def handle_key(self, keycode: int) -> None:
        """A GLFW key code (KEY_*; lower-case letters accepted too). Unknown keys are ignored."""
        if keycode in (KEY_UP, KEY_DOWN):
            self.command[0] = np.clip(self.command[0] + (VX_STEP_M_S if keycode == KEY_UP else -VX_STEP_M_S),
                                      -VX_LIMIT_M_S, VX_LIMIT_M_S)
        elif keycode in (KEY_LEFT, KEY_RIGHT):
            step = YAW_STEP_RAD_S if keycode == KEY_LEFT else -YAW_STEP_RAD_S
            self.command[2] = np.clip(self.command[2] + step, -YAW_LIMIT_RAD_S, YAW_LIMIT_RAD_S)
        elif keycode in (KEY_R, ord("r")):
            self.reset()
        elif keycode in (KEY_T, ord("t")):
            i = PLAY_TERRAINS.index(self.terrain_name)
            self.set_terrain(PLAY_TERRAINS[(i + 1) % len(PLAY_TERRAINS)])
        self.command = np.round(self.command, 6).astype(np.float32)  # 0.1 steps stay exact in the overlay

    # ---- one control period
    def tick(self) -> TickOutput:
        """One tick of the native loop with the keys' command; a fall resets (and
        counts). Returns the runtime output."""
        step = self.native.tick(self.command)
        out, d, dt = step.out, self.data, self.runtime.cfg.ctrl_dt_s
        self.time_s += dt
        self.last = out
        if step.fell:
            self.falls += 1
            self.reset()
            return out
        quat = d.qpos[3:7]
        lin = rotations.yaw_rotate_inv(rotations.quat_yaw(quat), d.qvel[:3])  # heading frame
        # vx, vy, world yaw rate
        now = np.array([lin[0], lin[1], rotations.world_yaw_rate(quat, d.qvel[3:6])])
        alpha = min(1.0, dt / SPEED_FILTER_S)
        self.measured = (1 - alpha) * self.measured + alpha * now
        return out

    # ---- overlay
    @property
    def gait_frequency_hz(self) -> float:
        return float(self.runtime.state.gait_frequency_hz)

    def overlay_rows(self) -> list[tuple[str, str]]:
        """(label, value) rows: command, measured speed, gait frequency, terrain / time / falls."""
        c, v = self.command, self.measured
        return [("command", f"vx {c[0]:+.2f} m/s  yaw {c[2]:+.2f} rad/s"),
                ("measured", f"vx {v[0]:+.2f} m/s  yaw {v[2]:+.2f} rad/s"),
                ("gait", f"{self.gait_frequency_hz:.2f} Hz"),
                ("terrain", f"{self.terrain_name} L{self.level}  t {self.time_s:.1f} s  falls {self.falls}")]

    def overlay_text(self) -> str:
        return "\n".join(f"{k}: {v}" for k, v in self.overlay_rows())


# ---------------------------------------------------------------------------------------------------------
# Front ends
# ---------------------------------------------------------------------------------------------------------
def record(loop: PlayLoop, path: str | os.PathLike, seconds: float) -> int:
    """Runs ``seconds`` of simulated time headless and writes an MP4
    (gaphl.evaluation.video). Returns an exit code."""
    from gaphl.evaluation import video

    if video.pick_backend() is None:
        print(video.NO_BACKEND_MESSAGE, flush=True)
        return 2
    n = max(1, int(round(seconds / loop.runtime.cfg.ctrl_dt_s)))
    qpos, overlay = [], []
    for _ in range(n):
        loop.tick()
        qpos.append(loop.data.qpos.copy())
        overlay.append(loop.overlay_text())
    out = video.render_rollout(loop.model, np.stack(qpos), path, fps=1.0 / loop.runtime.cfg.ctrl_dt_s,
                               overlay=overlay)
    print(f"play: wrote {out} ({n} frames, {loop.falls} falls)", flush=True)
    return 0


def display_available() -> bool:
    """True if GLFW can open a window here. Checked in a subprocess: MuJoCo's viewer exits the whole process
    ("could not initialize GLFW") instead of raising when it cannot."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        return False
    probe = "import sys, glfw; ok = glfw.init(); glfw.terminate(); sys.exit(0 if ok else 1)"
    try:
        return subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=30).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def interactive(loop: PlayLoop) -> int:
    """The passive viewer at real time (``ctrl_dt_s`` per tick) until its window is closed."""
    import queue

    import mujoco.viewer

    from gaphl.evaluation import video

    keys: queue.SimpleQueue[int] = queue.SimpleQueue()  # key_callback runs on the viewer's thread
    dt = loop.runtime.cfg.ctrl_dt_s
    while True:
        loop.model_changed = False
        with mujoco.viewer.launch_passive(loop.model, loop.data, key_callback=keys.put) as viewer:
            viewer.cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            viewer.cam.trackbodyid = loop.base_id
            viewer.cam.distance = video.CAMERA_DISTANCE_M
            viewer.cam.azimuth, viewer.cam.elevation = video.CAMERA_AZIMUTH_DEG, video.CAMERA_ELEVATION_DEG
            deadline = time.perf_counter()
            while viewer.is_running() and not loop.model_changed:
                with viewer.lock():
                    while not keys.empty():
                        loop.handle_key(keys.get())
                    if loop.model_changed:
                        break
                    loop.tick()
                    rows = loop.overlay_rows()
                    viewer.set_texts((None, mujoco.mjtGridPos.mjGRID_TOPLEFT, "\n".join(k for k, _ in rows),
                                      "\n".join(v for _, v in rows)))
                viewer.sync()
                deadline += dt
                lag = deadline - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
                elif lag < -0.25:  # far behind (slow machine): drop the backlog instead of racing to catch up
                    deadline = time.perf_counter()
            if not loop.model_changed:
                return 0


def main(args: Args) -> int:
    bundle = resolve_bundle(args.policy)
    if args.terrain not in PLAY_TERRAINS:
        raise SystemExit(f"play: --terrain {args.terrain!r}: choose from {', '.join(PLAY_TERRAINS)}")
    if args.record is None and not display_available():
        print(HEADLESS_HINT, flush=True)
        return 2
    runtime = DeployRuntime(bundle, precision=args.precision)
    loop = PlayLoop(runtime, args.terrain, args.level, command=(args.vx_m_s, 0.0, 0.0), seed=args.seed)
    if args.record is not None:
        return record(loop, args.record, args.seconds)
    return interactive(loop)


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Args)))
