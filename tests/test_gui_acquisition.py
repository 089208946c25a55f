"""Acquisition panel against the virtual AFM: acquire with progress, save, reopen the run
file; export text; downsampled plotting of long records; closing during an acquisition
keeps what was acquired in a valid run file."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import Qt

from afm_lab.errors import InputError
from afm_lab.ui import acquisition_panel, plots

from afm_lab.runfile import open_run, read_text_record
from afm_lab.ui.acquisition_panel import AcquisitionPanel
from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.main_window import MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session
from gui_window import open_window

PANELS = (("drive", DrivePanel), ("acquisition", AcquisitionPanel))


@pytest.fixture
def window(qtbot, tmp_path):
    w = open_window(qtbot, tmp_path, PANELS)
    session = w.session
    drive = w.panels["drive"]
    drive.load_next()
    qtbot.waitUntil(lambda: drive.playing is not None, timeout=10000)
    session.rig.clock.sleep(0.02)  # let the cantilever settle
    yield w
    w.close()


def _acquire(qtbot, panel, samples: int):
    panel.f["record_samples"].set_text(str(samples))
    panel.form.revalidate()
    assert panel.acquire_button.isEnabled()
    seen = []
    panel.acquire()
    panel.job.progress.connect(lambda f, s: seen.append(f))
    with qtbot.waitSignal(panel.job.succeeded, timeout=20000):
        pass
    qtbot.waitUntil(lambda: panel.view is not None, timeout=20000)  # the analysis follows
    return seen


def test_acquire_with_progress_save_and_reopen(qtbot, window, tmp_path, monkeypatch):
    panel = window.show_panel("acquisition")
    seen = _acquire(qtbot, panel, 600_000)  # 3 fetch chunks of 2^18 samples
    log_text = window.log_panel.text()  # what was sent to the instruments
    assert "generator sim-fgen.write_waveform('drivea', <100000 samples>, info=" in log_text
    assert "generator sim-fgen.initiate('burst')" in log_text
    assert "digitizer sim-scope.configure_horizontal(2.5e+07, 600000)" in log_text
    assert seen and seen[-1] == pytest.approx(1.0)
    assert panel.progress.bar.value() == 1000 and "600000/600000" in panel.progress.status.text()
    rec = panel.record
    assert rec.n_samples == 600_000 and panel.unsaved
    # the drive (294.9 kHz, 0.025 V -> ~24 nm -> ~1.6 V amplitude) is what the analysis finds
    assert panel.view.freq_hz == pytest.approx(294_900, rel=1e-3)
    assert np.median(panel.view.cycle_amplitude_v) == pytest.approx(1.6, rel=0.1)
    y = panel.cycle_curve.yData  # the data given to the plot
    view = panel.view
    # filter settling is left out of the plot at both ends: ln(1e4) / (pi bw sin(pi/4)),
    # 21 cycles at the default 20 % band
    assert view.edge_cycles == 21
    shown = slice(view.edge_cycles, -view.edge_cycles)
    _, mean, std = plots.binned_mean_std(view.cycle_time_s[shown], view.cycle_amplitude_v[shown])
    np.testing.assert_array_equal(y, mean)  # the binned mean of the shown cycles (with its sigma band)
    np.testing.assert_array_equal(panel.cycle_band.upper.yData, mean + std)
    assert "21 filter-settling cycles" in panel.analysis_info.text()
    lo, _ = panel.region.getRegion()  # the expanded view starts past the settling too
    assert lo == pytest.approx(view.cycle_time_s[view.edge_cycles])
    assert panel.full_trace.overview.n_samples == rec.n_samples
    # the expanded view shows the selected section only, raw and filtered
    ex = panel.expanded_raw.xData
    assert 0 < ex.size < rec.n_samples and panel.expanded_filtered.yData.size == ex.size

    panel.note.setText("gui test record")
    path = panel.save()
    assert path is not None and path.exists() and not panel.unsaved
    run = open_run(path)
    assert run.complete and run.note == "gui test record"
    np.testing.assert_array_equal(run.record("photodiode").volts, rec.volts)
    assert run.record("photodiode").sample_rate_hz == rec.sample_rate_hz
    assert {"acquisition", "drive", "plant", "rig", "backend"} <= set(run.settings)
    assert run.tables["per_cycle_amplitude"]["amplitude_v"].size == panel.view.cycle_amplitude_v.size

    text = panel.export_text(tmp_path / "record.txt")
    back = read_text_record(text, rec.sample_rate_hz)
    np.testing.assert_array_equal(back.volts, rec.volts)
    with pytest.raises(InputError, match="--overwrite"):  # the method keeps refusing an existing file
        panel.export_text(text)
    # the Export button: the dialog asked "replace?" already, so the chosen file is replaced
    text.write_text("old\n")
    messages = []
    panel.status_message.connect(messages.append)
    monkeypatch.setattr(acquisition_panel.QFileDialog, "getSaveFileName", lambda *a, **k: (str(text), ""))
    qtbot.mouseClick(panel.export_button, Qt.MouseButton.LeftButton)  # on a worker
    qtbot.waitUntil(lambda: bool(messages) and messages[-1].startswith("exported"), timeout=20000)
    assert read_text_record(text, rec.sample_rate_hz).volts.size == rec.volts.size

    # reopen in the panel
    panel.record = None
    reopened = panel.open_run(path)
    np.testing.assert_array_equal(reopened.volts, rec.volts)
    assert not panel.unsaved and str(path) in panel.file_info.text()


def test_long_record_plot_is_downsampled(qtbot, window):
    panel = window.show_panel("acquisition")
    _acquire(qtbot, panel, 4_000_000)  # the card's maximum
    item = panel.full_plot.getPlotItem()
    assert item.ctrl.downsampleCheck.isChecked() and item.ctrl.autoDownsampleCheck.isChecked()
    assert item.ctrl.peakRadio.isChecked() and item.ctrl.clipToViewCheck.isChecked()
    trace = panel.full_trace
    qtbot.wait(50)
    assert 0 < trace.drawn_points() <= 2 * 8192 + 2  # the min/max envelope, not 4 M points
    # the envelope holds every sample's extremes
    assert trace.overview.y.max() == panel.record.volts.max() and trace.overview.y.min() == panel.record.volts.min()
    # zoom in: the raw samples of the visible span are drawn (peak-downsampled, clipped)
    vb = panel.full_plot.getViewBox()
    vb.setXRange(0.010, 0.011, padding=0)  # 1 ms = 25 000 samples
    qtbot.wait(50)
    x, y = trace.detail_item.xData, trace.detail_item.yData  # the raw samples given to the item
    assert x[0] <= 0.010 and x[-1] >= 0.011 and len(x) <= trace.detail_samples
    i = int(round(x[0] / panel.record.dt_s))
    np.testing.assert_array_equal(y[:100], panel.record.volts[i:i + 100])
    vb.setXRange(0.0, 0.16, padding=0)  # zoom out again: back to the envelope
    qtbot.wait(50)
    assert trace._shown is None and (trace.detail_item.xData is None or trace.detail_item.xData.size == 0)


def test_invalid_entries_refused_at_the_field(qtbot, window):
    panel = window.show_panel("acquisition")
    panel.f["record_samples"].set_text("5000000")  # above the 4 M-sample record memory
    panel.form.revalidate()
    assert panel.f["record_samples"].is_marked() and not panel.acquire_button.isEnabled()
    assert "4000000" in panel.f["record_samples"].error_text()
    panel.f["record_samples"].set_text("100000")
    panel.f["sample_rate_hz"].set_text("2e8")
    panel.form.revalidate()
    assert panel.f["sample_rate_hz"].is_marked() and not panel.acquire_button.isEnabled()
    panel.f["sample_rate_hz"].set_text("25e6")
    panel.form.revalidate()
    assert panel.acquire_button.isEnabled()


def test_closing_during_acquisition_keeps_a_valid_run_file(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs")
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=PANELS)
    qtbot.addWidget(w)
    w.show()
    drive = w.panels["drive"]
    drive.load_next()
    qtbot.waitUntil(lambda: drive.playing is not None, timeout=10000)
    panel = w.show_panel("acquisition")
    panel.f["record_samples"].set_text("4000000")
    panel.form.revalidate()
    panel.acquire()
    qtbot.waitUntil(lambda: panel.progress.bar.value() > 0, timeout=20000)  # samples are arriving
    w.close()  # cancels the acquisition, keeps the samples fetched so far
    files = sorted((tmp_path / "runs").glob("acquisition-*.h5"))
    assert len(files) == 1
    run = open_run(files[0])
    assert run.complete
    rec = run.record("photodiode")
    assert 0 < rec.n_samples <= 4_000_000
    if rec.n_samples < 4_000_000:
        assert rec.meta["partial"] is True
    assert not list((tmp_path / "runs").glob(".*.part"))  # no half-written files left
    assert not session.rig.plant.generating if session.rig is not None else True  # closed: ask the plant


def test_display_analysis_is_the_analysis_modules_own():
    """Frequency estimate, default band and per-cycle amplitudes are analyze_record's: a
    record with a 20 % amplitude step gives the same numbers both ways."""
    from afm_lab.analysis.record import analyze_record
    from afm_lab.instruments.base import Record
    from afm_lab.ui.acquisition_panel import analyze_for_display

    fs, f = 25e6, 294_900.0
    t = np.arange(200_000) / fs
    rng = np.random.default_rng(7)
    volts = np.where(t < t[-1] / 2, 1.6, 1.3) * np.sin(2 * np.pi * f * t) + 0.01 * rng.standard_normal(t.size)
    rec = Record(volts, fs)
    view = analyze_for_display(rec, None, None, True)
    ref = analyze_record(rec)
    assert view.freq_source == ref.freq_source == "estimated" and view.freq_hz == ref.freq_hz
    assert view.bandwidth_hz == pytest.approx(0.2 * view.freq_hz)
    np.testing.assert_array_equal(view.cycle_amplitude_v, ref.cycles.amplitude_v)
    shown = view.cycle_amplitude_v[view.shown]
    assert shown.max() < 1.65 and shown.min() > 1.25  # no filter edge spikes left in the display
    # a steady tone: what is shown is flat to the edge tolerance (the raw ends are not)
    steady = analyze_for_display(Record(np.sin(2 * np.pi * f * t + 0.7), fs), f, None, True)
    a = steady.cycle_amplitude_v
    e = steady.edge_cycles
    assert np.ptp(a[steady.shown]) < 5e-4 * np.median(a)
    assert np.ptp(a[e - 8:-(e - 8)]) > 2e-3 * np.median(a)  # 8 cycles fewer trimmed: the ringing shows
    given = analyze_for_display(rec, 295_000.0, 30e3, False)
    assert given.freq_source == "given" and given.bandwidth_hz == 30e3 and given.edge_cycles == 0


def test_acquisition_text_at_1024x768_is_si_and_whole(qtbot, tmp_path):
    """Band and amplitude in SI prefixes (``58.88 kHz``, ``85 µV``, not ``5.888e+04``),
    the lock-in text not cut off at the bottom of its column, and a short placeholder on
    the optional Drive f entry (its meaning in full in the tooltip)."""
    import re

    from afm_lab.ui.widgets import ColumnScroll

    w = open_window(qtbot, tmp_path, PANELS)
    w.resize(1024, 768)
    drive = w.panels["drive"]
    qtbot.mouseClick(drive.load_button, Qt.LeftButton)
    qtbot.waitUntil(lambda: drive.playing is not None, timeout=10000)
    panel = w.show_panel("acquisition")
    _type(qtbot, panel.f["record_samples"], "200k")
    qtbot.waitUntil(panel.acquire_button.isEnabled, timeout=5000)
    qtbot.mouseClick(panel.acquire_button, Qt.LeftButton)
    qtbot.waitUntil(lambda: panel.view is not None and bool(panel.lockin_info.text()), timeout=30000)
    info = panel.analysis_info.text()
    assert re.search(r"band \d+(\.\d+)? kHz;", info), info
    assert re.search(r"amplitude \d\.\d+ V ± \d+(\.\d+)? [µm]?V \(mean", info), info
    assert "e+" not in info and "e-" not in info
    for scroll in panel.findChildren(ColumnScroll):
        bar = scroll.verticalScrollBar()
        bar.setValue(bar.maximum())  # as the operator scrolls to the end of the column
    qtbot.wait(50)
    for label in (panel.lockin_info, panel.analysis_info, *panel.lockin_labels.values()):
        assert label.height() >= label.heightForWidth(label.width()), label.text()
        scroll = next(s for s in panel.findChildren(ColumnScroll) if s.isAncestorOf(label))
        bottom = label.mapTo(scroll.viewport(), label.rect().bottomLeft()).y()
        assert bottom <= scroll.viewport().height(), label.text()
    freq = panel.a["freq_hz"].edit
    assert len(freq.placeholderText()) <= 12 and "estimated from the spectrum" in freq.toolTip()
    w.close()


def _type(qtbot, field, text: str) -> None:
    """Replace an entry's text by typing (select all, then the new text)."""
    field.edit.setFocus()
    qtbot.keyClick(field.edit, Qt.Key_A, Qt.ControlModifier)
    qtbot.keyClicks(field.edit, text)
