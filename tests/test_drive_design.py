"""Trajectory design (eq. 18-22) and the general Fourier-coefficient design, checked by
passing the designed record through the linear cantilever model (sim.physics.linear)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from afm_lab.drive import (
    design_biharmonic,
    design_from_trajectory_coefficients,
    design_trajectory,
    free_response_nm,
)
from afm_lab.drive.waveform import evaluate
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.sim.physics.linear import transfer_norm

FS = 100e6
F0 = 295e3  # 118 whole cycles in 40 000 samples at 100 MS/s, so beta = 1 exactly
Q, K_STIFF, GAIN = 100.0, 7.5, 960.0
GAMMAS = [-0.249, -0.2, -0.1, -0.03, 0.0, 0.05, 0.1, 0.15, 0.2, 0.24, 0.249]


def record_response_harmonics(wave, beta, q, gain):
    """Pass the record's samples (its FFT) through G: steady free deflection harmonics
    (n, amplitude_nm, phase_rad), plus the largest off-harmonic bin in nm."""
    spec = np.fft.rfft(wave.volts()) * 2 / wave.n_samples
    bins = np.arange(spec.size)
    x_spec = spec * (gain / q) * transfer_norm(bins / wave.cycles * beta, q)
    harmonic_bins = [n * wave.cycles for n in range(1, 6) if n * wave.cycles < spec.size]
    harm = [(b // wave.cycles, abs(x_spec[b]), float(np.angle(x_spec[b]))) for b in harmonic_bins]
    off = np.max(np.abs(np.delete(x_spec, [0, *harmonic_bins])))
    return tuple(h for h in harm if h[1] > 1e-9), off


def p1_to_p4(harm, K):
    """Check P1-P4 of section 4.1 on a trajectory given by its harmonics (theta = w t)."""
    theta = np.linspace(-math.pi, math.pi, 200_001)[:-1]
    d1 = evaluate([(n, -n * a, p + math.pi / 2) for n, a, p in harm], theta)  # derivative
    d2 = evaluate([(n, -(n**2) * a, p) for n, a, p in harm], theta)
    # Stationary points: sign changes of the derivative over one period (circular).
    crossings = np.flatnonzero(np.sign(d1) != np.sign(np.roll(d1, -1)))
    minima = [i for i in crossings if d2[i] > 0]
    maxima = [i for i in crossings if d2[i] < 0]
    step = theta[1] - theta[0]
    assert len(minima) == 1, "P1: one local minimum per period"
    assert len(maxima) == 1, "P2: one local maximum per period"
    assert abs(theta[minima[0]] + math.pi / 2) < 2 * step, "P1: minimum at tau = -pi/2"
    assert abs(theta[maxima[0]] - math.pi / 2) < 2 * step, "P2: maximum at tau = +pi/2"
    x_max = float(evaluate(harm, math.pi / 2))
    x_min = float(evaluate(harm, -math.pi / 2))
    return (x_max - x_min) / 2, float(evaluate([(n, -(n**2) * a, p) for n, a, p in harm], -math.pi / 2))


@pytest.mark.parametrize("gamma", GAMMAS)
def test_designed_drive_reproduces_P1_to_P4_through_the_linear_model(gamma):
    K = 20.0
    design = design_trajectory(K, gamma, Q, K_STIFF, GAIN, F0, sample_rate_hz=FS, n_samples=40_000)
    wave = design.waveform
    harm, off = record_response_harmonics(wave, design.beta, Q, GAIN)
    assert off < 1e-9 * K  # nothing but the designed harmonics
    amplitude, curvature = p1_to_p4(harm, K)
    assert amplitude == pytest.approx(K, rel=1e-9)  # P3
    assert curvature == pytest.approx(K * (1 - 4 * gamma), rel=1e-7, abs=1e-9)  # P4


def test_time_domain_integration_of_the_record_reproduces_the_trajectory():
    # Off resonance (beta != 1) and a record length that moves the frequency: the design
    # inverts G at the quantized frequency, and an ODE integration of the actual samples
    # (x'' + x'/Q + x = drive, tau = w0 t) settles onto the designed trajectory.
    K, gamma, q = 20.0, 0.15, 30.0
    design = design_trajectory(K, gamma, q, K_STIFF, GAIN, 300e3, resonance_hz=F0,
                               sample_rate_hz=FS, n_samples=20_000)
    wave = design.waveform
    assert design.beta == pytest.approx(wave.freq_hz / F0)
    records = 12  # 12 * 60 cycles, > 14 time constants 2Q of the envelope
    force_nm = np.tile(wave.volts(), records) * GAIN / q
    tau = 2 * math.pi * F0 * np.arange(force_nm.size) / wave.sample_rate_hz
    system = signal.lti([1.0], [1.0, 1.0 / q, 1.0])
    _, x, _ = signal.lsim(system, force_nm, tau)
    last = x[-wave.n_samples:]
    theta = 2 * math.pi * wave.cycles * np.arange(wave.n_samples) / wave.n_samples
    desired = K * (np.sin(theta) + gamma * np.sin(2 * theta - math.pi / 2))
    assert np.max(np.abs(last - desired)) < 2e-3 * K


def test_exact_values_and_large_Q_approximations():
    K, gamma = 24.0, 0.1
    d = design_trajectory(K, gamma, Q, K_STIFF, GAIN, F0, sample_rate_hz=FS, n_samples=40_000)
    assert d.beta == 1.0
    # |G(j)| = Q/k, angle -90 deg: A = K k / Q (force) = K / g (volts), phase 0 here
    # (the thesis's phi1 = 90 deg in its sine form).
    assert d.A_v == pytest.approx(K / GAIN, rel=1e-12)
    assert d.A_force_nN == pytest.approx(K * K_STIFF / Q, rel=1e-12)
    assert d.A_approx_force_nN == pytest.approx(K * K_STIFF / Q)
    assert d.A_approx_v == pytest.approx(K / GAIN)
    assert abs(d.phase1_rad) < 1e-12
    # |G(2j)| = Q / (k sqrt(9Q^2 + 4)) (the thesis prints "Q/(3K)"; its own formula
    # gives ~1/(3k)), so B = gamma sqrt(9Q^2 + 4) exactly, ~3 gamma Q for large Q.
    assert abs(transfer_norm(2.0, Q)) == pytest.approx(Q / math.sqrt(9 * Q**2 + 4))
    assert d.B == pytest.approx(gamma * math.sqrt(9 * Q**2 + 4), rel=1e-10)
    assert d.B_approx == pytest.approx(3 * gamma * Q)
    assert abs(d.B - d.B_approx) / d.B_approx < 1 / Q**2
    # angle G(2j) = -180 deg + atan(2/(3Q)): the exact 2nd-harmonic phase lags by that.
    assert d.B_phase_rad == pytest.approx(-math.atan(2 / (3 * Q)), rel=1e-9)
    assert d.phase2_approx_rad == 0.0 and d.phase1_approx_rad == 0.0
    assert d.waveform.B == d.B
    snap = d.as_dict()
    assert snap["B_approx"] == d.B_approx and snap["waveform"]["n_samples"] == 40_000


@pytest.mark.parametrize("gamma", [-0.2, 0.1, 0.2])
def test_approximate_design_is_close_for_large_Q(gamma):
    """The thesis's A = K/g, B = 3 gamma Q, zero phases: P3/P4 hold to O(1/Q)."""
    K = 20.0
    d = design_trajectory(K, gamma, Q, K_STIFF, GAIN, F0, sample_rate_hz=FS, n_samples=40_000)
    approx = design_biharmonic(F0, d.A_approx_v, d.B_approx, FS, 40_000)
    harm = free_response_nm(approx.harmonics, 1.0, Q, GAIN)
    x_max = float(evaluate(harm, math.pi / 2))
    x_min = float(evaluate(harm, -math.pi / 2))
    assert (x_max - x_min) / 2 == pytest.approx(K, rel=1e-3)
    curv = float(evaluate([(n, -(n**2) * a, p) for n, a, p in harm], -math.pi / 2))
    assert curv == pytest.approx(K * (1 - 4 * gamma), rel=2 / Q)
    # ... but the exact design is better by orders of magnitude.
    exact = free_response_nm(d.waveform.harmonics, d.beta, Q, GAIN)
    curv_exact = float(evaluate([(n, -(n**2) * a, p) for n, a, p in exact], -math.pi / 2))
    assert abs(curv_exact - K * (1 - 4 * gamma)) < 1e-3 * abs(curv - K * (1 - 4 * gamma))


