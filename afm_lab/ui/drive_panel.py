"""Drive panel: design a single, bi-harmonic or trajectory-shaped drive, see the quantized
frequency, peak volts and largest B, plot one period and the predicted free trajectory,
load it as the next waveform and switch at the record boundary; plan frequency sweeps.

Design and checks come from ``afm_lab.drive``; loading and switching from the public
``start`` / ``queue`` / ``switch`` / ``playing`` / ``queued`` of
``afm_lab.experiments.drive_control.DriveControl`` (two waveform slots in a burst script,
gain shared by both; a restart where the generator cannot switch phase-continuously).
Instrument calls run on workers that hold the generator for as long as they use it
(``Session.submit_holding``: "the drive", "the drive sweep"); a request while another
job holds it is refused with one line naming the holder. The Playing and Queued lines
are read back from the generator (``WaveformGenerator.playback()``) at ``READBACK_HZ``
while the tab is on show, when it is shown and after every action, so they show what really plays: a sweep's present point, what
is left after a cancelled sweep, a procedure's drive, or "off".
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from PySide6.QtCore import Qt, QTimer, Slot
from PySide6.QtWidgets import (QCheckBox, QComboBox, QGridLayout, QGroupBox, QLabel, QMessageBox, QTableWidgetItem,
                               QWidget)

from afm_lab.config.limits import LAB
from afm_lab.config.params import DriveSwitchEntries, SweepPlanEntries, describe, description
from afm_lab.drive.entries import DriveEntries
from afm_lab.drive import POINT_OVERHEAD_S, free_response_nm, plan_sweep, run_sweep
from afm_lab.drive.waveform import evaluate
from afm_lab.errors import Cancelled, InputError, InstrumentBusy, InstrumentError
from afm_lab.sim.physics.params import THESIS_MODEL
from afm_lab.ui import plots
from afm_lab.ui.drive_entries import (
    DEFAULT_RATE_HZ,
    DEFAULT_SAMPLES,
    MODES,
    DriveDesign,
    design_from_values,
    generator_limits,
    load_next,
)
from afm_lab.ui.fields import ValidatedForm, number_field_from
from afm_lab.ui.widgets import (Panel, ProgressBox, column, error_label, explain_enabled, form_group, format_duration,
                                make_button, make_table, panel_layout, vsplit)

log = logging.getLogger("afm_lab.ui.drive")

#: Read-back refresh of the Playing / Queued lines (Hz).
READBACK_HZ = 4.0

#: Jobs' names in ownership messages ("the drive sweep holds the generator").
DRIVE_HOLDER = "the drive"
SWEEP_HOLDER = "the drive sweep"


def describe_record(info: dict, name: str | None) -> str:
    """What a generator says one of its records holds (``Playback.playing_info``):
    ``"294.9000 kHz, 25.0 mV, B = 0.00 (record drivea)"``; the record name alone when
    its writer declared nothing."""
    where = f"record {name}" if name else "unnamed record"
    if "freq_hz" not in info:
        return f"{where} (no description stored with it)"
    text = f"{float(info['freq_hz']) / 1e3:.4f} kHz"
    if "drive_v" in info:
        text += f", {float(info['drive_v']) * 1e3:.1f} mV"
    if "B" in info:
        text += f", B = {float(info['B']):.2f}"
    return f"{text} ({where})"


#: The design entries' descriptions (defaults, units, tooltips), shared with ``afm-lab drive``.
DRIVE_FIELDS = {d.name: d for d in describe(DriveEntries)}
#: The sweep plan's entries (``afm-lab drive plan`` takes the same descriptions).
PLAN_FIELDS = {d.name: d for d in describe(SweepPlanEntries)}
#: The gain headroom of a (re)started record (``DriveControl.gain_headroom``).
HEADROOM = description(DriveSwitchEntries, "gain_headroom")
#: Normal tooltips of the Queued and Design lines (the details of a restart go before them).
QUEUED_TIP = "the waveform waiting for Switch, read back from the generator"
DESIGN_TIP = ("whether the design being edited would switch in phase-continuously or restart the generator "
              "(from its read-back gain)")
#: Points of the one-period drive curves (design and playing), far below ``plots.CURVE_POINTS``.
PERIOD_POINTS = 400


def _same_drive(a: dict, b: dict) -> bool:
    """Two records' declared contents are the same drive (frequency, amplitude, B)."""
    return all(a.get(k) == b.get(k) for k in ("freq_hz", "drive_v", "B", "harmonics"))



def quantized_text(freq_hz: float, resolution_hz: float) -> str:
    """A quantized frequency to a hundredth of its resolution (``294900 Hz`` at 100 Hz
    steps, ``294900.00 Hz`` at 1 Hz), with the resolution."""
    decimals = max(0, math.ceil(-math.log10(resolution_hz / 100))) if resolution_hz > 0 else 6
    return f"{freq_hz:.{decimals}f} Hz (steps of {resolution_hz:.4g} Hz)"


def _playing_key(pb) -> tuple | None:
    """What a read-back says plays (record and its declared contents); None when off or unknown."""
    if pb is None or not pb.running:
        return None
    return (pb.playing, repr(sorted((pb.playing_info or {}).items())))


def _seconds(t_s: float) -> str:
    """A duration for the sweep's time line: tenths below 10 s, else ``format_duration``."""
    return f"{t_s:.1f} s" if t_s < 10 else format_duration(t_s)


def _drive_text(info: dict) -> str:
    """``f = 294.9000 kHz, A = 25.0 mV, B = 0.00`` from a record's declared contents."""
    return (f"f = {float(info['freq_hz']) / 1e3:.4f} kHz, A = {float(info['drive_v']) * 1e3:.1f} mV, "
            f"B = {float(info['B']):.2f}")


