"""The GUI side of the rig contract, operated through the widgets: the safety bar (STOP,
WITHDRAW, who holds what), ownership refusals in every panel (one line naming the
holder, the running job untouched), and the read-back labels (the generator's playback,
the rig's Z read-back)."""

from __future__ import annotations

import pytest
from PySide6.QtCore import Qt

from afm_lab.clock import VirtualClock
from afm_lab.errors import NotConnected, ReadbackUnavailable
from afm_lab.ui.main_window import PANELS
from afm_lab.ui.safety_bar import describe_drive
from afm_lab.zcontrol import z_command_limits_v
from gui_window import open_window

#: Every panel but the studies (they use no instrument).
RIG_PANELS = tuple(p for p in PANELS if p[0] != "studies")


def _window(qtbot, tmp_path, clock=None):
    return open_window(qtbot, tmp_path, RIG_PANELS, clock)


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
    assert button.isVisible() and button.isEnabled(), button.text()
    qtbot.mouseClick(button, Qt.LeftButton)


def _retracted_v(rig) -> float:
    return max(z_command_limits_v()[0], rig.daq.output_range_v(rig.z_channel)[0])


def _plan_sweep(qtbot, drive, start_hz: float, stop_hz: float, step_hz: float) -> None:
    for key, value in (("start_hz", start_hz), ("stop_hz", stop_hz), ("step_hz", step_hz)):
        drive.p[key].edit.clear()
        qtbot.keyClicks(drive.p[key].edit, f"{value:g}")
    drive.plan_form.revalidate()
    click(qtbot, drive.plan_button)


def _start_experiment(qtbot, w, key: str, by_click: bool = True):
    """Start procedure ``key`` with the Start button (``by_click``), or through the
    button's slot: the second line of defence behind a button the guard disabled."""
    exp = w.show_panel("experiments")
    exp.choice.setCurrentIndex(exp.choice.findData(key))
    exp.validators[key].revalidate()
    if by_click:
        click(qtbot, exp.start_button)
    else:
        exp.start()
    assert exp.job is not None
    return exp


def _disabled_for(qtbot, w, button, reason: str) -> None:
    """``button`` is disabled by the conflict guard with ``reason`` in its tooltip."""
    qtbot.waitUntil(lambda: not button.isEnabled(), timeout=20000)
    assert button.toolTip() == reason


def _holder(w, resource: str):
    return w.session.rig.ownership.holder_of(resource)


def test_tune_refused_while_the_drive_sweep_holds_the_generator(qtbot, window):
    w = window
    drive = w.show_panel("drive")
    _plan_sweep(qtbot, drive, 294_000, 296_000, 100)  # 21 points
    plan = drive.plan
    click(qtbot, drive.play_button)
    sweep = drive.sweep_job
    assert _holder(w, "generator") == "the drive sweep"
    assert "the drive sweep (generator)" in w.safety.holders_label.text()

    exp = w.show_panel("experiments")
    exp.choice.setCurrentIndex(exp.choice.findData("tune"))
    _disabled_for(qtbot, w, exp.start_button, "the drive sweep holds the generator")
    # behind the disabled button, the refusal after a click is still there
    exp = _start_experiment(qtbot, w, "tune", by_click=False)
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=20000)
    assert exp.form_error.text() == "the drive sweep holds the generator (the tune cannot start)"
    assert exp.form_error.isVisible() and "not started" in exp.run_label.text()
    assert sweep.is_running() and _holder(w, "generator") == "the drive sweep"
    assert not list((w.session.runs_dir).glob("tune-*.h5"))  # nothing was written or sent

    # the sweep continues to its last point, its data intact
    with qtbot.waitSignal(sweep.done, timeout=60000):
        pass
    assert sweep.state == "succeeded"
    last = plan.points[-1]
    assert sweep.result.freq_hz == pytest.approx(last.freq_hz)
    assert drive.plan_progress.bar.value() == 1000
    assert f"{last.freq_hz:.1f} Hz" in drive.plan_progress.status.text()
    drive._refresh_labels()
    assert f"generator reports: {last.freq_hz / 1e3:.4f} kHz" in drive.playing_label.text()
    assert _holder(w, "generator") is None


