"""ZLoop against the small lag + drift plant: deadlines, overruns, threads, stop/hold,
faults, closed loop vs open loop."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
from test_zcontrol_plant import make_rig

from afm_lab.clock import VirtualClock, WallClock
from afm_lab.config.limits import LAB
from afm_lab.errors import InputError, InstrumentError
from afm_lab.zcontrol import HISTORY_FIELDS, ZController, ZLoop, z_resolution_nm

PERIOD = LAB.zloop_period_s
#: Generous bound for waits on a loop thread (a loaded CI machine may be slow to schedule
#: it); the waits return as soon as the condition holds.
THREAD_WAIT_S = 60.0
#: CPUs this process may run on (a loop spread over them needs two).
N_CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1


def wait_for(condition, timeout_s: float = THREAD_WAIT_S) -> None:
    """Poll ``condition`` (real time) until true; fail after ``timeout_s``."""
    import time

    t_end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < t_end, "the loop thread did not get there in time"
        time.sleep(0.001)


def let_time_pass_in_a_thread(clock, until):
    """A thread that lets virtual time pass (a period at a time) until ``until()``: on
    a virtual clock the loop ticks inside whoever sleeps, so this stands for a procedure
    waiting while the test's thread acts."""

    def run():
        while not until():
            clock.sleep(PERIOD)

    t = threading.Thread(target=run, name="time-passes", daemon=True)
    t.start()
    return t


def test_deadlines_do_not_drift_over_n_ticks_even_with_slow_io():
    # Each read costs 7 ms of (virtual) time: "work then sleep(period)" would drift 7 ms
    # per tick; the deadline loop must not.
    rig = make_rig(clock=VirtualClock(start_s=12.5), on_read=lambda p: p.clock.advance(0.007))
    loop = ZLoop(rig)
    n = 1000
    loop.run_ticks(n + 1)
    h = loop.history()
    assert h["deadline_s"][-1] - h["deadline_s"][0] == pytest.approx(n * PERIOD, abs=1e-9)
    np.testing.assert_allclose(np.diff(h["deadline_s"]), PERIOD, rtol=1e-9)
    np.testing.assert_array_equal(h["t_s"], h["deadline_s"])  # every tick starts on time
    assert loop.health()["overruns"] == 0
    assert loop.health()["jitter_max_s"] == 0.0
    assert loop.health()["period_mean_s"] == pytest.approx(PERIOD)


def test_an_overrun_is_counted_and_skipped_without_catch_up_burst(caplog):
    state = {"n": 0}

    def slow_once(plant):
        state["n"] += 1
        if state["n"] == 10:
            plant.clock.advance(2.5 * PERIOD)  # this tick's I/O takes 2.5 periods

    rig = make_rig(on_read=slow_once)
    loop = ZLoop(rig)
    with caplog.at_level("WARNING", logger="afm_lab.zcontrol"):
        loop.run_ticks(30)
        assert not caplog.records  # aggregated: no line before the interval has passed
        h = loop.history()
        loop.stop()
    assert [r.getMessage() for r in caplog.records] == [
        "Z loop stopped: 1 overrun in 30 ticks (0.9 s; 1 deadline skipped), worst 45.0 ms late"
    ]
    # Tick index 9 (due at 9 periods) runs 2.5 periods; tick index 10, due at 10
    # periods, starts at 11.5: late by 1.5 periods -> overrun; deadline 11 is skipped.
    assert h["jitter_s"][10] == pytest.approx(1.5 * PERIOD)
    assert h["overrun"][10]
    assert loop.report().overruns == 1 and loop.report().missed_ticks == 1
    np.testing.assert_allclose(h["deadline_s"][11] - h["deadline_s"][10], 2 * PERIOD)
    # No burst: one tick per grid deadline, only the late one is off its deadline, and
    # the loop is back on time at once (a catch-up would run missed ticks back to back).
    assert np.all(np.diff(h["deadline_s"]) >= PERIOD - 1e-12)
    assert np.count_nonzero(h["jitter_s"] > 1e-12) == 1
    assert h["t_s"][11] == pytest.approx(12 * PERIOD)
    k = np.round(h["deadline_s"] / PERIOD)
    np.testing.assert_allclose(h["deadline_s"], k * PERIOD, atol=1e-12)


