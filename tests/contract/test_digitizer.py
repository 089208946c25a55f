"""``Digitizer``: limits refused before anything is sent, a record configured, acquired
and fetched with its time base read back, ``abort`` harmless when idle."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.errors import LimitExceeded
from afm_lab.instruments import selfcheck
from afm_lab.instruments.base import Digitizer

N = 1000


def _rate_hz(d) -> float:
    return float(d.max_sample_rate_hz()) / 10.0  # a rate every card takes as it is


def test_the_digitizer_implements_the_protocol_and_answers_its_limits(bench):
    assert isinstance(bench.rig.digitizer, Digitizer)
    check = selfcheck.check_digitizer_limits(bench.rig)
    assert check.ok, check.detail


def test_requests_beyond_the_limits_are_refused_before_anything_is_sent(bench):
    d = bench.rig.digitizer
    d.configure_vertical(max(d.vertical_ranges_vpp()), 0.0, "0")
    d.configure_horizontal(_rate_hz(d), N)
    info, sent = d.record_info(), bench.sent()
    bad_range = 1.2345 * max(d.vertical_ranges_vpp())
    for call in (lambda: d.configure_horizontal(_rate_hz(d), int(d.max_record_samples()) + 1),
                 lambda: d.configure_horizontal(2.0 * d.max_sample_rate_hz(), N),
                 lambda: d.configure_horizontal(0.0, N),
                 lambda: d.configure_vertical(bad_range, 0.0, "0"),
                 lambda: d.configure_trigger("on a full moon")):
        with pytest.raises(LimitExceeded):
            call()
    assert bench.sent() == sent
    after = d.record_info()
    assert (after.sample_rate_hz, after.vertical_range_vpp, after.channel) == (
        info.sample_rate_hz, info.vertical_range_vpp, info.channel)
    assert selfcheck.check_digitizer_record_limit(bench.rig).ok


def test_a_record_is_acquired_and_its_time_base_reads_back(bench):
    d = bench.rig.digitizer
    rng = max(d.vertical_ranges_vpp())
    d.configure_vertical(rng, 0.0, "0")
    d.configure_horizontal(_rate_hz(d), N)
    d.configure_trigger("immediate")
    d.initiate()
    volts = np.asarray(d.fetch(0, N, timeout_s=30.0))
    assert volts.shape == (N,) and np.all(np.isfinite(volts))
    assert np.all(np.abs(volts) <= rng / 2 * (1 + 1e-9))
    info = d.record_info()
    assert info.sample_rate_hz == pytest.approx(_rate_hz(d), rel=1e-9)
    assert info.vertical_range_vpp == rng and info.channel == "0"
    d.abort()


def test_a_fetch_outside_the_record_is_refused(bench):
    d = bench.rig.digitizer
    d.configure_vertical(max(d.vertical_ranges_vpp()), 0.0, "0")
    d.configure_horizontal(_rate_hz(d), N)
    d.configure_trigger("immediate")
    d.initiate()
    with pytest.raises(LimitExceeded):
        d.fetch(N - 10, 20, timeout_s=30.0)
    d.abort()


def test_abort_is_harmless_when_idle(bench):
    d = bench.rig.digitizer
    d.abort()
    d.abort()
    assert d.acquisition_status() == "idle"


def test_the_digitizer_probe_of_rig_check_passes(bench):
    check = selfcheck.check_digitizer_record(bench.rig)
    assert check.ok, check.detail
