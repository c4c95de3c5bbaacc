"""The accumulated map (keizoku.world_model.mapping and MapBuilder; issue 4, thesis §4.6, ch. 6 §2).

Accuracy tests feed the map builder the simulator's *true* base pose (allowed in tests: it isolates
mapping from localization) while the robot stands in the "step" scene facing the step 1.5 m ahead.
The rest run on synthetic scans ray-cast in a box world (keizoku.benchmarks.world), no physics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from keizoku.benchmarks.world import SyntheticWalk, box_world, ray_cast, synthetic_frame
from keizoku.robot.description import JOINT_NAMES
from keizoku.robot_io import LidarScan
from keizoku.world_model import mapping as M
from keizoku.world_model.estimators import MapBuilder
from keizoku.world_model.store import WorldModel
from keizoku.world_model.types import CarriedObject, PoseEstimate

STAND_S = 3.6  # a few revolutions (1.0125 s each) of standing


def _pose_matrix(sim) -> np.ndarray:
    d = sim.data
    b = sim.model.body("base_link").id
    T = np.eye(4)
    T[:3, :3] = d.xmat[b].reshape(3, 3)
    T[:3, 3] = d.xpos[b]
    return T


@pytest.fixture(scope="module")
def step_run():
    """Stand for a few seconds in the step scene, mapping with true poses; keep what tests need."""
    from keizoku.sim.backend import SimBackend

    sim = SimBackend("step", seed=2, camera=False)
    world = WorldModel()
    builder = MapBuilder()
    site = sim.model.site("head_lidar").id
    lidar_err = 0.0
    raw_scans = []  # (scan, q, T) of a few scans, to re-place without the self filter
    for _ in range(int(round(STAND_S / sim.control_period))):
        sim.tick()
        frame = sim.read()
        T = _pose_matrix(sim)
        world.write("pose", PoseEstimate.from_matrix(T, source="ground_truth", stamp=frame.stamp), frame.stamp)
        for scan in frame.lidar:
            Tl = M.lidar_pose(frame.q, T, builder.kin)
            p, R = sim.data.site_xpos[site], sim.data.site_xmat[site].reshape(3, 3)
            lidar_err = max(lidar_err, float(np.abs(Tl[:3, 3] - p).max()), float(np.abs(Tl[:3, :3] - R).max()))
            if len(raw_scans) < 80:
                raw_scans.append((scan, frame.q.copy(), T))
        builder.update(frame, None, world)
    return {"sim": sim, "world": world, "builder": builder, "map": world.value("map"),
            "lidar_err": lidar_err, "raw_scans": raw_scans, "params": dict(sim.scene.params)}


def _robot_geoms(sim):
    """(centre, R, kind, size) of every robot collision geom at the sim's true state."""
    import mujoco

    m, d = sim.model, sim.data
    root = m.body("base_link").id
    out = []
    for g in range(m.ngeom):
        if m.body_rootid[m.geom_bodyid[g]] != m.body_rootid[root]:
            continue
        kind = {int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder"}.get(int(m.geom_type[g]))
        if kind is not None:
            out.append((d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(3, 3).copy(), kind, m.geom_size[g].copy()))
    assert len(out) >= 10
    return out


def _inside_any(points: np.ndarray, geoms) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    for c, R, kind, size in geoms:
        local = (points - c) @ R
        if kind == "box":
            inside |= np.all(np.abs(local) <= size[:3], axis=1)
        else:
            inside |= (np.hypot(local[:, 0], local[:, 1]) <= size[0]) & (np.abs(local[:, 2]) <= size[1])
    return inside


def _step_masks(hm: M.HeightMap, p: dict, inset: float = 0.03):
    xs, ys = hm.cell_centres()
    X, Y = np.meshgrid(xs, ys)
    sx, sy, depth, width = p["step_x"], p["step_y"], p["step_depth"], p["step_width"]
    top = (X > sx + inset) & (X < sx + depth - inset) & (np.abs(Y - sy) < width / 2 - inset)
    foot = (X > sx - inset) & (X < sx + depth + inset) & (np.abs(Y - sy) < width / 2 + inset)
    near = (X > sx - 0.5) & (X < sx + depth + 0.5) & (np.abs(Y - sy) < width / 2 + 0.5) & ~foot
    return X, Y, top, near


# ------------------------------------------------------------------------------------------------
# Placement and kinematics
# ------------------------------------------------------------------------------------------------


def test_scan_points_follow_the_lidar_convention_and_count_drops():
    angles = np.linspace(-math.radians(135), math.radians(135), 7)
    ranges = np.array([1.0, np.nan, 0.05, 2.0, np.inf, 40.0, 3.0])
    scan = LidarScan(1.0, math.pi / 2, angles, ranges, 0.1, 30.0)
    pts, dropped = M.scan_points(scan, np.eye(4))
    assert dropped == {"no_return": 1, "inf": 1, "below_min": 1, "above_max": 1}
    # spin pi/2 rolls the laser plane onto the hub's x-z plane: beam a -> (cos a, 0, sin a).
    a = angles[[0, 3, 6]]
    expect = np.stack([np.cos(a), np.zeros(3), np.sin(a)], axis=1) * np.array([1.0, 2.0, 3.0])[:, None]
    assert np.allclose(pts, expect)
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    assert np.allclose(M.scan_points(scan, T)[0], expect + (1.0, 2.0, 3.0))


def test_batched_kinematics_match_pinocchio():
    kin = M.RobotKinematics()
    rng = np.random.default_rng(0)
    Q = rng.uniform(-0.6, 0.6, (4, len(JOINT_NAMES)))
    jT = kin.joint_poses(Q)
    for i in range(4):
        for frame in ("head_lidar", "left_palm", "right_foot", "head_camera_optical"):
            assert np.allclose(kin.frames_from(jT[i:i + 1], frame)[0], kin.frame_in_base(frame, Q[i]), atol=1e-12)


def test_pose_interpolation_is_linear_in_position_and_slerp_in_rotation():
    from keizoku.world_model.types import rpy_to_matrix

    h = M.PoseHistory(span=1.0)
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, 3] = (1.0, -2.0, 0.5)
    T1[:3, :3] = rpy_to_matrix(0.0, 0.0, 1.0)
    assert h.add(0.0, T0) and h.add(0.1, T1) and not h.add(0.1, T1)  # not newer: ignored
    mid = h.at(0.025)
    assert np.allclose(mid[:3, 3], (0.25, -0.5, 0.125))
    assert np.allclose(mid[:3, :3], rpy_to_matrix(0.0, 0.0, 0.25))
    assert h.at(-0.01) is None and h.at(0.2) is None


