"""Z control panel against the virtual AFM (wall clock): start the loop, apply a step and
see the strip charts move; hold/enable; health and resolution; invalid controllers
refused at the field; closing the window stops the loop holding Z."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import Qt

from afm_lab.cli.zloop_cmds import prepare_sim_tapping
from afm_lab.clock import VirtualClock
from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.main_window import MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session
from afm_lab.ui.z_panel import ZPanel
from afm_lab.zcontrol import z_nm_per_daq_v, z_resolution_nm
from gui_window import open_window

PANELS = (("drive", DrivePanel), ("z", ZPanel))


@pytest.fixture
def window(qtbot, tmp_path):
    w = open_window(qtbot, tmp_path, PANELS)
    yield w
    w.close()


def test_loop_step_moves_the_charts_and_close_holds_z(qtbot, window):
    z = window.show_panel("z")
    assert z._timer.interval() <= 100  # strip charts refresh at >= 10 Hz
    z.form.revalidate()
    assert z.start_button.isEnabled() and not z.step_up.isEnabled()
    z.start_loop()
    loop = window.session.zloop
    assert loop is not None and loop.running
    asked = []  # the charts poll only the newest ticks, never the whole history
    history = loop.history
    loop.history = lambda last_n=None: (asked.append(last_n), history(last_n=last_n))[1]
    qtbot.waitUntil(lambda: loop.ticks >= 5, timeout=30000)
    assert "running, enabled" in z.state_label.text()
    assert z.step_up.isEnabled()

    # a +10 nm step: the Z output jumps by 10 nm / (nm per DAQ volt)
    before = loop.controller.last_output_v
    z.step.set_text("10")
    z.step_form.revalidate()
    ticks_at_step = loop.ticks
    z.apply_step(+1)
    qtbot.waitUntil(lambda: loop.ticks >= ticks_at_step + 5, timeout=30000)
    h = history()
    assert h["step_v"][-1] == pytest.approx(10.0 / z_nm_per_daq_v())
    assert "+10 nm" in z.step_total.text()

    # the charts follow the history (timer at 10 Hz), in V and in nm
    qtbot.waitUntil(lambda: z.zv_curve.xData is not None and z.zv_curve.xData.size >= ticks_at_step + 3,
                    timeout=30000)
    x, zv = z.zv_curve.xData, z.zv_curve.yData
    znm = z.znm_curve.yData
    assert x[-1] == 0.0 and np.all(np.diff(x) > 0)
    np.testing.assert_allclose(znm, zv * z_nm_per_daq_v())  # in nm (the axis reads nm)
    assert zv[-1] - before > 0.9 * 10.0 / z_nm_per_daq_v()  # the step shows up in the Z chart
    assert z.err_curve.yData.size == zv.size and z.ferr_curve.yData.size == zv.size
    assert int(z.h["ticks"].text()) >= ticks_at_step
    qtbot.waitUntil(lambda: "ms" in z.h["period"].text(), timeout=30000)  # health: a few times a second
    assert "p99" in z.h["jitter"].text() and "ms" in z.h["jitter"].text()
    assert f"{z_resolution_nm():.4g} nm" in z.h["resolution"].text()
    assert asked and set(asked) == {int(np.ceil(30.0 / loop.period_s)) + 2}  # the 30 s window
    z.window.setCurrentText("10 s")
    n_asked = len(asked)
    qtbot.waitUntil(lambda: len(asked) > n_asked, timeout=30000)
    assert asked[-1] == int(np.ceil(10.0 / loop.period_s)) + 2

    # hold freezes the controller part; enable closes the loop again
    z.hold()
    qtbot.waitUntil(lambda: not history()["enabled"][-1], timeout=30000)
    z.enable()
    qtbot.waitUntil(lambda: bool(history()["enabled"][-1]), timeout=30000)

    # closing the window puts the rig in its configured safe state; "hold": loop
    # stopped, Z held at its last output
    rig = window.session.rig
    rig.safe_state = "hold"
    window.close()
    assert not loop.running
    held = loop.controller.last_output_v
    assert rig.plant.z_command_v == pytest.approx(held, abs=1e-3)  # the DAQ is closed: ask the plant
    assert not loop.controller.enabled


def test_invalid_controller_refused_at_the_field(qtbot, window):
    z = window.show_panel("z")
    z.f["period_s"].set_text("0")
    z.form.revalidate()
    assert z.f["period_s"].is_marked() and not z.start_button.isEnabled()
    z.f["period_s"].set_text("0.03")
    z.f["filter_tau_s"].set_text("-1")
    z.form.revalidate()
    assert z.f["filter_tau_s"].is_marked() and ">= 0" in z.f["filter_tau_s"].error_text()
    z.f["filter_tau_s"].set_text("2")
    z.kind.setCurrentIndex(z.kind.findData("tf"))
    z.f["den"].set_text("1, -1")  # pole in the right half plane
    z.form.revalidate()
    assert z.f["den"].is_marked() and "Re(s) < 0" in z.f["den"].error_text()
    assert not z.start_button.isEnabled()
    z.f["den"].set_text("1, 0")
    z.form.revalidate()
    assert z.start_button.isEnabled()
    z.start_loop()
    loop = window.session.zloop
    qtbot.waitUntil(lambda: loop.ticks >= 2, timeout=30000)
    z.step.set_text("5000")  # beyond the output span of the Z command
    z.step_form.revalidate()
    assert z.step.is_marked() and not z.step_up.isEnabled()
    z.stop_loop()
    assert not loop.running and "Z held" in z.state_label.text()


@pytest.fixture
def engaged_window(qtbot, tmp_path):
    """The window on a virtual clock with the virtual AFM tapping at the setpoint (the
    way ``afm-lab zloop`` sets it up) and a slow drift, so the loop has work to do."""
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    assert session.connected, session.message
    prepare_sim_tapping(session.rig)
    session.rig.plant.set_drift_nm_per_s(0.5)
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=PANELS)
    qtbot.addWidget(w)
    w.show()
    yield w
    w.close()


def _type(qtbot, field, text: str) -> None:
    field.edit.selectAll()
    field.edit.clear()
    qtbot.keyClicks(field.edit, text)


def _pass_time(w, seconds: float) -> None:
    """Let the rig's virtual time pass (the loop ticks meanwhile), as a procedure waiting would."""
    w.session.rig.clock.sleep(seconds)


