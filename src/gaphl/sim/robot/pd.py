"""The joint PD law lives in :mod:`gaphl.sim.control` (one definition for env, eval, deploy runtime and
sim2sim); ``gaphl.sim.robot.pd_torque`` is kept as its public name in the robot package."""

from gaphl.sim.control import pd_torque  # noqa: F401