def test_lidar_pose_from_kinematics_matches_the_simulator(step_run):
    assert step_run["lidar_err"] < 1e-3  # encoder noise only (5e-6 rad)


# ------------------------------------------------------------------------------------------------
# Accuracy with true poses (the step scene)
# ------------------------------------------------------------------------------------------------


def test_step_appears_in_the_heightmap_within_1cm(step_run):
    hm = step_run["map"].heightmap
    p = step_run["params"]
    h = p["step_height"]
    _, _, top, near = _step_masks(hm, p)
    obs = hm.observed
    for name, mask, truth, min_cells in (("top", top, h, 200), ("near floor", near, 0.0, 1000)):
        seen = mask & np.isfinite(obs)
        assert seen.sum() >= min_cells, f"{name}: only {seen.sum()} cells observed"
        rms = float(np.sqrt(np.mean((obs[seen] - truth) ** 2)))
        assert rms <= 0.01, f"{name}: RMS {rms * 100:.2f} cm over {seen.sum()} cells"
    # The hole-filled map: the step top's interior and the floor between robot and step, where the
    # laser's stripes leave 15-30 cm gaps, are filled completely and stay within 1 cm.
    X, Y, _, _ = _step_masks(hm, p)
    filled = hm.height
    inner = (X > p["step_x"] + 0.1) & (X < p["step_x"] + p["step_depth"] - 0.1) \
        & (np.abs(Y - p["step_y"]) < p["step_width"] / 2 - 0.1)
    front = (X > 0.6) & (X < p["step_x"] - 0.1) & (np.abs(Y - p["step_y"]) < p["step_width"] / 2)
    for name, mask, truth in (("top interior", inner, h), ("floor in front", front, 0.0)):
        vals = filled[mask]
        assert np.all(np.isfinite(vals)), f"{name}: holes left unfilled"
        rms = float(np.sqrt(np.mean((vals - truth) ** 2)))
        assert rms <= 0.01, f"{name}: filled RMS {rms * 100:.2f} cm"
    assert hm.count[top].sum() > 0 and np.all(hm.variance[top & np.isfinite(obs)] < 0.03 ** 2)


def test_floor_and_step_top_planes_within_1cm_and_1deg(step_run):
    m = step_run["map"]
    p = step_run["params"]
    cx, cy = p["step_x"] + p["step_depth"] / 2, p["step_y"]
    found = {}
    for name, (x, y), z in (("step top", (cx, cy), p["step_height"]), ("floor", (0.9, 0.0), 0.0)):
        cands = [pl for pl in m.planes if pl.tilt() < math.radians(10) and pl.contains_xy(x, y)
                 and abs(pl.height_at(x, y) - z) < 0.05]
        assert cands, f"no {name} plane among {len(m.planes)}"
        pl = max(cands, key=lambda q: q.inliers)
        assert abs(pl.height_at(x, y) - z) <= 0.01, f"{name}: height error {pl.height_at(x, y) - z:.4f} m"
        assert pl.tilt() <= math.radians(1.0), f"{name}: tilt {math.degrees(pl.tilt()):.2f} deg"
        assert pl.normal[2] > 0 and pl.area > 0.2 and len(pl.polygon) >= 3
        found[name] = pl
    assert found["step top"] is not found["floor"]
    assert step_run["world"].value("planes") == m.planes


def test_robot_self_points_are_removed(step_run):
    sim, m = step_run["sim"], step_run["map"]
    geoms = _robot_geoms(sim)
    pts = m.points().astype(float)
    assert not _inside_any(pts, geoms).any()
    assert m.dropped["self"] > 1000  # the laser does see the robot: the filter had work to do
    # Without the filter, returns from the same scans do land inside the robot's links.
    kin = step_run["builder"].kin
    scans = step_run["raw_scans"]
    T = np.stack([s[2] for s in scans])
    jT = kin.joint_poses(np.stack([s[1] for s in scans]))
    T_ol = np.matmul(T, kin.frames_from(jT, "head_lidar"))
    raw, _, _ = M.place_scans(np.stack([s[0].ranges for s in scans]), scans[0][0].angles,
                              np.array([s[0].spin_angle for s in scans]), (0.1, 30.0), T_ol, None)
    grown = [(c, R, k, s + 0.01) for c, R, k, s in geoms]  # returns sit on surfaces: allow 1 cm
    assert _inside_any(raw, grown).sum() > 100
    # No phantom left near the robot either: nothing between the floor and the head top within
    # 0.4 m of the base axis (the along-beam test catches returns that came back short).
    base = _pose_matrix(sim)[:3, 3]
    r = np.hypot(pts[:, 0] - base[0], pts[:, 1] - base[1])
    assert np.count_nonzero((r < 0.4) & (pts[:, 2] > 0.05) & (pts[:, 2] < 2.0)) == 0


def test_collision_queries_ignore_the_foot_band(step_run):
    m = step_run["map"]
    p = step_run["params"]
    body = (0.4, 0.6, 1.6)

    def box_at(x, y, bottom=0.0):
        T = np.eye(4)
        T[:3, 3] = (x, y, bottom + body[2] / 2)
        return T

    over_step = box_at(p["step_x"] + 0.3, p["step_y"])
    ahead = box_at(0.9, 0.0)
    # The floor (cells up to 5 cm) is below a 10 cm band; the 14 cm step is not, a 20 cm band is.
    assert not m.collides(ahead, body, foot_band=0.10)
    assert m.collides(over_step, body, foot_band=0.10) == (p["step_height"] > 0.05)
    assert not m.collides(over_step, body, foot_band=0.20)
    assert m.collides(box_at(p["room_x1"] - 0.1, 0.0), body, foot_band=0.20)  # the far wall
    cm = m.collision_map()
    assert m.collision_map() is cm and len(cm) > 1000


# ------------------------------------------------------------------------------------------------
# Synthetic: gate, immutability, memory, carried object, octree encoding
# ------------------------------------------------------------------------------------------------


