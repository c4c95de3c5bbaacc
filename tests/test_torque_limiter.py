"""Thermal torque limiter: the 2-DOF law of thesis §3.4 (keizoku.control.torque_limiter).

Reference values: ``thesis/ch3.md`` §5 and §8.3 item 4 (a step in τ_d reaches 63 % at t = τ_c;
HRP-4R elbow τ(τ_c) = 6.34 for a step of 10 in a 1 ms simulation).
"""

from __future__ import annotations

import numpy as np
import pytest

from keizoku.control.torque_limiter import (JointModel, LimiterParams, TorqueLimiter, hysteresis,
                                            law_matrices, limiter_params_from_servo, step_response)

ELBOW = LimiterParams(2.48, 23.7, 1.12, 0.5, 0.0)  # HRP-4R L_ELBOW_P regression (Sec. 3.4.5)
STARO_KNEE = LimiterParams.from_alpha_beta(5.2, 3.0, 5.0, 10.0, 130.0)  # Table 3.3
HIP_SITTING = LimiterParams(400.0, 0.0, 0.0, 0.04, 0.0)  # degenerate form, Sec. 3.5.1
CASES = [("hrp4r_elbow", ELBOW, 1e-3), ("staro_knee", STARO_KNEE, 5e-3), ("degenerate", HIP_SITTING, 1e-3)]


def run_class(params: LimiterParams, bias: float, tau_max: float, t_end: float, dt: float,
              **kw) -> tuple[np.ndarray, np.ndarray, TorqueLimiter]:
    """The limiter on the nominal joint model (Eq. 3.21) holding a load ``bias`` above τ_max."""
    lim = TorqueLimiter(params, max_offset_rad=np.inf, **kw)
    plant = JointModel(params.k_e, params.k_d, params.k_i, tau_bias=bias)
    tau = plant.tau
    taus = []
    for _ in range(int(round(t_end / dt)) + 1):
        taus.append(tau.copy())
        q = lim.update(np.zeros(params.n), tau, np.full(params.n, tau_max), dt)
        tau = plant.step(q, dt)
    return np.arange(len(taus)) * dt, np.array(taus), lim


