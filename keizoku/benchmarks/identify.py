"""``keizoku identify KIND``: fit model parameters from runs in sim.

Kinds: ``thermal`` (K_h, K_c per joint class from a heating and a cooling run, thesis Eqs.
3.5-3.10; written to the robot's thermal parameter file) and ``velocity-error`` (the walking
velocity-error model of thesis §4.3, here against ground truth used only by this tool). Each kind
lives beside its subsystem's benchmark and defines ``add_identify_arguments(parser)`` and
``identify_main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib

KINDS: dict[str, str] = {
    "thermal": "keizoku.benchmarks.thermal",
    "velocity-error": "keizoku.benchmarks.localize",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="kind", required=True, metavar="KIND")
    for kind, module in KINDS.items():
        p = sub.add_parser(kind)
        try:
            mod = importlib.import_module(module)
            adder = mod.add_identify_arguments
        except (ImportError, AttributeError):
            p.add_argument("rest", nargs=argparse.REMAINDER)
            continue
        adder(p)


def run(args: argparse.Namespace) -> int:
    try:
        main = getattr(importlib.import_module(KINDS[args.kind]), "identify_main", None)
    except ImportError:
        main = None
    if main is None:
        raise NotImplementedError(f"keizoku identify {args.kind} is not built yet")
    return int(main(args))
