"""``keizoku bench world``: cost and memory of the world model's accumulated state.

The map figures come from a **synthetic** 10-minute walk: scans are ray-cast with numpy against a
box world (a 20 x 20 x 3 m room with a ceiling, a step, a table-high and a wall-high obstacle, and
some pillars) from a lidar carried by a robot walking a lawnmower path at 0.4 m/s with a bobbing,
swaying base and swinging legs. The laser has the simulator's model (1081 beams over 270°, 40
scans/s, 40.5 scans per revolution, 1 cm range noise), so the map code sees what it sees in sim,
at a fraction of the cost of running physics for 10 minutes. The robot's own body is not in the
ray-cast world, so the self filter here costs its full price but removes only floor returns near
the feet.

Everything goes through the real ``MapBuilder.update`` (one sensor frame per scan, with the pose
written to a ``WorldModel`` like a localization estimator would; that write is not timed). Plane
detection is timed apart (``planes_ms``) and kept out of the per-revolution figure.

Figures are medians of process CPU time (``time.process_time``): the machine may be shared, and
wall time would then count the neighbours. ``load_average_1min`` says how busy it was; on a
loaded machine CPU time still grows with contention for caches and memory bandwidth, which this
code is bound by (random access into the voxel hash). Targets are issue 4's:

* ``scan_integrate_ms``: place one 1081-beam scan (FK, self filter, transform) and insert it alone
  into the voxel cloud and heightmap;
* ``revolution_integrate_ms``: one full revolution (40.5 scans) through ``MapBuilder.update``,
  including the integration and the ``map`` snapshot at its end (target < 10 ms);
* ``heightmap_update_ms``: the 8 x 8 m heightmap's share: merging one revolution's points and
  the hole-filled snapshot (target < 5 ms);
* ``memory_mb``: bytes held by the map after the 10-minute walk (voxel arrays, hash, heightmap
  window and remembered tiles; target < 300 MB), and ``rss_growth_mb`` of the process over the
  walk (higher: transient peaks of evictions and rehashes, and glibc keeping freed heap pages);
* ``place_revolution_ms``, ``voxel_insert_revolution_ms``: two parts of a revolution, apart;
* ``thermal_update_us``: one thermal estimator step plus its torque limits, all 33 joints
  (target < 20 us); ``thermal_node_update_us`` adds the node's two world-model writes;
* ``numpy_open3d_revolution_ms``: the baseline: a plain numpy transform of one revolution's points
  with their scan poses plus Open3D ``voxel_down_sample`` of them (no self filter, no heightmap);
* ``open3d_full_map_downsample_ms``: re-downsampling all the map's points once, what a
  "downsample the whole map per scan" design pays every scan at this map size.
"""

from __future__ import annotations

import math
import os
import resource
import time

import numpy as np

from keizoku.robot.description import JOINT_NAMES
from keizoku.robot_io import ImuReading, LidarScan, SensorFrame
from keizoku.world_model.estimators import MapBuilder
from keizoku.world_model.mapping import (
    MapParams, RobotKinematics, place_scan, scan_points)
from keizoku.world_model.store import WorldModel
from keizoku.world_model.thermal import ThermalEstimator, load_thermal_params
from keizoku.world_model.types import PoseEstimate, rpy_to_matrix

SCAN_PERIOD = 1.0 / 40.0
SCANS_PER_REV = 40.5
SPIN_RATE = 2.0 * math.pi / (SCANS_PER_REV * SCAN_PERIOD)
BEAMS = 1081
FOV = math.radians(270.0)
RANGE = (0.1, 30.0)
SIGMA = 0.01


# ------------------------------------------------------------------------------------------------
# Synthetic world and walk
# ------------------------------------------------------------------------------------------------


