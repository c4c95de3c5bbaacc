"""Landing robustness: footholds a few cm off their true height (issue 3; the missions of issue 7).

A map never gives footholds better than +-2-3 cm. The controller copes as hrpsys-base's
stabiliser does (Kajita et al. 2010): touchdown adaptation of the swing foot (it stops where its
F/T sensor feels the floor, or searches a little lower) and foot force difference control in double
support (on by default; the trials here switch it explicitly, to test each remedy on its own).
The sim trials run the controller on the sensor frame only; ground truth (pelvis and sole
poses from the SimBackend) only scores them. The same walk with both remedies switched off falls:
that is measured here too, so the test shows what the remedies do.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import placo
import pytest

from keizoku.benchmarks.walking import make_robot, step, step_plan, towards, walk_trial
from keizoku.control.footsteps import Footstep
from keizoku.control.gait import GaitGenerator, GaitParams
from keizoku.control.stabilizer import force_difference_step
from keizoku.robot.description import STAND_POSTURE, URDF_PATH

MAX_TILT_DEG = 5.0
Z_ERROR = 0.02


def _wrong_heights(plan_fn, error: float):
    """The plan with every footstep's z off by -error, +error, -error, ... (a bad map)."""
    def plan(left: Footstep, right: Footstep) -> list[Footstep]:
        steps = plan_fn(left, right)
        return [f.moved(dz=error if i % 2 else -error) for i, f in enumerate(steps)]
    return plan


def _scored_walk(scene: str, seed: int, plan_fn, remedies: bool = True, force_difference: bool = False):
    """Walk ``plan_fn``; returns (result, max pelvis tilt [deg], end sole tilts [deg], end sole z [m]).

    The pelvis tilt and the soles are ground truth, read for scoring only.
    """
    sim, wbc = make_robot(scene, seed)
    wbc.stabilizer.params.force_difference = force_difference
    if not remedies:
        wbc.gait.params.adapt_landing = False
        wbc.stabilizer.params.force_difference = False
    tilts = []

    def record(s):
        tilts.append(math.degrees(math.acos(min(1.0, s.ground_truth().base_rotation[2, 2]))))

    if scene == "step":
        p = sim.scene.params
        plan_fn = plan_fn(step_plan(p["step_x"], p["step_depth"], p["step_height"]))
    result = walk_trial(plan_fn, sim=sim, wbc=wbc, disturbance=record)
    m, d = sim.model, sim.data
    soles = [m.body(f"{s}_foot").id for s in ("left", "right")]
    sole_tilt = [math.degrees(math.acos(min(1.0, d.xmat[b].reshape(3, 3)[2, 2]))) for b in soles]
    return result, max(tilts), sole_tilt, [float(d.xpos[b][2]) for b in soles]


# --- the control laws on their own (no simulator) ---------------------------------------------------

def test_force_difference_raises_the_overloaded_foot_and_relaxes():
    # Left carries 900 N of 1200 where the desired ZMP asks for half: the left foot is raised.
    dz = 0.0
    for _ in range(50):
        dz = force_difference_step(dz, 900.0, 300.0, 0.5, 1e-4, 1.0, 0.002, 0.04)
    assert dz == pytest.approx(50 * 0.002 * 1e-4 * 600.0, rel=0.06)  # less the 1 s leak
    # The measured split matching the desired one (ZMP 3/4 of the way to the left foot): it relaxes.
    before = dz
    for _ in range(500):
        dz = force_difference_step(dz, 900.0, 300.0, 0.75, 1e-4, 1.0, 0.002, 0.04)
    assert 0.0 < dz < 0.4 * before
    # Clamped.
    assert force_difference_step(0.0, 1200.0, 0.0, 0.0, 1.0, 1.0, 0.1, 0.04) == 0.04


def _gait() -> GaitGenerator:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        robot = placo.HumanoidRobot(str(URDF_PATH))
    for name, v in STAND_POSTURE.items():
        robot.set_joint(name, v)
    robot.update_kinematics()
    return GaitGenerator(robot, GaitParams())


