"""The JAXON-like robot description: one URDF written from primitive shapes.

This module is the single source of the robot. It writes ``jaxon_like.urdf`` (committed beside
it and checked by a test to be up to date), which Pinocchio loads for control and MuJoCo compiles
through ``MjSpec`` for simulation (``keizoku.sim.robot`` adds actuators, sensors and contact
settings there). Nothing here imports MuJoCo.

Joint list, ranges and torque limits follow the thesis appendix (``thesis/ch2.md`` Tables 1-2):
33 DOF, legs 6+6, torso 3, head 2, arms 8+8. The thesis calls the hip "crotch" (股); the names
here use ``hip`` (REP-style, and what PlaCo expects: a ``left_hip_yaw`` joint); ``THESIS_NAMES``
keeps the thesis's and JAXON's hrpsys names beside them.

Frames follow REP-103: x forward, y left, z up. The root link is ``base_link`` (the pelvis). Fixed
frames: ``trunk`` (PlaCo's name for the floating base, same pose as ``base_link``), ``left_foot`` /
``right_foot`` at the sole centre (the geometry of the foot hangs from there, so the ankle F/T
sensor between ankle and foot measures the sole's contact as a real one does), ``left_hand`` /
``right_hand`` (hand after the wrist F/T sensor) with ``left_palm`` / ``right_palm`` at the grasp
point, ``imu_link``, ``head_camera`` (left camera, REP-103 body frame: x along the optical axis) and
``head_camera_optical`` (the same camera in OpenCV's z-forward convention)
and ``head_lidar`` (the spinning laser's hub; its spin is applied by the sensor model).

Reflected rotor inertia (MuJoCo ``armature``) comes from the Maxon EC-4pole 30 rotor
(3.33e-6 kg m^2) times the joint gear ratio squared of Table 1 (twice for double motors): it is
what keeps stiff position servos from oscillating, and it is the real drive's inertia.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

URDF_PATH = Path(__file__).with_name("jaxon_like.urdf")
ROTOR_INERTIA_KGM2 = 3.33e-6  # Maxon EC-4pole 30 (200 W), appendix A.1


@dataclass(frozen=True)
class DriveClass:
    """One row of thesis Table 1 (harmonic x pulley = joint ratio; tau = ratio * Kt * I)."""

    name: str
    joint_ratio: float
    kt_nm_per_a: float
    current_limit_a: float
    torque_limit_nm: float
    ratchet_nm: float
    double_motor: bool = False
    water_cooled: bool = False

    @property
    def armature(self) -> float:
        """Reflected rotor inertia [kg m^2] at the joint."""
        motors = 2 if self.double_motor else 1
        return motors * ROTOR_INERTIA_KGM2 * self.joint_ratio**2


DRIVES: dict[str, DriveClass] = {
    "hip_yaw": DriveClass("hip_yaw", 240.0, 0.0205, 69.1, 340.0, 220),
    "hip_roll": DriveClass("hip_roll", 384.0, 0.0205, 69.1, 544.0, 500),
    "hip_pitch": DriveClass("hip_pitch", 240.0, 0.0410, 69.1, 679.9, 1000, True, True),
    "knee": DriveClass("knee", 240.0, 0.0410, 69.1, 679.9, 1000, True, True),
    "ankle_pitch": DriveClass("ankle_pitch", 288.0, 0.0205, 69.1, 408.0, 220),
    "ankle_roll": DriveClass("ankle_roll", 241.5, 0.0205, 69.1, 342.1, 220),
    "waist_roll": DriveClass("waist_roll", 384.0, 0.0410, 55.2, 869.1, 1000, True),
    "waist_pitch": DriveClass("waist_pitch", 384.0, 0.0410, 55.2, 869.1, 1000, True),
    "waist_yaw": DriveClass("waist_yaw", 384.0, 0.0205, 55.2, 434.5, 220),
    "small": DriveClass("small", 460.8, 0.0205, 30.4, 287.2, 220),  # neck and all arm joints
}


# Joint PD servo gains per drive class, (kp [N m/rad], kv [N m s/rad]): the drivers' position loop,
# part of the robot as hrpsys configures it. Hip/knee kp 3e4 walked in a feasibility check here; a
# quarter of it fell. kv gives about 0.5-0.8 of critical damping with the reflected rotor inertia.
SERVO_GAINS: dict[str, tuple[float, float]] = {
    "hip_yaw": (15000.0, 150.0),
    "hip_roll": (30000.0, 300.0),
    "hip_pitch": (30000.0, 300.0),
    "knee": (30000.0, 300.0),
    "ankle_pitch": (20000.0, 200.0),
    "ankle_roll": (20000.0, 200.0),
    "waist_roll": (20000.0, 250.0),
    "waist_pitch": (20000.0, 250.0),
    "waist_yaw": (15000.0, 200.0),
    "small": (6000.0, 60.0),
}


@dataclass(frozen=True)
class JointSpec:
    """A revolute joint: name, parent/child links, origin in the parent, axis, range, drive."""

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower_deg: float
    upper_deg: float
    drive: str
    thesis_name: str
    hrpsys_name: str
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)  # fixed rotation of the joint frame

    @property
    def lower(self) -> float:
        return math.radians(self.lower_deg)

    @property
    def upper(self) -> float:
        return math.radians(self.upper_deg)

    @property
    def torque_limit(self) -> float:
        return DRIVES[self.drive].torque_limit_nm


@dataclass(frozen=True)
class LinkSpec:
    """A link's mass [kg] and one box or cylinder [m] that is both its shape and its inertia."""

    name: str
    mass: float
    shape: str  # "box" (size = x, y, z) or "cylinder" (size = radius, length, axis)
    size: tuple
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)  # shape centre = centre of mass
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    collide: bool = True
    color: tuple[float, float, float, float] = (0.55, 0.57, 0.62, 1.0)


