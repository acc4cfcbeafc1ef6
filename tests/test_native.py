"""The native physics backend (``gaphl.sim.native``, ``mujoco.batch``) against MJX from the same states.

- The env's golden rollout (tests/env_golden.py: 4 envs on flat, stairs up, stairs down and gaps at level 5,
  a fall, a timeout with its reset, a penalty scale) on the native backend, held to the golden's own float32
  tolerances: positions, velocities, observations, every reward term, terminations. Measured native vs the
  MJX recording: qpos 9.1e-7, qvel 7.4e-5, foot force 0.054 N of 2 kN, rewards 9e-8 (MJX vs itself 3.0e-7,
  3.5e-5, 0.005 N). A 1 % change of one knee's gain fails it.
- The plane model (the walking recipes' physics) at the seam itself: 50 control steps of a scripted leg
  motion, each backend on its own trajectory (warm start included), within the tolerances below; a 1 % knee
  gain change fails them.
- A blown-up simulation ends its episode as terminated and is reset; the others go on.

One MJX env, the golden rollout's compiled reset and the native step are shared by the module; MJX's side
of the plane motion is a recording (``PLANE_GOLDEN_PATH``).
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from gaphl.rl import recipes
from gaphl.sim import env as env_lib
from gaphl.sim import native, physics
from gaphl.sim.robot import constants as rc
from tests import env_golden

LEFT_KNEE = rc.JOINT_NAMES.index("left_knee")
# the plane motion's tolerances over 50 control steps: native vs MJX measured 2.3e-6 (m, rad) and 1.8e-4 rad/s
# at most; a 1 % higher left-knee kp moves them by 3.3e-3 and 5.1e-2 (tolerances 43x / 28x the parity,
# 33x / 10x below the gain change)
PLANE_QPOS_ATOL, PLANE_QVEL_ATOL = 1e-4, 5e-3


@pytest.fixture(scope="module")
def golden_envs():
    mjx_env = env_lib.GaphlEnv(env_lib.default_config())
    native_env = env_lib.GaphlEnv(env_lib.default_config(), backend="native")
    return mjx_env, native_env, jax.jit(mjx_env.reset_from), jax.jit(native_env.step)


def with_knee_gain(physics_obj, factor: float):
    """The native backend's host step with the left knee's kp scaled (no recompile: the callback looks the
    method up at every call). Returns the original to restore."""
    original = physics_obj.host_step

    def scaled(state, fields, q_target, kp, kd, push_force):
        kp = np.array(kp)
        kp[:, LEFT_KNEE] *= factor
        return original(state, fields, q_target, kp, kd, push_force)

    physics_obj.host_step = scaled
    return original


def test_native_reproduces_the_golden_rollout(golden_envs):
    mjx_env, native_env, reset_from, native_step = golden_envs
    want = dict(np.load(env_golden.GOLDEN_PATH))
    got = env_golden.rollout(native_env, reset_from, native_step)
    assert want["done"].sum() >= 2  # the fall and the timeout, each reset
    env_golden.assert_matches(got, want)


def test_native_golden_parity_catches_a_one_percent_knee_gain(golden_envs):
    mjx_env, native_env, reset_from, native_step = golden_envs
    want = dict(np.load(env_golden.GOLDEN_PATH))
    original = with_knee_gain(native_env.physics, 1.01)
    try:
        got = env_golden.rollout(native_env, reset_from, native_step)
    finally:
        native_env.physics.host_step = original
    with pytest.raises(AssertionError):
        env_golden.assert_matches(got, want)


def test_a_blown_up_simulation_is_terminated_and_reset(golden_envs, tmp_path, monkeypatch, capfd):
    """NaN velocities in one env: MuJoCo would reset it to qpos0 silently; here its episode ends as
    terminated (the termination penalty is paid), it restarts finite, the fault is counted and reported, the
    other envs step on."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory
    mjx_env, native_env, reset_from, native_step = golden_envs
    zeros = jnp.zeros((env_golden.T.MAX_BOXES, 3))
    state = reset_from(jax.random.split(jax.random.PRNGKey(3), 4), 0, 0, zeros, zeros, jnp.zeros(3), 0.0,
                       False)
    data = state.pipeline_state
    state = state.replace(pipeline_state=data.replace(qvel=data.qvel.at[1].set(jnp.nan)))
    faults = native_env.physics.faults
    nxt = native_step(state, jnp.zeros((4, 32)))
    assert native_env.physics.faults == faults + 1
    assert nxt.done.tolist() == [0.0, 1.0, 0.0, 0.0]
    assert float(nxt.metrics["reward/termination"][1]) < 0 and np.isfinite(np.asarray(nxt.reward)).all()
    assert int(nxt.info["step_count"][1]) == 0 and np.isfinite(np.asarray(nxt.pipeline_state.qpos)).all()
    np.testing.assert_array_equal(np.asarray(nxt.info["step_count"]), [1, 0, 1, 1])
    assert "simulation(s) [1] blew up" in capfd.readouterr().err


