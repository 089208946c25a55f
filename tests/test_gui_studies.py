"""Simulation studies panel: run a sweep in a study process, overlay, export PNG/CSV, refuse bad
entries at the field."""

from __future__ import annotations

import csv
import multiprocessing
import os

import numpy as np
import pytest

from afm_lab.sim.physics.studies import amplitude_sweep
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session
from afm_lab.ui.studies_panel import PRESETS, StudiesPanel
from afm_lab.zcontrol.loop_process import HOST_NAME


def study_children() -> list:
    """The study processes still alive (a Z loop's host of another test's rig is not one)."""
    return [p for p in multiprocessing.active_children() if p.name != HOST_NAME]


@pytest.fixture
def panel(qtbot):
    session = Session(None, "sim", "")
    p = StudiesPanel(session)
    qtbot.addWidget(p)
    yield p
    session.shutdown()


def _run(qtbot, panel):
    panel.form.revalidate()
    assert panel.run_button.isEnabled()
    panel.start()
    with qtbot.waitSignal(panel.job.done, timeout=30000):
        pass


def test_sweep_runs_in_a_study_process_and_matches_the_sim_core(qtbot, panel, tmp_path):
    panel.f_xs.set_text("0.4")
    panel.f_b.set_text("0")
    panel.f_beta.set_text("0.95:1.05:0.01")
    panel.direction.setCurrentText("forward")
    panel.free.setChecked(False)
    _run(qtbot, panel)
    assert [c.label for c in panel.curves] == ["xs=0.4 B=0 forward"]
    # computed in a child process, not on a thread of the GUI's, and no child left
    assert panel.study_pid is not None and panel.study_pid != os.getpid()
    assert study_children() == []
    expected = amplitude_sweep(CantileverModel(), np.arange(0.95, 1.05 + 1e-9, 0.01), 0.4, 0.0, "forward")
    np.testing.assert_allclose(panel.curves[0].y, expected.amplitude, rtol=1e-9)
    assert panel.table.rowCount() == 1
    assert panel.progress.bar.value() == 1000

    # overlay a second distance, keeping the first
    panel.overlay.setChecked(True)
    panel.f_xs.set_text("0.8")
    _run(qtbot, panel)
    assert [c.label for c in panel.curves] == ["xs=0.4 B=0 forward", "xs=0.8 B=0 forward"]

    png = panel.export_png(tmp_path / "sweep.png")
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    rows = list(csv.reader(open(panel.export_csv(tmp_path / "sweep.csv"))))
    assert rows[0] == ["curve", "x_name", "x", "y_name", "y"]
    assert len(rows) == 1 + 2 * 11
    assert rows[1][0] == "xs=0.4 B=0 forward" and float(rows[1][2]) == pytest.approx(0.95)


def test_invalid_entries_are_refused_at_the_field(qtbot, panel):
    panel.f_b.set_text("80")  # |B| < 3Q/4 = 75 at Q = 100
    panel.form.revalidate()
    assert not panel.run_button.isEnabled()
    assert panel.f_b.is_marked() and "3Q/4" in panel.f_b.error_text()
    panel.f_b.set_text("2")
    panel.f_xs.set_text("0.4, -1")
    panel.form.revalidate()
    assert panel.f_xs.is_marked() and "xs > 0" in panel.f_xs.error_text()
    assert not panel.f_b.is_marked()
    panel.f_xs.set_text("0.4")
    panel.f_beta.set_text("1.1:0.9:0.01")  # empty range
    panel.form.revalidate()
    assert panel.f_beta.is_marked() and not panel.run_button.isEnabled()
    panel.f_beta.set_text("0.9:1.1:0.01")
    panel.form.revalidate()
    assert panel.run_button.isEnabled()


def test_presets_fill_the_entries_and_persist(qtbot, panel, tmp_path):
    panel.apply_preset("Figure 4.7: peak sensitivity vs xs")
    assert panel.study.currentData() == "peak"
    assert panel.f_xs.text() == PRESETS["Figure 4.7: peak sensitivity vs xs"]["xs"]
    assert panel.f_beta.isHidden()  # peak sensitivity has no beta range
    settings = open_settings(str(tmp_path / "gui.ini"))
    panel.save_state(settings)
    other = StudiesPanel(Session(None, "sim", ""))
    qtbot.addWidget(other)
    other.restore_state(settings)
    assert other.study.currentData() == "peak"
    assert other.f_xs.text() == panel.f_xs.text()


