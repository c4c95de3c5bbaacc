"""The robot's end of the operator link: the executive under a supervisor, served over Zenoh.

:class:`RobotLink` runs a :class:`~keizoku.executive.runner.Runner` whose tree is a
:class:`~keizoku.executive.teleop.supervisor.Supervisor`'s root, and between control ticks:

* takes command envelopes from the ``cmd`` key (a Zenoh callback thread): each is checked
  against the narrowband budget it arrived on, verified (key, sequence, age, size: anything
  refused is answered with its reason and never reaches the executive) and queued for the
  supervisor, which handles it at the next executive tick;
* hands a verified ``stop``, ``pause`` or ``abort`` to the controller before the next control
  tick (the gait ends its step), the supervisor's next executive tick doing the rest;
* sends one telemetry frame every 0.1 s of wall time within the 9600 bit/s budget: the state
  preview at 10 Hz, changed command states at 5 Hz (and at once for stop), joints, torques and
  temperatures at 1 Hz, the pending proposal at 1 Hz; a frame that does not fit waits and the
  state preview is replaced by a newer one;
* treats ``LINK_TIMEOUT_S`` without a valid envelope (commands or the operator's 1 Hz
  heartbeat) as a lost link: the supervisor pauses (the robot finishes its step and stands) and
  waits for ``resume``.

``lockstep`` (stepped simulation only) makes a teleoperated run reproducible: when the robot
waits on the operator (a proposal waits, nothing runs) the supervisor's tick calls
:meth:`RobotLink.wait_for_operator`, which holds the simulator (telemetry and the link's
watchdog go on) until a command arrives and hands it over, so it takes effect in the tick the
robot asked in, however long the operator took; commands are handed over only from the tree's
first tick on. Commands that arrive while something runs (``stop``) are handed over at the next
control tick, as without lockstep.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from keizoku.executive.link import telemetry as tm
from keizoku.executive.link.channel import Broadband, Narrowband
from keizoku.executive.link.envelope import EnvelopeRejected, EnvelopeVerifier
from keizoku.executive.link.transport import keys, open_session, subscribe
from keizoku.executive.teleop.commands import CommandError, parse
from keizoku.executive.teleop.supervisor import Supervisor

log = logging.getLogger("keizoku.link")

FRAME_PERIOD_S = 0.1
STATUS_PERIOD_S = 0.2
JOINTS_PERIOD_S = 1.0
PROPOSAL_PERIOD_S = 1.0
LINK_TIMEOUT_S = 3.0
HEARTBEAT = ""  # an empty signed command: the operator is there
# Per frame, so a flood (of refusals: forged envelopes; of command states) never makes a frame
# too big to pack (at most 255 items) or to send, and waits its turn instead; refusals beyond
# MAX_QUEUED_REFUSALS are counted, not queued (the newest are kept).
MAX_STATUS_ITEMS = 12
MAX_REFUSAL_ITEMS = 4
MAX_QUEUED_REFUSALS = 64


def _preempts(text: str) -> bool:
    try:
        return parse(text).preempts
    except CommandError:
        return False


class RobotLink:
    """Serve ``supervisor`` over a Zenoh endpoint while stepping ``runner``.

    Args:
        runner: a Runner built from ``supervisor.build_mission()``.
        supervisor: the supervisor.
        key: the deployment key.
        listen: the endpoint to listen on.
        robot: the robot's name in the key expressions.
        broadband: the burst model of the broadband channel.
        lockstep: hold the (stepped) simulator while the robot waits on the operator (module doc).
    """

    def __init__(self, runner: Any, supervisor: Supervisor, key: bytes, listen: str, robot: str = "robot",
                 broadband: Broadband | None = None, lockstep: bool = False):
        if lockstep and getattr(runner, "realtime", False):
            raise ValueError("lockstep needs a stepped simulation (the wall clock cannot be held)")
        self.runner, self.supervisor = runner, supervisor
        self.lockstep = bool(lockstep)
        self._held: deque[tuple[int, str]] = deque()  # lockstep: verified commands not yet handed over
        self._wake = threading.Event()
        self.held_s = 0.0  # lockstep: wall time the simulator was held waiting on the operator
        if self.lockstep:
            supervisor.wait_for_operator = self.wait_for_operator
        self._urgent: list[int] = []  # ids of verified stop/pause/abort commands to halt on now
        self.verifier = EnvelopeVerifier(key)
        self.uplink = Narrowband()  # operator -> robot
        self.downlink = Narrowband()  # robot -> operator
        self.broadband = broadband or Broadband(start=time.time())
        self.keys = keys(robot)
        self.session = open_session(listen=listen)
        self.pub = self.session.declare_publisher(self.keys["nb"])
        self._sub = subscribe(self.session, self.keys["cmd"], self._on_envelope)
        self._lock = threading.Lock()
        self._replies: deque[tuple[int, str]] = deque(maxlen=MAX_QUEUED_REFUSALS)  # refusals to report
        self.refusals_unreported = 0  # dropped from a full queue
        self.last_valid = time.time()
        self.heard_from_operator = False
        self._t_frame = self._t_status = self._t_joints = self._t_proposal = 0.0
        self.refused: list[str] = []
        self.frames_sent = 0

    # --- uplink ---------------------------------------------------------------------------------------
    def _on_envelope(self, data: bytes) -> None:
        now = time.time()
        if not self.uplink.try_send(len(data), now):
            self.refused.append("over the narrowband budget")
            return  # the channel itself would not have carried it
        try:
            v = self.verifier.verify(data, now)
        except EnvelopeRejected as exc:
            self.refused.append(exc.reason)
            log.warning("refused a command envelope: %s", exc.reason)
            with self._lock:
                self.refusals_unreported += len(self._replies) == self._replies.maxlen
                self._replies.append((exc.seq if exc.seq is not None else 0, exc.reason))
            return
        self.last_valid = now
        self.heard_from_operator = True
        if self.supervisor.link_lost:
            self.supervisor.set_link_lost(False)
        if v.text == HEARTBEAT:
            return
        if _preempts(v.text):  # stop/pause/abort reach the controller before the next control tick
            with self._lock:
                self._urgent.append(v.seq)
        if self.lockstep:
            with self._lock:
                self._held.append((v.seq, v.text))
            self._wake.set()
            return
        self.supervisor.submit(v.seq, v.text)

    # --- downlink -------------------------------------------------------------------------------------
    def _state(self) -> tm.StatePreview:
        from keizoku.executive.summary import estimated_pose

        r, sup = self.runner, self.supervisor
        pose = estimated_pose(r.world, r.controller) or (float("nan"),) * 3
        ctrl = sup.context.skill_context.controller if sup.context else None
        flags = set()
        if ctrl is not None:
            if ctrl.walking:
                flags.add("walking")
            if ctrl.fallen:
                flags.add("fallen")
            if ctrl.at_rest():
                flags.add("at_rest")
        if sup.paused:
            flags.add("paused")
        if sup.stopping:
            flags.add("stopped")
        if sup.proposal is not None:
            flags.add("waiting")
        status = r.status
        z = float(status.target_base_pose[2, 3]) if status is not None and hasattr(status, "target_base_pose") else 0.0
        return tm.StatePreview(t=r.now, x=pose[0], y=pose[1], z=z, yaw=pose[2],
                               controller=ctrl.state if ctrl is not None else "unknown",
                               support=ctrl.support if ctrl is not None else "both",
                               autonomy=sup.autonomy.name.lower(), flags=frozenset(flags),
                               command_id=sup.running_command())

    def _joints(self) -> tm.JointsSample | None:
        w = self.runner.world
        js = w.value("joint_state")
        if js is None:
            return None
        temp = w.value("joint_temperature")
        T = np.asarray(getattr(temp, "temperature", np.zeros_like(js.q)), dtype=float)
        return tm.JointsSample(self.runner.now, np.asarray(js.q), np.asarray(js.tau), T)

    def publish(self, now: float | None = None, force: bool = False) -> None:
        now = time.time() if now is None else now
        if now - self._t_frame < FRAME_PERIOD_S and not force:
            return
        self._t_frame = now
        items: list[tuple[tm.Item, bytes]] = []
        with self._lock:
            replies = [self._replies.popleft() for _ in range(min(MAX_REFUSAL_ITEMS, len(self._replies)))]
        book = self.supervisor.book
        changed = book.changed
        urgent = any(book.records.get(c) and book.records[c].text == "stop" for c in changed)
        if replies or urgent or force or now - self._t_status >= STATUS_PERIOD_S:
            self._t_status = now
            recs = book.take_changed()
            if len(recs) > MAX_STATUS_ITEMS:  # the rest go with the next frames
                book.changed[:0] = [r.id for r in recs[MAX_STATUS_ITEMS:]]
                recs = recs[:MAX_STATUS_ITEMS]
            for rec in recs:
                items.append((tm.Item.STATUS, tm.CommandStatus(rec.id, rec.state.value, rec.reason).pack()))
            for cid, reason in replies:
                items.append((tm.Item.REFUSAL, tm.Refusal(cid, reason).pack()))
        items.insert(0, (tm.Item.STATE, self._state().pack()))
        if now - self._t_joints >= JOINTS_PERIOD_S and (j := self._joints()) is not None:
            self._t_joints = now
            items.append((tm.Item.JOINTS, j.pack()))
        p = self.supervisor.proposal
        if p is not None and now - self._t_proposal >= PROPOSAL_PERIOD_S:
            self._t_proposal = now
            items.append((tm.Item.PROPOSAL, tm.Proposal(p.id, p.text, p.footsteps[:36]).pack()))
        frame = tm.pack_frame(items)
        while not self.downlink.try_send(len(frame), now):
            # over budget: keep the command states, drop the rest of this frame
            items = [it for it in items if it[0] in (tm.Item.STATUS, tm.Item.REFUSAL)]
            if not items:
                return
            frame = tm.pack_frame(items)
            if not self.downlink.can_send(len(frame), now):
                with self._lock:  # report them with the next frame
                    back = []
                    for kind, payload in items:
                        if kind is tm.Item.STATUS:
                            self.supervisor.book.changed.append(tm.CommandStatus.unpack(payload).id)
                        else:
                            r = tm.Refusal.unpack(payload)
                            back.append((r.seq, r.reason))
                    self._replies.extendleft(reversed(back))
                return
        self.pub.put(frame)
        self.frames_sent += 1

    # --- the loop -------------------------------------------------------------------------------------
    def _check_link(self, now: float) -> None:
        if self.heard_from_operator and now - self.last_valid > LINK_TIMEOUT_S and not self.supervisor.link_lost:
            self.supervisor.set_link_lost(True)

    def _hand_over(self) -> bool:
        """Lockstep: give held commands to the supervisor once its tree has ticked; whether any."""
        if self.supervisor.ticks < 1:
            return False
        with self._lock:
            held, self._held = list(self._held), deque()
        for cid, text in held:
            self.supervisor.submit(cid, text)
        return bool(held)

    def wait_for_operator(self) -> bool:
        """Lockstep, inside the supervisor's tick: hold the simulator until there is a command
        to handle (an operator's, or the robot's own pause when the link is lost); True then.
        An interrupt (Ctrl-C) here aborts the run."""
        t0 = time.time()
        try:
            while not self._held and not self.supervisor.has_inbox():
                self._wake.wait(FRAME_PERIOD_S)
                self._wake.clear()
                now = time.time()
                self._check_link(now)
                self.publish(now)
        except KeyboardInterrupt:
            self.supervisor.submit_internal("abort")
        finally:
            self.held_s += time.time() - t0
        self._hand_over()
        return True

    def step(self) -> None:
        if self._urgent:
            with self._lock:
                urgent, self._urgent = self._urgent, []
            for cid in urgent:
                self.supervisor.halt_now(cid)
        if self.lockstep:
            self._hand_over()
        self.runner.step()
        now = time.time()
        self._check_link(now)
        self.publish(now)

    def run(self, until: float | None = None) -> Any:
        while not self.runner.done and (until is None or self.runner.now < until):
            self.step()
        self.publish(force=True)
        time.sleep(0.3)  # let the last frame (the final command states) leave before the session closes
        return self.runner.summary()

    def close(self) -> None:
        try:
            self._sub.undeclare()
            self.pub.undeclare()
        finally:
            self.session.close()
