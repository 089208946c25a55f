"""Small shared widgets: the panel base class, a job progress box (bar, status, time
remaining, cancel), a scrolling control column and the layout helpers every panel uses
(form group boxes, buttons, error line, columns, splitters, the panel layout)."""

from __future__ import annotations

from typing import Callable, Iterable, Union

from PySide6.QtCore import QSettings, QSize, Qt, Signal, Slot
from PySide6.QtWidgets import (
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLayout,
    QProgressBar,
    QPushButton,
    QScrollArea,
    QSizePolicy,
    QSplitter,
    QTableWidget,
    QVBoxLayout,
    QWidget,
)

from afm_lab.files import write_bytes
from afm_lab.ui.workers import Job


def save_png(image, path, overwrite: bool = False, field: str = "path", quality: int = -1):
    """Write a ``QImage`` as a PNG file through ``afm_lab.files`` (atomic, new names only
    unless ``overwrite``): encoded in memory, then written. ``quality`` 0 is the strongest
    compression. Returns the path; raises OutputError."""
    from PySide6.QtCore import QBuffer, QByteArray, QIODevice

    data = QByteArray()
    buf = QBuffer(data)
    buf.open(QIODevice.WriteOnly)
    ok = image.save(buf, "PNG", quality)
    buf.close()
    if not ok:
        from afm_lab.files import OutputError

        raise OutputError(field, path, "an image that can be encoded as PNG", f"{image.width()}x{image.height()}")
    return write_bytes(path, bytes(data.data()), overwrite=overwrite, field=field)


class Panel(QWidget):
    """Base of every panel: a title, state persistence and a shutdown hook.

    Subclasses list their persistent widgets in ``persistent()``; ``shutdown()`` stops
    whatever the panel started (called by the main window on close, in order).
    """

    title = "panel"
    status_message = Signal(str)
    restored_keys: set = set()

    def persistent(self) -> dict[str, QWidget]:
        return {}

    def save_state(self, settings: QSettings) -> None:
        from afm_lab.ui.persistence import save_widgets

        save_widgets(settings, self.settings_group(), self.persistent())

    def restore_state(self, settings: QSettings) -> None:
        from afm_lab.ui.persistence import restore_widgets

        group = self.settings_group()
        self.restored_keys = {k for k in self.persistent() if settings.contains(f"{group}/{k}")}
        restore_widgets(settings, group, self.persistent())

    def showEvent(self, event) -> None:  # noqa: N802 - Qt name
        super().showEvent(event)
        if not getattr(self, "_first_show_done", False):
            self._first_show_done = True
            self.first_show()

    def first_show(self) -> None:
        """Called once, when the panel is first shown (sizes are known by then): set
        initial splitter sizes unless the operator's were restored (``restored_keys``)."""

    @staticmethod
    def share_splitter(splitter, fractions) -> None:
        """Split a splitter's current length by ``fractions``."""
        total = splitter.height() if splitter.orientation() == Qt.Vertical else splitter.width()
        total = max(total, 100)
        splitter.setSizes([int(f * total) for f in fractions])

    def settings_group(self) -> str:
        return "panel_" + type(self).__name__

    def shutdown(self) -> None:
        """Stop what this panel runs (jobs are cancelled by the window before this)."""

    def start_live(self, demo: bool = False) -> None:
        """Called once the window is shown. On the virtual AFM a panel may start live
        operation (``demo``: screenshot mode, show representative content)."""


