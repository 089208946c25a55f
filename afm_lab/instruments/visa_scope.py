"""``Digitizer`` over pyvisa for a Keysight InfiniiVision-style oscilloscope (SCPI on a raw
socket, e.g. ``TCPIP::127.0.0.1::5026::SOCKET``; ``afm-lab serve-sim`` serves one).

Mapping of the PXI-5122 semantics onto the scope: channel ``"0"`` is ``CHAN1`` (the
photodiode on the virtual AFM), ``"1"`` is ``CHAN2`` (drive monitor);
``configure_vertical`` sets ``:CHANn:RANG`` / ``:CHANn:OFFS`` and ``:WAV:SOUR``;
``configure_horizontal`` sets ``:ACQ:SRAT``, ``:ACQ:POIN`` and ``:WAV:POIN``;
``initiate`` sends ``:DIG`` (immediate trigger) or arms for ``send_software_trigger``
(which sends it); ``acquisition_status`` reads ``:OPER:COND?`` (bit 3 = running);
``fetch`` reads the whole record once (``:WAV:PRE?`` + ``:WAV:DATA?`` in ``WORD`` format,
LSB first, unsigned codes scaled by the preamble) and slices it. The record's t0 is the
preamble's x origin.

Requests are checked against ``SCOPE_INFINIIVISION`` and raise ``LimitExceeded`` before
anything is sent; errors the scope queues (``SYST:ERR?``) raise ``InstrumentError``.
"""

from __future__ import annotations

import time

import numpy as np

from afm_lab.config.limits import SCOPE_INFINIIVISION, SCPI, ScopeLimits
from afm_lab.errors import InstrumentError, InstrumentTimeout, LimitExceeded
from afm_lab.instruments.base import Record
from afm_lab.instruments.digitizer_rules import (check_fetch_window, check_horizontal, check_trigger_mode,
                                                 check_vertical)
from afm_lab.instruments.visa_common import ScpiBackend, visa_runtime_present

DEFAULT_RESOURCE = f"TCPIP::127.0.0.1::{SCPI.scope_port}::SOCKET"
runtime_present = visa_runtime_present  # probed by ``afm-lab instruments list``
#: Digitizer channel -> scope channel.
CHANNELS = {"0": 1, "1": 2}
#: Time allowed on top of the record's own duration for the transfer, seconds.
_TRANSFER_MARGIN_S = 5.0


