"""Small shared widgets: the panel base class, a job progress box (bar, status, time
remaining, cancel), a scrolling control column and the layout helpers every panel uses
(form group boxes, buttons, error line, columns, splitters, the panel layout) and the
conflict guard (buttons disabled, with the reason, while another job holds what they
need)."""

from __future__ import annotations

from typing import Callable, Iterable, Union

from PySide6.QtCore import QObject, QSettings, QSize, Qt, Signal, Slot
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
        self.status.setMinimumWidth(90)
        self.status.setTextInteractionFlags(Qt.TextSelectableByMouse)
        # A long status (a sweep's point, the time left) must not widen the panel's
        # control column past its splitter width (the column would be clipped).
        self.status.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        self.eta = QLabel("", self)
        self.eta.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        self.eta.setMinimumWidth(50)
        self.cancel_button = QPushButton("&Cancel", self)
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


def explain_enabled(button, reason: str | None) -> None:
    """Enable ``button`` when ``reason`` is None, else disable it with ``reason`` as its
    tooltip; the button's normal tooltip (as it was first seen here) comes back once it
    is enabled again. A tooltip set by someone else meanwhile (the conflict guard's
    "the approach holds the generator") is left to them."""
    normal = button.property("normal_tip")
    if normal is None:
        normal = button.toolTip()
        button.setProperty("normal_tip", normal)
    mine = button.property("why_disabled") or ""
    button.setEnabled(reason is None)
    if button.toolTip() not in (normal, mine):
        return
    text = normal if reason is None else reason
    if button.toolTip() != text:
        button.setToolTip(text)
    button.setProperty("why_disabled", reason or "")


# -- conflicts: buttons disabled before the click ------------------------------------------
Resources = Union[tuple, Callable[[], tuple]]


def describe_conflict(holders: dict[str, str], own: Iterable[str] = ()) -> str:
    """Why a button is disabled, in operator words, from ``{resource: holder}`` of the
    resources it needs that others hold: ``"the approach holds the digitizer"`` (several
    resources of one holder joined with "and"); ``"running: the drive sweep"`` when the
    holder is the panel's own job (``own``). Empty when nothing is held."""
    from afm_lab.instruments.ownership import RESOURCES

    by: dict[str, list[str]] = {}
    for resource, holder in holders.items():
        by.setdefault(holder, []).append(RESOURCES.get(resource, resource))
    own = set(own)
    parts = [f"running: {h}" if h in own else f"{h} holds {' and '.join(names)}" for h, names in by.items()]
    return "; ".join(parts)


class _Guarded:
    """One registered button: the gate widget around it and what it needs."""

    def __init__(self, button: QPushButton, gate: QWidget | None, resources: Resources, label,
                 own: tuple[str, ...], shared: tuple[str, ...]) -> None:
        self.button = button
        self.gate = gate
        self.resources = resources
        self.label = label
        self.own = own
        self.shared = shared
        self.reason = ""  # why it is disabled now ("" while free)
        self.tooltip = ""  # the button's own tooltip while it is disabled

    def needs(self) -> tuple:
        return tuple(self.resources() if callable(self.resources) else self.resources)

    def name(self) -> str:
        text = self.label() if callable(self.label) else self.label
        return text or self.button.text().replace("&", "")


def _gate(button: QPushButton) -> QWidget | None:
    """Put ``button`` inside a borderless widget of its own at the same place in its
    layout (None when it is not in a layout). Disabling the gate disables the button
    without touching the button's own enabled state: whatever the panel sets meanwhile
    (entries valid, busy) is what the button shows once the gate opens (Qt: a child is
    enabled when its parent is, unless it was explicitly disabled)."""
    parent = button.parentWidget()
    layout = parent.layout() if parent is not None else None
    if layout is None:
        return None
    gate = QWidget(parent)
    gate.setObjectName(f"{button.objectName() or 'button'}_gate")
    if layout.replaceWidget(button, gate) is None:
        gate.deleteLater()
        return None
    row = QHBoxLayout(gate)
    row.setContentsMargins(0, 0, 0, 0)
    row.setSpacing(0)
    row.addWidget(button)
    gate.setSizePolicy(button.sizePolicy())
    return gate


