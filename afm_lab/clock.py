"""Clocks: who decides what time it is, and who runs periodic work (the Z loop's tick).

Both clocks offer the same API: ``now()``, ``sleep_until(t_s)``, ``sleep(dt_s)``, and the
registration of tasks: ``every(period_s, fn, start_s=None)`` (``fn(tick)`` on a fixed
deadline grid) and ``schedule(t_s, fn)`` (``fn()`` once). Both return a ``Task`` handle
(``cancel()``). Code that waits just sleeps on its clock; it never asks which clock it
has.

``WallClock`` is real time (``time.perf_counter``); each registered task runs in its own
daemon thread (or, ``every(spread=True)``, in one per CPU, the first awake running each
deadline), deadline-timed (a short spin before each deadline keeps sub-millisecond
jitter).

``VirtualClock`` is simulated time and a small discrete-event scheduler: tasks wait in a
time-ordered queue and run inside ``sleep_until`` of whichever thread is waiting. A
``sleep_until(t)`` runs every task due before ``t`` in time order (``now()`` reads the
task's due time while it runs, or later if earlier work already moved time past it),
then sets ``now() = t``. So loops and procedures run deterministically and as fast as the
CPU allows, and a procedure waiting on the clock sees the Z loop tick meanwhile, as the
loop thread would on the real rig. Rules:

* one task runs at a time: a thread that wants to sleep while another thread's task is
  running waits (in real time) for that task to return;
* a task may sleep (its I/O takes time): that nested sleep advances time and runs other
  due tasks, never the running task itself (it is out of the queue while it runs), so a
  task that sleeps cannot recurse; its own next run, if already due, starts late
  (lateness is visible to the task as ``now() - tick.due_s``);
* an exception in a task cancels it (``Task.error``) and is raised from the
  ``sleep_until`` that ran it.

The virtual AFM reads the clock and integrates its plant up to ``now()`` lazily.

Grid rule shared by both clocks (``next_grid_index``): run ``k`` of a periodic task is
due at ``start_s + k * period_s``; the next due is one period later, except after a run
that started more than one period late: the deadlines already gone are skipped (no
catch-up burst) and the schedule stays on the same grid.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

log = logging.getLogger("afm_lab.clock")

#: A task due less than this before a ``sleep_until`` target waits for the next sleep
#: (float noise in grid arithmetic must not decide whether a deadline is "before t"), s.
DUE_TOLERANCE_S = 1e-9


@dataclass(frozen=True)
class Tick:
    """What a periodic task is told about its run: the grid deadline it is due at (clock
    s), its grid index, and how many deadlines will be skipped after it because it
    started more than one period late (0 when on time)."""

    due_s: float
    index: int
    skipped: int


def next_grid_index(k: int, t_start_s: float, start_s: float, period_s: float) -> int:
    """Grid index of the run after run ``k`` (due at ``start_s + k * period_s``) that
    started at ``t_start_s``: ``k + 1``, or past every deadline already gone when the run
    started more than one period late."""
    k_next = k + 1
    if t_start_s - (start_s + k * period_s) > period_s:
        k_next = max(k_next, int(math.floor((t_start_s - start_s) / period_s)) + 1)
    return k_next


class Task:
    """Handle of a registered task. ``cancel()`` stops further runs; ``active`` is True
    until it is cancelled or has failed (``error``) or, for a one-shot, has run."""

    def __init__(self, clock, fn: Callable, start_s: float, period_s: float | None, name: str) -> None:
        if period_s is not None and not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be a finite number > 0, not {period_s!r}")
        if not math.isfinite(start_s):
            raise ValueError(f"start_s must be finite, not {start_s!r}")
        self.name = name
        self.period_s = period_s
        self.start_s = float(start_s)
        self.error: BaseException | None = None
        self._clock = clock
        self._fn = fn
        self._k = 0
        self._done = threading.Event()
        self._run_lock = threading.RLock()  # held while fn runs: cancel() waits for it
        self._threads: list[threading.Thread] = []  # a wall clock's: one, or one per CPU (``spread``)
        #: The CPUs its threads are pinned to (``WallClock.every(spread=True)``), in start order.
        self.pinned_cpus: list[int] = []

    @property
    def active(self) -> bool:
        return not self._done.is_set()

    @property
    def thread_count(self) -> int:
        """Threads a wall clock runs the task in (``WallClock.every(spread=True)``: one
        per CPU); 0 on a virtual clock."""
        return len(self._threads)

    @property
    def runs(self) -> int:
        """Grid index of the next run (periodic), i.e. runs made plus deadlines skipped."""
        return self._k

    @property
    def next_due_s(self) -> float | None:
        """When the next run is due (clock s), None once inactive."""
        if not self.active:
            return None
        return self.start_s if self.period_s is None else self._due_of(self._k)

    def _due_of(self, k: int) -> float:
        """Clock time grid index ``k`` of a periodic task is due (s)."""
        assert self.period_s is not None
        return self.start_s + k * self.period_s

    def cancel(self, timeout_s: float = 5.0) -> None:
        """No further runs. From another thread, waits up to ``timeout_s`` for a run in
        progress to return; from inside the task (any of its threads), returns at once."""
        self._done.set()
        threads = list(self._threads)
        if threading.current_thread() in threads:
            return  # a sibling waiting for the run lock would wait for this run: no join
        end = time.monotonic() + timeout_s
        for thread in threads:
            thread.join(max(end - time.monotonic(), 0.0))
        if self._run_lock.acquire(timeout=max(end - time.monotonic(), 0.0)):
            self._run_lock.release()

    def _run_once(self, k: int | None = None) -> bool:
        """Run the task now (the clock decided it is due); True if it should run again.
        ``k``: the grid index the calling thread waited for; when another thread of the
        task has run it already (``spread``), nothing runs."""
        with self._run_lock:
            if self._done.is_set():
                return False
            if k is not None and k != self._k:
                return True
            if self.period_s is None:
                self._done.set()
                try:
                    self._fn()
                except BaseException as exc:
                    self.error = exc
                    raise
                return False
            due = self.start_s + self._k * self.period_s
            k_next = next_grid_index(self._k, self._clock.now(), self.start_s, self.period_s)
            try:
                self._fn(Tick(due, self._k, k_next - self._k - 1))
            except BaseException as exc:
                self.error = exc
                self._done.set()
                raise
            finally:
                self._k = k_next
            return not self._done.is_set()


@runtime_checkable
class Clock(Protocol):
    """Source of time in seconds since the clock's start, and runner of periodic tasks.

    ``is_virtual`` is read only behind the simulated backends (how much work the virtual
    AFM does per DAQ call, how the simulated digitizer waits for a record) and for the
    GUI's backend label; procedures and the Z loop never ask.
    """

    is_virtual: bool

    def now(self) -> float:
        """Seconds since the clock started."""

    def sleep_until(self, t_s: float) -> None:
        """Block (or, for a virtual clock, run what is due and jump) until ``now() >= t_s``."""

    def sleep(self, dt_s: float) -> None:
        """Same as ``sleep_until(now() + dt_s)``."""

    def every(self, period_s: float, fn: Callable[[Tick], None], start_s: float | None = None, *,
              name: str = "task", thread_init: Callable[[], None] | None = None, spread: bool = False) -> Task:
        """Run ``fn(tick)`` at ``start_s + k * period_s`` (default start: now). ``spread``:
        on a wall clock, one waiting thread per CPU (``WallClock.every``)."""

    def schedule(self, t_s: float, fn: Callable[[], None], *, name: str = "task") -> Task:
        """Run ``fn()`` once at ``t_s``."""

    def shared_origin(self) -> float | None:
        """What another process needs to read the same clock (``clock_sharing``), or None
        when no other process can (a virtual clock)."""


#: A pre-wake (``WallClock(prewake_s=...)``) is skipped when the wait up to it would be
#: shorter than this (s): waking twice so close together gains nothing.
_PREWAKE_MIN_REST_S = 0.001


class WallClock:
    """Real time from ``time.perf_counter``; sleeps with a short spin before the deadline
    so a 30 ms loop keeps sub-millisecond jitter. Each task gets its own daemon thread."""

    is_virtual = False

    def __init__(self, spin_s: float = 0.001, *, origin_perf_s: float | None = None,
                 prewake_s: float = 0.0) -> None:
        """``origin_perf_s``: the ``time.perf_counter()`` value that is clock time 0 (default:
        now). ``perf_counter`` is the system-wide monotonic clock on Linux, so a child
        process given its parent's ``origin_perf_s`` reads the same clock times.
        ``prewake_s`` (s, >= 0): a wait longer than this (plus 1 ms) first wakes this long
        before its deadline, then waits the rest (the Z loop's host: ``loop_process.HOST_PREWAKE_S``).
        Raises ``ValueError`` for a negative or non-finite ``spin_s`` or ``prewake_s``."""
        for name, value in (("spin_s", spin_s), ("prewake_s", prewake_s)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: {value!r}, expected a finite number >= 0 (s)")
        self._t0 = time.perf_counter() if origin_perf_s is None else float(origin_perf_s)
        self._spin_s = spin_s
        self._prewake_s = prewake_s
        self._sleeper = threading.Event()  # never set: a precise timed wait

    @property
    def prewake_s(self) -> float:
        """How long before a deadline a longer wait first wakes (s; 0: it does not)."""
        return self._prewake_s

    @property
    def origin_perf_s(self) -> float:
        """The ``time.perf_counter()`` value of clock time 0 (to share this clock with a
        child process)."""
        return self._t0

    def shared_origin(self) -> float | None:
        """What another process needs to read this clock (``clock_sharing``): the
        ``perf_counter`` origin."""
        return self._t0

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep_until(self, t_s: float) -> None:
        self._wait_until(t_s, None)

    def sleep(self, dt_s: float) -> None:
        self.sleep_until(self.now() + dt_s)

    def _wait_until(self, t_s: float, stop: threading.Event | None) -> bool:
        """Sleep until ``t_s``; False if ``stop`` was set first."""
        while True:
            if stop is not None and stop.is_set():
                return False
            remaining = t_s - self.now()
            if remaining <= 0:
                return True
            if self._prewake_s and remaining > self._prewake_s + _PREWAKE_MIN_REST_S:
                # Wake early once, then wait the rest: see loop_process.HOST_PREWAKE_S.
                (stop if stop is not None else self._sleeper).wait(remaining - self._prewake_s)
                continue
            if remaining > self._spin_s:
                # A futex wait (Event.wait) wakes within ~0.3 ms here; time.sleep overshoots
                # by up to 3 ms (measured on the 2-core VM).
                (stop if stop is not None else self._sleeper).wait(remaining - self._spin_s)
            else:
                # Spin the last part without sleeping: time.sleep(0) in this loop made the
                # thread start up to 2.5 ms late (p99 of a 30 ms grid, measured); a busy
                # thread still gets the GIL at the switch interval.
                while self.now() < t_s:
                    pass
                return not (stop is not None and stop.is_set())

    def every(self, period_s: float, fn: Callable[[Tick], None], start_s: float | None = None, *,
              name: str = "task", thread_init: Callable[[], None] | None = None, spread: bool = False) -> Task:
        """Run ``fn(tick)`` on the grid ``start_s + k * period_s`` in a new daemon thread
        named ``name``. ``thread_init()`` runs first in that thread (thread priority);
        returns once it has. An exception in ``fn`` ends the task (``Task.error``).

        ``spread``: one such thread per CPU this thread may run on (``os.sched_getaffinity``),
        each pinned to its CPU; at each deadline the first of them awake runs ``fn`` and
        the others go on to the next. A deadline is then late only when every CPU is slow
        to run its thread, not when the one CPU the kernel woke a single thread on is busy
        (``loop_process.HOST_SPREAD``). ``fn`` runs in any of them, one run at a time, and
        ``thread_init`` runs in each (after the pinning); a thread ``fn`` starts inherits
        its CPU. One thread where only one CPU is allowed; a thread whose pinning is
        refused waits unpinned (``Task.pinned_cpus`` lists the CPUs pinned to)."""
        task = Task(self, fn, self.now() if start_s is None else start_s, period_s, name)
        cpus = _cpus_to_spread_over() if spread else [None]
        for cpu in cpus:
            self._start_thread(task, thread_init, cpu)
        return task

    def schedule(self, t_s: float, fn: Callable[[], None], *, name: str = "task") -> Task:
        """Run ``fn()`` once at ``t_s`` in a new daemon thread."""
        task = Task(self, fn, t_s, None, name)
        self._start_thread(task, None, None)
        return task

    def _start_thread(self, task: Task, thread_init, cpu: int | None) -> None:
        started = threading.Event()

        def main() -> None:
            try:
                try:
                    if cpu is not None and _pin_this_thread(cpu):
                        task.pinned_cpus.append(cpu)
                    if thread_init is not None:
                        thread_init()
                finally:
                    started.set()
                while True:
                    k = task._k
                    due = task._due_of(k) if task.period_s is not None else task.start_s
                    if not (self._wait_until(due, task._done) and task._run_once(k)):
                        break
            except BaseException as exc:  # noqa: BLE001 - the task's owner reads Task.error
                if task.error is None:
                    task.error = exc
                task._done.set()
                log.debug("task %s ended by %s: %s", task.name, type(exc).__name__, exc)

        thread = threading.Thread(target=main, name=task.name, daemon=True)
        task._threads.append(thread)
        thread.start()
        started.wait()


def _cpus_to_spread_over() -> list[int | None]:
    """The CPUs the calling thread may run on (``[None]``: one unpinned thread, where
    there is one CPU or the OS cannot tell)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return [None]
    return list(cpus) if len(cpus) > 1 else [None]


def _pin_this_thread(cpu: int) -> bool:
    """Run the calling thread on ``cpu`` only (Linux: per thread); True when it is. Best
    effort: a refusal (a CPU taken away meanwhile) leaves it unpinned."""
    try:
        os.sched_setaffinity(0, {cpu})
        return True
    except (AttributeError, OSError) as exc:
        log.debug("thread %s not pinned to CPU %d: %s", threading.current_thread().name, cpu, exc)
        return False


class VirtualClock:
    """Simulated time and a discrete-event scheduler (module docstring); thread-safe.

    Several threads may share one virtual clock (the GUI, a procedure); time only moves
    forward, and ``advance`` lets a test step it explicitly (running what is due).
    """

    is_virtual = True

    def shared_origin(self) -> float | None:
        """None: simulated time moves in this process's sleeps; no other process can
        read it."""
        return None

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._cond = threading.Condition(threading.Lock())
        self._queue: list[tuple[float, int, Task]] = []
        self._seq = itertools.count()
        self._runner: int | None = None  # thread id of the thread running a task

    def now(self) -> float:
        with self._cond:
            return self._t

    def sleep_until(self, t_s: float) -> None:
        me = threading.get_ident()
        cond = self._cond
        with cond:
            while True:
                if self._runner is not None and self._runner != me:
                    cond.wait()  # another thread's task is running: time is its to move
                    continue
                task = self._pop_due(t_s)
                if task is None:
                    if t_s > self._t:
                        self._t = float(t_s)
                    cond.notify_all()
                    return
                due = task.next_due_s
                if due is not None and due > self._t:
                    self._t = due
                outer, self._runner = self._runner, me
                cond.release()
                again = False
                try:
                    again = task._run_once()
                finally:
                    cond.acquire()
                    self._runner = outer
                    if again and task.active:  # it may have been cancelled from another thread meanwhile
                        self._push(task)
                    cond.notify_all()

    def sleep(self, dt_s: float) -> None:
        self.sleep_until(self.now() + max(float(dt_s), 0.0))

    def advance(self, dt_s: float) -> float:
        """Move time forward by ``dt_s`` (running what is due) and return the new time."""
        self.sleep(dt_s)
        return self.now()

    def every(self, period_s: float, fn: Callable[[Tick], None], start_s: float | None = None, *,
              name: str = "task", thread_init: Callable[[], None] | None = None, spread: bool = False) -> Task:
        """Run ``fn(tick)`` at ``start_s + k * period_s`` (default start: now) inside the
        sleeps that pass those times. ``thread_init`` is not called and ``spread`` means
        nothing: the task has no thread of its own."""
        task = Task(self, fn, self.now() if start_s is None else start_s, period_s, name)
        with self._cond:
            self._push(task)
        return task

    def schedule(self, t_s: float, fn: Callable[[], None], *, name: str = "task") -> Task:
        """Run ``fn()`` once, inside the sleep that passes ``t_s``."""
        task = Task(self, fn, t_s, None, name)
        with self._cond:
            self._push(task)
        return task

    def pending(self) -> int:
        """Number of active tasks waiting in the queue."""
        with self._cond:
            return sum(1 for _, _, task in self._queue if task.active)

    # caller holds self._cond
    def _push(self, task: Task) -> None:
        due = task.next_due_s
        assert due is not None, "only tasks with a next due time are queued"
        heapq.heappush(self._queue, (due, next(self._seq), task))

    def _pop_due(self, t_s: float) -> Task | None:
        q = self._queue
        while q:
            due, _, task = q[0]
            if not task.active:
                heapq.heappop(q)
                continue
            if due < t_s - DUE_TOLERANCE_S:
                heapq.heappop(q)
                return task
            return None
        return None


def clock_sharing(origin: float, spin_s: float = 0.001, prewake_s: float = 0.0) -> WallClock:
    """In another process, the clock whose ``shared_origin()`` was ``origin``: the same
    clock times (``perf_counter`` is system-wide on Linux). ``spin_s``, ``prewake_s``: as
    for ``WallClock``."""
    return WallClock(spin_s, origin_perf_s=origin, prewake_s=prewake_s)
