"""Conflicts shown before the click, the safety bar's state and the status line,
operated through the widgets: a running job disables the buttons whose job needs an
instrument it holds (the reason on hover and in the status bar), Esc and F12 work from
an entry with the focus, the bar shows the drive (read back), the Z loop, the tip and
the overruns since the window opened, and status messages stay and are logged."""

from __future__ import annotations

import logging
import threading

import pytest
from PySide6.QtCore import Qt
from PySide6.QtGui import QStatusTipEvent
from PySide6.QtWidgets import QApplication

from afm_lab.clock import VirtualClock
from afm_lab.ui.main_window import PANELS, status_level
from afm_lab.ui.safety_bar import describe_drive
from gui_window import closed, open_window

#: Every panel but the studies (they use no instrument).
RIG_PANELS = tuple(p for p in PANELS if p[0] != "studies")


def _window(qtbot, tmp_path, clock=None, panels=RIG_PANELS):
    return open_window(qtbot, tmp_path, panels, clock)


@pytest.fixture
def window(qtbot, tmp_path):
    w = _window(qtbot, tmp_path)
    yield w
    w.close()


@pytest.fixture
def vwindow(qtbot, tmp_path):
    """The window on a virtual clock: procedures run fast."""
    w = _window(qtbot, tmp_path, VirtualClock())
    yield w
    w.close()


def click(qtbot, button) -> None:
    assert button.isVisible() and button.isEnabled(), (button.text(), button.toolTip())
    qtbot.mouseClick(button, Qt.LeftButton)


def _type(qtbot, field, text: str) -> None:
    field.edit.clear()
    qtbot.keyClicks(field.edit, text)
    qtbot.keyClick(field.edit, Qt.Key_Return)


def _plan_sweep(qtbot, drive, start_hz: float, stop_hz: float, step_hz: float) -> None:
    for key, value in (("start_hz", start_hz), ("stop_hz", stop_hz), ("step_hz", step_hz)):
        _type(qtbot, drive.p[key], f"{value:g}")
    drive.plan_form.revalidate()
    click(qtbot, drive.plan_button)


def _choose(qtbot, exp, key: str) -> None:
    exp.choice.setCurrentIndex(exp.choice.findData(key))
    qtbot.waitUntil(lambda: exp.validators[key].is_valid() or exp.job is not None, timeout=5000)


def _holder(w, resource: str):
    return w.session.rig.ownership.holder_of(resource)


def _disabled_with(qtbot, button, reason: str) -> None:
    qtbot.waitUntil(lambda: not button.isEnabled(), timeout=20000)
    assert button.toolTip() == reason, button.text()


