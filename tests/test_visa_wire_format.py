"""Wire format of the VISA backends, pinned to the programming guides without the
emulator: each backend talks to a recorded exchange (what it must send, what the
instrument answers, in the instruments' own answer forms: ``+0,"No error"``,
``+9.9E+37``, ``#8`` blocks ...), in the manner of pymeasure's ``expected_protocol``.
Nothing here imports ``afm_lab.sim``; the AST checks at the end keep the backends and the
emulators apart (no imports either way, no shared instrument constants)."""

from __future__ import annotations

import ast
import dataclasses
import pathlib

import numpy as np
import pytest
import pyvisa.util

from afm_lab.config.limits import SCPI
from afm_lab.drive import burst_script
from afm_lab.errors import InstrumentError, LimitExceeded
from afm_lab.instruments.visa_awg import VisaAwg
from afm_lab.instruments.visa_daq import VisaDaq
from afm_lab.instruments.visa_scope import VisaScope

OK = '+0,"No error"'  # a 33500B / InfiniiVision / U2300A answer to SYST:ERR? when empty
ROOT = pathlib.Path(__file__).resolve().parents[1]


class _Exchange:
    """A fake pyvisa resource playing a recorded protocol: a list of ``(sent, answer)``;
    ``answer`` None for a write, text for a query, bytes (a raw block response) for a
    binary query. A binary write is recorded as the exact bytes on the wire."""

    def __init__(self, protocol: list) -> None:
        self.protocol = list(protocol)
        self.i = 0
        self.timeout = 5000

    def _next(self, sent):
        assert self.i < len(self.protocol), f"unexpected {sent!r} after the recorded protocol"
        want, answer = self.protocol[self.i]
        assert sent == want, f"step {self.i}: sent {sent!r}, the guide's form is {want!r}"
        self.i += 1
        return answer

    def write(self, text: str) -> None:
        assert self._next(text) is None

    def query(self, text: str) -> str:
        answer = self._next(text)
        assert isinstance(answer, str), f"{text!r} is a write in the protocol"
        return answer + "\n"

    def write_binary_values(self, header: str, values, datatype: str, is_big_endian: bool) -> None:
        block = pyvisa.util.to_ieee_block(values, datatype, is_big_endian)
        assert self._next(header.encode("ascii") + block + b"\n") is None

    def write_raw(self, message: bytes) -> None:
        assert self._next(message) is None

    def query_binary_values(self, text: str, datatype: str, is_big_endian: bool, container):
        raw = self._next(text)
        assert isinstance(raw, bytes)
        return pyvisa.util.from_ieee_block(raw, datatype, is_big_endian, container)

    def set_visa_attribute(self, *_):
        return None

    def close(self) -> None:
        pass

    def done(self) -> bool:
        return self.i == len(self.protocol)


class _Manager:
    def __init__(self, exchange: _Exchange) -> None:
        self.exchange = exchange

    def open_resource(self, resource: str, **kwargs):
        assert kwargs["read_termination"] == "\n" and kwargs["write_termination"] == "\n"
        return self.exchange


def _block(payload: bytes) -> bytes:
    """IEEE 488.2 definite-length block, shortest header (what pyvisa writes)."""
    n = str(len(payload)).encode()
    return b"#" + str(len(n)).encode() + n + payload


# ----------------------------------------------------------------------------- 33500B
AWG_SETUP = ("OUTP1 OFF;:OUTP1:LOAD INF;:SOUR1:VOLT:UNIT VPP;:SOUR1:VOLT:OFFS 0;:SOUR1:BURS:STAT OFF;"
             ":TRIG1:SOUR IMM;:SOUR1:FUNC:ARB:ADV SRAT;:SOUR1:FUNC:ARB:FILT NORM;:FORM:BORD NORM")


def _awg_open(model_max_srate: str = "+1.600000000000000E+08", load: str = "+9.900000000000000E+37") -> list:
    return [
        ("*IDN?", "Keysight Technologies,33511B,MY52000001,4.00-1.19-2.00-58-00"),
        ("*RST;*CLS", None),
        ("SOUR1:DATA:VOL:CLE", None),
        (AWG_SETUP, None),
        ("SYST:ERR?", OK),
        ("OUTP1:LOAD?;:SOUR1:VOLT:UNIT?;:SOUR1:BURS:STAT?;:TRIG1:SOUR?", f"{load};VPP;0;IMM"),
        ("SOUR1:FUNC:ARB:SRAT? MAX", model_max_srate),
        ("SOUR1:FUNC:ARB:SRAT?", "+4.000000000000000E+04"),
        ("SOUR1:VOLT?", "+1.000000000000000E-01"),
        ("SYST:ERR?", OK),
    ]


