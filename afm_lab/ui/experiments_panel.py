"""Experiments panel: tune, calibrate, approach, frequency response and the
step-sensitivity series from ``afm_lab.experiments``.

The entry form of each procedure is generated from its parameter dataclass's
descriptions (``afm_lab.config.params``: label, unit, tooltip, default, kind and limits,
the same the CLI options are generated from), so the GUI repeats none of them; the
procedure's own ``validate`` checks the entries against the rig before Start is enabled
(as they are typed, and at once on Enter, which never starts anything). A run goes on a
worker: progress with time remaining, cancel, live plots of the result as it grows (the
approach also in a second view around contact), a summary and a results table with labels
and units (``experiments.result_text``), and the run file the procedure writes. After an approach the Z loop it
hands over to becomes the session's loop (Z panel, frequency response, series).
``Procedure.run`` holds the procedure's instruments for the run (borrowing a running Z
loop); when another job holds one, the start is refused before anything is sent and the
error line names the holder ("the drive sweep holds the generator").
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from PySide6.QtCore import Qt, QTimer, Slot
from PySide6.QtWidgets import (QCheckBox, QComboBox, QFormLayout, QGroupBox, QLabel, QSplitter, QStackedWidget,
                               QTableWidgetItem, QVBoxLayout, QWidget)

from afm_lab.config.params import Param, describe
from afm_lab.errors import InputError, InstrumentBusy
from afm_lab.experiments.approach import (ENGAGING_KINDS, Approach, ApproachParams, contact_points, contact_range_nm,
                                          sample_travel_nm)
from afm_lab.experiments.base import Progress
from afm_lab.experiments.calibrate import Calibrate, CalibrateParams
from afm_lab.experiments.freqresp import FreqResp, FreqRespParams
from afm_lab.experiments.result_text import result_rows, result_summary
from afm_lab.experiments.series import Series, SeriesParams
from afm_lab.experiments.tune import Tune, TuneParams, oscillator_amplitude
from afm_lab.ui import plots
from afm_lab.ui.fields import NumberField, ValidatedForm
from afm_lab.ui.widgets import (ColumnScroll, Panel, ProgressBox, column, error_label, format_duration, hbox,
                                make_button, make_table, panel_layout, vsplit)
from afm_lab.ui.workers import REFRESH_HZ

log = logging.getLogger("afm_lab.ui.experiments")

#: Share of the view around contact, at its bottom, kept free of points for its key.
ZOOM_KEY_ROOM = 0.3
#: Share of the plots' width the view around contact gets when shown with less than
#: ``ZOOM_MIN_SHARE`` of it.
ZOOM_SHARE = 0.45
ZOOM_MIN_SHARE = 0.25
#: Milliseconds between refreshes of the time left while a procedure runs (it counts
#: down between reports, so a long step never shows a frozen number).
ETA_REFRESH_MS = 500


def eta_text(elapsed_s: float, remaining_s: float | None) -> str:
    """The time line under a running procedure: elapsed, and the time left or
    "estimating" when the procedure's estimate has run out (or none was made yet)."""
    left = "estimating" if remaining_s is None else f"{format_duration(remaining_s)} left"
    return f"{format_duration(elapsed_s)} elapsed, {left}"

#: (label, x, y, style); style: "style" (pen), "symbol", "line" (False: points only),
#: "key" (False: not in the legend).
PlotSeries = list[tuple[str, np.ndarray, np.ndarray, dict]]
#: The second view of a procedure (the approach around contact): its series and x range.
ZoomView = tuple[PlotSeries, tuple[float, float] | None]


@dataclass(frozen=True)
class ExperimentSpec:
    """A procedure, its parameter dataclass and how its (partial) result is plotted."""

    key: str
    title: str
    procedure: type
    params: type
    x_label: str
    y_label: str
    live: Callable[[Any], PlotSeries]
    needs_loop: bool = False
    zoom: Callable[[Any], ZoomView] | None = None
    zoom_title: str = ""


