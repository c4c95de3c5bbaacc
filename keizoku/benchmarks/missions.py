"""Experiments over whole runs: ``keizoku eval mission NAME`` and the cheap ``stand`` trial.

``mission`` runs one mission per seed through the executive (the scene's objects randomised by
the seed) and records, per trial: ``success``, ``reason``, ``time_s`` (mission time),
``stop_time_s`` (time no locomotion or manipulation skill made progress, thesis ch. 2 §3) and
``valve_stance_error`` (``{"xy_m", "yaw_deg"}``: where the robot really stood when it began to
turn the valve against where the stance planner (``turn_valve.valve_stance``) meant it to stand
relative to the *true* valve,
thesis ch. 6 §3.2; null when the mission never reached the valve). Options: ``style``
(``during``/``stop``), ``localization`` (``fused``/``gait``), ``max_seconds``.

Ground truth is read here for scoring only, after the fact or through a passive per-tick hook;
nothing in the run sees it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from keizoku.benchmarks.evaluation import Experiment, mean_of

VALVE_SKILL_NODE = "turn_valve"  # the node name the valve stance is scored at (mission trees use it)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _true_stance(backend: Any) -> tuple[float, float, float]:
    """Midpoint of the true soles (bodies ``left_foot``/``right_foot``) and their mean yaw (scoring only)."""
    m, d = backend.model, backend.data
    pts, yaws = [], []
    for side in ("left", "right"):
        b = m.body(f"{side}_foot").id
        pts.append(np.array(d.xpos[b]))
        R = np.array(d.xmat[b]).reshape(3, 3)
        yaws.append(math.atan2(R[1, 0], R[0, 0]))
    p = (pts[0] + pts[1]) / 2
    yaw = math.atan2(math.sin(yaws[0]) + math.sin(yaws[1]), math.cos(yaws[0]) + math.cos(yaws[1]))
    return float(p[0]), float(p[1]), yaw


def _true_valve(backend: Any) -> tuple[float, float, float] | None:
    """The true valve centre (x, y) and the yaw the robot faces to work on it (scoring only)."""
    info = getattr(backend, "scene", None)
    if info is None or "valve_body" not in info.objects:
        return None
    m, d = backend.model, backend.data
    bid = m.body(info.objects["valve_body"]).id
    p = np.array(d.xpos[bid])
    R = np.array(d.xmat[bid]).reshape(3, 3)
    axis = R[:, 2]  # the wheel's axis (toward the robot) is the body's z: the robot faces -axis
    return float(p[0]), float(p[1]), math.atan2(-axis[1], -axis[0])


def mission_trial(seed: int, options: dict[str, Any]) -> dict[str, Any]:
    """Run mission ``options['name']`` on ``seed``; see the module docstring for the record."""
    from keizoku.executive.runner import Runner
    from keizoku.skills.base import SkillBehaviour

    name = options["name"]
    runner = Runner(name, seed=seed, style=options.get("style", "during"),
                    localization=options.get("localization", "fused"),
                    max_seconds=options.get("max_seconds"))
    stance: dict[str, float] | None = None
    valve_nodes = [n for n in runner.tree.nodes if isinstance(n, SkillBehaviour) and n.name == VALVE_SKILL_NODE]

    def score_stance(r: Runner) -> None:
        nonlocal stance
        if stance is not None or not valve_nodes:
            return
        from keizoku.executive.common import Status

        if valve_nodes[0].status is not Status.RUNNING:
            return
        from keizoku.skills.turn_valve import valve_stance

        valve = _true_valve(r.backend)
        if valve is None:
            stance = {"xy_m": float("nan"), "yaw_deg": float("nan")}
            return
        want = valve_stance(valve, valve_nodes[0].params.get("hand", "right"))  # the stance meant, on the true valve
        sx, sy, syaw = _true_stance(r.backend)
        stance = {"xy_m": math.hypot(sx - want[0], sy - want[1]),
                  "yaw_deg": abs(math.degrees(_wrap(syaw - want[2])))}

    runner.on_tree_tick.append(score_stance)
    try:
        summary = runner.run()
    finally:
        runner.close()
    return {
        "success": bool(summary.success),
        "reason": summary.failure_reason or "",
        "time_s": float(summary.total_time_s),
        "stop_time_s": float(summary.stop_time_s),
        "valve_stance_error": stance,
        "per_task_durations": summary.per_task_durations,
        "localization_error": summary.localization_error,
        "sim_time_s": float(summary.sim_time_s),
        "real_time_factor": float(summary.real_time_factor),
    }


def summarise_missions(records: list[dict[str, Any]], options: dict[str, Any]) -> dict[str, Any]:
    ok = [r for r in records if r.get("success")]
    xy = [r["valve_stance_error"]["xy_m"] for r in ok if r.get("valve_stance_error")]
    yaw = [r["valve_stance_error"]["yaw_deg"] for r in ok if r.get("valve_stance_error")]
    return {
        "stop_time_s_mean": mean_of(records, "stop_time_s"),
        "stop_time_s_mean_successes": mean_of(ok, "stop_time_s"),
        "time_s_mean_successes": mean_of(ok, "time_s"),
        "valve_stance_error_mean": ({"xy_m": float(np.nanmean(xy)), "yaw_deg": float(np.nanmean(yaw))}
                                    if xy else None),
    }


MISSION = Experiment(
    name="mission", description="run a mission per seed through the executive (success, stop time, valve stance)",
    trial=mission_trial, summarise=summarise_missions, needs_name=True, default_seeds=10, timeout_s=3600.0)


def stand_trial(seed: int, options: dict[str, Any]) -> dict[str, Any]:
    """The robot stands under its servo for ``seconds`` (default 2) in ``scene`` (default flat)."""
    from keizoku.sim.runs import run_standing

    s = run_standing(scene=options.get("scene", "flat"), seed=seed, seconds=float(options.get("seconds", 2.0)),
                     lidar=False, camera=False)
    return {"success": not s.fell, "reason": "fell" if s.fell else "", "pelvis_tilt_deg": s.pelvis_tilt_deg,
            "pelvis_drift_m": s.pelvis_drift_m, "real_time_factor": s.real_time_factor}


STAND = Experiment(
    name="stand", description="the robot stands under its servo (a cheap trial to check the batch machinery)",
    trial=stand_trial, summarise=lambda recs, opts: {"pelvis_tilt_deg_max": max(
        (r.get("pelvis_tilt_deg") or 0.0 for r in recs), default=None)}, default_seeds=2, timeout_s=600.0)
