"""The particle filter of thesis Sec. 4.4 (Eqs. 4.15-4.29): a Gaussian-refit PF over the 6-D pose.

Between VO frames the pose Gaussian is carried forward analytically by the active motion model
(Eqs. 4.27-4.28, Eq. 4.6 in general). On a VO frame:

1. ``N`` particles are drawn from ``N(mu, Sigma)`` (Eq. 4.29), in antithetic pairs (``pf_update``);
2. each is weighted by the feedback-corrected VO pose with its full 6-D covariance (Eq. 4.21), the
   gait generator's waist height (Eq. 4.22) and the IMU's roll and pitch (Eq. 4.23), the three
   multiplied (Eq. 4.18) and normalised (Eq. 4.17);
3. systematic resampling (Eq. 4.24);
4. a new Gaussian is fitted: the mean with circular means for the angles (Eq. 4.25) and the
   covariance with the outer product and the unbiased denominator ``1 - sum w^2`` (Eq. 4.26,
   ch4.md [NOTE]). After resampling the weights are uniform, so Eq. 4.26 is the unbiased sample
   covariance of the resampled set.

Everything here is a pure function over numpy arrays, vectorised over particles; ``ParticleFilter``
is the thin stateful wrapper the node drives. The observation sigmas the thesis leaves open
(ch4.md [NOTE] 6.2) default to sigma_z = 0.015 m (Table 4.1's gait z) and sigma_roll = sigma_pitch
= 0.5 deg (the Xsens MTi-300's 0.2 deg static / 0.3 deg dynamic, widened for the pelvis sway the
IMU sees and the gait model does not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from keizoku.world_model.localization.motion_models import (
    MotionModel, WalkModel, pose_diff, wrap_angle, wrap_pose)

N_PARTICLES = 100
RATE_HZ = 40.0
SIGMA_Z = 0.015  # m, Eq. 4.22
SIGMA_RP = math.radians(0.5)  # rad, Eq. 4.23
# Covariance floor after a refit: keeps the Gaussian full rank when resampling leaves few distinct
# particles (0.5 mm, 0.05 mrad: far below any observation's sigma, so it never biases the filter).
COV_FLOOR = np.diag([5e-4] * 3 + [5e-5] * 3) ** 2


@dataclass(frozen=True)
class Observation:
    """One VO frame's observations for the weighting (Eq. 4.18). Any part may be None."""

    vo_mean: np.ndarray | None = None  # (6,) x^int_t, the feedback-corrected VO pose
    vo_cov: np.ndarray | None = None  # (6, 6) its covariance, Sigma^xint
    waist_height: float | None = None  # z^gait_t [m]
    sigma_z: float = SIGMA_Z
    imu_roll_pitch: np.ndarray | None = None  # (2,) IMU roll, pitch [rad]
    sigma_roll_pitch: tuple[float, float] = (SIGMA_RP, SIGMA_RP)


@dataclass(frozen=True)
class UpdateInfo:
    """What a VO-frame update did (for telemetry and tests)."""

    effective_sample_size: float
    unique_particles: int
    used: tuple[str, ...]


# --- pure functions -----------------------------------------------------------------------------

def cholesky_psd(S: np.ndarray) -> np.ndarray:
    """A factor ``L`` with ``L L^T = S`` for a symmetric PSD ``S`` (eigen fallback when singular)."""
    S = 0.5 * (np.asarray(S, dtype=float) + np.asarray(S, dtype=float).T)
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(S)
        return V * np.sqrt(np.clip(w, 0.0, None))


def sample_gaussian(mean: np.ndarray, cov: np.ndarray, n: int, rng: np.random.Generator,
                    antithetic: bool = False) -> np.ndarray:
    """Eq. 4.29: ``n`` particles ``(n, 6)`` from ``N(mean, cov)``, angles wrapped.

    ``antithetic``: ``n`` independent draws, each used with both signs: ``(2 n, 6)`` particles in
    antithetic pairs, whose plain mean is exactly ``mean`` and whose spread has the ``n`` draws'
    degrees of freedom (:func:`pf_update` explains why).
    """
    L = cholesky_psd(cov)
    mean = np.asarray(mean, dtype=float)
    z = rng.standard_normal((n, mean.shape[0]))
    if antithetic:
        z = np.concatenate([z, -z])
    return wrap_pose(mean + z @ L.T)


