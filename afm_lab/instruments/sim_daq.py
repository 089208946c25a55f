"""Simulated multifunction DAQ (NI PXI-6221 rules) wired to the virtual AFM.

``"ai0"`` reads the Nanoscope RMS error signal; ``"ao0"`` writes the Z command (volts
before the x50 high-voltage amplifier). Both are +/-10 V; writing outside the output range
raises ``LimitExceeded`` before anything changes. With the plant's ``quantize`` flag on,
both directions are rounded to 16-bit codes (section 3.3.1, eq. 16); reads are clipped at
the input range.

Like the real card, the DAQ never waits for the digitizer: reads and writes go through
``VirtualAFM.daq_error_signal_v`` / ``set_z_command_v``. On a wall clock the plant's pacer
thread keeps it integrated and these calls take no lock at all (microseconds): a read
returns the error signal as of the latest integrated instant, a write is applied at the
clock time it was made. Without a pacer (virtual clock) they integrate up to now, at most
one digitizer chunk while another thread integrates a record (see
``afm_lab.sim.plant.virtual_afm``).
"""

from __future__ import annotations

import math

from afm_lab.config.limits import DAQ_6221, DaqLimits
from afm_lab.errors import LimitExceeded, NotConnected
from afm_lab.instruments.backend_options import check_options, check_resource, require_plant
from afm_lab.instruments.base import ERROR_SIGNAL_CHANNEL, Z_COMMAND_CHANNEL, Closing
from afm_lab.sim.plant.quantize import quantize_v


class SimDaq(Closing):
    """``AnalogIO`` backed by a ``VirtualAFM`` plant."""

    def __init__(self, resource: str = "sim-daq", options: dict | None = None, *, clock=None, plant=None,
                 limits: DaqLimits = DAQ_6221) -> None:
        """``plant``: the ``VirtualAFM`` (required; its clock is the one used). No options
        (InputError for any key, or for a missing plant)."""
        check_options(options, {}, "SimDaq")
        self.resource = check_resource(resource, "SimDaq")
        self.plant = require_plant(plant, "SimDaq")
        self._limits = limits
        self._ai_range = (-max(limits.ai_ranges_v), max(limits.ai_ranges_v))
        self._ao_range = (limits.ao_min_v, limits.ao_max_v)
        self._open = True
        self.plant.attach()  # keeps the plant's pacer running while open (wall clock)

    def _check_open(self) -> None:
        if not self._open:
            raise NotConnected(f"DAQ {self.resource!r} is closed")

    def input_channels(self) -> list[str]:
        self._check_open()
        return [ERROR_SIGNAL_CHANNEL]

    def output_channels(self) -> list[str]:
        self._check_open()
        return [Z_COMMAND_CHANNEL]

    def input_range_v(self, channel: str) -> tuple[float, float]:
        self._check_open()
        self._check_channel(channel, self.input_channels())
        return self._ai_range

    def output_range_v(self, channel: str) -> tuple[float, float]:
        self._check_open()
        self._check_channel(channel, self.output_channels())
        return self._ao_range

    @staticmethod
    def _check_channel(channel: str, allowed: list[str]) -> None:
        if channel not in allowed:
            raise LimitExceeded("channel", channel, f"one of {allowed}")

    def read(self, channel: str) -> float:
        """One sample of the error signal, volts (as of the plant's latest integrated
        instant when a digitizer record holds it behind the clock)."""
        self._check_open()
        self._check_channel(channel, self.input_channels())
        lo, hi = self._ai_range
        value = min(max(self.plant.daq_error_signal_v(), lo), hi)
        if self.plant.config.quantize:
            value = quantize_v(value, lo, hi, self._limits.resolution_bits)
        return float(value)

    def write(self, channel: str, value_v: float) -> None:
        """Set the Z command (volts, before the amplifier)."""
        self._check_open()
        self._check_channel(channel, self.output_channels())
        lo, hi = self._ao_range
        if not (math.isfinite(value_v) and lo <= value_v <= hi):
            raise LimitExceeded("value_v", value_v, f"{lo:g} <= V <= {hi:g} on {channel}")
        if self.plant.config.quantize:
            value_v = quantize_v(value_v, lo, hi, self._limits.resolution_bits)
        self.plant.set_z_command_v(float(value_v))

    def output_v(self, channel: str = Z_COMMAND_CHANNEL) -> float:
        """The output's present value (after quantization), volts: the virtual AFM's Z
        command, so it survives a new session on the same plant like a real card's."""
        self._check_open()
        self._check_channel(channel, self.output_channels())
        return float(self.plant.z_command_v)

    def close(self) -> None:
        if self._open:
            self._open = False
            self.plant.detach()
