"""The steady-state response surface of the envelope model: the first-harmonic
amplitude and phase of the tapping cantilever against the rest gap, as the physics
core computes them, tabulated once and cached.

For one cantilever model (its sample modulus included), operating drive frequency
``beta`` and bi-harmonic gain ``B``, the surface holds, on a uniform grid of the
normalized rest gap xs (gap / A0), the steady first-harmonic amplitude (x A0) and its
phase (degrees behind the drive's cos, the ``feedback.lockin`` convention: a free
cantilever at resonance lags by 90; unwrapped along the grid). The grid runs from far above the sample (the
lowest point of the free swing ``SurfaceGrid.clearance_norm`` above the surface, where
the amplitude is the free amplitude) down to ``SurfaceGrid.xs_min_fraction`` of the
free amplitude, well below the lowest setpoint the envelope model allows.

The APPROACH branch: xs is swept downward and each point starts from the previous
point's orbit, as a tip being lowered onto the sample. Each point is the stable
periodic orbit that state settles on (Newton on the period map; where the branch ends
at a fold, integration to steady state from the last orbit, then Newton:
``physics.shooting.ShootingSolver``). Where the approach and retract branches differ
(the attractive/repulsive bistability near the free amplitude) the surface holds the
approach branch only, so the envelope model cannot show a jump to the other branch
while scanning, nor the hysteresis of an approach-retract cycle.

Cache: in memory (per process) and on disk as ``.npz`` under the user's cache folder
(``AFM_LAB_CACHE_DIR``, else ``$XDG_CACHE_HOME/afm_lab`` or its platform equivalent,
then ``response/``), keyed by a hash of every input and ``FORMAT_VERSION``. A cache
folder that cannot be written is skipped silently (memory only).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from afm_lab.errors import InputError
from afm_lab.files import save_npz
from afm_lab.sim.imaging.feedback import lockin
from afm_lab.sim.physics import kernels
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.linear import transfer_norm
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.shooting import NEWTON_MAX_ITER, ShootingSolver, linear_state
from afm_lab.sim.physics.steady import IntegrationSettings, check_beta

#: Bump when the surface's computation or file layout changes: old cache files are then
#: never read (their key differs).
FORMAT_VERSION = 3
#: Environment variable naming the disk cache folder (overrides the user cache folder).
CACHE_ENV = "AFM_LAB_CACHE_DIR"


@dataclass(frozen=True)
class SurfaceGrid:
    """The xs grid of a surface, relative to the free amplitude A_free (x A0).

    Grid from ``xs_min_fraction * A_free`` up to ``A_free + clearance_norm`` in steps of
    at most ``step_norm`` (x A0). 0.0025 A0 keeps linear interpolation within 0.2 % of A0
    of direct settles away from the branch's jump (tests/test_sim_imaging_response.py).
    """

    xs_min_fraction: float = 0.04
    clearance_norm: float = 0.5
    step_norm: float = 0.0025

    def __post_init__(self) -> None:
        if not (0.0 < self.xs_min_fraction < 1.0):
            raise InputError("xs_min_fraction", self.xs_min_fraction, "in (0, 1)")
        if not (math.isfinite(self.clearance_norm) and self.clearance_norm > 0.0):
            raise InputError("clearance_norm", self.clearance_norm, "a finite number > 0")
        if not (math.isfinite(self.step_norm) and 0.0 < self.step_norm <= 0.1):
            raise InputError("step_norm", self.step_norm, "in (0, 0.1]")

    def xs_values(self, free_amplitude_norm: float) -> np.ndarray:
        """The uniform xs grid (ascending, x A0) for a free amplitude (x A0)."""
        lo = self.xs_min_fraction * free_amplitude_norm
        hi = free_amplitude_norm + self.clearance_norm
        n = int(math.ceil((hi - lo) / self.step_norm)) + 1
        return np.linspace(lo, hi, n)


@dataclass(frozen=True)
class ResponseSurface:
    """Steady first-harmonic amplitude (x A0) and phase (deg) on a uniform ascending xs
    grid (x A0), approach branch. ``source``: "computed", "memory" or "disk";
    ``compute_s``: seconds the computation took (when it was computed, else as cached)."""

    xs_norm: np.ndarray
    amplitude_norm: np.ndarray
    phase_deg: np.ndarray
    free_amplitude_norm: float
    free_phase_deg: float
    beta: float
    B: float
    e_sample_gpa: float
    key: str
    compute_s: float
    source: str = "computed"
    fallbacks: int = 0  #: points that needed integration (where the branch ends at a fold)

    def __post_init__(self) -> None:
        for a in (self.xs_norm, self.amplitude_norm, self.phase_deg):
            a.setflags(write=False)  # shared by every holder of the cached surface

    def amplitude_at(self, xs_norm) -> np.ndarray:
        """Linear interpolation of the amplitude (x A0) at ``xs_norm`` (x A0, array ok);
        outside the grid the end values (the top is the free amplitude within 1e-6)."""
        return np.interp(np.asarray(xs_norm, dtype=float), self.xs_norm, self.amplitude_norm)

    def phase_at(self, xs_norm) -> np.ndarray:
        """Linear interpolation of the phase (deg) at ``xs_norm`` (as ``amplitude_at``)."""
        return np.interp(np.asarray(xs_norm, dtype=float), self.xs_norm, self.phase_deg)

    def gap_for_amplitude(self, amplitude_norm: float) -> float:
        """The largest xs (x A0) whose amplitude is ``amplitude_norm`` (x A0): where a tip
        lowered from far away first reaches it. Raises InputError outside the surface."""
        a = self.amplitude_norm
        below = np.nonzero(a <= amplitude_norm)[0] if math.isfinite(amplitude_norm) else np.empty(0, int)
        if not (below.size and below[-1] < a.size - 1):
            raise InputError("setpoint", amplitude_norm,
                             f"an amplitude in ({a.min():.4g}, {self.free_amplitude_norm:.4g}) x A0 "
                             "(the response surface's range)")
        # The topmost grid point at or below the target, approached from above.
        i = int(below[-1])
        a0, a1 = a[i], a[i + 1]
        t = 0.0 if a1 == a0 else (amplitude_norm - a0) / (a1 - a0)
        return float(self.xs_norm[i] + t * (self.xs_norm[i + 1] - self.xs_norm[i]))


#: A surface's drive: a bi-harmonic gain B (0: single harmonic) or any periodic ``Drive``
#: (a trajectory-shaped one: ``settings.scan_drive``).
DriveSpec = float | Drive


def drive_of(model: CantileverModel, B: DriveSpec) -> Drive:
    """The drive of a surface: a ``Drive`` as given, else single harmonic at B = 0 and
    bi-harmonic otherwise (|B| < 3Q/4)."""
    if isinstance(B, Drive):
        return B
    return Drive.biharmonic(float(B), model.q)


def free_response(model: CantileverModel, beta: float, B: DriveSpec = 0.0) -> tuple[float, float]:
    """(first-harmonic amplitude x A0, phase deg behind the drive's cos) of the free
    cantilever far from the sample at ``beta`` (x f0) under drive B; the second harmonic
    of a bi-harmonic drive does not change the first. Raises InputError for bad input."""
    beta = check_beta(beta)
    drive = drive_of(model, B)
    c = 0.0 + 0.0j
    for n, amp, ph in drive.harmonics:
        if n == 1:
            c += model.drive_amplitude_norm * amp * complex(math.cos(ph), math.sin(ph)) * complex(
                transfer_norm(beta, model.q))
    return abs(c), -math.degrees(math.atan2(c.imag, c.real))


def free_amplitude_norm(model: CantileverModel, beta: float, B: DriveSpec = 0.0) -> float:
    """The first-harmonic amplitude far from the sample (x A0) at ``beta`` (x f0) under
    drive B: what ``setpoint_fraction`` multiplies. Raises InputError for bad input."""
    return free_response(model, beta, B)[0]


# -- cache ----------------------------------------------------------------------------
_MEMORY: dict[str, ResponseSurface] = {}


def clear_memory_cache() -> None:
    """Forget the surfaces held in memory (the disk cache stays)."""
    _MEMORY.clear()


def default_cache_folder() -> Path:
    """The disk cache folder: ``$AFM_LAB_CACHE_DIR`` or the user's cache folder
    (``$XDG_CACHE_HOME/afm_lab``, ``~/.cache/afm_lab``, or the platform's), then
    ``response``."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env) / "response"
    if sys.platform.startswith("win"):
        base = Path(os.environ.get("LOCALAPPDATA") or Path.home())
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "afm_lab" / "response"


def surface_key(model: CantileverModel, beta: float, B: DriveSpec, grid: SurfaceGrid,
                settings: IntegrationSettings) -> str:
    """Hash of every input of a surface (the drive's every harmonic) and
    ``FORMAT_VERSION`` (hex)."""
    inputs = {"format": FORMAT_VERSION, "model": model.as_dict(), "beta": float(beta),
              "drive": drive_of(model, B).as_list(),
              "grid": asdict(grid), "settings": asdict(settings)}
    text = json.dumps(inputs, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _load(path: Path, key: str) -> ResponseSurface | None:
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["key"]) != key:
                return None
            s = ResponseSurface(
                xs_norm=f["xs_norm"].copy(), amplitude_norm=f["amplitude_norm"].copy(),
                phase_deg=f["phase_deg"].copy(), free_amplitude_norm=float(f["free_amplitude_norm"]),
                free_phase_deg=float(f["free_phase_deg"]), beta=float(f["beta"]), B=float(f["B"]),
                e_sample_gpa=float(f["e_sample_gpa"]), key=key, compute_s=float(f["compute_s"]),
                source="disk", fallbacks=int(f["fallbacks"]))
    except (OSError, KeyError, ValueError, EOFError):
        return None  # unreadable or partial: compute again
    if not (s.xs_norm.shape == s.amplitude_norm.shape == s.phase_deg.shape and s.xs_norm.size >= 2):
        return None
    return s


def _save(path: Path, s: ResponseSurface) -> bool:
    try:
        # Two processes computing the same key write the same content: overwrite is safe.
        save_npz(path, overwrite=True, field="cache", key=np.array(s.key), xs_norm=s.xs_norm,
                 amplitude_norm=s.amplitude_norm, phase_deg=s.phase_deg, free_amplitude_norm=s.free_amplitude_norm,
                 free_phase_deg=s.free_phase_deg, beta=s.beta, B=s.B, e_sample_gpa=s.e_sample_gpa,
                 compute_s=s.compute_s, fallbacks=s.fallbacks)
    except (InputError, OSError):
        return False  # read-only or missing cache folder: memory only
    return True


# -- computation ----------------------------------------------------------------------
def compute_surface(model: CantileverModel, beta: float, B: DriveSpec = 0.0, grid: SurfaceGrid | None = None,
                    settings: IntegrationSettings | None = None) -> ResponseSurface:
    """Compute a surface (no cache): the approach branch from the top of the grid down.
    Raises InputError for bad input."""
    grid = grid or SurfaceGrid()
    settings = settings or IntegrationSettings()
    beta = check_beta(beta)
    drive = drive_of(model, B)
    free_a, free_ph = free_response(model, beta, B)
    xs = grid.xs_values(free_a)
    t0 = time.perf_counter()
    solver = ShootingSolver(model, drive, settings)
    pmap = solver.map
    state = linear_state(model, drive, beta)
    amp = np.empty(xs.size)
    phase = np.empty(xs.size)
    fallbacks = 0
    for i in range(xs.size - 1, -1, -1):
        p = solver.settle(state, beta, float(xs[i]))
        if p.periods > NEWTON_MAX_ITER:  # more than Newton alone can use: it integrated
            fallbacks += 1
        # One more period from the orbit's initial state gives its first-harmonic sums.
        _, _, out = pmap.evaluate(state, beta, float(xs[i]))
        a, ph = lockin(float(out[kernels.OUT_H1_COS]), float(out[kernels.OUT_H1_SIN]), pmap.n)
        amp[i] = a
        phase[i] = ph
    # Unwrapped along the grid, so the envelope's relaxation between neighbours never
    # crosses the +-180 degree cut; from the free end down, so the free phase (90 deg at
    # resonance) keeps its value and a turn can only appear deep in contact, where the
    # amplitude is nearly gone and the phase means little.
    phase = np.degrees(np.unwrap(np.radians(phase[::-1])))[::-1]
    key = surface_key(model, beta, B, grid, settings)
    return ResponseSurface(xs_norm=xs, amplitude_norm=amp, phase_deg=phase, free_amplitude_norm=free_a,
                           free_phase_deg=free_ph, beta=beta, B=drive.b, e_sample_gpa=model.e_sample_gpa,
                           key=key, compute_s=time.perf_counter() - t0, source="computed", fallbacks=fallbacks)


def response_surface(model: CantileverModel, beta: float, B: DriveSpec = 0.0, *, grid: SurfaceGrid | None = None,
                     settings: IntegrationSettings | None = None,
                     cache_dir: str | os.PathLike | None | bool = None) -> ResponseSurface:
    """The surface for (model, beta x f0, drive B or a ``Drive``), from memory, disk or
    computed (and cached).

    ``cache_dir``: the disk cache folder (None: ``default_cache_folder()``; False: no
    disk cache). A folder that cannot be written or read is skipped silently.
    Raises InputError for bad input."""
    grid = grid or SurfaceGrid()
    settings = settings or IntegrationSettings()
    beta = check_beta(beta)
    drive_of(model, B)  # validates B before any work
    key = surface_key(model, beta, B, grid, settings)
    hit = _MEMORY.get(key)
    if hit is not None:
        return _with_source(hit, "memory")
    path = None
    if cache_dir is not False:
        folder = default_cache_folder() if cache_dir is None or cache_dir is True else Path(cache_dir)
        path = folder / f"surface-{key}.npz"
        if path.is_file():
            loaded = _load(path, key)
            if loaded is not None:
                _MEMORY[key] = loaded
                return loaded
    s = compute_surface(model, beta, B, grid, settings)
    _MEMORY[key] = s
    if path is not None:
        _save(path, s)
    return s


def _with_source(s: ResponseSurface, source: str) -> ResponseSurface:
    # Same (read-only) arrays: a memory hit hands back what was computed.
    return replace(s, source=source)
