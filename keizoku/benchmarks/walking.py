"""Walking trials scored by ground truth: ``keizoku bench walk`` and the controller's acceptance tests.

A trial builds the simulated robot and the whole-body controller, lets it settle into its stance,
walks a footstep plan and scores every landing against its planned pose and the end of the walk
against the planned end pose. Ground truth is used here only, for scoring: the controller never
sees it. The gait frame (the controller's odometry frame) is tied to the world by the true sole
poses at the start of the walk.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from keizoku.control.footsteps import Footstep, footsteps_towards
from keizoku.control.wbc import ControllerParams, WholeBodyController
from keizoku.sim.backend import SimBackend

SETTLE_S = 2.0


@dataclass
class Landing:
    """One foot's landing against its plan (by ground truth).

    ``xy_error_m`` is absolute (it includes the walk's accumulated odometry drift);
    ``step_error_m`` is the landing relative to the stance foot it stepped from, against the same
    relative placement in the plan: the step's own accuracy, what a stabiliser's tolerance is for.
    """

    side: str
    xy_error_m: float
    z_error_m: float
    tilt_deg: float
    yaw_error_deg: float
    step_error_m: float = 0.0


@dataclass
class WalkResult:
    fell: bool
    fall_reason: str | None
    landings: list[Landing]
    end_error_m: float
    end_yaw_error_deg: float
    sim_seconds: float
    wall_seconds: float
    tick_us: list[float] = field(default_factory=list)  # controller tick, wall clock
    tick_cpu_us: list[float] = field(default_factory=list)  # the same ticks, process time

    @property
    def max_landing_error_m(self) -> float:
        return max((math.hypot(l.xy_error_m, l.z_error_m) for l in self.landings), default=0.0)

    @property
    def max_step_error_m(self) -> float:
        return max((l.step_error_m for l in self.landings), default=0.0)

    @property
    def max_landing_height_error_m(self) -> float:
        return max((abs(l.z_error_m) for l in self.landings), default=0.0)

    @property
    def max_landing_tilt_deg(self) -> float:
        return max((l.tilt_deg for l in self.landings), default=0.0)

    @property
    def real_time_factor(self) -> float:
        return self.sim_seconds / self.wall_seconds if self.wall_seconds > 0 else math.inf


class GroundTruthScorer:
    """Maps the controller's gait frame onto the world with the true soles at one instant."""

    def __init__(self, sim: SimBackend, wbc: WholeBodyController):
        self.sim = sim
        left, right = wbc.gait.standing_feet()
        (pl, Rl), (pr, Rr) = self.sole("left"), self.sole("right")
        yaw_w = math.atan2(Rl[1, 0] + Rr[1, 0], Rl[0, 0] + Rr[0, 0])
        yaw_g = math.atan2(math.sin(left.yaw) + math.sin(right.yaw), math.cos(left.yaw) + math.cos(right.yaw))
        self.dyaw = yaw_w - yaw_g
        self.mid_w = (pl + pr) / 2
        self.mid_g = np.array([(left.x + right.x) / 2, (left.y + right.y) / 2, (left.z + right.z) / 2])

    def sole(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        m, d = self.sim.model, self.sim.data
        b = m.body(f"{side}_foot").id
        return d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()

    def to_world(self, x: float, y: float, z: float, yaw: float) -> tuple[np.ndarray, float]:
        c, s = math.cos(self.dyaw), math.sin(self.dyaw)
        p = np.array([x, y, z]) - self.mid_g
        return self.mid_w + np.array([c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]]), yaw + self.dyaw

    def landing(self, f: Footstep, stance: Footstep | None = None) -> Landing:
        p, R = self.sole(f.side)
        pw, yw = self.to_world(f.x, f.y, f.z, f.yaw)
        yaw = math.atan2(R[1, 0], R[0, 0])
        step_err = 0.0
        if stance is not None:
            ps, _ = self.sole(stance.side)
            qs, _ = self.to_world(stance.x, stance.y, stance.z, stance.yaw)
            step_err = float(np.linalg.norm((p[:2] - ps[:2]) - (pw[:2] - qs[:2])))
        return Landing(f.side, float(np.linalg.norm(p[:2] - pw[:2])), float(p[2] - pw[2]),
                       math.degrees(math.acos(min(1.0, R[2, 2]))),
                       math.degrees((yaw - yw + math.pi) % (2 * math.pi) - math.pi), step_err)


def make_robot(scene: str = "flat", seed: int = 0, sensors: bool = False,
               params: ControllerParams | None = None, **sim_kwargs) -> tuple[SimBackend, WholeBodyController]:
    sim = SimBackend(scene=scene, seed=seed, lidar=sensors, camera=sensors, **sim_kwargs)
    return sim, WholeBodyController(sim, params)


def step(sim: SimBackend, wbc: WholeBodyController, seconds: float,
         on_tick: Callable[[], None] | None = None, ticks_us: list | None = None,
         ticks_cpu_us: list | None = None) -> bool:
    """Run controller + simulator for ``seconds``; False as soon as the robot falls.

    ``ticks_us`` collects each controller tick's wall time, ``ticks_cpu_us`` its process time
    (what a shared, loaded machine does not inflate by other processes' turns).
    """
    for _ in range(int(round(seconds / sim.control_period))):
        c0 = time.process_time() if ticks_cpu_us is not None else 0.0
        status = wbc.tick()
        if ticks_cpu_us is not None:
            ticks_cpu_us.append((time.process_time() - c0) * 1e6)
        sim.tick()
        if ticks_us is not None:
            ticks_us.append(status.tick_seconds * 1e6)
        if on_tick is not None:
            on_tick()
        if status.state.value == "fallen":
            return False
    return True


def walk_trial(footsteps_fn: Callable[[Footstep, Footstep], Sequence[Footstep]], scene: str = "flat",
               seed: int = 0, sensors: bool = False, sim: SimBackend | None = None,
               wbc: WholeBodyController | None = None, settle_s: float = SETTLE_S,
               after_s: float = 1.5, disturbance: Callable[[SimBackend], None] | None = None) -> WalkResult:
    """Settle, walk ``footsteps_fn(left, right)`` (gait frame) to its end, then score it."""
    if sim is None or wbc is None:
        sim, wbc = make_robot(scene, seed, sensors)
    t0 = time.perf_counter()
    ok = step(sim, wbc, settle_s)
    scorer = GroundTruthScorer(sim, wbc)
    left, right = wbc.gait.standing_feet()
    footsteps = list(footsteps_fn(left, right))
    wbc.walk(footsteps)
    landings: list[Landing] = []
    seen = [len(wbc.gait.landed)]
    ticks: list[float] = []
    ticks_cpu: list[float] = []

    previous = {"left": left, "right": right}

    def on_tick() -> None:
        landed = wbc.gait.landed
        while len(landed) > seen[0]:
            f = landed[seen[0]]
            landings.append(scorer.landing(f, previous["right" if f.side == "left" else "left"]))
            previous[f.side] = f
            seen[0] += 1
        if disturbance is not None:
            disturbance(sim)

    budget = 4.0 + 1.2 * len(footsteps) * wbc.params.gait.single_support_duration * (1 + wbc.params.gait.double_support_ratio)
    elapsed = 0.0
    while ok and wbc.gait.walking and elapsed < budget:
        ok = step(sim, wbc, 0.5, on_tick, ticks, ticks_cpu)
        elapsed += 0.5
    ok = ok and step(sim, wbc, after_s, on_tick, ticks, ticks_cpu)
    wall = time.perf_counter() - t0
    a, b = footsteps[-1], footsteps[-2]
    end_w, end_yaw = scorer.to_world((a.x + b.x) / 2, (a.y + b.y) / 2, (a.z + b.z) / 2, a.yaw)
    (pl, Rl), (pr, Rr) = scorer.sole("left"), scorer.sole("right")
    yaw_now = math.atan2(Rl[1, 0] + Rr[1, 0], Rl[0, 0] + Rr[0, 0])
    return WalkResult(
        fell=not ok or sim.fell(), fall_reason=wbc.fall_reason, landings=landings,
        end_error_m=float(np.linalg.norm(((pl + pr) / 2)[:2] - end_w[:2])),
        end_yaw_error_deg=math.degrees((yaw_now - end_yaw + math.pi) % (2 * math.pi) - math.pi),
        sim_seconds=sim.time, wall_seconds=wall, tick_us=ticks, tick_cpu_us=ticks_cpu)


def towards(dx: float, dy: float = 0.0, dyaw: float = 0.0, **kw) -> Callable[[Footstep, Footstep], list[Footstep]]:
    """Footsteps that move the feet's midpoint by (dx, dy) and turn by dyaw, from where they are."""
    def plan(left: Footstep, right: Footstep) -> list[Footstep]:
        mx, my = (left.x + right.x) / 2, (left.y + right.y) / 2
        yaw = math.atan2(math.sin(left.yaw) + math.sin(right.yaw), math.cos(left.yaw) + math.cos(right.yaw))
        c, s = math.cos(yaw), math.sin(yaw)
        return footsteps_towards(left, right, mx + c * dx - s * dy, my + s * dx + c * dy, yaw + dyaw, **kw)
    return plan


def bench_walk(distance: float = 10.0, seed: int = 0, scene: str = "flat") -> dict:
    """``keizoku bench walk``: 10 m with every sensor on (lidar and cameras rendering)."""
    result = walk_trial(towards(distance), scene=scene, seed=seed, sensors=True)
    ticks = np.array(result.tick_us) if result.tick_us else np.zeros(1)
    cpu = np.array(result.tick_cpu_us) if result.tick_cpu_us else np.zeros(1)
    return {
        "real_time_factor": result.real_time_factor,
        "control_tick_us": {"mean": float(ticks.mean()), "p99": float(np.percentile(ticks, 99))},
        # The same ticks in process time: comparable across machine load (the wall figure is not).
        "control_tick_cpu_us": {"mean": float(cpu.mean()), "p99": float(np.percentile(cpu, 99))},
        "max_landing_error_m": result.max_landing_error_m,
        "max_step_error_m": result.max_step_error_m,
        "fell": result.fell,
        "end_error_m": result.end_error_m,
        "max_landing_height_error_m": result.max_landing_height_error_m,
        "max_landing_tilt_deg": result.max_landing_tilt_deg,
        "landings": len(result.landings),
        "distance_m": distance,
        "scene": scene,
    }


def step_plan(step_x: float, step_depth: float, step_height: float, origin_x: float = 0.025,
              spacing: float = 0.2) -> Callable[[Footstep, Footstep], list[Footstep]]:
    """Up onto a step block and down its far side (a pre-planned sequence, as in thesis ch. 6 §2.4).

    ``step_x`` is the near edge in the world; the gait frame starts at the feet's midpoint, which
    stands ``origin_x`` ahead of the world origin (the soles sit ahead of the ankles).
    """
    def plan(left: Footstep, right: Footstep) -> list[Footstep]:
        edge = step_x - origin_x
        steps, side = [], "left"

        def put(x: float, z: float) -> None:
            nonlocal side
            steps.append(Footstep(side, x, spacing / 2 if side == "left" else -spacing / 2, 0.0, z))
            side = "right" if side == "left" else "left"

        # Walk up to the toes ~20 cm from the edge in equal steps of at most 0.2 m.
        last = edge - 0.33
        n = max(1, math.ceil(last / 0.2 - 1e-9))
        for i in range(1, n + 1):
            put(last * i / n, 0.0)
        for _ in range(2):
            put(edge + 0.17, step_height)  # heels 4.5 cm past the near edge
        for _ in range(2):
            put(edge + step_depth + 0.17, 0.0)
        return steps
    return plan


def hold_box(sim: SimBackend, wbc: WholeBodyController, settle_s: float = 2.5,
             on_tick: Callable[[], None] | None = None) -> bool:
    """Test set-up: put both palms in the carry pose and the box between them, then close the hands.

    The box is placed where its grasp frames meet the palms (simulator internals: a set-up step
    for controller trials, not a skill); the grasp itself still engages only within tolerance.
    Returns True when both hands report "holding". ``on_tick`` is called after every tick.
    """
    import mujoco

    from keizoku.sim.scenes import BOX_SIZE

    half = BOX_SIZE[0] / 2
    for side, sy in (("left", 1.0), ("right", -1.0)):
        T = np.eye(4)
        # Palm z (its normal) points into the box, fingers forward: the sides of the box.
        T[:3, :3] = np.array([[1.0, 0, 0], [0, 0, sy], [0, -sy, 0]]).T
        T[:3, 3] = [0.42, sy * half, 0.12]
        wbc.move_hand(side, T, 2.0, frame="base")
    if not step(sim, wbc, settle_s, on_tick):
        return False
    m, d = sim.model, sim.data
    palm, site = m.site("left_palm").id, m.site("box_grasp_left").id
    jnt = m.joint(sim.scene.objects["box_joint"])
    R_site = np.zeros(9)
    mujoco.mju_quat2Mat(R_site, m.site_quat[site])
    R_box = d.site_xmat[palm].reshape(3, 3) @ R_site.reshape(3, 3).T
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R_box.reshape(-1))
    adr, dof = jnt.qposadr[0], jnt.dofadr[0]
    d.qpos[adr:adr + 3] = d.site_xpos[palm] - R_box @ m.site_pos[site]
    d.qpos[adr + 3:adr + 7] = quat
    d.qvel[dof:dof + 6] = 0.0
    mujoco.mj_forward(m, d)
    wbc.grasp("left")
    wbc.grasp("right")
    ok = step(sim, wbc, 0.5, on_tick)
    return ok and all(v == "holding" for v in sim.read().hand_state.values())


