"""Velocity-error motion models per locomotion mode (thesis ch. 4, Eqs. 4.2-4.9, 4.30-4.40).

The localization state is the 6-D base pose ``x = (x, y, z, roll, pitch, yaw)`` in the odometry-
origin frame (gravity-aligned, z up), attitude ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (URDF rpy). A
locomotion mode turns its control input ``u`` into a *local* (base-frame) velocity
``xdot_local = (vx, vy, vz, wx, wy, wz)`` with a Gaussian error ``N(mu, Sigma_xdot)`` (Eq. 4.9),
and every model offers the same two operations the particle filter needs:

* ``propagate(mean, cov, u, dt)``: analytic Gaussian propagation, Eq. 4.6
  ``Sigma' = F_x Sigma F_x^T + F_v Sigma_xdot F_v^T`` (Eqs. 4.27-4.28 for the biped);
* ``sample(particles, u, dt, rng)``: the sampled control update, one velocity draw per particle
  (Eqs. 4.15-4.16), vectorised over particles.

The biped model of Eqs. 4.7-4.8 is written as a plain additive update; the thesis's simulation
discussion (Sec. 4.4.5, and the [NOTE] in ch4.md section 4.2) says the velocities are in the robot's
local frame, which is why a yaw error grows into a y error. Here the local velocity is rotated
into the odometry frame by the *current full attitude*: linear velocity by ``R``, angular velocity
to Euler-angle rates by ``E(roll, pitch)``. ``F_x`` is then ``I`` plus the derivative of that
rotation with respect to the attitude (it reduces to Eq. 4.37 in the plane), and ``F_v`` is
``blockdiag(R, E) dt`` (Eq. 4.38 in the plane). With ``F_x = I`` and ``R = I`` it is exactly
Eqs. 4.7-4.8 / 4.27-4.28.

A mode switch only swaps the model object: the pose Gaussian (or the particle set) is untouched.
"""

from __future__ import annotations

import abc
import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

TWO_PI = 2.0 * math.pi
ANGLES = slice(3, 6)  # roll, pitch, yaw in a 6-D pose
AXES = ("x", "y", "z", "roll", "pitch", "yaw")


# --- angles and poses -------------------------------------------------------------------------

def wrap_angle(a):
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % TWO_PI - math.pi


def wrap_pose(x: np.ndarray) -> np.ndarray:
    """Copy of pose(s) ``(..., 6)`` with roll, pitch, yaw wrapped."""
    x = np.array(x, dtype=float)
    x[..., 3:6] = wrap_angle(x[..., 3:6])
    return x


