"""The supervisor on the simulated robot, in process and across two processes over Zenoh on loopback."""

import json
import os
import socket
import subprocess
import sys

import pytest

from keizoku.executive.loader import load_mission
from keizoku.executive.runner import Runner
from keizoku.executive.teleop.lifecycle import CommandState
from keizoku.executive.teleop.supervisor import Supervisor
from keizoku.sim.backend import SimBackend

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("teleop")]

# At rest within one step of a stop: the step in flight (a single support, 0.7 s, after up to a
# double support, 0.21 s) and the halt's shorter final double support (0.49 s): 1.4 s, the link
# benchmark's 1.5 s target.
STOP_TO_REST_S = 1.5


def _until(runner, pred, seconds):
    t_end = runner.now + seconds
    while runner.now < t_end and not pred():
        runner.step()
    return pred()


@pytest.fixture
def teleop():
    sup = Supervisor(load_mission("walk_to_goal"), autonomy="high")
    runner = Runner(sup.build_mission(), backend=SimBackend(scene="flat", seed=0, lidar=False, camera=False))
    yield sup, runner
    runner.close()


def test_operator_commands_on_the_supervisor(teleop):
    sup, r = teleop
    book = sup.book

    def final(cid):
        return cid in book.records and book.records[cid].state.final

    # at autonomy high the mission's next task is proposed, not started
    assert _until(r, lambda: sup.proposal is not None, 10)
    assert sup.proposal.kind == "task_transition" and sup.task is None
    # a motion command walks (its footstep plan needs only 'high')
    x0 = sup._stance_in_map()[0]
    sup.submit(1, "forward 0.6 m")
    assert _until(r, lambda: final(1), 20) and book.records[1].state is CommandState.FINISHED
    assert sup._stance_in_map()[0] - x0 == pytest.approx(0.6, abs=0.03)
    # bad text and a motion while another motion runs are rejected with their reasons
    sup.submit(2, "fly away")
    sup.submit(3, "forward 2 m")
    sup.submit(4, "left a bit")
    _until(r, lambda: final(2) and final(4), 1.0)
    assert book.records[2].state is CommandState.REJECTED and "unknown command" in book.records[2].reason
    assert book.records[4].state is CommandState.REJECTED and "busy with 'forward 2 m'" in book.records[4].reason
    # stop: handed to the controller in the tick it is processed, at rest within about a step
    assert _until(r, lambda: r.controller.gait.walking, 3.0)
    _until(r, lambda: False, 1.0)
    sup.submit(5, "stop")
    ticks_before = sup.ticks
    assert _until(r, lambda: 5 in sup.stop_handled_at, 0.2)
    tick, t_stop = sup.stop_handled_at[5]
    assert tick == ticks_before + 1  # the first executive tick after it arrived
    assert book.records[3].state is CommandState.FAILED and book.records[3].reason == "stopped by the operator"
    assert _until(r, lambda: final(5), 5.0) and book.records[5].state is CommandState.FINISHED
    assert not sup.controller.fallen
    # autonomy low: the footstep plan is proposed and runs only once accepted; a rejection fails it
    sup.submit(6, "autonomy low")
    sup.submit(7, "back 0.3 m")
    assert _until(r, lambda: sup.proposal is not None and sup.proposal.kind == "footstep_plan", 2.0)
    assert len(sup.proposal.footsteps) >= 2 and not r.controller.gait.walking
    sup.submit(8, "reject")
    assert _until(r, lambda: final(7), 2.0)
    assert book.records[7].state is CommandState.FAILED and "rejected" in book.records[7].reason
    sup.submit(9, "back 0.3 m")
    assert _until(r, lambda: sup.proposal is not None and sup.proposal.kind == "footstep_plan", 2.0)
    sup.submit(10, "accept")
    assert _until(r, lambda: final(9), 15.0) and book.records[9].state is CommandState.FINISHED
    # abort ends the run
    sup.submit(11, "abort")
    assert _until(r, lambda: r.done, 10.0)
    s = r.summary()
    assert not s.success and "aborted by the operator" in s.failure_reason


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_robot_and_operator_in_two_processes(tmp_path):
    from keizoku.executive.link.envelope import load_key, make_key
    from keizoku.executive.link.operator import OperatorClient

    key_file = make_key(tmp_path / "link.key")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    robot = subprocess.Popen(
        [sys.executable, "-m", "keizoku.cli", "robot", "--mission", "walk_to_goal", "--listen", ep,
         "--key-file", str(key_file), "--scene", "flat", "--no-sensors", "--stepped",
         "--summary", str(tmp_path / "s.json"), "--events", str(tmp_path / "events.json")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "MUJOCO_GL": "egl"})
    client = None
    try:
        assert "listening on" in robot.stdout.readline()
        client = OperatorClient(load_key(key_file), ep)
        client.wait_for(lambda c: c.state is not None and c.state.controller == "standing", 120)
        cid = client.send("forward 0.4 m")
        seen = client.wait(cid, timeout=120)
        assert seen.state == "finished", seen
        assert client.state.x == pytest.approx(0.4, abs=0.05)
        # a replayed and a forged envelope are refused, with reasons, and change nothing
        client.send_raw(client.last_envelope)
        forged = bytearray(client.signer.sign("forward 1 m")[1])
        forged[-1] ^= 0x01
        client.send_raw(bytes(forged))
        client.wait_for(lambda c: len(c.refusals) >= 2, 30)
        reasons = " ".join(r for _, _, r in client.refusals)
        assert "replayed" in reasons and "forged" in reasons
        assert client.commands[cid].state == "finished"
        assert not client.state.flags & {"walking"}
        # oversized and malformed envelopes are refused with reasons too; signed commands the robot
        # cannot parse or has no such task for are rejected with theirs, and the robot goes on
        client.send_raw(b"\x95" + b"x" * 300)
        client.send_raw(b"\xc1" * 40)
        client.wait_for(lambda c: len(c.refusals) >= 4, 30)
        reasons = " ".join(r for _, _, r in client.refusals)
        assert "oversized" in reasons and "malformed" in reasons
        client.check = False  # send what the console's own parse would have caught
        bad = {client.send("fly to the moon"): "unknown command", client.send("turn valve"): "has no 'turn valve'"}
        for bid, why in bad.items():
            seen = client.wait(bid, timeout=60)
            assert seen.state == "rejected" and why in seen.reason, seen
        # stop while walking: handed to the controller in the first executive tick after it
        # arrived, the walk at rest within about a step (the robot's sim-time figures, --events)
        wid = client.send("forward 3 m")
        client.wait_for(lambda c: c.state is not None and "walking" in c.state.flags, 60)
        t = client.state.t
        client.wait_for(lambda c: c.state.t > t + 3.0, 60)  # past the 1.4 s start and the first steps
        sid = client.send("stop")
        assert client.wait(sid, timeout=60).state == "finished"
        assert client.wait(wid, timeout=60).state == "failed"
        assert client.commands[wid].reason == "stopped by the operator"
        assert 0.05 < client.state.x - 0.4 < 2.5 and "fallen" not in client.state.flags  # stopped short of 3 m
        cid = client.send("abort")
        assert client.wait(cid, timeout=60).state == "finished"
        out, _ = robot.communicate(timeout=120)
        assert "4 envelopes refused" in out
        peak = float(out.split("peak ")[1].split(" bit/s")[0])
        assert 0 < peak <= 9600
        stop = json.loads((tmp_path / "events.json").read_text())["stops_sim"][str(sid)]
        assert stop["handled_tick"] == stop["submitted_tick"] + 1
        assert 0.0 < stop["rest_sim_s"] <= STOP_TO_REST_S, stop
    finally:
        if client is not None:
            client.close()
        if robot.poll() is None:
            robot.kill()


