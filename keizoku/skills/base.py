"""The skill plugin interface: ``Skill``, its parameters, conditions, resources and behaviour.

A *skill* is a class registered under the entry-point group ``keizoku.skills`` (the built-ins register
the same way as a third-party package, see ``pyproject.toml``) or found on ``KEIZOKU_SKILL_PATH``.
It declares, as class attributes:

* ``name`` - the name trees use (``skill: walk``);
* ``category`` - what kind of work it does (:class:`Category`); locomotion and manipulation skills
  count as *making progress* for the stop-time figure;
* ``resources`` - the body parts it claims (a subset of :data:`RESOURCES`); two skills whose claims
  overlap may not run in the branches of one ``Parallel`` (checked when a tree is loaded);
* ``reads`` - the world-model keys it reads (:data:`keizoku.world_model.store.KEYS`);
* ``parameters`` - :class:`Parameter` specs (name, type, default, doc), validated at tree load;
* ``preconditions`` / ``hold_conditions`` - :data:`Condition` callables on a world-model
  ``Snapshot`` returning ``(ok, reason)``: a failing precondition refuses to start, a failing
  hold-condition stops the running skill, each with the reason (SkiROS2's idea);
* ``velocity_model`` - locomotion skills only: the name of the localization motion model their
  motion follows (:data:`VELOCITY_MODELS`), so a mode switch changes the filter's model without
  resetting it;
* ``behaviour`` - the :class:`SkillBehaviour` subclass that ``make_behaviour`` instantiates.

A :class:`SkillBehaviour` is an ordinary py_trees behaviour with the skill lifecycle built in: on
its first tick it checks the preconditions and claims its resources through the
:class:`ResourceArbiter` (waiting, not failing, while a halted skill still holds them), then
calls the subclass's ``start()``; every later tick checks the hold-conditions and calls
``step()``. When it is halted (``terminate(INVALID)``, or a failure) it calls ``halt()`` and keeps
its resources until ``at_rest()`` says the body has come to rest: a walk finishes its current
step instead of freezing mid-swing (BT.CPP's users ask for exactly this, BehaviorTree.CPP #1117),
and the next skill that claims the legs waits for it. The runner keeps ticking the controller
after the tree has ended until every halted skill is at rest.

Skills see the robot only through a :class:`SkillContext`: the controller's skill API
(:class:`ControllerHandle`), the world model, the clock (sim time) and a logger. Never the
backend, never ground truth; this module must not import ``keizoku.sim``.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np
import py_trees

from keizoku.control.footsteps import Footstep
from keizoku.world_model.store import KEYS, Snapshot, WorldModel

Status = py_trees.common.Status

##############################################################################
# Enums and policies (one place)
##############################################################################

RESOURCES: frozenset[str] = frozenset({"legs", "arms", "left_arm", "right_arm", "head", "base"})
"""Body parts a skill may claim. ``arms`` is both ``left_arm`` and ``right_arm``."""

_EXPAND = {"arms": frozenset({"left_arm", "right_arm"})}

VELOCITY_MODELS: frozenset[str] = frozenset({"walk", "drive", "skate"})
"""Localization motion models (``keizoku.world_model`` localization): gait target velocity,
Ackermann from steering and pedal, and v(t) = v_d e^(-t/tau) per skate push."""


class Category(str, enum.Enum):
    """What a skill does; decides whether it counts as progress for the stop-time figure."""

    LOCOMOTION = "locomotion"
    MANIPULATION = "manipulation"
    PERCEPTION = "perception"
    POSTURE = "posture"
    OTHER = "other"


PROGRESS_CATEGORIES = frozenset({Category.LOCOMOTION, Category.MANIPULATION})


class Grant(enum.Enum):
    """The arbiter's answer to a resource claim."""

    GRANTED = "granted"
    SETTLING = "settling"  # a halted skill still holds it until the body is at rest: wait
    HELD = "held"  # a running skill holds it: a conflict


class Phase(enum.Enum):
    """Where a :class:`SkillBehaviour` is in its lifecycle."""

    IDLE = "idle"  # not ticked since the last terminate
    PENDING = "pending"  # preconditions passed, waiting for resources
    ACTIVE = "active"  # started: the robot is doing it


