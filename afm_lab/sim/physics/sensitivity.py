"""Sensitivity (eq. 14), step response (Figure 4.6) and peak sensitivity (Figure 4.7).

Part of the public simulation API that :mod:`afm_lab.sim.physics.studies` gathers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from afm_lab.errors import InputError
from afm_lab.sim.physics.kernels import STATE_X
from afm_lab.sim.physics.parallel import run_grid
from afm_lab.sim.physics.params import FP_A0, CantileverModel
from afm_lab.sim.physics.steady import (
    IntegrationSettings,
    SteadyStateSolver,
    check_beta,
    check_xs,
)
from afm_lab.sim.physics.sweep import (
    PEAK_DXS,
    PREP_START_BETA,
    PREP_STEP_BETA,
    SETTLING_BAND,
    _check_cancel,
    _sweep_segment,
    _Throttle,
    find_drop,
    in_contact,
    make_drive,
)

Progress = Optional[Callable[[float, str], None]]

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


def _check_step(beta: float, xs_norm: float, dxs: float) -> tuple[float, float, float]:
    """The checked (beta, xs_norm, dxs) of a step in the offset."""
    beta = check_beta(beta)
    xs_norm = check_xs(xs_norm)
    return beta, xs_norm, _check_dxs(xs_norm, dxs)


def _prepared_solver(model, beta, xs_norm, B, harmonics, settings, prep_start_beta, prep_step_beta,
                     progress, share, cancel):
    """Drive, solver and the state prepared on the high branch at (beta, xs_norm) (see
    :func:`prepare_state`; progress 0 .. ``share``). Returns (drive, solver, state,
    before, periods, hit, drop)."""
    drive = make_drive(model, B, harmonics)
    solver = SteadyStateSolver(model, drive, settings)
    state, before, periods, hit, drop = prepare_state(
        solver, beta, xs_norm, start_beta=prep_start_beta, step_beta=prep_step_beta,
        progress=_Throttle(progress, 0.0, share), cancel=cancel)
    _check_cancel(cancel)
    return drive, solver, state, before, periods, hit, drop


def _step_fields(beta, xs_norm, dxs, drive, before, after, drop) -> dict:
    """The :class:`SensitivityResult` fields of a step from ``before`` to ``after``
    (eq. 14; amplitudes are already / A0), except ``periods`` and ``hit_max_periods``."""
    return dict(
        beta=beta, xs_norm=xs_norm, dxs=dxs, B=float(drive.b),
        sensitivity=(after.amplitude - before.amplitude) / dxs,
        amplitude_before=before.amplitude, amplitude_after=after.amplitude,
        amplitude_h1_before=before.amplitude_h1, amplitude_h1_after=after.amplitude_h1,
        prep_drop_beta=drop,
    )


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
    beta, xs_norm, dxs = _check_step(beta, xs_norm, dxs)
    drive, solver, state, before, periods, hit, drop = _prepared_solver(
        model, beta, xs_norm, B, harmonics, settings, prep_start_beta, prep_step_beta, progress, 0.9, cancel)
    after = solver.settle(state, beta, xs_norm + dxs)
    if progress is not None:
        progress(1.0, f"sensitivity beta={beta:.4f} done")
    return SensitivityResult(
        **_step_fields(beta, xs_norm, dxs, drive, before, after, drop),
        periods=periods + after.periods, hit_max_periods=hit or after.hit_max_periods,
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
    beta, xs_norm, dxs = _check_step(beta, xs_norm, dxs)
    if not (math.isfinite(step_tau) and step_tau >= 0):
        raise InputError("step_tau", step_tau, "a finite time >= 0 (tau)")
    if not (math.isfinite(post_tau) and post_tau > 0):
        raise InputError("post_tau", post_tau, "a finite time > 0 (tau)")
    drive, solver, state, before, periods, hit, drop = _prepared_solver(
        model, beta, xs_norm, B, harmonics, settings, prep_start_beta, prep_step_beta, progress, 0.8, cancel)
    period = 2.0 * math.pi / beta
    n_pre = int(round(step_tau / period))
    n_post = max(1, int(math.ceil(post_tau / period)))
    max_pre, min_pre, tr_pre, _ = solver.run_periods(state, beta, xs_norm, n_pre, trace=True) if n_pre else (
        np.zeros(0), np.zeros(0), np.zeros(1) + state[STATE_X], None)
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
        **_step_fields(beta, xs_norm, dxs, drive, before, after, drop),
        periods=periods + n_pre + n_post + after.periods,
        hit_max_periods=hit or after.hit_max_periods,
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
    parallel through :func:`afm_lab.sim.physics.parallel.run_grid`."""
    for b in B_values:
        make_drive(model, b)  # validate before starting workers
    for xs in xs_values:
        check_xs(xs)
    tasks = [dict(model=model, xs_norm=float(xs), B=float(b), **kwargs) for b in B_values for xs in xs_values]
    return run_grid(peak_sensitivity_point, tasks, executor=executor, scheduler=scheduler,
                    max_workers=max_workers, progress=progress, cancel=cancel)