@dataclass(frozen=True)
class FixedFrame:
    name: str
    parent: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


# Geometry [m]. Legs: hip 0.1 m either side, thigh and shin 0.42 m, ankle 0.10 m above the sole:
# the pelvis stands about 1.07 m high on straight legs and the head tops out near 1.9 m.
HIP_Y = 0.10
HIP_Z = -0.10
THIGH = 0.42
SHIN = 0.42
ANKLE_H = 0.10
FOOT_LENGTH = 0.25
FOOT_WIDTH = 0.14
FOOT_X_OFFSET = 0.025  # sole centre ahead of the ankle axis
SOLE_THICKNESS = 0.035
SHOULDER_Y = 0.24
SHOULDER_Z = 0.42
UPPER_ARM = 0.30
FOREARM = 0.26
PALM_OFFSET = 0.10  # wrist roll axis to the grasp point

GRAY = (0.55, 0.57, 0.62, 1.0)
DARK = (0.22, 0.23, 0.26, 1.0)
ORANGE = (0.85, 0.45, 0.12, 1.0)


def _rpy_from_columns(x, y, z) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of the rotation with these columns."""
    R = [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]
    pitch = math.asin(max(-1.0, min(1.0, -R[2][0])))
    if abs(math.cos(pitch)) > 1e-9:
        roll = math.atan2(R[2][1], R[2][2])
        yaw = math.atan2(R[1][0], R[0][0])
    else:  # gimbal lock: put it all in yaw
        roll, yaw = 0.0, math.atan2(-R[0][1], R[1][1])
    return roll, pitch, yaw


def _mirror(lo: float, hi: float, axis: tuple[float, float, float]) -> tuple[float, float]:
    """Left-side range from the right side's (Table 2 gives the right): roll and yaw flip."""
    if axis[1] != 0.0:  # pitch axes keep their range
        return lo, hi
    return -hi, -lo


