"""Composable scene parts: each ``add_*`` adds one piece of world to ``ctx.spec.worldbody``.

Every part takes a :class:`SceneContext` (the spec, the rng, the shared materials and what the
scene has declared so far) and draws its own random values from ``ctx.rng`` in a fixed order,
so the same seed gives the same model bit for bit.

Conventions
-----------
* World frame: z up, the robot starts at the origin facing +x (REP-103: y is its left).
* Collision: world geoms (static and movable) use ``contype=1, conaffinity=3`` so they collide
  with each other and with the robot (``contype=2, conaffinity=1``); the robot does not collide
  with itself through these bits.
* Grasp sites (``SceneInfo.graspables``): a site's frame is where the palm frame must be at the
  grasp. Origin: the palm's grasp point, on the object's surface. **z**: the palm normal, pointing
  out of the palm into the object (the approach direction). **x**: the direction the fingers
  extend. **y** = z x x. Tolerances (2 cm, 10 deg) are the grasp model's business.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from .textures import Materials, cube_face_coords, noise_rgb, PALETTES

WORLD_CONTYPE = 1
WORLD_CONAFFINITY = 3
FLOOR_FRICTION = (1.0, 0.005, 0.0001)

Mechanism = Callable[[mujoco.MjModel, mujoco.MjData], None]


# ------------------------------------------------------------------------------------------
# small geometry helpers
# ------------------------------------------------------------------------------------------
def quat_from_axes(x: Sequence[float], y: Sequence[float], z: Sequence[float]) -> list[float]:
    """Quaternion (w, x, y, z) of the rotation whose columns are the frame axes x, y, z."""
    mat = np.column_stack([x, y, z]).astype(np.float64)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.flatten())
    return [float(v) for v in q]


def quat_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


def rot2(yaw: float, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x - s * y, s * x + c * y


@dataclass
class SceneContext:
    """What the parts share while a scene is built; frozen into ``SceneInfo`` at the end."""

    spec: mujoco.MjSpec
    rng: np.random.Generator
    materials: Materials = field(init=False)
    graspables: dict[str, list[str]] = field(default_factory=dict)
    objects: dict[str, str] = field(default_factory=dict)
    mechanisms: list[Mechanism] = field(default_factory=list)
    params: dict[str, float] = field(default_factory=dict)
    checkerboard: object | None = None

    def __post_init__(self) -> None:
        self.materials = Materials(self.spec, self.rng)

    def jitter(self, amplitude: float) -> float:
        """A uniform perturbation in [-amplitude, amplitude]."""
        return float(self.rng.uniform(-amplitude, amplitude))

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))


def _world_geom(body: mujoco.MjsBody, **kw) -> mujoco.MjsGeom:
    kw.setdefault("contype", WORLD_CONTYPE)
    kw.setdefault("conaffinity", WORLD_CONAFFINITY)
    return body.add_geom(**kw)


def _box(body, name, half, pos, material=None, quat=None, rgba=None, **kw):
    g = _world_geom(
        body, name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), **kw
    )
    if quat is not None:
        g.quat = list(quat)
    if material is not None:
        g.material = material
    if rgba is not None:
        g.rgba = list(rgba)
    return g


# ------------------------------------------------------------------------------------------
# rendering defaults, lights, floor, rooms
# ------------------------------------------------------------------------------------------
def setup_visual(ctx: SceneContext, width: int = 640, height: int = 480) -> None:
    """Offscreen buffer at least ``width`` x ``height``; soft headlight (no shadows anywhere).

    Also turns ``compiler.discardvisual`` off: the robot URDF sets it (its <visual> elements are
    dropped at parse time), and left on, the compiler would discard every scene texture and
    material as "visual only".
    """
    ctx.spec.compiler.discardvisual = False
    # Software (Mesa llvmpipe) rendering cost, drc_indoor at 640x320 measured here: 4x MSAA
    # (MuJoCo's default offsamples) and 28x16-facet primitives cost about 2.5x; sensor images
    # need neither.
    q = ctx.spec.visual.quality
    q.offsamples = 0
    q.numslices = 16
    q.numstacks = 8
    g = ctx.spec.visual.global_
    g.offwidth = max(int(g.offwidth), width)
    g.offheight = max(int(g.offheight), height)
    hl = ctx.spec.visual.headlight
    hl.ambient = [0.30, 0.30, 0.30]
    hl.diffuse = [0.25, 0.25, 0.25]
    hl.specular = [0.0, 0.0, 0.0]


def add_lights(ctx: SceneContext, points: Sequence[tuple[float, float, float]]) -> None:
    """Point lights without shadows (sensor images are rendered with shadows off anyway)."""
    for i, p in enumerate(points):
        ctx.spec.worldbody.add_light(
            name=f"light_{i}",
            type=mujoco.mjtLightType.mjLIGHT_POINT,
            pos=list(p),
            castshadow=False,
            diffuse=[0.40, 0.40, 0.38],
            specular=[0.05, 0.05, 0.05],
            ambient=[0.0, 0.0, 0.0],
        )


def add_sky(ctx: SceneContext) -> None:
    """A gradient skybox so an open scene has no empty pixels."""
    ctx.spec.add_texture(
        name="tex_sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.55, 0.70, 0.90],
        rgb2=[0.95, 0.95, 1.0],
        width=128,
        height=768,
    )


def add_floor(ctx: SceneContext, half_x: float = 15.0, half_y: float = 15.0,
              centre: tuple[float, float] = (0.0, 0.0)) -> str:
    """A textured floor plane at z = 0 (collides as a half-space; size only limits drawing)."""
    _world_geom(
        ctx.spec.worldbody,
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[half_x, half_y, 1.0],  # grid spacing 1 m: fewer quads to draw
        pos=[centre[0], centre[1], 0.0],
        friction=list(FLOOR_FRICTION),
        material=ctx.materials.plane("floor"),
    )
    ctx.objects["floor"] = "floor"
    return "floor"


def add_wall(ctx: SceneContext, name: str, p0: tuple[float, float], p1: tuple[float, float],
             height: float, thickness: float = 0.2, z0: float = 0.0, offset: float = 0.0) -> str:
    """A straight wall box from p0 to p1 (centre line shifted by ``offset`` to its left)."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    length = math.hypot(dx, dy)
    yaw = math.atan2(dy, dx)
    nx, ny = -math.sin(yaw), math.cos(yaw)
    cx = 0.5 * (p0[0] + p1[0]) + offset * nx
    cy = 0.5 * (p0[1] + p1[1]) + offset * ny
    # a box along x rotated by yaw: its big faces are +-y faces: texrepeat (length, height)
    _box(
        ctx.spec.worldbody, name, (length / 2, thickness / 2, height / 2),
        (cx, cy, z0 + height / 2), quat=quat_yaw(yaw),
        material=ctx.materials.box_faces("wall", length, height),
    )
    return name


