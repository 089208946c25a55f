"""Bad values for the ``zloop`` and ``serve-sim`` options: exit status 2, exactly one
line on stderr naming the field, nothing written, before any loop runs or any port is
bound (the other subcommands: tests/test_bad_input.py)."""

from __future__ import annotations

import pytest

from afm_lab.cli.main import main

#: (argv after the subcommand, the field the one line must name).
ZLOOP_CASES = [
    (["--duration-s", "0"], "duration_s"),
    (["--duration-s", "-1"], "duration_s"),
    (["--duration-s", "nan"], "duration_s"),
    (["--duration-s", "inf"], "duration_s"),
    (["--duration-s", "1e308"], "duration_s"),
    (["--duration-s", "abc"], "--duration-s"),
    (["--drift-nm-per-s", "1e308"], "drift_nm_per_s"),
    (["--drift-nm-per-s", "nan"], "drift_nm_per_s"),
    (["--period-s", "1e-7"], "period_s"),
    (["--period-s", "0"], "period_s"),
    (["--period-s", "-1"], "period_s"),
    (["--period-s", "nan"], "period_s"),
    (["--period-s", "inf"], "period_s"),
    (["--period-s", "1e308"], "period_s"),
    (["--filter-tau-s", "nan"], "filter_tau_s"),
    (["--filter-tau-s", "-1"], "filter_tau_s"),
    (["--filter-tau-s", "inf"], "filter_tau_s"),
    (["--filter-tau-s", "1e-300"], "filter_tau_s"),
    (["--filter-tau-s", "1e308"], "filter_tau_s"),
    (["--reference-v", "nan"], "reference_v"),
    (["--reference-v", "-1e6"], "reference_v"),
    (["--kp", "-1"], "kp"),
    (["--kp", "nan"], "kp"),
    (["--ki", "inf"], "ki"),
    (["--ki", "abc"], "--ki"),
    (["--num", "1"], "den"),
    (["--den", "1"], "num"),
    (["--num", "1", "--den", "1e-300,1"], "den"),
    (["--num", "1,1", "--den", "1e-300,1"], "den"),
    (["--num", "1", "--den", "1,1e300"], "den"),
    (["--num", "1", "--den", "0"], "den"),
    (["--num", "1", "--den", "1,-1"], "den"),
    (["--num", "1,abc", "--den", "1"], "num"),
    (["--num", ",", "--den", "1"], "num"),
    (["--num", "1", "--den", "1", "--kp", "1"], "kp"),
    (["--max-saturation-s", "0"], "max_saturation_s"),
    (["--max-saturation-s", "-1"], "max_saturation_s"),
    (["--max-saturation-s", "nan"], "max_saturation_s"),
    (["--max-saturation-s", "inf"], "max_saturation_s"),
    (["--max-saturation-s", "abc"], "--max-saturation-s"),
    (["--at-s", "1"], "at_s"),
    (["--step-nm", "1", "--at-s", "1e308"], "at_s"),
    (["--step-nm", "1e9", "--duration-s", "5"], "step_nm"),  # a run long enough for the step's windows
    (["--step-nm", "5000", "--duration-s", "5"], "step_nm"),
    (["--step-nm", "1"], "at_s"),  # 0.5 s: no room for the windows around the step
    (["--step-nm", "nan"], "step_nm"),
    (["--setpoint-v", "inf"], "setpoint_v"),
    (["--setpoint-v", "nan"], "setpoint_v"),
    (["--setpoint-v", "0"], "setpoint_v"),
    (["--setpoint-v", "11"], "setpoint_v"),
    (["--realtime-priority", "1e9"], "realtime_priority"),
    (["--polarity", "abc"], "--polarity"),
    (["--realtime-priority", "0"], "realtime_priority"),
    (["--realtime-priority", "100"], "realtime_priority"),
    (["--seed", "-1"], "seed"),
    (["--seed", "1.5"], "seed"),
    (["--z-start-v", "nan"], "z_start_v"),
    (["--z-start-v", "100"], "z_start_v"),
    (["--polarity", "2"], "--polarity"),
    (["--clock", "virtual", "--backend", "visa"], "clock"),
]

SERVE_CASES = [
    (["--awg-port", "-1"], "awg_port"),
    (["--scope-port", "70000"], "scope_port"),
    (["--daq-port", "abc"], "--daq-port"),
    (["--awg-port", "5100", "--scope-port", "5100"], "scope_port"),
    (["--seed", "-1"], "seed"),
    (["--host", "8.8.8.8"], "host"),
    (["--awg-model", "X"], "awg_model"),
    (["--scope-model", "X"], "scope_model"),
    (["--daq-model", "X"], "daq_model"),
    (["--duration-s", "nan"], "duration_s"),
    (["--duration-s", "-1"], "duration_s"),
    (["--duration-s", "inf"], "duration_s"),
    (["--duration-s", "1e308"], "duration_s"),
    (["--max-clients", "0"], "max_clients"),
    (["--max-clients", "-1"], "max_clients"),
    (["--max-clients", "100000"], "max_clients"),
    (["--max-clients", "1.5"], "--max-clients"),
    (["--idle-timeout-s", "0"], "idle_timeout_s"),
    (["--idle-timeout-s", "-1"], "idle_timeout_s"),
    (["--idle-timeout-s", "nan"], "idle_timeout_s"),
    (["--idle-timeout-s", "inf"], "idle_timeout_s"),
    (["--idle-timeout-s", "abc"], "--idle-timeout-s"),
]


def _check(capsys, tmp_path, monkeypatch, argv: list[str], field: str) -> None:
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own refusals (wrong type, bad choice)
        rc = exc.code
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, (argv, err)
    assert len(lines) == 1, (argv, err)
    assert "Traceback" not in err
    line = lines[0]
    # a value argparse cannot convert is named as the option (argparse) or as its field
    named = (f"{field}=",) if not field.startswith("--") else (
        f"argument {field}", f"{field[2:].replace('-', '_')}=", f"{field[2:]}=")
    assert any(n in line for n in named), (argv, line)
    assert not any(tmp_path.iterdir()), (argv, list(tmp_path.iterdir()))


@pytest.mark.parametrize(("args", "field"), ZLOOP_CASES, ids=[" ".join(a) for a, _ in ZLOOP_CASES])
def test_bad_zloop_option_is_one_line_exit_2(capsys, tmp_path, monkeypatch, args, field):
    _check(capsys, tmp_path, monkeypatch, ["zloop", "--duration-s", "0.5", *args], field)


@pytest.mark.parametrize(("args", "field"), SERVE_CASES, ids=[" ".join(a) for a, _ in SERVE_CASES])
def test_bad_serve_sim_option_is_one_line_exit_2(capsys, tmp_path, monkeypatch, args, field):
    _check(capsys, tmp_path, monkeypatch,
           ["serve-sim", "--awg-port", "0", "--scope-port", "0", "--daq-port", "0", "--duration-s", "0", *args], field)


@pytest.mark.parametrize(("args", "field"), [
    (["--max-clients", "1e9"], "max_clients"), (["--max-clients", "abc"], "max_clients"),
    (["--awg-port", "70000"], "awg_port"), (["--daq-port", "x"], "daq_port"),
    (["--idle-timeout-s", "0"], "idle_timeout_s"), (["--seed", "-1"], "seed"),
])
def test_serve_sim_plain_options_name_their_field_and_limit(capsys, tmp_path, monkeypatch, args, field):
    _check(capsys, tmp_path, monkeypatch, ["serve-sim", "--duration-s", "0.1", *args], field)
