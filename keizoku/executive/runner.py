"""The runner: one clock driving the backend, the controller, the estimators and the tree.

``Runner`` owns everything of one run: the backend (it builds a ``SimBackend`` unless given one),
the ``WholeBodyController``, the ``WorldModel``, the estimators (``add_estimator``) and the
mission's behaviour tree. One control tick (:meth:`Runner.step`) is, in this fixed order:

1. the controller ticks (reads the newest sensor frame, writes joint references);
2. the backend ticks (physics at 1 kHz inside it, sensors at their rates);
3. the runner writes ``control`` and ``joint_state`` to the world model (every tick, see
   ``keizoku.executive.telemetry``);
4. each estimator whose period has come runs, in the order they were added
   (``update(frame, control_status, world)``);
5. the resource arbiter releases halted skills that have come to rest;
6. every 0.1 s of sim time (10 Hz) the tree ticks; stop time is accounted.

The tree starts once the controller has blended into its stance (``RunPhase.STARTING``); the
mission's time runs from that first tree tick. When the tree ends the runner keeps ticking until
every halted skill has brought the body to rest (a walk finishes its step), then it is done.

*Stepped* mode (the default) runs all of this in the caller's thread: the same seed gives the
same run, bit for bit. *Real-time* mode paces the same loop to the wall clock and hands the tree
tick, and estimators marked ``worker = True``, to a worker thread (``keizoku.executive.clock``);
the controller API then takes a lock so a tree tick never interleaves with a controller tick.

Safety stops: a fall, or running past ``max_seconds``, stops the tree with that reason (the same
preemption as an operator's :meth:`Runner.request_stop`).
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from keizoku.control.wbc import ControlState, WholeBodyController
from keizoku.robot.description import JOINT_NAMES
from keizoku.executive.behaviours import OperatorStop, StopRequest
from keizoku.executive.clock import MultiRateClock, Pacer, Rate, Worker
from keizoku.executive.common import (
    DEFAULT_SCENE, SETTLE_LIMIT_S, TREE_PERIOD_S, RunPhase, Status, Style)
from keizoku.executive.loader import Mission, MissionContext, load_mission
from keizoku.executive.plugins import SkillRegistry, registry
from keizoku.executive.summary import LocalizationScorer, Summary, estimated_pose
from keizoku.executive.telemetry import ControlSummary, JointState
from keizoku.executive.tree import TreeTicker
from keizoku.robot_io import RobotIO
from keizoku.skills.base import (
    PROGRESS_CATEGORIES, ControllerHandle, ResourceArbiter, SkillBehaviour, SkillContext, joint_temperatures)
from keizoku.world_model.estimator import Estimator
from keizoku.world_model.store import WorldModel

log = logging.getLogger(__name__)

CHECKPOINT_MODULE = "keizoku.world_model.checkpoint"
FALL_GRACE_S = 0.5  # s after a fall before the runner stops a tree that did not stop itself


class RunnerError(ValueError):
    """A run that cannot start; ``str()`` is one line."""


def load_checkpoint(directory: str | Path) -> Any:
    """``keizoku.world_model.checkpoint.load_latest(directory)``; a one-line error if it cannot."""
    try:
        module = importlib.import_module(CHECKPOINT_MODULE)
    except ModuleNotFoundError as exc:
        if exc.name in (CHECKPOINT_MODULE, "keizoku.world_model"):
            raise RunnerError(f"cannot resume from {directory}: world-model checkpoints are not implemented yet "
                              f"({CHECKPOINT_MODULE} does not exist)") from None
        raise
    if not hasattr(module, "load_latest"):
        raise RunnerError(f"cannot resume from {directory}: {CHECKPOINT_MODULE} has no load_latest()")
    return module.load_latest(directory)


@contextlib.contextmanager
def _quiet_native_stderr():
    """Silence what native libraries print on fd 2 (PlaCo's self-collision notes at load).

    Python exceptions still propagate; ``KEIZOKU_DEBUG=1`` keeps everything.
    """
    if os.environ.get("KEIZOKU_DEBUG"):
        yield
        return
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _field(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


class Runner:
    """One mission run on one backend.

    Args:
        mission: a mission name, a tree file path, or a loaded :class:`Mission`.
        scene: the scene (default: the mission's own, else ``drc_indoor``); ignored with ``backend``.
        seed: the backend's seed.
        style: ``during`` (recognise while moving) or ``stop`` (stop and recognise).
        realtime: pace to the wall clock, slow components in a worker thread.
        record: a Rerun recording file (``.rrd``) to write, or None.
        resume: a checkpoint directory to resume from (``keizoku.world_model.checkpoint``).
        backend: a ready backend (tests pass one without cameras); the runner owns it either way.
        sensors: with no ``backend``: simulate the lidar and the cameras.
        max_seconds: stop the mission after this many sim seconds (default: the mission's).
        skills: the skill registry (default: discovered from entry points and KEIZOKU_SKILL_PATH).
        default_estimators: add the world model's estimators: always the joint-temperature
            estimator; and, when the runner builds a simulator with its sensors on, localization
            (particle filter + visual odometry + virtual-scan SLAM), the accumulated map and the
            recognisers of the mission's ``TARGETS`` (door, valve, box; all by default), in that
            order (the map places scans with the pose localization just wrote; the recognisers
            read the map).
        thermal_limiter: hand the world model's per-joint torque limits (Eq. 3.14, from the
            joint-temperature estimator) to the controller's thermal torque limiter every tree
            tick (thesis ch. 3 §4-5): it acts only on a joint whose torque exceeds its limit.
        localization: ``fused`` (the default estimators above) or ``gait``: localization
            publishes the gait generator's odometry alone (no visual odometry, no SLAM), so the
            map, the recognisers and the skills run on it (the thesis's feed-forward baseline,
            ch. 6 §3.2).
        checkpoint: write world-model checkpoints into this directory every
            ``checkpoint_period`` sim seconds and at the end (default: the ``resume`` directory
            when resuming, so a resumed run keeps checkpointing; else none).
        checkpoint_period: sim seconds between checkpoints.
    """

    def __init__(self, mission: str | Path | Mission, scene: str | None = None, seed: int = 0,
                 style: str | Style = "during", realtime: bool = False, record: str | Path | None = None,
                 resume: str | Path | None = None, backend: RobotIO | None = None, *, sensors: bool = True,
                 max_seconds: float | None = None, skills: SkillRegistry | None = None,
                 default_estimators: bool = True, localization: str = "fused",
                 checkpoint: str | Path | None = None, checkpoint_period: float = 5.0,
                 thermal_limiter: bool = True):
        if localization not in ("fused", "gait"):
            raise RunnerError(f"unknown localization {localization!r}; use fused or gait")
        self.localization = localization
        self.thermal_limiter = bool(thermal_limiter)
        self._limits_version = -1
        self._limit_order: Any = None
        self.skills = skills if skills is not None else registry()
        self.mission = mission if isinstance(mission, Mission) else load_mission(mission, self.skills)
        self.style = Style(style)
        self.seed = int(seed)
        self._checkpoint = load_checkpoint(resume) if resume else None  # fail before building a simulator
        built_backend = backend is None
        if backend is None:
            from keizoku.sim.backend import SimBackend

            scene = scene or self.mission.scene or DEFAULT_SCENE
            backend = SimBackend(scene=scene, seed=self.seed, lidar=sensors, camera=sensors)
        self.backend = backend
        self.scene = getattr(getattr(backend, "scene", None), "name", None) or scene or "?"
        with _quiet_native_stderr():
            self.controller = WholeBodyController(backend)
        self.world = WorldModel()
        self.clock = MultiRateClock(backend)
        self.realtime = bool(realtime)
        self._lock = threading.RLock() if self.realtime else None
        self.arbiter = ResourceArbiter()
        self.context = SkillContext(controller=ControllerHandle(self.controller, self._lock), world=self.world,
                                    clock=self.clock.sim, resources=self.arbiter,
                                    logger=logging.getLogger("keizoku.skills"))
        self.stop_request = StopRequest()
        inner = self.mission.build(MissionContext(self.context, self.skills, self.style))
        self.root = OperatorStop(name=f"{self.mission.name}/operator_stop", child=inner, request=self.stop_request)
        self.tree = TreeTicker(self.root, self.clock.sim)
        self._movers = [n for n in self.tree.nodes
                        if isinstance(n, SkillBehaviour) and n.skill.category in PROGRESS_CATEGORIES]
        self.tree.on_new_node.append(self._track_new_node)
        self.tree_rate: Rate = self.clock.add("tree", TREE_PERIOD_S)
        self.estimators: list[tuple[Estimator, Rate]] = []
        self.max_seconds = float(max_seconds if max_seconds is not None else self.mission.max_seconds)
        self.phase = RunPhase.STARTING
        self.t_start: float | None = None
        self.t_end: float | None = None
        self.stop_time_s = 0.0
        self.max_temperature_c: float | None = None
        self.scorer: LocalizationScorer | None = None
        self.status = None  # the last ControlStatus
        self._fell_at: float | None = None
        self._abort_reason: str | None = None
        self.on_tree_tick: list[Callable[["Runner"], None]] = []
        self._estimator_states: dict[str, Any] = {}
        if self._checkpoint is not None:
            self._restore(self._checkpoint)
        if default_estimators:
            self._add_default_estimators(with_sensors=built_backend and sensors)
        self.checkpointer = None
        if checkpoint or resume:
            from keizoku.world_model.checkpoint import Checkpointer

            self.checkpointer = Checkpointer(checkpoint or resume, period=checkpoint_period)
        self._checkpoint_failed = False
        self.worker = Worker() if self.realtime else None
        self.pacer = Pacer() if self.realtime else None
        self._wall0 = time.perf_counter()
        self._wall_end: float | None = None
        self.recorder = None
        if record:
            from keizoku.executive.recording import MissionRecorder

            self.recorder = MissionRecorder(record, self)
        log.info("mission %s (%s) on %s, seed %d, style %s%s", self.mission.name, self.mission.source, self.scene,
                 self.seed, self.style.value, ", real time" if self.realtime else "")

    # --- composition ---------------------------------------------------------------------------
    def _add_default_estimators(self, with_sensors: bool) -> None:
        from keizoku.world_model.estimators import MapBuilder, StandingCloudBuilder, ThermalEstimatorNode

        self.add_estimator(ThermalEstimatorNode())
        if with_sensors:
            from keizoku.world_model.localization.node import LocalizationConfig, LocalizationNode

            fused = self.localization == "fused"
            # gait: the same node without VO and SLAM, publishing the gait generator's odometry
            # as the pose, so the map, the recognisers and the skills all run on it.
            self.add_estimator(LocalizationNode(config=LocalizationConfig(
                seed=self.seed, use_vo=fused, use_slam=fused, publish=self.localization)))
            self.add_estimator(MapBuilder())
            self.add_estimator(StandingCloudBuilder())
            from keizoku.skills.recognition import recognition_estimators

            module = self.mission.module
            regions = getattr(module, "TARGET_REGIONS", None) if module is not None else None
            try:
                recognisers = recognition_estimators(self.recognised_targets(), regions)
            except ValueError as exc:
                raise RunnerError(f"mission {self.mission.name}: TARGET_REGIONS: {exc}") from None
            for est in recognisers:
                self.add_estimator(est)

    def recognised_targets(self) -> tuple[str, ...] | None:
        """The targets the mission needs recognised: its ``TARGETS`` (Python trees), else all."""
        targets = getattr(self.mission.module, "TARGETS", None) if self.mission.module is not None else None
        return tuple(targets) if targets is not None else None

    def _track_new_node(self, node: Any) -> None:
        if isinstance(node, SkillBehaviour) and node.skill.category in PROGRESS_CATEGORIES:
            self._movers.append(node)

    def add_estimator(self, estimator: Estimator) -> None:
        """Run ``estimator`` every ``estimator.period`` s of sim time, after those added before it."""
        rate = self.clock.add(f"estimator:{estimator.name}", estimator.period)
        state = self._estimator_states.get(estimator.name)
        if state is not None:
            estimator.load_state_dict(state)
        self.estimators.append((estimator, rate))

    def request_stop(self, reason: str = "stop") -> None:
        """An operator stop: at the next tree tick the tree is halted (skills stop safely) and fails."""
        log.info("operator stop requested: %s", reason)
        self.stop_request.request(reason)

    # --- the loop ------------------------------------------------------------------------------
    @property
    def now(self) -> float:
        return self.clock.now

    @property
    def done(self) -> bool:
        return self.phase is RunPhase.DONE

    @property
    def mission_time(self) -> float:
        if self.t_start is None:
            return 0.0
        return (self.t_end if self.t_end is not None else self.now) - self.t_start

    def step(self) -> None:
        """Advance one control tick (see the module docstring for the order)."""
        if self.phase is RunPhase.DONE:
            return
        if self._lock is not None:
            with self._lock:
                status = self.controller.tick()
        else:
            status = self.controller.tick()
        self.status = status
        self.clock.advance()
        frame = self.backend.read()
        now = frame.stamp
        self.world.write("control", ControlSummary.from_status(status, self.controller.gait.walking), status.stamp)
        self.world.write("joint_state", JointState.from_frame(frame), frame.stamp)
        for est, rate in self.estimators:
            if rate.due(now):
                if self.worker is not None and getattr(est, "worker", False):
                    self.worker.submit(rate.name, lambda e=est, f=frame, s=status: e.update(f, s, self.world))
                else:
                    est.update(frame, status, self.world)
        self.arbiter.poll()
        if self.checkpointer is not None:
            self._save_checkpoint(now)

        if self.phase is RunPhase.STARTING:
            if self.controller.state is ControlState.FALLEN:
                self._abort(now, f"the robot fell before the mission started: {self.controller.fall_reason}")
                return
            if self.controller.state is not ControlState.STARTING:
                self._begin(now)
        if self.phase is RunPhase.RUNNING:
            self._running_tick(now)
        elif self.phase is RunPhase.SETTLING:
            if (not self.arbiter.settling and self.context.controller.at_rest()) or now - self.t_end > SETTLE_LIMIT_S:
                if self.arbiter.settling:
                    log.warning("halted skills still not at rest %.0f s after the tree ended", SETTLE_LIMIT_S)
                self._finish()
        if self.recorder is not None:
            self.recorder.update(now)
        if self.pacer is not None:
            self.pacer.wait(now)

    def _begin(self, now: float) -> None:
        self.phase = RunPhase.RUNNING
        self.t_start = now
        self.tree_rate.restart(now)
        self.scorer = LocalizationScorer(self.backend, self.controller)  # scoring only
        if self.pacer is not None:
            self.pacer.start(now)
        log.info("t=%.2f controller standing; tree %s starts", now, self.mission.name)

    def _abort(self, now: float, reason: str) -> None:
        log.warning("t=%.2f %s", now, reason)
        self._abort_reason = reason
        self.t_start = self.t_end = now
        self._finish()

    def _running_tick(self, now: float) -> None:
        # Safety stops, seen by the tree at its next tick. A fall is left to the tree's own fall
        # guard for FALL_GRACE_S first, so a mission that handles falls reports its own reason.
        if self.controller.state is ControlState.FALLEN:
            if self._fell_at is None:
                self._fell_at = now
            elif now - self._fell_at >= FALL_GRACE_S:
                self.stop_request.request(self.controller.fall_reason or "fall", kind="robot fell")
        if now - self.t_start > self.max_seconds + 1e-9:
            self.stop_request.request(f"not finished within {self.max_seconds:g} s", kind="time limit")
        if self.tree_rate.due(now):
            if self.worker is not None:
                self.worker.submit("tree", self._tick_tree)
            else:
                self._tick_tree()
        if not any(m.status is Status.RUNNING and m.making_progress() for m in self._movers):
            self.stop_time_s += self.clock.control_period
        if self.root.status in (Status.SUCCESS, Status.FAILURE) and not (self.worker and self.worker.busy("tree")):
            self.t_end = now
            self.tree.close_all()
            self.phase = RunPhase.SETTLING
            log.info("t=%.2f tree %s: %s%s", now, self.mission.name, self.root.status.value,
                     "" if self.root.status is Status.SUCCESS else f" ({self.tree.failure_reason()})")

    def _apply_torque_limits(self) -> None:
        entry = self.world.get("joint_temperature")
        if entry is None or entry.version == self._limits_version:
            return
        self._limits_version = entry.version
        th = entry.value
        if self._limit_order is None:
            index = {n: i for i, n in enumerate(th.names)}
            self._limit_order = [index[n] for n in JOINT_NAMES]  # the controller's joint order
        limits = th.torque_limit[self._limit_order]
        if self._lock is not None:
            with self._lock:
                self.controller.set_torque_limits(limits)
        else:
            self.controller.set_torque_limits(limits)

    def _tick_tree(self) -> None:
        if self.thermal_limiter:
            self._apply_torque_limits()
        self.tree.tick()
        got = joint_temperatures(self.world.value("joint_temperature"))
        if got is not None and got[1].size:
            t = float(got[1].max())
            self.max_temperature_c = t if self.max_temperature_c is None else max(self.max_temperature_c, t)
        for fn in self.on_tree_tick:
            fn(self)

    def _save_checkpoint(self, now: float, force: bool = False) -> None:
        """Checkpoint the world model and the estimators (``keizoku.world_model.checkpoint``); a
        failure (disk full) is logged once and the run goes on."""
        from keizoku.world_model.checkpoint import CheckpointError

        ests = [e for e, _ in self.estimators]
        try:
            if force:
                self.checkpointer.save(self.world, ests, now)
            else:
                self.checkpointer.maybe_save(self.world, ests, now)
        except CheckpointError as exc:
            if not self._checkpoint_failed:
                log.warning("t=%.2f checkpoint not written: %s", now, exc)
            self._checkpoint_failed = True

    def _finish(self) -> None:
        if self.checkpointer is not None:
            self._save_checkpoint(self.now, force=True)
        self.phase = RunPhase.DONE
        self._wall_end = time.perf_counter()
        if self.worker is not None:
            self.worker.close()
        if self.recorder is not None:
            self.recorder.update(self.now, force=True)
            self.recorder.close()

    def run_until(self, until: Callable[["Runner"], bool] | float, timeout: float | None = None) -> bool:
        """Step until ``until(runner)`` is true, or sim time reaches ``until`` (a number).

        Args:
            until: a predicate on the runner, or an absolute sim time [s].
            timeout: give up after this many sim seconds from now.

        Returns:
            Whether the condition was met (False on timeout, or if the run ended first).
        """
        if callable(until):
            pred = until
        else:
            t = float(until)
            pred = lambda r: r.now >= t - 1e-9  # noqa: E731
        deadline = self.now + timeout if timeout is not None else float("inf")
        while not pred(self):
            if self.done or self.now >= deadline - 1e-9:
                return bool(pred(self))
            self.step()
        return True

    def run(self, progress: Callable[["Runner"], None] | None = None) -> Summary:
        """Run to the end (the tree's result, then rest); return the summary.

        Args:
            progress: called after every tree tick (the command line's progress display).
        """
        if progress is not None:
            self.on_tree_tick.append(progress)
        try:
            while not self.done:
                self.step()
        finally:
            if progress is not None:
                self.on_tree_tick.remove(progress)
        return self.summary()

    def close(self) -> None:
        """Stop the worker and close the recording (a run abandoned before it ended)."""
        if self.worker is not None:
            self.worker.close()
            self.worker = None
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None

    def __enter__(self) -> "Runner":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- results -------------------------------------------------------------------------------
    def summary(self) -> Summary:
        root_status = self.root.status
        wall = (self._wall_end or time.perf_counter()) - self._wall0
        loc = None
        if self.scorer is not None:
            loc = self.scorer.error(estimated_pose(self.world, self.controller))
        return Summary(
            mission=self.mission.name, scene=self.scene, seed=self.seed, style=self.style.value,
            success=root_status is Status.SUCCESS,
            failure_reason=None if root_status is Status.SUCCESS else (
                self.tree.failure_reason() if root_status is Status.FAILURE else
                self._abort_reason or "the mission did not finish"),
            per_task_durations={k: round(v, 6) for k, v in self.tree.durations.items()},
            total_time_s=self.mission_time, stop_time_s=self.stop_time_s,
            max_joint_temperature_c=self.max_temperature_c, localization_error=loc,
            sim_time_s=self.now, wall_time_s=wall, real_time_factor=self.now / wall if wall > 0 else 0.0,
            realtime=self.realtime, tree_ticks=self.tree.count,
            overruns=dict(self.worker.overruns) if self.worker is not None else {})

    def current_tasks(self) -> list[str]:
        return self.tree.running_tasks()

    # --- resume --------------------------------------------------------------------------------
    def _restore(self, checkpoint: Any) -> None:
        """Apply what ``load_latest`` returned.

        Accepted shapes (the checkpoint module is issue 4's): an object with
        ``restore(world, runner)``; or an object/mapping with ``entries`` (key -> Entry),
        ``stamp`` and optionally ``estimators`` (estimator name -> state dict, applied when the
        estimator is added).
        """
        if checkpoint is None:
            raise RunnerError("no checkpoint to resume from")
        if hasattr(checkpoint, "restore") and callable(checkpoint.restore):
            checkpoint.restore(self.world, self)
            return
        entries = _field(checkpoint, "entries") or _field(checkpoint, "world")
        if entries:
            self.world.restore(entries, float(_field(checkpoint, "stamp", 0.0)))
        self._estimator_states = dict(_field(checkpoint, "estimators", {}) or {})
        log.info("resumed %d world-model entries", len(entries or {}))
