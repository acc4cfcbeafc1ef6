"""``State.metrics`` of the env (pure JAX, one env): the keys and what a reset and a step log.

A step logs ``reward/<term>`` (each term's scaled contribution, ``rewards.compute_rewards``),
``reward/termination``, ``terrain_level``, ``penalty_scale``, the walking probes (:data:`PROBE_METRICS`) and
the measured safety quantities (:data:`MEASURE_METRICS`); a reset state logs the same keys, 0 but for the
terrain level and the penalty scale. :func:`body_clearance_m` reads the success criterion's clearance off
them.
"""

from __future__ import annotations

import jax.numpy as jnp

from gaphl.sim import rewards as R
from gaphl.sim.terminations import JOINT_STOP_MARGIN_RAD

PROBE_METRICS = (
    "probe/reward_unclipped", "probe/ang_vel_xy_sq", "probe/tracking_lin_vel", "probe/touchdowns",
    "probe/touchdown_air_time_s", "probe/episode_distance_m",
)
"""Walking probes in ``State.metrics`` (per env step): the weighted reward sum before the positive clip and
the termination penalty (per step, dt included), raw |w_xy|^2 (rad^2/s^2), raw tracking_lin_vel (in [0, 1]),
feet touching down this step and their summed air time (s), and the distance from spawn (m, meaningful on done
steps: the distance walked by the episode that just ended; the env's auto-reset writes it)."""
MEASURE_METRICS = ("measure/body_clearance_m", "measure/leg_contact_count", "measure/past_joint_stop")
"""Measured safety quantities in ``State.metrics`` (per env step, 0 on a reset state), independent of any
reward scale: the smallest clearance (m) of a torso/head/arm geom's bounding sphere above the terrain under it
(``model_ids.BODY_CONTACT_GEOMS``; below ``body_contact_margin_m`` the episode terminates), and the number of
thigh/shin geoms touching the terrain (``model_ids.UNDESIRED_CONTACT_GEOMS``: a knee hitting a step), and 1
where a joint is more than ``terminations.JOINT_STOP_MARGIN_RAD`` past its hard stop (stage 04's joint-limit
failure; its mean over a rollout is the share of env steps past a stop)."""


def reset_metrics(terrain_level: jnp.ndarray, penalty_scale: jnp.ndarray) -> dict[str, jnp.ndarray]:
    """The metrics of a reset state: every key at 0 but ``terrain_level`` (the int level as float32) and
    ``penalty_scale``."""
    metrics = {f"reward/{n}": jnp.float32(0.0) for n in (*R.REWARD_TERMS, "termination")}
    metrics["terrain_level"] = terrain_level.astype(jnp.float32)
    metrics["penalty_scale"] = penalty_scale
    metrics.update({k: jnp.float32(0.0) for k in (*PROBE_METRICS, *MEASURE_METRICS)})
    return metrics


def step_metrics(total: R.RewardTotal, termination_reward: jnp.ndarray, terrain_level: jnp.ndarray,
                 penalty_scale: jnp.ndarray, foot_contact: jnp.ndarray, prev_air_time_s: jnp.ndarray,
                 body_clearance_m: jnp.ndarray, leg_contact_count: jnp.ndarray,
                 joint_stop_overshoot_rad: jnp.ndarray) -> dict[str, jnp.ndarray]:
    """The metrics of a step: the weighted terms ``total``, the termination reward, the curricula, the walking
    probes (a touchdown: a foot in contact (2,) after ``prev_air_time_s`` (2,) > 0 in the air) and the
    measured clearances (10,) m, thigh/shin contact count () and largest joint overshoot past a hard stop ()
    rad. ``probe/episode_distance_m`` is 0 here."""
    metrics = {f"reward/{n}": v for n, v in total.contributions.items()}
    metrics["reward/termination"] = termination_reward
    metrics["terrain_level"] = terrain_level.astype(jnp.float32)
    metrics["penalty_scale"] = penalty_scale
    touchdown = (foot_contact > 0) & (prev_air_time_s > 0)
    metrics.update({
        "probe/reward_unclipped": jnp.where(jnp.isfinite(total.total), total.total, 0.0),
        "probe/ang_vel_xy_sq": total.raw["ang_vel_xy_l2"],
        "probe/tracking_lin_vel": total.raw["tracking_lin_vel"],
        "probe/touchdowns": jnp.sum(touchdown.astype(jnp.float32)),
        "probe/touchdown_air_time_s": jnp.sum(jnp.where(touchdown, prev_air_time_s, 0.0)),
        "probe/episode_distance_m": jnp.float32(0.0),
        "measure/body_clearance_m": jnp.min(body_clearance_m),
        "measure/leg_contact_count": leg_contact_count,
        "measure/past_joint_stop": (joint_stop_overshoot_rad > JOINT_STOP_MARGIN_RAD).astype(jnp.float32),
    })
    return metrics


def body_clearance_m(metrics: dict) -> jnp.ndarray:
    """The success criterion's body clearance (``evaluation.judge_rollouts``) from a step's
    ``MEASURE_METRICS``:
    -1 m while a thigh/shin touches the terrain, else the torso/head/arm bounding-sphere clearance (m).
    Measured, so no reward scale can switch the check off."""
    return jnp.where(metrics["measure/leg_contact_count"] > 0, -1.0, metrics["measure/body_clearance_m"])


__all__ = ["MEASURE_METRICS", "PROBE_METRICS", "body_clearance_m", "reset_metrics", "step_metrics"]
