"""The footstep planner (keizoku.skills.footstep_planner) on synthetic heightmaps, no physics.

Terrain is a 2 cm heightmap built from boxes; obstacles go into a real python-fcl octree
(``keizoku.world_model.mapping.CollisionMap``) from points on their surfaces, queried with the
body box and its foot band, as the walk skill does with the accumulated map.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from keizoku.control.footsteps import Footstep, validate_sequence, wrap_angle
from keizoku.skills.footstep_planner import (
    PlannerParams,
    body_box_check,
    evaluate_footholds,
    plan_footsteps,
    plane_labels,
    soles_overlap,
    within_limits,
)
from keizoku.world_model.mapping import CollisionMap
from keizoku.world_model.types import Plane

RES = 0.02
ORIGIN = (-1.0, -3.0)
SHAPE = (300, 500)  # 6 m (y) x 10 m (x)
P = PlannerParams()
LEFT, RIGHT = Footstep("left", 0.0, 0.1, 0.0), Footstep("right", 0.0, -0.1, 0.0)


def grid() -> tuple[np.ndarray, np.ndarray]:
    xs = ORIGIN[0] + (np.arange(SHAPE[1]) + 0.5) * RES
    ys = ORIGIN[1] + (np.arange(SHAPE[0]) + 0.5) * RES
    return np.meshgrid(xs, ys)


def terrain(boxes) -> np.ndarray:
    """Heightmap of the floor with boxes (x0, x1, y0, y1, height) on it."""
    X, Y = grid()
    h = np.zeros(SHAPE, np.float32)
    for x0, x1, y0, y1, top in boxes:
        inside = (X >= x0) & (X < x1) & (Y >= y0) & (Y < y1)
        h[inside] = np.maximum(h[inside], top)
    return h


def box_points(boxes, step: float = 0.025) -> np.ndarray:
    """Points on the boxes' surfaces (as the laser sees them) plus the floor around."""
    pts = []
    for x0, x1, y0, y1, top in boxes:
        g = np.mgrid[x0:x1 + 1e-9:step, y0:y1 + 1e-9:step, 0:top + 1e-9:step].reshape(3, -1).T
        on = (np.isclose(g[:, 0], x0) | (g[:, 0] >= x1 - step) | np.isclose(g[:, 1], y0)
              | (g[:, 1] >= y1 - step) | (g[:, 2] >= top - step))
        pts.append(g[on])
    floor = np.mgrid[-1:9:0.05, -3:3:0.05].reshape(2, -1).T
    pts.append(np.c_[floor, np.full(len(floor), 0.01)])
    return np.concatenate(pts)


def rect_plane(x0, x1, y0, y1, z) -> Plane:
    poly = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    return Plane(normal=(0, 0, 1), offset=-z, inliers=1000, polygon=poly, centroid=poly.mean(axis=0))


def stance_xy(steps):
    a, b = steps[-2], steps[-1]
    return (a.x + b.x) / 2, (a.y + b.y) / 2, a.yaw


def assert_walkable(steps, over: tuple[float, float] | None = None):
    """Gait limits, no crossed soles; a long step only over the ``over`` x range."""
    validate_sequence(steps)
    feet = {"left": LEFT, "right": RIGHT}
    for f in steps:
        stance = feet["right" if f.side == "left" else "left"]
        swing_from = feet[f.side]  # the long step is the swing foot's travel over the obstacle
        crosses = over is not None and min(swing_from.x, f.x) < over[0] and max(swing_from.x, f.x) > over[1]
        limits = PlannerParams(max_forward=P.climb_forward) if crosses else P
        assert within_limits(stance, f, limits), f
        assert not soles_overlap([stance.x, stance.y, stance.yaw], [f.x, f.y, f.yaw], P.foot_length,
                                 P.foot_width)[0]
        feet[f.side] = f


def sole_cells(f: Footstep, h: np.ndarray) -> np.ndarray:
    X, Y = grid()
    c, s = math.cos(f.yaw), math.sin(f.yaw)
    u = c * (X - f.x) + s * (Y - f.y)
    v = -s * (X - f.x) + c * (Y - f.y)
    return h[(np.abs(u) <= P.foot_length / 2) & (np.abs(v) <= P.foot_width / 2)]


# ------------------------------------------------------------------------------------------------


