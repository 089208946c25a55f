"""The Z loop's boundary with the rest of the process: it keeps ticking while the main
(GUI) thread is blocked on purpose, its telemetry is complete and in order (every tick
on the deadline grid, skipped deadlines accounted for), and closing the GUI side leaves
Z in the rig's configured safe state.

The timing checks are generous counts (at least 40 of the 66 ticks of 2 s), never
durations: the speed targets live in ``benchmarks/bench_realtime.py``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from afm_lab.cli.zloop_cmds import build_zloop_sim_rig
from afm_lab.clock import VirtualClock, WallClock
from afm_lab.ui.main_window import MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session
from afm_lab.ui.z_panel import ZPanel
from afm_lab.zcontrol import ZLoop, z_command_limits_v

#: How long the main thread is kept busy (s), and the fewest ticks the loop must make
#: meanwhile (66 are due at 30 ms; the machine is shared).
BLOCK_S = 2.0
MIN_TICKS = 40


def _busy(seconds: float) -> None:
    """Pure Python for ``seconds``: holds the GIL but at the interpreter's switch
    interval, as a busy GUI callback does."""
    end = time.perf_counter() + seconds
    n = 0
    while time.perf_counter() < end:
        n += 1


def _ticks_between(loop: ZLoop, t_from_s: float, t_to_s: float) -> int:
    t = loop.history()["t_s"]
    return int(np.count_nonzero((t >= t_from_s) & (t < t_to_s)))


def check_telemetry(loop: ZLoop) -> np.ndarray:
    """The history is complete and in order: one row per tick counted, start times
    strictly increasing, every deadline on the grid of the first (a whole number of
    periods after it) and the grid gaps exactly the deadlines the loop says it skipped.
    Returns the gaps (skipped deadlines after each tick)."""
    h = loop.history()
    report = loop.report()
    assert h["t_s"].size == loop.ticks == report.ticks
    assert np.all(np.diff(h["t_s"]) > 0)
    k = (h["deadline_s"] - h["deadline_s"][0]) / loop.period_s
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    gaps = np.diff(np.round(k).astype(np.int64)) - 1
    assert np.all(gaps >= 0)
    assert int(gaps.sum()) == report.missed_ticks
    assert int(np.count_nonzero(h["overrun"])) == report.overruns
    # a deadline is skipped only after a tick that started more than a period late
    assert np.all(h["overrun"][:-1][gaps > 0])
    return gaps


# ----------------------------------------------------------------- the main thread blocked
def test_the_loop_ticks_while_the_main_thread_is_busy():
    rig = build_zloop_sim_rig(WallClock(), seed=11)
    loop = ZLoop(rig)
    try:
        loop.start()
        while loop.ticks < 3:
            time.sleep(0.01)
        t0 = rig.clock.now()
        _busy(BLOCK_S)
        t1 = rig.clock.now()
        assert loop.running and loop.fault is None
        assert _ticks_between(loop, t0, t1) >= MIN_TICKS
        loop.stop()
        check_telemetry(loop)  # on the wall clock, with whatever the machine did to it
    finally:
        loop.stop()
        rig.close()


def test_the_loop_ticks_while_a_gui_callback_blocks_the_event_loop(qtbot, tmp_path):
    from PySide6.QtCore import QTimer

    session = Session.open("sim", runs_dir=tmp_path / "runs")  # wall clock, as the GUI runs
    assert session.connected, session.message
    z = ZPanel(session)
    qtbot.addWidget(z)
    z.show()
    try:
        z.start_loop()
        loop = session.zloop
        assert loop is not None and loop.running
        qtbot.waitUntil(lambda: loop.ticks >= 3, timeout=10000)
        window: dict = {}

        def blocking_callback():
            window["from"] = session.rig.clock.now()
            _busy(BLOCK_S)  # the event loop is stuck here: no paint, no timer, no input
            window["to"] = session.rig.clock.now()

        QTimer.singleShot(0, blocking_callback)
        qtbot.waitUntil(lambda: "to" in window, timeout=20000)
        assert loop.running and loop.fault is None
        assert _ticks_between(loop, window["from"], window["to"]) >= MIN_TICKS
        z.stop_loop()  # the operator's Stop (hold Z)
        check_telemetry(loop)
    finally:
        session.shutdown()


# ----------------------------------------------------------------- telemetry
class _SlowReadOnce:
    """The DAQ, but read number ``at`` takes ``sleep_s`` of the rig's clock (a slow I/O
    call inside one tick); everything else is the DAQ's own."""

    def __init__(self, daq, clock, at: int, sleep_s: float) -> None:
        self._daq, self._clock, self._at, self._sleep_s = daq, clock, at, sleep_s
        self.reads = 0

    def read(self, channel):
        self.reads += 1
        if self.reads == self._at:
            self._clock.sleep(self._sleep_s)
        return self._daq.read(channel)

    def __getattr__(self, name):
        return getattr(self._daq, name)


