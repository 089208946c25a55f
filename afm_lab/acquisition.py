"""Digitizer records: configure, initiate, poll, fetch in chunks, with progress and cancel.

This replaces the thesis's "Acquisition" program (section 3.3.3.3): it works against any
``Digitizer`` backend (sim, ni, visa). ``acquire_record`` runs in the calling thread;
``Acquisition`` runs it on a worker thread and exposes progress, cancel and the result.
``acquire_to_run`` stores the record (complete or partial) in a ``RunWriter``.

If a fetch times out or fails part way, ``PartialAcquisition`` is raised: it carries the
samples fetched so far as a ``Record`` (``meta["partial"] = True``) and the original error
as ``__cause__``. Cancelling raises ``AcquisitionCancelled`` (a ``Cancelled``) with the
partial record as well. Either way the digitizer is aborted.
"""

from __future__ import annotations

import datetime as _dt
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from afm_lab.config.limits import SCOPE_5122
from afm_lab.config.params import param
from afm_lab.errors import Cancelled, InputError, InstrumentError, InstrumentTimeout, LimitExceeded
from afm_lab.instruments.base import TRIGGER_MODES, Digitizer, Record

#: Samples per fetch call: 2^18 keeps each chunk ~2 MB and gives ~16 progress steps for a
#: full 4 M-sample record.
DEFAULT_CHUNK_SAMPLES = 1 << 18
#: Extra time allowed for the record to complete, beyond its own duration.
DEFAULT_TIMEOUT_S = 5.0

ProgressFn = Callable[[float, str], None]


@dataclass(frozen=True)
class AcquisitionSettings:
    """One acquisition request as the Acquisition panel's entries describe it
    (``afm_lab.config.params``: defaults, units, tooltips). The limits are the digitizer's
    and ``validate_request`` checks them against the connected card."""

    sample_rate_hz: float = param(SCOPE_5122.default_sample_rate_hz, unit="S/s", label="Sample rate",
                                  help="digitizer sample rate")
    record_samples: int = param(1_000_000, unit="samples", label="Record length",
                                help="record length (1 M samples: 40 ms at 25 MS/s; the card takes up to 4 M)",
                                min=1)
    vertical_range_vpp: float = param(10.0, unit="Vpp", label="Vertical range",
                                      help="input range, peak to peak (one of the digitizer's ranges)")
    trigger: str = param("immediate", unit="", label="Trigger", choices=TRIGGER_MODES,
                         help="immediate, or a software reference trigger (section 3.3.3.3)")


@dataclass(frozen=True)
class RecordAnalysisSettings:
    """How a record is shown analysed: the drive frequency and the band-pass width
    (``afm_lab.analysis``), each estimated or derived when unset."""

    freq_hz: float | None = param(None, unit="Hz", label="Drive f", kind="float", help="drive frequency", min=0,
                                  min_inclusive=False, none_means="estimated from the spectrum")
    bandwidth_hz: float | None = param(None, unit="Hz", label="Bandwidth", kind="float", help="band-pass width",
                                       min=0, min_inclusive=False, none_means="20 % of f")


class PartialAcquisition(InstrumentError):
    """A fetch failed or timed out part way; ``record`` holds what was fetched."""

    def __init__(self, message: str, record: Record, requested_samples: int) -> None:
        super().__init__(message)
        self.record = record
        self.requested_samples = requested_samples

    @property
    def fetched_samples(self) -> int:
        return self.record.n_samples


class AcquisitionCancelled(Cancelled):
    """The operator cancelled the acquisition; ``record`` holds what was fetched."""

    def __init__(self, message: str, record: Record, requested_samples: int) -> None:
        super().__init__(message)
        self.record = record
        self.requested_samples = requested_samples


