"""The ``keizoku`` command line.

Every command exits non-zero with one line ``keizoku: error: ...`` on bad input (unknown scene,
malformed robot or scene, bad argument), never with a traceback (``KEIZOKU_DEBUG=1`` shows it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _positive(kind):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
        return value
    return parse


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def cmd_sim(args: argparse.Namespace) -> int:
    from keizoku.sim.runs import run_standing

    summary = run_standing(scene=args.scene, seed=args.seed, seconds=args.seconds, record=args.record,
                           lidar=not args.no_sensors, camera=not args.no_sensors)
    print(summary.line())
    return 0 if not summary.fell else 1


def cmd_bench(args: argparse.Namespace) -> int:
    from keizoku.benchmarks import BENCHMARKS, run_benchmark

    if args.name not in BENCHMARKS:
        raise CliError(f"unknown benchmark {args.name!r}; known: {', '.join(sorted(BENCHMARKS))}")
    result = run_benchmark(args.name)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from keizoku.sim.runs import run_standing

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = out / "demo.rrd"
    print("keizoku demo: the robot standing in drc_indoor for 10 s (the mission is not built yet)")
    summary = run_standing(scene="drc_indoor", seed=0, seconds=10.0, record=str(record))
    print(summary.line())
    (out / "demo_summary.json").write_text(json.dumps(summary.as_dict(), indent=2))
    print(f"outputs: recording {record} (open with `rerun {record}`), summary {out / 'demo_summary.json'}")
    return 0 if not summary.fell else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="keizoku", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sim", help="step a scene with the robot standing under its servo")
    p.add_argument("--scene", default="drc_indoor")
    p.add_argument("--seed", type=_non_negative_int, default=0)
    p.add_argument("--seconds", type=_positive(float), default=10.0)
    p.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording")
    p.add_argument("--no-sensors", action="store_true", help="no lidar and camera (physics only)")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("bench", help="run a benchmark")
    p.add_argument("name")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("demo", help="run the main job headless (what `make demo` runs)")
    p.add_argument("--out", default="out")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (CliError, ValueError, FileNotFoundError) as exc:
        if os.environ.get("KEIZOKU_DEBUG"):
            raise
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"keizoku: error: {message.strip(chr(34)).strip(chr(39))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("keizoku: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
