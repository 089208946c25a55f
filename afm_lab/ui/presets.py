"""Settings presets: the whole panel set (drive, Z loop, acquisition, procedure
parameters, studies) saved to and loaded from a named TOML file.

A preset holds what each panel lists in ``persistent()`` (the same entries the settings
store keeps between sessions) minus layout (splitters, tabs), one table per panel, under
a ``[preset]`` header (preset format, afm_lab version, creation time)::

    [preset]
    format = 1
    afm_lab_version = "0.2.0"
    created_utc = "2026-12-17T16:40:00Z"

    [drive]
    mode = "biharmonic"
    freq_hz = "294.9k"

    [experiments.approach]
    setpoint_fraction = "0.8"

Entries are stored as the text the operator typed (``"294.9k"`` stays as it is), choices
by their key where they have one; a file written by hand may give numbers, and a choice
by its label. Writing goes through ``afm_lab.files`` (atomic, an
existing file only when the save dialog confirmed it); reading uses ``tomllib``, writing
``tomlkit`` (as the rig settings do).

Loading fills entries and never touches an instrument: the operator applies them (Load
next, Start loop, Acquire, Start). Every value goes through the entry's own checks, then
through the panel's validation as if typed. A value that fails is not loaded (its entry
keeps what it had) and is reported naming the panel and the field; the rest loads.
Unknown sections and keys are reported, not fatal. A file that is not a readable preset
(corrupt TOML, no ``[preset]`` table, a newer format) is one error and changes nothing.
"""

from __future__ import annotations

import datetime as _dt
import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping, cast

from PySide6.QtCore import QObject, QSettings, Qt, Signal, Slot
from PySide6.QtGui import QAction
from PySide6.QtWidgets import (
    QAbstractButton,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QLabel,
    QLineEdit,
    QMenu,
    QMessageBox,
    QSpinBox,
    QWidget,
)

from afm_lab.errors import InputError, InputFileError
from afm_lab.files import OutputError, write_text
from afm_lab.ui.fields import NumberField, ValidatedForm
from afm_lab.ui.persistence import ValueStore, is_layout, set_widget_value, widget_value

if TYPE_CHECKING:
    from afm_lab.ui.widgets import Panel

log = logging.getLogger("afm_lab.ui")

#: The preset format this code writes and the newest it reads.
PRESET_FORMAT = 1
#: The file name suffix of a preset (the dialogs' filter).
PRESET_SUFFIX = ".toml"
#: A preset is a few kB; anything much larger is not one (refused before reading).
PRESET_MAX_BYTES = 1 << 20
#: How many presets File > Recent presets lists.
RECENT_MAX = 8
#: The settings-store key of the recent list (paths, newest first).
RECENT_KEY = "presets/recent"
#: What a preset file must be (the error line's "needs ...").
PRESET_EXPECTED = "an afm_lab settings preset (TOML)"
HEADER = "preset"


@dataclass
class LoadReport:
    """What loading a preset did: the entries filled (``panel.key``) and one line per
    problem (a refused value naming the panel and field, an unknown section or key)."""

    path: Path
    loaded: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line for the status bar."""
        text = f"preset {self.path.name} loaded: {len(self.loaded)} entries"
        if self.problems:
            n = len(self.problems)
            text += f"; {n} problem{'s' if n > 1 else ''}: {self.problems[0]}" + (" ..." if n > 1 else "")
        return text + " (nothing applied to the instruments)"


# ----------------------------------------------------------------------------- the file
def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _nest(values: Mapping[str, Any]) -> dict[str, Any]:
    """``{"tune.f_hz": 1}`` -> ``{"tune": {"f_hz": 1}}`` (dotted keys as sub-tables)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        head, dot, rest = key.partition(".")
        if dot:
            out.setdefault(head, {})[rest] = value
        else:
            out[key] = value
    return out


