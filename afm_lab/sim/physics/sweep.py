"""Amplitude-response sweeps over beta (thesis sections 3.2.4, 4.2.2) and branch changes.

Part of the public simulation API that :mod:`afm_lab.sim.physics.studies` gathers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from afm_lab.errors import Cancelled, InputError
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.parallel import run_grid
from afm_lab.sim.physics.params import FP_A0, CantileverModel
from afm_lab.sim.physics.steady import (
    IntegrationSettings,
    PointResult,
    SteadyStateSolver,
    check_beta,
    check_xs,
)

Progress = Optional[Callable[[float, str], None]]

#: Where the preparing forward sweep of sensitivity studies starts (thesis section 4.2).
PREP_START_BETA = 0.9
#: Frequency step of the preparing forward sweep.
PREP_STEP_BETA = 0.002
#: A fall (rise) between neighbouring points by more than this fraction of the larger
#: amplitude is a drop (jump) between branches. The free response falls by < 30 % per
#: 0.005 step in beta at Q = 100, so this does not fire on the linear resonance peak.
JUMP_FRACTION = 0.4
#: Settling band: the per-period amplitude stays within this fraction of the step's
#: amplitude change (the 2 % criterion behind eq. 15).
SETTLING_BAND = 0.02
#: Step in xs for peak sensitivity (0.75 nm at A0 = 20 nm, Figure 4.6).
PEAK_DXS = -0.0375
#: How a sweep finds each steady state (see :func:`amplitude_sweep`).
SWEEP_METHODS = ("integrate", "shooting")


def _check_cancel(cancel) -> None:
    if cancel is not None and cancel.is_set():
        raise Cancelled("simulation study cancelled")


class _Throttle:
    """Calls ``progress`` at most once per percent (plus the final call)."""

    def __init__(self, progress: Progress, lo: float = 0.0, hi: float = 1.0):
        self.progress = progress
        self.lo, self.hi = lo, hi
        self.last = -1.0

    def __call__(self, fraction: float, status: str) -> None:
        if self.progress is None:
            return
        f = self.lo + (self.hi - self.lo) * fraction
        if f - self.last >= 0.01 or fraction >= 1.0:
            self.last = f
            self.progress(f, status)


def make_drive(model: CantileverModel, B: float = 0.0, harmonics=None) -> Drive:
    """The drive of a study: ``harmonics`` [(n, amplitude, phase_rad), ...] when given,
    else the bi-harmonic drive with gain ``B`` (B = 0: single harmonic)."""
    if harmonics is not None:
        if isinstance(harmonics, Drive):
            return harmonics
        return Drive.from_list(harmonics)
    return Drive.biharmonic(float(B), model.q)


def check_betas(betas) -> np.ndarray:
    """Validate a frequency grid: non-empty, finite, every beta > 0."""
    arr = np.atleast_1d(np.asarray(betas, dtype=float))
    if arr.size == 0:
        raise InputError("beta", "[]", "a non-empty range of beta > 0")
    for beta in arr:  # the first bad one, in the single beta check's words
        check_beta(float(beta))
    return arr


# ---------------------------------------------------------------------------------------
# amplitude sweep
# ---------------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """Amplitude response along the sweep path (normalized by A0).

    ``beta`` lists the frequencies in the order they were run: for ``direction="both"``
    the ascending grid followed by the descending grid (``segment`` says which).
    ``drop_beta`` is the first forward frequency on the low branch after a fall from the
    high branch (``last_high_beta`` the point before it); ``jump_beta`` the first reverse
    frequency on the high branch after a rise (see :func:`find_drop`, :func:`find_jump`;
    the high branch is the one in repulsive contact). None when there is none.
    """

    xs_norm: float
    B: float
    direction: str
    harmonics: list
    beta: np.ndarray
    amplitude: np.ndarray
    amplitude_h1: np.ndarray
    periods: np.ndarray
    hit_max_periods: np.ndarray
    segment: list
    contact: np.ndarray  #: True where the tip reached repulsive contact (gap < a0)
    drop_beta: Optional[float] = None
    last_high_beta: Optional[float] = None
    jump_beta: Optional[float] = None
    final_state: np.ndarray = field(default_factory=lambda: np.zeros(2))
    method: str = "integrate"  #: "integrate" (to steady state) or "shooting" (Newton on the period map)

    @property
    def periods_total(self) -> int:
        return int(np.sum(self.periods))

    @property
    def hit_max_betas(self) -> list[float]:
        """Frequencies where the steady-state test never passed (max periods reached)."""
        return [float(b) for b, h in zip(self.beta, self.hit_max_periods) if h]

    def segment_arrays(self, name: str):
        """(beta, amplitude, amplitude_h1) of the 'forward' or 'reverse' segment."""
        idx = np.array([s == name for s in self.segment], dtype=bool)
        return self.beta[idx], self.amplitude[idx], self.amplitude_h1[idx]

    def to_json(self) -> dict:
        """The CLI's JSON object (``afm-lab sweep --json``: stable keys, plus context)."""
        return {
            "beta": self.beta,
            "amplitude": self.amplitude,
            "amplitude_h1": self.amplitude_h1,
            "drop_beta": self.drop_beta,
            "jump_beta": self.jump_beta,
            "periods": self.periods,
            "periods_total": self.periods_total,
            "hit_max_periods": self.hit_max_betas,
            "last_high_beta": self.last_high_beta,
            "segment": self.segment,
            "contact": self.contact,
            "xs": self.xs_norm,
            "B": self.B,
            "direction": self.direction,
            "method": self.method,
        }


