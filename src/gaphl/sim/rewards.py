"""Reward terms of the paper's Table "Reward Term", as pure functions with an explicit name -> (fn, scale)
map.

Every term returns its *raw* value (a scalar per env) from a :class:`RewardInputs` built once per control
step by env.py. :func:`compute_rewards` is the one place that weights and sums them: term k contributes
``scale_k * raw_k * dt_factor`` (times ``penalty_scale`` when ``scale_k < 0``), and the total is the sum of
the contributions. The env passes ``dt_factor = ctrl_dt_s`` (0.02 s) when ``EnvConfig.reward_times_dt`` (the
default: IsaacLab's convention, whose weights the paper prints, so the scales are per second of walking) and 1
otherwise; ``penalty_scale`` is its penalty curriculum. The env then clips the total at 0 and adds the
termination penalty (:func:`finalize_reward`). The sign lives in the scale.

Readings of ambiguous formulas (the table's printed form in brackets):

- contact_swing_track [``-sum C̄ (1 - exp(|f|^2/50)) - sum C (1 - exp(|v_xy|^2/5))``, weight +0.5]: as printed
  the exponents are positive, which would *reward* force in swing. Read with negative exponents:
  ``-sum_i (1 - C_i)(1 - exp(-|F_i|^2/50)) - sum_i C_i (1 - exp(-|v_xy,i|^2/5))`` in [-2, 0] per foot pair:
  a swing foot (gait phase says swing) is punished for carrying force, a stance foot for moving. C_i is the
  stance indicator from the gait clock (gait.stance_mask). Forces in N, velocities in m/s.
- natural_swing_arm [``exp((q-q_tgt)^2/0.02) + exp((v-v_tgt)^2/0.1)``, +0.05]: read with negative exponents,
  each in (0, 1], squared norms over the 14 arm joints. The target is a contralateral swing: each shoulder
  pitch follows the *opposite* hip pitch, ``q_tgt = q_def + g * (q_hip_opp - q_hip_opp_def)``,
  ``v_tgt = g * qd_hip_opp`` with ``g = arm_swing_gain`` (both pitch axes along +y, so same-sign flexion
  means left arm forward with right leg forward); the other arm joints target their default and zero velocity.
- gait_action_limit [``-n_lim``, -0.25]: the raw value is ``n_lim`` = Hz by which the scaled, unclipped
  frequency left [0.7, 1.3] (gait.clip_frequency); the negative scale punishes it (the printed ``-`` and ``-``
  would cancel into a bonus).
- joint_{pos,vel,torque}_limits [``-n_lim``, 0.2/0.025/0.01]: raw ``n_lim`` >= 0 (IsaacLab's definitions:
  rad outside the soft position range; rad/s above the soft velocity limit, clipped to 1 per joint; N m
  clipped away by the torque limit), scales -0.2/-0.025/-0.01.
- joint_deviation_{waist,arm,hip} [``-sum |theta - theta_def|^2``, 0.3/0.01/0.5]: raw ``sum (q - q_def)^2``
  and negative scales. Waist group = 3 waist + 2 head joints (the head has no other term and no task); hip
  group = hip roll + hip yaw of both legs (IsaacLab G1); arm group = 14 arm joints.
- lin_acc_l2 [``|v_dot|^2``]: world-frame base linear acceleration by finite difference over one control step.
- undesired_contacts [``n_coll``]: number of robot bodies other than the feet touching terrain (env.py).
- feet_stumble: count of feet with horizontal contact force > 2 x vertical.
- feet_slide [``I_c (|v_foot| + 0.25 |w_foot|)``]: summed over feet in contact, full 3-D norms as printed.
- feet_air_time [``min(air_time, 0.5)``]: IsaacLab's ``feet_air_time_positive_biped``: in single stance, the
  smaller of (swing foot's air time, stance foot's contact time), capped at 0.5 s; zero for stand commands.
- feet_hold [``exp(-100 |p_foot - p_ctr|^2)``]: p_ctr is the tread centre: along each world axis (boxes are
  axis-aligned) the midpoint between the nearest terrain edges (height jump > ``edge_height_m``) on either
  side of the foot, an edge not found within the search range counting at that range; env.py gives the
  squared distance. Summed over feet that are in stance (clock) and in contact.
- foot_clearance (not in the paper; the walking recipes' terrain phase): ``sum_i min(|v_xy,i| / v_ref, 1) *
  (max(h_c - h_i, 0) / h_c)^2`` with ``h_i`` the sole height above the terrain under it, ``h_c =
  clearance_height_m``, ``v_ref = clearance_speed_m_s``: a foot that moves horizontally lower than ``h_c``
  is punished (up to 1 per foot), a planted foot (no horizontal speed) or one lifted higher is not; zero for
  stand commands. mjlab v1's G1 recipe shapes clearance with such a penalty (foot_clearance -2.0, target
  0.1 m; ../shared/anchors/walking-recipes.md); ours is one-sided, so lifting higher over a riser is free.
- feet_stair_flat [``exp(-4 r_D)``]: ``r_D`` = unevenness under the sole = sum over a 3 x 3 grid of sole
  points of the depth below the highest of them, each clipped at 0.2 m (a sole hanging over a stair edge or
  a gap scores low). Summed over feet in stance and in contact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import flax.struct
import jax.numpy as jnp
import numpy as np

from gaphl.sim.robot import constants as rc

if TYPE_CHECKING:
    from gaphl.sim.env import EnvConfig


@flax.struct.dataclass
class RewardInputs:
    """Everything the terms read, for one env at one control step (shapes without the env axis)."""

    command: jnp.ndarray  # (3,) vx, vy (m/s, yaw frame), yaw rate (rad/s)
    base_lin_vel_yaw: jnp.ndarray  # (3,) base linear velocity in the yaw-aligned frame, m/s
    base_ang_vel: jnp.ndarray  # (3,) base angular velocity in the base frame, rad/s
    base_yaw_rate: jnp.ndarray  # () world-z angular velocity, rad/s
    yaw_error_mean_rad_s: jnp.ndarray  # () EMA of w_cmd - w_z, about a gait cycle (yaw_error_filter_s)
    base_lin_acc: jnp.ndarray  # (3,) world base linear acceleration, m/s^2
    projected_gravity: jnp.ndarray  # (3,) gravity direction in the base frame (unit)
    base_height_over_feet_m: jnp.ndarray  # () base z - mean z of the feet in contact (both if none)
    joint_pos: jnp.ndarray  # (31,) rad, canonical order
    joint_vel: jnp.ndarray  # (31,) rad/s
    joint_acc: jnp.ndarray  # (31,) rad/s^2
    torque: jnp.ndarray  # (31,) applied (clipped) torque, N m
    torque_desired: jnp.ndarray  # (31,) PD torque before clipping, N m
    prev_torque: jnp.ndarray  # (31,) applied torque at the previous control step
    action: jnp.ndarray  # (32,) a_t (policy space)
    prev_action: jnp.ndarray  # (32,) a_{t-1}
    prev_prev_action: jnp.ndarray  # (32,) a_{t-2}
    gait_violation_hz: jnp.ndarray  # () n_lim of the gait frequency
    stance: jnp.ndarray  # (2,) C_i in {0, 1}, [left, right]
    foot_contact: jnp.ndarray  # (2,) 1.0 if the foot touches terrain
    foot_force: jnp.ndarray  # (2, 3) world contact force on each foot, N
    foot_vel: jnp.ndarray  # (2, 3) world linear velocity of each foot, m/s
    foot_ang_vel: jnp.ndarray  # (2, 3) angular velocity of each foot, rad/s
    foot_air_time_s: jnp.ndarray  # (2,) time since the foot left the ground (0 in contact)
    foot_contact_time_s: jnp.ndarray  # (2,) time since the foot touched down (0 in the air)
    undesired_contact_count: jnp.ndarray  # () bodies other than feet touching terrain
    hold_dist_sq_m2: jnp.ndarray  # (2,) squared distance foot -> tread centre
    sole_unevenness_m: jnp.ndarray  # (2,) r_D per foot
    foot_near_edge: jnp.ndarray  # (2,) 1.0 if a terrain edge lies within the hold search range of the foot
    foot_height_m: jnp.ndarray  # (2,) sole height above the terrain under it, m
    gait_phase: jnp.ndarray  # () global gait phase phi in [0, 1) (left leg phi, right leg phi + 0.5)


@dataclass(frozen=True)
class RewardParams:
    """Robot-dependent constants the terms need (arrays in canonical joint order)."""

    default_pose_rad: np.ndarray  # (31,)
    joint_pos_soft_lower_rad: np.ndarray  # (31,)
    joint_pos_soft_upper_rad: np.ndarray  # (31,)
    joint_vel_soft_limit_rad_s: np.ndarray  # (31,)
    base_height_target_m: float
    arm_swing_gain: float = 1.0
    standing_speed_threshold: float = 0.1
    feet_air_time_cap_s: float = 0.5
    stance_fraction: float = 0.5
    """gait.GaitConfig.stance_fraction: a leg is in swing while its phase is >= this."""
    swing_height_m: float = 0.08
    """feet_swing_height: peak sole clearance of the clock's swing trajectory (Playground G1: 0.08-0.12 m)."""
    yaw_tracking_sharpness: float = 4.0
    """tracking_ang_vel: k of exp(-k (w_cmd - w_z)^2), s^2/rad^2 (the paper: 4)."""
    swing_height_sigma_m: float = 0.05
    """feet_swing_height: tolerance of the swing-height tracking, exp(-sum err^2 / sigma^2)."""
    clearance_height_m: float = 0.10
    """foot_clearance: a horizontally moving sole lower than this above the terrain under it is punished."""
    clearance_speed_m_s: float = 0.3
    """foot_clearance: horizontal foot speed at which the penalty is in full (linear below)."""
    foothold_needs_edge: bool = False
    """feet_hold / feet_stair_flat pay only feet with a terrain edge within the hold search range (on flat
    ground they would pay a motionless robot in full: results/train/walk.md)."""
    gait_rewards_need_progress: bool = False
    """The positive gait-shaping terms (:data:`PROGRESS_GATED_TERMS`) are multiplied by
    :func:`forward_progress`, so a robot that steps in place under a walking command earns none of them
    (walk_flat's clock term paid a marching robot in full: results/train/walk.md)."""
    # index groups
    waist_ids: tuple[int, ...] = (12, 13, 14, 15, 16)
    arm_ids: tuple[int, ...] = tuple(range(17, 31))
    hip_ids: tuple[int, ...] = (1, 2, 7, 8)
    # arm-swing coupling: (shoulder pitch index, opposite hip pitch index)
    arm_swing_pairs: tuple[tuple[int, int], ...] = ((17, 6), (24, 0))