class ConflictGuard(QObject):
    """Buttons whose job would conflict with a running one are disabled before the click.

    ``register(button, resources)`` names the rig resources the button's job holds
    (``instruments.ownership.RESOURCES``; a callable when they depend on a choice, e.g.
    the chosen procedure). ``refresh()`` (the safety bar's timer and its job/rig events)
    disables every registered button one of whose resources another job holds, with the
    reason as its tooltip ("the approach holds the digitizer"), and emits
    ``status_message`` with the reasons of the buttons that have just become disabled,
    grouped by holder and the reason first (``describe_blocked``; not for the panel's
    own running job);
    once the resources are free the button gets its own tooltip and state back (and
    ``freed`` says which buttons are back). ``own``: the panel's own holders (the button
    is disabled with "running: <holder>"); ``shared``: holders the job works through, not
    against (the Z loop that a procedure borrows). The panels' own refusal after a click
    stays as the second line of defence. Reads ``rig.ownership`` only: no instrument
    traffic.
    """

    status_message = Signal(str)
    freed = Signal(str)

    def __init__(self, session, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.entries: list[_Guarded] = []

    def register(self, button: QPushButton, resources: Resources, label=None, own: Iterable[str] = (),
                 shared: Iterable[str] = ()) -> None:
        """Guard ``button`` (see the class docstring); ``label`` (text or callable) names
        it in the status bar (default its text)."""
        entry = _Guarded(button, _gate(button), resources, label, tuple(own), tuple(shared))
        self.entries.append(entry)
        self._apply(entry, describe_conflict(self._held(entry), entry.own))

    def reason_for(self, button: QPushButton) -> str:
        """Why ``button`` is disabled by the guard now ("" when it is not)."""
        return next((e.reason for e in self.entries if e.button is button), "")

    def _held(self, entry: _Guarded) -> dict[str, str]:
        """``{resource: holder}`` of what ``entry`` needs that another job holds."""
        if not self.session.connected:
            return {}
        ownership = self.session.rig.ownership
        held = {}
        for resource in entry.needs():
            holder = ownership.holder_of(resource)
            if holder is not None and holder not in entry.shared:
                held[resource] = holder
        return held

    def _apply(self, entry: _Guarded, reason: str) -> bool:
        """Set ``entry`` to ``reason`` ("" opens it); True when it changed."""
        if reason == entry.reason:
            return False
        button = entry.button
        if not entry.reason:
            entry.tooltip = button.toolTip()
        entry.reason = reason
        if entry.gate is not None:
            entry.gate.setEnabled(not reason)
        else:  # not in a layout: the button itself (the panel's own state is not kept)
            button.setEnabled(not reason)
        button.setToolTip(reason or entry.tooltip)
        return True

    @Slot()
    def refresh(self) -> None:
        """Disable / enable the registered buttons from who holds what now."""
        # holder -> (resources it holds that the newly disabled buttons need, their names)
        blocked: dict[str, tuple[list[str], list[str]]] = {}
        opened: list[str] = []
        for entry in self.entries:
            try:
                held = self._held(entry)
            except Exception:  # noqa: BLE001 - an indicator must never break the window
                continue
            reason = describe_conflict(held, entry.own)
            was = entry.reason
            # What the panel itself wants now (the gate keeps the button's own state).
            wanted = not entry.button.testAttribute(Qt.WA_ForceDisabled)
            if self._apply(entry, reason):
                if reason and wanted:  # a button the panel had disabled anyway is no news
                    # A panel's own running job is no news to the operator who started
                    # it: its buttons say so on hover only.
                    for resource, holder in held.items():
                        if holder not in entry.own:
                            resources, names = blocked.setdefault(holder, ([], []))
                            if resource not in resources:
                                resources.append(resource)
                            if entry.name() not in names:
                                names.append(entry.name())
                elif was:
                    opened.append(entry.name())
        if blocked:
            self.status_message.emit(describe_blocked(blocked))
        if opened:
            self.freed.emit(f"{', '.join(opened)}: no other job holds what they need now")


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def describe_blocked(blocked: dict[str, tuple[list[str], list[str]]]) -> str:
    """The status line for buttons just disabled, the reason first so that a narrow
    status bar keeps it: ``{"the approach": (["generator", "digitizer"], ["Load next",
    "Acquire"])}`` -> ``"the approach holds the generator and the digitizer: Load next,
    Acquire disabled"`` (holders joined with "; ")."""
    from afm_lab.instruments.ownership import ALL_RESOURCES, RESOURCES

    parts = []
    for holder, (resources, names) in blocked.items():
        ordered = sorted(resources, key=lambda r: ALL_RESOURCES.index(r) if r in ALL_RESOURCES else len(ALL_RESOURCES))
        what = _and([RESOURCES.get(r, r) for r in ordered])
        parts.append(f"{holder} holds {what}: {', '.join(names)} disabled")
    return "; ".join(parts)
