"""Issue 8: an operator drives door_valve from another process over Zenoh on loopback, task-level only.

The robot runs ``keizoku robot --mission door_valve --lockstep`` with its real sensors (the door
and the valve are recognised on the lidar's cloud); lockstep holds the simulator while the robot
waits on the operator, so the run is the same however long the operator (or the machine) takes.
The operator script answers the robot's proposals with task commands: ``open door``, then
``turn valve``; success is read from both ends (the operator's command states, the robot's
summary JSON) and must agree; the mission's own success is the skills' (see the test's docstring).
One run: about 2.7 CPU-minutes here (it simulates about 150 s of the mission).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("teleop")]

# Two-process runs here (lockstep: at 5d6e693 seed 0 gave the summary of `keizoku run door_valve
# --seed 0` figure for figure): at 0de637d seed 0 SUCCESS in 135.3 s (1.04 turns in 6 strokes, the
# first three cut to ~28 deg; localization 19.6 cm off at the end), seed 1 SUCCESS in 144.5 s (1.02
# turns in 4 strokes; 1.6 cm off); at 32c1ccc (newer turn_valve and localization) seed 0 146.6 s
# (1.03 turns, 4 strokes; 13.4 cm), seed 1 154.3 s (1.02 turns, 4 strokes; 3.7 cm). Seed 1 has
# the margin (the better localization in both).
SEED = 1
TASK_TIMEOUT_S = 1200.0  # wall: one task is 1-2 min on a quiet machine, the CI machine is shared


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def drive_door_valve(tmp: Path, seed: int, log=None) -> dict:
    """Run the two processes; return what each end saw.

    Returns:
        ``{"seen": {text: (state, reason)}, "proposals": [...], "summary": {...}, "events": {...},
        "returncode": int, "out": str, "wall_s": float}``.
    """
    from keizoku.executive.link.envelope import load_key, make_key
    from keizoku.executive.link.operator import OperatorClient

    key_file = make_key(tmp / "link.key")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    t0 = time.time()
    log_file = open(tmp / "robot.log", "w")  # a file, not a pipe: -v logs would fill a pipe nobody reads
    robot = subprocess.Popen(
        [sys.executable, "-m", "keizoku.cli", "robot", "--mission", "door_valve", "--seed", str(seed),
         "--listen", ep, "--key-file", str(key_file), "--lockstep", "--summary", str(tmp / "summary.json"),
         "--events", str(tmp / "events.json"), "-v"],
        stdout=log_file, stderr=subprocess.STDOUT, text=True, env={**os.environ, "MUJOCO_GL": "egl"})
    client = None
    seen, proposals = {}, []
    try:
        while "listening on" not in (tmp / "robot.log").read_text():
            assert robot.poll() is None and time.time() - t0 < 120, (tmp / "robot.log").read_text()[-2000:]
            time.sleep(0.1)
        client = OperatorClient(load_key(key_file), ep)
        for task in ("open door", "turn valve"):
            # at autonomy high the robot proposes its next task and waits (the sim held)
            client.wait_for(lambda c: c.proposal is not None and c.state is not None and "waiting" in c.state.flags,
                            300)
            proposals.append(client.proposal.text)
            cid = client.send(task)
            s = client.wait(cid, timeout=TASK_TIMEOUT_S)
            seen[task] = (s.state, s.reason)
            if log:
                log(f"{task}: {s.state} {s.reason} at {time.time() - t0:.0f} s wall")
            if s.state != "finished":  # end the run (its summary says why)
                client.wait(client.send("abort"), timeout=300)
                break
        robot.wait(timeout=300)
    finally:
        if client is not None:
            client.close()
        if robot.poll() is None:
            robot.kill()
            robot.wait()
        log_file.close()
    out = (tmp / "robot.log").read_text()
    summary = json.loads((tmp / "summary.json").read_text()) if (tmp / "summary.json").exists() else {}
    events = json.loads((tmp / "events.json").read_text()) if (tmp / "events.json").exists() else {}
    return {"seen": seen, "proposals": proposals, "summary": summary, "events": events,
            "returncode": robot.returncode, "out": out, "wall_s": time.time() - t0}


def test_operator_drives_door_valve_with_task_commands(tmp_path):
    """What the link and the supervisor owe the operator, whatever the skills do.

    Whether door_valve itself succeeds is the skills' matter (issue 7) and is not asserted: a whole
    mission is a long chaotic trajectory, and another machine's BLAS takes it elsewhere (CI's once
    changed a result; here a 0.1 s shift in when a task starts turned seed 0 into a planning
    failure). Here, two processes at 32c1ccc, seeds 0 and 1 both succeeded (146.6 s and 154.3 s).
    """
    got = drive_door_valve(tmp_path, SEED)
    tail = got["out"][-600:]
    s = got["summary"]
    assert got["returncode"] == 0 and s, tail
    assert s["mission"] == "door_valve/teleop"
    # each task command, sent after the robot proposed it, ended finished, or failed with its reason
    tasks = list(got["seen"])
    assert tasks and tasks == ["open door", "turn valve"][:len(tasks)], got["seen"]
    assert got["proposals"] == [f"next task: {t}" for t in tasks]
    for task, (state, reason) in got["seen"].items():
        assert state == "finished" and reason == "" or state == "failed" and reason, (task, state, reason, tail)
    # the operator's view and the robot's agree
    all_finished = tasks == ["open door", "turn valve"] and all(st == "finished" for st, _ in got["seen"].values())
    assert s["success"] == all_finished, (s["failure_reason"], got["seen"])
    assert (s["failure_reason"] is None) == all_finished
    assert "open_door" in s["per_task_durations"]
    # nobody else's commands got in, and the narrowband stayed in its budget
    assert got["events"]["refused"] == []
    assert 0 < got["events"]["downlink_peak_bit_per_s"] <= 9600
