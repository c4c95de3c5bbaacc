"""Building blocks of the DRC indoor missions (``door_carry_valve``, ``door_valve``, ``step_valve``).

Each block is a subtree built through the :class:`~keizoku.executive.MissionContext`, so it takes
the run's style: with ``during`` every approach recognises its target while walking toward it
(thesis ch. 6 §3), with ``stop`` the robot stops, recognises, plans and moves. The targets'
poses always come from the recognisers (world key ``targets``); what the mission knows
beforehand is only the layout an operator would brief: roughly where the door, the table, the
place to put the box and the valve are, used as the first stance goals (and, for the box, which
the camera recognises, the gaze point: ``*_HINT``) until the recognisers have seen the real thing.

The same blocks are the missions' *tasks* for the teleop supervisor (``build_tasks``): the
operator's ``open door``, ``carry box to <place>``, ``turn valve`` and ``go to <target>``.
"""

from __future__ import annotations

import math
from typing import Any

import py_trees

from keizoku.executive.recognition import StandOff

# The briefing: rough positions in the map frame (the start stance is the origin, facing +x).
DOOR_HINT = (2.0, 0.0, 1.0)  # the door, ahead
DOOR_APPROACH = (0.9, 0.0, 0.0)  # a first stance goal before the door is recognised
TABLE_HINT = (4.5, 1.35, 0.8)  # the table with the box, left of the path beyond the door
BOX_APPROACH = (4.5, 0.55, math.pi / 2)
PLACES = {"place_table": (9.4, -1.35, 0.75)}  # where the box may go (centre of the surface, height)
PLACE_STANDOFF = 0.55  # m from the place point to the stance, facing it
PLACE_BACKOFF = 0.5  # m the carry's goal stance may move back when blocked (see place_box)
VALVE_HINT = (12.0, 0.0, 1.1)  # the valve on the far wall
VALVE_APPROACH_DISTANCE = 1.5  # m: the first stance goal toward the valve hint
VALVE_APPROACH_YAW_TOLERANCE = math.radians(5.0)  # turn_valve refines the stance (see ``valve``)
# Where the recognisers look (keizoku.skills.recognition.SearchRegion): within 1.5 m of the hints
# (the briefing is good to a few tens of cm; a whole-map search took a wall corner for the valve).
TARGET_REGIONS = {"door": (DOOR_HINT[:2], 1.5), "valve": (VALVE_HINT[:2], 1.5)}


def _seq(name: str, *children: py_trees.behaviour.Behaviour) -> py_trees.composites.Sequence:
    return py_trees.composites.Sequence(name=name, memory=True, children=list(children))


def _looking(ctx: Any, name: str, body: py_trees.behaviour.Behaviour, point: tuple[float, float, float]):
    """``body`` while the head looks at ``point`` (the head is a resource of its own)."""
    look = ctx.skill("look_at", name=f"{name}/look", target=point, hold=True)
    return py_trees.composites.Parallel(
        name=name, policy=py_trees.common.ParallelPolicy.SuccessOnSelected(children=[body], synchronise=False),
        children=[body, look])


def door(ctx: Any) -> py_trees.behaviour.Behaviour:
    """Approach the door recognising it, open it (the skill plans its own stance), walk through."""
    approach = ctx.approach("approach_door", target="door", planner=StandOff(distance=1.0),
                            initial_goal=DOOR_APPROACH)
    # No gaze: the door is recognised on the lidar's accumulated cloud, which needs no head turn.
    return _seq("door", approach, ctx.skill("open_door", name="open_door", walk_through=1.0))


def pick_box(ctx: Any) -> py_trees.behaviour.Behaviour:
    """Approach the table recognising the box on it (checkerboard), pick the box up."""
    from keizoku.skills.carry import BoxStance

    approach = ctx.approach("approach_box", target="box", planner=BoxStance(), initial_goal=BOX_APPROACH)
    return _seq("pick_box", _looking(ctx, "approach_box_looking", approach, TABLE_HINT),
                ctx.skill("pick_up", name="pick_up", target="box"))


