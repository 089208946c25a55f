"""The full plant model of a scan: the cantilever integrated cycle by cycle (thesis
eq. 12, the physics core's RK4 period kernel) under the imaging feedback.

Each feedback tick integrates ``periods_per_tick`` whole drive periods with the rest gap
xs = (z - h) / A0 held (h: the surface under the tip at that tick, z: the last PI
update), sums the first-harmonic products over the tick, measures amplitude and phase
with the controller's detector (``feedback.lockin``, the same one the envelope model's
response surface uses) and updates Z with ``feedback.pi_update``. The drive phase
restarts at zero every period, so whole periods keep it continuous across ticks. One
compiled kernel runs a whole path: no Python per tick.

Exact but slow: about ``STEPS_PER_PERIOD`` RK4 steps per drive period, every period of
the scan (docs/imaging_models.md has the measured cost).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from afm_lab.config.limits import LAB
from afm_lab.errors import InputError
from afm_lab.sim.imaging.feedback import lockin, pi_update
from afm_lab.sim.imaging.models import Z_RANGE_NM, periods_per_tick
from afm_lab.sim.imaging.settings import ScanEntries, check_scan, scan_drive
from afm_lab.sim.physics import kernels
from afm_lab.sim.physics.drives import drive_tables
from afm_lab.sim.physics.params import THESIS_MODEL, CantileverModel
from afm_lab.sim.physics.steady import DEFAULT_MAX_H_OMEGA, IntegrationSettings, SteadyStateSolver

#: RK4 steps per drive period of the full model. 48 keeps the steady first-harmonic
#: amplitude within 3e-4 A0 of the physics core's 200 steps at the thesis parameters for
#: B <= 10 (6e-4 A0 at B = 30), DMT contact included; 32 reaches 1e-3 A0 and 24 is
#: 1e-2 A0 off (tests/test_sim_imaging_full.py checks the 1e-3 A0 bound). A quarter of
#: the steps of the default, so four times faster.
STEPS_PER_PERIOD = 48
#: Engage: rest-gap step of the approach from far above (A0), and the bisection's final
#: bracket width (A0; 1e-5 A0 is 0.2 pm at A0 = 20 nm).
ENGAGE_STEP = 0.02
ENGAGE_TOL = 1e-5
#: Steady-state tolerance of the settles behind ``free_amplitude_nm`` and ``engage``
#: (A0; the physics core's test, Appendix B.2): well below the 1e-3 A0 agreement the
#: imaging needs.
SETTLE_TOL = 1e-5
#: Margin (A0) above the free oscillation's lowest point where the approach starts; the
#: force there (van der Waals at > 2 nm) changes the amplitude by < 1e-6 A0.
APPROACH_MARGIN = 0.1


@dataclass
class FullState:
    """A full model's state between paths: Z and the PI integral (nm), the cantilever's
    normalized [x, v], the engage gap (nm) that gave the setpoint and the ticks so far
    at which Z sat at an end of ``models.Z_RANGE_NM``."""

    z_nm: float
    integral_nm: float
    gap0_nm: float
    xv: np.ndarray = field(default_factory=lambda: np.zeros(2))
    z_saturated_ticks: int = 0


@njit(cache=True, nogil=True)
def run_ticks(heights_nm, materials, xv, zi, drive_half, cos_tab, sin_tab, fp0, fp1, inv_q, h, max_h_omega,
              n_periods, a0_nm, setpoint_nm, kp, ki_per_s, dt_s, z_min_nm, z_max_nm, z_out, amp_out, phase_out):
    """Run one feedback tick per element of ``heights_nm`` (surface under the tip, nm)
    and ``materials`` (int8, 1: force params ``fp1``, else ``fp0``).

    ``xv`` = [x, v] (normalized) and ``zi`` = [z_nm, integral_nm, ticks with Z at a
    limit] are advanced in place. Per tick: ``n_periods`` drive periods at the rest gap
    (z - h) / ``a0_nm``, the lock-in over the tick, then a PI update with error =
    setpoint - amplitude (nm). ``amp_out[k]`` and ``phase_out[k]`` (deg behind the
    drive) are measured during tick k, ``z_out[k]`` is Z after its update (nm; the
    envelope model's convention, so the two compare tick by tick)."""
    out = np.zeros(kernels.OUT_SIZE)
    empty = np.empty(0)
    n_samples = n_periods * cos_tab.shape[0]
    z = zi[0]
    integral = zi[1]
    saturated = zi[2]
    for k in range(heights_nm.shape[0]):
        xs = (z - heights_nm[k]) / a0_nm
        fp = fp1 if materials[k] == 1 else fp0
        c_sum = 0.0
        s_sum = 0.0
        for _ in range(n_periods):
            kernels._one_period(xv, drive_half, cos_tab, sin_tab, fp, xs, inv_q, h, max_h_omega, empty, out)
            c_sum += out[kernels.OUT_H1_COS]
            s_sum += out[kernels.OUT_H1_SIN]
        amp, phase = lockin(c_sum, s_sum, n_samples)
        amp_nm = amp * a0_nm
        z, integral, at_limit = pi_update(integral, setpoint_nm - amp_nm, kp, ki_per_s, dt_s, z_min_nm, z_max_nm)
        saturated += at_limit
        z_out[k] = z
        amp_out[k] = amp_nm
        phase_out[k] = phase
    zi[0] = z
    zi[1] = integral
    zi[2] = saturated


class FullModel:
    """The cantilever integrated cycle by cycle under the imaging feedback (``models``
    has the contract). ``second_modulus_gpa``: the sample modulus (GPa) of material 1
    (None: material 1 is the base material). Raises InputError for bad entries."""

    name = "full"

    def __init__(self, entries: ScanEntries, cantilever: CantileverModel = THESIS_MODEL,
                 resonance_hz: float = LAB.resonance_hz, second_modulus_gpa: float | None = None,
                 steps_per_period: int = STEPS_PER_PERIOD):
        check_scan(entries)
        if not (math.isfinite(resonance_hz) and resonance_hz > 0):
            raise InputError("resonance_hz", resonance_hz, "a finite frequency > 0")
        self.entries = entries
        self.cantilever = cantilever
        self.beta = float(entries.beta)
        self.drive = scan_drive(entries, cantilever.q)
        drive_hz = self.beta * resonance_hz
        self.periods_per_tick = periods_per_tick(drive_hz, entries.feedback_rate_hz)
        self.tick_s = self.periods_per_tick / drive_hz
        self.steps_per_period = int(steps_per_period)
        self.a0_nm = cantilever.free_amplitude_nm
        self._tables = drive_tables(self.drive, self.beta, cantilever.drive_amplitude_norm, self.steps_per_period)
        self._fp0 = cantilever.force_params()
        if second_modulus_gpa is None:
            self._fp1 = self._fp0
        else:
            self._fp1 = cantilever.with_(e_sample_gpa=float(second_modulus_gpa)).force_params()
        self._inv_q = 1.0 / cantilever.q
        settings = IntegrationSettings(steps_per_period=self.steps_per_period, tol=SETTLE_TOL,
                                       max_periods=20 * int(cantilever.q) + 2000)
        self._solvers = {0: SteadyStateSolver(cantilever, self.drive, settings)}
        self._solvers[1] = (self._solvers[0] if second_modulus_gpa is None else
                            SteadyStateSolver(cantilever.with_(e_sample_gpa=float(second_modulus_gpa)),
                                              self.drive, settings))
        self._free_xv = np.zeros(2)
        free = self._solvers[0].settle(self._free_xv, self.beta, self._far_xs())
        self._free_x_min = free.x_min
        self.free_amplitude_nm = free.amplitude_h1 * self.a0_nm
        self.setpoint_nm = entries.setpoint_fraction * self.free_amplitude_nm

    def _far_xs(self) -> float:
        # Far enough that the force is nil for any allowed drive (|x| < 1 + |B| / 3Q
        # roughly): a few free amplitudes plus the second harmonic's excursion.
        return 3.0 + sum(abs(a) for n, a, _ in self.drive.harmonics if n >= 2) / self.cantilever.q

    def steady_amplitude_nm(self, xv: np.ndarray, xs_norm: float, material: int = 0) -> float:
        """Settle ``xv`` ([x, v], in place) at the rest gap ``xs_norm`` (A0) and return
        the steady first-harmonic amplitude (nm), measured by the controller's lock-in
        over one tick."""
        self._solvers[1 if material == 1 else 0].settle(xv, self.beta, xs_norm)
        t = self._tables
        fp = self._fp1 if material == 1 else self._fp0
        out = np.zeros(kernels.OUT_SIZE)
        c_sum = s_sum = 0.0
        for _ in range(self.periods_per_tick):
            kernels._one_period(xv, t.drive_half, t.cos_tab, t.sin_tab, fp, float(xs_norm), self._inv_q, t.h,
                                DEFAULT_MAX_H_OMEGA, np.empty(0), out)
            c_sum += out[kernels.OUT_H1_COS]
            s_sum += out[kernels.OUT_H1_SIN]
        amp, _ = lockin(c_sum, s_sum, self.periods_per_tick * self.steps_per_period)
        return amp * self.a0_nm

    def engage(self, height_nm: float, material: int = 0) -> FullState:
        """Approach from far above (rest gap stepped down, the cantilever's state carried)
        until the steady amplitude falls to the setpoint, then bisect the rest gap on
        the approach branch. Returns the engaged state over a surface at ``height_nm``.
        Raises InputError when no gap down to contact gives the setpoint, or when Z
        would leave ``models.Z_RANGE_NM``."""
        xv = self._free_xv.copy()
        xs_hi = -self._free_x_min + APPROACH_MARGIN
        amp = self.steady_amplitude_nm(xv, xs_hi, material)
        if amp < self.setpoint_nm:
            raise InputError("setpoint_fraction", self.entries.setpoint_fraction,
                             "below the amplitude where the approach starts")
        xv_hi = xv.copy()
        xs_lo = None
        xs = xs_hi
        while xs > -1.0:
            xs -= ENGAGE_STEP
            amp = self.steady_amplitude_nm(xv, xs, material)
            if amp < self.setpoint_nm:
                xs_lo = xs
                break
            xs_hi = xs
            xv_hi[:] = xv
        if xs_lo is None:
            raise InputError("setpoint_fraction", self.entries.setpoint_fraction,
                             "an amplitude the approach reaches before the tip is 1 A0 into the sample")
        while xs_hi - xs_lo > ENGAGE_TOL:
            mid = 0.5 * (xs_hi + xs_lo)
            trial = xv_hi.copy()
            if self.steady_amplitude_nm(trial, mid, material) >= self.setpoint_nm:
                xs_hi = mid
                xv_hi = trial
            else:
                xs_lo = mid
        gap0_nm = xs_hi * self.a0_nm
        z_nm = float(height_nm) + gap0_nm
        if not (Z_RANGE_NM[0] <= z_nm <= Z_RANGE_NM[1]):
            raise InputError("height_nm", height_nm, f"Z = height + gap within {Z_RANGE_NM} nm")
        return FullState(z_nm=z_nm, integral_nm=z_nm, gap0_nm=gap0_nm, xv=xv_hi)

    def run_path(self, heights_nm: np.ndarray, materials: np.ndarray,
                 state: FullState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One feedback tick per element of ``heights_nm`` (nm) and ``materials``;
        returns (z_nm, amplitude_nm, phase_deg) per tick, ``state`` advanced in place."""
        h = np.ascontiguousarray(heights_nm, dtype=np.float64)
        m = np.ascontiguousarray(materials, dtype=np.int8)
        if m.shape != h.shape:
            raise InputError("materials", m.shape, f"the shape of heights_nm {h.shape}")
        z_out = np.empty(h.size)
        amp_out = np.empty(h.size)
        phase_out = np.empty(h.size)
        zi = np.array([state.z_nm, state.integral_nm, float(state.z_saturated_ticks)])
        t = self._tables
        e = self.entries
        run_ticks(h, m, state.xv, zi, t.drive_half, t.cos_tab, t.sin_tab, self._fp0, self._fp1, self._inv_q, t.h,
                  DEFAULT_MAX_H_OMEGA, self.periods_per_tick, self.a0_nm, self.setpoint_nm, float(e.kp),
                  float(e.ki_per_s), self.tick_s, float(Z_RANGE_NM[0]), float(Z_RANGE_NM[1]), z_out, amp_out,
                  phase_out)
        state.z_nm = float(zi[0])
        state.integral_nm = float(zi[1])
        state.z_saturated_ticks = int(zi[2])
        return z_out, amp_out, phase_out

    def extra(self, state: FullState) -> dict:
        """What a result records beside the images (``ImageResult.extra``): Z saturation
        and the integration's resolution."""
        return {"z_saturated_ticks": state.z_saturated_ticks, "z_range_nm": list(Z_RANGE_NM),
                "periods_per_tick": self.periods_per_tick, "steps_per_period": self.steps_per_period}
