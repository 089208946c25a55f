"""A Keysight InfiniiVision-style oscilloscope (SCPI subset) recording the virtual AFM.

``CHAN1`` is the photodiode (deflection / ``photodiode_nm_per_v``), ``CHAN2`` the
generator output (drive monitor). Commands: ``*IDN? *RST *OPC? *CLS *WAI SYST:ERR?``,
``:ACQ:SRAT <Sa/s>``, ``:ACQ:POIN <n>``, ``:WAV:SOUR CHAN1|CHAN2``,
``:WAV:FORM WORD|BYTE|ASC``, ``:WAV:BYT LSBF|MSBF``, ``:WAV:POIN <n>``, ``:WAV:PRE?``,
``:DIG [CHANn]``, ``:WAV:DATA?``, with the ``?`` forms, plus ``:CHANn:RANG <V>``,
``:CHANn:OFFS <V>`` (full-scale range and centre of the vertical axis) and
``:OPER:COND?`` (bit 3, value 8, is set while an acquisition is running).

``:DIG`` starts one record of ``:ACQ:POIN`` samples at ``:ACQ:SRAT`` *now* on the plant's
clock and returns at once (a real InfiniiVision holds the parser until it is done); the
queries that need the record (``:WAV:DATA?``, ``:WAV:PRE?``, ``*OPC?``) wait for it, so a
client that sends ``:DIG`` then ``:WAV:DATA?`` sees the instrument's behaviour. Settings
changed during an acquisition apply to the next one.

Data: unsigned codes (``:WAV:UNS ON``, the InfiniiVision default), ``BYTE`` 8-bit or
``WORD`` 16-bit, volts = (code - yreference) * yincrement + yorigin with yincrement =
range / 2^bits, yreference = 2^(bits-1), yorigin = the channel offset; samples are
clipped to the range. With the plant's ``quantize`` flag on, samples are first rounded to
the 8-bit ADC (so WORD data have an empty low byte, as on the instrument in normal mode);
otherwise WORD keeps 16 bits. ``ASC`` sends comma-separated volts in a block.
``:WAV:POIN n`` below the record length decimates by the whole factor record // n.
Preamble (ten fields): format (0 BYTE, 1 WORD, 4 ASCII), type (0 normal), points, count
(1), xincrement (s), xorigin (plant-clock time of the first point, s), xreference (0),
yincrement, yorigin, yreference.
"""

from __future__ import annotations

import numpy as np

from afm_lab.config.limits import SCOPE_INFINIIVISION, SCPI
from afm_lab.sim.plant.quantize import digitize_v
from afm_lab.sim.emulators.errors import ScpiError
from afm_lab.sim.emulators.instrument import Args, ScpiInstrument, definite_block, format_float
from afm_lab.sim.plant.capture import DRIVE_MONITOR_CHANNEL, PHOTODIODE_CHANNEL

#: Scope channel number -> plant channel.
CHANNELS = {1: PHOTODIODE_CHANNEL, 2: DRIVE_MONITOR_CHANNEL}
FORMAT_CODES = {"BYTE": 0, "WORD": 1, "ASC": 4}
#: Longest a query waits for a record, seconds of the plant clock.
MAX_WAIT_S = 600.0


class _Acquired:
    """One ``:DIG`` record: its settings and the plant's capture."""

    def __init__(self, capture, channel: int, range_vpp: float, offset_v: float) -> None:
        self.capture = capture
        self.channel = channel
        self.range_vpp = range_vpp
        self.offset_v = offset_v


