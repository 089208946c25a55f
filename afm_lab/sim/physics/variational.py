"""The period map of eq. 12 with its exact derivatives, in one compiled RK4 pass.

:func:`period_map_var` advances [x, v] by one drive period with the steps (and sub-steps
near the sample) of :func:`afm_lab.sim.physics.kernels._one_period`, and carries alongside
the tangent-linear RK4 step: the 2x2 monodromy matrix d(x, v)(T)/d(x0, v0) and the
derivative of the end state with respect to one parameter (beta or xs). It differentiates
the discrete map itself, so Newton on it converges quadratically.

Contact switching: the DMT force is continuous at the contact gap a0 but its stiffness
jumps there (2 c_att/a0^3 outside, 0 inside). A fixed-step RK4 whose stages straddle a0
makes the map's derivative jump whenever a stage crosses a0, which puts spurious small
folds on the branch. So a step in which the gap crosses a0 is split at the crossing
(located by Newton in the cut to round-off) and each piece uses one force law, extended
smoothly past a0; the cut moves with the state and the parameters, and that dependence
(d end / d cut times d cut / d state) is added to the tangent, so the tangent is the
derivative of the located map. (For the exact flow the saltation matrix is the identity,
the vector field being continuous; the added term is the discrete map's remainder.)
Lennard-Jones is smooth and needs no location. The located map differs from the
integrate kernel's unlocated one by its RK4 error at the crossing (~1e-5 A0 at 200 steps
per period), well inside the 1e-4 A0 agreement of the sweeps.

A beta derivative acts only through the step h = 2 pi / (beta N): the drive tables are
tabulated in the phase beta*tau and do not depend on beta.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from afm_lab.sim.physics.forces import tip_sample_force_norm
from afm_lab.sim.physics.kernels import (
    OUT_H1_COS, OUT_H1_SIN, OUT_MAX, OUT_MEAN, OUT_MIN, _drive_at, _substeps, _track_extremes,
)
from afm_lab.sim.physics.params import FORCE_DMT, FORCE_LJ, FP_A0, FP_C_ATT, FP_C_LJ, FP_C_REP, FP_MODEL

#: Columns of the 2x3 ``jac`` filled by :func:`period_map_var`: d/dx0, d/dv0, d/dparameter.
JAC_X0, JAC_V0, JAC_PARAM = 0, 1, 2


@njit(cache=True, nogil=True)
def tip_sample_stiffness_norm(gap_norm: float, fp: np.ndarray) -> float:
    """d F_ts / d gap of :func:`tip_sample_force_norm` (normalized; one-sided at a0)."""
    model = int(fp[FP_MODEL])
    c_att = fp[FP_C_ATT]
    a0 = fp[FP_A0]
    if model == FORCE_DMT:
        if gap_norm >= a0:
            return 2.0 * c_att / (gap_norm * gap_norm * gap_norm)
        return -1.5 * fp[FP_C_REP] * math.sqrt(a0 - gap_norm)
    if model == FORCE_LJ:
        if gap_norm <= 0.2 * a0:
            return 0.0  # the force is clamped there
        d = gap_norm
        d3 = d * d * d
        d9 = d3 * d3 * d3
        return -8.0 * fp[FP_C_LJ] / d9 + 2.0 * c_att / d3
    return 0.0


#: Force branches for :func:`_force_mode`: the side of the DMT contact a sub-step is on.
MODE_AUTO, MODE_FREE, MODE_CONTACT = -1, 0, 1


@njit(cache=True, nogil=True)
def _force_mode(gap, fp, mode):
    """(force, stiffness) at ``gap`` on the DMT side ``mode`` (MODE_FREE: the attractive
    formula, MODE_CONTACT: the contact formula, each extended smoothly past a0), or of
    the actual side (MODE_AUTO, and always for Lennard-Jones / no force)."""
    if int(fp[FP_MODEL]) == FORCE_DMT and mode != MODE_AUTO:
        a0 = fp[FP_A0]
        c_att = fp[FP_C_ATT]
        if mode == MODE_FREE:
            g = gap if gap > 0.05 * a0 else 0.05 * a0
            return -c_att / (g * g), 2.0 * c_att / (g * g * g)
        ind = a0 - gap
        if ind < 0.0:
            ind = 0.0
        r = math.sqrt(ind)
        return -c_att / (a0 * a0) + fp[FP_C_REP] * ind * r, -1.5 * fp[FP_C_REP] * r
    return tip_sample_force_norm(gap, fp), tip_sample_stiffness_norm(gap, fp)


@njit(cache=True, nogil=True)
def _rk4_var(x, v, h, d0, dm, d1, fp, xs, inv_q, tan, dh, dxs, ncol, mode):
    """One RK4 step of (x, v) and of the first ``ncol`` tangent columns of ``tan`` (2x3, in place).

    Column j carries (dx, dv); columns see the step change ``dh[j]`` and the offset
    change ``dxs[j]``; the force is taken on DMT side ``mode`` (see :func:`_force_mode`).
    Returns the new (x, v)."""
    hh = 0.5 * h
    # stage 1
    g1 = x + xs
    f1, s1 = _force_mode(g1, fp, mode)
    k1x = v
    k1v = d0 - inv_q * v - x + f1
    # stage 2
    x2 = x + hh * k1x
    v2 = v + hh * k1v
    g2 = x2 + xs
    f2, s2 = _force_mode(g2, fp, mode)
    k2x = v2
    k2v = dm - inv_q * v2 - x2 + f2
    # stage 3
    x3 = x + hh * k2x
    v3 = v + hh * k2v
    g3 = x3 + xs
    f3, s3 = _force_mode(g3, fp, mode)
    k3x = v3
    k3v = dm - inv_q * v3 - x3 + f3
    # stage 4
    x4 = x + h * k3x
    v4 = v + h * k3v
    g4 = x4 + xs
    f4, s4 = _force_mode(g4, fp, mode)
    k4x = v4
    k4v = d1 - inv_q * v4 - x4 + f4
    sx = k1x + 2.0 * k2x + 2.0 * k3x + k4x
    sv = k1v + 2.0 * k2v + 2.0 * k3v + k4v
    h6 = h / 6.0
    for j in range(ncol):
        ex = tan[0, j]
        ev = tan[1, j]
        eh = dh[j]
        es = dxs[j]
        a1x = ev
        a1v = -inv_q * ev - ex + s1 * (ex + es)
        y2x = ex + 0.5 * eh * k1x + hh * a1x
        y2v = ev + 0.5 * eh * k1v + hh * a1v
        a2x = y2v
        a2v = -inv_q * y2v - y2x + s2 * (y2x + es)
        y3x = ex + 0.5 * eh * k2x + hh * a2x
        y3v = ev + 0.5 * eh * k2v + hh * a2v
        a3x = y3v
        a3v = -inv_q * y3v - y3x + s3 * (y3x + es)
        y4x = ex + eh * k3x + h * a3x
        y4v = ev + eh * k3v + h * a3v
        a4x = y4v
        a4v = -inv_q * y4v - y4x + s4 * (y4x + es)
        tan[0, j] = ex + eh / 6.0 * sx + h6 * (a1x + 2.0 * a2x + 2.0 * a3x + a4x)
        tan[1, j] = ev + eh / 6.0 * sv + h6 * (a1v + 2.0 * a2v + 2.0 * a3v + a4v)
    return x + h6 * sx, v + h6 * sv


@njit(cache=True, nogil=True)
def _herm(s, x0, v0, x1, v1, h):
    """Cubic Hermite interpolant of a step at s in [0, 1]."""
    s2 = s * s
    s3 = s2 * s
    return ((2.0 * s3 - 3.0 * s2 + 1.0) * x0 + (s3 - 2.0 * s2 + s) * h * v0
            + (-2.0 * s3 + 3.0 * s2) * x1 + (s3 - s2) * h * v1)


@njit(cache=True, nogil=True)
def _herm_root(a, b, level, x0, v0, x1, v1, h):
    """s in [a, b] where the Hermite interpolant crosses ``level`` (bisection; the
    interpolant is on opposite sides of ``level`` at a and b)."""
    fa = _herm(a, x0, v0, x1, v1, h) - level
    for _ in range(50):
        m = 0.5 * (a + b)
        fm = _herm(m, x0, v0, x1, v1, h) - level
        if (fm > 0.0) == (fa > 0.0):
            a = m
            fa = fm
        else:
            b = m
    return 0.5 * (a + b)


@njit(cache=True, nogil=True)
def _herm_turn(x0, v0, x1, v1, h):
    """s in [0, 1] of the interpolant's turning point (v0, v1 of opposite signs)."""
    a = 0.0
    b = 1.0
    # derivative of the interpolant / h is a quadratic in s; bisection on its sign
    for _ in range(50):
        m = 0.5 * (a + b)
        e = 1e-7
        dm = _herm(m + e, x0, v0, x1, v1, h) - _herm(m - e, x0, v0, x1, v1, h)
        if (dm > 0.0) == (v0 > 0.0):
            a = m
        else:
            b = m
    return 0.5 * (a + b)


