"""Recognition and locomotion together: recognise-while-moving and stop-and-recognise.

The thesis's recognition-during-locomotion (``thesis/ch6.md`` §3 and §6.3) as a generic subtree,
and the baseline it is compared with on stop time:

* :class:`RecogniseWhileMoving` - a ``Parallel`` that succeeds when its locomotion branch does.
  Branch A walks toward the target's *stance goal*, re-read every step (the walk skill's dynamic
  goal). Branch B repeats recognise -> replan -> update-stance-goal for as long as A runs; a
  recognition that sees nothing is not a failure, the loop just tries again.
* :class:`StopAndRecognise` - a memory ``Sequence``: stop, recognise, plan, move; with ``verify``
  (the default) it recognises and plans again on arrival and moves again if the goal moved
  (Ueda's recognise-before-and-after-moving, the execution model whose stops the thesis blames).

Recognisers are any callable ``recogniser(context) -> Recognition | (x, y, yaw) | None`` (map
frame; None: not seen). Recognition takes time: :class:`Recognise` takes the data at the tick it
starts and delivers the result ``latency`` seconds of sim time later, so a stop-and-recognise
robot really stands still while it waits. The default recogniser, :class:`WorldModelTarget`,
reads the world model's ``targets`` entry (which the recognisers of issue 7 write); a stance
planner turns a recognition into the stance goal (default :class:`StandOff`).

The shared state of one approach - the latest recognition, the planned stance and the stance
goal the walk follows - is an :class:`ApproachBoard` owned by the subtree (not the global
py_trees blackboard: two runners in one process must not share it).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import py_trees

from keizoku.executive.behaviours import StopLocomotion
from keizoku.executive.common import Status
from keizoku.skills.base import SkillContext, planar_pose, wrap_angle

Pose2D = tuple[float, float, float]


@dataclass(frozen=True)
class Recognition:
    """A recognised target: its pose in the map frame (x, y, yaw) and when the data was taken."""

    target: str
    pose: Pose2D
    stamp: float
    source: str = ""


Recogniser = Callable[[SkillContext], "Recognition | Pose2D | None"]
StancePlanner = Callable[[Recognition], Pose2D]


@dataclass
class StandOff:
    """Stance ``distance`` metres in front of the target, facing it.

    The target's yaw is the direction the robot must face to work on it (a valve's axis, a
    door's normal pointing away from the robot's side), so the stance is the target's position
    moved back along that direction, with the same yaw.
    """

    distance: float = 0.6

    def __call__(self, recognition: Recognition) -> Pose2D:
        x, y, yaw = recognition.pose
        return x - self.distance * math.cos(yaw), y - self.distance * math.sin(yaw), yaw


class WorldModelTarget:
    """The default recogniser: the world model's ``targets[target]`` entry (issue 7 writes it)."""

    def __init__(self, target: str):
        self.target = target

    def __call__(self, context: SkillContext) -> Recognition | None:
        snap = context.world.snapshot()
        entry = snap.get("targets")
        if entry is None or not isinstance(entry.value, Mapping) or self.target not in entry.value:
            return None
        pose = planar_pose(entry.value[self.target])
        if pose is None:
            return None
        return Recognition(self.target, pose, entry.stamp, "world_model")


class StanceGoal:
    """The stance goal a locomotion branch follows; calling it returns the goal (or None)."""

    def __init__(self, initial: Pose2D | None = None):
        self.value: Pose2D | None = tuple(initial) if initial is not None else None
        self.version = 0 if initial is None else 1
        self.history: list[tuple[float, Pose2D]] = []

    def __call__(self) -> Pose2D | None:
        return self.value

    def set(self, pose: Pose2D, stamp: float) -> None:
        self.value = tuple(float(v) for v in pose)
        self.version += 1
        self.history.append((stamp, self.value))


@dataclass
class ApproachBoard:
    """Shared state of one approach subtree."""

    target: str
    stance_goal: StanceGoal
    recognition: Recognition | None = None
    planned: Pose2D | None = None
    recognitions: int = 0
    misses: int = 0
    log: list[tuple[float, str]] = field(default_factory=list)


