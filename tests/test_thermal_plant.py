"""The simulator's ground-truth motor thermal plant (keizoku.sim.thermal_plant; thesis §3.3.1).

Also the benchmark figure of issue 4: an estimator identified on this plant (heating and cooling
runs on the housing sensor) against the plant over a 30-minute high-load profile.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from keizoku.robot.description import DRIVES, JOINT_NAMES
from keizoku.sim.thermal_plant import (
    PLANT_CLASSES,
    WINDING_TRIP_C,
    ThermalPlant,
    heating_cooling_run,
)
from keizoku.world_model import thermal as th

KNEE = JOINT_NAMES.index("left_knee")
ELBOW = JOINT_NAMES.index("left_elbow")


def test_plant_differs_from_estimator_defaults():
    """The documented check: the truth is not the estimator's model, in structure or numbers."""
    defaults = th.load_thermal_params()
    plant = ThermalPlant()
    k_h, k_c = plant.effective_lumped_params(T_ref_c=60.0)
    dev_h = k_h / defaults.k_h - 1.0
    dev_c = k_c / defaults.k_c - 1.0
    dev_gain = (k_h / k_c) / (defaults.k_h / defaults.k_c) - 1.0
    worst = np.maximum.reduce([np.abs(dev_h), np.abs(dev_c), np.abs(dev_gain)])
    for name, cls, w in zip(JOINT_NAMES, plant.joint_classes, worst):
        assert 0.10 <= w <= 0.30, f"{name} ({cls}): plant within {w:.0%} of the estimator defaults"
    assert np.any(dev_gain > 0.1) and np.any(dev_gain < -0.1)  # hotter and cooler than assumed
    # Structure: two nodes (the winding leads and runs hotter), copper resistance rising with T.
    assert np.all(plant.c_w * plant.r_wh < 5.0) and np.all(plant.c_h * plant.r_ha > 60.0)
    k_h_hot, _ = plant.effective_lumped_params(T_ref_c=120.0)
    np.testing.assert_allclose(k_h_hot / k_h, (1 + 0.0039 * 100) / (1 + 0.0039 * 40))
    # Water-cooled joints lose heat to the coolant through a lower resistance.
    water = [c for c, d in DRIVES.items() if d.water_cooled]
    assert max(PLANT_CLASSES[c].r_ha_k_per_w for c in water) < min(
        PLANT_CLASSES[c].r_ha_k_per_w for c, d in DRIVES.items() if not d.water_cooled)


def test_current_from_torque():
    plant = ThermalPlant()
    tau = np.zeros(33)
    tau[KNEE] = 196.8
    tau[ELBOW] = -94.46
    i = plant.current(tau)
    assert i[KNEE] == pytest.approx(196.8 / (240.0 * 0.0410))  # the pair's Kt: each motor carries I
    assert i[ELBOW] == pytest.approx(94.46 / (460.8 * 0.0205))
    assert i[KNEE] == pytest.approx(20.0) and i[ELBOW] == pytest.approx(10.0, rel=1e-3)


def test_heats_and_cools():
    plant = ThermalPlant()
    tau = 0.7 * th.load_thermal_params().continuous_torque()
    prev_w, prev_h = plant.winding_temperature, plant.housing_temperature
    for _ in range(600):
        plant.step(tau, 1.0)
        w, h = plant.winding_temperature, plant.housing_temperature
        assert np.all(w >= prev_w) and np.all(h >= prev_h) and np.all(w > h)
        prev_w, prev_h = w, h
    assert np.all(h > 45.0) and not plant.tripped.any()
    for _ in range(3000):
        plant.step(np.zeros(33), 1.0)
    w, h = plant.winding_temperature, plant.housing_temperature
    assert np.all(w < prev_w) and np.all(np.abs(h - 25.0) < 2.0)
    # The winding cools first (it dumps into the housing): after a cut, winding and housing meet.
    assert np.all(np.abs(w - h) < 0.5)


def test_steady_state_and_step_size_robustness():
    plant_a, plant_b = ThermalPlant(), ThermalPlant()
    tau = 0.9 * th.load_thermal_params().continuous_torque()
    for _ in range(120):
        plant_a.step(tau, 1.0)  # identification-run steps
    for _ in range(12000):
        plant_b.step(tau, 0.01)  # control-rate-like steps
    np.testing.assert_allclose(plant_a.winding_temperature, plant_b.winding_temperature, atol=2e-3)
    np.testing.assert_allclose(plant_a.housing_temperature, plant_b.housing_temperature, atol=2e-3)
    # Steady state: R_e(T_w)·I² through R_wh + R_ha; solve the copper fixed point directly.
    plant = ThermalPlant()
    for _ in range(4000):  # > 15 slow time constants
        plant.step(tau, 1.0)
    i2 = plant.current(tau) ** 2
    Tw = plant.winding_temperature
    p = plant.r_e20 * (1 + 0.0039 * (Tw - 20.0)) * i2
    np.testing.assert_allclose(Tw - 25.0, p * (plant.r_wh + plant.r_ha), rtol=1e-3)
    np.testing.assert_allclose(plant.housing_temperature - 25.0, p * plant.r_ha, rtol=1e-3)


def test_time_scale():
    fast = ThermalPlant(time_scale=60.0)
    slow = ThermalPlant()
    tau = 0.8 * th.load_thermal_params().continuous_torque()
    for _ in range(100):
        fast.step(tau, 1.0)  # 100 s of sim time = 100 min of thermal time
    for _ in range(600):
        slow.step(tau, 10.0)
    np.testing.assert_allclose(fast.winding_temperature, slow.winding_temperature, atol=1e-6)
    assert fast.time_s == pytest.approx(6000.0)


