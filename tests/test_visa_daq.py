"""The benchtop DAQ of ``serve-sim`` and the ``VisaDaq`` backend, end to end over real
pyvisa + pyvisa-py (``ResourceManager("@py")``) on 127.0.0.1 (ephemeral ports, wall-clock
plant): the DAQ fronts the SAME virtual AFM as the AWG, so what the AWG drives is what
the error input reads, and the Z output moves that cantilever's gap."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest

from afm_lab.config.limits import AWG_33500B, DAQ_BENCHTOP, LAB, Z_CHAIN
from afm_lab.config.settings import InstrumentSettings, RigSettings
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.errors import InstrumentError, LimitExceeded, NotConnected
from afm_lab.experiments.zaxis import ZAxis
from afm_lab.instruments.base import AnalogIO
from afm_lab.instruments.rig import build_rig
from afm_lab.instruments.sim_daq import SimDaq
from afm_lab.instruments.visa_awg import VisaAwg
from afm_lab.instruments.visa_common import ScpiSession
from afm_lab.instruments.visa_daq import VisaDaq
from afm_lab.sim.emulators.server import SimInstrumentServers
from afm_lab.sim.plant.config import VirtualAFMConfig
from afm_lab.zcontrol import ZController, ZLoop, default_pi_gains, z_nm_per_daq_v

AWG_FS = 10e6
AWG_N = 100_000  # 100 Hz resolution: the resonance 294.9 kHz is a whole number of cycles
#: Z extension per DAQ volt: x50 amplifier, then the piezo's nm per volt.
NM_PER_DAQ_V = Z_CHAIN.hv_amplifier_gain * Z_CHAIN.piezo_sensitivity_nm_per_v
#: RMS photodiode volts per nm of (first-harmonic) amplitude.
V_PER_NM = 1.0 / LAB.photodiode_nm_per_v / math.sqrt(2.0)
SETTLE_S = 0.05  # cantilever (8Q/omega0 = 2.7 ms) and RMS converter (1 ms) settle well within


@pytest.fixture
def daq(servers, rm):
    backend = VisaDaq(servers.resources["daq"], {"timeout_s": 10.0}, resource_manager=rm)
    yield backend
    backend.close()


@pytest.fixture
def raw(servers, rm):
    s = rm.open_resource(servers.resources["daq"], read_termination="\n", write_termination="\n", timeout=10000)
    yield s
    s.close()


def _drive_at_resonance(servers, rm, free_amplitude_nm: float = 24.0) -> VisaAwg:
    """Play a single tone at the plant's resonance through the VISA AWG."""
    cfg = servers.plant.config
    wf = design_biharmonic(cfg.resonance_hz, free_amplitude_nm / cfg.drive_gain_nm_per_v, 0.0,
                           sample_rate_hz=AWG_FS, n_samples=AWG_N, fgen=AWG_33500B, name="tone")
    awg = VisaAwg(servers.resources["generator"], {"timeout_s": 30.0}, resource_manager=rm)
    awg.configure(wf.sample_rate_hz, wf.gain_v)
    awg.write_waveform(wf.name, wf.samples_norm)
    awg.write_script(burst_script([wf.name]))
    awg.initiate()
    return awg