class InfiniiVisionScope(ScpiInstrument):
    """The simulated oscilloscope; ``plant`` is the ``VirtualAFM`` it records."""

    model = "Virtual InfiniiVision scope (virtual AFM)"
    serial = "SIMDSOX"

    def __init__(self, plant) -> None:
        self.plant = plant
        self.limits = SCOPE_INFINIIVISION
        self.acquired: _Acquired | None = None
        super().__init__(SCPI.scope_error_queue)

    def reset(self) -> None:
        if getattr(self, "acquired", None) is not None:
            self.plant.cancel_capture()
        self.acquired = None
        self.sample_rate_hz = self.limits.default_sample_rate_hz
        self.points = 100_000
        self.wav_points = self.points
        self.source = 1
        self.form = "BYTE"
        self.byte_order = "MSBF"
        self.range_vpp = {1: 8.0, 2: 8.0}
        self.offset_v = {1: 0.0, 2: 0.0}

    # ------------------------------------------------------------------ commands
    def _register(self) -> None:
        t = self.tree
        t.add("ACQuire:SRATe", self._set_srat, lambda a: self._no_args(a) or format_float(self.sample_rate_hz))
        t.add("ACQuire:POINts", self._set_points, lambda a: self._no_args(a) or str(self.points))
        t.add("WAVeform:SOURce", self._set_source, lambda a: self._no_args(a) or f"CHAN{self.source}")
        t.add("WAVeform:FORMat", self._set_form, lambda a: self._no_args(a) or self.form)
        t.add("WAVeform:BYTeorder", self._set_byt, lambda a: self._no_args(a) or self.byte_order)
        t.add("WAVeform:POINts", self._set_wav_points, lambda a: self._no_args(a) or str(self.wav_points))
        t.add("WAVeform:PREamble", query_handler=self._preamble)
        t.add("WAVeform:DATA", query_handler=self._data)
        t.add("DIGitize", self._digitize)
        t.add("CHANnel{1,2}:RANGe", self._set_range, self._q_range)
        t.add("CHANnel{1,2}:OFFSet", self._set_offset, self._q_offset)
        t.add("OPERegister:CONDition", query_handler=self._oper_cond)

    def _set_srat(self, a: Args) -> None:
        a.count(1)
        fs = a.number(0, ("SA/S", "HZ"), {"MAXIMUM": self.limits.max_sample_rate_hz})
        if not 0 < fs <= self.limits.max_sample_rate_hz:
            raise ScpiError(-222, f"SRAT {fs:g}: 0 < fs <= {self.limits.max_sample_rate_hz:g}")
        self.sample_rate_hz = fs

    def _set_points(self, a: Args) -> None:
        a.count(1)
        n = a.integer(0, {"MAXIMUM": self.limits.max_record_samples, "MINIMUM": 1})
        if not 1 <= n <= self.limits.max_record_samples:
            raise ScpiError(-222, f"POIN {n}: 1 .. {self.limits.max_record_samples}")
        self.points = n
        self.wav_points = n

    def _set_wav_points(self, a: Args) -> None:
        a.count(1)
        n = a.integer(0, {"MAXIMUM": self.points, "MINIMUM": 1})
        if not 1 <= n <= self.points:
            raise ScpiError(-222, f"WAV:POIN {n}: 1 .. {self.points} (ACQ:POIN)")
        self.wav_points = n

    def _channel_param(self, a: Args, i: int) -> int:
        p = a.params[i]
        if p.kind != "char":
            raise ScpiError(-104, f"{a.header}: CHAN1 or CHAN2")
        text = p.value
        for prefix in ("CHANNEL", "CHAN"):
            if text.startswith(prefix) and text[len(prefix):].isdigit():
                n = int(text[len(prefix):])
                if n in CHANNELS:
                    return n
        raise ScpiError(-224, f"{a.header}: CHAN1 or CHAN2")

    def _set_source(self, a: Args) -> None:
        a.count(1)
        self.source = self._channel_param(a, 0)

    def _set_form(self, a: Args) -> None:
        a.count(1)
        self.form = a.choice(0, {"WORD": "WORD", "BYTE": "BYTE", "ASC": "ASC", "ASCII": "ASC"})

    def _set_byt(self, a: Args) -> None:
        a.count(1)
        self.byte_order = a.choice(0, {"LSBF": "LSBF", "LSBFIRST": "LSBF", "MSBF": "MSBF", "MSBFIRST": "MSBF"})

    def _set_range(self, a: Args) -> None:
        a.count(1)
        ch = a.suffixes[0]
        ranges = self.limits.vertical_ranges_vpp
        value = a.number(0, "V", {"MINIMUM": ranges[0], "MAXIMUM": ranges[-1]})
        if not ranges[0] <= value <= ranges[-1]:
            raise ScpiError(-222, f"RANG {value:g}: {ranges[0]:g} .. {ranges[-1]:g} V")
        if abs(self.offset_v[ch]) > value / 2:
            raise ScpiError(-221, f"offset {self.offset_v[ch]:g} V is outside a {value:g} V range")
        self.range_vpp[ch] = value

    def _q_range(self, a: Args) -> str:
        a.count(0)
        return format_float(self.range_vpp[a.suffixes[0]])

    def _set_offset(self, a: Args) -> None:
        a.count(1)
        ch = a.suffixes[0]
        value = a.number(0, "V")
        if not abs(value) <= self.range_vpp[ch] / 2:
            raise ScpiError(-222, f"OFFS {value:g}: |offset| <= range/2 = {self.range_vpp[ch] / 2:g} V")
        self.offset_v[ch] = value

    def _q_offset(self, a: Args) -> str:
        a.count(0)
        return format_float(self.offset_v[a.suffixes[0]])

    def _running(self) -> bool:
        if self.acquired is None:
            return False
        self.plant.sync()
        return not self.acquired.capture.complete

    def _oper_cond(self, a: Args) -> str:
        a.count(0)
        return "8" if self._running() else "0"

    def _digitize(self, a: Args) -> None:
        a.count(0, 1)
        ch = self._channel_param(a, 0) if len(a) else self.source
        with self.plant.lock:
            self.plant.cancel_capture()
            cap = self.plant.start_capture(self.plant.clock.now(), self.sample_rate_hz, self.points, CHANNELS[ch])
        self.acquired = _Acquired(cap, ch, self.range_vpp[ch], self.offset_v[ch])

    def wait_complete(self) -> None:
        """Wait (releasing the instrument) until the running acquisition is complete."""
        acq = self.acquired
        if acq is None:
            return
        cap = acq.capture
        clock = self.plant.clock
        t_end = cap.t_end_s
        if t_end - clock.now() > MAX_WAIT_S:
            raise ScpiError(-200, f"record ends {t_end - clock.now():.3g} s from now")
        with self.unlocked():
            while clock.now() < t_end:
                if self.closing.is_set():
                    raise ScpiError(-200, "instrument shutting down")
                if self.requester_gone():
                    raise ScpiError(-410, "the client disconnected while waiting for the record")
                clock.sleep_until(min(t_end, clock.now() + 0.05))
            self.plant.sync()
        if self.acquired is not acq:
            raise ScpiError(-221, "the acquisition was restarted meanwhile")

    def _ready(self, a: Args) -> _Acquired:
        acq = self.acquired
        if acq is None:
            raise ScpiError(-221, "no acquired data; send :DIG first")
        if acq.channel != self.source:
            raise ScpiError(-221, f"CHAN{self.source} was not acquired (:DIG acquired CHAN{acq.channel})")
        self.wait_complete()
        return acq

    def _scaling(self, acq: _Acquired) -> tuple[int, float, float, float, int]:
        """(bits, yincrement, yorigin, yreference, decimation) of the transfer."""
        bits = 8 if self.form == "BYTE" else 16
        yinc = acq.range_vpp / 2**bits
        k = max(1, acq.capture.n_samples // min(self.wav_points, acq.capture.n_samples))
        return bits, yinc, acq.offset_v, float(2 ** (bits - 1)), k

    def _points(self, acq: _Acquired, k: int) -> int:
        return min(self.wav_points, acq.capture.n_samples // k)

    def _preamble(self, a: Args) -> str:
        a.count(0)
        acq = self._ready(a)
        bits, yinc, yorg, yref, k = self._scaling(acq)
        cap = acq.capture
        fields = [str(FORMAT_CODES[self.form]), "0", str(self._points(acq, k)), "1",
                  format_float(k / cap.sample_rate_hz), format_float(cap.t0_s), "0",
                  format_float(yinc), format_float(yorg), f"{int(yref)}"]
        return ",".join(fields)

    def _volts(self, acq: _Acquired, k: int) -> np.ndarray:
        n = self._points(acq, k)
        volts = np.asarray(acq.capture.volts[: n * k: k], dtype=np.float64)
        return digitize_v(volts, acq.offset_v, acq.range_vpp, self.limits.resolution_bits,
                          self.plant.config.quantize)

    def _data(self, a: Args) -> bytes:
        a.count(0)
        acq = self._ready(a)
        bits, yinc, yorg, yref, k = self._scaling(acq)
        volts = self._volts(acq, k)
        if self.form == "ASC":
            payload = ",".join(f"{v:+.6E}" for v in volts).encode("ascii")
            return definite_block(payload)
        top = 2**bits - 1
        codes = np.clip(np.round((volts - yorg) / yinc + yref), 0, top)
        if bits == 8:
            payload = codes.astype(np.uint8).tobytes()
        else:
            dtype = ">u2" if self.byte_order == "MSBF" else "<u2"
            payload = codes.astype(dtype).tobytes()
        return definite_block(payload)

    def close(self) -> None:
        """Stop any acquisition (server shutdown)."""
        self.closing.set()
        with self.lock:
            if self.acquired is not None:
                self.plant.cancel_capture()
            self.acquired = None
