"""When a robot has fallen or passed a joint's hard stop: the thresholds and the predicates, shared by the
env's termination (``gaphl.sim.env``), the success criterion (``gaphl.evaluation.protocol``) and the
native-MuJoCo control loop (``gaphl.deploy.native_loop``: sim-to-sim and the play viewer).

numpy in -> numpy out, JAX in -> JAX out (jit-safe); JAX is never imported here
(``core.rotations.array_module``), so the numpy-only deploy side can use it.
"""

from __future__ import annotations

import math

from gaphl.core.rotations import array_module

FALL_MIN_BASE_HEIGHT_M = 0.45
"""Fallen when the base is lower than this above the terrain under it (standing: about 0.84 m,
robot.constants.STANDING_BASE_HEIGHT_M)."""

FALL_MAX_TILT_RAD = 1.0
"""Fallen when the base z axis is tilted more than this from world up (57 deg)."""


def fallen(base_height_above_terrain_m, projected_gravity, min_base_height_m=FALL_MIN_BASE_HEIGHT_M,
           max_tilt_rad=FALL_MAX_TILT_RAD):
    """True where the robot has fallen: the base is lower than ``min_base_height_m`` above the terrain under
    it, or its z axis is tilted more than ``max_tilt_rad`` from world up.

    ``base_height_above_terrain_m`` [...] (m; ``inf`` where nothing is under the base), ``projected_gravity``
    [..., 3] the unit world gravity direction in the base frame (``rotations.projected_gravity``). The tilt
    test is ``cos(tilt) = -g_z < cos(max_tilt_rad)``, no arccos. Returns a bool array [...]; a NaN input
    reads as not fallen (the callers test finiteness themselves).
    """
    xp = array_module(base_height_above_terrain_m, projected_gravity)
    too_low = base_height_above_terrain_m < min_base_height_m
    tilted = projected_gravity[..., 2] > -xp.cos(max_tilt_rad)
    return too_low | tilted


JOINT_STOP_MARGIN_RAD = 0.05
"""A joint more than this past its hard stop (its MJCF range; the joint limit is a soft constraint, so a
loaded joint can go past it) has violated the safety constraint: stage 04's joint-limit failure, and with
``EnvConfig.terminate_past_joint_stop`` the env's termination."""


def joint_stop_overshoot(joint_pos_rad, joint_range_rad):
    """[..., J] rad past the nearer hard stop (0 inside the range): ``joint_pos_rad`` [..., J] against
    ``joint_range_rad`` [J, 2] (lower, upper)."""
    xp = array_module(joint_pos_rad, joint_range_rad)
    lo, hi = joint_range_rad[..., 0], joint_range_rad[..., 1]
    return xp.maximum(xp.maximum(lo - joint_pos_rad, joint_pos_rad - hi), 0.0)


TORQUE_SATURATION_MAX_S = 0.5
"""Some joint's PD law demanding more than its torque limit for longer than this, in a row, has violated the
safety constraint: stage 04's torque-limit failure (brief saturation is normal), and with
``EnvConfig.terminate_torque_saturation`` the env's termination."""


def saturation_run(previous_steps, saturated):
    """The run of consecutive saturated control steps after this one: ``previous_steps`` + 1 where
    ``saturated`` [...] (bool), else 0 (the env's counter and stage 04's judge both step it)."""
    xp = array_module(saturated)
    return xp.where(saturated, previous_steps + 1, 0)


def torque_saturation_run(previous_steps, demanded_torque_nm, applied_torque_nm):
    """:func:`saturation_run` of "some joint saturated": a joint's demanded torque [..., J] exceeds its
    applied (clipped) one in magnitude."""
    xp = array_module(demanded_torque_nm, applied_torque_nm)
    return saturation_run(previous_steps, xp.any(xp.abs(demanded_torque_nm) > xp.abs(applied_torque_nm),
                                                 axis=-1))


def torque_saturation_max_steps(ctrl_dt_s: float, max_s: float = TORQUE_SATURATION_MAX_S) -> int:
    """Control steps a saturation run may last (a run longer than this violates): floor(max_s / dt)."""
    return int(math.floor(max_s / ctrl_dt_s + 1e-9))
