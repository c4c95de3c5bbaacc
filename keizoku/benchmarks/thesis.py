"""The thesis's results as experiments: ``keizoku eval thesis`` runs them, ``keizoku report`` shows them.

Six experiments, each with the form of the thesis's table (``thesis/ch3.md``, ``ch4.md``, ``ch6.md``):

1. ``localization``: a 40 m walk, gait only / VO only / PF / PF + SLAM (Table 4.3's form).
2. ``valve_stance``: valve stance error and success, fused localization vs gait feed-forward
   (ch. 6 §3.2: 9/10 vs 0/10).
3. ``recognition``: valve detection error while walking vs standing, and with a PF+SLAM-registered
   cloud vs a gait-registered one (Table 6.1's form).
4. ``stop_time``: stop time of ``door_valve`` and ``door_carry_valve``, recognition during
   locomotion vs stop-and-recognise (ch. 6 §3.4: about 1/3).
5. ``thermal_limit``: a high-load task with and without the thermal limiter, peak torque and peak
   winding temperature of the hottest joint (ch. 3 §6.2: about 200 N m and <= T_max with it,
   > 400 N m and > 140 C without).
6. ``thermal_estimate``: the thermal estimate's error against the sim plant over 30 minutes.

Each is a list of *batches* (an experiment name from :mod:`keizoku.benchmarks.evaluation` plus
options); ``run_thesis`` runs every batch (parallel trials, results in JSON lines under
``benchmarks/results/eval/thesis/``) and writes ``benchmarks/results/thesis.json``. An experiment
whose capability is missing is recorded with the reason, never faked.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from keizoku.benchmarks.evaluation import EvalError, Experiment, evaluate, mean_of

THESIS_RESULTS = Path("benchmarks/results/thesis.json")
THESIS_EVAL_DIR = Path("benchmarks/results/eval/thesis")


@dataclass(frozen=True)
class Batch:
    label: str
    experiment: str
    name: str | None = None
    options: dict[str, Any] = field(default_factory=dict)
    seeds: int = 10
    quick_seeds: int = 2


@dataclass(frozen=True)
class ThesisExperiment:
    key: str
    title: str
    thesis: str  # the thesis's figure, as the report shows it next to ours
    batches: tuple[Batch, ...]


# --------------------------------------------------------------------------------------------
# trial functions for the experiments that are not whole missions
# --------------------------------------------------------------------------------------------
def localization_trial(seed: int, options: dict[str, Any]) -> dict[str, Any]:
    """A ``distance`` m loop in the room; per-source mean-absolute and final errors, a decimated series."""
    import numpy as np

    from keizoku.benchmarks.localize import SOURCES, loop_segments, run_localization

    res = run_localization(loop_segments(float(options.get("distance", 40.0))), seed=seed)
    k = max(1, len(res.stamps) // 400)
    series = {"t": res.stamps[::k].tolist()}
    for s, e in res.errors.items():
        series[s] = np.asarray(e)[::k][:, [0, 1, 5]].tolist()  # x, y, yaw errors
    return {"success": not res.fell, "reason": "fell" if res.fell else "", "distance_m": res.distance_m,
            "sources": {s: res.summary(s) for s in SOURCES}, "series": series}


LOCALIZATION = Experiment(name="localization", description="40 m loop: gait / VO / PF / PF+SLAM errors",
                          trial=localization_trial, default_seeds=1, timeout_s=7200.0)


def thermal_limit_trial(seed: int, options: dict[str, Any]) -> dict[str, Any]:
    from keizoku.benchmarks import thermal_limit

    out = dict(thermal_limit.limiter_experiment(seed=seed, **{k: v for k, v in options.items()}))
    out.setdefault("success", True)
    return out


THERMAL_LIMIT = Experiment(name="thermal_limit", description="high-load hold with and without the limiter",
                           trial=thermal_limit_trial, default_seeds=1, timeout_s=3600.0)


def thermal_estimate_trial(seed: int, options: dict[str, Any]) -> dict[str, Any]:
    from keizoku.benchmarks import thermal

    out = dict(thermal.bench_thermal(seed=seed))
    out.setdefault("success", True)
    return out


THERMAL_ESTIMATE = Experiment(name="thermal_estimate", description="thermal estimate vs the sim plant, 30 min",
                              trial=thermal_estimate_trial, default_seeds=1, timeout_s=3600.0)


def recognition_trial(seed: int, options: dict[str, Any]) -> dict[str, Any]:
    from keizoku.benchmarks import recognition

    walk = tuple(options.get("walk", (1.2, 0.0, 0.0)))
    out = dict(recognition.bench_recognition(seeds=(seed,), walk=walk))
    out["success"] = all(out[p]["walking_detections"] > 0 for p in ("fused", "gait"))
    out["reason"] = "" if out["success"] else "the valve was not detected while walking"
    return out


RECOGNITION = Experiment(name="recognition", description="valve detection error walking vs standing",
                         trial=recognition_trial, default_seeds=3, timeout_s=3600.0)


# --------------------------------------------------------------------------------------------
# the six
# --------------------------------------------------------------------------------------------
EXPERIMENTS: tuple[ThesisExperiment, ...] = (
    ThesisExperiment("localization", "Localization over a 40 m walk (Table 4.3's form)",
                     "Table 4.3 (real JAXON, mean abs): PF+SLAM x 0.038 m, y 0.055 m, yaw 0.025 rad; PF x 0.054, y 0.064, "
                     "yaw 0.019; gait generator x 1.03 m (final 2.31), y 0.070, yaw 0.14 rad",
                     (Batch("40 m loop", "keizoku.benchmarks.thesis:LOCALIZATION", seeds=1, quick_seeds=1,
                            options={"distance": 40.0}),)),
    ThesisExperiment("valve_stance", "Valve stance error and success: fused localization vs gait feed-forward",
                     "9/10 with localization feedback vs 0/10 feed-forward; stance error 3.0 cm, 1.0 deg",
                     (Batch("fused", "mission", "step_valve", {"localization": "fused"}, seeds=20, quick_seeds=2),
                      Batch("gait", "mission", "step_valve", {"localization": "gait"}, seeds=20, quick_seeds=2))),
    ThesisExperiment("recognition", "Valve detection error while walking vs standing (Table 6.1's form)",
                     "Table 6.1 (walking minus standing): proposed x mu -0.0011 sigma 0.019 m, y -0.022/0.034 m, yaw "
                     "0.0068/0.060 rad; gait-registered yaw -0.12/0.36 rad, pitch 0.50/0.46 rad",
                     (Batch("walking vs standing", "keizoku.benchmarks.thesis:RECOGNITION", seeds=3, quick_seeds=1),)),
    ThesisExperiment("stop_time", "Stop time: recognition during locomotion vs stop-and-recognise",
                     "during / stop about 1/3 (ch. 6 §3.4)",
                     (Batch("door_valve during", "mission", "door_valve", {"style": "during"}, seeds=10),
                      Batch("door_valve stop", "mission", "door_valve", {"style": "stop"}, seeds=10),
                      Batch("door_carry_valve during", "mission", "door_carry_valve", {"style": "during"}, seeds=10),
                      Batch("door_carry_valve stop", "mission", "door_carry_valve", {"style": "stop"}, seeds=10))),
    ThesisExperiment("thermal_limit", "High-load task with and without the thermal limiter (ch. 3 §6.2)",
                     "with: about 200 N m, <= T_max; without: > 400 N m, > 140 C",
                     (Batch("squeeze hold", "keizoku.benchmarks.thesis:THERMAL_LIMIT", seeds=1, quick_seeds=1),)),
    ThesisExperiment("thermal_estimate", "Thermal estimate error against the sim plant over 30 minutes",
                     "target: within 1 C (the thesis's estimator on its own robot)",
                     (Batch("30 min profile", "keizoku.benchmarks.thesis:THERMAL_ESTIMATE", seeds=1, quick_seeds=1),)),
)


def run_thesis(only: list[str] | None = None, quick: bool = False, seeds: int | None = None,
               workers: int | None = None, ray_address: str | None = None, resume: bool = False,
               out: str | Path = THESIS_RESULTS, progress: bool = True) -> dict[str, Any]:
    """Run the six experiments' batches; write and return ``{key: {"title", "thesis", "batches": {...}}}``."""
    keys = [e.key for e in EXPERIMENTS]
    for k in only or []:
        if k not in keys:
            raise EvalError(f"unknown thesis experiment {k!r}; known: {', '.join(keys)}")
    result: dict[str, Any] = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "quick": quick, "experiments": {}}
    path = Path(out)
    if resume and path.exists():
        try:
            result["experiments"] = json.loads(path.read_text()).get("experiments", {})
        except json.JSONDecodeError:
            pass
    for exp in EXPERIMENTS:
        if only and exp.key not in only:
            continue
        entry = {"title": exp.title, "thesis": exp.thesis, "batches": {}}
        for b in exp.batches:
            n = seeds if seeds is not None else (b.quick_seeds if quick else b.seeds)
            results_file = THESIS_EVAL_DIR / f"{exp.key}__{b.label.replace(' ', '_')}.jsonl"
            print(f"keizoku eval thesis: {exp.key} / {b.label} ({n} seeds)", file=sys.stderr, flush=True)
            try:
                entry["batches"][b.label] = evaluate(b.experiment, b.name, n, options=b.options, workers=workers,
                                                     ray_address=ray_address, results=results_file,
                                                     resume=resume, progress=progress)
            except EvalError as exc:
                entry["batches"][b.label] = {"error": str(exc)}
        result["experiments"][exp.key] = entry
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(result, indent=1, default=str) + "\n")
        tmp.replace(path)
    return result


def missing_reason(batch: dict[str, Any]) -> str | None:
    """Why a batch measured nothing (every trial failed for the same capability reason), else None."""
    if "error" in batch:
        return batch["error"]
    trials = batch.get("per_trial", [])
    if trials and all(not t.get("success") for t in trials):
        reasons = {t.get("reason", "") for t in trials}
        if len(reasons) == 1:
            return next(iter(reasons))
    return None


__all__ = ["Batch", "EXPERIMENTS", "LOCALIZATION", "RECOGNITION", "THERMAL_ESTIMATE", "THERMAL_LIMIT",
           "ThesisExperiment", "mean_of", "missing_reason", "run_thesis"]
