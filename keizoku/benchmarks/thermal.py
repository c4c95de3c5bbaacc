"""Thermal model identification and the estimator-vs-plant benchmark (thesis ch. 3; issue 4).

* ``keizoku identify thermal``: heating and cooling runs on the simulator's three-part motor plant
  (``keizoku.sim.thermal_plant``), one representative joint per drive class, read through the
  housing sensor (as the thesis's thermocouple, and JAXON's drives' thermistor); the fits of
  Eqs. 3.5-3.10 (:func:`keizoku.world_model.thermal.identify_corrected`, or with
  ``--thesis-model`` the thesis's own :func:`~keizoku.world_model.thermal.identify`); the result
  printed per class and written to the robot's thermal parameter file (atomically; other classes,
  defaults and per-joint overrides kept).
* ``keizoku bench thermal --json``: the same identification in memory, then the identified
  estimator against a fresh plant over a 30-minute high-load profile: ``max_abs_error_c``
  (|estimate - housing|, all 33 joints; target 1 °C, the thesis's Fig. 3.5 accuracy), per class,
  the thesis model's figure on the same runs and profile, and the cost of one estimator update.

The runs: a heating run at ``load_fraction`` of the prior file's continuous torque from ambient,
then a cooling run at zero torque (the thesis's pair, §3.3.2), and for the corrected model a
second heating run at ``low_fraction`` from ambient (on hardware: after the motor has cooled; here
a fresh plant), which separates the winding's share of the copper loss from k_h. The plant's
parameters are never read by the fit; the benchmark reads the plant's temperatures only to score.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from keizoku.sim.thermal_plant import ThermalPlant, heating_cooling_run
from keizoku.world_model import thermal

MODELS = ("corrected", "thesis")


def class_representatives(params: thermal.ThermalParams,
                          classes: Sequence[str] | None = None) -> dict[str, str]:
    """One joint per drive class (the first in joint order), for the classes wanted.

    Raises:
        ValueError: a requested class that no joint of ``params`` has.
    """
    reps: dict[str, str] = {}
    for name, cls in zip(params.joint_names, params.joint_classes):
        reps.setdefault(cls, name)
    if classes is None:
        return reps
    unknown = [c for c in classes if c not in reps]
    if unknown:
        raise ValueError(f"unknown joint class {', '.join(unknown)}; known: {', '.join(reps)}")
    return {c: reps[c] for c in classes}


def identify_on_plant(prior: thermal.ThermalParams, *, model: str = "corrected",
                      classes: Sequence[str] | None = None, load_fraction: float = 0.9,
                      low_fraction: float = 0.45, heating_s: float = 2400.0, cooling_s: float = 2400.0,
                      dt: float = 1.0, noise_c: float = 0.05, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Identify each drive class on the sim plant (runs on one representative joint per class).

    Args:
        prior: parameters that set the loads (their continuous torque), T_a and the joints.
        model: ``"corrected"`` (k_h, k_c, alpha, rho, lag; :func:`thermal.identify_corrected`) or
            ``"thesis"`` (k_h, k_c by Eqs. 3.8-3.10 from the high-load pair; corrections 0).
        classes: drive classes to identify (None: all of ``prior``'s).
        load_fraction: heating load as a fraction of the prior's continuous torque.
        low_fraction: the second heating load (corrected model only), < load_fraction.
        heating_s, cooling_s: run lengths [s] (several time constants each).
        dt: sample period [s].
        noise_c: housing sensor noise (standard deviation) [°C].
        seed: noise seed.

    Returns:
        Per class: the fit (``k_h``, ``k_c``, ``alpha_per_k``, ``winding_ratio``, ``winding_lag_s``,
        ``time_constant_s``, ``heating`` runs with their steady rise) plus ``joint`` and ``model``.

    Raises:
        ValueError: bad arguments, or a load that trips a drive (lower ``load_fraction``).
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    if not (0.0 < load_fraction <= 1.2):
        raise ValueError(f"load fraction must be in (0, 1.2], got {load_fraction}")
    if model == "corrected" and not (0.0 < low_fraction < 0.8 * load_fraction):
        raise ValueError(f"low fraction must be in (0, 0.8 x load fraction), got {low_fraction}")
    if not (heating_s > 0 and cooling_s > 0 and 0 < dt <= 0.05 * min(heating_s, cooling_s)):
        raise ValueError("run lengths must be positive and much longer than the sample period")
    reps = class_representatives(prior, classes)
    names = list(reps.values())
    idx = [prior.index(n) for n in names]
    T_a = float(prior.T_a[idx[0]])
    if np.ptp(prior.T_a[idx]) > 0:
        raise ValueError("identification needs one ambient temperature for all classes")
    tau_cont = prior.continuous_torque()[idx]
    loads = [load_fraction] + ([low_fraction] if model == "corrected" else [])
    runs = []
    for k, frac in enumerate(loads):
        plant = ThermalPlant(names, ambient_c=T_a)
        r = heating_cooling_run(frac * tau_cont, heating_s=heating_s, cooling_s=cooling_s if k == 0 else dt,
                                dt=dt, noise_c=noise_c, seed=seed + 17 * k, plant=plant)
        if r["tripped"].any():
            hot = [n for n, tr in zip(names, r["tripped"]) if tr]
            raise ValueError(f"identification load tripped {', '.join(hot)}: lower the load fraction")
        runs.append((frac * tau_cont, r))
    out: dict[str, dict[str, Any]] = {}
    for j, (cls, name) in enumerate(reps.items()):
        hi = runs[0][1]
        if model == "thesis":
            tau = float(runs[0][0][j])
            k_h, k_c = thermal.identify(hi["heating_t"], hi["heating_T"][:, j], hi["cooling_t"],
                                        hi["cooling_T"][:, j], T_a, tau)
            fit = {"k_h": k_h, "k_c": k_c, "alpha_per_k": 0.0, "winding_ratio": 0.0, "winding_lag_s": 0.0,
                   "time_constant_s": 1.0 / k_c,
                   "heating": [{"tau_nm": tau, "steady_rise_c": float(thermal.steady_rise(k_h, k_c, tau)),
                                "decay_rate_per_s": k_c}]}
        else:
            heatings = [(r["heating_t"], r["heating_T"][:, j], float(tau[j])) for tau, r in runs]
            fit = thermal.identify_corrected(heatings, hi["cooling_t"], hi["cooling_T"][:, j], T_a)
        fit.update(joint=name, model=model)
        out[cls] = fit
    return out


def params_with_fits(prior: thermal.ThermalParams, fits: Mapping[str, Mapping[str, Any]]) -> thermal.ThermalParams:
    """``prior`` with each identified class's values set on all of that class's joints."""
    arrays = {k: np.array(getattr(prior, a), dtype=float) for k, a in (
        ("k_h", "k_h"), ("k_c", "k_c"), ("alpha_per_k", "alpha"), ("winding_ratio", "winding_ratio"),
        ("winding_lag_s", "winding_lag_s"))}
    for i, cls in enumerate(prior.joint_classes):
        if cls in fits:
            for key, arr in arrays.items():
                arr[i] = float(fits[cls][key])
    return thermal.ThermalParams(prior.joint_names, prior.joint_classes, arrays["k_h"], arrays["k_c"],
                                 prior.T_max, prior.T_a, prior.horizon, arrays["alpha_per_k"],
                                 dict(prior.sources), arrays["winding_ratio"], arrays["winding_lag_s"])


def track_plant(estimators: Mapping[str, thermal.ThermalParams], tau_ref: np.ndarray, *,
                duration_s: float = 1800.0, dt: float = 0.1, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Drive a fresh plant and each estimator with one high-load profile; score |estimate - plant|.

    The plant's housing and winding temperatures are read here for scoring only.

    Returns:
        Per estimator: ``max_abs_error_c`` (against the housing), ``per_joint`` and per-class
        maxima, ``mean_signed_error_c``, ``max_abs_error_winding_c`` (its winding estimate against
        the plant's winding); and ``"plant"``: peak temperatures and trips.
    """
    first = next(iter(estimators.values()))
    names, classes = first.joint_names, first.joint_classes
    t, tau = thermal.high_load_profile(tau_ref, duration_s, dt, seed)
    plant = ThermalPlant(names, ambient_c=float(first.T_a[0]))
    ests = {k: thermal.ThermalEstimator(p) for k, p in estimators.items()}
    n = len(names)
    err = {k: np.zeros(n) for k in ests}
    err_w = {k: np.zeros(n) for k in ests}
    signed = {k: np.zeros(n) for k in ests}
    peak_h, peak_w = np.zeros(n), np.zeros(n)
    for k in range(t.size):
        plant.step(tau[k], dt)
        Th, Tw = plant.housing_temperature, plant.winding_temperature
        np.maximum(peak_h, Th, out=peak_h)
        np.maximum(peak_w, Tw, out=peak_w)
        for key, est in ests.items():
            e = est.update(tau[k], dt) - Th
            signed[key] += e
            np.maximum(err[key], np.abs(e), out=err[key])
            np.maximum(err_w[key], np.abs(est.winding_temperature - Tw), out=err_w[key])
    out: dict[str, dict[str, Any]] = {}
    for key in ests:
        e = err[key]
        per_class = {}
        for i, cls in enumerate(classes):
            per_class[cls] = max(per_class.get(cls, 0.0), float(e[i]))
        out[key] = {"max_abs_error_c": float(e.max()), "worst_joint": names[int(e.argmax())],
                    "per_class_max_abs_error_c": {c: round(v, 3) for c, v in per_class.items()},
                    "per_joint_max_abs_error_c": dict(zip(names, e.round(3).tolist())),
                    "mean_signed_error_c": float(signed[key].mean() / t.size),
                    "max_abs_error_winding_c": float(err_w[key].max())}
    out["plant"] = {"peak_housing_c": float(peak_h.max()), "peak_winding_c": float(peak_w.max()),
                    "tripped": int(plant.tripped.sum())}
    return out


