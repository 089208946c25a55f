"""Experiments panel against the virtual AFM: a quick frequency response with progress,
live plot, results table and run file; entries refused at the field; closing during an
experiment leaves a valid run file and a held Z."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.runfile import open_run
from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.experiments_panel import ExperimentsPanel
from afm_lab.ui.main_window import MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session
from afm_lab.ui.z_panel import ZPanel
from afm_lab.zcontrol import z_command_limits_v

#: How long a procedure may take before the test calls it hung (a guard, not a speed
#: check: an approach takes 30-100 s of wall time on a loaded two-core machine).
HANG_MS = 300_000


@pytest.fixture
def panel(qtbot, tmp_path):
    # A virtual clock: the procedure runs deterministically and faster than real time.
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    assert session.connected, session.message
    p = ExperimentsPanel(session)
    qtbot.addWidget(p)
    yield p
    session.shutdown()


def _choose(panel, key):
    panel.choice.setCurrentIndex(panel.choice.findData(key))
    assert panel.key == key


def test_quick_frequency_response(qtbot, panel):
    _choose(panel, "freqresp")
    panel.set_params("freqresp", start_hz=294_500, stop_hz=295_300, step_hz=100, direction="up")
    assert panel.start_button.isEnabled(), panel.form_error.text()
    partials, etas = [], []
    panel.start()
    panel.job.partial.connect(lambda s: partials.append(s))
    panel.job.progress.connect(lambda f, s: etas.append(panel.progress.eta.text()))
    with qtbot.waitSignal(panel.job.succeeded, timeout=HANG_MS):
        pass
    res = panel.result
    assert res.status == "completed"
    assert partials  # the plot grew while the sweep ran
    assert any("left" in e for e in etas)  # progress shows the time remaining
    curve = res.curves[0]
    assert len(curve.freq_hz) == 9
    peak = int(np.argmax(curve.amplitude_v))
    assert curve.freq_hz[peak] == pytest.approx(294_900, abs=150)  # the free resonance
    # the plot shows the measured curve, the table the results, the run file exists
    items = panel.plot.getPlotItem().listDataItems()
    assert items and items[0].getData()[0].size == 9
    rows = {panel.table.item(r, 0).text(): panel.table.item(r, 1).text() for r in range(panel.table.rowCount())}
    assert rows["status"] == "completed"
    run = open_run(res.run_path)
    assert run.complete and run.results["procedure"]["status"] == "completed"
    np.testing.assert_allclose(run.tables["curve0"]["amplitude_v"], curve.amplitude_v)
    assert str(res.run_path) in panel.run_label.text()
    assert panel.progress.bar.value() == 1000


def test_entries_refused_at_the_field(qtbot, panel):
    _choose(panel, "tune")
    panel.set_params("tune", span_hz=400_000)  # wider than the nominal frequency
    assert not panel.start_button.isEnabled()
    field = panel.param_forms["tune"].fields["span_hz"]
    assert field.is_marked() and "span < nominal_hz" in field.error_text()
    panel.set_params("tune", span_hz=20_000, sweep_drive_v=20.0)  # above the 10 V output
    assert panel.param_forms["tune"].fields["sweep_drive_v"].is_marked()
    panel.set_params("tune", sweep_drive_v=0.01)
    assert panel.start_button.isEnabled()
    _choose(panel, "freqresp")
    panel.set_params("freqresp", B_values=(0.0, 500.0))  # A(1+B) above the output limit
    assert not panel.start_button.isEnabled()
    _choose(panel, "series")  # needs a Z loop (from the approach)
    assert not panel.start_button.isEnabled() and "approach" in panel.form_error.text()


def _retracted_v(rig) -> float:
    """The fully retracted Z command (the withdraw's target, DAQ volts; the chain's limits
    lie inside the simulated DAQ's range, and the rig may be closed already)."""
    return z_command_limits_v()[0]


def test_closing_during_an_experiment_keeps_the_run_file_and_withdraws(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs")  # wall clock, as the GUI runs
    panels = (("z", ZPanel), ("experiments", ExperimentsPanel))
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=panels)
    qtbot.addWidget(w)
    w.show()
    z = w.show_panel("z")
    z.start_loop()
    loop = session.zloop
    qtbot.waitUntil(lambda: loop.ticks >= 3, timeout=30000)
    exp = w.show_panel("experiments")
    _choose(exp, "freqresp")
    exp.set_params("freqresp", start_hz=290_000, stop_hz=300_000, step_hz=100)  # a long sweep
    exp.start()
    qtbot.waitUntil(lambda: exp.progress.bar.value() > 0, timeout=30000)
    assert exp.job.is_running()
    rig = session.rig
    w.close()
    files = sorted((tmp_path / "runs").glob("freqresp-*.h5"))
    assert len(files) == 1
    run = open_run(files[0])
    assert run.complete and run.results["procedure"]["status"] == "cancelled"
    assert run.results["procedure"]["safe_state"]["zloop"] == "stopped, Z held"
    assert not loop.running and not loop.controller.enabled
    # the rig's safe state (withdraw, the default): Z at the fully retracted end
    assert rig.safe_state == "withdraw"
    assert run.results["procedure"]["safe_state"]["withdraw"]["z_output_v"] == pytest.approx(_retracted_v(rig))
    assert rig.plant.z_command_v == pytest.approx(_retracted_v(rig), abs=1e-9)  # ground truth: the DAQ is closed
    assert not list((tmp_path / "runs").glob(".*.part"))


def test_tune_results_carry_over_to_the_drive_and_the_next_procedures(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    panels = (("drive", DrivePanel),
              ("experiments", ExperimentsPanel))
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=panels)
    qtbot.addWidget(w)
    exp = w.show_panel("experiments")
    _choose(exp, "tune")
    exp.set_params("tune", coarse_points=11, fine_points=9, nominal_hz=295_500)
    exp.start()
    with qtbot.waitSignal(exp.job.succeeded, timeout=HANG_MS):
        pass
    res = exp.result
    assert res.status == "completed" and res.f0_hz == pytest.approx(294_900, rel=1e-3)
    drive = w.panels["drive"]
    assert float(drive.f["resonance_hz"].text()) == pytest.approx(res.f0_hz, rel=1e-6)
    assert float(drive.f["Q"].text()) == pytest.approx(res.q, rel=1e-6)
    assert float(drive.f["drive_v"].text()) == pytest.approx(res.drive_v, rel=1e-6)
    assert "set by tune" in drive.playing_label.text()  # the drive panel follows the generator
    approach = exp.param_forms["approach"].fields
    assert float(approach["freq_hz"].text()) == pytest.approx(res.f0_hz, rel=1e-6)
    assert float(approach["drive_v"].text()) == pytest.approx(res.drive_v, rel=1e-6)
    assert float(exp.param_forms["series"].fields["q"].text()) == pytest.approx(res.q, rel=1e-6)
    w.close()


def test_approach_hands_its_loop_to_the_session_and_the_series_uses_it(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    panels = (("z", ZPanel), ("experiments", ExperimentsPanel))
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=panels)
    qtbot.addWidget(w)
    exp = w.show_panel("experiments")
    _choose(exp, "series")
    assert not exp.start_button.isEnabled()  # no loop yet
    _choose(exp, "approach")
    exp.start()
    etas: list[str] = []
    exp.job.progress.connect(lambda f, s: etas.append(exp.progress.eta.text()))
    with qtbot.waitSignal(exp.job.succeeded, timeout=HANG_MS):
        pass
    assert exp.result.status == "completed" and exp.result.engaged
    # The approach's own estimate, moving as it works (not one frozen figure).
    lefts = [e.split(", ")[1] for e in etas if e.endswith(" left")]
    assert len(set(lefts)) >= 3, etas
    assert session.zloop is exp.result.zloop
    z = w.panels["z"]
    z.refresh(force=True)
    assert int(z.h["ticks"].text()) == session.zloop.ticks > 0  # the Z panel shows the approach's loop
    # ... and its settings: the reference the hand-over chose, not the entry's default
    assert float(z.f["reference_v"].text()) == pytest.approx(exp.result.reference_v, rel=1e-9)
    assert float(z.f["kp"].text()) == pytest.approx(session.zloop.controller.settings()["kp"], rel=1e-9)
    free_v = exp.result.free_amplitude_v
    assert float(exp.param_forms["freqresp"].fields["free_amplitude_v"].text()) == pytest.approx(free_v, rel=1e-6)
    _choose(exp, "series")
    exp.set_params("series", b_over_q=(0.0,), repeats=2)
    assert exp.start_button.isEnabled(), exp.form_error.text()
    exp.start()
    with qtbot.waitSignal(exp.job.succeeded, timeout=HANG_MS):
        pass
    res = exp.result
    assert res.status == "completed" and len(res.rows) == 2
    assert all(np.isfinite(r.change_v) for r in res.rows)
    items = exp.plot.getPlotItem().listDataItems()
    assert items and items[0].yData.size == 2
    assert open_run(res.run_path).complete
    w.close()
