"""Left/right (sagittal-plane) mirror maps for observations, actions and the physics state.

Mirroring reflects the world across the base's x-z plane (y -> -y). Its action on each quantity:

- polar vectors (linear velocity, gravity, forces, positions): ``(x, y, z) -> (x, -y, z)``;
- axial vectors (angular velocity): ``(wx, wy, wz) -> (-wx, wy, -wz)``;
- commands ``(vx, vy, yaw_rate) -> (vx, -vy, -yaw_rate)``;
- joints: ``q_mirrored = q[MIRROR_PERMUTATION] * MIRROR_SIGN`` (robot/constants.py): left and right swapped,
  roll/yaw-type joints negated;
- per-foot quantities: [left, right] swapped (forces also y-reflected);
- gait: the legs swap, i.e. the phase moves by 0.5, so ``sin/cos(2 pi phi)`` change sign and ``f`` stays;
- height map ``(25, 17)[ix, iy]``: the y index is reversed (``iy -> 16 - iy``).

Every map here is a signed permutation of the vector, so it is linear, exact and its own inverse; each is
stored as an ``(index, sign)`` pair and applied as ``x[..., index] * sign``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from gaphl.sim import grid
from gaphl.sim import observations as O
from gaphl.sim.robot import constants as rc

if TYPE_CHECKING:
    from brax.envs.base import State

    from gaphl.sim.env import GaphlEnv

# the layout lives in gaphl.sim.observations; these names stay for older callers
O_PRO_LAYOUT, O_PRI_LAYOUT = O.O_PRO_LAYOUT, O.O_PRI_LAYOUT
O_PRO_SIZE, O_PRI_SIZE = O.O_PRO_SIZE, O.O_PRI_SIZE
O_PRO_SLICES, O_PRI_SLICES, layout_slices = O.O_PRO_SLICES, O.O_PRI_SLICES, O.layout_slices

NJ = rc.NUM_JOINTS

_POLAR = (np.arange(3), np.array([1.0, -1.0, 1.0]))
_AXIAL = (np.arange(3), np.array([-1.0, 1.0, -1.0]))
_COMMAND = (np.arange(3), np.array([1.0, -1.0, -1.0]))
_GAIT = (np.arange(3), np.array([1.0, -1.0, -1.0]))
_FEET_FORCE = (np.array([3, 4, 5, 0, 1, 2]), np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0]))
_FEET_SCALAR = (np.array([1, 0]), np.ones(2))
_SCALAR = (np.zeros(1, dtype=np.int64), np.ones(1))


def _joints() -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(rc.MIRROR_PERMUTATION, dtype=np.int64), np.asarray(rc.MIRROR_SIGN, dtype=np.float64)


def _action() -> tuple[np.ndarray, np.ndarray]:
    perm, sign = _joints()
    return np.concatenate([perm, [NJ]]), np.concatenate([sign, [1.0]])


def _concat(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    idx, sgn, offset = [], [], 0
    for i, s in parts:
        idx.append(np.asarray(i) + offset)
        sgn.append(np.asarray(s, dtype=np.float64))
        offset += len(i)
    return np.concatenate(idx), np.concatenate(sgn).astype(np.float32)


def _part_maps() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Mirror map of every named part of ``observations.O_PRO_LAYOUT`` and ``O_PRI_LAYOUT``."""
    return {
        "command": _COMMAND, "base_ang_vel": _AXIAL, "projected_gravity": _POLAR,
        "joint_pos_minus_default": _joints(),
        "joint_vel": _joints(), "previous_action": _action(), "gait": _GAIT,
        "base_lin_vel": _POLAR, "joint_torque": _joints(), "joint_acc": _joints(), "foot_force": _FEET_FORCE,
        "foot_height": _FEET_SCALAR, "base_height": _SCALAR,
    }


def _layout_map(layout: O.Layout) -> tuple[np.ndarray, np.ndarray]:
    """The layout's parts mirrored one by one, in its order; a part without a map (or of
    another size) raises."""
    maps = _part_maps()
    for name, size in layout:
        if name not in maps or len(maps[name][0]) != size:
            raise KeyError(f"no mirror map of size {size} for observation part {name!r}; add one in "
                           "gaphl/sim/mirror.py")
    return _concat([maps[name] for name, _ in layout])


def _o_pro_map() -> tuple[np.ndarray, np.ndarray]:
    return _layout_map(O.O_PRO_LAYOUT)


def _o_pri_map() -> tuple[np.ndarray, np.ndarray]:
    return _layout_map(O.O_PRI_LAYOUT)


def _height_map() -> tuple[np.ndarray, np.ndarray]:
    ids = np.arange(grid.NUM_CELLS).reshape(grid.HEIGHTMAP_SHAPE)[:, ::-1].reshape(-1)
    return ids, np.ones(grid.NUM_CELLS, dtype=np.float32)


def _history_map(history_length: int) -> tuple[np.ndarray, np.ndarray]:
    return _concat([_o_pro_map()] * history_length)


def _apply(x: jnp.ndarray, index_sign: tuple[np.ndarray, np.ndarray]) -> jnp.ndarray:
    index, sign = index_sign
    return x[..., index] * jnp.asarray(sign, dtype=x.dtype)


def mirror_action(action: jnp.ndarray) -> jnp.ndarray:
    """(..., 32) -> (..., 32): joint targets permuted and sign-flipped, gait frequency unchanged."""
    return _apply(action, _action())


def mirror_joints(q: jnp.ndarray) -> jnp.ndarray:
    """(..., 31) canonical-order joint vector -> mirrored."""
    return _apply(q, _joints())


