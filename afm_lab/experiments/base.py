"""Procedure framework shared by every experiment (tune, calibrate, approach, ...).

A procedure takes a rig (any backend), reports progress as ``progress(fraction, status)``,
can be cancelled cooperatively (a ``threading.Event``) at any point, writes its results
into one run file and returns a result object. The GUI, the CLI and the demo all run the
same ``Procedure.run``.

Ownership. A procedure holds the instruments it uses (``resources``) for the whole run,
as ``"the <name>"``: ``run`` acquires them before anything is sent and refuses at once
with ``InstrumentBusy`` naming the holder when another job has one. A Z loop handed in
(``run(zloop=...)``) that is running is borrowed from its holder; one that is not runs
under the procedure's own lease.

Writing as it goes. A procedure writes each measurement into the run file as soon as it
is made (``Context.add_record``, ``Context.rows(...).add``, ``Context.update_settings``;
no-ops without a run file), so a killed process loses at most the item in progress: the
run file's journal (``afm_lab.runfile``) keeps every item written, and ``afm-lab runs
recover`` turns what is left into a run file marked ``interrupted``. ``write_results``
at the end only adds what is not written yet (summary results, tables computed at the
end).

Safe state. If a procedure is cancelled or fails, ``experiments.safety.make_safe`` puts
the rig in its safe state (``safe_state``: ``hold`` is the thesis's shutdown order,
section 3.3.3: Z loop stopped holding Z, drive off, digitizer aborted; ``withdraw``, the
default, then retracts Z and backs the positioner off). The run file is still finalized
(so it is valid), with ``status`` = ``"cancelled"`` or ``"failed"`` in its ``procedure``
result.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, ClassVar, Callable, Iterator

from afm_lab import interrupts
from afm_lab.errors import Cancelled, InputError
from afm_lab.experiments.safety import check_safe_state, make_safe

ProgressFn = Callable[[float, str], None]

log = logging.getLogger("afm_lab.experiments")

STATUS_COMPLETED = "completed"
STATUS_CANCELLED = "cancelled"
STATUS_FAILED = "failed"


class Progress:
    """Progress of one procedure: forwards ``(fraction, status)`` to a callback and
    estimates the time remaining.

    ``remaining_s()`` is the procedure's own estimate when its last report gave one
    (``remaining_s=``, from a time model of its work), else an extrapolation of the wall
    time spent over the fraction done, taken at the last report. Either counts down
    between reports, and turns into None ("estimating") once it has run out, so a long
    step without reports never shows a frozen number.

    ``sub(start, stop)`` returns a child whose 0..1 maps onto ``start..stop`` of this one,
    so the demo can give each procedure its share of the bar (a child's own estimate
    covers the child only and is not passed up).
    """

    def __init__(self, callback: ProgressFn | None = None, start: float = 0.0, stop: float = 1.0,
                 parent: "Progress | None" = None, time_fn: Callable[[], float] = time.perf_counter) -> None:
        self._callback = callback
        self._start = float(start)
        self._stop = float(stop)
        self._parent = parent
        self._time_fn = time_fn
        self._t0 = time_fn()
        self.fraction = 0.0
        self.status = ""
        # (estimate in wall s, wall time it was made, from the procedure's model): one
        # tuple, replaced whole, so a GUI thread reading it sees a consistent pair.
        self._estimate: tuple[float, float, bool] | None = None

    def __call__(self, fraction: float, status: str = "", remaining_s: float | None = None) -> None:
        fraction = min(max(float(fraction), 0.0), 1.0)
        now = self._time_fn()
        self.fraction = fraction
        self.status = status
        if remaining_s is not None:
            self._estimate = (max(0.0, float(remaining_s)), now, True)
        elif fraction > 1e-6:
            self._estimate = ((now - self._t0) * (1.0 - fraction) / fraction, now, False)
        else:
            self._estimate = None
        overall = self._start + (self._stop - self._start) * fraction
        if self._parent is not None:
            self._parent(overall, status)
        elif self._callback is not None:
            self._callback(overall, status)

    def sub(self, start: float, stop: float) -> "Progress":
        """A child progress covering ``start..stop`` (fractions of this one)."""
        return Progress(None, start, stop, parent=self, time_fn=self._time_fn)

    def elapsed_s(self) -> float:
        """Wall seconds since this progress was created."""
        return self._time_fn() - self._t0

    def remaining_s(self) -> float | None:
        """Estimated wall seconds left, counted down since the last report (see the class
        docstring); None before any progress and once the estimate has run out."""
        est = self._estimate
        if est is None:
            return None
        if est[0] == 0.0:
            return 0.0
        left = est[0] - (self._time_fn() - est[1])
        return left if left > 0.0 else None

    @property
    def modelled(self) -> bool:
        """True when the last estimate came from the procedure's own time model."""
        est = self._estimate
        return est is not None and est[2]