def test_run_for_covers_every_deadline_and_ends_the_clock_at_the_end():
    rig = make_rig()
    loop = ZLoop(rig)
    rep = loop.run_for(3.0)
    assert rep.ticks == 100
    assert rig.clock.now() == pytest.approx(3.0)
    rep = loop.run_for(1.5)  # continues on the same grid
    assert rep.ticks == 150
    np.testing.assert_allclose(np.diff(loop.history()["t_s"]), PERIOD, rtol=1e-9)
    assert set(loop.history()) == set(HISTORY_FIELDS)
    last = loop.history(last_n=10)
    assert len(last["t_s"]) == 10 and last["t_s"][-1] == loop.history()["t_s"][-1]
    with pytest.raises(InputError):
        loop.history(last_n=-1)


def test_history_keeps_the_newest_ticks_when_full():
    loop = ZLoop(make_rig(), history_max_ticks=5000)
    loop.run_ticks(12_000)
    h = loop.history()
    assert 2500 <= len(h["t_s"]) <= 5000
    assert h["t_s"][-1] == pytest.approx(11_999 * PERIOD)
    np.testing.assert_allclose(np.diff(h["t_s"]), PERIOD, rtol=1e-9)
    assert loop.report().ticks == 12_000


def test_closed_loop_holds_the_setpoint_against_drift_and_open_loop_does_not():
    drift = max(LAB.drift_nm_per_s_range)
    closed = make_rig(drift_nm_per_s=drift)
    loop = ZLoop(closed)
    rep = loop.run_for(120.0)
    # Type-1 loop against a ramp: constant lag of drift / (K ki) in gap; bound 0.3 nm.
    err_nm = loop.history()["error_v"] / closed.daq.v_per_nm
    assert np.max(np.abs(err_nm)) < 0.3
    assert rep.z_travel_nm == pytest.approx(drift * 120.0, rel=0.02)
    assert rep.overruns == 0 and rep.fault is None

    open_rig = make_rig(drift_nm_per_s=drift)
    loop_open = ZLoop(open_rig)
    loop_open.hold()
    loop_open.run_for(60.0)
    open_err_nm = loop_open.history()["error_v"][-1] / open_rig.daq.v_per_nm
    assert open_err_nm == pytest.approx(-drift * 60.0, rel=0.02)


def test_step_changes_the_gap_then_the_integrator_removes_it():
    rig = make_rig()
    loop = ZLoop(rig)
    loop.run_for(1.0)
    gap_before = rig.daq.gap_nm()
    loop.step_nm(0.75)
    loop.run_ticks(1)
    assert rig.daq.gap_nm() == pytest.approx(gap_before - 0.75, abs=1e-9)
    loop.run_for(60.0)
    assert rig.daq.gap_nm() == pytest.approx(gap_before, abs=0.01)


def test_threaded_stop_from_another_thread_twice_holds_the_last_z():
    rig = make_rig(drift_nm_per_s=0.2)
    loop = ZLoop(rig)
    loop.start()
    passer = let_time_pass_in_a_thread(rig.clock, lambda: not loop.running)
    wait_for(lambda: loop.ticks >= 500)
    reports = []
    stopper = threading.Thread(target=lambda: reports.append(loop.stop()))
    stopper.start()
    stopper.join(THREAD_WAIT_S)
    assert not stopper.is_alive()
    assert not loop.running
    passer.join(THREAD_WAIT_S)
    again = loop.stop()
    assert again is reports[0]
    n_writes = len(rig.daq.writes)
    rig.clock.advance(10.0)
    assert len(rig.daq.writes) == n_writes  # nothing writes after stop
    assert rig.daq.z_v == again.last_output_v != 0.0
    assert not loop.controller.enabled
    assert again.ticks >= 500


