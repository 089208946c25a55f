"""Field validation helper: an invalid entry is marked at the field with the limit text.

The GUI checks nothing itself. A ``ValidatedForm`` hands the parsed field values to a
validator supplied by the panel (which calls the owning module, e.g. the drive's
``design_biharmonic``); when that raises ``InputError``, the field named by
``err.field`` is outlined in red and shows ``err.limit`` beneath it, and the guarded
buttons (Load, Start, ...) stay disabled until the entries are valid again.

Numbers are typed as operators type them (``afm_lab.parsing.parse_number``): ``294.9k``,
``294.9 kHz``, ``25M``, ``0.75 nm``, in the field's unit. Up/Down nudge the value by the
field's step (PageUp/PageDown and Shift+Up/Down by ten steps), clamped to its limits;
Return/Enter emits ``submitted``.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable

from PySide6.QtCore import QEvent, QObject, Qt, QTimer, Signal, Slot
from PySide6.QtWidgets import QHBoxLayout, QLabel, QLineEdit, QVBoxLayout, QWidget

from afm_lab.config.params import Param
from afm_lab.errors import InputError
from afm_lab.parsing import nudge_text, parse_number

_INVALID_STYLE = "QLineEdit { border: 2px solid #c62828; background: #fff3f3; }"
_ERROR_LABEL_STYLE = "color: #c62828; font-size: 9pt;"


#: What an empty optional entry shows (the tooltip says what empty means in full).
EMPTY_PLACEHOLDER = "empty: auto"

#: Keys that nudge a number entry, and by how many steps.
_NUDGE_KEYS = {Qt.Key_Up: 1, Qt.Key_Down: -1, Qt.Key_PageUp: 10, Qt.Key_PageDown: -10}


class NumberField(QWidget):
    """A text entry for one number (or a short list/range text) with its unit and an
    error line beneath it.

    ``kind`` is ``"float"``, ``"int"`` or ``"text"`` (kept as text, parsed by the owner).
    Numbers are read in ``unit`` with SI prefixes (``parse_number``). ``step`` (in
    ``unit``; None: one unit of the last digit typed) is the Up/Down nudge, ten of them
    for PageUp/PageDown or with Shift; ``minimum``/``maximum`` bound it (inclusive: the
    nudge clamps to it; exclusive: a nudge onto or past it is not made); ``on_grid``: the
    step is the value's quantum and a nudge lands on a multiple of it. ``check`` (e.g.
    ``Param.check``) is applied by ``value`` to a parsed number (to the text of a
    ``"text"`` entry, e.g. ``Param.parse``): the field's own limits, checked before the
    panel's whole-form check. ``nudge``
    (default: a number kind) allows it on a ``"text"`` entry that holds one number (an
    optional number). A nudge sets the text, so ``edited`` is emitted as for typing.
    ``submitted`` is emitted on Return/Enter (``edit.returnPressed``).
    """

    edited = Signal()
    submitted = Signal()

    def __init__(
        self,
        key: str,
        default: Any,
        unit: str = "",
        tooltip: str = "",
        kind: str = "float",
        parent: QWidget | None = None,
        step: float | None = None,
        minimum: float | None = None,
        maximum: float | None = None,
        nudge: bool | None = None,
        min_inclusive: bool = True,
        max_inclusive: bool = True,
        on_grid: bool = False,
        check: Callable[[Any], Any] | None = None,
    ) -> None:
        super().__init__(parent)
        self.key = key
        self.kind = kind
        self.unit = unit
        self.step = step
        self.minimum = minimum
        self.maximum = maximum
        self.min_inclusive = min_inclusive
        self.max_inclusive = max_inclusive
        self.on_grid = on_grid
        self._check = check
        self.nudges = kind in ("float", "int") if nudge is None else nudge
        self.edit = QLineEdit(self._format(default), self)
        self.edit.setObjectName(f"field_{key}")
        self.edit.setMinimumWidth(70)
        if tooltip:
            self.edit.setToolTip(tooltip)
        self._tooltip = tooltip
        self.unit_label = QLabel(unit, self)
        self.error_label = QLabel("", self)
        self.error_label.setObjectName(f"error_{key}")
        self.error_label.setStyleSheet(_ERROR_LABEL_STYLE)
        self.error_label.setWordWrap(True)
        self.error_label.hide()
        row = QHBoxLayout()
        row.setContentsMargins(0, 0, 0, 0)
        row.addWidget(self.edit, 1)
        if unit:
            row.addWidget(self.unit_label)
        box = QVBoxLayout(self)
        box.setContentsMargins(0, 0, 0, 0)
        box.setSpacing(1)
        box.addLayout(row)
        box.addWidget(self.error_label)
        self.edit.textChanged.connect(self.edited)
        self.edit.returnPressed.connect(self.submitted)
        self.edit.installEventFilter(self)

    def eventFilter(self, watched: QObject, event: QEvent) -> bool:  # noqa: N802 (Qt's name)
        if watched is self.edit and event.type() == QEvent.KeyPress and self.nudges:
            steps = _NUDGE_KEYS.get(event.key())  # type: ignore[attr-defined]
            if steps is not None:
                if event.modifiers() & Qt.ShiftModifier and abs(steps) == 1:  # type: ignore[attr-defined]
                    steps *= 10
                self.nudge(steps)
                return True
        return super().eventFilter(watched, event)

    def nudge(self, steps: int) -> bool:
        """Move the entry by ``steps`` steps (``nudge_text``: as the operator wrote it,
        clamped to the limits). False, and the text unchanged, when it holds no number."""
        text = self.text()
        if not text:
            return False
        step = self.step
        if self.kind == "int" and step is None:
            step = 1.0
        try:
            new_text, _value = nudge_text(text, steps, self.key, self.unit, step, self.minimum, self.maximum,
                                          self.min_inclusive, self.max_inclusive, self.on_grid)
        except InputError:
            return False
        if self.kind == "int" and not float(_value).is_integer():
            return False
        if new_text != self.edit.text():
            self.edit.setText(new_text)
        return True

    @staticmethod
    def _format(value: Any) -> str:
        if isinstance(value, float):
            return f"{value:.10g}"
        return str(value)

    def text(self) -> str:
        return self.edit.text().strip()

    def set_text(self, text: str) -> None:
        self.edit.setText(text)

    def set_value(self, value: Any) -> None:
        self.edit.setText(self._format(value))

    def value(self) -> Any:
        """The parsed entry (in ``unit``, SI prefixes read by ``parse_number``); raises
        ``InputError`` naming this field when it is not a number in that unit."""
        text = self.text()
        if self.kind == "text":
            if self._check is not None:
                self._check(text)  # e.g. ``Param.parse``: the owner parses it again
            return text
        number: float | int = parse_number(text, self.key, self.unit)
        if self.kind == "int":
            if number != int(number):
                raise InputError(self.key, text, "a whole number is required")
            number = int(number)
        if self._check is not None:
            try:
                self._check(number)
            except InputError as err:  # named as this field, the text as typed
                raise InputError(self.key, text, err.limit, err.detail) from None
        return number

    # -- marking --
    def mark_invalid(self, limit: str) -> None:
        self.edit.setStyleSheet(_INVALID_STYLE)
        self.edit.setToolTip(limit)
        self.error_label.setText(limit)
        self.error_label.show()

    def clear_mark(self) -> None:
        self.edit.setStyleSheet("")
        self.edit.setToolTip(self._tooltip)
        self.error_label.clear()
        self.error_label.hide()

    def is_marked(self) -> bool:
        return self.error_label.isVisibleTo(self)

    def error_text(self) -> str:
        return self.error_label.text() if self.is_marked() else ""


def number_field_from(d: Param, key: str | None = None, parent: QWidget | None = None) -> NumberField:
    """A ``NumberField`` generated from a parameter description: its default (as
    ``Param.format`` writes it), its unit beside the entry and ``Param.help_text`` (the
    CLI's ``--help`` line) as the tooltip. ``key`` (default the field name) names the
    entry. A required number parses as one; an optional or a list field stays text for
    the owner to parse (``Param.parse``: empty is None). The description's ``step`` and
    limits set the Up/Down nudge and its bounds; a number is checked against the
    description (``Param.check``) when read, so the field is marked for its own limit.
    An optional entry shows the short placeholder ``empty: auto`` (what empty means, in
    full, is in the tooltip)."""
    numeric = d.kind in ("float", "int") and not d.optional
    field = NumberField(key or d.name, d.format(d.default), d.unit, d.help_text(),
                        kind=d.kind if numeric else "text", parent=parent, step=d.step,
                        minimum=d.min, maximum=d.max, min_inclusive=d.min_inclusive,
                        max_inclusive=d.max_inclusive, on_grid=d.on_grid,
                        nudge=d.kind in ("float", "int"), check=d.check if numeric else _parse_check(d))
    if d.optional and d.none_means:
        # short, so it is never cut off in a narrow entry; the tooltip says it in full
        field.edit.setPlaceholderText(EMPTY_PLACEHOLDER)
    return field


def _parse_check(d: Param) -> Callable[[str], Any]:
    """A text entry's own check: ``d.parse`` of the text (its kind and limits; empty is
    None for an optional one), raising InputError named after the description."""
    return d.parse


class ValidatedForm(QObject):
    """Validates a set of fields through the owning module and guards buttons.

    ``validate(values)`` receives ``{key: parsed value}`` (plus whatever ``extra()``
    returns, e.g. combo-box choices) and returns a result (e.g. the designed
    ``Waveform``) or raises ``InputError``. ``aliases`` maps the module's field names to
    field keys where they differ. Validation runs ``delay_ms`` after the last edit.
    """

    validated = Signal(object)  # the validator's result
    invalidated = Signal(object)  # the InputError

    def __init__(
        self,
        fields: dict[str, NumberField],
        validate: Callable[[dict[str, Any]], Any],
        guarded: Iterable[QWidget] = (),
        aliases: dict[str, str] | None = None,
        form_error: QLabel | None = None,
        extra: Callable[[], dict[str, Any]] | None = None,
        delay_ms: int = 150,
        parent: QObject | None = None,
    ) -> None:
        super().__init__(parent)
        self.fields = fields
        self._validate = validate
        self.guarded = list(guarded)
        self.aliases = dict(aliases or {})
        self.form_error = form_error
        self._extra = extra
        self.result: Any = None
        self.error: InputError | None = None
        self._enabled_externally = True
        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.setInterval(delay_ms)
        self._timer.timeout.connect(self.revalidate)
        for f in fields.values():
            f.edited.connect(self._timer.start)

    def schedule(self) -> None:
        """Re-validate after the debounce delay (connect combo boxes etc. here)."""
        self._timer.start()

    def set_allowed(self, allowed: bool) -> None:
        """Extra condition for the guarded buttons (e.g. 'instruments connected')."""
        self._enabled_externally = allowed
        self._apply_buttons()

    def is_valid(self) -> bool:
        return self.error is None and self.result is not None

    def field_for(self, name: str) -> NumberField | None:
        """The field an ``InputError.field`` refers to (exact key, alias, or case-insensitive)."""
        if name in self.fields:
            return self.fields[name]
        if name in self.aliases:
            return self.fields.get(self.aliases[name])
        lowered = {k.lower(): f for k, f in self.fields.items()}
        return lowered.get(name.lower())

    def values(self) -> dict[str, Any]:
        """Parsed values of every field; raises ``InputError`` for the first bad one."""
        # A hidden text entry (e.g. the transfer function's num in PI mode) is not checked
        # here: its owner parses it again if it uses it, so an entry the operator cannot see
        # never blocks the form by itself.
        out = {key: f.text() if f.kind == "text" and f.isHidden() else f.value() for key, f in self.fields.items()}
        if self._extra is not None:
            out.update(self._extra())
        return out

    @Slot()
    def revalidate(self) -> Any:
        """Validate now; returns the validator's result or None (fields marked)."""
        self._timer.stop()
        for f in self.fields.values():
            f.clear_mark()
        if self.form_error is not None:
            self.form_error.clear()
            self.form_error.hide()  # takes no room while there is nothing to say
        self.result = None
        try:
            values = self.values()
            self.result = self._validate(values)
            self.error = None
        except InputError as err:
            self.error = err
            self.mark_error(err)
        self._apply_buttons()
        if self.error is None:
            self.validated.emit(self.result)
        else:
            self.invalidated.emit(self.error)
        return self.result

    def mark_error(self, err: InputError) -> None:
        """Mark the field ``err.field`` names with ``err.limit`` (and the form-level line);
        for errors that arrive later, e.g. from a worker that ran the module."""
        target = self.field_for(str(err.field))
        text = str(err.limit) + (f" ({err.detail})" if err.detail else "")
        if target is not None:
            target.mark_invalid(text)
        if self.form_error is not None:
            # The form-level line names the field, for errors on inputs with no field here.
            self.form_error.setText(str(err) if target is None else f"{err.field}: {text}")
            self.form_error.show()

    def _apply_buttons(self) -> None:
        ok = self.error is None and self.result is not None and self._enabled_externally
        for button in self.guarded:
            button.setEnabled(ok)
