"""Domain randomization (paper Sec. IV-B): per-env physical parameters kept in the env state.

Randomized per episode (sampled at reset, carried in the env state and handed to the physics backend every
step as ``physics.ModelFields``, so a vmapped env carries one parameter set per env without batching the
model):

- mass: base (pelvis) mass + U(base_mass_add_kg); waist (waist links + torso) and leg link masses x U(scale);
- base centre of mass offset U(+-base_com_offset_m) per axis; base inertia x U(scale);
- friction: one sliding-friction coefficient per env on every geom (MuJoCo takes the max over a contact
  pair, so setting both sides is what changes it);
- restitution e: MuJoCo has no restitution coefficient; it is approximated through the contact damping ratio
  ``solref[1] = 1 - e`` (a less damped contact bounces more);
- PD gains: kp and kd x U(scale) per joint;
- pushes: at random intervals a base velocity kick (impulse) U(+-push_velocity_m_s) in x, y, and an external
  force U(+-push_force_n) in x, y on the base held for ``push_force_duration_s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from gaphl.sim.robot import constants as rc


@dataclass(frozen=True)
class RandomizationConfig:
    """Ranges (lower, upper) of the randomized quantities."""

    base_mass_add_kg: tuple[float, float] = (-1.0, 3.0)
    waist_mass_scale: tuple[float, float] = (0.9, 1.1)
    leg_mass_scale: tuple[float, float] = (0.9, 1.1)
    base_com_offset_m: float = 0.03
    base_inertia_scale: tuple[float, float] = (0.9, 1.1)
    friction: tuple[float, float] = (0.4, 1.25)
    restitution: tuple[float, float] = (0.0, 0.3)
    kp_scale: tuple[float, float] = (0.9, 1.1)
    kd_scale: tuple[float, float] = (0.9, 1.1)
    push_interval_s: tuple[float, float] = (5.0, 10.0)
    push_velocity_m_s: float = 0.5
    push_force_n: float = 50.0
    push_force_duration_s: float = 0.2


@flax.struct.dataclass
class Randomization:
    """Per-env randomized parameters (unbatched shapes; vmapped envs add a leading axis)."""

    body_mass: jnp.ndarray  # (nbody,) kg
    body_ipos: jnp.ndarray  # (nbody, 3) m
    body_inertia: jnp.ndarray  # (nbody, 3) kg m^2
    geom_friction: jnp.ndarray  # (ngeom, 3)
    geom_solref: jnp.ndarray  # (ngeom, 2)
    kp: jnp.ndarray  # (31,) N m / rad
    kd: jnp.ndarray  # (31,) N m s / rad
    next_push_time_s: jnp.ndarray  # () episode time of the next push
    push_force_end_s: jnp.ndarray  # () the current push force acts until this time
    push_force: jnp.ndarray  # (3,) world force on the base, N


@dataclass(frozen=True)
class BodyGroups:
    """Body ids of the randomized groups in the model."""

    base: int
    waist: tuple[int, ...]
    legs: tuple[int, ...]

    @staticmethod
    def from_body_names(names: list[str]) -> BodyGroups:
        """Groups by name: base = pelvis; waist = waist_* links + torso; legs = hip/thigh/shin/ankle/foot."""
        base = names.index(rc.BASE_BODY)
        waist = tuple(i for i, n in enumerate(names) if n.startswith("waist_") or n == rc.TORSO_BODY)
        leg_words = ("hip", "thigh", "shin", "ankle", "foot")
        legs = tuple(
            i for i, n in enumerate(names)
            if (n.startswith("left_") or n.startswith("right_")) and any(w in n for w in leg_words)
        )
        return BodyGroups(base=base, waist=waist, legs=legs)


def _u(key: jax.Array, lo_hi: tuple[float, float], shape=()) -> jnp.ndarray:
    return jax.random.uniform(key, shape, minval=lo_hi[0], maxval=lo_hi[1])


def nominal(model, kp: np.ndarray, kd: np.ndarray) -> Randomization:
    """The un-randomized parameters of ``model`` (an mjx.Model): what reset uses when DR is off."""
    return Randomization(
        body_mass=jnp.asarray(model.body_mass), body_ipos=jnp.asarray(model.body_ipos),
        body_inertia=jnp.asarray(model.body_inertia), geom_friction=jnp.asarray(model.geom_friction),
        geom_solref=jnp.asarray(model.geom_solref), kp=jnp.asarray(kp, jnp.float32),
        kd=jnp.asarray(kd, jnp.float32), next_push_time_s=jnp.float32(jnp.inf),
        push_force_end_s=jnp.float32(0.0), push_force=jnp.zeros(3, jnp.float32),
    )


def sample(
    key: jax.Array, model, groups: BodyGroups, kp: np.ndarray, kd: np.ndarray, cfg: RandomizationConfig,
    pushes_enabled: bool = True,
) -> Randomization:
    """Sample one env's parameters around the model's nominal values."""
    k = jax.random.split(key, 10)
    nom = nominal(model, kp, kd)
    mass = nom.body_mass
    mass = mass.at[groups.base].add(_u(k[0], cfg.base_mass_add_kg))
    waist = np.asarray(groups.waist)
    legs = np.asarray(groups.legs)
    mass = mass.at[waist].multiply(_u(k[1], cfg.waist_mass_scale, waist.shape))
    mass = mass.at[legs].multiply(_u(k[2], cfg.leg_mass_scale, legs.shape))
    com = nom.body_ipos.at[groups.base].add(
        _u(k[3], (-cfg.base_com_offset_m, cfg.base_com_offset_m), (3,)))
    inertia = nom.body_inertia.at[groups.base].multiply(_u(k[4], cfg.base_inertia_scale))
    friction = nom.geom_friction.at[:, 0].set(_u(k[5], cfg.friction))
    solref = nom.geom_solref.at[:, 1].set(1.0 - _u(k[6], cfg.restitution))
    first_push = _u(k[9], cfg.push_interval_s) if pushes_enabled else jnp.float32(jnp.inf)
    return nom.replace(
        body_mass=mass, body_ipos=com, body_inertia=inertia, geom_friction=friction, geom_solref=solref,
        kp=nom.kp * _u(k[7], cfg.kp_scale, (rc.NUM_JOINTS,)),
        kd=nom.kd * _u(k[8], cfg.kd_scale, (rc.NUM_JOINTS,)),
        next_push_time_s=jnp.float32(first_push),
    )


def for_episode(
    key: jax.Array, model, groups: BodyGroups, kp: np.ndarray, kd: np.ndarray, cfg: RandomizationConfig, *,
    enabled: bool, pushes_enabled: bool, nominal_where: jnp.ndarray,
) -> Randomization:
    """A new episode's parameters: :func:`sample` when ``enabled``, the :func:`nominal` ones where
    ``nominal_where`` (a traced bool: the eval's fixed episodes) or when not ``enabled``."""
    if not enabled:
        return nominal(model, kp, kd)
    dr = sample(key, model, groups, kp, kd, cfg, pushes_enabled=pushes_enabled)
    nom = nominal(model, kp, kd)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(nominal_where, a, b), nom, dr)


