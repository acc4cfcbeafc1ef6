"""Teacher/student encoders, the shared policy head and the critic (Flax, ELU MLPs).

Paper Section III-D: ``z_T = (E_pri([o_pro, o_pri]), E_perT(height_gt))``,
``z_S = (E_pro(o_his), E_perS(height_noisy))``, ``a = pi(z, o_pro)`` for both agents (the student feeds
``o_pro_noisy``), and an asymmetric critic ``V([o_pro, o_pri, height_gt])``.

Input sizes are inferred from the observation arrays passed to :func:`init_params` (flax ``Dense``
infers its input width), so the networks follow the env's observation dict (keys in
``docs/architecture.md``). The policy is a plain Gaussian with a learned, state-independent
``log_std`` (rsl_rl style, no tanh squashing): the action mean is the deployable action.

Parameter tree (a plain dict, every leaf a float32 array)::

    {"teacher": {"pri": ..., "per": ...},   # E_pri, E_perT
     "student": {"pro": ..., "per": ...},   # E_pro, E_perS
     "head": ..., "critic": ..., "log_std": (ACTION_DIM,)}

All apply functions take *normalized* observations, batched over any leading dims ``(..., D)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# Observation keys each network reads (architecture.md "Environment observations").
TEACHER_KEYS = ("o_pro", "o_pri", "height_gt")
STUDENT_KEYS = ("o_his", "height_noisy", "o_pro_noisy")
CRITIC_KEYS = ("o_pro", "o_pri", "height_gt")
ALL_OBS_KEYS = ("o_pro", "o_pro_noisy", "o_pri", "height_gt", "height_noisy", "o_his")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Layer sizes of every network. Latent sizes are shared by teacher and student (z_T, z_S match)."""

    pri_encoder_hidden: tuple[int, ...] = (256, 128)
    """E_pri hidden layers on [o_pro, o_pri]."""
    pro_encoder_hidden: tuple[int, ...] = (512, 256)
    """E_pro hidden layers on o_his (the student's stand-in for E_pri)."""
    per_encoder_hidden: tuple[int, ...] = (256, 128)
    """E_perT / E_perS hidden layers on the 425-cell height map."""
    pri_latent_dim: int = 64
    """Output of E_pri and E_pro."""
    per_latent_dim: int = 64
    """Output of E_perT and E_perS."""
    head_hidden: tuple[int, ...] = (512, 256, 128)
    """Policy head hidden layers on [z, o_pro]."""
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    """Critic hidden layers on [o_pro, o_pri, height_gt]."""
    action_dim: int = 32
    """Action size (31 joint targets + gait frequency)."""
    init_noise_std: float = 1.0
    """Initial action std (log_std = log(init_noise_std))."""
    init_noise_std_upper_body: float = 0.0
    """Initial std of the waist, head and arm targets (robot.constants.UPPER_BODY_JOINT_IDS); 0:
    init_noise_std. The upper body carries no task, and its noise shakes the base (results/train/walk.md)."""
    head_output_init_scale: float = 0.01
    """Std multiplier of the policy head's output layer at init (CleanRL / Brax practice: initial actions ~ 0,
    i.e. the default pose, and the first Adam steps of the encoders barely move the action; 1.0 = LeCun)."""

    @property
    def latent_dim(self) -> int:
        return self.pri_latent_dim + self.per_latent_dim

    def to_json_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json_dict(cls, d: Mapping) -> NetworkConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"NetworkConfig: unknown keys {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


