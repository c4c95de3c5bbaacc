"""Carrying the checkerboard box: ``pick_up`` (two-hand squeeze grasp from a table, lift) and ``place``.

Thesis ch. 6 §2.6 and the mission of Fig. 6.8: the robot grasps the 450 x 320 x 350 mm box with both
hands, walks (over a step) holding it while the view of its feet is blocked, and puts it down. The
box is detected through its checkerboard (``keizoku.skills.recognition`` writes the world-model
target ``box``: the box body frame in the map frame); this module holds the box's *model* (its size,
mass and grasp frames, mirrored from the scene description, not imported from the simulator).

How the grasp works. The box is squeezed between the palms on its -x and +x faces at mid-height,
fingers along the box's +y, by a robot standing on its -y side (its board face) facing +y. The
robot leans its torso forward 30 deg (``ControllerHandle.lean``: standing upright the thighs meet
the table edge before the palms reach the box's mid-depth), walks in to the grasp stance, and puts
both palms ``PREGRASP_GAP`` outside the faces, elbows pulled out by soft IK hints (without them the
forearms, whose wrist ends are flush with the palms, rest on the box's top edges) and the fingers
turned in by ``TOE_IN`` (the hand's fingertip edge meets the face before the forearm). The encoders'
palm poses are compared with the targets and the difference in the face plane is corrected (the
arm sags and the IK falls short at this reach by 1-2 cm, the grasp tolerance is 2 cm). Then the
palms move inward along the box's x with the wrist-force impedance of Eq. 5.3 on; each stops (a
guarded move) where its wrist F/T first shows ``CONTACT_FORCE_N`` along the palm normal, with a
light squeeze. The hands close; the grasp engages only if the palms truly reached the grasp frames
(the hands report "holding"). The box is lifted ``LIFT_M`` and the wrists must then carry its weight
(about 39 N together), else the grasp missed.

Holding while walking. ``pick_up`` claims the arms and legs only while it runs (it walks in to the
grasp stance and steps back). When it ends, the palms keep base-frame targets in the controller (the
box moves with the body) and the hands stay closed, so ``walk`` (legs, base) runs while the box is
held. The world key ``carried_object`` says what is held, so the map builder removes it from scans.

Missed grasps (no wrist contact, a hand closed on nothing, no weight on the wrists after the lift) are
retried once from a fresh recognition of the box (a newer ``box`` target than the attempt's);
a second miss fails with the reason.

``place`` puts the held box on a surface given as a map-frame point and facing (``at``) and a height
(``height``; or the height of the horizontal plane under the point from the world key ``planes``):
it leans, walks in, moves the box over the point, lowers it until the wrists no longer carry its
weight, opens the hands, retracts, steps back and stands upright.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from keizoku.control.footsteps import footsteps_towards
from keizoku.skills.base import (
    Category,
    Parameter,
    Skill,
    SkillBehaviour,
    Status,
    controller_ready,
    planar_matrix,
    planar_pose,
    upright,
    wrap_angle,
)
from keizoku.skills.walk import stance_of
from keizoku.world_model.types import CarriedObject

##############################################################################
# The box model (mirrors keizoku/sim/scenes/parts.py BOX_SIZE, BOX_MASS and the grasp sites)
##############################################################################

BOX_SIZE = (0.450, 0.320, 0.350)  # x, y, z edge lengths of the box body frame [m]
BOX_MASS = 4.0  # kg
G = 9.81
BOX_WEIGHT_N = BOX_MASS * G  # 39.2 N


def _grasp_frame(sx: float) -> np.ndarray:
    """Box -> palm frame at the grasp on the box's ``sx`` (-1: -x, left hand; +1: +x, right) face.

    Palm z (its normal) points into the box, x (the fingers) along the box's +y, y = z x x.
    """
    z = np.array([-sx, 0.0, 0.0])
    x = np.array([0.0, 1.0, 0.0])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = [sx * BOX_SIZE[0] / 2, 0.0, 0.0]
    return T


GRASP_FRAMES: dict[str, np.ndarray] = {"left": _grasp_frame(-1.0), "right": _grasp_frame(1.0)}
"""Box body frame -> palm frame at the grasp, per hand (the scene's ``box_grasp_left/right``)."""

##############################################################################
# Geometry of the carry (figures from trials on the simulated robot, see tests/test_carry.py)
##############################################################################

LEAN = math.radians(30.0)  # waist pitch for the reach over a table top (the joint stops at 32)
LEAN_RATE = math.radians(20.0)  # rad/s, how fast the lean is ramped
STANCE_DISTANCE = 0.39  # m, feet midpoint to the box centre at the grasp (leaning; pelvis ~0.15 m back)
MAX_CORRECTION = 0.03  # m, at most this much in-face correction of a palm target from the encoders
APPROACH_DISTANCE = 0.60  # m, where an approach should stop: the lean is taken there, then a walk in
PREGRASP_GAP = 0.05  # m, palms this far outside the box faces before the squeeze
TOE_IN = math.radians(7.0)  # fingers turned toward the box in the face plane (within the grasp's 10 deg)
SQUEEZE_DEPTH = 0.015  # m, squeeze target inside the face: K dx ~ 75 N at the default stiffness
CONTACT_FORCE_N = 8.0  # per wrist, along the palm normal: the palm is on the face
HOLD_SQUEEZE = 0.003  # m, a palm in contact is held this far inside where it is (a light squeeze)
ELBOW_HINT_IN_BASE = (0.10, 0.40, 0.10)  # x, |y|, z: elbows out and back while reaching (soft)
ELBOW_HINT_WEIGHT = 0.15  # against the hands' 10: shapes the arm, leaves the palm
LIFT_M = 0.05  # first lift, after which the wrists must carry the box
RAISE_M = 0.07  # further up before stepping back (clear of the table while the body sways)
WEIGHT_FRACTION = 0.5  # of BOX_WEIGHT_N the wrists must carry after the lift
STEP_BACK_M = 0.25  # away from the table before standing upright
PLACE_CLEARANCE = 0.04  # m, the box bottom this high over the surface before lowering
LOWER_SPEED = 0.04  # m/s while lowering onto the surface
RELEASED_FRACTION = 0.3  # the box rests on the surface when the wrists carry less than this
RETRACT_M = 0.07  # palms back out along their normals after releasing
CARRY_BOX_IN_BASE = (0.42, 0.0, 0.12)  # box centre in base_link while walking (the carry pose)
READY_PALMS_IN_BASE = (0.28, 0.33, 0.02)  # x, |y|, z of the palms before and after the reach
STANCE_TOLERANCE = (0.03, math.radians(3.0))  # walk in again if further than this from the stance
MAX_APPROACH_M = 1.5  # a longer walk is the tree's approach, not this skill's walk in


def box_stance(box_pose: Any, distance: float = APPROACH_DISTANCE) -> tuple[float, float, float]:
    """Stance (x, y, yaw) ``distance`` behind the box's board face side, facing the box's +y.

    A stance planner for the executive's approach (``MissionContext.approach(planner=...)``): it
    takes a recognition (anything with ``pose``) or a pose; the box yaw is its x axis, the robot
    faces its +y.
    """
    pose = getattr(box_pose, "pose", box_pose)
    x, y, yaw = planar_pose(pose)
    face = wrap_angle(yaw + math.pi / 2)
    return x - distance * math.cos(face), y - distance * math.sin(face), face


def place_stance(at: tuple[float, float, float], distance: float = APPROACH_DISTANCE) -> tuple[float, float, float]:
    """Stance (x, y, yaw) ``distance`` before a ``place`` point ``at`` = (x, y, facing yaw)."""
    x, y, face = at
    return x - distance * math.cos(face), y - distance * math.sin(face), face


@dataclass
class BoxStance:
    """``box_stance`` as a stance-planner object (the approach's ``planner`` argument)."""

    distance: float = APPROACH_DISTANCE

    def __call__(self, recognition: Any) -> tuple[float, float, float]:
        return box_stance(recognition, self.distance)


def _upright_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = planar_matrix(x, y, yaw)
    T[2, 3] = z
    return T


def _translate(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=float)
    out[:3, 3] += d
    return out


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def palm_targets(T_box: np.ndarray, inward: float = 0.0, toe_in: float = 0.0) -> dict[str, np.ndarray]:
    """Palm poses at the grasp frames of a box at ``T_box`` (same frame), moved ``inward`` along the
    box's x toward its centre (negative: outside the faces), the fingers turned ``toe_in`` toward
    the box about the vertical through the grasp point.

    The toe-in keeps the forearms off the box: on this robot the forearm's wrist end is flush with
    the palm's plane, so a palm flat on the face rubs its forearm on the box too and, squeezing, the
    two forearms wedge the box up. Turned in, the hand's fingertip edge meets the face first and the
    forearm stays about a centimetre outside.
    """
    out = {}
    for side, T_bs in GRASP_FRAMES.items():
        sx = 1.0 if side == "right" else -1.0
        T = np.array(T_bs)
        T[:3, :3] = _rot_z(sx * toe_in) @ T[:3, :3]
        T[0, 3] -= sx * inward
        out[side] = T_box @ T
    return out


def hands_for_box(T_box: np.ndarray, T_palm_box: np.ndarray, T_left_right: np.ndarray) -> dict[str, np.ndarray]:
    """Palm targets that put a held box at ``T_box``: the left palm from the grasp's measured
    palm -> box transform, the right keeping its pose relative to the left (the weld is rigid)."""
    left = T_box @ np.linalg.inv(T_palm_box)
    return {"left": left, "right": left @ T_left_right}


def _read_target(snapshot: Any, target: str) -> tuple[np.ndarray, float] | None:
    """(x, y, z, yaw, last_seen) of a world-model target (map frame), or None."""
    targets = snapshot.value("targets")
    if not isinstance(targets, Mapping) or target not in targets:
        return None
    t = targets[target]
    pose = np.asarray(getattr(t, "pose", t), dtype=float).ravel()
    if pose.shape != (6,) or not np.all(np.isfinite(pose)):
        return None
    return np.array([pose[0], pose[1], pose[2], pose[5]]), float(getattr(t, "last_seen", 0.0))


def surface_height_from_planes(planes: Any, x: float, y: float, T_map_odom: np.ndarray | None = None,
                               z_range: tuple[float, float] = (0.3, 1.6), min_cos: float = 0.97) -> float | None:
    """Height [m] of the highest horizontal plane whose polygon contains the map point (x, y).

    ``planes`` are ``keizoku.world_model.types.Plane`` in the odometry-origin frame; ``T_map_odom``
    is the world key ``odom_correction`` (None: identity).
    """
    if not planes:
        return None
    p = np.array([x, y, 0.0, 1.0])
    if T_map_odom is not None:
        p = np.linalg.inv(np.asarray(T_map_odom, dtype=float)) @ p
    best = None
    for pl in planes:
        n = np.asarray(pl.normal, dtype=float)
        if n[2] < min_cos:
            continue
        z = -(n[0] * p[0] + n[1] * p[1] + float(pl.offset)) / n[2]
        poly = np.asarray(pl.polygon, dtype=float)
        if poly.ndim != 2 or len(poly) < 3 or not (z_range[0] <= z <= z_range[1]):
            continue
        if _inside(poly[:, :2], p[0], p[1]) and (best is None or z > best):
            best = z
    return None if best is None else float(best)


def _inside(poly: np.ndarray, x: float, y: float) -> bool:
    """Even-odd rule point-in-polygon (2-D)."""
    inside = False
    n = len(poly)
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


##############################################################################
# Shared behaviour machinery
##############################################################################


class _CarryBehaviour(SkillBehaviour):
    """A phase machine on the 10 Hz tree tick: each phase sets goals once, then waits for them."""

    SIDES = ("left", "right")
    history: Sequence[tuple[float, str]] = ()  # (time, phase) entered, this run (a list once run)

    def initialise(self) -> None:
        super().initialise()
        self._phase = ""
        self._phase_t = 0.0
        self._entered = False
        self._lean_now = 0.0
        self._lean_goal = 0.0
        self._deadline = math.inf
        self._after_fail: str | None = None
        self.history: list[tuple[float, str]] = []

    # --- phases ----------------------------------------------------------------------------------
    def goto(self, phase: str) -> None:
        self._phase = phase
        self._phase_t = self.now
        self._entered = False
        self.history.append((self.now, phase))
        self.log.debug("%s: %s", self.name, phase)

    def entering(self) -> bool:
        """True on the first tick of a phase (set its goals then)."""
        if self._entered:
            return False
        self._entered = True
        return True

    def in_phase(self) -> float:
        return self.now - self._phase_t

    # --- body ------------------------------------------------------------------------------------
    def set_lean(self, goal: float) -> None:
        self._lean_goal = goal

    def _ramp_lean(self) -> None:
        if self._lean_now == self._lean_goal:
            return
        step = LEAN_RATE * 0.1  # per tree tick (10 Hz)
        d = self._lean_goal - self._lean_now
        self._lean_now = self._lean_goal if abs(d) <= step else self._lean_now + math.copysign(step, d)
        self.controller.lean(self._lean_now)

    def leaned(self) -> bool:
        return self._lean_now == self._lean_goal

    def walk_to(self, stance: tuple[float, float, float], step_length: float = 0.15) -> bool:
        """Send footsteps to a gait-frame stance; False if already there."""
        left, right = self.controller.standing_feet()
        x, y, yaw = stance_of(left, right)
        if (math.hypot(stance[0] - x, stance[1] - y) <= STANCE_TOLERANCE[0]
                and abs(wrap_angle(stance[2] - yaw)) <= STANCE_TOLERANCE[1]):
            return False
        self.controller.walk(footsteps_towards(left, right, *stance, step_length=step_length))
        return True

    def walk_back(self, distance: float) -> None:
        left, right = self.controller.standing_feet()
        x, y, yaw = stance_of(left, right)
        self.walk_to((x - distance * math.cos(yaw), y - distance * math.sin(yaw), yaw), step_length=0.15)

    def standing(self) -> bool:
        return not self.controller.walking and self.controller.state == "standing"

    def hands_done(self) -> bool:
        return all(self.controller.hand_done(s) for s in self.SIDES)

    def move_hands(self, targets: Mapping[str, np.ndarray], duration: float, frame: str = "gait") -> None:
        for side in self.SIDES:
            self.controller.move_hand(side, targets[side], duration, frame)

    def hold_hands_here(self, frame: str = "gait", duration: float = 0.3) -> None:
        """Palm targets where the commanded palms are now (impedance offsets folded in)."""
        here = {s: self.controller.palm_pose(s, frame) for s in self.SIDES}
        for s in self.SIDES:
            self.controller.set_hand_impedance(s, False)
        self.move_hands(here, duration, frame)

    def hold_hands_measured(self, duration: float = 0.2, inward: float = 0.0) -> dict[str, np.ndarray]:
        """Palm targets where the palms really are (encoders), ``inward`` along their normals."""
        here = {}
        for s in self.SIDES:
            T = self.controller.measured_palm_pose(s)
            T[:3, 3] += inward * T[:3, 2]
            here[s] = T
            self.controller.set_hand_impedance(s, False)
        self.move_hands(here, duration)
        return here

    def elbows_out(self, on: bool) -> None:
        """Elbow hints (gait frame, from where the body stands now) or none."""
        T = self.controller.base_pose()
        x, y, z = ELBOW_HINT_IN_BASE
        for side, sy in (("left", 1.0), ("right", -1.0)):
            self.controller.set_elbow_hint(side, (T @ np.array([x, sy * y, z, 1.0]))[:3] if on else None,
                                           ELBOW_HINT_WEIGHT)

    def ready_palms(self) -> dict[str, np.ndarray]:
        """Palms beside the body, forward, normals inward (base frame): before and after the reach."""
        x, y, z = READY_PALMS_IN_BASE
        out = {}
        for side, sy in (("left", 1.0), ("right", -1.0)):
            T = np.eye(4)
            T[:3, :3] = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -sy, 0]])
            T[:3, 3] = [x, sy * y, z]
            out[side] = T
        return out

    # --- sensing ---------------------------------------------------------------------------------
    def normal_force(self, side: str) -> float:
        """Push of the palm on what it touches, along its normal [N] (wrist F/T)."""
        z = self.controller.palm_pose(side, "gait")[:3, 2]
        return float(-self.controller.wrist_wrench(side)[:3] @ z)

    def wrist_weight(self) -> float:
        """Downward load on both wrists together [N] (wrist F/T, hand weight removed)."""
        return float(-sum(self.controller.wrist_wrench(s)[2] for s in self.SIDES))

    def holding(self) -> bool:
        return all(self.controller.hand_state(s) == "holding" for s in self.SIDES)

    # --- common ticks ----------------------------------------------------------------------------
    def guard(self) -> Status | None:
        c = self.controller
        if c.fallen:
            return self.fail(f"fell: {c.fall_reason}")
        if self.now > self._deadline:
            return self.fail(f"timed out in phase {self._phase} after {self.now - self.started_at:.1f} s")
        self._ramp_lean()
        return None

    def halt(self) -> None:
        if self.controller.walking:
            self.controller.stop()

    def at_rest(self) -> bool:
        return self.controller.at_rest()

    def gait_from_map(self) -> np.ndarray:
        return self.context.gait_from_map()


