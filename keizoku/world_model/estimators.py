"""Concrete world-model writers the runner drives (``Estimator`` subclasses).

* :class:`ThermalEstimatorNode` - the thesis's per-joint thermal estimate (ch. 3) from measured
  torque, every control tick; writes ``joint_state`` and ``joint_temperature``.
* :class:`MapBuilder` - the accumulated map (§4.6): places each lidar scan with the base pose at its
  stamp, filters the robot and the carried object out, integrates once per lidar revolution and
  writes ``map`` (and ``planes`` when a detection finishes).
* :class:`StandingCloudBuilder` - while the robot stands still, the newest lidar revolutions in the
  controller's gait frame, with no localization in the chain; writes ``standing_cloud``.

The first two keep their accumulated state across a crash through ``state_dict``/``load_state_dict``
(``keizoku.world_model.checkpoint``). After a resume the backend's clock may restart, so both
forget the *last stamp* they saw (not the state): the thermal node integrates no time across the
gap, and the map builder's stamp gate starts afresh.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
from collections import deque
from typing import Any, Mapping

import numpy as np

from keizoku.robot_io import LidarScan, SensorFrame
from keizoku.world_model.estimator import ControlInput, Estimator
from keizoku.world_model.mapping import (
    AccumulatedMap, MapAccumulator, MapParams, PlaneParams, PoseHistory, RobotKinematics,
    detect_planes, invert_transform, place_batch)
from keizoku.world_model.store import WorldModel
from keizoku.world_model.thermal import ThermalEstimator, ThermalParams, load_thermal_params
from keizoku.world_model.types import CarriedObject, JointState, PoseEstimate, StandingCloud, ThermalState

log = logging.getLogger(__name__)


def _reorder(names_from: tuple[str, ...], names_to: tuple[str, ...]) -> np.ndarray | None:
    """Index array taking arrays in ``names_from`` order to ``names_to`` order (None: identical)."""
    if tuple(names_from) == tuple(names_to):
        return None
    pos = {n: i for i, n in enumerate(names_from)}
    missing = [n for n in names_to if n not in pos]
    if missing:
        raise ValueError(f"sensor frame lacks joints: {', '.join(missing[:5])}")
    return np.array([pos[n] for n in names_to], dtype=int)


# ------------------------------------------------------------------------------------------------
# Thermal
# ------------------------------------------------------------------------------------------------


class ThermalEstimatorNode(Estimator):
    """Joint temperatures and torque limits from measured torque (``thermal.ThermalEstimator``).

    Each tick integrates the frame's torque over the time since the previous frame (the exact step
    makes the result independent of the tick length) and publishes ``joint_state`` (the encoder and
    torque readings) and ``joint_temperature`` (estimate, Eq. 3.14 limit, T_max).

    Start-up: a fresh node starts from the drivers' housing thermistors (``motor_temperature``) of
    the first frame, not from ambient - a robot restarted warm is warm; a node restored from a
    checkpoint keeps the checkpoint's temperatures ("never lose hot-motor history"), which carry
    the winding heat the housing sensor lags behind.

    Args:
        params: thermal parameters (default: ``keizoku/robot/thermal_params.yaml``).
        init_from_thermistor: take the first frame's housing readings as the initial estimate.
    """

    name = "thermal"
    period = 0.0

    def __init__(self, params: ThermalParams | None = None, init_from_thermistor: bool = True):
        self.params = params if params is not None else load_thermal_params()
        self.estimator = ThermalEstimator(self.params)
        self.init_from_thermistor = bool(init_from_thermistor)
        self._restored = False
        self._last_stamp: float | None = None
        self._order_key: tuple[str, ...] | None = None
        self._order: np.ndarray | None = None

    def update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        if frame.joint_names is not self._order_key and frame.joint_names != self._order_key:
            self._order = _reorder(frame.joint_names, self.params.joint_names)
            self._order_key = frame.joint_names
        o = self._order
        tau = frame.tau if o is None else frame.tau[o]
        if self._last_stamp is None:
            if self.init_from_thermistor and not self._restored:
                T0 = np.asarray(frame.motor_temperature if o is None else frame.motor_temperature[o], float)
                if np.all(np.isfinite(T0)):
                    self.estimator = ThermalEstimator(self.params, T0=T0)
            dt = 0.0
        else:
            # Rounded to 1 ns: stamps accumulate float error, and an exactly repeated tick length
            # lets the estimator reuse its cached step factor instead of recomputing exp() per tick.
            dt = round(frame.stamp - self._last_stamp, 9)
            if not dt >= 0.0:  # the clock went back (a new backend after a resume): no time passed
                dt = 0.0
        self._last_stamp = frame.stamp
        T = self.estimator.update(tau, dt)
        limits = self.estimator.torque_limits().copy()
        world.write("joint_state", JointState(frame.stamp, frame.joint_names, frame.q, frame.dq, frame.tau),
                    frame.stamp)
        world.write("joint_temperature", ThermalState(frame.stamp, self.params.joint_names, T, limits,
                                                      self.params.T_max), frame.stamp)

    def state_dict(self) -> dict[str, Any]:
        return {"estimator": self.estimator.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.estimator.load_state_dict(state["estimator"])
        self._restored = True
        self._last_stamp = None


# ------------------------------------------------------------------------------------------------
# Map
# ------------------------------------------------------------------------------------------------


def _planes_of(cloud, viewpoint: np.ndarray, params: PlaneParams, stamp: float) -> tuple:
    return detect_planes(cloud.points(), viewpoint, params, cloud.counts(), stamp)


class MapBuilder(Estimator):
    """The accumulated map: scans -> voxel cloud, heightmap, planes, collision (world ``map``).

    Every tick it records the base pose (world ``pose``, taken to the odometry frame with the
    inverse of ``odom_correction`` when that exists) in a short history, takes the frame's new
    scans through the stamp gate (a stamp not newer than the last accepted one is rejected and
    counted as ``duplicate`` or ``out_of_order``; the map is untouched), and gives each scan its
    pose once the history brackets its stamp (interpolated at the stamp) with the joints of its
    frame and the carried object of that moment. At the end of a lidar revolution (2 pi of
    accumulated spin, 40.5 scans, or ``max_batch_s``) the revolution's scans are placed together
    (:func:`~keizoku.world_model.mapping.place_batch`: batched FK, each scan with its own pose and
    posture, body and carried object filtered out), integrated and written to ``map`` once. Each
    scan keeps its own stamp, pose and posture; batching only shares the numpy calls, whose fixed
    cost dominates at 1k points (40 single-scan passes cost several times one batched pass), and
    the map is written at the rate the design gives it (once per revolution).

    Planes are re-detected every ``MapParams.plane_period`` seconds of sim time on the snapshot just
    published: synchronously in stepped mode (deterministic), or in ``plane_executor`` (a
    ``concurrent.futures`` executor) in real-time mode, where the result is adopted by the first
    revolution after it finishes.

    Args:
        params: map settings.
        plane_params: plane detection settings.
        kinematics: the robot's kinematics (default: the project URDF).
        plane_executor: run plane detection there instead of synchronously.
        pose_key: world key of the base pose to place scans with.
        max_pose_wait: a scan whose stamp the pose history has not reached this long after the
            scan is dropped (``no_pose``) [s].
        max_batch_s: integrate at least this often even if the spin stalls [s].
    """

    name = "map"
    period = 0.0
    STATE_VERSION = 1

    def __init__(self, params: MapParams | None = None, plane_params: PlaneParams | None = None,
                 kinematics: RobotKinematics | None = None,
                 plane_executor: concurrent.futures.Executor | None = None, pose_key: str = "pose",
                 max_pose_wait: float = 0.25, max_batch_s: float = 1.5):
        self.params = params or MapParams()
        self.plane_params = plane_params or PlaneParams()
        self.kin = kinematics or RobotKinematics()
        self.acc = MapAccumulator(self.params, self.plane_params)
        self.plane_executor = plane_executor
        self.pose_key = pose_key
        self.max_pose_wait = float(max_pose_wait)
        self.max_batch_s = float(max_batch_s)
        self.poses = PoseHistory(span=2.0)
        self._batch_stamp = -math.inf
        self._pose_version = -1
        self._odom_from_map: tuple[int, np.ndarray] | None = None  # (odom_correction version, its inverse)
        self._last_scan_stamp = -math.inf
        self._last_spin: float | None = None
        self._pending: list[tuple[LidarScan, np.ndarray]] = []
        self._batch: list[tuple] = []  # (scan, q, T_odom_base, carried) placed at the next flush
        self._batch_spin = 0.0
        self._batch_start: float | None = None
        self._robot_position = np.zeros(3)
        self._order_key: tuple[str, ...] | None = None
        self._order: np.ndarray | None = None
        self._future: concurrent.futures.Future | None = None
        self._next_planes = -math.inf
        self.latest: AccumulatedMap | None = None

    # --- the runner's entry point ----------------------------------------------------------------
    def update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        self._record_pose(world)
        if frame.lidar:
            if frame.joint_names is not self._order_key and frame.joint_names != self._order_key:
                self._order = _reorder(frame.joint_names, self.kin.joint_names)
                self._order_key = frame.joint_names
            q = frame.q if self._order is None else frame.q[self._order]
            for scan in frame.lidar:
                self.submit(scan, q)
        if self._pending:
            self._place_ready(frame.stamp, world.value("carried_object"))
        self._maybe_flush(world, frame.stamp)

    # --- pieces (public for tests and tools) --------------------------------------------------
    def submit(self, scan: LidarScan, q_joints: np.ndarray) -> bool:
        """Queue one scan with the joint angles it was taken at; False if its stamp is rejected."""
        stamp = float(scan.stamp)
        if not stamp > self._last_scan_stamp:
            reason = "duplicate" if stamp == self._last_scan_stamp else "out_of_order"
            self.acc.rejected[reason] = self.acc.rejected.get(reason, 0) + 1
            return False
        self._last_scan_stamp = stamp
        self._pending.append((scan, np.array(q_joints, dtype=float)))
        return True

    def add_pose(self, stamp: float, T_odom_base: np.ndarray) -> None:
        """Record a base pose in the odometry frame (``update`` does this from the world)."""
        self.poses.add(stamp, T_odom_base)

    def _record_pose(self, world: WorldModel) -> None:
        entry = world.get(self.pose_key)
        if entry is None or entry.version == self._pose_version:
            return
        self._pose_version = entry.version
        est = entry.value
        T = est.matrix() if isinstance(est, PoseEstimate) else np.asarray(est, dtype=float)
        corr = world.get("odom_correction")
        if corr is not None and corr.value is not None:
            if self._odom_from_map is None or self._odom_from_map[0] != corr.version:
                # Inverted when it changes (each SLAM match), not every tick.
                self._odom_from_map = (corr.version, invert_transform(np.asarray(corr.value, dtype=float)))
            T = self._odom_from_map[1] @ T
        if entry.stamp < self.poses.newest:
            # The clock went back (a new backend after a resume: the restored entry carries the
            # old run's stamp): start the history afresh instead of refusing every new pose.
            self.poses.clear()
        self.add_pose(entry.stamp, T)

    def _place_ready(self, now: float, carried: CarriedObject | None) -> None:
        keep = []
        for scan, q in self._pending:
            T = self.poses.at(scan.stamp)
            if T is None:
                if scan.stamp > self.poses.newest and now - scan.stamp <= self.max_pose_wait:
                    keep.append((scan, q))  # the pose for this stamp has not arrived yet
                else:
                    self.acc.rejected["no_pose"] = self.acc.rejected.get("no_pose", 0) + 1
                continue
            self._add_to_batch(scan, q, T, carried)
        self._pending = keep

    def _add_to_batch(self, scan: LidarScan, q: np.ndarray, T: np.ndarray, carried: CarriedObject | None) -> None:
        if self._last_spin is not None:
            d = (scan.spin_angle - self._last_spin + math.pi) % (2 * math.pi) - math.pi
            self._batch_spin += abs(d)
        self._last_spin = scan.spin_angle
        if self._batch_start is None:
            self._batch_start = float(scan.stamp)
        self._batch.append((scan, q, T, carried))
        self._batch_stamp = float(scan.stamp)

    def _maybe_flush(self, world: WorldModel, now: float) -> None:
        if not self._batch:
            self._adopt_planes(world, now)
            return
        full = self._batch_spin >= 2 * math.pi - 1e-9
        stale = now - (self._batch_start or now) >= self.max_batch_s
        if full or stale:
            self.flush(world)

    def flush(self, world: WorldModel | None = None) -> AccumulatedMap | None:
        """Place and integrate the batched scans now and publish the map (``update`` calls this
        once per revolution)."""
        if not self._batch:
            return self.latest
        batch, self._batch = self._batch, []
        self._batch_spin, self._batch_start = 0.0, None
        stamp = self._batch_stamp
        self._robot_position = batch[-1][2][:3, 3].copy()  # the newest scan's base position
        # Scans with another beam table or range limits than the first are placed in their own group.
        groups: dict[tuple, list] = {}
        tables: dict[int, tuple] = {}  # a scanner's beam table is one array: read it once per flush
        for item in batch:
            sc = item[0]
            beams = tables.get(id(sc.angles))
            if beams is None:
                beams = tables[id(sc.angles)] = (sc.angles.shape, sc.angles[0], sc.angles[-1])
            key = (beams, float(sc.range_min), float(sc.range_max))
            groups.setdefault(key, []).append(item)
        parts = []
        for items in groups.values():
            carried = [it[3] for it in items]
            q_batch = np.empty((len(items),) + np.shape(items[0][1]))
            T_batch = np.empty((len(items), 4, 4))
            for i, it in enumerate(items):  # rows filled in place: cheaper than two np.stack
                q_batch[i], T_batch[i] = it[1], it[2]
            pts, _, dropped = place_batch([it[0] for it in items], q_batch, T_batch, self.kin, self.params.self_margin,
                                          carried if any(c is not None for c in carried) else None,
                                          above_base=self.params.map_above_base)
            self.acc.add_dropped(dropped)
            parts.append(pts)
        pts = np.concatenate(parts) if len(parts) > 1 else parts[0]
        self.acc.integrate(pts, stamp, self._robot_position, scans=len(batch))
        self.latest = self.acc.publish()
        if world is not None:
            world.write("map", self.latest, stamp)
        self._adopt_planes(world, stamp)
        if stamp >= self._next_planes and self._future is None:
            self._next_planes = stamp + self.params.plane_period
            self._start_planes(world, stamp)
        return self.latest

    def _start_planes(self, world: WorldModel | None, stamp: float) -> None:
        cloud = self.latest.cloud
        vp = self._robot_position.copy()
        if self.plane_executor is None:
            self._publish_planes(world, _planes_of(cloud, vp, self.plane_params, stamp), stamp)
        else:  # the snapshot is immutable: the worker decodes and searches it while mapping goes on
            self._future = self.plane_executor.submit(_planes_of, cloud, vp, self.plane_params, stamp)
            self._future_stamp = stamp

    def _adopt_planes(self, world: WorldModel | None, now: float) -> None:
        if self._future is None or not self._future.done():
            return
        fut, self._future = self._future, None
        try:
            planes = fut.result()
        except Exception as exc:  # a failed background detection must not stop mapping
            log.warning("plane detection failed: %s", str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            return
        self._publish_planes(world, planes, self._future_stamp)

    def _publish_planes(self, world: WorldModel | None, planes: tuple, stamp: float) -> None:
        self.acc.set_planes(planes, stamp)
        if self.latest is not None:
            self.latest = AccumulatedMap(self.latest.cloud, self.latest.heightmap, self.acc.planes,
                                         self.latest.stamp, self.latest.scans, self.acc.dropped,
                                         self.acc.rejected, stamp)
        if world is not None:
            world.write("planes", self.acc.planes, stamp)
            if self.latest is not None:
                world.write("map", self.latest, self.latest.stamp)

    # --- checkpointing -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The newest published map (the same object as world ``map``: stored once in a checkpoint).

        Points placed since the last revolution are not included: a crash loses at most one
        revolution of scans.
        """
        # Parked heightmap tiles are never written in place (they are copied back into the
        # window), so sharing them with the checkpoint is safe.
        return {"version": self.STATE_VERSION, "map": self.latest, "height_tiles": dict(self.acc.grid.store)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("version") != self.STATE_VERSION:
            raise ValueError(f"map state version {state.get('version')!r}, expected {self.STATE_VERSION}")
        m = state.get("map")
        self.acc = MapAccumulator(self.params, self.plane_params)
        if m is not None:
            self.acc.load(m)
        self.acc.grid.store = dict(state.get("height_tiles") or {})
        self.latest = m
        # The backend's clock may restart after a resume: forget stamps, keep the map.
        self.poses.clear()
        self._pose_version = -1
        self._last_scan_stamp = -math.inf
        self._last_spin = None
        self._pending, self._batch = [], []
        self._batch_spin, self._batch_start = 0.0, None
        self._next_planes = -math.inf


class StandingCloudBuilder(Estimator):
    """While the robot stands still: its newest lidar revolutions in the gait frame (``standing_cloud``).

    The accumulated map places every scan with the fused pose, so a target recognised on it
    carries that pose's error at each scan and, read back into the controller's frame, the
    difference between the pose then and now (door_carry_valve seed 0: the particle filter's yaw
    moved 1.8 deg while the robot stood at the valve, the SLAM correction 0.75 deg when the arm
    rose, and the valve came 4.6 cm from where it was relative to the robot: a missed rim). While
    the feet stay planted the controller's gait frame does not move against the world, so scans
    placed with their joints' forward kinematics on the base pose of their tick are
    consistent with each other and with where the hands go, whatever the localization does. The
    base pose is the controller's measured one, anchored at the soles through the encoders as its
    measured palm pose is (:meth:`base_pose`), so the cloud and the hand share one kinematic chain.

    Standing still means the feet: double support and no footsteps left. The base may move over
    them (a crouch, the balance shifting under a reaching arm): each scan has its own base pose.
    When the robot walks the cloud starts afresh. Every full lidar revolution the newest
    ``revolutions`` (2) are written as a :class:`~keizoku.world_model.types.StandingCloud`; the
    robot's body and the carried object are filtered out as in the map (:func:`place_batch`).

    Args:
        revolutions: revolutions kept.
        kinematics: the robot's kinematics (default: the project URDF).
        self_margin: self-filter inflation [m] (the map's default).
    """

    name = "standing_cloud"
    period = 0.0

    def __init__(self, revolutions: int = 2, kinematics: RobotKinematics | None = None,
                 self_margin: float | None = None):
        if revolutions < 1:
            raise ValueError(f"revolutions must be >= 1, got {revolutions}")
        self.revolutions = int(revolutions)
        self.kin = kinematics or RobotKinematics()
        self.self_margin = MapParams().self_margin if self_margin is None else float(self_margin)
        self._order_key: tuple[str, ...] | None = None
        self._order: np.ndarray | None = None
        self._reset()

    def _reset(self) -> None:
        self.since: float | None = None
        self._batch: list[tuple[LidarScan, np.ndarray, np.ndarray, CarriedObject | None]] = []
        self._spin = 0.0
        self._last_spin: float | None = None
        self._last_stamp = -math.inf
        self._revs: deque[np.ndarray] = deque(maxlen=self.revolutions)
        self.latest: StandingCloud | None = None

    @staticmethod
    def standing_still(control: ControlInput | None) -> bool:
        """The test for "the feet stay where they are" (see the class docstring)."""
        if control is None or getattr(control, "support", None) != "both":
            return False
        return not getattr(control, "remaining_footsteps", 0) and getattr(control, "target_base_pose", None) is not None

    @staticmethod
    def base_pose(control: ControlInput) -> np.ndarray:
        """The base pose (4x4, gait frame) to place this tick's scans with: the controller's
        measured one (forward kinematics from the planted soles, IMU tilt) when it has one, else
        the commanded ``target_base_pose``."""
        T = np.array(control.target_base_pose, dtype=float)
        measured = getattr(control, "measured", None)
        if getattr(measured, "base_position", None) is not None:
            T[:3, :3] = measured.base_rotation
            T[:3, 3] = measured.base_position
        return T

    def update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        if not self.standing_still(control):
            if self.since is not None:
                self._reset()
            return
        if not frame.lidar:
            return
        if frame.joint_names is not self._order_key and frame.joint_names != self._order_key:
            self._order = _reorder(frame.joint_names, self.kin.joint_names)
            self._order_key = frame.joint_names
        q = np.array(frame.q if self._order is None else frame.q[self._order], dtype=float)
        if not np.all(np.isfinite(q)):
            return  # a bad joint reading places nothing (the thermal node says so)
        T = self.base_pose(control)
        carried = world.value("carried_object")
        for scan in frame.lidar:
            stamp = float(scan.stamp)
            if not stamp > self._last_stamp:
                continue
            self._last_stamp = stamp
            if self.since is None:
                self.since = stamp
            if self._last_spin is not None:
                self._spin += abs((scan.spin_angle - self._last_spin + math.pi) % (2 * math.pi) - math.pi)
            self._last_spin = scan.spin_angle
            self._batch.append((scan, q, T, carried))
        if self._spin >= 2 * math.pi - 1e-9:
            self._flush(world)

    def _flush(self, world: WorldModel) -> None:
        batch, self._batch, self._spin = self._batch, [], 0.0
        groups: dict[tuple, list] = {}
        for item in batch:  # scans of another beam table or range limits go in their own group
            sc = item[0]
            groups.setdefault((len(sc.angles), float(sc.range_min), float(sc.range_max)), []).append(item)
        parts = []
        for items in groups.values():
            carried = [it[3] for it in items]
            pts, _, _ = place_batch([it[0] for it in items], np.stack([it[1] for it in items]),
                                    np.stack([it[2] for it in items]), self.kin, self.self_margin,
                                    carried if any(c is not None for c in carried) else None)
            parts.append(pts)
        self._revs.append(np.concatenate(parts) if len(parts) > 1 else parts[0])
        stamp = float(batch[-1][0].stamp)
        self.latest = StandingCloud(points=np.concatenate(list(self._revs)), since=self.since, stamp=stamp,
                                    revolutions=len(self._revs), base_pose=batch[-1][2])
        world.write("standing_cloud", self.latest, stamp)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self._reset()  # a resumed robot may have moved: nothing carries over