def test_alpha_beta_conversions():
    assert STARO_KNEE.k_d[0] == pytest.approx(52.0)
    assert STARO_KNEE.k_e[0] == pytest.approx(-90.2)
    assert ELBOW.alpha[0] == pytest.approx(10.58, abs=0.01)
    assert ELBOW.beta[0] == pytest.approx(10.68, abs=0.01)
    assert np.isnan(HIP_SITTING.alpha[0]) and HIP_SITTING.stiffness_only[0]
    with pytest.raises(ValueError):
        LimiterParams(0.0, 0.0, 0.0, 0.1, 0.0)
    with pytest.raises(ValueError):
        LimiterParams(1.0, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("name,params,dt", CASES, ids=[c[0] for c in CASES])
def test_first_order_step_response(name, params, dt):
    """Eq. 3.16: the closed loop of law and nominal model is 1/(1 + τ_c s)."""
    tc = params.tau_c[0]
    t, tau, _ = step_response(params, 10.0, 4.0 * tc, dt)
    k = int(round(tc / dt))
    assert tau[k, 0] / 10.0 == pytest.approx(0.632, abs=0.02)
    ideal = 10.0 * (1.0 - np.exp(-t / tc))
    assert np.max(np.abs(tau[:, 0] - ideal)) < 0.1  # the whole curve, not just one point
    if name == "hrp4r_elbow":
        assert tau[k, 0] == pytest.approx(6.34, abs=0.05)  # thesis/ch3.md §8.3 item 4


@pytest.mark.parametrize("name,params,dt", CASES, ids=[c[0] for c in CASES])
def test_limiter_engages_bumplessly(name, params, dt):
    """Through the class: a held load of 20 above τ_max = 10 goes to 10 as 1 - exp(-t/τ_c)."""
    tc = params.tau_c[0]
    t, tau, lim = run_class(params, 20.0, 10.0, 4.0 * tc, dt)
    k = int(round(tc / dt))
    assert tau[0, 0] == 20.0
    assert (20.0 - tau[k, 0]) / 10.0 == pytest.approx(0.632, abs=0.02)
    assert tau[-1, 0] == pytest.approx(10.0 + 10.0 * np.exp(-4.0), abs=0.1)
    assert np.all(tau[:, 0] >= 10.0 - 0.1)  # no dip below the target (the literal law dips to 63 %)
    assert lim.active[0] and lim.tau_d[0] == 10.0


def test_negative_torque_is_limited_in_magnitude():
    t, tau, lim = run_class(HIP_SITTING, -20.0, 10.0, 0.4, 1e-3)
    assert tau[-1, 0] == pytest.approx(-10.0, abs=0.01)
    assert lim.tau_d[0] == -10.0


def test_inactive_below_the_limit_leaves_q_ref_untouched():
    params = LimiterParams(np.full(3, 400.0), 0.0, 0.0, 0.04, 5.0)
    lim = TorqueLimiter(params)
    rng = np.random.default_rng(0)
    for k in range(500):
        q_ref = rng.uniform(-1.0, 1.0, 3)
        tau = np.array([50.0, -99.9, 0.0]) + rng.uniform(-0.05, 0.05, 3)
        out = lim.update(q_ref, tau, np.array([100.0, 100.0, 1.0]), 0.002)
        np.testing.assert_array_equal(out, q_ref)
        assert not lim.active.any()


def test_hysteresis_rule():
    active = np.array([False, False, True, True, True])
    abs_tau = np.array([99.0, 101.0, 95.0, 89.0, 90.0])
    out = hysteresis(active, abs_tau, np.full(5, 100.0), np.full(5, 10.0))
    assert out.tolist() == [False, True, True, False, True]


def test_hysteresis_in_closed_loop():
    """On above τ_max; stays on while τ_max - margin < |τ|; off once |τ| drops below that."""
    params = LimiterParams(400.0, 0.0, 0.0, 0.04, 10.0)
    lim = TorqueLimiter(params, release_at_zero=False)
    plant = JointModel(400.0, 0.0, 0.0, tau_bias=90.0)
    tau, dt = plant.tau, 1e-3

    def tick(bias: float, tau_max: float = 100.0) -> np.ndarray:
        nonlocal tau
        plant.tau_bias[:] = bias
        q = lim.update(np.zeros(1), tau, np.array([tau_max]), dt)
        tau = plant.step(q, dt)
        return tau

    for _ in range(100):
        tick(90.0)
    assert not lim.active[0] and lim.offset[0] == 0.0
    for _ in range(400):
        tick(130.0)
    assert lim.active[0] and tau[0] == pytest.approx(100.0, abs=0.5)
    for _ in range(400):  # τ_max rises by less than the margin: still on, follows τ_d
        tick(130.0, 108.0)
    assert lim.active[0] and tau[0] == pytest.approx(108.0, abs=0.5)
    tick(80.0, 108.0)  # the load drops at once: the next reading has |τ| < τ_max - margin
    assert lim.active[0] and tau[0] < 98.0
    tick(80.0, 108.0)
    assert not lim.active[0]
    assert abs(lim.offset[0]) > 0.0  # released with an offset, which then decays


def test_release_at_zero_never_adds_torque():
    """A stiffness joint whose load falls back under τ_max releases with zero offset."""
    kp = 2.0e4
    params = limiter_params_from_servo(kp, 200.0, 0.4, 0.1, margin=10.0)
    lim = TorqueLimiter(params)
    plant = JointModel(params.k_e, 0.0, 0.0, tau_bias=150.0)
    tau, dt = plant.tau, 2e-3
    history = []
    for k in range(3000):
        plant.tau_bias[:] = 150.0 - 60.0 * min(1.0, k / 2000.0)  # 150 → 90 N m over 4 s
        q = lim.update(np.zeros(1), tau, np.array([120.0]), dt)
        tau = plant.step(q, dt)
        history.append((tau[0], lim.active[0], lim.offset[0]))
    taus = np.array([h[0] for h in history])
    active = np.array([h[1] for h in history])
    offsets = np.array([h[2] for h in history])
    assert active[50] and not active[-1]
    assert np.all(taus[300:] <= 120.0 + 1.0)  # held at the limit, then followed the load down
    assert np.all(offsets <= 0.0)  # k_e < 0: lowering a positive torque needs a negative offset
    first_off = int(np.argmax(~active[50:])) + 50
    assert offsets[first_off] == 0.0
    assert taus[-1] == pytest.approx(90.0, abs=0.5)


def test_release_decays_offset_at_a_bounded_rate():
    params = LimiterParams(400.0, 0.0, 0.0, 0.04, 10.0)
    lim = TorqueLimiter(params, release_time_s=0.2, release_rate_rad_s=0.05)
    plant = JointModel(400.0, 0.0, 0.0, tau_bias=160.0)
    tau, dt = plant.tau, 1e-3
    for _ in range(300):
        q = lim.update(np.zeros(1), tau, np.array([100.0]), dt)
        tau = plant.step(q, dt)
    offset_on = lim.offset[0]
    assert lim.active[0] and offset_on == pytest.approx(60.0 / 400.0, rel=0.02)
    outs = []
    for _ in range(5000):  # the motor has cooled: τ_max far above the load
        outs.append(lim.update(np.zeros(1), tau, np.array([500.0]), dt)[0])
        tau = plant.step(np.array([outs[-1]]), dt)
    steps = np.abs(np.diff(np.r_[offset_on, outs]))
    assert not lim.active[0]
    assert steps.max() <= 0.05 * dt + 1e-12  # bounded rate: no jump in the reference
    assert abs(outs[-1]) < 1e-6 and tau[0] == pytest.approx(160.0, abs=0.01)


def test_offset_and_range_clamps_with_anti_windup():
    params = LimiterParams(np.full(2, 400.0), 0.0, 0.0, 0.04, 10.0)
    lim = TorqueLimiter(params, q_min=np.full(2, -0.5), q_max=np.full(2, 0.5), max_offset_rad=0.05)
    q_ref = np.array([0.48, 0.0])  # joint 0 near its upper limit, joint 1 mid-range
    for _ in range(2000):  # the torque never comes down (as if the model were wrong): clamps bind
        out = lim.update(q_ref, np.array([200.0, 200.0]), np.array([100.0, 100.0]), 1e-3)
        assert np.all(np.abs(out) <= 0.5) and np.all(np.abs(out - q_ref) <= 0.05 + 1e-12)
    # k_e > 0: τ = -k_e·q, so lowering a positive torque takes a positive offset.
    np.testing.assert_allclose(lim.offset, [0.02, 0.05])  # the range, then max_offset_rad
    # With the torque back at the target a wound-up integral (-200 N m s by now) would keep the
    # offset pinned; the frozen filter leaves both clamps on the next tick.
    out = lim.update(q_ref, np.array([100.0, 100.0]), np.array([100.0, 100.0]), 1e-3)
    assert out[0] < 0.5 and out[1] < 0.05


def test_vectorised_joints_match_single_joint_runs():
    params = LimiterParams(np.array([2.48, -90.2, 400.0]), np.array([23.7, 52.0, 0.0]),
                           np.array([1.12, 5.0, 0.0]), np.array([0.5, 10.0, 0.04]), 0.0)
    t, tau, _ = run_class(params, 20.0, 10.0, 1.0, 1e-3)
    for j in range(3):
        single = LimiterParams(params.k_e[j], params.k_d[j], params.k_i[j], params.tau_c[j], 0.0)
        _, tau1, _ = run_class(single, 20.0, 10.0, 1.0, 1e-3)
        np.testing.assert_allclose(tau[:, j], tau1[:, 0], rtol=0, atol=1e-9)


def test_discretisation_is_exact_for_the_stiff_filter():
    """Huge k_e/k_i (a stiff servo with a little inertia) stays stable with the ZOH matrices."""
    params = LimiterParams(-3.0e4, 0.0, 0.5, 0.1, 0.0)
    Ad, Bd, C, D = law_matrices(params, 0.002)
    assert np.all(np.isfinite(Ad)) and np.all(np.isfinite(Bd))
    assert np.max(np.abs(np.linalg.eigvals(Ad[0]))) <= 1.0 + 1e-9


# -- our robot: stiff servos ---------------------------------------------------------------------


def test_params_from_servo():
    p = limiter_params_from_servo(3.0e4, 300.0, 0.5, 0.1)
    assert p.k_e[0] == -3.0e4 and p.k_d[0] == 0.0 and p.k_i[0] == 0.0 and p.stiffness_only[0]
    p = limiter_params_from_servo(np.array([3.0e4, 1.0e4]), 300.0, 0.5, 0.1, env_stiffness=3.0e4)
    np.testing.assert_allclose(p.k_e, [-1.5e4, -7.5e3])
    with pytest.raises(ValueError, match="tau_c"):  # servo and load ring at ≈ 3 ms: too close
        limiter_params_from_servo(3.0e4, 300.0, 0.5, 0.01, env_stiffness=3.0e4)
    with pytest.raises(ValueError, match="kp"):
        limiter_params_from_servo(0.0, 300.0, 0.5, 0.1)


def simulate_servo_contact(kp: float, kv: float, J: float, k_env: float, q_ref: float,
                           tau_max_of_t, t_end: float, tau_c: float = 0.1,
                           noise_nm: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 1-DOF position servo pressing on a spring from rest: 10 kHz physics, 500 Hz limiter."""
    params = limiter_params_from_servo(kp, kv, J, tau_c, env_stiffness=k_env, margin=10.0)
    lim = TorqueLimiter(params)
    h, ctrl_dt = 1e-4, 2e-3
    q, qd = kp * q_ref / (kp + k_env), 0.0  # static equilibrium: the servo already presses
    q_cmd = q_ref
    rng = np.random.default_rng(0)
    ts, taus, acts = [], [], []
    for k in range(int(round(t_end / h))):
        tau_act = kp * (q_cmd - q) - kv * qd
        if k % 20 == 0:
            t = k * h
            meas = tau_act + rng.normal(0.0, noise_nm) if noise_nm else tau_act
            q_cmd = lim.update(np.array([q_ref]), np.array([meas]), np.array([tau_max_of_t(t)]), ctrl_dt)[0]
            ts.append(t)
            taus.append(tau_act)
            acts.append(lim.active[0])
        qdd = (tau_act - k_env * q) / J
        qd += qdd * h  # semi-implicit Euler: stable for this stiff oscillator at 0.1 ms
        q += qd * h
    return np.array(ts), np.array(taus), np.array(acts)


def test_stiff_servo_in_contact_is_limited_and_released():
    kp, kv, J, k_env = 3.0e4, 300.0, 0.5, 1.0e5
    k_s = kp * k_env / (kp + k_env)
    q_ref = 230.0 / k_s  # the servo alone would press with 230 N m

    def tau_max(t: float) -> float:
        return 150.0 if t < 1.0 else 400.0  # the motor "cools" at t = 1 s

    t, tau, act = simulate_servo_contact(kp, kv, J, k_env, q_ref, tau_max, 4.0, noise_nm=0.5)
    i_on = int(np.argmax(act))
    t_on = t[i_on]
    assert tau[i_on] == pytest.approx(230.0, abs=0.1)
    k_tc = int(np.argmin(np.abs(t - (t_on + 0.1))))
    frac = (tau[i_on] - tau[k_tc]) / (tau[i_on] - 150.0)
    assert frac == pytest.approx(0.632, abs=0.05)  # first order at τ_c despite the servo dynamics
    on = (t > t_on + 0.5) & (t < 1.0)
    assert np.all(np.abs(tau[on] - 150.0) < 2.0)
    assert not act[-1] and tau[-1] == pytest.approx(230.0, abs=1.0)  # released, tracking again
    after = t > 1.0
    assert np.max(np.abs(np.diff(tau[after]))) < 15.0  # the offset unwinds: no torque step


def test_range_bounds_do_not_slow_the_law_inside_the_range():
    """Joint-range bounds must change nothing while the reference stays inside them.

    Regression: the anti-windup used to test ``(q_ref + dq) - q_ref == dq``, which rounding makes
    false on most ticks for a non-zero q_ref, so the integral froze and a bounded joint tracked
    τ_max seconds late (10-15 N m over it on a squeezing shoulder in the simulator).
    """
    params = limiter_params_from_servo(6000.0, 60.0, 0.2, 0.1)
    q_ref = np.array([-0.7345678])
    runs = []
    for bounds in ({}, {"q_min": np.array([-3.0]), "q_max": np.array([3.0])}):
        lim = TorqueLimiter(params, **bounds)
        dq, taus = 0.0, []
        for k in range(2000):
            tau = np.array([182.0 + 0.6 * 6000.0 * dq])  # a load 60 % as stiff as the servo
            tau_max = np.array([max(111.0, 160.0 - 15.0 * k * 2e-3)])
            dq = float(lim.update(q_ref, tau, tau_max, 2e-3)[0] - q_ref[0])
            taus.append(float(tau[0]))
        runs.append(np.array(taus))
    np.testing.assert_allclose(runs[1], runs[0], atol=1e-6)
    assert abs(runs[1][-1] - 111.0) < 0.5
