"""The drive as procedures use it: design a bi-harmonic record, load it, switch to it.

Switching follows the generator's capabilities, never its backend type:

* ``phase_continuous_switching`` (PXI-5421 scripts): two named waveforms alternate in a
  burst script (``afm_lab.drive.burst_script``). The next record is written into the
  waveform that is not playing and a script trigger switches at the end of the current
  record, so the drive never jumps in phase (thesis section 3.3.3.1, Figure 3.14).
* otherwise (benchtop AWG): abort, load, restart. The caller must expect a transient;
  procedures always wait for steady state checked from the signal afterwards anyway.

The generator's gain (peak volts of a full-scale sample) is one setting for every loaded
waveform, so a record whose own peak is lower is rescaled to the current gain; a record
that needs more gain than is configured forces a restart.

Public API (procedures use ``set``; the GUI's Drive panel the finer steps):

* ``design(freq_hz, drive_v, B)`` -> ``Waveform`` (checked, nothing loaded, no samples
  computed: cheap enough for a GUI-thread ``validate``; ``start``/``queue`` synthesize);
* ``set(freq_hz, drive_v, B, sleep)``: design, then queue + switch, or start;
* ``start(waveform)``: (re)start the generator with a designed ``Waveform``;
* ``queue(waveform)``: make it the next waveform without changing what plays;
* ``switch(sleep, wait)``: play the queued waveform (script trigger at the record
  boundary, or a restart when the generator cannot switch phase-continuously);
* ``playing`` / ``queued`` (``Waveform`` or None), ``playing_slot`` / ``queued_slot``,
  ``switch_restarts``, ``can_switch_continuously(waveform)``, ``running``, ``stop()``;
* ``restart_reason(waveform)``: why playing it would restart the generator (None: it is a
  phase-continuous switch), ``queued_restart_reason``: the same for what is queued.

Gain headroom: ``start`` sets the gain to the record's peak times ``gain_headroom`` (within
the output limit), so a later record whose peak is up to that factor larger (a larger B
at the same A, a larger A) still fits the gain and switches phase-continuously with the Z
loop left running. The price is DAC resolution: the samples use 1/headroom of full scale.

STOP. With a ``lease`` (the job's hold on the generator), the two calls that put a new
record on the output, ``initiate`` and the script trigger, go through
``Lease.starting``: once STOP has cancelled the lease they raise ``Cancelled`` instead,
so a job caught between STOP and its next cancel check cannot switch the drive back on.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from afm_lab.config.limits import FGEN_5421, LAB
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.drive.waveform import SYNTH_CHUNK_SAMPLES
from afm_lab.errors import Cancelled, InputError, InstrumentTimeout
from afm_lab.sim.physics.linear import settling_time_norm

WAVEFORM_NAMES = ("drivea", "driveb")
SCRIPT_NAME = "burst"
#: How much further behind real time a simulated plant may fall while a cancelled
#: switch waits for its record boundary, and still be followed (s). Under a loaded
#: machine the plant falls behind during the wait (a fresh-clone test run saw the
#: generator switch after the wait had given up on the lag it read first); past this a
#: plant that stands still no longer keeps the wait going.
CANCELLED_SWITCH_EXTRA_LAG_S = 1.0


def restart_reason(caps, playing_ours: bool, sample_rate_hz: float, gain_v: float, gain_headroom: float,
                   wf) -> str | None:
    """Why playing the ``Waveform`` ``wf`` after the present record restarts the generator,
    or None when it switches in phase-continuously at the record boundary.

    ``caps``: the generator's ``GeneratorCapabilities``; ``playing_ours``: a record of the
    DriveControl is playing; ``sample_rate_hz`` its rate (S/s); ``gain_v`` the generator's
    gain (V, peak of a full-scale sample; a panel may pass its read-back) and
    ``gain_headroom`` the factor it was set with. Pure: asks no instrument.
    """
    if not (caps.scripting and caps.phase_continuous_switching):
        return "this generator cannot switch phase-continuously"
    if not playing_ours:
        return "the drive is off (or was not started by this control): it starts"
    if not math.isclose(float(wf.sample_rate_hz), float(sample_rate_hz), rel_tol=1e-12):
        return f"the record needs another sample rate ({float(wf.sample_rate_hz):g} S/s)"
    if wf.peak_v > gain_v * (1 + 1e-12):
        return (f"its peak {wf.peak_v:.4g} V is above the gain set, {gain_v:.4g} V "
                f"(B headroom {gain_headroom:g}: a larger headroom avoids the restart)")
    return None


class DriveControl:
    """Loads and switches bi-harmonic drive records on ``rig.generator``.

    ``sample_rate_hz`` and ``n_samples`` set every record (their ratio is the frequency
    resolution, 100 Hz by default as in the thesis's 0.1 kHz sweeps); ``gain_headroom``
    multiplies the first record's peak when the gain is chosen, so later records with a
    slightly larger peak (larger B) still switch without a restart.
    """

    def __init__(self, rig, sample_rate_hz: float = FGEN_5421.max_sample_rate_hz / 10,
                 n_samples: int = LAB.drive_record_samples // 10, gain_headroom: float = 1.0,
                 lease=None) -> None:
        if not (isinstance(gain_headroom, (int, float)) and math.isfinite(gain_headroom) and gain_headroom >= 1.0):
            raise InputError("gain_headroom", gain_headroom, ">= 1 (the gain is the record's peak times it)")
        self.rig = rig
        self.gen = rig.generator
        self.caps = self.gen.capabilities
        self.sample_rate_hz = float(sample_rate_hz)
        self.n_samples = int(n_samples)
        self.gain_headroom = float(gain_headroom)
        self.current = None  # Waveform playing (or about to play)
        self._slot = None  # name of the waveform slot playing
        self._queued = None  # Waveform waiting for switch()
        self._queued_slot = None  # slot it was written to (None: switch() restarts)
        self._queued_reason: str | None = None  # why switch() restarts
        self.restarts = 0
        self.switches = 0
        #: The job's ``Lease`` on the generator (None: starts are not gated, e.g. the CLI
        #: that owns the whole process); settable, for a control that serves job after job.
        self.lease = lease

    # -- design ----------------------------------------------------------------------------
    def design(self, freq_hz: float, drive_v: float, B: float = 0.0):
        """Design (and check against the generator's limits) one record; nothing is loaded."""
        return design_biharmonic(freq_hz, drive_v, B, sample_rate_hz=self.sample_rate_hz,
                                 n_samples=self.n_samples, memory_samples=int(self.gen.memory_samples()),
                                 output_limit_v=float(self.gen.output_limit_v()))

    @property
    def running(self) -> bool:
        """True while the generator outputs (False if it cannot say)."""
        try:
            return bool(self.gen.is_running())
        except Exception:  # noqa: BLE001
            return False

    # -- load / switch -------------------------------------------------------------------
    def set(self, freq_hz: float, drive_v: float, B: float = 0.0, sleep=None):
        """Play the drive (freq_hz, drive_v, B) from the next record boundary.

        ``sleep(dt_s)`` waits on the rig clock (a procedure's cancel-aware ``ctx.sleep``);
        with phase-continuous switching it returns once the new record is playing.
        Returns the ``Waveform``. Raises InputError/LimitExceeded before touching the
        generator when the design breaks a limit.
        """
        wf = self.design(freq_hz, drive_v, B)
        if self.can_switch_continuously(wf):
            self.queue(wf)
            self.switch(sleep)
        else:
            self.start(wf)
        return wf

    # -- read-outs ---------------------------------------------------------------------------
    @property
    def playing(self):
        """The ``Waveform`` the generator outputs now, or None when it is off. A queued
        waveform whose switch has happened (``switch(wait=False)``) counts as playing."""
        if not self.running:
            return None
        self._follow_switch()
        return self.current

    @property
    def queued(self):
        """The ``Waveform`` waiting for ``switch()``, or None."""
        self._follow_switch()
        return self._queued

    @property
    def playing_slot(self) -> str | None:
        """Name of the waveform slot playing (``WAVEFORM_NAMES``), None when off."""
        return self._slot if self.playing is not None else None

    @property
    def queued_slot(self) -> str | None:
        """Slot the queued waveform was written to; None when nothing is queued or when
        the switch will restart the generator (no phase-continuous switching)."""
        return self._queued_slot if self.queued is not None else None

    @property
    def switch_restarts(self) -> bool:
        """True when ``switch()`` will restart the generator instead of switching at the
        record boundary (only meaningful while something is queued)."""
        return self.queued is not None and self._queued_slot is None

    def can_switch_continuously(self, wf) -> bool:
        """Whether ``wf`` can be queued into the idle slot and switched in at the record
        boundary: the generator scripts with phase-continuous switching, it is playing a
        record of this DriveControl, and ``wf``'s peak fits the configured gain."""
        return self.restart_reason(wf) is None

    def restart_reason(self, wf) -> str | None:
        """None when ``wf`` would be a phase-continuous switch at the record boundary,
        else one line saying why playing it restarts the generator (``restart_reason``
        of the module, with the generator's present state)."""
        running = self.running
        return restart_reason(self.caps, running and self.current is not None, self.sample_rate_hz,
                              self._gain_v() if running else 0.0, self.gain_headroom, wf)

    @property
    def queued_restart_reason(self) -> str | None:
        """Why ``switch()`` will restart the generator, None when it switches
        phase-continuously or nothing is queued."""
        if self.queued is None or self._queued_slot is not None:
            return None
        return self._queued_reason or "the switch restarts the generator"

    # -- actions -------------------------------------------------------------------------
    def start(self, wf) -> str:
        """(Re)start the generator with the ``Waveform`` ``wf`` (from ``design`` or
        ``afm_lab.drive``): abort, delete the old waveforms, set the gain (``wf``'s peak
        times ``gain_headroom``, within the output limit), write the slots, initiate.
        Anything queued is dropped. Returns the slot playing. The output jumps: expect a
        transient. Raises InputError if ``wf`` has another sample rate than this control."""
        self._check_rate(wf)
        gen = self.gen
        try:
            gen.abort()
        except Exception:  # noqa: BLE001 - stopping an idle generator may complain
            pass
        for name in list(gen.waveform_names()):
            gen.delete_waveform(name)
        gain = min(wf.peak_v * self.gain_headroom, float(gen.output_limit_v()))
        gain = max(gain, wf.peak_v)
        gen.configure(self.sample_rate_hz, gain)
        samples = self._scaled(wf, gain)
        # A benchtop AWG without phase-continuous switching gets a one-record burst script
        # (its backend emulates scripts).
        slots = WAVEFORM_NAMES if self.caps.scripting else WAVEFORM_NAMES[:1]
        for name in slots:
            gen.write_waveform(name, samples, info=wf.info())
        gen.write_script(burst_script(slots, trigger=0, script_name=SCRIPT_NAME))
        with self._starting("the drive", undo=gen.abort):
            gen.initiate(SCRIPT_NAME)
        self._slot = WAVEFORM_NAMES[0]
        self.current = wf
        self._queued = self._queued_slot = None
        self.restarts += 1
        return self._slot

    def queue(self, wf) -> str | None:
        """Make ``wf`` the next waveform without changing what plays.

        When ``can_switch_continuously(wf)``, ``wf`` is written (rescaled to the present
        gain) into the slot that is not playing and the slot name is returned; ``switch()``
        then changes over at the end of the current record. Otherwise (benchtop AWG,
        ``wf`` needs more gain) nothing is written, None is returned and ``switch()`` will
        restart the generator with it. Queuing again replaces the queued waveform.
        Raises InputError when the drive is off (use ``start``) or the sample rate differs.
        """
        self._check_rate(wf)
        if self.playing is None:
            raise InputError("queue", "drive off", "a playing drive to queue behind (start it first)")
        reason = self.restart_reason(wf)
        if reason is not None:
            self._queued, self._queued_slot, self._queued_reason = wf, None, reason
            return None
        playing = self.gen.playing() or self._slot
        nxt = WAVEFORM_NAMES[1] if playing == WAVEFORM_NAMES[0] else WAVEFORM_NAMES[0]
        # Overwrite in place: the running script names both slots, so the idle slot cannot
        # be deleted; writing a waveform that is not playing is allowed.
        self.gen.write_waveform(nxt, self._scaled(wf, self._gain_v()), info=wf.info())
        self._queued, self._queued_slot = wf, nxt
        return nxt

    def _plant_lag_s(self) -> float:
        lag = getattr(self.rig, "plant_lag_s", None)
        value = lag() if lag is not None else None
        return 0.0 if value is None else float(value)

    def switch(self, sleep=None, wait: bool = True):
        """Play the queued waveform; returns it.

        With phase-continuous switching (``capabilities.phase_continuous_switching`` and
        a slot written by ``queue``) this sends the script trigger: the change happens at
        the end of the record playing now, with no phase jump. ``wait`` True waits for it
        with ``sleep(dt_s)`` (default: the rig clock's) and raises InstrumentTimeout if
        the generator has not switched within three records; ``wait`` False returns at
        once and ``playing`` follows the generator. Otherwise the generator restarts with
        the queued waveform (``start``). Raises InputError when nothing is queued.
        """
        wf, nxt = self.queued, self._queued_slot
        if wf is None:
            raise InputError("switch", None, "a queued waveform (queue one first)")
        if nxt is None:
            self.start(wf)
            return wf
        gen = self.gen
        with self._starting("the switch to the next record"):
            gen.send_script_trigger(0)
        self.switches += 1
        if not wait:
            return wf
        # The switch happens at the end of the record playing now: wait for it.
        sleep = sleep or self.rig.clock.sleep
        record_s = self.current.record_s if self.current is not None else wf.record_s
        try:
            self._wait_switch(nxt, record_s, sleep)
        except Cancelled:
            # The trigger is out: the generator switches at the record boundary whatever
            # the job does. Wait for it (bounded, not cancellable) so that what the job
            # leaves is what plays, not a record about to change.
            try:
                self._wait_switch(nxt, record_s, self.rig.clock.sleep, give_up=True)
            except Exception:  # noqa: BLE001 - the cancel is what the caller hears
                pass
            raise
        self._follow_switch()
        return wf

    def _wait_switch(self, nxt: str, record_s: float, sleep, give_up: bool = False) -> None:
        """Sleep in eighths of a record until slot ``nxt`` plays. InstrumentTimeout after
        three records (plus the plant's lag); ``give_up``: return then instead, and at
        once when the generator no longer runs (STOP switched it off), following a plant
        that falls further behind by at most ``CANCELLED_SWITCH_EXTRA_LAG_S``."""
        waited = 0.0
        step = record_s / 8.0
        lag0_s = self._plant_lag_s() if give_up else 0.0
        while (now := self.gen.playing()) != nxt:
            if give_up and now is None:
                return
            # A simulated plant behind real time switches that much later (its read-back
            # is at the plant's time): its lag is allowed on top of the three records.
            lag_s = self._plant_lag_s()
            if give_up:
                lag_s = min(lag_s, lag0_s + CANCELLED_SWITCH_EXTRA_LAG_S)
            if waited > 3.0 * record_s + 1e-3 + lag_s:
                if give_up:
                    return
                raise InstrumentTimeout(f"generator did not switch to {nxt!r} within {waited:.4g} s")
            sleep(step)
            waited += step
        self._follow_switch()

    def _follow_switch(self) -> None:
        """Promote the queued waveform once its slot plays (after the script trigger)."""
        nxt = self._queued_slot
        if self._queued is None or nxt is None:
            return
        try:
            now = self.gen.playing()
        except Exception:  # noqa: BLE001 - asked again on the next read-out
            return
        if now == nxt:
            self.current, self._slot = self._queued, nxt
            self._queued = self._queued_slot = None

    def _starting(self, action: str, undo=None):
        """The lease's start gate around one start (a no-op without a lease)."""
        return self.lease.starting(action, undo) if self.lease is not None else contextlib.nullcontext()

    def _check_rate(self, wf) -> None:
        if not math.isclose(float(wf.sample_rate_hz), self.sample_rate_hz, rel_tol=1e-12):
            raise InputError("sample_rate_hz", wf.sample_rate_hz,
                             f"the DriveControl's {self.sample_rate_hz:g} S/s (make a DriveControl for this rate)")

    def _gain_v(self) -> float:
        return float(self.gen.gain_v())

    def _scaled(self, wf, gain_v: float) -> np.ndarray:
        # In pieces: a whole-record multiply and clip would hold the GIL for tens of ms.
        src = wf.samples_norm
        out = np.empty_like(src)
        ratio = wf.gain_v / gain_v
        for start in range(0, src.size, SYNTH_CHUNK_SAMPLES):
            piece = slice(start, start + SYNTH_CHUNK_SAMPLES)
            np.multiply(src[piece], ratio, out=out[piece])
            np.clip(out[piece], -1.0, 1.0, out=out[piece])
        return out

    def stop(self) -> None:
        """Switch the drive off (anything queued is dropped)."""
        try:
            self.gen.abort()
        finally:
            self.current = None
            self._queued = self._queued_slot = None

    def settle_s(self, q: float) -> float:
        """Time for the free cantilever to settle after a change (8Q normalized time units
        at the current frequency, eq. 15)."""
        f = self.current.freq_hz if self.current is not None else LAB.resonance_hz
        return settling_time_norm(q) / (2.0 * math.pi * f)
