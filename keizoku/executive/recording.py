"""The Rerun recording of a mission (``keizoku run --record FILE.rrd``), on the sim-time timeline.

It shows what the *robot* believes, never the simulator's truth:

* the robot from its model geometry (``keizoku.recording.Recorder``), placed by Pinocchio forward
  kinematics on the *measured* joints (encoders) with the controller's commanded base pose (its
  odometry) - 25 Hz;
* the planned footsteps still to come, and the ones already landed (as planned);
* the stance goals of recognise-and-approach subtrees; the fused pose if localization writes one;
* the tree: a text document of every node's *real* last status each tree tick (recorded by the
  ``TreeTicker`` as each node returned, so a status a parent later invalidated still shows: py_trees
  #132/#331), and a text log line per status change;
* time series: stop time, the speed scale, joint temperatures (when ``joint_temperature`` exists);
* the ``keizoku`` log records (``logging``), as a text log.
"""

from __future__ import annotations

import logging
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

ROBOT_PERIOD_S = 0.04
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
        self.rec.log_robot(poses)
        self._log_footsteps()
        for i, board in enumerate(self._boards):
            g = board.stance_goal.value
            if g is not None:
                self.rec.log(f"world/stance_goal/{i}", rr.Arrows3D(origins=[[g[0], g[1], 0.01]],
                                                                   vectors=[[0.3 * np.cos(g[2]), 0.3 * np.sin(g[2]), 0]],
                                                                   colors=[[240, 200, 40]]))
        est = planar_pose(r.world.value("pose"))
        if est is not None:
            self.rec.log("world/pose_estimate", rr.Arrows3D(origins=[[est[0], est[1], 0.02]],
                                                             vectors=[[0.4 * np.cos(est[2]), 0.4 * np.sin(est[2]), 0]],
                                                             colors=[[60, 160, 255]]))

    def _log_footsteps(self) -> None:
        gait = self.runner.controller.gait
        for entity, steps, color in (("world/footsteps/planned", gait.remaining_footsteps(), [80, 200, 255, 160]),
                                     ("world/footsteps/landed", gait.landed[-6:], [160, 160, 160, 120])):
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
