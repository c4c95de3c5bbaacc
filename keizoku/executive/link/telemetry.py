"""Compact telemetry for the narrowband link: fixed binary layouts, a few bytes per datum.

At the thesis's rates (state previews 10 Hz, command status 5 Hz, joints/temperatures/torques
1 Hz) a 33-joint robot needs about 5 kbit/s of payload with these layouts, inside the 9600 bit/s
budget with the per-frame framing of :mod:`keizoku.executive.link.channel` (one frame per 0.1 s).

A frame is ``MAGIC, n`` then ``n`` items ``kind (u8), length (u8), payload``. Layouts (little
endian; quantisation chosen for what an operator reads off a console):

* ``STATE`` 20 bytes: sim time f32 [s]; x, y, z int16 [cm]; yaw int16 [1e-4 rad]; controller
  state u8; support u8; autonomy u8; flags u8 (walking, fallen, paused, stopped, at rest,
  waiting for an answer); running command id u32 (low 32 bits).
* ``STATUS`` 6 + n bytes: command id u32; state u8; reason length u8; reason (utf-8, <= 48 bytes).
* ``JOINTS`` 4 + 5 n bytes: sim time f32; per joint q int16 [1e-3 rad], tau int16 [0.1 N m],
  temperature u8 [C].
* ``PROPOSAL`` 4 + 1 + text + 5 n bytes: proposal id u32; text length u8; text; per footstep x, y
  int16 [cm], yaw int8 [2 deg].
* ``REFUSAL`` 5 + n bytes: the refused envelope's sequence number u32; reason length u8; reason.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, field

import numpy as np

from keizoku.executive.teleop.lifecycle import STATE_CODES, CommandState

MAGIC = 0x4B  # "K"
REASON_BYTES = 48


class Item(enum.IntEnum):
    STATE = 1
    STATUS = 2
    JOINTS = 3
    PROPOSAL = 4
    REFUSAL = 5


CONTROLLER_STATES = ("starting", "standing", "walking", "stopping", "fallen", "posture", "unknown")
SUPPORTS = ("both", "left", "right")
AUTONOMY = ("low", "high", "full")
FLAGS = ("walking", "fallen", "paused", "stopped", "at_rest", "waiting")

_STATE = struct.Struct("<f3hhBBBBI")
_STATUS = struct.Struct("<IBB")
_PROPOSAL = struct.Struct("<IB")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _i16(v: float, scale: float) -> int:
    if not math.isfinite(v):
        return -32768
    return int(max(-32767, min(32767, round(v * scale))))


@dataclass
class StatePreview:
    t: float
    x: float
    y: float
    z: float
    yaw: float
    controller: str = "unknown"
    support: str = "both"
    autonomy: str = "full"
    flags: frozenset[str] = frozenset()
    command_id: int = 0

    def pack(self) -> bytes:
        fl = sum(1 << i for i, f in enumerate(FLAGS) if f in self.flags)
        cs = CONTROLLER_STATES.index(self.controller) if self.controller in CONTROLLER_STATES else len(
            CONTROLLER_STATES) - 1
        return _STATE.pack(self.t, _i16(self.x, 100), _i16(self.y, 100), _i16(self.z, 100), _i16(self.yaw, 1e4), cs,
                           SUPPORTS.index(self.support) if self.support in SUPPORTS else 0,
                           AUTONOMY.index(self.autonomy) if self.autonomy in AUTONOMY else 2, fl,
                           self.command_id & 0xFFFFFFFF)

    @classmethod
    def unpack(cls, b: bytes) -> "StatePreview":
        t, x, y, z, yaw, cs, sup, aut, fl, cid = _STATE.unpack(b)
        return cls(t, x / 100, y / 100, z / 100, yaw / 1e4, CONTROLLER_STATES[min(cs, len(CONTROLLER_STATES) - 1)],
                   SUPPORTS[min(sup, 2)], AUTONOMY[min(aut, 2)],
                   frozenset(f for i, f in enumerate(FLAGS) if fl >> i & 1), cid)


@dataclass
class CommandStatus:
    id: int
    state: str
    reason: str = ""

    def pack(self) -> bytes:
        r = self.reason.encode("utf-8")[:REASON_BYTES].decode("utf-8", "ignore").encode("utf-8")
        return _STATUS.pack(self.id & 0xFFFFFFFF, STATE_CODES[CommandState(self.state)], len(r)) + r

    @classmethod
    def unpack(cls, b: bytes) -> "CommandStatus":
        cid, code, n = _STATUS.unpack(b[:_STATUS.size])
        return cls(cid, list(CommandState)[code].value, b[_STATUS.size:_STATUS.size + n].decode("utf-8", "replace"))


@dataclass
class JointsSample:
    t: float
    q: np.ndarray
    tau: np.ndarray
    temperature: np.ndarray

    def pack(self) -> bytes:
        q = np.clip(np.nan_to_num(self.q) * 1e3, -32767, 32767).astype("<i2")
        tau = np.clip(np.nan_to_num(self.tau) * 10, -32767, 32767).astype("<i2")
        temp = np.clip(np.nan_to_num(self.temperature), 0, 255).astype("u1")
        rec = np.zeros(len(q), dtype=[("q", "<i2"), ("tau", "<i2"), ("temp", "u1")])
        rec["q"], rec["tau"], rec["temp"] = q, tau, temp
        return struct.pack("<f", self.t) + rec.tobytes()

    @classmethod
    def unpack(cls, b: bytes) -> "JointsSample":
        rec = np.frombuffer(b[4:], dtype=[("q", "<i2"), ("tau", "<i2"), ("temp", "u1")])
        return cls(struct.unpack("<f", b[:4])[0], rec["q"] / 1e3, rec["tau"] / 10.0, rec["temp"].astype(float))


@dataclass
class Proposal:
    id: int
    text: str
    footsteps: list[tuple[float, float, float]] = field(default_factory=list)

    def pack(self) -> bytes:
        t = self.text.encode("utf-8")[:60]
        fs = b"".join(struct.pack("<hhb", _i16(x, 100), _i16(y, 100),
                                  max(-127, min(127, int(round(math.degrees(_wrap(yaw)) / 2)))))
                      for x, y, yaw in self.footsteps[:36])
        return _PROPOSAL.pack(self.id & 0xFFFFFFFF, len(t)) + t + fs

    @classmethod
    def unpack(cls, b: bytes) -> "Proposal":
        pid, n = _PROPOSAL.unpack(b[:_PROPOSAL.size])
        text = b[_PROPOSAL.size:_PROPOSAL.size + n].decode("utf-8", "replace")
        rest = b[_PROPOSAL.size + n:]
        steps = [struct.unpack("<hhb", rest[i:i + 5]) for i in range(0, len(rest) - 4, 5)]
        return cls(pid, text, [(x / 100, y / 100, math.radians(2 * a)) for x, y, a in steps])


@dataclass
class Refusal:
    """An envelope the robot refused (forged, replayed, stale, oversized, malformed), by its sequence
    number if it had a readable one (0 otherwise). Separate from command states: a replay of a
    finished command must not change that command's state on the console."""

    seq: int
    reason: str

    def pack(self) -> bytes:
        r = self.reason.encode("utf-8")[:REASON_BYTES]
        return struct.pack("<IB", self.seq & 0xFFFFFFFF, len(r)) + r

    @classmethod
    def unpack(cls, b: bytes) -> "Refusal":
        seq, n = struct.unpack("<IB", b[:5])
        return cls(seq, b[5:5 + n].decode("utf-8", "replace"))


