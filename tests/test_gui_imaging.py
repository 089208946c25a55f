"""Imaging panel, operated through its widgets on the virtual AFM's window: SI entry,
refused entries marked at the field with Start refused, a scan whose image rows fill as
its lines arrive, the metrics table and the run file, Esc cancelling a scan (partial run
file kept), the sample kinds' fields built from their dataclasses, a height map loaded
from a .npy file.

Small scans (16 x 8 px) keep it fast. No physics numbers are asserted here: the plant
models have their own tests; this checks what the operator sees."""

from __future__ import annotations

import dataclasses
import threading
from typing import ClassVar

import numpy as np
import pytest
from PySide6.QtCore import Qt

from afm_lab.config.params import param
from afm_lab.experiments.result_text import format_quantity
from afm_lab.runfile import open_run
from afm_lab.sim.imaging import samples
from afm_lab.sim.imaging.samples import Grating
from afm_lab.sim.imaging.settings import ScanEntries
from afm_lab.ui import imaging_panel
from afm_lab.ui.imaging_panel import FROM_FILE, ImagingPanel
from gui_window import open_window

PIXELS, LINES = 16, 8
PANELS = (("imaging", ImagingPanel),)


@pytest.fixture
def window(qtbot, tmp_path):
    w = open_window(qtbot, tmp_path, PANELS)
    yield w
    w.close()


def _type(qtbot, field, text: str) -> None:
    field.edit.clear()
    qtbot.keyClicks(field.edit, text)
    qtbot.keyClick(field.edit, Qt.Key_Return)


def _small_scan(qtbot, panel) -> None:
    _type(qtbot, panel.fields["pixels"], str(PIXELS))
    _type(qtbot, panel.fields["lines"], str(LINES))
    qtbot.waitUntil(panel.start_button.isEnabled, timeout=5000)


def _click(qtbot, button) -> None:
    assert button.isVisible() and button.isEnabled(), (button.text(), button.toolTip())
    qtbot.mouseClick(button, Qt.LeftButton)


def _gated(monkeypatch, gate_line: int) -> threading.Event:
    """The panel's scan pauses after line ``gate_line`` until the returned event is set or
    the scan is cancelled (so the test sees a scan in progress, deterministically)."""
    release = threading.Event()
    real = imaging_panel.run_scan

    def scan(sample, entries, **kw):
        on_line, cancelled = kw["on_line"], kw["cancelled"]

        def gated(i, result):
            on_line(i, result)
            if i == gate_line:
                while not (release.wait(0.01) or cancelled()):
                    pass

        return real(sample, entries, **{**kw, "on_line": gated})

    monkeypatch.setattr(imaging_panel, "run_scan", scan)
    return release


def _rows_filled(view) -> int:
    return int(np.isfinite(view.item.image).all(axis=1).sum())


def test_si_entry_and_enter_give_the_scan_entries(qtbot, window):
    panel = window.panels["imaging"]
    _type(qtbot, panel.fields["size_um"], "1.5u")  # a bare prefix in a um field: 1.5 um
    _type(qtbot, panel.fields["line_rate_hz"], "500m")  # 0.5 Hz
    _type(qtbot, panel.fields["feedback_rate_hz"], "20k")
    qtbot.waitUntil(lambda: panel.form.is_valid(), timeout=5000)
    entries, _out = panel.form.result
    assert entries.size_um == pytest.approx(1.5)
    assert entries.line_rate_hz == pytest.approx(0.5)
    assert entries.feedback_rate_hz == pytest.approx(20e3)
    assert entries.gamma is None  # empty: the bi-harmonic drive of B
    assert panel.start_button.isEnabled()
    _type(qtbot, panel.fields["gamma"], "0.1")  # a trajectory-shaped drive
    qtbot.waitUntil(lambda: panel.form.is_valid() and panel.form.result[0].gamma == pytest.approx(0.1), timeout=5000)
    # the entries are the CLI's: same labels, units and tooltips from ScanEntries
    assert panel.fields["size_um"].unit == "um"
    form = panel.fields["size_um"].parentWidget().layout()
    assert form.labelForField(panel.fields["size_um"]).text() == "Scan size"
    assert "side of the square scan" in panel.fields["size_um"].edit.toolTip()


