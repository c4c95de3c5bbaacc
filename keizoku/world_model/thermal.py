"""Per-joint motor temperature estimate and the online thermal torque limit (thesis ch. 3).

The estimator is the thesis's lumped single-node model (``thesis/ch3.md`` §1.2, Eq. 3.4) driven by
joint torque instead of motor current (Eq. 3.12)::

    dT/dt = k_h * tau**2 - k_c * (T - T_a)

with ``k_h`` the torque-based heat coefficient K'_h [°C/(N² m² s)] and ``k_c`` the radiation
coefficient K_c [1/s] (1/k_c is the thermal time constant). From the estimate it computes the largest
torque that keeps the temperature under ``T_max`` over a look-ahead horizon (Eq. 3.14), which the
control layer's torque limiter (``keizoku.control.torque_limiter``) enforces.

Layout: pure functions over numpy arrays (vectorised over joints; no Python loop over joints on the
per-tick path) and thin stateful wrappers:

* :func:`thermal_step`, :func:`torque_limit` - the model and Eq. 3.14, with an optional copper
  correction of the heat coefficient (``alpha``; off by default, which is the thesis's model);
* :func:`fit_cooling`, :func:`fit_heating`, :func:`identify` - identification (Eqs. 3.5-3.10);
* :class:`ThermalParams`, :func:`load_thermal_params`, :func:`write_identified` - the per-joint
  parameters, kept by joint class in ``keizoku/robot/thermal_params.yaml``;
* :class:`ThermalEstimator` - the per-tick estimator with checkpointable state;
* :func:`high_load_profile` - a deterministic 30-minute torque profile for tests and benchmarks.

What the estimate means: a single node stands for winding and housing together (the thesis's
simplification). Identified against the housing sensor (as the thesis validated it against a
thermocouple on the housing, and as JAXON's drives carry a housing thermistor), it tracks the housing;
the winding runs hotter by (winding-to-housing resistance) x (copper loss). ``T_max`` (100 °C by
default) is therefore set with margin below the drives' winding cut-off (150-155 °C): see
``keizoku.sim.thermal_plant`` for the size of that gap.

Why the copper correction exists: copper resistance rises 0.39 %/K, so a motor at 100 °C heats
≈ 30 % faster per N m² than at 25 °C. The thesis's one-coefficient model matched its thermocouple
within ≈ 1 °C at a 24 °C rise; over a swing from ambient to T_max a single k_h cannot, and it errs
on the unsafe side near T_max if it was identified lower down. ``alpha = 0.0039/K`` models that
(see ``tests/test_thermal_plant.py`` for the measured difference against the simulator's plant).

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

ArrayLike = float | Sequence[float] | np.ndarray


# ------------------------------------------------------------------------------------------------
# The model (Eq. 3.4 with Eq. 3.12) and the limit (Eq. 3.14)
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


def thermal_step(T: ArrayLike, tau: ArrayLike, k_h: ArrayLike, k_c: ArrayLike, T_a: ArrayLike,
                 dt: float, alpha: ArrayLike = 0.0) -> np.ndarray:
    """Advance the lumped temperature by ``dt`` under a torque held constant over the step.

    Eq. 3.4 in the torque form of Eq. 3.12, ``dT/dt = k_h·tau² - k_c·(T - T_a)``, solved exactly for
    piecewise-constant torque (``thesis/ch3.md`` §8.1): ``T' = T_ss + (T - T_ss)·exp(-k_c·dt)`` with
    ``T_ss = T_a + k_h·tau²/k_c``. Unlike the thesis's Euler update it is exact for any step, so
    the estimator may run at the control rate or much slower with the same result.

    Optional copper correction (not in the thesis; ``alpha = 0`` is exactly Eq. 3.4): winding
    resistance, hence the heat coefficient, grows with temperature,
    ``k_h(T) = k_h·(1 + alpha·(T - T_a))`` (copper: 0.0039/K), so k_h is the value with the motor
    at ambient. The model stays linear in T for a constant torque, with the rise decaying at
    ``k_c - alpha·k_h·tau²``, and the same exact step applies.

    Args:
        T: temperature now [°C], per joint.
        tau: joint torque over the step [N m], per joint (its sign does not matter).
        k_h: heat coefficient K'_h [°C/(N² m² s)] (at ambient when alpha > 0), per joint.
        k_c: radiation coefficient K_c [1/s], per joint.
        T_a: ambient temperature [°C].
        dt: step [s].
        alpha: temperature coefficient of k_h [1/K], per joint (default 0: the thesis model).

    Returns:
        The temperature after the step [°C], a new array.
    """
    T = np.asarray(T, dtype=float)
    tau = np.asarray(tau, dtype=float)
    q = np.asarray(k_h) * tau * tau  # heating rate at ambient [°C/s]
    rate = np.asarray(k_c) - np.asarray(alpha) * q
    x = T - T_a
    return T + (q - rate * x) * exact_gain(rate, dt)


def torque_limit(T: ArrayLike, T_max: ArrayLike, T_a: ArrayLike, k_h: ArrayLike, k_c: ArrayLike,
                 horizon: ArrayLike = DEFAULT_HORIZON_S, alpha: ArrayLike = 0.0) -> np.ndarray:
    """The online torque limit τ_max of Eq. 3.14 (torque form, so K'_h in place of K_h).

    ``tau_max = sqrt(max(0, ((T_max - T)/horizon + k_c·(T - T_a)) / k_h))``: the constant torque
    whose heating rate now would bring T to T_max after ``horizon`` seconds (Eq. 3.13). The bracket
    is clamped at zero (``thesis/ch3.md`` §4): above T_max it turns negative once
    ``(T - T_max)/horizon > k_c·(T - T_a)``, and the limit is then 0 N m rather than NaN. With the
    copper correction of :func:`thermal_step` the heat coefficient at T, k_h·(1 + alpha·(T - T_a)),
    takes k_h's place.

    Args:
        T: estimated temperature [°C], per joint.
        T_max: temperature limit [°C].
        T_a: ambient temperature [°C].
        k_h: heat coefficient K'_h [°C/(N² m² s)], > 0.
        k_c: radiation coefficient K_c [1/s].
        horizon: look-ahead Δt of Eq. 3.13 [s], > 0 (thesis: 120 s).
        alpha: temperature coefficient of k_h [1/K] (default 0: the thesis's Eq. 3.14).

    Returns:
        τ_max [N m] >= 0 per joint (an array; never NaN for finite inputs).
    """
    T = np.asarray(T, dtype=float)
    x = T - T_a
    bracket = (np.asarray(T_max) - T) / np.asarray(horizon) + np.asarray(k_c) * x
    k_h_T = np.asarray(k_h) * np.maximum(1.0 + np.asarray(alpha) * x, 1e-3)
    return np.sqrt(np.maximum(bracket, 0.0) / k_h_T)


def steady_rise(k_h: ArrayLike, k_c: ArrayLike, tau: ArrayLike, alpha: ArrayLike = 0.0) -> np.ndarray:
    """Steady-state rise above ambient [°C] under a constant torque: k_h·tau²/k_c (Eq. 3.5).

    With the copper correction: k_h·tau²/(k_c - alpha·k_h·tau²) (inf where heating outgrows cooling).
    """
    q = np.asarray(k_h) * np.asarray(tau, dtype=float) ** 2
    rate = np.asarray(k_c) - np.asarray(alpha) * q
    with np.errstate(divide="ignore"):
        return np.where(rate > 0, q / np.where(rate > 0, rate, 1.0), np.inf)


def continuous_torque(k_h: ArrayLike, k_c: ArrayLike, T_max: ArrayLike, T_a: ArrayLike,
                      alpha: ArrayLike = 0.0) -> np.ndarray:
    """The torque that can be held forever [N m]: its steady state is T_max (Eq. 3.14 at T = T_max)."""
    rise = np.asarray(T_max) - np.asarray(T_a)
    return np.sqrt(np.asarray(k_c) * rise / (np.asarray(k_h) * (1.0 + np.asarray(alpha) * rise)))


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


# ------------------------------------------------------------------------------------------------
# Parameters per joint, stored by joint class in keizoku/robot/thermal_params.yaml
# ------------------------------------------------------------------------------------------------

_JOINT_CLASS: dict[str, str] = {j.name: j.drive for j in JOINTS}
_CLASS_KEYS = ("k_h", "k_c", "T_max_c", "T_a_c", "horizon_s", "alpha_per_k")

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
#   alpha_per_k  optional copper correction, k_h(T) = k_h*(1 + alpha*(T - T_a))  [1/K]
#              (0 = the thesis's model; copper 0.0039. Identify k_h with the same alpha.)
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

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        if len(self.joint_classes) != n:
            raise ValueError("joint_classes and joint_names differ in length")
        for key in ("k_h", "k_c", "T_max", "T_a", "horizon", "alpha"):
            arr = np.array(np.broadcast_to(np.asarray(getattr(self, key), dtype=float), (n,)))
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"thermal parameter {key} is not finite")
            setattr(self, key, arr)
        if np.any(self.k_h <= 0) or np.any(self.k_c <= 0) or np.any(self.horizon <= 0):
            raise ValueError("k_h, k_c and horizon must be positive")
        if np.any(self.T_max <= self.T_a):
            raise ValueError("T_max must be above T_a")
        if np.any(self.alpha < 0):
            raise ValueError("alpha must be >= 0")

    def index(self, name: str) -> int:
        """Position of joint ``name`` in the arrays."""
        return self.joint_names.index(name)

    def continuous_torque(self) -> np.ndarray:
        """Torque each joint can hold forever without passing T_max [N m]."""
        return continuous_torque(self.k_h, self.k_c, self.T_max, self.T_a, self.alpha)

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
                "alpha_per_k": float(self.alpha[i])}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write these parameters to ``path`` atomically (see :func:`save_thermal_file`).

        The file holds only the classes of these joints: to change one class of the robot's file,
        use :func:`write_identified`.
        """
        save_thermal_file(path, self.to_dict())


def read_thermal_file(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The raw YAML document of a thermal-parameter file, checked for shape.

    Raises:
        ValueError: not a mapping, wrong schema, or a class entry that is not a mapping.
    """
    path = Path(path) if path is not None else PARAMS_PATH
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("classes"), dict):
        raise ValueError(f"{path}: expected a mapping with a 'classes' mapping")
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


def write_identified(path: str | os.PathLike[str] | None, joint_class: str, k_h: float, k_c: float,
                     source: str = "identified (keizoku identify thermal)",
                     alpha: float | None = None) -> None:
    """Replace one joint class's k_h and k_c in a parameter file, keeping everything else.

    Used by the identification tool to write fitted values back. The write is atomic.

    Args:
        path: the parameter file (None: the robot's ``thermal_params.yaml``).
        joint_class: a drive class of ``DRIVES`` (e.g. ``"knee"``).
        k_h: identified K'_h [°C/(N² m² s)], > 0.
        k_c: identified K_c [1/s], > 0.
        source: provenance note stored with the class.
        alpha: the copper coefficient [1/K] the fit used, stored with the class (None: leave the
            file's value as it is; it must then be what the fit used).

    Raises:
        ValueError: unknown class or non-positive / non-finite values.
    """
    if joint_class not in DRIVES:
        raise ValueError(f"unknown joint class {joint_class!r}; known: {', '.join(DRIVES)}")
    if not (math.isfinite(k_h) and math.isfinite(k_c) and k_h > 0 and k_c > 0):
        raise ValueError(f"identified values must be positive and finite (k_h={k_h}, k_c={k_c})")
    path = Path(path) if path is not None else PARAMS_PATH
    doc = read_thermal_file(path)
    entry = dict(doc["classes"].get(joint_class) or {})
    entry.update({"k_h": float(k_h), "k_c": float(k_c), "source": source})
    if alpha is not None:
        if not (math.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be >= 0 and finite, got {alpha}")
        entry["alpha_per_k"] = float(alpha)
    doc["classes"][joint_class] = entry
    save_thermal_file(path, doc)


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
            "alpha_per_k": 0.0}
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
                             arr[:, 4], arr[:, 5], sources)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


# ------------------------------------------------------------------------------------------------
# The per-tick estimator
# ------------------------------------------------------------------------------------------------


class ThermalEstimator:
    """Online per-joint temperature estimate (Eq. 3.4/3.12) and torque limit (Eq. 3.14).

    Thin state around :func:`thermal_step` and :func:`torque_limit`. The step factor of the exact
    discretisation is cached per step length, so a tick is a handful of numpy operations on 33
    floats. A non-finite torque reading (a dropped sample) is replaced by that joint's last finite
    one rather than poisoning the temperature forever.

    Args:
        params: per-joint parameters (read at construction; build a new estimator and carry the
            state over with :meth:`state_dict` to change them).
        T0: initial temperature [°C], scalar or per joint (None: ambient, the thesis's default
            when no housing reading is available).
    """

    STATE_VERSION = 1

    def __init__(self, params: ThermalParams, T0: ArrayLike | None = None) -> None:
        self.params = params
        n = len(params.joint_names)
        self._T = np.array(np.broadcast_to(np.asarray(params.T_a if T0 is None else T0, dtype=float), (n,)))
        self._last_tau = np.zeros(n)
        self._time_s = 0.0
        self._phi_dt = -1.0
        self._phi = np.zeros(n)
        self._copper = bool(np.any(params.alpha != 0))
        self._inv_h = 1.0 / params.horizon
        self._inv_kh = 1.0 / params.k_h

    @property
    def T(self) -> np.ndarray:
        """Estimated temperature per joint [°C] (a copy)."""
        return self._T.copy()

    @property
    def time_s(self) -> float:
        """Time integrated so far [s]."""
        return self._time_s

    def update(self, tau: ArrayLike, dt: float) -> np.ndarray:
        """Integrate one step of measured joint torque.

        Args:
            tau: measured joint torque per joint [N m], held over the step.
            dt: step [s], >= 0.

        Returns:
            The new temperature estimate [°C] (a copy).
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
        p = self.params
        q = p.k_h * tau * tau
        if self._copper:  # the decay rate depends on the torque: one exp per tick
            rate = p.k_c - p.alpha * q
            xr = rate * dt
            if np.count_nonzero(np.abs(xr) < 1e-12):  # rare: dt = 0 or heating balancing cooling
                phi = exact_gain(rate, dt)
            else:
                phi = np.expm1(-xr)
                phi /= -rate
            self._T += (q - rate * (self._T - p.T_a)) * phi
        else:  # thesis model: the step factor depends on dt only, so it is cached
            if dt != self._phi_dt:
                self._phi = exact_gain(p.k_c, dt)
                self._phi_dt = dt
            self._T += (q - p.k_c * (self._T - p.T_a)) * self._phi
        self._time_s += dt
        return self._T.copy()

    def torque_limits(self) -> np.ndarray:
        """τ_max per joint for the current estimate [N m] (Eq. 3.14, bracket clamped at 0).

        The same as :func:`torque_limit`, with the constant reciprocals precomputed: it runs every
        control tick.
        """
        p = self.params
        x = self._T - p.T_a
        b = (p.T_max - self._T) * self._inv_h + p.k_c * x
        np.maximum(b, 0.0, out=b)
        if self._copper:
            b /= p.k_h * np.maximum(1.0 + p.alpha * x, 1e-3)
        else:
            b *= self._inv_kh
        return np.sqrt(b, out=b)

    def state_dict(self) -> dict[str, Any]:
        """JSON/YAML-serialisable state for checkpointing (temperatures, time, joint order)."""
        return {"version": self.STATE_VERSION, "joint_names": list(self.params.joint_names),
                "T_c": [float(x) for x in self._T], "last_tau_nm": [float(x) for x in self._last_tau],
                "time_s": float(self._time_s)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict`; joints are matched by name, so the order may differ.

        Raises:
            ValueError: wrong version, a missing joint, or non-finite temperatures. The estimator is
                left unchanged in that case.
        """
        if state.get("version") != self.STATE_VERSION:
            raise ValueError(f"thermal state version {state.get('version')!r}, expected {self.STATE_VERSION}")
        names = list(state["joint_names"])
        T = np.asarray(state["T_c"], dtype=float)
        tau = np.asarray(state.get("last_tau_nm", np.zeros(len(names))), dtype=float)
        if T.shape != (len(names),) or tau.shape != (len(names),):
            raise ValueError("thermal state arrays do not match its joint list")
        if not np.all(np.isfinite(T)):
            raise ValueError("thermal state holds non-finite temperatures")
        pos = {n: i for i, n in enumerate(names)}
        missing = [n for n in self.params.joint_names if n not in pos]
        if missing:
            raise ValueError(f"thermal state lacks joints: {', '.join(missing)}")
        idx = np.array([pos[n] for n in self.params.joint_names], dtype=int)
        self._T = T[idx].copy()
        self._last_tau = np.where(np.isfinite(tau[idx]), tau[idx], 0.0)
        self._time_s = float(state.get("time_s", 0.0))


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
