"""Image errors against a known topography (simulated imaging): height error, its RMS
over the edges, and the summary a scan reports beside the thesis's own image metrics
(sharpness radius, trace-retrace RMS; ``analysis.images``; the PSD along the fast axis
is ``analysis.images.psd_fast_axis``); and the two numbers a calibration grating is
known by, estimated from an image or a profile: step height and pitch.

The height a microscope reports has an arbitrary offset (the feedback's working gap),
so errors are taken after removing the mean of (image - truth) over the finite pixels.

Edges are the pixels where the truth changes fast along the fast axis (where the
feedback lags: parachuting after a down-step, overshoot after an up-step): within
``EDGE_WIDEN_PX + 1`` pixels either side the truth changes by more than
``EDGE_FRACTION`` of its peak-to-peak. A vertical step marks its two pixels and
``EDGE_WIDEN_PX`` more each side; a sloped edge is marked over its whole ramp when the
ramp rises by the fraction within the window. So for a grating and a step the mask
holds the edges and their ramps; for particles, their rims (the drop from R to the
base and the steep flanks above it); for a rough surface, where edges are not defined,
the steep places (the surface rises by a tenth of its range within a few pixels),
which may be none for a surface smooth on the pixel scale (then the edge error is
None)."""

from __future__ import annotations

import math

import numpy as np
from scipy import fft as sfft
from scipy import ndimage, signal

from afm_lab.analysis.images import sharpness_radius, trace_retrace_rms
from afm_lab.errors import InputError

#: A change within the window above this fraction of the truth's range is an edge.
EDGE_FRACTION = 0.1
#: Pixels on each side of a jump counted as the edge (the window is 2 x this + 3 wide).
EDGE_WIDEN_PX = 2


def _pair(image, truth, name: str) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(image, dtype=float)
    t = np.asarray(truth, dtype=float)
    if a.ndim != 2 or a.shape != t.shape:
        raise InputError(name, getattr(a, "shape", None), f"a 2-D image of the truth's shape {t.shape}")
    return a, t


def height_error_nm(image_nm, truth_nm) -> np.ndarray:
    """Image minus truth (nm) with the mean offset removed over the pixels where both
    are finite; NaN where either is NaN (lines not scanned). An image with no finite
    pixel (a scan cancelled before its first line) gives all NaN. Raises InputError
    when the image is not 2-D of the truth's shape."""
    a, t = _pair(image_nm, truth_nm, "image")
    d = a - t
    finite = np.isfinite(d)
    if not finite.any():
        return np.full(d.shape, np.nan)
    d[~finite] = np.nan  # inf - inf and the like: not a measurement
    return d - d[finite].mean()


def edge_mask(truth_nm, fraction: float = EDGE_FRACTION, widen_px: int = EDGE_WIDEN_PX) -> np.ndarray:
    """Boolean mask of the edge pixels of a true topography (lines x pixels): pixels
    where the truth changes by more than ``fraction`` of its peak-to-peak within
    ``widen_px + 1`` pixels either side along the fast axis (see the module). NaN pixels
    are never edges; a flat truth has none. Raises InputError for a truth that is not
    2-D, a fraction outside (0, 1] or a negative width."""
    t = np.asarray(truth_nm, dtype=float)
    if t.ndim != 2:
        raise InputError("truth", t.shape, "a 2-D height map")
    if not (math.isfinite(fraction) and 0.0 < fraction <= 1.0):
        raise InputError("fraction", fraction, "0 < fraction <= 1 of the truth's range")
    if not (isinstance(widen_px, (int, np.integer)) and widen_px >= 0):
        raise InputError("widen_px", widen_px, "a whole number of pixels >= 0")
    finite = np.isfinite(t)
    mask = np.zeros(t.shape, dtype=bool)
    if not finite.any() or t.shape[1] < 2:
        return mask
    span = float(t[finite].max() - t[finite].min())
    if span <= 0:
        return mask
    size = 2 * int(widen_px) + 3
    # NaN pixels take no part: -inf never wins a maximum, +inf never a minimum.
    top = ndimage.maximum_filter1d(np.where(finite, t, -np.inf), size, axis=1, mode="nearest")
    low = ndimage.minimum_filter1d(np.where(finite, t, np.inf), size, axis=1, mode="nearest")
    with np.errstate(invalid="ignore"):
        mask = (top - low) > fraction * span
    return mask & finite


def _rms(values: np.ndarray) -> float | None:
    v = values[np.isfinite(values)]
    return float(math.sqrt(np.mean(v**2))) if v.size else None


#: ``image_metrics``'s keys (the errors a scan reports), in order.
METRIC_KEYS = ("height_error_rms_nm", "edge_error_rms_nm", "trace_retrace_rms_nm", "sharpness_radius")


