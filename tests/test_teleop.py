"""Teleop: the command vocabulary, signed envelopes, the narrowband budget, telemetry, the supervisor."""

import math
import time

import numpy as np
import pytest

from keizoku.executive.link import telemetry as tm
from keizoku.executive.link.channel import Broadband, Narrowband
from keizoku.executive.link.envelope import (
    MAX_ENVELOPE, EnvelopeRejected, EnvelopeSigner, EnvelopeVerifier, LinkKeyError, load_key, make_key)
from keizoku.executive.teleop.commands import A_BIT_M, CommandError, Kind, Level, parse

KEY = bytes(range(32))


# --- vocabulary ------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, kind, args", [
    ("open door", Kind.OPEN_DOOR, {}),
    ("  Turn   Valve ", Kind.TURN_VALVE, {}),
    ("carry box to the place_table", Kind.CARRY, {"object": "box", "place": "place_table"}),
    ("go to valve", Kind.GO_TO, {"target": "valve"}),
    ("forward", Kind.MOVE, {"dx": 1.0, "dy": 0.0, "dyaw": 0.0}),
    ("forward a bit", Kind.MOVE, {"dx": A_BIT_M, "dy": 0.0, "dyaw": 0.0}),
    ("back 0.5 m", Kind.MOVE, {"dx": -0.5, "dy": 0.0, "dyaw": 0.0}),
    ("left 20 cm", Kind.MOVE, {"dx": 0.0, "dy": 0.2, "dyaw": 0.0}),
    ("right", Kind.MOVE, {"dx": 0.0, "dy": -1.0, "dyaw": 0.0}),
    ("turn left 30 deg", Kind.TURN, {"dx": 0.0, "dy": 0.0, "dyaw": math.radians(30)}),
    ("turn right a bit", Kind.TURN, {"dx": 0.0, "dy": 0.0, "dyaw": -math.radians(15)}),
    ("look at valve", Kind.LOOK_AT, {"target": "valve"}),
    ("autonomy full", Kind.AUTONOMY, {"level": "full"}),
])
def test_commands_parse(text, kind, args):
    cmd = parse(text)
    assert cmd.kind is kind
    for k, v in args.items():
        assert cmd.args[k] == pytest.approx(v) if isinstance(v, float) else cmd.args[k] == v


def test_levels_and_preemption():
    assert parse("open door").level is Level.TASK and parse("forward").level is Level.MOTION
    assert parse("stop").preempts and parse("pause").preempts and not parse("forward").preempts


@pytest.mark.parametrize("text, message", [
    ("", "empty command"),
    ("fly", "unknown command 'fly'"),
    ("forward 9 m", "distance must be in (0, 5] m"),
    ("forward quickly", "expected 'a bit' or a distance"),
    ("turn around", "expected 'turn left' or 'turn right'"),
    ("autonomy max", "autonomy: expected one of low, high, full"),
    ("go to", "go to: expected a target"),
    ("carry box", "carry: expected 'carry box to <place>'"),
    ("x" * 200, "command too long"),
    ("stop\x00", "control characters"),
])
def test_bad_commands_are_one_line_errors(text, message):
    with pytest.raises(CommandError) as e:
        parse(text)
    assert message in str(e.value) and "\n" not in str(e.value)


# --- envelopes ---------------------------------------------------------------------------------------
def test_signed_envelopes_verify_and_replays_forgeries_stale_oversized_are_refused():
    signer, verifier = EnvelopeSigner(KEY, "op"), EnvelopeVerifier(KEY)
    seq, env = signer.sign("forward 1 m")
    v = verifier.verify(env)
    assert (v.seq, v.text, v.operator) == (seq, "forward 1 m", "op")
    with pytest.raises(EnvelopeRejected, match="replayed"):
        verifier.verify(env)
    forged = bytearray(signer.sign("stop")[1])
    forged[5] ^= 0x01
    with pytest.raises(EnvelopeRejected, match="forged|malformed"):
        verifier.verify(bytes(forged))
    other = EnvelopeSigner(b"another key of 16+ bytes", "op")
    with pytest.raises(EnvelopeRejected, match="forged"):
        verifier.verify(other.sign("stop")[1])
    with pytest.raises(EnvelopeRejected, match="stale"):
        verifier.verify(signer.sign("stop", now=time.time() - 120)[1])
    with pytest.raises(EnvelopeRejected, match="oversized"):
        verifier.verify(b"x" * (MAX_ENVELOPE + 1))
    with pytest.raises(EnvelopeRejected, match="malformed"):
        verifier.verify(b"\xc1" * 40)
    assert verifier.verify(signer.sign("stop")[1]).text == "stop"  # the verifier still works


