"""GaphlEnv: the locomotion MDP of the paper's Sec. III with Brax's ``Env`` interface, on MJX or on native
MuJoCo (``GaphlEnv(cfg, backend="mjx" | "native")``, ``gaphl.sim.physics``).

One env = one robot on its own box terrain tile (``gaphl.sim.terrain``), whose K nearest boxes are copied into
the model's collision slots every control step (``gaphl.sim.scene``). ``reset(rng)`` / ``step(state,
action)`` act on a batch (``rng`` of shape (N, 2), ``action`` of shape (N, 32); ``reset`` vmaps itself,
``step`` is a batch-level chain around the backend's batched physics), which is what the trainer
(``gaphl.rl.ppo``) calls; one env's (2,) key and (32,) action are a batch of one.

Timing: physics 0.005 s, decimation 4 (policy at 50 Hz), PD torques (``control.pd_torque``) every physics
step, 20 s episodes, commands resampled every 10 s (a ``standing_fraction`` of them zero).

Action (32,): ``q_target = q_default + action_scale_rad * a[:31]`` (:func:`joint_targets`); ``a[31]`` -> gait
frequency (``gaphl.sim.gait``). Observations: ``o_pro``, ``o_pro_noisy``, ``o_pri``, ``height_gt``,
``height_noisy``, ``o_his``; names, sizes and part order are ``gaphl.sim.observations`` (one layout for env,
mirror and deploy).

Step (:meth:`GaphlEnv.step`), a batch-level chain of named steps: ``_pre_physics`` (vmapped per env:
``_apply_action`` (action -> joint targets, gait clock), the push schedule, the model fields (randomization,
terrain slots)) -> the physics backend's batched step (``gaphl.sim.physics``: ``mjx`` or ``native``, the one
seam between the backends) -> ``_post_physics`` (vmapped: ``_measure`` (every quantity the rest reads, incl.
the reward inputs) -> ``_terminate`` -> ``_reward`` (``rewards.compute_rewards`` + ``finalize_reward``) ->
``_next_info`` / ``_observe`` / ``state_metrics.step_metrics``) -> ``_reset_done`` (new episodes for the done
envs only).

The class keeps the Brax interface, the resets and that chain; what they use lives by responsibility, in pure
functions: :func:`check_config` and :func:`load_model` (config checks, the scene the config asks for),
:func:`initial_info` (``State.info`` of a fresh episode) and :func:`next_terrain_level` (the auto-reset's
terrain curriculum) here; the id tables in ``gaphl.sim.model_ids``; commands in ``gaphl.sim.commands``; the
spawn pose in ``gaphl.sim.spawn``; an episode's randomization in ``randomize.for_episode``; the model fields
and PD physics steps in ``gaphl.sim.physics`` (MJX) and ``gaphl.sim.native`` (``mujoco.batch``); the
observation dict and its noise in ``gaphl.sim.sensors``; the reward parameters and scales in
``rewards.reward_params`` / ``rewards.reward_scales``; ``State.metrics`` in ``gaphl.sim.state_metrics``.

Auto-reset: ``step`` resets the done envs in place, and only those (Brax ``AutoResetWrapper`` semantics: the
returned state of a done step carries the *new* episode's observation, the done step's reward/done/truncation
and metrics). The terrain curriculum runs at that reset from the distance walked
(:func:`update_terrain_level`); terrain type stays, the level persists in ``info["terrain_level"]``, the tile
is regenerated.

``State.info`` (per env): ``rng``, ``step_count``, ``command`` (3), ``command_fixed`` (bool: no resampling,
keep the terrain at auto-reset: the eval stage), ``gait_phase``, ``gait_frequency_hz``, ``gait_filter_hz``
(N), ``prev_action``, ``prev_prev_action``, ``prev_torque``, ``prev_base_lin_vel``, ``foot_air_time_s``,
``foot_contact_time_s``, ``terrain_type``, ``terrain_level``, ``box_pos``, ``box_half_size`` (MAX_BOXES, 3),
``spawn_xy``, ``spawn_yaw_rad``, ``heading_target_rad`` (``EnvConfig.heading_command``'s target; 0 when
off), ``yaw_error_mean_rad_s`` (the yaw-rate error's EMA, ``EnvConfig.yaw_error_filter_s``),
``torque_saturation_steps`` (control steps in a row with some joint saturated),
``command_speed_sum``, ``height_offset_m``, ``history`` (H, 106),
``randomization`` (``randomize.Randomization``), ``base_pos``, ``base_quat`` (wxyz), ``truncation``,
``episode_distance_m`` (distance walked by the last finished episode, logged at its reset), and the
``CURRICULA`` keys. ``State.metrics`` (``gaphl.sim.state_metrics``): ``reward/<term>`` (scaled contribution,
i.e. ``scale * raw * ctrl_dt``, times the penalty curriculum for negative scales), ``reward/termination``,
``terrain_level``, ``penalty_scale``, the ``PROBE_METRICS`` and the ``MEASURE_METRICS``. The reward is
``finalize_reward``: the sum of the contributions (computed once, by ``rewards.compute_rewards``) clipped at
0, plus the termination penalty.

Curricula (``CURRICULA``): named info terms the env owns, initialised at the first reset and kept across
auto-resets; the trainer (``gaphl.rl.ppo``) writes them into ``info`` each iteration (:func:`set_curriculum`
does the same for one state), the env reads them with :func:`curriculum`. The terrain curriculum
(``terrain_level``) is the env's own, updated at auto-reset.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State
from mujoco import mjx

from gaphl.core.modes import check_literals
from gaphl.core.rotations import quat_rotate_inv
from gaphl.sim import (
    commands,
    contacts,
    gait,
    grid,
    measure,
    model_ids,
    native,
    physics,
    randomize,
    scene,
    sensors,
    spawn,
    state_metrics,
    terminations,
)
from gaphl.sim import observations as O
from gaphl.sim import rewards as R
from gaphl.sim import terrain as T
from gaphl.sim.measure import Measured, local_terrain
from gaphl.sim.robot import constants as rc
from gaphl.sim.state_metrics import MEASURE_METRICS, PROBE_METRICS, body_clearance_m

HISTORY_LENGTH = O.HISTORY_LENGTH
NUM_LOCAL_BOXES = measure.NUM_LOCAL_BOXES
CURRICULA: dict[str, str] = {
    "penalty_scale": "factor on every negative-scale reward term (1: full penalties); the trainer's penalty "
                     "curriculum (gaphl.rl.ppo) sets it; 1 in eval and standalone use",
    "curriculum_progress": "command-range progress in [0, 1] (EnvConfig.command_curriculum); the trainer "
                           "advances it from measured tracking; 1 (full ranges) in eval and standalone use",
}
"""The curricula the env owns: ``info`` key -> what it does. Each starts at 1.0 and survives auto-resets."""


HardJointLimits = Literal["all", "legs_waist"]
"""EnvConfig.hard_joint_limits: which joints keep a hard range limit (a constraint row each)."""


@dataclass(frozen=True)
class EnvConfig:
    """Every setting of the MDP. ``default_config()`` returns the paper's."""

    # timing
    physics_dt_s: float = rc.PHYSICS_DT_S
    decimation: int = rc.DECIMATION
    episode_length_s: float = 20.0
    command_resample_s: float = 10.0
    # commands
    command_vx_m_s: tuple[float, float] = (-1.0, 1.0)
    command_vy_m_s: tuple[float, float] = (-0.3, 0.3)
    command_yaw_rad_s: tuple[float, float] = (-1.0, 1.0)
    standing_fraction: float = 0.1
    """Fraction of sampled commands that are zero (stand still)."""
    heading_command: bool = False
    """Heading commands (IsaacLab's ``heading_command=True``): with every sampled command a target heading
    uniform in [-pi, pi) is drawn and the yaw-rate component follows it, ``clip(heading_control_stiffness *
    wrap(target - yaw), yaw range)``, at every control step (``commands.steer_to_heading``). Off (the paper's
    preset): the sampled yaw rate is held for the whole resampling period, which walks circles of radius
    v / w; a perfect command follower is then promoted by the terrain curriculum in 34 % of episodes and
    demoted in 59 % (75 % / 12 % with heading commands; results/train/walk.md, session 16)."""
    heading_control_stiffness: float = 0.5
    """Yaw rate per rad of heading error, 1/s (IsaacLab's velocity_env_cfg)."""
    standing_speed_threshold: float = 0.1
    """|v_cmd_xy| and |yaw| below this count as a stand command (gait stance, air-time reward)."""
    command_curriculum: bool = False
    """Sample commands from ranges interpolated between the ``command_easy_*`` ranges (progress 0) and the
    full ranges above (progress 1) by ``info["curriculum_progress"]``, which the trainer advances from
    measured tracking and episode length (``gaphl.rl.ppo``, ``PPOConfig.curriculum``). Off: the full ranges
    always."""
    command_easy_vx_m_s: tuple[float, float] = (0.0, 1.0)
    """Forward-only speeds at progress 0 (walking forward is learnt first)."""
    command_easy_vy_m_s: tuple[float, float] = (-0.1, 0.1)
    command_easy_yaw_rad_s: tuple[float, float] = (-0.3, 0.3)
    # action
    action_scale_rad: float = 0.25
    """Joint-target offset per unit action (rad): ``q_target = q_default + action_scale_rad * a[:31]``."""
    pd_gains: rc.PdGains = "stiff"
    """PD gain table (``robot.constants.pd_gains``): "stiff" (stands with zero action) or
    "soft" (G1-like legs)."""
    gait: gait.GaitConfig = field(default_factory=gait.GaitConfig)
    gait_action_enabled: bool = True
    """False: ignore a[31], f fixed at gait.nominal_frequency_hz ("STS w/o gait")."""
    gait_clock_enabled: bool = True
    """False: gait signals zeroed in the observation, clock rewards (rewards.CLOCK_TERMS) off."""
    # terrain and curriculum
    num_slots: int = 4
    """Collision box slots per env, refilled each control step with the boxes nearest to the feet and base.
    4 covers >= 99.5 % of foot-support points on every terrain type (results/bench/physics.md) at less than
    half the solver rows of 8: MJX solves over all candidate contacts, so slots are the main physics cost."""
    floor_collides: bool = False
    """The pit-floor plane 2 m below the terrain collides with the robot: not needed, since a robot that falls
    into a gap has terminated (base height) long before it reaches it; off saves 16 candidate contacts."""
    plane_only: bool = False
    """Flat-ground training model: the floor plane at z = 0 is the only collision partner (no box slots; the
    terrain must be ``("flat",)``). Fewer constraint rows than K slots (results/bench/physics.md)."""
    leg_contact_condim: int = 3
    """Thigh/shin contact dimension: 3 (friction, the paper's model) or 1 (frictionless: a quarter of their
    constraint rows; they only carry the undesired-contact signal and stop a knee passing a step)."""
    hard_joint_limits: HardJointLimits = "all"
    """"all": every joint has a hard range limit (one constraint row each); "legs_waist": arm, wrist and head
    limits dropped (16 rows), left to the joint_pos_limits penalty."""
    joint_limit_timeconst_s: float = 0.02
    """Solref time constant (s) of the joint-range constraints, the hard stops: 0.02 is MuJoCo's default and
    the model's. A stop is a spring of it: a static 60 Nm at the ankle-pitch stop holds that joint 0.049 rad
    past it at 0.02 s, 0.012 rad at 0.01 s, the stiffest MuJoCo steps at the 5 ms timestep (it clamps the
    constant to two timesteps; results/train/walk.md, session 19)."""
    solver_iterations: int | None = None
    """MuJoCo solver iterations (None: the robot model's 3)."""
    ls_iterations: int | None = None
    """MuJoCo line-search iterations (None: the robot model's 8; Playground's humanoids use 5)."""
    terrain_types: tuple[str, ...] = T.TERRAIN_TYPES
    """Terrain types of the first reset, drawn uniformly from this tuple: repeat a type to weight it."""
    curriculum_enabled: bool = True
    initial_level_max: int = 3
    """First-reset level is uniform in [0, initial_level_max] (IsaacLab's max_init_terrain_level)."""
    spawn_xy_noise_m: float = 0.25
    # randomization
    randomization_enabled: bool = True
    pushes_enabled: bool = True
    randomization: randomize.RandomizationConfig = field(default_factory=randomize.RandomizationConfig)
    initial_joint_noise_rad: float = 0.05
    # observation noise (Gaussian std, per entry) for o_pro_noisy / height_noisy
    observation_noise_enabled: bool = True
    noise_ang_vel_rad_s: float = 0.2
    noise_gravity: float = 0.05
    noise_joint_pos_rad: float = 0.01
    noise_joint_vel_rad_s: float = 1.5
    noise_height_m: float = 0.02
    """Per-cell Gaussian height noise."""
    noise_height_offset_m: float = 0.03
    """Per-episode constant vertical offset U(+-), a camera calibration error."""
    height_dropout_prob: float = 0.02
    """Per-cell probability that a cell is missing; it then reads the flat-ground value
    -STANDING_BASE_HEIGHT_M."""
    # terminations
    min_base_height_m: float = terminations.FALL_MIN_BASE_HEIGHT_M
    """Base height above the terrain under it below which the robot has fallen."""
    max_tilt_rad: float = terminations.FALL_MAX_TILT_RAD
    """Base tilt from world up above which the robot has fallen."""
    body_contact_margin_m: float = 0.0
    """A torso/head/arm geom whose bounding sphere dips below terrain + margin terminates the episode."""
    terminate_past_joint_stop: bool = False
    """Terminate when a joint is more than ``terminations.JOINT_STOP_MARGIN_RAD`` past its hard stop: stage
    04's joint-limit failure, judged in training too (off in the paper's preset, which only penalizes the
    soft range through ``joint_pos_limits``)."""
    terminate_leg_contact: bool = False
    """Terminate when a thigh or shin touches the terrain (``model_ids.UNDESIRED_CONTACT_GEOMS``): stage 04's
    leg body-contact failure, judged in training too (off in the paper's preset, which only penalizes it
    through ``undesired_contacts``)."""
    terminate_torque_saturation: bool = False
    """Terminate when some joint's PD law has demanded more than its torque limit for longer than
    ``terminations.TORQUE_SATURATION_MAX_S`` in a row (``info["torque_saturation_steps"]``): stage 04's
    torque-limit failure, judged in training too (off in the paper's preset, which only penalizes the clipped
    torque through ``joint_torque_limits``)."""
    # feet
    contact_force_threshold_n: float = 5.0
    hold_search_m: float = 0.3
    hold_search_points: int = 15
    edge_height_m: float = 0.03
    foothold_needs_edge: bool = False
    """feet_hold / feet_stair_flat only for feet with a terrain edge within ``hold_search_m`` (rewards.py)."""
    gait_rewards_need_progress: bool = False
    """feet_air_time, feet_swing_height, natural_swing_arm scaled by the measured forward progress
    (rewards.forward_progress): nothing for stepping in place."""
    swing_height_m: float = 0.08
    """Peak sole clearance of the clock's swing trajectory (rewards.feet_swing_height)."""
    yaw_tracking_sharpness: float = 4.0
    """k of ``tracking_ang_vel`` = exp(-k (w_cmd - w_z)^2), s^2/rad^2 (the paper's Table: 4)."""
    yaw_error_filter_s: float = 1.0
    """Time constant of the yaw-rate error's moving average (``info["yaw_error_mean_rad_s"]``, an EMA of
    w_cmd - w_z) that ``tracking_ang_vel_mean`` reads: about a gait cycle, so the gait's step-to-step yaw
    oscillation averages out and a steady turn (a drift under a yaw rate of 0) does not, s."""
    clearance_height_m: float = 0.10
    """A horizontally moving sole lower than this above the terrain under it is punished
    (rewards.foot_clearance; mjlab's G1 target 0.1 m)."""
    # rewards
    base_height_target_m: float = rc.STANDING_BASE_HEIGHT_M - 0.02
    arm_swing_gain: float = 1.0
    soft_joint_limit_factor: float = 0.9
    reward_scales: dict[str, float] = field(default_factory=R.default_scales)
    reward_times_dt: bool = True
    """Multiply the weighted sum by ctrl_dt, IsaacLab's convention (the paper's weights are IsaacLab's)."""
    only_positive_rewards: bool = True
    """Clip the per-step weighted sum at 0 before the termination penalty (legged_gym's
    only_positive_rewards). With the paper's penalty weights a randomly initialized humanoid earns about -9
    per step, so without the clip PPO learns to end episodes early: measured on the cpu profile, mean episode
    length fell from 40 to 12 steps in 300 iterations while the return 'improved' from -549 to -104."""
    termination_penalty: float = -200.0
    """Added (times ctrl_dt when reward_times_dt) on the step an episode terminates (not on timeouts);
    IsaacLab's humanoid termination_penalty weight."""

    def __post_init__(self) -> None:
        check_literals(self)  # pd_gains, hard_joint_limits

    @property
    def ctrl_dt_s(self) -> float:
        return self.physics_dt_s * self.decimation

    @property
    def episode_steps(self) -> int:
        return int(round(self.episode_length_s / self.ctrl_dt_s))

    @property
    def command_resample_steps(self) -> int:
        return int(round(self.command_resample_s / self.ctrl_dt_s))


