"""Gait-frequency scale/clip/filter and phase clock against hand-computed sequences."""

import jax.numpy as jnp
import numpy as np

from gaphl.sim import gait

CFG = gait.GaitConfig()  # 1.0 Hz + 0.3 Hz * a, clip [0.7, 1.3], window 4, stance 0.5


def test_scale_and_clip_with_violation():
    f_raw = gait.scale_frequency(jnp.array([-2.0, -1.0, 0.0, 0.5, 1.0, 3.0]), CFG)
    np.testing.assert_allclose(f_raw, [0.4, 0.7, 1.0, 1.15, 1.3, 1.9], atol=1e-6)
    f_clip, violation = gait.clip_frequency(f_raw, CFG)
    np.testing.assert_allclose(f_clip, [0.7, 0.7, 1.0, 1.15, 1.3, 1.3], atol=1e-6)
    np.testing.assert_allclose(violation, [0.3, 0.0, 0.0, 0.0, 0.0, 0.6], atol=1e-6)


def test_moving_average_sequence():
    buf = gait.init_filter(4, 1.0)
    outs = []
    for f in [1.3, 1.3, 0.7, 0.7, 0.7]:
        buf, f_avg = gait.filter_frequency(buf, jnp.float32(f))
        outs.append(float(f_avg))
    # windows: [1,1,1,1.3] [1,1,1.3,1.3] [1,1.3,1.3,.7] [1.3,1.3,.7,.7] [1.3,.7,.7,.7]
    np.testing.assert_allclose(outs, [1.075, 1.15, 1.075, 1.0, 0.85], atol=1e-6)
    np.testing.assert_allclose(buf, [1.3, 0.7, 0.7, 0.7], atol=1e-6)


def test_phase_update_wraps_and_right_leg_offset():
    phase = jnp.float32(0.97)
    phase = gait.advance_phase(phase, jnp.float32(1.25), 0.02)  # 0.97 + 0.025 = 0.995
    np.testing.assert_allclose(phase, 0.995, atol=1e-6)
    phase = gait.advance_phase(phase, jnp.float32(1.25), 0.02)  # 1.02 -> 0.02
    np.testing.assert_allclose(phase, 0.02, atol=1e-6)
    np.testing.assert_allclose(gait.leg_phases(jnp.float32(0.7)), [0.7, 0.2], atol=1e-6)


def test_process_gait_action_full_chain():
    buf = gait.init_filter(4, 1.0)
    phase = jnp.float32(0.0)
    phases = []
    for a in [1.0, 1.0, 5.0]:  # clipped f: 1.3, 1.3, 1.3 (violation 1.2 Hz on the last)
        phase, f_hz, buf, viol = gait.process_gait_action(jnp.float32(a), buf, phase, 0.02, CFG)
        phases.append(float(phase))
    # filtered f: 1.075, 1.15, 1.225 -> phase 0.0215, 0.0445, 0.069
    np.testing.assert_allclose(phases, [0.0215, 0.0445, 0.069], atol=1e-6)
    np.testing.assert_allclose(f_hz, 1.225, atol=1e-6)
    np.testing.assert_allclose(viol, 1.2, atol=1e-5)


def test_stance_mask_and_standing():
    stance = gait.stance_mask(jnp.array([0.1, 0.6]), jnp.array([False, False]), CFG)
    np.testing.assert_array_equal(stance, [[1.0, 0.0], [0.0, 1.0]])
    stance = gait.stance_mask(jnp.array([0.1, 0.6]), jnp.array([True, False]), CFG)
    np.testing.assert_array_equal(stance, [[1.0, 1.0], [0.0, 1.0]])


def test_gait_signals():
    sig = gait.gait_signals(jnp.float32(0.25), jnp.float32(1.1))
    np.testing.assert_allclose(sig, [1.1, 1.0, 0.0], atol=1e-6)