def as_progress(progress: ProgressFn | Progress | None) -> Progress:
    """Wrap a plain callback (or None) into a ``Progress``."""
    if isinstance(progress, Progress):
        return progress
    return Progress(progress)


class Context:
    """What a running procedure uses besides the rig: progress, cancel, the run file.

    ``check()`` raises ``Cancelled`` when the cancel event is set, and ``KeyboardInterrupt``
    when a Ctrl-C was recorded (``afm_lab.interrupts``: one Python swallowed still stops
    the run); ``sleep(dt_s)`` waits on the rig's clock in small slices, checking for
    cancel (a running Z loop ticks meanwhile, whichever the clock: ``afm_lab.clock``).
    """

    def __init__(self, rig, progress: Progress, cancel: threading.Event, writer, leases: list | None = None) -> None:
        self.rig = rig
        self.progress = progress
        self.cancel = cancel
        self.writer = writer
        self.clock = rig.clock
        self.leases = list(leases or [])
        self._row_tables: list[RowTable] = []

    # -- writing as it goes (no-ops without a run file) --
    def add_record(self, name: str, record, meta: dict | None = None) -> None:
        """Write one record into the run file now (``RunWriter.add_record``)."""
        if self.writer is not None:
            self.writer.add_record(name, record, meta=meta)

    def update_settings(self, **sections: Any) -> None:
        """Update settings sections in the run file now (``RunWriter.update_settings``)."""
        if self.writer is not None:
            self.writer.update_settings(**sections)

    def rows(self, table: str, units: dict | None = None, batch_s: float = 0.0) -> "RowTable":
        """A table the procedure appends to row by row (see ``RowTable``)."""
        t = RowTable(self.writer, table, units, batch_s)
        self._row_tables.append(t)
        return t

    def flush_rows(self) -> None:
        """Write the rows still held by every ``RowTable`` (the framework calls it when
        ``execute`` ends, however it ends)."""
        for t in self._row_tables:
            t.flush()

    def lease(self, resource: str):
        """The procedure's lease holding ``resource`` (for a Z loop it runs itself);
        InputError when the procedure does not hold it."""
        for lease in self.leases:
            if resource in lease.resources:
                return lease
        raise InputError("resource", resource, "one the procedure holds (Procedure.resources)")

    @contextlib.contextmanager
    def starting(self, resource: str, action: str) -> Iterator[None]:
        """Start ``action`` (one instrument call in the ``with`` block) on ``resource``
        inside the rig's start gate (``Lease.starting``): raises ``Cancelled`` when STOP
        or the operator has stopped the procedure, so nothing is started after a STOP;
        InputError when the procedure does not hold ``resource``."""
        with self.lease(resource).starting(action):
            self.check()
            yield

    def check(self) -> None:
        """Raise ``Cancelled`` if the operator asked to stop, ``KeyboardInterrupt`` if a
        Ctrl-C was recorded (``afm_lab.interrupts.check``)."""
        interrupts.check()
        if self.cancel.is_set():
            raise Cancelled("cancelled by the operator")

    def report(self, fraction: float, status: str = "", remaining_s: float | None = None) -> None:
        """Report progress, then check for cancel (so every report is a cancel point).
        ``remaining_s``: the procedure's own estimate of the wall seconds left (from a
        model of its work); without it the time left is extrapolated from ``fraction``."""
        if status and status != self.progress.status:  # a new step, not every point
            log.debug("%s (%.0f %%)", status, 100.0 * fraction)
        self.progress(fraction, status, remaining_s)
        self.check()

    def sleep(self, dt_s: float, slice_s: float = 0.05) -> None:
        """Wait ``dt_s`` seconds of rig time, checking for cancel every ``slice_s``."""
        t_end = self.clock.now() + dt_s
        while True:
            self.check()
            now = self.clock.now()
            if now >= t_end:
                return
            self.clock.sleep_until(min(t_end, now + slice_s))


