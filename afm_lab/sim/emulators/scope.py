"""A Keysight InfiniiVision X-series oscilloscope (1000 X / 2000 X / 3000 T) recording the
virtual AFM.

The emulator's own reading of the InfiniiVision 2000/3000 X-Series Programmer's Guide;
nothing is shared with the VISA backend. ``CHAN1`` is the photodiode (deflection /
``photodiode_nm_per_v``), ``CHAN2`` the generator output (drive monitor); ``CHAN3`` /
``CHAN4`` of four-channel models exist but nothing is connected (they read 0 V). The
commands are the rows of ``InfiniiVisionScope.command_table`` (``docs/emulators.md``).

Horizontal: the record spans the screen, ``:TIMebase:RANGe`` (= 10 x ``:TIMebase:SCALe``),
placed by ``:TIMebase:REFerence`` (LEFT / CENTer / RIGHt: one division from the left, the
centre, one division from the right) and ``:TIMebase:POSition`` (time from the trigger to
the reference). The scope picks its sample rate (``:ACQuire:SRATe?``, query only): the
highest rate of the 1 / 2 / 2.5 / 4 / 5 x 10^k ladder that is at most the model's maximum
and fits the screen into the acquisition memory; ``:ACQuire:POINts?`` (query only) is
rate x range. ``:WAVeform:POINts`` chooses how many points ``:WAV:DATA?`` returns (NORMal
mode: at most 62 500; MAXimum / RAW: up to the record), by whole-number decimation, never
more than asked for.

Run control: ``:DIGitize [CHANn]`` acquires one record now and stops (the trigger is the
instant of ``:DIG``: the virtual AFM has no trigger circuit, as with ``:TRIG:SWE AUTO`` on a
signal that never crosses the level); ``:SINGle`` the same without holding the queries;
``:RUN`` starts acquiring (``:OPER:COND?`` bit 3 set until ``:STOP``); ``:STOP`` freezes
the last record. The scope powers up running (also after ``*RST``, ``:SYST:PRES``,
``:AUToscale``): while running, ``:WAV:DATA?`` / ``:WAV:PRE?`` answer from the current
acquisition, which is the record not yet transferred by ``:WAV:DATA?`` if it was taken
with today's timebase, channel and ``:WAV:POIN`` settings, else a new one taken then (as
``:DIG`` does, without stopping): so each ``:WAV:DATA?`` while running is a later record,
and a ``:WAV:PRE?`` before it describes the record it returns. Stopped, the queries return
the last record again and again; stopped with nothing ever acquired, ``:WAV:DATA?``
answers nothing and queues -222, while ``:WAV:PRE?`` (and ``:WAV:XINC?`` etc.) describes
the record the current settings would give (also when the ``:WAV:SOUR`` channel was not
the one acquired; ``:WAV:DATA?`` then queues -221).
``:WAV:DATA?``, ``:WAV:PRE?`` and ``*OPC?`` wait for the record being acquired.
Simplification, stated: the plant records one channel at a time, so an acquisition covers
the ``:DIG`` source (or the ``:WAV:SOUR`` channel); and only the points the transfer will
return with the ``:WAV:POIN`` setting of that moment are computed (computing the whole
memory at the full rate would be many times slower): asking for more points after
``:DIG`` returns those, and fewer points come from them by a whole factor (at most as
many as asked for; the instrument would decimate the full record).

Vertical: ``:CHANn:SCALe`` (V/div, 8 divisions) or ``:CHANn:RANGe`` (full scale),
1 mV/div .. 5 V/div times the probe ratio; ``:CHANn:OFFSet`` (the centre), +/-2 V below
200 mV/div, +/-40 V above (times the probe ratio); values out of range are set to the
nearest legal value without an error (as the instrument does). ``:CHANn:PROBe`` scales
the volts (the plant's BNC output times the ratio), ``COUPling AC`` removes the record's
mean, ``INVert`` negates. Samples are clipped to the screen.

Data: ``:WAV:FORM BYTE`` (8-bit) / ``WORD`` (16-bit, ``:WAV:BYT`` MSBF default) /
``ASCii`` (comma-separated volts, NR3); unsigned codes by default (``:WAV:UNS``);
volts = (code - yreference) x yincrement + yorigin with yincrement = range / 2^bits,
yorigin = the offset. Blocks always carry the ``#8`` + 8-digit header of the
InfiniiVision. Preamble (ten fields): format (0 BYTE, 1 WORD, 4 ASCii), type (0 NORM,
1 PEAK, 2 AVER, 3 HRES), points, count, xincrement (s), xorigin (s from the trigger),
xreference (0), yincrement, yorigin, yreference. With the plant's ``quantize`` flag the
samples are rounded to the 8-bit ADC first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afm_lab.sim.emulators.errors import ScpiError
from afm_lab.sim.emulators.instrument import Args, ScpiInstrument, format_float
from afm_lab.sim.plant.capture import DRIVE_MONITOR_CHANNEL, PHOTODIODE_CHANNEL
from afm_lab.sim.plant.quantize import digitize_v


@dataclass(frozen=True)
class ScopeModel:
    """One InfiniiVision model: analog channels, maximum sample rate (Sa/s),
    acquisition memory (points), smallest time scale (s/div)."""

    name: str
    channels: int
    max_srate_hz: float
    memory_points: int
    min_scale_s: float


MODELS = {m.name: m for m in (
    ScopeModel("DSOX1102G", 2, 2e9, 1_000_000, 5e-9),
    ScopeModel("DSO-X 2002A", 2, 2e9, 100_000, 2e-9), ScopeModel("DSO-X 2024A", 4, 2e9, 100_000, 2e-9),
    ScopeModel("DSOX3012T", 2, 5e9, 4_000_000, 1e-9), ScopeModel("DSOX3014T", 4, 5e9, 4_000_000, 1e-9),
    ScopeModel("DSOX3024T", 4, 5e9, 4_000_000, 1e-9), ScopeModel("DSOX3034T", 4, 5e9, 4_000_000, 1e-9),
    ScopeModel("DSOX3054T", 4, 5e9, 4_000_000, 1e-9), ScopeModel("DSOX3104T", 4, 5e9, 4_000_000, 1e-9),
)}
DEFAULT_MODEL = "DSOX3024T"

#: Scope channel -> plant channel (channels 3, 4 are not connected).
WIRED = {1: PHOTODIODE_CHANNEL, 2: DRIVE_MONITOR_CHANNEL}
FORMAT_CODES = {"BYTE": 0, "WORD": 1, "ASC": 4}
TYPE_CODES = {"NORM": 0, "PEAK": 1, "AVER": 2, "HRES": 3}
DIVISIONS_V = 8
DIVISIONS_T = 10
MIN_SCALE_V, MAX_SCALE_V = 1e-3, 5.0
#: Offset range (V, probe 1:1) below / from 200 mV/div.
OFFSET_SMALL_V, OFFSET_LARGE_V, OFFSET_STEP_SCALE_V = 2.0, 40.0, 0.2
MAX_SCALE_S = 50.0
NORMAL_MODE_POINTS = 62_500
ADC_BITS = 8
ERROR_QUEUE_DEPTH = 30
_RATE_MANTISSAS = (5.0, 4.0, 2.5, 2.0, 1.0)
_REFERENCE = {"LEFT": 0.1, "CENT": 0.5, "RIGH": 0.9}
#: Longest a query waits for a record, seconds of the plant clock.
MAX_WAIT_S = 600.0


def infiniivision_block(payload: bytes) -> bytes:
    """Definite-length block with the InfiniiVision's fixed ``#8`` + 8-digit header."""
    if len(payload) > 99_999_999:
        raise ScpiError(-223, "response larger than an #8 block")
    return b"#8%08d" % len(payload) + payload


