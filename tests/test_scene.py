"""Scene assembly, terrain-slot selection/application, and contact support on slot-selected stair treads."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from gaphl.sim import scene
from gaphl.sim import terrain as T
from gaphl.sim.robot import constants as rc

K = 8
BALL_RADIUS_M = 0.05

# A stand-in "robot": one free sphere with the robot's collision bits (the foot-support test needs no legs).
BALL_XML = f"""
<mujoco model="ball">
  <option timestep="0.005"/>
  <asset><material name="ball" rgba="1 0 0 1"/></asset>
  <worldbody>
    <body name="ball" pos="0 0 1">
      <freejoint/>
      <geom name="ball" type="sphere" size="{BALL_RADIUS_M}" mass="1" material="ball"
            contype="{rc.ROBOT_CONTYPE}" conaffinity="{rc.ROBOT_CONAFFINITY}" group="1"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_scene_layout_and_collision_bits():
    mj_model, _ = scene.load_scene(K)
    scene.check_scene_layout(mj_model, K)
    assert mj_model.geom_type[scene.FLOOR_GEOM_ID] == mujoco.mjtGeom.mjGEOM_PLANE
    assert mj_model.geom_pos[scene.FLOOR_GEOM_ID, 2] == pytest.approx(T.PIT_FLOOR_Z_M)
    slots = slice(scene.FIRST_SLOT_GEOM_ID, scene.FIRST_SLOT_GEOM_ID + K)
    assert (mj_model.geom_type[slots] == mujoco.mjtGeom.mjGEOM_BOX).all()
    assert (mj_model.geom_contype[: K + 1] == 1).all() and (mj_model.geom_conaffinity[: K + 1] == 2).all()
    assert (mj_model.geom_group[: K + 1] == rc.GEOM_GROUP_TERRAIN).all()
    assert mj_model.nmat >= 2 and mj_model.geom_matid[1] >= 0
    assert mj_model.nu == rc.NUM_JOINTS
    # nothing of the robot's collides with the robot
    robot = np.arange(K + 1, mj_model.ngeom)
    ct, ca = mj_model.geom_contype[robot], mj_model.geom_conaffinity[robot]
    assert not (ct[:, None] & ca[None, :]).any()
    # the parked slots start far below the floor
    assert (mj_model.geom_pos[slots, 2] == T.PARK_Z_M).all()


def test_build_scene_rejects_a_robot_with_its_own_floor():
    with_floor = BALL_XML.replace("<worldbody>", '<worldbody><geom name="ground" type="plane" size="1 1 1"/>')
    with pytest.raises(ValueError, match="floor plane"):
        scene.build_scene_xml(with_floor, K)
    xml = scene.build_scene_xml(BALL_XML, 3, floor_collides=False, max_contact_points=16)
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.geom_contype[0] == 0 and m.geom_conaffinity[0] == 0
    assert m.nnumeric == 1 and m.numeric_data[0] == 16


def test_select_slots_picks_nearest_boxes():
    ter = T.generate_tile(jax.random.PRNGKey(0), T.TERRAIN_TYPES.index("pyramid_stairs_down"), T.NUM_LEVELS
                          - 1)
    pos, size = scene.select_slots(ter, jnp.array([1.70, 0.0]), 3)
    # east strips of rings 2 (x 1.55..1.85, the point is on it), then rings 1 and 3 (both 0.15 m away)
    lo_x = np.asarray(pos[:, 0] - size[:, 0])
    assert lo_x[0] == pytest.approx(1.55, abs=1e-5)
    assert sorted(np.round(lo_x[1:], 4)) == [1.25, 1.85]
    top = np.asarray(pos[:, 2] + size[:, 2])
    assert top[0] == pytest.approx(4 * 0.23, abs=1e-5)
    np.testing.assert_allclose(sorted(top[1:]), [3 * 0.23, 5 * 0.23], atol=1e-5)
    # two query points: the boxes under each come first
    pos2, size2 = scene.select_slots(ter, jnp.array([[1.70, 0.0], [0.0, -3.5]]), 2)
    got = {tuple(round(float(v), 3) for v in p[:2] - s[:2]) for p, s in zip(pos2, size2, strict=True)}
    assert got == {(1.55, -1.55), (-4.0, -4.0)}  # ring-2 east strip; outer ring's south strip
    # never a parked box while real ones remain; flat has 5 real boxes, so K = 8 gets 3 parked ones last
    flat = T.generate_tile(jax.random.PRNGKey(0), 0, 0)
    pos3, _ = scene.select_slots(flat, jnp.zeros(2), 8)
    assert (np.asarray(pos3[:5, 2]) > T.PIT_FLOOR_Z_M).all() and (np.asarray(pos3[5:, 2]) == T.PARK_Z_M).all()


