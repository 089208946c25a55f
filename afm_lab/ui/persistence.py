"""Settings persistence through ``QSettings``: window layout, splitter sizes, last entries.

``save_widgets`` / ``restore_widgets`` store the state of named widgets under a group
(one group per panel). Restoring ignores keys that are missing or of the wrong type, so
an old settings file never stops the GUI from starting.
"""

from __future__ import annotations

from typing import Mapping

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


def open_settings(path: str | None = None) -> QSettings:
    """The GUI's settings store: an INI file at ``path`` (tests), else the user's default."""
    if path:
        return QSettings(str(path), QSettings.IniFormat)
    return QSettings(QSettings.IniFormat, QSettings.UserScope, ORGANIZATION, APPLICATION)


def save_widgets(settings: QSettings, group: str, widgets: Mapping[str, QWidget]) -> None:
    """Store each widget's user-visible state under ``group/key``."""
    settings.beginGroup(group)
    try:
        for key, w in widgets.items():
            if isinstance(w, NumberField):
                settings.setValue(key, w.text())
            elif isinstance(w, QLineEdit):
                settings.setValue(key, w.text())
            elif isinstance(w, QComboBox):
                settings.setValue(key, w.currentText())
            elif isinstance(w, (QSpinBox, QDoubleSpinBox)):
                settings.setValue(key, w.value())
            elif isinstance(w, QAbstractButton) and w.isCheckable():
                settings.setValue(key, bool(w.isChecked()))
            elif isinstance(w, QSplitter):
                settings.setValue(key, w.saveState())
            elif isinstance(w, QTabWidget):
                settings.setValue(key, w.currentIndex())
    finally:
        settings.endGroup()


def _as_bool(value) -> bool:
    if isinstance(value, str):
        return value.lower() in ("1", "true", "yes")
    return bool(value)


def restore_widgets(settings: QSettings, group: str, widgets: Mapping[str, QWidget]) -> None:
    """Restore what ``save_widgets`` stored; unknown or malformed entries are skipped."""
    settings.beginGroup(group)
    try:
        for key, w in widgets.items():
            if not settings.contains(key):
                continue
            value = settings.value(key)
            try:
                if isinstance(w, NumberField):
                    w.set_text(str(value))
                elif isinstance(w, QLineEdit):
                    w.setText(str(value))
                elif isinstance(w, QComboBox):
                    idx = w.findText(str(value))
                    if idx >= 0:
                        w.setCurrentIndex(idx)
                elif isinstance(w, QSpinBox):
                    w.setValue(int(value))
                elif isinstance(w, QDoubleSpinBox):
                    w.setValue(float(value))
                elif isinstance(w, QAbstractButton) and w.isCheckable():
                    w.setChecked(_as_bool(value))
                elif isinstance(w, QSplitter) and isinstance(value, (QByteArray, bytes)):
                    w.restoreState(QByteArray(value))
                elif isinstance(w, QTabWidget):
                    idx = int(value)
                    if 0 <= idx < w.count():
                        w.setCurrentIndex(idx)
            except (TypeError, ValueError):
                continue
    finally:
        settings.endGroup()
