"""Rig settings: which backend and resource each instrument uses, the clock, and the
virtual AFM's overrides; loaded from / saved to TOML.

File layout (every key optional)::

    [rig]
    clock = "virtual"            # "virtual" or "wall"
    seed = 0
    [rig.generator]
    backend = "sim"              # "sim", "ni" or "visa"
    resource = "PXI1Slot2"
    [rig.digitizer]
    backend = "sim"
    resource = "PXI1Slot3"
    [rig.daq]
    backend = "sim"              # "sim", "ni" or "visa"
    resource = "Dev1"
    [rig.plant]                  # fields of afm_lab.sim.plant.config.VirtualAFMConfig
    drift_nm_per_s = 0.1
    demo = false                 # true: start from demo_config() (imperfections on)

Reading uses ``tomllib``; writing uses ``dumps_toml`` (a small writer for nested tables of
strings, numbers, booleans and lists of those). Other sections of the same file (other
areas' settings) are kept when saving with ``save_rig_settings``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from afm_lab.config.limits import SCPI
from afm_lab.errors import InputError

BACKENDS = ("sim", "ni", "visa")
#: Which backends exist for each instrument.
INSTRUMENT_BACKENDS = {
    "generator": ("sim", "ni", "visa"),
    "digitizer": ("sim", "ni", "visa"),
    "daq": ("sim", "ni", "visa"),
}
#: Resource names of the thesis's PXI chassis (MAX names) used when none is given.
DEFAULT_RESOURCES = {
    "sim": {"generator": "sim-fgen", "digitizer": "sim-scope", "daq": "sim-daq"},
    "ni": {"generator": "PXI1Slot2", "digitizer": "PXI1Slot3", "daq": "Dev1"},
    "visa": {"generator": f"TCPIP::127.0.0.1::{SCPI.awg_port}::SOCKET",
             "digitizer": f"TCPIP::127.0.0.1::{SCPI.scope_port}::SOCKET",
             "daq": f"TCPIP::127.0.0.1::{SCPI.daq_port}::SOCKET"},
}
CLOCKS = ("virtual", "wall")


@dataclass
class InstrumentSettings:
    """Backend (``sim``, ``ni`` or ``visa``) and resource name of one instrument; an empty
    resource means the backend's default (``DEFAULT_RESOURCES``)."""

    backend: str = "sim"
    resource: str = ""
    options: dict = field(default_factory=dict)

    def resource_for(self, instrument: str) -> str:
        return self.resource or DEFAULT_RESOURCES.get(self.backend, {}).get(instrument, "")


