"""Gait generator: PlaCo's LIPM walk pattern generator driven by footstep lists.

PlaCo (Rhoban) plans the CoM with a linear-inverted-pendulum QP that keeps the ZMP inside the
support polygons (the preview-control idea of Kajita, solved as one QP over the horizon), builds
cubic swing-foot trajectories and interpolates foot and trunk yaw. We take it as it is: a
feasibility check here walked a primitive-shape JAXON with it, and it walks this robot open loop
(``keizoku bench walk``). What PlaCo does not do, and this module adds:

* arbitrary footstep lists (not only its repetitive planner), with ``z`` for steps, and replacing
  the remaining footsteps while walking (for online footstep correction, thesis Eq. 6.1);
* a walk-at-velocity mode (footsteps generated a few steps ahead from a velocity command);
* a CoM height that follows the support feet's height (PlaCo's is constant in the world), so the
  robot can climb a step without crouching into its knee limit;
* the target base velocity and waist height that localization uses as its control input;
* touchdown adaptation: the swing foot stops descending where its F/T sensor feels the floor, or
  keeps searching a little lower when the floor is not there at the planned time (see
  ``_adapt_heights``), and that measured height is carried into the support phase, the CoM height
  and the foot's next lift-off. The footholds a map gives are never better than a few cm.

Everything here is on the controller's clock and in the gait frame (see ``footsteps``).
"""

from __future__ import annotations

import collections
import functools
import math
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import placo

from keizoku.control.footsteps import Footstep, other, validate_sequence

_SIDE = {"left": placo.HumanoidRobot_Side.left, "right": placo.HumanoidRobot_Side.right}


@dataclass
class GaitParams:
    """Walking parameters for a JAXON-class biped (slow, long steps, about 0.25 m/s)."""

    single_support_duration: float = 0.7  # s
    single_support_timesteps: int = 10
    double_support_ratio: float = 0.3  # of the single support duration
    startend_double_support_ratio: float = 2.0
    halt_end_double_support_ratio: float = 0.7  # the final double support after an operator's halt
    planned_timesteps: int = 60
    com_height: float = 1.02  # m above the support soles
    step_height: float = 0.06  # m, swing foot clearance
    foot_rise_ratio: float = 0.2
    trunk_pitch: float = 0.0
    foot_length: float = 0.25
    foot_width: float = 0.14
    feet_spacing: float = 0.20
    zmp_margin: float = 0.03
    max_step_forward: float = 0.25
    max_step_backward: float = 0.15
    max_step_side: float = 0.10
    max_step_turn: float = 0.30
    # Touchdown adaptation (``GaitGenerator._adapt_heights``).
    adapt_landing: bool = True
    touchdown_force: float = 100.0  # N: the swing foot's sole force that means it reached the floor
    touchdown_press: float = 0.005  # m: how far past the felt contact the foot target still descends
    touchdown_search_speed: float = 0.15  # m/s: descent below the planned height while not in contact
    max_height_adaptation: float = 0.04  # m: a foot's height from its plan, either way

    def placo(self) -> placo.HumanoidParameters:
        p = placo.HumanoidParameters()
        p.single_support_duration = self.single_support_duration
        p.single_support_timesteps = self.single_support_timesteps
        p.double_support_ratio = self.double_support_ratio
        p.startend_double_support_ratio = self.startend_double_support_ratio
        p.planned_timesteps = self.planned_timesteps
        p.walk_com_height = self.com_height
        p.walk_foot_height = self.step_height
        p.walk_trunk_pitch = self.trunk_pitch
        p.walk_foot_rise_ratio = self.foot_rise_ratio
        p.foot_length = self.foot_length
        p.foot_width = self.foot_width
        p.feet_spacing = self.feet_spacing
        p.zmp_margin = self.zmp_margin
        p.walk_max_dx_forward = self.max_step_forward
        p.walk_max_dx_backward = self.max_step_backward
        p.walk_max_dy = self.max_step_side
        p.walk_max_dtheta = self.max_step_turn
        return p


