"""The carry skills on the simulated robot: pick the box up from a table, walk 2 m holding it, place it.

GROUND TRUTH IN THIS FILE. The box recogniser is another helper's (checkerboard + PnP); these tests
stand in for it with ``GroundTruthBox``, an estimator that writes the world-model target ``box``
from the simulator's true box pose, seen from the robot's true base and placed in the map with the
controller's odometry (as a camera-based recogniser would), plus a few mm / tenths of a degree of
seeded noise. Scoring (lifted, held, resting on the table top, not fallen) also reads ground truth.
The skills themselves see only the world model and the controller.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import py_trees
import pytest

from keizoku.benchmarks.walking import GroundTruthScorer
from keizoku.executive import Mission, Runner
from keizoku.sim.backend import SimBackend
from keizoku.sim.robot import CAMERA_HEIGHT, CAMERA_WIDTH
from keizoku.sim.scenes import BOX_SIZE
from keizoku.skills.carry import APPROACH_DISTANCE, box_stance
from keizoku.world_model.estimator import Estimator
from keizoku.world_model.types import CarriedObject, Target

S = py_trees.common.Status


def _matrix(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def _pose6(T: np.ndarray) -> np.ndarray:
    R = T[:3, :3]
    return np.array([T[0, 3], T[1, 3], T[2, 3], math.atan2(R[2, 1], R[2, 2]),
                     math.asin(max(-1.0, min(1.0, -R[2, 0]))), math.atan2(R[1, 0], R[0, 0])])


class GroundTruthBox(Estimator):
    """TEST STAND-IN FOR THE RECOGNISER: the ``box`` target from ground truth plus noise.

    ``T_map_box = T_map_base(odometry) inv(T_world_base) T_world_box`` (true base and box), with
    ``sigma_m`` / ``sigma_deg`` of noise per detection and an optional ``bias`` (x, y, z in the box
    frame) for the first ``biased`` detections (a misrecognition, to make a grasp miss).
    """

    name = "ground_truth_box"
    period = 0.5

    def __init__(self, sim: SimBackend, seed: int, sigma_m: float = 0.003, sigma_deg: float = 0.3,
                 bias: tuple[float, float, float] = (0.0, 0.0, 0.0), biased: int = 0):
        self.sim, self.rng = sim, np.random.default_rng([seed, 77])
        self.sigma_m, self.sigma_deg = sigma_m, sigma_deg
        self.bias, self.biased, self.count = np.array(bias), biased, 0

    def update(self, frame, control, world) -> None:
        if control is None:
            return
        gt = self.sim.ground_truth()
        T_wb = _matrix(gt.base_position, gt.base_rotation)
        T_wbox = _matrix(*gt.body_poses["box"])
        if self.count < self.biased:
            T_wbox = T_wbox @ _matrix(self.bias, np.eye(3))
        T = np.asarray(control.target_base_pose) @ np.linalg.inv(T_wb) @ T_wbox
        pose = _pose6(T)
        pose[:3] += self.rng.normal(0.0, self.sigma_m, 3)
        pose[3:] += np.radians(self.rng.normal(0.0, self.sigma_deg, 3))
        self.count += 1
        prev = (world.value("targets") or {}).get("box")
        n = 1 if prev is None else prev.detections + 1
        targets = dict(world.value("targets") or {})
        targets["box"] = Target("box", "box", pose, np.diag([1e-5] * 3 + [1e-4] * 3), frame.stamp, n)
        world.write("targets", targets, frame.stamp)


def _scene(scene: str, seed: int) -> SimBackend:
    """The scene with the robot started near the box (SET-UP, test only, simulator internals).

    The robot starts 0.7 m from the box's board face, facing it, instead of at the world origin:
    the walk there (through the door in drc_indoor) is the mission's, not the carry skills', and
    the tests' CPU budget is better spent on the carry.
    """
    sim = SimBackend(scene, seed, lidar=False, camera=False)
    p, R = sim.ground_truth().body_poses["box"]
    x, y, yaw = box_stance((p[0], p[1], math.atan2(R[1, 0], R[0, 0])), APPROACH_DISTANCE + 0.1)
    sim._place_robot(x, y, yaw)
    mujoco.mj_forward(sim.model, sim.data)
    sim._frame = sim._sense()
    return sim


class Trial:
    """One carry trial: approach, pick_up, walk 1 m back and 1 m forward holding it, place."""

    def __init__(self, scene: str, seed: int, bias=(0.0, 0.0, 0.0), biased: int = 0, carry: bool = True,
                 skills=None):
        self.sim = sim = _scene(scene, seed)
        self.table_h = sim.scene.params["table_height"]
        self.recogniser = GroundTruthBox(sim, seed, bias=bias, biased=biased)
        self.path_m = 0.0  # true base path length while walking with the box (sway included)
        self.carry_start = None  # true base xy when the carry walk began
        self.farthest_m = 0.0  # farthest true base distance from there
        self.held_while_walking = True
        self.carried_seen = False
        self.box_low_z = math.inf  # lowest true box centre while walking with it
        self._last_xy = None
        self.carry = carry
        self.runner = Runner(Mission.from_function(self.build, name="carry_test", max_seconds=150.0),
                             backend=sim, default_estimators=False, skills=skills)
        self.runner.add_estimator(self.recogniser)
        self.scorer = GroundTruthScorer(sim, self.runner.controller)  # map = gait frame at start
        self.runner.on_tree_tick.append(self._watch)

    def world_to_map(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        s = self.scorer
        c, sn = math.cos(-s.dyaw), math.sin(-s.dyaw)
        dx, dy = x - s.mid_w[0], y - s.mid_w[1]
        return s.mid_g[0] + c * dx - sn * dy, s.mid_g[1] + sn * dx + c * dy, yaw - s.dyaw

    def _box_target(self):
        t = (self.runner.world.value("targets") or {}).get("box")
        return None if t is None else (t.pose[0], t.pose[1], t.pose[5])

    def build(self, ctx):
        self.stance0 = None

        def approach():
            b = self._box_target()
            return None if b is None else box_stance(b, APPROACH_DISTANCE)

        def remember():
            if self.stance0 is None:
                self.stance0 = approach()
            return self.stance0

        def back():
            x, y, yaw = remember()
            return x - 1.0 * math.cos(yaw), y - 1.0 * math.sin(yaw), yaw

        # The place point: 5 cm along the table from where the box stood (from ground truth: a
        # mission author's known surface), the table's true height.
        p, R = self.sim.ground_truth().body_poses["box"]
        self.place_world = (p[0] + 0.05 * R[0, 0], p[1] + 0.05 * R[1, 0], math.atan2(R[1, 0], R[0, 0]))

        def place_at():
            bx, by, byaw = self.world_to_map(*self.place_world)
            return bx, by, byaw + math.pi / 2
        nodes = [ctx.skill("walk", name="approach", goal=approach), ctx.skill("pick_up", name="pick_up")]
        if self.carry:
            nodes += [ctx.skill("walk", name="carry_back", goal=back),
                      ctx.skill("walk", name="carry_forward", goal=remember),
                      ctx.skill("place", name="place", at=place_at, height=self.table_h)]
        root = py_trees.composites.Sequence("carry", memory=True, children=nodes)
        return root

    def _watch(self, runner) -> None:
        tasks = runner.current_tasks()
        walking = any(t.startswith("carry_") for t in tasks)
        xy = self.sim.ground_truth().base_position[:2].copy()
        if walking and self._last_xy is not None:
            self.path_m += float(np.linalg.norm(xy - self._last_xy))
            self.held_while_walking &= self.sim.read().hand_state == {"left": "holding", "right": "holding"}
            self.carried_seen |= isinstance(runner.world.value("carried_object"), CarriedObject)
            self.box_low_z = min(self.box_low_z, float(self.box()[0][2]))
        if walking:
            if self.carry_start is None:
                self.carry_start = xy
            self.farthest_m = max(self.farthest_m, float(np.linalg.norm(xy - self.carry_start)))
        self._last_xy = xy if walking else None

    def run(self):
        self.summary = self.runner.run()
        return self

    def box(self):
        return self.sim.ground_truth().body_poses["box"]

    def node(self, name: str):
        return next(n for n in self.runner.tree.nodes if n.name == name)


BOX_WEIGHT_N = 4.0 * 9.81


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["table", "drc_indoor"])
def test_pick_up_carry_2m_and_place(scene):
    """Seed 0 of each scene; seeds 1-2 are run as an experiment (tests' CPU budget)."""
    t = Trial(scene, 0).run()
    s = t.summary
    assert s.success, s.failure_reason
    assert not t.sim.fell()
    pick = t.node("pick_up")
    assert pick.attempts == 1 and not pick.misses
    assert pick.carried_weight_n > 0.8 * BOX_WEIGHT_N  # the wrists carried the box after the lift
    # Held through 2 m of walking: both welds engaged, the box well above the table top.
    assert t.carried_seen and t.held_while_walking
    # 1 m back and 1 m forward again (ground truth): out at least 0.95 m, then back within 0.1 m.
    assert t.farthest_m >= 0.95, f"walked only {t.farthest_m:.2f} m away holding the box"
    assert np.linalg.norm(t.sim.ground_truth().base_position[:2] - t.carry_start) < 0.35  # after place's step back
    assert t.path_m >= 1.9
    assert t.box_low_z > t.table_h + BOX_SIZE[2] / 2 + 0.1
    # Resting on the table top, upright, still, near the requested point; hands open, nothing carried.
    p, R = t.box()
    assert abs(p[2] - (t.table_h + BOX_SIZE[2] / 2)) < 0.01, p
    assert R[2, 2] > math.cos(math.radians(3.0))
    assert np.hypot(p[0] - t.place_world[0], p[1] - t.place_world[1]) < 0.05
    dof = t.sim.model.joint("box_free").dofadr[0]
    assert np.linalg.norm(t.sim.data.qvel[dof:dof + 3]) < 0.02
    assert t.sim.read().hand_state == {"left": "open", "right": "open"}
    assert t.runner.world.value("carried_object") is None


@pytest.mark.slow
def test_missed_grasp_is_retried_once_then_fails_with_the_reason():
    """The recogniser places the box 4 cm off along its depth (the fingers' direction): the palms
    close 4 cm from the grasp frames, so the hands report "closed", not "holding" (or a palm
    misses the face). The skill retries once from a fresh (equally wrong) recognition, then fails.
    (With the bias lifted after the first miss, the retry succeeds: an experiment, not a test.)"""
    t = Trial("table", 1, bias=(0.0, 0.04, 0.0), biased=10**6, carry=False)
    # While it waits for the fresh recognition, the head camera looks at the box: the box's centre
    # is in its image (with the head at rest it is below the image).
    in_view = []
    fovy = math.radians(float(t.sim.model.camera("head_camera").fovy[0]))

    def watch(runner) -> None:
        pick = next((n for n in runner.tree.nodes if n.name == "pick_up"), None)
        if pick is None or getattr(pick, "_phase", "") != "back_off" or pick.in_phase() < 0.9:
            return
        cam = t.sim.data.body("head_camera")  # x along the optical axis, z up
        p = np.asarray(cam.xmat).reshape(3, 3).T @ (t.box()[0] - cam.xpos)
        h, w = CAMERA_HEIGHT, CAMERA_WIDTH
        half_v = fovy / 2
        half_h = math.atan(math.tan(half_v) * w / h)
        in_view.append(abs(math.atan2(p[2], p[0])) < half_v and abs(math.atan2(p[1], p[0])) < half_h)

    t.runner.on_tree_tick.append(watch)
    t.run()
    s = t.summary
    assert not s.success
    pick = t.node("pick_up")
    assert in_view and all(in_view), in_view
    assert pick.attempts == 2 and len(pick.misses) == 2
    assert "missed grasp after 2 attempts" in pick.reason
    assert all("closed on nothing" in m or "no palm contact" in m for m in pick.misses), pick.misses
    assert "pick_up" in s.failure_reason
    assert not t.sim.fell()
    p, R = t.box()  # still on the table, upright
    assert abs(p[2] - (t.table_h + BOX_SIZE[2] / 2)) < 0.01 and R[2, 2] > math.cos(math.radians(3.0))
    assert t.sim.read().hand_state == {"left": "open", "right": "open"}
    assert t.runner.world.value("carried_object") is None


def test_box_model_matches_the_scene_grasp_sites():
    """The skill-side box model (mirrored constants) against the scene's box (scene info only)."""
    from keizoku.sim.scenes import BOX_MASS
    from keizoku.skills import carry

    assert carry.BOX_SIZE == tuple(BOX_SIZE) and carry.BOX_MASS == BOX_MASS
    sim = SimBackend("table", 0, lidar=False, camera=False)
    m, d = sim.model, sim.data
    T_box = _matrix(d.xpos[m.body("box").id], d.xmat[m.body("box").id].reshape(3, 3))
    for side in ("left", "right"):
        sid = m.site(f"box_grasp_{side}").id
        T_site = np.linalg.inv(T_box) @ _matrix(d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3))
        assert np.allclose(T_site, carry.GRASP_FRAMES[side], atol=1e-6)
    # The toe-in turns the fingers toward the box centre, about the vertical through the grasp point.
    T = carry.palm_targets(np.eye(4), toe_in=math.radians(7.0))
    assert T["left"][0, 0] > 0 and T["right"][0, 0] < 0  # fingers (x) lean toward the box's centre
    assert np.allclose(T["left"][:3, 3], carry.GRASP_FRAMES["left"][:3, 3])


def test_surface_height_from_the_detected_planes():
    from keizoku.skills.carry import surface_height_from_planes
    from keizoku.world_model.types import Plane

    def square(cx, cy, z, half):
        poly = np.array([[cx - half, cy - half, z], [cx + half, cy - half, z], [cx + half, cy + half, z],
                         [cx - half, cy + half, z]])
        return Plane(np.array([0.0, 0.0, 1.0]), -z, 100, poly, np.array([cx, cy, z]), (2 * half) ** 2)

    planes = (square(0.0, 0.0, 0.0, 5.0), square(2.0, 1.0, 0.75, 0.3))  # floor (too low) and a table top
    assert surface_height_from_planes(planes, 2.1, 1.1) == pytest.approx(0.75)
    assert surface_height_from_planes(planes, 3.0, 1.0) is None  # floor only
    T_map_odom = np.eye(4)
    T_map_odom[:3, 3] = [1.0, 0.0, 0.0]  # the map is the odometry frame shifted 1 m
    assert surface_height_from_planes(planes, 3.1, 1.1, T_map_odom) == pytest.approx(0.75)
