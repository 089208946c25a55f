"""Imaging panel: a raster scan of a simulated sample with amplitude feedback, shown line
by line (height and amplitude-error images with colour bars, the current line's trace,
retrace and true profile), then the metrics against the truth.

The panel only collects entries and shows what the scan returns: the scan entries come
from their descriptions (``sim.imaging.settings.ScanEntries``, the same as ``afm-lab
image scan``'s options), the sample's entries from its dataclass fields (so a new kind in
``samples.SAMPLE_CLASSES`` appears here without a change), and the scan itself is
``experiments.imaging.run_scan`` on a worker. The scan is pure simulation: it holds no
instrument, so it conflicts with nothing, but Cancel, STOP (Esc) and WITHDRAW (F12) end
it (the partial run file is kept, marked incomplete, by ``run_scan``).

Each finished line reaches the GUI thread as a copy of that line's rows only (never the
whole images), coalesced by the job to at most ``workers.REFRESH_HZ`` updates a second.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QRectF, Qt, Slot
from PySide6.QtWidgets import (QCheckBox, QComboBox, QFileDialog, QFormLayout, QLabel, QSplitter, QTableWidgetItem,
                               QVBoxLayout, QWidget)

from afm_lab.config.params import Param, describe
from afm_lab.errors import Cancelled, InputError
from afm_lab.experiments.imaging import SUMMARY_KEYS, ScanReport, run_scan, sample_from_spec
from afm_lab.experiments.result_text import RESULT_KEYS, ResultKey, format_quantity
from afm_lab.files import check_new_file
from afm_lab.sim.imaging.samples import SAMPLE_CLASSES
from afm_lab.sim.imaging.settings import ScanEntries, check_scan
from afm_lab.ui import plots
from afm_lab.ui.fields import NumberField, ValidatedForm, number_field_from
from afm_lab.ui.widgets import (Panel, ProgressBox, column, error_label, form_group, hbox, make_button, make_table,
                                panel_layout, vsplit)

log = logging.getLogger("afm_lab.ui.imaging")

#: The scan entries' descriptions (defaults, units, limits, tooltips): ``ScanEntries``.
SCAN_FIELDS: dict[str, Param] = {d.name: d for d in describe(ScanEntries)}
#: The combo entry that loads a height map from a file in place of a built-in sample.
FROM_FILE = "From file..."
#: Height-map files a sample can be loaded from (``experiments.imaging.sample_from_spec``).
FILE_FILTER = "Height maps (*.gwy *.gsf *.npy *.npz *.txt *.csv *.dat);;All files (*)"
#: Sample fields not entered by the operator.
HIDDEN_SAMPLE_FIELDS = ("kind",)
#: The smallest height span shown (nm), by the colour bars and the line profile alike: a
#: flat image or line is shown as flat, not zoomed into its rounding noise.
MIN_SPAN_NM = 1.0
#: What the progress says before the first line arrives (the model is built first).
PREPARING = "computing the response surface / engaging..."
#: Height-map files without their own x/y size: such a map spans the scan (re-sized to it).
SCAN_SIZED_SUFFIXES = (".npy", ".npz", ".txt", ".csv", ".dat")
#: The demo scan of screenshot mode: a grating, small enough to finish in seconds.
DEMO_SCAN = {"pixels": 64, "lines": 32, "line_rate_hz": 5.0}


@dataclasses.dataclass(frozen=True)
class SampleField:
    """One entry of a sample kind, from its dataclass field: ``kind`` float, int, bool,
    str, or ``"optional"`` (a number or empty for None). ``desc``: the field's parameter
    description when it has one (``param(...)``: label, unit, limits, help from there)."""

    name: str
    default: Any
    kind: str
    unit: str
    label: str
    desc: Param

    def parse(self, value: Any) -> Any:
        """The entry's value from its text (numbers in ``unit``, SI prefixes allowed;
        empty is None for an optional field) or an already parsed number, checked
        against the field's description. Raises InputError naming the field."""
        return self.desc.parse(value) if isinstance(value, str) else self.desc.check(value)


def sample_fields(cls: type) -> list[SampleField]:
    """The entries of a sample class, from its fields' parameter descriptions
    (``param(...)``: label, unit, limits, help), in order; ``kind`` left out. Raises
    TypeError for a field without a description (``config.params.describe``)."""
    out = []
    for desc in describe(cls):
        if desc.name in HIDDEN_SAMPLE_FIELDS:
            continue
        kind = "optional" if desc.optional and desc.kind != "bool" else desc.kind
        out.append(SampleField(desc.name, desc.default, kind, desc.unit, desc.label, desc))
    return out


