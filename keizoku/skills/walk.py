"""Built-in skills on the controller alone: ``walk`` (to a goal pose), ``stand`` and ``look_at``.

``walk`` is the simple, flat-floor walk of the executive issue: it plans a straight-line footstep
sequence with ``keizoku.control.footsteps.footsteps_towards`` and sends it to the controller.
The goal is the pose of the *stance* (the midpoint between the soles and their mean yaw) in the
map frame. It converts to the controller's gait frame through ``SkillContext.gait_from_map``,
that is through the controller's ``target_base_pose``: until localization writes a fused ``pose``
the map frame is the gait frame at start, so this walk is **odometry only** - it succeeds when
the controller's own planned stance is within tolerance of the goal, whatever the real robot's
drift against that plan. The heightmap planner, collision checks and online footstep correction
of issue 7 replace the planning step, not this interface.

The goal may be dynamic (a callable, Python trees only): it is re-read every step and the
remaining footsteps are replaced when it moves (recognise-while-moving's stance goal).

``stand`` holds the stance for a while (or until halted); ``look_at`` points the head camera at a
point, claiming only the head, so it can run in a ``Parallel`` beside a walk.
"""

from __future__ import annotations

import math

import numpy as np

from keizoku.control.footsteps import Footstep, footsteps_towards, other
from keizoku.control.gait import GaitParams, beside
from keizoku.skills.base import (
    Category, Parameter, Phase, Skill, SkillBehaviour, Status, controller_ready, joints_below, planar_matrix,
    upright, wrap_angle)

_GAIT = GaitParams()
STEP_TIME_S = _GAIT.single_support_duration * (1 + _GAIT.double_support_ratio)  # 0.91 s
FEET_SPACING = _GAIT.feet_spacing
LEG_LIMIT_C = 95.0  # refuse to start walking with a leg joint this hot (T_max is 100 C)


def stance_of(left: Footstep, right: Footstep) -> tuple[float, float, float]:
    """(x, y, yaw) of the midpoint between two soles and their mean yaw."""
    yaw = math.atan2(math.sin(left.yaw) + math.sin(right.yaw), math.cos(left.yaw) + math.cos(right.yaw))
    return (left.x + right.x) / 2, (left.y + right.y) / 2, yaw


def _apply(T: np.ndarray, pose: tuple[float, float, float]) -> tuple[float, float, float]:
    P = T @ planar_matrix(*pose)
    return float(P[0, 3]), float(P[1, 3]), math.atan2(P[1, 0], P[0, 0])


