"""NiScope and NiDaq against the niscope / nidaqmx fakes."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.limits import DAQ_6221, SCOPE_5122
from afm_lab.errors import InputError, InstrumentError, InstrumentTimeout, LimitExceeded, NotConnected
from afm_lab.instruments.base import AnalogIO, Digitizer
from afm_lab.instruments.ni_daq import NiDaq
from afm_lab.instruments.ni_scope import NiScope
from fakes import fake_nidaqmx, fake_niscope

FS = SCOPE_5122.default_sample_rate_hz
F_SIG_HZ = 295e3


@pytest.fixture
def scope(monkeypatch):
    monkeypatch.setattr(fake_niscope, "SIGNAL", lambda t: 0.3 * np.sin(2 * np.pi * F_SIG_HZ * t))
    clock = VirtualClock(start_s=2.0)
    s = NiScope("PXI1Slot3", driver_module=fake_niscope, clock=clock)
    yield s
    s.close()


def sdev(s):
    return s._session._device


def configured(s, n=10_000, trigger="immediate"):
    s.configure_vertical(1.0, 0.0, "0")
    s.configure_horizontal(FS, n)
    s.configure_trigger(trigger)
    return s


def test_scope_full_acquisition_in_chunks(scope):
    assert isinstance(scope, Digitizer)
    configured(scope).initiate()
    statuses = [scope.acquisition_status() for _ in range(3)]
    assert statuses == ["in_progress", "in_progress", "complete"]
    chunks = [scope.fetch(off, 2500) for off in range(0, 10_000, 2500)]
    volts = np.concatenate(chunks)
    rec = scope.record_info()
    assert rec.sample_rate_hz == FS and rec.vertical_range_vpp == 1.0 and rec.channel == "0"
    assert rec.t0_s == 2.0 and rec.meta["record_samples"] == 10_000
    t = np.arange(10_000) / FS
    lsb = 1.0 / 2 ** SCOPE_5122.resolution_bits
    np.testing.assert_allclose(volts, 0.3 * np.sin(2 * np.pi * F_SIG_HZ * t), atol=lsb)
    assert rec.meta["x_increment"] == pytest.approx(1 / FS)
    assert sdev(scope).log[-4:] == ["fetch 0+2500", "fetch 2500+2500", "fetch 5000+2500", "fetch 7500+2500"]


def test_scope_reports_coerced_rate(scope):
    scope.configure_horizontal(30e6, 100)  # the 5122 runs at 100 MS/s / n: 33.3 MS/s
    assert scope.record_info().sample_rate_hz == pytest.approx(100e6 / 3)


def test_scope_software_trigger(scope):
    configured(scope, trigger="software").initiate()
    assert scope.acquisition_status() == "in_progress"
    with pytest.raises(InstrumentTimeout, match="NI-SCOPE fetch timed out"):
        scope.fetch(0, 100, timeout_s=0.0)
    scope._clock.advance(0.5)
    scope.send_software_trigger()
    assert sdev(scope).log[-1] == "trigger REFERENCE"
    assert scope.record_info().t0_s == 2.5
    while scope.acquisition_status() != "complete":
        pass
    assert scope.fetch(0, 100).shape == (100,)


def test_scope_rules_before_driver(scope):
    configured(scope)
    before = list(sdev(scope).log)
    with pytest.raises(InstrumentError, match="before initiate"):
        scope.fetch(0, 10)
    with pytest.raises(LimitExceeded):
        scope.configure_vertical(0.7)
    with pytest.raises(LimitExceeded):
        scope.configure_vertical(1.0, offset_v=0.6)
    with pytest.raises(InputError):
        scope.configure_vertical(1.0, channel="2")
    with pytest.raises(LimitExceeded):
        scope.configure_horizontal(200e6, 100)
    with pytest.raises(LimitExceeded):
        scope.configure_horizontal(FS, SCOPE_5122.max_record_samples + 1)
    with pytest.raises(InputError):
        scope.configure_trigger("edge")
    with pytest.raises(InstrumentError, match="before initiate"):
        scope.send_software_trigger()
    scope.initiate()
    with pytest.raises(LimitExceeded, match="record length"):
        scope.fetch(9_990, 20)
    with pytest.raises(InstrumentError, match="during an acquisition"):
        scope.configure_horizontal(FS, 100)
    with pytest.raises(InstrumentError, match="immediate"):
        scope.send_software_trigger()
    assert sdev(scope).log == before + ["initiate"]


def test_scope_abort_close_twice_and_not_connected(scope):
    configured(scope).initiate()
    scope.abort()
    assert scope.acquisition_status() == "idle"
    scope.close()
    scope.close()
    for call in (lambda: scope.initiate(), lambda: scope.fetch(0, 1), lambda: scope.record_info(),
                 lambda: scope.acquisition_status(), lambda: scope.max_sample_rate_hz()):
        with pytest.raises(NotConnected):
            call()


# ---------------------------------------------------------------------------- DAQ
@pytest.fixture
def daq(monkeypatch):
    monkeypatch.setattr(fake_nidaqmx, "INPUT_V", {})
    monkeypatch.setattr(fake_nidaqmx, "OUTPUT_V", {})
    d = NiDaq("Dev1", driver_module=fake_nidaqmx)
    yield d
    d.close()


def test_daq_channels_map_to_physical_names(daq):
    assert isinstance(daq, AnalogIO)
    assert daq.input_channels() == ["ai0"] and daq.output_channels() == ["ao0"]
    assert daq._ai_tasks["ai0"].channel_names == ["Dev1/ai0"]
    assert daq._ao_tasks["ao0"].channel_names == ["Dev1/ao0"]
    assert daq.input_range_v("ai0") == (-10.0, 10.0)
    assert daq.output_range_v("ao0") == (DAQ_6221.ao_min_v, DAQ_6221.ao_max_v)


def test_daq_single_point_read_and_write(daq):
    fake_nidaqmx.INPUT_V["Dev1/ai0"] = -0.125
    assert daq.read("ai0") == -0.125
    daq.write("ao0", 3.5)
    assert fake_nidaqmx.OUTPUT_V["Dev1/ao0"] == 3.5


def test_daq_more_channels_and_range(monkeypatch):
    monkeypatch.setattr(fake_nidaqmx, "DEVICES", {"PXI1Slot4"})
    monkeypatch.setattr(fake_nidaqmx, "INPUT_V", {"PXI1Slot4/ai3": 2.0, "PXI1Slot4/ai0": 0.5})
    d = NiDaq("PXI1Slot4", {"ai_range_v": 1.0}, driver_module=fake_nidaqmx, inputs=("ai0", "ai3"), outputs=("ao0", "ao1"))
    assert d.read("ai3") == 1.0  # clipped at the 1 V range by the ADC
    assert d.read("ai0") == 0.5
    assert d.input_range_v("ai3") == (-1.0, 1.0)
    d.close()


def test_daq_rules_before_driver(daq):
    with pytest.raises(LimitExceeded) as err:
        daq.write("ao0", 10.5)
    assert err.value.field == "value_v" and "ao0" in str(err.value)
    assert "ao0" not in str(fake_nidaqmx.OUTPUT_V)
    with pytest.raises(LimitExceeded):
        daq.write("ao0", float("nan"))
    with pytest.raises(InputError):
        daq.read("ai5")  # not opened
    with pytest.raises(InputError):
        daq.write("ai0", 1.0)
    assert daq._ao_tasks["ao0"].calls == []
    with pytest.raises(InputError):
        NiDaq("Dev1", driver_module=fake_nidaqmx, inputs=("ai16",))
    with pytest.raises(LimitExceeded):
        NiDaq("Dev1", {"ai_range_v": 2.0}, driver_module=fake_nidaqmx)


def test_daq_driver_error_translated():
    with pytest.raises(InstrumentError, match="NI-DAQmx create AI task Dev9/ai0 failed: .*does not exist"):
        NiDaq("Dev9", driver_module=fake_nidaqmx)


def test_daq_close_twice_and_not_connected(daq):
    tasks = [daq._ai_tasks["ai0"], daq._ao_tasks["ao0"]]
    daq.close()
    daq.close()
    assert all(t.calls[-1] == "close" for t in tasks)
    for call in (lambda: daq.read("ai0"), lambda: daq.write("ao0", 0.0), lambda: daq.input_channels()):
        with pytest.raises(NotConnected):
            call()