class LineSink:
    """The finished lines between the worker and the GUI thread: the worker adds a copy
    of one line's rows at a time, the GUI takes what arrived since its last look."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lines: list[dict] = []

    def add(self, line: dict) -> None:
        with self._lock:
            self._lines.append(line)

    def drain(self) -> list[dict]:
        with self._lock:
            lines, self._lines = self._lines, []
        return lines


#: The rows copied out of the scan for each finished line (channel_direction).
LINE_ROWS = ("height_trace", "height_retrace", "error_trace", "error_retrace")


def line_copy(i: int, result) -> dict:
    """Copies of line ``i``'s rows of ``result`` (``ImageResult``) and where the scan
    stands: what the GUI thread gets per line (worker thread)."""
    line = {key: np.array(result.images[key][i], dtype=float) for key in LINE_ROWS}
    line.update(index=i, lines_done=result.lines_done, lines=result.entries.lines,
                truth=np.array(result.truth_nm[i], dtype=float), x_um=np.array(result.x_um, dtype=float),
                elapsed_s=result.elapsed_s)
    return line


class ScanCancelled(Cancelled):
    """The scan was ended before its last line; ``report`` holds what was done (the
    partial run file is kept)."""

    def __init__(self, message: str, report: ScanReport) -> None:
        super().__init__(message)
        self.report = report


def scan_job(make: Callable[[ScanEntries], Any], entries: ScanEntries, out: Path, gwy: Path | None, ctx,
             sink: LineSink) -> ScanReport:
    """Run the scan on a worker (``ctx`` a ``JobContext``) of the sample ``make(entries)``
    returns (a height map is loaded here, sized by the scan as on the CLI): each finished
    line goes to ``sink`` (a copy of its rows) and the progress to ``ctx.report``; the
    job's cancel ends the scan before its next line. Raises ``ScanCancelled`` (with the
    report) for a scan ended early."""
    ctx.report(0.0, PREPARING)
    sample = make(entries)

    def on_line(i: int, result) -> None:
        sink.add(line_copy(i, result))
        ctx.report(result.lines_done / entries.lines, f"line {result.lines_done} of {entries.lines}")
        ctx.publish(sink)

    report = run_scan(sample, entries, out=out, gwy=gwy, on_line=on_line, cancelled=lambda: ctx.cancelled)
    if not report.result.complete:
        raise ScanCancelled(f"scan cancelled after {report.result.lines_done} of {entries.lines} lines", report)
    return report


def summary_rows(report: ScanReport) -> list[tuple[str, str, str]]:
    """The results table of a scan: (label, value with unit, tooltip) for each summary
    key (``experiments.imaging.SUMMARY_KEYS``), the state first."""
    summary = report.summary()
    r = report.result
    rows = [("status", "complete" if r.complete else f"cancelled ({r.lines_done} of {r.entries.lines} lines)",
             "a cancelled scan keeps its partial run file, marked incomplete"),
            ("plant model", str(r.model), "the plant model that computed the scan")]
    for key in SUMMARY_KEYS:
        desc = RESULT_KEYS.get(key) or ResultKey(key)
        value = summary.get(key)
        if key == "files":
            text = ", ".join(str(v) for v in value) if value else "none written"
        else:
            text = format_quantity(value, desc.unit)
        rows.append((desc.label, text, desc.help))
        if key == "elapsed_s":
            rows.append(("simulated time", format_quantity(r.lines_done / r.entries.line_rate_hz, "s"),
                         "the time the scanned lines take on the rig: lines / line rate (trace and retrace each)"))
    return rows


def shown_span(lo: float, hi: float, min_span: float = MIN_SPAN_NM) -> tuple[float, float]:
    """The range shown for values from ``lo`` to ``hi``: at least ``min_span`` wide,
    centred on the values (one rule for the colour bars and the line profile)."""
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        return mid - 0.5 * min_span, mid + 0.5 * min_span
    return lo, hi


class NoFileChosen(InputError):
    """A file sample without a file: says what to do (not ``sample='no file' is out of range``)."""

    def __init__(self) -> None:
        super().__init__("sample", None, "choose a height-map file (From file...)")
        self.args = ("choose a height-map file (From file...)",)


def _finite_range(values: np.ndarray) -> tuple[float, float] | None:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return None
    return float(finite.min()), float(finite.max())


class ImageView:
    """One live image: a plot in um with an ``ImageItem`` and its ``ColorBarItem`` (nm).
    ``data`` holds the rows shown so far (NaN: not scanned yet)."""

    def __init__(self, parent: QWidget, name: str, title: str, symmetric: bool = False) -> None:
        self.plot = plots.make_plot(parent, "x", "y", x_units="um", y_units="um", si_prefix=False)
        self.plot.setObjectName(name)
        self.plot.setTitle(title)
        self.plot.setAspectLocked(True)
        self.plot.showGrid(x=False, y=False)
        self.item = pg.ImageItem(axisOrder="row-major")
        self.item.setObjectName(f"{name}_item")
        self.item.setBorder(pg.mkPen("#888888"))  # the scan's square shows before any line (and on a flat image)
        self.plot.addItem(self.item)
        self.bar = pg.ColorBarItem(values=(0.0, 1.0), colorMap="viridis" if not symmetric else "CET-D1",
                                   interactive=False, width=14, label="nm")
        self.bar.setImageItem(self.item, insert_in=self.plot.getPlotItem())
        self.symmetric = symmetric
        self.data = np.full((1, 1), np.nan)

    def reset(self, lines: int, pixels: int, size_um: float) -> None:
        self.data = np.full((lines, pixels), np.nan)
        self.item.setImage(self.data, autoLevels=False)
        self.item.setRect(QRectF(0.0, 0.0, size_um, size_um))
        self.plot.getPlotItem().setRange(xRange=(0, size_um), yRange=(0, size_um), padding=0.02)

    def show(self, rows: np.ndarray, span: tuple[float, float] | None) -> None:
        """Hand the rows to the image item (once per GUI update); ``span`` (min, max of
        the values so far, None: none yet) sets the colour bar."""
        if rows.shape != self.data.shape:
            return
        self.data = rows
        self.item.setImage(rows, autoLevels=False)
        if span is not None:
            lo, hi = span
            if self.symmetric:
                m = max(abs(lo), abs(hi))
                lo, hi = -m, m
            self.bar.setLevels(shown_span(lo, hi))  # a flat image (a perfect tracker's error): 1 nm around it


@dataclasses.dataclass
class SamplePage:
    """One sample kind's entries: its box of fields, check boxes, their descriptions and form."""

    box: QWidget
    entries: dict[str, NumberField]
    checks: dict[str, QCheckBox]
    specs: dict[str, SampleField]
    form: ValidatedForm


