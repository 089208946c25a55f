"""A Keysight U2300A-series USB/LAN multifunction DAQ (U2331A, U2351A, U2353A ...)
fronting the virtual AFM's Z chain: analog input 101 reads the Nanoscope RMS error
signal, analog output 201 is the Z-piezo command (volts before the x50 amplifier).

The emulator's own reading of the U2300A Series Programmer's Reference; nothing is
shared with the VISA backend. The commands are the rows of ``BenchtopDaq.command_table``
(``docs/emulators.md``). Channel lists are ``(@101)``, ``(@101,102)`` or ``(@101:104)``;
where a list may be left out it defaults to the first channel of that kind.

Inputs ``101 ..`` (the model's count; only 101 is connected, the others read 0 V) have a
range (``ROUTe:CHANnel:RANGe``, one of the model's ranges or ``AUTO``: the widest) and a
polarity (``ROUTe:CHANnel:POLarity BIPolar`` +/-range, ``UNIPolar`` 0 .. range; readings
saturate there). ``MEASure[:VOLTage][:DC]? [(@list)]`` answers one NR3 reading per channel.
``ROUTe:SCAN`` / ``ACQuire:SRATe`` / ``ACQuire:POINts`` set up the scan list and the
sampling of a buffered acquisition (accepted and remembered; the single-shot ``MEAS?``
is what the virtual AFM serves). Outputs ``201``, ``202``: ``SOURce:VOLTage <V>,(@20n)``,
+/-10 V (``BIPolar``, default) or 0 .. 10 V (``UNIPolar``); 201 is the Z command.

With the plant's ``quantize`` flag on, readings are rounded to the model's ADC code of
the range and the output to its DAC code (12 bits on the U2331A, 16 on the others); the
``SOUR:VOLT?`` read-back is the value the plant receives. Power-on: the output adopts
the plant's Z command (nothing moves when the server starts); ``*RST`` sets the outputs
to 0 V, the inputs to +/-10 V bipolar, the scan list to 101, 1 kSa/s, 1000 points.

Errors: -104 wrong type / malformed channel list, -108 / -109 too many / missing
parameters, -222 an output value or a sample rate outside the range, -224 a range the
model does not have or a channel it does not have (or an input channel given to
``SOUR``, an output channel to ``MEAS``).

Channel lists are IEEE 488.2 expression data, which the shared parser does not know:
``execute`` first rewrites every ``(...)`` outside strings and blocks into a quoted
string (so a quoted ``"(@101)"`` means the same thing), then parses as usual.
"""

from __future__ import annotations

import math
import re

from dataclasses import dataclass

from afm_lab.sim.plant.quantize import quantize_v
from afm_lab.sim.emulators.errors import ScpiError
from afm_lab.sim.emulators.instrument import Args, ScpiInstrument, format_float

#: The wired channels: the error-signal input and the Z-command output.
INPUT_CHANNEL = 101
OUTPUT_CHANNEL = 201
AO_MIN_V, AO_MAX_V = -10.0, 10.0
MIN_SRATE_HZ = 3.0
ERROR_QUEUE_DEPTH = 20


@dataclass(frozen=True)
class DaqModel:
    """One U2300A-series model: analog inputs, outputs, bits, bipolar ranges (V),
    highest sample rate (Sa/s)."""

    name: str
    inputs: int
    outputs: int
    bits: int
    ranges_v: tuple[float, ...]
    max_srate_hz: float


