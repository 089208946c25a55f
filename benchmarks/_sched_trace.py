"""The kernel's scheduler events during a benchmark's window (Linux tracefs, where this
process may write it: root, tracefs mounted), and what they say about one thread's
wake-ups: ``bench_realtime.py --sched-trace`` for the Z loop's thread.

Recorded: ``sched_waking``, ``sched_switch``, ``sched_migrate_task`` and
``hrtimer_expire_entry`` (the scheduler tick among them) on every CPU, the
``mono`` trace clock (``time.perf_counter`` on Linux). For the thread (its TID):

- ``wakes``: its wake-ups, each from ``sched_waking`` to the ``sched_switch`` onto a CPU;
- ``late_1ms`` / ``late_5ms``: wake-ups that waited longer than that for a CPU while
  runnable;
- ``migrated`` and ``migrated_late_5ms``: wake-ups placed on another CPU than the
  thread's last one, and how many of those waited longer than 5 ms;
- ``wait_max_ms``: the longest wait;
- ``freezes``: stretches when no CPU recorded any event for longer than ``FREEZE_S``
  (each busy CPU has a scheduler tick every 1-10 ms; under a benchmark's load every CPU
  is busy): the whole machine stood still,
  which on a virtual machine is the hypervisor; ``freeze_max_ms``, ``freeze_total_ms``;
  ``late_5ms_in_freeze``: the thread's 5 ms waits that overlapped one;
  ``late_ticks_in_freeze``: of the loop's ticks that started late (given), those whose
  lateness overlapped one (a frozen machine fires no timer either).

A wait while runnable is the scheduler's (or the machine's) doing, not the program's.
Nothing here is a target.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

TRACEFS = "/sys/kernel/tracing"
#: The scheduler tick is an hrtimer on each busy CPU: its expiries show a CPU was running.
EVENTS = ("sched/sched_waking", "sched/sched_switch", "sched/sched_migrate_task", "timer/hrtimer_expire_entry")
#: Ring buffer per CPU (kB): 300 s of the benchmark's load on 2 cores fitted.
BUFFER_KB = 200_000
#: No event on any CPU for longer than this (s): the machine stood still.
FREEZE_S = 0.008

_LINE = re.compile(r"^\s*.+?-(\d+)\s+(?:\(\s*[\d-]+\)\s+)?\[(\d+)\]\s+\S+\s+([\d.]+):\s+(\w+):\s+(.*)$")
_FIELD = re.compile(r"(\w+)=(\S+)")


@dataclass
class SchedTrace:
    """Tracing started by ``start``; ``stop`` returns the text and puts tracefs back."""

    saved: dict[str, str]

    def stop(self) -> str:
        """The trace's text; tracefs back as it was (every setting tried, the first
        failure raised after)."""
        try:
            _write("tracing_on", "0")
            with open(os.path.join(TRACEFS, "trace")) as f:
                return f.read()
        finally:
            _restore(self.saved)


def _write(name: str, value: str) -> None:
    with open(os.path.join(TRACEFS, name), "w") as f:
        f.write(value)


def _read(name: str) -> str:
    with open(os.path.join(TRACEFS, name)) as f:
        return f.read().strip()


def _restore(saved: dict[str, str]) -> None:
    failure: OSError | None = None
    for name, value in [*saved.items(), ("trace", "")]:
        try:
            _write(name, value)
        except OSError as exc:
            failure = failure or exc
    if failure is not None:
        raise failure


def _saved_settings() -> dict[str, str]:
    """What ``start`` changes, as it is now (written back in this order by ``stop``)."""
    saved = {f"events/{event}/enable": _read(f"events/{event}/enable")[:1] for event in EVENTS}
    clock = re.search(r"\[([^\]]+)\]", _read("trace_clock"))
    if clock is not None:
        saved["trace_clock"] = clock.group(1)
    size = _read("buffer_size_kb").split()[0]  # "7 (expanded: 1408)" before first use; "X" if CPUs differ
    if size.isdigit():
        saved["buffer_size_kb"] = size
    saved["tracing_on"] = _read("tracing_on")
    return saved


def start() -> tuple[SchedTrace | None, str]:
    """Start recording; ``(trace, "")``, or ``(None, why not)`` where tracefs cannot be
    written (not root, not mounted, not Linux), tracefs put back."""
    try:
        saved = _saved_settings()
    except OSError as exc:
        return None, f"tracefs not readable here ({exc.__class__.__name__}: {exc})"
    try:
        _write("tracing_on", "0")
        _write("trace", "")
        _write("trace_clock", "mono")
        _write("buffer_size_kb", str(BUFFER_KB))
        for event in EVENTS:
            _write(f"events/{event}/enable", "1")
        _write("tracing_on", "1")
    except OSError as exc:
        try:
            _restore(saved)
        except OSError:
            pass
        return None, f"tracefs not writable here ({exc.__class__.__name__}: {exc})"
    return SchedTrace(saved), ""


def most_woken(text: str, tids) -> int | None:
    """Of the threads ``tids``, the one the trace shows woken most often (a 30 ms loop's
    thread among its process's others); None when none was woken."""
    counts = dict.fromkeys(int(t) for t in tids)
    for line in text.splitlines():
        if "sched_waking" in line:
            m = re.search(r" pid=(\d+) ", line)
            if m is not None and int(m.group(1)) in counts:
                counts[int(m.group(1))] = (counts[int(m.group(1))] or 0) + 1
    woken = {t: n for t, n in counts.items() if n}
    return max(woken, key=woken.__getitem__) if woken else None


def analyse(text: str, tid: int, t_from_s: float | None = None, t_to_s: float | None = None,
            late_ticks: list[tuple[float, float]] = ()) -> dict:
    """The figures of the module's docstring for thread ``tid`` from a trace's text,
    between ``t_from_s`` and ``t_to_s`` (``time.perf_counter`` times; default: all).
    ``late_ticks``: (due, started) ``perf_counter`` times of the loop's late ticks; how
    many of them overlapped a freeze is ``late_ticks_in_freeze``. Also ``tid``."""
    waking: tuple[float, bool] | None = None
    last_cpu: int | None = None
    waits: list[tuple[float, float, bool]] = []  # (woken s, on a CPU s, migrated)
    last_event_s: float | None = None
    freezes: list[tuple[float, float]] = []
    for line in text.splitlines():
        m = _LINE.match(line)
        if m is None:
            continue
        cpu, ts, event, rest = int(m.group(2)), float(m.group(3)), m.group(4), m.group(5)
        if (t_from_s is not None and ts < t_from_s) or (t_to_s is not None and ts > t_to_s):
            continue
        if last_event_s is not None and ts - last_event_s > FREEZE_S:
            freezes.append((last_event_s, ts))
        last_event_s = ts
        fields = dict(_FIELD.findall(rest))
        if event == "sched_waking" and int(fields.get("pid", -1)) == tid:
            waking = (ts, False)
        elif event == "sched_migrate_task" and int(fields.get("pid", -1)) == tid and waking is not None:
            waking = (waking[0], True)
        elif event == "sched_switch" and int(fields.get("prev_pid", -1)) == tid:
            waking = None  # woken while still on a CPU: that wake had no wait
            last_cpu = cpu
            if int(fields.get("next_pid", -1)) != tid:
                continue
        if event == "sched_switch" and int(fields.get("next_pid", -1)) == tid:
            migrated = waking[1] or (last_cpu is not None and cpu != last_cpu) if waking else False
            if waking is not None:
                waits.append((waking[0], ts, migrated))
            waking = None
            last_cpu = cpu
    late5 = [(a, b) for a, b, _ in waits if b - a > 0.005]
    in_freeze = sum(1 for a, b in late5 if any(fa < b and a < fb for fa, fb in freezes))
    lengths = [fb - fa for fa, fb in freezes]
    return {
        "tid": tid,
        "wakes": len(waits),
        "late_1ms": sum(1 for a, b, _ in waits if b - a > 0.001),
        "late_5ms": len(late5),
        "migrated": sum(1 for *_, mig in waits if mig),
        "migrated_late_5ms": sum(1 for a, b, mig in waits if mig and b - a > 0.005),
        "wait_max_ms": 1e3 * max((b - a for a, b, _ in waits), default=0.0),
        "freezes": len(freezes),
        "freeze_max_ms": 1e3 * max(lengths, default=0.0),
        "freeze_total_ms": 1e3 * sum(lengths),
        "late_5ms_in_freeze": in_freeze,
        "late_ticks": len(late_ticks),
        "late_ticks_in_freeze": sum(1 for a, b in late_ticks if any(fa < b and a < fb for fa, fb in freezes)),
    }


def threads_of(pid: int) -> list[int]:
    """The thread IDs of process ``pid`` (``/proc``); empty when it cannot tell."""
    try:
        return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    except (OSError, ValueError):
        return []
