"""The joint PD law the env evaluates every physics step (gains are inputs so they can be randomized)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def pd_torque(q, qd, q_target, kp, kd, torque_limit):
    """Torque-limited PD: ``clip(kp * (q_target - q) - kd * qd, -torque_limit, torque_limit)``.

    All arguments broadcast; typically (31,) or (num_envs, 31) in JOINT_NAMES order (rad, rad/s, Nm/rad,
    Nm s/rad, Nm). Pure; returns a numpy array for numpy inputs and a jax array otherwise (jit-safe).
    """
    xp = np if all(isinstance(x, (np.ndarray, float, int)) for x in (q, qd, q_target, kp, kd, torque_limit)) else jnp
    torque = kp * (q_target - q) - kd * qd
    return xp.clip(torque, -torque_limit, torque_limit)