def push_step(
    key: jax.Array, dr: Randomization, time_s: jnp.ndarray, qvel: jnp.ndarray, cfg: RandomizationConfig
) -> tuple[Randomization, jnp.ndarray, jnp.ndarray]:
    """Advance the push schedule at episode time ``time_s``.

    Returns (new dr, qvel with the base velocity kick when a push fires, xfrc force (3,) on the base now).
    """
    fire = time_s >= dr.next_push_time_s
    k1, k2, k3 = jax.random.split(key, 3)
    kick = _u(k1, (-cfg.push_velocity_m_s, cfg.push_velocity_m_s), (2,))
    force_xy = _u(k2, (-cfg.push_force_n, cfg.push_force_n), (2,))
    qvel = qvel.at[0:2].add(jnp.where(fire, kick, 0.0))
    dr = dr.replace(
        next_push_time_s=jnp.where(fire, time_s + _u(k3, cfg.push_interval_s), dr.next_push_time_s),
        push_force_end_s=jnp.where(fire, time_s + cfg.push_force_duration_s, dr.push_force_end_s),
        push_force=jnp.where(fire, jnp.concatenate([force_xy, jnp.zeros(1)]), dr.push_force),
    )
    force = jnp.where(time_s < dr.push_force_end_s, dr.push_force, 0.0)
    return dr, qvel, force
