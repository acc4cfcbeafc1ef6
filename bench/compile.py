"""Compile time of the env's step (one process, no persistent cache): what `make test` pays per env program.

    python bench/compile.py [--recipe walk_flat] [--num-envs 8]
    XLA_FLAGS=--xla_backend_optimization_level=0 python bench/compile.py --recipe walk_terrain

Prints the first reset (compile + run), the step's lowering (Python tracing) and XLA compile, the HLO size,
and 50 steps' run time. Works on commits before the batch-level step too (there the per-env step is vmapped
here), so a worktree of an older commit gives the before/after of a refactor (results/bench/cpu.md).
"""

from __future__ import annotations

import argparse
import inspect
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"

# isort: off
import gaphl.core.quiet_mjx  # noqa: E402, F401  (first: drops mujoco.mjx's "Failed to import warp" lines)
# isort: on
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from gaphl.rl import recipes  # noqa: E402
from gaphl.sim import env as env_lib  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default="walk_flat")
    ap.add_argument("--num-envs", type=int, default=8)
    a = ap.parse_args()
    n = a.num_envs
    env = env_lib.GaphlEnv(recipes.get(a.recipe).env)
    batched = "backend" in inspect.signature(env_lib.GaphlEnv.__init__).parameters  # the batch-level step
    reset = jax.jit(env.reset if batched else jax.vmap(env.reset))
    step = jax.jit(env.step if batched else jax.vmap(env.step))
    t = time.perf_counter()
    state = reset(jax.random.split(jax.random.PRNGKey(0), n))
    jax.block_until_ready(state.obs)
    t_reset = time.perf_counter() - t
    action = jnp.zeros((n, env.action_size))
    t = time.perf_counter()
    lowered = step.lower(state, action)
    t_lower = time.perf_counter() - t
    t = time.perf_counter()
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t
    jax.block_until_ready(compiled(state, action).obs)
    t = time.perf_counter()
    for _ in range(50):
        state = compiled(state, action)
    jax.block_until_ready(state.obs)
    t_run = time.perf_counter() - t
    hlo = lowered.as_text()
    print(f"{a.recipe}, {n} envs, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}: reset (compile + run) "
          f"{t_reset:.1f} s, step lowering {t_lower:.1f} s, compile {t_compile:.1f} s, "
          f"HLO {len(hlo) / 1e6:.2f} MB ({hlo.count('stablehlo.while')} while loops), 50 steps {t_run:.2f} s")


if __name__ == "__main__":
    main()
