"""Errors against a known topography on synthetic images with known answers: the height
error's properties (zero for a perfect image, offset invariance, a known error comes
back), the edge mask of steps, ramps, particles and smooth surfaces, the metrics of a
cancelled or one-line scan, and the step-height and pitch estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from afm_lab.analysis.ground_truth import (EDGE_WIDEN_PX, METRIC_KEYS, edge_mask, grating_pitch_um,
                                           height_error_nm, image_metrics, step_height_nm)
from afm_lab.analysis.images import sharpness_radius, trace_retrace_rms
from afm_lab.errors import InputError
from afm_lab.sim.imaging.samples import Grating, Particles, RoughSurface, Step

#: Deterministic: the same examples on every run.
PROPS = settings(derandomize=True, max_examples=60, deadline=None)
FINITE = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
IMAGES = hnp.arrays(float, st.tuples(st.integers(1, 6), st.integers(2, 8)), elements=FINITE)


def _sampled(sample, pixels=128, lines=8, size_um=2.0) -> np.ndarray:
    x = (np.arange(pixels) + 0.5) * (size_um / pixels)
    y = (np.arange(lines) + 0.5) * (size_um / lines)
    return np.array([sample.height_nm(x, float(v)) for v in y])


# ---------------------------------------------------------------------- height error
@PROPS
@given(IMAGES, FINITE)
def test_height_error_is_zero_for_a_perfect_image_at_any_offset(truth, offset):
    err = height_error_nm(truth + offset, truth)
    assert np.allclose(err, 0.0, atol=1e-9)


@PROPS
@given(IMAGES, IMAGES, FINITE)
def test_height_error_ignores_an_offset_and_returns_a_zero_mean_error(truth, image, offset):
    if image.shape != truth.shape:
        image = np.resize(image, truth.shape)
    a = height_error_nm(image, truth)
    b = height_error_nm(image + offset, truth)
    assert np.allclose(a, b, atol=1e-6)
    assert abs(a.mean()) < 1e-6


def test_height_error_returns_a_known_error_and_its_scale():
    rng = np.random.default_rng(11)
    truth = rng.uniform(0, 20, size=(16, 32))
    e = rng.normal(0, 1.5, size=truth.shape)
    e -= e.mean()
    assert np.allclose(height_error_nm(truth + e + 7.0, truth), e)
    assert np.allclose(height_error_nm(truth + 3 * e, truth), 3 * e)


def test_height_error_of_a_cancelled_scan():
    truth = np.tile(np.linspace(0, 10, 16), (6, 1))
    image = truth + 4.0
    image[3:] = np.nan  # lines not scanned
    err = height_error_nm(image, truth)
    assert np.allclose(err[:3], 0.0) and np.isnan(err[3:]).all()
    nothing = height_error_nm(np.full(truth.shape, np.nan), truth)
    assert np.isnan(nothing).all() and nothing.shape == truth.shape


def test_height_error_refuses_a_wrong_shape():
    with pytest.raises(InputError) as err:
        height_error_nm(np.zeros((3, 4)), np.zeros((4, 3)))
    assert err.value.field == "image"
    with pytest.raises(InputError):
        height_error_nm(np.zeros(4), np.zeros(4))


# ---------------------------------------------------------------------------- edges
def test_a_vertical_step_marks_its_pixels_and_the_widening():
    truth = np.zeros((3, 40))
    truth[:, 20:] = 10.0  # the jump between pixels 19 and 20
    mask = edge_mask(truth)
    cols = np.flatnonzero(mask[0])
    assert cols.tolist() == list(range(19 - EDGE_WIDEN_PX, 21 + EDGE_WIDEN_PX))
    assert (mask == mask[0]).all()
    assert np.flatnonzero(edge_mask(truth, widen_px=0)[0]).tolist() == [19, 20]


def test_a_sloped_edge_is_marked_over_its_ramp():
    """A ramp rising 5 % of the range per pixel: no single jump passes 10 %, the ramp
    is an edge all the same."""
    profile = np.concatenate([np.zeros(20), np.linspace(0, 10, 21), np.full(20, 10.0)])
    truth = np.tile(profile, (2, 1))
    cols = np.flatnonzero(edge_mask(truth)[0])
    assert cols.min() <= 20 and cols.max() >= 40
    assert not edge_mask(truth)[0, :15].any() and not edge_mask(truth)[0, 46:].any()


def test_grating_and_particle_edges_are_where_the_truth_changes():
    g = _sampled(Grating(edge_width_um=0.0), pixels=128)
    mask = edge_mask(g)
    # 64 pixels a period, lines raised on [0, 0.5) um: jumps after pixels 31, 63 and 95,
    # each marking its 2 pixels and the widening
    w = EDGE_WIDEN_PX
    expect = [c for j in (31, 63, 95) for c in range(j - w, j + 2 + w)]
    assert np.flatnonzero(mask[0]).tolist() == expect and (mask == mask[0]).all()
    p = _sampled(Particles(radius_nm=50.0, count=5, seed=2), pixels=200, lines=200)
    mask = edge_mask(p)
    assert mask.any()
    assert not mask[p.max(axis=1) == 0].any()  # lines that miss every particle have no edge
    assert mask[p > 0].mean() > 0.5  # the small domes are mostly flank


def test_a_surface_smooth_on_the_pixel_scale_has_no_edges():
    r = _sampled(RoughSurface(correlation_length_um=0.5, size_um=2.0, seed=1), pixels=256, lines=16)
    assert not edge_mask(r).any()
    m = image_metrics(r + 1.0, r + 1.0, r)
    assert m["edge_error_rms_nm"] is None and m["height_error_rms_nm"] == pytest.approx(0.0, abs=1e-9)


def test_edge_mask_of_nan_rows_and_flat_truth():
    truth = np.zeros((4, 20))
    truth[:, 10:] = 5.0
    truth[2:] = np.nan
    mask = edge_mask(truth)
    assert mask[:2].any() and not mask[2:].any()
    assert not edge_mask(np.ones((3, 5))).any()
    assert not edge_mask(np.full((3, 5), np.nan)).any()


@pytest.mark.parametrize("kw, field", [(dict(fraction=0.0), "fraction"), (dict(fraction=1.5), "fraction"),
                                       (dict(widen_px=-1), "widen_px"), (dict(widen_px=1.5), "widen_px")])
def test_edge_mask_refuses_bad_parameters(kw, field):
    with pytest.raises(InputError) as err:
        edge_mask(np.zeros((2, 4)), **kw)
    assert err.value.field == field
    with pytest.raises(InputError):
        edge_mask(np.zeros(4))


# -------------------------------------------------------------------------- metrics
def test_metrics_of_known_errors():
    truth = _sampled(Grating(edge_width_um=0.0), pixels=64, lines=8)
    rng = np.random.default_rng(5)
    e = rng.normal(0.0, 0.7, size=truth.shape)
    e -= e.mean()
    trace = truth + e + 12.0
    retrace = trace + 0.5
    m = image_metrics(trace, retrace, truth)
    assert tuple(m) == METRIC_KEYS
    assert m["height_error_rms_nm"] == pytest.approx(float(np.sqrt(np.mean(e**2))))
    edges = edge_mask(truth)
    assert m["edge_error_rms_nm"] == pytest.approx(float(np.sqrt(np.mean(e[edges] ** 2))))
    assert m["trace_retrace_rms_nm"] == pytest.approx(0.5)
    assert m["trace_retrace_rms_nm"] == trace_retrace_rms(trace, retrace)[0]
    assert m["sharpness_radius"] == sharpness_radius(trace)


def test_metrics_of_a_cancelled_scan_count_the_complete_lines_only():
    truth = _sampled(Step(position_um=0.9), pixels=32, lines=8)
    trace = truth.copy()
    trace[:, 14:18] += 2.0  # an error at the step
    retrace = trace - 1.0
    full = image_metrics(trace[:5], retrace[:5], truth[:5])
    trace[5:] = np.nan
    retrace[5:] = np.nan
    truth_cancelled = truth.copy()
    truth_cancelled[5:] = np.nan
    assert image_metrics(trace, retrace, truth_cancelled) == full
    assert image_metrics(trace, retrace, truth) == full


def test_metrics_of_no_line_and_of_one_line():
    truth = _sampled(Step(), pixels=32, lines=4)
    nan = np.full(truth.shape, np.nan)
    assert image_metrics(nan, nan, truth) == dict.fromkeys(METRIC_KEYS)
    one = image_metrics(truth[:1] + 1.0, truth[:1] + 1.25, truth[:1])
    assert one["height_error_rms_nm"] == pytest.approx(0.0, abs=1e-12)
    assert one["trace_retrace_rms_nm"] == pytest.approx(0.25)
    assert one["sharpness_radius"] is None
    with pytest.raises(InputError):
        image_metrics(truth, truth[:2], truth)


# -------------------------------------------------------------------- step and pitch
@pytest.mark.parametrize("height_nm", [20.0, -8.0, 150.0])
def test_step_height_of_a_step_with_a_ramp_and_noise(height_nm):
    truth = _sampled(Step(step_height_nm=height_nm, edge_width_um=0.1), pixels=256, lines=4)
    rng = np.random.default_rng(3)
    noisy = truth + rng.normal(0.0, 0.2, size=truth.shape) + 40.0
    assert step_height_nm(noisy) == pytest.approx(abs(height_nm), abs=0.1)
    assert step_height_nm(truth[0]) == pytest.approx(abs(height_nm), abs=1e-9)  # a profile


def test_step_height_of_a_grating_with_parachuting_tails():
    """After each down-step the trace lags (an exponential tail over a third of the
    trench): the medians of the levels are not moved."""
    g = Grating(step_height_nm=20.0, edge_width_um=0.0)
    x = (np.arange(512) + 0.5) * (2.0 / 512)
    h = g.height_nm(x, 0.0)
    trace = h.copy()
    down = np.flatnonzero((h[:-1] > 10) & (h[1:] < 10)) + 1
    for i in down:
        n = np.arange(40)
        trace[i:i + 40] = np.maximum(trace[i:i + 40], 20.0 * np.exp(-n / 12.0))
    assert step_height_nm(trace) == pytest.approx(20.0, abs=0.05)
    image = np.vstack([trace, trace, np.full_like(trace, np.nan)])
    assert step_height_nm(image) == pytest.approx(20.0, abs=0.05)


def test_step_height_refuses_flat_or_empty_data():
    with pytest.raises(InputError):
        step_height_nm(np.ones((3, 10)))
    with pytest.raises(InputError):
        step_height_nm(np.full((3, 10), np.nan))
    with pytest.raises(InputError):
        step_height_nm(np.zeros((2, 2, 2)))


@pytest.mark.parametrize("pitch_um, duty, edge_um", [(0.37, 0.5, 0.01), (0.25, 0.3, 0.0), (0.3, 0.6, 0.02),
                                                     (0.123, 0.5, 0.0)])
def test_grating_pitch_within_half_a_percent_sub_pixel(pitch_um, duty, edge_um):
    g = Grating(pitch_um=pitch_um, duty_cycle=duty, edge_width_um=edge_um)
    img = _sampled(g, pixels=256, lines=4)  # 8 nm pixels: the pitch is not a whole number of them
    pixel_um = 2.0 / 256
    est = grating_pitch_um(img, pixel_um)
    assert est == pytest.approx(pitch_um, rel=0.005)
    assert grating_pitch_um(img[0], pixel_um) == pytest.approx(est, rel=1e-9)  # a profile
    assert grating_pitch_um(img, 2 * pixel_um) == pytest.approx(2 * est, rel=1e-12)


def test_grating_pitch_of_two_periods_within_one_and_a_half_percent():
    img = _sampled(Grating(), pixels=128, lines=2)
    assert grating_pitch_um(img, 2.0 / 128) == pytest.approx(1.0, rel=0.015)


def test_grating_pitch_of_a_turned_grating_is_the_period_along_x():
    img = _sampled(Grating(pitch_um=0.25, angle_deg=30.0), pixels=256, lines=16)
    assert grating_pitch_um(img, 2.0 / 256) == pytest.approx(0.25 / math.cos(math.radians(30.0)), rel=0.01)


@pytest.mark.parametrize("data, pixel_um, field", [
    (np.zeros((2, 64)), 0.01, "image"),
    (np.ones((2, 4)), 0.01, "image"),
    (np.full((2, 64), np.nan), 0.01, "image"),
    (np.sin(np.arange(64.0)), 0.0, "pixel_um"),
    (np.sin(np.arange(64.0)), float("nan"), "pixel_um"),
])
def test_grating_pitch_refuses_bad_input(data, pixel_um, field):
    with pytest.raises(InputError) as err:
        grating_pitch_um(data, pixel_um)
    assert err.value.field == field