def test_typed_gains_take_effect_bumplessly_while_the_loop_runs(qtbot, engaged_window):
    w = engaged_window
    z = w.show_panel("z")
    qtbot.waitUntil(lambda: z.start_button.isEnabled(), timeout=5000)
    qtbot.mouseClick(z.start_button, Qt.LeftButton)
    loop = w.session.zloop
    assert loop is not None and loop.running
    _pass_time(w, 3.0)
    kp0, ki0 = loop.controller.kp, loop.controller.ki
    qtbot.waitUntil(lambda: f"kp {kp0:.6g} V/V" in z.effect_label.text(), timeout=5000)
    assert z.apply_button.isEnabled() and z.apply_button.text() == "&Apply"

    # typed but not applied: marked as such, the loop untouched
    _type(qtbot, z.f["kp"], f"{2 * kp0:.6g}")
    qtbot.waitUntil(lambda: "kp" in z.edited, timeout=5000)
    assert "italic" in z.f["kp"].edit.styleSheet()
    assert z.f["kp"].edit.toolTip().startswith(f"edited, not applied (in effect: {kp0:.6g})")
    assert "ki" not in z.edited
    assert loop.status()["controller"]["kp"] == kp0

    # Enter applies it at the next tick, without a jump in Z
    normal = float(np.max(np.abs(np.diff(loop.history(last_n=30)["output_v"]))))
    assert normal > 0  # the loop follows the drift: Z moves every tick
    n_switch = loop.ticks
    qtbot.keyClick(z.f["kp"].edit, Qt.Key_Return)
    assert "applied" in w.statusBar().currentMessage()
    _pass_time(w, 1.0)
    st = loop.status()
    assert st["controller"]["kp"] == pytest.approx(2 * kp0, rel=1e-5)
    assert st["controller"]["ki"] == pytest.approx(ki0, rel=1e-9)  # as the entry shows it, 10 digits
    qtbot.waitUntil(lambda: f"kp {2 * kp0:.6g} V/V" in z.effect_label.text(), timeout=5000)
    qtbot.waitUntil(lambda: not z.edited and "italic" not in z.f["kp"].edit.styleSheet(), timeout=5000)
    out = loop.history()["output_v"]
    assert abs(out[n_switch] - out[n_switch - 1]) <= max(normal, 1e-9)  # the switch tick
    assert np.max(np.abs(np.diff(out[n_switch - 1 : n_switch + 30]))) <= 5 * max(normal, 1e-9)
    assert w.session.rig.plant.z_command_v == pytest.approx(loop.controller.last_output_v, abs=1e-3)

    # ki typed, the Apply button clicked
    _type(qtbot, z.f["ki"], f"{0.5 * ki0:.6g}")
    qtbot.waitUntil(lambda: "ki" in z.edited, timeout=5000)
    qtbot.mouseClick(z.apply_button, Qt.LeftButton)
    _pass_time(w, 0.1)
    assert loop.status()["controller"]["ki"] == pytest.approx(0.5 * ki0, rel=1e-5)
    qtbot.waitUntil(lambda: f"ki {0.5 * ki0:.6g} V/(V s)" in z.effect_label.text() and not z.edited,
                    timeout=5000)

    # a bad gain is refused at its field; the loop keeps the gains in effect
    _type(qtbot, z.f["kp"], "-1")
    qtbot.keyClick(z.f["kp"].edit, Qt.Key_Return)
    assert z.f["kp"].is_marked() and "0 <= x" in z.f["kp"].error_text()  # its description: 0 <= kp <= max gain
    assert "not applied" in w.statusBar().currentMessage()
    _pass_time(w, 0.1)
    assert loop.status()["controller"]["kp"] == pytest.approx(2 * kp0, rel=1e-5)
    _type(qtbot, z.f["kp"], f"{2 * kp0:.6g}")
    # another period needs a restart: refused at the period entry
    _type(qtbot, z.f["period_s"], "0.05")
    qtbot.keyClick(z.f["period_s"].edit, Qt.Key_Return)
    assert z.f["period_s"].is_marked() and "restart" in z.f["period_s"].error_text()
    assert loop.period_s == pytest.approx(0.03) and loop.running

    # with the loop off, Enter only validates
    _type(qtbot, z.f["period_s"], "0.03")
    qtbot.mouseClick(z.stop_button, Qt.LeftButton)
    assert not loop.running and not z.apply_button.isEnabled()
    qtbot.waitUntil(lambda: "no loop running" in z.effect_label.text(), timeout=5000)
    ticks = loop.ticks
    _type(qtbot, z.f["kp"], f"{3 * kp0:.6g}")
    qtbot.keyClick(z.f["kp"].edit, Qt.Key_Return)
    assert not loop.running and loop.ticks == ticks and w.session.zloop is loop
    assert loop.controller.kp == pytest.approx(2 * kp0, rel=1e-5) and not z.edited