def test_awg_open_sets_the_high_impedance_load_output_and_trigger_and_reads_them_back():
    ex = _Exchange(_awg_open())
    awg = VisaAwg("TCPIP::192.0.2.1::5025::SOCKET", resource_manager=_Manager(ex))
    assert ex.done() and awg.idn.split(",")[1] == "33511B"
    assert awg.max_sample_rate_hz() == 160e6  # the connected model's, below AWG_33500B's 250 MSa/s
    assert awg.sample_rate_hz() == 40e3 and awg.gain_v() == pytest.approx(0.05)
    with pytest.raises(LimitExceeded):
        awg.configure(200e6, 0.5)  # refused before anything is sent
    assert ex.done()


def test_awg_open_refuses_an_output_left_at_the_50_ohm_setting():
    ex = _Exchange(_awg_open(load="+5.000000000000000E+01"))
    with pytest.raises(InstrumentError, match="load INF"):
        VisaAwg("TCPIP::192.0.2.1::5025::SOCKET", resource_manager=_Manager(ex))


def test_awg_configure_upload_initiate_and_close_exchanges():
    codes = np.array([0, 32767, -32767, 10, 0x0A0A, -1, 2, 3], dtype=np.int16)
    samples = codes / 32767.0
    ex = _Exchange(_awg_open() + [
        ("OUTP1?", "0"),
        ("SOUR1:VOLT:OFFS 0;:SOUR1:FUNC:ARB:SRAT 10000000;:SOUR1:VOLT 1", None),
        ("SYST:ERR?", OK),
        ("SOUR1:FUNC:ARB:SRAT?;:SOUR1:VOLT?", "+1.000000000000000E+07;+1.000000000000000E+00"),
        ("OUTP1?;:SOUR1:FUNC:ARB?", '0;"INT:\\BUILTIN\\EXP_RISE.ARB"'),
        # DATA:ARB:DAC with a big-endian int16 block (FORM:BORD NORM): the binary default
        (b"SOUR1:DATA:ARB:DAC w1," + _block(codes.astype(">i2").tobytes()) + b"\n", None),
        ("SYST:ERR?", OK),
        ("OUTP1?", "0"),
        ("SOUR1:FUNC ARB;:SOUR1:FUNC:ARB w1;:OUTP1 ON", None),
        ("SYST:ERR?", OK),
        ("OUTP1?;:SOUR1:FUNC:ARB?", '1;"w1"'),
        # playback: output state, waveform, rate and amplitude in one query
        ("OUTP1?;:SOUR1:FUNC:ARB?;:SOUR1:FUNC:ARB:SRAT?;:SOUR1:VOLT?",
         '1;"W1";+1.000000000000000E+07;+1.000000000000000E+00'),
        ("OUTP1 OFF;*OPC?", "1"),
    ])
    awg = VisaAwg("TCPIP::192.0.2.1::5025::SOCKET", resource_manager=_Manager(ex))
    awg.configure(10e6, 0.5)
    awg.write_waveform("w1", samples, info={"freq_hz": 1e5})
    awg.write_script(burst_script(["w1"]))  # emulated: nothing is sent
    awg.initiate()
    assert awg.playing() == "w1"
    pb = awg.playback()
    assert (pb.running, pb.script, pb.playing, pb.queued) == (True, "main", "w1", "w1")
    assert (pb.sample_rate_hz, pb.gain_v, pb.playing_info) == (1e7, 0.5, {"freq_hz": 1e5})
    awg.close()
    assert ex.done()


def test_awg_configure_read_back_mismatch_is_an_error():
    ex = _Exchange(_awg_open() + [
        ("OUTP1?", "0"),
        ("SOUR1:VOLT:OFFS 0;:SOUR1:FUNC:ARB:SRAT 10000000;:SOUR1:VOLT 1", None),
        ("SYST:ERR?", OK),
        ("SOUR1:FUNC:ARB:SRAT?;:SOUR1:VOLT?", "+1.000000000000000E+07;+5.000000000000000E-01"),
    ])
    awg = VisaAwg("TCPIP::192.0.2.1::5025::SOCKET", resource_manager=_Manager(ex))
    with pytest.raises(InstrumentError, match="read back"):
        awg.configure(10e6, 0.5)