def add_room(ctx: SceneContext, x0: float, x1: float, y0: float, y1: float,
             height: float = 3.0, ceiling: bool = True, prefix: str = "room") -> None:
    """Four textured walls around [x0, x1] x [y0, y1] (inner faces on those lines) + ceiling."""
    t = 0.2
    ext = t  # walls overlap at the corners so no gap shows
    add_wall(ctx, f"{prefix}_wall_south", (x0 - ext, y0), (x1 + ext, y0), height, t, offset=-t / 2)
    add_wall(ctx, f"{prefix}_wall_north", (x1 + ext, y1), (x0 - ext, y1), height, t, offset=-t / 2)
    add_wall(ctx, f"{prefix}_wall_west", (x0, y1), (x0, y0), height, t, offset=-t / 2)
    add_wall(ctx, f"{prefix}_wall_east", (x1, y0), (x1, y1), height, t, offset=-t / 2)
    if ceiling:
        lx, ly = x1 - x0 + 2 * ext, y1 - y0 + 2 * ext
        _box(
            ctx.spec.worldbody, f"{prefix}_ceiling", (lx / 2, ly / 2, t / 2),
            (0.5 * (x0 + x1), 0.5 * (y0 + y1), height + t / 2),
            material=ctx.materials.box_faces("ceiling", lx, ly),
        )
    ctx.params[f"{prefix}_x0"], ctx.params[f"{prefix}_x1"] = x0, x1
    ctx.params[f"{prefix}_y0"], ctx.params[f"{prefix}_y1"] = y0, y1
    ctx.params[f"{prefix}_height"] = height


