"""Simulation studies panel: amplitude-response sweeps, branches and folds (continuation of
periodic orbits: unstable parts dashed, folds as triangles), sensitivity, step response and peak
sensitivity from the physics core (``afm_lab.sim.physics.studies``), curves overlaid, exported as
PNG or CSV. Presets reproduce the thesis's Figures 3.6 to 4.7 at a click.

The panel only collects parameters and plots what the study returns; the study computes
in a child process (``afm_lab.experiments.studies_run``), relayed by a worker thread.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np
from PySide6.QtCore import Qt, Slot
from PySide6.QtWidgets import QCheckBox, QComboBox, QFileDialog, QTableWidgetItem, QWidget

from afm_lab.errors import InputError
from afm_lab.experiments import studies_run
from afm_lab.config.params import describe
from afm_lab.experiments.studies_run import Curve, StudyEntries, StudySpec, validate_spec
from afm_lab.files import check_new_file, write_atomic
from afm_lab.ui import plots
from afm_lab.ui.fields import ValidatedForm, number_field_from
from afm_lab.ui.widgets import (Panel, ProgressBox, column, error_label, form_group, hbox, make_button, make_table,
                                panel_layout, save_png, vsplit)

log = logging.getLogger("afm_lab.ui.studies")

STUDIES = {
    "sweep": "Amplitude response sweep",
    "branches": "Branches and folds (continuation)",
    "sensitivity": "Sensitivity S (eq. 14)",
    "step": "Step response (time history)",
    "peak": "Peak sensitivity (Fig. 4.7)",
}

#: The entries' descriptions (defaults, units, tooltips): ``studies_run.StudyEntries``.
STUDY_FIELDS = {d.name: d for d in describe(StudyEntries)}

#: Thesis figures as parameter presets (the same parameters as ``afm_lab.sim.physics.figures``).
PRESETS: dict[str, dict] = {
    "Figure 3.6: sweep at xs = 0.4": dict(study="sweep", xs="0.4", B="0", beta="0.9:1.1:0.001",
                                         direction="forward + reverse", free=True),
    "Figure 3.7: several distances": dict(study="sweep", xs="0.2, 0.3, 0.4, 0.5, 0.6, 0.7", B="0",
                                          beta="0.9:1.65:0.002", direction="forward", free=True),
    "Figure 4.2: step xs 0.8 -> 0.7 at beta = 1": dict(study="step", xs="0.8", B="0", beta_step="1.0", dxs="-0.1"),
    "Figure 4.3: sensitivity vs xs at beta = 1": dict(study="sensitivity", xs="0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0",
                                                     B="0, 5, 10, 20", beta="1.0", dxs="-0.1"),
    "Figure 4.4: forward sweeps vs B at xs = 0.5": dict(study="sweep", xs="0.5", B="0, 2, 5, 10",
                                                       beta="0.9:1.8:0.002", direction="forward", free=False),
    "Figure 4.5: single vs bi-harmonic (B = 2)": dict(study="sweep", xs="0.3, 0.5, 0.7", B="0, 2",
                                                     beta="0.9:1.6:0.002", direction="both", free=False),
    "Branches and folds at xs = 0.5 (B = 0, 2)": dict(study="branches", xs="0.5", B="0, 2",
                                                      beta="0.9:1.8:0.01"),
    "Figure 4.6: step, single beta = 1.2": dict(study="step", xs="0.5", B="0", beta_step="1.2", dxs="-0.0375"),
    "Figure 4.6: step, bi-harmonic B = 10, beta = 1.5": dict(study="step", xs="0.5", B="10", beta_step="1.5",
                                                            dxs="-0.0375"),
    "Figure 4.7: peak sensitivity vs xs": dict(study="peak", xs="0.3, 0.4, 0.5, 0.6, 0.7", B="0, 2, 5, 10",
                                             dxs="-0.0375"),
}

#: The preset the screenshot mode runs.
DEMO_PRESET = "Figure 3.7: several distances"
#: Sweep directions: the study's own three, plus forward and reverse each from rest.
DIRECTIONS = ("forward", "reverse", "both", "forward + reverse")


#: Line styles of the curves (``Curve.style["style"]``, plain data from the compute side).
LINE_STYLES = {"solid": Qt.SolidLine, "dash": Qt.DashLine, "dot": Qt.DotLine}


def run_study(spec: StudySpec, ctx, on_started=None) -> list[Curve]:
    """Run the study on a worker (``ctx`` is a ``JobContext``): it computes in a child
    process (``studies_run.run_in_process``) whose progress and partial curves arrive in
    ``ctx.report`` / ``ctx.publish``; the job's cancel ends it."""
    return studies_run.run_in_process(spec, ctx.report, ctx.publish, ctx.cancel_event, name=spec.study,
                                      on_started=on_started)


