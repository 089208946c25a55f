"""The operator's window on the virtual AFM, as the GUI tests open it."""

from __future__ import annotations

from afm_lab.ui.main_window import MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session


def open_window(qtbot, tmp_path, panels=None, clock=None) -> MainWindow:
    """A shown ``MainWindow`` on a fresh virtual-AFM session (runs and the settings file in
    ``tmp_path``), with ``panels`` ((key, class), ...; None: all) and ``clock`` (None: wall
    clock). The caller closes it."""
    session = Session.open("sim", runs_dir=tmp_path / "runs", clock=clock)
    assert session.connected, session.message
    kw = {} if panels is None else {"panels": panels}
    w = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), **kw)
    qtbot.addWidget(w)
    w.show()
    return w


def closed(widget) -> bool:
    """True once ``widget`` is hidden or already deleted by Qt (a closed box is
    deleted later, and touching a deleted one raises)."""
    import shiboken6

    return not shiboken6.isValid(widget) or not widget.isVisible()
