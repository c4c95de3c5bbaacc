"""``open_door``: open a latched, hinged push door with a lever handle, then walk through it.

The task as the thesis ran it (ch. 6 §3.4: "recognise the door knob and plan, walk to the door
stance, open the door, plan footsteps through"), on the world model's targets only:

``door``
    origin at the lever handle's axis on the door's near face, x = the push direction, z up.
``door_hinge``
    origin on the hinge axis at handle height, same orientation. Which side of the handle it lies
    on says which way the door swings and which way the lever points (at the hinge).

The skill holds a *door object model* (:class:`DoorModel`: the lever's length and stand-off, the
door's width and thickness, the wall; the same figures as the scene's door, mirrored here, never
imported from the simulator) and places it at the recognised pose. Sequence:

1. **stance** - walk to the handle-side stance planned in the door frame (the lever hand's
   shoulder about 0.33 m behind the grip, the body on the line it will walk through on);
2. **reach** - a joint-space arm motion to a pre-grasp stand-off 8 cm in front of the lever grip,
   planned with OMPL (RRT-Connect) and checked with python-fcl against the door model (wall,
   door panel, lever) and the chest (``keizoku.skills.arm_planning``), then a straight approach;
3. **grasp** - close the hand; the hand must report ``holding``. A missed grasp (the hand closed
   on nothing) is retried once from a fresh recognition (the targets re-read, the reach
   re-planned), then the skill fails with the reason;
4. **turn** - rotate the grip about the lever axis past the latch (60 deg; the lever stops at 70)
   with the hand's Eq. 5.3 impedance on, so it yields to the lever's own arc; the achieved turn is
   measured from the encoders (forward kinematics of the measured joints);
5. **unlatch** - push the grip along the door's arc about the hinge (10 deg) while holding the
   lever down; the achieved door angle is the measured palm's angle about the hinge;
6. **release** - open the hand, back it off, let the lever spring back;
7. **push open** - strokes of the hinge-side hand flat on the door's near face, each from a
   stance stepped forward into the doorway (clear of the panel at the angle reached so far), the
   palm swept along the door's arc with impedance on. The door angle the skill believes is a
   lower bound from proprioception: the palm cannot be where the door is, so the door is at
   least as open as the measured palm's angle about the hinge at the end of a stroke (the door
   may coast further; then the next stroke starts where the palm meets it again, seen on the
   wrist F/T). Strokes repeat up to ``open_deg``; success needs ``min_open_deg``;
8. **walk through** - to a stance ``walk_through`` m beyond the door plane (0: leave it to the
   mission).

Frames: the targets are in the map frame; commands go to the controller's gait frame through
``SkillContext.gait_from_map`` (as ``walk`` does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from keizoku.control.footsteps import footsteps_towards
from keizoku.control.hands import _exp, _rotvec
from keizoku.skills.arm_planning import (
    ArmKinematics,
    ArmPlanner,
    Obstacles,
    PlanningError,
)
from keizoku.skills.base import (
    Category,
    Parameter,
    Phase,
    Skill,
    SkillBehaviour,
    Status,
    controller_ready,
    upright,
    wrap_angle,
)
from keizoku.skills.walk import STEP_TIME_S, stance_of
from keizoku.world_model.types import pose6_to_matrix


# --------------------------------------------------------------------------------------------
# The door object model (mirrors the scene's door: keizoku/sim/scenes/parts.py add_door_wall)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DoorModel:
    """Known geometry of the door, in the ``door`` target frame (see the module doc) [m, rad]."""

    width: float = 0.90  # DOOR_WIDTH
    height: float = 2.00  # DOOR_HEIGHT
    thickness: float = 0.04  # DOOR_THICKNESS
    wall_thickness: float = 0.12  # DOOR_WALL_THICKNESS
    opening_width: float = 0.94  # DOOR_OPENING_WIDTH
    opening_height: float = 2.05  # DOOR_OPENING_HEIGHT
    lever_length: float = 0.12  # HANDLE_LEVER_LENGTH
    lever_standoff: float = 0.05  # HANDLE_STANDOFF: lever axis to the door face
    lever_radius: float = 0.011
    grip_along: float = 0.08  # the grasp point along the lever from its axis
    latch_max: float = math.radians(45.0)  # the latch releases somewhere in 35-45 deg
    handle_max: float = math.radians(70.0)  # HANDLE_MAX_DEG: the lever's stop
    max_open: float = math.radians(100.0)  # DOOR_MAX_OPEN_DEG

    def grip_closed(self, h: float) -> np.ndarray:
        """Grasp frame on the near lever (door closed, lever at rest): z into the door, fingers down."""
        T = np.eye(4)
        z, x = np.array([1.0, 0, 0]), np.array([0, 0, -1.0])
        T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        T[:3, 3] = (-(self.lever_standoff + self.lever_radius), h * self.grip_along, 0.0)
        return T


def rot_about(axis: np.ndarray, angle: float, point: np.ndarray) -> np.ndarray:
    """4x4 rotation by ``angle`` about the line through ``point`` along unit ``axis``."""
    T = np.eye(4)
    R = _exp(np.asarray(axis, dtype=float) * angle)
    T[:3, :3] = R
    T[:3, 3] = point - R @ point
    return T


class DoorGeometry:
    """The door model placed at the recognised pose (gait frame), with the hinge side ``h``.

    Args:
        T_gait_door: the ``door`` target in the gait frame (4x4).
        hinge_in_door: the ``door_hinge`` origin expressed in the door frame (3,).
        model: the object model.
    """

    def __init__(self, T_gait_door: np.ndarray, hinge_in_door: np.ndarray, model: DoorModel = DoorModel()):
        self.T = np.asarray(T_gait_door, dtype=float)
        self.m = model
        self.hinge = np.array([hinge_in_door[0], hinge_in_door[1], 0.0])
        self.h = 1.0 if hinge_in_door[1] >= 0 else -1.0
        self.radius = float(abs(hinge_in_door[1]))  # lever axis to hinge axis

    # --- in the door frame ------------------------------------------------------------------
    def swing(self, theta: float) -> np.ndarray:
        """The door's motion by ``theta`` (open) about the hinge, in the door frame."""
        return rot_about(np.array([0, 0, self.h]), theta, self.hinge)

    def lever_turn(self, phi: float) -> np.ndarray:
        """The lever's turn by ``phi`` (free end down) about its axis, in the door frame."""
        axis_pt = np.array([-self.m.lever_standoff, 0.0, 0.0])
        return rot_about(np.array([-self.h, 0.0, 0.0]), phi, axis_pt)

    def grip(self, theta: float = 0.0, phi: float = 0.0) -> np.ndarray:
        """Grasp frame in the gait frame with the door at ``theta`` and the lever at ``phi``."""
        return self.T @ self.swing(theta) @ self.lever_turn(phi) @ self.m.grip_closed(self.h)

    def face_point(self, r: float, theta: float, z: float) -> tuple[np.ndarray, np.ndarray]:
        """(point, normal) on the near face ``r`` from the hinge, height ``z`` above the handle, gait frame."""
        p0 = np.array([0.0, self.hinge[1] - self.h * r, z, 1.0])
        S = self.swing(theta)
        p = self.T @ S @ p0
        n = self.T[:3, :3] @ S[:3, :3] @ np.array([1.0, 0, 0])
        return p[:3], n

    def to_door(self, p_gait: np.ndarray) -> np.ndarray:
        return (np.linalg.inv(self.T) @ np.append(p_gait[:3], 1.0))[:3]

    def angle_of(self, p_gait: np.ndarray, r_ref: np.ndarray) -> float:
        """Opening angle of ``p_gait`` about the hinge relative to the closed-door point ``r_ref``
        (both in the gait frame), positive opening."""
        a = self.to_door(p_gait)[:2] - self.hinge[:2]
        b = self.to_door(r_ref)[:2] - self.hinge[:2]
        ang = math.atan2(b[0] * a[1] - b[1] * a[0], b @ a)
        return self.h * ang

    def pose2d(self, x_d: float, y_d: float) -> tuple[float, float, float]:
        """A stance (x, y, yaw) in the gait frame from door-frame coordinates, facing the push."""
        p = self.T @ np.array([x_d, y_d, 0.0, 1.0])
        return float(p[0]), float(p[1]), math.atan2(self.T[1, 0], self.T[0, 0])

    # --- obstacles for the arm planner ------------------------------------------------------
    def obstacles(self, theta: float = 0.0, lever: bool = True) -> Obstacles:
        """The wall beside the opening, the door panel at ``theta`` and the lever (gait frame)."""
        m, h, T = self.m, self.h, self.T
        obs = Obstacles()
        wall_x = self.hinge[0] - m.wall_thickness / 2  # the hinge is on the wall's far face
        jamb_hinge = self.hinge[1]
        jamb_other = self.hinge[1] - h * m.opening_width
        z_floor = -self._handle_height()
        for name, y0, y1 in (("wall_hinge_side", jamb_hinge, jamb_hinge + h * 2.0),
                             ("wall_handle_side", jamb_other, jamb_other - h * 2.0)):
            B = np.eye(4)
            B[:3, 3] = (wall_x, (y0 + y1) / 2, z_floor + 1.5)
            obs.box(name, T @ B, (m.wall_thickness, abs(y1 - y0), 3.0))
        B = np.eye(4)
        B[:3, 3] = (wall_x, (jamb_hinge + jamb_other) / 2, z_floor + m.opening_height + 0.5)
        obs.box("lintel", T @ B, (m.wall_thickness, m.opening_width, 1.0))
        P = np.eye(4)
        P[:3, 3] = (m.thickness / 2, self.hinge[1] - h * (0.01 + m.width / 2), z_floor + 0.01 + m.height / 2)
        obs.box("door_panel", T @ self.swing(theta) @ P, (m.thickness, m.width, m.height))
        if lever:
            S = T @ self.swing(theta)
            a = np.array([-m.lever_standoff, 0.0, 0.0, 1.0])
            b = np.array([-m.lever_standoff, h * m.lever_length, 0.0, 1.0])
            obs.capsule("lever", (S @ a)[:3], (S @ b)[:3], m.lever_radius)
            c = np.array([0.0, 0.0, 0.0, 1.0])
            obs.capsule("spindle", (S @ a)[:3], (S @ c)[:3], 0.03)  # spindle and rose
        return obs

    def _handle_height(self) -> float:
        return float(self.T[2, 3])  # the map's floor is z = 0; the target is at handle height


