"""The deadline-timed Z loop: read the error on AI, tick the controller, write Z on AO.

Scheduling: ``start()`` registers the tick with the rig's clock as a periodic task
(``clock.every``, ``afm_lab.clock``): tick ``k`` is due at ``t0 + k * period``. The next
deadline is the previous one plus a period, never "work then sleep(period)", so the
schedule does not drift. A tick that starts more than one period late is an overrun: it
is counted, the deadlines already missed are skipped (no catch-up burst) and the
schedule stays on the same grid (``clock.next_grid_index``). Overruns are logged
aggregated, one WARNING line per ``OVERRUN_LOG_INTERVAL_S`` at most (``Z loop: 7
overruns in the last 1.0 s (12 deadlines skipped), worst 48.3 ms late; 19 since
start``), written by the loop's thread at the first tick after the interval, plus one
summary at ``stop()`` when the run had any.

Who runs the ticks is the clock's business, not the loop's: a ``WallClock`` runs them in
the task's own daemon thread (named ``zloop``; it lowers the interpreter's switch
interval and may ask for real-time priority), a ``VirtualClock`` inside the
``sleep``/``sleep_until`` of whichever thread lets time pass (a procedure waiting, a
test), deterministically and as fast as the CPU allows. ``stop()`` (safe from any
thread, any number of times) cancels the task, holds the last Z and returns a
``ZLoopReport``. ``run_for(duration_s)`` / ``run_ticks(n)`` start the loop if needed and
let that much time / that many ticks pass (tests, the CLI).

What went wrong is part of the telemetry (``health()``, ``status()``, the report):
``fault`` (None, or ``{"type", "message", "tick", "t_s"}``: the exception that stopped
the loop, the tick it happened in and when, seconds since the loop's first tick) and
``saturation`` (``{"ticks", "fraction", "first_s", "last_s", "longest_s"}``: ticks whose
command was clipped at an output limit, their share of all ticks, the first and last
of them and the longest unbroken stretch at the limit, seconds as above; counted as the
ticks run, so not limited by the history's length).

Faults: an exception in a tick (an ``InstrumentError`` from the DAQ: a timeout, a lost
connection) ends the loop at once: the controller is held and the last Z command is
written again (best effort: on a dead connection that write fails at once, and the
fault says so), then the clock task ends; ``running`` turns False. With the VISA DAQ
(``instruments.visa_common``, I/O timeout ``timeout_s``, 5 s by default): a server that
closed the connection (it died, or was stopped) ends the loop at the next tick, or
within one timeout when a tick was waiting for an answer; a server that stops
answering with the connection open (paused, hung) within three (the read, the
resynchronization before its error check, the hold's check). ``tests/test_visa_faults.py``
holds the loop to these bounds with one timeout to spare.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field

import numpy as np

from afm_lab.clock import DUE_TOLERANCE_S, Task
from afm_lab.config.limits import LAB
from afm_lab.errors import Cancelled, InputError, ReadbackUnavailable
from afm_lab.zcontrol.controller import ZController
from afm_lab.zcontrol.resolution import z_resolution_nm
from afm_lab.zcontrol.sched import in_own_session, request_short_slice
from afm_lab.zcontrol.summary import percentiles, rms

log = logging.getLogger("afm_lab.zcontrol")

#: At most one overrun line per this much clock time (s): a loaded machine can make every
#: tick late, and a line per overrun buries everything else in the log.
OVERRUN_LOG_INTERVAL_S = 1.0
#: ``health()["overruns_recent"]`` counts the overruns in this much clock time before now
#: (s): long enough for a status-bar indicator to be seen, short enough to clear.
OVERRUN_RECENT_S = 10.0
#: Percentiles in ``health()`` are over this many newest ticks (about 1 min at 30 ms), so
#: a GUI polling at 10 Hz costs the same after an hour as after a second.
HEALTH_WINDOW_TICKS = 2000

#: Per-tick record fields (float arrays unless listed in ``_BOOL_FIELDS``).
HISTORY_FIELDS = (
    "t_s",  # when the tick started, clock seconds
    "deadline_s",  # when it was due
    "error_v",  # error signal read on AI
    "filtered_error_v",  # after the feedback low-pass
    "control_v",  # controller contribution
    "step_v",  # operator step in effect
    "output_v",  # Z command written on AO
    "period_s",  # start-to-start time since the previous tick (NaN for the first)
    "jitter_s",  # start - deadline
    "compute_s",  # read + controller + write, perf_counter seconds
    "z_written_s",  # clock time the Z command was written (when the plant's Z moved)
    "overrun",
    "saturated",
    "enabled",
)
_BOOL_FIELDS = ("overrun", "saturated", "enabled")


class _History:
    """Growable per-tick arrays; keeps the newest ``max_ticks`` (drops the oldest half
    when full). Appends and copies are under a lock (the GUI reads while the loop runs)."""

    def __init__(self, max_ticks: int) -> None:
        self.max_ticks = int(max_ticks)
        self._lock = threading.Lock()
        self._n = 0
        self._cap = 0
        self._data: dict[str, np.ndarray] = {}
        self._grow(min(4096, self.max_ticks))

    def _grow(self, cap: int) -> None:
        new = {
            name: np.zeros(cap, dtype=bool if name in _BOOL_FIELDS else float) for name in HISTORY_FIELDS
        }
        for name, arr in self._data.items():
            new[name][: self._n] = arr[: self._n]
        self._data, self._cap = new, cap

    def append(self, row: tuple) -> None:
        with self._lock:
            if self._n == self._cap:
                if self._cap < self.max_ticks:
                    self._grow(min(2 * self._cap, self.max_ticks))
                else:
                    keep = self._n // 2
                    for arr in self._data.values():
                        arr[:keep] = arr[self._n - keep : self._n]
                    self._n = keep
            i = self._n
            for arr, value in zip(self._data.values(), row):
                arr[i] = value
            self._n += 1

    def copy(self, fields=HISTORY_FIELDS, last_n: int | None = None) -> dict[str, np.ndarray]:
        with self._lock:
            start = 0 if last_n is None else max(self._n - int(last_n), 0)
            return {name: self._data[name][start : self._n].copy() for name in fields}

    def __len__(self) -> int:
        return self._n


@dataclass
class ZLoopReport:
    """Summary of a run (volts, seconds, milliseconds, nanometres as named): counts, means
    and maxima over the whole run, percentiles over the history kept (``history_max_ticks``)."""

    ticks: int
    duration_s: float
    period_mean_s: float
    period_p99_s: float
    #: |start-to-start period - nominal period|: p99 over the history, max over the run (ms).
    period_p99_error_ms: float
    period_max_error_ms: float
    jitter_p50_s: float
    jitter_p99_s: float
    jitter_max_s: float
    overruns: int
    missed_ticks: int
    compute_mean_s: float
    compute_max_s: float
    error_rms_v: float
    filtered_error_rms_v: float
    z_travel_nm: float
    last_output_v: float
    saturated_ticks: int
    fault: str | None = None
    settings: dict = field(default_factory=dict)
    #: The fault as ``{"type", "message", "tick", "t_s"}`` (None without one).
    fault_info: dict | None = None
    #: ``{"ticks", "fraction", "first_s", "last_s", "longest_s"}`` (see the module doc).
    saturation: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


class _SaturationCount:
    """Ticks at an output limit and their stretches, counted tick by tick (times in
    seconds since the loop's first tick). Updated by the loop's thread; read as a
    consistent copy under a lock."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.ticks_total = 0
        self.ticks = 0
        self.first_s: float | None = None
        self.last_s: float | None = None
        self.longest_s = 0.0
        self._run_start_s: float | None = None  # start of the stretch in progress

    def add(self, t_s: float, saturated: bool, period_s: float) -> None:
        with self._lock:
            self.ticks_total += 1
            if not saturated:
                self._run_start_s = None
                return
            self.ticks += 1
            if self.first_s is None:
                self.first_s = t_s
            if self._run_start_s is None:
                self._run_start_s = t_s
            self.last_s = t_s
            # A stretch lasts from its first tick to the end of its last tick's period.
            self.longest_s = max(self.longest_s, t_s - self._run_start_s + period_s)

    def as_dict(self) -> dict:
        with self._lock:
            fraction = self.ticks / self.ticks_total if self.ticks_total else 0.0
            return {"ticks": self.ticks, "fraction": fraction, "first_s": self.first_s, "last_s": self.last_s,
                    "longest_s": self.longest_s}


class _Timing:
    """Running timing figures of the run, updated tick by tick by the loop's thread:
    counts, sums and maxima (their cost does not grow with the run), the overruns of the
    last ``OVERRUN_RECENT_S`` and the aggregated overrun log line. Times are clock
    seconds; read as a consistent copy under a lock."""

    def __init__(self, period_s: float) -> None:
        self._lock = threading.Lock()
        self.period_s = period_s
        self.ticks = 0
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.periods = 0  # start-to-start periods seen (the first tick has none)
        self.period_sum_s = 0.0
        self.period_error_max_s = 0.0
        self.jitter_max_s = -math.inf
        self.compute_sum_s = 0.0
        self.compute_max_s = 0.0
        self.overruns = 0
        self.missed = 0
        self.late_max_s = 0.0  # lateness of the worst overrun
        self.last_overrun_t: float | None = None
        self._recent: deque[float] = deque()  # start times of the overruns in the recent window
        self._final_overruns = 0  # overruns covered by the last final line
        self._win_t: float | None = None  # first overrun not yet logged
        self._win_overruns = 0
        self._win_skipped = 0
        self._win_late_max_s = 0.0

    def add(self, t_s: float, period_s: float, jitter_s: float, compute_s: float, overrun: bool,
            skipped: int) -> str | None:
        """Count one tick; returns the overrun line to log when one is due (the first
        tick at least ``OVERRUN_LOG_INTERVAL_S`` after the first overrun not yet logged)."""
        with self._lock:
            self.ticks += 1
            if self.t_first is None:
                self.t_first = t_s
            self.t_last = t_s
            if period_s == period_s:  # not NaN: the first tick has no period
                self.periods += 1
                self.period_sum_s += period_s
                err = abs(period_s - self.period_s)
                if err > self.period_error_max_s:
                    self.period_error_max_s = err
            if jitter_s > self.jitter_max_s:
                self.jitter_max_s = jitter_s
            self.compute_sum_s += compute_s
            if compute_s > self.compute_max_s:
                self.compute_max_s = compute_s
            if overrun:
                self.overruns += 1
                self.missed += skipped
                self.last_overrun_t = t_s
                if jitter_s > self.late_max_s:
                    self.late_max_s = jitter_s
                recent = self._recent
                recent.append(t_s)
                while recent[0] < t_s - OVERRUN_RECENT_S:
                    recent.popleft()
                if self._win_t is None:
                    self._win_t = t_s
                self._win_overruns += 1
                self._win_skipped += skipped
                if jitter_s > self._win_late_max_s:
                    self._win_late_max_s = jitter_s
            if self._win_t is None or t_s - self._win_t < OVERRUN_LOG_INTERVAL_S - DUE_TOLERANCE_S:
                return None
            n = self._win_overruns
            line = (f"Z loop: {n} overrun{'s' if n != 1 else ''} in the last {t_s - self._win_t:.1f} s "
                    f"({self._win_skipped} deadline{'s' if self._win_skipped != 1 else ''} skipped), worst "
                    f"{1e3 * self._win_late_max_s:.1f} ms late; {self.overruns} since start")
            self._win_t, self._win_overruns, self._win_skipped, self._win_late_max_s = None, 0, 0, 0.0
            return line

    def final_line(self) -> str | None:
        """The summary for ``stop()``: the run's overruns, when some are not yet covered
        by a final line (None otherwise); drops the pending window (the total has it)."""
        with self._lock:
            self._win_t, self._win_overruns, self._win_skipped, self._win_late_max_s = None, 0, 0, 0.0
            if self.overruns == 0 or self.overruns == self._final_overruns:
                return None
            self._final_overruns = self.overruns
            run_s = (self.t_last or 0.0) - (self.t_first or 0.0) + self.period_s
            n = self.overruns
            return (f"Z loop stopped: {n} overrun{'s' if n != 1 else ''} in {self.ticks} ticks ({run_s:.1f} s; "
                    f"{self.missed} deadline{'s' if self.missed != 1 else ''} skipped), worst "
                    f"{1e3 * self.late_max_s:.1f} ms late")

    def as_dict(self, now_s: float) -> dict:
        """The running figures (NaN where there is no tick yet; see ``ZLoop.health``)."""
        with self._lock:
            t_first = self.t_first
            nan = math.nan
            return {
                "ticks": self.ticks,
                "period_mean_s": self.period_sum_s / self.periods if self.periods else nan,
                "period_max_error_ms": 1e3 * self.period_error_max_s if self.periods else nan,
                "jitter_max_s": self.jitter_max_s if self.ticks else nan,
                "compute_mean_s": self.compute_sum_s / self.ticks if self.ticks else nan,
                "compute_max_s": self.compute_max_s if self.ticks else nan,
                "overruns": self.overruns,
                "missed_ticks": self.missed,
                "overruns_recent": sum(1 for t in self._recent if t >= now_s - OVERRUN_RECENT_S),
                "last_overrun_s": (None if self.last_overrun_t is None or t_first is None
                                   else self.last_overrun_t - t_first),
            }


def _spread(h: dict[str, np.ndarray], period_s: float) -> dict:
    """Percentiles of the ticks in ``h`` (``period_s`` and ``jitter_s`` arrays of a
    history copy): period p99 (s), jitter p50/p99 (s), p99 of |period - ``period_s``|
    (ms). NaN where there is no value."""
    periods = h["period_s"][np.isfinite(h["period_s"])]
    (period_p99_s,) = percentiles(periods, (99,))
    (error_p99_s,) = percentiles(np.abs(periods - period_s), (99,))
    jitter_p50_s, jitter_p99_s = percentiles(h["jitter_s"], (50, 99))
    return {"period_p99_s": period_p99_s, "jitter_p50_s": jitter_p50_s, "jitter_p99_s": jitter_p99_s,
            "period_p99_error_ms": 1e3 * error_p99_s}


def present_z_v(rig) -> float:
    """The present Z output of ``rig`` (``Rig.z_output_v``) for a bumpless start;
    InputError when the DAQ cannot report it."""
    try:
        return float(rig.z_output_v())
    except (ReadbackUnavailable, AttributeError, NotImplementedError) as exc:
        raise InputError("initial_output_v", None, "the starting Z command in DAQ volts (z_start_v)",
                         f"the DAQ cannot report its present Z output: {exc}") from None


class ZLoop:
    """Z drift loop on a ``Rig``: reads ``rig.daq.read(rig.error_channel)``, writes
    ``rig.daq.write(rig.z_channel, volts)``, times itself on ``rig.clock``.

    ``controller`` defaults to ``ZController.default(period_s)``; if given, its period must
    equal ``period_s`` (when ``period_s`` is given). ``filter_tau_s`` and ``reference_v``,
    when given, are set on the controller. ``initial_output_v`` is where Z starts (the
    loop takes over bumplessly from there); None (default) reads the present Z back from
    the rig (``Rig.z_output_v``) and refuses with ``InputError`` when the DAQ cannot tell,
    instead of assuming 0 V (on hardware that would be a Z jump of up to the whole range).

    Ownership: while running, the loop holds the rig's ``"z"`` resource as ``holder``
    (``instruments.ownership``); a procedure that works through the loop borrows
    ``lease``. A procedure that runs a loop of its own passes its lease as ``lease`` (the
    loop then takes nothing itself). STOP (``Ownership.cancel_all``) holds Z and stops
    the loop.

    ``gil_switch_interval_s``: while the loop has a thread of its own (wall clock), the
    interpreter's thread switch interval (``sys.setswitchinterval``, process-wide, default
    5 ms) is lowered to this, so a busy Python thread (a digitizer record being computed)
    hands the GIL back to a waking loop within about this time instead of 5 ms. The
    previous value is restored by ``stop()``. ``None`` leaves it alone.

    ``latency_slice_s`` (own thread only): ask for this short time slice at normal
    priority (``zcontrol.sched.request_short_slice``); the loop's own process does.

    ``spread_over_cpus`` (own thread only): wait for each deadline in one thread per CPU,
    each pinned to its CPU, the first awake ticking (``clock.WallClock.every(spread=True)``),
    so a tick is late only when every CPU is slow to run its thread; the loop's own
    process does (``loop_process.HOST_SPREAD``).

    ``realtime_priority`` (1-99, opt-in, own thread only): the loop thread asks Linux for
    ``SCHED_FIFO`` at this priority so other processes cannot delay its wake-ups; when
    the OS refuses (no permission, not Linux) it runs at normal priority and says so in
    ``health()["thread_priority"]``.
    """

    def __init__(
        self,
        rig,
        controller: ZController | None = None,
        *,
        period_s: float | None = None,
        filter_tau_s: float | None = None,
        reference_v: float | None = None,
        initial_output_v: float | None = None,
        history_max_ticks: int = 2_000_000,
        gil_switch_interval_s: float | None = 5e-4,
        realtime_priority: int | None = None,
        holder: str = "the Z loop",
        lease=None,
        latency_slice_s: float | None = None,
        spread_over_cpus: bool = False,
    ) -> None:
        if controller is None:
            controller = ZController.default(LAB.zloop_period_s if period_s is None else period_s)
        self.rig = rig
        self.clock = rig.clock
        self._daq = rig.daq
        self._ai = rig.error_channel
        self._ao = rig.z_channel
        for name, chans, what in ((self._ai, "input_channels", "error_channel"),
                                  (self._ao, "output_channels", "z_channel")):
            available = list(getattr(self._daq, chans)())
            if name not in available:
                raise InputError(what, name, f"one of {available}")
        self._fit_controller(controller, period_s)
        self.controller = controller
        self.period_s = controller.period_s
        self._controller_lock = threading.Lock()
        self._pending_controller: ZController | None = None
        if filter_tau_s is not None:
            controller.set_filter_tau_s(filter_tau_s)
        if reference_v is not None:
            controller.set_reference_v(reference_v)
        if initial_output_v is None:
            initial_output_v = present_z_v(rig)
        controller.set_initial_output_v(initial_output_v)
        self.holder = holder
        self._halted_by_stop = False
        self._given_lease = lease
        self._own_lease = None
        self._history = _History(history_max_ticks)
        self._t0: float | None = None  # deadline grid origin
        self._k = 0  # index of the next deadline
        self._prev_start: float | None = None
        self._ticks = 0
        self._timing = _Timing(self.period_s)
        self._fault: str | None = None
        self._fault_info: dict | None = None
        self._saturation = _SaturationCount()
        self._t_first: float | None = None  # start of the first tick: origin of fault/saturation times
        self._task: Task | None = None  # the clock's handle of the registered tick
        self._stop_lock = threading.Lock()
        self._report: ZLoopReport | None = None
        self._halted = True  # no ticks since the last stop (or ever): stop() holds only once
        if gil_switch_interval_s is not None and not (0 < gil_switch_interval_s <= 0.1):
            raise InputError("gil_switch_interval_s", gil_switch_interval_s, "0 < interval <= 0.1 s, or None")
        self._switch_interval_s = gil_switch_interval_s
        self._saved_switch_interval_s: float | None = None
        if realtime_priority is not None and not (isinstance(realtime_priority, int) and 1 <= realtime_priority <= 99):
            raise InputError("realtime_priority", realtime_priority, "a whole number 1..99, or None")
        self._realtime_priority = realtime_priority
        if latency_slice_s is not None and not (1e-4 <= latency_slice_s <= 0.1):
            raise InputError("latency_slice_s", latency_slice_s, "0.1 ms <= slice <= 100 ms, or None")
        self._latency_slice_s = latency_slice_s
        self._spread_over_cpus = bool(spread_over_cpus)
        self._thread_priorities: list[str] = []  # what each of the loop's threads got (``_raise_priority``)

    # -- operator actions (any thread) ---------------------------------------------------
    def enable(self) -> None:
        """Close the loop (bumpless). Raises ``Cancelled`` once STOP has cancelled the
        lease it runs under (a job must not close it again behind the STOP's hold)."""
        held = self.lease
        with held.starting("closing the Z loop", undo=self.hold) if held is not None else contextlib.nullcontext():
            self.controller.enable()

    def hold(self) -> None:
        """Freeze the controller's contribution; the step still applies."""
        self.controller.hold()

    disable = hold

    def step_nm(self, dz_nm: float) -> float:
        """Add a Z step of ``dz_nm`` (positive: sample towards the tip) at the next tick;
        returns the total step in volts."""
        return self.controller.add_step_nm(dz_nm)

    def set_step_v(self, step_v: float) -> None:
        """Set the total operator step (DAQ volts) from the next tick."""
        self.controller.set_step_v(step_v)

    def set_reference_v(self, reference_v: float) -> None:
        """Change the reference the filtered error is held at (V), from the next tick."""
        self.controller.set_reference_v(reference_v)

    def _fit_controller(self, controller, period_s: float | None, running: bool = False) -> None:
        """The checks a controller passes before it runs this loop (at construction and
        at ``set_controller``): a ``ZController`` discretized for ``period_s`` (when
        given; ``running``: the loop's period, which stays); its output limits are
        narrowed to the DAQ's Z output range. InputError naming ``controller`` or
        ``period_s``."""
        if not isinstance(controller, ZController):
            raise InputError("controller", type(controller).__name__, "a ZController (from_pi / from_tf)")
        if period_s is not None and not math.isclose(period_s, controller.period_s, rel_tol=1e-12):
            if running:
                raise InputError("period_s", controller.period_s, f"the loop's period {period_s:g} s",
                                 "a new period needs a restart of the loop (Stop, then Start)")
            raise InputError("period_s", period_s, f"equal to the controller's period {controller.period_s} s",
                             "the controller was discretized for its own period")
        lo, hi = controller.output_limits_v
        rlo, rhi = self._daq.output_range_v(self._ao)
        if rlo > lo or rhi < hi:
            controller.set_output_limits_v(max(lo, rlo), min(hi, rhi))

    def set_controller(self, controller: ZController) -> None:
        """Replace the controller, bumplessly, e.g. new PI gains typed while the loop runs
        (any thread). Running: the new controller takes over at the next tick boundary
        (``ZController.take_over_from``: the step, hold state and last output carry over
        and its state is lined up so Z does not jump); stopped: at once. ``status()``
        reports the controller in effect. InputError (nothing changes) for anything but
        a ``ZController``, or one discretized for another period than the loop's
        (``period_s``: the deadline grid stays)."""
        self._fit_controller(controller, self.period_s, running=True)
        with self._controller_lock:
            if self.running:
                self._pending_controller = controller
                return
            self._pending_controller = None
            controller.take_over_from(self.controller)
            self.controller = controller

    def _switch_controller(self) -> None:
        """At a tick boundary (loop thread): put a controller from ``set_controller`` in effect."""
        with self._controller_lock:
            new, self._pending_controller = self._pending_controller, None
            if new is not None:
                new.take_over_from(self.controller)
                self.controller = new

    @property
    def z_resolution_nm(self) -> float:
        """Smallest Z move of the chain (thesis eq. 16), nm."""
        return z_resolution_nm()

    @property
    def running(self) -> bool:
        return self._task is not None and self._task.active

    @property
    def ticks(self) -> int:
        return self._ticks

    @property
    def fault(self) -> str | None:
        """Why the loop stopped on its own (an instrument error), else None."""
        return self._fault

    @property
    def fault_info(self) -> dict | None:
        """The fault as ``{"type", "message", "tick", "t_s"}``, else None."""
        return None if self._fault_info is None else dict(self._fault_info)

    def saturation(self) -> dict:
        """``{"ticks", "fraction", "first_s", "last_s", "longest_s"}``: ticks at an
        output limit so far (see the module docstring)."""
        return self._saturation.as_dict()

    def status(self) -> dict:
        """Everything a panel shows, cheap to poll: ``running``, ``ticks``, ``fault``
        (``fault_info``), ``saturation``, the timing ``health()``, ``controller`` (the
        settings of the controller IN EFFECT: kp, ki, num, den, filter, reference, ...)
        and ``controller_pending`` (a ``set_controller`` waiting for the next tick)."""
        return {"running": self.running, "ticks": self._ticks, "fault": self.fault_info,
                "saturation": self.saturation(), "health": self.health(),
                "controller": self.controller.settings(), "controller_pending": self._pending_controller is not None}

    # -- running --------------------------------------------------------------------------
    def start(self, enabled: bool = True) -> None:
        """Register the tick with the clock (first tick now) until ``stop()``;
        ``enabled`` closes the loop first (False keeps the controller as it is)."""
        if self.running:
            raise InputError("start", "running", "the loop is not already running")
        ownership = getattr(self.rig, "ownership", None)
        held = self.lease  # a job's, or the loop's own still held (a restart of a lent loop)
        # Through the lease's start gate: a procedure caught between STOP and its next
        # cancel check cannot start a loop that moves Z (``Lease.starting``).
        with held.starting("the Z loop", undo=self._cancel) if held is not None else contextlib.nullcontext():
            self._halted_by_stop = False
            if held is None and ownership is not None:
                self._own_lease = ownership.acquire(self.holder, ("z",), cancel=self._cancel)
            self._report = None
            try:
                self._start_ticks(enabled)
            except BaseException:
                if self._own_lease is not None:
                    self._own_lease.release()
                    self._own_lease = None
                raise
            if ownership is not None:
                ownership.loops.add(self)

    def _start_ticks(self, enabled: bool) -> None:
        """Register the tick with the clock (the engine part of ``start``; ownership is
        the caller's)."""
        self._halted = False
        if enabled:
            self.controller.enable()
        if self._t0 is None:
            self._anchor()
        assert self._t0 is not None  # set by _anchor
        self._thread_priorities = []
        self._task = self.clock.every(self.period_s, self._tick_guarded, start_s=self._t0 + self._k * self.period_s,
                                      name="zloop", thread_init=self._thread_init,
                                      spread=self._spread_over_cpus)

    def ensure_running(self) -> None:
        """``start`` unless running, keeping the controller's enabled/held state.
        Raises ``Cancelled`` after a STOP ended the loop (``Ownership.cancel_all``): a
        procedure must not restart it behind the operator's back; ``start`` may."""
        if self._halted_by_stop:
            raise Cancelled("the Z loop was stopped (STOP)")
        if not self.running:
            self.start(enabled=False)

    def stop(self, timeout_s: float = 5.0) -> ZLoopReport:
        """End the loop, hold the last Z, return the report. Safe from any thread and
        more than once (later calls return the same report). Waits up to ``timeout_s``
        for a tick in progress (an instrument call) to finish. Logs one summary line of
        the run's overruns when there were any."""
        self.halt(timeout_s)
        with self._stop_lock:
            if self._report is None:
                self._report = self.report()
            return self._report

    def halt(self, timeout_s: float = 5.0) -> None:
        """``stop()`` without building the report (copying a long history takes a few
        hundred ms after hours of ticks: STOP and the safe state must not wait for it);
        a later ``stop()`` or ``report()`` gives it. Safe from any thread, idempotent."""
        self._end_ticks(timeout_s)
        ownership = getattr(self.rig, "ownership", None)
        if ownership is not None:
            ownership.loops.discard(self)
        with self._stop_lock:
            if self._own_lease is not None:
                # Lent to a procedure that stops the loop to drive Z itself: Z stays its,
                # and a restart by that procedure runs under its lease.
                borrower = self._own_lease.borrower
                self.rig.ownership.hand_over(self._own_lease)
                self._own_lease = None
                if borrower is not None and self._given_lease is None:
                    self._given_lease = borrower

    def _end_ticks(self, timeout_s: float) -> None:
        """End the ticks (waiting up to ``timeout_s`` for one in progress) and hold the
        last Z once (the engine part of ``halt``; ownership is the caller's)."""
        task = self._task
        if task is not None:
            task.cancel(timeout_s)
        with self._stop_lock:
            if self._saved_switch_interval_s is not None:
                sys.setswitchinterval(self._saved_switch_interval_s)
                self._saved_switch_interval_s = None
            if not self._halted:
                self._halted = True
                self._hold_last_z()
                self._switch_controller()  # one applied just before the stop: in effect, held
                line = self._timing.final_line()
                if line is not None:
                    log.warning(line)
                self._t0 = None  # a restart starts a new deadline grid

    @property
    def lease(self):
        """The ownership lease the loop runs under (its own while running, or the one it
        was given), None when it holds nothing."""
        return self._given_lease if self._given_lease is not None else self._own_lease

    def run_under(self, lease) -> None:
        """Run under ``lease``, e.g. a procedure's, instead of taking ``"z"`` itself; None
        goes back to taking its own (at once when the loop is running, e.g. after the
        approach that engaged it ends: the loop then holds Z as ``holder``)."""
        self._given_lease = lease
        ownership = getattr(self.rig, "ownership", None)
        if lease is None and self.running and self._own_lease is None and ownership is not None:
            self._own_lease = ownership.acquire(self.holder, ("z",), cancel=self._cancel)

    def _cancel(self) -> None:
        """STOP from any thread: freeze the controller and end the ticks without waiting
        (the safe state's ``stop`` then waits for a tick in progress)."""
        self._halted_by_stop = True
        self.hold()
        self._cancel_ticks()

    def _cancel_ticks(self) -> None:
        """No further ticks, without waiting for one in progress (STOP's first move)."""
        task = self._task
        if task is not None:
            task.cancel(timeout_s=0.0)

    def run_for(self, duration_s: float) -> ZLoopReport:
        """Let ``duration_s`` of clock time pass with the loop running (started if it is
        not, keeping the controller's state): every deadline in [now, now + duration)
        ticks; the clock ends at now + duration. Can be called again to continue on the
        same deadline grid. Returns the report so far (the loop keeps control; call
        ``stop()`` to hold and finish). A fault of the loop is raised here. After
        ``stop()`` the controller is held: call ``enable()`` to close the loop again."""
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise InputError("duration_s", duration_s, "a finite number of seconds >= 0")
        t_end = self.clock.now() + duration_s
        self.ensure_running()
        self.clock.sleep_until(t_end)
        self._raise_fault()
        return self.report()

    def run_ticks(self, n_ticks: int) -> ZLoopReport:
        """Let exactly ``n_ticks`` more ticks run (the clock ends just after the last
        one's start, or after its I/O); returns the report so far."""
        target = self._ticks + int(n_ticks)
        self.ensure_running()
        while self._ticks < target and self.running:
            task = self._task
            due = task.next_due_s if task is not None else None
            if task is None or due is None:
                break  # the loop stopped (fault or stop from another thread)
            self.clock.sleep_until(due + 2 * DUE_TOLERANCE_S)
            if self._ticks < target and task.next_due_s == due:
                self.clock.sleep(1e-4)  # the tick runs in the loop's own thread: give it time
        self._raise_fault()
        return self.report()

    def next_tick_s(self) -> float | None:
        """Clock time the next tick is due (None when not running)."""
        task = self._task
        return task.next_due_s if task is not None else None

    def _raise_fault(self) -> None:
        task = self._task
        if task is not None and task.error is not None and isinstance(task.error, Exception):
            raise task.error

    def _anchor(self) -> None:
        self._t0 = self.clock.now()
        self._k = 0
        self._prev_start = None

    def _thread_init(self) -> None:
        """Run by the clock in the loop's own thread (a wall clock's), before the first
        tick: hand the GIL back fast and ask for real-time priority when configured."""
        if self._switch_interval_s is not None and self._saved_switch_interval_s is None:  # once: spread threads
            self._saved_switch_interval_s = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch_interval_s, self._saved_switch_interval_s))
        self._raise_priority()

    def _raise_priority(self) -> None:
        """Ask for this thread's priority and note what it got (``_thread_priority``)."""
        self._thread_priorities.append(self._priority_for_this_thread())  # the clock starts them one by one

    @property
    def _thread_priority(self) -> str:
        """What the ticks ran at: "caller" (a virtual clock's sleeps), else each thread's
        priority (joined with " / " where they differ) and, spread, how many CPUs."""
        if not self._thread_priorities:
            return "caller"
        text = " / ".join(dict.fromkeys(self._thread_priorities))
        task = self._task
        pinned = len(task.pinned_cpus) if task is not None else 0
        return f"{text}, woken on {pinned} CPUs" if pinned > 1 else text

    def _priority_for_this_thread(self) -> str:
        got = "normal"
        if self._latency_slice_s is not None and request_short_slice(self._latency_slice_s):
            got = f"normal, {self._latency_slice_s * 1e3:g} ms slice"
            if in_own_session():
                got += ", own session"
        if self._realtime_priority is None:
            return got
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._realtime_priority))
        except (AttributeError, OSError) as exc:  # not Linux, or not permitted
            log.info("Z loop: SCHED_FIFO %d refused (%s); running at normal priority", self._realtime_priority, exc)
            return got
        return f"SCHED_FIFO {self._realtime_priority}"

    def _tick_guarded(self, tick) -> None:
        try:
            self._tick(tick)
        except Exception as exc:
            self._record_fault(exc)
            info = self._fault_info or {}
            log.error("Z loop stopped by a fault at tick %d (t = %.3f s): %s", self._ticks, info.get("t_s", 0.0),
                      self._fault)
            self._hold_last_z()
            raise

    def _record_fault(self, exc: BaseException, what: str = "") -> None:
        """Keep the first fault: its text, and type/message/tick/time for the telemetry."""
        if self._fault is not None:
            return
        message = f"{what}{exc}"
        self._fault = f"{what}{type(exc).__name__}: {exc}"
        t_s = self.clock.now()
        self._fault_info = {"type": type(exc).__name__, "message": message, "tick": self._ticks,
                            "t_s": t_s - (t_s if self._t_first is None else self._t_first)}

    def _tick(self, tick) -> None:
        """One tick, due at ``tick.due_s`` (the clock calls it; ``tick.skipped``: the
        deadlines the clock skips after it because it started more than a period late)."""
        period = self.period_s
        deadline = tick.due_s
        t_start = self.clock.now()
        jitter = t_start - deadline
        if self._pending_controller is not None:
            self._switch_controller()
        c0 = time.perf_counter()
        error_v = float(self._daq.read(self._ai))
        res = self.controller.tick(error_v)
        t_write = self.clock.now()
        self._daq.write(self._ao, res.output_v)
        compute = time.perf_counter() - c0
        overrun = jitter > period
        if self._t_first is None:
            self._t_first = t_start
        self._saturation.add(t_start - self._t_first, bool(res.saturated), period)
        actual_period = math.nan if self._prev_start is None else t_start - self._prev_start
        # Formatted only when a line is due (at most one per OVERRUN_LOG_INTERVAL_S).
        line = self._timing.add(t_start, actual_period, jitter, compute, overrun, tick.skipped)
        if line is not None:
            log.warning(line)
        self._history.append((
            t_start, deadline, error_v, res.filtered_error_v, res.control_v, res.step_v, res.output_v,
            actual_period, jitter, compute, t_write, overrun, res.saturated, res.enabled,
        ))
        self._prev_start = t_start
        self._k = tick.index + 1 + tick.skipped
        self._ticks += 1

    def _hold_last_z(self) -> None:
        self.controller.hold()
        try:
            self._daq.write(self._ao, self.controller.last_output_v)
        except Exception as exc:  # noqa: BLE001 - the report carries it
            self._record_fault(exc, "hold failed: ")

    # -- what happened ----------------------------------------------------------------
    def history(self, last_n: int | None = None) -> dict[str, np.ndarray]:
        """Copies of the per-tick arrays (``HISTORY_FIELDS``) for strip charts and files;
        ``last_n`` limits them to the newest ticks (cheap to poll from a GUI timer)."""
        if last_n is not None and not (int(last_n) == last_n and last_n >= 0):
            raise InputError("last_n", last_n, "a whole number >= 0, or None")
        return self._history.copy(last_n=last_n)

    def health(self) -> dict:
        """Timing health, cheap to poll however long the run (times in s unless ``_ms``).

        Over the whole run (running figures, updated tick by tick): ``ticks``,
        ``period_mean_s``, ``period_max_error_ms`` (largest |start-to-start period -
        nominal period|), ``jitter_max_s`` (start - deadline), ``overruns``,
        ``missed_ticks`` (deadlines skipped), ``compute_mean_s``, ``compute_max_s``
        (read + controller + write), ``last_overrun_s`` (start of the latest overrun, s
        since the loop's first tick; None without one).
        Over the newest ``HEALTH_WINDOW_TICKS`` ticks: ``period_p99_s``,
        ``period_p99_error_ms``, ``jitter_p50_s``, ``jitter_p99_s``.
        Over the last ``OVERRUN_RECENT_S`` of clock time: ``overruns_recent``.
        Also ``thread_priority``, ``fault`` (``fault_info``) and ``saturation``.
        NaN where there is no tick (or no period) yet."""
        running = self._timing.as_dict(self.clock.now())
        spread = _spread(self._history.copy(("period_s", "jitter_s"), last_n=HEALTH_WINDOW_TICKS), self.period_s)
        return {
            "ticks": running["ticks"],
            "period_mean_s": running["period_mean_s"],
            "period_p99_s": spread["period_p99_s"],
            "period_p99_error_ms": spread["period_p99_error_ms"],
            "period_max_error_ms": running["period_max_error_ms"],
            "jitter_p50_s": spread["jitter_p50_s"],
            "jitter_p99_s": spread["jitter_p99_s"],
            "jitter_max_s": running["jitter_max_s"],
            "overruns": running["overruns"],
            "missed_ticks": running["missed_ticks"],
            "overruns_recent": running["overruns_recent"],
            "last_overrun_s": running["last_overrun_s"],
            "compute_mean_s": running["compute_mean_s"],
            "compute_max_s": running["compute_max_s"],
            "thread_priority": self._thread_priority,
            "fault": self.fault_info,
            "saturation": self.saturation(),
        }

    def report(self) -> ZLoopReport:
        """Report of everything recorded so far: percentiles over the whole history kept,
        counts, means and maxima over the whole run (``ZLoopReport``)."""
        h = self._history.copy(("t_s", "period_s", "jitter_s", "error_v", "filtered_error_v", "output_v",
                                "saturated"))
        running = self._timing.as_dict(self.clock.now())
        spread = _spread(h, self.period_s)
        out = h["output_v"]
        return ZLoopReport(
            ticks=self._ticks,
            duration_s=float(h["t_s"][-1] - h["t_s"][0] + self.period_s) if out.size else 0.0,
            period_mean_s=running["period_mean_s"],
            period_p99_s=spread["period_p99_s"],
            period_p99_error_ms=spread["period_p99_error_ms"],
            period_max_error_ms=running["period_max_error_ms"],
            jitter_p50_s=spread["jitter_p50_s"],
            jitter_p99_s=spread["jitter_p99_s"],
            jitter_max_s=running["jitter_max_s"],
            overruns=running["overruns"],
            missed_ticks=running["missed_ticks"],
            compute_mean_s=running["compute_mean_s"],
            compute_max_s=running["compute_max_s"],
            error_rms_v=rms(h["error_v"]),
            filtered_error_rms_v=rms(h["filtered_error_v"]),
            z_travel_nm=float((out.max() - out.min()) * self.controller.nm_per_v) if out.size else 0.0,
            last_output_v=self.controller.last_output_v,
            saturated_ticks=int(np.count_nonzero(h["saturated"])),
            fault=self._fault,
            fault_info=self.fault_info,
            saturation=self.saturation(),
            settings={**self.controller.settings(), "z_resolution_nm": z_resolution_nm(),
                      "error_channel": self._ai, "z_channel": self._ao},
        )
