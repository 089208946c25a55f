"""The X-Y raster: trace and retrace of every line, ticks binned into pixels, the
true topography beside the images.

Geometry: a square of ``size_um``; line ``i`` lies at y = (i + 0.5) size / lines; a
line takes ``1 / line_rate_hz``: the trace moves x from 0 to ``size_um`` at constant
speed in the first half, the retrace back in the second. The feedback ticks every
``model.tick_s``; a pixel's value is the mean over the ticks inside it (and so is the
truth: the mean true height under those ticks). Retrace images are stored in the
trace's x order (flipped back), so trace and retrace compare pixel by pixel. Heights
are Z minus the engage gap over the base plane, so a perfect tracker shows the truth.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from afm_lab.config.limits import LAB
from afm_lab.errors import InputError
from afm_lab.sim.imaging.samples import Sample
from afm_lab.sim.imaging.settings import MODELS, ScanEntries, check_scan
from afm_lab.sim.physics.params import THESIS_MODEL, CantileverModel

#: The images of a scan, by name (each trace and retrace): what they hold and their unit.
CHANNELS = {
    "height": "nm",  # Z minus the engage gap: the measured topography
    "error": "nm",  # amplitude minus setpoint (the amplitude-error image)
    "phase": "deg",  # phase of the first harmonic behind the drive
}


@dataclass
class ImageResult:
    """A scan's images (lines x pixels, row i = line i, column j = pixel j along x).

    ``images[f"{channel}_{direction}"]`` for channel in CHANNELS and direction in
    ("trace", "retrace"); ``truth_nm`` the true height at the same pixels (trace
    order). ``complete`` is False when the scan was cancelled; then only the first
    ``lines_done`` rows are filled (the rest NaN)."""

    entries: ScanEntries
    sample: dict
    x_um: np.ndarray
    y_um: np.ndarray
    truth_nm: np.ndarray
    images: dict[str, np.ndarray]
    lines_done: int
    complete: bool
    elapsed_s: float
    model: str
    tick_s: float
    free_amplitude_nm: float
    setpoint_nm: float
    extra: dict = field(default_factory=dict)

    def image(self, channel: str, direction: str = "trace") -> np.ndarray:
        """One image; KeyError for an unknown channel or direction."""
        return self.images[f"{channel}_{direction}"]


def ticks_per_half_line(entries: ScanEntries, tick_s: float) -> int:
    """Feedback ticks in one trace (or retrace): at least one per pixel."""
    n = int(round(0.5 / entries.line_rate_hz / tick_s))
    return max(n, entries.pixels)


def _tick_positions(entries: ScanEntries, n_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """x (um) at each trace tick and the pixel each falls in."""
    x = (np.arange(n_ticks) + 0.5) * (entries.size_um / n_ticks)
    pix = np.minimum((x / entries.size_um * entries.pixels).astype(np.int64), entries.pixels - 1)
    return x, pix


def _bin(values: np.ndarray, pix: np.ndarray, counts: np.ndarray) -> np.ndarray:
    return np.bincount(pix, weights=values, minlength=counts.size) / counts


def make_model(entries: ScanEntries, cantilever: CantileverModel = THESIS_MODEL,
               resonance_hz: float = LAB.resonance_hz, second_modulus_gpa: float | None = None):
    """The plant model ``entries.model`` names, ready to engage (``models`` for the
    contract): ``"envelope"`` (``models_envelope.EnvelopeModel``) or ``"full"``
    (``models_full.FullModel``, imported only when asked for). ``second_modulus_gpa``:
    the sample modulus of material 1 (None: one material). Raises InputError for an
    unknown model or bad entries."""
    if entries.model == "envelope":
        from afm_lab.sim.imaging.models_envelope import EnvelopeModel

        return EnvelopeModel(entries, cantilever, resonance_hz, second_modulus_gpa)
    if entries.model == "full":
        # Lazy: the full model's kernels compile only for a full-model scan.
        from afm_lab.sim.imaging.models_full import FullModel

        return FullModel(entries, cantilever, resonance_hz, second_modulus_gpa)
    raise InputError("model", entries.model, f"one of {MODELS}")


def scan_image(sample: Sample, entries: ScanEntries, *, cantilever: CantileverModel = THESIS_MODEL,
               resonance_hz: float = LAB.resonance_hz,
               on_line: Callable[[int, ImageResult], None] | None = None,
               cancelled: Callable[[], bool] | None = None) -> ImageResult:
    """Raster-scan ``sample`` with the feedback and plant model of ``entries``.

    ``on_line(i, result)`` is called after each line (trace and retrace) with the
    result so far; ``cancelled()`` is asked before each line and ends the scan early
    (``complete=False``). Raises InputError for bad entries (before any work)."""
    check_scan(entries)
    sample_check = getattr(sample, "check_scan", None)  # a sample that must lie inside the scan (a step)
    if sample_check is not None:
        sample_check(entries.size_um)
    if resonance_hz <= 0 or not math.isfinite(resonance_hz):
        raise InputError("resonance_hz", resonance_hz, "a finite frequency > 0")
    t0 = time.perf_counter()
    model = make_model(entries, cantilever, resonance_hz, sample.second_modulus_gpa)
    n_ticks = ticks_per_half_line(entries, model.tick_s)
    x_ticks, pix = _tick_positions(entries, n_ticks)
    counts = np.bincount(pix, minlength=entries.pixels).astype(float)
    x_um = (np.arange(entries.pixels) + 0.5) * (entries.size_um / entries.pixels)
    y_um = (np.arange(entries.lines) + 0.5) * (entries.size_um / entries.lines)
    shape = (entries.lines, entries.pixels)
    images = {f"{c}_{d}": np.full(shape, np.nan) for c in CHANNELS for d in ("trace", "retrace")}
    truth = np.full(shape, np.nan)
    result = ImageResult(entries=entries, sample=sample.as_dict(), x_um=x_um, y_um=y_um, truth_nm=truth,
                         images=images, lines_done=0, complete=False, elapsed_s=0.0, model=model.name,
                         tick_s=model.tick_s, free_amplitude_nm=model.free_amplitude_nm,
                         setpoint_nm=model.setpoint_nm)
    h_first = sample.height_nm(x_ticks[:1], float(y_um[0]))
    state = model.engage(float(h_first[0]), int(sample.material(x_ticks[:1], float(y_um[0]))[0]))
    gap0 = state["gap0_nm"] if isinstance(state, dict) else state.gap0_nm
    for i, y in enumerate(y_um):
        if cancelled is not None and cancelled():
            break
        h = sample.height_nm(x_ticks, float(y))
        m = sample.material(x_ticks, float(y)).astype(np.int8)
        truth[i] = _bin(h, pix, counts)
        path_h = np.concatenate([h, h[::-1]])
        path_m = np.concatenate([m, m[::-1]])
        z, amp, phase = model.run_path(path_h, path_m, state)
        for d, sl in (("trace", slice(0, n_ticks)), ("retrace", slice(n_ticks, None))):
            zz, aa, pp = z[sl], amp[sl], phase[sl]
            if d == "retrace":
                zz, aa, pp = zz[::-1], aa[::-1], pp[::-1]
            images[f"height_{d}"][i] = _bin(zz - gap0, pix, counts)
            images[f"error_{d}"][i] = _bin(aa - model.setpoint_nm, pix, counts)
            images[f"phase_{d}"][i] = _bin(pp, pix, counts)
        result.lines_done = i + 1
        result.elapsed_s = time.perf_counter() - t0
        if on_line is not None:
            on_line(i, result)
    extra = getattr(model, "extra", None)
    if callable(extra):
        result.extra.update(extra(state))
    result.complete = result.lines_done == entries.lines
    result.elapsed_s = time.perf_counter() - t0
    return result
