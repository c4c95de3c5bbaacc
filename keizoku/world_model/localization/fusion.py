"""Feedback by fusing Gaussians (thesis Sec. 4.3.3, Eqs. 4.10-4.14).

The VO pose ``x^vision_t`` and the (time-aligned) feedback pose ``x^fb`` are two independent
Gaussian observations of one state; with a uniform prior their product is Gaussian (Eqs. 4.10-4.11)
with

* ``Sigma_opt = S1 - S1 (S1 + S2)^-1 S1`` (Eq. 4.12),
* ``mu_opt = mu1 + S1 (S1 + S2)^-1 (mu2 - mu1)`` (Eq. 4.13),

the residual ``mu2 - mu1`` taken with wrapped angles. The feedback pose is first carried to the VO
time by its velocity (Eq. 4.14). The transform from the VO pose to the fused pose, ``vision_int T``,
is kept as an offset on every later VO output. Feedback fires only when a VO standard deviation
exceeds 1 m / 1 rad or the feedback pose leaves the VO distribution's 3-sigma region.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from keizoku.world_model.localization.motion_models import (
    matrix_to_pose, pose_diff, pose_to_matrix, wrap_pose)

SIGMA_TH_POSITION = 1.0  # m (Sec. 4.3.3)
SIGMA_TH_ANGLE = 1.0  # rad
N_SIGMA = 3.0


def fuse_gaussians(mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray,
                   angles: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Product of two Gaussians in covariance form (Eqs. 4.12-4.13).

    Axes where ``S2`` has an infinite variance (an uninformative observation) are left out of the
    gain, which is the exact limit of Eqs. 4.12-4.13: an all-infinite ``S2`` returns ``(mu1, S1)``.

    Args:
        mu1, S1: first Gaussian, ``(n,)`` and ``(n, n)``.
        mu2, S2: second Gaussian.
        angles: ``mu`` are 6-D poses: wrap the residual's and the result's roll/pitch/yaw.

    Returns:
        ``(mu_opt, Sigma_opt)``.
    """
    mu1, mu2 = np.asarray(mu1, dtype=float), np.asarray(mu2, dtype=float)
    S1, S2 = np.asarray(S1, dtype=float), np.asarray(S2, dtype=float)
    d = pose_diff(mu2, mu1) if angles else mu2 - mu1
    f = np.isfinite(np.diag(S2))
    if not f.any():
        return mu1.copy(), S1.copy()
    S2f = S2[np.ix_(f, f)]
    if not np.all(np.isfinite(S2f)):
        raise ValueError("the second covariance has non-finite off-diagonal terms on finite axes")
    A = S1[np.ix_(f, f)] + S2f
    K = np.linalg.solve(A, S1[f, :]).T  # S1[:, f] (S1 + S2)^-1, A symmetric
    mu = mu1 + K @ d[f]
    S = S1 - K @ S1[f, :]
    S = 0.5 * (S + S.T)
    return (wrap_pose(mu) if angles else mu), S