def test_cancel_stops_a_study(qtbot, panel):
    panel.f_xs.set_text("0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8")
    panel.f_beta.set_text("0.9:1.6:0.001")
    panel.direction.setCurrentText("both")
    panel.form.revalidate()
    panel.start()
    with qtbot.waitSignal(panel.job.cancelled, timeout=30000):
        panel.progress.cancel_button.click()
    assert "cancelled" in panel.progress.status.text()


def test_sensitivity_by_xs_and_step_response(qtbot, panel):
    from afm_lab.sim.physics.studies import sensitivity, step_response

    panel.study.setCurrentIndex(panel.study.findData("sensitivity"))
    panel.f_xs.set_text("0.6, 0.8")
    panel.f_b.set_text("0")
    panel.f_beta.set_text("1.0")  # one beta, several xs: S against xs (Fig. 4.3)
    panel.f_dxs.set_text("-0.1")
    _run(qtbot, panel)
    (curve,) = panel.curves
    assert curve.x_name == "xs" and list(curve.x) == [0.6, 0.8]
    model = CantileverModel()
    assert curve.y[1] == pytest.approx(sensitivity(model, 1.0, 0.8, -0.1, 0.0).sensitivity, rel=1e-9)

    panel.study.setCurrentIndex(panel.study.findData("step"))
    panel.f_xs.set_text("0.8")
    panel.f_beta_step.set_text("1.0")
    _run(qtbot, panel)
    (curve,) = panel.curves
    ref = step_response(model, 1.0, 0.8, -0.1, 0.0)
    np.testing.assert_allclose(curve.y, ref.period_amplitude)
    assert f"{ref.settling_tau:.0f} tau" in curve.summary


def test_branches_study_shows_unstable_branch_and_folds(qtbot, panel):
    from afm_lab.sim.physics.studies import continue_branch
    from afm_lab.ui.studies_panel import PRESETS as _P

    assert any(p["study"] == "branches" for p in _P.values())
    panel.study.setCurrentIndex(panel.study.findData("branches"))
    panel.f_xs.set_text("0.5")
    panel.f_b.set_text("0")
    panel.f_beta.set_text("0.9:1.8:0.1")
    _run(qtbot, panel)
    labels = [c.label for c in panel.curves]
    assert any("unstable" in lab for lab in labels) and any("stable #1" in lab for lab in labels)
    folds = [c for c in panel.curves if c.label.endswith("folds")]
    assert len(folds) == 1 and "drop" in folds[0].summary and "jump" in folds[0].summary
    expected = continue_branch(CantileverModel(), "beta", 0.9, 1.8, xs_norm=0.5)
    np.testing.assert_allclose(folds[0].x, [f.beta for f in expected.folds], rtol=1e-9)
    dashed = [c for c in panel.curves if "unstable" in c.label]
    from PySide6.QtCore import Qt

    from afm_lab.ui.studies_panel import LINE_STYLES

    assert all(LINE_STYLES[c.style["style"]] == Qt.DashLine for c in dashed)
    assert panel.table.rowCount() == len(panel.curves)


def _start_long_study(qtbot, panel):
    panel.f_xs.set_text("0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8")
    panel.f_beta.set_text("0.9:1.6:0.0005")
    panel.direction.setCurrentText("both")
    panel.form.revalidate()
    panel.start()
    qtbot.waitUntil(lambda: panel.study_pid is not None, timeout=60000)
    return panel.study_pid


def test_a_killed_study_process_is_one_error_line(qtbot, panel):
    import signal

    messages: list[str] = []
    panel.status_message.connect(messages.append)
    pid = _start_long_study(qtbot, panel)
    assert pid != os.getpid()
    with qtbot.waitSignal(panel.job.failed, timeout=15000):
        os.kill(pid, signal.SIGKILL)
    (line,) = [m for m in messages if m.startswith("study failed")]
    assert "\n" not in line and "study sweep" in line
    assert panel.run_button.isEnabled() or panel.job.state == "failed"
    assert study_children() == []


def test_closing_the_session_ends_the_study_process(qtbot):
    session = Session(None, "sim", "")
    panel = StudiesPanel(session)
    qtbot.addWidget(panel)
    pid = _start_long_study(qtbot, panel)
    session.shutdown()
    assert study_children() == []
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