def ladder_rate(limit_hz: float) -> float:
    """Highest 1 / 2 / 2.5 / 4 / 5 x 10^k rate at most ``limit_hz`` (with a relative
    tolerance of 1e-9, so 4e6 points / 40 ms gives 100 MSa/s)."""
    k = math.floor(math.log10(limit_hz))
    for exp in (k + 1, k, k - 1):
        for m in _RATE_MANTISSAS:
            r = m * 10.0**exp
            if r <= limit_hz * (1 + 1e-9):
                return r
    return 10.0**(k - 1)


@dataclass
class _Chan:
    scale_v: float = 1.0  # at the probe tip
    offset_v: float = 0.0
    probe: float = 1.0
    coupling: str = "DC"
    impedance: str = "ONEM"
    display: bool = True
    bwlimit: bool = False
    invert: bool = False
    label: str = ""
    units: str = "VOLT"


class _Acquired:
    """One acquisition: settings of that moment and the plant's capture (or None for a
    channel that is not connected)."""

    def __init__(self, capture, channel: int, chan: _Chan, rate_hz: float, points: int, k: int,
                 xorigin_s: float, n: int) -> None:
        self.capture = capture
        self.channel = channel
        self.chan = _Chan(**vars(chan))
        self.rate_hz, self.points, self.k = rate_hz, points, k
        self.xorigin_s, self.n = xorigin_s, n
        #: Set once :WAV:DATA? has returned it: while running, the next read takes a new one.
        self.transferred = False

    def settings(self) -> tuple:
        """What decides the record's samples (compared to today's while running)."""
        return (self.channel, vars(self.chan), self.rate_hz, self.points, self.k, self.xorigin_s, self.n)


