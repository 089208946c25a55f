"""One parameter description per procedure field: the CLI options and the GUI fields of
every procedure come from it (same names, defaults, limits, help), every field has a
label, a unit (possibly explicitly none) and help, and the validation helper checks each
limit kind and names the field."""

from __future__ import annotations

import argparse
import dataclasses
import math

import pytest

from afm_lab.cli.common import params_from_args
from afm_lab.cli.experiment_cmds import DERIVED, PROCEDURE_HELP, procedure_options, procedure_parser
from afm_lab.cli.main import build_parser, main
from afm_lab.config.params import Param, describe, description, param, validate_params
from afm_lab.errors import InputError
from afm_lab.experiments.approach import ApproachParams
from afm_lab.experiments.calibrate import CalibrateParams
from afm_lab.experiments.freqresp import FreqRespParams
from afm_lab.experiments.series import SeriesParams
from afm_lab.experiments.tune import TuneParams

PARAMS_CLASSES = (TuneParams, CalibrateParams, ApproachParams, FreqRespParams, SeriesParams)


def _action(parser, dest):
    found = [a for a in parser._actions if a.dest == dest]
    assert len(found) == 1, f"{dest}: {len(found)} options"
    return found[0]


def _bad_value(d: Param):
    """A value the description refuses (None when it has no limit to break)."""
    if d.kind in ("float", "int"):
        if d.min is not None:
            return d.min - 1 if d.min_inclusive else d.min
        if d.max is not None:
            return d.max + 1 if d.max_inclusive else d.max
        return None
    if d.kind == "floats":
        if d.min is not None:
            return (d.min - 1 if d.min_inclusive else d.min,)
        return ()
    if d.kind == "str" and d.choices:
        return "no-such-choice"
    return None


# -------------------------------------------------------------- every field described
@pytest.mark.parametrize("cls", PARAMS_CLASSES, ids=lambda c: c.__name__)
def test_every_field_has_a_description_with_label_unit_and_help(cls):
    names = [f.name for f in dataclasses.fields(cls)]
    descs = describe(cls)
    assert [d.name for d in descs] == names
    defaults = cls()
    for d in descs:
        assert d.label.strip() and d.help.strip(), d.name
        assert isinstance(d.unit, str), d.name  # "" only when declared unitless
        assert d.kind in ("float", "int", "bool", "str", "floats")
        assert getattr(defaults, d.name) == d.default  # the dataclass default is the description's
        d.check(d.default)
        text = d.help_text()
        assert text.startswith(d.help) and (d.unit == "" or f"[{d.unit}]" in text)
        assert d.limit_text() in text
    validate_params(defaults)


def test_declaring_a_field_without_a_description_is_refused():
    @dataclasses.dataclass
    class Bare:
        x_hz: float = 1.0

    with pytest.raises(TypeError, match="x_hz"):
        describe(Bare)
    with pytest.raises(TypeError, match="limits"):
        param(-1.0, unit="Hz", label="f", help="f", min=0)