def test_flat_floor_plans_straight_fast_and_ends_in_the_goal_stance():
    h = terrain([])
    plan = plan_footsteps(LEFT, RIGHT, (7.0, 0.5, 0.3), h, ORIGIN, RES)
    assert plan.ok, plan.reason
    assert_walkable(plan.footsteps)
    x, y, yaw = stance_xy(plan.footsteps)
    assert (x, y, yaw) == pytest.approx((7.0, 0.5, 0.3), abs=1e-6)
    assert all(abs(f.z) < 1e-6 for f in plan.footsteps)
    assert len(plan.footsteps) <= 7.0 / 0.25 * 1.3 + 4


def test_turns_in_place_and_needs_no_step_at_the_goal():
    plan = plan_footsteps(LEFT, RIGHT, (0.0, 0.0, math.pi), terrain([]), ORIGIN, RES)
    assert plan.ok, plan.reason
    assert_walkable(plan.footsteps)
    assert max(math.hypot(f.x, f.y) for f in plan.footsteps) < 0.35  # turned on the spot
    here = plan_footsteps(LEFT, RIGHT, (0.0, 0.0, 0.0), terrain([]), ORIGIN, RES)
    assert here.ok and here.footsteps == []  # already there


def test_no_map_means_flat_floor_at_the_feet():
    left, right = LEFT.moved(dz=0.05), RIGHT.moved(dz=0.05)
    plan = plan_footsteps(left, right, (2.0, 0.0, 0.0), None)
    assert plan.ok and all(f.z == pytest.approx(0.05) for f in plan.footsteps)
    assert math.isnan(plan.start_z)


@pytest.mark.parametrize("height", [0.10, 0.15])
def test_steps_up_onto_the_step_on_its_plane_and_down_the_far_side(height):
    step = (1.5, 2.1, -0.6, 0.6, height)
    # The map's noise: +-1 cm on every cell; the planes carry the true heights (global detection).
    rng = np.random.default_rng(0)
    h = terrain([step]) + rng.uniform(-0.01, 0.01, SHAPE).astype(np.float32)
    planes = [rect_plane(-1, 9, -3, 3, 0.0), rect_plane(1.5, 2.1, -0.6, 0.6, height)]
    labels, used = plane_labels(h, ORIGIN, RES, planes)
    assert len(used) == 2 and (labels >= 0).mean() > 0.99
    for goal in ((1.8, 0.0, 0.0), (3.0, 0.0, 0.0)):
        plan = plan_footsteps(LEFT, RIGHT, goal, h, ORIGIN, RES, planes)
        assert plan.ok, plan.reason
        assert_walkable(plan.footsteps)
        assert stance_xy(plan.footsteps)[:2] == pytest.approx(goal[:2], abs=1e-6)
        on_top = [f for f in plan.footsteps if 1.5 < f.x < 2.1]
        assert len(on_top) >= 2
        for f in plan.footsteps:
            cells = sole_cells(f, terrain([step]))
            assert np.ptp(cells) == 0.0, f"sole straddles the edge: {f}"  # fully on one surface
            assert f.z == pytest.approx(cells[0], abs=1e-4)  # snapped to the plane, not the noise
        if goal[0] > 2.5:
            assert plan.footsteps[-1].z == pytest.approx(0.0, abs=1e-4)


