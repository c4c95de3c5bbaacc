"""The recognisers as world-model estimators: run repeatedly while the robot moves, fuse, write ``targets``.

* :class:`DoorRecogniser` and :class:`ValveRecogniser` run every ``period`` (1 s) on the newest
  accumulated map (world ``map``, odometry-origin frame), from the robot's position in that
  frame, and place their detections in the map frame with world ``odom_correction`` (map <-
  odometry origin, the 2-D SLAM's correction; identity before it exists).
* :class:`BoxRecogniser` runs on head-camera images at ``rate_hz`` (3 Hz): it is called every
  control tick (``period = 0``: images arrive in whichever frame completes them) and does
  nothing until an image is due. While it tracks the box (seen within ``track_s``) it searches
  only the window around the box's predicted image; otherwise the whole image, at ``search_hz``
  (1 Hz: a whole-image corner search of a frame without a board costs up to 0.1 s). The camera
  pose is the world's fused ``pose`` (map <- base; the controller's commanded base pose before
  localization writes one: the map frame is then the gait frame) times ``base <- head_camera_optical`` from Pinocchio forward kinematics on the
  frame's measured joints (as visual odometry does, Eq. 4.1). While world ``carried_object``
  is set the box is in the robot's hands and is not re-recognised.

:class:`ValveRecogniser` also searches world ``standing_cloud`` (the lidar revolutions since the
feet last moved, in the controller's gait frame, placed without localization) when the robot is
within ``standing_range`` of the valve target, and attaches what it finds there to the target as
its ``standing`` fix (:class:`~keizoku.world_model.types.StandingFix`; gated against the map target,
fused over the standing period): where the wheel is relative to the feet, for the grasp.

Each keeps one :class:`~keizoku.skills.recognition.fusion.TargetTrack` per target id and writes
the fused ``Target`` (pose, covariance, last seen = the data's stamp, detection count) into the
world's ``targets`` mapping (read, replace its own ids, write back; the package's writers share a
lock so two recognisers in worker threads do not lose each other's update). Cloud recognisers are
``worker = True``: the runner runs them in its worker thread in real-time mode. Nothing here reads
the simulator.

A recogniser whose object is being moved by a skill (the door while ``open_door`` swings it; the
map keeps the closed door's voxels beside the opening one's) can be paused with ``enabled =
False``; the fused target then stays as it was. The door recogniser does so by itself (``frozen_at``)
once a hand reports ``holding`` within ``hold_radius`` of the door target: measured in
``door_valve`` seed 0, the door target drifted from 1.3 cm to 3.7 cm and 2.3 deg of error while the
door swung open when it kept updating. A few outlying detections are held back by the
track's gate; ``reset_after`` (3) consistent ones replace it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from keizoku.robot_io import SensorFrame
from keizoku.skills.recognition.box import BoxParams, detect_box
from keizoku.skills.recognition.door import DoorParams, detect_door
from keizoku.skills.recognition.fusion import TargetMap, TargetTrack
from keizoku.skills.recognition.valve import ValveParams, detect_valve
from keizoku.world_model.estimator import ControlInput, Estimator
from keizoku.world_model.store import WorldModel
from keizoku.world_model.types import PoseEstimate, StandingCloud, StandingFix, matrix_to_pose6

log = logging.getLogger(__name__)
_WRITE_LOCK = threading.Lock()


def write_targets(world: WorldModel, targets: Mapping[str, Any], stamp: float) -> None:
    """Add or replace ``targets`` (id -> Target) in world ``targets``, keeping the other ids."""
    with _WRITE_LOCK:
        old = world.value("targets")
        merged = dict(old) if isinstance(old, Mapping) else {}
        merged.update(targets)
        world.write("targets", TargetMap(merged), stamp)


def map_from_base(world: WorldModel, control: ControlInput | None) -> tuple[np.ndarray, np.ndarray] | None:
    """(4x4 map <- base_link, 6x6 covariance): the fused ``pose``, else the controller's commanded pose."""
    est = world.value("pose")
    if isinstance(est, PoseEstimate):
        return est.matrix(), np.asarray(est.cov)
    T = getattr(control, "target_base_pose", None) if control is not None else None
    if T is not None:
        return np.asarray(T, dtype=float), np.diag([0.05 ** 2] * 3 + [0.02 ** 2] * 3)
    return None


