"""S-TS PPO: GAE and losses against hand-computed numbers, the switch gate, gradient
routing, mirror loss, resume."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fake_env import PointMassEnv, mirror_action, mirror_obs

from gaphl.rl import checkpoint, networks, ppo

SMALL_NET = networks.NetworkConfig(
    pri_encoder_hidden=(16,), pro_encoder_hidden=(16,), per_encoder_hidden=(16,), pri_latent_dim=4,
    per_latent_dim=4, head_hidden=(16,), critic_hidden=(16,),
)
SMALL_PPO = ppo.PPOConfig(method="sts", num_envs=8, normalizer_warmup_iterations=0, unroll_length=4,
                          num_epochs=2, num_minibatches=2,
                          gate_start_iteration=1000)


# ---------------------------------------------------------------- GAE and losses
def test_gae_matches_hand_computed_values():
    rewards = jnp.array([[1.0], [2.0], [3.0]])
    values = jnp.array([[0.5], [1.0], [1.5]])
    zeros = jnp.zeros((3, 1))
    # deltas 1.4, 2.35, 3.3; gamma*lambda = 0.45
    vs, adv = ppo.gae(rewards, values, jnp.array([2.0]), zeros, zeros, discount=0.9, gae_lambda=0.5)
    np.testing.assert_allclose(adv[:, 0], [3.12575, 3.835, 3.3], rtol=1e-6)
    np.testing.assert_allclose(vs[:, 0], [3.62575, 4.835, 4.8], rtol=1e-6)
    # termination at t=1: no bootstrap past it -> delta_1 = 2 - 1 = 1, A_0 = 1.4 + 0.45 * 1
    term = jnp.array([[0.0], [1.0], [0.0]])
    _, adv = ppo.gae(rewards, values, jnp.array([2.0]), term, zeros, discount=0.9, gae_lambda=0.5)
    np.testing.assert_allclose(adv[:, 0], [1.85, 1.0, 3.3], rtol=1e-6)
    # truncation at t=1: that step is masked (A = 0) and does not leak into A_0
    _, adv = ppo.gae(rewards, values, jnp.array([2.0]), zeros, term, discount=0.9, gae_lambda=0.5)
    np.testing.assert_allclose(adv[:, 0], [1.4, 0.0, 3.3], rtol=1e-6)


def test_surrogate_and_value_loss_hand_computed():
    log_prob = jnp.log(jnp.array([1.5, 0.5, 1.0]))
    # clipped ratio terms: min(1.5, 1.2) * 1 = 1.2; min(-0.5, -0.8) = -0.8; 1 * 2 = 2 -> mean 0.8
    assert float(ppo.surrogate_loss(log_prob, jnp.zeros(3), jnp.array([1.0, -1.0, 2.0]),
                                    0.2)) == pytest.approx(-0.8, rel=1e-6)
    # v=1, old .5 -> clipped .7: max(1, 1.69); v=0, old .5 -> clipped .3: max(0, .09) -> mean .89
    v = ppo.clipped_value_loss(jnp.array([1.0, 0.0]), jnp.array([0.5, 0.5]), jnp.array([2.0, 0.0]), 0.2)
    assert float(v) == pytest.approx(0.89, rel=1e-6)


def test_gaussian_log_prob_entropy_kl_hand_computed():
    lp = ppo.gaussian_log_prob(jnp.zeros((1, 2)), jnp.zeros(2), jnp.ones((1, 2)))
    assert float(lp[0]) == pytest.approx(2 * (-0.5 - 0.5 * math.log(2 * math.pi)), rel=1e-6)
    ent = ppo.gaussian_entropy(jnp.log(jnp.array([1.0, 2.0])), (3, 2))
    assert ent.shape == (3,)
    assert float(ent[0]) == pytest.approx(2 * (0.5 + 0.5 * math.log(2 * math.pi)) + math.log(2.0), rel=1e-6)
    kl = ppo.gaussian_kl(jnp.zeros((1, 1)), jnp.zeros(1), jnp.ones((1, 1)), jnp.log(jnp.array([2.0])))
    assert float(kl[0]) == pytest.approx(math.log(2.0) + 2.0 / 8.0 - 0.5, abs=1e-5)


def test_the_learning_rate_follows_the_teacher_rows_kl_when_asked():
    """lr_kl_rows="teacher": the teacher rows' KL (0.002 -> the rate rises) although the mean is 0.05; a
    minibatch without teacher rows (NaN) falls back to the mean; "all" and baseline follow the mean."""
    aux = {"kl": jnp.float32(0.05), "kl_teacher": jnp.float32(0.002), "kl_student": jnp.float32(0.2)}
    teacher = ppo.PPOConfig(lr_kl_rows="teacher")
    assert float(ppo.kl_for_learning_rate(aux, teacher)) == pytest.approx(0.002)
    assert float(ppo.adapt_learning_rate(1e-5, ppo.kl_for_learning_rate(aux, teacher), teacher)) == \
        pytest.approx(1.5e-5)
    assert float(ppo.kl_for_learning_rate({**aux, "kl_teacher": jnp.float32(jnp.nan)}, teacher)) == \
        pytest.approx(0.05)
    assert float(ppo.kl_for_learning_rate(aux, ppo.PPOConfig())) == pytest.approx(0.05)
    assert float(ppo.kl_for_learning_rate(aux, ppo.PPOConfig(lr_kl_rows="teacher", method="baseline"))) == \
        pytest.approx(0.05)
    with pytest.raises(ValueError):
        ppo.PPOConfig(lr_kl_rows="students")


def test_adaptive_learning_rate_follows_rsl_rl_rule():
    cfg = ppo.PPOConfig(num_envs=8, learning_rate=1e-3)
    assert float(ppo.adapt_learning_rate(1e-3, 0.03, cfg)) == pytest.approx(1e-3 / 1.5)
    assert float(ppo.adapt_learning_rate(1e-3, 0.001, cfg)) == pytest.approx(1.5e-3)
    assert float(ppo.adapt_learning_rate(1e-3, 0.01, cfg)) == pytest.approx(1e-3)
    assert float(ppo.adapt_learning_rate(1e-3, 0.0, cfg)) == pytest.approx(1e-3)  # kl == 0: unchanged
    assert float(ppo.adapt_learning_rate(1e-2, 0.0001, cfg)) == pytest.approx(1e-2)  # upper bound
    assert float(ppo.adapt_learning_rate(1e-5, 1.0, cfg)) == pytest.approx(1e-5)  # lower bound


# ---------------------------------------------------------------- switch gate
def test_gate_split_per_iteration():
    cfg = ppo.PPOConfig(method="sts", num_envs=8, gate_start_iteration=10, gate_ramp_iterations=10,
                        student_ratio_max=0.5)
    expected = {0: (0.0, 0), 9: (0.0, 0), 10: (0.0, 0), 15: (0.25, 2), 20: (0.5, 4), 100: (0.5, 4)}
    for k, (lam, n_s) in expected.items():
        assert float(ppo.student_ratio(k, cfg)) == pytest.approx(lam)
        mask = np.asarray(ppo.student_mask(k, cfg))
        assert mask.sum() == n_s
        assert not mask[: 8 - n_s].any() and mask[8 - n_s:].all()  # students take the tail
    assert ppo.num_teacher_only_envs(cfg) == 4
    # inside jit with a traced iteration
    assert int(jax.jit(lambda k: ppo.student_mask(k, cfg).sum())(jnp.int32(15))) == 2
    step = dataclasses.replace(cfg, gate_ramp_iterations=0)
    assert float(ppo.student_ratio(9, step)) == 0.0 and float(ppo.student_ratio(10, step)) == 0.5
    cts = dataclasses.replace(cfg, method="cts", cts_student_ratio=0.25)
    assert float(ppo.student_ratio(0, cts)) == 0.25 and int(ppo.student_mask(0, cts).sum()) == 2
    base = dataclasses.replace(cfg, method="baseline")
    assert int(ppo.student_mask(0, base).sum()) == 8 and ppo.num_teacher_only_envs(base) == 0


def test_config_rejects_unknown_method_and_bad_minibatches():
    with pytest.raises(ValueError, match="method"):
        ppo.PPOConfig(method="dagger", num_envs=8)
    with pytest.raises(ValueError, match="divisible"):
        ppo.PPOConfig(num_envs=5, unroll_length=3, num_minibatches=4)


# ---------------------------------------------------------------- gradient routing
@pytest.fixture(scope="module")
def env():
    return PointMassEnv()


@pytest.fixture(scope="module")
def init_state(env):
    return ppo.init_training_state(env, SMALL_PPO, SMALL_NET, jax.random.PRNGKey(0))


def _batch(state, is_student):
    obs = {k: v for k, v in state.env_state.obs.items()}
    n = obs["o_pro"].shape[0]
    key = jax.random.PRNGKey(3)
    obs = {k: v + 0.1 * jax.random.normal(jax.random.fold_in(key, i), v.shape)
           for i, (k, v) in enumerate(obs.items())}
    return ppo.UpdateBatch(
        obs=obs, action=jax.random.normal(key, (n, 32)), old_mean=jnp.zeros((n, 32)),
        old_log_prob=jnp.full((n,), -40.0),
        old_value=jnp.zeros(n), target=jnp.linspace(-1, 1, n), advantage=jnp.linspace(1, -0.5, n),
        is_student=is_student,
    )


def _norms(tree):
    return {k: float(optax_global_norm(v)) for k, v in tree.items()}


def optax_global_norm(t):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(t)))


@pytest.mark.parametrize("n_students", [0, 3])
def test_ppo_loss_never_trains_student_encoder_and_rec_trains_only_it(init_state, n_students):
    st = init_state
    mask = jnp.arange(8) >= 8 - n_students
    batch = _batch(st, mask)
    g_ppo = jax.grad(lambda p: ppo.ppo_loss(p, st.normalizer, batch, p["log_std"], SMALL_PPO, SMALL_NET,
                                            mirror_obs, mirror_action)[0])(st.params)
    n = _norms(g_ppo)
    assert n["student"] == 0.0
    assert n["teacher"] > 0 and n["head"] > 0 and n["critic"] > 0 and n["log_std"] > 0
    g_rec = jax.grad(lambda p: ppo.reconstruction_loss(p, st.normalizer, batch.obs, SMALL_PPO,
                                                       SMALL_NET))(st.params)
    n = _norms(g_rec)
    assert n["student"] > 0
    assert n["teacher"] == 0.0 and n["head"] == 0.0 and n["critic"] == 0.0 and n["log_std"] == 0.0


def test_baseline_ppo_trains_student_encoder(init_state):
    cfg = dataclasses.replace(SMALL_PPO, method="baseline")
    batch = _batch(init_state, jnp.ones(8, bool))
    g = jax.grad(lambda p: ppo.ppo_loss(p, init_state.normalizer, batch, p["log_std"], cfg,
                                        SMALL_NET)[0])(init_state.params)
    n = _norms(g)
    assert n["student"] > 0 and n["teacher"] == 0.0


@pytest.fixture(scope="module")
def train_fn(env):
    return jax.jit(ppo.make_train_iteration(env, SMALL_PPO, SMALL_NET, mirror_obs, mirror_action))


def _equal(a, b):
    return jax.tree_util.tree_all(jax.tree_util.tree_map(lambda x,
                                                         y: bool(np.array_equal(np.asarray(x),
                                                                                np.asarray(y))), a, b))


def test_update_with_lambda_zero_changes_student_only_through_rec(env, train_fn, init_state):
    new, metrics = train_fn(init_state)
    assert float(metrics["num_student_envs"]) == 0 and float(metrics["loss/reconstruction"]) > 0
    assert not _equal(new.params["teacher"], init_state.params["teacher"])
    assert not _equal(new.params["student"], init_state.params["student"])
    # The same iteration with the student learning rate at 0: L_rec is the only path into the student encoder.
    cfg0 = dataclasses.replace(SMALL_PPO, student_learning_rate=0.0)
    new0, _ = jax.jit(ppo.make_train_iteration(env, cfg0, SMALL_NET, mirror_obs, mirror_action))(init_state)
    assert _equal(new0.params["student"], init_state.params["student"])
    assert _equal(new0.params["teacher"],
                  new.params["teacher"]) and _equal(new0.params["head"], new.params["head"])


# ---------------------------------------------------------------- mirror loss
def test_mirror_loss_zero_for_symmetric_and_hand_value_for_asymmetric(init_state):
    obs = {k: v[:4] for k, v in init_state.env_state.obs.items()}
    obs["o_pro"] = obs["o_pro"].at[:, 0].set(1.0)

    def symmetric(o):  # a_0 invariant, a_1 odd in the mirrored coordinate (command y), rest 0
        a = jnp.zeros(o["o_pro"].shape[:-1] + (32,))
        return a.at[..., 0].set(o["o_pro"][...,
                                           0] + o["height_gt"].sum(-1)).at[...,
                                                                           1].set(3.0 * o["o_pro"][..., 1])

    assert float(ppo.mirror_loss(symmetric, obs, mirror_obs, mirror_action)) == pytest.approx(0.0, abs=1e-6)

    def asymmetric(o):  # a_1 = o_pro_0 (invariant input into an odd output): diff = 2 * o_pro_0 = 2
        return jnp.zeros(o["o_pro"].shape[:-1] + (32,)).at[..., 1].set(o["o_pro"][..., 0])

    assert float(ppo.mirror_loss(asymmetric, obs, mirror_obs, mirror_action)) == pytest.approx(4.0, rel=1e-6)


def test_mirror_loss_zero_for_symmetric_network(init_state):
    st = init_state
    head = jax.tree_util.tree_map(lambda x: x, st.params["head"])
    last = sorted(head["params"])[-1]
    bias = jnp.arange(32.0).at[1].set(0.0)  # mirror_action flips index 1 only -> symmetric bias
    head["params"][last] = {"kernel": jnp.zeros_like(head["params"][last]["kernel"]), "bias": bias}
    params = {**st.params, "head": head}
    batch = _batch(st, jnp.arange(8) >= 5)
    _, aux = ppo.ppo_loss(params, st.normalizer, batch, params["log_std"], SMALL_PPO, SMALL_NET, mirror_obs,
                          mirror_action)
    assert float(aux["mirror"]) == 0.0
    _, aux = ppo.ppo_loss(st.params, st.normalizer, batch, st.params["log_std"], SMALL_PPO, SMALL_NET,
                          mirror_obs, mirror_action)
    assert float(aux["mirror"]) > 0.0


# ---------------------------------------------------------------- resume
def test_resume_after_k_iterations_is_bit_identical(env, train_fn, init_state, tmp_path):
    straight = init_state
    for _ in range(3):
        straight, _ = train_fn(straight)
    part, _ = train_fn(init_state)
    path = checkpoint.save_training_state(tmp_path / "ckpt", part, 1)
    template = ppo.init_training_state(env, SMALL_PPO, SMALL_NET, jax.random.PRNGKey(42))
    resumed = checkpoint.restore_training_state(path, template)
    assert int(resumed.iteration) == 1
    for _ in range(2):
        resumed, _ = train_fn(resumed)
    assert int(resumed.iteration) == 3 and int(resumed.env_steps) == 3 * 8 * 4
    assert _equal(resumed.params, straight.params)
    assert _equal(resumed.ppo_opt_state, straight.ppo_opt_state)
    assert _equal(resumed.normalizer, straight.normalizer)
    assert _equal(resumed.env_state, straight.env_state)


def test_normalizer_warmup_iteration_changes_only_the_normalizer():
    """With one warm-up iteration, iteration 0 updates the observation statistics and nothing trainable."""
    import dataclasses

    cfg = dataclasses.replace(SMALL_PPO, normalizer_warmup_iterations=1)
    env = PointMassEnv()
    state = ppo.init_training_state(env, cfg, SMALL_NET, jax.random.PRNGKey(0))
    step = jax.jit(ppo.make_train_iteration(env, cfg, SMALL_NET, mirror_obs, mirror_action))
    new, _ = step(state)
    same = jax.tree_util.tree_map(lambda a, b: bool(jnp.all(a == b)), new.params, state.params)
    assert all(jax.tree_util.tree_leaves(same))
    assert int(new.normalizer.count) > int(state.normalizer.count)
    newer, _ = step(new)  # iteration 1 trains
    changed = jax.tree_util.tree_map(lambda a, b: bool(jnp.any(a != b)), newer.params["head"],
                                     new.params["head"])
    assert any(jax.tree_util.tree_leaves(changed))


def test_kl_diagnostics_first_minibatch_is_the_formula_bias_and_rows_split(init_state):
    """Before any update the rollout policy equals the current one: KL is only rsl_rl's log(. + 1e-5) bias,
    A x log(1 + 1e-5) = 32e-5 for A = 32. The per-path KLs average the rows of each acting path."""
    st = init_state
    n = 8
    mask = jnp.arange(n) >= n - 3
    batch = _batch(st, mask)
    nobs = ppo.normalize_obs(st.normalizer, batch.obs, SMALL_PPO)
    mean = ppo.acting_mean(SMALL_NET, SMALL_PPO, st.params, nobs, mask)
    batch = batch.replace(old_mean=mean)
    _, aux = ppo.ppo_loss(st.params, st.normalizer, batch, st.params["log_std"], SMALL_PPO, SMALL_NET)
    assert float(aux["kl"]) == pytest.approx(32 * math.log(1 + 1e-5), rel=1e-2)  # float32 log: 0.14 % off
    # shift the student rows' behaviour mean by 0.1 in every dim: their KL grows by 32 x 0.1^2 / (2 std^2)
    std = float(jnp.exp(st.params["log_std"][0]))
    shifted = batch.replace(old_mean=jnp.where(mask[:, None], mean + 0.1, mean))
    _, aux = ppo.ppo_loss(st.params, st.normalizer, shifted, st.params["log_std"], SMALL_PPO, SMALL_NET)
    bias = 32 * math.log(1 + 1e-5)
    assert float(aux["kl_teacher"]) == pytest.approx(bias, rel=1e-2)
    assert float(aux["kl_student"]) == pytest.approx(bias + 32 * 0.01 / (2 * std**2), rel=1e-3)
    assert float(aux["kl"]) == pytest.approx((5 * bias + 3 * float(aux["kl_student"])) / 8, rel=1e-3)


def test_train_iteration_reports_kl_diagnostics(train_fn, init_state):
    _, metrics = train_fn(init_state)
    for k in ("kl/first_minibatch", "kl/teacher_rows", "kl/student_rows", "penalty_scale"):
        assert k in metrics, k
    assert float(metrics["kl/first_minibatch"]) == pytest.approx(32 * math.log(1 + 1e-5), rel=1e-2)


def test_divergence_message_by_hand():
    assert ppo.divergence_message({"loss/total": 0.3, "params_finite": 1.0, "episode_return": None}) is None
    assert "loss/total = nan" in ppo.divergence_message({"loss/total": float("nan"), "params_finite": 1.0})
    # jsonable NaN
    assert "loss/total = None" in ppo.divergence_message({"loss/total": None, "params_finite": 1.0})
    assert "parameters" in ppo.divergence_message({"loss/total": 0.3, "params_finite": 0.0})


def test_train_iteration_flags_nan_parameters(train_fn, init_state):
    _, healthy = train_fn(init_state)
    assert float(healthy["params_finite"]) == 1.0 and ppo.divergence_message(jax.device_get(healthy)) is None
    head = jax.tree_util.tree_map(lambda x: x.at[(0,) * x.ndim].set(jnp.nan), init_state.params["head"])
    poisoned = init_state.replace(params={**init_state.params, "head": head})
    _, metrics = train_fn(poisoned)
    assert float(metrics["params_finite"]) == 0.0
    assert ppo.divergence_message(jax.device_get(metrics)) is not None


def test_train_iteration_compiles_once():
    """The state returned by the jitted iteration has the input's signature (no second compile); a Python
    float leaf (the normalizer's std_eps) used to make the second call compile the whole iteration again."""
    from tests import fake_env

    env, mo, ma = fake_env.make_env(num_envs=4)
    cfg = ppo.PPOConfig(num_envs=4, unroll_length=4, num_minibatches=2)
    net = networks.NetworkConfig(pri_encoder_hidden=(8,), pro_encoder_hidden=(8,), per_encoder_hidden=(8,),
                                 head_hidden=(8,), critic_hidden=(8,), pri_latent_dim=4, per_latent_dim=4)
    state = ppo.init_training_state(env, cfg, net, jax.random.PRNGKey(0))
    step = jax.jit(ppo.make_train_iteration(env, cfg, net, mo, ma))
    state, _ = step(state)
    state, _ = step(state)
    assert step._cache_size() == 1