Term = Callable[[RewardInputs, RewardParams], jnp.ndarray]


def _sq(x: jnp.ndarray) -> jnp.ndarray:
    return jnp.sum(jnp.square(x), axis=-1)


# ------------------------------------------------------------------ task
def tracking_lin_vel(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """exp(-4 |v_cmd_xy - v_xy|^2), yaw frame."""
    return jnp.exp(-4.0 * _sq(x.command[:2] - x.base_lin_vel_yaw[:2]))


def tracking_ang_vel_mean(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """exp(-16 mean_err^2), the yaw-rate error averaged over about a gait cycle (``yaw_error_mean_rad_s``):
    a steady turn under the command, which the per-step term barely sees through the gait's yaw oscillation
    (scripts/yaw_probe.py), costs 9 % of it at 0.078 rad/s (4.4 deg/s)."""
    return jnp.exp(-16.0 * jnp.square(x.yaw_error_mean_rad_s))


def tracking_ang_vel(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """exp(-k (w_cmd - w_z)^2), world yaw rate; k = ``p.yaw_tracking_sharpness`` (the paper's 4)."""
    return jnp.exp(-p.yaw_tracking_sharpness * jnp.square(x.command[2] - x.base_yaw_rate))


def base_height(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """exp(-200 (h_tgt - h)^2), h = base height over the (contact) feet."""
    return jnp.exp(-200.0 * jnp.square(p.base_height_target_m - x.base_height_over_feet_m))


# ------------------------------------------------------------------ gait
def contact_swing_track(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """-sum (1-C)(1 - exp(-|F|^2/50)) - sum C (1 - exp(-|v_xy|^2/5)); see module docstring."""
    swing_force = (1.0 - x.stance) * (1.0 - jnp.exp(-_sq(x.foot_force) / 50.0))
    stance_vel = x.stance * (1.0 - jnp.exp(-_sq(x.foot_vel[:, :2]) / 5.0))
    return -jnp.sum(swing_force) - jnp.sum(stance_vel)


def _arm_targets(x: RewardInputs, p: RewardParams) -> tuple[jnp.ndarray, jnp.ndarray]:
    q_def = jnp.asarray(p.default_pose_rad, dtype=x.joint_pos.dtype)
    q_tgt = q_def
    v_tgt = jnp.zeros_like(x.joint_vel)
    for shoulder, hip in p.arm_swing_pairs:
        q_tgt = q_tgt.at[shoulder].add(p.arm_swing_gain * (x.joint_pos[hip] - q_def[hip]))
        v_tgt = v_tgt.at[shoulder].set(p.arm_swing_gain * x.joint_vel[hip])
    ids = np.asarray(p.arm_ids)
    return q_tgt[ids], v_tgt[ids]


def natural_swing_arm(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """exp(-|q_arm - q_tgt|^2/0.02) + exp(-|v_arm - v_tgt|^2/0.1); contralateral hip-coupled targets."""
    ids = np.asarray(p.arm_ids)
    q_tgt, v_tgt = _arm_targets(x, p)
    value = jnp.exp(-_sq(x.joint_pos[ids] - q_tgt) / 0.02) + jnp.exp(-_sq(x.joint_vel[ids] - v_tgt) / 0.1)
    return value * _progress_gate(x, p)


# ------------------------------------------------------------------ regularization
def action_smoothness(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """|a_t - 2 a_{t-1} + a_{t-2}|^2 over all 32 entries (joint targets and frequency)."""
    return _sq(x.action - 2.0 * x.prev_action + x.prev_prev_action)


def gait_action_limit(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """n_lim: Hz outside [0.7, 1.3] before clipping."""
    return x.gait_violation_hz


def joint_acc_l2(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """|qdd|^2."""
    return _sq(x.joint_acc)


def joint_vel_l2(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """|qd|^2."""
    return _sq(x.joint_vel)


def joint_torque_l2(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """|tau|^2."""
    return _sq(x.torque)


def torque_rate(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """|tau_t - tau_{t-1}|^2 (control-step difference)."""
    return _sq(x.torque - x.prev_torque)


def joint_power(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """|tau|^T |qd|."""
    return jnp.sum(jnp.abs(x.torque) * jnp.abs(x.joint_vel))


def joint_pos_limits(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """rad outside the soft position range, summed."""
    lo = jnp.asarray(p.joint_pos_soft_lower_rad, dtype=x.joint_pos.dtype)
    hi = jnp.asarray(p.joint_pos_soft_upper_rad, dtype=x.joint_pos.dtype)
    return jnp.sum(jnp.clip(lo - x.joint_pos, 0.0) + jnp.clip(x.joint_pos - hi, 0.0))


def joint_vel_limits(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """rad/s above the soft velocity limit, each joint clipped at 1, summed."""
    lim = jnp.asarray(p.joint_vel_soft_limit_rad_s, dtype=x.joint_vel.dtype)
    return jnp.sum(jnp.clip(jnp.abs(x.joint_vel) - lim, 0.0, 1.0))


def joint_torque_limits(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """N m clipped away by the torque limits, summed."""
    return jnp.sum(jnp.abs(x.torque_desired - x.torque))


def _deviation(x: RewardInputs, p: RewardParams, ids: tuple[int, ...]) -> jnp.ndarray:
    i = np.asarray(ids)
    return _sq(x.joint_pos[i] - jnp.asarray(p.default_pose_rad, dtype=x.joint_pos.dtype)[i])


def joint_deviation_waist(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """sum (q - q_def)^2 over waist (3) + head (2) joints."""
    return _deviation(x, p, p.waist_ids)


def joint_deviation_arm(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """sum (q - q_def)^2 over the 14 arm joints."""
    return _deviation(x, p, p.arm_ids)


def joint_deviation_hip(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """sum (q - q_def)^2 over hip roll and hip yaw of both legs."""
    return _deviation(x, p, p.hip_ids)


# ------------------------------------------------------------------ base
def lin_acc_l2(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """|v_dot|^2 of the base (world frame)."""
    return _sq(x.base_lin_acc)


def ang_vel_xy_l2(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """|w_xy|^2 (base frame)."""
    return _sq(x.base_ang_vel[:2])


def projected_gravity_l2(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """g_x^2 + g_y^2 (base frame)."""
    return _sq(x.projected_gravity[:2])


# ------------------------------------------------------------------ contacts and feet
def undesired_contacts(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """n_coll: non-foot bodies touching terrain."""
    return x.undesired_contact_count


def feet_stumble(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """Feet with |F_horizontal| > 2 |F_vertical|."""
    f_hor = jnp.linalg.norm(x.foot_force[:, :2], axis=-1)
    return jnp.sum((f_hor > 2.0 * jnp.abs(x.foot_force[:, 2])).astype(jnp.float32))


def feet_slide(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """sum over feet in contact of |v_foot| + 0.25 |w_foot|."""
    speed = jnp.linalg.norm(x.foot_vel, axis=-1) + 0.25 * jnp.linalg.norm(x.foot_ang_vel, axis=-1)
    return jnp.sum(x.foot_contact * speed)


def feet_air_time(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """IsaacLab biped air time: single stance -> min over feet of (air or contact) time,
    capped; 0 if standing."""
    in_contact = x.foot_contact > 0.5
    in_mode_time = jnp.where(in_contact, x.foot_contact_time_s, x.foot_air_time_s)
    single_stance = jnp.sum(in_contact.astype(jnp.int32)) == 1
    value = jnp.where(single_stance, jnp.min(in_mode_time), 0.0)
    value = jnp.minimum(value, p.feet_air_time_cap_s)
    moving = jnp.linalg.norm(x.command[:2]) > p.standing_speed_threshold
    return jnp.where(moving, value, 0.0) * _progress_gate(x, p)


def _foothold_gate(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    return x.foot_near_edge if p.foothold_needs_edge else jnp.ones_like(x.foot_contact)


def feet_hold(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """sum over stance feet in contact of exp(-100 |p_foot - p_ctr|^2) (only feet near an edge when
    ``foothold_needs_edge``)."""
    return jnp.sum(_foothold_gate(x, p) * x.stance * x.foot_contact * jnp.exp(-100.0 * x.hold_dist_sq_m2))


def feet_stair_flat(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """sum over stance feet in contact of exp(-4 r_D) (only feet near an edge when
    ``foothold_needs_edge``)."""
    return jnp.sum(_foothold_gate(x, p) * x.stance * x.foot_contact * jnp.exp(-4.0 * x.sole_unevenness_m))


# ------------------------------------------------------------------ walking recipe (not in the paper's table)
def forward_progress(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """clip(v_along / |v_cmd|, 0, 1): the share of the commanded planar speed the base makes along the command
    direction (yaw frame); 1 for stand commands (|v_cmd_xy| <= the standing threshold), where nothing is
    asked to move. Marching in place scores 0, walking at the command 1."""
    cmd = x.command[:2]
    speed = jnp.linalg.norm(cmd)
    share = jnp.dot(x.base_lin_vel_yaw[:2], cmd) / jnp.maximum(speed, 1e-6) ** 2  # (v . c / |c|) / |c|
    return jnp.where(speed > p.standing_speed_threshold, jnp.clip(share, 0.0, 1.0), 1.0)


def _progress_gate(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    return forward_progress(x, p) if p.gait_rewards_need_progress else jnp.float32(1.0)


def low_speed(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """humanoid-gym's ``_reward_low_speed`` (humanoid/envs/custom/humanoid_env.py @ae46e20), forward axis:
    -1 if |v_x| < 0.5 |c_x|, +1.2 if 0.5 |c_x| <= |v_x| <= 1.2 |c_x|, 0 if faster, -2 if v_x and c_x
    differ in sign; 0 when |c_x| <= 0.1 m/s. v_x in the yaw frame."""
    vx, cx = x.base_lin_vel_yaw[0], x.command[0]
    too_slow = jnp.abs(vx) < 0.5 * jnp.abs(cx)
    desired = (jnp.abs(vx) >= 0.5 * jnp.abs(cx)) & (jnp.abs(vx) <= 1.2 * jnp.abs(cx))
    value = jnp.where(too_slow, -1.0, jnp.where(desired, 1.2, 0.0))
    value = jnp.where(jnp.sign(vx) != jnp.sign(cx), -2.0, value)
    return jnp.where(jnp.abs(cx) > 0.1, value, 0.0)


def swing_height_target_m(gait_phase: jnp.ndarray, standing: jnp.ndarray, p: RewardParams) -> jnp.ndarray:
    """(2,) clock-driven sole-height targets of [left, right]: ``h * sin(pi s)`` over a leg's swing (s in [0,
    1) from lift-off to touch-down), 0 in stance and for stand commands."""
    phases = jnp.stack([gait_phase, jnp.mod(gait_phase + 0.5, 1.0)])
    s = (phases - p.stance_fraction) / (1.0 - p.stance_fraction)
    target = jnp.where(s >= 0.0, p.swing_height_m * jnp.sin(jnp.pi * jnp.clip(s, 0.0, 1.0)), 0.0)
    return jnp.where(standing, 0.0, target)


def feet_swing_height(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """exp(-sum_i (h_i - h_tgt,i)^2 / sigma^2): sole heights follow the gait clock's swing trajectory
    (MuJoCo Playground's G1 ``feet_phase``); for stand commands the target is both feet down."""
    standing = jnp.linalg.norm(x.command[:2]) <= p.standing_speed_threshold
    err = x.foot_height_m - swing_height_target_m(x.gait_phase, standing, p)
    return jnp.exp(-jnp.sum(jnp.square(err)) / p.swing_height_sigma_m ** 2) * _progress_gate(x, p)


def foot_clearance(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """sum_i min(|v_xy,i| / v_ref, 1) * (max(h_c - h_i, 0) / h_c)^2, 0 for stand commands: a foot carried
    forward lower than ``clearance_height_m`` above the terrain under it (a shuffle that stubs a riser)."""
    moving = jnp.minimum(jnp.linalg.norm(x.foot_vel[:, :2], axis=-1) / p.clearance_speed_m_s, 1.0)
    low = jnp.square(jnp.maximum(p.clearance_height_m - x.foot_height_m, 0.0) / p.clearance_height_m)
    standing = jnp.linalg.norm(x.command[:2]) <= p.standing_speed_threshold
    return jnp.where(standing, 0.0, jnp.sum(moving * low))


def alive(x: RewardInputs, p: RewardParams) -> jnp.ndarray:
    """1 per step alive (legged_gym / Playground ``alive``)."""
    return jnp.ones_like(x.base_yaw_rate)


# name -> (raw term, default scale = the paper's weight with the sign that makes the term do what it says)
REWARD_TERMS: dict[str, tuple[Term, float]] = {
    "tracking_lin_vel": (tracking_lin_vel, 1.0),
    "tracking_ang_vel": (tracking_ang_vel, 0.5),
    "base_height": (base_height, 0.4),
    "contact_swing_track": (contact_swing_track, 0.5),
    "natural_swing_arm": (natural_swing_arm, 0.05),
    "action_smoothness": (action_smoothness, -2.5e-3),
    "gait_action_limit": (gait_action_limit, -0.25),
    "joint_acc_l2": (joint_acc_l2, -5e-7),
    "joint_vel_l2": (joint_vel_l2, -1e-3),
    "joint_torque_l2": (joint_torque_l2, -4e-7),
    "torque_rate": (torque_rate, -1.5e-7),
    "joint_power": (joint_power, -2.5e-7),
    "joint_pos_limits": (joint_pos_limits, -0.2),
    "joint_vel_limits": (joint_vel_limits, -0.025),
    "joint_torque_limits": (joint_torque_limits, -0.01),
    "joint_deviation_waist": (joint_deviation_waist, -0.3),
    "joint_deviation_arm": (joint_deviation_arm, -0.01),
    "joint_deviation_hip": (joint_deviation_hip, -0.5),
    "lin_acc_l2": (lin_acc_l2, -2e-3),
    "ang_vel_xy_l2": (ang_vel_xy_l2, -0.15),
    "projected_gravity_l2": (projected_gravity_l2, -0.15),
    "undesired_contacts": (undesired_contacts, -1.5),
    "feet_stumble": (feet_stumble, -1.5),
    "feet_slide": (feet_slide, -0.05),
    "feet_air_time": (feet_air_time, 0.03),
    "feet_hold": (feet_hold, 0.5),
    "feet_stair_flat": (feet_stair_flat, 0.25),
    # not in the paper's table (scale 0 in the paper preset; gaphl.rl.recipes sets them)
    "feet_swing_height": (feet_swing_height, 0.0),
    "alive": (alive, 0.0),
    "low_speed": (low_speed, 0.0),
    "foot_clearance": (foot_clearance, 0.0),
    "tracking_ang_vel_mean": (tracking_ang_vel_mean, 0.0),
}

EXTRA_TERMS: tuple[str, ...] = ("feet_swing_height", "alive", "low_speed", "foot_clearance",
                                 "tracking_ang_vel_mean")
"""Terms beyond the paper's table (scale 0 in the paper preset; the walking recipes set them)."""

PAPER_TERMS: tuple[str, ...] = tuple(n for n in REWARD_TERMS if n not in EXTRA_TERMS)
"""The 27 terms of the paper's reward table."""

PROGRESS_GATED_TERMS = ("feet_air_time", "feet_swing_height", "natural_swing_arm")
"""Positive gait-shaping terms scaled by :func:`forward_progress` when ``gait_rewards_need_progress``
(contact_swing_track is not: its value is <= 0, and gating a penalty would pay standing still)."""

CLOCK_TERMS = ("contact_swing_track", "natural_swing_arm", "feet_swing_height")
"""Terms that need the gait clock; zeroed when ``gait_clock_enabled`` is False (STS w/o gait)."""


def penalty_curriculum_scale(iteration, start: float, ramp_iterations: int) -> jnp.ndarray:
    """Factor on every negative-scale term at PPO ``iteration``: ``start`` at 0, rising linearly to 1 at
    ``ramp_iterations`` (<= 0: always 1). Works on Python ints and traced int32.

    Why: with the paper's penalty weights and the initial action noise (std 1 x 0.25 rad per 20 ms), a fresh
    humanoid pays ~18 reward/s in penalties (joint acceleration, base angular velocity, joint velocity, action
    rate) against < 1/s of tracking reward, so the clipped per-step reward is 0 almost everywhere and PPO sees
    only the termination penalty (results/train/gpu_sts.md). Starting the penalties at 0.1 x lets the
    tracking terms dominate until the policy is smooth enough to pay them in full (legged_gym-style humanoid
    setups schedule penalties the same way).
    """
    if ramp_iterations <= 0:
        return jnp.float32(1.0)
    frac = jnp.clip(jnp.asarray(iteration, jnp.float32) / ramp_iterations, 0.0, 1.0)
    return jnp.float32(start) + (1.0 - jnp.float32(start)) * frac


def default_scales() -> dict[str, float]:
    """name -> the paper's weight."""
    return {name: scale for name, (_, scale) in REWARD_TERMS.items()}


class RewardTotal(NamedTuple):
    """What :func:`compute_rewards` returns (all per env, shape ())."""

    total: jnp.ndarray
    """Sum of the contributions (before the env's clip and termination penalty)."""
    contributions: dict[str, jnp.ndarray]
    """name -> ``scale * raw * dt_factor`` (times ``penalty_scale`` for negative scales),
    REWARD_TERMS order."""
    raw: dict[str, jnp.ndarray]
    """name -> the term's raw value."""


def compute_rewards(
    x: RewardInputs, p: RewardParams, scales: dict[str, float], *, dt_factor: float = 1.0, penalty_scale=1.0,
) -> RewardTotal:
    """Raw terms, their weighted contributions and the total (see the module docstring for the formula).

    ``scales`` must name exactly the terms of REWARD_TERMS (a ``KeyError`` names the missing and unknown
    ones). ``penalty_scale`` (a float or a traced scalar) multiplies only the terms with a negative scale.
    """
    if set(scales) != set(REWARD_TERMS):
        missing, unknown = set(REWARD_TERMS) - set(scales), set(scales) - set(REWARD_TERMS)
        raise KeyError(f"reward scales: missing {sorted(missing)}, unknown {sorted(unknown)}")
    # float32, not weak-typed (a term built from Python constants, e.g. low_speed, is weak): the step's
    # output state then has its input's types, so a jitted loop over it compiles once
    raw = {name: jnp.asarray(fn(x, p), jnp.float32) for name, (fn, _) in REWARD_TERMS.items()}
    contributions = {name: scales[name] * value * dt_factor * (penalty_scale if scales[name] < 0 else 1.0)
                     for name, value in raw.items()}
    return RewardTotal(sum(contributions.values()), contributions, raw)


# ------------------------------------------------------------------------------------- the env's parameters
def reward_params(cfg: EnvConfig) -> RewardParams:
    """The terms' robot constants under ``cfg``: soft joint limits (``soft_joint_limit_factor`` of the range
    about its middle, of the velocity limit), targets and gates from the config, the joint index groups."""
    lo, hi = rc.JOINT_RANGE_RAD[:, 0], rc.JOINT_RANGE_RAD[:, 1]
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * cfg.soft_joint_limit_factor
    return RewardParams(
        default_pose_rad=np.asarray(rc.DEFAULT_POSE_RAD),
        joint_pos_soft_lower_rad=mid - half, joint_pos_soft_upper_rad=mid + half,
        joint_vel_soft_limit_rad_s=np.asarray(rc.VELOCITY_LIMIT_RAD_S) * cfg.soft_joint_limit_factor,
        base_height_target_m=cfg.base_height_target_m, arm_swing_gain=cfg.arm_swing_gain,
        standing_speed_threshold=cfg.standing_speed_threshold,
        stance_fraction=cfg.gait.stance_fraction, swing_height_m=cfg.swing_height_m,
        yaw_tracking_sharpness=cfg.yaw_tracking_sharpness,
        clearance_height_m=cfg.clearance_height_m, foothold_needs_edge=cfg.foothold_needs_edge,
        gait_rewards_need_progress=cfg.gait_rewards_need_progress,
        waist_ids=rc.WAIST_JOINT_IDS + rc.HEAD_JOINT_IDS, arm_ids=rc.ARM_JOINT_IDS,
        hip_ids=rc.HIP_ROLL_YAW_JOINT_IDS,
        arm_swing_pairs=((rc.JOINT_NAMES.index("left_shoulder_pitch"),
                          rc.JOINT_NAMES.index("right_hip_pitch")),
                         (rc.JOINT_NAMES.index("right_shoulder_pitch"),
                          rc.JOINT_NAMES.index("left_hip_pitch"))),
    )


def reward_scales(cfg: EnvConfig) -> dict[str, float]:
    """name -> scale the env weights the terms with: ``cfg.reward_scales``, the :data:`CLOCK_TERMS` at 0
    without the gait clock (``gait_clock_enabled`` False)."""
    scales = dict(cfg.reward_scales)
    if not cfg.gait_clock_enabled:
        scales.update({k: 0.0 for k in CLOCK_TERMS})
    return scales


# ------------------------------------------------------------------------------------------ the step's reward
def reward_dt_factor(cfg: EnvConfig) -> float:
    """ctrl_dt_s when ``reward_times_dt`` (IsaacLab's convention), else 1: every weighted
    term is multiplied by it."""
    return cfg.ctrl_dt_s if cfg.reward_times_dt else 1.0


def termination_reward(terminated: jnp.ndarray, cfg: EnvConfig) -> jnp.ndarray:
    """The termination penalty (times the dt factor) on a terminating step, else 0."""
    return terminated.astype(jnp.float32) * cfg.termination_penalty * reward_dt_factor(cfg)


def finalize_reward(weighted_sum: jnp.ndarray, terminated: jnp.ndarray, cfg: EnvConfig) -> jnp.ndarray:
    """Per-step reward from the (dt-scaled) weighted sum of the terms: NaN -> 0, clipped at 0 when
    ``only_positive_rewards``, then the termination penalty (times dt) on a terminating step."""
    r = jnp.where(jnp.isfinite(weighted_sum), weighted_sum, 0.0)
    if cfg.only_positive_rewards:
        r = jnp.maximum(r, 0.0)
    return r + termination_reward(terminated, cfg)