# ------------------------------------------------------ CLI and GUI from one source
@pytest.mark.parametrize("command", list(PROCEDURE_HELP))
def test_cli_options_and_gui_fields_come_from_the_same_description(qtbot, command):
    from afm_lab.ui.experiments_panel import EXPERIMENTS, ParamsForm

    parser = procedure_parser(command)
    specs = {s.params: s for s in EXPERIMENTS}
    taken: set[str] = set()
    for cls, names in procedure_options(command):
        assert cls in specs, f"{cls.__name__} has no GUI form"
        form = ParamsForm(cls)
        qtbot.addWidget(form)
        gui_names = set(form.fields) | set(form.checks)
        assert gui_names == {d.name for d in describe(cls)}  # the GUI shows every field
        if cls is specs[cls].params and command == specs[cls].key:
            # the command's own class: every field is an option except those it derives
            assert set(names) == gui_names - set(DERIVED.get(command, ())) - taken
        for name in names:
            d = description(cls, name)
            action = _action(parser, name)
            assert d.option in action.option_strings
            assert action.help.replace("%%", "%") == d.help_text()
            assert action.default == d.default
            if name in form.checks:
                box = form.checks[name]
                assert box.isChecked() == d.default and box.toolTip() == d.help_text()
                continue
            field = form.fields[name]
            assert field.edit.toolTip() == d.help_text()
            assert field.unit_label.text() == d.unit
            assert field.text() == d.format(d.default)
            # same limits: both paths refuse the same value with the same error
            bad = _bad_value(d)
            if bad is None:
                continue
            values = {k: f.text() for k, f in form.fields.items()}
            values[name] = d.format(bad)
            with pytest.raises(InputError) as gui_err:
                form.values(values)
            argv = [f"{d.option}={d.format(bad)}"]
            if d.kind == "str":
                with pytest.raises(SystemExit):  # argparse refuses a choice it does not know
                    parser.parse_args(argv)
                continue
            args = parser.parse_args(argv)
            with pytest.raises(InputError) as cli_err:
                validate_params(params_from_args(args, cls))
            assert gui_err.value.field == cli_err.value.field == name
            assert gui_err.value.limit == cli_err.value.limit == d.limit_text()
        taken.update(names)


@pytest.mark.parametrize("command", list(PROCEDURE_HELP))
def test_the_afm_lab_parser_has_the_generated_options(command):
    args = build_parser().parse_args([command])
    for cls, names in procedure_options(command):
        for name in names:
            assert getattr(args, name) == description(cls, name).default


def test_option_names_of_before_are_kept():
    legacy = {
        "tune": ["--nominal-hz", "--span-hz", "--points", "--sweep-drive-v", "--target-nm", "--photodiode-nm-per-v"],
        "calibrate": ["--freq-hz", "--drive-v", "--ramp-step-nm"],
        "approach": ["--freq-hz", "--drive-v", "--setpoint", "--photodiode-nm-per-v"],
        "freqresp": ["--freq-hz", "--drive-v", "--setpoint", "--photodiode-nm-per-v", "--start-hz", "--stop-hz",
                     "--step-hz", "--direction", "--B", "--distances", "--acquire-cycles"],
        "series": ["--freq-hz", "--drive-v", "--setpoint", "--photodiode-nm-per-v", "--q", "--b-over-q",
                   "--repeats", "--step-nm", "--window-cycles"],
    }
    for command, options in legacy.items():
        strings = {s for a in procedure_parser(command)._actions for s in a.option_strings}
        assert set(options) <= strings, (command, set(options) - strings)
    args = procedure_parser("freqresp").parse_args(["--B", "0,0.5", "--distances", "0.8,0.7", "--setpoint", "0.7"])
    p = params_from_args(args, FreqRespParams)
    assert p.B_values == (0.0, 0.5) and p.setpoint_fractions == (0.8, 0.7)
    assert params_from_args(args, ApproachParams).setpoint_fraction == 0.7


