"""Digital lock-in: amplitude and phase of the drive frequency and its harmonics.

For ``v(t) = A cos(2 pi n f t + phi)`` the complex demodulate ``(2/N) sum v exp(-j 2 pi n f t)``
over a whole number of drive cycles is ``A exp(j phi)``. Time zero is the first sample of
the array. ``lockin`` gives one value for the whole record; ``lockin_series`` one value per
block of cycles (the amplitude envelope, e.g. across a Z step); ``fit_amplitude`` the
same first-harmonic amplitude by least squares, with its standard error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afm_lab.analysis.checks import check_below_nyquist, check_sample_rate, check_signal
from afm_lab.errors import InputError


@dataclass
class LockinResult:
    """Amplitude (units of the input, peak) and phase (rad, cosine reference) at ``harmonic``
    times the drive frequency; arrays for ``lockin_series``, floats for ``lockin``."""

    harmonic: int
    freq_hz: float
    amplitude: np.ndarray | float
    phase_rad: np.ndarray | float
    time_s: np.ndarray | float


def _check(volts, sample_rate_hz, freq_hz, harmonic):
    x = check_signal(volts)
    check_sample_rate(sample_rate_hz)
    if isinstance(harmonic, bool) or not isinstance(harmonic, (int, np.integer)) or harmonic < 1:
        raise InputError("harmonic", harmonic, "an integer >= 1")
    check_below_nyquist("freq_hz", freq_hz, harmonic * freq_hz, sample_rate_hz, "harmonic * f")
    return x


def lockin(volts: np.ndarray, sample_rate_hz: float, freq_hz: float, harmonic: int = 1) -> LockinResult:
    """Amplitude and phase at ``harmonic * freq_hz`` over the largest whole number of drive
    cycles in the record (at least one cycle needed)."""
    x = _check(volts, sample_rate_hz, freq_hz, harmonic)
    period = sample_rate_hz / freq_hz
    n_cycles = int(x.size // period)
    if n_cycles < 1:
        raise InputError("volts", x.size, f"at least one cycle ({period:.1f} samples)")
    n = int(round(n_cycles * period))
    n = min(n, x.size)
    t = np.arange(n) / sample_rate_hz
    z = 2.0 / n * np.dot(x[:n], np.exp(-2j * np.pi * harmonic * freq_hz * t))
    return LockinResult(harmonic, float(harmonic * freq_hz), float(abs(z)), float(np.angle(z)), float(t[-1] / 2))


def lockin_series(volts: np.ndarray, sample_rate_hz: float, freq_hz: float, harmonic: int = 1,
                  cycles_per_point: int = 10) -> LockinResult:
    """Amplitude and phase per block of ``cycles_per_point`` drive cycles (vectorized).

    Blocks start at whole-cycle boundaries rounded to samples; ``time_s`` is each block's
    centre. Phase is relative to the record's first sample.
    """
    x = _check(volts, sample_rate_hz, freq_hz, harmonic)
    if isinstance(cycles_per_point, bool) or not isinstance(cycles_per_point, (int, np.integer)) or cycles_per_point < 1:
        raise InputError("cycles_per_point", cycles_per_point, "an integer >= 1")
    period = sample_rate_hz / freq_hz
    block = int(round(cycles_per_point * period))
    n_blocks = x.size // block
    if n_blocks < 1:
        raise InputError("volts", x.size, f"at least {block} samples ({cycles_per_point} cycles)")
    t = np.arange(n_blocks * block) / sample_rate_hz
    prod = x[: n_blocks * block] * np.exp(-2j * np.pi * harmonic * freq_hz * t)
    z = 2.0 / block * prod.reshape(n_blocks, block).sum(axis=1)
    centres = (np.arange(n_blocks) * block + block / 2) / sample_rate_hz
    return LockinResult(harmonic, float(harmonic * freq_hz), np.abs(z), np.angle(z), centres)


def fit_amplitude(volts: np.ndarray, sample_rate_hz: float, freq_hz: float, t0_s: float = 0.0) -> tuple[float, float, float]:
    """First-harmonic amplitude (peak, same units as ``volts``), phase (rad) and the
    amplitude's standard error, by linear least squares at ``freq_hz``.

    Unlike :func:`lockin` (a demodulation over whole cycles) this fits an offset too,
    takes any record length and phase reference ``t0_s``, and gives the standard error
    from the fit residual, which the procedures' steady-state test needs to tell
    settling from noise. Same phase convention as :func:`lockin`."""
    v = np.asarray(volts, dtype=float)
    n = v.size
    if n < 8:
        raise InputError("record samples", n, ">= 8 samples")
    t = t0_s + np.arange(n) / float(sample_rate_hz)
    w = 2.0 * math.pi * float(freq_hz) * t
    c, s = np.cos(w), np.sin(w)
    design = np.column_stack([np.ones(n), c, s])
    coef, *_ = np.linalg.lstsq(design, v, rcond=None)
    resid = v - design @ coef
    sigma = float(np.sqrt(np.sum(resid**2) / max(n - 3, 1)))
    amp = float(math.hypot(coef[1], coef[2]))
    phase = float(math.atan2(-coef[2], coef[1]))
    stderr = sigma * math.sqrt(2.0 / n)
    return amp, phase, stderr


#: Samples demodulated per numpy call by ``CycleLockin.of`` (a 4 M-sample record is done
#: in pieces: each call stays short and the temporaries small).
PIECE_SAMPLES = 1 << 18


@dataclass
class CycleLockin:
    """Running sums of the complex demodulates of a record, cycle by cycle, so that the
    lock-in over any section of whole drive cycles costs two look-ups (a selection
    dragged over a 4 M-sample record is read without touching the samples).

    Cycle k spans samples ``starts[k]:starts[k + 1]``, ``starts[k] = floor(k fs / f)``;
    ``sums[h][k]`` is the sum of ``v exp(-j 2 pi n f t)`` over cycles 0..k-1 for
    ``harmonics[h]`` = n, with t from the record's first sample (the phase reference of
    :func:`lockin`)."""

    freq_hz: float
    sample_rate_hz: float
    harmonics: tuple[int, ...]
    starts: np.ndarray
    sums: np.ndarray  # (len(harmonics), n_cycles + 1) complex

    @property
    def n_cycles(self) -> int:
        return int(self.starts.size - 1)

    @classmethod
    def of(cls, volts: np.ndarray, sample_rate_hz: float, freq_hz: float,
           harmonics: tuple[int, ...] = (1, 2)) -> "CycleLockin":
        """Demodulate ``volts`` (V) sampled at ``sample_rate_hz`` at ``harmonics`` times
        ``freq_hz`` (Hz), by whole cycles, in pieces of ``PIECE_SAMPLES`` samples. Raises
        InputError for a harmonic at or above Nyquist or a record shorter than a cycle."""
        x = None
        for n in harmonics:
            x = _check(volts, sample_rate_hz, freq_hz, n)
        if x is None:
            raise InputError("harmonics", harmonics, "at least one harmonic")
        period = sample_rate_hz / freq_hz
        n_cycles = int(x.size // period)
        if n_cycles < 1:
            raise InputError("volts", x.size, f"at least one cycle ({period:.1f} samples)")
        starts = np.floor(np.arange(n_cycles + 1) * period).astype(np.int64)
        end = int(starts[-1])
        sums = np.zeros((len(harmonics), n_cycles + 1), dtype=complex)
        running = np.zeros(len(harmonics), dtype=complex)  # sum over samples before the piece
        w = 2 * np.pi * freq_hz / sample_rate_hz
        for i0 in range(0, end, PIECE_SAMPLES):
            i1 = min(end, i0 + PIECE_SAMPLES)
            # cycle boundaries b in (i0, i1]: the prefix sum up to sample b - 1
            k_lo, k_hi = np.searchsorted(starts, [i0 + 1, i1 + 1], side="left")
            at = starts[k_lo:k_hi] - i0 - 1
            base = np.exp(-1j * w * np.arange(i0, i1))
            ref = base
            for h, n in enumerate(harmonics):
                if h:
                    ref = base ** n if n != harmonics[h - 1] + 1 else ref * base
                cs = np.cumsum(x[i0:i1] * ref)
                sums[h, k_lo:k_hi] = running[h] + cs[at]
                running[h] += cs[-1]
        return cls(float(freq_hz), float(sample_rate_hz), tuple(int(n) for n in harmonics), starts, sums)

    def cycles_in(self, i0: int, i1: int) -> tuple[int, int]:
        """The whole cycles (k0, k1: cycles k0..k1-1) inside samples ``i0:i1``; at least one
        (the nearest) when the section is shorter than a cycle."""
        k0 = int(np.searchsorted(self.starts, i0, side="left"))
        k1 = int(np.searchsorted(self.starts, i1, side="right")) - 1
        k0 = min(max(k0, 0), self.n_cycles - 1)
        k1 = min(max(k1, k0 + 1), self.n_cycles)
        return k0, k1

    def over(self, i0: int = 0, i1: int | None = None) -> list[LockinResult]:
        """Amplitude (V, peak) and phase (rad) at each harmonic over the whole cycles inside
        samples ``i0:i1`` (default the whole record), as :func:`lockin` gives for them."""
        k0, k1 = self.cycles_in(int(i0), self.starts[-1] if i1 is None else int(i1))
        n = int(self.starts[k1] - self.starts[k0])
        mid_s = 0.5 * (self.starts[k0] + self.starts[k1] - 1) / self.sample_rate_hz
        out = []
        for h, harmonic in enumerate(self.harmonics):
            z = 2.0 / n * (self.sums[h, k1] - self.sums[h, k0])
            out.append(LockinResult(harmonic, harmonic * self.freq_hz, float(abs(z)), float(np.angle(z)),
                                    float(mid_s)))
        return out
