"""Collision-free arm motions: OMPL 2.x (new Python bindings) in joint space, python-fcl validity.

The manipulation skills reach for a grasp in two parts: a *planned* transfer from wherever the arm
is to a pre-grasp stand-off, and a short straight Cartesian approach from there. This module plans
the transfer (the thesis's manipulation planning of ch. 6 §3.4: "plan the manipulation" before
executing it; its planner was the JSK EusLisp stack, ours is OMPL):

* :class:`ArmKinematics` - a Pinocchio model of the robot (``keizoku/robot/jaxon_like.urdf``)
  posed at the measured joints and the controller's commanded base pose: forward kinematics of
  the arm's links and palm in the gait frame, and a damped least-squares IK of the palm on one
  arm's 8 joints (joint limits respected).
* :class:`Obstacles` - fcl boxes/capsules in the gait frame (a skill builds them from an object
  model at the recognised pose, or from the accumulated map).
* :class:`ArmPlanner` - RRT-Connect in the arm's joint space (``ompl.geometric.SimpleSetup``),
  a state is valid when no arm link (fcl boxes of the URDF's collision shapes, inflated by a
  margin) touches an obstacle and the hand stays off the chest; the path is shortcut,
  densified and returned with the palm pose of every waypoint, which is what the whole-body
  controller tracks (``ControllerHandle.move_hand_path``).

Skills import this, never the simulator. Everything is seeded (OMPL's RNG, the IK restarts).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import fcl
import numpy as np
import pinocchio as pin

from keizoku.robot.description import JOINTS, LINKS, URDF_PATH

ARM_SUFFIXES = ("collar_yaw", "shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow",
                "wrist_yaw", "wrist_pitch", "wrist_roll")
COLLISION_MARGIN = 0.015  # m added to every arm shape: the tracking error of the whole-body IK
JOINT_SPEED = 0.8  # rad/s: the largest joint's speed along a planned path


class PlanningError(RuntimeError):
    """No collision-free arm motion; ``str()`` is one line saying why."""


@contextlib.contextmanager
def _quiet_stdout():
    """OMPL logs to the C stdout; keep a skill's tick quiet."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


_OMPL_SEEDED: list[int] = []


def _seed_ompl(ou, seed: int) -> None:
    """Seed OMPL's global RNG once per process (it refuses a new seed once sampling started, so
    plans are repeatable for the same sequence of planning calls in a process)."""
    if not _OMPL_SEEDED:
        ou.setLogLevel(ou.LOG_WARN)
        ou.RNG.setSeed(int(seed))
        _OMPL_SEEDED.append(int(seed))


def _rot(rpy: Sequence[float]) -> np.ndarray:
    return np.array(pin.rpy.rpyToMatrix(*map(float, rpy)))


def _tf(T: np.ndarray) -> fcl.Transform:
    return fcl.Transform(np.asarray(T[:3, :3], dtype=float), np.asarray(T[:3, 3], dtype=float))


