"""NI PXI-6221 on-demand analog I/O over ``nidaqmx``.

``NiDaq`` implements :class:`afm_lab.instruments.base.AnalogIO`. Logical channel names
("ai0", "ao0") map to DAQmx physical channels ``"<device>/ai0"``. Each channel gets its own
task, created when the backend opens and kept for its lifetime: no timing is configured,
so ``task.read()`` / ``task.write(v, auto_start=True)`` are on-demand single-point
operations (DAQmx starts and stops the task implicitly), which is what a 30 ms Z loop needs.
The driver is imported lazily (``driver_module`` injects a fake); without the NI-DAQmx
runtime, opening raises ``DriverMissing``.

Read-back of the outputs (``output_v``), option ``z_readback``:

* ``"internal"`` (default): each output is measured through the card's internal channel
  ``<device>/_aoN_vs_aognd`` (M series such as the 6221: the AO pin against AO GND, on
  the AI multiplexer), one AI task per output created at open. This is the output the
  card drives now, also when another session set it (DAQmx keeps an AO's value after its
  task closes). A device that refuses the internal channel falls back to ``"written"``
  with a warning in the ``afm_lab.instruments`` log.
* ``"written"``: the value written since this session opened; ``ReadbackUnavailable``
  before the first write (the output's value is unknown then, never assumed 0 V).
"""

from __future__ import annotations

import logging
import threading
from types import ModuleType

import numpy as np

from afm_lab.config.limits import DAQ_6221
from afm_lab.errors import InputError, InstrumentError, LimitExceeded, NotConnected, ReadbackUnavailable
from afm_lab.instruments.backend_options import check_options, check_resource
from afm_lab.instruments.base import Closing, ERROR_SIGNAL_CHANNEL, Z_COMMAND_CHANNEL
from afm_lab.instruments.ni_common import NIDAQMX, driver_errors, load_driver
from afm_lab.instruments.ni_common import runtime_present as _runtime_present


def runtime_present() -> bool:
    """True when ``nidaqmx`` imports and the NI-DAQmx runtime answers (no task created)."""
    return _runtime_present(NIDAQMX)


#: ``z_readback`` option values (see the module docstring).
Z_READBACK_MODES = ("internal", "written")


def internal_channel(device: str, output: str) -> str:
    """The DAQmx internal channel measuring analog output ``output`` ("ao0") against AO
    GND on an M-series ``device``: ``"<device>/_ao0_vs_aognd"``."""
    return f"{device}/_{output}_vs_aognd"


def _check_channel(kind: str, channel: str) -> None:
    count = DAQ_6221.ai_channel_count if kind == "ai" else DAQ_6221.ao_channel_count
    valid = [f"{kind}{i}" for i in range(count)]
    if channel not in valid:
        raise LimitExceeded("channel", channel, f"one of {kind}0..{kind}{count - 1}")