def _leg(side: str) -> tuple[list[JointSpec], list[LinkSpec], list[FixedFrame]]:
    s = 1.0 if side == "left" else -1.0
    p = "L" if side == "left" else "R"
    # (suffix, axis, right-side range in degrees, drive, thesis name, origin in parent)
    rows = [
        ("hip_yaw", (0, 0, 1), (-58.8, 62.9), "hip_yaw", "crotch yaw", (0.0, s * HIP_Y, HIP_Z)),
        ("hip_roll", (1, 0, 0), (-41.5, 30.0), "hip_roll", "crotch roll", (0.0, 0.0, -0.06)),
        ("hip_pitch", (0, 1, 0), (-121.4, 45.0), "hip_pitch", "crotch pitch", (0.0, 0.0, 0.0)),
        ("knee", (0, 1, 0), (0.0, 158.9), "knee", "knee pitch", (0.0, 0.0, -THIGH)),
        ("ankle_pitch", (0, 1, 0), (-79.4, 84.4), "ankle_pitch", "ankle pitch", (0.0, 0.0, -SHIN)),
        ("ankle_roll", (1, 0, 0), (-60.0, 60.0), "ankle_roll", "ankle roll", (0.0, 0.0, 0.0)),
    ]
    joints, parent = [], "base_link"
    for i, (suffix, axis, (lo, hi), drive, thesis, xyz) in enumerate(rows):
        if side == "left":
            lo, hi = _mirror(lo, hi, axis)
        child = f"{side}_{suffix}_link"
        joints.append(JointSpec(f"{side}_{suffix}", parent, child, xyz, axis, lo, hi, drive,
                                f"{side} {thesis}", f"{p}LEG_JOINT{i}"))
        parent = child
    links = [
        LinkSpec(f"{side}_hip_yaw_link", 2.0, "cylinder", (0.06, 0.08, "z"), (0, 0, -0.02), collide=False),
        LinkSpec(f"{side}_hip_roll_link", 2.5, "box", (0.12, 0.10, 0.10), collide=False, color=DARK),
        LinkSpec(f"{side}_hip_pitch_link", 7.5, "box", (0.13, 0.12, THIGH - 0.06), (0, 0, -THIGH / 2)),
        LinkSpec(f"{side}_knee_link", 5.0, "box", (0.11, 0.10, SHIN - 0.06), (0, 0, -SHIN / 2)),
        LinkSpec(f"{side}_ankle_pitch_link", 1.0, "cylinder", (0.04, 0.08, "y"), collide=False, color=DARK),
        LinkSpec(f"{side}_ankle_roll_link", 1.0, "box", (0.08, 0.07, 0.06), (0, 0, -0.035), collide=False),
        # The foot hangs from the sole frame: its box's bottom face is the sole (z = 0 there).
        LinkSpec(f"{side}_foot", 2.0, "box", (FOOT_LENGTH, FOOT_WIDTH, SOLE_THICKNESS),
                 (0.0, 0.0, SOLE_THICKNESS / 2), color=DARK),
    ]
    frames = [FixedFrame(f"{side}_foot", f"{side}_ankle_roll_link", (FOOT_X_OFFSET, 0.0, -ANKLE_H))]
    return joints, links, frames


