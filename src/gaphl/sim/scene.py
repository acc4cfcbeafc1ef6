"""The simulated world: the robot + a pit-floor plane + K terrain collision slots, and per-env slot updates.

A terrain tile has ``terrain.MAX_BOXES`` (260) boxes, far too many to collide against every step in MJX
(collision and solver cost grow with robot geoms x terrain geoms). The MJX model therefore holds only
``num_slots`` (K, default ``DEFAULT_NUM_SLOTS``) box geoms named ``terrain_slot_<i>``; each env keeps its full
box list in its state and, every control step, copies the K boxes nearest to its feet into the slots:

    slot_pos, slot_size = scene.select_slots(terrain, query_xy, num_slots)   # per env, (K, 3) each
    mjx_model_env = scene.apply_slots(mjx_model, slot_pos, slot_size)        # inside the per-env vmapped step
    data = mjx.step(mjx_model_env, data)                                     # x decimation

Inside ``jax.vmap`` over envs the updated model fields (geom_pos, geom_size, geom_rbound, geom_aabb) become
batched automatically; everything else stays shared. Box-to-box edges of one tile are exact (no overlaps),
and the slots move only between control steps, when no box far from the feet can be in contact.

Geom layout (fixed, checked by :func:`load_scene`): geom 0 is ``pit_floor`` (a plane at
``terrain.PIT_FLOOR_Z_M``, the bottom of gaps and of the void between stepping stones), geoms
``1 .. K`` are the slots, then the robot's geoms. Terrain geoms are in geom group
``constants.GEOM_GROUP_TERRAIN`` with contype=1, conaffinity=2; the robot's collision geoms have contype=2,
conaffinity=1, so terrain never collides with terrain and the robot never with itself. Unused slots hold
parked boxes (50 m below the floor). Terrain geoms use the material ``terrain`` (``mjx.ray`` needs a model
with materials; see ``gaphl.perception.camera``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from gaphl.core.rotations import array_module
from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc

DEFAULT_NUM_SLOTS = 8
FLOOR_GEOM_NAME = "pit_floor"
FLOOR_GEOM_ID = 0
FIRST_SLOT_GEOM_ID = 1
TERRAIN_MATERIAL = "terrain"


def slot_geom_name(i: int) -> str:
    return f"terrain_slot_{i}"


def build_scene_xml(robot_xml: str, num_slots: int = DEFAULT_NUM_SLOTS, floor_collides: bool = True,
                    max_contact_points: int | None = None, max_geom_pairs: int | None = None,
                    floor_z_m: float = T.PIT_FLOOR_Z_M, leg_condim: int = 3,
                    unlimited_joints: tuple[str, ...] = (), solver_iterations: int | None = None,
                    ls_iterations: int | None = None) -> str:
    """Robot MJCF text -> scene MJCF text with the pit-floor plane, ``num_slots`` terrain slots and a light.

    Args:
      robot_xml: the robot's MJCF (no floor; any plane in its worldbody is rejected).
      num_slots: K >= 0 box slots, parked until :func:`apply_slots` fills them.
      floor_collides: False gives the pit floor contype=conaffinity=0 (no plane contacts: a robot that falls
        into a gap falls through; the env terminates on base height anyway). Benchmarked in
        results/bench/physics.md.
      max_contact_points / max_geom_pairs: MJX culling options written as ``<custom><numeric>`` (None: off).
      floor_z_m: height of the floor plane; 0 with ``num_slots=0`` is the plane-only model of flat-ground
        training (``EnvConfig.plane_only``: the robot's only collision partner is the plane).
      leg_condim: contact dimension of the thigh/shin capsules (3 = with friction, 1 = frictionless: 1 row per
        contact instead of 4; they only carry the undesired-contact penalty and stop a knee passing a step).
      unlimited_joints: joints whose hard range limit is dropped (no constraint row; the env's
        joint_pos_limits penalty still punishes leaving the soft range).
      solver_iterations / ls_iterations: ``<option iterations / ls_iterations>`` (None: the robot model's).
    """
    if num_slots < 0:
        raise ValueError(f"num_slots must be >= 0, got {num_slots}")
    root = ET.fromstring(robot_xml)
    world = root.find("worldbody")
    if world is None:
        raise ValueError("robot MJCF has no <worldbody>; pass the robot model (gaphl.sim.robot.robot_xml())")
    for g in world.findall("geom"):
        if g.get("type") == "plane":
            raise ValueError(f"robot MJCF already has a floor plane ({g.get('name')!r}); pass the robot-only "
                             "model (gaphl.sim.robot.robot_xml()), the scene adds its own floor")
    asset = root.find("asset")
    if asset is None:
        asset = ET.Element("asset")
        root.insert(list(root).index(world), asset)
    ET.SubElement(asset, "material", name=TERRAIN_MATERIAL, rgba="0.45 0.5 0.55 1")

    collide = {"group": str(rc.GEOM_GROUP_TERRAIN), "contype": str(rc.TERRAIN_CONTYPE),
               "conaffinity": str(rc.TERRAIN_CONAFFINITY)}
    new = [ET.Element("light", name="sun", pos="0 0 6", dir="0 0 -1", directional="true")]
    floor = ET.Element("geom", name=FLOOR_GEOM_NAME, type="plane", size="0 0 0.05",
                       pos=f"0 0 {floor_z_m:g}", material=TERRAIN_MATERIAL, **collide)
    if not floor_collides:
        floor.set("contype", "0")
        floor.set("conaffinity", "0")
    new.append(floor)
    park = f"0 0 {T.PARK_Z_M:g}"
    h = f"{T.PARK_HALF_SIZE_M:g}"
    for i in range(num_slots):
        new.append(ET.Element("geom", name=slot_geom_name(i), type="box", pos=park, size=f"{h} {h} {h}",
                              material=TERRAIN_MATERIAL, **collide))
    for j, el in enumerate(new):
        world.insert(j, el)

    for g in root.iter("geom"):
        if g.get("name", "").endswith(("_thigh", "_shin")) and leg_condim != 3:
            g.set("condim", str(int(leg_condim)))
            g.set("priority", "1")  # a pair takes the condim of the higher-priority geom (else the max)
    unknown = set(unlimited_joints) - {j.get("name") for j in root.iter("joint")}
    if unknown:
        raise ValueError(f"unlimited_joints: no joints named {sorted(unknown)} in the robot MJCF")
    for j in root.iter("joint"):
        if j.get("name") in unlimited_joints:
            j.set("limited", "false")
    if solver_iterations is not None or ls_iterations is not None:
        opt = root.find("option")
        if opt is None:
            opt = ET.Element("option")
            root.insert(0, opt)
        if solver_iterations is not None:
            opt.set("iterations", str(int(solver_iterations)))
        if ls_iterations is not None:
            opt.set("ls_iterations", str(int(ls_iterations)))

    numerics = {"max_contact_points": max_contact_points, "max_geom_pairs": max_geom_pairs}
    if any(v is not None for v in numerics.values()):
        custom = root.find("custom")
        if custom is None:
            custom = ET.SubElement(root, "custom")
        for name, v in numerics.items():
            if v is not None:
                ET.SubElement(custom, "numeric", name=name, data=str(int(v)))
    return ET.tostring(root, encoding="unicode")


def check_scene_layout(mj_model: mujoco.MjModel, num_slots: int) -> None:
    """Raises if geom 0 is not the pit floor or geoms 1..K are not the slots (apply_slots relies on it)."""
    names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(1 + num_slots)]
    expected = [FLOOR_GEOM_NAME] + [slot_geom_name(i) for i in range(num_slots)]
    if names != expected:
        raise ValueError(f"scene geom layout {names} != {expected}; build the model with "
                         "scene.build_scene_xml")


def load_scene(num_slots: int = DEFAULT_NUM_SLOTS, robot_xml: str | None = None, floor_collides: bool = True,
               max_contact_points: int | None = None, max_geom_pairs: int | None = None,
               floor_z_m: float = T.PIT_FLOOR_Z_M, leg_condim: int = 3,
               unlimited_joints: tuple[str, ...] = (),
               solver_iterations: int | None = None, ls_iterations: int | None = None,
               joint_limit_timeconst_s: float | None = None,
               ) -> tuple[mujoco.MjModel, mjx.Model]:
    """Compiles the scene (the committed Oli model unless ``robot_xml`` is given) for MuJoCo and MJX;
    ``joint_limit_timeconst_s``: the solref time constant of every joint-range constraint (None: the model's,
    MuJoCo's default 0.02 s), set before MJX copies the model so both backends step the same stops."""
    if robot_xml is None:
        from gaphl.sim.robot import robot_xml as _robot_xml

        robot_xml = _robot_xml()
    xml = build_scene_xml(robot_xml, num_slots, floor_collides, max_contact_points, max_geom_pairs, floor_z_m,
                          leg_condim, unlimited_joints, solver_iterations, ls_iterations)
    mj_model = mujoco.MjModel.from_xml_string(xml)
    check_scene_layout(mj_model, num_slots)
    if joint_limit_timeconst_s is not None:
        mj_model.jnt_solref[mj_model.jnt_limited.astype(bool), 0] = joint_limit_timeconst_s
    return mj_model, mjx.put_model(mj_model)


def select_slots(terrain: T.Terrain, query_xy: jax.Array, num_slots: int) -> tuple[jax.Array, jax.Array]:
    """The ``num_slots`` boxes nearest (xy footprint distance) to any of the query points.

    Args:
      terrain: (M, 3) arrays (vmap for batches).
      query_xy: (P, 2) or (2,) world xy, typically the two feet (and the base).
      num_slots: K (static).
    Returns:
      slot_pos, slot_size: (K, 3) box centres and half-sizes, nearest first; parked boxes (distance inf)
      only fill slots when the terrain has fewer than K real boxes.
    """
    q = jnp.atleast_2d(query_xy)[:, None, :]  # (P, 1, 2)
    gap = jnp.maximum(jnp.abs(q - terrain.box_pos[None, :, :2]) - terrain.box_half_size[None, :, :2], 0.0)
    dist = jnp.min(jnp.linalg.norm(gap, axis=-1), axis=0)  # (M,)
    dist = jnp.where(T.is_parked(terrain), jnp.inf, dist)
    _, idx = jax.lax.top_k(-dist, num_slots)
    return terrain.box_pos[idx], terrain.box_half_size[idx]


SLOT_GEOM_FIELDS = ("geom_pos", "geom_size", "geom_rbound", "geom_aabb")
"""The model fields a slot update writes (:func:`slot_geom_fields`)."""


def slot_geom_fields(slot_pos, slot_size) -> tuple[slice, dict]:
    """(the slots' geom ids as a slice, {``SLOT_GEOM_FIELDS``: their K rows}) for K boxes (``(..., K, 3)``
    centres and half-sizes; numpy in -> numpy out, JAX in -> JAX out): what every model
    that steps the slots (MJX, a native MjModel, the native batch) writes."""
    xp = array_module(slot_pos, slot_size)
    k = slot_pos.shape[-2]
    return slice(FIRST_SLOT_GEOM_ID, FIRST_SLOT_GEOM_ID + k), {
        "geom_pos": slot_pos, "geom_size": slot_size, "geom_rbound": xp.linalg.norm(slot_size, axis=-1),
        # the local-frame box: centre 0, half-size
        "geom_aabb": xp.concatenate([xp.zeros_like(slot_size), slot_size], axis=-1),
    }


def apply_slots(mjx_model: mjx.Model, slot_pos: jax.Array, slot_size: jax.Array) -> mjx.Model:
    """Writes K boxes into the model's slots: geom_pos, geom_size and the derived geom_rbound, geom_aabb.

    slot_pos, slot_size: (K, 3) (K must equal the model's slot count). Call inside the per-env function;
    under vmap the four fields become per-env.
    """
    sl, fields = slot_geom_fields(slot_pos, slot_size)
    return mjx_model.replace(**{name: getattr(mjx_model, name).at[sl].set(v) for name, v in fields.items()})


def apply_slots_mj(mj_model: mujoco.MjModel, slot_pos: np.ndarray, slot_size: np.ndarray) -> None:
    """In-place numpy twin of :func:`apply_slots` for a native ``mujoco.MjModel`` (sim-to-sim, viewers)."""
    sl, fields = slot_geom_fields(np.asarray(slot_pos), np.asarray(slot_size))
    for name, v in fields.items():
        getattr(mj_model, name)[sl] = v


def terrain_boxes_xml(terrain: T.Terrain, name_prefix: str = "terrain_box") -> str:
    """MJCF ``<geom>`` lines for every non-parked box of a terrain (full-tile models for
    tests and figures)."""
    pos = np.asarray(terrain.box_pos)
    half = np.asarray(terrain.box_half_size)
    parked = np.asarray(T.is_parked(terrain))
    lines = []
    for i in np.nonzero(~parked)[0]:
        p, h = pos[i], half[i]
        lines.append(
            f'<geom name="{name_prefix}_{i}" type="box" pos="{p[0]:.9g} {p[1]:.9g} {p[2]:.9g}" '
            f'size="{h[0]:.9g} {h[1]:.9g} {h[2]:.9g}" group="{rc.GEOM_GROUP_TERRAIN}" '
            f'contype="{rc.TERRAIN_CONTYPE}" conaffinity="{rc.TERRAIN_CONAFFINITY}" '
            f'material="{TERRAIN_MATERIAL}"/>'
        )
    return "\n".join(lines)


def full_terrain_scene_xml(robot_xml: str, terrain: T.Terrain) -> str:
    """Robot + pit floor + *every* box of ``terrain`` as static geoms (native MuJoCo reference, no slots)."""
    xml = build_scene_xml(robot_xml, num_slots=0)
    root = ET.fromstring(xml)
    world = root.find("worldbody")
    boxes = ET.fromstring(f"<w>{terrain_boxes_xml(terrain)}</w>")
    for j, g in enumerate(list(boxes)):
        world.insert(2 + j, g)
    return ET.tostring(root, encoding="unicode")