def _run_walk(builder: MapBuilder, world: WorldModel, walk: SyntheticWalk, ks) -> None:
    for k in ks:
        t, T, q, scan = walk.sample(k)
        world.write("pose", PoseEstimate.from_matrix(T, stamp=t), t)
        builder.update(synthetic_frame(t, q, scan), None, world)


def test_out_of_order_and_duplicate_scans_are_rejected_without_changing_the_map():
    walk = SyntheticWalk(0)
    world = WorldModel()
    builder = MapBuilder(M.MapParams(plane_period=math.inf))
    _run_walk(builder, world, walk, range(90))
    before = builder.flush(world)
    keys, pts = before.cloud.keys().copy(), before.points().copy()
    hm = before.heightmap.observed.copy()
    t_last = builder._last_scan_stamp
    old = [walk.sample(k) for k in (10, 88, 89)]  # earlier, earlier, and the last stamp again
    for t, T, q, scan in old:
        builder.update(synthetic_frame(t_last + 0.001, q, scan), None, world)
    after = builder.flush(world)
    assert after is before  # nothing was accepted, so nothing new was integrated or published
    assert builder.acc.rejected == {"out_of_order": 2, "duplicate": 1}
    assert np.array_equal(after.cloud.keys(), keys) and np.array_equal(after.points(), pts)
    assert np.array_equal(after.heightmap.observed, hm, equal_nan=True)
    _run_walk(builder, world, walk, range(90, 140))  # newer scans are still taken
    assert world.value("map").scans > before.scans
    assert world.value("map").rejected == {"out_of_order": 2, "duplicate": 1}


def test_snapshots_are_read_only_and_do_not_change_as_the_map_grows():
    walk = SyntheticWalk(1)
    world = WorldModel()
    builder = MapBuilder(M.MapParams(plane_period=math.inf))
    _run_walk(builder, world, walk, range(45))
    snap = world.value("map")
    pts, cnt = snap.points().copy(), snap.counts().copy()
    hm = snap.heightmap.observed.copy()
    with pytest.raises(ValueError):
        snap.points()[0, 0] = 1.0
    with pytest.raises(ValueError):
        snap.counts()[0] = 1
    with pytest.raises(ValueError):
        snap.heightmap.height[0, 0] = 1.0
    _run_walk(builder, world, walk, range(45, 200))
    assert world.value("map").cloud.n > snap.cloud.n
    assert np.array_equal(snap.points(), pts) and np.array_equal(snap.counts(), cnt)
    assert np.array_equal(snap.heightmap.observed, hm, equal_nan=True)


def test_reused_state_arrays_match_a_map_that_never_published():
    """The ping-pong copy-on-write reuses a released snapshot's state array (copying only the
    slots changed since); held snapshots keep their values, and the state equals a map built
    with no snapshots at all."""
    rng = np.random.default_rng(3)
    batches = [rng.uniform(-1.0, 1.0, (800, 3)) * (1.0 + 0.2 * i) for i in range(12)]  # no growth
    plain = M.VoxelMap(max_voxels=10**7)
    pub = M.VoxelMap(max_voxels=10**7)
    held, reused = [], 0
    for i, b in enumerate(batches):
        plain.insert(b, float(i))
        spare_id = None if pub._spare is None else id(pub._spare)  # id: holding it would block reuse
        pub.insert(b, float(i))
        reused += id(pub._state) == spare_id
        snap = pub.snapshot(float(i))
        if i % 3 == 0:  # kept: its array must never be reused or written
            held.append((snap, snap.state().copy()))
        del snap  # released: its array comes back as the next state
        assert np.array_equal(pub.flat()[1], plain.flat()[1])
    for snap, state in held:
        assert np.array_equal(snap.state(), state)
    assert reused >= 3  # reuse taken (not after a held snapshot, nor while the map is small)

def test_memory_stays_bounded_on_a_long_synthetic_run():
    cap = 60_000
    vm = M.VoxelMap(voxel_size=0.025, max_voxels=cap, evict_to=0.75)
    rng = np.random.default_rng(0)
    peak_bytes = 0
    for i in range(400):  # 400 batches walking 80 m across fresh ground: far more voxels than the cap
        robot = np.array([0.2 * i, 0.0])
        pts = np.c_[robot + rng.uniform(-4, 4, (3000, 2)), rng.normal(0.0, 0.01, 3000)]
        vm.insert(pts, float(i), robot)
        assert len(vm) <= cap
        peak_bytes = max(peak_bytes, vm.nbytes())
    assert vm.evictions > 0 and vm.evicted > 0
    # Bounded by the cap: arrays at their power-of-two capacity plus the hash (<= 1/4 full).
    assert peak_bytes <= 2 * cap * 20 + 16 * 8 * cap + (1 << 20)
    snap = vm.snapshot(0.0)
    far = np.hypot(*(snap.points()[:, :2] - [0.2 * 399, 0.0]).T)
    assert np.percentile(far, 99) < 10.0  # what is kept is what is near the robot


def test_carried_object_is_filtered_out():
    kin = M.RobotKinematics()
    from keizoku.sim.robot import stand_posture  # the posture only (no physics)

    q = stand_posture()
    T_base = np.eye(4)
    T_base[2, 3] = 1.05
    T_bp = kin.frame_in_base("left_palm", q)
    # A 0.45 x 0.32 x 0.35 m box (thesis Fig. 6.7) held 0.25 m in front of the palm, axis-aligned
    # in the world so the test can ray-cast it with the slab method.
    centre = (T_base @ T_bp)[:3, 3] + (0.30, 0.0, 0.0)
    size = np.array([0.45, 0.32, 0.35])
    T_world_obj = np.eye(4)
    T_world_obj[:3, 3] = centre
    T_frame_obj = np.linalg.inv(T_base @ T_bp) @ T_world_obj
    carried = CarriedObject("box", size, "left_palm", T_frame_obj)
    lo, hi = box_world()
    lo = np.vstack([lo, centre - size / 2])
    hi = np.vstack([hi, centre + size / 2])
    angles = np.linspace(-math.radians(135), math.radians(135), 1081)
    T_l = T_base @ kin.frame_in_base("head_lidar", q)
    scans, hits_box = [], 0
    for k in range(40):
        spin = 2 * math.pi * k / 40
        c, s = math.cos(spin), math.sin(spin)
        dirs = np.stack([np.cos(angles), np.sin(angles) * c, np.sin(angles) * s], axis=1) @ T_l[:3, :3].T
        r = ray_cast(T_l[:3, 3], dirs, lo, hi)
        hit = T_l[:3, 3] + dirs * r[:, None]
        hits_box += int(np.count_nonzero(np.all(np.abs(hit - centre) <= size / 2 + 1e-6, axis=1)))
        scans.append(LidarScan(0.025 * (k + 1), spin, angles, np.where(np.isfinite(r), r, np.nan), 0.1, 30.0))
    Q = np.tile(q, (40, 1))
    Ts = np.tile(T_base, (40, 1, 1))
    pts, _, dropped = M.place_batch(scans, Q, Ts, kin, 0.03, [carried] * 40)
    assert hits_box > 500
    assert dropped["carried_object"] >= hits_box
    assert not np.any(np.all(np.abs(pts - centre) <= size / 2 + 0.02, axis=1))
    pts0, _, dropped0 = M.place_batch(scans, Q, Ts, kin, 0.03, None)
    assert dropped0["carried_object"] == 0
    assert np.count_nonzero(np.all(np.abs(pts0 - centre) <= size / 2 + 0.02, axis=1)) >= hits_box * 0.9