def box_world() -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the axis-aligned boxes of a 20 x 20 x 3 m room with obstacles."""
    boxes = [
        ((-10.5, -10.5, -0.5), (10.5, 10.5, 0.0)),  # floor slab
        ((-10.5, -10.5, 3.0), (10.5, 10.5, 3.2)),  # ceiling
        ((-10.5, -10.5, 0.0), (-10.0, 10.5, 3.0)), ((10.0, -10.5, 0.0), (10.5, 10.5, 3.0)),
        ((-10.5, -10.5, 0.0), (10.5, -10.0, 3.0)), ((-10.5, 10.0, 0.0), (10.5, 10.5, 3.0)),
        ((3.0, -0.6, 0.0), (3.6, 0.6, 0.12)),  # a step across a row of the path
        ((-6.0, 1.6, 0.0), (-4.5, 2.4, 0.75)),  # a table-high block
        ((1.0, 5.6, 0.0), (6.0, 6.4, 2.2)),  # a partition wall
        ((-2.0, -6.4, 0.0), (-1.0, -5.6, 1.2)),
    ]
    for x in (-7.5, -2.5, 2.5, 7.5):  # pillars between the rows
        boxes.append(((x - 0.2, -2.2, 0.0), (x + 0.2, -1.8, 3.0)))
    lo = np.array([b[0] for b in boxes], dtype=float)
    hi = np.array([b[1] for b in boxes], dtype=float)
    return lo, hi


def ray_cast(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """First hit distance of unit rays against axis-aligned boxes (slab method; inf for none)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t1 = (lo[None] - origin) * inv[:, None]
        t2 = (hi[None] - origin) * inv[:, None]
    tmin = np.nanmax(np.minimum(t1, t2), axis=2)
    tmax = np.nanmin(np.maximum(t1, t2), axis=2)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, np.inf).min(axis=1)


