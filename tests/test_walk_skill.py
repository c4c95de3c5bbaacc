"""The ``walk`` skill on the simulated robot with its own lidar: up onto the ``step`` scene's block.

The robot stands a few seconds (its spinning lidar builds the accumulated map, placed with its own
localization: gait odometry + 2D SLAM; VO is off to keep the test cheap, no camera is rendered),
then the walk skill plans footsteps to a stance goal on the step top from that map and walks
them. The goal is given as an operator would (the thesis gives it remotely, ch. 6 §2.5), from the
scene's parameters; the skill and the estimators never see ground truth, which only scores the
result here: the true soles on the step top, nothing fallen.
"""

from __future__ import annotations

import math

import numpy as np
import py_trees
import pytest

from keizoku.control.footsteps import Footstep
from keizoku.executive import Mission, Runner
from keizoku.sim.backend import SimBackend
from keizoku.skills.footstep_planner import PlannerParams, soles_overlap
from keizoku.skills.walk import correct_footsteps
from keizoku.world_model.estimators import MapBuilder
from keizoku.world_model.localization.node import LocalizationConfig, LocalizationNode

S = py_trees.common.Status
STAND_S = 3.0  # about three lidar revolutions


def test_eq_6_1_spreads_the_error_over_the_remaining_steps_and_repairs_laterally():
    plan = [Footstep("left" if i % 2 else "right", 0.2 * i, 0.1 if i % 2 else -0.1, 0.0) for i in range(1, 5)]
    support = Footstep("left", 0.0, 0.1, 0.0)
    target = np.array([0.04, 0.0, 0.0])
    out, carried = correct_footsteps(plan, support, np.zeros(3), target)
    assert [c[0] for c in carried] == pytest.approx([0.01, 0.02, 0.03, 0.04])  # i/n of it, the last all
    assert [f.x - p.x for f, p in zip(out, plan)] == pytest.approx([0.01, 0.02, 0.03, 0.04])
    # A lateral error that would put the first right foot onto the left support foot is repaired
    # along the foot's own y axis until the soles clear.
    in_place = [Footstep("right", 0.0, -0.03, 0.0), Footstep("left", 0.0, 0.17, 0.0)]
    out, _ = correct_footsteps(in_place, support, np.zeros(3), np.array([0.0, 0.02, 0.0]))
    p = PlannerParams()
    assert not soles_overlap([support.x, support.y, 0.0], [out[0].x, out[0].y, out[0].yaw], p.foot_length,
                             p.foot_width, p.foot_gap)[0]
    # Half the error would have put it at y = -0.02, 2 cm into the gap: moved out to the gap's edge.
    assert out[0].y == pytest.approx(support.y - p.foot_width - p.foot_gap, abs=0.011) and out[0].x == 0.0
    # Large errors are taken up a few cm per footstep (the swing is not re-planned, ch. 6 §2.3).
    out, carried = correct_footsteps(plan, support, np.zeros(3), np.array([0.4, 0.0, 0.0]))
    assert [c[0] for c in carried] == pytest.approx([0.03, 0.06, 0.09, 0.12])


def _map_then_walk(backend: SimBackend, goal, name: str, max_seconds: float):
    """A runner that stands ``STAND_S`` mapping with its lidar (localization without VO), then
    walks to ``goal``; returns (runner, the walk node)."""
    nodes = {}

    def build(ctx):
        nodes["walk"] = ctx.skills["walk"].make_behaviour(name="walk", context=ctx.skill_context, goal=goal)
        stand = ctx.skills["stand"].make_behaviour(name="map_a_while", context=ctx.skill_context, duration=STAND_S)
        return py_trees.composites.Sequence(name=name, memory=True, children=[stand, nodes["walk"]])

    runner = Runner(Mission.from_function(build, name=name), backend=backend, max_seconds=max_seconds)
    runner.add_estimator(LocalizationNode(config=LocalizationConfig(use_vo=False, seed=1)))
    runner.add_estimator(MapBuilder())
    return runner, nodes["walk"]


def test_walks_up_onto_the_step_planned_on_its_own_lidar_map():
    backend = SimBackend("step", seed=1, lidar=True, camera=False)
    prm = dict(backend.scene.params)  # the operator's goal; the skill never reads the scene
    goal = (prm["step_x"] + prm["step_depth"] / 2 - 0.05, prm["step_y"], 0.0)
    runner, walk = _map_then_walk(backend, goal, "step_up", 40.0)
    summary = runner.run()
    plan = walk.last_plan
    assert summary.success, summary.failure_reason
    assert plan is not None and plan.ok and runner.world.value("map") is not None
    h = prm["step_height"]
    # Planned: footholds on the step top at its height (plane-snapped, from the map), the rest on
    # the floor; the long step up.
    zs = [round(f.z, 3) for f in plan.footsteps]
    on_top = [f for f in plan.footsteps if f.z > 0.05]
    assert len(on_top) >= 2 and all(abs(f.z - h) < 0.02 for f in on_top), zs
    assert all(abs(f.z) < 0.02 for f in plan.footsteps if f.z <= 0.05), zs
    assert plan.footsteps[-1].z > 0.05 and plan.footsteps[-2].z > 0.05  # it ends on the top
    # Scored by ground truth: both true soles on the step top, the robot upright, near the goal.
    gt = backend.ground_truth()
    soles = [backend.data.body(f"{s}_foot").xpos.copy() for s in ("left", "right")]
    assert not backend.fell()
    for p in soles:
        assert prm["step_x"] < p[0] < prm["step_x"] + prm["step_depth"]
        assert abs(p[2] - h) < 0.05, (p, h)
    mid = (soles[0][:2] + soles[1][:2]) / 2
    assert math.hypot(*(mid - np.array(goal[:2]))) < 0.15, (mid, goal)
    assert gt.base_position[2] > h + 0.6


def test_a_moved_goal_without_a_plan_walks_on_to_the_previous_one():
    """Recognise-while-moving moves the goal every step; a moved goal with no plan (here: a stance
    across the step's edge, sideways, so no back-off helps) must not stop the walk. It walks on
    with the plan it has and takes the goal again when it can be planned."""
    backend = SimBackend("step", seed=1, lidar=True, camera=False)
    prm = dict(backend.scene.params)  # the test's goals; the skill never reads the scene
    good = (0.45, 0.0, 0.0)
    bad = (prm["step_x"], prm["step_y"], math.pi / 2)
    clock = {"t_walk": None}
    seen: list[str | None] = []

    def goal():
        runner_now = runner.now
        if clock["t_walk"] is None:
            clock["t_walk"] = runner_now
        seen.append(getattr(walk, "_unplanned", None))
        return bad if 0.8 <= runner_now - clock["t_walk"] < 2.4 else good

    runner, walk = _map_then_walk(backend, goal, "moving_goal", 30.0)
    summary = runner.run()
    assert summary.success, summary.failure_reason
    assert any(s is not None for s in seen), "the bad goal was never tried"  # it was planned, and failed
    assert not backend.fell()
    gt = backend.ground_truth()  # scoring only
    assert math.hypot(gt.base_position[0] - good[0], gt.base_position[1] - good[1]) < 0.15
