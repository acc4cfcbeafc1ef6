"""PPO math (paper Section III-C/D): GAE, Gaussian log-prob / entropy / KL, the clipped surrogate and value
losses, the mirror loss, the acting path's action mean, the total PPO loss and the student's L_rec.

Pure functions of arrays (and a :class:`gaphl.rl.ppo.config.PPOConfig`); shapes in each docstring.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import flax
import jax
import jax.numpy as jnp
from brax.training import distribution
from brax.training.acme import running_statistics
from brax.training.agents.ppo.losses import compute_gae

from gaphl.rl import networks
from gaphl.rl.ppo.config import MirrorActionFn, MirrorObsFn, PPOConfig


# ----------------------------------------------------------------------------------------------
# Pure math
# ----------------------------------------------------------------------------------------------
def gae(rewards, values, bootstrap_value, termination, truncation, discount: float, gae_lambda: float):
    """GAE from Brax's ``compute_gae``. Inputs [T, B] (bootstrap [B]); returns (value targets vs, advantages).

    Advantages are the standard GAE ``A_t = vs_t - V_t = delta_t + gamma lambda (1 - d_t) A_{t+1}`` (rsl_rl);
    Brax's own second output, ``r_t + gamma vs_{t+1} - V_t``, would use lambda = 1 one step ahead.
    Truncated (timed-out) steps get A = 0 and vs = V (Brax's masking).
    """
    vs, _ = compute_gae(
        truncation=truncation, termination=termination, rewards=rewards, values=values,
        bootstrap_value=bootstrap_value, lambda_=gae_lambda, discount=discount,
    )
    return vs, jax.lax.stop_gradient(vs - values)


_DIST = distribution.NormalDistribution(event_size=1)  # event_size only sets param_size; unused here


def gaussian_log_prob(mean, log_std, action) -> jax.Array:
    """log N(action; mean, exp(log_std)) summed over the last axis. (..., A) -> (...)."""
    return _DIST.log_prob((mean, jnp.exp(log_std) * jnp.ones_like(mean)), action)


def gaussian_entropy(log_std, shape) -> jax.Array:
    """Entropy of a diagonal Gaussian, summed over actions, broadcast to ``shape[:-1]``."""
    scale = jnp.exp(log_std) * jnp.ones(shape)
    return jnp.sum(_DIST.create_dist((jnp.zeros(shape), scale)).entropy(), axis=-1)


def gaussian_kl(old_mean, old_log_std, new_mean, new_log_std) -> jax.Array:
    """KL(old || new) of diagonal Gaussians summed over the last axis (rsl_rl's formula).
    (..., A) -> (...)."""
    old_std = jnp.exp(old_log_std) * jnp.ones_like(old_mean)
    new_std = jnp.exp(new_log_std) * jnp.ones_like(new_mean)
    return jnp.sum(
        jnp.log(new_std / old_std + 1e-5)
        + (jnp.square(old_std) + jnp.square(old_mean - new_mean)) / (2.0 * jnp.square(new_std))
        - 0.5,
        axis=-1,
    )


def surrogate_loss(log_prob, old_log_prob, advantages, clip_epsilon: float) -> jax.Array:
    """PPO clipped surrogate, to minimize: ``-mean(min(r A, clip(r, 1-e, 1+e) A))``. Inputs (B,)."""
    ratio = jnp.exp(log_prob - old_log_prob)
    return -jnp.mean(jnp.minimum(ratio * advantages,
                                 jnp.clip(ratio, 1 - clip_epsilon, 1 + clip_epsilon) * advantages))


def clipped_value_loss(values, old_values, targets, clip_epsilon: float) -> jax.Array:
    """rsl_rl clipped value loss ``mean(max((v - R)^2, (v_old + clip(v - v_old) - R)^2))``. Inputs (B,)."""
    v_clipped = old_values + jnp.clip(values - old_values, -clip_epsilon, clip_epsilon)
    return jnp.mean(jnp.maximum(jnp.square(values - targets), jnp.square(v_clipped - targets)))


def mirror_loss(mean_fn: Callable[[Mapping], jax.Array], obs: Mapping, mirror_obs_fn: MirrorObsFn,
                mirror_action_fn: MirrorActionFn) -> jax.Array:
    """``mean ||mean_fn(mirror_obs(obs)) - mirror_action(mean_fn(obs))||^2`` (sum over actions, mean over
    batch).

    ``obs``: raw observation dict (B, D_k); ``mean_fn``: raw obs dict -> action mean (B, A). Zero for a
    policy that is equivariant under the mirror maps.
    """
    diff = mean_fn(mirror_obs_fn(obs)) - mirror_action_fn(mean_fn(obs))
    return jnp.mean(jnp.sum(jnp.square(diff), axis=-1))


@flax.struct.dataclass
class UpdateBatch:
    """Samples the PPO update consumes; leaves have a leading batch dim (B, ...)."""

    obs: dict  # raw observations
    action: jax.Array  # (B, A) sampled action
    old_mean: jax.Array  # (B, A) behaviour action mean
    old_log_prob: jax.Array  # (B,)
    old_value: jax.Array  # (B,)
    target: jax.Array  # (B,) GAE value target
    advantage: jax.Array  # (B,)
    is_student: jax.Array  # (B,) bool: the sample was collected by the student



def normalize_obs(normalizer, obs: Mapping, cfg: PPOConfig) -> dict:
    """Normalize the six observation keys with the running statistics (clipped to +-obs_clip)."""
    sel = {k: obs[k] for k in networks.ALL_OBS_KEYS}
    return running_statistics.normalize(sel, normalizer, max_abs_value=cfg.obs_clip)



# ----------------------------------------------------------------------------------------------
# Acting and losses
# ----------------------------------------------------------------------------------------------
def acting_mean(net_cfg, cfg: PPOConfig, params, nobs: Mapping, is_student: jax.Array,
                stop_student_grad: bool = True):
    """Action mean (B, A) of the acting path: student rows pi(z_S, o_pro_noisy), teacher rows pi(z_T, o_pro).

    With ``stop_student_grad`` z_S is a constant (PPO-S trains the head only); `baseline` has no teacher.
    """
    z_s = networks.student_latent(net_cfg, params, nobs)
    if not cfg.uses_teacher:
        return networks.head_mean(net_cfg, params, z_s, nobs["o_pro_noisy"])
    if stop_student_grad:
        z_s = jax.lax.stop_gradient(z_s)
    mean_s = networks.head_mean(net_cfg, params, z_s, nobs["o_pro_noisy"])
    mean_t = networks.teacher_mean(net_cfg, params, nobs)
    return jnp.where(is_student[..., None], mean_s, mean_t)


def ppo_loss(params, normalizer, batch: UpdateBatch, old_log_std: jax.Array, cfg: PPOConfig,
             net_cfg: networks.NetworkConfig, mirror_obs_fn: MirrorObsFn | None = None,
             mirror_action_fn: MirrorActionFn | None = None):
    """Total PPO loss of a minibatch: surrogate + c_v value - c_e entropy + w_mir mirror.

    ``old_log_std`` (A,) is the behaviour policy's log-std (state-independent). Returns
    (loss, aux dict with surrogate, value, entropy, mirror, kl); kl = mean KL(behaviour || current).
    """
    nobs = normalize_obs(normalizer, batch.obs, cfg)
    mean = acting_mean(net_cfg, cfg, params, nobs, batch.is_student)
    log_std = params["log_std"]
    log_prob = gaussian_log_prob(mean, log_std, batch.action)
    surrogate = surrogate_loss(log_prob, batch.old_log_prob, batch.advantage, cfg.clip_epsilon)
    v_loss = clipped_value_loss(networks.value(net_cfg, params, nobs), batch.old_value, batch.target,
                                cfg.clip_epsilon)
    entropy = jnp.mean(gaussian_entropy(log_std, mean.shape))
    if cfg.mirror_loss_weight > 0 and mirror_obs_fn is not None:
        def mean_fn(raw_obs):
            return acting_mean(net_cfg, cfg, params, normalize_obs(normalizer, raw_obs, cfg),
                               batch.is_student)

        m_loss = mirror_loss(mean_fn, batch.obs, mirror_obs_fn, mirror_action_fn)
    else:
        m_loss = jnp.float32(0.0)
    kl_rows = gaussian_kl(batch.old_mean, old_log_std, jax.lax.stop_gradient(mean),
                          jax.lax.stop_gradient(log_std))
    kl = jnp.mean(kl_rows)
    total = (surrogate + cfg.value_loss_coef * v_loss - cfg.entropy_coef * entropy
             + cfg.mirror_loss_weight * m_loss)
    # per acting path (NaN where the minibatch has no such rows): student rows also move with the student
    # encoder's L_rec updates, which the PPO learning rate does not control
    kl_teacher = _masked_mean(kl_rows, ~batch.is_student)
    kl_student = _masked_mean(kl_rows, batch.is_student)
    return total, {"surrogate": surrogate, "value": v_loss, "entropy": entropy, "mirror": m_loss, "kl": kl,
                   "kl_teacher": kl_teacher, "kl_student": kl_student}


def reconstruction_loss(params, normalizer, obs: Mapping, cfg: PPOConfig,
                        net_cfg: networks.NetworkConfig) -> jax.Array:
    """L_rec = mean over samples of ||stop_grad(z_T) - z_S||^2 (sum over latent dims). obs: raw (B, D_k)."""
    nobs = normalize_obs(normalizer, obs, cfg)
    z_t = jax.lax.stop_gradient(networks.teacher_latent(net_cfg, params, nobs))
    z_s = networks.student_latent(net_cfg, params, nobs)
    return jnp.mean(jnp.sum(jnp.square(z_t - z_s), axis=-1))


def _masked_mean(x, mask):
    n = jnp.sum(mask)
    return jnp.where(n > 0, jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(n, 1), jnp.nan)
