"""Localization without a simulator: motion models, Gaussian fusion, the particle filter (ch4.md's
unit-test list: fusion, propagation vs Monte Carlo, resampling counts, covariance with uniform
weights, car Jacobians, skate v(tau) = v_d/e, mode switches without a reset)."""

import math

import numpy as np
import pytest

from keizoku.world_model.localization.fusion import (
    apply_offset, feedback_triggered, fuse_gaussians, fuse_information, offset_between, predict_feedback)
from keizoku.world_model.localization.motion_models import (
    TABLE_4_1_GAIT, CarInput, CarModel, SkateInput, SkateModel, WalkInput, WalkModel, matrix_to_pose,
    pose_diff, pose_to_matrix, quat_xyzw_to_rpy, rpy_to_matrix, transition_jacobians, wrap_angle)
from keizoku.world_model.localization.particle_filter import (
    Observation, ParticleFilter, pf_update, sample_gaussian, systematic_resample, weighted_covariance,
    weighted_mean)


def _random_cov(rng, n=6, scale=0.1):
    A = rng.normal(0, scale, (n, n))
    return A @ A.T + np.eye(n) * scale ** 2 * 0.1


# --- geometry ---------------------------------------------------------------------------------

def test_pose_matrix_round_trip_and_wrapping():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 2, (50, 3)), rng.uniform(-math.pi, math.pi, (50, 3))], axis=1)
    x[:, 4] = np.clip(x[:, 4], -1.4, 1.4)
    np.testing.assert_allclose(matrix_to_pose(pose_to_matrix(x)), x, atol=1e-9)
    assert wrap_angle(math.pi + 0.1) == pytest.approx(-math.pi + 0.1)
    d = pose_diff(np.array([0, 0, 0, 0, 0, 3.1]), np.array([0, 0, 0, 0, 0, -3.1]))
    assert d[5] == pytest.approx(6.2 - 2 * math.pi)


def test_quaternion_to_rpy_matches_matrix():
    from scipy.spatial.transform import Rotation
    rpy = np.array([0.1, -0.2, 2.5])
    q = Rotation.from_matrix(rpy_to_matrix(rpy)).as_quat()  # xyzw
    np.testing.assert_allclose(quat_xyzw_to_rpy(q), rpy, atol=1e-12)


# --- motion models ----------------------------------------------------------------------------

def test_walk_propagation_matches_monte_carlo():
    """Eqs. 4.27-4.28 (analytic) vs Eqs. 4.15-4.16 (sampled) with many particles: the thesis's
    'infinitely many particles' equivalence, local velocities rotated by each particle's attitude."""
    rng = np.random.default_rng(1)
    model = WalkModel()
    mean = np.array([1.0, -0.5, 1.0, 0.01, -0.02, 0.7])
    cov = np.diag([0.02, 0.03, 0.01, 0.005, 0.005, 0.05]) ** 2
    u = WalkInput(np.array([0.25, 0.05, 0.0, 0.0, 0.0, 0.2]))
    n, dt, steps = 100_000, 0.025, 20
    particles = sample_gaussian(mean, cov, n, rng)
    m, S = mean.copy(), cov.copy()
    for _ in range(steps):
        particles = model.sample(particles, u, dt, rng)
        m, S = model.propagate(m, S, u, dt)
    mc_mean = weighted_mean(particles, np.full(n, 1.0 / n))
    mc_cov = weighted_covariance(particles, np.full(n, 1.0 / n), mc_mean)
    sig = np.sqrt(np.diag(S))
    # Means agree within a few standard errors; covariances (incl. the yaw->position coupling that
    # the local-frame rotation creates) within a few percent of the variances.
    assert np.all(np.abs(pose_diff(mc_mean, m)) < 5 * sig / math.sqrt(n) + 1e-5)
    corr_scale = np.outer(sig, sig)
    assert np.max(np.abs(mc_cov - S) / corr_scale) < 0.03
    assert abs(S[1, 5]) / corr_scale[1, 5] > 0.1  # yaw error really did grow into a y error


def test_walk_propagation_reduces_to_eqs_4_7_4_8_without_rotation():
    model = WalkModel()
    mean, cov = np.zeros(6), np.eye(6) * 1e-4
    v = np.array([0.2, 0.1, 0.0, 0.0, 0.0, 0.0])
    dt = 0.025
    m, S = model.propagate(mean, cov, WalkInput(v), dt)
    np.testing.assert_allclose(m, mean + (v + TABLE_4_1_GAIT.mu) * dt, atol=1e-12)  # Eq. 4.7
    # With zero attitude and zero angular rate, F_x = I apart from the yaw column's v-terms.
    F_x, F_v = transition_jacobians(mean, v + TABLE_4_1_GAIT.mu, dt)
    np.testing.assert_allclose(F_v, np.eye(6) * dt, atol=1e-12)
    np.testing.assert_allclose(S, F_x @ cov @ F_x.T + TABLE_4_1_GAIT.cov * dt ** 2, atol=1e-15)  # Eq. 4.8


