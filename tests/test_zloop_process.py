"""The Z loop in a process of its own (``zcontrol.loop_process``): the ticks run in the
host process on the wall clock, the parent's API is ``ZLoop``'s, the boundary holds
(the loop ticks while this process holds the GIL for 2 s, telemetry is complete and in
order, a kill -9 of the parent leaves Z in the configured safe state)."""

from __future__ import annotations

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
        print(loop.process_pid, loop.ticks, flush=True)
        time.sleep(600)

    if __name__ == "__main__":
        main()
''')


@pytest.mark.parametrize("safe_state", ["hold", "withdraw"])
def test_kill_9_of_the_gui_side_leaves_z_in_the_configured_safe_state(servers, tmp_path, safe_state):
    script = tmp_path / "gui_side.py"
    script.write_text(PARENT_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), servers.resources["daq"], safe_state],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        child_pid, ticks = (int(x) for x in line.split())
        assert ticks >= 3
        assert servers.plant.z_command_v == pytest.approx(0.5, abs=1e-3)
        proc.kill()  # SIGKILL: no atexit, no shutdown; only the pipe's EOF tells the host
        proc.wait(10)
        # the host notices, holds, withdraws when configured, closes its session and exits
        assert _gone(child_pid, 20.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    z_v = servers.plant.z_command_v
    if safe_state == "hold":
        assert z_v == pytest.approx(0.5, abs=1e-3)
    else:
        lo_v, _hi = z_command_limits_v()
        assert z_v == pytest.approx(max(lo_v, -10.0), abs=1e-3)  # the retracted end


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
