"""Generic behaviours that missions compose: guards, a sim-time timeout, preemption, stopping.

* :class:`Guard` - a decorator that checks a condition *before* ticking its child every tick (as
  py_trees' ``EternalGuard``) and, when it fails, halts the child (``stop(INVALID)``: skills stop
  safely) and returns FAILURE with the reason. Subclasses:

  - :class:`FallGuard` - reads ``control``: the controller detected a fall;
  - :class:`ThermalGuard` - reads ``joint_temperature``: the temperature *predicted* ``horizon_s``
    ahead (the present one plus its recent rate of rise) nears the limit; policy ``fail`` stops
    the subtree, ``slow`` lowers ``SkillContext.speed_scale`` (locomotion plans shorter steps)
    until the prediction falls back below the limit minus a hysteresis;
  - :class:`OperatorStop` - preemption by an operator: ``StopRequest.request(reason)``
    (``Runner.request_stop``) fails the subtree with ``operator stop: <reason>`` at the next tick.

* :class:`Timeout` - py_trees' ``Timeout`` on *sim* time (py_trees' own reads the wall clock,
  which would make a stepped run depend on the machine's speed).
* :class:`StopLocomotion` - ask the controller to stop and wait until the robot is at rest.

py_trees' ``Retry`` and ``Repeat`` are used as they are (they count, they do not read clocks).
"""

from __future__ import annotations

import math
import threading
import typing

import numpy as np
import py_trees

from keizoku.executive.common import GuardPolicy, Status
from keizoku.skills.base import SkillContext, joint_temperatures


class Guard(py_trees.decorators.Decorator):
    """Check ``check()`` before each tick of the child; on failure halt it and fail with the reason.

    Args:
        name: the node name.
        child: the guarded subtree.
    """

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour):
        super().__init__(name=name, child=child)
        self.reason = ""

    def check(self) -> tuple[bool, str]:
        """(ok, reason)."""
        return True, ""

    def initialise(self) -> None:
        self.reason = ""
        self.feedback_message = ""

    def tick(self) -> typing.Iterator[py_trees.behaviour.Behaviour]:
        if self.status != Status.RUNNING:
            self.initialise()
        ok, why = self.check()
        if not ok:
            self.reason = why
            self.feedback_message = why
            self.stop(Status.FAILURE)  # halts a running child (stop(INVALID))
            yield self
            return
        yield from self.decorated.tick()
        new_status = self.decorated.status
        if new_status != Status.RUNNING:
            self.stop(new_status)
        self.status = new_status
        yield self

    def update(self) -> Status:
        return self.decorated.status


class FallGuard(Guard):
    """Fail the subtree when the controller reports a fall (world-model ``control``)."""

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, context: SkillContext):
        super().__init__(name=name, child=child)
        self.context = context

    def check(self) -> tuple[bool, str]:
        c = self.context.world.value("control")
        if c is not None and c.state == "fallen":
            return False, f"robot fell: {c.fall_reason}"
        return True, ""


