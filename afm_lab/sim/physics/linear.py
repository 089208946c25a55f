"""The cantilever's linear (free, far from the sample) response: the one formula for G.

Normalized transfer function of eq. 12 without the tip-sample force, from drive force /k
to deflection: G(j beta) = 1 / (1 - beta^2 + j beta / Q). The thesis's eq. 21 is the same
with k pulled out: G_SI(j w) = (Q/k) / (Q (1 - w^2) + j w).
"""

from __future__ import annotations

import numpy as np


def transfer_norm(beta, q: float):
    """Complex normalized transfer function at normalized frequency ``beta`` (array ok)."""
    beta = np.asarray(beta, dtype=float)
    return 1.0 / (1.0 - beta**2 + 1j * beta / q)


def free_amplitude_norm(beta, q: float, drive_amplitude_norm: float):
    """Steady-state free amplitude (same units as the drive, i.e. normalized) at ``beta``."""
    return drive_amplitude_norm * np.abs(transfer_norm(beta, q))


def settling_time_norm(q: float) -> float:
    """Settling time (2 % criterion) of the free cantilever, eq. 15: 4 / (zeta wn) = 8Q."""
    return 8.0 * q
