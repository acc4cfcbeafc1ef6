"""What the env reads off the stepped physics, one env at a time (pure JAX): :func:`measure`.

Everything after the physics seam reads these quantities (terminations, rewards, observations, metrics), so
they are computed once, from the backend-neutral fields of the stepped ``mjx.Data`` (``qpos``, ``qvel``,
``qacc``, site and geom poses, ``cvel``, ``subtree_com``, ``cfrc_ext``: ``gaphl.sim.native.DATA_FIELDS``),
whichever backend stepped it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gaphl.core.rotations import quat_rotate_inv, quat_yaw, world_yaw_rate, yaw_rotate_inv
from gaphl.sim import commands, contacts, gait, physics, scene, terminations
from gaphl.sim import rewards as R
from gaphl.sim import terrain as T
from gaphl.sim.model_ids import ModelIds
from gaphl.sim.robot import constants as rc

NUM_LOCAL_BOXES = 40
"""Boxes nearest to the base (xy footprint distance) that the height map and the foot queries read. Every tile
has at most 37 boxes within LOCAL_REACH_M of any point (rough at level 9; tests/test_terrain.py), so they see
every box they can touch: the height map's cells lie within 0.72 m of the base, a foot's queries within its
0.3 m hold search. (64 before: the height map's 425 cells x K boxes are most of the env's per-step flops.)"""
LOCAL_REACH_M = 1.3
"""How far from the base the local boxes are complete: the height map's half-diagonal (0.72 m) plus a foot's
horizontal reach from the base with its hold search."""


class Measured(NamedTuple):
    """What :func:`measure` reads off the stepped physics (one env)."""

    base_pos: jax.Array  # (3,) world, m
    quat: jax.Array  # (4,) base orientation, wxyz
    yaw: jax.Array  # () heading, rad
    local: T.Terrain  # the NUM_LOCAL_BOXES boxes nearest the base
    lin_vel_world: jax.Array  # (3,) base linear velocity, world, m/s
    gravity: jax.Array  # (3,) gravity direction in the base frame
    base_height: jax.Array  # () base height above the terrain under it, m
    foot_force: jax.Array  # (2, 3) world contact force on each foot, N
    foot_height: jax.Array  # (2,) sole height above the terrain under it, m
    contact: jax.Array  # (2,) 1.0 where the foot's vertical force exceeds contact_force_threshold_n
    prev_air_time_s: jax.Array  # (2,) air time before this step
    air_time_s: jax.Array  # (2,)
    contact_time_s: jax.Array  # (2,)
    joint_acc: jax.Array  # (31,) rad/s^2
    torque: jax.Array  # (31,) applied torque of the last physics step, N m
    body_clearance_m: jax.Array  # (10,) model_ids.BODY_CONTACT_GEOMS bounding-sphere clearance, m
    leg_contact_count: jax.Array  # () model_ids.UNDESIRED_CONTACT_GEOMS touching the terrain
    joint_stop_overshoot_rad: jax.Array  # () the largest distance of a joint past its hard stop (0 inside)
    torque_saturation_steps: jax.Array  # () int32 steps in a row (this one too) with some joint saturated
    finite: jax.Array  # () bool, qpos and qvel finite
    reward_inputs: R.RewardInputs


def local_terrain(terrain: T.Terrain, xy: jnp.ndarray) -> T.Terrain:
    """The ``NUM_LOCAL_BOXES`` boxes of ``terrain`` nearest to ``xy`` (2,): what the height map and the
    foot queries read."""
    return T.Terrain(*scene.select_slots(terrain, xy, NUM_LOCAL_BOXES))



def yaw_error_mean(previous, error, dt_s: float, time_constant_s: float):
    """One step of the yaw-rate error's EMA: ``previous + dt / tau (error - previous)`` (dt / tau at most 1;
    a time constant <= 0 gives the error itself), rad/s."""
    alpha = 1.0 if time_constant_s <= 0 else min(1.0, dt_s / time_constant_s)
    return previous + alpha * (error - previous)


def measure(data, info: dict, act, torque, torque_desired, ids: ModelIds, cfg, sole_offsets) -> Measured:
    """One env's :class:`Measured` from the stepped physics ``data``, its ``info`` before the step, the
    action ``act`` (``GaphlEnv._apply_action``'s) and the last physics step's torques; ``cfg`` is the
    ``EnvConfig``."""
    qpos, qvel = data.qpos, data.qvel
    base_pos, quat = qpos[0:3], qpos[3:7]
    yaw = quat_yaw(quat)
    local = local_terrain(T.Terrain(info["box_pos"], info["box_half_size"]), base_pos[:2])
    foot_pos, foot_vel, foot_ang_vel, foot_yaw = contacts.feet_kinematics(
        data, ids.foot_sites, ids.foot_bodies, ids.base_body)
    foot_force, n_undesired = contacts.contact_forces(physics.data_field(data, "cfrc_ext"),
                                                     ids.foot_bodies, ids.undesired_bodies)
    foot_height = contacts.foot_height(local, foot_pos)
    contact = (foot_force[:, 2] > cfg.contact_force_threshold_n).astype(jnp.float32)
    air = jnp.where(contact > 0, 0.0, info["foot_air_time_s"] + cfg.ctrl_dt_s)
    contact_time = jnp.where(contact > 0, info["foot_contact_time_s"] + cfg.ctrl_dt_s, 0.0)
    base_height = base_pos[2] - T.terrain_height_at(local, base_pos[:2])
    feet_z = foot_pos[:, 2]
    n_contact = jnp.sum(contact)
    mean_feet_z = jnp.where(n_contact > 0, jnp.sum(contact * feet_z) / jnp.maximum(n_contact, 1.0),
                            jnp.mean(feet_z))
    gravity = quat_rotate_inv(quat, jnp.array([0.0, 0.0, -1.0]))
    lin_vel_world = qvel[0:3]
    standing = commands.is_standing(info["command"], cfg.standing_speed_threshold)
    stance = gait.stance_mask(act.gait_phase, standing, cfg.gait)
    joint_acc = data.qacc[ids.joint_dof_adr]
    hold_dist_sq, near_edge = contacts.hold_dist_sq(local, foot_pos[:, :2], cfg.hold_search_m,
                                                    cfg.hold_search_points,
                                                   cfg.edge_height_m)
    geom_pos = data.geom_xpos[ids.body_contact_geoms]
    body_clearance = (geom_pos[:, 2] - T.terrain_height_at(local, geom_pos[:, :2])
                      - jnp.asarray(ids.body_contact_rbound_m))
    yaw_rate = world_yaw_rate(quat, qvel[3:6])
    x = R.RewardInputs(
        command=info["command"], base_lin_vel_yaw=yaw_rotate_inv(yaw, lin_vel_world),
        base_ang_vel=qvel[3:6], base_yaw_rate=yaw_rate,
        yaw_error_mean_rad_s=yaw_error_mean(info["yaw_error_mean_rad_s"], info["command"][2] - yaw_rate,
                                            cfg.ctrl_dt_s, cfg.yaw_error_filter_s),
        base_lin_acc=(lin_vel_world - info["prev_base_lin_vel"]) / cfg.ctrl_dt_s,
        projected_gravity=gravity, base_height_over_feet_m=base_pos[2] - mean_feet_z,
        joint_pos=qpos[ids.joint_qpos_adr], joint_vel=qvel[ids.joint_dof_adr], joint_acc=joint_acc,
        torque=torque, torque_desired=torque_desired, prev_torque=info["prev_torque"], action=act.action,
        prev_action=info["prev_action"], prev_prev_action=info["prev_prev_action"],
        gait_violation_hz=act.gait_violation_hz, stance=stance, foot_contact=contact,
        foot_force=foot_force,
        foot_vel=foot_vel, foot_ang_vel=foot_ang_vel, foot_air_time_s=air,
        foot_contact_time_s=contact_time,
        undesired_contact_count=n_undesired, hold_dist_sq_m2=hold_dist_sq,
        sole_unevenness_m=contacts.sole_unevenness(local, foot_pos[:, :2], foot_yaw, sole_offsets),
        foot_near_edge=near_edge, foot_height_m=foot_height, gait_phase=act.gait_phase,
    )
    return Measured(
        base_pos=base_pos, quat=quat, yaw=yaw, local=local, lin_vel_world=lin_vel_world, gravity=gravity,
        base_height=base_height, foot_force=foot_force, foot_height=foot_height, contact=contact,
        prev_air_time_s=info["foot_air_time_s"], air_time_s=air, contact_time_s=contact_time,
        joint_acc=joint_acc, torque=torque, body_clearance_m=body_clearance,
        leg_contact_count=n_undesired,
        torque_saturation_steps=terminations.torque_saturation_run(info["torque_saturation_steps"],
                                                                  torque_desired, torque),
        joint_stop_overshoot_rad=jnp.max(terminations.joint_stop_overshoot(
            x.joint_pos, jnp.asarray(rc.JOINT_RANGE_RAD, x.joint_pos.dtype))),
        finite=jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel)), reward_inputs=x)


__all__ = ["LOCAL_REACH_M", "Measured", "NUM_LOCAL_BOXES", "local_terrain", "measure", "yaw_error_mean"]