def test_keys_load_from_file_or_environment(tmp_path, monkeypatch):
    p = make_key(tmp_path / "k")
    assert len(load_key(p)) == 32 and (p.stat().st_mode & 0o077) == 0
    monkeypatch.delenv("KEIZOKU_LINK_KEY", raising=False)
    with pytest.raises(LinkKeyError, match="no link key"):
        load_key()
    monkeypatch.setenv("KEIZOKU_LINK_KEY", "short")
    with pytest.raises(LinkKeyError, match="too short"):
        load_key()


# --- channels and telemetry ----------------------------------------------------------------------------
def test_narrowband_refuses_frames_over_the_budget_and_measures_the_peak():
    nb = Narrowband(bits_per_s=9600)
    sent = sum(nb.try_send(100, t) for t in np.arange(0.0, 2.0, 0.01))  # asks for 200 frames/s of 100 B
    assert nb.refused > 0 and sent < 200
    assert nb.peak_bits_per_s() <= 9600
    assert Broadband(outdoor=True).available(12.3)
    bb = Broadband(period_s=30, burst_s=2, start=0.0)
    assert bb.available(1.0) and not bb.available(10.0) and bb.available(31.0)


def test_telemetry_round_trips_within_its_quantisation():
    state = tm.StatePreview(12.5, 3.21, -1.5, 0.98, 1.234, "walking", "left", "low",
                            frozenset({"walking", "waiting"}), 77)
    status = tm.CommandStatus(5, "failed", "stopped by the operator")
    joints = tm.JointsSample(3.0, np.linspace(-1, 1, 33), np.linspace(-200, 200, 33), np.full(33, 41.0))
    prop = tm.Proposal(2, "forward 1 m: 5 footsteps", [(0.2, 0.1, 0.0), (0.4, -0.1, 0.3)])
    frame = tm.pack_frame([(tm.Item.STATE, state.pack()), (tm.Item.STATUS, status.pack()),
                           (tm.Item.JOINTS, joints.pack()), (tm.Item.PROPOSAL, prop.pack()),
                           (tm.Item.REFUSAL, tm.Refusal(9, "replayed").pack())])
    s, st, j, p, r = tm.unpack_frame(frame)
    assert (s.x, s.y, s.controller, s.support, s.autonomy, s.command_id) == (3.21, -1.5, "walking", "left", "low", 77)
    assert s.flags == {"walking", "waiting"} and abs(s.yaw - 1.234) < 1e-4
    assert (st.id, st.state, st.reason) == (5, "failed", "stopped by the operator")
    assert np.allclose(j.q, joints.q, atol=1e-3) and np.allclose(j.tau, joints.tau, atol=0.1)
    assert p.footsteps[1] == pytest.approx((0.4, -0.1, math.radians(18)), abs=0.02)
    assert (r.seq, r.reason) == (9, "replayed")
    # the thesis's rates fit the budget: 10 state frames/s, statuses at 5 Hz, joints at 1 Hz
    per_s = 10 * (len(state.pack()) + 4 + 2) + 5 * (len(status.pack()) + 2) + len(joints.pack()) + 2
    assert 8 * (per_s + 10 * 24) < 9600
    with pytest.raises(ValueError, match="telemetry"):
        tm.unpack_frame(b"\x00\x01")