class ThermalGuard(Guard):
    """Guard a subtree against motor heat predicted ``horizon_s`` ahead.

    The prediction is ``T + max(dT/dt, 0) * horizon_s`` per joint, with ``dT/dt`` the low-passed
    rate between successive ``joint_temperature`` entries. No entry: nothing to guard against.

    Args:
        name: the node name.
        child: the guarded subtree.
        context: the skill context (world model; ``speed_scale`` for the slow policy).
        limit_c: the limit the prediction must stay below [deg C].
        horizon_s: the look-ahead [s].
        policy: ``fail`` or ``slow`` (:class:`~keizoku.executive.common.GuardPolicy`).
        slow_scale: ``speed_scale`` while slowed.
        hysteresis_c: the prediction must fall this far below the limit to end the slow-down.
    """

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, context: SkillContext,
                 limit_c: float = 95.0, horizon_s: float = 60.0, policy: str | GuardPolicy = GuardPolicy.FAIL,
                 slow_scale: float = 0.5, hysteresis_c: float = 3.0):
        super().__init__(name=name, child=child)
        self.context = context
        self.limit_c = float(limit_c)
        self.horizon_s = float(horizon_s)
        self.policy = GuardPolicy(policy)
        self.slow_scale = float(slow_scale)
        self.hysteresis_c = float(hysteresis_c)
        self._prev: tuple[float, np.ndarray] | None = None
        self._rate: np.ndarray | None = None
        self.slowed = False
        self.predicted_c: float | None = None

    def _predict(self) -> tuple[float, str] | None:
        entry = self.context.world.get("joint_temperature")
        if entry is None:
            return None
        got = joint_temperatures(entry.value)
        if got is None:
            return None
        names, T = got
        if self._prev is not None and entry.stamp > self._prev[0] + 1e-9 and self._prev[1].shape == T.shape:
            r = (T - self._prev[1]) / (entry.stamp - self._prev[0])
            self._rate = r if self._rate is None else 0.7 * self._rate + 0.3 * r
        if self._prev is None or entry.stamp > self._prev[0] + 1e-9:
            self._prev = (entry.stamp, T.copy())
        rate = np.zeros_like(T) if self._rate is None else np.maximum(self._rate, 0.0)
        pred = T + rate * self.horizon_s
        i = int(np.argmax(pred))
        label = names[i] if names is not None else f"joint {i}"
        return float(pred[i]), f"{label} at {T[i]:.1f} C, predicted {pred[i]:.1f} C in {self.horizon_s:.0f} s"

    def check(self) -> tuple[bool, str]:
        got = self._predict()
        if got is None:
            return True, ""
        pred, what = got
        self.predicted_c = pred
        if pred >= self.limit_c:
            if self.policy is GuardPolicy.FAIL:
                return False, f"thermal: {what} (limit {self.limit_c:.0f} C)"
            if not self.slowed:
                self.slowed = True
                self.context.speed_scale = self.slow_scale
            self.feedback_message = f"slowed to {self.slow_scale:.0%}: {what}"
        elif self.slowed and pred < self.limit_c - self.hysteresis_c:
            self.slowed = False
            self.context.speed_scale = 1.0
            self.feedback_message = ""
        return True, ""

    def terminate(self, new_status: Status) -> None:
        if self.slowed:
            self.slowed = False
            self.context.speed_scale = 1.0


class StopRequest:
    """A stop, set from any thread, seen by :class:`OperatorStop` at the next tick.

    ``kind`` says who stopped: ``operator stop`` (the default, ``Runner.request_stop``), or the
    runner's own safety stops (``robot fell``, ``time limit``). The first request wins.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.reason: str | None = None
        self.kind = "operator stop"

    def request(self, reason: str, kind: str = "operator stop") -> None:
        with self._lock:
            if self.reason is None:
                self.reason = reason or "stop"
                self.kind = kind

    @property
    def requested(self) -> bool:
        return self.reason is not None

    @property
    def message(self) -> str:
        return f"{self.kind}: {self.reason}"

    def clear(self) -> None:
        with self._lock:
            self.reason = None
            self.kind = "operator stop"


class OperatorStop(Guard):
    """Preemption by an operator stop: the subtree is halted (safely) and fails with the reason."""

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, request: StopRequest):
        super().__init__(name=name, child=child)
        self.request = request

    def check(self) -> tuple[bool, str]:
        if self.request.requested:
            return False, self.request.message
        return True, ""


class Timeout(py_trees.decorators.Decorator):
    """Fail the child (halting it) when it runs longer than ``duration`` seconds of *sim* time.

    Args:
        name: the node name.
        child: the subtree.
        duration: seconds of sim time.
        clock: anything with ``now`` (the runner's sim clock).
    """

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, duration: float, clock):
        super().__init__(name=name, child=child)
        self.duration = float(duration)
        self.clock = clock
        self.finish_time = math.inf
        self.reason = ""

    def initialise(self) -> None:
        self.finish_time = self.clock.now + self.duration
        self.reason = ""
        self.feedback_message = ""

    def update(self) -> Status:
        if self.decorated.status == Status.RUNNING and self.clock.now > self.finish_time + 1e-9:
            self.reason = f"timed out after {self.duration:g} s"
            self.feedback_message = self.reason
            self.decorated.stop(Status.INVALID)
            return Status.FAILURE
        return self.decorated.status


class StopLocomotion(py_trees.behaviour.Behaviour):
    """Stop walking (the step in flight finishes) and succeed once the robot is at rest.

    Args:
        name: the node name.
        context: the skill context (its controller handle).
    """

    def __init__(self, name: str, context: SkillContext):
        super().__init__(name=name)
        self.context = context
        self.reason = ""

    def initialise(self) -> None:
        self.reason = ""
        if self.context.controller.walking:
            self.context.controller.stop()

    def update(self) -> Status:
        c = self.context.controller
        if c.fallen:
            self.reason = f"fell: {c.fall_reason}"
            return Status.FAILURE
        if c.at_rest() and not self.context.resources.settling:
            return Status.SUCCESS
        self.feedback_message = "coming to rest"
        return Status.RUNNING