class InfiniiVisionScope(ScpiInstrument):
    """The simulated oscilloscope; ``plant`` is the ``VirtualAFM`` it records;
    ``model`` one of ``MODELS``."""

    manufacturer = "KEYSIGHT TECHNOLOGIES"
    firmware = "07.50.2021102830"

    def __init__(self, plant, model: str = DEFAULT_MODEL) -> None:
        if model not in MODELS:
            raise ValueError(f"scope model {model!r}: one of {sorted(MODELS)}")
        self.plant = plant
        self.spec = MODELS[model]
        self.model = model
        self.serial = "SIM" + model.replace(" ", "").replace("-", "")
        self.acquired: _Acquired | None = None
        super().__init__(ERROR_QUEUE_DEPTH)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        if getattr(self, "acquired", None) is not None:
            self.plant.cancel_capture()
        self.acquired = None
        self.chan = {n: _Chan(display=n == 1) for n in range(1, self.spec.channels + 1)}
        self.tb_scale_s = 100e-6
        self.tb_position_s = 0.0
        self.tb_reference = "CENT"
        self.tb_mode = "MAIN"
        self.acq_type = "NORM"
        self.acq_mode = "RTIM"
        self.acq_count = 8
        self.running = True  # a scope powers up running
        self.source = 1
        self.form = "BYTE"
        self.byte_order = "MSBF"
        self.unsigned = True
        self.wav_points_mode = "NORM"
        self.wav_points = 1000
        self.trig_source = 1
        self.trig_level_v = 0.0
        self.trig_sweep = "AUTO"
        self.trig_slope = "POS"

    def range_s(self) -> float:
        return DIVISIONS_T * self.tb_scale_s

    def sample_rate_hz(self) -> float:
        return ladder_rate(min(self.spec.max_srate_hz, self.spec.memory_points / self.range_s()))

    def record_points(self) -> int:
        return max(1, int(math.floor(self.sample_rate_hz() * self.range_s() * (1 + 1e-12))))

    def xorigin_s(self) -> float:
        return self.tb_position_s - _REFERENCE[self.tb_reference] * self.range_s()

    def _wanted_points(self) -> int:
        cap = NORMAL_MODE_POINTS if self.wav_points_mode == "NORM" else self.record_points()
        return max(1, min(self.wav_points, cap))

    # ------------------------------------------------------------------ commands
    def _register(self) -> None:
        chans = ",".join(str(n) for n in range(1, self.spec.channels + 1))
        c = f"CHANnel{{{chans}}}"
        add = self.add
        add(":TIMebase:MODE", self._set_tb_mode, lambda a: self._no_args(a) or self.tb_mode,
            "MAIN | WINDow | XY | ROLL (default MAIN; the record is the main window)")
        add(":TIMebase[:MAIN]:RANGe", self._set_tb_range, lambda a: self._no_args(a) or format_float(self.range_s()),
            "full-scale time (10 divisions), s; clamped (default 1 ms)")
        add(":TIMebase[:MAIN]:SCALe", self._set_tb_scale, lambda a: self._no_args(a) or format_float(self.tb_scale_s),
            "time per division, s; clamped (default 100 us)")
        add(":TIMebase[:MAIN]:POSition", self._set_tb_pos, lambda a: self._no_args(a) or
            format_float(self.tb_position_s), "trigger to reference time, s (default 0)")
        add(":TIMebase:REFerence", self._set_tb_ref, lambda a: self._no_args(a) or self.tb_reference,
            "LEFT | CENTer | RIGHt (default CENT)")
        add(":TIMebase", None, self._q_timebase, "all timebase settings in one response")
        add(f":{c}:SCALe", self._set_scale, lambda a: self._no_args(a) or format_float(self._c(a).scale_v),
            "volts per division (8 divisions); clamped")
        add(f":{c}:RANGe", self._set_range, lambda a: self._no_args(a) or
            format_float(DIVISIONS_V * self._c(a).scale_v), "full-scale volts; clamped (default 8 V)")
        add(f":{c}:OFFSet", self._set_offset, lambda a: self._no_args(a) or format_float(self._c(a).offset_v),
            "volts at the screen centre; clamped (default 0)")
        add(f":{c}:PROBe", self._set_probe, lambda a: self._no_args(a) or format_float(self._c(a).probe),
            "probe attenuation ratio 0.1 .. 10000 (default 1)")
        add(f":{c}:COUPling", self._set_coupling, lambda a: self._no_args(a) or self._c(a).coupling,
            "AC | DC (default DC)")
        add(f":{c}:IMPedance", self._set_imp, lambda a: self._no_args(a) or self._c(a).impedance,
            "ONEMeg | FIFTy (default ONEM)")
        add(f":{c}:DISPlay", self._set_display, lambda a: self._no_args(a) or str(int(self._c(a).display)),
            "channel on/off (default: CHAN1 on)")
        add(f":{c}:BWLimit", self._flag("bwlimit"), lambda a: self._no_args(a) or str(int(self._c(a).bwlimit)),
            "25 MHz bandwidth limit ON|OFF (accepted)")
        add(f":{c}:INVert", self._flag("invert"), lambda a: self._no_args(a) or str(int(self._c(a).invert)),
            "invert the channel ON|OFF")
        add(f":{c}:LABel", self._set_label, lambda a: self._no_args(a) or f'"{self._c(a).label}"',
            "channel label (10 characters)")
        add(f":{c}:UNITs", self._set_units, lambda a: self._no_args(a) or self._c(a).units, "VOLT | AMPere")
        add(f":{c}", None, self._q_channel, "all channel settings in one response")
        add(":ACQuire:TYPE", self._set_acq_type, lambda a: self._no_args(a) or self.acq_type,
            "NORMal | AVERage | HRESolution | PEAK (default NORM; the data are the same here)")
        add(":ACQuire:MODE", self._set_acq_mode, lambda a: self._no_args(a) or self.acq_mode,
            "RTIMe | SEGMented (default RTIM)")
        add(":ACQuire:COUNt", self._set_acq_count, lambda a: self._no_args(a) or str(self.acq_count),
            "averages 2 .. 65536 (default 8)")
        add(":ACQuire:SRATe", None, lambda a: self._no_args(a) or format_float(self.sample_rate_hz()),
            "sample rate the timebase gives, Sa/s (query only)")
        add(":ACQuire:POINts", None, lambda a: self._no_args(a) or str(self.record_points()),
            "points of the acquisition record (query only)")
        add(":RUN", lambda a: self._no_args(a) or self._start(run=True), None,
            "acquire continuously (the power-on state): each waveform read is a current record")
        add(":STOP", lambda a: self._no_args(a) or self._stop(), None, "stop acquiring: waveform reads return the last record")
        add(":SINGle", lambda a: self._no_args(a) or self._start(run=False), None, "acquire one record")
        add(":DIGitize", self._digitize, None, "acquire one record of [CHANn] now, then stop")
        add(":AUToscale", lambda a: self._autoscale(a), None,
            "simplified: displayed connected channels to 1 V/div, offset 0, 100 us/div")
        add(":SYSTem:PRESet", lambda a: self._no_args(a) or self.reset(), None, "default setup (as *RST)")
        add(":OPERegister:CONDition", None, lambda a: self._no_args(a) or ("8" if self._running() else "0"),
            "operation status: bit 3 (8) while acquiring")
        add(":TRIGger:MODE", lambda a: a.count(1) or a.choice(0, {"EDGE": "EDGE"}) and None,
            lambda a: self._no_args(a) or "EDGE", "EDGE")
        add(":TRIGger:SWEep", self._set_sweep, lambda a: self._no_args(a) or self.trig_sweep,
            "AUTO | NORMal (default AUTO)")
        add(":TRIGger[:EDGE]:SOURce", self._set_trig_source, lambda a: self._no_args(a) or f"CHAN{self.trig_source}",
            "CHANn (default CHAN1)")
        add(":TRIGger[:EDGE]:LEVel", self._set_trig_level, lambda a: self._no_args(a) or format_float(self.trig_level_v),
            "trigger level, V (accepted; the record starts at :DIG)")
        add(":TRIGger[:EDGE]:SLOPe", self._set_slope, lambda a: self._no_args(a) or self.trig_slope,
            "POSitive | NEGative (accepted)")
        add(":WAVeform:SOURce", self._set_source, lambda a: self._no_args(a) or f"CHAN{self.source}",
            "CHANn whose data :WAV:DATA? returns (default CHAN1)")
        add(":WAVeform:FORMat", self._set_form, lambda a: self._no_args(a) or self.form,
            "BYTE | WORD | ASCii (default BYTE)")
        add(":WAVeform:BYTeorder", self._set_byt, lambda a: self._no_args(a) or self.byte_order,
            "MSBFirst | LSBFirst for WORD (default MSBF)")
        add(":WAVeform:UNSigned", self._set_uns, lambda a: self._no_args(a) or str(int(self.unsigned)),
            "unsigned codes ON|OFF (default ON)")
        add(":WAVeform:POINts:MODE", self._set_points_mode, lambda a: self._no_args(a) or self.wav_points_mode,
            "NORMal (<= 62500) | MAXimum | RAW (default NORM)")
        add(":WAVeform:POINts", self._set_wav_points, self._q_wav_points,
            "points :WAV:DATA? returns (at most; default 1000)")
        add(":WAVeform:XINCrement", None, lambda a: self._pre_field(a, 4), "s between points")
        add(":WAVeform:XORigin", None, lambda a: self._pre_field(a, 5), "time of the first point, s")
        add(":WAVeform:YINCrement", None, lambda a: self._pre_field(a, 7), "volts per code")
        add(":WAVeform:YORigin", None, lambda a: self._pre_field(a, 8), "volts at yreference")
        add(":WAVeform:YREFerence", None, lambda a: self._pre_field(a, 9), "code of yorigin")
        add(":WAVeform:PREamble", None, self._preamble, "ten fields (see docstring); stopped with none: of the settings")
        add(":WAVeform:DATA", None, self._data, "the current record as an #8 block (stopped with none: -222)")

    def _c(self, a: Args) -> _Chan:
        return self.chan[a.suffixes[0]]

    # -- timebase
    def _set_tb_mode(self, a: Args) -> None:
        a.count(1)
        self.tb_mode = a.choice(0, {"MAIN": "MAIN", "WIND": "WIND", "WINDOW": "WIND", "XY": "XY", "ROLL": "ROLL"})

    def _clamp(self, value: float, lo: float, hi: float) -> float:
        """The InfiniiVision sets out-of-range values to the nearest legal one, silently."""
        return min(max(value, lo), hi)

    def _set_tb_scale(self, a: Args) -> None:
        a.count(1)
        value = a.number(0, "S", {"MINIMUM": self.spec.min_scale_s, "MAXIMUM": MAX_SCALE_S})
        self.tb_scale_s = self._clamp(value, self.spec.min_scale_s, MAX_SCALE_S)

    def _set_tb_range(self, a: Args) -> None:
        a.count(1)
        lo, hi = DIVISIONS_T * self.spec.min_scale_s, DIVISIONS_T * MAX_SCALE_S
        self.tb_scale_s = self._clamp(a.number(0, "S", {"MINIMUM": lo, "MAXIMUM": hi}), lo, hi) / DIVISIONS_T

    def _set_tb_pos(self, a: Args) -> None:
        a.count(1)
        lim = 500.0
        self.tb_position_s = self._clamp(a.number(0, "S"), -lim, lim)

    def _set_tb_ref(self, a: Args) -> None:
        a.count(1)
        self.tb_reference = a.choice(0, {"LEFT": "LEFT", "CENT": "CENT", "CENTER": "CENT", "CENTRE": "CENT",
                                         "RIGH": "RIGH", "RIGHT": "RIGH"})

    def _q_timebase(self, a: Args) -> str:
        a.count(0)
        return (f":TIM:MODE {self.tb_mode};REF {self.tb_reference};MAIN:RANG {self.range_s():+.2E};"
                f"POS {self.tb_position_s:+.1E}")

    # -- channels
    def _scale_limits(self, ch: _Chan) -> tuple[float, float]:
        return MIN_SCALE_V * ch.probe, MAX_SCALE_V * ch.probe

    def _offset_limit(self, ch: _Chan) -> float:
        small = ch.scale_v / ch.probe < OFFSET_STEP_SCALE_V
        return (OFFSET_SMALL_V if small else OFFSET_LARGE_V) * ch.probe

    def _set_scale(self, a: Args) -> None:
        a.count(1)
        ch = self._c(a)
        lo, hi = self._scale_limits(ch)
        ch.scale_v = self._clamp(a.number(0, "V", {"MINIMUM": lo, "MAXIMUM": hi}), lo, hi)
        lim = self._offset_limit(ch)
        ch.offset_v = self._clamp(ch.offset_v, -lim, lim)

    def _set_range(self, a: Args) -> None:
        a.count(1)
        ch = self._c(a)
        lo, hi = (DIVISIONS_V * v for v in self._scale_limits(ch))
        ch.scale_v = self._clamp(a.number(0, "V", {"MINIMUM": lo, "MAXIMUM": hi}), lo, hi) / DIVISIONS_V
        lim = self._offset_limit(ch)
        ch.offset_v = self._clamp(ch.offset_v, -lim, lim)

    def _set_offset(self, a: Args) -> None:
        a.count(1)
        ch = self._c(a)
        lim = self._offset_limit(ch)
        ch.offset_v = self._clamp(a.number(0, "V", {"MINIMUM": -lim, "MAXIMUM": lim}), -lim, lim)

    def _set_probe(self, a: Args) -> None:
        a.count(1)
        ch = self._c(a)
        ratio = self._clamp(a.number(0, special={"MINIMUM": 0.1, "MAXIMUM": 10000.0}), 0.1, 10000.0)
        # The screen keeps its divisions: scale and offset follow the ratio.
        ch.scale_v *= ratio / ch.probe
        ch.offset_v *= ratio / ch.probe
        ch.probe = ratio

    def _set_coupling(self, a: Args) -> None:
        a.count(1)
        self._c(a).coupling = a.choice(0, {"AC": "AC", "DC": "DC"})

    def _set_imp(self, a: Args) -> None:
        a.count(1)
        self._c(a).impedance = a.choice(0, {"ONEM": "ONEM", "ONEMEG": "ONEM", "FIFT": "FIFT", "FIFTY": "FIFT"})

    def _set_display(self, a: Args) -> None:
        a.count(1)
        self._c(a).display = a.boolean(0)

    def _flag(self, name: str):
        def handler(a: Args) -> None:
            a.count(1)
            setattr(self._c(a), name, a.boolean(0))
        return handler

    def _set_label(self, a: Args) -> None:
        a.count(1)
        self._c(a).label = a.name(0)[:10].upper()

    def _set_units(self, a: Args) -> None:
        a.count(1)
        self._c(a).units = a.choice(0, {"VOLT": "VOLT", "AMP": "AMP", "AMPERE": "AMP"})

    def _q_channel(self, a: Args) -> str:
        a.count(0)
        n = a.suffixes[0]
        ch = self.chan[n]
        return (f":CHAN{n}:RANG {DIVISIONS_V * ch.scale_v:+.2E};OFFS {ch.offset_v:+.5E};COUP {ch.coupling};"
                f"IMP {ch.impedance};DISP {int(ch.display)};BWL {int(ch.bwlimit)};INV {int(ch.invert)};"
                f'LAB "{ch.label or n}";UNIT {ch.units};PROB {ch.probe:+.0E};PROB:SKEW +0.00E+00;STYP SING')

    # -- acquisition
    def _set_acq_type(self, a: Args) -> None:
        a.count(1)
        self.acq_type = a.choice(0, {"NORM": "NORM", "NORMAL": "NORM", "AVER": "AVER", "AVERAGE": "AVER",
                                     "HRES": "HRES", "HRESOLUTION": "HRES", "PEAK": "PEAK"})

    def _set_acq_mode(self, a: Args) -> None:
        a.count(1)
        self.acq_mode = a.choice(0, {"RTIM": "RTIM", "RTIME": "RTIM", "SEGM": "SEGM", "SEGMENTED": "SEGM"})

    def _set_acq_count(self, a: Args) -> None:
        a.count(1)
        self.acq_count = int(self._clamp(a.integer(0, {"MINIMUM": 2, "MAXIMUM": 65536}), 2, 65536))

    def _set_sweep(self, a: Args) -> None:
        a.count(1)
        self.trig_sweep = a.choice(0, {"AUTO": "AUTO", "NORM": "NORM", "NORMAL": "NORM"})

    def _set_trig_source(self, a: Args) -> None:
        a.count(1)
        self.trig_source = self._channel_param(a, 0)

    def _set_trig_level(self, a: Args) -> None:
        a.count(1)
        self.trig_level_v = a.number(0, "V")

    def _set_slope(self, a: Args) -> None:
        a.count(1)
        self.trig_slope = a.choice(0, {"POS": "POS", "POSITIVE": "POS", "NEG": "NEG", "NEGATIVE": "NEG"})

    # -- waveform
    def _channel_param(self, a: Args, i: int) -> int:
        p = a.params[i]
        if p.kind != "char":
            raise ScpiError(-104, f"{a.header}: CHANn expected")
        text = p.value
        for prefix in ("CHANNEL", "CHAN"):
            if text.startswith(prefix) and text[len(prefix):].isdigit():
                n = int(text[len(prefix):])
                if n in self.chan:
                    return n
        raise ScpiError(-224, f"{a.header}: CHAN1 .. CHAN{self.spec.channels}")

    def _set_source(self, a: Args) -> None:
        a.count(1)
        self.source = self._channel_param(a, 0)

    def _set_form(self, a: Args) -> None:
        a.count(1)
        self.form = a.choice(0, {"WORD": "WORD", "BYTE": "BYTE", "ASC": "ASC", "ASCII": "ASC"})

    def _set_byt(self, a: Args) -> None:
        a.count(1)
        self.byte_order = a.choice(0, {"LSBF": "LSBF", "LSBFIRST": "LSBF", "MSBF": "MSBF", "MSBFIRST": "MSBF"})

    def _set_uns(self, a: Args) -> None:
        a.count(1)
        self.unsigned = a.boolean(0)

    def _set_points_mode(self, a: Args) -> None:
        a.count(1)
        self.wav_points_mode = a.choice(0, {"NORM": "NORM", "NORMAL": "NORM", "MAX": "MAX", "MAXIMUM": "MAX",
                                            "RAW": "RAW"})

    def _set_wav_points(self, a: Args) -> None:
        a.count(1)
        top = self.spec.memory_points
        n = a.integer(0, {"MAXIMUM": top, "MINIMUM": 100})
        self.wav_points = int(self._clamp(n, 100, top))

    def _q_wav_points(self, a: Args) -> str:
        a.count(0)
        acq = self.acquired
        if acq is not None and acq.channel == self.source:
            return str(self._transfer(acq)[0])
        return str(self._wanted_points())

    # -- run control
    def _running(self) -> bool:
        if self.running:
            return True
        if self.acquired is None or self.acquired.capture is None:
            return False
        self.plant.sync()
        return not self.acquired.capture.complete

    def _plan(self, ch: int) -> _Acquired:
        """The acquisition of ``ch`` today's settings give, with no capture started."""
        rate, points = self.sample_rate_hz(), self.record_points()
        want = self._wanted_points()
        k = max(1, math.ceil(points / want))
        return _Acquired(None, ch, self.chan[ch], rate, points, k, self.xorigin_s(), points // k)

    def _acquire(self, ch: int) -> None:
        """Start one record of ``ch`` now (:DIG, :RUN, :SINGle and reads while running)."""
        acq = self._plan(ch)
        with self.plant.lock:
            self.plant.cancel_capture()
            if ch in WIRED:
                acq.capture = self.plant.start_capture(self.plant.clock.now(), acq.rate_hz / acq.k, acq.n,
                                                       WIRED[ch])
        self.acquired = acq

    def _source_for_run(self) -> int:
        if self.chan[self.source].display:
            return self.source
        shown = [n for n, c in self.chan.items() if c.display]
        return shown[0] if shown else self.source

    def _start(self, run: bool) -> None:
        self._acquire(self._source_for_run())
        self.running = run

    def _stop(self) -> None:
        self.running = False

    def _digitize(self, a: Args) -> None:
        if len(a) > 1:
            raise ScpiError(-221, "the virtual AFM records one channel per acquisition")
        ch = self._channel_param(a, 0) if len(a) else self._source_for_run()
        self.chan[ch].display = True
        self.running = False
        self._acquire(ch)

    def _autoscale(self, a: Args) -> None:
        a.count(0, 8)
        for n, ch in self.chan.items():
            if n in WIRED and ch.display:
                ch.scale_v, ch.offset_v, ch.coupling = 1.0 * ch.probe, 0.0, "DC"
        self.tb_scale_s, self.tb_position_s, self.tb_reference = 100e-6, 0.0, "CENT"
        self.running = True

    def wait_complete(self) -> None:
        """Wait (releasing the instrument) until the running acquisition is complete."""
        acq = self.acquired
        if acq is None or acq.capture is None:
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

    def _current(self) -> _Acquired | None:
        """The record the waveform queries answer from: while running, the one not yet
        transferred if today's settings took it, else a new one started now; stopped, the
        last one (None if nothing was ever acquired)."""
        acq = self.acquired
        if self.running and (acq is None or acq.transferred
                             or acq.settings() != self._plan(self.source).settings()):
            self._acquire(self.source)
            acq = self.acquired
        return acq

    def _ready(self) -> _Acquired:
        acq = self._current()
        if acq is None:
            raise ScpiError(-222, "no acquired data (stopped: :RUN, :SINGle or :DIGitize first)")
        if acq.channel != self.source:
            raise ScpiError(-221, f"CHAN{self.source} was not acquired (CHAN{acq.channel} was)")
        self.wait_complete()
        return acq

    def _described(self) -> _Acquired:
        """The record :WAV:PRE? describes: the current one, or (stopped, none of the
        :WAV:SOUR channel) the one today's settings would give."""
        acq = self._current()
        if acq is None or acq.channel != self.source:
            return self._plan(self.source)
        self.wait_complete()
        return acq

    def _transfer(self, acq: _Acquired) -> tuple[int, int]:
        """(points, step in captured samples) of the transfer with today's :WAV:POIN."""
        want = self._wanted_points()
        step = max(1, math.ceil(acq.n / want))
        return acq.n // step, step

    def _scaling(self, acq: _Acquired) -> tuple[int, float, float, float]:
        bits = 8 if self.form == "BYTE" else 16
        yinc = DIVISIONS_V * acq.chan.scale_v / 2**bits
        yref = float(2 ** (bits - 1)) if self.unsigned else 0.0
        return bits, yinc, acq.chan.offset_v, yref

    def _preamble_fields(self, acq: _Acquired) -> list[str]:
        bits, yinc, yorg, yref = self._scaling(acq)
        points, step = self._transfer(acq)
        count = self.acq_count if self.acq_type == "AVER" else 1
        return [str(FORMAT_CODES[self.form]), str(TYPE_CODES[self.acq_type]), str(points), str(count),
                format_float(acq.k * step / acq.rate_hz), format_float(acq.xorigin_s), "0",
                format_float(yinc), format_float(yorg), f"{int(yref)}"]

    def _preamble(self, a: Args) -> str:
        a.count(0)
        return ",".join(self._preamble_fields(self._described()))

    def _pre_field(self, a: Args, i: int) -> str:
        a.count(0)
        return self._preamble_fields(self._described())[i]

    def volts(self, acq: _Acquired) -> np.ndarray:
        """The transferred record in volts at the probe tip (before the transfer's codes)."""
        points, step = self._transfer(acq)
        ch = acq.chan
        if acq.capture is None:
            v = np.zeros(points)
        else:
            v = np.asarray(acq.capture.volts[: points * step: step], dtype=np.float64) * ch.probe
        if ch.coupling == "AC" and v.size:
            v = v - v.mean()
        if ch.invert:
            v = -v
        return digitize_v(v, ch.offset_v, DIVISIONS_V * ch.scale_v, ADC_BITS, self.plant.config.quantize)

    def _data(self, a: Args) -> bytes:
        a.count(0)
        acq = self._ready()
        bits, yinc, yorg, yref = self._scaling(acq)
        volts = self.volts(acq)
        acq.transferred = True
        if self.form == "ASC":
            return infiniivision_block(",".join(f"{v:+.6E}" for v in volts).encode("ascii"))
        lo = 0 if self.unsigned else -(2 ** (bits - 1))
        codes = np.clip(np.round((volts - yorg) / yinc + yref), lo, lo + 2**bits - 1)
        if bits == 8:
            payload = codes.astype(np.uint8 if self.unsigned else np.int8).tobytes()
        else:
            kind = "u2" if self.unsigned else "i2"
            payload = codes.astype((">" if self.byte_order == "MSBF" else "<") + kind).tobytes()
        return infiniivision_block(payload)

    def close(self) -> None:
        """Stop any acquisition (server shutdown)."""
        self.closing.set()
        with self.lock:
            if self.acquired is not None:
                self.plant.cancel_capture()
            self.acquired = None