def place_stance(place: str) -> tuple[float, float, float]:
    x, y, _ = PLACES[place]
    yaw = math.atan2(y, 0.0) if abs(y) > 1e-6 else 0.0  # face the place from the corridor (|y| smaller)
    return x - PLACE_STANDOFF * math.cos(yaw), y - PLACE_STANDOFF * math.sin(yaw), yaw


def place_box(ctx: Any, place: str = "place_table") -> py_trees.behaviour.Behaviour:
    """Walk (over the step, planning on the remembered map: the box hides the feet) and put the box down."""
    if place not in PLACES:
        raise ValueError(f"unknown place {place!r}; known: {', '.join(PLACES)}")
    x, y, h = PLACES[place]
    stance = place_stance(place)
    # The place skill walks in itself (up to 1.5 m), so the carry may stop well short of its
    # stance: door_carry_valve seed 1 found the stance and the 0.25 m behind it blocked by a few
    # voxels in front of the table (a 0.35 m back-off planned).
    return _seq(f"place_box_{place}", ctx.skill("walk", name="carry_over_step", goal=stance, backoff=PLACE_BACKOFF),
                ctx.skill("place", name="place", at=(x, y, stance[2]), height=h))


def carry(ctx: Any, object: str = "box", place: str = "place_table") -> py_trees.behaviour.Behaviour:
    if object != "box":
        raise ValueError(f"only the box can be carried, not {object!r}")
    return _seq("carry", pick_box(ctx), place_box(ctx, place))


def valve(ctx: Any, hand: str = "right", hint: tuple[float, float, float] = VALVE_HINT) -> py_trees.behaviour.Behaviour:
    """Approach the valve (briefed at ``hint``) recognising it while walking, then turn it one full turn."""
    from keizoku.skills.turn_valve import ValveStance

    vx, vy, _ = hint
    # The approach brings the robot near the stance; turn_valve checks the stance itself and walks
    # the rest (beyond 2 cm / 2 deg). With the walk's default 2.9 deg the approach failed
    # door_carry_valve seed 0 "stopped 0.03 m and 3.1 deg from the goal after 3 plans".
    approach = ctx.approach("approach_valve", target="valve", planner=ValveStance(hand=hand),
                            initial_goal=(vx - VALVE_APPROACH_DISTANCE, vy, 0.0),
                            params={"tolerance_xy": 0.05, "tolerance_yaw": VALVE_APPROACH_YAW_TOLERANCE})
    # No gaze (the valve is recognised on the accumulated cloud); with the head turned toward the
    # valve the robot fell stepping down the step in step_valve seed 0, without it it did not.
    return _seq("valve", approach, ctx.skill("turn_valve", name="turn_valve", target="valve", turns=1.0, hand=hand))


def go_to(ctx: Any, target: str) -> py_trees.behaviour.Behaviour:
    """Approach a recognised target (door, box, valve) and stop at its stance."""
    planners = {"door": lambda: StandOff(distance=1.0), "valve": lambda: __import__(
        "keizoku.skills.turn_valve", fromlist=["ValveStance"]).ValveStance(),
                "box": lambda: __import__("keizoku.skills.carry", fromlist=["BoxStance"]).BoxStance()}
    if target not in planners:
        raise ValueError(f"no target {target!r} to go to; known: {', '.join(planners)}")
    return ctx.approach(f"go_to_{target}", target=target, planner=planners[target]())


def tasks(ctx: Any, with_box: bool = True) -> dict[str, Any]:
    """The operator's task commands for these missions (the teleop supervisor's ``build_tasks``)."""
    out = {"open door": lambda: door(ctx), "turn valve": lambda: valve(ctx),
           "go to": lambda target: go_to(ctx, target)}
    if with_box:
        out["carry"] = lambda object="box", place="place_table": carry(ctx, object, place)
    return out