def room_lights(x0: float, x1: float, y0: float, y1: float, height: float,
                nx: int, ny: int = 1) -> list[tuple[float, float, float]]:
    xs = [x0 + (x1 - x0) * (i + 0.5) / nx for i in range(nx)]
    ys = [y0 + (y1 - y0) * (j + 0.5) / ny for j in range(ny)]
    return [(x, y, height - 0.3) for x in xs for y in ys]


# ------------------------------------------------------------------------------------------
# door with lever handle and latch
# ------------------------------------------------------------------------------------------
DOOR_WIDTH = 0.90
DOOR_HEIGHT = 2.00
DOOR_THICKNESS = 0.04
DOOR_WALL_THICKNESS = 0.12
DOOR_OPENING_WIDTH = 0.94
DOOR_OPENING_HEIGHT = 2.05
DOOR_MAX_OPEN_DEG = 100.0
DOOR_OPEN_THRESHOLD_DEG = 2.0  # the latch can only catch a door closer than this
HANDLE_MAX_DEG = 70.0
HANDLE_LEVER_LENGTH = 0.12
HANDLE_STANDOFF = 0.05  # lever axis to door face
HANDLE_STIFFNESS = 2.0  # N m / rad: the return spring (about 2 N m at the latch angle)
HANDLE_SPRINGREF = -0.3  # rad: preload, holds the lever on its stop against its own weight