def expand_resources(resources: Iterable[str]) -> frozenset[str]:
    """The claimable units behind ``resources`` (``arms`` -> ``left_arm``, ``right_arm``)."""
    out: set[str] = set()
    for r in resources:
        out |= _EXPAND.get(r, {r})
    return frozenset(out)


##############################################################################
# Parameters
##############################################################################

PARAM_TYPES: dict[str, str] = {
    "float": "a number",
    "int": "an integer",
    "bool": "true or false",
    "str": "a string",
    "pose2d": "[x, y, yaw] (m, m, rad)",
    "point3d": "[x, y, z] (m)",
}


class _Required:
    def __repr__(self) -> str:
        return "required"


REQUIRED: Any = _Required()
"""Default of a parameter that has none: a tree must set it."""


class ParameterError(ValueError):
    """A bad skill parameter; ``str()`` is one line naming the parameter and the expected type."""

    def __init__(self, parameter: str, message: str):
        super().__init__(message)
        self.parameter = parameter


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _vector(value: Any, keys: tuple[str, ...]) -> tuple[float, ...] | None:
    if isinstance(value, Mapping):
        if set(value) != set(keys):
            return None
        value = [value[k] for k in keys]
    if isinstance(value, (list, tuple, np.ndarray)) and len(value) == len(keys) and all(_is_number(v) for v in value):
        out = tuple(float(v) for v in value)
        return out if all(math.isfinite(v) for v in out) else None
    return None


@dataclass(frozen=True)
class Parameter:
    """One skill parameter.

    Args:
        name: the key trees use.
        type: one of :data:`PARAM_TYPES`.
        default: the value when a tree leaves it out (:data:`REQUIRED`: it must be set).
        doc: one line for ``keizoku skills``.
        choices: allowed values (``str`` parameters).
        dynamic: the value may also be a zero-argument callable returning a value of the type (or
            None: not known yet), which the skill re-reads while it runs. Python trees only (the
            recognise-while-moving stance goal is one).
    """

    name: str
    type: str
    default: Any = REQUIRED
    doc: str = ""
    choices: tuple[str, ...] = ()
    dynamic: bool = False

    def __post_init__(self) -> None:
        if self.type not in PARAM_TYPES:
            raise ValueError(f"parameter {self.name!r}: unknown type {self.type!r}; known: {', '.join(PARAM_TYPES)}")
        if self.default is not REQUIRED and self.default is not None:
            self.validate(self.default)

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    def expected(self) -> str:
        text = f"{self.type} ({PARAM_TYPES[self.type]})"
        if self.choices:
            text = f"one of {', '.join(self.choices)}"
        return text

    def validate(self, value: Any) -> Any:
        """The value, normalised (tuples of floats for vectors); raises :class:`ParameterError`."""
        if self.dynamic and callable(value):
            return value
        t = self.type
        ok: Any = None
        if t == "float" and _is_number(value) and math.isfinite(float(value)):
            ok = float(value)
        elif t == "int" and isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            ok = int(value)
        elif t == "bool" and isinstance(value, bool):
            ok = value
        elif t == "str" and isinstance(value, str) and (not self.choices or value in self.choices):
            ok = value
        elif t == "pose2d":
            ok = _vector(value, ("x", "y", "yaw"))
        elif t == "point3d":
            ok = _vector(value, ("x", "y", "z"))
        if ok is None:
            raise ParameterError(self.name, f"parameter {self.name!r} expects {self.expected()}, got {value!r}")
        return ok


##############################################################################
# Conditions on the world model
##############################################################################

Condition = Callable[[Snapshot], "tuple[bool, str]"]
"""A pre- or hold-condition: ``check(snapshot) -> (ok, reason)``; the reason says why not."""


def control_summary(snapshot: Snapshot) -> Any:
    """The runner's ``control`` entry (state, fall reason, support, ...) or None."""
    return snapshot.value("control")


def controller_ready(snapshot: Snapshot) -> tuple[bool, str]:
    """The controller is standing or walking (not starting, not fallen)."""
    c = control_summary(snapshot)
    if c is None:
        return False, "no controller state in the world model yet"
    if c.state == "fallen":
        return False, f"the robot has fallen ({c.fall_reason})"
    if c.state not in ("standing", "walking"):
        return False, f"the controller is {c.state}, not ready"
    return True, ""


def upright(snapshot: Snapshot) -> tuple[bool, str]:
    """The robot has not fallen."""
    c = control_summary(snapshot)
    if c is not None and c.state == "fallen":
        return False, f"the robot fell: {c.fall_reason}"
    return True, ""


