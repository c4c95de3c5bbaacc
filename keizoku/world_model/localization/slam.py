"""2-D SLAM on a virtual horizontal scan (thesis Sec. 4.5, Fig. 4.12).

* ``lidar_points``: one spinning-laser sweep to 3-D points in the odometry-origin frame, placed with
  the 40 Hz pose at the scan time (Sec. 7.2 steps 1-2).
* ``virtual_scan``: the points stacked over one laser revolution, cut by a horizontal slab at a
  constant height ``h`` above the odometry origin (2.5 m: above people, below the ceiling) and
  binned by bearing around the base's x, y, yaw. The slab is parallel to the origin's x-y plane,
  so the scan does not tilt when the head or the pelvis pitches or rolls (steps 3-5).
* ``ScanMatcher2D``: the SLAM (step 6) that turns each virtual scan into the correction
  ``map <- odometry origin``. The thesis ran GMapping (a Rao-Blackwellised PF). There is no
  ROS-free GMapping for Python, and a 10 x 8 m room needs no particle set of maps, so this is a
  single-hypothesis scan-to-map SLAM written by hand (Hector/Olson style, deterministic and
  vectorised): a log-odds occupancy grid with free-space ray marking; each occupied cell also keeps
  the mean of the hits that fell in it, so the map has sub-cell wall positions. A scan is matched
  by a correlative search over (x, y, yaw) on a likelihood field of the grid (robust to the prior's
  error), then refined by point-to-line ICP (Gauss-Newton) against the cells' mean hit points
  (sub-centimetre, which a likelihood field quantised to its cells is not). The scan is then
  integrated at the matched pose when the robot has moved enough since the last integration.

Slab thickness, bins and ranges are not in the thesis (ch4.md [NOTE] 7.2): 5 cm thick (+-2.5 cm),
0.25 deg bins over 360 deg, 0.3-30 m.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from keizoku.world_model.localization.motion_models import wrap_angle

VIRTUAL_SCAN_HEIGHT = 2.5  # m above the odometry origin (Sec. 4.5.2)
VIRTUAL_SCAN_THICKNESS = 0.05  # m
VIRTUAL_SCAN_BINS = 1440  # 0.25 deg over 360 deg
VIRTUAL_SCAN_RANGE = (0.3, 30.0)
LOW_OVERLAP = "points matched the map"  # the end of a match's reason when too little of the scan fits


# --- lidar to points --------------------------------------------------------------------------

def lidar_directions(angles: np.ndarray, spin_angle: float) -> np.ndarray:
    """Beam directions in the hub frame (``robot_io.LidarScan``: the laser plane is the hub's x-y
    plane rolled by ``spin_angle`` about x): ``(cos a, sin a cos s, sin a sin s)``."""
    c, s = math.cos(spin_angle), math.sin(spin_angle)
    ca, sa = np.cos(angles), np.sin(angles)
    return np.stack([ca, sa * c, sa * s], axis=1)


def lidar_points(ranges: np.ndarray, angles: np.ndarray, spin_angle: float, T_odom_lidar: np.ndarray,
                 range_limits: tuple[float, float] = VIRTUAL_SCAN_RANGE) -> np.ndarray:
    """Valid returns of one sweep as ``(n, 3)`` points in the odometry frame."""
    r = np.asarray(ranges, dtype=float)
    ok = np.isfinite(r) & (r >= range_limits[0]) & (r <= range_limits[1])
    p = lidar_directions(np.asarray(angles)[ok], spin_angle) * r[ok, None]
    return p @ T_odom_lidar[:3, :3].T + T_odom_lidar[:3, 3]


# --- the virtual scan -------------------------------------------------------------------------

def virtual_scan_angles(bins: int = VIRTUAL_SCAN_BINS) -> np.ndarray:
    """Bin centre bearings [rad] in the base's planar frame, from -pi."""
    return -math.pi + (np.arange(bins) + 0.5) * (2 * math.pi / bins)


