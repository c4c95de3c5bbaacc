"""Built-in skills on the controller alone: ``walk`` (to a goal pose), ``stand`` and ``look_at``.

``walk`` plans footsteps to a goal stance on the accumulated map and walks them, correcting the
remaining landings from the localization error as it goes (thesis §4.6.2, ch. 6 §2):

* **Planning** (``keizoku.skills.footstep_planner``): weighted A* over foot placements on the
  world ``map``'s heightmap (the *remembered* map, never only the newest scan: a carried box that
  hides the feet from the laser changes nothing, ch. 6 §2.6), footholds snapped to the detected
  ``planes`` (ch. 6 §2.2) and refused across edges, a body box checked against the map's
  python-fcl octree with a 0.22 m foot band so steps are stepped on, not avoided (§4.6.2: the
  map's default band is 0.2 m, but a 15 cm step fills 5 cm octree cells up to 0.2 m). The map
  is in the odometry-origin frame; ``odom_correction`` (map <- odom) and
  ``SkillContext.gait_from_map`` (gait <- map) take the feet there and the footsteps back.
* **Unknown terrain policy**: with a map, cells never observed (and beyond the hole filling) are
  not footholds, except the ground under and between the current soles (the robot stands on it,
  even when its own body hides it). With no map
  at all (no world ``map``, e.g. the ``flat`` scene without sensors) the floor is taken as flat
  at the current feet's height and free: the walk is then the odometry-only, obstacle-blind walk
  of the executive issue, planned by the same search.
* **Receding horizon**: a goal on unknown terrain or beyond the heightmap's 8 x 8 m window (the
  valve stance seen from the door), or one no plan reaches over known ground, is walked toward
  through partial plans: the planner plans to the reachable known place nearest the goal (a few
  tens of cm inside the known area, facing the goal); the walk takes ``horizon_steps`` footsteps
  of it and re-plans from the foot in flight on the grown map (as for a moved goal), until a
  plan reaches the goal. It fails with the unknown-terrain reason only when no known ground
  brings the robot nearer the goal.
* **Goal stance in collision**: a stance goal whose body box hits the map (planned from a
  recognised object a few cm too near the furniture under it: the box on its table, where the
  body box's front is ~10 cm from the table edge, less the map's 5 cm cells and the recognition's
  and localization's errors) is moved back along its facing, 5 cm at a time up to ``backoff``, to
  the nearest free stance; the walk succeeds there (a manipulation skill walks in the rest itself).
* **Online footstep correction (Eq. 6.1)**: at every landing the transform the plan was made
  with (gait <- odom, through the fused ``pose``) is compared with the current one; the error
  (dx, dy, dyaw) between where the plan says the robot is and where localization says it is, less
  what the landing foot already carries, is spread over the n remaining footsteps, step i getting
  i/n of it, so the last one gets all of it; a corrected foot that would touch its support foot is
  moved out along its own lateral axis until it clears (the thesis's lateral repair).
* **Failure with a reason**: no plan (goal in collision, on an edge, on unknown terrain,
  unreachable, search budget spent), a fall, a timeout, or no convergence after three plans.

The goal is the pose of the *stance* (the midpoint between the soles and their mean yaw) in the
map frame. It may be dynamic (a callable, Python trees only): it is re-read every tick and the
remaining footsteps are re-planned from the foot in flight when it moves (recognise-while-moving's
stance goal). Success is judged on the controller's planned stance against the goal taken into
the gait frame with the current localization.

``stand`` holds the stance for a while (or until halted); ``look_at`` points the head camera at a
point, claiming only the head, so it can run in a ``Parallel`` beside a walk.
"""

from __future__ import annotations

import collections
import math
import weakref
from typing import Any

import numpy as np

from keizoku.control.footsteps import Footstep, other, transform_footsteps
from keizoku.control.gait import GaitParams, beside
from keizoku.skills.base import (
    Category, Parameter, Phase, Skill, SkillBehaviour, Status, controller_ready, joints_below, planar_matrix,
    planar_pose, upright, wrap_angle)
from keizoku.skills.footstep_planner import (
    FootstepPlan, PlannerParams, body_box_check, evaluate_footholds, plan_footsteps, soles_overlap)
from keizoku.world_model.mapping import CollisionMap

