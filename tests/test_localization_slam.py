"""Virtual horizontal scan (Sec. 4.5.2) and the 2-D scan matcher, on synthetic rooms."""

import math

import numpy as np
import pytest

from keizoku.world_model.localization.motion_models import pose_to_matrix
from keizoku.world_model.localization.node import LocalizationConfig
from keizoku.world_model.localization.slam import (
    MatcherParams, ScanMatcher2D, lidar_directions, lidar_points, virtual_scan, virtual_scan_angles)

ROOM = (-2.0, 8.0, -4.0, 4.0, 0.0, 3.0)  # x0 x1 y0 y1 z0 z1, the "room" scene
NODE_THICKNESS = LocalizationConfig().virtual_scan_thickness


def _box_hits(origin, dirs, box=ROOM):
    """Distance along each unit ray from a point inside an axis-aligned box to its wall."""
    lo = np.array([box[0], box[2], box[4]])
    hi = np.array([box[1], box[3], box[5]])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs > 0, (hi - origin) / dirs, np.where(dirs < 0, (lo - origin) / dirs, np.inf))
    return t.min(axis=1)


def _revolution_cloud(base_pose6, rng, T_base_lidar=None, scans=40, noise=0.01):
    """One revolution of the spinning lidar in the box room, as points in the odometry frame."""
    if T_base_lidar is None:
        T_base_lidar = pose_to_matrix(np.array([0.1, 0.0, 0.75, 0.0, 0.0, 0.0]))
    T = pose_to_matrix(np.asarray(base_pose6)) @ T_base_lidar
    angles = np.linspace(-0.75 * math.pi, 0.75 * math.pi, 1081)
    clouds = []
    for k in range(scans):
        spin = 2 * math.pi * (k + 0.37) / scans
        d_hub = lidar_directions(angles, spin)
        d = d_hub @ T[:3, :3].T
        r = _box_hits(T[:3, 3], d) + rng.normal(0, noise, angles.size)
        clouds.append(lidar_points(r, angles, spin, T))
    return np.concatenate(clouds)


def _wall_distance(scan, bearings, centre, half_width=math.radians(15)):
    """Median perpendicular distance of the scan's returns within +-15 deg of ``centre``."""
    sel = np.isfinite(scan) & (np.abs(np.angle(np.exp(1j * (bearings - centre)))) < half_width)
    return float(np.median(scan[sel] * np.cos(bearings[sel] - centre))), int(sel.sum())


@pytest.mark.parametrize("roll,pitch", [(0.0, 0.0), (0.0, 12.0), (-10.0, 0.0), (8.0, -15.0), (15.0, 20.0)])
def test_virtual_scan_is_invariant_to_sensor_pitch_and_roll(roll, pitch):
    """A box room seen by a tilted sensor: every wall stays at its true distance d (a densely
    spun laser, so that the thin 5 cm slab crosses every wall)."""
    rng = np.random.default_rng([int(roll + 100), int(pitch + 100)])
    x, y, yaw = 1.0, 0.5, math.radians(20)
    pose = np.array([x, y, 1.0, math.radians(roll), math.radians(pitch), yaw])
    cloud = _revolution_cloud(pose, rng, scans=720)
    scan = virtual_scan(cloud, (x, y, yaw))
    bearings = virtual_scan_angles(scan.size)
    # walls in the base's planar frame: +x wall at bearing -yaw, +y at pi/2 - yaw, -y at -pi/2 - yaw
    expected = {-yaw: ROOM[1] - x, math.pi / 2 - yaw: ROOM[3] - y, -math.pi / 2 - yaw: y - ROOM[2]}
    for centre, d in expected.items():
        got, n = _wall_distance(scan, bearings, centre)
        assert n >= 10, f"only {n} virtual-scan bins on the wall at {d} m"
        assert got == pytest.approx(d, abs=0.02)


def test_virtual_scan_same_scan_from_different_attitudes():
    """One real revolution (40 laser planes, 9 deg apart) with the node's 0.6 m band: the same scan
    whatever the attitude. (A laser spun about the forward axis cuts a wall parallel to that axis
    in horizontal lines 9 deg apart in elevation, which a 5 cm slab mostly misses.)"""
    rng = np.random.default_rng(3)
    base = (0.0, -1.0, 0.0)
    scans = []
    for roll, pitch in [(0, 0), (10, 0), (0, -12), (-6, 9)]:
        pose = np.array([base[0], base[1], 1.0, math.radians(roll), math.radians(pitch), base[2]])
        scans.append(virtual_scan(_revolution_cloud(pose, rng), base, thickness=NODE_THICKNESS))
    for s in scans[1:]:
        both = np.isfinite(scans[0]) & np.isfinite(s)
        assert both.sum() > 300
        diff = np.abs(s[both] - scans[0][both])
        assert np.median(diff) < 0.01 and np.percentile(diff, 95) < 0.05