def virtual_scan(points_odom: np.ndarray, base_pose: tuple[float, float, float] | np.ndarray,
                 height: float = VIRTUAL_SCAN_HEIGHT, thickness: float = VIRTUAL_SCAN_THICKNESS,
                 bins: int = VIRTUAL_SCAN_BINS, range_limits: tuple[float, float] = VIRTUAL_SCAN_RANGE
                 ) -> np.ndarray:
    """Cut the stacked laser cloud with a horizontal slab and bin it into a 2-D scan (Sec. 4.5.2).

    Args:
        points_odom: (N, 3) points in the odometry-origin frame (one revolution's worth).
        base_pose: (x, y, yaw) of the base in that frame: the scan's origin and zero bearing.
        height: slab centre above the odometry origin [m].
        thickness: slab thickness [m].
        bins: number of bearing bins over 360 deg (centres ``virtual_scan_angles(bins)``).
        range_limits: ranges kept [m].

    Returns:
        (bins,) nearest range per bin [m], NaN where the bin is empty.
    """
    P = np.asarray(points_odom, dtype=float).reshape(-1, 3)
    x, y, yaw = (float(v) for v in base_pose[:3]) if len(base_pose) == 3 else (
        float(base_pose[0]), float(base_pose[1]), float(base_pose[5]))
    sel = np.abs(P[:, 2] - height) <= thickness / 2
    dx, dy = P[sel, 0] - x, P[sel, 1] - y
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    r = np.hypot(lx, ly)
    ok = (r >= range_limits[0]) & (r <= range_limits[1])
    r, b = r[ok], np.arctan2(ly[ok], lx[ok])
    idx = np.minimum(((b + math.pi) * (bins / (2 * math.pi))).astype(int), bins - 1)
    out = np.full(bins, np.inf)
    np.minimum.at(out, idx, r)
    out[np.isinf(out)] = np.nan
    return out