@pytest.mark.parametrize("key, text, limit", [("pixels", "0", "2 <= x <= 4096 px"),
                                               ("B", "1e6", "-75 < x < 75")])
def test_a_bad_value_is_marked_and_start_refused_with_the_limit(qtbot, window, key, text, limit):
    panel = window.panels["imaging"]
    _type(qtbot, panel.fields[key], text)
    field = panel.fields[key]
    qtbot.waitUntil(field.is_marked, timeout=5000)
    assert limit in field.error_text()
    assert not panel.start_button.isEnabled()
    assert "Start refused" in window.statusBar().currentMessage()
    assert limit in window.statusBar().currentMessage()
    # put right, Start is back and the refusal in the status bar is replaced
    _type(qtbot, field, str(imaging_panel.SCAN_FIELDS[key].default))
    qtbot.waitUntil(panel.start_button.isEnabled, timeout=5000)
    assert not field.is_marked()
    assert window.statusBar().currentMessage() == "Imaging: entries OK"


def test_cross_field_limit_marks_the_feedback_rate(qtbot, window):
    panel = window.panels["imaging"]
    _type(qtbot, panel.fields["pixels"], "4096")
    _type(qtbot, panel.fields["line_rate_hz"], "100")
    field = panel.fields["feedback_rate_hz"]
    qtbot.waitUntil(field.is_marked, timeout=5000)
    assert "one update per pixel" in field.error_text()
    assert not panel.start_button.isEnabled()


def test_start_fills_the_images_line_by_line_then_shows_the_metrics(qtbot, window, tmp_path, monkeypatch):
    panel = window.panels["imaging"]
    window.show_panel("imaging")
    release = _gated(monkeypatch, gate_line=2)
    _small_scan(qtbot, panel)
    _click(qtbot, panel.start_button)
    job = panel.job
    assert job is not None and job.is_running()
    assert not panel.start_button.isEnabled()  # one scan at a time
    # the first three lines are on show while the scan waits after line 2
    qtbot.waitUntil(lambda: _rows_filled(panel.height_view) == 3, timeout=10000)
    assert panel.height_view.item.image.shape == (LINES, PIXELS)
    assert np.isnan(panel.height_view.item.image[3:]).all()
    assert _rows_filled(panel.error_view) == 3
    # the progress and the rows are polled separately: a look may fall between a line's rows and its progress
    qtbot.waitUntil(lambda: panel.progress.status.text() == "line 3 of 8", timeout=10000)
    trace = panel.profile_curves["trace"].getData()
    assert len(trace[0]) == PIXELS and np.isfinite(trace[1]).all()
    release.set()
    with qtbot.waitSignal(job.done, timeout=20000):
        pass
    assert job.state == "succeeded", job.error
    assert _rows_filled(panel.height_view) == LINES and _rows_filled(panel.error_view) == LINES
    # the retrace images are on the selector
    qtbot.keyClick(panel.direction, Qt.Key_Down)
    assert panel.direction.currentText() == "retrace"
    assert _rows_filled(panel.height_view) == LINES
    # the metrics, labelled with units
    labels = [panel.table.item(r, 0).text() for r in range(panel.table.rowCount())]
    for label in ("status", "lines scanned", "height error RMS", "edge error RMS", "trace-retrace RMS",
                  "sharpness radius", "wall time", "simulated time", "files"):
        assert label in labels
    # the simulated scan time (lines / line rate) beside the wall time
    assert labels.index("simulated time") == labels.index("wall time") + 1
    values = {panel.table.item(r, 0).text(): panel.table.item(r, 1).text() for r in range(panel.table.rowCount())}
    rate = panel.report.result.entries.line_rate_hz
    assert values["simulated time"] == format_quantity(LINES / rate, "s")
    # each value in full in its tooltip (the cell may elide it)
    for r in range(panel.table.rowCount()):
        assert panel.table.item(r, 1).text() in panel.table.item(r, 1).toolTip()
    assert values["status"] == "complete" and values["lines scanned"] == str(LINES)
    assert "scan done" in window.statusBar().currentMessage()
    assert panel.start_button.isEnabled()
    run_path = panel.report.files[0]
    assert str(run_path) in values["files"]
    assert open_run(run_path) is not None
    assert str(run_path).startswith(str(window.session.runs_dir))


