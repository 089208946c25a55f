"""Drive panel, operated through its widgets against the virtual AFM: the Playing line
follows the generator's read-back during a sweep and after a cancelled one; a B change
within the gain headroom switches phase-continuously with the Z loop left running; one
beyond it asks first and holds the loop during the restart; after a tune changed the
drive, Restore previous drive plays the earlier drive again."""

from __future__ import annotations

import argparse

import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QMessageBox

from afm_lab.clock import VirtualClock
from afm_lab.ui.drive_panel import DrivePanel, describe_record
from afm_lab.ui.experiments_panel import ExperimentsPanel
from afm_lab.ui.z_panel import ZPanel
from gui_window import closed, open_window


def _window(qtbot, tmp_path, panels, clock=None):
    return open_window(qtbot, tmp_path, panels, clock)


@pytest.fixture
def window(qtbot, tmp_path):
    """Drive and Z panels on the wall clock (a sweep plays while the panel polls)."""
    w = _window(qtbot, tmp_path, (("drive", DrivePanel), ("z", ZPanel)))
    yield w
    w.close()


@pytest.fixture
def vwindow(qtbot, tmp_path):
    """Drive and Z panels on a virtual clock: the Z loop ticks when the test (or a drive
    job) lets time pass, however loaded the machine is."""
    w = _window(qtbot, tmp_path, (("drive", DrivePanel), ("z", ZPanel)), VirtualClock())
    yield w
    w.close()


def click(qtbot, button) -> None:
    assert button.isVisible() and button.isEnabled(), (button.text(), button.toolTip())
    qtbot.mouseClick(button, Qt.LeftButton)


def type_into(qtbot, field, text: str, enter: bool = False) -> None:
    field.edit.selectAll()
    qtbot.keyClicks(field.edit, text)
    if enter:
        qtbot.keyClick(field.edit, Qt.Key_Return)


def expected_playing(session) -> str:
    pb = session.rig.generator.playback()
    return "generator reports: " + (describe_record(pb.playing_info, pb.playing) if pb.running else "off")


def drive_part(label: str) -> str:
    """The drive a Playing line names, without the waveform slot ("(record drivea)")."""
    return label.split(" (record ")[0]


def start_drive(qtbot, drive) -> None:
    drive.form.revalidate()
    click(qtbot, drive.load_button)
    qtbot.waitUntil(lambda: not drive.loading and drive.playing is not None, timeout=30000)


def start_loop(qtbot, w):
    z = w.show_panel("z")
    z.form.revalidate()
    click(qtbot, z.start_button)
    loop = w.session.zloop
    assert loop is not None and loop.running
    w.session.rig.clock.sleep(20 * loop.period_s)  # virtual time: the loop ticks
    assert loop.ticks >= 5
    return z, loop


def spy_initiate(session, loop) -> list:
    """Record, at every generator (re)start, whether the Z loop was running and enabled."""
    gen = session.rig.generator
    seen: list = []
    initiate = gen.initiate

    def spied(*args, **kwargs):
        seen.append((loop.running, loop.controller.enabled))
        return initiate(*args, **kwargs)

    gen.initiate = spied
    return seen


def test_playing_label_follows_the_readback_during_a_sweep_and_after_cancel(qtbot, window):
    w = window
    drive = w.show_panel("drive")
    gen = w.session.rig.generator
    for key, value in (("start_hz", "292000"), ("stop_hz", "298000"), ("step_hz", "100")):
        type_into(qtbot, drive.p[key], value)
    qtbot.keyClick(drive.p["step_hz"].edit, Qt.Key_Return)  # Enter plans the sweep
    qtbot.waitUntil(lambda: drive.plan is not None, timeout=5000)
    assert drive.plan_table.rowCount() == 61
    click(qtbot, drive.play_button)
    job = drive.sweep_job
    first_khz = f"{drive.plan.points[0].freq_hz / 1e3:.4f} kHz"
    # during the sweep: the Playing line is the generator's read-back at a later point
    qtbot.waitUntil(lambda: gen.playback().running and first_khz not in drive.playing_label.text()
                    and drive.playing_label.text() == expected_playing(w.session), timeout=30000)
    assert job.is_running()
    click(qtbot, drive.plan_progress.cancel_button)
    qtbot.waitUntil(lambda: not job.is_running(), timeout=30000)
    assert job.state != "succeeded"
    # afterwards: the whole Playing line equals what the generator reports (read back on the panel's timer)
    qtbot.waitUntil(lambda: drive.playing_label.text() == expected_playing(w.session), timeout=10000)
    assert drive.playing_label.text().startswith("generator reports: ")


