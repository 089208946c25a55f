"""Frequency response at a held tip-sample distance (thesis sections 3.3.4 steps 7-9,
3.3.5 and 4.3.2, Figure 4.11).

For each distance (given as the amplitude fraction the Z loop sets at the reference
frequency, or the Z held as it is) the loop is held, then for each B the drive frequency
is stepped (0.1 kHz by default) with burst switching (``DriveControl``), the procedure
waits for steady state checked from the signal (consecutive block amplitudes agree), and
acquires a record of ``acquire_cycles`` cycles whose amplitude is recorded: the
first-harmonic (lock-in) amplitude and the thesis's half peak-to-peak per cycle
(``afm_lab.analysis.amplitude``), both in volts.

Each sweep starts from rest (the drive is switched off and the cantilever rings down
first), like the physics core's sweeps, so both see the same branch history. The drop
(forward) and jump (reverse) frequencies use the physics core's amplitude criterion
(a fall or rise between neighbouring points by more than
``afm_lab.sim.physics.studies.JUMP_FRACTION`` of the larger amplitude); the physics core also
uses contact, which a measurement cannot see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from afm_lab.analysis.amplitude import per_cycle_amplitude
from afm_lab.analysis.lockin import lockin
from afm_lab.config.limits import FGEN_5421, LAB, SIZES, STEPS
from afm_lab.config.params import param, validate_params
from afm_lab.drive import plan_sweep
from afm_lab.drive.limits import largest_record_samples
from afm_lab.drive.plan import DIRECTIONS
from afm_lab.errors import InputError
from afm_lab.experiments.base import Context, Procedure, ProcedureResult, require
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.experiments.measure import MAX_DRIVE_FREQ_HZ, digitizer_rate_param, AmplitudeMeter, expected_amplitude_v
from afm_lab.experiments.zaxis import ZAxis, run_loop_for
from afm_lab.sim.physics.studies import JUMP_FRACTION, find_drop, find_jump


def drop_index(amplitudes, jump_fraction: float = JUMP_FRACTION) -> int | None:
    """Index of the first point that fell below (1 - jump_fraction) of the one before
    (``afm_lab.sim.physics.studies.find_drop`` without contact; amplitudes are >= 0)."""
    return find_drop(np.asarray(amplitudes, dtype=float), None, jump_fraction)


def jump_index(amplitudes, jump_fraction: float = JUMP_FRACTION) -> int | None:
    """Index of the first point whose predecessor is below (1 - jump_fraction) of it
    (``afm_lab.sim.physics.studies.find_jump`` without contact; amplitudes are >= 0)."""
    return find_jump(np.asarray(amplitudes, dtype=float), None, jump_fraction)


@dataclass
class FreqRespParams:
    """Frequency-response request (Hz, V; B as in eq. 22; fractions of free amplitude).

    ``setpoint_fractions``: distances, each set by the Z loop holding that fraction of
    ``free_amplitude_v`` at ``reference_hz`` before it is held; None holds the current Z.
    ``error_per_amplitude``: d(error signal)/d(amplitude), from the approach (an RMS
    converter gives 1/sqrt(2)). ``record_resolution_hz`` (None: ``step_hz``) sets the
    drive record length N = fs / resolution: the shortest records that still hold every
    frequency of the plan, so each burst switch waits at most 1/resolution and the held
    distance drifts as little as possible during the sweep.
    """

    start_hz: float = param(LAB.resonance_hz - 3e3, unit="Hz", label="start frequency", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                            help="first frequency of the sweep")
    stop_hz: float = param(LAB.resonance_hz + 6e3, unit="Hz", label="stop frequency", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                           help="last frequency of the sweep")
    step_hz: float = param(100.0, unit="Hz", label="frequency step", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                           help="frequency step (the thesis uses 100 Hz)")
    direction: str = param("up", unit="", label="direction", choices=DIRECTIONS,
                           help="sweep direction (up-down: up, then back down)")
    drive_v: float = param(LAB.drive_v, step=STEPS.drive_step_v, unit="V", label="drive amplitude", max=FGEN_5421.output_limit_v, min=0, min_inclusive=False,
                           help="drive amplitude A")
    B_values: tuple = param((0.0,), unit="", label="B values", min_items=1, cli="B",
                            help="bi-harmonic B values (eq. 22), one sweep each")
    setpoint_fractions: tuple | None = param(None, unit="", label="distances", kind="floats", min=0.05, max=1.0,
                                             min_inclusive=False, max_inclusive=False, cli="distances",
                                             none_means="hold the Z as it is (after an approach: its setpoint)",
                                             help="amplitude fractions of free the Z loop sets before each sweep")
    reference_hz: float = param(LAB.resonance_hz, unit="Hz", label="reference frequency", max=MAX_DRIVE_FREQ_HZ, min=0,
                                min_inclusive=False, help="drive frequency at which the distances are set")
    free_amplitude_v: float | None = param(None, unit="V", label="free amplitude", kind="float", min=0,
                                           min_inclusive=False, none_means="unknown (no distances can be set)",
                                           help="free amplitude at the reference frequency, from the approach")
    error_per_amplitude: float = param(1.0 / math.sqrt(2.0), unit="V/V", label="error per amplitude",
                                       help="change of the error signal per volt of amplitude, from the approach")
    distance_settle_s: float = param(6.0, unit="s", label="distance settle", max=SIZES.max_duration_s, min=0,
                                     help="loop time per correction while a distance is set")
    rest_s: float = param(2e-3, unit="s", label="rest", max=SIZES.max_duration_s, min=0, help="drive off before each sweep (ring-down)")
    acquire_cycles: int = param(300, unit="cycles", label="acquired cycles", max=SIZES.max_count, min=20,
                                help="cycles acquired per frequency")
    cycles_per_block: int = param(100, unit="cycles", label="cycles per reading", max=SIZES.max_count, min=20,
                                  help="drive cycles per steady-state reading")
    settle_rel_tol: float = param(2e-3, unit="", label="settle tolerance", max=SIZES.max_rel_tol, min=0, min_inclusive=False,
                                  help="relative change between readings that counts as steady")
    max_settle_blocks: int = param(40, unit="", label="settle readings", max=SIZES.max_count, min=1,
                                   help="readings allowed per frequency before moving on unsettled")
    digitizer_rate_hz: float = digitizer_rate_param()
    record_resolution_hz: float | None = param(None, unit="Hz", label="record resolution", max=MAX_DRIVE_FREQ_HZ, kind="float", min=0,
                                               min_inclusive=False, none_means="the frequency step",
                                               help="frequency resolution of the drive records")


@dataclass
class FreqRespCurve:
    """One sweep: a distance, a B, the amplitude at each frequency in run order."""

    label: str
    B: float
    setpoint_fraction: float | None
    z_nm: float
    gap_nm_true: float | None
    gap_nm_true_points: list = field(default_factory=list)
    freq_hz: list = field(default_factory=list)
    leg: list = field(default_factory=list)
    amplitude_v: list = field(default_factory=list)
    amplitude_p2p_v: list = field(default_factory=list)
    settle_blocks: list = field(default_factory=list)
    converged: list = field(default_factory=list)
    drop_freq_hz: float | None = None
    last_high_freq_hz: float | None = None
    jump_freq_hz: float | None = None

    def legs(self, name: str):
        """(freq_hz, amplitude_v) arrays of the 'up' or 'down' leg."""
        idx = [i for i, g in enumerate(self.leg) if g == name]
        return np.array(self.freq_hz)[idx], np.array(self.amplitude_v)[idx]

    def find_branches(self) -> None:
        """Drop (up leg) and jump (down leg) frequencies by the physics core's criterion."""
        f, a = self.legs("up")
        k = drop_index(a) if f.size > 1 else None
        self.drop_freq_hz = float(f[k]) if k is not None else None
        self.last_high_freq_hz = float(f[k - 1]) if k is not None else None
        f, a = self.legs("down")
        k = jump_index(a) if f.size > 1 else None
        self.jump_freq_hz = float(f[k]) if k is not None else None

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class FreqRespResult(ProcedureResult):
    curves: list = field(default_factory=list)
    free_amplitude_v: float | None = None

    def summary(self) -> dict:
        d = self.to_dict()
        d["curves"] = [{k: v for k, v in c.items() if not isinstance(v, list)} for c in d["curves"]]
        return d


