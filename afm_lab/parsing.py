"""Parsing of operator text entries shared by the CLI and the GUI (ranges, number lists)."""

from __future__ import annotations

import math

import numpy as np

from afm_lab.config.limits import SIZES
from afm_lab.errors import InputError


def parse_range(text: str, field: str, max_points: int = SIZES.max_points) -> np.ndarray:
    """Parse ``start:stop:step`` (stop included when it falls on the grid) or a single
    finite value. The number of points is counted before the grid is made and refused
    over ``max_points``. Raises InputError naming ``field``."""
    try:
        parts = [float(p) for p in text.split(":")]
    except ValueError:
        raise InputError(field, text, "expected START:STOP:STEP or one number") from None
    if len(parts) == 1:
        if not math.isfinite(parts[0]):
            raise InputError(field, text, "a finite number")
        return np.array(parts)
    if len(parts) != 3:
        raise InputError(field, text, "expected START:STOP:STEP or one number")
    start, stop, step = parts
    if step == 0 or not all(math.isfinite(p) for p in parts):
        raise InputError(field, text, "step must be a finite non-zero number")
    count = (stop - start) / step  # a float: no allocation, and inf/huge is seen here
    if not math.isfinite(count) or count + 1 > max_points:
        raise InputError(field, text, f"at most {max_points} points", f"the range has {count + 1:.4g} points")
    n = int(math.floor(count + 1e-9)) + 1
    if n < 1:
        raise InputError(field, text, "the range is empty (check the sign of STEP)")
    return start + step * np.arange(n)


def parse_float_list(text: str, field: str) -> list[float]:
    """Parse ``a,b,c`` into floats (spaces around the numbers allowed; an empty item, as
    in ``1,,2`` or ``1,``, is refused); raises InputError naming ``field``."""
    items = text.split(",")
    if len(items) > 1 and any(not p.strip() for p in items):
        raise InputError(field, text, "comma-separated numbers, none empty")
    try:
        return [float(p) for p in items if p.strip()]
    except ValueError:
        raise InputError(field, text, "expected comma-separated numbers") from None