class NiDaq(Closing):
    """A PXI-6221: named analog inputs and outputs, single-point read and write.

    ``resource``: DAQmx device name (``"Dev1"``, ``"PXI1Slot4"``). ``options``:
    ``ai_range_v`` (input range +/- volts, one of the card's ranges; default the widest)
    and ``z_readback`` (``"internal"`` or ``"written"``, see the module docstring).
    Keyword-only hooks: ``inputs`` / ``outputs`` (logical channels to open; default the
    thesis wiring, ai0 and ao0), ``driver_module`` (a fake ``nidaqmx``). ``clock`` and
    ``plant`` are accepted for the one constructor shape and not used. Raises
    InputError / LimitExceeded for bad options before the driver is touched.
    """

    def __init__(self, resource: str = "Dev1", options: dict | None = None, *, clock=None, plant=None,
                 driver_module: ModuleType | None = None,
                 inputs: tuple[str, ...] = (ERROR_SIGNAL_CHANNEL,),
                 outputs: tuple[str, ...] = (Z_COMMAND_CHANNEL,)) -> None:
        opts = check_options(options, {"ai_range_v": DAQ_6221.ai_ranges_v[-1], "z_readback": "internal"}, "NiDaq")
        self.resource = check_resource(resource, "NiDaq")
        ai_range_v = opts["ai_range_v"]
        if ai_range_v not in DAQ_6221.ai_ranges_v:
            raise LimitExceeded("ai_range_v", ai_range_v, f"one of {DAQ_6221.ai_ranges_v} V")
        if opts["z_readback"] not in Z_READBACK_MODES:
            raise InputError("NiDaq options.z_readback", opts["z_readback"], f"one of {Z_READBACK_MODES}")
        for ch in inputs:
            _check_channel("ai", ch)
        for ch in outputs:
            _check_channel("ao", ch)
        self._drv = driver_module if driver_module is not None else load_driver(NIDAQMX)
        self._ai_range_v = float(ai_range_v)
        self._ai_tasks: dict[str, object] = {}
        self._ao_tasks: dict[str, object] = {}
        self._readback_tasks: dict[str, object] = {}  # output -> AI task on its internal channel
        self._written_v: dict[str, float] = {}  # output -> value written by this session
        self.z_readback = opts["z_readback"]
        self._lock = threading.RLock()  # a write and its bookkeeping as one step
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
            if self.z_readback == "internal":
                self._open_readback(outputs)
        except Exception:
            self.close()
            raise

    def _open_readback(self, outputs: tuple[str, ...]) -> None:
        """One AI task per output on its internal channel; a device that refuses one
        leaves every output on ``"written"`` (with a warning)."""
        for ch in outputs:
            physical = internal_channel(self.resource, ch)
            task = None
            try:
                with self._call(f"create read-back task {physical}"):
                    task = self._drv.Task()
                    task.ai_channels.add_ai_voltage_chan(
                        physical, terminal_config=self._drv.constants.TerminalConfiguration.DEFAULT,
                        min_val=DAQ_6221.ao_min_v, max_val=DAQ_6221.ao_max_v,
                        units=self._drv.constants.VoltageUnits.VOLTS)
            except InstrumentError as exc:
                if task is not None:
                    try:
                        task.close()
                    except Exception:  # noqa: BLE001 - the refusal is what to report
                        pass
                for other in self._readback_tasks.values():
                    other.close()
                self._readback_tasks.clear()
                self.z_readback = "written"
                logging.getLogger("afm_lab.instruments").warning(
                    "NI-DAQmx device %r has no internal read-back channel %s (%s): output_v reports the "
                    "value written since this session opened", self.resource, physical, exc)
                return
            self._readback_tasks[ch] = task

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
        with self._lock, self._call(f"write {self._physical(channel)}"):
            task.write(float(value_v), auto_start=True)
            self._written_v[channel] = float(value_v)

    def output_v(self, channel: str = Z_COMMAND_CHANNEL) -> float:
        """The present value of analog output ``channel``, volts: measured on the card's
        internal channel (``z_readback = "internal"``), or the value written since this
        session opened (``"written"``; ``ReadbackUnavailable`` before the first write)."""
        self._require_open()
        self._output_task(channel)
        task = self._readback_tasks.get(channel)
        if task is None:
            with self._lock:
                if channel not in self._written_v:
                    raise ReadbackUnavailable(
                        f"NI-DAQmx {self._physical(channel)}: no value written since the session opened "
                        "and no internal read-back channel (z_readback = \"written\")")
                return self._written_v[channel]
        with self._call(f"read back {internal_channel(self.resource, channel)}"):
            value = task.read()
        if isinstance(value, (list, tuple)):
            value = value[0]
        return float(value)

    def close(self) -> None:
        """Close every task; closing twice is harmless. The outputs keep their last value
        (DAQmx does not reset an AO when its task closes)."""
        if self._closed:
            return
        self._closed = True
        first_error = None
        for task in [*self._ai_tasks.values(), *self._ao_tasks.values(), *self._readback_tasks.values()]:
            try:
                with self._call("close task"):
                    task.close()
            except Exception as exc:  # noqa: BLE001 - close the rest, report the first
                first_error = first_error or exc
        if first_error is not None:
            raise first_error