PLANE_GOLDEN_PATH = env_golden.GOLDEN_PATH.parent / "plane_motion_mjx.npz"
"""MJX's side of the plane motion (qpos, qvel after each control step), recorded by ``python -m
tests.test_native --record`` (one MJX compile of the physics step: about 80 s of the suite's CPU if done at
every run). MJX drift is caught by the env's own golden test (tests/test_env.py); re-record with it."""


def plane_setup(backend: str = "native"):
    """(env, physics, start data, model fields) of the plane model: 2 envs standing 5 mm above the plane,
    the second 0.3 m forward with 2 kg more on the base; friction 0.7."""
    cfg = recipes.get("walk_flat_v2").env
    env = env_lib.GaphlEnv(cfg)
    phys = (native.NativePhysics(env.mj_model, env.mjx_model, env.ids, env.torque_limit, cfg.decimation)
            if backend == "native" else env.physics)
    n = 2
    qpos = jnp.broadcast_to(env._data0.qpos, (n, env.mj_model.nq))
    qpos = qpos.at[:, 2].set(rc.STANDING_BASE_HEIGHT_M + 0.005).at[1, 0].set(0.3)
    data = jax.jit(jax.vmap(lambda q: mjx.kinematics(env.mjx_model, env._data0.replace(qpos=q))))(qpos)
    m = env.mjx_model
    fields = physics.ModelFields(m.body_mass, m.body_ipos, m.body_inertia,
                                 m.geom_friction.at[:, 0].set(0.7), m.geom_solref,
                                 jnp.zeros((0, 3)), jnp.zeros((0, 3)))
    fields = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), fields)
    fields = fields._replace(body_mass=fields.body_mass.at[1, env.ids.base_body].add(2.0))
    return env, phys, data, fields


@pytest.fixture(scope="module")
def plane():
    env, nat, data, fields = plane_setup()
    recorded = np.load(PLANE_GOLDEN_PATH)
    return env, nat, data, fields, list(zip(recorded["qpos"], recorded["qvel"], strict=True))


def plane_motion(physics_step, env, data, fields, steps: int = 50):
    """(qpos, qvel) after each of ``steps`` control steps of a 1 Hz leg motion (0.3 rad on the hip pitches and
    knees) under the default gains; each call continues from its own output (warm start included)."""
    n = data.qpos.shape[0]
    kp, kd = (jnp.broadcast_to(jnp.asarray(g, jnp.float32), (n, rc.NUM_JOINTS)) for g in env_lib.rc.pd_gains(
        env.cfg.pd_gains))
    legs = np.zeros(rc.NUM_JOINTS, np.float32)
    legs[[rc.JOINT_NAMES.index(j) for j in ("left_hip_pitch", "left_knee", "right_hip_pitch",
                                           "right_knee")]] = (-0.3, 0.3, 0.3, -0.3)
    out = []
    for t in range(steps):
        q_target = env.default_pose + jnp.sin(2 * np.pi * t * env.cfg.ctrl_dt_s) * jnp.asarray(legs)
        inp = physics.PhysicsInput(data, fields, jnp.broadcast_to(q_target, (n, rc.NUM_JOINTS)), kp, kd,
                                   jnp.zeros((n, 3)))
        data = physics_step(inp).data
        out.append((np.asarray(data.qpos), np.asarray(data.qvel)))
    return out


def test_plane_scripted_motion_matches_mjx_for_50_steps(plane):
    env, nat, data, fields, want = plane
    got = plane_motion(nat.step, env, data, fields)
    for (gq, gv), (wq, wv) in zip(got, want, strict=True):
        np.testing.assert_allclose(gq, wq, atol=PLANE_QPOS_ATOL, rtol=0)
        np.testing.assert_allclose(gv, wv, atol=PLANE_QVEL_ATOL, rtol=0)
    assert np.abs(want[-1][0][:, 7:] - want[0][0][:, 7:]).max() > 0.1  # the legs really moved


def test_plane_parity_catches_a_one_percent_knee_gain(plane):
    env, nat, data, fields, want = plane
    original = with_knee_gain(nat, 1.01)
    try:
        got = plane_motion(nat.step, env, data, fields)
    finally:
        nat.host_step = original
    q_err = max(np.abs(g[0] - w[0]).max() for g, w in zip(got, want, strict=True))
    v_err = max(np.abs(g[1] - w[1]).max() for g, w in zip(got, want, strict=True))
    assert q_err > PLANE_QPOS_ATOL and v_err > PLANE_QVEL_ATOL


