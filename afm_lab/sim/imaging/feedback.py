"""The imaging feedback's control law (the microscope controller's role): one PI
update of Z from the amplitude error, compiled so both plant models' kernels call the
same code.

Z is the height of the cantilever's base above the sample's base plane (nm), so the rest
gap is ``z_nm - height_nm``. An amplitude below the setpoint means the tip is too close
(it taps harder), so Z must rise: the error is ``setpoint - amplitude`` and positive
gains raise Z for a positive error."""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, nogil=True)
def pi_update(integral_nm, error_nm, kp, ki_per_s, dt_s, z_min_nm, z_max_nm):
    """One PI update. ``error_nm`` = setpoint - amplitude (positive: too close, so Z
    must rise). Returns (z_nm, integral_nm, at_limit): z = kp * error + integral, the
    integral advanced by ki * error * dt and clamped to the Z range (anti-windup by
    clamping); ``at_limit`` is 1.0 when Z sits at either end of its range (saturated),
    else 0.0, so a kernel can count saturated ticks."""
    integral_nm += ki_per_s * error_nm * dt_s
    if integral_nm > z_max_nm:
        integral_nm = z_max_nm
    elif integral_nm < z_min_nm:
        integral_nm = z_min_nm
    z = kp * error_nm + integral_nm
    if z > z_max_nm:
        z = z_max_nm
    elif z < z_min_nm:
        z = z_min_nm
    at_limit = 1.0 if (z <= z_min_nm or z >= z_max_nm) else 0.0
    return z, integral_nm, at_limit


@njit(cache=True, nogil=True)
def lockin(cos_sum, sin_sum, n_samples):
    """The controller's amplitude detector: first-harmonic amplitude and phase from
    the sums of x cos(theta) and x sin(theta) over ``n_samples`` samples spanning whole
    drive periods (theta = the drive's phase). Returns (amplitude, phase_deg), the
    amplitude in the unit of x, the phase the lag behind the drive's cos (a free
    cantilever at resonance lags by 90 degrees)."""
    scale = 2.0 / n_samples
    a = scale * cos_sum
    b = scale * sin_sum
    return math.hypot(a, b), math.degrees(math.atan2(b, a))
