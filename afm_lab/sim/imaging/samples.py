"""Sample topographies with known truth: what the simulated tip scans.

A sample answers ``height_nm(x_um, y_um)`` for positions in the scan plane (x the fast
axis, arrays; y one line's position) and ``material(x_um, y_um)``: 0 for the base
material, 1 for a second region with the modulus ``second_modulus_gpa`` (phase
contrast; None means one material everywhere, and ``material`` is 0). ``as_dict()`` is
the settings snapshot a run file stores. Heights are in nm above the sample's lowest
base plane (the built-in samples' lowest point is 0; an ``ArraySample`` keeps the
values of its map).

The built-in samples (``SAMPLE_CLASSES``) are frozen dataclasses whose fields are
declared with ``afm_lab.config.params.param``: one description per field (default,
unit, limits, help) from which the CLI options and the GUI fields can be generated;
``__post_init__`` checks every field and the cross-field limits (InputError(field,
value, limit)). ``height_nm`` and ``material`` are vectorized over x: the raster calls
them with one line's feedback ticks (thousands to a million positions) per line.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, ClassVar, Protocol

import numpy as np
from numba import njit
from scipy import fft as sfft

from afm_lab.config.limits import SIZES, Z_CHAIN
from afm_lab.config.params import description, param, validate_params
from afm_lab.errors import InputError
from afm_lab.sim.imaging.settings import ScanEntries


class Sample(Protocol):
    """What a raster scan needs of a sample. A sample may also have
    ``check_scan(size_um)``, which the raster calls before any work to refuse a scan
    that misses what the sample is (``Step``: the step outside the scan)."""

    @property
    def kind(self) -> str:
        """The sample's name (``make_sample``'s kind, ``"array"`` for a height map)."""
        ...

    @property
    def second_modulus_gpa(self) -> float | None:
        """Modulus of material 1 (GPa); None: one material everywhere."""
        ...

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        """Heights (nm) at the positions ``x_um`` on the line ``y_um``."""
        ...

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        """Material index (int8: 0 base, 1 second modulus) at the positions."""
        ...

    def as_dict(self) -> dict:
        """Plain-data description (kind and every field)."""
        ...


#: The tallest feature a sample may have (nm): the Z scanner's full extension; a taller
#: one cannot be imaged.
MAX_HEIGHT_NM = Z_CHAIN.piezo_extension_nm
#: The side of the square a sample generates by default and at most (um): the scan's.
_SIZE = description(ScanEntries, "size_um")
DEFAULT_SIZE_UM = float(_SIZE.default)
assert _SIZE.max is not None
MAX_SIZE_UM = float(_SIZE.max)
#: Rough surface: grid points per correlation length (bilinear interpolation between
#: them is within about 0.5 % of the RMS), and the shortest period of the generated
#: grid in correlation lengths (so its statistics hold on a small scan too).
ROUGH_POINTS_PER_CORRELATION = 8
ROUGH_MIN_PERIOD_CORRELATIONS = 8
#: Bytes per grid point while a rough surface is generated (noise, half spectrum, result).
_ROUGH_BYTES_PER_POINT = 32
#: Particles: most particles, the largest projected coverage (random sequential
#: placement jams at about 0.547 and slows down well before), the particles placed
#: when neither count nor coverage is given, and the draws allowed per particle.
MAX_PARTICLES = 10_000
MAX_COVERAGE = 0.4
DEFAULT_PARTICLE_COUNT = 10
_DRAWS_PER_PARTICLE = 1000


# -- field descriptions shared by several samples (one description each) ---------------
#: Largest modulus a sample region may have (GPa): ten times diamond's, past any solid.
MAX_MODULUS_GPA = 1e4


def _second_modulus():
    return param(None, kind="float", unit="GPa", label="Second modulus",
                 help="Young's modulus of the sample's second material region (phase contrast)",
                 min=0.0, min_inclusive=False, max=MAX_MODULUS_GPA, none_means="one material everywhere",
                 limit_note="(diamond, the stiffest solid, is about 1200 GPa)")


def _edge_width(default: float, where: str):
    return param(default, unit="um", label="Edge width", help=f"width of the linear ramp of {where} (0: vertical)",
                 min=0.0, max=MAX_SIZE_UM, step=0.01)


def _size():
    return param(DEFAULT_SIZE_UM, unit="um", label="Sample size",
                 help="side of the square the sample is generated over (at least the scan size)",
                 min=0.0, min_inclusive=False, max=MAX_SIZE_UM, step=0.5)


def _seed():
    return param(0, unit="", label="Seed", help="seed of the random generator (same seed, same sample)",
                 min=0, max=SIZES.max_seed)


def _fields_dict(sample) -> dict:
    out: dict[str, Any] = {"kind": sample.kind}
    for f in dataclasses.fields(sample):
        out[f.name] = getattr(sample, f.name)
    return out


def _no_material(x_um) -> np.ndarray:
    return np.zeros(np.shape(x_um), dtype=np.int8)


def _whole(sample, name: str) -> None:
    """Store an integral number given as a float (3.0) as an int."""
    value = getattr(sample, name)
    if value is not None and not isinstance(value, int):
        object.__setattr__(sample, name, int(value))


# -- kernels: one pass over a line's positions, no temporaries (the raster calls them
# with every feedback tick of every line) ------------------------------------------------
@njit(cache=True, nogil=True)
def _grating_profile(x_um, pitch_um, top_um, edge_um, cos_a, y_periods):
    """Fraction of the step (0..1) at each x: position u within the period of
    x cos(a) / pitch + y_periods; raised on [e, top], ramps over [0, e] and [top, top + e]."""
    out = np.empty(x_um.size)
    scale = cos_a / pitch_um
    for i in range(x_um.size):
        u = x_um[i] * scale + y_periods
        u = (u - math.floor(u)) * pitch_um
        if edge_um == 0.0:
            out[i] = 1.0 if u < top_um else 0.0
        else:
            # the ramps do not overlap (e < half the top and the trench): one of the two
            # clipped lines is 1 wherever the other is below it
            rise = min(max(u / edge_um, 0.0), 1.0)
            fall = min(max((top_um + edge_um - u) / edge_um, 0.0), 1.0)
            out[i] = rise + fall - 1.0
    return out


@njit(cache=True, nogil=True)
def _periodic_row(row, x_um, step_um):
    """Linear interpolation in a periodic row of grid points ``step_um`` apart."""
    n = row.size
    out = np.empty(x_um.size)
    for i in range(x_um.size):
        g = x_um[i] / step_um
        g -= n * math.floor(g / n)
        j = int(g)
        if j >= n:  # rounding of a tiny negative x
            j = n - 1
        f = g - j
        j1 = j + 1 if j + 1 < n else 0
        out[i] = row[j] + f * (row[j1] - row[j])
    return out


@njit(cache=True, nogil=True)
def _particle_line(x_um, starts_um, xc_um, dy2_um2, r_um, r_nm, want_height):
    """Heights (nm) or 0/1 material on one line crossing particles whose chords start at
    ``starts_um`` (sorted; disjoint for non-overlapping discs, so the last chord starting
    at or before x is the only one that can hold it)."""
    out = np.zeros(x_um.size)
    m = starts_um.size
    if m == 0:
        return out
    r2 = r_um * r_um
    for i in range(x_um.size):
        x = x_um[i]
        k = np.searchsorted(starts_um, x, side="right") - 1
        if k < 0:
            continue
        rho2 = (x - xc_um[k]) ** 2 + dy2_um2[k]
        if rho2 < r2:
            out[i] = r_nm + 1e3 * math.sqrt(r2 - rho2) if want_height else 1.0
    return out


def _positions(x_um) -> np.ndarray:
    """x as a contiguous 1-D float array for the kernels (the caller's shape is restored)."""
    return np.ascontiguousarray(np.asarray(x_um, dtype=float).reshape(-1))


# -- built-in samples -------------------------------------------------------------------
@dataclass(frozen=True)
class Grating:
    """A calibration grating: lines along y, period ``pitch_um`` across them, raised for
    ``duty_cycle`` of each period (measured at half height) by ``step_height_nm``, with
    linear edges ``edge_width_um`` wide (0: vertical). ``angle_deg`` turns the lines
    counter-clockwise (the profile runs along x cos(angle) + y sin(angle); along x the
    period is then pitch / cos(angle)). With a second modulus the raised lines are
    material 1."""

    kind: ClassVar[str] = "grating"

    step_height_nm: float = param(20.0, unit="nm", label="Step height", help="height of the raised lines",
                                  min=0.0, min_inclusive=False, max=MAX_HEIGHT_NM, step=1.0)
    pitch_um: float = param(1.0, unit="um", label="Pitch", help="period of the lines (across them)", min=0.0,
                            min_inclusive=False, max=MAX_SIZE_UM, step=0.1)
    duty_cycle: float = param(0.5, unit="", label="Duty cycle",
                              help="fraction of each period that is raised (at half height)", min=0.0,
                              max=1.0, min_inclusive=False, max_inclusive=False, step=0.05)
    edge_width_um: float = _edge_width(0.02, "each edge")
    second_modulus_gpa: float | None = _second_modulus()
    angle_deg: float = param(0.0, unit="deg", label="Angle",
                             help="counter-clockwise turn of the lines from the y axis", min=-90.0, max=90.0,
                             step=5.0)

    def __post_init__(self) -> None:
        validate_params(self)
        top = self.duty_cycle * self.pitch_um
        if not self.edge_width_um < min(top, self.pitch_um - top) / 2:
            raise InputError("edge_width_um", self.edge_width_um,
                             f"< half the narrower of top and trench ({min(top, self.pitch_um - top) / 2:g} um)")

    def _profile(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        """Fraction of the step (0..1): raised on [e, top] of each period with linear
        ramps over [0, e] and [top, top + e] (e the edge width)."""
        a = math.radians(self.angle_deg)
        cos_a, y_periods = (1.0, 0.0) if a == 0.0 else (math.cos(a), float(y_um) * math.sin(a) / self.pitch_um)
        out = _grating_profile(_positions(x_um), self.pitch_um, self.duty_cycle * self.pitch_um,
                               self.edge_width_um, cos_a, y_periods)
        return out.reshape(np.shape(x_um))

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        return self.step_height_nm * self._profile(x_um, y_um)

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        if self.second_modulus_gpa is None:
            return _no_material(x_um)
        return (self._profile(x_um, y_um) > 0.5).astype(np.int8)

    def as_dict(self) -> dict:
        return _fields_dict(self)


@dataclass(frozen=True)
class Step:
    """A single straight step along y at ``position_um`` on the x axis. ``step_height_nm`` > 0
    rises there (going to +x), < 0 falls; the low side is at 0 nm. The edge is a linear
    ramp ``edge_width_um`` wide centred on the position (0: vertical). With a second
    modulus the upper side is material 1."""

    kind: ClassVar[str] = "step"

    step_height_nm: float = param(20.0, unit="nm", label="Step height",
                                  help="height of the step at the position (> 0 rises along x, < 0 falls)",
                                  min=-MAX_HEIGHT_NM, max=MAX_HEIGHT_NM, step=1.0, limit_note="(not 0)")
    position_um: float = param(DEFAULT_SIZE_UM / 2, unit="um", label="Step position",
                               help="x of the step's centre", min=0.0, max=MAX_SIZE_UM, step=0.1)
    edge_width_um: float = _edge_width(0.0, "the step")
    second_modulus_gpa: float | None = _second_modulus()

    def __post_init__(self) -> None:
        validate_params(self)
        if self.step_height_nm == 0:
            raise InputError("step_height_nm", self.step_height_nm, "not 0 (> 0 rises, < 0 falls)")

    def _rise(self, x_um: np.ndarray) -> np.ndarray:
        """0 before the step, 1 after it, linear across the ramp."""
        x = np.asarray(x_um, dtype=float)
        e = self.edge_width_um
        if e == 0.0:
            return (x >= self.position_um).astype(float)
        return np.clip((x - (self.position_um - e / 2)) / e, 0.0, 1.0)

    def _upper(self, x_um: np.ndarray) -> np.ndarray:
        """Fraction of the step's height (0 low side, 1 upper side)."""
        r = self._rise(x_um)
        return r if self.step_height_nm > 0 else 1.0 - r

    def check_scan(self, size_um: float) -> None:
        """Refuse a scan that would not cross the step (its position outside 0 .. the
        scan size): its image would be flat and every error zero. Raises InputError."""
        if not (0.0 < self.position_um < size_um):
            raise InputError("position_um", self.position_um,
                             f"inside the scan: 0 < x < {size_um:g} um (the scan size), or the image is flat")

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        return abs(self.step_height_nm) * self._upper(x_um)

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        if self.second_modulus_gpa is None:
            return _no_material(x_um)
        return (self._upper(x_um) > 0.5).astype(np.int8)

    def as_dict(self) -> dict:
        return _fields_dict(self)


@dataclass(frozen=True)
class RoughSurface:
    """A random rough surface with a Gaussian autocorrelation: C(r) = rms^2 exp(-(r /
    correlation length)^2) (it falls to 1/e at one correlation length; Gwyddion's
    convention). Seeded white noise is filtered in Fourier space on a periodic square grid
    of side ``max(size_um, 8 correlation lengths)`` with 8 points per correlation length,
    then scaled so that the grid's RMS is exactly ``rms_nm`` and shifted so its minimum is
    0. Between the grid points heights are interpolated bilinearly; the grid repeats
    outside its square. Same fields (seed, size, correlation length), same surface. With a
    second modulus the regions above the mean height are material 1.

    The grid is generated on the first height asked (on the scan's worker), after its
    size was checked against ``SIZES.max_array_bytes`` when the sample was made."""

    kind: ClassVar[str] = "rough"

    rms_nm: float = param(2.0, unit="nm", label="RMS roughness", help="RMS height of the surface", min=0.0,
                          min_inclusive=False, max=MAX_HEIGHT_NM / 10, step=0.5,
                          limit_note="(a tenth of the Z range)")
    correlation_length_um: float = param(0.05, unit="um", label="Correlation length",
                                         help="lateral distance where the height autocorrelation falls to 1/e",
                                         min=0.0, min_inclusive=False, max=MAX_SIZE_UM, step=0.01)
    seed: int = _seed()
    size_um: float = _size()
    second_modulus_gpa: float | None = _second_modulus()

    def __post_init__(self) -> None:
        validate_params(self)
        _whole(self, "seed")
        n = self.grid_points
        need = _ROUGH_BYTES_PER_POINT * n * n
        if need > SIZES.max_array_bytes:
            raise InputError("correlation_length_um", self.correlation_length_um,
                             f"a grid of {n} x {n} points over {self.period_um:g} um needs {need / 1e9:.1f} GB, "
                             f"more than {SIZES.max_array_bytes / 1e9:.1f} GB (longer correlation length or "
                             "smaller size_um)")

    @property
    def period_um(self) -> float:
        """Side of the generated (periodic) grid, um."""
        return max(self.size_um, ROUGH_MIN_PERIOD_CORRELATIONS * self.correlation_length_um)

    @property
    def grid_points(self) -> int:
        """Grid points per side."""
        n = math.ceil(self.period_um / self.correlation_length_um * ROUGH_POINTS_PER_CORRELATION)
        return sfft.next_fast_len(max(n, 16), real=True)

    @property
    def grid_step_um(self) -> float:
        """Distance between grid points, um."""
        return self.period_um / self.grid_points

    @cached_property
    def grid_nm(self) -> np.ndarray:
        """The height grid (nm; rows along y, columns along x, point (i, j) at (j, i) x
        the grid step); computed once."""
        n = self.grid_points
        rng = np.random.default_rng(self.seed)
        noise = rng.standard_normal((n, n))
        dk = 2.0 * math.pi / self.period_um
        kx = np.arange(n // 2 + 1) * dk
        ky = sfft.fftfreq(n, d=1.0 / n) * dk
        xi = self.correlation_length_um
        # |filter|^2 = exp(-k^2 xi^2 / 4), the Fourier transform of exp(-r^2 / xi^2).
        filt = np.exp(-(ky[:, None] ** 2 + kx[None, :] ** 2) * (xi * xi / 8.0))
        h = sfft.irfft2(sfft.rfft2(noise) * filt, s=(n, n))
        del noise
        h -= h.mean()
        h *= self.rms_nm / float(np.sqrt(np.mean(h * h)))
        h -= h.min()
        h.setflags(write=False)
        return h

    @cached_property
    def mean_nm(self) -> float:
        """Mean height of the grid (nm): the border of the material regions."""
        return float(self.grid_nm.mean())

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        g = self.grid_nm
        n = g.shape[0]
        step = self.grid_step_um
        gy = float(y_um) / step
        fy = gy - math.floor(gy)
        iy = int(math.floor(gy)) % n
        row = (1.0 - fy) * g[iy] + fy * g[(iy + 1) % n]
        return _periodic_row(row, _positions(x_um), step).reshape(np.shape(x_um))

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        if self.second_modulus_gpa is None:
            return _no_material(x_um)
        return (self.height_nm(x_um, y_um) > self.mean_nm).astype(np.int8)

    def as_dict(self) -> dict:
        return _fields_dict(self)


@dataclass(frozen=True)
class Particles:
    """Spheres of ``radius_nm`` lying on a flat base (height 0) inside a square of
    ``size_um``: seen from above, h = R + sqrt(R^2 - r^2) for lateral distances r < R
    from a centre (the top of the sphere, 2R tall; the rim at r = R drops from R to the
    base, as an ideal tip sees it) and 0 elsewhere; R is the same length laterally (a
    radius of 25 nm spans 0.05 um). ``count`` particles, or as many as cover
    ``coverage`` of the square (projected discs), neither given: ``DEFAULT_PARTICLE_COUNT``.
    Centres are drawn uniformly (seeded) so that every particle lies inside the square;
    a draw closer than 2R to a placed particle is rejected (no overlaps), so the same
    seed places the same particles. With a second modulus the particles are material 1.
    The placement is made on the first height asked."""

    kind: ClassVar[str] = "particles"

    radius_nm: float = param(25.0, unit="nm", label="Particle radius", help="radius of the spheres", min=0.0,
                             min_inclusive=False, max=MAX_HEIGHT_NM / 2, step=5.0,
                             limit_note="(2R within the Z range)")
    count: int | None = param(None, kind="int", unit="", label="Particles", help="number of particles",
                              min=1, max=MAX_PARTICLES, none_means=f"{DEFAULT_PARTICLE_COUNT}, or from coverage")
    coverage: float | None = param(None, kind="float", unit="", label="Coverage",
                                   help="fraction of the square covered by the particles (instead of a count)",
                                   min=0.0, min_inclusive=False, max=MAX_COVERAGE, step=0.05,
                                   none_means="from count")
    size_um: float = _size()
    seed: int = _seed()
    second_modulus_gpa: float | None = _second_modulus()

    def __post_init__(self) -> None:
        validate_params(self)
        _whole(self, "seed")
        _whole(self, "count")
        if self.count is not None and self.coverage is not None:
            raise InputError("coverage", self.coverage, f"unset when count is given (count={self.count})")
        r_um = self.radius_um
        if 2 * r_um >= self.size_um:
            raise InputError("radius_nm", self.radius_nm, f"< half the sample size ({self.size_um * 500:g} nm)")
        n = self.n_particles
        if n > MAX_PARTICLES:
            raise InputError("coverage", self.coverage, f"at most {MAX_PARTICLES} particles (this is {n})")
        cover = n * math.pi * r_um**2 / self.size_um**2
        if cover > MAX_COVERAGE:
            field, value = ("count", self.count) if self.count is not None else ("coverage", self.coverage)
            most = int(MAX_COVERAGE * self.size_um**2 / (math.pi * r_um**2))
            raise InputError(field, value, f"at most {most} particles of {self.radius_nm:g} nm on "
                                           f"{self.size_um:g} um (coverage <= {MAX_COVERAGE:g})")

    @property
    def radius_um(self) -> float:
        """The radius as a lateral length, um."""
        return self.radius_nm * 1e-3

    @property
    def n_particles(self) -> int:
        """How many particles are placed."""
        if self.count is not None:
            return int(self.count)
        if self.coverage is not None:
            return max(1, int(self.coverage * self.size_um**2 / (math.pi * self.radius_um**2)))
        return DEFAULT_PARTICLE_COUNT

    @cached_property
    def centers_um(self) -> np.ndarray:
        """The particles' centres (n x 2: x, y in um), sorted by y; computed once.
        Raises InputError if random placement cannot fit them (not seen below
        ``MAX_COVERAGE``)."""
        n, r = self.n_particles, self.radius_um
        d2 = (2 * r) ** 2
        lo, hi = r, self.size_um - r
        cell = 2 * r  # any conflict lies in the 3 x 3 cells around a draw
        cells: dict[tuple[int, int], list[int]] = {}
        placed: list[tuple[float, float]] = []
        rng = np.random.default_rng(self.seed)
        draws = 0
        while len(placed) < n:
            if draws >= _DRAWS_PER_PARTICLE * n:
                raise InputError("count", n, f"fewer particles: {len(placed)} fitted after {draws} draws")
            batch = rng.uniform(lo, hi, size=(1024, 2))
            for x, y in batch:
                draws += 1
                ci, cj = int(x // cell), int(y // cell)
                if not any((x - placed[k][0]) ** 2 + (y - placed[k][1]) ** 2 < d2
                           for di in (-1, 0, 1) for dj in (-1, 0, 1) for k in cells.get((ci + di, cj + dj), ())):
                    cells.setdefault((ci, cj), []).append(len(placed))
                    placed.append((float(x), float(y)))
                    if len(placed) == n:
                        break
        c = np.array(placed, dtype=float)
        c = c[np.argsort(c[:, 1], kind="stable")]
        c.setflags(write=False)
        return c

    def _line(self, x_um: np.ndarray, y_um: float, want_height: bool) -> np.ndarray:
        """Heights (nm) or material (0/1) of the line ``y_um`` at ``x_um``: only the
        particles the line crosses take part (centres sorted by y)."""
        c, r = self.centers_um, self.radius_um
        y = float(y_um)
        a, b = np.searchsorted(c[:, 1], [y - r, y + r])
        near = c[a:b]
        dy2 = (near[:, 1] - y) ** 2
        near, dy2 = near[dy2 < r * r], dy2[dy2 < r * r]
        order = np.argsort(near[:, 0], kind="stable")
        xc, dy2 = np.ascontiguousarray(near[order, 0]), np.ascontiguousarray(dy2[order])
        starts = xc - np.sqrt(r * r - dy2)
        out = _particle_line(_positions(x_um), starts, xc, dy2, r, self.radius_nm, want_height)
        return out.reshape(np.shape(x_um))

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        return self._line(x_um, y_um, True)

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        if self.second_modulus_gpa is None:
            return _no_material(x_um)
        return self._line(x_um, y_um, False).astype(np.int8)

    def as_dict(self) -> dict:
        return _fields_dict(self)


@dataclass(frozen=True, eq=False)
class ArraySample:
    """Any topography given as a height map (rows along y, columns along x, nm) that
    covers ``x_real_um`` by ``y_real_um`` from the origin, pixel (i, j) centred at
    ((j + 0.5) x_real / columns, (i + 0.5) y_real / rows) as in Gwyddion's files, so a
    scan of the same size and pixels has its lines and pixel centres on the map's.
    Heights between pixel centres are interpolated bilinearly (the surface is
    continuous, as a real one is); positions beyond the outer centres take the nearest
    edge value. A scan's truth is the mean height under each pixel's path, so at the
    map's own pixel count it is the map smoothed by that interpolation across each
    pixel (a step between two pixels shows as a ramp), not the map's values. ``materials`` (the map's shape, nonzero = material 1) is used
    with a ``second_modulus_gpa`` (nearest pixel). ``name`` says where it came from (a
    file name)."""

    heights_nm: np.ndarray
    x_real_um: float
    y_real_um: float
    name: str = "array"
    materials: np.ndarray | None = None
    second_modulus_gpa: float | None = None
    kind: str = "array"
    #: Where the map was loaded from (file, channel or array name, size in pixels, the
    #: z factor to nm); stored in the run file's ``settings/sample``. None: not a file.
    source: dict | None = None

    def __post_init__(self) -> None:
        h = np.asarray(self.heights_nm, dtype=float)
        if h.ndim != 2 or min(h.shape) < 2:
            raise InputError("heights_nm", getattr(h, "shape", None), "a 2-D height map of at least 2 x 2")
        if not np.all(np.isfinite(h)):
            raise InputError("heights_nm", "non-finite values", "finite heights (nm)")
        for name in ("x_real_um", "y_real_um"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise InputError(name, v, "a finite length > 0 um")
        if self.materials is not None and np.shape(self.materials) != h.shape:
            raise InputError("materials", np.shape(self.materials), f"the height map's shape {h.shape}")
        m = self.second_modulus_gpa
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, float)) or not (math.isfinite(m) and m > 0)):
            raise InputError("second_modulus_gpa", m, "> 0 GPa (or unset: one material)")
        object.__setattr__(self, "heights_nm", h)

    def _grid_x(self, x_um: np.ndarray) -> np.ndarray:
        nx = self.heights_nm.shape[1]
        return np.clip(np.asarray(x_um, dtype=float) * (nx / self.x_real_um) - 0.5, 0.0, nx - 1)

    def _grid_y(self, y_um: float) -> float:
        ny = self.heights_nm.shape[0]
        return min(max(float(y_um) * (ny / self.y_real_um) - 0.5, 0.0), ny - 1)

    def height_nm(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        h = self.heights_nm
        gy = self._grid_y(y_um)
        iy = min(int(gy), h.shape[0] - 2)
        fy = gy - iy
        row = (1.0 - fy) * h[iy] + fy * h[iy + 1]
        gx = self._grid_x(x_um)
        ix = np.minimum(gx.astype(np.int64), h.shape[1] - 2)
        fx = gx - ix
        return (1.0 - fx) * row[ix] + fx * row[ix + 1]

    def material(self, x_um: np.ndarray, y_um: float) -> np.ndarray:
        if self.materials is None or self.second_modulus_gpa is None:
            return _no_material(x_um)
        iy = int(round(self._grid_y(y_um)))
        ix = np.rint(self._grid_x(x_um)).astype(np.int64)
        return (np.asarray(self.materials)[iy, ix] != 0).astype(np.int8)

    def as_dict(self) -> dict:
        ny, nx = self.heights_nm.shape
        return {"kind": self.kind, "name": self.name, "x_real_um": self.x_real_um, "y_real_um": self.y_real_um,
                "shape": [ny, nx], "second_modulus_gpa": self.second_modulus_gpa,
                **({"source": dict(self.source)} if self.source is not None else {})}


#: The built-in samples by the name the CLI and the GUI use (``make_sample``).
SAMPLE_CLASSES: dict[str, type] = {cls.kind: cls for cls in (Grating, Step, RoughSurface, Particles)}


def make_sample(kind: str, /, **fields) -> Sample:
    """A built-in sample by name with its fields (None values take the defaults).
    Raises InputError for an unknown kind, a field the kind does not have, or a bad
    field value (naming the field)."""
    cls = SAMPLE_CLASSES.get(kind)
    if cls is None:
        raise InputError("sample", kind, f"one of {', '.join(SAMPLE_CLASSES)} or a height-map file")
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise InputError(unknown[0], fields[unknown[0]], f"not a field of the {kind} sample ({', '.join(sorted(known))})")
    return cls(**{k: v for k, v in fields.items() if v is not None})
