"""Visual odometry from the head camera's colour + stereo-depth images (thesis Sec. 4.3.1), OpenCV.

The thesis used libviso2-style stereo VO: bucketed features, RANSAC against outliers, no dense
reconstruction. Here, on the simulated MultiSense head (colour image + a stereo-like depth image):

1. **Features:** FAST corners (threshold 12) bucketed over an 8 x 6 grid, at most 10 per bucket,
   strongest first, so the features spread over the image (the thesis's bucketing, Sec. 3).
2. **Depth:** each keyframe feature is back-projected with the depth image; features with NaN
   depth, out of the stereo range, or on a depth edge (a 5 x 5 neighbourhood spanning more than
   ``depth_edge`` of the depth) are rejected: their depth is a blend of two surfaces.
3. **Tracking:** pyramidal Lucas-Kanade from frame to frame with a forward-backward check.
4. **Pose:** keyframe-based: the keyframe's 3-D points against their tracked 2-D positions in the
   current frame, ``solvePnPRansac`` (SQPnP minimal solver) then ``solvePnPRefineLM`` on the
   inliers. A new keyframe is taken when too few inliers remain; standing still, the pose is
   measured against the same keyframe and does not drift.
5. **Covariance:** from the refined solution's reprojection Jacobian, ``sigma^2 (J^T J)^-1`` with
   ``sigma^2`` the residual variance, mapped to the base pose numerically; each keyframe link adds
   its relative covariance to the chain. Table 4.1's VO column sets a floor per frame of motion.
6. **Base pose** (Eq. 4.1): ``H_base = H_cam (T_cam_base)^-1`` with ``T_cam_base`` the
   ``head_camera_optical`` frame relative to ``base_link`` from Pinocchio forward kinematics on the
   measured joint angles (the neck and waist move the camera relative to the pelvis).

Failures (too few features, tracking loss, RANSAC failure) are returned as such in ``VOResult``.
After a failure the chain restarts on the current frame from the last pose carried forward by an
optional motion prior (the gait's increment), and that link's covariance is inflated to say so.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from keizoku.robot.description import URDF_PATH
from keizoku.world_model.localization.motion_models import TABLE_4_1_VO, matrix_to_pose, pose_diff

CAMERA_FRAME = "head_camera_optical"
BASE_FRAME = "base_link"


class HeadKinematics:
    """Forward kinematics of sensor frames relative to ``base_link`` on the measured joints (Pinocchio).

    Args:
        joint_names: order of the joint arrays that will be passed in (``SensorFrame.joint_names``).
        frames: frame names to precompute.
    """

    def __init__(self, joint_names: tuple[str, ...], frames: tuple[str, ...] = (CAMERA_FRAME, "head_lidar")):
        import pinocchio as pin

        self._pin = pin
        self.model = pin.buildModelFromUrdf(str(URDF_PATH))  # fixed base: the root is base_link
        self.data = self.model.createData()
        self._idx = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in joint_names])
        self._frame_id = {f: self.model.getFrameId(f) for f in frames + (BASE_FRAME,)}
        self._q = np.zeros(self.model.nq)

    def transforms(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """4x4 ``base_link <- frame`` for every configured frame at joint angles ``q``."""
        pin = self._pin
        self._q[self._idx] = q
        pin.forwardKinematics(self.model, self.data, self._q)
        out = {}
        T_base = None
        for name, fid in self._frame_id.items():
            pin.updateFramePlacement(self.model, self.data, fid)
            out[name] = self.data.oMf[fid].homogeneous.copy()
        T_base = out.pop(BASE_FRAME)
        if not np.allclose(T_base, np.eye(4)):
            Ti = np.linalg.inv(T_base)
            out = {k: Ti @ v for k, v in out.items()}
        return out


@dataclass(frozen=True)
class VOParams:
    fast_threshold: int = 12
    buckets: tuple[int, int] = (8, 6)  # columns x rows
    per_bucket: int = 10
    border: int = 12  # px kept clear of the image edge
    klt_window: int = 21
    klt_levels: int = 3
    fb_max_error: float = 1.0  # px, forward-backward consistency
    depth_edge: float = 0.05  # relative depth span over a 5 x 5 patch that marks an edge
    min_features: int = 30  # fewer trackable features than this is a failure
    min_inliers: int = 15  # fewer RANSAC inliers than this is a failure
    keyframe_inliers: int = 120  # take a new keyframe below this many inliers ...
    keyframe_ratio: float = 0.5  # ... or below this fraction of the keyframe's features
    ransac_reprojection: float = 2.0  # px
    ransac_iterations: int = 100
    ransac_confidence: float = 0.999
    pixel_sigma_floor: float = 0.3  # px: the residual sigma never taken below this
    frame_dt: float = 0.1  # s, camera period (for the Table 4.1 floor)
    floor_sigma: tuple[float, ...] = TABLE_4_1_VO.sigma  # per-second velocity error floor, local frame
    floor_fraction: float = 0.1  # of the Table 4.1 VO sigma, per frame of motion
    failure_sigma: tuple[float, ...] = (0.05, 0.05, 0.05, 0.02, 0.02, 0.05)  # link sigma after a failure


@dataclass(frozen=True)
class VOResult:
    """One frame's outcome. ``ok`` False means no measurement this frame; ``status`` says why."""

    stamp: float
    ok: bool
    status: str  # "init" | "tracked" | "keyframe" | "few_features" | "tracking_lost" | "ransac_failed"
    pose: np.ndarray  # (6,) base pose, raw VO chain (odometry frame of the VO's initial pose)
    cov: np.ndarray  # (6, 6) chain covariance of ``pose``: keyframe's chain covariance + ``cov_link``
    T_odom_cam: np.ndarray  # 4x4 camera pose
    cov_link: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))  # this frame vs its keyframe
    n_features: int = 0
    n_tracked: int = 0
    n_inliers: int = 0
    reprojection_rms: float = float("nan")
    new_keyframe: bool = False
    seconds: float = 0.0


