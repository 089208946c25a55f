"""End to end through the instrument interfaces, headless: drive design -> simulated
generator -> virtual AFM -> digitizer, against the physics core; burst switching seen in
the digitized signal."""

from __future__ import annotations


import numpy as np
import pytest
from scipy.signal import hilbert

from afm_lab.config.limits import LAB
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.linear import transfer_norm
from afm_lab.sim.physics.steady import SteadyStateSolver
from afm_lab.sim.plant.config import VirtualAFMConfig

DIG_FS = 25e6  # the thesis's acquisition rate


def _record_harmonics(volts: np.ndarray, cycles: int, cfg: VirtualAFMConfig) -> tuple[np.ndarray, float]:
    """Amplitudes of harmonics 1..3 and the mean, normalized by A0, of a record holding a
    whole number of cycles."""
    x = volts * cfg.photodiode_nm_per_v / cfg.model.free_amplitude_nm
    c = np.fft.rfft(x) * 2 / x.size
    return np.abs(c[[cycles, 2 * cycles, 3 * cycles]]), float(x.mean())


@pytest.mark.parametrize("B, xs_norm", [(0.0, 0.8), (5.0, 0.8), (10.0, 0.9)])
def test_biharmonic_record_matches_the_physics_core_steady_state(B, xs_norm):
    cfg = VirtualAFMConfig()
    rig = build_sim_rig(config=cfg)
    a0_nm = cfg.model.free_amplitude_nm
    # The drive whose first harmonic gives the free amplitude A0 at resonance: the physics
    # core's unit drive (relative amplitude 1, i.e. 1/Q normalized).
    drive_v = a0_nm / cfg.drive_gain_nm_per_v
    wave = design_biharmonic(LAB.resonance_hz, drive_v, B, sample_rate_hz=100e6, n_samples=1_000_000, name="bh")
    g, scope = rig.generator, rig.digitizer
    g.configure(wave.sample_rate_hz, wave.gain_v)
    g.write_waveform("bh", wave.samples_norm)
    g.write_script(burst_script(["bh"]))
    rig.plant.set_gap_nm(xs_norm * a0_nm)
    g.initiate()
    rig.clock.advance(0.02)  # >> 8Q cycles of settling
    cycles = 2949  # 10 ms of the 294.9 kHz drive at 25 MS/s: 250 000 samples
    n = int(round(cycles * DIG_FS / wave.freq_hz))
    assert n == 250_000
    scope.configure_vertical(10.0)
    scope.configure_horizontal(DIG_FS, n)
    scope.initiate()
    rec = scope.fetch(0, n)
    h_rec, mean_rec = _record_harmonics(rec, cycles, cfg)

    beta = wave.freq_hz / cfg.resonance_hz
    solver = SteadyStateSolver(cfg.model, Drive.biharmonic(B, cfg.model.q))
    state = np.zeros(2)
    point = solver.settle(state, beta, xs_norm)
    assert not point.hit_max_periods
    _, _, trace, _ = solver.run_periods(state, beta, xs_norm, 1, trace=True)
    x = trace[:-1]
    h_ss = np.abs(np.fft.rfft(x) * 2 / x.size)[1:4]

    assert point.x_min + xs_norm < cfg.model.force_params()[2]  # it taps (contact)
    assert h_rec[0] == pytest.approx(h_ss[0], rel=0.01)
    assert np.all(np.abs(h_rec - h_ss) <= 0.01 * h_ss[0])  # harmonic content
    if B:
        assert h_rec[1] == pytest.approx(h_ss[1], rel=0.01)
    assert mean_rec == pytest.approx(point.mean, abs=0.01 * h_ss[0])
    # And the plant's own ground truth agrees with its record.
    assert rig.plant.amplitude_nm() / a0_nm == pytest.approx(h_rec[0], rel=1e-3)


