"""Hand tasks: palm pose trajectories, holding while walking, and wrist-force impedance (Eq. 5.3).

A hand target is a palm pose (the URDF's ``left_palm`` / ``right_palm``) either in the gait frame
(a handle, a valve rim: the world holds still) or in the base frame (a carried box: it moves with
the body). Targets are interpolated (linear position, slerp orientation, smoothstep timing).

Impedance, thesis Eq. 5.3: M dx'' + D dx' + K dx = F with target force zero. The measured wrist
wrench (hand weight compensated) drives a 6-D offset ``dx`` that is applied to the palm target, so
the hand yields to a handle or rim instead of fighting the model error. The thesis gives no values
for M, D, K; the defaults are those STARO used on its hands in ch. 3 (1000 N s^2/m, 10000 N s/m,
5000 N/m) with rotational counterparts scaled by (0.1 m)^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import placo

HAND_MASS = 1.3  # kg below the wrist F/T sensor (URDF ``*_hand``)
G = 9.81


def _rotvec(R: np.ndarray) -> np.ndarray:
    c = max(-1.0, min(1.0, (np.trace(R) - 1) / 2))
    th = math.acos(c)
    if th < 1e-9:
        return np.zeros(3)
    return th / (2 * math.sin(th)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def _exp(v: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """Pose between T0 (s=0) and T1 (s=1): linear position, geodesic rotation."""
    T = np.eye(4)
    T[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
    T[:3, :3] = T0[:3, :3] @ _exp(s * _rotvec(T0[:3, :3].T @ T1[:3, :3]))
    return T


@dataclass
class Impedance:
    """Eq. 5.3 per axis: M dx'' + D dx' + K dx = F (6-D: x, y, z, rx, ry, rz)."""

    M: np.ndarray = field(default_factory=lambda: np.array([1000.0] * 3 + [10.0] * 3))
    D: np.ndarray = field(default_factory=lambda: np.array([10000.0] * 3 + [100.0] * 3))
    K: np.ndarray = field(default_factory=lambda: np.array([5000.0] * 3 + [50.0] * 3))
    max_offset: np.ndarray = field(default_factory=lambda: np.array([0.08] * 3 + [0.3] * 3))
    x: np.ndarray = field(default_factory=lambda: np.zeros(6))
    v: np.ndarray = field(default_factory=lambda: np.zeros(6))

    def step(self, F: np.ndarray, dt: float) -> np.ndarray:
        # Semi-implicit Euler on the stiff D term keeps it stable at the control rate.
        a = (F - self.K * self.x - self.D * self.v) / self.M
        self.v = (self.v + a * dt) / (1 + dt * self.D / self.M)
        self.x = np.clip(self.x + self.v * dt, -self.max_offset, self.max_offset)
        return self.x

    def reset(self) -> None:
        self.x[:] = 0.0
        self.v[:] = 0.0


def external_wrench(T_world_hand: np.ndarray, wrench: np.ndarray, extra_mass: float = 0.0) -> np.ndarray:
    """The environment's wrench on the hand (6,), world-aligned, the hand's weight removed.

    ``wrench`` is the wrist F/T reading in the sensor (``*_hand``) frame, ``T_world_hand`` that
    frame's pose; ``extra_mass`` a held object's share [kg]. The same compensation the impedance
    (Eq. 5.3) uses, for skills that check contact and grasps (a missed grasp carries no load).
    """
    R = np.asarray(T_world_hand, dtype=float)[:3, :3]
    w = np.asarray(wrench, dtype=float)
    f = R @ w[:3] + (HAND_MASS + extra_mass) * G * np.array([0, 0, 1.0])
    return np.concatenate([f, R @ w[3:]])


@dataclass
class _Motion:
    waypoints: list  # 4x4 poses, first = where the palm was
    t_start: float
    times: list  # absolute end time of each segment
    frame: str