class WalkBehaviour(SkillBehaviour):
    """Plans footsteps to the goal, sends them, follows a moving goal, stops safely when halted."""

    def initialise(self) -> None:
        super().initialise()
        self._goal_gait: tuple[float, float, float] | None = None
        self._sent_at: float | None = None
        self._deadline = math.inf
        self._landed = 0
        self._attempts = 0
        self._replans = 0
        self.footsteps: list[Footstep] = []

    # --- goal handling ---------------------------------------------------------------------------
    def goal_map(self) -> tuple[float, float, float] | None:
        return self.param("goal")

    def _goal_in_gait(self) -> tuple[float, float, float] | None:
        g = self.goal_map()
        if g is None:
            return None
        return _apply(self.context.gait_from_map(), tuple(g))

    def _error(self, goal: tuple[float, float, float]) -> tuple[float, float]:
        x, y, yaw = stance_of(*self.controller.standing_feet())
        return math.hypot(goal[0] - x, goal[1] - y), abs(wrap_angle(goal[2] - yaw))

    def _within(self, goal: tuple[float, float, float]) -> bool:
        d, a = self._error(goal)
        return d <= self.params["tolerance_xy"] and a <= self.params["tolerance_yaw"]

    def _plan(self, left: Footstep, right: Footstep, goal: tuple[float, float, float],
              first: str | None = None) -> list[Footstep]:
        scale = min(1.0, max(0.25, float(self.context.speed_scale)))
        return footsteps_towards(left, right, goal[0], goal[1], goal[2],
                                 step_length=self.params["step_length"] * scale, first=first)

    def _send(self, goal: tuple[float, float, float]) -> None:
        left, right = self.controller.standing_feet()
        steps = self._plan(left, right, goal)
        self.controller.walk(steps)
        self.footsteps = steps
        self._goal_gait = goal
        self._attempts += 1
        self._sent_at = self.now
        self._landed = -1
        timeout = self.params["timeout"]
        if timeout <= 0:
            timeout = 5.0 + 1.5 * STEP_TIME_S * (len(steps) + 2)
        self._deadline = self.now + timeout
        self.feedback_message = f"walking {len(steps)} footsteps to ({goal[0]:.2f}, {goal[1]:.2f}, {goal[2]:.2f})"
        self.log.debug("%s: %s", self.name, self.feedback_message)

    def _replan_in_flight(self, goal: tuple[float, float, float]) -> None:
        """Replace the footsteps after the one in flight with a plan to the new goal."""
        remaining = self.controller.remaining_footsteps()
        if not remaining or self.controller.support == "both":
            return  # wait for a single support: the foot in flight is known then
        landing = remaining[0]
        # Plan from the landing foot and a virtual partner beside it: the stance foot's next step
        # then goes a full step past the landing foot, not half a step (as planning from the
        # midpoint of the stance foot, a step behind, would).
        partner = beside(landing, FEET_SPACING)
        feet = {landing.side: landing, partner.side: partner}
        steps = self._plan(feet["left"], feet["right"], goal, first=other(landing.side))
        applied = self.controller.replace_footsteps(steps)  # False: applied at the next single support
        self.footsteps = [landing] + steps
        self._goal_gait = goal
        self._replans += 1
        self._deadline = max(self._deadline, self.now + 5.0 + 1.5 * STEP_TIME_S * (len(steps) + 2))
        self.feedback_message = f"goal moved: replanned {len(steps)} footsteps{'' if applied else ' (pending)'}"

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> Status | None:
        goal = self._goal_in_gait()
        if goal is None:
            self.feedback_message = "waiting for a goal"
            return Status.RUNNING
        if self._within(goal):
            self.feedback_message = "already at the goal"
            return Status.SUCCESS
        self._send(goal)
        return Status.RUNNING

    def step(self) -> Status:
        c = self.controller
        if c.fallen:
            return self.fail(f"fell: {c.fall_reason}")
        if self.now > self._deadline:
            return self.fail(f"timed out after {self.now - self._sent_at:.1f} s with "
                             f"{len(c.remaining_footsteps())} footsteps left")
        goal = self._goal_in_gait()
        if goal is None:
            self.feedback_message = "waiting for a goal"
            return Status.RUNNING
        if self._goal_gait is None:
            if self._within(goal):
                return Status.SUCCESS
            self._send(goal)
            return Status.RUNNING
        moved = (math.hypot(goal[0] - self._goal_gait[0], goal[1] - self._goal_gait[1]) > 0.02
                 or abs(wrap_angle(goal[2] - self._goal_gait[2])) > math.radians(2.0))
        if c.walking:
            # The goal is re-read every tick and acted on once per step, in single support (the
            # foot in flight is known then; the gait applies a late replacement at the next one).
            if moved and c.support != "both" and c.landed_count != self._landed:
                self._replan_in_flight(goal)
                self._landed = c.landed_count
            return Status.RUNNING
        if c.state != "standing":
            return Status.RUNNING
        if self._within(goal):
            d, a = self._error(goal)
            self.feedback_message = f"at the goal ({100 * d:.1f} cm, {math.degrees(a):.1f} deg)"
            return Status.SUCCESS
        if self._attempts >= 3:
            d, a = self._error(goal)
            return self.fail(f"stopped {d:.2f} m and {math.degrees(a):.1f} deg from the goal after "
                             f"{self._attempts} plans")
        self._send(goal)
        return Status.RUNNING

    def halt(self) -> None:
        if self.controller.walking:
            self.controller.stop()  # finishes the step in flight, brings the feet together

    def at_rest(self) -> bool:
        return self.controller.at_rest()

    def making_progress(self) -> bool:
        return self.phase is Phase.ACTIVE and self.controller.walking


