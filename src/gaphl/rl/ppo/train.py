"""Successive Teacher-Student PPO (paper Section III-C/D, Algorithm 1): GAE, losses, switch gate, train step.

Built from Brax's training building blocks (``compute_gae``, ``running_statistics``,
``distribution.NormalDistribution``) and an own loop, because brax 0.14.2's ``ppo.train`` does not run
on jax >= 0.10. One call of the jitted :func:`make_train_iteration` result is one PPO iteration:

    rollout (lax.scan over ``unroll_length`` env steps, teacher/student selected per env)
    -> GAE (update_batch) -> epochs (update_epochs, lax.scan) -> minibatches (lax.scan of minibatch_step)
    -> {PPO step (ppo_step), L_rec step (reconstruction_step)}
    -> observation-normalizer update (used from the next iteration on) -> metrics, curricula and gate.

Policy distribution: a plain Gaussian with a learned state-independent std (rsl_rl), no tanh; the
env scales/clips actions. Adaptive-KL learning rate as in rsl_rl: per minibatch the KL between the
behaviour policy and the current policy is measured and the PPO learning rate divided / multiplied by
1.5 when it is above ``2 * desired_kl`` / below ``desired_kl / 2`` (the KL of every row, or with
``lr_kl_rows="teacher"`` of the teacher-driven rows: :func:`kl_for_learning_rate`).

Methods (one trainer, ``PPOConfig.method``):

| method       | acting envs                             | PPO trains                          | L_rec |
| ------------ | --------------------------------------- | ----------------------------------- | ----- |
| `sts`        | teacher, then lambda_k N students (gate) | teacher enc + head + critic + std   | yes   |
| `cts`        | fixed `cts_student_ratio` from k = 0     | same as `sts`                       | yes   |
| `baseline`   | all student                              | student enc + head + critic + std   | no    |
| `sts_nogait` | as `sts` (env runs without gait action) | as `sts`                            | yes   |

Loss (per minibatch, means over all its samples, i.e. ``L_ppo-T + L_ppo-S`` with the expectation over
the joint buffer): teacher-driven samples use ``pi(z_T, o_pro)``, student-driven samples use
``pi(stop_grad(z_S), o_pro_noisy)``, so PPO never trains the student encoder (except in `baseline`).
``L_rec = mean ||stop_grad(z_T) - z_S||^2`` (summed over latent dims) trains only the student encoder,
with its own Adam optimizer and learning rate. The mirror loss
``mean ||mu(mirror_obs(o)) - mirror_action(mu(o))||^2`` on the acting path's action mean is added to
the PPO loss with weight ``mirror_loss_weight``.

Truncation follows Brax: ``compute_gae`` masks timed-out steps (no advantage, no value target).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics

from gaphl.rl import networks
from gaphl.rl.ppo.config import MirrorActionFn, MirrorObsFn, PPOConfig
from gaphl.rl.ppo.losses import (
    UpdateBatch,
    _masked_mean,
    acting_mean,
    gae,
    gaussian_log_prob,
    normalize_obs,
    ppo_loss,
    reconstruction_loss,
)
from gaphl.sim import rewards as R


# ----------------------------------------------------------------------------------------------
# Switch gate
# ----------------------------------------------------------------------------------------------
def student_ratio(iteration, cfg: PPOConfig, gate_start=None) -> jax.Array:
    """Student share lambda_k at ``iteration`` (scalar; works on Python ints and traced int32).

    `sts`/`sts_nogait`: 0 for k < gate_start, then ``max * clip((k - start) / ramp, 0, 1)``
    (a step to max at k = start when ramp = 0). `cts`: constant. `baseline`: 1. ``gate_start`` (traced int)
    replaces ``cfg.gate_start_iteration`` (the performance gate's opening iteration).
    """
    k = jnp.asarray(iteration, jnp.float32)
    if cfg.method == "cts":
        return jnp.float32(cfg.cts_student_ratio)
    if cfg.method == "baseline":
        return jnp.float32(1.0)
    start = jnp.asarray(cfg.gate_start_iteration if gate_start is None else gate_start, jnp.float32)
    if cfg.gate_ramp_iterations > 0:
        frac = jnp.clip((k - start) / cfg.gate_ramp_iterations, 0.0, 1.0)
    else:
        frac = (k >= start).astype(jnp.float32)
    return jnp.float32(cfg.student_ratio_max) * frac


def num_student_envs(ratio, num_envs: int) -> jax.Array:
    """round(lambda N) as int32 (round half to even, like numpy)."""
    return jnp.round(jnp.asarray(ratio, jnp.float32) * num_envs).astype(jnp.int32)


def num_teacher_only_envs(cfg: PPOConfig) -> int:
    """Static size of the env prefix [0, N (1 - lambda_max)) that is always teacher-driven."""
    return cfg.num_envs - int(round(cfg.max_student_ratio * cfg.num_envs))


def student_mask(iteration, cfg: PPOConfig, gate_start=None) -> jax.Array:
    """Per-env bool (N,): ``env_index >= N - round(lambda_k N)`` (students occupy the tail)."""
    n_s = num_student_envs(student_ratio(iteration, cfg, gate_start), cfg.num_envs)
    return jnp.arange(cfg.num_envs) >= cfg.num_envs - n_s


# ----------------------------------------------------------------------------------------------
# Pure math
# ----------------------------------------------------------------------------------------------
GATE_CLOSED = 2 ** 30
"""``TrainingState.gate_open_iteration`` before the performance gate has opened."""


def curriculum_update(progress, tracking, survival, cfg: PPOConfig) -> jax.Array:
    """Next curriculum progress: ``min(1, p + step)`` if the rollout's mean raw tracking >= min_tracking and
    its survival >= min_survival, else p (progress never falls back). Scalars; jit-safe."""
    ok = (tracking >= cfg.curriculum_min_tracking) & (survival >= cfg.curriculum_min_survival)
    return jnp.where(ok, jnp.minimum(1.0, progress + cfg.curriculum_step), progress).astype(jnp.float32)


def curriculum_penalty_scale(iteration, progress, cfg: PPOConfig) -> jax.Array:
    """The penalty factor of this iteration under ``cfg.curriculum``."""
    if cfg.curriculum == "performance":
        return jnp.float32(cfg.penalty_scale_start) + (1.0 - jnp.float32(cfg.penalty_scale_start)) * progress
    return R.penalty_curriculum_scale(iteration, cfg.penalty_scale_start, cfg.penalty_ramp_iterations)


def gate_update(gate_open_iteration, iteration, progress, teacher_level, cfg: PPOConfig) -> jax.Array:
    """Performance gate: the iteration at which the gate opened (``GATE_CLOSED`` while shut). It opens at the
    next iteration once progress is 1, the teacher's terrain level >= gate_min_terrain_level and
    iteration >= gate_start_iteration; an open gate stays open."""
    ready = ((progress >= 1.0) & (teacher_level >= cfg.gate_min_terrain_level)
             & (iteration >= cfg.gate_start_iteration))
    return jnp.where((gate_open_iteration >= GATE_CLOSED) & ready, iteration + 1,
                     gate_open_iteration).astype(jnp.int32)


def kl_for_learning_rate(aux: Mapping[str, jax.Array], cfg: PPOConfig) -> jax.Array:
    """The KL that :func:`adapt_learning_rate` follows (``cfg.lr_kl_rows``): the minibatch's mean KL, or its
    teacher rows' (NaN when it has none: then the mean; ``baseline`` has no teacher rows)."""
    if cfg.lr_kl_rows == "all" or cfg.method == "baseline":
        return aux["kl"]
    return jnp.where(jnp.isnan(aux["kl_teacher"]), aux["kl"], aux["kl_teacher"])


def adapt_learning_rate(lr, kl, cfg: PPOConfig) -> jax.Array:
    """rsl_rl adaptive schedule: lr / f if kl > 2 kl*, lr * f if 0 < kl < kl* / 2, clipped to the bounds."""
    if cfg.desired_kl <= 0:
        return lr
    lr = jnp.where(kl > 2.0 * cfg.desired_kl, jnp.maximum(cfg.min_learning_rate, lr / cfg.lr_factor), lr)
    lr = jnp.where((kl < 0.5 * cfg.desired_kl) & (kl > 0.0),
                   jnp.minimum(cfg.max_learning_rate, lr * cfg.lr_factor), lr)
    return lr


# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------
@flax.struct.dataclass
class TrainingState:
    """Everything a bit-exact resume needs (all leaves are arrays)."""

    params: dict
    ppo_opt_state: Any
    student_opt_state: Any
    normalizer: running_statistics.RunningStatisticsState
    iteration: jax.Array  # int32 ()
    env_steps: jax.Array  # int32 () (fits 2^31 > 4096 * 24 * 8000)
    key: jax.Array  # PRNG key (2,) uint32
    env_state: Any  # the env's State (incl. curriculum levels)
    episode_return: jax.Array  # (N,) running undiscounted return of the current episode
    episode_length: jax.Array  # (N,) steps in the current episode
    curriculum_progress: jax.Array  # float32 () performance curriculum progress in [0, 1]
    gate_open_iteration: jax.Array  # int32 () iteration the performance gate opened (GATE_CLOSED: shut)


@flax.struct.dataclass
class Rollout:
    """One iteration of experience; every leaf has leading dims [T, N]."""

    obs: dict
    action: jax.Array
    mean: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    termination: jax.Array
    truncation: jax.Array
    is_student: jax.Array  # (N,) bool, the same for all T


def ppo_param_keys(cfg: PPOConfig) -> tuple[str, ...]:
    """Top-level param groups the PPO optimizer owns."""
    enc = "teacher" if cfg.uses_teacher else "student"
    return (enc, "head", "critic", "log_std")


def _ppo_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    def make(learning_rate):
        return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(learning_rate))

    return optax.inject_hyperparams(make)(learning_rate=cfg.learning_rate)