def test_b_change_within_headroom_switches_with_the_loop_running(qtbot, vwindow):
    w = vwindow
    drive = w.show_panel("drive")
    assert drive.headroom.text() == "1.5"  # the description's default
    type_into(qtbot, drive.f["B"], "0.2")
    start_drive(qtbot, drive)
    z, loop = start_loop(qtbot, w)
    w.show_panel("drive")
    seen = spy_initiate(w.session, loop)
    restarts = drive.control.restarts
    # B 0.2 -> 0.5: peak 30 mV -> 37.5 mV, within 1.5 x 30 mV: no restart
    type_into(qtbot, drive.f["B"], "0.5", enter=True)  # Enter = Load next while the drive plays
    qtbot.waitUntil(lambda: drive.queued is not None and not drive.loading, timeout=30000)
    assert "phase-continuous Switch" in drive.queued_label.text(), drive.queued_label.text()
    click(qtbot, drive.switch_button)
    assert drive.restart_box is None  # no question: nothing restarts
    qtbot.waitUntil(lambda: drive.queued is None and not drive.loading, timeout=30000)
    assert drive.control.restarts == restarts and drive.control.switches == 1
    assert seen == []  # the generator was never restarted
    assert loop.running and loop.controller.enabled
    qtbot.waitUntil(lambda: drive.playing_label.text() == expected_playing(w.session), timeout=10000)
    assert "B = 0.50" in drive.playing_label.text()


def test_b_change_beyond_headroom_asks_and_holds_the_loop_during_the_restart(qtbot, vwindow):
    w = vwindow
    drive = w.show_panel("drive")
    start_drive(qtbot, drive)  # B = 0: peak 25 mV, gain 37.5 mV
    z, loop = start_loop(qtbot, w)
    w.show_panel("drive")
    seen = spy_initiate(w.session, loop)
    restarts = drive.control.restarts
    type_into(qtbot, drive.f["B"], "1", enter=True)  # peak 50 mV > 37.5 mV
    qtbot.waitUntil(lambda: drive.queued is not None and not drive.loading, timeout=30000)
    assert "Switch restarts the generator" in drive.queued_label.text()
    assert "above the gain set" in drive.queued_label.toolTip()  # the details on hover
    click(qtbot, drive.switch_button)
    box = drive.restart_box
    assert box is not None and box.isVisible()
    assert "restarts the generator" in box.text() and "held" in box.informativeText()
    assert drive.control.restarts == restarts  # nothing happens before the answer
    qtbot.mouseClick(box.button(QMessageBox.Yes), Qt.LeftButton)
    qtbot.waitUntil(lambda: drive.queued is None and not drive.loading, timeout=30000)
    assert drive.control.restarts == restarts + 1
    assert seen == [(True, False)]  # at the restart: loop running, held
    assert loop.running and loop.controller.enabled  # and enabled again after it
    qtbot.waitUntil(lambda: "running, enabled" in z.state_label.text(), timeout=10000)
    assert "Z loop was held" in w.statusBar().currentMessage()
    assert "B = 1.00" in drive.playing_label.text()


def test_cancelled_restart_changes_nothing(qtbot, vwindow):
    w = vwindow
    drive = w.show_panel("drive")
    start_drive(qtbot, drive)
    type_into(qtbot, drive.f["B"], "1", enter=True)
    qtbot.waitUntil(lambda: drive.queued is not None and not drive.loading, timeout=30000)
    before = w.session.rig.generator.playback().playing_info
    click(qtbot, drive.switch_button)
    box = drive.restart_box
    qtbot.mouseClick(box.button(QMessageBox.Cancel), Qt.LeftButton)
    assert drive.restart_box is None and drive.queued is not None
    assert w.session.rig.generator.playback().playing_info == before
    assert "restart not done" in w.statusBar().currentMessage()


def test_enter_with_the_drive_off_only_checks_the_design(qtbot, vwindow):
    w = vwindow
    drive = w.show_panel("drive")
    type_into(qtbot, drive.f["drive_v"], "0.02", enter=True)
    assert not drive.loading and not w.session.rig.generator.is_running()
    assert "press Load next" in w.statusBar().currentMessage()


