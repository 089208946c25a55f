"""Periodic drive signals for the normalized cantilever and their per-frequency tables.

A drive is a list of harmonics ``(n, amplitude, phase_rad)`` meaning

    f_drive(tau) = (1/Q) * sum_j amplitude_j * cos(n_j * beta * tau + phase_j)

so amplitudes are relative to the drive A that gives the free amplitude A0 at resonance
(A = A0 k / Q, normalized 1/Q). The single-harmonic drive (eq. 13) is ``[(1, 1, 0)]``
(the thesis's sine is a cosine with a -90 degree phase; the steady state is the same) and
the bi-harmonic drive A[cos(beta tau) + B cos(2 beta tau)] (eq. 22) is
``[(1, 1, 0), (2, B, 0)]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afm_lab.config.limits import GAMMA_LIMIT
from afm_lab.errors import InputError
from afm_lab.sim.physics.linear import transfer_norm




def b_limit(q: float) -> float:
    """Largest |B| the bi-harmonic drive allows: 3Q/4 (thesis section 4.1: B ~ 3 gamma Q
    with gamma < ``GAMMA_LIMIT``)."""
    return 3.0 * GAMMA_LIMIT * q


def check_b(b: float, q: float) -> float:
    """Validate the second-harmonic gain B (|B| < 3Q/4); raises InputError."""
    limit = b_limit(q)
    if not (math.isfinite(b) and abs(b) < limit):
        raise InputError("B", b, f"|B| < 3Q/4 = {limit:g}")
    return float(b)


@dataclass(frozen=True)
class Drive:
    """A periodic drive: harmonic numbers, relative amplitudes and phases (radians)."""

    harmonics: tuple[tuple[int, float, float], ...]

    def __post_init__(self) -> None:
        if not self.harmonics:
            raise InputError("harmonics", [], "at least one (n, amplitude, phase) term")
        for n, amp, phase in self.harmonics:
            if int(n) != n or n < 1:
                raise InputError("harmonics.n", n, "a whole number >= 1")
            if not (math.isfinite(amp) and math.isfinite(phase)):
                raise InputError("harmonics.amplitude", amp, "finite numbers")

    @classmethod
    def single(cls) -> "Drive":
        """Single-harmonic tapping drive (eq. 13)."""
        return cls(((1, 1.0, 0.0),))

    @classmethod
    def biharmonic(cls, b: float, q: float) -> "Drive":
        """Bi-harmonic drive cos(beta tau) + B cos(2 beta tau) (eq. 22), |B| < 3Q/4."""
        check_b(b, q)
        if b == 0.0:
            return cls.single()
        return cls(((1, 1.0, 0.0), (2, float(b), 0.0)))

    @classmethod
    def from_list(cls, terms) -> "Drive":
        """From any iterable of (n, amplitude, phase_rad)."""
        return cls(tuple((int(n), float(a), float(p)) for n, a, p in terms))

    @property
    def b(self) -> float:
        """Relative amplitude of the second harmonic (0 when absent)."""
        return sum(a for n, a, _ in self.harmonics if n == 2)

    def as_list(self) -> list[list[float]]:
        return [[n, a, p] for n, a, p in self.harmonics]


def check_gamma(gamma: float) -> float:
    """Valley parameter of eq. 18 in (-1/4, 1/4); the refusal states the range."""
    try:
        value = float(gamma)
    except (TypeError, ValueError):
        raise InputError("gamma", gamma, "a number") from None
    if not (-GAMMA_LIMIT < value < GAMMA_LIMIT):
        raise InputError(
            "gamma", gamma,
            f"-{GAMMA_LIMIT:g} < gamma < {GAMMA_LIMIT:g} (broad valley 0 <= gamma < "
            f"{GAMMA_LIMIT:g}, narrow valley -{GAMMA_LIMIT:g} < gamma <= 0)",
        )
    return value


def valley_trajectory_terms(K: float, gamma: float) -> list[tuple[int, float, float]]:
    """Eq. 18, x(theta) = K[sin theta + gamma sin(2 theta - pi/2)], in cosine harmonics
    (n, amplitude, phase_rad): K sin(theta) = K cos(theta - pi/2) and
    K gamma sin(2 theta - pi/2) = -K gamma cos(2 theta). Amplitudes in K's unit."""
    terms = [(1, float(K), -math.pi / 2)]
    if gamma != 0:
        terms.append((2, -float(K) * float(gamma), 0.0))
    return terms


def invert_free_response(trajectory, beta: float, q: float) -> list[tuple[int, complex]]:
    """Per harmonic n, the complex drive D_n (relative to the drive that gives the free
    amplitude at resonance, the normalization of ``Drive``) whose free linear response
    at ``beta`` is the trajectory's harmonic X_n: D_n = X_n Q / G(j n beta)."""
    out = []
    for n, amp, phase in trajectory:
        g = complex(transfer_norm(n * beta, q))
        out.append((int(n), float(amp) * complex(math.cos(phase), math.sin(phase)) * q / g))
    return out


def trajectory_drive(gamma: float, beta: float, q: float) -> Drive:
    """The trajectory-shaped drive (section 3.3, eq. 18-19): the drive whose free
    response at ``beta`` is eq. 18 with K = 1 (the free amplitude A0), so the tip's
    motion has the broad (gamma > 0) or narrow (gamma < 0) valley. Its second harmonic
    is about 3 gamma Q (the thesis's B)."""
    check_gamma(gamma)
    if not (math.isfinite(beta) and beta > 0):
        raise InputError("beta", beta, "a finite beta > 0")
    terms = []
    for n, d in invert_free_response(valley_trajectory_terms(1.0, gamma), beta, q):
        if abs(d) > 0:
            terms.append((n, abs(d), math.atan2(d.imag, d.real)))
    return Drive.from_list(terms)


@dataclass(frozen=True)
class DriveTables:
    """What the kernels need at one frequency: step, drive at half steps, DFT tables."""

    beta: float
    h: float
    drive_half: np.ndarray
    cos_tab: np.ndarray
    sin_tab: np.ndarray


def drive_tables(drive: Drive, beta: float, amplitude_norm: float, steps_per_period: int) -> DriveTables:
    """Tabulate ``drive`` at ``beta`` for ``steps_per_period`` RK4 steps per period.

    ``amplitude_norm`` is the normalized drive A (``CantileverModel.drive_amplitude_norm``,
    1/Q: unit free amplitude at resonance)."""
    n = int(steps_per_period)
    period = 2.0 * math.pi / beta
    h = period / n
    phase = (2.0 * math.pi / (2 * n)) * np.arange(2 * n + 1)  # beta*tau at half steps
    values = np.zeros(2 * n + 1)
    for k, amp, ph in drive.harmonics:
        values += amp * np.cos(k * phase + ph)
    values *= amplitude_norm
    step_phase = phase[: 2 * n : 2]
    return DriveTables(beta, h, values, np.cos(step_phase), np.sin(step_phase))