def test_octree_encoding_marks_exactly_the_given_cells():
    import fcl

    res = 0.05
    cells = np.array([[0, 0, 0], [1, 0, 0], [10, 5, 3], [-4, -4, 2], [300, -200, 7]])
    tree = fcl.CollisionObject(fcl.OcTree(res, M.octree_binary(cells).tolist()), fcl.Transform())

    def occupied(ijk):
        box = fcl.CollisionObject(fcl.Box(0.2 * res, 0.2 * res, 0.2 * res),
                                  fcl.Transform(np.eye(3), (np.array(ijk) + 0.5) * res))
        return bool(fcl.collide(box, tree, fcl.CollisionRequest(), fcl.CollisionResult()))

    for c in cells:
        assert occupied(c)
    for c in ([2, 0, 0], [10, 5, 4], [-5, -4, 2], [0, 0, -1], [300, -200, 6]):
        assert not occupied(c)
    empty = fcl.CollisionObject(fcl.OcTree(res, M.octree_binary(np.zeros((0, 3))).tolist()), fcl.Transform())
    box = fcl.CollisionObject(fcl.Box(1, 1, 1), fcl.Transform())
    assert not fcl.collide(box, empty, fcl.CollisionRequest(), fcl.CollisionResult())


def test_voxel_centroids_average_the_points_in_each_voxel():
    vs = 0.05
    vm = M.VoxelMap(voxel_size=vs)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.15, 0.15, (4000, 3))  # 216 voxels, ~19 points each: below saturation
    vm.insert(pts[:2000], 0.0)
    vm.insert(pts[2000:], 1.0)
    cloud = vm.snapshot(1.0)
    ijk = np.floor(pts / vs).astype(int)
    for key, c, n in zip(M.unpack_keys(cloud.keys()), cloud.points(), cloud.counts()):
        sel = np.all(ijk == key, axis=1)
        assert n == sel.sum() < vm.max_count
        assert np.allclose(c, pts[sel].mean(axis=0), atol=2 * vs / 254 + 1e-6)  # int8 offsets
    assert len(cloud) == len(np.unique(M.pack_keys(ijk)))
    slots = vm.index.lookup(cloud.keys())
    assert np.array_equal(np.sort(slots), np.arange(len(cloud)))


def test_scans_are_placed_in_the_odometry_frame_and_planes_can_run_in_a_worker():
    """With a SLAM correction C (map <- odom) in the world, pose = C @ T_odom places scans as T_odom
    does; planes computed in a worker thread arrive in the world."""
    from concurrent.futures import ThreadPoolExecutor

    from keizoku.world_model.types import rpy_to_matrix

    C = np.eye(4)
    C[:3, :3] = rpy_to_matrix(0.0, 0.0, 0.3)
    C[:3, 3] = (2.0, -1.0, 0.0)
    walk = SyntheticWalk(2)
    plain, corrected = WorldModel(), WorldModel()
    b_plain = MapBuilder(M.MapParams(plane_period=math.inf))
    with ThreadPoolExecutor(1) as pool:
        b_corr = MapBuilder(M.MapParams(plane_period=0.5), plane_executor=pool)
        corrected.write("odom_correction", C, 0.0)
        for k in range(130):
            t, T, q, scan = walk.sample(k)
            frame = synthetic_frame(t, q, scan)
            plain.write("pose", PoseEstimate.from_matrix(T, stamp=t), t)
            corrected.write("pose", PoseEstimate.from_matrix(C @ T, stamp=t), t)
            b_plain.update(frame, None, plain)
            b_corr.update(frame, None, corrected)
        deadline = 100
        while corrected.value("planes") is None and deadline:
            pool.submit(lambda: None).result()
            t += 0.025
            b_corr.update(synthetic_frame(t, q, LidarScan(t, 0.0, scan.angles, scan.ranges * np.nan, 0.1, 30.0)),
                          None, corrected)
            deadline -= 1
    a, b = plain.value("map"), corrected.value("map")
    ka, kb = set(a.cloud.keys().tolist()), set(b.cloud.keys().tolist())
    assert len(ka) > 1000 and len(ka & kb) >= 0.999 * max(len(ka), len(kb))  # float rounding only
    planes = corrected.value("planes")
    assert planes and any(p.tilt() < math.radians(1) and abs(p.height_at(0, 0)) < 0.01 for p in planes)


def test_scans_without_a_pose_are_dropped_and_counted():
    walk = SyntheticWalk(0)
    world = WorldModel()
    builder = MapBuilder()
    t, T, q, scan = walk.sample(0)
    builder.update(synthetic_frame(t, q, scan), None, world)  # no pose yet: it waits ...
    assert builder.acc.rejected == {}
    t2, T2, q2, scan2 = walk.sample(20)
    world.write("pose", PoseEstimate.from_matrix(T2, stamp=t2), t2)
    builder.update(synthetic_frame(t2, q2, scan2), None, world)  # ... and cannot be bracketed
    assert builder.acc.rejected == {"no_pose": 1}


