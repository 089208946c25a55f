"""The main window: panels in tabs, the log in a dock, the backend always on show.

The title and the status bar name the live backend. When the backend could not open
(e.g. no NI runtime), the status bar and a non-blocking dialog say so and offer to start
the virtual AFM instead. The safety bar (STOP, WITHDRAW, who holds which instrument;
``afm_lab.ui.safety_bar``) sits above the panels whatever tab is open; Esc and Ctrl+.
press STOP and F12 WITHDRAW, from any panel, also while an entry has focus (application
shortcuts). The start buttons of the panels are registered with the bar's conflict guard
(``widgets.ConflictGuard``, ``MainWindow.guard_buttons``): each is disabled, with the
reason as its tooltip and in the status bar (the holder first), while another job holds
an instrument its job needs. When a box of the window (or of a panel) closes, the window
is activated again if nothing else is, so the STOP keys work at once. Status messages stay until the next one replaces them, the full text on
hover of the status bar, and every one goes to the log (``afm_lab.ui.status``: info,
failures as warnings). The status bar also shows the Z loop's ticks and overruns (in a warning
colour while it overran in the last ``OVERRUN_WARN_S``) and, on the virtual AFM, how
far its plant is behind real time; both polled at ``STATUS_HZ`` (cheap, lock-free
calls). Closing the window stops everything in the safe order (see
``Session.shutdown``: the rig ends in its configured safe state) and saves the layout
and every panel's last entries. File > Save preset / Load preset / Recent presets keep
named sets of every panel's entries (``afm_lab.ui.presets``); F1 opens the guide at the
section of the panel on show (``afm_lab.ui.help_viewer``); Ctrl+Q quits.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

from PySide6.QtCore import QEvent, QSettings, Qt, QTimer, Slot
from PySide6.QtGui import QAction, QCloseEvent, QImage, QKeySequence, QShortcut
from PySide6.QtWidgets import (
    QApplication,
    QDialog,
    QDockWidget,
    QFileDialog,
    QFrame,
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QMessageBox,
    QPushButton,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from afm_lab.errors import InputError
from afm_lab.files import check_new_file
from afm_lab.ui import gui_gc, plots
from afm_lab.ui.acquisition_panel import AcquisitionPanel
from afm_lab.ui.drive_panel import DrivePanel
from afm_lab.ui.experiments_panel import ExperimentsPanel
from afm_lab.ui.help_viewer import PANEL_HEADINGS, HelpViewer, about_text
from afm_lab.ui.imaging_panel import ImagingPanel
from afm_lab.ui.log_panel import LogPanel
from afm_lab.ui.presets import PresetMenu
from afm_lab.ui.safety_bar import ZLOOP_HOLDER, SafetyBar
from afm_lab.ui.session import SIM_HINT, Session
from afm_lab.ui.studies_panel import StudiesPanel
from afm_lab.ui.widgets import Panel, save_png
from afm_lab.ui.z_panel import ZPanel

log = logging.getLogger("afm_lab.ui")

#: Keys that press STOP anywhere in the application.
STOP_SHORTCUTS = ("Esc", "Ctrl+.")
#: Keys that press WITHDRAW anywhere in the application.
WITHDRAW_SHORTCUTS = ("F12",)
#: Words that make a status message a warning in the log (a refusal, a failure).
WARNING_WORDS = ("fail", "error", "refused", "cannot", "not saved", "not started", "holds the", "unavailable",
                 "disabled", "lost", "fault")

status_log = logging.getLogger("afm_lab.ui.status")

#: Words of a message inviting the operator to switch the drive back on (the Drive
#: panel's "a procedure changed the drive" notice). After STOP / WITHDRAW such a message
#: is logged, but the safety action's outcome stays on show.
DRIVE_ON_INVITES = ("Restore previous drive",)


def status_level(text: str) -> int:
    """The log level of a status message: WARNING for a refusal or a failure (see
    ``WARNING_WORDS``), INFO otherwise."""
    lowered = text.lower()
    return logging.WARNING if any(w in lowered for w in WARNING_WORDS) else logging.INFO


#: Quit (File > Quit) and the current panel's help (Help > Help for this panel).
QUIT_SHORTCUT = "Ctrl+Q"
HELP_SHORTCUT = "F1"

#: Panels in tab order: (key, Panel subclass built as ``cls(session, window)``).
PANELS = (
    ("drive", DrivePanel),
    ("z", ZPanel),
    ("acquisition", AcquisitionPanel),
    ("experiments", ExperimentsPanel),
    ("studies", StudiesPanel),
    ("imaging", ImagingPanel),
)

#: Refresh of the status bar's Z-loop and plant-lag indicators (Hz; at most 4).
STATUS_HZ = 2.0
#: The Z-loop indicator is in the warning colour while the loop overran in this many
#: seconds before.
OVERRUN_WARN_S = 10.0
#: The virtual AFM's lag behind real time is shown once it exceeds this (s).
LAG_SHOW_S = 0.1
#: Colours of the indicators: fine, warning, fault.
OK_COLOR, WARN_COLOR, FAULT_COLOR = "#1b5e20", "#b36b00", "#b00020"

DEFAULT_SIZE = (1440, 900)
APP_NAME = "afm_lab"


class MainWindow(QMainWindow):
    """Tabs of panels, a log dock, and the backend in the title and status bar."""

    def __init__(self, session: Session, qsettings: QSettings, panels=PANELS, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        gui_gc.install()  # workers must never collect cycles that hold Qt objects
        self.session = session
        self.qsettings = qsettings
        self.setObjectName("afm_lab_main_window")
        self.resize(*DEFAULT_SIZE)
        self._closed = False

        self.tabs = QTabWidget(self)
        self.tabs.setObjectName("panel_tabs")
        self.tabs.setDocumentMode(True)
        # A banner above the tabs says (in full) why there are no instruments.
        self.banner = QFrame(self)
        self.banner.setObjectName("backend_banner")
        self.banner.setStyleSheet("#backend_banner { background: #fff4e5; border: 1px solid #f0a040; }")
        self.banner_text = QLabel(self.banner)
        self.banner_text.setObjectName("backend_banner_text")
        self.banner_text.setWordWrap(True)
        self.banner_text.setTextInteractionFlags(Qt.TextSelectableByMouse)
        banner_sim = QPushButton("Start in simulation", self.banner)
        banner_sim.clicked.connect(self.switch_to_simulation)
        bl = QHBoxLayout(self.banner)
        bl.setContentsMargins(8, 4, 8, 4)
        bl.addWidget(self.banner_text, 1)
        bl.addWidget(banner_sim)
        # STOP / WITHDRAW above everything else, whatever tab is open.
        self.safety = SafetyBar(session, self)
        self.safety.status_message.connect(self._show_safety_status)
        self._status_text = ""  # the message on show (a widget's status tip only covers it)
        self._conflict_text = ""  # the conflict guard's last message
        self.stop_shortcuts = [self._shortcut(keys, lambda: self.safety.stop()) for keys in STOP_SHORTCUTS]
        self.withdraw_shortcuts = [self._shortcut(keys, self.safety.withdraw) for keys in WITHDRAW_SHORTCUTS]
        central = QWidget(self)
        cl = QVBoxLayout(central)
        cl.setContentsMargins(0, 0, 0, 0)
        cl.setSpacing(2)
        cl.addWidget(self.safety)
        cl.addWidget(self.banner)
        cl.addWidget(self.tabs, 1)
        self.setCentralWidget(central)

        self.log_panel = LogPanel(self)
        self.log_dock = QDockWidget("Log: instrument commands and warnings", self)
        self.log_dock.setObjectName("log_dock")
        self.log_dock.setWidget(self.log_panel)
        self.log_dock.setFeatures(QDockWidget.DockWidgetMovable | QDockWidget.DockWidgetFloatable)
        self.addDockWidget(Qt.BottomDockWidgetArea, self.log_dock)
        self.resizeDocks([self.log_dock], [110], Qt.Vertical)

        self.backend_status = QLabel(self)
        self.backend_status.setObjectName("backend_status")
        self.statusBar().addPermanentWidget(self.backend_status)
        self.sim_button = QPushButton("Start in simulation", self)
        self.sim_button.setObjectName("start_sim_button")
        self.sim_button.clicked.connect(self.switch_to_simulation)
        self.statusBar().addPermanentWidget(self.sim_button)
        self.zloop_status = QLabel(self)
        self.zloop_status.setObjectName("zloop_status")
        self.zloop_status.hide()
        self.statusBar().addPermanentWidget(self.zloop_status)
        self.lag_status = QLabel(self)
        self.lag_status.setObjectName("plant_lag")
        self.lag_status.setStyleSheet(f"QLabel {{ padding: 0 6px; color: {WARN_COLOR}; }}")
        self.lag_status.hide()
        self.statusBar().addPermanentWidget(self.lag_status)
        # (monotonic time, overruns) when the overrun count last grew
        self._overruns_seen: tuple[float, int] = (-math.inf, 0)
        self.status_timer = QTimer(self)
        self.status_timer.setInterval(int(1000 / STATUS_HZ))
        self.status_timer.timeout.connect(self.refresh_status)
        self.status_timer.start()

        self.panels: dict[str, Panel] = {}
        for key, cls in panels:
            self._add_panel(key, cls)
        self.guard_buttons()

        self.session.rig_changed.connect(self._on_rig_changed)
        self._update_backend_display()
        self._default_state = self.saveState()  # for View > Reset layout
        self.presets = PresetMenu(self)
        self.help_viewer: HelpViewer | None = None
        self.about_box: QMessageBox | None = None
        self._build_menus()
        self.restore_settings()
        self.dialog: QMessageBox | None = None
        self.demo = None  # the screenshot mode's LiveDemo
        if not session.connected:
            QTimer.singleShot(0, self._show_backend_problem)
        # A box of the window closing gives the window back the activation (offscreen and
        # on some platforms nothing does): the STOP keys are application shortcuts and
        # reach STOP only while one of the application's windows is active. A box gets
        # an event filter when it takes the focus (the focus-window signal), not the
        # application: an application-wide filter calls Python, and takes the GIL, for
        # every event of the application.
        app = QApplication.instance()
        if app is not None:
            app.focusWindowChanged.connect(self._on_focus_window)
        self.refresh_status()
        # The window's long-lived objects out of later full collections (gui_gc.freeze).
        gui_gc.freeze()

    # -- panels --
    def _add_panel(self, key: str, cls: type[Panel]) -> None:
        try:
            panel = cls(self.session, self)
        except Exception as exc:  # noqa: BLE001 - one broken panel must not stop the GUI
            log.error("panel %s could not be built: %s: %s", key, type(exc).__name__, exc)
            return
        panel.setObjectName(f"panel_{key}")
        panel.status_message.connect(self.show_status)
        self.panels[key] = panel
        self.tabs.addTab(panel, panel.title)

    def _shortcut(self, keys: str, slot) -> QShortcut:
        """An application-wide shortcut: it works from any panel (and a floating log),
        also while an entry has the focus."""
        sc = QShortcut(QKeySequence(keys), self)
        sc.setContext(Qt.ApplicationShortcut)
        sc.activated.connect(slot)
        return sc

    def guard_buttons(self) -> None:
        """Register the panels' start buttons with the conflict guard: what each one's job
        holds, and the panel's own holders (never Cancel, STOP, WITHDRAW, Hold or Stop)."""
        from afm_lab.ui.acquisition_panel import ACQ_HOLDER
        from afm_lab.ui.drive_panel import DRIVE_HOLDER, SWEEP_HOLDER

        guard = self.safety.conflicts
        guard.status_message.connect(self._show_conflict)
        guard.freed.connect(self._show_freed)
        loop_holder = ZLOOP_HOLDER
        drive = self.panels.get("drive")
        if drive is not None:
            self.safety.drive_panel = drive
            for button in (drive.load_button, drive.switch_button, drive.stop_button, drive.play_button):
                guard.register(button, ("generator",), own=(DRIVE_HOLDER, SWEEP_HOLDER))
        z = self.panels.get("z")
        if z is not None:
            guard.register(z.start_button, ("z",), own=(loop_holder,))
            # these act through the session's loop: only a borrower of it is in the way
            for button in (z.apply_button, z.enable_button, z.step_up, z.step_down):
                guard.register(button, ("z",), shared=(loop_holder,))
        acq = self.panels.get("acquisition")
        if acq is not None:
            guard.register(acq.acquire_button, ("digitizer",), own=(ACQ_HOLDER,))
        exp = self.panels.get("experiments")
        if exp is not None:
            own = tuple(f"the {spec.procedure.name}" for spec in exp.specs.values())
            # a procedure borrows the running Z loop: the loop holding Z is no conflict
            guard.register(exp.start_button, lambda: exp.specs[exp.key].procedure.resources,
                           label=lambda: f"Start {exp.key}", own=own, shared=(loop_holder,))
            exp.choice.currentIndexChanged.connect(guard.refresh)
        imaging = self.panels.get("imaging")
        if imaging is not None:
            # A simulated scan holds no instrument (no guard entry). STOP and WITHDRAW
            # cancel it through the runner's cancel_all; the keys also end it directly,
            # so they work without instruments too (STOP is disabled then).
            for sc in self.stop_shortcuts + self.withdraw_shortcuts:
                sc.activated.connect(imaging.cancel_scan)
        self.safety.refresh()

    def show_panel(self, key: str) -> Panel:
        panel = self.panels[key]
        self.tabs.setCurrentWidget(panel)
        return panel

    # -- menus --
    def _build_menus(self) -> None:
        file_menu = self.menuBar().addMenu("&File")
        if "acquisition" in self.panels:
            open_run = QAction("&Open run file...", self)
            open_run.setShortcut(QKeySequence.Open)
            open_run.triggered.connect(lambda: (self.show_panel("acquisition"),
                                                self.panels["acquisition"].open_dialog()))
            file_menu.addAction(open_run)
        file_menu.addSeparator()
        self.presets.add_to(file_menu)  # Save preset... / Load preset... / Recent presets
        file_menu.addSeparator()
        shot = QAction("Save window &screenshot...", self)
        shot.triggered.connect(self._screenshot_dialog)
        file_menu.addAction(shot)
        file_menu.addSeparator()
        quit_action = QAction("&Quit", self)
        quit_action.setObjectName("quit_action")
        # Ctrl+Q itself: the platform's QKeySequence.Quit is empty on Windows.
        quit_action.setShortcut(QKeySequence(QUIT_SHORTCUT))
        quit_action.setShortcutContext(Qt.WindowShortcut)
        quit_action.triggered.connect(self.close)
        file_menu.addAction(quit_action)
        self.addAction(quit_action)  # active with the menu bar hidden too
        view_menu = self.menuBar().addMenu("&View")
        view_menu.addAction(self.log_dock.toggleViewAction())
        reset = QAction("&Reset layout", self)
        reset.triggered.connect(self.reset_layout)
        view_menu.addAction(reset)
        help_menu = self.menuBar().addMenu("&Help")
        self.help_action = QAction("&Help for this panel", self)
        self.help_action.setObjectName("help_action")
        self.help_action.setShortcut(QKeySequence(HELP_SHORTCUT))
        self.help_action.setShortcutContext(Qt.WindowShortcut)
        self.help_action.triggered.connect(self.show_help)
        help_menu.addAction(self.help_action)
        self.addAction(self.help_action)
        about = QAction("&About afm_lab", self)
        about.setObjectName("about_action")
        about.triggered.connect(self.show_about)
        help_menu.addAction(about)

    # -- help --
    def current_panel_key(self) -> str | None:
        """The key of the panel on show (None without panels)."""
        widget = self.tabs.currentWidget()
        return next((k for k, p in self.panels.items() if p is widget), None)

    @Slot()
    def show_help(self) -> HelpViewer:
        """Open the guide (docs/gui.md) at the section of the panel on show (F1)."""
        if self.help_viewer is None:
            # The STOP keys are application-wide shortcuts, so they press STOP from the
            # help window too; a second Esc shortcut here would make Esc ambiguous (neither fires).
            self.help_viewer = HelpViewer(self)
        key = self.current_panel_key()
        heading = PANEL_HEADINGS.get(key or "", "")
        if not self.help_viewer.show_section(heading) and heading:
            self.show_status(f"help: no section {heading!r} in the guide; showing its start")
        return self.help_viewer

    @Slot()
    def show_about(self) -> None:
        box = QMessageBox(QMessageBox.Information, f"About {APP_NAME}", about_text(self.session.backend_label()),
                          QMessageBox.Ok, self)
        box.setObjectName("about_dialog")
        box.setWindowModality(Qt.NonModal)  # STOP stays usable while it is open
        self.about_box = box
        box.show()

    @Slot()
    def reset_layout(self) -> None:
        """Default window size, docks and splitter positions (entries are kept)."""
        self.resize(*DEFAULT_SIZE)
        self.restoreState(self._default_state)
        self.log_dock.show()
        for panel in self.panels.values():
            panel.restored_keys = set()
            panel.first_show()

    def _screenshot_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save window screenshot", "afm_lab.png", "PNG image (*.png)")
        if path:
            try:  # the dialog has asked before replacing an existing file
                self.show_status(f"saved {self.save_screenshot(path, overwrite=True, field='path')}")
            except InputError as exc:
                self.show_status(f"not saved: {exc}")

    # -- backend display --
    def _update_backend_display(self) -> None:
        label = self.session.backend_label()
        self.setWindowTitle(f"{APP_NAME} [{label}]")
        self.backend_status.setText(f"Backend {label}")
        self.backend_status.setStyleSheet(
            "QLabel { padding: 0 6px; font-weight: bold; color: %s; }"
            % ("#1b5e20" if self.session.connected else "#b00020")
        )
        self.sim_button.setVisible(not self.session.connected)
        self.banner.setVisible(not self.session.connected)
        if not self.session.connected:
            self.banner_text.setText(self.session.message or "No instruments are connected.")
            self.show_status(f"no instruments; {SIM_HINT}", logging.WARNING)

    @Slot()
    def refresh_status(self) -> None:
        """The Z-loop indicator and the virtual AFM's lag (timer, ``STATUS_HZ``)."""
        self._show_zloop(self.session.zloop)
        lag_s = None
        rig = self.session.rig if self.session.connected else None
        plant_lag_s = getattr(rig, "plant_lag_s", None)
        if callable(plant_lag_s):
            try:
                lag_s = plant_lag_s()
            except Exception as exc:  # noqa: BLE001 - an indicator must never break the window
                log.debug("plant lag unavailable: %s", exc)
        show = lag_s is not None and math.isfinite(lag_s) and lag_s > LAG_SHOW_S
        if show:
            self.lag_status.setText(f"virtual AFM {lag_s:.1f} s behind real time")
            self.lag_status.setToolTip("the simulated plant cannot keep up with the wall clock (CPU load); "
                                       "simulated times stay consistent, but run slower than real time")
        self.lag_status.setVisible(show)

    def _show_zloop(self, loop) -> None:
        if loop is None:
            self.zloop_status.hide()
            return
        try:
            h = loop.health()
        except Exception as exc:  # noqa: BLE001 - an indicator must never break the window
            log.debug("Z loop health unavailable: %s", exc)
            return
        overruns = int(h.get("overruns", 0))
        now = time.monotonic()
        if overruns > self._overruns_seen[1]:
            self._overruns_seen = (now, overruns)
        elif overruns < self._overruns_seen[1]:  # a new loop
            self._overruns_seen = (-math.inf, overruns)
        recent = h.get("overruns_recent")
        warn = (now - self._overruns_seen[0] <= OVERRUN_WARN_S) or bool(recent)
        fault = h.get("fault")
        state = "" if getattr(loop, "running", False) else ", stopped"
        text = (f"Z loop: {int(h.get('ticks', 0))} ticks, {overruns} overruns "
                f"({int(h.get('missed_ticks', 0))} missed){state}")
        if fault:
            text += f", fault: {fault.get('type', '')}"
        color = FAULT_COLOR if fault else WARN_COLOR if warn else OK_COLOR
        self.zloop_status.setText(text)
        self.zloop_status.setToolTip(f"fault: {fault.get('message', '')}" if fault else
                                     f"overrun in the last {OVERRUN_WARN_S:g} s" if warn else
                                     f"no overrun in the last {OVERRUN_WARN_S:g} s")
        self.zloop_status.setProperty("warning", bool(warn or fault))
        if self.zloop_status.property("color") != color:  # a style sheet change restyles: only on change
            self.zloop_status.setProperty("color", color)
            self.zloop_status.setStyleSheet(f"QLabel {{ padding: 0 6px; color: {color}; }}")
        self.zloop_status.show()

    @Slot(str)
    def show_status(self, text: str, level: int | None = None) -> None:
        """Show ``text`` in the status bar until the next message (no timeout), in full on
        hover, and log it (``level``, default ``status_level(text)``)."""
        status_log.log(status_level(text) if level is None else level, "%s", text)
        if self.safety.after_safety_action and any(w in text for w in DRIVE_ON_INVITES):
            # an emergency stop must not be followed by an invitation to drive again
            self._set_status(self.safety.state_label.text() or text)
            return
        self._set_status(text)

    def _set_status(self, text: str) -> None:
        self._status_text = text
        bar = self.statusBar()
        bar.showMessage(text)
        bar.setToolTip(text)

    @Slot(str)
    def _show_safety_status(self, text: str) -> None:
        self._set_status(text)  # the safety bar has logged it (as a warning)

    @Slot(str)
    def _show_conflict(self, text: str) -> None:
        self._conflict_text = text
        self.show_status(text, logging.INFO)

    @Slot(str)
    def _show_freed(self, text: str) -> None:
        # Only over the guard's own message: never over a job's outcome.
        if self._conflict_text and self._status_text == self._conflict_text:
            self._conflict_text = ""
            self.show_status(text, logging.INFO)

    def event(self, event) -> bool:  # noqa: D102 - Qt name
        # A widget's status tip (a menu entry under the mouse) shows in place of the
        # message; when it goes (an empty tip) the message comes back instead of a blank.
        if event.type() == QEvent.StatusTip:
            tip = event.tip()
            self.statusBar().showMessage(tip or self._status_text)
            return True
        return super().event(event)

    @Slot(object)
    def _on_focus_window(self, window) -> None:
        """A box of this window that takes the focus is watched (``eventFilter``) until
        it hides."""
        if window is None:
            return
        box = next((w for w in QApplication.topLevelWidgets()
                    if isinstance(w, QDialog) and w.windowHandle() is window), None)
        if box is not None and self._owns(box) and not box.property("afm_watched"):
            box.setProperty("afm_watched", True)
            box.installEventFilter(self)

    def eventFilter(self, watched, event) -> bool:  # noqa: N802 - Qt name
        if event.type() == QEvent.Hide and isinstance(watched, QDialog):
            QTimer.singleShot(0, self._reactivate)
        return False

    def _owns(self, widget) -> bool:
        """True for a window opened by this window or one of its panels."""
        parent = widget.parentWidget()
        while parent is not None:
            if parent is self:
                return True
            parent = parent.parentWidget()
        return False

    @Slot()
    def _reactivate(self) -> None:
        """After one of the window's boxes closed: activate the window again when no window
        of the application is active (the STOP keys need one)."""
        if not self._closed and self.isVisible() and QApplication.activeWindow() is None:
            self.activateWindow()

    def _show_backend_problem(self) -> None:
        box = QMessageBox(QMessageBox.Warning, "Instruments not available",
                          f"{self.session.message}\n\nOr press 'Start in simulation' to use the virtual AFM now.",
                          QMessageBox.NoButton, self)
        box.setObjectName("backend_problem_dialog")
        sim = box.addButton("Start in simulation", QMessageBox.AcceptRole)
        box.addButton(QMessageBox.Close)
        sim.clicked.connect(self.switch_to_simulation)
        box.setWindowModality(Qt.WindowModal)
        self.dialog = box
        box.open()  # non-blocking: the window stays usable and tests are not stuck

    @Slot()
    def switch_to_simulation(self) -> None:
        """Open the virtual AFM in place of the backend that failed."""
        fresh = Session.open("sim", runs_dir=self.session.runs_dir)
        if fresh.rig is None:
            self.show_status(f"simulation could not start either: {fresh.message}")
            return
        self.session.settings = fresh.settings
        self.session.replace_rig(fresh.rig, "sim")
        if self.dialog is not None:
            self.dialog.close()

    @Slot()
    def _on_rig_changed(self) -> None:
        self._update_backend_display()
        self.show_status(f"now using {self.session.backend_label()}")

    # -- persistence --
    def save_settings(self) -> None:
        s = self.qsettings
        s.setValue("window/geometry", self.saveGeometry())
        s.setValue("window/state", self.saveState())
        s.setValue("window/tab", self.tabs.currentIndex())
        for panel in self.panels.values():
            panel.save_state(s)
        s.sync()

    def restore_settings(self) -> None:
        s = self.qsettings
        geometry = s.value("window/geometry")
        if geometry is not None:
            self.restoreGeometry(geometry)
        state = s.value("window/state")
        if state is not None:
            self.restoreState(state)
        for panel in self.panels.values():
            panel.restore_state(s)
        try:
            tab = int(s.value("window/tab", 0))
        except (TypeError, ValueError):
            tab = 0
        if 0 <= tab < self.tabs.count():
            self.tabs.setCurrentIndex(tab)

    # -- screenshots --
    def save_screenshot(self, path: str | Path, overwrite: bool = False, field: str = "screenshot") -> Path:
        """Render the window (works offscreen) and save it as PNG (atomically; an existing
        file only with ``overwrite``). Raises OutputError naming ``field``."""
        path = check_new_file(path, field, overwrite)
        # A 256-colour palette and the strongest PNG compression keep documentation
        # screenshots small (a widget screenshot has few colours).
        plots.release_held_repaints()  # a plot whose repaint is held would render stale
        image = self.grab().toImage().convertToFormat(QImage.Format_Indexed8, Qt.AutoColor | Qt.ThresholdDither)
        return save_png(image, path, overwrite=overwrite, field=field, quality=0)

    def save_panel_screenshots(self, pattern: str, overwrite: bool = False) -> list[Path]:
        """One PNG per panel; ``pattern`` contains ``{panel}`` (e.g. ``docs/screenshots/{panel}.png``).
        Every name is checked before the first is written (OutputError)."""
        for key in self.panels:
            check_new_file(pattern.format(panel=key), "screenshot", overwrite)
        out = []
        current = self.tabs.currentIndex()
        for key, panel in self.panels.items():
            self.tabs.setCurrentWidget(panel)
            # Let the newly shown tab lay itself out (posted layout requests, scroll areas)
            # before it is rendered; GUI thread only.
            for _ in range(3):
                QApplication.processEvents()
            out.append(self.save_screenshot(pattern.format(panel=key), overwrite))
        self.tabs.setCurrentIndex(current)
        return out

    def start_live(self, demo: bool = False) -> None:
        """Let each panel start live operation (only on the virtual AFM); ``demo``
        (screenshot mode) also runs the live demo (``afm_lab.ui.demo``: free record,
        approach, engaged record, a Z step)."""
        if not self.session.connected or self.session.backend != "sim":
            return
        for panel in self.panels.values():
            try:
                panel.start_live(demo)
            except Exception as exc:  # noqa: BLE001 - a panel failing to start is logged
                log.warning("panel %s could not start: %s", panel.title, exc)
        if demo:
            from afm_lab.ui.demo import LiveDemo

            self.demo = LiveDemo(self)
            self.demo.start()

    # -- closing --
    def shutdown(self) -> dict:
        """Stop procedures, hold Z, drive off, close instruments, save state (once)."""
        if self._closed:
            return {}
        self._closed = True
        self.status_timer.stop()
        app = QApplication.instance()
        if app is not None:
            try:
                app.focusWindowChanged.disconnect(self._on_focus_window)
            except (RuntimeError, TypeError):  # not connected
                pass
        # Procedures first (they make the rig safe and finalize their run files), then
        # each panel's own stop/save, then the rest of the safe order in the session
        # (Z loop holding Z, drive off, instruments closed); the window state last.
        self.safety.shutdown()
        try:
            self.session.runner.shutdown()
            for panel in self.panels.values():
                try:
                    panel.shutdown()
                except Exception as exc:  # noqa: BLE001 - keep closing
                    log.warning("panel %s shutdown failed: %s", panel.title, exc)
            done = self.session.shutdown()
        finally:
            self.save_settings()
        self.log_panel.flush()
        self.log_panel.detach()
        return done

    def closeEvent(self, event: QCloseEvent) -> None:  # noqa: N802 - Qt name
        self.shutdown()
        event.accept()


__all__ = ["MainWindow", "PANELS", "SIM_HINT", "STOP_SHORTCUTS", "WITHDRAW_SHORTCUTS", "status_level"]
