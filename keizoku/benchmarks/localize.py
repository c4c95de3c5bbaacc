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

    def summary(self, source: str) -> dict | None:
        e = self.errors.get(source)
        if e is None or len(e) == 0:
            return None
        return {"mean_abs": {k: float(np.mean(np.abs(e[:, i]))) for k, i in AXES.items()},
                "final": {k: float(e[-1, i]) for k, i in AXES.items()},
                "max_abs": {k: float(np.max(np.abs(e[:, i]))) for k, i in AXES.items()}}


def run_localization(segments, seed: int = 0, scene: str = "room", lidar: bool = True, camera: bool = True,
                     config: LocalizationConfig | None = None, settle_s: float = SETTLE_S,
                     pause_s: float = 0.5, sim=None) -> TrialResult:
    """Walk ``segments`` (``loop_segments``) with the controller while localizing; score by ground truth."""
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

    def on_tick() -> None:
        node.update(sim.read(), wbc.status, world)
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
    distance = float(sum(abs(s[0]) + abs(s[1]) for s in segments))
    return TrialResult(stamps=np.array(stamps), errors={k: np.array(v) for k, v in errs.items() if v},
                       distance_m=distance, node=node, fell=not ok or sim.fell(), wall_seconds=wall,
                       sim_seconds=sim.time, vo_status=status)


def bench_localize(distance: float = 40.0, seed: int = 0) -> dict:
    """``keizoku bench localize``: walk ``distance`` metres of the room loop; Table 4.3's figures."""
    res = run_localization(loop_segments(distance), seed=seed)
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
        "vo_feedbacks": len(node.feedbacks),
        "slam_matches": int(node.matcher.updates),
        "n_particles": node.config.n_particles,
        "seed": seed,
    }
    if sources["vo"] is not None:
        f = sources["vo"]["final"]
        out["vo_final_drift_percent"] = 100.0 * math.hypot(f["x"], f["y"]) / max(res.distance_m, 1e-9)
    if sources["pf_slam"] is None:
        out["pf_slam_missing"] = "SLAM not run (no lidar)"
    return out
