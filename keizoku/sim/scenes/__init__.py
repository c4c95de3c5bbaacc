"""Programmatic, seed-randomised worlds for the MuJoCo backend, built with ``mujoco.MjSpec``.

``build_scene(name, spec, rng)`` adds a world to a spec that already holds the robot (body tree
rooted at ``base_link`` with a free joint) and returns a :class:`SceneInfo` describing what it
built. Scenes:

``flat``
    a textured floor under a sky.
``table``
    the floor with the table and the checkerboard box 1.3 m left of the start (carrying trials).
``room``
    a 10 x 8 m room (x -2..8, y -4..4), textured walls and a 3 m ceiling.
``step``
    room + a step block (0.10-0.15 m high, 0.6 m deep, 1.2 m wide), near edge 1.5 m ahead.
``door``
    room (x -3..7) split by a wall at x = 2 with a latched, hinged door (push to open).
``valve``
    room (x -7.5..2.5) with a valve wheel on the +x wall, 1.0-1.2 m high, 2.3 m ahead.
``step_valve``
    room (x -3..4.5) with the step 1.5 m ahead and the valve on the far wall (x = 4.5).
``drc_indoor`` (default)
    the main mission in order along +x: start area, the door wall at x = 2, then a 10 x 8 m room
    with the table and box (left of the path, x = 4.5), the step across the path (x = 7), the
    ``place_table`` (right of the path, x = 9.4, y = -1.35) where the box goes, the valve on the
    far wall (x = 12) and obstacles off the path (|y| >= 1.5 or beside the tables).

Conventions (see ``parts`` for details): z up; the robot starts at the origin facing +x;
world geoms ``contype=1, conaffinity=3``; grasp sites: origin on the object's surface where the
palm's grasp point must be, **z = palm normal pointing out of the palm into the object**,
**x = the direction the fingers extend**, y = z x x. The box checkerboard is described by
``BOX_CHECKERBOARD`` (6 x 4 inner corners, 0.05 m squares, on the box's -y "front" and +z "top"
faces; board frames relative to the box body) and repeated in ``SceneInfo.params``.

Randomness comes only from ``rng`` (positions +-0.1 m, yaws +-5 deg, heights and latch angle in
their ranges, texture noise), so the same seed compiles to the same model bit for bit.
Offscreen buffers are set to at least 640 x 480; lights cast no shadows.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from .parts import (
    BOX_CHECKERBOARD,
    BOX_MASS,
    BOX_SIZE,
    BoardFace,
    Checkerboard,
    DoorLatch,
    Mechanism,
    SceneContext,
    add_door_wall,
    add_floor,
    add_lights,
    add_obstacles,
    add_room,
    add_sky,
    add_step,
    add_table,
    add_table_with_box,
    add_valve,
    room_lights,
    setup_visual,
    valve_turns,
)

__all__ = [
    "BOX_CHECKERBOARD", "BOX_MASS", "BOX_SIZE", "BoardFace", "Checkerboard", "DEFAULT_SCENE",
    "DoorLatch", "SCENES", "SceneBuilder", "SceneContext", "SceneInfo", "UnknownSceneError",
    "build_scene", "door_angle", "scene_names", "valve_turns",
]

DEFAULT_SCENE = "drc_indoor"


@dataclass(frozen=True)
class SceneInfo:
    """What a scene builder added to the spec.

    name, description: the scene and a seed-independent sentence about it.
    robot_start: (x, y, yaw) of the robot's base in the world.
    graspables: body name -> its grasp site names (frame convention in the module doc).
    objects: role -> MuJoCo name, e.g. "door_hinge"/"door_handle"/"valve" (joints),
        "door"/"door_lever"/"valve_body"/"box" (bodies), "step"/"table"/"floor" (geoms),
        "door_latch" (equality).
    mechanisms: callables ``f(model, data)`` the backend runs every physics step.
    params: the randomised (and a few fixed) values: positions [m], angles [rad], heights [m].
    checkerboard: the box's board description when the scene has the box.
    """

    name: str
    description: str
    robot_start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    graspables: dict[str, list[str]] = field(default_factory=dict)
    objects: dict[str, str] = field(default_factory=dict)
    mechanisms: tuple[Mechanism, ...] = ()
    params: dict[str, float] = field(default_factory=dict)
    checkerboard: Checkerboard | None = None


SceneBuilder = Callable[[mujoco.MjSpec, np.random.Generator], SceneInfo]


class UnknownSceneError(ValueError):
    """An unknown scene name; ``str()`` is one line listing the known scenes."""


def _finish(ctx: SceneContext, name: str, description: str,
            robot_start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> SceneInfo:
    return SceneInfo(
        name=name,
        description=description,
        robot_start=robot_start,
        graspables={k: list(v) for k, v in ctx.graspables.items()},
        objects=dict(ctx.objects),
        mechanisms=tuple(ctx.mechanisms),
        params={k: float(v) for k, v in ctx.params.items()},
        checkerboard=ctx.checkerboard,  # type: ignore[arg-type]
    )


def _room(ctx: SceneContext, x0: float, x1: float, y0: float = -4.0, y1: float = 4.0,
          height: float = 3.0, nlights: int = 2) -> None:
    add_floor(ctx, half_x=(x1 - x0) / 2 + 0.5, half_y=(y1 - y0) / 2 + 0.5,
              centre=((x0 + x1) / 2, (y0 + y1) / 2))
    add_room(ctx, x0, x1, y0, y1, height)
    add_lights(ctx, room_lights(x0, x1, y0, y1, height, nlights))


def _open_floor(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneContext:
    """A 40 x 40 m textured floor under a sky and a sun."""
    ctx = SceneContext(spec, rng)
    setup_visual(ctx)
    add_sky(ctx)
    add_floor(ctx, 20.0, 20.0)
    spec.worldbody.add_light(name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             dir=[0.3, 0.2, -1.0], castshadow=False, diffuse=[0.6, 0.6, 0.6])
    return ctx


def build_flat(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    return _finish(_open_floor(spec, rng), "flat", "a textured floor plane under a sky, nothing else")


def build_table(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    """Flat floor with the table and its box beside the start, off a long straight path (+x)."""
    ctx = _open_floor(spec, rng)
    add_table_with_box(ctx, 0.0 + ctx.jitter(0.05), 1.3 + ctx.jitter(0.05))
    return _finish(ctx, "table", "a floor with the table and the checkerboard box 1.3 m left of the start")


def build_room(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    ctx = SceneContext(spec, rng)
    setup_visual(ctx)
    _room(ctx, -2.0, 8.0)
    return _finish(ctx, "room", "a 10 x 8 x 3 m room with textured walls, floor and ceiling")


def build_step(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    ctx = SceneContext(spec, rng)
    setup_visual(ctx)
    _room(ctx, -3.0, 7.0)
    add_step(ctx, 1.5 + ctx.jitter(0.05), ctx.jitter(0.05))
    return _finish(ctx, "step", "a room with a 0.10-0.15 m step block 1.5 m ahead of the robot")


def build_door(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    ctx = SceneContext(spec, rng)
    setup_visual(ctx)
    _room(ctx, -3.0, 7.0)
    add_door_wall(ctx, 2.0 + ctx.jitter(0.05), -4.0, 4.0, 3.0, door_y=ctx.jitter(0.05))
    return _finish(ctx, "door", "a room split by a wall 2 m ahead with a latched push door "
                                "(turn the lever past the latch angle, then push)")


def build_valve(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    ctx = SceneContext(spec, rng)
    setup_visual(ctx)
    _room(ctx, -7.5, 2.5)
    add_valve(ctx, 2.5, ctx.jitter(0.05))
    return _finish(ctx, "valve", "a room with a 0.4 m valve wheel on the wall 2.3 m ahead, "
                                 "1.0-1.2 m high, axis toward the robot")


def build_step_valve(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    """The step across the path 1.5 m ahead, the valve on the wall 4.5 m ahead (mission step_valve)."""
    ctx = SceneContext(spec, rng)
    setup_visual(ctx)
    _room(ctx, -3.0, 4.5)
    add_step(ctx, 1.5 + ctx.jitter(0.05), ctx.jitter(0.05), yaw=math.radians(ctx.jitter(3.0)))
    add_valve(ctx, 4.5, ctx.jitter(0.1))
    return _finish(ctx, "step_valve", "a room with a 0.10-0.15 m step 1.5 m ahead and a valve wheel "
                                      "on the wall 4.5 m ahead")


def build_drc_indoor(spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    """Start area (x -3..2), door wall at x = 2, mission room x 2..12, y -4..4, 3 m high.

    The walking corridor |y| < 0.7 is free from the door to the valve except for the step.
    """
    ctx = SceneContext(spec, rng)
    setup_visual(ctx)
    x0, x1, y0, y1, h = -3.0, 12.0, -4.0, 4.0, 3.0
    add_floor(ctx, half_x=(x1 - x0) / 2 + 0.5, half_y=(y1 - y0) / 2 + 0.5,
              centre=((x0 + x1) / 2, (y0 + y1) / 2))
    add_room(ctx, x0, x1, y0, y1, h)
    add_lights(ctx, [(-0.5, 0.0, h - 0.3), (4.5, 1.5, h - 0.3), (8.0, -1.5, h - 0.3),
                     (11.0, 1.0, h - 0.3)])
    add_door_wall(ctx, 2.0 + ctx.jitter(0.1), y0, y1, h, door_y=ctx.jitter(0.1))
    add_table_with_box(ctx, 4.5 + ctx.jitter(0.1), 1.35 + ctx.jitter(0.1),
                       yaw=math.radians(ctx.jitter(5.0)), box_yaw=math.radians(ctx.jitter(5.0)),
                       box_offset=(ctx.jitter(0.05), ctx.jitter(0.03)))
    add_step(ctx, 7.0 + ctx.jitter(0.1), ctx.jitter(0.1), yaw=math.radians(ctx.jitter(5.0)))
    add_valve(ctx, x1, ctx.jitter(0.1))
    add_obstacles(ctx, [(-1.5, 2.6), (-1.2, -2.8), (3.4, -2.2), (6.0, 2.6), (8.8, -2.4),
                        (9.8, 2.2)])
    # Drawn last so that every earlier draw (and so the rest of the scene) is as before it existed.
    add_table(ctx, "place_table", 9.4 + ctx.jitter(0.1), -1.35 + ctx.jitter(0.1),
              yaw=math.radians(ctx.jitter(5.0)))
    return _finish(ctx, "drc_indoor",
                   "the main mission along +x: a latched door at x = 2, a table with the "
                   "checkerboard box left of the path, a step across the path, a second table "
                   "right of the path beyond the step to put the box on, a valve on the far "
                   "wall, obstacles off the path; a 10 x 8 m room behind the door")


SCENES: dict[str, SceneBuilder] = {
    "flat": build_flat,
    "table": build_table,
    "room": build_room,
    "step": build_step,
    "door": build_door,
    "valve": build_valve,
    "step_valve": build_step_valve,
    "drc_indoor": build_drc_indoor,
}


def scene_names() -> list[str]:
    return list(SCENES)


def build_scene(name: str, spec: mujoco.MjSpec, rng: np.random.Generator) -> SceneInfo:
    """Add scene ``name`` to ``spec`` (which holds the robot) with randomness from ``rng``."""
    try:
        builder = SCENES[name]
    except (KeyError, TypeError):
        raise UnknownSceneError(
            f"unknown scene {name!r}; known scenes: {', '.join(scene_names())}"
        ) from None
    return builder(spec, rng)


def door_angle(model: mujoco.MjModel, data: mujoco.MjData, info: SceneInfo) -> float:
    """The door's opening angle [rad] (0 closed, positive open away from the start side)."""
    jid = model.joint(info.objects["door_hinge"]).id
    return float(data.qpos[model.jnt_qposadr[jid]])
