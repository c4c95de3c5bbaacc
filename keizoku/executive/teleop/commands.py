"""The operator's command vocabulary: qualitative commands a person can type (thesis ch. 5 §2, §7).

Three levels, after the autonomy levels of ``thesis/ch2.md`` §5.4:

* task level (autonomy level 3): ``open door``, ``turn valve``, ``carry box to <place>``,
  ``go to <target>``, ``next``, ``pause``, ``resume``, ``abort``;
* motion level (level 2): ``forward [a bit | <d> m]``, ``back ...``, ``left/right ...`` (a
  sidestep), ``turn left/right [a bit | <deg>]``, ``stop``, ``faster``, ``slower``,
  ``look at <target>``;
* plan answers: ``accept`` / ``reject`` the robot's proposal; and ``autonomy low|high|full``.

``parse(text)`` returns a :class:`Command` or raises :class:`CommandError` whose message is one
line naming the problem (and, for an unknown word, what was expected). Quantities are SI in the
command (``m``, ``deg`` converted to rad); "a bit" is :data:`A_BIT_M` / :data:`A_BIT_DEG`.
"""

from __future__ import annotations

import enum
import math
import re
from dataclasses import dataclass, field
from typing import Any

A_BIT_M = 0.3  # "forward a bit" [m]
A_BIT_DEG = 15.0  # "turn left a bit" [deg]
DEFAULT_M = 1.0  # "forward" alone [m]
DEFAULT_DEG = 90.0  # "turn left" alone [deg]
MAX_MOTION_M = 5.0  # one motion command moves at most this far: longer moves are task-level `go to`
MAX_TURN_DEG = 360.0
MAX_TEXT = 120  # characters


class Level(enum.IntEnum):
    """Which autonomy level a command belongs to (thesis ch. 2 §5.4)."""

    PLAN = 0  # accept/reject/autonomy: answers, not actions
    MOTION = 2
    TASK = 3


class Kind(str, enum.Enum):
    # task level
    OPEN_DOOR = "open door"
    TURN_VALVE = "turn valve"
    CARRY = "carry"
    GO_TO = "go to"
    NEXT = "next"
    PAUSE = "pause"
    RESUME = "resume"
    ABORT = "abort"
    # motion level
    MOVE = "move"  # forward/back/left/right
    TURN = "turn"
    STOP = "stop"
    FASTER = "faster"
    SLOWER = "slower"
    LOOK_AT = "look at"
    # plan level
    ACCEPT = "accept"
    REJECT = "reject"
    AUTONOMY = "autonomy"


LEVEL_OF: dict[Kind, Level] = {
    **{k: Level.TASK for k in (Kind.OPEN_DOOR, Kind.TURN_VALVE, Kind.CARRY, Kind.GO_TO, Kind.NEXT, Kind.PAUSE,
                              Kind.RESUME, Kind.ABORT)},
    **{k: Level.MOTION for k in (Kind.MOVE, Kind.TURN, Kind.STOP, Kind.FASTER, Kind.SLOWER, Kind.LOOK_AT)},
    **{k: Level.PLAN for k in (Kind.ACCEPT, Kind.REJECT, Kind.AUTONOMY)},
}

# Task commands that select a subtree of the loaded mission (keys of its ``build_tasks``).
TASK_SUBTREES: dict[Kind, str] = {Kind.OPEN_DOOR: "open door", Kind.TURN_VALVE: "turn valve", Kind.CARRY: "carry",
                                  Kind.GO_TO: "go to"}

AUTONOMY_LEVELS = ("low", "high", "full")
WORDS = ("open door", "turn valve", "carry box to", "go to", "next", "pause", "resume", "abort", "forward",
         "back", "left", "right", "turn left", "turn right", "stop", "faster", "slower", "look at", "accept",
         "reject", "autonomy low", "autonomy high", "autonomy full")


class CommandError(ValueError):
    """A command that cannot be parsed; ``str()`` is one line."""


@dataclass(frozen=True)
class Command:
    """A parsed command.

    Attributes:
        kind: what it asks for.
        text: the normalised text.
        args: ``dx``/``dy`` [m] and ``dyaw`` [rad] for motions, ``target``/``place`` names,
            ``level`` for ``autonomy``.
    """

    kind: Kind
    text: str
    args: dict[str, Any] = field(default_factory=dict)

    @property
    def level(self) -> Level:
        return LEVEL_OF[self.kind]

    @property
    def preempts(self) -> bool:
        """Commands that act at once, whatever runs: ``stop``, ``pause``, ``abort``."""
        return self.kind in (Kind.STOP, Kind.PAUSE, Kind.ABORT)


_NAME = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
_DIST = re.compile(r"^(?P<v>\d+(?:\.\d+)?)\s*(?P<u>m|cm)?$")
_ANGLE = re.compile(r"^(?P<v>\d+(?:\.\d+)?)\s*(?P<u>deg|°)?$")


