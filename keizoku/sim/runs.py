"""Simulator-only runs: the robot standing under its servo (``keizoku sim`` and the early demo)."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from keizoku.sim.backend import SimBackend


@dataclass
class StandingSummary:
    scene: str
    seed: int
    sim_seconds: float
    wall_seconds: float
    real_time_factor: float
    fell: bool
    pelvis_height_m: float
    pelvis_tilt_deg: float
    pelvis_drift_m: float
    lidar_scans: int
    camera_images: int
    max_winding_c: float
    record: str | None

    def line(self) -> str:
        state = "FELL" if self.fell else "standing"
        rec = f", recording {self.record}" if self.record else ""
        return (f"scene {self.scene} seed {self.seed}: {self.sim_seconds:.1f} s simulated in "
                f"{self.wall_seconds:.1f} s (real-time factor {self.real_time_factor:.2f}); robot {state} "
                f"(pelvis {self.pelvis_height_m:.3f} m, tilt {self.pelvis_tilt_deg:.2f} deg, drift "
                f"{100 * self.pelvis_drift_m:.1f} cm); {self.lidar_scans} lidar scans, {self.camera_images} "
                f"images; hottest winding {self.max_winding_c:.1f} C{rec}")

    def as_dict(self) -> dict:
        return asdict(self)


def run_standing(scene: str = "drc_indoor", seed: int = 0, seconds: float = 10.0, record: str | None = None,
                 lidar: bool = True, camera: bool = True, backend: SimBackend | None = None) -> StandingSummary:
    """Step ``scene`` with the servo holding the standing posture; optionally record it to Rerun."""
    sim = backend or SimBackend(scene=scene, seed=seed, lidar=lidar, camera=camera)
    recorder = None
    if record:
        from keizoku.sim.record import SimRecorder
        recorder = SimRecorder(record, sim)
    start = sim.ground_truth().base_position.copy()
    n_ticks = int(round(seconds / sim.control_period))
    scans = images = 0
    fell = False
    t0 = time.perf_counter()
    for k in range(n_ticks):
        sim.tick()
        frame = sim.read()
        scans += len(frame.lidar)
        images += len(frame.camera)
        if recorder is not None:
            recorder.update(frame)
        if k % 50 == 0 and sim.fell():
            fell = True
            break
    wall = time.perf_counter() - t0
    if recorder is not None:
        recorder.close()
    gt = sim.ground_truth()
    fell = fell or sim.fell()
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, gt.base_rotation[2, 2]))))
    return StandingSummary(
        scene=scene, seed=seed, sim_seconds=gt.time, wall_seconds=wall,
        real_time_factor=gt.time / wall if wall > 0 else float("inf"), fell=fell,
        pelvis_height_m=float(gt.base_position[2]), pelvis_tilt_deg=tilt,
        pelvis_drift_m=float(np.linalg.norm(gt.base_position[:2] - start[:2])),
        lidar_scans=scans, camera_images=images, max_winding_c=float(gt.winding_temperature.max()),
        record=record)
