"""Amplitude measurements the procedures share: a digitizer record of the photodiode,
its amplitude at the drive frequency, and waiting for steady state from the signal.

Amplitude here is the first-harmonic (lock-in) amplitude of the photodiode signal in
volts (peak, not RMS): a least-squares fit of ``c + a cos + b sin`` at the drive
frequency over whole cycles. It is robust to the photodiode noise and to the small
second-harmonic content of a bi-harmonic drive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afm_lab.acquisition import acquire_record
from afm_lab.analysis.lockin import fit_amplitude
from afm_lab.config.limits import FGEN_5421, LAB, SCOPE_5122, Z_CHAIN
from afm_lab.config.params import param

#: Digitizer range headroom over the expected peak (2 x peak x headroom <= range).
RANGE_HEADROOM = 1.3
#: Digitizer sample rate the procedures record the photodiode at (S/s): > 30 samples per
#: cycle near resonance, records of a few hundred cycles stay short.
PROCEDURE_DIGITIZER_RATE_HZ = 10e6
#: Bounds the procedures' fields share: a drive frequency below the generator's Nyquist
#: frequency; a length (Z step, amplitude, nm per V of photodiode signal) within the Z
#: range of the scanner.
MAX_DRIVE_FREQ_HZ = FGEN_5421.max_sample_rate_hz / 2
Z_RANGE_NM = Z_CHAIN.piezo_extension_nm


def digitizer_rate_param(what: str = "readings"):
    """The procedures' digitizer-rate field (one description for every procedure)."""
    return param(PROCEDURE_DIGITIZER_RATE_HZ, unit="S/s", label="digitizer rate", min=0, min_inclusive=False,
                 max=SCOPE_5122.max_sample_rate_hz,
                 help=f"digitizer sample rate of the {what}")


def photodiode_param(help: str = "amplitude conversion factor, from calibration"):
    """The procedures' photodiode conversion field (nm of amplitude per V)."""
    return param(LAB.photodiode_nm_per_v, unit="nm/V", label="amplitude conversion", min=0, min_inclusive=False,
                 max=Z_RANGE_NM,
                 help=help)


@dataclass
class AmplitudeReading:
    """One amplitude measurement: peak volts at the drive frequency and its standard
    error (from the fit residual), the record's start time and length."""

    amplitude_v: float
    stderr_v: float
    phase_rad: float
    t0_s: float
    n_cycles: float
    clipped: bool = False


def expected_amplitude_v(drive_v: float, photodiode_nm_per_v: float = LAB.photodiode_nm_per_v) -> float:
    """Rough photodiode amplitude (V peak) of the free cantilever driven at resonance with
    ``drive_v``: the lab drive gain (nm/V) over the photodiode factor (nm/V). A starting
    guess for the digitizer range, before anything has been measured."""
    return drive_v * LAB.drive_gain_nm_per_v / photodiode_nm_per_v


def choose_range_vpp(ranges_vpp, expected_peak_v: float, headroom: float = RANGE_HEADROOM) -> float:
    """Smallest digitizer range that holds ``expected_peak_v`` with ``headroom``."""
    ranges = sorted(float(r) for r in ranges_vpp)
    need = 2.0 * abs(expected_peak_v) * headroom
    for r in ranges:
        if r >= need:
            return r
    return ranges[-1]


class AmplitudeMeter:
    """Measures the photodiode amplitude at the drive frequency with the rig's digitizer.

    ``sample_rate_hz`` and ``cycles`` set each record; the vertical range adapts (a
    clipped record is repeated on the next larger range).
    """

    def __init__(self, rig, sample_rate_hz: float, cycles: int = 200, expected_peak_v: float = 2.0,
                 cancel=None, clock=None) -> None:
        self.rig = rig
        self.clock = clock if clock is not None else rig.clock
        self.sample_rate_hz = float(sample_rate_hz)
        self.cycles = int(cycles)
        self.ranges = tuple(sorted(float(r) for r in rig.digitizer.vertical_ranges_vpp()))
        self.range_vpp = choose_range_vpp(self.ranges, expected_peak_v)
        self.cancel = cancel
        self.records_taken = 0

    def n_samples(self, freq_hz: float, cycles: int | None = None) -> int:
        cycles = self.cycles if cycles is None else int(cycles)
        return max(64, int(round(cycles * self.sample_rate_hz / freq_hz)))

    def record(self, freq_hz: float, cycles: int | None = None):
        """Acquire a record of ``cycles`` drive cycles (adapting the range); returns the
        ``Record``."""
        n = self.n_samples(freq_hz, cycles)
        while True:
            rec = acquire_record(self.rig.digitizer, sample_rate_hz=self.sample_rate_hz, record_samples=n,
                                 vertical_range_vpp=self.range_vpp, clock=self.clock, cancel=self.cancel,
                                 poll_interval_s=max(n / self.sample_rate_hz / 4.0, 1e-5))
            self.records_taken += 1
            peak = float(np.max(np.abs(rec.volts))) if rec.n_samples else 0.0
            clipped = peak >= 0.995 * self.range_vpp / 2.0
            idx = self.ranges.index(self.range_vpp)
            if clipped and idx + 1 < len(self.ranges):
                self.range_vpp = self.ranges[idx + 1]
                continue
            # Shrink the range when the signal uses less than a fifth of it (resolution).
            if not clipped and idx > 0 and 2.0 * peak * RANGE_HEADROOM < self.ranges[idx - 1]:
                self.range_vpp = self.ranges[idx - 1]
            rec.meta["clipped"] = bool(clipped)
            return rec

    def read(self, freq_hz: float, cycles: int | None = None) -> AmplitudeReading:
        """One amplitude reading at ``freq_hz``."""
        rec = self.record(freq_hz, cycles)
        amp, phase, err = fit_amplitude(rec.volts, rec.sample_rate_hz, freq_hz, rec.t0_s)
        return AmplitudeReading(amp, err, phase, rec.t0_s, rec.n_samples * freq_hz / rec.sample_rate_hz,
                                bool(rec.meta.get("clipped", False)))

    def wait_steady(self, freq_hz: float, rel_tol: float = 2e-3, min_blocks: int = 2, max_blocks: int = 30,
                    cycles: int | None = None, check=None) -> tuple[AmplitudeReading, int, bool]:
        """Read blocks of ``cycles`` cycles until two consecutive amplitudes agree within
        ``rel_tol`` (or within 4 combined standard errors when noise dominates).

        Returns (last reading, blocks read, converged). ``check`` is called between blocks
        (the procedure's cancel point).
        """
        prev = None
        for i in range(1, max_blocks + 1):
            if check is not None:
                check()
            cur = self.read(freq_hz, cycles)
            if prev is not None and i >= min_blocks:
                diff = abs(cur.amplitude_v - prev.amplitude_v)
                noise = 4.0 * math.hypot(cur.stderr_v, prev.stderr_v)
                if diff <= max(rel_tol * max(cur.amplitude_v, 1e-12), noise):
                    return cur, i, True
            prev = cur
        return cur, max_blocks, False
