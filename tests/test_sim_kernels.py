"""Kernels, forces, drives and the step-count convergence test (issue 2)."""

import math

import numpy as np
import pytest

from afm_lab.errors import InputError
from afm_lab.sim.physics import kernels
from afm_lab.sim.physics.drives import Drive, drive_tables
from afm_lab.sim.physics.forces import tip_sample_force_norm
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.steady import DEFAULT_STEPS_PER_PERIOD, IntegrationSettings, SteadyStateSolver
from afm_lab.sim.physics import studies


MODEL = CantileverModel()


@pytest.mark.parametrize("force", ["dmt", "lj"])
def test_force_continuous_at_a0(force):
    fp = MODEL.with_(force_model=force).force_params()
    a0 = fp[2]
    eps = 1e-12
    left = tip_sample_force_norm(a0 - eps, fp)
    right = tip_sample_force_norm(a0 + eps, fp)
    scale = fp[1] / a0**2  # the adhesion force, the force scale at a0
    assert abs(left - right) <= 1e-6 * scale


def test_dmt_contact_stiffness_is_tens_of_k():
    # Why the integrator needs care: at 0.5 nm indentation the contact is ~40x stiffer
    # than the cantilever (normalized stiffness 1 = k).
    fp = MODEL.force_params()
    a0 = fp[2]
    d = 0.5 / MODEL.free_amplitude_nm
    stiffness = (tip_sample_force_norm(a0 - d - 1e-6, fp) - tip_sample_force_norm(a0 - d + 1e-6, fp)) / 2e-6
    assert 20 < stiffness < 60


def test_hermite_extremum_finds_peak_between_samples():
    # x = cos(t) sampled at t = -0.05 and 0.03: the true peak (1.0) lies between them.
    h = 0.08
    t0 = -0.05
    x0, v0 = math.cos(t0), -math.sin(t0)
    x1, v1 = math.cos(t0 + h), -math.sin(t0 + h)
    xe = kernels._hermite_extremum(x0, v0, x1, v1, h)
    assert abs(xe - 1.0) < 1e-7
    assert max(x0, x1) < 1.0 - 1e-4  # the samples alone would be off by > 1e-4


def test_drive_tables_biharmonic_and_general_list():
    q = MODEL.q
    t = drive_tables(Drive.biharmonic(2.0, q), 1.3, MODEL.drive_amplitude_norm, 64)
    tau = np.arange(129) * t.h / 2
    expected = (np.cos(1.3 * tau) + 2.0 * np.cos(2 * 1.3 * tau)) / q
    assert np.allclose(t.drive_half, expected, atol=1e-13)
    assert t.drive_half[0] == pytest.approx(t.drive_half[-1])  # exactly periodic
    general = Drive.from_list([(1, 1.0, 0.0), (3, 0.5, math.pi / 3)])
    g = drive_tables(general, 1.0, MODEL.drive_amplitude_norm, 64)
    tau1 = np.arange(129) * g.h / 2
    assert np.allclose(g.drive_half, (np.cos(tau1) + 0.5 * np.cos(3 * tau1 + math.pi / 3)) / q, atol=1e-13)


def test_drive_validation():
    with pytest.raises(InputError, match="3Q/4"):
        Drive.biharmonic(75.0, 100.0)
    with pytest.raises(InputError, match="harmonics.n"):
        Drive.from_list([(0, 1.0, 0.0)])
    with pytest.raises(InputError, match="steps_per_period"):
        IntegrationSettings(steps_per_period=8)


def _prepared(xs, b, beta, steps):
    solver = SteadyStateSolver(MODEL, Drive.biharmonic(b, MODEL.q), IntegrationSettings(steps_per_period=steps))
    state, _, _, _, _ = studies.prepare_state(solver, beta, xs, step_beta=0.005)
    return state


@pytest.mark.parametrize("xs,b,beta", [(0.4, 0.0, 1.1), (0.5, 0.0, 1.27), (0.5, 10.0, 1.5), (0.8, 0.0, 1.0),
                                       (10.0, 0.0, 1.0)])
def test_default_steps_per_period_converged(xs, b, beta):
    """The default step count: doubling it changes steady amplitudes by < 1e-4 A0
    (both amplitude definitions), including deep DMT contact (B = 10, beta = 1.5)."""
    n = DEFAULT_STEPS_PER_PERIOD
    state = _prepared(xs, b, beta, 2 * n)
    amps = {}
    for steps in (n, 2 * n):
        s = SteadyStateSolver(MODEL, Drive.biharmonic(b, MODEL.q),
                              IntegrationSettings(steps_per_period=steps, tol=1e-7, max_periods=20000))
        p = s.settle(state.copy(), beta, xs)
        assert not p.hit_max_periods
        amps[steps] = (p.amplitude, p.amplitude_h1)
    assert abs(amps[n][0] - amps[2 * n][0]) < 1e-4
    assert abs(amps[n][1] - amps[2 * n][1]) < 1e-4


def test_half_the_default_is_not_always_converged():
    """Guards the choice: at half the default step count the deep-contact case misses
    the 1e-4 A0 mark, so the default is not wastefully large by a factor 2."""
    n = DEFAULT_STEPS_PER_PERIOD
    xs, b, beta = 0.5, 10.0, 1.5
    state = _prepared(xs, b, beta, 2 * n)
    out = []
    for steps in (n // 2, n):
        s = SteadyStateSolver(MODEL, Drive.biharmonic(b, MODEL.q),
                              IntegrationSettings(steps_per_period=steps, tol=1e-7, max_periods=20000))
        out.append(s.settle(state.copy(), beta, xs).amplitude)
    assert abs(out[0] - out[1]) > 1e-4


def test_max_periods_hit_is_reported():
    s = SteadyStateSolver(MODEL, Drive.single(), IntegrationSettings(max_periods=150, window=100, tol=1e-12))
    p = s.settle(np.zeros(2), 1.0, 10.0)
    assert p.hit_max_periods and p.periods == 150
    r = studies.amplitude_sweep(MODEL, [1.0, 1.001], 10.0, settings=IntegrationSettings(max_periods=150, tol=1e-12))
    assert r.hit_max_betas == [1.0, 1.001]


def test_lennard_jones_contact_is_stable_and_converged():
    """The LJ wall (1/d^8) is > 1000 k stiff at 0.7 a0: sub-steps near the sample keep
    fixed-step RK4 stable, and doubling the step count still changes < 1e-4 A0."""
    lj = MODEL.with_(force_model="lj")
    xs, beta = 0.4, 1.1
    amps = []
    for steps in (DEFAULT_STEPS_PER_PERIOD, 2 * DEFAULT_STEPS_PER_PERIOD):
        r = studies.amplitude_sweep(lj, np.arange(0.9, beta + 1e-9, 0.005), xs,
                                    settings=IntegrationSettings(steps_per_period=steps))
        assert not r.hit_max_periods.any()
        amps.append(r.amplitude[-1])
    assert 0.4 < amps[0] < 0.5  # high branch, bounded
    assert abs(amps[0] - amps[1]) < 1e-4
    # Without sub-steps the same sweep goes unstable (amplitude explodes).
    r = studies.amplitude_sweep(lj, np.arange(0.9, beta + 1e-9, 0.005), xs,
                                settings=IntegrationSettings(max_h_omega=0.0, max_periods=300))
    assert not np.all(r.amplitude < 1.0)