def _map_from_odom(world: WorldModel) -> np.ndarray:
    corr = world.value("odom_correction")
    return np.eye(4) if corr is None else np.asarray(corr, dtype=float)


def _rotate_cov(R: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Covariance of a pose after rotating its frame by R (yaw-only corrections: angles keep theirs)."""
    out = np.array(cov, dtype=float)
    out[:3, :3] = R @ out[:3, :3] @ R.T
    return out


class _Timing:
    def __init__(self):
        self.runs = 0
        self.detections = 0
        self.seconds: list[float] = []


@dataclass(frozen=True)
class SearchRegion:
    """Where the mission expects a target: a vertical cylinder in the ``map`` frame.

    The thesis's operator and task description say roughly where the valve and the door are
    ("the valve on the far wall"); searching the whole accumulated map instead lets a ring-like
    clutter win: door_valve seed 0 took a wall corner 10 m from the valve for it (r = 0.204 m)
    and planned a stance into the wall. Only points within ``radius`` of ``centre`` (horizontal
    distance) are given to the detector.
    """

    centre: tuple[float, float]  # x, y [m], map frame
    radius: float  # [m]

    def __post_init__(self):
        c = tuple(float(v) for v in self.centre)
        if len(c) != 2 or not all(math.isfinite(v) for v in c):
            raise ValueError(f"search region centre must be finite (x, y), got {self.centre!r}")
        if not (math.isfinite(self.radius) and self.radius > 0.0):
            raise ValueError(f"search region radius must be positive, got {self.radius!r}")
        object.__setattr__(self, "centre", c)
        object.__setattr__(self, "radius", float(self.radius))

    @classmethod
    def of(cls, spec: Any) -> "SearchRegion":
        """From a ``SearchRegion`` or ``((x, y[, z]), radius)``; a one-line ``ValueError`` otherwise."""
        if isinstance(spec, SearchRegion):
            return spec
        try:
            centre, radius = spec
            return cls(tuple(centre)[:2], float(radius))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"a search region is ((x, y), radius) in metres, got {spec!r}: {exc}") from None

    def select(self, points: np.ndarray, T_map_odom: np.ndarray) -> np.ndarray:
        """The rows of ``points`` (n, 3; odometry frame) inside the region."""
        c = np.linalg.inv(T_map_odom) @ np.array([*self.centre, 0.0, 1.0])
        d = np.hypot(points[:, 0] - c[0], points[:, 1] - c[1])
        return points[d <= self.radius]


class _CloudRecogniser(Estimator):
    """Common part of the cloud recognisers: newest map, viewpoint, odom -> map, fusion, write."""

    period = 1.0
    worker = True
    ids: tuple[str, ...] = ()
    #: Detections fused: few, because each runs on the whole accumulated map, so the newest has
    #: seen the most (the early, sparse maps' detections should not hold the estimate back).
    window = 5
    #: Only voxels observed in the last ``recent_s`` seconds are searched (None: all of them).
    recent_s: float | None = None
    #: Also detect on world ``standing_cloud`` within this horizontal distance of the robot [m],
    #: giving the target a ``standing`` fix in the gait frame (None: no standing fix).
    standing_range: float | None = None
    #: A standing detection farther than this from the map target (through the current pose) is
    #: not taken for the same object [m].
    standing_gate: float = 0.20

    def __init__(self, period: float | None = None):
        if period is not None:
            self.period = float(period)
        self.enabled = True  # a skill that moves the object (open_door) may switch it off
        self._map_stamp = -math.inf
        self.tracks: dict[str, TargetTrack] = {}
        self.timing = _Timing()
        self.last_detection: Any = None
        self.last_error: str | None = None
        self.region: SearchRegion | None = None  # None: the whole map
        self.standing_tracks: dict[str, TargetTrack] = {}  # id -> this standing period's detections
        self.fixes: dict[str, StandingFix] = {}
        self._standing_stamp = -math.inf
        self.last_standing_detection: Any = None

    def _detect(self, points: np.ndarray,
                viewpoint: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray, str]] | None:
        """id -> (T_odom_target, cov, type) of one detection, or None."""
        raise NotImplementedError

    def update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        if not self.enabled:
            return
        self._update_map(control, world)
        if self.standing_range is not None:
            self._update_standing(control, world)

    def _published(self, tid: str) -> Any:
        """The track's fused target with this recogniser's standing fix of it, if any."""
        tgt = self.tracks[tid].target() if tid in self.tracks else None
        fix = self.fixes.get(tid)
        return tgt if tgt is None or fix is None else dataclasses.replace(tgt, standing=fix)

    def _update_standing(self, control: ControlInput | None, world: WorldModel) -> None:
        """Detect on the standing cloud (gait frame) and attach the result to the map target."""
        sc = world.value("standing_cloud")
        if not isinstance(sc, StandingCloud) or not sc.stamp > self._standing_stamp:
            return
        self._standing_stamp = sc.stamp
        base = map_from_base(world, control)
        near = [t for t in (tr.target() for tr in self.tracks.values()) if t is not None and base is not None
                and math.dist(t.pose[:2], base[0][:2, 3]) <= self.standing_range]
        if not near:
            return  # nothing recognised on the map within reach: nothing to say which object is the target
        vp = sc.base_pose[:3, 3]
        pts = sc.points[np.hypot(sc.points[:, 0] - vp[0], sc.points[:, 1] - vp[1]) <= self.standing_range]
        kept = self.last_detection  # last_detection stays the map's
        try:
            found = self._detect(pts, vp)
        except ValueError:
            return
        finally:
            self.last_standing_detection, self.last_detection = self.last_detection, kept
        if not found:
            return
        T_map_gait = base[0] @ np.linalg.inv(sc.base_pose)
        out = {}
        for tid, (T, cov, typ) in found.items():
            ref = self.tracks.get(tid)
            ref = ref.target() if ref is not None else None
            if ref is None or np.linalg.norm((T_map_gait @ T)[:3, 3] - ref.pose[:3]) > self.standing_gate:
                continue
            track = self.standing_tracks.get(tid)
            old = self.fixes.get(tid)
            if track is None or old is None or old.since != sc.since:
                track = self.standing_tracks[tid] = TargetTrack(tid, typ, window=self.window)
            track.add(sc.stamp, matrix_to_pose6(T), cov)
            fused = track.target()
            self.fixes[tid] = StandingFix(pose=fused.pose, cov=fused.cov, since=sc.since, stamp=sc.stamp,
                                          detections=fused.detections)
            out[tid] = self._published(tid)
        if out:
            write_targets(world, out, sc.stamp)

    def _update_map(self, control: ControlInput | None, world: WorldModel) -> None:
        m = world.value("map")
        if m is None or not m.stamp > self._map_stamp:
            return
        self._map_stamp = m.stamp
        base = map_from_base(world, control)
        if base is None:
            return
        T_mo = _map_from_odom(world)
        vp = (np.linalg.inv(T_mo) @ base[0])[:3, 3]
        t0 = time.process_time()
        points = m.points() if self.recent_s is None else m.points_seen_since(m.stamp - self.recent_s)
        if self.region is not None:
            points = self.region.select(np.asarray(points, dtype=float), T_mo)
        try:
            found = self._detect(points, vp)
        except ValueError as exc:  # bad input: say it once per kind, keep running
            msg = str(exc).splitlines()[0]
            if msg != self.last_error:
                log.warning("%s: %s", self.name, msg)
            self.last_error = msg
            return
        self.timing.runs += 1
        self.timing.seconds.append(time.process_time() - t0)
        if not found:
            return
        self.timing.detections += 1
        out = {}
        for tid, (T, cov, typ) in found.items():
            Tm = T_mo @ T
            track = self.tracks.setdefault(tid, TargetTrack(tid, typ, window=self.window))
            track.type = typ
            track.add(m.stamp, matrix_to_pose6(Tm), _rotate_cov(T_mo[:3, :3], cov))
            tgt = self._published(tid)
            if tgt is not None:
                out[tid] = tgt
        if out:
            write_targets(world, out, m.stamp)

    def state_dict(self) -> dict[str, Any]:
        return {"tracks": {k: t.state_dict() for k, t in self.tracks.items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.tracks = {}
        for k, s in (state.get("tracks") or {}).items():
            t = TargetTrack(k, s.get("type", k), window=self.window)
            t.load_state_dict(s)
            self.tracks[k] = t
        self._map_stamp = -math.inf


class DoorRecogniser(_CloudRecogniser):
    """Writes targets ``door`` (lever axis) and ``door_hinge`` from the accumulated cloud."""

    name = "recognise_door"
    ids = ("door", "door_hinge")

    def __init__(self, params: DoorParams | None = None, period: float | None = None, hold_radius: float = 1.5):
        super().__init__(period)
        self.params = params or DoorParams()
        self.hold_radius = float(hold_radius)
        self.frozen_at: float | None = None

    def update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        # Once a hand has held something at the door (the lever), the door moves and the map,
        # which never forgets the closed door's voxels, no longer shows it as it is: keep the
        # target as recognised before the grasp.
        if self.frozen_at is None and "door" in self.tracks:
            holding = any(v == "holding" for v in (getattr(frame, "hand_state", None) or {}).values())
            base = map_from_base(world, control) if holding else None
            tgt = self.tracks["door"].target()
            if base is not None and tgt is not None and \
                    math.dist(base[0][:2, 3], tgt.pose[:2]) <= self.hold_radius:
                self.frozen_at = float(frame.stamp)
                log.info("%s: a hand holds something at the door; the door target is kept from now on", self.name)
        if self.frozen_at is not None:
            return
        super().update(frame, control, world)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "frozen_at": self.frozen_at}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        self.frozen_at = state.get("frozen_at")

    def _detect(self, points, viewpoint):
        det = detect_door(points, viewpoint, self.params)
        self.last_detection = det
        if det is None:
            return None
        return {"door": (det.T_door, det.cov, "door_lever"), "door_hinge": (det.T_hinge, det.cov, "door_hinge")}


class ValveRecogniser(_CloudRecogniser):
    """Writes target ``valve`` (type ``valve_wheel r=<fitted radius>``) from the accumulated cloud."""

    name = "recognise_valve"
    ids = ("valve",)
    # The valve is recognised from what the last 10 s of scans showed, as the current pose placed
    # them: door_valve seed 0 reached the valve with the far wall doubled 13 cm apart in the
    # accumulated cloud (a SLAM correction that jumped going through the door) and the wheel lost
    # in it; 10 s of the spinning lidar within a few metres cover the wheel densely.
    recent_s = 10.0
    # The rim grasp needs the wheel within 2 cm of where the hand goes: at the stance the wheel is
    # also found on the standing cloud (no localization in its chain; see StandingCloudBuilder).
    standing_range = 2.0

    def __init__(self, params: ValveParams | None = None, period: float | None = None):
        super().__init__(period)
        self.params = params or ValveParams()

    def _detect(self, points, viewpoint):
        det = detect_valve(points, viewpoint, self.params)
        self.last_detection = det
        if det is None:
            return None
        return {"valve": (det.T_valve, det.cov, f"valve_wheel r={det.radius:.3f}")}


class BoxRecogniser(Estimator):
    """Writes target ``box`` from head-camera images (checkerboard + PnP, depth-checked)."""

    name = "recognise_box"
    period = 0.0
    ids = ("box",)

    def __init__(self, params: BoxParams | None = None, rate_hz: float = 3.0, search_hz: float = 1.0,
                 track_s: float = 5.0):
        self.params = params or BoxParams()
        self.enabled = True
        self.interval = 1.0 / float(rate_hz)
        self.search_interval = 1.0 / float(search_hz)
        self.track_s = float(track_s)
        self._last_search = -math.inf
        self._next = -math.inf
        self._kin = None
        self._kin_key: tuple[str, ...] | None = None
        self.track = TargetTrack("box", "checkerboard_box")
        self.timing = _Timing()
        self.last_detections: list = []
        self.last_error: str | None = None

    def _camera_in_base(self, frame: SensorFrame) -> np.ndarray:
        from keizoku.world_model.localization.visual_odometry import (
            CAMERA_FRAME,
            HeadKinematics,
        )

        if self._kin is None or self._kin_key != frame.joint_names:
            self._kin = HeadKinematics(tuple(frame.joint_names), frames=(CAMERA_FRAME,))
            self._kin_key = frame.joint_names
        return self._kin.transforms(frame.q)[CAMERA_FRAME]

    def update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        if not frame.camera or not self.enabled:
            return
        image = frame.camera[-1]
        if image.stamp + 1e-9 < self._next:
            return
        self._next = image.stamp + self.interval
        if world.value("carried_object") is not None:
            return
        base = map_from_base(world, control)
        if base is None:
            return
        T_mb, cov_b = base
        t0 = time.process_time()
        try:
            T_mc = T_mb @ self._camera_in_base(frame)
            prior = self.track.target()
            roi = None
            if prior is not None and image.stamp - prior.last_seen <= self.track_s:
                roi = box_roi(prior.pose, T_mc, image.K, image.rgb.shape)
            if roi is None:
                # Whole-image search (the costly part: ~10-100 ms) at the search rate only.
                if image.stamp + 1e-9 < self._last_search + self.search_interval:
                    return
                self._last_search = image.stamp
                rgb, depth, K = image.rgb, image.depth, image.K
            else:
                (x0, y0, x1, y1) = roi
                rgb, depth = image.rgb[y0:y1, x0:x1], image.depth[y0:y1, x0:x1]
                K = np.array(image.K, dtype=float)
                K[0, 2] -= x0
                K[1, 2] -= y0
            dets = detect_box(rgb, depth, K, T_mc, prior_yaw=None if prior is None else float(prior.pose[5]),
                              params=self.params)
        except ValueError as exc:
            msg = str(exc).splitlines()[0]
            if msg != self.last_error:
                log.warning("%s: %s", self.name, msg)
            self.last_error = msg
            return
        self.timing.runs += 1
        self.timing.seconds.append(time.process_time() - t0)
        self.last_detections = dets
        if not dets:
            return
        self.timing.detections += 1
        for det in dets:
            self.track.add(image.stamp, matrix_to_pose6(det.T_box), box_covariance(det, T_mb, cov_b))
        tgt = self.track.target()
        if tgt is not None:
            write_targets(world, {"box": tgt}, image.stamp)

    def state_dict(self) -> dict[str, Any]:
        return {"track": self.track.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("track"):
            self.track.load_state_dict(state["track"])
        self._next = -math.inf


def box_roi(pose: np.ndarray, T_map_cam: np.ndarray, K: np.ndarray, shape: tuple[int, ...],
            radius: float = 0.45) -> tuple[int, int, int, int] | None:
    """Pixel window (x0, y0, x1, y1) around the box's image, from its pose; None when not in view."""
    p = (np.linalg.inv(T_map_cam) @ np.r_[np.asarray(pose[:3], float), 1.0])[:3]
    if p[2] < 0.3:
        return None
    u = K[0, 0] * p[0] / p[2] + K[0, 2]
    v = K[1, 1] * p[1] / p[2] + K[1, 2]
    r = K[0, 0] * radius / p[2]
    h, w = shape[:2]
    x0, x1 = int(max(0, u - r)), int(min(w, u + r))
    y0, y1 = int(max(0, v - r)), int(min(h, v + r))
    if x1 - x0 < 40 or y1 - y0 < 40:
        return None
    return x0, y0, x1, y1


def box_covariance(det, T_map_base: np.ndarray, cov_base: np.ndarray) -> np.ndarray:
    """Covariance of a box detection in the map: PnP's (grows with distance) plus the base pose's,
    its yaw carried to the box over the lever arm base -> box."""
    d = det.distance
    s_p = 0.004 + 0.006 * d * d  # m: sub-pixel corners over a 25-35 cm board
    s_a = 0.01 + 0.01 * d  # rad
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * s_p ** 2
    cov[3:, 3:] = np.eye(3) * s_a ** 2
    cb = np.asarray(cov_base, dtype=float)
    if cb.shape == (6, 6) and np.all(np.isfinite(cb)):
        arm = det.T_box[:3, 3] - T_map_base[:3, 3]
        J = np.zeros((6, 6))
        J[:3, :3] = np.eye(3)
        J[:3, 5] = np.cross([0.0, 0.0, 1.0], arm)  # d p_box / d yaw_base
        J[3:, 3:] = np.eye(3)
        cov += J @ cb @ J.T
    return cov


__all__ = ["BoxRecogniser", "DoorRecogniser", "ValveRecogniser", "box_covariance", "box_roi", "map_from_base",
           "write_targets"]
