"""Joint order and robot constants: the one place everything downstream reads them from.

Everything here is plain Python / numpy (no MuJoCo import), so the env, export and deploy code can read
it cheaply. The per-joint parameter table ``JOINT_PARAMS`` is the single source for the joint ranges,
torque and velocity limits, armature, damping and PD gains; ``model.py`` writes the MJCF from it and the
arrays below are derived from it. See ``README.md`` beside this file for the documented tables and what
the numbers are based on.

Sign conventions (all joints, both sides use the same axis vectors in the parent frame at q = 0):
pitch joints (and knee, elbow) rotate about +y, roll joints about +x, yaw joints about +z.
Positive hip/ankle/shoulder pitch swings the limb *backward*, positive knee bends the knee, negative
elbow bends the elbow, positive waist pitch leans the torso forward, positive head pitch looks down.
Positive roll moves a limb to the robot's left (abduction for the left side, adduction for the right).
Mirroring the robot about its sagittal (x-z) plane therefore keeps pitch angles and negates roll and yaw
angles: ``q_mirrored = MIRROR_SIGN * q[MIRROR_PERMUTATION]``.

Generalized coordinates: ``qpos = [base pos (3), base quat wxyz (4), joints (31) in JOINT_NAMES order]``,
``qvel = [base lin vel world (3), base ang vel local (3), joints (31)]``; actuator ``i`` drives joint ``i``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

# Actuated joints in the canonical order (policy action / observation order, deploy config order).
LEFT_LEG = ("left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch",
            "left_ankle_roll")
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


@dataclass(frozen=True)
class JointParams:
    """One row of the joint table (left side and centre joints; right side is derived by mirroring)."""

    range_rad: tuple[float, float]
    """Position limits (lower, upper) for the left/centre joint."""
    torque_limit_nm: float
    """Peak motor torque; also the actuator ctrlrange +/- bound."""
    velocity_limit_rad_s: float
    """No-load joint speed limit (used by the env's joint-limit penalty, not enforced by the model)."""
    armature_kg_m2: float
    """Reflected rotor inertia (rotor inertia x gear ratio^2)."""
    damping_nm_s_per_rad: float
    """Passive viscous joint damping in the model (on top of the PD law's kd)."""
    kp_nm_per_rad: float
    """Nominal PD stiffness used by the env (randomized there)."""
    kd_nm_s_per_rad: float
    """Nominal PD damping used by the env (randomized there)."""
    default_rad: float
    """Default standing pose angle for the left/centre joint."""


# Keyed by the joint name without the "left_"/"right_" prefix. Based on Fourier GR1 (1.65 m, 55 kg),
# Unitree H1/G1 and Booster T1 public specs, scaled to this robot's size (see README.md).
JOINT_PARAMS: dict[str, JointParams] = {
    #                      range_rad       tau    vel   armature damping  kp     kd    default
    "hip_pitch": JointParams((-2.2, 0.9), 150.0, 15.0, 0.025, 0.5, 200.0, 5.0, -0.20),
    "hip_roll": JointParams((-0.4, 1.5), 150.0, 15.0, 0.025, 0.5, 200.0, 5.0, 0.0),
    "hip_yaw": JointParams((-1.0, 1.0), 80.0, 15.0, 0.015, 0.5, 150.0, 4.0, 0.0),
    "knee": JointParams((-0.05, 2.4), 200.0, 15.0, 0.025, 0.5, 1000.0, 10.0, 0.40),
    "ankle_pitch": JointParams((-0.9, 0.5), 60.0, 12.0, 0.020, 0.3, 400.0, 5.0, -0.20),
    "ankle_roll": JointParams((-0.3, 0.3), 30.0, 12.0, 0.010, 0.3, 50.0, 2.0, 0.0),
    "waist_yaw": JointParams((-1.5, 1.5), 60.0, 10.0, 0.015, 0.5, 100.0, 3.0, 0.0),
    "waist_roll": JointParams((-0.5, 0.5), 60.0, 10.0, 0.015, 0.5, 150.0, 4.0, 0.0),
    "waist_pitch": JointParams((-0.3, 0.9), 60.0, 10.0, 0.015, 0.5, 150.0, 4.0, 0.0),
    "head_yaw": JointParams((-1.2, 1.2), 10.0, 8.0, 0.003, 0.1, 10.0, 0.5, 0.0),
    "head_pitch": JointParams((-0.5, 0.9), 10.0, 8.0, 0.003, 0.1, 10.0, 0.5, 0.0),
    "shoulder_pitch": JointParams((-3.0, 1.2), 40.0, 12.0, 0.010, 0.3, 40.0, 1.5, 0.0),
    "shoulder_roll": JointParams((-0.3, 2.5), 40.0, 12.0, 0.010, 0.3, 40.0, 1.5, 0.15),
    "shoulder_yaw": JointParams((-2.0, 2.0), 20.0, 12.0, 0.006, 0.3, 30.0, 1.0, 0.0),
    "elbow": JointParams((-2.3, 0.3), 40.0, 12.0, 0.010, 0.3, 40.0, 1.5, -0.30),
    "wrist_yaw": JointParams((-1.5, 1.5), 8.0, 12.0, 0.003, 0.1, 10.0, 0.5, 0.0),
    "wrist_pitch": JointParams((-1.0, 1.0), 8.0, 12.0, 0.003, 0.1, 10.0, 0.5, 0.0),
    "wrist_roll": JointParams((-1.0, 1.0), 8.0, 12.0, 0.003, 0.1, 10.0, 0.5, 0.0),
}


def joint_kind(name: str) -> str:
    """Key into JOINT_PARAMS for a full joint name: 'right_hip_roll' -> 'hip_roll'."""
    for prefix in ("left_", "right_"):
        if name.startswith(prefix):
            return name[len(prefix):]
    return name


def joint_mirror_sign(name: str) -> int:
    """+1 for pitch-type joints (pitch, knee, elbow), -1 for roll and yaw joints (sagittal-plane mirror)."""
    kind = joint_kind(name)
    return -1 if (kind.endswith("_roll") or kind.endswith("_yaw")) else 1


def _mirror_name(name: str) -> str:
    if name.startswith("left_"):
        return "right_" + name[len("left_"):]
    if name.startswith("right_"):
        return "left_" + name[len("right_"):]
    return name


def joint_range_rad(name: str) -> tuple[float, float]:
    """Position range of a full joint name; right-side roll/yaw ranges are the negated, swapped left ones."""
    lo, hi = JOINT_PARAMS[joint_kind(name)].range_rad
    if name.startswith("right_") and joint_mirror_sign(name) < 0:
        return (-hi, -lo)
    return (lo, hi)


def joint_default_rad(name: str) -> float:
    """Default pose angle of a full joint name (right-side roll/yaw defaults negated)."""
    value = JOINT_PARAMS[joint_kind(name)].default_rad
    if name.startswith("right_") and joint_mirror_sign(name) < 0:
        return -value
    return value


def _column(field: str) -> np.ndarray:
    return np.array([getattr(JOINT_PARAMS[joint_kind(n)], field) for n in JOINT_NAMES], dtype=np.float32)


# Per-joint arrays, shape (31,) unless noted, in JOINT_NAMES order.
DEFAULT_POSE_RAD = np.array([joint_default_rad(n) for n in JOINT_NAMES], dtype=np.float32)
KP_NM_PER_RAD = _column("kp_nm_per_rad")
KD_NM_S_PER_RAD = _column("kd_nm_s_per_rad")
TORQUE_LIMIT_NM = _column("torque_limit_nm")
VELOCITY_LIMIT_RAD_S = _column("velocity_limit_rad_s")
ARMATURE_KG_M2 = _column("armature_kg_m2")
DAMPING_NM_S_PER_RAD = _column("damping_nm_s_per_rad")
JOINT_RANGE_RAD = np.array([joint_range_rad(n) for n in JOINT_NAMES], dtype=np.float32)  # (31, 2)
for _arr in (DEFAULT_POSE_RAD, KP_NM_PER_RAD, KD_NM_S_PER_RAD, TORQUE_LIMIT_NM, VELOCITY_LIMIT_RAD_S,
             ARMATURE_KG_M2, DAMPING_NM_S_PER_RAD, JOINT_RANGE_RAD):
    _arr.setflags(write=False)

# PD gain tables (nm/rad, nm s/rad per joint in JOINT_NAMES order), selected by ``EnvConfig.pd_gains``.
# "stiff": the table's kp/kd above (stands with zero action for 5 s: tests/test_robot.py). "soft": G1-like leg
# gains scaled to this robot's 55 kg (references: Playground g1 feetonly MJCF, IsaacLab unitree.py G1,
# unitree_rl_gym g1_config.py: hip 100-150, knee 150-200, ankle 20-40 nm/rad), upper body unchanged. Why soft:
# with the initial action noise (std x action scale 0.25 rad) a knee kp of 1000 asks 250 N m per sigma of a
# 200 N m motor, so a fresh policy vibrates and pays ~9/s of motion penalties (results/train/walk.md). Every
# gain keeps the explicit PD stable on its lightest link: kd * dt / armature < 2 at dt = 5 ms
# (tests/test_recipes.py checks it).
SOFT_LEG_GAINS: dict[str, tuple[float, float]] = {
    "hip_pitch": (150.0, 4.0), "hip_roll": (150.0, 4.0), "hip_yaw": (100.0, 3.0),
    "knee": (200.0, 6.0), "ankle_pitch": (40.0, 2.0), "ankle_roll": (20.0, 1.0),
}


def pd_gains(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(kp (31,), kd (31,)) of the gain table ``name`` ("stiff" | "soft")."""
    if name == "stiff":
        return KP_NM_PER_RAD, KD_NM_S_PER_RAD
    if name == "soft":
        kp, kd = KP_NM_PER_RAD.copy(), KD_NM_S_PER_RAD.copy()
        for i, n in enumerate(JOINT_NAMES):
            if joint_kind(n) in SOFT_LEG_GAINS:
                kp[i], kd[i] = SOFT_LEG_GAINS[joint_kind(n)]
        kp.setflags(write=False)
        kd.setflags(write=False)
        return kp, kd
    raise ValueError(f"unknown PD gain table {name!r}; choose 'stiff' or 'soft'")


PdGains = Literal["stiff", "soft"]
PD_GAIN_TABLES: tuple[str, ...] = get_args(PdGains)

# Mirror maps: joint i of the mirrored robot is MIRROR_SIGN[i] * q[MIRROR_PERMUTATION[i]] of the original.
MIRROR_PERMUTATION: tuple[int, ...] = tuple(JOINT_NAMES.index(_mirror_name(n)) for n in JOINT_NAMES)
MIRROR_SIGN: tuple[int, ...] = tuple(joint_mirror_sign(n) for n in JOINT_NAMES)


def _ids(names: tuple[str, ...]) -> tuple[int, ...]:
    return tuple(JOINT_NAMES.index(n) for n in names)


# Index tuples into JOINT_NAMES.
LEFT_LEG_JOINT_IDS = _ids(LEFT_LEG)
RIGHT_LEG_JOINT_IDS = _ids(RIGHT_LEG)
LEG_JOINT_IDS = LEFT_LEG_JOINT_IDS + RIGHT_LEG_JOINT_IDS
WAIST_JOINT_IDS = _ids(WAIST)
HEAD_JOINT_IDS = _ids(HEAD)
LEFT_ARM_JOINT_IDS = _ids(LEFT_ARM)
RIGHT_ARM_JOINT_IDS = _ids(RIGHT_ARM)
ARM_JOINT_IDS = LEFT_ARM_JOINT_IDS + RIGHT_ARM_JOINT_IDS
UPPER_BODY_JOINT_IDS = WAIST_JOINT_IDS + HEAD_JOINT_IDS + ARM_JOINT_IDS
HIP_JOINT_IDS = _ids(tuple(f"{s}_hip_{a}" for s in ("left", "right") for a in ("pitch", "roll", "yaw")))
HIP_ROLL_YAW_JOINT_IDS = _ids(tuple(f"{s}_hip_{a}" for s in ("left", "right") for a in ("roll", "yaw")))
KNEE_JOINT_IDS = _ids(("left_knee", "right_knee"))
ANKLE_JOINT_IDS = _ids(tuple(f"{s}_ankle_{a}" for s in ("left", "right") for a in ("pitch", "roll")))

# Bodies, sites and sensors (names in the MJCF).
BASE_BODY = "pelvis"  # carries the freejoint, the IMU and the depth camera

LEG_CONTACT_GEOMS = ("left_thigh", "left_shin", "right_thigh", "right_shin")
"""The thigh and shin geoms whose terrain contacts are a leg contact (``rewards.undesired_contacts``, stage
04's body-contact failure on a leg, ``EnvConfig.terminate_leg_contact``, the deploy loop's record): a knee or
shin at a step."""

BASE_FREEJOINT = "floating_base"
TORSO_BODY = "torso"
HEAD_BODY = "head"
FOOT_BODIES = ("left_foot", "right_foot")  # the ankle-roll links
FOOT_SITES = ("left_foot", "right_foot")  # on the sole, centre of the sole rectangle (z = sole plane)
IMU_SITE = "imu"  # at the pelvis origin, axes aligned with the pelvis frame
DEPTH_CAMERA_SITE = "depth_camera"  # under the pelvis; site z axis points straight down at the default pose
GYRO_SENSOR = "gyro"  # (3,) base angular velocity, IMU frame, rad/s
ACCELEROMETER_SENSOR = "accelerometer"  # (3,) specific force, IMU frame, m/s^2 (+9.81 z at rest)
ORIENTATION_SENSOR = "orientation"  # (4,) framequat wxyz of the IMU site in the world
LOCAL_LINVEL_SENSOR = "local_linvel"  # (3,) base linear velocity in the IMU frame, m/s (privileged)

# Geometry facts of the model (checked against MuJoCo in tests/test_robot.py).
SOLE_LENGTH_M = 0.22
SOLE_WIDTH_M = 0.10
FOOT_SPHERE_RADIUS_M = 0.02
STANDING_BASE_HEIGHT_M = 0.83565  # pelvis origin above the sole at DEFAULT_POSE_RAD, feet flat
STANDING_HEIGHT_M = 1.65  # top of the head above the sole at DEFAULT_POSE_RAD
DEPTH_CAMERA_HEIGHT_M = 0.74505  # depth_camera site above the sole plane when standing at the default pose
DEPTH_CAMERA_BELOW_BASE_M = 0.0906  # site below the pelvis origin (1 cm under the pelvis box)
TOTAL_MASS_KG = 55.0

# Geom groups (MJCF `group`), used for collision, ray casting and termination checks.
GEOM_GROUP_TERRAIN = 0  # floor / terrain boxes: contype=1 conaffinity=2
GEOM_GROUP_ROBOT_COLLISION = 1  # legs and feet: contype=2 conaffinity=1 (collide with terrain only)
GEOM_GROUP_ROBOT_BODY = 2  # pelvis, torso, head, arms, foot boxes: contype=0 conaffinity=0 (rays/termination)
TERRAIN_CONTYPE, TERRAIN_CONAFFINITY = 1, 2
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1

# Simulation timing.
PHYSICS_DT_S = 0.005
DECIMATION = 4
CTRL_DT_S = PHYSICS_DT_S * DECIMATION  # 0.02 s = 50 Hz policy
