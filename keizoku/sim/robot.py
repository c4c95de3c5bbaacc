"""The simulated robot: the project's URDF compiled through ``MjSpec`` plus what only a simulator has.

MuJoCo reads ``keizoku/robot/jaxon_like.urdf`` (the same file Pinocchio loads); this module adds
the free joint, position servos, rotor inertia, sensors, sites, the head camera and contact
settings in code. Choices and why:

* Physics at 1 kHz with ``implicitfast``: the servos are stiff (kp up to 3e4 N m/rad) and the
  implicit treatment of their damping keeps 1 ms steps stable where Euler rings.
* Reflected rotor inertia as ``armature`` (from Table 1's gear ratios, see
  ``keizoku.robot.description``): without it a stiff servo on a light link oscillates.
* Position servos are MuJoCo ``position`` actuators (a PD law evaluated in C every physics step),
  force-limited at the Table 1 torque limits: the hrpsys way of a position-controlled robot with
  no Python cost per physics step.
* Foot/floor contact ``solref`` 0.005 s (stiffer than MuJoCo's default 0.02): a feasibility check
  here halved walking tracking error with it; pyramidal friction cones with ``condim`` 4: rubber
  soles resist twisting (torsional friction over a 2 cm patch), which keeps the stance foot from
  yawing on the floor while the swing leg swings.
* No self-collision (robot geoms have ``contype`` 2, ``conaffinity`` 1 and world geoms
  ``contype`` 1): whole-body IK keeps limbs apart, and it saves contact work every step.
"""

from __future__ import annotations

import math

import mujoco

from keizoku.robot.description import DRIVES, JOINTS, SERVO_GAINS, URDF_PATH, stand_posture  # noqa: F401

ROBOT_CONTYPE = 2
ROBOT_CONAFFINITY = 1
PHYSICS_DT = 0.001
FOOT_SOLREF = (0.005, 1.0)
FOOT_FRICTION = (1.0, 0.02, 0.0001)

JOINT_DAMPING = 2.0  # N m s/rad, gear viscous loss
JOINT_FRICTIONLOSS = 1.0  # N m, harmonic drive static friction

FT_SITES = {"left_foot": "left_foot", "right_foot": "right_foot",
            "left_hand": "left_hand", "right_hand": "right_hand"}
CAMERA_NAME = "head_camera"
CAMERA_WIDTH = 640
CAMERA_HEIGHT = 320
CAMERA_HFOV_DEG = 80.0  # MultiSense SL: 80 x 45 deg; 640x320 gives 80 x 45.5 deg
CAMERA_FOVY_DEG = math.degrees(2 * math.atan(math.tan(math.radians(CAMERA_HFOV_DEG) / 2)
                                             * CAMERA_HEIGHT / CAMERA_WIDTH))

def robot_spec(urdf_path=URDF_PATH) -> mujoco.MjSpec:
    """The robot as an ``MjSpec`` ready for a scene to add the world into ``worldbody``."""
    try:
        spec = mujoco.MjSpec.from_file(str(urdf_path))
    except Exception as exc:  # MuJoCo raises ValueError with a multi-line message
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"robot description {urdf_path} is malformed: {first}") from None
    missing = [j.name for j in JOINTS if spec.joint(j.name) is None]
    if missing:
        raise ValueError(f"robot description {urdf_path} lacks joints: {', '.join(missing[:5])}")
    spec.modelname = "keizoku_drc"
    opt = spec.option
    opt.timestep = PHYSICS_DT
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.iterations = 50
    opt.ls_iterations = 20

    base = spec.body("base_link")
    base.add_freejoint(name="floating_base")

    for j in JOINTS:
        joint = spec.joint(j.name)
        drive = DRIVES[j.drive]
        joint.armature = drive.armature
        joint.damping = [JOINT_DAMPING, 0.0, 0.0]
        joint.frictionloss = JOINT_FRICTIONLOSS
        kp, kv = SERVO_GAINS[j.drive]
        act = spec.add_actuator(name=j.name, target=j.name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=kv)
        act.ctrlrange = [j.lower, j.upper]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-drive.torque_limit_nm, drive.torque_limit_nm]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    for geom in spec.geoms:
        geom.contype = ROBOT_CONTYPE
        geom.conaffinity = ROBOT_CONAFFINITY
    for side in ("left", "right"):
        for geom in spec.body(f"{side}_foot").geoms:
            geom.solref = list(FOOT_SOLREF)
            geom.friction = list(FOOT_FRICTION)
            geom.condim = 4

    # Sensor sites: IMU, the four F/T sensors (each between its body and the parent), lidar hub.
    spec.body("imu_link").add_site(name="imu")
    for body in FT_SITES.values():
        spec.body(body).add_site(name=f"{body}_ft")
    spec.body("left_palm").add_site(name="left_palm", size=[0.01, 0, 0])
    spec.body("right_palm").add_site(name="right_palm", size=[0.01, 0, 0])
    spec.body("head_lidar").add_site(name="head_lidar")
    spec.add_sensor(name="imu_gyro", type=mujoco.mjtSensor.mjSENS_GYRO,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="imu")
    spec.add_sensor(name="imu_accel", type=mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="imu")
    for body in FT_SITES.values():
        spec.add_sensor(name=f"{body}_force", type=mujoco.mjtSensor.mjSENS_FORCE,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"{body}_ft")
        spec.add_sensor(name=f"{body}_torque", type=mujoco.mjtSensor.mjSENS_TORQUE,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"{body}_ft")

    # MuJoCo cameras look along -z with y up; head_camera's body frame has x forward, z up.
    spec.body("head_camera").add_camera(name=CAMERA_NAME, xyaxes=[0, -1, 0, 0, 0, 1],
                                        fovy=CAMERA_FOVY_DEG)
    vis = spec.visual
    vis.global_.offwidth = max(vis.global_.offwidth, CAMERA_WIDTH, 1280)
    vis.global_.offheight = max(vis.global_.offheight, CAMERA_HEIGHT, 720)
    vis.map.znear = 0.01
    vis.map.zfar = 50.0
    return spec


def add_grasp_welds(spec: mujoco.MjSpec, graspables: dict[str, list[str]]) -> dict[tuple[str, str], str]:
    """One inactive weld per (hand, graspable body); the backend engages it only on a true reach.

    Returns:
        (hand side, body name) -> equality name.
    """
    welds = {}
    for body in graspables:
        for side in ("left", "right"):
            name = f"grasp_{side}_{body}"
            spec.add_equality(name=name, type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                              name1=f"{side}_hand", name2=body, active=False)
            welds[(side, body)] = name
    return welds