def find_drop(amps, contact=None, jump_fraction: float = JUMP_FRACTION):
    """Index of the first point that left the high-amplitude branch: the tip lost
    repulsive contact (``contact`` True -> False) while the amplitude fell, or the
    amplitude fell by more than ``jump_fraction``. ``contact`` None (a measurement,
    which cannot see contact) uses the amplitude criterion alone. None if none."""
    for k in range(1, len(amps)):
        fell = amps[k] < amps[k - 1]
        lost = contact is not None and contact[k - 1] and not contact[k]
        if fell and (lost or amps[k] < (1.0 - jump_fraction) * amps[k - 1]):
            return k
    return None


def find_jump(amps, contact=None, jump_fraction: float = JUMP_FRACTION):
    """Index of the first point that reached the high-amplitude branch: repulsive
    contact began (False -> True) while the amplitude rose, or the amplitude rose so
    that the previous one is below (1 - ``jump_fraction``) of it. ``contact`` None uses
    the amplitude criterion alone. None if none."""
    for k in range(1, len(amps)):
        rose = amps[k] > amps[k - 1]
        began = contact is not None and contact[k] and not contact[k - 1]
        if rose and (began or amps[k - 1] < (1.0 - jump_fraction) * amps[k]):
            return k
    return None


def in_contact(point: PointResult, xs_norm: float, a0_norm: float) -> bool:
    """True when the tip reached the repulsive range (gap < a0) during the period."""
    return point.x_min + xs_norm < a0_norm


def _sweep_segment(solver, state, betas, xs_norm, progress, cancel, lo, hi, label,
                   stop_at_drop=False, jump_fraction=JUMP_FRACTION, keep_states=False, on_point=None):
    points: list[PointResult] = []
    states = []
    throttle = _Throttle(progress, lo, hi)
    n = len(betas)
    for i, b in enumerate(betas):
        _check_cancel(cancel)
        if keep_states:
            states.append(state.copy())
        p = solver.settle(state, float(b), xs_norm)
        points.append(p)
        if on_point is not None:
            on_point(label, p)
        throttle((i + 1) / n, f"{label} beta={b:.4f} A/A0={p.amplitude:.4f}")
        if stop_at_drop and i > 0:
            a0n = solver.fp[FP_A0]
            prev = points[-2]
            c = [in_contact(prev, xs_norm, a0n), in_contact(p, xs_norm, a0n)]
            if find_drop([prev.amplitude, p.amplitude], c, jump_fraction) == 1:
                break
    return points, states


