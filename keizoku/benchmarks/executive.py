"""``keizoku bench executive``: the executive's overhead per tree tick against bare py_trees.

Trees of 10, 100 and 1000 nodes (parallels all the way down, so every node is ticked every tick;
leaves alternate SUCCESS and RUNNING) are built twice, identically. One copy is ticked the
standard py_trees way (``py_trees.trees.BehaviourTree.tick()``, no visitors); the other the way
the runner ticks its tree (``keizoku.executive.tree.TreeTicker.tick()``: each node's real status
recorded, task timing, transition logging, wrapped in the runner's operator-stop guard). Both are
timed in the same run, interleaved in rounds; the figure is the median round's time ratio.
``vs_tick_once`` is the same against the absolute minimum (``root.tick_once()``, which skips
even BehaviourTree's own per-node bookkeeping). Target: ``overhead_ratio`` <= 1.5.
"""

from __future__ import annotations

import statistics
import time

import py_trees

from keizoku.executive.behaviours import OperatorStop, StopRequest
from keizoku.executive.tree import TreeTicker

SIZES = (10, 100, 1000)
BRANCHING = 9


class _Clock:
    now = 0.0


def make_tree(n: int) -> py_trees.behaviour.Behaviour:
    """Exactly ``n`` nodes, breadth-first with ``BRANCHING`` children per composite; all ticked."""
    if n < 1:
        raise ValueError("a tree needs at least one node")
    kids: dict[int, list[int]] = {i: [] for i in range(n)}
    for i in range(1, n):
        kids[(i - 1) // BRANCHING].append(i)
    nodes: dict[int, py_trees.behaviour.Behaviour] = {}
    for i in reversed(range(n)):
        if kids[i]:
            policy = py_trees.common.ParallelPolicy.SuccessOnAll(synchronise=False)
            nodes[i] = py_trees.composites.Parallel(name=f"p{i}", policy=policy, children=[nodes[k] for k in kids[i]])
        elif i % 2:
            nodes[i] = py_trees.behaviours.Success(name=f"s{i}")
        else:
            nodes[i] = py_trees.behaviours.Running(name=f"r{i}")
    return nodes[0]


def _time(fn, ticks: int) -> float:
    t0 = time.perf_counter()
    for _ in range(ticks):
        fn()
    return (time.perf_counter() - t0) / ticks


def measure(n: int, rounds: int = 7, budget_s: float = 0.15) -> dict[str, float]:
    """Median per-tick times [s] and ratios for one tree size."""
    bare_tree = py_trees.trees.BehaviourTree(make_tree(n))
    once_root = make_tree(n)
    ticker = TreeTicker(OperatorStop(name="operator_stop", child=make_tree(n), request=StopRequest()), _Clock())
    for fn in (bare_tree.tick, once_root.tick_once, ticker.tick):  # warm up (first-tick transitions)
        fn()
    per = _time(bare_tree.tick, 5)
    ticks = max(5, int(budget_s / max(per, 1e-7) / 3))
    bare, once, exe = [], [], []
    for _ in range(rounds):
        bare.append(_time(bare_tree.tick, ticks))
        once.append(_time(once_root.tick_once, ticks))
        exe.append(_time(ticker.tick, ticks))
    ratios = [e / b for e, b in zip(exe, bare)]
    ratios_once = [e / o for e, o in zip(exe, once)]
    return {"ratio": statistics.median(ratios), "ratio_vs_tick_once": statistics.median(ratios_once),
            "executive_us": 1e6 * statistics.median(exe), "bare_us": 1e6 * statistics.median(bare),
            "tick_once_us": 1e6 * statistics.median(once)}


def bench_executive(sizes: tuple[int, ...] = SIZES, rounds: int = 7) -> dict:
    results = {str(n): measure(n, rounds=rounds) for n in sizes}
    by_size = {k: round(v["ratio"], 3) for k, v in results.items()}
    return {
        "overhead_ratio": max(by_size.values()),
        "by_size": by_size,
        "vs_tick_once": {k: round(v["ratio_vs_tick_once"], 3) for k, v in results.items()},
        "tick_us": {k: {"executive": round(v["executive_us"], 1), "bare": round(v["bare_us"], 1),
                        "tick_once": round(v["tick_once_us"], 1)} for k, v in results.items()},
        "baseline": "py_trees.trees.BehaviourTree.tick() on an identical tree, same run",
        "target": 1.5,
    }