def _swing_phase_ticks(gait: GaitGenerator, dt: float, forces_fn):
    """Step the gait until the first swing has ended and its double support passed; per tick
    (t, support, swing foot target z, planned landing z, CoM target z)."""
    out = []
    swing = gait.planned[0].side
    while gait.walking and len(gait.landed) < 2:
        g = gait.step(dt, forces_fn(gait, out))
        T = g.T_left if swing == "left" else g.T_right
        out.append((gait.t, g.support, float(T[2, 3]), gait.planned[0].z if gait.planned else None, float(g.com[2])))
    return out


def test_touchdown_stops_the_swing_foot_where_it_feels_the_floor():
    gait = _gait()
    left, right = gait.standing_feet()
    planned_z = -0.03  # the map says 3 cm lower than the floor the foot meets 1.5 cm lower
    floor = left.z - 0.015
    gait.walk([left.moved(dx=0.2, dz=planned_z), right.moved(dx=0.2, dz=planned_z)])
    dt = 0.002

    def forces(g, ticks):
        z = ticks[-1][2] if ticks else left.z
        return {"left": 600.0 if z <= floor else 0.0, "right": 1200.0}

    ticks = _swing_phase_ticks(gait, dt, forces)
    contact = next(i for i, t in enumerate(ticks) if t[2] <= floor)
    held = [t[2] for t in ticks[contact + 1:]]
    # It stops descending just past the contact (the press a nominal landing has, within a tick's
    # travel) instead of going on 1.5 cm lower.
    press = gait.params.touchdown_press
    assert min(held) > floor - press - 0.003
    assert gait.height_offset["left"] == pytest.approx(floor - press - (left.z + planned_z), abs=0.003)
    assert gait.touchdowns and gait.touchdowns[0][0] == "left"
    # The CoM target follows the foot's measured height once it bears the weight (the end of the
    # double support): com_height above where it stands, not above where it was planned.
    ds = [t for t in ticks if t[1] == "both" and t[0] > ticks[contact][0]]
    assert ds[-1][4] - (left.z + planned_z + gait.params.com_height) == pytest.approx(
        gait.height_offset["left"], abs=1e-3)


def test_touchdown_searches_lower_when_the_floor_is_not_there():
    gait = _gait()
    left, right = gait.standing_feet()
    gait.walk([left.moved(dx=0.2), right.moved(dx=0.2)])
    ticks = _swing_phase_ticks(gait, 0.002, lambda g, t: {"left": 0.0, "right": 1200.0})  # never touches
    ds = [t for t in ticks if t[1] == "both"]
    lowest = min(t[2] for t in ds)
    # Keeps going below the planned height in the double support, but no more than the limit.
    assert lowest < left.z - 0.02
    assert lowest >= left.z - GaitParams().max_height_adaptation - 1e-9


# --- on the simulated robot -------------------------------------------------------------------------

