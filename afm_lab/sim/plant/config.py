"""Settings of the virtual AFM (``VirtualAFMConfig``) and the sample surface model.

Every imperfection (photodiode noise and band limit, thermal drift, piezo creep, DAQ and
digitizer quantization, error-signal noise) is an explicit field, OFF by default so unit
tests see the ideal instrument; ``demo_config()`` switches them on with thesis-like values.
Random numbers come from one ``numpy.random.Generator`` seeded with ``seed``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from afm_lab.config.limits import LAB, SIZES
from afm_lab.errors import InputError
from afm_lab.sim.physics.params import THESIS_MODEL, CantileverModel
from afm_lab.sim.physics.steady import DEFAULT_STEPS_PER_PERIOD

SURFACE_KINDS = ("flat", "step", "map")
#: Default per-period state change below which an orbit counts as settled (normalized);
#: ``VirtualAFM.engage`` never settles more loosely than this.
DEFAULT_SETTLE_TOL_NORM = 1e-6


@dataclass(frozen=True)
class SampleSurface:
    """Sample topography under the tip: height (nm, positive = towards the tip) at the
    lateral position (x_nm, y_nm).

    ``flat``: constant ``height_nm``. ``step``: ``height_nm`` for x < ``step_x_nm`` and
    ``height_nm + step_height_nm`` beyond. ``map``: a 2-D array ``height_map_nm[iy, ix]``
    with pixel size ``pixel_nm`` (origin at pixel 0), bilinear between pixels, clamped at
    the edges.
    """

    kind: str = "flat"
    height_nm: float = 0.0
    step_x_nm: float = 0.0
    step_height_nm: float = 0.0
    height_map_nm: np.ndarray | None = field(default=None, compare=False, repr=False)
    pixel_nm: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in SURFACE_KINDS:
            raise InputError("surface.kind", self.kind, f"one of {SURFACE_KINDS}")
        if self.kind == "map":
            if self.height_map_nm is None or np.ndim(self.height_map_nm) != 2:
                raise InputError("surface.height_map_nm", None, "a 2-D array of heights in nm")
            if not self.pixel_nm > 0:
                raise InputError("surface.pixel_nm", self.pixel_nm, "> 0")

    def height_at_nm(self, x_nm: float, y_nm: float) -> float:
        """Surface height (nm) at the lateral position."""
        if self.kind == "flat":
            return float(self.height_nm)
        if self.kind == "step":
            return float(self.height_nm + (self.step_height_nm if x_nm >= self.step_x_nm else 0.0))
        hm = np.asarray(self.height_map_nm, dtype=float)
        ny, nx = hm.shape
        fx = min(max(x_nm / self.pixel_nm, 0.0), nx - 1.0)
        fy = min(max(y_nm / self.pixel_nm, 0.0), ny - 1.0)
        ix, iy = min(int(fx), nx - 2) if nx > 1 else 0, min(int(fy), ny - 2) if ny > 1 else 0
        tx, ty = fx - ix, fy - iy
        ix1, iy1 = min(ix + 1, nx - 1), min(iy + 1, ny - 1)
        top = hm[iy, ix] * (1 - tx) + hm[iy, ix1] * tx
        bot = hm[iy1, ix] * (1 - tx) + hm[iy1, ix1] * tx
        return float(top * (1 - ty) + bot * ty + self.height_nm)


@dataclass(frozen=True)
class VirtualAFMConfig:
    """Everything that defines one virtual microscope. Units are in the names.

    * ``model``: cantilever and tip-sample force (its ``free_amplitude_nm`` is the
      normalization length A0 of the kernels and of the force constants, not the drive).
    * ``resonance_hz`` and ``q`` (None: ``model.q``) set omega0 and the damping.
    * ``drive_gain_nm_per_v``: free amplitude per generator volt AT RESONANCE.
    * ``photodiode_nm_per_v``: deflection per photodiode volt.
    * ``initial_gap_nm``: tip rest position above the surface with Z = 0 V, coarse 0.
    * ``error_setpoint_v``: the Nanoscope amplitude setpoint (RMS volts).
    * ``rms_tau_s``: time constant of the RMS converter's averaging; ``ac_coupling_tau_s``
      the high-pass that removes the mean deflection before squaring.
    * Imperfections (all off by default): ``drift_nm_per_s`` (sample moves towards the tip
      at this rate when positive), ``creep_fraction`` and ``creep_tau_s`` (after a Z
      change the piezo keeps moving by this fraction of it, first order), photodiode
      ``photodiode_noise_v`` (white, RMS per digitizer sample) and
      ``photodiode_bandwidth_hz`` (one-pole low-pass; None = unlimited),
      ``error_noise_v`` (RMS on every error-signal read), ``quantize`` (16-bit DAQ,
      14-bit digitizer codes; clipping at the ranges always applies).
    * Numerics: ``max_step_norm`` (largest RK4 step, normalized time; default: the
      physics core's ``DEFAULT_STEPS_PER_PERIOD`` per drive period at resonance),
      ``settle_tol_norm`` (per-period state change below which the orbit counts as
      settled, for ``settle_confirm_periods`` periods in a row), ``max_settle_cycles`` (None: 6 Q) and ``tail_periods`` (integrated at the
      end of every skip so drift and creep reach the state).
    """

    model: CantileverModel = THESIS_MODEL
    resonance_hz: float = LAB.resonance_hz
    q: float | None = None
    drive_gain_nm_per_v: float = LAB.drive_gain_nm_per_v
    photodiode_nm_per_v: float = LAB.photodiode_nm_per_v
    initial_gap_nm: float = 1000.0
    error_setpoint_v: float = 0.0
    rms_tau_s: float = 1e-3
    ac_coupling_tau_s: float = 1e-3
    drift_nm_per_s: float = 0.0
    creep_fraction: float = 0.0
    creep_tau_s: float = 1.0
    photodiode_noise_v: float = 0.0
    photodiode_bandwidth_hz: float | None = None
    error_noise_v: float = 0.0
    quantize: bool = False
    surface: SampleSurface = field(default_factory=SampleSurface)
    seed: int = 0
    #: The physics core's converged step (doubling it changes amplitudes < 1e-4 A0), so
    #: the virtual AFM and the studies agree; coarser steps shift drop frequencies.
    max_step_norm: float = 2.0 * math.pi / DEFAULT_STEPS_PER_PERIOD
    settle_tol_norm: float = DEFAULT_SETTLE_TOL_NORM
    settle_confirm_periods: int = 8
    max_settle_cycles: int | None = None
    tail_periods: int = 16

    def __post_init__(self) -> None:
        positive = {
            "resonance_hz": self.resonance_hz,
            "drive_gain_nm_per_v": self.drive_gain_nm_per_v,
            "photodiode_nm_per_v": self.photodiode_nm_per_v,
            "rms_tau_s": self.rms_tau_s,
            "ac_coupling_tau_s": self.ac_coupling_tau_s,
            "creep_tau_s": self.creep_tau_s,
            "max_step_norm": self.max_step_norm,
            "settle_tol_norm": self.settle_tol_norm,
        }
        if self.q is not None:
            positive["q"] = self.q
        if self.photodiode_bandwidth_hz is not None:
            positive["photodiode_bandwidth_hz"] = self.photodiode_bandwidth_hz
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise InputError(name, value, "a finite number > 0")
        for name in ("photodiode_noise_v", "error_noise_v", "creep_fraction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(name, value, "a finite number >= 0")
        for name in ("initial_gap_nm", "error_setpoint_v", "drift_nm_per_s"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(name, getattr(self, name), "a finite number")
        if self.max_step_norm > 0.5:
            raise InputError("max_step_norm", self.max_step_norm, "<= 0.5 (RK4 accuracy)")
        for name in ("tail_periods", "settle_confirm_periods"):
            value = getattr(self, name)
            if not (int(value) == value and value >= 1):
                raise InputError(name, value, "a whole number >= 1")
        if self.max_settle_cycles is not None and not self.max_settle_cycles >= 1:
            raise InputError("max_settle_cycles", self.max_settle_cycles, ">= 1")
        # The same range as every --seed option: what numpy's generators accept.
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= SIZES.max_seed:
            raise InputError("seed", self.seed, f"a whole number 0 <= x <= {SIZES.max_seed}")

    @property
    def q_value(self) -> float:
        """The quality factor in use."""
        return float(self.q if self.q is not None else self.model.q)

    def with_(self, **changes) -> "VirtualAFMConfig":
        """A validated copy with some fields changed."""
        return replace(self, **changes)

    def as_dict(self) -> dict:
        """Plain dict for settings snapshots (the height map is summarized)."""
        d = asdict(self)
        surf = d.pop("surface")
        if surf.get("height_map_nm") is not None:
            surf["height_map_nm"] = f"array{np.shape(surf['height_map_nm'])}"
        d["surface"] = surf
        d["q"] = self.q_value
        return d


def demo_config(seed: int = 0, **changes) -> VirtualAFMConfig:
    """Imperfections ON with thesis-like values (section 2.4 drift, 16/14-bit
    quantization, photodiode noise and a 5 MHz band limit)."""
    base = VirtualAFMConfig(
        drift_nm_per_s=0.1,
        creep_fraction=0.02,
        creep_tau_s=2.0,
        photodiode_noise_v=0.005,
        photodiode_bandwidth_hz=5e6,
        error_noise_v=0.001,
        quantize=True,
        seed=seed,
    )
    return replace(base, **changes) if changes else base


def _allowed(hint: Any) -> tuple[type, ...]:
    """The plain types a field annotation admits (``float | None`` -> (float, NoneType))."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return tuple(t for arg in typing.get_args(hint) for t in _allowed(arg))
    origin = typing.get_origin(hint)
    return (origin if isinstance(origin, type) else hint,)


def _check_field_type(where: str, value: Any, hint: Any) -> None:
    """Raise InputError naming ``where`` unless ``value`` (from TOML) suits ``hint``: a
    bool for ``bool``, an integer (not a bool) for ``int``, any number for ``float``, a
    string for ``str``, a list for ``tuple`` / arrays; None only where the default is."""
    allowed = _allowed(hint)
    accepts = {
        bool: lambda v: isinstance(v, bool),
        int: lambda v: isinstance(v, int) and not isinstance(v, bool),
        float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
        str: lambda v: isinstance(v, str),
        tuple: lambda v: isinstance(v, (list, tuple)),
        np.ndarray: lambda v: isinstance(v, (list, tuple, np.ndarray)),
        type(None): lambda v: v is None,
    }
    if any(accepts.get(t, lambda v: True)(value) for t in allowed):
        return
    words = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
             tuple: "a list", np.ndarray: "a list of lists (nm)"}
    what = " or ".join(dict.fromkeys(words[t] for t in allowed if t in words))
    raise InputError(where, value, what or "a value of the field's type")


