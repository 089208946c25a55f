"""Simulated arbitrary waveform generator (NI PXI-5421 rules) feeding the virtual AFM.

Rules enforced, each raising ``LimitExceeded`` BEFORE any state changes:
samples outside [-1, 1] or not finite; a length off the waveform quantum or below the
minimum; the sum of stored waveforms above the memory; overwriting or deleting the
waveform being generated (or deleting one the running script uses); a script that
generates a waveform not written; configuring while running; a sample rate outside
(0, max]; a gain outside (0, output limit]. Script text that does not parse raises
``ScriptSyntaxError`` (an ``InputError``) with the line number.

Burst semantics come from ``afm_lab.sim.plant.fgen_player``: a software script trigger takes
effect at the end of the current record, so switching is phase continuous.
"""

from __future__ import annotations

import numpy as np

from afm_lab.config.limits import FGEN_5421, FgenLimits
from afm_lab.errors import LimitExceeded, NotConnected
from afm_lab.fgen_script import SCRIPT_TRIGGER_COUNT, Script, parse_scripts, waveform_names
from afm_lab.instruments.backend_options import check_options, check_resource, require_plant
from afm_lab.instruments.base import Closing, GeneratorCapabilities, Playback
from afm_lab.instruments.waveform_rules import WaveformRules, check_rate_and_gain, script_to_initiate
from afm_lab.sim.plant.fgen_player import FgenPlayer

#: Waveforms the simulated card stores at once.
MAX_WAVEFORMS = 64


class _WaveTable(dict):
    """name -> samples, keyed case-insensitively (names are case-insensitive on the card)."""

    def __getitem__(self, name: str) -> np.ndarray:
        return dict.__getitem__(self, name.lower())

    def __contains__(self, name) -> bool:
        return isinstance(name, str) and dict.__contains__(self, name.lower())


