"""Converter quantization of the simulated instruments, one rule per converter kind.

Two conventions, as the instruments differ:

* ``quantize_v``: a DAQ converter whose end codes are the range ends (codes 0 ..
  2^bits - 1 span [lo, hi] exactly, step (hi - lo) / (2^bits - 1)); the simulated
  PXI-6221 and the benchtop SCPI DAQ, both directions.
* ``digitize_v``: a digitizer's vertical range (offset +/- range/2) cut into 2^bits
  steps of range / 2^bits from the bottom (the top code is one step below the top);
  the simulated PXI-5122 and the SCPI oscilloscope.
"""

from __future__ import annotations

import numpy as np

#: Samples per numpy call in ``digitize_v``: one call over a whole 4 M-sample record holds
#: the GIL for 100+ ms (measured), a piece of this size for well under 1 ms, so the Z loop
#: and the GUI keep running while a record is digitized.
DIGITIZE_PIECE = 1 << 16


def quantize_v(value_v: float, lo_v: float, hi_v: float, bits: int) -> float:
    """Nearest code of a ``bits`` converter spanning [lo_v, hi_v] (codes 0 .. 2^bits - 1),
    volts; values outside are clipped to the end codes."""
    codes = 2**bits - 1
    step = (hi_v - lo_v) / codes
    code = min(max(round((value_v - lo_v) / step), 0), codes)
    return lo_v + code * step


def digitize_v(volts, offset_v: float, range_vpp: float, bits: int, quantize: bool = True) -> np.ndarray:
    """Samples (V) as a digitizer with vertical range ``range_vpp`` (peak-to-peak)
    centred on ``offset_v`` returns them: clipped to the range and, when ``quantize``,
    rounded to its 2^bits codes (step range_vpp / 2^bits from the bottom).

    A long 1-D array is done in pieces of ``DIGITIZE_PIECE`` samples (the same
    element-wise expressions, so the result is bit-identical to one call)."""
    lo = offset_v - range_vpp / 2
    hi = offset_v + range_vpp / 2
    src = np.asarray(volts)
    if src.ndim != 1 or src.shape[0] <= DIGITIZE_PIECE:
        return _digitize_piece(src, lo, hi, range_vpp, bits, quantize)
    first = _digitize_piece(src[:DIGITIZE_PIECE], lo, hi, range_vpp, bits, quantize)
    out = np.empty(src.shape, dtype=first.dtype)
    out[:DIGITIZE_PIECE] = first
    for a in range(DIGITIZE_PIECE, src.shape[0], DIGITIZE_PIECE):
        out[a:a + DIGITIZE_PIECE] = _digitize_piece(src[a:a + DIGITIZE_PIECE], lo, hi, range_vpp, bits, quantize)
    return out


def _digitize_piece(volts, lo: float, hi: float, range_vpp: float, bits: int, quantize: bool) -> np.ndarray:
    out = np.clip(volts, lo, hi)
    if quantize:
        lsb = range_vpp / 2**bits
        out = lo + np.clip(np.round((out - lo) / lsb), 0, 2**bits - 1) * lsb
    return out
