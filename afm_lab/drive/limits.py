"""Checks of a drive request against the generator's limits (all numbers from
``afm_lab.config.limits.FGEN_5421``). Each raises ``LimitExceeded``/``InputError`` with
one line naming the field, the value and the limit, before anything reaches hardware."""

from __future__ import annotations

import math

from afm_lab.config.limits import FGEN_5421, FgenLimits
from afm_lab.errors import InputError, LimitExceeded


def check_positive(field: str, value: float) -> float:
    """Refuse a value that is not a finite number > 0."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(field, value, "must be a finite number > 0") from None
    if not (math.isfinite(number) and number > 0):
        raise InputError(field, value, "must be a finite number > 0")
    return number


def check_sample_rate(sample_rate_hz: float, fgen: FgenLimits = FGEN_5421) -> float:
    """Sample rate (S/s) in [min_sample_rate_hz, max_sample_rate_hz] of ``fgen``; raises
    InputError / LimitExceeded naming sample_rate_hz."""
    rate = check_positive("sample_rate_hz", sample_rate_hz)
    if not fgen.min_sample_rate_hz <= rate <= fgen.max_sample_rate_hz:
        raise LimitExceeded(
            "sample_rate_hz", sample_rate_hz,
            f"{fgen.min_sample_rate_hz:g} <= S/s <= {fgen.max_sample_rate_hz:g} ({fgen.model})",
        )
    return rate


def default_memory_samples(fgen: FgenLimits = FGEN_5421) -> int:
    """Onboard memory of the standard card, in samples."""
    return fgen.memory_samples


def largest_record_samples(memory_samples: int, fgen: FgenLimits = FGEN_5421) -> int:
    """Largest record length that honours the quantum with ``buffers_for_switching``
    records in ``memory_samples`` of memory."""
    per_buffer = int(memory_samples) // fgen.buffers_for_switching
    return per_buffer - per_buffer % fgen.waveform_quantum_samples


def check_memory_samples(memory_samples: int | None, fgen: FgenLimits = FGEN_5421) -> int:
    """Memory size in samples (None -> the standard card's); must hold the minimum
    records for switching."""
    if memory_samples is None:
        return default_memory_samples(fgen)
    if isinstance(memory_samples, bool) or int(memory_samples) != memory_samples:
        raise InputError("memory_samples", memory_samples, "must be a whole number of samples")
    need = fgen.buffers_for_switching * fgen.min_waveform_samples
    if memory_samples < need:
        raise LimitExceeded(
            "memory_samples", memory_samples,
            f">= {need} ({fgen.buffers_for_switching} records of the minimum {fgen.min_waveform_samples} samples)",
        )
    return int(memory_samples)


def check_record_length(
    n_samples: int, memory_samples: int | None = None, fgen: FgenLimits = FGEN_5421
) -> int:
    """Record length N: whole, a multiple of the waveform quantum, at least the minimum
    size, and ``buffers_for_switching`` records must fit in memory (the refusal states the
    largest N that fits)."""
    memory = check_memory_samples(memory_samples, fgen)
    if isinstance(n_samples, bool) or not float(n_samples).is_integer():
        raise InputError("n_samples", n_samples, "must be a whole number of samples")
    n = int(n_samples)
    q = fgen.waveform_quantum_samples
    if n < fgen.min_waveform_samples:
        raise LimitExceeded("n_samples", n, f">= {fgen.min_waveform_samples} samples ({fgen.model} minimum)")
    if n % q:
        lower = n - n % q
        raise LimitExceeded(
            "n_samples", n, f"a multiple of {q} samples (nearest: {lower} or {lower + q})"
        )
    largest = largest_record_samples(memory, fgen)
    if n > largest:
        raise LimitExceeded(
            "n_samples", n,
            f"<= {largest} samples: {fgen.buffers_for_switching} records must fit in "
            f"{memory} samples of memory (largest N that fits: {largest})",
        )
    return n


def check_output_limit(output_limit_v: float | None, fgen: FgenLimits = FGEN_5421) -> float:
    """The peak output allowed (None -> the configured default); positive."""
    if output_limit_v is None:
        return fgen.output_limit_v
    return check_positive("output_limit_v", output_limit_v)


def check_nyquist(freq_hz: float, top_harmonic: int, sample_rate_hz: float) -> None:
    """The highest harmonic must lie below half the sample rate."""
    top_hz = freq_hz * top_harmonic
    if top_hz >= sample_rate_hz / 2:
        raise LimitExceeded(
            "freq_hz", freq_hz,
            f"harmonic {top_harmonic} at {top_hz:g} Hz must stay below half the sample rate "
            f"({sample_rate_hz / 2:g} Hz)",
        )
