"""The teleop supervisor: operator commands, autonomy levels and arbitration in the executive.

The robot side of the operator link (``thesis/ch5.md`` §2, §7; ``ch2.md`` §5.4). The supervisor
turns verified command texts (:mod:`keizoku.executive.link.envelope`) into behaviour: it builds
the root of the run's tree, :class:`CommandedTasks`, a composite whose children are whatever the
operator (or, at full autonomy, the mission) has running:

* a **task** slot: a subtree of the loaded mission (a Python mission's ``build_tasks(context)``
  returns ``{"open door": factory, "turn valve": factory, "go to": factory(target=...), ...}``
  and ``TASK_ORDER`` the mission's order; a mission without them is one task, ``mission``);
* a **motion** slot: a motion-level command as the ``walk`` skill with a goal relative to the
  current stance, under the same resource rules (refused while a task holds the legs);
* a **head** slot: ``look at <target>``.

Arbitration: ``stop`` preempts anything. It is handled in the executive tick it arrives in: the
controller gets ``stop`` (the gait ends its current step and stands: it never freezes mid-swing),
the running task or motion is halted and ends ``failed`` ("stopped by the operator"), and the stop
command itself runs until the robot is at rest. ``pause`` does the same but keeps the task to
``resume``; ``abort`` ends the run. A lost link pauses like ``pause`` and waits.

What a tick starts (the next task at full autonomy; in a lockstep run, what the operator's
answer starts while the world is held: :attr:`Supervisor.wait_for_operator`) is ticked in the
same tick, as a mission's Sequence ticks its next child: a lockstep run answered with the
mission's own task order runs as the autonomous one (door_valve seed 0, two processes: the same
summary as ``keizoku run door_valve --seed 0``, figure for figure).

Autonomy (FlexBE-style): the operator sets ``autonomy low|high|full``; each decision point
declares the level it needs (:data:`NEEDS`): a task transition needs ``full``, a footstep plan or
a stance ``high``. Below it the robot *proposes* (the proposal goes to the operator's console)
and waits for ``accept`` (or ``next``) or ``reject``; at or above it, it proceeds and reports.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import py_trees

from keizoku.executive.common import Status
from keizoku.executive.loader import Mission, MissionContext, check_tree
from keizoku.executive.teleop.commands import TASK_SUBTREES, Command, CommandError, Kind, parse
from keizoku.executive.teleop.lifecycle import CommandBook, CommandRecord, CommandState
from keizoku.executive.tree import failure_reason

log = logging.getLogger("keizoku.teleop")

ROBOT_IDS = 0x80000000  # ids of tasks the robot started itself (at full autonomy)
SPEED_STEP = 1.25
SPEED_MIN = 0.3


class Autonomy(enum.IntEnum):
    LOW = 0
    HIGH = 1
    FULL = 2


NEEDS: dict[str, Autonomy] = {"task_transition": Autonomy.FULL, "footstep_plan": Autonomy.HIGH,
                              "stance": Autonomy.HIGH}


@dataclass
class PendingProposal:
    """What the robot proposes and waits on: a plan or the next task."""

    id: int
    kind: str  # a NEEDS key
    text: str
    footsteps: list[tuple[float, float, float]] = field(default_factory=list)
    answer: str | None = None  # "accept" | "reject"
    payload: Any = None


@dataclass
class _Slot:
    node: py_trees.behaviour.Behaviour
    record: CommandRecord
    task: str | None = None
    args: dict[str, Any] = field(default_factory=dict)


class DecisionPoint(py_trees.behaviour.Behaviour):
    """A point in a subtree where the robot decides (a plan, a stance): proceeds or proposes.

    Without a supervisor on the skill context (an autonomous run) it always proceeds.

    Args:
        name: the node name.
        context: the skill context (``context.supervisor`` if teleoperated).
        need: a :data:`NEEDS` key.
        describe: returns ``(text, footsteps)`` of the proposal when it is made.
    """

    def __init__(self, name: str, context: Any, need: str,
                 describe: Callable[[], tuple[str, list[tuple[float, float, float]]]]):
        super().__init__(name=name)
        self.context, self.need, self.describe = context, need, describe
        self.proposal: PendingProposal | None = None
        self.reason = ""

    def initialise(self) -> None:
        self.proposal = None
        self.reason = ""

    def update(self) -> Status:
        sup: Supervisor | None = getattr(self.context, "supervisor", None)
        if sup is None or sup.autonomy >= NEEDS[self.need]:
            return Status.SUCCESS
        if self.proposal is None:
            text, steps = self.describe()
            self.proposal = sup.propose(self.need, text, steps)
        if self.proposal.answer is None:
            self.feedback_message = f"waiting for accept: {self.proposal.text}"
            return Status.RUNNING
        if self.proposal.answer == "accept":
            return Status.SUCCESS
        self.reason = f"the operator rejected: {self.proposal.text}"
        return Status.FAILURE

    def terminate(self, new_status: Status) -> None:
        sup = getattr(self.context, "supervisor", None)
        if sup is not None and self.proposal is not None and sup.proposal is self.proposal:
            sup.proposal = None


class Supervisor:
    """Commands in, behaviour out; see the module docstring.

    Args:
        mission: the loaded mission whose tasks the operator selects.
        autonomy: the starting level.
    """

    def __init__(self, mission: Mission, autonomy: str = "high"):
        self.mission = mission
        self.autonomy = Autonomy[autonomy.upper()]
        self.book = CommandBook()
        self._inbox: deque[tuple[int, str, float]] = deque()
        self._lock = threading.Lock()
        self.proposal: PendingProposal | None = None
        self._proposal_ids = 0
        self.paused = False
        self.link_lost = False
        self.abort_reason: str | None = None
        self.task: _Slot | None = None
        self.motion: _Slot | None = None
        self.head: _Slot | None = None
        self._stops: list[int] = []  # stop/pause command ids waiting for rest
        self._robot_ids = 0
        self.context: MissionContext | None = None
        self.tasks: dict[str, Callable[..., py_trees.behaviour.Behaviour]] = {}
        self.order: list[tuple[str, dict[str, Any]]] = []
        self.done: list[str] = []
        self.root: CommandedTasks | None = None
        self.now = 0.0
        self.ticks = 0
        self.stop_handled_at: dict[int, tuple[int, float]] = {}  # cid -> (tick, sim time) of controller.stop
        self.stop_walls: dict[int, dict[str, float]] = {}  # cid -> wall times: handled, at rest (benchmarks)
        self.submitted_tick: dict[int, int] = {}  # cid -> executive ticks done when it arrived
        self._halted_early: set[int] = set()  # stops the link handed to the controller on arrival
        # Lockstep (``keizoku robot --lockstep``): called inside the tick when the robot waits on the
        # operator; returns once there is something to handle (False: go on without). The world is
        # held meanwhile, so the operator's answer takes effect in the tick the robot asked in, as
        # the next child of a mission's Sequence would: a run is the same however long the
        # operator took, and, at the same decision points, the same as the autonomous run.
        self.wait_for_operator: Callable[[], bool] | None = None

    # --- building ------------------------------------------------------------------------------
    def build_mission(self) -> Mission:
        """A mission whose tree is this supervisor's root, with the loaded mission's scene."""
        return Mission(name=f"{self.mission.name}/teleop", path=self.mission.path, kind="python",
                       description=f"{self.mission.name} under operator commands", scene=self.mission.scene,
                       max_seconds=max(self.mission.max_seconds, 3600.0),
                       module=type("TeleopTree", (), {"build_tree": staticmethod(self.build_root),
                                                      "TARGETS": getattr(self.mission.module, "TARGETS", None),
                                                      # where the recognisers look (without it a
                                                      # whole-map search may take a wall for the valve)
                                                      "TARGET_REGIONS": getattr(self.mission.module,
                                                                                "TARGET_REGIONS", None)}),
                       skills=self.mission.skills)

    def build_root(self, context: MissionContext) -> py_trees.behaviour.Behaviour:
        self.context = context
        context.skill_context.supervisor = self  # decision points find it here
        module = self.mission.module
        builder = getattr(module, "build_tasks", None) if module is not None else None
        if callable(builder):
            self.tasks = dict(builder(context))
            self.order = [(t, dict(a)) for t, a in getattr(module, "TASK_ORDER", [(k, {}) for k in self.tasks])]
        else:
            self.tasks = {"mission": lambda: self.mission.build(context)}
            self.order = [("mission", {})]
        self.root = CommandedTasks(name=f"{self.mission.name}/commanded", supervisor=self)
        return self.root

    # --- the link's side -------------------------------------------------------------------------
    def submit(self, cid: int, text: str) -> None:
        """A verified command (any thread); handled at the next executive tick."""
        with self._lock:
            self._inbox.append((int(cid), text, 0.0))
            self.submitted_tick[int(cid)] = self.ticks

    def refuse(self, cid: int | None, text: str, reason: str) -> CommandRecord | None:
        """A command refused before parsing (bad envelope): recorded as rejected if it has an id."""
        if cid is None:
            return None
        with self._lock:
            rec = self.book.receive(int(cid), text[:60], self.now)
            self.book.set(rec.id, CommandState.REJECTED, self.now, reason)
        return rec

    def set_link_lost(self, lost: bool) -> None:
        with self._lock:
            if lost and not self.link_lost:
                log.warning("operator link lost: pausing at the end of the step")
                self._inbox.append((-1, "pause", 0.0))  # as submit_internal("pause"), under this lock
            self.link_lost = lost

    def propose(self, kind: str, text: str, footsteps: list[tuple[float, float, float]] | None = None,
                payload: Any = None) -> PendingProposal:
        self._proposal_ids += 1
        self.proposal = PendingProposal(self._proposal_ids, kind, text, list(footsteps or []), payload=payload)
        log.info("proposal %d (%s): %s", self.proposal.id, kind, text)
        return self.proposal

    # --- the executive's side --------------------------------------------------------------------
    @property
    def controller(self):
        return self.context.skill_context.controller

    @property
    def stopping(self) -> bool:
        """A stop or pause is waiting for the robot to come to rest."""
        return bool(self._stops)

    def awaiting_operator(self) -> bool:
        """Nothing runs, and nothing will until the operator answers: a proposal waits, the robot
        is paused, or no task or motion runs in a mission not yet done (stopped, at rest).

        A lockstep run holds the simulator here (see :attr:`wait_for_operator`).
        """
        return self.root is not None and self.root.status is Status.RUNNING and self._idle()

    def _idle(self) -> bool:
        if self.ticks < 1 or self.abort_reason is not None or self._stops:
            return False
        if self.has_inbox():
            return False
        if self.proposal is not None:
            return self.proposal.answer is None  # answered: the decision point goes on at its next tick
        return self.paused or (self.task is None and self.motion is None)

    def halt_now(self, cid: int) -> None:
        """An operator's ``stop``/``pause``/``abort`` as it arrives: the controller halts now (the
        gait ends its step), without waiting for the next executive tick, which does the rest
        (halts the skills, the command's lifecycle). Call it between control ticks (the link's loop)."""
        if self.context is None:
            return
        self.controller.halt()
        with self._lock:
            self._halted_early.add(int(cid))
            self.stop_walls[int(cid)] = {"handled": time.time(), "halted_sim_s": self.context.skill_context.now}

    def has_inbox(self) -> bool:
        with self._lock:
            return bool(self._inbox)

    def submit_internal(self, what: str) -> None:
        """The robot's own ``pause`` (the link is lost) or ``abort`` (interrupted on the robot)."""
        with self._lock:
            self._inbox.append((-1, what, 0.0))

    def running_command(self) -> int:
        for slot in (self.task, self.motion):
            if slot is not None:
                return slot.record.id
        return 0

    def process(self, new_tick: bool = True) -> None:
        """Handle every command that arrived since the last tick (``new_tick`` False: again within
        this tick, after a lockstep wait)."""
        with self._lock:  # the count and the inbox together: a command submitted at tick k is handled at k + 1
            self.ticks += int(new_tick)
            inbox, self._inbox = list(self._inbox), deque()
        for cid, text, _ in inbox:
            if cid < 0:  # the robot's own: the link is lost, or an interrupt on the robot
                if text == "abort":
                    self.controller.halt()
                    self._halt_slots("aborted on the robot")
                    self.abort_reason = "aborted on the robot"
                else:
                    self._pause(None)
                continue
            rec = self.book.receive(cid, text, self.now)
            try:
                cmd = parse(text)
            except CommandError as exc:
                self.book.set(cid, CommandState.REJECTED, self.now, str(exc))
                continue
            try:
                self._dispatch(cmd, rec)
            except CommandError as exc:
                self.book.set(cid, CommandState.REJECTED, self.now, str(exc))
            except Exception as exc:  # a command must never take the executive down with it
                log.exception("command %d %r failed to dispatch", cid, text)
                msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                self.book.set(cid, CommandState.REJECTED, self.now, f"{cmd.text}: {msg}")

    def _dispatch(self, cmd: Command, rec: CommandRecord) -> None:
        k, cid, now = cmd.kind, rec.id, self.now
        if k is Kind.STOP:
            self._stop(rec, keep_task=False)
        elif k is Kind.PAUSE:
            self._pause(rec)
        elif k is Kind.RESUME:
            if not self.paused:
                raise CommandError("nothing is paused")
            if self.link_lost:
                raise CommandError("the link is still lost")
            self.paused = False
            self.book.set(cid, CommandState.FINISHED, now)
        elif k is Kind.ABORT:
            self.controller.halt()
            with self._lock:
                self._halted_early.discard(cid)
            self._halt_slots("aborted by the operator")
            self.abort_reason = "aborted by the operator"
            self.book.set(cid, CommandState.FINISHED, now)
        elif k in (Kind.ACCEPT, Kind.REJECT) or (k is Kind.NEXT and self.proposal is not None):
            if self.proposal is None:
                raise CommandError(f"nothing to {cmd.text}: no proposal is waiting")
            self.proposal.answer = "accept" if k in (Kind.ACCEPT, Kind.NEXT) else "reject"
            self.book.set(cid, CommandState.FINISHED, now, f"proposal {self.proposal.id} {self.proposal.answer}ed")
            if self.proposal.kind == "task_transition" and self.proposal.answer == "accept":
                task, args = self.proposal.payload
                self.proposal = None
                self._start_task(task, args, rec, by_operator=True)
            elif self.proposal.kind == "task_transition":
                self.proposal = None
        elif k is Kind.NEXT:
            nxt = self._next_task()
            if nxt is None:
                raise CommandError("no task left in the mission")
            self._start_task(nxt[0], nxt[1], rec, by_operator=True)
        elif k is Kind.AUTONOMY:
            self.autonomy = Autonomy[cmd.args["level"].upper()]
            self.book.set(cid, CommandState.FINISHED, now, f"autonomy {cmd.args['level']}")
        elif k in (Kind.FASTER, Kind.SLOWER):
            sc = self.context.skill_context
            sc.speed_scale = float(np.clip(sc.speed_scale * (SPEED_STEP if k is Kind.FASTER else 1 / SPEED_STEP),
                                           SPEED_MIN, 1.0))
            self.book.set(cid, CommandState.FINISHED, now, f"speed {sc.speed_scale:.2f}")
        elif k is Kind.LOOK_AT:
            self._look_at(cmd, rec)
        elif k in (Kind.MOVE, Kind.TURN):
            self._motion(cmd, rec)
        else:  # task-level subtree selection
            self._start_task(TASK_SUBTREES[k], dict(cmd.args), rec, by_operator=True)

    # --- stop / pause ------------------------------------------------------------------------------
    def _halt_slots(self, reason: str, keep_task: bool = False) -> None:
        for attr in ("motion", "task"):
            slot = getattr(self, attr)
            if slot is None or (keep_task and attr == "task"):
                continue
            slot.node.stop(Status.INVALID)  # skills halt safely (a walk ends its step)
            self.root.remove_child(slot.node)
            self.book.set(slot.record.id, CommandState.FAILED, self.now, reason)
            setattr(self, attr, None)
        if self.proposal is not None and not keep_task:
            self.proposal = None

    def _stop(self, rec: CommandRecord, keep_task: bool) -> None:
        with self._lock:
            early = rec.id in self._halted_early
            self._halted_early.discard(rec.id)
        if not early:  # handed to the controller in this executive tick (at the latest): rest within a step
            self.controller.halt()
            self.stop_walls[rec.id] = {"handled": time.time()}
        self.stop_handled_at[rec.id] = (self.ticks, self.now)
        self.book.set(rec.id, CommandState.STARTED, self.now)
        self._halt_slots("stopped by the operator", keep_task=keep_task)
        self.book.set(rec.id, CommandState.RUNNING, self.now, "stopping at the end of the step")
        self._stops.append(rec.id)

    def _pause(self, rec: CommandRecord | None) -> None:
        self.paused = True
        if self.task is not None:
            self.task.node.stop(Status.INVALID)
        if rec is not None:
            self._stop(rec, keep_task=True)
        else:
            self.controller.halt()
            self._halt_slots("paused: link lost", keep_task=True)

    # --- starting things -------------------------------------------------------------------------
    def _busy(self) -> str | None:
        if self.task is not None:
            return f"busy with {self.task.record.text!r} (stop it first)"
        if self.motion is not None:
            return f"busy with {self.motion.record.text!r} (stop it first)"
        return None

    def _next_task(self) -> tuple[str, dict[str, Any]] | None:
        done = list(self.done)
        for task, args in self.order:
            if task in done:
                done.remove(task)
                continue
            return task, args
        return None

    def _start_task(self, key: str, args: dict[str, Any], rec: CommandRecord | None, by_operator: bool) -> None:
        if self.paused:
            raise CommandError("paused: resume first")
        if (why := self._busy()) is not None:
            raise CommandError(why)
        factory = self.tasks.get(key)
        if factory is None:
            known = ", ".join(sorted(self.tasks)) or "none"
            raise CommandError(f"mission {self.mission.name} has no {key!r} task (it has: {known})")
        try:
            node = factory(**args)
            check_tree(node, self.mission.source)
        except (TypeError, ValueError) as exc:  # a bad argument: an unknown place or target
            raise CommandError(f"{key}: {exc}") from None
        if by_operator and self.proposal is not None and self.proposal.kind == "task_transition":
            self.proposal = None  # the operator's task command answers the robot's proposed next task
        if rec is None:
            self._robot_ids += 1
            rec = self.book.receive(ROBOT_IDS | self._robot_ids, f"{key} (robot)", self.now)
        self.root.add_child(node)
        self.task = _Slot(node, rec, key, args)
        self.book.set(rec.id, CommandState.STARTED, self.now)

    def _stance_in_map(self) -> tuple[float, float, float]:
        from keizoku.skills.walk import stance_of

        sc = self.context.skill_context
        x, y, yaw = stance_of(*sc.controller.standing_feet())
        T = np.linalg.inv(sc.gait_from_map())
        c, s = math.cos(yaw), math.sin(yaw)
        P = T @ np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        return float(P[0, 3]), float(P[1, 3]), math.atan2(P[1, 0], P[0, 0])

    def _motion(self, cmd: Command, rec: CommandRecord) -> None:
        if self.paused:
            raise CommandError("paused: resume first")
        if (why := self._busy()) is not None:
            raise CommandError(why)
        x, y, yaw = self._stance_in_map()
        dx, dy, dyaw = cmd.args["dx"], cmd.args["dy"], cmd.args["dyaw"]
        c, s = math.cos(yaw), math.sin(yaw)
        goal = (x + c * dx - s * dy, y + s * dx + c * dy, math.atan2(math.sin(yaw + dyaw), math.cos(yaw + dyaw)))
        sc = self.context.skill_context

        def describe() -> tuple[str, list[tuple[float, float, float]]]:
            from keizoku.control.footsteps import footsteps_towards

            left, right = sc.controller.standing_feet()
            G = sc.gait_from_map()
            gc, gs = math.cos(goal[2]), math.sin(goal[2])
            Pg = G @ np.array([[gc, -gs, 0, goal[0]], [gs, gc, 0, goal[1]], [0, 0, 1, 0], [0, 0, 0, 1.0]])
            # the straight-line plan the walk starts from (its planner may refine it on the map)
            steps = footsteps_towards(left, right, float(Pg[0, 3]), float(Pg[1, 3]), math.atan2(Pg[1, 0], Pg[0, 0]))
            T = np.linalg.inv(G)
            out = []
            for f in steps:
                p = T @ np.array([f.x, f.y, 0.0, 1.0])
                out.append((float(p[0]), float(p[1]), f.yaw + math.atan2(T[1, 0], T[0, 0])))
            return f"{cmd.text}: {len(steps)} footsteps to ({goal[0]:.2f}, {goal[1]:.2f})", out

        walk = self.context.skill("walk", name=f"op{rec.id}/{cmd.text}", goal=goal)
        node = py_trees.composites.Sequence(name=f"op{rec.id}", memory=True, children=[
            DecisionPoint(name=f"op{rec.id}/plan", context=sc, need="footstep_plan", describe=describe), walk])
        self.root.add_child(node)
        self.motion = _Slot(node, rec)
        self.book.set(rec.id, CommandState.STARTED, self.now)

    def _look_at(self, cmd: Command, rec: CommandRecord) -> None:
        snap = self.context.skill_context.world.snapshot()
        targets = snap.value("targets") or {}
        t = targets.get(cmd.args["target"])
        if t is None:
            known = ", ".join(sorted(targets)) or "none recognised yet"
            raise CommandError(f"look at: no target {cmd.args['target']!r} (known: {known})")
        if self.head is not None:
            self.head.node.stop(Status.INVALID)
            self.root.remove_child(self.head.node)
            self.book.set(self.head.record.id, CommandState.FINISHED, self.now, "replaced")
        p = np.asarray(t.pose[:3], dtype=float)
        node = self.context.skill("look_at", name=f"op{rec.id}/look", target=tuple(float(v) for v in p), hold=True)
        self.root.add_child(node)
        self.head = _Slot(node, rec)
        self.book.set(rec.id, CommandState.STARTED, self.now)

    # --- after the children ticked ------------------------------------------------------------------
    def collect(self) -> Status:
        ctrl = self.controller
        for cid in list(self._stops):
            if ctrl.at_rest():
                self.book.set(cid, CommandState.FINISHED, self.now, "at rest")
                if cid in self.stop_walls:
                    self.stop_walls[cid]["rest"] = time.time()
                    halted = self.stop_walls[cid].get("halted_sim_s", self.stop_handled_at[cid][1])
                    self.stop_walls[cid]["rest_sim_s"] = self.now - halted  # from the controller's halt
                self._stops.remove(cid)
        for attr in ("task", "motion", "head"):
            slot = getattr(self, attr)
            if slot is None:
                continue
            st = slot.node.status
            if st is Status.RUNNING:
                self.book.set(slot.record.id, CommandState.RUNNING, self.now,
                              "waiting for accept" if self.proposal is not None else "")
            elif st in (Status.SUCCESS, Status.FAILURE):
                if st is Status.SUCCESS:
                    self.book.set(slot.record.id, CommandState.FINISHED, self.now)
                    if attr == "task" and slot.task is not None:
                        self.done.append(slot.task)
                else:
                    self.book.set(slot.record.id, CommandState.FAILED, self.now,
                                  failure_reason(slot.node) or "failed")
                self.root.remove_child(slot.node)
                setattr(self, attr, None)
        if self.abort_reason is not None:
            return Status.FAILURE
        if self.task is None and self.motion is None and not self.paused and self.proposal is None:
            nxt = self._next_task()
            if nxt is None:
                return Status.SUCCESS if self.done else Status.RUNNING
            if self.autonomy >= NEEDS["task_transition"]:
                self._start_task(nxt[0], nxt[1], None, by_operator=False)
            elif not self._proposed_next(nxt):
                self.propose("task_transition", f"next task: {nxt[0]}", payload=nxt)
        return Status.RUNNING

    def _proposed_next(self, nxt: tuple[str, dict[str, Any]]) -> bool:
        return self.proposal is not None and self.proposal.kind == "task_transition" and self.proposal.payload == nxt


