"""The controller's measured state: CoM, DCM and ZMP from encoders, IMU and foot F/T only.

No ground truth: the base's roll and pitch come from the IMU's orientation estimate, the rest of
the pose from the kinematic chain anchored at the feet in contact. Each foot in contact is taken
to be where the gait put it (its planned sole pose), which is the stabiliser's frame of reference:
an error of the CoM *relative to the feet* is what tips a biped over.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from keizoku.robot.description import JOINT_NAMES, URDF_PATH

GRAVITY = 9.81
CONTACT_FORCE = 50.0  # N: below this a foot is not bearing weight


def cross3(a, b) -> np.ndarray:
    """3-vector cross product (np.cross costs ~10 us on small vectors; this works on floats)."""
    a0, a1, a2 = (float(x) for x in a)
    b0, b1, b2 = (float(x) for x in b)
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tilt_only(R: np.ndarray) -> np.ndarray:
    """The rotation ``R`` with its yaw removed (roll and pitch kept)."""
    yaw = math.atan2(R[1, 0], R[0, 0])
    c, s = math.cos(-yaw), math.sin(-yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def zmp_from_wrench(p_sole: np.ndarray, R_sole: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, float]:
    """World ZMP (x, y) of one sole's wrench (``wrench`` in the sole frame, at the sole centre)."""
    fm = (R_sole @ np.reshape(wrench, (2, 3)).T).T.ravel().tolist()  # force and moment in the world
    fz = fm[2]
    px, py = float(p_sole[0]), float(p_sole[1])
    if fz < 1e-6:
        return np.array((px, py)), 0.0
    # CoP where the horizontal moment about the sole point vanishes on the sole plane.
    return np.array((px - fm[4] / fz, py + fm[3] / fz)), fz


@dataclass(frozen=True)
class MeasuredState:
    com: np.ndarray  # (3,) gait frame
    com_velocity: np.ndarray  # (3,)
    dcm: np.ndarray  # (2,)
    zmp: np.ndarray  # (2,) from the foot F/T sensors
    foot_force: dict  # side -> vertical force [N]
    contact: dict  # side -> bool
    base_rotation: np.ndarray  # 3x3, IMU tilt with the planned yaw
    tilt: float  # rad, pelvis tilt from vertical
    dcm_error: np.ndarray  # (2,) DCM displacement from body rotation the servos did not command
    tilt_error: np.ndarray  # (2,) rad, measured pelvis tilt minus the commanded model's (x, y)


