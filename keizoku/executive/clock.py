"""The one clock: sim time, components at their rates, and pacing to the wall clock.

Every component runs on *sim time*, the backend's clock (``RobotIO.time``): physics at 1 kHz
inside the backend, control at 500 Hz (one ``RobotIO.tick()``), each estimator at its own
``period``, the behaviour tree at 10 Hz. :class:`MultiRateClock` counts control ticks and says
which :class:`Rate` is due after each one; the runner calls the due components in a fixed order.
That is *stepped* mode: one thread, one order, bit-for-bit the same run for the same seed.

In *real-time* mode the same loop is paced to the wall clock by :class:`Pacer`, and slow
components (the tree tick, estimators marked ``worker = True``) are handed to a :class:`Worker`
thread: the control loop never waits for them, and their results arrive late, as on a robot.
A component still busy when it comes due again is skipped (counted as an overrun), not queued.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from keizoku.robot_io import RobotIO

log = logging.getLogger(__name__)

EPS = 1e-9


class SimClock:
    """Sim time, read from the backend (what ``SkillContext.clock`` is)."""

    def __init__(self, io: RobotIO):
        self._io = io

    @property
    def now(self) -> float:
        return self._io.time


@dataclass
class Rate:
    """A component due every ``period`` seconds of sim time from ``start`` (0: every control tick).

    Due times are ``start + i * period`` (no accumulated rounding); a late check catches up by
    skipping the missed instants, it never fires twice for one instant.
    """

    name: str
    period: float
    start: float = 0.0
    count: int = 0
    fired: int = 0

    @property
    def next_time(self) -> float:
        return self.start + self.count * self.period

    def due(self, now: float) -> bool:
        if self.period <= 0.0:
            self.fired += 1
            return True
        if now + EPS < self.next_time:
            return False
        while self.start + self.count * self.period <= now + EPS:
            self.count += 1
        self.fired += 1
        return True

    def restart(self, start: float) -> None:
        self.start, self.count = start, 0


class MultiRateClock:
    """Control ticks on the backend, and the rates of everything above it.

    Args:
        io: the backend; ``tick()`` advances it one control period (physics inside).
    """

    def __init__(self, io: RobotIO):
        self.io = io
        self.sim = SimClock(io)
        self.control_period = io.control_period
        self.ticks = 0
        self.rates: dict[str, Rate] = {}

    @property
    def now(self) -> float:
        return self.io.time

    def add(self, name: str, period: float, start: float | None = None) -> Rate:
        if name in self.rates:
            raise ValueError(f"a component named {name!r} is already on the clock")
        rate = Rate(name, float(period), self.now if start is None else float(start))
        self.rates[name] = rate
        return rate

    def advance(self) -> None:
        """One control period of the backend (physics inside it)."""
        self.io.tick()
        self.ticks += 1

    def describe(self) -> dict[str, float]:
        """Rates in Hz (0 = every control tick), physics and control included."""
        out = {"physics": 1000.0, "control": 1.0 / self.control_period}
        for name, r in self.rates.items():
            out[name] = 1.0 / r.period if r.period > 0 else 1.0 / self.control_period
        return out


class Pacer:
    """Holds sim time to the wall clock (``factor`` x real time) in real-time mode."""

    def __init__(self, factor: float = 1.0):
        self.factor = factor
        self._wall0: float | None = None
        self._sim0 = 0.0
        self.late_s = 0.0  # worst lag of sim time behind the wall clock

    def start(self, sim_time: float) -> None:
        self._wall0 = time.perf_counter()
        self._sim0 = sim_time

    def wait(self, sim_time: float) -> None:
        if self._wall0 is None:
            self.start(sim_time)
            return
        target = self._wall0 + (sim_time - self._sim0) / self.factor
        ahead = target - time.perf_counter()
        if ahead > 0:
            time.sleep(ahead)
        else:
            self.late_s = max(self.late_s, -ahead)


@dataclass
class _Job:
    key: str
    fn: Callable[[], object]
    done: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None


class Worker:
    """One background thread running slow components in submission order.

    ``submit(key, fn)`` returns False (an overrun) when the previous job under ``key`` has not
    finished: a late component skips an instant rather than queueing up behind itself.
    """

    def __init__(self, name: str = "keizoku-worker"):
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._busy: dict[str, _Job] = {}
        self.overruns: dict[str, int] = {}
        self.errors: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            try:
                job.fn()
            except BaseException as exc:  # noqa: BLE001 - surfaced by the runner
                job.error = exc
                self.errors.append(exc)
                log.exception("worker job %s failed", job.key)
            finally:
                job.done.set()

    def busy(self, key: str) -> bool:
        job = self._busy.get(key)
        return job is not None and not job.done.is_set()

    def submit(self, key: str, fn: Callable[[], object]) -> bool:
        if self.busy(key):
            self.overruns[key] = self.overruns.get(key, 0) + 1
            return False
        job = _Job(key, fn)
        self._busy[key] = job
        self._queue.put(job)
        return True

    def drain(self, timeout: float = 5.0) -> None:
        """Wait for every submitted job to finish."""
        for job in list(self._busy.values()):
            job.done.wait(timeout)

    def close(self) -> None:
        self.drain()
        self._queue.put(None)
        self._thread.join(timeout=5.0)
