"""Thermal estimator, torque limit and identification (thesis ch. 3; keizoku.world_model.thermal).

Reference values are those of ``thesis/ch3.md`` §8.3 (T_a = 25 °C where the thesis gives none).
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from keizoku.robot.description import JOINT_NAMES
from keizoku.world_model import thermal as th

HRP4R_KH, HRP4R_KC = 2.5e-4, 1.9e-3  # Table 3.1, HRP-4R left elbow pitch
STARO_WATER = (1.05e-5, 5.6e-3)  # Table 3.2
STARO_NORMAL = (1.6e-5, 5.5e-3)


def simulate_lumped(k_h: float, k_c: float, tau: float, T0: float, T_a: float, duration: float,
                    dt: float = 1.0, alpha: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Samples (t, T) of the lumped model under a constant torque, one per dt from t = 0."""
    n = int(round(duration / dt))
    t = np.arange(n) * dt
    T = np.empty(n)
    x = np.array([T0])
    for k in range(n):
        T[k] = x[0]
        x = th.thermal_step(x, np.array([tau]), k_h, k_c, T_a, dt, alpha)
    return t, T


# -- the model ------------------------------------------------------------------------------------


def test_exact_step_matches_closed_form_and_is_step_size_robust():
    T_a, tau = 25.0, 13.5
    T_ss = T_a + HRP4R_KH * tau**2 / HRP4R_KC
    exact = T_ss + (T_a - T_ss) * np.exp(-HRP4R_KC * 600.0)
    one = th.thermal_step(np.array([T_a]), np.array([tau]), HRP4R_KH, HRP4R_KC, T_a, 600.0)
    many = np.array([T_a])
    for _ in range(6000):
        many = th.thermal_step(many, np.array([tau]), HRP4R_KH, HRP4R_KC, T_a, 0.1)
    assert one[0] == pytest.approx(exact, abs=1e-9)
    assert many[0] == pytest.approx(exact, abs=1e-9)
    # Euler (the thesis's update) converges to the same for small steps.
    T = T_a
    for _ in range(60000):
        T += (HRP4R_KH * tau**2 - HRP4R_KC * (T - T_a)) * 0.01
    assert T == pytest.approx(exact, abs=1e-3)


def test_thermal_step_is_vectorised_and_sign_blind():
    T = np.array([25.0, 40.0, 60.0])
    tau = np.array([10.0, -10.0, 0.0])
    out = th.thermal_step(T, tau, np.array([1e-4, 1e-4, 1e-4]), np.array([2e-3, 2e-3, 2e-3]), 25.0, 5.0)
    assert out.shape == (3,)
    ref = th.thermal_step(np.array([40.0]), np.array([10.0]), 1e-4, 2e-3, 25.0, 5.0)
    assert out[1] == pytest.approx(ref[0])
    assert out[2] < 60.0  # no load: cools


def test_temperature_monotonic_under_constant_torque():
    p = th.load_thermal_params()
    est = th.ThermalEstimator(p)
    tau = 0.8 * p.continuous_torque() * np.where(np.arange(len(JOINT_NAMES)) % 2, 1.0, -1.0)
    prev = est.T
    for _ in range(3000):
        T = est.update(tau, 0.5)
        assert np.all(T >= prev)
        prev = T
    assert np.all(T > p.T_a + 10.0)
    for _ in range(1000):  # then cooling at zero torque: monotonic down, never below ambient
        T = est.update(np.zeros_like(tau), 0.5)
        assert np.all(T <= prev) and np.all(T >= p.T_a)
        prev = T


# -- Eq. 3.14 --------------------------------------------------------------------------------------


