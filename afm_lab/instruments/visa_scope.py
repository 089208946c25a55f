"""``Digitizer`` over pyvisa for a Keysight InfiniiVision X-series oscilloscope (SCPI on a
raw socket, e.g. ``TCPIP::127.0.0.1::5026::SOCKET``; ``afm-lab serve-sim`` serves one).

The backend's own reading of the InfiniiVision 2000/3000 X-Series Programmer's Guide
(never the emulator's constants). Mapping of the PXI-5122 semantics onto the scope:
channel ``"0"`` is ``CHAN1`` (the photodiode on the virtual AFM), ``"1"`` is ``CHAN2``
(drive monitor).

* Open: ``:STOP``, ``:ACQ:TYPE NORM``, ``:ACQ:MODE RTIM``, ``:TIM:MODE MAIN``,
  ``:TIM:REF LEFT``, ``:TRIG:SWE AUTO``, ``:WAV:FORM WORD``, ``:WAV:BYT LSBF``,
  ``:WAV:UNS ON``, ``:WAV:POIN:MODE RAW`` (every setting the transfer relies on), then
  the vertical and horizontal settings.
* ``configure_vertical``: ``:CHANn:PROB 1``, ``:CHANn:COUP DC``, ``:CHANn:INV OFF``,
  ``:CHANn:RANG``, ``:CHANn:OFFS``, ``:CHANn:DISP ON``, ``:WAV:SOUR CHANn``; the scope
  *clamps* out-of-range values silently, so range, offset and probe are read back and
  checked.
* ``configure_horizontal(fs, n)``: the scope chooses its own sample rate from the
  timebase: ``:TIM:RANG n/fs`` with the reference one division from the left and
  ``:TIM:POS`` = range/10 (the record starts at the trigger), ``:WAV:POIN n``; then
  ``:ACQ:SRAT?`` must be a whole multiple of ``fs`` (the scope decimates by whole
  factors) or InstrumentError says which rate it gives.
* ``initiate`` sends ``:DIG CHANn`` (immediate trigger) or arms for
  ``send_software_trigger`` (which sends it); ``acquisition_status`` reads
  ``:OPER:COND?`` (bit 3 = running); ``fetch`` reads the whole record once
  (``:WAV:PRE?`` + ``:WAV:DATA?``, ``#8`` block of unsigned LSB-first words scaled by the
  preamble), checks the preamble's format, points and x increment, and slices it.
  ``Record.t0_s`` is the host clock (``clock``, default a ``WallClock``) at ``:DIG``
  plus the preamble's x origin.

Requests are checked against ``SCOPE_INFINIIVISION`` and raise ``LimitExceeded`` before
anything is sent; errors the scope queues (``SYST:ERR?``) raise ``InstrumentError``.
"""

from __future__ import annotations

import time

import numpy as np

from afm_lab.clock import WallClock
from afm_lab.config.limits import SCOPE_INFINIIVISION, SCPI, ScopeLimits
from afm_lab.errors import InstrumentError, InstrumentTimeout, LimitExceeded
from afm_lab.instruments.base import Record
from afm_lab.instruments.digitizer_rules import (check_fetch_window, check_horizontal, check_trigger_mode,
                                                 check_vertical)
from afm_lab.instruments.visa_common import ScpiBackend, visa_options, visa_runtime_present

DEFAULT_RESOURCE = f"TCPIP::127.0.0.1::{SCPI.scope_port}::SOCKET"
runtime_present = visa_runtime_present  # probed by ``afm-lab instruments list``
#: Digitizer channel -> scope channel.
CHANNELS = {"0": 1, "1": 2}
#: Time allowed on top of the record's own duration for the transfer, seconds.
_TRANSFER_MARGIN_S = 5.0
#: Preamble format code of WORD data; the reference sits this many divisions (of 10)
#: from the left edge with ``:TIM:REF LEFT``.
_FORMAT_WORD = 1
_LEFT_REFERENCE_DIVISIONS = 1
_TIME_DIVISIONS = 10
_RTOL = 1e-6


