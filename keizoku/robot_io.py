"""RobotIO: the only way up from a backend (the thesis's Common IO Interface, appendix A.2).

Everything above ``sim/`` talks to the robot through this interface: it reads timestamped sensor
frames and writes joint references (and optional driver torque limits). A simulator or a real
robot implements it; nothing above ``sim/`` imports MuJoCo.

Conventions (all SI): angles in rad, torques in N m, forces in N, time in s (backend time: sim time
on the simulator). Quaternions are ``(x, y, z, w)`` like ROS, Pinocchio and SciPy. Wrenches are
``(fx, fy, fz, tx, ty, tz)`` acting *on the robot* from the environment, expressed in the sensor's
frame (``left_foot``, ``right_foot``, ``left_hand``, ``right_hand`` of the URDF). Images follow
OpenCV: ``rgb`` is ``(H, W, 3)`` uint8, ``depth`` is ``(H, W)`` float32 metres along the optical axis
(NaN where the stereo head gives no depth), in the URDF's ``head_camera_optical`` frame.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

FT_SENSORS = ("left_foot", "right_foot", "left_hand", "right_hand")
HANDS = ("left", "right")


class RobotIOError(ValueError):
    """A command or reading that the backend refuses; ``str()`` is one line naming the problem."""


class CommandRejected(RobotIOError):
    """A joint command was refused (NaN, out of range, wrong size); the last good one is kept."""


@dataclass(frozen=True)
class ImuReading:
    """Pelvis IMU (``imu_link``): body-frame rates and specific force, and an orientation estimate."""

    gyro: np.ndarray  # (3,) rad/s
    accel: np.ndarray  # (3,) m/s^2, specific force (reads +g upward at rest)
    orientation: np.ndarray  # (4,) xyzw, imu_link in a gravity-aligned frame (yaw drifts)


@dataclass(frozen=True)
class LidarScan:
    """One sweep of the spinning 2D laser (Hokuyo-like) in the ``head_lidar`` frame.

    Beam ``i`` leaves the hub along ``(cos a_i, sin a_i, 0)`` in the laser plane, where the laser
    plane is the hub's x-y plane rolled by ``spin_angle`` about the hub's x axis (the MultiSense
    spins the laser about the head's forward axis). Ranges are NaN where there is no return.
    """

    stamp: float
    spin_angle: float  # rad
    angles: np.ndarray  # (n,) rad, in the laser plane
    ranges: np.ndarray  # (n,) m
    range_min: float
    range_max: float


@dataclass(frozen=True)
class CameraImage:
    """Left head camera: colour image and a stereo-like depth image, with the pinhole model."""

    stamp: float
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 m, NaN where invalid
    K: np.ndarray  # (3, 3) intrinsics
    depth_range: tuple[float, float]


@dataclass(frozen=True)
class SensorFrame:
    """Everything the robot sensed at one control tick. Immutable; safe to hold across ticks."""

    stamp: float
    joint_names: tuple[str, ...]
    q: np.ndarray  # (n,) rad, encoders
    dq: np.ndarray  # (n,) rad/s
    tau: np.ndarray  # (n,) N m, measured joint torque
    imu: ImuReading
    wrenches: Mapping[str, np.ndarray]  # FT_SENSORS -> (6,)
    hand_state: Mapping[str, str]  # "open" | "closed" (closed on nothing) | "holding"
    servo_on: np.ndarray  # (n,) bool: False for an axis its driver switched off
    motor_temperature: np.ndarray  # (n,) degC, housing thermistor (the driver's sensor)
    lidar: tuple[LidarScan, ...] = ()  # scans completed since the previous frame
    camera: tuple[CameraImage, ...] = ()  # images completed since the previous frame

    def wrench(self, name: str) -> np.ndarray:
        return self.wrenches[name]


@dataclass(frozen=True)
class JointCommand:
    """What control writes each tick.

    Attributes:
        q_ref: (n,) joint position references [rad], within the joint ranges.
        torque_limit: optional (n,) per-joint driver torque limits [N m] (<= the hardware limit).
        hand_close: per hand, True to close the fingers, False to open them.
    """

    q_ref: np.ndarray
    torque_limit: np.ndarray | None = None
    hand_close: Mapping[str, bool] = field(default_factory=dict)


class RobotIO(abc.ABC):
    """Read sensors, write commands, advance to the next control tick."""

    @property
    @abc.abstractmethod
    def joint_names(self) -> tuple[str, ...]:
        """Joint order of every array in frames and commands."""

    @property
    @abc.abstractmethod
    def control_period(self) -> float:
        """Seconds between control ticks (0.002 at 500 Hz)."""

    @property
    @abc.abstractmethod
    def time(self) -> float:
        """Backend time [s]."""

    @abc.abstractmethod
    def read(self) -> SensorFrame:
        """The newest sensor frame."""

    @abc.abstractmethod
    def write(self, command: JointCommand) -> None:
        """Send a command. Raises ``CommandRejected`` (one line) and keeps the last good one."""

    @abc.abstractmethod
    def tick(self) -> None:
        """Advance to the next control tick (a simulator steps physics; a robot waits)."""


def validate_command(command: JointCommand, lower: np.ndarray, upper: np.ndarray,
                     names: tuple[str, ...], hardware_limit: np.ndarray, tol: float = 1e-6) -> None:
    """Check a command against the joint table; raise ``CommandRejected`` naming the first problem."""
    q = np.asarray(command.q_ref, dtype=float)
    if q.shape != lower.shape:
        raise CommandRejected(f"q_ref has shape {q.shape}, expected ({lower.size},)")
    bad = ~np.isfinite(q)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise CommandRejected(f"q_ref[{names[i]}] is {q[i]}: not a finite number")
    out = (q < lower - tol) | (q > upper + tol)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise CommandRejected(
            f"q_ref[{names[i]}] = {q[i]:.4f} rad is outside its range [{lower[i]:.4f}, {upper[i]:.4f}]")
    if command.torque_limit is not None:
        t = np.asarray(command.torque_limit, dtype=float)
        if t.shape != lower.shape or not np.all(np.isfinite(t)) or np.any(t < 0):
            raise CommandRejected("torque_limit must be a finite, non-negative array with one value per joint")
    for hand in command.hand_close:
        if hand not in HANDS:
            raise CommandRejected(f"unknown hand {hand!r}; known: {', '.join(HANDS)}")
