"""At 1024 x 768 (the smallest screen a lab PC is likely to have) and at the default
size, no panel clips its plots, their titles, its buttons or its labels: every plot is
big enough to read, its title fits across it, buttons show their whole text, and a
label that does not wrap is as wide as its text (or sits in a scroll area that scrolls
to it). The safety bar's STOP and WITHDRAW are on show on every panel."""

from __future__ import annotations

import pyqtgraph as pg
import pytest
from PySide6.QtWidgets import QAbstractButton, QApplication, QLabel, QScrollArea, QWidget

from afm_lab.ui.main_window import MainWindow
from afm_lab.ui.persistence import open_settings
from afm_lab.ui.session import Session

#: Smallest readable plot (px): an axis, a few ticks and a curve.
MIN_PLOT_W_PX = 160
MIN_PLOT_H_PX = 110
#: Window sizes checked: the smallest supported and the default.
SIZES_PX = ((1024, 768), None)


def _in_scroll_area(widget: QWidget) -> bool:
    parent = widget.parentWidget()
    while parent is not None:
        if isinstance(parent, QScrollArea):
            return True
        parent = parent.parentWidget()
    return False


def _shown(widget: QWidget) -> bool:
    return widget.isVisible() and widget.width() > 0


def _clipped(panel: QWidget) -> list[str]:
    """What does not fit on the panel on show (empty when everything fits)."""
    problems = []
    for plot in panel.findChildren(pg.PlotWidget):
        if not _shown(plot):
            continue
        if plot.width() < MIN_PLOT_W_PX or plot.height() < MIN_PLOT_H_PX:
            problems.append(f"plot {plot.objectName() or plot.getPlotItem().titleLabel.text!r}: "
                            f"{plot.width()}x{plot.height()} px")
        title = plot.getPlotItem().titleLabel
        if title.isVisible() and title.text:
            need = title.item.boundingRect().width()
            if need > plot.width():
                problems.append(f"plot title {title.text!r}: needs {need:.0f} px, has {plot.width()}")
    for button in panel.findChildren(QAbstractButton):
        if _shown(button) and button.text() and not _in_scroll_area(button):
            if button.minimumSizeHint().width() > button.width() + 1:
                problems.append(f"button {button.text()!r}: needs {button.minimumSizeHint().width()} px, "
                                f"has {button.width()}")
    for label in panel.findChildren(QLabel):
        if not _shown(label) or label.wordWrap() or not label.text() or _in_scroll_area(label):
            continue
        if label.minimumSizeHint().width() > label.width() + 1:
            problems.append(f"label {label.text()[:40]!r}: needs {label.minimumSizeHint().width()} px, "
                            f"has {label.width()}")
    return problems


@pytest.fixture(scope="module")
def window(tmp_path_factory):
    QApplication.instance() or QApplication([])
    tmp = tmp_path_factory.mktemp("layout")
    session = Session.open("sim", runs_dir=tmp / "runs")
    w = MainWindow(session, open_settings(str(tmp / "gui.ini")))
    w.show()
    yield w
    w.close()


@pytest.mark.parametrize("size_px", SIZES_PX, ids=("1024x768", "default"))
def test_no_panel_clips_its_plots_titles_buttons_or_labels(window, qtbot, size_px):
    default = window.size()
    if size_px is not None:
        window.resize(*size_px)
    qtbot.waitUntil(lambda: size_px is None or (window.width(), window.height()) == size_px, timeout=5000)
    hint = window.minimumSizeHint()
    assert hint.width() <= 1024 and hint.height() <= 768, (hint.width(), hint.height())
    problems = {}
    for key, panel in window.panels.items():
        window.tabs.setCurrentWidget(panel)
        for _ in range(5):
            QApplication.processEvents()
        assert window.safety.stop_button.isVisible() and window.safety.withdraw_button.isVisible()
        found = _clipped(panel) + _clipped(window.safety)
        if found:
            problems[key] = found
    window.resize(default)
    assert not problems, problems


#: Alt+letters the menus and the safety bar own (File, View, Help; STOP, WITHDRAW).
RESERVED_MNEMONICS = set("fvhsw")


def _mnemonic(text: str) -> str | None:
    i = text.replace("&&", "").find("&")
    return text.replace("&&", "")[i + 1].lower() if i >= 0 else None


def test_every_button_on_every_panel_has_its_own_mnemonic(window):
    problems = {}
    for key, panel in window.panels.items():
        seen: dict[str, str] = {}
        for button in panel.findChildren(QAbstractButton):
            text = button.text()
            if not text or type(button).__name__ in ("QCheckBox", "QRadioButton", "QToolButton"):
                continue
            letter = _mnemonic(text)
            if letter is None or letter in RESERVED_MNEMONICS or letter in seen:
                problems.setdefault(key, []).append(f"{text!r} (taken by {seen.get(letter)!r})" if letter in seen
                                                    else repr(text))
            elif letter is not None:
                seen[letter] = text
    assert not problems, problems