#: Units of the ``curve<i>`` tables' columns.
CURVE_UNITS = {"freq_hz": "Hz", "amplitude_v": "V", "amplitude_p2p_v": "V", "gap_nm_true": "nm"}


def _curve_result(curve: "FreqRespCurve") -> dict:
    """A curve's scalar results (its points are in its table)."""
    return {k: v for k, v in curve.to_dict().items() if not isinstance(v, list)}


class FreqResp(Procedure):
    """Frequency response; needs ``zloop`` (from the approach) when distances are set."""

    name = "freqresp"

    def __init__(self, params: FreqRespParams | None = None) -> None:
        super().__init__(params or FreqRespParams())
        self._res = FreqRespResult()
        self.drive: DriveControl | None = None

    def validate(self, rig) -> None:
        p = self.params
        validate_params(p)
        if p.setpoint_fractions is not None:
            require(p.free_amplitude_v is not None and p.free_amplitude_v > 0, "free_amplitude_v",
                    p.free_amplitude_v, "> 0 V (needed to set distances by amplitude)")
        drive = self._drive_control(rig)
        try:
            self.plan = plan_sweep(p.start_hz, p.stop_hz, p.step_hz, p.direction,
                                   sample_rate_hz=drive.sample_rate_hz, n_samples=drive.n_samples,
                                   acquire_cycles=p.acquire_cycles, digitizer_rate_hz=p.digitizer_rate_hz)
        except InputError as err:
            if err.field != "n_samples":
                raise
            # The record length follows from the resolution: name the option that set it.
            largest = largest_record_samples(FGEN_5421.memory_samples)  # what plan_sweep checks against
            field = "record_resolution_hz" if p.record_resolution_hz is not None else "step_hz"
            value = p.record_resolution_hz if p.record_resolution_hz is not None else p.step_hz
            raise InputError(field, value, f">= {drive.sample_rate_hz / largest:g} Hz (fs/N: "
                             f"{drive.sample_rate_hz:g} S/s over the longest record that fits the generator's "
                             f"memory, {largest} samples)") from None
        for b in p.B_values:
            try:
                drive.design(p.stop_hz, p.drive_v, float(b))  # peak within the output limit
            except InputError as err:
                if err.field not in ("peak_v", "B"):  # the peak, or B for this A
                    raise
                raise InputError("B_values", float(b), err.limit, err.detail) from None

    def partial_result(self) -> FreqRespResult:
        return self._res

    def _drive_control(self, rig) -> DriveControl:
        p = self.params
        res_hz = p.record_resolution_hz if p.record_resolution_hz is not None else p.step_hz
        require(res_hz > 0, "record_resolution_hz", res_hz, "> 0 Hz")
        if p.record_resolution_hz is not None:  # the sweep's steps must be resolved by the records
            require(p.record_resolution_hz <= p.step_hz, "record_resolution_hz", p.record_resolution_hz,
                    f"<= step_hz ({p.step_hz:g} Hz)")
        base = DriveControl(rig)
        quantum = int(rig.generator.waveform_quantum_samples())
        # Round N up: the resolution fs/N must not exceed the step.
        n = max(int(math.ceil(base.sample_rate_hz / res_hz / quantum - 1e-9)) * quantum,
                int(rig.generator.min_waveform_samples()))
        return DriveControl(rig, sample_rate_hz=base.sample_rate_hz, n_samples=n)

    def _reference_drive(self, ctx: Context) -> None:
        """Drive at the reference frequency with the generator's fine default records (the
        sweep's short records could not hit it: 1 kHz off resonance is 20 % less free
        amplitude at Q = 100). Restarts the output: both record sets share its slots."""
        p = self.params
        self.drive.stop()
        self.ref_drive.current = None
        self.ref_drive.set(p.reference_hz, p.drive_v, 0.0, sleep=ctx.sleep)

    def _set_distance(self, ctx: Context, loop, fraction: float) -> None:
        """Let the loop hold ``fraction`` of the free amplitude at the reference frequency."""
        p = self.params
        target = fraction * p.free_amplitude_v
        self._reference_drive(ctx)
        loop.enable()
        for _ in range(3):
            r, _, _ = self.meter.wait_steady(self.ref_drive.current.freq_hz, check=ctx.check)
            if abs(r.amplitude_v - target) < 2e-3 * p.free_amplitude_v:
                break
            ref = loop.controller.reference_v + p.error_per_amplitude * (target - r.amplitude_v)
            loop.controller.set_reference_v(ref)
            run_loop_for(ctx, loop, p.distance_settle_s)
        loop.hold()

    def execute(self, ctx: Context) -> FreqRespResult:
        p, res, rig = self.params, self._res, ctx.rig
        res.free_amplitude_v = p.free_amplitude_v
        drive = self.drive = self._drive_control(rig)
        drive.lease = ctx.lease("generator")
        self.ref_drive = DriveControl(rig, lease=drive.lease)
        peaks = [drive.design(p.stop_hz, p.drive_v, float(b)).peak_v for b in p.B_values]
        drive.gain_headroom = max(peaks) / min(peaks)
        guess = (p.free_amplitude_v or expected_amplitude_v(p.drive_v))
        if self.zloop is not None:
            self.zloop.ensure_running()  # it ticks (held or holding a distance) while the sweep waits
        self.meter = AmplitudeMeter(rig, p.digitizer_rate_hz, p.cycles_per_block, expected_peak_v=guess,
                                    cancel=ctx.cancel, clock=ctx.clock)
        z = ZAxis(rig)
        distances = list(p.setpoint_fractions) if p.setpoint_fractions is not None else [None]
        ref0 = self.zloop.controller.reference_v if self.zloop is not None else None
        if distances[0] is not None and self.zloop is None:
            raise InputError("zloop", None, "a running Z loop (run the approach first) to set distances")
        n_sweeps = len(distances) * len(p.B_values)
        n_points = len(self.plan.points)
        k_sweep = 0
        for frac in distances:
            if frac is not None:
                ctx.report(k_sweep / n_sweeps, f"freqresp: setting distance {frac:g} of free amplitude")
                self._set_distance(ctx, self.zloop, frac)
            elif self.zloop is not None:
                self.zloop.hold()
            plant = getattr(rig, "plant", None)
            for b in p.B_values:
                b = float(b)
                label = (f"A/A0={frac:g}" if frac is not None else "held Z") + f", B={b:g}"
                curve = FreqRespCurve(label, b, frac, z.z_nm, None)
                res.curves.append(curve)
                i_curve = len(res.curves) - 1
                rows = ctx.rows(f"curve{i_curve}", CURVE_UNITS)  # each point is in the run file once measured
                # Start from rest, like the physics core's sweeps.
                drive.stop()
                ctx.sleep(p.rest_s)
                if plant is not None:
                    curve.gap_nm_true = float(plant.gap_nm())
                for i, pt in enumerate(self.plan.points):
                    frac_done = (k_sweep + i / n_points) / n_sweeps
                    ctx.report(frac_done, f"freqresp {label}: {pt.freq_hz / 1e3:.1f} kHz ({pt.leg})")
                    wf = drive.set(pt.freq_hz, p.drive_v, b, sleep=ctx.sleep)
                    _, blocks, ok = self.meter.wait_steady(wf.freq_hz, rel_tol=p.settle_rel_tol,
                                                           max_blocks=p.max_settle_blocks, check=ctx.check)
                    rec = self.meter.record(wf.freq_hz, p.acquire_cycles)
                    li = lockin(rec.volts, rec.sample_rate_hz, wf.freq_hz)
                    cyc = per_cycle_amplitude(rec.volts, rec.sample_rate_hz, wf.freq_hz)
                    curve.freq_hz.append(wf.freq_hz)
                    curve.leg.append(pt.leg)
                    curve.amplitude_v.append(float(li.amplitude))
                    curve.amplitude_p2p_v.append(float(np.mean(cyc.amplitude_v)))
                    curve.settle_blocks.append(int(blocks))
                    curve.converged.append(bool(ok))
                    row = {"freq_hz": wf.freq_hz, "leg": pt.leg, "amplitude_v": curve.amplitude_v[-1],
                           "amplitude_p2p_v": curve.amplitude_p2p_v[-1], "settle_blocks": int(blocks),
                           "converged": bool(ok)}
                    if plant is not None:
                        curve.gap_nm_true_points.append(float(plant.gap_nm()))
                        row["gap_nm_true"] = curve.gap_nm_true_points[-1]
                    rows.add(row)
                curve.find_branches()
                if ctx.writer is not None:
                    ctx.writer.add_result(f"curve{i_curve}", _curve_result(curve))
                k_sweep += 1
        # Leave the drive at the reference frequency, single harmonic, and the loop held
        # with the reference it had (the next procedure's enable returns to that distance).
        self._reference_drive(ctx)
        if ref0 is not None:
            self.zloop.controller.set_reference_v(ref0)
        return res

    def write_results(self, writer, result: FreqRespResult) -> None:
        # the curve tables were written point by point, each finished curve's result after it (execute)
        for i, c in enumerate(result.curves):
            if c.freq_hz and f"curve{i}" not in writer.result_names():  # the curve in progress
                writer.add_result(f"curve{i}", _curve_result(c))
        writer.add_result("freqresp", result.summary())
        writer.update_settings(plan=self.plan.as_dict() if hasattr(self, "plan") else {})