@dataclass(frozen=True)
class GaitTargets:
    """What the gait wants at one instant (gait frame)."""

    T_left: np.ndarray  # 4x4 sole pose
    T_right: np.ndarray
    com: np.ndarray  # (3,)
    _com_velocity: object  # (3,) array, or a function giving it (``com_velocity``)
    trunk_rotation: np.ndarray  # 3x3
    support: str  # "left" | "right" | "both"
    walking: bool

    @property
    def com_velocity(self) -> np.ndarray:
        """(3,) planned CoM velocity, evaluated when first read (a PlaCo evaluation costs ~10 us a
        tick, and the controller's tick does not read it)."""
        v = self._com_velocity
        if callable(v):
            v = np.array(v())
            object.__setattr__(self, "_com_velocity", v)
        return v


class GaitGenerator:
    """Footstep lists in, foot/CoM/trunk targets out, on the controller's clock."""

    def __init__(self, robot: placo.HumanoidRobot, params: GaitParams | None = None):
        self.robot = robot
        self.params = params or GaitParams()
        self.hp = self.params.placo()
        self.wpg = placo.WalkPatternGenerator(robot, self.hp)
        self.omega = math.sqrt(9.81 / self.params.com_height)
        self.trajectory = None
        self.t = 0.0
        self._velocity_cmd: tuple[float, float, float] | None = None
        self._pending: list[Footstep] | None = None
        self._halting = False  # a halt() waiting for the next single support
        self._halted = False  # the current plan ends with a halt
        self._swing_start: dict[str, tuple[float, np.ndarray]] = {}
        self._part_cache: tuple | None = None  # (trajectory, part t_start, _Part, t asked)
        self._key_cache: tuple | None = None  # (trajectory, t, support key) of the last step
        self._com_plan: tuple | None = None  # (trajectory, t, planned CoM) of the last targets()
        self._stand_feet = (Footstep.from_matrix("left", robot.get_T_world_left()),
                            Footstep.from_matrix("right", robot.get_T_world_right()))
        self.planned: list[Footstep] = []  # not yet landed, the one in flight first
        self.landed: list[Footstep] = []  # planned poses of the footsteps that landed
        # Measured-minus-planned sole heights from touchdown adaptation (per foot, carried while
        # it stands), and the stabiliser's foot force difference correction (set every step()).
        self.height_offset = {"left": 0.0, "right": 0.0}
        self.height_correction = {"left": 0.0, "right": 0.0}
        self.folded = False  # this step() moved height_correction into height_offset (a lift-off)
        # (side, t, height offset) of the newest landings, for diagnosis (bounded: runs are long)
        self.touchdowns: collections.deque[tuple[str, float, float]] = collections.deque(maxlen=256)
        self._touchdown: _Touchdown | None = None  # the swing in progress or just ended

    # --- commands ------------------------------------------------------------------------------
    @property
    def walking(self) -> bool:
        return self.trajectory is not None and self.t < self.trajectory.t_end

    def standing_feet(self) -> tuple[Footstep, Footstep]:
        """Current (or final) feet when standing; the planned landing poses when walking."""
        if self.trajectory is None:
            return self._stand_feet
        tt = min(self.t, self.trajectory.t_end)
        return (Footstep.from_matrix("left", self.trajectory.get_T_world_left(tt)).moved(dz=self.height_offset["left"]),
                Footstep.from_matrix("right", self.trajectory.get_T_world_right(tt)).moved(dz=self.height_offset["right"]))

    def walk(self, footsteps: Sequence[Footstep]) -> None:
        """Walk a footstep list. While walking, the remaining footsteps are replaced."""
        footsteps = list(footsteps)
        if not footsteps:
            raise ValueError("empty footstep list")
        self._velocity_cmd = None
        if self.walking:
            self.replace_remaining(footsteps)
        else:
            self._start(footsteps)

    def walk_velocity(self, vx: float, vy: float, wz: float) -> None:
        """Walk at a body velocity [m/s, m/s, rad/s] until ``stop()``; re-planned each step."""
        p = self.params
        step_t = p.single_support_duration * (1 + p.double_support_ratio)
        dx = float(np.clip(vx * step_t, -p.max_step_backward, p.max_step_forward))
        dy = float(np.clip(vy * step_t, -p.max_step_side, p.max_step_side))
        dth = float(np.clip(wz * step_t, -p.max_step_turn, p.max_step_turn))
        self._velocity_cmd = (dx, dy, dth)
        if not self.walking:
            self._start(self._velocity_footsteps())
        elif self._can_replan():
            self._replace_after_landing(self._velocity_footsteps())

    def stop(self) -> None:
        """Finish the step in progress, bring the other foot beside it, and stand."""
        self._velocity_cmd = None
        if self._halting or self._halted:
            return  # a halt is in effect: it already stops sooner
        if self.walking:
            self._replace_after_landing([])  # waits for the next single support if needed

    def halt(self) -> None:
        """Stop as soon as the foot in flight has landed and stand on the feet where they are.

        An operator's stop: the step in progress is finished (the robot never freezes mid-swing)
        but no step is added to bring the feet together, and the final double support (the CoM
        moving to the middle of the feet) is ``halt_end_double_support_ratio`` single supports
        instead of the walk's ``startend_double_support_ratio``. Rest comes within about one step.
        """
        self._velocity_cmd = None
        if self.walking:
            self._halting = True
            self._replace_after_landing([])

    def replace_remaining(self, footsteps: Sequence[Footstep]) -> bool:
        """Replace the footsteps after the one in flight. Returns False if it must wait."""
        return self._replace_after_landing(list(footsteps))

    # --- per tick ------------------------------------------------------------------------------
    def step(self, dt: float, foot_force: dict | None = None,
             correction: tuple[float, float] | None = None) -> GaitTargets:
        """Advance the clock by ``dt``; note landings; return the targets.

        Args:
            foot_force: side -> measured vertical sole force [N] (touchdown adaptation; None: off).
            correction: (left, right) sole height corrections [m] from the stabiliser's foot force
                difference control, added to the feet's targets. At each lift-off they are folded
                into the feet's height offsets, and at the walk's end into the standing feet
                (``folded`` is set: the caller zeroes its own).
        """
        self.folded = False
        if correction is not None:
            self.height_correction = {"left": float(correction[0]), "right": float(correction[1])}
        if self.trajectory is not None:
            kc = self._key_cache
            # The key at the old t is the one the last tick found after advancing (same trajectory).
            before = kc[2] if kc is not None and kc[0] is self.trajectory and kc[1] == self.t else \
                self._support_key(self.t)
            self.t += dt
            t_after = min(self.t, self.trajectory.t_end)
            after = self._support_key(t_after)
            self._key_cache = (self.trajectory, t_after, after)
            if before[0] != "both" and after != before and self.planned:
                self.landed.append(self.planned.pop(0))  # the swing foot came down
            if self._velocity_cmd is not None and self._can_replan() and before != after:
                self._replace_after_landing(self._velocity_footsteps())
            elif self._pending is not None:
                self._replace_after_landing(self._pending)
            if before[0] == "both" and after[0] != "both":
                # Lift-off: the double support's force-difference correction becomes part of each
                # foot's height (the stance foot really stands there; the swing foot's blends out).
                for side in ("left", "right"):
                    self.height_offset[side] += self.height_correction[side]
                    self.height_correction[side] = 0.0
                self.folded = True
            if foot_force is not None and self.params.adapt_landing:
                self._adapt_heights(dt, foot_force)
            if self.t >= self.trajectory.t_end:
                self._finish()
                self.folded = True  # the feet stand where touchdown and the correction put them
        return self.targets()

    def _adapt_heights(self, dt: float, foot_force: dict) -> None:
        """Touchdown adaptation of the swing foot (cf. the landing control of hrpsys-base's stabiliser).

        * Early contact: in the swing's descent, the first tick the sole reads more than
          ``touchdown_force`` the foot's target stops descending ``touchdown_press`` below where
          it is (``targets``); that height, minus the planned one, becomes the foot's
          ``height_offset`` for the support phase (the CoM height follows it) and the next
          lift-off (from where the foot stands). Without this the leg keeps extending to the
          planned height and lifts the body off the other foot: a 1.5 cm early contact tilted
          the pelvis 15 deg in about a second. The press is the preload a nominal landing has
          (on true footholds contact is felt 1-2 mm above the plan while the servos lag): holding
          the foot exactly at first contact left the soles unloaded and the 10 m walk ended
          1-5 cm further from its plan (seeds 0-2).
        * Late contact: if the sole has not touched when the swing ends, the foot keeps descending
          at ``touchdown_search_speed`` during the double support, up to ``max_height_adaptation``.
          The support timing does not wait for it: the LIPM CoM plan cannot be paused without a
          re-plan (PlaCo re-plans only in single support, 15-55 ms), and at 0.15 m/s 3 cm is
          found in 0.2 s, the double support's length; the stabiliser meanwhile keeps the ZMP on
          the loaded foot, whose measured CoP it sees.
        """
        p = self.params
        tt = min(self.t, self.trajectory.t_end)
        part = self._part(tt)
        lim = p.max_height_adaptation
        td = self._touchdown
        if not part.both:
            side = other(part.support)
            if td is None or td.side != side or abs(td.t_support - part.support_t_start) > 1e-6:
                # A new swing: its lift-off height offset blends out as it rises (``targets``).
                td = self._touchdown = _Touchdown(side, part.support_t_start, self.height_offset[side])
                self.height_offset[side] = 0.0
            td.t_end = part.t_end
            if td.latched:
                self.height_offset[side] = min(lim, max(-lim, td.z_touch - float(part.landing(side)[2])))
                return
            pos, s, down = self._swing(tt, side)
            if s >= down and foot_force[side] > p.touchdown_force:
                td.latched, td.z_touch = True, max(float(pos[2]) - p.touchdown_press, float(part.landing(side)[2]))
                self.height_offset[side] = min(lim, max(-lim, td.z_touch - float(part.landing(side)[2])))
                self.touchdowns.append((side, tt, self.height_offset[side]))
            return
        if td is None or td.latched or td.t_end is None or abs(part.t_start - td.t_end) > 1e-6:
            return  # not the double support right after a swing, or that swing has landed
        side = td.side
        if foot_force[side] > p.touchdown_force:
            td.latched = True
            self.touchdowns.append((side, tt, self.height_offset[side]))
        else:
            self.height_offset[side] = max(-lim, self.height_offset[side] - p.touchdown_search_speed * dt)

    def targets(self) -> GaitTargets:
        dz = {s: self.height_offset[s] + self.height_correction[s] for s in ("left", "right")}
        if self.trajectory is None:
            left, right = self._stand_feet
            com = np.array([(left.x + right.x) / 2, (left.y + right.y) / 2,
                            (left.z + right.z + dz["left"] + dz["right"]) / 2 + self.params.com_height])
            yaw = _mean_yaw(left.yaw, right.yaw)
            TL, TR = left.matrix, right.matrix
            TL[2, 3] += dz["left"]
            TR[2, 3] += dz["right"]
            return GaitTargets(TL, TR, com, np.zeros(3),
                               _rot_z(yaw) @ _rot_y(self.params.trunk_pitch), "both", False)
        tr = self.trajectory
        tt = min(self.t, tr.t_end)
        part = self._part(tt)
        p_com = tr.get_p_world_CoM(tt)
        self._com_plan = (tr, tt, p_com)  # for zmp_reference() at the same instant
        com = np.array(p_com)
        # The CoM height follows the support feet's heights as measured by touchdown (and the
        # force-difference correction), blended over the part as the planned heights are.
        a = _smooth((tt - part.t_start) / max(part.t_end - part.t_start, 1e-6))
        dz_from, dz_to = part.height_of(dz, part.side_from), part.height_of(dz, part.side_to)
        com[2] = self._support_height(tt) + self.params.com_height + dz_from + (dz_to - dz_from) * a
        both = part.both
        support = part.support
        feet = {"left": np.array(tr.get_T_world_left(tt)), "right": np.array(tr.get_T_world_right(tt))}
        for side in ("left", "right"):
            feet[side][2, 3] += dz[side]
        if not both:
            flying = other(support)
            pos, s, down = self._swing(tt, flying)
            td = self._touchdown
            if td is not None and td.side == flying and abs(td.t_support - part.support_t_start) < 1e-6:
                if td.latched:
                    pos[2] = max(pos[2], td.z_touch)  # no lower than just past where it felt the floor
                elif s < down:
                    pos[2] += td.offset0 * (1.0 - _smooth(s / down))  # from where it stood
            pos[2] += self.height_correction[flying]
            feet[flying][:3, 3] = pos
        return GaitTargets(feet["left"], feet["right"], com, functools.partial(tr.get_v_world_CoM, tt),
                           np.array(tr.get_R_world_trunk(tt)), support, True)

    def _swing_position(self, t: float, side: str) -> np.ndarray:
        """The planned swing-foot position (3,) at ``t`` (see ``_swing``)."""
        return self._swing(t, side)[0]

    def _swing(self, t: float, side: str) -> tuple[np.ndarray, float, float]:
        """(planned swing-foot position, swing phase s in [0, 1], phase where the descent starts).

        Swing-foot position: rise, travel, descend, clearing ``step_height`` above the higher end.

        PlaCo's swing cubic peaks at an absolute height (``walk_foot_height`` above z = 0) and moves
        the foot forward while it rises: fine on flat floor, but onto or off a step the toe would
        hit the edge. Here the foot lifts mostly before it travels and lands straight down. The
        lift-off pose and time are recorded when the swing begins, so a replan mid-swing (new
        landing) continues from where the foot is.
        """
        tr = self.trajectory
        part = self._part(t)
        t_support = part.support_t_start
        rec = self._swing_start.get(side)
        if rec is None or abs(rec[0] - t_support) > 1e-6:
            prev = tr.get_support(t_support - 1e-4)
            if prev.is_both() or str(prev.side()) == side:
                start = np.array(prev.footstep_frame(_SIDE[side]))[:3, 3]
            else:  # unknown history: start from the commanded foot now
                start = np.array(tr.get_T_world_left(t) if side == "left" else tr.get_T_world_right(t))[:3, 3]
            rec = self._swing_start[side] = (t_support, start)
        t0, start = rec
        t1 = part.t_end
        # Python floats: numpy scalar arithmetic costs more than the numbers (same operations)
        (sx, sy, sz), (ex, ey, ez) = start.tolist(), part.landing(side).tolist()
        s = (t - t0) / max(t1 - t0, 1e-6)
        dz = ez - sz
        # Phases (fractions of the swing): (rise end, travel start, travel end, descent start).
        if dz > 0.02:  # up: clear the edge before moving over it
            rise, a, b, down = 0.4, 0.3, 0.85, 0.8
        elif dz < -0.02:  # down: clear the edge, then drop straight onto the lower floor
            rise, a, b, down = 0.3, 0.15, 0.65, 0.65
        else:
            rise, a, b, down = 0.4, 0.1, 0.9, 0.6
        h = _smooth((s - a) / (b - a))
        apex = max(sz, ez) + self.params.step_height
        if s < rise:
            z = sz + (apex - sz) * _smooth(s / rise)
        elif s < down:
            z = apex
        else:
            z = apex + (ez - apex) * _smooth((s - down) / (1.0 - down))
        return np.array([sx + h * (ex - sx), sy + h * (ey - sy), z]), s, down

    def zmp_reference(self) -> np.ndarray:
        """(2,) the planned ZMP now (the LIPM's: CoM minus CoM acceleration / omega^2)."""
        if self.trajectory is None:
            left, right = self._stand_feet
            return np.array([(left.x + right.x) / 2, (left.y + right.y) / 2])
        tr = self.trajectory
        tt = min(self.t, tr.t_end)
        # PlaCo's get_p_world_ZMP(tt, omega) is CoM - (1 / omega^2) * CoM acceleration (x, y), with
        # the CoM evaluated again; the same arithmetic here reuses the CoM targets() just read.
        c = self._com_plan
        p = (c[2] if c is not None and c[0] is tr and c[1] == tt else tr.get_p_world_CoM(tt)).tolist()
        a = tr.get_a_world_CoM(tt).tolist()
        k = 1 / self.omega ** 2
        return np.array([p[0] - k * a[0], p[1] - k * a[1]])

    def remaining_footsteps(self) -> list[Footstep]:
        """Footsteps not yet landed, the one in flight first."""
        return list(self.planned)

    # --- internals -----------------------------------------------------------------------------
    def _support_key(self, t: float) -> tuple[str, float]:
        return self._part(t).key

    def _part(self, t: float) -> "_Part":
        """What stays constant over the trajectory part containing ``t`` (memoised per part).

        One PlaCo call per look-up (the part's start time identifies it); the support, the next
        support's footstep frames and the heights are read once per part instead of every tick.
        """
        tr = self.trajectory
        c = self._part_cache
        if c is not None and c[0] is tr and c[3] == t:  # asked again at the same instant
            return c[2]
        t0 = tr.get_part_t_start(t)
        part = c[2] if c is not None and c[0] is tr and c[1] == t0 else _Part(self, tr, t, t0)
        self._part_cache = (tr, t0, part, t)
        return part

    def _can_replan(self) -> bool:
        return self.trajectory is not None and self.wpg.can_replan_supports(self.trajectory, self.t)

    def _placo_footstep(self, f: Footstep) -> placo.Footstep:
        fs = placo.Footstep(self.hp.foot_width, self.hp.foot_length)
        fs.side = _SIDE[f.side]
        fs.frame = f.matrix
        return fs

    def _supports(self, sequence: list[Footstep], t_start: float, start: bool):
        seq = placo.Footsteps()
        for f in sequence:
            seq.append(self._placo_footstep(f))
        return placo.FootstepsPlanner.make_supports(seq, t_start, start, self.hp.has_double_support(), True)

    def _start(self, footsteps: list[Footstep]) -> None:
        left, right = self._stand_feet
        first = footsteps[0].side
        current = [left, right] if first == "left" else [right, left]
        validate_sequence(current[1:] + footsteps)
        supports = self._supports(current + footsteps, self.t, True)
        com = np.array([(left.x + right.x) / 2, (left.y + right.y) / 2, self.params.com_height])
        self.trajectory = self.wpg.plan(supports, com, self.t)
        self.planned = list(footsteps)
        self._pending = None

    def _in_flight(self) -> tuple[Footstep, Footstep]:
        """(stance foot, landing pose of the swing foot) during a single support."""
        tr = self.trajectory
        current, nxt = tr.get_support(self.t), tr.get_next_support(self.t, 1)
        stance_side = str(current.side())
        stance = Footstep.from_matrix(stance_side, np.array(current.footstep_frame(_SIDE[stance_side])))
        landing_side = other(stance_side)
        landing = Footstep.from_matrix(landing_side, np.array(nxt.footstep_frame(_SIDE[landing_side])))
        return stance, landing

    def _replace_after_landing(self, footsteps: list[Footstep]) -> bool:
        if self.trajectory is None:
            if footsteps:
                self._start(footsteps)
            return True
        if not self._can_replan():
            self._pending = footsteps  # retried each tick until the next single support
            return False
        tr = self.trajectory
        current = tr.get_support(self.t)
        stance, landing = self._in_flight()
        if footsteps and footsteps[0].side == landing.side:
            footsteps = footsteps[1:]  # that foot is already in flight to its landing
        halting = self._halting and not footsteps
        if not footsteps and not halting:  # stop: the stance foot comes down beside the landing foot
            footsteps = [beside(landing, self.params.feet_spacing)]
        validate_sequence([stance, landing] + footsteps)
        if halting:  # a shorter final double support for this plan only
            self.hp.startend_double_support_ratio = self.params.halt_end_double_support_ratio
        try:
            if halting:
                # PlaCo makes [stance, landing] into one final double support only; the step in
                # flight must stay: its single support, then the final double support on both.
                ss = self._supports([stance, landing, beside(landing, self.params.feet_spacing)],
                                    current.t_start, False)[0]
                supports = placo.Supports()
                supports.append(ss)
                supports.append(self._supports([stance, landing], current.t_start, False)[0])
            else:
                supports = self._supports([stance, landing] + footsteps, current.t_start, False)
            first = supports[0]
            elapsed = self.t - max(tr.t_start, current.t_start)
            first.elapsed_ratio = current.elapsed_ratio + elapsed / (self.hp.single_support_duration
                                                                     * current.time_ratio)
            first.time_ratio = current.time_ratio
            supports[0] = first
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.trajectory = self.wpg.replan(supports, tr, self.t)
        finally:
            self.hp.startend_double_support_ratio = self.params.startend_double_support_ratio
        self.planned = [landing] + footsteps
        self._pending = None
        self._halted = halting
        self._halting = False
        return True

    def _velocity_footsteps(self, n: int = 4) -> list[Footstep]:
        """The next ``n`` footsteps of the velocity command, after the foot in flight."""
        dx, dy, dth = self._velocity_cmd
        if self.trajectory is not None and self._can_replan():
            stance, landing = self._in_flight()
            feet = {stance.side: stance, landing.side: landing}
            side = stance.side
        else:
            left, right = self.standing_feet()
            feet = {"left": left, "right": right}
            side = "left" if (dy > 1e-4 or (abs(dy) <= 1e-4 and dth >= 0)) else "right"
        steps = []
        for _ in range(n):
            ref = feet[other(side)]
            yaw = ref.yaw + dth
            c, s = math.cos(yaw), math.sin(yaw)
            ly = dy + self.params.feet_spacing * (1 if side == "left" else -1)
            step = Footstep(side, ref.x + c * dx - s * ly, ref.y + s * dx + c * ly, yaw, ref.z)
            steps.append(step)
            feet[side] = step
            side = other(side)
        return steps

    def _support_height(self, t: float) -> float:
        """Sole height the CoM height is measured from.

        Single support: the stance foot's, lowered during a step down by ``DESCENT`` of the drop so
        the swing leg can reach the lower floor; double support: blended from there to the new
        stance foot (the mean of both feet at the start and end of a walk). Stepping up keeps the
        body low until the raised foot bears weight.
        """
        part = self._part(t)
        a = (t - part.t_start) / max(part.t_end - part.t_start, 1e-6)
        return part.z_from + (part.z_to - part.z_from) * _smooth(a)

    DESCENT = 0.5

    def _finish(self) -> None:
        tr = self.trajectory
        self._stand_feet = (Footstep.from_matrix("left", np.array(tr.get_T_world_left(tr.t_end))),
                            Footstep.from_matrix("right", np.array(tr.get_T_world_right(tr.t_end))))
        if self.planned:
            self.landed.extend(self.planned)
        self.trajectory = None
        self.planned = []
        self._velocity_cmd = None
        self._pending = None
        self._halting = False
        self._halted = False
        # Standing: the feet are where touchdown and the force difference correction put them.
        self._stand_feet = tuple(f.moved(dz=self.height_offset[f.side] + self.height_correction[f.side])
                                 for f in self._stand_feet)
        self.height_offset = {"left": 0.0, "right": 0.0}
        self.height_correction = {"left": 0.0, "right": 0.0}
        self._touchdown = None