def format_duration(seconds: float | None) -> str:
    if seconds is None:
        return "--"
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes, sec = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {sec:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


class ProgressBox(QWidget):
    """Progress of one job: bar, status text, elapsed / remaining time and a Cancel
    button. ``bind(job)`` follows a job until it is done."""

    cancel_requested = Signal()

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.bar = QProgressBar(self)
        self.bar.setRange(0, 1000)
        self.bar.setValue(0)
        self.bar.setTextVisible(True)
        self.bar.setFormat("%p%")
        self.status = QLabel("idle", self)
        self.status.setMinimumWidth(120)
        self.status.setTextInteractionFlags(Qt.TextSelectableByMouse)
        # A long status (a sweep's point, the time left) must not widen the panel's
        # control column past its splitter width (the column would be clipped).
        self.status.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        self.eta = QLabel("", self)
        self.eta.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        self.eta.setMinimumWidth(60)
        self.cancel_button = QPushButton("Cancel", self)
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(self._cancel)
        row = QHBoxLayout(self)
        row.setContentsMargins(0, 0, 0, 0)
        row.addWidget(self.bar, 2)
        row.addWidget(self.status, 3)
        row.addWidget(self.eta, 2)
        row.addWidget(self.cancel_button)
        self.job: Job | None = None
        self._last_status = ""

    def bind(self, job: Job) -> None:
        self.job = job
        self._last_status = ""
        self.bar.setValue(0)
        self.status.setText("starting...")
        self.eta.setText("")
        self.cancel_button.setEnabled(True)
        job.progress.connect(self._on_progress)
        job.succeeded.connect(lambda _r: self._finish("done"))
        job.cancelled.connect(lambda: self._finish("cancelled"))
        job.failed.connect(lambda e: self._finish(f"failed: {e}"))

    @Slot(float, str)
    def _on_progress(self, fraction: float, status: str) -> None:
        self.bar.setValue(int(round(1000 * fraction)))
        if status:
            self._last_status = status
            self.status.setText(status)
            self.status.setToolTip(status)  # in full, when the row is too narrow
        if self.job is not None:
            self.eta.setText(
                f"{format_duration(self.job.elapsed_s())} elapsed, {format_duration(self.job.remaining_s())} left"
            )

    def _finish(self, text: str) -> None:
        self.cancel_button.setEnabled(False)
        if text == "done":
            self.bar.setValue(1000)
            if self._last_status:
                text = f"done: {self._last_status}"
        self.status.setText(text)
        if self.job is not None:
            self.eta.setText(f"{format_duration(self.job.elapsed_s())}")
        self.job = None

    def _cancel(self) -> None:
        if self.job is not None:
            self.job.cancel()
            self.status.setText("cancelling...")
        self.cancel_requested.emit()


class ColumnScroll(QScrollArea):
    """A vertically scrolling column of controls that is never narrower than its
    contents (so a splitter cannot clip fields, units or buttons)."""

    def __init__(self, content: QWidget, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setWidgetResizable(True)
        self.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        self.setFrameShape(QScrollArea.NoFrame)
        self.setWidget(content)

    def _content_width(self, base: QSize, content: QSize) -> QSize:
        extra = self.verticalScrollBar().sizeHint().width() + 2 * self.frameWidth() + 2
        return QSize(content.width() + extra, base.height())

    def minimumSizeHint(self) -> QSize:  # noqa: N802 - Qt name
        w = self.widget()
        base = super().minimumSizeHint()
        return base if w is None else self._content_width(base, w.minimumSizeHint())

    def sizeHint(self) -> QSize:  # noqa: N802 - Qt name
        w = self.widget()
        base = super().sizeHint()
        return base if w is None else self._content_width(base, w.sizeHint())


# -- layout helpers shared by the panels ----------------------------------------------------
Row = Union[QWidget, QLayout, tuple, list]


def form_group(title: str, rows: Iterable[Row], parent: QWidget | None = None) -> QGroupBox:
    """A group box with a growing form layout (``box.layout()``). Each row is
    ``(label, widget)``, a widget or layout spanning the row, or a list of widgets
    side by side."""
    box = QGroupBox(title, parent)
    form = QFormLayout(box)
    form.setFieldGrowthPolicy(QFormLayout.AllNonFixedFieldsGrow)
    for row in rows:
        if isinstance(row, tuple):
            form.addRow(*row)
        elif isinstance(row, list):
            form.addRow(hbox(*row))
        else:
            form.addRow(row)
    return box


def hbox(*widgets: QWidget) -> QHBoxLayout:
    """Widgets side by side (a row of buttons)."""
    row = QHBoxLayout()
    for w in widgets:
        row.addWidget(w)
    return row


def make_button(text: str, parent: QWidget, slot: Callable | None = None, name: str | None = None,
                tooltip: str | None = None) -> QPushButton:
    """A push button with an optional object name (tests find it), tooltip and slot."""
    b = QPushButton(text, parent)
    if name:
        b.setObjectName(name)
    if tooltip:
        b.setToolTip(tooltip)
    if slot is not None:
        b.clicked.connect(slot)
    return b


def error_label(parent: QWidget) -> QLabel:
    """The red, wrapping form-level error line (hidden by ``ValidatedForm`` when empty)."""
    lab = QLabel(parent)
    lab.setWordWrap(True)
    lab.setStyleSheet("color: #c62828;")
    return lab


def column(parent: QWidget, *items, stretch: bool = True) -> QWidget:
    """A borderless vertical stack of group boxes / widgets / layouts (an item may be
    ``(widget, stretch factor)``), with the spare height at the bottom unless
    ``stretch`` is False."""
    w = QWidget(parent)
    lay = QVBoxLayout(w)
    lay.setContentsMargins(0, 0, 0, 0)
    for item in items:
        item, factor = item if isinstance(item, tuple) else (item, 0)
        if isinstance(item, QLayout):
            lay.addLayout(item, factor)
        else:
            lay.addWidget(item, factor)
    if stretch:
        lay.addStretch(1)
    return w


def make_table(parent: QWidget, headers: Iterable[str], name: str | None = None) -> QTableWidget:
    """A read-only-looking results table: the given column headers, no row numbers, the
    last column stretched."""
    headers = list(headers)
    table = QTableWidget(0, len(headers), parent)
    if name:
        table.setObjectName(name)
    table.setHorizontalHeaderLabels(headers)
    table.horizontalHeader().setStretchLastSection(True)
    table.verticalHeader().setVisible(False)
    return table


def vsplit(parent: QWidget, *widgets: QWidget) -> QSplitter:
    """A vertical splitter of ``widgets`` (plots stacked above each other)."""
    sp = QSplitter(Qt.Vertical, parent)
    for w in widgets:
        sp.addWidget(w)
    return sp


def panel_layout(panel: QWidget, columns: Iterable[QWidget], main: QWidget, sizes: list[int],
                 below: Iterable[QWidget] = (), scroll: bool = True) -> QSplitter:
    """The panels' common layout: control ``columns`` (each in a ``ColumnScroll`` unless
    ``scroll`` is False) and the ``main`` area (plots) side by side in a horizontal
    splitter that gives ``main`` the spare width, ``below`` it full-width widgets (a
    progress box). Returns the splitter (persisted by the panel)."""
    splitter = QSplitter(Qt.Horizontal, panel)
    n = 0
    for col in columns:
        splitter.addWidget(ColumnScroll(col, panel) if scroll else col)
        n += 1
    splitter.addWidget(main)
    splitter.setStretchFactor(n, 1)
    splitter.setSizes(list(sizes))
    outer = QVBoxLayout(panel)
    outer.setContentsMargins(4, 4, 4, 4)
    outer.addWidget(splitter, 1)
    for w in below:
        outer.addWidget(w)
    return splitter