_KINDS = {Item.REFUSAL: Refusal, Item.STATE: StatePreview, Item.STATUS: CommandStatus, Item.JOINTS: JointsSample, Item.PROPOSAL: Proposal}


def pack_frame(items: list[tuple[Item, bytes]]) -> bytes:
    out = bytearray([MAGIC, len(items)])
    for kind, payload in items:
        if len(payload) > 255:
            raise ValueError(f"telemetry item {kind.name} is {len(payload)} bytes (at most 255)")
        out += bytes([int(kind), len(payload)]) + payload
    return bytes(out)


def unpack_frame(frame: bytes) -> list[object]:
    """The items of a frame; a malformed frame raises ValueError (one line)."""
    if len(frame) < 2 or frame[0] != MAGIC:
        raise ValueError("not a keizoku telemetry frame")
    n, i, out = frame[1], 2, []
    for _ in range(n):
        if i + 2 > len(frame):
            raise ValueError("truncated telemetry frame")
        kind, ln = frame[i], frame[i + 1]
        payload = frame[i + 2:i + 2 + ln]
        if len(payload) != ln:
            raise ValueError("truncated telemetry item")
        i += 2 + ln
        try:
            out.append(_KINDS[Item(kind)].unpack(payload))
        except (ValueError, KeyError, struct.error) as exc:
            raise ValueError(f"bad telemetry item {kind}: {exc}") from None
    return out
