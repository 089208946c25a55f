"""The Z loop in a process of its own (``zcontrol.loop_process``): the ticks run in the
host process on the wall clock, the parent's API is ``ZLoop``'s, the boundary holds
(the loop ticks while this process holds the GIL for 2 s, telemetry is complete and in
order, a kill -9 of the parent leaves Z in the configured safe state)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from afm_lab.clock import VirtualClock, WallClock
from afm_lab.errors import Cancelled, InputError, LimitExceeded
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.sim.plant.z_bridge import RING_ENTRIES, ZBridge, ZBridgeView, error_from_mean_square
from afm_lab.zcontrol import ProcessZLoop, ZController, ZLoop, new_zloop, z_command_limits_v
from afm_lab.zcontrol import loop_process
from afm_lab.zcontrol.loop_process import LoopProcessError, close_host, host_for, supported

PERIOD_S = 0.03


@pytest.fixture
def wall_rig():
    rig = build_sim_rig(clock=WallClock(), plant={"tail_periods": 1, "settle_tol_norm": 1e-4})
    try:
        yield rig
    finally:
        rig.close()


def _busy(seconds: float) -> None:
    """Hold this process's GIL (pure Python, no call that releases it)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def test_new_zloop_runs_a_wall_clock_sim_loop_in_its_own_process_and_a_virtual_one_here(wall_rig):
    loop = new_zloop(wall_rig, ZController.from_pi(0.05, 0.04))
    assert isinstance(loop, ProcessZLoop) and loop.process_pid != os.getpid()
    assert isinstance(new_zloop(wall_rig, ZController.from_pi(0.05, 0.04), host="thread"), ZLoop)
    vrig = build_sim_rig(clock=VirtualClock())
    try:
        assert not supported(vrig)
        assert type(new_zloop(vrig, ZController.from_pi(0.05, 0.04))) is ZLoop
        with pytest.raises(InputError) as err:
            new_zloop(vrig, ZController.from_pi(0.05, 0.04), host="process")
        assert err.value.field == "loop_host"
        with pytest.raises(InputError) as err:
            new_zloop(vrig, host="elsewhere")
        assert err.value.field == "loop_host" and "auto, process, thread" in str(err.value)
    finally:
        vrig.close()


@pytest.mark.skipif(not hasattr(os, "getsid"), reason="sessions are a POSIX notion")
def test_the_host_stays_in_its_parents_session_as_its_child(wall_rig):
    """In the parent's scheduling group (loop_process.HOST_OWN_SESSION: alone in a group
    of its own the loop was starved for up to 100 ms now and then under load)."""
    assert loop_process.HOST_OWN_SESSION is False
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    try:
        pid = loop.process_pid
        assert os.getsid(pid) == os.getsid(0) and os.getpgid(pid) == os.getpgid(0)
        with open(f"/proc/{pid}/stat") as f:  # the field after the name in parentheses
            assert int(f.read().rsplit(")", 1)[1].split()[1]) == os.getpid()
        priority = loop.health()["thread_priority"]
        assert "slice" in priority and "own session" not in priority
        if sys.platform.startswith("linux"):  # its OS name, for ps / top / pgrep
            with open(f"/proc/{pid}/comm") as f:
                assert f.read().strip() == loop_process.HOST_NAME
        n_cpus = len(os.sched_getaffinity(pid)) if hasattr(os, "sched_getaffinity") else 1
        assert loop_process.HOST_SPREAD is True  # one waiting thread per CPU: see its comment
        assert priority.endswith(f"woken on {n_cpus} CPUs") if n_cpus > 1 else "woken" not in priority
        if n_cpus > 1:  # the waiting threads pinned one to each CPU; every other thread of the host free
            allowed = [_cpus_allowed(pid, tid) for tid in os.listdir(f"/proc/{pid}/task")]
            pinned = sorted((a for a in allowed if len(a) == 1), key=min)
            assert pinned == [{c} for c in sorted(os.sched_getaffinity(pid))]
            assert all(a == os.sched_getaffinity(pid) for a in allowed if len(a) > 1) and len(allowed) > n_cpus
    finally:
        loop.halt()


