"""Summaries of a Z-loop history: the error (amplitude) before and after an operator step."""

from __future__ import annotations

import math

import numpy as np

from afm_lab.config.limits import LAB
from afm_lab.errors import InputError

#: Window before a step (s) and the window after it: it starts once the cantilever and the
#: RMS converter have settled (two loop periods) and is short compared with the loop's
#: own correction (the 2 s feedback filter), so it sees the clean amplitude change.
STEP_BEFORE_S = 1.0
STEP_AFTER_START_S = 2 * LAB.zloop_period_s
STEP_AFTER_S = 5 * LAB.zloop_period_s


def error_around_step(history: dict, at_s: float, *, before_s: float = STEP_BEFORE_S,
                      after_start_s: float = STEP_AFTER_START_S, after_s: float = STEP_AFTER_S) -> dict:
    """Mean error signal (V) over ``[at - before, at)`` and ``[at + after_start,
    at + after_start + after)`` of a ``ZLoop.history()``; the amplitude change is the
    difference (the setpoint cancels). Raises InputError when a window has no tick."""
    t = np.asarray(history["t_s"])
    e = np.asarray(history["error_v"])
    before = (t >= at_s - before_s) & (t < at_s) & np.isfinite(e)
    after = (t >= at_s + after_start_s) & (t < at_s + after_start_s + after_s) & np.isfinite(e)
    if not before.any() or not after.any():
        raise InputError("at_s", at_s, "a time with loop ticks in the windows before and after it",
                         f"before {before_s} s, after {after_start_s}..{after_start_s + after_s} s")
    eb, ea = float(e[before].mean()), float(e[after].mean())
    return {"error_before_v": eb, "error_after_v": ea, "error_change_v": ea - eb,
            "ticks_before": int(before.sum()), "ticks_after": int(after.sum())}


def rms(values) -> float:
    """RMS of the finite values (NaN when there are none)."""
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2))) if a.size else math.nan


def percentiles(values: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """Percentiles ``qs`` (0-100) of a 1-D float array, linear between order statistics
    as ``np.percentile`` does, from one partial sort (``np.percentile`` costs ~10x more on
    the few thousand values a polled health window holds). NaN each when empty."""
    a = np.asarray(values, dtype=float).ravel()
    n = a.size
    if n == 0:
        return [math.nan] * len(qs)
    pos = [q / 100.0 * (n - 1) for q in qs]
    kth = sorted({int(math.floor(p)) for p in pos} | {min(int(math.floor(p)) + 1, n - 1) for p in pos})
    part = np.partition(a, kth)
    out = []
    for p in pos:
        i = int(math.floor(p))
        lo, hi = float(part[i]), float(part[min(i + 1, n - 1)])
        out.append(lo + (hi - lo) * (p - i))
    return out