def _student_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.student_learning_rate))


def _split(params: Mapping, keys) -> dict:
    return {k: params[k] for k in keys}


def init_training_state(env, cfg: PPOConfig, net_cfg: networks.NetworkConfig,
                        key: jax.Array) -> TrainingState:
    """Reset the (batched) env and initialize networks, optimizers and normalizer.

    ``env.reset(keys (N, 2)) -> State`` and ``env.step(State, action (N, A)) -> State`` must be batched
    and auto-resetting; ``State.obs`` is the observation dict of architecture.md with leading dim N.
    """
    key, k_env, k_net = jax.random.split(key, 3)
    # jitted: op by op, the batched MJX reset took a minute on a 2-core CPU (13 s to compile)
    env_state = jax.jit(env.reset)(jax.random.split(k_env, cfg.num_envs))
    missing = [k for k in networks.ALL_OBS_KEYS if k not in env_state.obs]
    if missing:
        raise KeyError(f"env observation dict lacks {missing}; it has {sorted(env_state.obs)} (see "
                       "docs/architecture.md)")

    @jax.jit  # one program: op by op, the initializers and optimizer states cost seconds on the CPU
    def init_learner(obs, k_net):
        params = networks.init_params(net_cfg, obs, k_net)
        normalizer = running_statistics.init_state(
            {k: jnp.zeros(obs[k].shape[-1:], jnp.float32) for k in networks.ALL_OBS_KEYS},
            std_eps=cfg.obs_std_eps
        )
        # std_eps is a pytree leaf of brax's state: as a Python float it comes back from the jitted iteration
        # as a float32 array, so the second call saw a new input signature and compiled the whole iteration
        # again
        normalizer = normalizer.replace(std_eps=jnp.float32(cfg.obs_std_eps))
        return (params, _ppo_optimizer(cfg).init(_split(params, ppo_param_keys(cfg))),
                _student_optimizer(cfg).init(params["student"]), normalizer)

    params, ppo_opt_state, student_opt_state, normalizer = init_learner(env_state.obs, k_net)
    return TrainingState(
        params=params,
        ppo_opt_state=ppo_opt_state,
        student_opt_state=student_opt_state,
        normalizer=normalizer,
        iteration=jnp.int32(0),
        env_steps=jnp.int32(0),
        key=key,
        env_state=env_state,
        episode_return=jnp.zeros((cfg.num_envs,), jnp.float32),
        episode_length=jnp.zeros((cfg.num_envs,), jnp.float32),
        curriculum_progress=jnp.float32(0.0 if cfg.curriculum == "performance" else 1.0),
        gate_open_iteration=jnp.int32(GATE_CLOSED),
    )


