"""The thesis's DRC link, emulated at the robot side (``thesis/ch5.md`` §7, ``ch2.md``).

* :class:`Narrowband`: a two-way 9600 bit/s channel for state and commands. A frame goes out only
  if the bits sent in the last second, this frame included, stay within the budget; the
  counted size is the frame plus :data:`LINK_FRAMING_BYTES` per frame for the transport's own
  framing (Zenoh's message header and length prefix, rounded up), so the peak over any one-second
  window is what the real channel would carry. Frames that do not fit wait (the caller keeps
  the newest state preview and drops older ones: a preview is only worth its latest value).
* :class:`Broadband`: the robot->operator channel for clouds and images, available only in
  bursts: outdoors always, indoors about ``burst_s`` seconds every ``period_s`` (30 s).

Both run on the wall clock: the link is real even when the simulator is not.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

NARROWBAND_BIT_PER_S = 9600.0
LINK_FRAMING_BYTES = 24


@dataclass
class Narrowband:
    """A sliding-window bit budget.

    Attributes:
        bits_per_s: the channel's capacity.
        window_s: the window the budget applies to.
    """

    bits_per_s: float = NARROWBAND_BIT_PER_S
    window_s: float = 1.0
    sent: deque = field(default_factory=deque)  # (t, bits)
    total_bits: int = 0
    refused: int = 0
    history: list[tuple[float, int]] = field(default_factory=list)

    def _bits_in_window(self, now: float) -> int:
        while self.sent and self.sent[0][0] <= now - self.window_s:
            self.sent.popleft()
        return sum(b for _, b in self.sent)

    def frame_bits(self, payload_bytes: int) -> int:
        return 8 * (payload_bytes + LINK_FRAMING_BYTES)

    def can_send(self, payload_bytes: int, now: float) -> bool:
        return self._bits_in_window(now) + self.frame_bits(payload_bytes) <= self.bits_per_s * self.window_s

    def try_send(self, payload_bytes: int, now: float) -> bool:
        """Account for a frame if it fits the budget now; False (nothing sent) if it does not."""
        if not self.can_send(payload_bytes, now):
            self.refused += 1
            return False
        bits = self.frame_bits(payload_bytes)
        self.sent.append((now, bits))
        self.history.append((now, bits))
        self.total_bits += bits
        return True

    def peak_bits_per_s(self) -> float:
        """The most bits in any ``window_s`` window of what was sent, per second."""
        h = self.history
        best, j, acc = 0, 0, 0
        for i in range(len(h)):
            acc += h[i][1]
            while h[i][0] - h[j][0] >= self.window_s:
                acc -= h[j][1]
                j += 1
            best = max(best, acc)
        return best / self.window_s


@dataclass
class Broadband:
    """Bursty robot->operator channel: ``available(now)`` during bursts (always when outdoors)."""

    outdoor: bool = False
    period_s: float = 30.0
    burst_s: float = 2.0
    start: float = 0.0

    def available(self, now: float) -> bool:
        return self.outdoor or (now - self.start) % self.period_s < self.burst_s