def fuse_information(mu1: np.ndarray, S1: np.ndarray, mu2: np.ndarray, S2: np.ndarray,
                     angles: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The same product in information form, ``S = (S1^-1 + S2^-1)^-1``, ``mu = S (S1^-1 mu1 + S2^-1 mu2)``
    (with ``mu2`` unwrapped next to ``mu1``); a cross-check of Eqs. 4.12-4.13."""
    mu1 = np.asarray(mu1, dtype=float)
    mu2 = mu1 + (pose_diff(mu2, mu1) if angles else np.asarray(mu2, dtype=float) - mu1)
    I1, I2 = np.linalg.inv(S1), np.linalg.inv(S2)
    S = np.linalg.inv(I1 + I2)
    mu = S @ (I1 @ mu1 + I2 @ mu2)
    return (wrap_pose(mu) if angles else mu), 0.5 * (S + S.T)


def predict_feedback(mean: np.ndarray, cov: np.ndarray, rates: np.ndarray, dt: float,
                     rate_cov: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4.14: carry the feedback pose to the VO time, ``x + v dt``; the covariance grows as in
    Eq. 4.8 (``+ Sigma_v dt^2``) when ``rate_cov`` (odometry-frame rate covariance) is given."""
    mean2 = wrap_pose(np.asarray(mean, dtype=float) + np.asarray(rates, dtype=float) * dt)
    cov2 = np.array(cov, dtype=float)
    if rate_cov is not None:
        cov2 = cov2 + np.asarray(rate_cov) * dt * dt
    return mean2, cov2


def feedback_triggered(vo_mean: np.ndarray, vo_cov: np.ndarray, fb_mean: np.ndarray,
                       sigma_th_position: float = SIGMA_TH_POSITION, sigma_th_angle: float = SIGMA_TH_ANGLE,
                       n_sigma: float = N_SIGMA) -> str | None:
    """The thesis's feedback triggers (Sec. 4.3.3); the reason as a string, or None.

    * a VO standard deviation above ``sigma_th`` (1.0 m in position, 1.0 rad in attitude), or
    * the feedback pose outside the VO distribution's ``n_sigma`` region, read per axis
      (``|fb_i - vo_i| > 3 sigma_i`` on any axis: a drift in z alone is what it must catch).
    """
    sig = np.sqrt(np.clip(np.diag(vo_cov), 0.0, None))
    if np.any(sig[:3] > sigma_th_position):
        return "vo position sigma above threshold"
    if np.any(sig[3:] > sigma_th_angle):
        return "vo attitude sigma above threshold"
    d = np.abs(pose_diff(fb_mean, vo_mean))
    if np.any(d > n_sigma * sig):
        return "feedback pose outside the vo 3-sigma region"
    return None


def offset_between(x_target: np.ndarray, x_source: np.ndarray) -> np.ndarray:
    """``T`` (4x4) with ``T @ H(x_source) = H(x_target)``: the ``vision_int T`` offset of Sec. 4.3.3."""
    return pose_to_matrix(x_target) @ np.linalg.inv(pose_to_matrix(x_source))


def apply_offset(T_offset: np.ndarray, x: np.ndarray, cov: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """The offset applied to a later VO pose: ``H = T_offset @ H(x)``.

    The covariance's position block is rotated by the offset's rotation; the attitude block is kept
    (exact for a yaw-only offset, first order otherwise).
    """
    x2 = matrix_to_pose(T_offset @ pose_to_matrix(x))
    if cov is None:
        return x2, None
    J = np.eye(6)
    J[:3, :3] = T_offset[:3, :3]
    return x2, J @ cov @ J.T


@dataclass(frozen=True)
class FeedbackState:
    """The VO feedback bookkeeping of Sec. 4.3.3.

    Attributes:
        offset: 4x4 ``vision_int T``, applied to every raw VO pose.
        base_cov: covariance of the VO distribution at the last feedback (the fused ``Sigma_opt``).
        keyframe_cov_at_fb: the VO chain's keyframe covariance at the last feedback; the chain's
            growth since then is what the VO distribution has added.
    """

    offset: np.ndarray = field(default_factory=lambda: np.eye(4))
    base_cov: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    keyframe_cov_at_fb: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))


def feedback_step(state: FeedbackState, raw_pose: np.ndarray, keyframe_cov: np.ndarray, link_cov: np.ndarray,
                  fb_mean: np.ndarray, fb_cov: np.ndarray, **thresholds
                  ) -> tuple[np.ndarray, np.ndarray, FeedbackState, str | None]:
    """One VO frame through the feedback of Sec. 4.3.3.

    The VO distribution is the raw pose moved by the kept offset, with covariance ``base_cov`` plus
    what the VO chain has added since the last feedback (keyframe links since then and the current
    frame's link to its keyframe; counting the current link in full is conservative until the next
    keyframe). If a trigger fires (``feedback_triggered``) it is fused with the feedback pose
    (already carried to the VO time by Eq. 4.14) by Eqs. 4.12-4.13, and the offset from the raw
    pose to the fused pose is kept for later frames.

    Args:
        state: the bookkeeping so far.
        raw_pose: (6,) raw VO chain pose of this frame.
        keyframe_cov: the chain covariance of the VO's current keyframe.
        link_cov: this frame's covariance relative to its keyframe.
        fb_mean, fb_cov: the feedback (PF) pose at the VO time.
        **thresholds: passed to ``feedback_triggered``.

    Returns:
        ``(x_int, Sigma_int, new_state, reason)``: the distribution the PF is weighted by, and the
        trigger that fired (None: no feedback, ``x_int`` is the offset VO pose).
    """
    growth = (np.asarray(keyframe_cov) - state.keyframe_cov_at_fb) + np.asarray(link_cov)
    x_vis, g = apply_offset(state.offset, raw_pose, growth)
    S_vis = state.base_cov + g
    reason = feedback_triggered(x_vis, S_vis, fb_mean, **thresholds)
    if reason is None:
        return x_vis, S_vis, state, None
    x_int, S_int = fuse_gaussians(x_vis, S_vis, fb_mean, fb_cov)
    new = FeedbackState(offset=offset_between(x_int, raw_pose), base_cov=S_int,
                        keyframe_cov_at_fb=np.array(keyframe_cov, dtype=float))
    return x_int, S_int, new, reason
