"""NI PXI-6221 on-demand analog I/O over ``nidaqmx``.

``NiDaq`` implements :class:`afm_lab.instruments.base.AnalogIO`. Logical channel names
("ai0", "ao0") map to DAQmx physical channels ``"<device>/ai0"``. Each channel gets its own
task, created when the backend opens and kept for its lifetime: no timing is configured,
so ``task.read()`` / ``task.write(v, auto_start=True)`` are on-demand single-point
operations (DAQmx starts and stops the task implicitly), which is what a 30 ms Z loop needs.
The driver is imported lazily (``driver_module`` injects a fake); without the NI-DAQmx
runtime, opening raises ``DriverMissing``.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from afm_lab.config.limits import DAQ_6221
from afm_lab.errors import LimitExceeded, NotConnected
from afm_lab.instruments.base import Closing, ERROR_SIGNAL_CHANNEL, Z_COMMAND_CHANNEL
from afm_lab.instruments.ni_common import NIDAQMX, driver_errors, load_driver
from afm_lab.instruments.ni_common import runtime_present as _runtime_present


def runtime_present() -> bool:
    """True when ``nidaqmx`` imports and the NI-DAQmx runtime answers (no task created)."""
    return _runtime_present(NIDAQMX)


def _check_channel(kind: str, channel: str) -> None:
    count = DAQ_6221.ai_channel_count if kind == "ai" else DAQ_6221.ao_channel_count
    valid = [f"{kind}{i}" for i in range(count)]
    if channel not in valid:
        raise LimitExceeded("channel", channel, f"one of {kind}0..{kind}{count - 1}")


class NiDaq(Closing):
    """A PXI-6221: named analog inputs and outputs, single-point read and write.

    ``resource``: DAQmx device name (``"Dev1"``, ``"PXI1Slot4"``); ``inputs`` /
    ``outputs``: logical channels to open (default the thesis wiring, ai0 and ao0);
    ``ai_range_v``: input range +/- volts, one of the card's ranges.
    """

    def __init__(self, resource: str = "Dev1", options: dict | None = None, *,
                 driver_module: ModuleType | None = None,
                 inputs: tuple[str, ...] = (ERROR_SIGNAL_CHANNEL,),
                 outputs: tuple[str, ...] = (Z_COMMAND_CHANNEL,),
                 ai_range_v: float = DAQ_6221.ai_ranges_v[-1]) -> None:
        self.resource = resource
        self._options = dict(options or {})  # DAQmx has no session options; kept for the rig config
        if ai_range_v not in DAQ_6221.ai_ranges_v:
            raise LimitExceeded("ai_range_v", ai_range_v, f"one of {DAQ_6221.ai_ranges_v} V")
        for ch in inputs:
            _check_channel("ai", ch)
        for ch in outputs:
            _check_channel("ao", ch)
        self._drv = driver_module if driver_module is not None else load_driver(NIDAQMX)
        self._ai_range_v = float(ai_range_v)
        self._ai_tasks: dict[str, object] = {}
        self._ao_tasks: dict[str, object] = {}
        self._closed = False
        try:
            for ch in inputs:
                with self._call(f"create AI task {self._physical(ch)}"):
                    task = self._drv.Task()
                    self._ai_tasks[ch] = task
                    task.ai_channels.add_ai_voltage_chan(
                        self._physical(ch),
                        terminal_config=self._drv.constants.TerminalConfiguration.DEFAULT,
                        min_val=-self._ai_range_v, max_val=self._ai_range_v,
                        units=self._drv.constants.VoltageUnits.VOLTS)
            for ch in outputs:
                with self._call(f"create AO task {self._physical(ch)}"):
                    task = self._drv.Task()
                    self._ao_tasks[ch] = task
                    task.ao_channels.add_ao_voltage_chan(
                        self._physical(ch), min_val=DAQ_6221.ao_min_v, max_val=DAQ_6221.ao_max_v,
                        units=self._drv.constants.VoltageUnits.VOLTS)
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ plumbing
    def _call(self, operation: str):
        return driver_errors(NIDAQMX, self._drv, operation)

    def _physical(self, channel: str) -> str:
        return f"{self.resource}/{channel}"

    def _require_open(self) -> None:
        if self._closed:
            raise NotConnected(f"NI-DAQmx device {self.resource!r} is closed")

    # ------------------------------------------------------------------ channels
    def input_channels(self) -> list[str]:
        self._require_open()
        return list(self._ai_tasks)

    def output_channels(self) -> list[str]:
        self._require_open()
        return list(self._ao_tasks)

    def input_range_v(self, channel: str) -> tuple[float, float]:
        self._require_open()
        self._input_task(channel)
        return (-self._ai_range_v, self._ai_range_v)

    def output_range_v(self, channel: str) -> tuple[float, float]:
        self._require_open()
        self._output_task(channel)
        return (DAQ_6221.ao_min_v, DAQ_6221.ao_max_v)

    def _input_task(self, channel: str):
        if channel not in self._ai_tasks:
            raise LimitExceeded("channel", channel, f"an opened input: {list(self._ai_tasks)}")
        return self._ai_tasks[channel]

    def _output_task(self, channel: str):
        if channel not in self._ao_tasks:
            raise LimitExceeded("channel", channel, f"an opened output: {list(self._ao_tasks)}")
        return self._ao_tasks[channel]

    # ------------------------------------------------------------------ I/O
    def read(self, channel: str) -> float:
        """One on-demand sample of analog input ``channel``, volts."""
        self._require_open()
        task = self._input_task(channel)
        with self._call(f"read {self._physical(channel)}"):
            value = task.read()
        if isinstance(value, (list, tuple)):  # nidaqmx returns a list for several channels
            value = value[0]
        return float(value)

    def write(self, channel: str, value_v: float) -> None:
        """Set analog output ``channel`` to ``value_v`` volts (on demand).

        Raises LimitExceeded outside the card's output range, before the driver is called."""
        self._require_open()
        task = self._output_task(channel)
        lo, hi = DAQ_6221.ao_min_v, DAQ_6221.ao_max_v
        if not np.isfinite(value_v) or not lo <= value_v <= hi:
            raise LimitExceeded("value_v", value_v, f"{lo:g} <= V <= {hi:g} on {channel}")
        with self._call(f"write {self._physical(channel)}"):
            task.write(float(value_v), auto_start=True)

    def close(self) -> None:
        """Close every task; closing twice is harmless. The outputs keep their last value
        (DAQmx does not reset an AO when its task closes)."""
        if self._closed:
            return
        self._closed = True
        first_error = None
        for task in [*self._ai_tasks.values(), *self._ao_tasks.values()]:
            try:
                with self._call("close task"):
                    task.close()
            except Exception as exc:  # noqa: BLE001 - close the rest, report the first
                first_error = first_error or exc
        if first_error is not None:
            raise first_error
