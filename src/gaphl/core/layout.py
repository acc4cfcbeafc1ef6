"""Flat vectors from named parts: the one assembly of an observation by its layout, shared by the env (JAX,
``gaphl.sim.observations``' layouts) and the deploy runtime (numpy, the layout read from deploy.json).
Pure Python; no JAX, no MuJoCo (the robot-side runtime imports it)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

Layout = tuple[tuple[str, int], ...]
"""((part name, size), ...) in vector order."""


def assemble(layout: Sequence[tuple[str, int]], parts: Mapping[str, Any],
             concatenate: Callable = np.concatenate):
    """The flat vector of ``layout`` from its parts by name, each flattened to its size, in the layout's order
    (``concatenate``: ``np.concatenate``, or ``jnp.concatenate`` in the env). A missing, unknown or mis-sized
    part is an error naming it."""
    if set(parts) != {name for name, _ in layout}:
        raise KeyError(f"parts {sorted(parts)} do not match the layout's {[name for name, _ in layout]}")
    flat = []
    for name, size in layout:
        seg = parts[name].reshape(-1)
        if seg.shape != (size,):
            raise ValueError(f"observation part {name!r}: shape {seg.shape}, the layout says ({size},)")
        flat.append(seg)
    return concatenate(flat)


__all__ = ["Layout", "assemble"]
