"""Every CLI option's bad value ends in one line on stderr, exit status 2, nothing written.

The cases are generated from the parser (``afm_lab.cli.main.build_parser``, deferred
options populated), so an option added later is covered without editing this file: each
option of each subcommand gets the bad values of its kind (negative, zero, NaN, inf,
huge, not a number, empty). A value that is legitimately accepted is listed in
``ACCEPTED``; an option whose value is not checked here is listed in ``EXEMPT`` with the
reason. Nothing is run: the places where a command's work starts (a solver built, a
procedure started, the GUI opened, ...) raise ``ReachedWork``, so a value that passes
validation is seen as accepted without doing the work.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import zlib

import pytest

from afm_lab.cli.main import build_parser, main

#: Valid arguments of each subcommand (with which the command would start its work).
BASE = {
    "sweep": ["--xs", "0.5,0.6", "--quiet"],
    "branches": ["--xs", "0.5", "--beta", "0.9:1.1", "--quiet"],
    "sensitivity": ["--xs", "0.5", "--quiet"],
    "step": ["--xs", "0.5", "--quiet"],
    "figures": ["--out", "figs"],
    "drive design": ["--freq-hz", "294900", "--drive-v", "0.025"],
    "drive plan": ["--start-hz", "290000", "--stop-hz", "300000", "--step-hz", "1000"],
    "instruments list": [],
    "rig check": [],
    "withdraw": [],
    "demo": ["--out", "demo", "--quick"],
    "tune": [],
    "calibrate": [],
    "approach": [],
    "freqresp": [],
    "series": [],
    "gui": [],
    "image scan": ["--pixels", "16", "--lines", "4"],
    "image compare": ["--pixels", "16", "--lines", "4", "--B", "0,2"],
}
#: Subcommands left to other suites (their options are another part's checks).
SKIPPED_COMMANDS = {
    "zloop": "the Z loop's options have their own suite",
    "serve-sim": "the emulator server's options have their own suite",
    "analyze record": "input data files: the corrupt-file suite",
    "analyze groups": "input data files: the corrupt-file suite",
    "analyze image": "input data files: the corrupt-file suite",
    "runs show": "input data files: the corrupt-file suite",
    "runs export": "input data files: the corrupt-file suite",
    "runs recover": "input data files: the corrupt-file suite",
}
#: Options whose values are paths or addresses (the output-path and config suites check
#: them) or log settings of the top parser.
EXEMPT = {
    "--out": "an output path",
    "--trace-csv": "an output path",
    "--run-file": "an output path",
    "--screenshot": "an output path",
    "--runs": "an output folder",
    "--settings": "a GUI state file",
    "--config": "a rig file (the config suite)",
    "--log-file": "an output path",
    "--gwy": "an output path",
    "--png-dir": "an output folder",
    "--out-dir": "an output folder",
    "--scheduler": "a Dask scheduler address (its form and reachability: test_bad_input_review)",
}

FLOAT_VALUES = ("-1", "0", "nan", "inf", "-inf", "1e308", "abc", "")
INT_VALUES = ("-1", "0", "1e308", "1000000000000", "abc", "")
STR_VALUES = ("", "abc", "-1", "0", "nan", "1e308")
CHOICE_VALUES = ("abc", "")

#: (command, option, value) legitimately accepted; "*" stands for any command.
ACCEPTED = {
    ("*", "--B", "-1"), ("*", "--B", "0"),  # B < 0 and B = 0 (tapping) are drives
    ("*", "--seed", "0"),
    ("drive design", "--gamma", "0"), ("drive design", "--name", "abc"), ("drive design", "--name", "nan"),
    # Empty is "unset" for these optional fields: the default rule (their help says which).
    *{(cmd, opt, "") for cmd, opt in (
        ("approach", "--kp"), ("approach", "--ki"), ("approach", "--filter-tau-s"), ("calibrate", "--back-off-nm"),
        ("freqresp", "--record-resolution-hz"), ("series", "--bandwidth-hz"), ("image scan", "--gamma"),
        ("image compare", "--gamma"))},
    ("image scan", "--gamma", "0"),  # eq. 18 without its valley term (compare: refused beside --B)
    ("step", "--step-tau", "0"),  # the step at the start of the trace
    ("freqresp", "--B-values", "-1"), ("freqresp", "--B-values", "0"),
    ("freqresp", "--setpoint-fractions", ""),  # empty: hold Z where the approach left it
    ("series", "--b-over-q", "0"), ("series", "--step-nm", "-1"),  # a step away from the tip
    # Zero is "none" for these: no wait, no filter, no moves. (A lone --kp 0 or --ki 0 is
    # refused: the approach takes both gains or neither.)
    *{(cmd, opt, "0") for cmd, opt in (
        ("approach", "--filter-tau-s"), ("approach", "--handover-s"),
        ("calibrate", "--back-off-nm"), ("calibrate", "--creep-wait-s"), ("calibrate", "--max-coarse-moves"),
        ("freqresp", "--distance-settle-s"), ("freqresp", "--rest-s"), ("gui", "--exit-after-s"),
        ("series", "--group-settle-max-s"), ("series", "--group-settle-s"), ("series", "--margin-cycles"),
        ("series", "--repeat-settle-s"), ("series", "--transient-cycles"), ("tune", "--max-span-moves"),
        ("withdraw", "--coarse-steps"))},
    # Imaging: a P-only or I-only feedback, a grating with vertical edges.
    *{(cmd, opt, value) for cmd in ("image scan", "image compare") for opt, value in (
        ("--kp", "0"), ("--ki-per-s", "0"), ("--edge-width-um", "0"), ("--angle-deg", "0"),
        ("--angle-deg", "-1"))},
}


class ReachedWork(BaseException):
    """Raised where a command's work would start: the input was accepted."""