def test_heightmap_cells_keep_their_top_layer_and_remember_tiles_left_behind():
    g = M.HeightGrid(resolution=0.02, size=4.0, band=0.05, recentre_distance=1.0, tile=0.5)
    g.follow(np.array([0.0, 0.0]))
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(0.5, 0.6, (400, 2)), rng.normal(0.0, 0.01, 400)]
    g.insert(floor, 1.0)
    box_top = np.c_[rng.uniform(0.5, 0.6, (200, 2)), rng.normal(0.30, 0.01, 200)]
    g.insert(box_top, 2.0)  # a higher surface replaces the layer ...
    g.insert(floor, 3.0)  # ... and a lower one seen later does not pull it down
    hm = g.snapshot()
    r, c = hm.cell(0.55, 0.55)
    assert abs(hm.observed[r, c] - 0.30) < 0.02 and hm.count[r, c] > 0
    # Mixed in one batch: the batch's own top layer wins (a wall's foot does not count).
    g.insert(np.r_[np.c_[np.full((50, 2), -0.31), np.zeros(50)], np.c_[np.full((50, 2), -0.31), np.full(50, 1.2)]], 4.0)
    assert abs(g.snapshot().height_at(-0.31, -0.31) - 1.2) < 1e-6
    # Walk 10 m away and back: the window moves in tiles and the parked tiles come back.
    for x in np.arange(0.0, 10.01, 0.5):
        g.follow(np.array([x, 0.0]))
    assert g.snapshot().cell(0.55, 0.55) is None and g.store
    for x in np.arange(10.0, -0.01, -0.5):
        g.follow(np.array([x, 0.0]))
    back = g.snapshot()
    assert abs(back.height_at(0.55, 0.55) - 0.30) < 0.02 and abs(back.height_at(-0.31, -0.31) - 1.2) < 1e-6


def test_a_misplaced_scan_line_a_few_cm_up_does_not_stick_over_the_floor():
    """A scan placed with a pose a degree off lands floor returns metres away 5-7 cm high (issue
    7, door_carry_valve seed 1: stripes across the floor before the valve). With the map's merge
    threshold such a layer merges with the floor seen before and after it; a 13 cm step still
    replaces the floor, and the floor glimpsed below it does not pull it down."""
    mp = M.MapParams()
    rng = np.random.default_rng(1)

    def layer(z, n, x=(0.541, 0.559)):  # points in one cell
        return np.c_[rng.uniform(*x, (n, 2)), rng.normal(z, 0.005, n)]

    for first in (True, False):  # the stripe seen first, or after the floor
        g = M.HeightGrid(band=mp.height_band, merge=mp.height_merge, size=4.0, tile=0.5)
        g.follow(np.array([0.0, 0.0]))
        batches = [layer(0.065, 3)] + [layer(0.0, 4) for _ in range(8)]
        if not first:
            batches.insert(0, batches.pop())
        for i, b in enumerate(batches):
            g.insert(b, float(i))
        assert g.snapshot().height_at(0.55, 0.55) < 0.03
    g = M.HeightGrid(band=mp.height_band, merge=mp.height_merge, size=4.0, tile=0.5)
    g.follow(np.array([0.0, 0.0]))
    for i, b in enumerate([layer(0.0, 20), layer(0.13, 10), layer(0.0, 20)]):
        g.insert(b, float(i))
    assert abs(g.snapshot().height_at(0.55, 0.55) - 0.13) < 0.01
    # The band alone (the old rule) kept the stripe for good.
    old = M.HeightGrid(band=mp.height_band, size=4.0, tile=0.5)
    old.follow(np.array([0.0, 0.0]))
    for i, b in enumerate([layer(0.065, 3)] + [layer(0.0, 4) for _ in range(8)]):
        old.insert(b, float(i))
    assert old.snapshot().height_at(0.55, 0.55) > 0.05


def _grid_points(a0, a1, b0, b1, step=0.025):
    a, b = np.meshgrid(np.arange(a0, a1, step), np.arange(b0, b1, step), indexing="ij")
    return a.ravel(), b.ravel()


def test_a_floor_smeared_into_layers_is_one_plane_and_the_step_top_stays_apart():
    """Scans placed with poses a few cm off (stepping down) leave a surface in layers +-2 cm apart
    (issue 7, step_valve seed 0: four floor planes z = 0.000 .. -0.025 over the room): they are one
    floor and one wall; the 13 cm step top on the floor is a plane of its own."""
    parts = []
    for z, (x0, x1, y0, y1) in ((0.0, (-1, 5, -3, 3)), (0.02, (1, 5, -3, 1)), (-0.02, (0, 4, -2, 3))):
        x, y = _grid_points(x0, x1, y0, y1)
        keep = ~((x > 1.5) & (x < 2.1) & (np.abs(y) < 0.6))  # under the step block
        parts.append(np.c_[x[keep], y[keep], np.full(keep.sum(), z)])
    x, y = _grid_points(1.5, 2.1, -0.6, 0.6)
    parts.append(np.c_[x, y, np.full(len(x), 0.13)])
    for xw, (y0, y1) in ((5.0, (-3, 3)), (4.98, (-3, 0.5)), (5.02, (-1, 3))):  # the wall ahead, smeared
        y, z = _grid_points(y0, y1, 0.05, 2.5)
        parts.append(np.c_[np.full(len(y), xw), y, z])
    pts = np.concatenate(parts)
    pts += np.random.default_rng(0).normal(0.0, 0.003, pts.shape)
    vp = np.array([0.0, 0.0, 1.0])

    def kinds(planes):
        floors = [p for p in planes if p.tilt() < math.radians(3) and abs(p.height_at(2.5, 0.0)) < 0.05]
        walls = [p for p in planes if abs(p.normal[0]) > math.cos(math.radians(3))]
        tops = [p for p in planes if p.tilt() < math.radians(3) and p.contains_xy(1.8, 0.0)
                and abs(p.height_at(1.8, 0.0) - 0.13) < 0.01]
        return floors, walls, tops

    import dataclasses

    floors, walls, _ = kinds(M.detect_planes(pts, vp, dataclasses.replace(M.PlaneParams(), merge_distance=0.0)))
    assert len(floors) >= 2 and len(walls) >= 2, "the cloud does not reproduce the layered planes"
    planes = M.detect_planes(pts, vp)
    floors, walls, tops = kinds(planes)
    assert len(floors) == 1, [(round(p.height_at(2.5, 0.0), 3), p.inliers) for p in floors]
    assert len(walls) == 1, [(round(-p.offset / p.normal[0], 3), p.inliers) for p in walls]
    assert len(tops) == 1 and tops[0] is not floors[0]
    floor, wall = floors[0], walls[0]
    assert abs(floor.height_at(2.5, 0.0)) <= 0.01 and floor.tilt() <= math.radians(1.0)
    assert abs(-wall.offset / wall.normal[0] - 5.0) <= 0.01
    for x, y in ((-0.8, -2.8), (4.8, 2.8), (3.9, -1.9)):  # the merged polygon covers the layers' extent
        assert floor.contains_xy(x, y)