class VisaScope(ScpiBackend):
    """InfiniiVision-style scope. ``visa_library`` "" = pyvisa's default (falls back to
    pyvisa-py), "@py" = pyvisa-py; ``reset`` sends ``*RST;*CLS`` on open."""

    kind = "digitizer"

    def __init__(self, resource: str = DEFAULT_RESOURCE, visa_library: str = "", timeout_s: float = 5.0,
                 resource_manager=None, reset: bool = True, limits: ScopeLimits = SCOPE_INFINIIVISION,
                 log=None) -> None:
        self._limits = limits
        self._range_vpp = 4.0 if 4.0 in limits.vertical_ranges_vpp else limits.vertical_ranges_vpp[-1]
        self._offset_v = 0.0
        self._channel = "0"
        self._fs = limits.default_sample_rate_hz
        self._n = min(1_000_000, limits.max_record_samples)
        self._trigger = "immediate"
        self._armed = False
        self._started_at: float | None = None  # perf_counter when :DIG was sent
        self._record: tuple[np.ndarray, list[float]] | None = None  # volts, preamble
        super().__init__(resource, visa_library, timeout_s, resource_manager, reset, log, setup=self._setup)

    def _setup(self) -> None:
        self._io.write(":WAV:FORM WORD;:WAV:BYT LSBF")
        self._send_vertical()
        self._send_horizontal()

    # ------------------------------------------------------------------ limits
    def max_sample_rate_hz(self) -> float:
        return self._limits.max_sample_rate_hz

    def max_record_samples(self) -> int:
        return self._limits.max_record_samples

    def vertical_ranges_vpp(self) -> tuple[float, ...]:
        return self._limits.vertical_ranges_vpp

    # ------------------------------------------------------------------ configuration
    def _send_vertical(self) -> None:
        ch = CHANNELS[self._channel]
        # Offset 0 first, so neither the old offset nor the old range conflicts.
        self._io.write(f":CHAN{ch}:OFFS 0;:CHAN{ch}:RANG {self._range_vpp:.15g};"
                       f":CHAN{ch}:OFFS {self._offset_v:.15g};:WAV:SOUR CHAN{ch}")

    def _send_horizontal(self) -> None:
        self._io.write(f":ACQ:SRAT {self._fs:.15g};:ACQ:POIN {self._n};:WAV:POIN {self._n}")

    def configure_vertical(self, range_vpp: float, offset_v: float = 0.0, channel: str = "0") -> None:
        """Full-scale range (V peak-to-peak, one of ``vertical_ranges_vpp``), centre
        offset (V) and the channel (``"0"`` photodiode, ``"1"`` drive monitor)."""
        self._check_open()
        self._range_vpp, self._offset_v, self._channel = check_vertical(
            range_vpp, offset_v, channel, self._limits.vertical_ranges_vpp, CHANNELS)
        self._send_vertical()
        self._io.check("configure_vertical")

    def configure_horizontal(self, sample_rate_hz: float, record_samples: int) -> None:
        """Sample rate (Sa/s) and record length (samples)."""
        self._check_open()
        self._fs, self._n = check_horizontal(sample_rate_hz, record_samples, self._limits.max_sample_rate_hz,
                                             self._limits.max_record_samples)
        self._send_horizontal()
        self._io.check("configure_horizontal")

    def configure_trigger(self, mode: str = "immediate") -> None:
        self._check_open()
        self._trigger = check_trigger_mode(mode)

    def sample_rate_hz(self) -> float:
        return self._fs

    def record_samples(self) -> int:
        return self._n

    # ------------------------------------------------------------------ acquisition
    def initiate(self) -> None:
        """Arm; with the immediate trigger the record starts now (``:DIG``)."""
        self._check_open()
        self._record = None
        self._started_at = None
        self._armed = True
        if self._trigger == "immediate":
            self._digitize()

    def send_software_trigger(self) -> None:
        self._check_open()
        if not self._armed or self._started_at is not None:
            raise LimitExceeded("send_software_trigger", "not armed", "initiate in software trigger mode first")
        self._digitize()

    def _digitize(self) -> None:
        self._io.write(f":DIG CHAN{CHANNELS[self._channel]}")
        self._started_at = time.perf_counter()
        self._io.check("digitize")

    def acquisition_status(self) -> str:
        self._check_open()
        if self._started_at is None:
            return "in_progress" if self._armed else "idle"
        if self._record is not None:
            return "complete"
        running = int(float(self._io.query(":OPER:COND?"))) & 8
        return "in_progress" if running else "complete"

    def _fetch_record(self, timeout_s: float) -> tuple[np.ndarray, list[float]]:
        remaining = self._started_at + self._n / self._fs - time.perf_counter()
        if remaining > timeout_s:
            raise InstrumentTimeout(f"record of {self._n} samples needs {remaining:.3g} s more > "
                                    f"timeout {timeout_s:g} s")
        self._io.set_timeout(max(self._timeout_s, remaining + _TRANSFER_MARGIN_S))
        try:
            pre = [float(v) for v in self._io.query(":WAV:PRE?").split(",")]
            codes = self._io.query_block(":WAV:DATA?", datatype="H", big_endian=False)
        finally:
            self._io.set_timeout(self._timeout_s)
        if len(pre) != 10:
            raise InstrumentError(f"{self.resource}: preamble has {len(pre)} fields, not 10")
        volts = (codes.astype(np.float64) - pre[9]) * pre[7] + pre[8]
        return volts, pre

    def fetch(self, offset_samples: int, num_samples: int, timeout_s: float = 5.0) -> np.ndarray:
        """Volts of samples [offset, offset + num) of the current record."""
        self._check_open()
        if self._started_at is None:
            raise LimitExceeded("fetch", "no record", "initiate (and trigger) an acquisition first")
        check_fetch_window(offset_samples, num_samples, self._n)
        if self._record is None:
            self._record = self._fetch_record(timeout_s)
        volts = self._record[0]
        if volts.size < offset_samples + num_samples:
            raise InstrumentTimeout(f"the scope returned {volts.size} of {self._n} samples")
        return volts[offset_samples:offset_samples + num_samples].copy()

    def record_info(self) -> Record:
        """Time base of the current record (t0 from the preamble once fetched)."""
        pre = self._record[1] if self._record is not None else None
        fs = 1.0 / pre[4] if pre else self._fs
        t0 = pre[5] if pre else 0.0
        return Record(np.zeros(0), fs, t0_s=t0, vertical_range_vpp=self._range_vpp, channel=self._channel,
                      meta={"offset_v": self._offset_v, "resource": self.resource,
                            "preamble": list(pre) if pre else None})

    def abort(self) -> None:
        self._armed = False
        self._started_at = None
        self._record = None

    def close(self) -> None:
        """Close the session (idempotent)."""
        self.abort()
        super().close()