def _arm(side: str) -> tuple[list[JointSpec], list[LinkSpec], list[FixedFrame]]:
    s = 1.0 if side == "left" else -1.0
    p = "L" if side == "left" else "R"
    rows = [
        ("collar_yaw", (0, 0, 1), (-17.6, 81.4), "collar yaw", (0.0, s * 0.12, SHOULDER_Z)),
        ("shoulder_pitch", (0, 1, 0), (-180.0, 180.0), "shoulder pitch", (0.0, s * (SHOULDER_Y - 0.12), 0.0)),
        ("shoulder_roll", (1, 0, 0), (-180.0, -15.8), "shoulder roll", (0.0, 0.0, 0.0)),
        ("shoulder_yaw", (0, 0, 1), (-180.0, 180.0), "shoulder yaw", (0.0, 0.0, 0.0)),
        ("elbow", (0, 1, 0), (-125.5, 60.0), "elbow pitch", (0.0, 0.0, -UPPER_ARM)),
        ("wrist_yaw", (0, 0, 1), (-180.0, 180.0), "wrist yaw", (0.0, 0.0, 0.0)),
        ("wrist_pitch", (0, 1, 0), (-89.0, 87.0), "wrist pitch", (0.0, 0.0, -FOREARM)),
        ("wrist_roll", (1, 0, 0), (-80.0, 59.0), "wrist roll", (0.0, 0.0, 0.0)),
    ]
    joints, parent = [], "chest_link"
    for i, (suffix, axis, (lo, hi), thesis, xyz) in enumerate(rows):
        if side == "left":
            lo, hi = _mirror(lo, hi, axis)
        child = f"{side}_{suffix}_link"
        # Table 2's shoulder roll never reaches 0 (right: -180..-15.8 deg): JAXON's zero is not
        # "arm hanging straight". Its frame here is turned 20 deg toward the body, so the range's
        # end lets the arm hang about 4 deg inward and two hands can meet in front of the chest.
        rpy = (-s * math.radians(20.0), 0.0, 0.0) if suffix == "shoulder_roll" else (0.0, 0.0, 0.0)
        joints.append(JointSpec(f"{side}_{suffix}", parent, child, xyz, axis, lo, hi, "small",
                                f"{side} {thesis}", f"{p}ARM_JOINT{i}", rpy))
        parent = child
    links = [
        LinkSpec(f"{side}_collar_yaw_link", 1.5, "box", (0.08, 0.12, 0.08), (0, s * 0.06, 0), collide=False, color=DARK),
        LinkSpec(f"{side}_shoulder_pitch_link", 1.5, "cylinder", (0.05, 0.09, "y"), collide=False),
        LinkSpec(f"{side}_shoulder_roll_link", 1.5, "cylinder", (0.05, 0.08, "x"), collide=False, color=DARK),
        LinkSpec(f"{side}_shoulder_yaw_link", 2.5, "box", (0.09, 0.09, UPPER_ARM - 0.06), (0, 0, -UPPER_ARM / 2)),
        LinkSpec(f"{side}_elbow_link", 2.0, "box", (0.08, 0.08, FOREARM - 0.06), (0, 0, -FOREARM / 2)),
        LinkSpec(f"{side}_wrist_yaw_link", 0.7, "cylinder", (0.035, 0.05, "z"), (0, 0, -FOREARM + 0.03), collide=False),
        LinkSpec(f"{side}_wrist_pitch_link", 0.5, "cylinder", (0.035, 0.06, "y"), collide=False, color=DARK),
        LinkSpec(f"{side}_wrist_roll_link", 0.5, "cylinder", (0.035, 0.04, "x"), collide=False),
        # Hand after the wrist F/T sensor: a palm block with the grasp point PALM_OFFSET below.
        LinkSpec(f"{side}_hand", 1.3, "box", (0.06, 0.09, 0.12), (0, 0, -0.06), color=DARK),
    ]
    # Palm frame on the hand's inner face: z out of the palm (toward what it grasps), x along the
    # fingers (down the hand), y = z x x. The inner face is -y for the left hand, +y for the right.
    palm_rpy = _rpy_from_columns((0, 0, -1), (s, 0, 0), (0, -s, 0))
    frames = [
        FixedFrame(f"{side}_hand", f"{side}_wrist_roll_link", (0.0, 0.0, -0.03)),
        FixedFrame(f"{side}_palm", f"{side}_hand", (0.0, -s * 0.045, -(PALM_OFFSET - 0.03)), palm_rpy),
    ]
    return joints, links, frames