def test_foot_force_from_cfrc_ext_is_the_sum_of_its_contact_forces():
    """The env's foot force (``cfrc_ext`` of the foot body) equals the contact forces MuJoCo reports for that
    foot's contacts (``mj_contactForce``, rotated to the world, signed as the force on the foot)."""
    env = env_lib.GaphlEnv(dataclasses.replace(recipes.get("walk_flat_v2").env))
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env._data0.qpos)
    d.qpos[2] = rc.STANDING_BASE_HEIGHT_M - 0.01  # feet pressed into the plane
    for _ in range(3):
        mujoco.mj_step(m, d)
    want = np.zeros((2, 3))
    for i in range(d.ncon):
        c = d.contact[i]
        f6 = np.zeros(6)
        mujoco.mj_contactForce(m, d, i, f6)
        f_world = c.frame.reshape(3, 3).T @ f6[:3]  # force of geom1 on geom2, world
        for f, body in enumerate(env.ids.foot_bodies):
            want[f] += f_world * (int(m.geom_bodyid[c.geom2] == body) - int(m.geom_bodyid[c.geom1] == body))
    got, n_undesired = env_lib.contacts.contact_forces(jnp.asarray(d.cfrc_ext), env.ids.foot_bodies,
                                                      env.ids.undesired_bodies)
    assert want[:, 2].min() > 50.0  # both feet carry weight
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-3)
    assert float(n_undesired) == 0.0


def test_a_model_without_an_acceleration_sensor_is_refused():
    env = env_lib.GaphlEnv(recipes.get("walk_flat_v2").env)
    m = env.mj_model
    m2 = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body>"
                                        "</worldbody></mujoco>")
    native.require_cfrc_ext(m)
    with pytest.raises(ValueError, match="accelerometer"):
        native.require_cfrc_ext(m2)


def test_a_depth_frame_on_native_matches_mjx_within_a_millimetre(golden_envs):
    """Stage 02's camera (``camera.capture``) with the robot's rays through each backend (``mujoco.batch``'s
    ``ray`` vs ``mjx.ray``) from the same states: the noise-free frames agree within 1 mm (measured 7e-6 m),
    and the legs really occlude the ground in them (a quarter of the pixels)."""
    from gaphl.perception import camera

    mjx_env, native_env, reset_from, _ = golden_envs
    zeros = jnp.zeros((env_golden.T.MAX_BOXES, 3))
    state = reset_from(jax.random.split(jax.random.PRNGKey(5), 4), 0, 0, zeros, zeros, jnp.zeros(3), 0.0,
                       False)
    qpos = state.pipeline_state.qpos
    swing = {"left_hip_pitch": -0.6, "right_knee": 1.0, "left_knee": 0.4}
    for name, q in swing.items():
        qpos = qpos.at[:, 7 + rc.JOINT_NAMES.index(name)].add(q)
    qpos = qpos.at[1, 3:7].set(jnp.array([0.995, 0.03, -0.05, 0.08]))  # one base tilted (not normalized)
    data = state.pipeline_state.replace(qpos=qpos)
    terrain = env_golden.T.Terrain(state.info["box_pos"], state.info["box_half_size"])
    rig = camera.make_rig(mjx_env.mj_model)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)

    class NoRobot:
        def ray(self, data, pnt, vec, geomgroup, bodyexclude):
            return -jnp.ones(pnt.shape[:2])

    frames = {name: jax.jit(lambda d, t, k, p=p: camera.capture(rig, p, d, t, k))(data, terrain, keys)
              for name, p in (("mjx", mjx_env.physics), ("native", native_env.physics), ("none", NoRobot()))}
    want, got = np.asarray(frames["mjx"]["depth_clean_m"]), np.asarray(frames["native"]["depth_clean_m"])
    np.testing.assert_allclose(got, want, atol=1e-3, rtol=0)
    legs = np.abs(want - np.asarray(frames["none"]["depth_clean_m"])) > 0.05
    assert legs.mean(axis=(1, 2)).min() > 0.1  # in every env the legs hide some of the ground (measured 0.25)
    np.testing.assert_array_equal(frames["native"]["height_mask"], frames["mjx"]["height_mask"])


if __name__ == "__main__":
    import sys

    if "--record" not in sys.argv:
        sys.exit("usage: python -m tests.test_native --record  (writes the MJX side of the plane motion)")
    env, mjx_physics, data, fields = plane_setup("mjx")
    motion = plane_motion(jax.jit(mjx_physics.step), env, data, fields)
    np.savez_compressed(PLANE_GOLDEN_PATH, qpos=np.stack([q for q, _ in motion]),
                        qvel=np.stack([v for _, v in motion]))
    print(f"wrote {PLANE_GOLDEN_PATH}: {len(motion)} control steps of {data.qpos.shape[0]} envs")
