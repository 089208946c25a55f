"""Pseudo-arclength continuation of periodic orbits in beta or in xs, through the folds.

The branch is the curve of y = (x0, v0, p) with P(x0, v0; p) = (x0, v0), p = beta (a
frequency response at fixed xs) or p = xs (an amplitude-distance curve at fixed beta).
Each step predicts along the tangent t (the null vector of [M - I | dP/dp], the cross
product of its two rows) and corrects by Newton on the period map plus the arclength
condition t . (y - y_pred) = 0, so the curve is followed around its folds: stable high
branch, unstable middle branch, stable low branch.

* Folds: a real Floquet multiplier crosses +1, i.e. det(M - I) (the p-component of the
  unoriented tangent) changes sign between two points; refined by regula falsi on the
  arclength until |det(M - I)| is at round-off. Each fold is classified as a sweep
  meets it: integrating from the fold orbit just past the fold, the response falls
  (``drop``) or rises (``jump``); between two unstable parts it is a ``fold``.
* Period doubling: a real multiplier crosses -1, det(M + I) changes sign; refined the
  same way. (A complex pair cannot leave the unit circle: their product is exp(-T/Q).)
* Step control: the step grows after easy corrections and shrinks after hard ones,
  failed ones, or a large turn of the tangent.
* Branch-jump check: a step is accepted only if the tangent turned by less than
  ``MAX_TURN_RAD`` and the corrector moved the point by less than ``MAX_CORRECTION``
  times the step; otherwise it is retried shorter. If it still fails at the smallest step
  it is accepted and flagged in ``Branch.branch_jump_flags`` (never silently).
* Newton failure at the smallest step ends the branch and is reported in
  ``Branch.failure`` (parameter, residual); :func:`continue_branch` never hides it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from afm_lab.errors import InputError
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.shooting import NEWTON_ACCEPT_TOL, NEWTON_MAX_STEP, NEWTON_TOL, Orbit, PeriodMap, ShootingFailed, linear_state
from afm_lab.sim.physics.steady import IntegrationSettings, SteadyStateSolver, check_beta, check_xs

#: Continuation parameters.
PARAMETERS = ("beta", "xs")
#: First, smallest and largest arclength step (state in A0, parameter in its own unit).
DS_START, DS_MIN, DS_MAX = 0.01, 1e-6, 0.04
#: Corrector iterations per step before the step is shortened.
CORRECTOR_MAX_ITER = 8
#: Largest turn of the tangent between neighbouring points (branch-jump check).
MAX_TURN_RAD = 0.5
#: Largest corrector displacement, in units of the step (branch-jump check).
MAX_CORRECTION = 0.5
#: How far past a fold (in its parameter) the drop/jump probe integrates, the amplitude
#: change (A0) that decides it, and the periods it may take (in chunks).
FOLD_PROBE = 1e-3
FOLD_PROBE_DEPARTURE = 0.01
FOLD_PROBE_MAX_PERIODS = 4000
FOLD_PROBE_CHUNK = 50
#: Points after which a continuation gives up (reported as a failure).
MAX_POINTS = 5000
#: RK4 steps per period of the continuation (when no settings are given). At 200 (the
#: sweeps' default) the fixed-step discretization leaves a cluster of spurious small folds
#: at the high-branch fold in deep contact (xs 0.5, beta 1.32); at 400 there is one fold,
#: within 3e-4 of the drop of integrate sweeps at 400 and 800 steps per period.
CONTINUATION_STEPS_PER_PERIOD = 400


@dataclass
class Special:
    """A fold or period-doubling point on a branch (``kind``: drop, jump, fold or pd)."""

    beta: float
    xs: float
    amplitude: float
    kind: str
    multipliers: tuple = ()
    stable_side: float | None = None  #: parameter of the stable neighbour (None: both unstable)
    state: tuple = ()  #: orbit initial state at the fold

    def to_json(self, pd: bool = False) -> dict:
        d = {"beta": self.beta, "amplitude": self.amplitude}
        if not pd:
            d["kind"] = self.kind
        d["xs"] = self.xs
        return d


@dataclass
class Branch:
    """A continued branch of periodic orbits (amplitudes / A0) in ``parameter``."""

    parameter: str
    values: np.ndarray  #: the parameter (beta or xs) at every point
    beta: float | None  #: fixed beta (parameter == "xs")
    xs: float | None  #: fixed xs (parameter == "beta")
    B: float
    harmonics: list
    amplitude: np.ndarray
    amplitude_h1: np.ndarray
    stable: np.ndarray
    multiplier_max: np.ndarray
    states: np.ndarray  #: (n, 2) orbit initial states
    folds: list = field(default_factory=list)
    period_doublings: list = field(default_factory=list)
    branch_jump_flags: list = field(default_factory=list)
    failure: Optional[dict] = None
    evaluations: int = 0

    def to_json(self) -> dict:
        """The CLI's JSON object (the `afm-lab branches` keys, plus context)."""
        out = {
            "amplitude": self.amplitude, "amplitude_h1": self.amplitude_h1, "stable": self.stable,
            "multiplier_max": self.multiplier_max,
            "folds": [f.to_json() for f in self.folds],
            "period_doublings": [p.to_json(pd=True) for p in self.period_doublings],
            "B": self.B, "parameter": self.parameter, "harmonics": self.harmonics,
            "branch_jump_flags": self.branch_jump_flags, "newton_failure": self.failure,
            "period_evaluations": self.evaluations,
        }
        if self.parameter == "beta":
            out["beta"], out["xs"] = self.values, self.xs
        else:
            out["beta"], out["xs"] = self.beta, self.values
        return out

    def segments(self):
        """[(stable, values, amplitude)] runs of equal stability (for dashed plots);
        neighbouring runs share their end point so a plot is continuous."""
        runs = []
        start = 0
        for i in range(1, len(self.values) + 1):
            if i == len(self.values) or self.stable[i] != self.stable[start]:
                stop = min(i + 1, len(self.values))
                runs.append((bool(self.stable[start]), self.values[start:stop], self.amplitude[start:stop]))
                start = i
        return runs


