"""Benchmarks: ``keizoku bench NAME --json``. Each returns one flat-ish JSON-able dict.

Timing targets live here, never in tests. Figures depend on the machine; where a baseline exists
the benchmark also measures it in the same run.
"""

from __future__ import annotations

from typing import Callable

BENCHMARKS: dict[str, str] = {
    "sim": "keizoku.benchmarks.sim:bench_sim",
    "walk": "keizoku.benchmarks.walking:bench_walk",
    "localize": "keizoku.benchmarks.localize:bench_localize",
    "world": "keizoku.benchmarks.world:bench_world",
    "executive": "keizoku.benchmarks.executive:bench_executive",
    "thermal": "keizoku.benchmarks.thermal:bench_thermal",
    "recognition": "keizoku.benchmarks.recognition:bench_recognition",
    "link": "keizoku.benchmarks.link:bench_link",
    "all": "keizoku.benchmarks.suite:bench_all",
}


def run_benchmark(name: str, **kwargs) -> dict:
    module, func = BENCHMARKS[name].split(":")
    import importlib

    try:
        fn: Callable[..., dict] = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as exc:
        raise NotImplementedError(f"benchmark {name!r} is not built yet ({exc})") from None
    return fn(**kwargs)
