"""Phase-continuous drive records: the ``Waveform`` dataclass, frequency quantization to a
whole number of cycles per record (thesis section 3.3.3.1: f = cycles * fs / N), record
length choice, synthesis from harmonics and the true peak of a harmonic sum.

Convention (the physics engine's): a drive is sum_n a_n cos(n w t + phi_n), harmonics are
``(n, amplitude_v, phase_rad)`` with amplitude_v >= 0 and phase in (-pi, pi].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from afm_lab.config.limits import FGEN_5421, FgenLimits
from afm_lab.drive.limits import (
    check_memory_samples,
    check_nyquist,
    check_positive,
    largest_record_samples,
)
from afm_lab.errors import InputError, LimitExceeded

Harmonic = tuple[int, float, float]


@dataclass(frozen=True, eq=False)
class Waveform:
    """One designed drive record, ready for a generator.

    A ``Waveform`` is checked when it is made (``build_waveform``: every limit) but its
    samples are synthesized only when ``samples_norm`` is first read, on the thread that
    loads it: designing (and so validating) a drive costs no O(N) work, which keeps the
    GUI thread's form checks short. ``samples_ready`` says whether they exist yet.

    ``samples_norm`` (float64 in [-1, 1]) times ``gain_v`` gives volts; ``gain_v`` is the
    true peak of the designed continuous waveform (``peak_v`` is the same number).
    ``freq_hz`` is the quantized frequency (``cycles`` whole cycles in ``n_samples``
    samples at ``sample_rate_hz``). ``harmonics`` are (n, amplitude_v, phase_rad) with
    cos(n w t + phase). ``B`` is the signed ratio of the 2nd to the 1st harmonic
    amplitude (eq. 22; negative when the 2nd harmonic is in anti-phase), ``max_B`` the
    largest B of the same sign that keeps this A within ``output_limit_v`` (eq. 23, exact),
    ``max_drive_v`` the largest first-harmonic amplitude A for this B.
    """

    name: str
    gain_v: float
    sample_rate_hz: float
    freq_hz: float
    requested_freq_hz: float
    freq_error_hz: float
    cycles: int
    n_samples: int
    peak_v: float
    harmonics: tuple[Harmonic, ...]
    B: float
    max_B: float
    max_drive_v: float
    output_limit_v: float
    #: The synthesized record (None until ``samples_norm`` is first read).
    _samples: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def samples_norm(self) -> np.ndarray:
        """The record normalized to the true peak (float64 in [-1, 1], ``n_samples``
        long), synthesized on first use and kept. Two threads reading it at once may both
        synthesize; the results are identical."""
        samples = self._samples
        if samples is None:
            samples = normalized_samples(self.harmonics, self.cycles, self.n_samples, self.peak_v)
            object.__setattr__(self, "_samples", samples)  # a cache, not a change of value
        return samples

    @property
    def samples_ready(self) -> bool:
        """True once ``samples_norm`` has been synthesized."""
        return self._samples is not None

    def info(self) -> dict:
        """What this record holds, as a generator stores it with the samples
        (``WaveformGenerator.write_waveform(..., info=)``) and reports it back in
        ``playback()``: name, frequency (Hz), first-harmonic amplitude (V), B, harmonics
        ``[n, amplitude_v, phase_rad]``, sample rate and length."""
        first = next((h for h in self.harmonics if h[0] == 1), None)
        return {
            "record": self.name,
            "freq_hz": float(self.freq_hz),
            "drive_v": float(first[1]) if first is not None else float(self.peak_v),
            "B": float(self.B),
            "harmonics": [[int(h[0]), float(h[1]), float(h[2])] for h in self.harmonics],
            "sample_rate_hz": float(self.sample_rate_hz),
            "n_samples": int(self.n_samples),
        }

    def volts(self) -> np.ndarray:
        """The record in volts (samples_norm * gain_v)."""
        return self.samples_norm * self.gain_v

    @property
    def drive_v(self) -> float:
        """First-harmonic amplitude A in volts (0 if there is none)."""
        return first_harmonic_amplitude(self.harmonics)

    @property
    def record_s(self) -> float:
        """Duration of one record in seconds."""
        return self.n_samples / self.sample_rate_hz

    @property
    def samples_per_cycle(self) -> float:
        return self.n_samples / self.cycles

    def as_dict(self) -> dict:
        """Settings snapshot (everything but the samples)."""
        return {
            "name": self.name,
            "gain_v": self.gain_v,
            "peak_v": self.peak_v,
            "sample_rate_hz": self.sample_rate_hz,
            "freq_hz": self.freq_hz,
            "requested_freq_hz": self.requested_freq_hz,
            "freq_error_hz": self.freq_error_hz,
            "cycles": self.cycles,
            "n_samples": self.n_samples,
            "harmonics": [list(h) for h in self.harmonics],
            "drive_v": self.drive_v,
            "B": self.B,
            "max_B": self.max_B,
            "max_drive_v": self.max_drive_v,
            "output_limit_v": self.output_limit_v,
        }


# --------------------------------------------------------------------- harmonics helpers


def wrap_phase(phase_rad: float) -> float:
    """Phase wrapped to (-pi, pi]."""
    wrapped = math.remainder(float(phase_rad), 2 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def normalize_harmonics(harmonics: Iterable) -> tuple[Harmonic, ...]:
    """Check and tidy ``(n, amplitude, phase_rad)`` triples: n whole >= 1 and unique,
    finite numbers; a negative amplitude becomes a positive one with phase + pi; zero
    amplitudes are dropped; sorted by n. Raises InputError."""
    out: dict[int, Harmonic] = {}
    try:
        items = [tuple(h) for h in harmonics]
    except TypeError:
        raise InputError("harmonics", harmonics, "a list of (n, amplitude, phase_rad)") from None
    for item in items:
        if len(item) != 3:
            raise InputError("harmonics", item, "each harmonic is (n, amplitude, phase_rad)")
        n, amp, phase = item
        if isinstance(n, bool) or not float(n).is_integer() or n < 1:
            raise InputError("harmonic n", n, "a whole number >= 1")
        amp, phase = float(amp), float(phase)
        if not (math.isfinite(amp) and math.isfinite(phase)):
            raise InputError(f"harmonic {int(n)} amplitude/phase", (amp, phase), "finite numbers")
        if int(n) in out:
            raise InputError("harmonic n", int(n), "each harmonic number at most once")
        if amp < 0:
            amp, phase = -amp, phase + math.pi
        if amp == 0:
            continue
        out[int(n)] = (int(n), amp, wrap_phase(phase))
    if not out:
        raise InputError("harmonics", items, "at least one harmonic with a non-zero amplitude")
    return tuple(out[n] for n in sorted(out))


def first_harmonic_amplitude(harmonics: Iterable[Harmonic]) -> float:
    for n, amp, _ in harmonics:
        if n == 1:
            return amp
    return 0.0


def signed_B(harmonics: Iterable[Harmonic]) -> float:
    """Ratio a2/a1 signed by the relative phase psi = phi2 - 2 phi1: negative when the
    2nd harmonic is closer to anti-phase (eq. 22 with B < 0). 0 without a 2nd harmonic."""
    h = {n: (a, p) for n, a, p in harmonics}
    if 2 not in h or 1 not in h:
        return 0.0
    (a1, p1), (a2, p2) = h[1], h[2]
    psi = wrap_phase(p2 - 2 * p1)
    return (a2 / a1) * (1.0 if abs(psi) <= math.pi / 2 else -1.0)


def evaluate(harmonics: Iterable[Harmonic], theta) -> np.ndarray:
    """sum_n a_n cos(n theta + phi_n) at phase(s) ``theta`` (rad of the fundamental)."""
    theta = np.asarray(theta, dtype=float)
    total = np.zeros_like(theta)
    for n, amp, phase in harmonics:
        total = total + amp * np.cos(n * theta + phase)
    return total


def true_peak(harmonics: Iterable[Harmonic]) -> float:
    """max |sum_n a_n cos(n theta + phi_n)| over the continuous period (not the samples,
    not the sum of amplitudes): a dense grid, then a bounded refinement."""
    harmonics = tuple(harmonics)
    top = max(n for n, _, _ in harmonics)
    grid_n = 2048 * top
    theta = np.arange(grid_n) * (2 * math.pi / grid_n)
    values = np.abs(evaluate(harmonics, theta))
    best = int(np.argmax(values))
    step = 2 * math.pi / grid_n
    res = minimize_scalar(
        # math on one phase: numpy's per-call overhead made this most of a design's time
        lambda t: -abs(sum(a * math.cos(n * t + p) for n, a, p in harmonics)),
        bounds=(theta[best] - step, theta[best] + step),
        method="bounded",
        options={"xatol": 1e-12},
    )
    return max(float(values[best]), -float(res.fun))


def _with_B(harmonics: tuple[Harmonic, ...], b: float) -> tuple[Harmonic, ...]:
    """The same drive with the 2nd harmonic set to |b| * a1, keeping the relative phase
    psi of ``harmonics`` (or psi = 0 if there is no 2nd harmonic); b < 0 flips it."""
    h = {n: (a, p) for n, a, p in harmonics}
    a1, p1 = h[1]
    psi = wrap_phase(h[2][1] - 2 * p1) if 2 in h else 0.0
    if 2 in h and abs(psi) > math.pi / 2:
        psi = wrap_phase(psi + math.pi)  # reference phase of a positive B
    phase2 = 2 * p1 + psi + (math.pi if b < 0 else 0.0)
    h[2] = (abs(b) * a1, wrap_phase(phase2))
    return tuple((n, a, p) for n, (a, p) in sorted(h.items()) if a > 0)


def max_B_for(harmonics: tuple[Harmonic, ...], output_limit_v: float) -> float:
    """Largest |B| (same sign as the present B; + if none) whose true peak stays within
    ``output_limit_v`` with A and every other harmonic as given (exact eq. 23: for
    A[cos + B cos 2] it is limit/A - 1). NaN if A alone already breaks the limit or there
    is no first harmonic."""
    a1 = first_harmonic_amplitude(harmonics)
    if a1 <= 0:
        return float("nan")
    sign = -1.0 if signed_B(harmonics) < 0 else 1.0
    orders = {n for n, _, _ in harmonics}
    h = {n: p for n, _, p in harmonics}
    if orders <= {1, 2} and (2 not in h or abs(math.sin(h[2] - 2 * h[1])) < 1e-15):
        # A[cos + B cos 2] peaks at A(1 + |B|) (at cos = +-1), so eq. 23 exactly.
        return float("nan") if a1 > output_limit_v else sign * (output_limit_v / a1 - 1.0)
    at_zero = true_peak(_with_B(harmonics, 0.0))
    if at_zero > output_limit_v:
        return float("nan")
    others = sum(a for n, a, _ in harmonics if n != 2)
    b_hi = (output_limit_v + others) / a1 + 1.0  # peak >= b a1 - others > limit here
    if not math.isfinite(b_hi):
        return sign * math.inf
    f = lambda b: true_peak(_with_B(harmonics, sign * b)) - output_limit_v  # noqa: E731
    if f(b_hi) <= 0:
        return sign * b_hi
    return sign * brentq(f, 0.0, b_hi, xtol=1e-12, rtol=1e-12)


# ----------------------------------------------------------------------- records


def quantize_frequency(
    freq_hz: float, sample_rate_hz: float, n_samples: int
) -> tuple[float, int]:
    """(actual_freq_hz, cycles): the nearest frequency with a whole number of cycles in a
    record of ``n_samples`` at ``sample_rate_hz`` (S/s). Raises InputError for a frequency
    or rate that is not a finite number > 0, LimitExceeded below one cycle or when the
    cycle count overflows (a vanishing rate)."""
    freq = check_positive("freq_hz", freq_hz)
    rate = check_positive("sample_rate_hz", sample_rate_hz)
    resolution = rate / n_samples
    if not math.isfinite(freq / resolution):  # a rate so low that no record length helps
        raise LimitExceeded("sample_rate_hz", sample_rate_hz, f"a rate that gives freq_hz={freq:g} a finite "
                            f"number of cycles in {n_samples} samples")
    cycles = int(round(freq / resolution))
    if cycles < 1:
        raise LimitExceeded(
            "freq_hz", freq_hz,
            f">= {0.5 * resolution:g} Hz (half a cycle per record: fs/N = {resolution:g} Hz)",
        )
    return cycles * float(sample_rate_hz) / n_samples, cycles


def choose_record_length(
    freq_hz: float,
    sample_rate_hz: float,
    memory_samples: int | None = None,
    *,
    max_samples: int | None = None,
    min_samples: int | None = None,
    minimize_error: bool = True,
    fgen: FgenLimits = FGEN_5421,
) -> int:
    """A record length N for ``freq_hz``: a multiple of the waveform quantum, at least
    ``min_samples`` (default the card's minimum), at most ``max_samples`` and the largest
    N whose switching buffers fit in ``memory_samples``. With ``minimize_error`` the N of
    smallest quantized-frequency error (ties: the longest); otherwise the longest N."""
    freq = check_positive("freq_hz", freq_hz)
    rate = check_positive("sample_rate_hz", sample_rate_hz)
    memory = check_memory_samples(memory_samples, fgen)
    q = fgen.waveform_quantum_samples
    hi = largest_record_samples(memory, fgen)
    if max_samples is not None:
        hi = min(hi, int(max_samples) - int(max_samples) % q)
    lo = max(fgen.min_waveform_samples, int(min_samples or 0))
    lo += (-lo) % q
    if lo > hi:
        raise LimitExceeded("min_samples", min_samples, f"<= {hi} samples (largest N that fits)")
    if not minimize_error:
        return hi
    n = np.arange(lo, hi + 1, q, dtype=np.int64)
    cycles = np.maximum(np.rint(freq * n / rate), 1.0)
    err = np.abs(cycles * rate / n - freq)
    tol = 1e-12 * freq
    best = np.flatnonzero(err <= err.min() + tol)
    return int(n[best[-1]])


#: Samples per piece of the synthesis: each numpy call on a piece holds the GIL well
#: under a millisecond, so a worker synthesizing a long record never stalls the Z loop
#: or the GUI thread (a whole 1 M-sample ``np.cos`` holds it for tens of ms).
SYNTH_CHUNK_SAMPLES = 2**16


def synthesize(harmonics: tuple[Harmonic, ...], cycles: int, n_samples: int) -> np.ndarray:
    """Volts of sample i = sum_n a_n cos(2 pi n cycles i / N + phi_n), i = 0..N-1.

    The phase index is reduced modulo N in integers, so the record holds exactly
    ``cycles`` periods and its last sample wraps onto its first. Computed in pieces of
    ``SYNTH_CHUNK_SAMPLES``."""
    out = np.zeros(n_samples)
    for start in range(0, n_samples, SYNTH_CHUNK_SAMPLES):
        stop = min(start + SYNTH_CHUNK_SAMPLES, n_samples)
        index = np.arange(start, stop, dtype=np.int64)
        piece = out[start:stop]
        for n, amp, phase in harmonics:
            k = (index * (n * cycles % n_samples)) % n_samples
            piece += amp * np.cos(2 * math.pi * k / n_samples + phase)
    return out


def normalized_samples(
    harmonics: tuple[Harmonic, ...], cycles: int, n_samples: int, peak_v: float
) -> np.ndarray:
    """``synthesize`` divided by the true peak ``peak_v`` (V) and clipped to [-1, 1] (the
    sampled record never exceeds the continuous peak but for rounding), in pieces."""
    out = synthesize(harmonics, cycles, n_samples)
    for start in range(0, n_samples, SYNTH_CHUNK_SAMPLES):
        piece = out[start:start + SYNTH_CHUNK_SAMPLES]
        np.clip(piece / peak_v, -1.0, 1.0, out=piece)
    return out


def build_waveform(
    name: str,
    harmonics: Iterable,
    requested_freq_hz: float,
    sample_rate_hz: float,
    n_samples: int,
    output_limit_v: float,
) -> Waveform:
    """Quantize and check; refuse a true peak above ``output_limit_v`` (stating the
    largest B for this A and the largest A for this B). The record length and sample rate
    must already be checked. The samples are not computed here: the returned
    ``Waveform`` synthesizes them when ``samples_norm`` is first read (O(N), a worker's
    job); everything else, every check included, costs O(harmonics)."""
    harm = normalize_harmonics(harmonics)
    freq_hz, cycles = quantize_frequency(requested_freq_hz, sample_rate_hz, n_samples)
    check_nyquist(freq_hz, max(n for n, _, _ in harm), sample_rate_hz)
    peak = true_peak(harm)
    b = signed_B(harm)
    a1 = first_harmonic_amplitude(harm)
    max_drive = a1 * output_limit_v / peak if a1 > 0 else float("nan")
    if peak > output_limit_v:
        max_b = max_B_for(harm, output_limit_v) if a1 > 0 else float("nan")
        if math.isnan(max_b):
            b_text = f"no B fits with A={a1:g} V"
        else:
            b_text = f"largest B for A={a1:g} V is {max_b:.6g}"
        raise LimitExceeded(
            "peak_v", round(peak, 9),
            f"<= {output_limit_v:g} V output limit ({b_text}; largest A for B={b:g} is "
            f"{max_drive:.6g} V)",
        )
    max_b = max_B_for(harm, output_limit_v) if a1 > 0 else float("nan")
    return Waveform(
        name=name,
        gain_v=peak,
        sample_rate_hz=float(sample_rate_hz),
        freq_hz=freq_hz,
        requested_freq_hz=float(requested_freq_hz),
        freq_error_hz=freq_hz - float(requested_freq_hz),
        cycles=cycles,
        n_samples=int(n_samples),
        peak_v=peak,
        harmonics=harm,
        B=b,
        max_B=max_b,
        max_drive_v=max_drive,
        output_limit_v=float(output_limit_v),
    )
