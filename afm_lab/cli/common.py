"""Shared pieces of the CLI: JSON output and progress lines (argument parsing: ``afm_lab.parsing``)."""

from __future__ import annotations

import json
import math
import sys
from typing import Any, Callable

import numpy as np



def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and non-finite floats (-> null) for JSON."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    return obj


def emit_json(obj: Any) -> None:
    """Print exactly one JSON object on stdout."""
    sys.stdout.write(json.dumps(to_jsonable(obj)) + "\n")
    sys.stdout.flush()


def progress_line(prefix: str, stream=None) -> Callable[[float, str], None]:
    """A progress callback ``(fraction, status)`` that prints one line per update to
    stderr (so ``--json`` stdout stays one object)."""
    out = stream if stream is not None else sys.stderr

    def report(fraction: float, status: str = "") -> None:
        out.write(f"{prefix} {100.0 * fraction:5.1f}%  {status}\n")
        out.flush()

    return report
