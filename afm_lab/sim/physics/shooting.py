"""Periodic orbits of the driven cantilever by shooting: Newton on the period map.

A periodic orbit (period T = 2 pi / beta of the drive) is a fixed point u = (x0, v0) of
the period map P. Newton solves P(u) - u = 0 with the monodromy matrix M = dP/du from
:func:`afm_lab.sim.physics.variational.period_map_var` (the variational equations run in
the same compiled RK4 pass as the orbit). The eigenvalues of M are the Floquet
multipliers: the orbit is stable when every |mu| < 1. Their product is exp(-T/Q) for any
tip-sample force (the force does not damp), so only a real multiplier can leave the unit
circle: through +1 (a fold) or -1 (period doubling).

Library choice: scipy.optimize.root could run the 2- or 3-unknown Newton, but the
Jacobian has to come from our variational kernel anyway and a hand-written step with a
step-length limit needs fewer period evaluations; no allowed dependency offers
continuation of periodic orbits (AUTO-07p, PyDSTool, MatCont are not dependencies, and
their collocation assumes a smooth vector field, while the DMT stiffness jumps at the
contact gap a0). So the Newton and the continuation (:mod:`.continuation`) are ours.

:class:`ShootingSolver` has the interface of :class:`~afm_lab.sim.physics.steady.
SteadyStateSolver` (``settle``) so the sweeps of :mod:`.sweep` run on it unchanged:
each point is Newton from the previous orbit (secant predictor); where that orbit no
longer exists or has lost stability (a fold was passed) it integrates from the previous
state exactly as the integrate method does, then polishes the result by Newton. Its orbits
are those of the contact-located map (:mod:`.variational`), within ~1e-5 A0 of the
integrate kernel's. It follows a stable orbit up to its fold, so its drop or jump can
differ from an integrate sweep's by one step: that sweep may leave a step early (the
previous state outside the shrinking basin) or late (its unlocated contact moves the fold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afm_lab.errors import AfmLabError
from afm_lab.sim.physics import kernels
from afm_lab.sim.physics.drives import Drive, drive_tables
from afm_lab.sim.physics.linear import transfer_norm
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.steady import IntegrationSettings, PointResult, SteadyStateSolver
from afm_lab.sim.physics.variational import JAC_PARAM, newton_fixed, period_map_var

#: Newton stops when |P(u) - u| (2-norm, in A0 and A0 per normalized time) is below this.
NEWTON_TOL = 1e-9
#: Newton gives up (reported) after this many period evaluations...
NEWTON_MAX_ITER = 30
#: ...unless the residual is below this by then: where the orbit's contact crossing sits
#: at a step boundary the located map is only Hoelder-smooth and Newton ends linearly;
#: 1e-7 still puts the amplitude within ~1e-5 A0 (the residual is reported).
NEWTON_ACCEPT_TOL = 1e-7
#: Longest Newton step in state space (A0): keeps a poor guess from leaping to a far orbit.
NEWTON_MAX_STEP = 0.25
#: A sweep point whose Newton solution lies farther than this (A0) from the predictor
#: is treated as a branch change and re-run by integration, as the integrate method would.
SWEEP_JUMP_TOL = 0.1


class ShootingFailed(AfmLabError):
    """Newton on the period map did not converge: where (``beta``, ``xs``) and the last
    residual |P(u) - u|."""

    def __init__(self, beta: float, xs: float, residual: float, iterations: int) -> None:
        self.beta, self.xs, self.residual, self.iterations = float(beta), float(xs), float(residual), int(iterations)
        super().__init__(f"shooting did not converge at beta={beta:.6g}, xs={xs:.6g}: residual "
                         f"{residual:.3g} after {iterations} Newton iterations")


@dataclass(frozen=True)
class Orbit:
    """A periodic orbit at (beta, xs): initial state at drive phase 0, amplitudes / A0,
    Floquet multipliers (complex) and Newton statistics."""

    beta: float
    xs_norm: float
    state: np.ndarray  #: (x0, v0) at the start of the drive period
    amplitude: float  #: half peak-to-peak / A0 (as the integrate sweep reports)
    amplitude_h1: float
    x_max: float
    x_min: float
    mean: float
    multipliers: tuple  #: the two Floquet multipliers
    iterations: int  #: period evaluations Newton used
    residual: float
    jac: np.ndarray  #: 2x3 [M | dP/dparameter] at the orbit

    @property
    def multiplier_max(self) -> float:
        return float(max(abs(m) for m in self.multipliers))

    @property
    def stable(self) -> bool:
        return self.multiplier_max < 1.0

    def point(self) -> PointResult:
        """The orbit as the sweeps' PointResult (``periods`` = Newton evaluations)."""
        return PointResult(beta=self.beta, amplitude=self.amplitude, amplitude_h1=self.amplitude_h1,
                           x_max=self.x_max, x_min=self.x_min, mean=self.mean, periods=self.iterations,
                           hit_max_periods=False)


