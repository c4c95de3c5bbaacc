"""Object models the recognisers fit: the known geometry of the door, the valve wheel and the box.

These constants mirror ``keizoku/sim/scenes/parts.py`` (the scene's object geometry) as a
skill-side *object model*, the way a robot carries the CAD of the things it works on; the sim is
not imported. Only shapes and sizes live here: every *pose* comes from the sensors.

Target frames written to the world model (map frame, REP-103, ``Target.pose`` = x y z roll pitch yaw):

* ``door``: origin on the lever's rotation axis (the spindle) where it meets the door's near face
  (the lever itself is ``HANDLE_STANDOFF`` in front of it, toward the robot), at the lever's
  height; x = the door normal pointing away from the robot's side (the push direction), z up.
  This is the convention ``keizoku.skills.open_door`` reads (and the mission brief's "lever axis
  on the door face").
* ``door_hinge``: origin on the hinge axis (the door's far face at its hinge edge) at handle
  height, same orientation as ``door``.
* ``valve``: origin at the wheel centre (the rim's centre line), x = the wheel axis pointing into
  the wall (the direction the robot faces to work on it), z up; rim radius ``VALVE_RADIUS``
  (the measured radius is in the target's ``type``: ``valve_wheel r=0.201``, see
  :func:`target_radius`).
* ``box``: the box body frame (its centre), the box's orientation.
"""

from __future__ import annotations

import math
import re

import numpy as np

# --- door (parts.add_door_wall) -------------------------------------------------------------------
DOOR_WIDTH = 0.90  # m, panel
DOOR_HEIGHT = 2.00
DOOR_THICKNESS = 0.04
DOOR_GAP = 0.01  # hinge-side gap between the hinge axis and the panel's edge
HANDLE_STANDOFF = 0.05  # lever centre line in front of the door face
HANDLE_LEVER_LENGTH = 0.12  # spindle axis to lever tip
HANDLE_LEVER_RADIUS = 0.011
HANDLE_FROM_EDGE = 0.075  # lever axis from the panel's latch-side edge
DOOR_LATCH_GAP = 0.03  # latch-side gap between the panel and the opening's side (reveal)
#: Along the door, from the opening's latch-side reveal to the lever's axis.
HANDLE_FROM_REVEAL = DOOR_LATCH_GAP + HANDLE_FROM_EDGE  # 0.105 m
#: Along the door, from the lever's axis to the hinge axis (the lever's free end points there).
HANDLE_TO_HINGE = DOOR_GAP + DOOR_WIDTH - HANDLE_FROM_EDGE  # 0.835 m
HANDLE_HEIGHT_RANGE = (0.75, 1.3)  # m above the floor, where a lever handle is looked for

# --- valve (parts.add_valve) ----------------------------------------------------------------------
VALVE_RADIUS = 0.20  # m, rim centre line (0.4 m wheel)
VALVE_TUBE = 0.013  # m, rim tube radius
VALVE_RADIUS_TOLERANCE = 0.03  # a ring this far from the model radius is not this valve
VALVE_HEIGHT_RANGE = (0.5, 1.8)

# --- box and its checkerboard (parts.BOX_SIZE, parts.BOX_CHECKERBOARD) -----------------------------
BOX_SIZE = (0.450, 0.320, 0.350)  # x, y, z edge lengths of the box body frame [m]
BOARD_INNER = (6, 4)  # inner corners (cols, rows): cv2.findChessboardCorners pattern size
BOARD_SQUARE = 0.05  # m


def _board_rotation(x, y, z) -> np.ndarray:
    return np.array([x, y, z], dtype=float).T  # columns: the board axes in the box frame


#: Board frames in the box body frame: (name, R_box_board, p_box_board). Board frame: origin at
#: the board centre on the face, z = the face's outward normal, x along the 6-corner direction.
BOARD_FACES = (
    ("front", _board_rotation((1, 0, 0), (0, 0, 1), (0, -1, 0)), np.array([0.0, -BOX_SIZE[1] / 2, 0.0])),
    ("top", _board_rotation((1, 0, 0), (0, 1, 0), (0, 0, 1)), np.array([0.0, 0.0, BOX_SIZE[2] / 2])),
)


def board_corners(cols: int = BOARD_INNER[0], rows: int = BOARD_INNER[1], square: float = BOARD_SQUARE) -> np.ndarray:
    """Inner corners in the board frame, (rows * cols, 3), row-major (j, i): OpenCV's order."""
    i, j = np.meshgrid(np.arange(cols), np.arange(rows))
    pts = np.zeros((rows * cols, 3))
    pts[:, 0] = (i.ravel() - (cols - 1) / 2) * square
    pts[:, 1] = (j.ravel() - (rows - 1) / 2) * square
    return pts


def board_in_box(face: str) -> np.ndarray:
    """4x4 ``box <- board`` of one printed face."""
    for name, R, p in BOARD_FACES:
        if name == face:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, p
            return T
    raise KeyError(f"unknown board face {face!r}; known: {', '.join(n for n, _, _ in BOARD_FACES)}")


_RADIUS = re.compile(r"\br=([0-9.]+)")


def target_radius(target) -> float | None:
    """The measured radius a target's ``type`` carries (``valve_wheel r=0.201`` -> 0.201), else None."""
    m = _RADIUS.search(str(getattr(target, "type", target)))
    return float(m.group(1)) if m else None


def frame_from_x(x_axis: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """4x4 frame at ``origin`` with x = ``x_axis`` and z as close to up as it can be (up minus its
    x component, normalised): for a horizontal axis the rotation is a yaw only."""
    x = np.asarray(x_axis, dtype=float)
    x = x / np.linalg.norm(x)
    up = np.array([0.0, 0.0, 1.0])
    z = up - (up @ x) * x
    nz = np.linalg.norm(z)
    if nz < 1e-6:  # x vertical: any z works
        z = np.array([1.0, 0.0, 0.0]) - x[0] * x
        nz = np.linalg.norm(z)
    z /= nz
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
    T[:3, 3] = origin
    return T


def yaw_of(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])
