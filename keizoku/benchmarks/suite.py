"""``keizoku bench all --json``: every benchmark in one run, written to ``benchmarks/results/``.

Each benchmark runs in its own child process (a fresh interpreter: one benchmark's caches, threads
and memory do not colour the next one's timings, and a crash costs only that entry). The result is
``{"machine": {...}, "benchmarks": {name: result | {"error": reason}}, "ratios": {...}}`` written to
``benchmarks/results/latest.json`` with a markdown summary beside it (``latest.md``).

``ratios`` gathers the figures measured against a baseline in the same run (absolute times vary
between machines; ratios much less): the sim against bare ``mj_step``, the executive against bare
py_trees, map integration against a plain numpy/Open3D pass.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

RESULTS_DIR = Path("benchmarks/results")

# (benchmark, key in its result) -> ratio name in the summary
RATIO_KEYS: dict[tuple[str, str], str] = {
    ("sim", "ratio_to_bare_mj_step"): "sim_step_cost_vs_bare_mj_step",
    ("executive", "overhead_ratio"): "executive_vs_bare_py_trees",
    ("world", "ratio_to_numpy_open3d"): "map_integration_vs_numpy_open3d",
}


def _machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def _run_one(name: str, timeout_s: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "keizoku.cli", "bench", name, "--json"]
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                           env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout_s:.0f} s"}
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or [f"exit status {r.returncode}"])[-1]
        return {"error": last[:300], "wall_time_s": wall}
    for line in reversed(r.stdout.strip().splitlines()):
        try:
            out = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(out, dict):
            out.setdefault("wall_time_s", wall)
            return out
    return {"error": "no JSON in the benchmark's output", "wall_time_s": wall}


def markdown(result: dict[str, Any]) -> str:
    """The summary table of a ``bench all`` result."""
    lines = ["# keizoku benchmarks", "", f"Machine: {result['machine']}", "",
             "| benchmark | figures |", "|---|---|"]
    for name, out in result["benchmarks"].items():
        if "error" in out:
            lines.append(f"| {name} | **not measured**: {out['error']} |")
            continue
        figs = ", ".join(f"{k} = {_fmt(v)}" for k, v in out.items() if not isinstance(v, (dict, list)))
        lines.append(f"| {name} | {figs} |")
    if result.get("ratios"):
        lines += ["", "Ratios against a baseline measured in the same run:", ""]
        lines += [f"- {k}: {_fmt(v)}" for k, v in result["ratios"].items()]
    return "\n".join(lines) + "\n"


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def bench_all(names: list[str] | None = None, out_dir: str | Path = RESULTS_DIR,
              timeout_s: float = 1800.0) -> dict[str, Any]:
    """Run the benchmarks (default: all registered but ``all``) and write latest.json/latest.md."""
    from keizoku.benchmarks import BENCHMARKS

    names = names or [n for n in BENCHMARKS if n != "all"]
    results: dict[str, Any] = {}
    for name in names:
        print(f"keizoku bench all: {name} ...", file=sys.stderr, flush=True)
        results[name] = _run_one(name, timeout_s)
    ratios = {label: results[b][k] for (b, k), label in RATIO_KEYS.items()
              if isinstance(results.get(b), dict) and k in results[b]}
    out = {"machine": _machine(), "benchmarks": results, "ratios": ratios}
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / "latest.json.tmp"
    tmp.write_text(json.dumps(out, indent=2) + "\n")
    tmp.replace(d / "latest.json")
    (d / "latest.md").write_text(markdown(out))
    out["written"] = [str(d / "latest.json"), str(d / "latest.md")]
    return out
