"""Recognition trials scored by ground truth, and the walking-vs-standing figure (thesis Table 6.1's form).

:func:`run_recognition` builds the simulated robot with its sensors and the whole-body
controller, and steps, in the runner's order, the controller, the simulator, localization
(``LocalizationNode``), the accumulated map (``MapBuilder``) and the recognisers of
``keizoku.skills.recognition`` on the sensor frames only; the robot stands, or walks a short
plan, optionally looking at a point. Ground truth is read here, for scoring only: each target's
true frame is taken into the map frame through the gait-to-world tie of
``walking.GroundTruthScorer`` (made when the controller has settled, as the runner's scorer is)
and compared with the fused ``targets`` and with every single detection; a target's standing fix
(``StandingCloudBuilder``) is compared with the truth in the gait frame (the controller's measured
base pose tied to the true one at the end).

``pose="truth"`` writes the true base pose (in the map frame) as world ``pose`` instead of
running localization: it isolates a recogniser from localization error, as the map tests do, and
says so in the result. ``pose="gait"`` uses localization's gait-only source (the thesis's
"gait-generator target pose" column).

:func:`bench_recognition` (``keizoku bench recognition`` when the CLI lists it) is Table 6.1's
experiment on the valve: recognise standing, then walk toward the valve recognising; the error
of each detection made while walking minus the standing estimate, mean and standard deviation
per axis, with the fused localization and with the gait-only pose.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from keizoku.benchmarks.walking import GroundTruthScorer, make_robot, step, towards
from keizoku.world_model.estimators import MapBuilder, StandingCloudBuilder
from keizoku.world_model.localization.node import LocalizationConfig, LocalizationNode
from keizoku.world_model.store import WorldModel
from keizoku.world_model.types import PoseEstimate, matrix_to_pose6, pose6_to_matrix

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
DOOR_HALF_THICKNESS = 0.02  # parts.add_door_wall: the lever body sits on the door's mid-plane


def _planar(yaw: float, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = p
    return T


def map_from_world(scorer: GroundTruthScorer) -> np.ndarray:
    """4x4 map <- world of the gait-to-world tie (scoring only)."""
    T_wg = _planar(scorer.dyaw, scorer.mid_w) @ np.linalg.inv(_planar(0.0, scorer.mid_g))
    return np.linalg.inv(T_wg)


def true_targets(sim, T_mw: np.ndarray) -> dict[str, np.ndarray]:
    """The true target frames (4x4, map frame) of the scene's objects, in the recognisers' conventions."""
    gt = sim.ground_truth()
    bodies = gt.body_poses
    obj = sim.scene.objects
    out: dict[str, np.ndarray] = {}

    def frame(x_axis, origin):
        from keizoku.skills.recognition.models import frame_from_x

        return T_mw @ frame_from_x(x_axis, origin)

    if "door_lever" in obj and obj["door_lever"] in bodies:
        p_lever, _ = bodies[obj["door_lever"]]
        p_door, R_door = bodies[obj["door"]]
        push = R_door[:, 0]  # the door frame's x: from its near face to its far face
        root = p_lever - DOOR_HALF_THICKNESS * R_door[:, 0]  # the lever axis on the near face
        out["door"] = frame(push, root)
        out["door_hinge"] = frame(push, np.array([p_door[0], p_door[1], p_lever[2]]))
    if "valve_body" in obj and obj["valve_body"] in bodies:
        p, R = bodies[obj["valve_body"]]
        out["valve"] = frame(-R[:, 2], p)
    if "box" in obj and obj["box"] in bodies:
        p, R = bodies[obj["box"]]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        out["box"] = T_mw @ T
    return out


def target_error(target_id: str, est: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Position error [m] and the error of the target's working direction [deg].

    ``angle_deg``: between the x axes (door push direction, valve axis); for the box, its yaw.
    """
    e = {"position_m": float(np.linalg.norm(est[:3, 3] - truth[:3, 3]))}
    if target_id == "box":
        d = math.atan2(est[1, 0], est[0, 0]) - math.atan2(truth[1, 0], truth[0, 0])
        e["angle_deg"] = abs(math.degrees((d + math.pi) % (2 * math.pi) - math.pi))
    else:
        e["angle_deg"] = math.degrees(math.acos(max(-1.0, min(1.0, float(est[:3, 0] @ truth[:3, 0])))))
    e["xyz_m"] = (est[:3, 3] - truth[:3, 3]).tolist()
    return e


