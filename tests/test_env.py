"""GaphlEnv: sizes, smoke on every terrain type, standing, mirror symmetry, curriculum, randomization ranges.

One session-scoped env (4 envs) compiles ``reset_from`` and ``step`` once; every env test reuses them.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.core import rotations
from gaphl.sim import env as env_lib
from gaphl.sim import mirror, randomize
from gaphl.sim import rewards as R
from gaphl.sim import terrain as T

N = 4


@pytest.fixture(scope="session")
def sim():
    env = env_lib.GaphlEnv(env_lib.default_config())
    reset_from = jax.jit(env.reset_from)
    step = jax.jit(env.step)
    return env, reset_from, step


def flat_batch(reset_from, command, key=0):
    tile = T.generate_tile(jax.random.PRNGKey(0), 0, 0)
    return reset_from(jax.random.split(jax.random.PRNGKey(key), N), 0, 0, tile.box_pos, tile.box_half_size,
                      jnp.asarray(command, jnp.float32), 0.0, True)


def test_observation_sizes(sim):
    env, reset_from, _ = sim
    state = flat_batch(reset_from, [0.0, 0.0, 0.0])
    assert env.observation_size == {
        "o_pro": (106,), "o_pro_noisy": (106,), "o_pri": (74,), "height_gt": (425,), "height_noisy": (425,),
        "o_his": (env_lib.HISTORY_LENGTH * 106,),
    }
    assert env.action_size == 32
    for key, shape in env.observation_size.items():
        assert state.obs[key].shape == (N, *shape), key
    # standing on flat ground at z = 0: the height map reads about -base height everywhere
    np.testing.assert_allclose(state.obs["height_gt"],
                               np.broadcast_to(-state.info["base_pos"][:, 2:3], (N, 425)), atol=1e-5)
    assert set(k for k in state.metrics if k.startswith("reward/")) == (
        {f"reward/{n}" for n in R.REWARD_TERMS} | {"reward/termination"})


@pytest.mark.parametrize("types", [(0, 1, 2, 3), (4, 5, 1, 2)])
def test_random_actions_200_steps_every_terrain_no_nan(sim, types):
    env, reset_from, step = sim
    zeros = jnp.zeros((T.MAX_BOXES, 3))
    state = reset_from(jax.random.split(jax.random.PRNGKey(1), N), jnp.asarray(types), 5, zeros, zeros,
                       jnp.zeros(3), 0.0, False)
    np.testing.assert_array_equal(state.info["terrain_type"], types)
    key = jax.random.PRNGKey(2)
    dones = 0.0
    for _ in range(200):
        key, k = jax.random.split(key)
        state = step(state, jax.random.uniform(k, (N, 32), minval=-1.0, maxval=1.0))
        dones += float(jnp.sum(state.done))
        for name, x in state.obs.items():
            assert bool(jnp.all(jnp.isfinite(x))), name
        assert bool(jnp.all(jnp.isfinite(state.reward)))
    assert bool(jnp.all(state.info["terrain_type"] == jnp.asarray(types)))  # type persists across resets
    assert dones > 0  # full-range random actions fall within 200 steps: the resets above were exercised


def test_zero_action_stands_for_2_s(sim):
    env, reset_from, step = sim
    state = flat_batch(reset_from, [0.0, 0.0, 0.0])
    z0 = np.asarray(state.info["base_pos"][:, 2])
    for _ in range(100):  # 2 s
        state = step(state, jnp.zeros((N, 32)))
        assert not bool(jnp.any(state.done))
    z = np.asarray(state.info["base_pos"][:, 2])
    assert np.all(z > z0 - 0.1), (z0, z)
    gravity = np.asarray(state.obs["o_pro"][:, mirror.O_PRO_SLICES["projected_gravity"]])
    assert np.all(gravity[:, 2] < -0.98)
    assert np.all(np.linalg.norm(np.asarray(state.info["base_pos"][:, :2]), axis=-1) < 0.1)
    # both feet loaded, about the robot's weight in total (55 kg)
    forces = np.asarray(state.obs["o_pri"][:, mirror.O_PRI_SLICES["foot_force"]]).reshape(N, 2, 3)
    np.testing.assert_allclose(forces[..., 2].sum(-1), 55.0 * 9.81, rtol=0.1)
    # measured safety values, whatever the reward scales: no knee/shin on the ground, hands ~0.4 m above it
    np.testing.assert_array_equal(state.metrics["measure/leg_contact_count"], 0.0)
    clearance = np.asarray(state.metrics["measure/body_clearance_m"])
    assert np.all((clearance > 0.2) & (clearance < 1.0)), clearance
    np.testing.assert_array_equal(env_lib.body_clearance_m(state.metrics), clearance)
    knee_down = {**state.metrics, "measure/leg_contact_count": jnp.ones(N)}
    np.testing.assert_array_equal(env_lib.body_clearance_m(knee_down), -1.0)


def test_mirrored_action_from_mirrored_state_gives_mirrored_state(sim):
    """Small actions (0.1 std): measured errors ~1e-5 (positions) and ~5e-4 rad/s (velocities). With 0.3-std
    random actions the contact dynamics diverge chaotically within a step, so the test keeps them small."""
    env, reset_from, step = sim
    state = flat_batch(reset_from, [0.5, 0.2, 0.3], key=3)
    key = jax.random.PRNGKey(4)
    for _ in range(10):
        key, k = jax.random.split(key)
        state = step(state, 0.1 * jax.random.normal(k, (N, 32)))
    one = jax.tree_util.tree_map(lambda x: x[0], state)
    twin = mirror.mirror_state(env, one)
    pair = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b, a, b]), one, twin)
    s = mirror.O_PRO_SLICES
    for _ in range(3):
        key, k = jax.random.split(key)
        a = 0.1 * jax.random.normal(k, (32,))
        actions = jnp.stack([a, mirror.mirror_action(a), a, mirror.mirror_action(a)])
        pair = step(pair, actions)
        assert not bool(jnp.any(pair.done))
        mirrored = mirror.mirror_obs({k_: pair.obs[k_][0] for k_ in ("o_pro", "o_pri", "height_gt")})
        got = pair.obs["o_pro"][1]
        for name, atol in (("command", 1e-6), ("projected_gravity", 1e-3), ("joint_pos_minus_default", 1e-3),
                           ("previous_action", 1e-6),
                           ("gait", 1e-5), ("base_ang_vel", 0.01), ("joint_vel", 0.02)):
            np.testing.assert_allclose(mirrored["o_pro"][s[name]], got[s[name]], atol=atol, err_msg=name)
        np.testing.assert_allclose(mirrored["height_gt"], pair.obs["height_gt"][1], atol=1e-2)
        sp = mirror.O_PRI_SLICES
        pri_a, pri_b = mirrored["o_pri"], pair.obs["o_pri"][1]
        np.testing.assert_allclose(pri_a[sp["foot_height"]], pri_b[sp["foot_height"]], atol=0.01)
    np.testing.assert_allclose(pair.info["base_pos"][1], pair.info["base_pos"][0] * jnp.array([1, -1, 1]),
                               atol=5e-3)


def test_curriculum_promotion_demotion():
    key = jax.random.PRNGKey(0)
    lvl = jnp.int32(3)
    up = env_lib.update_terrain_level(lvl, jnp.float32(4.5), jnp.float32(1.0), key, 20.0)
    assert int(up) == 4  # walked past half the 8 m tile
    down = env_lib.update_terrain_level(lvl, jnp.float32(3.0), jnp.float32(0.8), key, 20.0)
    assert int(down) == 2  # 3 m < 0.5 * 0.8 m/s * 20 s = 8 m
    stay = env_lib.update_terrain_level(lvl, jnp.float32(3.0), jnp.float32(0.2), key, 20.0)
    assert int(stay) == 3  # 3 m >= 0.5 * 0.2 * 20 = 2 m and < 4 m
    assert int(env_lib.update_terrain_level(jnp.int32(0), jnp.float32(0.0), jnp.float32(1.0), key, 20.0)) == 0
    top = jax.vmap(lambda k: env_lib.update_terrain_level(jnp.int32(9), jnp.float32(5.0), jnp.float32(1.0), k,
                                                          20.0))(
        jax.random.split(key, 64))
    # random level
    assert int(top.min()) >= 0 and int(top.max()) <= 9 and len(set(np.asarray(top).tolist())) > 3


def test_randomization_ranges():
    class M:  # the fields randomize reads, as a stand-in model
        body_mass = jnp.array([0.0, 7.0, 1.0, 2.0])
        body_ipos = jnp.zeros((4, 3))
        body_inertia = jnp.ones((4, 3))
        geom_friction = jnp.ones((3, 3))
        geom_solref = jnp.tile(jnp.array([0.02, 1.0]), (3, 1))

    groups = randomize.BodyGroups(base=1, waist=(2,), legs=(3,))
    cfg = randomize.RandomizationConfig()
    kp, kd = np.full(31, 100.0, np.float32), np.full(31, 2.0, np.float32)
    dr = jax.vmap(lambda k: randomize.sample(k, M, groups, kp, kd,
                                             cfg))(jax.random.split(jax.random.PRNGKey(0), 256))
    assert float(dr.body_mass[:, 1].min()) >= 6.0 and float(dr.body_mass[:, 1].max()) <= 10.0
    assert float(dr.body_mass[:, 2].min()) >= 0.9 and float(dr.body_mass[:, 3].max()) <= 2.2
    np.testing.assert_array_equal(dr.body_mass[:, 0], 0.0)
    assert float(jnp.abs(dr.body_ipos[:,
                                      1]).max()) <= 0.03 and float(jnp.abs(dr.body_ipos[:, 2]).max()) == 0.0
    f = dr.geom_friction[:, :, 0]
    assert float(f.min()) >= 0.4 and float(f.max()) <= 1.25
    assert bool(jnp.all(f == f[:, :1]))  # one coefficient per env on every geom
    assert float(dr.geom_solref[:, :, 1].min()) >= 0.7
    assert float(dr.kp.min()) >= 90.0 and float(dr.kp.max()) <= 110.0
    assert float(dr.next_push_time_s.min()) >= 5.0 and float(dr.next_push_time_s.max()) <= 10.0
    # a push fires once its time has come: velocity kick and a held force
    one = jax.tree_util.tree_map(lambda x: x[0], dr)
    new, qvel, force = randomize.push_step(jax.random.PRNGKey(1), one, one.next_push_time_s, jnp.zeros(6),
                                           cfg)
    assert float(jnp.abs(qvel[:2]).max()) > 0 and float(jnp.abs(qvel[:2]).max()) <= 0.5 and float(
        qvel[2]) == 0.0
    assert float(jnp.abs(force).max()) > 0 and float(new.next_push_time_s) >= float(
        one.next_push_time_s) + 5.0
    _, qvel2, force2 = randomize.push_step(jax.random.PRNGKey(2), new, one.next_push_time_s + 1.0,
                                           jnp.zeros(6), cfg)
    # force over after 0.2 s
    assert float(jnp.abs(qvel2).max()) == 0.0 and float(jnp.abs(force2).max()) == 0.0


def test_finalize_reward_clips_at_zero_then_adds_the_termination_penalty():
    cfg = env_lib.default_config()  # ctrl_dt 0.02 s, only_positive_rewards, termination_penalty -200
    r = R.finalize_reward(jnp.array([-0.3, 0.25, jnp.nan, -0.1]), jnp.array([False, False, False, True]), cfg)
    assert np.allclose(np.asarray(r), [0.0, 0.25, 0.0, -4.0])
    raw = dataclasses.replace(cfg, only_positive_rewards=False, reward_times_dt=False)
    r = R.finalize_reward(jnp.array([-0.3, -0.1]), jnp.array([False, True]), raw)
    assert np.allclose(np.asarray(r), [-0.3, -200.1])


def test_penalty_scale_multiplies_only_negative_terms_and_survives_resets(sim):
    """info["penalty_scale"] (written by the trainer's penalty curriculum) scales the
    negative-weight terms."""
    env, reset_from, step = sim
    state = flat_batch(reset_from, [0.5, 0.0, 0.0])
    np.testing.assert_array_equal(state.info["penalty_scale"], 1.0)  # eval / standalone default
    action = 0.3 * jax.random.normal(jax.random.PRNGKey(3), (N, 32))
    full = step(state, action)
    half = step(state.replace(info=env_lib.set_curriculum(state.info, "penalty_scale", 0.25)), action)
    for name, scale in env.scales.items():
        a, b = np.asarray(full.metrics[f"reward/{name}"]), np.asarray(half.metrics[f"reward/{name}"])
        np.testing.assert_allclose(b, a * (0.25 if scale < 0 else 1.0), rtol=1e-5, atol=1e-9, err_msg=name)
    assert float(jnp.sum(jnp.abs(full.metrics["reward/joint_vel_l2"]))) > 0  # the check above is not vacuous
    np.testing.assert_array_equal(half.info["penalty_scale"], 0.25)
    np.testing.assert_array_equal(half.metrics["penalty_scale"], 0.25)


def test_step_keeps_the_state_pytree_of_reset(sim):
    """A scan over env.step (the trainer's rollout) needs reset and step to return the same pytree, and a
    jitted block of steps called on its own output (stage 02's collection) compiles once only if every leaf
    keeps its type, weak typing included (a weak-typed ``reward/low_speed`` metric once cost stage 02 a
    second 56 s compile)."""
    env, _, _ = sim
    keys = jax.random.split(jax.random.PRNGKey(0), N)
    s0 = jax.eval_shape(env.reset, keys)
    s1 = jax.eval_shape(env.step, s0, jax.ShapeDtypeStruct((N, env.action_size), jnp.float32))
    assert jax.tree_util.tree_structure(s0) == jax.tree_util.tree_structure(s1)

    def types(tree):
        return {jax.tree_util.keystr(path): (x.shape, x.dtype, x.weak_type)
                for path, x in jax.tree_util.tree_leaves_with_path(tree)}

    t0, t1 = types(s0), types(s1)
    assert {k: (v, t1[k]) for k, v in t0.items() if t1[k] != v} == {}


def test_step_matches_the_golden_rollout(sim):
    """8 steps covering a fall, a timeout, a penalty scale and stairs reproduce the recorded rollout
    (tests/env_golden.py, recorded before the step was split into named steps)."""
    from tests import env_golden

    env, reset_from, step = sim
    got = env_golden.rollout(env, reset_from, step)
    want = dict(np.load(env_golden.GOLDEN_PATH))
    assert set(want) <= set(got)  # keys added since (MEASURE_METRICS) are checked by their own tests
    assert want["done"].sum() >= 2 and want["metrics/reward/termination"].min() < 0  # a fall and a timeout
    # per-quantity tolerances measured from float32 rounding (env_golden)
    env_golden.assert_matches(got, want)


def test_golden_tolerances_catch_a_small_behaviour_change(sim):
    """The golden tolerances are not vacuous: 1e-3 added to every action (0.25 mrad of
    joint target) fails them."""
    from tests import env_golden

    env, reset_from, step = sim
    want = dict(np.load(env_golden.GOLDEN_PATH))
    with pytest.raises(AssertionError):
        env_golden.assert_matches(env_golden.rollout(env, reset_from, step, action_offset=1e-3), want)


def test_every_golden_key_has_a_tolerance():
    from tests import env_golden

    for name in np.load(env_golden.GOLDEN_PATH):
        if name != "obs/o_pri":
            env_golden.tolerance(name)
    with pytest.raises(KeyError, match="no tolerance for 'obs/new_thing'"):
        env_golden.tolerance("obs/new_thing")


def test_curricula_are_named_terms_that_start_at_one():
    info = {"penalty_scale": jnp.ones(3), "curriculum_progress": jnp.ones(3), "other": 0}
    assert set(env_lib.CURRICULA) == {"penalty_scale", "curriculum_progress"}
    new = env_lib.set_curriculum(info, "curriculum_progress", 0.5)
    np.testing.assert_array_equal(env_lib.curriculum(new, "curriculum_progress"), [0.5, 0.5, 0.5])
    assert new["curriculum_progress"].dtype == jnp.float32 and info["curriculum_progress"][0] == 1.0
    with pytest.raises(KeyError, match="unknown env curriculum 'penalty'"):
        env_lib.curriculum(info, "penalty")


def test_joint_targets_by_hand():
    a = jnp.zeros((2, 32)).at[:, 0].set(1.0).at[:, 31].set(5.0)  # the gait entry never moves a joint
    q = env_lib.joint_targets(a, jnp.full(31, 0.1), 0.25)
    np.testing.assert_allclose(q[:, 0], 0.35, rtol=1e-6)
    np.testing.assert_allclose(q[:, 1:], 0.1, rtol=1e-6)
    assert q.shape == (2, 31)


def test_a_joint_past_its_hard_stop_terminates_only_when_asked():
    """``terminate_past_joint_stop``: more than JOINT_STOP_MARGIN_RAD past a hard stop ends the episode (stage
    04's joint-limit failure); off (the paper's preset) it does not, and nothing else changes."""
    from types import SimpleNamespace

    from gaphl.sim import terminations

    def measured(overshoot_rad):  # standing, upright, nothing at the terrain: only the stop can end it
        return SimpleNamespace(body_clearance_m=jnp.ones(10), base_height=jnp.float32(0.84),
                               gravity=jnp.array([0.0, 0.0, -1.0]), finite=jnp.bool_(True),
                               joint_stop_overshoot_rad=jnp.float32(overshoot_rad),
                               leg_contact_count=jnp.float32(0.0), torque_saturation_steps=jnp.int32(0))

    info = {"step_count": jnp.int32(3)}
    margin = terminations.JOINT_STOP_MARGIN_RAD
    on = env_lib.GaphlEnv.__new__(env_lib.GaphlEnv)
    on.cfg = dataclasses.replace(env_lib.default_config(), terminate_past_joint_stop=True)
    off = env_lib.GaphlEnv.__new__(env_lib.GaphlEnv)
    off.cfg = env_lib.default_config()
    assert not off.cfg.terminate_past_joint_stop
    assert bool(on._terminate(measured(margin + 0.01), info)[0])
    assert not bool(on._terminate(measured(margin - 0.01), info)[0])
    assert not bool(off._terminate(measured(margin + 0.5), info)[0])


def test_a_thigh_or_shin_at_the_terrain_terminates_only_when_asked():
    """``terminate_leg_contact``: one thigh/shin contact ends the episode (stage 04's leg body-contact
    failure); off (the paper's preset) it does not."""
    from types import SimpleNamespace

    def measured(leg_contacts):  # standing, upright, inside every range: only the leg contact can end it
        return SimpleNamespace(body_clearance_m=jnp.ones(10), base_height=jnp.float32(0.84),
                               gravity=jnp.array([0.0, 0.0, -1.0]), finite=jnp.bool_(True),
                               joint_stop_overshoot_rad=jnp.float32(0.0),
                               leg_contact_count=jnp.float32(leg_contacts),
                               torque_saturation_steps=jnp.int32(0))

    info = {"step_count": jnp.int32(3)}
    on = env_lib.GaphlEnv.__new__(env_lib.GaphlEnv)
    on.cfg = dataclasses.replace(env_lib.default_config(), terminate_leg_contact=True)
    off = env_lib.GaphlEnv.__new__(env_lib.GaphlEnv)
    off.cfg = env_lib.default_config()
    assert not off.cfg.terminate_leg_contact
    assert bool(on._terminate(measured(1), info)[0])
    assert not bool(on._terminate(measured(0), info)[0])
    assert not bool(off._terminate(measured(2), info)[0])


def test_a_joint_saturated_longer_than_half_a_second_terminates_only_when_asked():
    """``terminate_torque_saturation``: a saturation run of 26 control steps (0.52 s at 50 Hz) ends the
    episode, 25 (0.5 s) does not (stage 04's torque-limit failure); off (the paper's preset) no run does."""
    from types import SimpleNamespace

    def measured(run_steps):  # standing, upright, inside every range, no leg contact: only the run can end it
        return SimpleNamespace(body_clearance_m=jnp.ones(10), base_height=jnp.float32(0.84),
                               gravity=jnp.array([0.0, 0.0, -1.0]), finite=jnp.bool_(True),
                               joint_stop_overshoot_rad=jnp.float32(0.0), leg_contact_count=jnp.float32(0.0),
                               torque_saturation_steps=jnp.int32(run_steps))

    info = {"step_count": jnp.int32(30)}
    on = env_lib.GaphlEnv.__new__(env_lib.GaphlEnv)
    on.cfg = dataclasses.replace(env_lib.default_config(), terminate_torque_saturation=True)
    off = env_lib.GaphlEnv.__new__(env_lib.GaphlEnv)
    off.cfg = env_lib.default_config()
    assert not off.cfg.terminate_torque_saturation and on.cfg.ctrl_dt_s == 0.02
    assert bool(on._terminate(measured(26), info)[0])
    assert not bool(on._terminate(measured(25), info)[0])
    assert not bool(off._terminate(measured(200), info)[0])


def test_the_step_counts_the_torque_saturation_run(sim):
    """info["torque_saturation_steps"] starts at 0; standing still nothing saturates, and a hard action
    saturates some joint: the run is +1 per saturated step (the demand read off the PD law of the last
    physics step against its clipped torque), 0 otherwise."""
    env, reset_from, step = sim
    state = flat_batch(reset_from, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(state.info["torque_saturation_steps"], 0)
    state = step(state, jnp.zeros((N, env.action_size)))
    np.testing.assert_array_equal(state.info["torque_saturation_steps"], 0)
    hard = jnp.full((N, env.action_size), 8.0)  # 2 rad past default on every joint: the PD law saturates
    state = step(state, hard)
    np.testing.assert_array_equal(state.info["torque_saturation_steps"], 1)
    state = step(state, hard)
    np.testing.assert_array_equal(state.info["torque_saturation_steps"], 2)


def test_the_step_measures_the_share_past_a_hard_stop(sim):
    env, reset_from, step = sim
    state = flat_batch(reset_from, [0.0, 0.0, 0.0])
    assert "measure/past_joint_stop" in state.metrics
    state = step(state, jnp.zeros((N, env.action_size)))
    # standing: inside every range
    np.testing.assert_array_equal(state.metrics["measure/past_joint_stop"], 0.0)


def test_the_yaw_error_mean_is_an_ema_of_the_commanded_minus_the_world_yaw_rate(sim):
    """info["yaw_error_mean_rad_s"] starts at 0 and follows e_mean += dt / tau (w_cmd - w_z - e_mean), with
    w_z the world-z rate of the base (the free joint's angular velocity is in the body frame)."""
    env, reset_from, step = sim
    state = flat_batch(reset_from, [0.5, 0.0, 0.3])
    np.testing.assert_array_equal(state.info["yaw_error_mean_rad_s"], 0.0)
    alpha = env.cfg.ctrl_dt_s / env.cfg.yaw_error_filter_s
    action = 0.3 * jax.random.normal(jax.random.PRNGKey(5), (N, 32))
    want = np.zeros(N)
    for _ in range(2):
        state = step(state, action)
        quat = np.asarray(state.pipeline_state.qpos[:, 3:7])
        w_body = np.asarray(state.pipeline_state.qvel[:, 3:6])
        w_z = np.array([rotations.quat_rotate(q, w)[2] for q, w in zip(quat, w_body, strict=True)])
        want = want + alpha * (0.3 - w_z - want)
        np.testing.assert_allclose(state.info["yaw_error_mean_rad_s"], want, rtol=1e-4, atol=1e-6)
    assert np.abs(want).max() > 1e-3  # not vacuous
