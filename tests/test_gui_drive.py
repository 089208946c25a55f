"""Drive panel against the virtual AFM: load and switch a waveform and see the digitizer
signal change; invalid entries are refused at the field; sweep plans."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QMessageBox

from afm_lab.acquisition import acquire_record
from afm_lab.config.limits import LAB
from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.session import Session


@pytest.fixture
def session(qtbot, tmp_path):
    s = Session.open("sim", runs_dir=tmp_path / "runs")
    assert s.connected, s.message
    yield s
    s.shutdown()


@pytest.fixture
def panel(qtbot, session):
    p = DrivePanel(session)
    qtbot.addWidget(p)
    p.form.revalidate()
    return p


def _ptp_v(session) -> float:
    """Peak-to-peak photodiode volts of a short record (after the cantilever settled)."""
    session.rig.clock.sleep(0.02)  # > 8Q/omega0 = 2.7 ms settling
    rec = acquire_record(session.rig.digitizer, 25e6, 50_000, 10.0, clock=session.rig.clock)
    return float(np.ptp(rec.volts))


def _wait_idle(qtbot, panel):
    qtbot.waitUntil(lambda: not panel._busy, timeout=10000)


def test_load_and_switch_changes_the_digitizer_signal(qtbot, panel, session):
    assert panel.load_button.isEnabled()
    assert not panel.switch_button.isEnabled()  # nothing queued yet
    panel.load_next()
    _wait_idle(qtbot, panel)
    assert session.rig.generator.is_running()
    assert "generator reports: 294.9000 kHz, 25.0 mV, B = 0.00" in panel.playing_label.text()
    first = _ptp_v(session)
    # 0.025 V at resonance -> ~24 nm free amplitude -> 2 x 24 / 15 V peak-to-peak
    assert first == pytest.approx(2 * 0.025 * LAB.drive_gain_nm_per_v / LAB.photodiode_nm_per_v, rel=0.15)

    panel.f["drive_v"].set_text("0.0125")
    panel.form.revalidate()
    panel.load_next()
    _wait_idle(qtbot, panel)
    assert "12.5 mV" in panel.queued_label.text()
    assert panel.switch_button.isEnabled()
    playing_before = session.rig.generator.playing()
    assert _ptp_v(session) == pytest.approx(first, rel=0.02)  # queued only: nothing changed yet

    panel.switch()
    qtbot.waitUntil(lambda: panel.queued is None, timeout=30000)
    assert session.rig.generator.playing() != playing_before
    assert "12.5 mV" in panel.playing_label.text(), panel.queued_label.text()
    assert _ptp_v(session) == pytest.approx(first / 2, rel=0.05)

    panel.drive_off()
    qtbot.waitUntil(lambda: panel.playing is None, timeout=30000)
    assert not session.rig.generator.is_running()


def test_design_shows_quantized_frequency_and_largest_B(qtbot, panel):
    panel.f["freq_hz"].set_text("294937")
    panel.form.revalidate()
    wf = panel.design.waveform
    assert wf.freq_hz == pytest.approx(294900.0)  # 100 Hz resolution at 10 MS/s, 1e5 samples
    assert panel.r["freq"].text() == "294900 Hz (steps of 100 Hz)"  # digits of the resolution, no float noise
    assert "-37" in panel.r["error"].text()
    assert float(panel.r["max_B"].text()) == pytest.approx(wf.output_limit_v / 0.025 - 1, rel=1e-6)  # eq. 23
    x, y = panel.drive_curve.getData()
    assert np.max(np.abs(y)) == pytest.approx(wf.peak_v, rel=1e-3)


def test_invalid_entries_are_refused_at_the_field(qtbot, panel):
    panel.f["B"].set_text("500")  # A(1 + B) > 10 V: B is what is wrong for this A, not A
    panel.form.revalidate()
    assert not panel.load_button.isEnabled()
    assert panel.f["B"].is_marked() and not panel.f["drive_v"].is_marked()
    assert "-399 <= B <= 399 for A = 0.025 V" in panel.f["B"].error_text()
    panel.f["B"].set_text("0")
    panel.f["n_samples"].set_text("100002")  # not a multiple of the 4-sample quantum
    panel.form.revalidate()
    assert panel.f["n_samples"].is_marked() and "multiple of 4" in panel.f["n_samples"].error_text()
    assert not panel.load_button.isEnabled()
    panel.f["n_samples"].set_text("100000")
    panel.f["sample_rate_hz"].set_text("2e8")  # above the card's 100 MS/s
    panel.form.revalidate()
    assert panel.f["sample_rate_hz"].is_marked() and not panel.load_button.isEnabled()
    panel.f["sample_rate_hz"].set_text("1e7")
    panel.mode.setCurrentIndex(panel.mode.findData("trajectory"))
    panel.f["gamma"].set_text("0.3")
    panel.form.revalidate()
    assert panel.f["gamma"].is_marked() and "0.25" in panel.f["gamma"].error_text()
    panel.f["gamma"].set_text("0.1")
    panel.form.revalidate()
    assert panel.load_button.isEnabled()
    assert panel.design.trajectory is not None
    assert panel.design.waveform.B == pytest.approx(panel.design.trajectory.B)


def test_sweep_plan_and_play(qtbot, panel, session):
    panel.p["start_hz"].set_text("294700")
    panel.p["stop_hz"].set_text("295100")
    panel.p["step_hz"].set_text("100")
    panel.plan_form.revalidate()
    panel.make_plan()
    assert panel.plan_table.rowCount() == 5
    assert "5 points" in panel.plan_summary.text() and "planned total" in panel.plan_summary.text()
    panel.play_sweep()
    etas: list[str] = []
    panel.plan_progress.job.progress.connect(lambda f, s: etas.append(panel.plan_progress.eta.text()))
    with qtbot.waitSignal(panel.plan_progress.job.succeeded, timeout=20000):
        pass
    assert panel.plan_progress.bar.value() == 1000
    # While sweeping: elapsed / remaining from the points done.
    assert any("elapsed /" in e and "remaining" in e and "points)" in e for e in etas), etas
    assert panel.point_overhead_s >= 0.0  # measured by this sweep, for the next plan
    assert "295100.0 Hz" in panel.plan_progress.status.text()
    assert "295.1000 kHz" in panel.playing_label.text()
    panel.p["step_hz"].set_text("10")  # below the 100 Hz record resolution
    panel.plan_form.revalidate()
    assert panel.p["step_hz"].is_marked() and not panel.plan_button.isEnabled()


def test_load_next_without_phase_continuous_switching_waits_for_switch(qtbot, panel, session):
    """A generator that cannot switch at the record boundary: Load next only queues (the
    drive keeps playing), Switch restarts the generator with the queued waveform."""
    from afm_lab.instruments.base import GeneratorCapabilities

    session.rig.generator.capabilities = GeneratorCapabilities(phase_continuous_switching=False,
                                                               notes="benchtop-like test double")
    panel.load_next()
    _wait_idle(qtbot, panel)
    first = _ptp_v(session)
    assert panel.control.restarts == 1
    panel.f["drive_v"].set_text("0.0125")
    panel.form.revalidate()
    panel.load_next()
    _wait_idle(qtbot, panel)
    assert "Switch restarts the generator" in panel.queued_label.text()
    assert "cannot switch phase-continuously" in panel.queued_label.toolTip()  # the details on hover
    assert panel.control.restarts == 1 and _ptp_v(session) == pytest.approx(first, rel=0.02)
    panel.switch()
    box = panel.restart_box  # a restart is asked first
    assert box is not None and panel.control.restarts == 1
    qtbot.mouseClick(box.button(QMessageBox.Yes), Qt.LeftButton)
    qtbot.waitUntil(lambda: panel.queued is None and not panel._busy, timeout=30000)
    assert panel.control.restarts == 2 and panel.control.switches == 0
    assert "12.5 mV" in panel.playing_label.text()
    assert _ptp_v(session) == pytest.approx(first / 2, rel=0.05)


def test_gui_uses_only_public_names_of_other_objects():
    """No ``obj._private`` access in afm_lab/ui (only ``self._x`` of the GUI's own classes)."""
    import re
    from pathlib import Path

    import afm_lab.ui

    pattern = re.compile(r"(?<!\bself)\.\_[a-z]\w*")
    hits = []
    for path in Path(afm_lab.ui.__file__).parent.glob("*.py"):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if pattern.search(code):
                hits.append(f"{path.name}:{n}: {line.strip()}")
    assert hits == []
