"""The accumulated map (thesis §4.6, ch. 6 §2): lidar scans accumulated in the odometry-origin frame.

Pipeline, pure functions over numpy arrays with thin stateful wrappers:

1. **Placement** (:func:`scan_points`, :func:`lidar_pose`, :class:`PoseHistory`,
   :func:`place_scans`, :func:`place_batch`): each scan of the spinning laser becomes points in
   the odometry-origin frame with the base pose *at the scan's stamp* (interpolated: linear in
   position, slerp in rotation) and the head kinematics of that moment (Pinocchio's model). NaN,
   inf and out-of-range returns are dropped and counted, and so are returns above the map's
   vertical extent (``MapParams.map_above_base``).
2. **Self filtering** (:class:`RobotKinematics`, :func:`inside_shapes`): returns inside any URDF
   link's box or cylinder (``description.LINKS`` at that scan's joint angles, inflated by
   ``self_margin``, and tested along the beam) or inside the carried object's box are removed:
   the thesis's "bounding box of the known robot model" (ch. 6 §2.6), per link.
3. **Voxel cloud** (:class:`VoxelMap`): an incremental voxel hash (2.5 cm). Each voxel keeps the
   running centroid of its points (int8 offsets from the voxel centre) and a saturating count;
   insertion is vectorised (packed int64 keys, a vectorised open-addressing hash, ``bincount``
   sums), so its cost grows with the batch, never with the map (re-downsampling the whole map per
   scan grows from 29 ms to > 400 ms by 1.4 M points: issue 4). Memory is bounded by a voxel
   cap; above it the voxels farthest from the robot are evicted.
4. **Heightmap** (:class:`HeightGrid`, :func:`fill_holes`): 2 cm cells over an 8 x 8 m window that
   follows the robot (tiles it leaves are remembered), updated from newly inserted points only;
   each cell keeps the statistics of its *top surface layer* (a robust max); holes are filled by
   pull-push normalised convolution (the thesis's image-smoothing fill of sparse cells, §4.6.1).
5. **Planes** (:func:`detect_planes`): iterated, locally sampled RANSAC on a cloud snapshot,
   refined by least squares and split into connected patches with convex polygons; the layers a
   few cm apart that scans placed with pose errors make of one surface are taken with it and
   near-coincident planes merged (:func:`merge_planes`), so a smeared floor is one floor; a
   function of an immutable snapshot, so it can run in a worker (ch. 6 §2.2).
6. **Collision** (:class:`CollisionMap`): a python-fcl ``OcTree`` built on request from a
   snapshot's occupied voxels, with a body-box query that ignores a band above the soles (§4.6.2:
   steps are stepped on, not avoided).
7. :class:`AccumulatedMap`: the immutable value written to world ``"map"`` once per revolution.
   It shares the voxel arrays read-only with the builder, which never writes an array a snapshot
   holds (copy-on-write): publishing costs views of the voxel state, last-seen stamps and
   heightmap arrays; the next integration writes into the arrays of the snapshot before,
   brought up to date by copying the slots or cells changed since (ping-pong,
   :meth:`VoxelMap._unshare`, :meth:`HeightGrid._unshare`), or copies them whole if a reader
   still holds that one.

Frames: everything is in the odometry-origin frame ("odom") unless a name says otherwise; the
robot's own geometry is computed in ``base_link``. Units SI. Nothing here imports MuJoCo or the sim.
"""

from __future__ import annotations

import bisect
import functools
import math
import sys
import threading
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping, Sequence

import numpy as np

from keizoku.robot.description import JOINT_NAMES, LINKS, URDF_PATH, LinkSpec
from keizoku.robot_io import LidarScan
from keizoku.world_model.types import CarriedObject, Plane, rpy_to_matrix

# ------------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------------

DROP_REASONS = ("no_return", "inf", "below_min", "above_max", "self", "carried_object", "above_map")


@dataclass(frozen=True)
class MapParams:
    """Tuning of the accumulated map. Defaults are the values the tests and benchmark use.

    Attributes:
        voxel_size: voxel edge [m]. 2.5 cm: a little above the laser's 1 cm noise sigma, so a
            voxel's centroid averages several returns, and fine enough for 2 cm heightmap cells.
        max_voxels: voxel cap; above it the voxels farthest from the robot are evicted down to
            ``evict_to`` of it. Memory is bounded by it: 20 B per voxel of arrays (state, last
            seen, scratch, key) plus 16-32 B of hash table (int32 slots, kept at most 1/4 full:
            linear probing's long chains at higher loads cost more time than the memory is worth
            here), ~100 MB at the cap. A 20 x 20 m room holds about 2 M voxels below
            ``map_above_base`` at 2.5 cm (noise thickens surfaces to ~2 voxels).
        evict_to: fraction of ``max_voxels`` kept after an eviction (hysteresis: an eviction
            rebuilds the hash, ~0.5 s at the cap, so it should be rare).
        max_count: a voxel's centroid stops moving once this many points are averaged into it
            (then known to ~2 mm against 1 cm noise; later returns only refresh its last-seen
            stamp). Stored as uint8.
        height_resolution: heightmap cell [m].
        height_window: heightmap window edge [m], centred on the robot.
        height_band: thickness of a cell's top layer [m] (5 sigma of the laser noise): points more
            than this below a cell's top belong to a lower surface (a wall's foot, the floor under
            a step's edge) and do not pull its height down.
        height_merge: a batch's top layer within this of a cell's stored layer merges with it;
            farther above replaces it, farther below is ignored [m]. Wider than the band: in
            door_carry_valve seed 1 the floor before the valve held straight stripes 5-7 cm high
            (scan lines placed with a pose about a degree off, most likely: at 2-3 m that lifts
            floor returns by 4-5 cm) that made the valve stance 'uneven ground'. With the band's
            5 cm as the threshold, such a layer, once in a cell, replaced the floor there and the
            floor seen later was ignored as lower; with 8 cm the two merge and the floor's many
            returns win. Narrower than the lowest step the map must resolve (10 cm).
        map_above_base: the map's vertical extent: returns higher than this above ``base_link``
            (1.6 m: 2.65 m above the floor for a standing robot) are dropped as ``above_map``.
            What the map is for (footholds, body-box collision, planes to step on, targets within
            reach) lies below; a room's ceiling would otherwise be ~40 % of the returns and of the
            voxels, for nothing a humanoid plans with. None keeps everything.
        ceiling_above_base: points higher than this above ``base_link`` are left out of the
            heightmap (the room's ceiling is not terrain) [m].
        recentre_distance: the window recentres when the robot is this far from its centre [m].
        height_tile: the window moves in tiles of this size; tiles it leaves are remembered [m].
        fill_levels: pull-push pyramid levels of the hole filling (:func:`fill_holes`); they bound
            how far a hole is filled from data (4: ~16 cells = 32 cm; the spinning laser's stripes
            on the floor are 15-30 cm apart for a standing robot).
        self_margin: inflation of every link shape and of the carried object [m].
        plane_period: sim seconds between plane detections.
    """

    voxel_size: float = 0.025
    max_voxels: int = 2_000_000
    evict_to: float = 0.75
    max_count: int = 32
    height_resolution: float = 0.02
    height_window: float = 8.0
    height_band: float = 0.05
    height_merge: float = 0.08
    map_above_base: float | None = 1.6
    ceiling_above_base: float = 1.0
    recentre_distance: float = 1.5
    height_tile: float = 1.0
    fill_levels: int = 4
    self_margin: float = 0.03
    plane_period: float = 3.0


# ------------------------------------------------------------------------------------------------
# SE(3) helpers and pose interpolation
# ------------------------------------------------------------------------------------------------


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (n, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method)."""
    m00, m11, m22 = float(R[0, 0]), float(R[1, 1]), float(R[2, 2])
    tr = m00 + m11 + m22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = (0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s)
    q = np.array(q, dtype=float)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions, the short way round."""
    d = float(q0 @ q1)
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:  # nearly parallel: lerp is exact to 1e-7 and avoids dividing by sin(~0)
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    sin_th = math.sin(th)
    return (math.sin((1.0 - s) * th) * q0 + math.sin(s * th) * q1) / sin_th


def interpolate_pose(t: float, t0: float, T0: np.ndarray, t1: float, T1: np.ndarray) -> np.ndarray:
    """SE(3) pose at ``t`` between two stamped poses: linear position, slerp rotation.

    Outside ``[t0, t1]`` the nearer pose is returned (no extrapolation).
    """
    if t1 <= t0 or t <= t0:
        return T0.copy() if t <= t0 or t1 <= t0 else T1.copy()
    if t >= t1:
        return T1.copy()
    s = (t - t0) / (t1 - t0)
    out = np.eye(4)
    out[:3, 3] = T0[:3, 3] + s * (T1[:3, 3] - T0[:3, 3])
    out[:3, :3] = matrix_from_quat(slerp(quat_from_matrix(T0[:3, :3]), quat_from_matrix(T1[:3, :3]), s))
    return out


class PoseHistory:
    """A short, time-ordered history of base poses for placing scans at their own stamps.

    Args:
        span: seconds of history kept behind the newest pose.
    """

    def __init__(self, span: float = 2.0):
        self.span = float(span)
        self._t: list[float] = []
        self._T: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def newest(self) -> float:
        return self._t[-1] if self._t else -math.inf

    @property
    def oldest(self) -> float:
        return self._t[0] if self._t else math.inf

    def clear(self) -> None:
        self._t.clear()
        self._T.clear()

    def add(self, stamp: float, T: np.ndarray) -> bool:
        """Append a pose; a stamp not newer than the newest is ignored (returns False)."""
        stamp = float(stamp)
        if self._t and stamp <= self._t[-1]:
            return False
        self._t.append(stamp)
        self._T.append(np.array(T, dtype=float))
        cut = bisect.bisect_left(self._t, stamp - self.span)
        if cut > 0:  # keep one pose before the cut so a scan right at the edge can be bracketed
            cut -= 1
            del self._t[:cut]
            del self._T[:cut]
        return True

    def at(self, stamp: float) -> np.ndarray | None:
        """Interpolated pose at ``stamp``; None outside the history."""
        if not self._t or stamp < self._t[0] or stamp > self._t[-1]:
            return None
        i = bisect.bisect_left(self._t, stamp)
        if self._t[i] == stamp:
            return self._T[i].copy()
        return interpolate_pose(stamp, self._t[i - 1], self._T[i - 1], self._t[i], self._T[i])


# ------------------------------------------------------------------------------------------------
# Scan placement
# ------------------------------------------------------------------------------------------------

_TRIG_CACHE: dict[bytes, np.ndarray] = {}


def _beam_trig(angles: np.ndarray) -> np.ndarray:
    """(n, 2) cos/sin of the beam angles, cached: a scanner's beam table never changes."""
    key = angles.tobytes()
    cs = _TRIG_CACHE.get(key)
    if cs is None:
        cs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        if len(_TRIG_CACHE) > 8:
            _TRIG_CACHE.clear()
        _TRIG_CACHE[key] = cs
    return cs


_TRIG32_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _beam_trig32(cs: np.ndarray) -> np.ndarray:
    """(2, n) float32 cos/sin rows of a :func:`_beam_trig` table, cached with it."""
    hit = _TRIG32_CACHE.get(id(cs))
    if hit is None or hit[0] is not cs:
        if len(_TRIG32_CACHE) > 8:
            _TRIG32_CACHE.clear()
        hit = (cs, np.ascontiguousarray(cs.T, dtype=np.float32))
        _TRIG32_CACHE[id(cs)] = hit
    return hit[1]