def _flatten(table: Mapping[str, Any], known: Iterable[str] = ()) -> dict[str, Any]:
    """A section's table with sub-tables as dotted keys (``tune.f_hz``, as ``_nest``
    writes them); a table under a key that is itself an entry (``known``) stays a table,
    so the entry refuses it as a table rather than as unknown dotted keys."""
    known = set(known)
    out: dict[str, Any] = {}

    def walk(sub: Mapping[str, Any], prefix: str) -> None:
        for key, value in sub.items():
            name = f"{prefix}.{key}" if prefix else str(key)
            if isinstance(value, dict) and name not in known:
                walk(value, name)
            else:
                out[name] = value

    walk(table, "")
    return out


def preset_text(sections: Mapping[str, Mapping[str, Any]], titles: Mapping[str, str] | None = None) -> str:
    """The TOML text of a preset: the header, then one table per section (``{panel key:
    {entry key: value}}``), each with its panel's title as a comment."""
    import tomlkit  # lazy: only writers need it

    from afm_lab import __version__

    doc = tomlkit.document()
    doc.add(tomlkit.comment("afm_lab settings preset: File > Load preset (or afm-lab gui --preset FILE)"))
    header = tomlkit.table()
    header["format"] = PRESET_FORMAT
    header["afm_lab_version"] = str(__version__)
    header["created_utc"] = _utc_now()
    doc[HEADER] = header
    for name, values in sections.items():
        table = tomlkit.table()
        if titles and name in titles:
            table.comment(titles[name])
        for key, value in _nest(values).items():
            table[key] = value
        doc[name] = table
    return tomlkit.dumps(doc)


