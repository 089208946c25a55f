"""Z control panel against the virtual AFM (wall clock): start the loop, apply a step and
see the strip charts move; hold/enable; health and resolution; invalid controllers
refused at the field; closing the window stops the loop holding Z."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.main_window import MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session
from afm_lab.ui.z_panel import ZPanel
from afm_lab.zcontrol import z_nm_per_daq_v, z_resolution_nm

PANELS = (("drive", DrivePanel), ("z", ZPanel))


@pytest.fixture
def window(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs")
    assert session.connected, session.message
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=PANELS)
    qtbot.addWidget(w)
    w.show()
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
    np.testing.assert_allclose(znm, zv * z_nm_per_daq_v() * 1e-9)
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