class _Continuer:
    def __init__(self, pmap: PeriodMap, parameter: str, fixed: float):
        self.pmap = pmap
        self.parameter = parameter
        self.fixed = fixed

    def bx(self, p):
        """(beta, xs) at parameter value p."""
        return (p, self.fixed) if self.parameter == "beta" else (self.fixed, p)

    def evaluate(self, y):
        beta, xs = self.bx(y[2])
        end, jac, out = self.pmap.evaluate(y[:2], beta, xs, self.parameter)
        return end - y[:2], jac, out

    @staticmethod
    def tangent(jac, prev=None):
        # cross product of the rows of [M - I | dP/dp], written out (np.cross is slow here)
        a0, a1, a2 = jac[0, 0] - 1.0, jac[0, 1], jac[0, 2]
        b0, b1, b2 = jac[1, 0], jac[1, 1] - 1.0, jac[1, 2]
        t = np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
        t /= math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
        if prev is not None and np.dot(t, prev) < 0:
            t = -t
        return t

    def correct(self, y_pred, t):
        """Newton on [P - u; t.(y - y_pred)] from y_pred. Returns (y, jac, out, res, iters) or
        raises ShootingFailed."""
        y = y_pred.copy()
        res = math.inf
        for it in range(1, CORRECTOR_MAX_ITER + 1):
            if self.parameter == "xs" and y[2] <= 0.0:
                break
            if self.parameter == "beta" and y[2] <= 0.0:
                break
            r, jac, out = self.evaluate(y)
            res = math.hypot(r[0], r[1])
            g = float(np.dot(t, y - y_pred))
            if not math.isfinite(res):
                break
            if (res < NEWTON_TOL or (it == CORRECTOR_MAX_ITER and res < NEWTON_ACCEPT_TOL)) and abs(g) < 1e-7:
                return y, jac, out, res, it
            dy = _solve3(jac, t, r[0], r[1], g)
            if dy is None:
                break
            n = np.linalg.norm(dy)
            if n > NEWTON_MAX_STEP:
                dy *= NEWTON_MAX_STEP / n
            y = y + dy
        beta, xs = self.bx(y[2])
        raise ShootingFailed(beta, xs, res, CORRECTOR_MAX_ITER)

    def orbit(self, y, jac, out, iters, res) -> Orbit:
        beta, xs = self.bx(y[2])
        return self.pmap.orbit(y[:2], beta, xs, jac, out, iters, res)


