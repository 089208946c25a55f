"""Lock-in by sections (``analysis.lockin.CycleLockin``) and the spectrum around the
drive's harmonics (``analysis.spectrum.harmonic_spectrum``) against synthetic records of
known amplitude and phase (seeded noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.analysis import lockin as lockin_module
from afm_lab.analysis.lockin import CycleLockin, lockin
from afm_lab.analysis.spectrum import harmonic_spectrum
from afm_lab.errors import InputError

FS = 25e6
F_HZ = FS / 84.75  # about 294.9 kHz: a non-integer number of samples per cycle
A1, PHI1 = 1.6, 0.7  # V, rad
A2, PHI2 = 0.003, -1.2
OFFSET_V = 0.2


def _record(n: int, seed: int = 1, noise_v: float = 0.01) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    return (A1 * np.cos(2 * np.pi * F_HZ * t + PHI1) + A2 * np.cos(4 * np.pi * F_HZ * t + PHI2) + OFFSET_V
            + noise_v * rng.standard_normal(n))


def test_whole_record_reads_the_known_amplitudes_and_phases():
    v = _record(600_000)
    results = CycleLockin.of(v, FS, F_HZ, (1, 2)).over()
    assert [r.harmonic for r in results] == [1, 2]
    assert results[0].freq_hz == pytest.approx(F_HZ) and results[1].freq_hz == pytest.approx(2 * F_HZ)
    # noise 10 mV over 600 000 samples: a few uV on the amplitude, and the offset drops out
    assert results[0].amplitude == pytest.approx(A1, abs=1e-4)
    assert results[0].phase_rad == pytest.approx(PHI1, abs=1e-4)
    assert results[1].amplitude == pytest.approx(A2, abs=1e-4)
    assert results[1].phase_rad == pytest.approx(PHI2, abs=0.05)


def test_sections_agree_with_lockin_on_the_same_whole_cycles():
    v = _record(300_000, seed=2)
    lock = CycleLockin.of(v, FS, F_HZ, (1, 2))
    for i0, i1 in ((0, 300_000), (12_345, 45_678), (100_000, 100_500), (250_000, 300_000)):
        k0, k1 = lock.cycles_in(i0, i1)
        a, b = int(lock.starts[k0]), int(lock.starts[k1])
        assert i0 <= a < b <= i1 and b - a >= 84  # whole cycles inside the section
        for got in lock.over(i0, i1):
            # the demodulate of exactly those samples, time from the record's first one
            z = 2.0 / (b - a) * np.sum(v[a:b] * np.exp(-2j * np.pi * got.harmonic * F_HZ * np.arange(a, b) / FS))
            assert got.amplitude == pytest.approx(abs(z), rel=1e-9, abs=1e-12)
            assert math.remainder(got.phase_rad - np.angle(z), 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
            if got.harmonic == 1:  # lockin() on the section: its own whole cycles (one fewer
                # when b - a falls a fraction of a sample short), phase from sample a
                ref = lockin(v[a:b], FS, F_HZ)
                shift = 2 * math.pi * F_HZ * a / FS
                assert got.amplitude == pytest.approx(ref.amplitude, rel=1e-3)
                assert math.remainder(got.phase_rad - (ref.phase_rad - shift), 2 * math.pi) == pytest.approx(0.0, abs=5e-3)


def test_a_steady_signal_reads_the_same_phase_in_every_section():
    v = _record(200_000, seed=3, noise_v=0.0)
    lock = CycleLockin.of(v, FS, F_HZ, (1,))
    phases = [lock.over(i0, i0 + 8_500)[0].phase_rad for i0 in range(0, 190_000, 20_000)]
    assert np.ptp(phases) < 1e-3


def test_pieces_do_not_change_the_result(monkeypatch):
    v = _record(100_000, seed=4)
    whole = CycleLockin.of(v, FS, F_HZ, (1, 2))
    monkeypatch.setattr(lockin_module, "PIECE_SAMPLES", 4_097)  # many pieces, boundaries mid-cycle
    pieces = CycleLockin.of(v, FS, F_HZ, (1, 2))
    np.testing.assert_array_equal(whole.starts, pieces.starts)
    np.testing.assert_allclose(pieces.sums, whole.sums, rtol=1e-9, atol=1e-9)


def test_a_section_shorter_than_a_cycle_reads_one_cycle():
    lock = CycleLockin.of(_record(10_000, seed=5), FS, F_HZ, (1,))
    k0, k1 = lock.cycles_in(1_000, 1_010)
    assert k1 - k0 == 1
    assert lock.over(1_000, 1_010)[0].amplitude == pytest.approx(A1, rel=0.05)


def test_bad_input_is_refused_naming_the_field():
    v = _record(1_000)
    with pytest.raises(InputError, match="freq_hz"):
        CycleLockin.of(v, FS, 0.3 * FS, (1, 2))  # 2f above Nyquist
    with pytest.raises(InputError, match="volts"):
        CycleLockin.of(v[:50], FS, F_HZ)
    with pytest.raises(InputError, match="harmonics"):
        CycleLockin.of(v, FS, F_HZ, ())


def test_spectrum_peaks_at_the_harmonics_with_the_tone_power():
    v = _record(1_000_000, seed=6)
    spec = harmonic_spectrum(v, FS, F_HZ, n_harmonics=4)
    assert spec.harmonics == [(n, n * F_HZ) for n in (1, 2, 3, 4)]
    assert spec.freq_hz[-1] <= 4.5 * F_HZ and spec.freq_hz.size <= 8192
    assert abs(spec.peak_near(F_HZ) - F_HZ) <= spec.resolution_hz
    assert abs(spec.peak_near(2 * F_HZ) - 2 * F_HZ) <= spec.resolution_hz
    # a tone of amplitude A reads 20 log10(A / sqrt 2) dBV, less up to 1.5 dB of Hann
    # scalloping when it falls between bins
    for amp, line in ((A1, F_HZ), (A2, 2 * F_HZ)):
        near = np.abs(spec.freq_hz - line) <= 2 * spec.resolution_hz
        expected = 20 * math.log10(amp / math.sqrt(2))
        assert expected - 1.5 <= spec.power_dbv[near].max() <= expected + 0.1
    # nothing at 3f: the noise floor, far below
    near3 = np.abs(spec.freq_hz - 3 * F_HZ) <= 2 * spec.resolution_hz
    assert spec.power_dbv[near3].max() < 20 * math.log10(A2 / math.sqrt(2)) - 20


def test_spectrum_bins_are_capped_and_pieces_cover_long_records():
    v = _record(2_500_000, seed=7)
    spec = harmonic_spectrum(v, FS, F_HZ, n_harmonics=2, max_bins=500)
    assert spec.freq_hz.size <= 500 and spec.freq_hz[-1] <= 2.5 * F_HZ
    assert abs(spec.peak_near(F_HZ) - F_HZ) <= spec.resolution_hz


def test_spectrum_refuses_bad_input():
    v = _record(1_000)
    with pytest.raises(InputError, match="drive_hz"):
        harmonic_spectrum(v, FS, FS)
    with pytest.raises(InputError, match="n_harmonics"):
        harmonic_spectrum(v, FS, F_HZ, n_harmonics=0)
    with pytest.raises(InputError, match="volts"):
        harmonic_spectrum(v[:10], FS, F_HZ)