def joint_temperatures(value: Any) -> tuple[tuple[str, ...] | None, np.ndarray] | None:
    """(joint names or None, temperatures [deg C]) from a ``joint_temperature`` entry, or None.

    Reads ``keizoku.world_model.types.ThermalState`` (``names``, ``temperature``) and, duck-typed,
    any object or mapping with a temperature array under ``temperature``, ``temperature_c``,
    ``T_c`` or ``T`` (names under ``names`` or ``joint_names``), or a bare array.
    """
    if value is None:
        return None
    names = None
    arr = None
    if isinstance(value, np.ndarray):
        arr = value
    else:
        get = value.get if isinstance(value, Mapping) else (lambda k, d=None: getattr(value, k, d))
        for key in ("temperature", "temperature_c", "T_c", "T"):
            v = get(key, None)
            if v is not None and not callable(v):
                arr = v
                break
        n = get("names", None)
        if n is None:
            n = get("joint_names", None)
        names = tuple(n) if n is not None else None
    if arr is None:
        return None
    arr = np.asarray(arr, dtype=float).ravel()
    return names, arr


def joints_below(limit_c: float, joints: Sequence[str] | str | None = None) -> Condition:
    """A condition: every (selected) joint's estimated temperature is below ``limit_c``.

    Args:
        limit_c: the limit [deg C].
        joints: a name part (``"knee"``) or several (``("hip", "knee", "ankle")``): the joints whose
            names contain one of them; None: all joints.
    """
    parts = (joints,) if isinstance(joints, str) else (tuple(joints) if joints is not None else None)

    def check(snapshot: Snapshot) -> tuple[bool, str]:
        got = joint_temperatures(snapshot.value("joint_temperature"))
        if got is None:
            return True, ""
        names, T = got
        idx = range(len(T))
        if parts is not None and names is not None:
            idx = [i for i, n in enumerate(names) if any(p in n for p in parts)]
        if not idx:
            return True, ""
        i = max(idx, key=lambda k: T[k])
        if T[i] >= limit_c:
            label = names[i] if names is not None else f"joint {i}"
            return False, f"{label} is at {T[i]:.1f} C, at or above the {limit_c:.0f} C limit"
        return True, ""
    check.__name__ = f"joints_below_{limit_c:g}C"
    return check


def planar_pose(value: Any) -> tuple[float, float, float] | None:
    """(x, y, yaw) of a pose-like world-model value, or None if it is not one.

    Accepts a 4x4 array, an (x, y, yaw) triple, an (x, y, z, roll, pitch, yaw) 6-vector, or an
    object/mapping carrying one of those (or a method returning one) under ``matrix``, ``T``,
    ``mean`` or ``pose``: ``keizoku.world_model.types.PoseEstimate`` and ``Target`` are such.
    """
    if value is None:
        return None
    if not isinstance(value, (np.ndarray, list, tuple)):
        get = value.get if isinstance(value, Mapping) else (lambda k, d=None: getattr(value, k, d))
        for key in ("matrix", "T", "mean", "pose"):
            v = get(key, None)
            if callable(v):
                v = v()
            got = planar_pose(v) if v is not None else None
            if got is not None:
                return got
        return None
    a = np.asarray(value, dtype=float)
    if a.shape == (4, 4):
        return float(a[0, 3]), float(a[1, 3]), math.atan2(a[1, 0], a[0, 0])
    if a.shape == (3,):
        return float(a[0]), float(a[1]), float(a[2])
    if a.shape == (6,):
        return float(a[0]), float(a[1]), float(a[5])
    return None


def planar_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


##############################################################################
# What skills see: the context
##############################################################################


class Clock(Protocol):
    """Sim time (the backend's clock) as skills see it."""

    @property
    def now(self) -> float: ...


