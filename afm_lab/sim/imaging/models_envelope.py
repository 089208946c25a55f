"""The envelope plant model: amplitude and phase dynamics of the tapping cantilever on
its steady-state response surface, with the imaging feedback, one tick at a time.

Per feedback tick (``tick_s`` = a whole number of drive periods at beta * f0, nearest
``1 / feedback_rate_hz``): the rest gap is (Z - surface height) / A0; the surface of the
material under the tip (``response.response_surface``, approach branch) gives the
steady amplitude A_ss(gap) and phase phi_ss(gap); A and phi relax toward them with the
resonator's amplitude time constant tau_A = 2Q / omega0 (the exact first-order update
x <- x_ss + (x - x_ss) exp(-tick / tau_A)); then the PI (``feedback.pi_update``) moves Z
from setpoint - A. A compiled kernel runs a whole path; no Python runs per tick.

What it cannot show: anything off the approach branch (a jump between the attractive and
repulsive branches while scanning), and transients faster than tau_A (a tip that meets
an up-step loses amplitude within a cycle or two; here it takes tau_A as any change).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from afm_lab.errors import InputError
from afm_lab.sim.imaging.feedback import pi_update
from afm_lab.sim.imaging.models import Z_RANGE_NM, periods_per_tick
from afm_lab.sim.imaging.response import ResponseSurface, response_surface
from afm_lab.sim.imaging.settings import ScanEntries, scan_drive
from afm_lab.sim.physics.params import CantileverModel

#: Lowest setpoint fraction the envelope model accepts: the response surface ends at
#: ``SurfaceGrid.xs_min_fraction`` (0.04) of the free amplitude, and a setpoint needs
#: room below it for the feedback's error to have both signs.
MIN_SETPOINT_FRACTION = 0.15

# Indices of the state vector the kernel advances.
_Z, _INTEGRAL, _AMP, _PHASE, _SATURATED = 0, 1, 2, 3, 4


@dataclass
class EnvelopeState:
    """The engaged state: ``values`` = [z_nm, integral_nm, amplitude_nm, phase_deg,
    ticks with Z at a limit] (advanced in place by ``run_path``) and the engage gap."""

    values: np.ndarray
    gap0_nm: float

    @property
    def z_saturated_ticks(self) -> int:
        """Ticks so far at which Z sat at an end of its range (the feedback lost the surface)."""
        return int(self.values[_SATURATED])


@njit(cache=True, nogil=True)
def _interp_row(tab, m, u):
    """Linear interpolation of row ``m`` of ``tab`` at fractional index ``u`` (clamped)."""
    n = tab.shape[1]
    if u <= 0.0:
        return tab[m, 0]
    if u >= n - 1:
        return tab[m, n - 1]
    j = int(u)
    t = u - j
    return tab[m, j] + t * (tab[m, j + 1] - tab[m, j])


@njit(cache=True, nogil=True)
def envelope_path(heights_nm, materials, xs0_norm, inv_dx_norm, amp_tab_nm, phase_tab_deg, a0_nm, setpoint_nm,
                  kp, ki_per_s, tick_s, decay, z_min_nm, z_max_nm, state, z_out, amp_out, phase_out):
    """Run one tick per element of ``heights_nm`` (nm) / ``materials`` (row of the
    tables); ``state`` as ``EnvelopeState.values``, advanced in place. Tables: amplitude
    (nm) and phase (deg) per material on the uniform xs grid xs0 + k / inv_dx (x A0).
    Fills z (nm, after the tick's PI update), amplitude (nm) and phase (deg)."""
    z = state[0]
    integral = state[1]
    amp = state[2]
    phase = state[3]
    saturated = state[4]
    n_mat = amp_tab_nm.shape[0]
    for i in range(heights_nm.shape[0]):
        m = materials[i]
        if m < 0 or m >= n_mat:
            m = 0
        u = ((z - heights_nm[i]) / a0_nm - xs0_norm) * inv_dx_norm
        a_ss = _interp_row(amp_tab_nm, m, u)
        p_ss = _interp_row(phase_tab_deg, m, u)
        amp = a_ss + (amp - a_ss) * decay
        phase = p_ss + (phase - p_ss) * decay
        z, integral, at_limit = pi_update(integral, setpoint_nm - amp, kp, ki_per_s, tick_s, z_min_nm, z_max_nm)
        saturated += at_limit
        z_out[i] = z
        amp_out[i] = amp
        phase_out[i] = phase
    state[0] = z
    state[1] = integral
    state[2] = amp
    state[3] = phase
    state[4] = saturated


class EnvelopeModel:
    """The fast plant model (``models.PlantModel``): amplitude/phase envelope on the
    steady-state response surface of each material, with the imaging PI.

    ``second_modulus_gpa``: the sample modulus of material 1 (None: material 1 behaves as
    material 0). Raises InputError for a setpoint below ``MIN_SETPOINT_FRACTION`` or
    outside the surface. Computes (or loads from the cache) the surfaces on construction.
    """

    name = "envelope"

    def __init__(self, entries: ScanEntries, cantilever: CantileverModel, resonance_hz: float,
                 second_modulus_gpa: float | None = None, *, cache_dir=None):
        if entries.setpoint_fraction < MIN_SETPOINT_FRACTION:
            raise InputError("setpoint_fraction", entries.setpoint_fraction,
                             f">= {MIN_SETPOINT_FRACTION} with the envelope model (its response surface "
                             "ends below it)")
        if second_modulus_gpa is not None and not (math.isfinite(second_modulus_gpa) and second_modulus_gpa > 0):
            raise InputError("second_modulus_gpa", second_modulus_gpa, "a finite modulus > 0 GPa")
        self.entries = entries
        self.cantilever = cantilever
        drive_hz = entries.beta * resonance_hz
        periods = periods_per_tick(drive_hz, entries.feedback_rate_hz)
        self.periods_per_tick = periods
        self.tick_s = periods / drive_hz
        self.tau_a_s = 2.0 * cantilever.q / (2.0 * math.pi * resonance_hz)
        self.decay = math.exp(-self.tick_s / self.tau_a_s)
        self.a0_nm = cantilever.free_amplitude_nm
        drive = scan_drive(entries, cantilever.q)
        s0 = response_surface(cantilever, entries.beta, drive, cache_dir=cache_dir)
        surfaces = [s0]
        if second_modulus_gpa is not None:
            s1 = response_surface(cantilever.with_(e_sample_gpa=float(second_modulus_gpa)), entries.beta, drive,
                                  cache_dir=cache_dir)
            surfaces.append(s1)
        self.surfaces: list[ResponseSurface] = surfaces
        self.free_amplitude_nm = s0.free_amplitude_norm * self.a0_nm
        self.setpoint_nm = entries.setpoint_fraction * self.free_amplitude_nm
        xs = s0.xs_norm
        self._xs0 = float(xs[0])
        self._inv_dx = (xs.size - 1) / float(xs[-1] - xs[0])
        # The modulus does not change the free amplitude, so the grids agree; interpolating
        # onto material 0's grid keeps the kernel's one uniform grid whatever happens.
        self._amp_tab = np.vstack([np.interp(xs, s.xs_norm, s.amplitude_norm) for s in surfaces]) * self.a0_nm
        self._phase_tab = np.vstack([np.interp(xs, s.xs_norm, s.phase_deg) for s in surfaces])
        self.z_min_nm, self.z_max_nm = Z_RANGE_NM

    def engaged_gap_nm(self, material: int = 0) -> float:
        """The rest gap (nm) where the steady amplitude on ``material`` is the setpoint
        (approached from above). Raises InputError when the surface never reaches it."""
        s = self.surfaces[material if 0 <= material < len(self.surfaces) else 0]
        return s.gap_for_amplitude(self.setpoint_nm / self.a0_nm) * self.a0_nm

    def engage(self, height_nm: float, material: int = 0) -> EnvelopeState:
        """Engaged at the setpoint over a surface at ``height_nm``: Z = height + gap,
        the integrator = Z, the amplitude at the setpoint. Raises InputError when Z
        would leave its range."""
        gap = self.engaged_gap_nm(int(material))
        z = float(height_nm) + gap
        if not (self.z_min_nm <= z <= self.z_max_nm):
            raise InputError("height_nm", height_nm, f"Z = height + gap within {Z_RANGE_NM} nm")
        m = int(material) if 0 <= int(material) < len(self.surfaces) else 0
        phase = float(self.surfaces[m].phase_at(gap / self.a0_nm))
        return EnvelopeState(values=np.array([z, z, self.setpoint_nm, phase, 0.0]), gap0_nm=gap)

    def run_path(self, heights_nm: np.ndarray, materials: np.ndarray,
                 state: EnvelopeState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One tick per height (nm) and material; returns (z_nm, amplitude_nm,
        phase_deg) per tick and advances ``state``."""
        h = np.ascontiguousarray(heights_nm, dtype=np.float64)
        m = np.ascontiguousarray(materials, dtype=np.int8)
        n = h.size
        z = np.empty(n)
        amp = np.empty(n)
        phase = np.empty(n)
        e = self.entries
        envelope_path(h, m, self._xs0, self._inv_dx, self._amp_tab, self._phase_tab, self.a0_nm, self.setpoint_nm,
                      float(e.kp), float(e.ki_per_s), self.tick_s, self.decay, float(self.z_min_nm),
                      float(self.z_max_nm), state.values, z, amp, phase)
        return z, amp, phase

    def extra(self, state: EnvelopeState) -> dict:
        """What a result records beside the images: Z saturation, the surfaces' origin."""
        return {"z_saturated_ticks": state.z_saturated_ticks, "z_range_nm": list(Z_RANGE_NM),
                "periods_per_tick": self.periods_per_tick, "tau_amplitude_s": self.tau_a_s,
                "surface_compute_s": [round(s.compute_s, 4) for s in self.surfaces],
                "surface_source": [s.source for s in self.surfaces]}
