"""The full plant model of simulated imaging: the cantilever integrated cycle by cycle
under the imaging feedback (afm_lab/sim/imaging/models_full.py).

Everything but the last test drives ``FullModel.engage`` / ``run_path`` directly with
short paths of feedback ticks (20 us each at the default 50 kHz feedback rate)."""

import numpy as np
import pytest

from afm_lab.errors import InputError
from afm_lab.sim.imaging.models import Z_RANGE_NM
from afm_lab.sim.imaging.models import periods_per_tick
from afm_lab.sim.imaging.models_full import STEPS_PER_PERIOD, FullModel
from afm_lab.sim.imaging.raster import scan_image
from afm_lab.sim.imaging.samples import Grating
from afm_lab.sim.imaging.settings import ScanEntries
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.params import THESIS_MODEL
from afm_lab.sim.physics.steady import DEFAULT_STEPS_PER_PERIOD, IntegrationSettings, SteadyStateSolver

A0_NM = THESIS_MODEL.free_amplitude_nm


def _model(**changes) -> FullModel:
    second = changes.pop("second", None)
    entries = ScanEntries(pixels=32, lines=2, line_rate_hz=20.0, **changes)
    return FullModel(entries, second_modulus_gpa=second)


@pytest.mark.parametrize("b", [0.0, 10.0])
def test_steps_per_period_keeps_the_steady_amplitude_of_200_steps(b):
    # The approach branch from far above into hard contact (xs = 0.3 A0 is 6 nm of rest
    # gap at a 14 nm amplitude): the first-harmonic amplitude at STEPS_PER_PERIOD is
    # within 1e-3 A0 of the physics core's 200 steps. Measured: 1.4e-4 (B = 0) and
    # 2.8e-4 A0 (B = 10).
    drive = Drive.biharmonic(b, THESIS_MODEL.q)
    amplitudes = {}
    for steps in (STEPS_PER_PERIOD, DEFAULT_STEPS_PER_PERIOD):
        solver = SteadyStateSolver(THESIS_MODEL, drive, IntegrationSettings(steps_per_period=steps, tol=1e-6,
                                                                            max_periods=20000))
        state = np.zeros(2)
        amplitudes[steps] = np.array([solver.settle(state, 1.0, xs).amplitude_h1
                                      for xs in np.arange(1.2, 0.29, -0.05)])
    assert amplitudes[DEFAULT_STEPS_PER_PERIOD].min() < 0.4  # deep in contact at the end
    assert np.abs(amplitudes[STEPS_PER_PERIOD] - amplitudes[DEFAULT_STEPS_PER_PERIOD]).max() < 1e-3
    assert STEPS_PER_PERIOD < DEFAULT_STEPS_PER_PERIOD


def test_tick_is_whole_drive_periods_and_setpoint_follows_the_free_amplitude():
    m = _model(feedback_rate_hz=50e3, setpoint_fraction=0.7)
    assert m.name == "full"
    assert m.periods_per_tick == periods_per_tick(294.9e3, 50e3) == 6
    assert m.tick_s == pytest.approx(6 / 294.9e3)
    assert m.free_amplitude_nm == pytest.approx(A0_NM, abs=1e-3)  # at resonance, single drive
    assert m.setpoint_nm == pytest.approx(0.7 * m.free_amplitude_nm)
    assert periods_per_tick(294.9e3, 1e6) == 1  # never less than one period


def test_engage_finds_the_gap_of_the_setpoint():
    m = _model()
    state = m.engage(7.0)
    assert 0.5 * A0_NM < state.gap0_nm < A0_NM  # tapping: the gap near the setpoint amplitude
    assert state.z_nm == pytest.approx(7.0 + state.gap0_nm)
    assert state.integral_nm == pytest.approx(state.z_nm)  # zero error at the setpoint
    # The engaged state is steady at the setpoint: a re-settle gives the same amplitude.
    xv = state.xv.copy()
    assert m.steady_amplitude_nm(xv, state.gap0_nm / A0_NM) == pytest.approx(m.setpoint_nm, abs=2e-3)


@pytest.mark.parametrize("b", [0.0, 10.0])
def test_flat_sample_holds_the_setpoint(b):
    m = _model(B=b)
    state = m.engage(3.0)
    z, amp, phase = m.run_path(np.full(600, 3.0), np.zeros(600, np.int8), state)
    # After a lead-in of 100 ticks (2 ms, the cantilever's own state already steady)
    # the amplitude stays within 0.01 nm of the setpoint and Z within 0.01 nm.
    assert np.abs(amp[100:] - m.setpoint_nm).max() < 0.01
    assert np.abs(z[100:] - state.gap0_nm - 3.0).max() < 0.01
    assert np.ptp(phase[100:]) < 0.1
    assert state.z_nm == pytest.approx(z[-1], abs=0.01)  # state advanced in place


