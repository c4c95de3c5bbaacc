"""``keizoku bench link --json``: the operator link's figures on loopback, two processes.

The robot (``keizoku robot``, flat scene, no cameras, paced to the wall clock) and an operator
client in this process, over Zenoh on a loopback TCP endpoint. Figures:

* ``narrowband_bit_per_s``: the robot->operator channel's peak over any one-second window,
  framing included (the robot's own accounting; must stay <= 9600);
* ``command_rtt_ms``: a command that does nothing physical (``autonomy high``) from the operator's
  send to its ``finished`` state back on the console (median of ``n_rtt``);
* ``stop_ack_s``: the operator's ``stop`` (sent while walking) to the robot handing it to the
  controller (the robot's wall clock: same machine). The link hands a verified stop to the
  controller before the next control tick; the supervisor's next executive tick (<= 0.1 s of
  sim time later) halts the skills and reports the stop's lifecycle;
* ``stop_to_rest_s``: the operator's ``stop`` to the robot at rest (its step finished, standing).

Targets: ``stop_ack_s`` <= 0.1, ``stop_to_rest_s`` <= 1.5.
"""

from __future__ import annotations

import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_link(n_rtt: int = 10, n_stops: int = 3, realtime: bool = True) -> dict:
    from keizoku.executive.link.envelope import load_key, make_key
    from keizoku.executive.link.operator import OperatorClient

    tmp = Path(tempfile.mkdtemp(prefix="keizoku_link_"))
    key_file = make_key(tmp / "key")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    cmd = [sys.executable, "-m", "keizoku.cli", "robot", "--mission", "walk_to_goal", "--listen", ep,
           "--key-file", str(key_file), "--scene", "flat", "--no-sensors", "--events", str(tmp / "events.json")]
    if not realtime:
        cmd.append("--stepped")
    robot = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    client = None
    try:
        line = robot.stdout.readline()
        if "listening on" not in line:
            raise RuntimeError(f"the robot did not start: {line.strip()}")
        client = OperatorClient(load_key(key_file), ep)
        client.wait_for(lambda c: c.state is not None and c.state.controller == "standing", 120)
        rtts = []
        for _ in range(n_rtt):
            t0 = time.time()
            cid = client.send("autonomy high")
            seen = client.wait(cid, timeout=30)
            rtts.append(seen.changed_at - t0)
        stops = []
        for k in range(n_stops):
            cid = client.send("forward 2 m" if k % 2 == 0 else "back 1 m")
            client.wait(cid, ("running",), 30)
            client.wait_for(lambda c: c.state is not None and "walking" in c.state.flags, 30)
            time.sleep(2.5)  # into steady walking (past the 1.4 s start double support): a foot may be in the air
            t_stop = time.time()
            sid = client.send("stop")
            client.wait(sid, timeout=30)
            stops.append((sid, t_stop))
            time.sleep(0.5)
        cid = client.send("abort")
        client.wait(cid, timeout=60)
        robot.communicate(timeout=120)
        ev = json.loads((tmp / "events.json").read_text())
    finally:
        if client is not None:
            client.close()
        if robot.poll() is None:
            robot.kill()
    acks, rests = [], []
    for sid, t_stop in stops:
        w = ev["stops"].get(str(sid))
        if w:
            acks.append(w["handled"] - t_stop)
            if "rest" in w:
                rests.append(w["rest"] - t_stop)
    return {
        "narrowband_bit_per_s": ev["downlink_peak_bit_per_s"],
        "command_rtt_ms": 1000 * statistics.median(rtts),
        "stop_ack_s": max(acks) if acks else None,
        "stop_to_rest_s": max(rests) if rests else None,
        "stop_ack_s_each": acks, "stop_to_rest_s_each": rests,
        "uplink_bit_per_s": ev["uplink_peak_bit_per_s"], "frames_sent": ev["frames_sent"],
        "realtime": realtime,
    }
