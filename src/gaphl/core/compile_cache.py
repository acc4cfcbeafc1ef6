"""JAX's persistent compilation cache for every stage (a cold process reuses the programs an earlier run
compiled).

``enable()`` points ``jax_compilation_cache_dir`` at ``$GAPHL_JAX_CACHE_DIR`` (else
``$JAX_COMPILATION_CACHE_DIR``, else ``~/.cache/gaphl/jax``; ``off`` disables it) and caches every program
that took more than a second to compile. The cache is keyed by the program, the jax/XLA version and the
device, so a stale entry is never used. On a time-limited GPU machine, keep it in the machine's /tmp between
back-to-back calls (GAPHL_JAX_CACHE_DIR=/tmp/...; measured in results/train/walk.md).
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_DIR = Path.home() / ".cache" / "gaphl" / "jax"


def cache_dir() -> Path | None:
    """The cache folder, or None when ``GAPHL_JAX_CACHE_DIR=off``."""
    value = os.environ.get("GAPHL_JAX_CACHE_DIR", "") or os.environ.get("JAX_COMPILATION_CACHE_DIR", "")
    if value.lower() == "off":
        return None
    return Path(value) if value else DEFAULT_DIR


def enable() -> Path | None:
    """Turn the persistent cache on (idempotent). Returns the folder used, or None if disabled."""
    import jax

    path = cache_dir()
    if path is None:
        return None
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
