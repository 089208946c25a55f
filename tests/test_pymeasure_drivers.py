"""Community drivers that labs already use, against an in-process ``serve-sim`` over
pyvisa-py on loopback: pymeasure's ``Agilent33500`` and ``KeysightDSOX1102G`` must work
with no error in ``SYST:ERR?`` and download exactly what the emulator generated (a driver
written to the programming guide cannot tell the emulator from the instrument)."""

from __future__ import annotations

import numpy as np
import pytest

pymeasure = pytest.importorskip("pymeasure")

from pymeasure.instruments.agilent import Agilent33500  # noqa: E402
from pymeasure.instruments.keysight import KeysightDSOX1102G  # noqa: E402

from afm_lab.sim.emulators.server import SimInstrumentServers  # noqa: E402

NO_ERROR = '0,"No error"'


@pytest.fixture(scope="module")
def servers():
    srv = SimInstrumentServers(awg_port=0, scope_port=0, awg_model="33522B", scope_model="DSOX1102G").start()
    try:
        yield srv
    finally:
        srv.stop()


def _open(cls, resource: str, **kw):
    return cls(resource, visa_library="@py", read_termination="\n", write_termination="\n", **kw)


@pytest.fixture
def gen(servers):
    g = _open(Agilent33500, servers.resources["generator"], timeout=30000)  # first drive start: numba warm-up
    g.write("*RST;*CLS")
    yield g
    g.write("OUTP1 OFF;:OUTP2 OFF")
    g.adapter.close()


@pytest.fixture
def scope(servers):
    s = _open(KeysightDSOX1102G, servers.resources["digitizer"])
    s.write("*RST;*CLS")
    yield s
    s.adapter.close()


def _no_errors(inst) -> None:
    assert inst.ask("SYST:ERR?").strip() == NO_ERROR


# ----------------------------------------------------------------------------- Agilent33500
def test_agilent33500_identity_shape_frequency_amplitude_offset_output(servers, gen):
    assert gen.id.split(",")[:2] == ["Keysight Technologies", "33522B"]
    assert gen.shape == "SIN"  # the power-on default
    gen.shape = "SQU"
    gen.shape = "SIN"
    gen.frequency = 295e3
    gen.amplitude = 0.05
    gen.offset = 0.01
    gen.output_load = "INF"
    gen.amplitude_unit = "VPP"
    gen.phase = 30
    assert gen.shape == "SIN" and gen.frequency == pytest.approx(295e3)
    assert gen.amplitude == pytest.approx(0.1)  # 50 mVpp at 50 ohm is 100 mVpp open circuit
    assert gen.offset == pytest.approx(0.02) and gen.phase == pytest.approx(30)
    assert float(gen.output_load) == 9.9e37 and gen.amplitude_unit == "VPP"
    gen.output = True
    assert gen.output is True and servers.plant.generating
    ch = servers.awg.channels[1]
    assert ch.func == "SIN" and ch.freq_hz == pytest.approx(295e3) and ch.vpp_open == pytest.approx(0.1)
    gen.voltage_high = 0.5
    gen.voltage_low = -0.5
    assert gen.amplitude == pytest.approx(1.0) and gen.offset == pytest.approx(0.0, abs=1e-12)
    gen.ch_2.shape = "RAMP"
    gen.ch_2.frequency = 1e3
    assert gen.ch_2.shape == "RAMP" and gen.ch_2.frequency == pytest.approx(1e3)
    gen.output = False
    assert gen.output is False and not servers.plant.generating
    _no_errors(gen)


