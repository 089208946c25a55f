"""Cantilever tuning (thesis section 3.3.2): sweep the drive frequency around a nominal
resonance, fit the driven-oscillator amplitude for f0 and Q, then set the drive amplitude
that gives a requested free amplitude at f0.

The fit is the linear cantilever's amplitude (``afm_lab.sim.physics.linear.transfer_norm``):
A(f) = A_res / Q * |G(f / f0)|, fitted with ``scipy.optimize.curve_fit`` in (f0, Q,
A_res), not the frequency of the largest reading. The sweep is two passes: a coarse one
over the whole span to find the peak, then a fine one over a few line widths around it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import curve_fit

from afm_lab.config.limits import FGEN_5421, LAB, SIZES, STEPS
from afm_lab.config.params import param, validate_params
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.experiments.base import Context, Procedure, ProcedureResult, require
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.experiments.measure import MAX_DRIVE_FREQ_HZ, Z_RANGE_NM, digitizer_rate_param, photodiode_param, AmplitudeMeter, expected_amplitude_v
from afm_lab.sim.physics.linear import free_amplitude_norm


@dataclass
class ResonanceFit:
    """Fitted resonance: frequency (Hz), quality factor, amplitude at f0 (V) and the
    one-sigma uncertainties from the fit covariance."""

    f0_hz: float
    q: float
    peak_amplitude_v: float
    f0_stderr_hz: float
    q_stderr: float
    residual_rms_v: float


def oscillator_amplitude(freq_hz, f0_hz: float, q: float, peak_amplitude_v: float):
    """Driven damped oscillator amplitude at ``freq_hz`` with ``peak_amplitude_v`` at f0."""
    beta = np.asarray(freq_hz, dtype=float) / f0_hz
    return free_amplitude_norm(beta, q, peak_amplitude_v / q)  # |G| x drive; |G(1)| = Q


def fit_resonance(freqs_hz, amplitudes_v, stderr_v=None) -> ResonanceFit:
    """Fit ``oscillator_amplitude`` to a measured response; raises InputError when there
    are fewer than 4 points or the fit does not converge."""
    f = np.asarray(freqs_hz, dtype=float)
    a = np.asarray(amplitudes_v, dtype=float)
    if f.size < 4 or f.size != a.size:
        raise InputError("sweep points", f.size, ">= 4 frequencies with one amplitude each")
    order = np.argsort(f)
    f, a = f[order], a[order]
    i = int(np.argmax(a))
    f0 = float(f[i])
    a_max = float(a[i])
    above = f[a >= a_max / math.sqrt(2.0)]
    width = float(above.max() - above.min()) if above.size >= 2 else float(f.max() - f.min()) / 2.0
    q0 = min(max(f0 / max(width, 1e-9 * f0), 2.0), 1e5)
    sigma = None
    if stderr_v is not None:
        s = np.asarray(stderr_v, dtype=float)[order]
        # Floor at 0.2 % of the peak: the model, not only the noise, limits the fit.
        sigma = np.maximum(s, 2e-3 * a_max)
    try:
        popt, pcov = curve_fit(oscillator_amplitude, f, a, p0=(f0, q0, a_max), sigma=sigma,
                               bounds=([f.min(), 1.0, 0.0], [f.max(), 1e6, 10.0 * a_max + 1e-12]),
                               maxfev=20000)
    except (RuntimeError, ValueError) as exc:
        raise InputError("sweep", f"{f.size} points", "a response with a resolvable resonance peak", str(exc)) from None
    perr = np.sqrt(np.clip(np.diag(pcov), 0.0, np.inf))
    resid = a - oscillator_amplitude(f, *popt)
    return ResonanceFit(float(popt[0]), float(popt[1]), float(popt[2]), float(perr[0]), float(perr[1]),
                        float(np.sqrt(np.mean(resid**2))))


#: Units of the ``sweep`` table's columns.
SWEEP_UNITS = {"freq_hz": "Hz", "amplitude_v": "V", "stderr_v": "V"}


@dataclass
class TuneParams:
    """Tuning request. Frequencies in Hz, volts at the generator, nm of free amplitude.

    ``target_free_amplitude_nm`` is converted to photodiode volts with
    ``photodiode_nm_per_v`` (the calibration's factor; the lab default until calibrated).
    When the largest coarse reading is at an edge of the span, the span is moved there
    (up to ``max_span_moves`` times) before the fine pass.
    """

    nominal_hz: float = param(LAB.resonance_hz, unit="Hz", label="nominal resonance", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                              help="centre of the coarse sweep")
    span_hz: float = param(20e3, unit="Hz", label="sweep span", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                           help="width of the coarse sweep (less than the nominal frequency)")
    coarse_points: int = param(21, unit="", label="coarse points", max=SIZES.max_measured_points, min=5, help="frequencies of the coarse sweep")
    fine_points: int = param(25, unit="", label="fine points", max=SIZES.max_measured_points, min=5,
                             help="frequencies of the fine sweep around the coarse peak")
    fine_linewidths: float = param(3.0, unit="", label="fine half-width", max=SIZES.max_measured_points, min=0, min_inclusive=False,
                                   help="half-width of the fine sweep in line widths f0/Q")
    sweep_drive_v: float = param(0.01, step=STEPS.drive_step_v, unit="V", label="sweep drive", max=FGEN_5421.output_limit_v, min=0, min_inclusive=False,
                                 help="drive amplitude during the sweep (within the output limit)")
    target_free_amplitude_nm: float = param(LAB.free_amplitude_nm, unit="nm", label="target free amplitude", max=Z_RANGE_NM,
                                            min=0, min_inclusive=False, cli="target-nm",
                                            help="free amplitude the drive is set for at f0")
    photodiode_nm_per_v: float = photodiode_param("photodiode factor that converts the target amplitude to volts")
    cycles_per_block: int = param(150, unit="cycles", label="cycles per reading", max=SIZES.max_count, min=20,
                                  help="drive cycles per amplitude reading")
    digitizer_rate_hz: float = digitizer_rate_param()
    settle_rel_tol: float = param(2e-3, unit="", label="settle tolerance", max=SIZES.max_rel_tol, min=0, min_inclusive=False,
                                  help="relative change between readings that counts as steady")
    max_span_moves: int = param(3, unit="", label="span moves", max=SIZES.max_count, min=0,
                                help="times the span may move to an edge holding the peak")


@dataclass
class TuneResult(ProcedureResult):
    """Resonance found (Hz, Q), the drive set for the requested free amplitude."""

    f0_hz: float = math.nan
    q: float = math.nan
    f0_stderr_hz: float = math.nan
    q_stderr: float = math.nan
    max_reading_hz: float = math.nan
    peak_amplitude_v: float = math.nan
    sweep_drive_v: float = math.nan
    drive_v: float = math.nan
    drive_freq_hz: float = math.nan
    free_amplitude_v: float = math.nan
    free_amplitude_nm: float = math.nan
    drive_gain_nm_per_v: float = math.nan
    photodiode_nm_per_v: float = math.nan
    span_moves: int = 0
    freqs_hz: list = field(default_factory=list)
    amplitudes_v: list = field(default_factory=list)
    stderr_v: list = field(default_factory=list)

    ARRAY_FIELDS = ("freqs_hz", "amplitudes_v", "stderr_v")


class Tune(Procedure):
    """Tuning procedure; ``Tune(TuneParams(...)).run(rig, progress, cancel, run_path)``."""

    name = "tune"
    resources = ("generator", "digitizer")

    def __init__(self, params: TuneParams | None = None) -> None:
        super().__init__(params or TuneParams())
        self._res = TuneResult()

    def validate(self, rig) -> None:
        p = self.params
        validate_params(p)
        require(p.span_hz < p.nominal_hz, "span_hz", p.span_hz, f"0 < span < nominal_hz ({p.nominal_hz:g} Hz)")
        limit = float(rig.generator.output_limit_v())
        if p.sweep_drive_v > limit:
            raise LimitExceeded("sweep_drive_v", p.sweep_drive_v, f"<= {limit:g} V output limit")
        max_rate = float(rig.digitizer.max_sample_rate_hz())
        if not 0 < p.digitizer_rate_hz <= max_rate:
            raise LimitExceeded("digitizer_rate_hz", p.digitizer_rate_hz, f"<= {max_rate:g} S/s")
        DriveControl(rig).design(p.nominal_hz + p.span_hz / 2, p.sweep_drive_v)  # limits, before any output

    def partial_result(self) -> TuneResult:
        return self._res

    def _measure(self, ctx: Context, drive: DriveControl, meter: AmplitudeMeter, freq_hz: float, drive_v: float):
        wf = drive.set(freq_hz, drive_v, 0.0, sleep=ctx.sleep)
        reading, _, _ = meter.wait_steady(wf.freq_hz, rel_tol=self.params.settle_rel_tol, check=ctx.check)
        return wf.freq_hz, reading

    def _point(self, sweep, freq_hz: float, reading) -> None:
        res = self._res
        res.freqs_hz.append(freq_hz)
        res.amplitudes_v.append(reading.amplitude_v)
        res.stderr_v.append(reading.stderr_v)
        sweep.add({"freq_hz": freq_hz, "amplitude_v": reading.amplitude_v, "stderr_v": reading.stderr_v})

    def execute(self, ctx: Context) -> TuneResult:
        p, res, rig = self.params, self._res, ctx.rig
        res.sweep_drive_v = p.sweep_drive_v
        res.photodiode_nm_per_v = p.photodiode_nm_per_v
        drive = self.drive = DriveControl(rig, lease=ctx.lease("generator"))
        expected_v = expected_amplitude_v(p.sweep_drive_v, p.photodiode_nm_per_v)
        meter = AmplitudeMeter(rig, p.digitizer_rate_hz, p.cycles_per_block, expected_peak_v=expected_v,
                               cancel=ctx.cancel)
        n_total = p.coarse_points + p.fine_points + 1
        done = 0
        sweep = ctx.rows("sweep", SWEEP_UNITS)  # each point is in the run file once measured
        centre = p.nominal_hz
        for attempt in range(p.max_span_moves + 1):
            coarse = np.linspace(centre - p.span_hz / 2, centre + p.span_hz / 2, p.coarse_points)
            first = len(res.freqs_hz)
            for f in coarse:
                ctx.report(min(done / n_total, 0.5), f"tune coarse {f / 1e3:.2f} kHz")
                f_act, r = self._measure(ctx, drive, meter, float(f), p.sweep_drive_v)
                self._point(sweep, f_act, r)
                done += 1
            k = int(np.argmax(res.amplitudes_v[first:]))
            if 0 < k < p.coarse_points - 1:
                break
            # The peak is at an edge of the span (section 3.3.2: "increase the sweep width"):
            # move the span so that edge becomes its centre, and sweep again.
            if attempt == p.max_span_moves:
                raise InputError("nominal_hz", p.nominal_hz, "a span that holds the resonance peak",
                                 f"the amplitude still rises at {coarse[k] / 1e3:.2f} kHz after "
                                 f"{p.max_span_moves} moves of the {p.span_hz / 1e3:g} kHz span")
            centre = float(coarse[k])
            res.span_moves += 1
        i = int(np.argmax(res.amplitudes_v))
        f_peak = res.freqs_hz[i]
        try:
            q_est = fit_resonance(res.freqs_hz, res.amplitudes_v).q
        except InputError:
            q_est = p.nominal_hz / (p.span_hz / 4)
        half = p.fine_linewidths * f_peak / max(q_est, 1.0)
        half = min(max(half, 2 * (coarse[1] - coarse[0])), p.span_hz / 2)
        for f in np.linspace(f_peak - half, f_peak + half, p.fine_points):
            ctx.report(done / n_total, f"tune fine {f / 1e3:.3f} kHz")
            f_act, r = self._measure(ctx, drive, meter, float(f), p.sweep_drive_v)
            self._point(sweep, f_act, r)
            done += 1
        fit = fit_resonance(res.freqs_hz, res.amplitudes_v, res.stderr_v)
        res.f0_hz, res.q = fit.f0_hz, fit.q
        res.f0_stderr_hz, res.q_stderr = fit.f0_stderr_hz, fit.q_stderr
        res.peak_amplitude_v = fit.peak_amplitude_v
        res.max_reading_hz = float(res.freqs_hz[int(np.argmax(res.amplitudes_v))])
        # The free response is linear in the drive: scale to the requested amplitude.
        target_v = p.target_free_amplitude_nm / p.photodiode_nm_per_v
        drive_v = p.sweep_drive_v * target_v / fit.peak_amplitude_v
        limit = float(rig.generator.output_limit_v())
        if drive_v > limit:
            raise LimitExceeded("target_free_amplitude_nm", p.target_free_amplitude_nm,
                                f"needs {drive_v:.4g} V of drive, above the {limit:g} V output limit")
        ctx.report(done / n_total, f"tune: f0 {fit.f0_hz / 1e3:.3f} kHz, Q {fit.q:.1f}; setting drive {drive_v * 1e3:.2f} mV")
        meter.range_vpp = meter.ranges[-1]
        f_act, r = self._measure(ctx, drive, meter, fit.f0_hz, drive_v)
        res.drive_v = drive_v
        res.drive_freq_hz = f_act
        res.free_amplitude_v = r.amplitude_v
        res.free_amplitude_nm = r.amplitude_v * p.photodiode_nm_per_v
        res.drive_gain_nm_per_v = res.free_amplitude_nm / drive_v
        self.drive = drive
        return res

    def write_results(self, writer, result: TuneResult) -> None:
        # the sweep table was written point by point (execute)
        writer.add_result("tune", result.summary())
        drive = getattr(self, "drive", None)
        if drive is not None and drive.current is not None:
            writer.update_settings(drive=drive.current.as_dict())
