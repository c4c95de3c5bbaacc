"""Footstep planning on the accumulated heightmap (thesis §4.6.2, ch. 6 §2.2).

A weighted A* over discrete foot placements. A state is the foot just placed (side, x, y, yaw, z);
an action places the other foot relative to it from a small set of step lengths, side steps and
turns within the gait's limits (``keizoku.control.gait.GaitParams``: 0.25 m forward, 0.15 m back,
0.10 m sideways beyond the 0.20 m spacing, 0.30 rad turn). Each expansion evaluates all actions at
once (numpy): the sole rectangle's heightmap cells give the foothold, which must lie fully on one
detected plane (then its z is the plane's height: footholds snapped to the global planes,
ch. 6 §2.2) or on one flat patch (height range within ``flat_tolerance``: its mean height), never
across an edge; the swing foot's path must not pass over anything higher than its two ends; the
height change is bounded; the soles must not overlap. A body box between the feet is checked
against the map through a collision callable (the map's python-fcl octree with a foot band, so
steps are stepped on, not avoided: §4.6.2). The goal is reached by two exact closing steps onto
the goal stance's footholds when they are within the gait's limits of the current foot.

Cost: per step ``step_cost`` plus the midpoint's travel plus ``turn_weight`` times its turn;
heuristic: distance to the goal stance times (1 + step_cost / max advance) plus the turn weight
times the yaw still to turn (the "distance + turn" heuristic), inflated by ``weight``.

Unknown cells (NaN in the heightmap: never observed and beyond the hole filling's reach) are not
footholds, with two exceptions: the cells under, between and up to ``standing_margin`` around the
current soles and any remembered stance (the robot stands or stood there: that ground held it,
though its own body hides about 0.3 m of floor round its feet from its head laser), and the
case with no heightmap at all (``height=None``: no map exists, e.g. the ``flat`` scene without
sensors), where every foothold is flat floor at the current feet's height and only the
collision callable, if any, can refuse a step. Receding horizon (``partial=True``): a goal on
unknown terrain or outside the heightmap's window, or one no plan reaches, is replaced by the
reachable known place nearest it (on the coarse walking graph from the start, at least
``frontier_margin`` inside the known area, facing the goal); the plan there is marked
``partial``, the caller walks part of it and plans again as the map grows. Everything here is in one planar frame (the
heightmap's); the caller converts to and from the gait frame.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from keizoku.control.footsteps import Footstep, other, wrap_angle

Collision = Callable[[float, float, float, float], bool]
"""``collides(x, y, yaw, z)``: does the body box standing at the stance midpoint (x, y), facing
yaw, with its bottom at the support height z, hit the map?"""


@dataclass(frozen=True)
class PlannerParams:
    """Footstep planner settings (SI units). Gait limits follow ``GaitParams``.

    Attributes:
        foot_length, foot_width: sole rectangle [m].
        spacing: lateral distance between the soles' centres when standing [m].
        max_forward, max_backward, max_side, max_turn, max_turn_inward: per-step limits of the
            swing foot relative to the stance foot (``max_side``: beyond ``spacing``; inward turns
            close the toes, so they are bounded tighter).
        max_step_height: height change between consecutive footholds [m] (the controller climbs
            10-15 cm steps; ``validate_sequence`` refuses > 0.2 m).
        climb_forward: the longest step, allowed only onto or off a step (a height change of at
            least ``climb_height``) or over something that high: a foot cannot stand within a few cm of an edge, so the feet
            either side of one are more than ``max_forward`` apart (the controller walks 0.5 m
            steps up and down 15 cm: ``keizoku.benchmarks.walking.step_plan``) [m].
        flat_tolerance: height range of a foothold's cells off any plane [m] (the stabilizer's
            +-4 cm landing tolerance, ch. 6 §2.1, less the map's noise).
        plane_tolerance: a cell belongs to a plane when within this of it [m].
        bump_tolerance, drop_tolerance: a foothold is on a plane when its cells' median is
            within ``plane_tolerance`` of it, no cell rises above it by more than
            ``bump_tolerance`` and none drops below it by more than ``drop_tolerance`` (an edge;
            shallower dips are taken for map noise under a plane fitted on the whole cloud) [m].
            Of several planes whose polygons cover the sole's centre, the one nearest the height
            the sole rests on (below) is taken.
        snap_tolerance: a foothold on a plane gets the plane's height only when the height the
            sole rests on or its cells' median is within this of it, else the height it rests
            on: snapping corrects the heightmap's noise, it must not move a foot onto a surface
            the heightmap does not show there (a smeared floor's layers 2 cm apart) [m].
        sole_percentile: the height a sole rests on is this percentile of its cells' heights (a
            rigid sole rests on the top of what is under it; the stripes a few cm deep that
            mis-placed scans leave do not hold it, and 10 % of cells are left for noise) [%].
        edge_margin: the sole rectangle checked is grown by this [m] (keeps heels off edges).
        swing_clearance: the swing foot's path may pass over terrain at most this much above the
            higher of its two ends [m] (the controller lifts the swing foot 6 cm above the higher
            end: ``GaitParams.step_height``).
        foot_gap: minimum gap between the two soles [m].
        step_cost, turn_weight, weight: cost per step [m-equivalent], cost per rad of stance turn
            [m/rad], heuristic inflation (weighted A*).
        goal_xy, goal_yaw: a stance this close to the goal needs no step [m, rad].
        max_expansions, time_limit: search budget (fail with a reason beyond it). The time limit
            (process seconds) is off by default: a plan that depends on how fast the machine ran
            would break the stepped executive's bit-for-bit reproducibility; the expansion budget
            bounds the search instead. A real-time deployment may set one.
        standing_margin: the unknown cells around the current (and remembered) soles taken as
            the ground they stand on extend this far beyond the soles [m]: the robot's own body
            hides about 0.3 m of floor around its feet from its head laser.
        lattice_xy, lattice_yaw: state de-duplication resolution [m, rad].
        heuristic_cell, heuristic_clearance: the coarse grid of the heuristic's walking distance
            (Dijkstra around what the heightmap shows as impassable, grown by the clearance: a
            little less than the body's half width, so it keeps open the passages the body fits
            through and closes the ones it does not, where the search would otherwise flood) [m].
        frontier_margin, frontier_progress, frontier_tries: receding-horizon planning (``partial``
            plans): a subgoal lies at least ``frontier_margin`` inside the known area and at least
            ``frontier_progress`` nearer the goal than the start; of the
            ``frontier_candidates`` nearest the goal (0.3 m apart), those on good footholds are
            planned to, at most ``frontier_tries`` of them [m, m, -, -].
    """

    foot_length: float = 0.25
    foot_width: float = 0.14
    spacing: float = 0.20
    max_forward: float = 0.25
    max_backward: float = 0.15
    max_side: float = 0.10
    max_turn: float = 0.30
    max_turn_inward: float = 0.25
    max_step_height: float = 0.16
    climb_forward: float = 0.45
    climb_height: float = 0.04
    flat_tolerance: float = 0.03
    plane_tolerance: float = 0.025
    snap_tolerance: float = 0.015
    sole_percentile: float = 90.0
    bump_tolerance: float = 0.03
    drop_tolerance: float = 0.08
    edge_margin: float = 0.01
    swing_clearance: float = 0.05
    foot_gap: float = 0.02
    step_cost: float = 0.05
    turn_weight: float = 0.1
    weight: float = 3.0
    goal_xy: float = 0.01
    goal_yaw: float = 0.02
    max_expansions: int = 6000
    time_limit: float | None = None
    standing_margin: float = 0.30
    lattice_xy: float = 0.04
    lattice_yaw: float = 2 * math.pi / 48
    heuristic_cell: float = 0.10
    heuristic_clearance: float = 0.38
    frontier_margin: float = 0.30
    frontier_progress: float = 0.30
    frontier_tries: int = 3
    frontier_candidates: int = 32


# (dx forward, extra lateral beyond the spacing, outward turn) of the swing foot in the stance
# foot's frame at the gait's limits (0.25 m forward, 0.15 m back); lateral and turn are mirrored
# for a right swing foot; negative turn: inward. ``actions`` scales them to the planner's limits.
ACTIONS = np.array([
    (0.25, 0.0, 0.0), (0.18, 0.0, 0.0), (0.10, 0.0, 0.0), (0.0, 0.0, 0.0), (-0.10, 0.0, 0.0),
    (-0.15, 0.0, 0.0), (0.0, 0.05, 0.0), (0.0, 0.10, 0.0), (0.10, 0.05, 0.0),
    (0.0, 0.0, 0.30), (0.0, 0.0, 0.15), (0.10, 0.0, 0.15), (0.20, 0.0, 0.15), (0.15, 0.0, 0.30),
    (0.0, 0.0, -0.15), (0.10, 0.0, -0.10), (0.20, 0.0, -0.10), (0.0, 0.05, 0.15),
    (0.35, 0.0, 0.0), (0.45, 0.0, 0.0),  # climbing steps only (see PlannerParams.climb_forward)
])
N_CLIMB = 2  # the last rows of ACTIONS


@dataclass
class FootstepPlan:
    """A planner result.

    Attributes:
        footsteps: the sequence (the first swing first), ending with the feet side by side at
            the goal stance; empty when already there or when no plan exists.
        ok: a plan to the goal was found (or none was needed).
        reason: why not, in one line ("" when ok).
        expanded: A* expansions.
        seconds: process time of the search [s].
        start_z: terrain height under the current feet (NaN when unknown or no map) [m].
        cost: path cost.
        partial: the plan goes to a subgoal on known ground toward the goal, not to the goal
            (receding horizon: the goal, or the way to it, is on unknown terrain or outside the
            map's window); walk some of it and plan again as the map grows.
        subgoal: that subgoal stance (x, y, yaw), None for a plan to the goal.
        partial_reason: why the goal itself could not be planned to ("" for a plan to the goal).
        backed_off: the goal stance was in collision with the map: the plan ends this far behind
            it along its facing, at the nearest stance that is not (``plan_footsteps``'s
            ``backoff``) [m].
    """

    footsteps: list[Footstep]
    ok: bool
    reason: str = ""
    expanded: int = 0
    seconds: float = 0.0
    start_z: float = math.nan
    cost: float = 0.0
    partial: bool = False
    subgoal: tuple[float, float, float] | None = None
    partial_reason: str = ""
    backed_off: float = 0.0


def actions(p: PlannerParams) -> np.ndarray:
    """The action set scaled to ``p``'s step limits (forward, backward, side, turns)."""
    a = ACTIONS.copy()
    a[:, 0] = np.where(a[:, 0] > 0, a[:, 0] * p.max_forward / 0.25, a[:, 0] * p.max_backward / 0.15)
    a[-N_CLIMB:, 0] = np.linspace(p.max_forward + 0.1, p.climb_forward, N_CLIMB)
    a[:, 1] *= p.max_side / 0.10
    a[:, 2] = np.where(a[:, 2] > 0, a[:, 2] * p.max_turn / 0.30, a[:, 2] * p.max_turn_inward / 0.15)
    return a


def body_box_check(collision_map, size: Sequence[float] = (0.40, 0.62, 1.75), forward: float = 0.0,
                   foot_band: float = 0.22, T_frame: np.ndarray | None = None) -> Collision:
    """A :data:`Collision` callable on a python-fcl map (``mapping.CollisionMap`` or ``AccumulatedMap``).

    The body is a box (§4.6.2) ``size`` (depth, width, height) standing on the support height,
    centred ``forward`` ahead of the stance midpoint; its lowest ``foot_band`` is left out of the
    query, so steps and other low obstacles are stepped on, not avoided.

    Args:
        collision_map: has ``collides(T_box, size, foot_band)``.
        T_frame: (4, 4) pose of the planner's frame in the map's (None: the same frame).
    """
    size = tuple(float(v) for v in size)

    def collides(x: float, y: float, yaw: float, z: float) -> bool:
        c, s = math.cos(yaw), math.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = (x + c * forward, y + s * forward, z + size[2] / 2)
        if T_frame is not None:
            T = T_frame @ T
        return bool(collision_map.collides(T, size, foot_band))

    return collides


def _rot(yaw: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(yaw), np.sin(yaw)


def sole_samples(length: float, width: float, spacing: float) -> np.ndarray:
    """(P, 2) points covering a sole rectangle centred at 0, at most ``spacing`` apart, edges included."""
    nu = max(2, int(math.ceil(length / spacing)) + 1)
    nv = max(2, int(math.ceil(width / spacing)) + 1)
    u, v = np.meshgrid(np.linspace(-length / 2, length / 2, nu), np.linspace(-width / 2, width / 2, nv))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def soles_overlap(a: np.ndarray, b: np.ndarray, length: float, width: float, gap: float = 0.0) -> np.ndarray:
    """Whether sole rectangles (rows x, y, yaw) come closer than ``gap`` (separating axis test).

    Args:
        a: (k, 3) or (3,) poses.
        b: (k, 3) or (3,) poses (broadcast against ``a``).
    Returns:
        (k,) bool.
    """
    a = np.atleast_2d(np.asarray(a, float))
    b = np.atleast_2d(np.asarray(b, float))
    a, b = np.broadcast_arrays(a, b)
    hl, hw = length / 2 + gap / 2, width / 2 + gap / 2
    d = b[:, :2] - a[:, :2]
    sep = np.zeros(len(a), bool)
    ca, sa = _rot(a[:, 2])
    cb, sb = _rot(b[:, 2])
    axes = [(ca, sa), (-sa, ca), (cb, sb), (-sb, cb)]
    for ux, uy in axes:
        # Projection radius of each rectangle on the axis, and of the centre distance.
        ra = hl * np.abs(ca * ux + sa * uy) + hw * np.abs(-sa * ux + ca * uy)
        rb = hl * np.abs(cb * ux + sb * uy) + hw * np.abs(-sb * ux + cb * uy)
        sep |= np.abs(d[:, 0] * ux + d[:, 1] * uy) > ra + rb
    return ~sep


def plane_labels(height: np.ndarray, origin: Sequence[float], resolution: float, planes: Sequence,
                 tolerance: float = 0.025, max_tilt: float = math.radians(10.0)) -> tuple[np.ndarray, list]:
    """Which detected plane each heightmap cell lies on (-1: none).

    A cell is on a plane when its xy is inside the plane's polygon and its height is within
    ``tolerance`` of the plane there; among several (a floor's convex hull also covers the step on
    it) the nearest in height wins. Only near-horizontal planes (walkable) are used.

    Returns:
        ``(labels, used)``: (H, W) int32 labels, and the planes they index.
    """
    H, W = height.shape
    labels = np.full((H, W), -1, np.int32)
    best = np.full((H, W), np.inf, np.float32)
    used = []
    xs = origin[0] + (np.arange(W) + 0.5) * resolution
    ys = origin[1] + (np.arange(H) + 0.5) * resolution
    for pl in planes:
        n = np.asarray(pl.normal, float)
        if abs(n[2]) < math.cos(max_tilt):
            continue
        poly = np.asarray(pl.polygon, float)
        if len(poly) < 3:
            continue
        cols = (poly[:, 0] - origin[0]) / resolution
        rows = (poly[:, 1] - origin[1]) / resolution
        c0, c1 = int(max(0, math.floor(cols.min()))), int(min(W, math.ceil(cols.max()) + 1))
        r0, r1 = int(max(0, math.floor(rows.min()))), int(min(H, math.ceil(rows.max()) + 1))
        if c0 >= c1 or r0 >= r1:
            continue
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        pts = np.stack([cols - c0, rows - r0], axis=1)
        cv2.fillConvexPoly(mask, np.round(pts * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
        zp = -(pl.offset + n[0] * xs[None, c0:c1] + n[1] * ys[r0:r1, None]) / n[2]
        dz = np.abs(height[r0:r1, c0:c1] - zp)
        sel = (mask > 0) & (dz <= tolerance) & (dz < best[r0:r1, c0:c1])
        if not sel.any():
            continue
        best[r0:r1, c0:c1][sel] = dz[sel]
        labels[r0:r1, c0:c1][sel] = len(used)
        used.append(pl)
    return labels, used


def plane_masks(shape: tuple[int, int], origin: Sequence[float], resolution: float, planes: Sequence,
                max_tilt: float = math.radians(10.0)) -> tuple[np.ndarray, list]:
    """The heightmap cells each near-horizontal (walkable) plane's polygon covers.

    Returns:
        ``(masks, used)``: (P, H, W) bool, one layer per plane of ``used`` (the planes whose
        polygon meets the grid).
    """
    H, W = shape
    layers, used = [], []
    for pl in planes:
        n = np.asarray(pl.normal, float)
        poly = np.asarray(pl.polygon, float)
        if abs(n[2]) < math.cos(max_tilt) or len(poly) < 3:
            continue
        cols = (poly[:, 0] - origin[0]) / resolution
        rows = (poly[:, 1] - origin[1]) / resolution
        if cols.max() < 0 or rows.max() < 0 or cols.min() > W or rows.min() > H:
            continue
        mask = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(mask, np.round(np.stack([cols, rows], axis=1) * 16).astype(np.int32), 1,
                           lineType=cv2.LINE_8, shift=4)
        if mask.any():
            layers.append(mask > 0)
            used.append(pl)
    return (np.stack(layers) if layers else np.zeros((0, H, W), bool)), used


def _quantiles(h: np.ndarray, *percents: float) -> list[np.ndarray]:
    """Row-wise percentiles of (k, n) values, linear between order statistics, from one sort
    (rows holding NaN give meaningless values: the caller masks them as unknown)."""
    srt = np.sort(h, axis=1)
    n = h.shape[1]
    out = []
    for q in percents:
        pos = q / 100.0 * (n - 1)
        i = math.floor(pos)
        j = min(i + 1, n - 1)
        out.append(srt[:, i] + (pos - i) * (srt[:, j] - srt[:, i]))
    return out


def _despeckle(height: np.ndarray) -> np.ndarray:
    """3 x 3 median of the heightmap where all nine cells are known (a new array).

    The accumulated heightmap's cells hold a few laser returns each (2-3 on a floor seen from
    metres away), with outliers of several cm; a median removes them and keeps straight edges
    (a step's) where they are; features narrower than two cells (4 cm) go with the noise.
    """
    known = np.isfinite(height)
    med = cv2.medianBlur(np.where(known, height, 0.0).astype(np.float32), 3)
    full = cv2.erode(known.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0
    return np.where(full, med, height).astype(np.float32)


class _Terrain:
    """The heightmap with plane labels, evaluated for many sole poses at once."""

    def __init__(self, height: np.ndarray | None, origin, resolution: float, planes: Sequence,
                 p: PlannerParams, default_z: float):
        self.p = p
        self.default_z = default_z
        # Samples 2 cells apart over the sole read 3 x 3 pooled maps (max, min, all known), so
        # every cell under the sole is covered at a ninth of the gathers.
        self.samples = sole_samples(p.foot_length + 2 * p.edge_margin, p.foot_width + 2 * p.edge_margin,
                                    2.0 * resolution if height is not None else 1.0)
        self.dist = None
        if height is None:
            self.height = None
            return
        self.height = _despeckle(np.asarray(height, dtype=np.float32))
        self.origin = np.asarray(origin, float)
        self.res = float(resolution)
        # Where each walkable plane's polygon lies (the foothold test picks among them).
        self.masks, self.planes = plane_masks(self.height.shape, self.origin, self.res, planes)
        # Plane coefficients for z = a x + b y + c.
        self.coef = np.array([[-pl.normal[0] / pl.normal[2], -pl.normal[1] / pl.normal[2],
                               -pl.offset / pl.normal[2]] for pl in self.planes]).reshape(-1, 3)
        self.dist = None
        self.keep_free: list[tuple[float, float]] = []
        self._pool()

    def _pool(self) -> None:
        k = np.ones((3, 3), np.uint8)
        known = np.isfinite(self.height)
        self.known3 = cv2.erode(known.astype(np.uint8), k, borderValue=0) > 0
        self.hmax = cv2.dilate(np.where(known, self.height, -1e3).astype(np.float32), k)
        self.hmin = cv2.erode(np.where(known, self.height, 1e3).astype(np.float32), k)

    def assume_ground(self, stances: Sequence[tuple[Footstep, Footstep, float]], margin: float | None = None,
                      known_too: bool = False) -> None:
        """Take the unknown cells under and between each stance's soles (grown by ``margin``,
        default ``standing_margin``) as ground at that stance's height (third element);
        ``known_too``: the known cells as well (the soles the robot stands on now: whatever the
        map holds there, remnants of its own legs or noise, the ground is where its feet are)."""
        if self.height is None or not stances:
            return
        m = self.p.standing_margin if margin is None else margin
        mask = np.zeros(self.height.shape, np.uint8)
        zimg = np.zeros(self.height.shape, np.float32)
        for a, b, z in stances:
            pts = []
            for f in (a, b):
                c, s = math.cos(f.yaw), math.sin(f.yaw)
                for u in (-self.p.foot_length / 2 - m, self.p.foot_length / 2 + m):
                    for v in (-self.p.foot_width / 2 - m, self.p.foot_width / 2 + m):
                        pts.append((f.x + c * u - s * v, f.y + s * u + c * v))
            px = (np.array(pts) - self.origin) / self.res
            hull = cv2.convexHull(np.round(px * 16).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
            cv2.fillConvexPoly(zimg, hull, float(z), lineType=cv2.LINE_8, shift=4)
        fill = (mask > 0) & (known_too | ~np.isfinite(self.height))
        if fill.any():
            self.height[fill] = zimg[fill]
            self._pool()

    def _index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        col = np.floor((xy[..., 0] - self.origin[0]) / self.res).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.res).astype(np.int64)
        H, W = self.height.shape
        inside = (row >= 0) & (row < H) & (col >= 0) & (col < W)
        return inside, np.where(inside, row, 0), np.where(inside, col, 0)

    def heights(self, xy: np.ndarray) -> np.ndarray:
        """Heights at (..., 2) points (NaN unknown or outside the window)."""
        inside, r, c = self._index(xy)
        return np.where(inside, self.height[r, c], np.nan)

    def footholds(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Evaluate (k, 3) sole poses (x, y, yaw).

        Returns:
            ``(ok, z, why)``: (k,) bool, (k,) foothold height (NaN unknown), (k,) int code
            (0 ok, 1 unknown, 2 an edge or rough ground) for the failure reasons.
        """
        k = len(poses)
        if self.height is None:
            return np.ones(k, bool), np.full(k, self.default_z), np.zeros(k, np.int8)
        c, s = _rot(poses[:, 2])
        S = self.samples
        wx = poses[:, None, 0] + c[:, None] * S[None, :, 0] - s[:, None] * S[None, :, 1]
        wy = poses[:, None, 1] + s[:, None] * S[None, :, 0] + c[:, None] * S[None, :, 1]
        inside, r, cc = self._index(np.stack([wx, wy], axis=-1))
        known = (inside & self.known3[r, cc]).all(axis=1)
        hi = self.hmax[r, cc].max(axis=1)
        lo = self.hmin[r, cc].min(axis=1)
        # On a plane: of the planes whose polygon covers the sole's centre, the one nearest the
        # height the sole rests on (overlapping planes: a floor's hull also covers the step on
        # it, and a smeared map may hold layers; the list's order must not decide), the median
        # of the sole's cells within plane_tolerance of it, nothing under the sole rising above
        # it by more than bump_tolerance and nothing dropping below it by more than
        # drop_tolerance (an edge: a step's is 10-15 cm). Shallower dips are the map's, not the
        # floor's (scans placed with a pose a few cm off while stepping down leave such
        # stripes): the plane, fitted on the whole accumulated cloud, is the better height
        # (ch. 6 §2.2) - when the resting height or the median is within snap_tolerance of it;
        # farther, the resting height is kept rather than moving the foot onto a surface the
        # heightmap does not show there.
        ci, cr, ccc = self._index(poses[:, :2])
        h = np.where(inside, self.height[r, cc], np.nan)
        med, top = _quantiles(h, 50.0, self.p.sole_percentile)
        flat = known & (hi - lo <= self.p.flat_tolerance)
        z = np.where(known, 0.5 * (hi + lo), np.nan)
        on_plane = np.zeros(k, bool)
        if len(self.planes):
            cover = self.masks[:, cr, ccc] & ci[None, :]  # (P, k)
            zp = self.coef[:, :1] * poses[None, :, 0] + self.coef[:, 1:2] * poses[None, :, 1] + self.coef[:, 2:]
            with np.errstate(invalid="ignore"):
                dev = np.where(cover, np.abs(zp - top[None, :]), np.inf)
                dev = np.where(np.isnan(dev), np.inf, dev)
                best = np.argmin(dev, axis=0)
                cols = np.arange(k)
                zb, db = zp[best, cols], dev[best, cols]
                on_plane = known & (np.abs(med - zb) <= self.p.plane_tolerance) \
                    & (hi <= zb + self.p.bump_tolerance) & (lo >= zb - self.p.drop_tolerance)
                snap = (db <= self.p.snap_tolerance) | (np.abs(med - zb) <= self.p.snap_tolerance)
            z = np.where(on_plane, np.where(snap, zb, top), z)
        ok = on_plane | flat
        why = np.where(ok, 0, np.where(~known, 1, 2)).astype(np.int8)
        return ok, z, why

    def coarse_graph(self, cell: float, clearance: float):
        """The coarse walking graph (the heuristic's and the frontier's).

        Coarse cells (``cell`` m) are blocked when unknown or when their height range exceeds
        the step height (walls, posts, table edges: what the heightmap shows), grown by
        ``clearance``; neighbours connect when their heights differ by at most a step.

        Returns:
            ``(G, free, known, cres)``: the csr adjacency (weights in m), (Hc, Wc) free and
            known masks, and the coarse cell edge [m].
        """
        k = max(1, int(round(cell / self.res)))
        H, W = self.height.shape
        h = self.height[: H - H % k, : W - W % k]
        Hc, Wc = h.shape[0] // k, h.shape[1] // k
        blocks = h.reshape(Hc, k, Wc, k).transpose(0, 2, 1, 3).reshape(Hc, Wc, k * k)
        known = np.isfinite(blocks)
        n = known.sum(axis=2)
        hi = np.where(known, blocks, -np.inf).max(axis=2)
        lo = np.where(known, blocks, np.inf).min(axis=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            med = np.where(known, blocks, 0.0).sum(axis=2) / n  # mean height (NaN when unknown)
        # A cell is impassable when it holds, or borders, a rise higher than a step (a wall's
        # cells and the floor at its foot; a step's edge is not).
        ker3 = np.ones((3, 3), np.uint8)
        filled = np.where(n > 0, med, np.nan).astype(np.float32)
        up = cv2.dilate(np.where(n > 0, hi, -1e3).astype(np.float32), ker3)
        down = cv2.erode(np.where(n > 0, lo, 1e3).astype(np.float32), ker3)
        blocked = (n == 0) | (hi - lo > self.p.max_step_height) | (up - filled > self.p.max_step_height) \
            | (filled - down > self.p.max_step_height)
        # The border cells already stand one cell inside the clearance.
        r = max(0, int(round(clearance / (k * self.res))) - 1)
        if r > 0:
            ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            grown = cv2.dilate(blocked.astype(np.uint8), ker) > 0
            # Near the start and the goal, the clearance is waived out to one cell beyond it:
            # a robot standing closer than the clearance to a table must be able to step away.
            blocked = (grown & ~self._near(Hc, Wc, k, reach=r + 2)) | blocked
        # The cells the robot stands on (and the goal stance, whose footholds are checked) are
        # passable whatever borders them: standing with its toes under a table top, the start
        # cell borders the table's edge, and a blocked start cut the whole graph off
        # (door_carry_valve seed 3: no frontier from the box pick-up stance).
        blocked &= ~self._near(Hc, Wc, k, reach=1)
        free = ~blocked
        idx = np.arange(Hc * Wc).reshape(Hc, Wc)
        rows, cols, wts = [], [], []
        cres = k * self.res
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            a = (slice(0, Hc - dr), slice(max(0, -dc), Wc - max(0, dc)))
            b = (slice(dr, Hc), slice(max(0, dc), Wc + min(0, dc)))
            ok = free[a] & free[b] & (np.abs(med[a] - med[b]) <= self.p.max_step_height)
            w = cres * math.hypot(dr, dc)
            rows.append(idx[a][ok]); cols.append(idx[b][ok]); wts.append(np.full(int(ok.sum()), w))
        rows, cols, wts = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
        G = coo_matrix((np.r_[wts, wts], (np.r_[rows, cols], np.r_[cols, rows])), shape=(Hc * Wc,) * 2).tocsr()
        return G, free, n > 0, cres

    def distance_field(self, goal_xy: Sequence[float], cell: float, clearance: float) -> None:
        """Shortest walking distance to the goal on the coarse graph (the A* heuristic's
        distance): Dijkstra (scipy) from the goal gives ``self.dist``."""
        G, free, _, cres = self.coarse_graph(cell, clearance)
        Hc, Wc = free.shape
        gc = int(math.floor((goal_xy[0] - self.origin[0]) / cres))
        gr = int(math.floor((goal_xy[1] - self.origin[1]) / cres))
        if not (0 <= gr < Hc and 0 <= gc < Wc):
            return
        d = dijkstra(G, indices=gr * Wc + gc).reshape(Hc, Wc)
        self.dist = d
        self.dist_res = cres

    def frontier_goals(self, start_xy: Sequence[float], goal_xy: Sequence[float], cell: float, clearance: float,
                       margin: float, min_progress: float, count: int = 8) -> list[tuple[float, float]]:
        """Receding-horizon subgoals: reachable known places nearest the goal.

        The coarse cells reachable from the start on the walking graph that lie at least
        ``margin`` inside the known area (a foothold there is seen, not guessed at the edge of
        the laser's reach) and are at least ``min_progress`` nearer the goal (straight line)
        than the start, best (nearest the goal) first, at most ``count``, spread out (one per
        0.3 m). Empty when none.
        """
        G, free, known, cres = self.coarse_graph(cell, clearance)
        Hc, Wc = free.shape
        sc = int(math.floor((start_xy[0] - self.origin[0]) / cres))
        sr = int(math.floor((start_xy[1] - self.origin[1]) / cres))
        if not (0 <= sr < Hc and 0 <= sc < Wc):
            return []
        d = dijkstra(G, indices=sr * Wc + sc).reshape(Hc, Wc)
        # Distance of each cell to the nearest unknown one (the window's border counts as unknown).
        pad = np.pad(known.astype(np.uint8), 1, constant_values=0)
        inside = cv2.distanceTransform(pad, cv2.DIST_L2, 5)[1:-1, 1:-1] * cres
        cand = np.isfinite(d) & free & (inside >= margin + 0.5 * cres)
        if not cand.any():
            return []
        rr, cc = np.nonzero(cand)
        xs = self.origin[0] + (cc + 0.5) * cres
        ys = self.origin[1] + (rr + 0.5) * cres
        rem = np.hypot(goal_xy[0] - xs, goal_xy[1] - ys)
        here = math.hypot(goal_xy[0] - start_xy[0], goal_xy[1] - start_xy[1])
        good = rem <= here - min_progress
        out: list[tuple[float, float]] = []
        for i in np.argsort(rem[good], kind="stable"):
            x, y = float(xs[good][i]), float(ys[good][i])
            if all(math.hypot(x - a, y - b) >= 0.3 for a, b in out):
                out.append((x, y))
                if len(out) >= count:
                    break
        return out

    def _near(self, Hc: int, Wc: int, k: int, reach: int = 2) -> np.ndarray:
        """Coarse cells within ``reach`` cells of the start and the goal stance (the clearance
        must not cut them off)."""
        out = np.zeros((Hc, Wc), bool)
        cres = k * self.res
        for x, y in self.keep_free:
            c = int(math.floor((x - self.origin[0]) / cres))
            r = int(math.floor((y - self.origin[1]) / cres))
            out[max(0, r - reach): max(0, r + reach + 1), max(0, c - reach): max(0, c + reach + 1)] = True
        return out

    def goal_distance(self, x: float, y: float) -> float:
        """Walking distance to the goal from (x, y) on the coarse grid, bilinear between cell
        centres (a per-cell constant would make a long step and a short one look alike to the
        search); inf if cut off."""
        fx = (x - self.origin[0]) / self.dist_res - 0.5
        fy = (y - self.origin[1]) / self.dist_res - 0.5
        c, r = int(math.floor(fx)), int(math.floor(fy))
        D = self.dist
        if not (0 <= r < D.shape[0] - 1 and 0 <= c < D.shape[1] - 1):
            rr, cc = int(round(fy)), int(round(fx))
            if 0 <= rr < D.shape[0] and 0 <= cc < D.shape[1]:
                return float(D[rr, cc])
            return math.inf
        q = D[r:r + 2, c:c + 2]
        if not np.isfinite(q).all():
            return float(D[int(round(fy)), int(round(fx))]) if np.isfinite(q).any() else math.inf
        ax, ay = fx - c, fy - r
        return float((q[0, 0] * (1 - ax) + q[0, 1] * ax) * (1 - ay) + (q[1, 0] * (1 - ax) + q[1, 1] * ax) * ay)

    def path_max(self, a: np.ndarray, b: np.ndarray, n: int = 6) -> np.ndarray:
        """Highest terrain along the segments a -> b ((k, 2) each) of the sole's centre line
        (3 x 3 pooled; unknown cells do not count: the footholds at both ends are checked)."""
        if self.height is None:
            return np.full(len(a), -np.inf)
        t = np.linspace(0.0, 1.0, n)[None, :, None]
        inside, r, c = self._index(a[:, None, :] * (1 - t) + b[:, None, :] * t)
        return np.where(inside, self.hmax[r, c], -1e3).max(axis=1)


def evaluate_footholds(poses: np.ndarray, height: np.ndarray, origin: Sequence[float], resolution: float,
                       planes: Sequence = (), params: PlannerParams = PlannerParams()
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Foothold check and height of (k, 3) sole poses (x, y, yaw) on a heightmap, as the planner does.

    Returns:
        ``(ok, z)``: (k,) whether each lies fully on one plane or flat patch, and its height (the
        plane's where it is on one) [m].
    """
    terrain = _Terrain(np.asarray(height), origin, resolution, planes, params, 0.0)
    ok, z, _ = terrain.footholds(np.asarray(poses, dtype=float).reshape(-1, 3))
    return ok, z


def _foot_beside(f: Footstep, spacing: float) -> Footstep:
    s = 1.0 if f.side == "right" else -1.0  # the other foot is to the left of a right foot
    return Footstep(other(f.side), f.x - math.sin(f.yaw) * s * spacing, f.y + math.cos(f.yaw) * s * spacing,
                    f.yaw, f.z)


def goal_feet(goal: Sequence[float], spacing: float) -> tuple[Footstep, Footstep]:
    """(left, right) soles of a stance goal (x, y, yaw), z = 0."""
    x, y, yaw = (float(v) for v in goal)
    dx, dy = -math.sin(yaw) * spacing / 2, math.cos(yaw) * spacing / 2
    return Footstep("left", x + dx, y + dy, yaw), Footstep("right", x - dx, y - dy, yaw)


def within_limits(stance: Footstep, swing: Footstep, p: PlannerParams) -> bool:
    """Whether ``swing`` (the other side) is one gait step from ``stance``."""
    c, s = math.cos(stance.yaw), math.sin(stance.yaw)
    dx, dy = swing.x - stance.x, swing.y - stance.y
    fx, fy = c * dx + s * dy, -s * dx + c * dy
    sign = 1.0 if swing.side == "left" else -1.0
    lat = sign * fy - p.spacing
    turn = sign * wrap_angle(swing.yaw - stance.yaw)
    reach = p.climb_forward if abs(swing.z - stance.z) >= p.climb_height else p.max_forward
    return (-p.max_backward - 1e-9 <= fx <= reach + 1e-9 and -0.04 - 1e-9 <= lat <= p.max_side + 1e-9
            and -p.max_turn_inward - 1e-9 <= turn <= p.max_turn + 1e-9)


def plan_footsteps(left: Footstep, right: Footstep, goal: Sequence[float], height: np.ndarray | None = None,
                   origin: Sequence[float] | None = None, resolution: float = 0.02, planes: Sequence = (),
                   collides: Collision | None = None, params: PlannerParams = PlannerParams(),
                   first: str | None = None, stood: Sequence[tuple[Footstep, Footstep]] = (),
                   partial: bool = False, backoff: float = 0.0) -> FootstepPlan:
    """Plan footsteps from the current feet to a stance goal on a heightmap.

    Args:
        left, right: current soles (the frame of the heightmap; their z is the current height).
        goal: stance goal (x, y, yaw): the midpoint between the soles and their yaw.
        height: (H, W) terrain heights [m], NaN unknown; None: no map (flat floor at the feet).
        origin: xy of cell [0, 0]'s corner; cell [row, col] covers x in origin[0] + col·res ...
        resolution: cell edge [m].
        planes: detected planes (``normal``, ``offset``, ``polygon`` (k, 3)) to snap footholds to.
        collides: body-box check ``collides(x, y, yaw, z)`` (None: no obstacles beyond terrain).
        params: settings.
        first: the side that must swing first (None: either).
        stood: earlier stances (pairs of soles, this frame) the robot stood on: like the current
            feet, the unknown ground around them is taken as the floor they stood on (the start
            stance, hidden from the laser by the robot's own body, is never seen otherwise).
        partial: receding horizon: when the goal stance is on unknown terrain (or outside the
            heightmap's window) or no plan reaches it (the way may cross unknown ground), plan to
            the reachable known place nearest the goal instead (``_Terrain.frontier_goals``:
            a few tens of cm inside the known area, facing the goal), marked ``partial``; fail
            only when no such place brings the robot ``frontier_progress`` nearer the goal.
        backoff: a goal stance in collision with the map or on uneven ground (a stance planned
            from a recognised object a few cm too close to the furniture it stands on, the map's
            5 cm cells reaching into the body box, clutter at the furniture's foot) is moved back along its facing, 5 cm at a time up to
            this far, to the first stance that is free and on good footholds (``backed_off``);
            0: fail [m].

    Returns:
        A :class:`FootstepPlan`; ``ok`` False with a one-line ``reason`` when no plan exists.
    """
    t0 = time.process_time()
    p = params
    if first not in (None, "left", "right"):
        raise ValueError(f"first must be 'left', 'right' or None, not {first!r}")
    if height is not None:
        height = np.asarray(height)
        if height.ndim != 2 or origin is None or not resolution > 0:
            raise ValueError("height must be (H, W) with an origin and a positive resolution")
    gx, gy, gyaw = (float(v) for v in goal)
    z_feet = min(left.z, right.z)
    terrain = _Terrain(height, origin, resolution, planes, p, z_feet)
    start_z = math.nan
    if terrain.height is not None:
        under = []
        for f in (left, right):
            c, s = math.cos(f.yaw), math.sin(f.yaw)
            S = sole_samples(p.foot_length, p.foot_width, 0.02)
            under.append(terrain.heights(np.stack([f.x + c * S[:, 0] - s * S[:, 1],
                                                   f.y + s * S[:, 0] + c * S[:, 1]], axis=1)))
        per_foot = [float(np.nanmedian(u)) if np.isfinite(u).any() else math.nan for u in under]
        under = np.concatenate(under)
        start_z = float(np.nanmedian(under)) if np.isfinite(under).any() else math.nan
        ok_feet, z_feet_map, _ = terrain.footholds(np.array([[f.x, f.y, f.yaw] for f in (left, right)]))
        if ok_feet.all() and abs(z_feet_map[0] - z_feet_map[1]) < 0.02:
            start_z = float(np.mean(z_feet_map))  # on a plane: its height (ch. 6 §2.2), not the cells'
        z_here = start_z if math.isfinite(start_z) else z_feet
        level = all(math.isfinite(z) for z in per_foot) and abs(per_foot[0] - per_foot[1]) < 0.02 \
            and abs((left.z - right.z)) < 0.02
        # Ground the robot stands or stood on is known to hold it, seen or not (heights: the
        # remembered stances are given in the caller's z, like the feet).
        if level:  # both feet on one level: the ground under them is where they are
            terrain.assume_ground([(left, right, z_here)], margin=0.0, known_too=True)
        terrain.assume_ground([(left, right, z_here)]
                              + [(a, b, min(a.z, b.z) - (z_feet - z_here)) for a, b in stood])
    # The heightmap's heights are in its own frame; the feet's z is the caller's. Work in the
    # heightmap's heights and hand back footsteps in the caller's: shift by the difference.
    dz_frame = z_feet - start_z if math.isfinite(start_z) else 0.0
    collision_cache: dict[tuple, bool] = {}

    def body_hits(x: float, y: float, yaw: float, z: float) -> bool:
        if collides is None:
            return False
        key = (round(x / 0.02), round(y / 0.02), round(wrap_angle(yaw) / (2 * math.pi / 90)), round(z / 0.02))
        hit = collision_cache.get(key)
        if hit is None:
            hit = bool(collides(x, y, yaw, z))
            collision_cache[key] = hit
        return hit

    def done(footsteps: list[Footstep], ok: bool, reason: str = "", expanded: int = 0, cost: float = 0.0):
        out = [Footstep(f.side, f.x, f.y, f.yaw, f.z + dz_frame) for f in footsteps]
        return FootstepPlan(out, ok, reason, expanded, time.process_time() - t0, start_z, cost)

    # Already there?
    mx, my = (left.x + right.x) / 2, (left.y + right.y) / 2
    myaw = math.atan2(math.sin(left.yaw) + math.sin(right.yaw), math.cos(left.yaw) + math.cos(right.yaw))
    if math.hypot(gx - mx, gy - my) <= p.goal_xy and abs(wrap_angle(gyaw - myaw)) <= p.goal_yaw:
        return done([], True)

    def frontier(reason: str, expanded: int = 0) -> FootstepPlan:
        """Receding horizon: a plan to known ground toward the goal, or the failure ``reason``."""
        if not partial or terrain.height is None:
            return done([], False, reason, expanded)
        terrain.keep_free = [(mx, my)]  # the clearance must not cut the start off (as for the heuristic)
        # Many candidates, their footholds checked at once: the nearest the goal are often at the
        # edge of what the laser saw, on the hole-filled shadow behind a step (door_carry_valve
        # seed 4: the eight nearest all 'uneven'), while good ground lies a little farther back.
        subs = terrain.frontier_goals((mx, my), (gx, gy), p.heuristic_cell, p.heuristic_clearance,
                                      p.frontier_margin, p.frontier_progress, count=p.frontier_candidates)
        def no_progress() -> FootstepPlan:
            return done([], False, f"{reason} (and no reachable known ground is "
                                   f"{p.frontier_progress:.2f} m nearer the goal)", expanded)

        if not subs:
            return no_progress()
        sxy = np.array(subs, float)
        far = np.hypot(gx - sxy[:, 0], gy - sxy[:, 1]) > 0.5
        # Face the goal from the subgoal (the next plan walks on that way); near it, its yaw.
        syaws = np.where(far, np.arctan2(gy - sxy[:, 1], gx - sxy[:, 0]), gyaw)
        feet = [goal_feet((float(x), float(y), float(t)), p.spacing) for (x, y), t in zip(sxy, syaws)]
        fok, fz, _ = terrain.footholds(np.array([[f.x, f.y, f.yaw] for pair in feet for f in pair]))
        fok, fz = fok.reshape(-1, 2).all(axis=1), fz.reshape(-1, 2)
        good = fok & (np.abs(fz[:, 0] - fz[:, 1]) <= 0.02)
        tried = 0
        for i in np.flatnonzero(good):
            sx, sy, syaw = float(sxy[i, 0]), float(sxy[i, 1]), float(syaws[i])
            if body_hits(sx, sy, syaw, float(fz[i].min())):
                continue
            tried += 1
            sub = plan_footsteps(left, right, (sx, sy, syaw), height, origin, resolution, planes, collides,
                                 params, first=first, stood=stood, partial=False)
            if sub.ok and sub.footsteps:
                sub.partial, sub.subgoal, sub.partial_reason = True, (sx, sy, syaw), reason
                sub.seconds = time.process_time() - t0
                return sub
            if tried >= p.frontier_tries:
                break
        return no_progress()

    def backed_off(reason: str) -> FootstepPlan:
        """The goal stance moved back along its facing, 5 cm at a time up to ``backoff``, to the
        first that is on good footholds and free; or the failure ``reason``."""
        cg, sg = math.cos(gyaw), math.sin(gyaw)
        for d in np.arange(0.05, backoff + 1e-9, 0.05):
            bx, by = gx - d * cg, gy - d * sg
            bl, br = goal_feet((bx, by, gyaw), p.spacing)
            bok, bz, _ = terrain.footholds(np.array([[f.x, f.y, f.yaw] for f in (bl, br)]))
            if not bok.all() or abs(bz[0] - bz[1]) > p.max_step_height or body_hits(bx, by, gyaw, float(min(bz))):
                continue
            sub = plan_footsteps(left, right, (bx, by, gyaw), height, origin, resolution, planes, collides,
                                 params, first=first, stood=stood, partial=partial)
            sub.backed_off = float(d)
            sub.seconds = time.process_time() - t0
            return sub
        return done([], False, reason + (f" (and up to {backoff:.2f} m behind it)" if backoff > 0 else ""))

    # The goal stance's footholds and body.
    gl, gr = goal_feet((gx, gy, gyaw), p.spacing)
    gok, gz, gwhy = terrain.footholds(np.array([[f.x, f.y, f.yaw] for f in (gl, gr)]))
    if not gok.all():
        what = {1: "unknown (unmapped) terrain", 2: "an edge or uneven ground"}[int(gwhy[~gok][0])]
        reason = f"no plan: the goal stance ({gx:.2f}, {gy:.2f}) is on {what}"
        # Unknown: plan toward it over known ground. Uneven: a stance planned from a recognised
        # object next to furniture lands on the map's clutter at the furniture's foot (door_carry_valve
        # seed 0: the box stance 'on an edge or uneven ground' beside the table), so back off as
        # from a collision.
        return frontier(reason) if int(gwhy[~gok][0]) == 1 else backed_off(reason)
    goal_z = {"left": float(gz[0]), "right": float(gz[1])}
    if abs(goal_z["left"] - goal_z["right"]) > p.max_step_height:
        return done([], False, f"no plan: the goal stance ({gx:.2f}, {gy:.2f}) straddles a height change")
    if body_hits(gx, gy, gyaw, min(goal_z.values())):
        return backed_off(f"no plan: the goal stance ({gx:.2f}, {gy:.2f}) is in collision with the map")
    goal_foot = {"left": Footstep("left", gl.x, gl.y, gyaw, goal_z["left"]),
                 "right": Footstep("right", gr.x, gr.y, gyaw, goal_z["right"])}
    if terrain.height is not None and math.hypot(gx - mx, gy - my) > p.heuristic_cell * 3:
        terrain.keep_free = [(mx, my), (gx, gy)]
        terrain.distance_field((gx, gy), p.heuristic_cell, p.heuristic_clearance)

    # Start feet in the heightmap's heights.
    zl = left.z - dz_frame
    zr = right.z - dz_frame
    # Nodes: parallel lists. Node i is a placed foot; PAR[i] the stance it swung from.
    X: list[float] = []
    Y: list[float] = []
    TH: list[float] = []
    Z: list[float] = []
    SIDE: list[str] = []
    PAR: list[int] = []
    G: list[float] = []
    n_yaw = int(round(2 * math.pi / p.lattice_yaw))

    def add(x, y, th, z, side, parent, g) -> int:
        X.append(x); Y.append(y); TH.append(th); Z.append(z); SIDE.append(side); PAR.append(parent); G.append(g)
        return len(X) - 1

    inv_xy, inv_yaw = 1.0 / p.lattice_xy, 1.0 / p.lattice_yaw

    def key(side: str, x: float, y: float, th: float) -> tuple:
        return (side, round(x * inv_xy), round(y * inv_xy), round(th * inv_yaw) % n_yaw)

    h_scale = 1.0 + p.step_cost / p.max_forward
    # A stance turns at most max_turn per two steps.
    h_turn = p.turn_weight + 2.0 * p.step_cost / p.max_turn

    def heuristic(x: float, y: float, yaw: float) -> float:
        d = math.hypot(gx - x, gy - y)
        heading = math.atan2(gy - y, gx - x)
        if terrain.dist is not None:
            dg = terrain.goal_distance(x, y)
            if not math.isfinite(dg):
                dg = 100.0 + d  # cut off on the coarse grid: not pruned (the grid is coarse), last
            detour = dg > 1.1 * d + 0.2  # an 8-connected grid overestimates by up to 8 %
            d = max(d, dg - terrain.dist_res)
        else:
            detour = False
        turn = abs(wrap_angle(gyaw - yaw))
        if d > 0.5 and not detour:
            # Far from the goal a biped walks facing its way (forward steps are the long ones):
            # turn to the heading, walk, turn to the goal's yaw; blended in over 0.5-1.5 m. Not
            # on a detour round an obstacle: the way there is not a heading the field gives
            # cleanly (it jumps where two ways round are equally long), and it misleads the search.
            via = abs(wrap_angle(heading - yaw)) + abs(wrap_angle(gyaw - heading))
            a = min(1.0, d - 0.5)
            turn = (1.0 - a) * turn + a * via
        return h_scale * d + h_turn * turn

    openq: list[tuple[float, int, int]] = []
    closed: set[tuple] = set()
    best_g: dict[tuple, float] = {}
    roots: set[int] = set()
    feet = {"left": (left, zl), "right": (right, zr)}
    for last in ("left", "right"):  # `last`: the stance foot; the other swings first
        if first is not None and other(last) != first:
            continue
        older, zo = feet[other(last)]
        cur, zc = feet[last]
        a = add(older.x, older.y, older.yaw, zo, older.side, -1, 0.0)
        b = add(cur.x, cur.y, cur.yaw, zc, last, a, 0.0)
        roots.update((a, b))
        heapq.heappush(openq, (p.weight * heuristic(mx, my, myaw), b, b))

    A = actions(p)
    # Sole overlap depends on the action only (relative to the stance foot): once per side.
    crossing = {}
    for side, sg in (("left", 1.0), ("right", -1.0)):
        rel = np.stack([A[:, 0], sg * (p.spacing + A[:, 1]), sg * A[:, 2]], axis=1)
        crossing[side] = soles_overlap(np.zeros(3), rel, p.foot_length, p.foot_width, p.foot_gap)
    expanded = 0
    rejected = {"collision": 0, "foothold": 0, "height change": 0, "swing path": 0}
    while openq:
        if expanded >= p.max_expansions or (p.time_limit is not None and time.process_time() - t0 > p.time_limit):
            return frontier(f"no plan: search gave up after {expanded} expansions "
                            f"({time.process_time() - t0:.2f} s)", expanded)
        _, _, i = heapq.heappop(openq)
        ki = key(SIDE[i], X[i], Y[i], TH[i])
        if ki in closed:
            continue
        closed.add(ki)
        expanded += 1
        stance = Footstep(SIDE[i], X[i], Y[i], TH[i], Z[i])
        prev = PAR[i]  # where the swing foot is now
        swing_side = other(SIDE[i])
        # Close onto the goal stance: the swing foot to its goal foothold, then the other one.
        gsw, gst = goal_foot[swing_side], goal_foot[SIDE[i]]
        at_goal_stance = (math.hypot(stance.x - gst.x, stance.y - gst.y) <= p.goal_xy
                          and abs(wrap_angle(stance.yaw - gst.yaw)) <= p.goal_yaw)
        if (within_limits(stance, gsw, p) and abs(gsw.z - stance.z) <= p.max_step_height
                and (at_goal_stance or within_limits(gsw, gst, p))):
            fine = (_swing_ok(terrain, p, (X[prev], Y[prev], Z[prev]), gsw)
                    and not soles_overlap([stance.x, stance.y, stance.yaw], [gsw.x, gsw.y, gsw.yaw],
                                          p.foot_length, p.foot_width, p.foot_gap)[0])
            if fine and not at_goal_stance:
                fine = _swing_ok(terrain, p, (stance.x, stance.y, stance.z), gst)
            if fine:
                steps = []
                j = i
                while j not in roots:
                    steps.append(Footstep(SIDE[j], X[j], Y[j], TH[j], Z[j]))
                    j = PAR[j]
                steps.reverse()
                return done(steps + ([gsw] if at_goal_stance else [gsw, gst]), True, expanded=expanded, cost=G[i])
        # Expand all actions at once.
        sign = 1.0 if swing_side == "left" else -1.0
        c, s = math.cos(stance.yaw), math.sin(stance.yaw)
        lx = A[:, 0]
        ly = sign * (p.spacing + A[:, 1])
        nx = stance.x + c * lx - s * ly
        ny = stance.y + s * lx + c * ly
        nth = stance.yaw + sign * A[:, 2]
        poses = np.stack([nx, ny, nth], axis=1)
        ok, z, _ = terrain.footholds(poses)
        rejected["foothold"] += int(np.count_nonzero(~ok))
        with np.errstate(invalid="ignore"):
            dz_ok = np.abs(z - stance.z) <= p.max_step_height
        rejected["height change"] += int(np.count_nonzero(ok & ~dz_ok))
        ok &= dz_ok

        if ok.any():
            top = terrain.path_max(np.repeat([[X[prev], Y[prev]]], len(A), axis=0), poses[:, :2])
            ends = np.maximum(z, Z[prev])
            clear = top <= ends + p.swing_clearance
            rejected["swing path"] += int(np.count_nonzero(ok & ~clear))
            ok &= clear
            # Long steps only onto, off or over something (a foot stands a few cm off any edge).
            ok[-N_CLIMB:] &= ((np.abs(z[-N_CLIMB:] - stance.z) >= p.climb_height)
                              | (top[-N_CLIMB:] >= ends[-N_CLIMB:] + p.climb_height))
            ok &= ~crossing[swing_side]
        pmx, pmy = (X[prev] + stance.x) / 2, (Y[prev] + stance.y) / 2
        pyaw = math.atan2(math.sin(TH[prev]) + math.sin(stance.yaw), math.cos(TH[prev]) + math.cos(stance.yaw))
        for a in np.flatnonzero(ok):
            xa, ya, tha, za = float(nx[a]), float(ny[a]), float(wrap_angle(nth[a])), float(z[a])
            kj = key(swing_side, xa, ya, tha)
            if kj in closed:
                continue
            mxn, myn = (xa + stance.x) / 2, (ya + stance.y) / 2
            yawn = stance.yaw + sign * A[a, 2] / 2
            g = (G[i] + p.step_cost + math.hypot(mxn - pmx, myn - pmy)
                 + p.turn_weight * abs(wrap_angle(yawn - pyaw)))
            if g >= best_g.get(kj, math.inf) - 1e-12:
                continue
            if body_hits(mxn, myn, yawn, min(za, stance.z)):
                rejected["collision"] += 1
                continue
            best_g[kj] = g
            j = add(xa, ya, tha, za, swing_side, i, g)
            heapq.heappush(openq, (g + p.weight * heuristic(mxn, myn, yawn), j, j))
    worst = max(rejected, key=rejected.get)
    return frontier(f"no plan: the goal is unreachable ({expanded} placements explored; "
                    f"most candidate steps refused by {worst})", expanded)


def _swing_ok(terrain: _Terrain, p: PlannerParams, frm: tuple[float, float, float], to: Footstep) -> bool:
    """The swing foot's path from ``frm`` (x, y, z) to ``to`` clears the terrain."""
    top = terrain.path_max(np.array([[frm[0], frm[1]]]), np.array([[to.x, to.y]]))[0]
    return bool(top <= max(frm[2], to.z) + p.swing_clearance)
