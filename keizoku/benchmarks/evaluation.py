"""``keizoku eval EXPERIMENT [NAME] --seeds N``: batches of seeded trials in parallel workers.

An *experiment* is a trial function over a seed plus a summary of the trials (an
:class:`Experiment`). ``keizoku eval`` runs its trials in worker processes (one per core by default,
each trial in a fresh process so a crash - even a segfault in native code - costs only that
trial), or on a Ray cluster with ``--ray ADDRESS`` (``--ray local`` starts a local one), with a
progress bar and an ETA on stderr. Every trial ends as one record: a trial that raised, crashed
or timed out is recorded with its seed and reason, never dropped. Records are appended, one JSON
line each, to a results file as they finish, so ``--resume`` skips trials already done after an
interrupted batch.

Experiments are registered in :data:`EXPERIMENTS` by name; ``EXPERIMENT`` may also be
``package.module:attribute`` naming an :class:`Experiment` of your own.

The JSON printed (``--json``) is ``{"experiment", "name", "options", "trials", "successes",
"per_trial": [record, ...], ...}`` plus the experiment's own summary keys (the mission
experiment adds ``stop_time_s_mean``; see :mod:`keizoku.benchmarks.missions`).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import multiprocessing as mp
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

TrialFn = Callable[[int, dict[str, Any]], dict[str, Any]]
SummaryFn = Callable[[list[dict[str, Any]], dict[str, Any]], dict[str, Any]]

RESULTS_DIR = Path("benchmarks/results/eval")


@dataclass(frozen=True)
class Experiment:
    """A seeded trial function and how its records are summarised.

    Attributes:
        name: registry name.
        description: one line for ``keizoku eval --help`` and the report.
        trial: ``trial(seed, options) -> record``; a module-level function (workers import it).
            The record holds at least ``success`` (bool) and ``reason`` (str, "" on success);
            ``seed`` is added by the runner.
        summarise: ``summarise(records, options) -> dict`` of aggregate figures (optional).
        needs_name: the experiment takes a NAME (e.g. the mission to run).
        default_seeds: seeds when ``--seeds`` is not given.
        timeout_s: wall-clock limit of one trial (None: none).
    """

    name: str
    description: str
    trial: TrialFn
    summarise: SummaryFn | None = None
    needs_name: bool = False
    default_seeds: int = 10
    timeout_s: float | None = None
    defaults: dict[str, Any] = field(default_factory=dict)


# name -> "module:attribute" of an Experiment; imported only when used.
EXPERIMENTS: dict[str, str] = {
    "mission": "keizoku.benchmarks.missions:MISSION",
    "stand": "keizoku.benchmarks.missions:STAND",
}


class EvalError(ValueError):
    """A bad experiment or option: one line, reported by the CLI."""


def load_experiment(name: str) -> Experiment:
    """The registered experiment ``name``, or ``module:attribute``."""
    target = EXPERIMENTS.get(name, name if ":" in name else None)
    if target is None:
        raise EvalError(f"unknown experiment {name!r}; known: {', '.join(sorted(EXPERIMENTS))} "
                        "(or module:attribute)")
    module, _, attr = target.partition(":")
    try:
        exp = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise EvalError(f"experiment {name!r} cannot be loaded: {exc}") from None
    if not isinstance(exp, Experiment):
        raise EvalError(f"{target} is not a keizoku.benchmarks.evaluation.Experiment")
    return exp


# --------------------------------------------------------------------------------------------
# one trial, in whatever process runs it
# --------------------------------------------------------------------------------------------
def run_trial(experiment: str, seed: int, options: dict[str, Any]) -> dict[str, Any]:
    """Run one trial and always return a record (exceptions become a failed record)."""
    t0 = time.perf_counter()
    try:
        exp = load_experiment(experiment)
        record = dict(exp.trial(int(seed), dict(options)))
        record.setdefault("success", False)
        record.setdefault("reason", "" if record["success"] else "no reason given")
    except Exception as exc:  # a trial's failure is data, not the batch's end
        record = {"success": False, "reason": f"error: {type(exc).__name__}: {str(exc).strip()[:300]}",
                  "traceback": traceback.format_exc(limit=8)}
    record["seed"] = int(seed)
    record.setdefault("wall_time_s", time.perf_counter() - t0)
    return record


def _child(experiment: str, seed: int, options: dict[str, Any], conn) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        conn.send(run_trial(experiment, seed, options))
    finally:
        conn.close()


# --------------------------------------------------------------------------------------------
# executors
# --------------------------------------------------------------------------------------------
def _run_local(experiment: str, seeds: Sequence[int], options: dict[str, Any], workers: int,
               timeout_s: float | None, on_record: Callable[[dict[str, Any]], None]) -> None:
    """Each trial in a fresh spawned process, ``workers`` at a time."""
    ctx = mp.get_context("spawn")  # no fork: MuJoCo/EGL and threads do not survive fork
    pending = list(seeds)
    running: dict[int, tuple[Any, Any, float]] = {}
    while pending or running:
        while pending and len(running) < workers:
            seed = pending.pop(0)
            recv, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_child, args=(experiment, seed, options, send), daemon=True)
            proc.start()
            send.close()
            running[seed] = (proc, recv, time.perf_counter())
        time.sleep(0.05)
        for seed, (proc, recv, t0) in list(running.items()):
            record = None
            if recv.poll():
                try:
                    record = recv.recv()
                except EOFError:  # the pipe closed without a result: the worker died
                    proc.join(timeout=10)
                    record = _died(seed, proc.exitcode)
                proc.join(timeout=10)
            elif not proc.is_alive():
                record = _died(seed, proc.exitcode)
            elif timeout_s is not None and time.perf_counter() - t0 > timeout_s:
                proc.kill()
                proc.join()
                record = {"seed": seed, "success": False, "reason": f"timeout: over {timeout_s:.0f} s wall"}
            else:
                continue
            recv.close()
            del running[seed]
            on_record(record)


def _died(seed: int, code: int | None) -> dict[str, Any]:
    why = f"signal {-code}" if code is not None and code < 0 else f"exit status {code}"
    return {"seed": seed, "success": False, "reason": f"crashed: worker died ({why})"}


def _run_ray(experiment: str, seeds: Sequence[int], options: dict[str, Any], address: str, workers: int,
             on_record: Callable[[dict[str, Any]], None]) -> None:
    """The same trial function as Ray tasks; ``address`` ``local`` starts a local cluster."""
    try:
        import ray
    except ImportError:
        raise EvalError("--ray needs Ray: pip install 'keizoku[cluster]'") from None
    started = not ray.is_initialized()
    if started:
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address == "local":  # workers see this process's import path (experiments in a checkout)
            ray.init(num_cpus=workers, runtime_env={"env_vars": {
                "PYTHONPATH": os.pathsep.join(p for p in sys.path if p), "MUJOCO_GL": "egl"}}, **kw)
        else:
            ray.init(address=address, **kw)
    try:
        remote = ray.remote(max_retries=0)(run_trial)
        refs = {remote.remote(experiment, s, options): s for s in seeds}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                seed = refs.pop(ref)
                try:
                    record = ray.get(ref)
                except Exception as exc:  # a worker that died: record it
                    record = {"seed": seed, "success": False,
                              "reason": f"crashed: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}"}
                on_record(record)
    finally:
        if started:
            ray.shutdown()


# --------------------------------------------------------------------------------------------
# the batch
# --------------------------------------------------------------------------------------------
def results_path(experiment: str, name: str | None, options: dict[str, Any]) -> Path:
    parts = [experiment.replace(":", "_").replace(".", "_")] + ([name] if name else [])
    parts += [f"{k}-{v}" for k, v in sorted(options.items()) if k != "name"]
    return RESULTS_DIR / ("_".join(str(p) for p in parts) + ".jsonl")


def _read_done(path: Path, options: dict[str, Any]) -> dict[int, dict[str, Any]]:
    done: dict[int, dict[str, Any]] = {}
    if not path.exists():
        return done
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by the interruption: that trial runs again
        if rec.get("options") == options and "seed" in rec:
            done[int(rec["seed"])] = rec
    return done


class _Progress:
    """Progress with an ETA on stderr: a rich bar on a terminal, a line per trial otherwise."""

    def __init__(self, total: int, label: str, enabled: bool):
        self.bar = None
        self.enabled, self.total, self.label, self.count, self.t0 = enabled, total, label, 0, time.perf_counter()
        if enabled and total and sys.stderr.isatty():
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)
            from rich.console import Console

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[ok]} ok"), TimeElapsedColumn(), TextColumn("eta"),
                                TimeRemainingColumn(), console=Console(file=sys.stderr))
            self.bar.start()
            self.task = self.bar.add_task(label, total=total, ok=0)
        self.ok = 0

    def advance(self, record: dict[str, Any]) -> None:
        self.ok += bool(record.get("success"))
        self.count += 1
        if self.bar is not None:
            self.bar.update(self.task, advance=1, ok=self.ok)
        elif self.enabled:
            elapsed = time.perf_counter() - self.t0
            eta = elapsed / self.count * (self.total - self.count)
            state = "ok" if record.get("success") else f"FAIL ({record.get('reason', '')})"
            print(f"{self.label}: [{self.count}/{self.total}] seed {record.get('seed')} {state}; "
                  f"{self.ok} ok, {elapsed:.0f} s elapsed, eta {eta:.0f} s", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def evaluate(experiment: str, name: str | None = None, seeds: Iterable[int] | int | None = None, *,
             options: dict[str, Any] | None = None, workers: int | None = None, ray_address: str | None = None,
             results: str | Path | None = None, resume: bool = False, progress: bool = False) -> dict[str, Any]:
    """Run an experiment's trials and return the batch's JSON-able result.

    Args:
        experiment: a registered experiment name or ``module:attribute``.
        name: the experiment's NAME argument (e.g. a mission), if it takes one.
        seeds: an int n (seeds 0..n-1) or the seeds themselves (default: the experiment's).
        options: passed to every trial (e.g. ``style``, ``localization``).
        workers: parallel processes (default: one per core).
        ray_address: run on Ray instead (``local`` starts a local cluster).
        results: the JSON-lines file the records are appended to (default under
            ``benchmarks/results/eval/``).
        resume: skip seeds whose record (with the same options) is already in ``results``.
        progress: show a progress bar on stderr.
    """
    exp = load_experiment(experiment)
    if exp.needs_name and not name:
        raise EvalError(f"experiment {exp.name!r} needs a NAME (e.g. `keizoku eval {exp.name} door_carry_valve`)")
    opts = {**exp.defaults, **(options or {})}
    if name:
        opts["name"] = name
    if seeds is None:
        seeds = exp.default_seeds
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list:
        raise EvalError("no seeds to run")
    workers = max(1, int(workers or os.cpu_count() or 1))
    path = Path(results) if results else results_path(experiment, name, opts)
    path.parent.mkdir(parents=True, exist_ok=True)
    done = _read_done(path, opts) if resume else {}
    if not resume and path.exists():
        path.unlink()
    todo = [s for s in seed_list if s not in done]
    records: dict[int, dict[str, Any]] = {s: done[s] for s in seed_list if s in done}
    bar = _Progress(len(todo), f"{exp.name}{' ' + name if name else ''}", progress)
    t0 = time.perf_counter()

    def on_record(record: dict[str, Any]) -> None:
        record = {**record, "options": opts}
        records[int(record["seed"])] = record
        with path.open("a") as f:
            f.write(json.dumps(record, default=_json_default) + "\n")
        bar.advance(record)

    try:
        if todo and ray_address:
            _run_ray(experiment, todo, opts, ray_address, workers, on_record)
        elif todo:
            _run_local(experiment, todo, opts, workers, exp.timeout_s, on_record)
    finally:
        bar.close()
    per_trial = [{k: v for k, v in records[s].items() if k not in ("options", "traceback")}
                 for s in seed_list if s in records]
    out: dict[str, Any] = {
        "experiment": exp.name, "name": name, "options": {k: v for k, v in opts.items() if k != "name"},
        "trials": len(per_trial), "successes": sum(bool(r.get("success")) for r in per_trial),
        "per_trial": per_trial, "skipped_done": len(seed_list) - len(todo),
        "executor": f"ray:{ray_address}" if ray_address else f"processes:{workers}",
        "wall_time_s": time.perf_counter() - t0, "results_file": str(path),
    }
    if exp.summarise is not None:
        out.update(exp.summarise(per_trial, opts))
    return out


def _json_default(value: Any) -> Any:
    try:
        import numpy as np

        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:
        pass
    return str(value)


def mean_of(records: Sequence[dict[str, Any]], key: str, where: Callable[[dict], bool] = lambda r: True) -> float | None:
    """Mean of a numeric record field over the records that have it (and pass ``where``)."""
    vals = [float(r[key]) for r in records if where(r) and r.get(key) is not None
            and isinstance(r.get(key), (int, float)) and math.isfinite(float(r[key]))]
    return sum(vals) / len(vals) if vals else None


# --------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------
def _option_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("experiment", metavar="EXPERIMENT",
                        help=f"one of {', '.join(sorted(EXPERIMENTS))}, module:attribute, or `thesis` "
                             "(the thesis's six experiments, keizoku.benchmarks.thesis)")
    parser.add_argument("name", metavar="NAME", nargs="?", default=None,
                        help="what the experiment runs (the mission for `mission`)")
    parser.add_argument("--seeds", type=int, default=None, metavar="N", help="seeds 0..N-1")
    parser.add_argument("--seed-list", default=None, metavar="S,S,...", help="exactly these seeds")
    parser.add_argument("--style", choices=("during", "stop"), default=None,
                        help="recognise while moving (during) or stop and recognise (stop)")
    parser.add_argument("--localization", choices=("fused", "gait"), default=None,
                        help="fused localization (default) or gait-generator odometry only")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="another trial option (JSON value), repeatable")
    parser.add_argument("--workers", type=int, default=None, help="parallel processes (default: one per core)")
    parser.add_argument("--ray", default=None, metavar="ADDRESS",
                        help="run the trials on a Ray cluster (`local` starts one here)")
    parser.add_argument("--results", default=None, metavar="FILE.jsonl", help="where the records go")
    parser.add_argument("--resume", action="store_true", help="skip trials already in the results file")
    parser.add_argument("--json", action="store_true", help="print the batch as one JSON object")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--quick", action="store_true", help="thesis: a couple of seeds per batch")
    parser.add_argument("--only", default=None, metavar="KEY,KEY", help="thesis: only these experiments")


def _run_thesis(args: argparse.Namespace) -> int:
    from keizoku.benchmarks.thesis import run_thesis

    only = [k.strip() for k in args.only.split(",") if k.strip()] if args.only else None
    result = run_thesis(only=only, quick=args.quick, seeds=args.seeds, workers=args.workers, ray_address=args.ray,
                        resume=args.resume, progress=not args.no_progress)
    if args.json:
        print(json.dumps(result, default=_json_default))
    else:
        for key, entry in result["experiments"].items():
            for label, batch in entry["batches"].items():
                got = batch.get("error") or f"{batch.get('successes')}/{batch.get('trials')} succeeded"
                print(f"{key} / {label}: {got}")
        print("results in benchmarks/results/thesis.json; `keizoku report` turns them into a page")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.experiment == "thesis":
        return _run_thesis(args)
    options: dict[str, Any] = {}
    if args.style:
        options["style"] = args.style
    if args.localization:
        options["localization"] = args.localization
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise EvalError(f"--set wants KEY=VALUE, got {item!r}")
        options[key] = _option_value(value)
    seeds: Any = args.seeds
    if args.seed_list:
        try:
            seeds = [int(s) for s in args.seed_list.split(",") if s.strip()]
        except ValueError:
            raise EvalError(f"--seed-list wants integers, got {args.seed_list!r}") from None
    if isinstance(seeds, int) and seeds <= 0:
        raise EvalError("--seeds must be > 0")
    result = evaluate(args.experiment, args.name, seeds, options=options, workers=args.workers,
                      ray_address=args.ray, results=args.results, resume=args.resume,
                      progress=not args.no_progress)
    if args.json:
        print(json.dumps(result, default=_json_default))
    else:
        for r in result["per_trial"]:
            state = "ok  " if r.get("success") else "FAIL"
            print(f"seed {r['seed']:>3} {state} {r.get('reason', '')}")
        print(f"{result['experiment']}{' ' + result['name'] if result['name'] else ''}: "
              f"{result['successes']}/{result['trials']} succeeded; records in {result['results_file']}")
    return 0