def test_restore_previous_drive_after_a_tune(qtbot, tmp_path):
    w = _window(qtbot, tmp_path, (("drive", DrivePanel), ("experiments", ExperimentsPanel)), VirtualClock())
    try:
        drive = w.show_panel("drive")
        assert not drive.restore_button.isEnabled()
        assert "nothing to restore" in drive.restore_button.toolTip()
        type_into(qtbot, drive.f["freq_hz"], "296000")
        type_into(qtbot, drive.f["drive_v"], "0.02")
        type_into(qtbot, drive.f["B"], "0.3")
        start_drive(qtbot, drive)
        mine = expected_playing(w.session)
        assert "296.0000 kHz, 20.0 mV, B = 0.30" in mine
        qtbot.waitUntil(lambda: drive.playing_label.text() == mine, timeout=10000)

        exp = w.show_panel("experiments")
        exp.choice.setCurrentIndex(exp.choice.findData("tune"))
        exp.set_params("tune", coarse_points=11, fine_points=9, nominal_hz=295_500)
        exp.validators["tune"].revalidate()
        click(qtbot, exp.start_button)
        with qtbot.waitSignal(exp.job.done, timeout=120000):
            pass
        assert exp.result.status == "completed"
        qtbot.waitUntil(lambda: w.statusBar().currentMessage().startswith("the tune "), timeout=5000)
        message = w.statusBar().currentMessage()
        assert "the tune changed the drive: " in message and "296.0000 kHz" in message, message

        drive = w.show_panel("drive")
        qtbot.waitUntil(lambda: drive.restore_button.isEnabled(), timeout=10000)
        assert "play again what played before the tune" in drive.restore_button.toolTip()
        # while a job holds the generator, Restore is disabled and says who holds it
        click(qtbot, drive.plan_button)
        click(qtbot, drive.play_button)
        qtbot.waitUntil(lambda: not drive.restore_button.isEnabled(), timeout=5000)
        assert drive.restore_button.toolTip() == "the drive sweep holds the generator"
        click(qtbot, drive.plan_progress.cancel_button)
        qtbot.waitUntil(lambda: not drive.sweep_job.is_running() and drive.restore_button.isEnabled(), timeout=30000)
        click(qtbot, drive.restore_button)
        box = drive.restart_box
        if box is not None:  # the tune's gain was too small for the earlier drive: a restart, asked first
            qtbot.mouseClick(box.button(QMessageBox.Yes), Qt.LeftButton)
        qtbot.waitUntil(lambda: not drive.loading and drive.playing_label.text() == expected_playing(w.session)
                        and drive_part(drive.playing_label.text()) == drive_part(mine), timeout=30000)
        assert not drive.restore_button.isEnabled()
        assert "restored the drive of before the tune" in w.statusBar().currentMessage()
    finally:
        w.close()


def test_restart_reason_and_headroom_of_the_drive_control():
    """The pure decision behind the Queued line: phase-continuous only on a scripting
    generator playing our record whose gain covers the new peak."""
    from afm_lab.drive import design_biharmonic
    from afm_lab.errors import InputError
    from afm_lab.experiments.drive_control import DriveControl, restart_reason
    from afm_lab.instruments.base import GeneratorCapabilities

    caps = GeneratorCapabilities()
    wf = design_biharmonic(294_900, 0.025, 0.5, sample_rate_hz=1e7, n_samples=100_000)
    assert wf.peak_v == pytest.approx(0.0375, rel=0.02)
    assert restart_reason(caps, True, 1e7, 0.0375 * 1.01, 1.5, wf) is None
    assert "above the gain set" in restart_reason(caps, True, 1e7, 0.025, 1.0, wf)
    assert "drive is off" in restart_reason(caps, False, 1e7, 0.0375, 1.5, wf)
    assert "sample rate" in restart_reason(caps, True, 2e7, 0.0375, 1.5, wf)
    benchtop = GeneratorCapabilities(phase_continuous_switching=False)
    assert "cannot switch phase-continuously" in restart_reason(benchtop, True, 1e7, 1.0, 1.5, wf)
    with pytest.raises(InputError, match="gain_headroom"):
        DriveControl(None, gain_headroom=0.5)  # refused before the rig is touched