def _cpus_allowed(pid: int, tid: str) -> set[int]:
    """The CPUs thread ``tid`` of process ``pid`` may run on (Linux /proc)."""
    with open(f"/proc/{pid}/task/{tid}/status") as f:
        line = next(x for x in f if x.startswith("Cpus_allowed_list:"))
    cpus: set[int] = set()
    for part in line.split(":", 1)[1].strip().split(","):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def test_own_session_makes_a_child_a_session_leader_and_refuses_quietly_when_it_cannot():
    code = "from afm_lab.zcontrol import sched, loop_process; import os; " \
           "print(sched.in_own_session(), sched.own_session(), os.getsid(0) == os.getpid(), sched.own_session(), " \
           "loop_process.HOST_SPIN_S)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    # a leader already cannot make another session: still True, nothing raised; the host
    # does not spin before its deadlines (a spinning thread waits for the scheduler's tick)
    assert out.stdout.split() == ["False", "True", "True", "True", "0.0"]


def test_the_loop_keeps_its_deadline_while_this_process_holds_the_gil_for_2_s(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    try:
        time.sleep(0.2)
        before = loop.ticks
        _busy(2.0)
        during = loop.ticks - before
    finally:
        report = loop.stop()
    # 2 s / 30 ms = 66.7 deadlines; a thread of this process would have had none of them.
    assert during >= 60, during
    assert report.fault is None and report.ticks >= during


def test_telemetry_is_complete_in_order_and_on_the_deadline_grid(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    time.sleep(1.0)
    report = loop.stop()
    h = loop.history()
    n = report.ticks
    assert n >= 25 and all(len(h[name]) == n for name in h)
    assert np.all(np.diff(h["t_s"]) > 0) and np.all(np.diff(h["deadline_s"]) > 0)
    grid = (h["deadline_s"] - h["deadline_s"][0]) / PERIOD_S
    assert np.allclose(grid, np.round(grid), atol=1e-6)  # every deadline on the grid
    skipped = int(np.round(grid[-1])) + 1 - n
    assert skipped == loop.health()["missed_ticks"]  # any deadline missing is counted
    assert np.all(h["z_written_s"] >= h["t_s"])
    assert report.overruns == loop.health()["overruns"]


def test_operator_actions_and_refusals_cross_the_boundary(wall_rig):
    plant = wall_rig.plant
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.0, 1e-6), initial_output_v=0.1)
    loop.hold()
    loop.start(enabled=False)  # held: the step alone moves Z
    try:
        assert not loop.controller.enabled and loop.controller.last_output_v == pytest.approx(0.1)
        total_v = loop.step_nm(10.0)
        assert total_v == pytest.approx(10.0 / loop.controller.nm_per_v)
        deadline = time.perf_counter() + 2.0
        while abs(plant.z_command_v - (0.1 + total_v)) > 1e-9 and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert plant.z_command_v == pytest.approx(0.1 + total_v)  # the plant got the child's write
        loop.set_reference_v(0.01)
        assert loop.controller.reference_v == pytest.approx(0.01)
        loop.set_controller(ZController.from_pi(0.0, 2e-6))  # in effect at the next tick
        deadline = time.perf_counter() + 2.0
        while loop.status()["controller"]["ki"] != pytest.approx(2e-6) and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert loop.status()["controller"]["ki"] == pytest.approx(2e-6)
        with pytest.raises(InputError) as err:  # refused in the child, raised here with its fields
            loop.set_controller(ZController.from_pi(0.0, 1e-6, period_s=0.01))
        assert err.value.field == "period_s"
        with pytest.raises(LimitExceeded):
            loop.step_nm(1e9)
    finally:
        loop.stop()