def divergence_message(metrics: Mapping[str, Any]) -> str | None:
    """None if an iteration's (host) metrics are healthy, else what diverged: a non-finite total loss or
    non-finite parameters after the update (``params_finite`` < 1). Episode statistics may be NaN legitimately
    (no episode ended) and are not checked."""
    problems = []
    loss = metrics.get("loss/total")
    if loss is None or not math.isfinite(float(loss)):
        problems.append(f"loss/total = {loss}")
    finite = metrics.get("params_finite")
    if finite is None or float(finite) < 1.0:
        problems.append("parameters are NaN/inf after the update")
    return "; ".join(problems) or None


# ----------------------------------------------------------------------------------------------
# The jitted iteration
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AllEnvs:
    """Reductions over all envs: the plain ones of the one-device program (``axis_name=None``), else the
    per-device partial results combined over ``axis_name`` (``gaphl.rl.parallel``)."""

    axis_name: str | None = None

    def mean(self, x):
        m = jnp.mean(x)
        return m if self.axis_name is None else jax.lax.pmean(m, self.axis_name)

    def sum(self, x):
        s = jnp.sum(x)
        return s if self.axis_name is None else jax.lax.psum(s, self.axis_name)

    def masked_mean(self, x, mask):
        if self.axis_name is None:
            return _masked_mean(x, mask)
        n = jax.lax.psum(jnp.sum(mask), self.axis_name)
        s = jax.lax.psum(jnp.sum(jnp.where(mask, x, 0.0)), self.axis_name)
        return jnp.where(n > 0, s / jnp.maximum(n, 1), jnp.nan)

    def tree_mean(self, tree):
        return tree if self.axis_name is None else jax.lax.pmean(tree, self.axis_name)


