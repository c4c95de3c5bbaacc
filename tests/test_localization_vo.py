"""Visual odometry pieces on synthetic images, and Eq. 4.1's camera-to-base transform."""

import math

import cv2
import numpy as np
import pytest

from keizoku.robot.description import JOINT_NAMES
from keizoku.world_model.localization.visual_odometry import (
    HeadKinematics, VisualOdometry, VOParams, bucketed_fast, depth_at)

H, W = 320, 640
K = np.array([[381.36, 0, 320.0], [0, 381.36, 160.0], [0, 0, 1.0]])


def _texture(seed, size=(H + 200, W + 200)):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, size).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def _view(tex, shift_px):
    """The texture seen through the camera, shifted left by ``shift_px`` (camera moved right)."""
    M = np.float32([[1, 0, -100 - shift_px], [0, 1, -100]])
    g = cv2.warpAffine(tex, M, (W, H), flags=cv2.INTER_LINEAR)
    return np.repeat(g[:, :, None], 3, axis=2)


def test_bucketing_spreads_and_caps_features():
    p = VOParams()
    pts = bucketed_fast(cv2.cvtColor(_view(_texture(0), 0), cv2.COLOR_RGB2GRAY), p)
    bx, by = p.buckets
    b = (np.minimum((pts[:, 1] * by / H).astype(int), by - 1) * bx + np.minimum((pts[:, 0] * bx / W).astype(int), bx - 1))
    counts = np.bincount(b, minlength=bx * by)
    assert counts.max() <= p.per_bucket
    assert (counts > 0).sum() >= 0.9 * bx * by  # spread over the whole image
    assert np.all((pts[:, 0] >= p.border) & (pts[:, 0] < W - p.border))


def test_depth_edges_and_invalid_depth_are_rejected():
    depth = np.full((H, W), 3.0, np.float32)
    depth[:, 320:] = 6.0  # a depth step
    depth[100:110, 100:110] = np.nan
    pts = np.array([[200.0, 50.0], [319.0, 50.0], [321.0, 50.0], [500.0, 50.0], [105.0, 105.0], [50.0, 200.0]],
                   np.float32)
    z = depth_at(depth, pts, (0.4, 10.0), 0.05)
    assert z[0] == pytest.approx(3.0) and z[3] == pytest.approx(6.0) and z[5] == pytest.approx(3.0)
    assert np.isnan(z[1]) and np.isnan(z[2]) and np.isnan(z[4])
    far = depth_at(np.full((H, W), 12.0, np.float32), pts[:1], (0.4, 10.0), 0.05)
    assert np.isnan(far[0])  # beyond the stereo range


def test_vo_recovers_a_known_translation():
    tex = _texture(1)
    depth = np.full((H, W), 3.0, np.float32)
    vo = VisualOdometry()
    T_base_cam = np.eye(4)
    r0 = vo.process(0.0, _view(tex, 0), depth, K, T_base_cam)
    assert r0.ok and r0.status == "init" and r0.n_features > 200
    for k in range(1, 6):
        r = vo.process(0.1 * k, _view(tex, 4 * k), depth, K, T_base_cam)
        assert r.ok, r.status
    # 20 px at f = 381 px and 3 m: the camera moved 0.157 m along its x (right)
    assert r.T_odom_cam[0, 3] == pytest.approx(20 * 3.0 / K[0, 0], abs=0.003)
    assert abs(r.T_odom_cam[1, 3]) < 0.003 and abs(r.T_odom_cam[2, 3]) < 0.01
    assert np.all(np.isfinite(r.cov)) and np.all(np.linalg.eigvalsh(r.cov) > 0)


def test_vo_reports_failures_instead_of_hiding_them():
    blank = np.full((H, W, 3), 128, np.uint8)
    depth = np.full((H, W), 3.0, np.float32)
    vo = VisualOdometry()
    r = vo.process(0.0, blank, depth, K, np.eye(4))
    assert not r.ok and r.status == "few_features" and r.n_features == 0
    r = vo.process(0.1, blank, depth, K, np.eye(4))  # empty point set: KLT must not be called on it
    assert not r.ok and r.status == "few_features"
    assert vo.failures == 1
    # textured, then an unrelated image: the tracks do not survive the forward-backward check
    r = vo.process(0.2, _view(_texture(2), 0), depth, K, np.eye(4))
    r = vo.process(0.3, _view(_texture(2), 2), depth, K, np.eye(4))
    assert r.ok
    r = vo.process(0.4, _view(_texture(3), 0), depth, K, np.eye(4))
    assert not r.ok and r.status in ("tracking_lost", "ransac_failed")
    r = vo.process(0.5, _view(_texture(3), 2), depth, K, np.eye(4))  # restarted on the new view
    assert r.ok


def test_camera_to_base_matches_the_simulator():
    """Eq. 4.1's T_cam_base from Pinocchio on the joints equals MuJoCo's camera pose in the base
    frame (OpenCV optical frame = MuJoCo camera frame with y and z flipped)."""
    import mujoco

    from keizoku.sim.backend import SimBackend
    from keizoku.sim.robot import CAMERA_NAME

    sim = SimBackend(scene="flat", seed=0, lidar=False, camera=False)
    m, d = sim.model, sim.data
    rng = np.random.default_rng(0)
    kin = HeadKinematics(JOINT_NAMES)
    for _ in range(3):
        q = sim.ground_truth().q
        for name in ("neck_yaw", "neck_pitch", "waist_yaw", "waist_pitch", "waist_roll"):
            i = JOINT_NAMES.index(name)
            q[i] = rng.uniform(sim.joint_lower[i], sim.joint_upper[i]) * 0.5
            d.qpos[m.joint(name).qposadr[0]] = q[i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        b = m.body("base_link").id
        cid = m.camera(CAMERA_NAME).id
        T_wb, T_wc = np.eye(4), np.eye(4)
        T_wb[:3, :3], T_wb[:3, 3] = d.xmat[b].reshape(3, 3), d.xpos[b]
        T_wc[:3, :3], T_wc[:3, 3] = d.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0]), d.cam_xpos[cid]
        expected = np.linalg.inv(T_wb) @ T_wc
        got = kin.transforms(q)["head_camera_optical"]
        np.testing.assert_allclose(got, expected, atol=2e-5)
    assert math.isfinite(got[0, 3])