def _torso_and_head() -> tuple[list[JointSpec], list[LinkSpec], list[FixedFrame]]:
    joints = [
        JointSpec("waist_roll", "base_link", "waist_roll_link", (0, 0, 0.10), (1, 0, 0), -8.0, 8.0,
                  "waist_roll", "waist roll", "CHEST_JOINT0"),
        JointSpec("waist_pitch", "waist_roll_link", "waist_pitch_link", (0, 0, 0), (0, 1, 0), 0.0, 32.0,
                  "waist_pitch", "waist pitch", "CHEST_JOINT1"),
        JointSpec("waist_yaw", "waist_pitch_link", "chest_link", (0, 0, 0), (0, 0, 1), -60.5, 60.5,
                  "waist_yaw", "waist yaw", "CHEST_JOINT2"),
        JointSpec("neck_yaw", "chest_link", "neck_yaw_link", (0.0, 0, 0.52), (0, 0, 1), -32.0, 30.0,
                  "small", "neck yaw", "HEAD_JOINT0"),
        JointSpec("neck_pitch", "neck_yaw_link", "head_link", (0, 0, 0.06), (0, 1, 0), -32.0, 39.0,
                  "small", "neck pitch", "HEAD_JOINT1"),
    ]
    links = [
        LinkSpec("base_link", 14.0, "box", (0.22, 0.32, 0.16), (0, 0, -0.03)),
        LinkSpec("waist_roll_link", 1.0, "cylinder", (0.05, 0.10, "x"), collide=False, color=DARK),
        LinkSpec("waist_pitch_link", 1.5, "cylinder", (0.05, 0.10, "y"), collide=False, color=DARK),
        # Chest with the backpack (computers, batteries): its mass sits slightly behind the axis.
        LinkSpec("chest_link", 44.0, "box", (0.34, 0.40, 0.44), (-0.03, 0, 0.27)),
        LinkSpec("neck_yaw_link", 0.5, "cylinder", (0.03, 0.06, "z"), collide=False, color=DARK),
        # MultiSense SL-like head, 2.6 kg of sensor plus housing.
        LinkSpec("head_link", 3.5, "box", (0.14, 0.28, 0.16), (0.02, 0, 0.09), color=ORANGE),
    ]
    frames = [
        FixedFrame("trunk", "base_link", (0, 0, 0)),
        FixedFrame("imu_link", "base_link", (0.0, 0.0, 0.02)),
        FixedFrame("head_camera", "head_link", (0.095, 0.035, 0.07)),
        # OpenCV/ROS optical frame of the same camera: z along the optical axis, x right, y down.
        FixedFrame("head_camera_optical", "head_camera", (0, 0, 0), (-math.pi / 2, 0.0, -math.pi / 2)),
        FixedFrame("head_lidar", "head_link", (0.12, 0.0, 0.13)),  # in front of the head box
    ]
    return joints, links, frames


# The standing posture the robot starts in and the servo holds: knees bent so the stabiliser has
# room, arms away from the body (the right shoulder roll range ends at -15.8 deg).
STAND_POSTURE: dict[str, float] = {
    "right_hip_pitch": -0.35, "right_knee": 0.70, "right_ankle_pitch": -0.35,
    "left_hip_pitch": -0.35, "left_knee": 0.70, "left_ankle_pitch": -0.35,
    "waist_pitch": 0.03,
    "right_shoulder_pitch": 0.20, "right_shoulder_roll": -0.40, "right_elbow": -0.60,
    "left_shoulder_pitch": 0.20, "left_shoulder_roll": 0.40, "left_elbow": -0.60,
}


def robot_parts() -> tuple[list[JointSpec], list[LinkSpec], list[FixedFrame]]:
    """All joints (in the thesis's order: legs, torso, head, arms), links and fixed frames."""
    joints, links, frames = [], [], []
    for part in (_leg("right"), _leg("left"), _torso_and_head(), _arm("right"), _arm("left")):
        joints += part[0]
        links += part[1]
        frames += part[2]
    return joints, links, frames


JOINTS, LINKS, FRAMES = robot_parts()
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
THESIS_NAMES: dict[str, tuple[str, str]] = {j.name: (j.thesis_name, j.hrpsys_name) for j in JOINTS}


def stand_posture() -> np.ndarray:
    """The standing joint configuration, in ``JOINTS`` order, inside every joint's range."""
    q = np.array([STAND_POSTURE.get(j.name, 0.0) for j in JOINTS])
    lo = np.array([j.lower for j in JOINTS])
    hi = np.array([j.upper for j in JOINTS])
    return np.clip(q, lo + 1e-3, hi - 1e-3)