class ControllerHandle:
    """The whole-body controller's skill API, and nothing more (no backend behind it).

    Commands go straight to ``keizoku.control.wbc.WholeBodyController``; in real-time mode, where
    the tree ticks on a worker thread, each call takes the runner's control lock so it never
    interleaves with a controller tick.

    Args:
        controller: the ``WholeBodyController``.
        lock: a context manager held around each call (None: no locking, stepped mode).
    """

    def __init__(self, controller: Any, lock: Any = None):
        self._c = controller
        self._lock = lock if lock is not None else contextlib.nullcontext()
        self.dt: float = controller.dt

    # --- commands ------------------------------------------------------------------------------
    def walk(self, footsteps: Sequence[Footstep]) -> None:
        with self._lock:
            self._c.walk(footsteps)

    def walk_velocity(self, vx: float, vy: float, wz: float) -> None:
        with self._lock:
            self._c.walk_velocity(vx, vy, wz)

    def replace_footsteps(self, footsteps: Sequence[Footstep]) -> bool:
        with self._lock:
            return self._c.replace_footsteps(footsteps)

    def stop(self) -> None:
        with self._lock:
            self._c.stop()

    def halt(self) -> None:
        """Finish the step in flight and stand on the feet where they are (operator stop)."""
        with self._lock:
            self._c.halt()

    def move_hand(self, side: str, T_target: np.ndarray, duration: float, frame: str = "gait") -> None:
        with self._lock:
            self._c.move_hand(side, T_target, duration, frame)

    def move_hand_path(self, side: str, waypoints: Sequence[np.ndarray], durations: Sequence[float],
                       frame: str = "gait") -> None:
        with self._lock:
            self._c.move_hand_path(side, waypoints, durations, frame)

    def release_hand_target(self, side: str) -> None:
        with self._lock:
            self._c.release_hand_target(side)

    def set_hand_impedance(self, side: str, enabled: bool) -> None:
        with self._lock:
            self._c.set_hand_impedance(side, enabled)

    def grasp(self, side: str) -> None:
        with self._lock:
            self._c.grasp(side)

    def release(self, side: str) -> None:
        with self._lock:
            self._c.release(side)

    def look_at(self, point: np.ndarray | None) -> None:
        with self._lock:
            self._c.look_at(point)

    def go_to_posture(self, name: str) -> None:
        with self._lock:
            self._c.go_to_posture(name)

    def lean(self, waist_pitch: float) -> None:
        """Waist-pitch posture target [rad] (0: upright): a forward lean for a reach over a table."""
        with self._lock:
            self._c.lean(waist_pitch)

    def set_elbow_hint(self, side: str, point: np.ndarray | None, weight: float = 0.3) -> None:
        """Pull the elbow softly toward a gait-frame point (None: remove): arm shape for a reach."""
        with self._lock:
            self._c.set_elbow_hint(side, point, weight)

    def set_torque_limits(self, tau_max: np.ndarray | None) -> None:
        with self._lock:
            self._c.set_torque_limits(tau_max)

    # --- state ---------------------------------------------------------------------------------
    @property
    def status(self) -> Any:
        """The last ``ControlStatus`` (None before the first tick)."""
        return self._c.status

    @property
    def state(self) -> str:
        """``starting`` | ``standing`` | ``walking`` | ``fallen``."""
        return self._c.state.value

    @property
    def fallen(self) -> bool:
        return self._c.state.value == "fallen"

    @property
    def fall_reason(self) -> str | None:
        return self._c.fall_reason

    @property
    def walking(self) -> bool:
        return bool(self._c.gait.walking)

    @property
    def support(self) -> str:
        s = self._c.status
        return "both" if s is None else s.support

    def standing_feet(self) -> tuple[Footstep, Footstep]:
        """(left, right) sole poses in the gait frame (planned poses while walking)."""
        with self._lock:
            return self._c.gait.standing_feet()

    def remaining_footsteps(self) -> list[Footstep]:
        """Footsteps not yet landed, the one in flight first."""
        return list(self._c.gait.remaining_footsteps())

    @property
    def landed_count(self) -> int:
        return len(self._c.gait.landed)

    def base_pose(self) -> np.ndarray:
        """The commanded base_link pose in the gait frame (4x4): the controller's odometry."""
        s = self._c.status
        return np.eye(4) if s is None else np.array(s.target_base_pose)

    def palm_pose(self, side: str, frame: str = "base") -> np.ndarray:
        """The commanded palm pose (4x4) in ``frame`` ("base" or "gait")."""
        with self._lock:
            T = np.array(self._c.robot.get_T_world_frame(f"{side}_palm"))
            if frame == "base":
                T = np.linalg.inv(np.array(self._c.robot.get_T_world_fbase())) @ T
        return T

    def hand_state(self, side: str) -> str:
        """The hand's own report: "open", "closed" (closed on nothing: a missed grasp) or "holding"."""
        with self._lock:
            return self._c.hand_state(side)

    def wrist_wrench(self, side: str) -> np.ndarray:
        """The environment's wrench on the hand (6,: N, N m), gait-frame axes, hand weight removed."""
        with self._lock:
            return np.array(self._c.wrist_wrench(side))

    def hand_done(self, side: str) -> bool:
        """The hand's last motion has reached its end time."""
        return bool(self._c.hands.done(side, self._c.io.time))

    def measured_palm_pose(self, side: str) -> np.ndarray:
        """The palm pose (4x4, gait frame) from the measured joints (encoders), anchored at the soles:
        where the hand really is, e.g. how far a held rim has turned (``palm_pose`` is the command)."""
        with self._lock:
            return np.array(self._c.measured_palm_pose(side))

    def at_rest(self) -> bool:
        """Not walking and standing (or fallen: nothing more will move)."""
        return not self.walking and self.state in ("standing", "fallen")


