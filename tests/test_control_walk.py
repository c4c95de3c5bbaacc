"""The whole-body controller walks the simulated robot by pushing on the floor (acceptance, issue 3).

Every trial runs the controller on the sensor frame only; ground truth scores it. Seeds change
the sensor noise (and the scene where it is randomised).
"""

import math

import numpy as np
import pytest

from keizoku.benchmarks.walking import hold_box, make_robot, step, step_plan, towards, walk_trial
from keizoku.control.footsteps import Footstep

SEEDS = range(10)
# Thesis ch. 6 §2.1: a biped stabiliser accepts about +-4 cm landing height and +-3 deg tilt.
LANDING_Z = 0.04
LANDING_TILT = 3.0
END_ERROR = 0.10


STEP_ERROR = 0.03  # m: each landing against the stance foot it stepped from


def _check(result, min_landings):
    assert not result.fell, result.fall_reason
    assert len(result.landings) >= min_landings
    assert result.max_step_error_m <= STEP_ERROR
    assert result.max_landing_height_error_m <= LANDING_Z
    assert result.max_landing_tilt_deg <= LANDING_TILT
    assert result.end_error_m <= END_ERROR, f"walk ended {result.end_error_m:.3f} m from its plan"


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_walks_5m_forward(seed):
    result = walk_trial(towards(5.0), seed=seed)
    _check(result, 25)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_walks_2m_backward(seed):
    _check(walk_trial(towards(-2.0), seed=seed), 10)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_walks_1m_sideways(seed):
    _check(walk_trial(towards(0.0, 1.0), seed=seed), 10)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_turns_90_degrees_in_place(seed):
    result = walk_trial(towards(0.0, 0.0, math.pi / 2), seed=seed)
    _check(result, 6)
    assert abs(result.end_yaw_error_deg) < 3.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_stands_60s_under_the_controller(seed):
    sim, wbc = make_robot("drc_indoor", seed)
    start = sim.ground_truth().base_position.copy()
    assert step(sim, wbc, 60.0)
    assert not sim.fell()
    assert np.linalg.norm(sim.ground_truth().base_position[:2] - start[:2]) < 0.1


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_turns_180_degrees_in_place(seed):
    result = walk_trial(towards(0.0, 0.0, math.pi), seed=seed)
    _check(result, 12)
    assert abs(result.end_yaw_error_deg) < 3.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_walks_up_and_down_a_step(seed):
    """The step scene's block is 0.10-0.15 m high, drawn by the seed."""
    sim, wbc = make_robot("step", seed)
    p = sim.scene.params
    result = walk_trial(step_plan(p["step_x"], p["step_depth"], p["step_height"]), sim=sim, wbc=wbc)
    _check(result, 8)
    on_top = [l for l in result.landings][-4:-2]
    assert all(abs(l.z_error_m) < LANDING_Z for l in on_top)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_walks_5m_carrying_the_box_with_both_hands(seed):
    sim, wbc = make_robot("table", seed)
    assert step(sim, wbc, 1.6)
    assert hold_box(sim, wbc), sim.read().hand_state
    result = walk_trial(towards(5.0), sim=sim, wbc=wbc, settle_s=0.3)
    _check(result, 25)
    assert sim.read().hand_state == {"left": "holding", "right": "holding"}
    assert sim.data.xpos[sim.model.body("box").id][2] > 0.9  # still up in the hands


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_walks_through_the_door_frame(seed):
    sim, wbc = make_robot("drc_indoor", seed)
    p = sim.scene.params
    hinge = sim.model.joint(sim.scene.objects["door_hinge"])
    sim.data.qpos[hinge.qposadr[0]] = math.radians(95.0)  # set-up: the door stands open
    result = walk_trial(towards(p["door_x"] + 1.5, p["door_y"]), sim=sim, wbc=wbc)
    _check(result, 15)
    assert sim.ground_truth().base_position[0] > p["door_x"] + 1.0


def test_stabilizer_makes_the_difference_under_a_push():
    """A 450 N, 0.1 s side push mid-walk: with the stabiliser the walk still ends on its plan."""
    def push(sim):
        bid = sim.model.body("base_link").id
        sim.data.xfrc_applied[bid, 1] = 450.0 if 5.0 <= sim.time < 5.1 else 0.0

    on = walk_trial(towards(3.0), seed=0, disturbance=push)
    sim, wbc = make_robot("flat", 0)
    wbc.stabilizer.params.enabled = False
    off = walk_trial(towards(3.0), sim=sim, wbc=wbc, disturbance=push)
    assert not on.fell and on.end_error_m < END_ERROR
    assert off.fell or off.end_error_m > 2 * on.end_error_m


def test_stop_finishes_the_step_and_stands():
    sim, wbc = make_robot("flat", 1)
    assert step(sim, wbc, 2.0)
    wbc.walk_velocity(0.2, 0.0, 0.0)
    assert step(sim, wbc, 4.0)
    assert wbc.gait.walking
    wbc.stop()
    # The step in flight, the other foot beside it, and the end double support (1.4 s).
    assert step(sim, wbc, 4.5)
    assert not wbc.gait.walking and wbc.state.value == "standing"
    left, right = wbc.gait.standing_feet()
    assert abs(math.hypot(left.x - right.x, left.y - right.y) - wbc.params.gait.feet_spacing) < 0.02


@pytest.mark.parametrize("into_walk_s", [2.3, 2.75])  # early and late in a step of steady walking
def test_halt_lands_the_step_in_flight_and_rests_within_1_5_s(into_walk_s):
    sim, wbc = make_robot("flat", 0)
    assert step(sim, wbc, 1.5)
    wbc.walk(towards(3.0)(*wbc.gait.standing_feet()))
    assert step(sim, wbc, into_walk_s)
    planned_next = wbc.gait.planned[0]  # the foot in flight (or about to be) lands where it was planned
    wbc.halt()
    wbc.stop()  # a skill's own stop after the halt must not add the step back
    t0 = sim.time
    while wbc.gait.walking and sim.time - t0 < 5.0:
        assert step(sim, wbc, 0.02)
    assert sim.time - t0 <= 1.5 and wbc.state.value == "standing"
    assert step(sim, wbc, 2.0) and not sim.fell()
    feet = {f.side: f for f in wbc.gait.standing_feet()}
    assert math.hypot(feet[planned_next.side].x - planned_next.x, feet[planned_next.side].y - planned_next.y) < 1e-6
    assert abs(feet["left"].x - feet["right"].x) > 0.1  # no step added to bring the feet together


def test_replacing_footsteps_while_walking_changes_the_landings():
    sim, wbc = make_robot("flat", 2)
    assert step(sim, wbc, 2.0)
    left, right = wbc.gait.standing_feet()
    plan = towards(2.0)(left, right)
    wbc.walk(plan)
    assert step(sim, wbc, 2.5)
    remaining = wbc.gait.remaining_footsteps()
    shifted = [Footstep(f.side, f.x, f.y + 0.1, f.yaw, f.z) for f in remaining[1:]]
    assert wbc.replace_footsteps(shifted) in (True, False)
    assert step(sim, wbc, 12.0)
    left, right = wbc.gait.standing_feet()
    assert (left.y + right.y) / 2 == pytest.approx(0.1, abs=0.02)