def bucketed_fast(gray: np.ndarray, params: VOParams, detector=None) -> np.ndarray:
    """FAST corners, at most ``per_bucket`` strongest in each of the grid's buckets: ``(n, 2)`` float32."""
    det = detector or cv2.FastFeatureDetector_create(threshold=params.fast_threshold, nonmaxSuppression=True)
    kps = det.detect(gray, None)
    if not kps:
        return np.zeros((0, 2), np.float32)
    pts = np.array([k.pt for k in kps], np.float32)
    resp = np.array([k.response for k in kps], np.float32)
    h, w = gray.shape[:2]
    b = params.border
    keep = (pts[:, 0] >= b) & (pts[:, 0] < w - b) & (pts[:, 1] >= b) & (pts[:, 1] < h - b)
    pts, resp = pts[keep], resp[keep]
    if pts.shape[0] == 0:
        return pts
    bx, by = params.buckets
    bucket = (np.minimum((pts[:, 1] * by / h).astype(int), by - 1) * bx
              + np.minimum((pts[:, 0] * bx / w).astype(int), bx - 1))
    order = np.lexsort((-resp, bucket))  # by bucket, strongest first
    sb = bucket[order]
    start = np.r_[0, np.flatnonzero(np.diff(sb)) + 1]
    rank = np.arange(sb.size) - np.repeat(start, np.diff(np.r_[start, sb.size]))
    return pts[order[rank < params.per_bucket]]