def test_force_difference_control_finds_a_stance_foot_planned_1cm_high():
    """The robot stands, its right sole planned 1 cm above the floor (a test set-up), and starts a
    walk with foot force difference control on (and, to compare, off): in the
    start double support the control moves the feet about 1 cm relative to each other (right
    down, left up) so the loads follow the desired ZMP, and at lift-off the right (stance) foot
    keeps its half of it."""
    def start(force_difference: bool):
        sim, wbc = make_robot("flat", 0)
        wbc.stabilizer.params.force_difference = force_difference
        assert step(sim, wbc, 2.0)
        left, right = wbc.gait._stand_feet
        wbc.gait._stand_feet = (left, right.moved(dz=0.01))
        wbc.walk(towards(0.4)(*wbc.gait.standing_feet()))
        assert wbc.gait.planned[0].side == "left"
        loads, dz = [], 0.0
        while wbc.gait.walking and wbc.status.support == "both":
            assert step(sim, wbc, 0.002)
            f = sim.read().wrenches
            loads.append(f["right_foot"][2] / max(f["left_foot"][2] + f["right_foot"][2], 1.0))
            if wbc.status.support == "both":
                dz = wbc.stabilizer.dz
        return dz, wbc.gait.height_offset["right"], loads

    dz, offset, loads = start(True)
    dz0, offset0, loads0 = start(False)
    assert 0.005 < dz < 0.012, dz
    assert offset == pytest.approx(-dz / 2, abs=1e-4)  # handed over to the stance foot
    assert dz0 == 0.0 and offset0 == 0.0
    # Toward lift-off the desired ZMP moves onto the right (stance) foot: the foot planned high
    # takes that load with the control (about half of it here), much less without (about a fifth).
    late, late0 = np.mean(loads[-len(loads) // 5:]), np.mean(loads0[-len(loads0) // 5:])
    assert late > late0 + 0.1, (late, late0)


@pytest.mark.slow
@pytest.mark.parametrize("error, force_difference", [(Z_ERROR, False), (-Z_ERROR, False), (Z_ERROR, True)])
def test_walks_flat_floor_with_footholds_2cm_off(error, force_difference):
    """8 footsteps (and the closing one) whose z is alternately 2 cm too low and too high; by
    touchdown adaptation alone and with foot force difference control on as well."""
    result, tilt, sole_tilt, sole_z = _scored_walk("flat", 0, _wrong_heights(towards(1.6), error),
                                                   force_difference=force_difference)
    assert not result.fell, result.fall_reason
    assert len(result.landings) >= 9
    assert tilt < MAX_TILT_DEG, f"pelvis tilted {tilt:.1f} deg"
    assert max(sole_tilt) < 1.0 and max(abs(z) for z in sole_z) < 0.005  # the feet end flat on the floor
    assert result.end_error_m < 0.1


def test_without_the_remedies_the_same_walk_falls():
    """The first test's walk with touchdown adaptation and force difference control off (it falls
    within the first two steps, so this is cheap): it falls or tilts past the bound."""
    result, tilt, _, _ = _scored_walk("flat", 0, _wrong_heights(towards(1.6), Z_ERROR), remedies=False)
    assert result.fell or tilt > MAX_TILT_DEG


def _step_down_off(error: float):
    """The step plan with the two footsteps down onto the far floor off by +error and -error."""
    def wrap(base):
        def plan(left: Footstep, right: Footstep) -> list[Footstep]:
            steps = base(left, right)
            n = len(steps)
            return [f.moved(dz=error if i == n - 2 else -error if i == n - 1 else 0.0) for i, f in enumerate(steps)]
        return plan
    return wrap


@pytest.mark.slow
def test_steps_down_a_15cm_step_with_footholds_2cm_off():
    """The step scene, seed 6 (a 0.149 m block): up and over it, the first foot down landing on a
    foothold planned 2 cm too high (it lands late), the second on one 2 cm too low (early)."""
    result, tilt, sole_tilt, _ = _scored_walk("step", 6, _step_down_off(Z_ERROR))
    assert not result.fell, result.fall_reason
    assert len(result.landings) >= 8
    assert tilt < MAX_TILT_DEG, f"pelvis tilted {tilt:.1f} deg"
    assert max(sole_tilt) < 1.0


@pytest.mark.slow
def test_up_and_down_a_15cm_step_on_footholds_all_2cm_off_with_force_difference_control():
    """Every footstep of the step walk (seed 6) alternately 2 cm high and low, onto the block and
    down: touchdown adaptation alone tilts the pelvis past 5 deg (6.4 deg) or falls (the other
    sign); with foot force difference control on as well it walks within the bound."""
    result, tilt, sole_tilt, _ = _scored_walk("step", 6, lambda base: _wrong_heights(base, -Z_ERROR),
                                              force_difference=True)
    assert not result.fell, result.fall_reason
    assert len(result.landings) >= 8
    assert tilt < MAX_TILT_DEG, f"pelvis tilted {tilt:.1f} deg"
    assert max(sole_tilt) < 1.0
