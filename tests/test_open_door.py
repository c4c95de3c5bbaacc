"""The ``open_door`` skill opens the latched door of the ``door`` scene for real (issue 7).

The skill sees the door only through the world model's ``door`` / ``door_hinge`` targets. The real
recogniser (keizoku/skills/recognition/) is being written at the same time by another helper, so
THIS TEST STANDS IN FOR IT: :class:`GroundTruthDoorRecogniser` writes the targets from the
simulator's ground truth, the way an on-board recogniser would report them - the door seen
relative to the robot's true base, placed in the map frame with the robot's own odometry (no
localization runs here, so map = gait frame) - with a fixed per-seed error of a few mm and a few
tenths of a degree. The integrator switches the mission to the real recogniser.

Ground truth also scores the outcome (``door_angle``, the robot's base, ``fell``); the skill and
the runner never see it.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from keizoku.executive import Runner
from keizoku.executive.behaviours import FallGuard
from keizoku.executive.loader import Mission
from keizoku.sim.backend import SimBackend
from keizoku.sim.scenes import door_angle
from keizoku.skills.open_door import DoorGeometry, DoorModel
from keizoku.world_model.estimator import Estimator
from keizoku.world_model.types import Target, matrix_to_pose6

DOOR_THICKNESS = 0.04  # the scene's door (the targets' origin is on its near face)


def _rotz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class GroundTruthDoorRecogniser(Estimator):
    """Test stand-in for the door recogniser: targets from ground truth plus a fixed small error.

    ``T_map_door = T_odom_base (controller) @ inv(T_world_base (true)) @ T_world_door (true)``,
    then the per-seed error (``xy_mm`` mm, ``yaw_deg`` deg) and an optional grip offset (a
    deliberately wrong target, for the missed-grasp test). Writes at 2 Hz while the door is closed
    (what a recogniser of a closed door reports); the door's pose is then frozen.
    """

    name = "test_door_recogniser"
    period = 0.5

    def __init__(self, sim: SimBackend, controller, seed: int, xy_mm: float = 4.0, yaw_deg: float = 0.4,
                 offset: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        self.sim, self.controller = sim, controller
        rng = np.random.default_rng([seed, 77])
        self.err_xy = rng.uniform(-1, 1, 2) * xy_mm / 1000
        self.err_z = rng.uniform(-1, 1) * xy_mm / 1000
        self.err_yaw = math.radians(rng.uniform(-1, 1) * yaw_deg)
        self.offset = np.asarray(offset, dtype=float)
        self.writes = 0
        self.history: list[tuple[float, float]] = []

    def _true(self) -> tuple[np.ndarray, np.ndarray]:
        m, d, info = self.sim.model, self.sim.data, self.sim.scene
        door = m.body(info.objects["door"]).id
        lever = m.body(info.objects["door_lever"]).id
        R = d.xmat[door].reshape(3, 3)
        T_door = np.eye(4)
        T_door[:3, :3] = R
        T_door[:3, 3] = d.xpos[lever] - R[:, 0] * DOOR_THICKNESS / 2  # lever axis on the near face
        T_hinge = T_door.copy()
        T_hinge[:3, 3] = [d.xpos[door][0], d.xpos[door][1], T_door[2, 3]]
        return T_door, T_hinge

    def update(self, frame, control, world) -> None:
        angle = door_angle(self.sim.model, self.sim.data, self.sim.scene)
        self.history.append((frame.stamp, math.degrees(angle)))  # scoring: the true door angle
        if angle > math.radians(0.5) and self.writes:
            return
        gt = self.sim.ground_truth()
        T_wb = np.eye(4)  # planar: a recogniser levels its view with the IMU
        T_wb[:3, :3] = _rotz(gt.yaw)
        T_wb[:3, 3] = gt.base_position
        T_ob = np.array(self.controller.status.target_base_pose) if self.controller.status else np.eye(4)
        T_ob[:3, :3] = _rotz(math.atan2(T_ob[1, 0], T_ob[0, 0]))
        T_map_world = T_ob @ np.linalg.inv(T_wb)
        E = np.eye(4)
        E[:3, :3] = _rotz(self.err_yaw)
        E[:3, 3] = [self.err_xy[0], self.err_xy[1], self.err_z]
        targets = {}
        for tid, T in zip(("door", "door_hinge"), self._true()):
            T = E @ T_map_world @ T
            if tid == "door":
                T[:3, 3] += T[:3, :3] @ self.offset
            targets[tid] = Target(tid, "door", matrix_to_pose6(T), np.eye(6) * 1e-4, frame.stamp,
                                  self.writes + 1)
        world.write("targets", targets, frame.stamp)
        self.writes += 1


def run_open_door(seed: int, offset=(0.0, 0.0, 0.0), max_seconds: float = 120.0, scene: str = "door", **params):
    """The skill on a door scene, lidar and cameras off; returns (runner, behaviour, figures)."""
    sim = SimBackend(scene, seed, lidar=False, camera=False)
    nodes = {}

    def build_tree(context):
        node = context.skill("open_door", name="open_door", seed=seed, **params)
        nodes["open_door"] = node
        return FallGuard(name="guard", child=node, context=context.skill_context)

    mission = Mission.from_function(build_tree, name="open_door_test", scene=scene, max_seconds=max_seconds)
    t0 = time.process_time()
    runner = Runner(mission, backend=sim)
    recogniser = GroundTruthDoorRecogniser(sim, runner.controller, seed, offset=offset)
    runner.add_estimator(recogniser)
    summary = runner.run()
    node = nodes["open_door"]
    gt = sim.ground_truth()
    figures = {
        "seed": seed, "success": summary.success, "reason": summary.failure_reason or node.reason,
        "door_deg": math.degrees(door_angle(sim.model, sim.data, sim.scene)),
        "believed_open_deg": math.degrees(node.opened), "turned_deg": math.degrees(node.turned),
        "unlatched_deg": math.degrees(node.unlatched), "strokes": node.strokes, "attempts": node.attempts,
        "fell": sim.fell(), "base_x": float(gt.base_position[0]), "door_x": sim.scene.params["door_x"],
        "sim_s": sim.time, "cpu_s": time.process_time() - t0,
        "reach_executed": node.report.get("reach_executed"),
    }
    print(figures)
    for line in node.log_lines:
        t = float(line.split()[0][2:])
        true = next((a for ts, a in recogniser.history if ts >= t), recogniser.history[-1][1])
        print(f"   {line}   [true door {true:.0f} deg]")
    return runner, node, figures


def test_door_model_matches_the_recognised_frame():
    """The object model's grip sits where the scene's grip site is (closed door, lever at rest)."""
    T = np.eye(4)
    g = DoorGeometry(T, np.array([0.04, 0.835, 0.0]), DoorModel())
    grip = g.grip()
    # scene: lever axis 0.05 m off the face, the grip on the lever's face 0.08 m toward the hinge
    assert grip[:3, 3] == pytest.approx([-0.061, 0.08, 0.0])
    assert grip[:3, 2] == pytest.approx([1.0, 0.0, 0.0])  # palm normal into the door
    assert grip[:3, 0] == pytest.approx([0.0, 0.0, -1.0])  # fingers down
    turned = g.grip(0.0, math.radians(60))
    assert turned[2, 3] < -0.06  # the lever's free end goes down
    opened = g.grip(math.radians(30), 0.0)
    assert opened[0, 3] > 0.3  # away from the robot
    # A door hinged on the other side is the mirror image (untested in a scene: none has one).
    m = DoorGeometry(T, np.array([0.04, -0.835, 0.0]), DoorModel())
    assert m.h == -1.0
    mirror = np.diag([1.0, -1.0, 1.0])
    for a, b in ((g.grip(), m.grip()), (g.grip(0.3, 0.9), m.grip(0.3, 0.9))):
        assert b[:3, 3] == pytest.approx(mirror @ a[:3, 3])
        assert b[:3, 2] == pytest.approx(mirror @ a[:3, 2])  # palm normals mirror
    pg, ng = g.face_point(0.42, 0.5, 0.25)
    pm, nm = m.face_point(0.42, 0.5, 0.25)
    assert pm == pytest.approx(mirror @ pg) and nm == pytest.approx(mirror @ ng)


def test_door_model_matches_the_scene_grip_site():
    """Placed at the true door frame, the object model's grip is the scene's grasp site (scoring
    the model against the scene it mirrors; the skill never sees this)."""
    sim = SimBackend("door", 3, lidar=False, camera=False)
    T_door, T_hinge = GroundTruthDoorRecogniser(sim, None, 3)._true()
    hinge_d = (np.linalg.inv(T_door) @ np.append(T_hinge[:3, 3], 1.0))[:3]
    g = DoorGeometry(T_door, hinge_d)
    site = sim.model.site("door_lever_grip_near").id
    grip = g.grip()
    assert np.linalg.norm(grip[:3, 3] - sim.data.site_xpos[site]) < 1e-6
    assert np.allclose(grip[:3, :3], sim.data.site_xmat[site].reshape(3, 3), atol=1e-6)
    assert g.h == 1.0 and g.radius == pytest.approx(0.835, abs=1e-6)


def test_arm_planner_reaches_the_pregrasp_around_the_door_model():
    """OMPL + fcl: from the standing posture to the lever's pre-grasp; every waypoint clear."""
    from keizoku.robot.description import STAND_POSTURE
    from keizoku.skills.arm_planning import ArmKinematics, ArmPlanner, PlanningError

    kin = ArmKinematics()
    T_base = np.eye(4)
    T_base[:3, 3] = (0.0, 0.0, 0.98)
    kin.set_state(T_base, STAND_POSTURE)
    T_door = np.eye(4)
    T_door[:3, 3] = (0.40, -0.21, 1.0)  # the skill's stance: lever axis 0.39 m ahead, 0.30 m right
    g = DoorGeometry(T_door, np.array([0.04, 0.835, 0.0]))
    pre = g.grip()
    pre[:3, 3] -= 0.08 * pre[:3, 2]
    planner = ArmPlanner(kin, seed=0)
    obstacles = g.obstacles()
    plan = planner.plan("right", pre, obstacles, time_limit=2.0)
    assert np.linalg.norm(plan.palms[-1][:3, 3] - pre[:3, 3]) < 0.005
    for q in plan.joints:
        assert not planner.collisions("right", q, obstacles)
    # A goal inside the door panel cannot be reached.
    inside = g.grip()
    inside[:3, 3] += 0.08 * inside[:3, 2]
    with pytest.raises(PlanningError):
        planner.plan("right", inside, obstacles, time_limit=0.5)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_open_door_unlatches_opens_60_deg_without_falling(seed):
    """Seed 0 also walks through (1 m past the door plane); 1 and 2 stop at the open door (CPU budget)."""
    through = 1.0 if seed == 0 else 0.0
    _, _, f = run_open_door(seed, walk_through=through)
    assert f["success"], f["reason"]
    assert not f["fell"]
    assert f["turned_deg"] >= 45.0 and f["unlatched_deg"] >= 3.0
    assert f["door_deg"] >= 60.0  # ground truth: scoring
    # The skill's own figure is a lower bound of the truth and itself past 60 deg.
    assert 60.0 <= f["believed_open_deg"] <= f["door_deg"] + 3.0
    if through:
        assert f["base_x"] > f["door_x"] + 0.9  # through the doorway