def amplitude_sweep(
    model: CantileverModel,
    betas,
    xs_norm: float,
    B: float = 0.0,
    direction: str = "forward",
    *,
    harmonics=None,
    settings: IntegrationSettings | None = None,
    initial_state=None,
    jump_fraction: float = JUMP_FRACTION,
    stop_at_drop: bool = False,
    progress: Progress = None,
    cancel=None,
    on_point: Optional[Callable[[str, PointResult], None]] = None,
    method: str = "integrate",
) -> SweepResult:
    """Steady-state amplitude response over a grid of ``betas`` at offset ``xs_norm``.

    ``direction``: "forward" (ascending beta), "reverse" (descending) or "both"
    (ascending then descending, the state carried across). The state is carried from
    each frequency to the next; the first point starts from ``initial_state`` ([x, v],
    default rest). ``B`` is the bi-harmonic gain (|B| < 3Q/4); ``harmonics`` overrides
    it with any [(n, amplitude, phase_rad)] list. ``stop_at_drop`` ends a forward sweep
    at the drop. ``on_point(segment, PointResult)`` is called after every frequency (for
    live plots). ``method``: "integrate" (integrate each point to steady state) or
    "shooting" (Newton on the period map from the previous orbit, integrating only where
    a fold was passed: same branches, much faster; see :mod:`.shooting`).
    Raises InputError for bad arguments, Cancelled when ``cancel`` is set.
    """
    xs_norm = check_xs(xs_norm)
    grid = np.unique(check_betas(betas))  # ascending, duplicates removed
    if direction not in ("forward", "reverse", "both"):
        raise InputError("direction", direction, "forward, reverse or both")
    if method not in SWEEP_METHODS:
        raise InputError("method", method, " or ".join(SWEEP_METHODS))
    drive = make_drive(model, B, harmonics)
    if method == "shooting":
        from afm_lab.sim.physics.shooting import ShootingSolver  # imports this module

        solver = ShootingSolver(model, drive, settings)
    else:
        solver = SteadyStateSolver(model, drive, settings)
    state = np.zeros(2) if initial_state is None else np.array(initial_state, dtype=float)
    plan = {"forward": [("forward", grid)], "reverse": [("reverse", grid[::-1])],
            "both": [("forward", grid), ("reverse", grid[::-1])]}[direction]
    points: list[PointResult] = []
    segment: list[str] = []
    for j, (label, g) in enumerate(plan):
        lo, hi = j / len(plan), (j + 1) / len(plan)
        pts, _ = _sweep_segment(solver, state, g, xs_norm, progress, cancel, lo, hi, label,
                                stop_at_drop=stop_at_drop and label == "forward",
                                jump_fraction=jump_fraction, on_point=on_point)
        points += pts
        segment += [label] * len(pts)
    res = SweepResult(
        xs_norm=xs_norm, B=float(drive.b), direction=direction, harmonics=drive.as_list(),
        beta=np.array([p.beta for p in points]),
        amplitude=np.array([p.amplitude for p in points]),
        amplitude_h1=np.array([p.amplitude_h1 for p in points]),
        periods=np.array([p.periods for p in points], dtype=np.int64),
        hit_max_periods=np.array([p.hit_max_periods for p in points], dtype=bool),
        segment=segment, final_state=state.copy(), method=method,
        contact=np.array([in_contact(p, xs_norm, solver.fp[FP_A0]) for p in points], dtype=bool),
    )
    seg = np.array(segment)
    fwd, rev = seg == "forward", seg == "reverse"
    k = find_drop(res.amplitude[fwd], res.contact[fwd], jump_fraction) if fwd.any() else None
    if k is not None:
        fb = res.beta[fwd]
        res.drop_beta, res.last_high_beta = float(fb[k]), float(fb[k - 1])
    k = find_jump(res.amplitude[rev], res.contact[rev], jump_fraction) if rev.any() else None
    if k is not None:
        res.jump_beta = float(res.beta[rev][k])
    return res


def amplitude_sweeps(model, betas, xs_values: Sequence[float], B: float = 0.0, direction: str = "forward",
                     *, executor=None, scheduler: str | None = None, max_workers: int | None = None,
                     progress: Progress = None, cancel=None, **kwargs) -> list[SweepResult]:
    """:func:`amplitude_sweep` at several offsets, in parallel (see ``run_grid``)."""
    tasks = [dict(model=model, betas=np.asarray(betas, float), xs_norm=float(xs), B=B,
                  direction=direction, **kwargs) for xs in xs_values]
    return run_grid(amplitude_sweep, tasks, executor=executor, scheduler=scheduler,
                    max_workers=max_workers, progress=progress, cancel=cancel)




def sweep_grid(model, betas, xs_values: Sequence[float], B_values: Sequence[float] = (0.0,),
               directions: Sequence[str] = ("forward",), *, executor=None, scheduler: str | None = None,
               max_workers: int | None = None, progress: Progress = None, cancel=None,
               **kwargs) -> list[SweepResult]:
    """:func:`amplitude_sweep` over the grid B x direction x xs (that nesting order, xs
    innermost), in parallel through ``run_grid``. Arguments are validated first."""
    for b in B_values:
        make_drive(model, b)
    for xs in xs_values:
        check_xs(xs)
    for d in directions:
        if d not in ("forward", "reverse", "both"):
            raise InputError("direction", d, "forward, reverse or both")
    grid = np.asarray(check_betas(betas), float)
    tasks = [dict(model=model, betas=grid, xs_norm=float(xs), B=float(b), direction=d, **kwargs)
             for b in B_values for d in directions for xs in xs_values]
    return run_grid(amplitude_sweep, tasks, executor=executor, scheduler=scheduler,
                    max_workers=max_workers, progress=progress, cancel=cancel)
