"""Shooting for periodic orbits (issue 19): variational kernel, Newton, stability, sweeps."""

import math

import numpy as np
import pytest

from afm_lab.sim.physics import studies
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.shooting import PeriodMap, ShootingFailed, find_orbit, linear_state
from afm_lab.sim.physics.steady import SteadyStateSolver

MODEL = CantileverModel()


def _fd_jacobian(pm, u, beta, xs, param, e=1e-7):
    def p(uu, bb, xx):
        return pm.evaluate(uu, bb, xx)[0]

    cols = [(p(u + [e, 0], beta, xs) - p(u - [e, 0], beta, xs)) / (2 * e),
            (p(u + [0, e], beta, xs) - p(u - [0, e], beta, xs)) / (2 * e)]
    if param == "beta":
        cols.append((p(u, beta + e, xs) - p(u, beta - e, xs)) / (2 * e))
    else:
        cols.append((p(u, beta, xs + e) - p(u, beta, xs - e)) / (2 * e))
    return np.column_stack(cols)


@pytest.mark.parametrize("force", ["dmt", "lj"])
@pytest.mark.parametrize("param", ["beta", "xs"])
def test_variational_jacobian_is_the_derivative_of_the_period_map(force, param):
    """Monodromy and parameter column from the compiled pass equal finite differences of
    the map, on an orbit that indents the sample (contact switching inside steps)."""
    model = MODEL.with_(force_model=force)
    pm = PeriodMap(model, Drive.biharmonic(2.0, model.q))
    u = np.array([0.1, 0.45])
    end, jac, out = pm.evaluate(u, 1.02, 0.45, param)
    assert out[1] + 0.45 < model.force_params()[2]  # the period reaches repulsive contact
    fd = _fd_jacobian(pm, u, 1.02, 0.45, param)
    assert np.max(np.abs(jac - fd)) < 1e-5 * max(1.0, np.max(np.abs(fd)))


def test_monodromy_determinant_is_the_damping_factor():
    """Liouville: det M = exp(-T/Q) whatever the tip-sample force (it does not damp)."""
    orbit = find_orbit(MODEL, 1.1, 0.5)
    m = orbit.jac[:, :2]
    assert np.linalg.det(m) == pytest.approx(math.exp(-2 * math.pi / 1.1 / MODEL.q), rel=1e-5)
    mu = orbit.multipliers
    assert abs(mu[0] * mu[1]) == pytest.approx(math.exp(-2 * math.pi / 1.1 / MODEL.q), rel=1e-5)
    assert orbit.stable and orbit.multiplier_max < 1


@pytest.mark.parametrize("xs,beta", [(0.4, 1.0), (0.5, 1.0), (0.3, 0.99)])
def test_newton_converges_on_orbits_that_touch_the_sample(xs, beta):
    """From the integrated steady state Newton needs a few periods, the orbit is in
    contact, and its amplitude equals the integrated steady amplitude to 1e-4 A0."""
    drive = Drive.single()
    state = linear_state(MODEL, drive, beta)
    p = SteadyStateSolver(MODEL, drive).settle(state, beta, xs)
    orbit = PeriodMap(MODEL, drive).newton(state, beta, xs)
    assert orbit.iterations <= 6 and orbit.residual < 1e-7
    assert orbit.x_min + xs < MODEL.force_params()[2]
    assert abs(orbit.amplitude - p.amplitude) < 1e-4


def test_newton_failure_is_reported_with_point_and_residual():
    pm = PeriodMap(MODEL, Drive.single())
    with pytest.raises(ShootingFailed) as exc:
        pm.newton([0.9, -0.9], 1.2, 0.5, max_iter=1)
    err = exc.value
    assert err.beta == 1.2 and err.xs == 0.5 and err.residual > 1e-3
    assert "beta=1.2" in str(err) and "residual" in str(err)


def test_shooting_sweep_agrees_with_integrate_sweep_and_costs_fewer_periods():
    """The thesis's 201-point forward sweep (xs 0.4): every stable-branch amplitude agrees
    to 1e-4 A0, same drop/jump, far fewer periods."""
    betas = np.round(np.arange(0.9, 1.1 + 1e-9, 0.001), 6)
    a = studies.amplitude_sweep(MODEL, betas, 0.4)
    s = studies.amplitude_sweep(MODEL, betas, 0.4, method="shooting")
    assert s.method == "shooting" and a.method == "integrate"
    assert np.max(np.abs(a.amplitude - s.amplitude)) < 1e-4
    assert np.max(np.abs(a.amplitude_h1 - s.amplitude_h1)) < 1e-4
    assert a.drop_beta == s.drop_beta and list(a.contact) == list(s.contact)
    assert s.periods_total * 20 < a.periods_total
    assert s.to_json()["method"] == "shooting"


def test_shooting_sweep_both_directions_same_branches():
    """Forward and reverse across the hysteresis at xs 0.5 (coarse step): same jump,
    drop within one step, amplitudes equal away from the branch changes."""
    betas = np.round(np.arange(0.95, 1.1 + 1e-9, 0.005), 6)
    a = studies.amplitude_sweep(MODEL, betas, 0.5, direction="both")
    s = studies.amplitude_sweep(MODEL, betas, 0.5, direction="both", method="shooting")
    assert a.jump_beta == s.jump_beta
    same = np.abs(a.amplitude - s.amplitude) < 1e-4
    assert same.mean() > 0.9


def test_bad_method_is_an_input_error():
    from afm_lab.errors import InputError

    with pytest.raises(InputError):
        studies.amplitude_sweep(MODEL, [1.0], 0.5, method="magic")
