"""The clocks' scheduler (``afm_lab.clock``): due tasks run in time order inside
``sleep_until`` of a virtual clock, periodic tasks tick on a grid that skips missed
deadlines, cancellation, two threads sharing one clock, tasks that sleep; the wall clock
runs the same registrations in threads. And: no procedure or Z-loop code asks which
clock it has."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import pytest

from afm_lab.clock import Clock, Tick, VirtualClock, WallClock, next_grid_index

#: Generous bound for real-time waits on threads (they return as soon as satisfied).
THREAD_WAIT_S = 60.0


def test_due_tasks_run_in_time_order_with_now_at_their_due_time():
    clock = VirtualClock(start_s=1.0)
    seen = []
    for t in (1.7, 1.2, 1.5, 2.5):
        clock.schedule(t, lambda t=t: seen.append((t, clock.now())))
    clock.sleep_until(2.0)
    assert seen == [(1.2, 1.2), (1.5, 1.5), (1.7, 1.7)]
    assert clock.now() == 2.0 and clock.pending() == 1
    clock.sleep(1.0)
    assert seen[-1] == (2.5, 2.5) and clock.now() == 3.0 and clock.pending() == 0
    assert isinstance(clock, Clock) and isinstance(WallClock(), Clock)


def test_equal_due_times_run_in_registration_order_and_a_task_at_the_target_waits():
    clock = VirtualClock()
    seen = []
    clock.schedule(0.5, lambda: seen.append("a"))
    clock.schedule(0.5, lambda: seen.append("b"))
    clock.schedule(1.0, lambda: seen.append("at target"))
    clock.sleep_until(1.0)  # "due before t": the task at exactly t runs on the next sleep
    assert seen == ["a", "b"]
    clock.sleep(0.0)
    assert seen == ["a", "b"]
    clock.sleep(1e-6)
    assert seen == ["a", "b", "at target"]


def test_periodic_tick_count_over_a_sleep_and_the_ticks_it_is_told():
    clock = VirtualClock(start_s=2.0)
    ticks: list[Tick] = []
    task = clock.every(0.03, lambda tick: ticks.append(tick))
    clock.sleep(3.0)  # deadlines 2.00, 2.03, ..., 4.97: 100 of them
    assert len(ticks) == 100 and task.runs == 100
    assert [t.index for t in ticks] == list(range(100))
    assert ticks[-1].due_s == pytest.approx(2.0 + 99 * 0.03)
    assert all(t.skipped == 0 for t in ticks)
    assert task.next_due_s == pytest.approx(5.0)
    clock.sleep(1.5)
    assert len(ticks) == 150  # continues on the same grid


def test_a_late_run_skips_the_deadlines_already_gone_without_a_burst():
    clock = VirtualClock()
    seen = []

    def tick(t: Tick) -> None:
        seen.append((t.index, t.due_s, clock.now(), t.skipped))
        if t.index == 3:
            clock.sleep(0.25)  # this run's I/O takes 2.5 periods

    clock.every(0.1, tick)
    clock.sleep(1.0)
    idx = [s[0] for s in seen]
    # Run 3 ends at 0.55; run 4 (due 0.4) starts at 0.55, 1.5 periods late: deadline 5
    # is skipped, run 6 is on time.
    assert idx == [0, 1, 2, 3, 4, 6, 7, 8, 9]
    late = seen[4]
    assert late[1] == pytest.approx(0.4) and late[2] == pytest.approx(0.55) and late[3] == 1
    assert seen[5][2] == pytest.approx(0.6)
    assert next_grid_index(4, 0.55, 0.0, 0.1) == 6 and next_grid_index(4, 0.45, 0.0, 0.1) == 5


def test_cancel_stops_a_task_also_from_inside_it():
    clock = VirtualClock()
    n = {"a": 0, "b": 0}
    a = clock.every(0.1, lambda t: n.__setitem__("a", n["a"] + 1))
    b_holder = {}

    def b(t: Tick) -> None:
        n["b"] += 1
        if n["b"] == 3:
            b_holder["task"].cancel()

    b_holder["task"] = clock.every(0.1, b)
    clock.sleep(0.55)
    a.cancel()
    clock.sleep(1.0)
    assert n == {"a": 6, "b": 3}
    assert not a.active and not b_holder["task"].active and a.next_due_s is None
    assert clock.pending() == 0
    one = clock.schedule(5.0, lambda: n.__setitem__("a", -1))
    one.cancel()
    clock.sleep(10.0)
    assert n["a"] == 6


def test_a_failing_task_is_cancelled_and_raises_in_the_thread_that_ran_it():
    clock = VirtualClock()
    runs = []

    def tick(t: Tick) -> None:
        runs.append(t.index)
        if t.index == 2:
            raise RuntimeError("I/O failed")

    task = clock.every(0.1, tick)
    with pytest.raises(RuntimeError, match="I/O failed"):
        clock.sleep(1.0)
    assert runs == [0, 1, 2] and not task.active and isinstance(task.error, RuntimeError)
    assert clock.now() == pytest.approx(0.2)  # time stopped at the failing run
    clock.sleep(1.0)  # nothing left to run
    assert runs == [0, 1, 2]


def test_a_task_that_sleeps_runs_other_tasks_meanwhile_but_never_itself():
    clock = VirtualClock()
    fast, slow = [], []

    def slow_task(t: Tick) -> None:
        slow.append(clock.now())
        clock.sleep(0.35)  # a long instrument call: the fast task keeps ticking inside it
        slow.append(clock.now())

    clock.every(1.0, slow_task, start_s=0.5)
    clock.every(0.1, lambda t: fast.append(round(clock.now(), 9)))
    clock.sleep(1.0)
    assert slow == [pytest.approx(0.5), pytest.approx(0.85)]
    # Every fast deadline ran once, in order, on time (also those inside the slow sleep).
    assert fast == [round(0.1 * k, 9) for k in range(10)]


def test_two_threads_sharing_the_clock_each_tick_runs_once_in_order():
    clock = VirtualClock()
    ticks = []
    running = threading.Event()
    overlaps = []

    def tick(t: Tick) -> None:
        if running.is_set():
            overlaps.append(t.index)
        running.set()
        ticks.append((t.index, clock.now()))
        time.sleep(1e-4)  # give the other thread a chance to interfere
        running.clear()

    clock.every(0.01, tick)

    def sleeper(step_s: float) -> None:
        for _ in range(200):
            clock.sleep(step_s)

    threads = [threading.Thread(target=sleeper, args=(s,)) for s in (0.005, 0.007)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(THREAD_WAIT_S)
    assert not overlaps  # one task at a time
    idx = [i for i, _ in ticks]
    assert idx == list(range(len(idx)))  # each deadline once, in order, none skipped
    times = [t for _, t in ticks]
    assert times == sorted(times)
    assert len(idx) == int(clock.now() / 0.01 - 1e-9) + 1 or len(idx) == int(clock.now() / 0.01)


def test_wall_clock_runs_registrations_in_threads_with_thread_init():
    clock = WallClock()
    seen, names = [], []
    init_thread = {}

    def init() -> None:
        init_thread["name"] = threading.current_thread().name

    task = clock.every(0.01, lambda t: (seen.append(t), names.append(threading.current_thread().name)),
                       name="ticker", thread_init=init)
    assert init_thread["name"] == "ticker"  # run in the task's thread, before every() returned
    done = threading.Event()
    clock.schedule(clock.now() + 0.02, done.set, name="once")
    assert done.wait(THREAD_WAIT_S)
    t_end = time.monotonic() + THREAD_WAIT_S
    while len(seen) < 3:
        assert time.monotonic() < t_end
        time.sleep(0.005)
    task.cancel()
    n = len(seen)
    time.sleep(0.05)
    assert len(seen) == n and not task.active
    assert set(names) == {"ticker"}
    assert [t.index for t in seen] == sorted(t.index for t in seen)


def test_no_procedure_or_z_loop_code_asks_which_clock_it_has():
    root = Path(__file__).resolve().parents[1] / "afm_lab"
    offenders = []
    for pkg in ("experiments", "zcontrol"):
        for path in sorted((root / pkg).rglob("*.py")):
            for n, line in enumerate(path.read_text().splitlines(), 1):
                # Asking: the flag, or naming a clock class in code (prose may name them).
                if re.search(r"is_virtual|import .*(VirtualClock|WallClock)|isinstance\(.*Clock", line):
                    offenders.append(f"{path.relative_to(root)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


@pytest.mark.parametrize("clock_cls", [VirtualClock, WallClock])
def test_one_waiting_code_path_runs_the_z_loop_on_either_clock(clock_cls):
    from test_zcontrol_plant import make_rig

    from afm_lab.zcontrol import ZController, ZLoop

    def procedure_step(rig, loop) -> None:  # what a procedure does: make sure it runs, wait
        loop.ensure_running()
        rig.clock.sleep(0.3)

    rig = make_rig(clock=clock_cls(), drift_nm_per_s=0.2)
    loop = ZLoop(rig, ZController.default(0.03))
    procedure_step(rig, loop)
    if clock_cls is VirtualClock:
        assert loop.ticks == 10  # deadlines 0, 0.03, ..., 0.27, run inside the sleep
    else:
        t_end = time.monotonic() + THREAD_WAIT_S
        while loop.ticks < 3:  # the loop thread ticks by itself (~10 unless the machine is swamped)
            assert time.monotonic() < t_end
            time.sleep(0.01)
    rep = loop.stop()
    assert rep.ticks >= 3 and not loop.running
    assert rig.daq.z_v == rep.last_output_v


def test_a_task_cancelled_from_another_thread_right_after_its_run_is_not_queued_again():
    """The window between a periodic run and its re-queueing: a cancel landing there
    (another thread's ``stop``) must simply end the task, not trip the queue."""
    clock = VirtualClock()
    runs = []
    task = clock.every(0.01, lambda tick: runs.append(tick), name="loop")
    plain = task._run_once

    def run_then_cancelled_elsewhere():
        again = plain()
        task._done.set()  # what a cancel from another thread does meanwhile
        return again

    task._run_once = run_then_cancelled_elsewhere
    clock.advance(0.05)  # would raise AssertionError in the scheduler before
    assert len(runs) == 1 and not task.active and clock.pending() == 0


class _FakeTime:
    """The clock's time, moved only by its timed wait (which records each timeout).
    Binary fractions of a second keep the sums exact."""

    def __init__(self) -> None:
        self.t_s = 0.0
        self.waits_s: list[float] = []

    def now(self) -> float:
        return self.t_s

    def wait(self, timeout_s: float) -> bool:
        self.waits_s.append(timeout_s)
        self.t_s += timeout_s
        return False


def _clock_on_fake_time(monkeypatch, **kwargs) -> tuple[WallClock, _FakeTime]:
    fake = _FakeTime()
    clock = WallClock(**kwargs)
    monkeypatch.setattr(clock, "now", fake.now)  # this clock only: other threads keep real time
    monkeypatch.setattr(clock, "_sleeper", fake)
    return clock, fake


def test_a_wall_clock_with_a_prewake_wakes_that_long_before_a_deadline_then_waits_the_rest(monkeypatch):
    """The Z loop host's pre-wake (loop_process.HOST_PREWAKE_S): one wake that long
    ahead, then the rest of the wait; no spin."""
    clock, fake = _clock_on_fake_time(monkeypatch, spin_s=0.0, prewake_s=1 / 128)
    clock.sleep_until(1 / 32)
    assert fake.waits_s == [1 / 32 - 1 / 128, 1 / 128]
    fake.waits_s.clear()
    clock.sleep_until(fake.t_s + 1 / 128 + 1 / 1024)  # less than 1 ms would be left after a pre-wake
    assert fake.waits_s == [1 / 128 + 1 / 1024]


def test_a_wall_clock_without_a_prewake_waits_once_to_its_spin(monkeypatch):
    clock, fake = _clock_on_fake_time(monkeypatch, spin_s=0.0)
    assert clock.prewake_s == 0.0
    clock.sleep_until(1 / 32)
    assert fake.waits_s == [1 / 32]


@pytest.mark.parametrize("kwargs", [{"prewake_s": -0.001}, {"prewake_s": float("nan")}, {"spin_s": -1.0},
                                    {"spin_s": float("inf")}])
def test_a_wall_clock_refuses_a_negative_or_non_finite_spin_or_prewake(kwargs):
    with pytest.raises(ValueError) as err:
        WallClock(**kwargs)
    assert next(iter(kwargs)) in str(err.value)


def test_the_z_loop_host_clock_shares_the_origin_with_the_hosts_prewake_and_no_spin():
    from afm_lab.zcontrol.loop_process import HOST_PREWAKE_S, HOST_SPIN_S, host_clock

    parent = WallClock()
    clock = host_clock(parent.shared_origin())
    assert clock.origin_perf_s == parent.origin_perf_s
    assert clock.prewake_s == HOST_PREWAKE_S > 0.004  # more than one 250 Hz scheduler tick
    assert HOST_SPIN_S == 0.0


def test_a_task_on_a_clock_with_a_prewake_ends_promptly_when_cancelled_in_its_first_wait():
    clock = WallClock(spin_s=0.0, prewake_s=0.005)
    runs = []
    task = clock.every(1.0, runs.append, start_s=clock.now() + 1.0, name="slow")
    time.sleep(0.05)  # in the wait up to the pre-wake
    t0 = time.monotonic()
    task.cancel()
    deadline = t0 + THREAD_WAIT_S
    while task.active:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    assert time.monotonic() - t0 < 0.5 and runs == []


# -- a periodic task spread over the CPUs (WallClock.every(spread=True)) ------------------
def _allowed_cpus() -> set[int]:
    import os

    return set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else set()


def _wait_for(cond, what: str) -> None:
    t_end = time.monotonic() + THREAD_WAIT_S
    while not cond():
        assert time.monotonic() < t_end, what
        time.sleep(0.005)


def _note_run(clock, tick, runs: list, early: list) -> None:
    """Record a run (grid index, thread) and, in ``early``, how long before its deadline
    it started if it did."""
    runs.append((tick.index, threading.get_ident()))
    if clock.now() < tick.due_s:
        early.append(tick.due_s - clock.now())


@pytest.mark.skipif(len(_allowed_cpus()) < 2, reason="one waiting thread per CPU needs two CPUs")
def test_a_spread_task_waits_in_one_thread_pinned_to_each_cpu_and_runs_each_deadline_once():
    import os

    clock = WallClock()
    pinned = []
    runs: list[tuple[int, int]] = []  # (grid index, thread id)
    early: list[float] = []
    task = clock.every(0.005, lambda tick: _note_run(clock, tick, runs, early), name="spread",
                       thread_init=lambda: pinned.append(frozenset(os.sched_getaffinity(0))), spread=True)
    try:
        assert task.thread_count == len(_allowed_cpus())
        assert sorted(pinned, key=min) == [frozenset({c}) for c in sorted(_allowed_cpus())]  # init in each, pinned
        _wait_for(lambda: len(runs) >= 40, "40 runs")
    finally:
        task.cancel()
    indices = [k for k, _ in runs]
    assert indices == sorted(set(indices))  # each deadline once, in order (a late one may skip ahead)
    assert early == []  # none run before it was due (by a thread that had waited for the one before)
    assert all(not t.is_alive() for t in task._threads)  # cancel ended every thread
    assert os.sched_getaffinity(0) == _allowed_cpus()  # the caller's thread is not pinned


@pytest.mark.skipif(len(_allowed_cpus()) < 2, reason="one waiting thread per CPU needs two CPUs")
def test_a_spread_task_keeps_its_deadlines_while_one_of_its_threads_cannot_run(monkeypatch):
    """What the spread is for: the CPU one thread is on does not run it (here: it never
    returns from its wait until released); the other threads take every deadline, and the
    stuck one, released, does not run a deadline already taken."""
    clock = WallClock()
    release = threading.Event()
    stuck: list[int] = []
    plain = WallClock._wait_until

    first = threading.Lock()

    def wait_until(self, t_s, stop):
        result = plain(self, t_s, stop)
        if threading.current_thread().name == "spread" and first.acquire(blocking=False):
            stuck.append(threading.get_ident())  # the first thread to wake stays asleep
            release.wait(THREAD_WAIT_S)
        return result

    monkeypatch.setattr(WallClock, "_wait_until", wait_until)
    runs: list[tuple[int, int]] = []
    early: list[float] = []
    task = clock.every(0.005, lambda tick: _note_run(clock, tick, runs, early), name="spread", spread=True)
    try:
        _wait_for(lambda: len(runs) >= 30, "30 runs without the stuck thread")
        assert stuck and all(ident != stuck[0] for _, ident in runs)
        n_before = len(runs)
        release.set()  # it goes on with the deadline it waited for, long taken
        _wait_for(lambda: len(runs) >= n_before + 10, "10 more runs")
    finally:
        release.set()
        task.cancel()
    indices = [k for k, _ in runs]
    assert indices == sorted(set(indices))  # no deadline twice, none run again by the released thread
    assert early == []  # nor the next one ahead of its time


@pytest.mark.skipif(len(_allowed_cpus()) < 2, reason="one waiting thread per CPU needs two CPUs")
def test_a_spread_task_cancelled_from_inside_or_failing_ends_every_thread_at_once():
    clock = WallClock()
    box: dict = {}
    registered = threading.Event()

    def cancel_at_3(tick):
        if tick.index == 3:
            registered.wait(THREAD_WAIT_S)  # box["task"] is set once every() has returned
            t0 = time.monotonic()
            box["task"].cancel(timeout_s=30.0)  # a sibling may wait for this run's lock: no join
            box["cancel_s"] = time.monotonic() - t0

    box["task"] = task = clock.every(0.005, cancel_at_3, name="spread", spread=True)
    registered.set()
    _wait_for(lambda: all(not t.is_alive() for t in task._threads), "every thread ended")
    assert box["cancel_s"] < 5.0 and not task.active and task.error is None

    def fail(tick):
        raise RuntimeError("read failed")

    failing = clock.every(0.005, fail, name="spread", spread=True)
    _wait_for(lambda: all(not t.is_alive() for t in failing._threads), "every thread ended after the error")
    assert isinstance(failing.error, RuntimeError) and not failing.active


def test_spread_means_one_thread_on_a_single_cpu_and_nothing_on_a_virtual_clock(monkeypatch):
    import os

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    task = WallClock().every(0.005, lambda tick: None, name="spread", spread=True)
    try:
        assert task.thread_count == 1
    finally:
        task.cancel()
    vtask = VirtualClock().every(0.005, lambda tick: None, spread=True)
    assert vtask.thread_count == 0 and vtask.active


@pytest.mark.skipif(len(_allowed_cpus()) < 2, reason="one waiting thread per CPU needs two CPUs")
def test_a_spread_task_whose_pinning_is_refused_waits_unpinned_and_says_so(monkeypatch):
    import os

    def refuse(pid, cpus):
        raise OSError(22, "Invalid argument")

    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    runs = []
    task = WallClock().every(0.005, lambda tick: runs.append(tick.index), name="spread", spread=True)
    try:
        _wait_for(lambda: len(runs) >= 5, "5 runs")
        assert task.thread_count == len(_allowed_cpus()) and task.pinned_cpus == []
    finally:
        task.cancel()
