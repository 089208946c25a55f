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
"""

from __future__ import annotations

import math

import numpy as np

from afm_lab.config.limits import FGEN_5421, LAB
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.errors import InstrumentTimeout
from afm_lab.sim.linear import settling_time_norm

WAVEFORM_NAMES = ("drivea", "driveb")
SCRIPT_NAME = "burst"


class DriveControl:
    """Loads and switches bi-harmonic drive records on ``rig.generator``.

    ``sample_rate_hz`` and ``n_samples`` set every record (their ratio is the frequency
    resolution, 100 Hz by default as in the thesis's 0.1 kHz sweeps); ``gain_headroom``
    multiplies the first record's peak when the gain is chosen, so later records with a
    slightly larger peak (larger B) still switch without a restart.
    """

    def __init__(self, rig, sample_rate_hz: float = FGEN_5421.max_sample_rate_hz / 10,
                 n_samples: int = LAB.drive_record_samples // 10, gain_headroom: float = 1.0) -> None:
        self.rig = rig
        self.gen = rig.generator
        self.caps = self.gen.capabilities
        self.sample_rate_hz = float(sample_rate_hz)
        self.n_samples = int(n_samples)
        self.gain_headroom = float(gain_headroom)
        self.current = None  # Waveform playing (or about to play)
        self._slot = None  # name of the waveform slot playing
        self.restarts = 0
        self.switches = 0

    # -- design ----------------------------------------------------------------------------
    def design(self, freq_hz: float, drive_v: float, B: float = 0.0):
        """Design (and check against the generator's limits) one record; nothing is loaded."""
        return design_biharmonic(freq_hz, drive_v, B, sample_rate_hz=self.sample_rate_hz,
                                 n_samples=self.n_samples, memory_samples=int(self.gen.memory_samples()),
                                 output_limit_v=float(self.gen.output_limit_v()))

    @property
    def running(self) -> bool:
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
        sleep = sleep or self.rig.clock.sleep
        can_switch = (self.caps.scripting and self.caps.phase_continuous_switching and self.running
                      and self.current is not None and wf.peak_v <= self._gain_v() * (1 + 1e-12))
        if can_switch:
            self._switch(wf, sleep)
        else:
            self._restart(wf)
        self.current = wf
        return wf

    def _gain_v(self) -> float:
        return float(self.gen.gain_v())

    def _scaled(self, wf, gain_v: float) -> np.ndarray:
        return np.clip(wf.samples_norm * (wf.gain_v / gain_v), -1.0, 1.0)

    def _restart(self, wf) -> None:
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
        if self.caps.scripting:
            for name in WAVEFORM_NAMES:
                gen.write_waveform(name, samples)
            gen.write_script(burst_script(WAVEFORM_NAMES, trigger=0, script_name=SCRIPT_NAME))
            gen.initiate(SCRIPT_NAME)
        else:
            gen.write_waveform(WAVEFORM_NAMES[0], samples)
            gen.initiate(None)
        self._slot = WAVEFORM_NAMES[0]
        self.restarts += 1

    def _switch(self, wf, sleep) -> None:
        gen = self.gen
        playing = gen.playing() or self._slot
        nxt = WAVEFORM_NAMES[1] if playing == WAVEFORM_NAMES[0] else WAVEFORM_NAMES[0]
        gen.write_waveform(nxt, self._scaled(wf, self._gain_v()))
        gen.send_script_trigger(0)
        # The switch happens at the end of the record playing now: wait for it.
        record_s = self.current.record_s if self.current is not None else wf.record_s
        waited = 0.0
        step = record_s / 8.0
        while gen.playing() != nxt:
            if waited > 3.0 * record_s + 1e-3:
                raise InstrumentTimeout(f"generator did not switch to {nxt!r} within {waited:.4g} s")
            sleep(step)
            waited += step
        self._slot = nxt
        self.switches += 1

    def stop(self) -> None:
        """Switch the drive off."""
        try:
            self.gen.abort()
        finally:
            self.current = None

    def settle_s(self, q: float) -> float:
        """Time for the free cantilever to settle after a change (8Q normalized time units
        at the current frequency, eq. 15)."""
        f = self.current.freq_hz if self.current is not None else LAB.resonance_hz
        return settling_time_norm(q) / (2.0 * math.pi * f)