class ArmKinematics:
    """Forward kinematics and palm IK of one arm on the robot's Pinocchio model (gait frame)."""

    def __init__(self) -> None:
        self.model = pin.buildModelFromUrdf(str(URDF_PATH), pin.JointModelFreeFlyer())
        self.data = self.model.createData()
        self.q = pin.neutral(self.model)
        self._lower = {j.name: j.lower for j in JOINTS}
        self._upper = {j.name: j.upper for j in JOINTS}

    # --- configuration -----------------------------------------------------------------------
    def set_state(self, T_gait_base: np.ndarray, joints: Mapping[str, float]) -> None:
        """Pose the model: base at ``T_gait_base`` (4x4), joints by name [rad]."""
        q = self.q
        q[:3] = T_gait_base[:3, 3]
        q[3:7] = pin.Quaternion(np.asarray(T_gait_base[:3, :3], dtype=float)).coeffs()
        for name, v in joints.items():
            if self.model.existJointName(name):
                q[self.model.joints[self.model.getJointId(name)].idx_q] = float(v)
        pin.framesForwardKinematics(self.model, self.data, q)

    def arm_joints(self, side: str) -> list[str]:
        return [f"{side}_{s}" for s in ARM_SUFFIXES]

    def limits(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        names = self.arm_joints(side)
        return np.array([self._lower[n] for n in names]), np.array([self._upper[n] for n in names])

    def _idx(self, side: str) -> tuple[list[int], list[int]]:
        ids = [self.model.getJointId(n) for n in self.arm_joints(side)]
        return [self.model.joints[i].idx_q for i in ids], [self.model.joints[i].idx_v for i in ids]

    def arm_q(self, side: str) -> np.ndarray:
        iq, _ = self._idx(side)
        return self.q[iq].copy()

    def set_arm(self, side: str, qa: np.ndarray) -> None:
        iq, _ = self._idx(side)
        self.q[iq] = qa
        pin.framesForwardKinematics(self.model, self.data, self.q)

    def frame(self, name: str) -> np.ndarray:
        """A frame's pose (4x4) in the gait frame at the current configuration."""
        return np.array(self.data.oMf[self.model.getFrameId(name)].homogeneous)

    # --- IK ------------------------------------------------------------------------------------
    def solve_palm(self, side: str, T_target: np.ndarray, q0: np.ndarray | None = None,
                   iters: int = 200, tol: float = (2e-3, math.radians(1.0)), seed: int = 0,
                   restarts: int = 6) -> np.ndarray | None:
        """Arm joints putting ``side``'s palm at ``T_target`` (gait frame), or None.

        Damped least squares on the palm's 6-D error (position and rotation, world-aligned),
        clamped to the joint limits; restarts from seeded random configurations when the first
        solve (from ``q0``, default the current arm) does not converge.
        """
        lo, hi = self.limits(side)
        iq, iv = self._idx(side)
        fid = self.model.getFrameId(f"{side}_palm")
        rng = np.random.default_rng(seed)
        starts = [self.arm_q(side) if q0 is None else np.asarray(q0, dtype=float)]
        starts += [rng.uniform(np.maximum(lo, -2.5), np.minimum(hi, 2.5)) for _ in range(restarts)]
        target = pin.SE3(np.asarray(T_target[:3, :3], dtype=float), np.asarray(T_target[:3, 3], dtype=float))
        saved = self.q.copy()
        best = None
        for qa in starts:
            qa = np.clip(qa, lo, hi)
            for _ in range(iters):
                self.q[iq] = qa
                pin.framesForwardKinematics(self.model, self.data, self.q)
                cur = self.data.oMf[fid]
                e_p = target.translation - cur.translation
                e_r = pin.log3(target.rotation @ cur.rotation.T)
                if np.linalg.norm(e_p) < tol[0] and np.linalg.norm(e_r) < tol[1]:
                    best = qa.copy()
                    break
                pin.computeJointJacobians(self.model, self.data, self.q)
                J = pin.getFrameJacobian(self.model, self.data, fid, pin.LOCAL_WORLD_ALIGNED)[:, iv]
                e = np.concatenate([e_p, 0.3 * e_r])
                Jw = J.copy()
                Jw[3:] *= 0.3
                dq = Jw.T @ np.linalg.solve(Jw @ Jw.T + 1e-4 * np.eye(6), e)
                qa = np.clip(qa + np.clip(dq, -0.3, 0.3), lo, hi)
            if best is not None:
                break
        self.q[:] = saved
        pin.framesForwardKinematics(self.model, self.data, self.q)
        return best


@dataclass
class Obstacle:
    """One fcl collision object in the gait frame, with a name for the reports."""

    name: str
    obj: fcl.CollisionObject


class Obstacles:
    """A set of fcl obstacles in the gait frame."""

    def __init__(self) -> None:
        self.items: list[Obstacle] = []

    def box(self, name: str, T: np.ndarray, size: Sequence[float]) -> None:
        """A box of full ``size`` (x, y, z) centred at ``T`` (4x4)."""
        self.items.append(Obstacle(name, fcl.CollisionObject(fcl.Box(*map(float, size)), _tf(T))))

    def capsule(self, name: str, p0: np.ndarray, p1: np.ndarray, radius: float) -> None:
        p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
        d = p1 - p0
        L = float(np.linalg.norm(d))
        z = d / L if L > 1e-9 else np.array([0.0, 0.0, 1.0])
        x = np.cross(z, [1.0, 0, 0]) if abs(z[0]) < 0.9 else np.cross(z, [0, 1.0, 0])
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        T[:3, 3] = (p0 + p1) / 2
        self.items.append(Obstacle(name, fcl.CollisionObject(fcl.Capsule(float(radius), L), _tf(T))))

    def extend(self, other: Obstacles) -> None:
        self.items.extend(other.items)


class _ArmShapes:
    """fcl boxes of one arm's colliding links (URDF collision shapes + margin)."""

    def __init__(self, side: str, margin: float):
        self.links: list[tuple[str, np.ndarray, fcl.CollisionObject]] = []
        for link in LINKS:
            if not link.collide or not link.name.startswith(f"{side}_") or not any(
                    w in link.name for w in ("shoulder", "elbow", "wrist", "hand")):
                continue
            T = np.eye(4)
            T[:3, :3] = _rot(link.rpy)
            T[:3, 3] = link.xyz
            if link.shape == "box":
                geom = fcl.Box(*(float(s) + 2 * margin for s in link.size))
            else:
                r, length, axis = link.size
                geom = fcl.Cylinder(float(r) + margin, float(length) + 2 * margin)
                R_axis = {"x": _rot((0, math.pi / 2, 0)), "y": _rot((math.pi / 2, 0, 0)), "z": np.eye(3)}[axis]
                T[:3, :3] = T[:3, :3] @ R_axis
            self.links.append((link.name, T, fcl.CollisionObject(geom, fcl.Transform())))

    def place(self, kin: ArmKinematics) -> None:
        for name, T_link_shape, obj in self.links:
            obj.setTransform(_tf(kin.frame(name) @ T_link_shape))


@dataclass
class ArmPlan:
    """A planned arm motion: joint waypoints, the palm pose at each, and segment durations."""

    side: str
    joints: list[np.ndarray]
    palms: list[np.ndarray]
    durations: list[float]
    planning_time_s: float

    @property
    def duration(self) -> float:
        return float(sum(self.durations))


class ArmPlanner:
    """RRT-Connect in one arm's joint space with fcl validity against :class:`Obstacles`.

    Args:
        kinematics: the posed robot model (``ArmKinematics.set_state`` before planning).
        margin: added to every arm collision shape [m].
        seed: OMPL's RNG seed (plans are repeatable).
    """

    def __init__(self, kinematics: ArmKinematics | None = None, margin: float = COLLISION_MARGIN, seed: int = 0):
        self.kin = kinematics or ArmKinematics()
        self.margin = margin
        self.seed = int(seed)
        self._shapes: dict[str, _ArmShapes] = {}
        chest = next(l for l in LINKS if l.name == "chest_link")
        self._chest = (chest, fcl.CollisionObject(fcl.Box(*map(float, chest.size)), fcl.Transform()))
        self.checks = 0

    def shapes(self, side: str) -> _ArmShapes:
        if side not in self._shapes:
            self._shapes[side] = _ArmShapes(side, self.margin)
        return self._shapes[side]

    def collisions(self, side: str, qa: np.ndarray, obstacles: Obstacles, self_check: bool = True) -> list[str]:
        """Names of (arm link, obstacle) pairs in contact at arm joints ``qa``."""
        self.kin.set_arm(side, qa)
        shapes = self.shapes(side)
        shapes.place(self.kin)
        self.checks += 1
        hits = []
        req = fcl.CollisionRequest()
        for name, _, obj in shapes.links:
            for ob in obstacles.items:
                if fcl.collide(obj, ob.obj, req, fcl.CollisionResult()):
                    hits.append(f"{name}/{ob.name}")
        if self_check:
            link, cobj = self._chest
            T = np.eye(4)
            T[:3, 3] = link.xyz
            cobj.setTransform(_tf(self.kin.frame("chest_link") @ T))
            for name, _, obj in shapes.links:
                if name.endswith("_hand") and fcl.collide(obj, cobj, req, fcl.CollisionResult()):
                    hits.append(f"{name}/chest_link")
        return hits

    def plan(self, side: str, goal_palm: np.ndarray, obstacles: Obstacles, time_limit: float = 2.0,
             goal_q: np.ndarray | None = None) -> ArmPlan:
        """A collision-free joint-space motion of ``side``'s arm from its current joints to a
        configuration putting the palm at ``goal_palm`` (gait frame). Raises :class:`PlanningError`."""
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        kin = self.kin
        lo, hi = kin.limits(side)
        # Measured joints may sit a hair past a limit (encoder noise, a servo pushed to its stop).
        q_start = np.clip(kin.arm_q(side), lo + 1e-6, hi - 1e-6)
        kin.set_arm(side, q_start)
        saved = kin.q.copy()
        # The chest check only where the start itself is clear of it (the rest posture's hand
        # hangs close beside the hips, the margin may touch).
        self_check = not any(h.endswith("chest_link") for h in self.collisions(side, q_start, Obstacles()))
        start_hits = self.collisions(side, q_start, obstacles, self_check)
        if start_hits:
            kin.q[:] = saved
            raise PlanningError(f"the {side} arm already touches {', '.join(start_hits)} at its start")
        if goal_q is None:
            goal_q = None
            for k in range(4):  # IK solutions until one is collision-free
                qg = kin.solve_palm(side, goal_palm, q0=q_start if k == 0 else None, seed=self.seed + k)
                if qg is not None and not self.collisions(side, qg, obstacles, self_check):
                    goal_q = qg
                    break
            kin.q[:] = saved
            if goal_q is None:
                raise PlanningError(f"no collision-free {side} arm configuration reaches the pre-grasp "
                                    f"pose at {np.round(goal_palm[:3, 3], 3).tolist()}")
        n = len(lo)
        _seed_ompl(ou, self.seed + 1)
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for i in range(n):
            bounds.setLow(i, float(lo[i]))
            bounds.setHigh(i, float(hi[i]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)

        def valid(state) -> bool:
            qa = np.array([state[i] for i in range(n)])
            return not self.collisions(side, qa, obstacles, self_check)

        ss.setStateValidityChecker(valid)
        si = ss.getSpaceInformation()
        # ~0.03 rad between collision checks along a motion (of the space's longest extent).
        si.setStateValidityCheckingResolution(0.03 / si.getMaximumExtent() if si.getMaximumExtent() > 0 else 0.01)
        start, goal = space.allocState(), space.allocState()
        for i in range(n):
            start[i] = float(q_start[i])
            goal[i] = float(goal_q[i])
        ss.setStartAndGoalStates(start, goal)
        ss.setPlanner(og.RRTConnect(si))
        with _quiet_stdout():
            solved = ss.solve(time_limit)
            exact = bool(solved) and ss.haveExactSolutionPath()
            if exact:
                path = ss.getSolutionPath()
                ps = og.PathSimplifier(si)
                ps.reduceVertices(path)
                ps.collapseCloseVertices(path)
        t_plan = float(ss.getLastPlanComputationTime())
        if not exact:
            kin.q[:] = saved
            raise PlanningError(f"OMPL found no collision-free {side} arm motion in {time_limit:.1f} s")
        qs = [np.array([path.getState(k)[i] for i in range(n)]) for k in range(path.getStateCount())]
        # Densify: a palm waypoint at most every 0.15 rad (the controller interpolates in
        # Cartesian space between waypoints; dense waypoints keep it on the planned motion).
        dense = [qs[0]]
        for a, b in zip(qs[:-1], qs[1:]):
            k = max(1, int(math.ceil(float(np.max(np.abs(b - a))) / 0.15)))
            dense += [a + (b - a) * (j / k) for j in range(1, k + 1)]
        palms, durations = [], []
        for a, b in zip(dense[:-1], dense[1:]):
            kin.set_arm(side, b)
            palms.append(kin.frame(f"{side}_palm"))
            durations.append(max(0.15, float(np.max(np.abs(b - a))) / JOINT_SPEED))
        kin.q[:] = saved
        pin.framesForwardKinematics(kin.model, kin.data, kin.q)
        return ArmPlan(side, dense[1:], palms, durations, t_plan)


def joints_by_name(names: Iterable[str], q: Iterable[float]) -> dict[str, float]:
    return {n: float(v) for n, v in zip(names, q)}
