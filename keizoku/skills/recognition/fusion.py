"""Fusing repeated detections of one target, and the immutable ``targets`` value.

Recognition runs again and again while the robot moves (recognise-during-moving, thesis ch. 6
§3); each detection is a pose with a covariance in the map frame. :class:`TargetTrack` keeps the
newest ``window`` consistent detections and publishes their information-weighted mean (Gaussian
fusion, the product of the detections' Gaussians; angles averaged on the circle) with the
covariance ``(sum C_i^-1)^-1`` plus the scatter of the window over its size (the detections share
the robot's localization error, so they are not independent: the scatter keeps the covariance
honest). A detection farther than the gate from the fused pose is held back; ``reset_after``
such detections in a row that agree among themselves replace the track (the object moved, or the
early detections were wrong).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from keizoku.world_model.types import Target


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def pose_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation [m], largest angle difference [rad]) between two 6-vector poses."""
    return float(np.linalg.norm(a[:3] - b[:3])), float(np.max(np.abs(_wrap(a[3:] - b[3:]))))


@dataclass
class TargetTrack:
    """Fusion of one target's detections (see the module docstring).

    Args:
        id: target id (``door``, ``valve``, ``box``...).
        type: the target's type string.
        window: detections kept.
        gate_m, gate_rad: a detection farther than this from the fused pose is an outlier.
        reset_after: consecutive mutually consistent outliers that restart the track.
    """

    id: str
    type: str
    window: int = 20
    gate_m: float = 0.10
    gate_rad: float = math.radians(10.0)
    reset_after: int = 3
    detections: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    pending: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    count: int = 0
    rejected: int = 0
    resets: int = 0
    _fused: tuple[np.ndarray, np.ndarray] | None = None

    def add(self, stamp: float, pose: np.ndarray, cov: np.ndarray) -> bool:
        """Fuse one detection; False if it was held back as an outlier."""
        pose = np.asarray(pose, dtype=float).copy()
        pose[3:] = _wrap(pose[3:])
        cov = np.asarray(cov, dtype=float)
        if pose.shape != (6,) or cov.shape != (6, 6) or not (np.all(np.isfinite(pose)) and np.all(np.isfinite(cov))):
            raise ValueError(f"detection of {self.id} must be a finite (6,) pose with a (6, 6) covariance")
        item = (float(stamp), pose, cov)
        if self._fused is not None:
            dm, da = pose_distance(pose, self._fused[0])
            if dm > self.gate_m or da > self.gate_rad:
                self.pending.append(item)
                self.rejected += 1
                if len(self.pending) >= self.reset_after and self._consistent(self.pending[-self.reset_after:]):
                    self.detections = self.pending[-self.reset_after:]
                    self.pending = []
                    self.resets += 1
                    self.count += self.reset_after
                    self._fuse()
                    return True
                return False
        self.pending = []
        self.detections.append(item)
        self.detections = self.detections[-self.window:]
        self.count += 1
        self._fuse()
        return True

    def _consistent(self, items) -> bool:
        ref = items[-1][1]
        return all(pose_distance(p, ref)[0] <= self.gate_m and pose_distance(p, ref)[1] <= self.gate_rad
                   for _, p, _ in items)

    def _fuse(self) -> None:
        P = np.stack([p for _, p, _ in self.detections])
        C = np.stack([c for _, _, c in self.detections])
        # Position: information-weighted mean over the full 3x3 blocks.
        W = np.stack([np.linalg.inv(c[:3, :3] + 1e-10 * np.eye(3)) for c in C])
        info = W.sum(axis=0)
        cov_p = np.linalg.inv(info)
        mean_p = cov_p @ np.einsum("nij,nj->i", W, P[:, :3])
        # Angles: inverse-variance weighted circular means, per axis.
        var_a = np.maximum(C[:, [3, 4, 5], [3, 4, 5]], 1e-10)
        w = 1.0 / var_a
        mean_a = np.arctan2((w * np.sin(P[:, 3:])).sum(0), (w * np.cos(P[:, 3:])).sum(0))
        cov = np.zeros((6, 6))
        cov[:3, :3] = cov_p
        cov[[3, 4, 5], [3, 4, 5]] = 1.0 / w.sum(axis=0)
        n = len(P)
        if n > 1:
            dev = np.c_[P[:, :3] - mean_p, _wrap(P[:, 3:] - mean_a)]
            cov += dev.T @ dev / (n - 1) / n
        self._fused = (np.r_[mean_p, mean_a], cov)

    @property
    def last_seen(self) -> float:
        return self.detections[-1][0] if self.detections else -math.inf

    def target(self) -> Target | None:
        """The fused target (None before the first detection)."""
        if self._fused is None:
            return None
        mean, cov = self._fused
        return Target(id=self.id, type=self.type, pose=mean, cov=0.5 * (cov + cov.T), last_seen=self.last_seen,
                      detections=self.count)

    def state_dict(self) -> dict[str, Any]:
        return {"type": self.type, "count": self.count, "rejected": self.rejected, "resets": self.resets,
                "detections": [(t, p.tolist(), c.tolist()) for t, p, c in self.detections]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.type = str(state.get("type", self.type))
        self.count, self.rejected, self.resets = int(state["count"]), int(state["rejected"]), int(state["resets"])
        self.detections = [(float(t), np.asarray(p, float), np.asarray(c, float)) for t, p, c in state["detections"]]
        self.pending = []
        self._fused = None
        if self.detections:
            self._fuse()


class TargetMap(Mapping):
    """The value of world ``targets``: an immutable, picklable mapping target id -> ``Target``."""

    __slots__ = ("_items",)

    def __init__(self, items: Mapping[str, Target] | None = None):
        object.__setattr__(self, "_items", dict(items or {}))

    def __getitem__(self, key: str) -> Target:
        return self._items[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __setattr__(self, name, value):
        raise AttributeError("TargetMap is immutable")

    def __reduce__(self):
        return (TargetMap, (dict(self._items),))

    def __repr__(self) -> str:
        return f"TargetMap({', '.join(self._items)})"

    def replace(self, **targets: Target) -> TargetMap:
        """A new map with ``targets`` added or replaced."""
        d = dict(self._items)
        d.update(targets)
        return TargetMap(d)
