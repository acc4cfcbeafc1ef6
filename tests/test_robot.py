"""Robot model: structure, mass, height, mirror maps, PD law, standing in MuJoCo and MJX."""

import mujoco
import numpy as np
import pytest

from gaphl.sim.robot import constants as rc
from gaphl.sim.robot import model, pd_torque, robot_xml, robot_xml_path, standalone_scene_xml


@pytest.fixture(scope="module")
def scene():
    return mujoco.MjModel.from_xml_string(standalone_scene_xml())


def _standing_data(m):
    d = mujoco.MjData(m)
    d.qpos[2] = rc.STANDING_BASE_HEIGHT_M
    d.qpos[7:] = rc.DEFAULT_POSE_RAD
    mujoco.mj_forward(m, d)
    return d


def test_committed_xml_matches_generator():
    assert robot_xml() == model.robot_xml(), "run `python -m gaphl.sim.robot.model` to regenerate oli.xml"
    assert robot_xml_path().name == "oli.xml"


def test_joints_actuators_and_order(scene):
    m = scene
    assert m.nu == 31 and m.njnt == 32 and m.nq == 7 + 31 and m.nv == 6 + 31
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert tuple(m.joint(i).name for i in range(1, 32)) == rc.JOINT_NAMES
    assert tuple(m.actuator(i).name for i in range(31)) == rc.JOINT_NAMES
    np.testing.assert_array_equal(m.actuator_trnid[:, 0], np.arange(1, 32))
    np.testing.assert_array_equal(m.jnt_qposadr[1:], np.arange(7, 38))
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], rc.TORQUE_LIMIT_NM)
    np.testing.assert_allclose(m.jnt_range[1:], rc.JOINT_RANGE_RAD, atol=1e-6)
    assert m.body(rc.BASE_BODY).id == 1 and m.opt.timestep == rc.PHYSICS_DT_S
    assert m.nmat >= 1


