"""``keizoku bench sim``: the default scene for 10 sim-seconds with every sensor on.

Reports the real-time factor on one core and the share of wall time spent in physics (``mj_step``
with the servos and mechanisms), the lidar (``mj_multiRay`` + noise), the camera (offscreen EGL
render of RGB + depth in one pass, noise) and the rest (thermal plant, proprioceptive sensors).
A bare ``mj_step`` loop on the same model is measured in the same run as the baseline.
"""

from __future__ import annotations

import time

import mujoco

from keizoku.sim.backend import SimBackend
from keizoku.sim.robot import CAMERA_HEIGHT, CAMERA_WIDTH


def bench_sim(seconds: float = 10.0, scene: str = "drc_indoor", seed: int = 0) -> dict:
    sim = SimBackend(scene=scene, seed=seed)
    n = int(round(seconds / sim.control_period))
    t0 = time.perf_counter()
    for _ in range(n):
        sim.tick()
        sim.read()
    wall = time.perf_counter() - t0
    tm = sim.timing
    total = tm.physics + tm.lidar + tm.cameras + tm.other
    # Baseline: the same model stepped bare for the same number of physics steps.
    bare = SimBackend(scene=scene, seed=seed, lidar=False, camera=False)
    steps = int(round(seconds / bare.model.opt.timestep))
    t1 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(bare.model, bare.data)
    bare_wall = time.perf_counter() - t1
    return {
        "real_time_factor": seconds / wall,
        "share": {"physics": tm.physics / total, "lidar": tm.lidar / total,
                  "cameras": tm.cameras / total, "other": tm.other / total},
        "camera_resolution": f"{CAMERA_WIDTH}x{CAMERA_HEIGHT}",
        "camera_rate_hz": 10.0,
        "lidar_scans_per_s": 40.0,
        "sim_seconds": seconds,
        "bare_mj_step_real_time_factor": seconds / bare_wall,
        "ratio_to_bare_mj_step": wall / bare_wall,
    }
