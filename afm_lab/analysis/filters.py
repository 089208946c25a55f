"""Zero-phase band-pass filtering of digitizer records (thesis section 4.3.1, Appendix B.1).

The thesis designed an IIR Butterworth band-pass around the tapping frequency in MATLAB's
fdatool and ran it forward and backward (``lsim`` then ``lsim`` on the reversed output),
which cancels the phase. Here the same is done with second-order sections and
``scipy.signal.sosfiltfilt`` (numerically safe at 25 MS/s where the band is a tiny
fraction of Nyquist).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from afm_lab.analysis.checks import check_below_nyquist, check_sample_rate, check_signal
from afm_lab.errors import InputError

#: Default band-pass order (per side of the band-pass prototype) and relative bandwidth.
DEFAULT_ORDER = 2
#: Bandwidth as a fraction of the centre frequency (+-10 %: passes the amplitude envelope
#: of a Z step, rejects the second harmonic and low-frequency drift).
DEFAULT_RELATIVE_BANDWIDTH = 0.2


def bandwidth_or_default(center_hz: float, bandwidth_hz: float | None) -> float:
    """``bandwidth_hz`` (Hz), or ``DEFAULT_RELATIVE_BANDWIDTH * center_hz`` when None."""
    return DEFAULT_RELATIVE_BANDWIDTH * center_hz if bandwidth_hz is None else float(bandwidth_hz)


def bandpass_sos(center_hz: float, sample_rate_hz: float, bandwidth_hz: float | None = None,
                 order: int = DEFAULT_ORDER) -> np.ndarray:
    """Butterworth band-pass as second-order sections.

    ``center_hz`` (geometric centre) and ``bandwidth_hz`` (between the -3 dB edges; default
    ``DEFAULT_RELATIVE_BANDWIDTH * center_hz``) in Hz; ``order`` is the prototype order
    (the band-pass has 2*order poles). Raises InputError if the band does not fit below
    the Nyquist frequency.
    """
    fs = float(sample_rate_hz)
    check_sample_rate(fs, sample_rate_hz)
    check_below_nyquist("center_hz", center_hz, center_hz, fs)
    bw = bandwidth_or_default(center_hz, bandwidth_hz)
    if not (math.isfinite(bw) and bw > 0):
        raise InputError("bandwidth_hz", bandwidth_hz, "> 0")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 1 <= order <= 10:
        raise InputError("order", order, "an integer 1..10")
    # Edges placed so that their geometric mean is the centre and their difference is bw.
    half = bw / 2.0
    low = math.sqrt(center_hz**2 + half**2) - half
    high = low + bw
    if high >= fs / 2:
        raise InputError("bandwidth_hz", bw, f"upper band edge {high:g} Hz below Nyquist {fs / 2:g} Hz")
    return signal.butter(int(order), [low, high], btype="bandpass", output="sos", fs=fs)


def bandpass(volts: np.ndarray, sample_rate_hz: float, center_hz: float, bandwidth_hz: float | None = None,
             order: int = DEFAULT_ORDER) -> np.ndarray:
    """Zero-phase band-pass of a 1-D signal (forward-backward, so the order doubles and the
    phase is zero). Units follow the input; returns float64 of the same length."""
    x = check_signal(volts)
    sos = bandpass_sos(center_hz, sample_rate_hz, bandwidth_hz, order)
    # Pad about 3 settling times of the narrow filter, capped by the record length.
    padlen = int(min(x.size - 1, 3 * sample_rate_hz / max(bandwidth_or_default(center_hz, bandwidth_hz), 1e-9)))
    return signal.sosfiltfilt(sos, x, padlen=max(padlen, 0))


def magnitude_response(sos: np.ndarray, freq_hz: np.ndarray, sample_rate_hz: float) -> np.ndarray:
    """|H(f)| of the one-pass filter at ``freq_hz`` (the forward-backward filter is |H|^2)."""
    _, h = signal.sosfreqz(sos, worN=np.asarray(freq_hz, dtype=float), fs=sample_rate_hz)
    return np.abs(h)
