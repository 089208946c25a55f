"""Drive design: direct (A, B of eq. 22), from a desired free trajectory (eq. 18-21) and
from any periodic trajectory given as Fourier coefficients (inverting G per harmonic).

Units: volts at the generator output, nm of tip deflection, Hz. The drive gain
``drive_gain_nm_per_v`` is the free amplitude per volt at resonance (from tuning); since
|G(j1)| = Q in the normalized model, one volt at harmonic n gives a deflection of
``drive_gain / Q * G(j n beta)`` nm, with G = ``afm_lab.sim.physics.linear.transfer_norm``.

Phases use the engine's convention cos(n w t + phase). The thesis's eq. 19 uses sines:
its phi1 = phi2 = 90 deg are phases 0 and 0 here, i.e. A[cos wt + B cos 2wt] (eq. 22).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

from afm_lab.config.limits import FGEN_5421, GAMMA_LIMIT, FgenLimits  # noqa: F401 (re-exported by afm_lab.drive)
from afm_lab.drive.limits import (
    check_output_limit,
    check_positive,
    check_record_length,
    check_sample_rate,
)
from afm_lab.drive.waveform import (
    Harmonic,
    Waveform,
    build_waveform,
    choose_record_length,
    normalize_harmonics,
    quantize_frequency,
    wrap_phase,
)
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.sim.physics.drives import check_gamma, invert_free_response, valley_trajectory_terms
from afm_lab.sim.physics.linear import transfer_norm


def _record_length(
    freq_hz: float,
    sample_rate_hz: float,
    n_samples: int | None,
    memory_samples: int | None,
    minimize_freq_error: bool,
    fgen: FgenLimits,
) -> int:
    """Check N, or choose it: None -> the N of least frequency error that fits in memory
    (ties: the longest); with ``minimize_freq_error`` the same search up to N."""
    check_positive("freq_hz", freq_hz)
    if n_samples is None or minimize_freq_error:
        if n_samples is not None:
            check_record_length(n_samples, memory_samples, fgen)
        return choose_record_length(
            freq_hz, sample_rate_hz, memory_samples,
            max_samples=n_samples, minimize_error=True, fgen=fgen,
        )
    return check_record_length(n_samples, memory_samples, fgen)


def design_harmonics(
    freq_hz: float,
    harmonics: Iterable,
    sample_rate_hz: float = FGEN_5421.max_sample_rate_hz,
    n_samples: int | None = None,
    memory_samples: int | None = None,
    output_limit_v: float | None = None,
    name: str = "drive",
    minimize_freq_error: bool = False,
    fgen: FgenLimits = FGEN_5421,
) -> Waveform:
    """A record of sum_n a_n cos(n w t + phi_n), ``harmonics`` = (n, amplitude_v,
    phase_rad). ``n_samples`` None picks the record of least frequency error that fits
    in memory (ties: the longest); with ``minimize_freq_error`` the N <= n_samples of least
    frequency error. Raises
    InputError / LimitExceeded naming field, value and limit."""
    rate = check_sample_rate(sample_rate_hz, fgen)
    limit = check_output_limit(output_limit_v, fgen)
    harm = normalize_harmonics(harmonics)
    n = _record_length(freq_hz, rate, n_samples, memory_samples, minimize_freq_error, fgen)
    return build_waveform(name, harm, freq_hz, rate, n, limit)


def design_biharmonic(
    freq_hz: float,
    drive_v: float,
    B: float,
    sample_rate_hz: float = FGEN_5421.max_sample_rate_hz,
    n_samples: int | None = None,
    memory_samples: int | None = None,
    output_limit_v: float | None = None,
    name: str = "biharmonic",
    minimize_freq_error: bool = False,
    fgen: FgenLimits = FGEN_5421,
) -> Waveform:
    """The bi-harmonic drive of eq. 22, A[cos wt + B cos 2wt] with A = ``drive_v`` (V);
    B = 0 is ordinary single-harmonic tapping. The true peak must stay within the output
    limit. When A alone fits but A(1 + |B|) does not, B is what is refused (field
    ``B``, the range of B for this A from eq. 23, symmetric in sign, and the largest A
    for this B); when A alone breaks the limit, the peak is (field ``peak_v``). Raises
    InputError / LimitExceeded."""
    a = check_positive("drive_v", drive_v)
    if not math.isfinite(float(B)):
        raise InputError("B", B, "a finite number")
    b = float(B)
    limit_v = check_output_limit(output_limit_v, fgen)
    if b != 0 and a <= limit_v < a * (1.0 + abs(b)):
        # A[cos + B cos 2] peaks at A(1 + |B|) (eq. 23), whichever the sign of B.
        largest = limit_v / a - 1.0
        raise LimitExceeded(
            "B", B,
            f"-{largest:.6g} <= B <= {largest:.6g} for A = {a:g} V (the peak A(1 + |B|) must stay "
            f"within the {limit_v:g} V output limit; this B needs A <= {limit_v / (1.0 + abs(b)):.6g} V)",
        )
    harmonics = [(1, a, 0.0)] + ([(2, a * b, 0.0)] if b != 0 else [])
    return design_harmonics(
        freq_hz, harmonics, sample_rate_hz, n_samples, memory_samples, output_limit_v,
        name, minimize_freq_error, fgen,
    )


@dataclass(frozen=True)
class CoefficientDesign:
    """A drive designed to give a desired free trajectory (harmonics of deflection)."""

    trajectory: tuple[Harmonic, ...]  # (n, amplitude_nm, phase_rad) desired
    drive: tuple[Harmonic, ...]  # (n, amplitude_v, phase_rad) designed
    beta: float  # drive frequency / resonance, at the quantized frequency
    waveform: Waveform

    def as_dict(self) -> dict:
        return {
            "trajectory": [list(h) for h in self.trajectory],
            "drive": [list(h) for h in self.drive],
            "beta": self.beta,
            "waveform": self.waveform.as_dict(),
        }


def invert_linear_model(
    trajectory: Iterable[Harmonic], beta: float, Q: float, drive_gain_nm_per_v: float
) -> tuple[Harmonic, ...]:
    """Drive harmonics (V) whose free response is ``trajectory`` (nm): per harmonic
    D_n = X_n Q / (g G(j n beta)), the exact linear model of ``sim.physics.linear``."""
    out = []
    for n, d in invert_free_response(trajectory, beta, Q):
        d = d / drive_gain_nm_per_v
        out.append((n, abs(d), wrap_phase(math.atan2(d.imag, d.real))))
    return tuple(out)


def free_response_nm(
    drive: Iterable[Harmonic], beta: float, Q: float, drive_gain_nm_per_v: float
) -> tuple[Harmonic, ...]:
    """Steady free deflection harmonics (nm) of drive harmonics (V): the forward model."""
    out = []
    for n, amp_v, phase in drive:
        g = complex(transfer_norm(n * beta, Q))
        x = amp_v * complex(math.cos(phase), math.sin(phase)) * drive_gain_nm_per_v / Q * g
        out.append((n, abs(x), wrap_phase(math.atan2(x.imag, x.real))))
    return tuple(out)


def _check_model(Q: float, drive_gain_nm_per_v: float) -> tuple[float, float]:
    return check_positive("Q", Q), check_positive("drive_gain_nm_per_v", drive_gain_nm_per_v)


def design_from_trajectory_coefficients(
    freq_hz: float,
    coefficients: Iterable,
    Q: float,
    drive_gain_nm_per_v: float,
    resonance_hz: float | None = None,
    sample_rate_hz: float = FGEN_5421.max_sample_rate_hz,
    n_samples: int | None = None,
    memory_samples: int | None = None,
    output_limit_v: float | None = None,
    name: str = "trajectory",
    minimize_freq_error: bool = False,
    fgen: FgenLimits = FGEN_5421,
) -> CoefficientDesign:
    """Drive for any periodic free trajectory x(t) = sum_n a_n cos(n w t + phi_n),
    ``coefficients`` = (n, amplitude_nm, phase_rad), by inverting G at each harmonic of
    the quantized frequency. ``resonance_hz`` None means ``freq_hz`` is the resonance."""
    q, gain = _check_model(Q, drive_gain_nm_per_v)
    rate = check_sample_rate(sample_rate_hz, fgen)
    limit = check_output_limit(output_limit_v, fgen)
    traj = normalize_harmonics(coefficients)
    n = _record_length(freq_hz, rate, n_samples, memory_samples, minimize_freq_error, fgen)
    actual_hz, _ = quantize_frequency(freq_hz, rate, n)
    f0 = float(freq_hz) if resonance_hz is None else check_positive("resonance_hz", resonance_hz)
    beta = actual_hz / f0
    drive = invert_linear_model(traj, beta, q, gain)
    wave = build_waveform(name, drive, freq_hz, rate, n, limit)
    return CoefficientDesign(traj, wave.harmonics, beta, wave)


@dataclass(frozen=True)
class TrajectoryDesign:
    """Drive for the broad/narrow-valley trajectory of eq. 18,
    x(theta) = K[sin theta + gamma sin(2 theta - pi/2)], theta = w t.

    Exact values from G (``A_v``, ``B``, ``phase1_rad``, ``phase2_rad``; B signed, the
    residual relative phase ``B_phase_rad`` = phase2 - 2 phase1 - (0 or pi)) beside the
    thesis's large-Q approximations ``A_approx_v`` = K/g (volts, at resonance) or
    ``A_approx_force_nN`` = K k / Q, ``B_approx`` = 3 gamma Q, phases 0 (eq. 19's 90 deg).
    """

    K_nm: float
    gamma: float
    Q: float
    k_n_per_m: float
    drive_gain_nm_per_v: float
    beta: float
    A_v: float
    B: float
    phase1_rad: float
    phase2_rad: float
    B_phase_rad: float
    A_force_nN: float
    A_approx_v: float
    A_approx_force_nN: float
    B_approx: float
    phase1_approx_rad: float
    phase2_approx_rad: float
    waveform: Waveform

    def as_dict(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "waveform"}
        out["waveform"] = self.waveform.as_dict()
        return out


def valley_trajectory(K_nm: float, gamma: float) -> tuple[Harmonic, ...]:
    """Eq. 18 in cosine harmonics (nm), tidied (``sim.physics.drives.valley_trajectory_terms``)."""
    return normalize_harmonics(valley_trajectory_terms(K_nm, gamma))


def design_trajectory(
    K_nm: float,
    gamma: float,
    Q: float,
    k_n_per_m: float,
    drive_gain_nm_per_v: float,
    freq_hz: float,
    resonance_hz: float | None = None,
    sample_rate_hz: float = FGEN_5421.max_sample_rate_hz,
    n_samples: int | None = None,
    memory_samples: int | None = None,
    output_limit_v: float | None = None,
    name: str = "trajectory",
    minimize_freq_error: bool = False,
    fgen: FgenLimits = FGEN_5421,
) -> TrajectoryDesign:
    """Design the drive whose free response is eq. 18 with amplitude ``K_nm`` and valley
    parameter ``gamma`` (broad 0 <= gamma < 1/4, narrow -1/4 < gamma <= 0), for a
    cantilever of stiffness ``k_n_per_m``, quality ``Q`` and drive gain (nm of free
    amplitude per volt at resonance). ``resonance_hz`` None means drive at resonance
    (beta = 1 up to frequency quantization)."""
    K = check_positive("K_nm", K_nm)
    g = check_gamma(gamma)
    q, gain = _check_model(Q, drive_gain_nm_per_v)
    k = check_positive("k_n_per_m", k_n_per_m)
    coeff = design_from_trajectory_coefficients(
        freq_hz, valley_trajectory(K, g), q, gain, resonance_hz, sample_rate_hz, n_samples,
        memory_samples, output_limit_v, name, minimize_freq_error, fgen,
    )
    wave = coeff.waveform
    h = {n: (a, p) for n, a, p in wave.harmonics}
    a1, p1 = h[1]
    p2 = h[2][1] if 2 in h else 2 * p1
    psi = wrap_phase(p2 - 2 * p1 - (math.pi if wave.B < 0 else 0.0))
    # Drive force per volt = k * g / Q (nN per V with k in N/m and g in nm/V).
    force_per_v_nN = k * gain / q
    return TrajectoryDesign(
        K_nm=K, gamma=g, Q=q, k_n_per_m=k, drive_gain_nm_per_v=gain, beta=coeff.beta,
        A_v=a1, B=wave.B, phase1_rad=p1, phase2_rad=wrap_phase(p2), B_phase_rad=psi,
        A_force_nN=a1 * force_per_v_nN,
        A_approx_v=K / gain, A_approx_force_nN=K * k / q, B_approx=3 * g * q,
        phase1_approx_rad=0.0, phase2_approx_rad=0.0,
        waveform=wave,
    )
