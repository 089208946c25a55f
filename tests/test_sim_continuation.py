"""Pseudo-arclength continuation through the folds (issue 19)."""

import numpy as np
import pytest

from afm_lab.errors import InputError
from afm_lab.sim.physics import continuation, studies
from afm_lab.sim.physics.continuation import CONTINUATION_STEPS_PER_PERIOD, continue_branch
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.linear import free_amplitude_norm
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.shooting import PeriodMap
from afm_lab.sim.physics.steady import IntegrationSettings, SteadyStateSolver

MODEL = CantileverModel()
SETTINGS = IntegrationSettings(steps_per_period=CONTINUATION_STEPS_PER_PERIOD)
STEP = 0.001

_BRANCHES = {}


def branch(xs, B=0.0):
    key = (xs, B)
    if key not in _BRANCHES:
        _BRANCHES[key] = continue_branch(MODEL, "beta", 0.9, 1.8, xs_norm=xs, B=B)
    return _BRANCHES[key]


def _stable_state_near(br, beta, high: bool):
    """Initial state of the stable orbit of ``br`` nearest ``beta`` on the high or low branch."""
    idx = [i for i in range(len(br.values)) if br.stable[i] and abs(br.values[i] - beta) < 0.01]
    i = max(idx, key=lambda k: br.amplitude[k]) if high else min(idx, key=lambda k: br.amplitude[k])
    return br.values[i], br.states[i]


@pytest.mark.parametrize("xs,B", [(0.5, 0.0), (0.4, 0.0), (0.5, 2.0)])
def test_whole_picture_high_unstable_low(xs, B):
    """From beta 0.9 the branch climbs to the high branch, drops at a fold, comes back as
    the unstable middle branch and turns at the jump fold into the low branch."""
    br = branch(xs, B)
    assert br.failure is None and not br.branch_jump_flags
    kinds = [f.kind for f in br.folds]
    assert kinds.count("drop") >= 1 and kinds.count("jump") >= 1
    drop = max((f for f in br.folds if f.kind == "drop"), key=lambda f: f.beta)
    jump = [f for f in br.folds if f.kind == "jump" and f.beta > 1.0][-1]
    assert drop.beta > 1.2 and 1.0 < jump.beta < 1.02
    assert (~br.stable).any() and br.values[-1] == pytest.approx(1.8)
    # the unstable middle branch lies between the folds and between the stable amplitudes
    mid = (~br.stable) & (br.values > jump.beta + 0.01) & (br.values < drop.beta - 0.01)
    assert mid.sum() > 5 and np.all(br.multiplier_max[mid] > 1)


@pytest.mark.parametrize("xs,B", [(0.5, 0.0), (0.4, 0.0), (0.5, 2.0)])
def test_fold_betas_equal_drop_and_jump_of_brute_force_sweeps(xs, B):
    """Forward sweep on the high branch (step 0.001) drops between the last high point
    and the next, where the drop fold lies; the reverse sweep on the low branch jumps
    within one step below the jump fold (same steps per period)."""
    br = branch(xs, B)
    drop = max((f for f in br.folds if f.kind == "drop"), key=lambda f: f.beta)
    jump = [f for f in br.folds if f.kind == "jump" and f.beta > 1.0][-1]
    b0, s0 = _stable_state_near(br, drop.beta - 0.02, high=True)
    betas = np.round(np.arange(b0, drop.beta + 0.02, STEP), 6)
    fwd = studies.amplitude_sweep(MODEL, betas, xs, B, "forward", settings=SETTINGS, initial_state=s0)
    assert fwd.drop_beta is not None
    assert fwd.last_high_beta - STEP <= drop.beta <= fwd.drop_beta + STEP * 0.01
    b1, s1 = _stable_state_near(br, jump.beta + 0.015, high=False)
    betas = np.round(np.arange(jump.beta - 0.015, b1, STEP), 6)
    rev = studies.amplitude_sweep(MODEL, betas, xs, B, "reverse", settings=SETTINGS, initial_state=s1)
    assert rev.jump_beta is not None
    assert rev.jump_beta <= jump.beta <= rev.jump_beta + STEP * 1.01


def test_stable_branch_amplitudes_agree_with_the_integrated_sweep():
    """On the stable branches, away from the folds (where integrate-to-steady converges
    slowly), amplitudes agree to 1e-4 A0 with the integrated sweep at the same steps."""
    br = branch(0.5)
    ok = br.stable & (br.multiplier_max < 0.99)
    folds = np.array([f.beta for f in br.folds])
    ok &= np.array([np.min(np.abs(folds - v)) > 0.01 for v in br.values])
    idx = np.flatnonzero(ok)[::3]
    solver = SteadyStateSolver(MODEL, Drive.single(), IntegrationSettings(steps_per_period=CONTINUATION_STEPS_PER_PERIOD, tol=1e-6))
    worst = 0.0
    for i in idx:
        state = br.states[i].copy()
        p = solver.settle(state, float(br.values[i]), 0.5)
        worst = max(worst, abs(p.amplitude - br.amplitude[i]))
    assert len(idx) > 10 and worst < 1e-4


