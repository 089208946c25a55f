"""Nothing heavy on the GUI thread: a text export runs on a worker (control returns at
once, the file appears later), a record arriving hands every plot at most
``plots.CURVE_POINTS`` points per curve, the window's long-lived objects are out of later
garbage collections, a study's partial results redraw only what changed, and the status
bar shows the Z loop's overruns and the virtual AFM's lag; a record's four plots repaint
one per paint pass, so the event loop runs between them."""

from __future__ import annotations

import gc
import threading
import time

import numpy as np
import pytest
from PySide6.QtCore import QEvent, QObject

from afm_lab.instruments.base import Record
from afm_lab.ui import plots
from afm_lab.ui.acquisition_panel import AcquisitionPanel
from afm_lab.ui.main_window import OVERRUN_WARN_S, MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session
from afm_lab.ui.studies_panel import Curve, StudiesPanel

FS = 25e6
F_HZ = FS / 84.75  # about the thesis's 294.9 kHz at 25 MS/s


def _record(n: int, seed: int = 3) -> Record:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    return Record(1.6 * np.sin(2 * np.pi * F_HZ * t) + 0.01 * rng.standard_normal(n), FS)


@pytest.fixture
def window(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs")
    assert session.connected, session.message
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=(("acquisition", AcquisitionPanel),))
    qtbot.addWidget(w)
    w.show()
    yield w
    w.close()


def _show(qtbot, panel, rec: Record) -> None:
    """Hand a record over as an acquisition does: envelope made off the GUI thread."""
    panel.set_record(rec, unsaved=True, envelope=plots.Envelope.of(rec.volts, rec.dt_s))
    qtbot.waitUntil(lambda: panel.view is not None, timeout=60000)


def test_text_export_returns_at_once_and_the_file_appears_later(qtbot, window, tmp_path):
    panel = window.show_panel("acquisition")
    rec = _record(1_000_000)
    _show(qtbot, panel, rec)
    messages: list[str] = []
    panel.status_message.connect(messages.append)
    path = tmp_path / "record.txt"
    job = panel.start_export_text(path)
    # control is back in the event loop before the file exists (it is written under a
    # temporary name and renamed when complete)
    assert job is not None and job.is_running() and not path.exists()
    assert not panel.export_button.isEnabled() and not panel.save_button.isEnabled()
    assert panel.start_export_text(tmp_path / "other.txt") is None  # one file job at a time
    qtbot.waitUntil(lambda: path.exists() and not job.is_running(), timeout=60000)
    qtbot.waitUntil(lambda: bool(messages) and messages[-1] == f"exported {path}", timeout=10000)
    assert panel.export_button.isEnabled()
    assert panel.progress.bar.value() == 1000  # the export's progress, to the end
    assert sum(1 for _ in path.open()) == rec.n_samples


def test_text_export_error_is_one_line(qtbot, window, tmp_path):
    panel = window.show_panel("acquisition")
    _show(qtbot, panel, _record(20_000))
    path = tmp_path / "exists.txt"
    path.write_text("old\n")
    messages: list[str] = []
    panel.status_message.connect(messages.append)
    job = panel.start_export_text(path)  # not overwrite: refused, on the worker
    qtbot.waitUntil(lambda: not job.is_running(), timeout=20000)
    qtbot.waitUntil(lambda: bool(messages), timeout=10000)
    assert messages[-1].startswith("not exported: ") and "\n" not in messages[-1]
    assert path.read_text() == "old\n"


def test_save_button_writes_the_run_file_on_a_worker(qtbot, window):
    panel = window.show_panel("acquisition")
    _show(qtbot, panel, _record(200_000))
    job = panel.start_save()
    assert job is not None and panel.unsaved and not panel.save_button.isEnabled()
    qtbot.waitUntil(lambda: not panel.unsaved, timeout=30000)
    assert panel.saved_path is not None and panel.saved_path.exists()