def test_merge_planes_joins_only_near_coincident_overlapping_same_facing_planes():
    from keizoku.world_model.types import Plane

    def rect(x0, x1, z, inliers, up=True, tilt=0.0):
        poly = np.array([[x0, -1, z], [x1, -1, z + (x1 - x0) * tilt], [x1, 1, z + (x1 - x0) * tilt],
                         [x0, 1, z]])
        n = np.array([-tilt, 0.0, 1.0]) / math.hypot(tilt, 1.0)
        c = poly.mean(axis=0)
        n = n if up else -n
        return Plane(normal=n, offset=float(-n @ c), inliers=inliers, polygon=poly, centroid=c)

    floor = rect(0, 4, 0.0, 1000)
    angle = math.radians(3.0)
    # A layer 3 cm below, listed first: merged into the better supported floor, which keeps its height.
    out = M.merge_planes([rect(1, 3, -0.03, 200), floor], 0.04, angle)
    assert len(out) == 1 and out[0].inliers == 1200 and abs(out[0].height_at(2.0, 0.0)) < 1e-9
    kept = [
        rect(1, 3, -0.06, 200),  # too far below
        rect(5, 7, 0.0, 200),  # coplanar but apart (no overlap)
        rect(1, 3, 0.0, 200, up=False),  # the other face
        rect(1, 3, -0.05, 200, tilt=math.tan(math.radians(5))),  # tilted 5 deg (a ramp)
    ]
    for other in kept:
        assert len(M.merge_planes([floor, other], 0.04, angle)) == 2, other
    # Patches of one RANSAC round (split on purpose) are never merged with each other.
    assert len(M.merge_planes([floor, rect(1, 3, -0.01, 200)], 0.04, angle, groups=[0, 0])) == 2


def test_a_snapshot_gives_the_voxels_seen_since_a_time():
    """A recogniser can ask for what recent scans showed, without older copies of the same wall."""
    import pickle

    vm = M.VoxelMap(voxel_size=0.025)
    old_wall = np.stack([np.full(200, 3.13), np.linspace(-1, 1, 200), np.full(200, 1.0)], axis=1)
    new_wall = old_wall - [0.13, 0.0, 0.0]  # the same wall after a 13 cm localization jump
    vm.insert(old_wall, stamp=5.0)
    vm.insert(new_wall, stamp=20.0)
    vm.insert(new_wall[:50], stamp=28.0)
    snap = vm.snapshot(30.0)
    pts = snap.points()
    n_new = int(np.sum(np.abs(pts[:, 0] - 3.0) < 0.02))
    assert n_new > 50 and len(pts) == 2 * n_new  # both copies are in the accumulated cloud
    recent = snap.points_seen_since(30.0 - 10.0)
    assert len(recent) == n_new and np.allclose(recent[:, 0], 3.0, atol=0.0125)  # only the new one
    assert 0 < len(snap.points_seen_since(25.0)) < n_new
    vm.insert(old_wall, stamp=31.0)  # later inserts do not change a snapshot taken before them
    assert len(snap.points_seen_since(20.0)) == n_new
    again = pickle.loads(pickle.dumps(snap))
    assert len(again.points_seen_since(20.0)) == n_new


# ------------------------------------------------------------------------------------------------
# The fast paths (issue 4's revolution budget) give what the plain computations give
# ------------------------------------------------------------------------------------------------


def test_grouped_self_filter_cull_finds_exactly_the_pairs_inside():
    """inside_shapes (union, group and shape bounds culls, then the exact test) against the exact
    box/cylinder test of every (point, shape) pair, with a carried object in some postures."""
    kin = M.RobotKinematics()
    from keizoku.sim.robot import stand_posture

    rng = np.random.default_rng(5)
    S = 6
    Q = stand_posture() + rng.uniform(-0.4, 0.4, (S, len(JOINT_NAMES)))
    T = np.tile(np.eye(4), (S, 1, 1))
    T[:, :3, 3] = np.c_[rng.uniform(-1, 1, (S, 2)), np.full(S, 1.05)]
    box = CarriedObject("box", np.array([0.4, 0.3, 0.3]), "left_palm", np.eye(4))
    carried = [box if i % 2 else None for i in range(S)]
    shapes = kin.shapes_from(kin.joint_poses(Q, T), 0.03, carried)
    sc = rng.integers(0, S, 60_000)
    pts = T[sc, :3, 3] + rng.uniform(-0.8, 0.8, (sc.size, 3)) * [1.0, 1.0, 1.4]
    inside, in_carried = M.inside_shapes(pts, sc, shapes)
    want, want_carried = np.zeros(len(pts), bool), np.zeros(len(pts), bool)
    for k in range(shapes.half.shape[1]):  # every pair, exactly (R^T d within the half extents)
        local = np.einsum("pj,pji->pi", pts - shapes.centres[sc, k], shapes.rotations[sc, k])
        h = shapes.half[sc, k]
        hit = np.all(np.abs(local) <= h, axis=1)
        if shapes.cylinder[k]:
            hit &= local[:, 0] ** 2 + local[:, 1] ** 2 <= h[:, 0] ** 2
        want |= hit
        if shapes.carried[k]:
            want_carried |= hit
    assert 1000 < want.sum() < len(pts) // 2 and want_carried.sum() > 100  # both kinds are exercised
    assert np.array_equal(inside, want) and np.array_equal(in_carried, want_carried)


