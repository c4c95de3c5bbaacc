"""Thermal torque limiter: the 2-DOF torque-limiting control of ``thesis/ch3.md`` §4-5.

Given per-joint torque limits τ_max (from the world model's thermal estimator, Eq. 3.14) and the
measured joint torque τ, each joint stays under plain position control until |τ| > τ_max. Then the
limiter realises the target τ_d = sign(τ)·τ_max (Eq. 3.15) on the position-controlled joint by
offsetting its joint-angle reference: the 2-DOF law (Eqs. 3.16-3.20, Fig. 3.6) outputs a joint
velocity ω, and Δq = ω·dt accumulates into the reference (Eqs. 3.28-3.29), so that the torque
follows τ_d as the first-order lag 1/(1 + τ_c·s) (Eq. 3.16).

The law, for the joint model τ = -k_e·q + k_d·q̇ + k_i·q̈ (Eq. 3.21, P = (k_i·s² + k_d·s - k_e)/s,
Eq. 3.22), in the filter form of ``thesis/ch3.md`` §8.1 (Eq. 3.23 rearranged)::

    y1 = [1/D](2τ - τ_d),   y2 = [1/(s·D)](τ_d - τ),   ω = -y1/(τ_c·k_i) + y2/(τ_c²·k_i),
    D(s) = s² + (k_d/k_i)·s - k_e/k_i = (s + α)² - β²   (Eq. 3.27)

It is built here as one state-space filter per joint, ``ω = H(s)·v`` with ``H = 1/(k_i·D)`` and
``v = -(2τ - τ_d)/τ_c + (1/τ_c²)·∫(τ_d - τ)dt``, which has three forms: k_i ≠ 0 (the thesis's,
two states plus the integral), k_i = 0 ≠ k_d (one state), and k_i = k_d = 0, the degenerate law of
§5.4 for a pure stiffness, ``ω = (2τ - τ_d)/(k_e·τ_c) - (1/(k_e·τ_c²))·∫(τ_d - τ)dt``. Each is
discretised exactly (zero-order hold on the measured torque, matrix exponential computed once per
step length), so stiff or lightly damped joint models are integrated without step-size trouble;
the offset is then accumulated with Eq. 3.28 as the thesis does.

Design decisions the thesis leaves open (``thesis/ch3.md`` §4, §8.4):

* **Sign of τ_d**: sign(τ) latched when the limiter engages, so it cannot chatter as τ_max → 0.
* **Engagement (bumpless)**: the joint model describes the torque *change* made by the offset; the
  torque the position servo already produces (the load) is not zero. At engagement the filter
  states are reset and the torque τ₀ at that instant is latched, and the law runs on deviations
  from it: ``y1 = [1/D](2τ - τ_d - τ₀)`` (``τ_d - τ`` is unchanged). The torque then moves from τ₀
  to τ_d as exactly 1 - exp(-t/τ_c) on the nominal model. Run on absolute values with zero states
  (the literal law) it would first dip to 63 % of τ_max, treating the held load as a disturbance.
* **Hysteresis** (Eq. 3.15): on when |τ| > τ_max; off when |τ| < τ_max - τ_margin.
* **It never adds torque**: for pure-stiffness joints (k_i = k_d = 0, our stiff servos) the offset
  reduces |τ| only on one side of zero. When the load falls and the law would carry the offset
  through zero, i.e. start pushing the torque back up to τ_max, the limiter releases there (offset
  exactly zero, nothing to undo). Joints with a dynamic model (k_i or k_d ≠ 0, e.g. the thesis's
  free HRP-4R elbow, whose offset first runs the "wrong" way to brake its viscous torque) use the
  hysteresis alone.
* **Release**: the accumulated offset is not dropped (a jump in the reference would be a torque
  step on a stiff servo) and not kept (position tracking must resume): it decays to zero as a
  first-order lag of ``release_time_s`` with its speed capped at ``release_rate_rad_s``. If the
  load is still there the torque rises again as the offset unwinds, and the limiter re-engages
  (bumplessly) at |τ| > τ_max: the hysteresis band bounds that cycle.
* **Bounds**: the offset is clamped to ±``max_offset_rad`` and the output to the joint range (the
  backend rejects out-of-range references); while clamped, the filter is frozen (anti-windup).

Joint models for our robot: the joints are stiff position servos (kp ≈ 1e4-3e4 N m/rad, reflected
rotor inertia 0.2-1 kg m²). In a static contact the servo's torque answers the reference offset as
a spring, τ ≈ τ₀ + kp·Δq, and at the limiter's bandwidth (1/τ_c, a few rad/s) the servo's own
dynamics (time constants kv/kp and sqrt(J/kp), a few ms) are invisible: the model is a stiffness,
k_e = -k_s (Eq. 3.21's sign: a positive offset raises τ), k_d = k_i = 0. See
:func:`limiter_params_from_servo`. Thesis-style parameters (k_e, k_d, k_i or α, β, k_i) remain
available through :class:`LimiterParams`.

Vectorised over joints; the per-tick path has no Python loop over joints. No MuJoCo here.
Units: torque N m, angle rad, time s, k_e N m/rad, k_d N m s/rad, k_i N m s²/rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

ArrayLike = float | np.ndarray


@dataclass
class LimiterParams:
    """Per-joint joint model (Eq. 3.21) and controller settings.

    Attributes:
        k_e: stiffness term of Eq. 3.21 [N m/rad] (τ = -k_e·q + ...; negative for a joint whose
            torque rises with a positive offset, e.g. STARO's legs, our servos in contact).
        k_d: viscous term [N m s/rad].
        k_i: inertial term [N m s²/rad].
        tau_c: time constant of the target response 1/(1 + τ_c·s) (Eq. 3.16) [s], > 0.
        margin: hysteresis τ_margin of Eq. 3.15 [N m], >= 0.
    """

    k_e: np.ndarray
    k_d: np.ndarray
    k_i: np.ndarray
    tau_c: np.ndarray
    margin: np.ndarray

    def __post_init__(self) -> None:
        arrays = np.broadcast_arrays(*(np.asarray(getattr(self, k), dtype=float)
                                       for k in ("k_e", "k_d", "k_i", "tau_c", "margin")))
        for key, arr in zip(("k_e", "k_d", "k_i", "tau_c", "margin"), arrays):
            arr = np.atleast_1d(np.array(arr, dtype=float))
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"limiter parameter {key} is not finite")
            setattr(self, key, arr)
        if np.any(self.tau_c <= 0):
            raise ValueError("tau_c must be positive")
        if np.any(self.margin < 0):
            raise ValueError("margin must be >= 0")
        if np.any((self.k_i == 0) & (self.k_d == 0) & (self.k_e == 0)):
            raise ValueError("a joint model needs at least one of k_e, k_d, k_i non-zero")

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.k_e.size

    @classmethod
    def from_alpha_beta(cls, alpha: ArrayLike, beta: ArrayLike, k_i: ArrayLike, tau_c: ArrayLike,
                        margin: ArrayLike = 0.0) -> "LimiterParams":
        """Parameters in the thesis's Table 3.3 form: D(s) = (s + α)² - β² (Eq. 3.27).

        k_d = 2·α·k_i and k_e = k_i·(β² - α²), the inverse of α = k_d/(2k_i),
        β = sqrt(α² + k_e/k_i).
        """
        alpha, beta, k_i = (np.asarray(v, dtype=float) for v in (alpha, beta, k_i))
        return cls(k_i * (beta**2 - alpha**2), 2.0 * alpha * k_i, k_i, tau_c, margin)

    @property
    def alpha(self) -> np.ndarray:
        """α = k_d/(2·k_i) of Eq. 3.27 (NaN where k_i = 0)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.k_i != 0, self.k_d / (2.0 * np.where(self.k_i != 0, self.k_i, 1.0)), np.nan)

    @property
    def beta(self) -> np.ndarray:
        """β = sqrt(α² + k_e/k_i) of Eq. 3.27 (NaN where k_i = 0 or the root is imaginary)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            b2 = self.alpha**2 + self.k_e / np.where(self.k_i != 0, self.k_i, np.nan)
            return np.sqrt(np.where(b2 >= 0, b2, np.nan))

    @property
    def stiffness_only(self) -> np.ndarray:
        """Joints with the degenerate model k_i = k_d = 0 (§5.4)."""
        return (self.k_i == 0) & (self.k_d == 0)


def _servo_time_constant(J: np.ndarray, kv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Slowest time constant [s] of J·s² + kv·s + K (the servo pressing on its load)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = kv * kv - 4.0 * J * K
        over = (kv - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * J)  # slow real root, overdamped
        under = np.maximum(2.0 * J / kv, np.sqrt(J / K))  # envelope decay and period, underdamped
        tc = np.where(disc >= 0, 1.0 / over, under)
        return np.where(J > 0, tc, kv / K)


def limiter_params_from_servo(kp: ArrayLike, kv: ArrayLike, armature: ArrayLike, tau_c: ArrayLike, *,
                              env_stiffness: ArrayLike = np.inf, link_inertia: ArrayLike = 0.0,
                              margin: ArrayLike = 10.0, min_separation: float = 5.0) -> LimiterParams:
    """Limiter parameters for stiff position-servoed joints holding a quasi-static contact.

    Model: the servo (τ = kp·(q_ref + Δq - q) - kv·q̇) pushes through the joint on a load of
    stiffness ``env_stiffness`` (the contact and the structure behind it, seen at the joint). The
    torque's response to the offset Δq is then kp·Z/(Z + kp + kv·s), Z = J·s² + k_env; at
    frequencies well below the servo's own (sqrt(kp/J), kp/kv) this is the series stiffness
    k_s = kp·k_env/(kp + k_env), a spring: Eq. 3.21 with k_e = -k_s (a positive offset raises the
    torque), k_d = k_i = 0, and the degenerate law of §5.4. The neglected dynamics are faster than
    the target response by at least ``min_separation`` (the slowest time constant of
    J·s² + kv·s + kp + k_env; none for a rigid load, where the link does not move and τ = kp·Δq
    exactly), else this raises: a τ_c that close to the servo needs an identified dynamic model
    (Eq. 3.21 by regression, §5.5).

    Args:
        kp: servo stiffness at the joint [N m/rad], > 0.
        kv: servo damping at the joint [N m s/rad], >= 0.
        armature: reflected rotor inertia [kg m²].
        tau_c: target torque time constant (Eq. 3.16) [s]; e.g. 0.04-0.2 s (the thesis used 0.04 s
            for its quasi-static HRP-4R hip).
        env_stiffness: load stiffness at the joint [N m/rad] (default: rigid, k_s = kp).
        link_inertia: link inertia about the joint [kg m²], adds to the armature.
        margin: hysteresis τ_margin [N m].
        min_separation: required ratio of τ_c to the slowest servo time constant.

    Returns:
        :class:`LimiterParams` with k_e = -k_s, k_d = k_i = 0.

    Raises:
        ValueError: non-positive kp, or τ_c too close to the servo's time constants.
    """
    kp, kv, J, k_env, tau_c = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (
        kp, kv, np.asarray(armature, dtype=float) + np.asarray(link_inertia, dtype=float),
        env_stiffness, tau_c)))
    if np.any(kp <= 0) or np.any(kv < 0) or np.any(J < 0) or np.any(k_env <= 0):
        raise ValueError("need kp > 0, kv >= 0, inertia >= 0, env_stiffness > 0")
    rigid = np.isinf(k_env)
    k_fin = np.where(rigid, 0.0, k_env)
    k_s = np.where(rigid, kp, kp * k_fin / (kp + k_fin))
    slowest = np.where(rigid, 0.0, _servo_time_constant(J, kv, kp + k_fin))
    if np.any(tau_c < min_separation * slowest):
        raise ValueError(f"tau_c must be >= {min_separation} x the servo-and-load time constant "
                         f"(up to {slowest.max():.4f} s here) for the stiffness model")
    zero = np.zeros_like(kp)
    return LimiterParams(-k_s, zero, zero, tau_c, margin)


# ------------------------------------------------------------------------------------------------
# The law as a discrete filter (pure functions)
# ------------------------------------------------------------------------------------------------


def law_matrices(params: LimiterParams, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Discretise the 2-DOF law per joint (zero-order hold, exact matrix exponential).

    State x = (ζ, w, ẇ) with ζ = ∫u2 dt, inputs u = (u1, u2) = (2τ - τ_d - τ₀, τ_d - τ), and
    ``k_i·ẅ + k_d·ẇ - k_e·w = v``, ``v = -u1/τ_c + ζ/τ_c²``, ``ω = w`` (Eq. 3.23). Lower-order forms
    pad the unused states with zeros; the degenerate form has ω = -v/k_e as a direct feedthrough.

    Args:
        params: per-joint model and settings.
        dt: control period [s], > 0.

    Returns:
        ``(Ad, Bd, C, D)`` with shapes (n, 3, 3), (n, 3, 2), (n, 3), (n, 2):
        ``x' = Ad·x + Bd·u``, ``ω = C·x + D·u``.
    """
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    n = params.n
    Ad = np.zeros((n, 3, 3))
    Bd = np.zeros((n, 3, 2))
    C = np.zeros((n, 3))
    D = np.zeros((n, 2))
    for j in range(n):  # construction only (once per step length), not the per-tick path
        k_e, k_d, k_i, tc = params.k_e[j], params.k_d[j], params.k_i[j], params.tau_c[j]
        A = np.zeros((3, 3))
        B = np.zeros((3, 2))
        B[0, 1] = 1.0  # ζ' = u2
        if k_i != 0.0:
            A[1, 2] = 1.0
            A[2] = (1.0 / (k_i * tc**2), k_e / k_i, -k_d / k_i)
            B[2, 0] = -1.0 / (k_i * tc)
            C[j, 1] = 1.0
        elif k_d != 0.0:
            A[1, :2] = (1.0 / (k_d * tc**2), k_e / k_d)
            B[1, 0] = -1.0 / (k_d * tc)
            C[j, 1] = 1.0
        else:
            C[j, 0] = -1.0 / (k_e * tc**2)
            D[j, 0] = 1.0 / (k_e * tc)
        M = np.zeros((5, 5))
        M[:3, :3] = A * dt
        M[:3, 3:] = B * dt
        E = expm(M)
        Ad[j] = E[:3, :3]
        Bd[j] = E[:3, 3:]
    return Ad, Bd, C, D


