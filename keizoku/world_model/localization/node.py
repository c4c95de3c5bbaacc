"""The localization estimator: 40 Hz particle filter, VO on every image, virtual-scan 2-D SLAM.

``LocalizationNode`` is the world model's pose writer (thesis ch. 4, Fig. 4.2 right). Each control
tick (``period = 0``) it:

1. integrates the controller's target base velocity (``ControlInput.target_base_velocity``, base
   frame) into the current 25 ms window: the gait generator's motion (the PF's control input);
2. every 1/40 s carries the PF Gaussian forward with the active locomotion mode's motion model
   (Eqs. 4.27-4.28) and composes the window onto the gait-only pose; while the gait carries the
   waist onto or off a step the walking model's sigmas are the stepping ones (``walk_step_error``);
3. on each camera image: VO (``visual_odometry``) with the camera-to-base transform from the
   measured joints (Eq. 4.1); the VO pose plus its offset is checked against the PF pose (feedback
   triggers of Sec. 4.3.3), fused with it when a trigger fires (Eqs. 4.10-4.14, the new offset kept
   on later VO outputs), and the PF is updated with it, the gait's waist height and the IMU's
   roll/pitch (Eqs. 4.17-4.26);
4. on each lidar sweep: the points go into the odometry-origin frame with the current pose; once
   per revolution the virtual horizontal scan is cut and matched (``slam``), giving the
   correction ``map <- odometry origin``;
5. writes ``pose`` (PF + SLAM, or PF alone before SLAM has a map), ``pose_sources`` (``gait``:
   integrated gait target only; ``vo``: the raw VO chain; ``pf``: the filter; ``pf_slam``) and
   ``odom_correction``.

The locomotion mode is read from the world model's ``locomotion_mode`` (default ``walk``); a change
swaps the motion model and keeps the estimate (mean and covariance). Walking and standing use the
controller's target velocity; driving and skating take their inputs from their skill through
``set_motion_input``. The walking velocity error is the identified one in
``keizoku/robot/velocity_error.yaml`` (``keizoku identify velocity-error``).

The odometry origin is the controller's gait frame at start-up when the control input carries
``target_base_pose`` (``ControlStatus`` does): the pose then starts at that commanded pose, roll
and pitch from the IMU. Ground truth is never read.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from keizoku.robot.description import JOINT_NAMES
from keizoku.robot_io import SensorFrame
from keizoku.world_model.estimator import ControlInput, Estimator
from keizoku.world_model.types import PoseEstimate
from keizoku.world_model.localization.fusion import FeedbackState, apply_offset, feedback_step, predict_feedback
from keizoku.world_model.localization.motion_models import (
    STEP_GAIT, CarInput, CarModel, MotionModel, SkateInput, SkateModel, VelocityError, WalkInput, WalkModel,
    load_velocity_error, matrix_to_pose, pose_to_matrix, quat_xyzw_to_rpy, wrap_pose)
from keizoku.world_model.localization.particle_filter import (
    N_PARTICLES, RATE_HZ, SIGMA_RP, SIGMA_Z, Observation, ParticleFilter)
from keizoku.world_model.localization.slam import (
    VIRTUAL_SCAN_BINS, VIRTUAL_SCAN_HEIGHT, ScanMatcher2D, lidar_points, se2_compose, se2_inverse,
    virtual_scan, virtual_scan_angles)
from keizoku.world_model.localization.visual_odometry import (
    CAMERA_FRAME, HeadKinematics, VisualOdometry, VOParams, VOResult)
from keizoku.world_model.store import WorldModel

LIDAR_FRAME = "head_lidar"
GAIT_MODES = ("walk", "stand")  # modes whose motion input is the gait generator's target velocity
log = logging.getLogger(__name__)


@dataclass
class LocalizationConfig:
    """Node parameters (thesis values where it gives them; the open ones documented).

    ``virtual_scan_thickness``: the laser spins about the head's forward axis, so it cuts a wall
    parallel to that axis in horizontal lines about 9 deg apart in elevation per revolution (0.6 m
    apart at 4 m). A 5 cm slab at 2.5 m mostly misses such walls; a band 2.2-2.8 m (above people,
    below the 3 m ceiling) catches them and stays parallel to the origin's x-y plane.

    ``walk_step_error``: the walking model's Eq. 4.9 sigmas while the gait carries the waist onto or
    off a step (``motion_models.STEP_GAIT``; None: the flat-walking ``walk_error`` throughout). The
    gait is stepping from a 25 ms window whose commanded waist speed exceeds ``step_vz`` (flat
    walking's vertical sway stays below 0.07 m/s; a 13 cm step up or down commands 0.15-0.96 m/s)
    until ``step_hold`` after the last such window (the pelvis settles for 0.3-0.5 s after the
    landing). The thesis's step-up/step-down walk (Sec. 4.7.1) used one model; a single model wide
    enough for the step is three to six times too wide on the flat.
    """

    n_particles: int = N_PARTICLES
    rate_hz: float = RATE_HZ
    walk_error: VelocityError = field(default_factory=load_velocity_error)  # keizoku/robot/velocity_error.yaml
    walk_step_error: VelocityError | None = STEP_GAIT
    step_vz: float = 0.1  # m/s
    step_hold: float = 0.5  # s
    sigma_z: float = SIGMA_Z
    sigma_roll_pitch: float = SIGMA_RP
    initial_sigma: tuple[float, ...] = (0.01, 0.01, 0.01, 0.005, 0.005, 0.005)
    vo: VOParams = field(default_factory=VOParams)
    use_vo: bool = True
    use_slam: bool = True
    # What the node publishes as world ``pose``: ``fused`` (the PF with the SLAM correction) or
    # ``gait`` (the gait generator's feed-forward odometry alone: the thesis's baseline, ch. 6
    # §3.2; run it with use_vo and use_slam off).
    publish: str = "fused"
    virtual_scan_height: float = VIRTUAL_SCAN_HEIGHT
    virtual_scan_thickness: float = 0.6
    virtual_scan_bins: int = VIRTUAL_SCAN_BINS
    seed: int = 0


def _rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    th = math.sqrt(float(w @ w))
    if th < 1e-12:
        return np.eye(3) + np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    c = max(-1.0, min(1.0, (np.trace(R) - 1) / 2))
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return v / 2
    return v * th / (2 * math.sin(th))


class _Window:
    """The base's motion over the current 40 Hz window, in the window-start base frame.

    Integrated every control tick in plain floats (a few microseconds): the window's rotation is
    kept as a rotation vector ``theta`` (at most a few mrad over 25 ms, so composing it to first
    order costs nothing measurable) and the position as ``p += (v + theta x v) dt``.
    """

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.p = [0.0, 0.0, 0.0]
        self.th = [0.0, 0.0, 0.0]
        self.duration = 0.0

    def add(self, v, dt: float) -> None:
        vx, vy, vz, wx, wy, wz = v
        tx, ty, tz = self.th
        p = self.p
        p[0] += (vx + ty * vz - tz * vy) * dt
        p[1] += (vy + tz * vx - tx * vz) * dt
        p[2] += (vz + tx * vy - ty * vx) * dt
        self.th = [tx + wx * dt, ty + wy * dt, tz + wz * dt]
        self.duration += dt

    @property
    def T(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = _rotvec_to_matrix(np.array(self.th))
        T[:3, 3] = self.p
        return T

    def mean_velocity(self) -> np.ndarray:
        if self.duration <= 0:
            return np.zeros(6)
        return np.array(self.p + self.th) / self.duration


@dataclass
class Timing:
    """Wall-clock seconds spent, for the benchmark."""

    total_seconds: float = 0.0  # everything in update()
    pf_steps: int = 0
    pf_seconds: float = 0.0  # 40 Hz predictions + VO-frame feedback and updates
    pf_update_seconds: list = field(default_factory=list)  # per VO frame: feedback, sample/weight/resample
    vo_seconds: list = field(default_factory=list)  # per image, the VO itself
    lidar_seconds: float = 0.0  # lidar sweeps into the odometry frame (FK + transform)
    slam_seconds: list = field(default_factory=list)  # per revolution: virtual scan + matching + mapping

    @property
    def other_seconds(self) -> float:
        """The rest: per-tick gait integration, camera FK, world-model writes."""
        return (self.total_seconds - self.pf_seconds - sum(self.vo_seconds) - self.lidar_seconds
                - sum(self.slam_seconds))


class PoseSources(Mapping):
    """The value of world ``pose_sources``: source name -> ``PoseEstimate``, read-only.

    A plain class rather than ``types.MappingProxyType`` because checkpoints pickle the world
    model and a mapping proxy does not pickle.
    """

    __slots__ = ("_d",)

    def __init__(self, sources: Mapping[str, PoseEstimate]):
        object.__setattr__(self, "_d", dict(sources))

    def __getitem__(self, key: str) -> PoseEstimate:
        return self._d[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("pose sources are read-only")

    def __getstate__(self) -> dict:
        return self._d

    def __setstate__(self, state: dict) -> None:
        object.__setattr__(self, "_d", dict(state))

    def __repr__(self) -> str:
        return f"PoseSources({', '.join(self._d)})"


def _estimate(mean, cov, mode, source, stamp) -> PoseEstimate:
    return PoseEstimate(mean=mean, cov=cov, mode=mode, source=source, stamp=float(stamp))


class LocalizationNode(Estimator):
    """Fine-grained complementary localization (thesis ch. 4) as a world-model estimator."""

    name = "localization"
    period = 0.0  # every control tick: the gait target is integrated at the control rate

    def __init__(self, joint_names: tuple[str, ...] = JOINT_NAMES, config: LocalizationConfig | None = None,
                 initial_pose: np.ndarray | None = None):
        self.config = config or LocalizationConfig()
        c = self.config
        if c.publish not in ("fused", "gait"):
            raise ValueError(f"LocalizationConfig.publish must be 'fused' or 'gait', not {c.publish!r}")
        self.kin = HeadKinematics(tuple(joint_names), frames=(CAMERA_FRAME, LIDAR_FRAME))
        # ``stand``: the gait model fed the gait target (zero at rest) without the walking bias, so
        # a standing robot does not creep; its sigmas stay the walk's (conservative).
        self.models: dict[str, MotionModel] = {
            "walk": WalkModel(c.walk_error, stepping_error=c.walk_step_error),
            "stand": WalkModel(VelocityError(sigma=c.walk_error.sigma), name="stand"),
            "drive": CarModel(), "skate": SkateModel()}
        self.mode = "walk"
        self._bad_mode: str | None = None
        self.motion_input: Any = None
        self._input_stamp = 0.0
        self.pf = ParticleFilter(model=self.models["walk"], n_particles=c.n_particles, seed=c.seed)
        self.vo = VisualOdometry(c.vo)
        self.matcher = ScanMatcher2D()
        self._initial_pose = None if initial_pose is None else np.asarray(initial_pose, dtype=float)
        self._initial_cov: np.ndarray | None = None
        self._started = False
        self._t = 0.0
        self._next_pf = 0.0
        self._window = _Window()
        self._stepping_until = -math.inf  # the gait carries the waist onto/off a step until then
        self.gait_T = np.eye(4)
        self.gait_cov = np.zeros((6, 6))
        self.feedback = FeedbackState()  # VO feedback bookkeeping (Sec. 4.3.3)
        self.vo_result: VOResult | None = None
        # (stamp, reason) of the newest VO feedbacks (a log for tests and reports; bounded, as a
        # mission may run for hours) and how many fired in all.
        self.feedbacks: collections.deque[tuple[float, str]] = collections.deque(maxlen=256)
        self.feedback_count = 0
        self._gait_T_at_vo = np.eye(4)
        # SLAM state
        self.T_map_odom2 = np.zeros(3)  # (x, y, yaw): map <- odometry origin
        self._scan_pts: list[np.ndarray] = []
        self._last_spin: float | None = None
        self._scan_angles = virtual_scan_angles(c.virtual_scan_bins)
        self.slam_ok = False
        self.last_match = None
        self.timing = Timing()
        self.sources: dict[str, PoseEstimate] = {}

    # --- API for skills -------------------------------------------------------------------------
    def set_motion_input(self, u: Any) -> None:
        """The input of a non-walking mode's model (``CarInput`` for drive, ``SkateInput`` for skate).

        A ``SkateInput``'s ``time_since_push`` is advanced by the node's clock from here on, so a
        skill sets it once per push (``time_since_push=0`` at the push).
        """
        self.motion_input = u
        self._input_stamp = self._t

    @property
    def pose(self) -> np.ndarray:
        """The current PF pose (6,) including the partial window since the last 40 Hz step."""
        if self._window.duration <= 0:
            return self.pf.mean.copy()
        return matrix_to_pose(pose_to_matrix(self.pf.mean) @ self._window.T)

    # --- Estimator ------------------------------------------------------------------------------
    def update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        t_wall = time.perf_counter()
        self._update(frame, control, world)
        self.timing.total_seconds += time.perf_counter() - t_wall

    def _update(self, frame: SensorFrame, control: ControlInput | None, world: WorldModel) -> None:
        t = frame.stamp
        if not self._started:
            self._start(frame, control)
        dt = t - self._t
        self._t = t
        self._set_mode(str(world.value("locomotion_mode", "walk") or "walk"))
        if self.mode in GAIT_MODES and control is not None and dt > 0:
            self._window.add(np.asarray(control.target_base_velocity, dtype=float).tolist(), dt)
        elif dt > 0:
            self._window.duration += dt
        wrote = False
        if t + 1e-9 >= self._next_pf:
            self._pf_step()
            self._next_pf += 1.0 / self.config.rate_hz
            if self._next_pf < t:
                self._next_pf = t + 1.0 / self.config.rate_hz
            wrote = True
        for scan in frame.lidar:
            if self.config.use_slam:
                self._lidar(scan, frame.q)
        for image in frame.camera:
            if self.config.use_vo:
                self._camera(image, frame, control)
                wrote = True
        if wrote:
            self._write(world, t)

    # --- internals ------------------------------------------------------------------------------
    def _start(self, frame: SensorFrame, control: ControlInput | None) -> None:
        c = self.config
        rp = quat_xyzw_to_rpy(frame.imu.orientation)
        if self._initial_pose is not None:
            x0 = self._initial_pose.copy()
        elif control is not None and getattr(control, "target_base_pose", None) is not None:
            x0 = matrix_to_pose(np.asarray(control.target_base_pose))
            x0[3:5] = rp[:2]
        else:
            z = float(control.target_waist_height) if control is not None else 1.0
            x0 = np.array([0.0, 0.0, z, rp[0], rp[1], 0.0])
        cov0 = self._initial_cov if self._initial_cov is not None else np.diag(np.square(c.initial_sigma))
        self.pf.mean, self.pf.cov, self.pf.stamp = wrap_pose(x0), cov0, frame.stamp
        self.gait_T = pose_to_matrix(x0)
        self.gait_cov = cov0.copy()
        self.vo.reset(pose_to_matrix(x0))
        self.vo.cov = cov0.copy()
        self.feedback = FeedbackState()  # the VO chain starts on the estimate: no offset yet
        self._t = frame.stamp
        self._next_pf = frame.stamp + 1.0 / c.rate_hz
        self._gait_T_at_vo = self.gait_T.copy()
        self._started = True
        self.sources = {"pf": _estimate(x0, cov0, self.mode, "pf", frame.stamp)}

    def _set_mode(self, mode: str) -> None:
        if mode == self.mode:
            return
        if mode not in self.models:
            if mode != self._bad_mode:
                log.warning("unknown locomotion mode %r (known: %s): keeping the %s model",
                            mode, ", ".join(self.models), self.mode)
                self._bad_mode = mode
            return
        self._pf_step()  # close the window with the old model
        self.mode = mode
        self.pf.set_model(self.models[mode])

    @property
    def stepping(self) -> bool:
        """Whether the walking model uses its stepping sigmas (``LocalizationConfig.walk_step_error``)."""
        return self._t < self._stepping_until

    def _input(self):
        """The active model's input: the window's mean gait velocity (flagged while the gait steps
        onto or off a step), or the skill's input."""
        if self.mode in GAIT_MODES:
            v = self._window.mean_velocity()
            if self.mode == "walk" and abs(v[2]) > self.config.step_vz:
                self._stepping_until = self._t + self.config.step_hold
            return WalkInput(v, stepping=self.stepping)
        u = self.motion_input
        if isinstance(u, SkateInput):
            return dataclasses.replace(u, time_since_push=u.time_since_push + (self._t - self._input_stamp))
        if u is not None:
            return u
        return CarInput(0.0, 0.0) if self.mode == "drive" else SkateInput(0.0, 0.0)

    def _pf_step(self) -> None:
        """40 Hz: analytic propagation over the window (Eqs. 4.27-4.28), gait-only pose too."""
        w = self._window
        if w.duration <= 0:
            return
        t0 = time.perf_counter()
        u = self._input()
        model = self.pf.model
        self.pf.predict(u, w.duration)
        if self.mode in GAIT_MODES:
            self.gait_T = self.gait_T @ w.T  # compose the window's motion
            _, self.gait_cov = model.propagate(matrix_to_pose(self.gait_T), self.gait_cov, u, w.duration)
        w.reset()
        self.timing.pf_steps += 1
        self.timing.pf_seconds += time.perf_counter() - t0

    def _camera(self, image, frame: SensorFrame, control: ControlInput | None) -> None:
        self._pf_step()  # bring the filter to the image time
        T_base_cam = self.kin.transforms(frame.q)[CAMERA_FRAME]
        prior = np.linalg.inv(self._gait_T_at_vo) @ self.gait_T
        self._gait_T_at_vo = self.gait_T.copy()
        r = self.vo.process(image.stamp, image.rgb, image.depth, image.K, T_base_cam, image.depth_range,
                            motion_prior=prior)
        self.vo_result = r
        self.timing.vo_seconds.append(r.seconds)
        self._vo_update(r, self.vo.keyframe_cov, frame, control)

    def _vo_update(self, r: VOResult, keyframe_cov: np.ndarray, frame: SensorFrame,
                   control: ControlInput | None) -> None:
        """One VO frame's feedback (Sec. 4.3.3) and PF update (Eqs. 4.17-4.29), the filter already
        carried to the frame; ``keyframe_cov`` is the VO chain's keyframe covariance."""
        c = self.config
        t0 = time.perf_counter()
        vo_mean = vo_cov = None
        if r.ok and r.status != "init":
            # The VO distribution with its feedback offset; fused with the PF pose when a trigger
            # fires (Sec. 4.3.3, Eqs. 4.10-4.14).
            fb_mean, fb_cov = predict_feedback(self.pf.mean, self.pf.cov, np.zeros(6), r.stamp - self._t)
            vo_mean, vo_cov, self.feedback, reason = feedback_step(
                self.feedback, r.pose, keyframe_cov, r.cov_link, fb_mean, fb_cov)
            if reason is not None:
                self.feedbacks.append((r.stamp, reason))
                self.feedback_count += 1
        obs = Observation(
            vo_mean=vo_mean, vo_cov=vo_cov,
            waist_height=(float(control.target_waist_height) if (control is not None and self.mode in GAIT_MODES)
                          else None),
            sigma_z=c.sigma_z, imu_roll_pitch=quat_xyzw_to_rpy(frame.imu.orientation)[:2],
            sigma_roll_pitch=(c.sigma_roll_pitch, c.sigma_roll_pitch))
        self.pf.update(obs)
        dt = time.perf_counter() - t0
        self.timing.pf_update_seconds.append(dt)
        self.timing.pf_seconds += dt

    def _lidar(self, scan, q: np.ndarray) -> None:
        if self._last_spin is not None and scan.spin_angle < self._last_spin and self._scan_pts:
            self._revolution()
        t0 = time.perf_counter()
        self._last_spin = scan.spin_angle
        T_base_lidar = self.kin.transforms(q)[LIDAR_FRAME]
        T = pose_to_matrix(self.pose) @ T_base_lidar
        pts = lidar_points(scan.ranges, scan.angles, scan.spin_angle, T, (max(scan.range_min, 0.5), scan.range_max))
        c = self.config
        keep = np.abs(pts[:, 2] - c.virtual_scan_height) <= c.virtual_scan_thickness / 2
        self._scan_pts.append(pts[keep])
        self.timing.lidar_seconds += time.perf_counter() - t0

    def _revolution(self) -> None:
        """Once per laser revolution: cut the virtual scan and run the 2-D SLAM (Sec. 4.5.2)."""
        c = self.config
        t0 = time.perf_counter()
        pts = np.concatenate(self._scan_pts) if self._scan_pts else np.zeros((0, 3))
        self._scan_pts = []
        x = self.pose
        ranges = virtual_scan(pts, (x[0], x[1], x[5]), c.virtual_scan_height, c.virtual_scan_thickness,
                              c.virtual_scan_bins)
        prior = se2_compose(self.T_map_odom2, (x[0], x[1], x[5]))
        res = self.matcher.update(ranges, self._scan_angles, prior)
        self.last_match = res
        if res.ok:
            self.T_map_odom2 = se2_compose(res.pose, se2_inverse((x[0], x[1], x[5])))
            self.slam_ok = True
        self.timing.slam_seconds.append(time.perf_counter() - t0)

    def T_map_odom(self) -> np.ndarray:
        """4x4 correction ``map <- odometry origin`` (the SLAM's, identity before its first match)."""
        x, y, yaw = self.T_map_odom2
        return pose_to_matrix(np.array([x, y, 0.0, 0.0, 0.0, yaw]))

    def _write(self, world: WorldModel, t: float) -> None:
        mode = self.mode
        pf_mean = self.pose
        est = {"gait": _estimate(matrix_to_pose(self.gait_T), self.gait_cov, mode, "gait", t),
               "pf": _estimate(pf_mean, self.pf.cov, mode, "pf", t)}
        if self.vo_result is not None:
            est["vo"] = _estimate(self.vo_result.pose, self.vo_result.cov, mode, "vo", self.vo_result.stamp)
        if self.slam_ok:
            T = self.T_map_odom()
            m, S = apply_offset(T, pf_mean, self.pf.cov)
            est["pf_slam"] = _estimate(m, S, mode, "pf_slam", t)
            world.write("odom_correction", T, t)
        self.sources = est
        world.write("pose_sources", PoseSources(est), t)
        if self.config.publish == "gait":
            world.write("pose", est["gait"], t)
        else:
            world.write("pose", est["pf_slam"] if "pf_slam" in est else est["pf"], t)

    # --- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"pf": self.pf.state_dict(), "mode": self.mode, "gait_T": self.gait_T.tolist(),
                "T_map_odom2": self.T_map_odom2.tolist(), "slam_ok": self.slam_ok,
                "started": self._started}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume the estimate and the SLAM correction; the VO chain restarts from the estimate and
        the 2-D map is rebuilt from the next revolutions (it is not part of the checkpoint).

        The correction is applied from the first tick: the published pose stays in ``map`` and does
        not jump back to the odometry frame until the rebuilt map gives the next match."""
        self.pf.load_state_dict(state["pf"])
        self.mode = state.get("mode", "walk")
        self.pf.set_model(self.models[self.mode])
        self.T_map_odom2 = np.asarray(state["T_map_odom2"], dtype=float)
        self.slam_ok = bool(state.get("slam_ok", np.any(self.T_map_odom2 != 0.0)))
        self._initial_pose = self.pf.mean.copy()
        self._initial_cov = self.pf.cov.copy()
        self._started = False

