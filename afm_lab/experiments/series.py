"""Step-sensitivity series (thesis section 4.3.1, Tables 4.1-4.4).

For each B/Q in a list, repeat N times (default 15, ``LAB.step_repeats``): with the Z
loop holding the amplitude setpoint, hold the loop, record the photodiode for at least
``window_cycles`` (default 1000) steady cycles, apply a Z step through the loop (the
operator step, added at the loop's next tick), keep recording for the transient plus at
least ``window_cycles`` cycles, then measure the amplitude change with
``afm_lab.analysis.record.analyze_record`` (band-pass, per-cycle amplitude, windows
before and after the step). The step is removed and the loop re-enabled between repeats.
Finally ``afm_lab.analysis.stats.group_statistics`` compares every group with B = 0.

Timing. The step takes effect at a loop tick (every 30 ms), so the record must straddle
a tick: the procedure picks the first tick at least the "before" window ahead, starts
the record that window (plus a slack for the loop's recent jitter) before it, requests
the step, and waits on the clock (the loop ticks meanwhile, whichever the clock). The
step time is when that tick wrote Z (``z_written_s`` in the loop history; the plant
applies a Z write at the clock time of the call), given to the analysis as the manual
step onset (the thesis marked it by hand); the detected onset is recorded beside it. A
record whose step landed elsewhere (a late tick) is taken again.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from afm_lab.analysis.record import analyze_record
from afm_lab.analysis.stats import group_statistics
from afm_lab.config.limits import FGEN_5421, GAMMA_LIMIT, LAB, SCOPE_5122, SIM_INPUT, SIZES, STEPS
from afm_lab.config.params import param, validate_params
from afm_lab.errors import InputError, InstrumentTimeout
from afm_lab.experiments.base import Context, Procedure, ProcedureResult, require
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.experiments.measure import MAX_DRIVE_FREQ_HZ, Z_RANGE_NM, digitizer_rate_param, photodiode_param, AmplitudeMeter, choose_range_vpp, expected_amplitude_v
from afm_lab.experiments.zaxis import ZAxis, run_loop_for
from afm_lab.instruments.base import Record
from afm_lab.zcontrol import z_resolution_nm

log = logging.getLogger("afm_lab.experiments.series")

#: Records tried per repeat when the loop applies the step outside the planned window.
MAX_STEP_ATTEMPTS = 3
#: Record slack before and after the planned tick: this many times the loop's largest
#: recent jitter, at most ``MAX_SLACK_PERIODS`` loop periods.
SLACK_JITTER_FACTOR = 4.0
MAX_SLACK_PERIODS = 3.0
#: Ticks the recent jitter is taken over.
JITTER_TICKS = 200
#: Clock-time comparisons of planned and actual times tolerate float rounding, s.
TIME_TOL_S = 1e-9


@dataclass
class SeriesParams:
    """Step-sensitivity series request. ``q`` converts B/Q to B (from tuning);
    ``step_nm`` positive moves the sample towards the tip (the amplitude falls).

    ``quantize_step`` rounds the step to a whole number of Z-chain codes (thesis eq. 16,
    ``z_resolution_nm``): a step that is not a whole number of DAQ codes moves by one
    code more or less depending on where the loop's output sits, which scatters the
    changes by 1/6 for a 0.75 nm step. After a change of B the loop settles for at least
    ``group_settle_s`` and until the amplitude moves by less than
    ``group_settle_rel_tol`` per ``group_settle_s``, or by less than 1.5 Z codes' worth
    of amplitude (the loop dithers between codes; ``photodiode_nm_per_v`` converts), at
    most ``group_settle_max_s``."""

    freq_hz: float = param(LAB.resonance_hz, step=STEPS.freq_step_hz, unit="Hz", label="drive frequency", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                           help="drive frequency, from tuning")
    drive_v: float = param(LAB.drive_v, step=STEPS.drive_step_v, unit="V", label="drive amplitude", max=FGEN_5421.output_limit_v, min=0, min_inclusive=False,
                           help="drive amplitude A, from tuning")
    q: float = param(100.0, unit="", label="quality factor", max=SIM_INPUT.max_q, min=0, min_inclusive=False,
                     help="quality factor that converts B/Q to B, from tuning")
    b_over_q: tuple = param(LAB.series_b_over_q, unit="", label="B/Q values", min=-3 * GAMMA_LIMIT, max=3 * GAMMA_LIMIT, min_inclusive=False, max_inclusive=False, limit_note="(|B| < 3Q/4)", min_items=1,
                            help="B/Q of each group; every group is compared with B = 0")
    repeats: int = param(LAB.step_repeats, unit="", label="repeats", max=SIZES.max_count, min=2,
                         limit_note="(the statistics need two per group)", help="steps per B/Q group")
    step_nm: float = param(0.75, unit="nm", label="Z step", min=-Z_RANGE_NM, max=Z_RANGE_NM,
                           help="Z step, non-zero; positive moves the sample towards the tip")
    window_cycles: int = param(LAB.step_window_cycles, unit="cycles", label="window", max=SIZES.max_count, min=10,
                               help="cycles averaged before and after the step")
    transient_cycles: int = param(300, unit="cycles", label="transient", max=SIZES.max_count, min=0,
                                  help="cycles left out after the step (the loop's transient)")
    margin_cycles: int = param(100, unit="cycles", label="margin", max=SIZES.max_count, min=0,
                               help="extra cycles recorded at each end")
    group_settle_s: float = param(3.0, unit="s", label="group settle", max=SIZES.max_duration_s, min=0,
                                  help="least settling time of the loop after a change of B")
    group_settle_max_s: float = param(40.0, unit="s", label="group settle max", max=SIZES.max_duration_s, min=0,
                                      help="most settling time of the loop after a change of B")
    group_settle_rel_tol: float = param(1e-3, unit="", label="group settle tolerance", max=SIZES.max_rel_tol, min=0,
                                        min_inclusive=False,
                                        help="relative amplitude change per group_settle_s that counts as settled")
    repeat_settle_s: float = param(0.3, unit="s", label="repeat settle", max=SIZES.max_duration_s, min=0,
                                   help="loop time between repeats, after the step is removed")
    quantize_step: bool = param(True, unit="", label="whole Z codes",
                                help="round the step to a whole number of Z-chain codes")
    photodiode_nm_per_v: float = photodiode_param()
    digitizer_rate_hz: float = digitizer_rate_param("records")
    bandwidth_hz: float | None = param(None, unit="Hz", label="band-pass width", max=SCOPE_5122.max_sample_rate_hz / 2, kind="float", min=0,
                                       min_inclusive=False, none_means="the analysis default (relative to f)",
                                       help="band-pass bandwidth of the record analysis")
    save_records: bool = param(True, unit="", label="save records", help="keep each step's record in the run file")


#: Units of the ``steps`` table's columns.
STEP_UNITS = {"before_v": "V", "after_v": "V", "change_v": "V", "sensitivity_v_per_nm": "V/nm", "z_nm": "nm",
              "gap_nm_true": "nm"}


@dataclass
class SeriesRow:
    b_over_q: float
    B: float
    iteration: int
    before_v: float
    after_v: float
    change_v: float
    sensitivity_v_per_nm: float
    step_cycle: int
    detected_cycle: int
    z_nm: float
    gap_nm_true: float | None


@dataclass
class SeriesResult(ProcedureResult):
    rows: list = field(default_factory=list)
    groups: list = field(default_factory=list)
    step_nm: float = math.nan
    freq_hz: float = math.nan

    def changes_by_group(self) -> dict[str, list[float]]:
        """Amplitude changes (V) per B/Q label, in run order."""
        out: dict[str, list[float]] = {}
        for r in self.rows:
            out.setdefault(f"{r.b_over_q:g}", []).append(r.change_v)
        return out

    ARRAY_FIELDS = ("rows",)


class Series(Procedure):
    """Step-sensitivity series; needs ``zloop`` (the approach's loop)."""

    name = "series"

    def __init__(self, params: SeriesParams | None = None) -> None:
        super().__init__(params or SeriesParams())
        self._res = SeriesResult()
        self.drive: DriveControl | None = None
        self._records: list[tuple[str, Record, dict]] = []

    def validate(self, rig) -> None:
        p = self.params
        validate_params(p)
        require(p.step_nm != 0, "step_nm", p.step_nm, "a non-zero step in nm")
        if p.quantize_step:
            require(abs(p.step_nm) >= z_resolution_nm() / 2, "step_nm", p.step_nm,
                    f"at least half a Z code ({z_resolution_nm():.4g} nm)")
        drive = DriveControl(rig)
        for bq in p.b_over_q:
            try:
                drive.design(p.freq_hz, p.drive_v, float(bq) * p.q)
            except InputError as err:  # B = B/Q x q: the entry is B/Q
                if err.field not in ("peak_v", "B"):  # the peak, or B for this A
                    raise
                raise InputError("b_over_q", float(bq), err.limit, err.detail) from None
        n = self._record_samples(0.0)  # the slack shrinks to what the record memory leaves
        max_n = int(rig.digitizer.max_record_samples())
        if n > max_n:
            raise InputError("window_cycles", p.window_cycles, f"a record within {max_n} samples (needs {n})")

    def partial_result(self) -> SeriesResult:
        return self._res

    @property
    def records(self) -> list[tuple[str, Record, dict]]:
        """The step records taken: (name, Record, meta)."""
        return list(self._records)

    def actual_step_nm(self) -> float:
        """The step applied: ``step_nm``, or the nearest whole number of Z codes."""
        p = self.params
        if not p.quantize_step:
            return float(p.step_nm)
        lsb = z_resolution_nm()
        return round(p.step_nm / lsb) * lsb

    def _settle_group(self, ctx: Context, meter: AmplitudeMeter, f_hz: float):
        """Run the loop until the amplitude is steady (see SeriesParams); returns the
        last reading."""
        p = self.params
        run_loop_for(ctx, self.zloop, p.group_settle_s)
        prev = meter.read(f_hz)
        waited = p.group_settle_s
        code_v = 1.5 * z_resolution_nm() / p.photodiode_nm_per_v
        while waited < p.group_settle_max_s:
            run_loop_for(ctx, self.zloop, p.group_settle_s)
            waited += p.group_settle_s
            cur = meter.read(f_hz)
            if abs(cur.amplitude_v - prev.amplitude_v) <= max(p.group_settle_rel_tol * cur.amplitude_v, code_v):
                return cur
            prev = cur
        return prev

    def _pre_cycles(self) -> int:
        return self.params.window_cycles + self.params.margin_cycles

    def _post_cycles(self) -> int:
        p = self.params
        return p.transient_cycles + p.window_cycles + p.margin_cycles

    def _record_samples(self, slack_s: float) -> int:
        """Samples of a step record: the windows plus ``slack_s`` on each side."""
        p = self.params
        t = (self._pre_cycles() + self._post_cycles()) / p.freq_hz + 2.0 * slack_s
        return int(math.ceil(t * p.digitizer_rate_hz))

    def _slack_s(self, loop, max_samples: int) -> float:
        """How early the record starts and how much longer it lasts than the windows:
        ``SLACK_JITTER_FACTOR`` times the loop's largest recent jitter (0 on a clock
        that runs ticks on time), within ``MAX_SLACK_PERIODS`` periods and within what
        the digitizer's record memory (``max_samples``) leaves."""
        p = self.params
        jitter = loop.history(last_n=JITTER_TICKS)["jitter_s"]
        cap = MAX_SLACK_PERIODS * loop.period_s
        memory_s = (max_samples - 1) / p.digitizer_rate_hz - (self._pre_cycles() + self._post_cycles()) / p.freq_hz
        cap = max(min(cap, 0.5 * memory_s), 0.0)
        if jitter.size == 0 or not np.all(np.isfinite(jitter)):
            return cap
        return min(SLACK_JITTER_FACTOR * max(float(jitter.max()), 0.0), cap)

    # -- one repeat ----------------------------------------------------------------------
    def _acquire_step(self, ctx: Context, f_hz: float, range_vpp: float):
        """Record across one Z step applied by the loop; returns (Record, step time from
        the record start in s), or None when the step did not land where planned (a late
        tick: too little of the record before or after it)."""
        p, rig, loop = self.params, ctx.rig, self.zloop
        clock, dig = rig.clock, rig.digitizer
        pre_s = self._pre_cycles() / f_hz
        post_s = self._post_cycles() / f_hz
        slack_s = self._slack_s(loop, int(dig.max_record_samples()))
        n = self._record_samples(slack_s)
        loop.hold()
        loop.ensure_running()
        period = loop.period_s
        # The tick that will apply the step: the first one far enough ahead.
        t_tick = loop.next_tick_s()
        while t_tick - clock.now() < pre_s + slack_s:
            t_tick += period
        clock.sleep_until(t_tick - pre_s - slack_s)
        dig.configure_vertical(range_vpp)
        dig.configure_horizontal(p.digitizer_rate_hz, n)
        dig.configure_trigger("immediate")
        dig.initiate()
        t0 = dig.record_info().t0_s
        t_end = t0 + n / p.digitizer_rate_hz
        while t_tick - t0 < pre_s - TIME_TOL_S:  # started late (a busy machine): a later tick, if the slack allows
            t_tick += period
        # Request the step after the tick before the planned one (records longer than a
        # period wait into the record first; the step applies at the next tick).
        clock.sleep_until(t_tick - 0.5 * period)
        while loop.running and loop.next_tick_s() < t_tick - 1e-9:
            clock.sleep(1e-4)  # the tick before the planned one has not finished (a late loop thread)
        t_request = clock.now()
        loop.step_nm(self.step_nm)
        # Do not poll during the record: a simulated plant computes the record when it
        # is polled, and the loop's tick must reach the plant while the window is open.
        clock.sleep_until(t_end)
        while dig.acquisition_status() != "complete":
            ctx.check()
            if clock.now() > t_end + 5.0:
                raise InstrumentTimeout("the step record did not complete")
            clock.sleep(1e-3)
        volts = np.asarray(dig.fetch(0, n), dtype=float)
        info = dig.record_info()
        rec = Record(volts=volts, sample_rate_hz=info.sample_rate_hz, t0_s=info.t0_s,
                     vertical_range_vpp=info.vertical_range_vpp, channel=info.channel)
        hist = loop.history(last_n=int(math.ceil((clock.now() - t_request) / period)) + 4)
        after = np.flatnonzero(hist["z_written_s"] >= t_request - 1e-12)
        # The tick that applied the step: the first one writing after the request whose step differs.
        applied = [int(i) for i in after if i > 0 and hist["step_v"][i] != hist["step_v"][i - 1]]
        if not applied:
            log.info("series: no loop tick applied the step inside the record; taking it again")
            return None
        t_step = float(hist["z_written_s"][applied[0]])
        if t_step - t0 < pre_s - TIME_TOL_S or t_end - t_step < post_s - TIME_TOL_S:
            log.info("series: the step landed %.3f ms into a %.3f ms record (planned %.3f ms, slack %.3f ms); "
                     "taking it again", 1e3 * (t_step - t0), 1e3 * (t_end - t0), 1e3 * (t_tick - t0), 1e3 * slack_s)
            return None
        return rec, t_step - t0

    def _measure_step(self, ctx: Context, f_hz: float, range_vpp: float):
        """One step record and its analysis: (record, analysis, step time s, detected
        onset cycle), or None when the record holds no usable step."""
        p = self.params
        got = self._acquire_step(ctx, f_hz, range_vpp)
        if got is None:
            return None
        rec, t_step = got
        kw = dict(freq_hz=f_hz, bandwidth_hz=p.bandwidth_hz, window_cycles=p.window_cycles,
                  settle_cycles=p.transient_cycles)
        try:
            auto = analyze_record(rec, **kw, step_nm=self.step_nm)
        except InputError:
            auto = None
        detected = auto.step.step.onset_cycle if auto is not None else -1
        ana = analyze_record(rec, **kw, step_time_s=t_step, step_nm=self.step_nm)
        return rec, ana, t_step, detected

    def execute(self, ctx: Context) -> SeriesResult:
        p, res, rig = self.params, self._res, ctx.rig
        if self.zloop is None:
            raise InputError("zloop", None, "a Z loop holding the amplitude (run the approach first)")
        res.step_nm = self.step_nm = self.actual_step_nm()
        z = ZAxis(rig)
        drive = self.drive = DriveControl(rig, lease=ctx.lease("generator"))
        b_values = [float(bq) * p.q for bq in p.b_over_q]
        peaks = [drive.design(p.freq_hz, p.drive_v, b).peak_v for b in b_values]
        drive.gain_headroom = max(peaks) / peaks[0]
        guess = expected_amplitude_v(p.drive_v)
        meter = AmplitudeMeter(rig, p.digitizer_rate_hz, 100, expected_peak_v=guess, cancel=ctx.cancel,
                               clock=ctx.clock)
        plant = getattr(rig, "plant", None)
        total = len(b_values) * p.repeats
        k = 0
        steps = ctx.rows("steps", STEP_UNITS)  # each step's row and record are in the run file once measured
        ctx.update_settings(zloop=self.zloop.controller.settings())
        for bq, b in zip(p.b_over_q, b_values):
            ctx.report(k / total, f"series B/Q={bq:g}: settling")
            wf = drive.set(p.freq_hz, p.drive_v, b, sleep=ctx.sleep)
            ctx.update_settings(drive=wf.as_dict())
            res.freq_hz = wf.freq_hz
            self.zloop.enable()
            r = self._settle_group(ctx, meter, wf.freq_hz)
            range_vpp = choose_range_vpp(rig.digitizer.vertical_ranges_vpp(), r.amplitude_v * (1 + b / p.q), 1.5)
            for it in range(1, p.repeats + 1):
                ctx.report(k / total, f"series B/Q={bq:g}: repeat {it}/{p.repeats}")
                self.zloop.set_step_v(0.0)
                self.zloop.enable()
                run_loop_for(ctx, self.zloop, p.repeat_settle_s)
                gap = float(plant.gap_nm()) if plant is not None else None
                got = None
                for _attempt in range(MAX_STEP_ATTEMPTS):
                    got = self._measure_step(ctx, wf.freq_hz, range_vpp)
                    if got is not None:
                        break
                    self.zloop.set_step_v(0.0)  # no usable step in the record: undo, settle, retry
                    self.zloop.enable()
                    run_loop_for(ctx, self.zloop, p.repeat_settle_s)
                if got is None:
                    raise InstrumentTimeout(f"no usable Z step in {MAX_STEP_ATTEMPTS} records (the loop "
                                            "applied it outside the planned window each time)")
                rec, ana, t_step, detected = got
                s = ana.step
                row = SeriesRow(float(bq), b, it, s.before.mean, s.after.mean, s.change,
                                float(s.sensitivity) if s.sensitivity is not None else math.nan,
                                int(s.step.onset_cycle), int(detected), z.z_nm, gap)
                if p.save_records:
                    name = f"bq{bq:g}_rep{it:02d}"
                    meta = {"b_over_q": float(bq), "B": b, "iteration": it, "step_nm": self.step_nm,
                            "step_time_s": t_step, "freq_hz": wf.freq_hz}
                    self._records.append((name, rec, meta))
                    ctx.add_record(name, rec, meta)  # the record first: a row always has its record
                res.rows.append(row)
                steps.add({k_: math.nan if v is None else v for k_, v in row.__dict__.items()})
                k += 1
        self.zloop.set_step_v(0.0)
        self.zloop.enable()
        drive.set(p.freq_hz, p.drive_v, 0.0, sleep=ctx.sleep)
        res.groups = [g.as_dict() for g in group_statistics(res.changes_by_group())]
        return res

    def write_results(self, writer, result: SeriesResult) -> None:
        # the records and the steps table were written step by step (execute)
        if result.groups:
            writer.add_table("groups", {
                "label": np.array([g["label"] for g in result.groups]),
                "n": np.array([g["n"] for g in result.groups]),
                "mean": np.array([g["mean"] for g in result.groups]),
                "variance": np.array([g["variance"] for g in result.groups]),
                "p_student": np.array([math.nan if g["p_student"] is None else g["p_student"] for g in result.groups]),
                "p_welch": np.array([math.nan if g["p_welch"] is None else g["p_welch"] for g in result.groups]),
                "change_percent": np.array([g["change_percent"] for g in result.groups]),
                **{k: np.array([math.nan if g.get(k) is None else g[k] for g in result.groups])
                   for k in ("p_dunnett", "p_holm")},
            }, units={"mean": "V", "variance": "V^2", "change_percent": "%"})
        writer.add_result("series", result.summary())
        if self.zloop is not None:
            writer.update_settings(zloop=self.zloop.controller.settings())
