"""The env's id tables: every body, site, geom, joint and actuator index GaphlEnv reads, looked up by name in
the compiled scene once (numpy, never traced).

:func:`model_ids` builds a :class:`ModelIds` from an ``mujoco.MjModel`` and checks that each undesired-contact
geom has a body of its own (``contacts.contact_forces`` reads forces per body).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from gaphl.sim import randomize
from gaphl.sim.robot import constants as rc

BODY_CONTACT_GEOMS = (
    "torso", "head", "left_shoulder", "left_upper_arm", "left_forearm", "left_hand",
    "right_shoulder", "right_upper_arm", "right_forearm", "right_hand",
)
"""Geoms whose bounding sphere at the terrain terminates the episode (``env.MEASURE_METRICS``)."""
UNDESIRED_CONTACT_GEOMS = rc.LEG_CONTACT_GEOMS
"""Geoms whose terrain contacts count as undesired (``rewards.undesired_contacts``, a knee hitting a step)."""


@dataclass(frozen=True)
class ModelIds:
    """Indices into one compiled scene (arrays in canonical joint / [left, right] foot order)."""

    joint_qpos_adr: np.ndarray  # (31,) qpos address of each joint, rc.JOINT_NAMES order
    joint_dof_adr: np.ndarray  # (31,) qvel address of each joint
    actuator_joint_index: np.ndarray  # (nu,) ctrl[i] = torque of canonical joint actuator_joint_index[i]
    base_body: int  # rc.BASE_BODY
    foot_bodies: np.ndarray  # (2,) rc.FOOT_BODIES
    foot_sites: np.ndarray  # (2,) rc.FOOT_SITES
    body_contact_geoms: np.ndarray  # (10,) BODY_CONTACT_GEOMS
    body_contact_rbound_m: np.ndarray  # (10,) float32 bounding-sphere radius of each, m
    undesired_geoms: np.ndarray  # (4,) UNDESIRED_CONTACT_GEOMS
    undesired_bodies: np.ndarray  # (4,) their bodies
    body_groups: randomize.BodyGroups  # the randomized body groups


def model_ids(m: mujoco.MjModel) -> ModelIds:
    """The id tables of a scene (``scene.load_scene``); ValueError if an undesired-contact geom shares its
    body with another colliding geom."""

    def jid(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

    def gid(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

    act_joint = [m.actuator_trnid[i, 0] for i in range(m.nu)]
    foot_bodies = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in rc.FOOT_BODIES])
    body_contact_geoms = np.array([gid(n) for n in BODY_CONTACT_GEOMS])
    undesired_geoms = np.array([gid(n) for n in UNDESIRED_CONTACT_GEOMS])
    undesired_bodies = m.geom_bodyid[undesired_geoms]
    if len(set(undesired_bodies.tolist())) != len(undesired_bodies) or \
            any(np.sum((m.geom_bodyid == body) & (m.geom_contype > 0)) != 1 for body in undesired_bodies):
        raise ValueError(f"each of {UNDESIRED_CONTACT_GEOMS} must be the only colliding geom of its body "
                         "(the undesired-contact count reads the bodies' external forces)")
    return ModelIds(
        joint_qpos_adr=np.array([m.jnt_qposadr[jid(n)] for n in rc.JOINT_NAMES]),
        joint_dof_adr=np.array([m.jnt_dofadr[jid(n)] for n in rc.JOINT_NAMES]),
        actuator_joint_index=np.array([rc.JOINT_NAMES.index(m.joint(j).name) for j in act_joint]),
        base_body=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, rc.BASE_BODY),
        foot_bodies=foot_bodies,
        foot_sites=np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in rc.FOOT_SITES]),
        body_contact_geoms=body_contact_geoms,
        body_contact_rbound_m=np.asarray(m.geom_rbound[body_contact_geoms], np.float32),
        undesired_geoms=undesired_geoms, undesired_bodies=undesired_bodies,
        body_groups=randomize.BodyGroups.from_body_names([m.body(i).name for i in range(m.nbody)]),
    )


__all__ = ["BODY_CONTACT_GEOMS", "ModelIds", "UNDESIRED_CONTACT_GEOMS", "model_ids"]
