"""SCPI input parsing: framing of the byte stream into program messages, and parsing of
one program message into program units (header + parameters).

Framing (``MessageFramer``): a program message ends at a newline (0x0A) that is *not*
inside an IEEE 488.2 definite-length block. A block ``#<n><length digits><data>`` is
skipped by its declared length, so payload bytes equal to the terminator (or to ``;``,
``,`` or quotes) are data, never syntax. A block longer than ``max_block_bytes`` and a
message longer than ``max_message_bytes`` are reported as faults and the framer drops
input up to the next newline (it never waits for gigabytes a header announced). An
indefinite block ``#0`` runs to the end of the message (NL^END).

Parsing (``parse_message``): units are separated by ``;``; a header is ``*NAME`` (common
command) or ``[:]MNEM[:MNEM...]`` with an optional ``?``; parameters follow after white
space, separated by ``,``: decimal numbers (with optional suffix such as ``MHZ`` or
``MV``), ``#H``/``#Q``/``#B`` integers, character data (``ON``, ``MAX``, ``CHAN1``),
strings in single or double quotes (a doubled quote is a quote) and blocks. Errors are
``ScpiError`` with the SCPI number (-101, -102, -103, -104, -120, -131, -151, -160, -161 ...).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from afm_lab.sim.emulators.errors import ScpiError

NL = 0x0A
_WS = b" \t\r"
_MNEMONIC = re.compile(rb"[A-Za-z][A-Za-z0-9_]*")
_NUMBER = re.compile(rb"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[ \t]*[eE][ \t]*[+-]?[0-9]+)?")
_SUFFIX = re.compile(rb"[ \t]*(/?[A-Za-z][A-Za-z/]*)")
_SPECIAL = re.compile(rb"[\n\"'#]")
_PLAIN = rb"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
#: A long run of plain numbers (no suffix) up to the end of the unit: parsed in one go.
_NUM_RUN = re.compile(_PLAIN + rb"(?:[ \t]*,[ \t]*" + _PLAIN + rb"){63,}[ \t]*(?=;|$)")
_NONDECIMAL = {b"H": (16, rb"[0-9A-Fa-f]+"), b"Q": (8, rb"[0-7]+"), b"B": (2, rb"[01]+")}
#: Longest program mnemonic (SCPI: 12 characters; the 33500B also allows that).
MAX_MNEMONIC_CHARS = 12

#: Unit suffix -> (unit class, multiplier). Multipliers follow SCPI (M = milli, MA = mega;
#: MHZ and MOHM are the SCPI exceptions meaning mega).
SUFFIXES = {
    "HZ": ("HZ", 1.0), "KHZ": ("HZ", 1e3), "MHZ": ("HZ", 1e6), "MAHZ": ("HZ", 1e6), "GHZ": ("HZ", 1e9),
    "V": ("V", 1.0), "MV": ("V", 1e-3), "UV": ("V", 1e-6), "KV": ("V", 1e3),
    "VPP": ("V", 1.0), "MVPP": ("V", 1e-3),
    "S": ("S", 1.0), "MS": ("S", 1e-3), "US": ("S", 1e-6), "NS": ("S", 1e-9),
    "SA/S": ("SA/S", 1.0), "KSA/S": ("SA/S", 1e3), "MSA/S": ("SA/S", 1e6), "GSA/S": ("SA/S", 1e9),
}


# ============================================================================ framing
@dataclass
class Fault:
    """Input the framer had to drop: ``code`` and ``detail`` for the error queue."""

    code: int
    detail: str


class MessageFramer:
    """Incremental splitter of a byte stream into program messages (bytes without the
    terminator). ``feed`` returns the complete messages and faults found so far, in order.
    """

    def __init__(self, max_message_bytes: int = 1 << 20, max_block_bytes: int = 1 << 26) -> None:
        self.max_message_bytes = int(max_message_bytes)
        self.max_block_bytes = int(max_block_bytes)
        self._buf = bytearray()
        self._pos = 0  # next byte to look at
        self._quote: int | None = None  # quote character we are inside of
        self._block_end = 0  # inside a block until this index
        self._text = 0  # bytes of the current message outside blocks
        self._discard = False  # dropping until the next newline

    @property
    def pending_bytes(self) -> int:
        """Bytes received but not yet part of a complete message."""
        return len(self._buf)

    def _reset_message(self) -> None:
        self._quote = None
        self._block_end = 0
        self._text = 0

    def _drop_to_newline(self, code: int, detail: str, out: list) -> None:
        out.append(Fault(code, detail))
        self._discard = True
        del self._buf[:self._pos]  # the rest is searched for the next newline
        self._pos = 0
        self._reset_message()

    def feed(self, data: bytes) -> list:
        """Add received bytes; returns a list of ``bytes`` (messages) and ``Fault``s."""
        out: list = []
        self._buf += data
        buf = self._buf
        while self._pos < len(buf):
            if self._discard:
                i = buf.find(b"\n", self._pos)
                if i < 0:
                    del buf[:]
                    self._pos = 0
                    break
                del buf[: i + 1]
                self._pos = 0
                self._discard = False
                continue
            if self._block_end:
                if len(buf) < self._block_end:
                    self._pos = len(buf)
                    break
                self._pos = self._block_end
                self._block_end = 0
                continue
            if self._quote is None:
                # Skip plain text in one step (a byte-wise loop is slow for long text uploads).
                m = _SPECIAL.search(buf, self._pos)
                j = m.start() if m else len(buf)
                if j > self._pos:
                    self._text += j - self._pos
                    self._pos = j
                    if self._text > self.max_message_bytes:
                        self._drop_to_newline(-363, f"program message longer than {self.max_message_bytes} bytes", out)
                    continue
            c = buf[self._pos]
            if c == NL:
                out.append(bytes(buf[: self._pos]))
                del buf[: self._pos + 1]
                self._pos = 0
                self._reset_message()
                continue
            if self._quote is not None:
                if c == self._quote:
                    self._quote = None
            elif c in (0x22, 0x27):
                self._quote = c
            elif c == 0x23:  # '#': maybe a definite-length block
                state = self._block_header(buf, self._pos)
                if state == "wait":
                    break
                if isinstance(state, int):
                    if state - self._pos > self.max_block_bytes:
                        self._drop_to_newline(-161, f"block of {state - self._pos} bytes is longer "
                                              f"than the input buffer ({self.max_block_bytes})", out)
                        continue
                    if state > self.max_message_bytes + self.max_block_bytes:
                        self._drop_to_newline(-363, "program message longer than the input buffer", out)
                        continue
                    self._block_end = state
                    continue
            self._pos += 1
            self._text += 1
            if self._text > self.max_message_bytes:
                self._drop_to_newline(-363, f"program message longer than {self.max_message_bytes} bytes", out)
        return out

    @staticmethod
    def _block_header(buf: bytearray, i: int):
        """At a '#': the end index of a definite block, ``"wait"`` for more bytes, or
        None when it is not a definite block (``#0``, ``#H1F``, a bad header: the message
        parser reports those)."""
        if i + 1 >= len(buf):
            return "wait"
        d = buf[i + 1]
        if not (0x31 <= d <= 0x39):
            return None
        n = d - 0x30
        if i + 2 + n > len(buf):
            # Wait for the length digits, but only while they still look like digits.
            if all(0x30 <= b <= 0x39 for b in buf[i + 2:]):
                return "wait"
            return None
        digits = bytes(buf[i + 2: i + 2 + n])
        if not digits.isdigit():
            return None
        return i + 2 + n + int(digits)


# ============================================================================ parsing
@dataclass
class Param:
    """One parameter: ``kind`` is ``num``, ``char``, ``str``, ``block`` or ``numlist`` (64 or
    more plain numbers in a row, e.g. a text waveform upload: ``value`` a float64 array,
    one ``Param`` for the whole run). Numbers carry
    ``value`` (float, multiplier applied) and ``unit`` (unit class such as ``"HZ"``, or
    ``""``); character data ``value`` is the upper-case text; strings and blocks the
    decoded text / raw bytes."""

    kind: str
    value: object
    text: str = ""
    unit: str = ""


@dataclass
class Unit:
    """One program unit: ``mnemonics`` (upper case, as typed, suffix digits included),
    ``common`` (``*IDN``), ``absolute`` (leading colon), ``query``, ``params``."""

    mnemonics: list[str]
    common: bool
    absolute: bool
    query: bool
    params: list[Param] = field(default_factory=list)

    @property
    def header(self) -> str:
        head = ("*" if self.common else (":" if self.absolute else "")) + ":".join(self.mnemonics)
        return head + ("?" if self.query else "")


def _skip_ws(msg: bytes, i: int) -> int:
    while i < len(msg) and msg[i] in _WS:
        i += 1
    return i


def _parse_header(msg: bytes, i: int) -> tuple[Unit, int]:
    common = absolute = False
    mnemonics: list[str] = []
    if i < len(msg) and msg[i] == 0x2A:  # '*'
        common = True
        i += 1
    elif i < len(msg) and msg[i] == 0x3A:  # ':'
        absolute = True
        i += 1
    while True:
        m = _MNEMONIC.match(msg, i)
        if not m:
            if i < len(msg) and (msg[i] > 0x7E or msg[i] < 0x20):
                raise ScpiError(-101, f"byte 0x{msg[i]:02X} in header")
            raise ScpiError(-102, "header expected")
        token = m.group().decode("ascii")
        if len(token) > MAX_MNEMONIC_CHARS:
            raise ScpiError(-112, token[:20])
        mnemonics.append(token.upper())
        i = m.end()
        if common or i >= len(msg) or msg[i] != 0x3A:
            break
        i += 1
    query = False
    if i < len(msg) and msg[i] == 0x3F:  # '?'
        query = True
        i += 1
    return Unit(mnemonics, common, absolute, query), i


def _parse_number(msg: bytes, i: int) -> tuple[Param, int]:
    m = _NUMBER.match(msg, i)
    if not m:
        raise ScpiError(-102, "number expected")
    text = m.group().decode("ascii")
    try:
        value = float(text.replace(" ", "").replace("\t", ""))
    except ValueError:
        raise ScpiError(-120, text) from None
    j = m.end()
    unit = ""
    s = _SUFFIX.match(msg, j)
    if s and s.group(1):
        suffix = s.group(1).decode("ascii").upper()
        if suffix not in SUFFIXES:
            raise ScpiError(-131, suffix)
        unit, mult = SUFFIXES[suffix]
        value *= mult
        j = s.end()
    if not math.isfinite(value):
        raise ScpiError(-120, f"{text} is not a finite number")
    return Param("num", value, text, unit), j


def _parse_string(msg: bytes, i: int) -> tuple[Param, int]:
    q = msg[i]
    j = i + 1
    out = bytearray()
    while True:
        k = msg.find(bytes([q]), j)
        if k < 0:
            raise ScpiError(-151, "unterminated string")
        out += msg[j:k]
        if k + 1 < len(msg) and msg[k + 1] == q:
            out.append(q)
            j = k + 2
            continue
        j = k + 1
        break
    try:
        text = out.decode("ascii")
    except UnicodeDecodeError:
        raise ScpiError(-151, "non-ASCII byte in string") from None
    return Param("str", text, text), j


def _parse_hash(msg: bytes, i: int) -> tuple[Param, int]:
    if i + 1 >= len(msg):
        raise ScpiError(-161, "'#' at end of message")
    d = msg[i + 1:i + 2]
    if d.upper() in _NONDECIMAL:
        base, pat = _NONDECIMAL[d.upper()]
        m = re.compile(pat).match(msg, i + 2)
        if not m:
            raise ScpiError(-120, f"#{d.decode('ascii', 'replace')} without digits")
        return Param("num", float(int(m.group(), base)), m.group().decode("ascii")), m.end()
    if d == b"0":  # indefinite block: everything to the end of the message
        return Param("block", bytes(msg[i + 2:])), len(msg)
    if not d.isdigit():
        raise ScpiError(-161, "'#' must be followed by the length digit count")
    n = int(d)
    digits = msg[i + 2:i + 2 + n]
    if len(digits) < n or not digits.isdigit():
        raise ScpiError(-161, "block length digits")
    length = int(digits)
    start = i + 2 + n
    if start + length > len(msg):
        raise ScpiError(-161, f"block declares {length} bytes, {len(msg) - start} present")
    return Param("block", bytes(msg[start:start + length])), start + length


def _parse_param(msg: bytes, i: int) -> tuple[Param, int]:
    c = msg[i]
    if c in (0x22, 0x27):
        return _parse_string(msg, i)
    if c == 0x23:
        return _parse_hash(msg, i)
    if c in b"+-.0123456789":
        return _parse_number(msg, i)
    m = _MNEMONIC.match(msg, i)
    if m:
        text = m.group().decode("ascii")
        if len(text) > MAX_MNEMONIC_CHARS:
            raise ScpiError(-141, text[:20])
        return Param("char", text.upper(), text), m.end()
    if c > 0x7E or c < 0x20:
        raise ScpiError(-101, f"byte 0x{c:02X} in parameter")
    raise ScpiError(-102, f"unexpected {chr(c)!r} in parameter")


def parse_units(msg: bytes):
    """Yield the ``Unit``s of one program message in order; raises ``ScpiError`` at the
    first syntax error (units before it have been yielded and may be executed)."""
    i = _skip_ws(msg, 0)
    if i >= len(msg):
        return
    while True:
        unit, i = _parse_header(msg, i)
        if i < len(msg) and msg[i] not in _WS and msg[i] != 0x3B:
            c = msg[i]
            if c > 0x7E or c < 0x20:
                raise ScpiError(-101, f"byte 0x{c:02X} after header")
            raise ScpiError(-102 if c != 0x2C else -103, f"unexpected {chr(c)!r} after header")
        i = _skip_ws(msg, i)
        if i < len(msg) and msg[i] != 0x3B:
            while True:
                run = _NUM_RUN.match(msg, i) if msg[i] in b"+-.0123456789" else None
                if run is not None:
                    values = np.array(run.group().replace(b" ", b"").replace(b"\t", b"").split(b","))
                    param = Param("numlist", values.astype(np.float64))
                    i = run.end()
                else:
                    param, i = _parse_param(msg, i)
                unit.params.append(param)
                i = _skip_ws(msg, i)
                if i >= len(msg) or msg[i] == 0x3B:
                    break
                if msg[i] != 0x2C:
                    c = msg[i]
                    if c > 0x7E or c < 0x20:
                        raise ScpiError(-101, f"byte 0x{c:02X} between parameters")
                    raise ScpiError(-103, f"expected ',' or ';', found {chr(c)!r}")
                i = _skip_ws(msg, i + 1)
                if i >= len(msg) or msg[i] == 0x3B:
                    raise ScpiError(-109, "parameter expected after ','")
        yield unit
        if i >= len(msg):
            return
        i = _skip_ws(msg, i + 1)  # past ';'
        if i >= len(msg):
            return