def test_esc_cancels_a_scan_and_keeps_the_partial_run_file(qtbot, window, tmp_path, monkeypatch):
    panel = window.panels["imaging"]
    window.show_panel("imaging")
    window.resize(1024, 768)  # the smallest screen the panels are laid out for
    qtbot.waitUntil(lambda: (window.width(), window.height()) == (1024, 768), timeout=5000)
    _gated(monkeypatch, gate_line=1)  # released only by the cancel
    _small_scan(qtbot, panel)
    out = tmp_path / "chosen.h5"
    _type(qtbot, panel.run_file, str(out))
    qtbot.waitUntil(panel.start_button.isEnabled, timeout=5000)
    _click(qtbot, panel.start_button)
    job = panel.job
    qtbot.waitUntil(lambda: _rows_filled(panel.height_view) == 2, timeout=10000)
    with qtbot.waitSignal(job.done, timeout=20000):
        qtbot.keyClick(window, Qt.Key_Escape)  # STOP
    assert job.state == "cancelled"
    values = {panel.table.item(r, 0).text(): panel.table.item(r, 1).text() for r in range(panel.table.rowCount())}
    assert values["status"] == f"cancelled (2 of {LINES} lines)"
    # at 1024 x 768 every row is in view and the status is not cut (a long value: in full in its tooltip)
    table = panel.table
    qtbot.waitUntil(lambda: table.verticalHeader().length() <= table.viewport().height(), timeout=5000)
    assert not table.verticalScrollBar().isVisible()
    status = table.item(0, 1)
    assert table.fontMetrics().horizontalAdvance(status.text()) + 8 <= table.columnWidth(1)
    assert status.text() in status.toolTip()
    assert _rows_filled(panel.height_view) == 2
    assert panel.report is not None and not panel.report.result.complete
    assert out.exists() and open_run(out) is not None
    # the chosen name now exists: the next scan needs another (run files are never overwritten)
    qtbot.waitUntil(panel.run_file.is_marked, timeout=5000)
    assert not panel.start_button.isEnabled()


def test_cancel_button_ends_a_scan(qtbot, window, monkeypatch):
    panel = window.panels["imaging"]
    window.show_panel("imaging")
    _gated(monkeypatch, gate_line=0)
    _small_scan(qtbot, panel)
    _click(qtbot, panel.start_button)
    job = panel.job
    qtbot.waitUntil(lambda: _rows_filled(panel.height_view) == 1, timeout=10000)
    with qtbot.waitSignal(job.done, timeout=20000):
        _click(qtbot, panel.progress.cancel_button)
    assert job.state == "cancelled"
    assert "cancelled after 1 of 8 lines" in window.statusBar().currentMessage()


@dataclasses.dataclass(frozen=True)
class _Bumps:
    """A test sample kind: the panel must build its entries from these fields' descriptions alone."""

    bump_height_nm: float = param(5.0, unit="nm", label="Bump height", help="height of a bump", min=0.0)
    bump_width_um: float = param(0.3, unit="um", label="Bump width", help="width of a bump", min=0.0)
    count: int = param(3, unit="", label="Count", help="bumps per um", min=1)
    second_modulus_gpa: float | None = param(None, kind="float", unit="GPa", label="Second modulus",
                                             help="modulus of the bumps", min=0.0, none_means="one material")
    kind: ClassVar[str] = "bumps"

    def height_nm(self, x_um, y_um):
        return self.bump_height_nm * (np.sin(np.asarray(x_um) * np.pi * self.count) > 0)

    def material(self, x_um, y_um):
        return np.zeros(np.shape(x_um), dtype=np.int8)

    def as_dict(self):
        return {"kind": self.kind, **dataclasses.asdict(self)}