def test_staro_torque_limits():
    kh, kc = STARO_WATER
    assert th.torque_limit(100.0, 100.0, 25.0, kh, kc, 120.0) == pytest.approx(200.0, abs=1.0)
    assert th.torque_limit(25.0, 100.0, 25.0, kh, kc, 120.0) == pytest.approx(244.0, abs=1.0)
    assert th.torque_limit(100.0, 100.0, 25.0, *STARO_NORMAL, 120.0) == pytest.approx(160.6, abs=0.2)
    assert th.torque_limit(100.0, 100.0, 30.0, kh, kc, 120.0) == pytest.approx(193.2, abs=0.5)
    # HRP-4R hip of the 30-minute sitting test (T_max = 40 °C).
    assert th.torque_limit(25.0, 40.0, 25.0, 7e-5, 1.5e-3, 120.0) == pytest.approx(42.3, abs=0.1)
    assert th.torque_limit(40.0, 40.0, 25.0, 7e-5, 1.5e-3, 120.0) == pytest.approx(17.9, abs=0.1)


def test_torque_limit_bracket_clamped():
    kh, kc = STARO_WATER
    T = np.array([100.0, 105.0, 120.0, 500.0])
    lim = th.torque_limit(T, 100.0, 25.0, kh, kc, 120.0)
    assert np.all(np.isfinite(lim)) and np.all(lim >= 0.0)
    assert np.all(np.diff(lim) <= 0)  # hotter never allows more
    # (T - T_max)/H > k_c (T - T_a) happens for a slow-cooling joint: there the limit is exactly 0.
    assert th.torque_limit(200.0, 100.0, 25.0, kh, 1e-4, 120.0) == 0.0


def test_continuous_torque_is_the_limit_at_t_max():
    kh, kc = STARO_WATER
    assert th.continuous_torque(kh, kc, 100.0, 25.0) == pytest.approx(
        th.torque_limit(100.0, 100.0, 25.0, kh, kc, 120.0))
    assert th.steady_rise(kh, kc, th.continuous_torque(kh, kc, 100.0, 25.0)) == pytest.approx(75.0)


# -- identification (Eqs. 3.5-3.10) ----------------------------------------------------------------


@pytest.mark.parametrize("noise_c", [0.05, 0.2])
def test_identification_round_trip_thesis_numbers(noise_c):
    T_a, tau = 25.0, 13.5
    rng = np.random.default_rng(7)
    th_t, th_T = simulate_lumped(HRP4R_KH, HRP4R_KC, tau, T_a, T_a, 4000.0)  # 7.6 time constants
    tc_t, tc_T = simulate_lumped(HRP4R_KH, HRP4R_KC, 0.0, th_T[-1], T_a, 4000.0)
    th_T = th_T + rng.normal(0.0, noise_c, th_T.size)  # thermocouple noise
    tc_T = tc_T + rng.normal(0.0, noise_c, tc_T.size)
    k_h, k_c = th.identify(th_t + 123.0, th_T, tc_t + 9000.0, tc_T, T_a, tau)  # any time origin
    assert k_h == pytest.approx(HRP4R_KH, rel=0.05)
    assert k_c == pytest.approx(HRP4R_KC, rel=0.05)
    assert 1.0 / k_c == pytest.approx(526.0, rel=0.05)
    assert th.steady_rise(k_h, k_c, tau) == pytest.approx(24.0, abs=0.5)
    assert th.steady_rise(HRP4R_KH, HRP4R_KC, tau) == pytest.approx(23.98, abs=0.01)
    # The individual fits of Eqs. 3.8 and 3.9.
    assert th.fit_cooling(tc_t, tc_T, T_a) == pytest.approx(k_c)
    assert th.fit_heating(th_t, th_T, T_a, HRP4R_KC) == pytest.approx(23.98, abs=0.3)


def test_identification_2d_and_copper_correction():
    T_a = 25.0
    cases = [(2.5e-4, 1.9e-3, 13.5, 0.0), (1.05e-5, 5.6e-3, 180.0, 0.0039)]
    cols_h, cols_c = [], []
    for k_h, k_c, tau, alpha in cases:
        t_h, T_h = simulate_lumped(k_h, k_c, tau, T_a, T_a, 2500.0, 1.0, alpha)
        t_c, T_c = simulate_lumped(k_h, k_c, 0.0, T_h[-1], T_a, 2500.0, 1.0, alpha)
        cols_h.append(T_h)
        cols_c.append(T_c)
    k_h, k_c = th.identify(t_h, np.stack(cols_h, 1), t_c, np.stack(cols_c, 1), T_a,
                           np.array([13.5, 180.0]), np.array([0.0, 0.0039]))
    assert k_h == pytest.approx([2.5e-4, 1.05e-5], rel=1e-3)
    assert k_c == pytest.approx([1.9e-3, 5.6e-3], rel=1e-3)


