"""Worker infrastructure: long work off the GUI thread, results back through queued signals.

A ``Job`` runs one function on a ``concurrent.futures`` thread. The function gets a
``JobContext`` with ``report(fraction, status)``, ``publish(partial)`` and a cancel flag.
Progress and partial results are *coalesced*: the worker only stores the latest value,
and a GUI-thread ``QTimer`` (at most ``REFRESH_HZ``) emits them, so a procedure that
reports every sample never floods the event loop. The final outcome (result, error or
cancellation) is delivered once, through a queued signal, after a last flush.

Workers never touch widgets and never call ``processEvents``.
"""

from __future__ import annotations

import concurrent.futures
import logging
import os
import threading
import time
from typing import Any, Callable

from PySide6.QtCore import QObject, QTimer, Signal, Slot

from afm_lab.errors import Cancelled

log = logging.getLogger("afm_lab.ui.workers")

#: Upper bound of GUI refreshes driven by worker output (plots need no more than 30 Hz).
REFRESH_HZ = 20.0


class JobContext:
    """What a worker function sees: progress, partial results and the cancel flag.

    All methods are thread-safe and cheap (they store the latest value only).
    """

    def __init__(self) -> None:
        self.cancel_event = threading.Event()
        #: The job's ownership lease when it holds instruments (``Session.submit_holding``).
        self.lease = None
        self._lock = threading.Lock()
        self._progress: tuple[float, str] | None = None
        self._partial: Any = None
        self._has_partial = False

    # -- called from the worker thread --
    def report(self, fraction: float, status: str = "") -> None:
        """Record progress in [0, 1] with a short status text."""
        with self._lock:
            self._progress = (min(max(float(fraction), 0.0), 1.0), str(status))

    def publish(self, partial: Any) -> None:
        """Record the latest partial result (for live plots); older ones are dropped."""
        with self._lock:
            self._partial = partial
            self._has_partial = True

    @property
    def cancelled(self) -> bool:
        return self.cancel_event.is_set()

    def check_cancel(self) -> None:
        """Raise ``Cancelled`` if the operator asked to stop."""
        if self.cancel_event.is_set():
            raise Cancelled("cancelled by the operator")

    # -- called from the GUI thread --
    def take(self) -> tuple[tuple[float, str] | None, Any, bool]:
        with self._lock:
            progress, self._progress = self._progress, None
            partial, has = self._partial, self._has_partial
            self._partial, self._has_partial = None, False
        return progress, partial, has


class Job(QObject):
    """One function running on a worker thread.

    Signals (all delivered on the GUI thread):
      ``progress(fraction, status)``  coalesced, at most ``REFRESH_HZ``;
      ``partial(obj)``                latest partial result, coalesced;
      ``succeeded(result)``, ``failed(exception)``, ``cancelled()``: exactly one of them;
      ``done()``                      after the outcome signal.
    """

    progress = Signal(float, str)
    partial = Signal(object)
    succeeded = Signal(object)
    failed = Signal(object)
    cancelled = Signal()
    done = Signal()
    _finished_in_worker = Signal()

    def __init__(self, fn: Callable[[JobContext], Any], name: str = "job", parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.name = name
        self.context = JobContext()
        self._fn = fn
        self._future: concurrent.futures.Future | None = None
        self._outcome: tuple[str, Any] | None = None
        self.started_s: float | None = None
        self.last_fraction = 0.0
        self.result: Any = None
        self.error: BaseException | None = None
        #: True for jobs whose function puts the rig in its safe state itself when it
        #: fails (procedures): the window does not do it a second time.
        self.makes_safe_itself = False
        #: "work" or "safety" (``JobRunner.submit``).
        self.lane = "work"
        self.state = "new"  # new, running, succeeded, failed, cancelled
        self._delivered = False
        self._timer = QTimer(self)
        self._timer.setInterval(int(1000.0 / REFRESH_HZ))
        self._timer.timeout.connect(self._flush)
        # Emitted from the worker thread; the receiver lives on the GUI thread, so Qt
        # queues it.
        self._finished_in_worker.connect(self._deliver)

    # -- control (GUI thread) --
    def start(self, executor: concurrent.futures.Executor) -> "Job":
        self.started_s = time.perf_counter()
        self.state = "running"
        self._timer.start()
        self._future = executor.submit(self._run)
        return self

    def refuse(self, reason: str) -> "Job":
        """Never run: the job ends as cancelled (``Cancelled(reason)``), delivered through
        the event loop like any outcome, so callers that connect after ``submit`` see it."""
        self.state = "running"
        self._outcome = ("cancelled", Cancelled(reason))
        QTimer.singleShot(0, self._deliver)
        return self

    def cancel(self) -> None:
        """Ask the worker to stop at its next cancel check."""
        self.context.cancel_event.set()

    def is_running(self) -> bool:
        return self.state == "running"

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the worker function returned (no event processing); True if it did."""
        if self._future is None:
            return True
        try:
            self._future.result(timeout=timeout_s)
        except concurrent.futures.TimeoutError:
            return False
        except Exception:  # noqa: BLE001 - the outcome is delivered by signal
            pass
        return True

    def elapsed_s(self) -> float:
        return 0.0 if self.started_s is None else time.perf_counter() - self.started_s

    def remaining_s(self) -> float | None:
        """Time left, extrapolated from the progress so far (None before any progress)."""
        f = self.last_fraction
        if f <= 0.0 or self.started_s is None:
            return None
        return self.elapsed_s() * (1.0 - f) / f

    # -- worker thread --
    def _run(self) -> None:
        try:
            result = self._fn(self.context)
        except Cancelled as exc:
            self._outcome = ("cancelled", exc)
        except BaseException as exc:  # noqa: BLE001 - reported to the GUI, never lost
            self._outcome = ("failed", exc)
        else:
            self._outcome = ("succeeded", result)
        self._finished_in_worker.emit()

    # -- GUI thread --
    @Slot()
    def _flush(self) -> None:
        progress, partial, has_partial = self.context.take()
        if progress is not None:
            self.last_fraction = progress[0]
            self.progress.emit(progress[0], progress[1])
        if has_partial:
            self.partial.emit(partial)

    def deliver_now(self) -> None:
        """Deliver a finished worker's outcome at once (shutdown: the event loop may not
        run again). Does nothing while the worker is still running."""
        if self._outcome is not None:
            self._deliver()

    @Slot()
    def _deliver(self) -> None:
        if self._delivered:
            return  # deliver_now() already ran; the queued signal arrives afterwards
        self._delivered = True
        self._timer.stop()
        self._flush()
        kind, value = self._outcome if self._outcome else ("failed", RuntimeError("no outcome"))
        self.state = kind
        if kind == "succeeded":
            self.result = value
            self.succeeded.emit(value)
        elif kind == "cancelled":
            self.error = value  # the Cancelled exception (it may carry partial data)
            self.cancelled.emit()
        else:
            self.error = value
            log.warning("%s failed: %s", self.name, value)
            self.failed.emit(value)
        self.done.emit()


#: Scheduling niceness of worker threads (Linux: per thread): the event loop and the Z
#: loop thread preempt workers when the cores are busy.
WORKER_NICE = 5


def _lower_worker_priority() -> None:
    """Thread initializer: raise this worker thread's nice value (best effort)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WORKER_NICE)
    except (AttributeError, OSError):  # not Linux, or not allowed: keep the default
        pass


