"""Tip-sample forces, normalized (thesis eq. 1 and eq. 6), compiled with numba.

``gap_norm`` is x + xs in units of A0; the result is force / (k * A0). Positive pushes
the tip away from the sample. ``fp`` is ``CantileverModel.force_params()``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from afm_lab.sim.physics.params import FORCE_DMT, FORCE_LJ, FP_A0, FP_C_ATT, FP_C_LJ, FP_C_REP, FP_MODEL


@njit(cache=True, nogil=True)
def tip_sample_force_norm(gap_norm: float, fp: np.ndarray) -> float:
    """Normalized tip-sample force at a normalized gap (DMT, Lennard-Jones or none)."""
    model = int(fp[FP_MODEL])
    c_att = fp[FP_C_ATT]
    a0 = fp[FP_A0]
    if model == FORCE_DMT:
        if gap_norm >= a0:
            return -c_att / (gap_norm * gap_norm)
        indent = a0 - gap_norm
        return -c_att / (a0 * a0) + fp[FP_C_REP] * indent * np.sqrt(indent)
    if model == FORCE_LJ:
        # Clamp far inside the wall: the 1/d^8 term is already enormous there and a
        # clamped gap keeps a fixed-step integrator finite instead of overflowing.
        d = gap_norm if gap_norm > 0.2 * a0 else 0.2 * a0
        d2 = d * d
        d8 = d2 * d2 * d2 * d2
        return fp[FP_C_LJ] / d8 - c_att / d2
    return 0.0


def tip_sample_force_nn(gap_nm: np.ndarray, model) -> np.ndarray:
    """Tip-sample force in nN at gaps in nm (vectorized, for plots and tests)."""
    fp = model.force_params()
    a0 = model.free_amplitude_nm
    scale = model.k_n_per_m * a0
    gaps = np.atleast_1d(np.asarray(gap_nm, dtype=float)) / a0
    return np.array([tip_sample_force_norm(g, fp) for g in gaps]) * scale
