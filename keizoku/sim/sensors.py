"""Sensor models of the simulated robot: noise figures from the thesis appendix (``thesis/ch2.md`` §6).

Each model turns a true quantity into what the hardware would report, with its own noise drawn
from the backend's seeded generator (so a seed reproduces the sensor stream bit for bit):

* encoders and joint torque (torque from motor current, as JAXON's drivers estimate it);
* Xsens MTi-300 IMU: gyro 0.01 deg/s/sqrt(Hz) density and 10 deg/h in-run bias; accelerometer
  8 ug/sqrt(Hz) and 40 ug bias; orientation estimate roll/pitch 0.2 deg typical (slowly varying,
  Gauss-Markov) and yaw 1.0 deg;
* 6-axis F/T: Leptrino plates at the ankles (+-1000/2000 N, +-200 N m), JR3 at the wrists
  (+-600/1200 N, +-40 N m), resolution noise and saturation;
* Hokuyo UTM-30LX-EW in a MultiSense SL: 1081 beams over 270 deg, 0.1-30 m, +-30 mm (sigma 10 mm),
  spun about the head's forward axis;
* stereo depth: sigma growing with z^2 (the MultiSense's +-0.3 mm at 1 m to +-30 mm at 10 m),
  0.4-10 m; colour image with read noise and per-frame exposure gain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEG = math.pi / 180.0


@dataclass(frozen=True)
class NoiseConfig:
    """Noise figures; ``NoiseConfig.none()`` gives a noiseless sensor set for tests."""

    encoder_sigma: float = 5e-6  # rad: motor-side incremental encoder through a 240-460:1 gear
    velocity_sigma: float = 2e-3  # rad/s
    torque_sigma: float = 1.0  # N m (HRP-4R's torque model residual was 1.4 N m)
    gyro_density: float = 0.01 * DEG  # rad/s/sqrt(Hz)
    gyro_bias: float = 10.0 * DEG / 3600.0  # rad/s
    accel_density: float = 8e-6 * 9.81  # m/s^2/sqrt(Hz)
    accel_bias: float = 40e-6 * 9.81  # m/s^2
    tilt_sigma: float = 0.2 * DEG  # orientation estimate, roll/pitch
    yaw_sigma: float = 1.0 * DEG
    orientation_tau: float = 5.0  # s, correlation time of the orientation-estimate error
    foot_force_sigma: float = 1.0  # N (Leptrino 1/2000 of 2000 N)
    foot_moment_sigma: float = 0.1  # N m
    hand_force_sigma: float = 0.1  # N (JR3)
    hand_moment_sigma: float = 0.005  # N m
    lidar_sigma: float = 0.010  # m
    depth_k: float = 3e-4  # sigma = k z^2 [m]
    image_sigma: float = 2.0  # grey levels
    exposure_sigma: float = 0.02  # relative gain per frame
    thermistor_sigma: float = 0.1  # degC

    @staticmethod
    def none() -> "NoiseConfig":
        return NoiseConfig(**{name: 0.0 for name in NoiseConfig.__dataclass_fields__
                              if name != "orientation_tau"})


FOOT_LIMITS = np.array([1000.0, 1000.0, 2000.0, 200.0, 200.0, 200.0])
HAND_LIMITS = np.array([600.0, 600.0, 1200.0, 40.0, 40.0, 40.0])

LIDAR_BEAMS = 1081
LIDAR_FOV = 270.0 * DEG
LIDAR_RANGE = (0.1, 30.0)
LIDAR_SCAN_PERIOD = 1.0 / 40.0
# One revolution takes 40.5 scans, so successive revolutions interleave their scan planes.
LIDAR_SPIN_RATE = 2.0 * math.pi / (40.5 * LIDAR_SCAN_PERIOD)  # rad/s
DEPTH_RANGE = (0.4, 10.0)
CAMERA_PERIOD = 0.1


def lidar_beam_angles(n: int = LIDAR_BEAMS, fov: float = LIDAR_FOV) -> np.ndarray:
    return np.linspace(-fov / 2, fov / 2, n)


def lidar_directions(angles: np.ndarray, spin_angle: float,
                     trig: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Unit beam directions in the hub (``head_lidar``) frame: the laser plane rolled by spin.

    ``trig``: ``(cos(angles), sin(angles))`` if the caller keeps them (the beams are fixed).
    """
    c, s = math.cos(spin_angle), math.sin(spin_angle)
    ca, sa = (np.cos(angles), np.sin(angles)) if trig is None else trig
    return np.stack([ca, sa * c, sa * s], axis=1)


