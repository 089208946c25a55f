"""The steady-state response surface of the envelope model (sim/imaging/response.py):
its physics (free amplitude, the tapping rule, energy balance), its interpolation
against direct settles, and its memory and disk cache."""

import math

import numpy as np
import pytest

from afm_lab.errors import InputError
from afm_lab.sim.imaging import response as rs
from afm_lab.sim.physics.params import THESIS_MODEL

#: Interpolation error allowed against direct settles (x A0): 0.2 % of A0.
INTERP_TOL = 2e-3
#: A coarse grid for the cache's tests (what is cached matters there, not how fine).
COARSE = rs.SurfaceGrid(step_norm=0.02)


@pytest.fixture(autouse=True)
def _fresh_memory():
    rs.clear_memory_cache()
    yield
    rs.clear_memory_cache()


@pytest.fixture(scope="module")
def surface():
    """The thesis model at resonance, single harmonic, no disk cache."""
    rs.clear_memory_cache()
    return rs.response_surface(THESIS_MODEL, 1.0, 0.0, cache_dir=False)


#: Phase interpolation error allowed against direct settles (deg), away from jumps.
PHASE_INTERP_TOL_DEG = 0.1


def _smooth_cells(s, margin: int = 2) -> np.ndarray:
    """Grid cells away from a jump of the branch: where the phase changes by more than 5
    degrees in one cell (elsewhere < 1.5) or the amplitude's slope exceeds 1.5 (the
    tapping slope is ~1). At the attractive-to-repulsive jump the phase falls by ~40
    degrees within one cell."""
    slope = np.abs(np.diff(s.amplitude_norm)) / np.diff(s.xs_norm)
    bad = (slope > 1.5) | (np.abs(np.diff(s.phase_deg)) > 5.0)
    for _ in range(margin):
        bad[1:] |= bad[:-1].copy()
        bad[:-1] |= bad[1:].copy()
    return ~bad


def test_free_amplitude_far_from_the_sample_is_one_at_resonance(surface):
    assert rs.free_amplitude_norm(THESIS_MODEL, 1.0, 0.0) == pytest.approx(1.0, abs=1e-12)
    assert surface.free_amplitude_norm == pytest.approx(1.0, abs=1e-12)
    assert surface.amplitude_norm[-1] == pytest.approx(1.0, abs=1e-4)
    # Phase convention of feedback.lockin: lag behind the drive's cos, 90 at resonance.
    assert surface.free_phase_deg == pytest.approx(90.0, abs=1e-9)
    assert surface.phase_deg[-1] == pytest.approx(90.0, abs=0.1)
    # Below resonance the free cantilever lags by less than 90 degrees.
    assert rs.free_response(THESIS_MODEL, 0.99, 0.0)[1] < 90.0


def test_bi_harmonic_drive_leaves_the_free_first_harmonic_unchanged():
    assert rs.free_amplitude_norm(THESIS_MODEL, 1.0, 10.0) == pytest.approx(1.0, abs=1e-12)


def test_amplitude_follows_the_gap_in_the_tapping_regime(surface):
    """The known tapping rule: A ~ xs once the tip taps (within 0.01 A0 here)."""
    sel = (surface.xs_norm > 0.3) & (surface.xs_norm < 0.85)
    assert np.max(np.abs(surface.amplitude_norm[sel] - surface.xs_norm[sel])) < 0.01


def test_phase_obeys_the_energy_balance_of_a_conservative_force(surface):
    """At resonance with a conservative (DMT) force the drive's work balances the damping:
    sin(phase) = A / A_free, to the (small) higher-harmonic share of the damping."""
    ok = _smooth_cells(surface)
    ok = np.append(ok, True) & np.append(True, ok)  # points whose both cells are smooth
    sel = ok & (surface.xs_norm < 0.9) & (surface.xs_norm > 0.1)
    sin_phase = np.sin(np.radians(surface.phase_deg[sel]))
    assert np.max(np.abs(sin_phase - surface.amplitude_norm[sel])) < 2e-3