def test_identification_rejects_bad_runs():
    t = np.arange(100.0)
    with pytest.raises(ValueError):
        th.fit_cooling(t, np.full(100, 20.0), 25.0)  # below ambient
    with pytest.raises(ValueError):
        th.identify(t, np.full(100, 30.0), t, 25.0 + 5.0 * np.exp(-t / 300), 25.0, 0.0)
    T = 25.0 + 10.0 * np.exp(-t / 300.0)
    T[::7] = np.nan  # dropouts are skipped, not fatal
    assert th.fit_cooling(t, T, 25.0) == pytest.approx(1.0 / 300.0, rel=1e-6)


# -- copper correction ---------------------------------------------------------------------------


def test_copper_correction_exact_and_limit():
    k_h, k_c, alpha, tau, T_a = 1.05e-5, 5.6e-3, 0.0039, 200.0, 25.0
    one = th.thermal_step(np.array([40.0]), np.array([tau]), k_h, k_c, T_a, 300.0, alpha)
    T = 40.0
    for _ in range(300000):  # fine Euler of dT/dt = k_h tau^2 (1 + alpha (T - T_a)) - k_c (T - T_a)
        T += (k_h * tau**2 * (1 + alpha * (T - T_a)) - k_c * (T - T_a)) * 1e-3
    assert one[0] == pytest.approx(T, abs=2e-3)
    hot = th.torque_limit(100.0, 100.0, T_a, k_h, k_c, 120.0, alpha)
    assert hot == pytest.approx(200.0 / np.sqrt(1 + alpha * 75.0), rel=1e-9)
    assert th.torque_limit(T_a, 100.0, T_a, k_h, k_c, 120.0, alpha) == pytest.approx(
        th.torque_limit(T_a, 100.0, T_a, k_h, k_c, 120.0))
    c = th.continuous_torque(k_h, k_c, 100.0, T_a, alpha)
    assert th.steady_rise(k_h, k_c, c, alpha) == pytest.approx(75.0)


# -- parameters and their file -------------------------------------------------------------------


def test_default_params_cover_the_robot():
    p = th.load_thermal_params()
    assert p.joint_names == JOINT_NAMES and len(p.k_h) == 33
    knee = p.index("left_knee")
    assert (p.k_h[knee], p.k_c[knee]) == STARO_WATER
    assert p.k_h[p.index("right_hip_roll")] == STARO_NORMAL[0]
    assert np.all(p.T_max == 100.0) and np.all(p.T_a == 25.0) and np.all(p.horizon == 120.0)
    assert np.all(p.alpha == 0.0)  # defaults are the thesis's model
    # Arm motors (small class) heat faster per A² than leg motors: k_h·k_tau² is larger.
    from keizoku.robot.description import DRIVES
    r_c = {c: p.k_h[p.joint_classes.index(c)] * (DRIVES[c].joint_ratio * DRIVES[c].kt_nm_per_a) ** 2
           for c in ("small", "knee", "hip_roll")}
    assert r_c["small"] > 1.2 * r_c["knee"] and r_c["small"] > 1.2 * r_c["hip_roll"]
    sub = th.load_thermal_params(joint_names=["left_knee", "neck_yaw"])
    assert sub.k_h.tolist() == [p.k_h[knee], p.k_h[p.index("neck_yaw")]]
    with pytest.raises(ValueError, match="unknown joint"):
        th.load_thermal_params(joint_names=["left_tail"])