def multipliers_of(m: np.ndarray) -> tuple:
    """Eigenvalues of a real 2x2 matrix (the Floquet multipliers of monodromy ``m``)."""
    tr = m[0, 0] + m[1, 1]
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    disc = 0.25 * tr * tr - det
    if disc >= 0.0:
        r = math.sqrt(disc)
        return (0.5 * tr + r, 0.5 * tr - r)
    r = math.sqrt(-disc)
    return (complex(0.5 * tr, r), complex(0.5 * tr, -r))


class PeriodMap:
    """The period map of one model and drive, any beta and xs (drive tabulated once)."""

    def __init__(self, model: CantileverModel, drive: Drive, settings: IntegrationSettings | None = None):
        self.model = model
        self.drive = drive
        self.settings = settings or IntegrationSettings()
        self.n = int(self.settings.steps_per_period)
        # The tables are in the drive phase beta*tau: the same for every beta.
        t = drive_tables(drive, 1.0, model.drive_amplitude_norm, self.n)
        self.drive_half, self.cos_tab, self.sin_tab = t.drive_half, t.cos_tab, t.sin_tab
        self.fp = model.force_params()
        self.inv_q = 1.0 / model.q
        self.max_h_omega = float(self.settings.max_h_omega)
        self.evaluations = 0  #: period-map evaluations so far (for benchmarks)
        self._jac = np.zeros((2, 3))
        self._out = np.zeros(kernels.OUT_SIZE)

    def evaluate(self, u, beta: float, xs_norm: float, param: str | None = None):
        """P(u) at (beta, xs); returns (end state, jac 2x3, out). ``param`` "beta" or
        "xs" fills the third column of jac with dP/dparam (else it is 0)."""
        h = 2.0 * math.pi / (beta * self.n)
        dh = -h / beta if param == "beta" else 0.0
        dxs = 1.0 if param == "xs" else 0.0
        end = np.array(u, dtype=float)
        period_map_var(end, self.drive_half, self.cos_tab, self.sin_tab, self.fp, float(xs_norm), self.inv_q,
                       h, self.max_h_omega, dh, dxs, self._jac, self._out)
        self.evaluations += 1
        return end, self._jac.copy(), self._out.copy()

    def orbit(self, u, beta, xs_norm, jac, out, iterations, residual) -> Orbit:
        """An Orbit from an evaluation at its fixed point ``u``."""
        h1 = 2.0 / self.n * math.hypot(out[kernels.OUT_H1_COS], out[kernels.OUT_H1_SIN])
        return Orbit(beta=float(beta), xs_norm=float(xs_norm), state=np.array(u, dtype=float),
                     amplitude=0.5 * (out[kernels.OUT_MAX] - out[kernels.OUT_MIN]), amplitude_h1=float(h1),
                     x_max=float(out[kernels.OUT_MAX]), x_min=float(out[kernels.OUT_MIN]),
                     mean=float(out[kernels.OUT_MEAN]), multipliers=multipliers_of(jac[:, :2]),
                     iterations=int(iterations), residual=float(residual), jac=jac)

    def newton(self, u0, beta: float, xs_norm: float, *, param: str | None = None, tol: float = NEWTON_TOL,
               max_iter: int = NEWTON_MAX_ITER) -> Orbit:
        """The periodic orbit at fixed (beta, xs) nearest ``u0`` by Newton.
        Raises ShootingFailed (with the residual) when it does not converge."""
        u = np.array(u0, dtype=float)
        if param is None:
            h = 2.0 * math.pi / (beta * self.n)
            it, res = newton_fixed(u, self.drive_half, self.cos_tab, self.sin_tab, self.fp, float(xs_norm),
                                   self.inv_q, h, self.max_h_omega, tol, max_iter, NEWTON_MAX_STEP,
                                   self._jac, self._out)
            self.evaluations += it
            if res < tol or (it >= max_iter and res < max(tol, NEWTON_ACCEPT_TOL)):
                return self.orbit(u, beta, xs_norm, self._jac.copy(), self._out, it, res)
            raise ShootingFailed(beta, xs_norm, res, it)
        res = math.inf
        for it in range(1, max_iter + 1):
            end, jac, out = self.evaluate(u, beta, xs_norm, param)
            r = end - u
            res = math.hypot(r[0], r[1])
            if not math.isfinite(res):
                break
            if res < tol or (it == max_iter and res < max(tol, NEWTON_ACCEPT_TOL)):
                return self.orbit(u, beta, xs_norm, jac, out, it, res)
            du = -np.linalg.solve(jac[:, :2] - np.eye(2), r)
            step = math.hypot(du[0], du[1])
            if step > NEWTON_MAX_STEP:
                du *= NEWTON_MAX_STEP / step
            u += du
        raise ShootingFailed(beta, xs_norm, res, max_iter)

    def tangent_beta(self, orbit: Orbit) -> np.ndarray:
        """du/dbeta along the branch at ``orbit`` (needs jac with the beta column)."""
        m = orbit.jac[:, :2] - np.eye(2)
        return -np.linalg.solve(m, orbit.jac[:, JAC_PARAM])


