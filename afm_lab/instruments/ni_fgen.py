"""NI PXI-5421 arbitrary waveform generator over ``nifgen`` (script output mode).

``NiFgen`` implements :class:`afm_lab.instruments.base.WaveformGenerator`. The driver is
imported lazily (``driver_module`` injects a fake in tests); without the NI-FGEN runtime,
opening raises ``DriverMissing`` (see ``ni_common``).

Call sequence (the one NI-FGEN accepts): ``Session(resource_name, channel_name, ...)`` ->
``output_mode = OutputMode.SCRIPT`` -> ``script_triggers[i].script_trigger_type =
SOFTWARE_EDGE`` -> ``arb_sample_rate`` / ``arb_gain`` -> per waveform
``allocate_named_waveform(name, n)`` + ``write_waveform(name, data)`` (rewriting an
existing one of the same size first rewinds with ``set_next_write_position``) ->
``write_script(text)`` -> ``script_to_generate = name`` -> ``initiate()`` ->
``send_software_edge_trigger(Trigger.SCRIPT, "ScriptTriggerN")`` -> ``abort()`` ->
``close()``.

Every rule afm_lab can check itself (|x| <= 1, quantum, minimum size, memory, script names
only written waveforms, nothing rewritten while it plays, no configuration changes while
generating) is checked BEFORE the driver is called. NI-FGEN cannot report which record
is playing: ``playing()`` and ``playback()`` estimate it on the host from the clock, the
script and the trigger times (``ni_fgen_playback``, which documents the approximation).
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from afm_lab.clock import WallClock
from afm_lab.config.limits import FGEN_5421
from afm_lab.errors import InstrumentError, LimitExceeded
from afm_lab.fgen_script import SCRIPT_TRIGGER_COUNT, Script, parse_scripts, waveform_names
from afm_lab.instruments.backend_options import check_resource
from afm_lab.instruments.base import GeneratorCapabilities, Playback
from afm_lab.instruments.ni_common import NIFGEN, NiSessionBackend, load_driver, session_options
from afm_lab.instruments.ni_common import runtime_present as _runtime_present
from afm_lab.instruments.ni_fgen_playback import PlaybackLog, finished_at, playing_at, queued_at
from afm_lab.instruments.waveform_rules import WaveformRules, check_rate_and_gain, script_to_initiate


def runtime_present() -> bool:
    """True when ``nifgen`` imports and the NI-FGEN runtime loads (no session opened)."""
    return _runtime_present(NIFGEN)


class NiFgen(NiSessionBackend):
    """A PXI-5421 in script mode.

    ``resource``: NI-FGEN resource name (e.g. ``"PXI1Slot2"``); ``options``: the
    driver's session options (``NI_SESSION_OPTIONS``, e.g. ``{"simulate": True}``);
    ``clock``: host time source for the playback estimate; ``plant`` is accepted for the
    one constructor shape and not used. Keyword-only hooks: ``channel`` (output
    channel), ``driver_module`` (a fake ``nifgen``). Raises InputError for an unknown
    option, ``DriverMissing`` without the runtime, ``InstrumentError`` if the card refuses.
    """

    _driver = NIFGEN

    def __init__(self, resource: str, options: dict | None = None, *, clock=None, plant=None,
                 driver_module: ModuleType | None = None, channel: str = "0") -> None:
        options = session_options(options, "NiFgen")
        self.resource = check_resource(resource, "NiFgen")
        self._drv = driver_module if driver_module is not None else load_driver(NIFGEN)
        self._channel = channel
        self._clock = clock if clock is not None else WallClock()
        self._session = None
        self._lengths: dict[str, int] = {}
        self._info: dict[str, dict] = {}  # waveform -> what its writer said it holds
        self._scripts: dict[str, Script] = {}
        self._last_script: str | None = None
        self._running: Script | None = None
        self._log: PlaybackLog | None = None
        with self._call("open"):
            self._session = self._drv.Session(resource_name=resource, channel_name=channel,
                                              reset_device=False, options=dict(options or {}))
        try:
            self._setup()
        except Exception:
            self._close_quietly()
            raise

    def _setup(self) -> None:
        drv, s = self._drv, self._session
        with self._call("configure script mode"):
            s.output_mode = drv.OutputMode.SCRIPT
            n_triggers = min(int(s.script_triggers_count), SCRIPT_TRIGGER_COUNT)
            for i in range(n_triggers):
                s.script_triggers[i].script_trigger_type = drv.ScriptTriggerType.SOFTWARE_EDGE
            # the waveform rules with the card's own numbers; NI-FGEN names are compared
            # as written and the driver counts the waveforms
            self._rules = WaveformRules(
                quantum_samples=int(s.waveform_quantum), min_samples=int(s.min_waveform_size),
                memory_samples=int(s.memory_size) // FGEN_5421.bytes_per_sample, fold_case=False)
            max_waveforms = int(s.max_num_waveforms)
            self._sample_rate_hz = float(s.arb_sample_rate)
            self._gain_v = float(s.arb_gain)
        self.capabilities = GeneratorCapabilities(
            scripting=True, phase_continuous_switching=True, script_triggers=n_triggers,
            max_waveforms=max_waveforms,
            notes="NI PXI-5421 via nifgen; playing() is tracked on the host from the "
                  "script and trigger times (the card cannot report it)")

    # ------------------------------------------------------------------ plumbing
    def _require_idle(self, what: str) -> None:
        # LimitExceeded (an InstrumentError) like the simulated generator, so procedures
        # catch the same class whatever the backend
        if self.is_running():
            raise LimitExceeded(what, "while generating", "not allowed while the PXI-5421 is "
                                "generating; call abort() first")

    # ------------------------------------------------------------------ limits
    def max_sample_rate_hz(self) -> float:
        """Largest arbitrary-waveform sample rate, Hz (the 5421's; nifgen has no query)."""
        self._open()
        return FGEN_5421.max_sample_rate_hz

    def memory_samples(self) -> int:
        """Onboard memory in samples, from the card's ``memory_size`` (bytes)."""
        self._open()
        return self._rules.memory_samples

    def waveform_quantum_samples(self) -> int:
        """Waveform lengths must be a multiple of this (the card's ``waveform_quantum``)."""
        self._open()
        return self._rules.quantum_samples

    def min_waveform_samples(self) -> int:
        """Shortest waveform the card accepts (``min_waveform_size``)."""
        self._open()
        return self._rules.min_samples

    def output_limit_v(self) -> float:
        """Largest allowed peak output, volts (the experiment's limit)."""
        self._open()
        return FGEN_5421.output_limit_v

    # ------------------------------------------------------------------ configuration
    def configure(self, sample_rate_hz: float, gain_v: float) -> None:
        """Set ``arb_sample_rate`` (Hz) and ``arb_gain`` (peak volts of a full-scale
        sample). Raises LimitExceeded outside (0, max] / (0, output limit]."""
        s = self._open()
        check_rate_and_gain(sample_rate_hz, gain_v, self.max_sample_rate_hz(), self.output_limit_v())
        self._require_idle("changing the sample rate or gain")
        with self._call("configure"):
            s.arb_sample_rate = float(sample_rate_hz)
            s.arb_gain = float(gain_v)
            # the driver may coerce; keep what it actually uses
            self._sample_rate_hz = float(s.arb_sample_rate)
            self._gain_v = float(s.arb_gain)

    def sample_rate_hz(self) -> float:
        self._open()
        return self._sample_rate_hz

    def gain_v(self) -> float:
        self._open()
        return self._gain_v

    # ------------------------------------------------------------------ waveforms
    def _check_samples(self, name: str, samples_norm) -> np.ndarray:
        """The checked samples (``waveform_rules``, with the card's quantum and minimum)."""
        return self._rules.check_waveform(name, samples_norm)

    def write_waveform(self, name: str, samples_norm: np.ndarray, info: dict | None = None) -> None:
        """Store a named waveform (normalized samples) and what it holds (``info``,
        reported by ``playback``). Raises LimitExceeded for |x| > 1,
        a length off the quantum or below the minimum, memory overflow, or rewriting the
        waveform being played or resizing one while generating."""
        s = self._open()
        data = self._check_samples(name, samples_norm)
        n = data.shape[0]
        old = self._lengths.get(name)
        if self.is_running():
            self._rules.check_not_playing(name, self.playing())
        if old is not None and old != n:
            self._require_idle(f"resizing waveform {name!r} ({old} -> {n} samples)")
        if old is None or old != n:
            used = sum(v for k, v in self._lengths.items() if k != name)
            self._rules.check_room(name, n, used, self._lengths)
        with self._call(f"write waveform {name!r}"):
            if old == n:
                s.channels[self._channel].set_next_write_position(name, self._drv.RelativeTo.START, 0)
            else:
                # the card's own count of free memory (scripts take some) before any change
                free = int(s.max_waveform_size) + (old or 0)
                if n > free:
                    raise LimitExceeded("samples", n, f"<= {free} samples (free memory on the card)")
                if old is not None:
                    s.channels[self._channel].delete_waveform(name)
                    del self._lengths[name]
                s.channels[self._channel].allocate_named_waveform(name, n)
            self._lengths[name] = n
            s.channels[self._channel].write_waveform(name, data)
        self._info[name] = dict(info or {})

    def delete_waveform(self, name: str) -> None:
        """Remove a waveform from the card (not while generating; the driver forbids it)."""
        s = self._open()
        if name not in self._lengths:
            raise LimitExceeded("name", name, f"a written waveform {sorted(self._lengths)}")
        self._require_idle(f"deleting waveform {name!r}")
        with self._call(f"delete waveform {name!r}"):
            s.channels[self._channel].delete_waveform(name)
        del self._lengths[name]
        self._info.pop(name, None)

    def waveform_names(self) -> list[str]:
        self._open()
        return sorted(self._lengths)

    def write_script(self, text: str) -> None:
        """Store one or more ``script NAME ... end script`` blocks. Raises
        ScriptSyntaxError (an InputError) for bad syntax, LimitExceeded for a script
        naming a waveform not written, or while generating."""
        s = self._open()
        scripts = parse_scripts(text)
        for script in scripts:
            missing = sorted(waveform_names(script) - set(self._lengths))
            if missing:
                raise LimitExceeded("script", script.name, f"only written waveforms "
                                    f"{sorted(self._lengths)}; not written: {missing}")
        self._require_idle("writing a script")
        with self._call("write script"):
            s.channels[self._channel].write_script(text)
        for script in scripts:
            self._scripts[script.name] = script
        self._last_script = scripts[-1].name

    # ------------------------------------------------------------------ run
    def initiate(self, script_name: str | None = None) -> None:
        """Start generating ``script_name`` (None: the script written last). LimitExceeded
        when no such script is written, it names a waveform deleted since, or the card is
        generating."""
        s = self._open()
        name = script_to_initiate(script_name, self._last_script, self._scripts)
        script = self._scripts[name]
        missing = sorted(waveform_names(script) - set(self._lengths))
        if missing:
            raise LimitExceeded("script", name, f"waveforms deleted since it was written: {missing}")
        self._require_idle("initiating again")
        with self._call("initiate"):
            s.script_to_generate = name
            s.initiate()
        self._running = script
        self._log = PlaybackLog(start_s=self._clock.now(), sample_rate_hz=self._sample_rate_hz)

    def abort(self) -> None:
        """Stop generating (harmless when already stopped)."""
        s = self._open()
        with self._call("abort"):
            s.abort()
        self._running = None
        self._log = None

    def send_script_trigger(self, index: int = 0) -> None:
        """Software script trigger ``index``; takes effect at the end of the current
        record (burst switching). Only while generating."""
        s = self._open()
        n = self.capabilities.script_triggers
        if not isinstance(index, int) or not 0 <= index < n:
            raise LimitExceeded("index", index, f"0 <= index < {n}")
        if not self.is_running():
            raise LimitExceeded("send_script_trigger", "stopped", "only while generating; "
                                "call initiate() first")
        with self._call(f"send script trigger {index}"):
            s.send_software_edge_trigger(self._drv.Trigger.SCRIPT, f"ScriptTrigger{index}")
        self._log.add_trigger(index, self._clock.now())

    def playing(self) -> str | None:
        """Name of the waveform being output now (None when stopped or waiting), as
        replayed on the host from the script and the trigger times."""
        self._open()
        if self._running is None:
            return None
        return playing_at(self._running, self._lengths, self._log, self._clock.now())

    def playback(self) -> Playback:
        """What the card outputs now, ESTIMATED: NI-FGEN cannot report the playing record,
        so the playing and queued waveforms are replayed on the host from the clock, the
        script and the trigger times (``ni_fgen_playback``; near a record boundary they
        can be a record off for a driver latency). Sample rate and gain are the card's
        coerced values read back at ``configure``."""
        self._open()
        running = self.is_running()
        playing = queued = None
        if running and self._running is not None and self._log is not None:
            now = self._clock.now()
            playing = playing_at(self._running, self._lengths, self._log, now)
            queued = queued_at(self._running, self._lengths, self._log, now, self.capabilities.script_triggers)
        return Playback(
            running=running, script=self._running.name if running and self._running is not None else None,
            playing=playing, queued=queued, sample_rate_hz=self._sample_rate_hz, gain_v=self._gain_v,
            playing_info=dict(self._info.get(playing, {})) if playing else {},
            queued_info=dict(self._info.get(queued, {})) if queued else {})

    def is_running(self) -> bool:
        """True from initiate until abort, or until a finite script has played out."""
        s = self._open()
        if self._running is None:
            return False
        with self._call("is_done"):
            done = bool(s.is_done())
        return not done and not finished_at(self._running, self._lengths, self._log, self._clock.now())

    def close(self) -> None:
        """Stop and close the session; closing twice is harmless."""
        if self._session is None:
            return
        try:
            if self._running is not None:
                with self._call("abort"):
                    self._session.abort()
            with self._call("close"):
                self._session.close()
        finally:
            self._session = None
            self._running = None

    def _close_quietly(self) -> None:
        try:
            self.close()
        except InstrumentError:
            pass

