"""Footsteps: where a sole lands (its centre and yaw, on the ground at height z).

A ``Footstep`` is the pose of the sole frame (``left_foot`` / ``right_foot`` of the URDF) in the
gait frame, the controller's own odometry frame (x forward, z up; it starts at the robot's feet).
Skills plan in the map frame and convert through the localization estimate (``gait_from_map``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable, Sequence

import numpy as np

SIDES = ("left", "right")


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Footstep:
    """A sole landing pose: ``side`` ("left"/"right"), position [m] and yaw [rad]."""

    side: str
    x: float
    y: float
    yaw: float
    z: float = 0.0

    def __post_init__(self):
        if self.side not in SIDES:
            raise ValueError(f"footstep side must be 'left' or 'right', not {self.side!r}")
        if not all(math.isfinite(v) for v in (self.x, self.y, self.yaw, self.z)):
            raise ValueError(f"footstep {self} has a non-finite coordinate")

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = [self.x, self.y, self.z]
        return T

    @staticmethod
    def from_matrix(side: str, T: np.ndarray) -> "Footstep":
        return Footstep(side, float(T[0, 3]), float(T[1, 3]), math.atan2(T[1, 0], T[0, 0]), float(T[2, 3]))

    def moved(self, dx: float = 0.0, dy: float = 0.0, dyaw: float = 0.0, dz: float = 0.0) -> "Footstep":
        return replace(self, x=self.x + dx, y=self.y + dy, yaw=wrap_angle(self.yaw + dyaw), z=self.z + dz)


def other(side: str) -> str:
    return "right" if side == "left" else "left"


def transform_footsteps(footsteps: Iterable[Footstep], T: np.ndarray) -> list[Footstep]:
    """Apply the planar rigid transform ``T`` (4x4, yaw + translation) to each footstep."""
    return [Footstep.from_matrix(f.side, T @ f.matrix) for f in footsteps]


def footsteps_towards(left: Footstep, right: Footstep, goal_x: float, goal_y: float, goal_yaw: float,
                      step_length: float = 0.2, step_width: float = 0.2, max_turn: float = 0.25,
                      max_side: float = 0.1, first: str | None = None) -> list[Footstep]:
    """A straight-line footstep sequence from the current feet to a goal pose of the feet's midpoint.

    The midpoint walks along the line to the goal, turning evenly, and ends with both feet beside
    each other at the goal (``step_width`` apart). Turning and sideways walking are bounded per
    step (``max_turn`` rad, ``max_side`` m). This is the flat-floor primitive that the ``walk``
    skill's planner refines on the heightmap.
    """
    mid = np.array([(left.x + right.x) / 2, (left.y + right.y) / 2])
    yaw0 = math.atan2(math.sin(left.yaw) + math.sin(right.yaw), math.cos(left.yaw) + math.cos(right.yaw))
    goal = np.array([goal_x, goal_y])
    d = goal - mid
    c, s = math.cos(yaw0), math.sin(yaw0)
    fwd, side_d = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    dyaw = wrap_angle(goal_yaw - yaw0)
    n = max(int(math.ceil(abs(fwd) / step_length)), int(math.ceil(abs(side_d) / max_side)),
            int(math.ceil(abs(dyaw) / max_turn)), 1)
    if first is None:
        # Lead with the foot on the side we move or turn toward, so the feet do not cross.
        lateral = side_d if abs(side_d) > 1e-3 else dyaw
        first = "left" if lateral >= 0 else "right"
    steps: list[Footstep] = []
    side = first
    for i in range(1, n + 1):
        a = i / n
        p = mid + a * d
        yaw = wrap_angle(yaw0 + a * dyaw)
        off = step_width / 2 * (1 if side == "left" else -1)
        steps.append(Footstep(side, p[0] - math.sin(yaw) * off, p[1] + math.cos(yaw) * off, yaw))
        side = other(side)
    # Finish with the other foot beside the last one.
    last = steps[-1]
    off = step_width * (1 if side == "left" else -1)
    steps.append(Footstep(side, last.x - math.sin(last.yaw) * off, last.y + math.cos(last.yaw) * off, last.yaw))
    return steps


def validate_sequence(footsteps: Sequence[Footstep], max_step: float = 0.45,
                      max_height: float = 0.2) -> None:
    """Refuse sequences a JAXON-class biped cannot walk: same foot twice, huge steps."""
    for a, b in zip(footsteps, footsteps[1:]):
        if a.side == b.side:
            raise ValueError(f"footsteps must alternate sides; two {a.side} steps in a row")
        if math.hypot(b.x - a.x, b.y - a.y) > max_step + 0.22:
            raise ValueError(f"footstep to ({b.x:.2f}, {b.y:.2f}) is too far from the previous one")
        if abs(b.z - a.z) > max_height:
            raise ValueError(f"footstep height change {b.z - a.z:.2f} m exceeds {max_height} m")