# ----------------------------------------------------------------------------- protocol
def test_raw_pyvisa_reads_the_error_signal_and_sets_the_z_command(servers, raw):
    plant = servers.plant
    assert raw.query("*IDN?").split(",")[:2] == ["Keysight Technologies", "U2351A"]
    plant.error_setpoint_v = 0.3  # no drive: RMS 0, so the error is minus the setpoint
    # (the idle cantilever's residual RMS is below a microvolt)
    assert float(raw.query("MEAS:VOLT:DC? (@101)")) == pytest.approx(-0.3, abs=1e-6)
    raw.write("ROUT:CHAN:RANG 1.25,(@101)")
    assert float(raw.query("MEAS? (@101)")) == pytest.approx(-0.3, abs=1e-6)
    assert float(raw.query("ROUT:CHAN:RANG? (@101)")) == 1.25
    assert [float(v) for v in raw.query("MEAS? (@101,101)").split(",")] == pytest.approx([-0.3, -0.3], abs=1e-6)
    plant.error_setpoint_v = 2.0
    assert float(raw.query("MEAS? (@101)")) == -1.25  # the input saturates at its range
    raw.write("ROUT:CHAN:POL UNIP,(@101)")
    assert float(raw.query("MEAS? (@101)")) == 0.0  # unipolar: 0 .. range
    raw.write("ROUT:CHAN:POL BIP,(@101);:ROUT:CHAN:RANG 10,(@101)")
    assert float(raw.query("MEAS? (@101)")) == pytest.approx(-2.0, abs=1e-6)
    assert float(raw.query("MEAS? (@102)")) == 0.0  # an input with nothing connected
    raw.write("SOUR:VOLT -0.25,(@201)")
    assert float(raw.query("SOUR:VOLT? (@201)")) == -0.25
    assert plant.z_command_v == -0.25
    assert raw.query("SOUR:VOLT 0.5;SOUR:VOLT?") == "+5.000000000000000E-01"  # list optional
    raw.write("ROUT:SCAN (@101:103);:ACQ:SRAT 2000;:ACQ:POIN 500")
    assert raw.query("ROUT:SCAN?;:ACQ:SRAT?;:ACQ:POIN?") == "(@101,102,103);+2.000000000000000E+03;500"
    assert raw.query("*RST;*OPC?") == "1"
    assert plant.z_command_v == 0.0 and float(raw.query("ROUT:CHAN:RANG?")) == 10.0
    assert raw.query("SYST:ERR?") == '0,"No error"'


def test_every_error_answers_through_syst_err_and_the_server_keeps_serving(servers, raw, rm):
    plant = servers.plant
    raw.write("SOUR:VOLT 0.1,(@201)")
    cases = [
        ("FOO:BAR", -113),
        ("MEAS:CURR? (@101)", -113),
        ("MEAS? (@117)", -224),  # no such input (the U2351A has 101..116)
        ("MEAS? (@201)", -224),  # an output is not an input
        ("SOUR:VOLT 1,(@101)", -224),  # an input is not an output
        ("MEAS? (@1x1)", -104),
        ("MEAS? (@101", -102),  # unterminated list
        ("MEAS? (@101:999999)", -224),
        ("MEAS? 1,(@101)", -108),  # the U2300A's MEAS? takes a channel list only
        ("ROUT:CHAN:RANG 20,(@101)", -224),  # not one of the ranges
        ("ROUT:CHAN:RANG 3,(@101)", -224),
        ("ROUT:CHAN:RANG ON,(@101)", -104),
        ("ROUT:CHAN:POL SIDEWAYS,(@101)", -224),
        ("ROUT:CHAN:RANG (@101)", -109),
        ("ACQ:SRAT 1e9", -222),
        ("SOUR:VOLT 10.5,(@201)", -222),
        ("SOUR:VOLT -11", -222),
        ("SOUR:VOLT ON,(@201)", -104),
        ("SOUR:VOLT 1 HZ,(@201)", -131),
        ("SOUR:VOLT (@201)", -109),
        ("SOUR:VOLT 1,2,(@201)", -108),
        ("SOUR:VOLT? 1", -104),
        ("VOLT:RANG 1,(@101)", -113),  # a 34970A command, not the U2300A's
        ("*IDN 1", -113),  # *IDN is query only
    ]
    for command, code in cases:
        raw.write(command)
        entry = raw.query("SYST:ERR?")
        assert entry.startswith(f"{code},"), (command, entry)
        assert raw.query("SYST:ERR?") == '0,"No error"'
        assert raw.query("*IDN?").startswith("Keysight Technologies,")
    assert plant.z_command_v == pytest.approx(0.1)  # no refused command moved Z
    raw.write_raw(b"MEAS? #15(@10)\n\x00\xff(@\n")  # a block, then raw junk
    codes = [raw.query("SYST:ERR?").split(",")[0] for _ in range(3)]
    assert codes == ["-104", "-101", "0"]  # a block is no range; a control byte
    other = rm.open_resource(servers.resources["daq"], read_termination="\n", write_termination="\n", timeout=10000)
    try:
        assert float(other.query("SOUR:VOLT? (@201)")) == pytest.approx(0.1)
    finally:
        other.close()


