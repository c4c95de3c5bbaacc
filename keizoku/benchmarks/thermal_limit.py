"""The thermal torque limiter's experiment (``thesis/ch3.md`` §6.2 in our simulator; issue 3).

A high-load posture is held for minutes of thermal time, once under the limiter and once without
it, and the simulator's ground-truth motor plant (winding temperatures, servo-off at its own cut-off)
scores both runs. The thesis's STARO run held its knee at about 200 N m and its estimate at or
below T_max with the limiter, and went above 400 N m and 140 °C without it.

**The load: squeezing the box.** The robot holds the 4 kg box in both hands (grasp welds engaged
within tolerance, as in the carry trial), then its palm targets are moved ``squeeze_m`` into the
box on each side. The welded box cannot shrink, so the arms press on it through their position
servos: an internal force that the posture holds indefinitely (about 145 N m on each shoulder
roll for 2 cm, 90 N m on each collar yaw), with nothing that slides or tips to relax it. A
gravity load on a leg is the wrong test for a torque limiter (yielding a knee in a crouch only
deepens the crouch until the joint trips), and the arms' own weight with the box is about 60 N m,
under their continuous rating. When the limiter yields a shoulder, the squeeze relaxes to what the
joints can hold and the robot keeps standing with the box in its hands: the thesis's intended
behaviour, a task that goes on at a lower force instead of a motor that cuts out.

**The estimator.** The limiter is fed Eq. 3.14's τ_max from the lumped estimator (Eq. 3.4/3.12),
identified first on this plant's *winding* temperature by the thesis's heating/cooling fits
(Eqs. 3.5-3.10; JAXON's drives estimate winding temperature in hardware). The estimator defaults in
``keizoku/robot/thermal_params.yaml`` are the thesis's STARO-derived figures, not this plant's: for
the arm drives their continuous torque (145 N m) heats this plant's winding past its 150 °C cut-off
(an ideal limiter fed by them, on the plant alone: estimate 99.7 °C, winding tripped at 150 °C; fed
by the winding-identified estimator: winding 98.5 °C at most over 30 minutes).

**Shortened thermal time.** The plant and the estimator run ``time_scale`` times faster than the
physics (60: one sim second heats like a minute); the limiter's torque loop (τ_c = 0.1 s) runs on
physics time. The arm drives' thermal time constant (≈ 220 s) is then ≈ 3.7 sim seconds, still
much longer than the limiter's, and the hold covers several time constants.

The controller reads only its sensor frame; the plant's temperatures are read for scoring only.
"""

from __future__ import annotations

import time

import numpy as np

from keizoku.benchmarks.walking import hold_box, make_robot, step
from keizoku.robot.description import JOINT_NAMES
from keizoku.sim.scenes import BOX_SIZE
from keizoku.sim.thermal_plant import ThermalPlant, heating_cooling_run
from keizoku.world_model import thermal

TIME_SCALE = 60.0  # thermal seconds per sim second
SQUEEZE_M = 0.025  # palm targets this far into the box on each side
HOLD_S = 12.0  # sim seconds of squeezing (= 12 thermal minutes at 60x)


def identified_params(alpha: float = 0.0, id_fraction: float = 0.85) -> thermal.ThermalParams:
    """Estimator parameters identified on the simulator plant's winding (Eqs. 3.5-3.10).

    Heating at ``id_fraction`` of the defaults' continuous torque, then cooling, on every axis at
    once (thermal time, the plant alone: cheap); ``k_h, k_c`` fitted per joint with copper
    coefficient ``alpha`` (0: the thesis's model). T_max, T_a and the horizon are the defaults'.
    """
    d = thermal.load_thermal_params()
    tau_id = id_fraction * thermal.continuous_torque(d.k_h, d.k_c, d.T_max, d.T_a)
    runs = heating_cooling_run(tau_id, plant=ThermalPlant(d.joint_names, ambient_c=float(d.T_a[0])),
                               sensor="winding")
    k_h, k_c = thermal.identify(runs["heating_t"], runs["heating_T"], runs["cooling_t"], runs["cooling_T"],
                                d.T_a, tau_id, alpha)
    return thermal.ThermalParams(d.joint_names, d.joint_classes, k_h, k_c, d.T_max, d.T_a, d.horizon, alpha)


def squeeze_box(wbc, squeeze_m: float, duration: float = 1.0) -> None:
    """Move both palm targets ``squeeze_m`` into the held box (the carry pose of ``hold_box``)."""
    half = BOX_SIZE[0] / 2
    for side, sy in (("left", 1.0), ("right", -1.0)):
        T = np.eye(4)
        T[:3, :3] = np.array([[1.0, 0, 0], [0, 0, sy], [0, -sy, 0]]).T
        T[:3, 3] = [0.42, sy * (half - squeeze_m), 0.12]
        wbc.move_hand(side, T, duration, frame="base")


