"""Acquisition against small fake digitizers: chunks, progress, cancel, partial fetches."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from afm_lab.acquisition import (
    Acquisition,
    AcquisitionCancelled,
    PartialAcquisition,
    acquire_record,
    acquire_to_run,
)
from afm_lab.clock import VirtualClock
from afm_lab.config.limits import SCOPE_5122
from afm_lab.errors import Cancelled, InputError, InstrumentTimeout, LimitExceeded
from afm_lab.instruments.base import Record
from afm_lab.runfile import RunWriter, open_run


class FakeDigitizer:
    """Completes ``record_samples / rate`` after initiate on ``clock``; optional failure."""

    resource = "fake-scope"

    def __init__(self, clock=None, fail_at_offset=None, fail_with=InstrumentTimeout, never_complete=False):
        self.clock = clock or VirtualClock()
        self.fail_at_offset = fail_at_offset
        self.fail_with = fail_with
        self.never_complete = never_complete
        self.calls: list[tuple] = []
        self.rate = None
        self.n = None
        self.range_vpp = None
        self.t_start = None
        self.aborted = False
        self.fetch_event = None  # set on every fetch (for the cancel test)

    def max_sample_rate_hz(self):
        return SCOPE_5122.max_sample_rate_hz

    def max_record_samples(self):
        return SCOPE_5122.max_record_samples

    def vertical_ranges_vpp(self):
        return SCOPE_5122.vertical_ranges_vpp

    def configure_vertical(self, range_vpp, offset_v=0.0, channel="0"):
        self.calls.append(("vertical", range_vpp))
        self.range_vpp = range_vpp

    def configure_horizontal(self, sample_rate_hz, record_samples):
        self.calls.append(("horizontal", sample_rate_hz, record_samples))
        self.rate, self.n = sample_rate_hz, record_samples

    def configure_trigger(self, mode="immediate"):
        self.calls.append(("trigger", mode))

    def initiate(self):
        self.calls.append(("initiate",))
        self.t_start = self.clock.now()

    def send_software_trigger(self):
        self.calls.append(("software_trigger",))

    def acquisition_status(self):
        if self.never_complete or self.clock.now() < self.t_start + self.n / self.rate:
            return "in_progress"
        return "complete"

    def signal(self):
        return np.sin(np.arange(self.n) * 0.01)

    def fetch(self, offset_samples, num_samples, timeout_s=5.0):
        self.calls.append(("fetch", offset_samples, num_samples))
        if self.fetch_event is not None:
            self.fetch_event.set()
        if self.fail_at_offset is not None and offset_samples >= self.fail_at_offset:
            raise self.fail_with(f"fetch timed out after {timeout_s} s")
        return self.signal()[offset_samples:offset_samples + num_samples]

    def record_info(self):
        return Record(volts=np.zeros(0), sample_rate_hz=self.rate, t0_s=1.5, vertical_range_vpp=self.range_vpp)

    def abort(self):
        self.aborted = True

    def close(self):
        pass


def test_chunks_progress_and_exact_record():
    dig = FakeDigitizer()
    seen = []
    rec = acquire_record(dig, sample_rate_hz=25e6, record_samples=10_000, vertical_range_vpp=2.0,
                         chunk_samples=3000, clock=dig.clock, progress=lambda f, s="": seen.append(f))
    assert np.array_equal(rec.volts, dig.signal())
    assert rec.sample_rate_hz == 25e6 and rec.t0_s == 1.5 and rec.vertical_range_vpp == 2.0
    assert [c for c in dig.calls if c[0] == "fetch"] == [("fetch", 0, 3000), ("fetch", 3000, 3000),
                                                          ("fetch", 6000, 3000), ("fetch", 9000, 1000)]
    assert dig.calls[:4] == [("vertical", 2.0), ("horizontal", 25e6, 10_000), ("trigger", "immediate"), ("initiate",)]
    assert seen == [0.0, 0.3, 0.6, 0.9, 1.0]
    assert rec.meta["partial"] is False and rec.meta["requested_samples"] == 10_000
    assert dig.clock.now() >= 10_000 / 25e6  # polled until the record was complete


def test_software_trigger_is_sent():
    dig = FakeDigitizer()
    acquire_record(dig, 25e6, 100, 1.0, trigger="software", clock=dig.clock)
    assert ("software_trigger",) in dig.calls


@pytest.mark.parametrize("kwargs, field", [
    ({"sample_rate_hz": 200e6}, "sample_rate_hz"),
    ({"sample_rate_hz": -1.0}, "sample_rate_hz"),
    ({"record_samples": SCOPE_5122.max_record_samples + 1}, "record_samples"),
    ({"record_samples": 0}, "record_samples"),
    ({"record_samples": 10.5}, "record_samples"),
    ({"vertical_range_vpp": 3.0}, "vertical_range_vpp"),
    ({"trigger": "edge"}, "trigger"),
    ({"chunk_samples": 0}, "chunk_samples"),
])
def test_bad_requests_refused_before_the_digitizer_is_touched(kwargs, field):
    dig = FakeDigitizer()
    args = {"sample_rate_hz": 25e6, "record_samples": 1000, "vertical_range_vpp": 1.0} | kwargs
    with pytest.raises(InputError) as info:
        acquire_record(dig, clock=dig.clock, **args)
    assert info.value.field == field
    assert dig.calls == []
    if field in ("sample_rate_hz", "record_samples", "vertical_range_vpp"):
        assert isinstance(info.value, LimitExceeded)


def test_fetch_timeout_keeps_what_was_fetched():
    dig = FakeDigitizer(fail_at_offset=5000)
    with pytest.raises(PartialAcquisition) as info:
        acquire_record(dig, 25e6, 10_000, 1.0, chunk_samples=2000, clock=dig.clock)
    err = info.value
    assert err.fetched_samples == 6000 and err.requested_samples == 10_000
    assert np.array_equal(err.record.volts, dig.signal()[:6000])
    assert err.record.meta["partial"] is True
    assert isinstance(err.__cause__, InstrumentTimeout)
    assert "timed out" in str(err) and "kept 6000 of 10000" in str(err)
    assert dig.aborted


def test_generic_fetch_failure_is_reported_as_failed():
    dig = FakeDigitizer(fail_at_offset=0, fail_with=RuntimeError)
    with pytest.raises(PartialAcquisition, match="failed") as info:
        acquire_record(dig, 25e6, 1000, 1.0, clock=dig.clock)
    assert info.value.fetched_samples == 0


def test_record_that_never_completes_times_out_clearly():
    dig = FakeDigitizer(never_complete=True)
    with pytest.raises(PartialAcquisition, match="did not complete within 0.5 s"):
        acquire_record(dig, 25e6, 1000, 1.0, clock=dig.clock, timeout_s=0.5)
    assert dig.aborted and not any(c[0] == "fetch" for c in dig.calls)


def test_partial_record_goes_into_the_run_file(tmp_path):
    dig = FakeDigitizer(fail_at_offset=600)
    with RunWriter(tmp_path / "r.h5") as run:
        with pytest.raises(PartialAcquisition):
            acquire_to_run(run, "rec0", dig, meta={"iteration": 1}, sample_rate_hz=25e6, record_samples=1000,
                           vertical_range_vpp=1.0, chunk_samples=300, clock=dig.clock)
        ok = FakeDigitizer()
        acquire_to_run(run, "rec1", ok, sample_rate_hz=25e6, record_samples=1000, vertical_range_vpp=1.0,
                       clock=ok.clock)
    data = open_run(tmp_path / "r.h5")
    assert data.record("rec0").n_samples == 600 and data.record("rec0").meta["partial"] is True
    assert data.record("rec0").meta["iteration"] == 1
    assert np.array_equal(data.record("rec1").volts, ok.signal())


def test_worker_result_and_progress():
    dig = FakeDigitizer()
    done = threading.Event()
    ticks = []
    acq = Acquisition(dig, on_done=lambda a: done.set(), on_progress=lambda f, s="": ticks.append(f),
                      sample_rate_hz=25e6, record_samples=50_000,
                      vertical_range_vpp=1.0, chunk_samples=10_000, clock=dig.clock).start()
    rec = acq.result(timeout_s=30)
    assert done.wait(5)
    assert acq.progress == 1.0 and acq.status == "complete" and acq.exception is None
    assert np.array_equal(rec.volts, dig.signal())
    assert ticks == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.0]


def test_worker_cancel_keeps_partial_record():
    dig = FakeDigitizer()
    gate = threading.Event()
    first_fetch = threading.Event()
    real_fetch = dig.fetch

    def slow_fetch(offset, n, timeout_s=5.0):
        out = real_fetch(offset, n, timeout_s)
        first_fetch.set()
        assert gate.wait(10)
        return out

    dig.fetch = slow_fetch
    acq = Acquisition(dig, sample_rate_hz=25e6, record_samples=10_000, vertical_range_vpp=1.0,
                      chunk_samples=1000, clock=dig.clock).start()
    assert first_fetch.wait(10)
    acq.cancel()
    gate.set()
    assert acq.wait(10)
    assert isinstance(acq.exception, AcquisitionCancelled) and isinstance(acq.exception, Cancelled)
    assert acq.exception.record.n_samples == 1000
    assert acq.status == "cancelled" and dig.aborted
    with pytest.raises(AcquisitionCancelled):
        acq.result()


def test_worker_failure_is_raised_from_result():
    dig = FakeDigitizer(fail_at_offset=2000)
    acq = Acquisition(dig, sample_rate_hz=25e6, record_samples=5000, vertical_range_vpp=1.0,
                      chunk_samples=1000, clock=dig.clock).start()
    with pytest.raises(PartialAcquisition):
        acq.result(timeout_s=10)
    assert 0.0 < acq.progress < 1.0 and acq.status.startswith("failed")


def test_worker_refuses_bad_request_at_construction():
    with pytest.raises(LimitExceeded):
        Acquisition(FakeDigitizer(), sample_rate_hz=1e9, record_samples=10, vertical_range_vpp=1.0)


def test_unexpected_error_leaves_the_digitizer_aborted():
    dig = FakeDigitizer()

    def progress(fraction, status=""):
        if fraction > 0.3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        acquire_record(dig, 25e6, 1000, 1.0, chunk_samples=400, clock=dig.clock, progress=progress)
    assert dig.aborted


class AbortedDigitizer(FakeDigitizer):
    """Goes back to idle after initiate, as a card aborted by another thread (a STOP) does."""

    def acquisition_status(self):
        return "idle"


def test_record_aborted_from_outside_ends_at_once_not_at_the_timeout():
    clock = VirtualClock()
    dig = AbortedDigitizer(clock)
    with pytest.raises(PartialAcquisition, match="aborted before the record completed") as info:
        acquire_record(dig, sample_rate_hz=10e6, record_samples=1000, clock=clock, timeout_s=30.0)
    assert clock.now() < 1e-3  # no wait for the 30 s timeout
    assert info.value.record.volts.size == 0


def test_record_aborted_and_cancelled_is_reported_as_cancelled():
    clock = VirtualClock()
    calls = {"n": 0}

    def cancel():  # False at the first check, True once the card has gone idle
        calls["n"] += 1
        return calls["n"] > 1

    with pytest.raises(AcquisitionCancelled):
        acquire_record(AbortedDigitizer(clock), sample_rate_hz=10e6, record_samples=1000, clock=clock,
                       cancel=cancel)
