"""gaphl.sim.terminations.fallen: the one fall predicate, hand-computed cases on numpy and on JAX."""

import math

import numpy as np

from gaphl.sim import terminations


def _gravity(tilt_rad):
    """Projected gravity of a base pitched by ``tilt_rad``: (sin, 0, -cos)."""
    return [math.sin(tilt_rad), 0.0, -math.cos(tilt_rad)]


# (height above terrain m, tilt rad, fallen) with the defaults 0.45 m and 1.0 rad
CASES = [
    (0.84, 0.0, False),  # standing
    (0.46, 0.0, False),  # low but above 0.45 m
    (0.44, 0.0, True),  # below 0.45 m
    (0.84, 0.95, False),  # tilted 54 deg: under 57 deg
    (0.84, 1.05, True),  # tilted 60 deg
    (0.84, math.pi, True),  # upside down
    (math.inf, 0.0, False),  # nothing under the base (a gap, the native loop's ray missed)
    (0.30, 1.2, True),  # both
]


def test_fallen_on_numpy_by_hand():
    h = np.array([c[0] for c in CASES])
    g = np.array([_gravity(c[1]) for c in CASES])
    np.testing.assert_array_equal(terminations.fallen(h, g), [c[2] for c in CASES])
    for hi, gi, (_, _, want) in zip(h, g, CASES, strict=True):  # one state at a time (the native loop's call)
        assert bool(terminations.fallen(float(hi), gi)) is want


def test_fallen_takes_the_thresholds():
    g = np.array(_gravity(0.5))
    assert terminations.fallen(0.6, g, min_base_height_m=0.7)
    assert not terminations.fallen(0.6, g, min_base_height_m=0.5)
    assert terminations.fallen(0.84, g, max_tilt_rad=0.4)
    assert not terminations.fallen(0.84, g, max_tilt_rad=0.6)


def test_fallen_on_jax_matches_numpy_and_jits():
    import jax
    import jax.numpy as jnp

    h = jnp.array([c[0] for c in CASES], jnp.float32)
    g = jnp.array([_gravity(c[1]) for c in CASES], jnp.float32)
    out = jax.jit(terminations.fallen)(h, g)
    assert isinstance(out, jax.Array) and out.dtype == jnp.bool_
    np.testing.assert_array_equal(np.asarray(out), [c[2] for c in CASES])
    per_env = jax.vmap(terminations.fallen, in_axes=(0, 0, None, None))(h, g, 0.45, 1.0)  # the env's call
    np.testing.assert_array_equal(np.asarray(per_env), [c[2] for c in CASES])


def test_joint_stop_overshoot_by_hand_on_numpy_and_jax():
    import jax.numpy as jnp

    rng = np.array([[-0.9, 0.5], [0.0, 2.0]])           # an ankle pitch and a knee, rad
    q = np.array([[0.56, 1.0],                          # 0.06 past the ankle's upper stop
                  [-0.93, -0.2],                        # 0.03 past its lower one; the knee 0.2 past 0
                  [0.0, 1.0]])                          # inside both
    want = np.array([[0.06, 0.0], [0.03, 0.2], [0.0, 0.0]])
    np.testing.assert_allclose(terminations.joint_stop_overshoot(q, rng), want, atol=1e-12)
    out = terminations.joint_stop_overshoot(jnp.asarray(q, jnp.float32), jnp.asarray(rng, jnp.float32))
    np.testing.assert_allclose(np.asarray(out), want, atol=1e-6)
    assert terminations.JOINT_STOP_MARGIN_RAD == 0.05   # stage 04's margin: 0.06 fails, 0.03 does not


def test_torque_saturation_run_by_hand_on_numpy_and_jax():
    """The run grows by one on a step where some joint's demand exceeds what was applied, and restarts at 0
    on a step where none does; 0.5 s at 50 Hz allows 25 steps (stage 04's and the env's limit)."""
    import jax.numpy as jnp

    demanded = np.array([[70.0, 10.0], [50.0, -10.0], [5.0, -90.0]])  # [steps, joints], N m
    applied = np.array([[60.0, 10.0], [50.0, -10.0], [5.0, -60.0]])  # clipped at +-60
    run, runs = 3, []
    for d, a in zip(demanded, applied, strict=True):
        run = terminations.torque_saturation_run(run, d, a)
        runs.append(int(run))
    assert runs == [4, 0, 1]
    jrun = terminations.torque_saturation_run(jnp.int32(7), jnp.asarray(demanded), jnp.asarray(applied))
    np.testing.assert_array_equal(np.asarray(jrun), [8, 0, 8])  # each row against the same previous run
    assert terminations.torque_saturation_max_steps(0.02) == 25
    assert terminations.torque_saturation_max_steps(0.02, 0.1) == 5
