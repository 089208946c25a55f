"""Clocks: who decides what time it is.

``WallClock`` is real time (``time.perf_counter``). ``VirtualClock`` is simulated time:
``sleep_until`` returns at once having moved time forward, so loops and procedures run
deterministically and as fast as the CPU allows. The virtual AFM reads the clock and
integrates its plant up to ``now()`` lazily, whenever an instrument is read.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Source of time in seconds since the clock's start."""

    is_virtual: bool

    def now(self) -> float:
        """Seconds since the clock started."""

    def sleep_until(self, t_s: float) -> None:
        """Block (or, for a virtual clock, jump) until ``now() >= t_s``."""

    def sleep(self, dt_s: float) -> None:
        """Same as ``sleep_until(now() + dt_s)``."""


class WallClock:
    """Real time from ``time.perf_counter``; sleeps with a short spin before the deadline
    so a 30 ms loop keeps sub-millisecond jitter."""

    is_virtual = False

    def __init__(self, spin_s: float = 0.0015) -> None:
        self._t0 = time.perf_counter()
        self._spin_s = spin_s

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep_until(self, t_s: float) -> None:
        while True:
            remaining = t_s - self.now()
            if remaining <= 0:
                return
            if remaining > self._spin_s:
                time.sleep(remaining - self._spin_s)
            else:
                time.sleep(0)  # yield the GIL while spinning the last ~ms

    def sleep(self, dt_s: float) -> None:
        self.sleep_until(self.now() + dt_s)


class VirtualClock:
    """Simulated time. ``sleep_until`` advances time instantly; thread-safe.

    Several threads may share one virtual clock (the Z loop and a procedure); time only
    moves forward, and ``advance`` lets a test step it explicitly.
    """

    is_virtual = True

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def sleep_until(self, t_s: float) -> None:
        with self._lock:
            if t_s > self._t:
                self._t = float(t_s)

    def sleep(self, dt_s: float) -> None:
        with self._lock:
            if dt_s > 0:
                self._t += float(dt_s)

    def advance(self, dt_s: float) -> float:
        """Move time forward by ``dt_s`` and return the new time."""
        self.sleep(dt_s)
        return self.now()