def test_lost_link_pauses_at_the_end_of_the_step_and_waits_for_resume():
    """The operator vanishes mid-walk (no commands, no heartbeats): after LINK_TIMEOUT_S the robot
    ends its step, stands and waits; a reconnected operator resumes it. Paced to the wall clock,
    as `keizoku robot` runs by default, so the link's timeout is seconds of walking."""
    import time

    from keizoku.executive.link.operator import OperatorClient
    from keizoku.executive.link.robot import LINK_TIMEOUT_S, RobotLink

    key = bytes(range(32))
    sup = Supervisor(load_mission("walk_to_goal"), autonomy="high")
    runner = Runner(sup.build_mission(), backend=SimBackend(scene="flat", seed=0, lidar=False, camera=False),
                    realtime=True)
    ep = f"tcp/127.0.0.1:{_free_port()}"
    link = RobotLink(runner, sup, key, ep)
    clients = []

    def step_until(pred, wall_s):
        t_end = time.time() + wall_s
        while not pred():
            assert time.time() < t_end, "timed out"
            link.step()

    try:
        clients.append(OperatorClient(key, ep))
        step_until(lambda: clients[0].state is not None and clients[0].state.controller == "standing", 60)
        cid = clients[0].send("forward 5 m")
        step_until(lambda: runner.controller.gait.walking, 30)
        x0 = sup._stance_in_map()[0]
        t_walk = runner.now
        step_until(lambda: runner.now > t_walk + 1.5, 30)
        clients.pop().close()  # the operator is gone
        t_gone = time.time()
        step_until(lambda: sup.link_lost, 30)
        assert time.time() - t_gone > LINK_TIMEOUT_S - 1.0  # the last heartbeat was up to 1 s before
        t_lost = runner.now
        step_until(lambda: sup.book.records[cid].state.final and sup.controller.at_rest(), 30)
        assert runner.now - t_lost <= STOP_TO_REST_S + 0.1  # the step ended, then rest (+ the tick it waited)
        rec = sup.book.records[cid]
        assert rec.state is CommandState.FAILED and rec.reason == "paused: link lost"
        assert sup.paused and not sup.controller.fallen
        x_rest = sup._stance_in_map()[0]
        assert 0.1 < x_rest - x0 < 4.0  # it had walked, and stopped well short of the goal
        t_rest = runner.now
        step_until(lambda: runner.now > t_rest + 2.0, 30)  # it waits where it stands
        assert sup._stance_in_map()[0] == pytest.approx(x_rest, abs=0.01) and not sup.controller.walking
        clients.append(OperatorClient(key, ep))  # the link is back: the operator resumes
        rid = clients[0].send("resume")
        step_until(lambda: rid in sup.book.records and sup.book.records[rid].state.final, 30)
        assert sup.book.records[rid].state is CommandState.FINISHED and not sup.paused and not sup.link_lost
    finally:
        for c in clients:
            c.close()
        link.close()
        runner.close()


