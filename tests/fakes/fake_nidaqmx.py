"""A stand-in for the ``nidaqmx`` package (1.7) with the PUBLIC names the NI backend uses,
enforcing NI-DAQmx's rules for on-demand single-point I/O on a PXI-6221.

Names copy ``nidaqmx``: ``Task(new_task_name="")`` with ``ai_channels.add_ai_voltage_chan(
physical_channel, name_to_assign_to_channel="", terminal_config=..., min_val, max_val,
units=...)``, ``ao_channels.add_ao_voltage_chan(physical_channel, name_to_assign_to_channel,
min_val, max_val, units)``, ``read(number_of_samples_per_channel, timeout)``,
``write(data, auto_start, timeout)``, ``channel_names``, ``close()``;
``constants.TerminalConfiguration`` / ``constants.VoltageUnits``; ``errors.Error`` /
``errors.DaqError`` (with ``error_code``) / ``errors.DaqNotFoundError``.

Rules enforced (``DaqError`` with the DAQmx code): physical channels must exist on the
device (``DEVICES``; ai0..ai15 / ao0..ao1); min/max within the card's +/-10 V; a channel
cannot be added to the same task twice; reading needs an input
channel, writing an output channel; an AO value outside the channel's [min, max] fails;
any call after ``close`` fails.

The wiring is module state: ``INPUT_V[physical] = volts`` is what an AI reads, and
``OUTPUT_V[physical]`` is the present AO value, per device, kept across tasks and sessions
like the card's output (a test can set it to open on a card whose output is non-zero;
tests reset them). The M-series internal channels ``<device>/_aoN_vs_aognd`` are AI
channels that read ``OUTPUT_V["<device>/aoN"]`` (0 V at power-up); a device listed in
``NO_INTERNAL_CHANNELS`` refuses them (``PHYSICAL_CHAN_DOES_NOT_EXIST``), as cards
without the internal multiplexer do.
"""

from __future__ import annotations

import re
import types
from enum import Enum

from afm_lab.config.limits import DAQ_6221


class TerminalConfiguration(Enum):
    RSE = 10083
    NRSE = 10078
    DIFF = 10106
    PSEUDO_DIFF = 12529
    DEFAULT = -1


class VoltageUnits(Enum):
    VOLTS = 10348
    FROM_CUSTOM_SCALE = 10065
    FROM_TEDS = 12516


constants = types.SimpleNamespace(TerminalConfiguration=TerminalConfiguration, VoltageUnits=VoltageUnits)


class Error(Exception):
    """Base error class for this module."""


class DaqNotFoundError(Error):
    pass


class DaqError(Error):
    def __init__(self, message, error_code, task_name=""):
        self._error_code = int(error_code)
        super().__init__(f"{message}\n\nStatus Code: {error_code}")

    @property
    def error_code(self):
        return self._error_code


errors = types.SimpleNamespace(Error=Error, DaqError=DaqError, DaqNotFoundError=DaqNotFoundError)

DEVICES = {"Dev1"}
INPUT_V: dict[str, float] = {}
OUTPUT_V: dict[str, float] = {}
#: Devices without internal channels (``_aoN_vs_aognd`` does not exist there).
NO_INTERNAL_CHANNELS: set[str] = set()

_INVALID_CHANNEL = -200170  # PHYSICAL_CHAN_DOES_NOT_EXIST
_OUT_OF_RANGE = -200077  # INVALID_ATTRIBUTE_VALUE / value out of range
_NO_CHANNELS = -200478  # TASK_HAS_NO_CHANNELS? (specify a channel)
_INVALID_TASK = -200088  # INVALID_TASK
_WRONG_DIRECTION = -200451
_CHAN_ALREADY_IN_TASK = -200489

_PHYS = re.compile(r"^(\w+)/(ai|ao)([0-9]+)$")
_INTERNAL_AO = re.compile(r"^(\w+)/_ao([0-9]+)_vs_aognd$")


def _internal_source(physical):
    """The AO physical channel an internal ``_aoN_vs_aognd`` channel measures, or None."""
    m = _INTERNAL_AO.match(physical)
    if not m or m.group(1) not in DEVICES or m.group(1) in NO_INTERNAL_CHANNELS \
            or int(m.group(2)) >= DAQ_6221.ao_channel_count:
        return None
    return f"{m.group(1)}/ao{m.group(2)}"


