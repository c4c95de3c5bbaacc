"""The MuJoCo backend: robot + scene, stepped at 1 kHz, implementing ``RobotIO`` at 500 Hz.

``SimBackend`` owns the ``MjModel``/``MjData`` pair and everything physical: the servos (MuJoCo
position actuators), the sensor models with their rates (proprioception every control tick, the
spinning lidar at 40 scans/s via ``mj_multiRay``, the head camera at 10 Hz rendered offscreen with
EGL), the ground-truth motor thermal plant with per-axis servo-off, the scene's mechanisms (door
latch) and the grasp welds. Upper layers see only ``RobotIO``; ``ground_truth()`` is for scoring
and tests and must never feed an estimator or a skill.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from keizoku.robot.description import DRIVES, JOINTS  # noqa: E402
from keizoku.robot_io import (  # noqa: E402
    FT_SENSORS, HANDS, CameraImage, CommandRejected, ImuReading, JointCommand, LidarScan,
    RobotIO, SensorFrame, validate_command)
from keizoku.sim import sensors as S  # noqa: E402
from keizoku.sim.robot import (  # noqa: E402
    CAMERA_HEIGHT, CAMERA_NAME, CAMERA_WIDTH, PHYSICS_DT, add_grasp_welds, robot_spec,
    stand_posture)
from keizoku.sim.scenes import build_scene  # noqa: E402
from keizoku.sim.thermal_plant import ThermalPlant  # noqa: E402

CONTROL_DT = 0.002
_SUBSTEPS = int(round(CONTROL_DT / PHYSICS_DT))
THERMAL_DECIMATION = 10  # thermal plant at 50 Hz
GRASP_DISTANCE = 0.02  # m: palm within this of a grasp frame ...
GRASP_ANGLE = math.radians(10.0)  # ... and within this rotation of it, or the grasp fails


_UNSET = object()
_NEG_WRENCH_LIMITS = -S.WRENCH_LIMITS


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """``idx`` as a slice when it is a contiguous increasing range, else ``idx`` itself."""
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


@dataclass(frozen=True)
class GroundTruth:
    """True state, for scoring and tests only."""

    time: float
    base_position: np.ndarray  # (3,) world
    base_rotation: np.ndarray  # (3, 3) world <- base_link
    base_linear_velocity: np.ndarray  # (3,) world
    base_angular_velocity: np.ndarray  # (3,) base frame
    q: np.ndarray
    com: np.ndarray
    winding_temperature: np.ndarray
    housing_temperature: np.ndarray
    body_poses: dict = field(default_factory=dict)  # name -> (pos, R) for scene objects

    @property
    def yaw(self) -> float:
        R = self.base_rotation
        return math.atan2(R[1, 0], R[0, 0])


@dataclass
class _Timing:
    physics: float = 0.0
    lidar: float = 0.0
    cameras: float = 0.0
    other: float = 0.0


class SimBackend(RobotIO):
    """The simulated robot in a scene.

    Args:
        scene: scene name (``keizoku.sim.scenes.scene_names()``).
        seed: seeds the scene's randomisation and every sensor's noise.
        noise: sensor noise figures (``NoiseConfig.none()`` for exact sensors).
        lidar: simulate the spinning lidar.
        camera: render the head camera (EGL, offscreen).
        thermal_time_scale: multiplies the thermal plant's time (tests shorten thermal time).
    """

    def __init__(self, scene: str = "drc_indoor", seed: int = 0, noise: S.NoiseConfig | None = None,
                 lidar: bool = True, camera: bool = True, thermal_time_scale: float = 1.0):
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        scene_rng = np.random.default_rng([self.seed, 1])
        self.noise = noise if noise is not None else S.NoiseConfig()
        spec = robot_spec()
        self.scene = build_scene(scene, spec, scene_rng)
        self._welds = add_grasp_welds(spec, self.scene.graspables)
        try:
            self.model = spec.compile()
        except Exception as exc:
            raise ValueError(f"scene {scene!r} does not compile: {str(exc).splitlines()[0]}") from None
        self.data = mujoco.MjData(self.model)
        m, d = self.model, self.data
        self._names = tuple(j.name for j in JOINTS)
        self._qadr = np.array([m.joint(n).qposadr[0] for n in self._names])
        self._vadr = np.array([m.joint(n).dofadr[0] for n in self._names])
        self._act = np.array([m.actuator(n).id for n in self._names])
        self._lower = np.array([j.lower for j in JOINTS])
        self._upper = np.array([j.upper for j in JOINTS])
        self._hw_limit = np.array([DRIVES[j.drive].torque_limit_nm for j in JOINTS])
        adr = {m.sensor(i).name: int(m.sensor_adr[i]) for i in range(m.nsensor)}
        self._gyro_adr = np.arange(adr["imu_gyro"], adr["imu_gyro"] + 3)
        self._accel_adr = np.arange(adr["imu_accel"], adr["imu_accel"] + 3)
        self._ft_adr = np.concatenate([np.r_[adr[f"{s}_force"]:adr[f"{s}_force"] + 3,
                                             adr[f"{s}_torque"]:adr[f"{s}_torque"] + 3] for s in FT_SENSORS])
        # Contiguous address ranges (the usual case) as slices: a slice reads a view, an index
        # array gathers a copy; both give the same values.
        self._qsel, self._vsel, self._asel = _as_slice(self._qadr), _as_slice(self._vadr), _as_slice(self._act)
        self._gyro_sel, self._accel_sel = _as_slice(self._gyro_adr), _as_slice(self._accel_adr)
        self._ft_sel = _as_slice(self._ft_adr)
        self._imu_body = m.body("imu_link").id
        self._lidar_site = m.site("head_lidar").id
        self._palm_site = {h: m.site(f"{h}_palm").id for h in HANDS}
        self._base_body = m.body("base_link").id
        self._grasp_sites = {b: [m.site(s).id for s in sites] for b, sites in self.scene.graspables.items()}
        self._weld_id = {k: m.equality(v).id for k, v in self._welds.items()}

        self._place_robot(*self.scene.robot_start)
        q0 = stand_posture()
        self._ctrl = q0.copy()
        d.ctrl[self._act] = q0
        self._hand_closed = {h: False for h in HANDS}
        self._holding: dict[str, str | None] = {h: None for h in HANDS}
        self._servo_on = np.ones(len(self._names), dtype=bool)
        self._brake_q: np.ndarray | None = None

        self.thermal = ThermalPlant(self._names, time_scale=thermal_time_scale)
        self._tau_sq = np.zeros(len(self._names))
        self._thermal_ticks = 0
        self.imu_model = S.ImuModel(self.noise, self.rng, rate_hz=1.0 / CONTROL_DT)
        self._wrench_sigma = S.wrench_sigma(self.noise)
        self._lo_tol, self._hi_tol = self._lower - 1e-6, self._upper + 1e-6  # validate_command's tolerance
        self._limit_applied: object = _UNSET  # the torque limit written to the actuators last
        self._hand_key: tuple | None = None
        self._sigma_for: S.NoiseConfig | None = None  # the noise figures self._sigma was built from
        self._hand_state: dict[str, str] = {}
        self._image_noise = S.NoiseBank(self.rng, CAMERA_HEIGHT * CAMERA_WIDTH * 3)
        self._depth_noise = S.NoiseBank(self.rng, CAMERA_HEIGHT * CAMERA_WIDTH)
        self.lidar_enabled, self.camera_enabled = lidar, camera
        self._beam_angles = S.lidar_beam_angles()
        self._beam_trig = (np.cos(self._beam_angles), np.sin(self._beam_angles))
        self._ray_geomid = np.zeros(S.LIDAR_BEAMS, dtype=np.int32)
        self._ray_dist = np.zeros(S.LIDAR_BEAMS)
        self._next_scan = S.LIDAR_SCAN_PERIOD
        self._next_image = S.CAMERA_PERIOD
        self._pending_scans: list[LidarScan] = []
        self._pending_images: list[CameraImage] = []
        self._gl = None
        self.timing = _Timing()
        self.commands_rejected = 0
        mujoco.mj_forward(m, d)
        self._frame = self._sense()

    # --- RobotIO -------------------------------------------------------------------------------
    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def control_period(self) -> float:
        return CONTROL_DT

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def joint_lower(self) -> np.ndarray:
        return self._lower.copy()

    @property
    def joint_upper(self) -> np.ndarray:
        return self._upper.copy()

    def read(self) -> SensorFrame:
        return self._frame

    def write(self, command: JointCommand) -> None:
        q = np.asarray(command.q_ref, dtype=float)
        # The common command (finite, in range, no torque limit, known hands) passes this one
        # check; anything else goes through validate_command, which names the problem.
        if not (q.shape == self._lower.shape and command.torque_limit is None
                and bool(((q >= self._lo_tol) & (q <= self._hi_tol)).all())  # False for NaN
                and all(h in HANDS for h in command.hand_close)):
            try:
                validate_command(command, self._lower, self._upper, self._names, self._hw_limit)
            except CommandRejected:
                self.commands_rejected += 1
                raise
        self._ctrl = np.minimum(np.maximum(q, self._lower), self._upper)  # np.clip's wrappers cost more
        # The actuators' force range changes only with the torque limit: written when it does.
        if command.torque_limit is not None or self._limit_applied is not None:
            limit = self._hw_limit if command.torque_limit is None else np.minimum(command.torque_limit, self._hw_limit)
            self.model.actuator_forcerange[self._act, 0] = -limit
            self.model.actuator_forcerange[self._act, 1] = limit
            self._limit_applied = None if command.torque_limit is None else limit
        for hand, close in command.hand_close.items():
            self._set_hand(hand, bool(close))

    def tick(self) -> None:
        m, d = self.model, self.data
        t0 = time.perf_counter()
        ctrl = self._ctrl if self._brake_q is None else np.where(self._servo_on, self._brake_q, self._ctrl)
        if self.scene.mechanisms:
            for _ in range(_SUBSTEPS):
                d.ctrl[self._asel] = ctrl
                mujoco.mj_step(m, d)
                for mech in self.scene.mechanisms:
                    mech(m, d)
        else:  # nothing to run between the physics steps: MuJoCo loops them itself
            d.ctrl[self._asel] = ctrl
            mujoco.mj_step(m, d, _SUBSTEPS)
        t1 = time.perf_counter()
        self.timing.physics += t1 - t0
        self._update_thermal()
        t2 = time.perf_counter()
        if self.lidar_enabled:
            while d.time + 1e-9 >= self._next_scan:
                self._pending_scans.append(self._scan(self._next_scan))
                self._next_scan += S.LIDAR_SCAN_PERIOD
        t3 = time.perf_counter()
        self.timing.lidar += t3 - t2
        if self.camera_enabled:
            while d.time + 1e-9 >= self._next_image:
                self._pending_images.append(self._render(self._next_image))
                self._next_image += S.CAMERA_PERIOD
        t4 = time.perf_counter()
        self.timing.cameras += t4 - t3
        self._frame = self._sense()
        self.timing.other += (t2 - t1) + (time.perf_counter() - t4)

    # --- ground truth (scoring/tests only) -----------------------------------------------------
    def ground_truth(self) -> GroundTruth:
        m, d = self.model, self.data
        b = self._base_body
        poses = {}
        for name in self.scene.objects.values():
            try:
                bid = m.body(name).id
            except KeyError:
                continue
            poses[name] = (d.xpos[bid].copy(), d.xmat[bid].reshape(3, 3).copy())
        return GroundTruth(
            time=float(d.time), base_position=d.xpos[b].copy(), base_rotation=d.xmat[b].reshape(3, 3).copy(),
            base_linear_velocity=d.qvel[0:3].copy(), base_angular_velocity=d.qvel[3:6].copy(),
            q=d.qpos[self._qadr].copy(), com=d.subtree_com[b].copy(),
            winding_temperature=self.thermal.winding_temperature.copy(),
            housing_temperature=self.thermal.housing_temperature.copy(), body_poses=poses)

    def fell(self) -> bool:
        """Ground truth fall check for tests: pelvis low or tilted more than 45 degrees."""
        gt = self.ground_truth()
        return bool(gt.base_position[2] < 0.6 or gt.base_rotation[2, 2] < math.cos(math.radians(45)))

    # --- internals -----------------------------------------------------------------------------
    def _place_robot(self, x: float, y: float, yaw: float) -> None:
        m, d = self.model, self.data
        d.qpos[self._qadr] = stand_posture()
        d.qpos[0:3] = [x, y, 1.2]
        d.qpos[3:7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        mujoco.mj_kinematics(m, d)
        sole_z = min(d.body("left_foot").xpos[2], d.body("right_foot").xpos[2])
        d.qpos[2] -= sole_z - 0.0005
        d.qvel[:] = 0.0

    def _sense(self) -> SensorFrame:
        d, n = self.data, self.noise
        nj = len(self._names)
        # One draw per tick for all proprioceptive white noise: encoders, velocities, torques,
        # thermistors, wrenches (in that order).
        w = self.rng.standard_normal(4 * nj + 24)
        if self._sigma_for is not n:  # each draw's sigma, in the draw's order (one multiply)
            self._sigma_for = n
            self._sigma = np.concatenate([np.full(nj, n.encoder_sigma), np.full(nj, n.velocity_sigma),
                                          np.full(nj, n.torque_sigma), np.full(nj, n.thermistor_sigma),
                                          self._wrench_sigma.reshape(-1)])
        w = self._sigma * w
        q = d.qpos[self._qsel] + w[:nj]
        dq = d.qvel[self._vsel] + w[nj:2 * nj]
        tau = d.actuator_force[self._asel] + w[2 * nj:3 * nj]
        thermistor = self.thermal.housing_temperature + w[3 * nj:4 * nj]
        qw, qx, qy, qz = d.xquat[self._imu_body].tolist()
        sd = d.sensordata
        gyro, acc, quat = self.imu_model.measure(sd[self._gyro_sel], sd[self._accel_sel], (qx, qy, qz, qw), CONTROL_DT)
        # MuJoCo's force/torque sensors give what the child exerts on the parent; a real F/T
        # sensor under the sole reports the environment's push on the robot: flip the sign.
        raw = -sd[self._ft_sel].reshape(4, 6)
        wr = np.minimum(np.maximum(raw + w[4 * nj:].reshape(4, 6), _NEG_WRENCH_LIMITS),
                        S.WRENCH_LIMITS)  # np.clip's wrappers cost more
        key = (self._holding["left"], self._holding["right"], self._hand_closed["left"], self._hand_closed["right"])
        if key != self._hand_key:  # the hands' report changes only when a hand closes, opens or grasps
            self._hand_key = key
            self._hand_state = {h: ("holding" if self._holding[h] else "closed" if self._hand_closed[h] else "open")
                                for h in HANDS}
        frame = SensorFrame(
            stamp=float(d.time), joint_names=self._names, q=q, dq=dq, tau=tau,
            imu=ImuReading(gyro=gyro, accel=acc, orientation=quat),
            wrenches=dict(zip(FT_SENSORS, wr)), hand_state=dict(self._hand_state), servo_on=self._servo_on.copy(),
            motor_temperature=thermistor, lidar=tuple(self._pending_scans), camera=tuple(self._pending_images))
        self._pending_scans, self._pending_images = [], []
        return frame

    def _update_thermal(self) -> None:
        # Heating goes with tau^2: accumulate it every tick and step the plant (time constants of
        # minutes) at THERMAL_DECIMATION x the control period with the RMS torque.
        tau = self.data.actuator_force[self._asel]
        self._tau_sq += tau * tau
        self._thermal_ticks += 1
        if self._thermal_ticks < THERMAL_DECIMATION:
            return
        self.thermal.step(np.sqrt(self._tau_sq / self._thermal_ticks), CONTROL_DT * self._thermal_ticks)
        self._tau_sq[:] = 0.0
        self._thermal_ticks = 0
        tripped = self.thermal.tripped
        if tripped.any() and self._servo_on[tripped].any():
            # JAXON's driver: the hot axis loses servo power; every other axis holds where it is.
            newly = tripped & self._servo_on
            self._servo_on &= ~tripped
            if self._brake_q is None:
                self._brake_q = self.data.qpos[self._qadr].copy()
            idx = self._act[newly]
            self.model.actuator_gainprm[idx, 0] = 0.0
            self.model.actuator_biasprm[idx, :3] = 0.0

    def _scan(self, stamp: float) -> LidarScan:
        m, d = self.model, self.data
        spin = (S.LIDAR_SPIN_RATE * stamp) % (2 * math.pi)
        dirs_hub = S.lidar_directions(self._beam_angles, spin, self._beam_trig)
        R = d.site_xmat[self._lidar_site].reshape(3, 3)
        vec = (dirs_hub @ R.T).reshape(-1)
        pnt = d.site_xpos[self._lidar_site].copy()
        mujoco.mj_multiRay(m, d, pnt, vec, None, 1, -1, self._ray_geomid, self._ray_dist, None,
                           S.LIDAR_BEAMS, S.LIDAR_RANGE[1] + 1.0)
        ranges = S.noisy_ranges(self._ray_dist.copy(), self.noise.lidar_sigma, self.rng)
        return LidarScan(stamp=stamp, spin_angle=spin, angles=self._beam_angles, ranges=ranges,
                         range_min=S.LIDAR_RANGE[0], range_max=S.LIDAR_RANGE[1])

    def _ensure_gl(self) -> None:
        if self._gl is not None:
            return
        m = self.model
        ctx = mujoco.GLContext(CAMERA_WIDTH, CAMERA_HEIGHT)
        ctx.make_current()
        con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        scn = mujoco.MjvScene(m, maxgeom=2000)
        scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        scn.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = m.camera(CAMERA_NAME).id
        opt = mujoco.MjvOption()
        rect = mujoco.MjrRect(0, 0, CAMERA_WIDTH, CAMERA_HEIGHT)
        fovy = math.radians(m.cam_fovy[cam.fixedcamid])
        fy = CAMERA_HEIGHT / 2 / math.tan(fovy / 2)
        K = np.array([[fy, 0, CAMERA_WIDTH / 2], [0, fy, CAMERA_HEIGHT / 2], [0, 0, 1.0]])
        self._gl = (ctx, con, scn, cam, opt, rect, K,
                    np.empty((CAMERA_HEIGHT, CAMERA_WIDTH, 3), np.uint8),
                    np.empty((CAMERA_HEIGHT, CAMERA_WIDTH), np.float32),
                    np.empty((CAMERA_HEIGHT, CAMERA_WIDTH), np.float64),  # depth conversion work arrays
                    np.empty((CAMERA_HEIGHT, CAMERA_WIDTH), np.float32))

    def _render(self, stamp: float) -> CameraImage:
        self._ensure_gl()
        ctx, con, scn, cam, opt, rect, K, rgb, depth = self._gl[:9]
        m, d = self.model, self.data
        ctx.make_current()
        mujoco.mjv_updateScene(m, d, opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
        mujoco.mjr_render(rect, scn, con)
        mujoco.mjr_readPixels(rgb, depth, rect, con)
        # One render pass gives both buffers; undo OpenGL's perspective depth to metres.
        extent = m.stat.extent
        near, far = m.vis.map.znear * extent, m.vis.map.zfar * extent
        # z = near * far / (far - depth * (far - near)) in float64, in kept work arrays
        z64, z32 = self._gl[9], self._gl[10]
        np.copyto(z64, depth)
        z64 *= far - near
        np.subtract(far, z64, out=z64)
        np.divide(near * far, z64, out=z64)
        np.copyto(z32, z64, casting="same_kind")
        z = np.flipud(z32)
        img = np.flipud(rgb)
        return CameraImage(
            stamp=stamp,
            rgb=S.noisy_image(img, self.noise.image_sigma, self.noise.exposure_sigma, self._image_noise, self.rng),
            depth=S.stereo_depth(z, self.noise.depth_k, self._depth_noise), K=K.copy(), depth_range=S.DEPTH_RANGE)

    def _set_hand(self, hand: str, close: bool) -> None:
        if close == self._hand_closed[hand]:
            return
        self._hand_closed[hand] = close
        if not close:
            if self._holding[hand] is not None:
                self.data.eq_active[self._weld_id[(hand, self._holding[hand])]] = 0
            self._holding[hand] = None
            return
        body = self._reachable_grasp(hand)
        if body is None:
            return  # closed on nothing: the hand reports "closed", not "holding"
        m, d = self.model, self.data
        eq = self._weld_id[(hand, body)]
        hb = m.body(f"{hand}_hand").id
        ob = m.body(body).id
        # Weld at the current relative pose so engaging does not jerk the object.
        R1, R2 = d.xmat[hb].reshape(3, 3), d.xmat[ob].reshape(3, 3)
        rel_R = R1.T @ R2
        rel_p = R1.T @ (d.xpos[ob] - d.xpos[hb])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rel_R.reshape(-1))
        m.eq_data[eq, 0:3] = 0.0
        m.eq_data[eq, 3:6] = rel_p
        m.eq_data[eq, 6:10] = quat
        m.eq_data[eq, 10] = 1.0
        d.eq_active[eq] = 1
        self._holding[hand] = body

    def _grasp_candidates(self, hand: str):
        """(distance [m], angle [rad], body, site name) from the palm to every grasp frame."""
        d = self.data
        ps = self._palm_site[hand]
        p, R = d.site_xpos[ps], d.site_xmat[ps].reshape(3, 3)
        for body, sites in self._grasp_sites.items():
            for sid in sites:
                dist = float(np.linalg.norm(d.site_xpos[sid] - p))
                cos = (np.trace(R.T @ d.site_xmat[sid].reshape(3, 3)) - 1.0) / 2.0
                yield dist, math.acos(max(-1.0, min(1.0, cos))), body, self.model.site(sid).name

    def _reachable_grasp(self, hand: str) -> str | None:
        """The graspable body whose grasp frame the palm truly reaches (2 cm, 10 deg), if any."""
        ok = [(dist, body) for dist, ang, body, _ in self._grasp_candidates(hand)
              if dist <= GRASP_DISTANCE and ang <= GRASP_ANGLE]
        return min(ok)[1] if ok else None

    def grasp_error(self, hand: str) -> tuple[float, float, str | None]:
        """Distance [m], angle [rad] and name of the nearest grasp frame (tests/diagnostics)."""
        return min(((dist, ang, site) for dist, ang, _, site in self._grasp_candidates(hand)),
                   default=(math.inf, math.inf, None))

    def close(self) -> None:
        if self._gl is not None:
            self._gl[1].free()
            self._gl[0].free()
            self._gl = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
