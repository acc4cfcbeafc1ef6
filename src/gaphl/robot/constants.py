"""Joint order and robot constants: the one place everything downstream reads them from.

(The robot-model issue completes this file: default pose, PD gains, torque limits, body/site names.)
"""

from __future__ import annotations

# Actuated joints in the canonical order (policy action / observation order, deploy config order).
LEFT_LEG = ("left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch", "left_ankle_roll")
RIGHT_LEG = tuple(n.replace("left_", "right_") for n in LEFT_LEG)
WAIST = ("waist_yaw", "waist_roll", "waist_pitch")
HEAD = ("head_yaw", "head_pitch")
LEFT_ARM = (
    "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow",
    "left_wrist_yaw", "left_wrist_pitch", "left_wrist_roll",
)
RIGHT_ARM = tuple(n.replace("left_", "right_") for n in LEFT_ARM)
JOINT_NAMES: tuple[str, ...] = LEFT_LEG + RIGHT_LEG + WAIST + HEAD + LEFT_ARM + RIGHT_ARM
NUM_JOINTS = len(JOINT_NAMES)  # 31
ACTION_DIM = NUM_JOINTS + 1  # 31 joint targets + gait frequency
assert NUM_JOINTS == 31
