"""Property tests (hypothesis): a design is accepted exactly when every generator limit
holds, and every accepted design respects every limit."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from afm_lab.config.limits import FGEN_5421
from afm_lab.drive import design_biharmonic, design_harmonics, design_trajectory
from afm_lab.errors import InputError

LIM = FGEN_5421


def _check_accepted(wave, output_limit_v, memory_samples):
    n = wave.n_samples
    assert n % LIM.waveform_quantum_samples == 0
    assert n >= LIM.min_waveform_samples
    assert LIM.buffers_for_switching * n <= memory_samples
    assert 0 < wave.sample_rate_hz <= LIM.max_sample_rate_hz
    assert wave.samples_norm.dtype == np.float64 and wave.samples_norm.size == n
    assert np.max(np.abs(wave.samples_norm)) <= 1.0
    assert wave.peak_v <= output_limit_v * (1 + 1e-12)
    assert np.max(np.abs(wave.volts())) <= output_limit_v * (1 + 1e-12)
    assert wave.cycles >= 1
    assert wave.freq_hz == wave.cycles * wave.sample_rate_hz / n
    assert abs(wave.freq_error_hz) <= wave.sample_rate_hz / (2 * n) * (1 + 1e-9)
    top = max(h[0] for h in wave.harmonics)
    assert top * wave.freq_hz < wave.sample_rate_hz / 2
    if not math.isnan(wave.max_B):
        assert abs(wave.max_B) >= abs(wave.B) * (1 - 1e-9)


@settings(max_examples=200, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(
    freq_hz=st.one_of(st.floats(1e3, 1e6), st.floats(1e3, 3e7)),
    drive_v=st.one_of(st.floats(1e-3, 1.0), st.floats(1e-3, 0.3), st.floats(1.0, 20.0)),
    B=st.one_of(st.floats(-10.0, 10.0), st.floats(-100.0, 100.0), st.just(0.0)),
    # Biased towards valid requests so both branches (accept, refuse) are well exercised.
    sample_rate_hz=st.one_of(st.floats(1e6, 1e8), st.floats(1e5, 1e8), st.floats(1e8, 2e8)),
    n_samples=st.one_of(st.integers(1, 10_000).map(lambda k: 4 * k), st.integers(0, 40_000)),
    memory_samples=st.one_of(st.just(LIM.memory_samples), st.integers(16, 100_000)),
)
def test_biharmonic_accepted_iff_within_every_limit(freq_hz, drive_v, B, sample_rate_hz, n_samples, memory_samples):
    peak = drive_v * (1 + abs(B))
    assume(abs(peak - LIM.output_limit_v) > 1e-6)
    cycles = round(freq_hz * n_samples / sample_rate_hz) if n_samples else 0
    actual = cycles * sample_rate_hz / n_samples if n_samples else 0.0
    top = 2 if B != 0 else 1
    assume(abs(top * actual - sample_rate_hz / 2) > 1e-6 * sample_rate_hz)
    assume(abs(freq_hz * n_samples / sample_rate_hz - 0.5) > 1e-6 if n_samples else True)
    _accepted_iff_within_limits(freq_hz, drive_v, B, sample_rate_hz, n_samples, memory_samples)


def _accepted_iff_within_limits(freq_hz, drive_v, B, sample_rate_hz, n_samples, memory_samples) -> bool:
    """Independent verdict from the limits, compared with the design; True if accepted."""
    peak = drive_v * (1 + abs(B))
    cycles = round(freq_hz * n_samples / sample_rate_hz) if n_samples else 0
    actual = cycles * sample_rate_hz / n_samples if n_samples else 0.0
    top = 2 if B != 0 else 1
    ok = (
        sample_rate_hz <= LIM.max_sample_rate_hz
        and memory_samples >= LIM.buffers_for_switching * LIM.min_waveform_samples
        and n_samples >= LIM.min_waveform_samples
        and n_samples % LIM.waveform_quantum_samples == 0
        and LIM.buffers_for_switching * n_samples <= memory_samples
        and cycles >= 1
        and top * actual < sample_rate_hz / 2
        and peak <= LIM.output_limit_v
    )
    try:
        wave = design_biharmonic(freq_hz, drive_v, B, sample_rate_hz, n_samples, memory_samples=memory_samples)
    except InputError as err:
        assert not ok, f"refused a valid design: {err}"
        assert "\n" not in str(err) and err.field and err.limit
        return False
    assert ok, "accepted a design that breaks a limit"
    _check_accepted(wave, LIM.output_limit_v, memory_samples)
    assert abs(wave.peak_v - peak) <= 1e-12 * peak
    return True


def test_verdict_checker_sees_both_outcomes():
    """The property above is not vacuous: its checker accepts valid and refuses invalid."""
    mem = LIM.memory_samples
    assert _accepted_iff_within_limits(294_900.0, 0.025, 2.0, 1e8, 40_000, mem)
    assert _accepted_iff_within_limits(1e6, 1.0, -9.0, 1e8, 1_000, mem)
    assert not _accepted_iff_within_limits(294_900.0, 1.0, 10.0, 1e8, 40_000, mem)  # peak 11 V
    assert not _accepted_iff_within_limits(294_900.0, 0.025, 2.0, 1e8, 40_002, mem)  # quantum
    assert not _accepted_iff_within_limits(294_900.0, 0.025, 2.0, 1e8, 40_000, 60_000)  # memory
    assert not _accepted_iff_within_limits(294_900.0, 0.025, 2.0, 2e8, 40_000, mem)  # rate
    assert not _accepted_iff_within_limits(3e7, 0.025, 2.0, 1e8, 40_000, mem)  # Nyquist


@settings(max_examples=80, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(
    harmonics=st.lists(
        st.tuples(st.integers(1, 6), st.floats(-3.0, 3.0), st.floats(-10.0, 10.0)),
        min_size=1, max_size=5, unique_by=lambda h: h[0],
    ),
    freq_hz=st.floats(1e4, 5e6),
    n_samples=st.integers(4, 1024).map(lambda k: 4 * k),
    output_limit_v=st.floats(0.5, 10.0),
)
def test_any_accepted_general_design_respects_every_limit(harmonics, freq_hz, n_samples, output_limit_v):
    try:
        wave = design_harmonics(freq_hz, harmonics, 1e8, n_samples, output_limit_v=output_limit_v)
    except InputError as err:
        assert "\n" not in str(err)
        return
    _check_accepted(wave, output_limit_v, LIM.memory_samples)
    # Dense check of the continuous peak (not just the samples).
    theta = np.linspace(0, 2 * math.pi, 100_001)
    dense = sum(a * np.cos(n * theta + p) for n, a, p in wave.harmonics)
    assert np.max(np.abs(dense)) <= wave.peak_v * (1 + 1e-9)


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(
    K_nm=st.floats(1.0, 400.0),
    gamma=st.floats(-0.2499, 0.2499),
    Q=st.floats(5.0, 1000.0),
    gain=st.floats(100.0, 5000.0),
)
def test_any_accepted_trajectory_design_respects_every_limit(K_nm, gamma, Q, gain):
    try:
        d = design_trajectory(K_nm, gamma, Q, 7.5, gain, 295e3, sample_rate_hz=1e8, n_samples=40_000)
    except InputError as err:
        assert err.field == "peak_v" and "largest B" in str(err)
        return
    _check_accepted(d.waveform, LIM.output_limit_v, LIM.memory_samples)
    assert d.A_v == np.float64(K_nm / gain) or abs(d.A_v - K_nm / gain) < 1e-12 * K_nm / gain