def test_write_identified_updates_one_class_atomically(tmp_path):
    path = tmp_path / "thermal_params.yaml"
    path.write_text(th.PARAMS_PATH.read_text())
    before = th.read_thermal_file(path)
    th.write_identified(path, "knee", 1.2e-5, 6.1e-3, source="test run")
    after = th.read_thermal_file(path)
    assert after["classes"]["knee"]["k_h"] == 1.2e-5 and after["classes"]["knee"]["k_c"] == 6.1e-3
    assert after["classes"]["knee"]["source"] == "test run"
    for cls in before["classes"]:
        if cls != "knee":
            assert after["classes"][cls] == before["classes"][cls]
    assert after["defaults"] == before["defaults"]
    assert sorted(os.listdir(tmp_path)) == ["thermal_params.yaml"]  # no temp file left behind
    p = th.load_thermal_params(path)
    assert p.k_h[p.index("right_knee")] == 1.2e-5 and p.k_h[p.index("right_hip_pitch")] == 1.05e-5
    with pytest.raises(ValueError):
        th.write_identified(path, "tail", 1e-5, 1e-3)
    with pytest.raises(ValueError):
        th.write_identified(path, "knee", -1e-5, 1e-3)
    assert th.read_thermal_file(path) == after  # a refused write changes nothing


def test_params_save_round_trip(tmp_path):
    p = th.load_thermal_params()
    p.k_h[p.index("left_elbow")] = 3e-5  # one joint differs from its class: a per-joint override
    p.save(tmp_path / "p.yaml")
    q = th.load_thermal_params(tmp_path / "p.yaml")
    for key in ("k_h", "k_c", "T_max", "T_a", "horizon", "alpha"):
        np.testing.assert_array_equal(getattr(q, key), getattr(p, key))
    assert "left_elbow" in th.read_thermal_file(tmp_path / "p.yaml")["joints"]


def test_bad_parameter_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("classes: [1, 2]\n")
    with pytest.raises(ValueError):
        th.load_thermal_params(bad)
    bad.write_text("classes:\n  knee: {k_h: 1.0e-5, k_c: 5.0e-3}\n")
    with pytest.raises(ValueError, match="no thermal parameters"):
        th.load_thermal_params(bad)
    bad.write_text("classes: {knee: {k_h: 1.0e-5, k_c: 5.0e-3}}\n")
    assert th.load_thermal_params(bad, ["left_knee"]).k_h[0] == 1.0e-5
    bad.write_text("classes: {knee: {k_h: -1.0, k_c: 5.0e-3}}\n")
    with pytest.raises(ValueError, match="positive"):
        th.load_thermal_params(bad, ["left_knee"])


# -- the estimator ----------------------------------------------------------------------------------


def test_estimator_state_round_trip():
    p = th.load_thermal_params()
    rng = np.random.default_rng(3)
    a = th.ThermalEstimator(p)
    for _ in range(500):
        a.update(rng.normal(0.0, 80.0, 33), 0.002)
    state = json.loads(json.dumps(a.state_dict()))  # survives a text checkpoint
    b = th.ThermalEstimator(p)
    b.load_state_dict(state)
    np.testing.assert_array_equal(a.T, b.T)
    assert b.time_s == a.time_s
    tau = rng.normal(0.0, 80.0, 33)
    np.testing.assert_array_equal(a.update(tau, 0.002), b.update(tau, 0.002))
    np.testing.assert_array_equal(a.torque_limits(), b.torque_limits())
    # A subset estimator in another order restores by name.
    names = ["neck_pitch", "left_knee"]
    c = th.ThermalEstimator(th.load_thermal_params(joint_names=names))
    c.load_state_dict(state)
    np.testing.assert_array_equal(c.T, np.array(state["T_c"])[[p.index(n) for n in names]])
    # Bad states are refused and leave the estimator as it was.
    before = b.T
    broken = dict(state, T_c=[float("nan")] * 33)
    with pytest.raises(ValueError):
        b.load_state_dict(broken)
    with pytest.raises(ValueError):
        b.load_state_dict(dict(state, joint_names=state["joint_names"][:-1], T_c=state["T_c"][:-1],
                               last_tau_nm=state["last_tau_nm"][:-1]))
    with pytest.raises(ValueError):
        b.load_state_dict(dict(state, version=99))
    np.testing.assert_array_equal(b.T, before)