@dataclass
class RecognitionTrial:
    """What a trial saw: fused targets, single detections, their errors against ground truth."""

    scene: str
    seed: int
    pose_source: str
    world: WorldModel
    recognisers: list
    truth: dict[str, np.ndarray]
    errors: dict[str, dict[str, float]]  # fused target id -> error at the end
    #: target id -> error of its standing fix (gait frame) at the end, for targets that have one
    standing_errors: dict[str, dict[str, float]] = field(default_factory=dict)
    detections: list[tuple[float, str, np.ndarray, bool]] = field(default_factory=list)  # (t, id, T, walking)
    fell: bool = False
    sim_seconds: float = 0.0
    cpu_seconds: float = 0.0
    recognition_cpu_s: dict[str, float] = field(default_factory=dict)

    def targets(self) -> dict:
        return dict(self.world.value("targets") or {})


def run_recognition(scene: str, seed: int = 0, walk: Sequence[float] | None = None, look: Sequence[float] | None = None,
                    stand_s: float = 3.0, settle_s: float = 2.0, after_walk_s: float = 0.5,
                    kinds: Sequence[str] | None = None,
                    pose: str = "fused", max_walk_s: float = 20.0) -> RecognitionTrial:
    """Stand (and walk ``walk`` = (dx, dy, dyaw) after ``stand_s``) while recognising; score at the end.

    Args:
        scene: scene name.
        seed: scene and sensor seed.
        walk: a short walk after standing (footsteps from ``walking.towards``), or None.
        look: a point (gait frame) for the head camera to look at from the start, or None.
        stand_s: seconds of standing after the controller settled.
        settle_s: seconds for the controller to settle into its stance.
        after_walk_s: seconds of standing after the walk ends.
        kinds: recognisers to run (default: all).
        pose: "fused" (localization), "gait" (its gait-only source) or "truth" (ground truth,
            isolating recognition from localization).
    """
    from keizoku.skills.recognition import recognition_estimators

    if pose not in ("fused", "gait", "truth"):
        raise ValueError(f"pose must be fused, gait or truth, not {pose!r}")
    t_cpu = time.process_time()
    sim, wbc = make_robot(scene, seed, sensors=True)
    world = WorldModel()
    loc = LocalizationNode(sim.joint_names, LocalizationConfig(seed=seed)) if pose != "truth" else None
    loc_world = WorldModel() if pose == "gait" else world
    builder = MapBuilder()
    standing = StandingCloudBuilder()
    recs = recognition_estimators(kinds)
    due = [0.0] * len(recs)
    cpu = {r.name: 0.0 for r in recs}
    detections: list[tuple[float, str, np.ndarray, bool]] = []
    counts: dict[str, int] = {}
    state = {"T_mw": None, "walking": False}

    def on_tick() -> None:
        frame = sim.read()
        status = wbc.status
        if pose == "truth":
            if state["T_mw"] is None:
                return
            gt = sim.ground_truth()
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = gt.base_rotation, gt.base_position
            world.write("pose", PoseEstimate.from_matrix(state["T_mw"] @ T, np.diag([1e-6] * 6), source="ground_truth",
                                                         stamp=frame.stamp), frame.stamp)
        else:
            loc.update(frame, status, loc_world)
            if pose == "gait":
                src = loc_world.value("pose_sources") or {}
                if "gait" in src:
                    world.write("pose", src["gait"], frame.stamp)
        builder.update(frame, status, world)
        standing.update(frame, status, world)
        for i, r in enumerate(recs):
            if frame.stamp + 1e-9 >= due[i]:
                due[i] = frame.stamp + r.period
                t0 = time.process_time()
                r.update(frame, status, world)
                cpu[r.name] += time.process_time() - t0
                for tid, tr in _tracks_of([r]).items():
                    if tr.count != counts.get(tid, 0) and tr.detections:
                        counts[tid] = tr.count
                        detections.append((frame.stamp, tid, pose6_to_matrix(tr.detections[-1][1]), state["walking"]))

    ok = step(sim, wbc, settle_s, on_tick if pose != "truth" else None)
    scorer = GroundTruthScorer(sim, wbc)  # scoring only
    state["T_mw"] = map_from_world(scorer)
    if look is not None:
        wbc.look_at(np.asarray(look, dtype=float))
    ok = ok and step(sim, wbc, stand_s, on_tick)
    if walk is not None and ok:
        wbc.walk(towards(*walk)(*wbc.gait.standing_feet()))
        state["walking"] = True
        elapsed = 0.0
        while ok and wbc.gait.walking and elapsed < max_walk_s:
            ok = step(sim, wbc, 0.25, on_tick)
            elapsed += 0.25
        state["walking"] = False
        ok = ok and step(sim, wbc, after_walk_s, on_tick)
    truth = true_targets(sim, state["T_mw"])
    errors, standing_errors = {}, {}
    gt = sim.ground_truth()
    T_wb = np.eye(4)
    T_wb[:3, :3], T_wb[:3, 3] = gt.base_rotation, gt.base_position
    truth_gait = true_targets(sim, StandingCloudBuilder.base_pose(wbc.status) @ np.linalg.inv(T_wb))
    for tid, tgt in (world.value("targets") or {}).items():
        if tid in truth:
            errors[tid] = target_error(tid, tgt.matrix(), truth[tid])
            if tgt.standing is not None:
                standing_errors[tid] = target_error(tid, tgt.standing.matrix(), truth_gait[tid])
    return RecognitionTrial(scene=scene, seed=seed, pose_source=pose, world=world, recognisers=recs, truth=truth,
                            errors=errors, standing_errors=standing_errors, detections=detections, fell=not ok or sim.fell(), sim_seconds=sim.time,
                            cpu_seconds=time.process_time() - t_cpu, recognition_cpu_s=cpu)