def test_overlapping_planes_give_footholds_the_height_the_heightmap_shows():
    """Where several planes cover a foothold, the one the heightmap under the sole agrees with
    wins, whatever the order of the list, and no plane moves a foot more than the snap tolerance
    off the surface the heightmap shows (issue 7: a smeared map's floor layers put alternate
    footsteps 2 cm apart on a flat floor)."""
    X, _ = grid()
    h = np.zeros(SHAPE, np.float32)
    # Region A (x < 2): the floor at 0 with stripes 2.2 cm deep, 2 rows of every 5 (the laser
    # lines of scans placed with a pose a few cm off): the median of a sole there can sit on a
    # stripe, the floor is still at 0.
    rows = np.arange(SHAPE[0])[:, None] % 5 < 2
    h[(X < 2.0) & rows] = -0.022
    # Region B (2 <= x < 4): a surface at -0.022 (where the map's lower layer is all it shows).
    h[(X >= 2.0) & (X < 4.0)] = -0.022
    # Region C (x >= 4): +0.02 with only the floor plane over it (2 cm off: within the old 2.5 cm
    # snap, beyond the 1.5 cm one).
    h[X >= 4.0] = 0.02
    h += np.random.default_rng(1).uniform(-0.003, 0.003, SHAPE).astype(np.float32)
    # Layers first: the order must not decide.
    planes = [rect_plane(-1, 4, -3, 3, -0.022), rect_plane(-1, 9, -3, 3, 0.0)]
    ys = np.arange(-1.0, 1.0, 0.03)

    def poses(x0, x1):
        return np.array([[x, y, 0.0] for x in np.arange(x0, x1, 0.05) for y in ys])

    ok, z = evaluate_footholds(poses(0.3, 1.8), h, ORIGIN, RES, planes)
    assert ok.all() and np.abs(z).max() < 1e-6, f"floor footholds at {np.unique(np.round(z, 3))}"
    ok, z = evaluate_footholds(poses(2.3, 3.7), h, ORIGIN, RES, planes)
    assert ok.all() and np.abs(z + 0.022).max() < 1e-6, np.unique(np.round(z, 3))
    ok, z = evaluate_footholds(poses(4.3, 6.0), h, ORIGIN, RES, planes)
    assert ok.all() and np.abs(z - 0.02).max() < 0.004, np.unique(np.round(z, 3))  # the heightmap's, not 0


def test_a_step_too_high_is_not_climbed_and_the_planner_says_why():
    wall = (1.5, 2.1, -3.0, 3.0, 0.3)  # a 30 cm block across the whole window
    plan = plan_footsteps(LEFT, RIGHT, (3.0, 0.0, 0.0), terrain([wall]), ORIGIN, RES,
                          params=PlannerParams(max_expansions=3000))
    assert not plan.ok and plan.footsteps == []
    assert plan.reason.startswith("no plan:")


def test_goes_through_the_gap_in_a_wall():
    gap = (0.4, 1.4)
    walls = [(1.5, 1.6, -3.0, gap[0], 2.0), (1.5, 1.6, gap[1], 3.0, 2.0)]
    h = terrain(walls)
    cmap = CollisionMap(box_points(walls))
    plan = plan_footsteps(LEFT, RIGHT, (3.0, 0.0, 0.0), h, ORIGIN, RES, collides=body_box_check(cmap))
    assert plan.ok, plan.reason
    assert_walkable(plan.footsteps)
    mids = [((a.x + b.x) / 2, (a.y + b.y) / 2) for a, b in zip(plan.footsteps, plan.footsteps[1:])]
    crossing = [m for m in mids if 1.35 < m[0] < 1.75]
    assert crossing and all(gap[0] + 0.25 < y < gap[1] - 0.25 for _, y in crossing), crossing
    assert plan.seconds < 2.0


def test_walks_around_an_obstacle_the_body_would_hit_but_over_a_low_bar():
    post = (1.2, 1.7, -0.4, 0.4, 1.0)  # 1 m high: the body box hits it
    bar = (2.7, 2.76, -3.0, 3.0, 0.04)  # 4 cm: inside the foot band and low enough to step over
    h = terrain([post, bar])
    check = body_box_check(CollisionMap(box_points([post, bar])))
    plan = plan_footsteps(LEFT, RIGHT, (3.5, 0.0, 0.0), h, ORIGIN, RES, collides=check)
    assert plan.ok, plan.reason
    assert_walkable(plan.footsteps, over=(2.7, 2.76))
    near = [f for f in plan.footsteps if 0.9 < f.x < 2.0]
    assert near and all(abs(f.y) > 0.4 + 0.1 for f in near)  # went round, not through
    assert not any(2.7 - 0.15 < f.x < 2.76 + 0.15 for f in plan.footsteps)  # no sole on the bar
    # The straight line is blocked: the body box there collides, the post is not in the band.
    assert check(1.45, 0.0, 0.0, 0.0) and not check(2.73, 0.0, 0.0, 0.0)