def test_awg_text_upload_sends_comma_separated_dac_codes():
    codes = np.array([0, 1, -1, 32767, -32767, 5, 6, 7], dtype=np.int16)
    ex = _Exchange(_awg_open() + [
        ("OUTP1?;:SOUR1:FUNC:ARB?", '0;""'),
        ("SOUR1:DATA:ARB:DAC t1,0,1,-1,32767,-32767,5,6,7", None),
        ("SYST:ERR?", OK),
    ])
    awg = VisaAwg("TCPIP::192.0.2.1::5025::SOCKET", {"text_upload": True}, resource_manager=_Manager(ex))
    awg.write_waveform("t1", codes / 32767.0)
    assert ex.done()


# ----------------------------------------------------------------------------- InfiniiVision
SCOPE_SETUP = (":STOP;:ACQ:TYPE NORM;:ACQ:MODE RTIM;:TIM:MODE MAIN;:TIM:REF LEFT;:TRIG:SWE AUTO;"
               ":WAV:FORM WORD;:WAV:BYT LSBF;:WAV:UNS ON;:WAV:POIN:MODE RAW")


def _scope_open(vertical_answer: str = "+4.00E+00;+0.00000E+00;+1.0E+00") -> list:
    return [
        ("*IDN?", "KEYSIGHT TECHNOLOGIES,DSOX3024T,MY58000001,07.50.2021102830"),
        ("*RST;*CLS", None),
        (SCOPE_SETUP, None),
        (":CHAN1:PROB 1;:CHAN1:COUP DC;:CHAN1:INV OFF;:CHAN1:RANG 4;:CHAN1:OFFS 0;:CHAN1:DISP ON;"
         ":WAV:SOUR CHAN1", None),
        (":CHAN1:RANG?;:CHAN1:OFFS?;:CHAN1:PROB?", vertical_answer),
        (":TIM:RANG 0.004;:TIM:POS 0.0004;:WAV:POIN 100000", None),
        # 4 Mpts over 4 ms: the scope samples at 1 GSa/s (a whole multiple of 25 MSa/s)
        (":TIM:RANG?;:ACQ:SRAT?", "+4.00E-03;+1.00000E+09"),
        ("SYST:ERR?", OK),
    ]


def test_scope_open_sets_acquisition_transfer_and_timebase_and_checks_the_rate():
    ex = _Exchange(_scope_open())
    scope = VisaScope("TCPIP::192.0.2.2::5025::SOCKET", resource_manager=_Manager(ex))
    assert ex.done() and scope.idn.split(",")[1] == "DSOX3024T"


def test_scope_clamped_vertical_setting_is_an_error():
    ex = _Exchange(_scope_open(vertical_answer="+4.00E+00;+2.00000E+00;+1.0E+00"))
    with pytest.raises(InstrumentError, match="clamped"):
        VisaScope("TCPIP::192.0.2.2::5025::SOCKET", resource_manager=_Manager(ex))


def test_scope_record_digitize_preamble_and_8_digit_block_exchange():
    n, fs = 1000, 25e6
    codes = (np.arange(n) * 37 % 65536).astype("<u2")
    codes[5] = 0x0A0A  # payload bytes equal to the terminator
    data = b"#8" + b"%08d" % (2 * n) + codes.tobytes() + b"\n"
    pre = "+1,+0,+1000,+1,+4.00000000E-08,+0.00000000E+00,+0,+1.22070312E-04,+0.00000000E+00,+32768"
    ex = _Exchange(_scope_open() + [
        (":TIM:RANG 4e-05;:TIM:POS 4e-06;:WAV:POIN 1000", None),
        (":TIM:RANG?;:ACQ:SRAT?", "+4.00E-05;+5.00000E+09"),
        ("SYST:ERR?", OK),
        (":DIG CHAN1", None),
        ("SYST:ERR?", OK),
        (":WAV:PRE?", pre),
        (":WAV:DATA?", data),
    ])
    scope = VisaScope("TCPIP::192.0.2.2::5025::SOCKET", resource_manager=_Manager(ex))
    scope.configure_horizontal(fs, n)
    scope.initiate()
    volts = scope.fetch(0, n)
    assert np.allclose(volts, (codes.astype(float) - 32768) * 1.22070312e-4)
    assert scope.record_info().sample_rate_hz == pytest.approx(fs)
    assert ex.done()


def test_scope_rate_that_is_not_a_whole_multiple_is_an_error():
    ex = _Exchange(_scope_open() + [
        (":TIM:RANG 0.00333333333333333;:TIM:POS 0.000333333333333333;:WAV:POIN 100000", None),
        (":TIM:RANG?;:ACQ:SRAT?", "+3.33333E-03;+1.00000E+09"),
    ])
    scope = VisaScope("TCPIP::192.0.2.2::5025::SOCKET", resource_manager=_Manager(ex))
    with pytest.raises(InstrumentError, match="whole multiple"):
        scope.configure_horizontal(30e6, 100_000)


