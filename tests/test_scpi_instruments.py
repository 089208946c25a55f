"""The simulated 33500B AWG and InfiniiVision scope, in process on a virtual clock: command
semantics, what drives the plant, and every error case through SYST:ERR?."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.limits import AWG_33500B, SCOPE_INFINIIVISION, SCPI
from afm_lab.sim.physics.linear import transfer_norm
from afm_lab.sim.emulators.awg import Awg33500
from afm_lab.sim.emulators.scope import InfiniiVisionScope
from afm_lab.sim.plant.config import VirtualAFMConfig
from afm_lab.sim.plant.virtual_afm import VirtualAFM

FS = 10e6
N = 10_000
CYCLES = 295  # 295 kHz at 10 MS/s and 10 000 samples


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
    return np.round(amp * np.cos(2 * np.pi * cycles * np.arange(n) / n) * SCPI.awg_dac_full_scale).astype(np.int16)


def _load(awg, name: str, codes: np.ndarray, order: str = ">") -> None:
    awg.execute(f"SOUR1:DATA:ARB:DAC {name},".encode() + _block(codes.astype(order + "i2").tobytes()))


# ----------------------------------------------------------------------------- AWG
def test_awg_identity_defaults_and_queries(rig):
    _, plant, awg, _ = rig
    assert _q(awg, "*IDN?").split(",")[1].startswith("Virtual 33500B")
    assert _q(awg, "OUTP1?") == "0" and _q(awg, "FUNC?") == "ARB" and _q(awg, "FUNC:ARB?") == '""'
    assert float(_q(awg, "SOUR1:FUNC:ARB:SRAT?")) == 40e3
    assert float(_q(awg, "SOUR1:FUNC:ARB:SRAT? MAX")) == AWG_33500B.max_sample_rate_hz
    assert float(_q(awg, "VOLT? MIN")) == SCPI.awg_min_vpp
    assert float(_q(awg, "SOUR1:VOLT? MAX")) == 2 * AWG_33500B.output_limit_v
    assert _q(awg, "FORM:BORD?") == "NORM"
    assert _q(awg, "*OPC?") == "1"
    assert _errors(awg) == []


def test_awg_relative_headers_and_long_forms(rig):
    _, _, awg, _ = rig
    awg.execute(b":SOURCE1:VOLTAGE 0.2;VOLT:OFFS 0.1;:SOUR:FUNCTION:ARBITRARY:SRATE 1MHZ")
    assert float(_q(awg, "SOUR1:VOLT?")) == pytest.approx(0.2)
    assert float(_q(awg, "SOUR1:VOLT:OFFS?")) == pytest.approx(0.1)
    assert float(_q(awg, "FUNC:ARB:SRAT?")) == pytest.approx(1e6)
    assert _q(awg, "VOLT?;OUTP?") == "+2.000000000000000E-01;0"
    assert _errors(awg) == []
    awg.execute(b"SOUR1:VOLT 0.3;OFFS 0.2")  # the path is SOUR1: so OFFS alone is undefined
    assert _errors(awg) == [-113] and float(_q(awg, "VOLT:OFFS?")) == pytest.approx(0.1)


def test_awg_loaded_waveform_drives_the_cantilever(rig):
    clock, plant, awg, _ = rig
    _load(awg, "drv", _cosine_codes())
    awg.execute(b"SOUR1:FUNC ARB;FUNC:ARB drv;FUNC:ARB:SRAT 1e7;:SOUR1:VOLT 0.05;:OUTP1 ON")
    assert _errors(awg) == []
    assert plant.generating and _q(awg, "OUTP1?") == "1" and _q(awg, "FUNC:ARB?") == '"drv"'
    # Linear free amplitude: peak volts x drive gain x |G(beta)| / Q.
    cfg = plant.config
    beta = CYCLES * FS / N / cfg.resonance_hz
    expect_nm = 0.025 * cfg.drive_gain_nm_per_v * abs(transfer_norm(beta, cfg.q_value)) / cfg.q_value
    assert plant.free_amplitude_nm == pytest.approx(expect_nm, rel=1e-3)
    awg.execute(b"OUTP1 OFF")
    assert not plant.generating and plant.free_amplitude_nm == 0.0


def test_awg_float_values_swap_order_and_dac_integer_list(rig):
    _, _, awg, _ = rig
    values = np.linspace(-1, 1, 16)
    awg.execute(("DATA:ARB ramp," + ",".join(f"{v:.6f}" for v in values)).encode())
    awg.execute(b"FORM:BORD SWAP")
    codes = np.array([0x0A0A, -32768, 32767, 10] * 4, dtype=np.int16)
    _load(awg, "swp", codes, order="<")
    awg.execute(b"DATA:ARB:DAC ints," + ",".join(str(c) for c in codes).encode())
    awg.execute(b"DATA:ARB f32," + _block(values.astype("<f4").tobytes()))
    assert _errors(awg) == []
    stored = {k: s for k, (_, s) in awg.waveforms.items()}
    assert np.allclose(stored["RAMP"], values, atol=1e-6)
    expect = np.clip(codes / SCPI.awg_dac_full_scale, -1, 1)
    assert np.array_equal(stored["SWP"], expect) and np.array_equal(stored["INTS"], expect)
    assert np.allclose(stored["F32"], values, atol=1e-7)
    assert _q(awg, "DATA:VOL:CAT?") == '"ramp","swp","ints","f32"'
    assert int(_q(awg, "DATA:VOL:FREE?")) == AWG_33500B.memory_samples - 64
    awg.execute(b"DATA:VOL:CLE")
    assert _q(awg, "DATA:VOL:CAT?") == '""'


def test_awg_switching_waveforms_restarts_the_output_and_offset_is_dc(rig):
    clock, plant, awg, scope = rig
    _load(awg, "a", _cosine_codes())
    ramp = np.round(np.linspace(-0.5, 0.5, N) * SCPI.awg_dac_full_scale).astype(np.int16)
    _load(awg, "b", ramp)
    awg.execute(b"FUNC:ARB a;FUNC:ARB:SRAT 1e7;:VOLT 2;:OUTP1 ON")
    clock.advance(1.234e-3)  # somewhere in the middle of a record of a
    awg.execute(b"FUNC:ARB b")  # restart: b plays from its first sample now
    scope.execute(b":ACQ:SRAT 1e7;:ACQ:POIN 100;:WAV:SOUR CHAN2;:WAV:FORM ASC;:CHAN2:RANG 4;:DIG")
    text = scope.execute(b":WAV:DATA?")
    volts = np.array([float(v) for v in text[2 + int(text[1:2]):].decode().strip().split(",")])
    assert np.allclose(volts, ramp[:100] / SCPI.awg_dac_full_scale, atol=1e-4)
    awg.execute(b"VOLT:OFFS 0.5")
    scope.execute(b":DIG")
    text = scope.execute(b":WAV:DATA?")
    volts = np.array([float(v) for v in text[2 + int(text[1:2]):].decode().strip().split(",")])
    assert np.allclose(volts, ramp[:100] / SCPI.awg_dac_full_scale + 0.5, atol=1e-4)
    assert _errors(awg) == [] and _errors(scope) == []


def test_awg_reset_turns_output_off_and_keeps_memory(rig):
    _, plant, awg, _ = rig
    _load(awg, "a", _cosine_codes())
    awg.execute(b"FUNC:ARB a;:OUTP1 ON;:VOLT 1")
    awg.execute(b"*RST")
    assert not plant.generating and _q(awg, "OUTP1?") == "0" and _q(awg, "FUNC:ARB?") == '""'
    assert float(_q(awg, "VOLT?")) == pytest.approx(0.1)
    assert _q(awg, "DATA:VOL:CAT?") == '"a"'


AWG_ERRORS = [
    (b"FOO:BAR 1", -113),
    (b"SOUR1:VOLT:BOGUS?", -113),
    (b"SOUR2:VOLT 1", -114),
    (b"SOUR1:VOLT 100", -222),
    (b"SOUR1:VOLT 0.0001", -222),
    (b"SOUR1:VOLT ON", -104),
    (b"SOUR1:VOLT 1,2", -108),
    (b"SOUR1:VOLT", -109),
    (b"SOUR1:VOLT 1 MHZ", -131),
    (b"SOUR1:VOLT 1 2", -103),
    (b"SOUR1:VOLT 1;;", -102),
    (b"\x80\xff\x00", -101),
    (b"ABCDEFGHIJKLMN 1", -112),
    (b"*IDN? 1", -108),
    (b"*BOGUS", -113),
    (b"SOUR1:FUNC:ARB:SRAT 1e12", -222),
    (b"SOUR1:FUNC SIN", -224),
    (b"SOUR1:FUNC:ARB nosuch", -224),
    (b"SOUR1:FUNC:ARB 5", -104),
    (b"OUTP1 MAYBE", -224),
    (b"OUTP1 'ON'", -104),
    (b"OUTP1 ON", -221),  # no waveform selected
    (b"FORM:BORD BIG", -224),
    (b'FORM:BORD "NORM"', -104),
    (b"SOUR1:DATA:ARB w,0.5,0.5,0.5,0.5,0.5,0.5,0.5,2", -222),
    (b"SOUR1:DATA:ARB w,0.1,0.2", -222),
    (b"SOUR1:DATA:ARB w,0.1,ON,0.1,0.1,0.1,0.1,0.1,0.1", -104),
    (b'SOUR1:DATA:ARB "bad name",0,0,0,0,0,0,0,0', -224),
    (b"SOUR1:DATA:ARB waytoolongname,0,0,0,0,0,0,0,0", -141),
    (b"SOUR1:DATA:ARB w", -109),
    (b"SOUR1:DATA:ARB:DAC w,40000,0,0,0,0,0,0,0", -222),
    (b"SOUR1:DATA:ARB:DAC w,1.5,0,0,0,0,0,0,0", -104),
    (b"SOUR1:DATA:ARB:DAC w,#13abc", -161),
    (b"SOUR1:DATA:ARB:DAC w,#3ab", -161),
    (b"SOUR1:DATA:ARB:DAC w,#216" + bytes(16) + b",1", -108),
    (b"SOUR1:DATA:ARB:DAC #14abcd,#14abcd", -104),
    (b"SOUR1:DATA:ARB:DAC w,#" + b"0" + bytes(3), -161),  # indefinite block of 3 bytes: odd
    (b"SOUR1:DATA:ARB w,#16" + bytes(6), -161),  # 6 bytes: not whole float32 values
]


@pytest.mark.parametrize("message, code", AWG_ERRORS, ids=[repr(m[:24]) for m, _ in AWG_ERRORS])
def test_awg_error_cases_answer_through_syst_err(rig, message, code):
    _, _, awg, _ = rig
    assert awg.execute(message) == b""
    assert _errors(awg) == [code]
    assert _q(awg, "*IDN?").startswith("afm_lab,")  # still serving


def test_awg_refusals_while_output_is_on_and_memory_limits(rig):
    _, _, awg, _ = rig
    _load(awg, "a", _cosine_codes())
    awg.execute(b"FUNC:ARB a;:OUTP1 ON")
    awg.execute(b"DATA:VOL:CLE")
    _load(awg, "a", _cosine_codes(amp=0.5))
    assert _errors(awg) == [-221, -221]
    awg.execute(b"OUTP1 OFF;:DATA:VOL:CLE")
    big = np.zeros(AWG_33500B.memory_samples // 2 + 1, dtype=np.int16)
    _load(awg, "b1", big)
    _load(awg, "b2", big)
    assert _errors(awg) == [-223]
    for i in range(SCPI.awg_max_waveforms):
        awg.execute(f"DATA:ARB:DAC w{i},0,0,0,0,0,0,0,0".encode())
    assert _errors(awg) == [-223]  # one slot was already taken by b1


def test_awg_voltage_and_offset_limits_depend_on_each_other(rig):
    _, _, awg, _ = rig
    awg.execute(b"VOLT 19")
    awg.execute(b"VOLT:OFFS 1")  # 9.5 + 1 > 10 V
    assert _errors(awg) == [-222]
    awg.execute(b"VOLT 2;:VOLT:OFFS 9")
    awg.execute(b"VOLT 4")
    assert _errors(awg) == [-222]
    assert float(_q(awg, "VOLT? MAX")) == pytest.approx(2.0)


def test_error_queue_overflow_gives_minus_350(rig):
    _, _, awg, _ = rig
    for _ in range(SCPI.awg_error_queue + 5):
        awg.execute(b"NOPE")
    codes = _errors(awg)
    assert len(codes) == SCPI.awg_error_queue
    assert codes[:-1] == [-113] * (SCPI.awg_error_queue - 1) and codes[-1] == -350
    awg.execute(b"NOPE;*CLS")
    assert _errors(awg) == [-113]  # a command error skips the rest of the message
    awg.execute(b"VOLT 100;*CLS")
    assert _errors(awg) == []  # an execution error does not: *CLS ran
    awg.execute(b"NOPE")
    awg.execute(b"*CLS")
    assert _errors(awg) == []


# ----------------------------------------------------------------------------- scope
def _drive(awg, vpp: float = 0.05) -> None:
    _load(awg, "drv", _cosine_codes())
    awg.execute(f"FUNC:ARB drv;FUNC:ARB:SRAT 1e7;:VOLT {vpp};:OUTP1 ON".encode())


def _decode(scope, raw: bytes) -> np.ndarray:
    pre = [float(v) for v in _q(scope, ":WAV:PRE?").split(",")]
    n_digits = int(raw[1:2])
    payload = raw[2 + n_digits: 2 + n_digits + int(raw[2:2 + n_digits])]
    form = int(pre[0])
    if form == 4:
        return np.array([float(v) for v in payload.decode().split(",")])
    order = _q(scope, ":WAV:BYT?")
    dtype = "u1" if form == 0 else ((">" if order == "MSBF" else "<") + "u2")
    codes = np.frombuffer(payload, dtype=dtype).astype(float)
    return (codes - pre[9]) * pre[7] + pre[8]


def test_scope_preamble_has_ten_fields_and_formats_agree(rig):
    clock, plant, awg, scope = rig
    _drive(awg)
    plant.settle_now()
    scope.execute(b":ACQ:SRAT 25e6;:ACQ:POIN 2000;:WAV:SOUR CHAN1;:CHAN1:RANG 4;:WAV:FORM WORD;:WAV:BYT MSBF")
    scope.execute(b":DIG")
    assert _q(scope, ":OPER:COND?") == "8"  # running until the clock passes the record
    pre = _q(scope, ":WAV:PRE?").split(",")
    assert len(pre) == 10
    assert pre[0] == "1" and pre[1] == "0" and pre[2] == "2000" and pre[3] == "1"
    assert float(pre[4]) == pytest.approx(1 / 25e6) and float(pre[7]) == pytest.approx(4.0 / 65536)
    assert float(pre[9]) == 32768 and float(pre[5]) == pytest.approx(0.0)
    assert _q(scope, ":OPER:COND?") == "0"  # the preamble waited for the record
    word_msb = _decode(scope, scope.execute(b":WAV:DATA?"))
    scope.execute(b":WAV:BYT LSBF")
    word_lsb = _decode(scope, scope.execute(b":WAV:DATA?"))
    scope.execute(b":WAV:FORM BYTE")
    byte = _decode(scope, scope.execute(b":WAV:DATA?"))
    scope.execute(b":WAV:FORM ASC")
    asc = _decode(scope, scope.execute(b":WAV:DATA?"))
    assert np.array_equal(word_msb, word_lsb)
    assert np.allclose(word_msb, asc, atol=4.0 / 65536)
    assert np.allclose(byte, asc, atol=4.0 / 256)
    # The photodiode sees the steady orbit: amplitude (nm) = volts x photodiode nm/V.
    t = np.arange(2000) / 25e6
    f = CYCLES * FS / N
    amp_v = 2 * abs(np.mean(asc * np.exp(-2j * np.pi * f * t)))
    # 2000 samples at 25 MS/s hold 23.6 cycles: allow the leakage of the partial cycle.
    assert amp_v * plant.config.photodiode_nm_per_v == pytest.approx(plant.amplitude_nm(), rel=0.03)
    assert _errors(scope) == []


def test_scope_decimation_clipping_and_quantized_adc():
    clock = VirtualClock()
    plant = VirtualAFM(VirtualAFMConfig(quantize=True), clock)
    awg, scope = Awg33500(plant), InfiniiVisionScope(plant)
    _drive(awg, vpp=0.05)
    plant.settle_now()
    scope.execute(b":ACQ:SRAT 25e6;:ACQ:POIN 1000;:WAV:POIN 250;:WAV:FORM WORD;:WAV:BYT LSBF;:CHAN1:RANG 0.8")
    scope.execute(b":DIG")
    pre = _q(scope, ":WAV:PRE?").split(",")
    assert pre[2] == "250" and float(pre[4]) == pytest.approx(4 / 25e6)
    raw = scope.execute(b":WAV:DATA?")
    codes = np.frombuffer(raw[2 + int(raw[1:2]):-1], dtype="<u2")
    assert codes.size == 250
    assert np.all(codes % 256 == 0)  # 8-bit ADC: the low byte of WORD data is empty
    volts = (codes - 32768.0) * float(pre[7])
    assert volts.max() <= 0.4 and volts.min() >= -0.4  # 1.6 V amplitude clipped to +/-0.4 V
    assert np.mean(np.abs(volts) > 0.39) > 0.5


def test_scope_reset_and_channel_offsets(rig):
    _, _, _, scope = rig
    scope.execute(b":CHAN2:RANG 8;:CHAN2:OFFS -3;:ACQ:POIN 5000")
    assert float(_q(scope, ":CHAN2:OFFS?")) == -3 and float(_q(scope, ":CHAN2:RANG?")) == 8
    assert _q(scope, ":ACQ:POIN?;:WAV:POIN?") == "5000;5000"
    scope.execute(b"*RST")
    assert float(_q(scope, ":CHAN2:OFFS?")) == 0 and _q(scope, ":WAV:FORM?") == "BYTE"
    assert _q(scope, ":WAV:SOUR?") == "CHAN1" and _q(scope, ":WAV:BYT?") == "MSBF"
    assert float(_q(scope, ":ACQ:SRAT?")) == SCOPE_INFINIIVISION.default_sample_rate_hz


SCOPE_ERRORS = [
    (b":ACQ:SRAT 1e12", -222),
    (b":ACQ:SRAT -5", -222),
    (b":ACQ:SRAT 5 V", -131),
    (b":ACQ:POIN 0", -222),
    (b":ACQ:POIN 1.5", -104),
    (b":ACQ:POIN 5e6", -222),
    (b":WAV:SOUR CHAN3", -224),
    (b":WAV:SOUR 1", -104),
    (b":WAV:FORM FLOAT", -224),
    (b":WAV:BYT XX", -224),
    (b":WAV:POIN 1e9", -222),
    (b":WAV:DATA?", -221),  # nothing digitized yet
    (b":WAV:PRE?", -221),
    (b":WAV:PRE? 1", -108),
    (b":CHAN3:RANG 1", -114),
    (b":CHAN1:RANG 100", -222),
    (b":CHAN1:OFFS 10", -222),
    (b":DIG CHAN1,CHAN2", -108),
    (b":DIG CHAN7", -224),
    (b":WAVEFORMS:DATA?", -113),
    (b":ACQ:SRAT", -109),
]


@pytest.mark.parametrize("message, code", SCOPE_ERRORS, ids=[repr(m) for m, _ in SCOPE_ERRORS])
def test_scope_error_cases_answer_through_syst_err(rig, message, code):
    _, _, _, scope = rig
    assert scope.execute(message) == b""
    assert _errors(scope) == [code]
    assert _q(scope, "*IDN?").split(",")[1].startswith("Virtual InfiniiVision")


def test_scope_data_of_a_channel_not_acquired_is_refused(rig):
    _, _, _, scope = rig
    scope.execute(b":ACQ:POIN 100;:DIG CHAN2;:WAV:SOUR CHAN1")
    assert scope.execute(b":WAV:DATA?") == b""
    assert _errors(scope) == [-221]
    scope.execute(b":WAV:SOUR CHAN2")
    raw = scope.execute(b":WAV:DATA?")
    assert raw.startswith(b"#") and len(raw) == 2 + 3 + 100 + 1  # "#3100" + 100 bytes + NL
    assert math.isclose(float(_q(scope, ":WAV:PRE?").split(",")[2]), 100)
