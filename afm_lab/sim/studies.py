"""Numerical studies of the thesis (sections 3.2 and 4.2): the public simulation API.

Every function takes a :class:`~afm_lab.sim.params.CantileverModel` (SI inputs) and
normalized study parameters (``beta`` = omega/omega0, ``xs_norm`` = offset / A0,
amplitudes / A0). Long studies accept ``progress(fraction, status)`` and a cooperative
``cancel`` (anything with ``is_set()``, e.g. ``threading.Event``); cancelling raises
:class:`afm_lab.errors.Cancelled` between frequency points.

* :func:`amplitude_sweep` - amplitude response over beta (forward / reverse / both),
  with the drop (forward) and jump (reverse) frequencies.
* :func:`sensitivity` - S(beta, xs) of eq. 14 by a step in xs, after a forward sweep from
  beta = 0.9 has put the cantilever on the high-amplitude branch.
* :func:`step_response` - time history of a step in sample height (Figure 4.6), with
  settling time.
* :func:`peak_sensitivity` - sensitivity at the highest beta of the high-amplitude state,
  for a grid of xs and B (Figure 4.7).
* :func:`afm_lab.sim.parallel.run_grid` runs any of them over a parameter grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from afm_lab.errors import Cancelled, InputError
from afm_lab.sim.drives import Drive
from afm_lab.sim.params import FP_A0, CantileverModel
from afm_lab.sim.steady import (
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
    bad = arr[~(np.isfinite(arr) & (arr > 0))]
    if bad.size:
        raise InputError("beta", float(bad[0]), "beta > 0")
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
        """The CLI's JSON object (keys named by issue 2, plus context)."""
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
        }


def find_drop(amps, contact, jump_fraction: float = JUMP_FRACTION):
    """Index of the first point that left the high-amplitude branch: the tip lost
    repulsive contact (``contact`` True -> False) while the amplitude fell, or the
    amplitude fell by more than ``jump_fraction``. None if none."""
    for k in range(1, len(amps)):
        fell = amps[k] < amps[k - 1]
        if fell and ((contact[k - 1] and not contact[k]) or amps[k] < (1.0 - jump_fraction) * amps[k - 1]):
            return k
    return None


def find_jump(amps, contact, jump_fraction: float = JUMP_FRACTION):
    """Index of the first point that reached the high-amplitude branch: repulsive
    contact began (False -> True) while the amplitude rose, or the amplitude rose so
    that the previous one is below (1 - ``jump_fraction``) of it. None if none."""
    for k in range(1, len(amps)):
        rose = amps[k] > amps[k - 1]
        if rose and ((contact[k] and not contact[k - 1]) or amps[k - 1] < (1.0 - jump_fraction) * amps[k]):
            return k
    return None


def in_contact(point: PointResult, xs_norm: float, a0_norm: float) -> bool:
    """True when the tip reached the repulsive range (gap < a0) during the period."""
    return point.x_min + xs_norm < a0_norm


