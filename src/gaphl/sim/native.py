"""The native physics backend: the env's control step on MuJoCo's own ``mujoco.batch.Batch`` (C thread pool).

:class:`NativePhysics` answers ``gaphl.sim.physics``' seam (``step(PhysicsInput) -> PhysicsOutput``) on the
host: a ``jax.experimental.io_callback`` hands the N envs' state and model fields to :meth:`host_step`, which
loads them into the batch's state rows and expanded model fields, runs ``decimation`` physics steps in one
``Batch.step`` with the torque-limited PD law (``control.pd_torque``) in MuJoCo's own position actuators
(``gaphl.sim.mujoco_pd``: the law at every physics step, in C; the deploy loop steps the same way), and
copies the stepped state and the derived fields (:data:`DATA_FIELDS`) back into the envs' ``mjx.Data``. The
robot rays of the depth camera go through ``Batch.ray`` (:meth:`NativePhysics.ray`). The env state stays in
JAX, so the env's resets, checkpoints and parity tests are the same for both backends; the batch is a
stepper, not a store.

- Precision: the batch runs in float64, the env state is float32 between control steps (as MJX is
  throughout).
- Model fields per simulation through ``Batch.expand``: ``physics.ModelFields`` (randomized masses, inertias,
  centres of mass, friction, contact solref; the K terrain boxes in the collision slots with their
  ``geom_rbound`` and ``geom_aabb``). ``set_const`` is not called, as MJX's ``tree_replace`` does not
  recompute derived constants either: both backends step the same model.
- Derived fields are one physics step behind the state (``Batch.step(stage=NONE)``, as ``mjx.step``).
- Contact forces: ``cfrc_ext``, which MuJoCo and MJX compute only for models with an acceleration-stage force
  sensor (the robot's accelerometer): :func:`require_cfrc_ext` refuses a model without one.
- Midphase off: the world body's bounding-volume hierarchy is built at compile time and would not follow
  the collision slots' boxes written through ``expand('geom_pos')`` (MJX has no midphase).
- Inertial frames: ``body_sameframe`` is cleared (the compiler's shortcut would ignore a randomized
  ``body_ipos``; MJX has no such shortcut).
- Faults: MuJoCo's auto-reset to ``qpos0`` on a bad ``qacc`` is disabled (``mjDSBL_AUTORESET``); a simulation
  that raises ``SimulationError`` or adds a warning in a call comes back with a NaN ``qpos``, which the env
  terminates and resets like any non-finite state (``GaphlEnv._terminate``); :attr:`NativePhysics.faults`
  counts them and each is reported on stderr.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.experimental import io_callback
from mujoco import batch as mj_batch
from mujoco import mjx

from gaphl.sim import scene
from gaphl.sim.control import pd_demanded_torque
from gaphl.sim.model_ids import ModelIds
from gaphl.sim.mujoco_pd import pd_model, set_pd_gains
from gaphl.sim.physics import PhysicsInput, PhysicsOutput, data_field, replace_data_fields

STATE_FIELDS = ("qpos", "qvel", "qacc_warmstart", "time")
"""The simulation state loaded from the env at every call (everything else of ``mj_step``'s input is set by
the call: ctrl every physics step, xfrc_applied)."""
DATA_FIELDS = ("qpos", "qvel", "qacc_warmstart", "time", "ctrl", "qacc", "xpos", "xquat", "xmat", "geom_xpos",
               "geom_xmat", "site_xpos", "site_xmat", "subtree_com", "cvel", "cfrc_ext")
"""The ``mjx.Data`` fields a native step writes back: what the env (``gaphl.sim.measure``, the observations),
the depth camera (base pose, robot geoms for its rays) and the evaluation read; other fields keep the values
of the episode's reset (each field copied back costs time on every step)."""
_MODEL_FIELDS = ("body_mass", "body_ipos", "body_inertia", "geom_friction", "geom_solref")
_PD_FIELDS = ("actuator_gainprm", "actuator_biasprm")  # each env's kp, kd in its position actuators
_PD_OUT = ("actuator_force", "actuator_length", "actuator_velocity")
_FORCE_SENSORS = (mujoco.mjtSensor.mjSENS_ACCELEROMETER, mujoco.mjtSensor.mjSENS_FORCE,
                  mujoco.mjtSensor.mjSENS_TORQUE, mujoco.mjtSensor.mjSENS_FRAMELINACC,
                  mujoco.mjtSensor.mjSENS_FRAMEANGACC)