##############################################################################
# pick_up
##############################################################################


class PickUpBehaviour(_CarryBehaviour):
    """Lean, walk in, pre-grasp, squeeze (Eq. 5.3 impedance), grasp, lift, verify, raise, step back."""

    attempts = 0  # grasp attempts this run
    misses: Sequence[str] = ()  # why each missed (a list once run)
    carried_weight_n: float | None = None  # wrist load after the lift [N]

    def initialise(self) -> None:
        super().initialise()
        self.attempts = 0
        self.misses: list[str] = []
        self._target_seen = -math.inf
        self._T_box: np.ndarray | None = None  # gait frame, from the target of this attempt
        self._baseline_fz = 0.0
        self.carried_weight_n: float | None = None
        self._gazing = False

    def _box_in_gait(self) -> tuple[np.ndarray, float] | None:
        got = _read_target(self.context.snapshot(), self.params["target"])
        if got is None:
            return None
        (x, y, z, yaw), seen = got
        T = self.gait_from_map() @ _upright_pose(x, y, z, yaw)
        return T, seen

    def _refresh_box(self) -> None:
        """Take the box target again, if a detection newer than the one held has come.

        The gait-frame box is kept otherwise: re-read through the fused pose, the same map-frame
        detection moves with the pose's own changes (door_carry_valve seed 8: 2 cm between the
        pre-grasp and the alignment with no new detection, and both palms closed 2.0-2.2 cm from
        the grasp frames, past the 2 cm a grasp engages within)."""
        got = self._box_in_gait()
        if got is not None and (self._T_box is None or got[1] > self._target_seen):
            self._T_box, self._target_seen = got

    def _grasp_stance(self, T_box: np.ndarray) -> tuple[float, float, float]:
        yaw_box = math.atan2(T_box[1, 0], T_box[0, 0])
        face = wrap_angle(yaw_box + math.pi / 2)
        return (T_box[0, 3] - STANCE_DISTANCE * math.cos(face), T_box[1, 3] - STANCE_DISTANCE * math.sin(face), face)

    def start(self) -> Status | None:
        self._deadline = self.now + self.params["timeout"]
        got = self._box_in_gait()
        if got is None:
            return self.fail(f"no {self.params['target']!r} target in the world model: recognise the box first")
        T_box, self._target_seen = got
        left, right = self.controller.standing_feet()
        x, y, _ = stance_of(left, right)
        gx, gy, _ = self._grasp_stance(T_box)
        if math.hypot(gx - x, gy - y) > MAX_APPROACH_M:
            return self.fail(f"the box's grasp stance is {math.hypot(gx - x, gy - y):.2f} m away "
                             f"(more than {MAX_APPROACH_M} m): approach it first")
        self._T_box = T_box
        self.goto("lean")
        return None

    def _miss(self, reason: str) -> Status:
        """A missed grasp: open, back off; retry once from a fresh recognition, else fail."""
        self.misses.append(reason)
        self.log.info("%s: missed grasp (attempt %d): %s", self.name, self.attempts, reason)
        for s in self.SIDES:
            self.controller.release(s)
        self.hold_hands_here("gait", 0.2)
        if self.attempts <= self.params["retries"]:
            self.goto("back_off")
        else:
            self._after_fail = (f"missed grasp after {self.attempts} attempts: " + "; ".join(self.misses))
            self.goto("abort")
        return Status.RUNNING

    # Phases in which the head camera looks at the box (see ``_gaze``).
    GAZE_PHASES = frozenset({"back_off"})

    def _gaze(self) -> None:
        """After a miss, point the head camera at the box until a fresh recognition comes: with the
        head at rest the box on the table is below the image from the grasp stance, and the retry
        waited in vain (door_carry_valve seed 8: the last detection 8 s before pick_up began, none
        after). Only then: looking down all through the grasp (tried while the controller still
        held the neck near rest) changed the first attempt's lift (test_carry's wrist load after
        the lift fell to 30 of 39 N)."""
        if self._phase in self.GAZE_PHASES and self._T_box is not None:
            self.controller.look_at(self._T_box[:3, 3])
            self._gazing = True
        elif self._gazing:
            self.controller.look_at(None)
            self._gazing = False

    def terminate(self, new_status: Status) -> None:
        if getattr(self, "_gazing", False):
            self.controller.look_at(None)
            self._gazing = False
        super().terminate(new_status)

    def step(self) -> Status:
        bad = self.guard()
        if bad is not None:
            return bad
        c = self.controller
        self._gaze()
        phase = self._phase

        if phase == "lean":
            if self.entering():
                self.set_lean(LEAN)
                self.move_hands(self.ready_palms(), 1.5, "base")
                self.feedback_message = "leaning, hands ready"
            if self.leaned() and self.hands_done():
                self.goto("walk_in")

        elif phase == "walk_in":
            if self.entering():
                self._refresh_box()
                self.attempts += 1
                if self.walk_to(self._grasp_stance(self._T_box)):
                    self.feedback_message = "walking in to the grasp stance"
            if self.standing():
                self.goto("pregrasp")

        elif phase == "pregrasp":
            if self.entering():
                self._refresh_box()  # a fresher recognition, now that the robot stands
                self.elbows_out(True)
                self.move_hands(palm_targets(self._T_box, inward=-PREGRASP_GAP, toe_in=TOE_IN), 1.5)
                self.feedback_message = "palms outside the box faces"
            if self.hands_done() and self.in_phase() > 1.8:
                self._correction = {s: np.zeros(3) for s in self.SIDES}
                self.goto("align")

        elif phase == "align":
            # Where the encoders say the palms are against where they were sent: the arm's
            # servo sag and the IK's shortfall at full reach are corrected in the face plane
            # (twice), from the freshest recognition of the box.
            if self.entering() or (self.in_phase() >= 0.7 and not self._aligned_twice):
                if self.in_phase() < 0.05:
                    self._aligned_twice = False
                    self._refresh_box()
                else:
                    self._aligned_twice = True
                goal = palm_targets(self._T_box, inward=-PREGRASP_GAP, toe_in=TOE_IN)
                n = self._T_box[:3, 0]
                for s in self.SIDES:
                    e = goal[s][:3, 3] - c.measured_palm_pose(s)[:3, 3]
                    e -= (e @ n) * n  # along the palm normal the squeeze finds the face itself
                    self._correction[s] = np.clip(self._correction[s] + e, -MAX_CORRECTION, MAX_CORRECTION)
                self.move_hands({s: _translate(goal[s], self._correction[s]) for s in self.SIDES}, 0.5)
                self.feedback_message = "aligning the palms with the grasp frames"
            elif self._aligned_twice and self.in_phase() >= 1.4:
                self.goto("squeeze")

        elif phase == "squeeze":
            if self.entering():
                for s in self.SIDES:
                    c.set_hand_impedance(s, True)
                goal = palm_targets(self._T_box, inward=SQUEEZE_DEPTH, toe_in=TOE_IN)
                self.move_hands({s: _translate(goal[s], self._correction[s]) for s in self.SIDES}, 1.5)
                self.feedback_message = "squeezing the box"
                self._touched: dict[str, float] = {}
            forces = {s: self.normal_force(s) for s in self.SIDES}
            for s in self.SIDES:
                if s not in self._touched and forces[s] >= CONTACT_FORCE_N:
                    # Guarded move: stop this palm where it touched, with a light squeeze.
                    T = c.measured_palm_pose(s)
                    T[:3, 3] += HOLD_SQUEEZE * T[:3, 2]
                    c.set_hand_impedance(s, False)
                    c.move_hand(s, T, 0.1)
                    self._touched[s] = self.now
            if len(self._touched) == 2 and self.now - max(self._touched.values()) >= 0.2:
                self.goto("close")
            elif self.in_phase() > 3.0:
                lacking = [f"{s} {forces[s]:.0f} N" for s in self.SIDES if forces[s] < CONTACT_FORCE_N]
                return self._miss(f"no palm contact ({', '.join(lacking)} along the palm normal): "
                                  "the box is not where it was recognised")

        elif phase == "close":
            if self.entering():
                for s in self.SIDES:
                    c.grasp(s)
            if self.in_phase() >= 0.3:
                states = {s: c.hand_state(s) for s in self.SIDES}
                if not self.holding():
                    closed = [s for s in self.SIDES if states[s] != "holding"]
                    return self._miss(f"{' and '.join(closed)} hand closed on nothing "
                                      f"({', '.join(f'{s}: {v}' for s, v in states.items())}): "
                                      "the palm did not reach the grasp frame")
                self._baseline_fz = self.wrist_weight()
                # The weld holds the box now: command the palms where they are (no squeeze left
                # to fight through it) and remember where the box sits in the left palm.
                here = self.hold_hands_measured(0.2)
                self.T_palm_box = np.linalg.inv(here["left"]) @ self._T_box
                self.goto("lift")

        elif phase == "lift":
            if self.entering():
                here = {s: c.palm_pose(s, "gait") for s in self.SIDES}
                self.move_hands({s: _translate(T, np.array([0, 0, LIFT_M])) for s, T in here.items()}, 1.2)
                self.feedback_message = "lifting"
            if self.hands_done() and self.in_phase() > 1.7:
                self.goto("verify")

        elif phase == "verify":
            weight = self.wrist_weight() - self._baseline_fz
            if not self.holding():
                return self._miss("the grasp opened during the lift")
            if weight < WEIGHT_FRACTION * BOX_WEIGHT_N:
                return self._miss(f"after the lift the wrists carry {weight:.1f} N of the box's "
                                  f"{BOX_WEIGHT_N:.0f} N")
            self.carried_weight_n = weight
            self.context.world.write("carried_object", CarriedObject(
                name=self.params["target"], size=np.array(BOX_SIZE), frame="left_palm",
                T_frame_object=self.T_palm_box, stamp=self.now), self.now)
            self.feedback_message = f"holding the box ({weight:.0f} N on the wrists)"
            self.goto("raise")

        elif phase == "raise":
            if self.entering():
                # Base-frame targets from here on: the box moves with the body.
                here = {s: c.palm_pose(s, "base") for s in self.SIDES}
                self.move_hands({s: _translate(T, np.array([0, 0, RAISE_M])) for s, T in here.items()}, 1.0, "base")
            if self.hands_done():
                self.elbows_out(False)
                self.goto("step_back")

        elif phase == "step_back":
            if self.entering():
                self.walk_back(STEP_BACK_M)
                self.feedback_message = "stepping back with the box"
            if self.standing() and self.in_phase() > 0.2:
                self.goto("carry_pose")

        elif phase == "carry_pose":
            if self.entering():
                self.set_lean(0.0)
                bx, by, bz = CARRY_BOX_IN_BASE
                T_lr = np.linalg.inv(c.palm_pose("left", "base")) @ c.palm_pose("right", "base")
                self.move_hands(hands_for_box(_upright_pose(bx, by, bz, -math.pi / 2), self.T_palm_box, T_lr),
                                2.0, "base")
                self.feedback_message = "standing up with the box"
            if self.leaned() and self.hands_done() and self.in_phase() > 2.3:
                if not self.holding():
                    return self.fail("dropped the box while standing up")
                self.feedback_message = f"carrying the box ({self.wrist_weight():.0f} N on the wrists)"
                return Status.SUCCESS

        elif phase == "back_off":
            if self.entering():
                self.move_hands(palm_targets(self._T_box, inward=-PREGRASP_GAP, toe_in=TOE_IN), 1.0)
                self._miss_at = self.now
                self.feedback_message = "missed the grasp: waiting for a fresh recognition"
            got = _read_target(self.context.snapshot(), self.params["target"])
            if self.hands_done() and got is not None and got[1] > self._target_seen and got[1] > self._miss_at:
                self.goto("walk_in")
            elif self.in_phase() > self.params["recognition_timeout"]:
                self._after_fail = (f"missed grasp ({'; '.join(self.misses)}) and no fresh recognition "
                                    f"of {self.params['target']!r} within {self.params['recognition_timeout']:.0f} s")
                self.goto("abort")

        elif phase == "abort":
            # Leave the table upright and empty-handed, then report the reason.
            if self.entering():
                self.elbows_out(False)
                self.move_hands(self.ready_palms(), 1.0, "base")
                self._abort_stage = "hands"
            if self._abort_stage == "hands" and self.hands_done():
                self.walk_back(STEP_BACK_M)
                self._abort_stage = "walk"
            elif self._abort_stage == "walk" and self.standing() and self.in_phase() > 1.5:
                self.set_lean(0.0)
                self._abort_stage = "stand_up"
            elif self._abort_stage == "stand_up" and self.leaned():
                for s in self.SIDES:
                    c.release_hand_target(s)
                return self.fail(self._after_fail or "pick-up aborted")
        return Status.RUNNING