def update_cost_us(params: thermal.ThermalParams, n: int = 20000,
                   model_step_s: float = thermal.DEFAULT_MODEL_STEP_S) -> float:
    """CPU microseconds of one 2 ms estimator tick plus its torque limits, all joints (process time).

    With the default ``model_step_s`` the model steps every 10th tick (the amortised cost per
    control tick); with 0 every tick is a full model step and a fresh limit.
    """
    est = thermal.ThermalEstimator(params, model_step_s=model_step_s)
    rng = np.random.default_rng(0)
    taus = rng.normal(0.0, 50.0, (256, len(params.joint_names)))
    for i in range(200):
        est.update(taus[i & 255], 0.002)
        est.torque_limits()
    t0 = time.process_time()
    for i in range(n):
        est.update(taus[i & 255], 0.002)
        est.torque_limits()
    return (time.process_time() - t0) / n * 1e6


def bench_thermal(params_path: str | None = None, duration_s: float = 1800.0, dt: float = 0.1,
                  noise_c: float = 0.05, seed: int = 0, load_scale: float = 1.1) -> dict[str, Any]:
    """``keizoku bench thermal``: identify on the plant, then track it over 30 minutes.

    Identification as ``keizoku identify thermal`` (both models, from the same noisy runs), in
    memory: the robot's parameter file is only the prior that sets the loads. The profile's
    reference torque is ``load_scale`` x the corrected model's continuous torque (the torque it
    believes each joint can hold forever; 1.1: the housing swings from ambient to just above
    T_max, no drive trips), so the figure does not depend on what the parameter file holds.

    Returns:
        One JSON-able dict: ``max_abs_error_c`` (the default, corrected model; target 1 °C),
        ``per_class_max_abs_error_c``, ``thesis_model_max_abs_error_c`` and its per-class figures,
        the identified ``alpha_per_k`` (and rho, lag) per class, the plant's peaks, and
        ``thermal_update_us`` (corrected model, 33 joints, per 2 ms control tick; target < 20 us)
        with ``thermal_update_thesis_us`` as the baseline, and ``thermal_model_step_us`` (the
        model stepped on every tick, no accumulation) with its thesis-model baseline.
    """
    t0 = time.process_time()
    prior = thermal.load_thermal_params(params_path)
    fits = {m: identify_on_plant(prior, model=m, noise_c=noise_c, seed=seed) for m in MODELS}
    params = {m: params_with_fits(prior, f) for m, f in fits.items()}
    tau_ref = load_scale * params["corrected"].continuous_torque()
    tr = track_plant(params, tau_ref, duration_s=duration_s, dt=dt, seed=seed)
    c, th = tr["corrected"], tr["thesis"]
    cost = update_cost_us(params["corrected"])
    cost_thesis = update_cost_us(params["thesis"])
    step = update_cost_us(params["corrected"], model_step_s=0.0)
    step_thesis = update_cost_us(params["thesis"], model_step_s=0.0)
    return {
        "max_abs_error_c": round(c["max_abs_error_c"], 3),
        "target_c": 1.0,
        "model": "corrected (Eq. 3.4 + copper at the winding temperature + winding lag)",
        "worst_joint": c["worst_joint"],
        "per_class_max_abs_error_c": c["per_class_max_abs_error_c"],
        "mean_signed_error_c": round(c["mean_signed_error_c"], 3),
        "max_abs_error_winding_c": round(c["max_abs_error_winding_c"], 3),
        "thesis_model_max_abs_error_c": round(th["max_abs_error_c"], 3),
        "thesis_model_per_class_max_abs_error_c": th["per_class_max_abs_error_c"],
        "alpha_per_k": {k: round(v["alpha_per_k"], 5) for k, v in fits["corrected"].items()},
        "winding_ratio": {k: round(v["winding_ratio"], 3) for k, v in fits["corrected"].items()},
        "winding_lag_s": {k: round(v["winding_lag_s"], 2) for k, v in fits["corrected"].items()},
        "k_h": {k: float(f"{v['k_h']:.4g}") for k, v in fits["corrected"].items()},
        "k_c": {k: float(f"{v['k_c']:.4g}") for k, v in fits["corrected"].items()},
        "thesis_model_k_h": {k: float(f"{v['k_h']:.4g}") for k, v in fits["thesis"].items()},
        "peak_housing_c": round(tr["plant"]["peak_housing_c"], 2),
        "peak_winding_c": round(tr["plant"]["peak_winding_c"], 2),
        "tripped": tr["plant"]["tripped"],
        "profile_reference": f"{load_scale:g} x identified continuous torque",
        "profile_s": duration_s, "dt_s": dt, "sensor_noise_c": noise_c, "seed": seed,
        "thermal_update_us": round(cost, 2),
        "thermal_update_thesis_us": round(cost_thesis, 2),
        "thermal_model_step_us": round(step, 2),
        "thermal_model_step_thesis_us": round(step_thesis, 2),
        "timing": (f"process_time, 33 joints, update + torque_limits per 2 ms tick; the model steps every "
                   f"{thermal.DEFAULT_MODEL_STEP_S * 1e3:g} ms (thermal_update_us) or every tick (model_step)"),
        "bench_cpu_s": round(time.process_time() - t0, 1),
    }