def pose_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` for 6-D poses (broadcasting), angles wrapped: the residual of Eqs. 4.13/4.21/4.26."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., 3:6] = wrap_angle(d[..., 3:6])
    return d


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """``(..., 3)`` roll, pitch, yaw to ``(..., 3, 3)`` rotations ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    rpy = np.asarray(rpy, dtype=float)
    cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    cp, sp = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
    cy, sy = np.cos(rpy[..., 2]), np.sin(rpy[..., 2])
    R = np.empty(rpy.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotations to ``(..., 3)`` roll, pitch, yaw (inverse of ``rpy_to_matrix``)."""
    R = np.asarray(R, dtype=float)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def pose_to_matrix(x: np.ndarray) -> np.ndarray:
    """6-D pose(s) to 4x4 homogeneous transform(s) odom <- base."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:  # scalar fast path (called at 40 Hz and more)
        px, py, pz, r, p, y = x.tolist()
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, px],
                         [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, py],
                         [-sp, cp * sr, cp * cr, pz],
                         [0.0, 0.0, 0.0, 1.0]])
    T = np.zeros(x.shape[:-1] + (4, 4))
    T[..., :3, :3] = rpy_to_matrix(x[..., 3:6])
    T[..., :3, 3] = x[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """4x4 transform(s) to 6-D pose(s)."""
    T = np.asarray(T, dtype=float)
    if T.ndim == 2:
        (r00, _, _, px), (r10, _, _, py), (r20, r21, r22, pz) = T[:3].tolist()
        return np.array([px, py, pz, math.atan2(r21, r22), math.asin(max(-1.0, min(1.0, -r20))),
                         math.atan2(r10, r00)])
    return np.concatenate([T[..., :3, 3], matrix_to_rpy(T[..., :3, :3])], axis=-1)


def quat_xyzw_to_rpy(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` to roll, pitch, yaw."""
    x, y, z, w = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def euler_rate_matrix(rpy: np.ndarray) -> np.ndarray:
    """``E(roll, pitch)`` with ``d(rpy)/dt = E @ omega_body`` for ZYX Euler angles, ``(..., 3, 3)``."""
    rpy = np.asarray(rpy, dtype=float)
    cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    cp = np.cos(rpy[..., 1])
    cp = np.where(np.abs(cp) < 1e-6, np.copysign(1e-6, cp), cp)  # no gimbal singularity for a biped
    tp = np.sin(rpy[..., 1]) / cp
    E = np.zeros(rpy.shape[:-1] + (3, 3))
    E[..., 0, 0] = 1.0
    E[..., 0, 1] = sr * tp
    E[..., 0, 2] = cr * tp
    E[..., 1, 1] = cr
    E[..., 1, 2] = -sr
    E[..., 2, 1] = sr / cp
    E[..., 2, 2] = cr / cp
    return E


def local_to_rates(pose: np.ndarray, xdot_local: np.ndarray) -> np.ndarray:
    """Odometry-frame pose rates of a local velocity: ``(R v, E w)``; vectorised over ``(..., 6)``."""
    pose = np.asarray(pose, dtype=float)
    xdot_local = np.asarray(xdot_local, dtype=float)
    R = rpy_to_matrix(pose[..., 3:6])
    E = euler_rate_matrix(pose[..., 3:6])
    lin = np.einsum("...ij,...j->...i", R, xdot_local[..., :3])
    ang = np.einsum("...ij,...j->...i", E, xdot_local[..., 3:6])
    return np.concatenate([lin, ang], axis=-1)


def transition_jacobians(pose: np.ndarray, xdot_local: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``F_x = df/dx`` and ``F_v = df/dxdot`` of ``f = x + (R v, E w) dt`` (Eq. 4.6; Eqs. 4.37-4.38)."""
    return _transition(pose, xdot_local, dt)[1:]