def test_another_sample_kind_rebuilds_its_fields(qtbot, tmp_path, monkeypatch):
    monkeypatch.setitem(samples.SAMPLE_CLASSES, "bumps", _Bumps)
    w = open_window(qtbot, tmp_path, PANELS)
    try:
        panel = w.panels["imaging"]
        assert "pitch_um" in panel.sample_entries  # the grating's
        combo = panel.sample_kind
        combo.setFocus()
        while combo.currentText() != "bumps":
            qtbot.keyClick(combo, Qt.Key_Down)
        assert set(panel.sample_entries) == {"bump_height_nm", "bump_width_um", "count", "second_modulus_gpa"}
        assert panel.sample_entries["bump_height_nm"].unit == "nm"
        assert panel.sample_entries["bump_width_um"].unit == "um"
        assert panel.sample_entries["second_modulus_gpa"].unit == "GPa"
        assert panel.sample_entries["count"].text() == "3"
        _type(qtbot, panel.sample_entries["bump_width_um"], "250n")  # 0.25 um
        qtbot.waitUntil(lambda: panel.sample_form.is_valid(), timeout=5000)
        assert panel.sample_form.result.bump_width_um == pytest.approx(0.25)
        _type(qtbot, panel.sample_entries["count"], "2.5")
        qtbot.waitUntil(panel.sample_entries["count"].is_marked, timeout=5000)
        assert not panel.start_button.isEnabled()
    finally:
        w.close()


def test_grating_field_refused_by_the_sample_is_marked(qtbot, window):
    panel = window.panels["imaging"]
    _type(qtbot, panel.sample_entries["duty_cycle"], "1.5")
    field = panel.sample_entries["duty_cycle"]
    qtbot.waitUntil(field.is_marked, timeout=5000)
    assert field.error_text()  # the sample's limit (its description's, or its own check's)
    assert not panel.start_button.isEnabled()
    assert "duty_cycle" in window.statusBar().currentMessage()


def test_from_file_loads_a_npy_height_map_and_scans_it(qtbot, window, tmp_path, monkeypatch):
    panel = window.panels["imaging"]
    window.show_panel("imaging")
    rng = np.random.default_rng(7)
    heights = rng.normal(0.0, 2.0, (12, 20))
    path = tmp_path / "topography.npy"
    np.save(path, heights)
    asked = []

    def choose(*args, **kw):
        asked.append(args)
        return str(path), "Height maps"

    monkeypatch.setattr(imaging_panel.QFileDialog, "getOpenFileName", staticmethod(choose))
    combo = panel.sample_kind
    combo.setFocus()
    qtbot.keyClick(combo, Qt.Key_End)  # the last entry: From file...
    assert combo.currentText() == FROM_FILE and asked
    qtbot.waitUntil(lambda: panel.file_sample is not None, timeout=10000)
    assert panel.sample_entries == {}  # a height map has no typed-in fields
    assert "topography.npy" in panel.sample_file.text()
    _small_scan(qtbot, panel)
    qtbot.mouseClick(panel.gwy, Qt.LeftButton)
    assert panel.gwy.isChecked()
    _click(qtbot, panel.start_button)
    with qtbot.waitSignal(panel.job.done, timeout=20000):
        pass
    assert panel.job.state == "succeeded", panel.job.error
    assert _rows_filled(panel.height_view) == LINES
    import gwyfile

    gwy = [f for f in panel.report.files if str(f).endswith(".gwy")]
    assert gwy, panel.report.files
    assert gwyfile.load(str(gwy[0])) is not None


