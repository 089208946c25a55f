"""Cantilever and tip-sample model parameters (thesis section 3.2.3) in SI-style inputs.

Inside the kernels everything is normalized (thesis eq. 12):

    x'' + x'/Q + x = F(x, tau) / k,   tau = omega0 * t

with lengths divided by the free amplitude A0 (``x_norm = x_nm / A0_nm``, so the free
response at resonance has amplitude 1) and forces divided by ``k * A0``. A drive force of
normalized amplitude ``1/Q`` gives unit free amplitude at resonance (A = A0 k / Q).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from afm_lab.errors import InputError

#: Index of each constant in the array returned by ``CantileverModel.force_params``.
FP_MODEL, FP_C_ATT, FP_A0, FP_C_REP, FP_C_LJ = 0, 1, 2, 3, 4
#: Force model codes used by the compiled kernels.
FORCE_DMT, FORCE_LJ, FORCE_NONE = 0, 1, 2
FORCE_MODELS = {"dmt": FORCE_DMT, "lj": FORCE_LJ, "none": FORCE_NONE}


@dataclass(frozen=True)
class CantileverModel:
    """Single-degree-of-freedom cantilever with a DMT or Lennard-Jones tip-sample force.

    Units are in the field names. Defaults are the thesis's (section 3.2.3).
    ``lj_repulsive_hamaker_j`` (A1 of eq. 1) defaults to the value that makes the
    Lennard-Jones force vanish at the gap ``a0`` (A1 = 30 H a0^6).
    """

    k_n_per_m: float = 7.5
    q: float = 100.0
    tip_radius_nm: float = 20.0
    e_tip_gpa: float = 129.0
    e_sample_gpa: float = 70.0
    nu_tip: float = 0.28
    nu_sample: float = 0.17
    a0_nm: float = 0.166
    hamaker_j: float = 6.4e-20
    free_amplitude_nm: float = 20.0
    force_model: str = "dmt"
    lj_repulsive_hamaker_j: float | None = None

    def __post_init__(self) -> None:
        positive = {
            "k_n_per_m": self.k_n_per_m,
            "q": self.q,
            "tip_radius_nm": self.tip_radius_nm,
            "e_tip_gpa": self.e_tip_gpa,
            "e_sample_gpa": self.e_sample_gpa,
            "a0_nm": self.a0_nm,
            "hamaker_j": self.hamaker_j,
            "free_amplitude_nm": self.free_amplitude_nm,
        }
        for name, value in positive.items():
            if not (value > 0 and math.isfinite(value)):
                raise InputError(name, value, "must be a finite number > 0")
        for name in ("nu_tip", "nu_sample"):
            value = getattr(self, name)
            if not (-1.0 < value < 0.5):
                raise InputError(name, value, "Poisson ratio must be in (-1, 0.5)")
        if self.force_model not in FORCE_MODELS:
            raise InputError("force_model", self.force_model, f"one of {sorted(FORCE_MODELS)}")
        if self.lj_repulsive_hamaker_j is not None and not self.lj_repulsive_hamaker_j > 0:
            raise InputError("lj_repulsive_hamaker_j", self.lj_repulsive_hamaker_j, "must be > 0")

    # -- derived quantities -------------------------------------------------------------
    @property
    def effective_modulus_gpa(self) -> float:
        """E* = [(1 - nu_t^2)/E_t + (1 - nu_s^2)/E_s]^-1 (the thesis prints the bracket
        without the inverse in eq. 6; its own code, Appendix B.2, inverts it)."""
        return 1.0 / ((1 - self.nu_tip**2) / self.e_tip_gpa + (1 - self.nu_sample**2) / self.e_sample_gpa)

    @property
    def hamaker_nn_nm(self) -> float:
        """Hamaker constant in nN*nm (1 J = 1e18 nN*nm)."""
        return self.hamaker_j * 1e18

    @property
    def drive_amplitude_norm(self) -> float:
        """Normalized drive amplitude that gives the free amplitude A0 at resonance (1/Q)."""
        return 1.0 / self.q

    def with_(self, **changes) -> "CantileverModel":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def as_dict(self) -> dict:
        """Plain dict of the fields, for settings snapshots."""
        return asdict(self)

    def force_params(self) -> np.ndarray:
        """Normalized force constants for the compiled kernels (see ``FP_*`` indices).

        Forces are divided by k*A0 and gaps by A0:
        attraction ``-c_att / d^2``; DMT contact ``-c_att/a0^2 + c_rep (a0 - d)^1.5``;
        Lennard-Jones ``c_lj / d^8 - c_att / d^2``.
        """
        k = self.k_n_per_m  # N/m == nN/nm
        a0 = self.free_amplitude_nm
        r = self.tip_radius_nm
        h = self.hamaker_nn_nm
        c_att = h * r / (6.0 * k * a0**3)
        c_rep = (4.0 / 3.0) * self.effective_modulus_gpa * math.sqrt(r * a0) / k
        if self.lj_repulsive_hamaker_j is None:
            a1 = 30.0 * h * self.a0_nm**6
        else:
            a1 = self.lj_repulsive_hamaker_j * 1e18
        c_lj = a1 * r / (180.0 * k * a0**9)
        return np.array(
            [float(FORCE_MODELS[self.force_model]), c_att, self.a0_nm / a0, c_rep, c_lj],
            dtype=np.float64,
        )


THESIS_MODEL = CantileverModel()
