"""Numba integrator for the cantilever driven by a *sampled* drive stream.

The virtual AFM feeds the generator's actual samples into the normalized model
(thesis eq. 12)::

    x'' + x'/Q + x = f_drive(tau) + F_ts(x + xs) / (k A0)

``f_drive`` is the generator's sample stream, linearly interpolated between samples (the
generator's reconstruction filter makes its output smooth; linear interpolation changes the
fundamental by ``sinc^2(f/fs)``, below 5e-4 at 85 samples per cycle) and scaled by
``drive_scale`` (normalized force per normalized sample). Positions are in *generator
samples* relative to the start of the drive array; the step in samples ``du`` may be a
fraction of a sample (fast oscillator, slow generator) or several samples.

Fixed-step classical RK4. The tip-sample gap ``xs`` moves linearly across one call
(``gap0 + gap_slope * step``, evaluated at the step midpoint) so drift and creep are
continuous. Optional outputs at arbitrary sample positions (a digitizer record) are
interpolated inside the step with cubic Hermite polynomials from (x, v) at both ends, which
is fourth-order accurate like the integrator.

The state array also carries the Nanoscope RMS converter emulation: an AC-coupling
low-pass that tracks the mean deflection (``x_dc``) and a mean-square low-pass of the
AC part (``ms``), each updated every step with its own smoothing factor.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from afm_lab.sim.physics.kernels import _rk4  # the one RK4 step of eq. 12 (compiled into these kernels)

#: Indices in the state array passed to ``integrate_stream``.
ST_X, ST_V, ST_DC, ST_MS = 0, 1, 2, 3
STATE_SIZE = 4
#: Indices in the statistics array (accumulated over a call).
SS_N, SS_SUM_X, SS_SUM_XX, SS_MAX_X, SS_MIN_X = 0, 1, 2, 3, 4
STATS_SIZE = 5


def new_state() -> np.ndarray:
    """A cantilever at rest with the RMS converter reading zero."""
    return np.zeros(STATE_SIZE, dtype=np.float64)


def new_stats() -> np.ndarray:
    """Empty statistics accumulator (count, sums, max, min)."""
    st = np.zeros(STATS_SIZE, dtype=np.float64)
    st[SS_MAX_X] = -np.inf
    st[SS_MIN_X] = np.inf
    return st


@njit(cache=True, nogil=True)
def _drive_at(drive, n_drive, next_value, hold_value, u):
    """Linearly interpolated drive sample at position ``u`` (samples). ``n_drive == 0``
    means a constant ``hold_value``; index ``n_drive`` is ``next_value`` (the sample that
    follows the array in the stream)."""
    if n_drive == 0:
        return hold_value
    i = int(math.floor(u))
    if i < 0:
        i = 0
    f = u - i
    if i >= n_drive:
        return next_value
    a = drive[i]
    b = drive[i + 1] if i + 1 < n_drive else next_value
    return a + (b - a) * f


@njit(cache=True, nogil=True)
def settle_periods(state, drive, n_drive, hold_value, drive_scale, u0, du, m, max_periods,
                   tol, confirm, h_norm, inv_q, gap0, gap_slope, fp, alpha_dc, alpha_ms,
                   last_stats):
    """Integrate whole drive periods of ``m`` steps of ``du`` samples from ``u0`` (a
    position inside a record that repeats, so positions wrap modulo ``n_drive``) until
    the state at the period boundary changes by less than ``tol`` (|dx| + |dv|) for
    ``confirm`` periods in a row, or ``max_periods``. ``last_stats`` receives the
    statistics of the last period. Returns the number of periods integrated, negative
    when it stopped without settling.
    """
    x = state[ST_X]
    v = state[ST_V]
    dc = state[ST_DC]
    ms = state[ST_MS]
    calm = 0
    step = 0
    wrap = float(n_drive) if n_drive > 0 else 0.0
    for period in range(max_periods):
        x_start = x
        v_start = v
        n = 0.0
        sx = 0.0
        sxx = 0.0
        xmax = -np.inf
        xmin = np.inf
        for j in range(m):
            ua = u0 + (period * m + j) * du
            if wrap > 0.0:
                ua = ua - wrap * math.floor(ua / wrap)
            gap = gap0 + gap_slope * (step + 0.5)
            da = drive_scale * _drive_at(drive, n_drive, drive[0], hold_value, ua)
            dm = drive_scale * _drive_at(drive, n_drive, drive[0], hold_value, ua + 0.5 * du)
            db = drive_scale * _drive_at(drive, n_drive, drive[0], hold_value, ua + du)
            x, v = _rk4(x, v, h_norm, da, dm, db, fp, gap, inv_q)
            dc += alpha_dc * (x - dc)
            ac = x - dc
            ms += alpha_ms * (ac * ac - ms)
            n += 1.0
            sx += x
            sxx += x * x
            if x > xmax:
                xmax = x
            if x < xmin:
                xmin = x
            step += 1
        last_stats[SS_N] = n
        last_stats[SS_SUM_X] = sx
        last_stats[SS_SUM_XX] = sxx
        last_stats[SS_MAX_X] = xmax
        last_stats[SS_MIN_X] = xmin
        if not (math.isfinite(x) and math.isfinite(v)):
            state[ST_X] = x
            state[ST_V] = v
            return -(period + 1)
        if abs(x - x_start) + abs(v - v_start) < tol:
            calm += 1
        else:
            calm = 0
        if calm >= confirm:
            state[ST_X] = x
            state[ST_V] = v
            state[ST_DC] = dc
            state[ST_MS] = ms
            return period + 1
    state[ST_X] = x
    state[ST_V] = v
    state[ST_DC] = dc
    state[ST_MS] = ms
    return -max_periods


@njit(cache=True, nogil=True)
def integrate_stream(
    state,
    drive,
    n_drive,
    next_value,
    hold_value,
    drive_scale,
    u0,
    du,
    n_steps,
    h_norm,
    inv_q,
    gap0,
    gap_slope,
    fp,
    alpha_dc,
    alpha_ms,
    out_x,
    out_drive,
    out_first,
    out_count,
    out_pos0,
    out_dpos,
    stats,
):
    """Integrate ``n_steps`` RK4 steps of ``du`` samples (``h_norm`` normalized time each)
    from sample position ``u0``. Updates ``state`` and ``stats`` in place.

    Outputs: record samples ``k`` in ``[out_first, out_count)`` sit at positions
    ``out_pos0 + k * out_dpos``; every one that falls inside the integrated span is written
    (deflection, normalized, to ``out_x[k]``; drive sample value to ``out_drive[k]``;
    an output array shorter than ``out_count`` is skipped, so a caller that needs only
    one of them passes a 1-element array for the other).
    Returns the index of the first output not yet written.
    """
    x = state[ST_X]
    v = state[ST_V]
    dc = state[ST_DC]
    ms = state[ST_MS]
    k = out_first
    for step in range(n_steps):
        ua = u0 + step * du
        gap = gap0 + gap_slope * (step + 0.5)
        da = drive_scale * _drive_at(drive, n_drive, next_value, hold_value, ua)
        dm = drive_scale * _drive_at(drive, n_drive, next_value, hold_value, ua + 0.5 * du)
        db = drive_scale * _drive_at(drive, n_drive, next_value, hold_value, ua + du)
        xb, vb = _rk4(x, v, h_norm, da, dm, db, fp, gap, inv_q)
        ub = ua + du
        # Outputs inside (ua, ub] (the first one of a record may sit exactly at ua).
        while k < out_count:
            pos = out_pos0 + k * out_dpos
            if pos > ub + 1e-9 * du:
                break
            th = (pos - ua) / du
            if th < 0.0:
                th = 0.0
            if th > 1.0:
                th = 1.0
            th2 = th * th
            th3 = th2 * th
            h00 = 2.0 * th3 - 3.0 * th2 + 1.0
            h10 = th3 - 2.0 * th2 + th
            h01 = -2.0 * th3 + 3.0 * th2
            h11 = th3 - th2
            if k < out_x.shape[0]:
                out_x[k] = h00 * x + h10 * h_norm * v + h01 * xb + h11 * h_norm * vb
            if k < out_drive.shape[0]:
                out_drive[k] = _drive_at(drive, n_drive, next_value, hold_value, pos)
            k += 1
        x = xb
        v = vb
        dc += alpha_dc * (x - dc)
        ac = x - dc
        ms += alpha_ms * (ac * ac - ms)
        stats[SS_N] += 1.0
        stats[SS_SUM_X] += x
        stats[SS_SUM_XX] += x * x
        if x > stats[SS_MAX_X]:
            stats[SS_MAX_X] = x
        if x < stats[SS_MIN_X]:
            stats[SS_MIN_X] = x
    state[ST_X] = x
    state[ST_V] = v
    state[ST_DC] = dc
    state[ST_MS] = ms
    return k