def write_curricula(env_state, penalty_scale, progress, num_local_envs: int):
    """``env_state`` with this iteration's curricula (``gaphl.sim.env.CURRICULA``) in its info, where the env
    has them: the penalty factor and the command-curriculum progress, one value per env."""
    info = dict(env_state.info)
    for name, value in (("penalty_scale", penalty_scale), ("curriculum_progress", progress)):
        if name in info:
            info[name] = jnp.full((num_local_envs,), value, jnp.float32)
    return env_state.replace(info=info)


def loss_metrics(aux: Mapping[str, jax.Array], params) -> dict:
    """``loss/*``, the KL (mean, first minibatch, per acting path), the last learning rate, whether every
    parameter is finite and the action std, from the epochs' (num_epochs, num_minibatches) aux arrays."""
    metrics = {f"loss/{k}": jnp.mean(aux[k])
               for k in ("total", "surrogate", "value", "entropy", "mirror", "reconstruction")}
    metrics["kl"] = jnp.mean(aux["kl"])
    metrics["params_finite"] = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x))
                                                  for x in jax.tree_util.tree_leaves(params)
                                                   ])).astype(jnp.float32)
    metrics["kl/first_minibatch"] = aux["kl"][0, 0]  # before any update: 0 unless acting and loss disagree
    metrics["kl/teacher_rows"] = jnp.nanmean(aux["kl_teacher"])
    metrics["kl/student_rows"] = jnp.nanmean(aux["kl_student"])
    metrics["learning_rate"] = aux["learning_rate"][-1, -1]
    return metrics


def rollout_metrics(envs: AllEnvs, reward, step_metrics: Mapping[str, jax.Array],
                    episode: Mapping[str, jax.Array],
                    env_state, is_student, num_envs: int, terrain_names=None) -> dict:
    """What the rollout did, reduced over all envs: ``reward_per_step``, the env's per-step ``reward/*`` and
    ``probe/*`` means, terrain levels (teacher / student / all / per terrain type), completed episodes'
    return, length and distance, air time per touchdown and ``probe/survival`` (1 - terminations per env)."""
    metrics = {"reward_per_step": envs.mean(reward)}
    metrics.update({k: envs.mean(v) for k, v in step_metrics.items()})
    if "terrain_level" in env_state.metrics:
        level = env_state.metrics["terrain_level"].astype(jnp.float32)
        metrics["terrain_level/teacher"] = envs.masked_mean(level, ~is_student)
        metrics["terrain_level/student"] = envs.masked_mean(level, is_student)
        metrics["terrain_level/all"] = envs.mean(level)
    done = episode["done"] > 0
    metrics["episode_return"] = envs.masked_mean(episode["return"], done)
    metrics["episode_length"] = envs.masked_mean(episode["length"], done)
    metrics["episodes_done"] = envs.sum(episode["done"])
    # walking probes (results/train/walk.md): per second of sim where the env reports ctrl_dt
    dist = episode["distance"]
    metrics["probe/episode_distance_m"] = envs.masked_mean(dist, done)
    metrics["probe/walked_4m_share"] = envs.masked_mean((dist > 4.0).astype(jnp.float32), done)
    if "probe/touchdowns" in step_metrics:
        n_td = envs.sum(step_metrics["probe/touchdowns"])
        metrics["probe/air_time_s"] = jnp.where(
            n_td > 0, envs.sum(step_metrics["probe/touchdown_air_time_s"]) / jnp.maximum(n_td, 1.0), jnp.nan)
    metrics["probe/survival"] = 1.0 - envs.sum(episode["terminated"]) / num_envs
    if (terrain_names is not None and "terrain_type" in env_state.info
            and "terrain_level" in env_state.metrics):
        ttype = env_state.info["terrain_type"]
        level = env_state.metrics["terrain_level"].astype(jnp.float32)
        for i, name in enumerate(terrain_names):
            metrics[f"terrain_level/{name}"] = envs.masked_mean(level, (ttype == i) & ~is_student)
    return metrics


