"""``AnalogIO`` over pyvisa for a Keysight U2300A-series multifunction DAQ (SCPI on a raw
socket, e.g. ``TCPIP::127.0.0.1::5027::SOCKET``; ``afm-lab serve-sim`` serves one that
fronts the same virtual AFM as its AWG and scope).

The backend's own reading of the U2300A Series Programmer's Reference (never the
emulator's constants). Mapping of the thesis's wiring (Table 3.1) onto the instrument's
channel numbers: ``"ai0"`` (the Nanoscope RMS error signal) is channel 101, ``"ao0"``
(the Z-piezo command before the x50 amplifier) is channel 201.

On open (and ``configure_input_range_v``) the backend sets what it relies on,
``ROUT:CHAN:POL BIP`` for 101 and 201 and ``ROUT:CHAN:RANG <range>,(@101)``, and reads
both back (``ROUT:CHAN:RANG? (@101)``, ``ROUT:CHAN:POL? (@101,201)``). ``read`` sends
``MEAS:VOLT? (@101)``; ``write`` sends ``SOUR:VOLT <V>,(@201)`` and checks ``SYST:ERR?``;
``output_v`` reads the output back (``SOUR:VOLT? (@201)``: the quantized value the
instrument outputs), which ``experiments.zaxis`` uses as the Z read-back.

One backend may be shared by threads (the Z loop and a procedure): every exchange holds
the session's lock. Requests are checked against ``DAQ_BENCHTOP`` (channels, +/-10 V
output, input ranges) and raise ``LimitExceeded`` before anything is sent; errors the
instrument queues raise ``InstrumentError``. Closing leaves the output at its last value
(like DAQmx).
"""

from __future__ import annotations

import math
import numbers

from afm_lab.config.limits import DAQ_BENCHTOP, SCPI, DaqLimits
from afm_lab.errors import InstrumentError, LimitExceeded
from afm_lab.instruments.base import ERROR_SIGNAL_CHANNEL, Z_COMMAND_CHANNEL
from afm_lab.instruments.visa_common import ScpiBackend, visa_options, visa_runtime_present

DEFAULT_RESOURCE = f"TCPIP::127.0.0.1::{SCPI.daq_port}::SOCKET"
runtime_present = visa_runtime_present  # probed by ``afm-lab instruments list``
#: U2300A-series channel numbers (the backend's own, from the programming guide: analog
#: inputs 101..., analog outputs 201...). Logical channel -> instrument channel number.
INPUT_CHANNEL = 101
OUTPUT_CHANNEL = 201
INPUTS = {ERROR_SIGNAL_CHANNEL: INPUT_CHANNEL}
OUTPUTS = {Z_COMMAND_CHANNEL: OUTPUT_CHANNEL}