def test_virtual_scan_keeps_only_the_slab():
    pts = np.array([[3.0, 0.01, 2.5], [2.0, 0.01, 2.6], [1.0, 0.01, 1.0], [-0.01, 4.0, 2.51]])
    scan = virtual_scan(pts, (0.0, 0.0, 0.0), height=2.5, thickness=0.05, bins=360)
    b = virtual_scan_angles(360)
    assert scan[np.argmin(np.abs(b - 0.01 / 3.0))] == pytest.approx(math.hypot(3.0, 0.01))
    assert scan[np.argmin(np.abs(b - math.atan2(4.0, -0.01)))] == pytest.approx(math.hypot(4.0, 0.01))
    assert np.isfinite(scan).sum() == 2


# --- scan matcher -----------------------------------------------------------------------------

def _segments():
    x0, x1, y0, y1 = ROOM[:4]
    segs = [((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))]
    # a pillar and a cabinet so the room is not symmetric
    for cx, cy, hx, hy in ((4.0, 1.5, 0.3, 0.3), (1.0, -3.2, 0.8, 0.4)):
        a, b, c, d = (cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)
        segs += [(a, b), (b, c), (c, d), (d, a)]
    return np.array(segs, dtype=float)


def _scan_2d(pose, bins=1440, noise=0.01, rng=None):
    segs = _segments()
    ang = virtual_scan_angles(bins)
    d = np.stack([np.cos(ang + pose[2]), np.sin(ang + pose[2])], axis=1)
    o = np.array(pose[:2])
    p, q = segs[:, 0], segs[:, 1]
    e = q - p
    # solve o + t d = p + u e for every ray x segment
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    w = p[None, :, :] - o
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    t = np.where((u >= 0) & (u <= 1) & (t > 0), t, np.inf).min(axis=1)
    if rng is not None:
        t = t + rng.normal(0, noise, t.size)
    return np.where(np.isfinite(t), t, np.nan), ang


@pytest.mark.parametrize("offset", [(0.10, -0.07, 3.0), (-0.08, 0.10, -2.5), (0.0, 0.0, 0.0)])
def test_scan_matcher_recovers_a_known_offset(offset):
    rng = np.random.default_rng(5)
    a = np.array([0.5, 0.2, 0.3])
    b = a + np.array([offset[0], offset[1], math.radians(offset[2])])
    sm = ScanMatcher2D(params=MatcherParams(jump_gate_xy=0.3))  # the matcher's reach, not its gate
    r, ang = _scan_2d(a, rng=rng)
    first = sm.update(r, ang, a)
    assert first.ok and first.integrated
    r, ang = _scan_2d(b, rng=rng)
    res = sm.update(r, ang, a)  # prior: where odometry thinks the robot still is
    assert res.ok, res.reason
    assert np.hypot(*(res.pose[:2] - b[:2])) < 0.01
    assert abs(math.degrees(res.pose[2] - b[2])) < 0.2


def test_scan_matcher_refuses_a_jump_the_filter_could_not_have_drifted_and_allows_it_after_travel():
    rng = np.random.default_rng(6)
    sm = ScanMatcher2D()
    a = np.array([0.5, 0.2, 0.3])
    assert sm.update(*_scan_2d(a, rng=rng), a).ok
    # the prior says the robot stood still; the scan is 13 cm away: an alias, not a correction
    b = a + np.array([0.13, 0.0, 0.0])
    res = sm.update(*_scan_2d(b, rng=rng), a)
    assert not res.ok and "gate" in res.reason and not res.integrated
    np.testing.assert_array_equal(res.pose, a)
    # after 2 m of travel by the prior (a filter drifts a few cm per 10 m), 13 cm is plausible
    for k in range(1, 5):
        sm.update(np.full(1440, np.nan), virtual_scan_angles(), a + np.array([0.5 * k * (-1) ** k, 0.0, 0.0]))
    res = sm.update(*_scan_2d(b, rng=rng), a)
    assert res.ok, res.reason
    assert np.hypot(*(res.pose[:2] - b[:2])) < 0.01


def test_scan_matcher_maps_a_new_room_at_the_prior():
    """A scan that hardly overlaps the map (through a door) is mapped where the filter says."""
    rng = np.random.default_rng(7)
    sm = ScanMatcher2D()
    a = np.array([0.5, 0.2, 0.3])
    r, ang = _scan_2d(a, rng=rng)
    assert sm.update(np.where(np.abs(ang) < 0.5, r, np.nan), ang, a).ok  # only a 57 deg wedge mapped
    b = a + np.array([0.3, 0.0, 0.0])
    res = sm.update(*_scan_2d(b, rng=rng), b)
    assert not res.ok and "matched the map" in res.reason
    assert res.integrated  # at the prior: the next scan has the whole room to match against
    c = b + np.array([0.05, -0.03, 0.0])
    res = sm.update(*_scan_2d(c, rng=rng), b)
    assert res.ok, res.reason
    assert np.hypot(*(res.pose[:2] - c[:2])) < 0.01


def test_scan_matcher_refuses_too_few_points():
    sm = ScanMatcher2D()
    r, ang = _scan_2d((0.0, 0.0, 0.0))
    sm.update(r, ang, (0.0, 0.0, 0.0))
    sparse = np.full_like(r, np.nan)
    sparse[:5] = 3.0
    res = sm.update(sparse, ang, (0.0, 0.0, 0.0))
    assert not res.ok and "points" in res.reason
