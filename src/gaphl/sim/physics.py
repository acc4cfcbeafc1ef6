"""The env's physics (pure JAX, one env): the model this env steps and the ``decimation`` PD physics steps of
one control step.

:func:`env_model`: the shared ``mjx.Model`` with this env's randomized parameters (``randomize``) and, with
collision slots, the terrain boxes nearest to the feet and base in them (``scene.select_slots``).
:func:`pd_steps`: MJX steps with the torque-limited PD law (``control.pd_torque``) recomputed every physics
step and the push force on the base.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from mujoco import mjx

from gaphl.sim import randomize, scene
from gaphl.sim import terrain as T
from gaphl.sim.control import pd_demanded_torque, pd_torque

if TYPE_CHECKING:
    import numpy as np

    from gaphl.sim.model_ids import ModelIds


def env_model(mjx_model: mjx.Model, dr: randomize.Randomization, terrain: T.Terrain, data: mjx.Data,
              foot_sites: np.ndarray, num_slots: int) -> mjx.Model:
    """``mjx_model`` with ``dr`` applied and, when ``num_slots`` > 0, the ``num_slots`` boxes of ``terrain``
    nearest to the feet (sites ``foot_sites``) and the base of ``data`` in the collision slots."""
    model = randomize.apply_to_model(mjx_model, dr)
    if num_slots > 0:
        foot_xy = data.site_xpos[foot_sites][:, :2]
        slot_pos, slot_size = scene.select_slots(terrain, jnp.concatenate([foot_xy, data.qpos[None, 0:2]]),
                                                 num_slots)
        model = scene.apply_slots(model, slot_pos, slot_size)
    return model


def pd_steps(model: mjx.Model, data: mjx.Data, q_target: jax.Array, kp: jax.Array, kd: jax.Array,
             push_force: jax.Array, ids: ModelIds, torque_limit_nm: jax.Array, decimation: int
             ) -> tuple[mjx.Data, jax.Array, jax.Array]:
    """``decimation`` physics steps towards the joint targets ``q_target`` (31,) rad, the world force
    ``push_force`` (3,) N on the base body throughout. Returns (data, the applied torque (31,) N m and the PD
    torque before the limit (31,) of the last physics step)."""
    xfrc = jnp.zeros_like(data.xfrc_applied).at[ids.base_body, 0:3].set(push_force)
    data = data.replace(xfrc_applied=xfrc)
    act_idx = jnp.asarray(ids.actuator_joint_index)

    def substep(d, _):
        q = d.qpos[ids.joint_qpos_adr]
        qd = d.qvel[ids.joint_dof_adr]
        desired = pd_demanded_torque(q, qd, q_target, kp, kd)
        tau = pd_torque(q, qd, q_target, kp, kd, torque_limit_nm)
        d = mjx.step(model, d.replace(ctrl=tau[act_idx]))
        return d, (tau, desired)

    data, (tau, desired) = jax.lax.scan(substep, data, None, length=decimation)
    return data, tau[-1], desired[-1]


__all__ = ["env_model", "pd_steps"]
