"""GUI shell: workers (progress, cancel, coalescing), log view, settings persistence,
field validation, backend display when the instruments are missing."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest
from PySide6.QtWidgets import QPushButton

from afm_lab.errors import Cancelled, InputError
from afm_lab.instruments.ownership import Ownership
from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.fields import NumberField, ValidatedForm
from afm_lab.ui.main_window import MainWindow
from afm_lab.ui.persistence import open_settings, restore_widgets, save_widgets
from afm_lab.ui.session import SIM_HINT, Session
from afm_lab.ui.studies_panel import StudiesPanel
from afm_lab.ui.workers import JobRunner


def test_job_progress_is_coalesced_and_result_delivered(qtbot):
    runner = JobRunner()
    seen = []

    def work(ctx):
        for i in range(20000):  # far more reports than the GUI should ever see
            ctx.report((i + 1) / 20000, f"step {i}")
        return 42

    job = runner.submit(work, "count")
    job.progress.connect(lambda f, s: seen.append(f))
    with qtbot.waitSignal(job.succeeded, timeout=30000) as blocker:
        pass
    assert blocker.args == [42]
    assert seen and seen[-1] == pytest.approx(1.0)
    assert len(seen) < 200  # coalesced by the refresh timer, not one signal per report
    runner.shutdown()


def test_job_cancel_and_failure(qtbot):
    runner = JobRunner()
    started = threading.Event()

    def slow(ctx):
        started.set()
        while True:
            ctx.check_cancel()
            time.sleep(0.005)

    job = runner.submit(slow, "slow")
    assert started.wait(2)
    with qtbot.waitSignal(job.cancelled, timeout=30000):
        job.cancel()
    assert job.state == "cancelled"

    def broken(ctx):
        raise InputError("x", 1, "x < 0")

    job2 = runner.submit(broken, "broken")
    with qtbot.waitSignal(job2.failed, timeout=30000) as blocker:
        pass
    assert isinstance(blocker.args[0], InputError)
    runner.shutdown()


def test_shutdown_delivers_outcome_without_event_loop(qtbot):
    runner = JobRunner()
    got = []

    def slow(ctx):
        while not ctx.cancelled:
            time.sleep(0.002)
        raise Cancelled("stop")

    job = runner.submit(slow, "slow")
    job.cancelled.connect(lambda: got.append("cancelled"))
    assert runner.shutdown(timeout_s=5)
    assert got == ["cancelled"]  # delivered synchronously at shutdown


def test_job_submitted_during_shutdown_is_refused_as_cancelled(qtbot):
    """A handler of an outcome delivered at shutdown (the screenshot demo's next stage)
    may submit another job: it must end as cancelled, never raise from the pool."""
    runner = JobRunner()
    ran = []
    first = runner.submit(lambda ctx: 1, "first")
    later = []
    first.succeeded.connect(lambda _r: later.append(runner.submit(lambda ctx: ran.append(1), "next")))
    assert first.wait(5)
    runner.shutdown(timeout_s=5)
    assert not runner.accepting
    assert len(later) == 1
    with qtbot.waitSignal(later[0].cancelled, timeout=5000):
        pass
    assert later[0].state == "cancelled" and "closing" in str(later[0].error)
    assert ran == []


def test_validated_form_marks_the_field_and_guards_the_button(qtbot):
    f = NumberField("freq_hz", 1000.0, "Hz")
    b = NumberField("B", 0.0)
    button = QPushButton("Load")
    qtbot.addWidget(f)
    qtbot.addWidget(b)
    qtbot.addWidget(button)

    def validate(values):
        if abs(values["B"]) >= 75:
            raise InputError("B", values["B"], "|B| < 75")
        return values

    form = ValidatedForm({"freq_hz": f, "B": b}, validate, guarded=[button])
    assert form.revalidate() is not None and button.isEnabled()
    b.set_text("80")
    form.revalidate()
    assert not button.isEnabled()
    assert b.is_marked() and "|B| < 75" in b.error_text()
    assert not f.is_marked()
    f.set_text("abc")  # malformed text is refused at its own field
    form.revalidate()
    assert f.is_marked() and "number" in f.error_text()
    f.set_text("1000")
    b.set_text("3")
    form.revalidate()
    assert button.isEnabled() and not b.is_marked() and not f.is_marked()


def test_widget_state_round_trip(qtbot, tmp_path):
    path = str(tmp_path / "gui.ini")
    f = NumberField("freq_hz", 1.0)
    qtbot.addWidget(f)
    f.set_text("294900")
    s = open_settings(path)
    save_widgets(s, "g", {"freq": f})
    s.sync()
    g = NumberField("freq_hz", 1.0)
    qtbot.addWidget(g)
    restore_widgets(open_settings(path), "g", {"freq": g})
    assert g.text() == "294900"


def test_missing_backend_shows_message_and_simulation_hint(qtbot, tmp_path):
    session = Session(None, "ni", f"the NI-FGEN driver runtime is not installed. To {SIM_HINT}")
    window = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=())
    qtbot.addWidget(window)
    assert "ni: not connected" in window.windowTitle()
    assert "not connected" in window.backend_status.text()
    assert "--backend sim" in window.statusBar().currentMessage()
    assert not window.sim_button.isHidden()
    assert not window.banner.isHidden() and "NI-FGEN" in window.banner_text.text()
    qtbot.waitUntil(lambda: window.dialog is not None, timeout=30000)
    assert "--backend sim" in window.dialog.text()
    window.dialog.close()
    window.close()


def test_log_view_shows_instrument_lines_and_warnings(qtbot, tmp_path):
    session = Session(None, "sim", "")
    window = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=())
    qtbot.addWidget(window)
    logging.getLogger("afm_lab.instruments.test").info("write_waveform drive0 (4096 samples)")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.warn("piezo creep model is approximate")
    text = window.log_panel.text()
    assert "write_waveform drive0" in text
    assert "piezo creep model is approximate" in text
    assert window.log_panel.n_warnings >= 1
    window.close()


def test_window_layout_persists(qtbot, tmp_path):
    path = str(tmp_path / "gui.ini")
    w1 = MainWindow(Session(None, "sim", ""), open_settings(path), panels=())
    qtbot.addWidget(w1)
    w1.show()
    qtbot.waitExposed(w1)
    w1.resize(700, 500)  # inside the 800x600 offscreen screen
    qtbot.waitUntil(lambda: w1.width() == 700)
    w1.close()
    w2 = MainWindow(Session(None, "sim", ""), open_settings(path), panels=())
    qtbot.addWidget(w2)
    assert (w2.width(), w2.height()) == (700, 500)
    w2.close()


def test_last_parameters_and_tab_persist_across_sessions(qtbot, tmp_path):
    path = str(tmp_path / "gui.ini")
    panels = (("drive", DrivePanel), ("studies", StudiesPanel))
    w1 = MainWindow(Session(None, "sim", ""), open_settings(path), panels=panels)
    qtbot.addWidget(w1)
    w1.panels["drive"].f["B"].set_text("2.5")
    w1.panels["drive"].mode.setCurrentIndex(w1.panels["drive"].mode.findData("trajectory"))
    w1.panels["studies"].f_xs.set_text("0.3, 0.6")
    w1.panels["drive"].splitter.setSizes([300, 310, 500])
    saved_sizes = w1.panels["drive"].splitter.sizes()
    w1.show_panel("studies")
    w1.close()
    w2 = MainWindow(Session(None, "sim", ""), open_settings(path), panels=panels)
    qtbot.addWidget(w2)
    assert w2.panels["drive"].f["B"].text() == "2.5"
    assert w2.panels["drive"].mode.currentData() == "trajectory"
    assert w2.panels["studies"].f_xs.text() == "0.3, 0.6"
    assert w2.tabs.currentWidget() is w2.panels["studies"]
    assert "splitter" in w2.panels["drive"].restored_keys
    assert sum(w2.panels["drive"].splitter.sizes()) > 0 and len(saved_sizes) == 3
    w2.close()


def test_config_file_sets_the_rig_and_a_bad_one_is_a_message(qtbot, tmp_path):
    cfg = tmp_path / "lab.toml"
    cfg.write_text('[rig]\nseed = 3\n[rig.plant]\ninitial_gap_nm = 500.0\n')
    session = Session.open(None, config_path=str(cfg), runs_dir=tmp_path / "runs")
    assert session.connected and session.backend == "sim"
    assert session.rig.plant.config.initial_gap_nm == 500.0
    assert session.settings_snapshot()["rig"].seed == 3
    session.shutdown()
    bad = tmp_path / "bad.toml"
    bad.write_text('[rig.plant]\nno_such_field = 1\n')
    broken = Session.open(None, config_path=str(bad), runs_dir=tmp_path / "runs")
    assert not broken.connected and "no_such_field" in broken.message
    missing = Session.open("sim", config_path=str(tmp_path / "nope.toml"), runs_dir=tmp_path / "runs")
    assert not missing.connected and "nope.toml" in missing.message


def test_menus_and_reset_layout(qtbot, tmp_path):
    panels = (("studies", StudiesPanel),)
    w = MainWindow(Session(None, "sim", ""), open_settings(str(tmp_path / "gui.ini")), panels=panels)
    qtbot.addWidget(w)
    w.show()
    titles = [a.text() for a in w.menuBar().actions()]
    assert titles == ["&File", "&View", "&Help"]
    w.log_dock.hide()
    w.reset_layout()
    assert w.log_dock.isVisible()
    shot = w.save_screenshot(tmp_path / "w.png")
    assert shot.read_bytes()[:4] == b"\x89PNG"
    w.close()


def test_session_shutdown_order_is_make_safe_then_close(qtbot):
    """Workers, panel hooks, then experiments.safety.make_safe in the rig's safe state
    (here hold: Z loop frozen, drive off, digitizer aborted, then the loop's ticks
    ended by ``halt``, which does not build the report), then the instruments closed."""
    from types import SimpleNamespace

    calls = []

    def rec(name, value=None):
        return lambda *a, **k: (calls.append(name), value)[1]

    rig = SimpleNamespace(generator=SimpleNamespace(abort=rec("generator.abort")),
                          digitizer=SimpleNamespace(abort=rec("digitizer.abort")),
                          daq=SimpleNamespace(output_v=rec("daq.output_v", 0.25)), z_channel="ao0",
                          close=rec("rig.close"), clock=None, safe_state="hold", ownership=Ownership())
    rig.z_output_v = lambda: rig.daq.output_v(rig.z_channel)
    session = Session(rig, "sim", "")
    session.runner.shutdown = rec("workers", True)
    session.add_shutdown_hook(rec("panel hook"))
    session.zloop = SimpleNamespace(hold=rec("zloop.hold"), halt=rec("zloop.halt"))
    done = session.shutdown()
    assert calls == ["workers", "panel hook", "zloop.hold", "generator.abort", "digitizer.abort", "zloop.hold",
                     "zloop.halt", "daq.output_v", "rig.close"]
    assert done["zloop"] == "stopped, Z held" and done["z_command_v"] == 0.25 and done["drive"] == "off"
    assert done["instruments"] == "closed" and not session.connected
    assert session.shutdown() == {}  # once


def test_screenshot_demo_engages_before_the_z_loop_is_shown(qtbot, tmp_path):
    """The live demo runs the Approach procedure (the Experiments panel's own path) after a
    free record, so the Z panel shows the approach's loop holding the amplitude, then
    acquires in contact. A virtual clock keeps it fast."""
    from afm_lab.clock import VirtualClock
    from afm_lab.ui.demo import LiveDemo
    from afm_lab.ui.main_window import PANELS

    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=PANELS)
    qtbot.addWidget(w)
    w.show()
    acq = w.panels["acquisition"]
    demo = LiveDemo(w)
    stages = []
    demo.start()
    qtbot.waitUntil(lambda: (stages.append(demo.stage) or True) and demo.stage in ("engaged", "done"),
                    timeout=60000)
    assert "approach" in stages
    res = w.panels["experiments"].result
    assert res.status == "completed" and res.engaged
    assert session.zloop is res.zloop  # the Z panel shows the loop the approach handed over to
    z = w.panels["z"]
    assert float(z.f["reference_v"].text()) == pytest.approx(res.reference_v, rel=1e-9)
    qtbot.waitUntil(lambda: acq.view is not None and acq.job is not None and not acq.job.is_running(),
                    timeout=30000)
    # the record on show was taken in contact: its amplitude is the approach's setpoint
    assert np.median(acq.view.cycle_amplitude_v) == pytest.approx(res.loop_amplitude_v, rel=0.05)
    assert res.loop_amplitude_v < 0.9 * res.free_amplitude_v
    w.close()


def test_garbage_is_collected_only_in_the_gui_thread(qtbot, tmp_path):
    """A worker collecting a reference cycle that holds Qt objects deadlocked the GUI
    (seen in CI). The main window turns automatic collection off and collects on a GUI
    timer; a worker that allocates heavily then never runs the collector."""
    import gc
    import threading

    from afm_lab.ui import gui_gc
    from afm_lab.ui.main_window import MainWindow
    from afm_lab.ui.persistence import open_settings
    from afm_lab.ui.session import Session

    gui_gc.uninstall()  # start from Python's default
    assert gc.isenabled()
    session = Session.open("sim", runs_dir=tmp_path / "runs")
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")),
                   panels=(("drive", DrivePanel),))
    qtbot.addWidget(w)
    assert gui_gc.installed() and not gc.isenabled()

    collected_in = []

    def note(phase, info):
        if phase == "start":
            collected_in.append(threading.current_thread().name)

    gc.callbacks.append(note)
    try:
        def churn():
            for _ in range(20000):
                a, b = [], []
                a.append(b)
                b.append(a)  # cyclic garbage: what triggers a generation-0 collection

        worker = threading.Thread(target=churn, name="worker")
        worker.start()
        worker.join(60.0)
        assert "worker" not in collected_in
        qtbot.waitUntil(lambda: threading.main_thread().name in collected_in, timeout=30000)
    finally:
        gc.callbacks.remove(note)
    w.close()


def test_screenshot_demo_takes_its_first_record_only_once_the_drive_is_on(qtbot, tmp_path, monkeypatch):
    """On a busy machine the Drive panel's load job can take seconds: the demo's first
    record must wait for it (a record of a cantilever at rest was shown otherwise)."""
    from afm_lab.clock import VirtualClock
    from afm_lab.ui import demo as demo_mod
    from afm_lab.ui.demo import LiveDemo
    from afm_lab.ui.drive_panel import DrivePanel
    from afm_lab.ui.main_window import PANELS

    loading = {"on": True}
    monkeypatch.setattr(DrivePanel, "loading", property(lambda self: loading["on"]))
    monkeypatch.setattr(demo_mod, "FIRST_RECORD_DELAY_MS", 10)
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=PANELS)
    qtbot.addWidget(w)
    demo = LiveDemo(w)
    demo.start()
    qtbot.wait(600)
    assert demo.stage == "waiting" and w.panels["acquisition"].job is None
    loading["on"] = False
    qtbot.waitUntil(lambda: w.panels["acquisition"].job is not None, timeout=10000)
    w.close()


# -- keyboard and help ----------------------------------------------------------------------
def _activate(qtbot, w) -> None:
    """Make ``w`` the active window (window shortcuts act only there)."""
    from PySide6.QtWidgets import QApplication

    w.activateWindow()
    qtbot.waitUntil(lambda: QApplication.activeWindow() is w, timeout=5000)


def test_every_panel_has_its_section_in_the_guide():
    """F1 opens docs/gui.md at a panel's heading: each panel of the window has one, and
    the guide holds it (a renamed heading fails here, not silently in the viewer)."""
    from afm_lab.ui.help_viewer import PANEL_HEADINGS, guide_markdown, guide_path, headings
    from afm_lab.ui.main_window import PANELS

    assert guide_path().is_file()
    found = headings(guide_markdown())
    for key, _cls in PANELS:
        assert key in PANEL_HEADINGS, key
        assert PANEL_HEADINGS[key] in found, (key, PANEL_HEADINGS[key])
    assert "![" not in guide_markdown()  # screenshots are left out of the viewer


def test_f1_opens_the_guide_at_the_section_of_the_panel_on_show(qtbot, tmp_path):
    from PySide6.QtCore import Qt
    from PySide6.QtGui import QTextCursor
    from PySide6.QtWidgets import QApplication

    from afm_lab.ui.help_viewer import PANEL_HEADINGS
    from afm_lab.ui.main_window import PANELS

    session = Session.open("sim", runs_dir=tmp_path / "runs")
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=PANELS)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    bar = w.tabs.tabBar()
    for index, (key, _cls) in enumerate(PANELS):
        qtbot.mouseClick(bar, Qt.LeftButton, pos=bar.tabRect(index).center())  # the operator picks the tab
        assert w.tabs.currentWidget() is w.panels[key]
        _activate(qtbot, w)
        qtbot.keyClick(w, Qt.Key_F1)
        viewer = w.help_viewer
        assert viewer is not None and viewer.isVisible()
        heading = PANEL_HEADINGS[key]
        assert viewer.section == heading
        # the heading is the text cursor's block, and on show in the view
        cursor = viewer.browser.textCursor()
        assert cursor.block().text() == heading and cursor.block().blockFormat().headingLevel() == 2
        shown = viewer.browser.viewport().rect()
        assert shown.intersects(viewer.browser.cursorRect(QTextCursor(cursor.block()))), key
        viewer.hide()
    assert w.help_action.shortcut().toString() == "F1"  # shown beside Help > Help for this panel
    # Esc in the help window presses STOP (as anywhere in the window), not just "close"
    viewer = w.show_help()
    viewer.activateWindow()
    qtbot.waitUntil(lambda: QApplication.activeWindow() is viewer, timeout=5000)
    assert w.safety.last_stop is None
    qtbot.keyClick(viewer.browser, Qt.Key_Escape)
    qtbot.waitUntil(lambda: w.safety.last_stop is not None, timeout=5000)
    w.close()


def test_help_menu_has_panel_help_and_about(qtbot, tmp_path):
    w = MainWindow(Session(None, "sim", ""), open_settings(str(tmp_path / "gui.ini")), panels=())
    qtbot.addWidget(w)
    help_menu = next(a.menu() for a in w.menuBar().actions() if a.text() == "&Help")
    texts = [a.text() for a in help_menu.actions()]
    assert texts == ["&Help for this panel", "&About afm_lab"]
    help_menu.actions()[1].trigger()
    assert w.about_box is not None and "afm_lab" in w.about_box.text() and "Backend" in w.about_box.text()
    w.about_box.close()
    viewer = w.show_help()  # no panel on show: the guide's start
    assert viewer.isVisible() and viewer.section == "" and viewer.browser.verticalScrollBar().value() == 0
    w.close()


def test_file_and_help_menu_items_have_unique_mnemonics(qtbot, tmp_path):
    import re

    w = MainWindow(Session(None, "sim", ""), open_settings(str(tmp_path / "gui.ini")),
                   panels=(("studies", StudiesPanel),))
    qtbot.addWidget(w)
    for top in w.menuBar().actions():
        if top.text() not in ("&File", "&Help"):
            continue
        letters = [re.search(r"&(\w)", a.text()).group(1).lower() for a in top.menu().actions()
                   if not a.isSeparator()]
        assert len(letters) == len(set(letters)), (top.text(), letters)
    w.close()


def test_ctrl_q_closes_the_window_and_leaves_the_rig_safe(qtbot, tmp_path, monkeypatch):
    from PySide6.QtCore import Qt

    from afm_lab.clock import VirtualClock
    from afm_lab.ui.main_window import PANELS

    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=VirtualClock())
    rig = session.rig
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=PANELS)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    drive = w.show_panel("drive")
    drive.form.revalidate()
    qtbot.mouseClick(drive.load_button, Qt.LeftButton)  # the drive on: something to stop
    qtbot.waitUntil(lambda: rig.generator.playback().running, timeout=30000)
    done = {}
    shutdown = session.shutdown
    monkeypatch.setattr(session, "shutdown", lambda *a, **k: done.update(shutdown(*a, **k)) or done)
    _activate(qtbot, w)
    qtbot.keyClick(w, Qt.Key_Q, Qt.ControlModifier)
    qtbot.waitUntil(lambda: not w.isVisible(), timeout=30000)
    assert done["drive"] == "off" and done["instruments"] == "closed", done
    assert not session.connected
    assert w.shutdown() == {}  # closed once
