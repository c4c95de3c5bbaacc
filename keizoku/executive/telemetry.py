"""What the runner writes to the world model: ``control`` and ``joint_state``, every control tick.

Both are written every control tick (500 Hz), right after the backend tick, before the
estimators run: a fall guard sees a fall within 2 ms, and a snapshot taken by the tree always
holds the newest state. The cost is two frozen dataclasses per tick (about 10 us of the 400-450
us a control tick takes). Values are frozen copies; ``WorldModel.write`` makes their arrays
read-only.

These are the value types ``keizoku.world_model.store.KEYS`` documents as ``ControlSummary`` and
``JointState``; they live here, with their only writer, until the world model takes them over.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from keizoku.robot_io import SensorFrame


@dataclass(frozen=True)
class ControlSummary:
    """A small frozen summary of the controller's ``ControlStatus`` (world-model key ``control``)."""

    stamp: float
    state: str  # starting | standing | walking | fallen
    fall_reason: str | None
    support: str  # left | right | both
    walking: bool
    remaining_footsteps: int
    target_base_velocity: np.ndarray  # (6,) base frame: the localization's control input
    target_waist_height: float  # m
    target_base_pose: np.ndarray  # 4x4, commanded base pose in the gait frame (odometry)

    @classmethod
    def from_status(cls, status, walking: bool) -> "ControlSummary":
        return cls(stamp=float(status.stamp), state=status.state.value, fall_reason=status.fall_reason,
                   support=status.support, walking=bool(walking),
                   remaining_footsteps=int(status.remaining_footsteps),
                   target_base_velocity=np.array(status.target_base_velocity, dtype=float),
                   target_waist_height=float(status.target_waist_height),
                   target_base_pose=np.array(status.target_base_pose, dtype=float))


@dataclass(frozen=True)
class JointState:
    """Encoders and torque sensing (world-model key ``joint_state``)."""

    stamp: float
    names: tuple[str, ...]
    q: np.ndarray  # rad
    dq: np.ndarray  # rad/s
    tau: np.ndarray  # N m

    @classmethod
    def from_frame(cls, frame: SensorFrame) -> "JointState":
        return cls(stamp=float(frame.stamp), names=frame.joint_names, q=np.array(frame.q, dtype=float),
                   dq=np.array(frame.dq, dtype=float), tau=np.array(frame.tau, dtype=float))