class DoorLatch:
    """The door latch, a mechanism the backend calls once per physics step.

    The equality constraint ``eq`` (type joint, one joint: ``hinge = eq_data[0]``, inactive in
    ``model.eq_active0``) is switched on while the lever handle is below ``latch_angle`` *and* the
    door is closer than ``open_threshold``; otherwise off. When it switches on, the door is held
    at its current angle; while on, the held angle follows the door only when it closes further
    (a ratchet, slow because the constraint is two-sided: a door closing under its own swing
    latches where it passes 2 deg; a latched door cannot be pushed open).

    The held angle lives in ``model.eq_data`` (it is re-set whenever the latch engages, so a
    reset ``MjData`` never sees a stale value); do not share one model between MjData that
    are stepped concurrently.
    """

    def __init__(self, hinge: str, handle: str, eq: str, latch_angle: float,
                 open_threshold: float = math.radians(DOOR_OPEN_THRESHOLD_DEG)):
        self.hinge, self.handle, self.eq = hinge, handle, eq
        self.latch_angle = float(latch_angle)
        self.open_threshold = float(open_threshold)
        self._model: mujoco.MjModel | None = None
        self._qd = self._qh = self._eq = -1

    def _resolve(self, model: mujoco.MjModel) -> None:
        self._qd = int(model.jnt_qposadr[model.joint(self.hinge).id])
        self._qh = int(model.jnt_qposadr[model.joint(self.handle).id])
        self._eq = int(model.equality(self.eq).id)
        self._model = model

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        if model is not self._model:
            self._resolve(model)
        q_door = float(data.qpos[self._qd])
        engage = float(data.qpos[self._qh]) < self.latch_angle and q_door < self.open_threshold
        eq = self._eq
        if engage:
            if not data.eq_active[eq]:
                model.eq_data[eq, 0] = q_door
                data.eq_active[eq] = 1
            elif q_door < model.eq_data[eq, 0]:
                model.eq_data[eq, 0] = q_door
        elif data.eq_active[eq]:
            data.eq_active[eq] = 0

    def latched(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        if model is not self._model:
            self._resolve(model)
        return bool(data.eq_active[self._eq])


def add_door_wall(ctx: SceneContext, x: float, y0: float, y1: float, height: float,
                  door_y: float = 0.0, prefix: str = "door") -> DoorLatch:
    """A wall across the room at ``x`` (spanning y0..y1) with a doorway and a latched door.

    The door (``DOOR_WIDTH`` x ``DOOR_HEIGHT`` x ``DOOR_THICKNESS``) hangs on a vertical hinge on
    its +y edge at the far (+x) face of the wall and swings away from a robot coming along +x
    (push to open), 0..100 deg. The lever handle (on both faces, one spindle) is near the -y
    edge at about 1 m; turning it pushes the lever's free end (pointing at the hinge) down,
    0..70 deg, against a return spring. The door opens only once the handle passes the latch
    angle (35-45 deg from the rng).
    """
    spec = ctx.spec
    wb = spec.worldbody
    T = DOOR_WALL_THICKNESS
    half_open = DOOR_OPENING_WIDTH / 2
    latch_angle = math.radians(ctx.uniform(35.0, 45.0))
    handle_z = 1.0 + ctx.jitter(0.03)

    # wall: two side pieces and a lintel
    add_wall(ctx, f"{prefix}_wall_right", (x, y0), (x, door_y - half_open), height, T)
    add_wall(ctx, f"{prefix}_wall_left", (x, door_y + half_open), (x, y1), height, T)
    lintel_h = height - DOOR_OPENING_HEIGHT
    add_wall(ctx, f"{prefix}_wall_lintel", (x, door_y - half_open), (x, door_y + half_open),
             lintel_h, T, z0=DOOR_OPENING_HEIGHT)

    # door: body frame at the hinge axis, on the far face of the wall at the opening's +y edge
    hinge_xy = (x + T / 2, door_y + half_open)
    door = wb.add_body(name=prefix, pos=[hinge_xy[0], hinge_xy[1], 0.0])
    hinge = door.add_joint(
        name=f"{prefix}_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE, range=[0.0, math.radians(DOOR_MAX_OPEN_DEG)],
        damping=2.0, frictionloss=0.2, armature=0.05,
    )
    gap = 0.01
    W, H, D = DOOR_WIDTH, DOOR_HEIGHT, DOOR_THICKNESS
    panel_c = (-D / 2, -(gap + W / 2), 0.01 + H / 2)
    _box(door, f"{prefix}_panel", (D / 2, W / 2, H / 2), panel_c, mass=15.0,
         material=ctx.materials.box_faces("door", W, H, tile_m=1.5))
    # handle pivot (door frame), roses on both faces
    piv = (-D / 2, -(gap + W) + 0.075, handle_z)
    for side, sx in (("near", -1.0), ("far", 1.0)):
        _world_geom(door, name=f"{prefix}_rose_{side}", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                    size=[0.03, 0.006, 0], mass=0.1, rgba=[0.7, 0.7, 0.72, 1],
                    pos=[piv[0] + sx * (D / 2 + 0.006), piv[1], piv[2]],
                    quat=quat_from_axes((0, 1, 0), (0, 0, 1), (1, 0, 0)))
    lever = door.add_body(name=f"{prefix}_lever", pos=list(piv))
    handle = lever.add_joint(
        name=f"{prefix}_handle", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[-1, 0, 0],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE, range=[0.0, math.radians(HANDLE_MAX_DEG)],
        stiffness=[HANDLE_STIFFNESS, 0.0, 0.0], springref=HANDLE_SPRINGREF, damping=0.06,
        armature=0.002,
    )
    metal = [0.78, 0.78, 0.80, 1.0]
    a = D / 2 + HANDLE_STANDOFF  # lever axis distance from the door's mid-plane
    r = 0.011
    _world_geom(lever, name=f"{prefix}_spindle", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[-a, 0, 0, a, 0, 0], size=[0.009, 0, 0], mass=0.1, rgba=metal)
    sites = []
    for side, sx in (("near", -1.0), ("far", 1.0)):
        _world_geom(lever, name=f"{prefix}_lever_{side}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                    fromto=[sx * a, 0, 0, sx * a, HANDLE_LEVER_LENGTH, 0], size=[r, 0, 0],
                    mass=0.15, rgba=metal)
        # palm on the lever's face toward the person, palm normal into the door, fingers down
        z = (-sx, 0.0, 0.0)
        xs = (0.0, 0.0, -1.0)
        ys = tuple(np.cross(z, xs))
        name = f"{prefix}_lever_grip_{side}"
        lever.add_site(name=name, pos=[sx * (a + r), 0.08, 0.0], quat=quat_from_axes(xs, ys, z),
                       size=[0.01, 0, 0], rgba=[0, 1, 0, 0.0])
        sites.append(name)

    eq = spec.add_equality(
        name=f"{prefix}_latch", type=mujoco.mjtEq.mjEQ_JOINT, objtype=mujoco.mjtObj.mjOBJ_JOINT,
        name1=hinge.name, active=False,
    )
    eq.data = np.zeros_like(np.asarray(eq.data))
    eq.solref = [0.005, 1.0]
    eq.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]

    latch = DoorLatch(hinge.name, handle.name, eq.name, latch_angle)
    ctx.mechanisms.append(latch)
    ctx.graspables[lever.name] = sites
    ctx.objects.update({
        "door": door.name, "door_hinge": hinge.name, "door_handle": handle.name,
        "door_lever": lever.name, "door_latch": eq.name, "door_panel": f"{prefix}_panel",
    })
    ctx.params.update({
        "door_x": float(x), "door_y": float(door_y), "door_latch_angle": latch_angle,
        "door_handle_height": handle_z, "door_width": W, "door_height": H,
        "door_hinge_x": hinge_xy[0], "door_hinge_y": hinge_xy[1],
    })
    return latch


# ------------------------------------------------------------------------------------------
# valve wheel
# ------------------------------------------------------------------------------------------
VALVE_RADIUS = 0.20  # rim centre line (0.4 m diameter)
VALVE_TUBE = 0.013
VALVE_FRICTIONLOSS = 3.0  # N m: about 15 N tangential at the rim before it moves
VALVE_DAMPING = 1.0  # N m s / rad


def add_valve(ctx: SceneContext, wall_x: float, y: float, facing_yaw: float = math.pi,
              stem: float = 0.22, prefix: str = "valve") -> str:
    """A valve wheel on a wall whose face is at ``wall_x`` (for ``facing_yaw`` = pi).

    The wheel's axis is horizontal, pointing out of the wall at ``facing_yaw`` (pi: toward -x,
    at a robot coming along +x). The body frame ``valve`` has z = that axis, x = up; the hinge
    ``valve`` turns about z, unbounded, with ``frictionloss`` and damping: a positive angle is
    counter-clockwise as seen by the robot facing it; ``valve_turns`` = angle / 2 pi.
    Centre height is 1.0-1.2 m (rng). Grasp sites every 30 deg on the rim's front surface.
    """
    wb = ctx.spec.worldbody
    height = ctx.uniform(1.0, 1.2)
    axis = np.array([math.cos(facing_yaw), math.sin(facing_yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    yb = np.cross(axis, up)
    # wall face point below the wheel: for facing_yaw = pi the wall face is the plane x = wall_x
    centre = np.array([wall_x, y, height]) + axis * stem
    metal = [0.35, 0.36, 0.38, 1.0]
    _world_geom(wb, name=f"{prefix}_stem", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                fromto=list(np.r_[centre - axis * (stem + 0.02), centre - axis * 0.045]),
                size=[0.025, 0, 0], rgba=metal)
    _world_geom(wb, name=f"{prefix}_flange", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                fromto=list(np.r_[centre - axis * (stem + 0.02), centre - axis * (stem - 0.02)]),
                size=[0.07, 0, 0], rgba=metal)
    body = wb.add_body(name=prefix, pos=list(centre), quat=quat_from_axes(up, yb, axis))
    joint = body.add_joint(
        name=prefix, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
        limited=mujoco.mjtLimited.mjLIMITED_FALSE,
        frictionloss=VALVE_FRICTIONLOSS, damping=VALVE_DAMPING, armature=0.01,
    )
    joint.solref_friction = [0.005, 1.0]  # stiffer dry friction: little creep below the limit
    red = [0.75, 0.12, 0.10, 1.0]
    R, r = VALVE_RADIUS, VALVE_TUBE
    _world_geom(body, name=f"{prefix}_hub", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[0.035, 0.03, 0], pos=[0, 0, 0], mass=0.3, rgba=metal)
    n_rim = 24
    for k in range(n_rim):
        a0, a1 = 2 * math.pi * k / n_rim, 2 * math.pi * (k + 1) / n_rim
        _world_geom(body, name=f"{prefix}_rim_{k:02d}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                    fromto=[R * math.cos(a0), R * math.sin(a0), 0,
                            R * math.cos(a1), R * math.sin(a1), 0],
                    size=[r, 0, 0], mass=1.2 / n_rim, rgba=red)
    phase = ctx.uniform(0.0, 2 * math.pi / 3)
    for k in range(3):
        a = phase + 2 * math.pi * k / 3
        _world_geom(body, name=f"{prefix}_spoke_{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                    fromto=[0.03 * math.cos(a), 0.03 * math.sin(a), 0,
                            (R - r) * math.cos(a), (R - r) * math.sin(a), 0],
                    size=[0.009, 0, 0], mass=0.1, rgba=red)
    sites = []
    for k in range(12):
        phi = math.radians(30 * k)
        xs = (math.cos(phi), math.sin(phi), 0.0)  # fingers radially outward over the rim
        zs = (0.0, 0.0, -1.0)  # palm normal into the wheel (toward the wall)
        ys = tuple(np.cross(zs, xs))
        name = f"{prefix}_rim_grip_{30 * k:03d}"
        body.add_site(name=name, pos=[R * math.cos(phi), R * math.sin(phi), r],
                      quat=quat_from_axes(xs, ys, zs), size=[0.01, 0, 0], rgba=[0, 1, 0, 0.0])
        sites.append(name)
    ctx.graspables[body.name] = sites
    ctx.objects.update({"valve": joint.name, "valve_body": body.name})
    ctx.params.update({
        "valve_x": float(centre[0]), "valve_y": float(centre[1]), "valve_height": height,
        "valve_radius": R, "valve_frictionloss": VALVE_FRICTIONLOSS,
        "valve_facing_yaw": float(facing_yaw),
    })
    return body.name


def valve_turns(model: mujoco.MjModel, data: mujoco.MjData, info) -> float:
    """The valve's turn count: joint angle / 2 pi (positive: counter-clockwise seen from the
    front, i.e. by a robot facing the wheel)."""
    jid = model.joint(info.objects["valve"]).id
    return float(data.qpos[model.jnt_qposadr[jid]]) / (2.0 * math.pi)


# ------------------------------------------------------------------------------------------
# table and checkerboard box
# ------------------------------------------------------------------------------------------
BOX_SIZE = (0.450, 0.320, 0.350)  # x, y, z [m] of the box body frame
BOX_MASS = 4.0
BOX_FRICTION = (0.8, 0.005, 0.0001)
BOX_TEX_PX = 512  # cube face texels: about 0.9 mm per texel on the 0.45 m edge


@dataclass(frozen=True)
class BoardFace:
    """One printed checkerboard: its frame in the box body frame.

    Board frame: origin at the board's centre on the face surface, z = the face's outward
    normal, x along the board's ``inner_cols`` direction, y = z x x. Inner corner (i, j),
    i = 0..inner_cols-1, j = 0..inner_rows-1, lies at ((i - (inner_cols-1)/2) s,
    (j - (inner_rows-1)/2) s, 0) in the board frame.
    """

    face: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]  # w, x, y, z

    def rotation(self) -> np.ndarray:
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, np.asarray(self.quat, float))
        return m.reshape(3, 3)


