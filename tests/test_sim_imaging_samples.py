"""The simulated samples against their own definitions: grating duty, pitch and height;
the step's position and sign; the rough surface's RMS and correlation length; the
particles' count, radius and spacing; seeds; the field checks (InputError naming the
field), ``make_sample`` and the array sample's interpolation."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from afm_lab.config.limits import SIZES
from afm_lab.config.params import describe
from afm_lab.errors import InputError
from afm_lab.sim.imaging import samples as S
from afm_lab.sim.imaging.samples import (SAMPLE_CLASSES, ArraySample, Grating, Particles, RoughSurface, Step,
                                         make_sample)

KINDS = sorted(SAMPLE_CLASSES)


def _crossings(x: np.ndarray, h: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """x of the upward and downward crossings of ``level`` (linear interpolation)."""
    above = h >= level
    up = np.flatnonzero(~above[:-1] & above[1:])
    down = np.flatnonzero(above[:-1] & ~above[1:])

    def at(i):
        return x[i] + (level - h[i]) / (h[i + 1] - h[i]) * (x[i + 1] - x[i])

    return at(up), at(down)


# ------------------------------------------------------------------------------ grating
@pytest.mark.parametrize("pitch_um, duty, edge_um", [(1.0, 0.5, 0.02), (0.37, 0.3, 0.0), (0.5, 0.7, 0.05)])
def test_grating_height_pitch_and_duty_from_sampling(pitch_um, duty, edge_um):
    g = Grating(step_height_nm=15.0, pitch_um=pitch_um, duty_cycle=duty, edge_width_um=edge_um)
    x = np.linspace(0.0, 10 * pitch_um, 200_001)
    h = g.height_nm(x, 0.3)
    assert h.shape == x.shape and h.dtype == float
    assert h.min() == 0.0 and h.max() == 15.0
    up, down = _crossings(x, h, 7.5)
    dx = x[1] - x[0]
    assert np.allclose(np.diff(up), pitch_um, atol=2 * dx)
    # the duty cycle is measured at half height
    widths = down[: len(up)] - up[: len(down)] if down[0] > up[0] else down[1:] - up[: len(down) - 1]
    assert np.allclose(widths, duty * pitch_um, atol=2 * dx)
    # the edge ramp: 10 % to 90 % of the height over 0.8 of the edge width
    up10, _ = _crossings(x, h, 1.5)
    up90, _ = _crossings(x, h, 13.5)
    assert np.allclose(up90 - up10, 0.8 * edge_um, atol=2 * dx)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(st.floats(1.0, 500.0), st.floats(0.05, 5.0), st.floats(0.05, 0.95), st.floats(0.0, 0.99), st.floats(-90, 90))
def test_any_grating_is_raised_for_its_duty_cycle_on_average(height_nm, pitch_um, duty, edge_share, angle_deg):
    """The ramps are symmetric about half height, so the mean height over whole periods
    is the step height times the duty cycle, at any edge width and angle."""
    edge_um = edge_share * min(duty, 1 - duty) * pitch_um / 2
    g = Grating(step_height_nm=height_nm, pitch_um=pitch_um, duty_cycle=duty, edge_width_um=edge_um,
                angle_deg=angle_deg)
    a = math.radians(angle_deg)
    if abs(math.cos(a)) < 0.05:
        return  # the lines run (almost) along x: a line does not cross whole periods
    span_um = 20 * pitch_um / abs(math.cos(a))
    x = (np.arange(40_000) + 0.5) * (span_um / 40_000)
    h = g.height_nm(x, 0.37)
    assert h.min() >= 0.0 and h.max() <= height_nm * (1 + 1e-12)
    assert h.mean() == pytest.approx(height_nm * duty, rel=2e-3, abs=1e-9)


def test_grating_lines_are_material_one_only_with_a_second_modulus():
    x = np.linspace(0.0, 3.0, 3001)
    plain = Grating()
    assert not plain.material(x, 0.0).any() and plain.material(x, 0.0).dtype == np.int8
    g = Grating(second_modulus_gpa=5.0)
    m = g.material(x, 0.0)
    assert m.dtype == np.int8
    assert np.array_equal(m == 1, g.height_nm(x, 0.0) > g.step_height_nm / 2)


def test_grating_angle_turns_the_lines():
    x = np.linspace(0.0, 2.0, 501)
    straight = Grating(edge_width_um=0.05)
    turned = Grating(edge_width_um=0.05, angle_deg=90.0)
    # at 90 degrees the profile runs along y: constant along each line
    for y in (0.1, 0.3, 0.65):
        h = turned.height_nm(x, y)
        assert np.ptp(h) < 1e-9
        assert h[0] == pytest.approx(float(straight.height_nm(np.array([y]), 0.0)[0]), abs=1e-9)
    a = math.radians(30.0)
    tilted = Grating(edge_width_um=0.05, angle_deg=30.0)
    u = x * math.cos(a) + 0.4 * math.sin(a)
    assert np.allclose(tilted.height_nm(x, 0.4), straight.height_nm(u, 0.0))


def test_grating_edge_too_wide_for_its_top_is_refused():
    with pytest.raises(InputError) as err:
        Grating(pitch_um=1.0, duty_cycle=0.2, edge_width_um=0.1)
    assert err.value.field == "edge_width_um"


# --------------------------------------------------------------------------------- step
@pytest.mark.parametrize("height_nm", [12.0, -12.0])
@pytest.mark.parametrize("edge_um", [0.0, 0.1])
def test_step_position_sign_and_edge(height_nm, edge_um):
    s = Step(step_height_nm=height_nm, position_um=0.8, edge_width_um=edge_um, second_modulus_gpa=2.0)
    x = np.linspace(0.0, 2.0, 20_001)
    h = s.height_nm(x, 0.5)
    assert h.min() == 0.0 and h.max() == 12.0
    up, down = _crossings(x, h, 6.0)
    crossings = up if height_nm > 0 else down
    assert len(crossings) == 1 and crossings[0] == pytest.approx(0.8, abs=2e-4)
    assert (h[x < 0.7] == (0.0 if height_nm > 0 else 12.0)).all()
    assert (h[x > 0.9] == (12.0 if height_nm > 0 else 0.0)).all()
    if edge_um:
        assert np.all(np.abs(np.diff(h)) < 12.0 * (x[1] - x[0]) / edge_um * 1.01)  # a linear ramp
    upper = s.material(x, 0.5) == 1
    assert np.array_equal(upper, h > 6.0)


def test_step_of_zero_height_is_refused():
    with pytest.raises(InputError) as err:
        Step(step_height_nm=0.0)
    assert err.value.field == "step_height_nm"


# -------------------------------------------------------------------------------- rough
def _acf_1e_length_um(grid: np.ndarray, step_um: float) -> float:
    """Lag (um) where the periodic autocorrelation along x, averaged over the rows,
    falls to 1/e (linear interpolation)."""
    d = grid - grid.mean()
    spec = np.abs(np.fft.rfft(d, axis=1)) ** 2
    acf = np.fft.irfft(spec.mean(axis=0), n=d.shape[1])
    acf /= acf[0]
    i = int(np.argmax(acf < math.exp(-1.0)))
    frac = (acf[i - 1] - math.exp(-1.0)) / (acf[i - 1] - acf[i])
    return (i - 1 + frac) * step_um


def test_rough_surface_rms_minimum_and_correlation_length():
    """The RMS is exact on the generated grid; the correlation length (1/e of the
    autocorrelation) within 10 % (one random surface of 40 x 40 correlation lengths)."""
    r = RoughSurface(rms_nm=3.0, correlation_length_um=0.1, size_um=4.0, seed=7)
    g = r.grid_nm
    assert g.shape == (r.grid_points, r.grid_points) and r.grid_step_um <= 0.1 / 8
    assert float(np.sqrt(np.mean((g - g.mean()) ** 2))) == pytest.approx(3.0, rel=1e-12)
    assert g.min() == 0.0
    for grid in (g, g.T):  # along x and along y: isotropic
        assert _acf_1e_length_um(grid, r.grid_step_um) == pytest.approx(0.1, rel=0.10)


def test_rough_surface_heights_interpolate_the_grid_and_repeat():
    r = RoughSurface(correlation_length_um=0.2, size_um=2.0, seed=1)
    g, step = r.grid_nm, r.grid_step_um
    n = g.shape[0]
    j = np.arange(n)
    assert np.allclose(r.height_nm(j * step, 5 * step), g[5])
    mid = r.height_nm((j + 0.5) * step, 5 * step)
    assert np.allclose(mid, 0.5 * (g[5] + np.roll(g[5], -1)))
    x = np.linspace(0.0, 2.0, 777)
    assert np.allclose(r.height_nm(x + r.period_um, 0.3 + r.period_um), r.height_nm(x, 0.3))
    assert np.allclose(r.height_nm(x - 3 * r.period_um, 0.3), r.height_nm(x, 0.3))


def test_rough_surface_sampled_like_a_scan_keeps_its_rms():
    r = RoughSurface(rms_nm=2.0, correlation_length_um=0.05, size_um=2.0, seed=3)
    x = (np.arange(256) + 0.5) * (2.0 / 256)
    img = np.array([r.height_nm(x, y) for y in x])
    assert float(np.std(img)) == pytest.approx(2.0, rel=0.05)


def test_rough_surface_seeds_and_material():
    a = RoughSurface(seed=5, correlation_length_um=0.1)
    b = RoughSurface(seed=5, correlation_length_um=0.1)
    c = RoughSurface(seed=6, correlation_length_um=0.1)
    x = np.linspace(0.0, 2.0, 1001)
    assert np.array_equal(a.height_nm(x, 0.7), b.height_nm(x, 0.7))
    assert not np.allclose(a.height_nm(x, 0.7), c.height_nm(x, 0.7))
    assert not a.material(x, 0.7).any()
    m = RoughSurface(seed=5, correlation_length_um=0.1, second_modulus_gpa=1.0)
    h = m.height_nm(x, 0.7)
    assert np.array_equal(m.material(x, 0.7) == 1, h > m.grid_nm.mean())
    assert 0.2 < m.material(x, 0.7).mean() < 0.8


def test_a_rough_grid_too_large_is_refused_before_it_is_made():
    with pytest.raises(InputError) as err:
        RoughSurface(correlation_length_um=1e-3, size_um=100.0)
    assert err.value.field == "correlation_length_um"
    assert "GB" in str(err.value) and "\n" not in str(err.value)
    n = RoughSurface(correlation_length_um=1e-3, size_um=1.0).grid_points
    assert 32 * n * n <= SIZES.max_array_bytes


def test_a_rough_period_spans_eight_correlation_lengths_on_a_small_scan():
    r = RoughSurface(correlation_length_um=0.5, size_um=1.0)
    assert r.period_um == pytest.approx(4.0)


# ---------------------------------------------------------------------------- particles
def test_particles_count_radius_inside_and_no_overlap():
    p = Particles(radius_nm=30.0, count=40, size_um=2.0, seed=4)
    c = p.centers_um
    r = p.radius_um
    assert c.shape == (40, 2)
    assert (c >= r).all() and (c <= 2.0 - r).all()
    d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    assert d[~np.eye(40, dtype=bool)].min() >= 2 * r
    # heights: 2R at a centre, R + sqrt(R^2 - r^2) inside, 0 outside
    x0, y0 = c[0]
    xs = x0 + np.array([0.0, 0.5 * r, 0.99 * r, 1.01 * r])
    assert np.allclose(p.height_nm(xs, y0), [60.0, 30.0 + 30.0 * math.sqrt(0.75), 30.0 + 30.0 * math.sqrt(1 - 0.99**2),
                                             0.0])
    # the sampled image shows as many separate particles as placed
    step = 0.004
    x = np.arange(0.0, 2.0, step) + step / 2
    img = np.array([p.height_nm(x, y) for y in x])
    _, found = ndimage.label(img > 0)
    assert found == 40
    assert img.max() == pytest.approx(60.0, abs=0.5)


def test_particles_from_coverage_and_the_default_count():
    p = Particles(radius_nm=20.0, coverage=0.1, size_um=1.0)
    expect = int(0.1 * 1.0 / (math.pi * 0.02**2))
    assert p.n_particles == expect == len(p.centers_um)
    assert Particles().n_particles == S.DEFAULT_PARTICLE_COUNT
    dense = Particles(radius_nm=10.0, coverage=S.MAX_COVERAGE, size_um=1.0, seed=2)
    assert len(dense.centers_um) == dense.n_particles


def test_particles_seeds_and_material():
    a, b, c = Particles(seed=1), Particles(seed=1), Particles(seed=2)
    assert np.array_equal(a.centers_um, b.centers_um)
    assert not np.allclose(a.centers_um, c.centers_um)
    m = Particles(seed=1, second_modulus_gpa=3.0)
    x = np.linspace(0.0, 2.0, 4001)
    for y in m.centers_um[:3, 1]:
        assert np.array_equal(m.material(x, y) == 1, m.height_nm(x, y) > 0)
        assert m.material(x, y).any()
    assert not a.material(x, a.centers_um[0, 1]).any()


@pytest.mark.parametrize("fields, field", [
    (dict(count=3, coverage=0.1), "coverage"),
    (dict(count=5000, radius_nm=25.0), "count"),
    (dict(radius_nm=600.0, size_um=1.0), "radius_nm"),
    (dict(coverage=0.5), "coverage"),
])
def test_particles_that_cannot_be_placed_are_refused(fields, field):
    with pytest.raises(InputError) as err:
        Particles(**fields)
    assert err.value.field == field


# ----------------------------------------------------------------- every built-in sample
@pytest.mark.parametrize("kind", KINDS)
def test_every_field_is_described_and_the_defaults_are_valid(kind):
    cls = SAMPLE_CLASSES[kind]
    descs = describe(cls)
    assert [d.name for d in descs] == [f.name for f in dataclasses.fields(cls)]
    for d in descs:
        assert d.label.strip() and d.help.strip()
        assert d.unit == "" or d.unit in ("nm", "um", "GPa", "deg"), d.name
    assert cls().kind == kind


def _bad_values(d):
    if d.kind in ("float", "int"):
        out = ["abc", float("nan")]
        if d.min is not None:
            out.append(d.min - 1 if d.min_inclusive else d.min)
        if d.max is not None:
            out.append(d.max + 1 if d.max_inclusive else d.max)
        if d.kind == "int":
            out.append(1.5)
        return out
    return []


@pytest.mark.parametrize("kind", KINDS)
def test_a_bad_field_is_refused_naming_it(kind):
    cls = SAMPLE_CLASSES[kind]
    checked = 0
    for d in describe(cls):
        for value in _bad_values(d):
            with pytest.raises(InputError) as err:
                make_sample(kind, **{d.name: value})
            assert err.value.field == d.name, (d.name, value)
            assert "\n" not in str(err.value)
            checked += 1
    assert checked >= 2 * len(describe(cls))


@pytest.mark.parametrize("kind", KINDS)
def test_heights_and_materials_are_vectorized_over_x(kind):
    s = make_sample(kind, second_modulus_gpa=4.0)
    x = np.linspace(0.0, 2.0, 513)
    y = 1.01
    h = s.height_nm(x, y)
    m = s.material(x, y)
    assert h.shape == x.shape and m.shape == x.shape and m.dtype == np.int8
    assert np.all(np.isfinite(h)) and h.min() >= 0.0
    assert set(np.unique(m)) <= {0, 1}
    one_by_one = np.array([s.height_nm(x[i:i + 1], y)[0] for i in range(0, 513, 37)])
    assert np.allclose(one_by_one, h[::37])


@pytest.mark.parametrize("kind", KINDS)
def test_as_dict_is_plain_data_and_rebuilds_the_sample(kind):
    s = make_sample(kind)
    d = s.as_dict()
    assert d["kind"] == kind
    json.dumps(d)
    again = make_sample(d.pop("kind"), **d)
    x = np.linspace(0.0, 2.0, 301)
    assert np.array_equal(again.height_nm(x, 0.5), s.height_nm(x, 0.5))


@pytest.mark.parametrize("kind", KINDS)
def test_the_raster_scans_every_sample_and_keeps_its_truth(kind):
    from afm_lab.sim.imaging.raster import scan_image
    from afm_lab.sim.imaging.settings import ScanEntries

    s = make_sample(kind)
    r = scan_image(s, ScanEntries(pixels=32, lines=2, line_rate_hz=50.0))
    assert r.truth_nm.shape == (2, 32) and np.all(np.isfinite(r.truth_nm))
    assert r.sample == s.as_dict()


# ---------------------------------------------------------------------------- make_sample
def test_make_sample_by_kind_with_fields_and_defaults():
    s = make_sample("step", step_height_nm=10)
    assert isinstance(s, Step) and s.step_height_nm == 10 and s.position_um == 1.0
    g = make_sample("grating", pitch_um=None)
    assert g == Grating()
    r = make_sample("rough", seed=3.0)
    assert r.seed == 3 and isinstance(r.seed, int)
    assert set(SAMPLE_CLASSES) == {"grating", "step", "rough", "particles"}


def test_make_sample_refuses_an_unknown_kind_or_field():
    with pytest.raises(InputError) as err:
        make_sample("donut")
    assert err.value.field == "sample" and "grating" in err.value.limit
    with pytest.raises(InputError) as err:
        make_sample("step", pitch_um=1.0)
    assert err.value.field == "pitch_um" and "step_height_nm" in err.value.limit
    with pytest.raises(InputError) as err:
        make_sample("grating", kind="step")
    assert err.value.field == "kind"


# -------------------------------------------------------------------------- array sample
def _array(ny=4, nx=5, **kw) -> ArraySample:
    h = np.arange(ny * nx, dtype=float).reshape(ny, nx) ** 1.5
    return ArraySample(h, x_real_um=1.0, y_real_um=2.0, **kw)


def test_array_sample_hits_its_pixel_centres_and_interpolates_between():
    a = _array()
    h = a.heights_nm
    dx, dy = 1.0 / 5, 2.0 / 4
    xc = (np.arange(5) + 0.5) * dx
    for i in range(4):
        assert np.allclose(a.height_nm(xc, (i + 0.5) * dy), h[i])
    # halfway between centres: the mean of the neighbours (bilinear)
    assert np.allclose(a.height_nm(xc[:-1] + dx / 2, 1.0 * dy), 0.25 * (h[0, :-1] + h[0, 1:] + h[1, :-1] + h[1, 1:]))
    # beyond the outer centres: the edge values
    assert np.allclose(a.height_nm(np.array([-1.0, 0.0, 0.05, 0.95, 1.0, 3.0]), -5.0),
                       [h[0, 0], h[0, 0], h[0, 0], h[0, -1], h[0, -1], h[0, -1]])
    assert np.allclose(a.height_nm(xc, 9.0), h[-1])


def test_array_sample_materials_nearest_pixel():
    mats = np.zeros((4, 5), dtype=np.int8)
    mats[1, 2] = 1
    a = _array(materials=mats, second_modulus_gpa=2.0)
    x = np.array([0.45, 0.5, 0.55, 0.7])
    assert a.material(x, 0.75).tolist() == [1, 1, 1, 0]
    assert a.material(x, 0.2).tolist() == [0, 0, 0, 0]
    assert not _array(materials=mats).material(x, 0.75).any()  # no second modulus: one material


@pytest.mark.parametrize("kw, field", [
    (dict(heights_nm=np.zeros(5)), "heights_nm"),
    (dict(heights_nm=np.zeros((1, 5))), "heights_nm"),
    (dict(heights_nm=np.full((3, 3), np.nan)), "heights_nm"),
    (dict(x_real_um=0.0), "x_real_um"),
    (dict(y_real_um=float("inf")), "y_real_um"),
    (dict(materials=np.zeros((2, 2))), "materials"),
    (dict(second_modulus_gpa=-1.0), "second_modulus_gpa"),
])
def test_array_sample_bad_input_names_the_field(kw, field):
    args = dict(heights_nm=np.zeros((3, 3)), x_real_um=1.0, y_real_um=1.0) | kw
    with pytest.raises(InputError) as err:
        ArraySample(**args)
    assert err.value.field == field


def test_a_step_outside_the_scan_is_refused_before_any_work():
    """A step at 5 um in a 2 um scan would give a flat image and zero errors."""
    from afm_lab.sim.imaging.raster import scan_image
    from afm_lab.sim.imaging.settings import ScanEntries

    with pytest.raises(InputError) as err:
        scan_image(Step(position_um=5.0), ScanEntries(size_um=2.0, pixels=16, lines=2))
    assert err.value.field == "position_um" and "inside the scan" in err.value.limit
    assert scan_image(Step(position_um=1.0), ScanEntries(size_um=2.0, pixels=16, lines=1, line_rate_hz=8.0)).complete