@njit(cache=True, nogil=True)
def _pieces(x, v, h, d0, dm, d1, fp, xs, inv_q, cuts, last, mode0, dummy_t, dummy):
    """State only: RK4 pieces 0..``last`` of a step split at ``cuts`` (fractions, cuts[0]
    = 0), alternating contact sides from ``mode0``. Returns (x, v) after piece ``last``.
    A piece of negative length (a cut perturbed past its neighbour or the step's end, for
    the difference quotients) is integrated backwards, the smooth extension. ``dummy_t``
    (2x3) and ``dummy`` (3) are scratch arrays (no tangent is carried)."""
    mode = mode0
    for k in range(last + 1):
        sa = cuts[k]
        sb = cuts[k + 1]
        frac = sb - sa
        if frac != 0.0:  # < 0 when a perturbed cut passes its neighbour: smooth extension
            e0 = _drive_at(sa, d0, dm, d1)
            em = _drive_at(0.5 * (sa + sb), d0, dm, d1)
            e1 = _drive_at(sb, d0, dm, d1)
            x, v = _rk4_var(x, v, frac * h, e0, em, e1, fp, xs, inv_q, dummy_t, dummy, dummy, 0, mode)
        mode = MODE_CONTACT if mode == MODE_FREE else MODE_FREE
    return x, v