def _name(text: str, what: str) -> str:
    name = text.strip().replace(" ", "_")
    if not _NAME.match(name):
        raise CommandError(f"{what} {text.strip()!r} is not a name (letters, digits, _; up to 32)")
    return name


def _distance(rest: str, word: str) -> float:
    rest = rest.strip()
    if not rest:
        return DEFAULT_M
    if rest == "a bit":
        return A_BIT_M
    m = _DIST.match(rest)
    if not m:
        raise CommandError(f"{word}: expected 'a bit' or a distance like '0.5 m', got {rest!r}")
    v = float(m["v"]) * (0.01 if m["u"] == "cm" else 1.0)
    if not 0.0 < v <= MAX_MOTION_M:
        raise CommandError(f"{word}: distance must be in (0, {MAX_MOTION_M:g}] m, got {v:g} m")
    return v


def _angle(rest: str, word: str) -> float:
    rest = rest.strip()
    if not rest:
        return math.radians(DEFAULT_DEG)
    if rest == "a bit":
        return math.radians(A_BIT_DEG)
    m = _ANGLE.match(rest)
    if not m:
        raise CommandError(f"{word}: expected 'a bit' or an angle like '30 deg', got {rest!r}")
    v = float(m["v"])
    if not 0.0 < v <= MAX_TURN_DEG:
        raise CommandError(f"{word}: angle must be in (0, {MAX_TURN_DEG:g}] deg, got {v:g} deg")
    return math.radians(v)


def parse(text: str) -> Command:
    """Parse one typed command (case and surrounding spaces do not matter)."""
    if not isinstance(text, str):
        raise CommandError(f"a command is text, not {type(text).__name__}")
    if len(text) > MAX_TEXT:
        raise CommandError(f"command too long ({len(text)} characters, at most {MAX_TEXT})")
    if any(ord(c) < 32 for c in text):
        raise CommandError("command contains control characters")
    t = " ".join(text.lower().split())
    if not t:
        raise CommandError("empty command")

    simple = {"open door": Kind.OPEN_DOOR, "turn valve": Kind.TURN_VALVE, "next": Kind.NEXT, "pause": Kind.PAUSE,
              "resume": Kind.RESUME, "abort": Kind.ABORT, "stop": Kind.STOP, "faster": Kind.FASTER,
              "slower": Kind.SLOWER, "accept": Kind.ACCEPT, "reject": Kind.REJECT}
    if t in simple:
        return Command(simple[t], t)
    if t.startswith("autonomy"):
        level = t[len("autonomy"):].strip()
        if level not in AUTONOMY_LEVELS:
            raise CommandError(f"autonomy: expected one of {', '.join(AUTONOMY_LEVELS)}, got {level or 'nothing'!r}")
        return Command(Kind.AUTONOMY, t, {"level": level})
    if t.startswith("carry "):
        m = re.match(r"^carry (?:the )?(?P<obj>[a-z0-9_]+) to (?:the )?(?P<place>.+)$", t)
        if not m:
            raise CommandError("carry: expected 'carry box to <place>'")
        return Command(Kind.CARRY, t, {"object": _name(m["obj"], "object"), "place": _name(m["place"], "place")})
    if t.startswith("go to"):
        target = t[len("go to"):].strip()
        if target.startswith("the "):
            target = target[4:]
        if not target:
            raise CommandError("go to: expected a target, e.g. 'go to valve'")
        return Command(Kind.GO_TO, t, {"target": _name(target, "target")})
    if t.startswith("look at"):
        target = t[len("look at"):].strip()
        if target.startswith("the "):
            target = target[4:]
        if not target:
            raise CommandError("look at: expected a target, e.g. 'look at valve'")
        return Command(Kind.LOOK_AT, t, {"target": _name(target, "target")})
    if t.startswith("turn "):
        rest = t[len("turn "):]
        for side, sign in (("left", 1.0), ("right", -1.0)):
            if rest == side or rest.startswith(side + " "):
                return Command(Kind.TURN, t, {"dx": 0.0, "dy": 0.0,
                                              "dyaw": sign * _angle(rest[len(side):], f"turn {side}")})
        raise CommandError(f"turn: expected 'turn left' or 'turn right', got {t!r}")
    for word, (ux, uy) in (("forward", (1, 0)), ("back", (-1, 0)), ("left", (0, 1)), ("right", (0, -1))):
        if t == word or t.startswith(word + " "):
            d = _distance(t[len(word):], word)
            return Command(Kind.MOVE, t, {"dx": ux * d, "dy": uy * d, "dyaw": 0.0})
    first = t.split()[0]
    close = [w for w in WORDS if w.split()[0] == first or w.startswith(first[:3])]
    hint = f"; did you mean {' / '.join(close[:3])}?" if close else "; try: " + ", ".join(WORDS[:8]) + ", ..."
    raise CommandError(f"unknown command {t!r}{hint}")
