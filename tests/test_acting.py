"""gaphl.sim.acting.generate_unroll, the one rollout scan: order of set_input -> policy
-> step -> record, by hand."""

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.sim import acting


class CounterEnv:
    """state = {"pos", "cmd"}; step: pos += action."""

    @staticmethod
    def step(state, action):
        return {"pos": state["pos"] + action, "cmd": state["cmd"]}


def test_unroll_over_inputs_records_after_each_step():
    state = {"pos": jnp.float32(0.0), "cmd": jnp.float32(0.0)}
    xs = jnp.array([1.0, 2.0, 3.0])
    final, recs = jax.jit(lambda s: acting.generate_unroll(
        CounterEnv(), s, lambda st, x: 10.0 * x + st["pos"], xs,
        record=lambda nxt, action: {"pos": nxt["pos"], "action": action}))(state)
    # pos: 0 -> 0 + (10 + 0) = 10 -> 10 + (20 + 10) = 40 -> 40 + (30 + 40) = 110
    np.testing.assert_allclose(recs["action"], [10.0, 30.0, 70.0])
    np.testing.assert_allclose(recs["pos"], [10.0, 40.0, 110.0])
    assert float(final["pos"]) == 110.0


def test_set_input_changes_the_state_before_the_policy_acts_and_length_runs_without_inputs():
    state = {"pos": jnp.float32(0.0), "cmd": jnp.float32(0.0)}
    _, recs = acting.generate_unroll(CounterEnv(), state, lambda st, _: st["cmd"], jnp.array([2.0, -1.0]),
                                     record=lambda nxt, _: nxt["pos"],
                                     set_input=lambda st, c: {**st, "cmd": c})
    np.testing.assert_allclose(recs, [2.0, 1.0])  # the policy saw this step's command
    final, none = acting.generate_unroll(CounterEnv(), state, lambda st, _: jnp.float32(0.5), length=4)
    assert none is None and float(final["pos"]) == 2.0