def test_apply_slots_matches_mujoco_compiled_fields():
    pos = np.array([[0.3, -0.2, -0.8], [1.0, 2.0, -1.5], [0.0, 0.0, T.PARK_Z_M]], np.float32)
    size = np.array([[0.5, 0.25, 1.2], [0.1, 3.0, 0.5], [0.01, 0.01, 0.01]], np.float32)
    mj_model = mujoco.MjModel.from_xml_string(scene.build_scene_xml(BALL_XML, 3))
    out = scene.apply_slots(mjx.put_model(mj_model), jnp.asarray(pos), jnp.asarray(size))
    # reference: the same boxes compiled by MuJoCo
    xml = scene.build_scene_xml(BALL_XML, 3)
    for i in range(3):
        xml = xml.replace(
            f'name="terrain_slot_{i}" type="box" pos="0 0 -50" size="0.01 0.01 0.01"',
            f'name="terrain_slot_{i}" type="box" pos="{pos[i, 0]:.9g} {pos[i, 1]:.9g} {pos[i, 2]:.9g}" '
            f'size="{size[i, 0]:.9g} {size[i, 1]:.9g} {size[i, 2]:.9g}"',
        )
    ref = mujoco.MjModel.from_xml_string(xml)
    sl = slice(1, 4)
    np.testing.assert_allclose(np.asarray(out.geom_pos[sl]), ref.geom_pos[sl], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out.geom_size[sl]), ref.geom_size[sl], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out.geom_rbound[sl]), ref.geom_rbound[sl], atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.geom_aabb[sl]), ref.geom_aabb[sl], atol=1e-6)
    # the numpy twin for native models writes the same values
    scene.apply_slots_mj(mj_model, pos, size)
    np.testing.assert_allclose(mj_model.geom_rbound[sl], ref.geom_rbound[sl], atol=1e-5)
    np.testing.assert_allclose(mj_model.geom_aabb[sl], ref.geom_aabb[sl], atol=1e-6)


@pytest.fixture(scope="session")
def ball_rollout():
    """jit(vmap) of a 1.2 s MJX rollout of the ball, re-selecting the K slots every 4 physics steps."""
    mj_model = mujoco.MjModel.from_xml_string(scene.build_scene_xml(BALL_XML, K))
    m = mjx.put_model(mj_model)

    def one_env(ter, start_xyz):
        d = mjx.make_data(m)
        d = d.replace(qpos=d.qpos.at[:3].set(start_xyz))

        def ctrl_step(d, _):
            slot_pos, slot_size = scene.select_slots(ter, d.qpos[None, :2], K)
            m_env = scene.apply_slots(m, slot_pos, slot_size)
            d = jax.lax.fori_loop(0, 4, lambda _, d: mjx.step(m_env, d), d)
            return d, d.qpos[2]

        _, z = jax.lax.scan(ctrl_step, d, None, length=60)
        return z

    return jax.jit(jax.vmap(one_env))


