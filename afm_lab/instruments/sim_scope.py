"""Simulated digitizer (NI PXI-5122 rules) recording the virtual AFM.

Channel ``"0"`` is the photodiode (deflection / ``photodiode_nm_per_v``), channel ``"1"``
the generator output (drive monitor). Rules enforced before any state change
(``LimitExceeded``): sample rate in (0, 100 MS/s], record length in
[1, ``SCOPE_5122.max_record_samples``], a vertical range from the card's list, fetch
ranges inside the record. Samples are clipped at the vertical range and, when the plant's
``quantize`` flag is on, rounded to 14-bit codes.

Acquisition is asynchronous like the hardware: ``initiate`` (and, in ``software`` trigger
mode, ``send_software_trigger``) fixes the record's start time t0 on the clock;
``acquisition_status`` is ``in_progress`` until the clock passes the end of the window;
``fetch`` waits on the clock (``sleep_until``; instant on a virtual clock) for the samples
it asks for and raises ``InstrumentTimeout`` if they would not be ready in ``timeout_s``;
on a wall clock it integrates the record while waiting, taking turns with the plant's
pacer thread (the DAQ never pays for a record: see ``afm_lab.sim.plant.virtual_afm``).
Digitizing runs in pieces (``sim.plant.quantize.digitize_v``), so a 4 M-sample fetch
never holds the GIL for long.
"""

from __future__ import annotations

import numpy as np

from afm_lab.config.limits import SCOPE_5122, ScopeLimits
from afm_lab.errors import InstrumentError, InstrumentTimeout, LimitExceeded, NotConnected
from afm_lab.instruments.backend_options import check_options, check_resource, require_plant
from afm_lab.instruments.base import Closing, Record
from afm_lab.instruments.digitizer_rules import (check_fetch_window, check_horizontal, check_trigger_mode,
                                                 check_vertical)
from afm_lab.sim.plant.quantize import digitize_v
from afm_lab.sim.plant.capture import DRIVE_MONITOR_CHANNEL, PHOTODIODE_CHANNEL

CHANNELS = (PHOTODIODE_CHANNEL, DRIVE_MONITOR_CHANNEL)
#: On a wall clock, how long a fetch that has caught up with the acquisition sleeps, s.
_WALL_POLL_S = 1e-3