class WalkSkill(Skill):
    """Walk to a goal pose (flat floor, straight-line footsteps, odometry-only goal frame)."""

    name = "walk"
    description = "walk to a stance pose in the map frame (flat floor; odometry only until localization exists)"
    category = Category.LOCOMOTION
    resources = frozenset({"legs", "base"})
    reads = ("control", "pose", "joint_temperature")
    velocity_model = "walk"
    parameters = (
        Parameter("goal", "pose2d", doc="stance goal [x, y, yaw] in the map frame", dynamic=True),
        Parameter("tolerance_xy", "float", 0.05, "success radius of the stance [m]"),
        Parameter("tolerance_yaw", "float", 0.05, "success yaw error [rad]"),
        Parameter("step_length", "float", 0.2, "forward step length [m]"),
        Parameter("timeout", "float", 0.0, "fail after this many seconds (0: from the footstep count)"),
    )
    preconditions = (controller_ready, joints_below(LEG_LIMIT_C, ("hip", "knee", "ankle")))
    hold_conditions = (upright,)
    behaviour = WalkBehaviour


class StandBehaviour(SkillBehaviour):
    def start(self) -> Status | None:
        if self.controller.walking:
            self.controller.stop()
        self.feedback_message = "standing"
        return None

    def step(self) -> Status:
        if self.controller.fallen:
            return self.fail(f"fell: {self.controller.fall_reason}")
        duration = self.params["duration"]
        if duration > 0 and self.now - self.started_at >= duration - 1e-9 and self.controller.at_rest():
            return Status.SUCCESS
        return Status.RUNNING

    def at_rest(self) -> bool:
        return self.controller.at_rest()


class StandSkill(Skill):
    """Stand still (wait, hold the legs) for a time, or until halted."""

    name = "stand"
    description = "stand still for `duration` seconds (<= 0: until halted)"
    category = Category.POSTURE
    resources = frozenset({"legs", "base"})
    reads = ("control",)
    parameters = (Parameter("duration", "float", 1.0, "seconds to stand (<= 0: until halted)"),)
    preconditions = (controller_ready,)
    hold_conditions = (upright,)
    behaviour = StandBehaviour


class LookAtBehaviour(SkillBehaviour):
    def _point_in_gait(self) -> np.ndarray:
        p = self.param("target")
        T = self.context.gait_from_map()
        return (T @ np.array([p[0], p[1], p[2], 1.0]))[:3]

    def start(self) -> Status | None:
        self.controller.look_at(self._point_in_gait())
        self.feedback_message = "looking"
        return None

    def step(self) -> Status:
        if self.params["hold"]:
            self.controller.look_at(self._point_in_gait())  # the map moves under a walking robot
            return Status.RUNNING
        if self.now - self.started_at >= self.params["duration"] - 1e-9:
            return Status.SUCCESS
        return Status.RUNNING

    def terminate(self, new_status: Status) -> None:
        if self.phase is Phase.ACTIVE and self.params["release"]:
            self.controller.look_at(None)
        super().terminate(new_status)


class LookAtSkill(Skill):
    """Point the head camera at a point in the map frame."""

    name = "look_at"
    description = "point the head camera at a map-frame point"
    category = Category.PERCEPTION
    resources = frozenset({"head"})
    reads = ("control", "pose")
    parameters = (
        Parameter("target", "point3d", doc="[x, y, z] in the map frame", dynamic=True),
        Parameter("duration", "float", 1.0, "seconds to settle the gaze before SUCCESS"),
        Parameter("hold", "bool", False, "keep looking (RUNNING) until halted"),
        Parameter("release", "bool", True, "return the head to rest when done"),
    )
    preconditions = (controller_ready,)
    hold_conditions = (upright,)
    behaviour = LookAtBehaviour