def scan_to_points(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Valid bins of a 2-D scan as ``(n, 2)`` points in the scan frame."""
    ok = np.isfinite(ranges)
    return np.stack([ranges[ok] * np.cos(angles[ok]), ranges[ok] * np.sin(angles[ok])], axis=1)


# --- SE(2) helpers ----------------------------------------------------------------------------

def se2_matrix(p) -> np.ndarray:
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


def se2_pose(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 2], T[1, 2], math.atan2(T[1, 0], T[0, 0])])


def se2_compose(a, b) -> np.ndarray:
    return se2_pose(se2_matrix(a) @ se2_matrix(b))


def se2_inverse(a) -> np.ndarray:
    return se2_pose(np.linalg.inv(se2_matrix(a)))


def _transform(points: np.ndarray, pose) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.stack([c * points[:, 0] - s * points[:, 1] + pose[0], s * points[:, 0] + c * points[:, 1] + pose[1]], axis=1)


# --- occupancy grid ---------------------------------------------------------------------------

@dataclass(frozen=True)
class GridParams:
    resolution: float = 0.025  # m
    size: float = 40.0  # m, square map centred on the first scan
    l_occ: float = 0.85  # log-odds added per hit
    l_free: float = 0.3  # log-odds removed per pass-through
    free_ray_stride: int = 4  # free space is marked along every 4th ray
    l_min: float = -4.0
    l_max: float = 6.0
    occupied: float = 0.5  # log-odds above which a cell is a wall (one hit is enough)
    field_sigma: float = 0.05  # m, likelihood-field spread for the correlative search


class OccupancyGrid:
    """Log-odds occupancy grid with free-space ray marking and per-cell mean hit positions."""

    def __init__(self, params: GridParams | None = None, centre: tuple[float, float] = (0.0, 0.0)):
        self.p = params or GridParams()
        self.n = int(math.ceil(self.p.size / self.p.resolution))
        self.origin = np.array(centre, dtype=float) - self.n * self.p.resolution / 2
        self.logodds = np.zeros((self.n, self.n), np.float32)
        self.hit_sum = np.zeros((self.n, self.n, 2))
        self.hit_count = np.zeros((self.n, self.n))
        self.field = np.zeros((self.n, self.n), np.float32)
        self.map_points = np.zeros((0, 2))
        self.map_normals = np.zeros((0, 2))
        self.tree: cKDTree | None = None
        self._bbox: tuple[np.ndarray, np.ndarray] | None = None

    def cell(self, xy: np.ndarray) -> np.ndarray:
        """(n, 2) integer cells (ix, iy) of world points."""
        return np.floor((xy - self.origin) / self.p.resolution).astype(int)

    def inside(self, c: np.ndarray) -> np.ndarray:
        return (c[:, 0] >= 0) & (c[:, 0] < self.n) & (c[:, 1] >= 0) & (c[:, 1] < self.n)

    def integrate(self, pose, points_local: np.ndarray) -> None:
        """Add a scan seen from ``pose`` (x, y, yaw): hits raise, the rays before them lower.

        Work is confined to the bounding box of the scan (and of what was mapped before), so an
        update costs what the mapped area costs, not the whole grid.
        """
        if points_local.shape[0] == 0:
            return
        res = self.p.resolution
        hits = _transform(points_local, pose)
        hc_all = self.cell(hits)
        rc = self.cell(np.array([[pose[0], pose[1]]]))[0]
        lo = np.minimum(hc_all.min(axis=0), rc)
        hi = np.maximum(hc_all.max(axis=0), rc) + 1
        lo, hi = np.clip(lo, 0, self.n), np.clip(hi, 0, self.n)
        # free space: one sample per cell along every ``free_ray_stride``-th ray, stopping a cell
        # short of the hit (the walls of a static room need no more; it keeps an update cheap)
        st = max(1, self.p.free_ray_stride)
        d = np.hypot(points_local[::st, 0], points_local[::st, 1])
        steps = np.maximum((d / res).astype(int) - 1, 0)
        kmax = int(steps.max()) if steps.size else 0
        if kmax > 0 and np.all(hi > lo):
            k = np.arange(kmax)[None, :]
            frac = k * res / np.maximum(d[:, None], 1e-9)
            mask = k < steps[:, None]
            fx = pose[0] + frac * (hits[::st, :1] - pose[0])
            fy = pose[1] + frac * (hits[::st, 1:2] - pose[1])
            free = self.cell(np.stack([fx[mask], fy[mask]], axis=1)) - lo
            w, h = hi - lo
            ok = (free[:, 0] >= 0) & (free[:, 0] < w) & (free[:, 1] >= 0) & (free[:, 1] < h)
            seen = np.zeros((w, h), bool)
            seen[free[ok, 0], free[ok, 1]] = True
            self.logodds[lo[0]:hi[0], lo[1]:hi[1]][seen] -= self.p.l_free
        ok = self.inside(hc_all)
        hc, hits = hc_all[ok], hits[ok]
        np.add.at(self.logodds, (hc[:, 0], hc[:, 1]), self.p.l_occ)
        np.add.at(self.hit_sum, (hc[:, 0], hc[:, 1]), hits)
        np.add.at(self.hit_count, (hc[:, 0], hc[:, 1]), 1.0)
        sub = self.logodds[lo[0]:hi[0], lo[1]:hi[1]]
        np.clip(sub, self.p.l_min, self.p.l_max, out=sub)
        self._bbox = (lo, hi) if self._bbox is None else (np.minimum(self._bbox[0], lo), np.maximum(self._bbox[1], hi))
        self._rebuild()

    def _rebuild(self) -> None:
        """Likelihood field, mean hit points and their normals over the mapped box."""
        margin = int(math.ceil(4 * self.p.field_sigma / self.p.resolution)) + 2
        lo = np.clip(self._bbox[0] - margin, 0, self.n)
        hi = np.clip(self._bbox[1] + margin, 0, self.n)
        sl = (slice(lo[0], hi[0]), slice(lo[1], hi[1]))
        occ = (self.logodds[sl] > self.p.occupied) & (self.hit_count[sl] > 0)
        img = np.where(occ, 0, 255).astype(np.uint8)
        dist = cv2.distanceTransform(img, cv2.DIST_L2, 5) * np.float32(self.p.resolution)
        self.field[sl] = np.exp(np.float32(-0.5 / self.p.field_sigma ** 2) * dist * dist)
        ix, iy = np.nonzero(occ)
        ix, iy = ix + lo[0], iy + lo[1]
        pts = self.hit_sum[ix, iy] / self.hit_count[ix, iy, None]
        self.map_points = pts
        if pts.shape[0] >= 3:
            self.tree = cKDTree(pts)
            k = min(8, pts.shape[0])
            _, nn = self.tree.query(pts, k=k)
            nb = pts[nn] - pts[nn].mean(axis=1, keepdims=True)
            C = np.einsum("nki,nkj->nij", nb, nb)
            _, V = np.linalg.eigh(C)
            self.map_normals = V[:, :, 0]  # smallest eigenvalue: the line's normal
        else:
            self.tree = None

    def field_at(self, xy: np.ndarray) -> np.ndarray:
        c = self.cell(xy)
        ok = self.inside(c)
        out = np.zeros(xy.shape[0], np.float32)
        out[ok] = self.field[c[ok, 0], c[ok, 1]]
        return out


# --- scan matcher -----------------------------------------------------------------------------

@dataclass(frozen=True)
class MatcherParams:
    search_xy: float = 0.15  # m, +- correlative window
    step_xy: float = 0.05
    search_yaw: float = math.radians(3.0)
    step_yaw: float = math.radians(1.0)
    search_points: int = 200  # scan points used by the correlative search (ICP uses all)
    icp_points: int = 600  # scan points used by ICP (evenly subsampled)
    icp_iterations: int = 10
    icp_max_distance: float = 0.15  # m, correspondence gate (shrinks to a third)
    min_points: int = 30
    min_inlier_fraction: float = 0.5
    update_distance: float = 0.2  # m moved before the map takes a new scan ...
    update_angle: float = math.radians(5.0)  # ... or turned
    max_correction_jump: float = 0.3  # m: a match this far from its prior is refused
    # The prior comes from the particle filter, which drifts a few cm per 10 m: a match that moves
    # the robot further from it than that drift since the last accepted match is an alias (a new
    # room seen through a door, half the scan on the old room), not a correction (door_valve
    # seed 0: a 13 cm jump through the doorway, the filter within 3 cm of the truth).
    jump_gate_xy: float = 0.06  # m allowed with no travel since the last accepted match ...
    jump_gate_per_m: float = 0.05  # ... plus this per metre travelled (capped by max_correction_jump)
    # A scan that overlaps the map too little to be matched (a new room) is mapped at the prior,
    # so the map grows with the filter's estimate instead of staying blind to where the robot is.
    map_unmatched_at_prior: bool = True


@dataclass(frozen=True)
class MatchResult:
    pose: np.ndarray  # (3,) matched pose in the map frame
    ok: bool
    reason: str | None
    score: float
    inliers: int
    points: int
    cov: np.ndarray  # (3, 3) from the ICP Hessian
    integrated: bool
    seconds: float


class ScanMatcher2D:
    """Scan-to-map SLAM: correlative search then point-to-line ICP; maps as it goes."""

    def __init__(self, grid: GridParams | None = None, params: MatcherParams | None = None):
        self.grid_params = grid or GridParams()
        self.params = params or MatcherParams()
        self.grid: OccupancyGrid | None = None
        self._last_integrated: np.ndarray | None = None
        self._last_prior: np.ndarray | None = None
        self.travel_since_match = 0.0  # m travelled (by the priors) since the last accepted match
        self.updates = 0

    def update(self, ranges: np.ndarray, angles: np.ndarray, prior) -> MatchResult:
        """Match a scan against the map from ``prior`` (x, y, yaw in the map frame), then map it."""
        t0 = time.perf_counter()
        prior = np.asarray(prior, dtype=float)
        pts = scan_to_points(np.asarray(ranges), np.asarray(angles))
        self.updates += 1
        if self.grid is None:
            if pts.shape[0] < self.params.min_points:
                return MatchResult(prior, False, "too few points for the first map", 0.0, 0, pts.shape[0],
                                   np.eye(3), False, time.perf_counter() - t0)
            self.grid = OccupancyGrid(self.grid_params, centre=(prior[0], prior[1]))
            self.grid.integrate(prior, pts)
            self._last_integrated = prior
            return MatchResult(prior, True, None, 1.0, pts.shape[0], pts.shape[0], np.zeros((3, 3)), True,
                               time.perf_counter() - t0)
        p = self.params
        if self._last_prior is not None:
            self.travel_since_match += float(np.hypot(*(prior[:2] - self._last_prior[:2])))
        self._last_prior = prior
        pose, ok, reason, score, inl, cov = self.match(pts, prior)
        low_overlap = not ok and reason is not None and reason.endswith(LOW_OVERLAP)
        if ok:
            gate = min(p.max_correction_jump, p.jump_gate_xy + p.jump_gate_per_m * self.travel_since_match)
            jump = float(np.hypot(*(pose[:2] - prior[:2])))
            if jump > gate:
                ok, reason = False, (f"match {jump:.2f} m from its prior (gate {gate:.2f} m after "
                                     f"{self.travel_since_match:.1f} m)")
                pose, cov = prior, np.eye(3)
        integrated = False
        at = pose if ok else (prior if (low_overlap and p.map_unmatched_at_prior) else None)
        if ok:
            self.travel_since_match = 0.0
        if at is not None:
            moved = self._last_integrated is None or (
                np.hypot(*(at[:2] - self._last_integrated[:2])) > p.update_distance
                or abs(wrap_angle(at[2] - self._last_integrated[2])) > p.update_angle)
            if moved:
                self.grid.integrate(at, pts)
                self._last_integrated = at
                integrated = True
        return MatchResult(pose, ok, reason, score, inl, pts.shape[0], cov, integrated, time.perf_counter() - t0)

    def match(self, pts: np.ndarray, prior: np.ndarray):
        """(pose, ok, reason, score, inliers, cov) of scan points ``pts`` against the map."""
        p = self.params
        g = self.grid
        if pts.shape[0] < p.min_points:
            return prior, False, f"{pts.shape[0]} scan points (< {p.min_points})", 0.0, 0, np.eye(3)
        if g is None or g.tree is None:
            return prior, False, "no map yet", 0.0, 0, np.eye(3)
        # 1. correlative search on the likelihood field (integer cell offsets, one lookup each)
        best, best_score = prior, -1.0
        sub = pts[:: max(1, pts.shape[0] // p.search_points)]
        step_c = max(1, int(round(p.step_xy / g.p.resolution)))
        k = int(round(p.search_xy / (step_c * g.p.resolution)))
        offs = np.arange(-k, k + 1) * step_c
        oc = np.stack(np.meshgrid(offs, offs, indexing="ij"), axis=-1).reshape(-1, 2)
        for dyaw in np.arange(-p.search_yaw, p.search_yaw + 1e-9, p.step_yaw):
            c = g.cell(_transform(sub, (prior[0], prior[1], prior[2] + dyaw)))
            cand = np.clip(c[None, :, :] + oc[:, None, :], 0, g.n - 1)
            sc = g.field[cand[..., 0], cand[..., 1]].mean(axis=1)
            j = int(np.argmax(sc))
            if sc[j] > best_score:
                best_score = float(sc[j])
                best = np.array([prior[0] + oc[j, 0] * g.p.resolution, prior[1] + oc[j, 1] * g.p.resolution,
                                 prior[2] + dyaw])
        # 2. point-to-line ICP (Gauss-Newton on x, y, yaw)
        pose = best.copy()
        H = np.eye(3)
        inl = 0
        pts = pts[:: max(1, pts.shape[0] // p.icp_points)]
        for it in range(p.icp_iterations):
            gate = p.icp_max_distance * (1.0 - 2.0 / 3.0 * it / max(p.icp_iterations - 1, 1))
            q = _transform(pts, pose)
            d, nn = g.tree.query(q, k=1, distance_upper_bound=gate)
            ok = np.isfinite(d)
            inl = int(ok.sum())
            if inl < p.min_points:
                break
            n = g.map_normals[nn[ok]]
            m = g.map_points[nn[ok]]
            r = np.einsum("ij,ij->i", n, q[ok] - m)
            c, s = math.cos(pose[2]), math.sin(pose[2])
            lp = pts[ok]
            dq_dth = np.stack([-s * lp[:, 0] - c * lp[:, 1], c * lp[:, 0] - s * lp[:, 1]], axis=1)
            J = np.stack([n[:, 0], n[:, 1], np.einsum("ij,ij->i", n, dq_dth)], axis=1)
            H = J.T @ J
            step = -np.linalg.solve(H + 1e-9 * np.eye(3), J.T @ r)
            pose = pose + step
            if np.hypot(step[0], step[1]) < 5e-5 and abs(step[2]) < 2e-5:
                break
        pose[2] = float(wrap_angle(pose[2]))
        frac = inl / max(pts.shape[0], 1)
        if inl < min(p.min_points, pts.shape[0]) or frac < p.min_inlier_fraction:
            return prior, False, f"{inl} of {pts.shape[0]} {LOW_OVERLAP}", best_score, inl, np.eye(3)
        if np.hypot(*(pose[:2] - prior[:2])) > p.max_correction_jump:
            return prior, False, "match too far from its prior", best_score, inl, np.eye(3)
        sig2 = 0.01 ** 2  # lidar range noise, m^2
        try:
            cov = sig2 * np.linalg.inv(H)
        except np.linalg.LinAlgError:
            cov = np.eye(3)
        return pose, True, None, best_score, inl, cov