def _arr(values) -> np.ndarray:
    return np.array(list(values), dtype=float)


def _tune_live(res) -> PlotSeries:
    f, a = _arr(res.freqs_hz), _arr(res.amplitudes_v)
    out: PlotSeries = [("measured", f, a, {"symbol": "o", "line": False})]  # coarse, then fine points
    if math.isfinite(res.f0_hz) and f.size:
        ff = np.linspace(f.min(), f.max(), 400)
        out.append((f"fit f0={res.f0_hz / 1e3:.3f} kHz, Q={res.q:.1f}", ff,
                    oscillator_amplitude(ff, res.f0_hz, res.q, res.peak_amplitude_v), {}))
    return out


def _calibrate_live(res) -> PlotSeries:
    out: PlotSeries = [("approach", _arr(res.z_approach_nm), _arr(res.amplitude_approach_v), {"symbol": "o"})]
    if res.z_retract_nm:
        out.append(("retract", _arr(res.z_retract_nm), _arr(res.amplitude_retract_v), {"symbol": "t"}))
    return out


def _approach_series(res, part: slice | None = None) -> PlotSeries:
    # x: sample travel towards the tip (approach.sample_travel_nm). Points of the fine
    # steps and the loop in a second colour.
    x = sample_travel_nm(res)
    n = min(x.size, len(res.trace_amplitude_v), len(res.trace_kind))
    x, a = x[:n], _arr(res.trace_amplitude_v[:n])
    engaging = np.array([k in ENGAGING_KINDS for k in list(res.trace_kind[:n])], dtype=bool)
    if part is not None:
        x, a, engaging = x[part], a[part], engaging[part]
    out: PlotSeries = [("free / coarse approach", x[~engaging], a[~engaging], {"symbol": "o", "line": False})]
    if engaging.any():
        out.append(("fine steps and Z loop", x[engaging], a[engaging], {"symbol": "o", "line": False}))
    return out


def _approach_live(res) -> PlotSeries:
    return _approach_series(res)


def _approach_zoom(res) -> ZoomView:
    """The points around contact (``approach.contact_points``), the setpoint amplitude
    across them (dashed, once the free amplitude is known) and their x range."""
    series, x_range = _approach_series(res, contact_points(res)), contact_range_nm(res)
    sp = float(res.setpoint_amplitude_v)
    if x_range is not None and math.isfinite(sp):
        series.append(("setpoint", np.array(x_range), np.array([sp, sp]), {"style": Qt.DashLine, "key": False}))
    return series, x_range


def _freqresp_live(res) -> PlotSeries:
    out: PlotSeries = []
    for c in list(res.curves):
        for leg, style in (("up", Qt.SolidLine), ("down", Qt.DashLine)):
            idx = [i for i, g in enumerate(list(c.leg)) if g == leg]
            if idx:
                f, a = _arr(c.freq_hz), _arr(c.amplitude_v)
                n = min(f.size, a.size)
                keep = [i for i in idx if i < n]
                out.append((f"{c.label} {leg}", f[keep], a[keep], {"style": style, "symbol": "o"}))
    return out


def _series_live(res) -> PlotSeries:
    groups: dict[float, list] = {}
    for r in list(res.rows):
        groups.setdefault(r.b_over_q, []).append((r.iteration, r.change_v))
    return [(f"B/Q={bq:g}", _arr(i for i, _ in rows), _arr(c for _, c in rows), {"symbol": "o"})
            for bq, rows in groups.items()]


#: Results that feed the entries of the next procedures: result field -> parameter names.
CARRY_OVER = {
    "tune": {"f0_hz": ("freq_hz", "reference_hz", "nominal_hz"), "drive_v": ("drive_v",), "q": ("q",)},
    "calibrate": {"conversion_nm_per_v": ("photodiode_nm_per_v",)},
    "approach": {"free_amplitude_v": ("free_amplitude_v",)},
}
#: Tune results for the Drive panel's entries.
DRIVE_VALUES = {"f0_hz": ("freq_hz", "resonance_hz"), "q": ("Q",), "drive_v": ("drive_v",),
                "drive_gain_nm_per_v": ("drive_gain_nm_per_v",)}


