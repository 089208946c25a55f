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

Time estimate: ``ApproachTimeModel`` counts the work left (probes and rig seconds of
waiting) and prices it at the wall cost measured so far; the approach reports it at every
probe and every quarter second of the hand-over (``Context.report(remaining_s=...)``).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from afm_lab.config.limits import FGEN_5421, LAB, SAFETY, SIZES, STEPS
from afm_lab.config.params import param, validate_params
from afm_lab.errors import InputError, InstrumentError
from afm_lab.experiments.base import Context, Procedure, ProcedureResult, RowTable, require
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.experiments.measure import MAX_DRIVE_FREQ_HZ, Z_RANGE_NM, digitizer_rate_param, photodiode_param, AmplitudeMeter, expected_amplitude_v
from afm_lab.experiments.zaxis import ZAxis, make_zloop, pi_controller, run_loop_for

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

    freq_hz: float = param(LAB.resonance_hz, step=STEPS.freq_step_hz, unit="Hz", label="drive frequency", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                           help="drive frequency, from tuning")
    drive_v: float = param(LAB.drive_v, step=STEPS.drive_step_v, unit="V", label="drive amplitude", max=FGEN_5421.output_limit_v, min=0, min_inclusive=False,
                           help="drive amplitude A, from tuning")
    setpoint_fraction: float = param(0.8, step=STEPS.setpoint_step, unit="", label="setpoint", min=0, max=1, min_inclusive=False,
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
    kp: float | None = param(None, step=STEPS.gain_step, unit="V/V", label="loop Kp", max=SIZES.max_loop_gain,
                             kind="float", min=0,
                             none_means="the chain's default PI (Ki empty too; Kp without Ki is refused)",
                             help="proportional gain of the Z loop's PI")
    ki: float | None = param(None, step=STEPS.gain_step, unit="V/(V s)", label="loop Ki", max=SIZES.max_loop_gain,
                             kind="float", min=0,
                             none_means="the chain's default PI (Kp empty too; Ki without Kp is refused)",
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


#: Trace points of an approach's engaging phase: the fine steps and the loop's reading.
ENGAGING_KINDS = ("fine", "loop")
#: Probes before the one that found the surface that the contact view shows (the free
#: level the amplitude fell from).
CONTACT_CONTEXT_PROBES = 3
#: Probes the contact view follows before the surface is found (where Z is working now).
CONTACT_FOLLOW_PROBES = 40


def sample_travel_nm(res: ApproachResult) -> np.ndarray:
    """Sample travel towards the tip of each trace point (nm): the coarse positioner's
    travel plus the Z extension (both close the gap), the approach plot's x."""
    n = min(len(res.trace_positioner_nm), len(res.trace_z_nm))
    return np.asarray(res.trace_positioner_nm[:n], float) + np.asarray(res.trace_z_nm[:n], float)


def contact_points(res: ApproachResult) -> slice:
    """The trace points around contact (a slice of the trace): from
    ``CONTACT_CONTEXT_PROBES`` probes before the one that found the surface (the last
    point before the first fine step) to the end; before the surface is found, the last
    ``CONTACT_FOLLOW_PROBES`` probes (where the approach is working)."""
    kinds = list(res.trace_kind)
    n = min(len(kinds), len(res.trace_positioner_nm), len(res.trace_z_nm), len(res.trace_amplitude_v))
    first = next((i for i, k in enumerate(kinds[:n]) if k in ENGAGING_KINDS), None)
    if first is None:
        return slice(max(n - CONTACT_FOLLOW_PROBES, 0), n)
    return slice(max(first - 1 - CONTACT_CONTEXT_PROBES, 0), n)


def contact_range_nm(res: ApproachResult, pad_fraction: float = 0.05, min_span_nm: float = 1.0):
    """The sample-travel range (nm) of ``contact_points``, padded by ``pad_fraction`` of
    its span (at least ``min_span_nm`` wide); None before any trace point."""
    x = sample_travel_nm(res)[contact_points(res)]
    if x.size == 0:
        return None
    lo, hi = float(np.min(x)), float(np.max(x))
    pad = max(pad_fraction * (hi - lo), 0.5 * max(min_span_nm - (hi - lo), 0.0))
    return lo - pad, hi + pad


#: Probe durations averaged for the wall cost of a probe: the recent ones, as the
#: machine's load changes during an approach.
COST_WINDOW_PROBES = 32
#: Rig seconds of hand-over between two progress reports.
HANDOVER_REPORT_S = 0.25


def motor_step_margin_nm(step_nm: float, probe_nm: float) -> float:
    """How much further than ``step_nm`` Z retracts before a motor step (nm)."""
    return max(0.1 * step_nm, 2.0 * probe_nm)


class ApproachTimeModel:
    """The approach's model of its own work, and the wall time left at the cost measured.

    Work is counted in probes (one ``wait_steady`` amplitude reading each) and rig seconds
    of waiting (error-signal readings, the hand-over). Known counts: the extension to
    the working point, the probes of one motor step, ``handover_s``. Not known: the
    number of coarse steps (the surface is where it is): one before the first, then as
    many more as were completed (``at_most`` uses ``max_coarse_steps``); the fine steps,
    from the amplitude left above the setpoint (it falls about one nm per nm of gap).
    The wall time is the probes left times the mean wall time of the recent probes plus
    the waiting left times the wall/rig ratio measured while waiting (1 before any).

    The procedure calls ``start_phase``, ``probe_done`` and ``waited``; ``time_fn`` is
    the wall clock (tests pass a virtual clock's ``now`` to make it deterministic).
    """

    def __init__(self, p: ApproachParams, freq_hz: float, probe_nm: float, z_extend_nm: float,
                 time_fn=time.perf_counter) -> None:
        self.p = p
        self.time_fn = time_fn
        self.t0 = self._last = time_fn()
        self.phase = "free"
        self.block_rig_s = p.cycles_per_block / freq_hz
        self.set_probe(probe_nm, z_extend_nm)
        fine_margin = motor_step_margin_nm(p.fine_step_nm, p.fine_probe_step_nm)
        self.fine_margin_nm = fine_margin
        self.fine_step_probes = self._count(p.fine_step_nm + fine_margin, p.fine_probe_step_nm)
        self.in_step = 0  # probes made in the current extension
        self.coarse_steps = 0
        self.fine_steps = 0
        self.fine_left_nm = math.nan  # amplitude above the setpoint at the working point (nm)
        self.handover_done_s = 0.0
        self.probes = 0
        self._costs: deque[float] = deque(maxlen=COST_WINDOW_PROBES)
        self._wait_rig_s = 0.0
        self._wait_wall_s = 0.0
        self._handover_ratio = False

    @staticmethod
    def _count(span_nm: float, step_nm: float) -> int:
        return max(1, int(math.ceil(span_nm / step_nm - 1e-9)))

    def set_probe(self, probe_nm: float, z_extend_nm: float) -> None:
        """The probe step (nm) and the extension to the working point (nm), once the free
        amplitude is known."""
        step = self.p.coarse_step_nm
        self.extend_probes = self._count(z_extend_nm, probe_nm)
        self.coarse_step_probes = self._count(step + motor_step_margin_nm(step, probe_nm), probe_nm)

    # -- what the procedure tells it --
    def start_phase(self, phase: str, fine_left_nm: float | None = None) -> None:
        """``extend``, ``coarse`` (one more coarse step), ``fine`` (one more fine step;
        ``fine_left_nm``: the amplitude above the setpoint at the working point, nm),
        ``handover`` (the error readings at the stop, then the loop), ``done``."""
        self.phase = phase
        self.in_step = 0
        if fine_left_nm is not None:
            self.fine_left_nm = fine_left_nm
        if phase == "coarse":
            self.coarse_steps += 1
        elif phase == "fine":
            self.fine_steps += 1

    def probe_done(self) -> None:
        """One probe made (its wall cost is the time since the last event)."""
        now = self.time_fn()
        self._costs.append(now - self._last)
        self._last = now
        self.probes += 1
        self.in_step += 1

    def waited(self, rig_s: float) -> None:
        """``rig_s`` rig seconds of waiting ended now (their wall cost: since the last event)."""
        now = self.time_fn()
        # The loop's ticks make the hand-over's rig seconds cost more than the readings'
        # on a virtual clock: its ratio replaces theirs once measured.
        if self.phase == "handover" and self._wait_rig_s > 0 and not self._handover_ratio:
            self._wait_rig_s = self._wait_wall_s = 0.0
            self._handover_ratio = True
        self._wait_wall_s += now - self._last
        self._wait_rig_s += rig_s
        self._last = now
        if self.phase == "handover":
            self.handover_done_s += rig_s

    # -- estimates --
    @property
    def probe_cost_s(self) -> float | None:
        """Mean wall seconds of the recent probes (None before the first)."""
        return sum(self._costs) / len(self._costs) if self._costs else None

    @property
    def wait_ratio(self) -> float:
        """Wall seconds per rig second of waiting (1 before any was measured)."""
        return self._wait_wall_s / self._wait_rig_s if self._wait_rig_s > 0 else 1.0

    def _fine_steps_left(self) -> tuple[int, int]:
        """(fine steps left after the current one, probes of the last one)."""
        p = self.p
        left_nm = self.fine_left_nm if math.isfinite(self.fine_left_nm) else p.fine_step_nm / 2
        more = max(0, int(math.floor(max(left_nm, 0.0) / p.fine_step_nm)))
        last_nm = max(left_nm - more * p.fine_step_nm, 0.0) + self.fine_margin_nm
        return more, min(self.fine_step_probes, self._count(last_nm, p.fine_probe_step_nm))

    def probes_left(self, at_most: bool = False) -> float:
        """Probes still to make (expected, or the most the step limits allow)."""
        p, ph = self.p, self.phase
        n = 0.0
        if ph == "free":
            n += 1
        if ph in ("free", "extend"):
            n += max(self.extend_probes - (self.in_step if ph == "extend" else 0), 0)
        if ph in ("free", "extend", "coarse"):
            if ph == "coarse":
                n += max(self.coarse_step_probes - self.in_step, 0)
            cap = p.max_coarse_steps - self.coarse_steps
            # after the current step, as many as were completed (one before any)
            guess = self.coarse_steps - 1 if ph == "coarse" else 1
            more = cap if at_most else min(guess, cap)
            n += more * self.coarse_step_probes
        if ph in ("free", "extend", "coarse", "fine"):
            if at_most:
                n += (p.max_fine_steps - self.fine_steps + (ph == "fine")) * self.fine_step_probes
            elif ph != "fine":
                more, last = self._fine_steps_left()
                n += more * self.fine_step_probes + last
            else:
                more, last = self._fine_steps_left()
                if more == 0:  # this step reaches the setpoint
                    n += max(last - self.in_step, 1)
                else:
                    n += max(self.fine_step_probes - self.in_step, 0) + (more - 1) * self.fine_step_probes + last
        if ph != "done":
            n += 1  # the loop's amplitude after the hand-over
        return n

    def wait_left_s(self) -> float:
        """Rig seconds of waiting still to come (error readings, hand-over)."""
        p = self.p
        errors = p.error_reads * LAB.zloop_period_s
        if self.phase == "done":
            return 0.0
        if self.phase == "handover":
            return max(errors + p.handover_s - self.handover_done_s, 0.0)
        return (2 * errors if self.phase == "free" else errors) + p.handover_s

    def remaining_s(self, at_most: bool = False) -> float | None:
        """Wall seconds left (None before the first probe gave a cost)."""
        cost = self.probe_cost_s
        if cost is None:
            return None
        return self.probes_left(at_most) * cost + self.wait_left_s() * self.wait_ratio

    def fraction(self, remaining_s: float | None) -> float:
        """The share of the work done in wall time: elapsed / (elapsed + remaining)."""
        if remaining_s is None:
            return 0.0
        elapsed = self.time_fn() - self.t0
        return elapsed / max(elapsed + remaining_s, 1e-12)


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
        #: Wall clock of the time model (tests give it a virtual clock's ``now``).
        self.time_fn = time.perf_counter
        self.model: ApproachTimeModel | None = None
        self._fraction = 0.0
        self._status = ""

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
        # The controller the hand-over will build, built now: a gain without the other,
        # or gains the loop would refuse, stop the approach before anything moves.
        pi_controller(p.kp, p.ki, p.filter_tau_s)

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
        self._probe_done(ctx)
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

    def _probe_nm(self, amplitude_v: float) -> float:
        """Z probe step (nm) for a free amplitude of ``amplitude_v``."""
        p = self.params
        return max(min(p.probe_step_fraction * amplitude_v * p.photodiode_nm_per_v, p.fine_step_nm),
                   p.fine_probe_step_nm)

    def _motor_step(self, ctx: Context, step_nm: float, z_hold: float, probe_nm: float, stop_below_v: float,
                    kind: str):
        """Retract Z by more than ``step_nm``, move the sample ``step_nm`` closer, extend
        back to ``z_hold`` probing; returns what ``_extend`` returns."""
        margin = motor_step_margin_nm(step_nm, probe_nm)
        z_back = z_hold - step_nm - margin
        if z_back < self.z.min_nm:
            raise InputError("coarse_step_nm", step_nm, "smaller than the Z travel below the working point")
        self.z.set_nm(z_back)
        with ctx.starting("positioner", "a coarse step"):  # never one after STOP
            ctx.rig.positioner.move_nm(step_nm)
        self._res.positioner_travel_nm += step_nm
        return self._extend(ctx, z_back, z_hold, probe_nm, stop_below_v, kind)

    def _error_v(self, ctx: Context) -> float:
        vals = []
        for _ in range(self.params.error_reads):
            ctx.sleep(LAB.zloop_period_s)
            vals.append(float(ctx.rig.daq.read(ctx.rig.error_channel)))
        if self.model is not None:
            self.model.waited(self.params.error_reads * LAB.zloop_period_s)
        return float(np.mean(vals))

    # -- progress from the time model --
    def _report(self, ctx: Context, status: str | None = None) -> None:
        """Report the model's time left and the share done (never going back)."""
        if status is not None:
            self._status = status
        remaining = self.model.remaining_s() if self.model is not None else None
        if self.model is not None and remaining is not None:
            self._fraction = max(self._fraction, min(self.model.fraction(remaining), 0.99))
        ctx.report(self._fraction, self._status, remaining_s=remaining)

    def _probe_done(self, ctx: Context) -> None:
        if self.model is not None:
            self.model.probe_done()
        self._report(ctx)

    def _at_most(self) -> str:
        """The longest the approach can still take (every step limit used)."""
        m = self.model
        worst = m.remaining_s(at_most=True) if m is not None else None
        return "" if worst is None else f"; at most {worst:.0f} s more"

    def _hand_over(self, ctx: Context, loop) -> None:
        """Run ``loop`` for ``handover_s``, reporting every ``HANDOVER_REPORT_S``."""
        left = self.params.handover_s
        while left > 1e-12:
            dt = min(HANDOVER_REPORT_S, left)
            run_loop_for(ctx, loop, dt)
            left -= dt
            if self.model is not None:
                self.model.waited(dt)
            self._report(ctx)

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
        drive = self.drive = DriveControl(rig, lease=ctx.lease("generator"))
        wf = drive.set(p.freq_hz, p.drive_v, 0.0, sleep=ctx.sleep)
        ctx.update_settings(drive=wf.as_dict())
        self.f = wf.freq_hz
        guess_v = expected_amplitude_v(p.drive_v, p.photodiode_nm_per_v)
        self.meter = AmplitudeMeter(rig, p.digitizer_rate_hz, p.cycles_per_block, expected_peak_v=guess_v,
                                    cancel=ctx.cancel)
        res.setpoint_fraction = p.setpoint_fraction
        z_work = self.z.min_nm + p.z_work_fraction * (self.z.max_nm - self.z.min_nm)
        model = self.model = ApproachTimeModel(p, self.f, self._probe_nm(guess_v), z_work - self.z.min_nm,
                                               time_fn=self.time_fn)
        # Elapsed counts from the run's start (validation, leases, the drive set-up), as
        # the CLI and GUI count it, so their extrapolation from the fraction agrees.
        model.t0 -= ctx.progress.elapsed_s()
        self._fraction = 0.0
        # Free amplitude with Z fully retracted (thesis step 4 then extends Z).
        self._report(ctx, "approach: free amplitude")
        self.z.retract_fully()
        r, _, _ = self.meter.wait_steady(self.f, rel_tol=p.settle_rel_tol, check=ctx.check)
        res.free_amplitude_v = a_free = r.amplitude_v
        if a_free < 0.5 * guess_v:
            raise InstrumentError(f"free amplitude {a_free:.3g} V is below half the expected {guess_v:.3g} V "
                                  "with Z retracted: the sample may already touch; move it away first")
        self._trace("free", a_free)
        probe = self._probe_nm(a_free)
        model.set_probe(probe, z_work - self.z.min_nm)
        model.probe_done()
        res.error_free_v = self._error_v(ctx)
        detect_v = p.detect_fraction * a_free
        setpoint_v = res.setpoint_amplitude_v = p.setpoint_fraction * a_free
        # Coarse: bring Z out to the working point, then 250 nm motor steps.
        model.start_phase("extend")
        self._report(ctx, "approach: extending Z to the working point")
        hit = self._extend(ctx, self.z.min_nm, z_work, probe, detect_v, "extend")
        while hit is None:
            if res.coarse_steps >= p.max_coarse_steps:
                self.z.retract_fully()
                raise InstrumentError(f"no surface after {res.coarse_steps} coarse steps "
                                      f"({res.positioner_travel_nm:.0f} nm); Z retracted")
            res.coarse_steps += 1
            model.start_phase("coarse")
            self._report(ctx, f"approach: coarse step {res.coarse_steps} "
                              f"({res.positioner_travel_nm + p.coarse_step_nm:.0f} nm){self._at_most()}")
            hit = self._motor_step(ctx, p.coarse_step_nm, z_work, probe, detect_v, "coarse")
        z_hit, a_hit = hit
        # Fine: the amplitude has started to fall. 26 nm motor steps; each extension back
        # to the previous contact point uses fine probes and stops at the setpoint.
        self._report(ctx, f"approach: amplitude falling ({a_hit / a_free:.2f} of free); fine steps")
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
            model.start_phase("fine", fine_left_nm=(res.trace_amplitude_v[-1] - setpoint_v) * p.photodiode_nm_per_v)
            self._report(ctx, f"approach: fine step {res.fine_steps}{self._at_most()}")
            stop = self._motor_step(ctx, p.fine_step_nm, z_ref, fine_probe, setpoint_v, "fine")
        res.z_stop_nm, res.stop_amplitude_v = stop
        res.stop_fraction = res.stop_amplitude_v / a_free
        # Hand-over to the Z loop.
        model.start_phase("handover")
        self._report(ctx, "approach: handing over to the Z loop")
        res.error_stop_v = self._error_v(ctx)
        slope = (res.error_free_v - res.error_stop_v) / max(a_free - res.stop_amplitude_v, 1e-12)
        res.reference_v = res.error_stop_v + slope * (setpoint_v - res.stop_amplitude_v)
        loop = make_zloop(rig, self.z.z_v, res.reference_v, p.kp, p.ki, p.filter_tau_s, lease=ctx.lease("z"))
        self.zloop = loop
        ctx.update_settings(zloop=loop.controller.settings())
        self._hand_over(ctx, loop)
        res.engaged = True
        r, _, _ = self.meter.wait_steady(self.f, rel_tol=p.settle_rel_tol, check=ctx.check)
        model.probe_done()
        model.start_phase("done")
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
