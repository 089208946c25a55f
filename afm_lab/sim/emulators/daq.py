"""A benchtop multifunction DAQ (Keysight U2300A / 34970A-style SCPI subset) fronting the
virtual AFM's Z chain: the analog input reads the Nanoscope RMS error signal, the analog
output is the Z-piezo command (volts before the x50 high-voltage amplifier).

Channels use the instruments' numbering: ``101`` is the analog input (``ai0`` of the
thesis's wiring: the error signal), ``201`` the analog output (``ao0``: Z command).
Commands (a channel list ``(@101)`` / ``(@201)`` may be left out: it defaults to the one
channel of that kind; lists such as ``(@101,101)`` or ranges ``(@101:101)`` are accepted)::

    *IDN? *RST *OPC? *CLS *WAI *TST? SYST:ERR? SYST:VERS?
    MEASure[:VOLTage][:DC]? [<range>|AUTO|MIN|MAX|DEF[,<resolution>|MIN|MAX|DEF],][(@101)]
    [SENSe:]VOLTage[:DC]:RANGe <range>|MIN|MAX|DEF[,(@101)]     and ...:RANGe? [(@101)]
    SOURce:VOLTage[:LEVel][:IMMediate][:AMPLitude] <V>|MIN|MAX|DEF[,(@201)]
    SOURce:VOLTage[:LEVel][:IMMediate][:AMPLitude]? [(@201)]

A reading is one NR3 number per listed channel, comma separated. The input ranges are
``DAQ_BENCHTOP.ai_ranges_v`` (bipolar, +/- volts); a range parameter selects the smallest
range that holds it (as the 34970A does); ``AUTO`` and ``DEF`` select the widest. The
input saturates at the range (the reading is clipped, no overload marker). With the
plant's ``quantize`` flag on, readings are rounded to the 16-bit code of the range and
the output to the 16-bit code of +/-10 V (``DAQ_BENCHTOP.resolution_bits``); the
``SOUR:VOLT?`` read-back is the quantized value the plant receives.

Power-on state: the output adopts the plant's current Z command (nothing moves when the
server starts); ``*RST`` sets it to 0 V and the input range to the widest.

Errors (to ``SYST:ERR?``, the command is not executed): -104 wrong parameter type or a
malformed channel list, -108 / -109 too many / missing parameters, -222 a value outside
the output range or an input range above the widest, -224 a channel the instrument does
not have (or an input channel given to ``SOUR``, an output channel to ``MEAS``).

Channel lists are IEEE 488.2 expression data, which the shared parser does not know:
``execute`` first rewrites every ``(...)`` outside strings and blocks into a quoted string
(so a quoted ``"(@101)"`` means the same thing), then parses as usual.
"""

from __future__ import annotations

import math
import re

from afm_lab.config.limits import DAQ_BENCHTOP, SCPI, DaqLimits
from afm_lab.sim.plant.quantize import quantize_v
from afm_lab.sim.emulators.errors import ScpiError
from afm_lab.sim.emulators.instrument import Args, ScpiInstrument, format_float

#: Channel numbers: the error-signal input and the Z-command output.
INPUT_CHANNEL = 101
OUTPUT_CHANNEL = 201
_LIST = re.compile(r"^\(\s*@\s*(.*?)\s*\)$", re.S)
_NUMBER = re.compile(r"^[0-9]{1,6}$")
#: Most channels one list may name (a bound on the work a malformed list can cause).
MAX_LIST_CHANNELS = 64


