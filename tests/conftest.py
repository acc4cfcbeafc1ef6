"""Test-session setup: JAX persistent compilation cache outside the repo, CPU-only, quiet logs, fast compiles.

MJX jit compiles cost 30-60 s each on a CI CPU; the persistent cache makes re-runs cheap and the
session-scoped fixtures in the test modules make each env compile once per session.

The suite compiles dozens of programs and runs each for a few steps, so it compiles with XLA's CPU backend
optimization level 0 (``TEST_XLA_FLAGS``; the stages that the smoke test starts inherit it): measured on the
2-core CPU for the env step of 8 envs, compile 45 -> 35 s on the plane and 56 -> 38 s on terrain, the first
reset 18 -> 10 s, a step 2.5x slower (20 -> 52 ms). The programs compute the same functions (no fast-math
either way); a user's run keeps XLA's default. A ``XLA_FLAGS`` already set wins.
"""

import os

TEST_XLA_FLAGS = "--xla_backend_optimization_level=0"
os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/gaphl/jax_cache"))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_configure(config):
    """Keep the collection order below across xdist workers. pytest-xdist >= 3.7 reorders the files of
    `--dist loadfile` by test count, most first (its default `--loadscope-reorder`): that queued the smoke
    module (8 tests) behind the bigger modules and started the suite's longest item about 3 minutes late
    (measured cold on the 2-core CPU, 16:03 in all)."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    """Start the long smoke-pipeline module first, so with `-n 2 --dist loadfile` the rest of the suite runs
    on the other worker beside it instead of after it."""
    items.sort(key=lambda item: 0 if item.nodeid.startswith("tests/test_smoke_pipeline.py") else 1)
