"""Geometry shared by the cloud recognisers: vertical-plane RANSAC, clusters, circle fits.

Pure numpy/scipy functions of their inputs and a seed (stepped mode must be reproducible, so no
Open3D RANSAC, which is not; see ``mapping.ransac_plane``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from keizoku.world_model.mapping import fit_plane, voxel_downsample


@dataclass(frozen=True)
class VerticalPlane:
    """A vertical plane ``normal @ p + offset = 0``, normal horizontal and towards the viewpoint.

    ``u`` is the horizontal in-plane axis (``z x normal``); in-plane coordinates of a point are
    ``(u @ p, p[2])``. ``inliers`` counts downsampled points; ``u_range`` their extent along u.
    """

    normal: np.ndarray
    offset: float
    inliers: int
    u_range: tuple[float, float]
    rms: float

    @property
    def u(self) -> np.ndarray:
        return np.array([-self.normal[1], self.normal[0], 0.0])

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [m], positive on the viewpoint's side."""
        return np.asarray(points, dtype=float) @ self.normal + self.offset

    def point(self, u: float, z: float) -> np.ndarray:
        """The plane's point at in-plane coordinates (u, z)."""
        return -self.offset * self.normal + u * self.u + np.array([0.0, 0.0, z])


def _horizontal_normal(n: np.ndarray, d: float, viewpoint: np.ndarray) -> tuple[np.ndarray, float]:
    """Make a near-vertical plane exactly vertical and orient it towards the viewpoint."""
    c = -d * n  # a point of the plane
    h = np.array([n[0], n[1], 0.0])
    h /= np.linalg.norm(h)
    dd = -float(h @ c)
    if h @ viewpoint + dd < 0:
        h, dd = -h, -dd
    return h, dd


def vertical_planes(points: np.ndarray, viewpoint: np.ndarray, distance: float = 0.02, min_inliers: int = 60,
                    max_planes: int = 8, hypotheses: int = 300, downsample: float = 0.05,
                    seed: int = 0) -> list[VerticalPlane]:
    """Vertical planes in a cloud by iterated two-point RANSAC (two points fix a vertical plane).

    Each round draws ``hypotheses`` point pairs (the second within the first's 0.5 m grid cell, so
    small planes such as a door are hit too), keeps the plane with most inliers within
    ``distance``, refits it by least squares (forced vertical) and removes its inliers.

    Returns:
        Planes, largest first, each with at least ``min_inliers`` downsampled points.
    """
    pts = voxel_downsample(np.asarray(points, dtype=float), downsample) if downsample > 0 else np.asarray(points, float)
    rng = np.random.default_rng(seed)
    vp = np.asarray(viewpoint, dtype=float)
    out: list[VerticalPlane] = []
    rest = pts
    for _ in range(max_planes):
        n = len(rest)
        if n < min_inliers:
            break
        cell = np.floor(rest[:, :2] / 0.5).astype(np.int64)
        key = cell[:, 0] * 1_000_003 + cell[:, 1]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        starts = np.r_[0, np.flatnonzero(ks[1:] != ks[:-1]) + 1]
        sizes = np.diff(np.r_[starts, n])
        group = np.repeat(np.arange(starts.size), sizes)
        pos = np.empty(n, dtype=np.int64)
        pos[order] = np.arange(n)
        first = rng.integers(0, n, hypotheses)
        g = group[pos[first]]
        second = order[starts[g] + (rng.random(hypotheses) * sizes[g]).astype(np.int64)]
        dxy = rest[second, :2] - rest[first, :2]
        length = np.hypot(dxy[:, 0], dxy[:, 1])
        ok = length > 0.08
        if not ok.any():
            break
        nrm = np.stack([-dxy[ok, 1], dxy[ok, 0], np.zeros(ok.sum())], axis=1) / length[ok, None]
        off = -np.einsum("ij,ij->i", nrm, rest[first[ok]])
        sample = rest if n <= 4000 else rest[rng.choice(n, 4000, replace=False)]
        score = np.count_nonzero(np.abs(sample[:, :2] @ nrm[:, :2].T + off) <= distance, axis=0)
        best = int(np.argmax(score))
        h, dd = nrm[best], float(off[best])
        inl = np.abs(rest @ h + dd) <= distance
        if np.count_nonzero(inl) < min_inliers:
            break
        fn, fd, _ = fit_plane(rest[inl])
        if abs(fn[2]) > 0.1:  # least squares tilted it: keep the RANSAC plane
            fn, fd = h, dd
        h, dd = _horizontal_normal(fn, fd, vp)
        inl = np.abs(rest @ h + dd) <= distance
        plane_pts, rest = rest[inl], rest[~inl]
        if len(plane_pts) < min_inliers:
            continue
        u = np.array([-h[1], h[0], 0.0])
        uu = plane_pts @ u
        res = plane_pts @ h + dd
        out.append(VerticalPlane(h, dd, len(plane_pts), (float(uu.min()), float(uu.max())),
                                 float(math.sqrt(np.mean(res * res)))))
    out.sort(key=lambda p: -p.inliers)
    return out