@pytest.mark.parametrize("step_nm", [8.0, -8.0])
def test_a_step_is_followed(step_nm):
    m = _model()
    base = 10.0
    state = m.engage(base)
    h = np.full(1200, base)
    h[200:] += step_nm
    z, amp, _ = m.run_path(h, np.zeros(h.size, np.int8), state)
    height = z - state.gap0_nm
    assert np.abs(height[:200] - base).max() < 0.01
    # 20 ms after the step (the default gains' time constant is well under 1 ms) the
    # height is the step within 0.02 nm and the amplitude back at the setpoint.
    assert abs(height[-100:].mean() - (base + step_nm)) < 0.02
    assert np.abs(amp[-100:] - m.setpoint_nm).max() < 0.02
    # Up: the tip taps harder (amplitude below the setpoint); down: it loses the sample
    # for a moment (amplitude towards the free amplitude).
    if step_nm > 0:
        assert amp[200:220].min() < 0.5 * m.setpoint_nm
    else:
        assert amp[200:220].max() > m.setpoint_nm + 0.5 * (m.free_amplitude_nm - m.setpoint_nm)


def test_second_modulus_region_changes_phase_and_indentation():
    # A soft second material (5 GPa against the thesis's 70 GPa silicon) under the same
    # setpoint: the phase shifts and the tip sinks in (lower apparent height).
    m = _model(second=5.0)
    state = m.engage(0.0)
    n = 400
    mat = np.zeros(2 * n, np.int8)
    mat[n:] = 1
    z, amp, phase = m.run_path(np.zeros(2 * n), mat, state)
    d_phase = phase[-50:].mean() - phase[n - 50:n].mean()
    d_height = z[-50:].mean() - z[n - 50:n].mean()
    assert abs(d_phase) > 0.2
    assert d_height < -0.2
    assert np.abs(amp[-50:] - m.setpoint_nm).max() < 0.01
    same = _model()  # without a second modulus, material 1 is the base material
    s2 = same.engage(0.0)
    _, _, p2 = same.run_path(np.zeros(2 * n), mat, s2)
    assert np.ptp(p2[100:]) < 0.05


def test_weaker_feedback_parachutes_longer_on_a_down_step():
    # A down-step of 15 nm: the tip leaves the sample and Z comes down at the integral
    # rate; the height error after the step rises as the gains fall.
    errors = []
    for ki in (3000.0, 1000.0, 300.0):
        m = _model(kp=0.05, ki_per_s=ki)
        state = m.engage(15.0)
        h = np.full(800, 15.0)
        h[100:] = 0.0
        z, _, _ = m.run_path(h, np.zeros(h.size, np.int8), state)
        errors.append(float(np.sqrt(np.mean((z[100:] - state.gap0_nm - h[100:]) ** 2))))
    assert errors[0] < errors[1] < errors[2]
    assert errors[2] > 2 * errors[0]


def test_run_path_refuses_mismatched_materials():
    m = _model()
    state = m.engage(0.0)
    with pytest.raises(InputError, match="materials"):
        m.run_path(np.zeros(10), np.zeros(9, np.int8), state)


def test_engage_refuses_a_z_beyond_its_range_and_extra_counts_saturation():
    m = _model()
    with pytest.raises(InputError, match="height_nm"):
        m.engage(Z_RANGE_NM[1])
    state = m.engage(0.0)
    # A pit 30 nm below the base plane (deeper than the free swing) with Z at the bottom
    # of its range: the tip never reaches it, Z sits at the limit and every such tick
    # is counted.
    h = np.full(400, -30.0)
    z, amp, _ = m.run_path(h, np.zeros(h.size, np.int8), state)
    at_limit = int(np.count_nonzero(z == Z_RANGE_NM[0]))
    assert at_limit > 200
    assert np.abs(amp[-50:] - m.free_amplitude_nm).max() < 0.01
    extra = m.extra(state)
    assert extra["z_saturated_ticks"] == state.z_saturated_ticks == at_limit
    assert extra["steps_per_period"] == STEPS_PER_PERIOD and extra["periods_per_tick"] == m.periods_per_tick


def test_bad_entries_are_refused_before_any_integration():
    with pytest.raises(InputError, match="resonance_hz"):
        FullModel(ScanEntries(pixels=32, lines=2), resonance_hz=0.0)
    with pytest.raises(InputError, match="B"):
        FullModel(ScanEntries(pixels=32, lines=2, B=80.0))


def test_scan_image_with_the_full_model():
    # Through raster.make_model's dispatch on entries.model (the envelope part adds it).
    sample = Grating(step_height_nm=10.0, pitch_um=1.0, edge_width_um=0.05)
    entries = ScanEntries(size_um=1.0, pixels=16, lines=2, line_rate_hz=50.0, model="full")
    result = scan_image(sample, entries)
    assert result.model == "full"
    assert result.complete and result.lines_done == 2
    height = result.image("height", "trace")
    assert np.all(np.isfinite(height))
    assert np.ptp(height) == pytest.approx(10.0, abs=3.0)
    assert np.all(np.isfinite(result.image("phase", "retrace")))