class JobRunner(QObject):
    """Owns the worker threads and the jobs in flight (so they are not garbage collected).

    Two lanes: ``"work"`` (a pool shared by the panels' jobs) and ``"safety"`` (one
    thread of its own, for WITHDRAW and the withdraw part of STOP): a safe-state action
    never waits behind a full pool, and ``cancel_all`` does not touch it.
    """

    job_started = Signal(object)
    job_done = Signal(object)

    def __init__(self, max_workers: int = 3, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="afm-ui",
                                                               initializer=_lower_worker_priority)
        # Not niced: a withdraw must not be starved by the panels' workers.
        self._safety_executor = concurrent.futures.ThreadPoolExecutor(max_workers=1,
                                                                      thread_name_prefix="afm-ui-safety")
        self._jobs: list[Job] = []
        self._closed = False

    @property
    def accepting(self) -> bool:
        """False once ``shutdown`` began: new jobs are refused (ended as cancelled)."""
        return not self._closed

    def submit(self, fn: Callable[[JobContext], Any], name: str = "job", lane: str = "work") -> Job:
        """Start ``fn(context)`` on a worker thread and return its ``Job``; ``lane``
        ``"safety"`` runs it on the safety thread (see the class docstring).

        Connect to the job's signals right after this call: the outcome arrives through
        the event loop, never before control returns to it. After ``shutdown`` began
        (the window is closing) the job does not run and ends as cancelled: an outcome
        delivered during shutdown (a procedure's last result) may trigger a handler
        that starts the next job.
        """
        # No Qt parent: the job is owned by Python, kept alive by ``_jobs`` until it is
        # done and then freed with the last reference (no deleteLater/parent races).
        if lane not in ("work", "safety"):
            raise ValueError(f"lane {lane!r} is not 'work' or 'safety'")
        job = Job(fn, name=name)
        job.lane = lane
        if self._closed:
            log.info("%s not started: shutting down", name)
            return job.refuse("not started: the window is closing")
        self._jobs.append(job)
        job.done.connect(self._on_job_done)
        job.start(self._safety_executor if lane == "safety" else self._executor)
        log.info("started %s", name)
        self.job_started.emit(job)
        return job

    @Slot()
    def _on_job_done(self) -> None:
        job = self.sender()
        if job in self._jobs:
            self._jobs.remove(job)
        self.job_done.emit(job)

    def active(self) -> list[Job]:
        return [j for j in self._jobs if j.is_running()]

    def cancel_all(self) -> list[str]:
        """Ask every job of the work lane to stop; returns their names."""
        asked = []
        for job in list(self._jobs):
            if job.lane == "work" and job.is_running():
                job.cancel()
                asked.append(job.name)
        return asked

    def wait_all(self, timeout_s: float = 10.0) -> bool:
        """Block until every running job's function returned; True if all did in time."""
        deadline = time.perf_counter() + timeout_s
        ok = True
        for job in list(self._jobs):
            ok &= job.wait(max(0.0, deadline - time.perf_counter()))
        return ok

    def wait_work(self, timeout_s: float = 10.0) -> bool:
        """Block until every job of the work lane returned (any thread; the safety lane
        waits so for cancelled jobs to unwind); True if they did in time."""
        deadline = time.perf_counter() + timeout_s
        ok = True
        for job in [j for j in list(self._jobs) if j.lane == "work"]:
            ok &= job.wait(max(0.0, deadline - time.perf_counter()))
        return ok

    def shutdown(self, timeout_s: float = 10.0) -> bool:
        """Cancel everything, wait for the workers, deliver their outcomes now (so the
        panels' handlers keep what was acquired), stop the pool. Jobs submitted from
        then on are refused (``submit``)."""
        self._closed = True
        self.cancel_all()
        ok = self.wait_all(timeout_s)
        for job in list(self._jobs):
            job.deliver_now()
        self._executor.shutdown(wait=ok, cancel_futures=True)
        self._safety_executor.shutdown(wait=ok, cancel_futures=True)
        return ok
