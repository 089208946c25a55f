"""``afm-lab zloop``: JSON keys, virtual and wall clock, the step, refusals."""

from __future__ import annotations

import json
import math

import pytest

from afm_lab.cli.main import main
from afm_lab.cli.zloop_cmds import STEP_KEYS, ZLOOP_KEYS
from afm_lab.config.limits import LAB

V_PER_NM = 1.0 / LAB.photodiode_nm_per_v / math.sqrt(2.0)


def _run(capsys, *argv) -> tuple[int, dict | None, str]:
    rc = main(["zloop", *argv])
    out, err = capsys.readouterr()
    lines = [line for line in out.splitlines() if line.strip()]
    return rc, (json.loads(lines[0]) if lines and lines[0].startswith("{") else None), err


def test_virtual_drift_run_prints_exactly_the_issue_keys(capsys):
    rc, res, err = _run(capsys, "--backend", "sim", "--clock", "virtual", "--duration-s", "300",
                        "--drift-nm-per-s", "0.2", "--json")
    assert rc == 0
    assert tuple(res) == ZLOOP_KEYS
    assert res["periods"] == 10_000 and res["overruns"] == 0
    assert res["period_mean_s"] == pytest.approx(LAB.zloop_period_s)
    assert res["period_p99_s"] == pytest.approx(LAB.zloop_period_s)
    # |period - 30 ms| (the issue's figures): zero on a virtual clock, float noise aside.
    assert res["period_p99_error_ms"] == pytest.approx(0.0, abs=1e-6)
    assert res["period_max_error_ms"] == pytest.approx(0.0, abs=1e-6)
    assert res["error_rms_v"] < 0.014
    assert res["z_travel_nm"] == pytest.approx(0.2 * 300, rel=0.02)
    assert "zloop" in err  # progress went to stderr, stdout holds one object


def test_open_loop_does_not_move_z(capsys):
    rc, res, _ = _run(capsys, "--duration-s", "20", "--drift-nm-per-s", "0.2", "--open-loop", "--json")
    assert rc == 0
    assert res["z_travel_nm"] == 0.0
    assert res["error_rms_v"] > 0.05


def test_wall_clock_run_gives_the_same_keys(capsys):
    rc, res, _ = _run(capsys, "--backend", "sim", "--clock", "wall", "--duration-s", "0.6", "--json")
    assert rc == 0
    assert tuple(res) == ZLOOP_KEYS
    assert res["periods"] >= 3  # ~20 at 30 ms; real time only guarantees that the loop ran
    assert res["period_mean_s"] > 0 and res["period_p99_s"] >= res["period_mean_s"] * 0.5
    assert 0.0 <= res["period_p99_error_ms"] <= res["period_max_error_ms"] < 1e3 * 0.6


def test_human_output_prints_every_key(capsys):
    rc = main(["zloop", "--duration-s", "1"])
    out, _ = capsys.readouterr()
    assert rc == 0
    assert [line.split(":")[0] for line in out.splitlines()] == list(ZLOOP_KEYS)
    assert "period_p99_error_ms: " in out and "period_max_error_ms: " in out


def test_step_adds_the_amplitude_before_and_after(capsys):
    rc, res, _ = _run(capsys, "--step-nm", "0.75", "--at-s", "5", "--duration-s", "10", "--json")
    assert rc == 0
    assert tuple(res) == ZLOOP_KEYS + STEP_KEYS
    # Sample 0.75 nm closer: the RMS amplitude drops by ~0.75 nm worth of volts (the
    # default PI has taken out a few percent by the end of the after-window).
    drop_nm = (res["amplitude_before_v"] - res["amplitude_after_v"]) / V_PER_NM
    assert 0.65 < drop_nm < 0.76
    assert res["amplitude_before_v"] == pytest.approx(0.75 * 24.0 * V_PER_NM, rel=0.01)