# ----------------------------------------------------------------------------- one plant
def test_daq_reads_the_error_of_the_cantilever_the_awg_drives(servers, rm, daq):
    plant = servers.plant
    setpoint_v = 0.5
    plant.error_setpoint_v = setpoint_v
    assert daq.read("ai0") == pytest.approx(-setpoint_v, abs=1e-9)  # nothing drives it yet
    awg = _drive_at_resonance(servers, rm)
    try:
        time.sleep(SETTLE_S)
        err_on = daq.read("ai0")
        # The RMS amplitude of a 24 nm free oscillation (the generator's sinc^2 hold gain
        # at 295 kHz / 10 MS/s is 0.3 %), minus the setpoint: what the virtual AFM says.
        expected = 24.0 * np.sinc(LAB.resonance_hz / AWG_FS) ** 2 * V_PER_NM - setpoint_v
        assert err_on == pytest.approx(expected, rel=2e-3)
        # (read a moment apart: the RMS converter's 2f ripple, ~1.5e-4 V, is in both)
        assert err_on == pytest.approx(plant.rms_amplitude_v() - setpoint_v, abs=5e-4)
        awg.abort()  # output off: the cantilever rings down, the error falls back
        time.sleep(SETTLE_S)
        assert daq.read("ai0") == pytest.approx(-setpoint_v, abs=1e-6)
        awg.initiate()
        time.sleep(SETTLE_S)
        assert daq.read("ai0") == pytest.approx(err_on, abs=5e-4)
    finally:
        awg.close()


def test_writing_the_z_command_moves_that_plants_gap_by_the_expected_nm(servers, daq):
    plant = servers.plant
    gap0 = plant.gap_nm()
    for volts in (0.1, -0.25, 0.0125, 0.0):
        daq.write("ao0", volts)
        assert plant.z_command_v == volts
        assert daq.output_v("ao0") == volts
        # Positive extension moves the sample towards the tip: the gap shrinks.
        assert plant.gap_nm() == pytest.approx(gap0 - volts * NM_PER_DAQ_V, abs=1e-9)
    assert NM_PER_DAQ_V == pytest.approx(400.0)  # 50 x 3520 nm / 440 V


def test_moving_z_in_tapping_changes_the_error_by_the_amplitude_change(servers, rm, daq):
    plant = servers.plant
    awg = _drive_at_resonance(servers, rm)
    try:
        time.sleep(SETTLE_S)
        plant.engage(0.75 * plant.amplitude_nm())  # test set-up on the plant: tapping at 18 nm
        plant.error_setpoint_v = plant.rms_amplitude_v()
        assert daq.read("ai0") == pytest.approx(0.0, abs=5e-4)  # 0 up to the RMS ripple
        amp0 = plant.amplitude_nm()
        daq.write("ao0", 0.5 / NM_PER_DAQ_V)  # sample 0.5 nm towards the tip
        time.sleep(SETTLE_S)
        err = daq.read("ai0")
        damp_nm = plant.amplitude_nm() - amp0
        # Tapping: about 1 nm less amplitude per nm less gap; the error shows exactly that.
        assert damp_nm == pytest.approx(-0.5, abs=0.03)
        assert err == pytest.approx(damp_nm * V_PER_NM, abs=6e-4)
        daq.write("ao0", -0.5 / NM_PER_DAQ_V)  # now 0.5 nm further away than at engage
        time.sleep(SETTLE_S)
        assert daq.read("ai0") / V_PER_NM == pytest.approx(+0.5, abs=0.04)
    finally:
        awg.close()


# ----------------------------------------------------------------------------- backend
def test_visa_daq_implements_analog_io_with_the_benchtop_limits(daq, servers):
    assert isinstance(daq, AnalogIO)
    assert daq.idn.split(",")[:2] == ["Keysight Technologies", "U2351A"]
    assert daq.input_channels() == ["ai0"] and daq.output_channels() == ["ao0"]
    assert daq.output_range_v("ao0") == (DAQ_BENCHTOP.ao_min_v, DAQ_BENCHTOP.ao_max_v) == (-10.0, 10.0)
    assert daq.input_range_v("ai0") == (-10.0, 10.0)
    daq.configure_input_range_v(2.5)
    assert daq.input_range_v("ai0") == (-2.5, 2.5) and servers.daq.range_v[101] == 2.5
    servers.plant.error_setpoint_v = 4.0
    assert daq.read("ai0") == -2.5  # saturates at the range it selected
    assert daq.errors() == []