def quat_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (x, y, z, w), w >= 0."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def quat_multiply_xyzw(a, b) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def quat_from_rotvec_xyzw(v) -> np.ndarray:
    th = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if th < 1e-12:
        return np.array([0.5 * v[0], 0.5 * v[1], 0.5 * v[2], 1.0])
    s = math.sin(th / 2) / th
    return np.array([v[0] * s, v[1] * s, v[2] * s, math.cos(th / 2)])


class ImuModel:
    """Gyro/accelerometer white noise and bias; orientation estimate with a Gauss-Markov error."""

    def __init__(self, noise: NoiseConfig, rng: np.random.Generator, rate_hz: float):
        self.noise, self.rng, self.rate = noise, rng, rate_hz
        self.gyro_bias = rng.normal(0.0, noise.gyro_bias, 3)
        self.accel_bias = rng.normal(0.0, noise.accel_bias, 3)
        self.orientation_error = np.zeros(3)  # rotation vector (world frame): roll, pitch, yaw
        bw = math.sqrt(rate_hz / 2.0)
        self._white = np.array([noise.gyro_density * bw] * 3 + [noise.accel_density * bw] * 3)
        self._sig = np.array([noise.tilt_sigma, noise.tilt_sigma, noise.yaw_sigma])

    def measure(self, gyro: np.ndarray, accel: np.ndarray, quat_world_imu, dt: float):
        """Noisy gyro, accelerometer and orientation estimate (``quat_world_imu`` is xyzw).

        Runs every control tick on 3- and 4-vectors, where a numpy call costs more than its
        arithmetic: so Python floats, in the same operations and order as the array form
        (``quat_from_rotvec_xyzw``, ``quat_multiply_xyzw``), giving the same numbers.
        """
        w = self.rng.standard_normal(9).tolist()
        wg0, wg1, wg2, wa0, wa1, wa2 = self._white.tolist()
        g0, g1, g2 = gyro.tolist() if isinstance(gyro, np.ndarray) else (float(x) for x in gyro)
        a0, a1, a2 = accel.tolist() if isinstance(accel, np.ndarray) else (float(x) for x in accel)
        bg0, bg1, bg2 = self.gyro_bias.tolist()
        ba0, ba1, ba2 = self.accel_bias.tolist()
        g = np.array([g0 + bg0 + wg0 * w[0], g1 + bg1 + wg1 * w[1], g2 + bg2 + wg2 * w[2]])
        a = np.array([a0 + ba0 + wa0 * w[3], a1 + ba1 + wa1 * w[4], a2 + ba2 + wa2 * w[5]])
        # First-order Gauss-Markov error with stationary sigma = the tilt/yaw figures.
        phi = math.exp(-dt / self.noise.orientation_tau)
        r = math.sqrt(1 - phi * phi)
        s0, s1, s2 = self._sig.tolist()
        e0, e1, e2 = self.orientation_error.tolist()
        e0, e1, e2 = phi * e0 + s0 * r * w[6], phi * e1 + s1 * r * w[7], phi * e2 + s2 * r * w[8]
        self.orientation_error = np.array([e0, e1, e2])
        # quat_from_rotvec_xyzw(e)
        th = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if th < 1e-12:
            ax, ay, az, aw = 0.5 * e0, 0.5 * e1, 0.5 * e2, 1.0
        else:
            sn = math.sin(th / 2) / th
            ax, ay, az, aw = e0 * sn, e1 * sn, e2 * sn, math.cos(th / 2)
        # quat_multiply_xyzw(a, quat_world_imu), then normalised
        bx, by, bz, bw = (float(x) for x in quat_world_imu)
        qx = aw * bx + ax * bw + ay * bz - az * by
        qy = aw * by - ax * bz + ay * bw + az * bx
        qz = aw * bz + ax * by - ay * bx + az * bw
        qw = aw * bw - ax * bx - ay * by - az * bz
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        q = np.array([qx / n, qy / n, qz / n, qw / n])
        return g, a, (q if q[3] >= 0 else -q)