def test_scalar_probe_tail_numbers_slots_as_the_vectorised_rounds(monkeypatch):
    """Long linear-probing runs finish in a Python loop; slots, new keys and the table must be
    what the vectorised rounds alone give (new voxels' order is part of the map)."""
    rng = np.random.default_rng(1)
    batches = [rng.integers(0, 1 << 40, 3000) for _ in range(6)]
    batches += [np.r_[b[:1500], rng.integers(0, 1 << 40, 500)] for b in batches[:3]]  # re-observed + new

    def run(tail):
        monkeypatch.setattr(M, "_SCALAR_PROBES", tail)
        # Kept near full (load 0.9) so probe runs are long and the tail path does real work.
        idx = M.VoxelIndex(capacity=1 << 12, max_load=0.9)
        out = [idx.lookup_or_insert(b, idx.size) for b in batches]
        return out, idx.table.copy(), idx.keys[: idx.size].copy(), idx.lookup(np.concatenate(batches))

    fast, plain = run(24), run(0)
    for (s1, n1), (s2, n2) in zip(fast[0], plain[0]):
        assert np.array_equal(s1, s2) and np.array_equal(n1, n2)
    assert np.array_equal(fast[1], plain[1]) and np.array_equal(fast[2], plain[2])
    assert np.array_equal(fast[3], plain[3])
    keys = fast[2]
    assert np.array_equal(keys[fast[3]], np.concatenate(batches))  # every key finds its own slot
    assert len(np.unique(keys)) == len(keys)


def test_snapshot_stamps_and_heightmaps_are_copy_on_write():
    """Published snapshots share the builder's last-seen stamps and heightmap arrays; held ones
    keep their values while the map goes on, released ones are reused, and the state equals a
    map that never published."""
    rng = np.random.default_rng(4)
    plain_v, pub_v = M.VoxelMap(max_voxels=10**7), M.VoxelMap(max_voxels=10**7)
    plain_g = M.HeightGrid(0.02, 4.0, 0.05, recentre_distance=1.0, tile=0.5)
    pub_g = M.HeightGrid(0.02, 4.0, 0.05, recentre_distance=1.0, tile=0.5)
    held, reused_seen, reused_grid = [], 0, 0
    for i in range(16):
        robot = np.array([0.15 * i, 0.0])  # the heightmap window recentres on the way
        b = np.c_[robot + rng.uniform(-1.5, 1.5, (1500, 2)), rng.normal(0.05 * (i % 3), 0.01, 1500)]
        for g in (plain_g, pub_g):
            g.follow(robot)
        plain_v.insert(b, float(i))
        plain_g.insert(b, float(i))
        seen_id = None if pub_v._spare_seen is None else id(pub_v._spare_seen)
        grid_id = None if pub_g._spare is None else id(pub_g._spare[0])
        pub_v.insert(b, float(i))
        pub_g.insert(b, float(i))
        reused_seen += id(pub_v._seen) == seen_id
        reused_grid += id(pub_g.mean) == grid_id
        cloud, hm = pub_v.snapshot(float(i)), pub_g.snapshot()
        if i % 4 == 1:  # kept: must never be written
            held.append((cloud, cloud.points_seen_since(float(i) - 1.5).copy(), hm,
                         [a.copy() for a in (hm.observed, hm.m2, hm.count, hm.samples)]))
        del cloud, hm
        assert all(np.array_equal(a, b) for a, b in zip(pub_v.flat(), plain_v.flat()))
        assert all(np.array_equal(getattr(pub_g, f), getattr(plain_g, f), equal_nan=True)
                   for f in ("mean", "m2", "count", "samples"))
    for cloud, recent, hm, arrays in held:
        assert np.array_equal(cloud.points_seen_since(cloud.stamp - 1.5), recent)
        for a, b in zip((hm.observed, hm.m2, hm.count, hm.samples), arrays):
            assert np.array_equal(a, b, equal_nan=True)
    assert reused_seen >= 4 and reused_grid >= 4  # the ping-pong path was taken


def test_maps_are_identical_whether_snapshots_are_held_or_released():
    """Determinism through the copy-on-write paths: the same scans give bit-identical maps when
    every snapshot is held (whole copies) and when each is released (ping-pong reuse)."""
    walk = SyntheticWalk(0)
    frames = []
    for k in range(40 * 8):
        t, T, q, scan = walk.sample(k)
        frames.append((t, T, synthetic_frame(t, q, scan)))
    maps = []
    for hold in (True, False):
        world, builder, kept = WorldModel(), MapBuilder(M.MapParams(plane_period=math.inf)), []
        for t, T, f in frames:
            world.write("pose", PoseEstimate.from_matrix(T, stamp=t), t)
            builder.update(f, None, world)
            if hold and builder.latest is not None and (not kept or kept[-1] is not builder.latest):
                kept.append(builder.latest)
        maps.append(builder.flush(world))
    a, b = maps
    assert a.scans == b.scans > 200 and a.cloud.n > 10_000
    assert np.array_equal(a.cloud.keys(), b.cloud.keys()) and np.array_equal(a.cloud.state(), b.cloud.state())
    assert np.array_equal(a.cloud.points_seen_since(-1.0), b.cloud.points_seen_since(-1.0))
    assert np.array_equal(a.cloud._seen, b.cloud._seen)
    for f in ("observed", "m2", "count", "samples", "height"):
        assert np.array_equal(getattr(a.heightmap, f), getattr(b.heightmap, f), equal_nan=True)


def _reference_lookup_or_insert(table: np.ndarray, keys_of: list[int], batch: np.ndarray) -> tuple[list[int], list[int]]:
    """Plain one-cell-per-round linear probing with the index's numbering rule, in Python.

    Every unresolved key reads one cell per round (all from their home cell); a key stops at
    itself or at an empty cell. Absent keys claim their cells in the order they were reported
    (by probe count, then batch position): the last claimant of a cell wins, copies of its key
    share the new slot, other keys probe on from the next cell.
    """
    bits = int(table.size).bit_length() - 1
    mask = table.size - 1
    golden = 0x9E3779B97F4A7C15
    home = [((int(k) * golden) & ((1 << 64) - 1)) >> (64 - bits) for k in batch]
    slots = [-1] * len(batch)
    pending = [(i, home[i]) for i in range(len(batch))]
    new: list[int] = []
    while pending:
        absent = []  # (probes, order, index, cell)
        for order, (i, p) in enumerate(pending):
            r = 0
            while True:
                s = int(table[p])
                if s < 0:
                    absent.append((r, order, i, p))
                    break
                if keys_of[s] == int(batch[i]):
                    slots[i] = s
                    break
                p, r = (p + 1) & mask, r + 1
        absent.sort()
        winner: dict[int, int] = {}
        for _, _, i, p in absent:
            winner[p] = i  # the last claimant of a cell wins
        numbered = {}
        for _, _, i, p in absent:
            if winner[p] == i:
                numbered[p] = len(keys_of)
                keys_of.append(int(batch[i]))
                new.append(int(batch[i]))
        for p, s in numbered.items():
            table[p] = s
        pending = []
        for _, _, i, p in absent:
            if int(batch[i]) == int(batch[winner[p]]):
                slots[i] = numbered[p]
            else:
                pending.append((i, (p + 1) & mask))
    return slots, new


