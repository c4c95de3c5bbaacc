"""Localization while the gait steps onto a step (issue 5 follow-up, needed by issue 7).

In ``step_valve`` seed 0 (0.13 m step) the pelvis pitched by about 2 deg and slipped by 1.6 deg in
yaw within 0.2 s of the foot landing on the step, none of which the gait target (no pelvis pitch,
no slip) predicts. With the flat-walking velocity error (Eq. 4.9) the particle filter was then 10-25
of its own sigmas sure of the gait's attitude: the VO and the IMU, both right to 0.2 deg, could not
pull it back, the VO feedback (Sec. 4.3.3) fired on every later frame and baked the filter's error
into the VO offset, and lidar sweeps placed with the wrong attitude gave the SLAM distorted scans.

These tests replay that on synthetic inputs through ``LocalizationNode`` (no simulator, no images):
2 ms control ticks with the commanded base velocity, a true base that follows it in translation
but pitches and yaws on the landing, an IMU reading the true roll and pitch, and every 0.1 s a VO
frame at the true pose with the per-frame link covariance the real VO reported on the step.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from keizoku.world_model.localization.motion_models import VelocityError
from keizoku.world_model.localization.node import LocalizationConfig, LocalizationNode
from keizoku.world_model.localization.visual_odometry import VOResult
from keizoku.world_model.store import WorldModel

DT = 0.002  # control period [s]
VO_PERIOD = 0.1  # s
# The flat-walking error identified in this simulator (keizoku/robot/velocity_error.yaml, fixed
# here so that the test does not follow a refit).
FLAT = VelocityError(bias=(0.0017, -0.0002, 0.0, 0.0, 0.0, 0.0), sigma=(0.028, 0.086, 0.010, 0.055, 0.024, 0.021))
# Per-frame VO link sigma (x y z roll pitch yaw) the VO reported crossing the step (step_valve seed 0)
VO_LINK_SIGMA = np.array([0.0007, 0.0012, 0.0017, 0.003, 0.003, 0.0006])
STEP_HEIGHT = 0.13  # m
UP = (0.5, 0.7)  # s: the commanded waist rises by STEP_HEIGHT
SLIP = (0.6, 0.8)  # s: the landing: the true pelvis pitches and yaws
PITCH_SLIP = math.radians(-2.0)
YAW_SLIP = math.radians(-1.6)
VX = 0.3  # m/s


def _quat_xyzw(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def _ramp(t: float, span: tuple[float, float]) -> float:
    """0 before the span, 1 after it, linear in between."""
    return min(1.0, max(0.0, (t - span[0]) / (span[1] - span[0])))


def _truth(t: float) -> np.ndarray:
    """The true base pose: the commanded translation, the landing's pitch and yaw slip."""
    s = _ramp(t, SLIP)
    return np.array([VX * t, 0.0, 1.0 + STEP_HEIGHT * _ramp(t, UP), 0.0, PITCH_SLIP * s, YAW_SLIP * s])


def _command(t: float) -> tuple[np.ndarray, float]:
    """The gait target: local base velocity (level, facing +x, no slip) and waist height."""
    vz = STEP_HEIGHT / (UP[1] - UP[0]) if UP[0] <= t < UP[1] else 0.0
    return np.array([VX, 0.0, vz, 0.0, 0.0, 0.0]), 1.0 + STEP_HEIGHT * _ramp(t, UP)