def test_stop_cancels_the_ticks_and_a_procedure_cannot_restart_them(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    time.sleep(0.2)
    assert wall_rig.ownership.holders() == {"z": "the Z loop"}
    wall_rig.ownership.cancel_all()
    loop.halt()
    assert not loop.running and not loop.controller.enabled
    ticks = loop.ticks
    time.sleep(0.2)
    assert loop.ticks == ticks
    with pytest.raises(Cancelled):
        loop.ensure_running()
    assert wall_rig.ownership.holders() == {}


def test_a_dead_host_is_a_fault_not_a_hang(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    os.kill(loop.process_pid, signal.SIGKILL)
    time.sleep(0.3)
    assert not loop.running
    assert loop.fault is not None and "LoopProcessError" in loop.fault
    with pytest.raises(LoopProcessError):
        loop.health()
    loop.halt()  # still safe to call
    close_host(wall_rig)
    assert host_for(wall_rig).alive  # the next loop gets a new host
    again = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    again.start()
    time.sleep(0.2)
    assert again.stop().ticks >= 3


def test_closing_the_rig_ends_the_host_process(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    pid = loop.process_pid
    wall_rig.close()
    assert _gone(pid, 10.0)
    assert not loop.running and loop.fault is None  # closed, not failed
    assert loop.report().fault is None


def _gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split(")")[-1].split()[0] == "Z":  # a zombie has ended
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


PARENT_SCRIPT = textwrap.dedent('''
    import sys, time
    from afm_lab.clock import WallClock
    from afm_lab.instruments.base import Rig
    from afm_lab.instruments.visa_daq import VisaDaq
    from afm_lab.zcontrol import ProcessZLoop, ZController

    def main():
        daq = VisaDaq(sys.argv[1], {"visa_library": "@py", "timeout_s": 10.0})
        rig = Rig(generator=None, digitizer=None, daq=daq, clock=WallClock(), backend="visa",
                  safe_state=sys.argv[2])
        daq.write(rig.z_channel, 0.5)
        loop = ProcessZLoop(rig, ZController.from_pi(0.05, 0.04))
        loop.hold()
        loop.start(enabled=False)  # held at 0.5 V: the safe state's effect is plain
        time.sleep(0.3)
        ticks = loop.ticks
        if sys.argv[3] == "withdrawn":  # this side withdrew Z itself, then dies
            loop.halt()
            daq.write(rig.z_channel, -4.0)
        print(loop.process_pid, ticks, flush=True)
        time.sleep(600)

    if __name__ == "__main__":
        main()
''')


@pytest.mark.parametrize("safe_state, before", [("hold", "running"), ("withdraw", "running"),
                                                ("withdraw", "withdrawn")])
def test_kill_9_of_the_gui_side_leaves_z_in_the_configured_safe_state(servers, tmp_path, safe_state, before):
    """``withdrawn``: the GUI side had retracted Z past the loop's last output before it
    died: the host's withdraw starts from the read-back, it never pushes Z back out."""
    script = tmp_path / "gui_side.py"
    script.write_text(PARENT_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), servers.resources["daq"], safe_state, before],
                            stdout=subprocess.PIPE, text=True)
    seen: list[float] = []
    try:
        line = proc.stdout.readline()
        child_pid, ticks = (int(x) for x in line.split())
        assert ticks >= 3
        expected_v = -4.0 if before == "withdrawn" else 0.5
        assert servers.plant.z_command_v == pytest.approx(expected_v, abs=1e-3)
        proc.kill()  # SIGKILL: no atexit, no shutdown; only the pipe's EOF tells the host
        proc.wait(10)
        # the host notices, holds, withdraws when configured, closes its session and exits
        deadline = time.monotonic() + 20.0
        while not _gone(child_pid, 0.01) and time.monotonic() < deadline:
            seen.append(servers.plant.z_command_v)
        assert _gone(child_pid, 0.01)
    finally:
        if proc.poll() is None:
            proc.kill()
    z_v = servers.plant.z_command_v
    lo_v, _hi = z_command_limits_v()
    if safe_state == "hold":
        assert z_v == pytest.approx(0.5, abs=1e-3)
    else:
        assert z_v == pytest.approx(max(lo_v, -10.0), abs=1e-3)  # the retracted end
    if before == "withdrawn":
        assert max(seen, default=z_v) <= -4.0 + 1e-3  # never back towards the sample


def test_bridge_delivers_z_commands_in_order_and_counts_overwritten_ones():
    bridge = ZBridge()
    try:
        view = ZBridgeView(bridge.name, WallClock(), seed=1)
        bridge.publish(1.5, 0.25, 2.0, 0.3, 0.0, False)
        assert view.published()[:2] == (1.5, 0.25)
        assert view.daq_error_signal_v() == pytest.approx(error_from_mean_square(0.25, 2.0, 0.3, 0.0, None))
        for v in (0.1, 0.2, 0.3):
            view.set_z_command_v(v)
        got = bridge.drain()
        assert [v for _t, v in got] == [0.1, 0.2, 0.3] and got[0][0] <= got[1][0] <= got[2][0]
        assert bridge.drain() == []
        for k in range(RING_ENTRIES + 5):
            view.set_z_command_v(k * 1e-4)
        got = bridge.drain()
        assert len(got) == RING_ENTRIES and got[-1][1] == pytest.approx((RING_ENTRIES + 4) * 1e-4)
        assert bridge._lost == 5
        view.close()
    finally:
        bridge.close()


def test_a_plant_whose_time_stands_still_makes_the_error_read_time_out():
    """A stopped virtual AFM (SIGSTOP of its process, or hung; the host goes on) is an
    instrument that stopped answering, not a frozen error to integrate."""
    from afm_lab.errors import InstrumentTimeout
    from afm_lab.sim.plant.z_bridge import PLANT_STALE_S

    bridge = ZBridge()
    clock = VirtualClock()
    try:
        view = ZBridgeView(bridge.name, clock, seed=1)
        bridge.publish(1.0, 0.25, 2.0, 0.3, 0.0, False)
        view.daq_error_signal_v()
        clock.sleep(PLANT_STALE_S * 0.9)
        view.daq_error_signal_v()  # slow, not stopped
        clock.sleep(PLANT_STALE_S * 0.2)
        with pytest.raises(InstrumentTimeout, match="has not moved"):
            view.daq_error_signal_v()
        bridge.publish(1.1, 0.25, 2.0, 0.3, 0.0, False)  # going again
        view.daq_error_signal_v()
        clock.sleep(PLANT_STALE_S * 0.9)
        view.daq_error_signal_v()
        view.close()
    finally:
        bridge.close()


def test_a_loop_whose_plant_stops_faults_and_holds_z(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    try:
        time.sleep(0.3)
        assert loop.running and loop.fault is None
        wall_rig.plant.stop_pacer()  # the plant publishes no more (as if its process stopped)
        # A read on this side would integrate the plant lazily again: none is made here.
        deadline = time.monotonic() + 30
        while loop.fault is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert loop.fault is not None and "has not moved" in loop.fault
        assert not loop.running
        z = loop.controller.last_output_v
        time.sleep(0.3)
        assert loop.controller.last_output_v == z and not loop.controller.enabled  # held
    finally:
        loop.halt()


def test_the_gui_runs_its_loop_in_the_host_and_survives_the_host_dying(qtbot, tmp_path):
    from afm_lab.ui.drive_panel import DrivePanel
    from afm_lab.ui.z_panel import ZPanel
    from gui_window import open_window

    w = open_window(qtbot, tmp_path, (("drive", DrivePanel), ("z", ZPanel)))
    try:
        z = w.show_panel("z")
        z.form.revalidate()
        z.start_loop()
        loop = w.session.zloop
        assert isinstance(loop, ProcessZLoop)  # the GUI's rig wraps its instruments: still its own process
        qtbot.waitUntil(lambda: loop.ticks >= 5, timeout=30000)
        os.kill(loop.process_pid, signal.SIGKILL)
        qtbot.wait(600)  # the panel's refreshes meet the dead host: no exception escapes
        assert not loop.running and "LoopProcessError" in (loop.fault or "")
        z.stop_loop()
        qtbot.wait(200)
        assert loop.report().fault is not None
    finally:
        w.close()


def test_make_safe_withdraws_when_the_host_is_dead(wall_rig):
    from afm_lab.experiments.safety import make_safe

    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04), initial_output_v=0.5)
    loop.hold()
    loop.start(enabled=False)
    time.sleep(0.2)
    os.kill(loop.process_pid, signal.SIGKILL)
    time.sleep(0.2)
    done = make_safe(wall_rig, loop, safe_state="withdraw")
    assert not str(done.get("withdraw", "")).startswith("error"), done
    lo_v, _hi = z_command_limits_v()
    assert wall_rig.z_output_v() == pytest.approx(max(lo_v, -10.0), abs=1e-3)
    assert loop not in wall_rig.ownership.loops