def validate_request(digitizer: Digitizer, sample_rate_hz: float, record_samples: int,
                     vertical_range_vpp: float, trigger: str, chunk_samples: int, timeout_s: float) -> None:
    """Check an acquisition request against the digitizer's limits (queries only).

    Raises LimitExceeded / InputError naming the field; nothing is configured.
    """
    max_rate = float(digitizer.max_sample_rate_hz())
    if not (isinstance(sample_rate_hz, (int, float)) and math.isfinite(sample_rate_hz) and 0 < sample_rate_hz <= max_rate):
        raise LimitExceeded("sample_rate_hz", sample_rate_hz, f"0 < rate <= {max_rate:g} Hz")
    max_n = int(digitizer.max_record_samples())
    if isinstance(record_samples, bool) or not isinstance(record_samples, (int, np.integer)) or not 0 < record_samples <= max_n:
        raise LimitExceeded("record_samples", record_samples, f"an integer 1..{max_n}")
    ranges = tuple(float(r) for r in digitizer.vertical_ranges_vpp())
    if not any(math.isclose(float(vertical_range_vpp), r, rel_tol=1e-9) for r in ranges):
        raise LimitExceeded("vertical_range_vpp", vertical_range_vpp, f"one of {ranges} Vpp")
    if trigger not in TRIGGER_MODES:
        raise InputError("trigger", trigger, f"one of {TRIGGER_MODES}")
    if isinstance(chunk_samples, bool) or not isinstance(chunk_samples, (int, np.integer)) or chunk_samples <= 0:
        raise InputError("chunk_samples", chunk_samples, "a positive integer")
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise InputError("timeout_s", timeout_s, "> 0 s")


def _build_record(digitizer: Digitizer, chunks: list[np.ndarray], sample_rate_hz: float,
                  vertical_range_vpp: float, meta: dict) -> Record:
    volts = np.concatenate(chunks) if chunks else np.zeros(0)
    try:
        info = digitizer.record_info()
        t0_s, channel = float(info.t0_s), str(info.channel)
        rate = float(info.sample_rate_hz) or sample_rate_hz
        vrange = float(info.vertical_range_vpp) or vertical_range_vpp
    except Exception:  # noqa: BLE001 - the time base is best effort after a failure
        t0_s, channel, rate, vrange = 0.0, "0", sample_rate_hz, vertical_range_vpp
    return Record(volts=volts, sample_rate_hz=rate, t0_s=t0_s, vertical_range_vpp=vrange,
                  channel=channel, meta=meta)