class SimScope(Closing):
    """``Digitizer`` backed by a ``VirtualAFM`` plant."""

    def __init__(self, resource: str = "sim-scope", options: dict | None = None, *, clock=None, plant=None,
                 limits: ScopeLimits = SCOPE_5122) -> None:
        """``plant``: the ``VirtualAFM`` (required; its clock is the one used). No options
        (InputError for any key, or for a missing plant)."""
        check_options(options, {}, "SimScope")
        self.resource = check_resource(resource, "SimScope")
        self.plant = require_plant(plant, "SimScope")
        self._limits = limits
        self._range_vpp = 4.0 if 4.0 in limits.vertical_ranges_vpp else limits.vertical_ranges_vpp[-1]
        self._offset_v = 0.0
        self._channel = PHOTODIODE_CHANNEL
        self._fs = limits.default_sample_rate_hz
        self._n = 1_000_000 if limits.max_record_samples >= 1_000_000 else limits.max_record_samples
        self._trigger = "immediate"
        self._armed = False
        self._capture = None
        self._open = True
        self.plant.attach()  # keeps the plant's pacer running while open (wall clock)

    # ------------------------------------------------------------------ limits
    def max_sample_rate_hz(self) -> float:
        self._check_open()
        return self._limits.max_sample_rate_hz

    def max_record_samples(self) -> int:
        self._check_open()
        return self._limits.max_record_samples

    def vertical_ranges_vpp(self) -> tuple[float, ...]:
        self._check_open()
        return self._limits.vertical_ranges_vpp

    def _check_open(self) -> None:
        if not self._open:
            raise NotConnected(f"digitizer {self.resource!r} is closed")

    # ------------------------------------------------------------------ configuration
    def configure_vertical(self, range_vpp: float, offset_v: float = 0.0, channel: str = "0") -> None:
        """Vertical range (V peak-to-peak, one of the card's ranges), offset and the channel
        to acquire (``"0"`` photodiode, ``"1"`` drive monitor)."""
        self._check_open()
        self._range_vpp, self._offset_v, self._channel = check_vertical(
            range_vpp, offset_v, channel, self._limits.vertical_ranges_vpp, CHANNELS)

    def configure_horizontal(self, sample_rate_hz: float, record_samples: int) -> None:
        self._check_open()
        self._fs, self._n = check_horizontal(sample_rate_hz, record_samples, self._limits.max_sample_rate_hz,
                                             self._limits.max_record_samples)

    def configure_trigger(self, mode: str = "immediate") -> None:
        self._check_open()
        self._trigger = check_trigger_mode(mode)

    def sample_rate_hz(self) -> float:
        self._check_open()
        return self._fs

    def record_samples(self) -> int:
        self._check_open()
        return self._n

    # ------------------------------------------------------------------ acquisition
    def initiate(self) -> None:
        """Arm; in immediate mode the record starts now."""
        self._check_open()
        self.plant.cancel_capture()
        self._capture = None
        self._armed = True
        if self._trigger == "immediate":
            self._start()

    def send_software_trigger(self) -> None:
        self._check_open()
        if not self._armed or self._capture is not None:
            raise LimitExceeded("send_software_trigger", "not armed", "initiate in software trigger mode first")
        self._start()

    def _start(self) -> None:
        # Not under the plant lock: the record's arrays are allocated outside it, and
        # start_capture starts the window at max(now, plant time) anyway.
        now = self.plant.clock.now()
        self._capture = self.plant.start_capture(now, self._fs, self._n, self._channel)

    def acquisition_status(self) -> str:
        self._check_open()
        cap = self._capture  # one read: an abort from another thread may clear it meanwhile
        if cap is None:
            return "in_progress" if self._armed else "idle"
        self.plant.sync()
        if self._capture is not cap:
            return "idle"  # aborted while this query ran
        return "complete" if cap.complete else "in_progress"

    def fetch(self, offset_samples: int, num_samples: int, timeout_s: float = 5.0) -> np.ndarray:
        """Volts of samples [offset, offset + num) of the current record."""
        self._check_open()
        cap = self._capture
        if cap is None:
            raise LimitExceeded("fetch", "no record", "initiate (and trigger) an acquisition first")
        check_fetch_window(offset_samples, num_samples, cap.n_samples)
        need = offset_samples + num_samples
        clock = self.plant.clock
        t_ready = cap.sample_time_s(need - 1) + 1e-12
        if t_ready > clock.now():
            if t_ready - clock.now() > timeout_s:
                raise InstrumentTimeout(
                    f"fetch of {num_samples} samples at {offset_samples} needs "
                    f"{t_ready - clock.now():.3g} s > timeout {timeout_s:g} s")
            self._wait_for(t_ready)
        self.plant.sync()
        if self._capture is not cap:
            raise InstrumentError(f"{self.resource}: the record was aborted while it was being fetched")
        if cap.filled < need:
            raise InstrumentTimeout(f"fetch: only {cap.filled} of {need} samples are ready")
        return self._digitize(cap.volts[offset_samples:need])

    def _wait_for(self, t_ready: float) -> None:
        """Wait on the clock until ``t_ready``. On a wall clock the record is integrated
        while it is being acquired (this thread pays for it, handing the plant over to
        the DAQ between chunks), so the fetch returns about when the compute is done
        rather than compute time after the window's end."""
        clock = self.plant.clock
        if clock.is_virtual:
            clock.sleep_until(t_ready)
            return
        while clock.now() < t_ready:
            self.plant.sync()
            if self.plant.time_s >= clock.now():  # caught up: wait for more samples
                clock.sleep(min(_WALL_POLL_S, max(t_ready - clock.now(), 0.0)))

    def _digitize(self, volts: np.ndarray) -> np.ndarray:
        return digitize_v(volts, self._offset_v, self._range_vpp, self._limits.resolution_bits,
                          self.plant.config.quantize)

    def record_info(self) -> Record:
        self._check_open()
        cap = self._capture
        t0 = cap.t0_s if cap is not None else 0.0
        return Record(np.zeros(0), self._fs, t0_s=t0, vertical_range_vpp=self._range_vpp,
                      channel=self._channel, meta={"offset_v": self._offset_v, "resource": self.resource})

    def abort(self) -> None:
        self._check_open()
        self.plant.cancel_capture()
        self._capture = None
        self._armed = False

    def close(self) -> None:
        if not self._open:
            return
        try:
            self.abort()
        finally:
            self._open = False
            self.plant.detach()
