"""Recognisers of issue 7 (keizoku.skills.recognition): door, valve, box, fusion, estimators.

The sim tests build the map and the pose from the robot's own sensors (lidar, cameras,
localization) and run the recognisers on them; ground truth scores the result (in the map
frame, through the gait-to-world tie: ``keizoku.benchmarks.recognition``), nowhere else. The box
test in the ``table`` scene feeds the true base pose instead of localization (stated there): the
robot has to turn 80 deg in place to see the box, and localization's yaw after such a turn on
the featureless ``flat`` floor is off by several degrees, which would be measured instead of
the recogniser. The synthetic tests check the pure functions on generated data.
"""

from __future__ import annotations

import math
import pickle

import cv2
import numpy as np
import pytest

from keizoku.benchmarks.recognition import run_recognition
from keizoku.skills.recognition import (
    BoxRecogniser,
    DoorRecogniser,
    TargetMap,
    TargetTrack,
    ValveRecogniser,
    detect_box,
    detect_door,
    detect_valve,
    recognition_estimators,
    target_radius,
)
from keizoku.skills.recognition import models as M
from keizoku.world_model.store import WorldModel
from keizoku.world_model.types import Target

DOOR_POS_M, DOOR_DEG = 0.03, 3.0
VALVE_POS_M, VALVE_DEG = 0.02, 3.0
BOX_POS_M, BOX_DEG = 0.02, 3.0


# ------------------------------------------------------------------------------------------------
# In the simulator
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def door_walk():
    """Door scene: stand 3 s, then walk 0.6 m toward the door, recognising all the while."""
    return run_recognition("door", seed=0, walk=(0.6, 0.0, 0.0), stand_s=3.0, kinds=("door",))


def test_door_handle_and_hinge_from_the_cloud(door_walk):
    tr = door_walk
    assert not tr.fell
    tg = tr.targets()
    assert {"door", "door_hinge"} <= set(tg), tg
    e = tr.errors["door"]
    assert e["position_m"] < DOOR_POS_M and e["angle_deg"] < DOOR_DEG, e
    h = tr.errors["door_hinge"]
    assert h["position_m"] < DOOR_POS_M, h
    door = tg["door"]
    # Recognised again and again while standing and walking, and the push direction is +x here.
    assert door.detections >= 4
    assert any(w for _, tid, _, w in tr.detections if tid == "door")
    assert abs(door.pose[5]) < math.radians(5) and door.cov.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(door.cov) > 0)
    assert door.last_seen > 3.0
    # Every single detection (not only the fused one) is within tolerance.
    for _, tid, T, _ in tr.detections:
        if tid == "door":
            assert np.linalg.norm(T[:3, 3] - tr.truth["door"][:3, 3]) < DOOR_POS_M


@pytest.mark.slow
def test_door_in_the_mission_scene():
    tr = run_recognition("drc_indoor", seed=1, stand_s=3.0)
    assert set(tr.targets()) == {"door", "door_hinge"}  # valve and box are behind the wall
    e = tr.errors["door"]
    assert e["position_m"] < DOOR_POS_M and e["angle_deg"] < DOOR_DEG, e


@pytest.mark.parametrize("seed", [0, 1])
def test_valve_ring_from_the_cloud(seed):
    tr = run_recognition("valve", seed=seed, stand_s=3.0, kinds=("valve",))
    assert not tr.fell
    v = tr.targets().get("valve")
    assert v is not None
    e = tr.errors["valve"]
    assert e["position_m"] < VALVE_POS_M and e["angle_deg"] < VALVE_DEG, e
    assert abs(target_radius(v) - M.VALVE_RADIUS) < 0.01
    assert v.detections >= 2