def _checked_fields(cls: type, values: dict, where: str) -> dict:
    """``values`` after checking each key is a field of the dataclass ``cls`` with a value
    of its type (InputError naming ``where.key``); nested tables are left to the caller."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for key, value in values.items():
        if key not in names:
            raise InputError(f"{where}.{key}", value, f"a field of {cls.__name__} ({', '.join(sorted(names))})")
        if not dataclasses.is_dataclass(hints[key]):
            _check_field_type(f"{where}.{key}", value, hints[key])
    return values


def plant_config_from(overrides: dict, seed: int = 0):
    """Build a ``VirtualAFMConfig`` from a dict of field overrides (``demo = true`` starts
    from ``demo_config``; ``surface`` is a table of ``SampleSurface`` fields; ``model`` a
    table of ``CantileverModel`` fields). Unknown keys and values of the wrong type (a
    string for a number, a number for a flag, ...) and values out of range (a negative
    ``q``, a ``seed`` beyond ``SIZES.max_seed``, ...) raise InputError naming
    ``rig.plant.<key>``."""
    if not isinstance(overrides, dict) and overrides is not None:
        raise InputError("rig.plant", overrides, "a table of VirtualAFMConfig fields")
    ov = dict(overrides or {})
    demo = ov.pop("demo", False)
    if not isinstance(demo, bool):
        raise InputError("rig.plant.demo", demo, "true or false")
    base = demo_config(seed=seed) if demo else VirtualAFMConfig(seed=seed)
    changes: dict[str, Any] = dict(_checked_fields(VirtualAFMConfig, ov, "rig.plant"))
    for key, cls in (("surface", SampleSurface), ("model", CantileverModel)):
        if key not in changes:
            continue
        table = changes[key]
        if not isinstance(table, dict):
            raise InputError(f"rig.plant.{key}", table, f"a table of {cls.__name__} fields")
        _checked_fields(cls, table, f"rig.plant.{key}")
        try:
            changes[key] = SampleSurface(**table) if key == "surface" else THESIS_MODEL.with_(**table)
        except InputError as exc:
            raise _in_table(exc, f"rig.plant.{key}") from None
    try:
        return base.with_(**changes) if changes else base
    except InputError as exc:
        raise _in_table(exc, "rig.plant") from None


def _in_table(exc: InputError, where: str) -> InputError:
    """``exc`` with its field named as the key of the TOML table ``where`` (``q`` ->
    ``rig.plant.q``; ``surface.kind`` -> ``rig.plant.surface.kind``)."""
    name = exc.field
    if where.endswith(".surface") and name.startswith("surface."):
        name = name[len("surface."):]
    return InputError(f"{where}.{name}", exc.value, exc.limit, exc.detail)
