"""Training checkpoints (atomic, pruned) and self-describing policy folders."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gaphl.rl import checkpoint, networks

CFG = networks.NetworkConfig(pri_encoder_hidden=(8,), pro_encoder_hidden=(8,), per_encoder_hidden=(8,),
                             pri_latent_dim=3, per_latent_dim=5, head_hidden=(8,), critic_hidden=(8,))
SIZES = {"o_pro": 106, "o_pro_noisy": 106, "o_pri": 74, "height_gt": 425, "height_noisy": 425,
         "o_his": 2 * 106}


def _setup(method="sts"):
    key = jax.random.PRNGKey(0)
    obs = {k: jax.random.normal(jax.random.fold_in(key, i), (3, d)) for i, (k, d) in enumerate(SIZES.items())}
    params = networks.init_params(CFG, obs, key)
    mean = {k: np.full((d,), 0.5, np.float32) for k, d in SIZES.items()}
    std = {k: np.full((d,), 2.0, np.float32) for k, d in SIZES.items()}
    return obs, params, mean, std


def test_policy_round_trip_reproduces_student_and_teacher(tmp_path):
    obs, params, mean, std = _setup()
    folder = checkpoint.write_policy(tmp_path / "policies" / "sts", params, mean, std, CFG, "sts",
                                     obs_clip=10.0,
                                     extra={"iteration": 7})
    policy = checkpoint.load_policy(folder)
    assert policy.config["iteration"] == 7 and policy.config["history_length"] == 2
    nobs = {k: (v - 0.5) / 2.0 for k, v in obs.items()}
    np.testing.assert_allclose(policy.student(obs), networks.student_mean(CFG, params, nobs), atol=1e-6)
    np.testing.assert_allclose(policy.teacher(obs), networks.teacher_mean(CFG, params, nobs), atol=1e-6)
    direct = policy.student_from_normalized(nobs["o_his"], nobs["height_noisy"], nobs["o_pro_noisy"])
    np.testing.assert_allclose(direct, policy.student(obs), atol=1e-6)
    assert not any(p.name.startswith(".tmp") for p in (tmp_path / "policies").iterdir())


def test_baseline_policy_has_no_teacher(tmp_path):
    obs, params, mean, std = _setup()
    policy = checkpoint.load_policy(checkpoint.write_policy(tmp_path / "b", params, mean, std, CFG,
                                                            "baseline", 10.0))
    assert policy.student(obs).shape == (3, 32)
    with pytest.raises(ValueError, match="no teacher"):
        policy.teacher(obs)


def test_actor_takes_the_policy_numbers_as_an_argument(tmp_path):
    """Policy.actor: fn(arrays, obs) is student / teacher; two policies of one shape share the key (one
    compiled program in stage 04), and one jitted fn gives each policy its own actions."""
    obs, params, mean, std = _setup()
    a = checkpoint.load_policy(checkpoint.write_policy(tmp_path / "a", params, mean, std, CFG, "sts", 10.0))
    params_b = jax.tree_util.tree_map(lambda x: 1.5 * x, params)
    b = checkpoint.load_policy(checkpoint.write_policy(tmp_path / "b", params_b, mean, std, CFG, "cts", 10.0))
    key_a, fn, arrays_a = a.actor("student")
    key_b, _, arrays_b = b.actor("student")
    assert key_a == key_b and key_a != a.actor("teacher")[0]
    # weights as arguments, not constants XLA folds in: equal up to float32 rounding (measured 1.7e-9 on
    # actions of 1e-3, i.e. a few ulp)
    jitted, tol = jax.jit(fn), {"rtol": 1e-5, "atol": 1e-7}
    np.testing.assert_allclose(jitted(arrays_a, obs), jax.jit(a.student)(obs), **tol)
    np.testing.assert_allclose(jitted(arrays_b, obs), jax.jit(b.student)(obs), **tol)
    assert not np.allclose(a.student(obs), b.student(obs), **tol)  # the two really differ
    key_t, fn_t, arrays_t = a.actor("teacher")
    np.testing.assert_allclose(jax.jit(fn_t)(arrays_t, obs), jax.jit(a.teacher)(obs), **tol)
    baseline = checkpoint.load_policy(checkpoint.write_policy(tmp_path / "c", params, mean, std, CFG,
                                                              "baseline", 10.0))
    assert baseline.actor("student")[0] == key_a  # no teacher weights, but the student does not read them
    with pytest.raises(ValueError, match="no teacher"):
        baseline.actor("teacher")
    with pytest.raises(ValueError, match="student or teacher"):
        a.actor("critic")


def test_bad_policy_folders_fail_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="policy.json"):
        checkpoint.load_policy(tmp_path / "nothing")
    obs, params, mean, std = _setup()
    folder = checkpoint.write_policy(tmp_path / "p", params, mean, std, CFG, "sts", 10.0)
    (folder / "weights.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="weights.npz"):
        checkpoint.load_policy(folder)
    folder = checkpoint.write_policy(tmp_path / "q", params, mean, std, CFG, "sts", 10.0)
    cfg = json.loads((folder / "policy.json").read_text())
    cfg["network"]["head_hidden"] = [9]
    (folder / "policy.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="does not match"):
        checkpoint.load_policy(folder)
    bad = {**params, "log_std": params["log_std"].at[0].set(jnp.nan)}
    with pytest.raises(ValueError, match="NaN"):
        checkpoint.write_policy(tmp_path / "r", bad, mean, std, CFG, "sts", 10.0)


def test_training_checkpoints_are_atomic_and_pruned(tmp_path):
    state = {"w": jnp.arange(4.0), "it": jnp.int32(0)}
    for it in (1, 2, 3):
        checkpoint.save_training_state(tmp_path, {**state, "it": jnp.int32(it)}, it, keep=2)
    (tmp_path / ".tmp_iter_00000004_x").mkdir()  # an interrupted save is never picked up
    (tmp_path / "iter_00000009").mkdir()  # nor a folder without meta.json
    assert [p.name for p in checkpoint.list_checkpoints(tmp_path)] == ["iter_00000002", "iter_00000003"]
    restored = checkpoint.restore_training_state(checkpoint.latest_checkpoint(tmp_path), state)
    assert int(restored["it"]) == 3 and np.array_equal(restored["w"], np.arange(4.0))
    with pytest.raises(FileNotFoundError, match="not a complete"):
        checkpoint.restore_training_state(tmp_path / "iter_00000009", state)


def test_training_state_with_zero_size_leaves_round_trips(tmp_path):
    """MJX data carries zero-size arrays (``act`` without activations), which orbax refuses to write."""
    import jax.numpy as jnp

    from gaphl.rl import checkpoint

    state = {"act": jnp.zeros((8, 0)), "qpos": jnp.arange(6.0).reshape(2, 3), "it": jnp.int32(7)}
    path = checkpoint.save_training_state(tmp_path / "ckpt", state, iteration=7)
    template = {"act": jnp.zeros((8, 0)), "qpos": jnp.zeros((2, 3)), "it": jnp.int32(0)}
    restored = checkpoint.restore_training_state(path, template)
    assert restored["act"].shape == (8, 0)
    assert restored["qpos"].tolist() == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]] and int(restored["it"]) == 7


def test_warm_start_from_policy_and_transfer_round_trip(tmp_path):
    """A policy folder warm-starts a fresh TrainingState (networks, normalizer, counters); a transfer
    checkpoint restores everything but the env batch."""
    from gaphl.rl import ppo
    from tests import fake_env

    env, _, _ = fake_env.make_env(num_envs=4)
    cfg = ppo.PPOConfig(num_envs=4, unroll_length=4, num_minibatches=2)
    net = networks.NetworkConfig(pri_encoder_hidden=(8,), pro_encoder_hidden=(8,), per_encoder_hidden=(8,),
                                 head_hidden=(8,), critic_hidden=(8,), pri_latent_dim=4, per_latent_dim=4)
    trained = ppo.init_training_state(env, cfg, net, jax.random.PRNGKey(1))
    trained = trained.replace(iteration=jnp.int32(7), env_steps=jnp.int32(112),
                              curriculum_progress=jnp.float32(0.4))
    norm = trained.normalizer.replace(mean={k: v + 1.5 for k, v in trained.normalizer.mean.items()},
                                      std={k: v * 2.0 for k, v in trained.normalizer.std.items()})
    trained = trained.replace(normalizer=norm)
    folder = checkpoint.write_policy(tmp_path / "sts", trained.params, norm.mean, norm.std, net, "sts",
                                     cfg.obs_clip,
                                     extra={"iteration": 7, "env_steps": 112})
    fresh = ppo.init_training_state(env, cfg, net, jax.random.PRNGKey(2))
    warm = checkpoint.warm_start_from_policy(folder, fresh)
    for a, b in zip(jax.tree_util.tree_leaves(warm.params), jax.tree_util.tree_leaves(trained.params),
                    strict=True):
        np.testing.assert_allclose(a, b)
    k = next(iter(norm.mean))
    np.testing.assert_allclose(warm.normalizer.mean[k], norm.mean[k])
    np.testing.assert_allclose(warm.normalizer.std[k], norm.std[k])
    assert int(warm.iteration) == 7 and int(warm.env_steps) == 112
    # transfer checkpoint: all but the env batch, curriculum progress included
    checkpoint.save_transfer_state(tmp_path / "ck", trained, 7)
    back = checkpoint.restore_transfer_state(checkpoint.latest_transfer_checkpoint(tmp_path / "ck"), fresh)
    assert float(back.curriculum_progress) == pytest.approx(0.4) and int(back.iteration) == 7
    np.testing.assert_allclose(back.normalizer.mean[k], norm.mean[k])
    assert back.env_state is fresh.env_state


def test_the_transfer_checkpoint_carries_the_terrain_levels(tmp_path):
    """curriculum.npz beside the transfer state: every env's terrain type and level, read back as saved; none
    for an env without a terrain curriculum; a malformed file is an error naming it."""
    from types import SimpleNamespace

    from gaphl.rl.ppo import TrainingState

    info = {"terrain_type": jnp.array([1, 4, 4], jnp.int32), "terrain_level": jnp.array([0, 6, 9], jnp.int32)}
    state = SimpleNamespace(env_state=SimpleNamespace(info=info))
    np.testing.assert_array_equal(checkpoint.curriculum_arrays(state)["terrain_level"], [0, 6, 9])
    assert checkpoint.curriculum_arrays(SimpleNamespace(env_state=SimpleNamespace(info={}))) is None
    assert "env_state" in {f.name for f in dataclasses.fields(TrainingState)}
    path = checkpoint.save_training_state(tmp_path / "transfer", {"w": jnp.ones(2)}, 3,
                                          extra=checkpoint.curriculum_arrays(state))
    back = checkpoint.transfer_curriculum(path)
    np.testing.assert_array_equal(back["terrain_type"], [1, 4, 4])
    np.testing.assert_array_equal(back["terrain_level"], [0, 6, 9])
    assert checkpoint.transfer_curriculum(checkpoint.save_training_state(tmp_path / "t2", {"w": jnp.ones(2)},
                                                                         3)) is None  # older checkpoints
    np.savez(path / checkpoint.CURRICULUM_FILE, terrain_type=np.zeros(3, np.int32))
    with pytest.raises(ValueError, match="curriculum.npz: expected terrain_type and terrain_level"):
        checkpoint.transfer_curriculum(path)


def test_curriculum_rebuilt_from_logged_level_means():
    """By hand: types by i mod 3 over 12 envs -> 4 flat, 8 stairs-up envs; flat mean 1.5 -> two at 1, two at
    2; stairs-up 6.25 -> 2 of 8 at 7, six at 6 (the means come back exactly); a mean above the last level
    clips to 9; a type without a mean is an error."""
    from gaphl.sim import terrain as T

    out = checkpoint.curriculum_from_level_means(("flat", "pyramid_stairs_up", "pyramid_stairs_up"),
                                                 {"flat": 1.5, "pyramid_stairs_up": 6.25, "gaps": 3.0}, 12)
    flat, up = T.TERRAIN_TYPES.index("flat"), T.TERRAIN_TYPES.index("pyramid_stairs_up")
    np.testing.assert_array_equal(out["terrain_type"], [flat, up, up] * 4)
    assert out["terrain_type"].dtype == np.int32 and out["terrain_level"].dtype == np.int32
    assert sorted(out["terrain_level"][out["terrain_type"] == flat]) == [1, 1, 2, 2]
    assert sorted(out["terrain_level"][out["terrain_type"] == up]) == [6] * 6 + [7] * 2
    top = checkpoint.curriculum_from_level_means(("rough",), {"rough": 9.7}, 3)
    np.testing.assert_array_equal(top["terrain_level"], [9, 9, 9])
    with pytest.raises(ValueError, match=r"no mean level for \['gaps'\]"):
        checkpoint.curriculum_from_level_means(("flat", "gaps"), {"flat": 1.0}, 4)