def test_visa_daq_refuses_bad_requests_before_sending_anything(daq, servers):
    before = servers.daq.executed
    for call in (lambda: daq.write("ao0", 10.5), lambda: daq.write("ao0", -10.01),
                 lambda: daq.write("ao0", float("nan")), lambda: daq.write("ao0", "1"),
                 lambda: daq.write("ao1", 0.0), lambda: daq.write("ai0", 0.0), lambda: daq.read("ai1"),
                 lambda: daq.read("ao0"), lambda: daq.output_v("ai0"), lambda: daq.input_range_v("ai3"),
                 lambda: daq.output_range_v("ao2"), lambda: daq.configure_input_range_v(3.0)):
        with pytest.raises(LimitExceeded):
            call()
    assert servers.daq.executed == before
    with pytest.raises(LimitExceeded):
        VisaDaq(servers.resources["daq"], {"ai_range_v": 7.0})  # before connecting


def test_refused_query_raises_the_instruments_error_not_a_bare_timeout(servers, rm):
    session = ScpiSession(servers.resources["daq"], resource_manager=rm, timeout_s=0.3)
    try:
        with pytest.raises(InstrumentError, match="-224"):
            session.query_float("MEAS? (@117)")  # refused: no answer, the queue says why
        with pytest.raises(InstrumentError, match="not a number"):
            session.query_float("*IDN?")
        assert session.query_float("*OPC?") == 1.0
    finally:
        session.close()


def test_instrument_refusal_becomes_instrument_error(daq, servers, raw):
    raw.write("SYST:ERR?;FOO")  # another client's error stays in that client's queue
    raw.read()
    daq.write("ao0", 0.1)
    daq._io.write("FOO")  # this session's own refusal
    with pytest.raises(InstrumentError, match="-113") as err:
        daq.write("ao0", 0.2)
    assert not isinstance(err.value, LimitExceeded)
    assert daq.errors() == []
    daq.write("ao0", 0.2)
    assert servers.plant.z_command_v == 0.2


def test_quantized_plant_gives_16_bit_codes_both_ways(rm):
    srv = SimInstrumentServers(awg_port=0, scope_port=0, config=VirtualAFMConfig(quantize=True)).start()
    try:
        daq = VisaDaq(srv.resources["daq"], {"ai_range_v": 1.25}, resource_manager=rm)
        try:
            daq.write("ao0", 0.123456)
            lsb_out = 20.0 / (2**16 - 1)
            out = daq.output_v("ao0")
            assert out != 0.123456 and abs(out - 0.123456) <= lsb_out / 2
            assert round((out + 10.0) / lsb_out, 6) == round((out + 10.0) / lsb_out)
            assert srv.plant.z_command_v == pytest.approx(out, abs=1e-15)  # the plant gets the code
            srv.plant.error_setpoint_v = 0.3
            lsb_in = 2.5 / (2**16 - 1)
            value = daq.read("ai0")
            assert abs(value + 0.3) <= lsb_in / 2 and value != -0.3
        finally:
            daq.close()
    finally:
        srv.stop()


def test_closed_daq_raises_not_connected_and_keeps_its_output(servers, rm):
    daq = VisaDaq(servers.resources["daq"], resource_manager=rm)
    daq.write("ao0", 0.05)
    daq.close()
    daq.close()  # idempotent
    assert servers.plant.z_command_v == 0.05  # like DAQmx: the output keeps its last value
    for call in (lambda: daq.read("ai0"), lambda: daq.write("ao0", 0.0), lambda: daq.output_v(),
                 lambda: daq.errors(), lambda: daq.configure_input_range_v(10.0)):
        with pytest.raises(NotConnected):
            call()


def test_default_daq_port_is_the_scpi_default_unless_the_others_are_ephemeral():
    from afm_lab.config.limits import SCPI

    fixed = SimInstrumentServers()  # not started: nothing is bound
    assert fixed.daq_server.port == SCPI.daq_port == 5027
    assert fixed.awg_server.port == SCPI.awg_port and fixed.scope_server.port == SCPI.scope_port
    assert SimInstrumentServers(awg_port=0, scope_port=0).daq_server.port == 0
    assert SimInstrumentServers(awg_port=0, scope_port=0, daq_port=6001).daq_server.port == 6001