def default_config() -> EnvConfig:
    """The paper's settings."""
    return EnvConfig()


def check_config(cfg: EnvConfig) -> None:
    """What the dataclass cannot check alone (GaphlEnv runs it first): known terrain types, a scale for
    exactly every reward term (KeyError), flat terrain for ``plane_only`` (ValueError)."""
    unknown = set(cfg.terrain_types) - set(T.TERRAIN_TYPES)
    if unknown:
        raise ValueError(f"EnvConfig.terrain_types has unknown {sorted(unknown)}; choose from "
                         f"{T.TERRAIN_TYPES}")
    if set(cfg.reward_scales) != set(R.REWARD_TERMS):
        missing = set(R.REWARD_TERMS) - set(cfg.reward_scales)
        extra = set(cfg.reward_scales) - set(R.REWARD_TERMS)
        raise KeyError(f"EnvConfig.reward_scales: missing {sorted(missing)}, unknown {sorted(extra)}")
    if not cfg.joint_limit_timeconst_s > 0:
        raise ValueError(f"EnvConfig.joint_limit_timeconst_s must be > 0, got {cfg.joint_limit_timeconst_s}")
    if cfg.plane_only and set(cfg.terrain_types) != {"flat"}:
        raise ValueError(f"EnvConfig.plane_only needs terrain_types=('flat',), got {cfg.terrain_types}")