def test_an_approach_disables_acquire_tune_sweep_and_z_start_then_f12_withdraws(qtbot, vwindow):
    w = vwindow
    rig = w.session.rig
    drive, z, acq = w.panels["drive"], w.panels["z"], w.panels["acquisition"]
    w.show_panel("drive")
    _plan_sweep(qtbot, drive, 294_000, 296_000, 500)
    assert drive.play_button.isEnabled()
    tips = {b: b.toolTip() for b in (drive.play_button, drive.load_button, z.start_button, acq.acquire_button)}
    exp = w.show_panel("experiments")
    _choose(qtbot, exp, "approach")
    click(qtbot, exp.start_button)
    qtbot.waitUntil(lambda: _holder(w, "digitizer") == "the approach", timeout=20000)

    _disabled_with(qtbot, acq.acquire_button, "the approach holds the digitizer")
    _disabled_with(qtbot, drive.play_button, "the approach holds the generator")
    _disabled_with(qtbot, drive.load_button, "the approach holds the generator")
    _disabled_with(qtbot, z.start_button, "the approach holds the DAQ's Z channels")
    status = w.statusBar().currentMessage()
    # the reason first, grouped by holder: a narrow status bar keeps what matters
    reason = "the approach holds the generator, the digitizer and the DAQ's Z channels: "
    assert status.startswith(reason) and status.endswith(" disabled"), status
    assert set(status[len(reason):-len(" disabled")].split(", ")) == {"Load next", "Play sweep", "Start loop", "Acquire"}
    assert "Enable" not in status  # disabled anyway (no loop): no news
    assert w.statusBar().toolTip() == status  # in full on hover
    # Tune: the same Start button, held by the panel's own running approach
    exp.choice.setCurrentIndex(exp.choice.findData("tune"))
    _disabled_with(qtbot, exp.start_button, "running: the approach")
    # the STOP / WITHDRAW buttons and the progress box's Cancel stay enabled
    assert w.safety.stop_button.isEnabled() and w.safety.withdraw_button.isEnabled()
    assert exp.progress.cancel_button.isEnabled()
    assert w.safety.tip_label.text() == "tip: unknown"  # the approach moves the tip
    # an entry made invalid meanwhile keeps Acquire disabled once the digitizer is free
    w.show_panel("acquisition")
    _type(qtbot, acq.f["record_samples"], "0")
    qtbot.waitUntil(lambda: acq.f["record_samples"].is_marked(), timeout=5000)

    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=180000)
    assert exp.result.status == "completed" and exp.result.engaged
    qtbot.waitUntil(lambda: acq.acquire_button.toolTip() == tips[acq.acquire_button], timeout=5000)
    assert not acq.acquire_button.isEnabled()  # the invalid entry, not the approach
    _type(qtbot, acq.f["record_samples"], "20000")
    qtbot.waitUntil(acq.acquire_button.isEnabled, timeout=5000)
    assert drive.play_button.isEnabled() and drive.play_button.toolTip() == tips[drive.play_button]
    # the approach's loop holds the amplitude: the Z panel's Start is its own loop's
    assert z.start_button.toolTip() == "running: the Z loop"
    qtbot.waitUntil(lambda: w.safety.tip_label.text() == "tip: engaged", timeout=5000)
    assert w.safety.zloop_label.text() == "Z loop: running"

    # F12 from an entry with the focus: WITHDRAW, the plant out of contact
    gap_engaged_nm = rig.plant.gap_nm()
    acq.f["record_samples"].edit.setFocus()
    w.activateWindow()
    qtbot.keyClick(acq.f["record_samples"].edit, Qt.Key_F12)
    job = w.safety.withdraw_job
    assert job is not None and job.lane == "safety"
    qtbot.waitUntil(lambda: w.safety.last_withdraw is not None, timeout=60000)
    qtbot.waitUntil(lambda: w.safety.tip_label.text() == "tip: withdrawn", timeout=5000)
    assert w.safety.zloop_label.text() == "Z loop: off"
    assert rig.plant.gap_nm() > gap_engaged_nm + 1000.0  # Z retracted, the positioner backed off


def test_esc_in_an_entry_stops_a_running_approach(qtbot, vwindow):
    w = vwindow
    rig = w.session.rig
    exp = w.show_panel("experiments")
    _choose(qtbot, exp, "approach")
    click(qtbot, exp.start_button)
    qtbot.waitUntil(lambda: _holder(w, "positioner") == "the approach", timeout=20000)
    field = next(iter(exp.param_forms["approach"].fields.values()))
    field.edit.setFocus()
    w.activateWindow()
    qtbot.keyClick(field.edit, Qt.Key_Escape)
    assert w.safety.last_stop is not None  # the hold, at once
    assert not rig.generator.playback().running
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=60000)
    assert exp.result.status == "cancelled" and not exp.result.engaged
    # the rig's safe state (withdraw): Z retracted, nobody holds anything
    qtbot.waitUntil(lambda: w.safety.last_withdraw is not None, timeout=60000)
    qtbot.waitUntil(lambda: rig.ownership.holders() == {}, timeout=10000)
    assert rig.z_output_v() == pytest.approx(w.safety.last_withdraw.z_output_v)
    qtbot.waitUntil(lambda: w.safety.tip_label.text() == "tip: withdrawn", timeout=5000)
    qtbot.waitUntil(exp.start_button.isEnabled, timeout=5000)


def test_a_drive_sweep_disables_tune_and_load_but_not_acquire(qtbot, window):
    w = window
    drive, acq = w.panels["drive"], w.panels["acquisition"]
    exp = w.show_panel("experiments")
    _choose(qtbot, exp, "tune")
    start_tip = exp.start_button.toolTip()
    w.show_panel("drive")
    _plan_sweep(qtbot, drive, 290_000, 300_000, 100)  # long enough
    click(qtbot, drive.play_button)
    sweep = drive.sweep_job
    assert _holder(w, "generator") == "the drive sweep"
    _disabled_with(qtbot, exp.start_button, "the drive sweep holds the generator")
    _disabled_with(qtbot, drive.load_button, "running: the drive sweep")
    assert "the drive sweep holds the generator: Start tune disabled" in w.statusBar().currentMessage()
    assert acq.acquire_button.isEnabled() and acq.acquire_button.toolTip() == ""  # the digitizer is free
    assert drive.plan_progress.cancel_button.isEnabled()
    # what plays, in the bar: the generator's read-back
    qtbot.waitUntil(lambda: w.safety.drive_label.text().startswith("drive on: "), timeout=10000)
    click(qtbot, drive.plan_progress.cancel_button)
    with qtbot.waitSignal(sweep.done, timeout=30000):
        pass
    qtbot.waitUntil(exp.start_button.isEnabled, timeout=5000)
    assert exp.start_button.toolTip() == start_tip
    assert "no other job holds what they need" in w.statusBar().currentMessage()
    w.show_panel("acquisition")  # the Drive tab hidden: the bar reads back itself
    w.safety.refresh()
    pb = w.session.rig.generator.playback()
    assert pb.running  # a cancelled sweep leaves its present point playing
    assert w.safety.drive_label.text() == describe_drive(pb)