# ----------------------------------------------------------------------------- rig
def _visa_settings(servers, daq_backend: str = "visa") -> RigSettings:
    res = servers.resources
    opts = {"visa_library": "@py"}
    daq = InstrumentSettings("visa", res["daq"], opts) if daq_backend == "visa" else InstrumentSettings("sim")
    return RigSettings(InstrumentSettings("visa", res["generator"], opts),
                       InstrumentSettings("visa", res["digitizer"], opts), daq, clock="wall")


def test_mixed_visa_and_sim_rig_warns_that_the_daq_runs_another_plant(servers, caplog):
    with caplog.at_level(logging.WARNING, logger="afm_lab.instruments"):
        rig = build_rig(_visa_settings(servers, daq_backend="sim"))
    try:
        assert isinstance(rig.daq, SimDaq) and rig.daq.plant is not servers.plant
        assert any("local virtual AFM" in r.getMessage() for r in caplog.records)
    finally:
        rig.close()


def test_z_loop_on_a_full_visa_rig_holds_the_amplitude_against_drift(servers):
    rig = build_rig(_visa_settings(servers))
    plant = servers.plant
    try:
        assert rig.backend == "visa" and isinstance(rig.daq, VisaDaq) and rig.plant is None
        cfg = plant.config
        wf = design_biharmonic(cfg.resonance_hz, 24.0 / cfg.drive_gain_nm_per_v, 0.0, sample_rate_hz=AWG_FS,
                               n_samples=AWG_N, fgen=AWG_33500B, name="tone")
        rig.generator.configure(wf.sample_rate_hz, wf.gain_v)
        rig.generator.write_waveform(wf.name, wf.samples_norm)
        rig.generator.write_script(burst_script([wf.name]))
        rig.generator.initiate()
        time.sleep(SETTLE_S)
        plant.engage(0.75 * plant.amplitude_nm())  # test set-up on the server's plant
        plant.error_setpoint_v = plant.rms_amplitude_v()
        amp_set_nm = plant.amplitude_nm()
        drift_nm_per_s = 2.0  # 10x the thesis's worst case (section 2.4)
        # A loop fast enough to show holding within a few seconds: 0.1 s feedback filter
        # (the default 2 s loop is kept slow for the step experiments).
        tau_s = 0.1
        kp, ki = default_pi_gains(filter_tau_s=tau_s)
        loop = ZLoop(rig, ZController.from_pi(kp, ki, LAB.zloop_period_s, filter_tau_s=tau_s))
        # The drift's start on the loop's own time base (rig.clock), so what it
        # accumulated by any tick is known exactly, however late that tick ran.
        plant.set_drift_nm_per_s(drift_nm_per_s)
        t_drift0_s = rig.clock.now()
        loop.start()
        time.sleep(3.0)
        # Stop the drift first: after that nothing moves the gap, so the ground-truth
        # amplitude below does not depend on how long stop() and the checks take.
        plant.set_drift_nm_per_s(0.0)
        t_drift1_s = rig.clock.now()
        time.sleep(0.5)  # the fast loop settles the last ramp error (~5 filter constants)
        report = loop.stop()
        h = loop.history()
        assert report.fault is None and report.ticks >= 20  # ~115 at 30 ms; a swamped machine skips some
        during = h["t_s"] < t_drift1_s
        late = during & (h["t_s"] > t_drift0_s + 1.5)
        assert np.count_nonzero(late) >= 5
        # The loop took up the drift with the Z piezo: at the last tick of the drift the
        # Z extension equals the drift accumulated up to then (opposite sign: retract).
        i_last = np.flatnonzero(during)[-1]
        z_nm = h["output_v"][i_last] * z_nm_per_daq_v()
        drift_nm = drift_nm_per_s * (h["t_s"][i_last] - t_drift0_s)
        assert z_nm == pytest.approx(-drift_nm, abs=0.1 * drift_nm_per_s * 3.0)
        # A type-1 loop follows the drift ramp with a constant error: the integrator
        # supplies Z at the drift rate, nm_per_v x ki x e = drift (0.006 V = 0.13 nm),
        # per tick that actually ran (late ticks skip deadlines: fewer integrator steps
        # per second, a proportionally larger error).
        t_late = h["t_s"][late]
        ticks_per_period = (np.count_nonzero(late) - 1) * LAB.zloop_period_s / (t_late[-1] - t_late[0])
        e_ss_v = drift_nm_per_s / (z_nm_per_daq_v() * ki)
        assert e_ss_v / V_PER_NM < 0.15
        assert np.median(h["error_v"][late]) == pytest.approx(-e_ss_v / ticks_per_period, rel=0.2)
        # Every tick close to the setpoint amplitude: open loop it would have lost ~6 nm
        # (tapping sensitivity ~1). A tick that starts late lets the drift run for its
        # whole gap from the previous one; that bounds the error (+0.2 nm ripple/slope).
        worst_gap_s = float(np.nanmax(h["period_s"][late]))
        bound_nm = e_ss_v / V_PER_NM / min(ticks_per_period, 1.0) + drift_nm_per_s * worst_gap_s + 0.2
        assert np.max(np.abs(h["error_v"][late])) / V_PER_NM < bound_nm
        # Ground truth on the server's plant after the settle: back at the setpoint.
        assert plant.amplitude_nm() == pytest.approx(amp_set_nm, abs=0.25)
        # The loop read what the server's plant says and wrote what it received.
        assert plant.z_command_v == pytest.approx(loop.controller.last_output_v, abs=1e-12)
        assert ZAxis(rig).z_v == pytest.approx(plant.z_command_v, abs=1e-12)  # read-back via SOUR:VOLT?
    finally:
        plant.set_drift_nm_per_s(0.0)
        rig.close()
    assert not servers.awg.channels[1].output


