"""Sim-to-sim: the deploy runtime (ONNX + numpy) driving native MuJoCo (not MJX) on two scripted courses.

The control loop (CPU depth camera from the bundle's extrinsics, proprioception from ``qpos``/``qvel``,
``DeployRuntime.step``, the torque-limited PD law at every physics step, the fall check) is
``gaphl.deploy.native_loop.NativeLoop``, the one shared with the play viewer.

Courses: ``"flat"`` (one large box, top at z = 0) and ``"stairs"`` (``terrain.eval_stairs(0.15 m)``: up, a
platform, down). The robot spawns at the origin facing +x in the default pose with the feet on the ground.
Reported per episode: forward distance walked (base x displacement), whether it fell (base less than
``fall_base_height_m`` above the terrain under it, or tilted more than ``fall_tilt_rad``), the time of the
fall, the per-tick runtime latency, and the leg contacts (how long a thigh or shin touched the terrain, and
where the first one was: the stage-04 failure that a deploy episode does not end on), and the drift: the
base's sideways displacement and heading at the end (a robot that turns off the 4 m wide stairs walks no
farther forward, and does not fall).

The terrain/scene builders import jax (terrain data are JAX arrays); the control loop itself does not.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from gaphl.core import rotations
from gaphl.deploy import native_loop
from gaphl.deploy.runtime import DeployRuntime
from gaphl.sim import terminations

COURSES = ("flat", "stairs")
STAIR_STEP_HEIGHT_M = 0.15
STAIR_NUM_STEPS = 6


@dataclasses.dataclass(frozen=True)
class Sim2SimConfig:
    course: str = "flat"
    """One of COURSES."""
    duration_s: float = 10.0
    """Episode length (stops early on a fall)."""
    command: tuple[float, float, float] = (0.5, 0.0, 0.0)
    """(v_x m/s, v_y m/s, yaw rate rad/s), constant over the episode."""
    fall_base_height_m: float = terminations.FALL_MIN_BASE_HEIGHT_M
    """Fall when the base is less than this above the terrain below it."""
    fall_tilt_rad: float = terminations.FALL_MAX_TILT_RAD
    """Fall when the base z axis tilts more than this from vertical."""
    precision: str = "fp32"
    """Which ONNX files the runtime uses: fp32 or fp16."""
    heading_hold_per_s: float = 0.0
    """0: the command's yaw rate is held (stage 04's fixed commands). > 0: an operator holding the spawn
    heading, as the heading commands the walking recipes train with (``EnvConfig.heading_command``): yaw rate
    ``clip(heading_hold_per_s * wrap(0 - yaw), +-heading_hold_max_yaw_rate_rad_s)`` (training: 0.5 /s)."""
    heading_hold_max_yaw_rate_rad_s: float = 1.0
    """The heading hold's yaw-rate bound (rad/s)."""


def heading_hold_command(cfg: Sim2SimConfig, yaw_rad: float) -> tuple[float, float, float]:
    """The command of one tick: ``cfg.command``, its yaw rate from the heading hold when it is on."""
    vx, vy, yaw_rate = cfg.command
    if cfg.heading_hold_per_s > 0.0:
        error = rotations.wrap_to_pi(0.0 - yaw_rad)
        bound = cfg.heading_hold_max_yaw_rate_rad_s
        yaw_rate = float(np.clip(cfg.heading_hold_per_s * error, -bound, bound))
    return vx, vy, yaw_rate


@dataclasses.dataclass(frozen=True)
class Sim2SimResult:
    course: str
    distance_m: float
    """Base x displacement from the spawn point (m), at the end or at the fall."""
    fell: bool
    time_s: float
    """Simulated time until the end of the episode or the fall."""
    num_ticks: int
    tick_latency_ms_mean: float
    tick_latency_ms_p99: float
    mean_gait_frequency_hz: float
    mean_valid_cell_fraction: float
    """Mean fraction of raw height-map cells the camera measured."""
    leg_contact_s: float = 0.0
    """Time with a thigh or shin at the terrain (control ticks x ``ctrl_dt_s``): stage 04's leg contact."""
    first_leg_contact_x_m: float | None = None
    """Base x displacement at the first tick with a leg contact; None: none."""
    lateral_m: float = 0.0
    """Base y displacement from the spawn point (m), at the end or at the fall: the drift off the course."""
    yaw_deg: float = 0.0
    """Base heading at the end or at the fall (deg, 0 = the spawn heading)."""

    def to_json_dict(self) -> dict:
        return dataclasses.asdict(self)


