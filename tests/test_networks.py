"""Networks: input sizes come from the observation shapes; latent and action sizes from the config."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from gaphl.rl import networks

CFG = networks.NetworkConfig(pri_encoder_hidden=(8,), pro_encoder_hidden=(8,), per_encoder_hidden=(8,),
                             pri_latent_dim=3, per_latent_dim=5, head_hidden=(8,), critic_hidden=(8,))


def _obs(batch=(2,), his=7 * 106):
    sizes = {"o_pro": 106, "o_pro_noisy": 106, "o_pri": 74, "height_gt": 425, "height_noisy": 425,
             "o_his": his}
    return {k: jnp.ones(batch + (d,)) for k, d in sizes.items()}


def test_input_sizes_inferred_from_observations():
    params = networks.init_params(CFG, _obs(his=3 * 106), jax.random.PRNGKey(0))
    assert params["student"]["pro"]["params"]["Dense_0"]["kernel"].shape == (3 * 106, 8)
    assert params["teacher"]["pri"]["params"]["Dense_0"]["kernel"].shape == (106 + 74, 8)
    assert params["head"]["params"]["Dense_0"]["kernel"].shape == (3 + 5 + 106, 8)
    assert params["critic"]["params"]["Dense_0"]["kernel"].shape == (106 + 74 + 425, 8)
    assert params["log_std"].shape == (32,) and float(params["log_std"][0]) == 0.0


def test_output_shapes_and_batch_dims():
    obs = _obs(batch=(4, 3))
    params = networks.init_params(CFG, obs, jax.random.PRNGKey(1))
    assert networks.teacher_latent(CFG, params, obs).shape == (4, 3, 8)
    assert networks.student_latent(CFG, params, obs).shape == (4, 3, 8)
    assert networks.student_mean(CFG, params, obs).shape == (4, 3, 32)
    assert networks.teacher_mean(CFG, params, obs).shape == (4, 3, 32)
    assert networks.value(CFG, params, obs).shape == (4, 3)


def test_student_ignores_privileged_inputs():
    obs = _obs()
    params = networks.init_params(CFG, obs, jax.random.PRNGKey(2))
    changed = {**obs, "o_pri": obs["o_pri"] * 5.0, "height_gt": obs["height_gt"] - 3.0,
               "o_pro": obs["o_pro"] * 0}
    assert jnp.array_equal(networks.student_mean(CFG, params, obs),
                           networks.student_mean(CFG, params, changed))
    assert not jnp.array_equal(networks.teacher_mean(CFG, params, obs),
                               networks.teacher_mean(CFG, params, changed))


def test_config_json_round_trip_and_unknown_keys():
    d = CFG.to_json_dict()
    assert networks.NetworkConfig.from_json_dict({k: list(v) if isinstance(v, tuple) else v
                                                  for k, v in d.items()}) == CFG
    with pytest.raises(ValueError, match="unknown keys"):
        networks.NetworkConfig.from_json_dict({**d, "dropout": 0.1})


def test_head_output_layer_init_scale():
    """The head's output kernel std is head_output_init_scale / sqrt(fan_in); other layers stay LeCun."""
    big = dataclasses.replace(CFG, head_hidden=(256,), head_output_init_scale=1.0)
    small = dataclasses.replace(big, head_output_init_scale=0.01)
    p_big = networks.init_params(big, _obs(), jax.random.PRNGKey(3))
    p_small = networks.init_params(small, _obs(), jax.random.PRNGKey(3))
    k_big = p_big["head"]["params"]["Dense_1"]["kernel"]
    k_small = p_small["head"]["params"]["Dense_1"]["kernel"]
    # truncated normal of std s/sqrt(256): the sample std of 256 x 32 draws is within 10 % of it
    assert float(jnp.std(k_big)) == pytest.approx(1.0 / 16.0, rel=0.1)
    assert float(jnp.std(k_small)) == pytest.approx(0.01 / 16.0, rel=0.1)
    assert jnp.array_equal(p_big["head"]["params"]["Dense_0"]["kernel"],
                           p_small["head"]["params"]["Dense_0"]["kernel"])
    assert jnp.array_equal(p_big["critic"]["params"]["Dense_1"]["kernel"],
                           p_small["critic"]["params"]["Dense_1"]["kernel"])