def _transition(pose, xdot, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``f(x, xdot)``, ``F_x``, ``F_v`` for one pose in closed form (scalar maths: a 40 Hz step is
    a handful of microseconds instead of the vectorised helpers' hundreds)."""
    x, y, z, r, p, yw = (float(a) for a in pose)
    vx, vy, vz, wx, wy, wz = (float(a) for a in xdot)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(yw), math.sin(yw)
    R = ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
         (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
         (-sp, cp * sr, cp * cr))
    dRr = ((0.0, cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr),
           (0.0, sy * sp * cr - cy * sr, -sy * sp * sr - cy * cr),
           (0.0, cp * cr, -cp * sr))
    dRp = ((-cy * sp, cy * cp * sr, cy * cp * cr),
           (-sy * sp, sy * cp * sr, sy * cp * cr),
           (-cp, -sp * sr, -sp * cr))
    dRy = ((-sy * cp, -sy * sp * sr - cy * cr, -sy * sp * cr + cy * sr),
           (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
           (0.0, 0.0, 0.0))

    def mv(M):
        return [M[i][0] * vx + M[i][1] * vy + M[i][2] * vz for i in range(3)]

    cpp = cp if abs(cp) > 1e-6 else math.copysign(1e-6, cp)
    tp, sec2 = sp / cpp, 1.0 / (cpp * cpp)
    E = ((1.0, sr * tp, cr * tp), (0.0, cr, -sr), (0.0, sr / cpp, cr / cpp))
    a = cr * wy - sr * wz
    b = sr * wy + cr * wz
    rates_ang = (wx + b * tp, a, b / cpp)
    lin = mv(R)
    mean = np.array([x + lin[0] * dt, y + lin[1] * dt, z + lin[2] * dt,
                     r + rates_ang[0] * dt, p + rates_ang[1] * dt, yw + rates_ang[2] * dt])
    mean[3:6] = (mean[3:6] + math.pi) % TWO_PI - math.pi
    jr, jp, jy = mv(dRr), mv(dRp), mv(dRy)
    F_x = np.array([
        [1.0, 0.0, 0.0, jr[0] * dt, jp[0] * dt, jy[0] * dt],
        [0.0, 1.0, 0.0, jr[1] * dt, jp[1] * dt, jy[1] * dt],
        [0.0, 0.0, 1.0, jr[2] * dt, jp[2] * dt, jy[2] * dt],
        [0.0, 0.0, 0.0, 1.0 + a * tp * dt, b * sec2 * dt, 0.0],
        [0.0, 0.0, 0.0, -b * dt, 1.0, 0.0],
        [0.0, 0.0, 0.0, a / cpp * dt, b * sp * sec2 * dt, 1.0]])
    F_v = np.array([
        [R[0][0] * dt, R[0][1] * dt, R[0][2] * dt, 0.0, 0.0, 0.0],
        [R[1][0] * dt, R[1][1] * dt, R[1][2] * dt, 0.0, 0.0, 0.0],
        [R[2][0] * dt, R[2][1] * dt, R[2][2] * dt, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, dt, E[0][1] * dt, E[0][2] * dt],
        [0.0, 0.0, 0.0, 0.0, E[1][1] * dt, E[1][2] * dt],
        [0.0, 0.0, 0.0, 0.0, E[2][1] * dt, E[2][2] * dt]])
    return mean, F_x, F_v


# --- velocity error models --------------------------------------------------------------------

@dataclass(frozen=True)
class VelocityError:
    """Gaussian error of a local 6-D velocity: bias ``mu`` and standard deviations (Eq. 4.9).

    The velocity distribution given a measured/commanded ``xdot~`` is ``N(xdot~ + mu, Sigma_xdot)``,
    ``Sigma_xdot = diag(sigma^2)``. Units: m/s for x, y, z and rad/s for roll, pitch, yaw.
    """

    bias: tuple[float, ...] = (0.0,) * 6
    sigma: tuple[float, ...] = (0.0,) * 6

    def __post_init__(self):
        if len(self.bias) != 6 or len(self.sigma) != 6:
            raise ValueError("a velocity error has six biases and six sigmas (x y z roll pitch yaw)")
        if any(s < 0 or not math.isfinite(s) for s in self.sigma):
            raise ValueError(f"velocity error sigmas must be finite and >= 0, got {self.sigma}")

    @functools.cached_property
    def mu(self) -> np.ndarray:
        m = np.asarray(self.bias, dtype=float)
        m.setflags(write=False)
        return m

    @functools.cached_property
    def cov(self) -> np.ndarray:
        """``Sigma_xdot`` of Eq. 4.9."""
        c = np.diag(np.square(np.asarray(self.sigma, dtype=float)))
        c.setflags(write=False)
        return c

    def scaled(self, factor: float) -> "VelocityError":
        return VelocityError(self.bias, tuple(factor * s for s in self.sigma))


# Table 4.1, real JAXON. The pitch row as printed (gait mu 0.001 / sigma 0.15, VO mu 0.3 /
# sigma 0.06) is read as a one-cell shift (ch4.md [NOTE]): in *both* columns the printed pitch mu
# equals the roll sigma just above it (0.001, 0.3) and the printed pitch sigma equals the yaw sigma
# just below it (0.15, 0.06). So the pitch row is taken to be the roll row's twin: mu 0, sigma
# 0.001 rad/s for the gait generator (it commands no pitching) and sigma 0.3 rad/s for VO (weak in
# z/roll/pitch, strong in x/y/yaw, as the chapter's own sanity check expects).
TABLE_4_1_GAIT = VelocityError(bias=(0.006, 0.001, 0.0, 0.0, 0.0, 0.0),
                               sigma=(0.075, 0.15, 0.015, 0.001, 0.001, 0.15))
TABLE_4_1_VO = VelocityError(bias=(0.0, -0.002, 0.0, 0.0, 0.0, -0.002),
                             sigma=(0.05, 0.1, 0.030, 0.3, 0.3, 0.06))


def velocity_error_windows(stamps: np.ndarray, true_T: np.ndarray, cmd_velocity: np.ndarray,
                           window: float = 1.0) -> np.ndarray:
    """Local velocity errors ``(n, 6)`` over consecutive windows of ``window`` seconds.

    For each window the true displacement (position and rotation vector, in the window-start base
    frame, divided by the window's length) minus the commanded one (the commanded local velocity
    integrated along its own arc over the window, as the filter integrates it): one sample of the
    error ``xdot - xdot~`` of Eq. 4.9. Comparing with the plain mean command instead would count
    the chord of every turn as a sideways error (``v w W / 2``: 1 cm/s at 0.2 m/s and 0.1 rad/s).

    Args:
        stamps: (T,) times [s], uniformly spaced and contiguous (no gaps).
        true_T: (T, 4, 4) true base poses.
        cmd_velocity: (T, 6) commanded local velocities.
        window: averaging window [s].

    Returns:
        (n, 6) errors (x y z [m/s], roll pitch yaw [rad/s]); empty if the data is shorter than a window.
    """
    stamps = np.asarray(stamps, dtype=float)
    if len(stamps) < 2:
        return np.zeros((0, 6))
    dt = float(np.median(np.diff(stamps)))
    k = max(1, int(round(window / dt)))
    errs = []
    for i in range(0, len(stamps) - k, k):
        Ta, Tb = true_T[i], true_T[i + k]
        W = stamps[i + k] - stamps[i]
        dp = Ta[:3, :3].T @ (Tb[:3, 3] - Ta[:3, 3]) / W
        dR = Ta[:3, :3].T @ Tb[:3, :3]
        c = max(-1.0, min(1.0, (np.trace(dR) - 1) / 2))
        th = math.acos(c)
        v = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
        rot = v / 2 if th < 1e-9 else v * th / (2 * math.sin(th))
        errs.append(np.concatenate([dp, rot / W]) - _commanded_displacement(stamps[i:i + k + 1],
                                                                            cmd_velocity[i:i + k]) / W)
    return np.array(errs).reshape(-1, 6)


def _commanded_displacement(stamps: np.ndarray, cmd: np.ndarray) -> np.ndarray:
    """(6,) displacement of a local velocity command over ``stamps`` (``cmd[j]`` held from
    ``stamps[j]`` to ``stamps[j + 1]``): position in the start frame along the commanded heading,
    rotation to first order (a window's roll and pitch are a few mrad)."""
    dts = np.diff(stamps)
    th = np.concatenate([[np.zeros(3)], np.cumsum(cmd[:, 3:6] * dts[:, None], axis=0)[:-1]])
    c, s = np.cos(th[:, 2]), np.sin(th[:, 2])
    v = cmd[:, :3]
    dp = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], axis=1) * dts[:, None]
    return np.concatenate([dp.sum(axis=0), (cmd[:, 3:6] * dts[:, None]).sum(axis=0)])


def fit_velocity_error(errors: np.ndarray, window: float = 1.0, step: float = 0.025,
                       widen: float = 1.5) -> VelocityError:
    """Bias and white-noise sigma of Eq. 4.9 from window errors (``velocity_error_windows``).

    The bias is the mean error. As the filter adds an independent error every ``step`` seconds
    (Eq. 4.8), the windows' spread is converted to that white-noise equivalent
    (``sigma_step = sigma_window sqrt(window / step)``: the same drift variance over a window),
    then widened by ``widen``, as the thesis set its sigmas deliberately wider than the fits.

    Raises:
        ValueError: fewer than two windows.
    """
    e = np.asarray(errors, dtype=float).reshape(-1, 6)
    if len(e) < 2:
        raise ValueError(f"need at least two {window:g} s windows of walking to fit a velocity error, got {len(e)}")
    sig = e.std(axis=0) * math.sqrt(window / step) * widen
    return VelocityError(bias=tuple(float(b) for b in e.mean(axis=0)), sigma=tuple(float(s) for s in sig))


def identify_velocity_error(stamps: np.ndarray, true_T: np.ndarray, cmd_velocity: np.ndarray,
                            window: float = 1.0, step: float = 0.025, widen: float = 1.5) -> VelocityError:
    """Fit a velocity-error model the way Sec. 4.3 did against a checkerboard, here against ground
    truth (identification only: the estimator never sees it).

    ``velocity_error_windows`` then ``fit_velocity_error`` on one contiguous record (the
    identification tool, ``keizoku identify velocity-error``, pools the windows of several walks).

    Args:
        stamps: (T,) times [s], uniformly spaced.
        true_T: (T, 4, 4) true base poses.
        cmd_velocity: (T, 6) commanded local velocities.
        window: averaging window [s].
        step: the filter's propagation step [s].
        widen: factor on the fitted sigmas.

    Returns:
        The fitted ``VelocityError``.
    """
    return fit_velocity_error(velocity_error_windows(stamps, true_T, cmd_velocity, window), window, step, widen)


# The fallback when keizoku/robot/velocity_error.yaml (written by ``keizoku identify velocity-error``,
# which LocalizationConfig loads) is missing. An earlier fit, against the plain mean command of each
# window (the chord of each turn counted as error; the tool now integrates the command along its
# arc, which gives a smaller x sigma): identified in this simulator (on a 107 s, 10 m rectangle walk in the
# room scene, seed 0: 1 s windows, 40 Hz steps, widened 1.5x). Against Table 4.1's gait column:
# x 0.074 (0.075), y 0.091 (0.15), yaw 0.024 (0.15: the simulated robot turns as commanded far
# better than real JAXON), z 0.011 (0.015), and roll/pitch 0.065/0.034 rad/s where the table has
# 0.001: the simulated pelvis sways +-1 deg with each step, which the commanded model does not.
# The small forward bias (real JAXON's was 0.006 m/s) is kept.
SIM_GAIT = VelocityError(bias=(0.0016, -0.0001, 0.0, 0.0, 0.0, 0.0),
                         sigma=(0.074, 0.091, 0.011, 0.065, 0.034, 0.024))

# The gait's velocity error while it carries the waist onto or off a step (thesis Sec. 4.7.1's
# step-up/step-down walk; Eq. 4.9's form). Measured in this simulator: step_valve seed 0 (0.13 m
# step), gait target vs the true base over t = 9.6-12.6 s (up, across and down the step), 0.1 s and
# 0.25 s windows converted to the 25 ms white-noise equivalent as ``fit_velocity_error`` does; the
# larger of the two, widened 1.5x as the thesis widened its fits. Raw: x 0.23, y 0.066, z 0.081,
# roll 0.078, pitch 0.24, yaw 0.13; the flat walking before and after the step, the same way: x
# 0.054-0.098, y 0.033-0.051, z 0.010-0.016, roll 0.026-0.037, pitch 0.061-0.109, yaw 0.020-0.029.
# The pelvis pitches by 1.5-3 deg, slips by up to 1.6 deg in yaw and lags or leads the target
# by up to 0.19 m/s within 0.1-0.2 s of the foot landing on the step's other level, none of which
# the gait target (no pelvis pitch, no slip) predicts; the flat-walking sigma made the filter
# 10-30 of its own sigmas sure of a pose the VO and IMU disagreed with (issue 5 follow-up).
STEP_GAIT = VelocityError(bias=(0.0,) * 6, sigma=(0.35, 0.10, 0.12, 0.12, 0.35, 0.20))


# --- the identified parameter file ------------------------------------------------------------

VELOCITY_ERROR_PATH = Path(__file__).resolve().parents[2] / "robot" / "velocity_error.yaml"
VELOCITY_ERROR_SCHEMA = "keizoku.velocity_error/1"
_HEADER = """\
# Velocity-error model of the walking gait (thesis Eqs. 4.7-4.9, Table 4.1's form), read by
# keizoku.world_model.localization.LocalizationNode (LocalizationConfig.walk_error).
# Written by `keizoku identify velocity-error` (keizoku/benchmarks/localize.py) from walks in sim
# scored against ground truth (identification only: the estimator never reads ground truth).
# The local velocity is N(gait target + bias, diag(sigma^2)) per 25 ms filter step;
# x y z in m/s, roll pitch yaw in rad/s. Edit freely; comments are not kept on a rewrite.
"""


def load_velocity_error(path: str | os.PathLike[str] | None = None, mode: str = "walk",
                        default: VelocityError | None = None) -> VelocityError:
    """A mode's velocity error from the parameter file (``keizoku/robot/velocity_error.yaml``).

    Args:
        path: the YAML file (None: the robot's file; if that does not exist, ``default``).
        mode: the locomotion mode's section.
        default: returned when the robot's own file is missing (None: ``SIM_GAIT``).

    Raises:
        ValueError: a file that exists but is malformed (one line naming the file and the problem).
    """
    import yaml

    own = path is None
    p = Path(VELOCITY_ERROR_PATH if own else path)
    if not p.exists():
        if own:
            return default if default is not None else SIM_GAIT
        raise ValueError(f"velocity-error file {p} does not exist")
    try:
        doc = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict) or doc.get("schema") != VELOCITY_ERROR_SCHEMA:
        raise ValueError(f"{p}: expected schema {VELOCITY_ERROR_SCHEMA!r}")
    sec = doc.get(mode)
    if not isinstance(sec, dict):
        raise ValueError(f"{p}: no {mode!r} section")
    try:
        bias = tuple(float(sec["bias"][a]) for a in AXES)
        sigma = tuple(float(sec["sigma"][a]) for a in AXES)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{p}: {mode}: bias and sigma need x y z roll pitch yaw numbers ({exc})") from None
    return VelocityError(bias, sigma)