class DrivePanel(Panel):
    """Design, load and switch the cantilever drive."""

    title = "Drive"

    def __init__(self, session, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self.control = None  # DriveControl, created with the first load
        self.playing: DriveDesign | None = None
        self.queued: DriveDesign | None = None
        self.design: DriveDesign | None = None
        self.plan = None
        #: Wall seconds per sweep point beyond settle, acquisition and one record, as the
        #: last sweep measured (the next plan's total uses it).
        self.point_overhead_s = POINT_OVERHEAD_S
        self._sweep_eta: tuple[int, float, float] | None = None  # (points done, elapsed s, left s)
        self._busy = False
        self.sweep_job = None
        self.readback = None  # the generator's last Playback
        self._set_by: tuple[str | None, str] | None = None  # (record, procedure) of a drive set elsewhere

        self.mode = QComboBox(self)
        self.mode.setObjectName("drive_mode")
        for key, label in MODES.items():
            self.mode.addItem(label, key)
        self.mode.setCurrentIndex(1)
        self.mode.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
        self.mode.setMinimumContentsLength(10)
        self.minimize = QCheckBox("least-error N", self)
        self.minimize.setToolTip("choose the record length N (up to the entry) with the least frequency error")
        self.f = {name: number_field_from(d) for name, d in DRIVE_FIELDS.items()}
        design_box = form_group("Design", [("Mode", self.mode), *((DRIVE_FIELDS[k].label, w) for k, w in self.f.items()),
                                           ("", self.minimize)], self)
        self.design_rows = design_box.layout()

        # design results
        self.r = {k: QLabel("-", self) for k in ("freq", "error", "cycles", "record", "peak", "max_B", "max_A")}
        for lab in self.r.values():
            lab.setTextInteractionFlags(Qt.TextSelectableByMouse)
        res_box = form_group("Design result", [
            (label, self.r[key]) for key, label in (
                ("freq", "Quantized f"), ("error", "Frequency error"), ("cycles", "Cycles / record"),
                ("record", "Record"), ("peak", "Peak output"), ("max_B", "Largest B"), ("max_A", "Largest A"))], self)
        self.form_error = error_label(self)

        # generator
        self.load_button = make_button("&Load next", self, self.load_next, "drive_load",
                                       "write the design as the next waveform (starts the drive if it is off); "
                                       "Enter in a design field does the same while the drive plays")
        self.switch_button = make_button("Swi&tch", self, self.switch, "drive_switch",
                                         "script trigger: the queued waveform plays from the end of the current "
                                         "record; a switch that restarts the generator asks first and holds "
                                         "the Z loop during it")
        self.stop_button = make_button("&Drive off", self, self.drive_off, "drive_off",
                                       "switch the drive off (the Z loop keeps running: STOP stops everything)")
        self.restore_button = make_button("&Restore previous drive", self, self.restore_previous, "drive_restore")
        self.restore_button.setEnabled(False)
        self.restore_button.setToolTip("nothing to restore: no procedure has changed the drive")
        self.headroom = number_field_from(HEADROOM, parent=self)
        self.next_switch_label = QLabel("-", self)
        self.next_switch_label.setObjectName("drive_next_switch")
        self.next_switch_label.setToolTip(DESIGN_TIP)
        self.playing_label = QLabel("generator reports: off", self)
        self.playing_label.setObjectName("drive_playing")
        self.playing_label.setToolTip("read back from the generator (playback), not what was last asked")
        self.queued_label = QLabel("none", self)
        self.queued_label.setObjectName("drive_queued")
        self.queued_label.setToolTip(QUEUED_TIP)
        for lab in (self.playing_label, self.queued_label, self.next_switch_label):
            lab.setWordWrap(True)
            lab.setTextInteractionFlags(Qt.TextSelectableByMouse)
        self.busy_label = error_label(self)
        self.busy_label.setObjectName("drive_busy")
        self.busy_label.hide()
        gen_grid = QGridLayout()
        gen_grid.addWidget(QLabel("Playing:", self), 0, 0)
        gen_grid.addWidget(self.playing_label, 0, 1, 1, 2)
        gen_grid.addWidget(QLabel("Queued:", self), 1, 0)
        gen_grid.addWidget(self.queued_label, 1, 1, 1, 2)
        gen_grid.addWidget(QLabel("Design:", self), 2, 0)
        gen_grid.addWidget(self.next_switch_label, 2, 1, 1, 2)
        gen_grid.addWidget(QLabel(HEADROOM.label, self), 3, 0)
        gen_grid.addWidget(self.headroom, 3, 1, 1, 2)
        gen_grid.addWidget(self.load_button, 4, 0)
        gen_grid.addWidget(self.switch_button, 4, 1)
        gen_grid.addWidget(self.stop_button, 4, 2)
        gen_grid.addWidget(self.restore_button, 5, 0, 1, 3)
        gen_grid.addWidget(self.busy_label, 6, 0, 1, 3)
        gen_grid.setColumnStretch(1, 1)
        gen_box = QGroupBox("Generator (read back)", self)
        gen_box.setLayout(gen_grid)

        # sweep plan
        self.p = {name: number_field_from(d, parent=self) for name, d in PLAN_FIELDS.items() if d.kind != "str"}
        direction = PLAN_FIELDS["direction"]
        self.direction = QComboBox(self)
        self.direction.addItems(list(direction.choices))
        self.direction.setCurrentText(direction.default)
        self.direction.setToolTip(direction.help_text())
        self.plan_button = make_button("&Plan sweep", self, self.make_plan, "drive_plan",
                                       "quantize the sweep's points to the record (Enter in a sweep field)")
        self.play_button = make_button("Pla&y sweep", self, self.play_sweep, "drive_play_sweep",
                                       "step the drive through the plan (switching at record boundaries)")
        self.play_button.setEnabled(False)
        self.plan_summary = QLabel("", self)
        self.plan_summary.setWordWrap(True)
        self.plan_progress = ProgressBox(self)
        plan_box = form_group("Frequency sweep plan", [
            *((PLAN_FIELDS[k].label, w) for k, w in self.p.items()), (direction.label, self.direction),
            [self.plan_button, self.play_button], self.plan_summary, self.plan_progress], self)

        # plots
        self.drive_plot = plots.make_plot(self, "time", "drive", "s", "V", title="One period of the drive")
        self.drive_curve = self.drive_plot.plot(pen=plots.pen(0, 2), name="design being edited")
        # What the generator plays, from its read-back (the record's declared harmonics).
        self.playing_curve = self.drive_plot.plot(pen=plots.pen(3, 2, Qt.DashLine), name="playing (read back)")
        self._playing_drawn: object = ()  # the read-back info last drawn (redrawn only when it changes)
        self.drive_plot.setToolTip("solid: the design being edited; dashed: what the generator plays, drawn "
                                   "from its read-back (the harmonics the playing record declares)")
        self._title_drive_plot()
        self.traj_plot = plots.make_plot(self, "time", "free deflection", "s", "m",
                                         title="Predicted free trajectory")
        # The key is in the title (set with the design): a legend box would cover the curve.
        self.traj_plot.setToolTip("solid: the free trajectory the linear model predicts for the design; dashed: "
                                  "the trajectory requested (eq. 18), for a trajectory-shaped drive")
        self.traj_curve = self.traj_plot.plot(pen=plots.pen(1, 2), name="predicted (linear model)")
        self.target_curve = self.traj_plot.plot(pen=plots.pen(2, 1.5, Qt.DashLine), name="requested (eq. 18)")
        self.plan_table = make_table(self, ["#", "leg", "f (Hz)", "error (Hz)", "settle + acquire (ms)"])

        # three columns: design entries and result | generator, sweep plan | plots
        self.right_splitter = vsplit(self, self.drive_plot, self.traj_plot, self.plan_table)
        self.splitter = panel_layout(self, (column(self, design_box, self.form_error, res_box),
                                            column(self, gen_box, plan_box)), self.right_splitter, [330, 340, 700])

        self.form = ValidatedForm(
            self.f, lambda v: design_from_values(v, generator_limits(self.session)),
            guarded=[self.load_button], form_error=self.form_error,
            aliases={"peak_v": "drive_v", "K": "K_nm", "memory_samples": "n_samples", "output_limit_v": "drive_v",
                     "min_samples": "n_samples"},
            extra=lambda: {"mode": self.mode.currentData(), "minimize_freq_error": self.minimize.isChecked()},
            parent=self)
        self.form.validated.connect(self._show_design)
        self.form.invalidated.connect(self._clear_design)
        self.mode.currentIndexChanged.connect(self._on_mode)
        self.minimize.toggled.connect(self.form.schedule)
        self.headroom_form = ValidatedForm({"gain_headroom": self.headroom}, lambda v: HEADROOM.check(v["gain_headroom"]),
                                           parent=self)
        self.headroom_form.validated.connect(self._on_headroom)
        self.headroom_form.invalidated.connect(self._on_headroom)
        self.plan_form = ValidatedForm(self.p, self._plan_from_values, guarded=[self.plan_button],
                                       form_error=self.plan_summary,
                                       extra=lambda: {"direction": self.direction.currentText()}, parent=self)
        self.direction.currentIndexChanged.connect(self.plan_form.schedule)
        # Enter in a field is the group's main action (see ``_enter_in_design``).
        for field in self.f.values():
            field.edit.returnPressed.connect(self._enter_in_design)
        for field in self.p.values():
            field.edit.returnPressed.connect(self.make_plan)
        self.headroom.edit.returnPressed.connect(self.headroom_form.revalidate)
        #: What to restore after a procedure changed the drive: a DriveDesign, "off", or None.
        self.previous = None
        self._previous_source = ""
        #: The drive playing the last time the generator was free and read back as the
        #: panel believed (a DriveDesign, "off", or None: unknown).
        self._free_drive = None
        self._held_before = None  # _free_drive when another job was first seen holding the generator
        self._hold_seen = False
        self._restore_note = ""  # why there is nothing to restore
        self.restart_box: QMessageBox | None = None  # the question before a restarting switch
        self._restart_asked_on: tuple | None = None  # _playing_key when it was asked
        self._restart_void = ""  # why the open question no longer holds (closed by the panel)

        self._poll = QTimer(self)
        self._poll.setInterval(int(1000 / READBACK_HZ))
        self._poll.timeout.connect(self._poll_generator)
        self._poll.start()
        session.rig_changed.connect(self._on_rig_changed)
        session.drive_changed.connect(self._on_drive_set_elsewhere)
        session.lab_values_changed.connect(self._on_lab_values)
        session.snapshot_sections["drive"] = self.snapshot
        self._on_mode()
        self.headroom_form.revalidate()
        self.plan_form.revalidate()
        self._update_buttons()

    def first_show(self) -> None:
        if "right_splitter" not in self.restored_keys:
            self.share_splitter(self.right_splitter, (0.4, 0.4, 0.2))

    # -- persistence --
    def persistent(self):
        return {"mode": self.mode, "minimize": self.minimize, "direction": self.direction, "headroom": self.headroom,
                "splitter": self.splitter, "right_splitter": self.right_splitter, **self.f,
                **{f"plan_{k}": w for k, w in self.p.items()}}

    def restore_state(self, settings) -> None:
        super().restore_state(settings)
        self._on_mode()
        self.headroom_form.revalidate()
        self.plan_form.revalidate()

    def snapshot(self) -> dict:
        """The drive for the run files: what plays, what is queued, the model numbers."""
        def one(d: DriveDesign | None):
            if d is None:
                return None
            out = {"mode": d.mode, "beta": d.beta, "Q": d.Q, "drive_gain_nm_per_v": d.drive_gain_nm_per_v,
                   "waveform": d.waveform.as_dict()}
            if d.trajectory is not None:
                out["trajectory"] = {k: v for k, v in d.trajectory.as_dict().items() if k != "waveform"}
            return out

        return {"playing": one(self.playing), "queued": one(self.queued)}

    # -- design --
    def _on_mode(self, *_args) -> None:
        mode = self.mode.currentData()
        show = {"single": {"drive_v"}, "biharmonic": {"drive_v", "B"}, "trajectory": {"K_nm", "gamma", "k_n_per_m"}}
        for key in ("drive_v", "B", "K_nm", "gamma", "k_n_per_m"):
            self.design_rows.setRowVisible(self.f[key], key in show[mode])
        self.form.revalidate()

    @Slot(object)
    def _show_design(self, d: DriveDesign) -> None:
        self.design = d
        wf = d.waveform
        self.r["freq"].setText(quantized_text(wf.freq_hz, wf.sample_rate_hz / wf.n_samples))
        self.r["error"].setText(f"{wf.freq_error_hz:+.4g} Hz (requested {wf.requested_freq_hz:g} Hz)")
        self.r["cycles"].setText(f"{wf.cycles} in {wf.n_samples} samples")
        self.r["record"].setText(f"{wf.record_s * 1e3:.4g} ms at {wf.sample_rate_hz / 1e6:g} MS/s")
        self.r["peak"].setText(f"{wf.peak_v:.5g} V (limit {wf.output_limit_v:g} V)")
        self.r["max_B"].setText(f"{wf.max_B:.5g}" if math.isfinite(wf.max_B) else "none fits")
        self.r["max_A"].setText(f"{wf.max_drive_v:.5g} V for B = {wf.B:.4g}")
        theta = np.linspace(0.0, 2 * math.pi, PERIOD_POINTS)
        t_s = theta / (2 * math.pi * wf.freq_hz)
        self.drive_curve.setData(t_s, evaluate(wf.harmonics, theta))
        free = free_response_nm(wf.harmonics, d.beta, d.Q, d.drive_gain_nm_per_v)
        self.traj_curve.setData(t_s, evaluate(free, theta) * 1e-9)
        key = [("predicted", 1)]
        if d.target_nm is not None:
            self.target_curve.setData(t_s, evaluate(d.target_nm, theta) * 1e-9)
            key.append(("requested", 2))
        else:
            self.target_curve.setData([], [])
        plots.title_with_key(self.traj_plot, "Free trajectory:", key)
        self._show_next_switch()
        self._update_buttons()

    @Slot(object)
    def _clear_design(self, _err) -> None:
        self.design = None
        for lab in self.r.values():
            lab.setText("-")
        self.drive_curve.setData([], [])
        self.next_switch_label.setText("-")
        self._update_buttons()

    # -- generator --
    def _generator_holder(self) -> str | None:
        """Who holds the generator now (None: free, or no rig)."""
        if not self.session.connected:
            return None
        ownership = getattr(self.session.rig, "ownership", None)
        return None if ownership is None else ownership.holder_of("generator")

    def _update_buttons(self) -> None:
        connected = self.session.connected
        free = connected and not self._busy
        self.form.set_allowed(free and self.headroom_form.is_valid())
        if not connected:
            busy: str | None = "not connected"
        elif self._busy:
            busy = "the drive panel is loading, switching or sweeping: wait for it (STOP stops it)"
        else:
            busy = None
        self._explain_load(busy)
        explain_enabled(self.switch_button, busy or (None if self.queued is not None
                                                     else "nothing queued: Load next first"))
        on = self.readback is not None and self.readback.running
        if not (on or self.playing is not None):
            off_reason: str | None = "the drive is off"
        elif self.control is None:
            off_reason = "the drive playing was not started here: STOP switches any drive off"
        else:
            off_reason = None
        explain_enabled(self.stop_button, busy or off_reason)
        explain_enabled(self.play_button, busy or (None if self.plan is not None else "no sweep plan: Plan sweep first"))
        self._update_restore()

    def _explain_load(self, busy: str | None) -> None:
        """Load next's tooltip says why it is disabled (its state is the design form's)."""
        if busy is None and not self.headroom_form.is_valid():
            busy = f"{HEADROOM.label} is not valid"
        elif busy is None and not self.form.is_valid():
            err = self.form.error
            busy = f"the design is not valid ({err.field}: {err.limit})" if err is not None else "no valid design"
        explain_enabled(self.load_button, busy)

    def _update_restore(self) -> None:
        """Restore previous drive: enabled when a procedure changed the drive and nothing
        holds the generator; otherwise the tooltip says why not."""
        prev, source = self.previous, self._previous_source or "procedure"
        holder = self._generator_holder()
        if prev is None:
            reason = self._restore_note or "nothing to restore: no procedure has changed the drive"
        elif not self.session.connected:
            reason = "not connected"
        elif holder is not None:
            reason = f"{holder} holds the generator"
        elif self._busy:
            reason = "the drive panel is loading or switching"
        else:
            reason = None
        self.restore_button.setEnabled(reason is None)
        if reason is not None:
            self.restore_button.setToolTip(reason)
        elif prev == "off":
            self.restore_button.setToolTip(f"switch the drive off, as it was before the {source}")
        else:
            self.restore_button.setToolTip(f"play again what played before the {source}: {prev.describe()}")

    def _headroom_value(self) -> float:
        result = self.headroom_form.result
        return float(result) if self.headroom_form.is_valid() else float(HEADROOM.default)

    @Slot(object)
    def _on_headroom(self, _result) -> None:
        if self.control is not None and self.headroom_form.is_valid():
            self.control.gain_headroom = self._headroom_value()  # used at the next (re)start
        self._show_next_switch()
        self._update_buttons()

    def _drive_control(self, d: DriveDesign):
        from afm_lab.experiments.drive_control import DriveControl

        wf = d.waveform
        dc = self.control
        if dc is None or dc.rig is not self.session.rig or dc.sample_rate_hz != wf.sample_rate_hz:
            dc = DriveControl(self.session.rig, sample_rate_hz=wf.sample_rate_hz, n_samples=wf.n_samples,
                              gain_headroom=self._headroom_value())
            self.control = dc
        else:
            dc.gain_headroom = self._headroom_value()
        return dc

    def _restart_reason(self, d: DriveDesign) -> str | None:
        """Whether ``d`` would switch in phase-continuously, from the last read-back (no
        instrument call): None if so, else why it restarts the generator."""
        from afm_lab.experiments.drive_control import restart_reason

        pb, dc = self.readback, self.control
        if not self.session.connected or pb is None:
            return "no read-back from the generator"
        ours = pb.running and dc is not None and dc.current is not None
        rate = dc.sample_rate_hz if dc is not None else pb.sample_rate_hz
        return restart_reason(self.session.rig.generator.capabilities, ours, rate, pb.gain_v,
                              self._headroom_value(), d.waveform)

    def _show_next_switch(self) -> None:
        """The Design line: what loading the design being edited would do."""
        d, pb = self.design, self.readback
        tip = DESIGN_TIP
        if d is None:
            text = "-"
        elif pb is None or not pb.running:
            text = "Load next starts the drive with it"
        else:
            reason = self._restart_reason(d)
            peak = f"peak {d.waveform.peak_v * 1e3:.4g} mV, gain {pb.gain_v * 1e3:.4g} mV"
            if reason is None:
                text = f"phase-continuous switch ({peak})"
            else:
                text = f"Switch would restart the generator ({peak})"
                tip = f"Switch would restart the generator: {reason}\n{DESIGN_TIP}"
        self.next_switch_label.setText(text)
        self.next_switch_label.setToolTip(tip)

    def _running_loop(self):
        """The session's Z loop when it runs with the controller enabled (a restart holds it)."""
        loop = self.session.zloop
        if loop is not None and loop.running and loop.controller.enabled:
            return loop
        return None

    @Slot()
    def _enter_in_design(self) -> None:
        """Enter in a design field: check the design; while the drive plays, also Load
        next (it only queues: nothing audible changes until Switch). With the drive off
        Enter does not start it (a keypress should not switch the cantilever drive on)."""
        d = self.form.revalidate()
        if d is None:
            return
        if self.readback is not None and self.readback.running:
            self.load_next()
        else:
            self.status_message.emit(f"design checked: {d.describe()}; press Load next to start the drive")

    @property
    def loading(self) -> bool:
        """True while a drive load or switch runs on a worker."""
        return self._busy

    @Slot()
    def load_next(self) -> None:
        """Write the current design as the next waveform; if the drive is off the
        generator starts with it. A record that cannot switch in phase-continuously is
        kept for Switch, which restarts the generator (asking first)."""
        d = self.form.revalidate()
        if d is None or not self.session.connected or self._busy:
            return
        dc = self._drive_control(d)
        self._busy = True
        self._update_buttons()

        def work(ctx):
            return load_next(dc, d)

        job = self._submit(DRIVE_HOLDER, work, "drive load")
        if job is None:
            return
        job.succeeded.connect(lambda outcome: self._loaded(d, outcome))
        job.failed.connect(self._failed)
        job.done.connect(self._job_done)

    def _loaded(self, d: DriveDesign, outcome) -> None:
        kind, slot = outcome
        self._set_by = None
        if kind == "started":
            self.playing, self.queued = d, None
            self.status_message.emit(f"drive on: {d.describe()}")
        else:
            self.queued = d
            how = ("a phase-continuous switch at the record boundary" if slot is not None
                   else "a restart of the generator (it asks first)")
            self.status_message.emit(f"queued: {d.describe()} (press Switch: {how})")
        self._refresh_labels()

    def _ask_restart(self, reason: str, proceed) -> None:
        """Ask before a switch that restarts the generator: a non-modal box on top, so
        STOP, WITHDRAW and their keys work while it is open. ``proceed()`` runs on Yes if
        the generator still plays what it played when asked (read back); a STOP meanwhile
        closes the box (``_void_restart_question``) and nothing restarts."""
        loop = self._running_loop()
        box = QMessageBox(QMessageBox.Question, "Restart the generator?",
                          f"This switch restarts the generator: {reason}.", QMessageBox.Yes | QMessageBox.Cancel,
                          self)
        box.setObjectName("drive_restart_box")
        box.setInformativeText("The drive stops and starts again (a transient at the tip). "
                               + ("The Z loop is held during the restart and enabled again once the "
                                  "cantilever has settled." if loop is not None else "The Z loop is not running."))
        box.setDefaultButton(QMessageBox.Cancel)
        # Not modal: STOP, WITHDRAW and their keys must work while the question is open.
        box.setWindowModality(Qt.NonModal)
        box.setWindowFlag(Qt.WindowStaysOnTopHint, True)
        asked_on = _playing_key(self.readback)
        self._restart_void = ""

        def answered(_result) -> None:
            self.restart_box = None
            void = self._restart_void
            yes = box.clickedButton() is not None and box.standardButton(box.clickedButton()) == QMessageBox.Yes
            if yes and not void and _playing_key(self.read_back()) != asked_on:
                void = "the drive changed while the question was open"
            if yes and not void:
                proceed()
            elif void:
                self.status_message.emit(f"restart not done: {void}; nothing was restarted")
            else:
                self.status_message.emit("restart not done: the drive plays on unchanged")
            box.deleteLater()

        box.finished.connect(answered)
        self.restart_box = box
        self._restart_asked_on = asked_on
        box.show()

    def _void_restart_question(self, pb) -> None:
        """Close the restart question when the drive it was asked about no longer plays
        (STOP, WITHDRAW or a procedure changed it): a later Yes must not restart anything."""
        box = self.restart_box
        if box is None or _playing_key(pb) == self._restart_asked_on:
            return
        self._restart_void = ("the drive went off (STOP or a safe state) while the question was open"
                              if pb is None or not pb.running else "the drive changed while the question was open")
        box.done(QMessageBox.Cancel)

    def _playing_work(self, play):
        """The job body of a switch without restart: ``play(sleep)`` with a sleep on the
        rig's clock that honours the job's cancel; returns (what play returned, False)."""
        clock = self.session.rig.clock

        def work(ctx):
            def sleep(dt_s):
                ctx.check_cancel()
                clock.sleep(dt_s)
            return play(sleep), False
        return work

    def _holding_loop(self, play, q: float):
        """A worker's ``work(ctx)``: ``play(sleep)`` restarting the generator with the Z
        loop held (when it runs enabled), then, once the cantilever has settled (8Q
        cycles), enabled again. After a failure or a STOP the loop stays held (running)."""
        loop = self._running_loop()
        clock = self.session.rig.clock
        dc = self.control

        def work(ctx):
            def sleep(dt_s):
                ctx.check_cancel()
                clock.sleep(dt_s)

            if loop is not None:
                loop.hold()
            out = play(sleep)
            if loop is not None:
                sleep(dc.settle_s(q) if dc is not None else 0.0)
                if loop.running:
                    loop.enable()
            return out, loop is not None

        return work

    @Slot()
    def switch(self) -> None:
        """Play the queued waveform: the script trigger switches at the end of the current
        record (``DriveControl.switch``, the Z loop left running); when that needs a
        restart of the generator, ask first and hold the Z loop during it."""
        if self.queued is None or self.control is None or not self.session.connected or self._busy:
            return
        reason = self.control.queued_restart_reason
        if reason is not None:
            self._ask_restart(reason, self._run_switch)
            return
        self._run_switch()

    def _run_switch(self) -> None:
        if self.queued is None or self.control is None or not self.session.connected or self._busy:
            return
        dc = self.control
        restart = dc.switch_restarts

        def play(sleep):
            wf = dc.switch(sleep=sleep)
            log.info("switched to %s%s", wf.name, " (generator restarted)" if restart else " at the record boundary")
            return wf

        q = self.queued.Q
        self._busy = True
        self._update_buttons()
        if restart:
            work = self._holding_loop(play, q)
        else:
            work = self._playing_work(play)

        job = self._submit(DRIVE_HOLDER, work, "drive switch")
        if job is None:
            return
        job.succeeded.connect(lambda out: self._switched(restart, out[1]))
        job.failed.connect(self._failed)
        job.done.connect(self._job_done)
        self.queued_label.setText(f"{self.queued_label.text()} - switching...")

    def _switched(self, restart: bool = False, held: bool = False) -> None:
        self._set_by = None
        self.playing, self.queued = self.queued, None
        self._refresh_labels()
        if self.playing is not None:
            how = ("generator restarted" + ("; the Z loop was held during it and is enabled again" if held else "")
                   if restart else "phase-continuous switch")
            self.status_message.emit(f"now playing: {self.playing.describe()} ({how})")

    @Slot()
    def restore_previous(self) -> None:
        """Play again the drive that played before a procedure changed it (one click):
        a phase-continuous switch when it fits the gain, else a restart (asked first
        while the drive plays, the Z loop held); "off" switches the drive off."""
        prev = self.previous
        if prev is None or not self.session.connected or self._busy:
            return
        holder = self._generator_holder()
        if holder is not None:
            self.show_refusal(f"{holder} holds the generator (the drive cannot be restored)")
            return
        if prev == "off":
            dc = self.control
            self._busy = True
            self._update_buttons()
            job = self._submit(DRIVE_HOLDER, lambda ctx: dc.stop() if dc is not None else self.session.rig.generator.abort(),
                               "drive restore")
            if job is None:
                return
            job.succeeded.connect(lambda _r: self._restored("off"))
            job.failed.connect(self._failed)
            job.done.connect(self._job_done)
            return
        self._drive_control(prev)
        reason = self._restart_reason(prev)  # from the read-back: no instrument call here
        if reason is not None and self.readback is not None and self.readback.running:
            self._ask_restart(reason, lambda: self._run_restore(prev, restart=True))
        else:
            self._run_restore(prev, restart=reason is not None)

    def _run_restore(self, prev: DriveDesign, restart: bool) -> None:
        if not self.session.connected or self._busy:
            return
        dc = self._drive_control(prev)
        wf = prev.waveform

        def play(sleep):
            if dc.can_switch_continuously(wf):
                dc.queue(wf)
                dc.switch(sleep=sleep)
            else:
                dc.start(wf)
            return wf

        self._busy = True
        self._update_buttons()
        if restart:
            work = self._holding_loop(play, prev.Q)
        else:
            work = self._playing_work(play)

        job = self._submit(DRIVE_HOLDER, work, "drive restore")
        if job is None:
            return
        job.succeeded.connect(lambda _out: self._restored(prev))
        job.failed.connect(self._failed)
        job.done.connect(self._job_done)

    def _restored(self, prev) -> None:
        source = self._previous_source or "procedure"
        self._set_by = None
        self.previous = None
        self._restore_note = f"restored the drive of before the {source}"
        if prev == "off":
            self.playing = self.queued = None
            self.status_message.emit(f"restored: the drive is off, as before the {source}")
        else:
            self.playing, self.queued = prev, None
            self.status_message.emit(f"restored the drive of before the {source}: {prev.describe()}")
        self._refresh_labels()

    @Slot()
    def drive_off(self) -> None:
        if not self.session.connected or self.control is None:
            return
        dc = self.control
        self._busy = True
        job = self._submit(DRIVE_HOLDER, lambda ctx: dc.stop(), "drive off")
        if job is None:
            return
        job.succeeded.connect(lambda _r: self._off())
        job.failed.connect(self._failed)
        job.done.connect(self._job_done)

    def _off(self) -> None:
        self.playing = self.queued = None
        self._refresh_labels()
        self.status_message.emit("drive off")

    def _failed(self, exc) -> None:
        if isinstance(exc, InputError):
            self.form.mark_error(exc)  # same marking as validation
        text = f"drive: {exc}"
        loop = self.session.zloop
        if loop is not None and loop.running and not loop.controller.enabled:
            text += " (the Z loop stays held: enable it on the Z panel once the drive is right)"
        self.status_message.emit(text)
        self._refresh_labels()

    def _job_done(self) -> None:
        self._busy = False
        self._refresh_labels()

    def _submit(self, holder: str, work, name: str):
        """Run ``work`` as a job holding the generator (``_busy`` is already set); None
        when another job holds it: the refusal (one line naming the holder) is shown and
        whatever holds the generator goes on untouched."""
        dc = self.control

        def guarded(ctx):
            if dc is not None:  # its starts go through the job's lease (refused after STOP)
                dc.lease = ctx.lease
            try:
                return work(ctx)
            except Cancelled:
                raise
            except Exception as exc:
                if ctx.cancelled:  # STOP switched the generator off under the job: stopped, not broken
                    raise Cancelled(f"stopped ({exc})") from exc
                raise

        try:
            job = self.session.submit_holding(holder, ("generator",), guarded, name)
        except InstrumentBusy as exc:
            self._busy = False
            self.show_refusal(str(exc))
            self._update_buttons()
            return None
        self.busy_label.hide()
        self._update_buttons()
        return job

    def show_refusal(self, text: str) -> None:
        """One line saying who holds the generator (the panel's error line and the status bar)."""
        self.busy_label.setText(text)
        self.busy_label.show()
        self.status_message.emit(text)

    @Slot()
    def _poll_generator(self) -> None:
        """Follow the generator (``READBACK_HZ``): the Playing / Queued lines show what it
        reports; when something switched the drive off (STOP, a procedure's safe state)
        the panel forgets what it had loaded. A hidden tab is not polled (no instrument
        traffic for nobody); it reads back when shown."""
        if self.isVisible() or self.restart_box is not None:
            self._refresh_labels()

    def showEvent(self, event) -> None:  # noqa: N802 - Qt name
        super().showEvent(event)
        self._refresh_labels()

    @Slot(object, str)
    def _on_drive_set_elsewhere(self, dc, source: str) -> None:
        """A procedure played its own drive: follow its DriveControl (slots, gain), say
        what it changed (status bar) and offer to restore what played before it."""
        before = self._held_before if self._hold_seen else self._free_drive
        self._hold_seen, self._held_before = False, None
        self.control = dc
        self.queued = None
        wf = dc.playing
        self._set_by = (dc.playing_slot, source)
        if wf is None:
            self.playing = None
        else:
            d = self.design
            q = d.Q if d else THESIS_MODEL.q
            gain = d.drive_gain_nm_per_v if d else LAB.drive_gain_nm_per_v
            try:
                f0 = float(self.f["resonance_hz"].value())
            except InputError:
                f0 = LAB.resonance_hz
            self.playing = DriveDesign("biharmonic", wf, wf.freq_hz / f0, q, gain)
        now = "the drive is off" if wf is None else "now " + _drive_text(wf.info())
        if before is None:
            self.previous = None
            self._restore_note = f"the drive before the {source} was not set from this panel: nothing to restore"
            self.status_message.emit(f"the {source} set the drive: {now}")
        elif (before == "off" and wf is None) or (
                isinstance(before, DriveDesign) and wf is not None and _same_drive(before.waveform.info(), wf.info())):
            self.previous = None
            self._restore_note = f"the {source} left the drive as it was: nothing to restore"
            self.status_message.emit(f"the {source} left the drive as it was ({now})")
        else:
            self.previous, self._previous_source = before, source
            was = "off" if before == "off" else before.describe()
            text = f"the {source} changed the drive: {now} (before: {was}; Restore previous drive plays that again)"
            # After the procedure's own "completed" line, which is sent right after this signal.
            QTimer.singleShot(0, lambda: self.status_message.emit(text))
        self._refresh_labels()

    @Slot(dict)
    def _on_lab_values(self, values: dict) -> None:
        """Tuning results become the design entries (resonance, Q, drive, gain)."""
        for key, value in values.items():
            if key in self.f:
                self.f[key].set_text(f"{float(value):.7g}")  # measured values: 7 digits are plenty
        self.form.revalidate()

    def read_back(self):
        """The generator's ``playback()`` (None without a rig); the Playing line says why
        when the generator cannot tell."""
        if not self.session.connected:
            self.readback = None
            return None
        try:
            self.readback = self.session.rig.generator.playback()
        except (InstrumentError, NotImplementedError, AttributeError) as exc:
            self.readback = None
            self.playing_label.setText(f"generator read-back unavailable: {exc}")
            self.queued_label.setText("unknown")
        return self.readback

    def _follow_holder(self, pb) -> None:
        """Keep what played while the generator was last free (the drive a Restore goes
        back to); when another job takes the generator, freeze that until it is done."""
        holder = self._generator_holder()
        if holder is not None and holder not in (DRIVE_HOLDER, SWEEP_HOLDER):
            if not self._hold_seen:
                self._hold_seen, self._held_before = True, self._free_drive
            return
        if holder is not None or self._busy:
            return
        if not pb.running:
            known = "off" if self.playing is None else None
        elif self.playing is not None and _same_drive(pb.playing_info, self.playing.waveform.info()):
            known = self.playing
        else:
            known = None
        if known is not None and self._hold_seen:
            self._hold_seen, self._held_before = False, None  # the job left the drive as the panel knew it
        self._free_drive = known

    def _draw_playing(self, pb) -> None:
        """One period of what the generator plays (its read-back harmonics, dashed)."""
        info = pb.playing_info if pb is not None and pb.running else None
        if info == self._playing_drawn:
            return
        self._playing_drawn = info
        harmonics = (info or {}).get("harmonics")
        if not harmonics or "freq_hz" not in info:
            self.playing_curve.setData([], [])
        else:
            theta = np.linspace(0.0, 2 * math.pi, PERIOD_POINTS)
            self.playing_curve.setData(theta / (2 * math.pi * float(info["freq_hz"])), evaluate(harmonics, theta))
        self._title_drive_plot()

    def _title_drive_plot(self) -> None:
        key = [("design", 0), ("playing" if self._playing_drawn else "nothing playing", 3)]
        plots.title_with_key(self.drive_plot, "One period:", key)

    def _refresh_labels(self) -> None:
        """Playing / Queued from the generator's read-back (never from what was asked)."""
        pb = self.read_back()
        if pb is None:
            if not self.session.connected:
                self.playing_label.setText("generator reports: nothing (not connected)")
                self.queued_label.setText("none")
            self._void_restart_question(None)
            self._draw_playing(None)
            self._update_buttons()
            return
        self._follow_holder(pb)
        self._void_restart_question(pb)
        if not pb.running:
            self.playing_label.setText("generator reports: off")
            self.queued_label.setText("none")
            self.queued_label.setToolTip(QUEUED_TIP)
            if not self._busy:  # switched off elsewhere (STOP, a procedure's safe state)
                self.playing = self.queued = None
        else:
            playing = "generator reports: " + describe_record(pb.playing_info, pb.playing)
            if self._set_by is not None and self._set_by[0] is not None and self._set_by[0].lower() == (pb.playing or "").lower():
                playing += f", set by {self._set_by[1]}"
            self.playing_label.setText(playing)
            # One or two short lines (the panel is narrow at 1024 x 768); the details on hover.
            tip = QUEUED_TIP
            if pb.queued is None:
                queued = "none"
            elif pb.queued_info and _same_drive(pb.queued_info, pb.playing_info):
                queued = f"the same drive (record {pb.queued})"
            else:
                queued = describe_record(pb.queued_info, pb.queued)
                if self.queued is not None:
                    queued += ": phase-continuous Switch"
                    tip = ("Switch is a phase-continuous switch at the record boundary (the Z loop keeps "
                           "running)\n" + QUEUED_TIP)
            reason = self.control.queued_restart_reason if self.queued is not None and self.control is not None else None
            if reason is not None:
                # Written nowhere yet: Switch restarts the generator with it.
                queued = f"{self.queued.describe()}: Switch restarts the generator"
                tip = f"loaded, not written: Switch restarts the generator with it: {reason}\n{QUEUED_TIP}"
            self.queued_label.setText(queued)
            self.queued_label.setToolTip(tip)
        self._draw_playing(pb)
        self._show_next_switch()
        self._update_buttons()

    def _on_rig_changed(self) -> None:
        self.control = None
        self._set_by = None
        self.playing = self.queued = None
        self.previous = self._free_drive = self._held_before = None
        self._hold_seen = False
        self._refresh_labels()
        self.form.revalidate()

    # -- sweep plan --
    def _plan_from_values(self, v: dict):
        d = self.design
        rate = d.waveform.sample_rate_hz if d else DEFAULT_RATE_HZ
        n = d.waveform.n_samples if d else DEFAULT_SAMPLES
        q = d.Q if d else THESIS_MODEL.q
        return plan_sweep(v["start_hz"], v["stop_hz"], v["step_hz"], v["direction"], sample_rate_hz=rate,
                          n_samples=n, Q=q, point_overhead_s=self.point_overhead_s,
                          **({"memory_samples": generator_limits(self.session)["memory_samples"]}
                             if self.session.connected else {}))

    @Slot()
    def make_plan(self) -> None:
        plan = self.plan_form.revalidate()
        if plan is None:
            return
        self.plan = plan
        pts = plan.points
        self.plan_table.setRowCount(len(pts))
        for row, p in enumerate(pts):
            for col, text in enumerate((str(p.index), p.leg, f"{p.freq_hz:.3f}", f"{p.freq_error_hz:+.3g}",
                                        f"{p.total_s * 1e3:.3g}")):
                self.plan_table.setItem(row, col, QTableWidgetItem(text))
        self.plan_summary.setStyleSheet("")
        self.plan_summary.show()
        self.plan_summary.setText(self._plan_text(plan))
        self.status_message.emit(f"sweep plan: {len(pts)} points, {plan.total_s:.3g} s")
        self._update_buttons()

    @Slot()
    def play_sweep(self) -> None:
        """Step the drive through the plan: each point is switched in at a record boundary
        (``DriveControl.set``) and held for its settle + acquisition time."""
        d = self.form.revalidate()
        plan = self.plan
        if plan is None or d is None or not self.session.connected or self._busy:
            return
        if d.mode == "trajectory":
            self.status_message.emit("sweeps play the single or bi-harmonic drive; choose that mode")
            return
        dc = self._drive_control(d)
        drive_v, b = d.waveform.drive_v, d.waveform.B
        self._busy = True
        self._update_buttons()

        def work(ctx):
            clock = self.session.rig.clock
            n = len(plan.points)

            def sleep(dt_s):
                ctx.check_cancel()
                clock.sleep(dt_s)

            def report(done, elapsed_s, remaining_s, p):
                self._sweep_eta = (done, elapsed_s, remaining_s)
                text = (f"{p.leg} {p.freq_hz:.1f} Hz ({done + 1}/{n})" if done < n
                        else f"sweep done at {p.freq_hz:.1f} Hz")
                ctx.report(done / n, text)

            t0 = time.perf_counter()
            last = run_sweep(plan, lambda p: dc.set(p.requested_hz, drive_v, b, sleep=sleep), clock,
                             report=report, check=ctx.check_cancel)
            # What a point costs beyond its records, for the next plan's total.
            extra = (time.perf_counter() - t0 - plan.play_s) / n - plan.record_s
            self.point_overhead_s = max(extra, 0.0)
            return last

        log.info("sweep: %d points %g..%g Hz, A=%.4g V, B=%.4g", len(plan.points), plan.start_hz, plan.stop_hz,
                 drive_v, b)
        job = self._submit(SWEEP_HOLDER, work, "drive sweep")
        if job is None:
            return
        self.sweep_job = job
        self._sweep_eta = None
        self.plan_progress.bind(job)
        # After bind: this slot runs after the box's own, so its time line is the one shown.
        job.progress.connect(self._show_sweep_eta)
        job.succeeded.connect(lambda wf: self._swept(d, wf))
        job.failed.connect(self._failed)
        job.done.connect(lambda: self._sweep_ended(d, dc))

    def _plan_text(self, plan) -> str:
        return (f"{len(plan.points)} points, resolution {plan.resolution_hz:g} Hz, settle {plan.settle_cycles} "
                f"cycles; planned total {_seconds(plan.total_s)} "
                f"({plan.point_overhead_s * 1e3:.0f} ms per point switching)")

    def _show_sweep_eta(self, *_args) -> None:
        """Elapsed / remaining of the sweep, from the points done (``SweepPlan.remaining_s``)."""
        eta, plan = self._sweep_eta, self.plan
        if eta is None or plan is None:
            return
        done, elapsed_s, left_s = eta
        self.plan_progress.eta.setText(f"{_seconds(elapsed_s)} elapsed / {_seconds(left_s)} remaining "
                                       f"({done}/{len(plan.points)} points)")

    def _sweep_ended(self, d: DriveDesign, dc) -> None:
        """However the sweep ended (done, cancelled, failed), the point it left playing
        is this panel's drive: a procedure started next can be undone back to it."""
        self._busy = False
        wf = dc.playing  # the last point set, None when the generator is off
        if wf is not None and (self.playing is None or self.playing.waveform is not wf):
            self._set_by = None
            self.playing = DriveDesign(d.mode, wf, wf.freq_hz / d.waveform.freq_hz * d.beta, d.Q,
                                       d.drive_gain_nm_per_v)
            self.queued = None
        self._refresh_labels()

    def _swept(self, d: DriveDesign, wf) -> None:
        self._set_by = None
        self.playing = DriveDesign(d.mode, wf, wf.freq_hz / d.waveform.freq_hz * d.beta, d.Q, d.drive_gain_nm_per_v)
        self.queued = None
        self._refresh_labels()

    # -- lifecycle --
    def start_live(self, demo: bool = False) -> None:
        """On the virtual AFM, switch the default drive on so the microscope is live;
        ``demo`` (screenshot mode) also plans the default sweep (nothing is played)."""
        if self.playing is None and self.form.is_valid():
            self.load_next()
        if demo and self.plan is None:
            self.make_plan()

    def shutdown(self) -> None:
        self._poll.stop()
