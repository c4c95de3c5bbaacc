"""The 500 Hz whole-body controller (the hrpsys layer of thesis appendix A.2) on ``RobotIO``.

Each tick: read the sensor frame; advance the gait generator; estimate the CoM/DCM from the
measured joints, IMU and foot F/T (``state``); close the balance loop (``stabilizer``); set the
whole-body IK tasks (feet, CoM, trunk attitude, hands, gaze, posture) and solve them with PlaCo's
kinematics QP on Pinocchio; apply the thermal torque limiter; write the joint references.

The kinematic model PlaCo integrates is the *commanded* robot: its floating base is pinned to the
planned stance foot every tick, so it never drifts. Its base velocity and waist height are what
the gait generator asks of the robot and are published as the localization's control input.

API for skills (all times are the controller's clock, i.e. sim time): ``walk``, ``walk_velocity``,
``replace_footsteps``, ``stop``, ``move_hand``, ``hold_hand``, ``release_hand_target``, ``grasp``,
``release``, ``look_at``, ``go_to_posture``, ``set_torque_limits``.
"""

from __future__ import annotations

import enum
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import placo

from keizoku.control.footsteps import Footstep
from keizoku.control.gait import GaitGenerator, GaitParams, GaitTargets
from keizoku.control.hands import HandController, external_wrench
from keizoku.control.stabilizer import Stabilizer, StabilizerParams
from keizoku.control.state import MeasuredState, StateEstimator
from keizoku.control.torque_limiter import TorqueLimiter, limiter_params_from_servo
from keizoku.robot.description import DRIVES, JOINT_NAMES, JOINTS, SERVO_GAINS, STAND_POSTURE, URDF_PATH
from keizoku.robot_io import JointCommand, RobotIO

log = logging.getLogger(__name__)


UPPER_BODY = [j.name for j in JOINTS if not any(k in j.name for k in ("hip", "knee", "ankle"))]
ARM_WORDS = ("collar", "shoulder", "elbow", "wrist")


def _is_arm(name: str) -> bool:
    return any(w in name for w in ARM_WORDS)


def make_thermal_limiter(tau_c: float = 0.1, margin: float = 10.0) -> TorqueLimiter:
    """The thesis's torque limiter (ch. 3 §4-5) for this robot's stiff position servos.

    The joint model of Eq. 3.21 for a stiff servo on a quasi-static load is its stiffness
    (``limiter_params_from_servo``); tau_c = 0.1 s is well above the servos' own time constants.
    """
    kp = np.array([SERVO_GAINS[j.drive][0] for j in JOINTS])
    kv = np.array([SERVO_GAINS[j.drive][1] for j in JOINTS])
    armature = np.array([DRIVES[j.drive].armature for j in JOINTS])
    params = limiter_params_from_servo(kp, kv, armature, tau_c, margin=margin)
    return TorqueLimiter(params, q_min=np.array([j.lower for j in JOINTS]), q_max=np.array([j.upper for j in JOINTS]))


class ControlState(enum.Enum):
    STARTING = "starting"  # moving from the initial posture to the controller's stance
    STANDING = "standing"
    WALKING = "walking"
    FALLEN = "fallen"


POSTURES = {"stand": 1.02, "crouch": 0.84}
W_FEET, W_COM, W_TRUNK, W_HAND, W_POSTURE = 100.0, 100.0, 10.0, 10.0, 1.0
KNEE_MIN = 0.15  # rad: the least knee bend the IK commands (see WholeBodyController.__init__)


@dataclass
class ControllerParams:
    gait: GaitParams = field(default_factory=GaitParams)
    stabilizer: StabilizerParams = field(default_factory=StabilizerParams)
    start_duration: float = 1.5  # s, blend from the initial posture to the stance
    fall_tilt: float = math.radians(30.0)
    fall_dcm_error: float = 0.25  # m: the DCM this far from the commanded one ...
    fall_dcm_time: float = 0.3  # s: ... for this long cannot be recovered
    arm_posture: dict = field(default_factory=lambda: {
        k: v for k, v in STAND_POSTURE.items() if not any(w in k for w in ("hip", "knee", "ankle"))})