def test_halt_holds_z_at_once_and_the_report_comes_with_the_next_stop():
    # STOP's safe state halts the loops without copying their history (a long one takes
    # hundreds of ms to copy); the report is built when stop() is asked for it.
    rig = make_rig(drift_nm_per_s=0.2)
    loop = ZLoop(rig)
    loop.run_ticks(50)
    loop.halt()
    assert not loop.running and not loop.controller.enabled
    assert loop._report is None  # not built by halt
    n_writes, z_v = len(rig.daq.writes), rig.daq.z_v
    loop.halt()  # idempotent: no second hold write
    assert len(rig.daq.writes) == n_writes
    report = loop.stop()
    assert report.ticks == 50 and report.last_output_v == z_v
    assert len(rig.daq.writes) == n_writes  # stop after halt holds nothing again
    assert loop.stop() is report
    loop.start()  # a restart runs and is held again by the next halt
    loop.run_ticks(3)
    loop.halt()
    assert loop.stop().ticks == 53


def test_stop_from_inside_the_loop_thread_does_not_deadlock():
    holder = {}

    def stop_now(plant):
        if plant.reads == 50:
            holder["report"] = holder["loop"].stop()

    rig = make_rig(on_read=stop_now)
    loop = ZLoop(rig)
    holder["loop"] = loop
    loop.start()
    let_time_pass_in_a_thread(rig.clock, lambda: not loop.running).join(THREAD_WAIT_S)
    assert not loop.running
    assert holder["report"].ticks == 49
    assert loop.stop() is holder["report"]


def test_a_daq_fault_stops_the_loop_and_holds_z():
    def fail(plant):
        if plant.reads == 20:
            raise InstrumentError("AI read failed")

    rig = make_rig(drift_nm_per_s=0.2, on_read=fail)
    loop = ZLoop(rig)
    loop.start()
    with pytest.raises(InstrumentError):  # raised in the thread whose sleep ran the tick
        while loop.running:
            rig.clock.sleep(PERIOD)
    rep = loop.stop()
    assert rep.ticks == 19
    assert "AI read failed" in rep.fault and loop.fault == rep.fault
    assert rep.settings["z_resolution_nm"] == z_resolution_nm()
    assert rig.daq.z_v == rep.last_output_v
    with pytest.raises(InstrumentError):  # run_for raises it in the caller's thread
        ZLoop(make_rig(on_read=fail)).run_for(5.0)


def test_wall_clock_thread_runs_and_reports_health():
    import sys

    rig = make_rig(clock=WallClock())
    loop = ZLoop(rig, ZController.default(0.01))
    before = sys.getswitchinterval()
    loop.start()
    assert sys.getswitchinterval() == pytest.approx(min(before, 5e-4))  # GIL handed back fast
    rig.clock.sleep(0.25)
    wait_for(lambda: loop.ticks >= 3)  # ~25 by now, unless the machine is swamped
    rep = loop.stop()
    assert sys.getswitchinterval() == before
    assert rep.ticks >= 3
    health = loop.health()
    assert set(health) >= {"period_mean_s", "jitter_p50_s", "jitter_p99_s", "jitter_max_s", "overruns",
                           "period_p99_error_ms", "period_max_error_ms", "overruns_recent", "last_overrun_s"}
    assert 0.0 <= health["period_p99_error_ms"] <= health["period_max_error_ms"]
    assert health["overruns_recent"] <= health["overruns"] == rep.overruns
    assert np.isfinite(rep.period_mean_s) and rep.jitter_max_s >= 0.0


@pytest.mark.skipif(N_CPUS < 2, reason="one waiting thread per CPU needs two CPUs")
def test_a_loop_spread_over_the_cpus_ticks_each_deadline_once_and_restores_the_switch_interval_once():
    """``spread_over_cpus`` (the loop's own process): one waiting thread per CPU, the
    thread init (switch interval, slice) run in each; the interval saved once, so the
    stop restores the caller's, not the lowered one."""
    import sys

    rig = make_rig(clock=WallClock())
    loop = ZLoop(rig, ZController.default(0.01), spread_over_cpus=True, latency_slice_s=1e-4)
    caller_interval = sys.getswitchinterval()
    sys.setswitchinterval(5e-3)  # above the loop's: a second save would keep the lowered one
    try:
        loop.start()
        try:
            assert sys.getswitchinterval() == pytest.approx(5e-4)
            wait_for(lambda: loop.ticks >= 20)
            priority = loop.health()["thread_priority"]
        finally:
            rep = loop.stop()
        assert sys.getswitchinterval() == pytest.approx(5e-3)
    finally:
        sys.setswitchinterval(caller_interval)
    assert priority.endswith(f"woken on {N_CPUS} CPUs") and " / " not in priority  # one answer for all
    h = loop.history()
    assert rep.ticks == h["t_s"].size >= 20
    assert np.all(np.diff(h["deadline_s"]) > 0)  # no deadline ticked twice
    assert rig.daq.z_v == rep.last_output_v


