"""The Rerun recording of a mission (``keizoku run --record FILE.rrd``), on the sim-time timeline.

It shows what the *robot* believes, never the simulator's truth. Frames (REP-103): ``world`` is
the map frame; two child entities carry the world model's transforms, so everything drawn under
them lands in the map frame as the robot believes it at that moment:

* ``world/odom``: map <- odometry origin (world key ``odom_correction``, the 2-D SLAM's correction;
  identity before it exists). The accumulated map and the raw pose sources gait, vo and pf live in
  the odometry-origin frame and are logged under it;
* ``world/gait``: map <- the controller's gait frame (the inverse of ``SkillContext.gait_from_map``:
  the fused pose against the commanded base pose). The robot and the footsteps are planned there.

What is recorded:

* the robot from its model geometry (``keizoku.recording.Recorder``), placed by Pinocchio forward
  kinematics on the *measured* joints (encoders) with the controller's commanded base pose, under
  ``world/gait`` - 25 Hz;
* the planned footsteps still to come, and the ones already landed (as planned), under ``world/gait``;
* each hand's planned palm path (waypoints), when it changes: ``world/gait/hand_paths/{side}``, or
  under the robot's base link for base-frame targets;
* the stance goals of recognise-and-approach subtrees (map frame);
* the fused pose (``world/pose``: heading arrow and its 2-sigma position ellipsoid, map frame) and the
  raw sources of ``pose_sources`` (``world/odom/pose_sources/{gait,vo,pf}`` in the odometry frame,
  ``world/pose_sources/pf_slam`` in the map frame), each with its trajectory - 5 Hz, trajectories 1 Hz;
* recognised targets (world key ``targets``, map frame): ``world/targets/{id}`` with its pose, label
  and 2-sigma ellipsoid, when the entry changes (at most 5 Hz);
* the accumulated cloud (``world/odom/map/cloud``, decimated to ``MAX_CLOUD_POINTS``) and the
  heightmap (``world/odom/map/heightmap``, filled heights on a ``HEIGHTMAP_STRIDE`` cell grid) every
  ``MAP_PERIOD_S`` of sim time when the map changed;
* the tree: a text document of every node's *real* last status each tree tick (recorded by the
  ``TreeTicker`` as each node returned, so a status a parent later invalidated still shows: py_trees
  #132/#331), and a text log line per status change;
* time series: stop time, the speed scale, joint temperatures (when ``joint_temperature`` exists);
* the ``keizoku`` log records (``logging``), as a text log.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import rerun as rr

from keizoku.executive.common import Status
from keizoku.executive.recognition import RecogniseWhileMoving, StopAndRecognise
from keizoku.recording import Recorder
from keizoku.robot.description import JOINT_NAMES, LINKS, URDF_PATH
from keizoku.skills.base import joint_temperatures, planar_pose
from keizoku.world_model.types import PoseEstimate, Target

ROBOT_PERIOD_S = 0.04
POSE_PERIOD_S = 0.2  # pose, its covariance, the raw sources, targets
TRAJECTORY_PERIOD_S = 1.0
MAP_PERIOD_S = 3.0  # the cloud and the heightmap (each snapshot costs its points)
MAX_CLOUD_POINTS = 40000
HEIGHTMAP_STRIDE = 3  # cells: 6 cm at the 2 cm heightmap
SOURCE_COLORS = {"gait": [255, 140, 30], "vo": [80, 200, 80], "pf": [150, 110, 255], "pf_slam": [40, 160, 255]}
ODOM_SOURCES = ("gait", "vo", "pf")  # in the odometry-origin frame; pf_slam is in the map frame
_LEVEL = {Status.FAILURE: "WARN", Status.SUCCESS: "INFO", Status.RUNNING: "DEBUG", Status.INVALID: "TRACE"}


class _LogForwarder(logging.Handler):
    def __init__(self, recorder: "MissionRecorder"):
        super().__init__(level=logging.INFO)
        self.recorder = recorder

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.recorder.rec.log("log", rr.TextLog(f"{record.name}: {record.getMessage()}",
                                                    level=record.levelname.replace("WARNING", "WARN")))
        except Exception:  # noqa: BLE001 - a recording must never break the run
            pass


class MissionRecorder:
    """Records one ``Runner`` to an .rrd file."""

    def __init__(self, path: str | Path, runner: Any):
        self.runner = runner
        self.rec = Recorder(path, application_id="keizoku_run")
        self.model = pin.buildModelFromUrdf(str(URDF_PATH), pin.JointModelFreeFlyer())
        self.data = self.model.createData()
        self._qidx = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in JOINT_NAMES])
        self._frames = {link.name: self.model.getFrameId(link.name) for link in LINKS
                        if self.model.existFrame(link.name)}
        self._q = pin.neutral(self.model)
        self._next = 0.0
        self._next_pose = 0.0
        self._next_trajectory = 0.0
        self._next_map = 0.0
        self._map_version = -1
        self._targets_version = -1
        self._targets_logged: set[str] = set()
        self._odom_logged: np.ndarray | None = None
        self._paths: dict[str, list] = {}
        self._hand_motions: dict[str, Any] = {"left": None, "right": None}
        self._boards = [n.board for n in runner.tree.nodes if isinstance(n, (RecogniseWhileMoving, StopAndRecognise))]
        runner.tree.on_change.append(self._on_change)
        runner.on_tree_tick.append(self._on_tree_tick)
        self._handler = _LogForwarder(self)
        logging.getLogger("keizoku").addHandler(self._handler)
        self.rec.set_time(runner.now)
        self.rec.log("mission", rr.TextDocument(f"# {runner.mission.name}\n\n{runner.mission.description}\n\n"
                                                f"scene {runner.scene}, seed {runner.seed}, style {runner.style.value}",
                                                media_type=rr.MediaType.MARKDOWN), static=True)

    # --- hooks -------------------------------------------------------------------------------------
    def _on_change(self, now: float, node: Any, old: Status, new: Status) -> None:
        self.rec.set_time(now)
        why = getattr(node, "reason", "") or node.feedback_message
        self.rec.log("tree/events", rr.TextLog(f"{node.name}: {old.value} -> {new.value}"
                                               + (f" ({why})" if why and new is not Status.RUNNING else ""),
                                               level=_LEVEL[new]))

    def _on_tree_tick(self, runner: Any) -> None:
        self.rec.set_time(runner.now)
        self.rec.log("tree/status", rr.TextDocument(runner.tree.render()))
        self.rec.log("metrics/stop_time_s", rr.Scalars([runner.stop_time_s]))
        self.rec.log("metrics/speed_scale", rr.Scalars([runner.context.speed_scale]))
        got = joint_temperatures(runner.world.value("joint_temperature"))
        if got is not None:
            names, T = got
            for i, t in enumerate(T):
                label = names[i] if names is not None else f"joint_{i}"
                self.rec.log(f"thermal/{label}", rr.Scalars([float(t)]))

    # --- per control tick ------------------------------------------------------------------------
    def update(self, now: float, force: bool = False) -> None:
        if not force and now + 1e-9 < self._next:
            return
        self._next = now + ROBOT_PERIOD_S
        self.rec.set_time(now)
        r = self.runner
        status = r.status
        if status is None:
            return
        q = self._q
        T = np.asarray(status.target_base_pose)
        q[:3] = T[:3, 3]
        q[3:7] = pin.Quaternion(T[:3, :3]).coeffs()  # xyzw
        q[self._qidx] = r.backend.read().q  # the encoders (measured joints)
        pin.framesForwardKinematics(self.model, self.data, q)
        poses = {name: (self.data.oMf[fid].translation.copy(), self.data.oMf[fid].rotation.copy())
                 for name, fid in self._frames.items()}
        snap = r.world.snapshot()
        self._log_frames(snap)
        self.rec.log_robot(poses, root="world/gait/robot")
        self._log_footsteps()
        self._log_hand_paths()
        if force or now + 1e-9 >= self._next_pose:
            self._next_pose = now + POSE_PERIOD_S
            self._log_pose(snap, now, force)
            self._log_targets(snap)
        if force or now + 1e-9 >= self._next_map:
            self._next_map = now + MAP_PERIOD_S
            self._log_map(snap)
        for i, board in enumerate(self._boards):
            g = board.stance_goal.value
            if g is not None:
                self.rec.log(f"world/stance_goal/{i}", rr.Arrows3D(origins=[[g[0], g[1], 0.01]],
                                                                   vectors=[[0.3 * np.cos(g[2]), 0.3 * np.sin(g[2]), 0]],
                                                                   colors=[[240, 200, 40]]))

    # --- frames, pose, targets, map ----------------------------------------------------------------
    def _log_frames(self, snap: Any) -> None:
        corr = snap.value("odom_correction")
        T_map_odom = np.eye(4) if corr is None else np.asarray(corr, dtype=float)
        if self._odom_logged is None or not np.array_equal(T_map_odom, self._odom_logged):
            self._odom_logged = T_map_odom.copy()
            self.rec.log("world/odom", rr.Transform3D(translation=T_map_odom[:3, 3], mat3x3=T_map_odom[:3, :3]))
        T_map_gait = np.linalg.inv(self.runner.context.gait_from_map(snap))
        self.rec.log("world/gait", rr.Transform3D(translation=T_map_gait[:3, 3], mat3x3=T_map_gait[:3, :3]))

    def _log_pose(self, snap: Any, now: float, force: bool) -> None:
        est = snap.value("pose")
        if est is None:
            return
        if isinstance(est, PoseEstimate):
            T = est.matrix()
            self.rec.log("world/pose", rr.Arrows3D(origins=[T[:3, 3]], vectors=[0.4 * T[:3, 0]],
                                                   colors=[[60, 160, 255]], labels=[f"{est.source} ({est.mode})"]))
            self.rec.log("world/pose/covariance", _ellipsoid(T[:3, 3], est.cov[:3, :3], [60, 160, 255, 90]))
            self.rec.log("metrics/pose_sigma_xy_m", rr.Scalars([float(np.sqrt(max(est.cov[0, 0] + est.cov[1, 1], 0.0)))]))
        else:  # a writer other than LocalizationNode: the heading only
            g = planar_pose(est)
            if g is None:
                return
            self.rec.log("world/pose", rr.Arrows3D(origins=[[g[0], g[1], 0.02]],
                                                   vectors=[[0.4 * np.cos(g[2]), 0.4 * np.sin(g[2]), 0]],
                                                   colors=[[60, 160, 255]]))
        sources = snap.value("pose_sources") or {}
        log_paths = force or now + 1e-9 >= self._next_trajectory
        if log_paths:
            self._next_trajectory = now + TRAJECTORY_PERIOD_S
        for name, src in sources.items():
            if not isinstance(src, PoseEstimate):
                continue
            root = f"world/odom/pose_sources/{name}" if name in ODOM_SOURCES else f"world/pose_sources/{name}"
            T = src.matrix()
            color = SOURCE_COLORS.get(name, [200, 200, 200])
            self.rec.log(root, rr.Arrows3D(origins=[T[:3, 3]], vectors=[0.3 * T[:3, 0]], colors=[color]))
            path = self._paths.setdefault(root, [])
            path.append(T[:3, 3].copy())
            if log_paths and len(path) >= 2:
                self.rec.log(f"{root}/trajectory", rr.LineStrips3D([np.array(path)], colors=[color], radii=0.008))

    def _log_targets(self, snap: Any) -> None:
        entry = snap.get("targets")
        if entry is None or entry.version == self._targets_version:
            return
        self._targets_version = entry.version
        targets = entry.value if isinstance(entry.value, Mapping) else {}
        for tid, tgt in targets.items():
            if not isinstance(tgt, Target):
                continue
            T = tgt.matrix()
            base = f"world/targets/{tid}"
            self.rec.log(base, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            self.rec.log(f"{base}/frame", rr.Arrows3D(origins=[[0, 0, 0]] * 3, vectors=np.eye(3) * 0.2,
                                                      colors=[[255, 0, 0], [0, 255, 0], [0, 0, 255]],
                                                      labels=[f"{tid} ({tgt.type}, seen {tgt.detections}x, "
                                                              f"t {tgt.last_seen:.1f} s)", "", ""]))
            # the covariance is in the map frame: drawn beside the target's frame, not under it
            self.rec.log(f"world/target_covariance/{tid}", _ellipsoid(T[:3, 3], tgt.cov[:3, :3], [255, 220, 60, 90]))
        for gone in self._targets_logged - set(targets):
            self.rec.log(f"world/targets/{gone}", rr.Clear(recursive=True))
            self.rec.log(f"world/target_covariance/{gone}", rr.Clear(recursive=True))
        self._targets_logged = set(targets)

    def _log_map(self, snap: Any) -> None:
        entry = snap.get("map")  # by version: a map's stamp does not move back after a resume
        if entry is None or entry.version == self._map_version or not hasattr(entry.value, "points"):
            return
        self._map_version = entry.version
        m = entry.value
        pts = np.asarray(m.points())
        if len(pts):
            stride = max(1, -(-len(pts) // MAX_CLOUD_POINTS))
            self.rec.log("world/odom/map/cloud", rr.Points3D(pts[::stride], colors=_height_colors(pts[::stride, 2]),
                                                             radii=0.01))
        hm = getattr(m, "heightmap", None)
        if hm is not None:
            h = np.asarray(hm.height)[::HEIGHTMAP_STRIDE, ::HEIGHTMAP_STRIDE]
            xs, ys = hm.cell_centres()
            X, Y = np.meshgrid(xs[::HEIGHTMAP_STRIDE], ys[::HEIGHTMAP_STRIDE])
            ok = np.isfinite(h)
            if ok.any():
                cells = np.stack([X[ok], Y[ok], h[ok]], axis=1)
                self.rec.log("world/odom/map/heightmap", rr.Points3D(
                    cells, colors=_height_colors(cells[:, 2]), radii=0.5 * HEIGHTMAP_STRIDE * hm.resolution))

    def _log_hand_paths(self) -> None:
        """Each hand's planned palm path (its waypoints), logged when the plan changes: under
        ``world/gait`` for gait-frame targets, under the robot's base link for base-frame ones."""
        hands = getattr(self.runner.controller, "hands", None)
        motions = getattr(hands, "motions", None)
        if motions is None:
            return
        for side in ("left", "right"):
            m = motions.get(side)
            if m is self._hand_motions[side]:
                continue
            old = self._hand_motions[side]
            self._hand_motions[side] = m
            for root in ("world/gait/hand_paths", "world/gait/robot/base_link/hand_paths"):
                if old is not None or m is not None:
                    self.rec.log(f"{root}/{side}", rr.Clear(recursive=True))
            if m is None:
                continue
            root = "world/gait/robot/base_link/hand_paths" if m.frame == "base" else "world/gait/hand_paths"
            pts = np.array([np.asarray(T)[:3, 3] for T in m.waypoints])
            self.rec.log(f"{root}/{side}", rr.LineStrips3D([pts], colors=[[255, 80, 200]], radii=0.006))
            self.rec.log(f"{root}/{side}/waypoints", rr.Points3D(pts[1:], colors=[[255, 80, 200]], radii=0.015))

    def _log_footsteps(self) -> None:
        gait = self.runner.controller.gait
        for entity, steps, color in (("world/gait/footsteps/planned", gait.remaining_footsteps(), [80, 200, 255, 160]),
                                     ("world/gait/footsteps/landed", gait.landed[-6:], [160, 160, 160, 120])):
            if not steps:
                self.rec.log(entity, rr.Clear(recursive=False))
                continue
            self.rec.log(entity, rr.Boxes3D(
                centers=[[f.x, f.y, f.z + 0.005] for f in steps], half_sizes=[[0.125, 0.07, 0.005]] * len(steps),
                rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], angle=float(f.yaw)) for f in steps],
                colors=[color] * len(steps)))

    def close(self) -> None:
        logging.getLogger("keizoku").removeHandler(self._handler)
        self.rec.close()


def _ellipsoid(centre: np.ndarray, cov: np.ndarray, color: list[int], sigmas: float = 2.0) -> Any:
    """A ``sigmas``-sigma ellipsoid of a 3x3 position covariance (principal axes)."""
    w, V = np.linalg.eigh(0.5 * (np.asarray(cov, dtype=float) + np.asarray(cov, dtype=float).T))
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    half = sigmas * np.sqrt(np.clip(w, 1e-8, None))
    return rr.Ellipsoids3D(centers=[centre], half_sizes=[half], quaternions=[pin.Quaternion(V).coeffs()],
                           colors=[color], fill_mode="solid")


def _height_colors(z: np.ndarray, lo: float = -0.1, hi: float = 2.6) -> np.ndarray:
    """uint8 RGB by height (blue low, red high)."""
    t = np.clip((np.asarray(z, dtype=float) - lo) / (hi - lo), 0.0, 1.0)
    return (np.stack([t, 1.0 - np.abs(2 * t - 1), 1.0 - t], axis=1) * 255).astype(np.uint8)