def test_acquire_refused_while_the_approach_holds_the_digitizer(qtbot, vwindow):
    w = vwindow
    exp = _start_experiment(qtbot, w, "approach")
    qtbot.waitUntil(lambda: _holder(w, "digitizer") == "the approach", timeout=20000)
    acq = w.show_panel("acquisition")
    _disabled_for(qtbot, w, acq.acquire_button, "the approach holds the digitizer")
    acq.acquire()  # the second line of defence behind the disabled button
    assert acq.job is None
    assert acq.form_error.text() == "the approach holds the digitizer (the acquisition cannot start)"
    assert "the approach holds the digitizer" in w.statusBar().currentMessage()
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=120000)
    assert exp.job.state == "succeeded" and exp.result.status == "completed" and exp.result.engaged
    # afterwards the digitizer is free again: Acquire runs
    assert _holder(w, "digitizer") is None
    qtbot.waitUntil(acq.acquire_button.isEnabled, timeout=5000)
    click(qtbot, acq.acquire_button)
    assert acq.job is not None
    qtbot.waitUntil(lambda: not acq.job.is_running(), timeout=60000)
    assert acq.job.state == "succeeded"


def test_drive_buttons_refused_while_a_procedure_holds_the_generator(qtbot, vwindow):
    w = vwindow
    exp = _start_experiment(qtbot, w, "tune")
    qtbot.waitUntil(lambda: _holder(w, "generator") == "the tune", timeout=20000)
    drive = w.show_panel("drive")
    drive.form.revalidate()
    _disabled_for(qtbot, w, drive.load_button, "the tune holds the generator")
    drive.load_next()  # the second line of defence behind the disabled button
    assert drive.busy_label.text() == "the tune holds the generator (the drive cannot start)"
    assert drive.busy_label.isVisible() and not drive.loading
    assert exp.job.is_running()  # the tune goes on
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=120000)
    assert exp.result.status == "completed"
    # after the tune: the Drive panel reads back the tune's drive from the generator
    drive._refresh_labels()
    pb = w.session.rig.generator.playback()
    if pb.running:
        assert f"{pb.playing_info['freq_hz'] / 1e3:.4f} kHz" in drive.playing_label.text()
        assert "set by tune" in drive.playing_label.text()
    else:
        assert drive.playing_label.text() == "generator reports: off"


def test_stop_stops_the_loop_an_acquisition_and_a_sweep_then_withdraws(qtbot, window):
    w = window
    rig = w.session.rig
    z = w.show_panel("z")
    z.form.revalidate()
    click(qtbot, z.start_button)
    loop = w.session.zloop
    assert loop.running and _holder(w, "z") == "the Z loop"
    drive = w.show_panel("drive")
    _plan_sweep(qtbot, drive, 290_000, 300_000, 100)  # a long sweep
    click(qtbot, drive.play_button)
    sweep = drive.sweep_job
    acq = w.show_panel("acquisition")
    acq.f["record_samples"].edit.clear()
    qtbot.keyClicks(acq.f["record_samples"].edit, "4000000")
    acq.form.revalidate()
    click(qtbot, acq.acquire_button)
    acquisition = acq.job
    assert {r: _holder(w, r) for r in ("generator", "digitizer", "z")} == {
        "generator": "the drive sweep", "digitizer": "the acquisition", "z": "the Z loop"}
    qtbot.waitUntil(lambda: rig.generator.playback().running, timeout=20000)

    click(qtbot, w.safety.stop_button)
    # the hold part happened at once, on the GUI thread
    assert not loop.running and not loop.controller.enabled
    assert not rig.generator.playback().running and not rig.generator.is_running()
    done = w.safety.last_stop
    assert done["drive"] == "off" and done["digitizer"] == "aborted" and done["zloop"] == "stopped, Z held"
    assert set(done["cancelled"]) >= {"the drive sweep", "the acquisition", "the Z loop"}
    # every job unwinds, then the withdraw (the rig's safe state) runs on the safety lane
    qtbot.waitUntil(lambda: not sweep.is_running() and not acquisition.is_running(), timeout=30000)
    assert sweep.state == "cancelled" and acquisition.state in ("cancelled", "failed")
    qtbot.waitUntil(lambda: w.safety.last_withdraw is not None, timeout=30000)
    assert rig.z_output_v() == pytest.approx(_retracted_v(rig))
    assert w.safety.last_withdraw.coarse_steps == rig.withdraw_coarse_steps
    assert "withdrawn: Z output" in w.safety.state_label.text()
    qtbot.waitUntil(lambda: rig.ownership.holders() == {}, timeout=10000)
    drive._refresh_labels()
    assert drive.playing_label.text() == "generator reports: off"