def test_walk_jacobians_match_finite_differences():
    x = np.array([0.3, 0.2, 1.0, 0.05, -0.1, 1.2])
    v = np.array([0.3, -0.1, 0.02, 0.05, -0.03, 0.4])
    dt = 0.1
    F_x, F_v = transition_jacobians(x, v, dt)
    f = lambda xx, vv: xx + np.concatenate([rpy_to_matrix(xx[3:6]) @ vv[:3],  # noqa: E731
                                           _euler(xx) @ vv[3:6]]) * dt
    eps = 1e-6
    num_x = np.stack([(f(x + eps * e, v) - f(x - eps * e, v)) / (2 * eps) for e in np.eye(6)], axis=1)
    num_v = np.stack([(f(x, v + eps * e) - f(x, v - eps * e)) / (2 * eps) for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(F_x, num_x, atol=1e-7)
    np.testing.assert_allclose(F_v, num_v, atol=1e-7)


def _euler(x):
    from keizoku.world_model.localization.motion_models import euler_rate_matrix
    return euler_rate_matrix(x[3:6])


def test_car_yaw_rate_zero_with_straight_wheels():
    car = CarModel()
    assert car.yaw_rate(0.7, 0.0) == 0.0  # Eq. 4.34 at alpha = 0
    assert car.speed(0.5) == pytest.approx(car.K_p * 0.5)  # Eq. 4.30
    # Eq. 4.33-4.34: omega = v / rho with rho = l / sin(s), s = alpha / K_alpha
    s = 0.3 / car.K_alpha
    assert car.yaw_rate(0.5, 0.3) == pytest.approx(car.speed(0.5) / (car.wheelbase / math.sin(s)))


@pytest.mark.parametrize("theta,vx,vy", [(0.3, 1.5, 0.0), (-2.5, 0.8, 0.2), (3.0, 2.0, -0.1)])
def test_car_jacobians_match_finite_differences(theta, vx, vy):
    """Eqs. 4.37-4.38 against finite differences of Eq. 4.36 (with Eq. 4.38's rotation sign)."""
    dt = 0.05
    state, xdot = np.array([1.0, 2.0, theta]), np.array([vx, vy, 0.2])
    F_x, F_v = CarModel.planar_jacobians(theta, vx, vy, dt)
    f = CarModel.planar_step
    eps = 1e-6

    def diff(a, b):
        d = a - b
        d[2] = wrap_angle(d[2])
        return d

    num_x = np.stack([diff(f(state + eps * e, xdot, dt), f(state - eps * e, xdot, dt)) / (2 * eps)
                      for e in np.eye(3)], axis=1)
    num_v = np.stack([diff(f(state, xdot + eps * e, dt), f(state, xdot - eps * e, dt)) / (2 * eps)
                      for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(F_x, num_x, atol=1e-7)
    np.testing.assert_allclose(F_v, num_v, atol=1e-7)
    if vy == 0.0:  # exactly the printed Eq. 4.37
        c, s = math.cos(theta), math.sin(theta)
        np.testing.assert_allclose(F_x, [[1, 0, -vx * s * dt], [0, 1, vx * c * dt], [0, 0, 1]], atol=1e-12)


def test_car_propagation_matches_monte_carlo():
    rng = np.random.default_rng(2)
    car = CarModel()
    u = CarInput(pedal=0.4, steering=2.0)
    mean = np.array([0.0, 0.0, 1.2, 0.0, 0.0, 0.5])
    cov = np.diag([0.05, 0.05, 0.01, 0.01, 0.01, 0.03]) ** 2
    n = 100_000
    p = sample_gaussian(mean, cov, n, rng)
    m, S = mean, cov
    for _ in range(20):
        p = car.sample(p, u, 0.05, rng)
        m, S = car.propagate(m, S, u, 0.05)
    w = np.full(n, 1.0 / n)
    mc = weighted_mean(p, w)
    sig = np.sqrt(np.diag(S))
    assert np.all(np.abs(pose_diff(mc, m)) < 5 * sig / math.sqrt(n) + 2e-4)
    assert np.max(np.abs(weighted_covariance(p, w, mc) - S) / np.outer(sig, sig)) < 0.05


def test_skate_speed_decays_with_time_constant():
    skate = SkateModel(tau=3.0)
    assert skate.forward_speed(1.2, 0.0) == pytest.approx(1.2)
    assert skate.forward_speed(1.2, 3.0) == pytest.approx(1.2 / math.e)  # Eq. 4.40 at t = tau
    v, _ = skate.local_velocity(SkateInput(1.2, 3.0, (0.0, 0.0, 0.0, 0.0, 0.1)))
    assert v[0] == pytest.approx(1.2 / math.e) and v[5] == pytest.approx(0.1)
    # Eq. 4.39: M dv/dt = -kappa v, i.e. dv/dt = -v / tau
    h = 1e-5
    dv = (skate.forward_speed(1.2, 1.0 + h) - skate.forward_speed(1.2, 1.0 - h)) / (2 * h)
    assert dv == pytest.approx(-skate.forward_speed(1.2, 1.0) / 3.0, rel=1e-6)


def test_mode_switch_keeps_the_estimate():
    """walk -> drive -> walk and walk -> skate change the motion model, never the estimate."""
    pf = ParticleFilter(mean=np.array([1.0, 2.0, 1.0, 0.0, 0.0, 0.3]), seed=3)
    for _ in range(40):
        pf.predict(WalkInput(np.array([0.25, 0, 0, 0, 0, 0.1])), 0.025)
    before = (pf.mean.copy(), pf.cov.copy())
    pf.set_model(CarModel())
    np.testing.assert_array_equal(pf.mean, before[0])
    np.testing.assert_array_equal(pf.cov, before[1])
    for _ in range(40):
        pf.predict(CarInput(0.3, 1.0), 0.025)
    moved = pf.mean.copy()
    assert np.linalg.norm(moved[:2] - before[0][:2]) > 1.0  # drove about 1.2 m from where it walked to
    pf.set_model(WalkModel())
    np.testing.assert_array_equal(pf.mean, moved)
    pf.set_model(SkateModel())
    pf.predict(SkateInput(1.0, 0.5), 0.025)
    assert np.all(np.isfinite(pf.mean)) and pf.mean[0] != moved[0]


# --- fusion -----------------------------------------------------------------------------------

def test_fusing_identical_gaussians_halves_the_covariance():
    rng = np.random.default_rng(4)
    mu = np.array([1.0, 2.0, 0.5, 0.1, -0.1, 3.0])
    S = _random_cov(rng)
    m, F = fuse_gaussians(mu, S, mu, S)
    np.testing.assert_allclose(m, mu, atol=1e-12)
    np.testing.assert_allclose(F, S / 2, atol=1e-12)


def test_fusing_with_an_infinite_covariance_returns_the_first():
    rng = np.random.default_rng(5)
    mu1, S1 = rng.normal(size=6), _random_cov(rng)
    mu2 = rng.normal(size=6)
    m, F = fuse_gaussians(mu1, S1, mu2, np.diag([np.inf] * 6))
    np.testing.assert_allclose(m, mu1)
    np.testing.assert_allclose(F, S1)
    # and the finite limit approaches it
    m2, F2 = fuse_gaussians(mu1, S1, mu2, np.eye(6) * 1e12)
    np.testing.assert_allclose(m2, mu1, atol=1e-9)
    np.testing.assert_allclose(F2, S1, atol=1e-9)


def test_fusion_matches_information_form_with_wrapped_angles():
    rng = np.random.default_rng(6)
    for _ in range(20):
        mu1 = np.concatenate([rng.normal(size=3), rng.uniform(-math.pi, math.pi, 3)])
        mu2 = mu1 + rng.normal(0, 0.2, 6)
        mu2[5] = wrap_angle(mu2[5] + 2 * math.pi)
        S1, S2 = _random_cov(rng), _random_cov(rng)
        a, A = fuse_gaussians(mu1, S1, mu2, S2)
        b, B = fuse_information(mu1, S1, mu2, S2)
        np.testing.assert_allclose(pose_diff(a, b), 0, atol=1e-9)
        np.testing.assert_allclose(A, B, atol=1e-10)
    # Across the +-pi seam the fused yaw lies between the two, not on the far side of the circle.
    m, _ = fuse_gaussians(np.array([0, 0, 0, 0, 0, 3.1]), np.eye(6), np.array([0, 0, 0, 0, 0, -3.1]), np.eye(6))
    assert abs(abs(m[5]) - math.pi) < 1e-9


def test_feedback_prediction_and_triggers():
    m, S = predict_feedback(np.zeros(6), np.eye(6) * 0.01, np.array([0.2, 0, 0, 0, 0, 0.1]), 0.5,
                            rate_cov=np.eye(6) * 0.04)
    np.testing.assert_allclose(m, [0.1, 0, 0, 0, 0, 0.05])  # Eq. 4.14
    np.testing.assert_allclose(np.diag(S), 0.01 + 0.04 * 0.25)
    vo = np.zeros(6)
    assert feedback_triggered(vo, np.eye(6) * 0.01, np.zeros(6)) is None
    assert "sigma" in feedback_triggered(vo, np.diag([1.2, 0.1, 0.1, 0.1, 0.1, 0.1]) ** 2, vo)
    assert "sigma" in feedback_triggered(vo, np.diag([0.1] * 5 + [1.1]) ** 2, vo)
    fb = np.array([0, 0, 0.35, 0, 0, 0])  # z drifted 3.5 sigma
    assert "3-sigma" in feedback_triggered(vo, np.eye(6) * 0.01, fb)


def test_offset_is_kept_on_later_vo_outputs():
    x_raw = np.array([1.0, 0.5, 1.1, 0.02, 0.01, 0.3])
    x_int = np.array([1.1, 0.4, 1.0, 0.0, 0.0, 0.35])
    T = offset_between(x_int, x_raw)
    np.testing.assert_allclose(apply_offset(T, x_raw)[0], x_int, atol=1e-12)
    # a later VO motion of 1 m forward in the raw frame lands 1 m forward of the fused pose
    later = matrix_to_pose(pose_to_matrix(x_raw) @ pose_to_matrix(np.array([1.0, 0, 0, 0, 0, 0])))
    expected = matrix_to_pose(pose_to_matrix(x_int) @ pose_to_matrix(np.array([1.0, 0, 0, 0, 0, 0])))
    np.testing.assert_allclose(apply_offset(T, later)[0], expected, atol=1e-12)


# --- particle filter --------------------------------------------------------------------------

def test_systematic_resampling_keeps_every_particle_with_uniform_weights():
    rng = np.random.default_rng(7)
    for n in (10, 60, 100):
        idx = systematic_resample(np.full(n, 1.0 / n), rng)
        np.testing.assert_array_equal(np.sort(idx), np.arange(n))


def test_systematic_resampling_counts_are_n_w_plus_minus_one():
    rng = np.random.default_rng(8)
    for _ in range(200):
        n = int(rng.integers(5, 200))
        w = rng.exponential(size=n) ** 3
        w /= w.sum()
        counts = np.bincount(systematic_resample(w, rng), minlength=n)
        assert counts.sum() == n
        assert np.all(np.abs(counts - n * w) < 1.0 + 1e-9)


def test_covariance_with_uniform_weights_is_the_unbiased_sample_covariance():
    rng = np.random.default_rng(9)
    n = 100
    p = np.concatenate([rng.normal(0, 0.3, (n, 3)), rng.normal(0, 0.05, (n, 3))], axis=1)
    w = np.full(n, 1.0 / n)
    mu = weighted_mean(p, w)
    np.testing.assert_allclose(mu, p.mean(axis=0), atol=1e-5)  # circular mean ~ linear for small angles
    S = weighted_covariance(p, w, p.mean(axis=0))
    np.testing.assert_allclose(S, np.cov(p.T, ddof=1), atol=1e-12)


def test_weighted_mean_is_circular_for_angles():
    p = np.zeros((2, 6))
    p[:, 5] = [math.pi - 0.1, -math.pi + 0.1]
    assert abs(abs(weighted_mean(p, np.array([0.5, 0.5]))[5]) - math.pi) < 1e-12


def test_pf_update_pulls_toward_the_observations():
    """Weighting by VO (full covariance), waist height and IMU roll/pitch (Eqs. 4.21-4.23)."""
    rng = np.random.default_rng(10)
    mean = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    cov = np.diag([0.1, 0.1, 0.05, 0.02, 0.02, 0.05]) ** 2
    obs = Observation(vo_mean=np.array([0.1, -0.05, 0.9, 0.0, 0.0, 0.04]),
                      vo_cov=np.diag([0.1, 0.1, 0.2, 0.2, 0.2, 0.05]) ** 2,
                      waist_height=1.02, sigma_z=0.01, imu_roll_pitch=np.array([0.01, -0.01]))
    ms = []
    for _ in range(200):
        m, S, info = pf_update(mean, cov, obs, 100, rng)
        ms.append(m)
        assert info.used == ("vo", "waist_height", "imu")
        assert np.all(np.linalg.eigvalsh(S) > 0)
    m = np.mean(ms, axis=0)
    # Kalman-like posterior means: x/y/yaw halfway to VO, z near the waist height, roll/pitch at the IMU.
    assert m[0] == pytest.approx(0.05, abs=0.01) and m[1] == pytest.approx(-0.025, abs=0.01)
    assert m[5] == pytest.approx(0.02, abs=0.005)
    assert m[2] == pytest.approx(1.02, abs=0.005)
    assert m[3] == pytest.approx(0.01, abs=0.003) and m[4] == pytest.approx(-0.01, abs=0.003)


def test_pf_with_only_gait_and_no_observation_keeps_its_gaussian():
    rng = np.random.default_rng(11)
    mean, cov = np.zeros(6), np.diag([0.05] * 6) ** 2
    m, S, info = pf_update(mean, cov, Observation(), 2000, rng)
    assert info.used == ()
    np.testing.assert_allclose(m, mean, atol=0.01)
    np.testing.assert_allclose(np.sqrt(np.diag(S)), 0.05, rtol=0.1)


def test_antithetic_particles_keep_a_wide_prior_mean_still_under_an_uninformative_frame():
    """A wide odometry-frame prior (20 cm, 6 deg: a long mission) and a VO frame that adds nothing
    (at the mean, far wider): the refitted mean must not wander from frame to frame. Independent
    draws move it by ~sigma / sqrt(N) per frame (2 cm, 0.6 deg with 100 particles)."""
    rng = np.random.default_rng(12)
    mean = np.array([11.0, 0.3, 1.0, 0.0, 0.0, math.radians(8.0)])
    cov = np.diag([0.2, 0.2, 0.01, 0.005, 0.005, math.radians(6.0)]) ** 2
    obs = Observation(vo_mean=mean.copy(), vo_cov=cov * 25.0)
    ms = np.array([pf_update(mean, cov, obs, 100, rng)[0] for _ in range(50)])
    assert np.max(np.abs(ms[:, 0] - mean[0])) < 0.002
    assert np.max(np.abs(ms[:, 5] - mean[5])) < math.radians(0.06)
    z = np.array([sample_gaussian(mean, cov, 100, rng)[:, 0].mean() for _ in range(50)]) - mean[0]
    assert np.std(z) > 0.01  # the independent draws' mean does wander
    p = sample_gaussian(mean, cov, 101, rng, antithetic=True)
    assert p.shape == (202, 6)
    np.testing.assert_allclose(p[:, :3].mean(axis=0), mean[:3], atol=1e-12)

def test_feedback_step_fuses_on_a_z_drift_and_keeps_the_offset():
    """Sec. 4.3.3: no feedback while VO and PF agree; a z drift beyond 3 sigma fires it, the fused
    pose lies between, and the raw-to-fused offset moves every later VO output."""
    from keizoku.world_model.localization.fusion import FeedbackState, feedback_step
    state = FeedbackState(base_cov=np.diag([0.02] * 6) ** 2)
    link = np.diag([0.005] * 6) ** 2
    pf_mean, pf_cov = np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0]), np.diag([0.01] * 6) ** 2
    raw = pf_mean + np.array([0.01, -0.01, 0.02, 0, 0, 0.005])
    x, S, state2, reason = feedback_step(state, raw, np.zeros((6, 6)), link, pf_mean, pf_cov)
    assert reason is None and state2 is state
    np.testing.assert_allclose(x, raw)
    np.testing.assert_allclose(S, state.base_cov + link)
    drifted = pf_mean + np.array([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])  # VO z 15 cm off: > 3 sigma (6.2 cm)
    x, S, state3, reason = feedback_step(state, drifted, np.zeros((6, 6)), link, pf_mean, pf_cov)
    assert reason is not None and "3-sigma" in reason
    assert pf_mean[2] < x[2] < drifted[2]
    np.testing.assert_allclose(S, state3.base_cov)
    assert np.all(np.diag(S) < np.diag(pf_cov))  # fusing two Gaussians narrows both
    later_raw = drifted + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    x_later, _, _, _ = feedback_step(state3, later_raw, np.zeros((6, 6)), link, x + [0.5, 0, 0, 0, 0, 0], S)
    np.testing.assert_allclose(x_later, x + [0.5, 0, 0, 0, 0, 0], atol=1e-9)


def test_localization_does_not_import_the_simulator():
    import subprocess
    import sys
    code = ("import sys, keizoku.world_model.localization as L; "
            "bad = [m for m in sys.modules if m == 'mujoco' or m.startswith('keizoku.sim')]; "
            "print(','.join(bad)); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, f"localization imports {r.stdout.strip()}"