def expressions_to_strings(message: bytes) -> bytes:
    """``message`` with every parenthesized expression outside quotes and definite-length
    blocks turned into a double-quoted string (inner double quotes doubled). An
    expression that is not closed before the end of its program unit (``;``) is left as
    it is (the parser then reports the syntax error)."""
    if b"(" not in message:
        return message
    out = bytearray()
    i, n = 0, len(message)
    quote = None
    while i < n:
        c = message[i]
        if quote is not None:
            out.append(c)
            if c == quote:
                quote = None
            i += 1
            continue
        if c in (0x22, 0x27):
            quote = c
        elif c == 0x23 and i + 1 < n and 0x31 <= message[i + 1] <= 0x39:  # '#<n><len>': skip the block
            k = message[i + 1] - 0x30
            digits = message[i + 2:i + 2 + k]
            if len(digits) == k and digits.isdigit():
                end = min(n, i + 2 + k + int(digits))
                out += message[i:end]
                i = end
                continue
        elif c == 0x28:  # '('
            j = i + 1
            while j < n and message[j] not in (0x29, 0x3B, 0x28, 0x22, 0x27):
                j += 1
            if j < n and message[j] == 0x29:
                out += b'"' + message[i:j + 1] + b'"'
                i = j + 1
                continue
        out.append(c)
        i += 1
    return bytes(out)


def parse_channel_list(text: str, allowed: tuple[int, ...], header: str) -> list[int]:
    """Channel numbers of ``(@a,b,c:d)``; ScpiError -104 when malformed, -224 for a
    channel not in ``allowed``."""
    m = _LIST.match(text)
    if not m:
        raise ScpiError(-104, f"{header}: channel list (@{allowed[0]}) expected")
    channels: list[int] = []
    for item in m.group(1).split(","):
        ends = [part.strip() for part in item.split(":")]
        if len(ends) > 2 or not all(_NUMBER.match(e) for e in ends):
            raise ScpiError(-104, f"{header}: channel list item {item.strip()[:12]!r}")
        lo, hi = int(ends[0]), int(ends[-1])
        if hi < lo or hi - lo + len(channels) >= MAX_LIST_CHANNELS:
            raise ScpiError(-224, f"{header}: channel range {lo}:{hi}")
        for ch in range(lo, hi + 1):
            if ch not in allowed:
                raise ScpiError(-224, f"{header}: channel {ch}; this instrument has {list(allowed)}")
            channels.append(ch)
    return channels


