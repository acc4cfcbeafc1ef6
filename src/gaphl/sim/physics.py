"""The env's physics seam: what one control step asks of the simulator, and the two backends that answer it.

Everything before the seam (action -> joint targets, gait clock, randomized model fields, terrain slots,
pushes) and after it (measurements, rewards, observations, terminations, resets) is ``GaphlEnv``'s and exists
once. The seam is one batched call, :meth:`Backend.step`: a :class:`PhysicsInput` of N envs in, the stepped
``mjx.Data`` of N envs and the last physics step's torques out. Anchors for the design: Brax's physics
pipelines under one ``Env``; MuJoCo Playground's ``impl='jax'|'warp'``.

| backend | what steps | where |
| --- | --- | --- |
| ``mjx`` (:class:`MjxPhysics`) | ``mjx.step`` vmapped over envs, the PD law in JAX every physics step | any JAX device |
| ``native`` (``gaphl.sim.native.NativePhysics``) | ``mujoco.batch.Batch`` on a C thread pool, the PD law in its position actuators every physics step | the host CPU |

Both read the same per-env model fields (:class:`ModelFields`: the randomized parameters and the K terrain
boxes of the collision slots), apply the same torque-limited PD law (``control.pd_torque``) before every one of
``decimation`` physics steps, and return derived fields one physics step behind the state, as ``mj_step``
leaves them. The env state stays in JAX (``State.pipeline_state`` is an ``mjx.Data`` for both): the native
backend loads it into the batch at every call, so resets, checkpoints and parity need nothing per backend.
"""  # noqa: E501 (markdown table rows cannot wrap)

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Protocol

import jax
import jax.numpy as jnp
from mujoco import mjx

from gaphl.sim import randomize, scene
from gaphl.sim import terrain as T
from gaphl.sim.control import pd_demanded_torque, pd_torque

if TYPE_CHECKING:
    import numpy as np

    from gaphl.sim.model_ids import ModelIds

BACKENDS = ("mjx", "native")
"""The physics backends of ``GaphlEnv(backend=...)``."""


class ModelFields(NamedTuple):
    """One env's model parameters for this control step (batched: a leading env axis)."""

    body_mass: jax.Array  # (nbody,) kg
    body_ipos: jax.Array  # (nbody, 3) m
    body_inertia: jax.Array  # (nbody, 3) kg m^2
    geom_friction: jax.Array  # (ngeom, 3)
    geom_solref: jax.Array  # (ngeom, 2)
    slot_pos: jax.Array  # (K, 3) centres of the boxes in the collision slots, m (K = 0: plane-only model)
    slot_size: jax.Array  # (K, 3) their half-sizes, m


class PhysicsInput(NamedTuple):
    """What a control step asks of the backend, per env (batched at the seam)."""

    data: mjx.Data  # the state to step from (the push kick already in qvel)
    fields: ModelFields
    q_target: jax.Array  # (31,) PD joint targets, rad
    kp: jax.Array  # (31,) N m / rad
    kd: jax.Array  # (31,) N m s / rad
    push_force: jax.Array  # (3,) world force on the base body throughout the step, N


class PhysicsOutput(NamedTuple):
    data: mjx.Data  # stepped; derived fields describe the state before the last physics step
    torque: jax.Array  # (31,) applied torque of the last physics step, N m
    torque_desired: jax.Array  # (31,) the PD torque before the limit, N m


class Backend(Protocol):
    name: str

    def step(self, inp: PhysicsInput) -> PhysicsOutput:
        """``decimation`` PD physics steps of N envs (every leaf of ``inp`` has a leading env axis)."""

    def ray(self, data: mjx.Data, pnt: jax.Array, vec: jax.Array, geomgroup: tuple[int, ...],
            bodyexclude: int) -> jax.Array:
        """(N, R) lengths of the rays from ``pnt`` along the unit ``vec`` (N, R, 3) to the model geoms of
        ``geomgroup`` (MuJoCo's 6-group mask; the world body's included), ``bodyexclude``'s geoms ignored,
        with every env's geoms placed by its ``qpos`` (its kinematics recomputed); -1 = miss. The depth
        camera's robot rays (``gaphl.perception.camera.capture``)."""


_IMPL_FIELDS = ("cfrc_ext",)  # fields the env reads from mjx.Data._impl


def data_field(data: mjx.Data, name: str) -> jax.Array:
    """A field of ``data`` by its MuJoCo name (``cfrc_ext`` lives in ``mjx.Data._impl``)."""
    return getattr(data._impl, name) if name in _IMPL_FIELDS else getattr(data, name)


def replace_data_fields(data: mjx.Data, values: dict) -> mjx.Data:
    """``data`` with the fields of ``values`` (MuJoCo names, those of ``mjx.Data._impl`` included)."""
    return data.tree_replace({(f"_impl.{k}" if k in _IMPL_FIELDS else k): v for k, v in values.items()})