@dataclass(frozen=True)
class ControlStatus:
    """What one tick did and what the controller wants (published every tick)."""

    stamp: float
    state: ControlState
    fall_reason: str | None
    support: str
    target_base_velocity: np.ndarray  # (6,) vx vy vz wx wy wz, base frame (localization input)
    target_waist_height: float  # m, base_link height above the gait frame's floor
    target_base_pose: np.ndarray  # 4x4 commanded base_link pose in the gait frame
    measured: MeasuredState | None
    remaining_footsteps: int
    tick_seconds: float


class WholeBodyController:
    """Balance, walking and manipulation at the control rate, over any ``RobotIO``."""

    def __init__(self, io: RobotIO, params: ControllerParams | None = None):
        self.io = io
        self.params = params or ControllerParams()
        self.dt = io.control_period
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.robot = placo.HumanoidRobot(str(URDF_PATH))
        # The IK keeps the knees bent at least KNEE_MIN: at the straight-knee singularity the
        # knee's column of the foot Jacobian has no component along the leg, so a solver that
        # reached it never bends the knee again. door_carry_valve seed 0: the rear leg, stretched
        # as the body rose onto the step, locked straight (knee 0.000), the swing foot stayed
        # 6 cm below its target and its toe hit the step's edge.
        for side in ("left", "right"):
            lo, hi = self.robot.get_joint_limits(f"{side}_knee")
            self.robot.set_joint_limits(f"{side}_knee", max(float(lo), KNEE_MIN), float(hi))
        self.solver = placo.KinematicsSolver(self.robot)
        self.solver.enable_joint_limits(True)
        self.solver.enable_velocity_limits(True)
        self.solver.dt = self.dt
        self._qidx = np.array([self.robot.model.joints[self.robot.model.getJointId(n)].idx_q for n in JOINT_NAMES])
        self._lower = np.array([j.lower for j in JOINTS])
        self._upper = np.array([j.upper for j in JOINTS])
        self._q_lo, self._q_hi = self._lower + 1e-6, self._upper - 1e-6  # references stay inside

        frame = io.read()
        self._sync_model_to(frame.q)
        self.tasks = placo.WalkTasks()
        self.tasks.initialize_tasks(self.solver, self.robot)
        # Task priorities by weight: the feet and the CoM carry the robot and must win over the
        # hands (a hand reaching forward must not pull the body off its feet), the trunk stays
        # upright, the posture only regularises what is left.
        self.tasks.left_foot_task.configure("left_foot", "soft", W_FEET, W_FEET)
        self.tasks.right_foot_task.configure("right_foot", "soft", W_FEET, W_FEET)
        self.tasks.com_task.configure("com", "soft", W_COM)
        self.tasks.trunk_orientation_task.configure("trunk", "soft", W_TRUNK)
        posture = {n: float(frame.q[i]) for i, n in enumerate(JOINT_NAMES) if n in UPPER_BODY}
        posture.update(self.params.arm_posture)
        self._posture = posture
        # One posture task for the torso and head, one per arm: an arm's is lifted while its hand
        # has a target, so the rest posture does not fight the reach.
        self.posture_task = self._joints_task(self._torso_targets(with_neck=True))
        self._arm_posture: dict[str, object | None] = {
            side: self._joints_task({n: v for n, v in posture.items() if _is_arm(n) and n.startswith(side)})
            for side in ("left", "right")}
        self.hands = HandController(self.solver, self.robot, W_HAND)
        self.gaze_task = None

        self.gait = GaitGenerator(self.robot, self.params.gait)
        self.estimator = StateEstimator(self.gait.omega)
        self.stabilizer = Stabilizer(self.params.stabilizer)
        self._ankle_idx = {s: (JOINT_NAMES.index(f"{s}_ankle_roll"), JOINT_NAMES.index(f"{s}_ankle_pitch"))
                           for s in ("left", "right")}
        self.com_height = self.params.gait.com_height
        self._com_height_target = self.com_height
        self.limiter = None
        self.torque_limits: np.ndarray | None = None
        self.state = ControlState.STARTING
        self.fall_reason: str | None = None
        self._t0 = frame.stamp
        self._start_com = np.array(self.robot.com_world())
        self.dcm_error = np.zeros(2)
        self._dcm_out_time = 0.0
        self._prev_base = np.array(self.robot.get_T_world_fbase())
        self._hand_close = {"left": False, "right": False}
        self.status: ControlStatus | None = None

    # --- skill API -----------------------------------------------------------------------------
    def walk(self, footsteps: Sequence[Footstep]) -> None:
        """Walk a footstep list (gait frame); while walking, replaces the remaining footsteps."""
        self._require_upright()
        self.gait.walk(footsteps)

    def walk_velocity(self, vx: float, vy: float, wz: float) -> None:
        self._require_upright()
        self.gait.walk_velocity(vx, vy, wz)

    def replace_footsteps(self, footsteps: Sequence[Footstep]) -> bool:
        """Replace the footsteps after the one in flight (online footstep correction)."""
        return self.gait.replace_remaining(list(footsteps))

    def stop(self) -> None:
        """Finish the current step, bring the feet together and stand."""
        self.gait.stop()

    def halt(self) -> None:
        """Finish the step in flight and stand where the feet are (an operator's stop: rest within a step)."""
        self.gait.halt()

    def move_hand(self, side: str, T_target: np.ndarray, duration: float, frame: str = "gait") -> None:
        """Move the palm to ``T_target`` (4x4, in ``frame``: "gait" or "base") over ``duration`` s."""
        self.move_hand_path(side, [T_target], [duration], frame)

    def move_hand_path(self, side: str, waypoints: Sequence[np.ndarray], durations: Sequence[float],
                       frame: str = "gait") -> None:
        self.hands.move_path(side, list(waypoints), list(durations), self._now(), frame)
        task = self._arm_posture.get(side)
        if task is not None:
            self.solver.remove_task(task)
            self._arm_posture[side] = None

    def release_hand_target(self, side: str) -> None:
        """Hand back to the posture task (arm goes to its rest posture)."""
        self.hands.clear(side)
        if self._arm_posture.get(side) is None:
            self._arm_posture[side] = self._joints_task(
                {n: v for n, v in self._posture.items() if _is_arm(n) and n.startswith(side)})

    def set_hand_impedance(self, side: str, enabled: bool) -> None:
        self.hands.set_impedance(side, enabled)

    def grasp(self, side: str) -> None:
        self._hand_close[side] = True

    def release(self, side: str) -> None:
        self._hand_close[side] = False

    def hand_state(self, side: str) -> str:
        """The hand's report in the newest sensor frame: "open", "closed" (on nothing) or "holding"."""
        return str(self.io.read().hand_state[side])

    def wrist_wrench(self, side: str) -> np.ndarray:
        """The environment's wrench on ``side``'s hand (6,: force N, moment N m), gait-frame axes,
        the hand's weight removed (``hands.external_wrench``), from the newest sensor frame."""
        T = np.array(self.robot.get_T_world_frame(f"{side}_hand"))
        w = self.io.read().wrenches[f"{side}_hand"]
        return external_wrench(T, w, self.hands.extra_mass[side])

    def measured_palm_pose(self, side: str) -> np.ndarray:
        """The palm pose (4x4, gait frame) the *measured* joints give, anchored at the soles.

        Forward kinematics of the encoders (the state estimator's Pinocchio model, updated every
        tick) from each sole in contact, taken where the gait planned it (as the state estimator
        takes its feet), to ``side``'s palm; the positions averaged over the feet. Where the hand
        really is, body compliance included (e.g. how far a rim it holds has really turned),
        which the commanded model's palm (``palm pose``) does not show.
        """
        m, d = self.estimator.model, self.estimator.data
        palm = d.oMf[m.getFrameId(f"{side}_palm")]
        measured = self.status.measured if self.status is not None else None
        feet = [f for f in self.gait.standing_feet()
                if measured is None or measured.contact.get(f.side, True)] or list(self.gait.standing_feet())
        poses = [f.matrix @ (d.oMf[m.getFrameId(f"{f.side}_foot")].inverse() * palm).homogeneous for f in feet]
        T = np.array(poses[0])
        T[:3, 3] = np.mean([P[:3, 3] for P in poses], axis=0)
        return T

    def look_at(self, point: np.ndarray | None) -> None:
        """Point the head camera at ``point`` (gait frame); None returns the head to rest."""
        if point is None:
            if self.gaze_task is not None:
                self.solver.remove_task(self.gaze_task)
                self.gaze_task = None
                self._torso_posture(with_neck=True)
            return
        self._gaze_point = np.asarray(point, dtype=float)
        if self.gaze_task is None:
            self.gaze_task = self.solver.add_axisalign_task("head_camera", np.array([1.0, 0, 0]), np.array([1.0, 0, 0]))
            self.gaze_task.configure("gaze", "soft", 0.5)
            # The neck leaves the rest posture while it gazes: held there (weight 1 against the
            # gaze's 0.5) it pitched 15 of the 39 deg it can, and the box on the table stayed
            # below the image from the grasp stance (32 deg below the optical axis).
            self._torso_posture(with_neck=False)

    def _torso_targets(self, with_neck: bool) -> dict:
        """The rest posture's torso and head joints (the neck's only ``with_neck``)."""
        return {n: v for n, v in self._posture.items()
                if not _is_arm(n) and (with_neck or not n.startswith("neck"))}

    def _torso_posture(self, with_neck: bool) -> None:
        self.solver.remove_task(self.posture_task)
        self.posture_task = self._joints_task(self._torso_targets(with_neck))

    def go_to_posture(self, name: str) -> None:
        if name not in POSTURES:
            raise ValueError(f"unknown posture {name!r}; known: {', '.join(POSTURES)} "
                             "('seated' needs a vehicle seat and the drive skill, which do not exist yet)")
        if self.gait.walking:
            raise ValueError("cannot change posture while walking; stop first")
        self._com_height_target = POSTURES[name]

    def lean(self, waist_pitch: float) -> None:
        """Set the torso's waist-pitch posture target [rad] (0: upright; forward is positive).

        Leaning moves the shoulders forward for a two-hand reach over a table (the box carry); the
        CoM task moves the pelvis back to balance it. Skills ramp it: the target is applied at once.
        """
        joint = next(j for j in JOINTS if j.name == "waist_pitch")
        if not math.isfinite(waist_pitch):
            raise ValueError("waist pitch must be finite")
        # Kept in the rest posture too: the torso's posture task is rebuilt when a gaze starts or ends.
        self._posture["waist_pitch"] = float(min(max(waist_pitch, joint.lower), joint.upper))
        self.posture_task.set_joint("waist_pitch", self._posture["waist_pitch"])

    def set_elbow_hint(self, side: str, point: np.ndarray | None, weight: float = 0.3) -> None:
        """Pull ``side``'s elbow softly toward ``point`` (gait frame; None removes the hint).

        The arm has two joints more than a palm pose needs; without a hint the IK leaves the elbow
        where the solve drifts it. A two-hand squeeze needs the elbows out, or the forearms, whose
        wrist ends are flush with the palms, rest on the box's top edges. Weighted well below the
        hand tasks, it shapes the arm without moving the palm.
        """
        hints = self.__dict__.setdefault("_elbow_hints", {})
        task = hints.pop(side, None)
        if task is not None:
            self.solver.remove_task(task)
        if point is None:
            return
        task = self.solver.add_position_task(f"{side}_elbow_link", np.asarray(point, dtype=float))
        task.configure(f"{side}_elbow_hint", "soft", float(weight))
        hints[side] = task

    def set_torque_limits(self, tau_max: np.ndarray | None) -> None:
        """Per-joint torque limits from the thermal estimator (None: no limiting)."""
        if tau_max is not None:
            tau_max = np.asarray(tau_max, dtype=float)
            if tau_max.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(tau_max)):
                raise ValueError("torque limits must be finite, one per joint")
            if self.limiter is None:
                self.limiter = make_thermal_limiter()
        self.torque_limits = tau_max

    # --- the tick ------------------------------------------------------------------------------
    def tick(self) -> ControlStatus:
        """One control period: read, estimate, plan, solve, write. Does not advance the backend."""
        t_start = time.perf_counter()
        frame = self.io.read()
        now = frame.stamp
        if self.state is ControlState.FALLEN:
            return self._publish(now, None, t_start)
        # Sole forces for touchdown adaptation; the stabiliser's foot force difference correction
        # (from the last tick) on the feet's height targets, handed over to the gait at lift-off.
        forces = {s: float(frame.wrenches[f"{s}_foot"][2]) for s in ("left", "right")}
        g = self.gait.step(self.dt, forces, self.stabilizer.foot_height_correction())
        if self.gait.folded:
            self.stabilizer.reset_foot_height()
        T_base = np.array(self.robot.get_T_world_fbase())  # the commanded base before this solve
        R_model = T_base[:3, :3]
        measured = self.estimator.update(frame.q, frame.dq, frame.imu.orientation, frame.imu.gyro, frame.wrenches,
                                         g.T_left, g.T_right, R_model, self.dt)
        dcm_error = measured.dcm_error
        self.dcm_error = dcm_error
        self._check_fall(measured, dcm_error)
        if self.state is ControlState.FALLEN:
            return self._publish(now, measured, t_start)

        com_ref = g.com.copy()
        # Posture changes (crouch/stand) move the CoM height gently while standing.
        self.com_height += min(max(self._com_height_target - self.com_height, -0.1 * self.dt), 0.1 * self.dt)
        com_ref[2] += self.com_height - self.params.gait.com_height
        if self.state is ControlState.STARTING:
            a = min(1.0, (now - self._t0) / self.params.start_duration)
            s = a * a * (3 - 2 * a)
            com_ref = (1 - s) * self._start_com + s * com_ref
            if a >= 1.0:
                self.state = ControlState.STANDING
        self.tasks.update_tasks(g.T_left, g.T_right, com_ref, g.trunk_rotation)
        self.hands.update(now, T_base, frame.wrenches, self.dt)
        if self.gaze_task is not None:
            cam = np.array(self.robot.get_T_world_frame("head_camera"))[:3, 3]
            d = self._gaze_point - cam
            n = np.linalg.norm(d)
            if n > 1e-3:
                self.gaze_task.targetAxis_world = d / n
        self.robot.update_kinematics()
        self.solver.solve(True)
        # No re-anchoring of the model on its stance foot (PlaCo's ensure_on_floor): with the feet
        # tasks weighted 100x the rest the model does not drift, and re-anchoring it each tick on
        # the IK's own (slightly off) stance-foot yaw fed back into the next solve and grew into a
        # tick-to-tick yaw oscillation that felled the robot in long turns.
        q_ref = self.robot.state.q[self._qidx].copy()
        if self.state is not ControlState.STARTING:
            st = self.stabilizer.update(self.gait.zmp_reference(), dcm_error, {"left": g.T_left, "right": g.T_right},
                                        frame.wrenches, self.dt, self.gait.walking)
            for side, (roll, pitch) in st.ankle_offsets.items():
                i_roll, i_pitch = self._ankle_idx[side]
                q_ref[i_roll] += roll
                q_ref[i_pitch] += pitch
        if self.limiter is not None and self.torque_limits is not None:
            q_ref = self.limiter.update(q_ref, frame.tau, self.torque_limits, self.dt)
        q_ref = np.minimum(np.maximum(q_ref, self._q_lo), self._q_hi)  # np.clip's wrappers cost more
        self.io.write(JointCommand(q_ref=q_ref, hand_close=dict(self._hand_close)))
        if self.gait.walking:
            self.state = ControlState.WALKING
        elif self.state is ControlState.WALKING:
            self.state = ControlState.STANDING
        return self._publish(now, measured, t_start, g)

    # --- internals -----------------------------------------------------------------------------
    def _joints_task(self, targets: dict):
        task = self.solver.add_joints_task()
        task.set_joints(targets)
        task.configure("posture", "soft", W_POSTURE)
        return task

    def _now(self) -> float:
        return self.io.time

    def _require_upright(self) -> None:
        if self.state is ControlState.FALLEN:
            raise RuntimeError(f"the robot has fallen ({self.fall_reason}); it cannot walk")

    def _sync_model_to(self, q: np.ndarray) -> None:
        """Start the commanded model at the measured joints, feet on the gait frame's floor."""
        for name, v in zip(JOINT_NAMES, q):
            self.robot.set_joint(name, float(v))
        self.robot.update_kinematics()
        TL = np.array(self.robot.get_T_world_left())
        TR = np.array(self.robot.get_T_world_right())
        mid = (TL[:3, 3] + TR[:3, 3]) / 2
        yaw = math.atan2(TL[1, 0] + TR[1, 0], TL[0, 0] + TR[0, 0])
        T_mid = np.eye(4)
        c, s = math.cos(yaw), math.sin(yaw)
        T_mid[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T_mid[:3, 3] = [mid[0], mid[1], min(TL[2, 3], TR[2, 3])]
        self.robot.set_T_world_fbase(np.linalg.inv(T_mid) @ np.array(self.robot.get_T_world_fbase()))
        self.robot.update_kinematics()

    def _check_fall(self, m: MeasuredState, dcm_error: np.ndarray) -> None:
        """A fall: the pelvis tilted past the limit, or the capture point stayed outside the
        recoverable band for ``fall_dcm_time`` (a landing jolt spikes it for a few ticks)."""
        reason = None
        err = math.hypot(float(dcm_error[0]), float(dcm_error[1]))
        self._dcm_out_time = self._dcm_out_time + self.dt if err > self.params.fall_dcm_error else 0.0
        if m.tilt > self.params.fall_tilt:
            reason = f"pelvis tilted {math.degrees(m.tilt):.0f} deg (limit {math.degrees(self.params.fall_tilt):.0f})"
        elif self._dcm_out_time > self.params.fall_dcm_time:
            reason = (f"capture point {100 * err:.0f} cm off for {self._dcm_out_time:.2f} s: "
                      "the CoM left the support")
        if reason is not None:
            self.state = ControlState.FALLEN
            self.fall_reason = reason
            self.gait.trajectory = None
            log.warning("fall detected: %s", reason)

    def _publish(self, now: float, measured: MeasuredState | None, t_start: float,
                 g: GaitTargets | None = None) -> ControlStatus:
        T = np.array(self.robot.get_T_world_fbase())
        R, P = T[:3].tolist(), self._prev_base[:3].tolist()
        # Base velocity of the commanded model, in the base frame (the gait's target velocity):
        # v = R^T (p - p_prev) / dt, w = vee(dR - dR^T) / (2 dt) with dR = R_prev^T R (in floats:
        # a dozen numpy calls on 3x3 arrays cost more than the arithmetic).
        (r00, r01, r02, r03), (r10, r11, r12, r13), (r20, r21, r22, r23) = R
        (p00, p01, p02, p03), (p10, p11, p12, p13), (p20, p21, p22, p23) = P
        dt = self.dt
        d0, d1, d2 = r03 - p03, r13 - p13, r23 - p23
        v = [(r00 * d0 + r10 * d1 + r20 * d2) / dt, (r01 * d0 + r11 * d1 + r21 * d2) / dt,
             (r02 * d0 + r12 * d1 + r22 * d2) / dt]
        # dR(i, j) = sum_k P[k][i] R[k][j], written out (a closure call per term costs more)
        dt2 = 2 * dt
        w = [((p02 * r01 + p12 * r11 + p22 * r21) - (p01 * r02 + p11 * r12 + p21 * r22)) / dt2,
             ((p00 * r02 + p10 * r12 + p20 * r22) - (p02 * r00 + p12 * r10 + p22 * r20)) / dt2,
             ((p01 * r00 + p11 * r10 + p21 * r20) - (p00 * r01 + p10 * r11 + p20 * r21)) / dt2]
        self._prev_base = T
        self.status = ControlStatus(
            stamp=now, state=self.state, fall_reason=self.fall_reason,
            support=g.support if g is not None else "both",
            target_base_velocity=np.array(v + w), target_waist_height=R[2][3],
            target_base_pose=T, measured=measured, remaining_footsteps=len(self.gait.remaining_footsteps()),
            tick_seconds=time.perf_counter() - t_start)
        return self.status