def test_a_record_arriving_hands_each_plot_at_most_curve_points(qtbot, window):
    panel = window.show_panel("acquisition")
    rec = _record(2_000_000)  # 23 600 cycles: more than CURVE_POINTS cycle amplitudes
    threads: list[str] = []
    real_of = plots.Envelope.of

    def spy(*args, **kwargs):
        threads.append(threading.current_thread().name)
        return real_of(*args, **kwargs)

    env = plots.Envelope.of(rec.volts, rec.dt_s)
    panel.set_record(rec, unsaved=True, envelope=env)
    qtbot.waitUntil(lambda: panel.view is not None, timeout=60000)
    n = plots.CURVE_POINTS

    def points(item) -> int:
        x, _ = item.getData()
        return 0 if x is None else len(x)

    assert 0 < panel.full_trace.drawn_points() <= n
    assert panel.view.cycle_amplitude_v.size > n  # the analysis keeps every cycle ...
    assert 0 < points(panel.cycle_curve) <= plots.BAND_BINS  # ... the plot a binned mean
    for item in (panel.cycle_band.upper, panel.cycle_band.lower, panel.spectrum_curve):
        assert 0 < points(item) <= n  # the mean +- sigma band, the spectrum
    y = panel.cycle_curve.yData
    shown = panel.view.cycle_amplitude_v[panel.view.shown]
    assert shown.min() <= y.min() and y.max() <= shown.max()
    # the whole record as the expanded section: still at most n points, raw and filtered
    plots.Envelope.of = spy
    try:
        panel.region.setRegion((0.0, rec.n_samples / FS))
        assert 0 < points(panel.expanded_raw) <= n and 0 < points(panel.expanded_filtered) <= n
        # zoom the record to a few cycles: raw samples; to a wide span: an envelope level
        vb = panel.full_plot.getViewBox()
        for lo, hi in ((0.010, 0.0101), (0.0, 0.03), (0.0, 0.07)):
            vb.setXRange(lo, hi, padding=0)
            assert panel.full_trace.drawn_points() <= max(n, panel.full_trace.detail_samples)
    finally:
        plots.Envelope.of = real_of
    assert threads == []  # nothing re-scanned the record on the GUI thread


class _PaintPasses(QObject):
    """Numbers the window's paint passes (its update requests) and notes in which pass
    each plot's view was painted."""

    def __init__(self, window, plots_by_name: dict) -> None:
        super().__init__()
        self.window = window
        self.names = {w.viewport(): name for name, w in plots_by_name.items()}
        self.passes = 0
        self.painted: list[tuple[str, int]] = []
        window.installEventFilter(self)
        for viewport in self.names:
            viewport.installEventFilter(self)

    def eventFilter(self, obj, event):  # noqa: N802 - Qt's name
        if obj is self.window and event.type() == QEvent.Type.UpdateRequest:
            self.passes += 1
        elif event.type() == QEvent.Type.Paint and obj in self.names:
            self.painted.append((self.names[obj], self.passes))
        return False


def test_a_record_repaints_its_four_plots_one_per_paint_pass(qtbot, window):
    panel = window.show_panel("acquisition")
    _show(qtbot, panel, _record(200_000))
    qtbot.waitUntil(lambda: not panel.plot_repaint.held(), timeout=10000)
    order = ("record", "expanded", "cycles", "spectrum")
    by_name = dict(zip(order, (panel.full_plot, panel.expanded_plot, panel.cycle_plot, panel.spectrum_plot)))
    probe = _PaintPasses(window, by_name)
    qtbot.wait(500)  # the previous record's last repaints (pyqtgraph paints a plot again after an autorange)
    probe.painted.clear()
    panel.set_record(_record(400_000, seed=4), unsaved=True)
    # the data are on the plot items at once; only the painting is held
    assert panel.full_trace.overview.n_samples == 400_000
    assert [w for w in panel.plot_repaint.held()] == list(by_name.values())
    assert all(not w.updatesEnabled() for w in by_name.values())
    qtbot.waitUntil(lambda: panel.view is not None and not panel.plot_repaint.held(), timeout=60000)
    deadline = time.monotonic() + 2.0  # the last one's paint pass
    while {name for name, _ in probe.painted} != set(order) and time.monotonic() < deadline:
        qtbot.wait(20)
    assert {name for name, _ in probe.painted} == set(order), probe.painted
    passes: dict[int, set[str]] = {}
    for name, k in probe.painted:
        passes.setdefault(k, set()).add(name)
    assert all(len(names) == 1 for names in passes.values()), passes  # never two plots in one pass
    first = [name for name, _ in sorted(probe.painted, key=lambda p: p[1])]
    assert list(dict.fromkeys(first))[:1] == ["record"]  # the record's trace first


def _curve_pixels(path, widget, window) -> int:
    """Blue pixels (the record trace's colour, ``plots.color(0)``, after the screenshot's
    256-colour palette) inside ``widget``'s area of a saved screenshot."""
    from PySide6.QtCore import QPoint
    from PySide6.QtGui import QImage

    image = QImage(str(path)).convertToFormat(QImage.Format.Format_RGB32)
    origin = widget.mapTo(window, QPoint(0, 0))
    count = 0
    for y in range(origin.y(), origin.y() + widget.height(), 2):
        for x in range(origin.x(), origin.x() + widget.width(), 2):
            c = image.pixelColor(x, y)
            if c.blue() - c.red() > 80 and c.blue() - c.green() > 40:
                count += 1
    return count