def test_no_plan_reasons():
    post = (1.2, 1.7, -0.4, 0.4, 1.0)
    room = [(1.0, 1.1, -1.0, 1.0, 2.0), (3.0, 3.1, -1.0, 1.0, 2.0), (1.0, 3.1, -1.1, -1.0, 2.0),
            (1.0, 3.1, 1.0, 1.1, 2.0)]  # a closed room
    h = terrain([post])
    check = body_box_check(CollisionMap(box_points([post])))
    deep = body_box_check(CollisionMap(box_points([post])), size=(0.6, 0.62, 1.75))
    hit = plan_footsteps(LEFT, RIGHT, (0.95, 0.0, 0.0), h, ORIGIN, RES, collides=deep)
    assert not hit.ok and hit.reason == "no plan: the goal stance (0.95, 0.00) is in collision with the map"
    edge = plan_footsteps(LEFT, RIGHT, (1.2, 0.0, 0.0), h, ORIGIN, RES, collides=check)
    assert not edge.ok and edge.reason == "no plan: the goal stance (1.20, 0.00) is on an edge or uneven ground"
    hr = terrain(room)
    shut = plan_footsteps(LEFT, RIGHT, (2.0, 0.0, 0.0), hr, ORIGIN, RES,
                          collides=body_box_check(CollisionMap(box_points(room))),
                          params=PlannerParams(max_expansions=4000))
    assert not shut.ok and shut.reason.startswith("no plan:")
    unknown = terrain([])
    unknown[:, 200:] = np.nan  # never seen beyond x = 3 m
    far = plan_footsteps(LEFT, RIGHT, (4.0, 0.0, 0.0), unknown, ORIGIN, RES)
    assert not far.ok and "unknown (unmapped) terrain" in far.reason


def test_unknown_cells_under_the_feet_are_the_ground_they_stand_on():
    h = terrain([])
    h[140:160, 40:60] = np.nan  # the robot's own body hides the floor at its feet
    plan = plan_footsteps(LEFT, RIGHT, (1.0, 0.0, 0.0), h, ORIGIN, RES)
    assert plan.ok, plan.reason


def test_first_side_and_bad_input():
    plan = plan_footsteps(LEFT, RIGHT, (1.0, 0.0, 0.0), terrain([]), ORIGIN, RES, first="right")
    assert plan.ok and plan.footsteps[0].side == "right"
    with pytest.raises(ValueError, match="first must be"):
        plan_footsteps(LEFT, RIGHT, (1.0, 0.0, 0.0), first="up")
    with pytest.raises(ValueError, match="origin"):
        plan_footsteps(LEFT, RIGHT, (1.0, 0.0, 0.0), terrain([]))


def test_partial_plan_walks_toward_a_goal_beyond_the_known_map():
    """Receding horizon: a goal on unknown ground (and one outside the window) gets a plan to
    known ground toward it, inside the known area; with no progress possible, the reason."""
    unknown = terrain([])
    unknown[:, 200:] = np.nan  # never seen beyond x = 3 m
    for goal in ((4.0, 0.5, 0.0), (12.0, 0.0, 0.0)):  # unknown cells; beyond the window (x < 9 m)
        plan = plan_footsteps(LEFT, RIGHT, goal, unknown, ORIGIN, RES, partial=True)
        assert plan.ok and plan.partial, plan.reason
        assert "unknown (unmapped) terrain" in plan.partial_reason
        assert_walkable(plan.footsteps)
        sx, sy, syaw = plan.subgoal
        assert math.hypot(*(np.array(stance_xy(plan.footsteps)[:2]) - (sx, sy))) < 0.02
        # A few tens of cm inside the known area, well on the way (it starts 4 m from the goal).
        assert 3.0 - 0.6 <= sx <= 3.0 - P.frontier_margin
        assert math.hypot(goal[0] - sx, goal[1] - sy) < math.hypot(goal[0], goal[1]) - 2.0
        assert abs(wrap_angle(syaw - math.atan2(goal[1] - sy, goal[0] - sx))) < 1e-6  # facing the goal
    # Known ground ends just ahead of the feet: no progress, so the unknown-terrain failure stands.
    blind = terrain([])
    blind[:, 70:] = np.nan  # nothing seen beyond x = 0.4 m
    stuck = plan_footsteps(LEFT, RIGHT, (4.0, 0.0, 0.0), blind, ORIGIN, RES, partial=True)
    assert not stuck.ok and "unknown (unmapped) terrain" in stuck.reason and "nearer the goal" in stuck.reason
    # A goal on known ground is planned to exactly, partial or not.
    exact = plan_footsteps(LEFT, RIGHT, (2.0, 0.0, 0.0), unknown, ORIGIN, RES, partial=True)
    assert exact.ok and not exact.partial and exact.subgoal is None