def lawnmower(speed: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints of a lawnmower path over the room and the cumulative distance along it."""
    pts = []
    for i, y in enumerate((-8.0, -4.0, 0.0, 4.0, 8.0)):
        xs = (-8.0, 8.0) if i % 2 == 0 else (8.0, -8.0)
        pts += [(xs[0], y), (xs[1], y)]
    pts += pts[-2::-1]  # and back
    w = np.array(pts)
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(w, axis=0).T))]
    return w, s


def walk_pose(t: float, waypoints: np.ndarray, cum: np.ndarray, speed: float = 0.4) -> np.ndarray:
    """Base pose at time t walking the path back and forth: bobbing 2 cm, swaying 1 deg."""
    d = (speed * t) % (2 * cum[-1])
    d = d if d <= cum[-1] else 2 * cum[-1] - d
    i = min(int(np.searchsorted(cum, d, side="right")) - 1, len(cum) - 2)
    a, b = waypoints[i], waypoints[i + 1]
    f = (d - cum[i]) / max(cum[i + 1] - cum[i], 1e-9)
    xy = a + f * (b - a)
    yaw = math.atan2(b[1] - a[1], b[0] - a[0])
    phase = 2 * math.pi * t / 1.25  # two steps per 1.25 s gait cycle
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(math.radians(1.0) * math.sin(phase / 2), math.radians(0.5) * math.sin(phase), yaw)
    T[:3, 3] = (xy[0], xy[1], 1.05 + 0.02 * math.sin(phase))
    return T


def walk_joints(t: float, q0: np.ndarray, idx: dict[str, int]) -> np.ndarray:
    """Stand posture with swinging legs and arms (so the kinematics change every scan)."""
    q = q0.copy()
    phase = 2 * math.pi * t / 1.25
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        q[idx[f"{side}_hip_pitch"]] += 0.25 * sgn * math.sin(phase)
        q[idx[f"{side}_knee"]] += 0.3 * max(0.0, sgn * math.sin(phase))
        q[idx[f"{side}_shoulder_pitch"]] -= 0.2 * sgn * math.sin(phase)
    return q


class SyntheticWalk:
    """Scans and poses of the synthetic walk, one per scan period."""

    def __init__(self, seed: int = 0):
        self.lo, self.hi = box_world()
        self.waypoints, self.cum = lawnmower()
        self.rng = np.random.default_rng(seed)
        self.kin = RobotKinematics()
        from keizoku.sim.robot import stand_posture  # the posture only: no physics is run

        self.q0 = stand_posture()
        self.idx = {n: i for i, n in enumerate(JOINT_NAMES)}
        self.angles = np.linspace(-FOV / 2, FOV / 2, BEAMS)
        self._ca, self._sa = np.cos(self.angles), np.sin(self.angles)

    def sample(self, k: int) -> tuple[float, np.ndarray, np.ndarray, LidarScan]:
        """(stamp, T_odom_base, q, scan) of scan k."""
        t = (k + 1) * SCAN_PERIOD
        T = walk_pose(t, self.waypoints, self.cum)
        q = walk_joints(t, self.q0, self.idx)
        spin = (SPIN_RATE * t) % (2 * math.pi)
        T_l = T @ self.kin.frame_in_base("head_lidar", q)
        c, s = math.cos(spin), math.sin(spin)
        dirs_hub = np.stack([self._ca, self._sa * c, self._sa * s], axis=1)
        dist = ray_cast(T_l[:3, 3], dirs_hub @ T_l[:3, :3].T, self.lo, self.hi)
        r = dist + self.rng.normal(0.0, SIGMA, BEAMS)
        r[~np.isfinite(dist) | (r < RANGE[0]) | (r > RANGE[1])] = np.nan
        return t, T, q, LidarScan(t, spin, self.angles, r, RANGE[0], RANGE[1])


def synthetic_frame(t: float, q: np.ndarray, scan: LidarScan) -> SensorFrame:
    """A sensor frame carrying one scan (the rest zeros), for driving the map builder offline."""
    z = np.zeros(len(q))
    imu = ImuReading(np.zeros(3), np.array([0, 0, 9.81]), np.array([0, 0, 0, 1.0]))
    return SensorFrame(stamp=t, joint_names=JOINT_NAMES, q=q, dq=z, tau=z, imu=imu, wrenches={},
                       hand_state={}, servo_on=np.ones(len(q), bool), motor_temperature=z + 25.0,
                       lidar=(scan,))


def _clock() -> float:
    # CPU time of this process: the figures are about cost, and the machine running the benchmark
    # may be shared (wall time would then measure the neighbours too). Everything timed here runs
    # on the calling thread except Open3D, whose worker threads process time also counts.
    return time.process_time()


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:  # not Linux: peak RSS instead
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


# ------------------------------------------------------------------------------------------------
# The benchmark
# ------------------------------------------------------------------------------------------------


def bench_thermal(n: int = 20000) -> float:
    """Mean microseconds of one estimator update + torque limits for all 33 joints."""
    est = ThermalEstimator(load_thermal_params())
    rng = np.random.default_rng(0)
    taus = rng.normal(0.0, 50.0, (256, len(JOINT_NAMES)))
    for i in range(200):
        est.update(taus[i % 256], 0.002)
        est.torque_limits()
    t0 = _clock()
    for i in range(n):
        est.update(taus[i & 255], 0.002)
        est.torque_limits()
    return (_clock() - t0) / n * 1e6


def bench_thermal_node(n: int = 5000) -> float:
    """Mean microseconds of a ``ThermalEstimatorNode`` tick (estimate, limits, two world writes)."""
    import dataclasses

    from keizoku.world_model.estimators import ThermalEstimatorNode

    walk = SyntheticWalk(0)
    t, _, q, scan = walk.sample(0)
    base = synthetic_frame(t, q, scan)
    frames = [dataclasses.replace(base, stamp=0.002 * k, lidar=()) for k in range(n)]
    node, world = ThermalEstimatorNode(), WorldModel()
    node.update(frames[0], None, world)
    t0 = _clock()
    for f in frames:
        node.update(f, None, world)
    return (_clock() - t0) / n * 1e6


def bench_world(minutes: float = 10.0, seed: int = 0) -> dict:
    walk = SyntheticWalk(seed)
    params = MapParams(plane_period=math.inf)  # planes are timed on their own below
    builder = MapBuilder(params)
    world = WorldModel()
    n_scans = int(round(minutes * 60.0 / SCAN_PERIOD))
    rss0 = _rss_mb()
    rev_times, scan_gen = [], 0.0
    acc_time, acc_scans, last_scans = 0.0, 0, 0
    keep_rev: list[tuple[float, np.ndarray, np.ndarray, LidarScan]] = []
    for k in range(n_scans):
        g0 = _clock()
        t, T, q, scan = walk.sample(k)
        frame = synthetic_frame(t, q, scan)
        scan_gen += _clock() - g0
        if 2000 <= k < 2041:
            keep_rev.append((t, T, q, scan))
        world.write("pose", PoseEstimate.from_matrix(T, source="synthetic", stamp=t), t)  # localization's part
        t0 = _clock()
        builder.update(frame, None, world)
        acc_time += _clock() - t0
        acc_scans += 1
        if builder.acc.scans != last_scans:  # a revolution was integrated in this update
            rev_times.append(acc_time * SCANS_PER_REV / acc_scans)
            acc_time, acc_scans, last_scans = 0.0, 0, builder.acc.scans
    rss1 = _rss_mb()
    acc = builder.acc
    out: dict = {}
    out["revolution_integrate_ms"] = float(np.median(rev_times[5:]) * 1e3)
    out["revolution_integrate_p95_ms"] = float(np.percentile(rev_times[5:], 95) * 1e3)

    # One scan on its own: placement plus insertion into the full map (cloned state not needed:
    # inserting a few more scans does not change the figures).
    kin = builder.kin
    per_scan = []
    for (t, T, q, scan) in keep_rev[:20]:
        t0 = _clock()
        pts, _ = place_scan(scan, q, T, kin, params.self_margin, above_base=params.map_above_base)
        acc.integrate(pts, t + 600.0, T[:3, 3])
        per_scan.append(_clock() - t0)
    out["scan_integrate_ms"] = float(np.median(per_scan) * 1e3)

    # Where a revolution's time goes: placement (batched FK, self filter, transform) and the voxel
    # insertion of one revolution into the full map.
    from keizoku.world_model.mapping import place_batch

    batch = ([s for (_, _, _, s) in keep_rev], np.stack([q for (_, _, q, _) in keep_rev]),
             np.stack([T for (_, T, _, _) in keep_rev]))
    place_times, voxel_times = [], []
    for i in range(10):
        t0 = _clock()
        pts_rev, _, _ = place_batch(*batch, kin, params.self_margin, above_base=params.map_above_base)
        place_times.append(_clock() - t0)
        t0 = _clock()
        acc.voxels.insert(pts_rev, 700.0 + i, batch[2][-1][:2, 3])
        acc.voxels.snapshot(0.0)  # as published each revolution: the next insert copies the state
        voxel_times.append(_clock() - t0)
    out["place_revolution_ms"] = float(np.median(place_times) * 1e3)
    out["voxel_insert_revolution_ms"] = float(np.median(voxel_times) * 1e3)
    out["points_per_revolution"] = int(len(pts_rev))

    # The heightmap's share of a revolution: merge one revolution's points, snapshot + fill.
    rev_pts = [place_scan(s, q, T, kin, params.self_margin, above_base=params.map_above_base)[0]
               for (_, T, q, s) in keep_rev]
    pts = np.concatenate(rev_pts)
    T_mid = keep_rev[20][1]
    grid = acc.grid
    below = pts[pts[:, 2] < T_mid[2, 3] + params.ceiling_above_base]
    for _ in range(3):
        grid.insert(below, 0.0)
        grid.snapshot(params.fill_levels).height
    hm_times = []
    for _ in range(20):
        t0 = _clock()
        grid.insert(below, 0.0)
        grid.snapshot(params.fill_levels).height  # the fill is lazy: force it
        hm_times.append(_clock() - t0)
    out["heightmap_update_ms"] = float(np.median(hm_times) * 1e3)
    out["heightmap_cells"] = int(grid.n * grid.n)

    # Baseline: numpy transform of one revolution with each scan's pose + Open3D downsample.
    import open3d as o3d

    base_times = []
    for _ in range(10):
        t0 = _clock()
        parts = [scan_points(s, T @ kin.frame_in_base("head_lidar", q))[0] for (_, T, q, s) in keep_rev]
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(parts)))
        cloud.voxel_down_sample(params.voxel_size)
        base_times.append(_clock() - t0)
    out["numpy_open3d_revolution_ms"] = float(np.median(base_times) * 1e3)
    out["ratio_to_numpy_open3d"] = out["revolution_integrate_ms"] / out["numpy_open3d_revolution_ms"]

    snap = acc.publish()
    allpts = snap.points().astype(float)
    t0 = _clock()
    o3d.geometry.PointCloud(o3d.utility.Vector3dVector(allpts)).voxel_down_sample(params.voxel_size)
    out["open3d_full_map_downsample_ms"] = (_clock() - t0) * 1e3

    t0 = _clock()
    acc.update_planes(T_mid[:3, 3], 0.0, snap.cloud)
    out["planes_ms"] = (_clock() - t0) * 1e3
    out["planes"] = len(acc.planes)
    t0 = _clock()
    bounds = (T_mid[:3, 3] - [5.0, 5.0, 2.0], T_mid[:3, 3] + [5.0, 5.0, 2.0])
    cm = snap.collision_map(bounds=bounds)
    out["collision_build_ms"] = (_clock() - t0) * 1e3
    out["collision_cells"] = len(cm)

    out["memory_mb"] = acc.nbytes() / 1e6
    out["rss_growth_mb"] = rss1 - rss0
    out["voxels"] = len(acc.voxels)
    out["evictions"] = acc.voxels.evictions
    out["walk_minutes"] = minutes
    out["scans"] = n_scans
    out["points_dropped_self"] = int(acc.dropped.get("self", 0))
    out["thermal_update_us"] = bench_thermal()
    out["thermal_node_update_us"] = bench_thermal_node()
    out["synthetic_scan_generation_s"] = scan_gen
    out["targets"] = "revolution<10ms heightmap<5ms memory<300MB thermal<20us"
    out["timing"] = "medians of process CPU time"
    out["load_average_1min"] = os.getloadavg()[0]
    out["cpu_count"] = os.cpu_count()
    return out


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(bench_world(float(sys.argv[1]) if len(sys.argv) > 1 else 10.0)))
