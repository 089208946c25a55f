"""``AnalogIO``: limits refused before anything is sent, ``output_v`` reads back what
was written, the error input reads within its range."""

from __future__ import annotations

import math

import pytest

from afm_lab.errors import LimitExceeded
from afm_lab.instruments import selfcheck
from afm_lab.instruments.base import AnalogIO

Z_V = 1.25


def _lsb_v(daq, channel) -> float:
    """One code of a 12-bit converter over the output range (the coarsest DAQ of the
    registry): read-back and written value agree within it."""
    lo, hi = daq.output_range_v(channel)
    return (hi - lo) / 2 ** 12


def test_the_daq_implements_the_protocol_and_answers_its_limits(bench):
    assert isinstance(bench.rig.daq, AnalogIO)
    check = selfcheck.check_daq_limits(bench.rig)
    assert check.ok, check.detail


def test_output_v_reads_back_what_was_written(bench):
    daq, ch = bench.rig.daq, bench.rig.z_channel
    for value_v in (Z_V, -2.5, 0.0):
        daq.write(ch, value_v)
        assert daq.output_v(ch) == pytest.approx(value_v, abs=_lsb_v(daq, ch))
        assert bench.rig.z_output_v() == daq.output_v(ch)


def test_a_write_beyond_the_range_is_refused_before_anything_is_sent(bench):
    daq, ch = bench.rig.daq, bench.rig.z_channel
    daq.write(ch, Z_V)
    before, sent = daq.output_v(ch), bench.sent()
    lo, hi = daq.output_range_v(ch)
    for value_v in (hi + 0.5, lo - 0.5, 10 * hi, math.nan, math.inf):
        with pytest.raises(LimitExceeded):
            daq.write(ch, value_v)
    with pytest.raises(LimitExceeded):
        daq.write("no such output", 0.0)
    assert bench.sent() == sent
    assert daq.output_v(ch) == before
    check = selfcheck.check_daq_range_limit(bench.rig)
    assert check.ok, check.detail
    assert daq.output_v(ch) == before


def test_the_error_input_reads_within_its_range(bench):
    check = selfcheck.check_daq_input(bench.rig)
    assert check.ok, check.detail
    with pytest.raises(LimitExceeded):
        bench.rig.daq.read("no such input")


def test_the_z_read_back_of_rig_check_passes_and_does_not_move_z(bench):
    bench.rig.daq.write(bench.rig.z_channel, Z_V)
    before = bench.rig.z_output_v()
    check = selfcheck.check_z_readback(bench.rig)
    assert check.ok, check.detail
    assert bench.rig.z_output_v() == before
