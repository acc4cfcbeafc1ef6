"""The observation and action layout: names, sizes and slices of every vector the policy sees or emits.

One module for the env (which builds the vectors in this order), the mirror maps (which reflect them part by
part), the deploy bundle and runtime (which assemble ``o_pro`` on the robot) and the exporter. Pure Python and
numpy, no JAX: the robot-side runtime imports it.

| key | size | content |
| --- | --- | --- |
| ``o_pro`` | ``O_PRO_SIZE`` = 106 | proprioception, ``O_PRO_LAYOUT`` order |
| ``o_pro_noisy`` | 106 | the same with sensor noise (what the student sees) |
| ``o_pri`` | ``O_PRI_SIZE`` = 74 | privileged state for the teacher/critic, ``O_PRI_LAYOUT`` |
| ``height_gt`` | ``HEIGHT_MAP_SIZE`` = 425 | ground-truth height map, ``grid.HEIGHTMAP_SHAPE`` (25, 17) flattened |
| ``height_noisy`` | 425 | the same with noise, offset and dropout |
| ``o_his`` | ``HISTORY_LENGTH`` x 106 | the last noisy ``o_pro`` frames, oldest first |

Action (``ACTION_SIZE`` = 32, ``ACTION_LAYOUT``): 31 joint-target offsets (times the env's
``action_scale_rad``, added to the default pose) then the gait-frequency action (``gaphl.sim.gait``).
"""  # noqa: E501 (markdown table rows cannot wrap)

from __future__ import annotations

from gaphl.core import layout
from gaphl.core.layout import Layout
from gaphl.sim import grid
from gaphl.sim.robot import constants as rc

# the one assembly by layout (env and deploy runtime): gaphl.core.layout
assemble = layout.assemble

HISTORY_LENGTH = 10
"""Frames in ``o_his`` (0.2 s at 50 Hz): the paper does not give H; 10 frames cover a third of the slowest
gait cycle's stance and keep the student's input at about 1k values."""

O_PRO_LAYOUT: Layout = (
    ("command", 3), ("base_ang_vel", 3), ("projected_gravity", 3), ("joint_pos_minus_default", rc.NUM_JOINTS),
    ("joint_vel", rc.NUM_JOINTS), ("previous_action", rc.ACTION_DIM), ("gait", 3),
)
"""``o_pro`` parts: command (vx, vy m/s, yaw rad/s), base angular velocity (rad/s, base frame), gravity
direction in the base frame, joint position minus the default pose (rad), joint velocity (rad/s), the previous
action, gait signals (f Hz, sin 2 pi phi, cos 2 pi phi)."""

O_PRI_LAYOUT: Layout = (
    ("base_lin_vel", 3), ("joint_torque", rc.NUM_JOINTS), ("joint_acc", rc.NUM_JOINTS), ("foot_force", 6),
    ("foot_height", 2), ("base_height", 1),
)
"""``o_pri`` parts: base linear velocity (m/s, base frame), applied torque (N m), joint acceleration
(rad/s^2), world contact force on [left, right] foot (N), sole height above the terrain under it (m), base
height above the terrain under it (m)."""

ACTION_LAYOUT: Layout = (("joint_targets", rc.NUM_JOINTS), ("gait_frequency", 1))
"""Action parts: 31 joint-target offsets in ``robot.constants.JOINT_NAMES`` order, then the gait action."""


def layout_size(layout: Layout) -> int:
    """Total length of a layout's flat vector."""
    return sum(n for _, n in layout)


def layout_slices(layout: Layout) -> dict[str, slice]:
    """name -> slice into the flat vector."""
    out, start = {}, 0
    for name, n in layout:
        out[name] = slice(start, start + n)
        start += n
    return out


O_PRO_SIZE = layout_size(O_PRO_LAYOUT)  # 106
O_PRI_SIZE = layout_size(O_PRI_LAYOUT)  # 74
ACTION_SIZE = layout_size(ACTION_LAYOUT)  # 32
HEIGHT_MAP_SIZE = grid.NUM_CELLS  # 425
O_PRO_SLICES = layout_slices(O_PRO_LAYOUT)
O_PRI_SLICES = layout_slices(O_PRI_LAYOUT)
ACTION_SLICES = layout_slices(ACTION_LAYOUT)


def observation_sizes(history_length: int = HISTORY_LENGTH) -> dict[str, tuple[int]]:
    """{observation key: (size,)} of the env's observation dict (the table in the module docstring)."""
    return {
        "o_pro": (O_PRO_SIZE,), "o_pro_noisy": (O_PRO_SIZE,), "o_pri": (O_PRI_SIZE,),
        "height_gt": (HEIGHT_MAP_SIZE,), "height_noisy": (HEIGHT_MAP_SIZE,),
        "o_his": (history_length * O_PRO_SIZE,),
    }


assert ACTION_SIZE == rc.ACTION_DIM and O_PRO_SIZE == 106 and O_PRI_SIZE == 74
