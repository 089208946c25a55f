"""Numbers as operators type them: one parser (``afm_lab.parsing.parse_number``) for the GUI
entries, the parameter descriptions and the CLI options; step nudges; steps in the
descriptions."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from afm_lab.cli.main import main
from afm_lab.config.params import Param, description, param
from afm_lab.errors import InputError
from afm_lab.parsing import SI_PREFIXES, format_si, nudge_text, parse_float_list, parse_number, split_unit

HYP = settings(max_examples=300, deadline=None, derandomize=True, database=None,
               suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("text, unit, value", [
    ("294.9k", "Hz", 294900.0),
    ("294.9 kHz", "Hz", 294900.0),
    ("294.9kHz", "Hz", 294900.0),
    ("294.9e3", "Hz", 294900.0),
    ("294900", "Hz", 294900.0),
    ("25M", "S/s", 25e6),
    ("25 MS/s", "S/s", 25e6),
    ("0.75 nm", "nm", 0.75),
    ("750 pm", "nm", 0.75),
    ("0.75 nm", "m", 0.75e-9),
    ("1u", "nm", 1000.0),  # a bare prefix applies to the field's unit without its own prefix
    ("5 m", "nm", 5e9),  # a unit wins over the bare-prefix reading
    ("-1.5", "", -1.5),
    ("-1e9", "", -1e9),
    ("+2", "", 2.0),
    (".5", "V", 0.5),
    ("2 mV", "V", 0.002),
    ("2 V", "mV", 2000.0),
    ("1.2e-3", "V", 1.2e-3),
    ("5 u", "", 5e-6),
    ("5 µ", "", 5e-6),
    ("5 μ", "", 5e-6),
    ("5 µV", "V", 5e-6),
    ("10 %", "%", 10.0),
    ("100k", "samples", 100000.0),
    ("100k samples", "samples", 100000.0),
    ("50 mV/V", "V/V", 0.05),
    ("3 V/(V s)", "V/(V s)", 3.0),
    ("3 V/(Vs)", "V/(V s)", 3.0),
    ("0.1k", "", 100.0),  # the decimal text is scaled exactly
    ("  7  ", "", 7.0),
])
def test_entries_operators_type_parse(text, unit, value):
    assert parse_number(text, "f", unit) == value


@pytest.mark.parametrize("text, unit, expect", [
    ("5 Hz", "V", "a value in V"),
    ("0.75 nm", "V", "a value in V"),
    ("25 MHz", "S/s", "a value in S/s"),
    ("5 V", "", "a plain number"),
    ("10 %", "", "a plain number"),
    ("3 K", "Hz", "a value in Hz"),  # kilo is a small k
    ("inf", "", "a finite number"),
    ("-inf", "Hz", "a finite number"),
    ("nan", "V", "a finite number"),
    ("1e999", "", "a finite number"),
    ("", "Hz", "a number"),
    ("   ", "", "a number"),
    ("abc", "", "a number"),
    ("1..2", "", "a number"),
    ("1,5", "", "a number"),
    ("k", "Hz", "a number"),
])
def test_bad_entries_are_refused_in_one_line_naming_field_value_and_unit(text, unit, expect):
    with pytest.raises(InputError) as info:
        parse_number(text, "drive_v", unit)
    err = info.value
    assert err.field == "drive_v" and err.value == text and expect in err.limit
    assert "\n" not in str(err) and str(err).startswith("drive_v=")


def test_a_field_unit_splits_into_prefix_and_unit():
    assert split_unit("nm") == (-9, "m")
    assert split_unit("mV") == (-3, "V")
    assert split_unit("Hz") == (0, "Hz")
    assert split_unit("samples") == (0, "samples")
    assert split_unit("nm/V") == (-9, "m/V")
    assert split_unit("") == (0, "")
    assert split_unit("m") == (0, "m")


@HYP
@given(st.floats(allow_nan=False, allow_infinity=False),
       st.sampled_from(["", "Hz", "V", "nm", "mV", "S/s", "samples", "%", "nm/V", "V/(V s)", "x A0"]))
def test_format_si_then_parse_gives_the_float_back(value, unit):
    text = format_si(value, unit)
    assert parse_number(text, "f", unit) == value


@HYP
@given(st.floats(allow_nan=False, allow_infinity=False))
def test_a_float_written_plainly_parses_back(value):
    assert parse_number(repr(value), "f") == value
    assert parse_number(f"{value:.17g}", "f", "Hz") == value


@pytest.mark.parametrize("prefix", sorted(SI_PREFIXES))
@pytest.mark.parametrize("unit", ["Hz", "V", "", "S/s"])
def test_the_prefix_table_round_trips(prefix, unit):
    exp = SI_PREFIXES[prefix]
    assert parse_number(f"1{prefix}{unit}", "f", unit) == float(f"1e{exp}")
    assert parse_number(f"1 {prefix}", "f", unit) == float(f"1e{exp}")
    text = format_si(float(f"1e{exp}"), unit)
    assert parse_number(text, "f", unit) == float(f"1e{exp}")
    shown = {"µ": "u", "μ": "u"}.get(prefix, prefix)
    assert text.replace(" ", "") == f"1{shown}{unit}"


def test_nudges_keep_the_way_the_entry_was_written_and_clamp():
    assert nudge_text("294.9k", 1, "f", "Hz") == ("295.0k", 295000.0)  # the last digit typed
    assert nudge_text("294.9 kHz", 1, "f", "Hz", step=10.0) == ("294.91 kHz", 294910.0)
    assert nudge_text("294900", -10, "f", "Hz", step=10.0) == ("294800", 294800.0)
    assert nudge_text("0.025", -1, "f", "V", step=0.001) == ("0.024", 0.024)
    assert nudge_text("25 mV", 1, "f", "V", step=0.001) == ("26 mV", 0.026)
    assert nudge_text("0.001", -3, "f", "V", step=0.001, minimum=0.0) == ("0.0", 0.0)
    assert nudge_text("0.99", 5, "f", "", step=0.01, maximum=1.0) == ("1.0", 1.0)
    assert nudge_text("-0.1", -1, "f", "", step=0.1) == ("-0.2", -0.2)
    with pytest.raises(InputError):
        nudge_text("abc", 1, "f")


def test_lists_take_prefixes_when_their_unit_is_given():
    assert parse_float_list("1k, 2.5k", "B_values", "") == [1000.0, 2500.0]
    assert parse_float_list("1, 2", "B_values") == [1.0, 2.0]
    with pytest.raises(InputError, match="B_values"):
        parse_float_list("1, inf", "B_values", "")


def test_param_parse_reads_si_entries_in_the_field_unit():
    from afm_lab.drive.entries import DriveEntries

    freq = description(DriveEntries, "freq_hz")
    assert freq.parse("294.9 kHz") == 294900.0 and freq.parse("294.9k") == 294900.0
    assert description(DriveEntries, "drive_v").parse("25 mV") == 0.025
    assert description(DriveEntries, "n_samples").parse("100k") == 100000
    assert description(DriveEntries, "K_nm").parse("750 pm") == 0.75
    with pytest.raises(InputError) as info:
        description(DriveEntries, "drive_v").parse("5 Hz")
    assert info.value.field == "drive_v" and "a value in V" in info.value.limit
    with pytest.raises(InputError, match="a value in samples"):
        description(DriveEntries, "n_samples").parse("1.5k5")
    with pytest.raises(InputError, match="whole number"):
        description(DriveEntries, "n_samples").parse("1.0005k")
    opt = Param(default=None, unit="V/V", label="kp", help="", kind="float", name="kp", optional=True)
    assert opt.parse("") is None and opt.parse("50 mV/V") == 0.05
    with pytest.raises(InputError, match=r"\(or empty\)"):
        opt.parse("x")


def test_steps_are_described_for_the_values_an_operator_nudges():
    from afm_lab.config.limits import STEPS
    from afm_lab.drive.entries import DriveEntries
    from afm_lab.experiments.approach import ApproachParams
    from afm_lab.zcontrol.settings import ZLoopSettings

    assert description(DriveEntries, "freq_hz").step == STEPS.freq_step_hz
    assert description(DriveEntries, "drive_v").step == STEPS.drive_step_v
    assert description(DriveEntries, "B").step == STEPS.b_step
    assert description(ApproachParams, "setpoint_fraction").step == STEPS.setpoint_step
    for cls in (ZLoopSettings, ApproachParams):
        assert description(cls, "kp").step == STEPS.gain_step and description(cls, "ki").step == STEPS.gain_step
    assert description(ZLoopSettings, "reference_v").step == STEPS.reference_step_v
    assert description(DriveEntries, "gamma").step is None  # nudges its last digit
    for bad in (0.0, -1.0, math.inf, "1"):
        with pytest.raises(TypeError, match="step"):
            param(1.0, unit="", label="x", help="x", step=bad)


def test_b_description_states_its_limit():
    from afm_lab.drive.entries import DriveEntries

    text = description(DriveEntries, "B").help_text()
    assert "limit/A - 1" in text and "output limit" in text


def _design_json(capsys, argv) -> dict:
    assert main(argv + ["--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_cli_options_take_si_entries(capsys):
    base = ["drive", "design", "--drive-v", "25m", "--samples", "100k", "--fs", "10M"]
    plain = _design_json(capsys, ["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025",
                                  "--samples", "100000", "--fs", "1e7"])
    assert _design_json(capsys, base + ["--freq-hz", "294.9k"]) == plain
    assert _design_json(capsys, base + ["--freq-hz", "294.9 kHz"]) == plain
    assert _design_json(capsys, base[:6] + ["--fs", "10 MS/s", "--freq-hz", "294.9kHz"]) == plain
    assert plain["freq_hz"] == 294900.0 and plain["samples"] == 100000


@pytest.mark.parametrize("argv, field, limit", [
    (["--B", "-1e9"], "B", "-399 <= B <= 399"),  # a negative exponent is a value, not an option
    (["--B", "-1.5k"], "B", "-399 <= B <= 399"),  # and so is a negative number with a prefix
    (["--freq-hz", "294.9 kV"], "freq_hz", "a value in Hz"),
    (["--freq-hz", "inf"], "freq_hz", "a finite number"),
])
def test_cli_refuses_bad_or_out_of_range_si_entries_in_one_line(capsys, argv, field, limit):
    base = ["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025", "--samples", "100000", "--fs", "1e7"]
    assert main(base + argv + ["--json"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1
    assert lines[0].startswith(f"afm-lab: error: {field}=") and limit in lines[0], lines[0]


def test_minus_zero_reads_as_zero_and_an_underflow_is_refused():

    value = parse_number("-0", "handover_s", "s")
    assert value == 0.0 and math.copysign(1.0, value) == 1.0
    with pytest.raises(InputError, match="handover_s.*magnitude of at least"):
        parse_number("1e-400", "handover_s", "s")
    assert parse_number("0e-400", "handover_s", "s") == 0.0  # a zero typed as zero is 0


def test_nudges_respect_quanta_exclusive_limits_and_integer_entries():

    assert nudge_text("100000", 1, "n", "samples", 4, 16, None, on_grid=True)[0] == "100004"
    assert nudge_text("100k", 1, "n", "samples", 4, 16, None, on_grid=True)[0] == "100.004k"
    assert nudge_text("100002", 1, "n", "samples", 4, 16, None, on_grid=True)[0] == "100004"
    assert nudge_text("20", -10, "n", "samples", 4, 16, None, on_grid=True)[0] == "16"
    assert nudge_text("1 mV", -3, "A", "V", 0.001, 0, 10, min_inclusive=False)[0] == "1 mV"
    assert nudge_text("399", 10, "B", "", 0.1)[0] == "400"
    assert nudge_text("399.5", 10, "B", "", 0.1)[0] == "400.5"
    assert nudge_text("9.5", 10, "A", "V", 0.1, 0, 10)[0] == "10.0"  # clamped to the limit
