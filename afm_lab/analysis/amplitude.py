"""Per-cycle amplitude (Appendix B.1) and drive-frequency estimation.

B.1 takes, for each drive cycle, half the peak-to-peak of the filtered signal over a
window of ``round(fs / f)`` + 1 samples. With a non-integer number of samples per cycle
(25 MS/s / 294.9 kHz = 84.8) fixed windows would drift against the signal, so here cycle
k starts at sample ``floor(start + k * fs / f)`` and each window spans ``ceil(fs / f) + 1``
samples: it always holds one whole period plus one sample, as in B.1.

B.1 writes the amplitude as ``(|min| + max) / 2`` (or ``|min - max| / 2`` when the maximum
is negative); that is ``(max - min) / 2`` whenever the cycle crosses zero, which a
band-passed signal always does, so ``(max - min) / 2`` is used throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from afm_lab.analysis.checks import check_below_nyquist, check_sample_rate, check_signal
from afm_lab.errors import InputError


@dataclass
class CycleAmplitudes:
    """Half peak-to-peak amplitude of each drive cycle.

    ``amplitude_v[k]`` belongs to the cycle starting at sample ``start_samples[k]``
    (time ``time_s[k]`` relative to the first sample of the record).
    """

    amplitude_v: np.ndarray
    start_samples: np.ndarray
    samples_per_cycle: float
    sample_rate_hz: float
    freq_hz: float

    @property
    def n_cycles(self) -> int:
        return int(self.amplitude_v.size)

    @property
    def time_s(self) -> np.ndarray:
        return self.start_samples / self.sample_rate_hz

    def cycle_at_time(self, t_s: float) -> int:
        """Index of the cycle containing time ``t_s`` (s from the record start)."""
        k = int(math.floor(t_s * self.freq_hz))
        return min(max(k, 0), self.n_cycles - 1)


def _check(volts: np.ndarray, sample_rate_hz: float, freq_hz: float) -> np.ndarray:
    x = check_signal(volts)
    check_sample_rate(sample_rate_hz)
    check_below_nyquist("freq_hz", freq_hz, freq_hz, sample_rate_hz)
    return x


def per_cycle_amplitude(volts: np.ndarray, sample_rate_hz: float, freq_hz: float,
                        start_sample: int = 0) -> CycleAmplitudes:
    """Half peak-to-peak of every whole drive cycle in ``volts`` (vectorized).

    ``freq_hz`` is the drive (tapping) frequency; ``start_sample`` the first sample of
    cycle 0. Amplitude in the units of ``volts``. Raises InputError when fewer than one
    cycle fits.
    """
    x = _check(volts, sample_rate_hz, freq_hz)
    period = sample_rate_hz / freq_hz
    width = int(math.ceil(period)) + 1
    usable = x.size - int(start_sample) - width
    if start_sample < 0 or usable < 0:
        raise InputError("volts", x.size, f"at least one cycle ({width} samples) after sample {start_sample}")
    n_cycles = int(usable // period) + 1
    starts = (int(start_sample) + np.floor(np.arange(n_cycles) * period)).astype(np.int64)
    windows = sliding_window_view(x, width)[starts]  # (n_cycles, width) view gathered once
    amplitude = 0.5 * (windows.max(axis=1) - windows.min(axis=1))
    return CycleAmplitudes(amplitude_v=amplitude, start_samples=starts, samples_per_cycle=period,
                           sample_rate_hz=float(sample_rate_hz), freq_hz=float(freq_hz))


def drive_frequency(volts: np.ndarray, sample_rate_hz: float, freq_hz: float | None) -> tuple[float, str]:
    """The drive frequency to analyse at and where it came from: ``(freq_hz, "given")``,
    or when ``freq_hz`` is None ``(estimate_frequency(volts, sample_rate_hz), "estimated")``.
    Raises InputError naming freq_hz for a given frequency outside (0, Nyquist)."""
    if freq_hz is None:
        return estimate_frequency(volts, sample_rate_hz), "estimated"
    check_below_nyquist("freq_hz", freq_hz, freq_hz, sample_rate_hz)
    return freq_hz, "given"


def estimate_frequency(volts: np.ndarray, sample_rate_hz: float, min_hz: float = 0.0) -> float:
    """Frequency (Hz) of the strongest spectral line above ``min_hz`` (Hann window,
    parabolic interpolation of the log magnitude; accuracy a small fraction of fs/N)."""
    x = np.asarray(volts, dtype=float)
    if x.ndim != 1 or x.size < 16:
        raise InputError("volts", x.shape, "a 1-D array of at least 16 samples")
    spec = np.abs(np.fft.rfft((x - x.mean()) * np.hanning(x.size)))
    freqs = np.fft.rfftfreq(x.size, 1.0 / sample_rate_hz)
    spec[freqs <= min_hz] = 0.0
    spec[0] = 0.0
    k = int(np.argmax(spec))
    if 0 < k < spec.size - 1 and spec[k - 1] > 0 and spec[k + 1] > 0:
        a, b, c = np.log(spec[k - 1]), np.log(spec[k]), np.log(spec[k + 1])
        denom = a - 2 * b + c
        delta = 0.5 * (a - c) / denom if denom != 0 else 0.0
    else:
        delta = 0.0
    return float((k + delta) * sample_rate_hz / x.size)