# ------------------------------------------------------------------------------------------------
# keizoku identify thermal
# ------------------------------------------------------------------------------------------------


def add_identify_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``keizoku identify thermal``."""
    parser.description = ("Fit K_h, K_c (thesis Eqs. 3.5-3.10; by default with the copper and winding "
                          "corrections) per joint class from heating and cooling runs on the sim's motor "
                          "plant, and write them to the robot's thermal parameter file.")
    parser.add_argument("--params", default=None, metavar="FILE",
                        help=f"prior parameter file: sets the loads, kept fields (default {thermal.PARAMS_PATH})")
    parser.add_argument("--out", default=None, metavar="FILE",
                        help="write here (default: over the --params file)")
    parser.add_argument("--dry-run", action="store_true", help="print the fit, write nothing")
    parser.add_argument("--thesis-model", action="store_true",
                        help="fit k_h, k_c only (Eqs. 3.8-3.10), corrections set to 0")
    parser.add_argument("--classes", default=None, metavar="A,B",
                        help="comma-separated drive classes to identify (default: all)")
    parser.add_argument("--load-fraction", type=float, default=0.9,
                        help="heating load, fraction of the prior's continuous torque (default 0.9)")
    parser.add_argument("--low-fraction", type=float, default=0.45,
                        help="second heating load for the corrected model (default 0.45)")
    parser.add_argument("--noise", type=float, default=0.05, help="housing sensor noise [degC] (default 0.05)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the fit as one JSON object")


def identify_main(args: argparse.Namespace) -> int:
    """Run ``keizoku identify thermal``; bad input raises ValueError (one line from the CLI)."""
    import json

    if not args.noise >= 0:
        raise ValueError(f"--noise must be >= 0, got {args.noise}")
    src = Path(args.params) if args.params else thermal.PARAMS_PATH
    prior = thermal.load_thermal_params(src)
    classes = [c.strip() for c in args.classes.split(",") if c.strip()] if args.classes else None
    if classes is not None and not classes:
        raise ValueError("--classes is empty")
    model = "thesis" if args.thesis_model else "corrected"
    fits = identify_on_plant(prior, model=model, classes=classes, load_fraction=args.load_fraction,
                             low_fraction=args.low_fraction, noise_c=args.noise, seed=args.seed)
    target = Path(args.out) if args.out else src
    if args.json:
        print(json.dumps({"model": model, "out": None if args.dry_run else str(target), "classes": fits}))
    else:
        print(f"thermal identification on the sim plant ({model} model; housing sensor, noise "
              f"{args.noise:g} degC, seed {args.seed}):")
        print(f"  {'class':<12} {'joint':<20} {'K_h [C/(Nm)^2/s]':>16} {'K_c [1/s]':>10} {'1/K_c [s]':>9} "
              f"{'load [Nm]':>9} {'rise [C]':>8} {'alpha':>8} {'rho':>6} {'lag [s]':>7}")
        for cls, f in fits.items():
            h = f["heating"][0]
            print(f"  {cls:<12} {f['joint']:<20} {f['k_h']:>16.4e} {f['k_c']:>10.4e} {f['time_constant_s']:>9.1f} "
                  f"{h['tau_nm']:>9.1f} {h['steady_rise_c']:>8.2f} {f['alpha_per_k']:>8.5f} "
                  f"{f['winding_ratio']:>6.3f} {f['winding_lag_s']:>7.2f}")
    if args.dry_run:
        if not args.json:
            print("dry run: nothing written")
        return 0
    source = (f"identified on the sim plant (keizoku identify thermal, {model} model, load "
              f"{args.load_fraction:g}" + (f"/{args.low_fraction:g}" if model == "corrected" else "")
              + f" of the prior's continuous torque, noise {args.noise:g} degC, seed {args.seed})")
    keys = ("k_h", "k_c", "alpha_per_k", "winding_ratio", "winding_lag_s")
    values = {c: {k: float(f"{f[k]:.5g}") for k in keys} for c, f in fits.items()}  # 5 digits: readable
    written = thermal.write_identified_classes(src, values, source, out=target)
    thermal.load_thermal_params(written)  # what the estimator will read must load
    if not args.json:
        print(f"wrote {written}")
    return 0