EXPERIMENTS = (
    ExperimentSpec("tune", "Tune (resonance, Q, drive)", Tune, TuneParams,
                   "drive frequency (Hz)", "amplitude (V)", _tune_live),
    ExperimentSpec("calibrate", "Calibrate (force curve, nm/V)", Calibrate, CalibrateParams,
                   "Z extension (nm)", "amplitude (V)", _calibrate_live),
    ExperimentSpec("approach", "Approach (engage, hand over to the Z loop)", Approach, ApproachParams,
                   "sample travel: coarse + Z (nm)", "amplitude (V)", _approach_live,
                   zoom=_approach_zoom, zoom_title="around contact"),
    ExperimentSpec("freqresp", "Frequency response", FreqResp, FreqRespParams,
                   "drive frequency (Hz)", "first-harmonic amplitude (V)", _freqresp_live),
    ExperimentSpec("series", "Step-sensitivity series (B/Q groups)", Series, SeriesParams,
                   "repeat", "amplitude change (V)", _series_live, needs_loop=True),
)


# ----------------------------------------------------------------------------- forms
class ParamsForm(QWidget):
    """Entry fields for one parameter dataclass, generated from its descriptions
    (``afm_lab.config.params``): the label, the unit beside the entry, the tooltip
    (``Param.help_text``, the CLI's ``--help`` line), the default and, on every
    validation, the kind and limits. Booleans are check boxes."""

    def __init__(self, params_cls, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.params_cls = params_cls
        self.fields: dict[str, NumberField] = {}
        self.checks: dict[str, QCheckBox] = {}
        self.descriptions: dict[str, Param] = {d.name: d for d in describe(params_cls)}
        layout = QFormLayout(self)
        layout.setFieldGrowthPolicy(QFormLayout.AllNonFixedFieldsGrow)
        for d in self.descriptions.values():
            label = QLabel(d.label, self)
            label.setToolTip(d.help_text())
            if d.kind == "bool":
                box = QCheckBox(self)
                box.setChecked(bool(d.default))
                box.setObjectName(f"param_{d.name}")
                box.setToolTip(d.help_text())
                self.checks[d.name] = box
                layout.addRow(label, box)
                continue
            field = NumberField(d.name, d.format(d.default), d.unit, d.help_text(), kind="text", step=d.step,
                                minimum=d.min, maximum=d.max, min_inclusive=d.min_inclusive,
                                max_inclusive=d.max_inclusive, on_grid=d.on_grid, nudge=d.kind in ("float", "int"))
            self.fields[d.name] = field
            layout.addRow(label, field)

    def values(self, v: dict) -> Any:
        """Build the parameter dataclass from the entries' text, each parsed and checked
        against its description; InputError names the field."""
        kwargs: dict[str, Any] = {}
        for name, d in self.descriptions.items():
            if d.kind == "bool":
                kwargs[name] = self.checks[name].isChecked()
            else:
                kwargs[name] = d.parse(v[name])
        return self.params_cls(**kwargs)

    def set_value(self, name: str, value: Any) -> None:
        if name in self.fields:
            self.fields[name].set_text(self.descriptions[name].format(value))
        elif name in self.checks:
            self.checks[name].setChecked(bool(value))


class ExperimentsPanel(Panel):
    """Run the headless procedures with progress, cancel, live plots and run files."""

    title = "Experiments"

    def __init__(self, session, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.job = None
        self._refusal = ""  # the last start refused by ownership (shown in the error line)
        self.procedure = None
        self.result = None
        self.specs = {s.key: s for s in EXPERIMENTS}
        self.param_forms: dict[str, ParamsForm] = {}
        self.validators: dict[str, ValidatedForm] = {}

        self.choice = QComboBox(self)
        self.choice.setObjectName("experiment_choice")
        self.choice.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
        self.choice.setMinimumContentsLength(14)
        self.stack = QStackedWidget(self)
        # Alt+T (S is the safety bar's STOP); Enter in an entry only validates.
        self.start_button = make_button("S&tart", self, self.start, "experiment_start")
        self.form_error = error_label(self)
        self.progress = ProgressBox(self)
        self.progress.cancel_button.setText("&Cancel")
        self._run_progress: Progress | None = None  # the running procedure's (set by its worker)
        self._eta_timer = QTimer(self)
        self._eta_timer.setInterval(ETA_REFRESH_MS)
        self._eta_timer.timeout.connect(self._show_eta)
        self.run_label = QLabel("", self)
        self.run_label.setObjectName("experiment_run_file")
        self.run_label.setWordWrap(True)
        self.run_label.setTextInteractionFlags(Qt.TextSelectableByMouse)

        for spec in EXPERIMENTS:
            form = ParamsForm(spec.params, self)
            self.stack.addWidget(ColumnScroll(form, self))
            self.choice.addItem(spec.title, spec.key)
            self.param_forms[spec.key] = form
            validator = ValidatedForm(form.fields, lambda v, k=spec.key: self._validate(k, v),
                                      guarded=[self.start_button], form_error=self.form_error, parent=self)
            for box in form.checks.values():
                box.toggled.connect(validator.schedule)
            for entry in form.fields.values():
                entry.edit.returnPressed.connect(validator.revalidate)  # marks errors now; starts nothing
            self.validators[spec.key] = validator
        self.choice.currentIndexChanged.connect(self._on_choice)

        box = QGroupBox("Parameters", self)
        bl = QVBoxLayout(box)
        bl.setContentsMargins(4, 4, 4, 4)
        bl.addWidget(self.stack)
        left = column(self, self.choice, (box, 1), self.form_error, hbox(self.start_button), self.run_label,
                      stretch=False)
        left.setMinimumWidth(300)

        self.plot = plots.make_plot(self, si_prefix=False)  # the procedures' own units
        self.plot.setObjectName("experiment_plot")
        self.legend = plots.add_side_legend(self.plot)  # curves of a sweep fill the view
        self.legend.setVisible(False)
        # The approach's engage points sit at the end of microns of travel: a second view
        # ranged to them keeps the contact readable (the full view stays beside it).
        self.zoom_plot = plots.make_plot(self, si_prefix=False)
        self.zoom_plot.setObjectName("experiment_zoom_plot")
        # The key goes in the zoom's lower left, below every point and the setpoint line
        # (``ZOOM_KEY_ROOM`` of the view is kept free for it), so the full view needs no
        # side legend taking its width.
        self.zoom_legend = plots.add_legend(self.zoom_plot, "bottom left")
        self.plot_splitter = QSplitter(Qt.Horizontal, self)
        self.plot_splitter.addWidget(self.plot)
        self.plot_splitter.addWidget(self.zoom_plot)
        self.plot_splitter.setStretchFactor(0, 3)
        self.plot_splitter.setStretchFactor(1, 2)
        self.summary = QLabel("", self)
        self.summary.setObjectName("experiment_summary")
        self.summary.setWordWrap(True)
        self.summary.setTextInteractionFlags(Qt.TextSelectableByMouse)
        self.table = make_table(self, ["result", "value"], "experiment_results")
        results = column(self, self.summary, (self.table, 1), stretch=False)
        self.right_splitter = vsplit(self, self.plot_splitter, results)
        self.splitter = panel_layout(self, (left,), self.right_splitter, [360, 900], below=(self.progress,),
                                     scroll=False)

        session.rig_changed.connect(self._revalidate)
        session.zloop_changed.connect(self._revalidate)
        self._on_choice()

    # -- persistence --
    def persistent(self):
        out: dict[str, QWidget] = {"experiment": self.choice, "splitter": self.splitter,
                                   "right_splitter": self.right_splitter, "plot_splitter": self.plot_splitter}
        for key, form in self.param_forms.items():
            out.update({f"{key}.{n}": w for n, w in form.fields.items()})
            out.update({f"{key}.{n}": w for n, w in form.checks.items()})
        return out

    def restore_state(self, settings) -> None:
        super().restore_state(settings)
        self._on_choice()

    def first_show(self) -> None:
        if "right_splitter" not in self.restored_keys:
            self.share_splitter(self.right_splitter, (0.6, 0.4))  # the summary and a few rows in view
        self._share_zoom()

    def _share_zoom(self) -> None:
        """Give the view around contact a readable share of the plots' width when it is
        shown with less (a hidden widget's share is 0)."""
        sizes = self.plot_splitter.sizes()
        if self.zoom_plot.isVisibleTo(self) and sum(sizes) > 0 and sizes[1] < ZOOM_MIN_SHARE * sum(sizes):
            self.share_splitter(self.plot_splitter, (1 - ZOOM_SHARE, ZOOM_SHARE))

    # -- choice and validation --
    @property
    def key(self) -> str:
        return self.choice.currentData()

    def _on_choice(self, *_args) -> None:
        idx = self.choice.currentIndex()
        if idx >= 0:
            self.stack.setCurrentIndex(idx)
        spec = self.specs.get(self.key)
        if spec is not None:
            self.plot.setLabel("bottom", spec.x_label)
            self.plot.setLabel("left", spec.y_label)
            self.zoom_plot.setVisible(spec.zoom is not None)
            if spec.zoom is not None:
                self.zoom_plot.setTitle(spec.zoom_title)
                self.zoom_plot.setLabel("bottom", "sample travel (nm)")
                self.zoom_plot.setLabel("left", spec.y_label)
                self._share_zoom()
        self._revalidate()

    def _revalidate(self) -> None:
        v = self.validators.get(self.key)
        if v is not None:
            running = self.job is not None and self.job.is_running()
            v.set_allowed(self.session.connected and not running)
            v.revalidate()

    def _validate(self, key: str, values: dict):
        params = self.param_forms[key].values(values)
        if not self.session.connected:
            raise InputError("instruments", None, "connected instruments (see the status bar)")
        spec = self.specs[key]
        if spec.needs_loop and self.session.zloop is None:
            raise InputError("zloop", None, "a Z loop holding the amplitude: run the approach (or start the loop)")
        proc = spec.procedure(params)
        proc.validate(self.session.rig)
        return proc

    def set_params(self, key: str, **values) -> None:
        """Fill entries of one procedure (tests, and results carried over)."""
        form = self.param_forms[key]
        for name, value in values.items():
            form.set_value(name, value)
        self.validators[key].revalidate()

    # -- running --
    def run(self, key: str, **params):
        """Choose procedure ``key``, fill ``params`` into its entries and start it (the
        Start button's path). Returns the ``Job`` or None (entries refused, or busy)."""
        self.choice.setCurrentIndex(self.choice.findData(key))
        if params:
            self.set_params(key, **params)
        return self.start()

    @Slot()
    def start(self):
        """Start the chosen procedure on a worker; returns the ``Job`` (None when the
        entries are invalid or a procedure is running)."""
        key = self.key
        validator = self.validators[key]
        proc = validator.revalidate()
        if proc is None or (self.job is not None and self.job.is_running()):
            return None
        spec = self.specs[key]
        rig = self.session.rig
        run_path = self.session.new_run_path(key)
        zloop = self.session.zloop
        self.procedure = proc
        self.result = None
        self._clear_plot()
        self.table.setRowCount(0)
        self.summary.clear()
        self.run_label.setText(f"writing {run_path}")
        views = self._views

        def work(ctx):
            published = [-1e9]

            def progress(fraction, status=""):
                ctx.report(fraction, status)
                # Procedures report every probe; the plots refresh at REFRESH_HZ at most,
                # so building their data more often is wasted work.
                now = time.perf_counter()
                if now - published[0] < 1.0 / REFRESH_HZ and fraction < 1.0:
                    return
                published[0] = now
                try:
                    ctx.publish(views(spec, proc.partial_result()))
                except Exception:  # noqa: BLE001 - a live view must never stop a procedure
                    pass

            prog = self._run_progress = Progress(progress)
            return proc.run(rig, progress=prog, cancel=ctx.cancel_event, run_path=run_path, zloop=zloop)

        log.info("experiment %s started, run file %s", key, run_path)
        self._refusal = ""
        self.job = self.session.runner.submit(work, f"experiment {key}")
        self.job.makes_safe_itself = True  # Procedure.run leaves the rig safe when it fails
        self._run_progress = None
        self.progress.bind(self.job)
        # After bind: this slot runs after the box's own, so its time line is the one shown.
        self.job.progress.connect(self._show_eta)
        self.job.done.connect(self._eta_timer.stop)
        self._eta_timer.start()
        self.job.partial.connect(self._draw)
        self.job.succeeded.connect(lambda res, k=key: self._finished(k, res))
        self.job.failed.connect(self._failed)
        self.job.done.connect(self._revalidate)
        self.job.done.connect(self._show_refusal)  # after _revalidate, which clears the error line
        self._revalidate()
        return self.job

    def _show_eta(self, *_args) -> None:
        """Elapsed and time left of the running procedure (its own estimate, counting
        down between reports; ``Progress.remaining_s``)."""
        job, prog = self.job, self._run_progress
        if job is None or not job.is_running() or prog is None:
            return
        self.progress.eta.setText(eta_text(job.elapsed_s(), prog.remaining_s()))

    def _finished(self, key: str, res) -> None:
        self.result = res
        spec = self.specs[key]
        try:
            self._draw(self._views(spec, res))
        except Exception as exc:  # noqa: BLE001
            log.warning("could not plot the %s result: %s", key, exc)
        summary = res.summary() if hasattr(res, "summary") else res.to_dict()
        self._fill_table(key, summary)
        self.summary.setText("\n".join(result_summary(key, res)))
        self.run_label.setText(f"run file: {res.run_path}" if res.run_path else "no run file")
        loop = getattr(res, "zloop", None)
        if loop is not None:
            self.session.set_zloop(loop)  # the approach's loop now holds the amplitude
        drive = getattr(self.procedure, "drive", None)
        if drive is not None:
            self.session.drive_changed.emit(drive, key)
        if res.status == "completed":
            self._carry_over(key, res)
        self.status_message.emit(f"{key}: {res.status}" + (f" ({res.message})" if res.message else ""))
        if res.status != "completed":
            self.progress.status.setText(f"{res.status}: {res.message}")

    def _carry_over(self, key: str, res) -> None:
        """Measured values become the entries of the procedures that need them."""
        updates: dict[str, float] = {}
        for field_name, targets in CARRY_OVER.get(key, {}).items():
            value = getattr(res, field_name, None)
            if isinstance(value, (int, float)) and math.isfinite(value):
                for t in targets:
                    updates[t] = float(f"{float(value):.7g}")  # measured values: 7 digits are plenty
        for other, form in self.param_forms.items():
            changed = {n: v for n, v in updates.items() if n in form.fields}
            if changed:
                self.set_params(other, **changed)
        drive_values = {}
        if key == "tune":
            for f, targets in DRIVE_VALUES.items():
                value = getattr(res, f, None)
                if isinstance(value, float) and math.isfinite(value):
                    drive_values.update({t: value for t in targets})
        if drive_values:
            self.session.lab_values_changed.emit(drive_values)
        if updates:
            log.info("%s results carried over: %s", key, {k: f"{v:.6g}" for k, v in updates.items()})

    def _failed(self, exc) -> None:
        if isinstance(exc, InstrumentBusy):
            # Refused before anything was sent (Procedure.run takes its resources first):
            # one line naming the holder; the job holding them goes on.
            self._refusal = str(exc)
            self.run_label.setText("not started (no run file)")
            self.status_message.emit(str(exc))
            return
        if isinstance(exc, InputError):
            self.validators[self.key].mark_error(exc)
        self.run_label.setText(f"failed: {exc}")
        self.status_message.emit(f"experiment failed: {exc}")

    def _show_refusal(self) -> None:
        if self._refusal:
            self.form_error.setText(self._refusal)
            self.form_error.show()
            self._refusal = ""

    def _clear_plot(self) -> None:
        self.plot.clear()
        self.zoom_plot.clear()
        self.legend.clear()
        self.legend.setVisible(False)
        self.zoom_legend.clear()

    @staticmethod
    def _views(spec: ExperimentSpec, res) -> tuple[PlotSeries, ZoomView | None]:
        """The main view's series and the second view's (None without one) of ``res``;
        built on the worker while the procedure runs."""
        return spec.live(res), (spec.zoom(res) if spec.zoom is not None else None)

    @staticmethod
    def _plot_series(plot, series: PlotSeries, named: bool = True) -> None:
        for i, (label, x, y, style) in enumerate(series):
            n = min(len(x), len(y))
            if n == 0:
                continue
            x, y = np.asarray(x[:n], float), np.asarray(y[:n], float)
            if n > plots.CURVE_POINTS:  # a long approach: evenly spaced points, the last kept
                keep = np.unique(np.linspace(0, n - 1, plots.CURVE_POINTS).astype(int))
                x, y = x[keep], y[keep]
            pen = plots.pen(i, 2, style.get("style", Qt.SolidLine))
            plot.plot(x, y, pen=pen if style.get("line", True) else None, name=label if named and style.get("key", True) else None,
                      symbol=style.get("symbol"),
                      symbolSize=6, symbolBrush=pen.color(), symbolPen=None)

    @Slot(object)
    def _draw(self, views) -> None:
        series, zoom = views
        self._clear_plot()
        self._plot_series(self.plot, series, named=zoom is None)  # with a zoom, its legend says it
        self.legend.setVisible(len(self.legend.items) > 1)  # one curve: the axis labels say it all
        if zoom is not None:
            zoom_series, x_range = zoom
            self._plot_series(self.zoom_plot, zoom_series)
            if x_range is not None:
                self.zoom_plot.setXRange(*x_range, padding=0)
                ys = [np.asarray(y, float) for _label, _x, y, _style in zoom_series if len(y)]
                y_all = np.concatenate(ys) if ys else np.empty(0)
                y_all = y_all[np.isfinite(y_all)]
                if y_all.size:
                    # the points in the upper part of the view, the key in the free room below
                    lo, hi = float(y_all.min()), float(y_all.max())
                    span = max(hi - lo, 1e-3 * max(abs(hi), 1e-12))
                    self.zoom_plot.setYRange(lo - ZOOM_KEY_ROOM / (1 - ZOOM_KEY_ROOM) * span, hi, padding=0.05)
                else:
                    self.zoom_plot.enableAutoRange(axis="y")

    def _fill_table(self, key: str, summary: dict) -> None:
        """Labelled rows with units (``result_text.result_rows``), the key's help on hover."""
        rows = result_rows(key, summary)
        self.table.setRowCount(len(rows))
        for r, row in enumerate(rows):
            full = "\n".join(t for t in (row.text, row.tooltip) if t)  # never cut: the whole text on hover
            for c, (text, tip) in enumerate(((row.label, row.tooltip or row.label), (row.text, full))):
                item = QTableWidgetItem(text)
                item.setToolTip(tip)
                self.table.setItem(r, c, item)
        self.table.resizeColumnToContents(0)

    def shutdown(self) -> None:
        """Procedures were cancelled by the window (they make the rig safe and finalize
        their run files); nothing else to stop here."""