# --------------------------------------------------------------------------------------------
# The behaviour
# --------------------------------------------------------------------------------------------
STANCE_X = -0.39  # feet midpoint behind the door face for the lever grasp [m]
STANCE_Y = 0.30  # toward the hinge from the lever axis: the line the robot walks through on [m]
SHOULDER = (-0.03, 0.24, 0.52)  # shoulder from the stance (x, |y|) and above the base [m]
PREGRASP = 0.08  # stand-off of the pre-grasp along the palm normal [m]
APPROACH_OVERSHOOT = 0.06  # the guarded approach goes this far past the recognised grip [m]
APPROACH_SPEED = 0.06  # m/s along the palm normal
PUSH_RADIUS = 0.42  # the push hand's contact on the door, from the hinge [m]
PUSH_Z = 0.25  # above the handle: the contact height (shoulder - 0.25 m: a long reach) [m]
REACH_MAX = 0.52  # horizontal shoulder-to-palm distance the push strokes stay within [m]
BODY_FRONT = 0.17  # from the stance: the chest, toes and a margin [m]
BODY_HALF = 0.30  # half-width of the body with the arms at rest [m]
CONTACT_N = 4.0  # N along the door normal on the wrist F/T: the palm touches the door


class OpenDoorBehaviour(SkillBehaviour):
    """The phases of the module docstring as a state machine, ticked by the tree (10 Hz)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._reset()

    def initialise(self) -> None:
        super().initialise()
        self._reset()

    def _reset(self) -> None:
        self.stage = "idle"
        self.stage_t0 = 0.0
        self.deadline = math.inf
        self.attempts = 0
        self.door: DoorGeometry | None = None
        self.kin = ArmKinematics()
        self.planner = ArmPlanner(self.kin, seed=int(self.params.get("seed", 0)))
        self.turned = 0.0
        self.opened = 0.0  # the door angle the skill believes (a lower bound) [rad]
        self.unlatched = 0.0
        self.strokes = 0
        self.log_lines: list[str] = []
        self.report: dict = {}
        self._t_plan = 0.0
        self._stroke_to = 0.0
        self._corrections = 0
        self._touch: float | None = None

    # --- helpers -----------------------------------------------------------------------------
    def _note(self, text: str) -> None:
        self.feedback_message = text
        self.log_lines.append(f"t={self.now:.1f} {text}")
        self.log.info("%s: %s", self.name, text)

    def _go(self, stage: str, timeout: float) -> None:
        self.stage = stage
        self.stage_t0 = self.now
        self.deadline = self.now + timeout

    def _elapsed(self) -> float:
        return self.now - self.stage_t0

    @property
    def lever_hand(self) -> str:
        side = self.params["lever_hand"]
        if side != "auto":
            return side
        # The lever points at the hinge; the hand on the far side of the hinge reaches it.
        return "right" if self.door is None or self.door.h > 0 else "left"

    @property
    def push_hand(self) -> str:
        return "left" if self.lever_hand == "right" else "right"

    def _read_door(self) -> str | None:
        """Place the door model at the targets; a reason when they are missing."""
        snap = self.context.snapshot()
        targets = snap.value("targets")
        if not targets or "door" not in targets:
            return "no 'door' target in the world model"
        if "door_hinge" not in targets:
            return "no 'door_hinge' target in the world model"
        T_map_door = pose6_to_matrix(np.asarray(targets["door"].pose, dtype=float))
        p_hinge = np.asarray(targets["door_hinge"].pose, dtype=float)[:3]
        hinge_d = (np.linalg.inv(T_map_door) @ np.append(p_hinge, 1.0))[:3]
        if not 0.5 < abs(hinge_d[1]) < 1.2 or abs(hinge_d[0]) > 0.2:
            return (f"the door_hinge target is not where a hinge can be ({hinge_d[0]:.2f}, {hinge_d[1]:.2f} m "
                    "from the handle in the door frame)")
        T_gait_map = self.context.gait_from_map(snap)
        self.door = DoorGeometry(T_gait_map @ T_map_door, hinge_d)
        return None

    def _measured_palm(self, side: str) -> np.ndarray:
        """The palm's pose from the measured joints (encoders) and the commanded base (gait frame)."""
        js = self.context.snapshot().value("joint_state")
        self.kin.set_state(self.controller.base_pose(), dict(zip(js.names, js.q)))
        return self.kin.frame(f"{side}_palm")

    def _stance_error(self, goal: tuple[float, float, float]) -> tuple[float, float]:
        x, y, yaw = stance_of(*self.controller.standing_feet())
        return math.hypot(goal[0] - x, goal[1] - y), abs(wrap_angle(goal[2] - yaw))

    def _walk_to(self, goal: tuple[float, float, float], step_length: float = 0.15) -> bool:
        """Send footsteps to ``goal`` (gait frame); False when already there."""
        d, a = self._stance_error(goal)
        if d < 0.02 and a < math.radians(2.0):
            return False
        left, right = self.controller.standing_feet()
        steps = footsteps_towards(left, right, goal[0], goal[1], goal[2], step_length=step_length)
        self.controller.walk(steps)
        self._walk_timeout = 4.0 + 1.5 * STEP_TIME_S * (len(steps) + 2)
        return True

    def _walk_done(self) -> bool:
        return not self.controller.walking and self.controller.state == "standing"

    def _arc(self, T0: np.ndarray, motion, n: int) -> list[np.ndarray]:
        return [motion(k / n) @ T0 for k in range(1, n + 1)]

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> Status | None:
        m, p = DoorModel(), self.params
        if not math.degrees(m.latch_max) < p["turn_deg"] < math.degrees(m.handle_max):
            return self.fail(f"turn_deg must be past the latch ({math.degrees(m.latch_max):.0f} deg) and short of "
                             f"the lever's stop ({math.degrees(m.handle_max):.0f} deg), got {p['turn_deg']:g}")
        if not 2.5 < p["unlatch_deg"] <= 20.0:
            return self.fail(f"unlatch_deg must be in (2.5, 20] deg, got {p['unlatch_deg']:g}")
        if not 0.0 < p["min_open_deg"] <= p["open_deg"] <= math.degrees(m.max_open) - 5.0:
            return self.fail(f"need 0 < min_open_deg <= open_deg <= {math.degrees(m.max_open) - 5.0:.0f} deg, got "
                             f"{p['min_open_deg']:g} and {p['open_deg']:g}")
        why = self._read_door()
        if why:
            return self.fail(why)
        self._begin_attempt()
        return None

    def _begin_attempt(self) -> None:
        self.attempts += 1
        d = self.door
        goal = d.pose2d(STANCE_X, d.h * STANCE_Y)
        self._stance_goal = goal
        self._note(f"attempt {self.attempts}: stance at ({goal[0]:.2f}, {goal[1]:.2f}) for the "
                   f"{self.lever_hand} hand on the lever")
        if self._walk_to(goal, step_length=0.2):
            self._go("stance", self._walk_timeout)
        else:
            self._go("stance", 5.0)

    def step(self) -> Status:
        c = self.controller
        if c.fallen:
            return self.fail(f"fell while opening the door ({self.stage}): {c.fall_reason}")
        if self.now > self.deadline:
            return self.fail(f"timed out in the {self.stage} stage after {self._elapsed():.1f} s")
        handler = getattr(self, f"_stage_{self.stage}")
        return handler()

    # --- 1. stance ---------------------------------------------------------------------------
    def _stage_stance(self) -> Status:
        if not self._walk_done():
            return Status.RUNNING
        d, a = self._stance_error(self._stance_goal)
        if d > 0.05 or a > math.radians(4.0):
            if self._elapsed() > 1.0 and self._walk_to(self._stance_goal, step_length=0.2):
                return Status.RUNNING
        return self._plan_reach()

    # --- 2. reach (OMPL + fcl) ---------------------------------------------------------------
    def _plan_reach(self) -> Status:
        why = self._read_door()  # the latest recognition, seen from the stance
        if why:
            return self.fail(f"at the door stance: {why}")
        side, d = self.lever_hand, self.door
        # Stance correction from the fresh recognition (thesis ch. 6 §3.4): the target seen from
        # here may have moved against the one walked to (odometry drift).
        goal = d.pose2d(STANCE_X, d.h * STANCE_Y)
        err, yaw_err = self._stance_error(goal)
        if (err > 0.025 or yaw_err > math.radians(3.0)) and self._corrections < 2:
            self._corrections += 1
            self._stance_goal = goal
            self._note(f"stance corrected by {100 * err:.1f} cm, {math.degrees(yaw_err):.1f} deg from the latest "
                       "recognition")
            if self._walk_to(goal, step_length=0.2):
                self._go("stance", self._walk_timeout)
                return Status.RUNNING
        js = self.context.snapshot().value("joint_state")
        if js is None:
            return self.fail("no joint_state in the world model to plan the reach from")
        self.kin.set_state(self.controller.base_pose(), dict(zip(js.names, js.q)))
        grip = d.grip()
        pre = grip.copy()
        pre[:3, 3] -= PREGRASP * grip[:3, 2]
        try:
            plan = self.planner.plan(side, pre, d.obstacles(0.0), time_limit=2.0)
        except PlanningError as exc:
            return self.fail(f"reach to the door lever: {exc}")
        self._t_plan += plan.planning_time_s
        self.report["reach_plan"] = {"waypoints": len(plan.palms), "duration_s": plan.duration,
                                     "planning_time_s": plan.planning_time_s,
                                     "collision_checks": self.planner.checks}
        self.controller.set_hand_impedance(side, False)
        self.controller.release(side)
        self.controller.move_hand_path(side, plan.palms, plan.durations)
        self._reach_plan, self._reach_obstacles, self._reach_hits = plan, d.obstacles(0.0), set()
        self._note(f"reach planned: {len(plan.palms)} waypoints, {plan.duration:.1f} s "
                   f"({1000 * plan.planning_time_s:.0f} ms OMPL)")
        self._go("reach", plan.duration + 3.0)
        return Status.RUNNING

    def _stage_reach(self) -> Status:
        # The controller tracks the plan's palm waypoints with whole-body IK, not its joints:
        # check the *executed* arm (encoders) against the same door model as it goes.
        side = self.lever_hand
        self._measured_palm(side)
        q = self.kin.arm_q(side)
        self._reach_hits.update(self.planner.collisions(side, q, self._reach_obstacles, self_check=False))
        if not self.controller.hand_done(side):
            return Status.RUNNING
        dev = float(np.max(np.abs(q - self._reach_plan.joints[-1])))
        self.report["reach_executed"] = {"contacts": sorted(self._reach_hits), "joint_deviation_rad": dev}
        if self._reach_hits:
            self._note(f"the executed reach touched {', '.join(sorted(self._reach_hits))} of the door model")
        # A guarded approach along the palm normal: up to APPROACH_OVERSHOOT past the recognised
        # grip, stopping where the wrist F/T feels the lever (the recognised depth may be off by
        # centimetres; the grasp tolerates 2 cm).
        grip = self.door.grip()
        end = grip.copy()
        end[:3, 3] += APPROACH_OVERSHOOT * grip[:3, 2]
        self.controller.set_hand_impedance(side, True)
        self.controller.move_hand(side, end, (PREGRASP + APPROACH_OVERSHOOT) / APPROACH_SPEED)
        self._touch: float | None = None
        self._go("approach", (PREGRASP + APPROACH_OVERSHOOT) / APPROACH_SPEED + 3.0)
        return Status.RUNNING

    def _stage_approach(self) -> Status:
        side = self.lever_hand
        z = self.door.grip()[:3, 2]
        push = float(-self.controller.wrist_wrench(side)[:3] @ z)
        if push > CONTACT_N:
            hold = self.controller.palm_pose(side, "gait")
            self.controller.move_hand(side, hold, 0.3)  # stay where the lever stopped the palm
            self._touch = push
            self._go("settle", 2.0)
            return Status.RUNNING
        if not self.controller.hand_done(side):
            return Status.RUNNING
        self._go("settle", 2.0)  # no contact felt: close anyway, the hand's report decides
        return Status.RUNNING

    def _stage_settle(self) -> Status:
        if not self.controller.hand_done(self.lever_hand) or self._elapsed() < 0.4:
            return Status.RUNNING
        self.controller.set_hand_impedance(self.lever_hand, False)
        self.controller.grasp(self.lever_hand)
        self._go("grasp", 2.0)
        return Status.RUNNING

    # --- 3. grasp (missed-grasp detection and one retry) -------------------------------------
    def _stage_grasp(self) -> Status:
        if self._elapsed() < 0.3:
            return Status.RUNNING
        side = self.lever_hand
        state = self.controller.hand_state(side)
        err = np.linalg.norm(self._measured_palm(side)[:3, 3] - self.door.grip()[:3, 3])
        touch = "no contact felt" if self._touch is None else f"contact {self._touch:.0f} N"
        if state == "holding":
            # Haptic correction of the recognised door: the lever is where the hand holds it.
            palm = self._measured_palm(side)
            delta = palm[:3, 3] - self.door.grip()[:3, 3]
            self.door.T[:3, 3] += delta
            self.report["touch_correction_m"] = delta.tolist()
            self._note(f"lever grasped ({touch}); the door model moved by "
                       f"({100 * delta[0]:.1f}, {100 * delta[1]:.1f}, {100 * delta[2]:.1f}) cm to the held lever")
            self.controller.set_hand_impedance(side, True)
            self._turn_start = palm
            phi = self.params["turn_deg"] * math.pi / 180
            d = self.door
            self.controller.move_hand_path(side, [d.grip(0.0, phi * k / 6) for k in range(1, 7)], [0.4] * 6)
            self._go("turn", 6.0)
            return Status.RUNNING
        reason = (f"missed grasp: the {side} hand closed on nothing at the lever (hand reports "
                  f"'{state}', {touch} on the approach; the palm is {100 * err:.1f} cm from the recognised grip)")
        self._note(reason)
        self.controller.release(side)
        back = self.controller.palm_pose(side, "gait")
        back[:3, 3] -= 0.10 * back[:3, 2]
        self.controller.move_hand(side, back, 1.0)
        if self.attempts >= 2 or not self.params["retry"]:
            self.reason = reason
            self._final_reason = f"{reason}; gave up after {self.attempts} attempts"
            self._go("give_up", 3.0)
            return Status.RUNNING
        self._retry_reason = reason
        self._go("retract_for_retry", 3.0)
        return Status.RUNNING

    def _stage_retract_for_retry(self) -> Status:
        if not self.controller.hand_done(self.lever_hand):
            return Status.RUNNING
        why = self._read_door()  # a fresh recognition: the targets as they are now
        if why:
            return self.fail(f"{self._retry_reason}; retry: {why}")
        self._begin_attempt()
        return Status.RUNNING

    def _stage_give_up(self) -> Status:
        if not self.controller.hand_done(self.lever_hand):
            return Status.RUNNING
        self.controller.release_hand_target(self.lever_hand)
        return self.fail(self._final_reason)

    # --- 4. turn the lever past the latch ----------------------------------------------------
    def _stage_turn(self) -> Status:
        side = self.lever_hand
        if not self.controller.hand_done(side) or self._elapsed() < 2.9:
            return Status.RUNNING
        if self.controller.hand_state(side) != "holding":
            return self.fail(f"lost the lever while turning it (hand reports '{self.controller.hand_state(side)}')")
        T1 = self._measured_palm(side)
        axis = self.door.T[:3, :3] @ np.array([-self.door.h, 0.0, 0.0])
        self.turned = float(_rotvec(T1[:3, :3] @ self._turn_start[:3, :3].T) @ axis)
        f = self.controller.wrist_wrench(side)
        self.report["turned_deg"] = math.degrees(self.turned)
        if self.turned < self.door.m.latch_max:
            return self.fail(f"the lever turned only {math.degrees(self.turned):.0f} deg (the latch needs up "
                             f"to {math.degrees(self.door.m.latch_max):.0f}); wrist force {np.linalg.norm(f[:3]):.0f} N")
        self._note(f"lever turned {math.degrees(self.turned):.0f} deg (encoders), wrist force "
                   f"{np.linalg.norm(f[:3]):.0f} N")
        th = math.radians(self.params["unlatch_deg"])
        phi = math.radians(self.params["turn_deg"])
        d = self.door
        self._push_start = T1
        self.controller.move_hand_path(side, [d.grip(th * k / 5, phi) for k in range(1, 6)], [0.6] * 5)
        self._go("unlatch", 8.0)
        return Status.RUNNING

    # --- 5. unlatch: push along the arc while holding the lever down -------------------------
    def _stage_unlatch(self) -> Status:
        side = self.lever_hand
        if not self.controller.hand_done(side) or self._elapsed() < 3.5:
            return Status.RUNNING
        T = self._measured_palm(side)
        self.unlatched = self.door.angle_of(T[:3, 3], self._push_start[:3, 3])
        self.opened = max(self.opened, self.unlatched)
        self.report["unlatched_deg"] = math.degrees(self.unlatched)
        f = self.controller.wrist_wrench(side)
        if self.unlatched < math.radians(2.5):
            return self.fail(f"the door did not open: still latched or blocked (the hand moved "
                             f"{math.degrees(self.unlatched):.1f} deg about the hinge, wrist force "
                             f"{np.linalg.norm(f[:3]):.0f} N)")
        self._note(f"unlatched: door open {math.degrees(self.unlatched):.1f} deg (encoders)")
        self.controller.release(side)
        self._go("release", 3.0)
        return Status.RUNNING

    # --- 6. release ---------------------------------------------------------------------------
    def _stage_release(self) -> Status:
        side = self.lever_hand
        if self._elapsed() < 0.3:
            return Status.RUNNING
        self.controller.set_hand_impedance(side, False)
        back = self.controller.palm_pose(side, "gait")
        back[:3, 3] -= 0.08 * back[:3, 2]
        back[2, 3] += 0.04  # above the lever as it springs back up
        self.controller.move_hand(side, back, 0.8)
        self._go("release_back", 3.0)
        return Status.RUNNING

    def _stage_release_back(self) -> Status:
        side = self.lever_hand
        if not self.controller.hand_done(side):
            return Status.RUNNING
        self.controller.release_hand_target(side)
        return self._next_stroke()

    # --- 7. push the door open with strokes of the hinge-side hand ---------------------------
    def _shoulder_d(self, stance_x: float) -> np.ndarray:
        d = self.door
        sy = d.h * STANCE_Y + d.h * SHOULDER[1]  # the push hand is on the hinge side
        return np.array([stance_x + SHOULDER[0], sy])

    def _contact_d(self, theta: float) -> np.ndarray:
        p, _ = self.door.face_point(PUSH_RADIUS, theta, PUSH_Z)
        return self.door.to_door(p)[:2]

    def _stroke_stance_x(self, theta: float) -> float:
        """The stance x (door frame) for a stroke starting at ``theta``: as far forward as the
        panel at ``theta`` allows (body front behind the near face on the body's hinge-side edge)."""
        d = self.door
        v = (STANCE_Y + BODY_HALF) - abs(d.hinge[1])  # the body's hinge-side edge, from the hinge
        c, s = math.cos(theta), math.sin(theta)
        u_clear = (-v * s - d.m.thickness) / max(c, 1e-3) if c > 1e-3 else 10.0
        x = d.hinge[0] + u_clear - BODY_FRONT - 0.03
        # Not past where the palm at theta is too close to push (a quarter metre from the shoulder).
        p = self._contact_d(theta)
        return float(min(x, p[0] - SHOULDER[0] - 0.22, d.hinge[0] + 0.25))

    def _stroke_end(self, stance_x: float, theta0: float, goal: float) -> float:
        sh = self._shoulder_d(stance_x)
        th = theta0
        while th < goal:
            nxt = min(goal, th + math.radians(1.0))
            if np.linalg.norm(self._contact_d(nxt) - sh) > REACH_MAX:
                break
            th = nxt
        return th

    def _next_stroke(self) -> Status:
        goal = math.radians(self.params["open_deg"])
        if self.opened >= goal - math.radians(2.0):
            return self._finish_opening()
        if self.strokes >= 6:
            return self._finish_opening()
        d = self.door
        sx = self._stroke_stance_x(self.opened)
        current = stance_of(*self.controller.standing_feet())
        cur_x = d.to_door(np.array([current[0], current[1], 0.0]))[0]
        sx = max(sx, cur_x)  # never step back
        self._stroke_from = self.opened
        self._stroke_to = self._stroke_end(sx, self.opened, goal)
        if self._stroke_to - self.opened < math.radians(3.0):
            return self._finish_opening()
        self.strokes += 1
        self._stroke_stance = d.pose2d(sx, d.h * STANCE_Y)
        self._note(f"stroke {self.strokes}: from {math.degrees(self.opened):.0f} to "
                   f"{math.degrees(self._stroke_to):.0f} deg, stance {sx:.2f} m from the door face")
        if self._walk_to(self._stroke_stance, step_length=0.12):
            self._go("stroke_walk", self._walk_timeout)
        else:
            self._go("stroke_walk", 5.0)
        return Status.RUNNING

    def _palm_on_door(self, theta: float, back: float = 0.0) -> np.ndarray:
        p, n = self.door.face_point(PUSH_RADIUS, theta, PUSH_Z)
        z = n
        x = np.array([0.0, 0.0, -1.0])
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        T[:3, 3] = p - back * n
        return T

    def _stage_stroke_walk(self) -> Status:
        if not self._walk_done() or self._elapsed() < 0.5:
            return Status.RUNNING
        side = self.push_hand
        self.controller.set_hand_impedance(side, False)
        # Into the door's arc 6 cm short of the face at the believed angle, then touch.
        pre = self._palm_on_door(self._stroke_from, back=0.06)
        self.controller.move_hand_path(side, [pre], [1.2])
        self._go("stroke_reach", 5.0)
        return Status.RUNNING

    def _stage_stroke_reach(self) -> Status:
        side = self.push_hand
        if not self.controller.hand_done(side):
            return Status.RUNNING
        self.controller.set_hand_impedance(side, True)
        th0, th1 = self._stroke_from, self._stroke_to
        n = max(2, int(math.ceil(math.degrees(th1 - th0) / 5.0)))
        wps = [self._palm_on_door(th0, back=0.01)]
        wps += [self._palm_on_door(th0 + (th1 - th0) * k / n, back=-0.01) for k in range(1, n + 1)]
        # About 20 deg/s along the arc (smoothstep per segment).
        durs = [0.5] + [max(0.25, (th1 - th0) / n / math.radians(20.0))] * n
        self.controller.move_hand_path(side, wps, durs)
        self._contact_max = -math.inf
        self._contact_seen = 0
        self._closed_ref = self._palm_on_door(0.0)[:3, 3]
        self._go("stroke_push", sum(durs) + 4.0)
        return Status.RUNNING

    def _stage_stroke_push(self) -> Status:
        side = self.push_hand
        T = self._measured_palm(side)
        th_palm = self.door.angle_of(T[:3, 3], self._closed_ref)
        f = self.controller.wrist_wrench(side)
        _, n = self.door.face_point(PUSH_RADIUS, max(th_palm, 0.0), PUSH_Z)
        if float(-f[:3] @ n) > CONTACT_N:
            self._contact_seen += 1
            self._contact_max = max(self._contact_max, th_palm)
        if not self.controller.hand_done(side) or self._elapsed() < 0.5:
            return Status.RUNNING
        # The palm cannot be inside the door: the door is at least as open as the palm is.
        before = self.opened
        self.opened = max(self.opened, th_palm)
        self._note(f"stroke {self.strokes}: palm at {math.degrees(th_palm):.0f} deg about the hinge "
                   f"(encoders), in contact on {self._contact_seen} ticks; door >= {math.degrees(self.opened):.0f} deg")
        if self.opened - before < math.radians(2.0) and self._contact_seen:
            return self.fail(f"the door stopped at {math.degrees(self.opened):.0f} deg: the palm pushed "
                             f"({np.linalg.norm(f[:3]):.0f} N) but did not advance")
        self.controller.set_hand_impedance(side, False)
        back = self.controller.palm_pose(side, "gait")
        back[:3, 3] -= 0.06 * back[:3, 2]
        self.controller.move_hand(side, back, 0.6)
        self._go("stroke_back", 3.0)
        return Status.RUNNING

    def _stage_stroke_back(self) -> Status:
        if not self.controller.hand_done(self.push_hand):
            return Status.RUNNING
        return self._next_stroke()

    # --- 8. done opening; walk through --------------------------------------------------------
    def _finish_opening(self) -> Status:
        self.controller.release_hand_target(self.push_hand)
        self.controller.set_hand_impedance(self.push_hand, False)
        need = math.radians(self.params["min_open_deg"])
        self.report["opened_deg"] = math.degrees(self.opened)
        self.report["strokes"] = self.strokes
        if self.opened < need:
            return self.fail(f"the door is open only {math.degrees(self.opened):.0f} deg by the hand's "
                             f"measure (needs {self.params['min_open_deg']:.0f})")
        self._note(f"door open >= {math.degrees(self.opened):.0f} deg after {self.strokes} strokes")
        dist = self.params["walk_through"]
        if dist <= 0:
            return Status.SUCCESS
        d = self.door
        goal = d.pose2d(d.hinge[0] + dist, d.h * STANCE_Y)
        self._walk_to(goal, step_length=0.2)
        self._through_goal = goal
        self._go("through", self._walk_timeout + 2.0)
        return Status.RUNNING

    def _stage_through(self) -> Status:
        if self._elapsed() < 0.5 or not self._walk_done():
            return Status.RUNNING
        dd, _ = self._stance_error(self._through_goal)
        if dd > 0.08:
            return self.fail(f"walked through but stopped {dd:.2f} m from the goal beyond the door")
        self._note("through the door")
        return Status.SUCCESS

    # --- halting -----------------------------------------------------------------------------
    def halt(self) -> None:
        c = self.controller
        for side in ("left", "right"):
            c.set_hand_impedance(side, False)
            c.release(side)
            c.release_hand_target(side)
        if c.walking:
            c.stop()

    def at_rest(self) -> bool:
        return self.controller.at_rest()

    def making_progress(self) -> bool:
        return self.phase is Phase.ACTIVE