def law_step(x: np.ndarray, u1: np.ndarray, u2: np.ndarray, Ad: np.ndarray, Bd: np.ndarray,
             C: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One tick of the discretised law for every joint.

    Args:
        x: filter states (n, 3).
        u1: 2τ - τ_d - τ₀ per joint [N m].
        u2: τ_d - τ per joint [N m].
        Ad, Bd, C, D: from :func:`law_matrices`.

    Returns:
        ``(x_next, omega)``: next states and the joint-velocity command ω [rad/s] for this tick.
    """
    u = np.stack((u1, u2), axis=-1)
    omega = np.einsum("ji,ji->j", C, x) + np.einsum("ji,ji->j", D, u)
    x_next = np.einsum("jab,jb->ja", Ad, x) + np.einsum("jab,jb->ja", Bd, u)
    return x_next, omega


def hysteresis(active: np.ndarray, abs_tau: np.ndarray, tau_max: np.ndarray,
               margin: np.ndarray) -> np.ndarray:
    """The switching rule of Eq. 3.15: on when |τ| > τ_max, off when |τ| < τ_max - τ_margin."""
    return np.where(active, abs_tau >= tau_max - margin, abs_tau > tau_max)


# ------------------------------------------------------------------------------------------------
# The stateful limiter
# ------------------------------------------------------------------------------------------------


class TorqueLimiter:
    """Per-joint thermal torque limiter on position-controlled joints (``thesis/ch3.md`` §4-5).

    Args:
        params: joint models and settings, one entry per joint.
        q_min: lower joint limits [rad] for the output (None: unbounded).
        q_max: upper joint limits [rad] for the output (None: unbounded).
        max_offset_rad: bound on |Δq| [rad] (a runaway guard: with our servos a useful offset is a
            few mrad; the thesis's free HRP-4R elbow reached 1.3 rad, pass np.inf for that).
        release_time_s: time constant of the offset's return to zero after release [s].
        release_rate_rad_s: cap on the speed of that return [rad/s].
        release_at_zero: per joint, release when the offset would cross zero (None: for the
            pure-stiffness joints, see the module notes).
    """

    def __init__(self, params: LimiterParams, *, q_min: np.ndarray | None = None,
                 q_max: np.ndarray | None = None, max_offset_rad: ArrayLike = 0.3,
                 release_time_s: float = 0.5, release_rate_rad_s: float = 0.2,
                 release_at_zero: np.ndarray | bool | None = None) -> None:
        n = params.n
        self.params = params
        self.q_min = None if q_min is None else np.broadcast_to(np.asarray(q_min, dtype=float), (n,)).copy()
        self.q_max = None if q_max is None else np.broadcast_to(np.asarray(q_max, dtype=float), (n,)).copy()
        bounded = self.q_min is not None or self.q_max is not None
        self._lo = (np.full(n, -np.inf) if self.q_min is None else self.q_min) if bounded else None
        self._hi = (np.full(n, np.inf) if self.q_max is None else self.q_max) if bounded else None
        self.max_offset = np.broadcast_to(np.asarray(max_offset_rad, dtype=float), (n,)).copy()
        if not (release_time_s > 0 and release_rate_rad_s > 0):
            raise ValueError("release_time_s and release_rate_rad_s must be positive")
        self.release_time_s = float(release_time_s)
        self.release_rate_rad_s = float(release_rate_rad_s)
        ra = params.stiffness_only if release_at_zero is None else release_at_zero
        self.release_at_zero = np.broadcast_to(np.asarray(ra, dtype=bool), (n,)).copy()
        # Direction of an offset that lowers |τ| on the stiffness model τ = τ₀ - k_e·Δq, per unit
        # sign(τ): sign(k_e). Zero where the model has no static gain.
        self._reduce_dir = np.sign(params.k_e)
        self._dt = -1.0
        self.reset()

    def reset(self) -> None:
        """Back to plain position control: no offset, limiter off, filter states zero."""
        n = self.params.n
        self._x = np.zeros((n, 3))
        self._offset = np.zeros(n)
        self._active = np.zeros(n, dtype=bool)
        self._tau0 = np.zeros(n)
        self._sign = np.ones(n)
        self._tau_d = np.zeros(n)
        self._busy = False  # any joint limited or still unwinding an offset
        self._keep_sign = np.zeros(n)

    @property
    def active(self) -> np.ndarray:
        """Per-joint mask: the limiter is holding the torque at τ_d (a copy)."""
        return self._active.copy()

    @property
    def offset(self) -> np.ndarray:
        """Current reference offset Δq per joint [rad] (a copy)."""
        return self._offset.copy()

    @property
    def tau_d(self) -> np.ndarray:
        """Last torque target sign(τ)·τ_max per joint [N m] (meaningful where active)."""
        return self._tau_d.copy()

    def update(self, q_ref: np.ndarray, tau_meas: np.ndarray, tau_max: np.ndarray,
               dt: float) -> np.ndarray:
        """One control tick: the position reference to send, with the limiting offsets added.

        Args:
            q_ref: joint references from the motion plan [rad].
            tau_meas: measured joint torques [N m].
            tau_max: thermal torque limits [N m] (Eq. 3.14), >= 0.
            dt: control period [s] (the law is rediscretised when it changes).

        Returns:
            q_ref + Δq [rad], the offset clipped so that it keeps the reference in the joint range
            when one was given. Where the limiter is off and the offset has decayed, this is q_ref
            unchanged.
        """
        n = self.params.n
        q_ref = np.asarray(q_ref, dtype=float)
        tau = np.asarray(tau_meas, dtype=float)
        tau_max = np.asarray(tau_max, dtype=float)
        if tau_max.shape != (n,):
            tau_max = np.broadcast_to(tau_max, (n,))
        if q_ref.shape != (n,) or tau.shape != (n,):
            raise ValueError(f"q_ref and tau_meas must have shape ({n},)")
        if dt != self._dt:
            self._set_dt(dt)
        abs_tau = np.abs(tau)
        # Fast path, the common case: nothing limited, no offset to unwind, nothing over its limit
        # (NaN compares false, so a bad reading cannot engage a joint).
        # (np.count_nonzero is the cheap "any" on 33 booleans; ndarray.any is a ufunc reduction.)
        if not self._busy and not np.count_nonzero(abs_tau > tau_max):
            return q_ref.copy()
        # A joint whose torque or limit reading is not finite keeps its state for this tick.
        all_valid = np.count_nonzero(np.isfinite(abs_tau + tau_max)) == n
        valid = None
        if not all_valid:
            valid = np.isfinite(abs_tau) & np.isfinite(tau_max)
            tau = np.where(valid, tau, self._tau0)
            abs_tau = np.abs(tau)
            tau_max = np.where(valid, tau_max, 0.0)
        was = self._active
        active = hysteresis(was, abs_tau, tau_max, self.params.margin)
        if not all_valid:
            active = np.where(valid, active, was)
        engaged = active & ~was
        if np.count_nonzero(engaged):  # bumpless: fresh filter, latch the torque and its sign
            self._x[engaged] = 0.0
            self._tau0[engaged] = tau[engaged]
            self._sign[engaged] = np.where(tau[engaged] < 0, -1.0, 1.0)
            # Sign an offset takes while it lowers |τ|, on joints that release at zero (else 0).
            self._keep_sign = self._sign * self._reduce_dir * self.release_at_zero
        tau_d = self._sign * tau_max
        self._tau_d = tau_d
        # The law (Eq. 3.23) as one product per joint: z = (x, u1, u2), x' = M·z, ω = c·z.
        z = self._z
        z[:, :3] = self._x
        z[:, 3] = 2.0 * tau - tau_d - self._tau0
        z[:, 4] = tau_d - tau
        omega = np.vecdot(self._cz, z)
        x_next = np.matvec(self._m, z)
        run = active if all_valid else active & valid
        dq = self._offset + omega * dt  # Eqs. 3.28-3.29: offsets accumulate in the reference
        # Never add torque on a stiffness joint: where the offset would cross zero, release there.
        crossed = run & (dq * self._keep_sign < 0)
        any_crossed = np.count_nonzero(crossed) > 0
        if any_crossed:
            active = active & ~crossed
            run = run & ~crossed
        dq_lim = np.minimum(np.maximum(dq, -self.max_offset), self.max_offset)
        # Released joints: the offset returns to zero, first-order with a capped speed.
        held = self._offset
        if any_crossed or np.count_nonzero(active) < n:
            step = np.minimum(np.abs(held) * self._release_gain, self.release_rate_rad_s * dt)
            decayed = held - np.sign(held) * step
            # Snap the tail of the exponential to zero (1 nrad is nothing to a joint) so a released
            # joint returns to exactly q_ref and to the fast path.
            decayed = np.where(crossed | (np.abs(decayed) < 1e-9), 0.0, decayed)
            held = np.where(active, held, decayed)
        offset = np.where(run, dq_lim, held)
        q_out = q_ref + offset
        free = run & (dq_lim == dq)
        if self._lo is not None:
            # An offset may not carry the reference out of the joint range (the backend rejects
            # it), nor further out when the plan itself is outside; it never moves a reference
            # it does not offset.
            lo, hi = np.minimum(self._lo, q_ref), np.maximum(self._hi, q_ref)
            # Clamped is decided on the comparison, not on (q_ref + dq) - q_ref == dq, which
            # rounding makes false on most ticks and which froze the law's integral.
            free &= (q_out >= lo) & (q_out <= hi)
            q_out = np.minimum(np.maximum(q_out, lo), hi)
            offset = q_out - q_ref  # what the joint really gets; never wind up beyond the range
        # Anti-windup: the filter of a clamped joint holds its state (released joints' states are
        # reset when they engage again).
        self._x = np.where(free[:, None], x_next, self._x)
        self._offset = offset
        self._active = active
        self._busy = np.count_nonzero(active) > 0 or np.count_nonzero(offset) > 0
        return q_out

    def _set_dt(self, dt: float) -> None:
        Ad, Bd, C, D = law_matrices(self.params, dt)
        self._m = np.concatenate((Ad, Bd), axis=2)  # (n, 3, 5)
        self._cz = np.concatenate((C, D), axis=1)  # (n, 5)
        self._z = np.zeros((self.params.n, 5))
        self._release_gain = -np.expm1(-dt / self.release_time_s)
        self._dt = dt


# ------------------------------------------------------------------------------------------------
# The nominal joint model (Eq. 3.21) as a simulator, for tests and tuning
# ------------------------------------------------------------------------------------------------


class JointModel:
    """Eq. 3.21 as a plant: τ = τ_bias - k_e·q + k_d·q̇ + k_i·q̈, q = the reference offset.

    The offset sequence is differentiated by backward differences, as a controller sampling at dt
    would see it. ``tau_bias`` is the torque the position servo produces without an offset (the
    load), constant or changed between steps.

    Args:
        k_e, k_d, k_i: the joint model per joint (see :class:`LimiterParams`).
        tau_bias: torque at zero offset [N m].
    """

    def __init__(self, k_e: ArrayLike, k_d: ArrayLike, k_i: ArrayLike, tau_bias: ArrayLike = 0.0) -> None:
        self.k_e, self.k_d, self.k_i = (np.atleast_1d(np.asarray(v, dtype=float)) for v in (k_e, k_d, k_i))
        n = np.broadcast_shapes(self.k_e.shape, self.k_d.shape, self.k_i.shape)
        self.tau_bias = np.broadcast_to(np.asarray(tau_bias, dtype=float), n).copy()
        self._q = np.zeros(n)
        self._q1 = np.zeros(n)
        self._q2 = np.zeros(n)
        self.tau = self.tau_bias.copy()

    def step(self, q: np.ndarray, dt: float) -> np.ndarray:
        """Apply offset ``q`` [rad] for the next sample; returns the torque there [N m]."""
        self._q2, self._q1, self._q = self._q1, self._q, np.asarray(q, dtype=float)
        qd = (self._q - self._q1) / dt
        qdd = (self._q - 2.0 * self._q1 + self._q2) / dt**2
        self.tau = self.tau_bias - self.k_e * self._q + self.k_d * qd + self.k_i * qdd
        return self.tau.copy()


def step_response(params: LimiterParams, tau_d: ArrayLike, t_end: float, dt: float = 1e-3
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closed loop of the law (Eq. 3.23) and the nominal joint model for a step in τ_d.

    Zero initial torque and states, so the ideal answer is τ(t) = τ_d·(1 - exp(-t/τ_c)) (Eq. 3.16;
    ``thesis/ch3.md`` §8.3 item 4).

    Returns:
        ``(t, tau, dq)``: times [s] (m,), torques [N m] (m, n) and offsets [rad] (m, n), from t = 0.
    """
    Ad, Bd, C, D = law_matrices(params, dt)
    plant = JointModel(params.k_e, params.k_d, params.k_i)
    tau_d = np.broadcast_to(np.asarray(tau_d, dtype=float), (params.n,))
    m = int(round(t_end / dt)) + 1
    x = np.zeros((params.n, 3))
    q = np.zeros(params.n)
    taus = np.zeros((m, params.n))
    dqs = np.zeros((m, params.n))
    tau = plant.tau
    for k in range(m):
        taus[k], dqs[k] = tau, q
        x, omega = law_step(x, 2.0 * tau - tau_d, tau_d - tau, Ad, Bd, C, D)
        q = q + omega * dt
        tau = plant.step(q, dt)
    return np.arange(m) * dt, taus, dqs