def course_model_xml(course: str) -> str:
    """MJCF text of robot + pit floor + every terrain box of the course (native MuJoCo, no slots)."""
    import jax.numpy as jnp

    from gaphl.sim import scene
    from gaphl.sim import terrain as T
    from gaphl.sim.robot import robot_xml

    if course == "flat":
        terr = T.Terrain(jnp.array([[0.0, 0.0, -0.5]]), jnp.array([[50.0, 50.0, 0.5]]))
    elif course == "stairs":
        terr = T.eval_stairs(STAIR_STEP_HEIGHT_M, STAIR_NUM_STEPS, direction="forward")
    else:
        raise ValueError(f"unknown course {course!r}; expected one of {COURSES}")
    return scene.full_terrain_scene_xml(robot_xml(), terr)


def run_episode(runtime: DeployRuntime, sim_cfg: Sim2SimConfig, model: mujoco.MjModel | None = None,
                record_ticks: int = 0) -> tuple[Sim2SimResult, list[dict]]:
    """One episode of ``sim_cfg.course`` with ``runtime`` (reset at the start).

    Returns the result and, for the first ``record_ticks`` ticks, what the runtime fed and got: dicts with
    ``o_his`` (H*106,), ``height`` (425,), ``o_pro`` (106,), ``action`` (32,), ``height_m``, ``raw_height_m``,
    ``mask`` (25, 17), ``depth_m`` (H, W).
    """
    cfg = runtime.cfg
    model = model if model is not None else mujoco.MjModel.from_xml_string(course_model_xml(sim_cfg.course))
    loop = native_loop.NativeLoop(model, runtime, sim_cfg.fall_base_height_m, sim_cfg.fall_tilt_rad)
    loop.reset()  # origin, facing +x, standing height: the feet on the courses' ground at z = 0
    data = loop.data
    x0, y0 = float(data.qpos[0]), float(data.qpos[1])
    num_ticks = int(round(sim_cfg.duration_s / cfg.ctrl_dt_s))
    latencies, freqs, valid, recorded, leg_x = [], [], [], [], []
    fell = False
    tick = 0
    for tick in range(num_ticks):
        step = loop.tick(heading_hold_command(sim_cfg, float(rotations.quat_yaw(data.qpos[3:7]))))
        out = step.out
        latencies.append(step.runtime_s)
        freqs.append(runtime.state.gait_frequency_hz)
        valid.append(float(np.mean(out.mask)))
        if step.leg_contact:
            leg_x.append(float(data.qpos[0]) - x0)
        if tick < record_ticks:
            recorded.append({"o_his": out.o_his, "height": out.height_m.reshape(-1), "o_pro": out.o_pro,
                             "action": out.action, "height_m": out.height_m, "raw_height_m": out.raw_height_m,
                             "mask": out.mask, "depth_m": step.depth_m})
        if step.fell:
            fell = True
            break
    lat_ms = np.asarray(latencies) * 1e3
    finite = bool(np.all(np.isfinite(data.qpos[:7])))
    x_end = float(data.qpos[0]) if finite else x0
    result = Sim2SimResult(
        course=sim_cfg.course,
        distance_m=x_end - x0,
        fell=fell,
        time_s=(tick + 1) * cfg.ctrl_dt_s,
        num_ticks=tick + 1,
        tick_latency_ms_mean=float(lat_ms.mean()),
        tick_latency_ms_p99=float(np.percentile(lat_ms, 99)),
        mean_gait_frequency_hz=float(np.mean(freqs)),
        mean_valid_cell_fraction=float(np.mean(valid)),
        leg_contact_s=len(leg_x) * cfg.ctrl_dt_s,
        first_leg_contact_x_m=leg_x[0] if leg_x else None,
        lateral_m=float(data.qpos[1]) - y0 if finite else 0.0,
        yaw_deg=float(np.degrees(rotations.quat_yaw(data.qpos[3:7]))) if finite else 0.0,
    )
    return result, recorded
