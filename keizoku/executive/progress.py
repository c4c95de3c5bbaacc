"""The live one-line progress display of ``keizoku run`` (only when stdout is a terminal)."""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


class ProgressLine:
    """Rewrites one line: current task(s), mission time, real-time factor.

    Args:
        stream: where to write (default stdout); nothing is written unless it is a TTY.
        interval: seconds of wall time between redraws.
    """

    def __init__(self, stream: TextIO | None = None, interval: float = 0.2):
        self.stream = stream if stream is not None else sys.stdout
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = interval
        self._last = 0.0
        self._width = 0
        self._wall0 = time.perf_counter()
        self._sim0: float | None = None

    def update(self, runner: Any) -> None:
        if not self.enabled:
            return
        wall = time.perf_counter()
        if self._sim0 is None:
            self._sim0, self._wall0 = runner.now, wall
        if wall - self._last < self.interval:
            return
        self._last = wall
        rtf = (runner.now - self._sim0) / max(wall - self._wall0, 1e-6)
        tasks = " + ".join(runner.current_tasks()) or "-"
        text = (f"{runner.mission.name}: {tasks} | t = {runner.mission_time:6.1f} s | stop {runner.stop_time_s:5.1f} s"
                f" | {rtf:4.2f}x real time")
        pad = max(0, self._width - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self._width = len(text)

    def close(self) -> None:
        if self.enabled and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
            self._width = 0