_GAIT = GaitParams()
STEP_TIME_S = _GAIT.single_support_duration * (1 + _GAIT.double_support_ratio)  # 0.91 s
FEET_SPACING = _GAIT.feet_spacing
LEG_LIMIT_C = 95.0  # refuse to start walking with a leg joint this hot (T_max is 100 C)
CORRECTION_DEADBAND = (0.005, math.radians(0.3))  # m, rad: smaller errors are left alone
LATERAL_REPAIR_STEP, LATERAL_REPAIR_MAX = 0.01, 0.10  # m
MAX_STEP_CORRECTION = (0.03, math.radians(2.0))  # m, rad added per footstep by Eq. 6.1
LEVEL_FOR_CORRECTION_M = 0.03  # Eq. 6.1 waits while the footsteps around the one in flight change height more
MAX_PARTIAL_PLANS = 200  # receding-horizon plans per walk (each >= 0.3 m of progress)


# Stances the robot has stood on, per world model, in the map's (odometry-origin) frame: the ground
# under and around them held the robot, though its own body hid it from the laser (the start
# stance is never seen at all), so the planner may step there again (a walk back to the start).
_STOOD: "weakref.WeakKeyDictionary[Any, collections.deque]" = weakref.WeakKeyDictionary()
STOOD_MEMORY = 400


def stood_on(world: Any) -> collections.deque:
    """The remembered stances ((left, right) soles in the odometry-origin frame) of ``world``'s robot."""
    mem = _STOOD.get(world)
    if mem is None:
        mem = _STOOD[world] = collections.deque(maxlen=STOOD_MEMORY)
    return mem


def stance_of(left: Footstep, right: Footstep) -> tuple[float, float, float]:
    """(x, y, yaw) of the midpoint between two soles and their mean yaw."""
    yaw = math.atan2(math.sin(left.yaw) + math.sin(right.yaw), math.cos(left.yaw) + math.cos(right.yaw))
    return (left.x + right.x) / 2, (left.y + right.y) / 2, yaw


def _apply(T: np.ndarray, pose: tuple[float, float, float]) -> tuple[float, float, float]:
    P = T @ planar_matrix(*pose)
    return float(P[0, 3]), float(P[1, 3]), math.atan2(P[1, 0], P[0, 0])


def _planar(T: np.ndarray | None) -> np.ndarray:
    """The planar part (x, y, yaw) of a transform as a 4x4 (identity for None)."""
    if T is None:
        return np.eye(4)
    return planar_matrix(*planar_pose(np.asarray(T, dtype=float)))


def correct_footsteps(footsteps: list[Footstep], support: Footstep, applied: np.ndarray, target: np.ndarray,
                      params: PlannerParams = PlannerParams()) -> tuple[list[Footstep], list[np.ndarray]]:
    """Eq. 6.1: spread a pose correction over the remaining footsteps, with lateral repair.

    The footsteps are the plan's, uncorrected (gait frame). ``applied`` is the correction (x, y,
    yaw of a planar transform, gait frame) the support foot (the foot landing now) carries,
    ``target`` the full correction localization asks for now; with n footsteps, step i gets
    ``applied + (i / n) (target - applied)``: the last one gets the whole error (capped so no
    footstep moves more than ``MAX_STEP_CORRECTION`` against the previous one). A corrected foot
    that would touch its support foot (the previous corrected one) is moved along its own y axis,
    away from it, in 1 cm steps up to 10 cm (ch. 6 §2.3's collision repair).

    Returns:
        (corrected footsteps, the correction each carries).
    """
    n = len(footsteps)
    out: list[Footstep] = []
    carried: list[np.ndarray] = []
    prev = support
    # Each correction is small (ch. 6 §2.3 assumes so: the swing trajectory is not re-planned):
    # at most MAX_STEP_CORRECTION per step; what is left is taken up at the next landings.
    err = np.asarray(target, dtype=float) - applied
    err[2] = wrap_angle(err[2])
    if n:
        scale = min(1.0, MAX_STEP_CORRECTION[0] * n / max(math.hypot(err[0], err[1]), 1e-12),
                    MAX_STEP_CORRECTION[1] * n / max(abs(err[2]), 1e-12))
        target = applied + scale * err
    for i, f in enumerate(footsteps, start=1):
        c = applied + (i / n) * (target - applied)
        c[2] = applied[2] + (i / n) * wrap_angle(target[2] - applied[2])
        g = transform_footsteps([f], planar_matrix(*c))[0]
        if g.side != prev.side:
            away = 1.0 if g.side == "left" else -1.0  # a left foot moves to its +y, a right one to -y
            shift = 0.0
            while shift < LATERAL_REPAIR_MAX - 1e-9 and soles_overlap(
                    [prev.x, prev.y, prev.yaw], [g.x, g.y, g.yaw], params.foot_length, params.foot_width,
                    params.foot_gap)[0]:
                shift += LATERAL_REPAIR_STEP
                g = g.moved(dx=-math.sin(g.yaw) * away * LATERAL_REPAIR_STEP,
                            dy=math.cos(g.yaw) * away * LATERAL_REPAIR_STEP)
        out.append(g)
        carried.append(c)
        prev = g
    return out, carried