def test_drive_plan_options_come_from_the_sweep_plan_descriptions():
    from afm_lab.cli.main import build_parser
    from afm_lab.config.params import SweepPlanEntries, describe

    parser = build_parser()
    for name in ("drive", "plan"):
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    plan = parser
    for d in describe(SweepPlanEntries):
        action = next(a for a in plan._actions if a.dest == d.name)
        assert d.option in action.option_strings
        assert d.limit_text() in action.help
        if d.kind == "str":
            assert action.default == d.default
        else:
            assert action.required


def _open_restart_question(qtbot, w):
    """Load next, B beyond the headroom, Switch: the restart question is open."""
    drive = w.show_panel("drive")
    start_drive(qtbot, drive)  # B = 0: peak 25 mV, gain 37.5 mV
    type_into(qtbot, drive.f["B"], "3", enter=True)  # peak 100 mV: Switch restarts the generator
    qtbot.waitUntil(lambda: drive.queued is not None and not drive.loading, timeout=30000)
    click(qtbot, drive.switch_button)
    box = drive.restart_box
    assert box is not None and box.isVisible()
    assert not box.isModal() and box.windowModality() == Qt.NonModal  # STOP and its keys stay live
    assert box.windowFlags() & Qt.WindowStaysOnTopHint
    return drive, box


@pytest.mark.parametrize("on_box, keys", [(False, (Qt.Key_Period, Qt.ControlModifier)),
                                          (False, (Qt.Key_Escape, Qt.NoModifier)),
                                          (True, (Qt.Key_Escape, Qt.NoModifier))],
                         ids=["ctrl+.", "esc", "esc-in-the-box"])
def test_stop_key_while_the_restart_question_is_open_stops_and_closes_it(qtbot, vwindow, on_box, keys):
    w = vwindow
    z, loop = start_loop(qtbot, w)
    drive, box = _open_restart_question(qtbot, w)
    seen = spy_initiate(w.session, loop)
    restarts = drive.control.restarts
    said: list = []
    drive.status_message.connect(said.append)
    target = box if on_box else w  # the main window, the question still open; or the question itself
    target.activateWindow()
    qtbot.keyClick(target, *keys)
    assert w.safety.last_stop is not None  # STOP happened
    qtbot.waitUntil(lambda: drive.restart_box is None and closed(box), timeout=5000)
    assert any(m.startswith("restart not done: the drive went off") for m in said), said
    assert seen == [] and drive.control.restarts == restarts  # and nothing restarted after it
    assert not w.session.rig.generator.playback().running


def test_stop_button_clicks_through_the_restart_question_and_a_late_yes_restarts_nothing(qtbot, vwindow):
    w = vwindow
    z, loop = start_loop(qtbot, w)
    drive, box = _open_restart_question(qtbot, w)
    seen = spy_initiate(w.session, loop)
    restarts = drive.control.restarts
    # the box is not modal: the mouse reaches STOP
    qtbot.mouseClick(w.safety.stop_button, Qt.LeftButton)
    assert w.safety.last_stop is not None
    # Yes at once, before the panel has read the generator back: still no restart, and why
    qtbot.mouseClick(box.button(QMessageBox.Yes), Qt.LeftButton)
    assert drive.restart_box is None
    assert "restart not done" in w.statusBar().currentMessage()
    assert "nothing was restarted" in w.statusBar().currentMessage()
    w.session.rig.clock.sleep(0.1)
    qtbot.wait(300)  # a poll of the panel
    assert seen == [] and drive.control.restarts == restarts and not drive.loading
    assert not w.session.rig.generator.playback().running