class ResourceArbiter:
    """Who holds which body part, including halted skills that are still coming to rest.

    ``acquire`` grants a claim, asks to wait (``SETTLING``: a halted skill keeps its resources until
    its ``at_rest`` callable is true) or reports a conflict (``HELD``). ``poll()`` (the runner calls it
    every control tick) releases settled claims.
    """

    def __init__(self) -> None:
        self._owner: dict[str, Any] = {}
        self._settling: dict[Any, tuple[frozenset[str], Callable[[], bool]]] = {}

    def acquire(self, owner: Any, resources: Iterable[str]) -> tuple[Grant, str]:
        units = expand_resources(resources)
        for unit in sorted(units):
            holder = self._owner.get(unit)
            if holder is None or holder is owner and owner not in self._settling:
                continue
            who = getattr(holder, "name", str(holder))
            if holder in self._settling:
                return Grant.SETTLING, f"waiting for {who} to bring the {unit} to rest"
            return Grant.HELD, f"{unit} held by {who}"
        for unit in units:
            self._owner[unit] = owner
        return Grant.GRANTED, ""

    def release(self, owner: Any) -> None:
        self._settling.pop(owner, None)
        for unit in [u for u, o in self._owner.items() if o is owner]:
            del self._owner[unit]

    def release_when(self, owner: Any, at_rest: Callable[[], bool]) -> None:
        """Keep ``owner``'s claims until ``at_rest()``; release at once if it already is."""
        if at_rest():
            self.release(owner)
            return
        units = frozenset(u for u, o in self._owner.items() if o is owner)
        if units:
            self._settling[owner] = (units, at_rest)

    def poll(self) -> None:
        if not self._settling:
            return
        for owner, (_, at_rest) in list(self._settling.items()):
            if at_rest():
                self.release(owner)

    @property
    def settling(self) -> tuple[Any, ...]:
        """Halted owners whose body parts are still coming to rest."""
        return tuple(self._settling)

    def holder(self, resource: str) -> Any:
        return self._owner.get(resource)


@dataclass
class SkillContext:
    """Everything a skill may use.

    Attributes:
        controller: the controller's skill API.
        world: the world model (read snapshots; write targets/plans where a skill owns them).
        clock: sim time.
        resources: the resource arbiter.
        logger: a standard ``logging`` logger (``keizoku.skills``).
        speed_scale: in (0, 1]; a thermal guard with the ``slow`` policy lowers it and locomotion
            skills scale their step length by it when they plan.
    """

    controller: ControllerHandle
    world: WorldModel
    clock: Clock
    resources: ResourceArbiter = field(default_factory=ResourceArbiter)
    logger: logging.Logger = field(default_factory=lambda: logging.getLogger("keizoku.skills"))
    speed_scale: float = 1.0

    @property
    def now(self) -> float:
        return self.clock.now

    def snapshot(self) -> Snapshot:
        return self.world.snapshot()

    def gait_from_map(self, snapshot: Snapshot | None = None) -> np.ndarray:
        """The planar transform gait <- map (4x4), through the controller's ``target_base_pose``.

        ``T_gait_map = T_gait_base @ inv(T_map_base)`` with ``T_gait_base`` the controller's
        commanded base pose and ``T_map_base`` the fused ``pose`` from the world model. Until
        localization writes ``pose`` there is no ``T_map_base`` but the odometry itself: the map
        frame *is* the gait frame at start and this is the identity (odometry only: the
        controller's planned poses, with whatever drift the real robot has against them).
        """
        snap = snapshot if snapshot is not None else self.world.snapshot()
        est = planar_pose(snap.value("pose"))
        if est is None:
            return np.eye(4)
        T_gb = self.controller.base_pose()
        g = planar_pose(T_gb)
        return planar_matrix(*g) @ np.linalg.inv(planar_matrix(*est))