def test_indicators_follow_the_drive_and_the_z_loop(qtbot, window):
    w = window
    rig = w.session.rig
    bar = w.safety
    assert bar.drive_label.text() == "drive off" and bar.zloop_label.text() == "Z loop: off"
    assert bar.tip_label.text() == "tip: unknown"
    drive = w.show_panel("drive")
    click(qtbot, drive.load_button)
    qtbot.waitUntil(lambda: rig.generator.playback().running and not drive.loading, timeout=20000)
    qtbot.waitUntil(lambda: bar.drive_label.text() == describe_drive(rig.generator.playback()), timeout=5000)
    pb = rig.generator.playback()
    assert f"{pb.playing_info['freq_hz'] / 1e3:.4f} kHz" in bar.drive_label.text()
    assert "generator reports: " in bar.drive_label.toolTip()
    z = w.show_panel("z")
    z.form.revalidate()
    click(qtbot, z.start_button)
    qtbot.waitUntil(lambda: bar.zloop_label.text() == "Z loop: running", timeout=5000)
    click(qtbot, z.hold_button)
    qtbot.waitUntil(lambda: bar.zloop_label.text() == "Z loop: held", timeout=5000)
    click(qtbot, z.enable_button)
    qtbot.waitUntil(lambda: bar.zloop_label.text() == "Z loop: running", timeout=5000)
    click(qtbot, z.stop_button)
    qtbot.waitUntil(lambda: bar.zloop_label.text() == "Z loop: off", timeout=5000)
    # STOP from the Z tab: the drive goes off and the bar reads it back (Drive tab hidden)
    click(qtbot, bar.stop_button)
    qtbot.waitUntil(lambda: bar.last_withdraw is not None, timeout=30000)
    qtbot.waitUntil(lambda: bar.drive_label.text() == "drive off", timeout=10000)
    assert bar.tip_label.text() == "tip: withdrawn"


class FakeLoop:
    """A loop whose health reports what the test says."""

    def __init__(self, overruns: int) -> None:
        self.running = True
        self.h = {"ticks": 1000, "overruns": overruns, "missed_ticks": 0, "fault": None}

    def health(self) -> dict:
        return dict(self.h)


@pytest.fixture
def bare_window(qtbot, tmp_path):
    w = _window(qtbot, tmp_path, panels=())
    yield w
    w.session.zloop = None
    w.close()


def test_overruns_since_start_keep_counting_across_loops(bare_window):
    w = bare_window
    bar = w.safety
    bar.refresh()
    assert bar.overruns_label.text() == "overruns: 0"
    w.session.zloop = first = FakeLoop(overruns=3)
    bar.refresh()
    assert bar.overruns_label.text() == "overruns: 3" and bar.zloop_label.text() == "Z loop: running"
    first.h["overruns"] = 5
    bar.refresh()
    assert bar.overruns_label.text() == "overruns: 5"
    w.session.zloop = FakeLoop(overruns=2)  # a new loop counts from its own start
    bar.refresh()
    assert bar.overruns_label.text() == "overruns: 7"
    w.session.zloop = None  # no loop: the count stays
    bar.refresh()
    assert bar.overruns_label.text() == "overruns: 7" and bar.zloop_label.text() == "Z loop: off"


def test_status_messages_stay_in_full_and_are_logged(qtbot, window, monkeypatch):
    w = window
    bar = w.statusBar()
    shown = []
    monkeypatch.setattr(bar, "showMessage", lambda *args: (shown.append(args), type(bar).showMessage(bar, *args)))
    drive = w.show_panel("drive")
    _plan_sweep(qtbot, drive, 294_000, 296_000, 100)
    text = bar.currentMessage()
    assert text.startswith("sweep plan: 21 points")
    assert shown[-1] == (text,)  # no timeout: it stays until the next message
    assert bar.toolTip() == text
    # a status tip (a menu entry under the mouse) covers it for a while, then it is back
    QApplication.sendEvent(w, QStatusTipEvent("open a run file"))
    assert bar.currentMessage() == "open a run file"
    QApplication.sendEvent(w, QStatusTipEvent(""))
    assert bar.currentMessage() == text
    w.log_panel.level.setCurrentText("info")
    qtbot.waitUntil(lambda: f"afm_lab.ui.status: {text}" in w.log_panel.text(), timeout=5000)
    long = "drive: " + "the generator refused the record because " * 10 + "it failed"
    w.show_status(long)
    assert bar.currentMessage() == long and bar.toolTip() == long  # never truncated
    qtbot.waitUntil(lambda: long in w.log_panel.text(), timeout=5000)
    assert status_level(long) == logging.WARNING and status_level(text) == logging.INFO