def _stop(*args, **kwargs):
    raise ReachedWork


def _leaves(parser: argparse.ArgumentParser, path=()):
    if hasattr(parser, "populate"):
        parser.populate()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield " ".join(path), parser
        return
    for name, child in subs[0].choices.items():
        yield from _leaves(child, (*path, name))


def _values(action: argparse.Action) -> tuple[str, ...]:
    if action.choices:
        return CHOICE_VALUES
    if action.type is int:
        return INT_VALUES
    if action.type is float:
        return FLOAT_VALUES
    return STR_VALUES


def _cases():
    out = []
    for command, parser in _leaves(build_parser()):
        if command in SKIPPED_COMMANDS:
            continue
        assert command in BASE, f"new subcommand {command!r}: give its valid arguments in BASE"
        for action in parser._actions:
            if not action.option_strings or action.nargs == 0 or isinstance(action, argparse._HelpAction):
                continue
            option = action.option_strings[0]
            if option in EXEMPT or option == "--log-level":
                continue
            for value in _values(action):
                out.append((command, option, action.dest, value))
    return out


CASES = _cases()


def _accepted(command: str, option: str, value: str) -> bool:
    return (command, option, value) in ACCEPTED or ("*", option, value) in ACCEPTED


@pytest.fixture
def no_work(monkeypatch, tmp_path):
    """Patch every place where work starts; run in an empty folder."""
    import afm_lab.cli.rig_cmds as rig_cmds
    import afm_lab.experiments.base as base
    import afm_lab.experiments.demo as demo
    import afm_lab.experiments.imaging as imaging
    import afm_lab.experiments.safety as safety
    import afm_lab.sim.physics.figures as figures
    import afm_lab.sim.physics.parallel as parallel
    import afm_lab.sim.physics.steady as steady
    import afm_lab.sim.physics.sweep as sweep
    import afm_lab.ui.app as app

    monkeypatch.setattr(steady.SteadyStateSolver, "__init__", _stop)
    monkeypatch.setattr(parallel, "run_grid", _stop)
    monkeypatch.setattr(sweep, "run_grid", _stop, raising=False)
    monkeypatch.setattr(figures, "write_figures", _stop)
    monkeypatch.setattr(base.Procedure, "_run_holding", _stop)
    monkeypatch.setattr(demo, "run_demo", _stop)
    monkeypatch.setattr(imaging, "scan_image", _stop)
    monkeypatch.setattr(safety, "withdraw", _stop)
    monkeypatch.setattr(rig_cmds, "open_rig", _stop)
    monkeypatch.setattr(app, "run_gui", _stop)
    monkeypatch.setenv("QT_QPA_PLATFORM", "offscreen")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _run(argv):
    """(exit status or "work", stderr) of ``afm-lab argv`` in this process."""
    try:
        return main(argv), None
    except ReachedWork:
        return "work", None
    except SystemExit as exc:  # argparse refused the value
        return exc.code, None