# ---------------------------------------------------------------------------------------------------- model
def load_model(cfg: EnvConfig) -> tuple[mujoco.MjModel, mjx.Model]:
    """The scene ``cfg`` asks for (``scene.load_scene``): ``num_slots`` box slots, or the floor plane at z = 0
    alone (``plane_only``); leg contact condim, the hard joint limits kept, solver iterations; timestep
    ``physics_dt_s``. Returns (MjModel, mjx.Model)."""
    unlimited = tuple(rc.JOINT_NAMES[i] for i in rc.HEAD_JOINT_IDS + rc.ARM_JOINT_IDS) \
        if cfg.hard_joint_limits == "legs_waist" else ()
    model_kw = dict(leg_condim=cfg.leg_contact_condim, unlimited_joints=unlimited,
                    solver_iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations,
                    joint_limit_timeconst_s=cfg.joint_limit_timeconst_s)
    if cfg.plane_only:
        mj_model, mjx_model = scene.load_scene(num_slots=0, floor_collides=True, floor_z_m=0.0, **model_kw)
    else:
        mj_model, mjx_model = scene.load_scene(num_slots=cfg.num_slots, floor_collides=cfg.floor_collides,
                                               **model_kw)
    mj_model.opt.timestep = cfg.physics_dt_s
    return mj_model, mjx_model.tree_replace({"opt.timestep": jnp.float32(cfg.physics_dt_s)})