def hold_trial(limiter: bool, seed: int = 0, *, squeeze_m: float = SQUEEZE_M, hold_s: float = HOLD_S,
               time_scale: float = TIME_SCALE, params: thermal.ThermalParams | None = None) -> dict:
    """One run: grasp the box, squeeze it for ``hold_s`` sim seconds, with or without the limiter.

    The thermal estimator runs from the first tick on the measured joint torques (thermal time
    ``time_scale`` x sim time) in both runs; only with ``limiter`` are its limits given to the
    controller. Returns figures of the hottest joint (by the plant's winding) and the whole run.
    """
    t_cpu = time.process_time()
    params = params if params is not None else identified_params()
    sim, wbc = make_robot("table", seed, thermal_time_scale=time_scale)
    est = thermal.ThermalEstimator(params)
    dt_thermal = sim.control_period * time_scale
    n = len(JOINT_NAMES)
    peak_w = np.full(n, -np.inf)
    peak_tau = np.zeros(n)
    peak_est = np.full(n, -np.inf)
    held_tau: list[np.ndarray] = []
    hold_start = [np.inf]

    def on_tick() -> None:
        frame = sim.read()
        est.update(frame.tau, dt_thermal)
        if limiter:
            wbc.set_torque_limits(est.torque_limits())
        w = sim.thermal.winding_temperature  # ground truth, scoring only
        np.maximum(peak_w, w, out=peak_w)
        np.maximum(peak_est, est.T, out=peak_est)
        if sim.time >= hold_start[0]:
            np.maximum(peak_tau, np.abs(frame.tau), out=peak_tau)
            if sim.time >= hold_start[0] + 0.8 * hold_s:
                held_tau.append(np.abs(frame.tau))

    ok = step(sim, wbc, 1.6, on_tick) and hold_box(sim, wbc, on_tick=on_tick)
    if ok:
        squeeze_box(wbc, squeeze_m)
        hold_start[0] = sim.time
        ok = step(sim, wbc, hold_s, on_tick)
    hottest = int(np.argmax(peak_w))
    held = np.mean(held_tau, axis=0) if held_tau else np.full(n, np.nan)
    hands = sim.read().hand_state
    return {
        "limiter": limiter,
        "fell": (not ok) or sim.fell(),
        "fall_reason": wbc.fall_reason,
        "box_held": all(v == "holding" for v in hands.values()),
        "hottest_joint": JOINT_NAMES[hottest],
        "peak_winding_c": float(peak_w[hottest]),
        "peak_torque_nm": float(peak_tau[hottest]),
        "held_torque_nm": float(held[hottest]),
        "peak_estimate_c": float(peak_est[hottest]),
        "T_max_c": float(params.T_max[hottest]),
        "max_winding_margin_c": float(np.max(peak_w - params.T_max)),
        "tripped": [JOINT_NAMES[i] for i in np.flatnonzero(sim.thermal.tripped)],
        "thermal_s": sim.thermal.time_s,
        "cpu_s": time.process_time() - t_cpu,
    }


def limiter_experiment(seed: int = 0, *, squeeze_m: float = SQUEEZE_M, hold_s: float = HOLD_S,
                       time_scale: float = TIME_SCALE) -> dict:
    """The experiment of ``thesis/ch3.md`` §6.2 here: the same held squeeze with and without the limiter.

    Returns:
        ``{"with_limiter": {...}, "without_limiter": {...}}`` (each :func:`hold_trial`'s figures)
        and the headline figures of the hottest joint in each run: ``peak_torque_nm_*``,
        ``held_torque_nm_*`` (mean |τ| over the last 20 % of the hold), ``peak_winding_c_*``,
        plus ``T_max_c``, ``time_scale``, ``hold_thermal_s`` and the identified estimator's
        continuous torque of the hottest joint (``continuous_torque_nm``).
    """
    params = identified_params()
    on = hold_trial(True, seed, squeeze_m=squeeze_m, hold_s=hold_s, time_scale=time_scale, params=params)
    off = hold_trial(False, seed, squeeze_m=squeeze_m, hold_s=hold_s, time_scale=time_scale, params=params)
    j = JOINT_NAMES.index(on["hottest_joint"])
    return {
        "seed": seed, "squeeze_m": squeeze_m, "time_scale": time_scale, "hold_thermal_s": hold_s * time_scale,
        "T_max_c": on["T_max_c"], "continuous_torque_nm": float(params.continuous_torque()[j]),
        "peak_torque_nm_with": on["peak_torque_nm"], "held_torque_nm_with": on["held_torque_nm"],
        "peak_winding_c_with": on["peak_winding_c"],
        "peak_torque_nm_without": off["peak_torque_nm"], "held_torque_nm_without": off["held_torque_nm"],
        "peak_winding_c_without": off["peak_winding_c"],
        "with_limiter": on, "without_limiter": off,
    }
