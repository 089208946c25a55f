"""The simulated benchtop DAQ in process (no sockets): channel-list expressions outside
strings and blocks, channel list parsing, power-on / *RST state, the error queue."""

from __future__ import annotations

import pytest

from afm_lab.clock import VirtualClock
from afm_lab.sim.emulators.daq import ERROR_QUEUE_DEPTH, BenchtopDaq, expressions_to_strings, parse_channel_list
from afm_lab.sim.emulators.errors import ScpiError
from afm_lab.sim.plant.virtual_afm import VirtualAFM


@pytest.mark.parametrize("message, expected", [
    (b"MEAS? (@101)", b'MEAS? "(@101)"'),
    (b"SOUR:VOLT 1,(@201);MEAS? (@101)", b'SOUR:VOLT 1,"(@201)";MEAS? "(@101)"'),
    (b"MEAS? '(@101)'", b"MEAS? '(@101)'"),  # already a string: untouched
    (b'X "a(b)" (@1)', b'X "a(b)" "(@1)"'),
    (b"X #15(@1)),(@2)", b'X #15(@1)),"(@2)"'),  # a block's payload is data, never syntax
    (b"X (@101;Y (@2)", b'X (@101;Y "(@2)"'),  # unclosed in its unit: left for the parser
    (b"X ((@1))", b'X ("(@1)")'),
    (b"NO PARENS", b"NO PARENS"),
])
def test_expressions_become_strings_outside_quotes_and_blocks(message, expected):
    assert expressions_to_strings(message) == expected


def test_channel_lists_parse_with_ranges_and_refuse_unknown_channels():
    assert parse_channel_list("(@101)", (101,), "H") == [101]
    assert parse_channel_list("( @ 101 , 101:101 )", (101,), "H") == [101, 101]
    for text, code in [("(@102)", -224), ("(@101:100)", -224), ("(@101:1000)", -224), ("(@)", -104),
                       ("(@1a)", -104), ("(101)", -104), ("(@1:2:3)", -104), ("@101", -104)]:
        with pytest.raises(ScpiError) as err:
            parse_channel_list(text, (101,), "H")
        assert err.value.code == code, text


def test_power_on_keeps_the_plants_z_and_rst_zeroes_it():
    plant = VirtualAFM(clock=VirtualClock())
    plant.set_z_command_v(0.2)
    daq = BenchtopDaq(plant)
    assert plant.z_command_v == 0.2 and daq.output_v[201] == 0.2  # nothing moves at start-up
    assert daq.execute(b"SOUR:VOLT?") == b"+2.000000000000000E-01\n"
    assert daq.execute(b"*RST;SOUR:VOLT?;:ROUT:CHAN:RANG?") == b"+0.000000000000000E+00;+1.000000000000000E+01\n"
    assert plant.z_command_v == 0.0


def test_error_queue_overflows_like_the_other_instruments():
    daq = BenchtopDaq(VirtualAFM(clock=VirtualClock()))
    for _ in range(ERROR_QUEUE_DEPTH + 5):
        daq.execute(b"MEAS? (@999)")  # no such channel
    codes = daq.errors.codes()
    assert len(codes) == ERROR_QUEUE_DEPTH and codes[:-1] == [-224] * (ERROR_QUEUE_DEPTH - 1)
    assert codes[-1] == -350
    assert daq.execute(b"*CLS;SYST:ERR?") == b'0,"No error"\n'
