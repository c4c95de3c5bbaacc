"""The estimator interface: how the runner drives the world model's writers.

An estimator turns task-dependent, momentary quantities (a sensor frame, the controller's target
velocity) into task-independent, accumulated state in the ``WorldModel``. The runner calls
``update`` every ``period`` seconds of sim time (0: every control tick), in a fixed order in
stepped mode; ``state_dict``/``load_state_dict`` let a checkpoint carry the estimator's own state
(a thermal estimate, a particle set) across a crash.
"""

from __future__ import annotations

import abc
from typing import Any, Protocol

import numpy as np

from keizoku.robot_io import SensorFrame
from keizoku.world_model.store import WorldModel


class ControlInput(Protocol):
    """What localization takes from the controller each tick (``control.wbc.ControlStatus`` is one)."""

    stamp: float
    target_base_velocity: np.ndarray  # (6,) vx vy vz wx wy wz in the base frame
    target_waist_height: float  # m
    support: str  # "left" | "right" | "both"


class Estimator(abc.ABC):
    """A world-model writer driven by the runner's clock."""

    name: str = "estimator"
    period: float = 0.0  # s of sim time between updates; 0 = every control tick

    @abc.abstractmethod
    def update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        """Consume the newest frame (and the scans/images it carries) and write to ``world``."""

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass
