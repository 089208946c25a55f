"""Physics checks of the simulation studies against the thesis (issue 2)."""

import math
import threading

import numpy as np
import pytest

from afm_lab.errors import Cancelled, InputError
from afm_lab.sim.physics import studies
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.linear import free_amplitude_norm, settling_time_norm
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.steady import SteadyStateSolver

MODEL = CantileverModel()
BETAS = np.round(np.arange(0.9, 1.1 + 1e-9, 0.001), 6)


@pytest.mark.parametrize("force", ["dmt", "lj", "none"])
def test_free_response_matches_linear_theory(force):
    model = MODEL.with_(force_model=force)
    r = studies.amplitude_sweep(model, BETAS, 50.0)  # default settings
    expected = free_amplitude_norm(BETAS, model.q, model.drive_amplitude_norm)
    assert np.max(np.abs(r.amplitude / expected - 1)) < 1e-4
    assert np.max(np.abs(r.amplitude_h1 / expected - 1)) < 1e-4
    assert r.drop_beta is None and not r.hit_max_periods.any()


def test_settling_from_rest_is_about_8q():
    """Eq. 15: Ts = 4/(zeta wn) = 8Q = 800 normalized time units at Q = 100."""
    s = SteadyStateSolver(MODEL, Drive.single())
    pmax, pmin, _, last = s.run_periods(np.zeros(2), 1.0, 50.0, 300)
    amp = 0.5 * (pmax - pmin)
    n = studies.settling_periods(amp, 0.0, amp[-1])
    tau = n * 2 * math.pi
    assert tau == pytest.approx(settling_time_norm(MODEL.q), rel=0.1)


def test_thesis_settling_time_in_seconds_follows_the_formula():
    """The thesis (section 4.2.2) converts 800 tau to 2.7 ms at ~295 kHz; tau = omega0 t
    gives t = 800 / (2 pi 295 kHz) = 0.43 ms. 2.7 ms is 800 / f0 (cycles, not radians).
    We trust the formula."""
    f0_hz = 294.9e3
    t_s = settling_time_norm(MODEL.q) / (2 * math.pi * f0_hz)
    assert t_s == pytest.approx(0.432e-3, rel=0.01)
    assert abs(t_s - 2.7e-3) > 2e-3


def test_drop_frequency_rises_as_xs_falls():
    betas = np.arange(0.9, 1.7, 0.004)
    drops = [studies.amplitude_sweep(MODEL, betas, xs, stop_at_drop=True).drop_beta for xs in (0.7, 0.5, 0.3)]
    assert None not in drops
    assert drops[0] < drops[1] < drops[2]
    assert 1.1 < drops[0]


def test_larger_b_keeps_high_amplitude_to_higher_beta():
    betas = np.arange(0.9, 1.9, 0.004)
    drops = [studies.amplitude_sweep(MODEL, betas, 0.5, B=b, stop_at_drop=True).drop_beta for b in (0.0, 2.0, 5.0)]
    assert None not in drops
    assert drops[0] < drops[1] < drops[2]


def test_forward_high_branch_reverse_low_branch_and_jump():
    """Fig 3.6: at xs = 0.4 the forward sweep climbs the high branch; a reverse sweep
    started on the low branch follows the free-like response and jumps up near resonance."""
    betas = np.arange(0.9, 1.4, 0.002)
    r = studies.amplitude_sweep(MODEL, betas, 0.4, direction="both")
    fb, fa, _ = r.segment_arrays("forward")
    rb, ra, _ = r.segment_arrays("reverse")
    assert r.drop_beta is not None and r.last_high_beta < r.drop_beta
    k = np.searchsorted(fb, 1.1)
    assert fa[k] > 0.4  # high branch above xs
    kr = np.searchsorted(rb[::-1], 1.1)
    assert ra[::-1][kr] < 0.2  # low branch on the way back
    assert r.jump_beta is not None and 0.95 < r.jump_beta < 1.1
    assert r.segment.count("forward") == r.segment.count("reverse") == betas.size


def test_sensitivity_close_to_one_at_resonance_single_harmonic():
    """Section 4.2.1: B = 0, beta = 1, xs 0.8 -> 0.7 gives S ~ 1."""
    res = studies.sensitivity(MODEL, 1.0, 0.8, -0.1)
    assert res.sensitivity == pytest.approx(1.0, abs=0.05)
    assert res.amplitude_before > res.amplitude_after


def test_biharmonic_step_changes_more_than_single():
    """Fig 4.6: single harmonic at beta = 1.2 vs B = 10 at beta = 1.5, 0.75 nm step."""
    dxs = -0.75 / MODEL.free_amplitude_nm
    single = studies.step_response(MODEL, 1.2, 0.5, dxs, 0.0, post_tau=1500)
    bi = studies.step_response(MODEL, 1.5, 0.5, dxs, 10.0, post_tau=1500)
    d_single = abs(single.amplitude_after - single.amplitude_before)
    d_bi = abs(bi.amplitude_after - bi.amplitude_before)
    assert d_bi > 1.5 * d_single
    # The thesis reads "over 3 nm peak-to-peak" for the bi-harmonic case: 2 * dA * A0.
    assert 2 * d_bi * MODEL.free_amplitude_nm == pytest.approx(3.0, rel=0.1)
    # Settling is unchanged by the drive shape (about 8Q = 800 tau).
    for r in (single, bi):
        assert 300 < r.settling_tau < 1200
        assert r.step_tau == pytest.approx(1000, abs=r.tau[1] * 1000)
        assert r.period_amplitude.size == r.period_tau.size
    k = np.searchsorted(bi.period_tau, bi.step_tau)
    assert bi.period_amplitude[k - 5] == pytest.approx(bi.amplitude_before, abs=1e-3)