class RowTable:
    """Rows of one run-file table written while the procedure runs.

    ``add(row)`` (a dict column -> value) appends the row with ``RunWriter.append_rows``,
    at once when ``batch_s`` is 0, else when ``batch_s`` wall seconds have passed since
    the last write (an append costs 2-6 ms, mostly the journal's fsync:
    ``benchmarks/bench_runfile.py``; short steps batch them); ``flush()`` writes what is held. Without a run file nothing is
    written.
    """

    def __init__(self, writer, table: str, units: dict | None = None, batch_s: float = 0.0,
                 time_fn: Callable[[], float] = time.perf_counter) -> None:
        self.writer = writer
        self.table = table
        self.units = dict(units or {})
        self.batch_s = float(batch_s)
        self._time_fn = time_fn
        self._held: list[dict] = []
        self._last = time_fn()
        self.n_written = 0

    def add(self, row: dict) -> None:
        """Append one row (written now or with the next batch)."""
        if self.writer is None:
            return
        self._held.append(dict(row))
        if self.batch_s <= 0 or self._time_fn() - self._last >= self.batch_s:
            self.flush()

    def flush(self) -> None:
        """Write the rows held (no-op when none are, or the run file is closed)."""
        if not self._held or self.writer is None or not self.writer.is_open:
            return
        rows, self._held = self._held, []
        self.writer.append_rows(self.table, rows, units=self.units)
        self.n_written += len(rows)
        self._last = self._time_fn()


@dataclass
class ProcedureResult:
    """Common part of every procedure's result.

    ``status`` is ``"completed"``, ``"cancelled"`` or ``"failed"``; ``run_path`` is the run
    file written (None when no run directory was given); ``safe_state`` says what
    ``make_safe`` did when the procedure did not complete.
    """

    status: str = STATUS_COMPLETED
    run_path: str | None = None
    elapsed_s: float = 0.0
    rig_time_s: float = 0.0
    message: str = ""
    safe_state: dict = field(default_factory=dict)

    @property
    def completed(self) -> bool:
        return self.status == STATUS_COMPLETED

    #: Fields holding measured arrays, left out of ``summary()`` (the run file keeps them).
    ARRAY_FIELDS: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict:
        """JSON-able dict of the result (numpy arrays are left to ``to_jsonable``)."""
        return asdict(self)

    def summary(self) -> dict:
        """The scalar results (no measured arrays), for JSON output and the report."""
        d = self.to_dict()
        for k in self.ARRAY_FIELDS:
            d.pop(k, None)
        return d


def params_dict(params: Any) -> dict:
    """Settings snapshot of a parameter dataclass."""
    if is_dataclass(params):
        return {f.name: getattr(params, f.name) for f in fields(params)}
    return dict(params or {})


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


