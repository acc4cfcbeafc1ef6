"""The torque-limited PD law (``gaphl.sim.control.pd_torque``) inside a native ``mujoco.MjModel``, and the
fault rule of native stepping: the code both native steppers share, the env's backend
(``gaphl.sim.native``, ``mujoco.batch``) and the deploy runtime's loop (``gaphl.deploy.native_loop``:
sim-to-sim, the play viewer).

- :func:`pd_model`: a copy of the model whose joint motors are position actuators
  ``force = clip(kp (ctrl - q) - kd qd, -limit, limit)`` (gain FIXED, bias AFFINE, ``forcerange`` = the torque
  limits, ``ctrl`` unclipped) with MuJoCo's auto-reset off; MuJoCo then applies the law at every physics step
  and ``mj_step(nstep=decimation)`` (or ``Batch.step``) runs a control step.
- :func:`set_pd_gains`: kp, kd into ``actuator_gainprm`` / ``actuator_biasprm`` (one model's or a batch's
  expanded fields).
- Faults: with the auto-reset off, a simulation that goes bad raises a MuJoCo warning (``warning_count``)
  instead of jumping back to ``qpos0``; a stepper that sees the count rise treats that simulation as blown
  up (a NaN ``qpos``, which both the env and the loop terminate).

numpy + mujoco only (no JAX): the deploy side imports it.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np


def pd_actuators(model: mujoco.MjModel, torque_limit_nm: np.ndarray) -> None:
    """Turn ``model``'s joint motors into the torque-limited PD law in place (``torque_limit_nm`` (nu,) in
    actuator order); the gains are set per model or per simulation by :func:`set_pd_gains`."""
    gear = model.actuator_gear
    if not (np.all(model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT) and np.all(gear[:, 0] == 1)
            and np.all(gear[:, 1:] == 0)):
        raise ValueError("the native PD actuators need joint motors with gear 1")
    model.actuator_gaintype[:] = mujoco.mjtGain.mjGAIN_FIXED
    model.actuator_biastype[:] = mujoco.mjtBias.mjBIAS_AFFINE
    model.actuator_gainprm[:] = 0.0
    model.actuator_biasprm[:] = 0.0
    model.actuator_ctrllimited[:] = 0
    model.actuator_forcelimited[:] = 1
    model.actuator_forcerange[:] = np.stack([-torque_limit_nm, torque_limit_nm], axis=-1)


def pd_model(model: mujoco.MjModel, torque_limit_nm: np.ndarray) -> mujoco.MjModel:
    """A copy of ``model`` with :func:`pd_actuators` and MuJoCo's auto-reset to ``qpos0`` disabled (a blow-up
    becomes a warning, see :func:`warning_count`); ``model`` itself is left as it was."""
    out = copy.copy(model)
    out.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    pd_actuators(out, np.asarray(torque_limit_nm, np.float64))
    return out


def set_pd_gains(gainprm: np.ndarray, biasprm: np.ndarray, kp: np.ndarray, kd: np.ndarray) -> None:
    """kp, kd (..., nu) in actuator order into ``gainprm`` / ``biasprm`` (..., nu, 10) in place:
    ``force = kp ctrl - kp q - kd qd``."""
    gainprm[..., 0] = kp
    biasprm[..., 1] = -kp
    biasprm[..., 2] = -kd


def warning_count(data: mujoco.MjData) -> int:
    """MuJoCo's warnings raised in ``data`` so far (every kind)."""
    return int(sum(data.warning[i].number for i in range(len(data.warning))))


__all__ = ["pd_actuators", "pd_model", "set_pd_gains", "warning_count"]
