"""Gait-frequency post-processing and the phase clock of the unified action (paper Sec. III-B).

The policy's last action entry ``a[31]`` (policy space, about [-1, 1]) becomes a stepping frequency:

1. scale:   ``f_raw_hz = nominal_hz + scale_hz * a[31]``  (defaults 1.0 Hz + 0.3 Hz * a)
2. clip:    ``f_clip_hz = clip(f_raw_hz, 0.7, 1.3)``; the amount clipped away is the "gait action limit"
            violation ``n_lim`` (rewards.gait_action_limit)
3. filter:  ``f_hz = mean(last N clipped values)``, a moving average over ``N = window`` control steps
4. phase:   ``phi_t = mod(phi_{t-1} + ctrl_dt * f_hz, 1)``; left leg phase ``phi``, right leg ``phi + 0.5``.

A leg is in stance while its phase is below ``stance_fraction`` (0.5: the stance/swing halves of the cycle;
> 0.5 adds double support). When standing still is commanded both legs count as stance (the robot
should stand, not step in place); the clock itself keeps running.

All functions are pure, jit/vmap friendly and act on the trailing axes only.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

FREQ_MIN_HZ = 0.7
FREQ_MAX_HZ = 1.3


@dataclass(frozen=True)
class GaitConfig:
    """Gait-frequency and clock settings."""

    nominal_frequency_hz: float = 1.0
    """f when the gait action is 0 (and the fixed f when the gait action is disabled)."""
    frequency_scale_hz: float = 0.3
    """Hz per unit of the policy's gait action."""
    frequency_min_hz: float = FREQ_MIN_HZ
    frequency_max_hz: float = FREQ_MAX_HZ
    filter_window: int = 4
    """Moving-average length in control steps (0.08 s at 50 Hz)."""
    stance_fraction: float = 0.5
    """Fraction of the cycle a leg is in stance."""


def scale_frequency(action_f: jnp.ndarray, cfg: GaitConfig) -> jnp.ndarray:
    """Policy gait action (...,) -> unclipped frequency (...,) in Hz."""
    return cfg.nominal_frequency_hz + cfg.frequency_scale_hz * action_f


def clip_frequency(f_raw_hz: jnp.ndarray, cfg: GaitConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Clip to [min, max] Hz. Returns (clipped (...,), violation (...,) = |f_raw - clipped| in Hz)."""
    f_clip_hz = jnp.clip(f_raw_hz, cfg.frequency_min_hz, cfg.frequency_max_hz)
    return f_clip_hz, jnp.abs(f_raw_hz - f_clip_hz)


def init_filter(num_window: int, f_hz: float | jnp.ndarray) -> jnp.ndarray:
    """A filter buffer (window,) filled with ``f_hz`` (the state at reset)."""
    return jnp.full((num_window,), f_hz, dtype=jnp.float32)


def filter_frequency(buffer_hz: jnp.ndarray, f_new_hz: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Moving average. buffer (..., N), oldest first; f_new (...,). Returns (new buffer, mean (...,))."""
    buffer_hz = jnp.concatenate([buffer_hz[..., 1:], f_new_hz[..., None]], axis=-1)
    return buffer_hz, jnp.mean(buffer_hz, axis=-1)


def advance_phase(phase: jnp.ndarray, f_hz: jnp.ndarray, ctrl_dt_s: float) -> jnp.ndarray:
    """``phi_t = mod(phi_{t-1} + dt * f, 1)`` (...,)."""
    return jnp.mod(phase + ctrl_dt_s * f_hz, 1.0)


def leg_phases(phase: jnp.ndarray) -> jnp.ndarray:
    """Global phase (...,) -> (..., 2) phases of [left, right] leg (right offset by 0.5)."""
    return jnp.stack([phase, jnp.mod(phase + 0.5, 1.0)], axis=-1)


def stance_mask(phase: jnp.ndarray, standing: jnp.ndarray, cfg: GaitConfig) -> jnp.ndarray:
    """Stance indicators C_i (..., 2) in {0, 1} for [left, right]; swing is ``1 - C_i``.

    ``standing`` (...,) bool: a stand-still command puts both legs in stance.
    """
    stance = (leg_phases(phase) < cfg.stance_fraction).astype(jnp.float32)
    return jnp.where(standing[..., None], 1.0, stance)


def gait_signals(phase: jnp.ndarray, f_hz: jnp.ndarray) -> jnp.ndarray:
    """Observation gait signals (..., 3) = (f, sin 2 pi phi, cos 2 pi phi)."""
    ang = 2.0 * jnp.pi * phase
    return jnp.stack([f_hz, jnp.sin(ang), jnp.cos(ang)], axis=-1)


def process_gait_action(
    action_f: jnp.ndarray, buffer_hz: jnp.ndarray, phase: jnp.ndarray, ctrl_dt_s: float, cfg: GaitConfig
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """One control step of the clock: scale, clip, filter, advance.

    Returns (new_phase (...,), f_filtered_hz (...,), new_buffer (..., N), violation_hz (...,)).
    """
    f_clip_hz, violation_hz = clip_frequency(scale_frequency(action_f, cfg), cfg)
    buffer_hz, f_hz = filter_frequency(buffer_hz, f_clip_hz)
    return advance_phase(phase, f_hz, ctrl_dt_s), f_hz, buffer_hz, violation_hz