def require_cfrc_ext(mj_model: mujoco.MjModel) -> None:
    """ValueError unless both backends compute ``cfrc_ext`` (the env's contact forces): MuJoCo and MJX run
    ``rne_postconstraint`` only for a model with an acceleration-stage force sensor and sensors enabled."""
    has = np.isin(mj_model.sensor_type, [int(s) for s in _FORCE_SENSORS]).any()
    enabled = not mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_SENSOR
    if not (has and enabled):
        raise ValueError("the env's contact forces are cfrc_ext, which MuJoCo and MJX compute only for a "
                         "model with an accelerometer (or a force/torque/frame-acceleration sensor) and "
                         "sensors enabled; keep the robot's accelerometer in the MJCF")


class _Sims:
    """One ``Batch`` of ``nsim`` simulations with its state views and expanded fields."""

    def __init__(self, model: mujoco.MjModel, nsim: int, nthread: int):
        self.batch = b = mj_batch.Batch(model, nsim, nthread)
        self.state = {name: b.bind(name) for name in STATE_FIELDS + ("ctrl", "xfrc_applied")}
        self.model = {name: b.expand(name) for name in _MODEL_FIELDS + _PD_FIELDS}
        self.pd = {name: b.bind(name) for name in _PD_OUT}
        self.slots = {name: b.expand(name) for name in scene.SLOT_GEOM_FIELDS}
        self.derived = {name: b.bind(name) for name in DATA_FIELDS if name not in self.state}
        self.warnings = self._warning_count()

    def _warning_count(self) -> np.ndarray:
        return np.asarray(self.batch.warning)[:, :, 1].sum(axis=-1).copy()

    def new_warnings(self) -> np.ndarray:
        """(nsim,) bool: a simulation added a warning since the last call."""
        count = self._warning_count()
        rose, self.warnings = count > self.warnings, count
        return rose


