"""A Keysight 33500B-style arbitrary waveform generator (SCPI subset) whose output drives
the virtual AFM's cantilever.

Commands (channel 1 only; ``SOURce1`` may be omitted): ``*IDN? *RST *OPC? *CLS *WAI
SYST:ERR?``, ``FORM:BORD NORM|SWAP``, ``DATA:VOL:CLE``, ``DATA:VOL:CAT?``,
``DATA:VOL:FREE?``, ``DATA:ARB:DAC <name>,<int16 block | integers>``,
``DATA:ARB <name>,<values in -1..1 | float32 block>``, ``FUNC ARB``, ``FUNC:ARB <name>``,
``FUNC:ARB:SRAT <Sa/s>``, ``VOLT <Vpp>``, ``VOLT:OFFS <V>``, ``OUTP1 ON|OFF`` and the
``?`` forms (``SRAT? MIN|MAX`` etc.). Blocks are big-endian for ``FORM:BORD NORM``
(default), little-endian for ``SWAP``.

What drives the plant: with the output on, the selected waveform (DAC code / 32767, so
+/-1 is full scale) plays record after record at ``SRAT``, scaled to ``VOLT``/2 peak
and shifted by ``VOLT:OFFS``; the load is taken as high impedance (the drive piezo), so
``VOLT`` is the Vpp at the piezo (2 mVpp .. 20 Vpp, |offset| + Vpp/2 <= 10 V).

Like the real instrument, selecting another waveform, or changing the sample rate,
amplitude or offset while the output is on restarts the record from its first sample
(no phase-continuous switching; on the simulator amplitude and offset changes restart
too). Simplifications, stated: ``FUNC`` knows only ``ARB`` (it is the default after
``*RST``); ``*RST`` keeps the waveforms in volatile memory but selects none;
``DATA:VOL:CLE`` and overwriting the waveform being output are refused (-221) while the
output is on.
"""

from __future__ import annotations

import numpy as np

from afm_lab.config.limits import AWG_33500B, SCPI
from afm_lab.fgen_script import parse_script
from afm_lab.sim.plant.fgen_player import FgenPlayer
from afm_lab.sim.emulators.errors import ScpiError
from afm_lab.sim.emulators.instrument import Args, ScpiInstrument, format_float

#: Slowest arbitrary sample rate of the 33500B, Sa/s.
MIN_SAMPLE_RATE_HZ = 1e-6
#: The player's internal name of the selected waveform (any user name is allowed).
_PLAY_KEY = "arbsel"
_PLAY_SCRIPT = parse_script(f"script arbplay\nrepeat forever\ngenerate {_PLAY_KEY}\nend repeat\nend script")
_BYTE_ORDER = {"NORM": "NORM", "NORMAL": "NORM", "SWAP": "SWAP", "SWAPPED": "SWAP"}


def valid_waveform_name(name: str) -> bool:
    """33500B arbitrary names: a letter, then letters, digits or '_', at most 12 chars."""
    return (0 < len(name) <= SCPI.awg_name_max_chars and name[0].isascii() and name[0].isalpha()
            and all(c.isascii() and (c.isalnum() or c == "_") for c in name))


