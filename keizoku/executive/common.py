"""Enums, rates and policies of the executive, in one place (py_trees.common's role here)."""

from __future__ import annotations

import enum

import py_trees

Status = py_trees.common.Status

CONTROL_PERIOD_S = 0.002  # 500 Hz, the backend's control period (RobotIO.control_period)
PHYSICS_PERIOD_S = 0.001  # 1 kHz, inside the backend
TREE_PERIOD_S = 0.1  # 10 Hz of sim time
SETTLE_LIMIT_S = 15.0  # after the tree ends, wait at most this long for halted skills to come to rest
DEFAULT_MAX_SECONDS = 600.0  # a mission that sets no max_seconds
DEFAULT_SCENE = "drc_indoor"  # a mission that names no scene

STATUS_CODE = {Status.INVALID: 0, Status.RUNNING: 1, Status.SUCCESS: 2, Status.FAILURE: 3}
STATUS_MARK = {Status.INVALID: "-", Status.RUNNING: "*", Status.SUCCESS: "o", Status.FAILURE: "x"}


class Style(str, enum.Enum):
    """How a mission combines recognition with locomotion (thesis ch. 6 §1.1)."""

    DURING = "during"  # recognise while moving: recognition and replanning run beside the walk
    STOP = "stop"  # stop, recognise, plan, then move (and recognise again on arrival)


class RunPhase(str, enum.Enum):
    """Where a ``Runner`` is."""

    STARTING = "starting"  # the controller blends into its stance; the tree is not ticked yet
    RUNNING = "running"  # the tree is ticked at TREE_PERIOD_S
    SETTLING = "settling"  # the tree has ended; halted skills come to rest
    DONE = "done"


class GuardPolicy(str, enum.Enum):
    """What a thermal guard does when the predicted temperature nears its limit."""

    FAIL = "fail"  # stop the guarded subtree with a reason
    SLOW = "slow"  # lower SkillContext.speed_scale (shorter steps) until it cools


PARALLEL_POLICIES = ("all", "one", "selected")


def parallel_policy(name: str, selected: list[py_trees.behaviour.Behaviour] | None = None,
                    synchronise: bool = False) -> py_trees.common.ParallelPolicy.Base:
    """The py_trees policy for a tree file's ``policy: all | one | selected``."""
    if name == "all":
        return py_trees.common.ParallelPolicy.SuccessOnAll(synchronise=synchronise)
    if name == "one":
        return py_trees.common.ParallelPolicy.SuccessOnOne()
    if name == "selected":
        return py_trees.common.ParallelPolicy.SuccessOnSelected(children=list(selected or []),
                                                                 synchronise=synchronise)
    raise ValueError(f"unknown parallel policy {name!r}; known: {', '.join(PARALLEL_POLICIES)}")
