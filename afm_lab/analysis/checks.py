"""Input checks shared by the analysis functions (records, sample rates, spectral lines).

Each raises :class:`afm_lab.errors.InputError` naming the field, the value and the limit.
"""

from __future__ import annotations

import math

import numpy as np

from afm_lab.errors import InputError


def check_signal(volts) -> np.ndarray:
    """``volts`` as a float array; it must be non-empty and 1-D."""
    x = np.asarray(volts, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise InputError("volts", x.shape, "a non-empty 1-D array")
    return x


def check_sample_rate(sample_rate_hz, value=None) -> None:
    """The sample rate must be finite and > 0 (``value`` is what the error reports,
    default ``sample_rate_hz``)."""
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise InputError("sample_rate_hz", sample_rate_hz if value is None else value, "> 0")


def check_below_nyquist(field: str, value, line_hz: float, sample_rate_hz: float, expr: str = "f") -> None:
    """The spectral line ``line_hz`` (``expr`` in the message) must lie in (0, Nyquist)."""
    if not (math.isfinite(line_hz) and 0 < line_hz < sample_rate_hz / 2):
        raise InputError(field, value, f"0 < {expr} < Nyquist = {sample_rate_hz / 2:g} Hz")