class Procedure:
    """Base class: subclasses set ``name`` and implement ``execute(ctx) -> result``.

    ``run(rig, progress=None, cancel=None, run_path=None, zloop=None)`` validates the
    parameters (``InputError`` before anything touches an instrument), opens the run file,
    runs ``execute``, and on cancel or failure puts the rig in the safe state; the run file
    is finalized in every case. Cancel returns a result with ``status="cancelled"``;
    other errors are re-raised after the run file is closed. A Ctrl-C
    (``KeyboardInterrupt``) is re-raised carrying ``afm_lab.interrupts.InterruptDetails``
    (safe state, run file, partial result) for the one line the CLI prints.

    One run file for several procedures (the approach before a frequency response): the
    caller opens the ``RunWriter`` and hands it in as ``writer`` (instead of ``run_path``);
    ``keep_open=True`` leaves it open when the procedure completes, for the next one (its
    settings go under the section named after the procedure, its framework result under
    ``<name>_procedure``). A procedure that does not complete finalizes it in any case.
    """

    name = "procedure"
    #: The rig resources the procedure holds while it runs (``instruments.ownership``).
    resources: ClassVar[tuple[str, ...]] = ("generator", "digitizer", "z")

    @property
    def holder(self) -> str:
        """How ownership messages name this procedure (``"the approach"``)."""
        return f"the {self.name}"

    def __init__(self, params) -> None:
        self.params = params
        self.zloop = None  # set by procedures that own or use a Z loop

    # -- to implement --
    def validate(self, rig) -> None:
        """Check parameters against the rig's limits; raise InputError/LimitExceeded."""

    def execute(self, ctx: Context) -> ProcedureResult:  # pragma: no cover - abstract
        raise NotImplementedError

    def partial_result(self) -> ProcedureResult:
        """Result object to return when cancelled (subclasses return what they have)."""
        return ProcedureResult()

    def write_results(self, writer, result: ProcedureResult) -> None:
        """Write what ``execute`` has not written yet of ``result`` (complete or partial:
        summary results, tables computed at the end) into the run file; called on
        success, cancel and failure alike, after the rows held are flushed."""

    # -- framework --
    def settings(self, rig) -> dict:
        """Settings snapshot written into the run file."""
        snap = {"procedure": self.name, "params": params_dict(self.params), "backend": getattr(rig, "backend", "")}
        plant = getattr(rig, "plant", None)
        cfg = getattr(plant, "config", None)
        if cfg is not None and hasattr(cfg, "as_dict"):
            snap["plant"] = cfg.as_dict()
        elif cfg is not None and is_dataclass(cfg):
            try:
                snap["plant"] = _jsonable_dataclass(cfg)
            except Exception:  # noqa: BLE001 - best effort snapshot
                pass
        return snap

    def _take_resources(self, rig, zloop, cancel: threading.Event) -> list:
        """Leases for ``resources`` (borrowing a running ``zloop``'s), all or none."""
        wanted = [r for r in self.resources if r != "positioner" or getattr(rig, "positioner", None) is not None]
        leases: list = []
        try:
            if "z" in wanted and zloop is not None and zloop.lease is not None:
                leases.append(rig.ownership.borrow(zloop.lease, self.holder, cancel=cancel.set))
                wanted.remove("z")
            if wanted:
                leases.append(rig.ownership.acquire(self.holder, wanted, cancel=cancel.set))
        except BaseException:
            for lease in reversed(leases):
                lease.release()
            raise
        if zloop is not None and zloop.lease is None and "z" in self.resources:
            zloop.run_under(next(le for le in leases if "z" in le.resources))
        return leases

    def run(self, rig, progress: ProgressFn | Progress | None = None, cancel: threading.Event | None = None,
            run_path: str | Path | None = None, zloop=None, safe_state: str | None = None, writer=None,
            keep_open: bool = False) -> ProcedureResult:
        """Run the procedure on ``rig``; see the class docstring. ``safe_state``
        (``hold`` | ``withdraw``, default the rig's) is what a cancel or a failure leaves;
        ``writer``/``keep_open``: a run file shared with the procedure after this one."""
        log.info("%s: start on the %s rig, %s", self.name, getattr(rig, "backend", "?"), self.params)
        if safe_state is not None:
            check_safe_state(safe_state)
        self.validate(rig)
        log.info("%s: parameters valid", self.name)
        if zloop is not None:
            self.zloop = zloop
        cancel = cancel if cancel is not None else threading.Event()
        leases = self._take_resources(rig, zloop, cancel)
        try:
            return self._run_holding(rig, progress, cancel, run_path, safe_state, leases, writer, keep_open)
        finally:
            for lease in reversed(leases):
                lease.release()
            for loop in {id(x): x for x in (zloop, self.zloop) if x is not None}.values():
                loop.run_under(None)  # a loop left running (engaged) now holds Z itself

    def open_writer(self, rig, run_path: str | Path):
        """A ``RunWriter`` at ``run_path`` with this procedure's note and settings (what
        ``run`` opens; a caller opens it itself to share it: ``run(writer=...)``)."""
        from afm_lab.runfile import RunWriter  # runfile sits below experiments

        return RunWriter(run_path, note=f"afm_lab {self.name}", settings=self.settings(rig))

    def _run_holding(self, rig, progress, cancel: threading.Event, run_path, safe_state, leases,
                     writer=None, keep_open: bool = False) -> ProcedureResult:
        prog = as_progress(progress)
        if writer is not None:  # shared: an earlier phase's settings under its name, the last one's on top
            settings = self.settings(rig)
            writer.update_settings(**({self.name: settings} if keep_open else settings))
            log.info("%s: writing into the run file %s", self.name, writer.path)
        elif run_path:
            writer = self.open_writer(rig, run_path)
            log.info("%s: writing the run file %s", self.name, run_path)
        ctx = Context(rig, prog, cancel, writer, leases)
        t0 = time.perf_counter()
        rig_t0 = rig.clock.now()
        status, message = STATUS_COMPLETED, ""
        error: BaseException | None = None
        safe: dict = {}
        try:
            log.info("%s: executing", self.name)
            result = self.execute(ctx)
        except Cancelled as exc:
            safe = make_safe(rig, self.zloop, safe_state)
            result = self.partial_result()
            status, message = STATUS_CANCELLED, str(exc)
        except KeyboardInterrupt as exc:  # Ctrl-C in the CLI: safe, file kept, then re-raised with details
            safe = make_safe(rig, self.zloop, safe_state)
            result = self.partial_result()
            status, message, error = STATUS_CANCELLED, "interrupted (Ctrl-C)", exc
        except Exception as exc:
            safe = make_safe(rig, self.zloop, safe_state)
            result = self.partial_result()
            if ctx.cancel.is_set():
                # The stop came first: STOP aborts the instruments at once, so the call in
                # progress (a fetch, a wait) fails; that is the cancellation, not a fault.
                status, message = STATUS_CANCELLED, f"cancelled by the operator (then {type(exc).__name__}: {exc})"
            else:
                status, message, error = STATUS_FAILED, f"{type(exc).__name__}: {exc}", exc
        if writer is not None and writer.is_open:
            try:
                ctx.flush_rows()
            except Exception as exc:  # noqa: BLE001 - reported with the result below
                log.warning("%s: rows not all written: %s", self.name, exc)
                message = message or f"rows not all written: {exc}"
        result.status = status
        result.message = message or result.message
        result.safe_state = safe
        result.elapsed_s = time.perf_counter() - t0
        result.rig_time_s = rig.clock.now() - rig_t0
        if status == STATUS_COMPLETED:
            log.info("%s: completed in %.3g s (rig time %.3g s)", self.name, result.elapsed_s, result.rig_time_s)
        elif isinstance(error, KeyboardInterrupt):  # the CLI says it in its one line
            log.info("%s: %s (%s); rig made safe: %s", self.name, status, message, safe)
        else:
            log.warning("%s: %s (%s); rig made safe: %s", self.name, status, message, safe)
        leave_open = keep_open and status == STATUS_COMPLETED
        if writer is not None:
            try:
                try:
                    self.write_results(writer, result)
                except Exception as exc:  # noqa: BLE001 - a partial result may not write fully
                    if status == STATUS_COMPLETED:
                        raise
                    result.message += f" (partial results not all written: {exc})"
                info = {"name": self.name, "status": status, "message": result.message, "safe_state": safe,
                        "elapsed_s": result.elapsed_s, "rig_time_s": result.rig_time_s, "finished_utc": _utc_now()}
                if error is not None:
                    info["traceback"] = "".join(traceback.format_exception(error))[-4000:]
                writer.add_result(f"{self.name}_procedure" if leave_open else "procedure", info)
                if not leave_open:
                    writer.finalize()
                    result.run_path = str(writer.path)
                    log.info("%s: run file written: %s", self.name, result.run_path)
            except BaseException as exc:
                if writer.is_open:
                    # keep what was measured: the .part and its journal stay for `afm-lab runs recover`
                    writer.keep_partial_on_abort = True
                    writer.abort()
                if isinstance(error, KeyboardInterrupt):
                    interrupts.attach(error, interrupts.InterruptDetails(safe, str(writer.tmp_path), result))
                    if exc is not error:
                        raise error from exc
                raise
        if isinstance(error, KeyboardInterrupt):
            interrupts.attach(error, interrupts.InterruptDetails(safe, result.run_path, result))
        if error is not None:
            raise error
        if status == STATUS_COMPLETED:
            prog(1.0, f"{self.name} done")
        return result


def _jsonable_dataclass(obj) -> dict:
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if is_dataclass(v):
            v = _jsonable_dataclass(v)
        elif isinstance(v, (tuple, list)):
            v = list(v)
        elif not isinstance(v, (int, float, str, bool, type(None), dict)):
            v = repr(v)
        out[f.name] = v
    return out


def require(cond: bool, field_name: str, value: Any, limit: str) -> None:
    """Raise ``InputError(field_name, value, limit)`` unless ``cond``."""
    if not cond:
        raise InputError(field_name, value, limit)
