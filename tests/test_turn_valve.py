"""The turn_valve skill on the simulated robot in the ``valve`` scene.

The valve target here comes from :class:`ValveStandIn`, a *test-only* stand-in for the valve
recogniser (another helper is writing the real one in ``keizoku/skills/recognition/``; the
integrator switches the mission to it). It reads the simulator's ground truth - the wheel's pose
relative to the robot's true base, as a head sensor would measure it - adds a few millimetres and
a fraction of a degree of noise (a per-trial bias plus per-detection jitter), and places it in
the map frame with the robot's own pose estimate (here the controller's odometry: no
localization runs, so the map frame is the gait frame at start). Ground truth appears only there
and in the scoring (``valve_turns``, ``fell``); the skill never sees it.
"""

from __future__ import annotations

import math

import numpy as np
import py_trees
import pytest

from keizoku.executive import Mission, Runner
from keizoku.sim.backend import SimBackend
from keizoku.sim.scenes import valve_turns
from keizoku.skills.manipulation import (
    AngleTracker,
    angle_about_axis,
    arc_path,
    frame_from_axes,
    rotate_about_axis,
    sensor_in_palm,
    standoff,
)
from keizoku.skills.turn_valve import ValveModel, ValveStance, valve_stance
from keizoku.world_model.estimator import Estimator
from keizoku.world_model.estimators import StandingCloudBuilder
from keizoku.world_model.types import StandingFix, Target, matrix_to_pose6

S = py_trees.common.Status


class ValveStandIn(Estimator):
    """Test-only valve 'recogniser' from ground truth plus noise (see the module docstring).

    Args:
        sim: the backend (ground truth: test only).
        seed: noise seed.
        offset: a deliberate error (dx, dy, dz) [m] in the valve target's frame (a bad recognition).
        bias_m, bias_deg: per-trial bias bounds; jitter_m, jitter_deg: per-detection sigma.
    """

    name = "valve_stand_in"
    period = 0.5

    def __init__(self, sim: SimBackend, seed: int = 0, offset=(0.0, 0.0, 0.0), bias_m: float = 0.004,
                 bias_deg: float = 0.5, jitter_m: float = 0.002, jitter_deg: float = 0.2, fix_offset=None):
        self.sim = sim
        # With fix_offset, the target also carries a standing fix (as ValveRecogniser's on the
        # standing cloud): the wheel relative to the measured base, off by fix_offset (target
        # frame), once the feet have stood still for a lidar revolution's 1 s.
        self.fix_offset = None if fix_offset is None else np.asarray(fix_offset, dtype=float)
        self._since: float | None = None
        self.rng = np.random.default_rng([seed, 77])
        self.offset = np.asarray(offset, dtype=float)
        self.bias = np.r_[self.rng.uniform(-bias_m, bias_m, 3), np.radians(self.rng.uniform(-bias_deg, bias_deg, 3))]
        self.jitter = np.r_[[jitter_m] * 3, [math.radians(jitter_deg)] * 3]
        self.detections = 0

    def true_target_world(self) -> np.ndarray:
        """The wheel in the target convention (x = axis into the wall, z up), world frame."""
        d = self.sim.data
        b = self.sim.model.body(self.sim.scene.objects["valve_body"]).id
        R_b = d.xmat[b].reshape(3, 3)  # body: x up, y left, z out of the wall
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = -R_b[:, 2], R_b[:, 1], R_b[:, 0]
        T[:3, 3] = d.xpos[b]
        # The body turns with the wheel; the target's z is the vertical (the wheel is symmetric).
        T[:3, 1] = np.cross([0, 0, 1.0], T[:3, 0])
        T[:3, 1] /= np.linalg.norm(T[:3, 1])
        T[:3, 2] = np.cross(T[:3, 0], T[:3, 1])
        return T

    def update(self, frame, control, world) -> None:
        if control is None:
            return
        gt = self.sim.ground_truth()
        T_wb = np.eye(4)
        T_wb[:3, :3], T_wb[:3, 3] = gt.base_rotation, gt.base_position
        T_base_valve = np.linalg.inv(T_wb) @ self.true_target_world()
        T_map = np.array(control.target_base_pose) @ T_base_valve  # the robot's own pose estimate
        T_map[:3, 3] += T_map[:3, :3] @ self.offset
        pose = matrix_to_pose6(T_map) + self.bias + self.jitter * self.rng.standard_normal(6)
        self.detections += 1
        fix = None
        if self.fix_offset is not None:
            still = StandingCloudBuilder.standing_still(control)
            self._since = (self._since if self._since is not None else frame.stamp) if still else None
            if self._since is not None and frame.stamp - self._since >= 1.0:
                T_gait = StandingCloudBuilder.base_pose(control) @ T_base_valve
                T_gait[:3, 3] += T_gait[:3, :3] @ self.fix_offset
                fix = StandingFix(matrix_to_pose6(T_gait), np.diag(self.jitter ** 2), self._since, frame.stamp)
        entry = world.get("targets")
        targets = dict(entry.value) if entry is not None and entry.value else {}
        targets["valve"] = Target("valve", "valve_wheel stand-in", pose, np.diag(self.jitter ** 2),
                                  frame.stamp, self.detections, standing=fix)
        world.write("targets", targets, frame.stamp)