def _check_physical(task, physical, kind):
    if kind == "ai" and _internal_source(physical) is not None:
        return
    m = _PHYS.match(physical)
    count = DAQ_6221.ai_channel_count if kind == "ai" else DAQ_6221.ao_channel_count
    if not m or m.group(1) not in DEVICES or m.group(2) != kind or int(m.group(3)) >= count:
        raise DaqError(f"Physical channel specified does not exist on this device: {physical}",
                       _INVALID_CHANNEL, task.name)


class _Collection:
    def __init__(self, task, kind):
        self._task = task
        self._kind = kind

    def _add(self, physical, name, min_val, max_val):
        task = self._task
        task._check()
        _check_physical(task, physical, self._kind)
        if not DAQ_6221.ao_min_v <= min_val < max_val <= DAQ_6221.ao_max_v:
            raise DaqError(f"Requested range [{min_val}, {max_val}] V is not supported by the device.",
                           _OUT_OF_RANGE, task.name)
        if physical in task._chans:
            raise DaqError(f"Channel {physical} is already in the task.", _CHAN_ALREADY_IN_TASK, task.name)
        task._chans[physical] = (self._kind, float(min_val), float(max_val))


class AIChannelCollection(_Collection):
    def add_ai_voltage_chan(self, physical_channel, name_to_assign_to_channel="",
                            terminal_config=TerminalConfiguration.DEFAULT, min_val=-5.0,
                            max_val=5.0, units=VoltageUnits.VOLTS, custom_scale_name=""):
        if not isinstance(terminal_config, TerminalConfiguration):
            raise TypeError("terminal_config must be nidaqmx.constants.TerminalConfiguration")
        self._add(physical_channel, name_to_assign_to_channel, min_val, max_val)


class AOChannelCollection(_Collection):
    def add_ao_voltage_chan(self, physical_channel, name_to_assign_to_channel="", min_val=-10.0,
                            max_val=10.0, units=VoltageUnits.VOLTS, custom_scale_name=""):
        self._add(physical_channel, name_to_assign_to_channel, min_val, max_val)


class Task:
    def __init__(self, new_task_name=""):
        self._name = new_task_name or f"_unnamedTask<{id(self):x}>"
        self._open = True
        self._chans: dict[str, tuple] = {}
        self._ai = AIChannelCollection(self, "ai")
        self._ao = AOChannelCollection(self, "ao")
        self.calls: list[str] = []

    def _check(self):
        if not self._open:
            raise DaqError("Task specified is invalid or does not exist.", _INVALID_TASK, self._name)

    @property
    def name(self):
        return self._name

    @property
    def ai_channels(self):
        return self._ai

    @property
    def ao_channels(self):
        return self._ao

    @property
    def channel_names(self):
        self._check()
        return list(self._chans)

    def _only(self, kind, what):
        self._check()
        if not self._chans:
            raise DaqError("Task contains no channels.", _NO_CHANNELS, self._name)
        if any(k != kind for k, _, _ in self._chans.values()):
            raise DaqError(f"{what} needs {kind} channels only.", _WRONG_DIRECTION, self._name)

    def read(self, number_of_samples_per_channel=-1, timeout=10.0):
        self._only("ai", "Reading")
        self.calls.append("read")
        values = []
        for phys, (_, lo, hi) in self._chans.items():
            source = _internal_source(phys)
            volts = OUTPUT_V.get(source, 0.0) if source is not None else INPUT_V.get(phys, 0.0)
            values.append(min(max(volts, lo), hi))  # the ADC clips at the range
        return values[0] if len(values) == 1 else values

    def write(self, data, auto_start=True, timeout=10.0):
        self._only("ao", "Writing")
        self.calls.append("write")
        values = [data] if not isinstance(data, (list, tuple)) else list(data)
        if len(values) != len(self._chans):
            raise DaqError("Write data does not match the number of channels.", _OUT_OF_RANGE, self._name)
        for (phys, (_, lo, hi)), v in zip(self._chans.items(), values):
            if not lo <= float(v) <= hi:
                raise DaqError(f"Value {v} V is outside the channel's range [{lo}, {hi}] V.",
                               _OUT_OF_RANGE, self._name)
        for phys, v in zip(self._chans, values):
            OUTPUT_V[phys] = float(v)
        return 1

    def close(self):
        if not self._open:
            # nidaqmx warns (does not raise) on a second close
            return
        self._open = False
        self.calls.append("close")