def scan_points(scan: LidarScan, T_odom_lidar: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """The valid returns of one scan as points in the frame ``T_odom_lidar`` maps into.

    Beam ``i`` leaves the hub along ``Rx(spin) @ (cos a_i, sin a_i, 0)`` in the ``head_lidar``
    frame (``robot_io.LidarScan``: the laser plane is the hub's x-y plane rolled by ``spin_angle``
    about the hub's x axis), so a return at range r is ``T_odom_lidar @ (r·Rx(spin)·(cos a, sin a, 0))``.
    The spin is folded into the rotation once per scan: the per-beam work is one (n, 2) x (2, 3)
    product.

    Args:
        scan: the scan.
        T_odom_lidar: (4, 4) pose of the ``head_lidar`` hub (without the spin) in the target frame.

    Returns:
        ``(points, dropped)``: (m, 3) points of the valid returns, and counts of the dropped beams
        by reason (``no_return`` for NaN, ``inf``, ``below_min``, ``above_max``).
    """
    r = np.asarray(scan.ranges, dtype=float)
    finite = np.isfinite(r)
    with np.errstate(invalid="ignore"):
        low = r < scan.range_min
        high = r > scan.range_max
    ok = finite & ~low & ~high
    n_ok = int(np.count_nonzero(ok))
    if n_ok == r.size:
        dropped = {"no_return": 0, "inf": 0, "below_min": 0, "above_max": 0}
    else:
        n_nan = int(np.count_nonzero(np.isnan(r)))
        dropped = {"no_return": n_nan, "inf": int(r.size - np.count_nonzero(finite)) - n_nan,
                   "below_min": int(np.count_nonzero(low & finite)),
                   "above_max": int(np.count_nonzero(high & finite))}
    cs = _beam_trig(np.asarray(scan.angles, dtype=float))
    c, s = math.cos(scan.spin_angle), math.sin(scan.spin_angle)
    R = T_odom_lidar[:3, :3]
    # (R @ Rx(spin))[:, :2]: the laser plane's two in-plane axes in the target frame.
    M = np.stack([R[:, 0], R[:, 1] * c + R[:, 2] * s], axis=0)  # (2, 3)
    rc = cs[ok] * r[ok, None]
    return rc @ M + T_odom_lidar[:3, 3], dropped


# ------------------------------------------------------------------------------------------------
# Robot kinematics and self filtering
# ------------------------------------------------------------------------------------------------

_AXIS_TO_Z = {  # rotation taking a cylinder's local z to its link axis (columns: x, y, z)
    "x": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "z": np.eye(3),
}
_EYE3, _EYE4 = np.eye(3), np.eye(4)
_EYE3.setflags(write=False)
_EYE4.setflags(write=False)
_UNIT = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@dataclass(frozen=True)
class BodyShapes:
    """Boxes and z-axis cylinders, per scan, in a form :func:`inside_shapes` tests vectorised.

    Arrays have a leading scan axis ``S`` (the postures of one revolution) and a shape axis ``k``.

    Attributes:
        centres: (S, k, 3) shape centres.
        rotations: (S, k, 3, 3) frame <- shape; a cylinder's axis is its local z.
        half: (S, k, 3) half extents (a cylinder: radius, radius, half length), already inflated;
            negative for an absent shape (the carried-object slot when nothing is carried).
        cylinder: (k,) True for cylinders.
        carried: (k,) True for the carried object's box (counted apart).
    """

    centres: np.ndarray
    rotations: np.ndarray
    half: np.ndarray
    cylinder: np.ndarray
    carried: np.ndarray

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-scan, per-shape axis-aligned bounds (S, k, 3) each (conservative for cylinders)."""
        ext = np.einsum("skij,skj->ski", np.abs(self.rotations), self.half)
        return self.centres - ext, self.centres + ext


_CULL_GROUP = 4  # link shapes per cull group: consecutive in LINKS order, so neighbours on a chain
_GROUP_STARTS: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


def _cull_groups(carried: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and size of each cull group along the shape axis: runs of up to ``_CULL_GROUP`` link
    shapes, each carried-object slot alone (so an absent one empties only its own group). Cached."""
    key = carried.tobytes()
    groups = _GROUP_STARTS.get(key)
    if groups is None:
        out, run, prev = [], 0, False
        for i, c in enumerate(bool(x) for x in carried):
            if i == 0 or c or prev or run >= _CULL_GROUP:
                out.append(i)
                run = 0
            run, prev = run + 1, c
        starts = np.array(out, dtype=np.int64)
        groups = (starts, np.diff(np.append(starts, len(carried))))
        if len(_GROUP_STARTS) > 8:
            _GROUP_STARTS.clear()
        _GROUP_STARTS[key] = groups
    return groups


@dataclass(frozen=True)
class _ShapeBounds:
    """Axis-aligned bounds of one batch's shapes at three levels, for :func:`_inside_pairs`.

    ``lo``/``hi``: (3, S * k) per shape, axis-major (shape ``s * k + j`` of scan ``s``); ``glo``/``ghi``: (3, G, S) per cull group of consecutive
    shapes (``start``, ``size``: (G,) where each group lies on the shape axis); ``ulo``/``uhi``:
    (S, 3) per scan. Absent shapes (negative half extents) have an empty box (+inf / -inf) at
    every level, so they are left out of the group and scan bounds. The group bounds are axis-major
    with scans last: gathered per candidate point, every comparison then runs along the points
    (long loops, not 3- or G-element ones).
    """

    lo: np.ndarray
    hi: np.ndarray
    glo: np.ndarray
    ghi: np.ndarray
    start: np.ndarray
    size: np.ndarray
    ulo: np.ndarray
    uhi: np.ndarray


def _in_boxes(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether coordinate-major points ``p`` (3, ...) lie in the axis-aligned boxes ``lo``..``hi``
    (3, ...; broadcast against ``p``), one in-place comparison per axis bound."""
    inside = p[0] >= lo[0]
    inside &= p[0] <= hi[0]
    inside &= p[1] >= lo[1]
    inside &= p[1] <= hi[1]
    inside &= p[2] >= lo[2]
    inside &= p[2] <= hi[2]
    return inside

def _inside_pairs(p: np.ndarray, sc: np.ndarray, shapes: BodyShapes, b: _ShapeBounds):
    """Exact test of candidate points against their scan's shapes, after two bounds culls.

    A (point, group) cull against the bounds of groups of consecutive shapes first (G ~ 10
    columns instead of k ~ 39: most candidates are floor returns near the feet), then the
    surviving groups' shapes' own bounds, then the exact box/cylinder test on the pairs left. A
    group's box is the exact min/max of its shapes' boxes, so the pairs reaching the exact test
    are the same as with the per-shape cull alone, and so is the result.

    Returns:
        ``(inside, carried)``: (c,) bool masks.
    """
    c = len(p)
    inside = np.zeros(c, dtype=bool)
    carried = np.zeros(c, dtype=bool)
    if c == 0:
        return inside, carried
    pt = np.ascontiguousarray(p.T)  # (3, c)
    L = b.glo.take(sc, axis=2)  # (3, G, c): each candidate's own scan's group bounds
    H = b.ghi.take(sc, axis=2)
    pg, pc = _in_boxes(pt, L, H).nonzero()
    if pc.size == 0:
        return inside, carried
    # Each (point, group) pair becomes (point, shape) pairs for the group's members.
    size = b.size[pg]
    rep = np.arange(pc.size).repeat(size)
    first = size.cumsum() - size
    pk = b.start[pg][rep] + (np.arange(rep.size) - first[rep])
    pc = pc[rep]
    S, k = shapes.half.shape[:2]
    f = sc[pc] * k + pk  # the pair's shape, flat (scan-major) index
    # Axis-major gathers along one axis: rows of the pairs, not (pairs, 3) fancy-index blocks.
    ok = _in_boxes(pt.take(pc, axis=1), b.lo.take(f, axis=1), b.hi.take(f, axis=1))
    pc, pk, f = pc[ok], pk[ok], f[ok]
    if pc.size == 0:
        return inside, carried
    d = p[pc] - shapes.centres.reshape(S * k, 3).take(f, axis=0)
    local = np.einsum("pj,pji->pi", d, shapes.rotations.reshape(S * k, 3, 3).take(f, axis=0))  # R^T d
    h = shapes.half.reshape(S * k, 3).take(f, axis=0)
    a = np.abs(local)
    hit = (a[:, 0] <= h[:, 0]) & (a[:, 1] <= h[:, 1]) & (a[:, 2] <= h[:, 2])
    hit &= ~shapes.cylinder[pk] | (local[:, 0] ** 2 + local[:, 1] ** 2 <= h[:, 0] ** 2)
    inside[pc[hit]] = True
    ch = shapes.carried[pk] & hit
    if ch.any():
        carried[pc[ch]] = True
    return inside, carried


def _union_bounds(shapes: BodyShapes) -> _ShapeBounds:
    """Per-shape bounds (S, k, 3), per cull group and their per-scan union (S, 3) over present shapes."""
    lo, hi = shapes.aabb()
    absent = shapes.half[..., 0] < 0
    if absent.any():  # an absent shape (an empty carried slot) bounds nothing: an empty box
        lo[absent] = np.inf
        hi[absent] = -np.inf
    start, size = _cull_groups(shapes.carried)
    t = (2, 1, 0)
    glo = np.ascontiguousarray(np.minimum.reduceat(lo, start, axis=1).transpose(t))  # (3, G, S)
    ghi = np.ascontiguousarray(np.maximum.reduceat(hi, start, axis=1).transpose(t))
    S, k = lo.shape[:2]
    lo_t = np.ascontiguousarray(lo.transpose(t[0], 0, 1)).reshape(3, S * k)
    hi_t = np.ascontiguousarray(hi.transpose(t[0], 0, 1)).reshape(3, S * k)
    return _ShapeBounds(lo_t, hi_t, glo, ghi, start, size, glo.min(axis=1).T, ghi.max(axis=1).T)


def inside_shapes(points: np.ndarray, scan_index: np.ndarray, shapes: BodyShapes) -> tuple[np.ndarray, np.ndarray]:
    """Which points lie inside a shape of their own scan's posture, and which in a carried object.

    Stages keep it cheap: the union of the scan's shapes' bounds culls most returns (they are
    far from the robot); the survivors are tested against the bounds of groups of neighbouring
    shapes, then against the shapes of the groups they are in; only the pairs that pass are
    transformed into the shape's frame for the exact box/cylinder test.

    Args:
        points: (n, 3) in the shapes' frame.
        scan_index: (n,) which scan (first axis of ``shapes``) each point belongs to.
        shapes: the per-scan shapes.

    Returns:
        ``(inside, in_carried)``: (n,) bool masks (``in_carried`` is a subset of ``inside``).
    """
    n = len(points)
    inside = np.zeros(n, dtype=bool)
    in_carried = np.zeros(n, dtype=bool)
    if n == 0 or shapes.half.shape[1] == 0:
        return inside, in_carried
    bounds = _union_bounds(shapes)
    a, b = bounds.ulo[scan_index], bounds.uhi[scan_index]
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    cand = np.flatnonzero((x >= a[:, 0]) & (x <= b[:, 0]) & (y >= a[:, 1]) & (y <= b[:, 1])
                          & (z >= a[:, 2]) & (z <= b[:, 2]))
    ins, car = _inside_pairs(points[cand], scan_index[cand], shapes, bounds)
    inside[cand] = ins
    in_carried[cand] = car
    return inside, in_carried


class RobotKinematics:
    """Forward kinematics of the robot in ``base_link`` from its Pinocchio model.

    Single queries (:meth:`frame_in_base`, :func:`lidar_pose`) run Pinocchio's FK. The map's hot
    path needs the kinematics of every scan of a revolution (40 postures of 34 joints and 38 link
    shapes): there :meth:`joint_poses` evaluates the same Pinocchio model (joint placements, axes,
    tree) for all postures at once with batched numpy, level by level down the tree - reading 34
    placements back from Pinocchio costs ~90 us per posture in Python, the batch ~20 us per posture.
    A test checks the two against each other and against the simulator.

    Args:
        urdf_path: the robot description.
        joint_names: order of the joint vectors passed in (default ``JOINT_NAMES``).
        links: link shapes (default ``description.LINKS``).
    """

    def __init__(self, urdf_path=URDF_PATH, joint_names: Sequence[str] = JOINT_NAMES,
                 links: Sequence[LinkSpec] = LINKS):
        import pinocchio as pin

        self._pin = pin
        model = self.model = pin.buildModelFromUrdf(str(urdf_path), pin.JointModelFreeFlyer())
        self.data = model.createData()
        self.joint_names = tuple(joint_names)
        self._qidx = np.array([model.joints[model.getJointId(n)].idx_q for n in self.joint_names])
        self._q = pin.neutral(model)
        # Batched FK tables, indexed by Pinocchio joint id (0 universe, 1 the free-flyer = base).
        J = model.njoints
        col = {model.joints[model.getJointId(n)].idx_q: i for i, n in enumerate(self.joint_names)}
        self._col = np.zeros(J, dtype=int)
        P = np.tile(np.eye(4), (J, 1, 1))
        A = np.zeros((J, 3, 3))
        B = np.zeros((J, 3, 3))
        depth = np.zeros(J, dtype=int)
        for j in range(2, J):
            jm = model.joints[j]
            axis = _UNIT.get(jm.shortname())
            if axis is None:
                raise ValueError(f"joint {model.names[j]} is {jm.shortname()}: the map's FK takes RX/RY/RZ only")
            if jm.idx_q not in col:
                raise ValueError(f"joint {model.names[j]} is not in joint_names")
            self._col[j] = col[jm.idx_q]
            P[j] = model.jointPlacements[j].homogeneous
            K = _skew(np.array(axis))
            A[j] = P[j, :3, :3] @ K
            B[j] = P[j, :3, :3] @ K @ K
            depth[j] = depth[model.parents[j]] + 1
        self._P, self._A, self._B = P, A, B
        self._parents = np.array(model.parents, dtype=int)
        self._levels = [np.flatnonzero(depth == d) for d in range(1, depth.max() + 1)]
        # Level order of the movable joints for joint_poses: position in it of each joint id.
        order = np.concatenate(self._levels) if self._levels else np.zeros(0, int)
        self._lv_index = np.arange(J)
        self._lv_index[order] = np.arange(2, J)
        self._lv_col = self._col[order]
        self._lv_P = P[order]
        self._lv_A9 = np.ascontiguousarray(A[order].reshape(-1, 9).T)  # (9, J-2)
        self._lv_B9 = np.ascontiguousarray(B[order].reshape(-1, 9).T)
        self._lv_P9 = np.ascontiguousarray(P[order][:, :3, :3].reshape(-1, 9).T)
        ends = np.cumsum([2] + [len(lv) for lv in self._levels])
        self._lv_slices = [(int(ends[i]), int(ends[i + 1]), _parent_rows(self._lv_index[self._parents[lv]]))
                           for i, lv in enumerate(self._levels)]
        # Link shapes: constant transforms from their parent joint's frame.
        rows, parents = [], []
        for link in links:
            fid = model.getFrameId(link.name)
            if fid >= len(model.frames):
                raise ValueError(f"link {link.name!r} is not a frame of {urdf_path}")
            fr = model.frames[fid]
            T_ls = np.eye(4)
            T_ls[:3, 3] = link.xyz
            if link.shape == "box":
                T_ls[:3, :3] = rpy_to_matrix(*link.rpy)
                half, cyl = np.asarray(link.size, dtype=float) / 2, False
            else:
                r, length, axis = link.size
                T_ls[:3, :3] = _AXIS_TO_Z[axis]
                half, cyl = np.array([r, r, length / 2]), True
            rows.append((fr.placement.homogeneous @ T_ls, half, cyl))
            parents.append(int(fr.parentJoint))
        self._shape_joint = np.array(parents, dtype=int)
        self._shape_T = np.stack([r[0] for r in rows])
        self._shape_half = np.stack([r[1] for r in rows])
        self._shape_cyl = np.array([r[2] for r in rows], dtype=bool)
        # Cylinder and carried flags of shapes_from's shapes (the links, then the carried slot): constant.
        self._shape_flags = (np.append(self._shape_cyl, False), np.append(np.zeros(len(rows), bool), True))
        for a in self._shape_flags:
            a.setflags(write=False)
        self._frames: dict[str, tuple[int, int, np.ndarray]] = {}

    def _frame(self, name: str) -> tuple[int, int, np.ndarray]:
        hit = self._frames.get(name)
        if hit is None:
            fid = self.model.getFrameId(name)
            if fid >= len(self.model.frames):
                raise KeyError(f"unknown robot frame {name!r}")
            fr = self.model.frames[fid]
            hit = (fid, int(fr.parentJoint), fr.placement.homogeneous)
            self._frames[name] = hit
        return hit

    def frame_in_base(self, name: str, q_joints: np.ndarray) -> np.ndarray:
        """(4, 4) pose of a URDF frame in ``base_link`` at ``q_joints`` (Pinocchio FK)."""
        pin = self._pin
        fid, _, _ = self._frame(name)
        self._q[self._qidx] = q_joints
        pin.forwardKinematics(self.model, self.data, self._q)
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous

    def joint_poses(self, q_batch: np.ndarray, T_base: np.ndarray | None = None) -> np.ndarray:
        """(S, J, 4, 4) base <- joint for S postures (S, n) in ``joint_names`` order (batched).

        With ``T_base`` ((S, 4, 4) poses of ``base_link`` in some frame) the poses come in that
        frame instead (frame <- joint): the root carries it down the tree, which saves a separate
        (S, J) product.
        """
        q_batch = np.atleast_2d(np.asarray(q_batch, dtype=float))
        S, J = q_batch.shape[0], len(self._P)
        # Worked in level order (the joints of each tree level contiguous, after the universe and
        # the root), so each level is one product into a slice; reordered by joint id at the end.
        q = q_batch[:, self._lv_col]  # (S, J-2)
        s, c = np.sin(q), 1.0 - np.cos(q)
        local = np.empty((S, J - 2, 4, 4))
        local[:] = self._lv_P
        # Rodrigues about the joint's unit axis, premultiplied by the joint placement's rotation,
        # computed entry-major ((9, S, J-2): loops along the joints, not 3-element rows).
        rot = s * self._lv_A9[:, None] + c * self._lv_B9[:, None]
        rot += self._lv_P9[:, None]  # placement + Rodrigues terms, added entry-major before one copy out
        local[:, :, :3, :3] = rot.transpose(1, 2, 0).reshape(S, J - 2, 3, 3)
        T = np.empty((S, J, 4, 4))
        T[:, :2] = _EYE4
        if T_base is not None:
            T[:, :2] = np.asarray(T_base, dtype=float)[:, None]
        for a, b, parents in self._lv_slices:  # children after parents; the root is base_link (or T_base)
            if isinstance(parents, int):  # one parent shared by the level: matmul broadcasts it
                top = T[:, parents:parents + 1]
            else:  # a slice (consecutive parents: a view) or the rows to gather
                top = T[:, parents]
            np.matmul(top, local[:, a - 2:b - 2], out=T[:, a:b])
        return T[:, self._lv_index]

    def frames_from(self, joint_T: np.ndarray, name: str) -> np.ndarray:
        """(S, 4, 4) pose of a frame from joint poses (in whatever frame ``joint_T`` is)."""
        _, j, M = self._frame(name)
        return np.matmul(joint_T[:, j], M)

    def shapes_from(self, joint_T: np.ndarray, margin: float,
                    carried: Sequence[CarriedObject | None] | None = None) -> BodyShapes:
        """Every link's shape for each posture, plus one carried-object slot, in the frame of
        ``joint_T`` (``base_link`` from :meth:`joint_poses`, or any frame they were moved to).

        Args:
            joint_T: (S, J, 4, 4) joint poses (:meth:`joint_poses`, possibly premultiplied).
            margin: inflation [m].
            carried: per posture, the carried object or None (None: nothing carried anywhere).
        """
        S, L = joint_T.shape[0], len(self._shape_joint)
        # One (3S, 4) x (4, 4) product per shape (its constant offset from its joint) instead of
        # S*L 4 x 4 ones: the top three rows of joint pose x offset, per shape and scan.
        a = np.ascontiguousarray(joint_T[:, self._shape_joint, :3].transpose(1, 0, 2, 3)).reshape(L, 3 * S, 4)
        T = np.matmul(a, self._shape_T).reshape(L, S, 3, 4).transpose(1, 0, 2, 3)  # (S, L, 3, 4)
        centres = np.empty((S, L + 1, 3))
        rot = np.empty((S, L + 1, 3, 3))
        half = np.empty((S, L + 1, 3))
        centres[:, :L], rot[:, :L] = T[..., 3], T[..., :3]
        half[:, :L] = self._shape_half + margin
        centres[:, L], rot[:, L], half[:, L] = 0.0, _EYE3, -1.0  # the empty carried slot
        for i, obj in enumerate(carried or ()):
            if obj is None:
                continue
            Tc = self.frames_from(joint_T[i:i + 1], obj.frame)[0] @ np.asarray(obj.T_frame_object, float)
            centres[i, L], rot[i, L], half[i, L] = Tc[:3, 3], Tc[:3, :3], np.asarray(obj.size) / 2 + margin
        return BodyShapes(centres, rot, half, self._shape_flags[0], self._shape_flags[1])


def _parent_rows(parents: np.ndarray) -> int | slice | np.ndarray:
    """How a tree level reads its parents' poses in :meth:`RobotKinematics.joint_poses`: the row
    shared by all, a slice of consecutive rows, else the index array (the products see the same
    4 x 4 operands either way; views save the gathered copies)."""
    parents = np.asarray(parents, dtype=np.int64)
    if parents.size > 1 and np.all(parents == parents[0]):
        return int(parents[0])
    if parents.size and np.array_equal(parents, np.arange(parents[0], parents[0] + parents.size)):
        return slice(int(parents[0]), int(parents[0]) + parents.size)
    return parents


def lidar_pose(q_joints: np.ndarray, T_odom_base: np.ndarray, model: RobotKinematics) -> np.ndarray:
    """Pose of the ``head_lidar`` hub in the odometry frame (the spin is the scan's, not in here).

    Args:
        q_joints: joint angles in ``model.joint_names`` order [rad].
        T_odom_base: (4, 4) base_link pose in the odometry-origin frame.
        model: the robot's kinematics.
    """
    return np.asarray(T_odom_base, dtype=float) @ model.frame_in_base("head_lidar", q_joints)


def place_scans(ranges: np.ndarray, angles: np.ndarray, spins: np.ndarray, range_limits: tuple[float, float],
                T_odom_lidar: np.ndarray, shapes: BodyShapes | None = None, along_beam: float = 0.03,
                z_max: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Many scans' valid returns in the odometry frame, the robot and carried object removed.

    Vectorised over the scans of a revolution on the dense (scans x beams) layout: beam directions
    from one batched (n, 2) x (2, 3) product per scan (the spin folded into the lidar's rotation, as
    in :func:`scan_points`), returns as range x direction + origin, the self test only for returns
    inside the bounds of their own scan's robot posture, one compaction at the end.

    Self returns: a return counts as the robot's if it, or the point ``along_beam`` farther along
    its beam, lies in an inflated shape of *its scan's* posture. Range noise moves a return along
    its beam, and one that came back short sits in front of the surface it hit, outside the
    inflated shape: with 1 cm noise a 3 cm margin alone lets ~0.1 % of self-returns through
    (phantom obstacles at the robot's chest, left behind when it walks on); testing the far end as
    well makes the tolerance 6 cm along the beam and 3 cm across it.

    Args:
        ranges: (S, n) ranges [m], NaN for no return.
        angles: (n,) beam angles in the laser plane [rad] (shared by the scans).
        spins: (S,) spin angle of each scan [rad].
        range_limits: (min, max) valid range [m].
        T_odom_lidar: (S, 4, 4) pose of the lidar hub (without spin) at each scan's stamp.
        shapes: per-scan robot shapes in the odometry frame (:meth:`RobotKinematics.shapes_from`
            on odometry-frame joint poses), or None for no self filtering.
        along_beam: see above [m].
        z_max: optional (S,) height above which a scan's returns are dropped (``above_map``).

    Returns:
        ``(points, scan_index, dropped)``: (m, 3) points (column-major: the transpose of a
        (3, m) array), the scan each came from, and drop counts
        by reason (``no_return``, ``inf``, ``below_min``, ``above_max``, ``self``,
        ``carried_object``, ``above_map``).
    """
    r = np.asarray(ranges, dtype=float)
    S, n = r.shape
    rmin, rmax = range_limits
    with np.errstate(invalid="ignore"):
        ok = (r >= rmin) & (r <= rmax)  # NaN compares False
        bad = r[~ok]
        n_nan = int(np.count_nonzero(np.isnan(bad)))
        n_low = int(np.count_nonzero(bad < rmin))
        n_high = int(np.count_nonzero(bad > rmax))
        n_ninf = int(np.count_nonzero(bad == -np.inf))
        n_pinf = int(np.count_nonzero(bad == np.inf))
    dropped = {"no_return": n_nan, "inf": n_ninf + n_pinf, "below_min": n_low - n_ninf,
               "above_max": n_high - n_pinf, "self": 0, "carried_object": 0, "above_map": 0}
    cs = _beam_trig(np.asarray(angles, dtype=float))
    c, s = np.cos(spins), np.sin(spins)
    R = T_odom_lidar[:, :3, :3]
    M = np.empty((S, 2, 3))
    M[:, 0] = R[:, :, 0]
    M[:, 1] = R[:, :, 1] * c[:, None] + R[:, :, 2] * s[:, None]  # the laser plane's axes per scan
    # Coordinate-major float32 planes (S, n): contiguous for the comparisons below, half the
    # memory traffic of float64; float32 resolves 1 um at 10 m.
    rz = np.where(ok, r, 0.0).astype(np.float32)
    cs32 = _beam_trig32(cs)
    u = rz * cs32[0]
    v = rz * cs32[1]
    Mf = M.astype(np.float32)
    t = T_odom_lidar[:, :3, 3].astype(np.float32)
    X, Y, Z = np.empty((3, S, n), np.float32)
    vb = np.empty((S, n), np.float32)
    for i, a in enumerate((X, Y, Z)):  # u * M0i + v * M1i + ti, in place
        np.multiply(u, Mf[:, 0, i, None], out=a)
        np.multiply(v, Mf[:, 1, i, None], out=vb)
        a += vb
        a += t[:, i, None]
    if z_max is not None:
        high = ok & (Z > np.asarray(z_max, dtype=np.float32)[:, None])
        n_high_map = int(np.count_nonzero(high))
        if n_high_map:
            dropped["above_map"] = n_high_map
            ok = ok & ~high
    keep = ok
    if shapes is not None and shapes.half.shape[1]:
        bounds = _union_bounds(shapes)
        blo, bhi = bounds.ulo - along_beam, bounds.uhi + along_beam
        # A return farther from its lidar than the farthest corner of its scan's robot box is
        # outside the box: a range test on the (S, n) ranges culls what six coordinate
        # comparisons did, and those run on the few returns left. The margin covers the float32
        # coordinates' rounding (~1e-7 of their magnitude), so the candidates are the same.
        origin = T_odom_lidar[:, :3, 3]
        far = np.maximum(np.abs(blo - origin), np.abs(bhi - origin))  # the farthest corner, per axis
        reach = np.sqrt(np.einsum("si,si->s", far, far))
        reach += 1e-3 + 1e-6 * (np.abs(origin).max(axis=1) + reach)
        with np.errstate(invalid="ignore"):
            near = r <= reach[:, None]
        near &= ok
        near = near.reshape(-1).nonzero()[0]
        ulo, uhi = blo.T.astype(np.float32), bhi.T.astype(np.float32)  # (3, S)
        sn = near // n
        pn = np.empty((3, near.size), np.float32)
        for i, a in enumerate((X, Y, Z)):
            a.take(near, out=pn[i], mode="clip")  # valid indices; "clip" writes out unbuffered
        inb = _in_boxes(pn, ulo.take(sn, axis=1), uhi.take(sn, axis=1))  # each return vs its scan's box
        sel = inb.nonzero()[0]
        cand = near.take(sel)
        if cand.size:
            sc = cand // n
            p = pn.take(sel, axis=1).T.astype(float)
            if along_beam > 0:
                d = np.einsum("ci,cij->cj", cs[cand % n], M[sc])  # unit beam directions
                probe = p + d * along_beam
                ins, car = _inside_pairs(np.concatenate([p, probe]), np.concatenate([sc, sc]), shapes, bounds)
                m = cand.size
                ins, car = ins[:m] | ins[m:], car[:m] | car[m:]
            else:
                ins, car = _inside_pairs(p, sc, shapes, bounds)
            n_in = int(np.count_nonzero(ins))
            if n_in:
                n_car = int(np.count_nonzero(car))
                dropped["self"], dropped["carried_object"] = n_in - n_car, n_car
                keep = ok.copy()
                keep.reshape(-1)[cand[ins]] = False
    per_scan = np.count_nonzero(keep, axis=1)
    pts = np.empty((3, int(per_scan.sum())))
    for i, a in enumerate((X, Y, Z)):
        pts[i] = a[keep]  # row-major compaction: scan by scan, beams in order
    # (m, 3) as a view of (3, m): the compaction writes rows, and the voxel and heightmap
    # insertions read whole coordinates contiguously.
    return pts.T, np.repeat(np.arange(S), per_scan), dropped


def place_scan(scan: LidarScan, q_joints: np.ndarray, T_odom_base: np.ndarray, model: RobotKinematics,
               margin: float = 0.03, carried: CarriedObject | None = None, along_beam: float = 0.03,
               above_base: float | None = None) -> tuple[np.ndarray, dict[str, int]]:
    """One scan through :func:`place_scans` (its own posture, pose and carried object).

    Returns:
        ``(points, dropped)`` as :func:`scan_points`, with ``self`` and ``carried_object`` counts.
    """
    pts, _, dropped = place_batch([scan], np.asarray(q_joints, float)[None], np.asarray(T_odom_base, float)[None],
                                  model, margin, [carried], along_beam, above_base)
    return pts, dropped


def place_batch(scans: Sequence[LidarScan], q_batch: np.ndarray, T_odom_base: np.ndarray, model: RobotKinematics,
                margin: float = 0.03, carried: Sequence[CarriedObject | None] | None = None,
                along_beam: float = 0.03, above_base: float | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Place a batch of scans: batched FK, per-scan lidar poses and shapes, :func:`place_scans`.

    Args:
        scans: S scans sharing one beam table and range limits.
        q_batch: (S, n_joints) joint angles at each scan.
        T_odom_base: (S, 4, 4) base pose at each scan's stamp.
        model: the robot's kinematics.
        margin: self-filter inflation [m].
        carried: per scan, the carried object or None.
        along_beam: see :func:`place_scans`.
        above_base: drop returns higher than this above each scan's base (``MapParams.map_above_base``).
    """
    T_ob = np.asarray(T_odom_base, dtype=float)
    jT = model.joint_poses(q_batch, T_ob)  # odom <- joint, every scan's posture
    T_ol = model.frames_from(jT, "head_lidar")
    shapes = model.shapes_from(jT, margin, carried)  # in the odometry frame, like the returns
    ranges = np.empty((len(scans), len(scans[0].ranges)))
    for i, sc in enumerate(scans):  # one row each: cheaper than stacking converted copies
        ranges[i] = sc.ranges
    spins = np.array([s.spin_angle for s in scans], dtype=float)
    s0 = scans[0]
    z_max = None if above_base is None else T_ob[:, 2, 3] + above_base
    return place_scans(ranges, s0.angles, spins, (s0.range_min, s0.range_max), T_ol, shapes, along_beam, z_max)


# ------------------------------------------------------------------------------------------------
# Voxel keys and a vectorised hash
# ------------------------------------------------------------------------------------------------

KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)
KEY_LIMIT = 1 << KEY_BITS
_KEY_MASK = KEY_LIMIT - 1
_EMPTY = np.int64(-1)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_SCALAR_PROBES = 24  # probe runs left for fewer keys than this finish in a Python loop


def voxel_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(n, 3) int64 voxel indices ``floor(p / voxel_size)``."""
    return np.floor(points * (1.0 / voxel_size)).astype(np.int64)


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """Pack (n, 3) voxel indices within +-2^20 into one non-negative int64 key each."""
    u = ijk + KEY_OFFSET
    return (u[:, 0] << (2 * KEY_BITS)) | (u[:, 1] << KEY_BITS) | u[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_keys`."""
    keys = np.asarray(keys, dtype=np.int64)
    return np.stack([(keys >> (2 * KEY_BITS)) & _KEY_MASK, (keys >> KEY_BITS) & _KEY_MASK,
                     keys & _KEY_MASK], axis=1) - KEY_OFFSET


def group_ids(ids: np.ndarray, scratch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct values of ``ids`` and each element's group, in O(n) without sorting.

    ``scratch`` is an int array indexable by every id (its contents are clobbered). The last
    writer of ``scratch[id] = position`` wins, which elects one representative per distinct id.

    Returns:
        ``(unique, group)``: distinct ids (in no particular order) and, per element, the index of
        its id in ``unique``.
    """
    pos = np.arange(ids.size, dtype=scratch.dtype)
    scratch[ids] = pos
    rep = scratch[ids] == pos
    unique = np.compress(rep, ids)  # compress: ~2x faster than boolean indexing on scattered masks
    scratch[unique] = np.arange(unique.size, dtype=scratch.dtype)
    return unique, scratch[ids]


class VoxelIndex:
    """Open-addressing hash (linear probing) from int64 keys to dense slots, vectorised over keys.

    The table holds int32 slots (-1: empty); the key of each slot is kept in ``keys`` (by slot,
    append-only), which is also the voxel map's key array. A probe reads the table cell and the
    key of the slot it names. Each round handles every unresolved key at once: lookups run for the
    whole batch first (each key stops at itself or at the first empty cell of its probe sequence),
    then all absent keys claim their cells in one pass: copies of one key reach the same cell and
    share the new slot, distinct keys that reached the same cell lose to the last writer and probe
    on (rare). Deletion is not supported (eviction rebuilds the index).

    Load is kept at most 1/4. Measured on revolutions of a walking robot (44k returns, 1.1 M voxels
    in the map): a (key, slot) row table costs 3.8 ms per revolution and 134 MB, this one 4.3 ms and
    50 MB (key array included); at load 1/2 it drops to 34 MB but costs 6.2 ms (linear probing's
    clusters lengthen quickly).

    Args:
        capacity: initial table size hint.
        max_load: table fill above which it doubles (and rehashes).
    """

    def __init__(self, capacity: int = 1 << 16, max_load: float = 0.25):
        self.max_load = float(max_load)
        self.keys = np.zeros(1 << 14, np.int64)  # key of each slot
        self.size = 0
        self._alloc(max(10, int(math.ceil(math.log2(max(capacity, 2))))))

    def _alloc(self, bits: int) -> None:
        self.bits = bits
        self.mask = (1 << bits) - 1
        self.table = np.full(1 << bits, -1, dtype=np.int32)
        self._shift = np.uint64(64 - bits)

    @property
    def nbytes(self) -> int:
        return self.table.nbytes + self.keys.nbytes

    def _hash(self, keys: np.ndarray) -> np.ndarray:
        # Fibonacci hashing: the high bits of key * 2^64/phi spread neighbouring voxels apart.
        h = keys.view(np.uint64) * _GOLDEN
        h >>= self._shift
        return h.view(np.int64)  # < 2^bits: the same value as int64

    def _grow_keys(self, n: int) -> None:
        if n > self.keys.size:
            cap = self.keys.size
            while cap < n:
                cap *= 2
            k = np.zeros(cap, np.int64)
            k[: self.size] = self.keys[: self.size]
            self.keys = k  # a snapshot keeps the old array: its first `size` entries never change

    def reserve(self, n: int) -> None:
        """Grow (rehash) so that ``n`` keys keep the load at most ``max_load``."""
        if n <= self.max_load * self.table.size:
            return
        bits = self.bits
        while n > self.max_load * (1 << bits):
            bits += 1
        self._alloc(bits)
        slots = np.arange(self.size, dtype=np.int64)
        pos = self._hash(self.keys[: self.size])
        tab, mask = self.table, self.mask
        while slots.size:  # unique keys: each takes the first free cell it reaches
            free = tab.take(pos) < 0
            fi = free.nonzero()[0]
            tab[pos[fi]] = slots[fi]
            won = np.zeros(slots.size, bool)
            won[fi] = tab[pos[fi]] == slots[fi]
            slots, pos = slots[~won], (pos[~won] + 1) & mask

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Slots of ``keys`` (-1 where absent)."""
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        out = np.full(keys.size, -1, dtype=np.int64)
        self._to_key_or_empty(keys, self._hash(keys), out, np.arange(keys.size))
        return out

    def lookup_or_insert(self, keys: np.ndarray, next_slot: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Slots of ``keys`` (duplicates allowed), inserting absent ones with consecutive new slots.

        Args:
            keys: int64 keys (>= 0).
            next_slot: must equal ``size`` (kept for the caller's clarity).

        Returns:
            ``(slots, new_keys)``: int64 slot per key, and the inserted keys in slot order (their
            slots are ``size, size + 1, ...`` as it was on entry).
        """
        if next_slot is not None and next_slot != self.size:
            raise ValueError("new slots continue from the index's size")
        keys = np.ascontiguousarray(keys, dtype=np.int64)
        self.reserve(self.size + keys.size)
        tab, mask = self.table, self.mask
        pos = self._hash(keys)
        # First round on the whole batch in as few passes as possible: most keys are usually in
        # the table at their home cell (re-observed voxels).
        slots = tab.take(pos).astype(np.int64)
        # An empty cell (-1) reads the last key: a valid index, and masked out below.
        hit = self.keys.take(slots) == keys
        empty = slots < 0
        miss = (~(hit | empty)).nonzero()[0]
        # Keys whose home cell is empty are absent after one probe; the others probe on from the
        # next cell. Reported in probe-count order, the home-empty ones first, as rounds would.
        ai, ap = self._to_key_or_empty(keys, (pos[miss] + 1) & mask, slots, miss)
        home = empty.nonzero()[0]
        if home.size:
            ai, ap = np.concatenate([home, ai]), np.concatenate([pos[home], ap])
        new_parts: list[np.ndarray] = []
        nxt = self.size
        while ai.size:
            ak = keys[ai]
            rank = np.arange(ai.size, dtype=np.int32)
            tab[ap] = -2 - rank  # provisional claims: the last write per cell wins
            win = -2 - tab.take(ap)
            same = ak == ak[win]  # copies of the winner's key share its cell
            rep = same & (win == rank)
            nnew = int(np.count_nonzero(rep))
            self._grow_keys(nxt + nnew)
            nk = ak[rep]
            self.keys[nxt:nxt + nnew] = nk
            tab[ap[rep]] = np.arange(nxt, nxt + nnew, dtype=np.int32)
            new_parts.append(nk)
            nxt += nnew
            self.size = nxt
            sw = same.nonzero()[0]
            slots[ai[sw]] = tab.take(ap[sw])
            lost = ~same
            if not lost.any():
                break
            ai, ap = self._to_key_or_empty(keys, (ap[lost] + 1) & mask, slots, ai[lost])
        new_keys = np.concatenate(new_parts) if new_parts else np.zeros(0, dtype=np.int64)
        return slots, new_keys

    def _to_key_or_empty(self, keys: np.ndarray, pos: np.ndarray, slots: np.ndarray, idx: np.ndarray):
        """Probe ``keys[idx]`` from ``pos`` until each finds itself (slot written) or an empty cell.

        Returns:
            ``(absent_idx, absent_pos)``: the keys not in the table and the empty cell each reached.
        """
        tab, mask = self.table, self.mask
        pk = keys[idx]
        out_i, out_p = [], []
        while idx.size > _SCALAR_PROBES:
            s = tab.take(pos)
            emp = s < 0
            hit = self.keys.take(s) == pk  # an empty cell reads the last key: masked below
            hit &= ~emp
            h = hit.nonzero()[0]
            if h.size:
                slots[idx.take(h)] = s.take(h)
            e = emp.nonzero()[0]
            if e.size:
                out_i.append(idx.take(e))
                out_p.append(pos.take(e))
            go = (~(hit | emp)).nonzero()[0]  # indices, not boolean masks: ~2x faster gathers
            idx, pk, pos = idx.take(go), pk.take(go), pos.take(go)
            pos += 1
            pos &= mask
        if idx.size:
            # The last few keys of long probe runs one by one: each vectorised round costs a dozen
            # numpy calls, more than a handful of scalar probes. Absent keys are reported in the
            # order the rounds would report them (by probe count, then position), so new slots
            # are numbered exactly as before.
            keys_of = self.keys
            ends = []
            for j, (i, p, key) in enumerate(zip(idx.tolist(), pos.tolist(), pk.tolist())):
                r = 0
                while True:
                    s_ = int(tab[p])
                    if s_ < 0:
                        ends.append((r, j, i, p))
                        break
                    if int(keys_of[s_]) == key:
                        slots[i] = s_
                        break
                    p = (p + 1) & mask
                    r += 1
            if ends:
                ends.sort()
                out_i.append(np.array([e[2] for e in ends], dtype=np.int64))
                out_p.append(np.array([e[3] for e in ends], dtype=np.int64))
        if not out_i:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(out_i), np.concatenate(out_p)


# ------------------------------------------------------------------------------------------------
# The voxel cloud
# ------------------------------------------------------------------------------------------------

OFFSET_STEPS = 127  # centroid offsets are int8: +-127 steps span +-half a voxel (0.1 mm at 2.5 cm)


def _unpack_state(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (n, 3) int8, counts (n,) uint8) views of packed per-voxel state."""
    b = np.ascontiguousarray(state).view(np.uint8).reshape(-1, 4)
    return b[:, :3].view(np.int8), b[:, 3]


class VoxelCloud:
    """An immutable snapshot of the voxel cloud, safe to hold across ticks and threads.

    It holds read-only views of the builder's arrays as they were when it was taken: the keys are
    append-only (a slot's key never changes), and the builder copies the per-voxel state before it
    next changes it (copy-on-write). ``points()`` decodes the centroids once (voxel centre + int8
    offset) and caches them.
    """

    def __init__(self, voxel_size: float, keys: np.ndarray, state: np.ndarray, stamp: float,
                 seen: np.ndarray | None = None):
        self.voxel_size = float(voxel_size)
        self._keys, self._state = keys, state
        for a in (keys, state):
            a.setflags(write=False)
        self.n = int(keys.size)
        self.stamp = float(stamp)
        if seen is not None:
            seen = np.asarray(seen, dtype=np.float32)
            if seen.shape != (self.n,):
                raise ValueError(f"seen must have one stamp per voxel ({self.n}), got shape {seen.shape}")
            seen.setflags(write=False)
        self._seen = seen
        self._points: np.ndarray | None = None
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self.n

    def points(self) -> np.ndarray:
        """(n, 3) float32 voxel centroids, read-only."""
        with self._lock:
            if self._points is None:
                vs = self.voxel_size
                off, _ = _unpack_state(self._state)
                pts = (unpack_keys(self._keys) + 0.5) * vs + off * (0.5 * vs / OFFSET_STEPS)
                self._points = pts.astype(np.float32)
                self._points.setflags(write=False)
            return self._points

    def points_seen_since(self, t: float) -> np.ndarray:
        """(k, 3) centroids of the voxels observed at or after time ``t`` [s].

        What the current pose estimate placed, without what older, differently-wrong estimates
        placed elsewhere: a localization correction that jumps (a SLAM match through a door)
        leaves a second copy of a wall behind in the accumulated cloud that a recogniser would fit
        to. All points when the snapshot has no observation stamps (one loaded from before them).
        """
        pts = self.points()
        if self._seen is None:
            return pts
        return pts[self._seen >= np.float32(t)]

    def counts(self) -> np.ndarray:
        """(n,) points averaged into each centroid (saturates at ``MapParams.max_count``), read-only."""
        return _unpack_state(self._state)[1]

    def keys(self) -> np.ndarray:
        """(n,) packed voxel keys (:func:`unpack_keys` gives the indices), read-only."""
        return self._keys

    def state(self) -> np.ndarray:
        """(n,) uint32 packed state: int8 centroid offsets (half-voxel / 127 steps) and uint8 count."""
        return self._state

    def nbytes(self) -> int:
        return self._keys.nbytes + self._state.nbytes

    def __getstate__(self) -> dict:
        return {"voxel_size": self.voxel_size, "stamp": self.stamp, "keys": np.array(self._keys),
                "state": np.array(self._state), "seen": None if self._seen is None else np.array(self._seen)}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["voxel_size"], state["keys"], state["state"], state["stamp"], state.get("seen"))


class VoxelMap:
    """The incremental voxel cloud (builder side, mutable).

    Per voxel: its packed key (int64, append-only) and 4 bytes of state: the centroid as an int8
    offset from the voxel centre per axis (a centroid of points inside a voxel lies inside it, so
    255 steps of 0.1 mm lose nothing against 1 cm laser noise) and a saturating uint8 count,
    packed in one uint32 so a voxel's state is one gather and one scatter; privately, the stamp
    it was last seen at. A :class:`VoxelIndex` maps keys to slots.

    Why this layout: a lidar revolution in a room re-observes voxels all over the map, so a
    copy-on-write scheme by blocks ends up copying most blocks anyway; with 4 bytes of mutable
    state per voxel (and 4 of last-seen stamp) the whole of it could be copied once per published
    snapshot (2.6 MB at 660k voxels), cheaper than per-block bookkeeping, and every update is one
    flat vectorised gather/scatter. Usually not even that: once the snapshot before the newest is
    released, its arrays are reused and only the slots written since are copied into them
    (:meth:`_unshare`).

    Args:
        voxel_size: voxel edge [m].
        max_voxels: cap; exceeding it evicts the voxels farthest from the robot.
        evict_to: fraction of the cap kept by an eviction.
        max_count: centroid saturation count (<= 255; see :class:`MapParams`).
    """

    _spare: np.ndarray | None = None  # class defaults: maps pickled before the spares existed
    _spare_seen: np.ndarray | None = None

    def __init__(self, voxel_size: float = 0.025, max_voxels: int = 2_000_000, evict_to: float = 0.75,
                 max_count: int = 32):
        self.voxel_size = float(voxel_size)
        self.max_voxels = int(max_voxels)
        self.evict_to = float(evict_to)
        self.max_count = int(min(max(max_count, 1), 255))
        self.evictions = 0
        self.evicted = 0
        self._reset(1 << 14)

    def _reset(self, capacity: int) -> None:
        self.n = 0
        self.index = VoxelIndex(4 * capacity)  # owns the key of every slot (append-only)
        self._state = np.zeros(capacity, np.uint32)
        self._seen = np.zeros(capacity, np.float32)
        self._scratch = np.zeros(capacity, np.int32)
        self._shared = False
        self._drop_spare()

    def _drop_spare(self) -> None:
        # The state and last-seen arrays of the snapshot before the newest (see _unshare), and the
        # writes into the current ones since the two pairs last agreed: (slots, states, stamp).
        self._spare: np.ndarray | None = None
        self._spare_seen: np.ndarray | None = None
        self._dirty: list[tuple[np.ndarray, np.ndarray, float]] = []
        self._dirty_n = 0

    def _unshare(self) -> None:
        """Make the state and last-seen stamps writable without touching what a snapshot holds.

        Copy-on-write by ping-pong: the builder keeps the state and last-seen arrays of the
        snapshot before the newest one. Once no snapshot holds them any more (their reference
        counts say only this map does; the world keeps one ``map`` value), they are brought up to
        date by replaying the writes since (one revolution's voxels, ~20k) and become
        the current arrays again, instead of copying all of them (2 x 4 B x 1.6 M voxels per
        revolution). If a reader still holds them (a plane worker, a checkpoint being written, a
        test), both are copied whole.
        """
        spare, spare_seen = self._spare, self._spare_seen
        # Three references each when free: the attribute, the local and getrefcount's argument.
        if (spare is not None and spare_seen is not None and spare.size == self._state.size
                and sys.getrefcount(spare) <= 3 and sys.getrefcount(spare_seen) <= 3):
            del spare, spare_seen
            # Replay the writes in order (the last one of a slot wins, as it did in the current
            # arrays): scatters of the values kept, no gathers from the current arrays.
            for slots, states, stamp in self._dirty:
                self._spare[slots] = states
                self._spare_seen[slots] = stamp
            self._spare, self._state = self._state, self._spare
            self._spare_seen, self._seen = self._seen, self._spare_seen
        else:
            del spare, spare_seen
            self._spare, self._spare_seen = self._state, self._seen
            self._state, self._seen = self._state.copy(), self._seen.copy()
        self._dirty, self._dirty_n = [], 0
        self._shared = False

    def __len__(self) -> int:
        return self.n

    def nbytes(self) -> int:
        """Bytes held by the map (arrays at their capacity, the copy-on-write spares, hash)."""
        spares = sum(a.nbytes for a in (self._spare, self._spare_seen) if a is not None)
        return self._state.nbytes + self._seen.nbytes + self._scratch.nbytes + self.index.nbytes + spares

    def _grow(self, n: int) -> None:
        cap = self._state.size
        if n <= cap:
            return
        while cap < n:
            cap *= 2

        def grown(a: np.ndarray) -> np.ndarray:
            out = np.zeros(cap, a.dtype)
            out[: self.n] = a[: self.n]
            return out

        # New arrays: snapshots keep the old ones, so growing needs no copy-on-write flag.
        self._state, self._seen = grown(self._state), grown(self._seen)
        self._scratch = np.zeros(cap, np.int32)
        self._shared = False
        self._drop_spare()

    def insert(self, points: np.ndarray, stamp: float, robot_xy: np.ndarray | None = None) -> int:
        """Add (m, 3) points observed at ``stamp``; returns how many voxels were created.

        Cost is O(m) (plus a rare eviction or growth), independent of the map's size: keys are
        hashed, the batch is grouped by slot without sorting (:func:`group_ids`) and summed with
        ``bincount``. Points whose voxel index would overflow the key (beyond +-26 km) are ignored.
        """
        points = np.asarray(points, dtype=float)
        if points.size == 0:
            return 0
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (m, 3), got shape {points.shape}")
        # Coordinate-major (3, m) work arrays: every per-axis pass below reads contiguous memory.
        scaled = np.empty((3, len(points)))
        np.multiply(points.T, 1.0 / self.voxel_size, out=scaled)
        fl = np.floor(scaled)
        ijk = fl.astype(np.int64)
        # The range test on the floats (vectorised reductions, unlike int64 ones); written so a
        # NaN (whose min/max is NaN and compares False) takes the filtering branch too.
        if not (fl.min() >= -KEY_OFFSET and fl.max() < KEY_OFFSET):
            ok = np.all((ijk >= -KEY_OFFSET) & (ijk < KEY_OFFSET), axis=0)
            ijk, scaled, fl = ijk[:, ok], scaled[:, ok], fl[:, ok]
            if ijk.size == 0:
                return 0
        scaled -= fl  # position inside the voxel, [0, 1) per axis
        del fl
        ijk += KEY_OFFSET  # pack_keys on the (3, m) layout, in place
        ijk[0] <<= 2 * KEY_BITS
        ijk[1] <<= KEY_BITS
        keys = ijk[0] | ijk[1]
        keys |= ijk[2]
        del ijk
        n0 = self.n
        slots, new_keys = self.index.lookup_or_insert(keys, n0)  # new keys are stored by the index
        n_new = int(new_keys.size)
        if n_new:
            self._grow(n0 + n_new)
            self.n = n0 + n_new
        uniq, grp = group_ids(slots, self._scratch)
        grp = grp.astype(np.intp)  # once: bincount takes intp, and runs four times
        k = uniq.size
        off, n_old = _unpack_state(self._state.take(uniq))
        cnt = np.bincount(grp, minlength=k)
        mean = np.zeros((3, k))
        for i in range(3):  # the sums bincount(grp, scaled[i]) makes, in the same order, in ~half the time
            np.add.at(mean[i], grp, scaled[i])
        mean /= cnt.astype(float)  # once, not a cast per axis (the same division)
        n_old = n_old.astype(np.int64)
        # Saturated voxels get no weight (their centroid and count stay): cheaper than splitting
        # the batch into moving and saturated voxels. k_eff = clip(max_count - n_old, 0, cnt).
        k_eff = self.max_count - n_old
        np.maximum(k_eff, 0, out=k_eff)
        np.minimum(k_eff, cnt, out=k_eff)
        total = n_old + k_eff
        old = np.empty((3, k))
        for i in range(3):  # per axis: the int8 offsets are 4 bytes apart, a strided read each
            np.multiply(off[:, i], 0.5 / OFFSET_STEPS, out=old[i])
        old += 0.5  # [0, 1) units
        # Running mean, old + (new - old) * k_eff / total, back to int8 offset steps. The same
        # operations in the same order as a plain expression (maps are bit-identical), in place.
        mean -= old
        mean *= k_eff / total
        old -= 0.5
        mean += old
        mean *= 2.0 * OFFSET_STEPS
        np.rint(mean, out=mean)
        np.clip(mean, -OFFSET_STEPS, OFFSET_STEPS, out=mean)
        packed = np.empty((k, 4), np.uint8)
        offsets = packed[:, :3].view(np.int8)
        for i in range(3):  # integers in [-127, 127]; one strided write per axis (half the time of one 2-D one)
            np.copyto(offsets[:, i], mean[i], casting="unsafe")
        packed[:, 3] = total
        if self._shared:  # copy-on-write: a snapshot holds the current state and stamps
            self._unshare()
        states = packed.view(np.uint32).reshape(-1)
        self._state[uniq] = states
        self._seen[uniq] = stamp
        if self._spare is not None:  # remember what the spares lack (bounded: else forget them)
            self._dirty.append((uniq, states, stamp))
            self._dirty_n += uniq.size
            if self._dirty_n > self.n // 4:
                self._drop_spare()
        if self.n > self.max_voxels:
            self.evict(int(self.max_voxels * self.evict_to), robot_xy)
        return n_new

    def snapshot(self, stamp: float) -> VoxelCloud:
        """An immutable view of the cloud now (views: the next change writes elsewhere, see
        :meth:`_unshare`)."""
        self._shared = True
        n = self.n
        return VoxelCloud(self.voxel_size, self.index.keys[:n].view(), self._state[:n].view(), stamp,
                          self._seen[:n].view())

    def centroids(self, sl: slice = slice(None)) -> np.ndarray:
        """Decoded centroids of a slot range (float64)."""
        vs = self.voxel_size
        off, _ = _unpack_state(self._state[: self.n][sl])
        return (unpack_keys(self.index.keys[: self.n][sl]) + 0.5) * vs + off * (0.5 * vs / OFFSET_STEPS)

    def flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of (keys, packed state, last seen) of every voxel."""
        n = self.n
        return self.index.keys[:n].copy(), self._state[:n].copy(), self._seen[:n].copy()

    def evict(self, keep: int, robot_xy: np.ndarray | None) -> None:
        """Keep the ``keep`` voxels nearest the robot (horizontally; most recent if no position).

        Works on views and float32 scores so the transient memory stays a fraction of the map's.
        """
        n = self.n
        if keep >= n:
            return
        keys, state, seen = self.index.keys[:n], self._state[:n], self._seen[:n]
        if robot_xy is None:
            score = -seen
        else:
            vs = self.voxel_size
            x = (((keys >> (2 * KEY_BITS)) & _KEY_MASK) - KEY_OFFSET).astype(np.float32)
            x += np.float32(0.5 - robot_xy[0] / vs)
            y = (((keys >> KEY_BITS) & _KEY_MASK) - KEY_OFFSET).astype(np.float32)
            y += np.float32(0.5 - robot_xy[1] / vs)
            score = x * x
            score += y * y
            del x, y
        idx = np.argpartition(score, keep)[:keep] if keep > 0 else np.zeros(0, np.int64)
        del score
        idx.sort()
        self.evictions += 1
        self.evicted += n - idx.size
        self.load(keys[idx], state[idx], seen[idx])

    def load(self, keys: np.ndarray, state: np.ndarray, seen: np.ndarray | None = None) -> None:
        """Replace the contents (eviction, checkpoint restore). Existing snapshots are unaffected."""
        keys = np.asarray(keys, dtype=np.int64)
        n = keys.size
        cap = 1 << 14
        while cap < n:
            cap *= 2
        self._reset(cap)
        if n == 0:
            return
        slots, new_keys = self.index.lookup_or_insert(keys, 0)
        if new_keys.size != n:
            raise ValueError("voxel keys to load are not unique")
        src = np.empty(n, dtype=np.int64)
        src[slots] = np.arange(n)  # slot -> source row (the index stored the keys in slot order)
        self._state[:n] = np.asarray(state, dtype=np.uint32)[src]
        if seen is not None:
            self._seen[:n] = np.asarray(seen, dtype=np.float32)[src]
        self.n = n


# ------------------------------------------------------------------------------------------------
# Heightmap
# ------------------------------------------------------------------------------------------------


def fill_holes(height: np.ndarray, levels: int = 4) -> np.ndarray:
    """Fill NaN cells of a heightmap by pull-push (multi-scale normalised convolution).

    Pull: the observed heights and their mask are averaged down an image pyramid (2 x 2 area
    means, OpenCV), so level l holds the mean height of the observed cells of each 2^l x 2^l
    block. Push: from the coarsest level up, each cell keeps its own level's mean where that level
    has data and otherwise takes the (bilinearly upsampled) estimate from the level above. A hole
    thus gets the mean of the nearest observed cells at the finest scale that has any, and holes
    farther than about 2^levels cells from all data stay NaN (unknown, not invented). It is the
    thesis's image-smoothing fill of sparse cells (§4.6.1) at O(cells) cost: ~1.5 ms for 400 x 400
    cells against ~4.5 ms for box filters at four radii, and more accurate on the step scene.

    Args:
        height: (H, W) heights with NaN where unobserved.
        levels: pyramid levels (4: reach ~16 cells = 32 cm at 2 cm; the spinning laser's stripes
            on the floor are 15-30 cm apart for a standing robot).

    Returns:
        A new float32 array: observed cells unchanged, filled holes, NaN beyond reach.
    """
    import cv2

    h = np.asarray(height, dtype=np.float32)
    valid = np.isfinite(h)
    if valid.all() or not valid.any():
        return h.copy()
    w = valid.astype(np.float32)
    v = np.where(valid, h, np.float32(0.0))
    V, W = [v], [w]
    for _ in range(levels):
        size = ((V[-1].shape[1] + 1) // 2, (V[-1].shape[0] + 1) // 2)
        if min(size) < 1:
            break
        V.append(cv2.resize(V[-1], size, interpolation=cv2.INTER_AREA))
        W.append(cv2.resize(W[-1], size, interpolation=cv2.INTER_AREA))
    with np.errstate(invalid="ignore", divide="ignore"):
        est = np.where(W[-1] > 1e-6, V[-1] / W[-1], np.float32(np.nan)).astype(np.float32)
        for lv in range(len(V) - 2, -1, -1):
            up = cv2.resize(est, (V[lv].shape[1], V[lv].shape[0]), interpolation=cv2.INTER_LINEAR)
            est = np.where(W[lv] > 1e-6, V[lv] / W[lv], up).astype(np.float32)
    return np.where(valid, h, est)


@dataclass(frozen=True)
class HeightMap:
    """An immutable heightmap window (odometry frame). Cell [row, col] covers
    ``x in origin[0] + col·res + [0, res)``, ``y in origin[1] + row·res + [0, res)``.

    Attributes:
        observed: (H, W) float32 top-layer mean height of observed cells [m], NaN elsewhere.
        m2: (H, W) float32 sum of squared deviations of the top layer [m^2].
        count: (H, W) int32 points that fell in the cell (all layers).
        samples: (H, W) int32 points in the top layer.
        origin: (2,) xy of the corner of cell [0, 0] [m].
        resolution: cell edge [m].
        stamp: time of the newest data [s].
        fill_levels: pull-push levels of :attr:`height`.

    ``height`` (holes filled) and ``variance`` are computed on first use and cached, so publishing
    a heightmap every revolution costs four array views (:meth:`HeightGrid.snapshot`, copy-on-write);
    the fill is paid once per snapshot, by its first reader.
    """

    observed: np.ndarray
    m2: np.ndarray
    count: np.ndarray
    samples: np.ndarray
    origin: np.ndarray
    resolution: float
    stamp: float
    fill_levels: int = 4

    def __post_init__(self) -> None:
        for name in ("observed", "m2", "count", "samples", "origin"):
            getattr(self, name).setflags(write=False)

    @functools.cached_property
    def height(self) -> np.ndarray:
        """(H, W) float32 terrain height [m]: observed cells, holes filled (:func:`fill_holes`),
        NaN where unknown."""
        out = fill_holes(self.observed, self.fill_levels)
        out.setflags(write=False)
        return out

    @functools.cached_property
    def variance(self) -> np.ndarray:
        """(H, W) float32 variance of the top layer [m^2], NaN where unobserved."""
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(self.samples > 0, self.m2 / np.maximum(self.samples, 1), np.nan).astype(np.float32)
        out.setflags(write=False)
        return out

    @property
    def shape(self) -> tuple[int, int]:
        return self.observed.shape  # type: ignore[return-value]

    def cell(self, x: float, y: float) -> tuple[int, int] | None:
        """(row, col) of the cell containing (x, y), or None outside the window."""
        col = int(math.floor((x - self.origin[0]) / self.resolution))
        row = int(math.floor((y - self.origin[1]) / self.resolution))
        if 0 <= row < self.observed.shape[0] and 0 <= col < self.observed.shape[1]:
            return row, col
        return None

    def height_at(self, x: float, y: float) -> float:
        """Filled height at (x, y) [m] (NaN if unknown or outside the window)."""
        rc = self.cell(x, y)
        return math.nan if rc is None else float(self.height[rc])

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """x of each column's and y of each row's centre [m]."""
        r = self.resolution
        return (self.origin[0] + (np.arange(self.observed.shape[1]) + 0.5) * r,
                self.origin[1] + (np.arange(self.observed.shape[0]) + 0.5) * r)

    def __getstate__(self) -> dict:
        # The cached fill and variance are derived: do not store them.
        return {f: getattr(self, f) for f in ("observed", "m2", "count", "samples", "origin",
                                              "resolution", "stamp", "fill_levels")}

    def __setstate__(self, state: dict) -> None:
        for k, v in state.items():
            object.__setattr__(self, k, v)
        self.__post_init__()


class HeightGrid:
    """The heightmap window (builder side), updated incrementally from newly inserted points.

    Per cell it keeps the running statistics (count, mean, M2) of its **top layer**: the points
    within ``band`` of the highest surface seen in it. A batch's points in a cell are first cut to
    their own top layer, then merged: a batch layer more than ``merge`` (>= ``band``) above the
    stored one replaces it (a higher surface: the cell holds a step's edge or a wall), one more
    than ``merge`` below is ignored (the floor glimpsed under an edge), otherwise the two merge
    (Chan's parallel update; ``MapParams.height_merge`` says why wider than the band).
    This is a robust max: unbiased on flat ground (a plain max would sit ~1.5 sigma of the laser
    noise high), yet the top of anything vertical in a cell wins.

    The window follows the robot in whole tiles of ``tile`` metres: when the robot is more than
    ``recentre_distance`` from the centre, the window shifts, tiles leaving it are parked in a tile
    store and tiles entering it are taken back from the store, so the heightmap of a place is
    remembered when the robot returns (the carry-over-the-step mission plans on it with the view
    of the feet blocked). Shifting is a few array copies and a Python loop over at most 2 x 8
    tiles. The store keeps the ``max_tiles`` tiles nearest the robot (20 x 20 m: 400 tiles, 16 MB).
    Cells are only updated inside the window: what is seen farther away comes in as the robot
    gets there (within 4 m it re-observes a cell every revolution or two).
    """

    _spare: tuple[np.ndarray, ...] | None = None  # class defaults: grids pickled before copy-on-write
    merge = 0.05  # and before height_merge
    _shared = False

    def __init__(self, resolution: float = 0.02, size: float = 8.0, band: float = 0.05,
                 recentre_distance: float = 1.5, tile: float = 1.0, max_tiles: int = 1600,
                 merge: float | None = None):
        self.resolution = float(resolution)
        self.merge = float(band if merge is None else max(merge, band))  # see MapParams.height_merge
        self.tile = max(1, int(round(tile / resolution)))  # cells per tile edge
        self.tiles = max(2, int(round(size / (self.tile * resolution))))  # tiles per window edge
        self.n = self.tile * self.tiles
        self.band = float(band)
        self.recentre_distance = float(recentre_distance)
        self.max_tiles = int(max_tiles)
        self.origin_ij: tuple[int, int] | None = None  # world cell index of [0, 0] (col, row)
        shape = (self.n, self.n)
        self.mean = np.full(shape, np.nan, np.float32)
        self.m2 = np.zeros(shape, np.float32)
        self.samples = np.zeros(shape, np.int32)
        self.count = np.zeros(shape, np.int32)
        self._scratch = np.zeros(self.n * self.n, np.int32)
        self.store: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}
        self.stamp = 0.0
        self._shared = False  # a snapshot holds the current arrays
        self._drop_spare()

    def _drop_spare(self) -> None:
        # The arrays of the snapshot before the newest (see _unshare), and the writes into the
        # current ones since the two sets last agreed: (cells, mean, m2, samples, count).
        self._spare: tuple[np.ndarray, ...] | None = None
        self._dirty: list[tuple[np.ndarray, ...]] = []
        self._dirty_n = 0

    def _unshare(self) -> None:
        """Make the cell arrays writable without touching what a published snapshot holds.

        Copy-on-write by ping-pong, as :meth:`VoxelMap._unshare`: the arrays of the snapshot before
        the newest, once nobody else holds them, are brought up to date by replaying the cell writes
        since (a revolution's ~9k of 160k) and written into next; if a reader still holds
        them (a planner keeping a heightmap), the four arrays are copied whole.
        """
        arrays = (self.mean, self.m2, self.samples, self.count)
        spare = self._spare
        free = spare is not None
        if free:
            for a in spare:  # free: referenced by the spare tuple, this loop and getrefcount only
                if sys.getrefcount(a) > 3:
                    free = False
            del a
        if free:
            for cells, *values in self._dirty:  # replayed in order: the last write of a cell wins
                for dst, v in zip(spare, values):
                    dst.reshape(-1)[cells] = v
            self.mean, self.m2, self.samples, self.count = spare
        else:
            self.mean, self.m2, self.samples, self.count = (a.copy() for a in arrays)
        del spare
        self._spare = arrays
        self._dirty, self._dirty_n = [], 0
        self._shared = False

    def nbytes(self) -> int:
        own = sum(a.nbytes for a in (self.mean, self.m2, self.samples, self.count, self._scratch))
        spare = sum(a.nbytes for a in self._spare) if self._spare is not None else 0
        return own + spare + sum(a.nbytes for t in self.store.values() for a in t)

    @property
    def centre(self) -> np.ndarray | None:
        if self.origin_ij is None:
            return None
        r = self.resolution
        return np.array([(self.origin_ij[0] + self.n / 2) * r, (self.origin_ij[1] + self.n / 2) * r])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) xy of the window [m]."""
        r = self.resolution
        lo = np.array(self.origin_ij, dtype=float) * r
        return lo, lo + self.n * r

    def follow(self, xy: np.ndarray) -> bool:
        """Recentre on ``xy`` (in whole tiles) if it is far enough from the centre; True if moved."""
        r, t = self.resolution, self.tile
        half = self.tiles // 2
        target = ((int(math.floor(xy[0] / (r * t))) - half) * t, (int(math.floor(xy[1] / (r * t))) - half) * t)
        if self.origin_ij is None:
            self.origin_ij = target
            return True
        c = self.centre
        if max(abs(xy[0] - c[0]), abs(xy[1] - c[1])) < self.recentre_distance or target == self.origin_ij:
            return False
        old = self.origin_ij
        arrays = (self.mean, self.m2, self.samples, self.count)
        fills = (np.nan, 0, 0, 0)
        ot = (old[0] // t, old[1] // t)
        nt = (target[0] // t, target[1] // t)
        for i in range(self.tiles):  # park the tiles that leave the window
            for j in range(self.tiles):
                tx, ty = ot[0] + i, ot[1] + j
                if nt[0] <= tx < nt[0] + self.tiles and nt[1] <= ty < nt[1] + self.tiles:
                    continue
                sl = (slice(j * t, (j + 1) * t), slice(i * t, (i + 1) * t))
                if self.count[sl].any():
                    self.store[(tx, ty)] = tuple(a[sl].copy() for a in arrays)
        dcol, drow = target[0] - old[0], target[1] - old[1]
        self.mean, self.m2, self.samples, self.count = (_shift(a, drow, dcol, f) for a, f in zip(arrays, fills))
        self.origin_ij = target
        self._shared = False  # new arrays, nobody else's; the spare is of the old window
        self._drop_spare()
        for i in range(self.tiles):  # bring back the remembered tiles that enter it
            for j in range(self.tiles):
                tx, ty = nt[0] + i, nt[1] + j
                if ot[0] <= tx < ot[0] + self.tiles and ot[1] <= ty < ot[1] + self.tiles:
                    continue
                parked = self.store.pop((tx, ty), None)
                if parked is not None:
                    sl = (slice(j * t, (j + 1) * t), slice(i * t, (i + 1) * t))
                    for a, v in zip((self.mean, self.m2, self.samples, self.count), parked):
                        a[sl] = v
        if len(self.store) > self.max_tiles:  # forget the farthest remembered tiles
            keys = list(self.store)
            d = [(kx - nt[0] - half) ** 2 + (ky - nt[1] - half) ** 2 for kx, ky in keys]
            for idx in np.argsort(d)[self.max_tiles:]:
                del self.store[keys[int(idx)]]
        return True

    def insert(self, points: np.ndarray, stamp: float, keep: np.ndarray | None = None) -> None:
        """Merge (m, 3) points (already cut at the ceiling) into the window's cells.

        Args:
            points: (m, 3) points in the odometry frame.
            stamp: their time [s].
            keep: optional (m,) mask of the points to use (the ceiling cut, applied here with the
                window test so only the heights are gathered, not the points).
        """
        if self.origin_ij is None or len(points) == 0:
            return
        r, n_side = self.resolution, self.n
        col = np.floor(points[:, 0] * (1.0 / r)).astype(np.int64)
        col -= self.origin_ij[0]
        row = np.floor(points[:, 1] * (1.0 / r)).astype(np.int64)
        row -= self.origin_ij[1]
        # 0 <= i < n in one comparison: a negative index is a huge unsigned one.
        ok = col.view(np.uint64) < n_side
        ok &= row.view(np.uint64) < n_side
        if keep is not None:
            ok &= keep
        row *= n_side
        row += col
        cell, z = row, points[:, 2]
        if not ok.all():
            sel = ok.nonzero()[0]  # one index for both: cheaper than two boolean-mask gathers
            if sel.size == 0:
                return
            cell, z = cell.take(sel), z.take(sel)
        uniq, g = group_ids(cell, self._scratch)
        g = g.astype(np.intp)  # once: the bincounts and gathers below take intp
        k = uniq.size
        gmax = np.full(k, -np.inf)
        np.maximum.at(gmax, g, z)
        top = (z >= gmax[g] - self.band).nonzero()[0]
        gt, zt = g.take(top), z.take(top)
        nb = np.bincount(gt, minlength=k).astype(float)
        # Weighted sums with add.at: bincount's sums, element by element in the same order, faster.
        sz, szz = np.zeros(k), np.zeros(k)
        np.add.at(sz, gt, zt)
        np.add.at(szz, gt, zt * zt)
        mb = sz / nb
        m2b = np.maximum(szz - nb * mb * mb, 0.0)
        if self._shared:  # copy-on-write: a snapshot holds the current arrays
            self._unshare()
        flat_mean, flat_m2, flat_n = self.mean.reshape(-1), self.m2.reshape(-1), self.samples.reshape(-1)
        flat_count = self.count.reshape(-1)
        count = flat_count.take(uniq)
        count += np.bincount(g, minlength=k).astype(np.int32)
        flat_count[uniq] = count
        na = flat_n.take(uniq).astype(float)
        ma = flat_mean.take(uniq).astype(float)
        m2a = flat_m2.take(uniq).astype(float)
        with np.errstate(invalid="ignore"):
            replace = (na == 0) | (mb > ma + self.merge)
            keep = mb < ma - self.merge
        keep &= ~replace
        # Per cell: replace -> the batch's layer, keep -> the stored one, otherwise the merge.
        # The merge is computed everywhere and the other two cases written over it in place.
        nsum = na + nb
        delta = mb - ma
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = delta * nb
            mean /= nsum
            mean += ma  # ma + delta * nb / nsum
            m2 = delta * delta
            m2 *= na
            m2 *= nb
            m2 /= nsum
            m2 += m2a + m2b  # m2a + m2b + delta * delta * na * nb / nsum
        n = nsum
        for merged, stored, batch in ((mean, ma, mb), (m2, m2a, m2b), (n, na, nb)):
            np.copyto(merged, stored, where=keep)
            np.copyto(merged, batch, where=replace)
        # Cast once to the cells' types: the same values go into the arrays and the spare's replay.
        mean, m2, n = mean.astype(np.float32), m2.astype(np.float32), n.astype(np.int32)
        flat_mean[uniq] = mean
        flat_m2[uniq] = m2
        flat_n[uniq] = n
        if self._spare is not None:  # remember what the spare lacks (bounded: else forget it)
            self._dirty.append((uniq, mean, m2, n, count))
            self._dirty_n += uniq.size
            if self._dirty_n > n_side * n_side // 4:
                self._drop_spare()
        self.stamp = max(self.stamp, float(stamp))

    def snapshot(self, fill_levels: int = 4) -> HeightMap:
        """An immutable view of the window (holes are filled lazily by :attr:`HeightMap.height`).

        It shares the arrays; the next insert writes into others (:meth:`_unshare`).
        """
        r = self.resolution
        origin = np.zeros(2) if self.origin_ij is None else np.array(self.origin_ij, dtype=float) * r
        self._shared = True
        return HeightMap(observed=self.mean.view(), m2=self.m2.view(), count=self.count.view(),
                         samples=self.samples.view(), origin=origin, resolution=r, stamp=self.stamp,
                         fill_levels=fill_levels)

    def load(self, hm: HeightMap) -> None:
        """Restore the window from a snapshot (checkpoint resume)."""
        if hm.observed.shape != (self.n, self.n) or abs(hm.resolution - self.resolution) > 1e-12:
            raise ValueError("heightmap snapshot does not match this grid's size or resolution")
        r = self.resolution
        self.origin_ij = (int(round(hm.origin[0] / r)), int(round(hm.origin[1] / r)))
        self.mean = np.array(hm.observed, dtype=np.float32)
        self.m2 = np.array(hm.m2, dtype=np.float32)
        self.samples = np.array(hm.samples, dtype=np.int32)
        self.count = np.array(hm.count, dtype=np.int32)
        self.stamp = float(hm.stamp)
        self._shared = False
        self._drop_spare()


def _shift(a: np.ndarray, drow: int, dcol: int, fill: Any) -> np.ndarray:
    """``a`` re-indexed so new[r, c] = old[r + drow, c + dcol] (uncovered cells set to ``fill``)."""
    h, w = a.shape
    if abs(drow) >= h or abs(dcol) >= w:
        return np.full_like(a, fill)
    out = np.empty_like(a)  # one pass: the copied block, then only the uncovered bands are filled
    src_r = slice(max(drow, 0), h + min(drow, 0))
    dst_r = slice(max(-drow, 0), h + min(-drow, 0))
    src_c = slice(max(dcol, 0), w + min(dcol, 0))
    dst_c = slice(max(-dcol, 0), w + min(-dcol, 0))
    out[dst_r, dst_c] = a[src_r, src_c]
    out[: dst_r.start] = fill
    out[dst_r.stop:] = fill
    out[dst_r, : dst_c.start] = fill
    out[dst_r, dst_c.stop:] = fill
    return out


# ------------------------------------------------------------------------------------------------
# Planes
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlaneParams:
    """Plane detection settings.

    Attributes:
        downsample: voxel size of the cloud RANSAC runs on [m].
        distance: RANSAC inlier distance [m] (about 3 sigma of a downsampled centroid's noise).
        min_inliers: smallest plane patch kept, in downsampled points.
        max_planes: RANSAC rounds (planes found, before splitting into patches).
        hypotheses: plane hypotheses per round.
        score_points: hypotheses are ranked on at most this many random points, then the best is
            scored on all (preemptive RANSAC: the ranking of big planes is stable on a sample).
        local_radius: the 2nd and 3rd sample points come from the 1st one's grid cell of this size
            [m], so a small surface (a step top among walls and floor) is hit in hundreds of
            hypotheses instead of hundreds of thousands.
        roi_radius: only points within this horizontal distance of the viewpoint [m].
        patch_cell: raster cell for splitting a plane's inliers into connected patches [m].
        patch_gap: gaps up to this many cells are bridged (the laser's stripes) [cells].
        min_count: voxels with fewer points are ignored (isolated noise).
        merge_distance: one surface's smear [m]: a found plane also takes the points within this
            of it out of the search (the layers a few cm off that scans placed with a pose error
            leave), and planes found apart are merged when within this of a better supported one
            (:func:`merge_planes`).
        merge_angle: normals of planes merged differ by at most this [rad].
        seed: RANSAC seed: the same snapshot gives the same planes (stepped mode is reproducible).
    """

    downsample: float = 0.05
    distance: float = 0.02
    min_inliers: int = 60
    max_planes: int = 10
    hypotheses: int = 256
    score_points: int = 4000
    local_radius: float = 0.5
    roi_radius: float = 8.0
    patch_cell: float = 0.10
    patch_gap: int = 2
    min_count: int = 1
    merge_distance: float = 0.05
    merge_angle: float = math.radians(3.0)
    seed: int = 0


def fit_plane(points: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
    """Least-squares plane through points: (unit normal, offset d with n·p + d = 0, RMS distance)."""
    w = np.ones(len(points)) if weights is None else np.asarray(weights, dtype=float)
    c = (points * w[:, None]).sum(axis=0) / w.sum()
    d = points - c
    cov = (d * w[:, None]).T @ d / w.sum()
    evals, evecs = np.linalg.eigh(cov)
    n = evecs[:, 0]
    return n, float(-n @ c), float(math.sqrt(max(evals[0], 0.0)))


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean of the points in each voxel, in key order (deterministic, unlike a parallel hash)."""
    if len(points) == 0:
        return np.zeros((0, 3))
    keys = pack_keys(voxel_indices(points, voxel))
    uniq, inv = np.unique(keys, return_inverse=True)
    cnt = np.bincount(inv, minlength=uniq.size)
    return np.stack([np.bincount(inv, points[:, i], minlength=uniq.size) for i in range(3)], axis=1) / cnt[:, None]


def ransac_plane(points: np.ndarray, distance: float, rng: np.random.Generator, hypotheses: int = 256,
                 score_points: int = 4000, local_radius: float = 0.5) -> tuple[np.ndarray, float] | None:
    """The plane with most inliers among locally sampled hypotheses (vectorised numpy RANSAC).

    Written here rather than calling Open3D's ``segment_plane``: that one is not reproducible run
    to run even seeded and single-threaded (checked with Open3D 0.20), and stepped mode must be.

    Returns:
        ``(normal, d)`` or None if no hypothesis was valid.
    """
    n = len(points)
    if n < 3:
        return None
    # Group points by a coarse grid so two companions can be drawn near the first point.
    cell = pack_keys(voxel_indices(points, local_radius))
    order = np.argsort(cell, kind="stable")
    cs = cell[order]
    starts = np.r_[0, np.flatnonzero(cs[1:] != cs[:-1]) + 1]
    group = np.repeat(np.arange(starts.size), np.diff(np.r_[starts, n]))
    pos_in_sorted = np.empty(n, dtype=np.int64)
    pos_in_sorted[order] = np.arange(n)
    first = rng.integers(0, n, hypotheses)
    g = group[pos_in_sorted[first]]
    lo = starts[g]
    size = np.diff(np.r_[starts, n])[g]
    comp = order[lo[:, None] + (rng.random((hypotheses, 2)) * size[:, None]).astype(np.int64)]
    a, b, c = points[first], points[comp[:, 0]], points[comp[:, 1]]
    nrm = np.cross(b - a, c - a)
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-6
    if not ok.any():
        return None
    nrm = nrm[ok] / length[ok, None]
    d = -np.einsum("ij,ij->i", nrm, a[ok])
    sample = points if n <= score_points else points[rng.choice(n, score_points, replace=False)]
    score = np.count_nonzero(np.abs(sample.astype(np.float32) @ nrm.T.astype(np.float32)
                                    + d.astype(np.float32)) <= distance, axis=0)
    best = int(np.argmax(score))
    return nrm[best], float(d[best])


def _plane_basis(n: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes u, v with u x v = n."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, n)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(n, u)])


def _patches(uv: np.ndarray, cell: float, gap: int) -> np.ndarray:
    """Connected-patch label of each 2D point (rasterised, gaps of ``gap`` cells bridged)."""
    import cv2

    ij = np.floor((uv - uv.min(axis=0)) / cell).astype(np.int64) + gap
    shape = tuple(int(x) for x in ij.max(axis=0) + gap + 1)
    img = np.zeros(shape, np.uint8)
    img[ij[:, 0], ij[:, 1]] = 1
    if gap > 0:
        img = cv2.dilate(img, np.ones((2 * gap + 1, 2 * gap + 1), np.uint8))
    _, labels = cv2.connectedComponents(img, connectivity=8)
    return labels[ij[:, 0], ij[:, 1]]


def _hull_uv(uv: np.ndarray) -> tuple[np.ndarray, float]:
    """Convex hull of 2D points, counter-clockwise, and its area."""
    import cv2

    hull = cv2.convexHull(np.ascontiguousarray(uv, dtype=np.float32)).reshape(-1, 2).astype(float)
    x, y = hull[:, 0], hull[:, 1]
    area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    if area < 0:  # counter-clockwise seen from the normal's side
        hull, area = hull[::-1], -area
    return hull, area


def merge_planes(planes: Sequence[Plane], distance: float, angle: float,
                 groups: Sequence[int] | None = None) -> tuple[Plane, ...]:
    """Merge near-coincident planes: one surface smeared into layers becomes one plane.

    Scans placed with a pose a few cm off (localization error while stepping) leave a surface's
    points in layers; RANSAC with a 2 cm band finds each as its own plane, all overlapping, and a
    foothold or a wall would then get whichever comes first. Planes are taken by support (largest
    first); each joins the first larger one (the group's root) whose normal is within ``angle`` of
    its own, whose plane all its polygon's corners lie within ``distance`` of, and whose
    (merged) polygon overlaps its own. The merged plane keeps the root's normal and offset (the
    layer most points agree on: the mode of the smear, not a mean pulled by the ghost layers),
    the convex hull of all members' polygons on that plane, and their summed support.

    Args:
        planes: detected planes.
        distance: largest distance of a member's polygon corner from the root's plane [m].
        angle: largest angle between the normals [rad] (normals are oriented towards the
            viewpoint, so the two faces of a thin wall never merge).
        groups: optional id per plane; planes with the same id are never merged (the patches one
            plane's inliers were split into on purpose: a step top and a coplanar surface beyond
            a gap).

    Returns:
        The merged planes, sorted by support, largest first.
    """
    import cv2

    planes = list(planes)
    if len(planes) < 2:
        return tuple(planes)
    gid = list(range(len(planes))) if groups is None else [int(g) for g in groups]
    order = sorted(range(len(planes)), key=lambda i: -planes[i].inliers)
    cos_max = math.cos(angle)
    merged: list[dict] = []  # root, basis, members, hull (uv on the root's plane), ids
    for i in order:
        pl = planes[i]
        n = np.asarray(pl.normal, float)
        poly = np.asarray(pl.polygon, float)
        home = None
        for g in merged:
            root = g["root"]
            if gid[i] in g["ids"] or float(n @ root.normal) < cos_max:
                continue
            if abs(float(pl.centroid @ root.normal) + root.offset) > distance:
                continue
            uv, _ = _hull_uv((poly - root.centroid) @ g["basis"].T)
            inter, _ = cv2.intersectConvexConvex(g["hull"].astype(np.float32), uv.astype(np.float32))
            if inter > 0.0:
                home = g
                break
        if home is None:
            b = _plane_basis(np.asarray(pl.normal, float))
            hull, _ = _hull_uv((poly - pl.centroid) @ b.T)
            merged.append({"root": pl, "basis": b, "members": [pl], "hull": hull, "ids": {gid[i]}})
            continue
        home["members"].append(pl)
        home["ids"].add(gid[i])
        home["hull"], _ = _hull_uv(np.concatenate([home["hull"], (poly - home["root"].centroid) @ home["basis"].T]))
    out = []
    for g in merged:
        root, members = g["root"], g["members"]
        if len(members) == 1:
            out.append(root)
            continue
        n, d = np.asarray(root.normal, float), float(root.offset)
        w = np.array([m.inliers for m in members], float)
        cs = np.array([m.centroid for m in members], float)
        off = cs @ n + d
        c = (w[:, None] * (cs - off[:, None] * n)).sum(axis=0) / w.sum()
        rms = math.sqrt(float(np.sum(w * (np.array([m.rms for m in members]) ** 2 + off ** 2)) / w.sum()))
        uv = (np.concatenate([np.asarray(m.polygon, float) for m in members]) - c) @ g["basis"].T
        hull, area = _hull_uv(uv)
        out.append(Plane(normal=n, offset=d, inliers=int(w.sum()), polygon=c + hull @ g["basis"], centroid=c,
                         area=area, rms=rms, stamp=root.stamp))
    out.sort(key=lambda p: -p.inliers)
    return tuple(out)


def detect_planes(points: np.ndarray, viewpoint: np.ndarray, params: PlaneParams = PlaneParams(),
                  counts: np.ndarray | None = None, stamp: float = 0.0) -> tuple[Plane, ...]:
    """Planes in a cloud snapshot: iterated RANSAC, least-squares refit, connected patches, merged.

    A pure function of its inputs (and the seed), so it can run in a worker thread on an immutable
    snapshot while the map keeps accumulating (ch. 6 §2.2). Steps: crop to ``roi_radius`` around the
    viewpoint; downsample (5 cm); repeatedly find the best plane (:func:`ransac_plane`), refit it by
    least squares on its inliers and remove them, with the points within ``merge_distance`` of
    it (a surface smeared by pose errors: the layers are not other surfaces, and would take the
    rounds a step top needs); split each plane's inliers into connected patches (a step top and a
    coplanar surface beyond a gap are different footholds); refit each patch on its own inliers;
    polygon = convex hull of the patch on the plane; finally merge near-coincident overlapping
    planes of different rounds (:func:`merge_planes`).

    Args:
        points: (n, 3) cloud (voxel centroids) in the odometry frame.
        viewpoint: (3,) where the robot is; normals are oriented towards it.
        params: detection settings.
        counts: optional (n,) voxel counts (voxels below ``params.min_count`` are ignored).
        stamp: time stamped on the planes.

    Returns:
        Planes sorted by inlier count, largest first.
    """
    pts = np.asarray(points, dtype=float)
    vp = np.asarray(viewpoint, dtype=float)
    keep = np.hypot(pts[:, 0] - vp[0], pts[:, 1] - vp[1]) <= params.roi_radius
    if counts is not None and params.min_count > 1:
        keep &= np.asarray(counts) >= params.min_count
    rest = voxel_downsample(pts[keep], params.downsample)
    rng = np.random.default_rng(params.seed)
    planes: list[Plane] = []
    rounds: list[int] = []
    absorb = max(params.distance, params.merge_distance)
    for round_no in range(params.max_planes):
        if len(rest) < params.min_inliers:
            break
        found = ransac_plane(rest, params.distance, rng, params.hypotheses, params.score_points,
                             params.local_radius)
        if found is None:
            break
        n, d = found
        inl = np.abs(rest @ n + d) <= params.distance
        if np.count_nonzero(inl) < params.min_inliers:
            break
        n, d, _ = fit_plane(rest[inl])
        dist = np.abs(rest @ n + d)
        inl = dist <= params.distance
        plane_pts, rest = rest[inl], rest[dist > absorb]
        if len(plane_pts) < params.min_inliers:
            continue
        basis = _plane_basis(n)
        labels = _patches(plane_pts @ basis.T, params.patch_cell, params.patch_gap)
        for lab in np.unique(labels):
            patch = plane_pts[labels == lab]
            if len(patch) < params.min_inliers:
                continue
            pn, pd, _ = fit_plane(patch)
            sel = np.abs(patch @ pn + pd) <= params.distance  # refit on the patch's own inliers
            if np.count_nonzero(sel) < params.min_inliers:
                continue
            patch = patch[sel]
            pn, pd, rms = fit_plane(patch)
            if pn @ vp + pd < 0:
                pn, pd = -pn, -pd
            b = _plane_basis(pn)
            c = patch.mean(axis=0)
            c = c - (pn @ c + pd) * pn
            hull, area = _hull_uv((patch - c) @ b.T)
            polygon = c + hull @ b
            planes.append(Plane(normal=pn, offset=pd, inliers=len(patch), polygon=polygon, centroid=c,
                                area=area, rms=rms, stamp=stamp))
            rounds.append(round_no)
    return merge_planes(planes, params.merge_distance, params.merge_angle, rounds)


# ------------------------------------------------------------------------------------------------
# Collision representation (python-fcl OcTree)
# ------------------------------------------------------------------------------------------------

OCTREE_DEPTH = 16  # octomap's fixed depth: keys are 16-bit, centred at 2^15
DEFAULT_FOOT_BAND = 0.20  # m; thesis §4.6.2 prints 1.0 m for JAXON (a robot-capability parameter)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Spread the low 16 bits of v so bit i moves to bit 3i (for Morton codes)."""
    v = v & np.uint64(0xFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x249249249249)
    return v


def octree_binary(ijk: np.ndarray) -> np.ndarray:
    """Octomap binary tree data (``OcTree::readBinaryData``) with the given leaf cells occupied.

    Octomap stores a tree depth-first; each inner node is 2 bytes holding 2 bits per child (child
    index = x + 2y + 4z at that level): 00 unknown, 10 (bit 2i+1) occupied leaf, 11 has children.
    With Morton codes (z y x interleaved from the top bit) the depth-first order of nodes is the
    order of (first leaf code under the node, depth), so the whole tree is built level by level
    with vectorised numpy and one sort.

    Args:
        ijk: (n, 3) integer leaf cells (octomap key minus 2^15), within +-2^15.

    Returns:
        int8 array of the serialized tree.
    """
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    if ijk.size == 0:
        # A root without children would be read as one occupied leaf covering everything: give it
        # a single free child instead.
        return np.array([1, 0], dtype=np.int8)
    k = (ijk + (1 << (OCTREE_DEPTH - 1))).astype(np.uint64)
    code = np.unique(_spread_bits(k[:, 0]) | (_spread_bits(k[:, 1]) << np.uint64(1))
                     | (_spread_bits(k[:, 2]) << np.uint64(2)))
    sort_keys, words = [], []
    child = code
    for level in range(OCTREE_DEPTH - 1, -1, -1):  # parents at `level`, children one below
        parent = child >> np.uint64(3)
        slot = (child & np.uint64(7)).astype(np.uint32)
        bits = np.uint32(2 if level == OCTREE_DEPTH - 1 else 3) << (2 * slot)
        first = np.flatnonzero(np.r_[True, parent[1:] != parent[:-1]])  # sorted: groups are runs
        words.append(np.bitwise_or.reduceat(bits, first))
        parent = parent[first]
        sort_keys.append((parent << np.uint64(3 * (OCTREE_DEPTH - level) + 4)) | np.uint64(level))
        child = parent
    w = np.concatenate(words)[np.argsort(np.concatenate(sort_keys), kind="stable")]
    out = np.empty(2 * w.size, dtype=np.uint8)
    out[0::2] = w & 0xFF
    out[1::2] = w >> 8
    return out.view(np.int8)


class CollisionMap:
    """A python-fcl OcTree of a cloud snapshot's occupied cells, for body-box collision queries.

    Built on request (hundreds of ms for a large map): occupied cells are the voxels with at least
    ``min_count`` points, re-binned at ``resolution`` and optionally cropped to ``bounds``. Cells the
    laser never saw are unknown, not free; this checks against what was seen (as the thesis's
    octomap lookup does).

    Args:
        cloud: (n, 3) voxel centroids.
        counts: (n,) their counts (None: all occupied).
        resolution: octree leaf size [m].
        min_count: voxels observed fewer times are ignored (stray returns).
        bounds: optional ((3,) lo, (3,) hi) crop [m].
    """

    def __init__(self, cloud: np.ndarray, counts: np.ndarray | None = None, resolution: float = 0.05,
                 min_count: int = 1, bounds: tuple[np.ndarray, np.ndarray] | None = None):
        import fcl

        self._fcl = fcl
        pts = np.asarray(cloud, dtype=float)
        keep = np.ones(len(pts), bool)
        if counts is not None and min_count > 1:
            keep &= np.asarray(counts) >= min_count
        if bounds is not None:
            keep &= np.all((pts >= bounds[0]) & (pts <= bounds[1]), axis=1)
        ijk = np.floor(pts[keep] / resolution).astype(np.int64)
        lim = 1 << (OCTREE_DEPTH - 1)
        ijk = ijk[np.all((ijk >= -lim) & (ijk < lim), axis=1)]
        ijk = unpack_keys(np.unique(pack_keys(ijk)))  # 1-D unique: far faster than unique(axis=0)
        self.resolution = float(resolution)
        self.cells = ijk
        self.cells.setflags(write=False)
        tree = fcl.OcTree(self.resolution, octree_binary(ijk).tolist())
        self.object = fcl.CollisionObject(tree, fcl.Transform())

    def __len__(self) -> int:
        return len(self.cells)

    def collides(self, T_box: np.ndarray, size: Sequence[float], foot_band: float = DEFAULT_FOOT_BAND) -> bool:
        """Whether a body box intersects an occupied cell, ignoring the band above its bottom face.

        Args:
            T_box: (4, 4) pose of the box centre (its z axis is the body's up).
            size: (3,) full edge lengths [m].
            foot_band: height of the band at the bottom of the box left out of the check [m]: what
                is lower than this above the soles is stepped on, not avoided (§4.6.2).
        """
        fcl = self._fcl
        T = np.asarray(T_box, dtype=float)
        sx, sy, sz = (float(v) for v in size)
        h = sz - float(foot_band)
        if h <= 0:
            return False
        centre = T[:3, 3] + T[:3, 2] * (foot_band / 2.0)  # trimmed box keeps its top face
        box = fcl.CollisionObject(fcl.Box(sx, sy, h), fcl.Transform(T[:3, :3].copy(), centre))
        return bool(fcl.collide(box, self.object, fcl.CollisionRequest(), fcl.CollisionResult()))


# ------------------------------------------------------------------------------------------------
# The published map and the accumulator behind it
# ------------------------------------------------------------------------------------------------


class AccumulatedMap:
    """The value of world ``"map"``: an immutable snapshot of the accumulated state.

    Attributes:
        cloud: the voxel cloud (:class:`VoxelCloud`).
        heightmap: the heightmap window (:class:`HeightMap`) or None before any data.
        planes: planes of the newest detection (tuple of :class:`~keizoku.world_model.types.Plane`).
        stamp: time of the newest integrated scan [s].
        scans: scans integrated so far.
        dropped: points dropped so far, by reason (read-only mapping).
        rejected: scans rejected so far (duplicate / out-of-order stamps, no pose), by reason.
        frame: the frame everything is in ("odom": the odometry origin).
    """

    frame = "odom"

    def __init__(self, cloud: VoxelCloud, heightmap: HeightMap | None, planes: tuple[Plane, ...],
                 stamp: float, scans: int = 0, dropped: Mapping[str, int] | None = None,
                 rejected: Mapping[str, int] | None = None, planes_stamp: float = -math.inf):
        self.cloud = cloud
        self.heightmap = heightmap
        self.planes = tuple(planes)
        self.planes_stamp = float(planes_stamp)
        self.stamp = float(stamp)
        self.scans = int(scans)
        self.dropped = MappingProxyType(dict(dropped or {}))
        self.rejected = MappingProxyType(dict(rejected or {}))
        self._collision: dict[tuple, CollisionMap] = {}
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return (f"AccumulatedMap(stamp={self.stamp:.3f}, voxels={self.cloud.n}, scans={self.scans}, "
                f"planes={len(self.planes)})")

    @property
    def voxel_size(self) -> float:
        return self.cloud.voxel_size

    def points(self) -> np.ndarray:
        """(n, 3) voxel centroids in the odometry frame (read-only float32)."""
        return self.cloud.points()

    def points_seen_since(self, t: float) -> np.ndarray:
        """Centroids of the voxels observed at or after ``t`` [s] (``VoxelCloud.points_seen_since``)."""
        return self.cloud.points_seen_since(t)

    def counts(self) -> np.ndarray:
        """(n,) points per voxel (read-only)."""
        return self.cloud.counts()

    def collision_map(self, resolution: float = 0.05, min_count: int = 1,
                      bounds: tuple[Sequence[float], Sequence[float]] | None = None) -> CollisionMap:
        """The fcl octree of this snapshot (built on first request for these settings, then cached)."""
        key = (float(resolution), int(min_count),
               None if bounds is None else (tuple(map(float, bounds[0])), tuple(map(float, bounds[1]))))
        with self._lock:
            cm = self._collision.get(key)
            if cm is None:
                b = None if bounds is None else (np.asarray(bounds[0], float), np.asarray(bounds[1], float))
                cm = CollisionMap(self.points(), self.counts(), resolution, min_count, b)
                self._collision[key] = cm
            return cm

    def collides(self, T_box: np.ndarray, size: Sequence[float], foot_band: float = DEFAULT_FOOT_BAND,
                 **collision_map_args: Any) -> bool:
        """Body-box query on :meth:`collision_map` (see :meth:`CollisionMap.collides`)."""
        return self.collision_map(**collision_map_args).collides(T_box, size, foot_band)

    def __getstate__(self) -> dict:
        return {"cloud": self.cloud, "heightmap": self.heightmap, "planes": self.planes,
                "planes_stamp": self.planes_stamp, "stamp": self.stamp, "scans": self.scans,
                "dropped": dict(self.dropped), "rejected": dict(self.rejected)}

    def __setstate__(self, s: dict) -> None:
        self.__init__(s["cloud"], s["heightmap"], s["planes"], s["stamp"], s["scans"], s["dropped"],
                      s["rejected"], s.get("planes_stamp", -math.inf))


class MapAccumulator:
    """Voxel cloud + heightmap + planes, fed with points already placed in the odometry frame.

    The world-model-free core of :class:`~keizoku.world_model.estimators.MapBuilder` (and what the
    benchmark drives): :meth:`integrate` a batch, :meth:`publish` a snapshot.
    """

    def __init__(self, params: MapParams = MapParams(), plane_params: PlaneParams = PlaneParams()):
        self.params = params
        self.plane_params = plane_params
        self.voxels = VoxelMap(params.voxel_size, params.max_voxels, params.evict_to, params.max_count)
        self.grid = HeightGrid(params.height_resolution, params.height_window, params.height_band,
                               params.recentre_distance, params.height_tile, merge=params.height_merge)
        self.planes: tuple[Plane, ...] = ()
        self.planes_stamp = -math.inf
        self.stamp = -math.inf
        self.scans = 0
        self.dropped: dict[str, int] = {k: 0 for k in DROP_REASONS}
        self.rejected: dict[str, int] = {}
        self._ceiling = math.inf

    def nbytes(self) -> int:
        return self.voxels.nbytes() + self.grid.nbytes()

    def add_dropped(self, dropped: Mapping[str, int]) -> None:
        for k, v in dropped.items():
            self.dropped[k] = self.dropped.get(k, 0) + int(v)

    def integrate(self, points: np.ndarray, stamp: float, robot_position: np.ndarray, scans: int = 1) -> None:
        """Insert (m, 3) odometry-frame points observed up to ``stamp`` with the robot at ``robot_position``."""
        p = self.params
        robot_position = np.asarray(robot_position, dtype=float)
        self._ceiling = float(robot_position[2]) + p.ceiling_above_base
        self.grid.follow(robot_position[:2])
        self.voxels.insert(points, stamp, robot_position[:2])
        if len(points):
            self.grid.insert(points, stamp, points[:, 2] < self._ceiling)
        self.stamp = max(self.stamp, float(stamp))
        self.scans += int(scans)

    def update_planes(self, viewpoint: np.ndarray, stamp: float, cloud: VoxelCloud | None = None) -> tuple[Plane, ...]:
        """Detect planes synchronously on a snapshot (the builder may do it in a worker instead)."""
        cloud = cloud if cloud is not None else self.voxels.snapshot(self.stamp)
        self.set_planes(detect_planes(cloud.points(), viewpoint, self.plane_params, cloud.counts(), stamp), stamp)
        return self.planes

    def set_planes(self, planes: tuple[Plane, ...], stamp: float) -> None:
        self.planes = tuple(planes)
        self.planes_stamp = float(stamp)

    def publish(self) -> AccumulatedMap:
        """The immutable map now (cheap: shared voxel and heightmap arrays; fill on demand)."""
        hm = self.grid.snapshot(self.params.fill_levels) if self.grid.origin_ij is not None else None
        return AccumulatedMap(self.voxels.snapshot(self.stamp), hm, self.planes, self.stamp, self.scans,
                              self.dropped, self.rejected, self.planes_stamp)

    def load(self, m: AccumulatedMap) -> None:
        """Resume from a published map (checkpoint)."""
        cloud = m.cloud
        self.voxels.load(cloud.keys(), cloud.state(), np.full(cloud.n, m.stamp, np.float32))
        if m.heightmap is not None:
            self.grid.load(m.heightmap)
        self.planes = tuple(m.planes)
        self.planes_stamp = m.planes_stamp
        self.stamp = m.stamp
        self.scans = m.scans
        self.dropped = {k: 0 for k in DROP_REASONS}
        self.dropped.update(m.dropped)
        self.rejected = dict(m.rejected)
