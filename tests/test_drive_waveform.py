"""Records: seam continuity, spectrum, frequency quantization, record length rules, peak."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.config.limits import FGEN_5421
from afm_lab.drive import (
    Waveform,
    choose_record_length,
    design_biharmonic,
    design_harmonics,
    quantize_frequency,
    true_peak,
)
from afm_lab.drive.waveform import evaluate, max_B_for
from afm_lab.errors import InputError, LimitExceeded

FS = 100e6
F0 = 294.9e3
GENERAL = [(1, 0.3, 0.4), (2, 0.5, -1.2), (3, 0.2, 2.5), (5, 0.05, -0.3)]


def _designs():
    return {
        "single": design_biharmonic(F0, 0.025, 0.0, FS, 40_000),
        "biharmonic": design_biharmonic(F0, 0.025, 2.0, FS, 40_000),
        "general": design_harmonics(F0, GENERAL, FS, 40_000),
    }


@pytest.mark.parametrize("kind", ["single", "biharmonic", "general"])
def test_seam_is_continuous_in_value_and_slope(kind):
    wave = _designs()[kind]
    x = wave.volts()
    n = wave.n_samples
    # The continuous drive the record was designed from, one sample past the end.
    theta = 2 * math.pi * wave.freq_hz * np.arange(n + 3) / wave.sample_rate_hz
    exact = evaluate(wave.harmonics, theta)
    scale = wave.peak_v
    # Value: playing the record again continues the waveform exactly.
    wrapped = np.concatenate([x, x[:3]])
    np.testing.assert_allclose(wrapped, exact, rtol=0, atol=1e-12 * scale)
    # Slope: the step across the seam equals the step the continuous drive makes there,
    # and matches the neighbouring steps to second order (no kink).
    steps = np.diff(wrapped)
    np.testing.assert_allclose(steps, np.diff(exact), rtol=0, atol=1e-12 * scale)
    seam = steps[n - 1]
    kink = seam - 0.5 * (steps[n - 2] + steps[n])
    curvature = np.max(np.abs(np.diff(steps)))
    assert abs(kink) <= curvature + 1e-15
    # The slope at the seam is not trivially zero (the test would be vacuous otherwise).
    assert kind == "single" or abs(seam) > 1e-6 * scale


@pytest.mark.parametrize("kind", ["single", "biharmonic", "general"])
def test_spectrum_has_energy_only_at_designed_harmonics(kind):
    wave = _designs()[kind]
    spectrum = np.fft.rfft(wave.volts()) * 2 / wave.n_samples
    bins = {n * wave.cycles: (n, a, p) for n, a, p in wave.harmonics}
    peak = np.max(np.abs(spectrum))
    for b, (n, amp, phase) in bins.items():
        assert abs(spectrum[b]) == pytest.approx(amp, rel=1e-9)
        assert np.angle(spectrum[b]) == pytest.approx(phase, abs=1e-9)
    others = np.delete(np.abs(spectrum), list(bins))
    assert others.max() < 1e-10 * peak
    # Ratios as designed.
    a1 = abs(spectrum[wave.cycles])
    for b, (n, amp, _) in bins.items():
        assert abs(spectrum[b]) / a1 == pytest.approx(amp / wave.harmonics[0][1], rel=1e-9)


def test_biharmonic_harmonics_and_B_sign():
    wave = design_biharmonic(F0, 0.05, -3.0, FS, 40_000)
    assert wave.B == pytest.approx(-3.0)
    assert wave.drive_v == pytest.approx(0.05)
    (n1, a1, p1), (n2, a2, p2) = wave.harmonics
    assert (n1, n2) == (1, 2) and a2 == pytest.approx(0.15) and abs(p2) == pytest.approx(math.pi)
    assert wave.peak_v == pytest.approx(0.05 * 4.0, rel=1e-12)  # A(1 + |B|)
    single = design_biharmonic(F0, 0.05, 0.0, FS, 40_000)
    assert single.B == 0.0 and len(single.harmonics) == 1


def test_frequency_is_quantized_to_whole_cycles_per_record():
    # Thesis section 3.3.3.1: N = 4e6 samples at t_s = 1 us. It prints a resolution of
    # 25 Hz, but its own formula 1/(N t_s) gives 0.25 Hz; we follow the formula.
    f, cycles = quantize_frequency(1000.3, 1e6, 4_000_000)
    assert 1e6 / 4_000_000 == 0.25 and f == pytest.approx(1000.25) and cycles == 4001
    wave = design_biharmonic(294_917.0, 0.025, 1.0, FS, 1_000_000)
    assert wave.freq_hz == pytest.approx(294_900.0)  # 100 Hz resolution
    assert wave.cycles == 2949
    assert wave.freq_error_hz == pytest.approx(-17.0)
    assert wave.requested_freq_hz == 294_917.0
    assert wave.freq_hz == wave.cycles * wave.sample_rate_hz / wave.n_samples


def test_samples_normalized_with_true_peak_as_gain():
    wave = design_harmonics(F0, GENERAL, FS, 40_000)
    assert wave.samples_norm.dtype == np.float64
    assert np.max(np.abs(wave.samples_norm)) <= 1.0
    dense = np.linspace(0, 2 * math.pi, 2_000_001)
    brute = np.max(np.abs(evaluate(wave.harmonics, dense)))
    assert wave.gain_v == wave.peak_v
    assert wave.gain_v == pytest.approx(brute, rel=1e-9)
    assert wave.gain_v < sum(a for _, a, _ in GENERAL)  # not the sum of amplitudes
    np.testing.assert_allclose(wave.volts(), wave.samples_norm * wave.gain_v)


def test_true_peak_matches_closed_form_for_eq22():
    for b in (0.0, 0.1, 0.25, 1.0, 2.0, -0.2, -5.0):
        harm = [(1, 1.0, 0.0)] + ([(2, abs(b), 0.0 if b >= 0 else math.pi)] if b else [])
        assert true_peak(harm) == pytest.approx(1 + abs(b), rel=1e-12)


def test_max_B_is_exact_eq23_and_thesis_value_is_one_too_high():
    # Eq. 23 prints B_max = 10/A (A = 0.1 V -> 100). The true peak of A[cos + B cos 2] is
    # A(1 + B), so the exact limit is 10/A - 1 = 99; the thesis's value would saturate.
    wave = design_biharmonic(F0, 0.1, 2.0, FS, 40_000)
    assert wave.max_B == pytest.approx(99.0, rel=1e-9)
    assert wave.max_drive_v == pytest.approx(10.0 / 3.0, rel=1e-9)
    with pytest.raises(LimitExceeded):
        design_biharmonic(F0, 0.1, 100.0, FS, 40_000)
    assert design_biharmonic(F0, 0.1, 99.0, FS, 40_000).peak_v == pytest.approx(10.0)
    # For a drive with a phase offset the bound comes from the true peak, not 1 + B.
    harm = ((1, 0.1, 0.0), (2, 0.2, 1.0))
    b = max_B_for(harm, 10.0)
    scaled = ((1, 0.1, 0.0), (2, 0.1 * b, 1.0))
    assert true_peak(scaled) == pytest.approx(10.0, rel=1e-9)


def test_peak_refusal_states_largest_B_and_largest_A():
    with pytest.raises(LimitExceeded) as info:
        design_biharmonic(F0, 0.5, 30.0, FS, 40_000)
    err = info.value
    msg = str(err)
    # A alone fits: B is what is refused, with its range for this A and the A this B needs.
    assert err.field == "B" and err.value == 30.0
    assert "-19 <= B <= 19 for A = 0.5 V" in msg
    assert "this B needs A <= 0.322581 V" in msg
    assert "10 V" in msg and "\n" not in msg
    # A alone too large: no B fits, and the largest A is still stated.
    with pytest.raises(LimitExceeded, match="no B fits.*largest A for B=0 is 10 V"):
        design_biharmonic(F0, 12.0, 0.0, FS, 40_000)


def test_output_limit_is_configurable():
    with pytest.raises(LimitExceeded, match="5 V output limit"):
        design_biharmonic(F0, 1.0, 5.0, FS, 40_000, output_limit_v=5.0)
    wave = design_biharmonic(F0, 1.0, 5.0, FS, 40_000, output_limit_v=6.0)
    assert wave.max_B == pytest.approx(5.0) and wave.output_limit_v == 6.0
    with pytest.raises(InputError, match="output_limit_v"):
        design_biharmonic(F0, 1.0, 1.0, FS, 40_000, output_limit_v=-1)


def test_record_length_rules():
    q = FGEN_5421.waveform_quantum_samples
    with pytest.raises(LimitExceeded, match=f"a multiple of {q} samples") as info:
        design_biharmonic(F0, 0.025, 1.0, FS, 40_002)
    assert info.value.field == "n_samples" and info.value.value == 40_002
    with pytest.raises(LimitExceeded, match=f">= {FGEN_5421.min_waveform_samples} samples"):
        design_biharmonic(1e6, 0.025, 0.0, FS, 12)
    largest = FGEN_5421.memory_samples // FGEN_5421.buffers_for_switching
    with pytest.raises(LimitExceeded, match=f"largest N that fits: {largest}"):
        design_biharmonic(F0, 0.025, 1.0, FS, largest + q)
    assert design_biharmonic(1e6, 0.025, 0.0, 1e8, 400, memory_samples=800).n_samples == 400
    with pytest.raises(LimitExceeded, match="largest N that fits: 400"):
        design_biharmonic(1e6, 0.025, 0.0, 1e8, 404, memory_samples=802)
    with pytest.raises(InputError, match="whole number"):
        design_biharmonic(F0, 0.025, 1.0, FS, 4000.5)
    with pytest.raises(LimitExceeded, match="memory_samples"):
        design_biharmonic(F0, 0.025, 1.0, FS, 16, memory_samples=20)


def test_sample_rate_frequency_and_nyquist_refusals():
    with pytest.raises(LimitExceeded, match="sample_rate_hz.*<= 1e\\+08"):
        design_biharmonic(F0, 0.025, 1.0, 200e6, 40_000)
    with pytest.raises(InputError, match="sample_rate_hz"):
        design_biharmonic(F0, 0.025, 1.0, 0.0, 40_000)
    with pytest.raises(InputError, match="freq_hz"):
        design_biharmonic(-5.0, 0.025, 1.0, FS, 40_000)
    with pytest.raises(LimitExceeded, match="half a cycle per record"):
        design_biharmonic(100.0, 0.025, 1.0, FS, 40_000)
    with pytest.raises(LimitExceeded, match="harmonic 2 .* below half the sample rate"):
        design_biharmonic(30e6, 0.025, 1.0, FS, 40_000)
    assert design_biharmonic(30e6, 0.025, 0.0, FS, 40_000).freq_hz == pytest.approx(30e6)
    with pytest.raises(InputError, match="drive_v"):
        design_biharmonic(F0, 0.0, 1.0, FS, 40_000)
    with pytest.raises(InputError, match="B="):
        design_biharmonic(F0, 0.025, float("nan"), FS, 40_000)


def test_harmonic_list_refusals():
    for bad, field in [
        ([(0, 1.0, 0.0)], "harmonic n"),
        ([(1.5, 1.0, 0.0)], "harmonic n"),
        ([(1, 1.0, 0.0), (1, 0.5, 0.0)], "harmonic n"),
        ([(1, 0.0, 0.0)], "harmonics"),
        ([(1, 1.0)], "harmonics"),
        ([(1, float("inf"), 0.0)], "harmonic 1 amplitude/phase"),
    ]:
        with pytest.raises(InputError) as info:
            design_harmonics(F0, bad, FS, 40_000)
        assert info.value.field == field


def test_choose_record_length_minimizes_frequency_error():
    freq, rate = 123_456.7, 10e6
    n = choose_record_length(freq, rate, memory_samples=40_000)
    candidates = np.arange(16, 20_001, 4)
    errors = np.abs(np.maximum(np.rint(freq * candidates / rate), 1) * rate / candidates - freq)
    assert n % 4 == 0 and 16 <= n <= 20_000
    assert abs(quantize_frequency(freq, rate, n)[0] - freq) == pytest.approx(errors.min(), abs=1e-9)
    assert choose_record_length(freq, rate, memory_samples=40_000, minimize_error=False) == 20_000
    capped = choose_record_length(freq, rate, memory_samples=40_000, max_samples=5_001)
    assert capped <= 5_000
    wave = design_biharmonic(freq, 0.025, 1.0, rate, 20_000, memory_samples=40_000, minimize_freq_error=True)
    assert wave.n_samples == n
    assert abs(wave.freq_error_hz) <= abs(design_biharmonic(freq, 0.025, 1.0, rate, 20_000).freq_error_hz)


def test_as_dict_snapshot():
    wave = design_biharmonic(F0, 0.025, 2.0, FS, 40_000, name="wfmA")
    snap = wave.as_dict()
    assert isinstance(wave, Waveform)
    for key in ("name", "gain_v", "peak_v", "sample_rate_hz", "freq_hz", "requested_freq_hz",
                "freq_error_hz", "cycles", "n_samples", "harmonics", "B", "max_B"):
        assert key in snap
    assert snap["name"] == "wfmA" and snap["B"] == 2.0 and "samples_norm" not in snap
    assert wave.record_s == pytest.approx(4e-4)


def test_default_record_length_is_the_least_frequency_error_that_fits():
    # 294.9 kHz at 100 MS/s is exact for N = 1e6 and 2e6; 2e6 is the longest that
    # double-buffers in the standard 8 MB (2 097 152 samples per buffer).
    wave = design_biharmonic(294_900.0, 0.025, 2.0, FS)
    assert wave.n_samples == 2_000_000 and wave.freq_error_hz == 0.0
    small = design_biharmonic(294_900.0, 0.025, 2.0, FS, memory_samples=2_000_000)
    assert small.n_samples == 1_000_000 and small.freq_error_hz == 0.0