@njit(cache=True, nogil=True)
def _located_step(x, v, h, d0, dm, d1, fp, xs, inv_q, tan, dh, dxs, ncol, trial, pmax, pmin, scratch_t, scratch):
    """One step of length h with the DMT contact switch located inside it.

    The step is first taken on the side of the contact where it starts. If the gap
    crosses a0 during it (ends on the other side, or dips across and back, seen at the
    Hermite turning point), it is redone as sub-steps split at the crossings, each on its
    own side, so every RK4 stage sees one smooth force law and the map stays smooth in
    the orbit and parameters. Returns (x, v, pmax, pmin); ``tan`` is advanced."""
    a0 = fp[FP_A0]
    level = a0 - xs
    if int(fp[FP_MODEL]) != FORCE_DMT:
        x1, v1 = _rk4_var(x, v, h, d0, dm, d1, fp, xs, inv_q, tan, dh, dxs, ncol, MODE_AUTO)
        pmax, pmin = _track_extremes(x, v, x1, v1, h, pmax, pmin)
        return x1, v1, pmax, pmin
    outside = x > level
    mode0 = MODE_FREE if outside else MODE_CONTACT
    x0_ = x
    v0_ = v
    for i in range(2):
        for j in range(3):
            trial[i, j] = tan[i, j]
    x1, v1 = _rk4_var(x, v, h, d0, dm, d1, fp, xs, inv_q, trial, dh, dxs, ncol, mode0)
    n_cut = 0
    c1 = 0.0
    c2 = 0.0
    if (x1 > level) != outside:
        n_cut = 1
        c1 = _herm_root(0.0, 1.0, level, x, v, x1, v1, h)
    elif (v < 0.0) == outside and (v1 > 0.0) == outside and v != 0.0:
        # turning point inside the step: outside moving in (v < 0) then out, or in contact
        # moving out (v > 0) then back
        st = _herm_turn(x, v, x1, v1, h)
        xt = _herm(st, x, v, x1, v1, h)
        if (xt > level) != outside:
            n_cut = 2
            c1 = _herm_root(0.0, st, level, x, v, x1, v1, h)
            c2 = _herm_root(st, 1.0, level, x, v, x1, v1, h)
    if n_cut == 0:
        for i in range(2):
            for j in range(3):
                tan[i, j] = trial[i, j]
        pmax, pmin = _track_extremes(x, v, x1, v1, h, pmax, pmin)
        return x1, v1, pmax, pmin
    cuts = np.empty(4)
    cuts[0] = 0.0
    cuts[1] = c1
    cuts[2] = 1.0 if n_cut == 1 else c2
    cuts[3] = 1.0
    n_p = n_cut + 1
    # Move each cut onto its crossing (Newton in the cut, state only) so that the gap at
    # the end of every piece but the last is a0 to round-off.
    for k in range(n_cut):
        for _ in range(8):
            xe, ve = _pieces(x, v, h, d0, dm, d1, fp, xs, inv_q, cuts, k, mode0, scratch_t, scratch)
            err = xe - level
            if abs(err) < 1e-15 or ve == 0.0:
                break
            nc = cuts[k + 1] - err / (ve * h)
            lo_c = cuts[k]
            hi_c = cuts[k + 2]
            if nc <= lo_c:
                nc = 0.5 * (lo_c + cuts[k + 1])
            elif nc >= hi_c:
                nc = 0.5 * (cuts[k + 1] + hi_c)
            cuts[k + 1] = nc
    # Pieces with the tangent (cuts held fixed); keep the x-row after each cut.
    dh_piece = np.empty(3)
    t_cut = np.zeros((2, 3))  # row k: d x(after piece k) / d columns, cuts fixed
    mode = mode0
    for k in range(n_p):
        sa = cuts[k]
        sb = cuts[k + 1]
        frac = sb - sa
        if frac > 0.0:
            for j in range(3):
                dh_piece[j] = frac * dh[j]
            e0 = _drive_at(sa, d0, dm, d1)
            em = _drive_at(0.5 * (sa + sb), d0, dm, d1)
            e1 = _drive_at(sb, d0, dm, d1)
            xn, vn = _rk4_var(x, v, frac * h, e0, em, e1, fp, xs, inv_q, tan, dh_piece, dxs, ncol, mode)
            pmax, pmin = _track_extremes(x, v, xn, vn, frac * h, pmax, pmin)
            x = xn
            v = vn
        if k < n_cut:
            for j in range(3):
                t_cut[k, j] = tan[0, j]
        mode = MODE_CONTACT if mode == MODE_FREE else MODE_FREE
    # The cuts move with the start state and parameters (gap = a0 at each cut): add
    # (d end / d cut) (d cut / d column), both sensitivities by central differences of
    # the state-only pieces (a few RK4 steps, at crossing steps only).
    # The piece after a cut starts at zero indentation, where the contact force goes as
    # indentation^1.5: a central difference there errs by O(eps^0.5), so two of them
    # (eps and eps/4) are combined to cancel that term (Richardson).
    a_k = np.empty(2)  # d x(after piece k) / d cut k
    b10 = 0.0  # d x(after piece 1) / d cut 0
    dend = np.empty((2, 2))  # d end / d cut k
    for k in range(n_cut):
        keep = cuts[k + 1]
        for r in range(2):
            eps = 1e-6 if r == 0 else 0.25e-6
            cuts[k + 1] = keep + eps
            xp, vp = _pieces(x0_, v0_, h, d0, dm, d1, fp, xs, inv_q, cuts, n_p - 1, mode0, scratch_t, scratch)
            xkp, _ = _pieces(x0_, v0_, h, d0, dm, d1, fp, xs, inv_q, cuts, k, mode0, scratch_t, scratch)
            x1p = 0.0
            if k == 0 and n_cut == 2:
                x1p, _ = _pieces(x0_, v0_, h, d0, dm, d1, fp, xs, inv_q, cuts, 1, mode0, scratch_t, scratch)
            cuts[k + 1] = keep - eps
            xm, vm = _pieces(x0_, v0_, h, d0, dm, d1, fp, xs, inv_q, cuts, n_p - 1, mode0, scratch_t, scratch)
            xkm, _ = _pieces(x0_, v0_, h, d0, dm, d1, fp, xs, inv_q, cuts, k, mode0, scratch_t, scratch)
            x1m = 0.0
            if k == 0 and n_cut == 2:
                x1m, _ = _pieces(x0_, v0_, h, d0, dm, d1, fp, xs, inv_q, cuts, 1, mode0, scratch_t, scratch)
            w = -1.0 if r == 0 else 2.0  # D = 2 D(eps/4) - D(eps)
            if r == 0:
                dend[k, 0] = 0.0
                dend[k, 1] = 0.0
                a_k[k] = 0.0
                if k == 0:
                    b10 = 0.0
            dend[k, 0] += w * (xp - xm) / (2.0 * eps)
            dend[k, 1] += w * (vp - vm) / (2.0 * eps)
            a_k[k] += w * (xkp - xkm) / (2.0 * eps)
            if k == 0 and n_cut == 2:
                b10 += w * (x1p - x1m) / (2.0 * eps)
        cuts[k + 1] = keep
    for j in range(ncol):
        dc0 = -(t_cut[0, j] + dxs[j]) / a_k[0]
        tan[0, j] += dend[0, 0] * dc0
        tan[1, j] += dend[0, 1] * dc0
        if n_cut == 2:
            dc1 = -(t_cut[1, j] + dxs[j] + b10 * dc0) / a_k[1]
            tan[0, j] += dend[1, 0] * dc1
            tan[1, j] += dend[1, 1] * dc1
    return x, v, pmax, pmin