def walk_demo(scene: str = "drc_indoor", seed: int = 0, record: str | None = None) -> dict:
    """``keizoku sim --walk-demo``: the controller walks to the step and over it, recorded to Rerun.

    In ``drc_indoor`` the door stands between the start and the step: the demo opens it as a
    set-up step (door skills are the mission's job) and walks through the doorway, up the step and
    down its far side. The recording shows the simulator's bodies, lidar and camera.
    """
    sim, wbc = make_robot(scene, seed, sensors=record is not None)
    p = sim.scene.params
    if "step_x" not in p:
        raise ValueError(f"scene {scene!r} has no step; the walk demo needs one (try drc_indoor or step)")
    if "door_hinge" in sim.scene.objects:
        hinge = sim.model.joint(sim.scene.objects["door_hinge"])
        sim.data.qpos[hinge.qposadr[0]] = math.radians(95.0)
    recorder = None
    if record:
        from keizoku.sim.record import SimRecorder
        recorder = SimRecorder(record, sim)

    def on_tick() -> None:
        if recorder is not None:
            recorder.update(sim.read())

    plan = step_plan(p["step_x"], p["step_depth"], p["step_height"])
    ok = step(sim, wbc, SETTLE_S, on_tick)
    result = walk_trial(plan, sim=sim, wbc=wbc, settle_s=0.0, disturbance=lambda _s: on_tick()) if ok else None
    if recorder is not None:
        recorder.close()
    return {"scene": scene, "seed": seed, "fell": result is None or result.fell,
            "step_height_m": p["step_height"], "end_error_m": None if result is None else result.end_error_m,
            "max_landing_height_error_m": None if result is None else result.max_landing_height_error_m,
            "sim_seconds": sim.time, "record": record}