def test_telemetry_is_complete_in_order_and_counts_the_skipped_deadlines():
    rig = build_zloop_sim_rig(VirtualClock(), seed=5)
    # Tick 10 (the 10th read) takes 100 ms: tick 11 starts 70 ms late (an overrun), and
    # the two deadlines gone meanwhile are skipped; the grid goes on.
    rig.daq = _SlowReadOnce(rig.daq, rig.clock, at=10, sleep_s=0.100)
    loop = ZLoop(rig)
    try:
        loop.run_ticks(40)
        loop.stop()
        gaps = check_telemetry(loop)
        report = loop.report()
        assert report.ticks == 40 and report.overruns == 1 and report.missed_ticks == 2
        h = loop.history()
        late = int(np.flatnonzero(h["overrun"])[0])
        assert late == 10  # the tick after the slow one (rows count from 0)
        assert h["jitter_s"][late] == pytest.approx(0.070, abs=1e-6)
        assert gaps[late] == 2 and int(np.count_nonzero(gaps)) == 1
        np.testing.assert_allclose(h["jitter_s"][np.arange(40) != late], 0.0, atol=1e-9)  # on time otherwise
    finally:
        loop.stop()
        rig.close()


# ----------------------------------------------------------------- closing the GUI side
def _retracted_v(rig) -> float:
    return max(z_command_limits_v()[0], rig.daq.output_range_v(rig.z_channel)[0])


@pytest.mark.parametrize("how", ["window", "session"])
@pytest.mark.parametrize("safe_state", ["hold", "withdraw"])
def test_closing_the_gui_side_leaves_z_in_the_safe_state(qtbot, tmp_path, safe_state, how):
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    assert session.connected, session.message
    rig = session.rig
    rig.safe_state = safe_state
    window = None
    if how == "window":
        window = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=(("z", ZPanel),))
        qtbot.addWidget(window)
        window.show()
        window.show_panel("z").start_loop()  # the operator's Start loop
    else:
        session.set_zloop(ZLoop(rig))
        session.zloop.start()
    loop = session.zloop
    assert loop is not None and loop.running
    loop.step_nm(30.0)  # Z away from where it started, and from the retracted end
    loop.run_ticks(20)
    z_before_v = rig.z_output_v()
    retracted_v = _retracted_v(rig)
    assert z_before_v > retracted_v + 0.01

    if window is not None:
        window.close()
    else:
        done = session.shutdown()
        assert done["safe_state"] == safe_state and done["drive"] == "off"
        assert done["zloop"] == "stopped, Z held"

    assert session.closed and not loop.running and not loop.controller.enabled
    # the plant is the ground truth: the DAQ is closed
    if safe_state == "hold":
        assert rig.plant.z_command_v == pytest.approx(z_before_v, abs=1e-9)
    else:
        assert rig.plant.z_command_v == pytest.approx(retracted_v, abs=1e-9)
