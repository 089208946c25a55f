"""Z control panel: PI or transfer-function controller, filter time constant, period and
reference; start / enable / hold / stop (holding Z); operator steps up and down in nm;
live strip charts of the error, the filtered error and the Z output in V and nm
(refreshed at 10 Hz from the newest ticks of the loop's history, ``ZLoop.history(last_n=...)``,
so the cost does not grow with the run); loop health (period, jitter, overruns) and
the Z resolution of the chain (eq. 16).

The controller and the deadline-timed loop are ``afm_lab.zcontrol``; the loop runs in its
own thread, the panel only reads its history on a timer. The present Z is the rig's
read-back (``Rig.z_output_v``) and nothing else: "unknown" when the DAQ cannot tell, and
then Start loop asks for the starting Z. While a procedure has borrowed the loop (the
approach, the series), the operator's actions on it are refused with one line naming
the procedure (``Lease.require``).

Changes while the loop runs: *Apply* (or Enter in a controller entry) hands the
controller the entries describe to the running loop (``ZLoop.set_controller``: bumpless,
at the next tick); with the loop off, Enter only validates. The controller IN EFFECT
(from ``ZLoop.status()``) is shown under the entries, and an entry that differs from it
is marked "edited, not applied" (italic on yellow, the value in effect in its tooltip):
nothing is shown as if it were in effect when it is not.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from dataclasses import dataclass

from PySide6.QtCore import QTimer, Slot
from PySide6.QtWidgets import QComboBox, QGridLayout, QGroupBox, QLabel, QWidget

from afm_lab.config.limits import DAQ_6221, Z_CHAIN
from afm_lab.config.params import describe, param
from afm_lab.errors import Cancelled, InputError, InstrumentBusy, InstrumentError
from afm_lab.ui import plots
from afm_lab.ui.fields import ValidatedForm, number_field_from
from afm_lab.ui.widgets import (Panel, column, error_label, explain_enabled, form_group, hbox, make_button, panel_layout,
                                vsplit)
from afm_lab.zcontrol import ZController, ZLoop, new_zloop, pi_gains_or_default, z_nm_per_daq_v, z_resolution_nm
from afm_lab.zcontrol.resolution import daq_lsb_v
from afm_lab.zcontrol.settings import ZLoopSettings, ZStepSettings

log = logging.getLogger("afm_lab.ui.z")

#: Strip-chart refresh, Hz (10 Hz or more looks live to the operator).
CHART_HZ = 10.0
#: Time windows the strip charts can show, seconds (0 = everything recorded).
WINDOWS_S = {"10 s": 10.0, "30 s": 30.0, "2 min": 120.0, "10 min": 600.0, "all": 0.0}

#: Loop-health labels are refreshed every this many chart refreshes (2 Hz at 10 Hz).
HEALTH_EVERY = 5

#: The controller entries' descriptions (defaults, units, tooltips), shared with ``afm-lab zloop``.
Z_FIELDS = {d.name: d for d in describe(ZLoopSettings)}
#: Entries that describe the controller: Enter in one applies them to a running loop.
CONTROLLER_KEYS = ("kp", "ki", "num", "den", "period_s", "filter_tau_s", "reference_v")
#: Look of an entry that differs from the controller in effect ("edited, not applied").
EDITED_STYLE = "QLineEdit { font-style: italic; background: #fff4b8; }"
EDITED_COMBO_STYLE = "QComboBox { font-style: italic; background: #fff4b8; }"

#: Loop-health times are shown to this resolution (s): below a microsecond a software
#: loop's timing is float noise, not jitter.
HEALTH_RESOLUTION_S = 1e-6

#: The operator step entry's description.
STEP_FIELD = describe(ZStepSettings)[0]


@dataclass(frozen=True)
class ZStartSettings:
    """Where a loop starts when the DAQ cannot report its present Z output."""

    z_start_v: float | None = param(None, unit="V", label="Starting Z", kind="float",
                                    help="Z command (DAQ volts) the loop starts from; asked for only when the DAQ "
                                         "cannot report its present Z output",
                                    none_means="the DAQ's read-back of the present Z")


#: The starting-Z entry's description.
Z_START_FIELD = describe(ZStartSettings)[0]


def ms_text(t_s: float) -> str:
    """A loop-health time in ms, rounded to ``HEALTH_RESOLUTION_S`` ("-" when not finite)."""
    if not math.isfinite(t_s):
        return "-"
    return f"{round(t_s / HEALTH_RESOLUTION_S) * HEALTH_RESOLUTION_S * 1e3:.3g} ms"


def z_text(z_v: float, nm_per_v: float) -> str:
    """A Z command as ``+1.25 V = +500 nm``; below half a DAQ code it is 0 (float noise:
    the DAQ cannot output it)."""
    if abs(z_v) < daq_lsb_v() / 2:
        z_v = 0.0
    return f"{z_v:+.5g} V = {z_v * nm_per_v:+.4g} nm"


def history_ticks(window_s: float, period_s: float) -> int | None:
    """Ticks to ask ``ZLoop.history(last_n=...)`` for so that a strip-chart window of
    ``window_s`` is covered (a margin of two ticks); None for "all" (``window_s`` <= 0)."""
    if window_s <= 0:
        return None
    return int(math.ceil(window_s / period_s)) + 2


def _same(a, b) -> bool:
    """Equal settings values (numbers to 1e-9 relative, lists element-wise, None)."""
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        a_l, b_l = list(np.ravel(a)), list(np.ravel(b))
        return len(a_l) == len(b_l) and all(_same(x, y) for x, y in zip(a_l, b_l))
    return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-15)


def edited_entries(entered: dict, in_effect: dict, kind: str) -> dict[str, object]:
    """The controller entries whose value differs from the controller in effect:
    ``{key: value in effect}``. ``entered``: the settings the entries give
    (``ZController.settings()`` of the validated entries, or the entries parsed one by
    one, missing where they do not parse); ``kind`` "pi" or "tf" (the hidden entries of
    the other kind are not compared)."""
    keys = ["period_s", "filter_tau_s", "reference_v", "polarity"]
    keys += ["kp", "ki"] if kind == "pi" else ["num", "den"]
    return {k: in_effect.get(k) for k in keys if k in entered and not _same(entered[k], in_effect.get(k))}


def controller_from_values(v: dict) -> ZController:
    """Build (and so validate) the controller the entries describe. Empty kp and ki are
    the chain's PI gains for the filter tau (one of them alone is refused, naming the
    other: ``pi_gains_or_default``); an empty num or den is the PI controller's
    (kp, ki) over (1, 0) (``ZLoopSettings``)."""
    kw = dict(filter_tau_s=v["filter_tau_s"], reference_v=v["reference_v"], polarity=int(v["polarity"]))
    if v["kind"] == "pi":  # the transfer-function entries are hidden and unused: not read
        kp, ki = _pi_gains(v)
        return ZController.from_pi(kp, ki, v["period_s"], **kw)
    num, den = (Z_FIELDS[k].parse(v[k]) for k in ("num", "den"))
    if num is None:
        # An empty num is kp + ki/s: the (hidden) PI entries are read, an error in them
        # is shown at the num entry the operator sees.
        try:
            num = _pi_gains(v)
            ZController.from_pi(*num, v["period_s"], **kw)  # the gains' own checks (kp >= 0, ...)
        except InputError as exc:
            if str(exc.field) not in ("kp", "ki"):
                raise
            raise InputError("num", v["num"], f"empty num(s) is the PI controller, but {exc}") from None
    den = (1.0, 0.0) if den is None else den
    return ZController.from_tf(num, den, v["period_s"], **kw)


def _pi_gains(v: dict) -> tuple[float, float]:
    """kp, ki from the entries (both empty: the chain's gains for the filter tau)."""
    kp, ki = (Z_FIELDS[k].parse(v[k]) for k in ("kp", "ki"))
    return pi_gains_or_default(kp, ki, filter_tau_s=v["filter_tau_s"])


class ZPanel(Panel):
    """Run the Z drift loop and watch it."""

    title = "Z control"

    def __init__(self, session, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.session = session
        self._last_ticks = -1
        self._refreshes = 0
        self._nm_per_v = z_nm_per_daq_v()

        self.kind = QComboBox(self)
        self.kind.setObjectName("z_kind")
        self.kind.addItem("PI: kp + ki/s", "pi")
        self.kind.addItem("Transfer function num(s)/den(s)", "tf")
        self.kind.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
        self.kind.setMinimumContentsLength(10)
        self.polarity = QComboBox(self)
        self.polarity.addItem("+1 (error < 0 retracts)", 1)
        self.polarity.addItem("-1 (inverted chain)", -1)
        self.f = {name: number_field_from(d) for name, d in Z_FIELDS.items()}
        self.form_error = error_label(self)
        self.effect_label = QLabel("In effect: no loop running", self)
        self.effect_label.setObjectName("z_in_effect")
        self.effect_label.setWordWrap(True)
        self.effect_label.setToolTip("the controller the running loop uses now (its status); entries that differ "
                                     "are marked 'edited, not applied' until Apply")
        self._tips = {k: f.edit.toolTip() for k, f in self.f.items()}
        self._polarity_tip = self.polarity.toolTip()
        self._effect: dict | None = None  # settings of the controller in effect (loop running)
        self._effect_pending = False  # an Apply waits for the loop's next tick
        self.edited: dict[str, object] = {}  # entries marked "edited, not applied": value in effect
        ctl_box = form_group("Controller", [
            ("Controller", self.kind),
            *((Z_FIELDS[key].label, self.f[key]) for key in (
                "kp", "ki", "num", "den", "period_s", "filter_tau_s", "reference_v")),
            ("Polarity", self.polarity), self.form_error, self.effect_label], self)
        self.ctl_rows = ctl_box.layout()

        self.start_button = make_button("Start &loop", self, self.start_loop, "z_start",
                                        "start the loop thread with these settings (bumpless from the present Z)")
        self.apply_button = make_button("&Apply", self, self.apply_live, "z_apply",
                                        "put the entered gains, filter and reference in effect in the running loop, "
                                        "bumplessly at its next tick (Enter in an entry does the same)")
        self.enable_button = make_button("&Enable", self, self.enable, "z_enable",
                                         "close the loop again: the controller follows the error from the held Z")
        self.hold_button = make_button("H&old", self, self.hold, "z_hold",
                                       "freeze the controller output (Z stays where it is; the loop keeps running)")
        self.stop_button = make_button("Sto&p (hold Z)", self, self.stop_loop, "z_stop",
                                       "stop the loop thread, holding Z at its last output")
        self.state_label = QLabel("no loop", self)
        self.state_label.setObjectName("z_state")
        self.z_start = number_field_from(Z_START_FIELD)
        self.z_start.setObjectName("z_start_v")
        self.z_start_label = QLabel(Z_START_FIELD.label, self)
        self.z_start_label.setToolTip(Z_START_FIELD.help_text())
        self.busy_label = error_label(self)
        self.busy_label.setObjectName("z_busy")
        self.busy_label.hide()
        grid = QGridLayout()
        grid.addWidget(self.start_button, 0, 0)
        grid.addWidget(self.apply_button, 0, 1)
        grid.addWidget(self.enable_button, 1, 0)
        grid.addWidget(self.hold_button, 1, 1)
        grid.addWidget(self.stop_button, 2, 0, 1, 2)
        grid.addWidget(self.state_label, 3, 0, 1, 2)
        grid.addWidget(self.z_start_label, 4, 0)
        grid.addWidget(self.z_start, 4, 1)
        grid.addWidget(self.busy_label, 5, 0, 1, 2)
        loop_box = QGroupBox("Loop", self)
        loop_box.setLayout(grid)

        self.step = number_field_from(STEP_FIELD)
        # No tooltip of their own (the labels say it): a tooltip on them says why they are disabled.
        self.step_up = make_button("Step &up (towards tip)", self, lambda: self.apply_step(+1), "z_step_up")
        self.step_down = make_button("Step &down", self, lambda: self.apply_step(-1), "z_step_down")
        self.step_total = QLabel("total step 0 nm", self)
        step_box = form_group("Operator step", [(STEP_FIELD.label, self.step), [self.step_up, self.step_down],
                                                self.step_total], self)

        self.h = {k: QLabel("-", self) for k in ("ticks", "period", "jitter", "overruns", "compute", "saturation",
                                                  "fault", "output", "resolution")}
        self.h["resolution"].setText(f"{z_resolution_nm():.4g} nm (eq. 16: {DAQ_6221.resolution_bits}-bit DAQ, "
                                     f"x{Z_CHAIN.hv_amplifier_gain:g}, {Z_CHAIN.piezo_extension_nm / 1e3:.3g} µm)")
        for lab in self.h.values():
            lab.setWordWrap(True)
        health_box = form_group("Loop health", [
            (label, self.h[key]) for key, label in (
                ("ticks", "Ticks"), ("period", "Period"), ("jitter", "Jitter"), ("overruns", "Overruns"),
                ("compute", "Compute"), ("saturation", "Saturation"), ("fault", "Fault"),
                ("output", "Present Z (read back)"), ("resolution", "Z resolution"))],
                                self)
        self.h["output"].setObjectName("z_present")
        self.h["saturation"].setObjectName("z_saturation")
        self.h["fault"].setObjectName("z_fault")
        self.present_z_v: float | None = None  # the last read-back, None when unknown

        # strip charts
        self.window = QComboBox(self)
        self.window.addItems(list(WINDOWS_S))
        self.window.setCurrentText("30 s")
        # The key is in the title: the curves fill the view, a legend box would cover them.
        self.err_plot = plots.make_plot(self, "", "error", None, "V")
        plots.title_with_key(self.err_plot, "RMS error signal:", (("error", 0), ("filtered error", 1)))
        self.err_curve = self.err_plot.plot(pen=plots.pen(0, 1), name="error")
        self.ferr_curve = self.err_plot.plot(pen=plots.pen(1, 2), name="filtered error")
        self.zv_plot = plots.make_plot(self, "", "Z command", None, "V", title="Z output (DAQ volts)")
        self.zv_curve = self.zv_plot.plot(pen=plots.pen(2, 2))
        self.znm_plot = plots.make_plot(self, "time, relative to the latest tick", "Z extension", "s", "nm",
                                        title="Z output (+ = sample towards the tip)")
        self.znm_plot.getAxis("left").enableAutoSIPrefix(False)  # nm as the operator reads Z, also when empty
        self.znm_curve = self.znm_plot.plot(pen=plots.pen(3, 2))
        for p in (self.err_plot, self.zv_plot):
            p.setXLink(self.znm_plot)
        top = hbox(QLabel("Window:", self), self.window)
        top.addStretch(1)
        self.chart_splitter = vsplit(self, self.err_plot, self.zv_plot, self.znm_plot)
        charts = column(self, top, self.chart_splitter, stretch=False)

        self.splitter = panel_layout(self, (column(self, ctl_box), column(self, loop_box, step_box, health_box)),
                                     charts, [320, 320, 700])

        self.form = ValidatedForm(self.f, controller_from_values, guarded=[self.start_button],
                                  form_error=self.form_error,
                                  extra=lambda: {"kind": self.kind.currentData(),
                                                 "polarity": self.polarity.currentData()}, parent=self)
        self.kind.currentIndexChanged.connect(self._on_kind)
        self.polarity.currentIndexChanged.connect(self.form.schedule)
        # the marks are redrawn after each validation (which clears the entries' styles)
        self.form.validated.connect(self._mark_edited)
        self.form.invalidated.connect(self._mark_edited)
        self.form.validated.connect(lambda *_: self._update_buttons())  # Start says why it is disabled
        self.form.invalidated.connect(lambda *_: self._update_buttons())
        for key in CONTROLLER_KEYS:
            self.f[key].edit.returnPressed.connect(self.on_return)
        self.step_form = ValidatedForm({"dz_nm": self.step}, self._validate_step,
                                       guarded=[self.step_up, self.step_down], aliases={"step_v": "dz_nm"},
                                       parent=self)
        self.step_form.validated.connect(lambda *_: self._update_buttons())
        self.step_form.invalidated.connect(lambda *_: self._update_buttons())

        self._timer = QTimer(self)
        self._timer.setInterval(int(1000 / CHART_HZ))
        self._timer.timeout.connect(self.refresh)
        self._timer.start()
        session.zloop_changed.connect(self._on_loop_changed)
        session.snapshot_sections["zloop"] = self.snapshot
        self._on_kind()
        self.step_form.revalidate()
        self.read_present_z()
        self._update_buttons()

    # -- persistence --
    def persistent(self):
        return {"kind": self.kind, "polarity": self.polarity, "window": self.window, "splitter": self.splitter,
                "chart_splitter": self.chart_splitter, "step": self.step, **self.f}

    def restore_state(self, settings) -> None:
        super().restore_state(settings)
        self._on_kind()
        self.step_form.revalidate()

    def snapshot(self) -> dict:
        loop = self.loop
        if loop is None:
            return {"running": False}
        return {"running": loop.running, "controller": loop.controller.settings(),
                "enabled": loop.controller.enabled, "step_v": loop.controller.step_v,
                "last_output_v": loop.controller.last_output_v, "health": loop.health()}

    @property
    def loop(self) -> ZLoop | None:
        return self.session.zloop

    # -- form --
    def _on_kind(self, *_args) -> None:
        pi = self.kind.currentData() == "pi"
        for key in ("kp", "ki"):
            self.ctl_rows.setRowVisible(self.f[key], pi)
        for key in ("num", "den"):
            self.ctl_rows.setRowVisible(self.f[key], not pi)
        self.form.revalidate()

    def _validate_step(self, v: dict) -> float:
        dz = v["dz_nm"]
        if not dz > 0:
            raise InputError("dz_nm", dz, "a step size > 0 nm (use Step up / Step down for the sign)")
        ctl = self.loop.controller if self.loop is not None else self.form.result
        if ctl is not None:
            try:
                ctl.check_step_v(dz / self._nm_per_v)
            except InputError as exc:  # the controller speaks volts; the entry is in nm
                lo, hi = ctl.output_limits_v
                raise InputError("dz_nm", dz, f"|step| <= {(hi - lo) * self._nm_per_v:.6g} nm (the Z output span)",
                                 exc.limit) from None
        return dz

    def _update_buttons(self) -> None:
        loop = self.loop
        running = loop is not None and loop.running
        connected = self.session.connected
        self.form.set_allowed(connected and not running)
        if not running and self._effect is not None:
            self._show_effect(None)
        # Every disabled button says why (its tooltip), the normal tooltip back once enabled.
        off = None if running else ("not connected" if not connected else
                                    "no loop running: Start loop first" if loop is None else
                                    "the loop is stopped (Z held): Start loop first")
        enabled = running and loop.controller.enabled
        explain_enabled(self.apply_button, None if running else "no loop running: Start loop applies the entries")
        explain_enabled(self.enable_button, off or ("the loop is enabled already" if enabled else None))
        explain_enabled(self.hold_button, off or (None if enabled else "the loop is held already: Enable closes it"))
        explain_enabled(self.stop_button, off)
        self.step_form.set_allowed(running)
        step_err = self.step_form.error
        step_why = off or (f"the step is not valid: {step_err.limit}" if step_err is not None else
                           None if self.step_form.is_valid() else "no valid step entered")
        for button in (self.step_up, self.step_down):
            explain_enabled(button, step_why)
        if running:
            start_why: str | None = "the loop runs: Apply puts changed entries in effect"
        elif not connected:
            start_why = "not connected"
        elif self.form.error is not None:
            start_why = f"the controller entries are not valid ({self.form.error.field}: {self.form.error.limit})"
        else:
            start_why = None if self.form.is_valid() else "the controller entries are not checked yet"
        explain_enabled(self.start_button, start_why)
        if loop is None:
            self.state_label.setText("no loop")
        elif running:
            self.state_label.setText("running, " + ("enabled" if loop.controller.enabled else "held"))
        elif getattr(loop, "fault", None):
            self.state_label.setText(f"stopped by a fault, Z held: {loop.fault}")
        else:
            self.state_label.setText("stopped, Z held where it was")
        # Asked for only when the DAQ cannot say where Z is (a bumpless start needs it).
        ask = connected and not running and self.present_z_v is None
        self.z_start_label.setVisible(ask)
        self.z_start.setVisible(ask)

    def show_controller(self, ctl) -> None:
        """Show a controller's settings in the entries (the session's loop may come from a
        procedure, e.g. the approach's hand-over with its own reference)."""
        st = ctl.settings()
        pi = st.get("kp") is not None and st.get("ki") is not None
        self.kind.setCurrentIndex(self.kind.findData("pi" if pi else "tf"))
        if pi:
            self.f["kp"].set_text(f"{st['kp']:.10g}")
            self.f["ki"].set_text(f"{st['ki']:.10g}")
        else:
            self.f["num"].set_text(", ".join(f"{v:.10g}" for v in st["num"]))
            self.f["den"].set_text(", ".join(f"{v:.10g}" for v in st["den"]))
        for key in ("period_s", "filter_tau_s", "reference_v"):
            self.f[key].set_text(f"{st[key]:.10g}")
        self.polarity.setCurrentIndex(self.polarity.findData(int(st["polarity"])))
        self.form.revalidate()

    # -- actions --
    def read_present_z(self) -> float | None:
        """The rig's read-back of the Z output (``Rig.z_output_v``), None when the DAQ
        cannot tell (or no rig); shown as the present Z."""
        z_v = None
        if self.session.connected:
            try:
                z_v = float(self.session.rig.z_output_v())
            except (InstrumentError, NotImplementedError, AttributeError):
                z_v = None
        self.present_z_v = z_v
        if z_v is None:
            self.h["output"].setText("unknown (the DAQ cannot report it)" if self.session.connected else "-")
        else:
            self.h["output"].setText(z_text(z_v, self._nm_per_v))
        return z_v

    def _require(self, action: str) -> bool:
        """False (and one line naming the holder) while a procedure has borrowed the loop."""
        loop = self.loop
        lease = loop.lease if loop is not None else None
        if lease is None:
            return True
        try:
            lease.require(action)
        except InstrumentBusy as exc:
            self._refuse(str(exc))
            return False
        return True

    def _refuse(self, text: str) -> None:
        self.busy_label.setText(text)
        self.busy_label.show()
        self.status_message.emit(text)

    @Slot()
    def start_loop(self) -> None:
        """Start a loop with the entered controller, bumplessly from the present Z (the
        rig's read-back; the Starting Z entry when the DAQ cannot tell)."""
        ctl = self.form.revalidate()
        if ctl is None or not self.session.connected:
            return
        if self.loop is not None and self.loop.running:
            return
        rig = self.session.rig
        z_start = None
        if self.read_present_z() is None:
            try:
                z_start = Z_START_FIELD.parse(self.z_start.text())
            except InputError as exc:
                self.z_start.mark_invalid(exc.limit)
                return
            if z_start is None:
                self._update_buttons()
                self.z_start.mark_invalid("the DAQ cannot report the present Z: enter the starting Z")
                self.status_message.emit("Z loop: enter the starting Z (the DAQ cannot report its present output)")
                return
        try:
            loop = new_zloop(rig, ctl, initial_output_v=z_start)
            loop.start(enabled=True)
        except InstrumentBusy as exc:
            self._refuse(str(exc))
            return
        except InputError as exc:
            if exc.field == "initial_output_v":
                self.z_start.mark_invalid(exc.limit)
            else:
                self.form.mark_error(exc)
            self.status_message.emit(f"Z loop: {exc}")
            return
        self.busy_label.hide()
        self.z_start.clear_mark()
        log.info("Z loop started: %s, from %.5g V", ctl.settings(), loop.controller.last_output_v)
        self._last_ticks = -1
        self.session.set_zloop(loop)
        self.status_message.emit("Z loop running")

    @Slot()
    def on_return(self) -> None:
        """Enter in a controller entry: apply to the running loop; with the loop off,
        only validate (Start loop starts with the entries)."""
        loop = self.loop
        if loop is not None and loop.running:
            self.apply_live()
        else:
            self.form.revalidate()

    @Slot()
    def apply_live(self) -> bool:
        """Put the controller the entries describe (gains or transfer function, filter,
        reference, polarity) in effect in the running loop, bumplessly at its next tick
        (``ZLoop.set_controller``). Refusals mark the entry (a bad gain, another period:
        that needs a restart) and say so in the status bar. True when handed over."""
        loop = self.loop
        if loop is None or not loop.running:
            self.form.revalidate()
            return False
        if not self._require("the controller change"):
            return False
        ctl = self.form.revalidate()
        if ctl is None:
            err = self.form.error
            self.status_message.emit(f"Z loop: not applied: {err}" if err is not None else "Z loop: not applied")
            return False
        try:
            loop.set_controller(ctl)
        except InputError as exc:
            self.form.mark_error(exc)
            self.status_message.emit(f"Z loop: not applied: {exc}")
            return False
        st = ctl.settings()
        log.info("Z loop: controller applied while running: %s", st)
        self._effect_pending = True
        self._show_effect(loop.status())
        self.status_message.emit("Z loop: applied (bumpless, at the next tick): " + self._describe(st))
        return True

    # -- what is in effect --
    @staticmethod
    def _describe(st: dict) -> str:
        """One line of a controller's settings with the entries' labels and units."""
        def item(key: str, value) -> str:
            d = Z_FIELDS[key]
            text = ", ".join(f"{v:.6g}" for v in value) if isinstance(value, (list, tuple)) else f"{value:.6g}"
            return f"{d.label} {text}" + (f" {d.unit}" if d.unit else "")

        keys = ("kp", "ki") if st.get("kp") is not None and st.get("ki") is not None else ("num", "den")
        parts = [item(k, st[k]) for k in (*keys, "filter_tau_s", "reference_v", "period_s")]
        return "; ".join(parts) + f"; polarity {int(st['polarity']):+d}"

    def _show_effect(self, status: dict | None) -> None:
        """Show the controller in effect (``ZLoop.status()``; None: no running loop) and
        mark the entries that differ from it."""
        if status is None or not status.get("running"):
            self._effect, self._effect_pending = None, False
            text = "In effect: no loop running (Start loop uses the entries)"
        else:
            self._effect = status["controller"]
            self._effect_pending = bool(status.get("controller_pending"))
            text = "In effect: " + self._describe(self._effect)
            if self._effect_pending:
                text += " (the applied controller takes over at the next tick)"
        if self.effect_label.text() != text:
            self.effect_label.setText(text)
        self._mark_edited()

    def _entered_settings(self) -> dict:
        """The settings the entries give: the validated controller's, else the entries
        that parse one by one."""
        ctl = self.form.result
        if ctl is not None:
            return ctl.settings()
        out: dict = {"polarity": self.polarity.currentData()}
        for key in CONTROLLER_KEYS:
            try:
                value = Z_FIELDS[key].parse(self.f[key].text())
            except (InputError, ValueError):
                continue
            if value is not None:
                out[key] = list(value) if isinstance(value, tuple) else value
        return out

    @Slot()
    def _mark_edited(self, *_args) -> None:
        """Mark each entry that differs from the controller in effect ("edited, not
        applied"); entries marked invalid keep that mark."""
        eff = self._effect
        if eff is None or self._effect_pending:
            edited: dict[str, object] = {}
        else:
            edited = edited_entries(self._entered_settings(), eff, self.kind.currentData())
        self.edited = edited
        for key, f in self.f.items():
            if f.is_marked():
                continue  # the invalid mark says more
            if key in edited:
                value = edited[key]
                shown = ", ".join(f"{v:.6g}" for v in value) if isinstance(value, (list, tuple)) else \
                    ("none: the other controller kind" if value is None else f"{value:.6g}")
                tip = f"edited, not applied (in effect: {shown}); Apply or Enter puts it in effect"
                if f.edit.styleSheet() != EDITED_STYLE:
                    f.edit.setStyleSheet(EDITED_STYLE)
                f.edit.setToolTip(f"{tip}\n{self._tips[key]}")
            elif f.edit.styleSheet() == EDITED_STYLE:
                f.edit.setStyleSheet("")
                f.edit.setToolTip(self._tips[key])
        if "polarity" in edited:
            self.polarity.setStyleSheet(EDITED_COMBO_STYLE)
            self.polarity.setToolTip(f"edited, not applied (in effect: {int(edited['polarity']):+d})")
        elif self.polarity.styleSheet():
            self.polarity.setStyleSheet("")
            self.polarity.setToolTip(self._polarity_tip)

    @Slot()
    def enable(self) -> None:
        if self.loop is not None and self._require("the Z loop's enable"):
            try:
                self.loop.enable()
            except (Cancelled, InstrumentBusy) as exc:  # a STOP still making the rig safe, a withdraw
                self._refuse(f"Z loop not enabled: {exc}")
            else:
                log.info("Z loop enabled")
        self._update_buttons()

    @Slot()
    def hold(self) -> None:
        if self.loop is not None and self._require("the Z loop's hold"):
            self.loop.hold()
            log.info("Z loop held")
        self._update_buttons()

    @Slot()
    def stop_loop(self, force: bool = False) -> None:
        """Stop the loop holding Z; refused while a procedure has borrowed it (STOP in
        the safety bar stops everything). ``force``: the window is closing."""
        loop = self.loop
        if loop is None or not (force or self._require("stopping the Z loop")):
            return
        report = loop.stop()
        log.info("Z loop stopped, Z held at %.5g V: %d ticks, %d overruns", report.last_output_v, report.ticks,
                 report.overruns)
        self.refresh(force=True)
        self._update_buttons()

    def apply_step(self, sign: int) -> None:
        dz = self.step_form.revalidate()
        loop = self.loop
        if dz is None or loop is None or not loop.running:
            return
        if not self._require("the Z step"):
            return
        try:
            total_v = loop.step_nm(sign * dz)
        except InputError as exc:
            self.step.mark_invalid(exc.limit)
            return
        log.info("Z step %+g nm (total %.4g nm = %.5g V)", sign * dz, total_v * self._nm_per_v, total_v)
        self.step_total.setText(f"total step {z_text(total_v, self._nm_per_v)}")

    def _on_loop_changed(self) -> None:
        self._last_ticks = -1
        if self.loop is not None:
            self.show_controller(self.loop.controller)
        self.refresh(force=True)
        self._update_buttons()

    # -- charts --
    @Slot()
    def refresh(self, force: bool = False) -> None:
        """Strip charts from the newest ticks of the loop's history and the tick count
        (timer, 10 Hz); the present Z (read back) and the loop-health statistics every
        ``HEALTH_EVERY`` refreshes."""
        self._refreshes += 1
        slow = force or self._refreshes % HEALTH_EVERY == 1
        if slow and (force or self.isVisible()):
            self.read_present_z()  # also with the loop stopped: a withdraw moves Z
        loop = self.loop
        if loop is None or (not force and not self.isVisible()):
            self._update_buttons()
            return  # charts of a hidden tab are redrawn when it is shown
        ticks = loop.ticks
        if ticks == self._last_ticks and not force:
            if slow:
                self._update_buttons()
            return
        self._last_ticks = ticks
        window = WINDOWS_S.get(self.window.currentText(), 30.0)
        h = loop.history(last_n=history_ticks(window, loop.period_s))  # only the ticks on show
        t = h["t_s"]
        if t.size:
            i0 = 0 if window <= 0 else int(np.searchsorted(t, t[-1] - window))
            x = t[i0:] - t[-1]
            self.err_curve.setData(x, h["error_v"][i0:])
            self.ferr_curve.setData(x, h["filtered_error_v"][i0:])
            self.zv_curve.setData(x, h["output_v"][i0:])
            self.znm_curve.setData(x, h["output_v"][i0:] * self._nm_per_v)
        self.h["ticks"].setText(str(ticks))
        if slow or self._effect_pending or (self._effect is None and loop.running):
            st = loop.status()  # statistics over the whole run: a few times a second is enough
            self._show_effect(st)
            if slow:
                self._show_health(st["health"])
        self._update_buttons()

    def _show_health(self, hl: dict) -> None:
        ms = ms_text
        self.h["period"].setText(f"{ms(hl['period_mean_s'])} mean, {ms(hl['period_p99_s'])} p99")
        self.h["jitter"].setText(f"{ms(hl['jitter_p50_s'])} p50, {ms(hl['jitter_p99_s'])} p99, "
                                 f"{ms(hl['jitter_max_s'])} max")
        self.h["overruns"].setText(f"{hl['overruns']} ({hl['missed_ticks']} ticks missed)")
        self.h["compute"].setText(f"{ms(hl['compute_mean_s'])} mean, {ms(hl['compute_max_s'])} max")
        sat = hl.get("saturation") or {}
        if sat.get("ticks"):
            self.h["saturation"].setText(f"{sat['ticks']} ticks ({100 * sat.get('fraction', 0.0):.3g} %) at the "
                                         f"output limit, longest {ms(sat.get('longest_s', math.nan))}")
        else:
            self.h["saturation"].setText("none")
        fault = hl.get("fault")
        self.h["fault"].setText("none" if not fault else
                                f"{fault.get('type', '')}: {fault.get('message', '')} "
                                f"(tick {fault.get('tick', '?')})")
        style = "QLabel { color: #b00020; }" if fault else ""
        if self.h["fault"].styleSheet() != style:  # restyling costs: only on change
            self.h["fault"].setStyleSheet(style)

    def showEvent(self, event) -> None:  # noqa: N802 - Qt name
        super().showEvent(event)
        self.refresh(force=True)

    # -- lifecycle --
    def shutdown(self) -> None:
        """Stop the loop holding Z (the window's safe order does this before closing)."""
        self._timer.stop()
        loop = self.loop
        if loop is not None and loop.running:
            self.stop_loop(force=True)