class OpenDoorSkill(Skill):
    """Open the latched push door (lever handle) of the ``door`` target and walk through it."""

    name = "open_door"
    description = ("stance from the door target, OMPL/fcl reach to the lever, turn it past the latch, "
                   "push the door open with strokes of the other hand, walk through")
    category = Category.MANIPULATION
    resources = frozenset({"legs", "base", "arms"})
    reads = ("control", "pose", "targets", "joint_state")
    parameters = (
        Parameter("lever_hand", "str", "auto", "hand on the lever (auto: the one away from the hinge)",
                  choices=("auto", "left", "right")),
        Parameter("turn_deg", "float", 60.0, "lever turn [deg] (past the latch, below the 70 deg stop)"),
        Parameter("unlatch_deg", "float", 10.0, "door opening pushed while holding the lever [deg]"),
        Parameter("open_deg", "float", 88.0, "door angle the strokes aim for [deg]"),
        Parameter("min_open_deg", "float", 60.0, "door angle needed for success [deg]"),
        Parameter("walk_through", "float", 1.0, "walk this far beyond the door plane afterwards [m] (0: no)"),
        Parameter("retry", "bool", True, "retry a missed grasp once from a fresh recognition"),
        Parameter("seed", "int", 0, "seed of the arm planner"),
    )
    preconditions = (controller_ready,)
    hold_conditions = (upright,)
    behaviour = OpenDoorBehaviour
