"""Z-step analysis of the per-cycle amplitude (thesis section 4.3.1, Appendix B.1).

The thesis chose the step's start by eye and averaged 1000 cycles before and after.
``detect_step`` finds it automatically: the least-squares single change point of the
amplitude series (maximum of ``k (n - k) / n * (mean_left - mean_right)^2``, computed for
every k from cumulative sums), then walks back to the onset, the last cycle where a
moving average is still within 10 % of the change from the "before" level. The onset is
what an operator would mark; a manual cycle index overrides it.

``step_response`` puts windows of ``window_cycles`` before the onset and after a settling
gap (B.1 starts its "after" window one window length after the step), and reports both
means, both kinds of 95 % interval, the change and, when the Z step is known, the
sensitivity = change / step size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afm_lab.analysis.stats import histogram_interval, t_interval
from afm_lab.config.limits import LAB
from afm_lab.errors import InputError

#: Fraction of the change that counts as "the step has started" when refining the onset.
ONSET_FRACTION = 0.1
#: Fewest cycles a before/after window may hold after clipping to the record.
MIN_WINDOW_CYCLES = 10


@dataclass
class StepDetection:
    """A detected (or manually given) step in a per-cycle amplitude series."""

    onset_cycle: int
    change_point_cycle: int
    level_before: float
    level_after: float
    method: str  # "auto" or "manual"


def detect_step(amplitude: np.ndarray, smooth_cycles: int = 20, min_segment_cycles: int = 5) -> StepDetection:
    """Find the single largest mean shift in ``amplitude`` and its onset (cycle indices).

    ``smooth_cycles``: moving-average length used to locate the onset;
    ``min_segment_cycles``: the change point leaves at least this many cycles each side.
    Raises InputError for series too short to split.
    """
    a = np.asarray(amplitude, dtype=float)
    n = a.size
    if a.ndim != 1 or n < 2 * min_segment_cycles or not np.all(np.isfinite(a)):
        raise InputError("amplitude", a.shape, f"a finite 1-D series of at least {2 * min_segment_cycles} cycles")
    csum = np.concatenate(([0.0], np.cumsum(a - a.mean())))  # centred: better rounding
    k = np.arange(min_segment_cycles, n - min_segment_cycles + 1)
    left_mean = csum[k] / k
    right_mean = (csum[n] - csum[k]) / (n - k)
    score = k * (n - k) / n * (left_mean - right_mean) ** 2
    kc = int(k[int(np.argmax(score))])  # first cycle of the right segment
    # Levels from the outer halves of each segment (away from the transient).
    level_before = float(np.median(a[: max(kc // 2, 1)]))
    level_after = float(np.median(a[kc + (n - kc) // 2:])) if n - kc > 1 else float(a[-1])
    change = level_after - level_before
    w = max(1, min(int(smooth_cycles), kc))
    smooth = np.convolve(a, np.ones(w) / w, mode="same")
    threshold = level_before + ONSET_FRACTION * change
    before_side = (smooth[:kc] - threshold) * np.sign(change) <= 0 if change != 0 else np.ones(kc, bool)
    idx = np.flatnonzero(before_side)
    onset = int(idx[-1]) + 1 if idx.size else 0
    # The centred average of a sharp step reaches the threshold (0.5 - ONSET_FRACTION) * w
    # cycles before the step itself; shift back by that much.
    onset = min(max(onset + int(round(w * (0.5 - ONSET_FRACTION))), 0), kc)
    return StepDetection(onset, kc, level_before, level_after, "auto")


@dataclass
class WindowStats:
    """Mean and 95 % intervals of the per-cycle amplitude in one window."""

    first_cycle: int
    n_cycles: int
    mean: float
    interval_hist: tuple[float, float]
    interval_t: tuple[float, float]

    def as_dict(self, unit: str = "v") -> dict:
        return {"first_cycle": self.first_cycle, "n_cycles": self.n_cycles, f"mean_{unit}": self.mean,
                f"interval_hist_{unit}": list(self.interval_hist), f"interval_t_{unit}": list(self.interval_t)}


@dataclass
class StepResult:
    """Amplitude before and after a Z step; ``sensitivity`` = ``change / step_size`` (in
    the units of amplitude per unit of step size) when ``step_size`` was given."""

    step: StepDetection
    before: WindowStats
    after: WindowStats
    change: float
    step_size: float | None
    sensitivity: float | None


def _window(a: np.ndarray, first: int, n: int) -> WindowStats:
    seg = a[first:first + n]
    return WindowStats(first, int(seg.size), float(seg.mean()), histogram_interval(seg), t_interval(seg))


def step_response(amplitude: np.ndarray, step_cycle: int | None = None, window_cycles: int = LAB.step_window_cycles,
                  settle_cycles: int | None = None, gap_before_cycles: int = 0,
                  step_size: float | None = None, clip: bool = True) -> StepResult:
    """Before/after statistics around a Z step in a per-cycle amplitude series.

    ``step_cycle``: manual onset (cycle index) or None to detect it. ``window_cycles``:
    cycles averaged each side (default ``LAB.step_window_cycles``). ``settle_cycles``: gap
    after the onset before the "after" window (default: ``window_cycles``, as B.1).
    ``gap_before_cycles``: gap between the "before" window and the onset. ``step_size``:
    the Z step (e.g. nm, positive = sample towards tip) for the sensitivity. ``clip``:
    shorten windows that run off the record (at least MIN_WINDOW_CYCLES), else raise.
    ``change`` is ``before - after`` (positive when the amplitude drops, as Table 4.1).
    """
    a = np.asarray(amplitude, dtype=float)
    if a.ndim != 1 or not np.all(np.isfinite(a)):
        raise InputError("amplitude", a.shape, "a finite 1-D series")
    for name, v in (("window_cycles", window_cycles), ("gap_before_cycles", gap_before_cycles)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise InputError(name, v, "an integer >= 0")
    if window_cycles < MIN_WINDOW_CYCLES:
        raise InputError("window_cycles", window_cycles, f">= {MIN_WINDOW_CYCLES}")
    settle = int(window_cycles if settle_cycles is None else settle_cycles)
    if settle < 0:
        raise InputError("settle_cycles", settle_cycles, ">= 0")
    if step_cycle is None:
        det = detect_step(a)
    else:
        if isinstance(step_cycle, bool) or not isinstance(step_cycle, (int, np.integer)) or not 0 < step_cycle < a.size:
            raise InputError("step_cycle", step_cycle, f"a cycle index 1..{a.size - 1}")
        det = StepDetection(int(step_cycle), int(step_cycle), float(np.median(a[:step_cycle])),
                            float(np.median(a[step_cycle:])), "manual")
    onset = det.onset_cycle
    b_end = onset - int(gap_before_cycles)
    b_first = b_end - int(window_cycles)
    a_first = onset + settle
    a_end = a_first + int(window_cycles)
    if not clip and (b_first < 0 or a_end > a.size):
        raise InputError("window_cycles", window_cycles,
                         f"windows inside the record ({onset} cycles before the step, {a.size - onset} after)")
    b_first = max(b_first, 0)
    a_end = min(a_end, a.size)
    if b_end - b_first < MIN_WINDOW_CYCLES or a_end - a_first < MIN_WINDOW_CYCLES:
        raise InputError("record", f"{a.size} cycles, step at {onset}",
                         f">= {MIN_WINDOW_CYCLES} cycles in each window",
                         "record too short for the windows; lower window_cycles / settle_cycles")
    before = _window(a, b_first, b_end - b_first)
    after = _window(a, a_first, a_end - a_first)
    change = before.mean - after.mean
    sens = None
    if step_size is not None:
        if not (math.isfinite(step_size) and step_size != 0):
            raise InputError("step_size", step_size, "a finite non-zero number")
        sens = change / float(step_size)
    return StepResult(det, before, after, change, None if step_size is None else float(step_size), sens)