class OffsetStance:
    """The skill's stance planner with a deliberate error: (forward, left, yaw) [m, m, rad] in the
    stance's own frame (a walk that ends a few cm off the planned stance: the mission's is 1-3 cm
    after a long walk). Within the skill's stance tolerance the skill turns from there."""

    def __init__(self, hand: str, error=(0.0, 0.0, 0.0)):
        self.planner, self.error = ValveStance(hand), tuple(float(v) for v in error)

    def __call__(self, recognition):
        x, y, yaw = self.planner(recognition)
        dx, dy, dyaw = self.error
        return (x + dx * math.cos(yaw) - dy * math.sin(yaw), y + dx * math.sin(yaw) + dy * math.cos(yaw), yaw + dyaw)


def valve_runner(seed: int, offset=(0.0, 0.0, 0.0), turns: float = 1.0, hand: str = "right",
                 direction: str = "ccw", max_seconds: float = 90.0, stance_error=(0.0, 0.0, 0.0), fix_offset=None):
    """A runner that approaches the valve (recognise-while-moving on the stand-in's target, to the
    skill's stance, off by ``stance_error``: see :class:`OffsetStance`) and turns it. Returns
    (runner, turn_valve node, stand-in)."""
    sim = SimBackend("valve", seed, lidar=False, camera=False)
    nodes = {}

    def build(ctx):
        approach = ctx.approach(name="approach_valve", target="valve", planner=OffsetStance(hand, stance_error),
                                latency=0.3, initial_goal=(1.6, 0.0, 0.0))
        turn = ctx.skill("turn_valve", name="turn_valve", turns=turns, hand=hand, direction=direction)
        nodes["turn"] = turn
        return py_trees.composites.Sequence(name="valve", memory=True, children=[approach, turn])

    runner = Runner(Mission.from_function(build, name="turn_valve_test", max_seconds=max_seconds), backend=sim,
                    default_estimators=False)
    stand_in = ValveStandIn(sim, seed, offset, fix_offset=fix_offset)
    runner.add_estimator(stand_in)
    return runner, nodes["turn"], stand_in


def valve_run(seed: int, **kwargs):
    """:func:`valve_runner` run to the end: (runner, summary, turn_valve node, stand-in)."""
    runner, node, stand_in = valve_runner(seed, **kwargs)
    return runner, runner.run(), node, stand_in


# --- geometry (fast) ------------------------------------------------------------------------------
def test_rim_grip_frames_match_the_scene_grasp_sites():
    """The skill's object model puts its grip frames where the scene's rim sites are (2 seeds of
    the scene's randomisation; the sim is read here to check the model, never by the skill)."""
    for seed in (0, 1):
        sim = SimBackend("valve", seed, lidar=False, camera=False)
        T_v = ValveModel.frame(ValveStandIn(sim).true_target_world())
        m, d = sim.model, sim.data
        for site in sim.scene.graspables["valve"]:
            angle = math.radians(int(site[-3:]))
            G = ValveModel().grip_frame(T_v, ValveModel().nearest_grip(0.0, angle))
            sid = m.site(site).id
            assert np.linalg.norm(G[:3, 3] - d.site_xpos[sid]) < 1e-9
            R = d.site_xmat[sid].reshape(3, 3)
            assert np.allclose(G[:3, :3], R, atol=1e-9), site


def test_arc_and_angle_helpers():
    c, axis = np.array([2.0, 0.0, 1.0]), np.array([-1.0, 0.0, 0.0])
    T = frame_from_axes([0, 0, 1], [1, 0, 0], c + [0, 0, 0.2])
    path = arc_path(T, c, axis, math.radians(95.0))
    assert len(path) == 10 and np.allclose(path[-1], rotate_about_axis(T, c, axis, math.radians(95.0)))
    tracker = AngleTracker()
    angles = [tracker.update(angle_about_axis(P[:3, 3], c, axis, [0, 0, 1])) for P in
              arc_path(T, c, axis, math.radians(400.0))]
    assert angles[-1] == pytest.approx(math.radians(400.0))  # unwrapped past a full turn (Eq. 5.1's n)
    assert np.allclose(standoff(T, 0.1)[:3, 3], T[:3, 3] - 0.1 * T[:3, 2])
    assert sensor_in_palm("right") == pytest.approx((-0.07, 0.0, -0.045), abs=1e-5)
    x, y, yaw = valve_stance((2.0, 0.5, 1.2, 0.0, 0.0, math.pi / 2), "right")
    assert (x, y, yaw) == pytest.approx((2.10, 0.0, math.pi / 2))  # 0.50 m back, 0.10 m to the right
    assert valve_stance((2.0, 0.5, math.pi / 2), "right") == pytest.approx((2.10, 0.0, math.pi / 2))
    # A low wheel: closer (0.6 m per metre below 1.095 m, to 0.46 m), also above a raised floor.
    assert valve_stance((2.0, 0.5, 1.045, 0.0, 0.0, math.pi / 2))[1] == pytest.approx(0.5 - 0.47)
    assert valve_stance((2.0, 0.5, 1.245, 0.0, 0.0, math.pi / 2), floor_z=0.2)[1] == pytest.approx(0.5 - 0.47)
    assert valve_stance((2.0, 0.5, 0.5, 0.0, 0.0, math.pi / 2))[1] == pytest.approx(0.5 - 0.46)


