"""The joint PD law, the one definition used by the env, the eval stage, the deploy runtime and sim2sim.

``tau = clip(kp (q_target - q) - kd qd, -torque_limit, torque_limit)``, per joint, in
``robot.constants.JOINT_NAMES`` order (rad, rad/s, N m/rad, N m s/rad, N m). Gains are inputs so the env can
randomize them. numpy in -> numpy out, JAX in -> JAX out (jit-safe); JAX is never imported here, so the
numpy-only deploy runtime can use it.
"""

from __future__ import annotations

from gaphl.core.rotations import array_module


def pd_demanded_torque(q, qd, q_target, kp, kd):
    """The PD law before the torque limit: ``kp (q_target - q) - kd qd`` (broadcasts)."""
    return kp * (q_target - q) - kd * qd


def pd_torque(q, qd, q_target, kp, kd, torque_limit):
    """The applied torque: :func:`pd_demanded_torque` clipped to ``+-torque_limit`` (broadcasts)."""
    xp = array_module(q, qd, q_target, kp, kd, torque_limit)
    return xp.clip(pd_demanded_torque(q, qd, q_target, kp, kd), -torque_limit, torque_limit)