def test_a_lone_typed_gain_marks_the_other_and_start_stays_off(qtbot, window):
    """Kp typed without Ki (or the reverse) is refused at the empty field, as the
    approach and ``afm-lab zloop`` refuse it: never filled in from the default."""
    z = window.show_panel("z")
    _type(qtbot, z.f["kp"], "0.05")
    qtbot.keyClick(z.f["kp"].edit, Qt.Key_Return)
    qtbot.waitUntil(lambda: z.f["ki"].is_marked(), timeout=5000)
    assert "kp is given" in z.f["ki"].error_text() and not z.start_button.isEnabled()
    _type(qtbot, z.f["ki"], "0.5")
    qtbot.keyClick(z.f["ki"].edit, Qt.Key_Return)
    qtbot.waitUntil(lambda: z.start_button.isEnabled(), timeout=5000)
    assert not z.f["ki"].is_marked() and not z.f["kp"].is_marked()


def test_hidden_entries_of_the_other_controller_kind_never_block_start(qtbot, window):
    """PI chosen: a bad transfer-function entry (hidden) is not read; the form error
    only names entries on show. A transfer function with an empty num uses kp, ki: a
    bad (hidden) kp is shown at the num entry."""
    z = window.show_panel("z")
    assert z.kind.currentData() == "pi"
    z.kind.setCurrentIndex(z.kind.findData("tf"))
    _type(qtbot, z.f["num"], "abc")
    qtbot.keyClick(z.f["num"].edit, Qt.Key_Return)
    assert z.f["num"].is_marked() and not z.start_button.isEnabled()
    assert "not valid (num" in z.start_button.toolTip()  # the disabled Start says why
    z.kind.setCurrentIndex(z.kind.findData("pi"))  # num is hidden now
    qtbot.waitUntil(lambda: z.start_button.isEnabled(), timeout=5000)
    assert not z.form_error.isVisible() and not z.f["num"].is_marked()
    assert z.start_button.toolTip() == z.start_button.property("normal_tip")  # its own tooltip back

    _type(qtbot, z.f["num"], "")
    _type(qtbot, z.f["kp"], "-5")
    _type(qtbot, z.f["ki"], "1")
    qtbot.keyClick(z.f["ki"].edit, Qt.Key_Return)
    assert z.f["kp"].is_marked() and not z.start_button.isEnabled()
    z.kind.setCurrentIndex(z.kind.findData("tf"))  # kp hidden, num empty: num is kp + ki/s
    qtbot.waitUntil(lambda: z.f["num"].is_marked(), timeout=5000)
    assert "empty num(s) is the PI controller" in z.f["num"].error_text() and "kp" in z.f["num"].error_text()
    assert z.form_error.text().startswith("num:") and not z.start_button.isEnabled()
    _type(qtbot, z.f["num"], "0.05, 0.5")  # a num of its own: the PI entries are not used
    qtbot.keyClick(z.f["num"].edit, Qt.Key_Return)
    qtbot.waitUntil(lambda: z.start_button.isEnabled(), timeout=5000)


