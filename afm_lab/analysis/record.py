"""One call from a digitizer record to its Z-step result (what ``afm-lab analyze record``
prints): band-pass, per-cycle amplitude, step detection, windows, lock-in at f and 2f."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afm_lab.analysis.amplitude import CycleAmplitudes, drive_frequency, per_cycle_amplitude
from afm_lab.analysis.filters import DEFAULT_ORDER, bandpass
from afm_lab.analysis.lockin import lockin
from afm_lab.analysis.steps import StepResult, step_response
from afm_lab.config.limits import LAB
from afm_lab.errors import InputError
from afm_lab.instruments.base import Record


@dataclass
class RecordAnalysis:
    """Everything ``analyze_record`` found; ``as_dict`` is the CLI's JSON."""

    freq_hz: float
    freq_source: str
    sample_rate_hz: float
    n_samples: int
    filtered: bool
    cycles: CycleAmplitudes
    step: StepResult
    lockin: dict

    def as_dict(self) -> dict:
        a = self.cycles.amplitude_v
        s = self.step
        return {
            "sample_rate_hz": self.sample_rate_hz,
            "n_samples": self.n_samples,
            "freq_hz": self.freq_hz,
            "freq_source": self.freq_source,
            "filtered": self.filtered,
            "cycles": {"n_cycles": self.cycles.n_cycles, "samples_per_cycle": self.cycles.samples_per_cycle,
                       "mean_v": float(a.mean()), "std_v": float(a.std()), "min_v": float(a.min()),
                       "max_v": float(a.max())},
            "step": {"method": s.step.method, "cycle": s.step.onset_cycle,
                     "time_s": float(self.cycles.time_s[s.step.onset_cycle]),
                     "change_point_cycle": s.step.change_point_cycle},
            "before": s.before.as_dict(),
            "after": s.after.as_dict(),
            "change_v": s.change,
            "step_nm": s.step_size,
            "sensitivity_v_per_nm": s.sensitivity,
            "lockin": self.lockin,
        }


def analyze_record(record: Record, freq_hz: float | None = None, bandwidth_hz: float | None = None,
                   order: int = DEFAULT_ORDER, apply_filter: bool = True, step_cycle: int | None = None,
                   step_time_s: float | None = None, window_cycles: int = LAB.step_window_cycles,
                   settle_cycles: int | None = None, gap_before_cycles: int = 0,
                   step_nm: float | None = None) -> RecordAnalysis:
    """Analyse a Z-step record. ``freq_hz`` None: estimated from the spectrum peak.
    ``step_cycle`` / ``step_time_s`` (s from the record start): manual step onset;
    otherwise detected. ``step_nm``: the Z step for the sensitivity (V/nm). Windows as in
    ``steps.step_response`` (clipped to the record). Raises InputError."""
    volts = np.asarray(record.volts, dtype=float)
    fs = float(record.sample_rate_hz)
    freq_hz, source = drive_frequency(volts, fs, freq_hz)
    x = bandpass(volts, fs, freq_hz, bandwidth_hz, order) if apply_filter else volts
    cycles = per_cycle_amplitude(x, fs, freq_hz)
    if step_time_s is not None:
        if step_cycle is not None:
            raise InputError("step_time_s", step_time_s, "either step_cycle or step_time_s, not both")
        if not (math.isfinite(step_time_s) and 0 < step_time_s < volts.size / fs):
            raise InputError("step_time_s", step_time_s, f"0 < t < {volts.size / fs:g} s")
        step_cycle = cycles.cycle_at_time(step_time_s)
    step = step_response(cycles.amplitude_v, step_cycle=step_cycle, window_cycles=window_cycles,
                         settle_cycles=settle_cycles, gap_before_cycles=gap_before_cycles, step_size=step_nm)
    li = {}
    for h in (1, 2):
        if h * freq_hz < fs / 2:
            r = lockin(volts, fs, freq_hz, harmonic=h)
            li[f"h{h}"] = {"freq_hz": r.freq_hz, "amplitude_v": r.amplitude, "phase_rad": r.phase_rad}
    return RecordAnalysis(float(freq_hz), source, fs, int(volts.size), bool(apply_filter), cycles, step, li)
