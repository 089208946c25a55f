"""The Studies panel's studies compute in a child process (``experiments/studies_run``):
another process id, results identical to the in-process computation, progress and partial
curves relayed in order, cancel and a killed child end the call with no process left."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import signal
import threading

import numpy as np
import pytest

from afm_lab.errors import Cancelled, InputError
from afm_lab.experiments.studies_run import (DEFAULT_DXS, StudyProcessError, compute_study, run_in_process,
                                             validate_spec)
from afm_lab.zcontrol.loop_process import HOST_NAME

WAIT_S = 60.0  # a spawned child imports numpy, numba and the physics core first


def study_children() -> list:
    """The study processes still alive (a Z loop's host of another test's rig is not one)."""
    return [p for p in multiprocessing.active_children() if p.name != HOST_NAME]


def _spec(**over):
    values = dict(q=100.0, free_amplitude_nm=10.0, xs="0.4, 0.6", B="0", beta="0.95:1.05:0.01", beta_step=1.0,
                  dxs=DEFAULT_DXS, study="sweep", direction="forward", free=True)
    values.update(over)
    return validate_spec(values)


def _long_spec():
    return _spec(xs="0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8", beta="0.9:1.6:0.0005", direction="both")


def test_study_runs_in_another_process_with_the_same_curves_in_order():
    spec = _spec()
    events: list[tuple] = []
    pids: list[int] = []
    curves = run_in_process(spec, lambda f, s="": events.append(("progress", f, s)),
                            lambda c: events.append(("partial", c)), threading.Event(), on_started=pids.append)
    assert pids and pids[0] != os.getpid()
    assert study_children() == []

    expected = compute_study(spec, lambda f, s="": None, lambda c: None)
    assert [c.label for c in curves] == [c.label for c in expected]
    for got, want in zip(curves, expected):
        np.testing.assert_array_equal(got.x, want.x)
        np.testing.assert_array_equal(got.y, want.y)
        assert (got.summary, got.style) == (want.summary, want.style)
    assert curves[0].style == {"style": "dot"}  # plain data, no Qt

    assert events[0] == ("progress", 0.0, "starting the study process ...")
    fractions = [e[1] for e in events if e[0] == "progress"]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    partials = [e[1] for e in events if e[0] == "partial"]
    assert [len(p) for p in partials] == [2, 3]  # free response + one curve per distance
    assert events[-1][0] == "progress"  # the final report comes after the last partial


def test_a_study_input_error_reaches_the_caller_as_input_error():
    spec = _spec(study="branches", beta="1.0")  # continuation needs a range
    with pytest.raises(InputError) as err:
        run_in_process(spec, lambda f, s="": None, lambda c: None, threading.Event())
    assert err.value.field == "beta"
    assert study_children() == []


def _start_long(cancel: threading.Event):
    started = threading.Event()
    pids: list[int] = []
    progress: list[float] = []

    def on_started(pid: int) -> None:
        pids.append(pid)
        started.set()

    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    future = pool.submit(run_in_process, _long_spec(), lambda f, s="": progress.append(f), lambda c: None, cancel,
                         on_started=on_started)
    assert started.wait(WAIT_S), "the study process did not start"
    pool.shutdown(wait=False)
    return future, pids[0]


def test_cancel_ends_the_child_within_seconds():
    cancel = threading.Event()
    future, pid = _start_long(cancel)
    cancel.set()
    with pytest.raises(Cancelled):
        future.result(timeout=10.0)
    assert study_children() == []
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_a_killed_child_is_one_error_line_naming_the_study():
    future, pid = _start_long(threading.Event())
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(StudyProcessError) as err:
        future.result(timeout=10.0)
    text = str(err.value)
    assert "\n" not in text and "study sweep" in text and "without a result" in text
    assert study_children() == []


_ORPHAN_PARENT = """
import threading
from afm_lab.experiments.studies_run import DEFAULT_DXS, run_in_process, validate_spec

if __name__ == "__main__":
    spec = validate_spec(dict(q=100.0, free_amplitude_nm=10.0, xs="0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8", B="0",
                              beta="0.9:1.6:0.0005", beta_step=1.0, dxs=DEFAULT_DXS, study="sweep",
                              direction="both", free=True))
    run_in_process(spec, lambda f, s="": None, lambda c: None, threading.Event(),
                   on_started=lambda pid: print(pid, flush=True))
"""


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] == "Z"  # exited, not yet reaped
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc")
def test_an_orphaned_child_stops_by_itself(tmp_path):
    """The GUI process killed (no shutdown): its study process ends at its next cancel check."""
    import subprocess
    import sys
    import time
    from pathlib import Path

    import afm_lab

    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    env = dict(os.environ, PYTHONPATH=str(Path(afm_lab.__file__).parent.parent))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                              env=env, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
    finally:
        parent.kill()
        parent.wait(10)
    end = time.monotonic() + 15.0
    while not _gone(child) and time.monotonic() < end:
        time.sleep(0.1)
    assert _gone(child)