def test_trips_and_latches_per_axis():
    plant = ThermalPlant(trip_c=WINDING_TRIP_C)
    tau = np.zeros(33)
    tau[KNEE] = 600.0  # far above its continuous torque (≈ 200 N m at the estimator's T_max)
    tau[ELBOW] = 20.0
    t_trip = None
    for k in range(600):
        plant.step(tau, 1.0)
        if plant.tripped[KNEE] and t_trip is None:
            t_trip = k
    assert t_trip is not None and t_trip < 120
    tripped = plant.tripped
    assert tripped[KNEE] and tripped.sum() == 1  # only that axis; the others keep holding
    w_peak = plant.winding_temperature[KNEE]
    assert w_peak < WINDING_TRIP_C + 5.0  # its drive cut the current: no more copper loss
    for _ in range(2000):
        plant.step(tau, 1.0)  # the backend would servo it off; even if torque were asked for...
    assert plant.tripped[KNEE] and plant.winding_temperature[KNEE] < 60.0  # ...it stays latched
    plant.clear_trip()
    assert not plant.tripped.any()
    hot = ThermalPlant(T0_c=160.0)
    hot.step(np.zeros(33), 0.0)
    assert hot.tripped.all()
    hot.clear_trip()  # re-arming refuses axes still above the limit
    assert hot.tripped.all()


def test_state_round_trip():
    a = ThermalPlant()
    tau = th.load_thermal_params().continuous_torque()
    tau[KNEE] = 700.0
    for _ in range(300):
        a.step(tau, 1.0)
    b = ThermalPlant()
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))
    for _ in range(10):
        a.step(tau, 1.0)
        b.step(tau, 1.0)
    np.testing.assert_array_equal(a.winding_temperature, b.winding_temperature)
    np.testing.assert_array_equal(a.tripped, b.tripped)
    with pytest.raises(ValueError):
        ThermalPlant(["left_knee"]).load_state_dict(a.state_dict())


def test_identification_on_the_plant_finds_its_housing_equivalent():
    defaults = th.load_thermal_params()
    tau_id = 0.85 * defaults.continuous_torque()
    runs = heating_cooling_run(tau_id, noise_c=0.05, seed=3)
    assert not runs["tripped"].any()
    k_h, k_c = th.identify(runs["heating_t"], runs["heating_T"], runs["cooling_t"],
                           runs["cooling_T"], 25.0, tau_id)
    # The fit's steady rise is the housing's true one, at the winding temperature the run ended
    # at; its k_c is the plant's slow mode. So k_h is the plant's equivalent at that temperature.
    plant = ThermalPlant()
    for _ in range(4000):  # the heating run's steady state, for its winding temperature
        plant.step(tau_id, 1.0)
    k_h_eff, k_c_eff = plant.effective_lumped_params(T_ref_c=plant.winding_temperature)
    np.testing.assert_allclose(k_c, k_c_eff, rtol=0.03)  # the slow mode is what cooling shows
    np.testing.assert_allclose(k_h, k_h_eff * k_c / k_c_eff, rtol=0.03)  # (curve shape: two modes)


def test_identified_estimator_tracks_plant_over_30_minutes():
    """Issue 4's benchmark figure: identify on the plant, then track a 30-minute high-load profile.

    Against the housing (the sensed temperature the thesis validated against), with the
    identification of ``keizoku identify thermal`` (noisy housing sensor). The thesis's model
    (k_h, k_c by Eqs. 3.8-3.10) cannot follow the plant's copper loss, which grows ≈ 30 % from
    ambient to T_max, mostly in the winding that leads the housing; the corrected model (the
    default identification) stays within the thesis's ≈ 1 °C.
    """
    from keizoku.benchmarks.thermal import (
        MODELS,
        identify_on_plant,
        params_with_fits,
        track_plant,
    )

    prior = th.load_thermal_params()
    params = {m: params_with_fits(prior, identify_on_plant(prior, model=m, seed=3)) for m in MODELS}
    tr = track_plant(params, 1.1 * params["corrected"].continuous_torque(), seed=3)
    c, t = tr["corrected"], tr["thesis"]
    print(f"\n[thermal benchmark] corrected: max |estimate - housing| = {c['max_abs_error_c']:.2f} °C "
          f"(worst {c['worst_joint']}); thesis model: {t['max_abs_error_c']:.2f} °C; plant peaks "
          f"housing {tr['plant']['peak_housing_c']:.1f} °C / winding {tr['plant']['peak_winding_c']:.1f} °C")
    assert tr["plant"]["tripped"] == 0 and tr["plant"]["peak_housing_c"] > 90.0  # a high-load profile
    assert c["max_abs_error_c"] < 0.5  # issue 4: 1 °C; 0.1-0.2 °C over seeds 0-4
    assert abs(c["mean_signed_error_c"]) < 0.2  # no bias either
    assert t["max_abs_error_c"] > 3.0  # the thesis's model on the same runs: the gap is real
    # The winding estimate (node + rho x the heat flow) follows the plant's winding within a few °C,
    # where the housing-referenced thesis model misses it by over 15 °C.
    assert c["max_abs_error_winding_c"] < 6.0 and t["max_abs_error_winding_c"] > 15.0
