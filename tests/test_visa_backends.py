"""End to end over real pyvisa + pyvisa-py (``ResourceManager("@py")``) against the SCPI
servers of the virtual AFM on 127.0.0.1 (ephemeral ports, wall-clock plant)."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from afm_lab.config.limits import AWG_33500B
from afm_lab.config.settings import InstrumentSettings, RigSettings
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.errors import InstrumentError, InstrumentTimeout, LimitExceeded, NotConnected
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.instruments.base import Digitizer, WaveformGenerator
from afm_lab.instruments.rig import build_rig
from afm_lab.instruments.visa_awg import VisaAwg
from afm_lab.instruments.visa_common import ScpiBackend
from afm_lab.instruments.visa_scope import VisaScope
from afm_lab.sim.physics.linear import transfer_norm
from afm_lab.sim.emulators.server import SimInstrumentServers

AWG_FS = 10e6
AWG_N = 100_000  # 100 Hz frequency resolution
SCOPE_FS = 25e6
SCOPE_N = 250_000  # 10 ms
#: 33500B ``DATA:ARB:DAC`` code of +1.0 (the programming guide; not the emulator's constant).
DAC_FULL_SCALE = 32767


@pytest.fixture(scope="module")
def servers():
    srv = SimInstrumentServers(awg_port=0, scope_port=0).start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture
def sessions(servers, rm):
    opened = []

    def open_(which: str, **kw):
        res = servers.resources["generator" if which == "awg" else "digitizer"]
        s = rm.open_resource(res, read_termination="\n", write_termination="\n", timeout=kw.pop("timeout", 30000))
        opened.append(s)
        return s

    yield open_
    for s in opened:
        s.close()


@pytest.fixture
def backends(servers, rm):
    awg = VisaAwg(servers.resources["generator"], {"timeout_s": 30.0}, resource_manager=rm)
    scope = VisaScope(servers.resources["digitizer"], {"timeout_s": 30.0}, resource_manager=rm)
    yield awg, scope
    awg.close()
    scope.close()


def _interp_gain(f_hz: float, fs_awg: float = AWG_FS) -> float:
    """The virtual AFM interpolates the generator's samples linearly (its reconstruction
    filter): a tone at f comes out scaled by sinc^2(f / fs) (0.3 % at 295 kHz, 10 MS/s)."""
    return float(np.sinc(f_hz / fs_awg) ** 2)


def _tone(volts: np.ndarray, fs: float, f_hz: float) -> complex:
    t = np.arange(volts.size) / fs
    return 2.0 * np.mean(volts * np.exp(-2j * np.pi * f_hz * t))


def _peak_freq(volts: np.ndarray, fs: float, f_guess: float) -> float:
    span = 2 * fs / volts.size
    res = minimize_scalar(lambda f: -abs(_tone(volts, fs, f)), bounds=(f_guess - span, f_guess + span),
                          method="bounded", options={"xatol": 1e-3})
    return float(res.x)


# ----------------------------------------------------------------------------- raw pyvisa
def test_pyvisa_loads_biharmonic_int16_blocks_and_the_scope_sees_the_predicted_orbit(servers, sessions):
    wf = design_biharmonic(295.03e3, 0.025, 0.5, sample_rate_hz=AWG_FS, n_samples=AWG_N, fgen=AWG_33500B)
    assert wf.freq_hz == pytest.approx(295.0e3)  # quantized: 2950 cycles in the record
    codes = np.round(wf.samples_norm * DAC_FULL_SCALE).astype(np.int16)
    assert codes.astype(">i2").tobytes().count(b"\n") > 100  # payload bytes equal to the terminator
    awg = sessions("awg")
    scope = sessions("scope")
    awg.write("*RST;*CLS;:FORM:BORD NORM;:SOUR1:DATA:VOL:CLE")
    awg.write_binary_values("SOUR1:DATA:ARB:DAC bihar,", codes, datatype="h", is_big_endian=True)
    awg.write(f"SOUR1:FUNC ARB;:SOUR1:FUNC:ARB bihar;:SOUR1:FUNC:ARB:SRAT {AWG_FS:g}")
    # The piezo is a high-impedance load: without OUTP1:LOAD INF it would see twice VOLT.
    awg.write(f"OUTP1:LOAD INF;:SOUR1:VOLT {2 * wf.gain_v:.12g};:SOUR1:VOLT:OFFS 0;:OUTP1 ON")
    assert awg.query("SYST:ERR?") == '0,"No error"'
    assert awg.query("OUTP1?;:SOUR1:FUNC:ARB?") == '1;"bihar"'
    _, stored = servers.awg.channels[1].waveforms["BIHAR"]
    assert np.array_equal(np.round(stored * DAC_FULL_SCALE), codes)  # every code arrived
    time.sleep(0.05)  # the cantilever settles in ~2.7 ms (8Q / omega0)

    scope.write("*RST;*CLS")
    span = SCOPE_N / SCOPE_FS  # the scope picks 400 MSa/s for 10 ms and decimates by 16
    scope.write(f":TIM:REF LEFT;:TIM:RANG {span:g};:TIM:POS {span / 10:g};:WAV:POIN:MODE RAW;"
                f":WAV:POIN {SCOPE_N};:CHAN1:RANG 4")
    scope.write(":WAV:SOUR CHAN1;:WAV:FORM WORD;:WAV:BYT LSBF;:DIG CHAN1")
    pre = [float(v) for v in scope.query(":WAV:PRE?").split(",")]
    data = scope.query_binary_values(":WAV:DATA?", datatype="H", is_big_endian=False, container=np.array)
    assert scope.query("SYST:ERR?") == '0,"No error"'
    assert len(pre) == 10 and data.size == SCOPE_N == int(pre[2])
    volts = (data - pre[9]) * pre[7] + pre[8]
    fs = 1.0 / pre[4]
    plant = servers.plant
    cfg = plant.config
    # Frequency: the drive's (quantized) frequency, not the requested one (30 Hz away).
    assert _peak_freq(volts, fs, 295.0e3) == pytest.approx(wf.freq_hz, abs=2.0)
    # Amplitude: what the virtual AFM's steady orbit predicts, and the linear theory.
    amp_nm = abs(_tone(volts, fs, wf.freq_hz)) * cfg.photodiode_nm_per_v
    assert amp_nm == pytest.approx(plant.amplitude_nm(), rel=2e-3)
    beta = wf.freq_hz / cfg.resonance_hz
    lin1 = 0.025 * cfg.drive_gain_nm_per_v * abs(transfer_norm(beta, cfg.q_value)) / cfg.q_value
    lin2 = 0.0125 * cfg.drive_gain_nm_per_v * abs(transfer_norm(2 * beta, cfg.q_value)) / cfg.q_value
    assert amp_nm == pytest.approx(lin1 * _interp_gain(wf.freq_hz), rel=1e-3)
    amp2_nm = abs(_tone(volts, fs, 2 * wf.freq_hz)) * cfg.photodiode_nm_per_v
    assert amp2_nm == pytest.approx(lin2 * _interp_gain(2 * wf.freq_hz), rel=0.02)  # 600x smaller

    # The drive monitor shows what the generator plays: A and A*B at f and 2f.
    span = 50_000 / SCOPE_FS
    scope.write(f":TIM:RANG {span:g};:TIM:POS {span / 10:g};:WAV:POIN 50000;:CHAN2:RANG 0.16;:WAV:SOUR CHAN2;"
                ":DIG CHAN2")
    mon = scope.query_binary_values(":WAV:DATA?", datatype="H", is_big_endian=False, container=np.array)
    pre2 = [float(v) for v in scope.query(":WAV:PRE?").split(",")]
    mon_v = (mon - pre2[9]) * pre2[7] + pre2[8]
    assert abs(_tone(mon_v, fs, wf.freq_hz)) == pytest.approx(0.025 * _interp_gain(wf.freq_hz), rel=2e-4)
    assert abs(_tone(mon_v, fs, 2 * wf.freq_hz)) == pytest.approx(0.0125 * _interp_gain(2 * wf.freq_hz), rel=2e-3)
    awg.write("OUTP1 OFF")
    assert awg.query("SYST:ERR?") == '0,"No error"'


def test_pyvisa_error_cases_answer_and_the_server_keeps_serving(sessions):
    awg = sessions("awg")
    scope = sessions("scope")
    awg.write("*CLS")
    for command, code in [("FOO:BAR", -113), ("SOUR1:VOLT 1e3", -222), ("SOUR1:VOLT ON", -104),
                          ("SOUR1:VOLT 1,2", -108), ("SOUR1:VOLT", -109), ("OUTP1 SIDEWAYS", -224)]:
        awg.write(command)
        assert awg.query("SYST:ERR?").startswith(f"{code},")
        assert awg.query("*IDN?").startswith("Keysight Technologies,33522B,")
    awg.write_raw(b"SOUR1:DATA:ARB:DAC odd,#13\n\n\n\n")  # 3 bytes, all 0x0A: not int16
    assert awg.query("SYST:ERR?").startswith("-161,")
    scope.write("*RST;*CLS;:STOP")
    scope.write(":WAV:DATA?")  # stopped with nothing acquired: no answer, an error instead
    assert scope.query("SYST:ERR?").startswith("-222,")
    scope.write(":ACQ:POIN 1000")  # query only on the InfiniiVision
    assert scope.query("SYST:ERR?").startswith("-113,")
    assert scope.query("*OPC?") == "1"


# ----------------------------------------------------------------------------- backends
def test_backends_implement_the_protocols_and_state_the_benchtop_capabilities(backends):
    awg, scope = backends
    assert isinstance(awg, WaveformGenerator) and isinstance(scope, Digitizer)
    caps = awg.capabilities
    assert not caps.phase_continuous_switching and not caps.scripting
    assert "restarts" in caps.notes and "emulated" in caps.notes
    assert awg.max_sample_rate_hz() == AWG_33500B.max_sample_rate_hz
    assert awg.waveform_quantum_samples() == 1 and awg.min_waveform_samples() == 8
    assert awg.output_limit_v() == 10.0 and awg.memory_samples() == AWG_33500B.memory_samples
    assert awg.idn.split(",")[1] == "33522B" and scope.idn.split(",")[1] == "DSOX3024T"


def test_awg_refuses_bad_requests_before_sending_anything(backends, servers):
    awg, _ = backends
    before = servers.awg.executed
    ok = np.zeros(16)
    with pytest.raises(LimitExceeded):
        awg.write_waveform("w", np.full(16, 1.5))
    with pytest.raises(LimitExceeded):
        awg.write_waveform("w", np.zeros(7))
    with pytest.raises(LimitExceeded):
        awg.write_waveform("w", np.array([np.nan] * 16))
    with pytest.raises(LimitExceeded):
        awg.write_waveform("1bad", ok)
    with pytest.raises(LimitExceeded):
        awg.write_waveform("far_too_long_name", ok)
    with pytest.raises(LimitExceeded):
        awg.write_waveform("big", np.zeros(AWG_33500B.memory_samples + 1))
    with pytest.raises(LimitExceeded):
        awg.configure(1e9, 0.1)
    with pytest.raises(LimitExceeded):
        awg.configure(1e6, 10.5)
    with pytest.raises(LimitExceeded):
        awg.configure(1e6, 1e-4)
    assert servers.awg.executed == before


def test_awg_write_initiate_playing_and_switch_by_restart(backends, servers):
    awg, _ = backends
    wf = design_biharmonic(295e3, 0.025, 0.0, sample_rate_hz=AWG_FS, n_samples=AWG_N // 10, fgen=AWG_33500B)
    awg.configure(AWG_FS, wf.gain_v)
    assert awg.sample_rate_hz() == AWG_FS and awg.gain_v() == pytest.approx(wf.gain_v)
    assert float(servers.awg.channels[1].vpp_open) == pytest.approx(2 * wf.gain_v)
    awg.write_waveform("first", wf.samples_norm, info={"freq_hz": 295e3})
    assert awg.playing() is None and not awg.is_running()
    with pytest.raises(LimitExceeded, match="write_script"):
        awg.initiate()  # no script written: initiate(None) plays the script written last
    awg.write_waveform("second", -wf.samples_norm)
    awg.write_script(burst_script(["first", "second"], trigger=0, script_name="pair"))
    awg.initiate()
    assert awg.is_running() and awg.playing() == "first"
    pb = awg.playback()
    assert (pb.running, pb.script, pb.playing, pb.queued) == (True, "pair", "first", "second")
    assert pb.playing_info == {"freq_hz": 295e3} and pb.queued_info == {}
    assert pb.sample_rate_hz == AWG_FS and pb.gain_v == pytest.approx(wf.gain_v)
    with pytest.raises(LimitExceeded):
        awg.write_waveform("first", wf.samples_norm)  # playing
    with pytest.raises(LimitExceeded):
        awg.configure(AWG_FS, 0.1)  # running
    with pytest.raises(LimitExceeded):
        awg.initiate()
    awg.send_script_trigger(0)  # the next waveform of the script (a restart)
    assert awg.playing() == "second" and awg.playback().queued == "first"
    assert awg.waveform_names() == ["first", "second"]
    awg.abort()
    assert not awg.is_running() and not servers.plant.generating
    assert awg.playback().playing is None and not awg.playback().running
    with pytest.raises(LimitExceeded):
        awg.send_script_trigger(0)
    awg.delete_waveform("second")
    with pytest.raises(LimitExceeded, match="deleted since"):
        awg.initiate()


def test_awg_emulates_burst_scripts_in_software(backends):
    awg, _ = backends
    ramp = np.linspace(-1, 1, 64)
    for name in ("wa", "wb", "wc"):
        awg.write_waveform(name, ramp)
    awg.write_script(burst_script(["wa", "wb", "wc"], trigger=1, script_name="burst"))
    assert awg.script_names() == ["burst"]
    awg.initiate("burst")
    assert awg.playing() == "wa"
    awg.send_script_trigger(1)
    assert awg.playing() == "wb"
    awg.send_script_trigger(0)  # the script does not wait for trigger 0
    assert awg.playing() == "wb"
    awg.send_script_trigger(1)
    awg.send_script_trigger(1)
    assert awg.playing() == "wa"
    with pytest.raises(LimitExceeded):
        awg.delete_waveform("wc")  # the running script uses it
    awg.abort()
    with pytest.raises(LimitExceeded):
        awg.write_script("script s\nrepeat 3\ngenerate wa\nend repeat\nend script")
    with pytest.raises(LimitExceeded):
        awg.write_script("script s\nrepeat forever\ngenerate nosuch\nend repeat\nend script")
    with pytest.raises(LimitExceeded):
        awg.send_script_trigger(7)


def test_awg_delete_frees_memory_once_the_output_is_off(backends, servers, sessions):
    awg, _ = backends
    half = np.zeros(AWG_33500B.memory_samples // 2)
    awg.write_waveform("keep", np.zeros(1000))
    awg.write_waveform("big1", half)
    awg.write_waveform("small", np.zeros(1000))
    awg.write_script(burst_script(["small"]))
    awg.initiate()  # "small" plays
    awg.delete_waveform("big1")
    assert awg.waveform_names() == ["keep", "small"]
    assert awg.memory_used_samples() == 2000 + half.size  # still in the instrument
    with pytest.raises(LimitExceeded):
        awg.write_waveform("big2", half)  # not free until the output is off
    awg.abort()  # frees: clear + re-upload of the kept ones
    assert awg.memory_used_samples() == 2000
    raw = sessions("awg")
    assert raw.query("DATA:VOL:CAT?") == '"keep","small"'
    awg.write_waveform("big2", half)
    with pytest.raises(LimitExceeded):
        awg.delete_waveform("nosuch")


def test_awg_instrument_refusal_becomes_instrument_error(backends, sessions):
    awg, _ = backends
    other = sessions("awg")  # another client fills the memory behind the backend's back
    other.write_binary_values("DATA:ARB:DAC hog,", np.zeros(AWG_33500B.memory_samples, dtype=np.int16),
                              datatype="h", is_big_endian=True)
    assert other.query("SYST:ERR?") == '0,"No error"'
    with pytest.raises(InstrumentError) as err:
        awg.write_waveform("mine", np.zeros(64))
    assert "-223" in str(err.value) and not isinstance(err.value, LimitExceeded)
    assert awg.errors() == []  # drained
    other.write("DATA:VOL:CLE")


def test_closed_backends_raise_not_connected_and_switch_the_output_off(servers, rm):
    awg = VisaAwg(servers.resources["generator"], resource_manager=rm)
    scope = VisaScope(servers.resources["digitizer"], resource_manager=rm)
    awg.write_waveform("w", np.zeros(16))
    awg.write_script(burst_script(["w"]))
    awg.initiate()
    assert servers.awg.channels[1].output
    awg.close()
    scope.close()
    awg.close()  # idempotent
    assert not servers.awg.channels[1].output
    for call in (lambda: awg.playing(), lambda: awg.write_waveform("x", np.zeros(16)),
                 lambda: awg.playback(), lambda: awg.sample_rate_hz(), lambda: awg.waveform_names(),
                 lambda: scope.initiate(), lambda: scope.fetch(0, 1), lambda: scope.record_info(),
                 lambda: scope.abort(), lambda: scope.max_sample_rate_hz()):
        with pytest.raises(NotConnected):
            call()
    # the life cycle is visa_common.ScpiBackend's (the DAQ's too)
    assert isinstance(awg, ScpiBackend) and isinstance(scope, ScpiBackend)
    with pytest.raises(NotConnected, match="generator .* is closed"):
        awg.errors()
    with pytest.raises(NotConnected, match="digitizer .* is closed"):
        scope.errors()


def test_default_visa_library_and_a_missing_one(servers):
    awg = VisaAwg(servers.resources["generator"])  # pyvisa's default, falling back to pyvisa-py
    try:
        assert awg.idn.startswith("Keysight Technologies,") and not awg.is_running()
    finally:
        awg.close()
    with pytest.raises(InstrumentError) as err:
        VisaScope(servers.resources["digitizer"], {"visa_library": "@no_such_visa"})
    assert "@no_such_visa" in str(err.value)


def test_connection_failures_are_instrument_errors(rm):
    dead = socket.socket()
    dead.bind(("127.0.0.1", 0))
    port = dead.getsockname()[1]
    dead.close()  # nothing listens here now
    with pytest.raises(InstrumentError):
        VisaAwg(f"TCPIP::127.0.0.1::{port}::SOCKET", {"timeout_s": 1.0}, resource_manager=rm)
    mute = socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen(1)  # accepts (backlog) but never answers
    try:
        with pytest.raises(InstrumentTimeout):
            VisaScope(f"TCPIP::127.0.0.1::{mute.getsockname()[1]}::SOCKET", {"timeout_s": 0.3}, resource_manager=rm)
    finally:
        mute.close()


def test_scope_acquisition_cycle_status_and_fetch(backends, servers):
    awg, scope = backends
    wf = design_biharmonic(295e3, 0.025, 0.0, sample_rate_hz=AWG_FS, n_samples=AWG_N // 10, fgen=AWG_33500B)
    awg.configure(AWG_FS, wf.gain_v)
    awg.write_waveform("tone", wf.samples_norm)
    awg.write_script(burst_script(["tone"]))
    awg.initiate()
    time.sleep(0.02)
    scope.configure_vertical(4.0, 0.0, "0")
    scope.configure_horizontal(SCOPE_FS, 100_000)
    scope.configure_trigger("software")
    assert scope.acquisition_status() == "idle"
    scope.initiate()
    assert scope.acquisition_status() == "in_progress"  # armed, waiting for the trigger
    with pytest.raises(LimitExceeded):
        scope.fetch(0, 10)  # not triggered yet
    scope.send_software_trigger()
    with pytest.raises(LimitExceeded):
        scope.send_software_trigger()
    t_end = time.monotonic() + 10
    while scope.acquisition_status() != "complete" and time.monotonic() < t_end:
        time.sleep(0.002)
    assert scope.acquisition_status() == "complete"
    whole = scope.fetch(0, 100_000)
    part = scope.fetch(1000, 500)
    assert np.array_equal(part, whole[1000:1500])
    info = scope.record_info()
    assert info.sample_rate_hz == pytest.approx(SCOPE_FS) and info.t0_s > 0
    assert info.vertical_range_vpp == 4.0 and info.channel == "0"
    amp_nm = abs(_tone(whole, SCOPE_FS, wf.freq_hz)) * servers.plant.config.photodiode_nm_per_v
    assert amp_nm == pytest.approx(servers.plant.amplitude_nm(), rel=5e-3)
    with pytest.raises(LimitExceeded):
        scope.fetch(99_999, 2)
    with pytest.raises(LimitExceeded):
        scope.configure_vertical(3.0)
    with pytest.raises(LimitExceeded):
        scope.configure_vertical(4.0, 2.5)
    with pytest.raises(LimitExceeded):
        scope.configure_vertical(4.0, 0.0, "2")
    with pytest.raises(LimitExceeded):
        scope.configure_horizontal(SCOPE_FS, 5_000_000)
    # The drive monitor channel through the same interface.
    scope.configure_vertical(0.16, 0.0, "1")
    scope.configure_trigger("immediate")
    scope.configure_horizontal(SCOPE_FS, 100_000)  # 1180 whole cycles of 295 kHz
    scope.initiate()
    mon = scope.fetch(0, 100_000)
    assert abs(_tone(mon, SCOPE_FS, wf.freq_hz)) == pytest.approx(0.025 * _interp_gain(wf.freq_hz), rel=2e-4)
    # A record longer than the timeout is refused at once.
    scope.configure_horizontal(1e3, 100_000)  # 100 s
    scope.initiate()
    with pytest.raises(InstrumentTimeout):
        scope.fetch(0, 10, timeout_s=0.5)
    scope.abort()
    assert scope.acquisition_status() == "idle"
    awg.abort()


def test_build_rig_with_visa_backends_and_drive_control_restarts(servers):
    res = servers.resources
    settings = RigSettings(InstrumentSettings("visa", res["generator"], {"visa_library": "@py"}),
                           InstrumentSettings("visa", res["digitizer"], {"visa_library": "@py"}),
                           InstrumentSettings("sim"), clock="wall")
    rig = build_rig(settings)
    try:
        assert rig.backend == "generator=visa, digitizer=visa, daq=sim"
        assert isinstance(rig.generator, VisaAwg) and isinstance(rig.digitizer, VisaScope)
        dc = DriveControl(rig)
        wf1 = dc.set(294.9e3, 0.025, 0.5)
        assert rig.generator.playing() == "drivea"
        wf2 = dc.set(290.0e3, 0.02, 0.0)
        # The capability (not the backend type) made DriveControl restart instead of switching.
        assert dc.restarts == 2 and dc.switches == 0
        assert rig.generator.waveform_names() == ["drivea"]
        time.sleep(0.02)
        d = rig.digitizer
        d.configure_vertical(4.0)
        d.configure_horizontal(SCOPE_FS, 100_000)
        d.initiate()
        v = d.fetch(0, 100_000)
        assert _peak_freq(v, SCOPE_FS, 290.0e3) == pytest.approx(wf2.freq_hz, abs=5.0)
        assert wf1.freq_hz != wf2.freq_hz
    finally:
        rig.close()
    assert not servers.awg.channels[1].output
