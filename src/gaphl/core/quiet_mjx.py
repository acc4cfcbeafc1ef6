"""Import first in a stage: imports ``mujoco.mjx`` with the two lines it prints when the optional GPU backend
``warp`` is absent (``Failed to import warp: ...``, ``Failed to import mujoco_warp: ...``, on stdout, at every
import) dropped; any other line it prints is passed through. Also hides matplotlib's "No artists with labels
found to put in legend" warning (an empty panel says so on the figure instead: ``stage_io.say_if_empty``).
"""

from __future__ import annotations

import contextlib
import io
import re
import sys
import warnings

_WARP_NOISE = re.compile(r"^Failed to import (warp|mujoco_warp):")


def import_mjx_quietly() -> None:
    """Import ``mujoco.mjx`` once with its warp-absent lines dropped (a no-op if it is already imported)."""
    if "mujoco.mjx" in sys.modules:
        return
    buffer = io.StringIO()
    try:
        with contextlib.redirect_stdout(buffer):
            import mujoco.mjx  # noqa: F401
    finally:
        kept = [line for line in buffer.getvalue().splitlines() if not _WARP_NOISE.match(line)]
        if kept:
            print("\n".join(kept))


import_mjx_quietly()
warnings.filterwarnings("ignore", message="No artists with labels found to put in legend")
