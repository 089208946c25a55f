"""A stand-in for the ``niscope`` package (nimi-python 1.5) with the PUBLIC names the NI
backend uses, enforcing NI-SCOPE's rules for a PXI-5122.

Names copy ``niscope``: ``Session(resource_name, id_query=False, reset_device=False,
options={})``, ``channels[...]``, ``configure_vertical(range, coupling, offset,
probe_attenuation, enabled)``, ``configure_horizontal_timing(min_sample_rate,
min_num_pts, ref_position, num_records, enforce_realtime)``,
``configure_trigger_immediate()``, ``configure_trigger_software()``, ``initiate()``,
``acquisition_status()``, ``send_software_trigger_edge(which_trigger)``,
``fetch(num_samples, relative_to, offset, record_number, num_records, timeout)`` returning
``WaveformInfo`` objects (``samples``, ``x_increment``, ``relative_initial_x``,
``absolute_initial_x``, ``channel``, ``record``), ``abort()``, ``close()``; properties
``horz_sample_rate``, ``horz_record_length``, ``max_real_time_sampling_rate``,
``vertical_range``; enums ``VerticalCoupling``, ``AcquisitionStatus``,
``FetchRelativeTo``, ``WhichTrigger``.

Rules enforced: the vertical range is coerced UP to the card's next range (error above
the largest); the sample rate is coerced to 100 MS/s / n (error above the maximum); record
length within memory; fetch only after initiate; fetching past the record end fails; a
software-triggered acquisition is not complete (fetch times out) until the trigger; the
acquisition reports IN_PROGRESS for ``POLLS_UNTIL_COMPLETE`` polls; no configuration while
acquiring; any call after close fails.

The signal is ``SIGNAL(t_s) -> volts`` (module attribute, tests replace it), clipped at
the vertical range and quantized to 14 bits like the card.
"""

from __future__ import annotations

import math
from enum import Enum

import numpy as np

from afm_lab.config.limits import SCOPE_5122
from fakes.nimi_errors import nimi_errors


class VerticalCoupling(Enum):
    AC = 0
    DC = 1
    GND = 2


class AcquisitionStatus(Enum):
    COMPLETE = 1
    IN_PROGRESS = 0
    STATUS_UNKNOWN = -1


class FetchRelativeTo(Enum):
    READ_POINTER = 388
    PRETRIGGER = 477
    NOW = 481
    START = 482
    TRIGGER = 483


class WhichTrigger(Enum):
    START = 0
    ARM_REFERENCE = 1
    REFERENCE = 2
    ADVANCE = 3


errors = nimi_errors("NI-SCOPE")
Error, DriverError, DriverNotInstalledError = errors.Error, errors.DriverError, errors.DriverNotInstalledError


class WaveformInfo:
    def __init__(self, absolute_initial_x=0.0, relative_initial_x=0.0, x_increment=0.0,
                 offset=0.0, gain=0.0):
        self.absolute_initial_x = absolute_initial_x
        self.relative_initial_x = relative_initial_x
        self.x_increment = x_increment
        self.offset = offset
        self.gain = gain
        self.channel = None
        self.record = None
        self.samples = None


_INVALID_VALUE = -1074135024
_TIMEOUT = -1074126845  # IVI_ERROR_MAX_TIME_EXCEEDED
_NOT_INITIATED = -1074118574
_BUSY = -1074118651
_BAD_SESSION = -1074130544

POLLS_UNTIL_COMPLETE = 2


def SIGNAL(t_s):  # noqa: N802 - a module-level setting tests replace
    """Volts at the input at times ``t_s`` (tests monkeypatch this)."""
    return np.sin(2 * np.pi * 1e6 * t_s)


CHANNELS = ("0", "1")


class _Device:
    def __init__(self) -> None:
        self.open = True
        self.range_vpp = {c: SCOPE_5122.vertical_ranges_vpp[-1] for c in CHANNELS}
        self.offset_v = {c: 0.0 for c in CHANNELS}
        self.sample_rate = SCOPE_5122.max_sample_rate_hz
        self.record_length = 1000
        self.trigger = "immediate"
        self.state = "idle"  # idle | armed (waiting for sw trigger) | acquiring
        self.polls = 0
        self.t_trigger = 0.0
        self.log: list[str] = []

    def fail(self, code, text):
        raise DriverError(code, text)

    def check_open(self):
        if not self.open:
            self.fail(_BAD_SESSION, "The session handle is not valid.")

    def check_idle(self, what):
        self.check_open()
        if self.state != "idle":
            self.fail(_BUSY, f"{what} is not allowed while an acquisition is in progress.")


class _RepeatedCapabilities:
    def __init__(self, device, prefix):
        self._device = device
        self._prefix = prefix

    def __getitem__(self, item):
        name = f"{self._prefix}{item}"
        if name not in CHANNELS:
            self._device.fail(_INVALID_VALUE, f"Invalid channel name {name!r}.")
        return _SessionBase(self._device, name)