class HandController:
    """Palm frame tasks on PlaCo's solver, one per hand while a target is active."""

    def __init__(self, solver: placo.KinematicsSolver, robot: placo.HumanoidRobot, weight: float = 1.0):
        self.solver, self.robot, self.weight = solver, robot, weight
        self.tasks: dict[str, object] = {}
        self.motions: dict[str, _Motion] = {}
        self.impedance: dict[str, Impedance | None] = {"left": None, "right": None}
        self.extra_mass = {"left": 0.0, "right": 0.0}  # held object share, for F/T compensation

    def _current(self, side: str, frame: str, T_world_base: np.ndarray) -> np.ndarray:
        T = np.array(self.robot.get_T_world_frame(f"{side}_palm"))
        return np.linalg.inv(T_world_base) @ T if frame == "base" else T

    def move(self, side: str, T_target: np.ndarray, duration: float, now: float, frame: str = "gait") -> None:
        self.move_path(side, [T_target], [duration], now, frame)

    def move_path(self, side: str, waypoints: list, durations: list, now: float, frame: str = "gait") -> None:
        if side not in ("left", "right"):
            raise ValueError(f"unknown hand {side!r}")
        if frame not in ("gait", "base"):
            raise ValueError(f"hand target frame must be 'gait' or 'base', not {frame!r}")
        if len(waypoints) != len(durations) or not waypoints:
            raise ValueError("one duration per waypoint is needed")
        for T in waypoints:
            T = np.asarray(T, dtype=float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError("hand waypoints must be finite 4x4 poses")
        T_wb = np.array(self.robot.get_T_world_fbase())
        start = self._current(side, frame, T_wb)
        times, t = [], now
        for d in durations:
            t += max(float(d), 1e-3)
            times.append(t)
        self.motions[side] = _Motion([start] + [np.asarray(T, dtype=float) for T in waypoints], now, times, frame)
        if side not in self.tasks:
            task = self.solver.add_frame_task(f"{side}_palm", start if frame == "gait" else T_wb @ start)
            task.configure(f"{side}_palm", "soft", self.weight, self.weight)
            self.tasks[side] = task

    def set_impedance(self, side: str, enabled: bool) -> None:
        self.impedance[side] = Impedance() if enabled else None

    def clear(self, side: str) -> None:
        if side in self.tasks:
            self.solver.remove_task(self.tasks.pop(side))
        self.motions.pop(side, None)

    def active(self, side: str) -> bool:
        return side in self.tasks

    def done(self, side: str, now: float) -> bool:
        m = self.motions.get(side)
        return m is None or now >= m.times[-1]

    def target(self, side: str, now: float, T_world_base: np.ndarray) -> np.ndarray | None:
        """The palm target now (gait frame), or None when the hand has no target."""
        m = self.motions.get(side)
        if m is None:
            return None
        k = next((i for i, t in enumerate(m.times) if now < t), len(m.times) - 1)
        seg_start = m.times[k - 1] if k > 0 else m.t_start
        s = min(1.0, max(0.0, (now - seg_start) / max(m.times[k] - seg_start, 1e-6)))
        s = s * s * (3 - 2 * s)
        T = interpolate_pose(m.waypoints[k], m.waypoints[k + 1], s)
        return T_world_base @ T if m.frame == "base" else T

    def update(self, now: float, T_world_base: np.ndarray, wrenches: dict, dt: float) -> None:
        for side, task in self.tasks.items():
            T = self.target(side, now, T_world_base)
            if T is None:
                continue
            imp = self.impedance[side]
            if imp is not None:
                T_palm = np.array(self.robot.get_T_world_frame(f"{side}_hand"))
                w = np.asarray(wrenches[f"{side}_hand"], dtype=float)
                R = T_palm[:3, :3]
                f_world = R @ w[:3] + (HAND_MASS + self.extra_mass[side]) * G * np.array([0, 0, 1.0])
                m_world = R @ w[3:]
                dx = imp.step(np.concatenate([f_world, m_world]), dt)
                T = T.copy()
                T[:3, 3] += dx[:3]
                T[:3, :3] = _exp(dx[3:]) @ T[:3, :3]
            task.T_world_frame = T