def model_fields(dr: randomize.Randomization, terrain: T.Terrain, data: mjx.Data, foot_sites: np.ndarray,
                 num_slots: int) -> ModelFields:
    """One env's :class:`ModelFields`: the randomized parameters of ``dr`` and, when ``num_slots`` > 0, the
    ``num_slots`` boxes of ``terrain`` nearest to the feet (sites ``foot_sites``) and the base of ``data``."""
    if num_slots > 0:
        foot_xy = data.site_xpos[foot_sites][:, :2]
        slot_pos, slot_size = scene.select_slots(terrain, jnp.concatenate([foot_xy, data.qpos[None, 0:2]]),
                                                 num_slots)
    else:
        slot_pos = slot_size = jnp.zeros((0, 3), jnp.float32)
    return ModelFields(dr.body_mass, dr.body_ipos, dr.body_inertia, dr.geom_friction, dr.geom_solref,
                       slot_pos, slot_size)


def apply_fields(mjx_model: mjx.Model, f: ModelFields) -> mjx.Model:
    """``mjx_model`` with one env's fields (cheap: replaces array leaves; the native twin writes the same
    fields through ``Batch.expand``)."""
    model = mjx_model.tree_replace({
        "body_mass": f.body_mass, "body_ipos": f.body_ipos, "body_inertia": f.body_inertia,
        "geom_friction": f.geom_friction, "geom_solref": f.geom_solref,
    })
    if f.slot_pos.shape[0] > 0:
        model = scene.apply_slots(model, f.slot_pos, f.slot_size)
    return model


def pd_steps(model: mjx.Model, data: mjx.Data, q_target: jax.Array, kp: jax.Array, kd: jax.Array,
             push_force: jax.Array, ids: ModelIds, torque_limit_nm: jax.Array, decimation: int
             ) -> PhysicsOutput:
    """One env: ``decimation`` MJX steps towards the joint targets ``q_target`` (31,) rad, the world force
    ``push_force`` (3,) N on the base body throughout."""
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
    return PhysicsOutput(data, tau[-1], desired[-1])


class MjxPhysics:
    """The MJX backend: :func:`pd_steps` on :func:`apply_fields`' model, vmapped over the envs."""

    name = "mjx"

    def __init__(self, mjx_model: mjx.Model, ids: ModelIds, torque_limit_nm: jax.Array, decimation: int):
        self.mjx_model, self.ids = mjx_model, ids
        self.torque_limit_nm, self.decimation = torque_limit_nm, decimation

    def step(self, inp: PhysicsInput) -> PhysicsOutput:
        def one(x: PhysicsInput) -> PhysicsOutput:
            return pd_steps(apply_fields(self.mjx_model, x.fields), x.data, x.q_target, x.kp, x.kd,
                            x.push_force, self.ids, self.torque_limit_nm, self.decimation)
        return jax.vmap(one)(inp)

    def ray(self, data: mjx.Data, pnt: jax.Array, vec: jax.Array, geomgroup: tuple[int, ...],
            bodyexclude: int) -> jax.Array:
        """:meth:`Backend.ray`: ``mjx.kinematics`` of each env's ``qpos``, then :func:`mjx_ray_distances`."""
        def one(d, p, v):
            return mjx_ray_distances(self.mjx_model, mjx.kinematics(self.mjx_model, d), p, v, geomgroup,
                                     bodyexclude)
        return jax.vmap(one)(data, pnt, vec)


def mjx_ray_distances(m: mjx.Model, d: mjx.Data, pnt: jax.Array, vec: jax.Array, geomgroup: tuple[int, ...],
                      bodyexclude: int) -> jax.Array:
    """(R,) lengths of one env's rays from ``pnt`` along the unit ``vec`` (R, 3) to the geoms of
    ``geomgroup`` (empty = all) at the poses ``d`` holds, ``bodyexclude``'s ignored; -1 = miss
    (``mjx.ray`` per ray)."""
    return jax.vmap(lambda p, v: mjx.ray(m, d, p, v, geomgroup=geomgroup, flg_static=True,
                                         bodyexclude=bodyexclude)[0])(pnt, vec)


def make_backend(name: str, mj_model, mjx_model: mjx.Model, ids: ModelIds, torque_limit_nm, decimation: int,
                 **native_kw) -> Backend:
    """The backend ``name`` (one of ``BACKENDS``) for one env model."""
    if name == "mjx":
        return MjxPhysics(mjx_model, ids, torque_limit_nm, decimation)
    if name == "native":
        from gaphl.sim import native
        return native.NativePhysics(mj_model, mjx_model, ids, torque_limit_nm, decimation, **native_kw)
    raise ValueError(f"unknown physics backend {name!r}; choose from {BACKENDS}")


__all__ = ["BACKENDS", "Backend", "ModelFields", "MjxPhysics", "PhysicsInput", "PhysicsOutput",
           "apply_fields", "data_field", "make_backend", "mjx_ray_distances", "model_fields", "pd_steps",
           "replace_data_fields"]
