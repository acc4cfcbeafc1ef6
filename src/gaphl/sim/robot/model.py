"""Generator of the Oli-class humanoid MJCF (``oli.xml``) from one parameter table.

The kinematic/inertial table is ``LINKS`` below (one row per body: parent, offset, joint, mass, centre of
mass, and the box whose solid inertia approximates the link); the joint table (ranges, limits, armature,
damping) is ``constants.JOINT_PARAMS``. ``robot_xml()`` renders both into MJCF; ``oli.xml`` beside this file
is its committed output (``python -m gaphl.sim.robot.model`` rewrites it; a test checks they agree).

Geom groups / collision bits (see constants.py): group 1 = leg and foot collision primitives
(contype=2, conaffinity=1: they touch terrain with contype=1, conaffinity=2, never each other);
group 2 = non-colliding primitive body shapes (contype=0, conaffinity=0) for ray casting and termination
checks. Feet collide through 4 spheres at the sole corners (sphere-box is far cheaper than box-box in MJX).
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

from gaphl.sim.robot import constants as rc


@dataclass(frozen=True)
class Geom:
    """A primitive geom: ``kind`` is 'box' | 'sphere' | 'capsule'; ``size`` as in MJCF."""

    name: str
    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fromto: tuple[float, ...] | None = None
    collide: bool = False  # True: group 1 contype=2 conaffinity=1; False: group 2, no contacts


@dataclass(frozen=True)
class Link:
    """One body row: offset from the parent body frame at q = 0, its joint, mass and inertia box."""

    name: str
    parent: str
    pos: tuple[float, float, float]
    joint: str | None  # None only for the floating base
    axis: str  # 'x' | 'y' | 'z' ('' for the floating base)
    mass_kg: float
    com: tuple[float, float, float]
    inertia_box_m: tuple[float, float, float]  # full side lengths of the solid box giving the inertia
    geoms: tuple[Geom, ...] = ()
    sites: tuple[tuple[str, tuple[float, float, float], str], ...] = field(default=())  # (name, pos, quat)


_AXES = {"x": "1 0 0", "y": "0 1 0", "z": "0 0 1"}

# Segment lengths (m), all at q = 0 (straight legs, arms hanging).
HIP_Y_M, HIP_Z_M = 0.09, -0.07  # hip joint centre from the pelvis origin
THIGH_M = 0.36  # hip centre -> knee
SHIN_M = 0.36  # knee -> ankle
ANKLE_ABOVE_SOLE_M = 0.06
SOLE_BACK_M, SOLE_FRONT_M = 0.07, 0.15  # sole extent behind / in front of the ankle axis
WAIST_Z_M = 0.09  # waist yaw joint above the pelvis origin
WAIST_ROLL_Z_M = 0.04
NECK_Z_M = 0.435  # head yaw joint above the waist pitch joint
HEAD_PITCH_Z_M = 0.05
HEAD_RADIUS_M = 0.10
SHOULDER_Y_M, SHOULDER_Z_M = 0.19, 0.38  # shoulder pitch joint from the waist pitch joint
UPPER_ARM_M = 0.24  # shoulder -> elbow (0.06 + 0.18 below the shoulder-roll link)
FOREARM_M = 0.20  # elbow -> wrist yaw
# depth_camera site below the pelvis origin (just under the pelvis box)
CAMERA_BELOW_PELVIS_M = rc.DEPTH_CAMERA_BELOW_BASE_M

R = rc.FOOT_SPHERE_RADIUS_M


def _leg(side: str) -> tuple[Link, ...]:
    s = 1.0 if side == "left" else -1.0
    p = f"{side}_"
    sole_z = -ANKLE_ABOVE_SOLE_M
    sole_cx = (SOLE_FRONT_M - SOLE_BACK_M) / 2
    foot_spheres = tuple(
        Geom(f"{p}foot_sphere_{i}", "sphere", (R,), (x, y, sole_z + R), collide=True)
        for i, (x, y) in enumerate(
            [(-SOLE_BACK_M + R, 0.035), (-SOLE_BACK_M + R, -0.035), (SOLE_FRONT_M - R, 0.035),
             (SOLE_FRONT_M - R, -0.035)]
        )
    )
    return (
        Link(f"{p}hip_pitch_link", "pelvis", (0.0, s * HIP_Y_M, HIP_Z_M), f"{p}hip_pitch", "y",
             1.2, (0.0, s * 0.02, 0.0), (0.10, 0.10, 0.10)),
        Link(f"{p}hip_roll_link", f"{p}hip_pitch_link", (0.0, 0.0, 0.0), f"{p}hip_roll", "x",
             1.3, (0.0, 0.0, -0.03), (0.10, 0.10, 0.10)),
        Link(f"{p}thigh", f"{p}hip_roll_link", (0.0, 0.0, 0.0), f"{p}hip_yaw", "z",
             3.5, (0.0, 0.0, -0.15), (0.10, 0.10, 0.30),
             (Geom(f"{p}thigh", "capsule", (0.055,), fromto=(0.0, 0.0, -0.08, 0.0, 0.0, -0.30),
                   collide=True),)),
        Link(f"{p}shin", f"{p}thigh", (0.0, 0.0, -THIGH_M), f"{p}knee", "y",
             2.6, (0.0, 0.0, -0.14), (0.08, 0.08, 0.30),
             (Geom(f"{p}shin", "capsule", (0.045,), fromto=(0.0, 0.0, 0.0, 0.0, 0.0, -0.28), collide=True),)),
        Link(f"{p}ankle_pitch_link", f"{p}shin", (0.0, 0.0, -SHIN_M), f"{p}ankle_pitch", "y",
             0.1, (0.0, 0.0, 0.0), (0.04, 0.04, 0.04)),
        Link(f"{p}foot", f"{p}ankle_pitch_link", (0.0, 0.0, 0.0), f"{p}ankle_roll", "x",
             0.9, (0.03, 0.0, -0.035), (0.22, 0.10, 0.05),
             foot_spheres + (Geom(f"{p}foot_box", "box", (rc.SOLE_LENGTH_M / 2, rc.SOLE_WIDTH_M / 2, 0.025),
                                  (sole_cx, 0.0, sole_z + 0.025)),),
             ((f"{p}foot", (sole_cx, 0.0, sole_z), "1 0 0 0"),)),
    )


def _arm(side: str) -> tuple[Link, ...]:
    s = 1.0 if side == "left" else -1.0
    p = f"{side}_"
    return (
        Link(f"{p}shoulder_pitch_link", "torso", (0.0, s * SHOULDER_Y_M, SHOULDER_Z_M), f"{p}shoulder_pitch",
             "y",
             0.8, (0.0, s * 0.02, 0.0), (0.08, 0.08, 0.08)),
        Link(f"{p}shoulder_roll_link", f"{p}shoulder_pitch_link", (0.0, s * 0.04, 0.0), f"{p}shoulder_roll",
             "x",
             0.8, (0.0, 0.0, -0.03), (0.08, 0.08, 0.08),
             (Geom(f"{p}shoulder", "sphere", (0.05,)),)),
        Link(f"{p}upper_arm", f"{p}shoulder_roll_link", (0.0, 0.0, -0.06), f"{p}shoulder_yaw", "z",
             1.2, (0.0, 0.0, -0.09), (0.08, 0.08, 0.18),
             (Geom(f"{p}upper_arm", "capsule", (0.04,), fromto=(0.0, 0.0, 0.0, 0.0, 0.0, -0.16)),)),
        Link(f"{p}forearm", f"{p}upper_arm", (0.0, 0.0, -(UPPER_ARM_M - 0.06)), f"{p}elbow", "y",
             0.9, (0.0, 0.0, -0.09), (0.07, 0.07, 0.18),
             (Geom(f"{p}forearm", "capsule", (0.035,), fromto=(0.0, 0.0, 0.0, 0.0, 0.0, -0.17)),)),
        Link(f"{p}wrist_yaw_link", f"{p}forearm", (0.0, 0.0, -FOREARM_M), f"{p}wrist_yaw", "z",
             0.35, (0.0, 0.0, -0.02), (0.05, 0.05, 0.05)),
        Link(f"{p}wrist_pitch_link", f"{p}wrist_yaw_link", (0.0, 0.0, -0.04), f"{p}wrist_pitch", "y",
             0.15, (0.0, 0.0, 0.0), (0.04, 0.04, 0.04)),
        Link(f"{p}hand", f"{p}wrist_pitch_link", (0.0, 0.0, 0.0), f"{p}wrist_roll", "x",
             0.5, (0.0, 0.0, -0.06), (0.04, 0.08, 0.12),
             (Geom(f"{p}hand", "box", (0.02, 0.04, 0.06), (0.0, 0.0, -0.06)),)),
    )


# Ordered so that a depth-first walk gives the joints in constants.JOINT_NAMES order.
LINKS: tuple[Link, ...] = (
    (Link("pelvis", "world", (0.0, 0.0, rc.STANDING_BASE_HEIGHT_M), None, "",
          7.0, (0.0, 0.0, 0.0), (0.16, 0.26, 0.16),
          (Geom("pelvis", "box", (0.08, 0.13, 0.08)),),
          (("imu", (0.0, 0.0, 0.0), "1 0 0 0"),
           # x stays forward, z points down: a 180 deg rotation about x.
           (rc.DEPTH_CAMERA_SITE, (0.0, 0.0, -CAMERA_BELOW_PELVIS_M), "0 1 0 0"))),)
    + _leg("left")
    + _leg("right")
    + (
        Link("waist_yaw_link", "pelvis", (0.0, 0.0, WAIST_Z_M), "waist_yaw", "z",
             0.8, (0.0, 0.0, 0.02), (0.10, 0.10, 0.05)),
        Link("waist_roll_link", "waist_yaw_link", (0.0, 0.0, WAIST_ROLL_Z_M), "waist_roll", "x",
             0.8, (0.0, 0.0, 0.0), (0.10, 0.10, 0.05)),
        Link("torso", "waist_roll_link", (0.0, 0.0, 0.0), "waist_pitch", "y",
             15.5, (0.0, 0.0, 0.22), (0.18, 0.30, 0.40),
             (Geom("torso", "box", (0.09, 0.15, 0.20), (0.0, 0.0, 0.22)),)),
        Link("neck", "torso", (0.0, 0.0, NECK_Z_M), "head_yaw", "z",
             0.3, (0.0, 0.0, 0.02), (0.05, 0.05, 0.05)),
        Link("head", "neck", (0.0, 0.0, HEAD_PITCH_Z_M), "head_pitch", "y",
             2.0, (0.0, 0.0, HEAD_RADIUS_M), (0.16, 0.16, 0.16),
             (Geom("head", "sphere", (HEAD_RADIUS_M,), (0.0, 0.0, HEAD_RADIUS_M)),)),
    )
    + _arm("left")
    + _arm("right")
)


def _f(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _box_inertia(mass_kg: float, dims_m: tuple[float, float, float]) -> tuple[float, float, float]:
    """Principal moments of a solid box of side lengths (a, b, c): m/12 (b^2 + c^2), ..."""
    a, b, c = dims_m
    return (mass_kg / 12 * (b * b + c * c), mass_kg / 12 * (a * a + c * c), mass_kg / 12 * (a * a + b * b))


def _geom_xml(g: Geom) -> str:
    cls = "collision" if g.collide else "body_shape"
    where = f'fromto="{_f(g.fromto)}"' if g.fromto is not None else f'pos="{_f(g.pos)}"'
    return f'<geom name="{g.name}" class="{cls}" type="{g.kind}" size="{_f(g.size)}" {where}/>'


def _body_xml(link: Link, children: dict[str, list[Link]], indent: int) -> list[str]:
    pad = "  " * indent
    lines = [f'{pad}<body name="{link.name}" pos="{_f(link.pos)}">']
    inner = pad + "  "
    if link.joint is None:
        lines.append(f'{inner}<freejoint name="{rc.BASE_FREEJOINT}"/>')
    else:
        lo, hi = rc.joint_range_rad(link.joint)
        jp = rc.JOINT_PARAMS[rc.joint_kind(link.joint)]
        lines.append(
            f'{inner}<joint name="{link.joint}" axis="{_AXES[link.axis]}" range="{lo:.6g} {hi:.6g}" '
            f'armature="{jp.armature_kg_m2:.6g}" damping="{jp.damping_nm_s_per_rad:.6g}"/>'
        )
    lines.append(
        f'{inner}<inertial pos="{_f(link.com)}" mass="{link.mass_kg:.6g}" '
        f'diaginertia="{_f(_box_inertia(link.mass_kg, link.inertia_box_m))}"/>'
    )
    lines += [inner + _geom_xml(g) for g in link.geoms]
    lines += [f'{inner}<site name="{n}" pos="{_f(pos)}" quat="{q}" size="0.01"/>' for n, pos, q in link.sites]
    for child in children.get(link.name, []):
        lines += _body_xml(child, children, indent + 1)
    lines.append(f"{pad}</body>")
    return lines


def robot_xml() -> str:
    """The robot MJCF (no floor, no terrain) as a string; compiles on its own with MuJoCo."""
    children: dict[str, list[Link]] = {}
    for link in LINKS:
        children.setdefault(link.parent, []).append(link)
    body_lines = []
    for root in children["world"]:
        body_lines += _body_xml(root, children, 2)
    actuators = [
        f'    <motor name="{n}" joint="{n}" ctrlrange="{-t:.6g} {t:.6g}"/>'
        for n, t in zip(rc.JOINT_NAMES, rc.TORQUE_LIMIT_NM.tolist(), strict=True)
    ]
    return "\n".join(
        [
            "<!-- Generated by gaphl.sim.robot.model (python -m gaphl.sim.robot.model); edit the tables "
            "there, not this file. -->",
            '<mujoco model="oli">',
            '  <compiler angle="radian" autolimits="true"/>',
            f'  <option timestep="{rc.PHYSICS_DT_S}" iterations="3" ls_iterations="8" cone="pyramidal" '
            'impratio="1" integrator="Euler">',
            '    <flag eulerdamp="disable"/>',
            "  </option>",
            "  <default>",
            '    <geom rgba="0.7 0.7 0.75 1" material="robot"/>',
            '    <motor ctrllimited="true"/>',
            '    <default class="collision">',
            f'      <geom group="{rc.GEOM_GROUP_ROBOT_COLLISION}" contype="{rc.ROBOT_CONTYPE}" '
            f'conaffinity="{rc.ROBOT_CONAFFINITY}" condim="3" friction="1.0 0.02 0.01" rgba="0.85 '
            '0.45 0.2 1"/>',
            "    </default>",
            '    <default class="body_shape">',
            f'      <geom group="{rc.GEOM_GROUP_ROBOT_BODY}" contype="0" conaffinity="0" density="0"/>',
            "    </default>",
            "  </default>",
            "  <asset>",
            '    <material name="robot" rgba="0.7 0.7 0.75 1"/>',
            "  </asset>",
            "  <worldbody>",
            *body_lines,
            "  </worldbody>",
            "  <actuator>",
            *actuators,
            "  </actuator>",
            "  <sensor>",
            f'    <gyro name="{rc.GYRO_SENSOR}" site="{rc.IMU_SITE}"/>',
            f'    <accelerometer name="{rc.ACCELEROMETER_SENSOR}" site="{rc.IMU_SITE}"/>',
            f'    <framequat name="{rc.ORIENTATION_SENSOR}" objtype="site" objname="{rc.IMU_SITE}"/>',
            f'    <velocimeter name="{rc.LOCAL_LINVEL_SENSOR}" site="{rc.IMU_SITE}"/>',
            "  </sensor>",
            "</mujoco>",
            "",
        ]
    )


OLI_XML_PATH = pathlib.Path(__file__).with_name("oli.xml")


def write_robot_xml(path: pathlib.Path = OLI_XML_PATH) -> pathlib.Path:
    """Render ``robot_xml()`` to ``path`` via a temp file and an atomic rename."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(robot_xml())
    tmp.replace(path)
    return path


if __name__ == "__main__":
    print(write_robot_xml())