def test_daq_opened_on_the_wrong_instrument_fails_clearly_and_closes_its_session(servers, rm):
    with pytest.raises(InstrumentError, match="failed") as err:
        VisaDaq(servers.resources["generator"], {"reset": False}, resource_manager=rm)  # the AWG port
    assert "-10" in str(err.value)  # the AWG refused the channel-list syntax (-102 / -113)
    t_end = time.monotonic() + 5.0
    while servers.awg_server.client_count and time.monotonic() < t_end:
        time.sleep(0.01)
    assert servers.awg_server.client_count == 0  # the failed open closed its session


def test_approach_on_a_full_visa_rig_engages_the_servers_cantilever(rm):
    from afm_lab.experiments.approach import Approach, ApproachParams
    from afm_lab.instruments.sim_positioner import SimPositioner

    srv = SimInstrumentServers(awg_port=0, scope_port=0, config=VirtualAFMConfig(initial_gap_nm=2400.0)).start()
    try:
        rig = build_rig(_visa_settings(srv))
        # No SCPI instrument moves the coarse motor (the Nanoscope drives it): a stand-in
        # on the server's plant, so the approach moves the cantilever the VISA
        # instruments drive, record and Z-control.
        rig.positioner = SimPositioner(plant=srv.plant)
        proc = Approach(ApproachParams(freq_hz=294.9e3, drive_v=0.025, setpoint_fraction=0.7, handover_s=2.0))
        try:
            res = proc.run(rig)
            assert res.engaged and res.coarse_steps >= 1
            assert res.loop_fraction == pytest.approx(0.7, abs=0.01)  # measured through the VISA scope
            report = proc.zloop.stop()
            assert report.fault is None
            # Ground truth on the server's plant: the amplitude the loop holds, with the Z
            # command the VISA DAQ wrote.
            assert srv.plant.amplitude_nm() / 24.0 == pytest.approx(0.7, abs=0.01)
            assert srv.plant.z_command_v == pytest.approx(proc.zloop.controller.last_output_v, abs=1e-12)
        finally:
            if proc.zloop is not None:
                proc.zloop.stop()
            rig.close()
    finally:
        srv.stop()


def test_one_daq_shared_by_two_threads_never_mixes_up_answers(servers, daq):
    import threading

    servers.plant.error_setpoint_v = 0.3  # reads are -0.3 V; outputs are written > 0
    written = [0.01 * (1 + k % 5) for k in range(150)]
    problems: list[str] = []

    def writer():
        try:
            for v in written:
                daq.write("ao0", v)
        except Exception as exc:  # noqa: BLE001 - reported below
            problems.append(repr(exc))

    def reader():
        try:
            for _ in range(150):
                err = daq.read("ai0")
                out = daq.output_v("ao0")
                if abs(err + 0.3) > 1e-6 or not (out == 0.0 or min(abs(out - v) for v in written) < 1e-12):
                    problems.append(f"read {err!r}, output {out!r}")
        except Exception as exc:  # noqa: BLE001
            problems.append(repr(exc))

    threads = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert problems == []
    assert daq.output_v("ao0") == written[-1] and daq.errors() == []
