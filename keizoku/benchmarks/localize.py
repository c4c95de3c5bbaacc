"""Localization benchmark: ``keizoku bench localize`` (thesis Table 4.3's form).

The simulated robot walks a loop in the ``room`` scene (10 x 8 m, x -2..8, y -4..4) under the
whole-body controller with every sensor on, while ``LocalizationNode`` runs on the sensor frames
and the controller's target velocity only. Ground truth scores it, here and nowhere else.

The loop is a 5 x 2.5 m rectangle starting at the robot's start pose (0, 0), at least 0.8 m from
every wall: forward 5 m, turn left 90 deg, forward 2.5 m, turn right 90 deg, *backward* 5 m, turn
right 90 deg, forward 2.5 m, turn left 90 deg (15 m per loop). The heading stays within +-90 deg of
the start: the controller currently falls when a turn carries the gait frame's yaw through +-180
deg (reported to the lead), so the loop cannot be four left turns. Repeated until ``distance``
metres have been walked (the last segment cut short).

Every source (``gait``: integrated gait target only; ``vo``: raw VO chain; ``pf``: the filter;
``pf_slam``: PF + virtual-scan SLAM) is expressed in the world through one planar transform fixed
at the start (its estimate at t0 onto the true pose at t0: the odometry origin is where the robot
stood) and compared to the true base pose at 10 Hz: mean absolute and final error in x, y, z, yaw.

``python -m keizoku.benchmarks.localize --record FILE.rrd [--distance M]`` runs the same walk and
writes a Rerun recording of every source's trajectory and the ground truth over the map
accumulated twice, with the gait-only and with the PF + SLAM poses (:class:`LocalizationRecording`),
and adds both maps' wall sharpness against the room's true walls to the JSON.

``keizoku identify velocity-error`` (:func:`identify_main`) also lives here: it fits the walking
velocity-error model (Eqs. 4.7-4.9) from walks scored against ground truth and writes
``keizoku/robot/velocity_error.yaml``, which ``LocalizationNode`` loads.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from keizoku.benchmarks.walking import SETTLE_S, step, towards
from keizoku.control.wbc import WholeBodyController
from keizoku.world_model.localization.motion_models import matrix_to_pose, pose_diff, pose_to_matrix
from keizoku.world_model.localization.node import LocalizationConfig, LocalizationNode
from keizoku.world_model.store import WorldModel
from keizoku.world_model.types import PoseEstimate

SOURCES = ("gait", "vo", "pf", "pf_slam")
AXES = {"x": 0, "y": 1, "z": 2, "roll": 3, "pitch": 4, "yaw": 5}
SAMPLE_PERIOD = 0.1  # s


def loop_segments(distance: float, a: float = 5.0, b: float = 2.5) -> list[tuple[float, float, float]]:
    """(dx, dy, dyaw) walk segments of the rectangle loop, ``distance`` metres in all."""
    loop = [(a, 0.0, 0.0), (0.0, 0.0, math.pi / 2), (b, 0.0, 0.0), (0.0, 0.0, -math.pi / 2),
            (-a, 0.0, 0.0), (0.0, 0.0, -math.pi / 2), (b, 0.0, 0.0), (0.0, 0.0, math.pi / 2)]
    out, left = [], float(distance)
    while left > 1e-6:
        for dx, dy, dyaw in loop:
            if left <= 1e-6:
                break
            length = abs(dx)
            if length > left:
                dx = math.copysign(left, dx)
                length = left
            out.append((dx, dy, dyaw))
            left -= length
    return out


def _planar(T: np.ndarray) -> np.ndarray:
    x = matrix_to_pose(T)
    return pose_to_matrix(np.array([x[0], x[1], 0.0, 0.0, 0.0, x[5]]))


@dataclass
class TrialResult:
    """Errors per source (arrays of shape (samples, 6), world frame, angles wrapped) and timings."""

    stamps: np.ndarray
    errors: dict[str, np.ndarray]
    distance_m: float
    node: LocalizationNode
    fell: bool
    wall_seconds: float
    sim_seconds: float
    vo_status: dict[str, int] = field(default_factory=dict)
    recording: dict | None = None  # LocalizationRecording.close()'s summary when recorded

    def summary(self, source: str) -> dict | None:
        e = self.errors.get(source)
        if e is None or len(e) == 0:
            return None
        return {"mean_abs": {k: float(np.mean(np.abs(e[:, i]))) for k, i in AXES.items()},
                "final": {k: float(e[-1, i]) for k, i in AXES.items()},
                "max_abs": {k: float(np.max(np.abs(e[:, i]))) for k, i in AXES.items()}}


# --- the recording: both trajectories over the map ------------------------------------------------

COLORS = {"truth": [235, 235, 235], "gait": [255, 140, 30], "vo": [80, 200, 80], "pf": [150, 110, 255],
          "pf_slam": [40, 160, 255]}
MAP_SOURCES = ("gait", "pf_slam")  # the map is accumulated once with each of these poses
MAX_LOGGED_POINTS = 60000  # per map snapshot in the recording (the wall statistics use every voxel)


def wall_error(points: np.ndarray, room: tuple[float, float, float, float], band: float = 0.5,
               z_range: tuple[float, float] = (0.3, 2.5)) -> dict | None:
    """How sharp the map's walls are: distances of the cloud's wall points to the true inner faces.

    Scoring only (the room's true extent comes from the scene). Points between ``z_range`` within
    ``band`` of a wall face count; a map accumulated with drifting poses shows its walls doubled or
    smeared: a larger median and 90th percentile.

    Args:
        points: (n, 3) map points in the world frame.
        room: (x0, x1, y0, y1) of the inner wall faces [m].

    Returns:
        ``{"median_m", "p90_m", "points"}`` or None if no point is near a wall.
    """
    x0, x1, y0, y1 = room
    p = np.asarray(points, dtype=float)
    p = p[(p[:, 2] > z_range[0]) & (p[:, 2] < z_range[1])]
    d = np.min(np.abs(np.stack([p[:, 0] - x0, p[:, 0] - x1, p[:, 1] - y0, p[:, 1] - y1])), axis=0)
    d = d[d < band]
    if d.size == 0:
        return None
    return {"median_m": float(np.median(d)), "p90_m": float(np.percentile(d, 90)), "points": int(d.size)}


class LocalizationRecording:
    """A Rerun recording of a localization walk (issue 5's "Done when"), on the sim-time timeline.

    Everything is in the world frame: each estimate through the benchmark's fixed start alignment
    (the odometry origin placed where the robot stood), the ground truth as it is (scoring only).

    * ``world/truth/trajectory`` and ``world/{gait,vo,pf,pf_slam}/trajectory``: the base's path
      (line strips, re-logged every ``strip_period``), ``world/{source}/pose``: the heading, as often;
    * ``world/map/gait`` and ``world/map/pf_slam``: the accumulated cloud placed once with the
      gait-only poses and once with the PF + SLAM poses (two ``MapBuilder`` s, the world model's own
      mapping, each fed its own pose): doubled walls with the first, straight ones with the second;
      every ``map_period`` and at the end, decimated to ``MAX_LOGGED_POINTS``;
    * ``world/room``: the true inner wall outline (scoring only);
    * ``errors/{source}/xy_m`` and ``errors/{source}/yaw_deg``: the errors against ground truth.

    Args:
        path: the .rrd file.
        room: (x0, x1, y0, y1) of the room's inner walls, or None.
        map_period: sim seconds between map snapshots.
        strip_period: sim seconds between trajectory updates.
    """

    ENTITIES = (("world/truth/trajectory",) + tuple(f"world/{s}/trajectory" for s in SOURCES)
                + tuple(f"world/map/{s}" for s in MAP_SOURCES))

    def __init__(self, path, room: tuple[float, float, float, float] | None = None, map_period: float = 10.0,
                 strip_period: float = 1.0):
        from keizoku.recording import Recorder
        from keizoku.world_model.estimators import MapBuilder
        from keizoku.world_model.mapping import MapParams

        self.path = path
        self.rec = Recorder(path, application_id="keizoku_localize")
        self.room = room
        self.map_period, self.strip_period = float(map_period), float(strip_period)
        # Planes are not what this recording shows: detect them once, not every few seconds.
        self.worlds = {s: WorldModel() for s in MAP_SOURCES}
        self.mappers = {s: MapBuilder(MapParams(plane_period=1e9)) for s in MAP_SOURCES}
        self.paths: dict[str, list] = {s: [] for s in ("truth",) + SOURCES}
        self._next_strip = 0.0
        self._next_map = map_period
        self._pose_version = -1
        if room is not None:
            x0, x1, y0, y1 = room
            ring = [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]
            self.rec.log("world/room", self._rr().LineStrips3D(
                [[[x, y, z] for x, y in ring] for z in (0.0, 2.5)], colors=[[120, 120, 120]], radii=0.01), static=True)

    @staticmethod
    def _rr():
        import rerun as rr

        return rr

    def tick(self, t: float, frame, world: WorldModel, align: np.ndarray, true_T: np.ndarray,
             sample: bool) -> None:
        """One control tick: feed the two mappers; on a sample tick add to the trajectories."""
        entry = world.get("pose_sources")
        if entry is not None and entry.version != self._pose_version:
            self._pose_version = entry.version
            src = entry.value
            for s in MAP_SOURCES:
                est = src.get(s) or (src.get("pf") if s == "pf_slam" else None)
                if est is not None:
                    T = align @ pose_to_matrix(est.mean)
                    self.worlds[s].write("pose", PoseEstimate.from_matrix(T, est.cov, est.mode, s, entry.stamp),
                                         entry.stamp)
        for s in MAP_SOURCES:
            self.mappers[s].update(frame, None, self.worlds[s])
        if sample and entry is not None:
            rr = self._rr()
            self.rec.set_time(t)
            self.paths["truth"].append(true_T[:3, 3].copy())
            for s in SOURCES:
                est = entry.value.get(s)
                if est is None:
                    continue
                T = align @ pose_to_matrix(est.mean)
                self.paths[s].append(T[:3, 3].copy())
                e = pose_diff(matrix_to_pose(T), matrix_to_pose(true_T))
                self.rec.log(f"errors/{s}/xy_m", rr.Scalars([float(math.hypot(e[0], e[1]))]))
                self.rec.log(f"errors/{s}/yaw_deg", rr.Scalars([float(math.degrees(e[5]))]))
                if t >= self._next_strip:
                    self.rec.log(f"world/{s}/pose", rr.Arrows3D(origins=[T[:3, 3]], vectors=[0.4 * T[:3, 0]],
                                                                colors=[COLORS[s]]))
            if t >= self._next_strip:
                self._next_strip = t + self.strip_period
                self._log_strips()
        if t >= self._next_map:
            self._next_map = t + self.map_period
            self.rec.set_time(t)
            self._log_maps()

    def _log_strips(self) -> None:
        rr = self._rr()
        for s, pts in self.paths.items():
            if len(pts) >= 2:
                self.rec.log(f"world/{s}/trajectory", rr.LineStrips3D([np.array(pts)], colors=[COLORS[s]],
                                                                      radii=0.01))

    def _log_maps(self) -> dict:
        rr = self._rr()
        out = {}
        for s in MAP_SOURCES:
            m = self.mappers[s].latest
            if m is None:
                continue
            pts = np.asarray(m.points())
            out[s] = pts
            step_ = max(1, int(math.ceil(len(pts) / MAX_LOGGED_POINTS)))
            self.rec.log(f"world/map/{s}", rr.Points3D(pts[::step_], colors=[COLORS[s]], radii=0.012))
        return out

    def close(self, t: float) -> dict:
        """Flush the mappers, log the final trajectories and maps, close; returns the maps' wall errors."""
        for s in MAP_SOURCES:
            self.mappers[s].flush(self.worlds[s])
        self.rec.set_time(t)
        self._log_strips()
        maps = self._log_maps()
        self.rec.close()
        walls = {s: (wall_error(p, self.room) if self.room is not None else None) for s, p in maps.items()}
        return {"path": str(self.path), "map_wall_error": walls,
                "map_points": {s: int(len(p)) for s, p in maps.items()}}


def run_localization(segments, seed: int = 0, scene: str = "room", lidar: bool = True, camera: bool = True,
                     config: LocalizationConfig | None = None, settle_s: float = SETTLE_S,
                     pause_s: float = 0.5, sim=None, record=None) -> TrialResult:
    """Walk ``segments`` (``loop_segments``) with the controller while localizing; score by ground truth.

    With ``record`` (an .rrd path) the walk is also recorded (:class:`LocalizationRecording`);
    its summary (the maps' wall errors) is ``TrialResult.recording``.
    """
    from keizoku.sim.backend import SimBackend

    if sim is None:
        sim = SimBackend(scene=scene, seed=seed, lidar=lidar, camera=camera)
    wbc = WholeBodyController(sim)
    cfg = config or LocalizationConfig(use_slam=lidar, use_vo=camera, seed=seed)
    node = LocalizationNode(sim.joint_names, cfg)
    world = WorldModel()
    stamps, errs = [], {s: [] for s in SOURCES}
    align = [None]
    next_sample = [0.0]
    status: dict[str, int] = {}
    seen_vo = [None]

    def true_T() -> np.ndarray:
        gt = sim.ground_truth()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = gt.base_rotation, gt.base_position
        return T

    recording = None
    if record:
        p = getattr(getattr(sim, "scene", None), "params", None) or {}
        room = tuple(p[k] for k in ("room_x0", "room_x1", "room_y0", "room_y1")) if "room_x0" in p else None
        recording = LocalizationRecording(record, room)

    def on_tick() -> None:
        frame = sim.read()
        node.update(frame, wbc.status, world)
        if recording is not None and align[0] is not None:
            recording.tick(sim.time, frame, world, align[0], true_T(), sim.time + 1e-9 >= next_sample[0])
        r = node.vo_result
        if r is not None and r is not seen_vo[0]:
            seen_vo[0] = r
            status[r.status] = status.get(r.status, 0) + 1
        if align[0] is None:
            align[0] = _planar(true_T()) @ np.linalg.inv(_planar(pose_to_matrix(node.pose)))
        if sim.time + 1e-9 < next_sample[0]:
            return
        next_sample[0] += SAMPLE_PERIOD
        src = world.value("pose_sources")
        if src is None:
            return
        gt = matrix_to_pose(true_T())
        stamps.append(sim.time)
        for s in SOURCES:
            est = src.get(s) or (src.get("pf") if s == "pf_slam" and cfg.use_slam else None)
            if est is not None:
                errs[s].append(pose_diff(matrix_to_pose(align[0] @ pose_to_matrix(est.mean)), gt))

    t0 = time.perf_counter()
    ok = step(sim, wbc, settle_s, on_tick)
    path = [sim.ground_truth().base_position[:2].copy()]
    for dx, dy, dyaw in segments:
        if not ok:
            break
        wbc.walk(towards(dx, dy, dyaw)(*wbc.gait.standing_feet()))
        budget = 10.0 + 1.5 * (abs(dx) / 0.2 + abs(dyaw) / 0.25 + abs(dy) / 0.1)
        elapsed = 0.0
        while ok and wbc.gait.walking and elapsed < budget:
            ok = step(sim, wbc, 0.5, on_tick)
            elapsed += 0.5
            path.append(sim.ground_truth().base_position[:2].copy())
        ok = ok and step(sim, wbc, pause_s, on_tick)
    wall = time.perf_counter() - t0
    rec_summary = recording.close(sim.time) if recording is not None else None
    distance = float(sum(abs(s[0]) + abs(s[1]) for s in segments))
    return TrialResult(stamps=np.array(stamps), errors={k: np.array(v) for k, v in errs.items() if v},
                       distance_m=distance, node=node, fell=not ok or sim.fell(), wall_seconds=wall,
                       sim_seconds=sim.time, vo_status=status, recording=rec_summary)


def bench_localize(distance: float = 40.0, seed: int = 0, record: str | None = None) -> dict:
    """``keizoku bench localize``: walk ``distance`` metres of the room loop; Table 4.3's figures.

    ``record``: also write the Rerun recording (``python -m keizoku.benchmarks.localize --record F``).
    """
    res = run_localization(loop_segments(distance), seed=seed, record=record)
    node = res.node
    tm = node.timing
    sources = {s: res.summary(s) for s in SOURCES}
    out = {
        "sources": sources,
        "pf_update_ms": 1000.0 * tm.pf_seconds / max(tm.pf_steps, 1),
        "pf_vo_frame_update_ms": float(1000.0 * np.mean(tm.pf_update_seconds)) if tm.pf_update_seconds else None,
        "pf_vo_frame_update_p99_ms": (float(1000.0 * np.percentile(tm.pf_update_seconds, 99))
                                      if tm.pf_update_seconds else None),
        "node_tick_overhead_ms_per_s": 1000.0 * tm.other_seconds / max(res.sim_seconds, 1e-9),
        "vo_frame_ms": float(1000.0 * np.mean(tm.vo_seconds)) if tm.vo_seconds else None,
        "slam_update_ms": float(1000.0 * np.mean(tm.slam_seconds)) if tm.slam_seconds else None,
        "distance_m": res.distance_m,
        "sim_seconds": res.sim_seconds,
        "wall_seconds": res.wall_seconds,
        "fell": res.fell,
        "vo_frames": res.vo_status,
        "vo_feedbacks": node.feedback_count,
        "slam_matches": int(node.matcher.updates),
        "n_particles": node.config.n_particles,
        "seed": seed,
    }
    if sources["vo"] is not None:
        f = sources["vo"]["final"]
        out["vo_final_drift_percent"] = 100.0 * math.hypot(f["x"], f["y"]) / max(res.distance_m, 1e-9)
    if sources["pf_slam"] is None:
        out["pf_slam_missing"] = "SLAM not run (no lidar)"
    if res.recording is not None:
        out["recording"] = res.recording
    return out


# --- keizoku identify velocity-error ---------------------------------------------------------------

IDENTIFY_LOOP_M = (2.0, 1.0)  # the identification rectangle's sides [m]: four turns in 6 m


@dataclass
class IdentifyTrial:
    """Window errors of one identification walk (see :func:`identify_trial`)."""

    seed: int
    errors: np.ndarray  # (n, 6) local velocity errors per window
    walking_seconds: float
    sim_seconds: float
    wall_seconds: float
    fell: bool


def identify_trial(seed: int = 0, scene: str = "flat", loops: int = 1, window: float = 1.0,
                   sides: tuple[float, float] = IDENTIFY_LOOP_M, settle_s: float = SETTLE_S) -> IdentifyTrial:
    """Walk ``loops`` rectangles under the controller and measure the gait target's velocity error.

    Every control tick while the gait generator walks, the commanded base velocity
    (``ControlStatus.target_base_velocity``, base frame: the localization's input) and the true
    base pose are recorded; each contiguous walk is cut into ``window`` second windows
    (:func:`~keizoku.world_model.localization.motion_models.velocity_error_windows`). Ground truth
    is read here because this is the identification tool (thesis §4.3 used a checkerboard); the
    estimator never reads it. No sensors are simulated (the identification needs none).
    """
    from keizoku.benchmarks.walking import make_robot
    from keizoku.world_model.localization.motion_models import velocity_error_windows

    sim, wbc = make_robot(scene, seed, sensors=False)
    runs: list[list[tuple]] = []
    current: list[tuple] = []

    def on_tick() -> None:
        nonlocal current
        if wbc.gait.walking:
            gt = sim.ground_truth()
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = gt.base_rotation, gt.base_position
            current.append((sim.time, T, np.array(wbc.status.target_base_velocity, dtype=float)))
        elif current:
            runs.append(current)
            current = []

    t0 = time.perf_counter()
    ok = step(sim, wbc, settle_s, None)
    a, b = sides
    for dx, dy, dyaw in loop_segments(loops * 2 * (a + b), a, b):
        if not ok:
            break
        wbc.walk(towards(dx, dy, dyaw)(*wbc.gait.standing_feet()))
        budget = 10.0 + 1.5 * (abs(dx) / 0.2 + abs(dyaw) / 0.25 + abs(dy) / 0.1)
        elapsed = 0.0
        while ok and wbc.gait.walking and elapsed < budget:
            ok = step(sim, wbc, 0.5, on_tick)
            elapsed += 0.5
        ok = ok and step(sim, wbc, 0.2, on_tick)
    if current:
        runs.append(current)
    errs = [velocity_error_windows(np.array([r[0] for r in run]), np.array([r[1] for r in run]),
                                   np.array([r[2] for r in run]), window) for run in runs if len(run) > 1]
    walking = sum(run[-1][0] - run[0][0] for run in runs if len(run) > 1)
    return IdentifyTrial(seed=seed, errors=np.concatenate(errs) if errs else np.zeros((0, 6)),
                         walking_seconds=float(walking), sim_seconds=float(sim.time),
                         wall_seconds=time.perf_counter() - t0, fell=not ok or sim.fell())


def add_identify_arguments(parser) -> None:
    """Options of ``keizoku identify velocity-error``."""
    from keizoku.world_model.localization.motion_models import VELOCITY_ERROR_PATH

    def positive_int(s: str) -> int:
        v = int(s)
        if v < 1:
            raise ValueError(f"expected a positive integer, got {s}")
        return v

    parser.description = ("Fit the walking velocity-error model (thesis Eqs. 4.7-4.9, Table 4.1) from walks in sim "
                          "scored against ground truth, and write it where LocalizationNode reads it.")
    parser.add_argument("--trials", type=positive_int, default=1,
                        help="walks, one per seed from --seed (default 1: about 50 s of sim time)")
    parser.add_argument("--loops", type=positive_int, default=1,
                        help="2 x 1 m rectangles (four 90 deg turns each) per walk (default 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scene", default="flat")
    parser.add_argument("--window", type=float, default=1.0, help="averaging window [s] (default 1)")
    parser.add_argument("--widen", type=float, default=1.5,
                        help="factor on the fitted sigmas, as the thesis set them wider than its fits (default 1.5)")
    parser.add_argument("--out", default=str(VELOCITY_ERROR_PATH),
                        help=f"parameter file to write (default {VELOCITY_ERROR_PATH})")
    parser.add_argument("--dry-run", action="store_true", help="print the fit, write nothing")
    parser.add_argument("--json", action="store_true", help="print the fit as one JSON object")


def identify_velocity_error_trials(trials: int = 1, loops: int = 1, seed: int = 0, scene: str = "flat",
                                   window: float = 1.0, widen: float = 1.5) -> tuple:
    """Run the identification walks and fit; returns (VelocityError, list of IdentifyTrial)."""
    from keizoku.world_model.localization.motion_models import fit_velocity_error
    from keizoku.world_model.localization.particle_filter import RATE_HZ

    if not window > 0 or not widen > 0:
        raise ValueError(f"--window and --widen must be > 0, got {window:g} and {widen:g}")
    results = [identify_trial(seed + i, scene, loops, window) for i in range(trials)]
    fell = [r.seed for r in results if r.fell]
    if fell:
        raise ValueError(f"the robot fell in the identification walk (seed {', '.join(map(str, fell))}); "
                         f"nothing fitted")
    errors = np.concatenate([r.errors for r in results])
    return fit_velocity_error(errors, window, 1.0 / RATE_HZ, widen), results


def identify_main(args) -> int:
    """``keizoku identify velocity-error``: fit, print next to Table 4.1, write the parameter file."""
    import datetime
    import json

    from keizoku.world_model.localization.motion_models import (
        AXES as AXIS_NAMES, TABLE_4_1_GAIT, load_velocity_error, save_velocity_error)
    from keizoku.world_model.localization.particle_filter import RATE_HZ

    fit, results = identify_velocity_error_trials(args.trials, args.loops, args.seed, args.scene, args.window,
                                                  args.widen)
    n = sum(len(r.errors) for r in results)
    walking = sum(r.walking_seconds for r in results)
    try:
        current = load_velocity_error(args.out)
    except ValueError:
        current = None
    if args.json:
        print(json.dumps({"bias": dict(zip(AXIS_NAMES, fit.bias)), "sigma": dict(zip(AXIS_NAMES, fit.sigma)),
                          "windows": n, "walking_s": walking, "out": None if args.dry_run else args.out}))
    else:
        print(f"velocity error of the gait target (Eq. 4.9), {n} windows of {args.window:g} s over {walking:.0f} s "
              f"of walking ({len(results)} walk(s), scene {args.scene}, seed {args.seed}); sigma per "
              f"{1000.0 / RATE_HZ:g} ms step, widened x{args.widen:g}")
        print(f"{'axis':<6} {'bias':>9} {'sigma':>9}   {'Table 4.1 mu':>12} {'sigma':>7}"
              + (f"   {'file mu':>9} {'sigma':>7}" if current is not None else ""))
        for i, ax in enumerate(AXIS_NAMES):
            unit = "m/s" if i < 3 else "rad/s"
            row = (f"{ax:<6} {fit.bias[i]:>9.4f} {fit.sigma[i]:>9.4f}   {TABLE_4_1_GAIT.bias[i]:>12.4f} "
                   f"{TABLE_4_1_GAIT.sigma[i]:>7.3f}")
            if current is not None:
                row += f"   {current.bias[i]:>9.4f} {current.sigma[i]:>7.3f}"
            print(row + f"  {unit}")
    if args.dry_run:
        if not args.json:
            print("dry run: nothing written")
        return 0
    info = {"tool": "keizoku identify velocity-error", "date": datetime.date.today().isoformat(),
            "scene": args.scene, "seeds": [r.seed for r in results], "loops": args.loops,
            "windows": n, "walking_s": round(walking, 1), "window_s": args.window,
            "step_s": 1.0 / RATE_HZ, "widen": args.widen}
    path = save_velocity_error(fit, args.out, "walk", info)
    if not args.json:
        print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m keizoku.benchmarks.localize [--distance M] [--seed N] [--record FILE.rrd]``.

    The localization benchmark with its options (``keizoku bench localize`` runs the defaults):
    ``--record`` writes the Rerun recording of both trajectories over the two maps.
    """
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m keizoku.benchmarks.localize", description=main.__doc__.splitlines()[0])
    ap.add_argument("--distance", type=float, default=40.0, help="metres to walk (default 40, as the thesis)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--record", metavar="FILE.rrd", help="write the Rerun recording")
    args = ap.parse_args(argv)
    if not args.distance > 0:
        ap.error(f"--distance must be > 0, got {args.distance:g}")
    print(json.dumps(bench_localize(args.distance, args.seed, args.record)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
