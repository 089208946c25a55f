"""The virtual AFM's lock: re-entrant, knows its owner's depth, and hands over fairly.

A digitizer record is integrated in chunks; between two chunks the integrating thread
calls ``hand_over()`` so a thread waiting for the plant (the Z loop's DAQ read) gets in
at once instead of waiting for the whole record. Python locks are not fair (the releasing
thread usually re-acquires before a waiter wakes up), so ``hand_over`` waits, briefly,
until a waiter has actually taken the lock.
"""

from __future__ import annotations

import threading
import time

#: Longest a hand-over waits for a waiting thread to take the lock, s.
HAND_OVER_MAX_WAIT_S = 2e-3
#: Poll interval while handing over, s.
_HAND_OVER_POLL_S = 2e-5


class PlantLock:
    """A re-entrant lock usable as ``with lock:`` (like ``threading.RLock``) that also
    tracks who holds it, how deep, and how many threads wait for it."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._meta = threading.Lock()  # guards the counters below
        self._owner: int | None = None
        self._depth = 0
        self._waiting = 0
        self._grants = 0  # first-level acquisitions so far

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        me = threading.get_ident()
        if self._owner == me:
            self._lock.acquire()
            self._depth += 1
            return True
        with self._meta:
            self._waiting += 1
        try:
            ok = self._lock.acquire(blocking, timeout)
        finally:
            with self._meta:
                self._waiting -= 1
        if ok:
            self._owner = me
            self._depth = 1
            with self._meta:
                self._grants += 1
        return ok

    def release(self) -> None:
        if self._owner != threading.get_ident():
            raise RuntimeError("cannot release a PlantLock this thread does not hold")
        self._depth -= 1
        if self._depth == 0:
            self._owner = None
        self._lock.release()

    def try_acquire(self) -> bool:
        """Take the lock only if it is free (or already held by this thread), without
        counting as a waiter (a hand-over does not wait for this caller). True if taken."""
        me = threading.get_ident()
        if self._owner == me:
            self._lock.acquire()
            self._depth += 1
            return True
        if not self._lock.acquire(False):
            return False
        self._owner = me
        self._depth = 1
        with self._meta:
            self._grants += 1
        return True

    __enter__ = acquire

    def __exit__(self, *exc) -> None:
        self.release()

    def held_once(self) -> bool:
        """True when the calling thread holds the lock exactly once (not nested): it may
        then hand it over without breaking an outer caller's atomic section."""
        return self._owner == threading.get_ident() and self._depth == 1

    def hand_over(self, while_released=None) -> None:
        """Release the lock (held once by the caller), let a waiting thread take it,
        call ``while_released()`` (if given) and re-acquire. Raises RuntimeError if the
        lock is not held exactly once by the caller."""
        if not self.held_once():
            raise RuntimeError("hand_over needs the lock held exactly once by this thread")
        with self._meta:
            waiting, grants = self._waiting, self._grants
        self.release()
        try:
            if while_released is not None:
                while_released()
            if waiting:
                deadline = time.perf_counter() + HAND_OVER_MAX_WAIT_S
                while self._grants == grants and time.perf_counter() < deadline:
                    time.sleep(_HAND_OVER_POLL_S)
        finally:
            self.acquire()
