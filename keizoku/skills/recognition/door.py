"""The door and its lever handle from the accumulated cloud (thesis ch. 6 §3.4: "recognise the door
knob", here a lever handle).

:func:`detect_door` is a pure function of a cloud (odometry-origin frame), the viewpoint and its
parameters. Steps:

1. **Crop** to ``max_range`` around the viewpoint and the height band of a door (floor, ceiling out).
2. **Vertical planes** (:func:`~keizoku.skills.recognition.geometry.vertical_planes`): the walls
   and, when the door is recessed or proud of its wall by more than the inlier distance (this
   scene's door is 8 cm behind the wall's near face), the door slab as a plane of its own.
3. **Handle**: on each plane, the points ``handle_band`` in front of it (towards the robot) at
   handle height, clustered; a lever is a short horizontal bar (``lever_length`` along the plane,
   thin in height) standing ``HANDLE_STANDOFF`` off a flat surface.
4. **Door plane**: refit on the surface around the handle (forced vertical); its normal, away
   from the robot, is the push direction (target x).
5. **Door slab**: the run of door-plane points along the plane at door height that contains the
   handle must be a door's width (``width_range``); the hinge is at its far end from the handle
   (the lever's free end points at it, and the handle sits ``HANDLE_FROM_EDGE`` from the latch edge).
6. **Lever axis**: the lever bar's extent along the door, less half the lever's length (model),
   gives the spindle; its height is the bar's median height. The target origin is where the
   spindle meets the door's near face (the lever is ``HANDLE_STANDOFF`` in front of it, toward
   the robot); the hinge target is ``HANDLE_TO_HINGE`` along the door (model) on the door's far
   face.

A coplanar door (no step between door and wall) fails step 5 (its run is the whole wall): it is
not recognised; the lever alone does not say which side the hinge is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from keizoku.skills.recognition import models as M
from keizoku.skills.recognition.geometry import (
    VerticalPlane,
    label_clusters,
    refit_vertical,
    vertical_planes,
)


@dataclass(frozen=True)
class DoorParams:
    """Tuning of :func:`detect_door` (lengths in metres)."""

    max_range: float = 5.0  # horizontal distance from the viewpoint
    z_band: tuple[float, float] = (0.15, 2.2)
    plane_distance: float = 0.02
    plane_min_inliers: int = 40  # downsampled (5 cm) points
    max_planes: int = 8
    handle_band: tuple[float, float] = (0.03, 0.09)  # in front of the door plane
    handle_z: tuple[float, float] = M.HANDLE_HEIGHT_RANGE
    lever_u_extent: tuple[float, float] = (0.06, 0.20)
    lever_z_extent: float = 0.08
    lever_min_points: int = 6
    surface_min_points: int = 40  # door-plane points behind and around the handle
    width_range: tuple[float, float] = (0.70, 1.10)
    edge_min: float = 0.08  # lever bar centre to the nearer (latch) slab edge: 0.135 m + gaps
    edge_max: float = 0.30
    max_neighbours: float = 0.3  # points at the lever's standoff above/below it, per lever point
    bin: float = 0.05  # slab run histogram bin
    reveal_band: tuple[float, float] = (0.015, 0.065)  # the reveal's points in front of the door face
    reveal_min_points: int = 20
    seed: int = 0


@dataclass(frozen=True)
class DoorDetection:
    """One door detection (odometry-origin frame).

    Attributes:
        T_door: 4x4 pose of the ``door`` target (see ``models``).
        T_hinge: 4x4 pose of the ``door_hinge`` target.
        cov: 6x6 covariance of ``T_door`` (x y z roll pitch yaw).
        width: measured door-slab width [m].
        lever_points: points on the lever bar.
        surface_points: door-plane points used for the normal.
        hinge_side: +1 if the hinge lies along +u of the door plane (u = z x normal-to-robot).
    """

    T_door: np.ndarray
    T_hinge: np.ndarray
    cov: np.ndarray
    width: float
    lever_points: int
    surface_points: int
    hinge_side: int
    info: dict = field(default_factory=dict)


def _crop(points: np.ndarray, viewpoint: np.ndarray, max_range: float, z_band: tuple[float, float]) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {p.shape}")
    keep = np.all(np.isfinite(p), axis=1)
    keep &= np.hypot(p[:, 0] - viewpoint[0], p[:, 1] - viewpoint[1]) <= max_range
    keep &= (p[:, 2] >= z_band[0]) & (p[:, 2] <= z_band[1])
    return p[keep]


def _runs(occupied: np.ndarray, start: int, gap: int = 1) -> tuple[int, int]:
    """Index range [lo, hi] of the occupied run through ``start`` (gaps up to ``gap`` bins bridged)."""
    n = len(occupied)
    lo = hi = start
    miss = 0
    i = start - 1
    while i >= 0:
        if occupied[i]:
            lo, miss = i, 0
        else:
            miss += 1
            if miss > gap:
                break
        i -= 1
    miss = 0
    i = start + 1
    while i < n:
        if occupied[i]:
            hi, miss = i, 0
        else:
            miss += 1
            if miss > gap:
                break
        i += 1
    return lo, hi


def detect_door(points: np.ndarray, viewpoint: np.ndarray, params: DoorParams = DoorParams()) -> DoorDetection | None:
    """The door with its lever handle in a cloud, or None (see the module docstring).

    Args:
        points: (n, 3) cloud (voxel centroids), odometry-origin frame.
        viewpoint: (3,) the robot's position in the same frame (normals face it; the push
            direction points away from it).
        params: tuning.

    Raises:
        ValueError: points are not an (n, 3) array.
    """
    vp = np.asarray(viewpoint, dtype=float).reshape(3)
    if not np.all(np.isfinite(vp)):
        raise ValueError("viewpoint is not finite")
    pts = _crop(points, vp, params.max_range, params.z_band)
    if len(pts) < 100:
        return None
    planes = vertical_planes(pts, vp, params.plane_distance, params.plane_min_inliers, params.max_planes,
                             seed=params.seed)
    if not planes:
        return None
    best: DoorDetection | None = None
    for plane in planes:
        det = _door_on_plane(pts, vp, plane, plane.distance(pts), params)
        if det is not None and (best is None or det.lever_points > best.lever_points):
            best = det
    return best


def _door_on_plane(pts: np.ndarray, vp: np.ndarray, plane: VerticalPlane, d: np.ndarray,
                   params: DoorParams) -> DoorDetection | None:
    u = pts @ plane.u
    z = pts[:, 2]
    lo, hi = params.handle_band
    cand = (d > lo) & (d < hi) & (z >= params.handle_z[0]) & (z <= params.handle_z[1])
    cand &= (u >= plane.u_range[0] - 0.1) & (u <= plane.u_range[1] + 0.1)
    idx = np.flatnonzero(cand)
    if len(idx) < params.lever_min_points:
        return None
    labels = label_clusters(pts[idx], 0.04)
    best = None
    for lab in np.unique(labels[labels >= 0]):
        c = idx[labels == lab]
        if len(c) < params.lever_min_points:
            continue
        cu, cz = u[c], z[c]
        eu, ez = float(np.ptp(cu)), float(np.ptp(cz))
        if not (params.lever_u_extent[0] <= eu <= params.lever_u_extent[1]) or ez > params.lever_z_extent:
            continue
        det = _door_from_lever(pts, vp, plane, u, d, c, params)
        if det is not None and (best is None or det.lever_points > best.lever_points):
            best = det
    return best


def _door_from_lever(pts: np.ndarray, vp: np.ndarray, plane: VerticalPlane, u: np.ndarray, d: np.ndarray,
                     lever: np.ndarray, params: DoorParams) -> DoorDetection | None:
    z = pts[:, 2]
    um = float(np.median(u[lever]))
    zm = float(np.median(z[lever]))
    # The door surface around the handle: its plane gives the normal (push direction).
    around = (np.abs(d) <= params.plane_distance) & (np.abs(u - um) <= 0.45) & (z >= 0.3) & (z <= 1.9)
    if np.count_nonzero(around) < params.surface_min_points:
        return None
    n, off, rms = refit_vertical(pts[around], vp)
    local = VerticalPlane(n, off, int(np.count_nonzero(around)), plane.u_range, rms)
    dl = local.distance(pts)
    ul = pts @ local.u
    on = np.abs(dl) <= params.plane_distance
    # Lever bar points against the refit plane.
    bar = lever[(dl[lever] > params.handle_band[0]) & (dl[lever] < params.handle_band[1])]
    if len(bar) < params.lever_min_points:
        return None
    a, b = float(ul[bar].min()), float(ul[bar].max())
    # The door slab's run along the plane at door height, through the handle.
    band = on & (z >= 0.3) & (z <= 1.9)
    lo_u, hi_u = (a + b) / 2 - 1.5, (a + b) / 2 + 1.5
    sel = band & (ul >= lo_u) & (ul < hi_u)
    nb = int(round((hi_u - lo_u) / params.bin))
    hist = np.bincount(((ul[sel] - lo_u) / params.bin).astype(np.int64).clip(0, nb - 1), minlength=nb)
    start = int(((a + b) / 2 - lo_u) / params.bin)
    occupied = hist >= 2
    occupied[start] = True  # the handle shadows the door behind it
    r0, r1 = _runs(occupied, start, gap=1)
    e0, e1 = lo_u + r0 * params.bin, lo_u + (r1 + 1) * params.bin
    width = e1 - e0
    if not (params.width_range[0] <= width <= params.width_range[1]):
        return None
    mid = (a + b) / 2
    side = 1 if (e1 - mid) > (mid - e0) else -1
    if not (params.edge_min <= min(e1 - mid, mid - e0) <= params.edge_max):
        return None
    # A lever stands alone off the door: nothing else at its standoff just above or below it
    # (a strip of a wall or frame in the band has neighbours there; the opening's reveal lies
    # beside the lever, ~0.1 m beyond its axis, outside this window).
    standoff = (dl > params.handle_band[0]) & (dl < params.handle_band[1])
    box = standoff & (ul >= a - 0.03) & (ul <= b + 0.03) & (np.abs(z - zm) <= 0.25) & (np.abs(z - zm) > 0.05)
    if np.count_nonzero(box) > params.max_neighbours * len(bar):
        return None
    # Lever axis: the bar spans the lever's length from the spindle towards the hinge.
    u_lever = mid - side * M.HANDLE_LEVER_LENGTH / 2
    z_axis = float(np.median(z[bar]))
    # Along the door the spindle lies anywhere the bar's known span allows around the points seen:
    # uniform over the slack between the bar's length (with its end caps) and the extent seen.
    slack = max(M.HANDLE_LEVER_LENGTH + 2 * M.HANDLE_LEVER_RADIUS - (b - a), 0.0)
    s_lever = slack / 2 / math.sqrt(3) + 0.006
    # The opening's latch-side reveal (the wall's side face beside a recessed door), sampled by
    # every laser line over its height: the door model puts the spindle HANDLE_FROM_REVEAL from it.
    latch = e0 if side == 1 else e1
    rev = ((dl > params.reveal_band[0]) & (dl < params.reveal_band[1]) & (np.abs(ul - latch) < 0.08)
           & (z >= 0.3) & (z <= 1.9) & (np.abs(z - z_axis) > 0.06))
    u_reveal = math.nan
    if np.count_nonzero(rev) >= params.reveal_min_points:
        u_reveal = float(np.median(ul[rev])) + side * M.HANDLE_FROM_REVEAL
    if math.isfinite(u_reveal) and abs(u_reveal - u_lever) <= 2.5 * s_lever + 0.01:
        s_rev = 0.006
        w_l, w_r = 1 / s_lever ** 2, 1 / s_rev ** 2
        u_axis = (w_l * u_lever + w_r * u_reveal) / (w_l + w_r)
        s_u = 1 / math.sqrt(w_l + w_r)
    else:  # no reveal (a flush door) or one that does not fit the model: the lever alone
        u_axis, s_u = u_lever, s_lever
    push = -local.normal
    origin = local.point(u_axis, z_axis)  # on the door's near face (the lever stands off it)
    T_door = M.frame_from_x(push, origin)
    hinge = local.point(u_axis + side * M.HANDLE_TO_HINGE, z_axis) - local.normal * M.DOOR_THICKNESS
    T_hinge = M.frame_from_x(push, hinge)
    # Covariance (target frame x = push, y along the door, z up): the lever's extent along the
    # door is the weakest (sparse laser lines across a 12 cm bar), the plane the strongest.
    n_surf = int(np.count_nonzero(around))
    spread = float(np.std(ul[around])) + 1e-3
    s_yaw = math.hypot(rms / (spread * math.sqrt(n_surf)), 0.003)
    cov_local = np.diag([0.01 ** 2, s_u ** 2, 0.008 ** 2])
    R = T_door[:3, :3]
    cov = np.zeros((6, 6))
    cov[:3, :3] = R @ cov_local @ R.T
    cov[3, 3] = cov[4, 4] = 0.01 ** 2
    cov[5, 5] = s_yaw ** 2
    return DoorDetection(T_door=T_door, T_hinge=T_hinge, cov=cov, width=float(width), lever_points=len(bar),
                         surface_points=n_surf, hinge_side=side,
                         info={"plane_rms": rms, "lever_u": (a, b), "slab": (e0, e1), "zm": zm, "u_lever": u_lever,
                               "u_reveal": u_reveal, "reveal_points": int(np.count_nonzero(rev)), "s_u": s_u})