def mirror_obs(obs: dict[str, jnp.ndarray]) -> dict[str, jnp.ndarray]:
    """Mirror an observation dict (keys of docs/architecture.md; leading batch axes allowed).

    Unknown keys raise ``KeyError`` so a new observation cannot silently go unmirrored.
    """
    out = {}
    for key, x in obs.items():
        if key in ("o_pro", "o_pro_noisy"):
            out[key] = _apply(x, _o_pro_map())
        elif key == "o_pri":
            out[key] = _apply(x, _o_pri_map())
        elif key in ("height_gt", "height_noisy"):
            out[key] = _apply(x, _height_map())
        elif key == "o_his":
            history_length = x.shape[-1] // O_PRO_SIZE
            if history_length * O_PRO_SIZE != x.shape[-1]:
                raise ValueError(f"o_his has {x.shape[-1]} entries, not a multiple of o_pro's {O_PRO_SIZE}")
            out[key] = _apply(x, _history_map(history_length))
        else:
            raise KeyError(f"mirror_obs: no mirror map for observation key {key!r}; add one in "
                           "gaphl/sim/mirror.py")
    return out


def mirror_quat_wxyz(quat: jnp.ndarray) -> jnp.ndarray:
    """Orientation under the y-reflection M: R -> M R M, i.e. (w, x, y, z) -> (w, -x, y, -z). (..., 4)."""
    return quat * jnp.asarray([1.0, -1.0, 1.0, -1.0], dtype=quat.dtype)


def mirror_qpos_qvel(
    qpos: jnp.ndarray, qvel: jnp.ndarray, joint_qpos_adr: np.ndarray, joint_dof_adr: np.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Mirror a floating-base MuJoCo state across the world x-z plane.

    qpos (..., nq) = [base pos (3), base quat wxyz (4), joints...]; qvel (..., nv) = [base lin vel (world, 3),
    base ang vel (body, 3), joints...]. ``joint_qpos_adr`` / ``joint_dof_adr`` (31,) give the qpos / qvel
    address of each canonical joint. The reflected base frame keeps its x and z axes, so the body-frame
    angular velocity mirrors like a world-frame axial vector.
    """
    perm, sign = _joints()
    qa = np.asarray(joint_qpos_adr)
    da = np.asarray(joint_dof_adr)
    pos = qpos[..., 0:3] * jnp.asarray([1.0, -1.0, 1.0], dtype=qpos.dtype)
    quat = mirror_quat_wxyz(qpos[..., 3:7])
    qpos_m = qpos.at[..., 0:3].set(pos).at[..., 3:7].set(quat)
    qpos_m = qpos_m.at[..., qa].set(qpos[..., qa[perm]] * jnp.asarray(sign, dtype=qpos.dtype))
    lin = qvel[..., 0:3] * jnp.asarray([1.0, -1.0, 1.0], dtype=qvel.dtype)
    ang = qvel[..., 3:6] * jnp.asarray([-1.0, 1.0, -1.0], dtype=qvel.dtype)
    qvel_m = qvel.at[..., 0:3].set(lin).at[..., 3:6].set(ang)
    qvel_m = qvel_m.at[..., da].set(qvel[..., da[perm]] * jnp.asarray(sign, dtype=qvel.dtype))
    return qpos_m, qvel_m


def mirror_state(env: GaphlEnv, state: State) -> State:
    """The left-right mirrored twin of a single-env state on a y-symmetric terrain (for the mirror test).

    Physics state reflected (``mirror_qpos_qvel``; derived kinematics are recomputed by the next
    ``mjx.step``, only the foot sites used for slot selection are mirrored here); command, actions,
    torques and history mirrored; gait phase shifted by 0.5; per-foot timers swapped; terrain boxes
    y-reflected.
    """
    info = dict(state.info)
    qpos, qvel = mirror_qpos_qvel(state.pipeline_state.qpos, state.pipeline_state.qvel,
                                         env.joint_qpos_adr, env.joint_dof_adr)
    ps = state.pipeline_state
    flip_y = jnp.array([1.0, -1.0, 1.0])
    site_xpos = ps.site_xpos.at[env.foot_sites].set(ps.site_xpos[env.foot_sites[::-1]]) * flip_y
    data = ps.replace(qpos=qpos, qvel=qvel, site_xpos=site_xpos)
    flip3 = jnp.array([1.0, -1.0, 1.0])
    info.update({
        "command": info["command"] * jnp.array([1.0, -1.0, -1.0]),
        "gait_phase": jnp.mod(info["gait_phase"] + 0.5, 1.0),
        "prev_action": mirror_action(info["prev_action"]),
        "prev_prev_action": mirror_action(info["prev_prev_action"]),
        "prev_torque": mirror_joints(info["prev_torque"]),
        "prev_base_lin_vel": info["prev_base_lin_vel"] * flip3,
        "foot_air_time_s": info["foot_air_time_s"][::-1],
        "foot_contact_time_s": info["foot_contact_time_s"][::-1],
        "box_pos": info["box_pos"] * flip3, "spawn_xy": info["spawn_xy"] * jnp.array([1.0, -1.0]),
        "history": mirror_obs({"o_his": info["history"].reshape(-1)})["o_his"].reshape(info["history"].shape),
        "base_pos": qpos[0:3], "base_quat": qpos[3:7], "spawn_yaw_rad": -info["spawn_yaw_rad"],
    })
    return state.replace(pipeline_state=data, obs=mirror_obs(state.obs), info=info)
