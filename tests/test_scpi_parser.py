"""SCPI framing (blocks by length), program-unit parsing and the error queue."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.sim.emulators.errors import ErrorQueue, ScpiError
from afm_lab.sim.emulators.parser import Fault, MessageFramer, parse_units


def _block(payload: bytes) -> bytes:
    digits = str(len(payload)).encode()
    return b"#" + str(len(digits)).encode() + digits + payload


def _feed_bytewise(framer: MessageFramer, data: bytes) -> list:
    out = []
    for i in range(len(data)):
        out += framer.feed(data[i:i + 1])
    return out


# ----------------------------------------------------------------------------- framing
def test_block_payload_with_terminator_bytes_is_framed_by_length():
    payload = bytes([0x0A, 0x0A, 0x00, 0x0A, ord(";"), ord('"'), ord("#"), 0x0A])
    stream = b"DATA:ARB:DAC w," + _block(payload) + b"\n*IDN?\n"
    for chunks in (None, 1, 3, 7):
        framer = MessageFramer()
        if chunks is None:
            out = framer.feed(stream)
        elif chunks == 1:
            out = _feed_bytewise(framer, stream)
        else:
            out = []
            for i in range(0, len(stream), chunks):
                out += framer.feed(stream[i:i + chunks])
        assert out == [b"DATA:ARB:DAC w," + _block(payload), b"*IDN?"], chunks
        assert framer.pending_bytes == 0
        units = list(parse_units(out[0]))
        assert units[0].params[1].kind == "block" and units[0].params[1].value == payload


def test_int16_block_of_newline_codes_round_trips():
    codes = np.array([0x0A0A, 0x0A, 0x0A00, -246, 2570], dtype=">i2")  # every byte pair holds 0x0A
    raw = codes.tobytes()
    assert raw.count(b"\n") == 7
    framer = MessageFramer()
    (msg,) = framer.feed(b"D w," + _block(raw) + b"\n")
    (unit,) = list(parse_units(msg))
    assert np.array_equal(np.frombuffer(unit.params[1].value, dtype=">i2"), codes)


def test_newline_inside_quotes_still_ends_the_message_and_hash_in_quotes_is_text():
    framer = MessageFramer()
    assert framer.feed(b'A "x#9"\nB "unterminated\nC\n') == [b'A "x#9"', b'B "unterminated', b"C"]
    with pytest.raises(ScpiError) as err:
        list(parse_units(b'B "unterminated'))
    assert err.value.code == -151


def test_oversized_block_is_a_fault_and_the_framer_resyncs_at_newline():
    framer = MessageFramer(max_message_bytes=1000, max_block_bytes=100)
    out = framer.feed(b"D w,#3200" + b"x" * 20 + b"\n*IDN?\n")
    assert isinstance(out[0], Fault) and out[0].code == -161
    assert out[1:] == [b"*IDN?"]


def test_overlong_text_message_is_dropped_as_input_buffer_overrun():
    framer = MessageFramer(max_message_bytes=50, max_block_bytes=100)
    out = framer.feed(b"A" * 80)
    assert [type(o) for o in out] == [Fault] and out[0].code == -363
    assert framer.feed(b"B" * 30 + b"\n*CLS\n") == [b"*CLS"]  # rest of the long line dropped


def test_block_header_waits_for_its_length_digits():
    framer = MessageFramer()
    assert framer.feed(b"D w,#") == []
    assert framer.feed(b"2") == []
    assert framer.feed(b"0") == []
    assert framer.feed(b"4\n\n\n") == []  # three of the four payload bytes
    assert framer.feed(b"\n\n") == [b"D w,#204\n\n\n\n"]


# ----------------------------------------------------------------------------- parsing
def test_headers_queries_compound_units_and_parameter_kinds():
    units = list(parse_units(b':SOUR1:FUNC:ARB:SRAT 1.5 MHZ;VOLT? MAX;*OPC?;DATA w,-1,+.5,2e-1,#H1F,\'it\'\'s\''))
    assert [u.header for u in units] == [":SOUR1:FUNC:ARB:SRAT", "VOLT?", "*OPC?", "DATA"]
    assert units[0].absolute and not units[1].absolute and units[2].common
    p = units[0].params[0]
    assert p.kind == "num" and p.value == pytest.approx(1.5e6) and p.unit == "HZ"
    assert units[1].query and units[1].params[0].kind == "char" and units[1].params[0].value == "MAX"
    kinds = [(q.kind, q.value) for q in units[3].params]
    assert kinds == [("char", "W"), ("num", -1.0), ("num", 0.5), ("num", 0.2), ("num", 31.0), ("str", "it's")]
    assert units[3].params[0].text == "w"  # names keep their case


@pytest.mark.parametrize("message, code", [
    (b"\x80\x81", -101),
    (b"VOLT 1;;", -102),
    (b"VOLT 1 2", -103),
    (b"VOLT 1,", -109),
    (b"ABCDEFGHIJKLMNOP 1", -112),
    (b"VOLT 1 FURLONG", -131),
    (b"D w,#3ab", -161),
    (b"D w,#14ab", -161),
    (b"D 'open", -151),
    (b"VOLT 1e999", -120),
])
def test_syntax_errors_have_scpi_numbers(message, code):
    with pytest.raises(ScpiError) as err:
        list(parse_units(message))
    assert err.value.code == code


def test_units_before_a_syntax_error_are_still_yielded():
    gen = parse_units(b"*CLS;VOLT 1 2;*RST")
    assert next(gen).header == "*CLS"
    with pytest.raises(ScpiError):
        next(gen)


def test_indefinite_block_runs_to_the_end_of_the_message():
    (unit,) = list(parse_units(b"D w,#0abc,def"))
    assert unit.params[1].value == b"abc,def"


# ----------------------------------------------------------------------------- error queue
def test_error_queue_fifo_overflow_and_entry_format():
    q = ErrorQueue(depth=4)
    assert q.pop() == '0,"No error"'
    for code in (-113, -222, -104, -108, -109, -161):
        q.push(ScpiError(code, 'detail with "quotes"'))
    assert q.codes() == [-113, -222, -104, -350]
    assert q.pop() == '-113,"Undefined header;detail with \'quotes\'"'
    q.push(ScpiError(-160))
    assert q.codes() == [-222, -104, -350, -160]
    q.clear()
    assert len(q) == 0


def test_unknown_error_number_is_a_programming_error():
    with pytest.raises(ValueError):
        ScpiError(-999)