def test_narrow_valley_gives_negative_B():
    d = design_trajectory(20.0, -0.2, Q, K_STIFF, GAIN, F0, sample_rate_hz=FS, n_samples=40_000)
    assert d.B < 0 and d.B == pytest.approx(-0.2 * math.sqrt(9 * Q**2 + 4))
    assert -3 * Q / 4 < d.B_approx <= 0
    single = design_trajectory(20.0, 0.0, Q, K_STIFF, GAIN, F0, sample_rate_hz=FS, n_samples=40_000)
    assert single.B == 0.0 and len(single.waveform.harmonics) == 1


def test_general_fourier_design_inverts_G_at_every_harmonic():
    rng = np.random.default_rng(7)
    coeffs = [(n, float(rng.uniform(0.5, 5.0)) / n, float(rng.uniform(-math.pi, math.pi))) for n in (1, 2, 3, 4)]
    q = 50.0
    d = design_from_trajectory_coefficients(
        310e3, coeffs, q, GAIN, resonance_hz=F0, sample_rate_hz=FS, n_samples=40_000
    )
    assert d.beta == pytest.approx(d.waveform.freq_hz / F0)
    harm, off = record_response_harmonics(d.waveform, d.beta, q, GAIN)
    assert off < 1e-9
    assert len(harm) == 4
    for (n, a, p), (n2, a2, p2) in zip(harm, coeffs):
        assert n == n2 and a == pytest.approx(a2, rel=1e-9)
        assert math.remainder(p - p2, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    back = free_response_nm(d.drive, d.beta, q, GAIN)
    for (n, a, p), (_, a2, p2) in zip(back, coeffs):
        assert a == pytest.approx(a2, rel=1e-12)
    assert d.as_dict()["beta"] == d.beta


@pytest.mark.parametrize(
    "kwargs, field, text",
    [
        (dict(gamma=0.25), "gamma", "-0.25 < gamma < 0.25"),
        (dict(gamma=-0.25), "gamma", "narrow valley -0.25 < gamma <= 0"),
        (dict(gamma=0.3), "gamma", "broad valley 0 <= gamma < 0.25"),
        (dict(gamma="wide"), "gamma", "a number"),
        (dict(K_nm=0.0), "K_nm", "> 0"),
        (dict(Q=-1.0), "Q", "> 0"),
        (dict(k_n_per_m=0.0), "k_n_per_m", "> 0"),
        (dict(drive_gain_nm_per_v=float("nan")), "drive_gain_nm_per_v", "> 0"),
        (dict(resonance_hz=-3.0), "resonance_hz", "> 0"),
        (dict(freq_hz=0.0), "freq_hz", "> 0"),
    ],
)
def test_trajectory_refusals(kwargs, field, text):
    args = dict(K_nm=20.0, gamma=0.1, Q=Q, k_n_per_m=K_STIFF, drive_gain_nm_per_v=GAIN, freq_hz=F0,
                sample_rate_hz=FS, n_samples=40_000)
    args.update(kwargs)
    with pytest.raises(InputError) as info:
        design_trajectory(**args)
    assert info.value.field == field
    assert text in str(info.value) and "\n" not in str(info.value)


def test_trajectory_too_large_for_the_output_is_refused_with_largest_B():
    # K = 200 nm with gamma 0.2: A = 0.208 V, B ~ 60 -> peak ~ 12.7 V > 10 V.
    with pytest.raises(LimitExceeded, match=r"largest B for A=0\.208333 V is 47(\.\d+)?;") as info:
        design_trajectory(200.0, 0.2, Q, K_STIFF, GAIN, F0, sample_rate_hz=FS, n_samples=40_000)
    assert info.value.field == "peak_v" and "largest A for B=60" in str(info.value)
