"""Start the GUI: Qt application, session (backend), main window, screenshot mode."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

log = logging.getLogger("afm_lab.ui")

#: Interpreter thread switch interval while the GUI runs (seconds; Python's default is 5 ms).
GUI_SWITCH_INTERVAL_S = 0.001


def ensure_app(offscreen: bool = False):
    """The process's ``QApplication`` (created on first use). ``offscreen`` selects the
    offscreen platform when no application exists yet (screenshot mode, CI)."""
    if offscreen:
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from PySide6.QtWidgets import QApplication
    import pyqtgraph as pg

    app = QApplication.instance()
    if app is None:
        app = QApplication([])
        app.setApplicationName("afm-lab")
        app.setOrganizationName("afm_lab")
        # Workers computing records hold the GIL in turns; a short switch interval hands
        # it back to the event loop within ~1 ms instead of 5 ms per busy thread.
        if sys.getswitchinterval() > GUI_SWITCH_INTERVAL_S:
            sys.setswitchinterval(GUI_SWITCH_INTERVAL_S)
    # White plots read better in screenshots and print; no antialiasing keeps big
    # records fast.
    pg.setConfigOptions(background="w", foreground="k", antialias=False)
    return app


def build_window(backend: str | None = "sim", config_path: str | None = None, settings_path: str | None = None,
                 runs_dir: str | Path = "runs", clock=None, preset: str | None = None):
    """Open the session and build the main window (not shown); ``preset`` fills the
    entries from a settings preset (``afm_lab.ui.presets``; problems are reported in the
    window, nothing is applied to the instruments)."""
    from afm_lab.ui.main_window import MainWindow
    from afm_lab.ui.persistence import open_settings
    from afm_lab.ui.session import Session

    session = Session.open(backend, config_path=config_path, runs_dir=runs_dir, clock=clock)
    window = MainWindow(session, open_settings(settings_path))
    if preset is not None:
        window.presets.load(preset)
    return window


def run_gui(backend: str | None = "sim", config_path: str | None = None, screenshot: str | None = None,
            exit_after_s: float | None = None, settings_path: str | None = None,
            runs_dir: str | Path = "runs", size: tuple[int, int] | None = None, overwrite: bool = False,
            preset: str | None = None) -> int:
    """Run the GUI until the window closes; returns the exit status.

    ``screenshot``: render offscreen and save a PNG after ``exit_after_s`` seconds of live
    operation (a path containing ``{panel}`` saves one PNG per panel), then exit; an
    existing file is replaced only with ``overwrite``.
    ``exit_after_s`` alone closes the window after that many seconds. ``preset`` fills
    the entries from a settings preset at start.
    """
    from PySide6.QtCore import QTimer

    from afm_lab.errors import InputError

    app = ensure_app(offscreen=screenshot is not None)
    tmp_settings = None
    if screenshot is not None and settings_path is None:
        # Screenshots show the defaults and leave the operator's saved state alone.
        import tempfile

        tmp_settings = tempfile.TemporaryDirectory(prefix="afm-lab-gui-")
        settings_path = str(Path(tmp_settings.name) / "gui.ini")
    window = build_window(backend, config_path, settings_path, runs_dir, preset=preset)
    if size is not None:
        window.resize(*size)
    window.show()
    window.start_live(demo=screenshot is not None)
    status = {"code": 0}

    def finish() -> None:
        if screenshot is not None:
            try:
                if "{panel}" in screenshot:
                    paths = window.save_panel_screenshots(screenshot, overwrite)
                else:
                    paths = [window.save_screenshot(screenshot, overwrite)]
                for p in paths:
                    print(f"screenshot saved: {p}")
            except InputError as exc:  # OutputError: the name appeared meanwhile, disk full
                sys.stderr.write(f"afm-lab: error: {exc}\n")
                status["code"] = 2
        window.close()
        app.quit()

    if screenshot is not None or exit_after_s is not None:
        delay_s = 3.0 if exit_after_s is None else float(exit_after_s)
        QTimer.singleShot(int(delay_s * 1000), finish)
    app.exec()
    window.shutdown()
    if tmp_settings is not None:
        tmp_settings.cleanup()
    return status["code"]
