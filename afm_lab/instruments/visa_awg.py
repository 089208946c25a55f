"""``WaveformGenerator`` over pyvisa for a Keysight 33500B-style benchtop AWG (SCPI on a
raw socket, e.g. ``TCPIP::127.0.0.1::5025::SOCKET``; ``afm-lab serve-sim`` serves one).

What a benchtop AWG cannot do that the PXI-5421 does, and what this backend does instead
(``capabilities`` says so, so procedures and the drive panel never look at the type):

* No phase-continuous switching between records. Selecting another waveform restarts
  the output from that waveform's first sample: the drive jumps in phase and the
  cantilever rings for about 8Q/omega0 (eq. 15). Procedures must wait for it to settle
  after every switch (``DriveControl`` restarts and then waits for steady state).
* No NI-FGEN scripts. The backend emulates the subset procedures use, in software:
  ``write_script`` accepts burst scripts only (``afm_lab.drive.burst_script``: a
  ``repeat forever`` of ``generate`` / ``repeat until scriptTriggerN`` + ``generate``);
  ``initiate(script)`` (None: the script written last, as on every backend) outputs its
  first waveform; ``send_script_trigger(N)`` selects the next waveform at once (a
  restart, not at the end of the record). ``playback()`` reports the emulated sequence.
* One gain for everything (``VOLT`` is Vpp, so gain_v = Vpp / 2); the offset is kept 0.
* No per-waveform delete in volatile memory: ``delete_waveform`` forgets the waveform at
  once and frees the instrument's memory (``DATA:VOL:CLE`` and a re-upload of the kept
  waveforms) as soon as the output is off.

Settings the backend relies on are set explicitly on open and read back (a 33500B
powers up with a 50 ohm *load setting*, which would drive the high-impedance piezo
input at twice the intended voltage; opened with ``reset=False`` on an output that is
on, only the load, unit and byte order are sent, so the drive keeps playing): ``OUTP1 OFF``, ``OUTP1:LOAD INF``,
``SOUR1:VOLT:UNIT VPP``, ``SOUR1:VOLT:OFFS 0``, ``SOUR1:BURS:STAT OFF``, ``TRIG1:SOUR IMM``,
``SOUR1:FUNC:ARB:ADV SRAT``, ``SOUR1:FUNC:ARB:FILT NORM``, ``FORM:BORD NORM``; the load,
unit and burst state are queried back and checked, and so are the sample rate and the
amplitude after every ``configure``. The highest sample rate is the lower of
``limits`` and what the instrument answers to ``FUNC:ARB:SRAT? MAX`` (33511B: 160 MSa/s).

Uploads are ``DATA:ARB:DAC <name>,<int16 binary block>`` by default (``text_upload=True``:
comma-separated DAC codes, accepted up to the instrument's memory, ~8x the bytes).

Every request is checked against ``AWG_33500B`` (samples in [-1, 1], at least 8 samples,
memory, name rules, rate and amplitude ranges) and raises ``LimitExceeded`` before
anything is sent; errors the instrument queues (``SYST:ERR?``) raise ``InstrumentError``.
"""

from __future__ import annotations

import numpy as np

from afm_lab.config.limits import AWG_33500B, SCPI, FgenLimits
from afm_lab.errors import InstrumentError, LimitExceeded
from afm_lab.fgen_script import SCRIPT_TRIGGER_COUNT, Generate, Repeat, Script, parse_scripts
from afm_lab.instruments.base import GeneratorCapabilities, Playback
from afm_lab.instruments.backend_options import flag
from afm_lab.instruments.visa_common import ScpiBackend, visa_options, visa_runtime_present
from afm_lab.instruments.waveform_rules import WaveformRules, check_rate_and_gain, script_to_initiate

#: The backend's own reading of the 33500B programming guide (never the emulator's
#: constants, so a misunderstanding shared by both cannot pass the tests): the lowest
#: arbitrary-waveform sample rate, the rule for arbitrary waveform names, the smallest
#: amplitude into a high-impedance load, the DAC code of +1.0, the waveforms volatile
#: memory holds, and what ``OUTP:LOAD? `` answers for INFinity.
MIN_SAMPLE_RATE_HZ = 1e-6
WAVEFORM_NAME_MAX_CHARS = 12
MIN_VPP = 0.002
DAC_FULL_SCALE = 32767
MAX_WAVEFORMS = 32
LOAD_INFINITY = 9.9e37
#: Relative difference a read-back may have from what was set (NR3 round trip).
_READBACK_RTOL = 1e-9