def depth_at(depth: np.ndarray, pts: np.ndarray, depth_range: tuple[float, float], edge: float) -> np.ndarray:
    """Depth [m] at integer pixels of ``pts``; NaN where invalid, out of range or on a depth edge."""
    h, w = depth.shape
    u = np.clip(np.rint(pts[:, 0]).astype(int), 2, w - 3)
    v = np.clip(np.rint(pts[:, 1]).astype(int), 2, h - 3)
    off = np.arange(-2, 3)
    patch = depth[(v[:, None, None] + off[None, :, None]), (u[:, None, None] + off[None, None, :])].reshape(-1, 25)
    with np.errstate(invalid="ignore"):
        # The stereo noise is independent per pixel: the patch mean (5x5, no edge in it) is a
        # five times less noisy depth than the centre pixel, and equal to it on a plane.
        z = patch.astype(float).mean(axis=1)
        bad = np.isnan(patch).any(axis=1)
        span = np.nanmax(np.where(np.isnan(patch), -np.inf, patch), axis=1) - np.nanmin(
            np.where(np.isnan(patch), np.inf, patch), axis=1)
        bad |= span > edge * z
        bad |= (z < depth_range[0]) | (z > depth_range[1])
    z[bad] = np.nan
    return z


def backproject(pts: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel + depth to camera-frame 3-D points ``(n, 3)`` (OpenCV pinhole)."""
    x = (pts[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (pts[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def _rt_to_matrix(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


@dataclass
class _Keyframe:
    T_odom_cam: np.ndarray
    points: np.ndarray  # (n, 3) in the keyframe camera frame
    cov: np.ndarray  # chain covariance of the keyframe's base pose
    count: int


class VisualOdometry:
    """Keyframe-based PnP visual odometry on colour + depth images (see the module docstring).

    Args:
        params: ``VOParams``.
        T_odom_base0: the base pose the chain starts from (4x4; identity = the odometry origin).
    """

    def __init__(self, params: VOParams | None = None, T_odom_base0: np.ndarray | None = None):
        self.params = params or VOParams()
        self._det = cv2.FastFeatureDetector_create(threshold=self.params.fast_threshold, nonmaxSuppression=True)
        self._T_base0 = np.eye(4) if T_odom_base0 is None else np.asarray(T_odom_base0, dtype=float)
        self._kf: _Keyframe | None = None
        self._prev_gray: np.ndarray | None = None
        self._prev_pts = np.zeros((0, 2), np.float32)
        self._prev_ids = np.zeros(0, int)
        self.T_odom_cam: np.ndarray | None = None
        self.T_odom_base: np.ndarray | None = None
        self.cov = np.zeros((6, 6))
        self._cov_link = np.zeros((6, 6))
        self.frames = 0
        self.failures = 0
        self.keyframes = 0
        p = self.params
        self._lk = dict(winSize=(p.klt_window, p.klt_window), maxLevel=p.klt_levels,
                        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))

    @property
    def keyframe_cov(self) -> np.ndarray:
        """Chain covariance of the current keyframe (zero before the first one)."""
        return self._kf.cov if self._kf is not None else np.zeros((6, 6))

    def reset(self, T_odom_base: np.ndarray) -> None:
        """Restart the chain at a base pose (the next frame becomes a keyframe there)."""
        self._T_base0 = np.asarray(T_odom_base, dtype=float)
        self._kf = None
        self.T_odom_cam = None

    # --- per frame ---------------------------------------------------------------------------
    def process(self, stamp: float, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray,
                T_base_cam: np.ndarray, depth_range: tuple[float, float] = (0.4, 10.0),
                motion_prior: np.ndarray | None = None) -> VOResult:
        """Track one frame.

        Args:
            stamp: image time [s].
            rgb: (H, W, 3) uint8 colour image.
            depth: (H, W) float32 depth [m], NaN invalid.
            K: (3, 3) intrinsics.
            T_base_cam: 4x4 ``base_link <- head_camera_optical`` at this frame's joint angles.
            depth_range: valid stereo range [m].
            motion_prior: optional 4x4 base motion since the previous frame (``T_prev^-1 T_now``,
                e.g. from the gait) used only to restart after a failure.

        Returns:
            A ``VOResult``.
        """
        t0 = time.perf_counter()
        self.frames += 1
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        if self._kf is None:
            T_cam = self._T_base0 @ T_base_cam
            n = self._new_keyframe(gray, depth, K, T_cam, depth_range, self.cov)
            ok = n >= self.params.min_features
            return self._result(stamp, ok, "init" if ok else "few_features", T_cam, T_base_cam, t0,
                                n_features=n, new_keyframe=True)

        p = self.params
        status, n_tracked, n_inl, rms = "tracked", 0, 0, float("nan")
        cur, ids = self._track(gray)
        n_tracked = cur.shape[0]
        T_cam = None
        if n_tracked < p.min_features:
            status = "tracking_lost" if self._prev_pts.shape[0] >= p.min_features else "few_features"
        else:
            obj = self._kf.points[ids].astype(np.float64)
            img = cur.astype(np.float64)
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP, reprojectionError=p.ransac_reprojection,
                iterationsCount=p.ransac_iterations, confidence=p.ransac_confidence)
            if not ok or inl is None or len(inl) < p.min_inliers:
                status = "ransac_failed"
                n_inl = 0 if inl is None else len(inl)
            else:
                inl = inl.ravel()
                rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
                proj, J = cv2.projectPoints(obj[inl], rvec, tvec, K, None)
                res = (proj.reshape(-1, 2) - img[inl]).ravel()
                # keep the LM inliers that still reproject well
                good = np.hypot(*(proj.reshape(-1, 2) - img[inl]).T) < p.ransac_reprojection
                n_inl = int(good.sum())
                if n_inl < p.min_inliers:
                    status = "ransac_failed"
                else:
                    dof = max(2 * len(inl) - 6, 1)
                    rms = float(math.sqrt(res @ res / len(inl)))
                    sig2 = max(float(res @ res) / dof, p.pixel_sigma_floor ** 2)
                    Jp = J[:, :6]
                    try:
                        cov_rt = sig2 * np.linalg.inv(Jp.T @ Jp)
                    except np.linalg.LinAlgError:
                        cov_rt = np.eye(6)
                    T_cur_kf = _rt_to_matrix(rvec, tvec)
                    T_cam = self._kf.T_odom_cam @ np.linalg.inv(T_cur_kf)
                    cov_rel = self._relative_cov(rvec, tvec, cov_rt, T_base_cam)
                    keep = np.zeros(cur.shape[0], bool)
                    keep[inl[good]] = True
                    self._prev_pts, self._prev_ids = cur[keep], ids[keep]
                    self._prev_gray = gray
                    self.cov = self._kf.cov + cov_rel
                    self._cov_link = cov_rel
                    new_kf = n_inl < max(p.keyframe_inliers, p.keyframe_ratio * self._kf.count)
                    if new_kf:
                        self._new_keyframe(gray, depth, K, T_cam, depth_range, self.cov)
                        status = "keyframe"
                    return self._result(stamp, True, status, T_cam, T_base_cam, t0, n_features=self._kf.count,
                                        n_tracked=n_tracked, n_inliers=n_inl, rms=rms, new_keyframe=new_kf)
        # Failure: restart the chain on this frame from the last pose (carried by the prior).
        self.failures += 1
        T_base_prev = self.T_odom_base if self.T_odom_base is not None else self._T_base0
        T_base_now = T_base_prev @ (motion_prior if motion_prior is not None else np.eye(4))
        T_cam = T_base_now @ T_base_cam
        cov = self.cov + np.diag(np.square(p.failure_sigma))
        n = self._new_keyframe(gray, depth, K, T_cam, depth_range, cov)
        self.cov = cov
        res = self._result(stamp, False, status, T_cam, T_base_cam, t0, n_features=n, n_tracked=n_tracked,
                           n_inliers=n_inl, rms=rms, new_keyframe=True)
        return res

    # --- internals ---------------------------------------------------------------------------
    def _track(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """KLT from the previous frame with a forward-backward check (guards the empty point set,
        which OpenCV refuses). Re-aligning against the keyframe image instead was tried and drifted
        more: the keyframe's patches deform with the viewpoint."""
        prev = self._prev_pts
        if prev.shape[0] == 0 or self._prev_gray is None:
            return np.zeros((0, 2), np.float32), np.zeros(0, int)
        p0 = prev.reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev_gray, gray, p0, None, **self._lk)
        if p1 is None:
            return np.zeros((0, 2), np.float32), np.zeros(0, int)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self._prev_gray, p1, None, **self._lk)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        h, w = gray.shape[:2]
        q = p1.reshape(-1, 2)
        ok = ((st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.params.fb_max_error)
              & (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h))
        return q[ok].astype(np.float32), self._prev_ids[ok]

    def _new_keyframe(self, gray, depth, K, T_cam, depth_range, cov) -> int:
        pts = bucketed_fast(gray, self.params, self._det)
        z = depth_at(depth, pts, depth_range, self.params.depth_edge) if pts.shape[0] else np.zeros(0)
        good = np.isfinite(z)
        pts, z = pts[good], z[good]
        self._kf = _Keyframe(T_odom_cam=T_cam.copy(), points=backproject(pts.astype(float), z, K),
                             cov=np.array(cov, dtype=float), count=int(pts.shape[0]))
        self._prev_pts, self._prev_ids = pts, np.arange(pts.shape[0])
        self._prev_gray = gray
        self.keyframes += 1
        return int(pts.shape[0])

    def _relative_cov(self, rvec, tvec, cov_rt, T_base_cam) -> np.ndarray:
        """Covariance of the base pose from the PnP parameters' covariance (numerical Jacobian),
        floored by a fraction of Table 4.1's VO velocity error per frame."""
        kf_T = self._kf.T_odom_cam
        T_cam_base = np.linalg.inv(T_base_cam)

        def base_pose(r, t):
            return matrix_to_pose(kf_T @ np.linalg.inv(_rt_to_matrix(r, t)) @ T_cam_base)

        x0 = base_pose(rvec, tvec)
        J = np.zeros((6, 6))
        eps = 1e-6
        for i in range(6):
            d = np.zeros(6)
            d[i] = eps
            r2, t2 = rvec.ravel() + d[:3], tvec.ravel() + d[3:]
            J[:, i] = pose_diff(base_pose(r2, t2), x0) / eps
        cov = J @ cov_rt @ J.T
        p = self.params
        # Floor: a fraction of Table 4.1's VO velocity sigma over one frame, rotated to the odometry
        # frame's position axes by the current yaw (the angle axes are already rpy).
        fl = np.square(np.asarray(p.floor_sigma) * p.floor_fraction * p.frame_dt)
        c, s = math.cos(x0[5]), math.sin(x0[5])
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        floor = np.zeros((6, 6))
        floor[:3, :3] = Rz @ np.diag(fl[:3]) @ Rz.T
        floor[3:, 3:] = np.diag(fl[3:])
        return cov + floor

    def _result(self, stamp, ok, status, T_cam, T_base_cam, t0, n_features=0, n_tracked=0, n_inliers=0,
                rms=float("nan"), new_keyframe=False) -> VOResult:
        self.T_odom_cam = T_cam
        self.T_odom_base = T_cam @ np.linalg.inv(T_base_cam)  # Eq. 4.1
        link = self._cov_link if status in ("tracked", "keyframe") else np.zeros((6, 6))
        return VOResult(cov_link=link.copy(), stamp=stamp, ok=ok, status=status, pose=matrix_to_pose(self.T_odom_base),
                        cov=self.cov.copy(), T_odom_cam=T_cam.copy(), n_features=n_features,
                        n_tracked=n_tracked, n_inliers=n_inliers, reprojection_rms=rms,
                        new_keyframe=new_keyframe, seconds=time.perf_counter() - t0)