def test_cli_refuses_out_of_range_input_naming_the_field(capsys):
    assert main(["calibrate", "--search-step-fraction", "0.7", "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert "search_step_fraction" in err and "0 < x <= 0.5" in err
    assert main(["freqresp", "--B", "0,x", "--json"]) == 2
    assert "B_values" in capsys.readouterr().err


# ------------------------------------------------------------- the validation helper
@dataclasses.dataclass
class _Demo:
    gap_nm: float = param(1.0, unit="nm", label="gap", help="a gap", min=0, min_inclusive=False)
    fraction: float = param(0.5, unit="", label="fraction", help="a fraction", min=0.1, max=0.9)
    open_fraction: float = param(0.5, unit="", label="open fraction", help="f", min=0, max=1,
                                 min_inclusive=False, max_inclusive=False)
    at_most_v: float = param(1.0, unit="V", label="at most", help="v", max=10)
    count: int = param(3, unit="", label="count", help="n", min=2, limit_note="(two per group)")
    mode: str = param("up", unit="", label="mode", help="m", choices=("up", "down"))
    auto_s: float | None = param(None, unit="s", label="auto", help="t", kind="float", min=0,
                                 none_means="automatic")
    values: tuple = param((1.0,), unit="Hz", label="values", help="v", min_items=1, min=0)
    flag: bool = param(True, unit="", label="flag", help="b")


def _err(**kw) -> InputError:
    with pytest.raises(InputError) as info:
        validate_params(_Demo(**kw))
    return info.value


def test_validation_of_each_limit_kind_names_the_field_and_states_the_limit_in_its_unit():
    validate_params(_Demo())
    e = _err(gap_nm=0.0)
    assert (e.field, e.value, e.limit) == ("gap_nm", 0.0, "> 0 nm")
    assert str(e) == "gap_nm=0.0 is out of range: > 0 nm"
    validate_params(_Demo(fraction=0.1))
    validate_params(_Demo(fraction=0.9))  # inclusive bounds
    assert _err(fraction=0.95).limit == "0.1 <= x <= 0.9"
    assert _err(open_fraction=1.0).limit == "0 < x < 1"
    assert _err(open_fraction=0.0).field == "open_fraction"
    assert _err(at_most_v=10.5).limit == "<= 10 V"
    assert _err(count=1).limit == ">= 2 (two per group)"
    assert "whole number" in _err(count=2.5).limit
    assert _err(mode="sideways").limit == "one of up, down"
    validate_params(_Demo(auto_s=None))  # optional: None allowed
    assert _err(auto_s=-1.0).limit == ">= 0 s"
    assert _err(gap_nm=None).limit == "a value is required"
    assert _err(gap_nm=math.nan).field == "gap_nm"
    assert _err(gap_nm="1").limit == "a number"
    assert _err(gap_nm=True).limit == "a number"
    assert _err(values=()).field == "values"
    assert _err(values=(1.0, -2.0)).limit == "one or more comma-separated numbers, each >= 0 Hz"
    assert _err(flag="yes").field == "flag"


def test_parse_and_format_round_trip_and_texts():
    d = {x.name: x for x in describe(_Demo)}
    assert d["values"].parse("1, 2.5") == (1.0, 2.5)
    assert d["values"].format((1.0, 2.5)) == "1,2.5"
    assert d["auto_s"].parse("") is None and d["auto_s"].format(None) == ""
    assert d["count"].parse("4") == 4
    with pytest.raises(InputError, match="count"):
        d["count"].parse("4.5")
    with pytest.raises(InputError, match="gap_nm"):
        d["gap_nm"].parse("abc")
    with pytest.raises(InputError, match="> 0 nm"):
        d["gap_nm"].parse("-1")
    assert d["gap_nm"].option == "--gap-nm"
    assert d["gap_nm"].help_text() == "a gap [nm]; > 0 nm; default 1"
    assert d["auto_s"].help_text() == "t [s]; >= 0 s; unset: automatic; default unset"


def test_trigger_modes_are_defined_once():
    from afm_lab import acquisition
    from afm_lab.instruments import base, digitizer_rules

    assert base.TRIGGER_MODES == ("immediate", "software")
    assert digitizer_rules.TRIGGER_MODES is base.TRIGGER_MODES
    assert acquisition.TRIGGER_MODES is base.TRIGGER_MODES


# ------------------------------------------------ instrument panels and their commands
def _subcommand(*names):
    """The parser of ``afm-lab NAME [SUBNAME]``, its deferred options added."""
    parser = build_parser()
    for name in names:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    parser.populate()
    return parser


def _check_field(field, d: Param, label: str | None = None) -> None:
    """The GUI entry shows the description: default, unit, tooltip (and the row label)."""
    assert field.text() == d.format(d.default), d.name
    assert field.unit_label.text() == d.unit, d.name
    assert field.edit.toolTip() == d.help_text(), d.name
    if label is not None:
        assert label == d.label, d.name


def _check_option(parser, d: Param, option: str | None = None) -> None:
    """The CLI option shows the description: name, default and help."""
    action = _action(parser, d.name)
    assert (option or d.option) in action.option_strings
    assert action.help.replace("%%", "%") == d.help_text()
    assert action.default == d.default


@pytest.fixture
def sim_session(tmp_path):
    from afm_lab.ui.session import Session

    session = Session.open("sim", runs_dir=tmp_path / "runs")
    assert session.connected, session.message
    yield session
    session.shutdown()


def test_z_panel_fields_and_zloop_options_come_from_one_description(qtbot, sim_session):
    from afm_lab.ui.z_panel import ZPanel
    from afm_lab.zcontrol.settings import ZLoopSettings, ZStepSettings

    z = ZPanel(sim_session)
    qtbot.addWidget(z)
    parser = _subcommand("zloop")
    descs = describe(ZLoopSettings)
    assert set(z.f) == {d.name for d in descs}
    for d in descs:
        field = z.f[d.name]
        _check_field(field, d, z.ctl_rows.labelForField(field).text())
        _check_option(parser, d)
    step = describe(ZStepSettings)[0]
    _check_field(z.step, step)
    # the same default controller: empty gains are the chain's PI gains in both
    ctl = z.form.revalidate()
    assert ctl is not None
    from afm_lab.cli.zloop_cmds import _controller

    cli_ctl = _controller(parser.parse_args([]))
    for key in ("kp", "ki", "period_s", "filter_tau_s", "reference_v", "polarity"):
        assert ctl.settings()[key] == pytest.approx(cli_ctl.settings()[key]), key
    z.shutdown()


def test_drive_panel_fields_and_drive_options_come_from_one_description(qtbot, sim_session):
    from afm_lab.cli.drive_cmds import CANTILEVER_OPTIONS
    from afm_lab.drive.entries import DriveEntries
    from afm_lab.ui.drive_panel import DrivePanel

    drive = DrivePanel(sim_session)
    qtbot.addWidget(drive)
    descs = describe(DriveEntries)
    assert set(drive.f) == {d.name for d in descs}
    for d in descs:
        field = drive.f[d.name]
        _check_field(field, d, drive.design_rows.labelForField(field).text())
    design, plan = _subcommand("drive", "design"), _subcommand("drive", "plan")
    for name in CANTILEVER_OPTIONS:
        _check_option(design, description(DriveEntries, name))
    _check_option(plan, description(DriveEntries, "Q"))
    assert "--k" in _action(design, "k_n_per_m").option_strings  # the option name of before
    drive.shutdown()


def test_acquisition_panel_fields_come_from_one_description(qtbot, sim_session):
    from afm_lab import acquisition
    from afm_lab.ui.acquisition_panel import AcquisitionPanel

    acq = AcquisitionPanel(sim_session)
    qtbot.addWidget(acq)
    digitizer_rows = acq.f["sample_rate_hz"].parentWidget().layout()
    for d in describe(acquisition.AcquisitionSettings):
        if d.name in acq.f:
            _check_field(acq.f[d.name], d, digitizer_rows.labelForField(acq.f[d.name]).text())
    vrange = description(acquisition.AcquisitionSettings, "vertical_range_vpp")
    trigger = description(acquisition.AcquisitionSettings, "trigger")
    assert acq.vrange.currentData() == vrange.default and acq.vrange.toolTip() == vrange.help_text()
    assert acq.trigger.currentText() == trigger.default and acq.trigger.toolTip() == trigger.help_text()
    assert tuple(acq.trigger.itemText(i) for i in range(acq.trigger.count())) == trigger.choices
    assert set(acq.a) == {d.name for d in describe(acquisition.RecordAnalysisSettings)}
    for d in describe(acquisition.RecordAnalysisSettings):
        _check_field(acq.a[d.name], d)
    # the analysis entries are checked by the descriptions: empty is unset, the limit in Hz
    acq.a["bandwidth_hz"].set_text("-5")
    acq.analysis_form.revalidate()
    assert acq.a["bandwidth_hz"].error_text() == description(acquisition.RecordAnalysisSettings,
                                                              "bandwidth_hz").limit_text()
    acq.a["bandwidth_hz"].set_text("")
    acq.analysis_form.revalidate()
    assert not acq.a["bandwidth_hz"].is_marked()
    acq.shutdown()
