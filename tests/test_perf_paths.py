"""The per-tick fast paths (issue 3's real-time factor) give exactly what the plain forms give.

The sensing and control paths were rewritten for speed: Python floats instead of numpy calls on
3-vectors, kept work arrays instead of frame-sized temporaries, PlaCo evaluations reused within a
tick. Each test here holds one rewrite to the plain formula it replaced, bit for bit, so that a
seeded run stays the run it was.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from keizoku.robot_io import CommandRejected, JointCommand
from keizoku.sim import sensors as S


def _measure_reference(model: S.ImuModel, gyro, accel, quat_world_imu, dt):
    """ImuModel.measure as it was written with numpy arrays."""
    w = model.rng.standard_normal(9)
    white = model._white * w[:6]
    g = gyro + model.gyro_bias + white[:3]
    a = accel + model.accel_bias + white[3:]
    phi = math.exp(-dt / model.noise.orientation_tau)
    model.orientation_error = phi * model.orientation_error + model._sig * math.sqrt(1 - phi * phi) * w[6:]
    q = S.quat_multiply_xyzw(S.quat_from_rotvec_xyzw(model.orientation_error), quat_world_imu)
    q /= math.sqrt(float(q @ q))
    return g, a, (q if q[3] >= 0 else -q)


def test_imu_measure_matches_the_array_form_bit_for_bit():
    noise = S.NoiseConfig()
    fast = S.ImuModel(noise, np.random.default_rng(3), rate_hz=500.0)
    ref = S.ImuModel(noise, np.random.default_rng(3), rate_hz=500.0)
    inputs = np.random.default_rng(4)
    for i in range(400):
        gyro, accel = inputs.normal(0, 0.5, 3), inputs.normal([0, 0, 9.81], 0.5)
        q = inputs.normal(size=4)
        q /= np.linalg.norm(q)
        if i % 50 == 0:  # a zero orientation error takes the small-angle branch
            fast.orientation_error[:] = 0.0
            ref.orientation_error[:] = 0.0
        out = fast.measure(gyro, accel, tuple(q), 0.002)
        exp = _measure_reference(ref, gyro, accel, tuple(q), 0.002)
        (g, a, quat), (ge, ae, quate) = out, exp
        for o, e in ((g, ge), (a, ae)):
            assert o.dtype == e.dtype and np.array_equal(o, e)
        # The quaternion's norm: the reference's ``q @ q`` is a BLAS dot, whose summation order
        # depends on the CPU's kernel (equal here in 200k cases, not promised on CI's machine);
        # the fast path sums in Python, the same on every machine. Within 2 ulp, not bit for bit.
        assert quat.dtype == quate.dtype
        np.testing.assert_array_max_ulp(quat, quate, maxulp=2)
        assert np.array_equal(fast.orientation_error, ref.orientation_error)


def test_image_noise_matches_the_plain_formulas_bit_for_bit():
    h, w = 24, 32
    rgb = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = np.random.default_rng(1).uniform(0.2, 12.0, (h, w)).astype(np.float32)
    fast_rng, ref_rng = np.random.default_rng(5), np.random.default_rng(5)
    fast_img, ref_img = S.NoiseBank(fast_rng, h * w * 3), S.NoiseBank(ref_rng, h * w * 3)
    fast_dep, ref_dep = S.NoiseBank(fast_rng, h * w), S.NoiseBank(ref_rng, h * w)
    for _ in range(3):  # the kept work arrays are reused across frames
        img = S.noisy_image(np.flipud(rgb), 2.0, 0.02, fast_img, fast_rng)
        gain = np.float32(1.0 + ref_rng.normal(0.0, 0.02))
        expect = np.flipud(rgb).astype(np.float32)
        expect *= gain
        expect += np.float32(2.0) * ref_img.draw().reshape(expect.shape)
        np.clip(expect, 0, 255, out=expect)
        assert np.array_equal(img, expect.astype(np.uint8))
        z = S.stereo_depth(np.flipud(depth), 3e-4, fast_dep)
        ze = np.flipud(depth).astype(np.float32)
        ze += np.float32(3e-4) * ze * ze * ref_dep.draw().reshape(ze.shape)
        ze[(ze < S.DEPTH_RANGE[0]) | (ze > S.DEPTH_RANGE[1])] = np.nan
        assert np.array_equal(z, ze, equal_nan=True)
        assert not np.shares_memory(z, fast_dep.scratch(z.shape, np.float32))  # frames own their image
    assert fast_rng.bit_generator.state == ref_rng.bit_generator.state


@pytest.fixture(scope="module")
def sim():
    from keizoku.sim.backend import SimBackend

    return SimBackend("flat", seed=0, lidar=False, camera=False)


def test_write_applies_and_lifts_torque_limits_and_rejects_bad_commands(sim):
    lo, hi = sim.joint_lower, sim.joint_upper
    q = np.clip(sim.read().q, lo, hi)
    act = sim._act
    hw = sim._hw_limit
    sim.write(JointCommand(q_ref=q))
    np.testing.assert_array_equal(sim.model.actuator_forcerange[act, 1], hw)
    limit = hw * 0.5
    sim.write(JointCommand(q_ref=q, torque_limit=limit))
    np.testing.assert_array_equal(sim.model.actuator_forcerange[act, 1], limit)
    np.testing.assert_array_equal(sim.model.actuator_forcerange[act, 0], -limit)
    sim.write(JointCommand(q_ref=q))  # no limit: back to the hardware's
    np.testing.assert_array_equal(sim.model.actuator_forcerange[act, 1], hw)
    # References within validate_command's 1e-6 tolerance pass and are clipped into the range.
    edge = q.copy()
    edge[0] = hi[0] + 5e-7
    sim.write(JointCommand(q_ref=edge))
    assert sim._ctrl[0] == hi[0]
    before = sim.commands_rejected
    for bad, why in ((np.full(3, 0.0), "shape"), (np.where(np.arange(q.size) == 2, np.nan, q), "finite"),
                     (np.where(np.arange(q.size) == 4, hi + 0.1, q), "outside its range")):
        with pytest.raises(CommandRejected, match=why):
            sim.write(JointCommand(q_ref=bad))
    with pytest.raises(CommandRejected, match="unknown hand"):
        sim.write(JointCommand(q_ref=q, hand_close={"middle": True}))
    assert sim.commands_rejected == before + 4
    np.testing.assert_array_equal(sim._ctrl, np.clip(edge, lo, hi))  # the last good command is kept


def test_gait_zmp_and_com_velocity_equal_placos_own_evaluations():
    from keizoku.benchmarks.walking import make_robot, step, towards

    sim, wbc = make_robot("flat", 0)
    assert step(sim, wbc, 1.6)
    left, right = wbc.gait.standing_feet()
    wbc.walk(towards(1.0)(left, right))
    gait = wbc.gait
    for _ in range(40):
        assert step(sim, wbc, 0.01)
        tr, tt = gait.trajectory, min(gait.t, gait.trajectory.t_end)
        g = gait.targets()
        assert np.array_equal(gait.zmp_reference(), np.array(tr.get_p_world_ZMP(tt, gait.omega)))
        assert np.array_equal(g.com_velocity, np.array(tr.get_v_world_CoM(tt)))
    gait._com_plan = None  # without the CoM kept from targets() it is evaluated again
    assert np.array_equal(gait.zmp_reference(), np.array(tr.get_p_world_ZMP(tt, gait.omega)))