def test_restore_after_a_tune_goes_back_to_what_a_cancelled_sweep_left_playing(qtbot, tmp_path):
    """The drive before the tune was the point this panel's own (cancelled) sweep left
    playing: Restore previous drive plays that again."""
    w = _window(qtbot, tmp_path, (("drive", DrivePanel), ("experiments", ExperimentsPanel)), VirtualClock())
    try:
        drive = w.show_panel("drive")
        gen = w.session.rig.generator
        start_drive(qtbot, drive)
        type_into(qtbot, drive.f["B"], "2.5", enter=True)  # queued; Switch restarts (asked first)
        qtbot.waitUntil(lambda: drive.queued is not None and not drive.loading, timeout=30000)
        click(qtbot, drive.switch_button)
        qtbot.mouseClick(drive.restart_box.button(QMessageBox.Yes), Qt.LeftButton)
        qtbot.waitUntil(lambda: drive.queued is None and not drive.loading, timeout=30000)
        # a plan below the drive playing (294.9 kHz): any point of it is the sweep's
        for key, value in (("start_hz", "290 kHz"), ("stop_hz", "294k"), ("step_hz", "100")):
            type_into(qtbot, drive.p[key], value)
        qtbot.keyClick(drive.p["step_hz"].edit, Qt.Key_Return)
        qtbot.waitUntil(lambda: drive.plan is not None, timeout=5000)
        click(qtbot, drive.play_button)
        job = drive.sweep_job
        first_hz = drive.plan.points[0].freq_hz

        def later_point() -> bool:
            pb = gen.playback()
            return pb.running and first_hz < float(pb.playing_info.get("freq_hz", 0)) < 294_500

        qtbot.waitUntil(later_point, timeout=30000)
        click(qtbot, drive.plan_progress.cancel_button)
        qtbot.waitUntil(lambda: not job.is_running() and not drive.loading, timeout=30000)
        assert job.state != "succeeded"
        left = expected_playing(w.session)  # the sweep's point where it was cancelled, B = 2.50
        assert "B = 2.50" in left and "294.9000 kHz" not in left
        qtbot.waitUntil(lambda: drive.playing_label.text() == left, timeout=10000)

        exp = w.show_panel("experiments")
        exp.choice.setCurrentIndex(exp.choice.findData("tune"))
        exp.set_params("tune", coarse_points=11, fine_points=9, nominal_hz=295_500)
        exp.validators["tune"].revalidate()
        click(qtbot, exp.start_button)
        with qtbot.waitSignal(exp.job.done, timeout=120000):
            pass
        assert exp.result.status == "completed"

        drive = w.show_panel("drive")
        qtbot.waitUntil(lambda: drive.restore_button.isEnabled(), timeout=10000)
        assert "play again what played before the tune" in drive.restore_button.toolTip()
        click(qtbot, drive.restore_button)
        box = drive.restart_box
        if box is not None:  # the tune's gain was too small for the earlier drive: a restart, asked first
            qtbot.mouseClick(box.button(QMessageBox.Yes), Qt.LeftButton)
        qtbot.waitUntil(lambda: not drive.loading and drive.playing_label.text() == expected_playing(w.session)
                        and drive_part(drive.playing_label.text()) == drive_part(left), timeout=30000)
        assert "restored the drive of before the tune" in w.statusBar().currentMessage()
    finally:
        w.close()


def test_switch_says_why_it_is_disabled_and_the_lines_stay_short_at_1024x768(qtbot, vwindow):
    w = vwindow
    w.resize(1024, 768)
    drive = w.show_panel("drive")
    normal = drive.switch_button.property("normal_tip")
    assert normal and "script trigger" in normal
    assert not drive.switch_button.isEnabled()
    assert drive.switch_button.toolTip() == "nothing queued: Load next first"
    assert not drive.play_button.isEnabled() and drive.play_button.toolTip() == "no sweep plan: Plan sweep first"
    assert not drive.stop_button.isEnabled() and drive.stop_button.toolTip() == "the drive is off"
    start_drive(qtbot, drive)
    qtbot.waitUntil(lambda: drive.stop_button.isEnabled(), timeout=10000)
    assert drive.stop_button.toolTip() == drive.stop_button.property("normal_tip")
    type_into(qtbot, drive.f["B"], "3", enter=True)  # beyond the headroom: the long restart reasons
    qtbot.waitUntil(lambda: drive.queued is not None and not drive.loading, timeout=30000)
    qtbot.waitUntil(lambda: drive.switch_button.isEnabled(), timeout=10000)
    assert drive.switch_button.toolTip() == normal  # its own tooltip back
    assert drive.queued_label.text().endswith(": Switch restarts the generator")
    assert "above the gain set" in drive.queued_label.toolTip()
    assert drive.next_switch_label.text().startswith("Switch would restart the generator")
    assert "above the gain set" in drive.next_switch_label.toolTip()
    qtbot.wait(50)  # the layout settles
    for label in (drive.queued_label, drive.next_switch_label):
        lines = label.height() / label.fontMetrics().lineSpacing()
        assert lines < 2.6, (label.text(), lines)  # at most two lines at 1024 x 768
