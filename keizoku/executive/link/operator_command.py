"""``keizoku operator --connect ENDPOINT``: the operator's console over the link.

A command line with history and completion, the robot's state and each datum's age in the
bottom bar, command states as they change, and the robot's proposal when it waits for
``accept``/``reject``. ``--script FILE`` (or ``--command TEXT`` repeated) runs commands without
a terminal: one per line, ``wait`` waits for the previous command to end, ``sleep S`` pauses,
``# ...`` is a comment. ``--make-key FILE`` writes a fresh deployment key and exits.
"""

from __future__ import annotations

import argparse
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", default=None, metavar="ENDPOINT", help="the robot's endpoint")
    parser.add_argument("--key-file", default=None, help="the deployment key (default: $KEIZOKU_LINK_KEY)")
    parser.add_argument("--name", default="robot", help="the robot's name on the link")
    parser.add_argument("--operator", default="operator", help="this operator's name")
    parser.add_argument("--script", default=None, metavar="FILE", help="run these commands, then exit")
    parser.add_argument("--command", action="append", default=[], metavar="TEXT", help="a command (repeatable)")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds a `wait` may take")
    parser.add_argument("--rerun", action="store_true", help="show the robot's state in a Rerun viewer")
    parser.add_argument("--make-key", default=None, metavar="FILE", help="write a new deployment key and exit")


def _line(seen) -> str:
    why = f" ({seen.reason})" if seen.reason else ""
    return f"[{seen.id}] {seen.text}: {seen.state}{why}"


def _run_script(client, lines: list[str], timeout: float) -> int:
    last = None
    failed = 0
    for raw in lines:
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        if text == "wait":
            if last is not None:
                seen = client.wait(last, timeout=timeout)
                print(_line(seen), flush=True)
                failed += seen.state != "finished"
            continue
        if text.startswith("sleep"):
            time.sleep(float(text.split()[1]))
            continue
        last = client.send(text)
        print(f"[{last}] {text}: sent", flush=True)
    return 1 if failed else 0


def _console(client, args) -> int:
    from prompt_toolkit import PromptSession
    from prompt_toolkit.completion import WordCompleter
    from prompt_toolkit.history import FileHistory
    from prompt_toolkit.patch_stdout import patch_stdout
    from pathlib import Path

    from keizoku.executive.teleop.commands import WORDS, CommandError

    hist = Path.home() / ".keizoku_operator_history"
    session = PromptSession(history=FileHistory(str(hist)), completer=WordCompleter(list(WORDS), sentence=True))
    shown: dict[int, str] = {}

    def toolbar() -> str:
        s, ages = client.state, client.ages()
        age = " ".join(f"{k} {v:.1f}s" for k, v in sorted(ages.items())) or "no data yet"
        if s is None:
            return f" waiting for the robot... | ages: {age}"
        flags = ",".join(sorted(s.flags)) or "-"
        prop = f" | PROPOSAL: {client.proposal.text} (accept/reject)" if client.proposal else ""
        return (f" t={s.t:.1f}s pose=({s.x:.2f}, {s.y:.2f}, {s.yaw:.2f}) {s.controller} support={s.support} "
                f"autonomy={s.autonomy} flags={flags} running=[{s.command_id}] | ages: {age}{prop}")

    with patch_stdout():
        while True:
            for cid, seen in list(client.commands.items()):
                if shown.get(cid) != seen.state:
                    shown[cid] = seen.state
                    print(_line(seen))
            try:
                text = session.prompt("keizoku> ", bottom_toolbar=toolbar, refresh_interval=0.5)
            except (EOFError, KeyboardInterrupt):
                return 0
            if text.strip() in ("quit", "exit"):
                return 0
            if not text.strip():
                continue
            try:
                client.send(text)
            except CommandError as exc:
                print(f"not sent: {exc}")


def _rerun_view(client, stop) -> None:
    """The robot's path, pose and proposed footsteps in a Rerun viewer (map frame), at 2 Hz."""
    import rerun as rr

    rr.init("keizoku_operator", spawn=True)
    path: list[list[float]] = []
    while not stop.wait(0.5):
        s = client.state
        if s is None:
            continue
        rr.set_time("robot_time", duration=float(s.t))
        if not path or abs(path[-1][0] - s.x) + abs(path[-1][1] - s.y) > 0.02:
            path.append([s.x, s.y, 0.0])
        rr.log("map/robot/path", rr.LineStrips3D([path]))
        rr.log("map/robot/base", rr.Points3D([[s.x, s.y, s.z]], radii=0.08))
        p = client.proposal
        rr.log("map/proposal/footsteps", rr.Points3D([[x, y, 0.0] for x, y, _ in p.footsteps], radii=0.04)
               if p is not None and p.footsteps else rr.Clear(recursive=False))


def run(args: argparse.Namespace) -> int:
    from keizoku.executive.link.envelope import load_key, make_key
    from keizoku.executive.link.operator import OperatorClient

    if args.make_key:
        print(f"wrote a new deployment key to {make_key(args.make_key)} (copy it to the robot)")
        return 0
    if not args.connect:
        raise ValueError("--connect ENDPOINT is required (e.g. tcp/127.0.0.1:7447)")
    key = load_key(args.key_file)
    client = OperatorClient(key, args.connect, robot=args.name, operator=args.operator)
    stop_view = None
    if args.rerun:
        import threading

        stop_view = threading.Event()
        threading.Thread(target=_rerun_view, args=(client, stop_view), daemon=True).start()
    try:
        if args.script or args.command:
            lines = list(args.command)
            if args.script:
                with open(args.script) as f:
                    lines += f.read().splitlines()
            return _run_script(client, lines, args.timeout)
        if not sys.stdin.isatty():
            return _run_script(client, sys.stdin.read().splitlines(), args.timeout)
        return _console(client, args)
    finally:
        if stop_view is not None:
            stop_view.set()
        client.close()
