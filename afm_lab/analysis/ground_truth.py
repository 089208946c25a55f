"""Image errors against a known topography (simulated imaging): height error, its RMS
over the edges, and the summary a scan reports beside the thesis's own image metrics
(sharpness radius, trace-retrace RMS; ``analysis.images``).

The height a microscope reports has an arbitrary offset (the feedback's working gap),
so errors are taken after removing the mean of (image - truth) over the finite pixels.
Edges are the pixels where the truth changes fast: a neighbour along the fast axis
differs by more than ``EDGE_FRACTION`` of the truth's peak-to-peak, widened by
``EDGE_WIDEN_PX`` pixels each side (where parachuting and overshoot show)."""

from __future__ import annotations

import math

import numpy as np

from afm_lab.analysis.images import sharpness_radius, trace_retrace_rms
from afm_lab.errors import InputError

#: A jump between neighbouring pixels above this fraction of the truth's range is an edge.
EDGE_FRACTION = 0.1
#: Pixels on each side of an edge counted as the edge.
EDGE_WIDEN_PX = 2


def _pair(image, truth, name: str) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(image, dtype=float)
    t = np.asarray(truth, dtype=float)
    if a.ndim != 2 or a.shape != t.shape:
        raise InputError(name, getattr(a, "shape", None), f"a 2-D image of the truth's shape {t.shape}")
    return a, t


def height_error_nm(image_nm, truth_nm) -> np.ndarray:
    """Image minus truth with the mean offset removed (NaN where either is NaN)."""
    a, t = _pair(image_nm, truth_nm, "image")
    d = a - t
    finite = np.isfinite(d)
    if not finite.any():
        raise InputError("image", "no finite pixels", "at least one scanned pixel")
    return d - d[finite].mean()


def edge_mask(truth_nm, fraction: float = EDGE_FRACTION, widen_px: int = EDGE_WIDEN_PX) -> np.ndarray:
    """Boolean mask of the edge pixels of a true topography (see the module)."""
    t = np.asarray(truth_nm, dtype=float)
    if t.ndim != 2:
        raise InputError("truth", t.shape, "a 2-D height map")
    finite = t[np.isfinite(t)]
    span = float(finite.max() - finite.min()) if finite.size else 0.0
    mask = np.zeros(t.shape, dtype=bool)
    if span <= 0 or t.shape[1] < 2:
        return mask
    jump = np.abs(np.diff(t, axis=1)) > fraction * span
    mask[:, 1:] |= jump
    mask[:, :-1] |= jump
    for _ in range(int(widen_px)):
        grown = mask.copy()
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        mask = grown
    return mask


def _rms(values: np.ndarray) -> float | None:
    v = values[np.isfinite(values)]
    return float(math.sqrt(np.mean(v**2))) if v.size else None


def image_metrics(trace_nm, retrace_nm, truth_nm) -> dict:
    """The errors a scan reports (nm, None when undefined): ``height_error_rms_nm``
    (trace against truth), ``edge_error_rms_nm`` (the same over ``edge_mask``; None
    for a sample without edges), ``trace_retrace_rms_nm`` and ``sharpness_radius``
    (Appendix B.3, of the trace). Rows that are NaN (lines not scanned) are left out."""
    trace, truth = _pair(trace_nm, truth_nm, "trace")
    retrace, _ = _pair(retrace_nm, truth_nm, "retrace")
    rows = np.all(np.isfinite(trace), axis=1) & np.all(np.isfinite(retrace), axis=1)
    if not rows.any():
        raise InputError("trace", "no complete line", "at least one scanned line")
    trace, retrace, truth = trace[rows], retrace[rows], truth[rows]
    err = height_error_nm(trace, truth)
    edges = edge_mask(truth)
    return {
        "height_error_rms_nm": _rms(err),
        "edge_error_rms_nm": _rms(err[edges]) if edges.any() else None,
        "trace_retrace_rms_nm": trace_retrace_rms(trace, retrace)[0],
        "sharpness_radius": sharpness_radius(trace),
    }
