"""The virtual AFM plant: drive gain, Z chain, drift, creep, surface, error signal, and
the multi-rate time stepping against full integration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.limits import LAB, Z_CHAIN
from afm_lab.fgen_script import parse_script
from afm_lab.sim.plant.fgen_player import FgenPlayer
from afm_lab.sim.physics.linear import transfer_norm
from afm_lab.sim.plant.config import SampleSurface, VirtualAFMConfig
from afm_lab.sim.plant.stepping import fundamental_period_samples
from afm_lab.sim.plant.virtual_afm import VirtualAFM

FS = 100e6
N_REC = 100_000  # 1 ms records


def _cosine(cycles: int, n: int = N_REC, b: float = 0.0) -> np.ndarray:
    k = np.arange(n)
    w = np.cos(2 * np.pi * cycles * k / n) + b * np.cos(4 * np.pi * cycles * k / n)
    return w / np.max(np.abs(w))


def _driven(config: VirtualAFMConfig | None = None, cycles: int = 295, gain_v: float = 0.025,
            samples: np.ndarray | None = None) -> VirtualAFM:
    plant = VirtualAFM(config or VirtualAFMConfig(), VirtualClock())
    wave = {"A": samples if samples is not None else _cosine(cycles)}
    script = parse_script("script s\nrepeat forever\ngenerate A\nend repeat\nend script")
    plant.start_generation(FgenPlayer(script, wave), FS, gain_v)
    return plant


def test_drive_gain_gives_24_nm_at_resonance_and_the_linear_response_off_it():
    # 0.025 V -> 24 nm at resonance (section 3.3.5); the record's frequency is 295 kHz.
    cfg = VirtualAFMConfig(resonance_hz=295e3)
    plant = _driven(cfg)
    plant.clock.advance(0.01)
    assert plant.free_amplitude_nm == pytest.approx(24.0, rel=1e-9)
    assert plant.amplitude_nm() == pytest.approx(24.0, rel=2e-4)
    # Off resonance (beta = 0.99): |G| of the one linear formula.
    off = _driven(VirtualAFMConfig(resonance_hz=295e3 / 0.99))
    off.clock.advance(0.01)
    expected = 0.025 * LAB.drive_gain_nm_per_v * abs(transfer_norm(0.99, 100.0)) / 100.0
    assert off.free_amplitude_nm == pytest.approx(expected, rel=1e-9)
    assert off.amplitude_nm() == pytest.approx(expected, rel=2e-4)


def test_error_signal_is_rms_photodiode_volts_minus_setpoint():
    plant = _driven(VirtualAFMConfig(resonance_hz=295e3, error_setpoint_v=0.5))
    plant.clock.advance(0.02)  # >> the 1 ms converter time constant
    rms_v = 24.0 / LAB.photodiode_nm_per_v / math.sqrt(2)
    assert plant.error_signal_v() == pytest.approx(rms_v - 0.5, rel=1e-3)
    plant.error_setpoint_v = rms_v
    assert abs(plant.error_signal_v()) < 1e-3 * rms_v


def test_rms_converter_follows_with_its_time_constant():
    tau = 5e-3
    plant = _driven(VirtualAFMConfig(resonance_hz=295e3, rms_tau_s=tau))
    final = 24.0 / LAB.photodiode_nm_per_v / math.sqrt(2)
    plant.clock.advance(tau)
    # Mean square rises as 1 - exp(-t/tau) (the 0.1 ms ring-up of the cantilever shifts
    # it by ~2 %), so the RMS reads sqrt(1 - 1/e) of its final value.
    assert plant.rms_amplitude_v() / final == pytest.approx(math.sqrt(1 - math.exp(-1)), rel=0.03)
    plant.clock.advance(10 * tau)
    assert plant.rms_amplitude_v() / final == pytest.approx(1.0, rel=1e-3)


def test_z_command_moves_the_gap_by_the_chain_gain_and_saturates_at_the_piezo_range():
    plant = VirtualAFM(VirtualAFMConfig(), VirtualClock())
    gap0 = plant.gap_nm()
    plant.set_z_command_v(1.0)
    nm_per_v = Z_CHAIN.z_nm_per_daq_v
    assert nm_per_v == pytest.approx(50 * 3520.0 / 440.0)  # gain x sensitivity: 400 nm/V
    assert plant.gap_nm() == pytest.approx(gap0 - nm_per_v)
    assert plant.z_extension_nm() == pytest.approx(nm_per_v)
    plant.set_z_command_v(-2.5)
    assert plant.gap_nm() == pytest.approx(gap0 + 2.5 * nm_per_v)
    plant.set_z_command_v(9.0)  # 450 V asked, the piezo stops at 220 V
    assert plant.z_saturated
    assert plant.z_extension_nm() == pytest.approx(Z_CHAIN.piezo_max_v * Z_CHAIN.piezo_sensitivity_nm_per_v)
    assert Z_CHAIN.piezo_range_daq_v == pytest.approx((-4.4, 4.4))  # +/-220 V / 50
    plant.set_z_command_v(-4.4)  # at the end of the range: not saturated
    assert not plant.z_saturated
    assert plant.z_extension_nm() == pytest.approx(Z_CHAIN.piezo_min_v * Z_CHAIN.piezo_sensitivity_nm_per_v)


def test_coarse_positioner_and_set_gap():
    plant = VirtualAFM(VirtualAFMConfig(initial_gap_nm=800.0), VirtualClock())
    plant.move_coarse_nm(250.0)
    assert plant.gap_nm() == pytest.approx(550.0)
    assert plant.coarse_nm == 250.0
    plant.set_gap_nm(12.5)
    assert plant.gap_nm() == pytest.approx(12.5)


def test_drift_moves_the_gap_at_the_configured_rate():
    plant = VirtualAFM(VirtualAFMConfig(drift_nm_per_s=0.2), VirtualClock())
    gap0 = plant.gap_nm()
    plant.clock.advance(10.0)
    assert plant.gap_nm() == pytest.approx(gap0 - 2.0, abs=1e-9)
    plant.set_drift_nm_per_s(-0.05)
    plant.clock.advance(20.0)
    assert plant.gap_nm() == pytest.approx(gap0 - 2.0 + 1.0, abs=1e-9)


def test_creep_adds_a_first_order_fraction_of_a_z_step():
    plant = VirtualAFM(VirtualAFMConfig(creep_fraction=0.1, creep_tau_s=2.0), VirtualClock())
    plant.set_z_command_v(0.5)  # 200 nm step
    assert plant.z_extension_nm() == pytest.approx(200.0)
    plant.clock.advance(2.0)
    assert plant.z_extension_nm() == pytest.approx(200.0 + 20.0 * (1 - math.exp(-1)))
    plant.clock.advance(40.0)
    assert plant.z_extension_nm() == pytest.approx(220.0, abs=1e-6)


def test_surface_step_and_height_map():
    plant = VirtualAFM(VirtualAFMConfig(initial_gap_nm=100.0), VirtualClock())
    plant.set_surface(SampleSurface("step", step_x_nm=50.0, step_height_nm=8.0))
    plant.set_lateral_nm(49.0, 0.0)
    assert plant.gap_nm() == pytest.approx(100.0)
    plant.set_lateral_nm(51.0, 0.0)
    assert plant.gap_nm() == pytest.approx(92.0)
    hm = np.array([[0.0, 2.0], [4.0, 6.0]])
    plant.set_surface(SampleSurface("map", height_map_nm=hm, pixel_nm=10.0))
    plant.set_lateral_nm(5.0, 5.0)  # centre of the four pixels: bilinear mean
    assert plant.gap_nm() == pytest.approx(100.0 - 3.0)


def test_fundamental_period_of_bi_harmonic_and_irregular_records():
    assert fundamental_period_samples(_cosine(2949, 1_000_000, b=3.0), 1.0) == pytest.approx(1_000_000 / 2949)
    assert fundamental_period_samples(np.zeros(64), 7.0) == 7.0
    rng = np.random.default_rng(1)
    assert fundamental_period_samples(rng.uniform(-1, 1, 1000), 1.0) == 1000.0


def _engaged(config: VirtualAFMConfig) -> VirtualAFM:
    plant = _driven(config)
    plant.clock.advance(0.005)
    plant.engage(0.8 * plant.free_amplitude_nm)
    return plant


def test_period_skipping_matches_full_integration_after_a_z_step_with_drift():
    """The multi-rate plant (head, skip, tail) against the same plant advanced in short
    steps that it integrates in full: amplitude, RMS and state agree."""
    cfg = VirtualAFMConfig(drift_nm_per_s=0.2)
    fast, full = _engaged(cfg), _engaged(cfg)
    for plant in (fast, full):
        plant.set_z_command_v(0.5e-3)  # 0.2 nm closer
    fast.clock.advance(0.03)
    fast.sync()
    assert fast.skipped_periods > 8000
    steps_before, skipped_before = full.integrated_steps, full.skipped_periods
    for _ in range(3000):  # 10 us steps: shorter than head + tail, never skipped
        full.clock.advance(1e-5)
        full.sync()
    assert full.skipped_periods == skipped_before
    assert full.integrated_steps - steps_before > 8000 * 80
    assert fast.time_s == pytest.approx(full.time_s, abs=1e-12)
    # The converter ripples at 2f by ~1e-4 (1 ms averaging); the skip lands on its mean.
    assert fast.rms_amplitude_v() == pytest.approx(full.rms_amplitude_v(), rel=3e-4)
    assert fast.deflection_nm() == pytest.approx(full.deflection_nm(), abs=2e-3)
    assert fast.amplitude_nm() == pytest.approx(full.amplitude_nm(), rel=1e-5)


def test_engaged_amplitude_falls_when_the_sample_comes_closer():
    plant = _engaged(VirtualAFMConfig())
    a0 = plant.amplitude_nm()
    assert a0 == pytest.approx(0.8 * plant.free_amplitude_nm, rel=1e-3)  # engage() hit its target
    assert plant.gap_nm() < plant.free_amplitude_nm
    plant.set_z_command_v(2.5e-3)  # 1 nm closer
    plant.clock.advance(0.01)
    assert plant.amplitude_nm() == pytest.approx(a0 - 1.0, abs=0.15)  # slope ~1 in tapping
    orbit = plant.orbit()
    assert orbit["min_gap_nm"] < plant.config.model.a0_nm  # the tip taps the surface


def test_noise_is_seeded_and_has_the_configured_rms():
    def record(seed):
        plant = _driven(VirtualAFMConfig(photodiode_noise_v=0.01, seed=seed))
        cap = plant.start_capture(0.0, 25e6, 20_000)
        plant.clock.advance(1e-3)
        plant.sync()
        return cap.volts.copy()

    a, b, c = record(3), record(3), record(4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.std(a - c) == pytest.approx(0.01 * math.sqrt(2), rel=0.05)


def test_photodiode_band_limit_attenuates_like_a_one_pole_filter():
    f_hz, bw_hz = 295e3, 600e3
    ideal = _driven(VirtualAFMConfig(resonance_hz=295e3))
    limited = _driven(VirtualAFMConfig(resonance_hz=295e3, photodiode_bandwidth_hz=bw_hz))
    amps = []
    for plant in (ideal, limited):
        plant.clock.advance(0.01)
        cap = plant.start_capture(plant.clock.now(), 25e6, 25_000)  # 295 whole cycles
        plant.clock.advance(1.1e-3)
        plant.sync()
        c = np.fft.rfft(cap.volts[5000:] if False else cap.volts) * 2 / cap.n_samples
        amps.append(abs(c[295]))
    # The discrete one-pole filter's gain at f.
    a = math.exp(-2 * math.pi * bw_hz / 25e6)
    z = np.exp(2j * math.pi * f_hz / 25e6)
    gain = abs((1 - a) / (1 - a / z))
    assert amps[1] / amps[0] == pytest.approx(gain, rel=2e-3)
    assert gain < 0.9


def test_a_record_integrates_a_z_step_inside_its_window():
    plant = _engaged(VirtualAFMConfig())
    t0 = plant.clock.now()
    cap = plant.start_capture(t0, 25e6, 100_000)  # 4 ms
    plant.clock.advance(1e-3)
    plant.set_z_command_v(5e-3)  # 2 nm closer, 1 ms (sample 25000) into the record
    plant.clock.advance(3.1e-3)
    plant.sync()
    assert cap.complete
    x = cap.volts.reshape(-1, 5000)  # 20 blocks of exactly 59 cycles (200 us)
    amp = x.std(axis=1)
    before = amp[:5]  # blocks 0-4 end exactly at the step
    assert np.ptp(before) < 1e-4 * before.mean()
    assert amp[5] < 0.97 * before.mean()  # the transient starts in the block after it
    # The last blocks sit on the new orbit that the ground truth reports.
    assert amp[-1] * LAB.photodiode_nm_per_v * math.sqrt(2) == pytest.approx(plant.amplitude_nm(), rel=2e-3)
    assert np.ptp(amp[-5:]) < 1e-4 * amp[-1]


def test_integration_refuses_to_diverge_silently():
    # A coarse step (80 per period) makes RK4 unstable in a 2 um indentation; the guard
    # must turn that into an error instead of NaNs in the records.
    plant = _driven(VirtualAFMConfig(max_step_norm=2.0 * math.pi / 80.0))
    plant.clock.advance(1e-3)
    plant.set_gap_nm(-2000.0)  # tip pushed 2 um into the sample
    with pytest.raises(Exception) as info:
        plant.clock.advance(1e-3)
        plant.sync()
    assert "diverged" in str(info.value)


def test_snapshot_is_plain_data_with_the_live_set_up():
    import json

    plant = VirtualAFM(VirtualAFMConfig(drift_nm_per_s=0.1, seed=5), VirtualClock())
    plant.set_z_command_v(0.25)
    plant.clock.advance(2.0)
    snap = plant.snapshot()
    json.dumps(snap)  # plain data for the run file
    assert snap["config"]["seed"] == 5 and snap["config"]["q"] == 100.0
    assert snap["z_command_v"] == 0.25 and snap["time_s"] == 2.0
    assert snap["gap_nm"] == pytest.approx(1000.0 - 100.0 - 0.2)


def test_rewritten_waveforms_are_not_kept_alive_by_the_period_cache():
    plant = _driven(VirtualAFMConfig())
    for k in range(10):
        plant._stepper.gen.player._waveforms["A"] = _cosine(295 + k)  # a sweep rewriting its record
        plant.clock.advance(2e-3)
        plant.sync()
    assert len(plant._stepper._period_cache) <= 4


@pytest.mark.parametrize("field, value", [
    ("resonance_hz", 0.0), ("q", -1.0), ("drive_gain_nm_per_v", float("nan")),
    ("photodiode_noise_v", -0.1), ("photodiode_bandwidth_hz", 0.0), ("max_step_norm", 1.0),
    ("tail_periods", 0), ("settle_confirm_periods", 1.5), ("initial_gap_nm", float("inf")),
])
def test_config_refuses_bad_values_naming_the_field(field, value):
    from afm_lab.errors import InputError

    with pytest.raises(InputError) as info:
        VirtualAFMConfig(**{field: value})
    assert info.value.field == field


def test_surface_refuses_unknown_kinds_and_bad_maps():
    from afm_lab.errors import InputError

    with pytest.raises(InputError):
        SampleSurface("wavy")
    with pytest.raises(InputError):
        SampleSurface("map", height_map_nm=np.zeros(5))


def test_engage_with_loose_fast_numerics_lands_on_the_requested_amplitude():
    """Ground truth and engage settle tightly whatever the running plant's tolerance: with
    settle_tol_norm 1e-4 the free amplitude used to read 0.2 % low (an engage at 0.75 of
    it landed at 17.96 nm, not 18 nm)."""
    gaps = []
    for numerics in ({}, {"tail_periods": 1, "settle_tol_norm": 1e-4}):
        plant = _driven(VirtualAFMConfig(resonance_hz=295e3, **numerics))
        plant.clock.advance(0.005)
        free = plant.amplitude_nm()
        assert free == pytest.approx(24.0, rel=2e-4)
        gaps.append(plant.engage(0.75 * free))
        assert plant.amplitude_nm() == pytest.approx(18.0, rel=2e-4)
        assert plant.config.settle_tol_norm == numerics.get("settle_tol_norm", 1e-6)
    assert gaps[1] == pytest.approx(gaps[0], abs=1e-3)


def test_the_stream_integrator_steps_with_the_period_kernels_rk4():
    # one right-hand side and RK4 step of eq. 12 for the whole sim layer
    from afm_lab.sim.physics import kernels
    from afm_lab.sim.physics import stream_kernel as sk

    assert sk._rk4 is kernels._rk4
    assert not hasattr(sk, "_accel")
