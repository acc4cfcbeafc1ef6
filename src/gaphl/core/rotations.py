"""Quaternion and rotation helpers, the one place for them. MuJoCo's (w, x, y, z) order throughout.

Every function takes numpy or JAX arrays and answers in the same kind (picked from the inputs, so the
numpy-only deploy runtime can use them without importing JAX). Frames: "world" is MuJoCo's world frame,
"body" the frame of the quaternion (the base); "yaw frame" the world frame turned by the base's heading.
"""

from __future__ import annotations

import sys

import numpy as np

GRAVITY_DIRECTION = (0.0, 0.0, -1.0)
"""World gravity direction (unit), the vector ``projected_gravity`` rotates into the body frame."""


def array_module(*arrays):
    """``jax.numpy`` if any input is a JAX array or tracer, else ``numpy`` (JAX is never imported here)."""
    jax = sys.modules.get("jax")
    if jax is not None and any(isinstance(a, jax.Array) for a in arrays):
        return jax.numpy
    return np


def quat_rotate(quat, v):
    """Body vector ``v`` (3,) into the world frame of ``quat`` (4,): ``R(q) v``."""
    xp = array_module(quat, v)
    w, u = quat[0], quat[1:]
    t = 2.0 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def world_yaw_rate(quat, body_ang_vel):
    """World-z angular velocity (rad/s) of a body at ``quat`` (4,) whose angular velocity ``body_ang_vel``
    (3,) is in its own frame (a MuJoCo free joint's ``qvel[3:6]``)."""
    return quat_rotate(quat, body_ang_vel)[2]


def quat_rotate_inv(quat, v):
    """World vector ``v`` (3,) into the body frame of ``quat`` (4,): ``R(q)^T v``."""
    xp = array_module(quat, v)
    w, u = quat[0], -quat[1:]
    t = 2.0 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def wrap_to_pi(angle_rad):
    """An angle (numpy or JAX array, or float) into [-pi, pi)."""
    return (angle_rad + np.pi) % (2 * np.pi) - np.pi


def quat_yaw(quat):
    """Heading (rad) of ``quat``: the z-y-x Euler yaw, ``atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))``."""
    xp = array_module(quat)
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return xp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_rotate_inv(yaw, v):
    """World vector ``v`` (3,) into the yaw frame of heading ``yaw`` (rad)."""
    xp = array_module(yaw, v)
    c, s = xp.cos(yaw), xp.sin(yaw)
    return xp.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


def quat_to_mat(quat_wxyz):
    """Quaternion (normalised inside) -> rotation matrix (3, 3), body to world (``mju_quat2Mat``)."""
    xp = array_module(quat_wxyz)
    q = quat_wxyz / xp.linalg.norm(quat_wxyz)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def projected_gravity(quat_wxyz):
    """World gravity direction (0, 0, -1) in the body frame of the (normalised inside) quaternion, (3,):
    the negated third row of ``R(q)``. The env's equivalent is ``quat_rotate_inv(q, GRAVITY_DIRECTION)``."""
    return -quat_to_mat(quat_wxyz)[2]


def tilt_rad(quat_wxyz):
    """Angle (rad) between the body z axis and world up: ``arccos(R(q)[2, 2])``."""
    xp = array_module(quat_wxyz)
    return xp.arccos(xp.clip(quat_to_mat(quat_wxyz)[2, 2], -1.0, 1.0))


def yaw_of_mat(mat):
    """Heading of a rotation matrix: the yaw of its x axis projected on the horizontal plane (rad)."""
    xp = array_module(mat)
    return xp.arctan2(mat[1, 0], mat[0, 0])


def rot_z(yaw_rad):
    """Rotation about world z, (3, 3)."""
    xp = array_module(yaw_rad)
    c, s = xp.cos(yaw_rad), xp.sin(yaw_rad)
    zero, one = xp.zeros_like(c), xp.ones_like(c)
    return xp.stack([xp.stack([c, -s, zero]), xp.stack([s, c, zero]), xp.stack([zero, zero, one])])


def axis_angle_to_mat(rotvec):
    """Rodrigues: axis-angle vector (3,) (rad) -> rotation matrix (3, 3); safe at zero."""
    xp = array_module(rotvec)
    theta = xp.sqrt(xp.sum(rotvec * rotvec) + 1e-24)
    k = rotvec / theta
    kx = xp.stack(
        [
            xp.stack([0.0 * k[0], -k[2], k[1]]),
            xp.stack([k[2], 0.0 * k[0], -k[0]]),
            xp.stack([-k[1], k[0], 0.0 * k[0]]),
        ]
    )
    return xp.eye(3, dtype=kx.dtype) + xp.sin(theta) * kx + (1 - xp.cos(theta)) * (kx @ kx)
