"""The plant models of a scan, one feedback tick at a time (the contract ``raster``
calls). A model owns its kernel, which runs a whole path of ticks with the feedback
(``feedback.pi_update``) inside, so no Python runs per tick.

Contract (``PlantModel``):

* ``name``: ``"envelope"`` or ``"full"``; ``tick_s``: the feedback period (whole drive
  periods); ``free_amplitude_nm``: the first-harmonic amplitude far from the sample at
  the operating drive (what ``setpoint_fraction`` multiplies).
* ``engage(height_nm, material)``: a state engaged at the setpoint over a surface at
  ``height_nm`` (Z, integrator and the model's own state), and the rest gap that
  gives the setpoint there (``state.gap0_nm``).
* ``run_path(heights_nm, materials, state)``: one tick per element of ``heights_nm``
  (the surface under the tip at that tick) and ``materials`` (int8); returns
  ``(z_nm, amplitude_nm, phase_deg)`` arrays, one value per tick, and advances
  ``state`` in place so the next path continues from it.
* optional ``extra(state) -> dict``: what the result records beside the images
  (``ImageResult.extra``), e.g. ``z_saturated_ticks``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from afm_lab.config.limits import Z_CHAIN

#: Z's range (nm above the sample's base plane) in both plant models: the Z piezo's full
#: extension (thesis eq. 17), its bottom at the base plane. Z held at an end is counted
#: (``ImageResult.extra["z_saturated_ticks"]``): there the feedback has lost the surface.
Z_RANGE_NM = (0.0, Z_CHAIN.piezo_extension_nm)


class PlantModel(Protocol):
    name: str
    tick_s: float
    free_amplitude_nm: float
    setpoint_nm: float

    def engage(self, height_nm: float, material: int = 0):
        ...

    def run_path(self, heights_nm: np.ndarray, materials: np.ndarray, state) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ...


def periods_per_tick(drive_hz: float, feedback_rate_hz: float) -> int:
    """Whole drive periods in one feedback tick: max(1, round(f_drive / f_feedback))."""
    return max(1, int(round(drive_hz / feedback_rate_hz)))