class SimFgen(Closing):
    """``WaveformGenerator`` backed by a ``VirtualAFM`` plant."""

    capabilities = GeneratorCapabilities(
        scripting=True,
        phase_continuous_switching=True,
        script_triggers=SCRIPT_TRIGGER_COUNT,
        max_waveforms=MAX_WAVEFORMS,
        notes="simulated PXI-5421 (virtual AFM)",
    )

    def __init__(self, resource: str = "sim-fgen", options: dict | None = None, *, clock=None, plant=None,
                 limits: FgenLimits = FGEN_5421) -> None:
        """``plant``: the ``VirtualAFM`` (required; its clock is the one used, ``clock`` is
        accepted for the one constructor shape). ``options``: ``memory_samples`` (a
        smaller card memory, samples; default the card's). Raises InputError for a
        missing plant or an unknown option."""
        opts = check_options(options, {"memory_samples": None}, "SimFgen")
        self.resource = check_resource(resource, "SimFgen")
        self.plant = require_plant(plant, "SimFgen")
        memory_samples = opts["memory_samples"]
        self._limits = limits
        self._rules = WaveformRules.from_limits(limits, memory_samples, max_waveforms=MAX_WAVEFORMS)
        self._memory = self._rules.memory_samples
        self._fs = limits.max_sample_rate_hz
        self._gain_v = 1.0
        self._waveforms = _WaveTable()  # lower-case name -> samples
        self._names: dict[str, str] = {}  # lower-case name -> name as written
        self._info: dict[str, dict] = {}  # lower-case name -> what its writer said it holds
        self._scripts: dict[str, Script] = {}
        self._last_script: str | None = None  # initiate(None) starts it
        self._running_script: Script | None = None
        self._open = True
        self.plant.attach()  # keeps the plant's pacer running while open (wall clock)

    # ------------------------------------------------------------------ limits
    def max_sample_rate_hz(self) -> float:
        self._check_open()
        return self._limits.max_sample_rate_hz

    def memory_samples(self) -> int:
        self._check_open()
        return self._memory

    def waveform_quantum_samples(self) -> int:
        self._check_open()
        return self._limits.waveform_quantum_samples

    def min_waveform_samples(self) -> int:
        self._check_open()
        return self._limits.min_waveform_samples

    def output_limit_v(self) -> float:
        self._check_open()
        return self._limits.output_limit_v

    def memory_used_samples(self) -> int:
        """Samples taken by the stored waveforms."""
        self._check_open()
        return sum(len(w) for w in self._waveforms.values())

    # ------------------------------------------------------------------ helpers
    def _check_open(self) -> None:
        if not self._open:
            raise NotConnected(f"generator {self.resource!r} is closed")

    def _check_stopped(self, what: str) -> None:
        if self.is_running():
            raise LimitExceeded(what, "while generating", "abort the generation first")

    # ------------------------------------------------------------------ configuration
    def configure(self, sample_rate_hz: float, gain_v: float) -> None:
        """Sample rate (Hz) and gain (peak volts of a full-scale sample); stopped only."""
        self._check_open()
        fs, gain = check_rate_and_gain(sample_rate_hz, gain_v, self._limits.max_sample_rate_hz,
                                       self._limits.output_limit_v)
        self._check_stopped("configure")
        self._fs, self._gain_v = fs, gain

    def sample_rate_hz(self) -> float:
        self._check_open()
        return self._fs

    def gain_v(self) -> float:
        self._check_open()
        return self._gain_v

    # ------------------------------------------------------------------ waveforms
    def write_waveform(self, name: str, samples_norm, info: dict | None = None) -> None:
        """Store a named waveform (normalized samples) and what it holds (``info``,
        reported by ``playback``)."""
        self._check_open()
        rules = self._rules
        data = rules.check_waveform(name, samples_norm)
        key = rules.key(name)
        used = self.memory_used_samples() - (len(self._waveforms[key]) if key in self._waveforms else 0)
        rules.check_room(name, data.shape[0], used, self._waveforms)
        data.setflags(write=False)
        self.plant.sync()  # the bulk outside the lock below (hands over between record chunks)
        with self.plant.lock:
            self.plant.sync()  # under the lock: the player cannot move on meanwhile
            rules.check_not_playing(name, self.playing())
            dict.__setitem__(self._waveforms, key, data)
            self._names[key] = name
            self._info[key] = dict(info or {})

    def delete_waveform(self, name: str) -> None:
        self._check_open()
        if name not in self._waveforms:
            raise LimitExceeded("name", name, f"a written waveform ({self.waveform_names()})")
        key = name.lower()
        if self._running_script is not None and key in {n.lower() for n in waveform_names(self._running_script)}:
            raise LimitExceeded("name", name, "the running script uses this waveform")
        self.plant.sync()  # the bulk outside the lock below (hands over between record chunks)
        with self.plant.lock:
            self.plant.sync()
            dict.__delitem__(self._waveforms, key)
            del self._names[key]
            self._info.pop(key, None)

    def waveform_names(self) -> list[str]:
        self._check_open()
        return sorted(self._names.values())

    def waveform(self, name: str) -> np.ndarray:
        """The stored samples of a waveform (read-only array)."""
        self._check_open()
        return self._waveforms[name]

    # ------------------------------------------------------------------ scripts
    def write_script(self, text: str) -> None:
        """Store every ``script ... end script`` block of ``text``; each may generate only
        written waveforms."""
        self._check_open()
        scripts = parse_scripts(text)
        for script in scripts:
            missing = sorted(n for n in waveform_names(script) if n not in self._waveforms)
            if missing:
                raise LimitExceeded("script", script.name,
                                    f"generates only written waveforms (not written: {', '.join(missing)})")
            if self._running_script is not None and script.name == self._running_script.name:
                raise LimitExceeded("script", script.name, "cannot overwrite the running script")
        for script in scripts:
            self._scripts[script.name] = script
        if scripts:
            self._last_script = scripts[-1].name

    def script_names(self) -> list[str]:
        self._check_open()
        return sorted(self._scripts)

    # ------------------------------------------------------------------ run
    def initiate(self, script_name: str | None = None) -> None:
        """Start generating ``script_name`` (None: the script written last) now.
        LimitExceeded when no such script is written, it names a waveform deleted since,
        or the generator is running."""
        self._check_open()
        if self.is_running():
            raise LimitExceeded("initiate", "while generating", "abort the generation first")
        script_name = script_to_initiate(script_name, self._last_script, self._scripts)
        script = self._scripts[script_name]
        missing = sorted(n for n in waveform_names(script) if n not in self._waveforms)
        if missing:
            raise LimitExceeded("script", script_name, f"waveforms deleted since: {', '.join(missing)}")
        player = FgenPlayer(script, self._waveforms)
        self.plant.start_generation(player, self._fs, self._gain_v)
        self._running_script = script

    def abort(self) -> None:
        self._check_open()
        if self._running_script is not None:
            self.plant.stop_generation()
        self._running_script = None

    def send_script_trigger(self, index: int = 0) -> None:
        """Software script trigger ``index``; takes effect at the end of the current record."""
        self._check_open()
        if not (isinstance(index, int) and 0 <= index < SCRIPT_TRIGGER_COUNT):
            raise LimitExceeded("index", index, f"0 <= index < {SCRIPT_TRIGGER_COUNT}")
        if not self.is_running():
            raise LimitExceeded("send_script_trigger", "stopped", "initiate the generation first")
        self.plant.send_trigger(index)

    def playing(self) -> str | None:
        self._check_open()
        if self._running_script is None:
            return None
        return self.plant.playing()

    def is_running(self) -> bool:
        self._check_open()
        return self._running_script is not None and self.plant.generating

    def playback(self) -> Playback:
        """What the virtual card outputs now (from the plant's script player): the
        playing record, the one the next trigger (or the script) switches to, and what
        their writers declared."""
        self._check_open()
        running = self.is_running()
        playing = self.plant.playing() if running else None
        queued = self.plant.queued() if running else None
        name = lambda n: self._names.get(n.lower(), n) if n is not None else None  # noqa: E731
        return Playback(
            running=running,
            script=self._running_script.name if self._running_script is not None else None,
            playing=name(playing), queued=name(queued),
            sample_rate_hz=self._fs, gain_v=self._gain_v,
            playing_info=dict(self._info.get(playing.lower(), {})) if playing else {},
            queued_info=dict(self._info.get(queued.lower(), {})) if queued else {},
        )

    def close(self) -> None:
        if not self._open:
            self._running_script = None
            return
        try:
            if self._running_script is not None:
                self.plant.stop_generation()
        finally:
            self._running_script = None
            self._open = False
            self.plant.detach()