@pytest.mark.slow
def test_missed_grasp_is_detected_and_reported():
    """A door target 10 cm above the real handle: the hand closes on nothing, twice."""
    _, node, f = run_open_door(1, offset=(0.0, 0.0, 0.10), walk_through=0.0)
    assert not f["success"]
    assert "missed grasp" in f["reason"] and "closed on nothing" in f["reason"]
    assert node.attempts == 2
    assert f["door_deg"] < 1.0 and not f["fell"]


@pytest.mark.parametrize("params, expected", [
    ({}, "no 'door' target in the world model"),
    ({"turn_deg": 80.0}, "turn_deg must be past the latch"),
    ({"min_open_deg": 95.0}, "min_open_deg <= open_deg"),
])
def test_refuses_without_a_door_or_with_bad_parameters(params, expected):
    """One-line reasons, nothing moved (flat floor, no recogniser: no targets)."""
    sim = SimBackend("flat", 0, lidar=False, camera=False)
    nodes = {}

    def build_tree(context):
        nodes["n"] = context.skill("open_door", name="open_door", **params)
        return nodes["n"]

    runner = Runner(Mission.from_function(build_tree, name="refuse", scene="flat", max_seconds=5.0), backend=sim)
    summary = runner.run()
    assert not summary.success
    assert expected in nodes["n"].reason and "\n" not in nodes["n"].reason
    assert sim.time < 3.0
