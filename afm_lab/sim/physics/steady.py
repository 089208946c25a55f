"""Steady-state integration at one drive frequency, state carried in and out.

:class:`SteadyStateSolver` wraps the compiled kernels: it tabulates the drive for each
``beta`` (cached), integrates whole periods until the thesis's steady-state test passes
(Appendix B.2) and returns the amplitudes. Amplitudes are normalized by A0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afm_lab.config.limits import SIM_INPUT
from afm_lab.errors import InputError
from afm_lab.sim.physics import kernels
from afm_lab.sim.physics.drives import Drive, DriveTables, drive_tables
from afm_lab.sim.physics.params import CantileverModel

#: RK4 steps per drive period: doubling it changes steady amplitudes by < 1e-4 A0 at the
#: thesis parameters, DMT contact included (tests/test_sim_kernels.py checks it).
DEFAULT_STEPS_PER_PERIOD = 200
#: Steady-state tolerance: 2-norm over the window of per-period extreme deviations, in A0.
#: The thesis uses 1e-2 in Appendix B.2 (and quotes 0.001 in section 3.2.3); 1e-4 is
#: what the 1e-4 relative agreement with the linear theory needs (tests/test_sim_studies.py).
DEFAULT_TOL = 1e-4
#: Periods in the steady-state window (Appendix B.2 uses the last 100 periods).
DEFAULT_WINDOW = 100
#: Periods after which a frequency point gives up (reported, never silent).
DEFAULT_MAX_PERIODS = 4000
#: Largest h * omega_contact of an RK4 (sub-)step near the sample (RK4 is stable to 2.8;
#: this keeps the stiff Lennard-Jones contact accurate). 0 disables sub-stepping.
DEFAULT_MAX_H_OMEGA = 0.4


@dataclass(frozen=True)
class IntegrationSettings:
    """Numerical settings shared by every study (all normalized / counts)."""

    steps_per_period: int = DEFAULT_STEPS_PER_PERIOD
    tol: float = DEFAULT_TOL
    window: int = DEFAULT_WINDOW
    max_periods: int = DEFAULT_MAX_PERIODS
    max_h_omega: float = DEFAULT_MAX_H_OMEGA

    def __post_init__(self) -> None:
        low = SIM_INPUT.min_steps_per_period
        if not (int(self.steps_per_period) == self.steps_per_period and self.steps_per_period >= low):
            raise InputError("steps_per_period", self.steps_per_period, f"a whole number >= {low}")
        if not (self.tol > 0 and math.isfinite(self.tol)):
            raise InputError("tol", self.tol, "a finite number > 0")
        if not (int(self.window) == self.window and self.window >= 2):
            raise InputError("window", self.window, "a whole number >= 2")
        if not (int(self.max_periods) == self.max_periods and self.max_periods >= self.window):
            raise InputError("max_periods", self.max_periods, f"a whole number >= window ({self.window})")
        if not (self.max_h_omega >= 0 and math.isfinite(self.max_h_omega)):
            raise InputError("max_h_omega", self.max_h_omega, "a finite number >= 0")


@dataclass(frozen=True)
class PointResult:
    """Steady state at one frequency."""

    beta: float
    amplitude: float  #: half peak-to-peak of the last period / A0
    amplitude_h1: float  #: first-harmonic amplitude of the last period / A0
    x_max: float
    x_min: float
    mean: float  #: mean deflection over the last period / A0
    periods: int  #: periods integrated at this point
    hit_max_periods: bool  #: True when the steady-state test never passed


def check_xs(xs_norm: float) -> float:
    """Validate a normalized tip-sample offset (xs > 0)."""
    if not (math.isfinite(xs_norm) and xs_norm > 0):
        raise InputError("xs", xs_norm, "a finite xs > 0 (normalized by A0)")
    return float(xs_norm)


def check_beta(beta: float, field: str = "beta") -> float:
    """Validate a normalized drive frequency (beta > 0)."""
    if not (math.isfinite(beta) and beta > 0):
        raise InputError(field, beta, "a finite beta > 0")
    return float(beta)


class SteadyStateSolver:
    """Integrates the model under one drive to steady state, one frequency at a time."""

    def __init__(self, model: CantileverModel, drive: Drive, settings: IntegrationSettings | None = None):
        self.model = model
        self.drive = drive
        self.settings = settings or IntegrationSettings()
        self.fp = model.force_params()
        self.inv_q = 1.0 / model.q
        s = self.settings
        self._per_max = np.empty(s.max_periods)
        self._per_min = np.empty(s.max_periods)
        self._out = np.empty(kernels.OUT_SIZE)
        self._tables: dict[float, DriveTables] = {}

    def tables(self, beta: float) -> DriveTables:
        t = self._tables.get(beta)
        if t is None:
            t = drive_tables(self.drive, beta, self.model.drive_amplitude_norm, self.settings.steps_per_period)
            self._tables[beta] = t
        return t

    def settle(self, state: np.ndarray, beta: float, xs_norm: float, min_periods: int = 0) -> PointResult:
        """Integrate from ``state`` ([x, v], updated in place) at ``beta`` until steady."""
        s = self.settings
        t = self.tables(beta)
        n = kernels.integrate_to_steady(
            state, t.drive_half, t.cos_tab, t.sin_tab, self.fp, float(xs_norm), self.inv_q, t.h,
            float(s.max_h_omega), s.window, s.tol, int(min_periods), s.max_periods, self._per_max, self._per_min, self._out,
        )
        return self._point(beta, n, self._out[kernels.OUT_CONVERGED] == 0.0)

    def _point(self, beta: float, periods: int, hit: bool) -> PointResult:
        out = self._out
        n_steps = self.settings.steps_per_period
        h1 = 2.0 / n_steps * math.hypot(out[kernels.OUT_H1_COS], out[kernels.OUT_H1_SIN])
        return PointResult(
            beta=float(beta),
            amplitude=0.5 * (out[kernels.OUT_MAX] - out[kernels.OUT_MIN]),
            amplitude_h1=float(h1),
            x_max=float(out[kernels.OUT_MAX]),
            x_min=float(out[kernels.OUT_MIN]),
            mean=float(out[kernels.OUT_MEAN]),
            periods=int(periods),
            hit_max_periods=bool(hit),
        )

    def run_periods(self, state: np.ndarray, beta: float, xs_norm: float, n_periods: int, trace: bool = False):
        """Integrate exactly ``n_periods``; returns (per-period max, per-period min, trace
        of x at every step or None, last-period PointResult)."""
        t = self.tables(beta)
        per_max = np.empty(n_periods)
        per_min = np.empty(n_periods)
        buf = np.empty(n_periods * self.settings.steps_per_period + 1) if trace else np.empty(0)
        out = kernels.integrate_record(
            state, t.drive_half, t.cos_tab, t.sin_tab, self.fp, float(xs_norm), self.inv_q, t.h,
            float(self.settings.max_h_omega), int(n_periods), per_max, per_min, buf,
        )
        self._out[:] = out
        return per_max, per_min, (buf if trace else None), self._point(beta, n_periods, False)