def test_estimator_holds_last_torque_over_a_dropout():
    p = th.load_thermal_params(joint_names=["left_knee", "right_knee"])
    a, b = th.ThermalEstimator(p), th.ThermalEstimator(p)
    a.update(np.array([150.0, 150.0]), 0.1)
    b.update(np.array([150.0, 150.0]), 0.1)
    a.update(np.array([np.nan, 150.0]), 0.1)
    b.update(np.array([150.0, 150.0]), 0.1)
    np.testing.assert_array_equal(a.T, b.T)
    assert np.all(np.isfinite(a.torque_limits()))


def test_estimator_limits_fall_as_it_heats():
    p = th.load_thermal_params()
    est = th.ThermalEstimator(p)
    lim0 = est.torque_limits()
    np.testing.assert_allclose(lim0, th.torque_limit(p.T_a, p.T_max, p.T_a, p.k_h, p.k_c, p.horizon))
    for _ in range(200):
        est.update(1.2 * p.continuous_torque(), 1.0)
    assert np.all(est.torque_limits() < lim0)


def test_high_load_profile_is_deterministic_and_high():
    p = th.load_thermal_params()
    ref = p.continuous_torque()
    t, tau = th.high_load_profile(ref, 1800.0, 0.1, seed=4)
    t2, tau2 = th.high_load_profile(ref, 1800.0, 0.1, seed=4)
    np.testing.assert_array_equal(tau, tau2)
    assert t.shape == (18000,) and tau.shape == (18000, 33) and t[-1] == pytest.approx(1799.9)
    rms = np.sqrt(np.mean(tau**2, axis=0)) / ref
    assert np.all(rms > 0.35) and np.all(np.abs(tau).max(axis=0) < 1.6 * ref)
    # Driving the estimator with it takes every joint well above ambient but the load varies.
    est = th.ThermalEstimator(p)
    peak = np.zeros(33)
    for k in range(0, t.size, 10):
        peak = np.maximum(peak, est.update(tau[k], 1.0))
    assert np.all(peak > 60.0) and peak.max() > 85.0


# -- the corrected heat input (copper at the winding, winding lag) ----------------------------------

CORR = {"k_h": 2.8e-5, "k_c": 6.5e-3, "alpha": 0.0039, "winding_ratio": 0.25, "lag_s": 3.2}  # ankle-like


def test_identify_corrected_recovers_the_thesis_pair():
    """The extended fit on the thesis's own (lumped) motor finds no corrections and Table 3.1."""
    T_a, tau = 25.0, 13.5
    rng = np.random.default_rng(5)
    h_t, h_T = simulate_lumped(HRP4R_KH, HRP4R_KC, tau, T_a, T_a, 4000.0)
    c_t, c_T = simulate_lumped(HRP4R_KH, HRP4R_KC, 0.0, h_T[-1], T_a, 4000.0)
    fit = th.identify_corrected([(h_t, h_T + rng.normal(0, 0.05, h_T.size), tau)],
                                c_t, c_T + rng.normal(0, 0.05, c_T.size), T_a)
    assert fit["k_h"] == pytest.approx(HRP4R_KH, rel=0.05)
    assert fit["k_c"] == pytest.approx(HRP4R_KC, rel=0.05)
    assert fit["time_constant_s"] == pytest.approx(526.0, rel=0.05)
    assert fit["heating"][0]["steady_rise_c"] == pytest.approx(24.0, abs=0.5)
    assert fit["alpha_per_k"] < 3e-4 and fit["winding_ratio"] == 0.0 and fit["winding_lag_s"] == 0.0


def _corrected_runs(loads, p=CORR, T_a=25.0, dt=1.0, dur=2400.0):
    """Heating runs from ambient at each load, then cooling after the first, with corrected_step."""
    n = int(dur / dt)
    runs, cool = [], None
    for k, tau in enumerate(loads):
        T, q = np.array([T_a]), np.zeros(1)
        rec = np.empty(n)
        for i in range(n):
            rec[i] = T[0]
            T, q = th.corrected_step(T, q, np.array([tau]), p["k_h"], p["k_c"], T_a, dt, p["alpha"],
                                     p["winding_ratio"], p["lag_s"])
        runs.append((np.arange(n) * dt, rec, tau))
        if k == 0:
            cool = np.empty(n)
            for i in range(n):
                cool[i] = T[0]
                T, q = th.corrected_step(T, q, np.zeros(1), p["k_h"], p["k_c"], T_a, dt, p["alpha"],
                                         p["winding_ratio"], p["lag_s"])
    return runs, np.arange(n) * dt, cool