class _SessionBase:
    def __init__(self, device, repeated_capability=""):
        self._device = device
        self._rep_cap = repeated_capability
        self.channels = _RepeatedCapabilities(device, "")

    def _chans(self):
        return [self._rep_cap] if self._rep_cap else list(CHANNELS)

    @property
    def horz_sample_rate(self):
        self._device.check_open()
        return self._device.sample_rate

    @property
    def horz_record_length(self):
        self._device.check_open()
        return self._device.record_length

    @property
    def max_real_time_sampling_rate(self):
        self._device.check_open()
        return SCOPE_5122.max_sample_rate_hz

    @property
    def vertical_range(self):
        self._device.check_open()
        return self._device.range_vpp[self._chans()[0]]

    def configure_vertical(self, range, coupling, offset=0.0, probe_attenuation=1.0, enabled=True):  # noqa: A002 - niscope's name
        dev = self._device
        dev.check_idle("Configuring the vertical subsystem")
        if not isinstance(coupling, VerticalCoupling):
            raise TypeError("Parameter coupling must be of type niscope.VerticalCoupling")
        fits = [r for r in SCOPE_5122.vertical_ranges_vpp if r >= float(range) - 1e-12]
        if float(range) <= 0 or not fits:
            dev.fail(_INVALID_VALUE, f"Invalid value {range} for vertical range.")
        for c in self._chans():
            dev.range_vpp[c] = fits[0]  # the driver coerces up
            dev.offset_v[c] = float(offset)
        dev.log.append(f"vertical {self._chans()} {fits[0]}")

    def fetch(self, num_samples=None, relative_to=FetchRelativeTo.PRETRIGGER, offset=0, record_number=0,
              num_records=None, timeout=5.0):
        dev = self._device
        dev.check_open()
        if dev.state == "idle":
            dev.fail(_NOT_INITIATED, "No acquisition in progress: call initiate before fetch.")
        if dev.state == "armed":
            dev.fail(_TIMEOUT, "Maximum time exceeded before the operation completed.")
        if not isinstance(relative_to, FetchRelativeTo):
            raise TypeError("relative_to must be niscope.FetchRelativeTo")
        if num_samples is None:
            num_samples = dev.record_length
        if offset < 0 or offset + num_samples > dev.record_length or num_samples < 1:
            dev.fail(_INVALID_VALUE, "Requested samples lie outside the record.")
        out = []
        dt = 1.0 / dev.sample_rate
        for c in self._chans():
            t = dev.t_trigger + (offset + np.arange(num_samples)) * dt
            r = dev.range_vpp[c]
            v = np.clip(SIGNAL(t), -r / 2 + dev.offset_v[c], r / 2 + dev.offset_v[c])
            lsb = r / 2 ** SCOPE_5122.resolution_bits
            info = WaveformInfo(absolute_initial_x=float(t[0]), relative_initial_x=offset * dt,
                                x_increment=dt, gain=lsb, offset=dev.offset_v[c])
            info.samples = np.round(v / lsb) * lsb
            info.channel = c
            info.record = record_number
            out.append(info)
        dev.log.append(f"fetch {offset}+{num_samples}")
        return out


class _Acquisition:
    def __init__(self, session):
        self._session = session
        session._initiate_acquisition()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._session.abort()


class Session(_SessionBase):
    def __init__(self, resource_name, id_query=False, reset_device=False, options={}):  # noqa: B006 - niscope's default
        super().__init__(_Device(), "")
        self._device.resource_name = resource_name

    def configure_horizontal_timing(self, min_sample_rate, min_num_pts, ref_position, num_records, enforce_realtime):
        dev = self._device
        dev.check_idle("Configuring the horizontal subsystem")
        rate = float(min_sample_rate)
        if not 0 < rate <= SCOPE_5122.max_sample_rate_hz:
            dev.fail(_INVALID_VALUE, f"Invalid value {rate} for min_sample_rate.")
        n = int(min_num_pts)
        if not 1 <= n <= SCOPE_5122.max_record_samples or int(num_records) != 1:
            dev.fail(_INVALID_VALUE, f"Record length {n} x {num_records} exceeds onboard memory.")
        divisor = math.floor(SCOPE_5122.max_sample_rate_hz / rate + 1e-9)
        dev.sample_rate = SCOPE_5122.max_sample_rate_hz / divisor  # at least min_sample_rate
        dev.record_length = n
        dev.log.append(f"horizontal {dev.sample_rate} {n}")

    def configure_trigger_immediate(self):
        self._device.check_idle("Configuring the trigger")
        self._device.trigger = "immediate"

    def configure_trigger_software(self, holdoff=0.0, delay=0.0):
        self._device.check_idle("Configuring the trigger")
        self._device.trigger = "software"

    def initiate(self):
        return _Acquisition(self)

    def _initiate_acquisition(self):
        dev = self._device
        dev.check_idle("Initiating")
        dev.state = "armed" if dev.trigger == "software" else "acquiring"
        dev.polls = 0
        dev.log.append("initiate")

    def send_software_trigger_edge(self, which_trigger):
        dev = self._device
        dev.check_open()
        if not isinstance(which_trigger, WhichTrigger):
            raise TypeError("Parameter which_trigger must be of type niscope.WhichTrigger")
        if dev.state == "armed" and which_trigger is WhichTrigger.REFERENCE:
            dev.state = "acquiring"
        dev.log.append(f"trigger {which_trigger.name}")

    def acquisition_status(self):
        dev = self._device
        dev.check_open()
        if dev.state != "acquiring":
            return AcquisitionStatus.IN_PROGRESS
        dev.polls += 1
        return AcquisitionStatus.COMPLETE if dev.polls > POLLS_UNTIL_COMPLETE else AcquisitionStatus.IN_PROGRESS

    def abort(self):
        self._device.check_open()
        self._device.state = "idle"
        self._device.log.append("abort")

    def close(self):
        self._device.check_open()
        self._device.open = False
        self._device.log.append("close")