def valid_waveform_name(name: str) -> bool:
    """33500B arbitrary waveform names: a letter, then letters, digits or '_', at most
    ``WAVEFORM_NAME_MAX_CHARS`` characters."""
    return (0 < len(name) <= WAVEFORM_NAME_MAX_CHARS and name[0].isascii() and name[0].isalpha()
            and all(c.isascii() and (c.isalnum() or c == "_") for c in name))


DEFAULT_RESOURCE = f"TCPIP::127.0.0.1::{SCPI.awg_port}::SOCKET"
runtime_present = visa_runtime_present  # probed by ``afm-lab instruments list``


def burst_sequence(script: Script) -> tuple[list[str], int | None]:
    """(waveform names in play order, trigger index or None) of a burst-shaped script;
    LimitExceeded for any other script (the benchtop emulation plays only these)."""
    shape = ("burst scripts only: 'repeat forever' around 'generate NAME' or "
             "'repeat until scriptTriggerN' + 'generate NAME' blocks")
    body = script.body
    if len(body) != 1 or not isinstance(body[0], Repeat) or not body[0].forever:
        raise LimitExceeded("script", script.name, shape)
    names: list[str] = []
    triggers: set[int] = set()
    for stmt in body[0].body:
        if isinstance(stmt, Generate):
            names.append(stmt.waveform)
        elif (isinstance(stmt, Repeat) and stmt.until_trigger is not None and len(stmt.body) == 1
              and isinstance(stmt.body[0], Generate)):
            names.append(stmt.body[0].waveform)
            triggers.add(stmt.until_trigger)
        else:
            raise LimitExceeded("script", script.name, shape)
    if len(triggers) > 1:
        raise LimitExceeded("script", script.name, "one script trigger for every block")
    return names, (triggers.pop() if triggers else None)