def test_the_valve_in_the_gait_frame_from_the_standing_cloud_whatever_the_pose():
    """After a walk up to the valve on gait-only odometry (drifting: the map target carries its
    error), the standing fix, made from the scans taken since the robot stopped and placed by
    kinematics alone, is where the wheel is relative to the robot."""
    tr = run_recognition("valve", seed=0, walk=(1.3, 0.0, 0.0), stand_s=1.0, after_walk_s=2.5,
                         kinds=("valve",), pose="gait")
    assert not tr.fell
    v = tr.targets()["valve"]
    assert v.standing is not None and "valve" in tr.standing_errors
    walked_until = max(t for t, _, _, walking in tr.detections if walking)
    assert v.standing.since > walked_until - 1.0  # of this standing period, not the one before the walk
    e = tr.standing_errors["valve"]
    assert e["position_m"] < 0.015 and e["angle_deg"] < 2.0, e  # 1.0 cm, 0.5 deg
    world = tr.world
    assert world.value("standing_cloud").revolutions == 2


def test_box_from_the_checkerboard():
    """Turn toward the table looking at it; the box's pose from PnP (true base pose, see the module doc)."""
    tr = run_recognition("table", seed=0, walk=(0.0, 0.0, 1.45), look=(0.0, 1.3, 0.9), stand_s=0.5,
                         after_walk_s=1.5, kinds=("box",), pose="truth")
    assert not tr.fell
    b = tr.targets().get("box")
    assert b is not None and b.detections >= 3
    e = tr.errors["box"]
    assert e["position_m"] < BOX_POS_M and e["angle_deg"] < BOX_DEG, e
    assert abs(b.pose[3]) < math.radians(3) and abs(b.pose[4]) < math.radians(3)


def test_nothing_in_the_open():
    tr = run_recognition("flat", seed=0, walk=(0.4, 0.0, 0.0), stand_s=2.0)
    assert not tr.fell
    assert tr.targets() == {}
    runs = {r.name: r.timing.runs for r in tr.recognisers}
    assert runs["recognise_door"] >= 3 and runs["recognise_valve"] >= 3 and runs["recognise_box"] >= 5, runs


# ------------------------------------------------------------------------------------------------
# Pure functions on generated data
# ------------------------------------------------------------------------------------------------


