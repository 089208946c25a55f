"""Compiled fixed-step integrator of the normalized cantilever (thesis eq. 12).

    x'' + x'/Q + x = f_drive(tau) + F_ts(x + xs)

Classical RK4 with a whole number of steps per drive period. The drive is tabulated once
per frequency at the step's start, mid and end points (``drive_half``, length 2N+1), so a
drive made of any number of harmonics costs nothing per step and is exactly periodic.
Every period restarts the drive phase at zero (the thesis re-runs its Simulink model one
period at a time), so a frequency change is phase-continuous, as in the experiments.

Steps that may reach the stiff part of the tip-sample force are split into sub-steps so
that h * omega_contact stays below ``max_h_omega`` (``<= 0`` disables this); the DMT
contact (~40 k) rarely needs it, the Lennard-Jones wall (1/d^8, > 1000 k) does.

Per period the kernels record the maximum and minimum of x (samples plus the extremum
of the cubic Hermite interpolant where the velocity changes sign, so the peak error is
O(h^4) rather than O(h^2)) and the first-harmonic Fourier sums.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from afm_lab.sim.physics.forces import tip_sample_force_norm
from afm_lab.sim.physics.params import FP_A0

#: Indices of the [x, v] state array the period kernels advance (normalized deflection
#: and velocity).
STATE_X, STATE_V = 0, 1
#: Indices of the ``out`` array filled by :func:`integrate_to_steady`.
OUT_MAX, OUT_MIN, OUT_H1_COS, OUT_H1_SIN, OUT_MEAN, OUT_CONVERGED = 0, 1, 2, 3, 4, 5
OUT_SIZE = 6


# ``_accel`` and ``_rk4`` are the one right-hand side and RK4 step of eq. 12; the
# sampled-drive integrator (``sim.physics.stream_kernel``) calls them too.
@njit(cache=True, nogil=True)
def _accel(x, v, drive, fp, xs_norm, inv_q):
    """x'' of eq. 12 at (x, v) with drive force ``drive`` and rest gap ``xs_norm``."""
    return drive - inv_q * v - x + tip_sample_force_norm(x + xs_norm, fp)


@njit(cache=True, nogil=True)
def _hermite_extremum(x0, v0, x1, v1, h):
    """Value of the cubic Hermite interpolant at its stationary point inside the step
    (v0 and v1 have opposite signs, so there is exactly one)."""
    dx = x0 - x1
    a = 6.0 * dx + 3.0 * h * (v0 + v1)
    b = -6.0 * dx - h * (4.0 * v0 + 2.0 * v1)
    c = h * v0
    if abs(a) < 1e-14 * (abs(b) + abs(c)):
        s = -c / b
    else:
        disc = b * b - 4.0 * a * c
        if disc < 0.0:
            disc = 0.0
        sq = math.sqrt(disc)
        qq = -0.5 * (b + sq) if b >= 0.0 else -0.5 * (b - sq)
        s = qq / a
        if not (0.0 <= s <= 1.0) and qq != 0.0:
            s = c / qq
    if s < 0.0:
        s = 0.0
    elif s > 1.0:
        s = 1.0
    s2 = s * s
    s3 = s2 * s
    return (
        (2.0 * s3 - 3.0 * s2 + 1.0) * x0
        + (s3 - 2.0 * s2 + s) * h * v0
        + (-2.0 * s3 + 3.0 * s2) * x1
        + (s3 - s2) * h * v1
    )


@njit(cache=True, nogil=True)
def _rk4(x, v, h, d0, dm, d1, fp, xs_norm, inv_q):
    """One classical RK4 step with the drive at the start, middle and end of the step."""
    hh = 0.5 * h
    k1x = v
    k1v = _accel(x, v, d0, fp, xs_norm, inv_q)
    k2x = v + hh * k1v
    k2v = _accel(x + hh * k1x, k2x, dm, fp, xs_norm, inv_q)
    k3x = v + hh * k2v
    k3v = _accel(x + hh * k2x, k3x, dm, fp, xs_norm, inv_q)
    k4x = v + h * k3v
    k4v = _accel(x + h * k3x, k4x, d1, fp, xs_norm, inv_q)
    h6 = h / 6.0
    return (x + h6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
            v + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v))


@njit(cache=True, nogil=True)
def _drive_at(s, d0, dm, d1):
    """Quadratic (Lagrange) interpolation of the drive inside a step, s in [0, 1]."""
    return d0 * (1.0 - s) * (1.0 - 2.0 * s) + dm * 4.0 * s * (1.0 - s) + d1 * s * (2.0 * s - 1.0)


@njit(cache=True, nogil=True)
def _substeps(x, v, h, fp, xs_norm, max_h_omega):
    """Sub-steps needed so that h_sub * omega_contact <= ``max_h_omega`` near the wall.

    Only when the tip may reach the force's stiff range (gap below 2 a0) during the step;
    the local contact stiffness is a central difference of the force.
    """
    a0 = fp[FP_A0]
    gap = x + xs_norm + min(0.0, v * h)
    if gap > 2.0 * a0:
        return 1
    g = gap if gap > 0.3 * a0 else 0.3 * a0
    dg = 1e-4 * a0
    stiff = (tip_sample_force_norm(g - dg, fp) - tip_sample_force_norm(g + dg, fp)) / (2.0 * dg)
    omega = math.sqrt(1.0 + (stiff if stiff > 0.0 else 0.0))
    m = int(math.ceil(h * omega / max_h_omega))
    if m < 1:
        return 1
    return m if m < 256 else 256


@njit(cache=True, nogil=True)
def _track_extremes(x, v, x1, v1, h, pmax, pmin):
    """The period's extremes after a step (x, v) -> (x1, v1) of length h: the new point,
    and where the velocity changed sign the Hermite-interpolated turning point.
    Returns (pmax, pmin)."""
    if x1 > pmax:
        pmax = x1
    elif x1 < pmin:
        pmin = x1
    if v > 0.0 and v1 <= 0.0:
        xe = _hermite_extremum(x, v, x1, v1, h)
        if xe > pmax:
            pmax = xe
    elif v < 0.0 and v1 >= 0.0:
        xe = _hermite_extremum(x, v, x1, v1, h)
        if xe < pmin:
            pmin = xe
    return pmax, pmin


@njit(cache=True, nogil=True)
def _substep_block(x, v, h, m, d0, dm, d1, fp, xs_norm, inv_q, pmax, pmin):
    """One step of length h as ``m`` RK4 sub-steps (drive interpolated), tracking the
    period's extremes. Returns (x, v, pmax, pmin)."""
    hs = h / m
    for j in range(m):
        s0 = j / m
        e0 = _drive_at(s0, d0, dm, d1)
        em = _drive_at(s0 + 0.5 / m, d0, dm, d1)
        e1 = _drive_at(s0 + 1.0 / m, d0, dm, d1)
        x1, v1 = _rk4(x, v, hs, e0, em, e1, fp, xs_norm, inv_q)
        pmax, pmin = _track_extremes(x, v, x1, v1, hs, pmax, pmin)
        x = x1
        v = v1
    return x, v, pmax, pmin