def test_pi_and_tf_entries_from_the_command_line(capsys):
    rc, res, _ = _run(capsys, "--duration-s", "30", "--drift-nm-per-s", "0.2", "--num", "0.05,0.04",
                      "--den", "1,0", "--json")
    assert rc == 0 and res["error_rms_v"] < 0.02
    rc, res2, _ = _run(capsys, "--duration-s", "30", "--drift-nm-per-s", "0.2", "--kp", "0.05", "--ki", "0.04",
                       "--json")
    assert rc == 0 and res2["error_rms_v"] == pytest.approx(res["error_rms_v"], rel=1e-9)


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--duration-s", "-1"], "duration_s"),
        (["--step-nm", "0.75", "--at-s", "12", "--duration-s", "10"], "at_s"),
        (["--at-s", "2"], "at_s"),
        (["--step-nm", "0.75", "--at-s", "0.5", "--duration-s", "10"], "at_s"),  # no window before it
        (["--step-nm", "0.75", "--at-s", "9.9", "--duration-s", "10"], "at_s"),  # no window after it
        (["--num", "1,2,3", "--den", "1,1"], "num"),
        (["--num", "1"], "den"),
        (["--kp", "-1"], "kp"),
        (["--drift-nm-per-s", "50"], "drift_nm_per_s"),
        (["--step-nm", "5000", "--duration-s", "2"], "step_nm"),
        (["--backend", "ni", "--clock", "virtual"], "clock"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, argv, field):
    rc, res, err = _run(capsys, *argv, "--json")
    assert rc == 2 and res is None
    assert field in err and len(err.strip().splitlines()) == 1


def test_ni_backend_without_the_runtime_names_it(capsys):
    rc, res, err = _run(capsys, "--backend", "ni", "--clock", "wall", "--duration-s", "1", "--json")
    assert rc == 1 and res is None
    assert "driver runtime" in err and "--backend sim" in err


def test_a_step_on_a_wall_clock_is_measured_where_it_happened(capsys):
    """The loop's history holds clock times, which on a wall clock start before the loop
    does (the rig was built first): the windows are placed from the loop's start."""
    rc, res, _ = _run(capsys, "--clock", "wall", "--step-nm", "0.75", "--at-s", "1.2", "--duration-s", "1.8",
                      "--json")
    assert rc == 0
    drop_nm = (res["amplitude_before_v"] - res["amplitude_after_v"]) / V_PER_NM
    assert 0.5 < drop_nm < 0.8  # the wall-clock plant: a little noisier than the virtual clock's
    assert res["thread_priority"] not in (None, "caller")


def test_the_thread_priority_is_reported(capsys):
    rc, res, _ = _run(capsys, "--duration-s", "1", "--json")
    assert rc == 0 and res["thread_priority"] == "caller"  # a virtual clock: the caller's sleeps tick


def test_a_loop_process_killed_mid_run_is_one_fault_line_with_the_counts_it_last_gave(capsys, monkeypatch):
    import os
    import signal
    import threading

    from afm_lab.zcontrol import ProcessZLoop

    plain_start = ProcessZLoop.start

    def start_then_kill(self, *args, **kwargs):
        plain_start(self, *args, **kwargs)
        threading.Timer(1.5, os.kill, (self.process_pid, signal.SIGKILL)).start()

    monkeypatch.setattr(ProcessZLoop, "start", start_then_kill)
    rc, res, err = _run(capsys, "--clock", "wall", "--loop-host", "process", "--duration-s", "4", "--json")
    assert rc == 1
    assert res["fault"]["type"] == "LoopProcessError" and res["fault"]["t_s"] is None
    assert res["periods"] >= 3  # what the host said at the last progress line, not 0
    assert "internal error" not in err and "Traceback" not in err
    # The one line on stderr: the loop's own error record.
    assert [line for line in err.splitlines() if "process ended" in line or "stopped on a fault" in line] == [
        "afm-lab: ERROR: afm_lab.zcontrol: Z loop: the Z loop's process ended (exit code -9); the DAQ holds what "
        "it was last given"]


def test_a_fault_without_tick_or_time_and_an_empty_saturation_make_one_line():
    from types import SimpleNamespace

    from afm_lab.cli.zloop_cmds import _problem

    report = SimpleNamespace(fault_info={"type": "LoopProcessError", "message": "gone", "tick": None, "t_s": None},
                             saturation={}, ticks=0)
    assert _problem(report, 1.0) == "the loop stopped on a fault: LoopProcessError: gone"
    report.fault_info = {"type": "E", "message": "m", "tick": 7, "t_s": None}
    assert _problem(report, 1.0) == "the loop stopped on a fault at tick 7: E: m"
    report.fault_info = None
    assert _problem(report, 1.0) is None  # a dead host gave no saturation figures: nothing to flag
