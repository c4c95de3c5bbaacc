"""Rerun recordings on the sim-time timeline: the robot from its model geometry, and helpers.

The robot is drawn from the URDF's own primitive shapes (``keizoku.robot.description.LINKS``):
each link's shape is logged once in the link's frame, and every frame only its transform moves.
Where link poses come from is the caller's business: the simulator's bodies for ``keizoku sim``,
the estimated state (Pinocchio forward kinematics) for ``keizoku run``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np
import rerun as rr

from keizoku.robot.description import LINKS

TIMELINE = "sim_time"


def _axis_quat(axis: str) -> list[float]:
    """xyzw quaternion turning a z-aligned cylinder onto ``axis``."""
    h = math.sqrt(0.5)
    return {"x": [0.0, h, 0.0, h], "y": [-h, 0.0, 0.0, h], "z": [0.0, 0.0, 0.0, 1.0]}[axis]


class Recorder:
    """A Rerun recording saved to ``path`` (an .rrd file)."""

    def __init__(self, path: str | Path, application_id: str = "keizoku"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(application_id)
        self.stream.save(str(self.path))
        self._robot_logged = False

    def set_time(self, t: float) -> None:
        self.stream.set_time(TIMELINE, duration=float(t))

    def log(self, entity: str, archetype, static: bool = False) -> None:
        self.stream.log(entity, archetype, static=static)

    def log_robot_geometry(self, root: str = "world/robot") -> None:
        for link in LINKS:
            color = [int(255 * c) for c in link.color]
            if link.shape == "box":
                self.stream.log(f"{root}/{link.name}/shape",
                                rr.Boxes3D(half_sizes=[np.asarray(link.size) / 2], centers=[link.xyz],
                                           colors=[color], fill_mode="solid"), static=True)
            else:
                r, h, axis = link.size
                self.stream.log(f"{root}/{link.name}/shape",
                                rr.Cylinders3D(lengths=[h], radii=[r], centers=[link.xyz],
                                               quaternions=[_axis_quat(axis)], colors=[color],
                                               fill_mode="solid"), static=True)
        self._robot_logged = True

    def log_robot(self, link_poses: Mapping[str, tuple[np.ndarray, np.ndarray]],
                  root: str = "world/robot") -> None:
        """Move every link: ``link_poses[name] = (position (3,), rotation (3, 3))`` in the world."""
        if not self._robot_logged:
            self.log_robot_geometry(root)
        for link in LINKS:
            if link.name in link_poses:
                p, R = link_poses[link.name]
                self.stream.log(f"{root}/{link.name}", rr.Transform3D(translation=p, mat3x3=R))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()
