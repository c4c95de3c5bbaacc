"""The robot description: one URDF that MuJoCo and Pinocchio both load and agree on."""

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from keizoku.robot import description as D
from keizoku.sim.robot import robot_spec, stand_posture

FRAMES = ["left_foot", "right_foot", "left_hand", "right_hand", "left_palm", "right_palm",
          "head_link", "head_camera", "head_camera_optical", "head_lidar", "imu_link", "trunk"]


def test_committed_urdf_is_generated_from_description():
    assert D.URDF_PATH.read_text() == D.build_urdf()


def test_joint_list_follows_the_thesis():
    names = D.JOINT_NAMES
    assert len(names) == 33
    legs = [n for n in names if "hip" in n or "knee" in n or "ankle" in n]
    arms = [n for n in names if any(k in n for k in ("collar", "shoulder", "elbow", "wrist"))]
    assert (len(legs), len(arms)) == (12, 16)
    assert {"waist_roll", "waist_pitch", "waist_yaw", "neck_yaw", "neck_pitch"} <= set(names)
    # Table 1 identities: ratio x Kt x I_lim = torque limit (within 0.1 N m... Table 1 rounds).
    for drive in D.DRIVES.values():
        assert drive.joint_ratio * drive.kt_nm_per_a * drive.current_limit_a == pytest.approx(
            drive.torque_limit_nm, abs=1.0)
    j = {x.name: x for x in D.JOINTS}
    assert math.degrees(j["right_knee"].upper) == pytest.approx(158.9)
    assert math.degrees(j["right_hip_pitch"].lower) == pytest.approx(-121.4)
    assert (math.degrees(j["left_hip_roll"].lower), math.degrees(j["left_hip_roll"].upper)) == pytest.approx((-30.0, 41.5))
    assert j["left_knee"].torque_limit == pytest.approx(679.9)
    assert j["left_elbow"].torque_limit == pytest.approx(287.2)


def test_size_and_mass_are_jaxon_like():
    model = pin.buildModelFromUrdf(str(D.URDF_PATH), pin.JointModelFreeFlyer())
    data = model.createData()
    q = pin.neutral(model)
    pin.framesForwardKinematics(model, data, q)
    head_top = data.oMf[model.getFrameId("head_link")].translation[2] + 0.17
    sole = data.oMf[model.getFrameId("left_foot")].translation[2]
    assert 1.85 <= head_top - sole <= 1.98
    assert 125.0 <= D.total_mass() <= 135.0


def _pin_model():
    model = pin.buildModelFromUrdf(str(D.URDF_PATH), pin.JointModelFreeFlyer())
    return model, model.createData()


def test_mujoco_and_pinocchio_agree_on_frames_and_mass():
    spec = robot_spec()
    m = spec.compile()
    d = mujoco.MjData(m)
    model, data = _pin_model()
    assert mujoco.mj_getTotalmass(m) == pytest.approx(sum(i.mass for i in model.inertias[1:]), abs=1e-9)
    rng = np.random.default_rng(3)
    lo = np.array([j.lower for j in D.JOINTS])
    hi = np.array([j.upper for j in D.JOINTS])
    for _ in range(20):
        qj = rng.uniform(lo, hi)
        pos = rng.uniform(-1, 1, 3)
        quat_wxyz = rng.normal(size=4)
        quat_wxyz /= np.linalg.norm(quat_wxyz)
        d.qpos[0:3], d.qpos[3:7] = pos, quat_wxyz
        for name, v in zip(D.JOINT_NAMES, qj):
            d.qpos[m.joint(name).qposadr[0]] = v
        mujoco.mj_kinematics(m, d)
        q = np.zeros(model.nq)
        q[0:3] = pos
        q[3:7] = [quat_wxyz[1], quat_wxyz[2], quat_wxyz[3], quat_wxyz[0]]  # Pinocchio is xyzw
        for name, v in zip(D.JOINT_NAMES, qj):
            q[model.joints[model.getJointId(name)].idx_q] = v
        pin.framesForwardKinematics(model, data, q)
        for frame in FRAMES:
            oMf = data.oMf[model.getFrameId(frame)]
            np.testing.assert_allclose(d.body(frame).xpos, oMf.translation, atol=1e-6, err_msg=frame)
            np.testing.assert_allclose(d.body(frame).xmat.reshape(3, 3), oMf.rotation, atol=1e-6, err_msg=frame)


def test_standing_posture_is_inside_the_ranges():
    q = stand_posture()
    assert np.all(q > [j.lower for j in D.JOINTS]) and np.all(q < [j.upper for j in D.JOINTS])