def test_a_screenshot_while_plots_are_held_renders_them_all(qtbot, window, tmp_path):
    panel = window.show_panel("acquisition")
    qtbot.wait(200)  # the empty plots painted
    panel.set_record(_record(300_000, seed=5), unsaved=True)
    assert panel.plot_repaint.held()  # a grab now would render the held plots stale
    now = window.save_screenshot(tmp_path / "now.png")
    assert panel.plot_repaint.held() == []
    assert all(w.updatesEnabled() for w in (panel.full_plot, panel.expanded_plot, panel.cycle_plot,
                                            panel.spectrum_plot))
    qtbot.waitUntil(lambda: panel.view is not None and not panel.plot_repaint.held(), timeout=60000)
    qtbot.wait(300)
    later = window.save_screenshot(tmp_path / "later.png")
    # the trace was in the first screenshot already, as in one taken once everything painted
    drawn_now, drawn_later = _curve_pixels(now, panel.full_plot, window), _curve_pixels(later, panel.full_plot, window)
    assert drawn_later > 200 and drawn_now > 0.7 * drawn_later, (drawn_now, drawn_later)


def test_showing_the_panel_again_repaints_its_plots_one_per_pass(qtbot, window):
    panel = window.show_panel("acquisition")
    _show(qtbot, panel, _record(200_000))
    qtbot.waitUntil(lambda: not panel.plot_repaint.held(), timeout=10000)
    panel.hide()
    panel.set_record(_record(300_000, seed=6), unsaved=True)
    qtbot.waitUntil(lambda: not panel.plot_repaint.held(), timeout=10000)  # hidden: let go at once
    panel.show()
    assert panel.plot_repaint.held() == [panel.full_plot, panel.expanded_plot, panel.cycle_plot,
                                         panel.spectrum_plot]
    qtbot.waitUntil(lambda: panel.view is not None and not panel.plot_repaint.held(), timeout=60000)


def test_a_staggered_group_releases_one_widget_after_another_and_can_release_all(qtbot):
    from PySide6.QtWidgets import QVBoxLayout, QWidget

    top = QWidget()
    qtbot.addWidget(top)
    layout = QVBoxLayout(top)
    widgets = [plots.make_plot(top) for _ in range(3)]
    for w in widgets:
        layout.addWidget(w)
    top.show()
    # a long gap: a stalled test process cannot skip a step between two checks
    group = plots.StaggeredRepaint(widgets, gap_ms=1000, parent=top)
    group.stagger()
    assert group.held() == widgets and not any(w.updatesEnabled() for w in widgets)
    qtbot.waitUntil(lambda: len(group.held()) == 2, timeout=5000)
    assert widgets[0].updatesEnabled() and not widgets[1].updatesEnabled()
    qtbot.waitUntil(lambda: len(group.held()) == 1, timeout=5000)  # once the first has painted
    group.stagger()  # again before the group is through: every widget held anew, in order
    assert group.held() == widgets and not widgets[0].updatesEnabled()
    group.release_all()
    assert group.held() == [] and all(w.updatesEnabled() for w in widgets)
    group.stagger()
    qtbot.waitUntil(lambda: not group.held(), timeout=10000)
    assert all(w.updatesEnabled() for w in widgets)
    top.hide()  # hidden widgets do not paint: the group goes through anyway
    group.stagger()
    qtbot.waitUntil(lambda: not group.held(), timeout=10000)
    group.stagger()
    widgets[1].deleteLater()  # a widget gone while held does not stop the others
    qtbot.waitUntil(lambda: not group.held(), timeout=10000)
    assert widgets[0].updatesEnabled() and widgets[2].updatesEnabled()


def test_envelope_spans_keep_every_extreme():
    rng = np.random.default_rng(11)
    v = rng.standard_normal(1_234_567)
    env = plots.Envelope.of(v, 1e-3)
    assert env.overview.x.size <= plots.CURVE_POINTS
    assert env.overview.y.max() == v.max() and env.overview.y.min() == v.min()
    for i0, i1 in ((0, 100), (1000, 40_000), (5, 1_000_000), (0, v.size)):
        x, y = env.span(i0, i1)
        assert 0 < x.size <= plots.CURVE_POINTS + 8
        assert y.max() >= v[i0:i1].max() and y.min() <= v[i0:i1].min()
    x, y = env.span(10, 60)
    np.testing.assert_array_equal(y, v[10:60])  # short spans are the raw samples
    np.testing.assert_array_equal(x, np.arange(10, 60) * 1e-3)
    xs, ys = plots.decimate_minmax(np.arange(50_000.0), v[:50_000], 1000)
    assert xs.size <= 1000 and ys.max() == v[:50_000].max() and ys.min() == v[:50_000].min()