##############################################################################
# The behaviour and the skill
##############################################################################


class SkillBehaviour(py_trees.behaviour.Behaviour):
    """A py_trees behaviour running one skill, with its conditions, resources and safe halt.

    Subclasses implement ``start()`` (first tick after the preconditions passed and the resources
    were granted; may return a status), ``step()`` (every later tick) and, if the skill moves the
    body, ``halt()`` (ask the controller to stop safely) and ``at_rest()``; ``making_progress()``
    feeds the stop-time figure.

    Args:
        name: the node name.
        skill: the skill this behaviour runs.
        context: what the skill may use.
        params: validated parameters (``Skill.validate``).
        preconditions: extra preconditions for this node (after the skill's own).
        hold_conditions: extra hold-conditions for this node.
    """

    is_task = True  # timed per node in the summary's per-task durations

    def __init__(self, name: str, skill: "Skill", context: SkillContext, params: Mapping[str, Any],
                 preconditions: Sequence[Condition] = (), hold_conditions: Sequence[Condition] = ()):
        super().__init__(name=name)
        self.skill = skill
        self.context = context
        self.params = dict(params)
        self.preconditions = tuple(skill.preconditions) + tuple(preconditions)
        self.hold_conditions = tuple(skill.hold_conditions) + tuple(hold_conditions)
        self.resources = frozenset(skill.resources)
        self.phase = Phase.IDLE
        self.reason = ""
        self.started_at: float | None = None
        self.log = logging.getLogger(f"keizoku.skills.{skill.name}")

    # --- hooks for subclasses ------------------------------------------------------------------
    def start(self) -> Status | None:
        """Begin (send the first goals to the controller). RUNNING if None is returned."""
        return None

    def step(self) -> Status:
        """One tick of the running skill."""
        return Status.RUNNING

    def halt(self) -> None:
        """Ask the controller to stop this skill's motion safely (may take several ticks)."""

    def at_rest(self) -> bool:
        """True once the motion ``halt`` asked to stop has stopped."""
        return True

    def making_progress(self) -> bool:
        """True while the skill moves the task forward (stop time counts when nothing does)."""
        return self.phase is Phase.ACTIVE and self.skill.category in PROGRESS_CATEGORIES

    # --- helpers -------------------------------------------------------------------------------
    def fail(self, reason: str) -> Status:
        self.reason = reason
        self.feedback_message = reason
        return Status.FAILURE

    def param(self, key: str) -> Any:
        """A parameter's current value (dynamic parameters are called)."""
        v = self.params[key]
        return v() if callable(v) else v

    @property
    def controller(self) -> ControllerHandle:
        return self.context.controller

    @property
    def now(self) -> float:
        return self.context.clock.now

    # --- py_trees lifecycle --------------------------------------------------------------------
    def initialise(self) -> None:
        self.phase = Phase.IDLE
        self.reason = ""
        self.feedback_message = ""
        self.started_at = None

    def update(self) -> Status:
        snapshot = self.context.world.snapshot()
        if self.phase is Phase.IDLE:
            for check in self.preconditions:
                ok, why = check(snapshot)
                if not ok:
                    self.log.info("%s refused: %s", self.name, why)
                    return self.fail(f"precondition failed: {why}")
            self.phase = Phase.PENDING
        if self.phase is Phase.PENDING:
            grant, why = self.context.resources.acquire(self, self.resources)
            if grant is Grant.SETTLING:
                self.feedback_message = why
                return Status.RUNNING
            if grant is Grant.HELD:
                return self.fail(why)
            self.phase = Phase.ACTIVE
            self.started_at = self.now
            self.feedback_message = ""
            status = self.start()
            return Status.RUNNING if status is None else status
        for check in self.hold_conditions:
            ok, why = check(snapshot)
            if not ok:
                self.log.info("%s stopped: %s", self.name, why)
                return self.fail(f"hold-condition failed: {why}")
        return self.step()

    def terminate(self, new_status: Status) -> None:
        arbiter = self.context.resources
        if self.phase is Phase.ACTIVE:
            if new_status is not Status.SUCCESS:
                if new_status is Status.INVALID and not self.reason:
                    self.reason = "halted"
                self.halt()
                arbiter.release_when(self, self.at_rest)
            else:
                arbiter.release_when(self, self.at_rest)
        else:
            arbiter.release(self)
        self.phase = Phase.IDLE