def _params_of(T: np.ndarray) -> np.ndarray:
    return np.array(planar_pose(T), dtype=float)


class WalkBehaviour(SkillBehaviour):
    """Plans footsteps to the goal, sends them, corrects them while walking, stops safely when halted."""

    def initialise(self) -> None:
        super().initialise()
        self._goal_gait: tuple[float, float, float] | None = None
        self._goal_sent: tuple[float, float, float] | None = None  # map frame
        self._sent_at: float | None = None
        self._deadline = math.inf
        self._landed = 0
        self._attempts = 0
        self._replans = 0
        self.corrections = 0
        self.footsteps: list[Footstep] = []
        self.last_plan: FootstepPlan | None = None
        self._planned: list[Footstep] = []  # the plan as sent, uncorrected (gait frame at plan time)
        self._carried: list[np.ndarray] = []  # correction each planned footstep carries now
        self._T_plan = np.eye(4)  # gait <- odom when planned
        self._dz_frame = 0.0  # gait z minus map z
        self._stance_seen = -1
        self._partial = False  # the plan walked now ends at a subgoal short of the goal
        self._partial_plans = 0
        self._plan_landed = 0  # landed_count when the plan walked now was adopted
        self._backoff = 0.0  # how far behind the goal (along its facing) the plan in use ends
        self._unplanned: str | None = None  # why the moved goal has no plan yet (walking the old one)

    # --- frames ----------------------------------------------------------------------------------
    def goal_map(self) -> tuple[float, float, float] | None:
        """The stance walked to (map frame): the goal, moved back by the back-off the last plan
        needed (``backoff``: the goal stance was in collision)."""
        g = self.param("goal")
        if g is None or self._backoff <= 0.0:
            return g
        x, y, yaw = (float(v) for v in g)
        return x - self._backoff * math.cos(yaw), y - self._backoff * math.sin(yaw), yaw

    def _gait_from_odom(self, snap) -> np.ndarray:
        """gait <- odometry origin (the accumulated map's frame), planar."""
        return _planar(self.context.gait_from_map(snap)) @ _planar(snap.value("odom_correction"))

    def _goal_in_gait(self, snap=None) -> tuple[float, float, float] | None:
        g = self.goal_map()
        if g is None:
            return None
        return _apply(self.context.gait_from_map(snap), tuple(g))

    def _error(self, goal: tuple[float, float, float]) -> tuple[float, float]:
        x, y, yaw = stance_of(*self.controller.standing_feet())
        return math.hypot(goal[0] - x, goal[1] - y), abs(wrap_angle(goal[2] - yaw))

    def _within(self, goal: tuple[float, float, float]) -> bool:
        d, a = self._error(goal)
        return d <= self.params["tolerance_xy"] and a <= self.params["tolerance_yaw"]

    # --- planning --------------------------------------------------------------------------------
    def planner_params(self) -> PlannerParams:
        scale = min(1.0, max(0.25, float(self.context.speed_scale)))
        fwd = min(_GAIT.max_step_forward, self.params["step_length"] * scale)
        return PlannerParams(max_forward=fwd, spacing=FEET_SPACING, foot_length=_GAIT.foot_length,
                             foot_width=_GAIT.foot_width,
                             heuristic_clearance=max(0.1, self.params["body_width"] / 2 - 0.03))

    def _plan(self, left: Footstep, right: Footstep, goal_map: tuple[float, float, float], snap,
              first: str | None = None) -> FootstepPlan:
        """Plan in the map's (odometry-origin) frame from gait-frame feet to a map-frame goal."""
        T_go = self._gait_from_odom(snap)
        T_og = np.linalg.inv(T_go)
        T_om = np.linalg.inv(_planar(snap.value("odom_correction")))
        lo, ro = transform_footsteps([left, right], T_og)
        goal_o = _apply(T_om, tuple(goal_map))
        amap: Any = snap.value("map") if self.params["use_map"] else None
        hm = getattr(amap, "heightmap", None)
        height = origin = None
        res = 0.02
        planes: tuple = ()
        collides = None
        if hm is not None:
            height, origin, res = hm.height, hm.origin, hm.resolution
            planes = snap.value("planes") or getattr(amap, "planes", ())
            pad = 2.0
            lo_xy = np.minimum([lo.x, lo.y], goal_o[:2]) - pad
            hi_xy = np.maximum([lo.x, lo.y], goal_o[:2]) + pad
            z0 = min(left.z, right.z)
            size = (self.params["body_depth"], self.params["body_width"], self.params["body_height"])
            cmap = self._collision_map(amap, lo, ro, (lo_xy[0], lo_xy[1], z0 - 1.0), (hi_xy[0], hi_xy[1], z0 + 3.0),
                                       size)
            collides = body_box_check(cmap, size, self.params["body_forward"], self.params["foot_band"])
        plan = plan_footsteps(lo, ro, goal_o, height, origin, res, planes, collides, self.planner_params(),
                              first=first, stood=tuple(stood_on(self.context.world)),
                              partial=bool(self.params["receding_horizon"]), backoff=float(self.params["backoff"]))
        plan.footsteps = transform_footsteps(plan.footsteps, T_go)
        self.last_plan = plan
        if plan.ok:
            if plan.backed_off and plan.backed_off != self._backoff:
                self.log.info("%s: the goal stance is blocked (collision or uneven ground): walking to %.2f m "
                              "behind it",
                              self.name, plan.backed_off)
            self._backoff = plan.backed_off
        self._T_plan = T_go
        # Map heights -> the controller's: the planner matched the ground under the feet.
        self._dz_frame = min(left.z, right.z) - plan.start_z if math.isfinite(plan.start_z) else 0.0
        self.log.debug("%s: plan %s in %.3f s (%d expansions, %s)%s", self.name, "ok" if plan.ok else "failed",
                       plan.seconds, plan.expanded, "map" if hm is not None else "no map",
                       f"; partial, to {plan.subgoal} ({plan.partial_reason})" if plan.partial else "")
        return plan

    def _collision_map(self, amap, lo: Footstep, ro: Footstep, low, high, size) -> CollisionMap:
        """The map's occupied cells in the planning region as a python-fcl octree, without the
        points inside the robot's body box (inflated 5 cm) where it stands now and where it stood
        before (``stood_on``): nothing else was there, so they are its own returns that the self
        filter missed (a swinging leg between the poses its scan was placed with); left in, the
        first step, or a walk back to the start, would collide with the robot's own ghost.
        """
        pts = np.asarray(amap.points(), dtype=float)
        counts = np.asarray(amap.counts())
        keep = np.all((pts >= low) & (pts <= high), axis=1)
        pts, counts = pts[keep], counts[keep]
        own = np.zeros(len(pts), bool)
        stances = [(lo, ro)] + [st for st in stood_on(self.context.world)
                                if np.all((st[0].x, st[0].y) >= np.asarray(low[:2]) - 1.0)
                                and np.all((st[0].x, st[0].y) <= np.asarray(high[:2]) + 1.0)]
        for a, b in stances:
            x, y, yaw = stance_of(a, b)
            c, s = math.cos(yaw), math.sin(yaw)
            d = pts[:, :2] - (x, y)
            u = c * d[:, 0] + s * d[:, 1] - self.params["body_forward"]
            v = -s * d[:, 0] + c * d[:, 1]
            z0 = min(a.z, b.z)
            own |= ((np.abs(u) <= size[0] / 2 + 0.05) & (np.abs(v) <= size[1] / 2 + 0.05)
                    & (pts[:, 2] >= z0 + 0.05) & (pts[:, 2] <= z0 + size[2] + 0.05))
        return CollisionMap(pts[~own], counts[~own], resolution=0.05,
                            min_count=int(self.params["collision_min_count"]))

    def _adopt(self, steps: list[Footstep], goal_map, goal_gait, partial: bool = False) -> None:
        if partial:
            self._partial_plans += 1
        self._partial = partial
        self._plan_landed = self.controller.landed_count
        self._planned = list(steps)
        self._carried = [np.zeros(3) for _ in steps]
        self._goal_sent = tuple(goal_map)
        self._goal_gait = goal_gait

    def _send(self, goal_gait: tuple[float, float, float], snap) -> Status:
        left, right = self.controller.standing_feet()
        plan = self._plan(left, right, self.param("goal"), snap)
        if not plan.ok:
            if self._attempts:
                d, a = self._error(goal_gait)
                return self.fail(f"{plan.reason} (re-planning {d:.2f} m and {math.degrees(a):.1f} deg "
                                 f"from the goal after {self._attempts} plan{'s' if self._attempts > 1 else ''})")
            return self.fail(plan.reason)
        if not plan.footsteps:
            self.feedback_message = "already at the goal"
            return Status.SUCCESS
        if plan.partial and self._partial_plans >= MAX_PARTIAL_PLANS:
            return self.fail(f"{plan.partial_reason} (still {self._error(goal_gait)[0]:.2f} m "
                             f"away after {self._partial_plans} partial plans)")
        steps = plan.footsteps
        self.controller.walk(steps)
        self.footsteps = steps
        self._adopt(steps, self.goal_map(), goal_gait, plan.partial)
        if not plan.partial:  # a partial plan is progress by construction: not a retry
            self._attempts += 1
        self._sent_at = self.now
        self._landed = -1
        timeout = self.params["timeout"]
        if timeout <= 0:
            timeout = 5.0 + 1.5 * STEP_TIME_S * (len(steps) + 2)
        self._deadline = self.now + timeout
        self.feedback_message = (f"walking {len(steps)} footsteps to ({goal_gait[0]:.2f}, {goal_gait[1]:.2f}, "
                                 f"{goal_gait[2]:.2f}) (planned in {plan.seconds:.2f} s"
                                 + (", partial: toward it over known ground)" if plan.partial else ")"))
        self.log.debug("%s: %s", self.name, self.feedback_message)
        return Status.RUNNING

    def _replan_in_flight(self, goal_gait: tuple[float, float, float], snap, horizon: bool = False) -> Status:
        """Replace the footsteps after the one in flight with a plan to the new goal (``horizon``:
        to the same goal on the grown map, the walked plan being partial: when no plan is found
        the walk goes on with the old one, which is still good)."""
        remaining = self.controller.remaining_footsteps()
        if not remaining:
            return Status.RUNNING
        landing = remaining[0]
        # Plan from the landing foot and a virtual partner beside it: the stance foot's next step
        # then goes a full step past the landing foot, not half a step.
        partner = beside(landing, FEET_SPACING)
        feet = {landing.side: landing, partner.side: partner}
        plan = self._plan(feet["left"], feet["right"], self.param("goal"), snap, first=other(landing.side))
        if not plan.ok:
            if horizon:
                self._plan_landed = self.controller.landed_count  # try again a few steps on
                self.feedback_message = f"receding horizon: keeping the partial plan ({plan.reason})"
                return Status.RUNNING
            # No plan to the moved goal from here: walk on with the plan to the previous one (it was
            # planned on the map then and is still walkable) and try the new goal again at the next
            # step, or from standing at the end. Failing at once stopped 2 of 10 door_carry_valve
            # trials mid-approach on a stance beside furniture the next recognition moved (seeds 1, 9).
            if plan.reason != self._unplanned:
                self.log.info("%s: goal moved, no plan to it yet (%s): walking on toward the previous goal",
                              self.name, plan.reason)
            self._unplanned = plan.reason
            self.feedback_message = f"goal moved, no plan to it yet: {plan.reason}"
            if self.params["correct"]:
                self._correct(snap)  # the walked plan still gets its localization correction
            return Status.RUNNING
        self._unplanned = None
        steps = plan.footsteps or [beside(landing, FEET_SPACING)]
        applied = self.controller.replace_footsteps(steps)  # False: applied at the next single support
        self.footsteps = [landing] + steps
        self._adopt([landing] + steps, self.goal_map(), goal_gait, plan.partial)
        self._replans += 1
        self._deadline = max(self._deadline, self.now + 5.0 + 1.5 * STEP_TIME_S * (len(steps) + 2))
        why = "receding horizon" if horizon else "goal moved"
        self.feedback_message = (f"{why}: replanned {len(steps)} footsteps{' (partial)' if plan.partial else ''}"
                                 f"{'' if applied else ' (pending)'}")
        return Status.RUNNING

    def _correct(self, snap) -> None:
        """Eq. 6.1 at a landing: spread the localization error over the remaining footsteps."""
        remaining = self.controller.remaining_footsteps()
        k = len(self._planned) - len(remaining)  # index of the foot in flight in the plan
        if len(remaining) < 2 or k < 0 or k >= len(self._planned):
            return
        # Not across a height change: footholds onto and off a step are placed against its edge,
        # and moving them by the localization's correction (which jumps as the view changes on
        # the step) put a foot near the edge and the robot fell stepping down (step_valve seed 0).
        # The correction waits until the plan is level again; receding-horizon plans are short.
        around = [self._planned[k - 1]] if k >= 1 else []
        zs = [f.z for f in around + remaining[:3]]
        if max(zs) - min(zs) > LEVEL_FOR_CORRECTION_M:
            return
        # Full correction: the plan's footsteps taken with today's gait <- odom instead of the
        # one they were planned with (localization moved the map under the gait frame).
        D = _params_of(self._gait_from_odom(snap) @ np.linalg.inv(self._T_plan))
        applied = self._carried[k]
        err = D - applied
        err[2] = wrap_angle(err[2])
        if math.hypot(err[0], err[1]) < CORRECTION_DEADBAND[0] and abs(err[2]) < CORRECTION_DEADBAND[1]:
            return
        corrected, carried = correct_footsteps(self._planned[k + 1:], remaining[0], applied.copy(), D,
                                               self.planner_params())
        off = self._resnap(corrected, snap)
        self.controller.replace_footsteps(corrected)
        self._carried[k + 1:] = carried
        self.footsteps = [remaining[0]] + corrected
        self.corrections += 1
        self.feedback_message = (f"corrected {len(corrected)} footsteps by up to ({D[0]:+.3f}, {D[1]:+.3f} m, "
                                 f"{math.degrees(D[2]):+.1f} deg) (Eq. 6.1)"
                                 + (f"; {off} corrected footholds off their surface keep the planned height"
                                    if off else ""))
        self.log.debug("%s: %s", self.name, self.feedback_message)

    def _resnap(self, footsteps: list[Footstep], snap) -> int:
        """Give corrected footsteps the height of the surface they now land on (in place).

        The corrected landing is taken to the map with today's localization and checked as the
        planner checks a foothold (on one plane or flat patch: then its plane's height, ch. 6
        §2.2). One that no longer is keeps its planned height. Returns how many did not.
        """
        amap = snap.value("map") if self.params["use_map"] else None
        hm = getattr(amap, "heightmap", None)
        if hm is None or not footsteps:
            return 0
        T_og = np.linalg.inv(self._gait_from_odom(snap))
        in_map = transform_footsteps(footsteps, T_og)
        planes = snap.value("planes") or getattr(amap, "planes", ())
        ok, z = evaluate_footholds(np.array([[f.x, f.y, f.yaw] for f in in_map]), hm.height, hm.origin,
                                   hm.resolution, planes, self.planner_params())
        off = 0
        for i, f in enumerate(footsteps):
            if ok[i] and abs(z[i] + self._dz_frame - f.z) < 0.05:  # a few cm: the same surface
                footsteps[i] = Footstep(f.side, f.x, f.y, f.yaw, float(z[i]) + self._dz_frame)
            else:
                off += 1
        return off

    def _remember_stance(self, snap) -> None:
        """Remember the feet now (both down) in the map's frame (see ``stood_on``)."""
        left, right = self.controller.standing_feet()
        mem = stood_on(self.context.world)
        lo, ro = transform_footsteps([left, right], np.linalg.inv(self._gait_from_odom(snap)))
        if mem and math.hypot(mem[-1][0].x - lo.x, mem[-1][0].y - lo.y) < 0.02 \
                and math.hypot(mem[-1][1].x - ro.x, mem[-1][1].y - ro.y) < 0.02:
            return
        mem.append((lo, ro))

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> Status | None:
        snap = self.context.snapshot()
        self._remember_stance(snap)
        self._stance_seen = self.controller.landed_count
        goal = self._goal_in_gait(snap)
        if goal is None:
            self.feedback_message = "waiting for a goal"
            return Status.RUNNING
        if self._within(goal):
            self.feedback_message = "already at the goal"
            return Status.SUCCESS
        return self._send(goal, snap)

    def step(self) -> Status:
        c = self.controller
        if c.fallen:
            return self.fail(f"fell: {c.fall_reason}")
        if self.now > self._deadline:
            return self.fail(f"timed out after {self.now - self._sent_at:.1f} s with "
                             f"{len(c.remaining_footsteps())} footsteps left")
        snap = self.context.snapshot()
        if c.support == "both" and c.landed_count != self._stance_seen:
            self._stance_seen = c.landed_count
            self._remember_stance(snap)
        goal = self._goal_in_gait(snap)
        if goal is None:
            self.feedback_message = "waiting for a goal"
            return Status.RUNNING
        if self._goal_gait is None:
            if self._within(goal):
                return Status.SUCCESS
            return self._send(goal, snap)
        gm, sent = self.goal_map(), self._goal_sent
        moved = (math.hypot(gm[0] - sent[0], gm[1] - sent[1]) > 0.02
                 or abs(wrap_angle(gm[2] - sent[2])) > math.radians(2.0))
        if c.walking:
            # Acted on once per step, in single support (the foot in flight is known then; the
            # gait applies a late replacement at the next one): a moved goal is re-planned, the
            # localization error is spread over the remaining footsteps (Eq. 6.1).
            if c.support != "both" and c.landed_count != self._landed:
                self._landed = c.landed_count
                if moved:
                    return self._replan_in_flight(goal, snap)
                if (self._partial and c.landed_count - self._plan_landed >= self.params["horizon_steps"]
                        and len(c.remaining_footsteps()) > 1):
                    return self._replan_in_flight(goal, snap, horizon=True)
                if self.params["correct"]:
                    self._correct(snap)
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
        return self._send(goal, snap)

    def halt(self) -> None:
        if self.controller.walking:
            self.controller.stop()  # finishes the step in flight, brings the feet together

    def at_rest(self) -> bool:
        return self.controller.at_rest()

    def making_progress(self) -> bool:
        return self.phase is Phase.ACTIVE and self.controller.walking


