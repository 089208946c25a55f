"""The request checks every digitizer backend makes before it touches the instrument.

One set for the PXI-5122 (``ni_scope``), the simulated 5122 (``sim_scope``) and the
benchtop oscilloscope (``visa_scope``), parameterized by the instrument's numbers:
vertical range and offset, channel, sample rate and record length, trigger mode and the
fetch window. Each raises ``LimitExceeded`` (``InputError`` for a non-integer sample
index) naming the field, the value and the limit.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence

from afm_lab.errors import InputError, LimitExceeded
from afm_lab.instruments.base import TRIGGER_MODES


def check_vertical(range_vpp: float, offset_v: float, channel: str, ranges_vpp: Sequence[float],
                   channels: Collection[str]) -> tuple[float, float, str]:
    """(range_vpp, offset_v, channel) as floats / str after checking: the range is one of
    ``ranges_vpp`` (V peak-to-peak), |offset| <= half the range, the channel one of
    ``channels``. Raises LimitExceeded naming the field."""
    if str(channel) not in channels:
        raise LimitExceeded("channel", channel, f"one of {tuple(channels)}")
    if range_vpp not in ranges_vpp:
        raise LimitExceeded("range_vpp", range_vpp, f"one of {tuple(ranges_vpp)} Vpp")
    if not (math.isfinite(offset_v) and abs(offset_v) <= range_vpp / 2):
        raise LimitExceeded("offset_v", offset_v, f"|offset_v| <= {range_vpp / 2:g} V (half the range)")
    return float(range_vpp), float(offset_v), str(channel)


def check_horizontal(sample_rate_hz: float, record_samples: int, max_sample_rate_hz: float,
                     max_record_samples: int) -> tuple[float, int]:
    """(sample_rate_hz, record_samples) after checking 0 < rate <= max (Hz) and an
    integer length in [1, max_record_samples]. Raises LimitExceeded naming the field."""
    if not (math.isfinite(sample_rate_hz) and 0 < sample_rate_hz <= max_sample_rate_hz):
        raise LimitExceeded("sample_rate_hz", sample_rate_hz, f"0 < sample_rate_hz <= {max_sample_rate_hz:g} Hz")
    if not (int(record_samples) == record_samples and 1 <= record_samples <= max_record_samples):
        raise LimitExceeded("record_samples", record_samples,
                            f"an integer in [1, {max_record_samples}] (record memory)")
    return float(sample_rate_hz), int(record_samples)


def check_trigger_mode(mode: str) -> str:
    """``mode`` if it is one of ``TRIGGER_MODES``, else LimitExceeded("mode")."""
    if mode not in TRIGGER_MODES:
        raise LimitExceeded("mode", mode, " or ".join(repr(m) for m in TRIGGER_MODES))
    return mode


def check_fetch_window(offset_samples: int, num_samples: int, record_samples: int) -> None:
    """InputError unless both are integers; LimitExceeded unless 0 <= offset, num >= 1
    and offset + num <= ``record_samples`` (the record length)."""
    if int(offset_samples) != offset_samples or int(num_samples) != num_samples:
        raise InputError("offset_samples/num_samples", (offset_samples, num_samples), "integers")
    if offset_samples < 0 or num_samples < 1 or offset_samples + num_samples > record_samples:
        raise LimitExceeded("offset_samples + num_samples", offset_samples + num_samples,
                            f"0 <= offset, num >= 1, offset + num <= {record_samples} (record length)")