@dataclass(frozen=True)
class Checkerboard:
    """The box's checkerboard pattern, for ``cv2.findChessboardCorners(img, (inner_cols,
    inner_rows))``.

    (inner_cols + 1) x (inner_rows + 1) squares of ``square`` metres with a white margin of at
    least ``margin`` around it; all four corner squares are black, so the pattern looks the
    same turned by 180 deg: OpenCV's corner order is ambiguous up to that turn (use the box's
    upright pose to resolve it). Boards on the box's -y face ("front", toward the robot's
    approach in ``drc_indoor``) and +z face ("top").
    """

    inner_cols: int
    inner_rows: int
    square: float
    margin: float
    faces: tuple[BoardFace, ...]

    def face(self, name: str) -> BoardFace:
        for f in self.faces:
            if f.face == name:
                return f
        raise KeyError(name)

    def corners_board(self) -> np.ndarray:
        """Inner corners in the board frame, (inner_rows * inner_cols, 3), row-major (j, i)."""
        i, j = np.meshgrid(np.arange(self.inner_cols), np.arange(self.inner_rows))
        pts = np.zeros((self.inner_rows * self.inner_cols, 3))
        pts[:, 0] = (i.ravel() - (self.inner_cols - 1) / 2) * self.square
        pts[:, 1] = (j.ravel() - (self.inner_rows - 1) / 2) * self.square
        return pts

    def corners_box(self, face: str) -> np.ndarray:
        """Inner corners of board ``face`` in the box body frame."""
        f = self.face(face)
        return self.corners_board() @ f.rotation().T + np.asarray(f.pos)


