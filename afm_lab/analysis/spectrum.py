"""Power spectrum of a record around the drive's harmonics (the Acquisition panel's
spectrum view).

Welch's method (``scipy.signal.welch``, Hann window, half-overlapping segments) in
pieces of at most ``PIECE_SAMPLES`` samples, averaged: a 4 M-sample record never makes
whole-record temporaries. ``scaling="spectrum"``: a steady tone of amplitude A (peak)
reads A^2 / 2 V^2, i.e. ``20 log10(A / sqrt(2))`` dB re 1 V rms (dBV).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import welch

from afm_lab.analysis.checks import check_below_nyquist, check_sample_rate, check_signal
from afm_lab.errors import InputError

#: Samples per Welch call (each piece holds many segments).
PIECE_SAMPLES = 1 << 20
#: Longest segment: 65 536 samples (381 Hz resolution at 25 MS/s, a few tens of
#: averages on a 1 M-sample record).
MAX_SEGMENT_SAMPLES = 1 << 16
#: Power floor for the dB scale (1e-20 V^2 = -200 dBV): a zero bin stays finite.
FLOOR_V2 = 1e-20
#: Range shown below the strongest line (dB): beyond any digitizer's dynamic range (a
#: 14-bit card has about 86 dB), so a noiseless simulated record's window leakage does
#: not stretch the scale to the floor.
DYNAMIC_RANGE_DB = 150.0


@dataclass
class HarmonicSpectrum:
    """Power spectrum from 0 Hz to ``span_hz``: ``freq_hz`` (Hz) and ``power_dbv`` (dB re
    1 V rms) per bin; ``harmonics`` the drive's harmonics in the span as (n, n f in Hz);
    ``resolution_hz`` the bin width."""

    freq_hz: np.ndarray
    power_dbv: np.ndarray
    drive_hz: float
    harmonics: list[tuple[int, float]]
    resolution_hz: float

    def peak_near(self, line_hz: float, half_width_hz: float | None = None) -> float:
        """Frequency (Hz) of the strongest bin within ``half_width_hz`` (default a tenth
        of the drive frequency) of ``line_hz``."""
        w = 0.1 * self.drive_hz if half_width_hz is None else half_width_hz
        sel = np.abs(self.freq_hz - line_hz) <= w
        if not sel.any():
            raise InputError("line_hz", line_hz, f"within the spectrum (0 to {self.freq_hz[-1]:g} Hz)")
        i = np.flatnonzero(sel)[int(np.argmax(self.power_dbv[sel]))]
        return float(self.freq_hz[i])


def harmonic_spectrum(volts: np.ndarray, sample_rate_hz: float, drive_hz: float, n_harmonics: int = 4,
                      max_bins: int = 8192) -> HarmonicSpectrum:
    """Welch power spectrum (dBV) of ``volts`` (V, sampled at ``sample_rate_hz``) from 0 Hz
    to ``n_harmonics + 0.5`` times the drive frequency ``drive_hz`` (or Nyquist), floored
    ``DYNAMIC_RANGE_DB`` below its strongest bin, in at most ``max_bins`` bins (the
    segment is shortened to fit). Raises InputError for a drive frequency outside
    (0, Nyquist), fewer than 16 samples or ``n_harmonics`` < 1."""
    x = check_signal(volts)
    check_sample_rate(sample_rate_hz)
    check_below_nyquist("drive_hz", drive_hz, drive_hz, sample_rate_hz)
    if isinstance(n_harmonics, bool) or not isinstance(n_harmonics, (int, np.integer)) or n_harmonics < 1:
        raise InputError("n_harmonics", n_harmonics, "an integer >= 1")
    if x.size < 16:
        raise InputError("volts", x.size, ">= 16 samples")
    nyquist = sample_rate_hz / 2
    span_hz = min(nyquist, (n_harmonics + 0.5) * drive_hz)
    # the longest power-of-two segment that fits the record and gives <= max_bins bins
    fit = max_bins * sample_rate_hz / span_hz
    seg = 1 << int(math.floor(math.log2(max(16.0, min(x.size, MAX_SEGMENT_SAMPLES, fit)))))
    piece = max(seg, PIECE_SAMPLES // seg * seg)
    total = None
    weight = 0
    for i0 in range(0, x.size - seg + 1, piece):
        chunk = x[i0:i0 + piece + seg // 2]  # overlap the next piece by half a segment
        if chunk.size < seg:
            break
        f, p = welch(chunk, fs=sample_rate_hz, window="hann", nperseg=seg, noverlap=seg // 2,
                     scaling="spectrum", detrend="constant")
        n_seg = 1 + (chunk.size - seg) // (seg // 2)
        total = p * n_seg if total is None else total + p * n_seg
        weight += n_seg
    assert total is not None  # x.size >= seg
    keep = f <= span_hz
    power = total[keep] / weight
    harmonics = [(n, n * drive_hz) for n in range(1, n_harmonics + 1) if n * drive_hz < min(span_hz, nyquist)]
    floor = max(FLOOR_V2, float(power.max()) * 10.0 ** (-DYNAMIC_RANGE_DB / 10.0))
    return HarmonicSpectrum(f[keep], 10.0 * np.log10(np.maximum(power, floor)), float(drive_hz), harmonics,
                            float(sample_rate_hz / seg))