@njit(cache=True, nogil=True)
def _one_period(state, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega, xs_trace, out):
    """Advance ``state`` = [x, v] by one drive period; fill ``out`` (see OUT_*).

    ``xs_trace`` (length N+1, or length 0) receives x at every step when non-empty.
    Steps that may reach the stiff part of the tip-sample force are split into
    sub-steps (see :func:`_substeps`), so a stiff contact (Lennard-Jones) stays stable.
    """
    n = cos_tab.shape[0]
    x = state[STATE_X]
    v = state[STATE_V]
    pmax = x
    pmin = x
    c_sum = 0.0
    s_sum = 0.0
    m_sum = 0.0
    record = xs_trace.shape[0] > 0
    if record:
        xs_trace[0] = x
    a0_zone = 2.0 * fp[FP_A0]
    hh = 0.5 * h
    h6 = h / 6.0
    for i in range(n):
        c_sum += x * cos_tab[i]
        s_sum += x * sin_tab[i]
        m_sum += x
        d0 = drive_half[2 * i]
        dm = drive_half[2 * i + 1]
        d1 = drive_half[2 * i + 2]
        m = 1
        if max_h_omega > 0.0 and x + xs_norm + min(0.0, v * h) <= a0_zone:
            m = _substeps(x, v, h, fp, xs_norm, max_h_omega)
        if m > 1:
            x, v, pmax, pmin = _substep_block(x, v, h, m, d0, dm, d1, fp, xs_norm, inv_q, pmax, pmin)
        else:
            # Fast path: most steps of every period. RK4 written out (as _rk4): calling
            # _rk4 here, even with inline="always", made the sweep ~50 % slower.
            k1x = v
            k1v = _accel(x, v, d0, fp, xs_norm, inv_q)
            k2x = v + hh * k1v
            k2v = _accel(x + hh * k1x, k2x, dm, fp, xs_norm, inv_q)
            k3x = v + hh * k2v
            k3v = _accel(x + hh * k2x, k3x, dm, fp, xs_norm, inv_q)
            k4x = v + h * k3v
            k4v = _accel(x + h * k3x, k4x, d1, fp, xs_norm, inv_q)
            x1 = x + h6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
            v1 = v + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            pmax, pmin = _track_extremes(x, v, x1, v1, h, pmax, pmin)
            x = x1
            v = v1
        if record:
            xs_trace[i + 1] = x
    state[STATE_X] = x
    state[STATE_V] = v
    out[OUT_MAX] = pmax
    out[OUT_MIN] = pmin
    out[OUT_H1_COS] = c_sum
    out[OUT_H1_SIN] = s_sum
    out[OUT_MEAN] = m_sum / n


