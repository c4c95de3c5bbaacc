"""``turn_valve``: grasp a valve wheel's rim with one hand and turn it, regrasping, ``turns`` times.

The thesis's valve task (``thesis/ch6.md`` §3.2-3.4) on the crank-turning scheme of ch. 5 §3: the
hand holds the rim and its target steps along the rim's arc about the wheel axis at a bounded
rate (Eq. 5.2), with the hand's impedance on (Eq. 5.3) so the contact absorbs the model error; the
angle turned is measured from the hand (Eq. 5.1, with atan2 and unwrapping). One hand covers a
120 deg stroke of the rim, so a full turn is three strokes with a release, a return along the
arc at the stand-off and a regrasp between them.

What the skill knows and where from
-----------------------------------
* The valve's **pose** comes from the world model's target (default ``"valve"``: origin at the
  wheel centre, x = the wheel axis pointing into the wall, z up; map frame), converted to the
  controller's gait frame through ``SkillContext.gait_from_map``; once the robot has stood still
  for a lidar revolution, from the target's *standing fix* instead (``Target.standing``: the wheel
  found on the scans taken since the feet last moved, placed by the encoders' kinematics alone,
  already in the gait frame). The map chain carries the localization's changes between the scans
  and the reach: door_carry_valve seeds 0 and 2 reached 3-4.6 cm from the rim that way and
  missed; the fix was 1-1.5 cm off. Never from the simulator.
* The valve's **object model** (:class:`ValveModel`) mirrors the scene's ``parts.add_valve``: rim
  centre line radius 0.20 m, tube radius 0.013 m, and grip marks on the rim's front surface every
  30 deg from the top at wheel angle 0 (the scene's grasp sites; a palm frame closes on the rim
  only within 2 cm and 10 deg of one). The wheel is rotationally symmetric, so its phase is not
  recognised: the skill starts from the model's phase and tracks the wheel angle itself from the
  measured hand motion, and every grasp goes to the grip mark nearest the stroke's start.
* The **turn count** is the sum of the angles the measured palm (encoders' forward kinematics,
  ``ControllerHandle.measured_palm_pose``) swept about the wheel axis while the hand reported
  ``holding`` and the wrist F/T felt the rim resist (its moment about the axis against the
  motion). Nothing from the simulator.
* What the hand learns corrects the recognised model: the rim's face felt at the end of the
  approach sets the wheel's depth (``ReachGrasp``'s contact depth), and a circle fitted to the held
  palm's arc sets the axis's position in the wheel plane (``manipulation.fit_circle``). The first
  stroke starts with a 30 deg probe so the rest of it already turns about the fitted axis (an arc
  about a centre 2 cm off drags the rim sideways through the impedance hard enough to slide the
  feet). Regrasps between strokes keep that model; only a retry after a miss or a lost rim
  re-reads the recognition, with these corrections kept when it is the same wheel.

Sequence: check the stance (a small corrective walk if it is off), crouch (the low wheels of the
scenes, 1.0-1.2 m, are out of reach of the standing arm's wrist range; the crouch's two lidar
revolutions give the standing fix, and if the fix puts the stance out of tolerance the robot
stands up and steps to it, at most twice in all), reach the pre-grasp
stand-off and approach along the wheel axis (``manipulation.ReachGrasp``: close, tug test),
turn, release, retract, return, regrasp ... until ``turns`` full turns are measured; then release,
retract, bring the palm back to where it rested (a straight line, not a joint-space swing past the
rim), stand up. A missed grasp is retried once from a fresh recognition: the palm goes back to
rest, out of the laser's view of the wheel, and the skill waits (up to ``FRESH_TIMEOUT_S``) for a
detection made after that before it reaches again; then it fails with the reason.

A stroke never pushes on regardless: the rim's force goes through the arm into the whole body,
and the balance control's desired ZMP does not know it. A stroke is cut short (the rim let go,
what the hand carried counted, then the usual retract, return and regrasp) when the wrist force
or the capture point or pelvis tilt error passes its limit (``STROKE_MAX_*``); three cut strokes
in a row end the skill with the reason. Each stroke's record (``strokes``) keeps its peaks.

The stance the skill wants is :func:`valve_stance` (:class:`ValveStance` is the same as an
executive stance planner): 0.50 m back from the wheel centre along its axis and 0.10 m toward the
working hand's side (close enough that the arm reaches the lowest grip marks with its elbow bent:
see ``STANCE_DISTANCE``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from keizoku.control.footsteps import footsteps_towards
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
from keizoku.skills.manipulation import (
    AngleTracker,
    GraspParams,
    ReachGrasp,
    angle_about_axis,
    arc_path,
    fit_circle,
    frame_from_axes,
    moment_about_axis,
    rotate_about_axis,
    sensor_position,
    standoff,
)
from keizoku.skills.walk import stance_of
from keizoku.world_model.types import pose6_to_matrix

# --- the valve's object model (mirrors keizoku/sim/scenes/parts.py add_valve) -----------------------
VALVE_RADIUS = 0.20  # m, rim centre line
VALVE_TUBE = 0.013  # m, rim tube radius
GRIP_PITCH = math.radians(30.0)  # grip marks on the rim's front surface, from the top at wheel angle 0

# --- the stance and the strokes ------------------------------------------------------------------
# m from the wheel centre back along its axis. At 0.55 m the lowest grip marks were at the arm's
# full reach: the elbow straight (0.0-0.1 rad) at the grasp, and which way it bent as the hand
# rose was decided by a hair. Bent backward (its +60 deg side) it reached its limit mid-stroke, the
# arm could not follow the rim, and the held rim dragged the body (valve scene seed 0 with foot
# force difference control on, a 0.2 deg different stance roll: 870 N at the wrist, the feet slid
# 1.3 cm, the count ran 47 deg ahead of the wheel, 0.90 turns). Closer, the wrist's three joints
# reach their limits instead: at 0.45 m (valve scene seeds 1 and 2 of 0-4) the rim pushed back
# 260-320 N and the strokes were cut or the grasp missed. 0.48 m and 0.51 m turned a full turn on
# all of seeds 0-4 (elbow -0.9 rad at the grasp at 0.48 m, wrist forces 30-130 N); 0.50 m is
# between them, and the tolerance below keeps the stance within 2 cm of it.
STANCE_DISTANCE = 0.50
# Lower wheels put the lowest grip marks farther from the crouched shoulder: step_valve seed 0's
# wheel at 1.03 m, from 0.50 m, was grasped with the elbow at -0.1 rad and the strokes ran into the
# same backward-bent elbow (cut at 370-470 N). Below STANCE_FULL_HEIGHT the stance comes closer by
# STANCE_HEIGHT_SLOPE per metre of height, to at most STANCE_MIN_DISTANCE (the valve scene's seeds
# 0 and 4, 1.06 and 1.05 m, turned from 0.45-0.51 m; seeds 1-3, 1.10-1.19 m, needed >= 0.48 m).
STANCE_FULL_HEIGHT = 1.095  # m: the wheel centre's height above the floor the robot stands on
STANCE_HEIGHT_SLOPE = 0.6
STANCE_MIN_DISTANCE = 0.46
# The executive's stance planners see the target's (x, y, yaw) only, so the approach aims at
# STANCE_DISTANCE and the skill's stance check (which knows the height) walks the rest for a low wheel.
STANCE_LATERAL = 0.10  # m toward the working hand's side
# Closer than this: no corrective walk. The arm's good workspace is only a few cm deep (above):
# 3 cm off sideways or forward, the highest wheel of the valve scene (seed 2, 1.19 m) was missed.
STANCE_TOLERANCE = (0.02, math.radians(2.0))
STANCE_ACCEPT = (0.04, math.radians(3.0))  # after the corrective walks, still good enough to try
MAX_CORRECTION = (0.6, math.radians(30.0))  # farther than this: not at the valve, fail
# Rim angles (target frame, from the top toward the robot's left = counter-clockwise as the robot
# sees the wheel) that one hand's stroke spans: the right hand works the right half of the rim.
STROKE_RANGE = {"right": (math.radians(-150.0), math.radians(-30.0)),
                "left": (math.radians(30.0), math.radians(150.0))}
STROKE_RATE = math.radians(60.0)  # rad/s, omega_max of Eq. 5.2 (0.21 m/s at the rim)
LAG_GUESS = math.radians(3.0)  # the first stroke's expected shortfall (impedance yield, friction)
# Aim this far past the requested angle: the count ran 1-3.5 deg ahead of the wheel in the valve
# scene trials (seeds 0-4, ground truth scoring) and 2 deg in step_valve seed 0, where a final
# stroke aimed 5 deg past ended 0.7 deg short of the full turn (359.3 deg).
TURN_MARGIN = math.radians(10.0)
FINAL_OVERRUN = math.radians(20.0)  # the last stroke may run this far past the range's end
MIN_RESIST_MOMENT = 0.5  # N m against the motion: the rim was carried (the model's friction is ~3)
MIN_FOLLOW = 0.3  # the wheel turned at least this share of the commanded stroke
FIT_MAX_RMS = 0.001  # m: a rim-circle fit of the held palm this good refines the wheel centre ...
FIT_MAX_SHIFT = 0.03  # m: ... if it moves the centre less than this from the recognition
FIT_MIN_SAMPLES = 5
# A held palm's arc further than this from a circle means the body gave way under the push; between
# FIT_MAX_RMS and this the arc is only not good enough to move the centre by (step_valve seed 0: a
# 30 deg probe stroke carried the rim against 4 N m with a 3.3 mm arc, and the skill gave up on a
# turn that was happening; a 1 cm wobble at the 0.2 m rim is ~3 deg of count error at worst).
FIT_GAVE_WAY_RMS = 0.010  # m
PROBE_STROKE = math.radians(30.0)  # the first stroke's first part, before the axis is fitted
# A stroke is cut short (the rim let go, the turn counted so far, a regrasp) when the rim pushes
# back this hard, or the body starts to go: the capture point or the pelvis tilt this far from the
# commanded model's for STROKE_GUARD_TIME. A stiff arm's rim force acts on the whole body, and the
# balance control's desired ZMP does not know it (door_valve seed 0: the robot fell during a
# stroke, capture point 40 cm). Normal strokes: 30-150 N, 0.5-2 cm, < 0.5 deg.
STROKE_MAX_FORCE = 250.0  # N at the wrist, the hand's weight removed
STROKE_MAX_DCM_ERROR = 0.04  # m
STROKE_MAX_TILT_ERROR = math.radians(1.5)
STROKE_GUARD_TIME = 0.06  # s: over a limit this long (a regrasp's contact jolt is shorter)
MAX_CUT_STROKES = 3  # cut strokes in a row before the skill gives up
CROUCH_S = 2.2  # s for the "crouch" posture (CoM down 0.18 m at 0.1 m/s)
STAND_S = 2.0
RELEASE_S = 0.25
RETRACT_S = 0.6
FINAL_STANDOFF = 0.15  # m: last retract before the arm goes back to rest
# s: from the last retract the palm goes back along a straight line (base frame) to where it was
# at rest before the skill, and only then does the arm go to its rest posture: a joint-space swing
# from a reach across the wheel went through the rim (a 1300 N blow and a fall, valve scene
# seed 1 with a recognition 10 cm high, after the missed grasps).
UNREACH_S = 1.2
# After a missed grasp the retry waits this long at most, palm at rest, for a detection of the
# wheel made after the arm left it (door_carry_valve seed 0: while the arm was up the recogniser
# published nothing new for 12 s, and the retry re-read the estimate that had just missed).
FRESH_TIMEOUT_S = 6.0
# After the crouch, wait at most this long for a standing fix of the wheel (see _locate).
FIX_WAIT_S = 1.5


@dataclass(frozen=True)
class ValveModel:
    """The valve wheel as the skill knows it (see the module docstring)."""

    radius: float = VALVE_RADIUS
    tube: float = VALVE_TUBE
    grip_pitch: float = GRIP_PITCH

    @staticmethod
    def frame(T_valve: np.ndarray) -> np.ndarray:
        """The valve frame with its roll about the axis dropped: x = axis into the wall, z up.

        The wheel is symmetric about its axis, so a recogniser's roll carries no information;
        rebuilding z from the vertical keeps the rim angles referenced to the top.
        """
        T = np.asarray(T_valve, dtype=float)
        axis = T[:3, 0]
        if abs(axis[2]) > math.sin(math.radians(30.0)):
            raise ValueError(f"the valve axis is {math.degrees(math.asin(min(1.0, abs(axis[2])))):.0f} deg "
                             "from horizontal; this skill turns wall valves")
        # frame_from_axes keeps its z exactly: build z = axis, x = up, then relabel (x, y, z) as
        # (z, -y, x) of that frame: x = the axis, z = the vertical made orthogonal to it.
        F = frame_from_axes((0.0, 0.0, 1.0), axis, T[:3, 3])
        out = np.eye(4)
        out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = F[:3, 2], -F[:3, 1], F[:3, 0], T[:3, 3]
        return out

    def grip_frame(self, T_valve: np.ndarray, alpha: float) -> np.ndarray:
        """Palm frame at rim angle ``alpha``: on the rim's front surface, palm normal into the wall,
        fingers radially outward (the scene's grasp-site convention)."""
        T = np.asarray(T_valve)
        radial = math.cos(alpha) * T[:3, 2] + math.sin(alpha) * T[:3, 1]
        into = T[:3, 0]
        return frame_from_axes(radial, into, T[:3, 3] + self.radius * radial - self.tube * into)

    def nearest_grip(self, wheel_angle: float, near: float) -> float:
        """The grip mark's rim angle nearest ``near`` when the wheel has turned ``wheel_angle``."""
        k = round((near - wheel_angle) / self.grip_pitch)
        return wheel_angle + k * self.grip_pitch


def stance_distance(height: float | None) -> float:
    """How far back from the wheel centre to stand [m] for a wheel ``height`` m above the floor
    (None: unknown, ``STANCE_DISTANCE``); see ``STANCE_HEIGHT_SLOPE``."""
    if height is None:
        return STANCE_DISTANCE
    closer = STANCE_HEIGHT_SLOPE * max(0.0, STANCE_FULL_HEIGHT - float(height))
    return max(STANCE_MIN_DISTANCE, STANCE_DISTANCE - closer)


def valve_stance(target_pose: Any, hand: str = "right", floor_z: float = 0.0) -> tuple[float, float, float]:
    """The stance (x, y, yaw; the target's frame, usually map) for turning a valve with ``hand``.

    ``target_pose``: (x, y, yaw) or (x, y, z, roll, pitch, yaw) of the valve target, or anything
    with such a ``pose``; with z, the wheel's height above ``floor_z`` (the floor the robot will
    stand on, in the same frame: the map's floor at the start by default) sets the distance.
    """
    pose = getattr(target_pose, "pose", target_pose)
    pose = tuple(float(v) for v in pose)
    if len(pose) == 3:
        (x, y, yaw), height = pose, None
    else:
        x, y, yaw, height = pose[0], pose[1], pose[5], pose[2] - floor_z
    d = stance_distance(height)
    side = -1.0 if hand == "right" else 1.0
    lat = side * STANCE_LATERAL
    return (x - d * math.cos(yaw) - lat * math.sin(yaw),
            y - d * math.sin(yaw) + lat * math.cos(yaw), yaw)


@dataclass
class ValveStance:
    """A stance planner for the executive's approach (``planner=``): :func:`valve_stance`."""

    hand: str = "right"

    def __call__(self, recognition: Any) -> tuple[float, float, float]:
        return valve_stance(recognition, self.hand)


def _planar(T: np.ndarray) -> tuple[float, float, float]:
    return float(T[0, 3]), float(T[1, 3]), math.atan2(T[1, 0], T[0, 0])


class TurnValveBehaviour(SkillBehaviour):
    """The turn-valve state machine (see the module docstring); one ``phase`` at a time."""

    model = ValveModel()

    def initialise(self) -> None:
        super().initialise()
        self.stage = "idle"
        self.turned = 0.0  # rad, signed in the requested direction's sense (>= 0 when it works)
        self.wheel_angle = 0.0  # rad, CCW as the robot sees it: the skill's own estimate
        self.strokes: list[dict] = []
        self.misses: list[str] = []
        self.retries = 0
        self.walks = 0
        self._t = 0.0
        self._grasp: ReachGrasp | None = None
        self._T_valve: np.ndarray | None = None
        self._alpha = 0.0
        self._stroke_cmd = 0.0
        self._lag = LAG_GUESS
        self._tracker = AngleTracker()
        self._a0 = 0.0
        self._last_held = 0.0
        self._moments: list[float] = []
        self._slipped = False
        self._deadline = math.inf
        self._samples: list[np.ndarray] = []
        self._T_recognised: np.ndarray | None = None
        self._fit_offset: np.ndarray | None = None
        self.centre_fits: list[dict] = []
        self.grasps: list[dict] = []
        self._halting: str | None = None
        self._probe = False
        self._T_stroke: np.ndarray | None = None
        self._cut: str | None = None  # why the current stroke was cut short
        self._over_since: float | None = None
        self._peak = (0.0, 0.0, 0.0)  # this stroke's max wrist force [N], DCM error [m], tilt error [rad]
        self.cuts_in_row = 0
        self._T_rest_palm: np.ndarray | None = None  # base frame, before the reach
        self._then = "stand"
        self._t_clear = 0.0  # when the palm was back at rest after a missed grasp
        self._relocate = False  # the next regrasp re-reads the recognition (the rim was lost)
        self._t_still = math.inf  # since when the robot has stood where it is (legs held by this skill)
        self.source = ""  # where the last _locate read the wheel from: "standing" (fix) or "map"

    # --- helpers ---------------------------------------------------------------------------------
    @property
    def side(self) -> str:
        return self.params["hand"]

    @property
    def sign(self) -> float:
        """+1 for counter-clockwise (as the robot sees the wheel), -1 for clockwise."""
        return 1.0 if self.params["direction"] == "ccw" else -1.0

    @property
    def goal(self) -> float:
        return 2 * math.pi * self.params["turns"]

    def _enter(self, stage: str) -> None:
        self.stage = stage
        self._t = self.now
        self.feedback_message = f"{stage}: turned {math.degrees(self.turned):.0f} of {math.degrees(self.goal):.0f} deg"

    def _since(self) -> float:
        return self.now - self._t

    def _fix(self, target: Any) -> Any:
        """The target's standing fix if it is of the robot's current standing period, else None."""
        fix = getattr(target, "standing", None)
        return fix if fix is not None and fix.covers(self._t_still) else None

    def _locate(self) -> str | None:
        """Read the valve target (a fresh recognition) into the gait frame; the reason if it cannot.

        The target's standing fix (found on lidar data taken since the robot last stood still,
        placed without localization) is taken when there is one of this standing period: it is
        where the wheel is relative to the feet. Otherwise the map target through the current pose.
        """
        snap = self.context.snapshot()
        tid = self.params["target"]
        target = self._target(snap)
        if target is None:
            return f"no {tid!r} target in the world model (recognise the valve first)"
        fix = self._fix(target)
        try:
            if fix is not None:
                T = self.model.frame(fix.matrix())
            else:
                T_map = pose6_to_matrix(np.asarray(getattr(target, "pose", target), dtype=float))
                T = self.model.frame(self.context.gait_from_map(snap) @ T_map)
        except (ValueError, IndexError, TypeError) as exc:
            return f"target {tid!r}: {exc}"
        self.source = "standing" if fix is not None else "map"
        previous, self._T_recognised = self._T_recognised, T.copy()
        if self._fit_offset is not None and previous is not None \
                and np.linalg.norm(T[:3, 3] - previous[:3, 3]) < 0.02:
            T[:3, 3] += self._fit_offset  # the same wheel: keep what the hand learnt of its centre
        else:
            self._fit_offset = None
        self._T_valve = T
        return None

    def _stance_error(self) -> tuple[float, float, tuple[float, float, float]]:
        x, y, yaw = _planar(self._T_valve)
        left, right = self.controller.standing_feet()
        goal = valve_stance((x, y, float(self._T_valve[2, 3]), 0.0, 0.0, yaw), self.side,
                            floor_z=(left.z + right.z) / 2)
        sx, sy, syaw = stance_of(left, right)
        return math.hypot(goal[0] - sx, goal[1] - sy), abs(wrap_angle(goal[2] - syaw)), goal

    @property
    def _centre(self) -> np.ndarray:
        return self._T_valve[:3, 3]

    @property
    def _axis(self) -> np.ndarray:
        """The wheel axis toward the robot: a positive angle about it is counter-clockwise as seen."""
        return -self._T_valve[:3, 0]

    def _measured_angle(self) -> float:
        """The held palm's turn about the wheel axis, from its orientation (its fingers' radial
        direction), not its position about the estimated centre: a grasped palm turns exactly
        with the rim, while a centre 1-2 cm off reads a 100 deg stroke several degrees wrong and
        the next grasp misses its grip mark (door_valve seed 0: 108 deg read for ~100, the
        regrasp closed 4-5 cm and 6 deg from the mark, twice)."""
        x_palm = self.controller.measured_palm_pose(self.side)[:3, 0]
        return self._tracker.update(angle_about_axis(self._centre + x_palm, self._centre, self._axis,
                                                     self._T_valve[:3, 2]))

    def _start_alpha(self) -> float:
        lo, hi = STROKE_RANGE[self.side]
        return self.model.nearest_grip(self.wheel_angle, lo if self.sign > 0 else hi)

    def _new_grasp(self, fresh_reach: bool) -> None:
        self._alpha = self._start_alpha()
        T_grip = self.model.grip_frame(self._T_valve, self._alpha)
        params = GraspParams(pregrasp_time=2.0, approach_time=0.8, settle_time=0.2, tug_time=0.3)
        self._grasp = ReachGrasp(self.controller, self.side, T_grip, params, skip_pregrasp=not fresh_reach)
        self._grasp.start(self.now)
        self._enter("grasp")

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> Status | None:
        if self.params["turns"] <= 0:
            return self.fail(f"turns must be > 0, got {self.params['turns']}")
        timeout = self.params["timeout"]
        self._T_rest_palm = self.controller.palm_pose(self.side, "base")
        self._deadline = self.now + (timeout if timeout > 0 else 40.0 + 45.0 * self.params["turns"])
        if self.controller.walking:  # a walk still finishing its step: check once it stands
            why = self._locate()
            if why:
                return self.fail(why)
            self._enter("walk")
            return Status.RUNNING
        self._t_still = self.now
        why = self._locate()
        if why:
            return self.fail(why)
        return self._check_stance()

    def _check_stance(self) -> Status:
        d, a, goal = self._stance_error()
        if d <= STANCE_TOLERANCE[0] and a <= STANCE_TOLERANCE[1]:
            self.controller.go_to_posture("crouch")
            self._enter("crouch")
            return Status.RUNNING
        if self.walks >= 2 and d <= STANCE_ACCEPT[0] and a <= STANCE_ACCEPT[1]:
            self.controller.go_to_posture("crouch")
            self._enter("crouch")
            return Status.RUNNING
        if d > MAX_CORRECTION[0] or a > MAX_CORRECTION[1] or self.walks >= 2:
            return self.fail(f"not at a stance in front of the valve: {d:.2f} m and {math.degrees(a):.0f} deg "
                             "from it (approach the valve first)")
        left, right = self.controller.standing_feet()
        self.controller.walk(footsteps_towards(left, right, *goal, step_length=0.15))
        self.walks += 1
        self._enter("walk")
        self.feedback_message = f"corrective walk of {d:.2f} m, {math.degrees(a):.1f} deg to the valve stance"
        return Status.RUNNING

    def step(self) -> Status:
        c = self.controller
        if c.fallen:
            return self.fail(f"fell: {c.fall_reason}")
        if self.now > self._deadline:
            return self.fail(f"timed out after {self.now - self.started_at:.0f} s having turned "
                             f"{math.degrees(self.turned):.0f} of {math.degrees(self.goal):.0f} deg")
        handler = getattr(self, f"_stage_{self.stage}")
        return handler()

    # --- stages ----------------------------------------------------------------------------------
    def _stage_walk(self) -> Status:
        if self.controller.walking or self.controller.state != "standing" or self._since() < 0.3:
            return Status.RUNNING
        self._t_still = self.now
        if self.source == "standing":
            # A walk planned from a standing fix: the wheel stays where the fix put it in the gait
            # frame (a short walk's own drift, 1-2 cm, is less than the map chain's error, and the
            # next crouch brings a new fix). The map target would undo the correction.
            return self._check_stance()
        why = self._locate()  # the recogniser kept updating it while we walked
        return self.fail(why) if why else self._check_stance()

    def _stage_stand_up(self) -> Status:
        return Status.RUNNING if self._since() < STAND_S else self._check_stance()

    def _stage_crouch(self) -> Status:
        if self._since() < CROUCH_S:
            return Status.RUNNING
        # The crouch takes two lidar revolutions: a standing fix is usually there by now; if
        # not, wait a little for one before settling for the map target.
        if self._fix(self._target(self.context.snapshot())) is None and self._since() < CROUCH_S + FIX_WAIT_S:
            return Status.RUNNING
        why = self._locate()
        if why:
            return self.fail(why)
        if self.source == "standing" and self.walks < 2:
            # The stance was checked on the map target; the fix says where the wheel really is
            # relative to the feet, and the arm's good workspace is a few cm deep: stand up and
            # step to the stance if the fix puts it out of tolerance.
            d, a, _ = self._stance_error()
            if d > STANCE_TOLERANCE[0] or a > STANCE_TOLERANCE[1]:
                self.controller.go_to_posture("stand")
                self._enter("stand_up")
                self.feedback_message = (f"the standing fix puts the stance {d:.3f} m, {math.degrees(a):.1f} deg off: "
                                         "standing up to step to it")
                return Status.RUNNING
        self._new_grasp(fresh_reach=True)
        return Status.RUNNING

    def _stage_grasp(self) -> Status:
        status = self._grasp.update(self.now)
        if status is Status.RUNNING:
            return status
        o = self._grasp.outcome
        self.grasps.append({"alpha_deg": math.degrees(self._alpha), "source": self.source,
                            "hand": o.hand_state, "tug_n": o.tug_force,
                            "contact_n": o.contact_force, "depth_mm": 1000 * o.depth_correction,
                            "ok": status is Status.SUCCESS})
        if status is Status.SUCCESS:
            self.retries = 0
            if o.depth_correction:  # the palm felt the rim's face there: the wheel is that deep
                self._T_valve = self._T_valve.copy()
                self._T_valve[:3, 3] += o.depth_correction * self._T_valve[:3, 0]
                self._remember_correction()
            return self._begin_stroke()
        self.misses.append(self._grasp.reason)
        self.log.info("%s: %s", self.name, self._grasp.reason)
        if self.retries >= 1:
            return self._abandon(f"{self._grasp.reason}; the retry from a fresh recognition missed too")
        self.retries += 1
        self.controller.move_hand(self.side, standoff(self._grasp.T_grasp, self._grasp.p.standoff), RETRACT_S)
        self._enter("recover")
        return Status.RUNNING

    def _stage_recover(self) -> Status:
        if not self.controller.hand_done(self.side):
            return Status.RUNNING
        self.controller.release(self.side)
        self._palm_to_rest()  # out of the laser's view of the wheel
        self._enter("clear")
        return Status.RUNNING

    def _stage_clear(self) -> Status:
        if not self.controller.hand_done(self.side):
            return Status.RUNNING
        self._t_clear = self.now
        self._enter("refresh")
        return Status.RUNNING

    def _stage_refresh(self) -> Status:
        seen = self._target_seen()
        fresh = seen is not None and seen > self._t_clear
        if not fresh and self._since() < FRESH_TIMEOUT_S:
            return Status.RUNNING
        if not fresh:
            self.log.info("%s: no new detection of the valve %.0f s after the arm cleared it; retrying from "
                          "the last one", self.name, FRESH_TIMEOUT_S)
        why = self._locate()  # a fresh recognition: the target as the recogniser has it now
        if why:
            return self._abandon(why)
        self._new_grasp(fresh_reach=True)
        return Status.RUNNING

    def _target(self, snap) -> Any:
        """The valve's entry in world ``targets`` (None: not recognised)."""
        entry = snap.get("targets")
        targets = entry.value if entry is not None else None
        return targets.get(self.params["target"]) if targets else None

    def _target_seen(self) -> float | None:
        """When the valve target's newest detection's data was taken (its standing fix's, when it
        has one of this standing period), if there is a target."""
        target = self._target(self.context.snapshot())
        fix = self._fix(target)
        seen = fix.stamp if fix is not None else getattr(target, "last_seen", None)
        return float(seen) if seen is not None else None

    def _begin_stroke(self, T_start: np.ndarray | None = None) -> Status:
        remaining = self.goal + TURN_MARGIN - self.turned
        lo, hi = STROKE_RANGE[self.side]
        room = (hi - self._alpha) if self.sign > 0 else (self._alpha - lo)
        # A stroke ends at the range's end, unless a little more finishes the job: that saves a
        # whole regrasp for a few degrees.
        if remaining <= room + FINAL_OVERRUN:
            room = remaining
        stroke = max(math.radians(10.0), min(room, remaining) + self._lag)
        # Until the hand's own arc has located the axis, a short probe stroke first: an arc about a
        # centre recognised a centimetre or two off drags the held rim sideways through the
        # impedance (tens of newtons over 120 deg: enough to slide the feet); 30 deg is enough to fit.
        self._probe = not any(f["used"] for f in self.centre_fits) and stroke > 1.5 * PROBE_STROKE
        if self._probe:
            stroke = PROBE_STROKE
        self._stroke_cmd = self.sign * stroke
        T_start = self._grasp.T_grasp if T_start is None else T_start
        self._T_stroke = T_start
        path = arc_path(T_start, self._centre, self._axis, self._stroke_cmd)
        rate = STROKE_RATE / 2 if self._probe else STROKE_RATE  # the probe slower: more samples to fit
        self.controller.move_hand_path(self.side, path, [abs(self._stroke_cmd) / rate / len(path)] * len(path))
        self._tracker = AngleTracker()
        self._a0 = self._measured_angle()
        self._last_held = self._a0
        self._samples = [self.controller.measured_palm_pose(self.side)[:3, 3]]
        self._moments = []
        self._slipped = False
        self._cut = None
        self._over_since = None
        self._peak = (0.0, 0.0, 0.0)
        self._enter("turn")
        return Status.RUNNING

    def _guard(self) -> str | None:
        """Why the stroke must stop now (the rim's force or the body's balance), or None."""
        c = self.controller
        force = float(np.linalg.norm(c.wrist_wrench(self.side)[:3]))
        status = c.status
        m = getattr(status, "measured", None)
        dcm = float(np.hypot(*m.dcm_error)) if m is not None else 0.0
        tilt = float(np.hypot(*m.tilt_error)) if m is not None else 0.0
        self._peak = (max(self._peak[0], force), max(self._peak[1], dcm), max(self._peak[2], tilt))
        why = None
        if force > STROKE_MAX_FORCE:
            why = f"the rim pushed back {force:.0f} N (> {STROKE_MAX_FORCE:.0f} N)"
        elif dcm > STROKE_MAX_DCM_ERROR:
            why = f"the capture point moved {100 * dcm:.1f} cm (> {100 * STROKE_MAX_DCM_ERROR:.0f} cm)"
        elif tilt > STROKE_MAX_TILT_ERROR:
            why = f"the pelvis tilted {math.degrees(tilt):.1f} deg (> {math.degrees(STROKE_MAX_TILT_ERROR):.1f} deg)"
        if why is None:
            self._over_since = None
            return None
        if self._over_since is None:
            self._over_since = self.now
        return why if self.now - self._over_since >= STROKE_GUARD_TIME else None

    def _stage_turn(self) -> Status:
        c = self.controller
        a = self._measured_angle()
        if c.hand_state(self.side) == "holding" and not self._slipped:
            self._last_held = a
            T_palm = c.measured_palm_pose(self.side)
            self._samples.append(T_palm[:3, 3])
            m = moment_about_axis(c.wrist_wrench(self.side), sensor_position(T_palm, self.side),
                                  self._centre, self._axis)
            self._moments.append(-self.sign * m)  # the rim resists: a moment against the motion
        else:
            self._slipped = True
        if self._cut is None and not self._slipped:
            self._cut = self._guard()
            if self._cut is not None:
                # Stop pushing: hold the palm where it is commanded now and let go of the rim.
                self.log.info("%s: stroke %d cut short: %s", self.name, len(self.strokes) + 1, self._cut)
                c.move_hand(self.side, c.palm_pose(self.side, "gait"), RELEASE_S)
        if self._cut is None and not c.hand_done(self.side):
            return Status.RUNNING
        achieved = self._last_held - self._a0  # signed, CCW positive
        read = achieved  # from the palm's orientation
        # A cut stroke's arc is not fitted: the body, not only the rim, moved the hand.
        refined = self._refine_centre() if self._cut is None else None
        if refined is not None:
            achieved = refined
        elif self._cut is None and self.centre_fits and self.centre_fits[-1]["rms_mm"] > 1000 * FIT_GAVE_WAY_RMS:
            # The held palm's path was no circle: the body gave way under the push (a foot slid or
            # rocked), so neither the measured nor the commanded sweep says what the rim did.
            c.release(self.side)
            return self._abandon(f"the hand's arc about the wheel was not a circle "
                                 f"(rms {self.centre_fits[-1]['rms_mm']:.1f} mm): the body gave way under the "
                                 "push and the turn count cannot be trusted")
        resist = float(np.median(self._moments)) if self._moments else 0.0
        # What the rim turned while the hand held it counts, even if it slipped off later.
        carried = resist >= MIN_RESIST_MOMENT
        counted = self.sign * achieved if carried else 0.0
        self.strokes.append({"commanded_deg": math.degrees(self._stroke_cmd), "achieved_deg": math.degrees(achieved),
                             "resist_nm": resist, "held": not self._slipped, "counted_deg": math.degrees(counted),
                             "max_force_n": self._peak[0], "max_dcm_cm": 100 * self._peak[1],
                             "max_tilt_deg": math.degrees(self._peak[2]), "cut": self._cut,
                             "read_deg": math.degrees(read)})
        self.log.info("%s: stroke %d commanded %.1f deg, hand swept %.1f deg, rim resisted %.2f N m%s",
                      self.name, len(self.strokes), math.degrees(self._stroke_cmd), math.degrees(achieved), resist,
                      "" if carried else " (not counted)")
        if carried:
            self.turned += counted
            self.wheel_angle += achieved
            if not self._slipped and self._cut is None:
                self._lag = max(0.0, abs(self._stroke_cmd) - abs(achieved))
        if self._cut is not None:
            c.release(self.side)
            self.cuts_in_row += 1
            self._stroke_cmd = achieved  # the retract and the return start from where the hand let go
            self._enter("release")
            if self.cuts_in_row >= MAX_CUT_STROKES:
                return self._abandon(f"{MAX_CUT_STROKES} strokes in a row cut short, the last as {self._cut}")
            return Status.RUNNING
        self.cuts_in_row = 0
        if self._probe and carried and not self._slipped and c.hand_state(self.side) == "holding":
            # Go on in the same grasp from where the palm really is, about the refined centre.
            T_palm = c.measured_palm_pose(self.side)
            self._alpha = angle_about_axis(T_palm[:3, 3], self._centre, self._axis, self._T_valve[:3, 2])
            self._lag = LAG_GUESS
            return self._begin_stroke(T_palm)
        c.release(self.side)
        self._enter("release")
        if self._slipped:
            return self._abandon_or_retry("the hand lost the rim during a stroke")
        if abs(achieved) < MIN_FOLLOW * abs(self._stroke_cmd):
            return self._abandon(f"the wheel did not follow the hand: it turned {math.degrees(abs(achieved)):.0f} "
                                 f"of {math.degrees(abs(self._stroke_cmd)):.0f} deg (stuck?)")
        if not carried:
            return self._abandon(f"the wrist felt no load while turning ({resist:.2f} N m < "
                                 f"{MIN_RESIST_MOMENT} N m): the rim was not turned")
        return Status.RUNNING

    def _refine_centre(self) -> float | None:
        """Fit the circle the held palm swept (the rim turns about the true axis) and move the
        wheel centre there; return the stroke's angle about the refined centre, or None.

        A recognised centre a few millimetres off sideways makes the angle swept over a 120 deg
        stroke read degrees wrong (and the next grip mark be missed); the hand's own arc is a
        far better measure of where the axis is (cf. thesis Eq. 5.1's wheel frame).
        """
        if len(self._samples) < FIT_MIN_SAMPLES:
            return None
        centre, radius, rms = fit_circle(self._samples, self._centre, self._axis)
        shift = float(np.linalg.norm(centre - self._centre))
        ok = rms <= FIT_MAX_RMS and shift <= FIT_MAX_SHIFT and abs(radius - self.model.radius) < 0.05
        self.centre_fits.append({"shift_mm": 1000 * shift, "radius_m": radius, "rms_mm": 1000 * rms, "used": ok})
        if not ok:
            return None
        x = self._T_valve[:3, 0]
        new = centre + ((self._centre - centre) @ x) * x  # in the wheel plane; depth as recognised
        self._T_valve = self._T_valve.copy()
        self._T_valve[:3, 3] = new
        self._remember_correction()
        tracker = AngleTracker()
        angles = [tracker.update(angle_about_axis(p, new, self._axis, self._T_valve[:3, 2])) for p in self._samples]
        return angles[-1] - angles[0]

    def _remember_correction(self) -> None:
        """What the hand has learnt of the wheel (its depth from contact, its centre from the arc),
        as an offset from the recognition it corrects: later recognitions of the same wheel keep it."""
        if self._T_recognised is not None:
            self._fit_offset = self._T_valve[:3, 3] - self._T_recognised[:3, 3]

    def _abandon_or_retry(self, why: str) -> Status:
        self.misses.append(why)
        if self.retries >= 1:
            return self._abandon(why)
        self.retries += 1
        self._relocate = True
        self._enter("release")
        return Status.RUNNING

    def _stage_release(self) -> Status:
        if self._since() < RELEASE_S:
            return Status.RUNNING
        T_end = rotate_about_axis(self._T_stroke, self._centre, self._axis, self._stroke_cmd)
        self._T_end = T_end
        self.controller.move_hand(self.side, standoff(T_end, self._grasp.p.standoff), RETRACT_S)
        self._enter("retract")
        return Status.RUNNING

    def _stage_retract(self) -> Status:
        if not self.controller.hand_done(self.side):
            return Status.RUNNING
        if self.turned >= self.goal:
            self.controller.move_hand(self.side, standoff(self._T_end, FINAL_STANDOFF), RETRACT_S)
            self._enter("finish")
            return Status.RUNNING
        # A regrasp after a stroke keeps the wheel where the hand found it: the hand's depth and arc
        # corrections are better than a recognition re-read through the pose estimate
        # (door_carry_valve seed 0: re-read mid-turn, the wheel moved 7 cm sideways in the gait
        # frame and the regrasp closed on nothing). Not followed: a body that turns on its soles
        # under hard strokes (the same run: 2 deg in two cut strokes, then a grasp 3.4 cm off).
        # Following it through the filter's own motion or the held palm's end point was tried and
        # was worse (3-4 cm). After the rim was lost, the retry reads a fresh recognition.
        if self._relocate:
            self._relocate = False
            why = self._locate()
            if why:
                return self._abandon(why)
        # Return along the arc at the stand-off to the next stroke's grip mark.
        nxt = self._start_alpha()
        delta = nxt - (self._alpha + self._stroke_cmd)
        path = arc_path(standoff(self._T_end, self._grasp.p.standoff), self._centre, self._axis, delta)
        path[-1] = standoff(self.model.grip_frame(self._T_valve, nxt), self._grasp.p.standoff)
        self.controller.move_hand_path(self.side, path, [max(0.8, abs(delta) / (2 * STROKE_RATE)) / len(path)] * len(path))
        self._enter("return")
        return Status.RUNNING

    def _stage_return(self) -> Status:
        if not self.controller.hand_done(self.side):
            return Status.RUNNING
        self._new_grasp(fresh_reach=False)
        return Status.RUNNING

    def _stage_finish(self) -> Status:
        if not self.controller.hand_done(self.side):
            return Status.RUNNING
        return self._unreach("stand")

    def _unreach(self, then: str) -> Status:
        """Palm back to its pose at rest (base frame, straight line), then stage ``then``."""
        self.controller.release(self.side)
        self._palm_to_rest()
        self._then = then
        self._enter("unreach")
        return Status.RUNNING

    def _stage_unreach(self) -> Status:
        if not self.controller.hand_done(self.side):
            return Status.RUNNING
        self._rest_arm()
        self.controller.go_to_posture("stand")
        self._enter(self._then)
        return Status.RUNNING

    def _stage_stand(self) -> Status:
        if self._since() < STAND_S:
            return Status.RUNNING
        self.feedback_message = (f"turned the valve {math.degrees(self.turned):.0f} deg "
                                 f"({self.turned / (2 * math.pi):.2f} turns) in {len(self.strokes)} strokes")
        return Status.SUCCESS

    def _stage_failing(self) -> Status:
        if self._since() < STAND_S:
            return Status.RUNNING
        return self.fail(self._why)

    def _abandon(self, why: str) -> Status:
        """Fail safely: open the hand, back it off, arm to rest, stand up; then FAILURE with ``why``."""
        self._why = f"{why} (turned {math.degrees(self.turned):.0f} of {math.degrees(self.goal):.0f} deg)"
        self.controller.release(self.side)
        T = self.controller.palm_pose(self.side, "gait")
        self.controller.move_hand(self.side, standoff(T, FINAL_STANDOFF - 0.05), RETRACT_S)
        self._enter("abandon")
        return Status.RUNNING

    def _stage_abandon(self) -> Status:
        if not self.controller.hand_done(self.side):
            return Status.RUNNING
        return self._unreach("failing")

    def _palm_to_rest(self) -> None:
        """Impedance off, the palm back along a straight line (base frame) to its pose at rest."""
        self.controller.set_hand_impedance(self.side, False)
        if self._T_rest_palm is not None:
            self.controller.move_hand(self.side, self._T_rest_palm, UNREACH_S, frame="base")

    def _rest_arm(self) -> None:
        self.controller.release(self.side)
        self.controller.set_hand_impedance(self.side, False)
        self.controller.release_hand_target(self.side)

    def halt(self) -> None:
        """Stop safely: a walk finishes its step; a hand at the wheel opens and backs off along the
        axis before the arm goes to rest (``at_rest`` sequences it), so it does not drag the rim."""
        c = self.controller
        self._halting = None
        if c.walking:
            c.stop()
            return
        if self.stage in ("idle", "walk", "crouch", "refresh", "stand", "failing"):
            self._halting = "rest"
            return
        c.release(self.side)
        c.move_hand(self.side, standoff(c.palm_pose(self.side, "gait"), FINAL_STANDOFF - 0.05), RETRACT_S)
        self._halting = "retract"

    def at_rest(self) -> bool:
        c = self.controller
        if getattr(self, "_halting", None) == "retract":
            if not c.hand_done(self.side):
                return False
            self._halting = "unreach"
            self._palm_to_rest()
        if getattr(self, "_halting", None) == "unreach":
            if not c.hand_done(self.side):
                return False
            self._halting = "rest"
        if getattr(self, "_halting", None) == "rest":
            self._rest_arm()
            if not c.walking:
                c.go_to_posture("stand")
            self._halting = None
        return c.at_rest() and c.hand_done(self.side)

    def making_progress(self) -> bool:
        return self.phase is Phase.ACTIVE and self.stage not in ("idle", "failing")


class TurnValveSkill(Skill):
    """Grasp a valve wheel's rim and turn it ``turns`` full turns, regrasping as needed."""

    name = "turn_valve"
    description = ("turn the valve target's wheel by `turns` full turns with one hand (stance check and "
                   "corrective walk, rim grasp with a tug test, 120 deg strokes, regrasps)")
    category = Category.MANIPULATION
    resources = frozenset({"arms", "legs", "base"})
    reads = ("control", "pose", "targets")
    parameters = (
        Parameter("target", "str", "valve", "world-model target id of the valve"),
        Parameter("turns", "float", 1.0, "full turns to make (> 0)"),
        Parameter("direction", "str", "ccw", "ccw (counter-clockwise as the robot sees it: opens a "
                                             "right-handed valve) or cw", choices=("ccw", "cw")),
        Parameter("hand", "str", "right", "the hand that turns", choices=("right", "left")),
        Parameter("timeout", "float", 0.0, "fail after this many seconds (0: 40 s + 45 s per turn)"),
    )
    preconditions = (controller_ready,)
    hold_conditions = (upright,)
    behaviour = TurnValveBehaviour
