"""Settings persistence through ``QSettings``: window layout, splitter sizes, last entries.

``save_widgets`` / ``restore_widgets`` store the state of named widgets under a group
(one group per panel). Restoring ignores keys that are missing or of the wrong type, so
an old settings file never stops the GUI from starting. ``widget_value`` and
``set_widget_value`` say what an entry's state is; the settings presets
(``afm_lab.ui.presets``) use them too, and ``ValueStore`` lets a preset's values go
through the panels' own ``restore_state`` path.
"""

from __future__ import annotations

from typing import Any, Mapping

from PySide6.QtCore import QByteArray, QSettings
from PySide6.QtWidgets import (
    QAbstractButton,
    QComboBox,
    QDoubleSpinBox,
    QLineEdit,
    QSpinBox,
    QSplitter,
    QTabWidget,
    QWidget,
)

from afm_lab.ui.fields import NumberField

ORGANIZATION = "afm_lab"
APPLICATION = "afm-lab-gui"

#: Widgets whose state is layout (sizes, the open tab), not an entry: kept in the
#: settings store, never in a preset.
LAYOUT_WIDGETS = (QSplitter, QTabWidget)


def open_settings(path: str | None = None) -> QSettings:
    """The GUI's settings store: an INI file at ``path`` (tests), else the user's default."""
    if path:
        return QSettings(str(path), QSettings.IniFormat)
    return QSettings(QSettings.IniFormat, QSettings.UserScope, ORGANIZATION, APPLICATION)


def is_layout(w: QWidget) -> bool:
    """True for a widget whose state is layout rather than an entry."""
    return isinstance(w, LAYOUT_WIDGETS)


def widget_value(w: QWidget) -> Any:
    """The user-visible state of ``w`` as stored: an entry's text, a choice's text, a
    check box's bool, a spin box's number, a splitter's state, a tab index; None for a
    widget that has none."""
    if isinstance(w, (NumberField, QLineEdit)):
        return w.text()
    if isinstance(w, QComboBox):
        return w.currentText()
    if isinstance(w, (QSpinBox, QDoubleSpinBox)):
        return w.value()
    if isinstance(w, QAbstractButton) and w.isCheckable():
        return bool(w.isChecked())
    if isinstance(w, QSplitter):
        return w.saveState()
    if isinstance(w, QTabWidget):
        return w.currentIndex()
    return None


def _as_bool(value) -> bool:
    if isinstance(value, str):
        return value.lower() in ("1", "true", "yes")
    return bool(value)


def set_widget_value(w: QWidget, value: Any) -> None:
    """Put back what ``widget_value`` returned. A choice is found by its text, else by
    its data (a preset written by hand may name ``biharmonic``). Raises ValueError or
    TypeError when ``value`` does not fit ``w`` (nothing is changed then)."""
    if isinstance(w, NumberField):
        w.set_text(str(value))
    elif isinstance(w, QLineEdit):
        w.setText(str(value))
    elif isinstance(w, QComboBox):
        idx = w.findText(str(value))
        if idx < 0:
            idx = w.findData(value)
        if idx < 0:
            raise ValueError(f"not a choice: {value!r}")
        w.setCurrentIndex(idx)
    elif isinstance(w, QSpinBox):
        w.setValue(int(value))
    elif isinstance(w, QDoubleSpinBox):
        w.setValue(float(value))
    elif isinstance(w, QAbstractButton) and w.isCheckable():
        w.setChecked(_as_bool(value))
    elif isinstance(w, QSplitter):
        if not isinstance(value, (QByteArray, bytes)):
            raise TypeError(f"not a splitter state: {type(value).__name__}")
        w.restoreState(QByteArray(value))
    elif isinstance(w, QTabWidget):
        idx = int(value)
        if not 0 <= idx < w.count():
            raise ValueError(f"no tab {idx}")
        w.setCurrentIndex(idx)


def save_widgets(settings: QSettings, group: str, widgets: Mapping[str, QWidget]) -> None:
    """Store each widget's user-visible state under ``group/key``."""
    settings.beginGroup(group)
    try:
        for key, w in widgets.items():
            value = widget_value(w)
            if value is not None:
                settings.setValue(key, value)
    finally:
        settings.endGroup()


def restore_widgets(settings: QSettings, group: str, widgets: Mapping[str, QWidget]) -> None:
    """Restore what ``save_widgets`` stored; unknown or malformed entries are skipped."""
    settings.beginGroup(group)
    try:
        for key, w in widgets.items():
            if not settings.contains(key):
                continue
            try:
                set_widget_value(w, settings.value(key))
            except (TypeError, ValueError):
                continue
    finally:
        settings.endGroup()


class ValueStore:
    """The part of ``QSettings`` that ``restore_widgets`` and ``Panel.restore_state``
    read (``beginGroup``, ``endGroup``, ``contains``, ``value``) over a dict of
    ``{"group/key": value}`` held in memory: a preset's entries are restored by the
    panels' own path, without writing the operator's settings file."""

    def __init__(self, values: Mapping[str, Any]) -> None:
        self._values = dict(values)
        self._groups: list[str] = []

    def _full(self, key: str) -> str:
        return "/".join([*self._groups, key])

    def beginGroup(self, group: str) -> None:  # noqa: N802 - QSettings' name
        self._groups.append(group)

    def endGroup(self) -> None:  # noqa: N802 - QSettings' name
        self._groups.pop()

    def contains(self, key: str) -> bool:
        return self._full(key) in self._values

    def value(self, key: str, default: Any = None) -> Any:
        return self._values.get(self._full(key), default)
