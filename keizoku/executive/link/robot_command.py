"""``keizoku robot --mission M --listen ENDPOINT``: run a mission under operator commands over the link.

The executive runs the mission's tasks when the operator selects them (task-level commands), or
runs motion-level commands, at the autonomy level the operator sets (see
``keizoku.executive.teleop.supervisor``). Commands are accepted only in envelopes signed with the
deployment key (``--key-file`` or ``$KEIZOKU_LINK_KEY``).
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mission", required=True, help="the mission whose tasks the operator selects")
    parser.add_argument("--listen", required=True, metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447")
    parser.add_argument("--key-file", default=None, help="the deployment key (default: $KEIZOKU_LINK_KEY)")
    parser.add_argument("--name", default="robot", help="the robot's name on the link")
    parser.add_argument("--scene", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--autonomy", choices=("low", "high", "full"), default="high")
    parser.add_argument("--no-sensors", action="store_true", help="no lidar and camera (faster)")
    parser.add_argument("--stepped", action="store_true",
                        help="run the sim as fast as it goes instead of pacing it to the wall clock")
    parser.add_argument("--lockstep", action="store_true",
                        help="stepped, and the sim is held while the robot waits on the operator "
                             "(reproducible teleoperated runs: tests)")
    parser.add_argument("--outdoor", action="store_true", help="broadband always up (indoors: bursts every 30 s)")
    parser.add_argument("--max-seconds", type=float, default=None, help="end the run after this much sim time")
    parser.add_argument("--summary", default=None, metavar="FILE.json")
    parser.add_argument("--events", default=None, metavar="FILE.json",
                        help="write the link's figures at exit (stop wall times, channel peaks, refusals)")
    parser.add_argument("-v", "--verbose", action="store_true")


def run(args: argparse.Namespace) -> int:
    from keizoku.cli import log_to_stderr

    with log_to_stderr(args.verbose, "keizoku robot"):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    import time

    from keizoku.executive.link.channel import Broadband
    from keizoku.executive.link.envelope import load_key
    from keizoku.executive.link.robot import RobotLink
    from keizoku.executive.loader import load_mission
    from keizoku.executive.runner import Runner
    from keizoku.executive.teleop.supervisor import Supervisor

    key = load_key(args.key_file)
    mission = load_mission(args.mission)
    sup = Supervisor(mission, autonomy=args.autonomy)
    runner = Runner(sup.build_mission(), scene=args.scene, seed=args.seed, sensors=not args.no_sensors,
                    realtime=not (args.stepped or args.lockstep), max_seconds=args.max_seconds)
    link = RobotLink(runner, sup, key, args.listen, robot=args.name,
                     broadband=Broadband(outdoor=args.outdoor, start=time.time()), lockstep=args.lockstep)
    print(f"keizoku robot: mission {mission.name} on {runner.scene}, listening on {args.listen} "
          f"as {args.name!r}", flush=True)
    try:
        summary = link.run()
    except KeyboardInterrupt:  # abort (halting the skills safely), then summarise
        sup.submit_internal("abort")
        summary = link.run()
    finally:
        link.close()
        runner.close()
    if args.summary:
        summary.write(args.summary)
    if args.events:
        import json
        from pathlib import Path

        Path(args.events).write_text(json.dumps({
            "stops": {str(k): v for k, v in sup.stop_walls.items()},
            "downlink_peak_bit_per_s": link.downlink.peak_bits_per_s(),
            "uplink_peak_bit_per_s": link.uplink.peak_bits_per_s(),
            "frames_sent": link.frames_sent, "refused": link.refused, "held_s": link.held_s,
            "stops_sim": {str(cid): {"submitted_tick": sup.submitted_tick.get(cid), "handled_tick": tick,
                                     "handled_sim_s": t,
                                     "halted_sim_s": sup.stop_walls.get(cid, {}).get("halted_sim_s", t),
                                     "rest_sim_s": sup.stop_walls.get(cid, {}).get("rest_sim_s")}
                          for cid, (tick, t) in sup.stop_handled_at.items()},
            "commands": {str(r.id): {"text": r.text, "state": r.state.value, "reason": r.reason,
                                     "history_sim_s": r.history} for r in sup.book.records.values()}}, indent=1))
    print(summary.line() + f"; link: {link.frames_sent} frames, peak {link.downlink.peak_bits_per_s():.0f} bit/s, "
          f"{len(link.refused)} envelopes refused", flush=True)
    return 0 if summary.success else 1