def wrench_sigma(noise: NoiseConfig) -> np.ndarray:
    """(4, 6) noise sigmas of the F/T sensors in ``FT_SENSORS`` order (feet, then hands)."""
    foot = [noise.foot_force_sigma] * 3 + [noise.foot_moment_sigma] * 3
    hand = [noise.hand_force_sigma] * 3 + [noise.hand_moment_sigma] * 3
    return np.array([foot, foot, hand, hand])


WRENCH_LIMITS = np.stack([FOOT_LIMITS, FOOT_LIMITS, HAND_LIMITS, HAND_LIMITS])


def noisy_ranges(true_dist: np.ndarray, sigma: float, rng: np.random.Generator,
                 range_limits: tuple[float, float] = LIDAR_RANGE) -> np.ndarray:
    """Lidar ranges with Gaussian noise; NaN for no return or outside the sensor's range."""
    r = np.where(true_dist < 0, np.nan, true_dist)  # mj_multiRay gives -1 for no hit
    r = r + rng.normal(0.0, sigma, r.shape)
    r[(r < range_limits[0]) | (r > range_limits[1])] = np.nan
    return r


class NoiseBank:
    """Pre-drawn standard-normal noise, read at a random offset each frame.

    Drawing 600k fresh normals per image costs about 8 ms; a bank four frames long read at a
    fresh random offset per frame costs a copy, and the pattern still changes from frame to frame.
    """

    def __init__(self, rng: np.random.Generator, size: int, frames: int = 4):
        self.rng, self.size = rng, size
        self.bank = rng.standard_normal(size * frames, dtype=np.float32)
        self._scratch: dict[tuple, np.ndarray] = {}
        self._scaled_bank: tuple | None = None  # (scale, scale * bank)

    def draw(self, scale: np.float32 | None = None) -> np.ndarray:
        """One frame of noise; ``scale * noise`` if ``scale`` is given, from a bank scaled once
        (the same products as scaling each frame, without a frame-sized multiply per frame)."""
        start = int(self.rng.integers(0, self.bank.size - self.size))
        bank = self.bank if scale is None else self._scaled(scale)
        return bank[start:start + self.size]

    def _scaled(self, scale: np.float32) -> np.ndarray:
        s = self._scaled_bank
        if s is None or s[0] != scale:
            s = self._scaled_bank = (scale, scale * self.bank)
        return s[1]

    def scratch(self, shape: tuple, dtype, slot: int = 0) -> np.ndarray:
        """A work array kept between frames (its contents are not kept): the image noise makes
        several frame-sized temporaries per frame, and fresh ones cost page faults every time."""
        key = (tuple(shape), np.dtype(dtype).str, slot)
        buf = self._scratch.get(key)
        if buf is None:
            buf = self._scratch[key] = np.empty(shape, dtype)
        return buf


def stereo_depth(depth: np.ndarray, k: float, bank: NoiseBank | None,
                 depth_range: tuple[float, float] = DEPTH_RANGE) -> np.ndarray:
    """Depth image as a stereo head delivers it: sigma = k z^2, NaN outside its range."""
    z = depth.astype(np.float32)
    if k > 0 and bank is not None:
        # z += k * z * z * noise, evaluated left to right as written, in a kept work array
        tmp = np.multiply(np.float32(k), z, out=bank.scratch(z.shape, np.float32))
        tmp *= z
        tmp *= bank.draw().reshape(z.shape)
        z += tmp
    z[(z < depth_range[0]) | (z > depth_range[1])] = np.nan
    return z


def noisy_image(rgb: np.ndarray, sigma: float, exposure_sigma: float, bank: NoiseBank | None,
                rng: np.random.Generator) -> np.ndarray:
    """Colour image with read noise and a per-frame exposure gain."""
    if (sigma <= 0 and exposure_sigma <= 0) or bank is None:
        return rgb.copy()
    gain = np.float32(1.0 + rng.normal(0.0, exposure_sigma))
    img = bank.scratch(rgb.shape, np.float32)  # the float image: a kept work array
    np.copyto(img, rgb)
    img *= gain
    img += bank.draw(np.float32(sigma)).reshape(img.shape)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)