def log_likelihood(particles: np.ndarray, obs: Observation) -> tuple[np.ndarray, tuple[str, ...]]:
    """Log of Eq. 4.18 per particle: the VO term (Eq. 4.21, full covariance, wrapped residual), the
    waist-height term (Eq. 4.22) and the IMU roll/pitch term (Eq. 4.23). Returns (logw, terms used)."""
    n = particles.shape[0]
    logw = np.zeros(n)
    used = []
    if obs.vo_mean is not None and obs.vo_cov is not None:
        r = pose_diff(particles, obs.vo_mean)  # (n, 6), wrapped angles
        try:
            P = np.linalg.inv(obs.vo_cov)
        except np.linalg.LinAlgError:  # singular VO covariance: pseudo-inverse
            P = np.linalg.pinv(obs.vo_cov)
        logw -= 0.5 * np.einsum("ni,ij,nj->n", r, P, r)  # Mahalanobis distance, Eq. 4.21
        used.append("vo")
    if obs.waist_height is not None:
        logw -= (obs.waist_height - particles[:, 2]) ** 2 / (2.0 * obs.sigma_z ** 2)
        used.append("waist_height")
    if obs.imu_roll_pitch is not None:
        d = wrap_angle(np.asarray(obs.imu_roll_pitch)[None, :] - particles[:, 3:5])
        s = np.asarray(obs.sigma_roll_pitch, dtype=float)
        logw -= 0.5 * np.sum((d / s) ** 2, axis=1)
        used.append("imu")
    return logw, tuple(used)


def normalize_log_weights(logw: np.ndarray) -> np.ndarray:
    """Eq. 4.17: ``w_i = p_i / sum p`` from log-likelihoods (log-sum-exp; uniform if all are -inf)."""
    m = np.max(logw)
    if not np.isfinite(m):
        return np.full(logw.shape, 1.0 / logw.size)
    w = np.exp(logw - m)
    return w / w.sum()


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Eq. 4.24: one ``r ~ U[0, 1/N)``; particle ``k`` copies the first ``i`` whose cumulative weight
    reaches ``r + (k - 1)/N``. Returns the ``(N,)`` source indices (each count is ``N w_i`` +- 1)."""
    n = weights.size
    c = np.cumsum(weights)
    c[-1] = 1.0  # guard against round-off below 1
    u = rng.uniform(0.0, 1.0 / n) + np.arange(n) / n
    return np.searchsorted(c, u, side="left")


def weighted_mean(particles: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Eq. 4.25 with circular means for roll, pitch and yaw."""
    mu = weights @ particles[:, :3]
    a = particles[:, 3:6]
    ang = np.arctan2(weights @ np.sin(a), weights @ np.cos(a))
    return np.concatenate([mu, ang])


