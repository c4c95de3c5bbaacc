"""Each operator command's lifecycle, as the operator sees it.

received -> started -> running -> finished | failed | rejected (with a reason). A command can be
rejected on arrival (bad text, a forged or replayed envelope, a resource conflict, waiting on an
answer that never came) or end failed with the reason its skill gave. ``CommandBook`` holds them
by id and refuses transitions that skip backwards, so the operator's view is never contradicted.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class CommandState(str, enum.Enum):
    RECEIVED = "received"
    STARTED = "started"
    RUNNING = "running"
    FINISHED = "finished"
    FAILED = "failed"
    REJECTED = "rejected"

    @property
    def final(self) -> bool:
        return self in (CommandState.FINISHED, CommandState.FAILED, CommandState.REJECTED)


_ORDER = {CommandState.RECEIVED: 0, CommandState.STARTED: 1, CommandState.RUNNING: 2,
          CommandState.FINISHED: 3, CommandState.FAILED: 3, CommandState.REJECTED: 3}
STATE_CODES = {s: i for i, s in enumerate(CommandState)}  # one byte on the narrowband link


@dataclass
class CommandRecord:
    """One command: its id (the operator's sequence number), text, state, reason and times [s]."""

    id: int
    text: str
    state: CommandState = CommandState.RECEIVED
    reason: str = ""
    received_at: float = 0.0
    changed_at: float = 0.0
    history: list[tuple[str, float]] = field(default_factory=list)


class CommandBook:
    """Command records by id, with checked transitions; ``changed`` lists ids to report."""

    def __init__(self, keep: int = 200):
        self.records: dict[int, CommandRecord] = {}
        self.keep = keep
        self.changed: list[int] = []

    def receive(self, cid: int, text: str, now: float) -> CommandRecord:
        rec = CommandRecord(cid, text, received_at=now, changed_at=now, history=[("received", now)])
        self.records[cid] = rec
        self.changed.append(cid)
        if len(self.records) > self.keep:  # forget the oldest finished ones the operator has been told of
            unreported = set(self.changed)
            for old in sorted(self.records)[: len(self.records) - self.keep]:
                if self.records[old].state.final and old not in unreported:
                    del self.records[old]
        return rec

    def set(self, cid: int, state: CommandState, now: float, reason: str = "") -> bool:
        """Move command ``cid`` to ``state``; False (and no change) if that would go backwards."""
        rec = self.records.get(cid)
        if rec is None or rec.state.final or _ORDER[state] < _ORDER[rec.state]:
            return False
        if state is rec.state and reason == rec.reason:
            return True
        rec.state, rec.reason, rec.changed_at = state, reason, now
        rec.history.append((state.value, now))
        self.changed.append(cid)
        return True

    def active(self) -> list[CommandRecord]:
        return [r for r in self.records.values() if not r.state.final]

    def take_changed(self) -> list[CommandRecord]:
        ids, self.changed = list(dict.fromkeys(self.changed)), []
        return [self.records[i] for i in ids if i in self.records]