class StateEstimator:
    """Kinematic-inertial CoM estimator at control rate (Pinocchio on the measured joints).

    Position: forward kinematics from the foot in contact, with the IMU's roll and pitch.
    Velocity: not differentiated from positions (encoder noise would swamp the DCM), but
    ``c' = w x (c - p_foot) + (J_com - J_foot) q'`` with the gyro's w and the joint velocities,
    which holds while the sole does not slide; then low-passed at ``velocity_cutoff_hz``.
    """

    def __init__(self, omega: float, velocity_cutoff_hz: float = 20.0):
        self.model = pin.buildModelFromUrdf(str(URDF_PATH), pin.JointModelFreeFlyer())
        self.data = self.model.createData()
        self._qidx = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in JOINT_NAMES])
        self._vidx = np.array([self.model.joints[self.model.getJointId(n)].idx_v for n in JOINT_NAMES])
        self._foot = {s: self.model.getFrameId(f"{s}_foot") for s in ("left", "right")}
        self._imu = self.model.getFrameId("imu_link")
        self.omega = omega
        self.cutoff = velocity_cutoff_hz
        self._vel: np.ndarray | None = None
        self._evel: np.ndarray | None = None
        self.q = pin.neutral(self.model)
        self.v = np.zeros(self.model.nv)

    def reset(self) -> None:
        self._vel = None
        self._evel = None

    def update(self, q_joints: np.ndarray, dq_joints: np.ndarray, imu_quat_xyzw: np.ndarray,
               gyro: np.ndarray, wrenches: dict, T_left_plan: np.ndarray, T_right_plan: np.ndarray,
               R_model_base: np.ndarray, dt: float) -> MeasuredState:
        m, d = self.model, self.data
        q, v = self.q, self.v
        q[:3] = 0.0
        q[3:7] = tilt_quaternion(imu_quat_xyzw)
        q[self._qidx] = q_joints
        v[self._vidx] = dq_joints
        pin.forwardKinematics(m, d, q)
        pin.updateFramePlacements(m, d)
        pin.computeJointJacobians(m, d, q)
        com_b = pin.centerOfMass(m, d, q, False)
        Jv_com = pin.jacobianCenterOfMass(m, d, q, False) @ v  # base velocity is zero in v
        R_tilt = d.oMi[1].rotation
        # The gyro measures the pelvis rate in its own frame; the FK frame is the pelvis tilted.
        w_fk = R_tilt @ gyro
        forces, zmps, coms, vels, yaws = {}, {}, {}, {}, {}
        for side, T_plan in (("left", T_left_plan), ("right", T_right_plan)):
            fid = self._foot[side]
            oMf = d.oMf[fid]
            Rf, pf = oMf.rotation, oMf.translation
            # Yaw that puts this foot at its planned yaw; then translate it onto its plan.
            yaw = math.atan2(T_plan[1, 0], T_plan[0, 0]) - math.atan2(Rf[1, 0], Rf[0, 0])
            Rz = rot_z(yaw)
            p_plan = T_plan[:3, 3]
            coms[side] = Rz @ (com_b - pf) + p_plan
            Jv_f = pin.getFrameJacobian(m, d, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3] @ v
            vels[side] = Rz @ (cross3(w_fk, com_b - pf) + Jv_com - Jv_f)
            yaws[side] = yaw
            zmps[side], forces[side] = zmp_from_wrench(p_plan, Rz @ Rf, wrenches[f"{side}_foot"])
        total = forces["left"] + forces["right"]
        wl = forces["left"] / total if total > CONTACT_FORCE else 0.5
        wr = 1.0 - wl
        com = wl * coms["left"] + wr * coms["right"]
        vel = wl * vels["left"] + wr * vels["right"]
        Rz_base = rot_z(math.atan2(wl * math.sin(yaws["left"]) + wr * math.sin(yaws["right"]),
                                   wl * math.cos(yaws["left"]) + wr * math.cos(yaws["right"])))
        R_base = Rz_base @ R_tilt
        zmp = (wl * zmps["left"] + wr * zmps["right"]) if total > CONTACT_FORCE else com[:2].copy()
        a = dt / (dt + 1.0 / (2 * math.pi * self.cutoff))
        self._vel = vel if self._vel is None else (1 - a) * self._vel + a * vel
        dcm = com[:2] + self._vel[:2] / self.omega
        contact = {"left": forces["left"] > CONTACT_FORCE, "right": forces["right"] > CONTACT_FORCE}
        tilt = math.acos(max(-1.0, min(1.0, R_tilt[2, 2])))
        # The part of the DCM the joint servos do not command: the whole body rotating about the
        # support (feet rolling on an edge, ankle and contact compliance), seen by the IMU as tilt
        # relative to the commanded model's pelvis tilt, acting on the CoM's lever about the feet.
        r = com - (wl * T_left_plan[:3, 3] + wr * T_right_plan[:3, 3])
        # Both tilts have their yaw removed, so their difference is about the robot's heading
        # axes: turn it into the gait frame, where the lever r lives.
        R_err = R_tilt @ tilt_only(R_model_base).T
        theta = Rz_base @ np.array((0.5 * (R_err[2, 1] - R_err[1, 2]), 0.5 * (R_err[0, 2] - R_err[2, 0]), 0.0))
        w_world = R_base @ gyro
        e_pos = cross3(theta, r)
        e_vel = cross3((w_world[0], w_world[1], 0.0), r)
        self._evel = e_vel if self._evel is None else (1 - a) * self._evel + a * e_vel
        dcm_error = e_pos[:2] + self._evel[:2] / self.omega
        return MeasuredState(com, self._vel.copy(), dcm, zmp, forces, contact, R_base, tilt,
                             dcm_error, theta[:2].copy())


def tilt_quaternion(q_xyzw) -> tuple[float, float, float, float]:
    """The orientation ``q`` (xyzw) with its yaw removed: conj(q_yaw) * q."""
    x, y, z, w = (float(c) for c in q_xyzw)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    sz, cz = math.sin(yaw / 2), math.cos(yaw / 2)
    # conj(0, 0, sz, cz) * (x, y, z, w)
    return (cz * x + sz * y, cz * y - sz * x, cz * z - sz * w, cz * w + sz * z)
