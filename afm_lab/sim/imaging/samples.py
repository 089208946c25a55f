"""Sample topographies with known truth: what the simulated tip scans.

A sample answers ``height_nm(x_um, y_um)`` for positions in the scan plane (x the fast
axis, arrays; y one line's position) and ``material(x_um, y_um)``: 0 for the base
material, 1 for a second region with the modulus ``second_modulus_gpa`` (phase
contrast; None means one material everywhere). ``as_dict()`` is the settings snapshot a
run file stores. Heights are above the sample's lowest base plane (nm)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np

from afm_lab.errors import InputError


class Sample(Protocol):
    """What a raster scan needs of a sample."""

    kind: str
    second_modulus_gpa: float | None

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        """Heights (nm) at the positions ``x_um`` on the line ``y_um``."""
        ...

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        """Material index (int8: 0 base, 1 second modulus) at the positions."""
        ...

    def as_dict(self) -> dict:
        """Plain-data description (kind and every field)."""
        ...


def _positive(field: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise InputError(field, value, "a finite number > 0")
    return float(value)


@dataclass(frozen=True)
class Grating:
    """A calibration grating: lines along y, period ``pitch_um`` along x, raised for
    ``duty_cycle`` of each period by ``step_height_nm``, with linear edges
    ``edge_width_um`` wide (0: vertical)."""

    step_height_nm: float = 20.0
    pitch_um: float = 1.0
    duty_cycle: float = 0.5
    edge_width_um: float = 0.02
    second_modulus_gpa: float | None = None
    kind: str = "grating"

    def __post_init__(self) -> None:
        _positive("step_height_nm", self.step_height_nm)
        _positive("pitch_um", self.pitch_um)
        if not (0.0 < self.duty_cycle < 1.0):
            raise InputError("duty_cycle", self.duty_cycle, "between 0 and 1 (exclusive)")
        top = self.duty_cycle * self.pitch_um
        if not (math.isfinite(self.edge_width_um) and 0.0 <= self.edge_width_um < min(top, self.pitch_um - top) / 2):
            raise InputError("edge_width_um", self.edge_width_um,
                             "0 <= edge width < half the narrower of top and trench")

    def _profile(self, x_um: np.ndarray) -> np.ndarray:
        """Fraction of the step (0..1) at x: raised on [e, e + top] of each period,
        linear ramps of width e before and after."""
        e = self.edge_width_um
        top = self.duty_cycle * self.pitch_um
        u = np.mod(np.asarray(x_um, dtype=float), self.pitch_um)
        if e == 0.0:
            return ((u >= 0.0) & (u < top)).astype(float)
        rise = np.clip(u / e, 0.0, 1.0)
        fall = np.clip((top + e - u) / e, 0.0, 1.0)
        return np.minimum(rise, fall)

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        return self.step_height_nm * self._profile(x_um)

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        if self.second_modulus_gpa is None:
            return np.zeros(np.shape(x_um), dtype=np.int8)
        return (self._profile(x_um) > 0.5).astype(np.int8)

    def as_dict(self) -> dict:
        return asdict(self)