def test_free_record_amplitude_is_the_linear_response():
    cfg = VirtualAFMConfig()
    rig = build_sim_rig(config=cfg)
    wave = design_biharmonic(0.995 * LAB.resonance_hz, 0.025, 0.0, sample_rate_hz=100e6,
                             n_samples=1_000_000, name="w")
    g = rig.generator
    g.configure(wave.sample_rate_hz, wave.gain_v)
    g.write_waveform("w", wave.samples_norm)
    g.write_script(burst_script(["w"]))
    g.initiate()
    rig.clock.advance(0.02)
    s = rig.digitizer
    s.configure_horizontal(DIG_FS, 250_000)  # 2934 whole cycles
    s.initiate()
    h, _ = _record_harmonics(s.fetch(0, 250_000), wave.cycles, cfg)
    beta = wave.freq_hz / cfg.resonance_hz
    expected_nm = 0.025 * LAB.drive_gain_nm_per_v * abs(transfer_norm(beta, 100.0)) / 100.0
    assert h[0] * cfg.model.free_amplitude_nm == pytest.approx(expected_nm, rel=2e-4)
    assert rig.plant.free_amplitude_nm == pytest.approx(expected_nm, rel=1e-9)


def _switch_rig(channel: str):
    """A at 25 mV, B at 12.5 mV, same 295 kHz (1 ms records of 295 cycles); the plant's
    resonance at the drive frequency. Trigger sent 0.2 ms into a 2 ms digitizer record."""
    cfg = VirtualAFMConfig(resonance_hz=295e3)
    rig = build_sim_rig(config=cfg)
    a = design_biharmonic(295e3, 0.025, 0.0, sample_rate_hz=100e6, n_samples=100_000, name="A")
    b = design_biharmonic(295e3, 0.0125, 0.0, sample_rate_hz=100e6, n_samples=100_000, name="B")
    assert a.cycles == b.cycles == 295
    g, s = rig.generator, rig.digitizer
    g.configure(100e6, a.gain_v)
    g.write_waveform("A", a.samples_norm)
    g.write_waveform("B", b.samples_norm * (b.gain_v / a.gain_v))
    g.write_script(burst_script(["A", "B"]))
    g.initiate()
    rig.clock.advance(20.3e-3)
    s.configure_vertical(4.0 if channel == "0" else 0.2, channel=channel)
    s.configure_horizontal(DIG_FS, 50_000)
    s.initiate()  # t0 = 20.3 ms
    rig.clock.advance(0.2e-3)
    g.send_script_trigger(0)  # at 20.5 ms, inside record 20 of A (20..21 ms)
    assert g.playing() == "A"
    v = s.fetch(0, 50_000)
    t = s.record_info().t0_s + np.arange(50_000) / DIG_FS
    return rig, v, t


def test_trigger_during_a_record_switches_at_the_record_boundary_without_phase_jump():
    t_switch = 21.0e-3  # end of the record that was playing at the trigger
    k_switch = int(round((t_switch - 20.3e-3) * DIG_FS))

    # The generator output itself (drive monitor): exactly A before, B after, one phase.
    _, drive, t = _switch_rig("1")
    expected = np.where(t < t_switch - 1e-12, 0.025, 0.0125) * np.cos(2 * np.pi * 295e3 * t)
    assert np.max(np.abs(drive - expected)) < 1e-9

    # The photodiode: the cantilever rings down from 24 to 12 nm starting exactly at the
    # record boundary with time constant 2Q/omega0, and its phase does not move.
    rig, pd, t = _switch_rig("0")
    assert rig.generator.playing() == "B"
    an = hilbert(pd * LAB.photodiode_nm_per_v)
    amp, phase = np.abs(an), np.unwrap(np.angle(an) - 2 * np.pi * 295e3 * t)
    inner = slice(1000, 49_000)  # away from the Hilbert edge effects
    tau_s = 2 * 100.0 / (2 * np.pi * 295e3)
    model = np.where(t < t_switch, 24.0, 12.0 + 12.0 * np.exp(-(t - t_switch) / tau_s))
    assert np.max(np.abs(amp[inner] - model[inner])) < 0.1  # nm of 24 (Hilbert ripple)
    # Between the trigger (k = 5000) and the boundary nothing has changed yet.
    assert np.ptp(amp[5000:k_switch - 200]) < 0.02
    ph = phase[inner]
    assert np.ptp(ph) < 0.01  # rad: no phase jump anywhere, in particular at the switch
    jumps = np.abs(np.diff(ph))
    assert jumps.max() < 1e-3