def _solve3(jac, t, r0, r1, g):
    """-[[M - I | dP/dp]; t]^-1 (r0, r1, g) by Cramer's rule (None when singular)."""
    a = ((jac[0, 0] - 1.0, jac[0, 1], jac[0, 2]), (jac[1, 0], jac[1, 1] - 1.0, jac[1, 2]), (t[0], t[1], t[2]))
    rhs = (r0, r1, g)

    def det(m):
        return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))

    d = det(a)
    if d == 0.0 or not math.isfinite(d):
        return None
    out = np.empty(3)
    for k in range(3):
        m = [list(row) for row in a]
        for i in range(3):
            m[i][k] = rhs[i]
        out[k] = -det(m) / d
    return out


def _det_minus(jac):
    m = jac[:, :2]
    return (m[0, 0] - 1.0) * (m[1, 1] - 1.0) - m[0, 1] * m[1, 0]


def _det_plus(jac):
    m = jac[:, :2]
    return (m[0, 0] + 1.0) * (m[1, 1] + 1.0) - m[0, 1] * m[1, 0]


def _refine(cont: _Continuer, y0, t0, s_hi, f_lo, f_hi, test):
    """Regula falsi (Illinois) on the arclength s in (0, s_hi) from (y0, t0) for test(jac)
    = 0, with f_lo = test at s = 0 and f_hi at s_hi. Returns (orbit)."""
    a, b = 0.0, s_hi
    fa, fb = f_lo, f_hi
    side = 0
    best = None
    for _ in range(40):
        s = b - fb * (b - a) / (fb - fa) if fb != fa else 0.5 * (a + b)
        if not (a < s < b):
            s = 0.5 * (a + b)
        try:
            y, jac, out, res, it = cont.correct(y0 + s * t0, t0)
        except ShootingFailed:
            break
        f = test(jac)
        best = (y, jac, out, res, it)
        if f == 0.0 or abs(b - a) < 1e-10:
            break
        if (f > 0) == (fa > 0):
            a, fa = s, f
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b, fb = s, f
            if side == 1:
                fa *= 0.5
            side = 1
        if abs(b - a) < 1e-9:
            break
    return None if best is None else cont.orbit(*best)