def test_voxel_index_numbers_new_slots_as_plain_probing_rounds():
    """The vectorised index (home-cell round, probe rounds, scalar tail, claims) gives the slots,
    the new keys' order and the table of plain one-cell rounds: the order new voxels get slots
    in is part of the map (snapshots, planes' sampling), so every fast path must keep it."""
    rng = np.random.default_rng(3)
    pool = rng.integers(0, 1 << 40, 1500)
    batches = [pool[rng.integers(0, min(300 * (i + 1), pool.size), 700)] for i in range(5)]  # re-observed + new + copies
    batches.append(np.r_[batches[0][:50], batches[0][:50]])
    for load in (0.25, 0.9):  # short and long probe runs
        idx = M.VoxelIndex(capacity=1 << 11, max_load=load)
        ref_table, ref_keys = None, []
        for b in batches:
            slots, new = idx.lookup_or_insert(b, idx.size)
            if ref_table is None or ref_table.size != idx.table.size:  # grown: rehash the reference alike
                ref_table = np.full(idx.table.size, -1, np.int64)
                todo = [(s, ((k * 0x9E3779B97F4A7C15) & ((1 << 64) - 1)) >> (64 - idx.bits)) for s, k in enumerate(ref_keys)]
                while todo:  # rounds: every key tries its cell, the last claimant of a free cell wins
                    claim = {p: s for s, p in todo if ref_table[p] < 0}
                    for p, s in claim.items():
                        ref_table[p] = s
                    todo = [(s, (p + 1) & idx.mask) for s, p in todo if claim.get(p) != s]
            want_slots, want_new = _reference_lookup_or_insert(ref_table, ref_keys, b)
            assert slots.tolist() == want_slots and new.tolist() == want_new
            assert np.array_equal(idx.table, ref_table)
        assert np.array_equal(idx.lookup(pool), np.array([ref_keys.index(k) if k in ref_keys else -1 for k in pool.tolist()]))


def test_heightmap_merge_matches_the_plain_formulas():
    """HeightGrid.insert (in-place merge, add.at sums, typed writes) against the plain expressions
    (bincount sums, nested where) on batches that replace, keep and merge cells, bit for bit."""
    rng = np.random.default_rng(7)
    g = M.HeightGrid(0.02, 2.0, 0.05, recentre_distance=10.0, tile=0.5)
    g.follow(np.zeros(2))
    mean = np.full((g.n, g.n), np.nan, np.float32)
    m2, samples, count = (np.zeros((g.n, g.n), t) for t in (np.float32, np.int32, np.int32))
    seen_cases: set[str] = set()
    for i in range(6):
        xy = rng.uniform(-1.1, 1.1, (4000, 2))  # some outside the 2 m window
        z = rng.normal(0.0, 0.01, 4000) + np.where(xy[:, 0] > 0.3, 0.1 * (i % 3), 0.0)  # steps up and down
        pts = np.c_[xy, z]
        keep = rng.random(4000) < 0.9
        g.insert(pts, float(i), keep)
        # The plain version of the same update.
        col = np.floor(pts[:, 0] * 50.0).astype(np.int64) - g.origin_ij[0]
        row = np.floor(pts[:, 1] * 50.0).astype(np.int64) - g.origin_ij[1]
        ok = (col >= 0) & (col < g.n) & (row >= 0) & (row < g.n) & keep
        cell, zz = (row * g.n + col)[ok], z[ok]
        uniq, grp = np.unique(cell, return_inverse=True)
        order = np.argsort([np.flatnonzero(cell == u)[-1] for u in uniq], kind="stable")  # group_ids' order
        uniq, grp = uniq[order], np.argsort(order)[grp]
        k = uniq.size
        gmax = np.full(k, -np.inf)
        np.maximum.at(gmax, grp, zz)
        top = zz >= gmax[grp] - 0.05
        gt, zt = grp[top], zz[top]
        nb = np.bincount(gt, minlength=k).astype(float)
        mb = np.bincount(gt, zt, minlength=k) / nb
        m2b = np.maximum(np.bincount(gt, zt * zt, minlength=k) - nb * mb * mb, 0.0)
        fm, f2, fn, fc = mean.reshape(-1), m2.reshape(-1), samples.reshape(-1), count.reshape(-1)
        fc[uniq] = fc[uniq] + np.bincount(grp, minlength=k).astype(np.int32)
        na, ma, m2a = fn[uniq].astype(float), fm[uniq].astype(float), f2[uniq].astype(float)
        with np.errstate(invalid="ignore", divide="ignore"):
            replace = (na == 0) | (mb > ma + 0.05)
            kept = ~replace & (mb < ma - 0.05)
            merge = ~replace & ~kept
            nsum, delta = na + nb, mb - ma
            fn[uniq] = np.where(replace, nb, np.where(merge, nsum, na))
            fm[uniq] = np.where(replace, mb, np.where(merge, ma + delta * nb / nsum, ma))
            f2[uniq] = np.where(replace, m2b, np.where(merge, m2a + m2b + delta * delta * na * nb / nsum, m2a))
        seen_cases |= {"replace"} if (replace & (na > 0)).any() else set()
        seen_cases |= ({"keep"} if kept.any() else set()) | ({"merge"} if merge.any() else set())
        for got, want in ((g.mean, mean), (g.m2, m2), (g.samples, samples), (g.count, count)):
            assert np.array_equal(got, want, equal_nan=True)
        g.snapshot()  # published: the next insert goes through the copy-on-write path
    assert seen_cases == {"replace", "keep", "merge"}  # every branch of the merge was exercised
