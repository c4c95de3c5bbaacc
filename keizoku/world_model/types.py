"""Value types of world-model entries: frozen dataclasses holding read-only numpy arrays.

Every value written to the ``WorldModel`` must be immutable so a ``Snapshot`` can be held across
ticks and threads; these dataclasses are frozen and their ``__post_init__`` converts array fields to
owned, read-only float arrays (so ``store.freeze`` passes them through: ``_world_frozen``). They are
plain module-level classes of numpy arrays, floats, ints and strings, so they pickle (checkpoints).

Conventions (SI, REP-103): poses are 6-vectors ``(x, y, z, roll, pitch, yaw)`` with
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (URDF/ROS fixed-axis roll-pitch-yaw); covariances are 6x6
over the same coordinates; angles in rad, temperatures in °C, torques in N m, times in s of backend
time. Planes satisfy ``normal @ p + offset = 0`` with a unit normal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np


def _ro(value: Any, shape: tuple[int, ...] | None = None, dtype: Any = float) -> np.ndarray:
    """An owned, read-only copy of ``value`` as ``dtype`` (checked against ``shape`` if given)."""
    a = np.array(value, dtype=dtype, copy=True)
    if shape is not None and a.shape != shape:
        raise ValueError(f"expected shape {shape}, got {a.shape}")
    a.setflags(write=False)
    return a


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # frozen dataclass: only __post_init__ normalises fields


# ------------------------------------------------------------------------------------------------
# Pose helpers (pure functions; also used by mapping and localization)
# ------------------------------------------------------------------------------------------------


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (fixed-axis x-y-z, as URDF's rpy)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def matrix_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rpy_to_matrix` (pitch in [-pi/2, pi/2]; at gimbal lock yaw takes it all)."""
    sp = -float(R[2, 0])
    pitch = math.asin(max(-1.0, min(1.0, sp)))
    if abs(sp) < 1.0 - 1e-12:
        return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])
    return 0.0, pitch, math.atan2(-R[0, 1], R[1, 1])


