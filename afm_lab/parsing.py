"""Parsing of operator text entries shared by the CLI and the GUI (ranges, number lists)."""

from __future__ import annotations

import math

import numpy as np

from afm_lab.errors import InputError


def parse_range(text: str, field: str) -> np.ndarray:
    """Parse ``start:stop:step`` (stop included when it falls on the grid) or a single
    value; raises InputError naming ``field``."""
    try:
        parts = [float(p) for p in text.split(":")]
    except ValueError:
        raise InputError(field, text, "expected START:STOP:STEP or one number") from None
    if len(parts) == 1:
        return np.array(parts)
    if len(parts) != 3:
        raise InputError(field, text, "expected START:STOP:STEP or one number")
    start, stop, step = parts
    if step == 0 or not all(math.isfinite(p) for p in parts):
        raise InputError(field, text, "step must be a finite non-zero number")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    if n < 1:
        raise InputError(field, text, "the range is empty (check the sign of STEP)")
    return start + step * np.arange(n)


def parse_float_list(text: str, field: str) -> list[float]:
    """Parse ``a,b,c`` into floats; raises InputError naming ``field``."""
    try:
        return [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise InputError(field, text, "expected comma-separated numbers") from None
