"""Simulated coarse positioner (the Multimode's stepper, section 3.3.4 steps 5-6).

``move_nm(+d)`` brings the sample towards the tip (reduces the gap), instantly at the
clock's current time.
"""

from __future__ import annotations

import math

from afm_lab.errors import InputError, NotConnected
from afm_lab.instruments.backend_options import check_options, check_resource, require_plant
from afm_lab.instruments.base import Closing


class SimPositioner(Closing):
    """``CoarsePositioner`` backed by a ``VirtualAFM`` plant."""

    def __init__(self, resource: str = "sim-positioner", options: dict | None = None, *, clock=None,
                 plant=None) -> None:
        """``plant``: the ``VirtualAFM`` (required). No options (InputError for any key,
        or for a missing plant)."""
        check_options(options, {}, "SimPositioner")
        self.resource = check_resource(resource, "SimPositioner")
        self.plant = require_plant(plant, "SimPositioner")
        self._open = True

    def move_nm(self, delta_nm: float) -> None:
        if not self._open:
            raise NotConnected(f"positioner {self.resource!r} is closed")
        if not math.isfinite(delta_nm):
            raise InputError("delta_nm", delta_nm, "a finite number")
        self.plant.move_coarse_nm(float(delta_nm))

    def position_nm(self) -> float:
        if not self._open:
            raise NotConnected(f"positioner {self.resource!r} is closed")
        return self.plant.coarse_nm

    def close(self) -> None:
        self._open = False
