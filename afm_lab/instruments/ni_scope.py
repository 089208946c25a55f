"""NI PXI-5122 digitizer over ``niscope``.

``NiScope`` implements :class:`afm_lab.instruments.base.Digitizer`. The driver is imported
lazily (``driver_module`` injects a fake in tests); without the NI-SCOPE runtime, opening
raises ``DriverMissing``.

Call sequence: ``Session(resource_name, ...)`` -> ``channels[c].configure_vertical(range,
VerticalCoupling.DC, offset, 1.0, True)`` -> ``configure_horizontal_timing(rate, n, 0.0, 1,
True)`` -> ``configure_trigger_immediate()`` or ``configure_trigger_software()`` ->
``initiate()`` -> [``send_software_trigger_edge(WhichTrigger.REFERENCE)``] -> poll
``acquisition_status()`` -> ``channels[c].fetch(num_samples, PRETRIGGER, offset, 0, 1,
timeout)`` in chunks -> ``abort()`` -> ``close()``. The driver coerces rate, length and
range; the backend reads back ``horz_sample_rate`` / ``horz_record_length`` /
``vertical_range`` and reports the values actually used.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from afm_lab.clock import WallClock
from afm_lab.config.limits import SCOPE_5122
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.instruments.base import AcquisitionStatus, Record, TriggerMode
from afm_lab.instruments.digitizer_rules import (check_fetch_window, check_horizontal, check_trigger_mode,
                                                 check_vertical)
from afm_lab.instruments.backend_options import check_resource
from afm_lab.instruments.ni_common import NISCOPE, NiSessionBackend, load_driver, session_options
from afm_lab.instruments.ni_common import runtime_present as _runtime_present

#: Input channels of the PXI-5122.
SCOPE_CHANNELS = ("0", "1")


def runtime_present() -> bool:
    """True when ``niscope`` imports and the NI-SCOPE runtime loads (no session opened)."""
    return _runtime_present(NISCOPE)


class NiScope(NiSessionBackend):
    """A PXI-5122 acquiring one record at a time on one channel.

    ``resource``: NI-SCOPE resource name (``"PXI1Slot3"``); ``options``: the driver's
    session options (``ni_common.NI_SESSION_OPTIONS``); ``clock``: host time used for
    ``Record.t0_s`` (the trigger instant as the host saw it); ``plant`` is accepted for
    the one constructor shape and not used; ``driver_module``: a fake ``niscope``.
    Raises InputError for an unknown option, ``DriverMissing`` without the runtime.
    """

    _driver = NISCOPE

    def __init__(self, resource: str, options: dict | None = None, *, clock=None, plant=None,
                 driver_module: ModuleType | None = None) -> None:
        options = session_options(options, "NiScope")
        self.resource = check_resource(resource, "NiScope")
        self._drv = driver_module if driver_module is not None else load_driver(NISCOPE)
        self._clock = clock if clock is not None else WallClock()
        self._session = None
        self._channel = SCOPE_CHANNELS[0]
        self._range_vpp = SCOPE_5122.vertical_ranges_vpp[-1]
        self._offset_v = 0.0
        self._trigger: TriggerMode = "immediate"
        self._initiated = False
        self._triggered = False
        self._t0_s = 0.0
        self._last_info: dict = {}
        with self._call("open"):
            self._session = self._drv.Session(resource_name=resource, id_query=False,
                                              reset_device=False, options=dict(options or {}))
        try:
            with self._call("read the card's settings"):
                self._max_rate_hz = float(self._session.max_real_time_sampling_rate)
                self._sample_rate_hz = float(self._session.horz_sample_rate)
                self._record_samples = int(self._session.horz_record_length)
        except BaseException:
            try:
                self.close()
            except Exception:  # noqa: BLE001 - the open failure is the one to report
                pass
            raise

    # ------------------------------------------------------------------ plumbing
    def _require_idle(self, what: str) -> None:
        if self._initiated:
            # LimitExceeded (an InstrumentError) like the simulated digitizer
            raise LimitExceeded(what, "during an acquisition", "not allowed during an "
                                "acquisition; call abort() first")

    # ------------------------------------------------------------------ limits
    def max_sample_rate_hz(self) -> float:
        """Real-time sample rate limit, Hz (the card's ``max_real_time_sampling_rate``)."""
        self._open()
        return min(self._max_rate_hz, SCOPE_5122.max_sample_rate_hz)

    def max_record_samples(self) -> int:
        self._open()
        return SCOPE_5122.max_record_samples

    def vertical_ranges_vpp(self) -> tuple[float, ...]:
        self._open()
        return SCOPE_5122.vertical_ranges_vpp

    # ------------------------------------------------------------------ configuration
    def configure_vertical(self, range_vpp: float, offset_v: float = 0.0, channel: str = "0") -> None:
        """Range (volts peak-to-peak, one of ``vertical_ranges_vpp``), offset (V), DC
        coupling, on ``channel`` ("0" or "1"); that channel is the one fetched."""
        s = self._open()
        range_vpp, offset_v, channel = check_vertical(range_vpp, offset_v, channel, self.vertical_ranges_vpp(),
                                                      SCOPE_CHANNELS)
        self._require_idle("changing the vertical range")
        with self._call("configure vertical"):
            ch = s.channels[channel]
            ch.configure_vertical(range=float(range_vpp), coupling=self._drv.VerticalCoupling.DC,
                                  offset=float(offset_v), probe_attenuation=1.0, enabled=True)
            self._range_vpp = float(ch.vertical_range)
        self._offset_v = float(offset_v)
        self._channel = channel

    def configure_horizontal(self, sample_rate_hz: float, record_samples: int) -> None:
        """Sample rate (Hz, <= max) and record length (samples, <= memory)."""
        s = self._open()
        check_horizontal(sample_rate_hz, record_samples, self.max_sample_rate_hz(), self.max_record_samples())
        self._require_idle("changing the timing")
        with self._call("configure horizontal timing"):
            s.configure_horizontal_timing(min_sample_rate=float(sample_rate_hz),
                                          min_num_pts=int(record_samples), ref_position=0.0,
                                          num_records=1, enforce_realtime=True)
            self._sample_rate_hz = float(s.horz_sample_rate)
            self._record_samples = int(s.horz_record_length)

    def configure_trigger(self, mode: TriggerMode = "immediate") -> None:
        """``"immediate"``: the record starts at initiate; ``"software"``: at
        ``send_software_trigger`` (a software reference trigger with no pretrigger samples)."""
        s = self._open()
        check_trigger_mode(mode)
        self._require_idle("changing the trigger")
        with self._call("configure trigger"):
            if mode == "immediate":
                s.configure_trigger_immediate()
            else:
                s.configure_trigger_software()
        self._trigger = mode

    # ------------------------------------------------------------------ acquisition
    def initiate(self) -> None:
        s = self._open()
        self._require_idle("initiating again")
        with self._call("initiate"):
            s.initiate()
        self._initiated = True
        self._triggered = self._trigger == "immediate"
        self._t0_s = self._clock.now()

    def send_software_trigger(self) -> None:
        s = self._open()
        if not self._initiated:
            raise LimitExceeded("send_software_trigger", "not armed", "initiate() first (before initiate)")
        if self._trigger != "software":
            raise LimitExceeded("send_software_trigger", "immediate trigger",
                                "configure_trigger('software') first")
        with self._call("send software trigger"):
            s.send_software_trigger_edge(self._drv.WhichTrigger.REFERENCE)
        self._triggered = True
        self._t0_s = self._clock.now()

    def acquisition_status(self) -> AcquisitionStatus:
        """"idle" before initiate, then what the card says ("in_progress"/"complete";
        the driver's STATUS_UNKNOWN counts as in progress)."""
        s = self._open()
        if not self._initiated:
            return "idle"
        with self._call("acquisition status"):
            status = s.acquisition_status()
        return "complete" if status == self._drv.AcquisitionStatus.COMPLETE else "in_progress"

    def fetch(self, offset_samples: int, num_samples: int, timeout_s: float = 5.0) -> np.ndarray:
        """Volts of samples [offset, offset + num) of the current record (float64).

        Raises InstrumentError before initiate, LimitExceeded outside the record,
        InstrumentTimeout when the data is not there within ``timeout_s``."""
        s = self._open()
        if not self._initiated:
            raise LimitExceeded("fetch", "no record", "initiate() an acquisition first (fetch before initiate)")
        check_fetch_window(offset_samples, num_samples, self._record_samples)
        if not timeout_s >= 0:
            raise InputError("timeout_s", timeout_s, ">= 0")
        with self._call("fetch"):
            infos = s.channels[self._channel].fetch(
                num_samples=int(num_samples), relative_to=self._drv.FetchRelativeTo.PRETRIGGER,
                offset=int(offset_samples), record_number=0, num_records=1, timeout=float(timeout_s))
        info = infos[0]
        self._last_info = {"absolute_initial_x": info.absolute_initial_x,
                           "relative_initial_x": info.relative_initial_x,
                           "x_increment": info.x_increment}
        return np.asarray(info.samples, dtype=np.float64)

    def record_info(self) -> Record:
        """Time base of the current record (``volts`` empty): the card's sample rate,
        ``t0_s`` = host clock at the trigger (initiate for immediate), range, channel."""
        self._open()
        return Record(volts=np.empty(0), sample_rate_hz=self._sample_rate_hz, t0_s=self._t0_s,
                      vertical_range_vpp=self._range_vpp, channel=self._channel,
                      meta={"record_samples": self._record_samples, "trigger": self._trigger,
                            "offset_v": self._offset_v, "backend": "ni", **self._last_info})

    def abort(self) -> None:
        s = self._open()
        with self._call("abort"):
            s.abort()
        self._initiated = False
        self._triggered = False

    def close(self) -> None:
        """Abort and close; closing twice is harmless."""
        if self._session is None:
            return
        try:
            if self._initiated:
                with self._call("abort"):
                    self._session.abort()
            with self._call("close"):
                self._session.close()
        finally:
            self._session = None
            self._initiated = False
