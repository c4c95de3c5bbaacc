"""The ``keizoku`` command line.

Every command exits non-zero with one line ``keizoku: error: ...`` on bad input (unknown scene,
malformed robot or scene, bad argument), never with a traceback (``KEIZOKU_DEBUG=1`` shows it).
"""

from __future__ import annotations

import argparse
import contextlib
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


@contextlib.contextmanager
def log_to_stderr(verbose: bool, prefix: str = "keizoku"):
    """Records flow at INFO (a recording keeps them); the terminal shows warnings, or INFO with -v.

    A context manager: the handler leaves the root logger however the command ends (a command that
    fails in set-up must not leave a handler on a stream that is closed later, e.g. by pytest)."""
    import logging

    handler = logging.StreamHandler(sys.stderr)
    handler.setLevel(logging.INFO if verbose else logging.WARNING)
    handler.setFormatter(logging.Formatter(f"{prefix}: %(levelname)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(handler)
    logging.getLogger("keizoku").setLevel(logging.INFO)
    try:
        yield handler
    finally:
        logging.getLogger().removeHandler(handler)


def cmd_sim(args: argparse.Namespace) -> int:
    if args.walk_demo:
        from keizoku.benchmarks.walking import walk_demo

        out = walk_demo(scene=args.scene, seed=args.seed, record=args.record)
        state = "FELL" if out["fell"] else "walked over the step"
        rec = f", recording {out['record']}" if out["record"] else ""
        print(f"scene {out['scene']} seed {out['seed']}: {state} ({100 * out['step_height_m']:.1f} cm step, "
              f"end {100 * (out['end_error_m'] or 0):.1f} cm from plan, {out['sim_seconds']:.1f} s){rec}")
        return 1 if out["fell"] else 0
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
    """The main job: the ``door_carry_valve`` mission through the executive, headless.

    Opens the door while mapping the room, carries the box over the step to the second table,
    turns the valve; prints the summary line (success, stop time) and writes the Rerun recording
    and the summary JSON to ``--out``.
    """
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record, summary_path = out / "demo.rrd", out / "demo_summary.json"
    print(f"keizoku demo: mission {args.mission} (scene drc_indoor, seed {args.seed}), headless; this takes "
          "a while (the whole robot is simulated, sensors, mapping and recognition included)", flush=True)
    run_args = build_parser().parse_args(["run", args.mission, "--seed", str(args.seed), "--record", str(record),
                                          "--summary", str(summary_path)])
    rc = cmd_run(run_args)
    print(f"outputs: recording {record} (open with `rerun {record}`), summary {summary_path}")
    return rc


def cmd_run(args: argparse.Namespace) -> int:
    with log_to_stderr(args.verbose):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from keizoku.executive.progress import ProgressLine
    from keizoku.executive.runner import Runner

    runner = Runner(args.mission, scene=args.scene, seed=args.seed, style=args.style, realtime=args.realtime,
                    record=args.record, resume=args.resume, sensors=not args.no_sensors,
                    checkpoint=args.checkpoint, checkpoint_period=args.checkpoint_period,
                    max_seconds=args.max_seconds, thermal_limiter=not args.no_thermal_limiter)
    progress = ProgressLine(sys.stdout)
    try:
        try:
            summary = runner.run(progress=progress.update)
        except KeyboardInterrupt:  # an operator stop: halt the skills safely, then summarise
            progress.close()
            print("keizoku: stopping (Ctrl-C again to abort)", file=sys.stderr)
            runner.request_stop("interrupted from the terminal")
            summary = runner.run(progress=progress.update)
    finally:
        progress.close()
        runner.close()
    if args.summary:
        summary.write(args.summary)
    print(summary.line() + (f"; recording {args.record}" if args.record else ""))
    return 0 if summary.success else 1


def cmd_trees(args: argparse.Namespace) -> int:
    from keizoku.executive.loader import describe_missions

    rows = describe_missions()
    width = max((len(r[0]) for r in rows), default=4)
    for name, kind, scene, description in rows:
        print(f"{name:<{width}}  {kind:<6} scene {scene:<10} {description}")
    return 0


def cmd_skills(args: argparse.Namespace) -> int:
    from keizoku.executive.plugins import registry

    reg = registry()
    for name in reg.names():
        skill = reg[name]
        print(f"{skill.describe()}  <- {reg.sources[name]}")
        if skill.description:
            print(f"    {skill.description}")
        for p in skill.parameters:
            default = "required" if p.required else repr(p.default)
            doc = f"  {p.doc}" if p.doc else ""
            print(f"    {p.name}: {p.type} = {default}{doc}")
    for error in reg.errors:
        print(f"not loaded: {error}")
    return 0


# Commands that live beside their subsystem: (name, module, help). Each module defines
# ``add_arguments(parser)`` and ``run(args) -> int`` and imports its heavy dependencies lazily, so
# building the parser stays cheap and a subsystem owns its own flags.
PLUGGED_COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("identify", "keizoku.benchmarks.identify", "identify model parameters in sim (thermal, velocity-error)"),
    ("eval", "keizoku.benchmarks.evaluation", "run batches of trials over seeds in parallel workers"),
    ("report", "keizoku.benchmarks.report", "turn benchmark and eval results into one HTML/markdown report"),
    ("robot", "keizoku.executive.link.robot_command", "run a mission and serve the operator link"),
    ("operator", "keizoku.executive.link.operator_command", "the operator's console over the link"),
)


def _add_plugged(sub, name: str, module: str, help_text: str) -> None:
    import importlib

    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        reason = f"keizoku {name} is not built yet ({exc})"
        p = sub.add_parser(name, help=f"{help_text} [not built yet]")
        p.add_argument("rest", nargs=argparse.REMAINDER)

        def missing(args: argparse.Namespace, reason: str = reason) -> int:
            raise CliError(reason)

        p.set_defaults(func=missing)
        return
    p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip().splitlines()[0])
    mod.add_arguments(p)
    p.set_defaults(func=mod.run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="keizoku", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sim", help="step a scene with the robot standing under its servo")
    p.add_argument("--scene", default="drc_indoor")
    p.add_argument("--seed", type=_non_negative_int, default=0)
    p.add_argument("--seconds", type=_positive(float), default=10.0)
    p.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording")
    p.add_argument("--no-sensors", action="store_true", help="no lidar and camera (physics only)")
    p.add_argument("--walk-demo", action="store_true",
                   help="instead of standing, walk through the doorway and over the step under the controller")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("bench", help="run a benchmark")
    p.add_argument("name")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("run", help="run a mission tree headless and print its summary")
    p.add_argument("mission", metavar="MISSION", help="a mission name (`keizoku trees`) or a tree file")
    p.add_argument("--scene", default=None, help="scene (default: the mission's own, else drc_indoor)")
    p.add_argument("--seed", type=_non_negative_int, default=0)
    p.add_argument("--style", choices=("during", "stop"), default="during",
                   help="recognise while moving (during) or stop and recognise (stop)")
    p.add_argument("--realtime", action="store_true", help="pace to the wall clock (slow parts in a worker)")
    p.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording")
    p.add_argument("--summary", metavar="FILE.json", help="write the summary as JSON")
    p.add_argument("--resume", metavar="DIR", help="resume the world model from a checkpoint directory")
    p.add_argument("--checkpoint", metavar="DIR",
                   help="write world-model checkpoints there (default with --resume: the resume directory)")
    p.add_argument("--checkpoint-period", type=_positive(float), default=5.0, metavar="S",
                   help="sim seconds between checkpoints (default 5)")
    p.add_argument("--max-seconds", type=_positive(float), default=None, metavar="T",
                   help="stop the mission after T sim seconds (default: the mission's)")
    p.add_argument("--no-sensors", action="store_true",
                   help="no lidar and camera (faster; no localization, map or recognition then)")
    p.add_argument("--no-thermal-limiter", action="store_true",
                   help="do not limit joint torques by the estimated temperatures")
    p.add_argument("-v", "--verbose", action="store_true", help="log task transitions to stderr")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("trees", help="list the mission trees")
    p.set_defaults(func=cmd_trees)

    p = sub.add_parser("skills", help="list the skills (built-in and plugins) with their parameters")
    p.set_defaults(func=cmd_skills)

    p = sub.add_parser("demo", help="run the main job headless (what `make demo` runs)")
    p.add_argument("--out", default="out")
    p.add_argument("--mission", default="door_carry_valve", help="the mission (default: the main one)")
    p.add_argument("--seed", type=_non_negative_int, default=0)
    p.set_defaults(func=cmd_demo)

    for name, module, help_text in PLUGGED_COMMANDS:
        _add_plugged(sub, name, module, help_text)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (CliError, ValueError, FileNotFoundError, NotImplementedError) as exc:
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
