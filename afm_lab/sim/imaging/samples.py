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


@dataclass(frozen=True, eq=False)
class ArraySample:
    """Any topography given as a height map (rows along y, columns along x, nm) that
    covers ``x_real_um`` by ``y_real_um`` from the origin; heights between the grid
    points are interpolated linearly, positions outside it take the nearest edge value.
    ``name`` says where it came from (a file name)."""

    heights_nm: np.ndarray
    x_real_um: float
    y_real_um: float
    name: str = "array"
    materials: np.ndarray | None = None
    second_modulus_gpa: float | None = None
    kind: str = "array"

    def __post_init__(self) -> None:
        h = np.asarray(self.heights_nm, dtype=float)
        if h.ndim != 2 or min(h.shape) < 2:
            raise InputError("heights", getattr(h, "shape", None), "a 2-D height map of at least 2 x 2")
        if not np.all(np.isfinite(h)):
            raise InputError("heights", "non-finite values", "finite heights (nm)")
        _positive("x_real_um", self.x_real_um)
        _positive("y_real_um", self.y_real_um)
        object.__setattr__(self, "heights_nm", h)

    def _grid_index(self, x_um: np.ndarray, y_um: float) -> tuple[np.ndarray, np.ndarray, int, int, float]:
        ny, nx = self.heights_nm.shape
        gx = np.clip(np.asarray(x_um, dtype=float) / self.x_real_um * (nx - 1), 0.0, nx - 1)
        gy = min(max(float(y_um) / self.y_real_um * (ny - 1), 0.0), ny - 1)
        ix = np.minimum(gx.astype(np.int64), nx - 2)
        iy = min(int(gy), ny - 2)
        return gx - ix, ix, iy, iy + 1, gy - iy

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        fx, ix, iy0, iy1, fy = self._grid_index(x_um, y_um)
        h = self.heights_nm
        row = (1.0 - fy) * h[iy0] + fy * h[iy1]
        return (1.0 - fx) * row[ix] + fx * row[ix + 1]

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        if self.materials is None or self.second_modulus_gpa is None:
            return np.zeros(np.shape(x_um), dtype=np.int8)
        fx, ix, iy0, _, fy = self._grid_index(x_um, y_um)
        iy = iy0 + int(round(fy))
        col = np.minimum(ix + np.rint(fx).astype(np.int64), self.heights_nm.shape[1] - 1)
        return (np.asarray(self.materials)[iy, col] != 0).astype(np.int8)

    def as_dict(self) -> dict:
        ny, nx = self.heights_nm.shape
        return {"kind": self.kind, "name": self.name, "x_real_um": self.x_real_um, "y_real_um": self.y_real_um,
                "shape": [ny, nx], "second_modulus_gpa": self.second_modulus_gpa}


#: The built-in samples by the name the CLI and the GUI use (``make_sample``).
SAMPLE_CLASSES: dict[str, type] = {"grating": Grating}


def make_sample(kind: str, **fields) -> Sample:
    """A built-in sample by name with its fields (None values take the defaults).
    Raises InputError for an unknown kind or a bad field."""
    cls = SAMPLE_CLASSES.get(kind)
    if cls is None:
        raise InputError("sample", kind, f"one of {', '.join(SAMPLE_CLASSES)} or a height-map file")
    known = {f for f in cls.__dataclass_fields__ if f != "kind"}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise InputError(unknown[0], fields[unknown[0]], f"not a field of the {kind} sample ({', '.join(sorted(known))})")
    return cls(**{k: v for k, v in fields.items() if v is not None})