def _tracks_of(recs) -> dict:
    out = {}
    for r in recs:
        if hasattr(r, "tracks"):
            out.update(r.tracks)
        elif hasattr(r, "track"):
            out[r.track.id] = r.track
    return out


def walking_minus_standing(trial: RecognitionTrial, target_id: str) -> np.ndarray:
    """(n, 6) x y z roll pitch yaw of each detection made while walking minus the standing estimate
    (the mean of the detections before the walk), as in Table 6.1."""
    stand = [T for t, tid, T, w in trial.detections if tid == target_id and not w]
    moving = [T for t, tid, T, w in trial.detections if tid == target_id and w]
    if not stand or not moving:
        return np.zeros((0, 6))
    P = np.stack([matrix_to_pose6(T) for T in stand])
    ref = np.r_[P[:, :3].mean(0), np.arctan2(np.sin(P[:, 3:]).mean(0), np.cos(P[:, 3:]).mean(0))]
    D = np.stack([matrix_to_pose6(T) for T in moving]) - ref
    D[:, 3:] = (D[:, 3:] + math.pi) % (2 * math.pi) - math.pi
    return D


def bench_recognition(seeds: Sequence[int] = (0, 1), walk: Sequence[float] = (1.2, 0.0, 0.0)) -> dict[str, Any]:
    """Valve detected while walking minus standing, per axis (mean, std), fused vs gait-only pose.

    Also the fused valve target's final error against ground truth. Each seed: stand 3 s in the
    ``valve`` scene recognising, then walk ``walk`` toward the valve recognising every second.
    """
    out: dict[str, Any] = {"scene": "valve", "seeds": list(seeds), "walk": list(walk)}
    for pose in ("fused", "gait"):
        rows, finals, cpu, n_det = [], [], 0.0, 0
        for seed in seeds:
            tr = run_recognition("valve", seed, walk=walk, stand_s=3.0, kinds=("valve",), pose=pose)
            D = walking_minus_standing(tr, "valve")
            rows.append(D)
            n_det += len(D)
            if "valve" in tr.errors:
                finals.append(tr.errors["valve"])
            cpu += tr.cpu_seconds
        D = np.concatenate(rows) if rows else np.zeros((0, 6))
        out[pose] = {
            "walking_detections": int(n_det),
            "mean": {a: float(D[:, i].mean()) if len(D) else None for i, a in enumerate(AXES)},
            "std": {a: float(D[:, i].std()) if len(D) else None for i, a in enumerate(AXES)},
            "final_error": finals,
            "cpu_seconds": cpu,
        }
    return out