def _as_recognition(result: Any, target: str, stamp: float) -> Recognition | None:
    if result is None or isinstance(result, Recognition):
        return result
    pose = planar_pose(result)
    if pose is None:
        raise TypeError(f"a recogniser returned {result!r}: expected a Recognition, (x, y, yaw) or None")
    return Recognition(target, pose, stamp)


class Recognise(py_trees.behaviour.Behaviour):
    """Run the recogniser on the data of the tick it starts; deliver ``latency`` s later.

    SUCCESS with the result in the board, FAILURE ("not seen") when the recogniser saw nothing.
    """

    def __init__(self, name: str, context: SkillContext, board: ApproachBoard, recogniser: Recogniser,
                 latency: float = 0.5):
        super().__init__(name=name)
        self.context, self.board, self.recogniser, self.latency = context, board, recogniser, float(latency)
        self.reason = ""
        self._t0 = 0.0
        self._result: Recognition | None = None

    def initialise(self) -> None:
        self.reason = ""
        self._t0 = self.context.now
        self._result = _as_recognition(self.recogniser(self.context), self.board.target, self._t0)
        self.feedback_message = f"recognising {self.board.target}"

    def update(self) -> Status:
        if self.context.now - self._t0 < self.latency - 1e-9:
            return Status.RUNNING
        if self._result is None:
            self.board.misses += 1
            self.reason = f"{self.board.target} not seen"
            return Status.FAILURE
        self.board.recognition = self._result
        self.board.recognitions += 1
        p = self._result.pose
        self.feedback_message = f"{self.board.target} at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f})"
        return Status.SUCCESS


class Replan(py_trees.behaviour.Behaviour):
    """Plan the stance from the latest recognition (the stance planner)."""

    def __init__(self, name: str, board: ApproachBoard, planner: StancePlanner):
        super().__init__(name=name)
        self.board, self.planner = board, planner
        self.reason = ""

    def update(self) -> Status:
        if self.board.recognition is None:
            self.reason = "nothing recognised to plan from"
            return Status.FAILURE
        self.board.planned = tuple(float(v) for v in self.planner(self.board.recognition))
        return Status.SUCCESS


class UpdateStanceGoal(py_trees.behaviour.Behaviour):
    """Publish the planned stance as the goal when it moved more than a threshold."""

    def __init__(self, name: str, context: SkillContext, board: ApproachBoard, threshold_m: float = 0.02,
                 threshold_rad: float = math.radians(2.0)):
        super().__init__(name=name)
        self.context, self.board = context, board
        self.threshold_m, self.threshold_rad = threshold_m, threshold_rad
        self.reason = ""

    def update(self) -> Status:
        new = self.board.planned
        if new is None:
            self.reason = "no planned stance"
            return Status.FAILURE
        old = self.board.stance_goal.value
        if (old is None or math.hypot(new[0] - old[0], new[1] - old[1]) > self.threshold_m
                or abs(wrap_angle(new[2] - old[2])) > self.threshold_rad):
            self.board.stance_goal.set(new, self.context.now)
            self.feedback_message = f"stance goal ({new[0]:.2f}, {new[1]:.2f}, {new[2]:.2f})"
        return Status.SUCCESS


Locomotion = Callable[[str, StanceGoal], py_trees.behaviour.Behaviour]
"""``locomotion(name, goal)`` -> a locomotion behaviour whose goal is the callable ``goal``."""


