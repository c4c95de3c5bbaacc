"""Ground-truth motor thermal plant of the simulator: winding, housing and ambient per joint.

This is the simulator's truth, not an estimator: the three-part model of ``thesis/ch3.md`` §1.1
(after Trujillo et al.), which the thesis describes and then simplifies away. Per joint motor::

    C_w dT_w/dt = R_e(T_w)·I² - (T_w - T_h)/R_wh            winding (copper loss in, heat to housing)
    C_h dT_h/dt = (T_w - T_h)/R_wh - (T_h - T_a)/R_ha       housing (heat to ambient / coolant)
    R_e(T_w)    = R_e20·(1 + alpha·(T_w - 20 °C)),  alpha = 0.0039/K (copper)

driven by the motor current of the joint torque, ``I = |tau| / (joint_ratio·Kt)`` with the drive
data of ``keizoku.robot.description.DRIVES`` (thesis appendix Table 1). Double-motor joints list the
pair's combined Kt (0.0410 = 2 × 0.0205 N m/A), so the pair is wound to carry the same current:
each motor makes half the torque and dissipates R_e·I²; the node here is one motor of the pair (both
are identical and share the load, so they run at the same temperature).

How it differs from the estimator's lumped model (``keizoku.world_model.thermal``), on purpose:

* structure: two nodes, so the winding leads the housing by a fast mode (winding time constant
  C_w·R_wh ≈ 3-4 s) and runs hotter by R_wh·R_e·I² at steady state; the housing lags the lumped
  model's response; copper resistance rises ≈ 30 % from 25 to 100 °C, so heating is not
  proportional to tau²;
* parameters: chosen from the motor (Maxon EC-4pole 30, 200 W, in every JAXON joint: terminal
  resistance ≈ 0.1 Ω, winding-housing ≈ 0.4 K/W, a winding of ≈ 9 J/K) and its mounting
  (housing-to-ambient lower for the water-cooled hip/knee pairs), independently of the estimator's
  YAML defaults. Their housing-referenced equivalent lumped gains differ from those defaults by
  10-30 % (:func:`effective_lumped_params`; a test checks it), which is what identification is for.

The drives cut the current of a motor whose winding passes its limit (JAXON's drivers do this from
a housing sensor plus current; here the plant knows the winding temperature): ``tripped`` latches per
axis, the plant stops heating that axis, and the backend must servo it off while the others hold.

Discretisation: the RC network is integrated exactly (closed-form 2×2 matrix exponential per
joint, cached per step length) with the copper loss held over the step at a midpoint winding
temperature (one predictor-corrector pass). Any step is stable; against 10 ms steps the error is
< 1 mK at 1 s steps (identification runs) and ≈ 0.06 °C at 10 s steps near T_max, so a backend
may also step it at a decimated rate, or with a shortened thermal time (``time_scale``).
Vectorised over joints (≈ 30 µs per step for 33 joints on the development machine).

Units: temperatures °C, torque N m, current A, resistance Ω, heat capacity J/K, thermal resistance
K/W, time s.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from keizoku.robot.description import DRIVES, JOINT_NAMES, JOINTS

COPPER_ALPHA_PER_K = 0.0039  # temperature coefficient of copper resistance, referred to 20 °C
WINDING_TRIP_C = 150.0  # drive cut-off; the EC-4pole 30 datasheet allows 155 °C on the winding
AMBIENT_C = 25.0


@dataclass(frozen=True)
class MotorThermal:
    """Three-part thermal parameters of one motor in its mounting (``thesis/ch3.md`` §1.1).

    Attributes:
        r_e20_ohm: winding resistance at 20 °C [Ω] (copper loss = R_e·I²).
        c_w_j_per_k: winding heat capacity [J/K].
        c_h_j_per_k: housing heat capacity, with the part of the structure that follows it [J/K].
        r_wh_k_per_w: thermal resistance winding → housing [K/W].
        r_ha_k_per_w: thermal resistance housing → ambient (air, or coolant for water cooling) [K/W].
    """

    r_e20_ohm: float
    c_w_j_per_k: float
    c_h_j_per_k: float
    r_wh_k_per_w: float
    r_ha_k_per_w: float


# Per drive class. Same motor everywhere (EC-4pole 30); the mountings differ: leg and torso motors
# sit in aluminium links (more housing capacity, moderate resistance to air), the hip/knee pairs in
# water-cooled cases (low housing-to-coolant resistance), the waist pair in the large chest frame,
# arm and neck motors in light links (small capacity, poor path to air).
_LEG = MotorThermal(0.100, 9.0, 96.0, 0.40, 1.45)
PLANT_CLASSES: dict[str, MotorThermal] = {
    "hip_yaw": _LEG,
    "hip_roll": MotorThermal(0.100, 9.0, 120.0, 0.40, 1.85),
    "hip_pitch": MotorThermal(0.100, 9.0, 112.0, 0.38, 1.15),  # water-cooled pair
    "knee": MotorThermal(0.100, 9.0, 112.0, 0.38, 1.15),  # water-cooled pair
    "ankle_pitch": _LEG,
    "ankle_roll": _LEG,
    "waist_roll": MotorThermal(0.100, 9.0, 130.0, 0.40, 1.70),
    "waist_pitch": MotorThermal(0.100, 9.0, 130.0, 0.40, 1.70),
    "waist_yaw": MotorThermal(0.100, 9.0, 120.0, 0.40, 1.85),
    "small": MotorThermal(0.100, 8.0, 62.0, 0.45, 3.30),
}


def motor_current(tau: np.ndarray, joint_ratio: np.ndarray, kt_nm_per_a: np.ndarray) -> np.ndarray:
    """Motor current magnitude [A] for joint torque ``tau`` [N m]: |tau| / (joint_ratio·Kt)."""
    return np.abs(tau) / (joint_ratio * kt_nm_per_a)


def _expm2(a11: np.ndarray, a12: np.ndarray, a21: np.ndarray, a22: np.ndarray,
           h: float) -> tuple[np.ndarray, ...]:
    """exp(A·h) for a batch of 2×2 matrices with real distinct eigenvalues (an RC network's)."""
    tr = a11 + a22
    det = a11 * a22 - a12 * a21
    disc = np.sqrt(np.maximum(tr * tr / 4.0 - det, 0.0))
    l1, l2 = tr / 2.0 + disc, tr / 2.0 - disc
    e1, e2 = np.exp(l1 * h), np.exp(l2 * h)
    # Sylvester: exp(Ah) = (l1·e2 - l2·e1)/(l1 - l2)·I + (e1 - e2)/(l1 - l2)·A
    d = l1 - l2
    c0 = (l1 * e2 - l2 * e1) / d
    c1 = (e1 - e2) / d
    return c0 + c1 * a11, c1 * a12, c1 * a21, c0 + c1 * a22


class ThermalPlant:
    """Winding/housing temperatures of every joint's motor, driven by actuator torque.

    Args:
        joint_names: joints, in the order of every array (default: all 33, ``JOINT_NAMES``).
        ambient_c: ambient (and coolant) temperature [°C], constant.
        trip_c: winding temperature at which an axis's drive cuts its current [°C]; scalar or per
            joint.
        time_scale: multiplies every ``dt`` given to :meth:`step`, so tests can run thermal time
            faster than physics time (e.g. 60: one sim-second heats like a minute).
        classes: per-class parameters (default :data:`PLANT_CLASSES`).
        T0_c: initial winding and housing temperature [°C] (default: ambient).
    """

    STATE_VERSION = 1

    def __init__(self, joint_names: Sequence[str] | None = None, *, ambient_c: float = AMBIENT_C,
                 trip_c: float | Sequence[float] = WINDING_TRIP_C, time_scale: float = 1.0,
                 classes: Mapping[str, MotorThermal] | None = None, T0_c: float | None = None) -> None:
        names = tuple(joint_names) if joint_names is not None else JOINT_NAMES
        drive_of = {j.name: j.drive for j in JOINTS}
        unknown = [n for n in names if n not in drive_of]
        if unknown:
            raise ValueError(f"unknown joints: {', '.join(unknown)}")
        if not time_scale > 0:
            raise ValueError(f"time_scale must be positive, got {time_scale}")
        classes = dict(PLANT_CLASSES if classes is None else classes)
        self.joint_names = names
        self.joint_classes = tuple(drive_of[n] for n in names)
        rows = [classes[c] for c in self.joint_classes]
        self.r_e20 = np.array([r.r_e20_ohm for r in rows])
        self.c_w = np.array([r.c_w_j_per_k for r in rows])
        self.c_h = np.array([r.c_h_j_per_k for r in rows])
        self.r_wh = np.array([r.r_wh_k_per_w for r in rows])
        self.r_ha = np.array([r.r_ha_k_per_w for r in rows])
        self.joint_ratio = np.array([DRIVES[c].joint_ratio for c in self.joint_classes])
        self.kt = np.array([DRIVES[c].kt_nm_per_a for c in self.joint_classes])
        self.ambient_c = float(ambient_c)
        self.trip_c = np.array(np.broadcast_to(np.asarray(trip_c, dtype=float), (len(names),)))
        self.time_scale = float(time_scale)
        T0 = self.ambient_c if T0_c is None else float(T0_c)
        self._Tw = np.full(len(names), T0)
        self._Th = np.full(len(names), T0)
        self._tripped = np.zeros(len(names), dtype=bool)
        self._time_s = 0.0
        self._cache_h = -1.0
        self._inv_ktau2 = 1.0 / (self.joint_ratio * self.kt) ** 2
        self._r1 = self.r_e20 * COPPER_ALPHA_PER_K  # R_e(T) = r0 + r1·T
        self._r0 = self.r_e20 - 20.0 * self._r1
        # Continuous system in rises above ambient x = (T_w - T_a, T_h - T_a): x' = A x + b·P.
        g1, g2 = 1.0 / self.r_wh, 1.0 / self.r_ha
        self._A = (-g1 / self.c_w, g1 / self.c_w, g1 / self.c_h, -(g1 + g2) / self.c_h)

    # -- read-outs --------------------------------------------------------------------------------

    @property
    def winding_temperature(self) -> np.ndarray:
        """Winding temperature per joint [°C] (a copy)."""
        return self._Tw.copy()

    @property
    def housing_temperature(self) -> np.ndarray:
        """Housing temperature per joint [°C] (a copy): what a housing thermistor reads."""
        return self._Th.copy()

    @property
    def tripped(self) -> np.ndarray:
        """Per-axis latched over-temperature cut-off (a copy): servo these axes off."""
        return self._tripped.copy()

    @property
    def time_s(self) -> float:
        """Thermal time integrated so far [s] (sum of dt·time_scale)."""
        return self._time_s

    def current(self, tau: np.ndarray) -> np.ndarray:
        """Per-motor current [A] that joint torque ``tau`` [N m] needs."""
        return motor_current(np.asarray(tau, dtype=float), self.joint_ratio, self.kt)

    # -- dynamics ---------------------------------------------------------------------------------

    def _discretise(self, h: float) -> None:
        a11, a12, a21, a22 = self._A
        p11, p12, p21, p22 = _expm2(a11, a12, a21, a22, h)
        # Response to a constant heat input P on the winding: Γ = A⁻¹(Φ - I)·b, b = (1/C_w, 0).
        det = a11 * a22 - a12 * a21
        m1, m2 = (p11 - 1.0) / self.c_w, p21 / self.c_w  # (Φ - I)·b
        self._phi = (p11, p12, p21, p22)
        self._gam = ((a22 * m1 - a12 * m2) / det, (-a21 * m1 + a11 * m2) / det)
        self._cache_h = h

    def step(self, tau: np.ndarray, dt: float) -> None:
        """Advance by ``dt`` (× ``time_scale``) with actuator torque ``tau`` [N m] held over it.

        Axes already tripped get no current (their drive has cut it); an axis whose winding passes
        ``trip_c`` during the step trips at its end. The thermal time constants are seconds, so a
        backend may step this at a decimated rate (say every 10 ms) with the RMS torque over the
        interval: the discretisation is exact for any step.
        """
        tau = np.asarray(tau, dtype=float)
        if tau.shape != self._Tw.shape:
            raise ValueError(f"tau has shape {tau.shape}, expected {self._Tw.shape}")
        if not dt >= 0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        h = dt * self.time_scale
        if h != self._cache_h:
            self._discretise(h)
        i2 = tau * tau * self._inv_ktau2  # per-motor current squared [A²]
        bad = self._tripped | ~np.isfinite(i2)
        if np.count_nonzero(bad):
            i2 = np.where(bad, 0.0, i2)
        Ta = self.ambient_c
        xw, xh = self._Tw - Ta, self._Th - Ta
        p11, p12, p21, p22 = self._phi
        g1, g2 = self._gam
        free_w = Ta + p11 * xw + p12 * xh  # winding at the step's end without heating
        # Copper loss R_e(T_w)·I² with R_e = r0 + r1·T_w, held over the step at the midpoint winding
        # temperature (predictor: the loss at the start).
        p = (self._r0 + self._r1 * self._Tw) * i2
        tw_mid = 0.5 * (self._Tw + free_w + g1 * p)
        p = (self._r0 + self._r1 * tw_mid) * i2
        self._Tw = free_w + g1 * p
        self._Th = Ta + p21 * xw + p22 * xh + g2 * p
        self._tripped |= self._Tw > self.trip_c
        self._time_s += h

    def clear_trip(self, mask: np.ndarray | None = None) -> None:
        """Re-arm tripped axes (all, or those in ``mask``) whose winding is back under the limit."""
        m = np.ones_like(self._tripped) if mask is None else np.asarray(mask, dtype=bool)
        self._tripped &= ~(m & (self._Tw <= self.trip_c))

    # -- checkpointing ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Serialisable state: temperatures, trip latches, time, joint order."""
        return {"version": self.STATE_VERSION, "joint_names": list(self.joint_names),
                "winding_c": self._Tw.tolist(), "housing_c": self._Th.tolist(),
                "tripped": self._tripped.tolist(), "time_s": self._time_s}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` taken on a plant with the same joints."""
        if state.get("version") != self.STATE_VERSION:
            raise ValueError(f"plant state version {state.get('version')!r}, expected {self.STATE_VERSION}")
        if tuple(state["joint_names"]) != self.joint_names:
            raise ValueError("plant state is for a different joint list")
        Tw = np.asarray(state["winding_c"], dtype=float)
        Th = np.asarray(state["housing_c"], dtype=float)
        tr = np.asarray(state["tripped"], dtype=bool)
        n = len(self.joint_names)
        if Tw.shape != (n,) or Th.shape != (n,) or tr.shape != (n,):
            raise ValueError("plant state arrays do not match its joint list")
        if not (np.all(np.isfinite(Tw)) and np.all(np.isfinite(Th))):
            raise ValueError("plant state holds non-finite temperatures")
        self._Tw, self._Th, self._tripped = Tw.copy(), Th.copy(), tr.copy()
        self._time_s = float(state["time_s"])

    # -- how it compares with the lumped model ----------------------------------------------------

    def effective_lumped_params(self, T_ref_c: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
        """The lumped (k_h, k_c) that best matches this plant's housing at winding temperature T_ref.

        k_c is the slow eigenvalue of the two-node system (the housing's dominant time constant);
        k_h makes the lumped steady state equal the housing's, k_h·tau²/k_c = R_e(T_ref)·R_ha·I².
        These are what identification against a housing sensor should find near T_ref; they are
        used to check that the plant and the estimator's defaults really differ.

        Returns:
            ``(k_h [°C/(N² m² s)], k_c [1/s])`` per joint.
        """
        a11, a12, a21, a22 = self._A
        tr, det = a11 + a22, a11 * a22 - a12 * a21
        k_c = -(tr / 2.0 + np.sqrt(tr * tr / 4.0 - det))  # the slow (smaller-magnitude) eigenvalue
        r_e = self.r_e20 * (1.0 + COPPER_ALPHA_PER_K * (T_ref_c - 20.0))
        gain = r_e * self.r_ha / (self.joint_ratio * self.kt) ** 2  # steady housing rise per N² m²
        return gain * k_c, k_c


# ------------------------------------------------------------------------------------------------
# Identification runs (`keizoku identify thermal`, `keizoku bench thermal`: keizoku.benchmarks.thermal)
# ------------------------------------------------------------------------------------------------


def heating_cooling_run(tau_load: np.ndarray, *, heating_s: float = 2400.0, cooling_s: float = 2400.0,
                        dt: float = 1.0, sensor: str = "housing", noise_c: float = 0.0, seed: int = 0,
                        plant: ThermalPlant | None = None) -> dict[str, np.ndarray]:
    """A heating run at constant torque then a cooling run at zero torque (thesis §3.3.2).

    Every axis is loaded at once (the plant's axes are independent). Samples are taken at the start
    of each step, so each run starts at its first sample's state.

    Args:
        tau_load: constant joint torque of the heating run per joint [N m].
        heating_s: heating duration [s] (thermal time; several time constants).
        cooling_s: cooling duration [s].
        dt: step and sample period [s] (the plant's exact discretisation makes 1 s accurate).
        sensor: ``"housing"`` (a housing thermistor, what JAXON's drives carry and the thesis's
            thermocouple measured) or ``"winding"``.
        noise_c: standard deviation of additive Gaussian sensor noise [°C].
        seed: noise seed.
        plant: plant to run (default: a fresh :class:`ThermalPlant` at ambient). Its time_scale is
            honoured: durations are then in sim seconds.

    Returns:
        ``{"heating_t", "heating_T", "cooling_t", "cooling_T"}``: times [s] (n,) and temperatures
        [°C] (n, joints), ready for :func:`keizoku.world_model.thermal.identify`; and
        ``"tripped"``, the axes whose winding cut off during heating (do not fit those: lower their
        load).
    """
    if sensor not in ("housing", "winding"):
        raise ValueError(f"sensor must be 'housing' or 'winding', got {sensor!r}")
    plant = plant if plant is not None else ThermalPlant()
    tau_load = np.broadcast_to(np.asarray(tau_load, dtype=float), (len(plant.joint_names),))
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    runs = (("heating", tau_load, heating_s), ("cooling", np.zeros_like(tau_load), cooling_s))
    for name, tau, duration in runs:
        n = int(round(duration / dt))
        t = np.empty(n)
        T = np.empty((n, len(plant.joint_names)))
        for k in range(n):
            t[k] = plant.time_s
            T[k] = plant._Th if sensor == "housing" else plant._Tw
            plant.step(tau, dt)
        out[f"{name}_t"] = t
        out[f"{name}_T"] = T + rng.normal(0.0, noise_c, T.shape) if noise_c > 0 else T
        if name == "heating":
            # An axis that tripped stopped heating: its curve is not a constant-load response.
            out["tripped"] = plant.tripped
    return out