def test_peak_sensitivity_increases_with_b():
    pts = studies.peak_sensitivity(MODEL, [0.5], [0.0, 5.0], executor="serial", beta_step=0.004)
    assert all(p.beta_peak is not None for p in pts)
    assert pts[1].beta_peak > pts[0].beta_peak
    assert pts[1].sensitivity > pts[0].sensitivity > 0.5


def test_results_identical_run_to_run():
    a = studies.amplitude_sweep(MODEL, np.arange(0.95, 1.05, 0.002), 0.4, B=2.0)
    b = studies.amplitude_sweep(MODEL, np.arange(0.95, 1.05, 0.002), 0.4, B=2.0)
    assert np.array_equal(a.amplitude, b.amplitude)
    assert np.array_equal(a.amplitude_h1, b.amplitude_h1)
    assert np.array_equal(a.periods, b.periods)


def test_general_harmonic_list_equals_biharmonic():
    betas = np.arange(1.0, 1.02, 0.005)
    a = studies.amplitude_sweep(MODEL, betas, 0.5, B=3.0)
    b = studies.amplitude_sweep(MODEL, betas, 0.5, harmonics=[(1, 1.0, 0.0), (2, 3.0, 0.0)])
    assert np.array_equal(a.amplitude, b.amplitude)
    c = studies.amplitude_sweep(MODEL, betas, 0.5, harmonics=[(1, 1.0, 0.0), (2, 3.0, math.pi / 2)])
    assert not np.allclose(a.amplitude, c.amplitude, rtol=1e-3)


def test_thesis_amplitude_is_half_peak_to_peak():
    """Section 3.2.1 calls it 'peak-to-peak'; Appendix B.2 computes (max - min)/2. We
    follow the code (half peak-to-peak): the free amplitude at resonance is 1, not 2."""
    r = studies.amplitude_sweep(MODEL, [1.0], 50.0)
    assert r.amplitude[0] == pytest.approx(1.0, rel=1e-3)


@pytest.mark.parametrize("call,field", [
    (lambda: studies.amplitude_sweep(MODEL, [1.0], 0.5, B=75.0), "B"),
    (lambda: studies.amplitude_sweep(MODEL, [1.0], 0.5, B=-80.0), "B"),
    (lambda: studies.amplitude_sweep(MODEL, [1.0], 0.0), "xs"),
    (lambda: studies.amplitude_sweep(MODEL, [], 0.5), "beta"),
    (lambda: studies.amplitude_sweep(MODEL, [1.0, -0.2], 0.5), "beta"),
    (lambda: studies.amplitude_sweep(MODEL, [1.0], 0.5, direction="up"), "direction"),
    (lambda: studies.sensitivity(MODEL, 0.0, 0.5, -0.1), "beta"),
    (lambda: studies.sensitivity(MODEL, 1.0, 0.05, -0.1), "dxs"),
    (lambda: studies.step_response(MODEL, 1.0, -1.0, -0.1), "xs"),
])
def test_bad_arguments_raise_input_error(call, field):
    with pytest.raises(InputError) as info:
        call()
    assert info.value.field == field


def test_progress_and_cancel():
    seen = []
    points = []
    r = studies.amplitude_sweep(MODEL, np.arange(0.9, 1.0, 0.001), 0.5, progress=lambda f, s: seen.append(f),
                                on_point=lambda seg, p: points.append((seg, p.beta, p.amplitude)))
    assert [p[2] for p in points] == list(r.amplitude) and points[0][0] == "forward"
    assert seen[-1] == pytest.approx(1.0) and all(np.diff(seen) > 0) and len(seen) <= 101
    ev = threading.Event()

    def stop_half(f, s):
        if f > 0.5:
            ev.set()

    with pytest.raises(Cancelled):
        studies.amplitude_sweep(MODEL, np.arange(0.9, 1.0, 0.001), 0.5, progress=stop_half, cancel=ev)


def test_free_biharmonic_trajectory_matches_design_rule():
    """Section 4.1: B = 3 gamma Q gives the broad-valley trajectory sin + gamma sin(2 tau - 90deg)
    with half peak-to-peak K = 1 (P3). This needs |G(2j)| = 1/(3k) for large Q; the thesis
    prints |G(2j)| ~ Q/(3K), which contradicts its own formula Q/(k sqrt(9Q^2 + 4)) and its
    result B = 3 gamma Q. We follow the formula."""
    gamma = 0.2
    b = 3 * gamma * MODEL.q
    s = SteadyStateSolver(MODEL, Drive.biharmonic(b, MODEL.q))
    state = np.zeros(2)
    p = s.settle(state, 1.0, 50.0)
    assert p.amplitude == pytest.approx(1.0, abs=2e-3)  # P3: amplitude does not scale with gamma
    g2 = abs(1.0 / (1 - 4 + 2j / MODEL.q))
    assert g2 == pytest.approx(1.0 / 3.0, rel=1e-4)
    # Second harmonic of the steady trajectory is gamma (x2 = A B |G(2j)| = K gamma).
    _, _, trace, _ = s.run_periods(state, 1.0, 50.0, 1, trace=True)
    n = s.settings.steps_per_period
    spec = np.fft.rfft(trace[:n]) * 2 / n
    assert abs(spec[2]) == pytest.approx(gamma, rel=2e-3)
    assert abs(spec[1]) == pytest.approx(1.0, rel=2e-3)