def test_a_flood_of_forged_and_bad_commands_never_disturbs_the_robot():
    """500 forged envelopes and 300 signed nonsense commands at once: every frame stays packable and
    within the 9600 bit/s budget, the command states all reach the operator over the next frames,
    refusals beyond the queue are counted, and the robot still obeys its operator."""
    import time
    import types

    from keizoku.executive.link import telemetry as tm
    from keizoku.executive.link.channel import Narrowband
    from keizoku.executive.link.envelope import EnvelopeSigner
    from keizoku.executive.link.robot import MAX_QUEUED_REFUSALS, RobotLink

    key = bytes(range(32))
    sup = Supervisor(load_mission("walk_to_goal"), autonomy="high")
    runner = Runner(sup.build_mission(), backend=SimBackend(scene="flat", seed=0, lidar=False, camera=False))
    link = RobotLink(runner, sup, key, f"tcp/127.0.0.1:{_free_port()}")
    link.uplink = Narrowband(bits_per_s=1e9)  # a fat uplink, so the whole flood reaches the verifier
    zenoh_pub, frames = link.pub, []
    link.pub = types.SimpleNamespace(put=frames.append)  # keep what would go out on the link
    try:
        _until(runner, lambda: sup.ticks >= 1, 10)
        mallory = EnvelopeSigner(b"not the deployment key at all", "operator")
        for _ in range(500):
            link._on_envelope(mallory.sign("stop")[1])  # what the Zenoh subscriber calls
        operator = EnvelopeSigner(key, "operator")
        ids = [operator.sign("fly")[0] for _ in range(300)]
        for cid in ids:
            sup.submit(cid, "fly")
        ok_id, env = operator.sign("autonomy low")
        link._on_envelope(env)
        _until(runner, lambda: ok_id in sup.book.records and sup.book.records[ok_id].state.final, 1.0)
        assert sup.book.records[ok_id].state is CommandState.FINISHED and not sup.controller.fallen
        t0 = time.time()
        for k in range(300):  # 30 s of the link's frames
            link.publish(now=t0 + 0.1 * k)
        seen = {}
        refusals = 0
        for f in frames:
            for it in tm.unpack_frame(f):
                if isinstance(it, tm.CommandStatus):
                    seen[it.id] = (it.state, it.reason)
                refusals += isinstance(it, tm.Refusal)
        assert all(seen.get(c, ("?",))[0] == "rejected" and "unknown command" in seen[c][1] for c in ids)
        assert seen[ok_id][0] == "finished"
        assert refusals == MAX_QUEUED_REFUSALS and link.refusals_unreported == 500 - MAX_QUEUED_REFUSALS
        assert link.downlink.peak_bits_per_s() <= 9600
    finally:
        link.pub = zenoh_pub
        link.close()
        runner.close()