def test_each_line_reaches_the_gui_as_a_copy_of_that_line_only():
    from afm_lab.sim.imaging.raster import scan_image
    from afm_lab.ui.imaging_panel import LINE_ROWS, LineSink, line_copy

    sink = LineSink()
    result = scan_image(Grating(), ScanEntries(pixels=PIXELS, lines=LINES),
                        on_line=lambda i, r: sink.add(line_copy(i, r)))
    lines = sink.drain()
    assert [line["index"] for line in lines] == list(range(LINES)) and sink.drain() == []
    for line in lines:
        for key in (*LINE_ROWS, "truth", "x_um"):
            assert line[key].shape == (PIXELS,)
        assert not np.shares_memory(line["height_trace"], result.images["height_trace"])
    np.testing.assert_array_equal(lines[-1]["height_retrace"], result.images["height_retrace"][-1])


def test_entries_and_sample_kind_come_back_in_the_next_session(qtbot, tmp_path, monkeypatch):
    monkeypatch.setitem(samples.SAMPLE_CLASSES, "bumps", _Bumps)
    w = open_window(qtbot, tmp_path, PANELS)
    panel = w.panels["imaging"]
    _type(qtbot, panel.fields["size_um"], "1.5")
    panel.sample_kind.setFocus()
    while panel.sample_kind.currentText() != "bumps":
        qtbot.keyClick(panel.sample_kind, Qt.Key_Down)
    w.close()
    w2 = open_window(qtbot, tmp_path, PANELS)
    try:
        p2 = w2.panels["imaging"]
        assert p2.fields["size_um"].text() == "1.5"
        assert p2.sample_kind.currentText() == "bumps" and "bump_height_nm" in p2.sample_entries
        qtbot.waitUntil(p2.start_button.isEnabled, timeout=5000)
    finally:
        w2.close()


def _choose_kind(qtbot, combo, kind: str) -> None:
    combo.setFocus()
    key = Qt.Key_Down if combo.findText(kind) > combo.currentIndex() else Qt.Key_Up
    while combo.currentText() != kind:
        qtbot.keyClick(combo, key)


def test_each_kinds_sample_entries_are_kept_and_come_back_next_session(qtbot, tmp_path):
    w = open_window(qtbot, tmp_path, PANELS)
    panel = w.panels["imaging"]
    _type(qtbot, panel.sample_entries["pitch_um"], "0.75")
    _choose_kind(qtbot, panel.sample_kind, "step")
    assert "pitch_um" not in panel.sample_entries
    _type(qtbot, panel.sample_entries["step_height_nm"], "33")
    _choose_kind(qtbot, panel.sample_kind, "grating")
    assert panel.sample_entries["pitch_um"].text() == "0.75"  # the grating's, as typed
    qtbot.waitUntil(lambda: panel.sample_form.is_valid(), timeout=5000)
    assert panel.sample_form.result.pitch_um == pytest.approx(0.75)
    _choose_kind(qtbot, panel.sample_kind, "step")
    assert panel.sample_entries["step_height_nm"].text() == "33"
    w.close()
    w2 = open_window(qtbot, tmp_path, PANELS)
    try:
        p2 = w2.panels["imaging"]
        assert p2.sample_kind.currentText() == "step"
        assert p2.sample_entries["step_height_nm"].text() == "33"
        _choose_kind(qtbot, p2.sample_kind, "grating")
        assert p2.sample_entries["pitch_um"].text() == "0.75"
        qtbot.waitUntil(p2.start_button.isEnabled, timeout=5000)
    finally:
        w2.close()


def test_a_flat_line_profile_is_not_zoomed_into_rounding_noise(qtbot, window):
    panel = window.panels["imaging"]
    window.show_panel("imaging")
    entries = panel.form.result[0]
    x = np.linspace(0.0, entries.size_um, entries.pixels)
    flat = np.linspace(0.0, 6e-15, entries.pixels)  # a flat line: rounding noise only
    line = {key: flat.copy() for key in imaging_panel.LINE_ROWS}
    line.update(index=0, lines_done=1, lines=entries.lines, truth=np.zeros_like(x), x_um=x, elapsed_s=0.1)
    sink = imaging_panel.LineSink()
    sink.add(line)
    panel._on_lines(sink)

    def y_span() -> float:
        lo, hi = panel.profile.getPlotItem().viewRange()[1]
        return hi - lo

    qtbot.waitUntil(lambda: y_span() >= imaging_panel.MIN_SPAN_NM, timeout=5000)
    # the colour bars' rule: the same minimum span
    lo, hi = panel.height_view.bar.levels()
    assert hi - lo == pytest.approx(imaging_panel.MIN_SPAN_NM)


