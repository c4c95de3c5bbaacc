"""A Rerun recording of a simulator run (``keizoku sim --record``): what the simulator shows.

Every body's primitive geoms are logged once in the body frame and moved by its true pose at
25 Hz; lidar scans are drawn where they truly landed and camera images as captured. This is the
simulator's own view (ground truth), not an estimate; ``keizoku run`` records the estimated state.
"""

from __future__ import annotations

import mujoco
import numpy as np
import rerun as rr

from keizoku.recording import Recorder
from keizoku.robot_io import SensorFrame
from keizoku.sim import sensors as S
from keizoku.sim.backend import SimBackend

POSE_PERIOD = 0.04
DEPTH_EVERY = 5


def _quat_xyzw(wxyz: np.ndarray) -> list[float]:
    return [float(wxyz[1]), float(wxyz[2]), float(wxyz[3]), float(wxyz[0])]


class SimRecorder:
    def __init__(self, path: str, sim: SimBackend):
        self.sim = sim
        self.rec = Recorder(path, application_id="keizoku_sim")
        self._next_pose = 0.0
        self._images = 0
        self._bodies = self._log_geometry()

    def _log_geometry(self) -> list[int]:
        m = self.sim.model
        bodies = set()
        G = mujoco.mjtGeom
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            typ = m.geom_type[g]
            size, pos, quat = m.geom_size[g], m.geom_pos[g], _quat_xyzw(m.geom_quat[g])
            rgba = m.geom_rgba[g]
            if m.geom_matid[g] >= 0:
                rgba = m.mat_rgba[m.geom_matid[g]]
            color = [int(255 * c) for c in rgba]
            path = f"world/bodies/{b}/geom{g}"
            if typ == G.mjGEOM_BOX:
                arch = rr.Boxes3D(half_sizes=[size], centers=[pos], quaternions=[quat], colors=[color],
                                  fill_mode="solid")
            elif typ in (G.mjGEOM_CYLINDER, G.mjGEOM_CAPSULE):
                arch = rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], centers=[pos],
                                      quaternions=[quat], colors=[color], fill_mode="solid")
            elif typ == G.mjGEOM_SPHERE:
                arch = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[pos], colors=[color],
                                       fill_mode="solid")
            elif typ == G.mjGEOM_PLANE:
                ext = size[0] if size[0] > 0 else 20.0
                arch = rr.Boxes3D(half_sizes=[[ext, ext if size[1] <= 0 else size[1], 0.001]],
                                  centers=[pos], colors=[[120, 120, 120, 255]], fill_mode="solid")
            else:
                continue
            self.rec.log(path, arch, static=True)
            bodies.add(b)
        return sorted(bodies - {0})

    def update(self, frame: SensorFrame) -> None:
        d = self.sim.data
        self.rec.set_time(frame.stamp)
        if frame.stamp + 1e-9 >= self._next_pose:
            self._next_pose += POSE_PERIOD
            for b in self._bodies:
                self.rec.log(f"world/bodies/{b}", rr.Transform3D(translation=d.xpos[b], mat3x3=d.xmat[b].reshape(3, 3)))
        site = self.sim.model.site("head_lidar").id
        p, R = d.site_xpos[site], d.site_xmat[site].reshape(3, 3)
        for scan in frame.lidar:
            ok = np.isfinite(scan.ranges)
            dirs = S.lidar_directions(scan.angles[ok], scan.spin_angle) @ R.T
            self.rec.set_time(scan.stamp)
            self.rec.log("world/lidar/scan", rr.Points3D(p + dirs * scan.ranges[ok, None], radii=0.01,
                                                         colors=[[40, 200, 80]]))
        for image in frame.camera:
            self.rec.set_time(image.stamp)
            self.rec.log("camera/rgb", rr.Image(image.rgb).compress(jpeg_quality=80))
            self._images += 1
            if self._images % DEPTH_EVERY == 0:  # depth as uint16 mm at 2 Hz keeps files small
                depth = np.nan_to_num(image.depth * 1000.0, nan=0.0).astype(np.uint16)
                self.rec.log("camera/depth", rr.DepthImage(depth, meter=1000.0))

    def close(self) -> None:
        self.rec.close()