def _board_texture(mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A printed board (7 x 5 squares of 5 cm, 3.5 cm white margin) and its px -> board-metre map."""
    cols, rows = M.BOARD_INNER[0] + 1, M.BOARD_INNER[1] + 1
    s, margin = M.BOARD_SQUARE, 0.035
    w, h = cols * s + 2 * margin, rows * s + 2 * margin
    px = 1e-3 * mm
    W, H = int(round(w / px)), int(round(h / px))
    u, v = np.meshgrid((np.arange(W) + 0.5) * px - w / 2, (np.arange(H) + 0.5) * px - h / 2)
    inside = (np.abs(u) < cols * s / 2) & (np.abs(v) < rows * s / 2)
    cell = np.floor(u / s + cols / 2).astype(int) + np.floor(v / s + rows / 2).astype(int)
    img = np.full((H, W), 235, np.uint8)
    img[inside & (cell % 2 == 0)] = 20
    A = np.array([[px, 0, -w / 2 + px / 2], [0, px, -h / 2 + px / 2], [0, 0, 1.0]])
    return img, A


def _camera():
    fy = 160 / math.tan(math.radians(M_FOVY) / 2)
    K = np.array([[fy, 0, 320.0], [0, fy, 160.0], [0, 0, 1.0]])
    T_ref_cam = np.eye(4)  # camera at 1.2 m looking along +x: optical z = x, x = -y, y = -z
    T_ref_cam[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    T_ref_cam[:3, 3] = [0.0, 0.0, 1.2]
    return K, T_ref_cam


M_FOVY = 45.5


def _render_box(T_ref_box: np.ndarray, K: np.ndarray, T_ref_cam: np.ndarray, depth_offset: float = 0.0):
    """Grey image with the front board of a box at ``T_ref_box`` and its depth (other pixels 6 m)."""
    tex, A = _board_texture()
    T_cam_board = np.linalg.inv(T_ref_cam) @ T_ref_box @ M.board_in_box("front")
    H = K @ np.c_[T_cam_board[:3, :2], T_cam_board[:3, 3]] @ A
    img = cv2.warpPerspective(tex, H, (640, 320), flags=cv2.INTER_AREA, borderValue=128)
    mask = cv2.warpPerspective(np.ones_like(tex), H, (640, 320), flags=cv2.INTER_NEAREST, borderValue=0) > 0
    n, p0 = T_cam_board[:3, 2], T_cam_board[:3, 3]
    u, v = np.meshgrid(np.arange(640) + 0.5, np.arange(320) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    z = (n @ p0) / (rays @ n)  # depth along the optical axis of the board plane
    depth = np.where(mask, z + depth_offset, 6.0).astype(np.float32)
    return np.repeat(img[..., None], 3, axis=2), depth


def _box_pose(x=1.3, y=0.1, z=1.0, yaw=-math.pi / 2 + 0.1):
    T = np.eye(4)
    T[:3, :3] = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    T[:3, 3] = [x, y, z]
    return T


def test_box_pnp_on_a_generated_image_and_the_depth_check():
    K, T_rc = _camera()
    T_box = _box_pose()
    rgb, depth = _render_box(T_box, K, T_rc)
    dets = detect_box(rgb, depth, K, T_rc)
    assert len(dets) == 1 and dets[0].face == "front"
    d = dets[0]
    assert np.linalg.norm(d.T_box[:3, 3] - T_box[:3, 3]) < 0.01
    yaw_err = math.atan2(d.T_box[1, 0], d.T_box[0, 0]) - (-math.pi / 2 + 0.1)
    assert abs(yaw_err) < math.radians(1.0)
    assert d.depth_error < 0.005
    # Depth that disagrees with PnP by 8 cm (a picture of a board, a wrong scale) is rejected.
    _, far = _render_box(T_box, K, T_rc, depth_offset=0.08)
    assert detect_box(rgb, far, K, T_rc) == []
    # No depth at all: rejected too (the check is not optional).
    assert detect_box(rgb, np.full_like(depth, np.nan), K, T_rc) == []
    assert detect_box(rgb, None, K, T_rc) == []


def test_bad_input_is_refused_or_ignored():
    K, T_rc = _camera()
    nan_img = np.full((320, 640, 3), np.nan)
    with pytest.raises(ValueError, match="non-finite"):
        detect_box(nan_img, None, K, T_rc)
    with pytest.raises(ValueError, match="intrinsics"):
        detect_box(np.zeros((320, 640, 3), np.uint8), None, np.full((3, 3), np.nan), T_rc)
    assert detect_box(np.zeros((320, 640, 3), np.uint8), np.full((320, 640), np.nan, np.float32), K, T_rc) == []
    empty = np.zeros((0, 3))
    assert detect_door(empty, np.zeros(3)) is None
    assert detect_valve(empty, np.zeros(3)) is None
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        detect_door(np.zeros((10, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="viewpoint"):
        detect_valve(np.zeros((10, 3)), np.array([np.nan, 0, 0]))
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-3, 3, (5000, 3))
    cloud[::7] = np.nan  # NaN points are dropped, not propagated
    assert detect_door(cloud, np.zeros(3)) is None and detect_valve(cloud, np.zeros(3)) is None


def test_estimators_write_nothing_without_data_and_handle_a_nan_image():
    from types import SimpleNamespace

    from keizoku.robot_io import CameraImage

    world = WorldModel()
    K, _ = _camera()
    frame = SimpleNamespace(stamp=1.0, camera=(), lidar=(), q=np.zeros(33), joint_names=())
    for est in recognition_estimators():
        est.update(frame, None, world)
    assert world.value("targets") is None
    img = CameraImage(stamp=1.0, rgb=np.full((320, 640, 3), np.nan), depth=np.zeros((320, 640), np.float32), K=K,
                      depth_range=(0.4, 10.0))
    from keizoku.robot.description import JOINT_NAMES

    frame = SimpleNamespace(stamp=1.0, camera=(img,), lidar=(), q=np.zeros(len(JOINT_NAMES)), joint_names=JOINT_NAMES)
    ctl = SimpleNamespace(target_base_pose=np.eye(4))
    box = BoxRecogniser()
    box.update(frame, ctl, world)  # logged once, not raised
    assert box.last_error and "non-finite" in box.last_error and world.value("targets") is None
    assert [type(e) for e in recognition_estimators(["door_hinge", "valve"])] == [DoorRecogniser, ValveRecogniser]


def test_fusion_averages_gates_and_restarts():
    tr = TargetTrack("valve", "valve_wheel")
    cov = np.diag([1e-4] * 3 + [1e-3] * 3)
    rng = np.random.default_rng(1)
    truth = np.array([2.0, 0.1, 1.1, 0.0, 0.0, math.pi - 0.01])
    for k in range(10):
        p = truth + np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.02, 3)]
        assert tr.add(k, p, cov)
    tgt = tr.target()
    assert np.linalg.norm(tgt.pose[:3] - truth[:3]) < 0.01
    assert abs((tgt.pose[5] - truth[5] + math.pi) % (2 * math.pi) - math.pi) < 0.02  # across +-pi
    assert tgt.detections == 10 and tgt.last_seen == 9
    assert np.all(np.diag(tgt.cov)[:3] < 1e-4)
    # One wild detection is held back; three consistent ones at a new place move the target.
    assert not tr.add(10, truth + [0.5, 0, 0, 0, 0, 0], cov)
    assert np.linalg.norm(tr.target().pose[:3] - truth[:3]) < 0.01
    moved = truth + [0.3, 0, 0, 0, 0, 0]
    tr.add(11, moved, cov)
    tr.add(12, moved, cov)
    assert tr.add(13, moved, cov) and tr.resets == 1
    assert np.linalg.norm(tr.target().pose[:3] - moved[:3]) < 1e-6
    with pytest.raises(ValueError, match="finite"):
        tr.add(14, np.full(6, np.nan), cov)


def test_target_map_is_immutable_and_pickles():
    t = Target("valve", "valve_wheel r=0.201", np.zeros(6), np.eye(6), 1.0, 3)
    m = TargetMap({"valve": t})
    with pytest.raises(AttributeError):
        m.x = 1
    back = pickle.loads(pickle.dumps(m))
    assert isinstance(back, TargetMap) and back["valve"].detections == 3
    assert target_radius(back["valve"]) == pytest.approx(0.201)
    world = WorldModel()
    world.write("targets", m, 1.0)
    assert world.snapshot().value("targets")["valve"] is t


def test_door_target_is_kept_once_a_hand_holds_at_the_door():
    from types import SimpleNamespace

    rec = DoorRecogniser()
    track = rec.tracks.setdefault("door", TargetTrack("door", "door_lever"))
    track.add(1.0, np.array([2.0, -0.4, 1.0, 0.0, 0.0, 0.0]), np.eye(6) * 1e-4)
    world = WorldModel()
    far = SimpleNamespace(target_base_pose=np.eye(4))  # 2 m from the door: another grasp is not at the door
    rec.update(SimpleNamespace(stamp=2.0, hand_state={"left": "holding", "right": "open"}), far, world)
    assert rec.frozen_at is None
    T = np.eye(4)
    T[:3, 3] = [1.6, -0.2, 1.0]
    near = SimpleNamespace(target_base_pose=T)
    rec.update(SimpleNamespace(stamp=3.0, hand_state={"left": "open", "right": "holding"}), near, world)
    assert rec.frozen_at == 3.0
    rec.load_state_dict(rec.state_dict())
    assert rec.frozen_at == 3.0 and "door" in rec.tracks


def _wheel_on_wall(centre_y: float, n: int, rng: np.random.Generator, wall_x: float = 3.0) -> np.ndarray:
    """A 0.2 m ring (axis along x) 0.22 m in front of a wall at ``wall_x``, and the wall behind it."""
    a = rng.uniform(0, 2 * math.pi, n)
    ring = np.stack([np.full(n, wall_x - 0.22), centre_y + M.VALVE_RADIUS * np.cos(a),
                     1.05 + M.VALVE_RADIUS * np.sin(a)], axis=1)
    wy, wz = np.meshgrid(np.arange(centre_y - 1.0, centre_y + 1.0, 0.03), np.arange(0.5, 1.8, 0.03))
    wall = np.stack([np.full(wy.size, wall_x), wy.ravel(), wz.ravel()], axis=1)
    return np.concatenate([ring, wall]) + rng.normal(0, 0.002, (n + wy.size, 3))


def test_search_region_keeps_the_recogniser_to_where_the_mission_expects_the_target():
    from keizoku.skills.recognition import SearchRegion

    rng = np.random.default_rng(3)
    valve, decoy = _wheel_on_wall(0.0, 300, rng), _wheel_on_wall(-3.0, 900, rng)  # the decoy is denser
    cloud = np.concatenate([valve, decoy])
    vp = np.array([1.5, -1.5, 1.5])
    whole = detect_valve(cloud, vp)
    assert whole is not None and whole.T_valve[1, 3] == pytest.approx(-3.0, abs=0.05)  # whole map: the decoy wins
    region = SearchRegion((3.2, 0.3), 1.5)
    T_map_odom = np.eye(4)
    T_map_odom[:3, 3] = [0.1, 0.2, 0.0]  # the region is in map; the cloud in odom
    inside = region.select(cloud, T_map_odom)
    found = detect_valve(inside, vp)
    assert found is not None and found.T_valve[1, 3] == pytest.approx(0.0, abs=0.03)
    assert len(inside) < len(cloud)
    (est,) = recognition_estimators(("valve",), {"valve": ((3.2, 0.3, 1.1), 1.5)})
    assert isinstance(est, ValveRecogniser) and est.region == region
    for bad, msg in (({"box": ((0, 0), 1.0)}, "only the cloud"), ({"valve": ((0, 0), -1.0)}, "positive"),
                     ({"valve": ((0, math.nan), 1.0)}, "finite"), ({"valve": 3.0}, "((x, y), radius)")):
        with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            recognition_estimators(("valve", "box"), bad)


def _visible_rim(centre: np.ndarray, viewpoint: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Points on the half of a rim tube (centre line radius VALVE_RADIUS, axis along +x) that faces
    ``viewpoint``: what a laser sees of a real tube, not of its centre line."""
    th, ph = rng.uniform(0, 2 * math.pi, (2, 40 * n))
    radial = np.stack([np.zeros_like(th), np.sin(th), np.cos(th)], axis=1)
    normal = np.cos(ph)[:, None] * radial - np.sin(ph)[:, None] * np.array([1.0, 0.0, 0.0])
    p = centre + M.VALVE_RADIUS * radial + M.VALVE_TUBE * normal
    facing = np.einsum("ij,ij->i", normal, p - viewpoint) < 0
    p = p[facing]
    return p[rng.choice(len(p), n, replace=False)]


@pytest.mark.parametrize("viewpoint", [(0.45, -0.1, 1.6), (-1.2, 0.0, 1.75)])
def test_the_wheel_centre_seen_from_above_is_not_raised_by_the_tube(viewpoint):
    """From the valve stance the head is 0.5 m above the wheel: the tube's visible half lies above
    its centre line at the rim's top and in front of it at the bottom, which raised a circle fitted
    to it by 6 mm (3.5 mm from 2.2 m) before each return was moved back along its view ray."""
    centre = np.array([1.0, 0.0, 1.1])
    vp = np.array(viewpoint)
    det = detect_valve(_visible_rim(centre, vp, 3000, np.random.default_rng(1)), vp)
    assert det is not None
    err = det.T_valve[:3, 3] - centre
    assert np.linalg.norm(err) < 0.0025, err
    assert abs(det.radius - M.VALVE_RADIUS) < 0.002