class NativePhysics:
    """The native backend (module docstring). One ``Batch`` per batch size, made at its first call."""

    name = "native"

    def __init__(self, mj_model: mujoco.MjModel, mjx_model: mjx.Model, ids: ModelIds, torque_limit_nm,
                 decimation: int, nthread: int = 0):
        require_cfrc_ext(mj_model)
        self.ids, self.decimation, self.nthread = ids, decimation, nthread
        self.torque_limit_nm = np.asarray(torque_limit_nm, np.float64)
        # the PD law in position actuators, auto-reset off (gaphl.sim.mujoco_pd, shared with the deploy loop)
        self.model = pd_model(mj_model, self.torque_limit_nm[ids.actuator_joint_index])
        # midphase off: the world body's static BVH would not follow the slots' expanded geom_pos
        self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
        # the compiler's "inertial frame = body frame" shortcut would ignore a randomized body_ipos (the
        # base's centre-of-mass offset); MJX always places the inertial frame at body_ipos
        self.model.body_sameframe[:] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
        self.faults = 0
        self._sims: dict[int, _Sims] = {}
        # result shapes (per env) of every DATA_FIELDS leaf, from the env's mjx.Data layout
        data = mjx.make_data(mjx_model)
        self._shapes = {k: (tuple(data_field(data, k).shape), data_field(data, k).dtype) for k in DATA_FIELDS}

    def sims(self, nsim: int) -> _Sims:
        if nsim not in self._sims:
            self._sims[nsim] = _Sims(self.model, nsim, self.nthread)
        return self._sims[nsim]

    def host_step(self, state: dict, fields: dict, q_target, kp, kd, push_force
                  ) -> tuple[dict, np.ndarray, np.ndarray]:
        """numpy in, numpy out: the N envs' state (:data:`STATE_FIELDS`), model fields
        (``physics.ModelFields`` as a dict) and PD inputs -> ({field: (N, ...)} of :data:`DATA_FIELDS`, the
        applied and the demanded torque of the last physics step (N, 31))."""
        n = len(q_target)
        s = self.sims(n)
        for k in STATE_FIELDS:
            s.state[k][...] = np.reshape(state[k], s.state[k].shape)
        for k in _MODEL_FIELDS:
            s.model[k][...] = fields[k]
        if fields["slot_pos"].shape[1]:
            sl, slot_fields = scene.slot_geom_fields(np.asarray(fields["slot_pos"], np.float64),
                                                     np.asarray(fields["slot_size"], np.float64))
            for name, v in slot_fields.items():
                s.slots[name][:, sl] = v
        xfrc = s.state["xfrc_applied"]
        xfrc[...] = 0.0
        xfrc[:, self.ids.base_body, 0:3] = push_force
        act = self.ids.actuator_joint_index
        s.state["ctrl"][...] = np.asarray(q_target)[:, act]
        kp, kd = np.asarray(kp)[:, act], np.asarray(kd)[:, act]
        set_pd_gains(s.model["actuator_gainprm"], s.model["actuator_biasprm"], kp, kd)
        faulted = np.zeros(n, bool)
        try:
            s.batch.step(nstep=self.decimation)
        except mj_batch.SimulationError as e:
            faulted[e.ids] = True
        faulted |= s.new_warnings()
        if faulted.any():
            self.faults += int(faulted.sum())
            print(f"[native] simulation(s) {np.flatnonzero(faulted).tolist()} blew up (MuJoCo error or "
                  f"warning; MUJOCO_LOG.TXT has MuJoCo's words): terminated and reset; {self.faults} in this "
                  "run", file=sys.stderr, flush=True)
        out = {k: np.asarray(s.state[k] if k in s.state else s.derived[k], np.float32) for k in DATA_FIELDS}
        out["qpos"][faulted] = np.nan
        # the last physics step's actuator fields (derived: one substep behind, at the state it stepped from)
        force = s.pd["actuator_force"]
        q, qd = s.pd["actuator_length"], s.pd["actuator_velocity"]  # gear 1: the joints' q, qd
        desired = pd_demanded_torque(q, qd, s.state["ctrl"], kp, kd)
        out["ctrl"] = force.astype(np.float32)  # as MJX's ctrl: the applied torques
        tau, tau_desired = np.zeros((n, len(act)), np.float32), np.zeros((n, len(act)), np.float32)
        tau[:, act], tau_desired[:, act] = force, desired
        return out, tau, tau_desired

    def host_ray(self, qpos, pnt, vec, geomgroup: tuple[int, ...], bodyexclude: int) -> np.ndarray:
        """numpy in, numpy out: (N, R) ray lengths (-1 = miss) of ``Batch.ray`` (``mj_ray`` per ray after
        ``mj_kinematics`` of each simulation's loaded ``qpos``; the next :meth:`host_step` reloads the
        state)."""
        s = self.sims(len(qpos))
        s.state["qpos"][...] = qpos
        dist, _ = s.batch.ray(np.asarray(pnt), np.asarray(vec), geomgroup=np.asarray(geomgroup, np.uint8),
                              flg_static=True, bodyexclude=bodyexclude)
        return dist.astype(np.float32)

    def ray(self, data: mjx.Data, pnt: jax.Array, vec: jax.Array, geomgroup: tuple[int, ...],
            bodyexclude: int) -> jax.Array:
        """``physics.Backend.ray`` on the host (an ordered ``io_callback`` to :meth:`host_ray`)."""
        out = jax.ShapeDtypeStruct(pnt.shape[:2], jnp.float32)
        return io_callback(lambda q, p, v: self.host_ray(q, p, v, geomgroup, bodyexclude), out, data.qpos,
                           pnt, vec, ordered=True)

    def step(self, inp: PhysicsInput) -> PhysicsOutput:
        n = inp.q_target.shape[0]
        shapes = {k: jax.ShapeDtypeStruct((n, *shape), dtype) for k, (shape, dtype) in self._shapes.items()}
        torque = jax.ShapeDtypeStruct((n, inp.q_target.shape[1]), jnp.float32)
        state = {k: data_field(inp.data, k) for k in STATE_FIELDS}

        def call(state, fields, q_target, kp, kd, push_force):
            out, tau, desired = self.host_step(state, fields, q_target, kp, kd, push_force)
            return {k: out[k].reshape(shapes[k].shape).astype(shapes[k].dtype) for k in shapes}, tau, desired

        out, tau, desired = io_callback(call, (shapes, torque, torque), state, inp.fields._asdict(),
                                        inp.q_target, inp.kp, inp.kd, inp.push_force, ordered=True)
        return PhysicsOutput(replace_data_fields(inp.data, out), tau, desired)


__all__ = ["DATA_FIELDS", "NativePhysics", "STATE_FIELDS", "require_cfrc_ext"]