def test_identify_corrected_round_trip():
    runs, c_t, c_T = _corrected_runs([105.0, 52.0])
    fit = th.identify_corrected(runs, c_t, c_T, 25.0)
    assert fit["k_h"] == pytest.approx(CORR["k_h"], rel=0.01)
    assert fit["k_c"] == pytest.approx(CORR["k_c"], rel=0.01)
    assert fit["alpha_per_k"] == pytest.approx(CORR["alpha"], rel=0.03)
    assert fit["winding_ratio"] == pytest.approx(CORR["winding_ratio"], rel=0.1)
    assert fit["winding_lag_s"] == pytest.approx(CORR["lag_s"], rel=0.1)
    rise = th.steady_rise(CORR["k_h"], CORR["k_c"], 105.0, CORR["alpha"], CORR["winding_ratio"])
    assert fit["heating"][0]["steady_rise_c"] == pytest.approx(float(rise), rel=0.01)
    # One heating load cannot separate rho from k_h: rho = 0, the copper at the node.
    one = th.identify_corrected(runs[:1], c_t, c_T, 25.0)
    assert one["winding_ratio"] == 0.0
    with pytest.raises(ValueError):
        th.identify_corrected([], c_t, c_T, 25.0)
    with pytest.raises(ValueError, match="ambient"):  # a heating run that starts warm
        th.identify_corrected([(runs[0][0], runs[0][1] + 20.0, 105.0)], c_t, c_T, 25.0)


def test_corrected_step_is_step_size_robust_and_matches_the_estimator():
    p = th.ThermalParams(("left_ankle_pitch",), ("ankle_pitch",), CORR["k_h"], CORR["k_c"], 100.0, 25.0,
                         120.0, CORR["alpha"], winding_ratio=CORR["winding_ratio"],
                         winding_lag_s=CORR["lag_s"])
    assert p.corrected
    _, tau = th.high_load_profile(p.continuous_torque(), 400.0, 0.05, seed=2)
    ends = {}
    for stride in (1, 10, 40):  # 0.05 s, 0.5 s and 2 s steps on the same heat (RMS torque)
        est = th.ThermalEstimator(p)
        T, q = np.array([25.0]), np.zeros(1)
        taus = np.sqrt(np.mean(tau.reshape(-1, stride, 1) ** 2, axis=1))
        for k, tk in enumerate(taus):
            est.update(tk, 0.05 * stride)
            if stride == 10:
                T, q = th.corrected_step(T, q, tk, p.k_h, p.k_c, 25.0, 0.05 * stride, p.alpha,
                                         p.winding_ratio, p.winding_lag_s)
        if stride == 10:
            np.testing.assert_allclose(est.T, T, atol=1e-9)  # the estimator is corrected_step
        ends[stride] = float(est.T[0])
    assert ends[10] == pytest.approx(ends[1], abs=0.005) and ends[40] == pytest.approx(ends[1], abs=0.02)
    assert ends[1] > 30.0