class VisaDaq(ScpiBackend):
    """U2300A-series DAQ. ``options``: ``visa_library``, ``timeout_s``, ``reset``
    (``visa_common.VISA_OPTIONS``, but default False here: ``*RST`` sets the output to
    0 V, a Z jump of up to the whole piezo range on open) and ``ai_range_v``
    (the +/- input range, one of ``limits.ai_ranges_v``; default the widest).
    Keyword-only hooks: ``resource_manager``, ``log(text)`` (sees the SCPI traffic),
    ``limits``; ``clock`` and ``plant`` are accepted for the one constructor shape and
    not used. InputError / LimitExceeded for bad options before anything is opened."""

    kind = "DAQ"

    def __init__(self, resource: str = DEFAULT_RESOURCE, options: dict | None = None, *, clock=None,
                 plant=None, resource_manager=None, log=None, limits: DaqLimits = DAQ_BENCHTOP) -> None:
        opts = visa_options(options, {"ai_range_v": None, "reset": False}, "VisaDaq")
        self._limits = limits
        range_v = max(limits.ai_ranges_v) if opts["ai_range_v"] is None else opts["ai_range_v"]
        self._check_ai_range(range_v)
        self._ai_range_v = float(range_v)
        super().__init__(resource, opts, resource_manager=resource_manager, log=log, setup=self._send_range)

    # ------------------------------------------------------------------ channels
    def input_channels(self) -> list[str]:
        self._check_open()
        return list(INPUTS)

    def output_channels(self) -> list[str]:
        self._check_open()
        return list(OUTPUTS)

    @staticmethod
    def _channel(channel: str, table: dict[str, int]) -> int:
        if channel not in table:
            raise LimitExceeded("channel", channel, f"one of {list(table)}")
        return table[channel]

    def input_range_v(self, channel: str) -> tuple[float, float]:
        self._check_open()
        self._channel(channel, INPUTS)
        return (-self._ai_range_v, self._ai_range_v)

    def output_range_v(self, channel: str) -> tuple[float, float]:
        self._check_open()
        self._channel(channel, OUTPUTS)
        return (self._limits.ao_min_v, self._limits.ao_max_v)

    def _check_ai_range(self, range_v: float) -> None:
        if range_v not in self._limits.ai_ranges_v:
            raise LimitExceeded("ai_range_v", range_v, f"one of {self._limits.ai_ranges_v} V")

    def _send_range(self) -> None:
        """Polarity and range of the input (and the output's polarity), read back."""
        with self._io.lock:
            self._io.write(f"ROUT:CHAN:POL BIP,(@{INPUT_CHANNEL},{OUTPUT_CHANNEL});"
                           f":ROUT:CHAN:RANG {self._ai_range_v:.15g},(@{INPUT_CHANNEL})")
            self._io.check("set the input range")
            answer = self._io.query(f"ROUT:CHAN:RANG? (@{INPUT_CHANNEL});:ROUT:CHAN:POL? (@{INPUT_CHANNEL},"
                                    f"{OUTPUT_CHANNEL})")
        rng, _, pol = answer.partition(";")
        try:
            ok = math.isclose(float(rng), self._ai_range_v, rel_tol=1e-9)
        except ValueError:
            ok = False
        if not ok or [p.strip() for p in pol.split(",")] != ["BIP", "BIP"]:
            raise InstrumentError(f"{self.resource}: input range / polarity read back {answer[:60]!r}, "
                                  f"expected {self._ai_range_v:g} V bipolar")

    def configure_input_range_v(self, range_v: float, channel: str = ERROR_SIGNAL_CHANNEL) -> None:
        """Select the +/- input range (volts, one of ``limits.ai_ranges_v``)."""
        self._check_open()
        self._channel(channel, INPUTS)
        self._check_ai_range(range_v)
        self._ai_range_v = float(range_v)
        with self._io.lock:
            self._send_range()
            self._io.check("configure_input_range_v")

    # ------------------------------------------------------------------ I/O
    def read(self, channel: str) -> float:
        """One reading of analog input ``channel`` (the error signal), volts."""
        self._check_open()
        number = self._channel(channel, INPUTS)
        return self._io.query_float(f"MEAS:VOLT? (@{number})")

    def write(self, channel: str, value_v: float) -> None:
        """Set analog output ``channel`` (the Z command) to ``value_v`` volts.

        Raises LimitExceeded outside the output range, before anything is sent."""
        self._check_open()
        number = self._channel(channel, OUTPUTS)
        lo, hi = self._limits.ao_min_v, self._limits.ao_max_v
        volts = float(value_v) if isinstance(value_v, numbers.Real) else math.nan
        if not (math.isfinite(volts) and lo <= volts <= hi):
            raise LimitExceeded("value_v", value_v, f"{lo:g} <= V <= {hi:g} on {channel}")
        with self._io.lock:  # the setting and its check as one exchange (thread-safe)
            self._io.write(f"SOUR:VOLT {volts:.17g},(@{number})")  # 17 digits: the exact double
            self._io.check("write")

    def output_v(self, channel: str = Z_COMMAND_CHANNEL) -> float:
        """The output's value as the instrument reports it (after its quantization), volts."""
        self._check_open()
        number = self._channel(channel, OUTPUTS)
        return self._io.query_float(f"SOUR:VOLT? (@{number})")