# --- the supervisor's task selection, on a stand-in mission (no simulator) ----------------------------
def _stand_in_supervisor(autonomy="high"):
    """A supervisor over a mission whose tasks are instant py_trees Success nodes (``go to`` checks its
    target as the DRC missions' does), ticked without a simulator."""
    import types
    from pathlib import Path

    import py_trees

    from keizoku.executive.loader import Mission
    from keizoku.executive.teleop.supervisor import Supervisor

    def go_to(target):
        if target != "valve":
            raise ValueError(f"no target {target!r} to go to; known: valve")
        return py_trees.behaviours.Success(name="go_to_valve")

    module = types.SimpleNamespace(
        build_tree=None, TASK_ORDER=[("open door", {}), ("turn valve", {})],
        build_tasks=lambda ctx: {"open door": lambda: py_trees.behaviours.Success(name="door"),
                                 "turn valve": lambda: py_trees.behaviours.Success(name="valve"), "go to": go_to})
    sup = Supervisor(Mission(name="stand_in", path=Path("<stand_in>"), kind="python", module=module), autonomy)
    standing = types.SimpleNamespace(at_rest=lambda: True, halt=lambda: None)  # a robot that stands still
    ctx = types.SimpleNamespace(skill_context=types.SimpleNamespace(now=0.0, controller=standing))
    root = sup.build_root(ctx)

    def tick():
        ctx.skill_context.now += 0.1
        for _ in root.tick():
            pass
        return root.status

    return sup, tick


def test_task_commands_answer_the_proposed_next_task_and_the_mission_ends():
    from keizoku.executive.common import Status

    sup, tick = _stand_in_supervisor()
    assert tick() is Status.RUNNING and sup.proposal.text == "next task: open door"
    assert sup.awaiting_operator()  # a lockstep run holds the simulator here
    sup.submit(1, "go to nowhere")  # the task factory's ValueError: refused, the executive goes on
    sup.submit(2, "carry box to the kitchen")  # a task this mission does not have
    assert not sup.awaiting_operator()  # a command waits in the inbox
    assert tick() is Status.RUNNING
    assert sup.book.records[1].state.value == "rejected" and "no target 'nowhere'" in sup.book.records[1].reason
    assert sup.book.records[2].state.value == "rejected" and "has no 'carry' task" in sup.book.records[2].reason
    sup.submit(3, "open door")
    assert tick() is Status.RUNNING
    assert sup.book.records[3].state.value == "finished" and sup.done == ["open door"]
    assert sup.proposal.text == "next task: turn valve"  # the answered proposal is gone, the next one waits
    sup.submit(4, "turn valve")
    assert sup.submitted_tick[4] == sup.ticks
    assert tick() is Status.SUCCESS and sup.book.records[4].state.value == "finished"
    assert not sup.awaiting_operator()  # done: nothing to wait for


def test_full_autonomy_runs_the_tasks_without_waiting():
    from keizoku.executive.common import Status

    sup, tick = _stand_in_supervisor("full")
    statuses = [tick() for _ in range(3)]
    assert Status.SUCCESS in statuses and sup.done == ["open door", "turn valve"]
    assert all(r.id >= 0x80000000 and r.state.value == "finished" for r in sup.book.records.values())


def test_lockstep_answers_take_effect_in_the_tick_the_robot_asked_in():
    """With a lockstep wait (the world held while the robot waits on the operator) the operator's
    task commands start their tasks in the tick the robot proposed them, as the autonomous
    mission's Sequence starts its next child: the whole stand-in mission runs in one tick."""
    from keizoku.executive.common import Status

    sup, tick = _stand_in_supervisor()
    answers = iter([(1, "fly"), (2, "open door"), (3, "turn valve")])
    asked = []

    def operator():  # what RobotLink.wait_for_operator does with the commands that arrive
        asked.append(sup.proposal.text if sup.proposal is not None else None)
        cid, text = next(answers)
        sup.submit(cid, text)
        return True

    sup.wait_for_operator = operator
    assert tick() is Status.SUCCESS and sup.ticks == 1
    assert asked == ["next task: open door", "next task: open door", "next task: turn valve"]
    assert sup.book.records[1].state.value == "rejected"  # a bad answer: the robot asks again
    assert [sup.book.records[c].state.value for c in (2, 3)] == ["finished", "finished"]