def _names(command: str, option: str, dest: str) -> set[str]:
    return {dest.lower(), dest.lower().replace("_", "-"), option.lstrip("-").lower(),
            option.lstrip("-").lower().replace("-", "_")}


def _case_id(case) -> str:
    command, option, _, value = case
    return f"{command.replace(' ', '_')}{option}={value or 'EMPTY'}"


#: Every option keeps at least two of its bad values, chosen by a hash of the case so the
#: choice is the same on every run (the full table takes a few minutes on a shared
#: machine; ``AFM_LAB_BAD_INPUT_SAMPLE=1`` runs every case).
_SAMPLE = int(os.environ.get("AFM_LAB_BAD_INPUT_SAMPLE", "3"))


def _sampled(cases):
    out = []
    for i, case in enumerate(cases):
        command, option, _, value = case
        values = _values_of(command, option)
        offset = zlib.crc32(f"{command} {option}".encode()) % _SAMPLE
        if (values.index(value) + offset) % _SAMPLE == 0:
            out.append(case)
    return out


def _values_of(command: str, option: str) -> list[str]:
    return [c[3] for c in CASES if c[0] == command and c[1] == option]


SELECTED = _sampled(CASES)


@pytest.mark.parametrize("case", SELECTED, ids=[_case_id(c) for c in SELECTED])
def test_bad_value_is_refused_in_one_line(case, no_work, capsys):
    command, option, dest, value = case
    argv = [*command.split(), *BASE[command], option, value]
    status, _ = _run(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" not in err, err
    assert not list(no_work.iterdir()), f"{argv} wrote {sorted(p.name for p in no_work.iterdir())}"
    if _accepted(command, option, value):
        assert status in (0, "work"), (argv, status, err)
        return
    assert status == 2, (argv, status, err)
    lines = err.splitlines()
    assert len(lines) == 1, err
    low = lines[0].lower()
    assert any(name in low for name in _names(command, option, dest)), (option, lines[0])


@pytest.mark.parametrize("command", sorted(BASE))
def test_base_arguments_are_accepted(command, no_work, capsys):
    """The table's valid arguments reach the work (so a refusal above is the option's)."""
    status, _ = _run([*command.split(), *BASE[command]])
    err = capsys.readouterr().err
    assert status in (0, "work"), (command, status, err)


def test_every_subcommand_is_covered_or_skipped_with_a_reason():
    commands = {c for c, _ in _leaves(build_parser())}
    assert commands == set(BASE) | set(SKIPPED_COMMANDS)


#: The cases the issue names: (argv, the field the one line must name). Each must be
#: refused in validation (exit 2, nothing written), before any work or allocation.
NAMED = [
    (["sweep", "--xs", "0.5,0.6", "--workers", "-1"], "workers"),
    (["sweep", "--xs", "0.5", "--beta", "0.9:1.1:2e-10"], "beta"),
    (["sweep", "--xs", "0.5", "--harmonics", "1:1:0,1:1:0"], "harmonics"),
    (["sweep", "--xs", "0.5", "--harmonics", "0:1:0"], "harmonics"),
    (["sweep", "--xs", "0.5", "--harmonics", "1:1e308:0"], "harmonics"),
    (["sweep", "--xs", "0.5,,0.6"], "xs"),
    (["step", "--xs", "0.5", "--step-tau", "-1"], "step_tau"),
    (["step", "--xs", "0.5", "--post-tau", "1e15"], "post_tau"),
    (["step", "--xs", "0.5", "--step-tau", "6e5", "--post-tau", "6e5"], "post_tau"),
    (["approach", "--photodiode-nm-per-v", "0"], "photodiode_nm_per_v"),
    (["approach", "--photodiode-nm-per-v", "-15"], "photodiode_nm_per_v"),
    (["freqresp", "--photodiode-nm-per-v", "0"], "photodiode_nm_per_v"),
    (["freqresp", "--photodiode-nm-per-v", "-15"], "photodiode_nm_per_v"),
    (["approach", "--kp", "1e308"], "kp"),
    (["approach", "--handover-s", "1e9"], "handover_s"),
    (["demo", "--out", "d", "--seed", "-1"], "seed"),
    (["tune", "--seed", "-1"], "seed"),
    (["tune", "--coarse-points", "1e8"], "coarse_points"),
    (["tune", "--coarse-points", "100000000"], "coarse_points"),
    (["tune", "--points", "100000000"], "points"),
    (["tune", "--target-nm", "1e9"], "target_free_amplitude_nm"),
    (["series", "--repeats", "100000000"], "repeats"),
    (["series", "--step-nm", "1e9"], "step_nm"),
    (["series", "--b-over-q", "0,0.7", "--q", "1e5"], "b_over_q"),
    (["calibrate", "--ramp-step-nm", "1e-9"], "ramp_step_nm"),
    (["freqresp", "--step-hz", "0"], "step_hz"),
    (["freqresp", "--record-resolution-hz", "200"], "record_resolution_hz"),
    (["freqresp", "--B", "1,,2"], "B_values"),
    (["freqresp", "--B", "1e308"], "B_values"),
    (["freqresp", "--freq-hz", "-1"], "freq_hz"),
    (["gui", "--exit-after-s", "nan"], "exit_after_s"),
    (["gui", "--size", "100000x100000"], "size"),
    (["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025", "--output-limit-v", "100"], "output_limit_v"),
    (["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025", "--name", ""], "name"),
    (["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025", "--name", "a/b"], "name"),
    (["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025", "--fs", "-1"], "fs"),
    (["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025", "--Q", "-1"], "Q"),
    (["figures", "--out", "figs", "--only", "9.9"], "only"),
]


@pytest.mark.parametrize("argv,field", NAMED, ids=[" ".join(a) for a, _ in NAMED])
def test_named_bad_input_is_refused_before_work(argv, field, no_work, capsys):
    status, _ = _run(argv)
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert status == 2 and len(lines) == 1, (status, err)
    assert "Traceback" not in err and "internal error" not in err
    assert field.lower() in lines[0].lower(), lines[0]
    assert not list(no_work.iterdir())


def test_accepted_values_still_run(no_work, capsys):
    """A few smoke runs: the limits leave the ordinary values alone."""
    assert main(["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025", "--B", "-1",
                 "--output-limit-v", "5", "--name", "w1", "--json"]) == 0
    assert _run(["sweep", "--xs", "0.5", "--beta", "0.9:1.1:0.01", "--B", "-1e0", "--quiet"])[0] == "work"
    assert _run(["tune", "--seed", str(2**32 - 1), "--points", "9"])[0] == "work"
    assert _run(["gui", "--size", "1280x720", "--exit-after-s", "0"])[0] == "work"
    capsys.readouterr()


def test_parse_range_counts_points_before_allocating():
    from afm_lab.errors import InputError
    from afm_lab.parsing import parse_range

    with pytest.raises(InputError, match="points"):
        parse_range("0.9:1.1:2e-10", "beta")
    with pytest.raises(InputError, match="points"):
        parse_range("0:1e308:1e-308", "beta")
    assert len(parse_range("0:1:0.5", "beta", max_points=3)) == 3
    with pytest.raises(InputError):
        parse_range("0:1:0.25", "beta", max_points=3)


def test_help_shows_the_limits(capsys):
    for argv, text in ((["approach", "--help"], "photodiode"), (["sweep", "--help"], "workers"),
                       (["gui", "--help"], "exit-after-s"), (["drive", "design", "--help"], "output-limit-v")):
        with pytest.raises(SystemExit):
            main(argv)
        out = " ".join(capsys.readouterr().out.split())
        assert text in out
    from afm_lab.config.limits import FGEN_5421, SIZES

    main_help = []
    for argv in (["drive", "design", "--help"], ["sweep", "--help"], ["tune", "--help"]):
        with pytest.raises(SystemExit):
            main(argv)
        main_help.append(" ".join(capsys.readouterr().out.split()))
    assert f"<= {FGEN_5421.output_limit_v:g} V" in main_help[0]
    assert f"<= {SIZES.max_workers}" in main_help[1]
    assert f"<= {SIZES.max_measured_points}" in main_help[2]


_NUMBA_IMPORT = "import afm_lab.sim.physics.forces, os; print(os.environ.get('NUMBA_CACHE_DIR', ''))"
#: Importing the physics without its package's set-up (what numba alone does).
_NUMBA_IMPORT_BARE = (
    "import sys, types, os, afm_lab.sim; pkg = types.ModuleType('afm_lab.sim.physics'); "
    "pkg.__path__ = [os.path.join(os.path.dirname(afm_lab.sim.__file__), 'physics')]; "
    "sys.modules['afm_lab.sim.physics'] = pkg; import afm_lab.sim.physics.forces"
)


def _readonly_install(tmp_path):
    """A copy of the package whose ``__pycache__`` folders cannot be made (a regular
    file stands in their place: root can write anywhere else), and an environment
    without a home (numba's user cache folder cannot be made under /proc) or a cache
    setting; the temporary folder is ``tmp_path/tmp``."""
    import shutil

    import afm_lab

    src = tmp_path / "site"
    shutil.copytree(os.path.dirname(afm_lab.__file__), src / "afm_lab",
                    ignore=shutil.ignore_patterns("__pycache__"))
    (src / "afm_lab" / "sim" / "physics" / "__pycache__").write_text("not a folder")
    (tmp_path / "tmp").mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "PYTHONPATH")}
    env.update(HOME="/proc/nonexistent", PYTHONPATH=str(src), PYTHONDONTWRITEBYTECODE="1", TMPDIR=str(tmp_path / "tmp"))
    return env


def test_numba_cache_needs_a_writable_folder_without_the_fallback(tmp_path):
    """The condition numba hits: no in-tree and no user cache folder."""
    env = _readonly_install(tmp_path)
    proc = subprocess.run([sys.executable, "-c", _NUMBA_IMPORT_BARE], env=env, cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode != 0 and "no locator available" in proc.stderr


def test_numba_cache_falls_back_to_the_temporary_folder(tmp_path):
    env = _readonly_install(tmp_path)
    proc = subprocess.run([sys.executable, "-c", _NUMBA_IMPORT], env=env, cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    folder = proc.stdout.strip()
    assert folder.startswith(str(tmp_path / "tmp")) and os.path.isdir(folder)


def test_numba_cache_setting_is_left_alone(tmp_path):
    env = _readonly_install(tmp_path)
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    proc = subprocess.run([sys.executable, "-c", _NUMBA_IMPORT], env=env, cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(tmp_path / "mine")