def test_loop_checks_channels_period_and_narrows_limits_to_the_daq():
    rig = make_rig()
    with pytest.raises(InputError):
        ZLoop(rig, ZController.default(0.03), period_s=0.01)
    rig.error_channel = "ai7"
    with pytest.raises(InputError):
        ZLoop(rig)
    rig = make_rig()
    rig.daq.output_range_v = lambda ch: (-2.0, 3.0)
    loop = ZLoop(rig)
    assert loop.controller.output_limits_v == (-2.0, 3.0)
    assert loop.z_resolution_nm == z_resolution_nm()
    with pytest.raises(InputError):
        loop.run_for(float("nan"))


def test_virtual_clock_runs_are_deterministic_in_the_thread_and_in_run_ticks():
    direct = ZLoop(make_rig(drift_nm_per_s=0.2))
    direct.run_ticks(3000)
    threaded_rig = make_rig(drift_nm_per_s=0.2)
    threaded = ZLoop(threaded_rig)
    threaded.start()
    other = threading.Thread(target=threaded.run_ticks, args=(3000,))  # the same sleeps, another thread
    other.start()
    other.join(THREAD_WAIT_S)
    threaded.stop()
    a, b = direct.history(), threaded.history()
    for name in ("t_s", "deadline_s", "error_v", "filtered_error_v", "output_v", "jitter_s"):
        np.testing.assert_array_equal(a[name], b[name][:3000])


def test_realtime_priority_is_asked_for_in_the_loop_thread_only():
    import os

    seen = []
    rig = make_rig(clock=WallClock(), on_read=lambda p: seen.append(os.sched_getscheduler(0)))
    loop = ZLoop(rig, ZController.default(0.01), realtime_priority=5)
    loop.start()
    rig.clock.sleep(0.1)
    wait_for(lambda: loop.ticks >= 2)  # the thread has set its priority and read
    prio = loop.health()["thread_priority"]
    loop.stop()
    assert prio in ("normal", "SCHED_FIFO 5")
    assert seen and all(p == (os.SCHED_FIFO if prio == "SCHED_FIFO 5" else os.SCHED_OTHER) for p in seen)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the caller's thread is untouched
    # A virtual clock never asks; bad priorities are refused.
    vloop = ZLoop(make_rig(), realtime_priority=5)
    vloop.run_ticks(3)
    assert vloop.health()["thread_priority"] == "caller"
    with pytest.raises(InputError):
        ZLoop(make_rig(), realtime_priority=0)


def _tick_changes(h) -> np.ndarray:
    return np.abs(np.diff(h["output_v"]))


