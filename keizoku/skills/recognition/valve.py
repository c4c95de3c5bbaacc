"""The valve wheel from the accumulated cloud: a ring, by plane + circle fit (thesis ch. 6 §3.1-3.3).

:func:`detect_valve` is a pure function of a cloud (odometry-origin frame), the viewpoint and its
parameters. Steps:

1. **Crop** to ``max_range`` around the viewpoint and the wheel's height band.
2. **Walls out**: large vertical planes (:func:`~keizoku.skills.recognition.geometry.vertical_planes`)
   and the points within ``wall_distance`` of them are removed; what stands off a wall remains.
3. **Clusters**: connected components on a ``cluster_cell`` grid; a wheel-sized cluster
   (extent about the diameter) is a candidate.
4. **Ring**: the cluster's principal plane (smallest-variance direction = axis); in that plane a
   RANSAC circle of the model radius +- tolerance (``models.VALVE_RADIUS``) through the points,
   refined by a geometric fit; the plane is refit on the ring's inliers alone (the hub and the
   stem along the axis pulled the first one) and the circle again. Accepted when the ring is
   covered all round (``min_sectors`` of 12), thin (``max_ring_rms``), open (few points inside the
   rim apart from the hub and spokes) and its axis near horizontal (``max_axis_tilt``).
5. **Centre**: the laser sees the rim tube's near half, whose mean lies ``VALVE_TUBE * pi / 4``
   from the tube's centre line toward the sensor; each ring return is moved back along its view
   direction (across the tube) and the circle refitted (:func:`_centre_line`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from keizoku.skills.recognition import models as M
from keizoku.skills.recognition.geometry import (
    label_clusters,
    ransac_circle,
    refine_circle,
    vertical_planes,
)


@dataclass(frozen=True)
class ValveParams:
    """Tuning of :func:`detect_valve` (lengths in metres)."""

    max_range: float = 6.0
    z_band: tuple[float, float] = (M.VALVE_HEIGHT_RANGE[0] - 0.3, M.VALVE_HEIGHT_RANGE[1] + 0.3)
    wall_min_inliers: int = 120  # downsampled (5 cm) points: 0.3 m^2 of wall, more than a wheel
    wall_distance: float = 0.03
    cluster_cell: float = 0.05
    min_points: int = 25
    radius: float = M.VALVE_RADIUS
    radius_tolerance: float = M.VALVE_RADIUS_TOLERANCE
    ring_distance: float = 0.015  # radial inlier distance
    min_ring_points: int = 20
    min_sectors: int = 8  # of 12 (30 deg each)
    max_ring_rms: float = 0.02  # out-of-plane RMS of the ring inliers
    max_inner_fraction: float = 0.5  # points inside 0.3-0.8 R / ring points (spokes only)
    max_axis_tilt: float = math.radians(30.0)
    seed: int = 0


@dataclass(frozen=True)
class ValveDetection:
    """One valve detection (odometry-origin frame).

    Attributes:
        T_valve: 4x4 pose of the ``valve`` target (x = axis into the wall, z up).
        radius: fitted radius of the rim tube's centre line [m].
        cov: 6x6 covariance of ``T_valve``.
        ring_points: inliers of the circle.
    """

    T_valve: np.ndarray
    radius: float
    cov: np.ndarray
    ring_points: int
    info: dict = field(default_factory=dict)


def _basis(n: np.ndarray) -> np.ndarray:
    a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)])


def _centre_line(ring: np.ndarray, centre: np.ndarray, axis: np.ndarray, B: np.ndarray, vp: np.ndarray,
                 origin: np.ndarray, cc: np.ndarray, r: float) -> tuple[np.ndarray, float]:
    """The rim's centre-line circle from the returns on its tube's visible surface: (centre, radius).

    The laser sees the half of the tube facing it, whose mean lies ``VALVE_TUBE * pi / 4`` from the
    tube's centre line toward the sensor, across the tube (perpendicular to the rim's tangent).
    Seen from above (the head is 0.4-0.6 m above the wheel at the valve stance), that offset has a
    radial part that grows at the rim's top and shrinks at its bottom, which raises a circle fitted
    to the surface by ``VALVE_TUBE * pi / 4 * sin(elevation)``: 6-10 mm at the stance, measured
    as the valve target's z bias before this correction. Each return is moved back onto the
    centre line along its own view direction and the circle and depth refitted.
    """
    radial = ring - centre
    radial -= np.outer(radial @ axis, axis)
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    tangent = np.cross(axis, radial)
    view = ring - vp
    view -= tangent * np.einsum("ij,ij->i", view, tangent)[:, None]
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-9)
    line = ring + (M.VALVE_TUBE * math.pi / 4) * view
    cc2, r2 = refine_circle((line - origin) @ B.T, cc, r)
    depth = float(np.mean((line - origin) @ axis))
    return origin + cc2 @ B + depth * axis, float(r2)


def detect_valve(points: np.ndarray, viewpoint: np.ndarray,
                 params: ValveParams = ValveParams()) -> ValveDetection | None:
    """The valve wheel in a cloud, or None (see the module docstring).

    Raises:
        ValueError: points are not an (n, 3) array, or the viewpoint is not finite.
    """
    vp = np.asarray(viewpoint, dtype=float).reshape(3)
    if not np.all(np.isfinite(vp)):
        raise ValueError("viewpoint is not finite")
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {p.shape}")
    keep = np.all(np.isfinite(p), axis=1)
    keep &= np.hypot(p[:, 0] - vp[0], p[:, 1] - vp[1]) <= params.max_range
    keep &= (p[:, 2] >= params.z_band[0]) & (p[:, 2] <= params.z_band[1])
    pts = p[keep]
    if len(pts) < params.min_points:
        return None
    walls = vertical_planes(pts, vp, 0.02, params.wall_min_inliers, 10, seed=params.seed)
    off = np.ones(len(pts), dtype=bool)
    for w in walls:
        off &= np.abs(w.distance(pts)) > params.wall_distance
    rest = pts[off]
    if len(rest) < params.min_points:
        return None
    labels = label_clusters(rest, params.cluster_cell)
    rng = np.random.default_rng(params.seed)
    best: ValveDetection | None = None
    for lab in np.unique(labels[labels >= 0]):
        c = rest[labels == lab]
        if len(c) < params.min_points:
            continue
        ext = np.ptp(c, axis=0)
        size = max(math.hypot(ext[0], ext[1]), ext[2])
        if not (1.4 * params.radius <= size <= 2 * (params.radius + params.radius_tolerance) + 0.15):
            continue
        det = _ring(c, vp, params, rng)
        if det is not None and (best is None or det.ring_points > best.ring_points):
            best = det
    return best


def _ring(c: np.ndarray, vp: np.ndarray, params: ValveParams, rng: np.random.Generator) -> ValveDetection | None:
    origin = c.mean(axis=0)
    _, evecs = np.linalg.eigh(np.cov((c - origin).T))
    n = evecs[:, 0]
    B = _basis(n)
    uv = (c - origin) @ B.T
    got = ransac_circle(uv, params.radius, params.radius_tolerance, params.ring_distance, rng)
    if got is None:
        return None
    cc, r, inl = got
    for _ in range(3):  # circle on the cluster's plane, then plane on the ring alone, circle again
        cc, r = refine_circle(uv[inl], cc, r)
        rad = np.linalg.norm(uv - cc, axis=1)
        inl = np.abs(rad - r) <= params.ring_distance
        if np.count_nonzero(inl) < params.min_ring_points:
            return None
        ring = c[inl]
        rc = ring.mean(axis=0)
        _, ev = np.linalg.eigh(np.cov((ring - rc).T))
        n = ev[:, 0]
        centre = origin + cc @ B
        origin = centre - ((centre - rc) @ n) * n  # the centre, on the ring's plane
        B = _basis(n)
        uv = (c - origin) @ B.T
        cc = np.zeros(2)
    cc, r = refine_circle(uv[inl], cc, r)
    rad = np.linalg.norm(uv - cc, axis=1)
    inl = np.abs(rad - r) <= params.ring_distance
    centroid = origin
    n_ring = int(np.count_nonzero(inl))
    if n_ring < params.min_ring_points or abs(r - params.radius) > params.radius_tolerance:
        return None
    ang = np.arctan2(uv[inl, 1] - cc[1], uv[inl, 0] - cc[0])
    sectors = np.unique(((ang + math.pi) / (2 * math.pi) * 12).astype(int) % 12).size
    if sectors < params.min_sectors:
        return None
    depth = (c[inl] - centroid) @ n
    ring_rms = float(np.sqrt(np.mean(depth ** 2)))
    if ring_rms > params.max_ring_rms:
        return None
    inner = np.count_nonzero((rad > 0.3 * r) & (rad < 0.8 * r))
    if inner > params.max_inner_fraction * n_ring:
        return None
    axis = n if n @ (centroid - vp) > 0 else -n  # into the wall: away from the robot
    if abs(math.asin(max(-1.0, min(1.0, axis[2])))) > params.max_axis_tilt:
        return None
    centre, r_line = _centre_line(c[inl], centroid + cc @ B, axis, B, vp, centroid, cc, r)
    T = M.frame_from_x(axis, centre)
    # Covariance: centre from the circle fit over the ring (sigma / sqrt(n / 2) in the plane),
    # axis from the ring's flatness over its radius.
    res = np.abs(rad[inl] - r)
    s_in = math.hypot(float(np.sqrt(np.mean(res ** 2))) / math.sqrt(n_ring / 2), 0.003)
    s_ax = math.hypot(ring_rms / math.sqrt(n_ring), 0.004)
    s_ang = math.hypot(ring_rms / (r * math.sqrt(n_ring / 2)), 0.005)
    R = T[:3, :3]
    cov = np.zeros((6, 6))
    cov[:3, :3] = R @ np.diag([s_ax ** 2, s_in ** 2, s_in ** 2]) @ R.T
    cov[3, 3] = 0.01 ** 2
    cov[4, 4] = cov[5, 5] = s_ang ** 2
    return ValveDetection(T_valve=T, radius=r_line, cov=cov, ring_points=n_ring,
                          info={"sectors": int(sectors), "ring_rms": ring_rms, "inner": int(inner), "cluster": len(c)})