def test_stop_cancels_a_procedure_that_borrowed_the_z_loop(qtbot, vwindow):
    w = vwindow
    rig = w.session.rig
    rig.safe_state = "hold"
    z = w.show_panel("z")
    z.form.revalidate()
    click(qtbot, z.start_button)
    loop = w.session.zloop
    exp = w.show_panel("experiments")
    exp.choice.setCurrentIndex(exp.choice.findData("freqresp"))
    exp.set_params("freqresp", start_hz=290_000, stop_hz=300_000, step_hz=100)  # a long sweep
    click(qtbot, exp.start_button)
    qtbot.waitUntil(lambda: _holder(w, "z") == "the freqresp", timeout=20000)  # borrowed from the loop
    w.safety.refresh()
    assert "the freqresp (" in w.safety.holders_label.text()
    assert loop.lease.borrower is not None
    held_v = rig.z_output_v()
    w.activateWindow()
    qtbot.keyClick(w, Qt.Key_Escape)  # the STOP shortcut
    qtbot.waitUntil(lambda: w.safety.last_stop is not None, timeout=5000)
    assert not loop.running and not rig.generator.playback().running
    qtbot.waitUntil(lambda: not exp.job.is_running(), timeout=30000)
    assert exp.job.state == "succeeded", (exp.job.state, exp.job.error)
    assert exp.result.status == "cancelled"
    qtbot.waitUntil(lambda: not w.safety.withdraw_job.is_running(), timeout=30000)
    assert "safe state: hold" in w.safety.state_label.text()
    assert w.safety.last_withdraw is None and rig.z_output_v() == pytest.approx(held_v, abs=1e-3)


def test_withdraw_button_retracts_and_reports(qtbot, window):
    w = window
    rig = w.session.rig
    z = w.show_panel("z")
    z.form.revalidate()
    click(qtbot, z.start_button)
    loop = w.session.zloop
    z.step.set_value(200.0)
    z.step_form.revalidate()
    click(qtbot, z.step_up)  # Z somewhere above the retracted end
    click(qtbot, w.safety.withdraw_button)
    job = w.safety.withdraw_job
    assert job is not None and job.lane == "safety"
    with qtbot.waitSignal(job.done, timeout=30000):
        pass
    res = w.safety.last_withdraw
    assert not loop.running
    assert res.z_output_v == pytest.approx(_retracted_v(rig)) and rig.z_output_v() == pytest.approx(res.z_output_v)
    assert res.coarse_steps == rig.withdraw_coarse_steps
    text = w.safety.state_label.text()
    assert text.startswith("WITHDRAW: withdrawn: Z output") and f"{res.z_extension_nm:+.1f} nm" in text
    assert f"{res.coarse_steps} coarse steps" in text
    z.refresh(force=True)
    assert z.h["output"].text().startswith(f"{res.z_output_v:+.5g} V")  # the read-back follows


def test_a_lost_instrument_puts_the_rig_in_its_safe_state(qtbot, window, monkeypatch):
    w = window
    rig = w.session.rig
    rig.safe_state = "hold"
    drive = w.show_panel("drive")
    drive.form.revalidate()
    click(qtbot, drive.load_button)
    qtbot.waitUntil(lambda: not drive.loading and rig.generator.playback().running, timeout=20000)

    def lost(dc, d):
        raise NotConnected("generator sim-fgen: the session is gone")

    monkeypatch.setattr("afm_lab.ui.drive_panel.load_next", lost)
    click(qtbot, drive.load_button)
    qtbot.waitUntil(lambda: w.safety.last_stop is not None, timeout=20000)
    assert "drive load failed (generator sim-fgen: the session is gone); safe state" in w.safety.state_label.text()
    assert not rig.generator.playback().running


