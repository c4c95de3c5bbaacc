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
LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
CONTACT_FORCE = 50.0  # N: below this a foot is not bearing weight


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
    # (3,) gait frame: the base_link origin by forward kinematics from the soles (taken where the
    # gait planned them) through the measured joints, weighted as the CoM; with base_rotation,
    # where the base really is relative to the feet (body compliance included)
    base_position: np.ndarray | None = None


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
        self._wrench_key = {s: f"{s}_foot" for s in ("left", "right")}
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
        # Cost: this runs every tick on 3-vectors, where each numpy call costs more than its
        # arithmetic; so one Pinocchio pass (positions and velocities: the CoM and sole velocities
        # are J v without forming J) and the rest in Python floats, numpy only for the outputs.
        m, d = self.model, self.data
        q, v = self.q, self.v
        q[3:7] = tilt_quaternion(imu_quat_xyzw)
        q[self._qidx] = q_joints
        v[self._vidx] = dq_joints  # the base entries stay zero: velocities relative to the pelvis
        pin.forwardKinematics(m, d, q, v)
        pin.updateFramePlacements(m, d)  # every frame: others read the palms' (wbc.measured_palm_pose)
        # Values read through the fewest binding round trips (each costs more than the numbers):
        # centerOfMass returns the CoM, updateFramePlacement a sole's placement (recomputed, the
        # same product), ``homogeneous`` its rotation and translation in one conversion.
        cx, cy, cz = pin.centerOfMass(m, d, pin.KinematicLevel.VELOCITY, False).tolist()
        vcx, vcy, vcz = d.vcom[0].tolist()
        Rt = d.oMi[1].rotation.tolist()
        bx, by, bz = d.oMi[1].translation.tolist()
        gx, gy, gz = gyro.tolist() if isinstance(gyro, np.ndarray) else (float(x) for x in gyro)
        # The gyro measures the pelvis rate in its own frame; the FK frame is the pelvis tilted.
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = Rt
        wx = r00 * gx + r01 * gy + r02 * gz
        wy = r10 * gx + r11 * gy + r12 * gz
        wz = r20 * gx + r21 * gy + r22 * gz
        per_side = []
        for side, T_plan in (("left", T_left_plan), ("right", T_right_plan)):
            fid = self._foot[side]
            Rf = pin.updateFramePlacement(m, d, fid).homogeneous.tolist()  # Rf[i][j], i, j < 3: rotation
            px, py, pz = Rf[0][3], Rf[1][3], Rf[2][3]
            fvx, fvy, fvz = pin.getFrameVelocity(m, d, fid, LWA).linear.tolist()
            (t00, t01, t02, tx), (t10, t11, t12, ty), (_, _, _, tz) = T_plan[:3].tolist()
            # Yaw that puts this foot at its planned yaw; then translate it onto its plan.
            yaw = math.atan2(t10, t00) - math.atan2(Rf[1][0], Rf[0][0])
            c, s_ = math.cos(yaw), math.sin(yaw)
            dx, dy, dz = cx - px, cy - py, cz - pz
            com_s = (c * dx - s_ * dy + tx, s_ * dx + c * dy + ty, dz + tz)
            ex_, ey_ = bx - px, by - py
            base_s = (c * ex_ - s_ * ey_ + tx, s_ * ex_ + c * ey_ + ty, bz - pz + tz)
            # c' = w x (c - p_foot) + (J_com - J_foot) q'
            ux = wy * dz - wz * dy + vcx - fvx
            uy = wz * dx - wx * dz + vcy - fvy
            uz = wx * dy - wy * dx + vcz - fvz
            vel_s = (c * ux - s_ * uy, s_ * ux + c * uy, uz)
            # The sole's wrench in the world (sole frame Rz @ Rf), and its CoP on the sole plane
            # (where the horizontal moment about the sole point vanishes).
            f0, f1, f2, m0, m1, m2 = wrenches[self._wrench_key[side]].tolist()
            fz = Rf[2][0] * f0 + Rf[2][1] * f1 + Rf[2][2] * f2
            if fz < 1e-6:
                zmp_s, fz = (tx, ty), 0.0
            else:
                ax = Rf[0][0] * m0 + Rf[0][1] * m1 + Rf[0][2] * m2
                ay = Rf[1][0] * m0 + Rf[1][1] * m1 + Rf[1][2] * m2
                mx, my = c * ax - s_ * ay, s_ * ax + c * ay
                zmp_s = (tx - my / fz, ty + mx / fz)
            per_side.append((fz, com_s, vel_s, zmp_s, yaw, tx, ty, tz, base_s))
        (fl, com_l, vel_l, zmp_l, yaw_l, lx, ly, lz, base_l), (fr, com_r, vel_r, zmp_r, yaw_r, rx, ry, rz, base_r) = per_side
        total = fl + fr
        wl = fl / total if total > CONTACT_FORCE else 0.5
        wr = 1.0 - wl
        com = [wl * com_l[0] + wr * com_r[0], wl * com_l[1] + wr * com_r[1], wl * com_l[2] + wr * com_r[2]]
        vel = [wl * vel_l[0] + wr * vel_r[0], wl * vel_l[1] + wr * vel_r[1], wl * vel_l[2] + wr * vel_r[2]]
        base = [wl * base_l[0] + wr * base_r[0], wl * base_l[1] + wr * base_r[1], wl * base_l[2] + wr * base_r[2]]
        yaw_b = math.atan2(wl * math.sin(yaw_l) + wr * math.sin(yaw_r), wl * math.cos(yaw_l) + wr * math.cos(yaw_r))
        cb, sb = math.cos(yaw_b), math.sin(yaw_b)
        R_base = [[cb * r00 - sb * r10, cb * r01 - sb * r11, cb * r02 - sb * r12],
                  [sb * r00 + cb * r10, sb * r01 + cb * r11, sb * r02 + cb * r12], [r20, r21, r22]]
        if total > CONTACT_FORCE:
            zmp = (wl * zmp_l[0] + wr * zmp_r[0], wl * zmp_l[1] + wr * zmp_r[1])
        else:
            zmp = (com[0], com[1])
        a = dt / (dt + 1.0 / (2 * math.pi * self.cutoff))
        b = 1 - a
        if self._vel is None:
            self._vel = vel
        else:
            p0, p1, p2 = self._vel
            self._vel = [b * p0 + a * vel[0], b * p1 + a * vel[1], b * p2 + a * vel[2]]
        vf = self._vel
        dcm = (com[0] + vf[0] / self.omega, com[1] + vf[1] / self.omega)
        contact = {"left": fl > CONTACT_FORCE, "right": fr > CONTACT_FORCE}
        tilt = math.acos(max(-1.0, min(1.0, r22)))
        # The part of the DCM the joint servos do not command: the whole body rotating about the
        # support (feet rolling on an edge, ankle and contact compliance), seen by the IMU as tilt
        # relative to the commanded model's pelvis tilt, acting on the CoM's lever about the feet.
        r0 = com[0] - (wl * lx + wr * rx)
        r1 = com[1] - (wl * ly + wr * ry)
        r2 = com[2] - (wl * lz + wr * rz)
        # Both tilts have their yaw removed, so their difference is about the robot's heading
        # axes: turn it into the gait frame, where the lever r lives. R_err = R_tilt @ M.T with
        # M = tilt_only(R_model_base); only its off-diagonal terms are needed.
        (n00, n01, n02), (n10, n11, n12), (m20, m21, m22) = R_model_base.tolist()
        ym = -math.atan2(n10, n00)
        cm, sm = math.cos(ym), math.sin(ym)
        m00, m01, m02 = cm * n00 - sm * n10, cm * n01 - sm * n11, cm * n02 - sm * n12
        m10, m11, m12 = sm * n00 + cm * n10, sm * n01 + cm * n11, sm * n02 + cm * n12
        # err(i, j) = Rt[i] . M[j]
        ex = 0.5 * ((r20 * m10 + r21 * m11 + r22 * m12) - (r10 * m20 + r11 * m21 + r12 * m22))
        ey = 0.5 * ((r00 * m20 + r01 * m21 + r02 * m22) - (r20 * m00 + r21 * m01 + r22 * m02))
        th0, th1 = cb * ex - sb * ey, sb * ex + cb * ey  # theta = Rz_base @ (ex, ey, 0)
        # w_world = R_base @ gyro; e_pos = theta x r; e_vel = (w_world_x, w_world_y, 0) x r
        wwx = R_base[0][0] * gx + R_base[0][1] * gy + R_base[0][2] * gz
        wwy = R_base[1][0] * gx + R_base[1][1] * gy + R_base[1][2] * gz
        e_pos = (th1 * r2, -th0 * r2)
        e_vel = (wwy * r2, -wwx * r2, wwx * r1 - wwy * r0)
        if self._evel is None:
            self._evel = e_vel
        else:
            p0, p1, p2 = self._evel
            self._evel = (b * p0 + a * e_vel[0], b * p1 + a * e_vel[1], b * p2 + a * e_vel[2])
        ev = self._evel
        dcm_error = (e_pos[0] + ev[0] / self.omega, e_pos[1] + ev[1] / self.omega)
        return MeasuredState(np.array(com), np.array(vf), np.array(dcm), np.array(zmp), {"left": fl, "right": fr},
                             contact, np.array(R_base), tilt, np.array(dcm_error), np.array((th0, th1)),
                             np.array(base))


def tilt_quaternion(q_xyzw) -> tuple[float, float, float, float]:
    """The orientation ``q`` (xyzw) with its yaw removed: conj(q_yaw) * q."""
    x, y, z, w = q_xyzw.tolist() if isinstance(q_xyzw, np.ndarray) else (float(c) for c in q_xyzw)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    sz, cz = math.sin(yaw / 2), math.cos(yaw / 2)
    # conj(0, 0, sz, cz) * (x, y, z, w)
    return (cz * x + sz * y, cz * y - sz * x, cz * z - sz * w, cz * w + sz * z)