def test_a_partial_plan_starts_from_toes_under_a_table_top():
    """Standing at a table with the toes under its top (the box pick-up stance), the cells the
    feet stand on border the table's edge; they must still be the walking graph's start, or no
    known ground toward a goal beyond the map is reachable (door_carry_valve seed 3)."""
    h = terrain([(0.14, 1.0, -0.6, 0.6, 0.72)])  # the top's edge 1.5 cm ahead of the toes (seed 3)
    h[:, 200:] = np.nan  # never seen beyond x = 3 m
    plan = plan_footsteps(LEFT, RIGHT, (4.0, -2.0, 0.0), h, ORIGIN, RES, partial=True)
    assert plan.ok and plan.partial, plan.reason
    assert_walkable(plan.footsteps)
    assert plan.subgoal[0] > 1.5  # past the table, toward the goal


def test_a_partial_plan_passes_over_the_filled_shadow_behind_a_step_for_good_ground():
    """The known ground nearest a goal beyond the map can be the hole-filled shadow behind a step
    (a ramp of interpolated heights, uneven footholds everywhere): the subgoal is then the good
    ground a little farther back, on the step's top (door_carry_valve seed 4)."""
    X, _ = grid()
    h = terrain([(0.8, 1.6, -3.0, 3.0, 0.14)])
    shadow = (X >= 1.6) & (X < 2.5)
    h[shadow] = (0.13 * (2.5 - X[shadow]) / 0.9).astype(np.float32)
    h[X >= 2.5] = np.nan
    plan = plan_footsteps(LEFT, RIGHT, (5.0, 0.0, 0.0), h, ORIGIN, RES, partial=True)
    assert plan.ok and plan.partial, plan.reason
    assert_walkable(plan.footsteps)
    assert 0.8 < plan.subgoal[0] < 1.6  # on the step's top, not the shadow
    assert all(f.z > 0.12 for f in plan.footsteps[-2:])


def test_a_goal_stance_in_collision_is_backed_off_along_its_facing():
    table = (1.0, 1.8, 0.55, 1.15, 0.75)  # a table top's edge 5 cm ahead of the goal's body box
    pts = box_points([table])
    pts = pts[(pts[:, 2] > 0.6) | (pts[:, 2] < 0.05)]  # the top only (and the floor): no legs
    check = body_box_check(CollisionMap(pts))
    goal = (1.4, 0.40, math.pi / 2)  # body box front at y = 0.60: in the table
    h = terrain([])
    hit = plan_footsteps(LEFT, RIGHT, goal, h, ORIGIN, RES, collides=check)
    assert not hit.ok and "in collision" in hit.reason
    plan = plan_footsteps(LEFT, RIGHT, goal, h, ORIGIN, RES, collides=check, backoff=0.25)
    assert plan.ok and 0.05 <= plan.backed_off <= 0.25, plan.reason
    x, y, yaw = stance_xy(plan.footsteps)
    assert x == pytest.approx(1.4, abs=0.02) and y == pytest.approx(0.40 - plan.backed_off, abs=0.02)
    assert not check(x, y, math.pi / 2, 0.0)
    assert_walkable(plan.footsteps)
    far = plan_footsteps(LEFT, RIGHT, (1.4, 0.85, math.pi / 2), h, ORIGIN, RES, collides=check, backoff=0.1)
    assert not far.ok and "in collision" in far.reason and "behind it" in far.reason


def test_a_goal_stance_on_clutter_is_backed_off_along_its_facing():
    """At a table's foot the map has clutter (legs, cloth, smear): step back from it, as from a collision."""
    goal = (1.4, 0.40, math.pi / 2)  # facing +y, the soles around y = 0.40
    h = terrain([(1.0, 1.8, 0.36, 0.48, 0.04)])  # a 4 cm strip under the goal's soles
    bad = plan_footsteps(LEFT, RIGHT, goal, h, ORIGIN, RES)
    assert not bad.ok and "an edge or uneven ground" in bad.reason
    plan = plan_footsteps(LEFT, RIGHT, goal, h, ORIGIN, RES, backoff=0.25)
    assert plan.ok and 0.05 <= plan.backed_off <= 0.25, plan.reason
    x, y, _ = stance_xy(plan.footsteps)
    assert x == pytest.approx(1.4, abs=0.02) and y == pytest.approx(0.40 - plan.backed_off, abs=0.02)
    assert_walkable(plan.footsteps)