@dataclass
class RigSettings:
    """The whole rig: one ``InstrumentSettings`` per instrument, the clock, the seed of
    the virtual AFM and its config overrides (``plant``: field -> value)."""

    generator: InstrumentSettings = field(default_factory=InstrumentSettings)
    digitizer: InstrumentSettings = field(default_factory=InstrumentSettings)
    daq: InstrumentSettings = field(default_factory=InstrumentSettings)
    clock: str = "virtual"
    seed: int = 0
    plant: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise InputError naming the bad field."""
        for name, allowed in INSTRUMENT_BACKENDS.items():
            inst = getattr(self, name)
            if inst.backend not in allowed:
                raise InputError(f"rig.{name}.backend", inst.backend, f"one of {allowed}")
            if not isinstance(inst.resource, str):
                raise InputError(f"rig.{name}.resource", inst.resource, "a string")
        if self.clock not in CLOCKS:
            raise InputError("rig.clock", self.clock, f"one of {CLOCKS}")
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool)):
            raise InputError("rig.seed", self.seed, "an integer")

    @property
    def all_sim(self) -> bool:
        return all(getattr(self, n).backend == "sim" for n in INSTRUMENT_BACKENDS)

    @classmethod
    def with_backend(cls, backend: str, **kw) -> "RigSettings":
        """Every instrument on ``backend``, e.g. for ``--backend ni`` (``visa``: the
        benchtop AWG, scope and DAQ, e.g. the three servers of ``afm-lab serve-sim``)."""
        if backend not in BACKENDS:
            raise InputError("backend", backend, f"one of {BACKENDS}")
        daq = backend if backend in INSTRUMENT_BACKENDS["daq"] else "sim"
        return cls(InstrumentSettings(backend), InstrumentSettings(backend), InstrumentSettings(daq), **kw)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------- TOML I/O
def _instrument_from(d: Any, name: str) -> InstrumentSettings:
    if d is None:
        return InstrumentSettings()
    if not isinstance(d, dict):
        raise InputError(f"rig.{name}", d, "a table with backend and resource")
    unknown = set(d) - {"backend", "resource", "options"}
    if unknown:
        raise InputError(f"rig.{name}.{sorted(unknown)[0]}", d[sorted(unknown)[0]], "keys backend, resource, options")
    return InstrumentSettings(str(d.get("backend", "sim")), d.get("resource", ""), dict(d.get("options", {})))


def rig_settings_from_dict(data: dict) -> RigSettings:
    """Settings from the parsed TOML document (its ``rig`` table)."""
    rig = data.get("rig", {})
    if not isinstance(rig, dict):
        raise InputError("rig", rig, "a table")
    unknown = set(rig) - {"generator", "digitizer", "daq", "clock", "seed", "plant"}
    if unknown:
        key = sorted(unknown)[0]
        raise InputError(f"rig.{key}", rig[key], "keys generator, digitizer, daq, clock, seed, plant")
    return RigSettings(
        generator=_instrument_from(rig.get("generator"), "generator"),
        digitizer=_instrument_from(rig.get("digitizer"), "digitizer"),
        daq=_instrument_from(rig.get("daq"), "daq"),
        clock=rig.get("clock", "virtual"),
        seed=rig.get("seed", 0),
        plant=dict(rig.get("plant", {})),
    )


def load_rig_settings(path: str | os.PathLike) -> RigSettings:
    """Read the ``[rig]`` table of a TOML file; InputError on a missing file or bad TOML."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("config", str(p), "an existing TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError("config", str(p), "valid TOML", str(exc)) from None
    return rig_settings_from_dict(data)


def _toml_key(key: str) -> str:
    return key if key.replace("_", "").replace("-", "").isalnum() else _toml_str(key)


def _toml_str(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return f'"{out}"'


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    raise InputError(where, v, "a TOML string, number, boolean or list")


def dumps_toml(data: dict) -> str:
    """TOML text for nested dicts of strings, numbers, booleans and lists (``None``
    values are left out: TOML has no null)."""
    lines: list[str] = []

    def table(d: dict, prefix: str) -> None:
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict) and v is not None]
        subs = [(k, v) for k, v in d.items() if isinstance(v, dict)]
        if prefix and (scalars or not subs):
            lines.append(f"[{prefix}]")
        for k, v in scalars:
            lines.append(f"{_toml_key(str(k))} = {_toml_value(v, f'{prefix}.{k}' if prefix else str(k))}")
        if prefix and (scalars or not subs):
            lines.append("")
        for k, v in subs:
            table(v, f"{prefix}.{_toml_key(str(k))}" if prefix else _toml_key(str(k)))

    table(data, "")
    return "\n".join(lines).rstrip() + "\n"


def rig_settings_to_dict(settings: RigSettings) -> dict:
    """The ``rig`` table for TOML."""
    d = settings.as_dict()
    for name in INSTRUMENT_BACKENDS:
        if not d[name]["options"]:
            del d[name]["options"]
    return {"rig": d}


def save_rig_settings(settings: RigSettings, path: str | os.PathLike) -> None:
    """Write the ``[rig]`` table (keeping the file's other tables), atomically."""
    p = Path(path)
    data: dict = {}
    if p.exists():
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise InputError("config", str(p), "valid TOML", str(exc)) from None
    data.update(rig_settings_to_dict(settings))
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(dumps_toml(data), encoding="utf-8")
    os.replace(tmp, p)