def _sweep_segment(solver, state, betas, xs_norm, progress, cancel, lo, hi, label,
                   stop_at_drop=False, jump_fraction=JUMP_FRACTION, keep_states=False):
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
) -> SweepResult:
    """Steady-state amplitude response over a grid of ``betas`` at offset ``xs_norm``.

    ``direction``: "forward" (ascending beta), "reverse" (descending) or "both"
    (ascending then descending, the state carried across). The state is carried from
    each frequency to the next; the first point starts from ``initial_state`` ([x, v],
    default rest). ``B`` is the bi-harmonic gain (|B| < 3Q/4); ``harmonics`` overrides
    it with any [(n, amplitude, phase_rad)] list. ``stop_at_drop`` ends a forward sweep
    at the drop. Raises InputError for bad arguments, Cancelled when ``cancel`` is set.
    """
    xs_norm = check_xs(xs_norm)
    grid = np.unique(check_betas(betas))  # ascending, duplicates removed
    if direction not in ("forward", "reverse", "both"):
        raise InputError("direction", direction, "forward, reverse or both")
    drive = make_drive(model, B, harmonics)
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
                                jump_fraction=jump_fraction)
        points += pts
        segment += [label] * len(pts)
    res = SweepResult(
        xs_norm=xs_norm, B=float(drive.b), direction=direction, harmonics=drive.as_list(),
        beta=np.array([p.beta for p in points]),
        amplitude=np.array([p.amplitude for p in points]),
        amplitude_h1=np.array([p.amplitude_h1 for p in points]),
        periods=np.array([p.periods for p in points], dtype=np.int64),
        hit_max_periods=np.array([p.hit_max_periods for p in points], dtype=bool),
        segment=segment, final_state=state.copy(),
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
    from afm_lab.sim.parallel import run_grid

    tasks = [dict(model=model, betas=np.asarray(betas, float), xs_norm=float(xs), B=B,
                  direction=direction, **kwargs) for xs in xs_values]
    return run_grid(amplitude_sweep, tasks, executor=executor, scheduler=scheduler,
                    max_workers=max_workers, progress=progress, cancel=cancel)


# ---------------------------------------------------------------------------------------
# sensitivity and step response
# ---------------------------------------------------------------------------------------
@dataclass
class SensitivityResult:
    """S = (A(xs + dxs) - A(xs)) / A0 / dxs (eq. 14) at ``beta``."""

    beta: float
    xs_norm: float
    dxs: float
    B: float
    sensitivity: float
    amplitude_before: float
    amplitude_after: float
    amplitude_h1_before: float
    amplitude_h1_after: float
    periods: int
    hit_max_periods: bool
    prep_drop_beta: Optional[float] = None

    def to_json(self) -> dict:
        return {
            "sensitivity": self.sensitivity,
            "amplitude_before": self.amplitude_before,
            "amplitude_after": self.amplitude_after,
            "amplitude_h1_before": self.amplitude_h1_before,
            "amplitude_h1_after": self.amplitude_h1_after,
            "beta": self.beta, "xs": self.xs_norm, "dxs": self.dxs, "B": self.B,
            "periods": self.periods, "hit_max_periods": self.hit_max_periods,
            "prep_drop_beta": self.prep_drop_beta,
        }


def _check_dxs(xs_norm: float, dxs: float) -> float:
    if not (math.isfinite(dxs) and dxs != 0.0):
        raise InputError("dxs", dxs, "a finite non-zero step in xs")
    if not xs_norm + dxs > 0:
        raise InputError("dxs", dxs, f"xs + dxs > 0 (xs = {xs_norm:g})")
    return float(dxs)


def prepare_state(solver: SteadyStateSolver, beta: float, xs_norm: float, *,
                  start_beta: float = PREP_START_BETA, step_beta: float = PREP_STEP_BETA,
                  progress: Progress = None, cancel=None):
    """Forward sweep from ``start_beta`` to ``beta`` at ``xs_norm`` from rest, so the
    cantilever sits on the high-amplitude branch. Returns (state, last PointResult,
    total periods, any max-period hit, drop beta seen on the way or None)."""
    if beta > start_beta:
        grid = np.append(np.arange(start_beta, beta, step_beta), beta)
        grid = grid[np.concatenate([np.diff(grid) > 1e-12, [True]])]
    else:
        grid = np.array([beta])
    state = np.zeros(2)
    pts, _ = _sweep_segment(solver, state, grid, xs_norm, progress, cancel, 0.0, 1.0, "prepare")
    a0n = solver.fp[FP_A0]
    k = find_drop([p.amplitude for p in pts], [in_contact(p, xs_norm, a0n) for p in pts])
    return (state, pts[-1], sum(p.periods for p in pts), any(p.hit_max_periods for p in pts),
            None if k is None else float(grid[k]))


def sensitivity(
    model: CantileverModel,
    beta: float,
    xs_norm: float,
    dxs: float,
    B: float = 0.0,
    *,
    harmonics=None,
    settings: IntegrationSettings | None = None,
    prep_start_beta: float = PREP_START_BETA,
    prep_step_beta: float = PREP_STEP_BETA,
    progress: Progress = None,
    cancel=None,
) -> SensitivityResult:
    """Sensitivity S(beta, xs) (eq. 14) from a step ``dxs`` in the offset.

    The state is prepared by a forward sweep from ``prep_start_beta`` to ``beta`` at
    ``xs_norm`` (high-amplitude branch, as in the thesis), then the offset is stepped to
    ``xs_norm + dxs`` and integrated to steady state again. A negative ``dxs`` is a
    sample rising towards the tip. Raises InputError, Cancelled.
    """
    beta = check_beta(beta)
    xs_norm = check_xs(xs_norm)
    dxs = _check_dxs(xs_norm, dxs)
    drive = make_drive(model, B, harmonics)
    solver = SteadyStateSolver(model, drive, settings)
    state, before, periods, hit, drop = prepare_state(
        solver, beta, xs_norm, start_beta=prep_start_beta, step_beta=prep_step_beta,
        progress=_Throttle(progress, 0.0, 0.9), cancel=cancel)
    _check_cancel(cancel)
    after = solver.settle(state, beta, xs_norm + dxs)
    if progress is not None:
        progress(1.0, f"sensitivity beta={beta:.4f} done")
    return SensitivityResult(
        beta=beta, xs_norm=xs_norm, dxs=dxs, B=float(drive.b),
        sensitivity=(after.amplitude - before.amplitude) / dxs,
        amplitude_before=before.amplitude, amplitude_after=after.amplitude,
        amplitude_h1_before=before.amplitude_h1, amplitude_h1_after=after.amplitude_h1,
        periods=periods + after.periods, hit_max_periods=hit or after.hit_max_periods,
        prep_drop_beta=drop,
    )


@dataclass
class StepResult(SensitivityResult):
    """A step in xs followed in time (Figure 4.6). Times are normalized (tau = omega0 t).

    ``tau`` / ``x`` is the deflection trace (every ``trace_decimation``-th step),
    ``period_tau`` / ``period_amplitude`` the half peak-to-peak of each period (its start
    time). ``settling_periods`` counts the periods after the step until the amplitude
    stays within ``SETTLING_BAND`` of its change; ``settling_tau`` is the same in tau.
    """

    step_tau: float = 0.0
    settling_periods: int = 0
    settling_tau: float = 0.0
    tau: np.ndarray = field(default_factory=lambda: np.zeros(0))
    x: np.ndarray = field(default_factory=lambda: np.zeros(0))
    period_tau: np.ndarray = field(default_factory=lambda: np.zeros(0))
    period_amplitude: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def to_json(self) -> dict:
        out = super().to_json()
        out.update(settling_periods=self.settling_periods, settling_tau=self.settling_tau,
                   step_tau=self.step_tau)
        return out


def settling_periods(period_amplitude: np.ndarray, before: float, after: float,
                     band: float = SETTLING_BAND) -> int:
    """Periods until ``period_amplitude`` (starting right after a change) stays within
    ``band`` x |after - before| of ``after``."""
    tol = band * abs(after - before)
    outside = np.nonzero(np.abs(np.asarray(period_amplitude) - after) > tol)[0]
    return 0 if outside.size == 0 else int(outside[-1]) + 1


def step_response(
    model: CantileverModel,
    beta: float,
    xs_norm: float,
    dxs: float,
    B: float = 0.0,
    *,
    harmonics=None,
    settings: IntegrationSettings | None = None,
    step_tau: float = 1000.0,
    post_tau: float = 3000.0,
    trace_decimation: int = 4,
    prep_start_beta: float = PREP_START_BETA,
    prep_step_beta: float = PREP_STEP_BETA,
    progress: Progress = None,
    cancel=None,
) -> StepResult:
    """Time history of a step ``dxs`` in the offset at ``beta`` (Figure 4.6).

    After the preparing forward sweep (see :func:`sensitivity`) the trace starts at
    tau = 0, the offset steps at the period boundary nearest ``step_tau`` and the trace
    continues for ``post_tau``; then integration continues to steady state for
    ``amplitude_after``. Raises InputError, Cancelled.
    """
    beta = check_beta(beta)
    xs_norm = check_xs(xs_norm)
    dxs = _check_dxs(xs_norm, dxs)
    if not (step_tau >= 0 and post_tau > 0):
        raise InputError("post_tau", post_tau, "step_tau >= 0 and post_tau > 0")
    drive = make_drive(model, B, harmonics)
    solver = SteadyStateSolver(model, drive, settings)
    state, before, periods, hit, drop = prepare_state(
        solver, beta, xs_norm, start_beta=prep_start_beta, step_beta=prep_step_beta,
        progress=_Throttle(progress, 0.0, 0.8), cancel=cancel)
    _check_cancel(cancel)
    period = 2.0 * math.pi / beta
    n_pre = int(round(step_tau / period))
    n_post = max(1, int(math.ceil(post_tau / period)))
    max_pre, min_pre, tr_pre, _ = solver.run_periods(state, beta, xs_norm, n_pre, trace=True) if n_pre else (
        np.zeros(0), np.zeros(0), np.zeros(1) + state[0], None)
    max_post, min_post, tr_post, _ = solver.run_periods(state, beta, xs_norm + dxs, n_post, trace=True)
    after = solver.settle(state, beta, xs_norm + dxs)
    if progress is not None:
        progress(1.0, f"step beta={beta:.4f} done")
    amp_post = 0.5 * (max_post - min_post)
    n_settle = settling_periods(amp_post, before.amplitude, after.amplitude)
    if n_settle >= n_post:  # still outside the band at the end of the trace
        n_settle = n_post + after.periods
    n = solver.settings.steps_per_period
    x = np.concatenate([tr_pre[:-1], tr_post])
    tau = np.arange(x.size) * (period / n)
    dec = max(1, int(trace_decimation))
    return StepResult(
        beta=beta, xs_norm=xs_norm, dxs=dxs, B=float(drive.b),
        sensitivity=(after.amplitude - before.amplitude) / dxs,
        amplitude_before=before.amplitude, amplitude_after=after.amplitude,
        amplitude_h1_before=before.amplitude_h1, amplitude_h1_after=after.amplitude_h1,
        periods=periods + n_pre + n_post + after.periods,
        hit_max_periods=hit or after.hit_max_periods, prep_drop_beta=drop,
        step_tau=n_pre * period, settling_periods=int(n_settle), settling_tau=n_settle * period,
        tau=tau[::dec], x=x[::dec],
        period_tau=np.arange(n_pre + n_post) * period,
        period_amplitude=np.concatenate([0.5 * (max_pre - min_pre), amp_post]),
    )


# ---------------------------------------------------------------------------------------
# peak sensitivity (Figure 4.7)
# ---------------------------------------------------------------------------------------
@dataclass
class PeakSensitivityPoint:
    """Sensitivity at the highest beta of the high-amplitude state for one (xs, B)."""

    xs_norm: float
    B: float
    beta_peak: Optional[float]  #: last high-branch beta of the forward sweep (None: no drop)
    drop_beta: Optional[float]
    sensitivity: Optional[float]
    amplitude_before: Optional[float]
    amplitude_after: Optional[float]
    periods: int
    hit_max_periods: bool

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def peak_sensitivity_point(
    model: CantileverModel,
    xs_norm: float,
    B: float = 0.0,
    *,
    dxs: float = PEAK_DXS,
    beta_start: float = PREP_START_BETA,
    beta_stop: float = 2.5,
    beta_step: float = PREP_STEP_BETA,
    harmonics=None,
    settings: IntegrationSettings | None = None,
    progress: Progress = None,
    cancel=None,
) -> PeakSensitivityPoint:
    """Forward sweep from ``beta_start`` until the drop; at the last high-branch beta
    step the offset by ``dxs`` and return the sensitivity there (``beta_peak``). If the
    step knocks the orbit off the high branch, the next lower beta of the sweep is used,
    so ``beta_peak`` is the highest beta whose high state survives the step. If no drop
    happens before ``beta_stop`` the result has ``beta_peak=None``."""
    xs_norm = check_xs(xs_norm)
    dxs = _check_dxs(xs_norm, dxs)
    check_beta(beta_start, "beta_start")
    check_beta(beta_stop, "beta_stop")
    grid = np.arange(beta_start, beta_stop + 0.5 * beta_step, beta_step)
    if grid.size < 2:
        raise InputError("beta_stop", beta_stop, f"> beta_start + beta_step ({beta_start + beta_step:g})")
    drive = make_drive(model, B, harmonics)
    solver = SteadyStateSolver(model, drive, settings)
    state = np.zeros(2)
    pts, states = _sweep_segment(solver, state, grid, xs_norm, _Throttle(progress, 0, 0.95), cancel,
                                 0.0, 1.0, "peak", stop_at_drop=True, keep_states=True)
    periods = sum(p.periods for p in pts)
    hit = any(p.hit_max_periods for p in pts)
    a0n = solver.fp[FP_A0]
    k = find_drop([p.amplitude for p in pts], [in_contact(p, xs_norm, a0n) for p in pts])
    if k is None:
        return PeakSensitivityPoint(xs_norm, float(drive.b), None, None, None, None, None, periods, hit)
    # Step at the last high-branch point; near the drop the step's transient can knock
    # the orbit onto the low branch, so back off in beta until the high state survives.
    j = k - 1
    while True:
        high = pts[j]
        st = states[j + 1].copy()  # state after settling at point j
        after = solver.settle(st, high.beta, xs_norm + dxs)
        periods += after.periods
        lost = find_drop([high.amplitude, after.amplitude],
                         [in_contact(high, xs_norm, a0n), in_contact(after, xs_norm + dxs, a0n)]) == 1
        if not lost or j == 0:
            break
        _check_cancel(cancel)
        j -= 1
    if progress is not None:
        progress(1.0, f"peak xs={xs_norm:g} B={drive.b:g} done")
    return PeakSensitivityPoint(
        xs_norm=xs_norm, B=float(drive.b), beta_peak=high.beta, drop_beta=pts[k].beta,
        sensitivity=(after.amplitude - high.amplitude) / dxs,
        amplitude_before=high.amplitude, amplitude_after=after.amplitude,
        periods=periods, hit_max_periods=hit or after.hit_max_periods,
    )


def peak_sensitivity(model: CantileverModel, xs_values: Sequence[float], B_values: Sequence[float], *,
                     executor=None, scheduler: str | None = None, max_workers: int | None = None,
                     progress: Progress = None, cancel=None, **kwargs) -> list[PeakSensitivityPoint]:
    """:func:`peak_sensitivity_point` for every (B, xs) pair (B outer, xs inner), run in
    parallel through :func:`afm_lab.sim.parallel.run_grid`."""
    from afm_lab.sim.parallel import run_grid

    for b in B_values:
        make_drive(model, b)  # validate before starting workers
    for xs in xs_values:
        check_xs(xs)
    tasks = [dict(model=model, xs_norm=float(xs), B=float(b), **kwargs) for b in B_values for xs in xs_values]
    return run_grid(peak_sensitivity_point, tasks, executor=executor, scheduler=scheduler,
                    max_workers=max_workers, progress=progress, cancel=cancel)
