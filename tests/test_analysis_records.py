"""Filter, per-cycle amplitude, lock-in and Z-step detection on synthetic records."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from afm_lab.analysis.amplitude import estimate_frequency, per_cycle_amplitude
from afm_lab.analysis.filters import bandpass, bandpass_sos, magnitude_response
from afm_lab.analysis.lockin import fit_amplitude, lockin, lockin_series
from afm_lab.analysis.record import analyze_record
from afm_lab.analysis.steps import detect_step, step_response
from afm_lab.config.limits import LAB, SCOPE_5122
from afm_lab.errors import InputError
from afm_lab.instruments.base import Record

FS = SCOPE_5122.default_sample_rate_hz
F = LAB.resonance_hz


def step_record(n_cycles=8000, step_cycle=3000, a_before=0.44, a_after=0.42, tau_cycles=30.0,
                noise_v=0.0, h2_v=0.0, offset_v=0.0, seed=0, freq_hz=F, phase=0.3):
    """Sine at ``freq_hz`` whose amplitude steps at ``step_cycle`` with an exponential
    settle of ``tau_cycles``; optional white noise, 2nd harmonic and DC offset."""
    n = int(n_cycles * FS / freq_hz)
    t = np.arange(n) / FS
    cyc = t * freq_hz
    after = cyc >= step_cycle
    env = np.full(n, a_before)
    env[after] = a_after + (a_before - a_after) * np.exp(-(cyc[after] - step_cycle) / max(tau_cycles, 1e-9))
    x = env * np.cos(2 * np.pi * freq_hz * t + phase) + h2_v * np.cos(4 * np.pi * freq_hz * t) + offset_v
    if noise_v:
        x = x + np.random.default_rng(seed).normal(0.0, noise_v, n)
    return x


def test_bandpass_passes_centre_and_rejects_harmonic_and_dc():
    sos = bandpass_sos(F, FS, bandwidth_hz=0.2 * F, order=2)
    mag = magnitude_response(sos, np.array([F, 2 * F, 0.5 * F, 1.0]), FS)
    assert mag[0] == pytest.approx(1.0, abs=1e-3)
    assert mag[1] < 0.05 and mag[2] < 0.1 and mag[3] < 1e-6


def test_bandpass_is_zero_phase():
    """Off the centre frequency a single (causal) pass shifts the phase; forward-backward
    gives exactly |H|^2 times the input, with no shift."""
    n = 200_000
    t = np.arange(n) / FS
    f_off = 1.05 * F
    x = np.cos(2 * np.pi * f_off * t)
    sos = bandpass_sos(F, FS)
    gain2 = magnitude_response(sos, np.array([f_off]), FS)[0] ** 2
    y = bandpass(x, FS, F)
    core = slice(20_000, n - 20_000)
    assert 0.2 < gain2 < 0.95
    assert np.max(np.abs(y[core] - gain2 * x[core])) < 2e-3
    causal = signal.sosfilt(sos, x)
    assert np.max(np.abs(causal[core] - np.sqrt(gain2) * x[core])) > 0.1


def test_bandpass_refuses_bad_band():
    with pytest.raises(InputError):
        bandpass_sos(F, FS, bandwidth_hz=-1)
    with pytest.raises(InputError):
        bandpass_sos(20e6, FS)
    with pytest.raises(InputError):
        bandpass_sos(F, FS, order=0)


def test_per_cycle_amplitude_exact_for_clean_sine_with_non_integer_period():
    x = step_record(n_cycles=500, a_before=0.5, a_after=0.5)
    c = per_cycle_amplitude(x, FS, F)
    assert FS / F == pytest.approx(84.77, abs=0.01)  # non-integer samples per cycle
    assert c.n_cycles >= 498
    assert np.allclose(c.amplitude_v, 0.5, rtol=1e-3)
    assert c.time_s[10] == pytest.approx(10 / F, abs=1 / FS)


def test_filtered_and_unfiltered_amplitudes_agree_without_noise():
    x = step_record(n_cycles=6000, step_cycle=3000, tau_cycles=40.0, h2_v=0.0)
    raw = per_cycle_amplitude(x, FS, F).amplitude_v
    filt = per_cycle_amplitude(bandpass(x, FS, F), FS, F).amplitude_v
    core = slice(100, min(raw.size, filt.size) - 100)
    assert np.max(np.abs(filt[core] - raw[core])) < 2e-3 * 0.44


def test_step_detected_in_noisy_record_within_tolerance():
    """White noise 2.5x the amplitude change per sample (sigma 0.05 V vs 0.02 V; the raw
    per-cycle amplitude is useless, like Figure 4.8), a second harmonic and an offset:
    after the band-pass the onset is found within 20 cycles and the change within 5 %
    (the statistical error of two 1000-cycle means at this noise is ~1.5 %)."""
    true_change = 0.02
    x = step_record(n_cycles=8000, step_cycle=3000, tau_cycles=30.0, noise_v=0.05, h2_v=0.05, offset_v=0.1, seed=1)
    res = analyze_record(Record(x, FS), freq_hz=F, window_cycles=LAB.step_window_cycles, step_nm=1.5)
    assert abs(res.step.step.onset_cycle - 3000) <= 20
    assert res.step.change == pytest.approx(true_change, rel=0.05)
    assert res.step.before.mean == pytest.approx(0.44, rel=0.01)
    assert res.step.sensitivity == pytest.approx(res.step.change / 1.5)
    assert res.step.before.n_cycles == LAB.step_window_cycles == res.step.after.n_cycles
    lo, hi = res.step.before.interval_t
    assert lo < res.step.before.mean < hi
    hlo, hhi = res.step.before.interval_hist
    assert hlo < lo and hhi > hi  # the spread of cycles is wider than the CI of the mean
    d = res.as_dict()
    assert d["step"]["method"] == "auto" and d["change_v"] == res.step.change
    assert d["lockin"]["h2"]["freq_hz"] == pytest.approx(2 * F)


def test_unfiltered_noisy_record_is_biased_which_is_why_b1_filters():
    x = step_record(n_cycles=6000, step_cycle=3000, noise_v=0.2, seed=2)
    raw = per_cycle_amplitude(x, FS, F).amplitude_v
    filt = per_cycle_amplitude(bandpass(x, FS, F), FS, F).amplitude_v
    assert raw[:2500].mean() > 0.44 * 1.5  # max-min of noise inflates the raw amplitude
    assert filt[100:2500].mean() == pytest.approx(0.44, rel=0.01)


@pytest.mark.parametrize("tau_cycles", [0.0, 30.0, 150.0])
def test_detect_step_onset_with_settling(tau_cycles):
    rng = np.random.default_rng(4)
    n, s = 10_000, 4200
    k = np.arange(n)
    a = 0.44 - 0.02 * (k >= s) * (1 - np.exp(-np.clip(k - s, 0, None) / max(tau_cycles, 1e-9))) + rng.normal(0, 0.003, n)
    det = detect_step(a)
    assert abs(det.onset_cycle - s) <= 5 + 0.3 * tau_cycles
    assert det.level_before == pytest.approx(0.44, abs=1e-3)
    assert det.level_after == pytest.approx(0.42, abs=1e-3)


def test_manual_step_overrides_detection_and_thesis_windows():
    a = np.r_[np.full(3000, 1.0), np.full(3000, 0.5)]
    res = step_response(a, step_cycle=2000, window_cycles=500, settle_cycles=100, gap_before_cycles=50)
    assert res.step.method == "manual"
    assert res.before.first_cycle == 1450 and res.before.n_cycles == 500
    assert res.after.first_cycle == 2100
    assert res.change == pytest.approx(0.0)  # the manual (wrong) step point is honoured
    auto = step_response(a, window_cycles=500, settle_cycles=0)
    assert auto.step.onset_cycle == 3000 and auto.change == pytest.approx(0.5)


def test_windows_clipped_or_refused():
    a = np.r_[np.full(300, 1.0), np.full(300, 0.5)]
    res = step_response(a, window_cycles=1000, settle_cycles=0)
    assert res.before.n_cycles == 300 and res.after.n_cycles == 300
    with pytest.raises(InputError):
        step_response(a, window_cycles=1000, clip=False)
    with pytest.raises(InputError):
        step_response(a, window_cycles=100, settle_cycles=295)
    with pytest.raises(InputError):
        step_response(a, step_cycle=0)


def test_step_time_override_in_analyze_record():
    x = step_record(n_cycles=3000, step_cycle=1500, tau_cycles=0.0)
    res = analyze_record(Record(x, FS), freq_hz=F, step_time_s=1500 / F, window_cycles=500, settle_cycles=5)
    assert res.step.step.method == "manual" and res.step.step.onset_cycle == 1500
    assert res.step.change == pytest.approx(0.02, rel=0.01)


def test_lockin_amplitude_and_phase_at_f_and_2f():
    n = 100_000
    t = np.arange(n) / FS
    x = 0.3 * np.cos(2 * np.pi * F * t + 0.7) + 0.05 * np.cos(2 * np.pi * 2 * F * t - 1.1) + 0.2
    r1, r2 = lockin(x, FS, F, 1), lockin(x, FS, F, 2)
    assert r1.amplitude == pytest.approx(0.3, rel=2e-3) and r1.phase_rad == pytest.approx(0.7, abs=5e-3)
    assert r2.amplitude == pytest.approx(0.05, rel=1e-2) and r2.phase_rad == pytest.approx(-1.1, abs=2e-2)


def test_fit_amplitude_agrees_with_the_lockin_and_gives_its_stderr():
    """The least-squares fit (the procedures' meter) and the demodulation measure the same
    first harmonic with the same phase convention; the fit's stderr follows the noise."""
    n = 20_000
    t = np.arange(n) / FS
    rng = np.random.default_rng(4)
    x = 0.3 * np.cos(2 * np.pi * F * t + 0.7) + 0.05 * np.cos(2 * np.pi * 2 * F * t - 1.1) + 0.2
    amp, phase, err = fit_amplitude(x + rng.normal(0, 0.01, n), FS, F)
    ref = lockin(x, FS, F, 1)
    assert amp == pytest.approx(ref.amplitude, rel=2e-3) and phase == pytest.approx(ref.phase_rad, abs=5e-3)
    resid_rms = np.sqrt(0.01**2 + 0.05**2 / 2)  # noise plus the unfitted 2f line
    assert err == pytest.approx(resid_rms * np.sqrt(2.0 / n), rel=0.05)
    with pytest.raises(InputError, match="record samples"):
        fit_amplitude(np.zeros(7), FS, F)


def test_lockin_series_follows_the_step_envelope():
    x = step_record(n_cycles=2000, step_cycle=1000, tau_cycles=0.0)
    s = lockin_series(x, FS, F, 1, cycles_per_point=20)
    early, late = s.amplitude[s.time_s < 900 / F], s.amplitude[s.time_s > 1100 / F]
    assert np.allclose(early, 0.44, rtol=5e-3) and np.allclose(late, 0.42, rtol=5e-3)


def test_estimate_frequency():
    x = step_record(n_cycles=2000, freq_hz=317.7e3, a_before=0.4, a_after=0.4)
    assert estimate_frequency(x, FS) == pytest.approx(317.7e3, rel=1e-4)
    res = analyze_record(Record(x, FS), window_cycles=200, step_cycle=1000, settle_cycles=0)
    assert res.freq_source == "estimated" and res.freq_hz == pytest.approx(317.7e3, rel=1e-4)


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError):
        per_cycle_amplitude(np.zeros(10), FS, F)
    with pytest.raises(InputError):
        per_cycle_amplitude(np.zeros(1000), FS, 20e6)
    with pytest.raises(InputError):
        lockin(np.zeros(1000), FS, F, harmonic=0)
    with pytest.raises(InputError):
        detect_step(np.zeros(3))