def image_metrics(trace_nm, retrace_nm, truth_nm) -> dict:
    """The errors a scan reports (nm, None when undefined): ``height_error_rms_nm``
    (trace against truth), ``edge_error_rms_nm`` (the same over ``edge_mask``; None
    for a sample without edges), ``trace_retrace_rms_nm`` (``analysis.images.
    trace_retrace_rms``) and ``sharpness_radius`` (Appendix B.3, of the trace; None for
    a single line). Only lines complete in trace, retrace and truth count (a cancelled
    scan's NaN rows are left out); with none, every value is None. Raises InputError
    when the three are not 2-D images of one shape."""
    trace, truth = _pair(trace_nm, truth_nm, "trace")
    retrace, _ = _pair(retrace_nm, truth_nm, "retrace")
    rows = np.all(np.isfinite(trace), axis=1) & np.all(np.isfinite(retrace), axis=1) & np.all(np.isfinite(truth), axis=1)
    if not rows.any():
        return dict.fromkeys(METRIC_KEYS)
    trace, retrace, truth = trace[rows], retrace[rows], truth[rows]
    err = height_error_nm(trace, truth)
    edges = edge_mask(truth)
    if trace.shape[0] >= 2 and trace.shape[1] >= 2:
        trace_retrace: float | None = trace_retrace_rms(trace, retrace)[0]
        sharpness: float | None = sharpness_radius(trace)
    else:  # one line: the same RMS of the difference; no 2-D spectrum
        trace_retrace, sharpness = _rms(trace - retrace), None
    return {
        "height_error_rms_nm": _rms(err),
        "edge_error_rms_nm": _rms(err[edges]) if edges.any() else None,
        "trace_retrace_rms_nm": trace_retrace,
        "sharpness_radius": sharpness,
    }


def _lines(data, name: str) -> np.ndarray:
    """A profile (1-D) or an image (2-D) as finite lines (rows with a NaN dropped)."""
    a = np.asarray(data, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2:
        raise InputError(name, a.shape, "a profile (1-D) or an image (2-D)")
    return a[np.all(np.isfinite(a), axis=1)]


def step_height_nm(profile_or_image) -> float:
    """Height of a two-level topography (a step, a grating; nm, in the data's unit):
    the median of the upper level minus the median of the lower, the levels split at
    the iterated midpoint of their means (isodata). Medians keep ramps, overshoot and
    parachuting tails (fewer than half of a level's pixels) out of the estimate. Lines
    with a NaN are left out. Raises InputError when no finite line or no two levels
    remain."""
    v = _lines(profile_or_image, "profile").ravel()
    if v.size < 2:
        raise InputError("profile", v.size, "at least 2 finite heights")
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        raise InputError("profile", "flat", "two height levels")
    split = 0.5 * (lo + hi)
    for _ in range(100):
        upper = v >= split
        new = 0.5 * (float(v[upper].mean()) + float(v[~upper].mean()))
        if new == split:
            break
        split = new
    upper = v >= split
    return float(np.median(v[upper]) - np.median(v[~upper]))


#: Zero padding of the pitch spectrum (points per spectrum bin) before the peak is refined.
PITCH_PADDING = 16
#: Fewest periods along a line for a pitch estimate.
PITCH_MIN_PERIODS = 2.0


def grating_pitch_um(image_or_profile, pixel_um: float) -> float:
    """Dominant period along the fast axis (um, in ``pixel_um``'s unit): the peak of the
    Hann-windowed power spectrum of the lines (each with its weighted mean removed),
    averaged over the lines, zero-padded ``PITCH_PADDING`` times and refined by a
    parabola through the peak (sub-pixel; within 0.5 % for six or more periods of a
    sampled grating). Only periods giving at least ``PITCH_MIN_PERIODS`` per line are
    searched. Lines with a NaN are left out. Raises InputError for a pixel size that is
    not > 0, no finite line of at least 8 pixels, or no periodic content."""
    if not (isinstance(pixel_um, (int, float, np.floating)) and math.isfinite(pixel_um) and pixel_um > 0):
        raise InputError("pixel_um", pixel_um, "a pixel size > 0")
    lines = _lines(image_or_profile, "image")
    if lines.shape[0] == 0 or lines.shape[1] < 8:
        raise InputError("image", np.shape(image_or_profile), "at least one finite line of 8 pixels or more")
    n = lines.shape[1]
    w = signal.windows.hann(n, sym=False)
    x = lines - ((lines @ w) / w.sum())[:, None]
    x *= w
    nfft = sfft.next_fast_len(PITCH_PADDING * n)
    power = np.zeros(nfft // 2 + 1)
    for i in range(0, x.shape[0], 64):  # bounded memory for large images
        power += np.sum(np.abs(sfft.rfft(x[i:i + 64], n=nfft, axis=1)) ** 2, axis=0)
    cycles = np.arange(power.size) * (n / nfft)  # cycles per line
    search = cycles >= PITCH_MIN_PERIODS
    if not search.any() or power[search].max() <= 0:
        raise InputError("image", "no periodic content", f"a period repeating >= {PITCH_MIN_PERIODS:g} times per line")
    k = int(np.flatnonzero(search)[np.argmax(power[search])])
    shift = 0.0
    if 0 < k < power.size - 1:
        a, b, c = np.log(power[k - 1:k + 2] + 1e-300)
        den = a - 2 * b + c
        if den < 0:
            shift = 0.5 * (a - c) / den
    cycles_per_line = (k + shift) * (n / nfft)
    return float(n * pixel_um / cycles_per_line)