def test_corrected_limit_and_steady_state():
    k_h, k_c, a, r = CORR["k_h"], CORR["k_c"], CORR["alpha"], CORR["winding_ratio"]
    T = np.array([25.0, 60.0, 99.0, 100.0, 130.0])
    lim = th.torque_limit(T, 100.0, 25.0, k_h, k_c, 120.0, a, r)
    bracket = np.maximum((100.0 - T) / 120.0 + k_c * (T - 25.0), 0.0)
    qa, qb = th.heat_input_terms(lim, k_h, k_c, a, r)
    np.testing.assert_allclose(qa + qb * (T - 25.0), bracket, rtol=1e-9)  # tau_max's heat = Eq. 3.13's
    assert np.all(lim < th.torque_limit(T, 100.0, 25.0, k_h, k_c, 120.0, a))  # winding hotter: less
    c = th.continuous_torque(k_h, k_c, 100.0, 25.0, a, r)
    assert th.steady_rise(k_h, k_c, c, a, r) == pytest.approx(75.0)
    assert lim[3] == pytest.approx(c)
    # Held at that torque the corrected model settles at T_max, its winding rho x 75 °C above.
    p = th.ThermalParams(("left_ankle_pitch",), ("ankle_pitch",), k_h, k_c, 100.0, 25.0, 120.0, a,
                         winding_ratio=r, winding_lag_s=CORR["lag_s"])
    est = th.ThermalEstimator(p)
    for _ in range(400):
        est.update(np.array([float(c)]), 10.0)
    assert est.T[0] == pytest.approx(100.0, abs=1e-3)
    assert est.winding_temperature[0] == pytest.approx(100.0 + r * 75.0, abs=1e-2)
    np.testing.assert_allclose(est.torque_limits(), [c], rtol=1e-6)


def test_corrected_state_round_trip_and_file(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(th.PARAMS_PATH.read_text())
    th.write_identified(path, "knee", 8.7e-6, 7.2e-3, alpha=0.0039, winding_ratio=0.28, winding_lag_s=3.2)
    p = th.load_thermal_params(path)
    knee = p.index("left_knee")
    assert (p.alpha[knee], p.winding_ratio[knee], p.winding_lag_s[knee]) == (0.0039, 0.28, 3.2)
    assert p.winding_lag_s[p.index("left_elbow")] == 0.0  # other classes keep the thesis model
    a = th.ThermalEstimator(p)
    rng = np.random.default_rng(1)
    for _ in range(300):
        a.update(rng.normal(0.0, 120.0, 33), 0.01)
    b = th.ThermalEstimator(p)
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))
    tau = rng.normal(0.0, 120.0, 33)
    np.testing.assert_array_equal(a.update(tau, 0.01), b.update(tau, 0.01))
    np.testing.assert_array_equal(a.winding_temperature, b.winding_temperature)
    with pytest.raises(ValueError):  # the returned estimate is a snapshot, not the state
        a.update(tau, 0.01)[0] = 0.0
    with pytest.raises(ValueError, match=">= 0"):
        th.write_identified(path, "knee", 8.7e-6, 7.2e-3, winding_lag_s=-1.0)


def test_model_steps_every_20_ms_on_the_ticks_rms_torque():
    """At 2 ms ticks the model steps every 10th tick on the interval's RMS torque: same heat."""
    p = th.ThermalParams(("left_ankle_pitch", "left_knee"), ("ankle_pitch", "knee"), [CORR["k_h"], 8.7e-6],
                         [CORR["k_c"], 7.2e-3], 100.0, 25.0, 120.0, CORR["alpha"],
                         winding_ratio=[CORR["winding_ratio"], 0.28], winding_lag_s=[CORR["lag_s"], 3.2])
    t, tau = th.high_load_profile(1.1 * p.continuous_torque(), 40.0, 0.002, seed=6)
    every = th.ThermalEstimator(p, model_step_s=0.0)
    est = th.ThermalEstimator(p)
    assert est.model_step_s == th.DEFAULT_MODEL_STEP_S == 0.02
    worst = 0.0
    for k in range(t.size):
        every.update(tau[k], 0.002)
        T = est.update(tau[k], 0.002)
        if k % 10 == 9:  # just after a model step
            worst = max(worst, float(np.abs(T - every.T).max()))
    assert worst < 1e-3 and every.T.max() > 30.0
    lim = est.torque_limits()
    assert est.torque_limits() is lim and not lim.flags.writeable  # once per model step
    est.update(tau[-1], 0.002)  # pending: the estimate and limits are the last step's
    assert est.torque_limits() is lim and est.time_s == pytest.approx(t.size * 0.002 + 0.002)
    before = est._T
    np.testing.assert_array_less(0.0, est.T - before + 1e-12)  # .T integrates the pending tick
    assert est.torque_limits() is not lim
    with pytest.raises(ValueError):
        th.ThermalEstimator(p, model_step_s=-1.0)