class PickUpSkill(Skill):
    """Grasp the box from a table with both hands and lift it clear (thesis ch. 6, Fig. 6.8 3-4)."""

    name = "pick_up"
    description = ("grasp the recognised box from the table with a two-hand squeeze and lift it clear; "
                   "the box stays held (base-frame hand targets, hands closed) after the skill ends")
    category = Category.MANIPULATION
    resources = frozenset({"arms", "legs", "base", "head"})  # the head looks at the box after a miss
    reads = ("control", "pose", "targets")
    parameters = (
        Parameter("target", "str", "box", "world-model target id of the box"),
        Parameter("retries", "int", 1, "grasp retries after a miss, each from a fresh recognition"),
        Parameter("recognition_timeout", "float", 6.0, "seconds to wait for a fresh recognition after a miss"),
        Parameter("timeout", "float", 90.0, "fail after this many seconds"),
    )
    preconditions = (controller_ready,)
    hold_conditions = (upright,)
    behaviour = PickUpBehaviour


##############################################################################
# place
##############################################################################


class PlaceBehaviour(_CarryBehaviour):
    """Lean, walk in, box over the point, lower until the wrists are unloaded, release, retract."""

    def initialise(self) -> None:
        super().initialise()
        self._T_place: np.ndarray | None = None
        self._w0 = BOX_WEIGHT_N
        self.contact_weight_n: float | None = None
        self._walked_back = False

    def _place_pose(self) -> tuple[np.ndarray, float] | str:
        """(box pose on the surface in the gait frame, surface height) or a reason."""
        at = self.param("at")
        if at is None:
            return "no place pose given"
        x, y, face = at
        h = self.params["height"]
        if h <= 0.0:
            snap = self.context.snapshot()
            h = surface_height_from_planes(snap.value("planes"), x, y, snap.value("odom_correction"))
            if h is None:
                return f"no horizontal surface under ({x:.2f}, {y:.2f}) among the detected planes"
        T_map = _upright_pose(x, y, h + BOX_SIZE[2] / 2, wrap_angle(face - math.pi / 2))
        return self.gait_from_map() @ T_map, h

    def _hands_at(self, up: float) -> dict[str, np.ndarray]:
        """Palm targets (gait frame) with the box bottom ``up`` above the surface at the place pose."""
        return hands_for_box(_translate(self._T_place, np.array([0.0, 0.0, up])), self._T_palm_box, self._T_lr)

    def start(self) -> Status | None:
        self._deadline = self.now + self.params["timeout"]
        if not self.holding():
            states = {s: self.controller.hand_state(s) for s in self.SIDES}
            return self.fail(f"not holding the box (hands {states['left']}, {states['right']})")
        got = self._place_pose()
        if isinstance(got, str):
            return self.fail(got)
        self._T_place, self.surface_height = got
        face = math.atan2(self._T_place[1, 1], self._T_place[0, 1])  # the box's +y
        stance = (self._T_place[0, 3] - STANCE_DISTANCE * math.cos(face),
                  self._T_place[1, 3] - STANCE_DISTANCE * math.sin(face), face)
        left, right = self.controller.standing_feet()
        x, y, _ = stance_of(left, right)
        if math.hypot(stance[0] - x, stance[1] - y) > MAX_APPROACH_M:
            return self.fail(f"the place stance is {math.hypot(stance[0] - x, stance[1] - y):.2f} m away "
                             f"(more than {MAX_APPROACH_M} m): approach it first")
        self._stance = stance
        self._w0 = max(self.wrist_weight(), 0.5 * BOX_WEIGHT_N)
        carried = self.context.snapshot().value("carried_object")
        if isinstance(carried, CarriedObject) and carried.frame == "left_palm":
            self._T_palm_box = np.array(carried.T_frame_object)
        else:  # the grasp model: palm on the grasp frame
            self._T_palm_box = np.linalg.inv(GRASP_FRAMES["left"])
        c = self.controller
        self._T_lr = np.linalg.inv(c.palm_pose("left", "base")) @ c.palm_pose("right", "base")
        self.goto("lean")
        return None

    def step(self) -> Status:
        bad = self.guard()
        if bad is not None:
            return bad
        c = self.controller
        phase = self._phase

        if phase == "lean":
            if self.entering():
                self.set_lean(LEAN)
                self.feedback_message = "leaning with the box"
            if self.leaned() and self.in_phase() > 0.5:
                self.goto("walk_in")

        elif phase == "walk_in":
            if self.entering():
                self.walk_to(self._stance)
                self.feedback_message = "walking in to the place stance"
            if self.standing():
                self.goto("over")

        elif phase == "over":
            if self.entering():
                got = self._place_pose()  # again: the map moved under a walking robot
                if not isinstance(got, str):
                    self._T_place = got[0]
                self.elbows_out(True)
                self.move_hands(self._hands_at(PLACE_CLEARANCE), 2.0)
                self.feedback_message = "box over the surface"
            if not self.holding():
                return self.fail("dropped the box before placing it")
            if self.hands_done() and self.in_phase() > 2.3:
                self.goto("lower")

        elif phase == "lower":
            if self.entering():
                depth = PLACE_CLEARANCE + 0.03  # 3 cm into the surface: stopped by the weight check first
                self.move_hands(self._hands_at(-0.03), depth / LOWER_SPEED)
                self.feedback_message = "lowering the box"
            w = self.wrist_weight()
            if w < RELEASED_FRACTION * self._w0 and self.in_phase() > 0.2:
                self.contact_weight_n = w
                self.hold_hands_here("gait", 0.2)
                self.goto("release")
            elif self.hands_done() and self.in_phase() > 0.3 + (PLACE_CLEARANCE + 0.03) / LOWER_SPEED:
                self.hold_hands_here("gait", 0.2)
                return self.fail(f"no surface met: the wrists still carry {w:.0f} N of {self._w0:.0f} N "
                                 f"3 cm below the expected height {self.surface_height:.2f} m")

        elif phase == "release":
            if self.entering():
                for s in self.SIDES:
                    c.release(s)
            if self.in_phase() >= 0.3:
                if any(c.hand_state(s) != "open" for s in self.SIDES):
                    return self.fail("the hands did not open")
                self.context.world.write("carried_object", None, self.now)
                self.goto("retract")

        elif phase == "retract":
            if self.entering():
                out = {s: c.palm_pose(s, "gait") for s in self.SIDES}
                for s, T in out.items():
                    out[s] = _translate(T, -RETRACT_M * T[:3, 2] + np.array([0, 0, 0.02]))
                self.move_hands(out, 1.0)
                self.feedback_message = "retracting the hands"
            if self.hands_done() and self.in_phase() > 1.2:
                self.goto("hands_back")

        elif phase == "hands_back":
            if self.entering():
                self.elbows_out(False)
                self.move_hands(self.ready_palms(), 1.5, "base")
            if self.hands_done() and self.in_phase() > 1.6:
                self.goto("step_back")

        elif phase == "step_back":
            if self.entering():
                self.walk_back(STEP_BACK_M)
            if self.standing() and self.in_phase() > 0.2:
                self.goto("stand_up")

        elif phase == "stand_up":
            if self.entering():
                self.set_lean(0.0)
                for s in self.SIDES:
                    c.release_hand_target(s)
            if self.leaned() and self.in_phase() > 1.5:
                self.feedback_message = f"placed the box at {self.surface_height:.2f} m"
                return Status.SUCCESS
        return Status.RUNNING


class PlaceSkill(Skill):
    """Put the carried box on a surface and let go (thesis ch. 6, Fig. 6.8 7-8)."""

    name = "place"
    description = ("put the held box down on a surface at a map-frame point (height given or from the "
                   "detected planes), release it and retract")
    category = Category.MANIPULATION
    resources = frozenset({"arms", "legs", "base"})
    reads = ("control", "pose", "planes", "odom_correction", "carried_object")
    parameters = (
        Parameter("at", "pose2d", doc="[x, y, yaw]: box centre on the surface (map frame) and the "
                                      "direction the robot faces to place it", dynamic=True),
        Parameter("height", "float", 0.0, "surface height in the map frame [m] (<= 0: from world key planes)"),
        Parameter("timeout", "float", 60.0, "fail after this many seconds"),
    )
    preconditions = (controller_ready,)
    hold_conditions = (upright,)
    behaviour = PlaceBehaviour