def test_z_panel_present_z_is_the_read_back_and_unknown_asks_for_the_start(qtbot, window, monkeypatch):
    w = window
    rig = w.session.rig
    z = w.show_panel("z")
    z.refresh(force=True)
    assert z.h["output"].text().startswith(f"{rig.z_output_v():+.5g} V")
    assert not z.z_start.isVisible()

    def unknown():
        raise ReadbackUnavailable("daq sim-daq: ao0 not written since the session opened")

    monkeypatch.setattr(rig, "z_output_v", unknown)
    z.refresh(force=True)
    assert z.h["output"].text().startswith("unknown")
    assert z.z_start.isVisible()
    z.form.revalidate()
    click(qtbot, z.start_button)
    assert w.session.zloop is None and z.z_start.is_marked()  # no guess: the operator says where Z is
    qtbot.keyClicks(z.z_start.edit, "0.5")
    click(qtbot, z.start_button)
    loop = w.session.zloop
    assert loop is not None and loop.running, w.statusBar().currentMessage()
    assert loop.history()["output_v"][0] == pytest.approx(0.5, abs=0.05)  # started there, bumplessly


def test_z_actions_refused_while_a_procedure_borrowed_the_loop(qtbot, window):
    w = window
    rig = w.session.rig
    z = w.show_panel("z")
    z.form.revalidate()
    click(qtbot, z.start_button)
    loop = w.session.zloop
    z.step.set_value(2.0)
    z.step_form.revalidate()
    borrowed = rig.ownership.borrow(loop.lease, "the series")
    try:
        before = z.step_total.text()
        _disabled_for(qtbot, w, z.step_up, "the series holds the DAQ's Z channels")
        z.apply_step(+1)  # the second line of defence behind the disabled button
        assert z.busy_label.text().startswith("the series holds the DAQ's Z channels")
        assert "(the Z step cannot start)" in z.busy_label.text()
        assert z.step_total.text() == before and loop.controller.step_v == 0.0
        click(qtbot, z.stop_button)
        assert loop.running  # not stopped under the procedure's feet
    finally:
        borrowed.release()
    qtbot.waitUntil(z.step_up.isEnabled, timeout=5000)  # the loop's own again
    assert z.step_up.toolTip() == ""
    click(qtbot, z.step_up)
    assert loop.controller.step_v != 0.0


def test_drive_read_back_after_a_cancelled_sweep(qtbot, window):
    w = window
    rig = w.session.rig
    drive = w.show_panel("drive")
    _plan_sweep(qtbot, drive, 290_000, 300_000, 100)
    click(qtbot, drive.play_button)
    sweep = drive.sweep_job
    qtbot.waitUntil(lambda: sweep.last_fraction > 0.02, timeout=30000)
    click(qtbot, drive.plan_progress.cancel_button)
    with qtbot.waitSignal(sweep.done, timeout=30000):
        pass
    assert sweep.state == "cancelled"
    drive._refresh_labels()
    pb = rig.generator.playback()
    assert pb.running  # a cancelled sweep leaves its present point playing
    assert drive.playing_label.text().startswith(
        f"generator reports: {pb.playing_info['freq_hz'] / 1e3:.4f} kHz, {pb.playing_info['drive_v'] * 1e3:.1f} mV")
    assert pb.playing_info["freq_hz"] < drive.plan.points[-1].freq_hz  # not the plan's end
    w.safety.refresh()  # the safety bar shows the same read-back
    assert w.safety.drive_label.text() == describe_drive(pb)


def test_stop_during_a_slow_withdraw_switches_the_drive_off_at_once(qtbot, window):
    """STOP while a withdraw ramps: the drive goes off now, not after the ramp; the rest
    of the STOP follows the withdraw. WITHDRAW itself also leaves the drive off."""
    w = window
    rig = w.session.rig
    rig.withdraw_slew_nm_per_s = 200.0  # the full range takes ~9 s
    drive = w.show_panel("drive")
    click(qtbot, drive.load_button)
    qtbot.waitUntil(lambda: rig.generator.playback().running, timeout=20000)
    rig.daq.write(rig.z_channel, 1.0)  # Z well above the retracted end
    click(qtbot, w.safety.withdraw_button)
    qtbot.waitUntil(lambda: _holder(w, "z") == "the withdraw", timeout=20000)
    rig.generator.initiate(None)  # someone switched the drive back on meanwhile (a script)
    assert rig.generator.playback().running
    click(qtbot, w.safety.stop_button)
    assert not rig.generator.playback().running  # at once, the withdraw still ramping
    assert w.safety.withdraw_job.is_running() and "a withdraw is running" in w.safety.state_label.text()
    qtbot.waitUntil(lambda: not w.safety.withdraw_job.is_running(), timeout=60000)
    qtbot.waitUntil(lambda: _holder(w, "z") is None, timeout=60000)
    assert rig.z_output_v() == pytest.approx(_retracted_v(rig)) and not rig.generator.playback().running