class ImagingPanel(Panel):
    """Scan a simulated sample and watch the images grow line by line."""

    title = "Imaging"

    def __init__(self, session, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.job = None
        self.report: ScanReport | None = None
        self.file_sample = None  # the sample loaded from a file (From file...)
        self.file_path: str | None = None
        self._sample_kind: str | None = None
        self._rejected = ""  # "<file> rejected": the last file chosen that did not load
        self._said_error = ""
        self._sink: LineSink | None = None
        self._current: dict | None = None  # the last line shown (its profile)
        self._lines: dict[str, np.ndarray] = {}
        self._spans: dict[str, tuple[float, float]] = {}  # min, max of each image's values so far

        # -- sample --
        self.sample_kind = QComboBox(self)
        self.sample_kind.setObjectName("sample_kind")
        self.sample_kind.addItems(list(SAMPLE_CLASSES))
        self.sample_kind.addItem(FROM_FILE)
        self.sample_kind.setToolTip("a built-in sample with known topography, or a height map from a file "
                                    "(.gwy, .gsf, .npy, .npz, text) to re-image in simulation")
        self.sample_file = QLabel("", self)
        self.sample_file.setObjectName("sample_file")
        self.sample_file.setWordWrap(True)
        # one page of entries per kind, all built now: a kind's typed entries stay while
        # another kind is chosen, and each kind's are saved (``persistent``)
        self.sample_box = QWidget(self)
        pages_layout = QVBoxLayout(self.sample_box)
        pages_layout.setContentsMargins(0, 0, 0, 0)
        self.sample_entries: dict[str, NumberField] = {}
        self.sample_checks: dict[str, QCheckBox] = {}
        self.sample_specs: dict[str, SampleField] = {}
        self.sample_error = error_label(self)
        self.sample_form: ValidatedForm | None = None
        self.sample_pages: dict[str, SamplePage] = {}
        for kind in [*SAMPLE_CLASSES, FROM_FILE]:
            self.sample_pages[kind] = self._make_page(kind)
            pages_layout.addWidget(self.sample_pages[kind].box)
        sample_group = form_group("Sample", [("Sample", self.sample_kind), self.sample_file, self.sample_box,
                                             self.sample_error], self)

        # -- scan: the entries from their descriptions (one source with the CLI) --
        self.fields: dict[str, NumberField] = {name: number_field_from(d, parent=self)
                                               for name, d in SCAN_FIELDS.items() if not d.choices}
        self.model = QComboBox(self)
        self.model.setObjectName("scan_model")
        self.model.addItems([str(c) for c in SCAN_FIELDS["model"].choices])
        self.model.setCurrentText(str(SCAN_FIELDS["model"].default))
        self.model.setToolTip(SCAN_FIELDS["model"].help_text())
        rows: list = [(SCAN_FIELDS[name].label, f) for name, f in self.fields.items()]
        rows.append((SCAN_FIELDS["model"].label, self.model))
        scan_group = form_group("Scan", rows, self)

        # -- output --
        self.run_file = NumberField("run_file", "", "", "the run file (HDF5) to write; empty: a new name in the "
                                    "session's runs folder. Run files are never overwritten", kind="text",
                                    parent=self)
        self.run_file.edit.setPlaceholderText("empty: new file in the runs folder")
        self.browse_button = make_button("&Browse...", self, self._browse, "scan_browse",
                                         "choose the run file's name")
        self.gwy = QCheckBox("also export .gwy (Gwyddion)", self)
        self.gwy.setObjectName("scan_gwy")
        self.gwy.setToolTip("write the images as a .gwy file beside the run file (same name)")
        out_group = form_group("Output", [("Run file", self.run_file), [self.gwy, self.browse_button]], self)

        self.form_error = error_label(self)
        self.start_button = make_button("S&tart scan", self, self.start, "scan_start",
                                        "scan the sample (trace and retrace of every line)")
        self.progress = ProgressBox(self)
        self.progress.cancel_button.setObjectName("scan_cancel")
        self.progress.cancel_button.setToolTip("end the scan after the line in progress, and nothing else (the "
                                               "partial run file is kept, marked incomplete); STOP (Esc) and "
                                               "WITHDRAW (F12) end it too and also put the rig in its safe state")
        self.form = ValidatedForm({**self.fields, "run_file": self.run_file}, self._validate_scan,
                                  form_error=self.form_error, extra=lambda: {"model": self.model.currentText()},
                                  parent=self)
        self.model.currentIndexChanged.connect(self.form.schedule)
        self.form.validated.connect(self._update_start)
        self.form.validated.connect(self._on_scan_entries)
        self.form.invalidated.connect(self._on_invalid)
        for f in self.fields.values():
            f.submitted.connect(self.form.revalidate)
        self.run_file.submitted.connect(self.form.revalidate)

        controls = column(self, sample_group, scan_group, out_group, self.form_error)
        # Start beside the progress, below the column: on show whatever the column's scroll
        self.run_row = QWidget(self)
        run_row = hbox(self.start_button, self.progress)
        run_row.setContentsMargins(0, 0, 0, 0)
        run_row.setStretch(1, 1)
        self.run_row.setLayout(run_row)

        # -- images, profile, results --
        self.direction = QComboBox(self)
        self.direction.setObjectName("scan_direction")
        self.direction.addItems(["trace", "retrace"])
        self.direction.setToolTip("the images on show: trace (x increasing) or retrace (back, shown in trace order)")
        self.direction.currentIndexChanged.connect(self._redraw_images)
        self.height_view = ImageView(self, "height_image", "Height")
        self.error_view = ImageView(self, "error_image", "Amplitude error", symmetric=True)
        self.images = QSplitter(self)
        self.images.addWidget(self.height_view.plot)
        self.images.addWidget(self.error_view.plot)
        top = hbox(QLabel("Images", self), self.direction)
        top.addStretch(1)
        images_box = column(self, top, (self.images, 1), stretch=False)
        self.profile = plots.make_plot(self, "x", "height", x_units="um", y_units="nm", si_prefix=False)
        self.profile.setObjectName("scan_profile")
        plots.title_with_key(self.profile, "Line", (("trace", 0), ("retrace", 1), ("truth", 2)))
        self.profile_curves = {name: self.profile.plot(pen=plots.pen(i, 1.5)) for i, name in
                               enumerate(("trace", "retrace", "truth"))}
        self.table = make_table(self, ["result", "value"], "scan_results")
        rows_px = self.table.fontMetrics().height() + 2  # compact rows: all in view at 1024 x 768
        self.table.verticalHeader().setMinimumSectionSize(rows_px)
        self.table.verticalHeader().setDefaultSectionSize(rows_px)
        self.table.setTextElideMode(Qt.ElideMiddle)  # a long value (the files) elided, in full in its tooltip
        self.table.setWordWrap(False)
        self.lower = QSplitter(self)
        self.lower.addWidget(self.profile)
        self.lower.addWidget(self.table)
        self.lower.setStretchFactor(0, 3)
        self.lower.setStretchFactor(1, 2)
        self.right_splitter = vsplit(self, images_box, self.lower)
        # an equal share of a resize: the results keep their rows in view on a smaller window
        self.right_splitter.setStretchFactor(0, 1)
        self.right_splitter.setStretchFactor(1, 1)
        self.splitter = panel_layout(self, (controls,), self.right_splitter, [330, 900], below=(self.run_row,))

        self.sample_kind.currentIndexChanged.connect(self._on_kind_changed)
        self.sample_kind.activated.connect(self._on_kind_activated)
        self._build_sample_fields(self.sample_kind.currentText())
        self.form.revalidate()
        self._reset_views(self._entries_or_default())

    def first_show(self) -> None:
        if "right_splitter" not in self.restored_keys:
            self.share_splitter(self.right_splitter, (0.55, 0.45))  # all result rows in view at 1024 x 768
        if "lower_splitter" not in self.restored_keys:
            self.share_splitter(self.lower, (0.52, 0.48))

    # -- persistence --
    def persistent(self):
        return {"sample_kind": self.sample_kind, "model": self.model, "direction": self.direction, "gwy": self.gwy,
                "splitter": self.splitter, "right_splitter": self.right_splitter, "lower_splitter": self.lower,
                "images_splitter": self.images, **self.fields, **self._sample_widgets()}

    def _sample_widgets(self) -> dict[str, QWidget]:
        """Every kind's sample entries, keyed ``sample_<kind>_<field>``: each kind's come back."""
        out: dict[str, QWidget] = {}
        for kind, page in self.sample_pages.items():
            for name, w in {**page.entries, **page.checks}.items():
                out[f"sample_{kind}_{name}"] = w
        return out

    def restore_state(self, settings) -> None:
        super().restore_state(settings)
        if self.sample_kind.currentText() == FROM_FILE and self.file_sample is None:
            self.sample_kind.setCurrentIndex(0)  # the file is not loaded again unasked
        self.form.revalidate()
        if self.sample_form is not None:
            self.sample_form.revalidate()

    # -- sample --
    @property
    def kind(self) -> str:
        return self.sample_kind.currentText()

    def _make_page(self, kind: str) -> SamplePage:
        """A kind's entries, from its dataclass fields' descriptions, and their form (a file
        sample has none: its label says what was loaded). Hidden until the kind is chosen."""
        box = QWidget(self.sample_box)
        layout = QFormLayout(box)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.setFieldGrowthPolicy(QFormLayout.AllNonFixedFieldsGrow)
        entries: dict[str, NumberField] = {}
        checks: dict[str, QCheckBox] = {}
        specs: dict[str, SampleField] = {}
        cls = SAMPLE_CLASSES.get(kind)
        for spec in sample_fields(cls) if cls is not None else []:
            specs[spec.name] = spec
            if spec.kind == "bool":
                check = QCheckBox(box)
                check.setObjectName(f"sample_{spec.name}")
                check.setChecked(bool(spec.default))
                check.setToolTip(spec.desc.help_text())
                checks[spec.name] = check
                layout.addRow(spec.label, check)
                continue
            field = number_field_from(spec.desc, parent=box)  # unit, limits, step, tooltip (the CLI's help)
            if spec.kind == "optional" and not field.edit.placeholderText():
                field.edit.setPlaceholderText("empty: none")
            field.edit.setObjectName(f"sample_{spec.name}")
            entries[spec.name] = field
            layout.addRow(spec.label, field)
        form = ValidatedForm(entries, lambda values, k=kind: self._validate_sample(k, values),
                             form_error=self.sample_error, parent=self)
        page = SamplePage(box, entries, checks, specs, form)
        for field in entries.values():
            field.submitted.connect(form.revalidate)
        for check in checks.values():
            check.toggled.connect(form.schedule)
        form.validated.connect(self._update_start)
        form.invalidated.connect(lambda err, f=form: self._on_invalid(err) if f is self.sample_form else None)
        box.hide()
        return page

    def _build_sample_fields(self, kind: str) -> None:
        """Show the chosen kind's entries (kept as typed while another kind was on show)."""
        if kind == self._sample_kind:
            return
        self._sample_kind = kind
        for k, page in self.sample_pages.items():
            page.box.setVisible(k == kind)
        page = self.sample_pages[kind]
        self.sample_entries, self.sample_checks, self.sample_specs = page.entries, page.checks, page.specs
        self.sample_form = page.form
        self._show_file_label()
        self.sample_form.revalidate()

    def _show_file_label(self) -> None:
        if self.kind == FROM_FILE and self.file_sample is not None:
            info = self.file_sample.as_dict() if hasattr(self.file_sample, "as_dict") else {}
            shape = info.get("shape")
            size = (f", {info['x_real_um']:g} x {info['y_real_um']:g} um" if "x_real_um" in info and
                    "y_real_um" in info else "")
            grid = f", {shape[1]} x {shape[0]} points" if shape else ""
            if Path(self.file_path or "").suffix.lower() in SCAN_SIZED_SUFFIXES:  # spans the scan, at its size
                s_um = self._entries_or_default().size_um
                size = f", {s_um:g} x {s_um:g} um (the scan's size)"
            text = f"{Path(self.file_path or '').name}{grid}{size}"
            if self._rejected:
                text = f"{self._rejected}; {Path(self.file_path or '').name} stays active: {text}"
            self.sample_file.setText(text)
            self.sample_file.setToolTip(f"{self.file_path}; a map without its own size spans the scan")
            self.sample_file.show()
        elif self.kind == FROM_FILE:
            self.sample_file.setText((f"{self._rejected}; " if self._rejected else "")
                                     + "no file loaded: choose From file... again")
            self.sample_file.show()
        else:
            self.sample_file.hide()

    def _validate_sample(self, kind: str, values: dict[str, Any]):
        """The sample the entries of ``kind`` make (``sample_from_spec``); InputError names
        the field."""
        if kind == FROM_FILE:
            if self.file_sample is None:
                raise NoFileChosen()
            return self.file_sample
        page = self.sample_pages[kind]
        fields = {name: page.specs[name].parse(v) for name, v in values.items()}
        fields.update({name: box.isChecked() for name, box in page.checks.items()})
        return sample_from_spec(kind, **fields)

    @Slot(int)
    def _on_kind_changed(self, _index: int) -> None:
        self._build_sample_fields(self.kind)

    @Slot(int)
    def _on_kind_activated(self, _index: int) -> None:
        if self.kind == FROM_FILE:
            path, _ = QFileDialog.getOpenFileName(self, "Load a height map", str(self.session.runs_dir), FILE_FILTER)
            if path:
                self.load_file(path)

    def load_file(self, path: str | Path):
        """Load a height map as the sample (``sample_from_spec(path, size_um=...)``: a map
        without its own size spans the scan, as on the CLI) and choose it; the load runs on
        a worker, and again, at the scan's size, when the scan starts. Returns the job."""
        path = str(path)
        size_um = self._entries_or_default().size_um
        job = self.session.runner.submit(lambda ctx: sample_from_spec(path, size_um=size_um), "load height map")
        self.sample_file.setText(f"loading {Path(path).name}...")
        self.sample_file.show()

        def loaded(sample) -> None:
            self.file_sample, self.file_path, self._rejected = sample, path, ""
            if self.kind != FROM_FILE:
                self.sample_kind.setCurrentText(FROM_FILE)
            self._show_file_label()
            if self.sample_form is not None:
                self.sample_form.revalidate()
            self.status_message.emit(f"sample loaded from {path}")

        def failed(exc) -> None:
            self._rejected = f"{Path(path).name} rejected"
            self._show_file_label()
            self.sample_error.setText(f"height map {Path(path).name} not loaded: {exc}")
            self.sample_error.show()
            self.status_message.emit(f"height map not loaded: {exc}")

        job.succeeded.connect(loaded)
        job.failed.connect(failed)
        self._load_job = job  # referenced while its signals matter
        return job

    # -- scan entries --
    def _validate_scan(self, values: dict[str, Any]) -> tuple[ScanEntries, Path | None]:
        """The scan entries (``check_scan``) and the chosen run file (None: a new name at
        Start). Raises InputError naming the field."""
        out_text = str(values.pop("run_file", "")).strip()
        # An optional entry (gamma) stays text: its description parses it (empty: None).
        values = {k: SCAN_FIELDS[k].parse(v) if k in SCAN_FIELDS and isinstance(v, str) and SCAN_FIELDS[k].kind != "str"
                  else v for k, v in values.items()}
        entries = check_scan(ScanEntries(**values))
        out = check_new_file(out_text, "run_file") if out_text else None
        return entries, out

    def _entries_or_default(self) -> ScanEntries:
        result = self.form.result
        return result[0] if result is not None else ScanEntries()

    @Slot(object)
    def _on_invalid(self, err) -> None:
        self._update_start()
        text = f"Start refused: {err}"
        if text != self._said_error:  # said once per error, not on every edit
            self._said_error = text
            self.status_message.emit(text)

    def _entries_valid(self) -> bool:
        return self.form.is_valid() and self.sample_form is not None and self.sample_form.is_valid()

    @Slot()
    def _update_start(self, *_args) -> None:
        if self._entries_valid() and self._said_error:
            self._said_error = ""  # the "Start refused" in the status bar is out of date: replaced
            self.status_message.emit("Imaging: entries OK")
        self.start_button.setEnabled(self._entries_valid() and not self.running)

    @Slot(object)
    def _on_scan_entries(self, _result) -> None:
        if self.kind == FROM_FILE:
            self._show_file_label()  # a map without its own size is re-sized to the scan

    @property
    def running(self) -> bool:
        return self.job is not None and self.job.is_running()

    def _browse(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Run file of the scan", str(self.session.new_run_path("image")),
                                              "Run files (*.h5)")
        if path:
            self.run_file.set_text(path)
            self.form.revalidate()

    # -- running --
    @Slot()
    def start(self):
        """Start the scan on a worker; returns the ``Job`` (None when the entries are
        refused, with the reason in the status bar, or a scan is running)."""
        if self.running:
            self.status_message.emit("a scan is running: Cancel (or STOP) ends it")
            return None
        scan = self.form.revalidate()
        sample = self.sample_form.revalidate() if self.sample_form is not None else None
        if scan is None or sample is None:
            err = self.form.error or (self.sample_form.error if self.sample_form is not None else None)
            self.status_message.emit(f"Start refused: {err}")
            return None
        entries, out = scan
        if out is None:
            out = self.session.new_run_path("image")
        gwy = out.with_suffix(".gwy") if self.gwy.isChecked() else None
        if self.kind == FROM_FILE and self.file_path is not None:
            path = self.file_path

            def make(e: ScanEntries):  # on the worker, sized by this scan
                return sample_from_spec(path, size_um=e.size_um)
        else:
            def make(e: ScanEntries):
                return sample
        self.report = None
        self.table.setRowCount(0)
        self._reset_views(entries)
        sink = LineSink()
        self._sink = sink
        what = f"the {self.kind} sample" if self.kind != FROM_FILE else Path(self.file_path or "a file").name
        log.info("scan of %s: %d x %d px at %g Hz, B = %g, model %s -> %s", what, entries.pixels, entries.lines,
                 entries.line_rate_hz, entries.B, entries.model, out)
        self.job = self.session.runner.submit(lambda ctx: scan_job(make, entries, out, gwy, ctx, sink),
                                              f"scan of {what}")
        self.progress.bind(self.job)
        self.progress.status.setText(PREPARING)  # the first line comes only after the model is built
        self.job.partial.connect(self._on_lines)
        self.job.succeeded.connect(self._on_done)
        self.job.cancelled.connect(self._on_cancelled)
        self.job.failed.connect(self._on_failed)
        self.job.done.connect(self._update_start)
        self._update_start()
        self.status_message.emit(f"scanning: {entries.lines} lines of {entries.pixels} px into {out}")
        return self.job

    @Slot()
    def cancel_scan(self) -> None:
        """End a running scan after its line in progress (Cancel, STOP, WITHDRAW)."""
        if self.running and self.job is not None:
            self.job.cancel()

    def _reset_views(self, entries: ScanEntries) -> None:
        self._lines = {key: np.full((entries.lines, entries.pixels), np.nan) for key in LINE_ROWS}
        self._spans = {}
        self._current = None
        for view in (self.height_view, self.error_view):
            view.reset(entries.lines, entries.pixels, entries.size_um)
        for curve in self.profile_curves.values():
            curve.setData([], [])

    @Slot(object)
    def _on_lines(self, sink) -> None:
        """New lines (GUI thread): their rows into the images, the last one's profile."""
        lines = sink.drain() if isinstance(sink, LineSink) else []
        if not lines:
            return
        for line in lines:
            i = line["index"]
            for key in LINE_ROWS:
                if 0 <= i < self._lines[key].shape[0] and line[key].shape == self._lines[key].shape[1:]:
                    self._lines[key][i] = line[key]
                    span, seen = _finite_range(line[key]), self._spans.get(key)
                    if span is not None:  # the colour range grows with each line (no whole-image pass)
                        self._spans[key] = span if seen is None else (min(span[0], seen[0]), max(span[1], seen[1]))
        self._current = lines[-1]
        self._redraw_images()
        c = self._current
        self.profile_curves["trace"].setData(c["x_um"], c["height_trace"])
        self.profile_curves["retrace"].setData(c["x_um"], c["height_retrace"])
        self.profile_curves["truth"].setData(c["x_um"], c["truth"])
        self._range_profile(c)

    def _range_profile(self, line: dict) -> None:
        """The profile's y range: automatic, but never narrower than ``MIN_SPAN_NM`` (a flat
        line is not zoomed into its rounding noise; the colour bars' rule)."""
        span = _finite_range(np.concatenate([line["height_trace"], line["height_retrace"], line["truth"]]))
        plot = self.profile.getPlotItem()
        if span is not None and span[1] - span[0] < MIN_SPAN_NM:
            plot.setYRange(*shown_span(*span), padding=0.05)
        else:
            plot.enableAutoRange(axis="y")

    @Slot()
    def _redraw_images(self, *_args) -> None:
        d = self.direction.currentText()
        for view, channel in ((self.height_view, "height"), (self.error_view, "error")):
            key = f"{channel}_{d}"
            if key in self._lines:
                view.show(self._lines[key], self._spans.get(key))

    def _show_report(self, report: ScanReport) -> None:
        self.report = report
        rows = summary_rows(report)
        self.table.setRowCount(len(rows))
        for r, (label, text, tip) in enumerate(rows):
            for col, value in ((0, label), (1, text)):
                cell = QTableWidgetItem(value)
                full = f"{text}\n{tip}" if col == 1 and tip else (text if col == 1 else tip)
                if full:
                    cell.setToolTip(full)  # the value in full (elided in the cell when the column is narrow)
                self.table.setItem(r, col, cell)
        self.table.resizeColumnToContents(0)

    @Slot(object)
    def _on_done(self, report: ScanReport) -> None:
        self._show_report(report)
        s = report.summary()
        # no "error" in the words: the status log would take a finished scan for a failure
        where = f" into {report.files[0]}" if report.files else ""
        self.status_message.emit(f"scan done: {s['lines']} lines in {format_quantity(s['elapsed_s'], 's')}{where}")
        self.form.revalidate()  # a chosen run file now exists: the next scan needs another

    @Slot()
    def _on_cancelled(self) -> None:
        err = self.job.error if self.job is not None else None
        report = getattr(err, "report", None)
        if isinstance(report, ScanReport):
            self._show_report(report)
        self.status_message.emit(str(err) if err is not None else "scan cancelled")
        self.form.revalidate()

    @Slot(object)
    def _on_failed(self, exc) -> None:
        if isinstance(exc, InputError):
            target = self.form.field_for(str(exc.field))
            if target is not None or self.sample_form is None or self.sample_form.field_for(str(exc.field)) is None:
                self.form.mark_error(exc)
            else:
                self.sample_form.mark_error(exc)
        self.status_message.emit(f"scan failed: {exc}")

    def start_live(self, demo: bool = False) -> None:
        """Screenshot mode: a small scan of the default grating."""
        if not demo or self.running or self.report is not None:
            return
        for key, value in DEMO_SCAN.items():
            self.fields[key].set_value(value)
        self.start()

    def shutdown(self) -> None:
        self.cancel_scan()