def acquire_record(digitizer: Digitizer, sample_rate_hz: float = SCOPE_5122.default_sample_rate_hz,
                   record_samples: int = SCOPE_5122.max_record_samples, vertical_range_vpp: float = 1.0,
                   trigger: str = "immediate", chunk_samples: int = DEFAULT_CHUNK_SAMPLES,
                   progress: ProgressFn | None = None, cancel: threading.Event | Callable[[], bool] | None = None,
                   timeout_s: float = DEFAULT_TIMEOUT_S, clock=None, channel: str = "0",
                   offset_v: float = 0.0, wait_for_complete: bool = True, poll_interval_s: float = 1e-3) -> Record:
    """Acquire one record: validate, configure, initiate, poll until complete, fetch in chunks.

    Units: ``sample_rate_hz`` Hz, ``vertical_range_vpp`` volts peak-to-peak, ``timeout_s``
    seconds (per fetch, and beyond the record's own duration while polling). ``clock``
    (a ``Clock``, e.g. the rig's ``VirtualClock``) paces polling; wall time if None.
    ``progress(fraction_of_samples_fetched, status)`` is called after each chunk;
    ``cancel`` is an Event or a callable returning True to stop.

    Raises LimitExceeded/InputError before touching the digitizer; PartialAcquisition when
    the record does not complete or a fetch fails (with the samples fetched so far);
    AcquisitionCancelled when cancelled.
    """
    validate_request(digitizer, sample_rate_hz, record_samples, vertical_range_vpp, trigger, chunk_samples, timeout_s)
    record_samples = int(record_samples)
    is_cancelled = _cancel_check(cancel)
    report = progress or (lambda fraction, status="": None)
    meta = {
        "requested_sample_rate_hz": float(sample_rate_hz),
        "requested_samples": record_samples,
        # the vertical offset places the digitizer's code grid (run files store codes)
        "offset_v": float(offset_v),
        "trigger": trigger,
        "digitizer": str(getattr(digitizer, "resource", "")),
        "chunk_samples": int(chunk_samples),
        "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(),
        "partial": False,
    }
    chunks: list[np.ndarray] = []
    fetched = 0

    def fail(exc_type, message: str, cause: BaseException | None):
        _safe_abort(digitizer)
        meta["partial"] = True
        meta["error"] = message
        rec = _build_record(digitizer, chunks, sample_rate_hz, vertical_range_vpp, meta)
        err = exc_type(message, rec, record_samples)
        if cause is not None:
            raise err from cause
        raise err

    try:
        digitizer.configure_vertical(float(vertical_range_vpp), offset_v=offset_v, channel=channel)
        digitizer.configure_horizontal(float(sample_rate_hz), record_samples)
        digitizer.configure_trigger(trigger)
        digitizer.initiate()
        if trigger == "software":
            digitizer.send_software_trigger()
        report(0.0, "acquiring")

        if wait_for_complete:
            now = clock.now if clock is not None else time.perf_counter
            sleep = clock.sleep if clock is not None else time.sleep
            deadline = now() + record_samples / float(sample_rate_hz) + timeout_s
            while True:
                if is_cancelled():
                    fail(AcquisitionCancelled, "acquisition cancelled while waiting for the record", None)
                try:
                    status = digitizer.acquisition_status()
                except InstrumentError as exc:
                    fail(PartialAcquisition, f"digitizer status query failed: {exc}", exc)
                if status == "complete":
                    break
                if status == "idle":  # initiated, then aborted by another thread (a STOP)
                    if is_cancelled():
                        fail(AcquisitionCancelled, "acquisition cancelled while waiting for the record", None)
                    fail(PartialAcquisition, f"the digitizer was aborted before the record completed; 0 of "
                         f"{record_samples} samples fetched", None)
                if now() > deadline:
                    fail(PartialAcquisition, f"the record did not complete within {timeout_s:g} s beyond its "
                         f"{record_samples / sample_rate_hz:g} s duration (status {status!r}); 0 of "
                         f"{record_samples} samples fetched", InstrumentTimeout("acquisition_status"))
                sleep(poll_interval_s)

        while fetched < record_samples:
            if is_cancelled():
                fail(AcquisitionCancelled, f"acquisition cancelled after {fetched} of {record_samples} samples", None)
            n = min(int(chunk_samples), record_samples - fetched)
            try:
                data = np.asarray(digitizer.fetch(fetched, n, timeout_s=timeout_s), dtype=float).ravel()
            except Exception as exc:  # noqa: BLE001 - any backend failure keeps the partial data
                kind = "timed out" if isinstance(exc, (InstrumentTimeout, TimeoutError)) else "failed"
                fail(PartialAcquisition, f"fetch of samples {fetched}..{fetched + n} {kind} ({exc}); kept "
                     f"{fetched} of {record_samples} samples", exc)
            if data.size == 0:
                fail(PartialAcquisition, f"fetch at sample {fetched} returned no data; kept {fetched} of "
                     f"{record_samples} samples", None)
            data = data[:n]
            chunks.append(data)
            fetched += data.size
            report(fetched / record_samples, f"{fetched}/{record_samples} samples")

    except (PartialAcquisition, AcquisitionCancelled):
        raise
    except BaseException:  # configuration errors, KeyboardInterrupt: leave the card idle
        _safe_abort(digitizer)
        raise

    meta["finished_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat()
    return _build_record(digitizer, chunks, sample_rate_hz, vertical_range_vpp, meta)


def _cancel_check(cancel) -> Callable[[], bool]:
    if cancel is None:
        return lambda: False
    if hasattr(cancel, "is_set"):
        return cancel.is_set
    if callable(cancel):
        return lambda: bool(cancel())
    raise InputError("cancel", cancel, "a threading.Event, a callable or None")


def _safe_abort(digitizer: Digitizer) -> None:
    try:
        digitizer.abort()
    except Exception:  # noqa: BLE001 - the original error matters more
        pass


def acquire_to_run(writer, record_name: str, digitizer: Digitizer, meta: Mapping | None = None, **kwargs) -> Record:
    """``acquire_record`` and store the result in ``writer`` (a ``RunWriter``) as
    ``record_name``. A partial or cancelled record is stored too (``meta.partial`` true)
    before the error is re-raised, so every record goes into the run file."""
    try:
        rec = acquire_record(digitizer, **kwargs)
    except (PartialAcquisition, AcquisitionCancelled) as exc:
        writer.add_record(record_name, exc.record, meta=meta)
        raise
    writer.add_record(record_name, rec, meta=meta)
    return rec


class Acquisition:
    """``acquire_record`` on a worker thread.

    ``start()`` launches it; ``progress`` (0..1) and ``status`` are readable from any thread;
    ``cancel()`` asks it to stop; ``wait(timeout_s)`` joins; ``result()`` returns the Record
    or raises the worker's exception; ``exception`` holds it (None on success). Optional
    ``on_progress(fraction, status)`` and ``on_done(acquisition)`` run on the worker thread
    (GUIs forward them through queued signals, or poll ``progress`` on a timer).
    """

    def __init__(self, digitizer: Digitizer, on_done: Callable[["Acquisition"], None] | None = None,
                 on_progress: ProgressFn | None = None, **kwargs) -> None:
        validate_request(digitizer,
                         kwargs.get("sample_rate_hz", SCOPE_5122.default_sample_rate_hz),
                         kwargs.get("record_samples", SCOPE_5122.max_record_samples),
                         kwargs.get("vertical_range_vpp", 1.0), kwargs.get("trigger", "immediate"),
                         kwargs.get("chunk_samples", DEFAULT_CHUNK_SAMPLES), kwargs.get("timeout_s", DEFAULT_TIMEOUT_S))
        if "progress" in kwargs or "cancel" in kwargs:
            raise InputError("kwargs", "progress/cancel", "not given: Acquisition provides its own")
        self._digitizer = digitizer
        self._kwargs = kwargs
        self._on_done = on_done
        self._on_progress = on_progress
        self._cancel = threading.Event()
        self._lock = threading.Lock()
        self._progress = 0.0
        self._status = "not started"
        self._record: Record | None = None
        self.exception: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="afm-lab-acquisition", daemon=True)

    def start(self) -> "Acquisition":
        self._thread.start()
        return self

    def _report(self, fraction: float, status: str = "") -> None:
        with self._lock:
            self._progress = float(fraction)
            self._status = status
        if self._on_progress is not None:
            self._on_progress(fraction, status)

    def _run(self) -> None:
        try:
            self._record = acquire_record(self._digitizer, progress=self._report, cancel=self._cancel, **self._kwargs)
            self._report(1.0, "complete")
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through result()
            self.exception = exc
            with self._lock:
                self._status = f"failed: {exc}" if not isinstance(exc, Cancelled) else "cancelled"
        finally:
            if self._on_done is not None:
                self._on_done(self)

    @property
    def progress(self) -> float:
        with self._lock:
            return self._progress

    @property
    def status(self) -> str:
        with self._lock:
            return self._status

    def cancel(self) -> None:
        self._cancel.set()

    def done(self) -> bool:
        return self._thread.ident is not None and not self._thread.is_alive()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Join the worker; True when it has finished."""
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def result(self, timeout_s: float | None = None) -> Record:
        """The record; raises the worker's exception, or InstrumentTimeout if not done."""
        if not self.wait(timeout_s):
            raise InstrumentTimeout(f"acquisition still running after {timeout_s} s")
        if self.exception is not None:
            raise self.exception
        assert self._record is not None
        return self._record
