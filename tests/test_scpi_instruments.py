"""The simulated 33500B AWG and InfiniiVision scope, in process on a virtual clock: power-on
defaults, command semantics, the load setting's physics, what drives the plant, clamping
and every error case through SYST:ERR?."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.sim.emulators import awg as awg_mod
from afm_lab.sim.emulators.awg import Awg33500
from afm_lab.sim.emulators.scope import InfiniiVisionScope, ladder_rate
from afm_lab.sim.plant.config import VirtualAFMConfig
from afm_lab.sim.plant.virtual_afm import VirtualAFM

FS = 10e6
N = 10_000
CYCLES = 295  # 295 kHz at 10 MS/s and 10 000 samples
DAC = 32767


def _block(payload: bytes) -> bytes:
    digits = str(len(payload)).encode()
    return b"#" + str(len(digits)).encode() + digits + payload


@pytest.fixture
def rig():
    clock = VirtualClock()
    plant = VirtualAFM(VirtualAFMConfig(), clock)
    return clock, plant, Awg33500(plant), InfiniiVisionScope(plant)


def _q(inst, text: str) -> str:
    return inst.execute(text.encode()).decode().strip()


def _errors(inst) -> list[int]:
    out = []
    while True:
        entry = _q(inst, "SYST:ERR?")
        code = int(entry.split(",")[0])
        if code == 0:
            return out
        out.append(code)


def _cosine_codes(cycles: int = CYCLES, n: int = N, amp: float = 1.0) -> np.ndarray:
    return np.round(amp * np.cos(2 * np.pi * cycles * np.arange(n) / n) * DAC).astype(np.int16)


def _load(awg, name: str, codes: np.ndarray, order: str = ">") -> None:
    awg.execute(f"SOUR1:DATA:ARB:DAC {name},".encode() + _block(codes.astype(order + "i2").tobytes()))


def _record(scope, ch: int, n: int, fs: float, rng_v: float) -> np.ndarray:
    """Digitize ``n`` points at ``fs`` on ``ch`` (WORD) and return volts."""
    span = n / fs
    scope.execute(f":TIM:REF LEFT;:TIM:RANG {span:.15g};:TIM:POS {span / 10:.15g};:WAV:POIN:MODE RAW;"
                  f":WAV:POIN {n};:CHAN{ch}:RANG {rng_v};:WAV:SOUR CHAN{ch};:WAV:FORM WORD;:DIG CHAN{ch}".encode())
    return _decode(scope, scope.execute(b":WAV:DATA?"))


def _decode(scope, raw: bytes) -> np.ndarray:
    pre = [float(v) for v in _q(scope, ":WAV:PRE?").split(",")]
    assert raw[:2] == b"#8"  # the InfiniiVision's header is always #8 + 8 digits
    payload = raw[10:10 + int(raw[2:10])]
    form = int(pre[0])
    if form == 4:
        return np.array([float(v) for v in payload.decode().split(",")])
    order = _q(scope, ":WAV:BYT?")
    dtype = "u1" if form == 0 else ((">" if order == "MSBF" else "<") + "u2")
    codes = np.frombuffer(payload, dtype=dtype).astype(float)
    return (codes - pre[9]) * pre[7] + pre[8]


def _tone(volts: np.ndarray, fs: float, f: float) -> complex:
    t = np.arange(volts.size) / fs
    return 2 * np.mean(volts * np.exp(-2j * np.pi * f * t))


# ----------------------------------------------------------------------------- AWG
def test_awg_identity_and_power_on_defaults_of_the_33500b(rig):
    _, plant, awg, _ = rig
    maker, model, serial, firmware = _q(awg, "*IDN?").split(",")
    assert (maker, model) == ("Keysight Technologies", "33522B") and serial and firmware
    assert _q(awg, "FUNC?;OUTP1?;OUTP1:LOAD?;VOLT:UNIT?;BURS:STAT?;TRIG1:SOUR?") == \
        "SIN;0;+5.000000000000000E+01;VPP;0;IMM"
    assert float(_q(awg, "FREQ?")) == 1e3 and float(_q(awg, "VOLT?")) == 0.1
    assert float(_q(awg, "VOLT:OFFS?")) == 0.0 and float(_q(awg, "PHAS?")) == 0.0
    assert float(_q(awg, "SOUR1:FUNC:ARB:SRAT?")) == 40e3
    assert float(_q(awg, "FUNC:ARB:SRAT? MAX")) == 250e6
    assert _q(awg, "FUNC:ARB:ADV?;FUNC:ARB:FILT?;FORM:BORD?") == "SRAT;NORM;NORM"
    assert _q(awg, "FUNC:ARB?").endswith('EXP_RISE.ARB"')
    assert not plant.generating and _errors(awg) == []


@pytest.mark.parametrize("model, channels, srate", [("33511B", 1, 160e6), ("33522B", 2, 250e6)])
def test_awg_model_sets_identity_channels_and_limits(model, channels, srate):
    awg = Awg33500(VirtualAFM(clock=VirtualClock()), model)
    assert _q(awg, "*IDN?").split(",")[1] == model
    assert float(_q(awg, "FUNC:ARB:SRAT? MAX")) == srate
    awg.execute(b"SOUR2:FREQ 5e3")
    assert _errors(awg) == ([] if channels == 2 else [-114])
    with pytest.raises(ValueError, match="33500B|one of"):
        Awg33500(VirtualAFM(clock=VirtualClock()), "33999X")


def test_awg_default_sine_drives_the_cantilever_at_twice_volt_with_the_50_ohm_setting(rig):
    """A real 33500B powers up at a 50 ohm load setting: into the high-impedance piezo the
    output is twice VOLT. OUTP:LOAD INF makes VOLT the voltage at the piezo."""
    clock, plant, awg, scope = rig
    f = 295e3
    awg.execute(f"FREQ {f:g};VOLT 0.025;:OUTP1 ON".encode())  # default function: SIN
    assert plant.generating and _errors(awg) == []
    clock.advance(0.01)
    mon = _record(scope, 2, 20_000, 25e6, 0.16)
    assert abs(_tone(mon, 25e6, f)) == pytest.approx(0.025, rel=2e-3)  # 25 mVpp displayed = 50 mVpp open
    awg.execute(b"OUTP1:LOAD INF")
    assert float(_q(awg, "VOLT?")) == pytest.approx(0.05)  # the display rescales, the output stays
    awg.execute(b"VOLT 0.025")
    clock.advance(0.01)
    mon = _record(scope, 2, 20_000, 25e6, 0.16)
    assert abs(_tone(mon, 25e6, f)) == pytest.approx(0.0125, rel=2e-3)
    # the cantilever answers the sine like any drive: the steady orbit's amplitude
    clock.advance(0.05)
    pd = _record(scope, 1, 100_000, 25e6, 4.0)
    amp_nm = abs(_tone(pd, 25e6, f)) * plant.config.photodiode_nm_per_v
    assert amp_nm == pytest.approx(plant.amplitude_nm(), rel=5e-3)
    awg.execute(b"OUTP1 OFF")
    assert not plant.generating


def test_awg_volt_units_levels_and_clipping_with_minus_222(rig):
    _, _, awg, _ = rig
    awg.execute(b"VOLT 30")  # 10 Vpp is the most into 50 ohm
    assert _errors(awg) == [-222] and float(_q(awg, "VOLT?")) == 10.0
    awg.execute(b"OUTP:LOAD INF;VOLT 1;VOLT:OFFS 12")
    assert _errors(awg) == [-222] and float(_q(awg, "VOLT:OFFS?")) == pytest.approx(9.5)
    awg.execute(b"VOLT:OFFS 0;VOLT:HIGH 2;VOLT:LOW -1")
    assert float(_q(awg, "VOLT?")) == pytest.approx(3.0) and float(_q(awg, "VOLT:OFFS?")) == pytest.approx(0.5)
    awg.execute(b"VOLT:UNIT VRMS;VOLT 1")
    assert float(_q(awg, "VOLT:UNIT VPP;VOLT?")) == pytest.approx(2 * math.sqrt(2))
    awg.execute(b"VOLT:UNIT DBM")  # dBm needs a resistance
    assert _errors(awg) == [-221]
    awg.execute(b"OUTP:LOAD 50;VOLT:UNIT DBM;VOLT 10")  # 10 dBm into 50 ohm: 2 Vpp sine
    assert float(_q(awg, "VOLT:UNIT VPP;VOLT?")) == pytest.approx(2.0, rel=1e-3)
    assert _errors(awg) == []


def test_awg_burst_bus_trigger_plays_n_cycles_after_trg(rig):
    clock, plant, awg, scope = rig
    awg.execute(b"OUTP1:LOAD INF;FREQ 100e3;VOLT 1;BURS:MODE TRIG;BURS:NCYC 5;TRIG1:SOUR BUS;BURS:STAT ON;"
                b":OUTP1 ON")
    assert _errors(awg) == [] and _q(awg, "BURS:STAT?;BURS:NCYC?;TRIG1:SOUR?") == \
        "1;+5.000000000000000E+00;BUS"
    clock.advance(1e-3)
    idle = _record(scope, 2, 2000, 10e6, 4.0)
    assert np.ptp(idle) < 0.05  # waiting for the trigger: the output sits at the offset
    awg.execute(b"*TRG")
    mon = _record(scope, 2, 2000, 10e6, 4.0)  # 200 us: the 50 us burst and the idle after it
    assert np.ptp(mon) == pytest.approx(1.0, abs=0.05)
    assert np.ptp(mon[-500:]) < 0.05
    awg.execute(b"BURS:STAT OFF;FUNC:ARB:ADV TRIG;FUNC:ARB:FILT STEP")
    assert _q(awg, "FUNC:ARB:ADV?;FUNC:ARB:FILT?") == "TRIG;STEP" and _errors(awg) == []


def test_awg_loaded_arb_drives_the_cantilever_and_switching_restarts(rig):
    clock, plant, awg, scope = rig
    _load(awg, "drv", _cosine_codes())
    awg.execute(b"OUTP1:LOAD INF;SOUR1:FUNC ARB;FUNC:ARB drv;FUNC:ARB:SRAT 1e7;:SOUR1:VOLT 0.05;:OUTP1 ON")
    assert _errors(awg) == []
    assert plant.generating and _q(awg, "OUTP1?") == "1" and _q(awg, "FUNC:ARB?") == '"drv"'
    assert _q(awg, "FUNC:ARB:POIN?") == str(N) and _q(awg, "DATA:VOL:CAT?") == '"drv"'
    assert int(_q(awg, "DATA:VOL:FREE?")) == 1_000_000 - N
    assert plant.free_amplitude_nm > 1.0
    awg.execute(b"OUTP1 OFF")
    assert not plant.generating


def test_awg_text_upload_accepted_up_to_the_memory_and_refused_beyond(rig):
    _, _, awg, _ = rig
    n = 1_000_000
    codes = ((np.arange(n) % 2000) - 1000).astype(np.int64)
    text = b"DATA:ARB:DAC big, " + b", ".join(str(c).encode() for c in codes.tolist())
    assert len(text) > 1 << 20  # more than the 1 MiB the old emulator took
    awg.execute(text)
    assert _errors(awg) == [] and int(_q(awg, "DATA:VOL:FREE?")) == 0
    stored = awg.channels[1].waveforms["BIG"][1]
    assert np.array_equal(np.round(stored * DAC), codes)
    awg.execute(b"DATA:ARB:DAC more, 1, 2, 3, 4, 5, 6, 7, 8")
    assert _errors(awg) == [-223]
    awg.execute(b"DATA:ARB fl, 0.5, -0.5, 1, -1, 0, 0.25, 0.125, 1e-3")
    assert _errors(awg) == [-223]
    awg.execute(b"DATA:VOL:CLE;DATA:ARB fl, 0.5, -0.5, 1, -1, 0, 0.25, 0.125, 1e-3")
    assert _errors(awg) == [] and _q(awg, "DATA:VOL:CAT?") == '"fl"'


def test_awg_float_block_swap_order_and_dac_integer_list(rig):
    _, _, awg, _ = rig
    values = np.linspace(-1, 1, 16).astype("<f4")
    awg.execute(b"FORM:BORD SWAP;:DATA:ARB fl," + _block(values.tobytes()))
    awg.execute(b"DATA:ARB:DAC il,1,2,3,4,5,6,7,-32768")
    assert _errors(awg) == []
    assert np.allclose(awg.channels[1].waveforms["FL"][1], values)
    assert awg.channels[1].waveforms["IL"][1][-1] == -1.0


def test_awg_reset_turns_output_off_keeps_memory_and_restores_defaults(rig):
    _, plant, awg, _ = rig
    _load(awg, "a", _cosine_codes())
    awg.execute(b"OUTP:LOAD INF;FUNC ARB;FUNC:ARB a;:OUTP1 ON;:VOLT 1")
    assert plant.generating
    awg.execute(b"*RST")
    assert not plant.generating and _q(awg, "OUTP1?;FUNC?;OUTP:LOAD?") == "0;SIN;+5.000000000000000E+01"
    assert _q(awg, "DATA:VOL:CAT?") == '"a"'


@pytest.mark.parametrize("message, code", [
    (b"FOO:BAR 1", -113),
    (b"SOUR1:VOLT:BOGUS?", -113),
    (b"SOUR3:VOLT 1", -114),
    (b"SOUR1:VOLT ON", -104),
    (b"SOUR1:VOLT 1,2", -108),
    (b"SOUR1:VOLT", -109),
    (b"SOUR1:VOLT 1 MHZ", -131),
    (b"SOUR1:VOLT 1 2", -103),
    (b"\x80\xff\x00", -101),
    (b"ABCDEFGHIJKLMN 1", -112),
    (b"*IDN? 1", -108),
    (b"*BOGUS", -113),
    (b"SOUR1:FUNC:ARB:SRAT 1e12", -222),  # clipped to 250 MSa/s
    (b"SOUR1:FUNC WAVY", -224),
    (b"SOUR1:FUNC:ARB nosuch", -224),
    (b"SOUR1:FUNC:ARB 5", -104),
    (b"OUTP1 MAYBE", -224),
    (b"OUTP1 'ON'", -104),
    (b"OUTP1:LOAD 0", -222),  # clipped to 1 ohm
    (b"FREQ 1e9", -222),
    (b"FORM:BORD BIG", -224),
    (b"SOUR1:DATA:ARB w,0.5,0.5", -222),  # fewer than 8 points
    (b"SOUR1:DATA:ARB w,0.1,0.2,0.3,0.4,0.5,0.6,0.7,1.5", -222),
    (b"SOUR1:DATA:ARB w,0.1,ON,0,0,0,0,0,0", -104),
    (b"SOUR1:DATA:ARB 'name_13_chars',0,0,0,0,0,0,0,0", -224),
    (b"SOUR1:DATA:ARB waytoolongname12,0,0,0,0,0,0,0,0", -141),  # character data > 12
    (b"SOUR1:DATA:ARB w", -109),
    (b"SOUR1:DATA:ARB:DAC w,40000,0,0,0,0,0,0,0", -222),
    (b"SOUR1:DATA:ARB:DAC w,1.5,0,0,0,0,0,0,0", -104),
    (b"SOUR1:DATA:ARB:DAC w,#13\n\n\n", -161),
    (b"BURS:STAT ON;FUNC DC;BURS:STAT ON", -221),
])
def test_awg_error_cases_answer_through_syst_err(rig, message, code):
    _, _, awg, _ = rig
    awg.execute(message)
    assert code in _errors(awg), message
    assert _q(awg, "*IDN?").startswith("Keysight Technologies,")  # still serving


def test_error_queue_overflow_gives_minus_350(rig):
    _, _, awg, _ = rig
    depth = awg_mod.ERROR_QUEUE_DEPTH
    for _ in range(depth + 5):
        awg.execute(b"NOPE")
    codes = _errors(awg)
    assert len(codes) == depth and codes[:-1] == [-113] * (depth - 1) and codes[-1] == -350
    awg.execute(b"NOPE;*CLS")
    assert _errors(awg) == [-113]  # a command error skips the rest of the message
    awg.execute(b"VOLT 100;*CLS")
    assert _errors(awg) == []  # an execution error does not: *CLS ran


# ----------------------------------------------------------------------------- scope
def test_scope_identity_defaults_and_query_only_acquisition_settings(rig):
    _, _, _, scope = rig
    maker, model, _, _ = _q(scope, "*IDN?").split(",")
    assert (maker, model) == ("KEYSIGHT TECHNOLOGIES", "DSOX3024T")
    assert _q(scope, ":TIM?") == ":TIM:MODE MAIN;REF CENT;MAIN:RANG +1.00E-03;POS +0.0E+00"
    assert _q(scope, ":ACQ:TYPE?;:ACQ:MODE?;:WAV:FORM?;:WAV:POIN:MODE?;:WAV:UNS?") == "NORM;RTIM;BYTE;NORM;1"
    # 1 ms on screen, 4 Mpts of memory: the 5 GSa/s maximum is the limit
    assert float(_q(scope, ":ACQ:SRAT?")) == 4e9 and _q(scope, ":ACQ:POIN?") == "4000000"
    scope.execute(b":ACQ:SRAT 1e6;:ACQ:POIN 100")
    assert _errors(scope) == [-113]
    assert _q(scope, ":CHAN1?").startswith(":CHAN1:RANG +8.00E+00;OFFS +0.00000E+00;COUP DC;IMP ONEM;DISP 1;")


def test_scope_sample_rate_follows_the_timebase_and_memory():
    assert ladder_rate(1e8 * (1 - 1e-15)) == 1e8 and ladder_rate(3e8) == 2.5e8 and ladder_rate(7e6) == 5e6
    scope = InfiniiVisionScope(VirtualAFM(clock=VirtualClock()), "DSO-X 2024A")  # 100 kpts, 2 GSa/s
    scope.execute(b":TIM:RANG 4e-3")
    assert float(_q(scope, ":ACQ:SRAT?")) == 25e6 and _q(scope, ":ACQ:POIN?") == "100000"
    scope.execute(b":TIM:SCAL 1e-12")  # clamped to the fastest time base, silently
    assert float(_q(scope, ":TIM:SCAL?")) == 2e-9 and _errors(scope) == []


def test_scope_vertical_settings_clamp_silently(rig):
    _, _, _, scope = rig
    scope.execute(b":CHAN1:SCAL 100")
    assert float(_q(scope, ":CHAN1:SCAL?")) == 5.0
    scope.execute(b":CHAN1:RANG 1e-6")
    assert float(_q(scope, ":CHAN1:RANG?")) == pytest.approx(8e-3)
    scope.execute(b":CHAN1:OFFS 10")  # +/-2 V below 200 mV/div
    assert float(_q(scope, ":CHAN1:OFFS?")) == 2.0
    scope.execute(b":CHAN1:SCAL 1;:CHAN1:OFFS 100")  # +/-40 V from 200 mV/div
    assert float(_q(scope, ":CHAN1:OFFS?")) == 40.0
    scope.execute(b":CHAN1:PROB 10")
    assert float(_q(scope, ":CHAN1:SCAL?")) == 10.0 and float(_q(scope, ":CHAN1:PROB?")) == 10.0
    assert _errors(scope) == []


def test_scope_preamble_block_header_and_formats_agree(rig):
    clock, plant, awg, scope = rig
    awg.execute(b"OUTP:LOAD INF;FREQ 295e3;VOLT 0.05;OUTP ON")
    clock.advance(0.01)
    span = 2000 / 25e6
    scope.execute(f":TIM:REF LEFT;:TIM:RANG {span};:TIM:POS {span / 10};:WAV:POIN:MODE RAW;:WAV:POIN 2000;"
                  ":CHAN1:RANG 4;:WAV:SOUR CHAN1;:DIG CHAN1".encode())
    fields = _q(scope, ":WAV:PRE?").split(",")
    assert len(fields) == 10 and fields[0] == "0" and fields[2] == "2000" and fields[3] == "1"
    assert float(fields[4]) == pytest.approx(1 / 25e6) and float(fields[5]) == pytest.approx(0.0, abs=1e-15)
    assert float(fields[7]) == pytest.approx(4 / 256) and fields[9] == "128"
    byte = _decode(scope, scope.execute(b":WAV:DATA?"))
    raw = scope.execute(b":WAV:FORM WORD;:WAV:BYT MSBF;:WAV:DATA?")
    assert raw[:10] == b"#800004000"
    word = _decode(scope, raw)
    asc = _decode(scope, scope.execute(b":WAV:FORM ASC;:WAV:DATA?"))
    assert byte.size == word.size == asc.size == 2000
    assert np.allclose(byte, word, atol=4 / 256) and np.allclose(word, asc, atol=1e-5 + 4 / 65536)
    assert _errors(scope) == []


def test_scope_points_mode_decimation_and_ac_coupling(rig):
    clock, _, awg, scope = rig
    awg.execute(b"OUTP:LOAD INF;FUNC SQU;FREQ 1e3;VOLT 1;VOLT:OFFS 1;OUTP ON")
    clock.advance(0.01)
    scope.execute(b":TIM:RANG 0.01;:WAV:POIN:MODE NORM;:WAV:POIN 100000;:WAV:SOUR CHAN2;:DIG CHAN2")
    assert _q(scope, ":WAV:POIN?") == "62500"  # NORMal: at most 62 500 (4 Mpts / 64)
    scope.execute(b":WAV:POIN 625")
    pre = _q(scope, ":WAV:PRE?").split(",")
    assert pre[2] == "625" and float(pre[4]) == pytest.approx(16e-6)
    volts = _decode(scope, scope.execute(b":WAV:FORM WORD;:WAV:DATA?"))
    assert volts.mean() == pytest.approx(1.0, abs=0.05)
    scope.execute(b":CHAN2:COUP AC;:DIG CHAN2")
    volts = _decode(scope, scope.execute(b":WAV:DATA?"))
    assert abs(volts.mean()) < 0.05 and np.ptp(volts) == pytest.approx(1.0, abs=0.05)


def test_scope_run_stop_single_preset_and_autoscale(rig):
    _, _, _, scope = rig
    assert _q(scope, ":OPER:COND?") == "8"  # powers up running
    scope.execute(b":STOP")
    assert _q(scope, ":OPER:COND?") == "0"
    scope.execute(b":CHAN1:SCAL 0.1;:TIM:SCAL 1e-3;:SING")
    scope.execute(b":SYST:PRES")
    assert float(_q(scope, ":CHAN1:SCAL?")) == 1.0 and float(_q(scope, ":TIM:SCAL?")) == 1e-4
    scope.execute(b":CHAN2:DISP 1;:CHAN2:SCAL 0.01;:AUT")
    assert float(_q(scope, ":CHAN2:SCAL?")) == 1.0 and _errors(scope) == []


@pytest.mark.parametrize("message, code", [
    (b":ACQ:SRAT 1e6", -113),  # query only
    (b":ACQ:POIN 100", -113),
    (b":TIM:RANG 5 V", -131),
    (b":TIM:RANG ON", -104),
    (b":WAV:SOUR CHAN5", -224),
    (b":WAV:SOUR 1", -104),
    (b":WAV:FORM FLOAT", -224),
    (b":WAV:BYT XX", -224),
    (b":WAV:POIN:MODE ALL", -224),
    (b":WAV:POIN 1.5", -104),
    (b":STOP;:WAV:DATA?", -222),  # stopped with nothing ever acquired: no answer
    (b":DIG CHAN9", -224),
    (b":DIG CHAN1,CHAN2", -221),  # one channel per acquisition on the virtual AFM
    (b":CHAN5:RANG 1", -114),
    (b":CHAN1:RANG", -109),
    (b":CHAN1:COUP GND", -224),
    (b":TIM:REF TOP", -224),
])
def test_scope_error_cases_answer_through_syst_err(rig, message, code):
    _, _, _, scope = rig
    scope.execute(message)
    assert _errors(scope) == [code], message
    assert _q(scope, "*IDN?").startswith("KEYSIGHT TECHNOLOGIES,")


def test_scope_data_of_a_channel_not_acquired_is_refused(rig):
    _, _, _, scope = rig
    scope.execute(b":TIM:RANG 1e-5;:DIG CHAN2;:WAV:SOUR CHAN1")
    scope.execute(b":WAV:DATA?")
    assert _errors(scope) == [-221]


def test_unconnected_channels_read_zero_volts(rig):
    _, _, _, scope = rig
    scope.execute(b":TIM:RANG 1e-5;:CHAN3:DISP 1;:WAV:SOUR CHAN3;:WAV:FORM WORD;:DIG CHAN3")
    volts = _decode(scope, scope.execute(b":WAV:DATA?"))
    assert volts.size and np.all(volts == 0.0) and _errors(scope) == []


# ----------------------------------------------------------------------------- scope run control
def _monitor_setup(awg, scope) -> None:
    """A 295 kHz sine on the drive monitor, CHAN2 as the source, 10 us records in WORD."""
    awg.execute(b"OUTP1:LOAD INF;FREQ 295e3;VOLT 1;:OUTP1 ON")
    scope.execute(b":CHAN2:DISP 1;:CHAN2:RANG 4;:WAV:SOUR CHAN2;:WAV:FORM WORD;:TIM:RANG 1e-5")


def test_scope_powers_up_running_and_answers_waveform_queries_without_digitize(rig):
    _, _, _, scope = rig
    pre = _q(scope, ":WAV:PRE?").split(",")  # a real scope shows the running acquisition
    assert pre[:4] == ["0", "0", "1000", "1"] and float(pre[4]) == pytest.approx(1e-6)  # 1 ms / 1000
    volts = _decode(scope, scope.execute(b":WAV:DATA?"))
    assert volts.size == 1000 and _q(scope, ":OPER:COND?") == "8" and _errors(scope) == []
    for reset in (b"*RST", b":SYST:PRES"):
        scope.execute(reset + b";:TIM:RANG 1e-5")
        assert _decode(scope, scope.execute(b":WAV:DATA?")).size == 1000 and _errors(scope) == []


def test_scope_reads_while_running_take_new_records_and_stop_freezes_the_last(rig):
    clock, plant, awg, scope = rig
    _monitor_setup(awg, scope)
    first = scope.execute(b":WAV:DATA?")
    t_first = scope.acquired.capture.t0_s
    clock.advance(1.3e-6)  # not a whole period of 295 kHz: a later record differs
    second = scope.execute(b":WAV:DATA?")
    assert scope.acquired.capture.t0_s > t_first and second != first  # running: a new record each read
    scope.execute(b":STOP")
    clock.advance(1.3e-6)
    frozen = [scope.execute(b":WAV:DATA?") for _ in range(2)]
    assert frozen == [second, second] and _q(scope, ":OPER:COND?") == "0"
    scope.execute(b":RUN")
    clock.advance(1.3e-6)
    again = scope.execute(b":WAV:DATA?")
    assert scope.acquired.capture.t0_s > t_first and again != second and _errors(scope) == []


def test_scope_preamble_before_data_while_running_describes_the_same_record(rig):
    _, _, awg, scope = rig
    _monitor_setup(awg, scope)
    scope.execute(b":WAV:PRE?")
    acq = scope.acquired
    scope.execute(b":WAV:DATA?")
    assert scope.acquired is acq  # the preamble's record is the one transferred
    scope.execute(b":TIM:RANG 2e-5;:WAV:POIN 500")  # new settings: a new record of them
    pre = _q(scope, ":WAV:PRE?").split(",")
    assert scope.acquired is not acq and pre[2] == "500" and float(pre[4]) == pytest.approx(4e-8)
    assert _errors(scope) == []


def test_scope_stopped_with_nothing_acquired_preamble_from_settings_data_refused(rig):
    _, _, _, scope = rig
    scope.execute(b":STOP;:TIM:REF LEFT;:TIM:RANG 1e-4;:WAV:POIN 1000")
    pre = _q(scope, ":WAV:PRE?").split(",")
    assert pre[2] == "1000" and float(pre[4]) == pytest.approx(1e-7) and float(pre[5]) == pytest.approx(-1e-5)
    assert float(_q(scope, ":WAV:XINC?")) == pytest.approx(1e-7) and scope.acquired is None
    assert scope.execute(b":WAV:DATA?") == b"" and _errors(scope) == [-222]
