"""Acquisition panel: sample rate, record length, vertical range and trigger; Acquire with
progress and cancel; the record plotted with peak downsampling (a 4 M-sample record stays
smooth to zoom and pan), an expanded view of a selected section (Figure 3.18; raw under
the band-pass filtered signal), the per-cycle amplitude as a binned mean with a mean +- sigma
band, the record's spectrum around the drive's harmonics and lock-in readouts of the
amplitude and phase at f and 2f over the selected section; save to a run file, export
text, reopen a run file.

Acquiring is ``afm_lab.acquisition.acquire_record``, in a job holding the digitizer
("the acquisition"; refused with one line naming the holder while another job has it);
the filtered signal and amplitudes
come from ``afm_lab.analysis``; files from ``afm_lab.runfile``. Nothing acquired is lost:
a record that was not saved (or a partial one left by a cancel) is saved to the runs
directory when the window closes.

The GUI thread never reads a whole record: the acquiring worker makes its envelope
(``plots.Envelope``), the analysis worker the decimated cycle curve and the filtered
signal's envelope, the spectrum and the lock-in's running sums (``display_of``: dragging
the selection then costs two look-ups per harmonic), and Save run, Export text and Open run write or read
on workers (the file buttons are disabled meanwhile; a status line says how it ended).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Qt, Slot
from PySide6.QtWidgets import QCheckBox, QComboBox, QFileDialog, QLabel, QLineEdit, QSplitter, QWidget

# runfile (and h5py) imported at start-up: a first import in the middle of a session holds
# the GIL for 0.1-0.3 s (extension modules initialise), stalling the GUI and the Z loop.
from afm_lab import acquisition, runfile
from afm_lab.analysis.amplitude import drive_frequency, per_cycle_amplitude
from afm_lab.analysis.filters import DEFAULT_ORDER, bandpass, bandwidth_or_default
from afm_lab.analysis.lockin import CycleLockin
from afm_lab.analysis.spectrum import HarmonicSpectrum, harmonic_spectrum
from afm_lab.config.limits import SCOPE_5122
from afm_lab.config.params import describe
from afm_lab.errors import InputError, InstrumentBusy, InstrumentError
from afm_lab.instruments.base import Record
from afm_lab.parsing import format_si
from afm_lab.ui import plots
from afm_lab.ui.fields import ValidatedForm, number_field_from
from afm_lab.ui.widgets import (Panel, ProgressBox, column, error_label, form_group, make_button, panel_layout,
                                vsplit)
from afm_lab.ui.workers import Job

log = logging.getLogger("afm_lab.ui.acquisition")

#: The entries' descriptions (defaults, units, tooltips): ``acquisition.AcquisitionSettings``
#: and ``acquisition.RecordAnalysisSettings``.
ACQ_FIELDS = {d.name: d for d in describe(acquisition.AcquisitionSettings)}
ANALYSIS_FIELDS = {d.name: d for d in describe(acquisition.RecordAnalysisSettings)}
#: Default record length: 1 M samples (40 ms at 25 MS/s); the card takes up to 4 M.
DEFAULT_RECORD_SAMPLES = ACQ_FIELDS["record_samples"].default
#: Cycles shown in the expanded view at first (the thesis's Figure 3.18 shows a few tens).
EXPANDED_CYCLES = 30
#: Harmonics the lock-in reads out (the bi-harmonic drive's f and 2f).
LOCKIN_HARMONICS = (1, 2)
#: Harmonics of the drive marked in the spectrum view (f, 2f, 3f, 4f).
SPECTRUM_HARMONICS = 4
#: Frequency bins of the record's spectrum (its Welch segment: the resolution bandwidth);
#: a choice of the analysis, not of the plot (``plots.CURVE_POINTS`` bounds what is drawn).
SPECTRUM_BINS = 8192
#: The raw trace's colour in the expanded view: light, under the filtered one.
RAW_COLOUR = "#9ecae1"
RECORD_NAME = "photodiode"
#: How ownership messages name an acquisition ("the acquisition cannot start").
ACQ_HOLDER = "the acquisition"


#: Relative size of the filter's edge transient that the per-cycle display still shows
#: (1e-4: below the photodiode noise of a 10 ms record).
EDGE_TOLERANCE = 1e-4


def _harmonic_name(n: int) -> str:
    """``f``, ``2f``, ``3f`` ..."""
    return "f" if n == 1 else f"{n}f"


@dataclass
class RecordAnalysisView:
    """What the plots show besides the raw record: filtered signal and cycle amplitudes.

    ``cycle_*`` hold every cycle (saved to the run file); ``edge_cycles`` at each end are
    filter settling and left out of the plot and the statistics (``shown``)."""

    freq_hz: float
    freq_source: str
    bandwidth_hz: float
    filtered_v: np.ndarray | None
    cycle_time_s: np.ndarray
    cycle_amplitude_v: np.ndarray
    edge_cycles: int = 0

    @property
    def shown(self) -> slice:
        """The cycles the plot and the statistics use (filter settling trimmed)."""
        return slice(self.edge_cycles, self.cycle_amplitude_v.size - self.edge_cycles)


@dataclass
class AnalysisDisplay:
    """What the GUI thread needs to show an analysis, prepared on the worker: the shown
    cycles binned to a mean line and a mean +- sigma band (``plots.BAND_BINS`` points),
    their statistics, the filtered signal's envelope (for the expanded view), the raw
    record's spectrum around the drive's harmonics and its lock-in sums (None when the
    record is too short for them)."""

    cycle_x_s: np.ndarray
    cycle_mean_v: np.ndarray
    cycle_std_v: np.ndarray
    n_shown: int
    mean_v: float
    std_v: float
    filtered: plots.Envelope | None
    spectrum: HarmonicSpectrum | None = None
    lockin: CycleLockin | None = None
    #: The drive's harmonics (n) the generator reported playing (empty: unknown).
    drive_harmonics: tuple[int, ...] = ()


def display_of(view: RecordAnalysisView, record: Record, drive_harmonics: tuple[int, ...] = ()) -> AnalysisDisplay:
    """The plots' share of ``view`` of ``record`` (worker: it reads every cycle and
    sample). The spectrum and the lock-in are of the raw record at the view's frequency
    (the filter would remove 2f); a record too short for them has neither."""
    dt_s = record.dt_s
    shown = view.shown
    a = view.cycle_amplitude_v[shown]
    x, mean, std = plots.binned_mean_std(view.cycle_time_s[shown], a)
    filtered = plots.Envelope.of(view.filtered_v, dt_s) if view.filtered_v is not None else None
    fs = float(record.sample_rate_hz)
    try:
        spectrum = harmonic_spectrum(record.volts, fs, view.freq_hz, SPECTRUM_HARMONICS,
                                     max_bins=SPECTRUM_BINS)
    except InputError:
        spectrum = None
    harmonics = tuple(n for n in LOCKIN_HARMONICS if n * view.freq_hz < fs / 2)
    try:
        lock = CycleLockin.of(record.volts, fs, view.freq_hz, harmonics) if harmonics else None
    except InputError:
        lock = None
    return AnalysisDisplay(x, mean, std, int(a.size), float(a.mean()) if a.size else float("nan"),
                           float(a.std()) if a.size else float("nan"), filtered, spectrum, lock,
                           tuple(drive_harmonics))


def drive_readback(generator) -> dict:
    """What the generator reports playing (``Playback.playing_info``: ``freq_hz``,
    ``harmonics`` ...), empty when it is off or cannot tell."""
    try:
        pb = generator.playback()
    except (InstrumentError, NotImplementedError, AttributeError):
        return {}
    return dict(pb.playing_info) if pb.running and pb.playing_info else {}


def si_text(value: float, unit: str, digits: int = 4) -> str:
    """``value`` (in ``unit``) rounded to ``digits`` significant digits, with an SI prefix
    (``format_si``; micro written µ): ``58880.2, "Hz"`` -> ``"58.88 kHz"``, ``8.5e-05, "V"``
    -> ``"85 µV"``. Raises InputError for inf or nan."""
    text = format_si(float(f"{value:.{digits}g}"), unit)
    return text.replace(f" u{unit}", f" µ{unit}")


def format_lockin(result) -> str:
    """One readout line: amplitude (V, SI prefix) and phase (degrees)."""
    return f"{pg.siFormat(result.amplitude, precision=4, suffix='V')}, {math.degrees(result.phase_rad):+.1f}°"


def edge_settling_cycles(freq_hz: float, bandwidth_hz: float, n_cycles: int, order: int = DEFAULT_ORDER,
                         tolerance: float = EDGE_TOLERANCE) -> int:
    """Cycles of band-pass settling to leave out at each end of a filtered record (at
    most a quarter of the record's cycles).

    The zero-phase filter rings in from both ends of the record. The envelope of a
    Butterworth band-pass of -3 dB width ``bandwidth_hz`` and prototype ``order`` n is the
    order-n low-pass of cut-off bw/2, whose slowest pole decays as
    ``exp(-pi bw sin(pi / 2n) t)``; after ``ln(1 / tolerance) / (pi bw sin(pi / 2n))``
    seconds the transient is below ``tolerance`` (21 cycles at the default 20 % band).
    """
    settle_s = math.log(1.0 / tolerance) / (math.pi * bandwidth_hz * math.sin(math.pi / (2 * order)))
    edge = int(math.ceil(settle_s * freq_hz))
    return max(0, min(edge, (n_cycles - 1) // 4))


def analyze_for_display(record: Record, freq_hz: float | None, bandwidth_hz: float | None,
                        apply_filter: bool, drive_hz: float | None = None) -> RecordAnalysisView:
    """Band-pass and per-cycle amplitude of a record, by the analysis module (worker):
    the frequency and default band are ``analysis.amplitude.drive_frequency`` and
    ``analysis.filters.bandwidth_or_default``, as in ``analysis.record.analyze_record``;
    with no ``freq_hz`` entered, ``drive_hz`` (Hz, the generator's read-back) comes
    before an estimate from the spectrum."""
    volts = np.asarray(record.volts, dtype=float)
    fs = float(record.sample_rate_hz)
    if freq_hz is None and drive_hz is not None and 0 < drive_hz < fs / 2:
        freq_hz, source = float(drive_hz), "drive read-back"
    else:
        freq_hz, source = drive_frequency(volts, fs, freq_hz)
    bw = bandwidth_or_default(freq_hz, bandwidth_hz)
    filtered = bandpass(volts, fs, freq_hz, bw) if apply_filter else None
    cycles = per_cycle_amplitude(filtered if filtered is not None else volts, fs, freq_hz)
    edge = edge_settling_cycles(freq_hz, bw, cycles.n_cycles) if apply_filter else 0
    return RecordAnalysisView(float(freq_hz), source, float(bw), filtered, cycles.time_s, cycles.amplitude_v, edge)


def save_record_run(path: Path, record: Record, settings: dict, note: str = "",
                    view: RecordAnalysisView | None = None, meta: dict | None = None) -> Path:
    """One run file holding the record, its settings and (if present) the per-cycle
    amplitudes; written atomically by ``RunWriter``."""
    with runfile.RunWriter(path, note=note, settings=settings) as run:
        run.add_record(RECORD_NAME, record, meta=meta or {})
        if view is not None:
            run.add_table("per_cycle_amplitude", {"time_s": view.cycle_time_s, "amplitude_v": view.cycle_amplitude_v},
                          units={"time_s": "s", "amplitude_v": "V"})
            run.add_result("analysis", {"freq_hz": view.freq_hz, "freq_source": view.freq_source,
                                        "bandwidth_hz": view.bandwidth_hz, "filtered": view.filtered_v is not None,
                                        "mean_amplitude_v": float(np.mean(view.cycle_amplitude_v[view.shown])),
                                        "edge_cycles_not_in_mean": view.edge_cycles})
    return Path(path)


class AcquisitionPanel(Panel):
    """Acquire, look at and save digitizer records."""

    title = "Acquisition"

    def __init__(self, session, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.record: Record | None = None
        self.view: RecordAnalysisView | None = None
        self.envelope: plots.Envelope | None = None  # the record's, made on the acquiring worker
        self.display: AnalysisDisplay | None = None
        self.drive_info: dict = {}  # what the generator reported playing with this record
        self.unsaved = False
        self.saved_path: Path | None = None
        self.job = None
        self.analysis_job = None
        self.file_job = None  # a save or an export on a worker

        dig = session.rig.digitizer if session.connected else None
        ranges = dig.vertical_ranges_vpp() if dig is not None else SCOPE_5122.vertical_ranges_vpp
        self.f = {key: number_field_from(ACQ_FIELDS[key]) for key in ("sample_rate_hz", "record_samples")}
        self.vrange = QComboBox(self)
        self.vrange.setObjectName("acq_vertical_range")
        for r in ranges:
            self.vrange.addItem(f"{r:g} Vpp", float(r))
        self.vrange.setCurrentIndex(max(0, self.vrange.findData(ACQ_FIELDS["vertical_range_vpp"].default)))
        self.vrange.setToolTip(ACQ_FIELDS["vertical_range_vpp"].help_text())
        self.trigger = QComboBox(self)
        self.trigger.addItems(list(ACQ_FIELDS["trigger"].choices))
        self.trigger.setCurrentText(ACQ_FIELDS["trigger"].default)
        self.trigger.setToolTip(ACQ_FIELDS["trigger"].help_text())

        self.acquire_button = make_button("&Acquire", self, self.acquire, "acq_acquire")
        self.progress = ProgressBox(self)
        self.form_error = error_label(self)
        acq_box = form_group("Digitizer", [
            *((ACQ_FIELDS[key].label, widget) for key, widget in (
                ("sample_rate_hz", self.f["sample_rate_hz"]), ("record_samples", self.f["record_samples"]),
                ("vertical_range_vpp", self.vrange), ("trigger", self.trigger))),
            self.acquire_button, self.form_error], self)

        # analysis display
        self.a = {name: number_field_from(d) for name, d in ANALYSIS_FIELDS.items()}
        self.show_filtered = QCheckBox("band-pass filtered signal", self)
        self.show_filtered.setChecked(True)
        self.analyze_button = make_button("A&nalyse again", self, self.analyze, "acq_analyze")
        self.analysis_info = QLabel("", self)
        self.analysis_info.setWordWrap(True)
        an_box = form_group("Filter and per-cycle amplitude", [
            *((ANALYSIS_FIELDS[key].label, w) for key, w in self.a.items()), self.show_filtered,
            self.analyze_button, self.analysis_info], self)

        # lock-in readouts over the selected section
        self.lockin_labels = {n: QLabel("-", self) for n in LOCKIN_HARMONICS}
        for n, lab in self.lockin_labels.items():
            lab.setObjectName(f"acq_lockin_{n}f")
            lab.setTextInteractionFlags(Qt.TextSelectableByMouse)
            lab.setToolTip(f"amplitude (peak) and phase at {_harmonic_name(n)} over the whole drive cycles of "
                           "the selected section of the raw record; phase relative to the record's first sample")
        self.lockin_info = QLabel("", self)
        self.lockin_info.setWordWrap(True)
        lock_box = form_group("Lock-in (selected section, raw record)", [
            *((_harmonic_name(n), lab) for n, lab in self.lockin_labels.items()), self.lockin_info], self)

        # files
        self.note = QLineEdit(self)
        self.note.setPlaceholderText("note stored with the run")
        self.save_button = make_button("Save &run", self, lambda: self.start_save(), "acq_save")
        self.export_button = make_button("&Export text", self, self._export_dialog, "acq_export")
        self.open_button = make_button("&Open run", self, self.open_dialog, "acq_open")
        self.file_info = QLabel("no record", self)
        self.file_info.setObjectName("acq_file_info")
        self.file_info.setWordWrap(True)
        self.file_info.setTextInteractionFlags(Qt.TextSelectableByMouse)
        file_box = form_group("Run file", [("Note", self.note), [self.save_button, self.export_button,
                                                                 self.open_button], self.file_info], self)

        # plots
        self.full_plot = plots.make_plot(self, "time since the record start", "photodiode", "s", "V",
                                         title="Record (drag the shaded section to expand it)")
        self.full_trace = plots.LongRecordCurve(self.full_plot, 0)
        # Drawn and grabbable at least 14 px wide: 30 cycles of a 4 M-sample record are
        # 0.06 % of the record, less than a pixel.
        self.region = plots.SelectionRegion(brush=pg.mkBrush(255, 165, 0, 60))
        self.region.setZValue(10)
        self.full_plot.addItem(self.region)
        self.region.hide()
        self.region.sigRegionChanged.connect(self._update_expanded)
        # The legend sits beside the view: a box on it would cover the curves (they fill it).
        self.expanded_plot = plots.make_plot(self, "time", "photodiode", "s", "V",
                                             title="Expanded view of the selected section (Fig. 3.18)")
        plots.add_side_legend(self.expanded_plot)
        # raw light and wide under the filtered line: both stay visible where they coincide
        self.expanded_raw = self.expanded_plot.plot(pen=pg.mkPen(RAW_COLOUR, width=2.5), name="raw")
        self.expanded_filtered = self.expanded_plot.plot(pen=plots.pen(1, 1.2), name="band-pass filtered")
        self.expanded_raw.setZValue(0)
        self.expanded_filtered.setZValue(1)
        self.cycle_plot = plots.make_plot(self, "time", "amplitude", "s", "V")
        self.cycle_plot.setToolTip("half peak-to-peak of each drive cycle, binned: the mean line over a "
                                   "mean ± σ band")
        plots.title_with_key(self.cycle_plot, "Per-cycle amplitude", (("mean ± σ", 2),))
        self.cycle_band = plots.MeanBand(self.cycle_plot, 2, name="binned mean")
        self.cycle_curve = self.cycle_band.mean
        self.spectrum_plot = plots.make_plot(self, "frequency", "power", "Hz", "dBV")
        self.spectrum_plot.getAxis("left").enableAutoSIPrefix(False)  # "kdBV" would mislead
        self.spectrum_plot.setTitle("Spectrum, drive harmonics marked")
        self.spectrum_plot.setToolTip("power spectrum of the raw record (Welch, Hann window) in dB re 1 V rms; "
                                      "solid lines: harmonics the drive has, dashed: the others")
        self.spectrum_curve = self.spectrum_plot.plot(pen=plots.pen(0, 1.0))
        self.harmonic_lines: list[pg.InfiniteLine] = []
        # A record changes all four plots: they repaint one per pass, the record's first.
        self.plot_repaint = plots.StaggeredRepaint((self.full_plot, self.expanded_plot, self.cycle_plot,
                                               self.spectrum_plot), parent=self)

        self.bottom_splitter = QSplitter(Qt.Horizontal, self)
        self.bottom_splitter.addWidget(self.cycle_plot)
        self.bottom_splitter.addWidget(self.spectrum_plot)
        self.right_splitter = vsplit(self, self.full_plot, self.expanded_plot, self.bottom_splitter)
        self.splitter = panel_layout(self, (column(self, acq_box, an_box, lock_box, file_box),),
                                     self.right_splitter, [340, 1000], below=(self.progress,))

        self.form = ValidatedForm(self.f, self._validate, guarded=[self.acquire_button], form_error=self.form_error,
                                  extra=lambda: {"vertical_range_vpp": self.vrange.currentData(),
                                                 "trigger": self.trigger.currentText()}, parent=self)
        self.vrange.currentIndexChanged.connect(self.form.schedule)
        self.trigger.currentIndexChanged.connect(self.form.schedule)
        self.analysis_form = ValidatedForm(self.a, self._validate_analysis, guarded=[self.analyze_button],
                                           parent=self)
        self.show_filtered.toggled.connect(self._update_expanded)
        # Enter validates the digitizer entries, and analyses again in the analysis ones
        for field in self.f.values():
            field.edit.returnPressed.connect(self.form.revalidate)
        for field in self.a.values():
            field.edit.returnPressed.connect(self.analyze)
        session.snapshot_sections["acquisition"] = self.snapshot
        session.rig_changed.connect(self.form.revalidate)
        self.form.revalidate()
        self.analysis_form.revalidate()
        self._update_buttons()

    # -- persistence / snapshot --
    def persistent(self):
        return {"vertical_range": self.vrange, "trigger": self.trigger, "show_filtered": self.show_filtered,
                "splitter": self.splitter, "right_splitter": self.right_splitter,
                "bottom_splitter": self.bottom_splitter, **self.f,
                **{f"analysis_{k}": w for k, w in self.a.items()}}

    def restore_state(self, settings) -> None:
        super().restore_state(settings)
        self.form.revalidate()
        self.analysis_form.revalidate()

    def showEvent(self, event) -> None:  # noqa: N802 - Qt's name
        # Hidden, the plots were let go at once: coming into view, one per paint pass.
        super().showEvent(event)
        if self.record is not None:
            self.plot_repaint.stagger()

    def first_show(self) -> None:
        if "right_splitter" not in self.restored_keys:
            self.share_splitter(self.right_splitter, (0.34, 0.33, 0.33))
        if "bottom_splitter" not in self.restored_keys:
            self.share_splitter(self.bottom_splitter, (0.5, 0.5))

    def snapshot(self) -> dict:
        return {"sample_rate_hz": self.f["sample_rate_hz"].text(), "record_samples": self.f["record_samples"].text(),
                "vertical_range_vpp": self.vrange.currentData(), "trigger": self.trigger.currentText()}

    # -- validation --
    def _validate(self, v: dict) -> dict:
        if not self.session.connected:
            raise InputError("digitizer", None, "instruments connected")
        acquisition.validate_request(self.session.rig.digitizer, v["sample_rate_hz"], v["record_samples"],
                                     v["vertical_range_vpp"], v["trigger"], acquisition.DEFAULT_CHUNK_SAMPLES,
                                     acquisition.DEFAULT_TIMEOUT_S)
        return v

    def _validate_analysis(self, v: dict) -> dict:
        # each entry parsed and checked by its description (> 0 Hz; empty is unset)
        return {name: d.parse(v[name]) for name, d in ANALYSIS_FIELDS.items()}

    def _update_buttons(self) -> None:
        running = self.job is not None and self.job.is_running()
        self.form.set_allowed(self.session.connected and not running)
        have = self.record is not None
        writing = self.file_job is not None and self.file_job.is_running()
        self.save_button.setEnabled(have and self.unsaved and not writing)
        self.export_button.setEnabled(have and not writing)
        self.analysis_form.set_allowed(have and not (self.analysis_job is not None and self.analysis_job.is_running()))

    # -- acquiring --
    @Slot()
    def acquire(self):
        """Acquire one record on a worker; progress, cancel; the plots follow. Returns the
        ``Job`` (None when the entries are invalid or an acquisition is running)."""
        v = self.form.revalidate()
        if v is None or (self.job is not None and self.job.is_running()):
            return None
        rig = self.session.rig
        kwargs = dict(sample_rate_hz=v["sample_rate_hz"], record_samples=v["record_samples"],
                      vertical_range_vpp=v["vertical_range_vpp"], trigger=v["trigger"], clock=rig.clock)

        def work(ctx):
            rec = acquisition.acquire_record(rig.digitizer, progress=ctx.report, cancel=ctx.cancel_event, **kwargs)
            # The plot's envelope is made here, so the GUI thread never scans 4 M samples.
            return rec, plots.Envelope.of(rec.volts, rec.dt_s), drive_readback(rig.generator)

        try:
            job = self.session.submit_holding(ACQ_HOLDER, ("digitizer",), work, "acquisition")
        except InstrumentBusy as exc:
            self.form_error.setText(str(exc))
            self.form_error.show()
            self.status_message.emit(str(exc))
            return None
        self.job = job
        self.progress.bind(self.job)
        self.job.succeeded.connect(self._on_record)
        self.job.cancelled.connect(self._on_cancelled)
        self.job.failed.connect(self._on_failed)
        self.job.done.connect(self._update_buttons)
        self._update_buttons()
        return self.job

    def _on_cancelled(self) -> None:
        exc = self.job.error if self.job is not None else None
        rec = getattr(exc, "record", None)
        if rec is not None and rec.n_samples > 0:
            self.show_record(rec, unsaved=True)
            self.status_message.emit(f"acquisition cancelled: kept {rec.n_samples} samples (not saved yet)")
        else:
            self.status_message.emit("acquisition cancelled")

    def _on_failed(self, exc) -> None:
        rec = getattr(exc, "record", None)
        if rec is not None and rec.n_samples > 0:
            self.show_record(rec, unsaved=True)
        if isinstance(exc, InputError):
            self.form.mark_error(exc)
        self.status_message.emit(f"acquisition failed: {exc}")

    @Slot(object)
    def _on_record(self, outcome) -> None:
        rec, envelope, drive_info = outcome
        self.set_record(rec, unsaved=True, envelope=envelope, drive_info=drive_info)
        self.status_message.emit(f"acquired {rec.n_samples} samples at {rec.sample_rate_hz / 1e6:g} MS/s")

    def show_record(self, rec: Record, unsaved: bool, path: Path | None = None) -> Job | None:
        """Show a record that arrived without its envelope (a partial one, a reopened
        run): the envelope is made on a worker, then ``set_record``. Returns the job."""
        self.record = rec  # kept at once: a close meanwhile saves it
        self.drive_info = {}
        self.unsaved = unsaved
        self.saved_path = path
        self._describe(rec, path)
        job = self.session.runner.submit(lambda ctx: plots.Envelope.of(rec.volts, rec.dt_s), "record envelope")
        job.succeeded.connect(lambda env, rec=rec: self.set_record(rec, unsaved, path, env)
                              if rec is self.record else None)
        return job

    def set_record(self, rec: Record, unsaved: bool, path: Path | None = None,
                   envelope: plots.Envelope | None = None, drive_info: dict | None = None) -> None:
        """Show a record (new, partial or reopened) and analyse it on a worker. Pass the
        ``envelope`` made on a worker (``plots.Envelope.of``): without it the GUI thread
        reads every sample. ``drive_info``: what the generator reported playing when the
        record was taken (``drive_readback``; its frequency is the analysis's unless one
        is entered, its harmonics are marked in the spectrum)."""
        self.record = rec
        self.view = None
        self.display = None
        self.drive_info = dict(drive_info or {})
        self.unsaved = unsaved
        self.saved_path = path
        self.envelope = envelope if envelope is not None else plots.Envelope.of(rec.volts, rec.dt_s)
        self.full_trace.set_record(rec.volts, rec.dt_s, self.envelope)
        if rec.n_samples > 1:
            self.region.show()
            span = min((rec.n_samples - 1) * rec.dt_s, EXPANDED_CYCLES / self._guess_freq_hz(rec))
            self.region.setRegion((0.0, span))
        self.cycle_band.set([], [], [])
        self.spectrum_curve.setData([], [])
        self._set_harmonic_lines(None, ())
        for lab in self.lockin_labels.values():
            lab.setText("-")
        self.lockin_info.setText("")
        self.expanded_filtered.setData([], [])
        self._describe(rec, path)
        self._update_expanded()
        self._update_buttons()
        self.plot_repaint.stagger()
        self.analyze()

    def _describe(self, rec: Record, path: Path | None) -> None:
        partial = " (partial)" if rec.meta.get("partial") else ""
        where = f"saved: {path}" if path else "not saved yet"
        self.file_info.setText(f"{rec.n_samples} samples{partial}, {rec.n_samples / rec.sample_rate_hz * 1e3:.4g} ms; "
                               f"{where}")

    def _guess_freq_hz(self, rec: Record) -> float:
        v = self.analysis_form.result or {}
        if v.get("freq_hz"):
            return float(v["freq_hz"])
        if self.drive_info.get("freq_hz"):
            return float(self.drive_info["freq_hz"])
        return rec.sample_rate_hz / 100.0  # ~ 100 samples per cycle until the analysis knows

    # -- analysis --
    @Slot()
    def analyze(self) -> None:
        rec = self.record
        v = self.analysis_form.revalidate()
        if rec is None or v is None:
            return
        apply_filter = self.show_filtered.isChecked()
        drive_hz = self.drive_info.get("freq_hz")
        drive_harmonics = tuple(int(h[0]) for h in self.drive_info.get("harmonics", ()) if float(h[1]) != 0.0)

        def work(ctx):
            view = analyze_for_display(rec, v["freq_hz"], v["bandwidth_hz"], apply_filter,
                                       float(drive_hz) if drive_hz else None)
            return view, display_of(view, rec, drive_harmonics if view.freq_source == "drive read-back" else ())

        job = self.session.runner.submit(work, "record analysis")
        self.analysis_job = job
        job.succeeded.connect(lambda out, rec=rec: self._on_view(rec, *out))
        job.failed.connect(self._on_analysis_failed)
        job.done.connect(self._update_buttons)
        self._update_buttons()

    def _on_view(self, rec: Record, view: RecordAnalysisView, display: AnalysisDisplay) -> None:
        if rec is not self.record:
            return  # a newer record arrived meanwhile
        self.view = view
        self.display = display
        # small arrays only: the worker binned the cycles and made the spectrum
        self.cycle_band.set(display.cycle_x_s, display.cycle_mean_v, display.cycle_std_v)
        self.cycle_plot.enableAutoRange()
        spec = display.spectrum
        if spec is not None:
            self.spectrum_curve.setData(spec.freq_hz, spec.power_dbv)
            self.spectrum_plot.enableAutoRange()
        else:
            self.spectrum_curve.setData([], [])
        self._set_harmonic_lines(spec, display.drive_harmonics)
        edges = f" ({view.edge_cycles} filter-settling cycles at each end not shown)" if view.edge_cycles else ""
        self.analysis_info.setText(
            f"f = {view.freq_hz:.1f} Hz ({view.freq_source}), band {si_text(view.bandwidth_hz, 'Hz')}; "
            f"{display.n_shown} cycles{edges}, amplitude {si_text(display.mean_v, 'V')} ± "
            f"{si_text(display.std_v, 'V', 2)} (mean ± σ)")
        if view.freq_source != "given" and rec.n_samples > 1:
            # The first cycles past the filter's settling (the record start when unfiltered).
            t0 = float(view.cycle_time_s[view.edge_cycles]) if view.cycle_time_s.size else 0.0
            self.region.setRegion((t0, min(t0 + EXPANDED_CYCLES / view.freq_hz, rec.n_samples / rec.sample_rate_hz)))
        self._update_expanded()
        self.plot_repaint.stagger()

    def _on_analysis_failed(self, exc) -> None:
        if isinstance(exc, InputError):
            self.analysis_form.mark_error(exc)
        self.analysis_info.setText(f"analysis failed: {exc}")
        self.analysis_info.setToolTip(str(exc))

    def _set_harmonic_lines(self, spec: HarmonicSpectrum | None, drive_harmonics: tuple[int, ...]) -> None:
        """Vertical lines at the drive's harmonics, labelled f, 2f, ...: solid where the
        generator reported the drive has a component, dashed elsewhere."""
        harmonics = list(spec.harmonics) if spec is not None else []
        # The lines are kept and moved, not made again for every record: a labelled line
        # costs a few ms to build on the GUI thread.
        while len(self.harmonic_lines) < len(harmonics):
            line = pg.InfiniteLine(0.0, angle=90, movable=False, label="",
                                   labelOpts={"position": 0.92, "color": plots.color(1)})
            self.spectrum_plot.addItem(line, ignoreBounds=True)
            self.harmonic_lines.append(line)
        for line, (n, line_hz) in zip(self.harmonic_lines, harmonics):
            line.show()  # first: pyqtgraph does not update the label of a hidden line
            style = Qt.SolidLine if n in drive_harmonics else Qt.DashLine
            line.setPen(pg.mkPen(plots.color(1), width=1, style=style))
            line.setValue(line_hz)
            line.label.setFormat(_harmonic_name(n))
        for line in self.harmonic_lines[len(harmonics):]:
            line.hide()

    def _update_lockin(self, i0: int, i1: int) -> None:
        """The lock-in readouts over samples ``i0:i1`` (two look-ups per harmonic)."""
        lock = self.display.lockin if self.display is not None else None
        if lock is None:
            for lab in self.lockin_labels.values():
                lab.setText("-")
            self.lockin_info.setText("record too short for the lock-in" if self.display is not None else "")
            return
        k0, k1 = lock.cycles_in(i0, i1)
        for result in lock.over(i0, i1):
            if result.harmonic in self.lockin_labels:
                self.lockin_labels[result.harmonic].setText(format_lockin(result))
        self.lockin_info.setText(f"{k1 - k0} drive cycles at f = {lock.freq_hz / 1e3:.4f} kHz "
                                 f"(from {lock.starts[k0] / lock.sample_rate_hz * 1e3:.4g} ms)")

    @Slot()
    def _update_expanded(self, *_args) -> None:
        rec = self.record
        if rec is None or rec.n_samples == 0:
            self.expanded_raw.setData([], [])
            return
        lo, hi = self.region.getRegion()
        i0 = max(0, int(np.floor(lo * rec.sample_rate_hz)))
        i1 = min(rec.n_samples, int(np.ceil(hi * rec.sample_rate_hz)) + 1)
        if i1 <= i0 or self.envelope is None:
            return
        self._update_lockin(i0, i1)
        # A section of at most plots.CURVE_POINTS points, from the workers' envelopes:
        # dragging the section over the whole record costs no more than a short one.
        self.expanded_raw.setData(*self.envelope.span(i0, i1))
        self.expanded_plot.enableAutoRange()
        filtered = self.display.filtered if self.display is not None else None
        if filtered is not None and self.show_filtered.isChecked():
            self.expanded_filtered.setData(*filtered.span(i0, i1))
        else:
            self.expanded_filtered.setData([], [])

    # -- files --
    def save(self, path: str | Path | None = None) -> Path | None:
        """Write the record (and its analysis) to a run file now, in the calling thread;
        returns the path (None when it could not be written: one line in the status bar).

        For the window's close (the file must be on disk when this returns) and for
        scripts; the Save button uses ``start_save`` (a worker).
        """
        rec = self.record
        if rec is None:
            return None
        path = Path(path) if path is not None else self.session.new_run_path("acquisition")
        try:
            out = save_record_run(path, rec, self.session.settings_snapshot(), self.note.text(), self.view,
                                  meta={"partial": bool(rec.meta.get("partial", False))})
        except (InputError, OSError) as exc:
            self.status_message.emit(f"could not save: {exc}")
            log.warning("could not save the record: %s", exc)
            return None
        self._on_saved(rec, out)
        return out

    def start_save(self, path: str | Path | None = None) -> Job | None:
        """Write the run file on a worker (the Save button): the file buttons are
        disabled meanwhile, a status message says when it is done or why it failed.
        Returns the job (None without a record or while a file is being written)."""
        rec = self.record
        if rec is None or self._writing():
            return None
        path = Path(path) if path is not None else self.session.new_run_path("acquisition")
        settings, note, view = self.session.settings_snapshot(), self.note.text(), self.view
        meta = {"partial": bool(rec.meta.get("partial", False))}

        def work(ctx):
            ctx.report(0.0, f"saving {path.name}")
            return save_record_run(path, rec, settings, note, view, meta=meta)

        job = self._start_file_job(work, "run file save", "could not save")
        job.succeeded.connect(lambda out, rec=rec: self._on_saved(rec, out))
        return job

    def _on_saved(self, rec: Record, out: Path) -> None:
        log.info("record saved to %s", out)
        self.status_message.emit(f"saved {out}")
        if rec is self.record:
            self.unsaved = False
            self.saved_path = out
            self.file_info.setText(f"{rec.n_samples} samples; saved: {out}")
        self._update_buttons()

    def export_text(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write the record as text (one value per line) now, in the calling thread; an
        existing file only with ``overwrite``. The Export button uses
        ``start_export_text`` (a worker: 4 M samples take seconds)."""
        out = runfile.export_text(self.record, path, overwrite=overwrite)
        log.info("record exported as text to %s", out)
        return out

    def start_export_text(self, path: str | Path, overwrite: bool = False) -> Job | None:
        """Export the record as text on a worker, with progress (Cancel stops it and
        leaves no file); returns at once with the job (None without a record or while a
        file is being written). A status message says when it is done or why not."""
        rec = self.record
        if rec is None or self._writing():
            return None

        def work(ctx):
            def progress(fraction: float) -> None:
                ctx.check_cancel()
                ctx.report(fraction, f"exporting text: {int(100 * fraction)} %")

            ctx.report(0.0, "exporting text")
            return runfile.export_text(rec, path, overwrite=overwrite, progress=progress)

        job = self._start_file_job(work, "text export", "not exported")

        def done(out):
            log.info("record exported as text to %s", out)
            self.status_message.emit(f"exported {out}")

        job.succeeded.connect(done)
        return job

    def _writing(self) -> bool:
        return self.file_job is not None and self.file_job.is_running()

    def _start_file_job(self, work, name: str, failed_text: str) -> Job:
        """Run a file write on a worker; its failure (or cancel) is one status line."""
        job = self.session.runner.submit(work, name)
        self.file_job = job
        if not (self.job is not None and self.job.is_running()):
            self.progress.bind(job)  # the acquisition's progress has the box otherwise
        job.failed.connect(lambda exc: self.status_message.emit(f"{failed_text}: {exc}"))
        job.cancelled.connect(lambda: self.status_message.emit(f"{failed_text}: cancelled"))
        job.done.connect(self._update_buttons)
        self._update_buttons()
        return job

    def open_run(self, path: str | Path) -> Record:
        """Read the record of a run file and show it (the thesis's offline look at an
        acquisition); the plots follow once a worker has made its envelope."""
        data = runfile.open_run(path)
        rec = data.record(RECORD_NAME if RECORD_NAME in data.records else None)
        self.show_record(rec, unsaved=False, path=Path(path))
        return rec

    def _export_dialog(self) -> None:
        if self.record is None:
            return
        path, _ = QFileDialog.getSaveFileName(self, "Export text (one value per line)", "record.txt",
                                              "Text (*.txt)")
        if path:
            self.start_export_text(path, overwrite=True)  # the dialog asked before replacing

    def open_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Open run file", str(self.session.runs_dir), "Run files (*.h5)")
        if not path:
            return

        def work(ctx):
            data = runfile.open_run(path)
            rec = data.record(RECORD_NAME if RECORD_NAME in data.records else None)
            return rec, plots.Envelope.of(rec.volts, rec.dt_s)

        job = self.session.runner.submit(work, "run file open")
        job.succeeded.connect(lambda out: self.set_record(out[0], unsaved=False, path=Path(path), envelope=out[1]))
        job.failed.connect(lambda exc: self.status_message.emit(f"not opened: {exc}"))

    # -- lifecycle --
    def shutdown(self) -> None:
        """Nothing acquired is lost: an unsaved (or partial) record goes to a run file."""
        if self.record is not None and self.unsaved:
            out = self.save()
            if out is not None:
                log.info("unsaved record kept in %s", out)