@njit(cache=True, nogil=True)
def period_map_var(state, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega,
                   dh_dparam, dxs_dparam, jac, out):
    """One drive period from ``state`` = [x0, v0] (updated in place to the end state).

    ``jac`` (2x3) receives [d end / d x0, d end / d v0, d end / d parameter], where the
    parameter moves the step by ``dh_dparam`` (beta: -h/beta) and the offset by
    ``dxs_dparam`` (xs: 1); both 0 leaves the third column 0. ``out`` receives the
    period's OUT_MAX, OUT_MIN, OUT_H1_COS, OUT_H1_SIN and OUT_MEAN as
    :func:`kernels._one_period` computes them. Steps are those of ``_one_period`` (same
    sub-steps near the sample), with the DMT contact switch located (``_located_step``).
    """
    n = cos_tab.shape[0]
    x = state[0]
    v = state[1]
    for i in range(2):
        for j in range(3):
            jac[i, j] = 0.0
    jac[0, 0] = 1.0
    jac[1, 1] = 1.0
    dh = np.zeros(3)
    dxs = np.zeros(3)
    dxs[2] = dxs_dparam
    trial = np.empty((2, 3))
    scratch_t = np.zeros((2, 3))
    scratch = np.zeros(3)
    # Without a parameter the third column is skipped (a third less work per step).
    ncol = 2 if (dh_dparam == 0.0 and dxs_dparam == 0.0) else 3
    pmax = x
    pmin = x
    c_sum = 0.0
    s_sum = 0.0
    m_sum = 0.0
    a0_zone = 2.0 * fp[FP_A0]
    for i in range(n):
        c_sum += x * cos_tab[i]
        s_sum += x * sin_tab[i]
        m_sum += x
        d0 = drive_half[2 * i]
        dm = drive_half[2 * i + 1]
        d1 = drive_half[2 * i + 2]
        m = 1
        near = x + xs_norm + min(0.0, v * h) <= a0_zone
        if max_h_omega > 0.0 and near:
            m = _substeps(x, v, h, fp, xs_norm, max_h_omega)
        if m > 1 or near:
            hs = h / m
            dh[2] = dh_dparam / m
            for k in range(m):
                s0 = k / m
                e0 = _drive_at(s0, d0, dm, d1)
                em = _drive_at(s0 + 0.5 / m, d0, dm, d1)
                e1 = _drive_at(s0 + 1.0 / m, d0, dm, d1)
                x, v, pmax, pmin = _located_step(x, v, hs, e0, em, e1, fp, xs_norm, inv_q, jac, dh, dxs,
                                                 ncol, trial, pmax, pmin, scratch_t, scratch)
        else:
            # Far from the sample (gap > 2 a0 all step): one smooth force law.
            dh[2] = dh_dparam
            x1, v1 = _rk4_var(x, v, h, d0, dm, d1, fp, xs_norm, inv_q, jac, dh, dxs, ncol, MODE_AUTO)
            pmax, pmin = _track_extremes(x, v, x1, v1, h, pmax, pmin)
            x = x1
            v = v1
    state[0] = x
    state[1] = v
    out[OUT_MAX] = pmax
    out[OUT_MIN] = pmin
    out[OUT_H1_COS] = c_sum
    out[OUT_H1_SIN] = s_sum
    out[OUT_MEAN] = m_sum / n