# ----------------------------------------------------------------------------- U2300A
def _daq_open(reset: bool = False) -> list:
    """The DAQ's open: no ``*RST`` unless asked (it would set the Z output to 0 V)."""
    return [
        ("*IDN?", "Keysight Technologies,U2351A,TW50000001,A.02.04"),
        ("*RST;*CLS" if reset else "*CLS", None),  # *CLS: earlier errors are not this session's
        ("ROUT:CHAN:POL BIP,(@101,201);:ROUT:CHAN:RANG 10,(@101)", None),
        ("SYST:ERR?", OK),
        ("ROUT:CHAN:RANG? (@101);:ROUT:CHAN:POL? (@101,201)", "+10;BIP,BIP"),
        ("SYST:ERR?", OK),
    ]


def test_daq_open_read_write_and_read_back_exchanges():
    ex = _Exchange(_daq_open() + [
        ("MEAS:VOLT? (@101)", "+1.23450000E-01"),
        ("SOUR:VOLT 0.25,(@201)", None),
        ("SYST:ERR?", OK),
        ("SOUR:VOLT? (@201)", "+2.50000000E-01"),
    ])
    daq = VisaDaq("TCPIP::192.0.2.3::5025::SOCKET", resource_manager=_Manager(ex))
    assert daq.read("ai0") == pytest.approx(0.12345)
    daq.write("ao0", 0.25)
    assert daq.output_v("ao0") == 0.25
    assert ex.done()


def test_daq_reset_on_open_only_when_asked():
    ex = _Exchange(_daq_open(reset=True))
    VisaDaq("TCPIP::192.0.2.3::5025::SOCKET", {"reset": True}, resource_manager=_Manager(ex))
    assert ex.done()


def test_daq_range_read_back_mismatch_is_an_error():
    steps = _daq_open()
    steps[4] = (steps[4][0], "+10;UNIP,BIP")
    ex = _Exchange(steps)
    with pytest.raises(InstrumentError, match="bipolar"):
        VisaDaq("TCPIP::192.0.2.3::5025::SOCKET", resource_manager=_Manager(ex))


# ----------------------------------------------------------------------------- separation
def _imports(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_backends_and_emulators_share_no_code_and_no_instrument_constants():
    backends = sorted((ROOT / "afm_lab" / "instruments").glob("visa_*.py"))
    emulators = sorted((ROOT / "afm_lab" / "sim" / "emulators").glob("*.py"))
    assert len(backends) == 4 and len(emulators) >= 7
    for path in backends:
        assert not any(name.startswith("afm_lab.sim") for name in _imports(path)), path.name
    for path in emulators:
        names = _imports(path)
        assert not any(name.startswith("afm_lab.instruments") for name in names), path.name
        limits = {n for n in names if n.startswith("afm_lab.config.limits.")}
        assert limits <= {"afm_lab.config.limits.SCPI"}, (path.name, limits)  # network settings only
    # What both may read: ports and the server's connection limits, nothing about an
    # instrument's behaviour.
    assert {f.name for f in dataclasses.fields(SCPI)} == {"awg_port", "scope_port", "daq_port", "max_clients",
                                                          "idle_timeout_s"}


def test_awg_attached_with_reset_false_leaves_a_running_output_playing():
    ex = _Exchange([
        ("*IDN?", "Keysight Technologies,33522B,MY52000002,4.00-1.19-2.00-58-00"),
        ("*CLS", None),  # no *RST: the output keeps playing; earlier errors are not this session's
        ("OUTP1?", "1"),
        ("OUTP1:LOAD INF;:SOUR1:VOLT:UNIT VPP;:FORM:BORD NORM", None),  # display-only settings
        ("SYST:ERR?", OK),
        ("OUTP1:LOAD?;:SOUR1:VOLT:UNIT?;:SOUR1:BURS:STAT?;:TRIG1:SOUR?", "+9.900000000000000E+37;VPP;0;IMM"),
        ("SOUR1:FUNC:ARB:SRAT? MAX", "+2.500000000000000E+08"),
        ("SOUR1:FUNC:ARB:SRAT?", "+1.000000000000000E+07"),
        ("SOUR1:VOLT?", "+5.000000000000000E-02"),
        ("SYST:ERR?", OK),
    ])
    awg = VisaAwg("TCPIP::192.0.2.1::5025::SOCKET", {"reset": False}, resource_manager=_Manager(ex))
    assert ex.done() and awg.gain_v() == pytest.approx(0.025)