def test_agilent33500_arb_upload_in_dac_and_float_and_selection(servers, gen):
    gen.data_volatile_clear()
    dac = list(range(-10000, 10000, 20))
    gen.data_arb("ramp", dac, data_format="DAC")
    floats = [round(float(v), 6) for v in np.sin(2 * np.pi * np.arange(500) / 500)]
    gen.data_arb("sine", floats, data_format="float")
    _no_errors(gen)
    stored = servers.awg.channels[1].waveforms
    assert np.array_equal(np.round(stored["RAMP"][1] * 32767), dac)
    assert np.allclose(stored["SINE"][1], floats)
    gen.shape = "ARB"
    gen.arb_file = "ramp"
    gen.arb_srate = 1e6
    gen.arb_advance = "SRAT"
    gen.arb_filter = "STEP"
    assert gen.arb_file.strip('"') == "ramp" and gen.arb_srate == pytest.approx(1e6)
    assert gen.arb_advance == "SRAT" and gen.arb_filter == "STEP"
    gen.output = True
    assert gen.output is True and servers.plant.generating  # (the query orders the check after OUTP)
    _no_errors(gen)


def test_agilent33500_burst_and_bus_trigger(servers, gen):
    gen.shape = "SIN"
    gen.frequency = 100e3
    gen.burst_mode = "TRIG"
    gen.burst_ncycles = 5
    gen.burst_period = 0.01
    gen.trigger_source = "BUS"
    gen.burst_state = True
    gen.output = True
    assert gen.burst_state is True and gen.burst_mode == "TRIG" and gen.burst_ncycles == 5
    assert gen.burst_period == pytest.approx(0.01) and gen.trigger_source == "BUS"
    gen.trigger()  # *TRG;*WAI
    gen.wait_for_trigger(timeout=5)
    _no_errors(gen)
    gen.ext_trig_out = False
    gen.display = "AFM"
    gen.clear_display()
    gen.beep()
    _no_errors(gen)


# ----------------------------------------------------------------------------- DSOX1102G
def _drive(servers) -> None:
    servers.awg.execute(b"*RST;OUTP1:LOAD INF;FREQ 295e3;VOLT 0.05;OUTP1 ON")


def test_dsox1102g_identity_timebase_channel_setup_and_acquisition_settings(servers, scope):
    assert scope.id.split(",")[:2] == ["KEYSIGHT TECHNOLOGIES", "DSOX1102G"]
    scope.timebase_setup(mode="main", offset=0.0, horizontal_range=1e-3)
    assert scope.timebase == {"MODE": "MAIN", "REF": "CENT", "MAIN:RANG": pytest.approx(1e-3), "POS": 0.0}
    scope.timebase_scale = 2e-5
    assert scope.timebase_scale == pytest.approx(2e-5) and scope.timebase_range == pytest.approx(2e-4)
    scope.ch1.setup(bwlimit=False, coupling="dc", display=True, invert=False, label="PD", offset=0.0,
                    probe_attenuation=1, vertical_range=4.0)
    scope.ch2.setup(coupling="dc", display=True, scale=0.02, probe_attenuation=1)
    cfg = scope.ch1.current_configuration
    assert cfg["CHAN"] == 1 and cfg["RANG"] == pytest.approx(4.0) and cfg["COUP"] == "DC"
    assert cfg["PROB"] == 1.0 and cfg["DISP"] is True and cfg["BWL"] is False
    assert scope.ch2.scale == pytest.approx(0.02) and scope.ch2.range == pytest.approx(0.16)
    scope.acquisition_type = "normal"
    scope.acquisition_mode = "realtime"
    assert scope.acquisition_type == "normal" and scope.acquisition_mode == "realtime"
    scope.run()
    scope.stop()
    scope.single()
    scope.default_setup()
    scope.autoscale()
    _no_errors(scope)