def save_velocity_error(error: VelocityError, path: str | os.PathLike[str] | None = None, mode: str = "walk",
                        info: dict | None = None) -> Path:
    """Write ``error`` as ``mode``'s section of a velocity-error file (other sections kept), atomically.

    Args:
        error: the model.
        path: the file (None: ``keizoku/robot/velocity_error.yaml``).
        mode: the section.
        info: how it was identified (stored under ``mode.identified``).

    Returns:
        The path written.
    """
    import tempfile

    import yaml

    p = Path(VELOCITY_ERROR_PATH if path is None else path)
    doc: dict = {}
    if p.exists():
        try:
            old = yaml.safe_load(p.read_text())
            if isinstance(old, dict) and old.get("schema") == VELOCITY_ERROR_SCHEMA:
                doc = old
        except yaml.YAMLError:
            doc = {}
    doc["schema"] = VELOCITY_ERROR_SCHEMA
    sec = {"bias": {a: round(float(b), 6) for a, b in zip(AXES, error.bias)},
           "sigma": {a: round(float(s), 6) for a, s in zip(AXES, error.sigma)}}
    if info:
        sec["identified"] = info
    doc[mode] = sec
    body = _HEADER + yaml.safe_dump(doc, sort_keys=False, default_flow_style=False, width=200)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(body)
    os.replace(tmp, p)
    return p