@njit(cache=True, nogil=True)
def newton_fixed(u, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega,
                 tol, max_iter, max_step, jac, out):
    """Newton on P(u) - u = 0 at fixed beta (via ``h``) and xs; ``u`` updated in place.

    Each iteration is one :func:`period_map_var` pass; steps longer than ``max_step`` are
    shortened. Returns (evaluations, last residual |P(u) - u|); converged when the
    residual < ``tol``, and then ``jac``/``out`` belong to the returned ``u``.
    """
    end = np.empty(2)
    res = np.inf
    for it in range(1, max_iter + 1):
        end[0] = u[0]
        end[1] = u[1]
        period_map_var(end, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega, 0.0, 0.0, jac, out)
        r0 = end[0] - u[0]
        r1 = end[1] - u[1]
        res = math.sqrt(r0 * r0 + r1 * r1)
        if not math.isfinite(res):
            return it, res
        if res < tol:
            return it, res
        a = jac[0, 0] - 1.0
        b = jac[0, 1]
        c = jac[1, 0]
        d = jac[1, 1] - 1.0
        det = a * d - b * c
        if det == 0.0:
            return it, res
        dx = -(d * r0 - b * r1) / det
        dv = -(-c * r0 + a * r1) / det
        step = math.sqrt(dx * dx + dv * dv)
        if step > max_step:
            dx *= max_step / step
            dv *= max_step / step
        u[0] += dx
        u[1] += dv
    return max_iter, res