def pose6_to_matrix(mean: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform of a ``(x, y, z, roll, pitch, yaw)`` pose.

    The entries of :func:`rpy_to_matrix`, built in one array call: the map builder and the
    localization convert a pose every control tick, and three numpy assignments cost ~5x this."""
    x, y, z, roll, pitch, yaw = np.asarray(mean, dtype=float).tolist()
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, x],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, y],
                     [-sp, cp * sr, cp * cr, z],
                     [0.0, 0.0, 0.0, 1.0]])


def matrix_to_pose6(T: np.ndarray) -> np.ndarray:
    """``(x, y, z, roll, pitch, yaw)`` of a 4x4 homogeneous transform."""
    return np.array([T[0, 3], T[1, 3], T[2, 3], *matrix_to_rpy(T[:3, :3])])


# ------------------------------------------------------------------------------------------------
# Entry values
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JointState:
    """Encoder and torque readings, per joint in ``names`` order (world key ``joint_state``)."""

    _world_frozen: ClassVar[bool] = True  # arrays made read-only here (store.freeze skips it)

    stamp: float
    names: tuple[str, ...]
    q: np.ndarray  # (n,) rad
    dq: np.ndarray  # (n,) rad/s
    tau: np.ndarray  # (n,) N m, measured

    def __post_init__(self) -> None:
        n = len(self.names)
        _set(self, "names", tuple(self.names))
        for name in ("q", "dq", "tau"):
            _set(self, name, _ro(getattr(self, name), (n,)))


@dataclass(frozen=True)
class ThermalState:
    """Estimated temperature and the online torque limit (Eq. 3.14) per joint (``joint_temperature``)."""

    _world_frozen: ClassVar[bool] = True  # arrays made read-only here (store.freeze skips it)

    stamp: float
    names: tuple[str, ...]
    temperature: np.ndarray  # (n,) °C
    torque_limit: np.ndarray  # (n,) N m, >= 0
    T_max: np.ndarray  # (n,) °C, the limit the torque limit protects

    def __post_init__(self) -> None:
        n = len(self.names)
        _set(self, "names", tuple(self.names))
        for name in ("temperature", "torque_limit", "T_max"):
            _set(self, name, _ro(getattr(self, name), (n,)))

    def of(self, joint: str) -> float:
        """Temperature of one joint [°C]."""
        return float(self.temperature[self.names.index(joint)])


@dataclass(frozen=True)
class PoseEstimate:
    """A 6-DOF base pose with covariance (world keys ``pose`` and ``pose_sources``).

    Attributes:
        mean: (6,) x, y, z [m], roll, pitch, yaw [rad] of ``base_link`` in the frame it is given in.
        cov: (6, 6) covariance over the same coordinates.
        mode: locomotion mode the estimate was propagated with (walk | drive | skate | stand).
        source: what produced it (pf, pf_slam, gait, vo, ground_truth in tests, ...).
        stamp: time it describes [s].
    """

    _world_frozen: ClassVar[bool] = True  # arrays made read-only here (store.freeze skips it)

    mean: np.ndarray
    cov: np.ndarray
    mode: str = "stand"
    source: str = "unknown"
    stamp: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "mean", _ro(self.mean, (6,)))
        _set(self, "cov", _ro(self.cov, (6, 6)))

    def matrix(self) -> np.ndarray:
        """The pose as a 4x4 transform (frame <- base_link)."""
        return pose6_to_matrix(self.mean)

    @staticmethod
    def from_matrix(T: np.ndarray, cov: np.ndarray | None = None, mode: str = "stand",
                    source: str = "unknown", stamp: float = 0.0) -> "PoseEstimate":
        return PoseEstimate(matrix_to_pose6(np.asarray(T, dtype=float)),
                            np.zeros((6, 6)) if cov is None else cov, mode, source, stamp)


@dataclass(frozen=True)
class StandingFix:
    """A target in the controller's gait frame, from sensor data taken while the robot stood still.

    No localization is in its chain (the sensor's forward kinematics on the commanded base pose of
    each measurement): it is exact relative to the robot for as long as the robot has not walked
    since ``since``, whatever the map frame's error. Manipulation reads it for its last metres.

    Attributes:
        pose: (6,) the object frame in the gait frame.
        cov: (6, 6) covariance of ``pose``.
        since: when the standing period the data came from began [s].
        stamp: time of the newest data in it [s].
        detections: how many detections of that standing period were fused into it.
    """

    _world_frozen: ClassVar[bool] = True

    pose: np.ndarray
    cov: np.ndarray
    since: float
    stamp: float
    detections: int = 1

    def __post_init__(self) -> None:
        _set(self, "pose", _ro(self.pose, (6,)))
        _set(self, "cov", _ro(self.cov, (6, 6)))
        _set(self, "since", float(self.since))
        _set(self, "stamp", float(self.stamp))
        _set(self, "detections", int(self.detections))

    def matrix(self) -> np.ndarray:
        return pose6_to_matrix(self.pose)

    def covers(self, t: float) -> bool:
        """True if the robot stood still from ``since`` through ``t`` as far as this fix knows."""
        return self.since <= t <= self.stamp


@dataclass(frozen=True)
class Target:
    """A recognised object (world key ``targets``: id -> Target).

    Attributes:
        id: unique name (``valve``, ``door_knob``, ``box``).
        type: recogniser class of the object.
        pose: (6,) x, y, z, roll, pitch, yaw of the object frame in the map frame.
        cov: (6, 6) covariance of ``pose``.
        last_seen: time of the newest detection [s].
        detections: how many detections were fused into it.
        standing: the same object in the gait frame from the current or last standing period's
            data, when its recogniser makes one (:class:`StandingFix`), else None.
    """

    _world_frozen: ClassVar[bool] = True  # arrays made read-only here (store.freeze skips it)

    id: str
    type: str
    pose: np.ndarray
    cov: np.ndarray
    last_seen: float
    detections: int = 1
    standing: StandingFix | None = None

    def __post_init__(self) -> None:
        _set(self, "pose", _ro(self.pose, (6,)))
        _set(self, "cov", _ro(self.cov, (6, 6)))
        _set(self, "detections", int(self.detections))
        if self.standing is not None and not isinstance(self.standing, StandingFix):
            raise TypeError(f"Target.standing must be a StandingFix or None, got {type(self.standing).__name__}")

    def matrix(self) -> np.ndarray:
        return pose6_to_matrix(self.pose)


@dataclass(frozen=True)
class Plane:
    """A plane segment detected on the accumulated cloud (odometry-origin frame).

    Attributes:
        normal: (3,) unit normal, oriented towards the viewpoint the detection ran from (up for
            floors and step tops seen from the robot).
        offset: d of ``normal @ p + d = 0`` [m].
        inliers: voxels supporting it.
        polygon: (k, 3) convex hull of the inliers projected onto the plane, counter-clockwise seen
            from the side the normal points to.
        centroid: (3,) mean of the inliers, on the plane.
        area: polygon area [m^2].
        rms: RMS distance of the inliers from the plane [m].
        stamp: time of the cloud it was detected on [s].
    """

    _world_frozen: ClassVar[bool] = True  # arrays made read-only here (store.freeze skips it)

    normal: np.ndarray
    offset: float
    inliers: int
    polygon: np.ndarray
    centroid: np.ndarray
    area: float = 0.0
    rms: float = 0.0
    stamp: float = 0.0

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=float)
        norm = float(np.linalg.norm(n))
        if not norm > 0:
            raise ValueError("plane normal must be non-zero")
        _set(self, "normal", _ro(n / norm, (3,)))
        _set(self, "offset", float(self.offset) / norm)
        _set(self, "inliers", int(self.inliers))
        poly = np.asarray(self.polygon, dtype=float).reshape(-1, 3)
        _set(self, "polygon", _ro(poly))
        _set(self, "centroid", _ro(self.centroid, (3,)))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of (n, 3) points from the plane [m] (positive on the normal's side)."""
        return np.asarray(points, dtype=float) @ self.normal + self.offset

    def height_at(self, x: float, y: float) -> float:
        """z of the plane above (x, y) (NaN for a vertical plane)."""
        nz = float(self.normal[2])
        if abs(nz) < 1e-9:
            return math.nan
        return -(self.offset + self.normal[0] * x + self.normal[1] * y) / nz

    def contains_xy(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether (x, y) lies inside the polygon's xy projection, grown by ``margin`` [m]."""
        poly = self.polygon[:, :2]
        if len(poly) < 3:
            return False
        edges = np.roll(poly, -1, axis=0) - poly
        rel = np.array([x, y]) - poly
        cross = edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0]
        length = np.maximum(np.hypot(edges[:, 0], edges[:, 1]), 1e-12)
        # Convex polygon: inside iff on the same side of every edge (either winding in xy).
        signed = cross / length
        return bool(np.all(signed >= -margin) or np.all(signed <= margin))

    def tilt(self) -> float:
        """Angle between the normal and vertical [rad] (0 for a floor, pi/2 for a wall)."""
        return math.acos(min(1.0, abs(float(self.normal[2]))))


@dataclass(frozen=True)
class CarriedObject:
    """An object held in a hand (world key ``carried_object``): a box the map must not accumulate.

    Attributes:
        name: what it is (``box``).
        size: (3,) full edge lengths of its bounding box [m].
        frame: robot frame it is held in (``left_palm``, ``right_hand``, ...: a URDF frame).
        T_frame_object: (4, 4) pose of the box centre in ``frame``.
        stamp: when the grasp was made [s].
    """

    _world_frozen: ClassVar[bool] = True  # arrays made read-only here (store.freeze skips it)

    name: str
    size: np.ndarray
    frame: str
    T_frame_object: np.ndarray = field(default_factory=lambda: np.eye(4))
    stamp: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "size", _ro(self.size, (3,)))
        _set(self, "T_frame_object", _ro(self.T_frame_object, (4, 4)))


@dataclass(frozen=True)
class StandingCloud:
    """Lidar returns in the controller's gait frame from the robot's current standing period
    (world ``standing_cloud``; :class:`~keizoku.world_model.estimators.StandingCloudBuilder`).

    Each scan is placed with the forward kinematics of its own joint angles on the commanded base
    pose of its tick, with the robot's own body filtered out; no localization is involved.

    Attributes:
        points: (n, 3) returns of the newest ``revolutions`` lidar revolutions, gait frame [m].
        since: when the standing period began (the first scan taken standing) [s].
        stamp: the newest scan's stamp [s].
        revolutions: how many revolutions ``points`` holds.
        base_pose: (4, 4) commanded base pose (gait frame) at the newest scan.
    """

    _world_frozen: ClassVar[bool] = True

    points: np.ndarray
    since: float
    stamp: float
    revolutions: int
    base_pose: np.ndarray

    def __post_init__(self) -> None:
        pts = _ro(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"StandingCloud points must be (n, 3), got {pts.shape}")
        _set(self, "points", pts)
        _set(self, "since", float(self.since))
        _set(self, "stamp", float(self.stamp))
        _set(self, "revolutions", int(self.revolutions))
        _set(self, "base_pose", _ro(self.base_pose, (4, 4)))