def test_progress_says_what_happens_before_the_first_line(qtbot, window, monkeypatch):
    panel = window.panels["imaging"]
    window.show_panel("imaging")
    building = threading.Event()
    release = threading.Event()
    real = imaging_panel.run_scan

    def scan(sample, entries, **kw):  # the model "is being built" until released
        building.set()
        release.wait(20)
        return real(sample, entries, **kw)

    monkeypatch.setattr(imaging_panel, "run_scan", scan)
    _small_scan(qtbot, panel)
    _click(qtbot, panel.start_button)
    qtbot.waitUntil(building.is_set, timeout=10000)
    qtbot.wait(1)  # queued progress reaches the GUI thread
    assert "computing the response surface" in panel.progress.status.text()
    assert "%" not in panel.progress.status.text()
    release.set()
    with qtbot.waitSignal(panel.job.done, timeout=20000):
        pass
    assert panel.job.state == "succeeded", panel.job.error


def test_cancel_tooltip_says_stop_and_withdraw_also_make_the_rig_safe(window):
    tip = window.panels["imaging"].progress.cancel_button.toolTip()
    assert "STOP" in tip and "WITHDRAW" in tip and "safe state" in tip


def _choose_file(monkeypatch, path) -> None:
    monkeypatch.setattr(imaging_panel.QFileDialog, "getOpenFileName",
                        staticmethod(lambda *a, **k: (str(path), "Height maps")))


def test_from_file_without_a_file_says_to_choose_one(qtbot, window, monkeypatch):
    panel = window.panels["imaging"]
    window.show_panel("imaging")
    _choose_file(monkeypatch, "")  # the dialog cancelled
    _choose_kind(qtbot, panel.sample_kind, FROM_FILE)
    qtbot.waitUntil(lambda: not panel.start_button.isEnabled(), timeout=5000)
    assert "choose a height-map file (From file...)" in panel.sample_error.text()
    assert "out of range" not in panel.sample_error.text()
    assert "out of range" not in window.statusBar().currentMessage()


def test_a_rejected_file_is_said_at_the_sample_and_the_good_one_stays(qtbot, window, tmp_path, monkeypatch):
    panel = window.panels["imaging"]
    window.show_panel("imaging")
    good = tmp_path / "topography.npy"
    np.save(good, np.random.default_rng(3).normal(0.0, 2.0, (12, 20)))
    _choose_file(monkeypatch, good)
    _choose_kind(qtbot, panel.sample_kind, FROM_FILE)
    qtbot.waitUntil(lambda: panel.file_sample is not None, timeout=10000)
    size = panel.form.result[0].size_um
    assert f"{size:g} x {size:g} um" in panel.sample_file.text()
    # the scan size changes: the size shown follows (the map is re-sized to the scan)
    _type(qtbot, panel.fields["size_um"], "1.25")
    qtbot.waitUntil(lambda: "1.25 x 1.25 um" in panel.sample_file.text(), timeout=5000)
    # a bad file next: rejected, said at the sample; the good one stays active
    bad = tmp_path / "broken.npy"
    bad.write_text("not a height map")
    job = panel.load_file(bad)
    qtbot.waitUntil(lambda: not job.is_running(), timeout=10000)
    qtbot.waitUntil(lambda: "rejected" in panel.sample_file.text(), timeout=5000)
    text = panel.sample_file.text()
    assert "broken.npy rejected" in text and "topography.npy stays active" in text
    assert "broken.npy" in panel.sample_error.text() and panel.sample_error.isVisible()
    assert panel.file_path == str(good)
