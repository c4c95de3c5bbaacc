"""The operator's end of the link: send signed commands, follow their states and the robot's.

:class:`OperatorClient` is what the console (``keizoku operator``) and operator scripts use: it
signs each command (:mod:`keizoku.executive.link.envelope`), keeps to the narrowband budget on
its side too, sends a heartbeat every second, and unpacks the robot's telemetry frames into
the latest state preview, command states (with their reasons), joints and the pending proposal,
each with its age.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

from keizoku.executive.link import telemetry as tm
from keizoku.executive.link.channel import Narrowband
from keizoku.executive.link.envelope import EnvelopeSigner
from keizoku.executive.link.robot import HEARTBEAT
from keizoku.executive.link.transport import keys, open_session, subscribe
from keizoku.executive.teleop.commands import CommandError, parse

HEARTBEAT_PERIOD_S = 1.0


@dataclass
class Seen:
    """A command as the operator sees it."""

    id: int
    text: str
    state: str = "sent"
    reason: str = ""
    sent_at: float = 0.0
    changed_at: float = 0.0
    history: list[tuple[str, float]] = field(default_factory=list)


class OperatorClient:
    """Connect to a robot's link endpoint.

    Args:
        key: the deployment key.
        connect: the robot's endpoint.
        robot: the robot's name.
        operator: this operator's name (the replay guard is per operator).
        check: parse commands locally first, so a typo costs no narrowband bits.
    """

    def __init__(self, key: bytes, connect: str, robot: str = "robot", operator: str = "operator",
                 check: bool = True, heartbeat: bool = True):
        self.signer = EnvelopeSigner(key, operator)
        self.uplink = Narrowband()
        self.check = check
        self.keys = keys(robot)
        self.session = open_session(connect=connect)
        self.pub = self.session.declare_publisher(self.keys["cmd"])
        self._lock = threading.Lock()
        self.commands: dict[int, Seen] = {}
        self.state: tm.StatePreview | None = None
        self.joints: tm.JointsSample | None = None
        self.proposal: tm.Proposal | None = None
        self.received_at: dict[str, float] = {}
        self.frames = 0
        self.bad_frames = 0
        self.refusals: list[tuple[float, int, str]] = []  # (time, seq, reason) of refused envelopes
        self._sub = subscribe(self.session, self.keys["nb"], self._on_frame)
        self._closed = threading.Event()
        self._hb = threading.Thread(target=self._heartbeat, daemon=True) if heartbeat else None
        if self._hb is not None:
            self._hb.start()

    # --- sending --------------------------------------------------------------------------------------
    def send_raw(self, envelope: bytes) -> bool:
        """Put bytes on the command key as they are (tests: replayed and forged envelopes)."""
        if not self.uplink.try_send(len(envelope), time.time()):
            return False
        self.pub.put(envelope)
        return True

    def send(self, text: str) -> int:
        """Sign and send a command; its id (the sequence number). Local parse errors raise CommandError."""
        if self.check and text != HEARTBEAT:
            parse(text)
        seq, env = self.signer.sign(text)
        now = time.time()
        with self._lock:
            self.commands[seq] = Seen(seq, text, sent_at=now, changed_at=now, history=[("sent", now)])
        if not self.send_raw(env):
            with self._lock:
                self.commands[seq].state = "unsent"
                self.commands[seq].reason = "over the narrowband budget: try again in a moment"
        self.last_envelope = env
        return seq

    def _heartbeat(self) -> None:
        while not self._closed.wait(HEARTBEAT_PERIOD_S):
            try:
                _, env = self.signer.sign(HEARTBEAT)
                self.send_raw(env)
            except Exception:  # the session closing under us
                return

    # --- receiving ------------------------------------------------------------------------------------
    def _on_frame(self, frame: bytes) -> None:
        now = time.time()
        try:
            items = tm.unpack_frame(frame)
        except ValueError:
            self.bad_frames += 1
            return
        with self._lock:
            self.frames += 1
            for it in items:
                if isinstance(it, tm.StatePreview):
                    self.state = it
                    self.received_at["state"] = now
                elif isinstance(it, tm.CommandStatus):
                    seen = self.commands.get(it.id)
                    if seen is None:  # a robot-started task, or a refusal of an envelope we did not log
                        seen = self.commands[it.id] = Seen(it.id, "(robot)" if it.id >= 0x80000000 else "?")
                    seen.state, seen.reason, seen.changed_at = it.state, it.reason, now
                    seen.history.append((it.state, now))
                    self.received_at["status"] = now
                elif isinstance(it, tm.Refusal):
                    self.refusals.append((now, it.seq, it.reason))
                    seen = self.commands.get(it.seq)
                    if seen is not None and seen.state in ("sent", "unsent"):  # our own command was refused
                        seen.state, seen.reason, seen.changed_at = "rejected", it.reason, now
                        seen.history.append(("rejected", now))
                elif isinstance(it, tm.JointsSample):
                    self.joints = it
                    self.received_at["joints"] = now
                elif isinstance(it, tm.Proposal):
                    self.proposal = it
                    self.received_at["proposal"] = now
            if self.state is not None and "waiting" not in self.state.flags:
                self.proposal = None

    def ages(self) -> dict[str, float]:
        now = time.time()
        return {k: now - t for k, t in self.received_at.items()}

    def wait(self, cid: int, states: tuple[str, ...] = ("finished", "failed", "rejected"),
             timeout: float = 60.0) -> Seen:
        """Block until command ``cid`` reaches one of ``states`` (TimeoutError after ``timeout`` s)."""
        t_end = time.time() + timeout
        while time.time() < t_end:
            with self._lock:
                seen = self.commands.get(cid)
                if seen is not None and seen.state in states:
                    return seen
            time.sleep(0.02)
        raise TimeoutError(f"command {cid} not {'/'.join(states)} within {timeout:.0f} s "
                           f"(last: {self.commands.get(cid).state if cid in self.commands else 'none'})")

    def wait_for(self, predicate, timeout: float = 60.0) -> Any:
        t_end = time.time() + timeout
        while time.time() < t_end:
            with self._lock:
                got = predicate(self)
            if got:
                return got
            time.sleep(0.02)
        raise TimeoutError(f"not within {timeout:.0f} s")

    def close(self) -> None:
        self._closed.set()
        try:
            self._sub.undeclare()
            self.pub.undeclare()
        finally:
            self.session.close()


__all__ = ["CommandError", "OperatorClient", "Seen"]
