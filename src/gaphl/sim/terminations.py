"""When a robot has fallen: the thresholds shared by the env's termination, the success criterion
(``gaphl.evaluation.protocol``) and the native-MuJoCo fall checks (``gaphl.deploy.sim2sim``, ``gaphl.evaluation.play``).

Plain Python (no numpy, no JAX) so every layer can import it.
"""

from __future__ import annotations

FALL_MIN_BASE_HEIGHT_M = 0.45
"""Fallen when the base is lower than this above the terrain under it (standing: about 0.84 m, robot.constants.STANDING_BASE_HEIGHT_M)."""

FALL_MAX_TILT_RAD = 1.0
"""Fallen when the base z axis is tilted more than this from world up (57 deg)."""