class VisaScope(ScpiBackend):
    """InfiniiVision-style scope. ``options``: ``visa_library``, ``timeout_s``, ``reset``
    (``visa_common.VISA_OPTIONS``). ``clock``: the rig's clock (``Record.t0_s``);
    ``plant`` is accepted for the one constructor shape and not used. Keyword-only
    hooks: ``resource_manager``, ``log(text)``, ``limits``."""

    kind = "digitizer"

    def __init__(self, resource: str = DEFAULT_RESOURCE, options: dict | None = None, *, clock=None,
                 plant=None, resource_manager=None, log=None, limits: ScopeLimits = SCOPE_INFINIIVISION) -> None:
        opts = visa_options(options, {}, "VisaScope")
        self._limits = limits
        self._clock = clock if clock is not None else WallClock()
        self._t_dig_s = 0.0
        self._range_vpp = 4.0 if 4.0 in limits.vertical_ranges_vpp else limits.vertical_ranges_vpp[-1]
        self._offset_v = 0.0
        self._channel = "0"
        self._fs = limits.default_sample_rate_hz
        self._n = min(100_000, limits.max_record_samples)  # 4 ms at 25 MS/s: fits every X-series memory
        self._trigger = "immediate"
        self._armed = False
        self._started_at: float | None = None  # perf_counter when :DIG was sent
        self._record: tuple[np.ndarray, list[float]] | None = None  # volts, preamble
        super().__init__(resource, opts, resource_manager=resource_manager, log=log, setup=self._setup)

    def _setup(self) -> None:
        self._io.write(":STOP;:ACQ:TYPE NORM;:ACQ:MODE RTIM;:TIM:MODE MAIN;:TIM:REF LEFT;:TRIG:SWE AUTO;"
                       ":WAV:FORM WORD;:WAV:BYT LSBF;:WAV:UNS ON;:WAV:POIN:MODE RAW")
        self._send_vertical()
        self._send_horizontal()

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

    # ------------------------------------------------------------------ configuration
    def _send_vertical(self) -> None:
        ch = CHANNELS[self._channel]
        with self._io.lock:
            self._io.write(f":CHAN{ch}:PROB 1;:CHAN{ch}:COUP DC;:CHAN{ch}:INV OFF;:CHAN{ch}:RANG "
                           f"{self._range_vpp:.15g};:CHAN{ch}:OFFS {self._offset_v:.15g};:CHAN{ch}:DISP ON;"
                           f":WAV:SOUR CHAN{ch}")
            answer = self._io.query(f":CHAN{ch}:RANG?;:CHAN{ch}:OFFS?;:CHAN{ch}:PROB?")
        try:
            rng, off, probe = (float(x) for x in answer.split(";"))
        except ValueError:
            raise InstrumentError(f"{self.resource}: :CHAN{ch} read-back {answer[:60]!r}") from None
        want = (self._range_vpp, self._offset_v, 1.0)
        if not all(np.isclose(g, w, rtol=_RTOL, atol=1e-12) for g, w in zip((rng, off, probe), want)):
            raise InstrumentError(f"{self.resource}: CHAN{ch} is at range {rng:g} V, offset {off:g} V, probe "
                                  f"{probe:g} (asked {self._range_vpp:g} V, {self._offset_v:g} V, 1): the scope "
                                  "clamped a setting")

    def _send_horizontal(self) -> None:
        span_s = self._n / self._fs
        with self._io.lock:
            self._io.write(f":TIM:RANG {span_s:.15g};:TIM:POS {span_s * _LEFT_REFERENCE_DIVISIONS / _TIME_DIVISIONS:.15g};"
                           f":WAV:POIN {self._n}")
            answer = self._io.query(":TIM:RANG?;:ACQ:SRAT?")
        try:
            got_span, rate = (float(x) for x in answer.split(";"))
        except ValueError:
            raise InstrumentError(f"{self.resource}: :TIM:RANG?/:ACQ:SRAT? answered {answer[:60]!r}") from None
        ratio = rate / self._fs
        if not np.isclose(got_span, span_s, rtol=_RTOL) or ratio < 1 - _RTOL or \
                not np.isclose(ratio, round(ratio), rtol=_RTOL):
            raise InstrumentError(f"{self.resource}: for a {span_s:g} s record the scope samples at {rate:g} Sa/s "
                                  f"(time range {got_span:g} s), not a whole multiple of {self._fs:g} Sa/s")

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
        self._check_open()
        return self._fs

    def record_samples(self) -> int:
        self._check_open()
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
        self._t_dig_s = self._clock.now()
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
        if int(pre[0]) != _FORMAT_WORD or int(pre[2]) != self._n or codes.size != self._n or \
                not np.isclose(pre[4] * self._fs, 1.0, rtol=_RTOL):
            raise InstrumentError(f"{self.resource}: the scope sent format {int(pre[0])}, {codes.size} points "
                                  f"(preamble {int(pre[2])}) {1 / pre[4]:g} Sa/s; expected WORD, {self._n} "
                                  f"points at {self._fs:g} Sa/s")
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
        self._check_open()
        pre = self._record[1] if self._record is not None else None
        fs = 1.0 / pre[4] if pre else self._fs
        t0 = self._t_dig_s + (pre[5] if pre else 0.0)
        return Record(np.zeros(0), fs, t0_s=t0, vertical_range_vpp=self._range_vpp, channel=self._channel,
                      meta={"offset_v": self._offset_v, "resource": self.resource,
                            "preamble": list(pre) if pre else None})

    def abort(self) -> None:
        self._check_open()
        self._forget_record()

    def _forget_record(self) -> None:
        self._armed = False
        self._started_at = None
        self._record = None

    def close(self) -> None:
        """Close the session (idempotent)."""
        self._forget_record()
        super().close()