class VisaAwg(ScpiBackend):
    """33500B-style AWG, channel 1. ``options``: ``visa_library``, ``timeout_s``,
    ``reset`` (``visa_common.VISA_OPTIONS``; also clears the instrument's volatile
    waveforms on open) and ``text_upload`` (DAC codes as text instead of a binary block).
    Keyword-only hooks: ``resource_manager``, ``log(text)`` (sees the SCPI traffic),
    ``limits``; ``clock`` and ``plant`` are accepted for the one constructor shape and
    not used."""

    kind = "generator"
    capabilities = GeneratorCapabilities(
        scripting=False,
        phase_continuous_switching=False,
        script_triggers=SCRIPT_TRIGGER_COUNT,
        max_waveforms=MAX_WAVEFORMS,
        notes=("benchtop AWG over VISA: switching restarts the output (phase jump; wait for "
               "the cantilever to settle); no scripts: burst scripts are emulated in software "
               "(a trigger selects the next waveform at once)"),
    )

    def __init__(self, resource: str = DEFAULT_RESOURCE, options: dict | None = None, *, clock=None,
                 plant=None, resource_manager=None, log=None, limits: FgenLimits = AWG_33500B) -> None:
        opts = visa_options(options, {"text_upload": False}, "VisaAwg")
        reset = opts["reset"]
        self._limits = limits
        self._text_upload = flag(opts["text_upload"], "VisaAwg options.text_upload")
        self._max_fs = limits.max_sample_rate_hz
        self._rules = WaveformRules.from_limits(
            limits, max_waveforms=MAX_WAVEFORMS, name_ok=valid_waveform_name,
            name_rule=f"a letter, then letters, digits or _; at most {WAVEFORM_NAME_MAX_CHARS} characters")

        def setup() -> None:
            if reset:
                self._io.write("SOUR1:DATA:VOL:CLE")
            # Every setting the drive relies on, explicitly (a 33500B powers up at a 50 ohm
            # load setting and keeps whatever a previous user left). Attached to an output
            # that is on (reset=False), only what does not change the output is sent (the
            # load setting and the unit only change the displayed numbers); the read-back
            # still refuses a running output in another mode.
            if reset or self._io.query("OUTP1?").strip() in ("0", "OFF"):
                self._io.write("OUTP1 OFF;:OUTP1:LOAD INF;:SOUR1:VOLT:UNIT VPP;:SOUR1:VOLT:OFFS 0;"
                               ":SOUR1:BURS:STAT OFF;:TRIG1:SOUR IMM;:SOUR1:FUNC:ARB:ADV SRAT;"
                               ":SOUR1:FUNC:ARB:FILT NORM;:FORM:BORD NORM")
            else:
                self._io.write("OUTP1:LOAD INF;:SOUR1:VOLT:UNIT VPP;:FORM:BORD NORM")
            self._io.check("set up the output")
            self._verify()
            self._max_fs = min(limits.max_sample_rate_hz, self._io.query_float("SOUR1:FUNC:ARB:SRAT? MAX"))
            self._fs = self._io.query_float("SOUR1:FUNC:ARB:SRAT?")
            self._gain_v = self._io.query_float("SOUR1:VOLT?") / 2.0

        super().__init__(resource, opts, resource_manager=resource_manager, log=log, setup=setup)
        self._waves: dict[str, tuple[str, np.ndarray]] = {}  # lower name -> (name, int16 codes)
        self._info: dict[str, dict] = {}  # lower name -> what its writer said it holds
        self._last_script: str | None = None  # initiate(None) starts it
        self._running_script: str | None = None
        self._order: list[str] = []  # lower names, oldest written first
        self._stale_samples = 0  # deleted here, still in the instrument's memory
        self._scripts: dict[str, tuple[list[str], int | None]] = {}
        self._sequence: list[str] | None = None  # script being emulated
        self._seq_index = 0
        self._seq_trigger: int | None = None

    # ------------------------------------------------------------------ limits
    def max_sample_rate_hz(self) -> float:
        """Highest arbitrary sample rate: the lower of ``limits`` and the instrument's."""
        self._check_open()
        return self._max_fs

    def _verify(self) -> None:
        """Read back the settings the drive's voltage and timing depend on."""
        answer = self._io.query("OUTP1:LOAD?;:SOUR1:VOLT:UNIT?;:SOUR1:BURS:STAT?;:TRIG1:SOUR?")
        fields = [f.strip() for f in answer.split(";")]
        try:
            load = float(fields[0])
        except (ValueError, IndexError):
            raise InstrumentError(f"{self.resource}: OUTP1:LOAD? answered {answer[:60]!r}") from None
        if len(fields) != 4 or load < LOAD_INFINITY / 10 or fields[1] != "VPP" or fields[2] not in ("0", "OFF") \
                or fields[3] != "IMM":
            raise InstrumentError(f"{self.resource}: the output is not set up as needed (load INF, unit VPP, "
                                  f"burst off, trigger IMM): read back {answer[:80]!r}")

    def memory_samples(self) -> int:
        self._check_open()
        return self._limits.memory_samples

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
        """Samples of instrument memory taken (kept waveforms + deleted, not yet freed)."""
        self._check_open()
        return sum(len(c) for _, c in self._waves.values()) + self._stale_samples

    # ------------------------------------------------------------------ configuration
    def configure(self, sample_rate_hz: float, gain_v: float) -> None:
        """Sample rate (Sa/s) and gain (peak volts of a full-scale sample = Vpp / 2)."""
        self._check_open()
        fs, gain = check_rate_and_gain(sample_rate_hz, gain_v, self._max_fs,
                                       self._limits.output_limit_v, min_sample_rate_hz=MIN_SAMPLE_RATE_HZ,
                                       min_gain_v=MIN_VPP / 2.0,
                                       gain_note=" (peak; the AWG sets Vpp = 2 gain)")
        if self.is_running():
            raise LimitExceeded("configure", "while generating", "abort the generation first")
        with self._io.lock:
            self._io.write(f"SOUR1:VOLT:OFFS 0;:SOUR1:FUNC:ARB:SRAT {fs:.15g};:SOUR1:VOLT {2.0 * gain:.15g}")
            self._io.check("configure")
            answer = self._io.query("SOUR1:FUNC:ARB:SRAT?;:SOUR1:VOLT?")
        try:
            got_fs, got_vpp = (float(x) for x in answer.split(";"))
        except ValueError:
            raise InstrumentError(f"{self.resource}: SRAT?/VOLT? answered {answer[:60]!r}") from None
        if not (np.isclose(got_fs, fs, rtol=_READBACK_RTOL, atol=0) and
                np.isclose(got_vpp, 2.0 * gain, rtol=_READBACK_RTOL, atol=0)):
            raise InstrumentError(f"{self.resource}: configure read back {got_fs:g} Sa/s, {got_vpp:g} Vpp "
                                  f"instead of {fs:g} Sa/s, {2.0 * gain:g} Vpp")
        self._fs, self._gain_v = fs, gain

    def sample_rate_hz(self) -> float:
        self._check_open()
        return self._fs

    def gain_v(self) -> float:
        self._check_open()
        return self._gain_v

    # ------------------------------------------------------------------ waveforms
    def write_waveform(self, name: str, samples_norm, info: dict | None = None) -> None:
        """Store a named waveform as int16 DAC codes (``DATA:ARB:DAC``, binary block) and
        what it holds (``info``, reported by ``playback``)."""
        self._check_open()
        rules = self._rules
        data = rules.check_waveform(name, samples_norm)
        n = data.shape[0]
        key = rules.key(name)
        mem = rules.memory_samples
        kept = sum(len(c) for k, (_, c) in self._waves.items() if k != key)
        rules.check_room(name, n, kept, self._waves)
        playing = self.playing()
        rules.check_not_playing(name, playing)
        if kept + self._stale_samples + n > mem:
            # Deleted waveforms stay in the instrument's memory until a clear.
            if playing is not None:
                raise LimitExceeded("samples", n, f"memory: {mem - kept - self._stale_samples} samples "
                                    "free until the output is off (deleted waveforms are freed then)")
            self._compact()
        codes = np.rint(data * DAC_FULL_SCALE).astype(np.int16)
        self._upload(name, codes)
        self._waves[key] = (name, codes)
        self._info[key] = dict(info or {})
        if key in self._order:
            self._order.remove(key)
        self._order.append(key)

    def _upload(self, name: str, codes: np.ndarray) -> None:
        """``DATA:ARB:DAC``: a big-endian int16 block (``FORM:BORD NORM``), or the codes as
        text with ``text_upload``."""
        if self._text_upload:
            self._io.write(f"SOUR1:DATA:ARB:DAC {name}," + ",".join(map(str, codes.tolist())))
        else:
            self._io.write_block_bytes(f"SOUR1:DATA:ARB:DAC {name},", codes.astype(">i2").tobytes())
        self._io.check(f"write_waveform {name!r}")

    def _compact(self) -> None:
        """Free deleted waveforms' memory: clear the volatile memory, re-upload the rest."""
        self._io.write("SOUR1:DATA:VOL:CLE")
        self._io.check("clear waveform memory")
        self._stale_samples = 0
        for key in self._order:
            name, codes = self._waves[key]
            self._upload(name, codes)

    def delete_waveform(self, name: str) -> None:
        self._check_open()
        key = name.lower() if isinstance(name, str) else name
        if key not in self._waves:
            raise LimitExceeded("name", name, f"a written waveform ({self.waveform_names()})")
        if key == (self.playing() or "").lower():
            raise LimitExceeded("name", name, "cannot delete the waveform being generated")
        if self._sequence is not None and key in {n.lower() for n in self._sequence}:
            raise LimitExceeded("name", name, "the running script uses this waveform")
        self._stale_samples += len(self._waves.pop(key)[1])
        self._info.pop(key, None)
        self._order.remove(key)
        if not self.is_running():
            self._compact()

    def waveform_names(self) -> list[str]:
        self._check_open()
        return sorted(name for name, _ in self._waves.values())

    # ------------------------------------------------------------------ scripts (emulated)
    def write_script(self, text: str) -> None:
        """Store burst scripts (see the module docstring); each may name only written
        waveforms. LimitExceeded for other script shapes."""
        self._check_open()
        parsed = {}
        for script in parse_scripts(text):
            names, trigger = burst_sequence(script)
            missing = sorted(n for n in names if n.lower() not in self._waves)
            if missing:
                raise LimitExceeded("script", script.name,
                                    f"generates only written waveforms (not written: {', '.join(missing)})")
            parsed[script.name] = (names, trigger)
        self._scripts.update(parsed)
        if parsed:
            self._last_script = list(parsed)[-1]

    def script_names(self) -> list[str]:
        self._check_open()
        return sorted(self._scripts)

    # ------------------------------------------------------------------ run
    def _select(self, name: str) -> None:
        self._io.write(f"SOUR1:FUNC ARB;:SOUR1:FUNC:ARB {name};:OUTP1 ON")
        self._io.check(f"output {name!r}")

    def initiate(self, script_name: str | None = None) -> None:
        """Output the first waveform of ``script_name`` (None: the script written last)
        from its first sample. LimitExceeded when no such script is written, it names a
        waveform deleted since, or the output is on."""
        self._check_open()
        if self.is_running():
            raise LimitExceeded("initiate", "while generating", "abort the generation first")
        script_name = script_to_initiate(script_name, self._last_script, self._scripts)
        names, trigger = self._scripts[script_name]
        missing = sorted(n for n in names if n.lower() not in self._waves)
        if missing:
            raise LimitExceeded("script", script_name, f"waveforms deleted since: {', '.join(missing)}")
        self._select(self._waves[names[0].lower()][0])
        self._sequence, self._seq_index, self._seq_trigger = names, 0, trigger
        self._running_script = script_name

    def abort(self) -> None:
        self._check_open()
        self._io.write("OUTP1 OFF")
        self._io.check("abort")
        self._sequence = None
        self._running_script = None
        if self._stale_samples:
            self._compact()

    def send_script_trigger(self, index: int = 0) -> None:
        """Switch now (restarting the output) to the script's next waveform.
        LimitExceeded when stopped or when no script of this session runs (an output
        found on at open)."""
        self._check_open()
        if isinstance(index, bool) or not (isinstance(index, int) and 0 <= index < SCRIPT_TRIGGER_COUNT):
            raise LimitExceeded("index", index, f"0 <= index < {SCRIPT_TRIGGER_COUNT}")
        if not self.is_running():
            raise LimitExceeded("send_script_trigger", "stopped", "initiate the generation first")
        if self._sequence is not None:
            if self._seq_trigger is not None and index != self._seq_trigger:
                return  # the script does not wait for this trigger (as on the card)
            self._seq_index = (self._seq_index + 1) % len(self._sequence)
            self._select(self._waves[self._sequence[self._seq_index].lower()][0])
            return
        raise LimitExceeded("send_script_trigger", "no script", "initiate a script of this session first")

    def playing(self) -> str | None:
        """Name of the waveform being output (asked from the instrument), None when off."""
        self._check_open()
        answer = self._io.query("OUTP1?;:SOUR1:FUNC:ARB?")
        state, _, name = answer.partition(";")
        if state.strip() not in ("1", "ON"):
            return None
        name = name.strip().strip('"')
        entry = self._waves.get(name.lower())
        return entry[0] if entry is not None else (name or None)

    def playback(self) -> Playback:
        """What the AWG outputs now: output state, the selected waveform, sample rate and
        amplitude asked from the instrument in one query; the queued waveform is the next
        of the emulated script's sequence (the one the next trigger selects)."""
        self._check_open()
        answer = self._io.query("OUTP1?;:SOUR1:FUNC:ARB?;:SOUR1:FUNC:ARB:SRAT?;:SOUR1:VOLT?")
        fields = [f.strip() for f in answer.split(";")]
        try:
            state, arb, fs, vpp = fields[0], fields[1].strip('"'), float(fields[2]), float(fields[3])
        except (IndexError, ValueError):
            raise InstrumentError(f"{self.resource}: OUTP?/FUNC:ARB?/SRAT?/VOLT? answered {answer[:80]!r}") from None
        running = state in ("1", "ON")
        entry = self._waves.get(arb.lower())
        playing = (entry[0] if entry is not None else (arb or None)) if running else None
        queued = None
        if running and self._sequence is not None:
            queued = self._sequence[(self._seq_index + 1) % len(self._sequence)]
        return Playback(
            running=running, script=self._running_script if running else None, playing=playing, queued=queued,
            sample_rate_hz=fs, gain_v=vpp / 2.0,
            playing_info=dict(self._info.get(playing.lower(), {})) if playing else {},
            queued_info=dict(self._info.get(queued.lower(), {})) if queued else {})

    def is_running(self) -> bool:
        self._check_open()
        return self._io.query("OUTP1?").strip() in ("1", "ON")

    def close(self) -> None:
        """Switch the output off and close the session (idempotent)."""
        if not self._io.is_open:
            return
        try:
            self._io.query("OUTP1 OFF;*OPC?")  # answered: the output is off before we leave
        except Exception:  # noqa: BLE001 - closing must not fail on a dead link
            pass
        finally:
            super().close()
