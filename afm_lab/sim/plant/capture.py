"""A digitizer window of the virtual AFM, filled by the plant as it integrates.

``PlantStepper`` integrates the cantilever into a ``Capture`` (normalized deflection or
drive), in chunks of ``CAPTURE_CHUNK_S``; ``Capture.convert`` turns what is ready into the
analog volts at the digitizer input (band limit, then noise).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.signal import lfilter

#: Simulated time per digitizer chunk, s: a record is integrated in chunks of this length
#: and the plant lock is handed over between two (about 1.4 ms of compute at 25 MS/s).
CAPTURE_CHUNK_S = 1e-3
#: Samples per numpy / lfilter call when converting (no call holds the GIL for long).
CONVERT_PIECE = 1 << 16
#: Digitizer channels of the virtual AFM.
PHOTODIODE_CHANNEL = "0"
DRIVE_MONITOR_CHANNEL = "1"


@njit("void(float64[::1])", cache=True, nogil=True)
def _fill_zero(out):  # pragma: no cover - compiled
    for i in range(out.size):
        out[i] = 0.0


def _zeros(n: int) -> np.ndarray:
    """``np.zeros(n)`` zeroed without the GIL: a 32 MB ``np.zeros`` served from the heap
    is one memset with the GIL held (5 ms, measured); zeroing it in numpy pieces still
    took the page faults of fresh memory with the GIL held (tens of ms under load)."""
    out = np.empty(n)
    _fill_zero(out)
    return out


class Capture:
    """One digitizer window being filled by the plant: ``n_samples`` at ``sample_rate_hz``
    from ``t0_s`` on ``channel``. ``filled`` samples are ready in ``volts`` (analog volts
    at the digitizer input, before the digitizer's own quantization)."""

    def __init__(self, t0_s: float, sample_rate_hz: float, n_samples: int, channel: str,
                 noise_v: np.ndarray | None, bandwidth_hz: float | None) -> None:
        self.t0_s = float(t0_s)
        self.sample_rate_hz = float(sample_rate_hz)
        self.n_samples = int(n_samples)
        self.channel = channel
        # Only the channel's own quantity is kept (a 1-element array tells the kernel to
        # skip the other one), so a 4 M-sample record costs two arrays, not three.
        monitor = channel == DRIVE_MONITOR_CHANNEL
        self.x_norm = _zeros(1 if monitor else self.n_samples)
        self.drive_norm = _zeros(self.n_samples if monitor else 1)
        self.volts = _zeros(self.n_samples)
        self.computed = 0  # samples integrated
        #: Samples per integration chunk (chunk ends at multiples of it: the cut points
        #: do not depend on which thread integrates or when).
        self.chunk_samples = max(1, int(round(CAPTURE_CHUNK_S * self.sample_rate_hz)))
        self.filled = 0  # samples converted to volts
        self._noise = noise_v
        self._lp = None
        if bandwidth_hz is not None:
            a = math.exp(-2.0 * math.pi * bandwidth_hz / self.sample_rate_hz)
            self._lp = (np.array([1.0 - a]), np.array([1.0, -a]))
        self._zi = None

    @property
    def t_end_s(self) -> float:
        return self.t0_s + self.n_samples / self.sample_rate_hz

    def sample_time_s(self, k: int) -> float:
        return self.t0_s + k / self.sample_rate_hz

    def convert(self, to_volts_x: float, to_volts_drive: float) -> None:
        """Turn newly integrated samples into volts (band limit, then noise), in pieces of
        at most ``CONVERT_PIECE`` samples (the filter state carries over: bit-identical
        to one call)."""
        start, b = self.filled, self.computed
        for a in range(start, b, CONVERT_PIECE):
            self._convert_piece(a, min(a + CONVERT_PIECE, b), to_volts_x, to_volts_drive)
        self.filled = max(self.filled, b)

    def _convert_piece(self, a: int, b: int, to_volts_x: float, to_volts_drive: float) -> None:
        if self.channel == DRIVE_MONITOR_CHANNEL:
            np.multiply(self.drive_norm[a:b], to_volts_drive, out=self.volts[a:b])
            return
        seg = self.x_norm[a:b] * to_volts_x
        if self._lp is not None:
            if self._zi is None:
                self._zi = np.array([seg[0] * -self._lp[1][1]])
            seg, self._zi = lfilter(self._lp[0], self._lp[1], seg, zi=self._zi)
        if self._noise is not None:
            seg = seg + self._noise[a:b]
        self.volts[a:b] = seg

    @property
    def complete(self) -> bool:
        return self.filled >= self.n_samples