MODELS = {m.name: m for m in (
    DaqModel("U2331A", 64, 2, 12, (10.0, 5.0, 2.5, 1.25, 1.0, 0.5, 0.25, 0.2, 0.05), 3e6),
    DaqModel("U2351A", 16, 2, 16, (10.0, 5.0, 2.5, 1.25), 250e3),
    DaqModel("U2353A", 16, 2, 16, (10.0, 5.0, 2.5, 1.25), 500e3),
)}
DEFAULT_MODEL = "U2351A"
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
    whose Z command it writes (only through the plant's public methods); ``model`` one
    of ``MODELS``."""

    manufacturer = "Keysight Technologies"
    firmware = "A.02.04"

    def __init__(self, plant, model: str = DEFAULT_MODEL) -> None:
        if model not in MODELS:
            raise ValueError(f"DAQ model {model!r}: one of {sorted(MODELS)}")
        self.plant = plant
        self.spec = MODELS[model]
        self.model = model
        self.serial = f"SIM{model}"
        self.inputs = tuple(range(101, 101 + self.spec.inputs))
        self.outputs = tuple(range(201, 201 + self.spec.outputs))
        self.output_v = {ch: 0.0 for ch in self.outputs}
        self.output_v[OUTPUT_CHANNEL] = float(plant.z_command_v)  # power-on: keep the plant's Z command
        self._powered = False
        super().__init__(ERROR_QUEUE_DEPTH)
        self._powered = True

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        widest = max(self.spec.ranges_v)
        self.range_v = {ch: widest for ch in self.inputs}
        self.auto = {ch: False for ch in self.inputs}
        self.polarity = {ch: "BIP" for ch in self.inputs + self.outputs}
        self.scan = [INPUT_CHANNEL]
        self.srate_hz = 1000.0
        self.points = 1000
        if self._powered:
            for ch in self.outputs:
                self._set_output(ch, 0.0)

    def _ao_limits(self, ch: int) -> tuple[float, float]:
        return (0.0 if self.polarity[ch] == "UNIP" else AO_MIN_V), AO_MAX_V

    def _set_output(self, ch: int, value_v: float) -> None:
        lo, hi = self._ao_limits(ch)
        if self.plant.config.quantize:
            value_v = quantize_v(value_v, lo, hi, self.spec.bits)
        if ch == OUTPUT_CHANNEL:
            self.plant.set_z_command_v(float(value_v))
        self.output_v[ch] = float(value_v)

    def reading_v(self, ch: int = INPUT_CHANNEL) -> float:
        """One reading of input ``ch`` (101: ``VirtualAFM.daq_error_signal_v``, now or as
        of the latest integrated instant; the others 0 V), clipped to the range and
        polarity, quantized when the plant's ``quantize`` flag is on; volts."""
        # The plant's DAQ-side read never waits for a digitizer record (as on the real rig).
        value = self.plant.daq_error_signal_v() if ch == INPUT_CHANNEL else 0.0
        r = self.range_v[ch]
        lo = 0.0 if self.polarity[ch] == "UNIP" else -r
        value = min(max(value, lo), r)
        if self.plant.config.quantize:
            value = quantize_v(value, lo, r, self.spec.bits)
        return float(value)

    # ------------------------------------------------------------------ parsing helpers
    def execute(self, message: bytes, gone=None, errors=None) -> bytes:
        """Run one program message (channel-list expressions made strings first)."""
        return super().execute(expressions_to_strings(message), gone, errors)

    @staticmethod
    def _is_list(a: Args, i: int) -> bool:
        p = a.params[i]
        return p.kind == "str" and str(p.value).lstrip().startswith("(")

    def _channels(self, a: Args, allowed: tuple[int, ...], n_values: int, required: bool = False) -> list[int]:
        """Channels of the list that follows exactly ``n_values`` value parameters
        (default: the first allowed channel, unless ``required``)."""
        if len(a) < n_values or (len(a) == n_values and n_values and self._is_list(a, n_values - 1)):
            raise ScpiError(-109, a.header)
        for i in range(n_values):
            if self._is_list(a, i):
                raise ScpiError(-104, f"{a.header}: the channel list goes last")
        if len(a) == n_values:
            if required:
                raise ScpiError(-109, f"{a.header}: channel list expected")
            return [allowed[0]]
        if len(a) > n_values + 1:
            raise ScpiError(-108, a.header)
        if not self._is_list(a, n_values):
            raise ScpiError(-104 if n_values == 0 else -108, f"{a.header}: channel list (@...) expected")
        return parse_channel_list(str(a.params[n_values].value), allowed, a.header)

    # ------------------------------------------------------------------ commands
    def _register(self) -> None:
        add = self.add
        add("MEASure[:VOLTage][:DC]", None, self._measure,
            "single reading per input channel, V: MEAS? [(@101)]")
        add("ROUTe:CHANnel:RANGe", self._set_range, self._q_range,
            "input range <V>|AUTO,(@list): one of the model's ranges (default 10)")
        add("ROUTe:CHANnel:POLarity", self._set_polarity, self._q_polarity,
            "BIPolar | UNIPolar,(@list) of inputs or outputs (default BIP)")
        add("ROUTe:SCAN", self._set_scan, self._q_scan, "scan list of a buffered acquisition (default (@101))")
        add("ACQuire:SRATe", self._set_srate, lambda a: self._no_args(a) or format_float(self.srate_hz),
            "sample rate of a buffered acquisition, Sa/s (default 1000)")
        add("ACQuire:POINts", self._set_points, lambda a: self._no_args(a) or str(self.points),
            "points per channel of a buffered acquisition (default 1000)")
        add("[SOURce]:VOLTage[:LEVel]", self._set_source, self._q_source,
            "output <V>,(@201): +/-10 V bipolar, 0..10 V unipolar (201 = Z command)")

    def _measure(self, a: Args) -> str:
        channels = self._channels(a, self.inputs, 0)
        return ",".join(format_float(self.reading_v(ch)) for ch in channels)

    def _set_range(self, a: Args) -> None:
        channels = self._channels(a, self.inputs, 1)
        p = a.params[0]
        if p.kind == "char" and p.value in ("AUTO",):
            for ch in channels:
                self.range_v[ch], self.auto[ch] = max(self.spec.ranges_v), True
            return
        value = a.number(0, "V", {"MINIMUM": min(self.spec.ranges_v), "MAXIMUM": max(self.spec.ranges_v),
                                  "DEFAULT": max(self.spec.ranges_v)})
        match = [r for r in self.spec.ranges_v if math.isclose(r, value, rel_tol=1e-9)]
        if not match:
            raise ScpiError(-224, f"{a.header} {value:g}: ranges are {list(self.spec.ranges_v)} V")
        for ch in channels:
            self.range_v[ch], self.auto[ch] = match[0], False

    def _q_range(self, a: Args) -> str:
        channels = self._channels(a, self.inputs, 0)
        return ",".join("AUTO" if self.auto[ch] else format_float(self.range_v[ch]) for ch in channels)

    def _set_polarity(self, a: Args) -> None:
        channels = self._channels(a, self.inputs + self.outputs, 1)
        pol = a.choice(0, {"BIP": "BIP", "BIPOLAR": "BIP", "UNIP": "UNIP", "UNIPOLAR": "UNIP"})
        for ch in channels:
            self.polarity[ch] = pol
            if ch in self.outputs:
                lo, hi = self._ao_limits(ch)
                if not lo <= self.output_v[ch] <= hi:
                    self._set_output(ch, min(max(self.output_v[ch], lo), hi))

    def _q_polarity(self, a: Args) -> str:
        channels = self._channels(a, self.inputs + self.outputs, 0)
        return ",".join(self.polarity[ch] for ch in channels)

    def _set_scan(self, a: Args) -> None:
        self.scan = self._channels(a, self.inputs, 0, required=True)

    def _q_scan(self, a: Args) -> str:
        a.count(0)
        return "(@" + ",".join(str(ch) for ch in self.scan) + ")"

    def _set_srate(self, a: Args) -> None:
        a.count(1)
        top = self.spec.max_srate_hz
        value = a.number(0, ("HZ", "SA/S"), {"MINIMUM": MIN_SRATE_HZ, "MAXIMUM": top})
        if not MIN_SRATE_HZ <= value <= top:
            raise ScpiError(-222, f"{a.header} {value:g}: {MIN_SRATE_HZ:g} .. {top:g} Sa/s")
        self.srate_hz = value

    def _set_points(self, a: Args) -> None:
        a.count(1)
        n = a.integer(0, {"MINIMUM": 1, "MAXIMUM": 8_000_000})
        if not 1 <= n <= 8_000_000:
            raise ScpiError(-222, f"{a.header} {n}: 1 .. 8000000")
        self.points = n

    def _set_source(self, a: Args) -> None:
        channels = self._channels(a, self.outputs, 1)
        value = a.number(0, "V", {"MINIMUM": AO_MIN_V, "MAXIMUM": AO_MAX_V, "DEFAULT": 0.0})
        for ch in channels:
            lo, hi = self._ao_limits(ch)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ScpiError(-222, f"{a.header} {value:g}: {lo:g} .. {hi:g} V")
        for ch in channels:
            self._set_output(ch, value)

    def _q_source(self, a: Args) -> str:
        channels = self._channels(a, self.outputs, 0)
        return ",".join(format_float(self.output_v[ch]) for ch in channels)

    def close(self) -> None:
        """Server shutdown: refuse further commands (the output keeps its value, as a
        DAQ's analog output does when nobody talks to it)."""
        self.closing.set()