# -- the operator review: the bar's state, disabled buttons' reasons -------------------------
def _retracted_v(rig) -> float:
    from afm_lab.zcontrol import z_command_limits_v

    return max(z_command_limits_v()[0], rig.daq.output_range_v(rig.z_channel)[0])


def test_withdraw_pressed_again_while_withdrawing_says_so_and_the_tip_reads_withdrawing(qtbot, window):
    w = window
    rig = w.session.rig
    bar = w.safety
    rig.withdraw_slew_nm_per_s = 200.0  # the full range takes seconds
    rig.daq.write(rig.z_channel, 1.0)  # Z well above the retracted end
    click(qtbot, bar.withdraw_button)
    job = bar.withdraw_job
    qtbot.waitUntil(lambda: _holder(w, "z") == "the withdraw", timeout=20000)
    qtbot.waitUntil(lambda: bar.tip_label.text() == "tip: withdrawing", timeout=5000)
    # never disabled: a second press is harmless and says so
    click(qtbot, bar.withdraw_button)
    assert bar.withdraw_job is job and job.is_running()
    assert bar.state_label.text() == "WITHDRAW: already withdrawing; it goes on"
    assert w.statusBar().currentMessage() == "WITHDRAW: already withdrawing; it goes on"
    assert bar.stop_button.isEnabled()
    qtbot.waitUntil(lambda: not job.is_running(), timeout=60000)
    assert rig.z_output_v() == pytest.approx(_retracted_v(rig))
    qtbot.waitUntil(lambda: bar.tip_label.text() == "tip: withdrawn", timeout=5000)
    assert bar.state_label.text().startswith("WITHDRAW: withdrawn: Z output")
    assert bar.withdraw_button.isEnabled()


def test_the_last_withdraw_line_is_marked_earlier_once_an_approach_engaged(qtbot, vwindow):
    w = vwindow
    bar = w.safety
    click(qtbot, bar.withdraw_button)
    qtbot.waitUntil(lambda: bar.last_withdraw is not None and not bar.withdraw_job.is_running(), timeout=60000)
    qtbot.waitUntil(lambda: bar.tip_label.text() == "tip: withdrawn", timeout=5000)
    line = bar.state_label.text()
    assert line.startswith("WITHDRAW: withdrawn: Z output")
    exp = w.show_panel("experiments")
    _choose(qtbot, exp, "approach")
    click(qtbot, exp.start_button)
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=180000)
    assert exp.result.engaged
    qtbot.waitUntil(lambda: bar.tip_label.text() == "tip: engaged", timeout=5000)
    assert bar.zloop_label.text() == "Z loop: running"
    # the withdraw is history: said so, with its time, not beside "engaged" as if now
    text = bar.state_label.text()
    assert text.startswith("earlier (") and text.endswith(f"): {line}"), text
    assert bar.state_label.toolTip() == text


def test_stop_shows_the_drive_off_at_once_and_invites_no_restore(qtbot, vwindow):
    w = vwindow
    rig = w.session.rig
    bar = w.safety
    drive = w.show_panel("drive")
    click(qtbot, drive.load_button)
    qtbot.waitUntil(lambda: rig.generator.playback().running and not drive.loading, timeout=20000)
    qtbot.waitUntil(lambda: bar.drive_label.text().startswith("drive on: "), timeout=5000)
    exp = w.show_panel("experiments")  # the Drive tab hidden: the bar reads back itself
    _choose(qtbot, exp, "approach")
    click(qtbot, exp.start_button)
    qtbot.waitUntil(lambda: _holder(w, "positioner") == "the approach", timeout=20000)
    field = next(iter(exp.param_forms["approach"].fields.values()))
    field.edit.setFocus()
    w.activateWindow()
    qtbot.keyClick(field.edit, Qt.Key_Escape)
    # at once: never the old "on" beside a STOP that switched it off
    assert not rig.generator.playback().running
    assert bar.drive_label.text() in ("drive off", "drive off (commanded), read-back pending")
    stop_line = bar.state_label.text()
    assert stop_line.startswith("STOP: drive off") and "asked to stop: the approach;" in stop_line
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=60000)
    qtbot.waitUntil(lambda: bar.last_withdraw is not None and not bar.withdraw_job.is_running(), timeout=60000)
    qtbot.waitUntil(lambda: rig.ownership.holders() == {}, timeout=10000)
    qtbot.waitUntil(lambda: bar.drive_label.text() == "drive off", timeout=10000)  # read back
    # whatever the cancelled procedure said about the drive, nothing invites turning it on
    assert "Restore previous drive" not in w.statusBar().currentMessage()
    assert w.statusBar().currentMessage() == bar.state_label.text()
    assert bar.state_label.text().startswith("STOP: ")


