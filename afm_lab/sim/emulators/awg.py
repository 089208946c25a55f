"""A Keysight 33500B-series function / arbitrary waveform generator (33509B ... 33522B)
whose channel 1 drives the virtual AFM's cantilever.

The emulator's own reading of the 33500B Series Operating and Service Guide (SCPI
reference); nothing here is shared with the VISA backend. The commands it knows are the
rows of its ``command_table`` (``docs/emulators.md`` is generated from them).

Power-on / ``*RST`` state, as on the instrument: ``FUNC SIN``, ``FREQ 1 kHz``,
``VOLT 0.1 Vpp``, ``VOLT:OFFS 0``, ``VOLT:UNIT VPP``, ``PHAS 0``, ``OUTP:LOAD 50`` (the
*load setting* is 50 ohm!), ``OUTP OFF``, ``BURS:STAT OFF``, ``BURS:MODE TRIG``,
``BURS:NCYC 1``, ``BURS:INT:PER 10 ms``, ``TRIG:SOUR IMM``, arbitrary ``SRAT 40 kSa/s``,
``FUNC:ARB:ADV SRAT``, ``FUNC:ARB:FILT NORM``, the selected arbitrary waveform the
built-in ``EXP_RISE``, ``FORM:BORD NORM``. ``*RST`` keeps volatile arbitrary waveforms.

Output physics: the generator has a 50 ohm source; the load setting only scales the
numbers it displays (``OUTP:LOAD 50`` means "the voltage across a 50 ohm load"). The
cantilever's drive piezo is a high-impedance load, so the piezo sees the *open-circuit*
voltage: ``VOLT`` x (1 + 50 ohm / load setting), i.e. twice the set value at the
power-on 50 ohm setting and the set value with ``OUTP:LOAD INF``. Changing the load
setting rescales the displayed amplitude and offset, the output stays the same (as on
the instrument). Limits: 20 Vpp open circuit, |offset| + Vpp/2 <= 10 V open circuit,
at least 2 mVpp open circuit; a value outside them is clipped to the limit with -222
"value clipped to ... limit" (the 33500B's behaviour).

What reaches the plant (channel 1, output on): SIN, SQU, TRI, RAMP, PULS, DC, NOIS,
PRBS and ARB as sample records with phase, amplitude and offset applied, played by the
plant with linear interpolation (so ``FUNC:ARB:FILT`` does not change the drive);
bursts with ``TRIG:SOUR IMM`` repeat every ``BURS:INT:PER``; with ``BUS`` the output
idles at the offset until ``*TRG`` / ``TRIG``; with ``EXT`` it idles (nothing is
connected to the trigger input). Channel 2 of two-channel models is a full SCPI channel
that is not wired to the plant. Like the instrument, a change of waveform, rate,
amplitude or offset while the output is on restarts the output (no phase continuity).
Simplifications, stated: ``FUNC:ARB:ADV TRIG`` is accepted and remembered, the drive
still advances at ``SRAT``; overwriting the arbitrary waveform being output and
``DATA:VOL:CLE`` are refused (-221) while the output is on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from afm_lab.fgen_script import parse_script
from afm_lab.sim.emulators.errors import ScpiError
from afm_lab.sim.emulators.instrument import Args, ScpiInstrument, format_float
from afm_lab.sim.plant.fgen_player import FgenPlayer


@dataclass(frozen=True)
class AwgModel:
    """One 33500B-series model: channels, highest sine frequency (Hz), highest
    arbitrary sample rate (Sa/s), arbitrary memory per channel (samples)."""

    name: str
    channels: int
    max_freq_hz: float
    max_srate_hz: float
    memory_samples: int = 1_000_000


#: The 33500B series (standard memory: 1 MSa per channel).
MODELS = {m.name: m for m in (
    AwgModel("33509B", 1, 20e6, 160e6), AwgModel("33510B", 2, 20e6, 160e6),
    AwgModel("33511B", 1, 20e6, 160e6), AwgModel("33512B", 2, 20e6, 160e6),
    AwgModel("33519B", 1, 30e6, 250e6), AwgModel("33520B", 2, 30e6, 250e6),
    AwgModel("33521B", 1, 30e6, 250e6), AwgModel("33522B", 2, 30e6, 250e6),
)}
DEFAULT_MODEL = "33522B"

#: Source impedance of the output, ohms.
SOURCE_OHMS = 50.0
#: Open-circuit output limits (high-impedance load): Vpp, peak, smallest Vpp.
OPEN_MAX_VPP = 20.0
OPEN_MAX_PEAK_V = 10.0
OPEN_MIN_VPP = 0.002
#: Load settings, ohms; INF answers 9.9E37.
LOAD_MIN_OHMS, LOAD_MAX_OHMS = 1.0, 10e3
INFINITY = 9.9e37
MIN_SRATE_HZ = 1e-6
MIN_FREQ_HZ = 1e-6
#: Highest frequency of ramp / triangle waveforms, Hz.
MAX_RAMP_FREQ_HZ = 200e3
MIN_ARB_SAMPLES = 8
MAX_NAME_CHARS = 12
MAX_ARB_WAVEFORMS = 32
#: DAC code of +1.0 in ``DATA:ARB:DAC`` (codes -32768 .. 32767).
DAC_FULL_SCALE = 32767
ERROR_QUEUE_DEPTH = 20
#: Samples per period of the synthesized standard waveforms (linear interpolation in
#: the plant: 256 points keep a sine within 1e-4 of its amplitude).
_PERIOD_SAMPLES = 256
_NOISE_SAMPLES = 8192
_NOISE_RATE_HZ = 200e3
_BUILTIN = "INT:\\BUILTIN\\EXP_RISE.ARB"
FUNCTIONS = {"SIN": "SIN", "SINUSOID": "SIN", "SQU": "SQU", "SQUARE": "SQU", "TRI": "TRI",
             "TRIANGLE": "TRI", "RAMP": "RAMP", "PULS": "PULS", "PULSE": "PULS", "PRBS": "PRBS",
             "NOIS": "NOIS", "NOISE": "NOIS", "ARB": "ARB", "ARBITRARY": "ARB", "DC": "DC"}
#: Peak-to-peak / RMS of each function (VOLT:UNIT VRMS and DBM).
_CREST_PP_PER_RMS = {"SIN": 2 * math.sqrt(2), "SQU": 2.0, "TRI": 2 * math.sqrt(3), "RAMP": 2 * math.sqrt(3),
                     "PULS": 2.0, "PRBS": 2.0, "NOIS": 2 * 3.0, "ARB": 2 * math.sqrt(2), "DC": 2.0}
_BYTE_ORDER = {"NORM": "NORM", "NORMAL": "NORM", "SWAP": "SWAP", "SWAPPED": "SWAP"}
_IDLE = "idle"
_BURST = "burst"
_LOOP = "loop"
#: Longest burst record the simulator synthesizes, samples.
_MAX_BURST_SAMPLES = 1 << 22
_BUS_ENDLESS_SCRIPT = parse_script(
    f"script endless\nrepeat until scriptTrigger0\ngenerate {_IDLE}\nend repeat\nrepeat forever\n"
    f"generate {_BURST}\nend repeat\nend script")
_LOOP_SCRIPT = parse_script(f"script play\nrepeat forever\ngenerate {_LOOP}\nend repeat\nend script")
_BUS_BURST_SCRIPT = parse_script(
    f"script bus\nrepeat forever\nrepeat until scriptTrigger0\ngenerate {_IDLE}\nend repeat\n"
    f"generate {_BURST}\nend repeat\nend script")


def valid_waveform_name(name: str) -> bool:
    """33500B arbitrary names: a letter, then letters, digits or '_', at most 12."""
    return (0 < len(name) <= MAX_NAME_CHARS and name[0].isascii() and name[0].isalpha()
            and all(c.isascii() and (c.isalnum() or c == "_") for c in name))


def _exp_rise() -> np.ndarray:
    x = np.linspace(0.0, 1.0, 1000)
    y = 1.0 - np.exp(-5.0 * x)
    return 2.0 * y / y[-1] - 1.0


@dataclass
class _Channel:
    """One output channel's settings; voltages are open-circuit values (what a
    high-impedance load sees)."""

    func: str = "SIN"
    freq_hz: float = 1e3
    phase_deg: float = 0.0
    vpp_open: float = 0.2
    offset_open: float = 0.0
    unit: str = "VPP"
    load_ohms: float = 50.0
    output: bool = False
    burst: bool = False
    burst_mode: str = "TRIG"
    burst_ncycles: float = 1.0
    burst_period_s: float = 0.01
    burst_phase_deg: float = 0.0
    trig_source: str = "IMM"
    trig_delay_s: float = 0.0
    srate_hz: float = 40e3
    arb_adv: str = "SRAT"
    arb_filt: str = "NORM"
    arb: str = _BUILTIN
    square_dcyc: float = 50.0
    ramp_symm: float = 100.0
    pulse_width_s: float = 100e-6
    waveforms: dict = field(default_factory=dict)  # upper name -> (name, samples)

    def factor(self) -> float:
        """Open-circuit volts per displayed volt at this load setting."""
        return 1.0 if self.load_ohms >= INFINITY else 1.0 + SOURCE_OHMS / self.load_ohms


class Awg33500(ScpiInstrument):
    """The simulated 33500B; ``plant`` is the ``VirtualAFM`` channel 1 drives;
    ``model`` one of ``MODELS``."""

    manufacturer = "Keysight Technologies"
    firmware = "4.00-1.19-2.00-58-00"

    def __init__(self, plant, model: str = DEFAULT_MODEL) -> None:
        if model not in MODELS:
            raise ValueError(f"AWG model {model!r}: one of {sorted(MODELS)}")
        self.plant = plant
        self.spec = MODELS[model]
        self.model = model
        self.serial = f"SIM{model}"
        self.channels = {n: _Channel() for n in range(1, self.spec.channels + 1)}
        self.byte_order = "NORM"
        self._playing = False
        super().__init__(ERROR_QUEUE_DEPTH)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        if self._playing:
            self.plant.stop_generation()
            self._playing = False
        for n, ch in self.channels.items():
            self.channels[n] = _Channel(waveforms=ch.waveforms)
        self.byte_order = "NORM"
        self.display_text = ""

    def _ch(self, a: Args, node: int = 0) -> _Channel:
        n = a.suffixes[node] if a.suffixes and a.suffixes[node] is not None else 1
        return self.channels[n]

    def _is_drive(self, ch: _Channel) -> bool:
        return ch is self.channels[1]

    def memory_used(self, ch: _Channel) -> int:
        return sum(len(s) for _, s in ch.waveforms.values())

    def _arb_samples(self, ch: _Channel) -> np.ndarray:
        if ch.arb == _BUILTIN:
            return _exp_rise()
        return ch.waveforms[ch.arb.upper()][1]

    def _period(self, ch: _Channel, n: int) -> np.ndarray:
        """One period of the standard function, n points, -1..1, phase applied."""
        x = (np.arange(n) / n + ch.phase_deg / 360.0) % 1.0
        f = ch.func
        if f == "SIN":
            return np.sin(2 * np.pi * x)
        if f == "SQU":
            return np.where(x < ch.square_dcyc / 100.0, 1.0, -1.0)
        if f in ("TRI", "RAMP"):
            s = 0.5 if f == "TRI" else ch.ramp_symm / 100.0
            up = np.where(s > 0, x / max(s, 1e-12), 0.0)
            down = np.where(s < 1, (1 - x) / max(1 - s, 1e-12), 0.0)
            return 2.0 * np.where(x < s, up, down) - 1.0
        if f == "PULS":
            return np.where(x < ch.pulse_width_s * ch.freq_hz, 1.0, -1.0)
        raise AssertionError(f)

    def _record(self, ch: _Channel) -> tuple[dict, float, float, object]:
        """(waveforms for the player, sample rate, gain, script) of the output."""
        peak = ch.vpp_open / 2.0
        if ch.func == "DC":
            return {_LOOP: np.ones(16)}, 1e3, ch.offset_open or 1e-12, _LOOP_SCRIPT
        if ch.func in ("NOIS", "PRBS"):
            rng = np.random.default_rng(0)  # seeded: the same "noise" every time
            if ch.func == "NOIS":
                base = np.clip(rng.standard_normal(_NOISE_SAMPLES) / 3.0, -1.0, 1.0)
            else:
                base = rng.integers(0, 2, _NOISE_SAMPLES) * 2.0 - 1.0
            fs = _NOISE_RATE_HZ
        elif ch.func == "ARB":
            base, fs = self._arb_samples(ch), ch.srate_hz
        else:
            base, fs = self._period(ch, _PERIOD_SAMPLES), ch.freq_hz * _PERIOD_SAMPLES
        shift = ch.offset_open / peak
        idle = np.full(16, shift)
        if not ch.burst or (ch.burst_ncycles >= INFINITY and ch.trig_source == "IMM"):
            return {_LOOP: base + shift}, fs, peak, _LOOP_SCRIPT
        if ch.burst_ncycles >= INFINITY:  # triggered once, then endless
            script = _BUS_ENDLESS_SCRIPT if ch.trig_source == "BUS" else _LOOP_SCRIPT
            waves = {_IDLE: idle, _BURST: base + shift} if ch.trig_source == "BUS" else {_LOOP: idle}
            return waves, fs, peak, script
        cycles = ch.burst_ncycles
        if ch.func not in ("ARB", "NOIS", "PRBS") and cycles * len(base) > _MAX_BURST_SAMPLES:
            per = max(16, int(_MAX_BURST_SAMPLES // cycles))  # fewer points per period for long bursts
            base, fs = self._period(ch, per), ch.freq_hz * per
        n_burst = int(round(len(base) * cycles))
        if n_burst > _MAX_BURST_SAMPLES:
            raise ScpiError(-221, f"the simulator plays bursts of at most "
                            f"{_MAX_BURST_SAMPLES} samples")
        reps = int(math.ceil(n_burst / len(base)))
        burst = np.tile(base, reps)[:n_burst] + shift
        if ch.trig_source == "IMM":
            n_period = max(int(round(ch.burst_period_s * fs)), n_burst + 1)
            if n_period > _MAX_BURST_SAMPLES:
                raise ScpiError(-221, f"the simulator plays burst periods of at most "
                                f"{_MAX_BURST_SAMPLES} samples ({_MAX_BURST_SAMPLES / fs:g} s here)")
            rec = np.concatenate([burst, np.full(n_period - n_burst, shift)])
            return {_LOOP: rec}, fs, peak, _LOOP_SCRIPT
        if ch.trig_source == "BUS":
            return {_IDLE: idle, _BURST: burst}, fs, peak, _BUS_BURST_SCRIPT
        return {_LOOP: idle}, fs, peak, _LOOP_SCRIPT  # EXT / TIM: nothing triggers it here

    def _play(self) -> None:
        ch = self.channels[1]
        waves, fs, gain, script = self._record(ch)
        self.plant.start_generation(FgenPlayer(script, waves), fs, gain)
        self._playing = True

    def _changed(self, ch: _Channel) -> None:
        """A setting of ``ch`` changed: restart the drive if it is on."""
        if self._is_drive(ch) and ch.output:
            self._play()

    # ------------------------------------------------------------------ helpers
    def _clip(self, a: Args, value: float, lo: float, hi: float) -> float:
        """``value`` clipped to [lo, hi]; -222 ("value clipped") when it was outside."""
        if value > hi:
            self.push_error(-222, f"value clipped to upper limit ({a.header})")
            return hi
        if value < lo:
            self.push_error(-222, f"value clipped to lower limit ({a.header})")
            return lo
        return value

    def _number(self, a: Args, unit, lo: float, hi: float, default: float) -> float:
        a.count(1)
        return self._clip(a, a.number(0, unit, {"MINIMUM": lo, "MAXIMUM": hi, "DEFAULT": default}), lo, hi)

    def _q_number(self, a: Args, value: float, lo: float, hi: float, default: float | None = None) -> str:
        a.count(0, 1)
        if len(a):
            special = {"MINIMUM": lo, "MAXIMUM": hi}
            if default is not None:
                special["DEFAULT"] = default
            p = a.params[0]
            if p.kind != "char" or not any(p.value in (k, k[:3]) for k in special):
                raise ScpiError(-224, f"{a.header}: MIN|MAX|DEF")
            return format_float(a.number(0, special=special))
        return format_float(value)

    def _max_freq(self, ch: _Channel) -> float:
        if ch.func in ("TRI", "RAMP"):
            return MAX_RAMP_FREQ_HZ
        return self.spec.max_freq_hz

    # amplitude in the unit of VOLT:UNIT <-> displayed Vpp
    def _to_vpp(self, ch: _Channel, value: float, a: Args) -> float:
        if ch.unit == "VPP":
            return value
        crest = _CREST_PP_PER_RMS[ch.func]
        if ch.unit == "VRMS":
            return value * crest
        if ch.load_ohms >= INFINITY:
            raise ScpiError(-221, "dBm is not available with OUTP:LOAD INF")
        return math.sqrt(ch.load_ohms * 1e-3 * 10 ** (value / 10.0)) * crest

    def _from_vpp(self, ch: _Channel, vpp: float) -> float:
        if ch.unit == "VPP":
            return vpp
        crest = _CREST_PP_PER_RMS[ch.func]
        if ch.unit == "VRMS":
            return vpp / crest
        return 10 * math.log10((vpp / crest) ** 2 / ch.load_ohms / 1e-3)

    def _amp_limits_open(self, ch: _Channel) -> tuple[float, float]:
        return OPEN_MIN_VPP, min(OPEN_MAX_VPP, 2.0 * (OPEN_MAX_PEAK_V - abs(ch.offset_open)))

    # ------------------------------------------------------------------ commands
    def _register(self) -> None:
        chans = ",".join(str(n) for n in range(1, self.spec.channels + 1))
        src = f"[SOURce{{{chans}}}]"
        add = self.add
        add("FORMat:BORDer", self._set_bord, lambda a: self._no_args(a) or self.byte_order,
            "byte order of binary blocks: NORMal (big-endian, default) | SWAPped")
        add(f"{src}:FUNCtion[:SHAPe]", self._set_func, lambda a: self._no_args(a) or self._ch(a).func,
            "SIN | SQU | TRI | RAMP | PULS | PRBS | NOIS | ARB | DC (default SIN)")
        add(f"{src}:FREQuency[:CW]", self._set_freq,
            lambda a: self._q_number(a, self._ch(a).freq_hz, MIN_FREQ_HZ, self._max_freq(self._ch(a)), 1e3),
            "frequency, Hz (1 uHz .. model maximum; ramp/triangle 200 kHz; default 1 kHz); clipped")
        add(f"{src}:PHASe[:ADJust]", self._set_phase,
            lambda a: self._q_number(a, self._ch(a).phase_deg, -360.0, 360.0, 0.0),
            "phase, degrees (-360 .. 360; default 0)")
        add(f"{src}:PHASe:SYNChronize", lambda a: self._no_args(a), None, "synchronize the channels' phase")
        add(f"{src}:VOLTage[:LEVel][:IMMediate][:AMPLitude]", self._set_volt, self._q_volt,
            "amplitude in VOLT:UNIT at the load setting (default 0.1 Vpp); clipped")
        add(f"{src}:VOLTage:UNIT", self._set_unit, lambda a: self._no_args(a) or self._ch(a).unit,
            "VPP | VRMS | DBM (default VPP; DBM needs a finite load)")
        add(f"{src}:VOLTage[:LEVel][:IMMediate]:OFFSet", self._set_offs, self._q_offs,
            "DC offset, V at the load setting (default 0); clipped")
        add(f"{src}:VOLTage[:LEVel][:IMMediate]:HIGH", self._set_high, self._q_high,
            "high level, V (sets amplitude and offset)")
        add(f"{src}:VOLTage[:LEVel][:IMMediate]:LOW", self._set_low, self._q_low,
            "low level, V (sets amplitude and offset)")
        add(f"{src}:FUNCtion:SQUare:DCYCle", self._set_dcyc,
            lambda a: self._q_number(a, self._ch(a).square_dcyc, 0.01, 99.99, 50.0), "square duty cycle, %")
        add(f"{src}:FUNCtion:RAMP:SYMMetry", self._set_symm,
            lambda a: self._q_number(a, self._ch(a).ramp_symm, 0.0, 100.0, 100.0), "ramp symmetry, %")
        add(f"{src}:FUNCtion:PULSe:WIDTh", self._set_pwidth,
            lambda a: self._q_number(a, self._ch(a).pulse_width_s, 16e-9, 1e6, 100e-6), "pulse width, s")
        add(f"{src}:FUNCtion:ARBitrary:SRATe", self._set_srat,
            lambda a: self._q_number(a, self._ch(a).srate_hz, MIN_SRATE_HZ, self.spec.max_srate_hz, 40e3),
            "arbitrary sample rate, Sa/s (1 uSa/s .. model maximum; default 40 kSa/s); clipped")
        add(f"{src}:FUNCtion:ARBitrary:ADVance", self._set_adv, lambda a: self._no_args(a) or self._ch(a).arb_adv,
            "TRIGger | SRATe (default SRAT; the simulator always advances at SRAT)")
        add(f"{src}:FUNCtion:ARBitrary:FILTer", self._set_filt, lambda a: self._no_args(a) or self._ch(a).arb_filt,
            "NORMal | STEP | OFF (default NORM)")
        add(f"{src}:FUNCtion:ARBitrary:POINts", None, lambda a: self._no_args(a) or
            str(len(self._arb_samples(self._ch(a)))), "points of the selected arbitrary waveform")
        add(f"{src}:FUNCtion:ARBitrary", self._set_func_arb, lambda a: self._no_args(a) or f'"{self._ch(a).arb}"',
            "select an arbitrary waveform by name (default the built-in EXP_RISE)")
        add(f"{src}:DATA:ARBitrary:DAC", self._data_dac, None,
            "store <name>,<int16 block | DAC codes -32768..32767>, up to the memory")
        add(f"{src}:DATA:ARBitrary", self._data_arb, None,
            "store <name>,<float32 block | values -1..+1>, up to the memory")
        add(f"{src}:DATA:VOLatile:CLEar", self._clear, None, "clear the channel's volatile waveforms")
        add(f"{src}:DATA:VOLatile:CATalog", None, self._catalog, "names in volatile memory")
        add(f"{src}:DATA:VOLatile:FREE", None, lambda a: self._no_args(a) or
            str(self.spec.memory_samples - self.memory_used(self._ch(a))), "free points of volatile memory")
        add(f"{src}:BURSt:STATe", self._set_burst, lambda a: self._no_args(a) or str(int(self._ch(a).burst)),
            "burst mode ON|OFF (default OFF)")
        add(f"{src}:BURSt:MODE", self._set_burst_mode, lambda a: self._no_args(a) or self._ch(a).burst_mode,
            "TRIGgered | GATed (default TRIG)")
        add(f"{src}:BURSt:NCYCles", self._set_ncyc, self._q_ncyc, "cycles per burst, 1 .. 1e8 | INFinity")
        add(f"{src}:BURSt:INTernal:PERiod", self._set_bper,
            lambda a: self._q_number(a, self._ch(a).burst_period_s, 1e-6, 8000.0, 0.01),
            "burst period with TRIG:SOUR IMM, s (default 10 ms)")
        add(f"{src}:BURSt:PHASe", self._set_bphase,
            lambda a: self._q_number(a, self._ch(a).burst_phase_deg, -360.0, 360.0, 0.0), "burst start phase, deg")
        add("TRIGger{%s}:SOURce" % chans, self._set_trig_source, lambda a: self._no_args(a) or
            self._ch(a).trig_source, "IMMediate | EXTernal | TIMer | BUS (default IMM)")
        add("TRIGger{%s}:DELay" % chans, self._set_trig_delay,
            lambda a: self._q_number(a, self._ch(a).trig_delay_s, 0.0, 1000.0, 0.0), "trigger delay, s")
        add("TRIGger{%s}[:IMMediate]" % chans, self._trigger, None, "a trigger now (any source)")
        add("*TRG", lambda a: self._no_args(a) or self._bus_trigger(), None, "bus trigger (TRIG:SOUR BUS)")
        add("OUTPut{%s}[:STATe]" % chans, self._set_outp, lambda a: self._no_args(a) or
            str(int(self._ch(a).output)), "output ON|OFF (default OFF)")
        add("OUTPut{%s}:LOAD" % chans, self._set_load, self._q_load,
            "load setting, ohms 1 .. 10k | INFinity (default 50)")
        add("OUTPut:TRIGger[:STATe]", lambda a: a.count(1) or a.boolean(0) and None, lambda a: "0",
            "trigger output ON|OFF (accepted)")
        add("DISPlay:TEXT", self._set_text, lambda a: self._no_args(a) or f'"{self.display_text}"',
            "front-panel text")
        add("DISPlay:TEXT:CLEar", lambda a: self._no_args(a) or setattr(self, "display_text", ""), None,
            "clear the front-panel text")
        add("SYSTem:BEEPer[:IMMediate]", lambda a: self._no_args(a), None, "beep")

    # -- handlers
    def _set_bord(self, a: Args) -> None:
        a.count(1)
        self.byte_order = a.choice(0, _BYTE_ORDER)

    def _set_func(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        ch.func = a.choice(0, FUNCTIONS)
        if ch.freq_hz > self._max_freq(ch):
            ch.freq_hz = self._max_freq(ch)
            self.push_error(-221, "frequency reduced for the function")
        self._changed(ch)

    def _set_freq(self, a: Args) -> None:
        ch = self._ch(a)
        ch.freq_hz = self._number(a, "HZ", MIN_FREQ_HZ, self._max_freq(ch), 1e3)
        self._changed(ch)

    def _set_phase(self, a: Args) -> None:
        ch = self._ch(a)
        ch.phase_deg = self._number(a, "", -360.0, 360.0, 0.0)
        self._changed(ch)

    def _set_unit(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        unit = a.choice(0, {"VPP": "VPP", "VRMS": "VRMS", "DBM": "DBM"})
        if unit == "DBM" and ch.load_ohms >= INFINITY:
            raise ScpiError(-221, "dBm is not available with OUTP:LOAD INF")
        ch.unit = unit

    def _set_volt(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        k = ch.factor()
        lo, hi = (v / k for v in self._amp_limits_open(ch))
        p = a.params[0]
        if p.kind == "char":
            vpp = a.number(0, special={"MINIMUM": lo, "MAXIMUM": hi, "DEFAULT": 0.1})
        else:
            vpp = self._to_vpp(ch, a.number(0, "V"), a)
        ch.vpp_open = self._clip(a, vpp, lo, hi) * k
        self._changed(ch)

    def _q_volt(self, a: Args) -> str:
        ch = self._ch(a)
        k = ch.factor()
        lo, hi = (self._from_vpp(ch, v / k) for v in self._amp_limits_open(ch))
        return self._q_number(a, self._from_vpp(ch, ch.vpp_open / k), lo, hi)

    def _offs_limit(self, ch: _Channel) -> float:
        return max(0.0, OPEN_MAX_PEAK_V - ch.vpp_open / 2.0) / ch.factor()

    def _set_offs(self, a: Args) -> None:
        ch = self._ch(a)
        lim = self._offs_limit(ch)
        ch.offset_open = self._number(a, "V", -lim, lim, 0.0) * ch.factor()
        self._changed(ch)

    def _q_offs(self, a: Args) -> str:
        ch = self._ch(a)
        lim = self._offs_limit(ch)
        return self._q_number(a, ch.offset_open / ch.factor(), -lim, lim)

    def _levels(self, ch: _Channel) -> tuple[float, float]:
        k = ch.factor()
        return (ch.offset_open + ch.vpp_open / 2) / k, (ch.offset_open - ch.vpp_open / 2) / k

    def _set_levels(self, a: Args, high: float, low: float) -> None:
        ch = self._ch(a)
        k = ch.factor()
        if high - low < OPEN_MIN_VPP / k:
            raise ScpiError(-221, "high level must be above low level")
        lim = OPEN_MAX_PEAK_V / k
        high, low = self._clip(a, high, -lim, lim), self._clip(a, low, -lim, lim)
        ch.vpp_open, ch.offset_open = (high - low) * k, (high + low) / 2 * k
        self._changed(ch)

    def _set_high(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        lim = OPEN_MAX_PEAK_V / ch.factor()
        self._set_levels(a, a.number(0, "V", {"MINIMUM": -lim, "MAXIMUM": lim}), self._levels(ch)[1])

    def _set_low(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        lim = OPEN_MAX_PEAK_V / ch.factor()
        self._set_levels(a, self._levels(ch)[0], a.number(0, "V", {"MINIMUM": -lim, "MAXIMUM": lim}))

    def _q_high(self, a: Args) -> str:
        ch = self._ch(a)
        lim = OPEN_MAX_PEAK_V / ch.factor()
        return self._q_number(a, self._levels(ch)[0], -lim, lim)

    def _q_low(self, a: Args) -> str:
        ch = self._ch(a)
        lim = OPEN_MAX_PEAK_V / ch.factor()
        return self._q_number(a, self._levels(ch)[1], -lim, lim)

    def _set_dcyc(self, a: Args) -> None:
        ch = self._ch(a)
        ch.square_dcyc = self._number(a, "", 0.01, 99.99, 50.0)
        self._changed(ch)

    def _set_symm(self, a: Args) -> None:
        ch = self._ch(a)
        ch.ramp_symm = self._number(a, "", 0.0, 100.0, 100.0)
        self._changed(ch)

    def _set_pwidth(self, a: Args) -> None:
        ch = self._ch(a)
        ch.pulse_width_s = self._number(a, "S", 16e-9, 1e6, 100e-6)
        self._changed(ch)

    def _set_srat(self, a: Args) -> None:
        ch = self._ch(a)
        ch.srate_hz = self._number(a, ("SA/S", "HZ"), MIN_SRATE_HZ, self.spec.max_srate_hz, 40e3)
        self._changed(ch)

    def _set_adv(self, a: Args) -> None:
        a.count(1)
        self._ch(a).arb_adv = a.choice(0, {"TRIG": "TRIG", "TRIGGER": "TRIG", "SRAT": "SRAT", "SRATE": "SRAT"})

    def _set_filt(self, a: Args) -> None:
        a.count(1)
        self._ch(a).arb_filt = a.choice(0, {"NORM": "NORM", "NORMAL": "NORM", "STEP": "STEP", "OFF": "OFF"})

    def _set_func_arb(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        name = a.name(0)
        if name.upper() in (_BUILTIN.upper(), "EXP_RISE"):
            ch.arb = _BUILTIN
        elif name.upper() in ch.waveforms:
            ch.arb = ch.waveforms[name.upper()][0]
        else:
            raise ScpiError(-224, f"{name[:20]!r} is not in volatile memory")
        if ch.func == "ARB":
            self._changed(ch)

    def _clear(self, a: Args) -> None:
        a.count(0)
        ch = self._ch(a)
        if ch.output and ch.func == "ARB" and ch.arb != _BUILTIN:
            raise ScpiError(-221, "turn the output off before clearing waveform memory")
        ch.waveforms.clear()
        ch.arb = _BUILTIN

    def _catalog(self, a: Args) -> str:
        a.count(0)
        ch = self._ch(a)
        return ",".join(f'"{name}"' for name, _ in ch.waveforms.values()) or '""'

    def _store(self, ch: _Channel, name: str, samples: np.ndarray) -> None:
        if not valid_waveform_name(name):
            raise ScpiError(-224, f"waveform name {name[:20]!r}: a letter, then letters, digits, _; "
                            f"at most {MAX_NAME_CHARS}")
        n = int(samples.size)
        if n < MIN_ARB_SAMPLES:
            raise ScpiError(-222, f"{n} points; at least {MIN_ARB_SAMPLES}")
        key = name.upper()
        used = self.memory_used(ch) - (len(ch.waveforms[key][1]) if key in ch.waveforms else 0)
        if used + n > self.spec.memory_samples:
            raise ScpiError(-223, f"{n} points, {self.spec.memory_samples - used} free")
        if key not in ch.waveforms and len(ch.waveforms) >= MAX_ARB_WAVEFORMS:
            raise ScpiError(-223, f"at most {MAX_ARB_WAVEFORMS} waveforms in volatile memory")
        if ch.output and ch.func == "ARB" and key == ch.arb.upper():
            raise ScpiError(-221, f"{name} is being output")
        samples = np.ascontiguousarray(samples, dtype=np.float64)
        samples.setflags(write=False)
        ch.waveforms[key] = (name, samples)

    def _values(self, a: Args, code: str, what: str, integer: bool) -> tuple[str, np.ndarray]:
        """(name, values) of ``DATA:ARB[:DAC] <name>,<block | list>``."""
        if len(a) < 2:
            raise ScpiError(-109, a.header)
        name = a.name(0)
        if a.params[1].kind == "block":
            a.count(2)
            raw = a.block(1)
            dtype = np.dtype((">" if self.byte_order == "NORM" else "<") + code)
            if len(raw) % dtype.itemsize:
                raise ScpiError(-161, f"{len(raw)} bytes is not a whole number of {what} values")
            return name, np.frombuffer(raw, dtype=dtype).astype(np.float64)
        parts = []
        for p in a.params[1:]:
            if p.kind == "numlist":
                parts.append(p.value)
            elif p.kind == "num" and not p.unit:
                parts.append(np.array([p.value]))
            else:
                raise ScpiError(-104, f"{a.header}: numbers expected")
        values = np.concatenate(parts)
        if not np.all(np.isfinite(values)):
            raise ScpiError(-120, f"{a.header}: numbers must be finite")
        if integer and np.any(values != np.floor(values)):
            raise ScpiError(-104, f"{a.header}: whole DAC codes expected")
        return name, values

    def _data_dac(self, a: Args) -> None:
        name, codes = self._values(a, "i2", "int16", True)
        if a.params[1].kind != "block" and codes.size and (codes.min() < -32768 or codes.max() > 32767):
            raise ScpiError(-222, "DAC codes are -32768 .. 32767")
        samples = codes * (1.0 / DAC_FULL_SCALE)
        np.maximum(samples, -1.0, out=samples)  # -32768 is -1 too
        self._store(self._ch(a), name, samples)

    def _data_arb(self, a: Args) -> None:
        name, values = self._values(a, "f4", "float32", False)
        if values.size and not (np.all(np.isfinite(values)) and np.max(np.abs(values)) <= 1.0):
            raise ScpiError(-222, "values are -1 .. +1")
        self._store(self._ch(a), name, values)

    def _set_burst(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        on = a.boolean(0)
        if on and ch.func in ("NOIS", "DC", "PRBS"):
            raise ScpiError(-221, f"burst is not available for {ch.func}")
        ch.burst = on
        self._changed(ch)

    def _set_burst_mode(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        ch.burst_mode = a.choice(0, {"TRIG": "TRIG", "TRIGGERED": "TRIG", "GAT": "GAT", "GATED": "GAT"})
        self._changed(ch)

    def _set_ncyc(self, a: Args) -> None:
        ch = self._ch(a)
        a.count(1)
        value = a.number(0, special={"MINIMUM": 1, "MAXIMUM": 1e8, "DEFAULT": 1, "INFINITY": INFINITY})
        ch.burst_ncycles = INFINITY if value >= INFINITY else float(round(self._clip(a, value, 1.0, 1e8)))
        self._changed(ch)

    def _q_ncyc(self, a: Args) -> str:
        ch = self._ch(a)
        return self._q_number(a, ch.burst_ncycles, 1.0, 1e8)

    def _set_bper(self, a: Args) -> None:
        ch = self._ch(a)
        ch.burst_period_s = self._number(a, "S", 1e-6, 8000.0, 0.01)
        self._changed(ch)

    def _set_bphase(self, a: Args) -> None:
        ch = self._ch(a)
        ch.burst_phase_deg = self._number(a, "", -360.0, 360.0, 0.0)

    def _set_trig_source(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        ch.trig_source = a.choice(0, {"IMM": "IMM", "IMMEDIATE": "IMM", "EXT": "EXT", "EXTERNAL": "EXT",
                                      "TIM": "TIM", "TIMER": "TIM", "BUS": "BUS"})
        if ch.burst:
            self._changed(ch)

    def _set_trig_delay(self, a: Args) -> None:
        self._ch(a).trig_delay_s = self._number(a, "S", 0.0, 1000.0, 0.0)

    def _fire(self, ch: _Channel) -> None:
        if self._is_drive(ch) and ch.output and ch.burst and ch.trig_source == "BUS":
            self.plant.send_trigger(0)

    def _trigger(self, a: Args) -> None:
        a.count(0)
        self._fire(self._ch(a))

    def _bus_trigger(self) -> None:
        for ch in self.channels.values():
            if ch.trig_source == "BUS":
                self._fire(ch)

    def _set_outp(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        on = a.boolean(0)
        ch.output = on
        if self._is_drive(ch):
            if on:
                self._play()
            elif self._playing:
                self.plant.stop_generation()
                self._playing = False

    def _set_load(self, a: Args) -> None:
        a.count(1)
        ch = self._ch(a)
        value = a.number(0, special={"MINIMUM": LOAD_MIN_OHMS, "MAXIMUM": LOAD_MAX_OHMS, "DEFAULT": 50.0,
                                     "INFINITY": INFINITY})
        if value >= INFINITY:
            if ch.unit == "DBM":
                ch.unit = "VPP"  # dBm needs a resistance; the instrument falls back to Vpp
            ch.load_ohms = INFINITY
        else:
            ch.load_ohms = self._clip(a, value, LOAD_MIN_OHMS, LOAD_MAX_OHMS)
        # The output stays the same: only the displayed numbers change.

    def _q_load(self, a: Args) -> str:
        ch = self._ch(a)
        return self._q_number(a, ch.load_ohms, LOAD_MIN_OHMS, LOAD_MAX_OHMS, 50.0)

    def _set_text(self, a: Args) -> None:
        a.count(1)
        self.display_text = a.name(0)[:40]

    def close(self) -> None:
        """Switch the plant's drive off (server shutdown)."""
        with self.lock:
            if self._playing:
                self.plant.stop_generation()
                self._playing = False
            self.channels[1].output = False