class Awg33500(ScpiInstrument):
    """The simulated AWG; ``plant`` is the ``VirtualAFM`` it drives."""

    model = "Virtual 33500B AWG (virtual AFM)"
    serial = "SIM33500"

    def __init__(self, plant) -> None:
        self.plant = plant
        self.limits = AWG_33500B
        self.waveforms: dict[str, tuple[str, np.ndarray]] = {}  # upper name -> (name, samples)
        super().__init__(SCPI.awg_error_queue)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        if getattr(self, "output_on", False):
            self.plant.stop_generation()
        self.output_on = False
        self.selected: str | None = None
        self.sample_rate_hz = 40e3  # 33500B default arbitrary sample rate
        self.vpp = 0.1
        self.offset_v = 0.0
        self.byte_order = "NORM"

    def memory_used(self) -> int:
        return sum(len(s) for _, s in self.waveforms.values())

    def _play(self) -> None:
        """(Re)start the plant's drive from the first sample of the selected waveform."""
        _, samples = self.waveforms[self.selected.upper()]
        peak = self.vpp / 2.0
        data = samples + self.offset_v / peak if self.offset_v else samples
        player = FgenPlayer(_PLAY_SCRIPT, {_PLAY_KEY: data})
        self.plant.start_generation(player, self.sample_rate_hz, peak)

    def _restart_if_on(self) -> None:
        if self.output_on:
            self._play()

    # ------------------------------------------------------------------ commands
    def _register(self) -> None:
        t = self.tree
        t.add("FORMat:BORDer", self._set_bord, lambda a: self._no_args(a) or self.byte_order)
        t.add("[SOURce{1}]:DATA:VOLatile:CLEar", self._clear)
        t.add("[SOURce{1}]:DATA:VOLatile:CATalog", query_handler=self._catalog)
        t.add("[SOURce{1}]:DATA:VOLatile:FREE", query_handler=lambda a: self._no_args(a) or
              str(self.limits.memory_samples - self.memory_used()))
        t.add("[SOURce{1}]:DATA:ARBitrary:DAC", self._data_dac)
        t.add("[SOURce{1}]:DATA:ARBitrary", self._data_arb)
        t.add("[SOURce{1}]:FUNCtion:ARBitrary:SRATe", self._set_srat, self._q_srat)
        t.add("[SOURce{1}]:FUNCtion:ARBitrary", self._set_func_arb,
              lambda a: self._no_args(a) or f'"{self.selected or ""}"')
        t.add("[SOURce{1}]:FUNCtion[:SHAPe]", self._set_func, lambda a: self._no_args(a) or "ARB")
        t.add("[SOURce{1}]:VOLTage:OFFSet", self._set_offs, self._q_offs)
        t.add("[SOURce{1}]:VOLTage[:LEVel][:IMMediate][:AMPLitude]", self._set_volt, self._q_volt)
        t.add("OUTPut{1}[:STATe]", self._set_outp, lambda a: self._no_args(a) or ("1" if self.output_on else "0"))

    def _set_bord(self, a: Args) -> None:
        a.count(1)
        self.byte_order = a.choice(0, _BYTE_ORDER)

    def _clear(self, a: Args) -> None:
        a.count(0)
        if self.output_on:
            raise ScpiError(-221, "turn the output off before clearing waveform memory")
        self.waveforms.clear()
        self.selected = None

    def _catalog(self, a: Args) -> str:
        a.count(0)
        return ",".join(f'"{name}"' for name, _ in self.waveforms.values()) or '""'

    def _store(self, name: str, samples: np.ndarray) -> None:
        if not valid_waveform_name(name):
            raise ScpiError(-224, f"waveform name {name[:20]!r}: a letter, then letters, digits, _; "
                            f"at most {SCPI.awg_name_max_chars}")
        n = int(samples.size)
        if n < self.limits.min_waveform_samples:
            raise ScpiError(-222, f"{n} points; at least {self.limits.min_waveform_samples}")
        key = name.upper()
        used = self.memory_used() - (len(self.waveforms[key][1]) if key in self.waveforms else 0)
        if used + n > self.limits.memory_samples:
            raise ScpiError(-223, f"{n} points; {self.limits.memory_samples - used} free")
        if key not in self.waveforms and len(self.waveforms) >= SCPI.awg_max_waveforms:
            raise ScpiError(-223, f"at most {SCPI.awg_max_waveforms} waveforms in volatile memory")
        if self.output_on and self.selected is not None and key == self.selected.upper():
            raise ScpiError(-221, f"{name} is being output")
        samples = np.ascontiguousarray(samples, dtype=np.float64)
        samples.setflags(write=False)
        self.waveforms[key] = (name, samples)

    def _dtype(self, code: str) -> np.dtype:
        return np.dtype((">" if self.byte_order == "NORM" else "<") + code)

    def _data_values(self, a: Args, code: str, what: str, item) -> tuple[str, np.ndarray]:
        """(name, values) of ``DATA:ARB[:DAC] <name>,<block | list>``: a definite-length
        block of ``code`` values (byte order from ``FORM:BORD``) or a list read with
        ``item(a, index)``."""
        if len(a) < 2:
            raise ScpiError(-109, a.header)
        name = a.name(0)
        if a.params[1].kind == "block":
            a.count(2)
            raw = a.block(1)
            dtype = self._dtype(code)
            if len(raw) % dtype.itemsize:
                raise ScpiError(-161, f"{len(raw)} bytes is not a whole number of {what} values")
            return name, np.frombuffer(raw, dtype=dtype).astype(np.float64)
        return name, np.array([item(a, i) for i in range(1, len(a))], dtype=np.float64)

    def _data_dac(self, a: Args) -> None:
        name, codes = self._data_values(a, "i2", "int16", Args.integer)
        if codes.size and (codes.min() < -32768 or codes.max() > 32767):
            raise ScpiError(-222, "DAC codes are -32768 .. 32767")
        full = float(SCPI.awg_dac_full_scale)
        self._store(name, np.clip(codes / full, -1.0, 1.0))

    def _data_arb(self, a: Args) -> None:
        name, values = self._data_values(a, "f4", "float32", Args.number)
        if values.size and not (np.all(np.isfinite(values)) and np.max(np.abs(values)) <= 1.0):
            raise ScpiError(-222, "values are -1 .. +1")
        self._store(name, values)

    def _set_func(self, a: Args) -> None:
        a.count(1)
        a.choice(0, {"ARB": "ARB", "ARBITRARY": "ARB"})

    def _set_func_arb(self, a: Args) -> None:
        a.count(1)
        name = a.name(0)
        if name.upper() not in self.waveforms:
            raise ScpiError(-224, f"{name[:20]!r} is not in volatile memory")
        self.selected = self.waveforms[name.upper()][0]
        self._restart_if_on()

    def _limited(self, a: Args, unit, lo: float, hi: float, default: float) -> float:
        a.count(1)
        value = a.number(0, unit, {"MINIMUM": lo, "MAXIMUM": hi, "DEFAULT": default})
        if not lo <= value <= hi:
            raise ScpiError(-222, f"{a.header} {value:g}: {lo:g} .. {hi:g}")
        return value

    def _q_limits(self, a: Args, value: float, lo: float, hi: float) -> str:
        a.count(0, 1)
        if len(a):
            return format_float(a.number(0, special={"MINIMUM": lo, "MAXIMUM": hi}))
        return format_float(value)

    def _set_srat(self, a: Args) -> None:
        self.sample_rate_hz = self._limited(a, ("SA/S", "HZ"), MIN_SAMPLE_RATE_HZ, self.limits.max_sample_rate_hz, 40e3)
        self._restart_if_on()

    def _q_srat(self, a: Args) -> str:
        return self._q_limits(a, self.sample_rate_hz, MIN_SAMPLE_RATE_HZ, self.limits.max_sample_rate_hz)

    def _vpp_max(self) -> float:
        return 2.0 * (self.limits.output_limit_v - abs(self.offset_v))

    def _set_volt(self, a: Args) -> None:
        self.vpp = self._limited(a, "V", SCPI.awg_min_vpp, self._vpp_max(), 0.1)
        self._restart_if_on()

    def _q_volt(self, a: Args) -> str:
        return self._q_limits(a, self.vpp, SCPI.awg_min_vpp, self._vpp_max())

    def _set_offs(self, a: Args) -> None:
        lim = self.limits.output_limit_v - self.vpp / 2.0
        self.offset_v = self._limited(a, "V", -lim, lim, 0.0)
        self._restart_if_on()

    def _q_offs(self, a: Args) -> str:
        lim = self.limits.output_limit_v - self.vpp / 2.0
        return self._q_limits(a, self.offset_v, -lim, lim)

    def _set_outp(self, a: Args) -> None:
        a.count(1)
        on = a.boolean(0)
        if on:
            if self.selected is None:
                raise ScpiError(-221, "no arbitrary waveform selected (FUNC:ARB <name>)")
            self._play()
            self.output_on = True
        else:
            if self.output_on:
                self.plant.stop_generation()
            self.output_on = False

    def close(self) -> None:
        """Switch the plant's drive off (server shutdown)."""
        with self.lock:
            if self.output_on:
                self.plant.stop_generation()
            self.output_on = False