# --- on the simulator (slow) ----------------------------------------------------------------------
@pytest.mark.slow
def test_turns_the_valve_a_full_turn_without_falling():
    runner, summary, node, _ = valve_run(0)
    sim = runner.backend
    turns = valve_turns(sim.model, sim.data, sim.scene)  # ground truth: scoring only
    assert summary.success, (summary.failure_reason, node.strokes)
    assert not sim.fell()
    assert turns >= 1.0, (turns, node.strokes)
    # The skill's own count (measured hand motion) agrees with the wheel to a few degrees.
    assert abs(math.degrees(node.turned) - 360 * turns) < 10.0, (node.turned, turns)
    assert len(node.strokes) >= 3 and all(s["held"] for s in node.strokes)
    assert sim.read().hand_state["right"] == "open"


def test_the_grasp_goes_where_the_standing_fix_puts_the_wheel_not_the_map_target():
    # The map target 5 cm high (where the wheel is in the map frame, read back through a pose
    # that has moved since): alone it misses the rim (the next test). The standing fix is right.
    runner, node, _ = valve_runner(1, offset=(0.0, 0.0, 0.05), fix_offset=(0.0, 0.0, 0.0))
    assert runner.run_until(lambda r: len(getattr(node, "grasps", ())) >= 1, timeout=60.0), node.stage
    assert node.grasps[0]["source"] == "standing" and node.grasps[0]["ok"], node.grasps
    assert node.walks == 0 and not node.misses
    assert not runner.backend.fell()


@pytest.mark.slow
def test_a_stance_the_standing_fix_puts_out_of_reach_is_corrected_before_the_grasp():
    # The map target 4 cm deep into the wall: the approach stops 4 cm short of the stance and the
    # map-based check cannot see it. After the crouch the fix does: stand up, step, crouch, grasp.
    runner, node, _ = valve_runner(0, offset=(0.04, 0.0, 0.0), fix_offset=(0.0, 0.0, 0.0))
    assert runner.run_until(lambda r: len(getattr(node, "grasps", ())) >= 1, timeout=60.0), node.stage
    assert node.walks == 1, node.walks
    d, a, _ = node._stance_error()
    assert d <= 0.02 and a <= math.radians(2.0)
    assert node.grasps[0]["source"] == "standing" and node.grasps[0]["ok"], node.grasps
    assert not runner.backend.fell()


@pytest.mark.slow
def test_a_missed_grasp_is_detected_retried_and_reported():
    # A recognition 10 cm off along the wheel's vertical: the palm closes on air twice.
    runner, summary, node, _ = valve_run(1, offset=(0.0, 0.0, 0.10))
    sim = runner.backend
    assert not summary.success
    assert node.status is S.FAILURE
    assert "missed grasp" in node.reason and "retry" in node.reason, node.reason
    assert len(node.misses) == 2 and node.turned == 0.0
    assert abs(valve_turns(sim.model, sim.data, sim.scene)) < 0.05  # it did not claim a turn it did not make
    assert not sim.fell()


@pytest.mark.slow
def test_the_retry_reaches_from_a_detection_made_after_the_arm_cleared_the_wheel():
    # The recogniser is 10 cm off while the arm is up (a view the arm spoils) and right once the
    # palm is back at rest: the retry must not re-read the estimate that just missed, but wait,
    # palm at rest, for a newer detection, and grasp from that.
    runner, node, stand_in = valve_runner(1, offset=(0.0, 0.0, 0.10))
    assert runner.run_until(lambda r: bool(getattr(node, "misses", None)), timeout=60.0)
    assert runner.run_until(lambda r: node.stage == "refresh", timeout=10.0), node.stage
    stand_in.offset = np.zeros(3)
    assert runner.run_until(lambda r: len(node.grasps) >= 2, timeout=30.0), node.stage
    assert node.grasps[1]["ok"], (node.misses, node.grasps)
    assert len(node.misses) == 1
    assert not runner.backend.fell()


@pytest.mark.slow
def test_an_operator_stop_mid_stroke_lets_go_of_the_rim_and_stands():
    runner, node, _ = valve_runner(2)
    assert runner.run_until(lambda r: getattr(node, "stage", None) == "turn" and r.now - node._t > 1.0, timeout=60.0)
    sim = runner.backend
    assert sim.read().hand_state["right"] == "holding"
    runner.request_stop("operator stop")
    summary = runner.run()
    assert not summary.success and node.reason == "halted"
    assert sim.read().hand_state["right"] == "open" and not sim.fell()
    assert not runner.controller.hands.active("right")  # the arm is back under its rest posture
    palm = sim.data.site_xpos[sim.model.site("right_palm").id]
    assert palm[0] < sim.scene.params["valve_x"] - 0.1  # well clear of the wheel