def test_a_reply_left_unread_does_not_answer_the_next_call(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    try:
        host = loop._host
        with host._lock:  # a call interrupted after its request was sent (Ctrl-C): its reply stays unread
            host._conn.send((next(host._seq), loop._id, "loop", "ticks", (), {}))
        assert loop.controller.enabled is True
        assert isinstance(loop.status(), dict) and isinstance(loop.ticks, int)
    finally:
        loop.stop()


def test_the_host_ignores_ctrl_c_and_a_hung_host_does_not_hold_up_stop(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    os.kill(loop.process_pid, signal.SIGINT)  # the terminal's Ctrl-C reaches it too: ignored, the parent decides
    time.sleep(0.2)
    ticks = loop.ticks
    time.sleep(0.2)
    assert loop.running and loop.ticks > ticks
    os.kill(loop.process_pid, signal.SIGSTOP)  # hung
    try:
        t0 = time.perf_counter()
        wall_rig.ownership.cancel_all()  # STOP
        assert time.perf_counter() - t0 < 2.0
        assert not loop.running
    finally:
        try:
            os.kill(loop.process_pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    loop.halt()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_or_a_hang_up_to_the_host_holds_and_ends_it(wall_rig, signum, caplog):
    """SIGHUP too: the host shares its parent's terminal, whose hang-up would otherwise
    end it without its safe state. Its safe exit says so (relayed to this process)."""
    caplog.set_level(logging.WARNING, logger="afm_lab")
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    time.sleep(0.2)
    os.kill(loop.process_pid, signum)
    assert _gone(loop.process_pid, 10.0)
    assert not loop.running
    deadline = time.monotonic() + 5.0
    while "the parent process is gone" not in caplog.text:  # the relay is asynchronous
        assert time.monotonic() < deadline, caplog.text
        time.sleep(0.05)
    loop.halt()


def test_ctrl_backslash_sigquit_does_not_end_the_host(wall_rig):
    loop = ProcessZLoop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    try:
        ticks = loop.ticks
        os.kill(loop.process_pid, signal.SIGQUIT)
        time.sleep(0.5)
        assert not _gone(loop.process_pid, 0.1) and loop.running and loop.ticks > ticks
    finally:
        loop.halt()


def test_bridge_drains_each_command_once_with_two_readers():
    import threading

    bridge = ZBridge()
    try:
        view = ZBridgeView(bridge.name, WallClock(), seed=1)
        got: list = []
        stop = threading.Event()

        def reader():
            while not stop.is_set():
                got.extend(bridge.drain())

        readers = [threading.Thread(target=reader) for _ in range(2)]
        for t in readers:
            t.start()
        for k in range(2000):
            view.set_z_command_v(k * 1e-4)
        stop.set()
        for t in readers:
            t.join()
        got.extend(bridge.drain())
        assert sorted(v for _t, v in got) == pytest.approx([k * 1e-4 for k in range(2000)])
        view.close()
    finally:
        bridge.close()


def _hosts_alive() -> list:
    import multiprocessing

    from afm_lab.zcontrol.loop_process import HOST_NAME
    return [p for p in multiprocessing.active_children() if p.name == HOST_NAME]


@pytest.mark.parametrize("close_after_s", [0.0, 0.05, 0.3])
def test_a_rig_closed_while_its_host_starts_on_a_thread_leaves_no_host(close_after_s):
    # Session.open starts the host on a thread; a session closed at once must not leave a
    # host behind (Rig.close's closers may run before the thread registers close_host).
    import threading

    from afm_lab.zcontrol.loop_process import prewarm
    before = {p.pid for p in _hosts_alive()}
    rig = build_sim_rig(clock=WallClock(), plant={"tail_periods": 1, "settle_tol_norm": 1e-4})
    thread = threading.Thread(target=prewarm, args=(rig, "process"))
    thread.start()
    time.sleep(close_after_s)
    rig.close()
    thread.join(timeout=60)
    assert not thread.is_alive()
    deadline = time.monotonic() + 10
    while [p for p in _hosts_alive() if p.pid not in before] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [p for p in _hosts_alive() if p.pid not in before] == []
    with pytest.raises(LoopProcessError, match="closed"):
        host_for(rig)


def test_gui_thread_reads_share_one_round_trip_and_an_action_makes_them_fresh(wall_rig, monkeypatch):
    import threading

    from afm_lab.zcontrol import loop_process

    loop = new_zloop(wall_rig, ZController.from_pi(0.05, 0.04))
    loop.start()
    try:
        calls = []
        real = loop._host.call
        monkeypatch.setattr(loop._host, "call", lambda *a, **k: (calls.append(a[2]), real(*a, **k))[1])
        monkeypatch.setattr(loop_process, "READ_MAX_AGE_S", 60.0)  # this test's reads: all within one age
        loop._reads_changed()
        for _ in range(5):  # what the panels and the status bar ask each refresh
            assert loop.running and loop.controller.enabled and loop.fault is None
            assert loop.ticks >= 0 and "overruns" in loop.health() and loop.saturation() is not None
            loop.status()
            loop.controller.last_output_v
            loop.history(10)  # a query, not an action: the shared reads stay
        assert calls == ["__reads__"] + ["history"] * 5
        h = loop.health()
        h["overruns"] = -1  # a caller's own copy
        assert loop.health()["overruns"] != -1

        ref_v = loop.controller.reference_v
        loop.controller.set_reference_v(ref_v + 0.01)  # an action: the next read asks again
        assert loop.controller.reference_v == pytest.approx(ref_v + 0.01)
        loop.hold()
        assert not loop.controller.enabled

        seen = []  # another thread (a procedure) asks the host each time
        del calls[:]
        t = threading.Thread(target=lambda: seen.extend([loop.running, loop.running, loop.ticks]))
        t.start()
        t.join(10)
        assert calls == ["running", "running", "ticks"] and seen[0] is True
    finally:
        loop.stop()


def test_a_dropped_loop_is_freed_at_once_and_forgotten_in_the_host_once(wall_rig):
    import gc
    import weakref

    loop = new_zloop(wall_rig, ZController.from_pi(0.05, 0.04))
    host = loop._host
    loop.start()
    for _ in range(3):  # controller actions and GUI-thread reads
        loop.controller.set_reference_v(loop.controller.reference_v)
        assert loop.running
    loop.stop()
    loop_id, ref = loop._id, weakref.ref(loop)
    gc.disable()  # freed by its reference count: no cycle through its controller
    try:
        del loop
        assert ref() is None
    finally:
        gc.enable()
    assert host._forget.count(loop_id) == 1


def test_the_safe_exit_marks_each_running_loop_faulted_before_it_holds_it():
    """A SIGTERM sent to the host alone: the parent, racing it, may still read the loop;
    it must read a fault, not a run that ended cleanly."""
    order = []

    class Loop:
        running = True

        def _record_fault(self, exc):
            order.append(("fault", type(exc).__name__, str(exc)))

        def halt(self, timeout_s):
            order.append(("halt", timeout_s))

    loop_process._safe_exit(None, {1: Loop()}, {"safe_state": "hold"})
    assert [o[0] for o in order] == ["fault", "halt"]
    assert order[0][1] == "LoopProcessError" and "ended from outside" in order[0][2] and "hold" in order[0][2]