class Skill:
    """A skill plugin: a declaration (class attributes) and a behaviour factory.

    Subclass it, set the class attributes and ``behaviour``; register the class under the
    entry-point group ``keizoku.skills`` (or put its module on ``KEIZOKU_SKILL_PATH``).
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    category: ClassVar[Category] = Category.OTHER
    resources: ClassVar[frozenset[str]] = frozenset()
    reads: ClassVar[tuple[str, ...]] = ()
    parameters: ClassVar[tuple[Parameter, ...]] = ()
    preconditions: ClassVar[tuple[Condition, ...]] = ()
    hold_conditions: ClassVar[tuple[Condition, ...]] = ()
    velocity_model: ClassVar[str | None] = None
    behaviour: ClassVar[type[SkillBehaviour]] = SkillBehaviour

    RESERVED: ClassVar[frozenset[str]] = frozenset({"name", "context", "preconditions", "hold_conditions"})

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if not cls.name:
            return  # an abstract intermediate class
        where = f"skill {cls.name!r} ({cls.__module__}.{cls.__qualname__})"
        cls.resources = frozenset(cls.resources)
        bad = cls.resources - RESOURCES
        if bad:
            raise TypeError(f"{where}: unknown resources {sorted(bad)}; known: {', '.join(sorted(RESOURCES))}")
        bad_keys = [k for k in cls.reads if k not in KEYS]
        if bad_keys:
            raise TypeError(f"{where}: reads unknown world-model keys {bad_keys}; known: {', '.join(KEYS)}")
        cls.category = Category(cls.category)
        if cls.category is Category.LOCOMOTION and cls.velocity_model not in VELOCITY_MODELS:
            raise TypeError(f"{where}: a locomotion skill needs a velocity_model, one of {sorted(VELOCITY_MODELS)}")
        names = [p.name for p in cls.parameters]
        if len(set(names)) != len(names) or cls.RESERVED & set(names):
            raise TypeError(f"{where}: parameter names must be unique and not one of {sorted(cls.RESERVED)}")

    def parameter(self, name: str) -> Parameter | None:
        return next((p for p in self.parameters if p.name == name), None)

    def validate(self, params: Mapping[str, Any]) -> dict[str, Any]:
        """Parameters with defaults filled in; raises :class:`ParameterError` on the first bad one."""
        known = {p.name: p for p in self.parameters}
        for key in params:
            if key not in known:
                raise ParameterError(key, f"unknown parameter {key!r} for skill {self.name}; known: "
                                          f"{', '.join(known) or 'none'}")
        out: dict[str, Any] = {}
        for p in self.parameters:
            if p.name in params:
                out[p.name] = p.validate(params[p.name])
            elif p.required:
                raise ParameterError(p.name, f"parameter {p.name!r} of skill {self.name} is required "
                                             f"({p.expected()})")
            else:
                out[p.name] = p.default
        return out

    def make_behaviour(self, name: str | None = None, context: SkillContext | None = None,
                       preconditions: Sequence[Condition] = (), hold_conditions: Sequence[Condition] = (),
                       **params: Any) -> py_trees.behaviour.Behaviour:
        """A fresh behaviour running this skill with ``params`` (validated here).

        Args:
            name: the node name (default: the skill's name).
            context: what the behaviour may use (required to tick it).
            preconditions: extra per-node preconditions.
            hold_conditions: extra per-node hold-conditions.
            **params: the skill's parameters.
        """
        values = self.validate(params)
        return self.behaviour(name=name or self.name, skill=self, context=context, params=values,
                              preconditions=preconditions, hold_conditions=hold_conditions)

    def describe(self) -> str:
        """One line: name, category, resources, velocity model."""
        extra = f", velocity model {self.velocity_model}" if self.velocity_model else ""
        res = ", ".join(sorted(self.resources)) or "none"
        return f"{self.name} [{self.category.value}; resources {res}{extra}]"