@pytest.mark.parametrize("new", [
    lambda kp, ki: ZController.from_pi(3 * kp, 0.25 * ki, PERIOD),
    lambda kp, ki: ZController.from_tf([kp, 4 * ki], [1.0, 0.0], PERIOD),  # a PI as a transfer function
    lambda kp, ki: ZController.from_tf([0.1 * kp, kp, ki], [0.2, 1.0, 0.0], PERIOD),  # PI with a lag pole
])
def test_set_controller_while_running_is_bumpless_and_in_effect_afterwards(new):
    # Against drift the loop's output keeps changing; the switch must not add a jump.
    rig = make_rig(drift_nm_per_s=max(LAB.drift_nm_per_s_range))
    loop = ZLoop(rig)
    kp0, ki0 = loop.controller.kp, loop.controller.ki
    loop.run_for(20.0)
    loop.step_nm(0.5)  # a step in effect carries over
    loop.run_for(5.0)
    normal = float(np.max(_tick_changes(loop.history(last_n=100))))
    ctl = new(kp0, ki0)
    n_before = loop.ticks
    loop.set_controller(ctl)
    assert loop.status()["controller_pending"]  # waits for the next tick boundary
    assert loop.status()["controller"]["kp"] == kp0
    loop.run_ticks(50)
    h = loop.history()
    around = h["output_v"][n_before - 1 : n_before + 50]
    # The switch tick outputs the previous output (|dz| within one tick's normal change);
    # afterwards Z moves at the new controller's pace (here up to 4x the integral gain),
    # never by the controller's whole contribution (about 500x a tick's change here).
    assert abs(around[1] - around[0]) <= normal
    assert np.max(np.abs(np.diff(around))) <= 5 * normal
    assert abs(around[0] - h["step_v"][-1]) > 100 * normal  # what a restart from rest would jump
    st = loop.status()
    assert not st["controller_pending"] and loop.controller is ctl
    assert st["controller"] == ctl.settings() and st["controller"]["num"] == list(map(float, ctl.num))
    assert h["step_v"][-1] == pytest.approx(0.5 / ctl.nm_per_v)
    assert h["enabled"][-1]
    # the new gains act: the closed loop still removes the drift error
    loop.run_for(60.0)
    err_nm = loop.history(last_n=100)["error_v"] / rig.daq.v_per_nm
    assert np.max(np.abs(err_nm)) < 1.0
    assert loop.stop().settings["num"] == list(map(float, ctl.num))


def test_set_controller_pi_integral_is_previous_output_minus_kp_e():
    rig = make_rig(drift_nm_per_s=max(LAB.drift_nm_per_s_range))
    loop = ZLoop(rig)
    loop.run_for(10.0)
    last_v = loop.controller.last_output_v
    ctl = ZController.from_pi(2 * loop.controller.kp, loop.controller.ki, PERIOD)
    loop.set_controller(ctl)
    loop.run_ticks(1)
    h = loop.history(last_n=1)
    # the switch tick outputs the previous output; its control part is kp e + ki x with
    # the integral lined up as (previous output - step - kp e) / ki
    assert h["output_v"][0] == pytest.approx(last_v, abs=1e-12)
    e_c = h["filtered_error_v"][0] - ctl.reference_v
    x_after = float(ctl._x[0])
    x_switch = x_after - ctl.ss.b[0] * e_c
    assert ctl.ss.c[0] * x_switch + ctl.kp * e_c == pytest.approx(last_v - h["step_v"][0], abs=1e-12)


def test_set_controller_keeps_hold_and_refuses_another_period_or_a_non_controller():
    rig = make_rig()
    loop = ZLoop(rig)
    loop.run_for(2.0)
    loop.hold()
    loop.run_ticks(2)
    held_v = loop.controller.last_output_v
    before = loop.controller
    with pytest.raises(InputError) as err:
        loop.set_controller(ZController.default(2 * PERIOD))
    assert err.value.field == "period_s" and "restart" in str(err.value)
    with pytest.raises(InputError) as err:
        loop.set_controller({"kp": 1.0})  # type: ignore[arg-type]
    assert err.value.field == "controller"
    assert loop.controller is before and not loop.status()["controller_pending"]
    ctl = ZController.from_pi(0.1, 0.2, PERIOD)
    loop.set_controller(ctl)
    loop.run_ticks(5)
    assert loop.controller is ctl and not ctl.enabled  # still held, Z where it was
    np.testing.assert_allclose(loop.history(last_n=5)["output_v"], held_v, atol=1e-12)
    loop.enable()
    loop.run_ticks(1)
    assert loop.history(last_n=1)["output_v"][0] == pytest.approx(held_v, abs=1e-12)  # bumpless enable
    # applied just before a stop: in effect (held) once stopped, nothing left pending
    late = ZController.from_pi(0.15, 0.25, PERIOD)
    loop.set_controller(late)
    loop.stop()
    assert loop.controller is late and not late.enabled and not loop.status()["controller_pending"]
    assert late.last_output_v == pytest.approx(ctl.last_output_v)
    # stopped: in effect at once
    other = ZController.from_pi(0.2, 0.3, PERIOD)
    loop.set_controller(other)
    assert loop.controller is other and loop.status()["controller"]["kp"] == 0.2
    assert other.last_output_v == pytest.approx(late.last_output_v)