class CommandedTasks(py_trees.composites.Composite):
    """The teleoperated run's root: ticks whatever the supervisor has running (see the module doc)."""

    def __init__(self, name: str, supervisor: Supervisor):
        super().__init__(name=name, children=[])
        self.supervisor = supervisor
        self.reason = ""

    def tick(self):
        sup = self.supervisor
        if self.status != Status.RUNNING:
            self.initialise()
        sup.now = sup.context.skill_context.now
        sup.process()
        ticked: set[int] = set()
        keep: list[py_trees.behaviour.Behaviour] = []  # held, so no id() is reused within this tick
        new = Status.RUNNING
        for _ in range(8):  # a few rounds at most
            for child in list(self.children):
                if id(child) in ticked:
                    continue
                ticked.add(id(child))
                keep.append(child)
                if sup.paused and (sup.head is None or child is not sup.head.node):
                    continue
                yield from child.tick()
            new = sup.collect()
            if new is not Status.RUNNING:
                break
            # What collect started (the next task at full autonomy) runs in this tick, as the next
            # child of a Sequence does; so does what the operator's answer starts after a lockstep wait.
            if not all(id(c) in ticked for c in self.children):
                continue
            if not (sup._idle() and sup.wait_for_operator is not None and sup.wait_for_operator()):
                break
            sup.process(new_tick=False)
        if new is Status.FAILURE:
            self.reason = sup.abort_reason or "failed"
        if new is not Status.RUNNING:
            self.stop(new)
        self.status = new
        yield self