def weighted_covariance(particles: np.ndarray, weights: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Eq. 4.26: ``sum_n w_n (x_n - mu)(x_n - mu)^T / (1 - sum_n w_n^2)`` (outer product, wrapped
    residuals, normalised weights). Uniform weights give the unbiased sample covariance."""
    d = pose_diff(particles, mean)
    denom = 1.0 - float(weights @ weights)
    if denom <= 1e-12:  # one particle carries all the weight
        return np.zeros((particles.shape[1],) * 2)
    return (d.T * weights) @ d / denom


def pf_update(mean: np.ndarray, cov: np.ndarray, obs: Observation, n: int, rng: np.random.Generator,
              cov_floor: np.ndarray = COV_FLOOR) -> tuple[np.ndarray, np.ndarray, UpdateInfo]:
    """One VO-frame update (Eqs. 4.29, 4.17-4.23, 4.24, 4.25-4.26).

    Args:
        mean, cov: the propagated pose Gaussian ``N(mu^xprt_t, Sigma^xprt_t)``.
        obs: the observations of this frame.
        n: number of draws (``2 n`` weighted particles, below).
        rng: random generator.
        cov_floor: added to the refitted covariance (see ``COV_FLOOR``).

    Returns:
        The refitted (mean, cov) and an ``UpdateInfo``.

    The ``n`` draws of Eq. 4.29 are weighted in antithetic pairs (``2 n`` particles; ESS and
    unique counts are over those). With ``n`` plain draws the refitted mean moves by
    ``sigma / sqrt(n)`` on every VO frame even when the frame says nothing new. After a long
    mission the odometry-frame sigma is tens of centimetres and several degrees (nothing but the
    SLAM correction outside the filter observes the absolute pose): door_carry_valve seed 0 stood
    in front of the valve with its pose jumping by +-2.5 cm and +-0.7 deg from frame to frame, the
    map smeared, and the grasp, placed through that pose, missed the rim by 4 cm. Pairs cancel the
    draws' odd moments, so that noise goes; the covariance keeps the ``n`` draws' degrees of
    freedom (pairs from ``n / 2`` draws halve them, and a step landing's 3-sigma VO test then fired).
    """
    particles = sample_gaussian(mean, cov, n, rng, antithetic=True)
    logw, used = log_likelihood(particles, obs)
    w = normalize_log_weights(logw)
    ess = 1.0 / float(w @ w)
    idx = systematic_resample(w, rng)  # sorted: systematic resampling is monotone
    resampled = particles[idx]
    uniform = np.full(len(particles), 1.0 / len(particles))
    mu = weighted_mean(resampled, uniform)
    S = weighted_covariance(resampled, uniform, mu) + cov_floor
    return mu, 0.5 * (S + S.T), UpdateInfo(ess, int(np.count_nonzero(np.diff(idx))) + 1, used)


# --- stateful wrapper ---------------------------------------------------------------------------

@dataclass
class ParticleFilter:
    """The 40 Hz localization filter: ``predict`` every tick, ``update`` on each VO frame.

    A locomotion-mode switch is ``set_model``: it swaps the motion model and keeps the estimate.
    """

    mean: np.ndarray = field(default_factory=lambda: np.zeros(6))
    cov: np.ndarray = field(default_factory=lambda: np.diag([0.01] * 3 + [0.01] * 3) ** 2)
    model: MotionModel = field(default_factory=WalkModel)
    n_particles: int = N_PARTICLES
    seed: int = 0
    stamp: float = 0.0
    last_info: UpdateInfo | None = None

    def __post_init__(self):
        self.mean = wrap_pose(np.asarray(self.mean, dtype=float))
        self.cov = np.asarray(self.cov, dtype=float)
        if self.mean.shape != (6,) or self.cov.shape != (6, 6):
            raise ValueError("the pose is (6,) with a (6, 6) covariance")
        if self.n_particles < 2:
            raise ValueError("the particle filter needs at least 2 particles")
        self.rng = np.random.default_rng(self.seed)

    def set_model(self, model: MotionModel) -> None:
        """Change the motion model (locomotion mode switch) without touching the estimate."""
        self.model = model

    def predict(self, u: Any, dt: float) -> None:
        """Analytic propagation between VO frames (Eqs. 4.27-4.28 / Eq. 4.6)."""
        if dt <= 0:
            return
        self.mean, self.cov = self.model.propagate(self.mean, self.cov, u, dt)
        self.stamp += dt

    def update(self, obs: Observation) -> UpdateInfo:
        """Sample, weight, resample and refit on a VO frame (Eqs. 4.29, 4.17-4.26)."""
        self.mean, self.cov, info = pf_update(self.mean, self.cov, obs, self.n_particles, self.rng)
        self.last_info = info
        return info

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "cov": self.cov.tolist(), "model": self.model.name,
                "stamp": self.stamp, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.mean = np.asarray(state["mean"], dtype=float)
        self.cov = np.asarray(state["cov"], dtype=float)
        self.stamp = float(state.get("stamp", 0.0))
        if "rng" in state:
            self.rng.bit_generator.state = state["rng"]