@dataclass
class _Touchdown:
    """One swing's touchdown adaptation state (``GaitGenerator._adapt_heights``)."""

    side: str
    t_support: float  # start of its single support (identifies the swing across re-plans)
    offset0: float  # the foot's height offset at lift-off
    latched: bool = False
    z_touch: float = 0.0  # gait-frame sole height target once contact was felt (it goes no lower)
    t_end: float | None = None  # end of its single support


class _Part:
    """Constants of one trajectory part (a single or double support phase) for the per-tick targets.

    The support height the CoM is measured from is ``z_from + (z_to - z_from) * smooth(a)`` over
    the part's phase ``a`` (see :meth:`GaitGenerator._support_height`).
    """

    def __init__(self, gait: GaitGenerator, tr, t: float, t0: float):
        sup = tr.get_support(t)
        self.t_start, self.t_end = t0, tr.get_part_t_end(t)
        self.both = bool(sup.is_both())
        self.support = "both" if self.both else str(sup.side())
        self.key = (self.support, round(float(t0), 6))
        self.support_t_start = float(sup.t_start)
        self._tr, self._t = tr, t
        self._landing: dict[str, np.ndarray] = {}
        # Which feet's height offsets the CoM height follows, from the part's start to its end
        # (a side, or "both" for their mean), as z_from/z_to follow the planned heights.
        self.side_from = self.side_to = self.support
        if not self.both:
            # Single support: the stance foot's height, lowered during a step down.
            nxt = tr.get_next_support(t, 1)
            z_st, z_land = _support_heights(sup, nxt)
            self.z_from, self.z_to = z_st, z_st - gait.DESCENT * max(0.0, z_st - z_land)
            return
        zl = float(np.array(sup.footstep_frame(_SIDE["left"]))[2, 3])
        zr = float(np.array(sup.footstep_frame(_SIDE["right"]))[2, 3])
        self.z_from = self.z_to = (zl + zr) / 2
        if sup.start:
            return
        # The previous support, found through get_support(): PlaCo 0.10.2's get_prev_support()
        # assigns through a reference into the trajectory's parts and corrupts the trajectory
        # (the double support it is called from becomes a copy of the single support before it).
        prev = tr.get_support(t0 - 1e-4)
        if prev.is_both():
            return
        z_st, z_land = _support_heights(prev, sup)
        self.z_from = z_st - gait.DESCENT * max(0.0, z_st - z_land)
        self.z_to = (zl + zr) / 2 if sup.end else (zl if str(prev.side()) == "right" else zr)
        self.side_from = str(prev.side())
        self.side_to = "both" if sup.end else other(self.side_from)

    @staticmethod
    def height_of(dz: dict, side: str) -> float:
        """``dz[side]``, or the feet's mean for "both"."""
        return (dz["left"] + dz["right"]) / 2 if side == "both" else dz[side]

    def landing(self, side: str) -> np.ndarray:
        """Where ``side``'s foot lands at the end of this part (the next support's frame), (3,)."""
        p = self._landing.get(side)
        if p is None:
            p = self._landing[side] = np.array(self._tr.get_next_support(self._t, 1).footstep_frame(_SIDE[side]))[:3, 3]
        return p


def _support_heights(sup, nxt) -> tuple[float, float]:
    """(stance sole height of single support ``sup``, landing height of the swing foot in ``nxt``)."""
    side = str(sup.side())
    z_st = float(np.array(sup.footstep_frame(sup.side()))[2, 3])
    z_land = float(np.array(nxt.footstep_frame(_SIDE[other(side)]))[2, 3])
    return z_st, z_land


def beside(foot: Footstep, spacing: float) -> Footstep:
    """The other foot's standing pose beside ``foot``."""
    off = spacing * (1 if foot.side == "right" else -1)
    return Footstep(other(foot.side), foot.x - math.sin(foot.yaw) * off, foot.y + math.cos(foot.yaw) * off,
                    foot.yaw, foot.z)


def _mean_yaw(a: float, b: float) -> float:
    return math.atan2(math.sin(a) + math.sin(b), math.cos(a) + math.cos(b))


def _smooth(a: float) -> float:
    a = min(max(a, 0.0), 1.0)
    return a * a * (3 - 2 * a)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_y(pitch: float) -> np.ndarray:
    c, s = math.cos(pitch), math.sin(pitch)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