def test_sphere_rests_on_stair_tread_in_mjx_with_slot_selection(ball_rollout):
    hard = T.NUM_LEVELS - 1
    terrains = [
        T.generate_tile(jax.random.PRNGKey(0), T.TERRAIN_TYPES.index("pyramid_stairs_down"), hard),
        T.generate_tile(jax.random.PRNGKey(0), T.TERRAIN_TYPES.index("pyramid_stairs_up"), 0),
        T.generate_tile(jax.random.PRNGKey(0), T.TERRAIN_TYPES.index("gaps"), hard),
    ]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *terrains)
    # second tread (x 1.55..1.85) 5 cm from the riser up to the next tread; over a 0.55 m gap
    tread_z = np.array([4 * 0.23, -4 * 0.05, T.PIT_FLOOR_Z_M])
    start = jnp.array([[1.62, 0.0, tread_z[0] + 0.07], [-0.3, 1.62, tread_z[1] + 0.07], [1.27, 0.0, 0.07]])
    z = np.asarray(ball_rollout(batch, start))
    assert np.isfinite(z).all()
    np.testing.assert_allclose(z[:2, -1], tread_z[:2] + BALL_RADIUS_M, atol=3e-3)
    assert np.abs(np.diff(z[:2, -5:], axis=1)).max() < 1e-3  # at rest
    # the ball over the gap falls to the pit floor
    assert z[2, -1] == pytest.approx(T.PIT_FLOOR_Z_M + BALL_RADIUS_M, abs=3e-3)


def _native_stand(m, steps: int, kp, kd):
    """Native MuJoCo: the robot at the default pose held by PD for ``steps`` physics steps -> (qpos, ncon)."""
    import mujoco

    from gaphl.sim.robot import constants as rc
    from gaphl.sim.robot import pd_torque

    d = mujoco.MjData(m)
    jadr = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in rc.JOINT_NAMES]
    dadr = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in rc.JOINT_NAMES]
    d.qpos[2] = rc.STANDING_BASE_HEIGHT_M + 0.005
    d.qpos[3] = 1.0
    d.qpos[jadr] = rc.DEFAULT_POSE_RAD
    act_joint = [rc.JOINT_NAMES.index(m.joint(m.actuator_trnid[i, 0]).name) for i in range(m.nu)]
    for _ in range(steps):
        tau = pd_torque(d.qpos[jadr], d.qvel[dadr], rc.DEFAULT_POSE_RAD, kp, kd, rc.TORQUE_LIMIT_NM)
        d.ctrl[:] = tau[act_joint]
        mujoco.mj_step(m, d)
    return d.qpos.copy(), d.ncon


def test_plane_only_model_matches_slotted_model_on_flat_ground():
    """EnvConfig.plane_only (floor plane at z = 0, no slots) feels like 4 slots filled with the flat tile."""
    from gaphl.sim.robot import constants as rc

    plane, _ = scene.load_scene(num_slots=0, floor_collides=True, floor_z_m=0.0)
    tile = T.generate_tile(jax.random.PRNGKey(0), 0, 0)  # flat: one 8 x 8 m box, top at 0
    pos, half = (np.asarray(x) for x in scene.select_slots(tile, jnp.zeros((1, 2)), 4))
    import xml.etree.ElementTree as ET

    from gaphl.sim.robot import robot_xml

    root = ET.fromstring(scene.build_scene_xml(robot_xml(), num_slots=4, floor_collides=False))
    for i in range(4):
        g = root.find(f".//geom[@name='{scene.slot_geom_name(i)}']")
        g.set("pos", " ".join(f"{v:g}" for v in pos[i]))
        g.set("size", " ".join(f"{v:g}" for v in half[i]))
    slotted = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    kp, kd = rc.pd_gains("soft")
    q_plane, ncon_plane = _native_stand(plane, 400, kp, kd)
    q_slot, ncon_slot = _native_stand(slotted, 400, kp, kd)
    assert ncon_plane == ncon_slot > 0  # the same sole spheres touch the ground
    np.testing.assert_allclose(q_plane, q_slot, atol=2e-3)
    assert plane.ngeom == slotted.ngeom - 4


