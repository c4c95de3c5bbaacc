"""Per-joint motor temperature estimate and the online thermal torque limit (thesis ch. 3).

The estimator is the thesis's lumped single-node model (``thesis/ch3.md`` §1.2, Eq. 3.4) driven by
joint torque instead of motor current (Eq. 3.12)::

    dT/dt = k_h * tau**2 - k_c * (T - T_a)

with ``k_h`` the torque-based heat coefficient K'_h [°C/(N² m² s)] and ``k_c`` the radiation
coefficient K_c [1/s] (1/k_c is the thermal time constant). From the estimate it computes the largest
torque that keeps the temperature under ``T_max`` over a look-ahead horizon (Eq. 3.14), which the
control layer's torque limiter (``keizoku.control.torque_limiter``) enforces.

**Documented corrections of the heat input** (three parameters per joint class, each optional;
all zero is exactly the thesis's model). The node and its cooling, Eq. 3.4, and the limit's form, Eq. 3.14,
stay; only the heat term of Eq. 3.2, Q_g = R_e·I²·Δt, is made more faithful to the three-part
motor of Fig. 3.3 (left) that the thesis simplified away::

    q_in  = k_h·tau²·(1 + alpha·(T_w - T_a))     copper loss at the winding temperature (Eq. 3.2, R_e(T_w))
    T_w   = T + (rho/k_c)·q                      winding above the node by the heat flowing out of it
    dq/dt = (q_in - q)/lag_s                     the heat reaches the node through the winding's lag
    dT/dt = q - k_c·(T - T_a)                    Eq. 3.4

* ``alpha`` [1/K]: copper resistance rises ≈ 0.39 %/K, so a motor at 100 °C heats ≈ 30 % faster per
  N m² than at 25 °C. The thesis's one-coefficient model matched its thermocouple within ≈ 1 °C at
  a 24 °C rise; over a swing from ambient to T_max a single k_h cannot (measured against the
  simulator's plant over the 30-minute benchmark: 7-9 °C with the thesis's model).
* ``winding_ratio`` (rho): the copper sits in the winding, which runs above the housing by the
  winding-to-housing resistance times the heat it passes on: rho = R_wh/R_ha, the winding's
  steady rise over the node's. With alpha alone (copper at the node temperature) the error stays
  ≈ 2 °C: in a heavy hold the winding leads the housing by 20 °C and more before the housing
  catches up.
* ``winding_lag_s``: heat made in the winding reaches the node through the winding's own thermal
  time constant (C_w·R_wh, a few seconds), and the winding's excess builds up and decays with
  it; without the lag the node responds too early to every load step (≈ 1.4 °C of error over
  the benchmark profile), and with the winding excess taken as instantaneous rather than lagged
  the copper term overshoots every load step (0.26-0.82 °C over the benchmark's seeds 0-4).

All three are identified from heating and cooling runs (:func:`identify_corrected`, Eqs. 3.5-3.10
extended: the cooling curve's fast start gives the lag, the heating curve's slower decay than the
cooling curve's gives alpha, a second heating load separates rho from k_h), so nothing is taken from
the simulator's plant. With them the identified estimator tracks the plant's housing within
0.10-0.19 °C over the 30-minute benchmark (``keizoku bench thermal``, seeds 0-4); the
correction is what identification (``keizoku identify thermal``) writes by default,
``--thesis-model`` fits k_h and k_c alone. (The robot's parameter file as committed still holds
the thesis-derived priors, corrections 0, until the tool is run on it.) The limit (Eq. 3.14) keeps the thesis's form with the heat coefficient at the estimated
temperature (:func:`torque_limit`); the winding lag (seconds) is ignored against the 120 s horizon.

Layout: pure functions over numpy arrays (vectorised over joints; no Python loop over joints on the
per-tick path) and thin stateful wrappers:

* :func:`thermal_step`, :func:`corrected_step`, :func:`torque_limit` - the model and Eq. 3.14;
* :func:`fit_cooling`, :func:`fit_heating`, :func:`identify` - the thesis's identification
  (Eqs. 3.5-3.10); :func:`fit_cooling_lagged`, :func:`fit_heating_lagged`,
  :func:`identify_corrected` - the same with the corrections;
* :class:`ThermalParams`, :func:`load_thermal_params`, :func:`write_identified` - the per-joint
  parameters, kept by joint class in ``keizoku/robot/thermal_params.yaml``;
* :class:`ThermalEstimator` - the per-tick estimator with checkpointable state;
* :func:`high_load_profile` - a deterministic 30-minute torque profile for tests and benchmarks.

What the estimate means: a single node stands for winding and housing together (the thesis's
simplification). Identified against the housing sensor (as the thesis validated it against a
thermocouple on the housing, and as JAXON's drives carry a housing thermistor), it tracks the housing;
with the winding correction :attr:`ThermalEstimator.winding_temperature` also estimates the winding.
``T_max`` (100 °C by default) is on the node, set with margin below the drives' winding cut-off
(150-155 °C): see ``keizoku.sim.thermal_plant`` for the size of that gap.

Units: temperatures in °C, torques in N m, times in s, k_h in °C/(N² m² s), k_c in 1/s, alpha 1/K.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from keizoku.robot.description import DRIVES, JOINT_NAMES, JOINTS

PARAMS_PATH = Path(__file__).resolve().parents[1] / "robot" / "thermal_params.yaml"
SCHEMA = "keizoku.thermal_params/1"
DEFAULT_T_MAX_C = 100.0
DEFAULT_T_A_C = 25.0
DEFAULT_HORIZON_S = 120.0  # the thesis's look-ahead Δt of Eqs. 3.13-3.14 in every experiment
COPPER_ALPHA_PER_K = 0.0039  # copper's resistance coefficient (referred to 20 °C): a physical constant
_MIN_DENOM = 0.05  # floor of 1 - alpha·rho·u/k_c: heating that would outrun cooling is clamped

ArrayLike = float | Sequence[float] | np.ndarray


# ------------------------------------------------------------------------------------------------
# The model (Eq. 3.4 with Eq. 3.12, and the corrected heat input) and the limit (Eq. 3.14)
# ------------------------------------------------------------------------------------------------


def exact_gain(rate: ArrayLike, dt: float) -> np.ndarray:
    """The step factor φ = (1 - exp(-rate·dt)) / rate [s] of the exact discretisation.

    With it the exact solution of Eq. 3.4 for a torque held constant over ``dt`` reads
    ``T + (k_h·tau² - k_c·(T - T_a))·φ``: Euler's step with ``dt`` replaced by φ (φ → dt as
    rate·dt → 0). ``expm1`` keeps it accurate for small rate·dt; it is also right for rate <= 0
    (no cooling, or the copper correction's heating outgrowing the cooling), where φ >= dt.

    Args:
        rate: decay rate of the temperature rise [1/s] (k_c for the thesis model), per joint.
        dt: step [s], >= 0.
    """
    rate = np.asarray(rate, dtype=float)
    x = rate * dt
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        phi = np.where(np.abs(x) > 1e-12, -np.expm1(-x) / np.where(rate != 0, rate, 1.0), dt)
    return phi


def heat_input_terms(tau: ArrayLike, k_h: ArrayLike, k_c: ArrayLike, alpha: ArrayLike = 0.0,
                     winding_ratio: ArrayLike = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The corrected heat input without the winding lag, as ``q_in = a + b·(T - T_a)``.

    With no lag the heat flowing on is the heat made, q = q_in, so the module's
    ``q_in = k_h·tau²·(1 + alpha·(T_w - T_a))`` with ``T_w = T + (rho/k_c)·q_in`` solves to
    ``a = u/D``, ``b = alpha·u/D`` with ``u = k_h·tau²`` and ``D = 1 - alpha·rho·u/k_c`` (floored at
    0.05: a torque whose copper loss would outrun any cooling). This is also the lagged model's
    steady state. With alpha = 0 it is the thesis's heat term, a = k_h·tau², b = 0.

    Returns:
        ``(a [°C/s], b [1/s])`` per joint.
    """
    tau = np.asarray(tau, dtype=float)
    u = np.asarray(k_h) * tau * tau
    alpha = np.asarray(alpha, dtype=float)
    D = np.maximum(1.0 - alpha * np.asarray(winding_ratio) * u / np.asarray(k_c), _MIN_DENOM)
    a = u / D
    return a, alpha * a


def thermal_step(T: ArrayLike, tau: ArrayLike, k_h: ArrayLike, k_c: ArrayLike, T_a: ArrayLike,
                 dt: float, alpha: ArrayLike = 0.0, winding_ratio: ArrayLike = 0.0) -> np.ndarray:
    """Advance the lumped temperature by ``dt`` under a torque held constant over the step.

    Eq. 3.4 in the torque form of Eq. 3.12, ``dT/dt = k_h·tau² - k_c·(T - T_a)``, solved exactly for
    piecewise-constant torque (``thesis/ch3.md`` §8.1): ``T' = T_ss + (T - T_ss)·exp(-k_c·dt)`` with
    ``T_ss = T_a + k_h·tau²/k_c``. Unlike the thesis's Euler update it is exact for any step, so
    the estimator may run at the control rate or much slower with the same result.

    Optional copper correction (not in the thesis; ``alpha = 0`` is exactly Eq. 3.4): winding
    resistance, hence the heat coefficient, grows with temperature,
    ``k_h(T) = k_h·(1 + alpha·(T_w - T_a))`` (copper: 0.0039/K), so k_h is the value with the motor
    at ambient; ``T_w = T`` unless ``winding_ratio`` puts the winding above the node (see
    :func:`heat_input_terms`). The model stays linear in T for a constant torque, with the rise
    decaying at ``k_c - b``, and the same exact step applies. (No winding lag here: that needs a
    second state, :func:`corrected_step`.)

    Args:
        T: temperature now [°C], per joint.
        tau: joint torque over the step [N m], per joint (its sign does not matter).
        k_h: heat coefficient K'_h [°C/(N² m² s)] (at ambient when alpha > 0), per joint.
        k_c: radiation coefficient K_c [1/s], per joint.
        T_a: ambient temperature [°C].
        dt: step [s].
        alpha: temperature coefficient of k_h [1/K], per joint (default 0: the thesis model).
        winding_ratio: winding rise over the node's, at steady state (rho; default 0).

    Returns:
        The temperature after the step [°C], a new array.
    """
    T = np.asarray(T, dtype=float)
    a, b = heat_input_terms(tau, k_h, k_c, alpha, winding_ratio)
    rate = np.asarray(k_c) - b
    x = T - T_a
    return T + (a - rate * x) * exact_gain(rate, dt)


def lag_factors(lag_s: ArrayLike, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(g, m)`` of a first-order lag over a step: decay g = exp(-dt/lag), mean weight m.

    Over a step with the input held, the lag's output moves from q to ``q_in + (q - q_in)·g``, and
    its mean over the step is ``q_in + (q - q_in)·m`` with ``m = lag·(1 - g)/dt`` (both 0 for
    lag = 0: no lag; m = 1 for dt = 0).
    """
    lag = np.asarray(lag_s, dtype=float)
    if dt <= 0:
        return np.ones_like(lag), np.ones_like(lag)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(lag > 0, np.exp(-dt / np.where(lag > 0, lag, 1.0)), 0.0)
        m = np.where(lag > 0, -np.expm1(-dt / np.where(lag > 0, lag, 1.0)) * lag / dt, 0.0)
    return g, m


def corrected_step(T: ArrayLike, q: ArrayLike, tau: ArrayLike, k_h: ArrayLike, k_c: ArrayLike,
                   T_a: ArrayLike, dt: float, alpha: ArrayLike = 0.0, winding_ratio: ArrayLike = 0.0,
                   lag_s: ArrayLike = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """One step of the corrected model (module docstring): node temperature and lagged heat flow.

    The heat input ``q_in = k_h·tau²·(1 + alpha·(T - T_a) + (alpha·rho/k_c)·q)`` (copper at the
    winding temperature T + (rho/k_c)·q) is evaluated at the step's start; the lag's output ``q``
    then follows it exactly over the step, and the node integrates the lag's mean output exactly
    with Eq. 3.4's decay. Holding the copper feedback (through T and q) at its start value is
    the one approximation: it leaves the steady state exact; against 0.05 s steps, 0.5 s and
    2 s steps end a 400 s high-load profile within 5 mK and 20 mK (a test). The winding
    term stays below 1 (no thermal runaway) while alpha·rho·k_h·tau²/k_c < 1: for the identified
    JAXON classes ≤ 0.68 at the drives' torque limits. Joints with no lag use the closed form of
    :func:`heat_input_terms` (q = q_in).

    Args:
        T: node temperature [°C], per joint.
        q: heat flow reaching the node [°C/s] (the lag's state), per joint.
        tau, k_h, k_c, T_a, dt, alpha, winding_ratio: as :func:`thermal_step`.
        lag_s: the winding's lag [s] (0: none; then prefer :func:`thermal_step`, exact for any dt).

    Returns:
        ``(T, q)`` after the step, new arrays.
    """
    T = np.asarray(T, dtype=float)
    q = np.asarray(q, dtype=float)
    x = T - T_a
    lagged = np.asarray(lag_s) > 0
    tau = np.asarray(tau, dtype=float)
    u = np.asarray(k_h) * tau * tau
    alpha = np.asarray(alpha, dtype=float)
    c1 = alpha * np.asarray(winding_ratio) / np.asarray(k_c)
    q_lag = u * (1.0 + alpha * x + c1 * q)
    a, b = heat_input_terms(tau, k_h, k_c, alpha, winding_ratio)
    q_in = np.where(lagged, q_lag, a + b * x)
    g, m = lag_factors(lag_s, dt)
    d = q - q_in
    q_mean = q_in + d * m
    return T + (q_mean - np.asarray(k_c) * x) * exact_gain(k_c, dt), q_in + d * g


def winding_temperature(T: ArrayLike, q: ArrayLike, k_c: ArrayLike, winding_ratio: ArrayLike) -> np.ndarray:
    """Winding estimate T_w = T + (rho/k_c)·q [°C]: the node plus the winding's excess.

    At steady state the excess is rho times the node's rise (rho = R_wh/R_ha); ``q`` is the heat
    flow reaching the node (:func:`corrected_step`'s lag state, or q_in without a lag). The same
    T_w sets the copper resistance in the heat input.
    """
    return np.asarray(T, dtype=float) + np.asarray(winding_ratio) / np.asarray(k_c) * np.asarray(q)


def torque_limit(T: ArrayLike, T_max: ArrayLike, T_a: ArrayLike, k_h: ArrayLike, k_c: ArrayLike,
                 horizon: ArrayLike = DEFAULT_HORIZON_S, alpha: ArrayLike = 0.0,
                 winding_ratio: ArrayLike = 0.0) -> np.ndarray:
    """The online torque limit τ_max of Eq. 3.14 (torque form, so K'_h in place of K_h).

    ``tau_max = sqrt(max(0, ((T_max - T)/horizon + k_c·(T - T_a)) / k_h))``: the constant torque
    whose heating rate now would bring T to T_max after ``horizon`` seconds (Eq. 3.13). The bracket
    is clamped at zero (``thesis/ch3.md`` §4): above T_max it turns negative once
    ``(T - T_max)/horizon > k_c·(T - T_a)``, and the limit is then 0 N m rather than NaN.

    With the corrections the allowed heating rate q_a (the bracket) is matched by the corrected
    heat input (:func:`heat_input_terms`): ``k_h·tau²·((1 + alpha·(T - T_a)) + alpha·rho·q_a/k_c)
    = q_a`` - the heat coefficient at the winding temperature that torque would bring. With
    rho = 0 that is k_h·(1 + alpha·(T - T_a)) in k_h's place.

    Args:
        T: estimated temperature [°C], per joint.
        T_max: temperature limit [°C].
        T_a: ambient temperature [°C].
        k_h: heat coefficient K'_h [°C/(N² m² s)], > 0.
        k_c: radiation coefficient K_c [1/s].
        horizon: look-ahead Δt of Eq. 3.13 [s], > 0 (thesis: 120 s).
        alpha: temperature coefficient of k_h [1/K] (default 0: the thesis's Eq. 3.14).
        winding_ratio: rho of :func:`heat_input_terms` (default 0).

    Returns:
        τ_max [N m] >= 0 per joint (an array; never NaN for finite inputs).
    """
    T = np.asarray(T, dtype=float)
    x = T - T_a
    bracket = np.maximum((np.asarray(T_max) - T) / np.asarray(horizon) + np.asarray(k_c) * x, 0.0)
    alpha = np.asarray(alpha, dtype=float)
    coef = np.maximum(1.0 + alpha * x, 1e-3) + alpha * np.asarray(winding_ratio) * bracket / np.asarray(k_c)
    return np.sqrt(bracket / (np.asarray(k_h) * coef))


def steady_rise(k_h: ArrayLike, k_c: ArrayLike, tau: ArrayLike, alpha: ArrayLike = 0.0,
                winding_ratio: ArrayLike = 0.0) -> np.ndarray:
    """Steady-state rise above ambient [°C] under a constant torque: k_h·tau²/k_c (Eq. 3.5).

    With the corrections: u/(k_c - alpha·(1 + rho)·u), u = k_h·tau² (inf where heating outgrows
    cooling).
    """
    u = np.asarray(k_h) * np.asarray(tau, dtype=float) ** 2
    rate = np.asarray(k_c) - np.asarray(alpha) * (1.0 + np.asarray(winding_ratio)) * u
    with np.errstate(divide="ignore"):
        return np.where(rate > 0, u / np.where(rate > 0, rate, 1.0), np.inf)


def continuous_torque(k_h: ArrayLike, k_c: ArrayLike, T_max: ArrayLike, T_a: ArrayLike,
                      alpha: ArrayLike = 0.0, winding_ratio: ArrayLike = 0.0) -> np.ndarray:
    """The torque that can be held forever [N m]: its steady state is T_max (Eq. 3.14 at T = T_max)."""
    rise = np.asarray(T_max) - np.asarray(T_a)
    return np.sqrt(np.asarray(k_c) * rise / (np.asarray(k_h) * (
        1.0 + np.asarray(alpha) * (1.0 + np.asarray(winding_ratio)) * rise)))


# ------------------------------------------------------------------------------------------------
# Identification (Eqs. 3.5-3.10)
# ------------------------------------------------------------------------------------------------


def _clean(t: ArrayLike, T: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float).ravel()
    T = np.asarray(T, dtype=float).ravel()
    if t.shape != T.shape:
        raise ValueError(f"t and T differ in length ({t.size} vs {T.size})")
    ok = np.isfinite(t) & np.isfinite(T)  # drop sensor dropouts rather than fail the fit
    t, T = t[ok], T[ok]
    if t.size < 4:
        raise ValueError("need at least 4 finite samples to fit a thermal curve")
    order = np.argsort(t, kind="stable")
    return t[order] - t[order][0], T[order]  # fit from the run's own start: well conditioned


def fit_cooling(t: ArrayLike, T: ArrayLike, T_a: float) -> float:
    """K_c from a cooling run (zero load), by fitting T - T_a = a₁·exp(-b·t) (Eqs. 3.7-3.8).

    A log-linear least-squares fit (weighted by the rise squared, which undoes the log's
    amplification of noise near ambient) gives the start; ``scipy.optimize.curve_fit`` then fits the
    exponential itself, so additive sensor noise enters unweighted and unbiased.

    Args:
        t: sample times [s] (any origin; sorted here).
        T: measured temperature [°C], starting hot.
        T_a: ambient temperature [°C].

    Returns:
        K_c = b [1/s].

    Raises:
        ValueError: too few samples, or the run does not cool towards T_a.
    """
    t, T = _clean(t, T)
    y = T - T_a
    y0 = float(np.max(y[: max(3, y.size // 50)]))
    if y0 <= 0:
        raise ValueError("cooling run starts at or below ambient")
    use = y > 0.1 * y0  # the log of readings near ambient is mostly noise
    if use.sum() < 3:
        raise ValueError("cooling run has too few samples above ambient")
    w = y[use] ** 2
    A = np.stack([np.ones(use.sum()), -t[use]], axis=1) * np.sqrt(w)[:, None]
    (log_a, b0), *_ = np.linalg.lstsq(A, np.log(y[use]) * np.sqrt(w), rcond=None)
    if not b0 > 0:
        raise ValueError("cooling run does not decay")

    from scipy.optimize import curve_fit  # offline only: not imported on the per-tick path

    def model(tt: np.ndarray, a: float, b: float) -> np.ndarray:
        return a * np.exp(-b * tt)

    (a, b), _ = curve_fit(model, t, y, p0=(math.exp(log_a), b0),
                          bounds=([0.0, 0.0], [np.inf, np.inf]), x_scale=(y0, b0))
    return float(b)


def fit_heating(t: ArrayLike, T: ArrayLike, T_a: float, k_c: float) -> float:
    """Steady rise c from a constant-load heating run with K_c fixed (Eqs. 3.6, 3.9).

    With K_c known, f₂(t) = a₂·exp(-K_c·t) + c is linear in (a₂, c): ordinary least squares, no
    iteration and no start value to get wrong.

    Args:
        t: sample times [s].
        T: measured temperature [°C] under the constant load.
        T_a: ambient temperature [°C].
        k_c: radiation coefficient from :func:`fit_cooling` [1/s] (more generally: the decay rate
            of the heating curve).

    Returns:
        c = steady-state rise above ambient [°C] (R·R_e·I_c² of Eq. 3.5).
    """
    t, T = _clean(t, T)
    A = np.stack([np.exp(-k_c * t), np.ones_like(t)], axis=1)
    (_, c), *_ = np.linalg.lstsq(A, T - T_a, rcond=None)
    return float(c)


def identify(heating_t: ArrayLike, heating_T: ArrayLike, cooling_t: ArrayLike, cooling_T: ArrayLike,
             T_a: float | ArrayLike, tau_load: float | ArrayLike,
             alpha: float | ArrayLike = 0.0) -> tuple[Any, Any]:
    """K'_h and K_c from a heating and a cooling run (Eqs. 3.8-3.10 in the torque form, Eq. 3.12).

    K_c from the cooling curve (Eq. 3.8), c from the heating curve with K_c fixed (Eq. 3.9), then
    K'_h = c·K_c/tau_load² (Eq. 3.10 with torque for current). This is an offline tool: with 2-D
    temperature arrays (samples × joints) it fits each column in turn.

    With the copper correction of :func:`thermal_step` (alpha > 0, a known physical constant, not
    fitted) the cooling fit is unchanged (no current, no copper loss); the heating curve then
    decays at k_c - alpha·k_h·tau² and settles where k_h·tau²·(1 + alpha·c) = k_c·c, so c and k_h
    are found by a short fixed-point iteration (a few passes converge to float precision for
    physical values).

    Args:
        heating_t: heating-run sample times [s].
        heating_T: heating-run temperatures [°C], shape (n,) or (n, joints).
        cooling_t: cooling-run sample times [s].
        cooling_T: cooling-run temperatures [°C], shape (m,) or (m, joints).
        T_a: ambient temperature [°C], scalar or per joint.
        tau_load: the constant load torque of the heating run [N m] (the thesis used the mean
            measured torque), scalar or per joint.
        alpha: temperature coefficient of k_h [1/K] the estimator will use (default 0: thesis).

    Returns:
        ``(k_h, k_c)``: floats for 1-D runs, per-joint arrays for 2-D runs.
    """
    hT = np.asarray(heating_T, dtype=float)
    cT = np.asarray(cooling_T, dtype=float)
    if hT.ndim == 1 and cT.ndim == 1:
        tau = float(tau_load)
        if tau == 0.0:
            raise ValueError("tau_load must be non-zero")
        a = float(alpha)
        k_c = fit_cooling(cooling_t, cT, float(T_a))
        rate, k_h = k_c, 0.0
        for _ in range(1 if a == 0.0 else 20):
            c = fit_heating(heating_t, hT, float(T_a), rate)
            k_h_new = c * k_c / (tau**2 * (1.0 + a * c))
            converged = abs(k_h_new - k_h) <= 1e-12 * abs(k_h_new)
            k_h = k_h_new
            rate = k_c - a * k_h * tau**2
            if converged or not rate > 0:
                break
        return k_h, k_c
    if hT.ndim != 2 or cT.ndim != 2 or hT.shape[1] != cT.shape[1]:
        raise ValueError("heating_T and cooling_T must both be (samples,) or (samples, joints)")
    n = hT.shape[1]
    T_a_j = np.broadcast_to(np.asarray(T_a, dtype=float), (n,))
    tau_j = np.broadcast_to(np.asarray(tau_load, dtype=float), (n,))
    a_j = np.broadcast_to(np.asarray(alpha, dtype=float), (n,))
    out = [identify(heating_t, hT[:, j], cooling_t, cT[:, j], T_a_j[j], tau_j[j], a_j[j])
           for j in range(n)]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


# -- the corrected model's identification ----------------------------------------------------------


def fit_cooling_lagged(t: ArrayLike, T: ArrayLike, T_a: float) -> tuple[float, float]:
    """K_c and the winding lag from a cooling run: T - T_a = a·exp(-K_c·t) + b·exp(-t/lag).

    Eq. 3.8 with the second mode the winding lag adds: at the start of cooling the winding is
    still hotter than the node, so heat keeps arriving for a few lag times and the curve starts
    flat (b < 0). Started from Eq. 3.8's single exponential. Where the data show no such mode
    (|b| under 0.2 % of the rise, e.g. a lumped motor) the lag is reported as 0.

    Returns:
        ``(k_c [1/s], lag_s [s])``.

    Raises:
        ValueError: as :func:`fit_cooling`.
    """
    from scipy.optimize import least_squares  # offline only

    k_c0 = fit_cooling(t, T, T_a)
    t, T = _clean(t, T)
    y = T - T_a
    y0 = float(np.max(y[: max(3, y.size // 50)]))
    dt = float(np.median(np.diff(t)))
    lag0 = max(3.0 * dt, 3.0)

    def resid(p: np.ndarray) -> np.ndarray:
        a, k_c, b, lag = p
        return a * np.exp(-k_c * t) + b * np.exp(-t / lag) - y

    hi_lag = max(0.2 / k_c0, 2.0 * lag0)
    r = least_squares(resid, [y0, k_c0, -k_c0 * lag0 * y0, lag0],
                      bounds=([0.0, 0.0, -y0, 0.05 * dt], [np.inf, 1.0, 0.0, hi_lag]),
                      x_scale=[y0, k_c0, max(1e-3 * y0, 1e-3), lag0])
    _, k_c, b, lag = (float(v) for v in r.x)
    if not (r.success and k_c > 0):
        return k_c0, 0.0
    if abs(b) < 2e-3 * y0:
        return k_c0, 0.0
    return k_c, lag


def _heating_curve(t: np.ndarray, c: float, b: float, k_c: float, lag_s: float) -> np.ndarray:
    # The corrected model from rest at ambient under a constant torque: states (x, q), x' = q - k_c x,
    # q' = (a + b x - q)/lag with a = c (k_c - b). Two real modes (rates l1 < l2); x(0) = x'(0) = 0.
    r = k_c - b
    if lag_s <= 0:
        return c * -np.expm1(-r * t)
    s = 1.0 / lag_s + k_c
    det = r / lag_s
    disc = math.sqrt(max(s * s / 4.0 - det, 0.0))
    l1, l2 = s / 2.0 - disc, s / 2.0 + disc
    return c * (1.0 - (l2 * np.exp(-l1 * t) - l1 * np.exp(-l2 * t)) / (l2 - l1))


def fit_heating_lagged(t: ArrayLike, T: ArrayLike, T_a: float, k_c: float,
                       lag_s: float = 0.0) -> tuple[float, float]:
    """Steady rise c and copper feedback b from a heating run from rest at ambient (Eq. 3.9 extended).

    With the copper correction the heating curve decays at k_c - b, slower than the cooling curve's
    k_c (b = alpha·u/D, :func:`heat_input_terms`), and starts flat through the winding lag; K_c and
    the lag are fixed from the cooling fit, as Eq. 3.9 fixes K_c.

    Returns:
        ``(c [°C], b [1/s])``.

    Raises:
        ValueError: too few samples, or a run that does not start at ambient.
    """
    from scipy.optimize import least_squares  # offline only

    t, T = _clean(t, T)
    y = T - T_a
    if abs(float(np.median(y[:3]))) > max(0.5, 0.05 * float(np.max(np.abs(y)))):
        raise ValueError("heating run must start at rest at ambient")
    c0 = fit_heating(t, T, T_a, 0.8 * k_c)
    if not c0 > 0:
        raise ValueError("heating run does not heat")
    r = least_squares(lambda p: _heating_curve(t, p[0], p[1], k_c, lag_s) - y, [c0, 0.1 * k_c],
                      bounds=([0.0, -k_c], [np.inf, 0.99 * k_c]), x_scale=[c0, 0.1 * k_c])
    return float(r.x[0]), float(r.x[1])


def identify_corrected(heating_runs: Sequence[tuple[ArrayLike, ArrayLike, float]],
                       cooling_t: ArrayLike, cooling_T: ArrayLike, T_a: float,
                       alpha: float | None = None) -> dict[str, Any]:
    """All of the corrected model's parameters from heating runs and a cooling run (one joint).

    The thesis's procedure (Eqs. 3.5-3.10) extended step by step:

    1. cooling run -> K_c (Eq. 3.8) and the winding lag (:func:`fit_cooling_lagged`);
    2. each heating run at its constant torque tau_i, from rest at ambient -> steady rise c_i and
       copper feedback b_i with K_c and the lag fixed (Eq. 3.9; :func:`fit_heating_lagged`);
       a_i = c_i·(K_c - b_i) is the heating rate at ambient (Eq. 3.10's c·K_c when b = 0);
    3. alpha = b_i/a_i (the heating curve's slower decay), weighted to the hotter runs;
    4. a_i = k_h·tau_i²/(1 - alpha·rho·k_h·tau_i²/K_c), i.e. 1/a_i = 1/(k_h·tau_i²) - alpha·rho/K_c:
       with two or more loads a line fit gives k_h and rho; with one, rho = 0 and
       k_h = a/tau² (the thesis's Eq. 3.10 when alpha = 0 too);
    5. with rho > 0 the winding term shortens a heating curve's lag to lag/D_i
       (D_i = 1 - alpha·rho·k_h·tau_i²/K_c): steps 2-4 once more with those lags.

    Args:
        heating_runs: ``(t [s], T [°C], tau [N m])`` per heating run (1-D arrays).
        cooling_t: cooling-run sample times [s].
        cooling_T: cooling-run temperatures [°C], starting hot.
        T_a: ambient temperature [°C].
        alpha: fix the copper coefficient [1/K] instead of fitting it (e.g. 0.0039).

    Returns:
        ``{"k_h", "k_c", "alpha_per_k", "winding_ratio", "winding_lag_s", "time_constant_s",
        "heating": [{"tau_nm", "steady_rise_c", "decay_rate_per_s"}, ...]}``.

    Raises:
        ValueError: no heating run, a zero load, or runs the fits cannot use.
    """
    if not heating_runs:
        raise ValueError("need at least one heating run")
    k_c, lag = fit_cooling_lagged(cooling_t, cooling_T, T_a)
    for tau in (r[2] for r in heating_runs):
        if not (math.isfinite(float(tau)) and float(tau) != 0.0):
            raise ValueError("heating-run torque must be non-zero and finite")
    taus = np.array([abs(float(r[2])) for r in heating_runs])
    fixed_alpha = alpha
    D = np.ones_like(taus)
    for _ in range(2):  # the second pass fits each heating curve with its effective lag, lag/D_i
        cs, bs = np.empty_like(taus), np.empty_like(taus)
        for i, (t, T, _) in enumerate(heating_runs):
            cs[i], bs[i] = fit_heating_lagged(t, T, T_a, k_c, lag / D[i])
        as_ = cs * (k_c - bs)
        if fixed_alpha is None:
            w = cs**2  # the copper feedback's signal grows with the rise
            alpha = max(float(np.sum(w * bs / as_) / np.sum(w)), 0.0)
        alpha = float(alpha)
        rho = 0.0
        k_h = float(np.mean(as_ / taus**2))
        if len(taus) >= 2 and np.ptp(taus) > 0.1 * taus.max() and alpha > 0:
            A = np.stack([1.0 / taus**2, -np.ones_like(taus)], axis=1)
            (inv_kh, s), *_ = np.linalg.lstsq(A, 1.0 / as_, rcond=None)
            if inv_kh > 0 and s > 0:
                k_h, rho = 1.0 / float(inv_kh), float(s) * k_c / alpha
        D = np.maximum(1.0 - alpha * rho * k_h * taus**2 / k_c, _MIN_DENOM)
        if lag == 0.0 or rho == 0.0:
            break
    fits = list(zip(taus, cs, bs))
    if not (math.isfinite(k_h) and k_h > 0 and k_c > 0):
        raise ValueError(f"identification failed (k_h={k_h}, k_c={k_c}): check the runs' loads")
    return {"k_h": k_h, "k_c": float(k_c), "alpha_per_k": alpha, "winding_ratio": rho,
            "winding_lag_s": float(lag), "time_constant_s": 1.0 / float(k_c),
            "heating": [{"tau_nm": float(tau), "steady_rise_c": float(c), "decay_rate_per_s": float(k_c - b)}
                        for tau, c, b in fits]}


# ------------------------------------------------------------------------------------------------
# Parameters per joint, stored by joint class in keizoku/robot/thermal_params.yaml
# ------------------------------------------------------------------------------------------------

_JOINT_CLASS: dict[str, str] = {j.name: j.drive for j in JOINTS}
_CLASS_KEYS = ("k_h", "k_c", "T_max_c", "T_a_c", "horizon_s", "alpha_per_k", "winding_ratio",
               "winding_lag_s")

_HEADER = """\
# Thermal estimator parameters per joint class (keizoku.world_model.thermal; thesis ch. 3).
# Written by keizoku.world_model.thermal.save_thermal_file / write_identified: edit values freely,
# but comments other than this header are not kept when the identification tool rewrites the file.
#
# Model (Eq. 3.4 in the torque form of Eq. 3.12):  dT/dt = k_h * tau^2 - k_c * (T - T_a)
#   k_h        heat coefficient K'_h            [degC / (N^2 m^2 s)]
#   k_c        radiation coefficient K_c         [1/s]   (time constant 1/k_c)
#   T_max_c    limit on the estimate, Eq. 3.14   [degC]  (margin below the 150-155 degC winding cut-off)
#   T_a_c      ambient temperature               [degC]
#   horizon_s  look-ahead of Eq. 3.14            [s]     (thesis: 120 s)
# Optional corrections of the heat input (all 0 = the thesis's model; see the module docstring):
#   alpha_per_k    copper: k_h(T_w) = k_h*(1 + alpha*(T_w - T_a)), k_h at ambient   [1/K]
#   winding_ratio  winding above the node, T_w = T + (rho/k_c)*q_in (rho x steady rise) [-]
#   winding_lag_s  heat reaches the node through the winding's lag                  [s]
# `keizoku identify thermal` fits all of them (Eqs. 3.5-3.10 extended; --thesis-model: k_h, k_c only).
# Classes are the drive classes of keizoku/robot/description.py (DRIVES). `defaults` fill keys a
# class leaves out; `joints` may override single joints by name (same keys).
"""


@dataclass
class ThermalParams:
    """Per-joint thermal parameters (arrays aligned with ``joint_names``).

    Attributes:
        joint_names: joint names, in the order of every array here.
        joint_classes: the drive class of each joint (the YAML's key).
        k_h: heat coefficient K'_h [°C/(N² m² s)] (Eq. 3.12).
        k_c: radiation coefficient K_c [1/s] (Eq. 3.4).
        T_max: limit on the estimate [°C] (Eq. 3.14).
        T_a: ambient temperature [°C].
        horizon: look-ahead Δt of Eq. 3.14 [s].
        alpha: temperature coefficient of k_h [1/K] (0: the thesis's model; see
            :func:`thermal_step`).
        sources: where each class's values came from (thesis table, identification run, ...).
        winding_ratio: the winding's rise over the node's at steady state, rho
            (:func:`heat_input_terms`; 0: copper at the node temperature).
        winding_lag_s: the winding's lag [s] (:func:`corrected_step`; 0: none).
    """

    joint_names: tuple[str, ...]
    joint_classes: tuple[str, ...]
    k_h: np.ndarray
    k_c: np.ndarray
    T_max: np.ndarray
    T_a: np.ndarray
    horizon: np.ndarray
    alpha: np.ndarray | float = 0.0
    sources: dict[str, str] = field(default_factory=dict)
    winding_ratio: np.ndarray | float = 0.0
    winding_lag_s: np.ndarray | float = 0.0

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        if len(self.joint_classes) != n:
            raise ValueError("joint_classes and joint_names differ in length")
        for key in ("k_h", "k_c", "T_max", "T_a", "horizon", "alpha", "winding_ratio", "winding_lag_s"):
            arr = np.array(np.broadcast_to(np.asarray(getattr(self, key), dtype=float), (n,)))
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"thermal parameter {key} is not finite")
            setattr(self, key, arr)
        if np.any(self.k_h <= 0) or np.any(self.k_c <= 0) or np.any(self.horizon <= 0):
            raise ValueError("k_h, k_c and horizon must be positive")
        if np.any(self.T_max <= self.T_a):
            raise ValueError("T_max must be above T_a")
        if np.any(self.alpha < 0) or np.any(self.winding_ratio < 0) or np.any(self.winding_lag_s < 0):
            raise ValueError("alpha_per_k, winding_ratio and winding_lag_s must be >= 0")

    @property
    def corrected(self) -> bool:
        """Whether any joint uses a correction of the heat input (else: the thesis's model)."""
        return bool(np.any(self.alpha != 0) or np.any(self.winding_lag_s != 0))

    def index(self, name: str) -> int:
        """Position of joint ``name`` in the arrays."""
        return self.joint_names.index(name)

    def continuous_torque(self) -> np.ndarray:
        """Torque each joint can hold forever without passing T_max [N m]."""
        return continuous_torque(self.k_h, self.k_c, self.T_max, self.T_a, self.alpha, self.winding_ratio)

    def to_dict(self) -> dict[str, Any]:
        """The YAML document for these parameters (classes; joints that differ from their class)."""
        classes: dict[str, dict[str, Any]] = {}
        first: dict[str, int] = {}
        for i, cls in enumerate(self.joint_classes):
            if cls not in first:
                first[cls] = i
                classes[cls] = self._entry(i)
                if cls in self.sources:
                    classes[cls]["source"] = self.sources[cls]
        joints = {}
        for i, (name, cls) in enumerate(zip(self.joint_names, self.joint_classes)):
            entry = self._entry(i)
            if any(entry[k] != classes[cls][k] for k in _CLASS_KEYS):
                joints[name] = entry
        doc: dict[str, Any] = {"schema": SCHEMA, "classes": classes}
        if joints:
            doc["joints"] = joints
        return doc

    def _entry(self, i: int) -> dict[str, float]:
        return {"k_h": float(self.k_h[i]), "k_c": float(self.k_c[i]), "T_max_c": float(self.T_max[i]),
                "T_a_c": float(self.T_a[i]), "horizon_s": float(self.horizon[i]),
                "alpha_per_k": float(self.alpha[i]), "winding_ratio": float(self.winding_ratio[i]),
                "winding_lag_s": float(self.winding_lag_s[i])}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write these parameters to ``path`` atomically (see :func:`save_thermal_file`).

        The file holds only the classes of these joints: to change one class of the robot's file,
        use :func:`write_identified`.
        """
        save_thermal_file(path, self.to_dict())


def read_thermal_file(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The raw YAML document of a thermal-parameter file, checked for shape.

    Raises:
        ValueError: a missing or unreadable file, not YAML, not a mapping, wrong schema, or a
            class entry that is not a mapping (messages are one line, for the CLI).
    """
    path = Path(path) if path is not None else PARAMS_PATH
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: no such thermal parameter file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the thermal parameter file ({exc})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" at line {where.line + 1}" if where is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise ValueError(f"{path}: not valid YAML{at} ({problem})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("classes"), dict):
        raise ValueError(f"{path}: expected a mapping with a 'classes' mapping")
    if not isinstance(doc.get("defaults") or {}, dict):
        raise ValueError(f"{path}: 'defaults' must be a mapping")
    if doc.get("schema", SCHEMA) != SCHEMA:
        raise ValueError(f"{path}: schema {doc.get('schema')!r}, expected {SCHEMA!r}")
    for section in ("classes", "joints"):
        for key, entry in (doc.get(section) or {}).items():
            if not isinstance(entry, dict):
                raise ValueError(f"{path}: {section}.{key} must be a mapping")
    return doc


def _atomic_write(path: Path, text: str) -> None:
    # Write a sibling temp file, fsync it, rename over the target, fsync the directory: a crash
    # leaves either the old file or the new one, never a truncated parameter file.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:  # some filesystems do not open directories; the rename is still atomic
        return
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def save_thermal_file(path: str | os.PathLike[str], doc: Mapping[str, Any]) -> None:
    """Write a thermal-parameter document atomically (write, fsync, rename), with the header."""
    doc = {"schema": SCHEMA, **{k: v for k, v in doc.items() if k != "schema"}}
    body = yaml.safe_dump(doc, sort_keys=False, default_flow_style=False, width=200, allow_unicode=True)
    _atomic_write(Path(path), _HEADER + body)


_FIT_KEYS = ("alpha_per_k", "winding_ratio", "winding_lag_s")


def write_identified_classes(path: str | os.PathLike[str] | None, fits: Mapping[str, Mapping[str, float]],
                             source: str = "identified (keizoku identify thermal)",
                             out: str | os.PathLike[str] | None = None) -> Path:
    """Replace identified classes' values in a parameter file, keeping everything else; atomic.

    The identification tool's write-back: each class in ``fits`` gets its ``k_h`` and ``k_c`` and,
    where given, ``alpha_per_k``, ``winding_ratio`` and ``winding_lag_s`` (a thesis-model fit sets
    them to 0, so the file never pairs thesis-fitted gains with stale corrections), plus ``source``.
    Other classes, ``defaults`` and ``joints`` stay as they were. All values are checked before
    anything is written, in one atomic write (write, fsync, rename).

    Args:
        path: the parameter file to read (None: the robot's ``thermal_params.yaml``).
        fits: per drive class, ``{"k_h", "k_c", optional corrections}``.
        source: provenance note stored with each class.
        out: write here instead of over ``path`` (None: over ``path``).

    Returns:
        The path written.

    Raises:
        ValueError: unknown class, non-positive / non-finite values, or an unreadable input file.
    """
    path = Path(path) if path is not None else PARAMS_PATH
    doc = read_thermal_file(path)
    for cls, fit in fits.items():
        if cls not in DRIVES:
            raise ValueError(f"unknown joint class {cls!r}; known: {', '.join(DRIVES)}")
        k_h, k_c = float(fit["k_h"]), float(fit["k_c"])
        if not (math.isfinite(k_h) and math.isfinite(k_c) and k_h > 0 and k_c > 0):
            raise ValueError(f"identified values must be positive and finite (k_h={k_h}, k_c={k_c})")
        entry = dict(doc["classes"].get(cls) or {})
        entry.update({"k_h": k_h, "k_c": k_c})
        for key in _FIT_KEYS:
            if fit.get(key) is not None:
                v = float(fit[key])
                if not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"{key} must be >= 0 and finite, got {v}")
                entry[key] = v
        entry["source"] = source
        doc["classes"][cls] = entry
    target = Path(out) if out is not None else path
    save_thermal_file(target, doc)
    return target


def write_identified(path: str | os.PathLike[str] | None, joint_class: str, k_h: float, k_c: float,
                     source: str = "identified (keizoku identify thermal)",
                     alpha: float | None = None, winding_ratio: float | None = None,
                     winding_lag_s: float | None = None) -> None:
    """Replace one joint class's k_h and k_c in a parameter file, keeping everything else.

    One class of :func:`write_identified_classes` (the write is atomic).

    Args:
        path: the parameter file (None: the robot's ``thermal_params.yaml``).
        joint_class: a drive class of ``DRIVES`` (e.g. ``"knee"``).
        k_h: identified K'_h [°C/(N² m² s)], > 0.
        k_c: identified K_c [1/s], > 0.
        source: provenance note stored with the class.
        alpha: the copper coefficient [1/K] the fit used, stored with the class (None: leave the
            file's value as it is; it must then be what the fit used).
        winding_ratio: the fitted rho (None: leave as it is).
        winding_lag_s: the fitted winding lag [s] (None: leave as it is).

    Raises:
        ValueError: unknown class or non-positive / non-finite values.
    """
    write_identified_classes(path, {joint_class: {"k_h": k_h, "k_c": k_c, "alpha_per_k": alpha,
                                                  "winding_ratio": winding_ratio,
                                                  "winding_lag_s": winding_lag_s}}, source)


def load_thermal_params(path: str | os.PathLike[str] | None = None,
                        joint_names: Sequence[str] | None = None) -> ThermalParams:
    """Per-joint parameters from a thermal-parameter file, looked up by each joint's drive class.

    Args:
        path: the YAML file (None: ``keizoku/robot/thermal_params.yaml``).
        joint_names: joints to load, in the order wanted (None: all 33 in ``JOINT_NAMES`` order).

    Raises:
        ValueError: an unknown joint, a class missing from the file, or a bad value.
    """
    path = Path(path) if path is not None else PARAMS_PATH
    doc = read_thermal_file(path)
    names = tuple(joint_names) if joint_names is not None else JOINT_NAMES
    base = {"T_max_c": DEFAULT_T_MAX_C, "T_a_c": DEFAULT_T_A_C, "horizon_s": DEFAULT_HORIZON_S,
            "alpha_per_k": 0.0, "winding_ratio": 0.0, "winding_lag_s": 0.0}
    base.update(doc.get("defaults") or {})
    joints_over = doc.get("joints") or {}
    rows, classes = [], []
    for name in names:
        if name not in _JOINT_CLASS:
            raise ValueError(f"{path}: unknown joint {name!r}")
        cls = _JOINT_CLASS[name]
        if cls not in doc["classes"]:
            raise ValueError(f"{path}: no thermal parameters for joint class {cls!r} (joint {name})")
        entry = {**base, **doc["classes"][cls], **(joints_over.get(name) or {})}
        try:
            rows.append([float(entry[k]) for k in _CLASS_KEYS])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: bad thermal entry for {name} ({cls}): {exc}") from None
        classes.append(cls)
    arr = np.array(rows, dtype=float).reshape(len(names), len(_CLASS_KEYS))
    sources = {c: str(e["source"]) for c, e in doc["classes"].items() if "source" in e}
    try:
        return ThermalParams(names, tuple(classes), arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3],
                             arr[:, 4], arr[:, 5], sources, arr[:, 6], arr[:, 7])
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


# ------------------------------------------------------------------------------------------------
# The per-tick estimator
# ------------------------------------------------------------------------------------------------


DEFAULT_MODEL_STEP_S = 0.02


class ThermalEstimator:
    """Online per-joint temperature estimate (Eq. 3.4/3.12) and torque limit (Eq. 3.14).

    Thin state around :func:`thermal_step` / :func:`corrected_step` and :func:`torque_limit`, with
    every factor that depends only on the parameters and the step length cached (per step length),
    so a model step is a few numpy operations on 33 floats: for the thesis's model
    ``T' = T·exp(-k_c·dt) + k_c·φ·T_a + k_h·φ·tau²`` (Eq. 3.4 solved exactly). With the corrections
    (:attr:`ThermalParams.corrected`) the heat flow through the winding lag is a second state per
    joint. A non-finite torque reading (a dropped sample) is replaced by that joint's last finite
    one rather than poisoning the temperature forever.

    The model steps at most every ``model_step_s`` (``thesis/ch3.md`` §8.2: the thermal model may
    run much slower than control; its time constants are minutes, the winding lag seconds):
    shorter ticks only accumulate tau²·dt, and the model then steps once on the interval's RMS
    torque, which carries the same heat (against stepping on every 2 ms tick: within 3 mK
    over 10 minutes of the high-load profile with the corrected model; 1e-7 °C with the thesis's). The estimate and the limits are those of the last model step,
    at most ``model_step_s`` old; :attr:`T`, :meth:`flush` and :meth:`state_dict` integrate what
    is pending first.

    Args:
        params: per-joint parameters (read at construction; build a new estimator and carry the
            state over with :meth:`state_dict` to change them).
        T0: initial temperature [°C], scalar or per joint (None: ambient, the thesis's default
            when no housing reading is available). The lag's heat flow starts at 0: a motor at
            rest, heated by nothing.
        model_step_s: shortest model step [s] (0: step on every update).
    """

    STATE_VERSION = 1

    def __init__(self, params: ThermalParams, T0: ArrayLike | None = None,
                 model_step_s: float = DEFAULT_MODEL_STEP_S) -> None:
        if not model_step_s >= 0:
            raise ValueError(f"model_step_s must be >= 0, got {model_step_s}")
        self.params = p = params
        self.model_step_s = float(model_step_s)
        n = len(params.joint_names)
        self._T = np.array(np.broadcast_to(np.asarray(params.T_a if T0 is None else T0, dtype=float), (n,)))
        self._T.flags.writeable = False
        self._q = np.zeros(n)  # heat flow reaching the node through the winding lag [°C/s]
        self._last_tau = np.zeros(n)
        self._acc = np.zeros(n)  # ∫tau² dt not yet integrated by the model [N² m² s]
        self._sq = np.zeros(n)
        self._pending_s = 0.0
        self._limits: np.ndarray | None = None
        self._time_s = 0.0
        self._cache_dt = -1.0
        self._lagged = bool(np.any(p.winding_lag_s > 0))
        self._copper = bool(np.any(p.alpha != 0))
        self._ratio = bool(np.any(p.winding_ratio != 0))
        # Constants of Eq. 3.14 and of the heat input, T-affine forms to save operations per tick:
        # bracket = T·(k_c - 1/H) + (T_max/H - k_c·T_a); 1 + alpha·(T - T_a) = alpha·T + (1 - alpha·T_a).
        self._lim_slope = p.k_c - 1.0 / p.horizon
        self._lim_off = p.T_max / p.horizon - p.k_c * p.T_a
        self._inv_kh = 1.0 / p.k_h
        self._cu_off = 1.0 - p.alpha * p.T_a
        self._c1 = p.alpha * p.winding_ratio / p.k_c  # alpha·rho/k_c: the winding's share of copper
        self._c1_lag = np.where(p.winding_lag_s > 0, self._c1, 0.0)
        self._c1_nolag = np.where(p.winding_lag_s > 0, 0.0, self._c1)
        self._unlagged_ratio = bool(np.any(self._c1_nolag != 0))

    @property
    def T(self) -> np.ndarray:
        """Estimated temperature per joint [°C] (a copy; pending torque integrated first)."""
        self.flush()
        return self._T.copy()

    @property
    def winding_temperature(self) -> np.ndarray:
        """Winding estimate per joint [°C] (:func:`winding_temperature`; = :attr:`T` without the
        winding correction, the thesis's one-node motor), at the last model step."""
        p = self.params
        return winding_temperature(self._T, self._q, p.k_c, p.winding_ratio)

    @property
    def time_s(self) -> float:
        """Time integrated so far [s] (including torque pending for the next model step)."""
        return self._time_s + self._pending_s

    def _discretise(self, dt: float) -> None:
        p = self.params
        phi = exact_gain(p.k_c, dt)
        self._phi = phi
        self._decay = 1.0 - p.k_c * phi  # exp(-k_c·dt)
        self._off = p.k_c * phi * p.T_a
        self._kh_phi = p.k_h * phi
        self._g, self._m = lag_factors(p.winding_lag_s, dt)
        self._cache_dt = dt

    def update(self, tau: ArrayLike, dt: float) -> np.ndarray:
        """Integrate one tick of measured joint torque.

        Args:
            tau: measured joint torque per joint [N m], held over the tick.
            dt: tick [s], >= 0.

        Returns:
            The temperature estimate [°C] at the last model step (read-only; replaced, never
            modified, by later steps).
        """
        tau = np.asarray(tau, dtype=float)
        if tau.shape != self._T.shape:
            raise ValueError(f"tau has shape {tau.shape}, expected {self._T.shape}")
        if not dt >= 0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        finite = np.isfinite(tau)
        if np.count_nonzero(finite) < finite.size:  # (cheaper than finite.all() on 33 values)
            tau = np.where(finite, tau, self._last_tau)
        self._last_tau = tau
        if self._pending_s == 0.0 and dt >= self.model_step_s:
            self._step(tau, dt)  # a long tick: step on it directly
            return self._T
        sq = np.multiply(tau, tau, out=self._sq)
        sq *= dt
        self._acc += sq
        self._pending_s += dt
        if self._pending_s >= self.model_step_s:
            self.flush()
        return self._T

    def flush(self) -> None:
        """Step the model over the pending interval, on its RMS torque (same heat as its ticks)."""
        h = self._pending_s
        if h <= 0.0:
            return
        acc = self._acc
        acc /= h
        tau = np.sqrt(acc)
        self._acc = np.zeros_like(acc)
        self._pending_s = 0.0
        self._step(tau, h)

    def _step(self, tau: np.ndarray, dt: float) -> None:
        if dt != self._cache_dt:
            self._discretise(dt)
        p = self.params
        if not (self._copper or self._lagged):  # the thesis's model, Eq. 3.4 solved exactly
            T = self._T * self._decay
            T += self._off
            T += self._kh_phi * (tau * tau)
        elif self._lagged:  # corrected model with the winding lag (corrected_step)
            u = p.k_h * (tau * tau)
            s = p.alpha * self._T
            s += self._cu_off
            if self._ratio:
                s += self._c1_lag * self._q  # copper at the winding, T + (rho/k_c)·q
                if self._unlagged_ratio:  # joints without a lag: the closed form, q = q_in
                    s /= np.maximum(1.0 - self._c1_nolag * u, _MIN_DENOM)
            q_in = u * s
            d = self._q - q_in
            self._q = q_in + d * self._g
            q_in += d * self._m  # the lag's mean output over the step
            T = self._T * self._decay
            T += self._off
            T += self._phi * q_in
        else:  # copper correction without the lag: exact, the decay rate depends on the torque
            a, b = heat_input_terms(tau, p.k_h, p.k_c, p.alpha, p.winding_ratio)
            rate = p.k_c - b
            xr = rate * dt
            if np.count_nonzero(np.abs(xr) < 1e-12):  # rare: dt = 0 or heating balancing cooling
                phi = exact_gain(rate, dt)
            else:
                phi = np.expm1(-xr)
                phi /= -rate
            T = self._T + (a - rate * (self._T - p.T_a)) * phi
            self._q = a + b * (self._T - p.T_a)
        T.flags.writeable = False
        self._T = T
        self._time_s += dt
        self._limits = None

    def torque_limits(self) -> np.ndarray:
        """τ_max per joint for the estimate of the last model step [N m] (Eq. 3.14, bracket
        clamped at 0; read-only, computed once per model step).

        The same as :func:`torque_limit`, with the constant terms precomputed: it is read every
        control tick.
        """
        if self._limits is None:
            self._limits = self._compute_limits()
        return self._limits

    def _compute_limits(self) -> np.ndarray:
        b = self._T * self._lim_slope
        b += self._lim_off
        np.maximum(b, 0.0, out=b)
        if self._copper:
            p = self.params
            coef = np.maximum(p.alpha * self._T + self._cu_off, 1e-3)
            if self._ratio:
                coef += self._c1 * b
            coef *= p.k_h
            b /= coef
        else:
            b *= self._inv_kh
        np.sqrt(b, out=b)
        b.flags.writeable = False
        return b

    def state_dict(self) -> dict[str, Any]:
        """JSON/YAML-serialisable state for checkpointing (temperatures, heat flow, time, joint order).

        Pending torque is integrated first (:meth:`flush`), so nothing is lost across a restart.
        """
        self.flush()
        return {"version": self.STATE_VERSION, "joint_names": list(self.params.joint_names),
                "T_c": [float(x) for x in self._T], "last_tau_nm": [float(x) for x in self._last_tau],
                "heat_flow_c_per_s": [float(x) for x in self._q], "time_s": float(self._time_s)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict`; joints are matched by name, so the order may differ.

        A state without the lag's heat flow (written before the corrections existed) restores it
        as 0 (the node then lags the load for a few seconds after the restart).

        Raises:
            ValueError: wrong version, a missing joint, or non-finite temperatures. The estimator is
                left unchanged in that case.
        """
        if state.get("version") != self.STATE_VERSION:
            raise ValueError(f"thermal state version {state.get('version')!r}, expected {self.STATE_VERSION}")
        names = list(state["joint_names"])
        T = np.asarray(state["T_c"], dtype=float)
        tau = np.asarray(state.get("last_tau_nm", np.zeros(len(names))), dtype=float)
        q = np.asarray(state.get("heat_flow_c_per_s", np.zeros(len(names))), dtype=float)
        if T.shape != (len(names),) or tau.shape != (len(names),) or q.shape != (len(names),):
            raise ValueError("thermal state arrays do not match its joint list")
        if not np.all(np.isfinite(T)):
            raise ValueError("thermal state holds non-finite temperatures")
        pos = {n: i for i, n in enumerate(names)}
        missing = [n for n in self.params.joint_names if n not in pos]
        if missing:
            raise ValueError(f"thermal state lacks joints: {', '.join(missing)}")
        idx = np.array([pos[n] for n in self.params.joint_names], dtype=int)
        T = T[idx].copy()
        T.flags.writeable = False
        self._T = T
        self._last_tau = np.where(np.isfinite(tau[idx]), tau[idx], 0.0)
        self._q = np.where(np.isfinite(q[idx]), q[idx], 0.0)
        self._time_s = float(state.get("time_s", 0.0))
        self._acc = np.zeros_like(self._acc)
        self._pending_s = 0.0
        self._limits = None


# ------------------------------------------------------------------------------------------------
# A reusable high-load torque profile (tests and `keizoku bench thermal`)
# ------------------------------------------------------------------------------------------------


def high_load_profile(tau_ref: ArrayLike, duration_s: float = 1800.0, dt: float = 0.1,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic varying high-load torque profile: holds, gait-like phases and rests.

    Built from segments of 60-240 s, each one of: a static hold (a crouch, a carry) at 55-95 % of
    ``tau_ref``; a gait-like phase, a 0.8 Hz oscillation of ±40 % about 35-75 %; a rest at 10 %.
    Segments blend over 3-15 s (no real motion steps its load instantly) and every joint gets its
    own ±15 % level jitter and gait phase. With ``tau_ref`` = the estimator's continuous torque,
    temperatures swing over most of the range between ambient and T_max.

    Args:
        tau_ref: per-joint reference torque [N m] (e.g. :meth:`ThermalParams.continuous_torque`).
        duration_s: length [s] (default 30 minutes).
        dt: sample period [s]; keep it well below the 1.25 s gait period.
        seed: random seed (the same seed gives the same profile).

    Returns:
        ``(t, tau)``: times [s] of shape (n,), and torques [N m] of shape (n, joints), each held
        for ``dt`` from its time stamp.
    """
    tau_ref = np.atleast_1d(np.asarray(tau_ref, dtype=float))
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt))
    t = np.arange(n) * dt
    j = tau_ref.size
    level = np.empty((n, j))
    swing = np.empty((n, j))
    start, prev_level, prev_swing = 0, np.full(j, 0.1), np.zeros(j)
    kinds = ("hold", "gait", "rest")
    while start < n:
        length = int(rng.uniform(60.0, 240.0) / dt)
        kind = kinds[rng.choice(3, p=(0.45, 0.4, 0.15))]
        jitter = rng.uniform(0.85, 1.15, j)
        if kind == "hold":
            lvl, sw = rng.uniform(0.55, 0.95) * jitter, np.zeros(j)
        elif kind == "gait":
            lvl, sw = rng.uniform(0.35, 0.75) * jitter, np.full(j, 0.4)
        else:
            lvl, sw = np.full(j, 0.1), np.zeros(j)
        blend = max(1, int(rng.uniform(3.0, 15.0) / dt))
        stop = min(n, start + length)
        s = np.clip((np.arange(stop - start) + 1) / blend, 0.0, 1.0)[:, None]
        s = s * s * (3.0 - 2.0 * s)  # smoothstep: no kink in the load at either end of the blend
        level[start:stop] = prev_level + (lvl - prev_level) * s
        swing[start:stop] = prev_swing + (sw - prev_swing) * s
        prev_level, prev_swing, start = lvl, sw, stop
    phase = rng.uniform(0.0, 2.0 * np.pi, j)
    gait = np.sin(2.0 * np.pi * 0.8 * t[:, None] + phase)
    sign = np.where(rng.random(j) < 0.5, -1.0, 1.0)  # the limit is on |tau|; signs are per joint
    tau = sign * tau_ref * level * (1.0 + swing * gait)
    return t, tau