def test_mass_and_standing_height(scene):
    m = scene
    assert abs(m.body_subtreemass[1] - 55.0) < 0.5
    d = _standing_data(m)
    head = m.geom("head")
    head_top = d.geom_xpos[head.id][2] + head.size[0]
    sole_z = d.site_xpos[m.site("left_foot").id][2]
    assert abs((head_top - sole_z) - 1.65) < 0.02
    # Feet flat on the ground at STANDING_BASE_HEIGHT_M, soles level.
    for site in rc.FOOT_SITES:
        assert abs(d.site_xpos[m.site(site).id][2]) < 1e-3
        np.testing.assert_allclose(d.site_xmat[m.site(site).id].reshape(3, 3)[:, 2], [0, 0, 1], atol=1e-6)
    # The camera points straight down from DEPTH_CAMERA_HEIGHT_M.
    cam = m.site(rc.DEPTH_CAMERA_SITE).id
    np.testing.assert_allclose(d.site_xmat[cam].reshape(3, 3)[:, 2], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(d.site_xmat[cam].reshape(3, 3)[:, 0], [1, 0, 0], atol=1e-6)
    assert abs(d.site_xpos[cam][2] - rc.DEPTH_CAMERA_HEIGHT_M) < 1e-3
    assert np.all(rc.JOINT_RANGE_RAD[:,
                                     0] < rc.DEFAULT_POSE_RAD) and np.all(
                                         rc.DEFAULT_POSE_RAD < rc.JOINT_RANGE_RAD[:, 1])


def test_collision_filtering(scene):
    m = scene
    floor = m.geom("floor").id
    for g in range(m.ngeom):
        if g == floor:
            continue
        if m.geom_group[g] == rc.GEOM_GROUP_ROBOT_COLLISION:
            assert (m.geom_contype[g], m.geom_conaffinity[g]) == (2, 1)
            assert int(m.geom_type[g]) in (int(mujoco.mjtGeom.mjGEOM_SPHERE),
                                           int(mujoco.mjtGeom.mjGEOM_CAPSULE))
        else:
            assert m.geom_group[g] == rc.GEOM_GROUP_ROBOT_BODY
            assert (m.geom_contype[g], m.geom_conaffinity[g]) == (0, 0)
    # 4 foot spheres + thigh + shin per leg.
    assert int(np.sum(m.geom_group == rc.GEOM_GROUP_ROBOT_COLLISION)) == 12


def test_mirror_maps():
    perm = np.array(rc.MIRROR_PERMUTATION)
    sign = np.array(rc.MIRROR_SIGN, dtype=np.float32)
    q = np.random.default_rng(0).normal(size=31).astype(np.float32)
    once = sign * q[perm]
    np.testing.assert_array_equal(sign * once[perm], q)
    assert rc.JOINT_NAMES[perm[0]] == "right_hip_pitch" and sign[0] == 1 and sign[1] == -1 and sign[2] == -1
    assert sign[rc.JOINT_NAMES.index("waist_pitch")] == 1 and sign[rc.JOINT_NAMES.index("waist_yaw")] == -1
    np.testing.assert_allclose(sign * rc.DEFAULT_POSE_RAD[perm], rc.DEFAULT_POSE_RAD)
    mirrored_range = np.sort(sign[:, None] * rc.JOINT_RANGE_RAD[perm], axis=1)
    np.testing.assert_allclose(mirrored_range, rc.JOINT_RANGE_RAD)


def test_mirrored_pose_mirrors_the_body(scene):
    """Forward kinematics of the mirrored joint vector is the y-reflection of the original pose."""
    m = scene
    rng = np.random.default_rng(1)
    lo, hi = rc.JOINT_RANGE_RAD[:, 0], rc.JOINT_RANGE_RAD[:, 1]
    q = rng.uniform(lo, hi).astype(np.float64)
    d1, d2 = mujoco.MjData(m), mujoco.MjData(m)
    d1.qpos[:7] = d2.qpos[:7] = [0, 0, 1, 1, 0, 0, 0]
    d1.qpos[7:] = q
    d2.qpos[7:] = np.array(rc.MIRROR_SIGN) * q[np.array(rc.MIRROR_PERMUTATION)]
    mujoco.mj_kinematics(m, d1)
    mujoco.mj_kinematics(m, d2)
    for b in range(1, m.nbody):
        name = m.body(b).name
        other = name.replace("left_", "@").replace("right_", "left_").replace("@", "right_")
        expected = d1.xpos[m.body(other).id] * np.array([1, -1, 1])
        np.testing.assert_allclose(d2.xpos[b], expected, atol=1e-9, err_msg=name)


def test_pd_torque_hand_computed():
    tau = pd_torque(np.array([0.1, 0.0, 0.0]), np.array([1.0, 0.0, -2.0]), np.array([0.0, 1.0, 0.0]),
                    np.array([100.0, 100.0, 10.0]), np.array([2.0, 2.0, 1.0]), np.array([50.0, 50.0, 50.0]))
    # 100 * -0.1 - 2 * 1 = -12 ; 100 * 1 = 100 -> clipped to 50 ; -1 * -2 = 2
    np.testing.assert_allclose(tau, [-12.0, 50.0, 2.0])
    assert isinstance(tau, np.ndarray)


def _drift_native(m, seconds):
    d = _standing_data(m)
    z = []
    for _ in range(int(round(seconds / m.opt.timestep))):
        d.ctrl[:] = pd_torque(d.qpos[7:], d.qvel[6:], rc.DEFAULT_POSE_RAD, rc.KP_NM_PER_RAD,
                              rc.KD_NM_S_PER_RAD,
                              rc.TORQUE_LIMIT_NM)
        mujoco.mj_step(m, d)
        z.append(d.qpos[2])
    return np.abs(np.array(z) - rc.STANDING_BASE_HEIGHT_M).max(), d


def test_stands_5s_native(scene):
    drift, d = _drift_native(scene, 5.0)
    assert drift < 0.02, f"base height drift {drift:.4f} m"
    assert abs(d.qpos[0]) < 0.02 and abs(d.qpos[1]) < 0.02
    assert d.qpos[3] > 0.999  # upright: quaternion w close to 1


def test_mjx_put_model(scene):
    from mujoco import mjx

    mx = mjx.put_model(scene)
    assert mx.nu == 31 and mx.ngeom == scene.ngeom


@pytest.mark.slow  # one MJX jit of a 1000-step scan: ~35 s CPU, ~2 min wall on the shared 2-core box
def test_stands_5s_mjx(scene):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    mx = mjx.put_model(scene)
    d0 = mjx.put_data(scene, _standing_data(scene))
    q_target = jnp.asarray(rc.DEFAULT_POSE_RAD)
    kp, kd, tau_max = (jnp.asarray(a) for a in (rc.KP_NM_PER_RAD, rc.KD_NM_S_PER_RAD, rc.TORQUE_LIMIT_NM))

    def step(d, _):
        tau = pd_torque(d.qpos[7:], d.qvel[6:], q_target, kp, kd, tau_max)
        d = mjx.step(mx, d.replace(ctrl=tau))
        return d, d.qpos[:4]

    n_steps = int(round(5.0 / rc.PHYSICS_DT_S))
    d_end, traj = jax.jit(lambda d: jax.lax.scan(step, d, None, length=n_steps))(d0)
    traj = np.asarray(traj)
    assert np.all(np.isfinite(traj))
    drift = np.abs(traj[:, 2] - rc.STANDING_BASE_HEIGHT_M).max()
    assert drift < 0.02, f"MJX base height drift {drift:.4f} m"
    assert traj[-1, 3] > 0.999
    sensors = np.asarray(d_end.sensordata)
    gyro_adr = scene.sensor_adr[scene.sensor(rc.GYRO_SENSOR).id]
    acc_adr = scene.sensor_adr[scene.sensor(rc.ACCELEROMETER_SENSOR).id]
    assert np.abs(sensors[gyro_adr:gyro_adr + 3]).max() < 0.05
    assert abs(sensors[acc_adr + 2] - 9.81) < 0.3