def refit_vertical(points: np.ndarray, viewpoint: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares vertical plane through points: (horizontal unit normal to the viewpoint, offset, rms)."""
    p = np.asarray(points, dtype=float)
    c = p.mean(axis=0)
    d2 = p[:, :2] - c[:2]
    evals, evecs = np.linalg.eigh(d2.T @ d2 / len(p))
    n2 = evecs[:, 0]
    n = np.array([n2[0], n2[1], 0.0])
    d = -float(n @ c)
    if n @ viewpoint + d < 0:
        n, d = -n, -d
    return n, d, float(math.sqrt(max(evals[0], 0.0)))


def label_clusters(points: np.ndarray, cell: float) -> np.ndarray:
    """Connected-component label of each point on a ``cell`` grid (26-connected), -1 for none."""
    from scipy import ndimage

    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    ijk = np.floor((points - points.min(axis=0)) / cell).astype(np.int64)
    shape = tuple(int(v) + 1 for v in ijk.max(axis=0))
    if int(np.prod(shape)) > 40_000_000:
        raise ValueError(f"cluster grid {shape} too large; crop the cloud first")
    grid = np.zeros(shape, dtype=bool)
    grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    labels, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    return labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]].astype(np.int64) - 1


def fit_circle(uv: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) least-squares circle through 2-D points: (centre, radius)."""
    A = np.c_[2 * uv, np.ones(len(uv))]
    b = (uv * uv).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    r = math.sqrt(max(sol[2] + c @ c, 0.0))
    return c, r


def refine_circle(uv: np.ndarray, centre: np.ndarray, radius: float, iterations: int = 10) -> tuple[np.ndarray, float]:
    """Geometric circle fit (Gauss-Newton on radial residuals) from an initial guess."""
    c, r = np.array(centre, dtype=float), float(radius)
    for _ in range(iterations):
        d = uv - c
        rho = np.linalg.norm(d, axis=1)
        rho = np.maximum(rho, 1e-9)
        res = rho - r
        J = np.c_[-d / rho[:, None], -np.ones(len(uv))]
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c += step[:2]
        r += step[2]
        if np.abs(step).max() < 1e-6:
            break
    return c, r


def ransac_circle(uv: np.ndarray, radius: float, tolerance: float, distance: float, rng: np.random.Generator,
                  hypotheses: int = 300) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Circle of radius ``radius +- tolerance`` with most points within ``distance`` of it.

    Returns:
        (centre, radius, inlier mask) or None.
    """
    n = len(uv)
    if n < 3:
        return None
    idx = rng.integers(0, n, (hypotheses, 3))
    a, b, c = uv[idx[:, 0]], uv[idx[:, 1]], uv[idx[:, 2]]
    # Circumcentre of each triple.
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    ok = np.abs(d) > 1e-9
    if not ok.any():
        return None
    a, b, c, d = a[ok], b[ok], c[ok], d[ok]
    a2, b2, c2 = (a * a).sum(1), (b * b).sum(1), (c * c).sum(1)
    ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
    uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    centres = np.stack([ux, uy], axis=1)
    radii = np.linalg.norm(a - centres, axis=1)
    good = np.abs(radii - radius) <= tolerance
    if not good.any():
        return None
    centres, radii = centres[good], radii[good]
    dist = np.abs(np.linalg.norm(uv[None, :, :] - centres[:, None, :], axis=2) - radii[:, None])
    score = np.count_nonzero(dist <= distance, axis=1)
    best = int(np.argmax(score))
    return centres[best], float(radii[best]), dist[best] <= distance