class BenchtopDaq(ScpiInstrument):
    """The simulated DAQ; ``plant`` is the ``VirtualAFM`` whose error signal it reads and
    whose Z command it writes (only through the plant's public methods)."""

    model = "Virtual U2300A-style DAQ (virtual AFM)"
    serial = "SIMU2300"

    def __init__(self, plant, limits: DaqLimits = DAQ_BENCHTOP) -> None:
        self.plant = plant
        self.limits = limits
        self.output_v = float(plant.z_command_v)  # power-on: keep the plant's Z command
        self.range_v = max(limits.ai_ranges_v)
        self._powered = False
        super().__init__(SCPI.daq_error_queue)
        self._powered = True

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        self.range_v = max(self.limits.ai_ranges_v)
        if self._powered:
            self._set_output(0.0)

    def _set_output(self, value_v: float) -> None:
        if self.plant.config.quantize:
            value_v = quantize_v(value_v, self.limits.ao_min_v, self.limits.ao_max_v, self.limits.resolution_bits)
        self.plant.set_z_command_v(float(value_v))
        self.output_v = float(value_v)

    def reading_v(self) -> float:
        """One reading of the error signal (``VirtualAFM.daq_error_signal_v``: now, or as
        of the latest integrated instant while a digitizer record holds the plant behind
        the clock), clipped to the range, quantized when the plant's ``quantize`` flag is
        on; volts."""
        # The plant's DAQ-side read never waits for a digitizer record (as on the real rig).
        value = min(max(self.plant.daq_error_signal_v(), -self.range_v), self.range_v)
        if self.plant.config.quantize:
            value = quantize_v(value, -self.range_v, self.range_v, self.limits.resolution_bits)
        return float(value)

    # ------------------------------------------------------------------ parsing helpers
    def execute(self, message: bytes, gone=None) -> bytes:
        """Run one program message (channel-list expressions made strings first)."""
        return super().execute(expressions_to_strings(message), gone)

    @staticmethod
    def _is_list(a: Args, i: int) -> bool:
        p = a.params[i]
        return p.kind == "str" and str(p.value).lstrip().startswith("(")

    def _channels(self, a: Args, allowed: tuple[int, ...], max_values: int) -> tuple[list[int], int]:
        """(channels, number of value parameters before the list); the list is the last
        parameter or absent (default: the first allowed channel)."""
        if a.params and self._is_list(a, len(a) - 1):
            n_values = len(a) - 1
            channels = parse_channel_list(str(a.params[-1].value), allowed, a.header)
        else:
            n_values = len(a)
            channels = [allowed[0]]
        if n_values > max_values:
            raise ScpiError(-108, a.header)
        for i in range(n_values):
            if self._is_list(a, i):
                raise ScpiError(-104, f"{a.header}: the channel list goes last")
        return channels, n_values

    def _range_param(self, a: Args, i: int) -> float:
        ranges = self.limits.ai_ranges_v
        widest = max(ranges)
        value = a.number(i, "V", {"MINIMUM": min(ranges), "MAXIMUM": widest, "DEFAULT": widest,
                                  "AUTO": widest})
        value = abs(value)
        fitting = [r for r in sorted(ranges) if r >= value]
        if not fitting:
            raise ScpiError(-222, f"{a.header} {value:g}: input ranges are {list(ranges)} V")
        return fitting[0]

    # ------------------------------------------------------------------ commands
    def _register(self) -> None:
        t = self.tree
        t.add("MEASure[:VOLTage][:DC]", query_handler=self._measure)
        t.add("[SENSe]:VOLTage[:DC]:RANGe", self._set_range, self._q_range)
        t.add("SOURce:VOLTage[:LEVel][:IMMediate][:AMPLitude]", self._set_source, self._q_source)

    def _measure(self, a: Args) -> str:
        channels, n_values = self._channels(a, (INPUT_CHANNEL,), 2)
        if n_values >= 1:
            range_v = self._range_param(a, 0)
            if n_values == 2:  # resolution: accepted (any positive number) and not used
                res = a.number(1, "V", {"MINIMUM": 0.0, "MAXIMUM": 0.0, "DEFAULT": 0.0})
                if res < 0:
                    raise ScpiError(-222, f"{a.header}: resolution {res:g} < 0")
            self.range_v = range_v
        return ",".join(format_float(self.reading_v()) for _ in channels)

    def _set_range(self, a: Args) -> None:
        _, n_values = self._channels(a, (INPUT_CHANNEL,), 1)
        if n_values < 1:
            raise ScpiError(-109, a.header)
        self.range_v = self._range_param(a, 0)

    def _q_range(self, a: Args) -> str:
        channels, _ = self._channels(a, (INPUT_CHANNEL,), 0)
        return ",".join(format_float(self.range_v) for _ in channels)

    def _set_source(self, a: Args) -> None:
        _, n_values = self._channels(a, (OUTPUT_CHANNEL,), 1)
        if n_values < 1:
            raise ScpiError(-109, a.header)
        lo, hi = self.limits.ao_min_v, self.limits.ao_max_v
        value = a.number(0, "V", {"MINIMUM": lo, "MAXIMUM": hi, "DEFAULT": 0.0})
        if not (math.isfinite(value) and lo <= value <= hi):
            raise ScpiError(-222, f"{a.header} {value:g}: {lo:g} .. {hi:g} V")
        self._set_output(value)

    def _q_source(self, a: Args) -> str:
        channels, _ = self._channels(a, (OUTPUT_CHANNEL,), 0)
        return ",".join(format_float(self.output_v) for _ in channels)

    def close(self) -> None:
        """Server shutdown: refuse further commands (the output keeps its value, as a
        DAQ's analog output does when nobody talks to it)."""
        self.closing.set()