def test_dsox1102g_digitize_preamble_and_ascii_download_equal_the_emulators_record(servers, scope):
    _drive(servers)
    scope.timebase_setup(offset=0.0, horizontal_range=1e-4)
    scope.ch1.setup(coupling="dc", vertical_range=4.0, offset=0.0, probe_attenuation=1)
    scope.waveform_source = "channel1"
    scope.waveform_points_mode = "normal"
    scope.waveform_points = 1000
    scope.digitize("channel1")
    pre = scope.waveform_preamble
    assert pre["format"] == "BYTE" and pre["type"] == "NORMAL" and pre["points"] == 1000 and pre["count"] == 1
    assert pre["xincrement"] == pytest.approx(1e-7) and pre["xorigin"] == pytest.approx(-5e-5)
    data = np.array(scope.waveform_data)  # switches to ASCii, strips the 10-byte #8 header
    expected = servers.scope.volts(servers.scope.acquired)
    assert data.size == expected.size == 1000
    assert np.allclose(data, expected, rtol=1e-6, atol=1e-12)
    arr, pre2 = scope.download_data(source="channel1", points=1000)
    assert pre2["format"] == "ASCII" and np.allclose(arr, expected, rtol=1e-6, atol=1e-12)
    _no_errors(scope)


@pytest.mark.parametrize("form, dtype, bits", [("byte", np.uint8, 8), ("word", ">u2", 16)])
def test_dsox1102g_byte_and_word_download_equal_the_emulators_record(servers, scope, form, dtype, bits):
    _drive(servers)
    scope.timebase_setup(offset=0.0, horizontal_range=2e-4)
    scope.ch1.setup(coupling="dc", vertical_range=4.0, offset=0.0, probe_attenuation=1)
    scope.waveform_source = "channel1"
    scope.waveform_points_mode = "normal"
    scope.waveform_points = 2000
    scope.digitize("channel1")
    scope.waveform_format = form
    pre = scope.waveform_preamble
    scope.adapter.connection.timeout = 500  # pymeasure reads the block until a timeout
    codes = scope.binary_values(":WAVeform:DATA?", header_bytes=10, termination_bytes=-1, dtype=dtype)
    scope.adapter.connection.timeout = 6000
    assert codes.size == pre["points"] == 2000
    volts = (codes.astype(float) - pre["yreference"]) * pre["yincrement"] + pre["yorigin"]
    expected = servers.scope.volts(servers.scope.acquired)
    assert pre["yincrement"] == pytest.approx(4.0 / 2**bits)
    assert np.allclose(volts, expected, atol=pre["yincrement"] / 2 + 1e-12)
    _no_errors(scope)


def test_dsox1102g_preamble_and_download_on_a_fresh_server_without_digitize():
    """The driver's ``waveform_preamble`` and ``download_data`` do not digitize: a fresh
    scope is running and answers from the current acquisition."""
    srv = SimInstrumentServers(awg_port=0, scope_port=0, awg_model="33522B", scope_model="DSOX1102G").start()
    try:
        s = _open(KeysightDSOX1102G, srv.resources["digitizer"])
        try:
            pre = s.waveform_preamble
            assert pre["points"] == 1000 and pre["xincrement"] == pytest.approx(1e-6)  # 1 ms on screen
            arr, pre2 = s.download_data(source="channel1", points=1000)
            assert arr.size == pre2["points"] == 1000  # the preamble is read before the switch to ASCii
            assert np.allclose(arr, srv.scope.volts(srv.scope.acquired), rtol=1e-6, atol=1e-12)
            _no_errors(s)
        finally:
            s.adapter.close()
    finally:
        srv.stop()


def test_dsox1102g_stop_freezes_the_data_and_run_takes_new_records(servers, scope):
    _drive(servers)
    scope.timebase_setup(offset=0.0, horizontal_range=1e-5)
    scope.run()
    first, _ = scope.download_data(source="channel2", points=1000)
    t_first = servers.scope.acquired.capture.t0_s
    scope.stop()
    frozen = [scope.download_data(source="channel2", points=1000)[0] for _ in range(2)]
    assert servers.scope.acquired.capture.t0_s >= t_first
    assert np.array_equal(frozen[0], frozen[1])
    t_frozen = servers.scope.acquired.capture.t0_s
    scope.run()
    later, _ = scope.download_data(source="channel2", points=1000)
    assert servers.scope.acquired.capture.t0_s > t_frozen and not np.array_equal(later, frozen[0])
    _no_errors(scope)