def _walk_onto_the_step(config: LocalizationConfig, seconds: float = 1.6) -> tuple[LocalizationNode, np.ndarray]:
    """Drive a node through the step-up; returns it and its final PF pose minus the truth."""
    node = LocalizationNode(config=config, initial_pose=_truth(0.0))
    world = WorldModel()
    link_cov = np.diag(VO_LINK_SIGMA ** 2)
    keyframe_cov = np.zeros((6, 6))
    next_vo = VO_PERIOD
    for k in range(1, round(seconds / DT) + 1):
        t = k * DT
        x = _truth(t)
        vel, z = _command(t)
        frame = SimpleNamespace(stamp=t, q=np.zeros(33), imu=SimpleNamespace(orientation=_quat_xyzw(*x[3:])),
                                lidar=(), camera=())
        control = SimpleNamespace(stamp=t, target_base_velocity=vel, target_waist_height=z, support="both")
        node.update(frame, control, world)
        if t + 1e-9 >= next_vo:
            next_vo += VO_PERIOD
            # the node's camera path without the images: filter to the frame time, then the VO
            # frame (every frame a keyframe: the chain covariance grows by one link per frame)
            node._pf_step()
            r = VOResult(stamp=t, ok=True, status="keyframe", pose=x, cov=keyframe_cov + link_cov,
                         T_odom_cam=np.eye(4), cov_link=link_cov, new_keyframe=True)
            node._vo_update(r, keyframe_cov, frame, control)
            keyframe_cov = keyframe_cov + link_cov
    return node, node.pf.mean - _truth(seconds)


def test_filter_follows_the_vo_and_imu_through_a_step_landing():
    node, err = _walk_onto_the_step(LocalizationConfig(walk_error=FLAT, use_slam=False, use_vo=False))
    assert abs(math.degrees(err[4])) < 0.5, f"pitch {math.degrees(err[4]):+.2f} deg off after the landing"
    assert abs(math.degrees(err[5])) < 0.3, f"yaw {math.degrees(err[5]):+.2f} deg off after the landing"
    assert np.hypot(err[0], err[1]) < 0.01, f"position {err[:2]} off after the landing"
    # the VO feedback may fire during the slip itself, but not once the landing is over: the
    # filter is back inside the VO's 3-sigma region and the VO offset is left alone
    assert [t for t, _ in node.feedbacks if t > SLIP[1] + 0.05] == []


def test_flat_walking_sigmas_alone_stay_sure_of_the_gait_attitude():
    """The same walk with the flat sigmas throughout (the model before the fix): 0.8 s after the
    landing the filter is still about a degree off in pitch and in yaw (1.4 and 1.2 deg here)."""
    _, err = _walk_onto_the_step(LocalizationConfig(walk_error=FLAT, walk_step_error=None, use_slam=False,
                                                    use_vo=False))
    assert abs(math.degrees(err[4])) > 1.0
    assert abs(math.degrees(err[5])) > 0.8


def test_stepping_is_the_commanded_waist_moving_and_ends_after_the_hold():
    cfg = LocalizationConfig(walk_error=FLAT, use_slam=False, use_vo=False, step_vz=0.1, step_hold=0.5)
    node = LocalizationNode(config=cfg, initial_pose=np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    world = WorldModel()
    level = SimpleNamespace(orientation=np.array([0.0, 0.0, 0.0, 1.0]))
    seen = []
    for k in range(1, round(2.0 / DT) + 1):
        t = k * DT
        # flat walking's waist sway (0.05 m/s, 2 Hz) throughout; a 0.2 s rise of 0.13 m at t = 0.5
        vz = 0.05 * math.sin(2 * math.pi * 2.0 * t) + (0.65 if 0.5 <= t < 0.7 else 0.0)
        frame = SimpleNamespace(stamp=t, q=np.zeros(33), imu=level, lidar=(), camera=())
        control = SimpleNamespace(stamp=t, target_base_velocity=np.array([0.3, 0.0, vz, 0.0, 0.0, 0.0]),
                                  target_waist_height=1.0, support="both")
        node.update(frame, control, world)
        seen.append((t, node.stepping))
    on = [t for t, s in seen if s]
    assert on, "the rise was not seen as a step"
    assert 0.5 <= on[0] < 0.55  # from the first 25 ms window of the rise
    assert 1.15 < on[-1] <= 1.25  # until the hold after the last window of the rise
    # and the stepping sigmas are the ones propagated meanwhile
    assert node.models["walk"].stepping_error is cfg.walk_step_error