def test_disabled_loop_buttons_say_why(qtbot, window):
    z = window.show_panel("z")
    # the buttons' own tooltips (shown while enabled)
    normal = {b: b.property("normal_tip") for b in (z.apply_button, z.enable_button, z.hold_button, z.stop_button,
                                                    z.step_up, z.step_down)}
    assert all(normal[b] for b in (z.apply_button, z.enable_button, z.hold_button, z.stop_button))
    z.refresh(force=True)
    assert not z.apply_button.isEnabled()
    assert z.apply_button.toolTip() == "no loop running: Start loop applies the entries"
    for b in (z.enable_button, z.hold_button, z.stop_button, z.step_up, z.step_down):
        assert not b.isEnabled() and b.toolTip().startswith("no loop running"), (b.text(), b.toolTip())
    qtbot.waitUntil(lambda: z.start_button.isEnabled(), timeout=5000)
    qtbot.mouseClick(z.start_button, Qt.LeftButton)
    loop = window.session.zloop
    assert loop is not None and loop.running
    z.refresh(force=True)
    for b in (z.apply_button, z.hold_button, z.stop_button, z.step_up, z.step_down):
        assert b.isEnabled() and b.toolTip() == normal[b], b.text()
    assert not z.enable_button.isEnabled() and z.enable_button.toolTip() == "the loop is enabled already"
    # the panel's reason, or the conflict guard's (the Z loop holds Z)
    assert not z.start_button.isEnabled() and z.start_button.toolTip() in (
        "the loop runs: Apply puts changed entries in effect", "running: the Z loop")
    qtbot.mouseClick(z.hold_button, Qt.LeftButton)
    assert not z.hold_button.isEnabled() and "held already" in z.hold_button.toolTip()
    assert z.enable_button.isEnabled() and z.enable_button.toolTip() == normal[z.enable_button]
    _type(qtbot, z.step, "0")
    qtbot.keyClick(z.step.edit, Qt.Key_Return)
    qtbot.waitUntil(lambda: not z.step_up.isEnabled(), timeout=5000)
    z.refresh(force=True)
    assert z.step_up.toolTip().startswith("the step is not valid: a step size > 0 nm")
    qtbot.mouseClick(z.stop_button, Qt.LeftButton)
    assert not loop.running
    assert z.stop_button.toolTip() == "the loop is stopped (Z held): Start loop first"
    assert z.hold_button.toolTip() == "the loop is stopped (Z held): Start loop first"


def test_health_and_present_z_texts_carry_no_float_noise(qtbot, window):
    from afm_lab.ui.z_panel import ms_text, z_text
    from afm_lab.zcontrol.resolution import daq_lsb_v

    assert ms_text(3.55e-15) == "0 ms" and ms_text(0.0305) == "30.5 ms" and ms_text(float("nan")) == "-"
    assert z_text(9.9101e-19, z_nm_per_daq_v()) == "+0 V = +0 nm"
    assert z_text(-4.4, 400.0) == "-4.4 V = -1760 nm"
    assert z_text(daq_lsb_v(), 400.0).startswith("+0.00030518 V")  # one DAQ code is shown
    z = window.show_panel("z")
    assert "µm" in z.h["resolution"].text() and " um" not in z.h["resolution"].text()
    axis = z.znm_plot.getAxis("left")
    assert axis.labelUnits == "nm" and not axis.autoSIPrefix  # the empty chart reads nm, not (m)