# ---------------------------------------------------------------------------------------------------- action
def joint_targets(action: jnp.ndarray, default_pose_rad, action_scale_rad: float) -> jnp.ndarray:
    """PD joint targets (..., 31) from actions (..., 32): ``default_pose_rad +
    action_scale_rad * a[..., :31]``."""
    return default_pose_rad + action_scale_rad * action[..., O.ACTION_SLICES["joint_targets"]]


# -------------------------------------------------------------------------------------------------- curricula
def curriculum(info: dict, name: str) -> jnp.ndarray:
    """The current value of the env curriculum ``name`` (a key of ``CURRICULA``) in a state's ``info``."""
    if name not in CURRICULA:
        raise KeyError(f"unknown env curriculum {name!r}; the env has {sorted(CURRICULA)}")
    return info[name]


def set_curriculum(info: dict, name: str, value) -> dict:
    """A copy of ``info`` (batched or not) with curriculum ``name`` set to ``value`` (broadcast, float32)."""
    old = curriculum(info, name)
    return {**info, name: jnp.broadcast_to(jnp.asarray(value, jnp.float32), jnp.shape(old))}


def update_terrain_level(
    level: jnp.ndarray, distance_m: jnp.ndarray, mean_command_speed_m_s: jnp.ndarray, key: jax.Array,
    episode_length_s: float, tile_size_m: float = T.TILE_SIZE_M, num_levels: int = T.NUM_LEVELS,
) -> jnp.ndarray:
    """IsaacLab's ``terrain_levels_vel`` rule, per env (all args scalar).

    Promote when the robot walked farther than half a tile from its spawn point; demote (if not promoted) when
    it walked less than half the distance its commands asked for over a full episode
    (``0.5 * mean |v_cmd_xy| * episode_length_s``: an early fall demotes). A robot promoted past the last
    level is sent to a random level (IsaacLab), and levels never go below 0.
    """
    up = distance_m > tile_size_m / 2
    down = (distance_m < 0.5 * mean_command_speed_m_s * episode_length_s) & ~up
    new = level + up.astype(level.dtype) - down.astype(level.dtype)
    random_level = jax.random.randint(key, (), 0, num_levels, dtype=level.dtype)
    new = jnp.where(new >= num_levels, random_level, new)
    return jnp.maximum(new, 0)


def episode_distance_m(info: dict) -> jnp.ndarray:
    """() distance of one env's base from its spawn point in the xy plane, m (0 if not finite)."""
    distance = jnp.linalg.norm(info["base_pos"][:2] - info["spawn_xy"])
    return jnp.where(jnp.isfinite(distance), distance, 0.0)


