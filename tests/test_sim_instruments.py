"""Simulated generator, digitizer, DAQ and positioner: hardware rules (refused before any
state change), asynchronous acquisition, quantization and clipping."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.config.limits import DAQ_6221, FGEN_5421, SCOPE_5122, Z_CHAIN
from afm_lab.errors import InputError, InstrumentTimeout, LimitExceeded, NotConnected
from afm_lab.fgen_script import ScriptSyntaxError
from afm_lab.instruments.base import AnalogIO, CoarsePositioner, Digitizer, WaveformGenerator
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.instruments import sim_daq
from afm_lab.sim.plant.quantize import digitize_v, quantize_v
from afm_lab.sim.emulators import daq as scpi_daq
from afm_lab.instruments.sim_fgen import SimFgen
from afm_lab.sim.plant.config import VirtualAFMConfig

SCRIPT = "script main\nrepeat forever\nrepeat until scriptTrigger0\ngenerate A\nend repeat\n" \
         "repeat until scriptTrigger0\ngenerate B\nend repeat\nend repeat\nend script"


def _wave(n=1000, cycles=3, amp=1.0):
    return amp * np.cos(2 * np.pi * cycles * np.arange(n) / n)


def _snapshot(g: SimFgen):
    return (g.waveform_names(), g.memory_used_samples(), g.script_names(), g.playing(),
            g.is_running(), g.sample_rate_hz(), g.gain_v(),
            {n: g.waveform(n).copy() for n in g.waveform_names()})


def _same(a, b):
    assert a[:7] == b[:7]
    assert a[7].keys() == b[7].keys()
    for k in a[7]:
        assert np.array_equal(a[7][k], b[7][k])


@pytest.fixture
def rig():
    r = build_sim_rig()
    yield r
    r.close()


def _running(rig):
    g = rig.generator
    g.configure(100e6, 0.025)
    g.write_waveform("A", _wave())
    g.write_waveform("B", _wave(amp=0.5))
    g.write_script(SCRIPT)
    g.initiate("main")
    return g


def test_backends_implement_the_protocols(rig):
    assert isinstance(rig.generator, WaveformGenerator)
    assert isinstance(rig.digitizer, Digitizer)
    assert isinstance(rig.daq, AnalogIO)
    assert isinstance(rig.positioner, CoarsePositioner)
    g = rig.generator
    assert g.capabilities.phase_continuous_switching
    assert g.memory_samples() == FGEN_5421.memory_samples
    assert g.waveform_quantum_samples() == FGEN_5421.waveform_quantum_samples
    assert g.min_waveform_samples() == FGEN_5421.min_waveform_samples
    assert rig.digitizer.max_record_samples() == SCOPE_5122.max_record_samples


@pytest.mark.parametrize("samples, field", [
    (np.full(1000, 1.0001), "samples_norm"),
    (np.r_[np.zeros(999), np.nan], "samples_norm"),
    (np.zeros(1002), "samples"),  # not a multiple of 4
    (np.zeros(12), "samples"),  # below the 16-sample minimum
])
def test_bad_waveforms_are_refused_before_anything_changes(rig, samples, field):
    g = _running(rig)
    before = _snapshot(g)
    with pytest.raises(LimitExceeded) as info:
        g.write_waveform("C", samples)
    assert info.value.field == field
    _same(before, _snapshot(g))


def test_memory_overflow_counts_every_stored_waveform():
    rig = build_sim_rig()
    g = SimFgen(options={"memory_samples": 3000}, plant=rig.plant)
    g.write_waveform("A", _wave(2000))
    before = _snapshot(g)
    with pytest.raises(LimitExceeded, match="memory: 1000 samples free"):
        g.write_waveform("B", _wave(1004))
    _same(before, _snapshot(g))
    g.write_waveform("A", _wave(1000))  # replacing frees the old samples
    g.write_waveform("B", _wave(2000))
    assert g.memory_used_samples() == 3000


def test_overwriting_the_playing_waveform_is_refused_but_the_other_one_may_be_rewritten(rig):
    g = _running(rig)
    rig.clock.advance(1e-6)
    assert g.playing() == "A"
    before = _snapshot(g)
    with pytest.raises(LimitExceeded, match="being generated"):
        g.write_waveform("a", _wave(amp=0.1))  # names are case-insensitive on the card
    _same(before, _snapshot(g))
    g.write_waveform("B", _wave(amp=0.25))  # the thesis's real-time update of the idle one
    assert np.max(g.waveform("B")) == pytest.approx(0.25)


def test_script_rules(rig):
    g = rig.generator
    g.write_waveform("A", _wave())
    before = _snapshot(g)
    with pytest.raises(LimitExceeded, match="not written: B"):
        g.write_script(SCRIPT)
    _same(before, _snapshot(g))
    with pytest.raises(ScriptSyntaxError) as info:
        g.write_script("script main\nrepeat forever\ngenerate A\nend script")
    assert info.value.line >= 3
    _same(before, _snapshot(g))
    with pytest.raises(LimitExceeded):
        g.initiate("nope")
    assert not g.is_running()


def test_running_generator_refuses_reconfiguration_and_deleting_used_waveforms(rig):
    g = _running(rig)
    before = _snapshot(g)
    with pytest.raises(LimitExceeded):
        g.configure(50e6, 0.025)
    with pytest.raises(LimitExceeded, match="running script"):
        g.delete_waveform("B")
    with pytest.raises(LimitExceeded):
        g.initiate("main")
    with pytest.raises(LimitExceeded):
        g.write_script(SCRIPT)  # the running script cannot be replaced
    with pytest.raises(LimitExceeded):
        g.send_script_trigger(7)
    _same(before, _snapshot(g))
    g.abort()
    assert not g.is_running() and g.playing() is None
    g.delete_waveform("B")
    assert g.waveform_names() == ["A"]


@pytest.mark.parametrize("fs, gain", [(150e6, 1.0), (0.0, 1.0), (100e6, 0.0), (100e6, 10.5), (float("nan"), 1.0)])
def test_configure_limits(rig, fs, gain):
    g = rig.generator
    before = (g.sample_rate_hz(), g.gain_v())
    with pytest.raises(LimitExceeded):
        g.configure(fs, gain)
    assert (g.sample_rate_hz(), g.gain_v()) == before


def test_trigger_switches_at_the_end_of_the_current_record(rig):
    g = _running(rig)  # 1000-sample records: 10 us each at 100 MS/s
    rig.clock.advance(25e-6)  # in the third record of A
    g.send_script_trigger(0)
    assert g.playing() == "A"
    rig.clock.advance(4.9e-6)  # 29.9 us: still the same record
    assert g.playing() == "A"
    rig.clock.advance(0.2e-6)  # 30.1 us: B since the boundary at 30 us
    assert g.playing() == "B"


def test_digitizer_rules_and_async_acquisition(rig):
    s = rig.digitizer
    for call in (lambda: s.configure_horizontal(101e6, 1000),
                 lambda: s.configure_horizontal(25e6, SCOPE_5122.max_record_samples + 1),
                 lambda: s.configure_horizontal(25e6, 0),
                 lambda: s.configure_vertical(3.0),
                 lambda: s.configure_vertical(4.0, channel="7"),
                 lambda: s.configure_trigger("edge"),
                 lambda: s.fetch(0, 10)):
        with pytest.raises(LimitExceeded):
            call()
    assert s.acquisition_status() == "idle"
    s.configure_horizontal(25e6, 100_000)  # 4 ms
    s.configure_trigger("software")
    s.initiate()
    assert s.acquisition_status() == "in_progress"
    rig.clock.advance(1e-3)
    s.send_software_trigger()
    assert s.record_info().t0_s == pytest.approx(1e-3)
    rig.clock.advance(2e-3)
    assert s.acquisition_status() == "in_progress"
    with pytest.raises(InstrumentTimeout):
        s.fetch(0, 100_000, timeout_s=1e-3)  # needs 2 ms more
    first = s.fetch(0, 40_000, timeout_s=0.0)  # already acquired
    assert first.shape == (40_000,)
    rest = s.fetch(40_000, 60_000, timeout_s=5.0)  # waits on the (virtual) clock
    assert rig.clock.now() >= 1e-3 + (100_000 - 1) / 25e6  # the last sample's time
    assert s.acquisition_status() == "complete"
    assert np.array_equal(np.r_[first, rest], s.fetch(0, 100_000))
    with pytest.raises(LimitExceeded):
        s.fetch(99_990, 20)


def test_quantization_to_14_bits_and_clipping_at_the_range():
    rig = build_sim_rig(config=VirtualAFMConfig(quantize=True))
    g = _running(rig)
    rig.clock.advance(5e-3)
    s = rig.digitizer
    s.configure_vertical(0.4)  # the ~0.44 V photodiode amplitude clips at +/-0.2 V
    s.configure_horizontal(25e6, 20_000)
    s.initiate()
    v = s.fetch(0, 20_000)
    lsb = 0.4 / 2**SCOPE_5122.resolution_bits
    codes = (v + 0.2) / lsb
    assert np.allclose(codes, np.round(codes), atol=1e-6)
    assert v.min() == pytest.approx(-0.2) and v.max() == pytest.approx(0.2 - lsb)
    assert np.mean(v == v.max()) > 0.2  # clipped for a good part of each cycle
    assert g.is_running()


def test_drive_monitor_channel_records_the_generator_output(rig):
    _running(rig)
    s = rig.digitizer
    s.configure_vertical(0.2, channel="1")
    s.configure_horizontal(100e6, 1000)  # one record of A, sample for sample
    rig.clock.advance(10e-6)  # at the start of the second record
    s.initiate()
    v = s.fetch(0, 1000)
    assert np.allclose(v, 0.025 * _wave(), atol=1e-12)


def test_daq_channels_limits_and_z_command(rig):
    d, plant = rig.daq, rig.plant
    assert d.input_channels() == ["ai0"] and d.output_channels() == ["ao0"]
    assert d.output_range_v("ao0") == (DAQ_6221.ao_min_v, DAQ_6221.ao_max_v)
    gap0 = plant.gap_nm()
    for bad in (10.01, -10.5, float("inf")):
        with pytest.raises(LimitExceeded):
            d.write("ao0", bad)
    with pytest.raises(LimitExceeded):
        d.write("ao1", 0.0)
    with pytest.raises(LimitExceeded):
        d.read("ai3")
    assert plant.gap_nm() == gap0 and plant.z_command_v == 0.0
    d.write("ao0", 0.1)
    nm = 0.1 * Z_CHAIN.hv_amplifier_gain * Z_CHAIN.piezo_sensitivity_nm_per_v
    assert plant.gap_nm() == pytest.approx(gap0 - nm)
    assert d.read("ai0") == pytest.approx(plant.error_signal_v())


def test_daq_quantizes_to_16_bits_when_enabled():
    rig = build_sim_rig(config=VirtualAFMConfig(quantize=True))
    step_v = 20.0 / (2**16 - 1)
    rig.daq.write("ao0", 0.1234567)
    code = (rig.plant.z_command_v + 10.0) / step_v
    assert code == pytest.approx(round(code), abs=1e-9)
    assert abs(rig.plant.z_command_v - 0.1234567) <= step_v / 2
    # One code moves Z by 20 V / (2^16 - 1) x 50 x 8 nm/V = 0.122 nm. The thesis's eq. 17
    # prints 0.19 nm, but its own numbers, 10 x 3.52e-6 / (4.2 x 2^16), give 0.128 nm:
    # we trust the formula, which agrees with the chain within 5 %.
    code_nm = step_v * Z_CHAIN.z_nm_per_daq_v
    assert code_nm == pytest.approx(0.1221, rel=1e-3)
    thesis_formula_nm = 10 * 3.52e-6 / (4.2 * 2**16) * 1e9
    assert thesis_formula_nm == pytest.approx(0.128, rel=2e-3)
    assert code_nm == pytest.approx(thesis_formula_nm, rel=0.05)
    assert quantize_v(20.0, -10.0, 10.0, 16) == 10.0


def test_one_quantization_rule_per_converter_kind():
    # the DAQ's end codes are its range ends; the digitizer's top code is one LSB below the top
    assert sim_daq.quantize_v is quantize_v and scpi_daq.quantize_v is quantize_v
    assert quantize_v(-20.0, -10.0, 10.0, 16) == -10.0
    assert quantize_v(0.3, -1.0, 1.0, 2) == pytest.approx(1.0 / 3.0)  # codes -1, -1/3, 1/3, 1
    out = digitize_v(np.array([-5.0, -0.26, 0.1, 0.26, 5.0]), 0.0, 1.0, 2)
    np.testing.assert_allclose(out, [-0.5, -0.25, 0.0, 0.25, 0.25])  # lsb 0.25 from -0.5
    np.testing.assert_allclose(digitize_v(np.array([0.1, 9.0]), 0.0, 1.0, 2, quantize=False), [0.1, 0.5])


def test_positioner_and_closed_instruments(rig):
    gap0 = rig.plant.gap_nm()
    rig.positioner.move_nm(250.0)
    assert rig.positioner.position_nm() == 250.0
    assert rig.plant.gap_nm() == pytest.approx(gap0 - 250.0)
    with pytest.raises(InputError):
        rig.positioner.move_nm(float("nan"))
    rig.close()
    with pytest.raises(NotConnected):
        rig.generator.write_waveform("A", _wave())
    with pytest.raises(NotConnected):
        rig.digitizer.initiate()
    with pytest.raises(NotConnected):
        rig.daq.read("ai0")
    with pytest.raises(NotConnected):
        rig.positioner.move_nm(1.0)


def test_a_z_loop_thread_and_acquisitions_share_the_plant_safely():
    import threading

    rig = build_sim_rig()
    _running(rig)
    errors, reads = [], []

    def zloop():
        try:
            z = 0.0
            for _ in range(200):
                rig.clock.sleep(0.03)
                reads.append(rig.daq.read("ai0"))
                z = -z + 1e-4
                rig.daq.write("ao0", z)
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    th = threading.Thread(target=zloop)
    th.start()
    s = rig.digitizer
    s.configure_horizontal(25e6, 50_000)
    records = []
    for _ in range(5):
        s.initiate()
        records.append(s.fetch(0, 50_000, timeout_s=1.0))
        assert s.acquisition_status() == "complete"
    th.join(timeout=60)
    assert not th.is_alive() and not errors
    assert len(reads) == 200 and all(np.isfinite(reads))
    assert all(np.all(np.isfinite(r)) and np.ptp(r) > 0.1 for r in records)
    assert rig.plant.time_s == pytest.approx(rig.clock.now())


def test_the_plant_runs_on_the_wall_clock_too():
    import time

    from afm_lab.clock import WallClock

    rig = build_sim_rig(clock=WallClock())
    _running(rig)
    time.sleep(0.02)
    # The DAQ reads what the plant's pacer has integrated: wait (bounded) until it is there.
    t_read = rig.clock.now()
    for _ in range(10_000):
        if rig.plant.realtime_status()["plant_time_s"] >= t_read:
            break
        time.sleep(1e-3)
    v = rig.daq.read("ai0")
    assert v > 0.1  # the cantilever rings up in real time (no setpoint: error = RMS)
    assert rig.plant.time_s > 0.02
    rig.close()


def test_status_query_during_an_abort_from_another_thread_reports_idle(rig, monkeypatch):
    # A STOP aborts the digitizer while a status query is inside plant.sync(): the query
    # must answer (idle), not fail on the record it read a moment before.
    s = rig.digitizer
    s.configure_horizontal(25e6, 100_000)
    s.initiate()
    real_sync = rig.plant.sync

    def sync_then_abort():
        real_sync()
        s.abort()

    monkeypatch.setattr(rig.plant, "sync", sync_then_abort)
    assert s.acquisition_status() == "idle"