def _make_checkerboard() -> Checkerboard:
    hx, hy, hz = (s / 2 for s in BOX_SIZE)
    front = BoardFace("front", (0.0, -hy, 0.0),
                      tuple(quat_from_axes((1, 0, 0), (0, 0, 1), (0, -1, 0))))
    top = BoardFace("top", (0.0, 0.0, hz),
                    tuple(quat_from_axes((1, 0, 0), (0, 1, 0), (0, 0, 1))))
    return Checkerboard(inner_cols=6, inner_rows=4, square=0.05, margin=0.035, faces=(front, top))


BOX_CHECKERBOARD = _make_checkerboard()


def box_cube_image(rng: np.random.Generator, board: Checkerboard = BOX_CHECKERBOARD,
                   px: int = BOX_TEX_PX) -> np.ndarray:
    """The box's cube texture (6 px, px, 3): cardboard noise, boards painted in box coordinates."""
    half = tuple(s / 2 for s in BOX_SIZE)
    p = PALETTES["cardboard"]
    img = noise_rgb(rng, (6 * px, px), p.dark, p.light, p.contrast)
    face_of = {"front": 3, "top": 4}  # cube face index (see textures.CUBE_FACE_AXES)
    nc, nr, s = board.inner_cols + 1, board.inner_rows + 1, board.square
    for bf in board.faces:
        f = face_of[bf.face]
        pts = cube_face_coords(f, half, px) - np.asarray(bf.pos)
        uv = pts @ bf.rotation()  # board-frame coordinates of every texel
        u, v = uv[..., 0], uv[..., 1]
        inside = (np.abs(u) < nc * s / 2) & (np.abs(v) < nr * s / 2)
        cell = np.floor(u / s + nc / 2).astype(int) + np.floor(v / s + nr / 2).astype(int)
        face = np.full((px, px, 3), 242, np.uint8)  # white margin fills the face
        face[inside & (cell % 2 == 0)] = 18
        img[f * px:(f + 1) * px] = face
    return img


def add_table(ctx: SceneContext, name: str, x: float, y: float, yaw: float = 0.0,
              top: tuple[float, float] = (0.80, 0.60)) -> float:
    """A four-legged table (top ``top`` metres, 0.72-0.78 m high from the rng); returns its height.

    Geoms ``name`` (the top) and ``name_leg_k``; params ``name_x``, ``name_y``, ``name_yaw``,
    ``name_height``.
    """
    wb = ctx.spec.worldbody
    h = ctx.uniform(0.72, 0.78)
    tt = 0.04
    q = quat_yaw(yaw)
    _box(wb, name, (top[0] / 2, top[1] / 2, tt / 2), (x, y, h - tt / 2), quat=q,
         material=ctx.materials.box_faces("wood", top[0], top[1], tile_m=1.0),
         friction=[0.9, 0.005, 0.0001])
    leg = 0.025
    for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        lx, ly = rot2(yaw, sx * (top[0] / 2 - 0.05), sy * (top[1] / 2 - 0.05))
        _box(wb, f"{name}_leg_{k}", (leg, leg, (h - tt) / 2), (x + lx, y + ly, (h - tt) / 2),
             quat=q, material=ctx.materials.cube("wood"))
    ctx.objects[name] = name
    ctx.params.update({f"{name}_x": float(x), f"{name}_y": float(y), f"{name}_yaw": float(yaw),
                       f"{name}_height": h})
    return h