def _box_inertia(m: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    return (m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12)


def _cyl_inertia(m: float, r: float, h: float, axis: str) -> tuple[float, float, float]:
    radial = m * (3 * r * r + h * h) / 12
    along = m * r * r / 2
    return tuple(along if a == axis else radial for a in "xyz")  # type: ignore[return-value]


_AXIS_RPY = {"x": (0.0, math.pi / 2, 0.0), "y": (math.pi / 2, 0.0, 0.0), "z": (0.0, 0.0, 0.0)}


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _link_xml(link: LinkSpec) -> str:
    if link.shape == "box":
        ixx, iyy, izz = _box_inertia(link.mass, *link.size)
        geom = f'<box size="{_f(link.size)}"/>'
        rpy = link.rpy
    else:
        r, h, axis = link.size
        ixx, iyy, izz = _cyl_inertia(link.mass, r, h, axis)
        geom = f'<cylinder radius="{r:.6g}" length="{h:.6g}"/>'
        rpy = _AXIS_RPY[axis]
    origin = f'<origin xyz="{_f(link.xyz)}" rpy="{_f(rpy)}"/>'
    material = f'<material name="{link.name}_mat"><color rgba="{_f(link.color)}"/></material>'
    out = [f"  <link name={quoteattr(link.name)}>",
           f'    <inertial><origin xyz="{_f(link.xyz)}"/><mass value="{link.mass:.6g}"/>'
           f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>',
           f"    <visual>{origin}<geometry>{geom}</geometry>{material}</visual>"]
    if link.collide:
        out.append(f"    <collision>{origin}<geometry>{geom}</geometry></collision>")
    out.append("  </link>")
    return "\n".join(out)


def build_urdf() -> str:
    """The robot as URDF text. Deterministic: the committed file must equal this."""
    joints, links, frames = robot_parts()
    by_name = {link.name: link for link in links}
    lines = ['<?xml version="1.0"?>',
             "<!-- Generated by keizoku/robot/description.py: edit that, then run",
             "     `python -m keizoku.robot.description` to rewrite this file. -->",
             '<robot name="jaxon_like">',
             # MuJoCo reads this element when it compiles the URDF: keep fixed links as bodies
             # (their frames and the F/T sensors between them), and keep visual geoms out.
             '  <mujoco><compiler fusestatic="false" discardvisual="true" balanceinertia="false"/></mujoco>']
    emitted = set()

    def emit(name: str) -> None:
        if name not in emitted:
            emitted.add(name)
            if name in by_name:
                lines.append(_link_xml(by_name[name]))
            else:
                lines.append(f"  <link name={quoteattr(name)}/>")

    emit("base_link")
    for j in joints:
        emit(j.child)
        drive = DRIVES[j.drive]
        lines.append(
            f'  <joint name="{j.name}" type="revolute"><parent link="{j.parent}"/><child link="{j.child}"/>'
            f'<origin xyz="{_f(j.xyz)}" rpy="{_f(j.rpy)}"/><axis xyz="{_f(j.axis)}"/>'
            f'<limit lower="{j.lower:.6f}" upper="{j.upper:.6f}" effort="{drive.torque_limit_nm:.6g}" velocity="6.0"/>'
            f"</joint>")
    for fr in frames:
        emit(fr.name)
        lines.append(
            f'  <joint name="{fr.name}_fixed" type="fixed"><parent link="{fr.parent}"/><child link="{fr.name}"/>'
            f'<origin xyz="{_f(fr.xyz)}" rpy="{_f(fr.rpy)}"/></joint>')
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def total_mass() -> float:
    return sum(link.mass for link in LINKS)


if __name__ == "__main__":
    URDF_PATH.write_text(build_urdf())
    print(f"wrote {URDF_PATH} ({len(JOINTS)} joints, {total_mass():.1f} kg)")