def test_stop_while_the_drive_panel_loads_a_record_leaves_the_drive_off(qtbot, vwindow, monkeypatch):
    """STOP pressed while the Load job writes the record: the job's start is refused (its
    lease was cancelled), so the drive is never initiated after it."""
    w = vwindow
    rig = w.session.rig
    drive = w.show_panel("drive")
    writing, stopped = threading.Event(), threading.Event()
    generator = rig.generator.wrapped  # under the GUI's instrument log
    write, initiate = generator.write_waveform, generator.initiate
    initiated_after_stop: list[bool] = []

    def slow_write(*args, **kwargs):
        write(*args, **kwargs)
        writing.set()
        assert stopped.wait(60.0)

    def recording_initiate(*args, **kwargs):
        initiated_after_stop.append(stopped.is_set())
        return initiate(*args, **kwargs)

    monkeypatch.setattr(generator, "write_waveform", slow_write)
    monkeypatch.setattr(generator, "initiate", recording_initiate)
    click(qtbot, drive.load_button)
    try:
        qtbot.waitUntil(writing.is_set, timeout=20000)
        assert drive.control.lease is not None and drive.control.lease.holder == "the drive"
        w.safety.stop()
    finally:
        stopped.set()
    qtbot.waitUntil(lambda: not drive.loading, timeout=20000)
    qtbot.waitUntil(lambda: rig.ownership.holders() == {}, timeout=20000)
    assert initiated_after_stop == [] and not rig.generator.playback().running
    assert drive.control.lease.cancelled


def test_esc_stops_a_running_approach_after_a_box_of_the_window_closed(qtbot, vwindow):
    from PySide6.QtWidgets import QMessageBox

    w = vwindow
    rig = w.session.rig
    exp = w.show_panel("experiments")
    _choose(qtbot, exp, "approach")
    click(qtbot, exp.start_button)
    qtbot.waitUntil(lambda: _holder(w, "positioner") == "the approach", timeout=20000)
    w.activateWindow()
    w.findChild(type(w.help_action), "about_action").trigger()  # Help > About
    box = w.about_box
    qtbot.waitUntil(box.isVisible, timeout=5000)
    box.activateWindow()
    qtbot.waitUntil(lambda: QApplication.activeWindow() is box, timeout=5000)
    click(qtbot, box.button(QMessageBox.Ok))
    qtbot.waitUntil(lambda: closed(box), timeout=5000)
    qtbot.waitUntil(lambda: QApplication.activeWindow() is w, timeout=5000)  # the window again
    field = next(iter(exp.param_forms["approach"].fields.values()))
    qtbot.keyClick(field.edit, Qt.Key_Escape)
    assert bar_stopped(w)
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=60000)
    assert exp.result.status == "cancelled" and not rig.generator.playback().running
    qtbot.waitUntil(lambda: rig.ownership.holders() == {}, timeout=30000)


def bar_stopped(w) -> bool:
    return w.safety.last_stop is not None and w.safety.state_label.text().startswith("STOP: ")


def test_hold_line_names_each_job_asked_once():
    from afm_lab.ui.safety_bar import describe_hold

    text = describe_hold({"drive": "off", "zloop": "stopped, Z held", "digitizer": "aborted",
                          "cancelled": ["the approach", "the approach", "the Z loop"]})
    assert text.endswith("; asked to stop: the approach, the Z loop")


def test_describe_blocked_puts_the_holder_first():
    from afm_lab.ui.widgets import describe_blocked

    text = describe_blocked({"the approach": (["digitizer", "generator", "z"], ["Load next", "Acquire"]),
                             "the tune": (["generator"], ["Play sweep"])})
    assert text == ("the approach holds the generator, the digitizer and the DAQ's Z channels: "
                    "Load next, Acquire disabled; the tune holds the generator: Play sweep disabled")