def write_curves_csv(path: str | Path, curves: list[Curve], overwrite: bool = False) -> Path:
    """One row per point: curve label, x name, x, y name, y. Written atomically; an
    existing file only with ``overwrite`` (OutputError otherwise)."""
    def fill(fh) -> None:
        w = csv.writer(fh)
        w.writerow(["curve", "x_name", "x", "y_name", "y"])
        for c in curves:
            for x, y in zip(np.asarray(c.x, float), np.asarray(c.y, float)):
                w.writerow([c.label, c.x_name, f"{x:.10g}", c.y_name, f"{y:.10g}"])

    return write_atomic(path, fill, mode="w", encoding="utf-8", newline="", overwrite=overwrite)


class StudiesPanel(Panel):
    """Run simulation studies and overlay their curves."""

    title = "Simulation studies"

    def __init__(self, session, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.curves: list[Curve] = []
        self._live: list[Curve] = []
        self._overlay_base: list[Curve] = []
        self.job = None
        #: Process id of the running (or last) study's child process.
        self.study_pid: int | None = None

        self.preset = QComboBox(self)
        self.preset.setObjectName("study_preset")
        self.preset.addItem("(choose a thesis figure)")
        self.preset.addItems(list(PRESETS))
        self.preset.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
        self.preset.setMinimumContentsLength(16)
        self.preset.activated.connect(self._apply_preset)
        self.study = QComboBox(self)
        self.study.setObjectName("study_kind")
        for key, label in STUDIES.items():
            self.study.addItem(label, key)
        self.direction = QComboBox(self)
        self.direction.setObjectName("study_direction")
        self.direction.addItems(list(DIRECTIONS))
        self.direction.setToolTip("both: forward then reverse carrying the state; forward + reverse: "
                                  "two sweeps, each from rest")
        self.free = QCheckBox("overlay the free response", self)
        self.free.setChecked(True)
        self.overlay = QCheckBox("keep earlier curves", self)

        # The entries from their descriptions (``studies_run.StudyEntries``): defaults,
        # units and tooltips in one place.
        self.fields = {d.name: number_field_from(d) for d in STUDY_FIELDS.values()}
        self.f_q, self.f_a0, self.f_xs, self.f_b, self.f_beta, self.f_beta_step, self.f_dxs = (
            self.fields[k] for k in ("q", "free_amplitude_nm", "xs", "B", "beta", "beta_step", "dxs"))

        def row(key: str):
            return (STUDY_FIELDS[key].label, self.fields[key])

        box = form_group("Study", [
            ("Preset", self.preset), ("Study", self.study), row("q"), row("free_amplitude_nm"), row("xs"),
            row("B"), row("beta"), ("Direction", self.direction), row("beta_step"),
            row("dxs"), ("", self.free), ("", self.overlay)], self)
        self.form_layout = box.layout()
        self.form_error = error_label(self)

        self.run_button = make_button("&Run study", self, self.start, "study_run")
        self.png_button = make_button("Export &PNG...", self, lambda: self._export_dialog("png"))
        self.csv_button = make_button("E&xport CSV...", self, lambda: self._export_dialog("csv"))
        self.clear_button = make_button("C&lear", self, self.clear)
        self.progress = ProgressBox(self)

        self.form = ValidatedForm(
            self.fields, validate_spec, guarded=[self.run_button], form_error=self.form_error,
            aliases={"beta_start": "beta", "beta_stop": "beta", "free_amplitude_nm": "free_amplitude_nm"},
            extra=lambda: {"study": self.study.currentData(), "direction": self.direction.currentText(),
                           "free": self.free.isChecked()}, parent=self)
        self.study.currentIndexChanged.connect(self._on_study_changed)
        self.direction.currentIndexChanged.connect(self.form.schedule)

        controls = column(self, box, self.form_error, hbox(self.run_button, self.clear_button),
                          hbox(self.png_button, self.csv_button))

        self.plot = plots.make_plot(self, si_prefix=False)  # normalized numbers, no "x0.001"
        self.plot.setObjectName("study_plot")
        self.legend = plots.add_side_legend(self.plot)  # many curves fill the view: keep it beside
        self.legend.setVisible(False)
        #: The plotted items: (look key, item, data shown), in the order of ``self.curves``.
        self._items: list[tuple] = []
        self._labels: tuple[str, str] | None = None
        self.table = make_table(self, ["curve", "result"])
        self.right_splitter = vsplit(self, self.plot, self.table)
        self.right_splitter.setStretchFactor(0, 4)
        self.right_splitter.setStretchFactor(1, 1)
        self.splitter = panel_layout(self, (controls,), self.right_splitter, [340, 900], below=(self.progress,))
        self._on_study_changed()

    def first_show(self) -> None:
        # Most of the height to the plot (size hints would favour the table).
        if "right_splitter" not in self.restored_keys:
            self.share_splitter(self.right_splitter, (0.78, 0.22))

    # -- persistence --
    def persistent(self):
        return {"study": self.study, "direction": self.direction, "free": self.free, "overlay": self.overlay,
                "splitter": self.splitter, "right_splitter": self.right_splitter, **self.fields}

    def restore_state(self, settings) -> None:
        super().restore_state(settings)
        self._on_study_changed()

    # -- form --
    def _on_study_changed(self, *_args) -> None:
        study = self.study.currentData()
        visible = {
            "sweep": {"beta", "direction", "free"},
            "branches": {"beta"},
            "sensitivity": {"beta", "dxs"},
            "step": {"beta_step", "dxs"},
            "peak": {"dxs"},
        }[study]
        for key, w in (("beta", self.f_beta), ("direction", self.direction), ("free", self.free),
                       ("beta_step", self.f_beta_step), ("dxs", self.f_dxs)):
            self.form_layout.setRowVisible(w, key in visible)
        self.form.revalidate()

    @Slot(int)
    def _apply_preset(self, index: int) -> None:
        name = self.preset.itemText(index)
        preset = PRESETS.get(name)
        if preset is None:
            return
        self.apply_preset(name)

    def apply_preset(self, name: str) -> None:
        """Fill the entries from a thesis-figure preset (does not start it)."""
        p = PRESETS[name]
        self.preset.setCurrentText(name)
        self.study.setCurrentIndex(self.study.findData(p["study"]))
        for key in ("xs", "B", "beta", "beta_step", "dxs"):
            if key in p:
                self.fields[key].set_text(str(p[key]))
        if "direction" in p:
            self.direction.setCurrentText(p["direction"])
        self.free.setChecked(bool(p.get("free", False)))
        self.form.revalidate()

    # -- running --
    @Slot()
    def start(self) -> None:
        spec = self.form.revalidate()
        if spec is None or (self.job is not None and self.job.is_running()):
            return
        self._overlay_base = list(self.curves) if self.overlay.isChecked() else []
        self.curves = list(self._overlay_base)
        self._redraw()
        self.run_button.setEnabled(False)
        log.info("study %s: xs=%s B=%s", spec.study, spec.xs_values, spec.B_values)
        self.study_pid = None
        self.job = self.session.runner.submit(lambda ctx: run_study(spec, ctx, self._set_pid), f"study {spec.study}")
        self.progress.bind(self.job)
        self.job.partial.connect(self._on_partial)
        self.job.succeeded.connect(self._on_done)
        self.job.failed.connect(self._on_failed)
        self.job.done.connect(lambda: self.form.revalidate())

    def _set_pid(self, pid: int) -> None:
        self.study_pid = pid  # worker thread: a plain attribute, read by tests and logs
        log.info("study process %d started", pid)

    @Slot(object)
    def _on_partial(self, curves) -> None:
        self.curves = self._overlay_base + list(curves)
        self._redraw()

    @Slot(object)
    def _on_done(self, curves) -> None:
        self.curves = self._overlay_base + list(curves)
        self._redraw()
        self.status_message.emit(f"study done: {len(curves)} curves")

    @Slot(object)
    def _on_failed(self, exc) -> None:
        if isinstance(exc, InputError):
            self.form.mark_error(exc)
        self.status_message.emit(f"study failed: {exc}")

    @Slot()
    def clear(self) -> None:
        self.curves = []
        self._overlay_base = []
        self._redraw()

    @staticmethod
    def _curve_key(c) -> tuple:
        """What an item's look depends on: an item whose key is unchanged only gets new data."""
        return (c.label, bool(c.style.get("points_only")), c.style.get("symbol", "o"),
                c.style.get("style", "solid"), len(c.x) <= 30)

    def _redraw(self) -> None:
        """Show ``self.curves``: only what changed is redrawn (a partial result every
        refresh of a running study must not rebuild every item, legend entry and axis
        label on the GUI thread)."""
        keys = [self._curve_key(c) for c in self.curves]
        keep = 0
        while keep < min(len(keys), len(self._items)) and self._items[keep][0] == keys[keep]:
            keep += 1
        for _key, item, _data in self._items[keep:]:
            self.plot.removeItem(item)  # and its legend entry
        del self._items[keep:]
        for i, c in enumerate(self.curves):
            x, y = np.asarray(c.x, float), np.asarray(c.y, float)
            if i < keep:
                _key, item, (x0, y0) = self._items[i]
                if not (x.shape == x0.shape and np.array_equal(x, x0) and np.array_equal(y, y0, equal_nan=True)):
                    item.setData(x, y)
                    self._items[i] = (_key, item, (x, y))
                continue
            pen = plots.pen(i, 2, LINE_STYLES[c.style.get("style", "solid")])
            if c.style.get("points_only"):  # folds, period doublings: markers only
                item = self.plot.plot(x, y, pen=None, name=c.label, symbol=c.style.get("symbol", "o"), symbolSize=10,
                                      symbolBrush=pen.color())
            else:
                symbol = "o" if len(c.x) <= 30 else None
                item = self.plot.plot(x, y, pen=pen, name=c.label, symbol=symbol, symbolSize=5,
                                      symbolBrush=pen.color())
            self._items.append((keys[i], item, (x, y)))
        if self.legend.isVisible() != bool(self.curves):
            self.legend.setVisible(bool(self.curves))
        if self.curves:
            labels = (self.curves[-1].x_name, self.curves[-1].y_name)
            if labels != self._labels:  # an axis relabel re-lays out the plot
                self._labels = labels
                self.plot.setLabel("bottom", labels[0])
                self.plot.setLabel("left", labels[1])
        if self.table.rowCount() != len(self.curves):
            self.table.setRowCount(len(self.curves))
        changed = False
        for row, c in enumerate(self.curves):
            for col, text in ((0, c.label), (1, c.summary)):
                cell = self.table.item(row, col)
                if cell is None or cell.text() != text:
                    self.table.setItem(row, col, QTableWidgetItem(text))
                    changed = True
        if changed:
            self.table.resizeColumnToContents(0)

    def start_live(self, demo: bool = False) -> None:
        """Screenshot mode: show a thesis figure (Fig. 3.7 takes about a second)."""
        if demo and not self.curves:
            self.apply_preset(DEMO_PRESET)
            self.start()

    # -- export --
    def export_png(self, path: str | Path, overwrite: bool = False) -> Path:
        """The plot as a 1200 px wide PNG (atomic; an existing file only with ``overwrite``)."""
        from pyqtgraph.exporters import ImageExporter

        path = check_new_file(path, "path", overwrite)
        exporter = ImageExporter(self.plot.plotItem)
        exporter.parameters()["width"] = 1200
        return save_png(exporter.export(toBytes=True), path, overwrite=overwrite)

    def export_csv(self, path: str | Path, overwrite: bool = False) -> Path:
        """The curves as CSV (``write_curves_csv``)."""
        return write_curves_csv(path, self.curves, overwrite)

    def _export_dialog(self, kind: str) -> None:
        if not self.curves:
            self.status_message.emit("nothing to export yet: run a study first")
            return
        filt = "PNG image (*.png)" if kind == "png" else "CSV table (*.csv)"
        path, _ = QFileDialog.getSaveFileName(self, f"Export {kind.upper()}", f"study.{kind}", filt)
        if path:
            try:  # the dialog has asked before replacing an existing file
                out = self.export_png(path, True) if kind == "png" else self.export_csv(path, True)
            except InputError as exc:
                self.status_message.emit(f"not exported: {exc}")
                return
            self.status_message.emit(f"exported {out}")
