"""Ctrl-C anywhere in a command is one line and exit 130, never lost, never a traceback;
the run file of a command that approaches first exists from the start; closed standard
streams and an empty --log-file are handled where they enter."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from afm_lab import interrupts
from afm_lab.cli import experiment_cmds
from afm_lab.cli.main import main
from afm_lab.experiments.base import Context, Progress
from afm_lab.experiments.tune import Tune, TuneParams
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.runfile import open_run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _no_request_left():
    interrupts.clear()
    yield
    interrupts.clear()


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


#: Runs ``python -m afm_lab ARGS`` and sends SIGINT to itself when module ``sys.argv[1]``
#: is first imported: a Ctrl-C that lands while the CLI loads or parses its arguments.
SIGINT_ON_IMPORT = """
import os, runpy, signal, sys
target = sys.argv[1]
class Finder:
    def find_spec(self, name, path=None, target_=None):
        if name == target:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None
sys.meta_path.insert(0, Finder())
sys.argv = ["afm-lab", *sys.argv[2:]]
runpy.run_module("afm_lab", run_name="__main__")
"""


@pytest.mark.parametrize("module", [
    "afm_lab.cli.sim_cmds",  # the CLI's imports
    "afm_lab.experiments",  # first imported by parse_args (the tune options)
])
def test_ctrl_c_while_loading_or_parsing_is_one_line_and_exit_130(tmp_path, module):
    proc = subprocess.run([sys.executable, "-c", SIGINT_ON_IMPORT, module, "tune", "--points", "5"],
                          cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stderr == "afm-lab: interrupted\n"
    assert proc.returncode == 130


def test_a_closed_stderr_is_not_an_internal_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "afm_lab", "tune", "--points", "0"], cwd=tmp_path,
                          env=_env(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, timeout=120,
                          preexec_fn=lambda: os.close(2))
    assert proc.returncode == 2  # the bad input's line went to the null device, no crash
    assert not list(tmp_path.iterdir())


def test_an_empty_log_file_is_refused(capsys):
    assert main(["--log-file", "", "rig", "check"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("afm-lab: error: log-file=")


def test_a_recorded_ctrl_c_stops_the_next_check():
    ctx = Context(build_sim_rig(seed=0), Progress(), threading.Event(), None)
    ctx.check()
    interrupts.request()
    with pytest.raises(KeyboardInterrupt):
        ctx.check()
    with pytest.raises(KeyboardInterrupt):
        ctx.sleep(0.0)


def test_a_swallowed_ctrl_c_still_cancels_the_procedure(tmp_path):
    """The request is recorded but the KeyboardInterrupt was dropped (as inside a ctypes
    callback): the run stops at the next check, safe, run file kept, details attached."""
    rig = build_sim_rig(seed=0)
    calls = []

    def swallowed(f, status=""):
        calls.append(f)
        if len(calls) == 3:
            interrupts.request()

    with pytest.raises(KeyboardInterrupt) as info:
        Tune(TuneParams(coarse_points=9, fine_points=9)).run(rig, progress=swallowed, run_path=tmp_path / "t.h5")
    assert not rig.generator.is_running()
    got = interrupts.details(info.value)
    assert got.run_path == str(tmp_path / "t.h5") and got.safe_state["drive"] == "off"
    assert got.result.status == "cancelled"
    assert open_run(tmp_path / "t.h5").results["procedure"]["status"] == "cancelled"


def test_ctrl_c_in_a_procedure_is_one_line_and_json_still_printed(tmp_path, monkeypatch, capsys):
    def progress(args, name):
        return lambda f, status="": interrupts.request()  # swallowed: only the flag is left

    monkeypatch.setattr(experiment_cmds, "_progress", progress)
    run_file = tmp_path / "s.h5"
    assert main(["tune", "--ideal", "--points", "5", "--run-file", str(run_file), "--json"]) == 130
    out, err = capsys.readouterr()
    assert err == f"afm-lab: interrupted; rig made safe (drive off, Z withdrawn); run file kept: {run_file}\n"
    assert json.loads(out)["status"] == "cancelled"
    assert open_run(run_file).results["procedure"]["status"] == "cancelled"


def test_a_swallowed_ctrl_c_after_the_last_check_still_exits_130(monkeypatch, capsys):
    monkeypatch.setitem(experiment_cmds._HANDLERS, "tune", lambda args: interrupts.request() or 0)
    assert main(["tune", "--points", "5"]) == 130
    assert capsys.readouterr().err == "afm-lab: interrupted\n"


def _wait_for(path: Path, text: str, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    # A wait for the process to reach a known point, not a timed assertion.
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists() and text in path.read_text(encoding="utf-8"):
            return
        if proc.poll() is not None:
            raise AssertionError(f"ended with {proc.returncode} before {text!r}: {proc.stderr.read()}")
        time.sleep(0.02)
    raise AssertionError(f"{text!r} never logged")


def test_series_run_file_exists_during_the_approach_and_ctrl_c_keeps_it(tmp_path):
    log = tmp_path / "log.txt"
    proc = subprocess.Popen([sys.executable, "-m", "afm_lab", "series", "--run-file", "se.h5", "--repeats", "2",
                             "--log-file", str(log), "--log-level", "INFO", "--json"], cwd=tmp_path, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(log, "approach: executing", proc)
        # the .part and its journal are there: a kill -9 now leaves a recoverable run
        assert list(tmp_path.glob(".se.h5.*.part")) and list(tmp_path.glob(".se.h5.*.journal*"))
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    lines = [ln for ln in err.splitlines() if ln.startswith("afm-lab:")]
    assert lines == ["afm-lab: interrupted; rig made safe (drive off, Z withdrawn); run file kept: se.h5"]
    assert "Traceback" not in err
    assert json.loads(out)["status"] == "cancelled"
    run = open_run(tmp_path / "se.h5")
    assert run.results["procedure"]["name"] == "approach"
    assert run.results["procedure"]["status"] == "cancelled"
    assert "approach" in run.settings


def test_the_gui_does_not_inherit_a_recorded_ctrl_c(tmp_path, monkeypatch, capsys):
    """A GUI session stops its jobs with STOP: a Ctrl-C recorded by the CLI handler before
    the window opened must not stop its first procedure, and the CLI handler is removed."""
    import signal
    import sys

    from afm_lab import interrupts
    from afm_lab.cli.main import main

    interrupts.install_handler()
    interrupts.request()
    monkeypatch.setitem(sys.modules, "PySide6", None)  # stop where the window would open
    try:
        assert main(["gui", "--runs", str(tmp_path / "runs")]) == 1
        assert not interrupts.requested()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        interrupts.clear()
    capsys.readouterr()


#: A Ctrl-C that lands in a weakref callback: Python cannot raise it there, prints
#: "Exception ignored in ..." with a traceback and goes on.
DROPPED_IN_CALLBACK = """
import os, signal, sys, weakref
from afm_lab import interrupts
if sys.argv[1] == "installed":
    interrupts.install_handler()
class Thing:
    pass
thing = Thing()
def callback(_ref):
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(10_000):  # the handler runs between two bytecodes of this function
        pass
ref = weakref.ref(thing, callback)
del thing
print("went on", interrupts.requested(), flush=True)
try:
    interrupts.check()
except KeyboardInterrupt:
    print("stopped at the check", flush=True)
"""


@pytest.mark.parametrize("handler", ["installed", "default"])
def test_a_ctrl_c_dropped_in_a_callback_is_quiet_and_still_stops_at_the_next_check(handler):
    proc = subprocess.run([sys.executable, "-c", DROPPED_IN_CALLBACK, handler], env=_env(), capture_output=True,
                          text=True, timeout=60)
    if handler == "installed":
        assert proc.stdout.split("\n")[:2] == ["went on True", "stopped at the check"], proc
        assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr
    else:  # what the handler keeps the operator from seeing
        assert "Exception ignored" in proc.stderr and "KeyboardInterrupt" in proc.stderr, proc
