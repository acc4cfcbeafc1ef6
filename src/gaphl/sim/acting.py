"""The one policy-rollout scan (brax's ``training.acting.generate_unroll``, for any env with a Brax-style
``step``).

Used by the eval stage's rollouts and gait trace (``gaphl.evaluation.rollout``) and stage 02's collection
block.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax


def generate_unroll(env, state, policy: Callable[[Any, Any], jax.Array], xs=None, *,
                    length: int | None = None,
                    record: Callable[[Any, jax.Array], Any] | None = None,
                    set_input: Callable[[Any, Any], Any] | None = None):
    """Rolls ``policy`` out in ``env`` for one ``jax.lax.scan``: per step ``x`` of ``xs`` (or ``length`` steps
    with ``x = None``)

        state = set_input(state, x)       # optional: what the step's input changes (a scripted command)
        action = policy(state, x)         # x: e.g. the step's PRNG key
        state = env.step(state, action)
        out = record(state, action)       # optional: the per-step record (a pytree), after the step

    Returns ``(final state, records)``, each leaf of the records stacked along a new leading time axis [T,
    ...] (``None`` without ``record``). jit-safe; batching is the env's (a vmapped ``step`` gives [T, N,
    ...]).
    """

    def step(state, x):
        if set_input is not None:
            state = set_input(state, x)
        action = policy(state, x)
        state = env.step(state, action)
        return state, (record(state, action) if record is not None else None)

    return jax.lax.scan(step, state, xs, length=length)