def advance_curricula(progress, gate_open_iteration, iteration, metrics: Mapping[str, jax.Array],
                      cfg: PPOConfig):
    """(curriculum progress, gate-open iteration) after this iteration: the performance curriculum steps on
    the rollout's tracking (``probe/tracking_lin_vel``) and survival, the performance gate on the progress and
    the teacher's terrain level (``curriculum_update``, ``gate_update``); under "iterations" both stay."""
    if cfg.curriculum == "performance":
        progress = curriculum_update(progress, metrics.get("probe/tracking_lin_vel", jnp.float32(0.0)),
                                     metrics["probe/survival"], cfg)
    if cfg.gate_mode == "performance":
        teacher_level = metrics.get("terrain_level/teacher", jnp.float32(0.0))
        gate_open_iteration = gate_update(gate_open_iteration, iteration, progress,
                                          jnp.nan_to_num(teacher_level), cfg)
    return progress, gate_open_iteration


def local_rows(x, axis_name: str | None, num_local_envs: int):
    """This device's rows of an array over all envs (N, ...): ``[i n_local, (i + 1) n_local)`` on device i of
    ``axis_name``; all of them without one."""
    if axis_name is None:
        return x
    return jax.lax.dynamic_slice_in_dim(x, jax.lax.axis_index(axis_name) * num_local_envs, num_local_envs,
                                        axis=0)


@flax.struct.dataclass
class RolloutResult:
    """What :func:`rollout` hands on: this device's env state and running episode counters after the last
    step, the experience, the critic's value of the last observation (the GAE bootstrap), and per step the
    env's ``reward/*``/``probe/*`` metrics and the episode ends (``done``, ``return``, ``length``,
    ``terminated``, ``distance``); leading dims [T, N_local]."""

    env_state: Any
    episode_return: jax.Array  # (N_local,)
    episode_length: jax.Array  # (N_local,)
    data: Rollout
    bootstrap_value: jax.Array  # (N_local,)
    step_metrics: dict
    episode: dict


def rollout(env, cfg: PPOConfig, net_cfg: networks.NetworkConfig, params, normalizer, env_state,
            episode_return, episode_length, is_student, key, axis_name: str | None = None) -> RolloutResult:
    """``cfg.unroll_length`` env steps (lax.scan) of this device's envs with the behaviour policy, each env
    acting on its path (``is_student`` (N_local,)). The action noise is drawn for all ``cfg.num_envs`` envs
    and sliced (``local_rows``), so a sharded rollout equals the one-device rollout."""
    num_local_envs = is_student.shape[0]

    def step(carry, k):
        env_state, ep_ret, ep_len = carry
        obs = env_state.obs
        nobs = normalize_obs(normalizer, obs, cfg)
        mean = acting_mean(net_cfg, cfg, params, nobs, is_student)
        std = jnp.exp(params["log_std"])
        noise = jax.random.normal(k, (cfg.num_envs,) + mean.shape[1:])
        action = mean + std * local_rows(noise, axis_name, num_local_envs)
        log_prob = gaussian_log_prob(mean, params["log_std"], action)
        v = networks.value(net_cfg, params, nobs)
        nstate = env.step(env_state, action)
        truncation = nstate.info["truncation"].astype(jnp.float32)
        done = nstate.done.astype(jnp.float32)
        ep_ret = ep_ret + nstate.reward
        ep_len = ep_len + 1.0
        step_metrics = {k_: v_ for k_, v_ in nstate.metrics.items()
                        if k_.startswith("reward/")
                        or (k_.startswith("probe/") and k_ != "probe/episode_distance_m")}
        episode = {"done": done, "return": ep_ret, "length": ep_len,
                   "terminated": done * (1.0 - truncation),
                   "distance": nstate.metrics.get("probe/episode_distance_m", jnp.zeros_like(done))}
        ep_ret = ep_ret * (1.0 - done)
        ep_len = ep_len * (1.0 - done)
        tr = Rollout(
            obs={k_: obs[k_] for k_ in networks.ALL_OBS_KEYS}, action=action, mean=mean,
            log_prob=log_prob,
            value=v, reward=nstate.reward, termination=done * (1.0 - truncation), truncation=truncation,
            is_student=is_student,
        )
        return (nstate, ep_ret, ep_len), (tr, step_metrics, episode)

    (env_state, ep_ret, ep_len), (data, step_metrics, episode) = jax.lax.scan(
        step, (env_state, episode_return, episode_length), jax.random.split(key, cfg.unroll_length)
    )
    bootstrap = networks.value(net_cfg, params, normalize_obs(normalizer, env_state.obs, cfg))
    return RolloutResult(env_state=env_state, episode_return=ep_ret, episode_length=ep_len, data=data,
                         bootstrap_value=bootstrap, step_metrics=step_metrics, episode=episode)