def linear_state(model: CantileverModel, drive: Drive, beta: float) -> np.ndarray:
    """(x0, v0) of the free (linear) steady response at drive phase 0: a starting guess."""
    z = 0.0 + 0.0j
    zv = 0.0 + 0.0j
    for n, amp, ph in drive.harmonics:
        c = model.drive_amplitude_norm * amp * np.exp(1j * ph) * transfer_norm(n * beta, model.q)
        z += c
        zv += 1j * n * beta * c
    return np.array([z.real, zv.real])


def find_orbit(model: CantileverModel, beta: float, xs_norm: float, B: float = 0.0, *, harmonics=None,
               settings: IntegrationSettings | None = None, initial_state=None) -> Orbit:
    """The stable periodic orbit reached from ``initial_state`` (default: the free linear
    orbit) at (beta, xs): integrate to steady state, then Newton. Raises ShootingFailed."""
    from afm_lab.sim.physics.steady import check_beta, check_xs
    from afm_lab.sim.physics.sweep import make_drive

    beta = check_beta(beta)
    xs_norm = check_xs(xs_norm)
    drive = make_drive(model, B, harmonics)
    state = linear_state(model, drive, beta) if initial_state is None else np.array(initial_state, float)
    SteadyStateSolver(model, drive, settings).settle(state, beta, xs_norm)
    return PeriodMap(model, drive, settings).newton(state, beta, xs_norm)


class ShootingSolver:
    """Drop-in for SteadyStateSolver in the sweeps: each point by Newton from the previous
    orbit, falling back to integration where a fold was passed (see module docstring)."""

    def __init__(self, model: CantileverModel, drive: Drive, settings: IntegrationSettings | None = None):
        self.model = model
        self.drive = drive
        self.settings = settings or IntegrationSettings()
        self.fp = model.force_params()
        self.map = PeriodMap(model, drive, self.settings)
        self._integ = SteadyStateSolver(model, drive, self.settings)
        self._hist: list[tuple[float, float, np.ndarray]] = []  # (beta, xs, state) of the branch

    def _predict(self, state, beta, xs_norm) -> np.ndarray:
        h = self._hist
        if len(h) >= 2 and h[-1][1] == xs_norm and h[-2][1] == xs_norm and np.array_equal(h[-1][2], state):
            (b1, _, u1), (b2, _, u2) = h[-2], h[-1]
            if b2 != b1:
                return u2 + (u2 - u1) * ((beta - b2) / (b2 - b1))
        return np.array(state, dtype=float)

    def settle(self, state: np.ndarray, beta: float, xs_norm: float, min_periods: int = 0) -> PointResult:
        """The stable orbit at ``beta`` that the state ``state`` ([x, v], updated in place to
        the orbit's initial state) settles on; ``periods`` counts period evaluations."""
        guess = self._predict(state, beta, xs_norm)
        start = self.map.evaluations
        orbit = None
        try:
            o = self.map.newton(guess, beta, xs_norm)
            if o.stable and np.hypot(*(o.state - guess)) < SWEEP_JUMP_TOL:
                orbit = o
        except ShootingFailed:
            pass
        if orbit is None:
            # A fold was passed (or the guess was poor): do what the integrate method does.
            self._hist.clear()
            p = self._integ.settle(state, beta, xs_norm, min_periods)
            try:
                o = self.map.newton(state, beta, xs_norm)
            except ShootingFailed:
                o = None
            if o is None or not o.stable or p.hit_max_periods:
                return p
            orbit = o
            periods = p.periods + (self.map.evaluations - start)
        else:
            periods = self.map.evaluations - start
        state[:] = orbit.state
        self._hist = self._hist[-1:] + [(float(beta), float(xs_norm), orbit.state.copy())]
        p = orbit.point()
        return PointResult(**{**p.__dict__, "periods": int(periods)})