def next_terrain_level(info: dict, key: jax.Array, cfg: EnvConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(distance walked from spawn (), m, 0 if not finite; the next episode's terrain level) at the
    auto-reset of one env's finished episode: :func:`update_terrain_level` from the distance and the mean
    command speed, unless the curriculum is off or the episode is fixed (``info["command_fixed"]``)."""
    distance = episode_distance_m(info)
    mean_speed = info["command_speed_sum"] / info["step_count"].astype(jnp.float32)
    level = info["terrain_level"]
    if cfg.curriculum_enabled:
        level = jnp.where(info["command_fixed"], level, update_terrain_level(
            level, distance, mean_speed, key, cfg.episode_length_s))
    return distance, level


# ------------------------------------------------------------------------------------------------ State.info
def initial_info(k_rng: jax.Array, k_offset: jax.Array, terrain_type, level, terrain: T.Terrain, command,
                 fixed, spawn_xy, yaw_rad, dr: randomize.Randomization, qpos: jnp.ndarray, cfg: EnvConfig,
                 carry: dict | None = None) -> dict:
    """``State.info`` of a fresh episode (keys: module docstring): counters, timers and previous values at 0,
    the gait clock at the nominal frequency, the episode's height-map offset (``k_offset``), the curricula at
    1, then ``carry`` (auto-reset: the curricula and the last episode's distance) over them. ``qpos``: the
    spawn configuration (base position, wxyz quaternion first); ``history`` is a placeholder the first
    observation fills."""
    f0 = cfg.gait.nominal_frequency_hz
    zeros_a = jnp.zeros(rc.ACTION_DIM)
    info = {
        "rng": k_rng, "step_count": jnp.int32(0), "command": command, "command_fixed": jnp.asarray(fixed),
        "gait_phase": jnp.float32(0.0), "gait_frequency_hz": jnp.float32(f0),
        "gait_filter_hz": gait.init_filter(cfg.gait.filter_window, f0),
        "prev_action": zeros_a, "prev_prev_action": zeros_a, "prev_torque": jnp.zeros(rc.NUM_JOINTS),
        "prev_base_lin_vel": jnp.zeros(3), "foot_air_time_s": jnp.zeros(2),
        "foot_contact_time_s": jnp.zeros(2), "terrain_type": jnp.asarray(terrain_type, jnp.int32),
        "terrain_level": jnp.asarray(level, jnp.int32), "box_pos": terrain.box_pos,
        "box_half_size": terrain.box_half_size, "spawn_xy": spawn_xy, "spawn_yaw_rad": yaw_rad,
        "heading_target_rad": jnp.float32(0.0), "yaw_error_mean_rad_s": jnp.float32(0.0),
        "torque_saturation_steps": jnp.int32(0),
        "command_speed_sum": jnp.float32(0.0),
        "height_offset_m": sensors.episode_height_offset_m(k_offset, cfg),
        "history": jnp.zeros((HISTORY_LENGTH, O.O_PRO_SIZE)), "randomization": dr,
        "base_pos": qpos[0:3], "base_quat": qpos[3:7], "truncation": jnp.float32(0.0),
        "episode_distance_m": jnp.float32(0.0), **{name: jnp.float32(1.0) for name in CURRICULA},
    }
    if carry is not None:
        info.update(carry)
    return info


# ---------------------------------------------------------------------------------------------------- env
class GaphlEnv(Env):
    """The GA-PHL locomotion env (see module docstring)."""

    def __init__(self, config: EnvConfig | None = None, backend: str = "mjx", native_threads: int = 0):
        """``backend``: the physics under the env (``physics.BACKENDS``): "mjx" (any JAX device) or "native"
        (``mujoco.batch`` on ``native_threads`` host threads, 0: all CPUs). The MDP is the config's alone:
        a policy trained on one backend runs on the other."""
        self.cfg = config or default_config()
        cfg = self.cfg
        check_config(cfg)
        self.mj_model, self.mjx_model = load_model(cfg)
        self.num_slots = 0 if cfg.plane_only else cfg.num_slots
        self.kp, self.kd = rc.pd_gains(cfg.pd_gains)
        self.ids = model_ids.model_ids(self.mj_model)
        native.require_cfrc_ext(self.mj_model)  # contacts.contact_forces reads cfrc_ext on both backends
        # the id tables other modules read off the env (mirror, evaluation.rollout, bench, tests)
        self.joint_qpos_adr, self.joint_dof_adr = self.ids.joint_qpos_adr, self.ids.joint_dof_adr
        self.actuator_joint_index, self.foot_sites = self.ids.actuator_joint_index, self.ids.foot_sites
        self.default_pose = jnp.asarray(rc.DEFAULT_POSE_RAD)
        self.torque_limit = jnp.asarray(rc.TORQUE_LIMIT_NM)
        self.reward_params, self.scales = R.reward_params(cfg), R.reward_scales(cfg)
        self.terrain_type_ids = jnp.asarray([T.TERRAIN_TYPES.index(t) for t in cfg.terrain_types], jnp.int32)
        self.terrain_type_names = T.TERRAIN_TYPES  # metric names of info["terrain_type"] ids (gaphl.rl.ppo)
        # a reference data at the default pose (reset starts from it and runs kinematics only)
        qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32).at[self.joint_qpos_adr].set(self.default_pose)
        self._data0 = mjx.make_data(self.mjx_model).replace(qpos=qpos0)
        self._sole_offsets = contacts.sole_grid()
        native_kw = {"nthread": native_threads} if backend == "native" else {}
        self.physics = physics.make_backend(backend, self.mj_model, self.mjx_model, self.ids,
                                            self.torque_limit, cfg.decimation, **native_kw)

    # ------------------------------------------------------------------ Brax interface
    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return O.observation_sizes(HISTORY_LENGTH)

    @property
    def action_size(self) -> int:
        return rc.ACTION_DIM

    @property
    def backend(self) -> str:
        """The physics backend's name (``physics.BACKENDS``)."""
        return self.physics.name

    def reset(self, rng: jax.Array) -> State:
        """New episode(s) on a curriculum tile: rng (2,) -> one env; (N, 2) -> N envs (vmapped)."""
        if rng.ndim > 1:
            return jax.vmap(self.reset)(rng)
        k_type, k_level, k_rest = jax.random.split(rng, 3)
        terrain_type = jax.random.choice(k_type, self.terrain_type_ids)
        level = jax.random.randint(k_level, (), 0, self.cfg.initial_level_max + 1, dtype=jnp.int32)
        zeros = jnp.zeros((T.MAX_BOXES, 3))
        return self.reset_from(k_rest, terrain_type, level, zeros, zeros, jnp.zeros(3), 0.0, False)

    def reset_with_terrain(self, rng: jax.Array, box_pos: jax.Array, box_half_size: jax.Array,
                           command: jax.Array, yaw_rad: jax.Array | float = 0.0) -> State:
        """An episode on a given terrain (e.g. ``terrain.eval_stairs``; (MAX_BOXES, 3) arrays) with a fixed
        command, spawned at the origin with yaw ``yaw_rad``, nominal physics (no randomization, no pushes, no
        initial joint noise); auto-reset keeps terrain, command and yaw. Batched if ``rng`` is (N, 2)."""
        return self.reset_from(rng, 0, 0, box_pos, box_half_size, command, yaw_rad, True)

    def reset_from(self, rng, terrain_type, level, box_pos, box_half_size, command, yaw_rad, fixed) -> State:
        """The general reset behind ``reset`` and ``reset_with_terrain`` (one traced graph for both: jit this
        to compile the reset once). ``fixed`` False: generate the (type, level) tile and ignore the terrain,
        command and yaw given. Batched if ``rng`` is (N, 2) (other args broadcast)."""
        if rng.ndim > 1:
            n = rng.shape[0]
            bc = lambda x, shape, dt: jnp.broadcast_to(jnp.asarray(x, dt), (n, *shape))
            return jax.vmap(self.reset_from)(
                rng, bc(terrain_type, (), jnp.int32), bc(level, (), jnp.int32),
                bc(box_pos, (T.MAX_BOXES, 3), jnp.float32), bc(box_half_size, (T.MAX_BOXES, 3), jnp.float32),
                bc(command, (3,), jnp.float32), bc(yaw_rad, (), jnp.float32), bc(fixed, (), bool))
        terrain = T.Terrain(jnp.asarray(box_pos, jnp.float32), jnp.asarray(box_half_size, jnp.float32))
        return self._new_episode(rng, jnp.asarray(terrain_type, jnp.int32), jnp.asarray(level, jnp.int32),
                                 terrain, jnp.asarray(command, jnp.float32), fixed,
                                 yaw_rad=jnp.asarray(yaw_rad, jnp.float32))

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (+ auto-reset) of N envs (``action`` (N, 32)): the batch-level chain
        ``_pre_physics`` (vmapped) -> the backend's physics step (``physics.Backend.step``, the seam) ->
        ``_post_physics`` (vmapped) -> ``_reset_done``. A single env's state and (32,) action step as a batch
        of one."""
        if action.ndim == 1:
            one = self.step(jax.tree_util.tree_map(lambda x: x[None], state), action[None])
            return jax.tree_util.tree_map(lambda x: x[0], one)
        pre = jax.vmap(self._pre_physics)(state, action)
        out = self.physics.step(pre.physics)
        stepped = jax.vmap(self._post_physics)(state, pre, out)
        return self._reset_done(stepped, pre.k_reset, pre.k_level)

    # ------------------------------------------------------------------ pieces
    def _observe(self, data, info: dict, height_gt, torque, joint_acc, foot_force, foot_height, base_height,
                 key: jax.Array):
        """Observation dict and the new history (H, 106): ``sensors.observe`` with this env's ids."""
        return sensors.observe(data, info, height_gt, torque, joint_acc, foot_force, foot_height, base_height,
                               key, joint_qpos_adr=self.ids.joint_qpos_adr,
                               joint_dof_adr=self.ids.joint_dof_adr, default_pose_rad=self.default_pose,
                               cfg=self.cfg)

    def _new_episode(self, key, terrain_type, level, terrain: T.Terrain | None, command, fixed,
                     yaw_rad=None, carry: dict | None = None) -> State:
        """A fresh state. ``fixed`` (traced bool): use ``terrain``/``command``, spawn at the origin with yaw
        ``yaw_rad`` (eval); else generate the (type, level) tile, sample the command, random spawn pose."""
        cfg = self.cfg
        k = jax.random.split(key, 10)
        fixed = jnp.asarray(fixed)
        generated = T.generate_tile(k[0], terrain_type, level)
        if terrain is not None:
            terrain = jax.tree_util.tree_map(lambda a, b: jnp.where(fixed, a, b), terrain, generated)
        else:
            terrain = generated
        progress = (carry or {}).get("curriculum_progress", jnp.float32(1.0))
        sampled = commands.sample_command(k[1], cfg, progress)
        command = sampled if command is None else jnp.where(fixed, command, sampled)
        yaw_rad, spawn_xy = spawn.spawn_yaw_xy(k[2], k[3], fixed, yaw_rad, cfg.spawn_xy_noise_m)
        command, heading_target = commands.follow_heading(jax.random.fold_in(k[1], 1), True, command, 0.0,
                                                          yaw_rad, cfg, progress, active=~fixed)
        base_pos, quat = spawn.base_pose(spawn_xy, yaw_rad,
                                         T.terrain_height_at(local_terrain(terrain, spawn_xy), spawn_xy))
        q = spawn.initial_joint_pos_rad(k[4], self.default_pose, fixed, cfg.initial_joint_noise_rad,
                                        cfg.randomization_enabled)
        qpos = self._data0.qpos.at[0:3].set(base_pos).at[3:7].set(quat).at[self.ids.joint_qpos_adr].set(q)
        qvel = jnp.zeros_like(self._data0.qvel)
        data = mjx.kinematics(self.mjx_model, self._data0.replace(qpos=qpos, qvel=qvel))
        data = mjx.com_pos(self.mjx_model, data)
        dr = randomize.for_episode(k[5], self.mjx_model, self.ids.body_groups, self.kp, self.kd,
                                   cfg.randomization, enabled=cfg.randomization_enabled,
                                   pushes_enabled=cfg.pushes_enabled, nominal_where=fixed)
        info = initial_info(k[6], k[7], terrain_type, level, terrain, command, fixed, spawn_xy, yaw_rad, dr,
                            qpos, cfg, carry)
        info["heading_target_rad"] = heading_target
        local = local_terrain(terrain, qpos[0:2])
        height_gt = grid_heightmap(local, qpos[0:3], yaw_rad)
        foot_height = contacts.foot_height(local, data.site_xpos[self.ids.foot_sites])
        base_height = qpos[2] - T.terrain_height_at(local, qpos[0:2])
        zj = jnp.zeros(rc.NUM_JOINTS)
        obs, history = self._observe(data, info, height_gt, zj, zj, jnp.zeros((2, 3)), foot_height,
                                     base_height, k[8])
        # the first history is the first noisy observation repeated
        info["history"] = jnp.broadcast_to(obs["o_pro_noisy"], history.shape)
        obs["o_his"] = info["history"].reshape(-1)
        return State(pipeline_state=data, obs=obs, reward=jnp.float32(0.0), done=jnp.float32(0.0),
                     metrics=state_metrics.reset_metrics(info["terrain_level"],
                                                         curriculum(info, "penalty_scale")), info=info)

    def _pre_physics(self, state: State, action: jax.Array) -> _Pre:
        """One env, before the physics: the step's keys, the action (joint targets, gait clock), the model
        fields (randomization, terrain slots near the feet and base), the push schedule."""
        info = state.info
        rng, k_push, k_cmd, k_obs, k_reset, k_level = jax.random.split(info["rng"], 6)
        act = self._apply_action(action, info)
        cfg, data0 = self.cfg, state.pipeline_state
        time_s = info["step_count"].astype(jnp.float32) * cfg.ctrl_dt_s
        dr, qvel, push_force = randomize.push_step(k_push, info["randomization"], time_s, data0.qvel,
                                                   cfg.randomization)
        fields = physics.model_fields(dr, T.Terrain(info["box_pos"], info["box_half_size"]), data0,
                                      self.ids.foot_sites, self.num_slots)
        inp = physics.PhysicsInput(data0.replace(qvel=qvel), fields, act.q_target, dr.kp, dr.kd, push_force)
        return _Pre(act, inp, dr, rng, k_cmd, k_obs, k_reset, k_level)

    def _post_physics(self, state: State, pre: _Pre, out: physics.PhysicsOutput) -> State:
        """One env, after the physics: measure -> terminate -> reward -> next info -> observe -> metrics.
        The returned state is the done step's (``_reset_done`` restarts it)."""
        info, act, data = dict(state.info), pre.act, out.data
        m = self._measure(data, info, act, out.torque, out.torque_desired)
        terminated, timeout = self._terminate(m, info)
        reward, total = self._reward(m.reward_inputs, terminated, info)
        info = self._next_info(info, pre.rng, pre.k_cmd, act, m, pre.dr, truncation=(timeout & ~terminated))
        obs, info["history"] = self._observe(data, info, grid_heightmap(m.local, m.base_pos, m.yaw), m.torque,
                                             m.joint_acc, m.foot_force, m.foot_height, m.base_height,
                                             pre.k_obs)
        metrics = state_metrics.step_metrics(total, R.termination_reward(terminated, self.cfg),
                                             info["terrain_level"], curriculum(info, "penalty_scale"),
                                             m.contact, m.prev_air_time_s, m.body_clearance_m,
                                             m.leg_contact_count, m.joint_stop_overshoot_rad)
        metrics["probe/episode_distance_m"] = episode_distance_m(info)
        done = (terminated | timeout).astype(jnp.float32)
        return State(pipeline_state=data, obs=obs, reward=reward, done=done, metrics=metrics, info=info)

    def reset_chunk(self, num_envs: int) -> int:
        """Envs restarted per pass of :meth:`_reset_done`'s loop: a sixteenth of the batch (at least 1)."""
        return max(1, num_envs // 16)

    def _reset_done(self, stepped: State, k_reset: jax.Array, k_level: jax.Array) -> State:
        """Brax ``AutoResetWrapper`` semantics, for the done envs only: a loop restarts them
        :meth:`reset_chunk` at a time (:meth:`_restart`), so a step without a done env builds no episode."""
        done = stepped.done > 0
        n = done.shape[0]
        chunk = min(n, self.reset_chunk(n))

        def restart_some(carry):
            st, todo = carry
            idx = jnp.nonzero(todo, size=chunk, fill_value=n)[0]  # n: no env (dropped below)
            take = jnp.minimum(idx, n - 1)
            fresh = jax.vmap(self._restart)(jax.tree_util.tree_map(lambda x: x[take], st), k_reset[take],
                                            k_level[take])
            st = jax.tree_util.tree_map(lambda x, f: x.at[idx].set(f, mode="drop"), st, fresh)
            return st, todo.at[idx].set(False, mode="drop")

        state, _ = jax.lax.while_loop(lambda c: jnp.any(c[1]), restart_some, (stepped, done))
        return state

    # ------------------------------------------------------------------ the steps of _step, in order
    def _apply_action(self, action: jax.Array, info: dict) -> _Action:
        """Action (32,) -> joint targets and the gait clock (non-finite entries read as 0)."""
        cfg = self.cfg
        action = jnp.where(jnp.isfinite(action), action, 0.0)
        q_target = joint_targets(action, self.default_pose, cfg.action_scale_rad)
        a_f = action[O.ACTION_SLICES["gait_frequency"].start] if cfg.gait_action_enabled else jnp.float32(0.0)
        phase, f_hz, f_buf, violation = gait.process_gait_action(
            a_f, info["gait_filter_hz"], info["gait_phase"], cfg.ctrl_dt_s, cfg.gait)
        if not cfg.gait_action_enabled:
            violation = jnp.float32(0.0)
        return _Action(action, q_target, phase, f_hz, f_buf, violation)

    def _measure(self, data, info: dict, act: _Action, torque, torque_desired) -> Measured:
        """Every quantity the termination, reward, observation and metrics read (``measure.measure``)."""
        return measure.measure(data, info, act, torque, torque_desired, self.ids, self.cfg,
                               self._sole_offsets)

    def _terminate(self, m: Measured, info: dict) -> tuple[jnp.ndarray, jnp.ndarray]:
        """(terminated, timeout), bools: a fall (base height or tilt), a torso/head/arm geom at the terrain,
        a non-finite state, (``terminate_past_joint_stop``) a joint past its hard stop,
        (``terminate_leg_contact``) a thigh/shin at the terrain or (``terminate_torque_saturation``) a joint
        saturated too long terminates; reaching ``episode_steps`` times out."""
        cfg = self.cfg
        body_contact = jnp.any(m.body_clearance_m < cfg.body_contact_margin_m)
        fell = terminations.fallen(m.base_height, m.gravity, cfg.min_base_height_m, cfg.max_tilt_rad)
        judged = judged_termination(cfg, m.joint_stop_overshoot_rad > terminations.JOINT_STOP_MARGIN_RAD,
                                    m.leg_contact_count > 0, m.torque_saturation_steps
                                    > terminations.torque_saturation_max_steps(cfg.ctrl_dt_s))
        terminated = fell | body_contact | ~m.finite | judged
        timeout = info["step_count"] + 1 >= cfg.episode_steps
        return terminated, timeout

    def _reward(self, x: R.RewardInputs, terminated, info: dict) -> tuple[jnp.ndarray, R.RewardTotal]:
        """(the step's reward, the weighted terms): ``rewards.compute_rewards`` with the dt factor and the
        penalty curriculum, then ``rewards.finalize_reward`` (NaN -> 0, clip, termination penalty)."""
        total = R.compute_rewards(x, self.reward_params, self.scales, dt_factor=R.reward_dt_factor(self.cfg),
                                        penalty_scale=curriculum(info, "penalty_scale"))
        return R.finalize_reward(total.total, terminated, self.cfg), total

    def _next_info(self, info: dict, rng, k_cmd, act: _Action, m: Measured, dr, truncation) -> dict:
        """``info`` of the continuing episode: counters, command resampling, gait clock,
        previous-step values."""
        cfg = self.cfg
        step_count = info["step_count"] + 1
        resample = (step_count % cfg.command_resample_steps == 0) & ~info["command_fixed"]
        progress = curriculum(info, "curriculum_progress")
        command = jnp.where(resample, commands.sample_command(k_cmd, cfg, progress), info["command"])
        command, heading_target = commands.follow_heading(jax.random.fold_in(k_cmd, 1), resample, command,
                                                          info["heading_target_rad"], m.yaw, cfg, progress,
                                                          active=~info["command_fixed"])
        return {
            **info, "rng": rng, "step_count": step_count, "command": command,
            "heading_target_rad": heading_target,
            "yaw_error_mean_rad_s": m.reward_inputs.yaw_error_mean_rad_s,
            "torque_saturation_steps": m.torque_saturation_steps,
            "gait_phase": act.gait_phase, "gait_frequency_hz": act.gait_frequency_hz,
            "gait_filter_hz": act.gait_filter_hz, "prev_action": act.action,
            "prev_prev_action": info["prev_action"],
            "prev_torque": m.torque, "prev_base_lin_vel": m.lin_vel_world, "foot_air_time_s": m.air_time_s,
            "foot_contact_time_s": m.contact_time_s, "randomization": dr,
            "command_speed_sum": info["command_speed_sum"] + jnp.linalg.norm(info["command"][:2]),
            "base_pos": m.base_pos, "base_quat": m.quat, "truncation": truncation.astype(jnp.float32),
        }

    def _restart(self, stepped: State, k_reset, k_level) -> State:
        """One done env restarted in place (terrain curriculum from the distance walked; the curricula,
        terrain type and, for fixed episodes, terrain/command/yaw carried over); the returned state keeps the
        done step's reward, done, truncation and metrics."""
        info = stepped.info
        distance, level = next_terrain_level(info, k_level, self.cfg)
        fresh = self._new_episode(k_reset, info["terrain_type"], level,
                                  T.Terrain(info["box_pos"], info["box_half_size"]),
                                  info["command"], info["command_fixed"], yaw_rad=info["spawn_yaw_rad"],
                                  carry={"episode_distance_m": distance, **{n: info[n] for n in CURRICULA}})
        return fresh.replace(reward=stepped.reward, done=stepped.done, metrics=stepped.metrics,
                             info={**fresh.info, "truncation": info["truncation"]})


class _Action(NamedTuple):
    """What ``GaphlEnv._apply_action`` makes of an action."""

    action: jax.Array  # (32,) the action with non-finite entries zeroed
    q_target: jax.Array  # (31,) PD joint targets, rad
    gait_phase: jax.Array  # () gait phase after this step
    gait_frequency_hz: jax.Array  # () post-processed gait frequency
    gait_filter_hz: jax.Array  # (N,) the frequency filter's buffer
    # () Hz by which the raw frequency left its range (0 without the gait action)
    gait_violation_hz: jax.Array


class _Pre(NamedTuple):
    """What ``GaphlEnv._pre_physics`` hands to the physics and to ``_post_physics`` (one env)."""

    act: _Action
    physics: physics.PhysicsInput
    dr: randomize.Randomization  # with the push schedule advanced
    rng: jax.Array  # the continuing episode's key
    k_cmd: jax.Array
    k_obs: jax.Array
    k_reset: jax.Array
    k_level: jax.Array


def grid_heightmap(local: T.Terrain, base_pos: jnp.ndarray, yaw: jnp.ndarray) -> jnp.ndarray:
    """Flattened (425,) ground-truth height map from the local boxes, clipped to ``grid.HEIGHT_RANGE_M``."""
    return grid.clip_heights(T.heightmap(local, base_pos, yaw)).reshape(-1)


def judged_termination(cfg: EnvConfig, past_stop: jnp.ndarray, leg_contact: jnp.ndarray,
                       saturated_too_long: jnp.ndarray | bool = False) -> jnp.ndarray:
    """The terminations whose cause stage 04 judges itself: (``terminate_past_joint_stop``) a joint more than
    ``terminations.JOINT_STOP_MARGIN_RAD`` past its stop, (``terminate_leg_contact``) a thigh/shin at the
    terrain, (``terminate_torque_saturation``) a saturation run longer than
    ``terminations.TORQUE_SATURATION_MAX_S``. The env's termination rule and the evaluation's reading of it
    (``measure/past_joint_stop``, ``measure/leg_contact_count`` of the terminal step) both call this; the
    evaluation judges in an env with all three off (``evaluation.rollout.policy_env_config``)."""
    return ((cfg.terminate_past_joint_stop & past_stop) | (cfg.terminate_leg_contact & leg_contact)
            | (cfg.terminate_torque_saturation & saturated_too_long))


__all__ = ["CURRICULA", "EnvConfig", "body_clearance_m", "GaphlEnv", "HISTORY_LENGTH", "MEASURE_METRICS",
           "PROBE_METRICS", "judged_termination",
           "curriculum",
           "default_config", "joint_targets", "quat_rotate_inv", "set_curriculum", "update_terrain_level"]
