"""The benchmark's scheduler-trace reading (``benchmarks/_sched_trace.py``) on a written
trace in tracefs's text format (with and without the TGID column): which wake-ups of a
thread waited for a CPU, which moved CPU, and when the whole machine stood still."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _sched_trace as sched_trace  # noqa: E402

LOOP = 4242


def _line(ts: float, cpu: int, event: str, rest: str, task: str = "python-100", tgid: bool = False) -> str:
    tgid_col = "(    100) " if tgid else ""
    return f"          {task} {tgid_col}[{cpu:03d}] d..2. {ts:.6f}: {event}: {rest}"


def _wake(ts: float, cpu: int, pid: int = LOOP) -> str:
    return _line(ts, cpu, "sched_waking", f"comm=python pid={pid} prio=120 target_cpu={cpu:03d}")


def _switch_to(ts: float, cpu: int, pid: int = LOOP) -> str:
    return _line(ts, cpu, "sched_switch", "prev_comm=python prev_pid=100 prev_prio=120 prev_state=R ==> "
                                          f"next_comm=python next_pid={pid} next_prio=120")


def _tick(ts: float, cpu: int) -> str:
    return _line(ts, cpu, "hrtimer_expire_entry", "hrtimer=0000 function=tick_nohz_handler now=1")


def _trace(tgid: bool) -> str:
    lines = ["# tracer: nop", "#"]
    t = 10.0
    for cpu in (0, 1):  # ticks every 4 ms on both CPUs, none from 10.096 to 10.117
        lines += [_tick(t + k * 0.004, cpu) for k in range(25)]
        lines += [_tick(10.117 + k * 0.004, cpu) for k in range(20)]
    lines += [_wake(10.010, 1), _switch_to(10.010_020, 1)]  # on time
    lines += [_wake(10.040, 1), _switch_to(10.042, 1)]  # 2 ms for a CPU
    lines += [_wake(10.070, 1),
              _line(10.070_001, 1, "sched_migrate_task", f"comm=python pid={LOOP} prio=120 orig_cpu=1 dest_cpu=0"),
              _switch_to(10.078, 0)]  # moved to CPU 0 and waited 8 ms there
    lines += [_wake(10.097, 0), _switch_to(10.120, 0)]  # 23 ms, across the freeze (10.097 to 10.117)
    lines += [_wake(10.150, 1), _switch_to(10.150_010, 1)]  # back on CPU 1 by itself: a move too
    lines += [_wake(10.160, 1, pid=77), _switch_to(10.170, 1, pid=77)]  # another thread: not counted
    lines.sort(key=lambda s: float(s.split("]")[1].split()[1].rstrip(":")) if "]" in s else -1)
    if tgid:
        lines = [ln.replace("python-100 [", "python-100 (    100) [") for ln in lines]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("tgid", [False, True])
def test_the_waits_moves_and_freezes_of_one_thread_are_counted(tgid):
    got = sched_trace.analyse(_trace(tgid), LOOP)
    assert got["wakes"] == 5
    assert got["late_1ms"] == 3 and got["late_5ms"] == 2
    assert got["migrated"] == 2 and got["migrated_late_5ms"] == 1
    assert got["wait_max_ms"] == pytest.approx(23.0, abs=0.01)
    assert got["freezes"] == 1
    assert got["freeze_max_ms"] == pytest.approx(20.0, abs=0.01) == got["freeze_total_ms"]
    assert got["late_5ms_in_freeze"] == 1  # the 23 ms wait; the 8 ms one was before it


def test_late_ticks_are_set_beside_the_freezes():
    """A frozen machine fires no timer: a tick can start late with no wait for a CPU."""
    late = [(10.095, 10.118), (10.040, 10.046)]  # (due, started): across the freeze; before it
    got = sched_trace.analyse(_trace(False), LOOP, late_ticks=late)
    assert got["late_ticks"] == 2 and got["late_ticks_in_freeze"] == 1


def test_a_window_leaves_out_what_is_outside_it():
    got = sched_trace.analyse(_trace(False), LOOP, t_from_s=10.030, t_to_s=10.090)
    assert got["wakes"] == 2 and got["late_5ms"] == 1 and got["freezes"] == 0


def test_no_tracefs_is_a_reason_not_an_error(monkeypatch, tmp_path):
    monkeypatch.setattr(sched_trace, "TRACEFS", str(tmp_path / "absent"))
    trace, why = sched_trace.start()
    assert trace is None and "tracefs not" in why


def test_the_loop_thread_is_the_most_woken_of_its_process_and_threads_are_listed():
    import os

    text = _trace(False)
    assert sched_trace.most_woken(text, [77, LOOP, 5]) == LOOP
    assert sched_trace.most_woken(text, [5]) is None
    assert os.getpid() in sched_trace.threads_of(os.getpid())
    assert sched_trace.threads_of(2**22 + 12345) == []  # no such process


def test_a_wake_while_still_on_a_cpu_is_not_paired_with_a_later_switch_in():
    """Woken while running, then preempted and switched back in: not a wait."""
    lines = [_switch_to(1.000, 1), _wake(1.001, 1),
             _line(1.002, 1, "sched_switch", f"prev_comm=python prev_pid={LOOP} prev_prio=120 prev_state=R ==> "
                                             "next_comm=python next_pid=100 next_prio=120"),
             _switch_to(1.050, 1)]
    got = sched_trace.analyse("\n".join(lines), LOOP)
    assert got["wakes"] == 0 and got["late_5ms"] == 0


def _fake_tracefs(root: Path, *, size: str = "7 (expanded: 1408)") -> None:
    for event in sched_trace.EVENTS:
        (root / "events" / event).mkdir(parents=True)
        (root / "events" / event / "enable").write_text("0\n")
    (root / "trace_clock").write_text("[local] global counter uptime perf mono mono_raw boot x86-tsc\n")
    (root / "buffer_size_kb").write_text(size + "\n")
    (root / "tracing_on").write_text("1\n")
    (root / "trace").write_text("# tracer: nop\n")


def test_start_and_stop_put_tracefs_back_as_it_was(monkeypatch, tmp_path):
    _fake_tracefs(tmp_path)
    monkeypatch.setattr(sched_trace, "TRACEFS", str(tmp_path))
    trace, why = sched_trace.start()
    assert why == "" and (tmp_path / "trace_clock").read_text() == "mono"
    assert (tmp_path / "buffer_size_kb").read_text() == str(sched_trace.BUFFER_KB)
    (tmp_path / "trace").write_text("# tracer: nop\n")  # what the kernel recorded
    assert trace.stop().startswith("# tracer")
    assert (tmp_path / "trace").read_text() == ""  # cleared
    assert (tmp_path / "trace_clock").read_text() == "local"
    assert (tmp_path / "buffer_size_kb").read_text() == "7"  # the "expanded" note is not a value
    assert (tmp_path / "tracing_on").read_text() == "1"
    assert all((tmp_path / "events" / e / "enable").read_text() == "0" for e in sched_trace.EVENTS)


def test_a_start_that_fails_halfway_puts_tracefs_back(monkeypatch, tmp_path):
    _fake_tracefs(tmp_path, size="X")
    (tmp_path / "events" / sched_trace.EVENTS[-1] / "enable").unlink()  # an event this kernel lacks
    (tmp_path / "events" / sched_trace.EVENTS[-1]).rmdir()
    monkeypatch.setattr(sched_trace, "TRACEFS", str(tmp_path))
    trace, why = sched_trace.start()
    assert trace is None and "not readable" in why  # found before anything was changed
    assert (tmp_path / "trace_clock").read_text().startswith("[local]")
    _fake_tracefs(tmp_path / "b")
    monkeypatch.setattr(sched_trace, "TRACEFS", str(tmp_path / "b"))
    real_write = sched_trace._write

    def failing_write(name, value):
        if name == "buffer_size_kb" and value == str(sched_trace.BUFFER_KB):
            raise OSError(12, "Cannot allocate memory")
        real_write(name, value)

    monkeypatch.setattr(sched_trace, "_write", failing_write)
    trace, why = sched_trace.start()
    assert trace is None and "not writable" in why and "allocate" in why
    assert (tmp_path / "b" / "trace_clock").read_text() == "local"
    assert (tmp_path / "b" / "tracing_on").read_text() == "1"
