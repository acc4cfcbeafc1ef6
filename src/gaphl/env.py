"""GaphlEnv: the MJX locomotion MDP of the paper's Sec. III with Brax's ``Env`` interface.

One env = one robot on its own box terrain tile (``gaphl.terrain``), whose K nearest boxes are copied into the
MJX model's collision slots every control step (``gaphl.scene``). ``reset(rng)`` / ``step(state, action)`` act on
one env; called with a batch (``rng`` of shape (N, 2), ``action`` of shape (N, 32)) they ``jax.vmap`` themselves,
which is what the trainer (``gaphl.ppo``) calls.

Timing: physics 0.005 s, decimation 4 (policy at 50 Hz), PD torques (``robot.pd_torque``) every physics step,
20 s episodes, commands resampled every 10 s (a ``standing_fraction`` of them zero).

Action (32,): ``q_target = q_default + action_scale * a[:31]``; ``a[31]`` -> gait frequency (``gaphl.gait``).

Observations (docs/architecture.md): ``o_pro`` (106), ``o_pro_noisy`` (106), ``o_pri`` (74), ``height_gt`` (425),
``height_noisy`` (425), ``o_his`` (HISTORY_LENGTH * 106, oldest first). Layout order: ``gaphl.mirror.O_PRO_LAYOUT``
and ``O_PRI_LAYOUT``. ``HISTORY_LENGTH = 10`` (0.2 s): the paper does not give H; 10 frames cover a third of
the slowest gait cycle's stance and keep the student's input at about 1k values.

Auto-reset: ``step`` resets a done env in place (Brax ``AutoResetWrapper`` semantics: the returned state of a
done step carries the *new* episode's observation, the done step's reward/done/truncation and metrics). The
terrain curriculum runs at that reset from the distance walked (:func:`update_terrain_level`); terrain type
stays, the level persists in ``info["terrain_level"]``, the tile is regenerated.

``State.info`` (per env): ``rng``, ``step_count``, ``command`` (3), ``command_fixed`` (bool: no resampling, keep
the terrain at auto-reset: the eval stage), ``gait_phase``, ``gait_frequency_hz``, ``gait_filter_hz`` (N),
``prev_action``, ``prev_prev_action``, ``prev_torque``, ``prev_base_lin_vel``, ``foot_air_time_s``,
``foot_contact_time_s``, ``terrain_type``, ``terrain_level``, ``box_pos``, ``box_half_size`` (MAX_BOXES, 3),
``spawn_xy``, ``command_speed_sum``, ``height_offset_m``, ``history`` (H, 106), ``randomization``
(``randomize.Randomization``), ``base_pos``, ``base_quat`` (wxyz), ``truncation``, ``episode_distance_m``
(distance walked by the last finished episode, logged at its reset).
``State.metrics``: ``reward/<term>`` (scaled contribution, i.e. ``scale * raw * ctrl_dt``), ``reward/termination``
and ``terrain_level``. The reward is ``finalize_reward``: the sum of the contributions clipped at 0, plus the
termination penalty.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from gaphl import gait, grid, mirror, randomize, rewards, scene
from gaphl import terrain as T
from gaphl.robot import constants as rc
from gaphl.robot import pd_torque

HISTORY_LENGTH = 10
NUM_LOCAL_BOXES = 64  # boxes nearest to the base used for height-map / foot queries (a tile has <= 25 in reach)
BODY_CONTACT_GEOMS = (
    "torso", "head", "left_shoulder", "left_upper_arm", "left_forearm", "left_hand",
    "right_shoulder", "right_upper_arm", "right_forearm", "right_hand",
)
UNDESIRED_CONTACT_GEOMS = ("left_thigh", "left_shin", "right_thigh", "right_shin")
PROBE_METRICS = (
    "probe/reward_unclipped", "probe/ang_vel_xy_sq", "probe/tracking_lin_vel", "probe/touchdowns",
    "probe/touchdown_air_time_s", "probe/episode_distance_m",
)
"""Walking probes in ``State.metrics`` (per env step): the weighted reward sum before the positive clip and the
termination penalty (per step, dt included), raw |w_xy|^2 (rad^2/s^2), raw tracking_lin_vel (in [0, 1]),
feet touching down this step and their summed air time (s), and the distance from spawn (m, meaningful on done
steps: the distance walked by the episode that just ended)."""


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
    standing_speed_threshold: float = 0.1
    """|v_cmd_xy| and |yaw| below this count as a stand command (gait stance, air-time reward)."""
    command_curriculum: bool = False
    """Sample commands from ranges interpolated between the ``command_easy_*`` ranges (progress 0) and the
    full ranges above (progress 1) by ``info["curriculum_progress"]``, which the trainer advances from measured
    tracking and episode length (``gaphl.ppo``, ``PPOConfig.curriculum``). Off: the full ranges always."""
    command_easy_vx_m_s: tuple[float, float] = (0.0, 1.0)
    """Forward-only speeds at progress 0 (the issue's 'forward first')."""
    command_easy_vy_m_s: tuple[float, float] = (-0.1, 0.1)
    command_easy_yaw_rad_s: tuple[float, float] = (-0.3, 0.3)
    # action
    action_scale_rad: float = 0.25
    pd_gains: str = "stiff"
    """PD gain table (``robot.constants.pd_gains``): "stiff" (stands with zero action) or "soft" (G1-like legs)."""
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
    hard_joint_limits: str = "all"
    """"all": every joint has a hard range limit (one constraint row each); "legs_waist": arm, wrist and head
    limits dropped (16 rows), left to the joint_pos_limits penalty."""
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
    """Per-cell probability that a cell is missing; it then reads the flat-ground value -STANDING_BASE_HEIGHT_M."""
    # terminations
    min_base_height_m: float = 0.45
    """Base height above the terrain under it below which the robot has fallen."""
    max_tilt_rad: float = 1.0
    body_contact_margin_m: float = 0.0
    """A torso/head/arm geom whose bounding sphere dips below terrain + margin terminates the episode."""
    # feet
    contact_force_threshold_n: float = 5.0
    hold_search_m: float = 0.3
    hold_search_points: int = 15
    edge_height_m: float = 0.03
    foothold_needs_edge: bool = False
    """feet_hold / feet_stair_flat only for feet with a terrain edge within ``hold_search_m`` (rewards.py)."""
    swing_height_m: float = 0.08
    """Peak sole clearance of the clock's swing trajectory (rewards.feet_swing_height)."""
    # rewards
    base_height_target_m: float = rc.STANDING_BASE_HEIGHT_M - 0.02
    arm_swing_gain: float = 1.0
    soft_joint_limit_factor: float = 0.9
    reward_scales: dict[str, float] = field(default_factory=rewards.default_scales)
    reward_times_dt: bool = True
    """Multiply the weighted sum by ctrl_dt, IsaacLab's convention (the paper's weights are IsaacLab's)."""
    only_positive_rewards: bool = True
    """Clip the per-step weighted sum at 0 before the termination penalty (legged_gym's only_positive_rewards).
    With the paper's penalty weights a randomly initialized humanoid earns about -9 per step, so without the
    clip PPO learns to end episodes early: measured on the cpu profile, mean episode length fell from 40 to
    12 steps in 300 iterations while the return 'improved' from -549 to -104."""
    termination_penalty: float = -200.0
    """Added (times ctrl_dt when reward_times_dt) on the step an episode terminates (not on timeouts);
    IsaacLab's humanoid termination_penalty weight."""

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


# ---------------------------------------------------------------------------------------------------- math
def quat_rotate_inv(quat: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """World vector v (3,) into the frame of ``quat`` (wxyz)."""
    w, u = quat[0], -quat[1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_yaw(quat: jnp.ndarray) -> jnp.ndarray:
    w, x, y, z = quat
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_rotate_inv(yaw: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


# ---------------------------------------------------------------------------------------------------- curriculum
def update_terrain_level(
    level: jnp.ndarray, distance_m: jnp.ndarray, mean_command_speed_m_s: jnp.ndarray, key: jax.Array,
    episode_length_s: float, tile_size_m: float = T.TILE_SIZE_M, num_levels: int = T.NUM_LEVELS,
) -> jnp.ndarray:
    """IsaacLab's ``terrain_levels_vel`` rule, per env (all args scalar).

    Promote when the robot walked farther than half a tile from its spawn point; demote (if not promoted) when
    it walked less than half the distance its commands asked for over a full episode
    (``0.5 * mean |v_cmd_xy| * episode_length_s``: an early fall demotes). A robot promoted past the last level
    is sent to a random level (IsaacLab), and levels never go below 0.
    """
    up = distance_m > tile_size_m / 2
    down = (distance_m < 0.5 * mean_command_speed_m_s * episode_length_s) & ~up
    new = level + up.astype(level.dtype) - down.astype(level.dtype)
    random_level = jax.random.randint(key, (), 0, num_levels, dtype=level.dtype)
    new = jnp.where(new >= num_levels, random_level, new)
    return jnp.maximum(new, 0)


# ---------------------------------------------------------------------------------------------------- env
class GaphlEnv(Env):
    """The GA-PHL locomotion env (see module docstring)."""

    def __init__(self, config: EnvConfig | None = None):
        self.cfg = config or default_config()
        cfg = self.cfg
        unknown = set(cfg.terrain_types) - set(T.TERRAIN_TYPES)
        if unknown:
            raise ValueError(f"EnvConfig.terrain_types has unknown {sorted(unknown)}; choose from {T.TERRAIN_TYPES}")
        if set(cfg.reward_scales) != set(rewards.REWARD_TERMS):
            missing = set(rewards.REWARD_TERMS) - set(cfg.reward_scales)
            extra = set(cfg.reward_scales) - set(rewards.REWARD_TERMS)
            raise KeyError(f"EnvConfig.reward_scales: missing {sorted(missing)}, unknown {sorted(extra)}")
        if cfg.plane_only and set(cfg.terrain_types) != {"flat"}:
            raise ValueError(f"EnvConfig.plane_only needs terrain_types=('flat',), got {cfg.terrain_types}")
        if cfg.hard_joint_limits not in ("all", "legs_waist"):
            raise ValueError(f"EnvConfig.hard_joint_limits={cfg.hard_joint_limits!r}; choose 'all' or 'legs_waist'")
        unlimited = tuple(rc.JOINT_NAMES[i] for i in rc.HEAD_JOINT_IDS + rc.ARM_JOINT_IDS) \
            if cfg.hard_joint_limits == "legs_waist" else ()
        model_kw = dict(leg_condim=cfg.leg_contact_condim, unlimited_joints=unlimited,
                        solver_iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations)
        if cfg.plane_only:
            self.mj_model, mjx_model = scene.load_scene(num_slots=0, floor_collides=True, floor_z_m=0.0, **model_kw)
        else:
            self.mj_model, mjx_model = scene.load_scene(num_slots=cfg.num_slots, floor_collides=cfg.floor_collides,
                                                        **model_kw)
        self.num_slots = 0 if cfg.plane_only else cfg.num_slots
        self.kp, self.kd = rc.pd_gains(cfg.pd_gains)
        self.mj_model.opt.timestep = cfg.physics_dt_s
        mjx_model = mjx_model.tree_replace({"opt.timestep": jnp.float32(cfg.physics_dt_s)})
        self.mjx_model = mjx_model
        m = self.mj_model

        def jid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

        self.joint_qpos_adr = np.array([m.jnt_qposadr[jid(n)] for n in rc.JOINT_NAMES])
        self.joint_dof_adr = np.array([m.jnt_dofadr[jid(n)] for n in rc.JOINT_NAMES])
        act_joint = [m.actuator_trnid[i, 0] for i in range(m.nu)]
        # ctrl[i] = torque of canonical joint actuator_joint_index[i]
        self.actuator_joint_index = np.array([rc.JOINT_NAMES.index(m.joint(j).name) for j in act_joint])
        self.base_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, rc.BASE_BODY)
        self.foot_bodies = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in rc.FOOT_BODIES])
        self.foot_sites = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in rc.FOOT_SITES])
        gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
        self.body_contact_geoms = np.array([gid(n) for n in BODY_CONTACT_GEOMS])
        self.body_contact_rbound = np.asarray(m.geom_rbound[self.body_contact_geoms], np.float32)
        self.undesired_geoms = np.array([gid(n) for n in UNDESIRED_CONTACT_GEOMS])
        # geom -> foot index (0 left, 1 right, -1 other), geom -> undesired index
        foot_of_geom = -np.ones(m.ngeom, np.int32)
        for f, body in enumerate(self.foot_bodies):
            foot_of_geom[(m.geom_bodyid == body) & (m.geom_contype > 0)] = f
        self.foot_of_geom = foot_of_geom
        undesired_of_geom = -np.ones(m.ngeom, np.int32)
        undesired_of_geom[self.undesired_geoms] = np.arange(len(self.undesired_geoms))
        self.undesired_of_geom = undesired_of_geom
        foot_geoms = np.isin(m.geom_bodyid, self.foot_bodies) & (m.geom_contype > 0)
        if m.opt.cone != mujoco.mjtCone.mjCONE_PYRAMIDAL or np.any(m.geom_condim[foot_geoms] != 3) or \
                np.any(m.geom_condim[(m.geom_contype > 0) & (m.geom_bodyid == 0)] != 3):
            raise ValueError("GaphlEnv decodes foot contact forces for pyramidal cones with condim-3 feet and terrain")
        self.body_groups = randomize.BodyGroups.from_body_names([m.body(i).name for i in range(m.nbody)])
        self.default_pose = jnp.asarray(rc.DEFAULT_POSE_RAD)
        self.torque_limit = jnp.asarray(rc.TORQUE_LIMIT_NM)
        lo, hi = rc.JOINT_RANGE_RAD[:, 0], rc.JOINT_RANGE_RAD[:, 1]
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * cfg.soft_joint_limit_factor
        self.reward_params = rewards.RewardParams(
            default_pose_rad=np.asarray(rc.DEFAULT_POSE_RAD),
            joint_pos_soft_lower_rad=mid - half, joint_pos_soft_upper_rad=mid + half,
            joint_vel_soft_limit_rad_s=np.asarray(rc.VELOCITY_LIMIT_RAD_S) * cfg.soft_joint_limit_factor,
            base_height_target_m=cfg.base_height_target_m, arm_swing_gain=cfg.arm_swing_gain,
            standing_speed_threshold=cfg.standing_speed_threshold,
            stance_fraction=cfg.gait.stance_fraction, swing_height_m=cfg.swing_height_m,
            foothold_needs_edge=cfg.foothold_needs_edge,
            waist_ids=rc.WAIST_JOINT_IDS + rc.HEAD_JOINT_IDS, arm_ids=rc.ARM_JOINT_IDS,
            hip_ids=rc.HIP_ROLL_YAW_JOINT_IDS,
            arm_swing_pairs=((rc.JOINT_NAMES.index("left_shoulder_pitch"), rc.JOINT_NAMES.index("right_hip_pitch")),
                             (rc.JOINT_NAMES.index("right_shoulder_pitch"), rc.JOINT_NAMES.index("left_hip_pitch"))),
        )
        scales = dict(cfg.reward_scales)
        if not cfg.gait_clock_enabled:
            scales.update({k: 0.0 for k in rewards.CLOCK_TERMS})
        self.scales = scales
        self.terrain_type_ids = jnp.asarray([T.TERRAIN_TYPES.index(t) for t in cfg.terrain_types], jnp.int32)
        self.terrain_type_names = T.TERRAIN_TYPES  # metric names of info["terrain_type"] ids (gaphl.ppo)
        # a reference data at the default pose (reset starts from it and runs kinematics only)
        data = mjx.make_data(mjx_model)
        qpos0 = jnp.asarray(m.qpos0, jnp.float32).at[self.joint_qpos_adr].set(self.default_pose)
        self._data0 = data.replace(qpos=qpos0)
        self._sole_offsets = self._sole_grid()

    # ------------------------------------------------------------------ Brax interface
    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {
            "o_pro": (mirror.O_PRO_SIZE,), "o_pro_noisy": (mirror.O_PRO_SIZE,), "o_pri": (mirror.O_PRI_SIZE,),
            "height_gt": (grid.NUM_CELLS,), "height_noisy": (grid.NUM_CELLS,),
            "o_his": (HISTORY_LENGTH * mirror.O_PRO_SIZE,),
        }

    @property
    def action_size(self) -> int:
        return rc.ACTION_DIM

    @property
    def backend(self) -> str:
        return "mjx"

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
        return self._new_episode(rng, jnp.asarray(terrain_type, jnp.int32), jnp.asarray(level, jnp.int32), terrain,
                                 jnp.asarray(command, jnp.float32), fixed, yaw_rad=jnp.asarray(yaw_rad, jnp.float32))

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (+ auto-reset). Batched if ``action`` is (N, 32)."""
        if action.ndim > 1:
            return jax.vmap(self.step)(state, action)
        return self._step(state, action)

    # ------------------------------------------------------------------ pieces
    def _sole_grid(self) -> np.ndarray:
        """(9, 2) sole sample points in the foot frame (3 x 3 over the sole rectangle, inset 1 cm)."""
        hx, hy = rc.SOLE_LENGTH_M / 2 - 0.01, rc.SOLE_WIDTH_M / 2 - 0.01
        xs, ys = np.meshgrid([-hx, 0.0, hx], [-hy, 0.0, hy], indexing="ij")
        return np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(np.float32)

    def command_ranges(self, progress) -> tuple[jnp.ndarray, jnp.ndarray]:
        """(low (3,), high (3,)) of the command ranges at curriculum ``progress`` in [0, 1] (vx, vy, yaw)."""
        cfg = self.cfg
        lo = jnp.array([cfg.command_vx_m_s[0], cfg.command_vy_m_s[0], cfg.command_yaw_rad_s[0]])
        hi = jnp.array([cfg.command_vx_m_s[1], cfg.command_vy_m_s[1], cfg.command_yaw_rad_s[1]])
        if not cfg.command_curriculum:
            return lo, hi
        easy_lo = jnp.array([cfg.command_easy_vx_m_s[0], cfg.command_easy_vy_m_s[0], cfg.command_easy_yaw_rad_s[0]])
        easy_hi = jnp.array([cfg.command_easy_vx_m_s[1], cfg.command_easy_vy_m_s[1], cfg.command_easy_yaw_rad_s[1]])
        p = jnp.clip(jnp.asarray(progress, jnp.float32), 0.0, 1.0)
        return easy_lo + p * (lo - easy_lo), easy_hi + p * (hi - easy_hi)

    def _sample_command(self, key: jax.Array, progress=1.0) -> jnp.ndarray:
        cfg = self.cfg
        k = jax.random.split(key, 4)
        lo, hi = self.command_ranges(progress)
        cmd = jax.random.uniform(k[0], (3,), minval=lo, maxval=hi)
        stand = jax.random.uniform(k[1]) < cfg.standing_fraction
        return jnp.where(stand, 0.0, cmd)

    def _is_standing(self, command: jnp.ndarray) -> jnp.ndarray:
        thr = self.cfg.standing_speed_threshold
        return (jnp.linalg.norm(command[:2]) < thr) & (jnp.abs(command[2]) < thr)

    def _local_terrain(self, terrain: T.Terrain, xy: jnp.ndarray) -> T.Terrain:
        pos, half = scene.select_slots(terrain, xy, NUM_LOCAL_BOXES)
        return T.Terrain(pos, half)

    def _contacts(self, data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """(foot force (2, 3) world, on the robot, N; undesired contact count ())."""
        c = data._impl.contact
        efc = data._impl.efc_force
        addr = c.efc_address
        valid = addr >= 0
        a = jnp.where(valid, addr, 0)
        p = efc[a[:, None] + jnp.arange(4)[None, :]]  # (C, 4) pyramid
        fn = jnp.sum(p, axis=-1)
        ft1 = (p[:, 0] - p[:, 1]) * c.friction[:, 0]
        ft2 = (p[:, 2] - p[:, 3]) * c.friction[:, 1]
        f_local = jnp.stack([fn, ft1, ft2], axis=-1) * valid[:, None]
        f_world = jnp.einsum("ci,cij->cj", f_local, c.frame)  # force of geom1 on geom2
        g1, g2 = c.geom[:, 0], c.geom[:, 1]
        foot2 = jnp.asarray(self.foot_of_geom)[g2]
        foot1 = jnp.asarray(self.foot_of_geom)[g1]
        force = jnp.zeros((2, 3))
        for f in range(2):
            w = (foot2 == f).astype(jnp.float32) - (foot1 == f).astype(jnp.float32)
            force = force.at[f].set(jnp.sum(w[:, None] * f_world, axis=0))
        active = valid & (c.dist < 0.0)
        und = jnp.maximum(jnp.asarray(self.undesired_of_geom)[g1], jnp.asarray(self.undesired_of_geom)[g2])
        mask = active & (und >= 0)
        hit = jnp.zeros(len(self.undesired_geoms)).at[jnp.where(mask, und, 0)].max(mask.astype(jnp.float32))
        return force, jnp.sum(hit)

    def _hold_dist_sq(self, local: T.Terrain, foot_xy: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """(2,) squared distance of each foot to its tread centre (see rewards.feet_hold) and (2,) 1.0 where
        a terrain edge lies within the search range of the foot."""
        cfg = self.cfg
        s = jnp.linspace(cfg.hold_search_m / cfg.hold_search_points, cfg.hold_search_m, cfg.hold_search_points)
        dirs = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        pts = foot_xy[:, None, None, :] + dirs[None, :, None, :] * s[None, None, :, None]  # (2, 4, S, 2)
        h = T.terrain_height_at(local, pts)
        h0 = T.terrain_height_at(local, foot_xy)  # (2,)
        edge = jnp.abs(h - h0[:, None, None]) > cfg.edge_height_m
        first = jnp.where(edge, s[None, None, :], cfg.hold_search_m)
        d = jnp.min(first, axis=-1)  # (2, 4): +x, -x, +y, -y
        off_x = (d[:, 0] - d[:, 1]) / 2
        off_y = (d[:, 2] - d[:, 3]) / 2
        return off_x ** 2 + off_y ** 2, jnp.any(edge, axis=(1, 2)).astype(jnp.float32)

    def _sole_unevenness(self, local: T.Terrain, foot_xy: jnp.ndarray, foot_yaw: jnp.ndarray) -> jnp.ndarray:
        """(2,) r_D: sum over 3 x 3 sole points of the depth below the highest (each clipped at 0.2 m)."""
        o = jnp.asarray(self._sole_offsets)
        c, s = jnp.cos(foot_yaw)[:, None], jnp.sin(foot_yaw)[:, None]
        px = foot_xy[:, None, 0] + c * o[None, :, 0] - s * o[None, :, 1]
        py = foot_xy[:, None, 1] + s * o[None, :, 0] + c * o[None, :, 1]
        h = T.terrain_height_at(local, jnp.stack([px, py], axis=-1))  # (2, 9)
        return jnp.sum(jnp.clip(jnp.max(h, axis=-1, keepdims=True) - h, 0.0, 0.2), axis=-1)

    def _observe(self, data, info: dict, height_gt: jnp.ndarray, torque: jnp.ndarray, joint_acc: jnp.ndarray,
                 foot_force: jnp.ndarray, foot_height: jnp.ndarray, base_height: jnp.ndarray, key: jax.Array):
        """Observation dict and the new history (H, 106)."""
        cfg = self.cfg
        quat = data.qpos[3:7]
        q = data.qpos[self.joint_qpos_adr]
        qd = data.qvel[self.joint_dof_adr]
        ang_vel = data.qvel[3:6]
        gravity = quat_rotate_inv(quat, jnp.array([0.0, 0.0, -1.0]))
        gait_sig = gait.gait_signals(info["gait_phase"], info["gait_frequency_hz"])
        if not cfg.gait_clock_enabled:
            gait_sig = jnp.zeros(3)
        parts = [info["command"], ang_vel, gravity, q - self.default_pose, qd, info["prev_action"], gait_sig]
        o_pro = jnp.concatenate(parts)
        lin_vel = quat_rotate_inv(quat, data.qvel[0:3])
        o_pri = jnp.concatenate([lin_vel, torque, joint_acc, foot_force.reshape(-1), foot_height, base_height[None]])
        k = jax.random.split(key, 4)
        if cfg.observation_noise_enabled:
            sd = np.zeros(mirror.O_PRO_SIZE, np.float32)
            sl = mirror.O_PRO_SLICES
            sd[sl["base_ang_vel"]] = cfg.noise_ang_vel_rad_s
            sd[sl["projected_gravity"]] = cfg.noise_gravity
            sd[sl["joint_pos"]] = cfg.noise_joint_pos_rad
            sd[sl["joint_vel"]] = cfg.noise_joint_vel_rad_s
            o_pro_noisy = o_pro + jnp.asarray(sd) * jax.random.normal(k[0], o_pro.shape)
            drop = jax.random.uniform(k[1], height_gt.shape) < cfg.height_dropout_prob
            height_noisy = height_gt + info["height_offset_m"] + cfg.noise_height_m * jax.random.normal(
                k[2], height_gt.shape)
            height_noisy = jnp.where(drop, -rc.STANDING_BASE_HEIGHT_M, height_noisy)
        else:
            o_pro_noisy, height_noisy = o_pro, height_gt
        history = jnp.concatenate([info["history"][1:], o_pro_noisy[None]], axis=0)
        obs = {
            "o_pro": o_pro, "o_pro_noisy": o_pro_noisy, "o_pri": o_pri, "height_gt": height_gt,
            "height_noisy": height_noisy, "o_his": history.reshape(-1),
        }
        return obs, history

    def _feet_kinematics(self, data):
        """Foot site positions (2, 3), linear (2, 3) and angular (2, 3) world velocities, foot yaw (2,)."""
        pos = data.site_xpos[self.foot_sites]
        cvel = data.cvel[self.foot_bodies]  # (2, 6) [rot, lin] at subtree_com of the root
        ang = cvel[:, :3]
        lin = cvel[:, 3:] + jnp.cross(ang, pos - data.subtree_com[self.base_body][None])
        mat = data.site_xmat[self.foot_sites].reshape(2, 3, 3)
        yaw = jnp.arctan2(mat[:, 1, 0], mat[:, 0, 0])
        return pos, lin, ang, yaw

    def _foot_terrain(self, local: T.Terrain, foot_pos: jnp.ndarray) -> jnp.ndarray:
        """(2,) foot sole height above the terrain under it."""
        return foot_pos[:, 2] - T.terrain_height_at(local, foot_pos[:, :2])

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
        sampled = self._sample_command(k[1], progress)
        command = sampled if command is None else jnp.where(fixed, command, sampled)
        yaw_random = jax.random.uniform(k[2], (), minval=-jnp.pi, maxval=jnp.pi)
        yaw_rad = jnp.where(fixed, jnp.float32(0.0) if yaw_rad is None else yaw_rad, yaw_random)
        spawn_xy = jax.random.uniform(k[3], (2,), minval=-cfg.spawn_xy_noise_m, maxval=cfg.spawn_xy_noise_m)
        spawn_xy = jnp.where(fixed, 0.0, spawn_xy)
        ground_z = T.terrain_height_at(self._local_terrain(terrain, spawn_xy), spawn_xy)
        base_pos = jnp.concatenate([spawn_xy, (ground_z + rc.STANDING_BASE_HEIGHT_M + 0.01)[None]])
        quat = jnp.array([jnp.cos(yaw_rad / 2), 0.0, 0.0, jnp.sin(yaw_rad / 2)])
        q = self.default_pose
        if cfg.randomization_enabled:
            noise = jax.random.uniform(k[4], q.shape, minval=-1.0, maxval=1.0) * cfg.initial_joint_noise_rad
            q = q + jnp.where(fixed, 0.0, noise)
        qpos = self._data0.qpos.at[0:3].set(base_pos).at[3:7].set(quat).at[self.joint_qpos_adr].set(q)
        qvel = jnp.zeros_like(self._data0.qvel)
        data = mjx.kinematics(self.mjx_model, self._data0.replace(qpos=qpos, qvel=qvel))
        data = mjx.com_pos(self.mjx_model, data)
        if cfg.randomization_enabled:
            dr = randomize.sample(k[5], self.mjx_model, self.body_groups, self.kp, self.kd,
                                  cfg.randomization, pushes_enabled=cfg.pushes_enabled)
            nom = randomize.nominal(self.mjx_model, self.kp, self.kd)
            dr = jax.tree_util.tree_map(lambda a, b: jnp.where(fixed, a, b), nom, dr)
        else:
            dr = randomize.nominal(self.mjx_model, self.kp, self.kd)
        f0 = cfg.gait.nominal_frequency_hz
        zeros_a = jnp.zeros(rc.ACTION_DIM)
        info = {
            "rng": k[6], "step_count": jnp.int32(0), "command": command, "command_fixed": jnp.asarray(fixed),
            "gait_phase": jnp.float32(0.0), "gait_frequency_hz": jnp.float32(f0),
            "gait_filter_hz": gait.init_filter(cfg.gait.filter_window, f0),
            "prev_action": zeros_a, "prev_prev_action": zeros_a, "prev_torque": jnp.zeros(rc.NUM_JOINTS),
            "prev_base_lin_vel": jnp.zeros(3), "foot_air_time_s": jnp.zeros(2), "foot_contact_time_s": jnp.zeros(2),
            "terrain_type": jnp.asarray(terrain_type, jnp.int32), "terrain_level": jnp.asarray(level, jnp.int32),
            "box_pos": terrain.box_pos, "box_half_size": terrain.box_half_size, "spawn_xy": spawn_xy,
            "spawn_yaw_rad": yaw_rad,
            "command_speed_sum": jnp.float32(0.0),
            "height_offset_m": (jax.random.uniform(k[7], (), minval=-1.0, maxval=1.0) * cfg.noise_height_offset_m
                                if cfg.observation_noise_enabled else jnp.float32(0.0)),
            "history": jnp.zeros((HISTORY_LENGTH, mirror.O_PRO_SIZE)), "randomization": dr,
            "base_pos": qpos[0:3], "base_quat": qpos[3:7], "truncation": jnp.float32(0.0),
            "episode_distance_m": jnp.float32(0.0),
            "penalty_scale": jnp.float32(1.0),
            "curriculum_progress": jnp.float32(1.0),
        }
        if carry is not None:
            info.update(carry)
        local = self._local_terrain(terrain, qpos[0:2])
        height_gt = grid_heightmap(local, qpos[0:3], yaw_rad)
        foot_pos = data.site_xpos[self.foot_sites]
        foot_height = self._foot_terrain(local, foot_pos)
        base_height = qpos[2] - T.terrain_height_at(local, qpos[0:2])
        zj = jnp.zeros(rc.NUM_JOINTS)
        obs, history = self._observe(data, info, height_gt, zj, zj, jnp.zeros((2, 3)), foot_height, base_height, k[8])
        # the first history is the first noisy observation repeated
        history = jnp.broadcast_to(obs["o_pro_noisy"], history.shape)
        obs["o_his"] = history.reshape(-1)
        info["history"] = history
        metrics = {f"reward/{n}": jnp.float32(0.0) for n in (*rewards.REWARD_TERMS, "termination")}
        metrics["terrain_level"] = info["terrain_level"].astype(jnp.float32)
        metrics["penalty_scale"] = info["penalty_scale"]
        metrics.update({k: jnp.float32(0.0) for k in PROBE_METRICS})
        return State(pipeline_state=data, obs=obs, reward=jnp.float32(0.0), done=jnp.float32(0.0),
                     metrics=metrics, info=info)

    def _physics(self, model, data, q_target, dr, push_force):
        """``decimation`` physics steps with PD torques each step. Returns (data, applied torque, desired)."""
        kp, kd = dr.kp, dr.kd
        xfrc = jnp.zeros_like(data.xfrc_applied).at[self.base_body, 0:3].set(push_force)
        data = data.replace(xfrc_applied=xfrc)
        act_idx = jnp.asarray(self.actuator_joint_index)

        def substep(d, _):
            q = d.qpos[self.joint_qpos_adr]
            qd = d.qvel[self.joint_dof_adr]
            desired = kp * (q_target - q) - kd * qd
            tau = pd_torque(q, qd, q_target, kp, kd, self.torque_limit)
            d = mjx.step(model, d.replace(ctrl=tau[act_idx]))
            return d, (tau, desired)

        data, (tau, desired) = jax.lax.scan(substep, data, None, length=self.cfg.decimation)
        return data, tau[-1], desired[-1]

    def _step(self, state: State, action: jax.Array) -> State:
        cfg = self.cfg
        info = dict(state.info)
        rng, k_push, k_cmd, k_obs, k_reset, k_level = jax.random.split(info["rng"], 6)
        data0 = state.pipeline_state
        terrain = T.Terrain(info["box_pos"], info["box_half_size"])
        dr = info["randomization"]
        # ---- action -> joint targets and gait clock
        action = jnp.where(jnp.isfinite(action), action, 0.0)
        q_target = self.default_pose + cfg.action_scale_rad * action[: rc.NUM_JOINTS]
        a_f = action[rc.NUM_JOINTS] if cfg.gait_action_enabled else jnp.float32(0.0)
        phase, f_hz, f_buf, violation = gait.process_gait_action(
            a_f, info["gait_filter_hz"], info["gait_phase"], cfg.ctrl_dt_s, cfg.gait)
        if not cfg.gait_action_enabled:
            violation = jnp.float32(0.0)
        # ---- model for this env: randomization + terrain slots near the feet
        model = randomize.apply_to_model(self.mjx_model, dr)
        if self.num_slots > 0:
            foot_xy = data0.site_xpos[self.foot_sites][:, :2]
            slot_pos, slot_size = scene.select_slots(terrain, jnp.concatenate([foot_xy, data0.qpos[None, 0:2]]),
                                                     self.num_slots)
            model = scene.apply_slots(model, slot_pos, slot_size)
        time_s = info["step_count"].astype(jnp.float32) * cfg.ctrl_dt_s
        dr, qvel, push_force = randomize.push_step(k_push, dr, time_s, data0.qvel, cfg.randomization)
        data = data0.replace(qvel=qvel)
        data, torque, torque_desired = self._physics(model, data, q_target, dr, push_force)
        # ---- quantities
        qpos, qvel = data.qpos, data.qvel
        base_pos, quat = qpos[0:3], qpos[3:7]
        yaw = quat_yaw(quat)
        local = self._local_terrain(terrain, base_pos[:2])
        foot_pos, foot_vel, foot_ang_vel, foot_yaw = self._feet_kinematics(data)
        foot_force, n_undesired = self._contacts(data)
        foot_height = self._foot_terrain(local, foot_pos)
        contact = (foot_force[:, 2] > cfg.contact_force_threshold_n).astype(jnp.float32)
        info_prev_air = info["foot_air_time_s"]
        air = jnp.where(contact > 0, 0.0, info["foot_air_time_s"] + cfg.ctrl_dt_s)
        contact_time = jnp.where(contact > 0, info["foot_contact_time_s"] + cfg.ctrl_dt_s, 0.0)
        ground_under_base = T.terrain_height_at(local, base_pos[:2])
        base_height = base_pos[2] - ground_under_base
        feet_z = foot_pos[:, 2]
        n_contact = jnp.sum(contact)
        mean_feet_z = jnp.where(n_contact > 0, jnp.sum(contact * feet_z) / jnp.maximum(n_contact, 1.0),
                                jnp.mean(feet_z))
        gravity = quat_rotate_inv(quat, jnp.array([0.0, 0.0, -1.0]))
        lin_vel_world = qvel[0:3]
        standing = self._is_standing(info["command"])
        stance = gait.stance_mask(phase, standing, cfg.gait)
        q = qpos[self.joint_qpos_adr]
        qd = qvel[self.joint_dof_adr]
        joint_acc = data.qacc[self.joint_dof_adr]
        hold_dist_sq, near_edge = self._hold_dist_sq(local, foot_pos[:, :2])
        x = rewards.RewardInputs(
            command=info["command"], base_lin_vel_yaw=yaw_rotate_inv(yaw, lin_vel_world),
            base_ang_vel=qvel[3:6], base_yaw_rate=jnp.dot(_quat_rotate(quat, qvel[3:6]), jnp.array([0.0, 0.0, 1.0])),
            base_lin_acc=(lin_vel_world - info["prev_base_lin_vel"]) / cfg.ctrl_dt_s,
            projected_gravity=gravity, base_height_over_feet_m=base_pos[2] - mean_feet_z,
            joint_pos=q, joint_vel=qd, joint_acc=joint_acc, torque=torque, torque_desired=torque_desired,
            prev_torque=info["prev_torque"], action=action, prev_action=info["prev_action"],
            prev_prev_action=info["prev_prev_action"], gait_violation_hz=violation, stance=stance,
            foot_contact=contact, foot_force=foot_force, foot_vel=foot_vel, foot_ang_vel=foot_ang_vel,
            foot_air_time_s=air, foot_contact_time_s=contact_time,
            undesired_contact_count=n_undesired, hold_dist_sq_m2=hold_dist_sq,
            sole_unevenness_m=self._sole_unevenness(local, foot_pos[:, :2], foot_yaw),
            foot_near_edge=near_edge, foot_height_m=foot_height, gait_phase=phase,
        )
        _, raw = rewards.compute_rewards(x, self.reward_params, self.scales)
        dt_factor = cfg.ctrl_dt_s if cfg.reward_times_dt else 1.0
        # penalty curriculum: the trainer writes info["penalty_scale"] (rewards.penalty_curriculum_scale)
        contributions = {n: self.scales[n] * v * dt_factor * (info["penalty_scale"] if self.scales[n] < 0 else 1.0)
                         for n, v in raw.items()}
        reward = sum(contributions.values())
        unclipped = reward
        # ---- terminations
        geom_xy = data.geom_xpos[self.body_contact_geoms]
        body_clear = geom_xy[:, 2] - T.terrain_height_at(local, geom_xy[:, :2]) - jnp.asarray(self.body_contact_rbound)
        body_contact = jnp.any(body_clear < cfg.body_contact_margin_m)
        fell = (base_height < cfg.min_base_height_m) | (gravity[2] > -jnp.cos(cfg.max_tilt_rad))
        nan = ~jnp.all(jnp.isfinite(qpos)) | ~jnp.all(jnp.isfinite(qvel))
        terminated = fell | body_contact | nan
        step_count = info["step_count"] + 1
        timeout = step_count >= cfg.episode_steps
        done = terminated | timeout
        truncation = (timeout & ~terminated).astype(jnp.float32)
        reward = finalize_reward(reward, terminated, cfg)
        # ---- next info (continuing episode)
        resample = (step_count % cfg.command_resample_steps == 0) & ~info["command_fixed"]
        command = jnp.where(resample, self._sample_command(k_cmd, info["curriculum_progress"]), info["command"])
        info.update({
            "rng": rng, "step_count": step_count, "command": command, "gait_phase": phase,
            "gait_frequency_hz": f_hz, "gait_filter_hz": f_buf, "prev_action": action,
            "prev_prev_action": info["prev_action"], "prev_torque": torque, "prev_base_lin_vel": lin_vel_world,
            "foot_air_time_s": air, "foot_contact_time_s": contact_time, "randomization": dr,
            "command_speed_sum": info["command_speed_sum"] + jnp.linalg.norm(info["command"][:2]),
            "base_pos": base_pos, "base_quat": quat, "truncation": truncation,
        })
        height_gt = grid_heightmap(local, base_pos, yaw)
        obs, history = self._observe(data, info, height_gt, torque, joint_acc, foot_force, foot_height, base_height,
                                     k_obs)
        info["history"] = history
        metrics = {f"reward/{n}": v for n, v in contributions.items()}
        metrics["reward/termination"] = terminated.astype(jnp.float32) * cfg.termination_penalty * dt_factor
        metrics["terrain_level"] = info["terrain_level"].astype(jnp.float32)
        metrics["penalty_scale"] = info["penalty_scale"]
        touchdown = (contact > 0) & (info_prev_air > 0)
        metrics.update({
            "probe/reward_unclipped": jnp.where(jnp.isfinite(unclipped), unclipped, 0.0),
            "probe/ang_vel_xy_sq": raw["ang_vel_xy_l2"],
            "probe/tracking_lin_vel": raw["tracking_lin_vel"],
            "probe/touchdowns": jnp.sum(touchdown.astype(jnp.float32)),
            "probe/touchdown_air_time_s": jnp.sum(jnp.where(touchdown, info_prev_air, 0.0)),
            "probe/episode_distance_m": jnp.float32(0.0),
        })
        stepped = State(pipeline_state=data, obs=obs, reward=reward, done=done.astype(jnp.float32),
                        metrics=metrics, info=info)
        # ---- auto-reset with the curriculum
        distance = jnp.linalg.norm(base_pos[:2] - info["spawn_xy"])
        distance = jnp.where(jnp.isfinite(distance), distance, 0.0)
        mean_speed = info["command_speed_sum"] / step_count.astype(jnp.float32)
        level = info["terrain_level"]
        if cfg.curriculum_enabled:
            level = jnp.where(info["command_fixed"], level, update_terrain_level(
                level, distance, mean_speed, k_level, cfg.episode_length_s))
        fresh = self._new_episode(k_reset, info["terrain_type"], level, T.Terrain(info["box_pos"], info["box_half_size"]),
                                  info["command"], info["command_fixed"], yaw_rad=info["spawn_yaw_rad"],
                                  carry={"episode_distance_m": distance, "penalty_scale": info["penalty_scale"],
                                         "curriculum_progress": info["curriculum_progress"]})
        metrics = {**metrics, "probe/episode_distance_m": distance}
        stepped = stepped.replace(metrics=metrics)
        fresh = fresh.replace(reward=reward, done=stepped.done, metrics=metrics,
                              info={**fresh.info, "truncation": truncation})
        return jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), fresh, stepped)


def finalize_reward(weighted_sum: jnp.ndarray, terminated: jnp.ndarray, cfg: EnvConfig) -> jnp.ndarray:
    """Per-step reward from the (dt-scaled) weighted sum of the terms: NaN -> 0, clipped at 0 when
    ``only_positive_rewards``, then the termination penalty (times dt) on a terminating step."""
    r = jnp.where(jnp.isfinite(weighted_sum), weighted_sum, 0.0)
    if cfg.only_positive_rewards:
        r = jnp.maximum(r, 0.0)
    dt_factor = cfg.ctrl_dt_s if cfg.reward_times_dt else 1.0
    return r + terminated.astype(jnp.float32) * cfg.termination_penalty * dt_factor


def _quat_rotate(quat: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """Body vector v (3,) into the world frame."""
    w, u = quat[0], quat[1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def grid_heightmap(local: T.Terrain, base_pos: jnp.ndarray, yaw: jnp.ndarray) -> jnp.ndarray:
    """Flattened (425,) ground-truth height map from the local boxes, clipped to ``grid.HEIGHT_RANGE_M``."""
    return grid.clip_heights(T.heightmap(local, base_pos, yaw)).reshape(-1)


def mirror_state(env: GaphlEnv, state: State) -> State:
    """The left-right mirrored twin of a single-env state on a y-symmetric terrain (for the mirror test).

    Physics state reflected (``mirror.mirror_qpos_qvel``; derived kinematics are recomputed by the next
    ``mjx.step``, only the foot sites used for slot selection are mirrored here); command, actions,
    torques and history mirrored; gait phase shifted by 0.5; per-foot timers swapped; terrain boxes y-reflected.
    """
    info = dict(state.info)
    qpos, qvel = mirror.mirror_qpos_qvel(state.pipeline_state.qpos, state.pipeline_state.qvel,
                                         env.joint_qpos_adr, env.joint_dof_adr)
    ps = state.pipeline_state
    site_xpos = ps.site_xpos.at[env.foot_sites].set(ps.site_xpos[env.foot_sites[::-1]]) * jnp.array([1.0, -1.0, 1.0])
    data = ps.replace(qpos=qpos, qvel=qvel, site_xpos=site_xpos)
    flip3 = jnp.array([1.0, -1.0, 1.0])
    info.update({
        "command": info["command"] * jnp.array([1.0, -1.0, -1.0]),
        "gait_phase": jnp.mod(info["gait_phase"] + 0.5, 1.0),
        "prev_action": mirror.mirror_action(info["prev_action"]),
        "prev_prev_action": mirror.mirror_action(info["prev_prev_action"]),
        "prev_torque": mirror.mirror_joints(info["prev_torque"]),
        "prev_base_lin_vel": info["prev_base_lin_vel"] * flip3,
        "foot_air_time_s": info["foot_air_time_s"][::-1], "foot_contact_time_s": info["foot_contact_time_s"][::-1],
        "box_pos": info["box_pos"] * flip3, "spawn_xy": info["spawn_xy"] * jnp.array([1.0, -1.0]),
        "history": mirror.mirror_obs({"o_his": info["history"].reshape(-1)})["o_his"].reshape(info["history"].shape),
        "base_pos": qpos[0:3], "base_quat": qpos[3:7], "spawn_yaw_rad": -info["spawn_yaw_rad"],
    })
    return state.replace(pipeline_state=data, obs=mirror.mirror_obs(state.obs), info=info)


__all__ = ["EnvConfig", "GaphlEnv", "HISTORY_LENGTH", "default_config", "mirror_state", "update_terrain_level"]