class RecogniseWhileMoving(py_trees.composites.Parallel):
    """Walk toward the stance goal while recognising the target and replanning (thesis ch. 6 §3).

    Args:
        name: the node name.
        context: the skill context.
        locomotion: builds the locomotion branch for a dynamic goal (e.g. the walk skill).
        recogniser: the recogniser callable.
        target: the target's id.
        planner: recognition -> stance goal (default :class:`StandOff`).
        latency: seconds of sim time one recognition takes.
        initial_goal: a coarse stance goal to start walking toward before the first recognition
            (None: wait for it).
    """

    is_task = True

    def __init__(self, name: str, context: SkillContext, locomotion: Locomotion, recogniser: Recogniser,
                 target: str = "target", planner: StancePlanner | None = None, latency: float = 0.5,
                 initial_goal: Pose2D | None = None):
        self.board = ApproachBoard(target, StanceGoal(initial_goal))
        self.locomotion = locomotion(f"{name}/move", self.board.stance_goal)
        body = py_trees.composites.Sequence(name=f"{name}/recognise_replan_update", memory=True, children=[
            Recognise(name=f"{name}/recognise", context=context, board=self.board, recogniser=recogniser,
                      latency=latency),
            Replan(name=f"{name}/replan", board=self.board, planner=planner or StandOff()),
            UpdateStanceGoal(name=f"{name}/update_stance_goal", context=context, board=self.board),
        ])
        loop = py_trees.decorators.Repeat(
            name=f"{name}/recognition_loop",
            child=py_trees.decorators.FailureIsSuccess(name=f"{name}/keep_trying", child=body), num_success=-1)
        super().__init__(name=name, policy=py_trees.common.ParallelPolicy.SuccessOnSelected(
            children=[self.locomotion], synchronise=False), children=[self.locomotion, loop])
        self.reason = ""


class StopAndRecognise(py_trees.composites.Sequence):
    """Stop, recognise, plan, move (and, with ``verify``, recognise and plan again on arrival).

    Same arguments as :class:`RecogniseWhileMoving`, plus:

    Args:
        verify: after arriving, recognise again and move again if the stance goal moved.
        attempts: recognitions tried (standing still) before giving up with "not seen".

    With an ``initial_goal`` the robot first walks there (the briefing's coarse place, as the
    recognise-while-moving approach does), and stops and recognises on arrival: a valve 10 m away
    behind a door is out of the recognisers' range from where the previous task ended
    (door_valve seed 0 --style stop: "valve not seen" five times at the door).
    """

    is_task = True

    def __init__(self, name: str, context: SkillContext, locomotion: Locomotion, recogniser: Recogniser,
                 target: str = "target", planner: StancePlanner | None = None, latency: float = 0.5,
                 initial_goal: Pose2D | None = None, verify: bool = True, attempts: int = 5):
        self.board = ApproachBoard(target, StanceGoal(None))
        planner = planner or StandOff()
        passes = ["", "verify_"] if verify else [""]
        children: list[py_trees.behaviour.Behaviour] = []
        if initial_goal is not None:
            children.append(locomotion(f"{name}/to_initial_goal", StanceGoal(initial_goal)))
        children.append(StopLocomotion(name=f"{name}/stop", context=context))
        for p in passes:
            recognise = Recognise(name=f"{name}/{p}recognise", context=context, board=self.board,
                                  recogniser=recogniser, latency=latency)
            children += [
                py_trees.decorators.Retry(name=f"{name}/{p}recognise_until_seen", child=recognise,
                                          num_failures=attempts),
                Replan(name=f"{name}/{p}plan", board=self.board, planner=planner),
                UpdateStanceGoal(name=f"{name}/{p}update_stance_goal", context=context, board=self.board),
                locomotion(f"{name}/{p}move", self.board.stance_goal),
            ]
        super().__init__(name=name, memory=True, children=children)
        self.reason = ""


def approach(name: str, context: SkillContext, style: str, locomotion: Locomotion, recogniser: Recogniser,
             **kwargs: Any) -> py_trees.behaviour.Behaviour:
    """The approach subtree for a style: ``during`` -> RecogniseWhileMoving, ``stop`` -> StopAndRecognise."""
    verify = kwargs.pop("verify", True)
    if str(getattr(style, "value", style)) == "during":
        return RecogniseWhileMoving(name=name, context=context, locomotion=locomotion, recogniser=recogniser,
                                    **kwargs)
    return StopAndRecognise(name=name, context=context, locomotion=locomotion, recogniser=recogniser,
                            verify=verify, **kwargs)