def standardized_advantages(advantages, envs: AllEnvs) -> jax.Array:
    """Advantages minus their mean over the whole (global) rollout, divided by their std (+ 1e-8)."""
    if envs.axis_name is None:
        return (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    adv_mean = envs.mean(advantages)
    adv_std = jnp.sqrt(envs.mean(jnp.square(advantages - adv_mean)))
    return (advantages - adv_mean) / (adv_std + 1e-8)


def update_batch(data: Rollout, bootstrap_value, is_student, cfg: PPOConfig, envs: AllEnvs) -> UpdateBatch:
    """The rollout as one flat batch of T * N_local samples: GAE value targets and advantages
    (standardized under ``cfg.normalize_advantages``) next to the behaviour policy's actions, means,
    log-probs and values."""
    targets, advantages = gae(data.reward, data.value, bootstrap_value, data.termination, data.truncation,
                              cfg.discount, cfg.gae_lambda)
    if cfg.normalize_advantages:
        advantages = standardized_advantages(advantages, envs)
    num_steps, num_local_envs = data.reward.shape
    upd = UpdateBatch(
        obs=data.obs, action=data.action, old_mean=data.mean, old_log_prob=data.log_prob,
        old_value=data.value,
        target=targets, advantage=advantages,
        is_student=jnp.broadcast_to(is_student, (num_steps, num_local_envs)),
    )
    return jax.tree_util.tree_map(lambda x: x.reshape((num_steps * num_local_envs,) + x.shape[2:]), upd)


def all_devices_ppo_terms(grads, loss, aux: Mapping[str, jax.Array], is_student, envs: AllEnvs):
    """(grads, loss, aux) of one minibatch averaged over the devices, so every device takes the same step
    and adapts the learning rate to the same KL. The per-path KLs (NaN on a device without such rows) are
    weighted by each device's row count of that path."""
    grads = envs.tree_mean(grads)
    weights = {"kl_teacher": jnp.sum(~is_student), "kl_student": jnp.sum(is_student)}
    path_kl = {}
    for k_, w_ in weights.items():
        n_all = jax.lax.psum(w_, envs.axis_name)
        s_all = jax.lax.psum(jnp.where(w_ > 0, aux[k_], 0.0) * w_, envs.axis_name)
        path_kl[k_] = jnp.where(n_all > 0, s_all / jnp.maximum(n_all, 1), jnp.nan)
    aux = {**envs.tree_mean({k_: v_ for k_, v_ in aux.items() if k_ not in path_kl}), **path_kl}
    loss = envs.tree_mean(loss)
    return grads, loss, aux


def ppo_step(params, ppo_opt_state, normalizer, mb: UpdateBatch, old_log_std, cfg: PPOConfig,
             net_cfg: networks.NetworkConfig, mirror_obs_fn: MirrorObsFn | None,
             mirror_action_fn: MirrorActionFn | None, envs: AllEnvs):
    """One PPO optimizer step of the param groups ``ppo_param_keys`` on minibatch ``mb``, at the learning
    rate adapted to the minibatch's KL: (params, PPO optimizer state, total loss, loss aux with
    ``learning_rate``)."""
    ppo_params = _split(params, ppo_param_keys(cfg))

    def loss_fn(pp):
        return ppo_loss({**params, **pp}, normalizer, mb, old_log_std, cfg, net_cfg, mirror_obs_fn,
                        mirror_action_fn)

    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(ppo_params)
    if envs.axis_name is not None:
        grads, loss, aux = all_devices_ppo_terms(grads, loss, aux, mb.is_student, envs)
    lr = adapt_learning_rate(ppo_opt_state.hyperparams["learning_rate"], kl_for_learning_rate(aux, cfg), cfg)
    ppo_opt_state = ppo_opt_state._replace(hyperparams={**ppo_opt_state.hyperparams, "learning_rate": lr})
    updates, ppo_opt_state = _ppo_optimizer(cfg).update(grads, ppo_opt_state, ppo_params)
    new_params = {**params, **optax.apply_updates(ppo_params, updates)}
    return new_params, ppo_opt_state, loss, {**aux, "learning_rate": lr}


def reconstruction_step(params, student_opt_state, normalizer, obs: Mapping, cfg: PPOConfig,
                        net_cfg: networks.NetworkConfig, envs: AllEnvs):
    """One L_rec optimizer step of the student encoder (its own Adam) on a minibatch's raw ``obs``:
    (student encoder params, student optimizer state, L_rec)."""
    def rec_fn(sp):
        return reconstruction_loss({**params, "student": sp}, normalizer, obs, cfg, net_cfg)

    rec, g_s = jax.value_and_grad(rec_fn)(params["student"])
    rec, g_s = envs.tree_mean(rec), envs.tree_mean(g_s)
    s_updates, student_opt_state = _student_optimizer(cfg).update(g_s, student_opt_state, params["student"])
    return optax.apply_updates(params["student"], s_updates), student_opt_state, rec


def minibatch_step(carry, mb: UpdateBatch, *, old_log_std, cfg: PPOConfig, net_cfg: networks.NetworkConfig,
                   mirror_obs_fn: MirrorObsFn | None, mirror_action_fn: MirrorActionFn | None,
                   envs: AllEnvs):
    """The lax.scan body over minibatches: the PPO step and, with a teacher, the L_rec step (both from the
    params before this minibatch). ``carry = (params, ppo_opt_state, student_opt_state, normalizer)``."""
    params, ppo_os, st_os, normalizer = carry
    new_params, ppo_os, loss, aux = ppo_step(params, ppo_os, normalizer, mb, old_log_std, cfg, net_cfg,
                                             mirror_obs_fn, mirror_action_fn, envs)
    if cfg.uses_teacher:
        student, st_os, rec = reconstruction_step(params, st_os, normalizer, mb.obs, cfg, net_cfg, envs)
        new_params["student"] = student
    else:
        rec = jnp.float32(0.0)
    aux = {**aux, "total": loss, "reconstruction": rec}
    return (new_params, ppo_os, st_os, normalizer), aux


def shuffled_minibatches(batch: UpdateBatch, key, num_minibatches: int) -> UpdateBatch:
    """``batch`` in a random order (``key``), cut into leading dims
    (num_minibatches, size / num_minibatches)."""
    size = batch.advantage.shape[0]
    perm = jax.random.permutation(key, size)
    return jax.tree_util.tree_map(
        lambda x: x[perm].reshape((num_minibatches, size // num_minibatches) + x.shape[1:]), batch)


def update_epochs(params, ppo_opt_state, student_opt_state, normalizer, batch: UpdateBatch, key,
                  cfg: PPOConfig, net_cfg: networks.NetworkConfig, mirror_obs_fn: MirrorObsFn | None,
                  mirror_action_fn: MirrorActionFn | None, envs: AllEnvs):
    """``cfg.num_epochs`` passes (lax.scan) over ``batch``, each in ``cfg.num_minibatches`` freshly shuffled
    minibatches (lax.scan of ``minibatch_step``): (params, PPO and student optimizer states, the losses' aux
    as (num_epochs, num_minibatches) arrays)."""
    step = functools.partial(minibatch_step, old_log_std=params["log_std"], cfg=cfg, net_cfg=net_cfg,
                             mirror_obs_fn=mirror_obs_fn, mirror_action_fn=mirror_action_fn, envs=envs)

    def epoch(carry, k):
        return jax.lax.scan(step, carry, shuffled_minibatches(batch, k, cfg.num_minibatches))

    carry = (params, ppo_opt_state, student_opt_state, normalizer)
    carry, aux = jax.lax.scan(epoch, carry, jax.random.split(key, cfg.num_epochs))
    params, ppo_opt_state, student_opt_state, _ = carry
    return params, ppo_opt_state, student_opt_state, aux


def unless_warming_up(updated, previous, iteration, cfg: PPOConfig):
    """``updated`` (a pytree), or ``previous`` during the normalizer warm-up: the first
    ``cfg.normalizer_warmup_iterations`` iterations only gather observation statistics (the rollout ran on an
    identity normalizer, whose raw inputs -- torques of 100 N m, joint velocities of 10 rad/s -- would make
    the first updates jump by a KL of ~10 and crash the adaptive learning rate to its floor)."""
    warm = iteration < cfg.normalizer_warmup_iterations
    return jax.tree_util.tree_map(lambda a, b: jnp.where(warm, b, a), updated, previous)


def iteration_metrics(aux: Mapping[str, jax.Array], params, ratio, penalty_scale, all_students,
                      ro: RolloutResult, is_student, envs: AllEnvs, num_envs: int,
                      terrain_names=None) -> dict:
    """The update's (``loss_metrics``, action std) and the rollout's (``rollout_metrics``) metrics with the
    iteration's acting split (``student_ratio``, ``num_student_envs``) and ``penalty_scale``."""
    metrics = {**loss_metrics(aux, params), "student_ratio": ratio, "penalty_scale": penalty_scale,
               "num_student_envs": jnp.sum(all_students),
               "action_std": jnp.mean(jnp.exp(params["log_std"]))}
    metrics.update(rollout_metrics(envs, ro.data.reward, ro.step_metrics, ro.episode, ro.env_state,
                                   is_student, num_envs, terrain_names))
    return metrics


def make_train_iteration(env, cfg: PPOConfig, net_cfg: networks.NetworkConfig,
                         mirror_obs_fn: MirrorObsFn | None = None,
                         mirror_action_fn: MirrorActionFn | None = None,
                         axis_name: str | None = None, num_shards: int = 1) -> Callable:
    """Return the pure ``train_iteration(state) -> (state, metrics)`` (not yet jitted).

    ``metrics`` is a flat dict of scalars: ``loss/*``, ``kl``, ``learning_rate``, ``student_ratio``,
    ``num_student_envs``, ``reward/<term>`` (per-step means), ``terrain_level/teacher|student``,
    ``episode_return``/``episode_length`` (completed episodes, NaN if none), ``reward_per_step``.

    Data parallel (``gaphl.rl.parallel``): with ``axis_name`` the function is the per-device body of a
    ``shard_map`` over ``num_shards`` devices. ``state.env_state``, ``episode_return`` and ``episode_length``
    are then this device's ``num_envs / num_shards`` envs (global envs ``[i n_local, (i + 1) n_local)`` on
    device i), everything else is replicated. Gradients are ``pmean``-ed, the normalizer update, the advantage
    statistics and every metric (KL -> learning rate, tracking/survival -> curriculum, terrain level -> gate)
    are reduced over all envs, so every device keeps the same parameters, learning rate and curricula. The
    action noise is drawn for all ``num_envs`` envs and sliced, so the rollout equals the one-device rollout;
    minibatches are drawn per device (the same permutation of each device's own shard: a different, equally
    valid draw than one permutation of the global batch). ``axis_name=None`` is the one-device program.
    """
    if (mirror_obs_fn is None) != (mirror_action_fn is None):
        raise ValueError("pass both mirror_obs_fn and mirror_action_fn, or neither")
    n_envs, T = cfg.num_envs, cfg.unroll_length
    if axis_name is None and num_shards != 1:
        raise ValueError(f"num_shards={num_shards} needs an axis_name")
    if n_envs % num_shards or (T * (n_envs // num_shards)) % cfg.num_minibatches:
        raise ValueError(f"num_envs = {n_envs} over {num_shards} devices: the device count must divide "
                         f"num_envs and num_minibatches = {cfg.num_minibatches} must divide unroll_length * "
                         "num_envs / devices")
    n_local = n_envs // num_shards  # envs on this device (all of them without axis_name)
    terrain_names = getattr(env, "terrain_type_names", None)
    envs = AllEnvs(axis_name)

    def train_iteration(state: TrainingState):
        key, k_roll, k_epochs = jax.random.split(state.key, 3)
        gate_start = state.gate_open_iteration if cfg.gate_mode == "performance" else None
        ratio = student_ratio(state.iteration, cfg, gate_start)
        all_students = student_mask(state.iteration, cfg, gate_start)  # (N,) over the global env index
        is_student = local_rows(all_students, axis_name, n_local)
        penalty_scale = curriculum_penalty_scale(state.iteration, state.curriculum_progress, cfg)
        env_state = write_curricula(state.env_state, penalty_scale, state.curriculum_progress, n_local)

        ro = rollout(env, cfg, net_cfg, state.params, state.normalizer, env_state, state.episode_return,
                     state.episode_length, is_student, k_roll, axis_name)
        batch = update_batch(ro.data, ro.bootstrap_value, is_student, cfg, envs)
        params, ppo_os, st_os, aux = update_epochs(state.params, state.ppo_opt_state, state.student_opt_state,
                                                   state.normalizer, batch, k_epochs, cfg, net_cfg,
                                                   mirror_obs_fn, mirror_action_fn, envs)
        params, ppo_os, st_os = unless_warming_up(
            (params, ppo_os, st_os), (state.params, state.ppo_opt_state, state.student_opt_state),
            state.iteration, cfg)
        normalizer = running_statistics.update(state.normalizer, ro.data.obs, pmap_axis_name=axis_name)

        metrics = iteration_metrics(aux, params, ratio, penalty_scale, all_students, ro, is_student,
                                    envs, n_envs, terrain_names)
        progress, gate_open = advance_curricula(state.curriculum_progress, state.gate_open_iteration,
                                                state.iteration, metrics, cfg)
        metrics["curriculum_progress"] = progress
        metrics["gate_open_iteration"] = jnp.where(gate_open >= GATE_CLOSED, -1,
                                                   gate_open).astype(jnp.float32)

        new_state = TrainingState(
            params=params, ppo_opt_state=ppo_os, student_opt_state=st_os, normalizer=normalizer,
            iteration=state.iteration + 1, env_steps=state.env_steps + T * n_envs, key=key,
            env_state=ro.env_state, episode_return=ro.episode_return, episode_length=ro.episode_length,
            curriculum_progress=progress, gate_open_iteration=gate_open,
        )
        return new_state, metrics

    return train_iteration
