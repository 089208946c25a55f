"""The log view: what was sent to the instruments and every warning.

A ``logging.Handler`` attached to the ``afm_lab`` logger (and to ``py.warnings``, so
``warnings.warn`` shows up too) stores formatted lines in a thread-safe queue; the panel
drains it on a timer, so instrument threads never touch the widget.
"""

from __future__ import annotations

import collections
import logging
import threading
import warnings

from PySide6.QtCore import QTimer, Slot
from PySide6.QtGui import QFontDatabase
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}

#: Lines kept in the view (older ones scroll away).
MAX_LINES = 5000


class QueueLogHandler(logging.Handler):
    """Collects formatted log lines from any thread; ``drain`` returns them (GUI thread)."""

    def __init__(self, maxlen: int = MAX_LINES) -> None:
        super().__init__(level=logging.DEBUG)
        self._lines: collections.deque[tuple[int, str]] = collections.deque(maxlen=maxlen)
        self._lock2 = threading.Lock()
        self.setFormatter(logging.Formatter("%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s",
                                            "%H:%M:%S"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            line = self.format(record)
        except Exception:  # noqa: BLE001 - a bad log call must not break the caller
            line = str(record.msg)
        with self._lock2:
            self._lines.append((record.levelno, line))

    def drain(self) -> list[tuple[int, str]]:
        with self._lock2:
            out = list(self._lines)
            self._lines.clear()
        return out


class LogPanel(QWidget):
    """Read-only log view with a level filter; warnings and errors are highlighted."""

    LOGGERS = ("afm_lab", "py.warnings")

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.handler = QueueLogHandler()
        self._previous_levels: dict[str, int] = {}
        for name in self.LOGGERS:
            logger = logging.getLogger(name)
            logger.addHandler(self.handler)
            self._previous_levels[name] = logger.level
            if logger.level == logging.NOTSET or logger.level > logging.DEBUG:
                logger.setLevel(logging.DEBUG)  # the view filters; restored on detach
        # Route warnings.warn into the log (like logging.captureWarnings, but re-installed
        # for every panel and undone on detach).
        self._previous_showwarning = warnings.showwarning
        warnings.showwarning = self._showwarning

        self.view = QPlainTextEdit(self)
        self.view.setReadOnly(True)
        self.view.setMaximumBlockCount(MAX_LINES)
        self.view.setFont(QFontDatabase.systemFont(QFontDatabase.FixedFont))
        self.view.setObjectName("log_view")
        self.level = QComboBox(self)
        self.level.addItems(list(LEVELS))
        self.level.setCurrentText("info")
        self.level.setObjectName("log_level")
        self.follow = QCheckBox("Follow", self)
        self.follow.setChecked(True)
        clear = QPushButton("Clear", self)
        clear.clicked.connect(self.view.clear)
        self.counts = QLabel("", self)

        top = QHBoxLayout()
        top.addWidget(QLabel("Level:", self))
        top.addWidget(self.level)
        top.addWidget(self.follow)
        top.addStretch(1)
        top.addWidget(self.counts)
        top.addWidget(clear)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(4, 4, 4, 4)
        layout.addLayout(top)
        layout.addWidget(self.view)

        self.n_warnings = 0
        self.n_errors = 0
        self._timer = QTimer(self)
        self._timer.setInterval(100)
        self._timer.timeout.connect(self.flush)
        self._timer.start()

    @Slot()
    def flush(self) -> None:
        """Move queued log lines into the view (GUI thread)."""
        lines = self.handler.drain()
        if not lines:
            return
        threshold = LEVELS.get(self.level.currentText(), logging.INFO)
        for levelno, line in lines:
            if levelno >= logging.ERROR:
                self.n_errors += 1
            elif levelno >= logging.WARNING:
                self.n_warnings += 1
            if levelno < threshold:
                continue
            # Every line as HTML with its own colour, so no format leaks to the next line.
            color = "#b00020" if levelno >= logging.ERROR else "#a05a00" if levelno >= logging.WARNING else "#202020"
            safe = line.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            self.view.appendHtml(f'<span style="color:{color}; white-space:pre">{safe}</span>')
        self.counts.setText(f"{self.n_warnings} warnings, {self.n_errors} errors")
        if self.follow.isChecked():
            bar = self.view.verticalScrollBar()
            bar.setValue(bar.maximum())

    @staticmethod
    def _showwarning(message, category, filename, lineno, file=None, line=None) -> None:
        text = warnings.formatwarning(message, category, filename, lineno, line).strip()
        logging.getLogger("py.warnings").warning("%s", text)

    def text(self) -> str:
        self.flush()
        return self.view.toPlainText()

    def detach(self) -> None:
        """Remove the handler from the loggers (on close)."""
        self._timer.stop()
        if warnings.showwarning is self._showwarning:
            warnings.showwarning = self._previous_showwarning
        for name in self.LOGGERS:
            logger = logging.getLogger(name)
            logger.removeHandler(self.handler)
            if name in self._previous_levels:
                logger.setLevel(self._previous_levels.pop(name))