def test_row_cut_settings_shrink_the_solver_as_counted():
    """Constraint rows per setting (MJX sizes its solver by every candidate contact): pyramidal condim 3 = 4
    rows per contact, condim 1 = 1; each hard-limited joint 1 row. 4 slots x 12 robot collision geoms (4
    capsules with 2 box contacts each, 8 spheres) = 64 contacts."""
    legs_waist_free = tuple(rc.JOINT_NAMES[i] for i in rc.HEAD_JOINT_IDS + rc.ARM_JOINT_IDS)

    def sizes(**kw):
        _, mx = scene.load_scene(**kw)
        d = mjx.make_data(mx)
        return int(d._impl.contact.dist.shape[0]), int(d._impl.efc_J.shape[0])

    assert sizes(num_slots=4, floor_collides=False) == (64, 64 * 4 + 31)
    # thigh/shin capsules: 2 contacts per box each, 4 capsules x 4 slots = 32 contacts at 1 row instead of 4
    assert sizes(num_slots=4, floor_collides=False, leg_condim=1) == (64, 32 * 4 + 32 * 1 + 31)
    assert sizes(num_slots=4, floor_collides=False, leg_condim=1, unlimited_joints=legs_waist_free) == (
        64, 32 * 4 + 32 + 31 - 16)
    # the plane-only flat model: 8 capsule-plane + 8 sphere-plane contacts
    assert sizes(num_slots=0, floor_collides=True, floor_z_m=0.0) == (16, 16 * 4 + 31)
    assert sizes(num_slots=0, floor_collides=True, floor_z_m=0.0, leg_condim=1,
                 unlimited_joints=legs_waist_free) == (16, 8 * 4 + 8 + 15)


def test_frictionless_shin_still_touches_a_step():
    """leg_contact_condim=1: a shin pressed into a box still makes an active (dist < 0) contact, so the env's
    undesired-contact signal and termination still fire; the contact has 1 row (no friction)."""
    import xml.etree.ElementTree as ET

    from gaphl.sim.robot import robot_xml

    root = ET.fromstring(scene.build_scene_xml(robot_xml(), num_slots=1, floor_collides=False, leg_condim=1))
    m = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    d = mujoco.MjData(m)
    d.qpos[2] = rc.STANDING_BASE_HEIGHT_M
    d.qpos[3] = 1.0
    mujoco.mj_kinematics(m, d)
    shin = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "left_shin")
    g = scene.FIRST_SLOT_GEOM_ID
    m.geom_pos[g] = d.geom_xpos[shin]  # a 10 cm box around the middle of the left shin
    m.geom_size[g] = 0.05
    m.geom_rbound[g] = float(np.sqrt(3) * 0.05)
    mujoco.mj_forward(m, d)
    hits = [i for i in range(d.ncon) if shin in (d.contact[i].geom1, d.contact[i].geom2)]
    assert hits and all(d.contact[i].dist < 0 and d.contact[i].dim == 1 for i in hits)


def test_joint_limit_timeconst_sets_every_stop_for_both_backends_and_stiffens_it():
    """``joint_limit_timeconst_s`` writes the solref of the limited joints only (the free joint keeps its
    own), into the MJX model too; a static 60 Nm at the ankle-pitch stop (gravity off, the base held)
    holds the joint 0.049 rad past it at 0.02 s (MuJoCo's default) and 0.012 rad at 0.01 s (recipes.py)."""
    mj, mjx_model = scene.load_scene(num_slots=0, floor_collides=False, joint_limit_timeconst_s=0.01)
    limited = mj.jnt_limited.astype(bool)
    assert limited.sum() == len(rc.JOINT_NAMES) and np.all(mj.jnt_solref[limited, 0] == 0.01)
    assert np.all(mj.jnt_solref[~limited, 0] == 0.02)
    np.testing.assert_allclose(np.asarray(mjx_model.jnt_solref)[limited, 0], 0.01)

    def past_stop(timeconst_s):
        m, _ = scene.load_scene(num_slots=0, floor_collides=False, joint_limit_timeconst_s=timeconst_s)
        m.opt.gravity[:] = 0
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "right_ankle_pitch")
        d = mujoco.MjData(m)
        lo, adr = m.jnt_range[j, 0], m.jnt_qposadr[j]
        d.qpos[adr] = lo
        base = d.qpos[:7].copy()
        for _ in range(400):
            d.qfrc_applied[m.jnt_dofadr[j]] = -60.0
            mujoco.mj_step(m, d)
            d.qpos[:7], d.qvel[:6] = base, 0.0
        return lo - d.qpos[adr]

    assert past_stop(0.02) == pytest.approx(0.049, abs=0.004)
    assert past_stop(0.01) == pytest.approx(0.012, abs=0.002)
