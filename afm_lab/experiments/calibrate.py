"""Force calibration (thesis section 3.3.2, Figures 3.11-3.12): with the tip oscillating,
ramp the Z piezo towards the sample and back (a triangle), record the amplitude (volts)
against Z (nm), and take the amplitude conversion factor (nm/V) from the slope of the
contact region.

In the contact (tapping) region the tip meets the surface at the bottom of each swing,
so the amplitude shrinks by one nanometre per nanometre of extension: the slope of
amplitude (V) against Z (nm) is -1 / factor. The fit uses the points between
``fit_low_fraction`` and ``fit_high_fraction`` of the free amplitude, away from the
rounded knee where the tip starts to touch and the floor where it barely moves.

Before the ramp the surface is found: Z steps up from full retraction by a fraction of
the free amplitude at a time (so a single step can never press the tip in) until the
amplitude starts to fall. If the surface is beyond the Z range and the rig has a coarse
positioner, Z is retracted and the sample moved closer by less than the Z range, which
is safe by construction, and the search repeats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from afm_lab.config.limits import FGEN_5421, LAB, SIZES, STEPS
from afm_lab.config.params import param, validate_params
from afm_lab.zcontrol import z_resolution_nm
from afm_lab.errors import InputError, InstrumentError
from afm_lab.experiments.base import Context, Procedure, ProcedureResult, require
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.experiments.measure import MAX_DRIVE_FREQ_HZ, Z_RANGE_NM, digitizer_rate_param, AmplitudeMeter, expected_amplitude_v
from afm_lab.experiments.zaxis import ZAxis


#: Units of the ``approach`` and ``retract`` tables' columns.
RAMP_UNITS = {"z_nm": "nm", "amplitude_v": "V"}


@dataclass
class CalibrateParams:
    """Force-calibration request (Hz, V, nm, s)."""

    freq_hz: float = param(LAB.resonance_hz, step=STEPS.freq_step_hz, unit="Hz", label="drive frequency", max=MAX_DRIVE_FREQ_HZ, min=0, min_inclusive=False,
                           help="drive frequency, from tuning")
    drive_v: float = param(LAB.drive_v, step=STEPS.drive_step_v, unit="V", label="drive amplitude", max=FGEN_5421.output_limit_v, min=0, min_inclusive=False,
                           help="drive amplitude A, from tuning")
    ramp_step_nm: float = param(1.0, unit="nm", label="ramp step", max=Z_RANGE_NM, min=0, min_inclusive=False,
                                help="Z step of the force curve")
    search_step_fraction: float = param(0.4, unit="", label="search step", min=0, max=0.5, min_inclusive=False,
                                        help="Z step of the surface search, as a fraction of the free amplitude")
    touch_fraction: float = param(0.9, unit="", label="touch fraction", min=0, max=1, min_inclusive=False,
                                  max_inclusive=False,
                                  help="amplitude fraction of free that marks the surface (above fit_high)")
    stop_fraction: float = param(0.08, unit="", label="stop fraction", min=0, max=1, min_inclusive=False,
                                 max_inclusive=False,
                                 help="amplitude fraction of free at which the ramp turns back (below fit_low)")
    fit_low_fraction: float = param(0.2, unit="", label="fit from", min=0, max=1, min_inclusive=False,
                                    max_inclusive=False,
                                    help="lowest amplitude fraction of free in the slope fit")
    fit_high_fraction: float = param(0.8, unit="", label="fit to", min=0, max=1, min_inclusive=False,
                                     max_inclusive=False,
                                     help="highest amplitude fraction of free in the slope fit")
    back_off_nm: float | None = param(None, unit="nm", label="back-off", max=Z_RANGE_NM, kind="float", min=0,
                                      none_means="twice the free amplitude + 20 nm",
                                      help="Z retraction below the touch point where the ramp starts")
    creep_wait_s: float = param(6.0, unit="s", label="creep wait", max=SIZES.max_duration_s, min=0,
                                help="wait for piezo creep before the ramp")
    max_coarse_moves: int = param(10, unit="", label="coarse moves", max=SIZES.max_count, min=0,
                                  help="positioner moves allowed while searching for the surface")
    retract_leg: bool = param(True, unit="", label="retract leg", help="record the way back as well")
    photodiode_nm_per_v_guess: float = param(LAB.photodiode_nm_per_v, unit="nm/V", label="conversion guess", max=Z_RANGE_NM,
                                             min=0, min_inclusive=False,
                                             help="conversion factor assumed before the fit (sizes the search steps)")
    cycles_per_block: int = param(100, unit="cycles", label="cycles per reading", max=SIZES.max_count, min=1,
                                  help="drive cycles per amplitude reading")
    digitizer_rate_hz: float = digitizer_rate_param()
    settle_rel_tol: float = param(3e-3, unit="", label="settle tolerance", max=SIZES.max_rel_tol, min=0, min_inclusive=False,
                                  help="relative change between readings that counts as steady")


@dataclass
class CalibrateResult(ProcedureResult):
    """Conversion factor (nm/V) from the contact slope, and the curve behind it."""

    conversion_nm_per_v: float = math.nan
    slope_v_per_nm: float = math.nan
    slope_stderr_v_per_nm: float = math.nan
    fit_r2: float = math.nan
    fit_points: int = 0
    free_amplitude_v: float = math.nan
    free_amplitude_nm: float = math.nan
    contact_z_nm: float = math.nan
    freq_hz: float = math.nan
    drive_v: float = math.nan
    coarse_moves: int = 0
    z_approach_nm: list = field(default_factory=list)
    amplitude_approach_v: list = field(default_factory=list)
    z_retract_nm: list = field(default_factory=list)
    amplitude_retract_v: list = field(default_factory=list)
    fit_z_nm: list = field(default_factory=list)

    ARRAY_FIELDS = ("z_approach_nm", "amplitude_approach_v", "z_retract_nm", "amplitude_retract_v", "fit_z_nm")


def fit_contact_slope(z_nm, amplitude_v, free_amplitude_v: float, low_fraction: float = 0.2,
                      high_fraction: float = 0.8) -> dict:
    """Straight-line fit of amplitude (V) against Z (nm) over the contact region.

    Returns ``slope_v_per_nm``, ``intercept_v``, ``stderr``, ``r2``, ``n`` and
    ``conversion_nm_per_v`` (= -1/slope). Raises InputError with fewer than 3 points in
    the region or a non-negative slope.
    """
    z = np.asarray(z_nm, dtype=float)
    a = np.asarray(amplitude_v, dtype=float)
    sel = (a >= low_fraction * free_amplitude_v) & (a <= high_fraction * free_amplitude_v)
    if np.count_nonzero(sel) < 3:
        raise InputError("contact region", int(np.count_nonzero(sel)),
                         f">= 3 points with amplitude in {low_fraction:g}..{high_fraction:g} of free",
                         "use a smaller ramp_step_nm")
    fit = stats.linregress(z[sel], a[sel])
    if not fit.slope < 0:
        raise InputError("contact slope", fit.slope, "< 0 V/nm (amplitude must fall as Z extends)")
    return {"slope_v_per_nm": float(fit.slope), "intercept_v": float(fit.intercept),
            "stderr": float(fit.stderr), "r2": float(fit.rvalue**2), "n": int(np.count_nonzero(sel)),
            "conversion_nm_per_v": float(-1.0 / fit.slope), "z_nm": z[sel].tolist()}


class Calibrate(Procedure):
    """Force calibration; ``Calibrate(CalibrateParams(...)).run(rig, ...)``.

    Leaves the drive on at the calibration frequency and Z retracted by ``back_off_nm``
    below the touch point (out of contact); ``self.z_touch_nm`` tells where the surface
    was found.
    """

    name = "calibrate"
    resources = ("generator", "digitizer", "z", "positioner")

    def __init__(self, params: CalibrateParams | None = None) -> None:
        super().__init__(params or CalibrateParams())
        self._res = CalibrateResult()
        self.drive: DriveControl | None = None

    def validate(self, rig) -> None:
        p = self.params
        validate_params(p)
        require(p.stop_fraction < p.fit_low_fraction < p.fit_high_fraction < p.touch_fraction,
                "fit fractions", (p.stop_fraction, p.fit_low_fraction, p.fit_high_fraction, p.touch_fraction),
                "0 < stop < fit_low < fit_high < touch < 1")
        # A step below one Z code moves nothing: the ramp would never reach the stop.
        require(p.ramp_step_nm >= z_resolution_nm(), "ramp_step_nm", p.ramp_step_nm,
                f">= one Z code ({z_resolution_nm():.4g} nm)")
        DriveControl(rig).design(p.freq_hz, p.drive_v)

    def partial_result(self) -> CalibrateResult:
        return self._res

    def execute(self, ctx: Context) -> CalibrateResult:
        p, res, rig = self.params, self._res, ctx.rig
        if self.zloop is not None:  # the ramp drives Z directly: the loop must let go
            self.zloop.stop()
        z = self.z = ZAxis(rig)
        drive = self.drive = DriveControl(rig, lease=ctx.lease("generator"))
        guess_v = expected_amplitude_v(p.drive_v, p.photodiode_nm_per_v_guess)
        meter = AmplitudeMeter(rig, p.digitizer_rate_hz, p.cycles_per_block, expected_peak_v=guess_v, cancel=ctx.cancel)
        wf = drive.set(p.freq_hz, p.drive_v, 0.0, sleep=ctx.sleep)
        ctx.update_settings(drive=wf.as_dict())
        f = res.freq_hz = wf.freq_hz
        res.drive_v = p.drive_v

        def read(zn: float) -> float:
            z.set_nm(zn)
            r, _, _ = meter.wait_steady(f, rel_tol=p.settle_rel_tol, check=ctx.check)
            return r.amplitude_v

        ctx.report(0.02, "calibrate: free amplitude (Z retracted)")
        a_free = read(z.min_nm)
        res.free_amplitude_v = a_free
        if not a_free > 0:
            raise InstrumentError("no oscillation seen at the photodiode: check the drive")
        a_free_nm_guess = a_free * p.photodiode_nm_per_v_guess
        search_step = p.search_step_fraction * a_free_nm_guess
        # -- find the surface --
        z_touch = None
        while z_touch is None:
            zn = z.min_nm
            while zn < z.max_nm - 1e-9:
                zn = min(zn + search_step, z.max_nm)
                ctx.report(0.05 + 0.25 * (zn - z.min_nm) / (z.max_nm - z.min_nm), f"calibrate: searching Z {zn:.0f} nm")
                if read(zn) < p.touch_fraction * a_free:
                    z_touch = zn
                    break
            if z_touch is not None:
                break
            if rig.positioner is None or res.coarse_moves >= p.max_coarse_moves:
                z.retract_fully()
                raise InputError("surface", "not found", f"within the Z range {z.min_nm:.0f}..{z.max_nm:.0f} nm",
                                 f"after {res.coarse_moves} coarse moves; approach the sample first")
            # Retract, then move the sample closer by less than the Z range: the gap at
            # full retraction ends larger than it was at full extension.
            z.retract_fully()
            with ctx.starting("positioner", "a coarse move"):  # never one after STOP
                rig.positioner.move_nm((z.max_nm - z.min_nm) - 2.0 * a_free_nm_guess)
            res.coarse_moves += 1
        back_off = p.back_off_nm if p.back_off_nm is not None else 2.0 * a_free_nm_guess + 20.0
        z_start = z.clamp_nm(z_touch - back_off)
        ctx.report(0.3, f"calibrate: surface near Z {z_touch:.0f} nm; waiting {p.creep_wait_s:g} s for creep")
        z.set_nm(z_start)
        ctx.sleep(p.creep_wait_s)
        # -- the triangle: towards the sample, then back --
        max_travel = back_off + 2.0 * a_free_nm_guess
        n_max = int(math.ceil(max_travel / p.ramp_step_nm))
        zn = z_start
        # each ramp point is in the run file once measured
        approach_rows, retract_rows = ctx.rows("approach", RAMP_UNITS), ctx.rows("retract", RAMP_UNITS)
        for i in range(n_max + 1):
            zn = z.clamp_nm(z_start + i * p.ramp_step_nm)
            a = read(zn)
            res.z_approach_nm.append(zn)
            res.amplitude_approach_v.append(a)
            approach_rows.add({"z_nm": zn, "amplitude_v": a})
            ctx.report(0.3 + 0.45 * i / n_max, f"calibrate: approach Z {zn:.1f} nm, {a:.3f} V")
            if a < p.stop_fraction * a_free or zn >= z.max_nm:
                break
        if p.retract_leg:
            n_back = len(res.z_approach_nm)
            for i, zb in enumerate(res.z_approach_nm[::-1]):
                a = read(zb)
                res.z_retract_nm.append(zb)
                res.amplitude_retract_v.append(a)
                retract_rows.add({"z_nm": zb, "amplitude_v": a})
                ctx.report(0.75 + 0.2 * (i + 1) / n_back, f"calibrate: retract Z {zb:.1f} nm, {a:.3f} V")
        z.set_nm(z_start)
        self.z_touch_nm = z_touch
        fit = fit_contact_slope(res.z_approach_nm, res.amplitude_approach_v, a_free,
                                p.fit_low_fraction, p.fit_high_fraction)
        res.slope_v_per_nm = fit["slope_v_per_nm"]
        res.slope_stderr_v_per_nm = fit["stderr"]
        res.fit_r2 = fit["r2"]
        res.fit_points = fit["n"]
        res.fit_z_nm = fit["z_nm"]
        res.conversion_nm_per_v = fit["conversion_nm_per_v"]
        res.free_amplitude_nm = a_free * res.conversion_nm_per_v
        res.contact_z_nm = (a_free - fit["intercept_v"]) / fit["slope_v_per_nm"]
        return res

    def write_results(self, writer, result: CalibrateResult) -> None:
        # the approach/retract tables were written point by point (execute)
        writer.add_result("calibration", result.summary())
        if self.drive is not None and self.drive.current is not None:
            writer.update_settings(drive=self.drive.current.as_dict())