@njit(cache=True, nogil=True)
def integrate_to_steady(
    state, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega,
    window, tol, min_periods, max_periods, per_max, per_min, out,
):
    """Integrate whole periods until the thesis's steady-state test passes.

    Test (Appendix B.2): after at least ``window`` periods, the 2-norm over the last
    ``window`` periods of (per-period maximum - latest maximum) is below ``tol``, and the
    same for the minimum. ``tol < 0`` disables the test (runs ``max_periods``).
    ``per_max`` / ``per_min`` (length >= max_periods) receive each period's extremes.
    Returns the number of periods integrated. ``out`` holds the last period's values and
    ``out[OUT_CONVERGED]`` is 1.0 when the test passed, 0.0 when ``max_periods`` ran out
    (the caller reports that).
    """
    empty = np.empty(0)
    tol2 = tol * tol
    n_done = 0
    out[OUT_CONVERGED] = 0.0
    while n_done < max_periods:
        _one_period(state, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega, empty, out)
        per_max[n_done] = out[OUT_MAX]
        per_min[n_done] = out[OUT_MIN]
        n_done += 1
        if tol >= 0.0 and n_done >= window and n_done >= min_periods:
            last_max = out[OUT_MAX]
            last_min = out[OUT_MIN]
            s_max = 0.0
            s_min = 0.0
            for j in range(n_done - window, n_done):
                dmax = per_max[j] - last_max
                dmin = per_min[j] - last_min
                s_max += dmax * dmax
                s_min += dmin * dmin
                if s_max >= tol2 or s_min >= tol2:
                    break
            if s_max < tol2 and s_min < tol2:
                out[OUT_CONVERGED] = 1.0
                return n_done
    out[OUT_CONVERGED] = 0.0
    return n_done


@njit(cache=True, nogil=True)
def integrate_record(
    state, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega, n_periods,
    per_max, per_min, trace,
):
    """Integrate exactly ``n_periods`` periods, storing each period's extremes and, when
    ``trace`` is non-empty (length n_periods*N + 1), x at every step."""
    n = cos_tab.shape[0]
    out = np.zeros(OUT_SIZE)
    record = trace.shape[0] > 0
    empty = np.empty(0)
    for p in range(n_periods):
        if record:
            _one_period(state, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega,
                        trace[p * n: (p + 1) * n + 1], out)
        else:
            _one_period(state, drive_half, cos_tab, sin_tab, fp, xs_norm, inv_q, h, max_h_omega, empty, out)
        per_max[p] = out[OUT_MAX]
        per_min[p] = out[OUT_MIN]
    return out
