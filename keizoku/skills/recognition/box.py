"""The checkerboard box from the head camera: corners + PnP, checked against depth (thesis ch. 6
§2.6: "the box is detected through a checkerboard attached to it").

:func:`detect_box` is a pure function of one colour image, its depth image, the intrinsics and
the camera pose in the reference (map) frame. Steps:

1. **Corners**: ``cv2.findChessboardCorners`` (+ ``cornerSubPix``) for the 6 x 4 inner corners of a box board
   (``models.BOARD_INNER``); a board found is painted out and the search repeated, so both the
   front and the top board are found in one image.
2. **PnP**: ``cv2.solvePnP`` (iterative, refined) of the board model's corners; rejected when the
   reprojection RMS exceeds ``max_reprojection_px``.
3. **Which face, which way round**: both boards look alike and each is symmetric under a half
   turn (OpenCV's corner order may come either way). The face is the one whose outward normal
   agrees with the board's measured normal (the top board's is vertical, the front's horizontal,
   for a box standing upright); for the front board the half turn is fixed by the box's z
   pointing up; for the top board by ``prior_yaw`` when given (the fused estimate), else by the
   front face facing the camera.
4. **Depth check**: the board corners' depth from PnP against the depth image (median of a 5 x 5
   window of valid pixels at each corner): rejected when the median disagreement exceeds
   ``depth_tolerance`` or too few corners have depth.

Bad input (wrong shapes, a non-uint8 or non-finite colour image, non-finite intrinsics or pose)
raises ``ValueError`` with a one-line reason; NaN depth pixels are "no depth", as the robot
reports them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from keizoku.skills.recognition import models as M


@dataclass(frozen=True)
class BoxParams:
    """Tuning of :func:`detect_box`."""

    max_boards: int = 2
    max_reprojection_px: float = 1.5
    depth_tolerance: float = 0.03  # m
    depth_window: int = 2  # half-size of the depth window at a corner [px]
    min_depth_fraction: float = 0.5  # of the corners
    max_range: float = 4.0  # m, boards farther away are too small to trust
    upright_tolerance: float = math.radians(30.0)  # board normal vs the face's expected direction


@dataclass(frozen=True)
class BoxDetection:
    """One board seen (reference frame of ``T_ref_cam``).

    Attributes:
        T_box: 4x4 box body pose.
        face: which board ("front" or "top").
        T_cam_board: 4x4 board pose in the camera (OpenCV optical) frame.
        reprojection_px: RMS reprojection error.
        depth_error: median |PnP depth - depth image| over the corners with depth [m].
        distance: camera to board centre [m].
    """

    T_box: np.ndarray
    face: str
    T_cam_board: np.ndarray
    reprojection_px: float
    depth_error: float
    distance: float
    info: dict = field(default_factory=dict)


def _check_inputs(rgb, depth, K, T_ref_cam) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
    img = np.asarray(rgb)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got {img.shape}")
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.number) or not np.all(np.isfinite(img)):
            raise ValueError("image has non-finite pixels")
        raise ValueError(f"image must be uint8, got {img.dtype}")
    Kf = np.asarray(K, dtype=float)
    if Kf.shape != (3, 3) or not np.all(np.isfinite(Kf)) or Kf[0, 0] <= 0 or Kf[1, 1] <= 0:
        raise ValueError("intrinsics K must be a finite 3x3 pinhole matrix")
    T = np.asarray(T_ref_cam, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("camera pose must be a finite 4x4 transform")
    D = None
    if depth is not None:
        D = np.asarray(depth, dtype=np.float32)
        if D.shape != img.shape[:2]:
            raise ValueError(f"depth {D.shape} does not match the image {img.shape[:2]}")
    return img, D, Kf, T


def _depth_at(D: np.ndarray, uv: np.ndarray, w: int) -> np.ndarray:
    h, wd = D.shape
    out = np.full(len(uv), np.nan)
    for k, (u, v) in enumerate(np.round(uv).astype(int)):
        if 0 <= u < wd and 0 <= v < h:
            patch = D[max(0, v - w):v + w + 1, max(0, u - w):u + w + 1]
            good = patch[np.isfinite(patch)]
            if good.size:
                out[k] = float(np.median(good))
    return out


def _hypotheses(T_cam_board: np.ndarray, T_ref_cam: np.ndarray, prior_yaw: float | None,
                tol: float) -> list[tuple[str, np.ndarray]]:
    """(face, T_ref_box) candidates for one board pose, best first (see the module docstring)."""
    up = np.array([0.0, 0.0, 1.0])
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # the board's half turn about its normal
    out = []
    for face, R_bb, _ in M.BOARD_FACES:
        T_box_board = M.board_in_box(face)
        expected = R_bb[:, 2]  # the face normal in the box frame; the box is upright
        for T_cb in (T_cam_board, T_cam_board @ flip):
            T_ref_box = T_ref_cam @ T_cb @ np.linalg.inv(T_box_board)
            zb = T_ref_box[:3, 2]
            if math.acos(max(-1.0, min(1.0, float(zb @ up)))) > tol:
                continue
            normal_ref = T_ref_cam[:3, :3] @ T_cb[:3, 2]
            if math.acos(max(-1.0, min(1.0, float(normal_ref @ (T_ref_box[:3, :3] @ expected))))) > tol:
                continue
            out.append((face, T_ref_box))
    if len(out) <= 1:
        return out

    def cost(item):
        T = item[1]
        yaw = math.atan2(T[1, 0], T[0, 0])
        if prior_yaw is not None:
            return abs((yaw - prior_yaw + math.pi) % (2 * math.pi) - math.pi)
        # The front face (box -y) towards the camera.
        to_cam = T_ref_cam[:3, 3] - T[:3, 3]
        return float(T[:3, 1] @ to_cam)

    return sorted(out, key=cost)


def detect_box(rgb: np.ndarray, depth: np.ndarray | None, K: np.ndarray, T_ref_cam: np.ndarray,
               prior_yaw: float | None = None, params: BoxParams = BoxParams()) -> list[BoxDetection]:
    """Box detections from one image: one per board found that passes the checks (maybe none).

    Args:
        rgb: (H, W, 3) uint8 colour image.
        depth: (H, W) depth along the optical axis [m], NaN where invalid (None: no depth check,
            every board is rejected - the check is not optional).
        K: 3x3 intrinsics.
        T_ref_cam: 4x4 pose of the optical camera frame (OpenCV: z forward, x right, y down) in
            the reference frame the box is wanted in.
        prior_yaw: the box's yaw in the reference frame if already known (resolves the top
            board's half turn).
        params: tuning.

    Raises:
        ValueError: malformed input (see the module docstring).
    """
    img, D, Kf, T_rc = _check_inputs(rgb, depth, K, T_ref_cam)
    gray = img if img.ndim == 2 else cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
    gray = gray.copy()
    obj = M.board_corners()
    pattern = M.BOARD_INNER
    out: list[BoxDetection] = []
    for _ in range(params.max_boards):
        found, corners = cv2.findChessboardCorners(
            gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
        if not found or corners is None:
            break
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01))
        c2 = corners.reshape(-1, 2).astype(np.float64)
        # Paint the board out (its hull grown by about a square) before searching again.
        hull = cv2.convexHull(c2.astype(np.float32))
        centre = c2.mean(axis=0)
        grow = 1.0 + 2.2 / max(pattern)
        cv2.fillConvexPoly(gray, ((hull.reshape(-1, 2) - centre) * grow + centre).astype(np.int32), 128)
        det = _solve(c2, obj, Kf, D, T_rc, prior_yaw, params)
        if det is not None:
            out.append(det)
    return out


def _pnp(obj: np.ndarray, c2: np.ndarray, K: np.ndarray):
    ok, rvec, tvec = cv2.solvePnP(obj, c2, K, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    return cv2.solvePnPRefineLM(obj, c2, K, None, rvec, tvec)


def _solve(c2: np.ndarray, obj: np.ndarray, K: np.ndarray, D: np.ndarray | None, T_rc: np.ndarray,
           prior_yaw: float | None, params: BoxParams) -> BoxDetection | None:
    got = _pnp(obj, c2, K)
    if got is None:
        return None
    rvec, tvec = got
    normal = cv2.Rodrigues(rvec)[0][:, 2]
    if normal @ tvec.ravel() > 0:
        # The board's normal points away from the camera: OpenCV ordered the corners mirrored
        # (either start along the short side); reverse the rows and solve again.
        cols, rows = M.BOARD_INNER
        c2 = c2.reshape(rows, cols, 2)[::-1].reshape(-1, 2).copy()
        got = _pnp(obj, c2, K)
        if got is None:
            return None
        rvec, tvec = got
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - c2) ** 2, axis=1))))
    if rms > params.max_reprojection_px:
        return None
    T_cb = np.eye(4)
    T_cb[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cb[:3, 3] = tvec.ravel()
    dist = float(np.linalg.norm(tvec))
    if dist > params.max_range:
        return None
    if D is None:
        return None
    z_pnp = (obj @ T_cb[:3, :3].T + T_cb[:3, 3])[:, 2]
    z_img = _depth_at(D, c2, params.depth_window)
    good = np.isfinite(z_img)
    if np.count_nonzero(good) < params.min_depth_fraction * len(obj):
        return None
    derr = float(np.median(np.abs(z_img[good] - z_pnp[good])))
    if derr > params.depth_tolerance:
        return None
    hyps = _hypotheses(T_cb, T_rc, prior_yaw, params.upright_tolerance)
    if not hyps:
        return None
    face, T_box = hyps[0]
    return BoxDetection(T_box=T_box, face=face, T_cam_board=T_cb, reprojection_px=rms, depth_error=derr,
                        distance=dist, info={"hypotheses": len(hyps), "depth_corners": int(np.count_nonzero(good))})