def _classify_by_sweep(folds, pmap: PeriodMap, cont: "_Continuer") -> None:
    """Classify each fold as a sweep meets it: integrate from the fold orbit just beyond
    the fold (``FOLD_PROBE`` past it, where its stable branch no longer exists) until the
    per-period amplitude has left the fold amplitude by ``FOLD_PROBE_DEPARTURE``: falling
    is a ``drop``, rising a ``jump``. (The neighbours' amplitudes alone mislead where the
    amplitude is extremal at the fold.) A fold without a stable side is a ``fold``; one
    the probe never leaves keeps ``fold``."""
    solver = SteadyStateSolver(pmap.model, pmap.drive, pmap.settings)
    for f in folds:
        if f.stable_side is None:
            continue
        p = f.beta if cont.parameter == "beta" else f.xs
        beyond = p + math.copysign(FOLD_PROBE, p - f.stable_side)
        if beyond <= 0:
            continue
        state = np.array(f.state, dtype=float)
        b, xs = cont.bx(beyond)
        for _ in range(FOLD_PROBE_MAX_PERIODS // FOLD_PROBE_CHUNK):
            pmax, pmin, _, _ = solver.run_periods(state, b, xs, FOLD_PROBE_CHUNK)
            gone = np.flatnonzero(np.abs(0.5 * (pmax - pmin) - f.amplitude) > FOLD_PROBE_DEPARTURE)
            if gone.size:
                a = 0.5 * (pmax[gone[0]] - pmin[gone[0]])
                f.kind = "drop" if a < f.amplitude else "jump"
                break


def continue_branch(
    model: CantileverModel,
    parameter: str,
    lo: float,
    hi: float,
    *,
    xs_norm: float | None = None,
    beta: float | None = None,
    B: float = 0.0,
    harmonics=None,
    settings: IntegrationSettings | None = None,
    ds: float = DS_START,
    ds_max: float = DS_MAX,
    initial_state=None,
    progress=None,
    cancel=None,
) -> Branch:
    """Continue the periodic orbits over ``parameter`` ("beta" at fixed ``xs_norm``, or
    "xs" at fixed ``beta``) from ``lo`` to ``hi``, through every fold on the way.

    A beta branch starts at ``lo`` on the orbit reached by integration from the free
    linear orbit (or ``initial_state``); an xs branch starts at ``hi`` (farthest from the
    sample). The branch ends where it leaves [lo, hi] (its last point lies on the bound).
    Returns a :class:`Branch` with stability, folds, period doublings, branch-jump flags
    and any Newton failure. Raises InputError for bad arguments, ShootingFailed when not
    even the first orbit converges, Cancelled when ``cancel`` is set.
    """
    from afm_lab.sim.physics.sweep import _check_cancel, make_drive

    if parameter not in PARAMETERS:
        raise InputError("parameter", parameter, "beta or xs")
    lo = float(lo)
    hi = float(hi)
    if parameter == "beta":
        check_beta(lo, "beta")
        check_beta(hi, "beta")
        fixed = check_xs(float(xs_norm)) if xs_norm is not None else None
        if fixed is None:
            raise InputError("xs", xs_norm, "a fixed xs > 0 for a beta branch")
    else:
        check_xs(lo)
        check_xs(hi)
        fixed = check_beta(float(beta)) if beta is not None else None
        if fixed is None:
            raise InputError("beta", beta, "a fixed beta > 0 for an xs branch")
    if not hi > lo:
        raise InputError(parameter, f"{lo}:{hi}", "LO < HI")
    if not (0 < ds and 0 < ds_max):
        raise InputError("ds", ds, "> 0")
    drive = make_drive(model, B, harmonics)
    if settings is None:
        settings = IntegrationSettings(steps_per_period=CONTINUATION_STEPS_PER_PERIOD)
    pmap = PeriodMap(model, drive, settings)
    cont = _Continuer(pmap, parameter, fixed)
    p0, direction = (lo, 1.0) if parameter == "beta" else (hi, -1.0)
    b0, x0 = cont.bx(p0)
    state = linear_state(model, drive, b0) if initial_state is None else np.array(initial_state, float)
    SteadyStateSolver(model, drive, pmap.settings).settle(state, b0, x0)
    start = pmap.newton(state, b0, x0, param=parameter)
    y = np.array([start.state[0], start.state[1], p0])
    jac = start.jac
    t = cont.tangent(jac)
    if t[2] * direction < 0:
        t = -t
    orbits = [start]
    folds, pds, flags = [], [], []
    failure = None
    ds = min(float(ds), ds_max)
    while len(orbits) < MAX_POINTS:
        _check_cancel(cancel)
        prev = orbits[-1]
        try:
            y_new, jac_new, out_new, res, it = cont.correct(y + ds * t, t)
            t_new = cont.tangent(jac_new, t)
            turn = math.acos(max(-1.0, min(1.0, float(np.dot(t, t_new)))))
            moved = float(np.linalg.norm(y_new - (y + ds * t)))
            suspicious = turn > MAX_TURN_RAD or moved > MAX_CORRECTION * ds
        except ShootingFailed as exc:
            if ds > DS_MIN:
                ds = max(DS_MIN, 0.5 * ds)
                continue
            failure = {"beta": exc.beta, "xs": exc.xs, "residual": exc.residual, "parameter": parameter}
            break
        if suspicious and ds > DS_MIN:
            ds = max(DS_MIN, 0.5 * ds)
            continue
        orb = cont.orbit(y_new, jac_new, out_new, it, res)
        if suspicious:
            flags.append({"beta": orb.beta, "xs": orb.xs_norm, "amplitude": orb.amplitude,
                          "turn_rad": turn, "correction": moved})
        # special points between prev and orb
        dm0, dm1 = _det_minus(prev.jac), _det_minus(jac_new)
        if dm0 * dm1 < 0:
            f = _refine(cont, y, t, ds, dm0, dm1, _det_minus)
            if f is not None:
                side = prev if prev.stable else (orb if orb.stable else None)
                p_side = None if side is None else (side.beta if parameter == "beta" else side.xs_norm)
                folds.append(Special(f.beta, f.xs_norm, f.amplitude, "fold", f.multipliers, p_side,
                                     tuple(f.state)))
        dp0, dp1 = _det_plus(prev.jac), _det_plus(jac_new)
        if dp0 * dp1 < 0:
            f = _refine(cont, y, t, ds, dp0, dp1, _det_plus)
            if f is not None:
                pds.append(Special(f.beta, f.xs_norm, f.amplitude, "pd", f.multipliers))
        orbits.append(orb)
        y, t, jac = y_new, t_new, jac_new
        if progress is not None:
            progress(min(1.0, (y[2] - lo) / (hi - lo)) if parameter == "beta" else min(1.0, (hi - y[2]) / (hi - lo)),
                     f"{parameter}={y[2]:.4f} A/A0={orb.amplitude:.4f}")
        if not (lo <= y[2] <= hi):
            # Last point on the bound: Newton at the bound from the interpolated state.
            bound = hi if y[2] > hi else lo
            pa, pb = orbits[-2], orbits[-1]
            va, vb = (pa.beta, pb.beta) if parameter == "beta" else (pa.xs_norm, pb.xs_norm)
            w = (bound - va) / (vb - va) if vb != va else 1.0
            guess = pa.state + w * (pb.state - pa.state)
            bb, bxs = cont.bx(bound)
            try:
                orbits[-1] = pmap.newton(guess, bb, bxs, param=parameter)
            except ShootingFailed:
                orbits.pop()
            break
        # step control (it counts period evaluations: 3 = predictor, one correction, check)
        if it <= 3 and turn < 0.5 * MAX_TURN_RAD:
            ds = min(ds_max, 1.5 * ds)
        elif it >= 6:
            ds = max(DS_MIN, 0.6 * ds)
    else:
        b_, x_ = cont.bx(y[2])
        failure = {"beta": b_, "xs": x_, "residual": None, "parameter": parameter,
                   "reason": f"more than {MAX_POINTS} points"}
    vals = np.array([o.beta if parameter == "beta" else o.xs_norm for o in orbits])
    _classify_by_sweep(folds, pmap, cont)
    return Branch(
        parameter=parameter, values=vals, beta=None if parameter == "beta" else fixed,
        xs=fixed if parameter == "beta" else None, B=float(drive.b), harmonics=drive.as_list(),
        amplitude=np.array([o.amplitude for o in orbits]), amplitude_h1=np.array([o.amplitude_h1 for o in orbits]),
        stable=np.array([o.stable for o in orbits], dtype=bool),
        multiplier_max=np.array([o.multiplier_max for o in orbits]),
        states=np.array([o.state for o in orbits]), folds=folds, period_doublings=pds,
        branch_jump_flags=flags, failure=failure, evaluations=pmap.evaluations,
    )


def fold_map(model: CantileverModel, xs_values, B_values=(0.0,), beta_lo: float = 0.9, beta_hi: float = 1.8,
             *, settings: IntegrationSettings | None = None, cancel=None) -> list[dict]:
    """Fold betas versus xs for several B (the bistability region as a map): one row per
    (B, xs) with the branch's folds [{"beta", "amplitude", "kind"}]."""
    rows = []
    for b in B_values:
        for xs in xs_values:
            br = continue_branch(model, "beta", beta_lo, beta_hi, xs_norm=xs, B=b, settings=settings, cancel=cancel)
            rows.append({"B": float(b), "xs": float(xs), "folds": [f.to_json() for f in br.folds],
                         "failure": br.failure})
    return rows