def test_long_lived_objects_are_frozen_out_of_collections(window):
    assert gc.get_freeze_count() > 10_000  # the window's objects: full collections skip them


def test_study_partial_results_redraw_only_what_changed(qtbot):
    session = Session(None, "sim", "")
    panel = StudiesPanel(session)
    qtbot.addWidget(panel)
    x = np.linspace(0.9, 1.1, 200)
    first = Curve("xs = 0.4", x, np.sin(x), "beta", "amplitude", "done")
    growing = Curve("xs = 0.5", x[:50], np.cos(x[:50]), "beta", "amplitude", "running")
    panel._on_partial([first, growing])
    items = [it for _k, it, _d in panel._items]
    panel._on_partial([first, Curve("xs = 0.5", x[:120], np.cos(x[:120]), "beta", "amplitude", "running")])
    assert [it for _k, it, _d in panel._items] == items  # same items, new data for the growing curve
    assert items[1].xData.size == 120 and items[0].xData.size == 200
    assert len(panel.legend.items) == 2
    panel.clear()
    assert panel._items == [] and len(panel.legend.items) == 0
    session.shutdown()


class FakeLoop:
    """A loop whose health reports what the test says."""

    def __init__(self, overruns: int, ticks: int = 1000, fault=None, recent=None) -> None:
        self.running = fault is None
        self.h = {"ticks": ticks, "overruns": overruns, "missed_ticks": 2 * overruns, "fault": fault}
        if recent is not None:
            self.h["overruns_recent"] = recent

    def health(self) -> dict:
        return dict(self.h)


@pytest.fixture
def bare_window(qtbot, tmp_path):
    session = Session.open("sim", runs_dir=tmp_path / "runs")
    assert session.connected, session.message
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=())
    qtbot.addWidget(w)
    yield w
    w.close()


def test_status_bar_shows_z_loop_overruns(bare_window, monkeypatch):
    w = bare_window
    w.refresh_status()
    assert not w.zloop_status.isVisibleTo(w)  # no loop, no indicator
    w.session.zloop = FakeLoop(overruns=0)
    w.refresh_status()
    assert w.zloop_status.isVisibleTo(w) and "0 overruns" in w.zloop_status.text()
    assert w.zloop_status.property("warning") is False
    w.session.zloop.h.update(overruns=3, missed_ticks=7)
    w.refresh_status()
    assert "3 overruns (7 missed)" in w.zloop_status.text() and w.zloop_status.property("warning") is True
    # no new overrun for longer than the warning window: back to the normal colour
    import afm_lab.ui.main_window as mw

    now = mw.time.monotonic()
    monkeypatch.setattr(mw.time, "monotonic", lambda: now + OVERRUN_WARN_S + 1)
    w.refresh_status()
    assert w.zloop_status.property("warning") is False and "3 overruns" in w.zloop_status.text()
    w.session.zloop.h["overruns_recent"] = 1  # the loop's own count of recent overruns
    w.refresh_status()
    assert w.zloop_status.property("warning") is True
    w.session.zloop = FakeLoop(overruns=3, fault={"type": "InstrumentError", "message": "DAQ gone", "tick": 9})
    w.refresh_status()
    assert "fault: InstrumentError" in w.zloop_status.text() and "stopped" in w.zloop_status.text()
    w.session.zloop = None


@pytest.mark.parametrize("lag_s, shown", [(1.5, True), (None, False), (0.05, False)])
def test_plant_lag_label(bare_window, monkeypatch, lag_s, shown):
    w = bare_window
    monkeypatch.setattr(w.session.rig, "plant_lag_s", lambda: lag_s, raising=False)
    w.refresh_status()
    assert w.lag_status.isVisibleTo(w) is shown
    if shown:
        assert w.lag_status.text() == "virtual AFM 1.5 s behind real time"


def test_cancelled_text_export_leaves_no_file(qtbot, window, tmp_path):
    panel = window.show_panel("acquisition")
    _show(qtbot, panel, _record(600_000))
    messages: list[str] = []
    panel.status_message.connect(messages.append)
    path = tmp_path / "record.txt"
    job = panel.start_export_text(path)
    job.cancel()  # the Cancel button of the progress box
    qtbot.waitUntil(lambda: not job.is_running(), timeout=30000)
    qtbot.waitUntil(lambda: bool(messages), timeout=10000)
    assert job.state == "cancelled" and messages[-1] == "not exported: cancelled"
    assert not path.exists() and not list(tmp_path.glob(".record.txt.*"))
    assert panel.export_button.isEnabled()