def test_the_approach_branch_ends_far_above_and_reaches_low_amplitudes(surface):
    assert surface.xs_norm[0] == pytest.approx(rs.SurfaceGrid().xs_min_fraction, rel=1e-9)
    assert surface.amplitude_norm[0] < 0.1  # well below the envelope model's lowest setpoint
    assert np.all(np.diff(surface.xs_norm) > 0)


@pytest.mark.parametrize("B", [0.0, 5.0])
def test_interpolation_matches_direct_settles_off_the_grid(B):
    """A second approach on a grid shifted by half a step settles at points between the
    first grid's: linear interpolation there is within 0.2 % of A0 (away from the cell
    where the branch jumps, which no grid interpolates)."""
    grid = rs.SurfaceGrid()
    s = rs.compute_surface(THESIS_MODEL, 1.0, B, grid)
    step = float(s.xs_norm[1] - s.xs_norm[0])
    shifted = rs.SurfaceGrid(xs_min_fraction=grid.xs_min_fraction + 0.5 * step, step_norm=grid.step_norm)
    d = rs.compute_surface(THESIS_MODEL, 1.0, B, shifted)
    cell = np.clip(np.searchsorted(s.xs_norm, d.xs_norm) - 1, 0, s.xs_norm.size - 2)
    inside = (d.xs_norm > s.xs_norm[0]) & (d.xs_norm < s.xs_norm[-1])
    sel = inside & _smooth_cells(s)[cell]
    assert sel.sum() > 0.95 * d.xs_norm.size
    err = np.abs(s.amplitude_at(d.xs_norm[sel]) - d.amplitude_norm[sel])
    assert err.max() < INTERP_TOL, (float(err.max()), float(d.xs_norm[sel][np.argmax(err)]))
    perr = np.abs(s.phase_at(d.xs_norm[sel]) - d.phase_deg[sel])
    assert perr.max() < PHASE_INTERP_TOL_DEG, (float(perr.max()), float(d.xs_norm[sel][np.argmax(perr)]))


def test_the_approach_branch_jumps_from_attractive_to_repulsive(surface):
    """Lowered from far away at resonance, the tip first taps in the attractive regime
    (phase above 90) and jumps to the repulsive one (below 90) within one grid cell."""
    dphase = np.diff(surface.phase_deg)  # along ascending xs: the jump is a rise
    j = int(np.argmax(dphase))
    assert dphase[j] > 20.0
    assert surface.phase_deg[j] < 90.0 < surface.phase_deg[j + 1]
    assert 0.85 < surface.xs_norm[j] < 1.0


def test_memory_cache_hit_returns_the_same_arrays():
    a = rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE, cache_dir=False)
    b = rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE, cache_dir=False)
    assert a.source == "computed" and b.source == "memory"
    assert b.amplitude_norm is a.amplitude_norm and b.phase_deg is a.phase_deg
    assert not a.amplitude_norm.flags.writeable  # nobody can change a shared surface
    c = rs.response_surface(THESIS_MODEL.with_(e_sample_gpa=10.0), 1.0, 2.0, grid=COARSE, cache_dir=False)
    assert c.key != a.key and c.source == "computed"


def test_disk_cache_in_a_folder_given_as_argument(tmp_path):
    a = rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE, cache_dir=tmp_path)
    files = list((tmp_path).glob("surface-*.npz"))
    assert len(files) == 1 and a.key in files[0].name
    rs.clear_memory_cache()
    b = rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE, cache_dir=tmp_path)
    assert b.source == "disk"
    np.testing.assert_array_equal(b.amplitude_norm, a.amplitude_norm)
    np.testing.assert_array_equal(b.phase_deg, a.phase_deg)
    np.testing.assert_array_equal(b.xs_norm, a.xs_norm)
    assert b.free_amplitude_norm == a.free_amplitude_norm and b.key == a.key


def test_disk_cache_folder_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(rs.CACHE_ENV, str(tmp_path))
    assert rs.default_cache_folder() == tmp_path / "response"
    rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE)
    assert len(list((tmp_path / "response").glob("surface-*.npz"))) == 1