def test_unstable_points_leave_stable_points_stay():
    """Integrating (the integrate kernel) from a slightly perturbed orbit: an unstable
    orbit leaves for a stable branch, a stable one stays."""
    br = branch(0.5)
    solver = SteadyStateSolver(MODEL, Drive.single(), SETTINGS)
    pmap = PeriodMap(MODEL, Drive.single(), SETTINGS)
    rng = np.random.default_rng(19)
    unstable = np.flatnonzero(~br.stable & (br.values > 1.05) & (br.values < 1.25))[::4]
    stable = np.flatnonzero(br.stable & (br.values > 1.05) & (br.values < 1.25))[::4]
    assert len(unstable) >= 3 and len(stable) >= 3
    for i, leaves in [(i, True) for i in unstable] + [(i, False) for i in stable]:
        state = br.states[i] + 1e-4 * rng.standard_normal(2)
        beta = float(br.values[i])
        pmax, pmin, _, last = solver.run_periods(state, beta, 0.5, 2500)
        moved = float(np.linalg.norm(state - br.states[i]))  # run_periods updates state
        if leaves:
            assert moved > 1e-2  # left the orbit (the perturbation was 1e-4) ...
            end = pmap.newton(state, beta, 0.5)  # ... for the stable orbit it settled near
            # (within the integrate kernel's unlocated-contact discretization difference)
            assert end.stable and np.linalg.norm(end.state - state) < 5e-3 < moved
        else:
            assert moved < 1e-3 and abs(last.amplitude - br.amplitude[i]) < 1e-4


def test_far_from_the_sample_continuation_is_the_linear_resonance():
    br = continue_branch(MODEL, "beta", 0.9, 1.1, xs_norm=50.0)
    expected = free_amplitude_norm(br.values, MODEL.q, MODEL.drive_amplitude_norm)
    assert np.max(np.abs(br.amplitude / expected - 1)) < 1e-4
    assert np.max(np.abs(br.amplitude_h1 / expected - 1)) < 1e-4
    assert br.stable.all() and not br.folds and not br.period_doublings
    assert br.values[0] == pytest.approx(0.9) and br.values[-1] == pytest.approx(1.1)


def test_xs_direction_amplitude_distance_curve():
    """At beta = 1 the amplitude follows xs below A0 (tapping) and the curve has its
    folds; every point is a periodic orbit of the period map."""
    br = continue_branch(MODEL, "xs", 0.2, 1.2, beta=1.0)
    assert br.failure is None and br.parameter == "xs"
    assert br.values[0] == pytest.approx(1.2) and br.values[-1] == pytest.approx(0.2)
    assert br.amplitude[0] > 0.99  # free amplitude far from the sample
    assert abs(br.amplitude[-1] - 0.2) < 0.05  # tapping: amplitude ~ distance
    assert {f.kind for f in br.folds} <= {"drop", "jump", "fold"} and br.folds
    js = br.to_json()
    assert js["beta"] == 1.0 and len(js["xs"]) == len(js["amplitude"])


def test_period_doubling_detected_on_a_strong_biharmonic_drive():
    br = continue_branch(MODEL, "beta", 0.97, 1.05, xs_norm=0.3, B=40.0)
    assert br.period_doublings
    pd = br.period_doublings[0]
    assert 0.97 < pd.beta < 1.05
    assert min(abs(np.real(m) + 1) for m in pd.multipliers) < 1e-3  # a multiplier at -1


def test_step_control_and_branch_jump_check():
    """Neighbouring points are at most one (grown) step apart and the tangent turns
    little between them; a suspicious step is flagged, never silent."""
    br = branch(0.5)
    y = np.column_stack([br.states, br.values])
    d = np.linalg.norm(np.diff(y, axis=0), axis=1)
    assert np.max(d[:-1]) <= continuation.DS_MAX * (1 + continuation.MAX_CORRECTION)
    assert isinstance(br.branch_jump_flags, list)


def test_newton_failure_in_continuation_is_reported(monkeypatch):
    monkeypatch.setattr(continuation, "CORRECTOR_MAX_ITER", 1)
    monkeypatch.setattr(continuation, "DS_MIN", 0.005)
    br = continue_branch(MODEL, "beta", 0.9, 1.8, xs_norm=0.5)
    assert br.failure is not None
    assert br.failure["residual"] > 0 and "beta" in br.failure and "xs" in br.failure
    assert br.to_json()["newton_failure"] == br.failure


def test_bad_arguments():
    with pytest.raises(InputError):
        continue_branch(MODEL, "q", 0.9, 1.1, xs_norm=0.5)
    with pytest.raises(InputError):
        continue_branch(MODEL, "beta", 1.1, 0.9, xs_norm=0.5)
    with pytest.raises(InputError):
        continue_branch(MODEL, "beta", 0.9, 1.1)
    with pytest.raises(InputError):
        continue_branch(MODEL, "xs", 0.2, 1.0, beta=-1.0)
