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
    rounded to its 2^bits codes (step range_vpp / 2^bits from the bottom)."""
    lo = offset_v - range_vpp / 2
    hi = offset_v + range_vpp / 2
    out = np.clip(volts, lo, hi)
    if quantize:
        lsb = range_vpp / 2**bits
        out = lo + np.clip(np.round((out - lo) / lsb), 0, 2**bits - 1) * lsb
    return out
