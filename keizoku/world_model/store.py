"""The world model: every accumulated, task-independent state, versioned and timestamped.

``WorldModel`` holds named entries (joint state, joint temperatures and torque limits, the fused
pose, the accumulated map, targets, the carried object, ...). Writers are the estimators; each
``write`` bumps that entry's version. Readers take a ``snapshot()``: an immutable view of every
entry at one instant, safe to keep across ticks and threads (values must themselves be immutable:
frozen dataclasses, tuples, read-only numpy arrays; ``write`` makes arrays read-only). Nothing is
reset when a skill or a locomotion mode changes: entries only change when an estimator writes.

Keys and their value types are documented in ``KEYS``; an unknown key is refused so a typo in a
skill does not silently create state nobody maintains.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, fields, is_dataclass
from types import MappingProxyType
from typing import Any, Iterator, Mapping

import numpy as np

KEYS: dict[str, str] = {
    "joint_state": "JointState: q, dq, tau per joint (encoders, torque sensing)",
    "joint_temperature": "ThermalState: estimated temperature and torque limit per joint",
    "pose": "PoseEstimate: fused 6-DOF base pose in the map frame, 6x6 covariance, mode, source",
    "pose_sources": "Mapping source name -> PoseEstimate (gait, vo, pf, pf_slam) for comparison",
    "locomotion_mode": "str: walk | drive | skate",
    "odom_correction": "4x4 array: map <- odometry origin (the 2D SLAM's correction)",
    "map": "AccumulatedMap: voxel cloud, heightmap, planes, collision map (odometry-origin frame)",
    "planes": "tuple of Plane detected on the accumulated cloud",
    "targets": "Mapping target id -> Target (type, pose, covariance, last seen, detection count)",
    "standing_cloud": "StandingCloud: the newest lidar revolutions in the gait frame while the robot stands still",
    "carried_object": "CarriedObject or None",
    "control": "ControlSummary: controller state, support, target velocity and waist height",
}


class UnknownKey(KeyError):
    def __str__(self) -> str:
        return f"unknown world-model key {self.args[0]!r}; known: {', '.join(KEYS)}"


@dataclass(frozen=True)
class Entry:
    """One state: its value, the (sim) time it describes, and how many times it was written."""

    value: Any
    stamp: float
    version: int


def freeze(value: Any) -> Any:
    """Make numpy arrays inside ``value`` read-only (in place, shallowly through dataclasses).

    Types whose class sets ``_world_frozen = True`` (``keizoku.world_model.types``) freeze their
    own arrays on construction and are passed through: this runs on every write, at control rate.
    """
    if getattr(type(value), "_world_frozen", False):
        return value
    if isinstance(value, np.ndarray):
        value.setflags(write=False)
    elif is_dataclass(value) and not isinstance(value, type):
        for f in fields(value):
            v = getattr(value, f.name)
            if isinstance(v, np.ndarray):
                v.setflags(write=False)
    elif isinstance(value, tuple):
        for v in value:
            freeze(v)
    return value


class Snapshot(Mapping[str, Entry]):
    """An immutable view of the world model at one instant."""

    def __init__(self, entries: Mapping[str, Entry], stamp: float):
        self._entries = MappingProxyType(dict(entries))
        self.stamp = stamp

    def __getitem__(self, key: str) -> Entry:
        if key not in KEYS:
            raise UnknownKey(key)
        return self._entries[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def value(self, key: str, default: Any = None) -> Any:
        if key not in KEYS:
            raise UnknownKey(key)
        entry = self._entries.get(key)
        return default if entry is None else entry.value

    def age(self, key: str, now: float) -> float:
        """Seconds since ``key`` was last written (inf if never)."""
        entry = self._entries.get(key)
        return float("inf") if entry is None else now - entry.stamp


class WorldModel:
    """The store. Thread-safe: writers and readers may live in different threads."""

    def __init__(self):
        self._lock = threading.Lock()
        self._entries: dict[str, Entry] = {}
        self._snapshot: Snapshot | None = None
        self.stamp = 0.0

    def write(self, key: str, value: Any, stamp: float) -> int:
        """Store ``value`` for ``key`` as of ``stamp``; returns the new version."""
        if key not in KEYS:
            raise UnknownKey(key)
        freeze(value)
        with self._lock:
            prev = self._entries.get(key)
            version = 1 if prev is None else prev.version + 1
            self._entries[key] = Entry(value, float(stamp), version)
            self.stamp = max(self.stamp, float(stamp))
            self._snapshot = None
        return version

    def snapshot(self) -> Snapshot:
        with self._lock:
            if self._snapshot is None:
                self._snapshot = Snapshot(self._entries, self.stamp)
            return self._snapshot

    def get(self, key: str) -> Entry | None:
        if key not in KEYS:
            raise UnknownKey(key)
        with self._lock:
            return self._entries.get(key)

    def value(self, key: str, default: Any = None) -> Any:
        entry = self.get(key)
        return default if entry is None else entry.value

    def restore(self, entries: Mapping[str, Entry], stamp: float) -> None:
        """Replace every entry (resuming from a checkpoint); versions are kept."""
        with self._lock:
            self._entries = {k: v for k, v in entries.items() if k in KEYS}
            for v in self._entries.values():
                freeze(v.value)
            self.stamp = float(stamp)
            self._snapshot = None