class WalkSkill(Skill):
    """Walk to a goal pose: footsteps planned on the accumulated map, corrected from localization."""

    name = "walk"
    description = ("walk to a stance pose in the map frame: footsteps planned on the accumulated map "
                   "(flat floor when there is none), corrected online from localization (Eq. 6.1)")
    category = Category.LOCOMOTION
    resources = frozenset({"legs", "base"})
    reads = ("control", "pose", "joint_temperature", "map", "planes", "odom_correction")
    velocity_model = "walk"
    parameters = (
        Parameter("goal", "pose2d", doc="stance goal [x, y, yaw] in the map frame", dynamic=True),
        Parameter("tolerance_xy", "float", 0.05, "success radius of the stance [m]"),
        Parameter("tolerance_yaw", "float", 0.05, "success yaw error [rad]"),
        Parameter("step_length", "float", 0.2, "forward step length [m] (at most the gait's 0.25 m)"),
        Parameter("timeout", "float", 0.0, "fail after this many seconds (0: from the footstep count)"),
        Parameter("use_map", "bool", True, "plan on the accumulated map when there is one"),
        Parameter("correct", "bool", True, "correct the remaining footsteps from localization (Eq. 6.1)"),
        Parameter("body_depth", "float", 0.40, "body box depth for the collision check [m]"),
        Parameter("body_width", "float", 0.62, "body box width [m]"),
        Parameter("body_height", "float", 1.75, "body box height above the soles [m]"),
        Parameter("body_forward", "float", 0.0, "body box centre ahead of the stance midpoint [m] "
                  "(more when carrying)"),
        Parameter("receding_horizon", "bool", True, "walk toward a goal on unknown terrain or beyond the map's "
                  "window through partial plans over known ground, re-planned as the map grows"),
        Parameter("backoff", "float", 0.25, "a goal stance in collision with the map is moved back along its "
                  "facing up to this far, to the nearest free stance (0: fail) [m]"),
        Parameter("horizon_steps", "int", 4, "footsteps of a partial plan walked before re-planning"),
        Parameter("foot_band", "float", 0.22, "band above the soles left out of the collision check [m] "
                  "(steps are stepped on, §4.6.2; above the 0.16 m highest step and its 5 cm octree cells)"),
        Parameter("collision_min_count", "int", 2, "map voxels seen fewer times are left out of the collision "
                  "check (stray single returns: door_carry_valve seed 7's place stance was 'in collision' "
                  "with a few count-1 voxels in free space, 0.25 m behind it too)"),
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