def add_table_with_box(ctx: SceneContext, x: float, y: float, yaw: float = 0.0,
                       top: tuple[float, float] = (0.80, 0.60), box_yaw: float = 0.0,
                       box_offset: tuple[float, float] = (0.0, 0.0)) -> str:
    """A table (``add_table``, named ``table``) with the checkerboard box on it.

    The box body ``box`` (free joint, ``BOX_SIZE``, ``BOX_MASS``) stands at the table centre
    plus ``box_offset`` (table frame), turned by ``box_yaw`` relative to the table; its board
    face ("front", box -y) faces the table's -y side. Grasp sites: ``box_grasp_left`` on the
    -x face and ``box_grasp_right`` on the +x face, at mid-height, palm normals into the box,
    fingers along +y (away from a robot facing the front board): a two-hand squeeze.
    """
    wb = ctx.spec.worldbody
    h = add_table(ctx, "table", x, y, yaw, top)

    hx, hy, hz = (s / 2 for s in BOX_SIZE)
    ox, oy = rot2(yaw, *box_offset)
    byaw = yaw + box_yaw
    box = wb.add_body(name="box", pos=[x + ox, y + oy, h + hz + 0.001], quat=quat_yaw(byaw))
    box.add_freejoint(name="box_free")
    mat = ctx.materials.custom_cube("box", box_cube_image(ctx.rng), specular=0.02)
    _box(box, "box_geom", (hx, hy, hz), (0, 0, 0), material=mat, mass=BOX_MASS,
         friction=list(BOX_FRICTION))
    sites = []
    for name, sx in (("box_grasp_left", -1.0), ("box_grasp_right", 1.0)):
        zs = (-sx, 0.0, 0.0)
        xs = (0.0, 1.0, 0.0)
        ys = tuple(np.cross(zs, xs))
        box.add_site(name=name, pos=[sx * hx, 0.0, 0.0], quat=quat_from_axes(xs, ys, zs),
                     size=[0.01, 0, 0], rgba=[0, 1, 0, 0.0])
        sites.append(name)
    ctx.graspables["box"] = sites
    ctx.checkerboard = BOX_CHECKERBOARD
    ctx.objects.update({"box": "box", "box_geom": "box_geom", "box_joint": "box_free"})
    b = BOX_CHECKERBOARD
    ctx.params.update({
        "box_x": float(x + ox), "box_y": float(y + oy), "box_yaw": float(byaw),
        "box_mass": BOX_MASS, "box_size_x": BOX_SIZE[0], "box_size_y": BOX_SIZE[1],
        "box_size_z": BOX_SIZE[2], "board_inner_cols": float(b.inner_cols),
        "board_inner_rows": float(b.inner_rows), "board_square": b.square,
    })
    return "box"


# ------------------------------------------------------------------------------------------
# step block, obstacles
# ------------------------------------------------------------------------------------------
STEP_DEPTH = 0.60
STEP_WIDTH = 1.20


def add_step(ctx: SceneContext, near_x: float, y: float = 0.0, yaw: float = 0.0) -> str:
    """A step block 0.10-0.15 m high (rng), ``STEP_DEPTH`` deep along the path (+x), ``STEP_WIDTH``
    wide, its near edge centre at (``near_x``, ``y``), turned by ``yaw``."""
    h = ctx.uniform(0.10, 0.15)
    cx, cy = rot2(yaw, STEP_DEPTH / 2, 0.0)
    _box(ctx.spec.worldbody, "step", (STEP_DEPTH / 2, STEP_WIDTH / 2, h / 2),
         (near_x + cx, y + cy, h / 2), quat=quat_yaw(yaw), material=ctx.materials.cube("concrete"),
         friction=list(FLOOR_FRICTION))
    ctx.objects["step"] = "step"
    ctx.params.update({"step_height": h, "step_x": float(near_x), "step_y": float(y),
                       "step_yaw": float(yaw), "step_depth": STEP_DEPTH, "step_width": STEP_WIDTH})
    return "step"


def add_obstacles(ctx: SceneContext, spots: Sequence[tuple[float, float]],
                  jitter: float = 0.1) -> list[str]:
    """Static boxes and cylinders (kind and size from the rng) at ``spots`` +- ``jitter``."""
    names = []
    for k, (x, y) in enumerate(spots):
        x += ctx.jitter(jitter)
        y += ctx.jitter(jitter)
        kind = int(ctx.rng.integers(2))
        h = ctx.uniform(0.4, 1.2)
        mat = ctx.materials.cube("obstacle" if k % 2 == 0 else "obstacle2")
        name = f"obstacle_{k}"
        if kind == 0:
            half = (ctx.uniform(0.15, 0.3), ctx.uniform(0.15, 0.3), h / 2)
            _box(ctx.spec.worldbody, name, half, (x, y, h / 2),
                 quat=quat_yaw(ctx.uniform(-math.pi, math.pi)), material=mat)
        else:
            _world_geom(ctx.spec.worldbody, name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                        size=[ctx.uniform(0.12, 0.25), h / 2, 0], pos=[x, y, h / 2], material=mat)
        ctx.objects[name] = name
        names.append(name)
    return names
