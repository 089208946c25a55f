"""Image metrics: Fourier sharpness radius (Appendix B.3, Table 4.5), PSD along the fast
scan axis, and trace-versus-retrace difference (section 4.3.3).

Images are 2-D arrays, rows = scan lines (slow axis), columns = pixels along the fast axis.

Sharpness radius (B.3): the image is taken as 8-bit grey (+1, as ``double(rgb2gray)+1``),
``Z = log(1 + |fftshift(fft2(image))|)`` is thresholded, and the radius is the mean distance
from the centre, in normalized frequency (cycles/pixel, -0.5..0.5 per axis), of the
points at or above the threshold. B.3's threshold (11.9793) was chosen for a 512 x 512
scan; so that one threshold serves other sizes the magnitude is scaled by
512^2 / (rows * cols) (the FFT of a same-content image grows with the pixel count). Pass
``threshold`` to use another level, ``as_gray=False`` to keep the raw values.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from afm_lab.errors import InputError

#: Appendix B.3's threshold on log(1 + |F|) and the scan size it was chosen for (512 lines).
THESIS_THRESHOLD = 11.9793
THESIS_IMAGE_PIXELS = 512 * 512
GRAY_LEVELS = 255.0


def _image(image, name="image") -> np.ndarray:
    z = np.asarray(image, dtype=float)
    if z.ndim != 2 or min(z.shape) < 2 or not np.all(np.isfinite(z)):
        raise InputError(name, z.shape, "a finite 2-D array of at least 2 x 2")
    return z


def to_gray(image: np.ndarray) -> np.ndarray:
    """Rescale to 0..255 (as an 8-bit export would) without rounding; a flat image -> 0."""
    z = _image(image)
    span = float(z.max() - z.min())
    return np.zeros_like(z) if span == 0 else (z - z.min()) * (GRAY_LEVELS / span)


def log_spectrum(image: np.ndarray, as_gray: bool = True) -> np.ndarray:
    """B.3's ``log(1 + |fftshift(fft2(x))|)`` with ``x = gray + 1``, size-normalized to 512^2."""
    z = to_gray(image) if as_gray else _image(image)
    spec = np.abs(np.fft.fftshift(np.fft.fft2(z + 1.0)))
    return np.log1p(spec * (THESIS_IMAGE_PIXELS / z.size))


def normalized_frequency_radius(shape: tuple[int, int]) -> np.ndarray:
    """Distance from the spectrum centre for every pixel of a ``fftshift``ed spectrum, in
    cycles/pixel (B.3's XX, YY = -0.5 : 1/n : 0.5 - 1/n)."""
    fy = -0.5 + np.arange(shape[0]) / shape[0]
    fx = -0.5 + np.arange(shape[1]) / shape[1]
    return np.hypot(fy[:, None], fx[None, :])


def sharpness_radius(image: np.ndarray, threshold: float = THESIS_THRESHOLD, as_gray: bool = True) -> float:
    """Mean normalized-frequency radius of the spectrum points with log magnitude >=
    ``threshold`` (B.3). Larger = more high-frequency content = sharper. Returns 0.0 when
    no point reaches the threshold."""
    z = log_spectrum(image, as_gray=as_gray)
    mask = z >= float(threshold)
    if not mask.any():
        return 0.0
    return float(normalized_frequency_radius(z.shape)[mask].mean())


def psd_fast_axis(image: np.ndarray, pixel_size: float = 1.0, detrend: str = "linear") -> tuple[np.ndarray, np.ndarray]:
    """One-sided power spectral density along the fast axis (rows), averaged over lines.

    ``pixel_size`` in length units per pixel (e.g. nm); returns (spatial frequency in
    cycles per length unit, PSD in value^2 * length unit). Each line is detrended
    (``"linear"`` removes tilt; ``"constant"`` the mean).
    """
    z = _image(image)
    if not (math.isfinite(pixel_size) and pixel_size > 0):
        raise InputError("pixel_size", pixel_size, "> 0")
    freq, pxx = signal.periodogram(z, fs=1.0 / pixel_size, window="hann", detrend=detrend, axis=1)
    return freq, pxx.mean(axis=0)


def trace_retrace_rms(trace: np.ndarray, retrace: np.ndarray, flip_retrace: bool = False,
                      remove_line_offsets: bool = False) -> tuple[float, np.ndarray]:
    """RMS of (trace - retrace): overall and per scan line, in the image's units.

    ``flip_retrace``: the retrace is stored right-to-left (reverse each line first).
    ``remove_line_offsets``: subtract each line's mean difference (ignores a constant
    offset between directions, keeps the shape mismatch).
    """
    t = _image(trace, "trace")
    r = _image(retrace, "retrace")
    if t.shape != r.shape:
        raise InputError("retrace", r.shape, f"the trace's shape {t.shape}")
    if flip_retrace:
        r = r[:, ::-1]
    d = t - r
    if remove_line_offsets:
        d = d - d.mean(axis=1, keepdims=True)
    per_line = np.sqrt(np.mean(d**2, axis=1))
    return float(np.sqrt(np.mean(d**2))), per_line