def test_unwritable_cache_folder_falls_back_to_memory(tmp_path):
    # A folder under a regular file cannot be made, not even by root.
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    s = rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE, cache_dir=blocker / "cache")
    assert s.source == "computed"
    assert rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE, cache_dir=blocker / "cache").source == "memory"
    assert blocker.read_text() == "x"


def test_a_damaged_cache_file_is_computed_again(tmp_path):
    a = rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE, cache_dir=tmp_path)
    path = next(tmp_path.glob("surface-*.npz"))
    path.write_bytes(b"not an npz")
    rs.clear_memory_cache()
    b = rs.response_surface(THESIS_MODEL, 1.0, 2.0, grid=COARSE, cache_dir=tmp_path)
    assert b.source == "computed"
    np.testing.assert_array_equal(b.amplitude_norm, a.amplitude_norm)


def test_the_key_covers_every_input():
    g = rs.SurfaceGrid()
    from afm_lab.sim.physics.steady import IntegrationSettings

    st = IntegrationSettings()
    base = rs.surface_key(THESIS_MODEL, 1.0, 0.0, g, st)
    others = {
        rs.surface_key(THESIS_MODEL, 1.01, 0.0, g, st),
        rs.surface_key(THESIS_MODEL, 1.0, 1.0, g, st),
        rs.surface_key(THESIS_MODEL.with_(e_sample_gpa=10.0), 1.0, 0.0, g, st),
        rs.surface_key(THESIS_MODEL, 1.0, 0.0, rs.SurfaceGrid(step_norm=0.005), st),
        rs.surface_key(THESIS_MODEL, 1.0, 0.0, g, IntegrationSettings(steps_per_period=400)),
    }
    assert base not in others and len(others) == 5


def test_gap_for_amplitude_is_the_first_crossing_from_above(surface):
    gap = surface.gap_for_amplitude(0.8)
    assert float(surface.amplitude_at(gap)) == pytest.approx(0.8, abs=1e-9)
    assert np.all(surface.amplitude_norm[surface.xs_norm > gap + 0.01] > 0.8)
    with pytest.raises(InputError, match="setpoint"):
        surface.gap_for_amplitude(1.5)
    with pytest.raises(InputError, match="setpoint"):
        surface.gap_for_amplitude(1e-4)


def test_bad_input_is_refused_before_any_work():
    with pytest.raises(InputError, match="B"):
        rs.response_surface(THESIS_MODEL, 1.0, 80.0, cache_dir=False)
    with pytest.raises(InputError, match="beta"):
        rs.response_surface(THESIS_MODEL, -1.0, 0.0, cache_dir=False)
    with pytest.raises(InputError, match="step_norm"):
        rs.SurfaceGrid(step_norm=0.0)
    assert math.isfinite(rs.free_amplitude_norm(THESIS_MODEL, 1.2, 0.0))


@pytest.mark.parametrize("e_sample_gpa", [1.0, 2.0, 70.0])
def test_the_phase_keeps_the_free_end_in_its_range_for_soft_and_stiff_samples(e_sample_gpa):
    """The phase is unwrapped from the free end down: free at resonance it lags 90 deg,
    and at a tapping setpoint it is one of the two energy-balance values sin(phi) = A /
    A_free (the attractive regime above 90 deg on a soft sample, the repulsive one below
    on a stiff one), never a turn away (a 1 GPa sample once read -233 deg)."""
    s = rs.response_surface(THESIS_MODEL.with_(e_sample_gpa=e_sample_gpa), 1.0, 0.0, cache_dir=False)
    assert s.phase_deg[-1] == pytest.approx(90.0, abs=0.1)
    phase = float(s.phase_at(s.gap_for_amplitude(0.8 * s.free_amplitude_norm)))
    assert 0.0 < phase < 180.0
    assert math.sin(math.radians(phase)) == pytest.approx(0.8, abs=5e-3)