# --- control inputs ---------------------------------------------------------------------------

@dataclass(frozen=True)
class WalkInput:
    """Gait-generator target: local base velocity (vx vy vz wx wy wz) [m/s, rad/s].

    ``stepping``: the gait is carrying the waist onto or off a step (``WalkModel.stepping_error``).
    """

    velocity: np.ndarray
    stepping: bool = False


@dataclass(frozen=True)
class CarInput:
    """Ackermann car input: pedal depression ``p`` (0..1) and steering-wheel angle ``alpha`` [rad]."""

    pedal: float
    steering: float


@dataclass(frozen=True)
class SkateInput:
    """Skateboard input: push speed ``v_d`` [m/s] at the start of the push, time since the push [s],
    and the other local velocity components from the robot model's kinematics (vy vz wx wy wz)."""

    push_speed: float
    time_since_push: float
    other: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


# --- models -----------------------------------------------------------------------------------

class MotionModel(abc.ABC):
    """A locomotion mode's velocity model with its Gaussian error (the PF's control update)."""

    name: str = "model"

    @abc.abstractmethod
    def local_velocity(self, u: Any) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(6,)`` and covariance ``(6, 6)`` of the local velocity for input ``u`` (Eq. 4.9)."""

    def jacobians(self, mean: np.ndarray, u: Any, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``F_x``, ``F_v`` of the transition at ``mean`` (Eq. 4.6)."""
        v, _ = self.local_velocity(u)
        return transition_jacobians(mean, v, dt)

    def step_mean(self, mean: np.ndarray, u: Any, dt: float) -> np.ndarray:
        """Noise-free transition ``f(x, xdot)`` (Eq. 4.2)."""
        v, _ = self.local_velocity(u)
        return _transition(mean, v, dt)[0]

    def propagate(self, mean: np.ndarray, cov: np.ndarray, u: Any, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Analytic propagation: ``mu' = f(mu, xdot)``, ``Sigma' = F_x Sigma F_x^T + F_v Sigma_v F_v^T``
        (Eq. 4.6; Eqs. 4.27-4.28 for the walking model, with the local-frame rotation).

        Args:
            mean: (6,) pose.
            cov: (6, 6) pose covariance.
            u: the mode's control input.
            dt: time step [s].

        Returns:
            The propagated (mean, cov).
        """
        v, Sv = self.local_velocity(u)
        mean2, F_x, F_v = _transition(mean, v, dt)
        cov2 = F_x @ cov @ F_x.T + F_v @ Sv @ F_v.T
        return mean2, 0.5 * (cov2 + cov2.T)

    def sample(self, particles: np.ndarray, u: Any, dt: float, rng: np.random.Generator) -> np.ndarray:
        """Sampled control update (Eqs. 4.15-4.16): one local velocity draw per particle,
        ``x^i <- x^i + (R_i v^i, E_i w^i) dt``. Vectorised over the ``(N, 6)`` particle array."""
        v, Sv = self.local_velocity(u)
        particles = np.asarray(particles, dtype=float)
        n = particles.shape[0]
        L = _safe_cholesky(Sv)
        vs = v + rng.standard_normal((n, 6)) @ L.T
        return wrap_pose(particles + local_to_rates(particles, vs) * dt)


def _safe_cholesky(S: np.ndarray) -> np.ndarray:
    """Cholesky factor of a PSD matrix (zero rows allowed): via the symmetric eigen-decomposition."""
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (S + S.T))
        return V * np.sqrt(np.clip(w, 0.0, None))


@dataclass
class WalkModel(MotionModel):
    """Biped: gait-generator target velocity in the base frame plus Table 4.1's gait error
    (Eqs. 4.7-4.9, 4.15-4.16, 4.27-4.28), rotated into the odometry frame by the current attitude."""

    error: VelocityError = field(default_factory=lambda: TABLE_4_1_GAIT)
    name: str = "walk"
    # Eq. 4.9's Sigma while stepping onto or off a step (``WalkInput.stepping``); None: ``error``'s.
    stepping_error: VelocityError | None = None

    def local_velocity(self, u: WalkInput | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = np.asarray(u.velocity if isinstance(u, WalkInput) else u, dtype=float)
        if v.shape != (6,):
            raise ValueError(f"a walking input is a (6,) local velocity, got shape {v.shape}")
        if self.stepping_error is not None and isinstance(u, WalkInput) and u.stepping:
            return v + self.error.mu, self.stepping_error.cov
        return v + self.error.mu, self.error.cov


@dataclass
class CarModel(MotionModel):
    """Ackermann car (Eqs. 4.30-4.38), planar: z held at the seat height, roll = pitch = 0.

    ``v = K_p p`` (Eq. 4.30), ``omega = (v / l) sin(alpha / K_alpha)`` (Eq. 4.34); pose update
    Eq. 4.35/4.36 with the body-to-world rotation of Eq. 4.38 (the consistent sign, ch4.md [NOTE]):
    ``x += (v_x cos th - v_y sin th) dt``, ``y += (v_x sin th + v_y cos th) dt``, ``th += omega dt``.

    K_p, K_alpha and l are not in the thesis: defaults are a DRC utility vehicle (Polaris Ranger
    class: wheelbase 1.9 m, about 4 m/s at full pedal, steering ratio 16). The error model is in
    (v_x, v_y, omega) plus small z/roll/pitch rates that keep the covariance full rank.
    """

    K_p: float = 4.0  # m/s per unit pedal
    K_alpha: float = 16.0  # steering-wheel angle / tyre angle
    wheelbase: float = 1.9  # m
    error: VelocityError = field(default_factory=lambda: VelocityError(
        bias=(0.0,) * 6, sigma=(0.3, 0.1, 0.01, 0.01, 0.01, 0.05)))
    name: str = "drive"

    def speed(self, pedal: float) -> float:
        """Eq. 4.30."""
        return self.K_p * float(pedal)

    def yaw_rate(self, pedal: float, steering: float) -> float:
        """Eq. 4.34: ``omega = v / l * sin(alpha / K_alpha)``."""
        return self.speed(pedal) / self.wheelbase * math.sin(float(steering) / self.K_alpha)

    def local_velocity(self, u: CarInput) -> tuple[np.ndarray, np.ndarray]:
        v = np.array([self.speed(u.pedal), 0.0, 0.0, 0.0, 0.0, self.yaw_rate(u.pedal, u.steering)])
        return v + self.error.mu, self.error.cov

    @staticmethod
    def planar_jacobians(theta: float, v_x: float, v_y: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Eqs. 4.37-4.38 (3x3 over x, y, theta); with ``v_y = 0`` it is exactly Eq. 4.37."""
        c, s = math.cos(theta), math.sin(theta)
        F_x = np.array([[1.0, 0.0, (-v_x * s - v_y * c) * dt],
                        [0.0, 1.0, (v_x * c - v_y * s) * dt],
                        [0.0, 0.0, 1.0]])
        F_v = np.array([[c * dt, -s * dt, 0.0], [s * dt, c * dt, 0.0], [0.0, 0.0, dt]])
        return F_x, F_v

    @staticmethod
    def planar_step(state: np.ndarray, xdot: np.ndarray, dt: float) -> np.ndarray:
        """Eq. 4.36 with the Eq. 4.38 rotation: ``[x, y, th] += R(th) [v_x, v_y, omega] dt``."""
        x, y, th = (float(a) for a in state)
        vx, vy, w = (float(a) for a in xdot)
        c, s = math.cos(th), math.sin(th)
        return np.array([x + (c * vx - s * vy) * dt, y + (s * vx + c * vy) * dt, float(wrap_angle(th + w * dt))])

    def jacobians(self, mean: np.ndarray, u: CarInput, dt: float) -> tuple[np.ndarray, np.ndarray]:
        v, _ = self.local_velocity(u)
        Fx3, Fv3 = self.planar_jacobians(float(mean[5]), v[0], v[1], dt)
        idx = np.array([0, 1, 5])
        F_x, F_v = np.eye(6), np.diag([0.0, 0.0, dt, dt, dt, 0.0])
        F_x[np.ix_(idx, idx)] = Fx3
        F_v[np.ix_(idx, np.array([0, 1, 5]))] = Fv3
        return F_x, F_v

    def step_mean(self, mean: np.ndarray, u: CarInput, dt: float) -> np.ndarray:
        v, _ = self.local_velocity(u)
        out = np.array(mean, dtype=float)
        out[[0, 1, 5]] = self.planar_step(out[[0, 1, 5]], v[[0, 1, 5]], dt)
        out[2:5] += v[2:5] * dt
        return wrap_pose(out)

    def propagate(self, mean, cov, u, dt):
        """Eq. 4.6 with the car's Jacobians (Eqs. 4.37-4.38)."""
        _, Sv = self.local_velocity(u)
        F_x, F_v = self.jacobians(mean, u, dt)
        cov2 = F_x @ cov @ F_x.T + F_v @ Sv @ F_v.T
        return self.step_mean(mean, u, dt), 0.5 * (cov2 + cov2.T)

    def sample(self, particles, u, dt, rng):
        """Eqs. 4.15-4.16 with the planar car kinematics, one velocity draw per particle."""
        v, Sv = self.local_velocity(u)
        p = np.array(particles, dtype=float)
        vs = v + rng.standard_normal((p.shape[0], 6)) @ _safe_cholesky(Sv).T
        c, s = np.cos(p[:, 5]), np.sin(p[:, 5])
        p[:, 0] += (c * vs[:, 0] - s * vs[:, 1]) * dt
        p[:, 1] += (s * vs[:, 0] + c * vs[:, 1]) * dt
        p[:, 2:5] += vs[:, 2:5] * dt
        p[:, 5] += vs[:, 5] * dt
        return wrap_pose(p)


@dataclass
class SkateModel(MotionModel):
    """Skateboard glide after a push: ``M dv/dt = -kappa v`` (Eq. 4.39), so
    ``v(t) = v_d exp(-t / tau)`` with ``tau = M / kappa`` (Eq. 4.40). The other velocity components
    come from the robot model's kinematics (``SkateInput.other``).

    tau and the error parameters are not in the thesis (identified per Sec. 4.3 on HRP2; values not
    given): tau = 4 s (a 60 kg robot on a board at walking speeds, air drag and bearing losses) and
    a forward error growing with speed is approximated by a constant 0.05 m/s.
    """

    tau: float = 4.0  # s
    error: VelocityError = field(default_factory=lambda: VelocityError(
        bias=(0.0,) * 6, sigma=(0.05, 0.05, 0.01, 0.01, 0.01, 0.05)))
    name: str = "skate"

    def __post_init__(self):
        if not self.tau > 0:
            raise ValueError(f"skate time constant tau must be > 0, got {self.tau}")

    def forward_speed(self, push_speed: float, t: float) -> float:
        """Eq. 4.40: ``v(t) = v_d e^(-t/tau)``."""
        return float(push_speed) * math.exp(-max(0.0, float(t)) / self.tau)

    def local_velocity(self, u: SkateInput) -> tuple[np.ndarray, np.ndarray]:
        v = np.array([self.forward_speed(u.push_speed, u.time_since_push), *u.other], dtype=float)
        return v + self.error.mu, self.error.cov


def model_for_mode(mode: str) -> MotionModel:
    """The default motion model of a locomotion mode (``walk``, ``drive``, ``skate``)."""
    models = {"walk": WalkModel, "drive": CarModel, "skate": SkateModel}
    if mode not in models:
        raise ValueError(f"unknown locomotion mode {mode!r}; known: {', '.join(models)}")
    return models[mode]()