def read_preset(path: str | Path, field: str = "preset") -> dict[str, Any]:
    """The parsed preset at ``path`` (its header checked). Raises InputFileError naming
    ``field`` for a missing, oversized, binary or corrupt file, one without a
    ``[preset]`` table, or one of a newer format."""
    raw = InputFileError.read_bytes(path, field, PRESET_EXPECTED, PRESET_MAX_BYTES)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputFileError(field, path, PRESET_EXPECTED, f"binary data: byte {exc.start} is not UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputFileError.from_error(field, path, f"{PRESET_EXPECTED}: valid TOML", exc) from None
    header = data.get(HEADER)
    if not isinstance(header, dict):
        raise InputFileError(field, path, f"{PRESET_EXPECTED} with a [{HEADER}] table", f"no [{HEADER}] table")
    fmt = header.get("format")
    if not isinstance(fmt, int) or isinstance(fmt, bool) or not 1 <= fmt <= PRESET_FORMAT:
        raise InputFileError(field, path, f"preset format 1 to {PRESET_FORMAT}",
                             f"format = {fmt!r}" + (" (written by a newer afm_lab)" if isinstance(fmt, int)
                                                     and not isinstance(fmt, bool) and fmt > PRESET_FORMAT else ""))
    return data


# ----------------------------------------------------------------------------- entries
def preset_entries(panel: "Panel") -> dict[str, QWidget]:
    """The entries of ``panel`` a preset holds: its ``persistent()`` without layout."""
    return {k: w for k, w in panel.persistent().items() if not is_layout(w)}


def panel_values(panel: "Panel") -> dict[str, Any]:
    """The preset section of ``panel``: each entry's state as the settings store keeps it,
    except that a choice with a key (``biharmonic``) is saved by its key: a preset then
    survives a reworded label."""
    out: dict[str, Any] = {}
    for key, w in preset_entries(panel).items():
        data = w.currentData() if isinstance(w, QComboBox) else None
        value = data if isinstance(data, str) and data else widget_value(w)
        if value is not None:
            out[key] = value
    return out


def field_label(panel: QWidget, w: QWidget, key: str) -> str:
    """The operator's name of entry ``w``: its form label (without ``&`` and ``:``), with
    the key; the key alone when the entry has no label."""
    for form in panel.findChildren(QFormLayout):
        label = form.labelForField(w)
        if isinstance(label, QLabel) and label.text().strip():
            text = label.text().replace("&", "").strip().rstrip(":")
            return f"{text} ({key})"
    return key


def _number_text(value: Any) -> str:
    return f"{value:.10g}" if isinstance(value, float) else str(value)


def checked_value(w: QWidget, key: str, value: Any) -> Any:
    """``value`` from a preset as entry ``w`` stores it; InputError naming ``key`` when it
    cannot be (a table or list, a choice the entry does not offer, a number outside a spin
    box's range, a check box given anything but true/false)."""
    if isinstance(value, dict):
        raise InputError(key, value, "a table, expected a value")
    if isinstance(w, (NumberField, QLineEdit)):
        if isinstance(value, bool) or not isinstance(value, (str, int, float)):
            raise InputError(key, value, "a text or a number")
        return value if isinstance(value, str) else _number_text(value)
    if isinstance(w, QComboBox):
        choices = [w.itemText(i) for i in range(w.count())]
        data = [w.itemData(i) for i in range(w.count())]
        if isinstance(value, str) and value in choices:
            return value
        if isinstance(value, str) and value in data:
            return choices[data.index(value)]
        raise InputError(key, value, "one of " + ", ".join(repr(c) for c in choices))
    if isinstance(w, (QSpinBox, QDoubleSpinBox)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(key, value, "a number")
        if isinstance(w, QSpinBox) and value != int(value):
            raise InputError(key, value, "a whole number")
        if not w.minimum() <= value <= w.maximum():
            raise InputError(key, value, f"{w.minimum():g} to {w.maximum():g}")
        return value
    if isinstance(w, QAbstractButton) and w.isCheckable():
        if not isinstance(value, bool):
            raise InputError(key, value, "true or false")
        return value
    raise InputError(key, value, "an entry a preset can set")


def _reason(err: InputError) -> str:
    return str(err.limit) + (f" ({err.detail})" if err.detail else "")


def load_into_panel(panel: "Panel", values: Mapping[str, Any], report: LoadReport, section: str) -> None:
    """Fill ``panel``'s entries from a preset section; refused values and unknown keys go
    to ``report``. Through the panel's own ``restore_state`` (its follow-up: the mode's
    rows, validation), then each entry's parse and the panel's forms: a value they refuse
    is put back to what the entry had."""
    entries = preset_entries(panel)
    title = panel.title
    accepted: dict[str, Any] = {}
    for key, value in values.items():
        w = entries.get(key)
        if w is None:
            report.problems.append(f"{title}: unknown entry {key!r} ignored")
            continue
        try:
            accepted[key] = checked_value(w, key, value)
        except InputError as err:
            report.problems.append(f"{title}: {field_label(panel, w, key)} = {value!r} not loaded: {_reason(err)}")
    if not accepted:
        return
    before = {key: widget_value(entries[key]) for key in accepted}
    group = panel.settings_group()
    kept = set(panel.restored_keys)
    store = ValueStore({f"{group}/{k}": v for k, v in accepted.items()})
    forms = panel.findChildren(ValidatedForm)
    fresh: set[int] = set()  # forms the restore path validated (their verdict is current)
    hooks = []
    for form in forms:
        def hook(_result, f=form) -> None:
            fresh.add(id(f))

        for signal in (form.validated, form.invalidated):
            signal.connect(hook)
            hooks.append((signal, hook))
    try:
        panel.restore_state(cast(QSettings, store))  # the panel's own restore path
    finally:
        for signal, hook in hooks:
            signal.disconnect(hook)
    panel.restored_keys = kept  # a preset restores no layout (first_show's splitters)
    refused: set[str] = set()

    def refuse(key: str, err: InputError) -> None:
        w = entries[key]
        report.problems.append(f"{title}: {field_label(panel, w, key)} = {values[key]!r} not loaded: {_reason(err)}")
        set_widget_value(w, before[key])
        refused.add(key)

    for key in accepted:  # the entry's own parse (a number field's kind)
        w = entries[key]
        if isinstance(w, NumberField):
            try:
                w.value()
            except InputError as err:
                refuse(key, err)
                fresh.clear()
    # The panel's validation, as if the entries had been typed: a field it names that the
    # preset set is put back and the form checked again (once per field at most). A form
    # the restore path has just validated is not validated again (each costs tens of ms).
    by_widget = {id(entries[k]): k for k in accepted}
    for form in forms:
        for attempt in range(len(accepted) + 1):
            timer = getattr(form, "_timer", None)  # a debounced validation still to come
            if attempt or id(form) not in fresh or (timer is not None and timer.isActive()):
                form.revalidate()
            err = form.error
            if err is None:
                break
            target = form.field_for(str(err.field))
            key = by_widget.get(id(target)) if target is not None else None
            if key is None or key in refused:
                break
            refuse(key, err)
    report.loaded += [f"{section}.{k}" for k in accepted if k not in refused]


def load_preset_into(panels: Mapping[str, "Panel"], data: Mapping[str, Any], path: Path) -> LoadReport:
    """Load a parsed preset (``read_preset``) into ``panels`` (``{section: panel}``)."""
    report = LoadReport(Path(path))
    for section, table in data.items():
        if section == HEADER:
            continue
        panel = panels.get(section)
        if panel is None or not isinstance(table, dict):
            report.problems.append(f"unknown section [{section}] ignored")
            continue
        load_into_panel(panel, _flatten(table, preset_entries(panel)), report, section)
    return report


# ----------------------------------------------------------------------------- the menu
class PresetMenu(QObject):
    """File > Save preset... / Load preset... / Recent presets for a main window (its
    ``panels``, ``qsettings`` and ``show_status``). The recent list (newest first, at most
    ``RECENT_MAX``) is kept in the settings store; files that have gone are pruned from
    it with a message."""

    loaded = Signal(object)  # the LoadReport

    def __init__(self, window) -> None:
        super().__init__(window)
        self.window = window
        self.dialog: QMessageBox | None = None  # the last problem/error box (non-blocking)
        self.last_report: LoadReport | None = None
        self.save_action = QAction("Save &preset...", window)
        self.save_action.setObjectName("preset_save")
        self.save_action.setStatusTip("save every panel's entries to a named TOML file")
        self.save_action.triggered.connect(self.save_dialog)
        self.load_action = QAction("&Load preset...", window)
        self.load_action.setObjectName("preset_load")
        self.load_action.setStatusTip("fill every panel's entries from a preset (nothing is applied)")
        self.load_action.triggered.connect(self.load_dialog)
        self.recent_menu = QMenu("&Recent presets", window)
        self.recent_menu.setObjectName("preset_recent_menu")
        self.recent_menu.aboutToShow.connect(self.rebuild_recent)
        self.rebuild_recent(prune=False)

    def add_to(self, menu: QMenu) -> None:
        """Put the three entries into ``menu`` (the File menu)."""
        menu.addAction(self.save_action)
        menu.addAction(self.load_action)
        menu.addMenu(self.recent_menu)

    # -- the recent list --
    @property
    def settings(self) -> QSettings:
        return self.window.qsettings

    def recent(self) -> list[str]:
        """The recent presets, newest first (as stored; missing files included)."""
        value = self.settings.value(RECENT_KEY, [])
        if isinstance(value, str):  # an INI list of one comes back as a string
            value = [value] if value else []
        return [str(v) for v in (value or [])][:RECENT_MAX]

    def _set_recent(self, paths: list[str]) -> None:
        self.settings.setValue(RECENT_KEY, paths[:RECENT_MAX])

    def remember(self, path: str | Path) -> None:
        """Put ``path`` first in the recent list."""
        p = str(Path(path).resolve())
        self._set_recent([p] + [q for q in self.recent() if q != p])
        self.rebuild_recent()

    def prune(self) -> list[str]:
        """Drop the files that no longer exist from the recent list; returns them."""
        paths = self.recent()
        gone = [p for p in paths if not Path(p).is_file()]
        if gone:
            self._set_recent([p for p in paths if p not in gone])
            names = ", ".join(gone)
            self.window.show_status(f"removed from the recent presets (file not found): {names}")
            log.info("recent presets: removed %s (file not found)", names)
        return gone

    @Slot()
    def rebuild_recent(self, prune: bool = True) -> None:
        """The Recent presets submenu from the list (missing files pruned first, with a
        message, unless ``prune`` is False: at start the status bar says other things)."""
        if prune:
            self.prune()
        self.recent_menu.clear()
        paths = self.recent()
        for n, p in enumerate(paths, 1):
            action = self.recent_menu.addAction(f"&{n} {Path(p).name}")
            action.setToolTip(p)
            action.setStatusTip(p)
            action.setData(p)
            action.triggered.connect(lambda _checked=False, path=p: self.load(path))
        if not paths:
            empty = self.recent_menu.addAction("(none)")
            empty.setEnabled(False)

    # -- dialogs --
    def _start_dir(self) -> str:
        recent = self.recent()
        return str(Path(recent[0]).parent) if recent else str(Path.cwd())

    @Slot()
    def save_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self.window, "Save settings preset",
                                              str(Path(self._start_dir()) / f"preset{PRESET_SUFFIX}"),
                                              f"Settings preset (*{PRESET_SUFFIX})")
        if not path:
            return
        p = Path(path)
        # The dialog asked before replacing the name it returned; a suffix added here
        # names another file, which is never replaced.
        confirmed = p.exists()
        if p.suffix.lower() != PRESET_SUFFIX:
            p, confirmed = p.with_name(p.name + PRESET_SUFFIX), False
        self.save(p, overwrite=confirmed)

    @Slot()
    def load_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self.window, "Load settings preset", self._start_dir(),
                                              f"Settings preset (*{PRESET_SUFFIX});;All files (*)")
        if path:
            self.load(path)

    def _error(self, title: str, text: str) -> None:
        self.window.show_status(text)
        log.warning("%s", text)
        box = QMessageBox(QMessageBox.Warning, title, text, QMessageBox.Ok, self.window)
        box.setObjectName("preset_message")
        box.setWindowModality(Qt.NonModal)  # STOP and every panel stay usable while it is open
        self.dialog = box
        box.show()

    # -- save and load --
    def save(self, path: str | Path, overwrite: bool = False) -> Path | None:
        """Write every panel's entries to ``path`` (an existing file only with
        ``overwrite``); returns the path, or None after saying why not."""
        panels = self.window.panels
        sections = {key: panel_values(panel) for key, panel in panels.items()}
        titles = {key: panel.title for key, panel in panels.items()}
        try:
            folder = Path(path).expanduser().parent
            if not folder.is_dir():  # as the file dialog would: a preset goes into a folder that exists
                raise OutputError("preset", path, "a file in an existing folder", f"no folder {folder}")
            out = write_text(path, preset_text(sections, titles), overwrite=overwrite, field="preset")
        except InputError as exc:
            self._error("Preset not saved", f"preset not saved: {exc}")
            return None
        self.remember(out)
        self.window.show_status(f"preset saved: {out}")
        return out

    def load(self, path: str | Path) -> LoadReport | None:
        """Fill the panels' entries from the preset at ``path``; returns the report, or
        None when the file is not a usable preset (one error, nothing changed)."""
        p = Path(path)
        if not p.exists() and str(p.resolve()) in self.recent():
            self.prune()
            self.rebuild_recent()
            self._error("Preset not found", f"preset not loaded: {p} no longer exists (removed from the recent list)")
            return None
        try:
            data = read_preset(p)
        except InputError as exc:
            self._error("Preset not loaded", f"preset not loaded, nothing changed: {exc}")
            return None
        report = load_preset_into(self.window.panels, data, p)
        self.last_report = report
        self.remember(p)
        for line in report.problems:
            log.warning("preset %s: %s", p.name, line)
        if report.problems:
            self._error("Preset loaded with problems",
                        f"{report.summary()}\n\n" + "\n".join(report.problems))
        self.window.show_status(report.summary())
        self.loaded.emit(report)
        return report


__all__ = ["LoadReport", "PRESET_FORMAT", "PresetMenu", "load_preset_into", "preset_text", "read_preset"]