class MLP(nn.Module):
    """ELU MLP: hidden layers with ELU, linear output layer."""

    hidden: Sequence[int]
    out_dim: int
    out_init_scale: float = 1.0
    """Std multiplier of the output layer's LeCun-normal init."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.elu(nn.Dense(width)(x))
        init = nn.initializers.variance_scaling(self.out_init_scale ** 2, "fan_in", "truncated_normal")
        return nn.Dense(self.out_dim, kernel_init=init)(x)


def _modules(cfg: NetworkConfig) -> dict[str, MLP]:
    return {
        "pri": MLP(cfg.pri_encoder_hidden, cfg.pri_latent_dim),
        "pro": MLP(cfg.pro_encoder_hidden, cfg.pri_latent_dim),
        "per": MLP(cfg.per_encoder_hidden, cfg.per_latent_dim),
        "head": MLP(cfg.head_hidden, cfg.action_dim, cfg.head_output_init_scale),
        "critic": MLP(cfg.critic_hidden, 1),
    }


def init_params(cfg: NetworkConfig, obs: Mapping[str, jax.Array], key: jax.Array) -> dict:
    """Initialize all parameters; input widths come from ``obs[k].shape[-1]`` (obs may be batched)."""
    m = _modules(cfg)
    k = jax.random.split(key, 6)
    one = {name: jnp.zeros((obs[name].shape[-1],), jnp.float32) for name in ALL_OBS_KEYS}
    z = jnp.zeros((cfg.latent_dim,), jnp.float32)
    return {
        "teacher": {
            "pri": m["pri"].init(k[0], jnp.concatenate([one["o_pro"], one["o_pri"]])),
            "per": m["per"].init(k[1], one["height_gt"]),
        },
        "student": {
            "pro": m["pro"].init(k[2], one["o_his"]),
            "per": m["per"].init(k[3], one["height_noisy"]),
        },
        "head": m["head"].init(k[4], jnp.concatenate([z, one["o_pro"]])),
        "critic": m["critic"].init(k[5], jnp.concatenate([one[n] for n in CRITIC_KEYS])),
        "log_std": initial_log_std(cfg),
    }


def initial_log_std(cfg: NetworkConfig) -> jax.Array:
    """(action_dim,) log std at init: init_noise_std, upper-body joints init_noise_std_upper_body if > 0."""
    from gaphl.sim.robot import constants as rc

    std = np.full((cfg.action_dim,), cfg.init_noise_std, np.float32)
    if cfg.init_noise_std_upper_body > 0:
        std[list(rc.UPPER_BODY_JOINT_IDS)] = cfg.init_noise_std_upper_body
    return jnp.log(jnp.asarray(std))


def teacher_latent(cfg: NetworkConfig, params: Mapping, obs: Mapping[str, jax.Array]) -> jax.Array:
    """z_T (..., latent_dim) from normalized ``o_pro``, ``o_pri``, ``height_gt``."""
    m = _modules(cfg)
    p = params["teacher"]
    z_pri = m["pri"].apply(p["pri"], jnp.concatenate([obs["o_pro"], obs["o_pri"]], axis=-1))
    z_per = m["per"].apply(p["per"], obs["height_gt"])
    return jnp.concatenate([z_pri, z_per], axis=-1)


def student_latent(cfg: NetworkConfig, params: Mapping, obs: Mapping[str, jax.Array]) -> jax.Array:
    """z_S (..., latent_dim) from normalized ``o_his``, ``height_noisy``."""
    m = _modules(cfg)
    p = params["student"]
    return jnp.concatenate([m["pro"].apply(p["pro"], obs["o_his"]),
                            m["per"].apply(p["per"], obs["height_noisy"])], axis=-1)


def head_mean(cfg: NetworkConfig, params: Mapping, z: jax.Array, o_pro: jax.Array) -> jax.Array:
    """Action mean (..., action_dim) = pi(z, o_pro)."""
    return _modules(cfg)["head"].apply(params["head"], jnp.concatenate([z, o_pro], axis=-1))


def teacher_mean(cfg: NetworkConfig, params: Mapping, obs: Mapping[str, jax.Array]) -> jax.Array:
    """Teacher action mean (..., action_dim) = pi(z_T, o_pro)."""
    return head_mean(cfg, params, teacher_latent(cfg, params, obs), obs["o_pro"])


def student_mean(cfg: NetworkConfig, params: Mapping, obs: Mapping[str, jax.Array]) -> jax.Array:
    """Student (deployable) action mean (..., action_dim) = pi(z_S, o_pro_noisy)."""
    return head_mean(cfg, params, student_latent(cfg, params, obs), obs["o_pro_noisy"])


def value(cfg: NetworkConfig, params: Mapping, obs: Mapping[str, jax.Array]) -> jax.Array:
    """Critic value (...,) from normalized ``o_pro``, ``o_pri``, ``height_gt``."""
    x = jnp.concatenate([obs[n] for n in CRITIC_KEYS], axis=-1)
    return _modules(cfg)["critic"].apply(params["critic"], x)[..., 0]
