"""Approach (thesis section 3.3.4, steps 4-7): bring the sample towards the oscillating
tip with the coarse positioner, 250 nm steps and then 26 nm steps, until the amplitude
falls to a requested fraction of the free amplitude; then hand over to the Z loop.

Never crash the tip. A motor step is only made with Z retracted by more than the step,
so the gap after the move is at least what it was before; Z is then extended back in
probe steps no larger than a fraction of the free amplitude, reading the amplitude after
each, and stops at once when the amplitude has fallen far enough. The contact force is
therefore bounded by one probe step of overshoot. Any amplitude collapse (below
``collapse_fraction`` of free) retracts Z fully and ends the procedure with
``AmplitudeCollapse``.

Hand-over: the error signal (Nanoscope RMS amplitude minus its setpoint) is read at the
free amplitude and at the stopping point; the loop's reference is the error value that
corresponds to the requested amplitude on the line through those two readings. The loop
then runs for ``handover_s`` and the amplitude it settles at is measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from afm_lab.config.limits import FGEN_5421, LAB, SAFETY, SIZES
from afm_lab.config.params import param, validate_params
from afm_lab.errors import InputError, InstrumentError
from afm_lab.experiments.base import Context, Procedure, ProcedureResult, RowTable, require
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.experiments.measure import MAX_DRIVE_FREQ_HZ, Z_RANGE_NM, digitizer_rate_param, photodiode_param, AmplitudeMeter, expected_amplitude_v
from afm_lab.experiments.zaxis import ZAxis, make_zloop, run_loop_for

#: Thesis section 3.3.4: motor steps of 250 nm (``SAFETY.coarse_step_nm``, the step the
#: withdraw backs off by too), then 26 nm once the amplitude falls.
FINE_STEP_NM = 26.0


class AmplitudeCollapse(InstrumentError):
    """The amplitude collapsed during the approach; Z was retracted fully."""


#: Units of the ``trace`` table's columns.
TRACE_UNITS = {"positioner_nm": "nm", "z_nm": "nm", "amplitude_v": "V"}
#: Wall seconds of trace rows written together (a kill loses at most these).
TRACE_BATCH_S = 0.2


@dataclass
class ApproachParams:
    """Approach request (Hz, V, nm, s; fractions of the free amplitude)."""

    freq_hz: float = param(LAB.resonance_hz, unit="Hz", label="drive frequency", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                           help="drive frequency, from tuning")
    drive_v: float = param(LAB.drive_v, unit="V", label="drive amplitude", max=FGEN_5421.output_limit_v, min=0, min_inclusive=False,
                           help="drive amplitude A, from tuning")
    setpoint_fraction: float = param(0.8, unit="", label="setpoint", min=0, max=1, min_inclusive=False,
                                     max_inclusive=False, cli="setpoint",
                                     help="amplitude fraction of free to stop at and hold with the Z loop "
                                          "(between collapse and detect)")
    coarse_step_nm: float = param(SAFETY.coarse_step_nm, unit="nm", label="coarse step", min=0, min_inclusive=False,
                                  help="positioner step while the amplitude is free (less than the Z work range)")
    fine_step_nm: float = param(FINE_STEP_NM, unit="nm", label="fine step", min=0, min_inclusive=False,
                                help="positioner step once the amplitude falls (at most the coarse step)")
    detect_fraction: float = param(0.95, unit="", label="detect fraction", min=0, max=1, min_inclusive=False,
                                   max_inclusive=False,
                                   help="amplitude fraction of free that switches to fine steps")
    collapse_fraction: float = param(0.15, unit="", label="collapse fraction", min=0, max=1,
                                     min_inclusive=False, max_inclusive=False,
                                     help="amplitude fraction of free below which Z retracts fully and the "
                                          "approach ends")
    probe_step_fraction: float = param(0.3, unit="", label="probe step", min=0, max=0.5, min_inclusive=False,
                                       help="Z extension step as a fraction of the free amplitude")
    fine_probe_step_nm: float = param(1.0, unit="nm", label="fine probe step", max=Z_RANGE_NM, min=0, min_inclusive=False,
                                      help="Z extension step near the setpoint")
    z_work_fraction: float = param(0.7, unit="", label="Z work fraction", min=0.2, max=0.9,
                                   help="fraction of the Z range the approach works in")
    max_coarse_steps: int = param(400, unit="", label="coarse steps", max=SIZES.max_count, min=1,
                                  help="positioner coarse steps allowed")
    max_fine_steps: int = param(60, unit="", label="fine steps", max=SIZES.max_count, min=1, help="positioner fine steps allowed")
    handover_s: float = param(8.0, unit="s", label="hand-over time", max=SIZES.max_duration_s, min=0,
                              help="time the Z loop runs before its amplitude is measured")
    error_reads: int = param(8, unit="", label="error reads", max=SIZES.max_count, min=1,
                             help="readings of the error signal averaged at free and at the stop")
    kp: float | None = param(None, unit="V/V", label="loop Kp", max=SIZES.max_loop_gain, kind="float", min=0,
                             none_means="the chain's default PI (also when Ki is empty)",
                             help="proportional gain of the Z loop's PI")
    ki: float | None = param(None, unit="V/(V s)", label="loop Ki", max=SIZES.max_loop_gain, kind="float", min=0,
                             none_means="the chain's default PI (also when Kp is empty)",
                             help="integral gain of the Z loop's PI")
    filter_tau_s: float | None = param(None, unit="s", label="loop filter", max=SIZES.max_duration_s, kind="float", min=0,
                                       none_means="the loop's default",
                                       help="time constant of the Z loop's error filter")
    photodiode_nm_per_v: float = photodiode_param()
    cycles_per_block: int = param(100, unit="cycles", label="cycles per reading", max=SIZES.max_count, min=1,
                                  help="drive cycles per amplitude reading")
    digitizer_rate_hz: float = digitizer_rate_param()
    settle_rel_tol: float = param(3e-3, unit="", label="settle tolerance", max=SIZES.max_rel_tol, min=0, min_inclusive=False,
                                  help="relative change between readings that counts as steady")


@dataclass
class ApproachResult(ProcedureResult):
    """Where the approach stopped and what the Z loop holds."""

    engaged: bool = False
    free_amplitude_v: float = math.nan
    stop_amplitude_v: float = math.nan
    stop_fraction: float = math.nan
    setpoint_fraction: float = math.nan
    setpoint_amplitude_v: float = math.nan
    loop_amplitude_v: float = math.nan
    loop_fraction: float = math.nan
    reference_v: float = math.nan
    error_free_v: float = math.nan
    error_stop_v: float = math.nan
    z_stop_nm: float = math.nan
    z_loop_nm: float = math.nan
    coarse_steps: int = 0
    fine_steps: int = 0
    positioner_travel_nm: float = 0.0
    probes: int = 0
    trace_step: list = field(default_factory=list)
    trace_kind: list = field(default_factory=list)
    trace_positioner_nm: list = field(default_factory=list)
    trace_z_nm: list = field(default_factory=list)
    trace_amplitude_v: list = field(default_factory=list)

    ARRAY_FIELDS = ("trace_step", "trace_kind", "trace_positioner_nm", "trace_z_nm", "trace_amplitude_v")


class Approach(Procedure):
    """Approach; on success ``self.zloop`` is the Z loop holding the amplitude (also in
    ``result``'s ``zloop`` attribute, not serialized)."""

    name = "approach"
    resources = ("generator", "digitizer", "z", "positioner")

    def __init__(self, params: ApproachParams | None = None) -> None:
        super().__init__(params or ApproachParams())
        self._res = ApproachResult()
        self.drive: DriveControl | None = None
        self._trace_rows: RowTable | None = None

    def validate(self, rig) -> None:
        p = self.params
        validate_params(p)
        require(p.collapse_fraction < p.setpoint_fraction < p.detect_fraction, "fractions",
                (p.collapse_fraction, p.setpoint_fraction, p.detect_fraction), "0 < collapse < setpoint < detect < 1")
        require(p.fine_step_nm <= p.coarse_step_nm, "fine_step_nm", p.fine_step_nm, f"<= coarse_step_nm {p.coarse_step_nm:g}")
        if rig.positioner is None:
            raise InputError("positioner", None, "a rig with a coarse positioner (the approach moves the sample)")
        z = ZAxis(rig)
        span = z.max_nm - z.min_nm
        require(p.coarse_step_nm < 0.9 * p.z_work_fraction * span, "coarse_step_nm",
                p.coarse_step_nm, f"< {0.9 * p.z_work_fraction * span:.0f} nm (Z must retract by more than one step)")
        DriveControl(rig).design(p.freq_hz, p.drive_v)

    def partial_result(self) -> ApproachResult:
        return self._res

    # -- pieces ------------------------------------------------------------------------
    def _trace(self, kind: str, amp: float) -> None:
        r = self._res
        row = {"step": len(r.trace_step), "kind": kind, "positioner_nm": r.positioner_travel_nm,
               "z_nm": self.z.z_nm, "amplitude_v": amp}
        r.trace_step.append(row["step"])
        r.trace_kind.append(kind)
        r.trace_positioner_nm.append(r.positioner_travel_nm)
        r.trace_z_nm.append(row["z_nm"])
        r.trace_amplitude_v.append(amp)
        if self._trace_rows is not None:
            self._trace_rows.add(row)

    def _read(self, ctx: Context, z_nm: float, kind: str) -> float:
        self.z.set_nm(z_nm)
        r, _, _ = self.meter.wait_steady(self.f, rel_tol=self.params.settle_rel_tol, check=ctx.check)
        self._res.probes += 1
        self._trace(kind, r.amplitude_v)
        if r.amplitude_v < self.params.collapse_fraction * self._res.free_amplitude_v:
            self.z.retract_fully()
            raise AmplitudeCollapse(
                f"amplitude collapsed to {r.amplitude_v:.3g} V (< {self.params.collapse_fraction:g} of free "
                f"{self._res.free_amplitude_v:.3g} V) at Z {z_nm:.1f} nm; Z retracted fully")
        return r.amplitude_v

    def _extend(self, ctx: Context, z_from: float, z_to: float, step_nm: float, stop_below_v: float, kind: str):
        """Extend Z from ``z_from`` to ``z_to`` in ``step_nm`` probes; return (z, amplitude)
        at the first probe whose amplitude is below ``stop_below_v`` or None."""
        n = max(1, int(math.ceil((z_to - z_from) / step_nm - 1e-9)))
        for i in range(1, n + 1):
            zn = z_from + (z_to - z_from) * i / n
            a = self._read(ctx, zn, kind)
            if a < stop_below_v:
                return zn, a
        return None

    def _motor_step(self, ctx: Context, step_nm: float, z_hold: float, probe_nm: float, stop_below_v: float,
                    kind: str):
        """Retract Z by more than ``step_nm``, move the sample ``step_nm`` closer, extend
        back to ``z_hold`` probing; returns what ``_extend`` returns."""
        margin = max(0.1 * step_nm, 2.0 * probe_nm)
        z_back = z_hold - step_nm - margin
        if z_back < self.z.min_nm:
            raise InputError("coarse_step_nm", step_nm, "smaller than the Z travel below the working point")
        self.z.set_nm(z_back)
        ctx.check()
        ctx.rig.positioner.move_nm(step_nm)
        self._res.positioner_travel_nm += step_nm
        return self._extend(ctx, z_back, z_hold, probe_nm, stop_below_v, kind)

    def _error_v(self, ctx: Context) -> float:
        vals = []
        for _ in range(self.params.error_reads):
            ctx.sleep(LAB.zloop_period_s)
            vals.append(float(ctx.rig.daq.read(ctx.rig.error_channel)))
        return float(np.mean(vals))

    # -- the procedure -----------------------------------------------------------------
    def execute(self, ctx: Context) -> ApproachResult:
        p, res, rig = self.params, self._res, ctx.rig
        if self.zloop is not None:
            self.zloop.stop()
        self.z = ZAxis(rig)
        self.zloop = None  # a new loop is made at the hand-over
        # Each probe goes into the run file as it is made, in batches: a probe takes ~18 ms
        # on the simulator (396 in 7.2 s, measured) and an append 2-6 ms (bench_runfile.py).
        self._trace_rows = ctx.rows("trace", TRACE_UNITS, batch_s=TRACE_BATCH_S)
        drive = self.drive = DriveControl(rig)
        wf = drive.set(p.freq_hz, p.drive_v, 0.0, sleep=ctx.sleep)
        ctx.update_settings(drive=wf.as_dict())
        self.f = wf.freq_hz
        guess_v = expected_amplitude_v(p.drive_v, p.photodiode_nm_per_v)
        self.meter = AmplitudeMeter(rig, p.digitizer_rate_hz, p.cycles_per_block, expected_peak_v=guess_v,
                                    cancel=ctx.cancel)
        res.setpoint_fraction = p.setpoint_fraction
        # Free amplitude with Z fully retracted (thesis step 4 then extends Z).
        ctx.report(0.01, "approach: free amplitude")
        self.z.retract_fully()
        r, _, _ = self.meter.wait_steady(self.f, rel_tol=p.settle_rel_tol, check=ctx.check)
        res.free_amplitude_v = a_free = r.amplitude_v
        if a_free < 0.5 * guess_v:
            raise InstrumentError(f"free amplitude {a_free:.3g} V is below half the expected {guess_v:.3g} V "
                                  "with Z retracted: the sample may already touch; move it away first")
        self._trace("free", a_free)
        res.error_free_v = self._error_v(ctx)
        a_free_nm = a_free * p.photodiode_nm_per_v
        probe = max(min(p.probe_step_fraction * a_free_nm, p.fine_step_nm), p.fine_probe_step_nm)
        detect_v = p.detect_fraction * a_free
        setpoint_v = res.setpoint_amplitude_v = p.setpoint_fraction * a_free
        z_work = self.z.min_nm + p.z_work_fraction * (self.z.max_nm - self.z.min_nm)
        # Coarse: bring Z out to the working point, then 250 nm motor steps.
        ctx.report(0.03, "approach: extending Z to the working point")
        hit = self._extend(ctx, self.z.min_nm, z_work, probe, detect_v, "extend")
        while hit is None:
            if res.coarse_steps >= p.max_coarse_steps:
                self.z.retract_fully()
                raise InstrumentError(f"no surface after {res.coarse_steps} coarse steps "
                                      f"({res.positioner_travel_nm:.0f} nm); Z retracted")
            res.coarse_steps += 1
            ctx.report(min(0.05 + 0.6 * res.coarse_steps / p.max_coarse_steps, 0.65),
                       f"approach: coarse step {res.coarse_steps} ({res.positioner_travel_nm + p.coarse_step_nm:.0f} nm)")
            hit = self._motor_step(ctx, p.coarse_step_nm, z_work, probe, detect_v, "coarse")
        z_hit, a_hit = hit
        # Fine: the amplitude has started to fall. 26 nm motor steps; each extension back
        # to the previous contact point uses fine probes and stops at the setpoint.
        ctx.report(0.7, f"approach: amplitude falling ({a_hit / a_free:.2f} of free); fine steps")
        # Each fine step backs Z off by more than the step first, so even a coarse probe
        # that overshot the setpoint is redone gently with fine probes.
        fine_probe = p.fine_probe_step_nm
        stop = None
        z_ref = z_hit
        while stop is None:
            if res.fine_steps >= p.max_fine_steps:
                self.z.retract_fully()
                raise InstrumentError(f"amplitude did not reach {p.setpoint_fraction:g} of free after "
                                      f"{res.fine_steps} fine steps; Z retracted")
            res.fine_steps += 1
            ctx.report(min(0.7 + 0.02 * res.fine_steps, 0.85), f"approach: fine step {res.fine_steps}")
            stop = self._motor_step(ctx, p.fine_step_nm, z_ref, fine_probe, setpoint_v, "fine")
        res.z_stop_nm, res.stop_amplitude_v = stop
        res.stop_fraction = res.stop_amplitude_v / a_free
        # Hand-over to the Z loop.
        ctx.report(0.88, "approach: handing over to the Z loop")
        res.error_stop_v = self._error_v(ctx)
        slope = (res.error_free_v - res.error_stop_v) / max(a_free - res.stop_amplitude_v, 1e-12)
        res.reference_v = res.error_stop_v + slope * (setpoint_v - res.stop_amplitude_v)
        loop = make_zloop(rig, self.z.z_v, res.reference_v, p.kp, p.ki, p.filter_tau_s, lease=ctx.lease("z"))
        self.zloop = loop
        ctx.update_settings(zloop=loop.controller.settings())
        run_loop_for(ctx, loop, p.handover_s)
        res.engaged = True
        r, _, _ = self.meter.wait_steady(self.f, rel_tol=p.settle_rel_tol, check=ctx.check)
        res.loop_amplitude_v = r.amplitude_v
        res.loop_fraction = r.amplitude_v / a_free
        res.z_loop_nm = loop.controller.last_output_v * self.z.nm_per_v
        self._trace("loop", r.amplitude_v)
        res.zloop = loop  # type: ignore[attr-defined]  (live object, not serialized)
        return res

    def write_results(self, writer, result: ApproachResult) -> None:
        # the trace table was written step by step (execute)
        writer.add_result("approach", result.summary())
        if self.zloop is not None:
            writer.update_settings(zloop=self.zloop.controller.settings())
        if self.drive is not None and self.drive.current is not None:
            writer.update_settings(drive=self.drive.current.as_dict())
