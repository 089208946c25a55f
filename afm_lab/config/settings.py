"""Rig settings: which backend and resource each instrument uses, the clock, and the
virtual AFM's overrides; loaded from / saved to TOML.

File layout (every key optional)::

    [rig]
    clock = "virtual"            # "virtual" or "wall"
    seed = 0
    [rig.generator]
    backend = "sim"              # a backend of config.backends: "sim", "ni" or "visa"
    resource = "PXI1Slot2"
    options = {}                 # the backend's options (instruments.base: constructor)
    [rig.digitizer]
    backend = "sim"
    resource = "PXI1Slot3"
    [rig.daq]
    backend = "sim"              # "sim", "ni" or "visa"
    resource = "Dev1"
    [rig.plant]                  # fields of afm_lab.sim.plant.config.VirtualAFMConfig
    drift_nm_per_s = 0.1
    demo = false                 # true: start from demo_config() (imperfections on)

Reading uses ``tomllib``; writing uses ``tomlkit``: ``save_rig_settings`` edits the
``[rig]`` table of an operator's file in place, keeping its comments, its formatting and
its other tables (other areas' settings); ``dumps_toml`` writes a fresh document.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from afm_lab.config.backends import BACKEND_NAMES, BACKENDS, backends_for
from afm_lab.config.limits import INPUT_FILES, SAFETY, SCPI, SIZES
from afm_lab.errors import InputError, InputFileError
from afm_lab.files import write_text

#: Which backends exist for each instrument a rig file names (from ``config.backends``;
#: the coarse positioner follows the plant: only simulated rigs have one).
INSTRUMENT_BACKENDS = {name: backends_for(name) for name in ("generator", "digitizer", "daq")}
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
    #: What the rig does after a failure, a lost instrument or closing the application:
    #: ``withdraw`` (Z to the retracted end, positioner backed off) or ``hold``.
    safe_state: str = SAFETY.safe_state
    withdraw_slew_nm_per_s: float = SAFETY.withdraw_slew_nm_per_s
    withdraw_coarse_steps: int = SAFETY.withdraw_coarse_steps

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
            if not isinstance(inst.options, dict):
                raise InputError(f"rig.{name}.options", inst.options, "a table of the backend's options")
            # Refused here, before any instrument of the rig is opened (the backend's
            # constructor would refuse it too, but only after the others were opened).
            known = BACKENDS[inst.backend].option_keys.get(name, ())
            unknown = sorted(str(k) for k in inst.options if k not in known)
            if unknown:
                raise InputError(f"rig.{name}.options.{unknown[0]}", inst.options[unknown[0]],
                                 f"an option of the {inst.backend} {name} ({', '.join(known) or 'none'})")
        if not isinstance(self.plant, dict):
            raise InputError("rig.plant", self.plant, "a table of VirtualAFMConfig fields")
        if self.clock not in CLOCKS:
            raise InputError("rig.clock", self.clock, f"one of {CLOCKS}")
        # The range of every --seed option and of [rig.plant] seed: what numpy accepts.
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool) and 0 <= self.seed <= SIZES.max_seed):
            raise InputError("rig.seed", self.seed, f"a whole number 0 <= x <= {SIZES.max_seed}")
        if self.safe_state not in SAFETY.safe_states:
            raise InputError("rig.safe_state", self.safe_state, f"one of {SAFETY.safe_states}")
        check_withdraw_settings(self.withdraw_slew_nm_per_s, self.withdraw_coarse_steps, prefix="rig.")

    @property
    def all_sim(self) -> bool:
        return all(getattr(self, n).backend == "sim" for n in INSTRUMENT_BACKENDS)

    @classmethod
    def with_backend(cls, backend: str, **kw) -> "RigSettings":
        """Every instrument on ``backend``, e.g. for ``--backend ni`` (``visa``: the
        benchtop AWG, scope and DAQ, e.g. the three servers of ``afm-lab serve-sim``)."""
        if backend not in BACKEND_NAMES:
            raise InputError("backend", backend, f"one of {BACKEND_NAMES}")
        daq = backend if backend in INSTRUMENT_BACKENDS["daq"] else "sim"
        return cls(InstrumentSettings(backend), InstrumentSettings(backend), InstrumentSettings(daq), **kw)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def check_withdraw_settings(slew_nm_per_s=None, coarse_steps=None, prefix: str = "") -> None:
    """InputError unless ``slew_nm_per_s`` (nm/s) lies in ``SAFETY``'s slew range and
    ``coarse_steps`` is an integer 0..``SAFETY.withdraw_coarse_steps_max`` (None: not
    checked). The one check of the rig file, the CLI and ``experiments.safety``."""
    lo, hi = SAFETY.withdraw_slew_min_nm_per_s, SAFETY.withdraw_slew_max_nm_per_s
    slew, steps = slew_nm_per_s, coarse_steps
    if slew is not None and (isinstance(slew, bool) or not isinstance(slew, (int, float))
                             or not (math.isfinite(slew) and lo <= slew <= hi)):
        raise InputError(f"{prefix}withdraw_slew_nm_per_s", slew, f"{lo:g} <= nm/s <= {hi:g}")
    top = SAFETY.withdraw_coarse_steps_max
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= top):
        raise InputError(f"{prefix}withdraw_coarse_steps", steps, f"an integer 0..{top}")


# ----------------------------------------------------------------------------- TOML I/O
def _instrument_from(d: Any, name: str) -> InstrumentSettings:
    if d is None:
        return InstrumentSettings()
    if not isinstance(d, dict):
        raise InputError(f"rig.{name}", d, "a table with backend and resource")
    unknown = set(d) - {"backend", "resource", "options"}
    if unknown:
        raise InputError(f"rig.{name}.{sorted(unknown)[0]}", d[sorted(unknown)[0]], "keys backend, resource, options")
    options = d.get("options", {})
    # Wrong types are left for RigSettings.validate, which names the key.
    return InstrumentSettings(d.get("backend", "sim"), d.get("resource", ""),
                              dict(options) if isinstance(options, dict) else options)


def rig_settings_from_dict(data: dict) -> RigSettings:
    """Settings from the parsed TOML document (its ``rig`` table)."""
    rig = data.get("rig", {})
    if not isinstance(rig, dict):
        raise InputError("rig", rig, "a table")
    keys = ("generator", "digitizer", "daq", "clock", "seed", "plant", "safe_state", "withdraw_slew_nm_per_s",
            "withdraw_coarse_steps")
    unknown = set(rig) - set(keys)
    if unknown:
        key = sorted(unknown)[0]
        raise InputError(f"rig.{key}", rig[key], f"keys {', '.join(keys)}")
    plant = rig.get("plant", {})
    return RigSettings(
        generator=_instrument_from(rig.get("generator"), "generator"),
        digitizer=_instrument_from(rig.get("digitizer"), "digitizer"),
        daq=_instrument_from(rig.get("daq"), "daq"),
        clock=rig.get("clock", "virtual"),
        seed=rig.get("seed", 0),
        plant=dict(plant) if isinstance(plant, dict) else plant,
        safe_state=rig.get("safe_state", SAFETY.safe_state),
        withdraw_slew_nm_per_s=rig.get("withdraw_slew_nm_per_s", SAFETY.withdraw_slew_nm_per_s),
        withdraw_coarse_steps=rig.get("withdraw_coarse_steps", SAFETY.withdraw_coarse_steps),
    )


def load_rig_settings(path: str | os.PathLike, field: str = "config") -> RigSettings:
    """Read the ``[rig]`` table of a TOML file. ``field`` names the option the path came
    from (``--config``). Raises InputFileError (naming ``field`` and the path) for a
    missing, unreadable, binary, oversized or invalid TOML file, and InputError naming
    the key (and the file) for a bad value."""
    expected = "an existing TOML file"
    raw = InputFileError.read_bytes(path, field, expected, INPUT_FILES.max_file_bytes)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputFileError(field, path, "a TOML text file (UTF-8)",
                             f"binary data: byte {exc.start} is not UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputFileError.from_error(field, path, "valid TOML", exc) from None
    if "rig" not in data:  # an emptied or foreign file: refused, not run on the defaults
        raise InputFileError(field, path, "a rig TOML file with a [rig] table", "no [rig] table")
    try:
        return rig_settings_from_dict(data)
    except InputError as exc:  # keep the key as the field; say which file holds it
        where = f"in {field} {path}"
        raise InputError(exc.field, exc.value, exc.limit, f"{exc.detail}; {where}" if exc.detail else where) from None


def _without_none(d: dict) -> dict:
    return {k: (_without_none(v) if isinstance(v, dict) else v) for k, v in d.items() if v is not None}


def _check_toml_values(d: dict, prefix: str) -> None:
    for k, v in d.items():
        where = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            _check_toml_values(v, where)
        elif isinstance(v, (list, tuple)):
            _check_toml_values({f"{k}[{i}]": x for i, x in enumerate(v)}, prefix)
        elif not isinstance(v, (bool, int, float, str)):
            raise InputError(where, v, "a TOML string, number, boolean or list")


def dumps_toml(data: dict) -> str:
    """TOML text for nested dicts of strings, numbers, booleans and lists (``None``
    values are left out: TOML has no null). Keys that are not bare ASCII are quoted.
    Raises InputError naming the first value TOML cannot hold."""
    import tomlkit  # lazy: only writers of rig files need it

    clean = _without_none(data)
    _check_toml_values(clean, "")
    return tomlkit.dumps(clean)


def _is_table(item: Any) -> bool:
    return isinstance(item, dict)  # tomlkit's Table and InlineTable are dicts too


def _plain(item: Any) -> Any:
    """The Python value of a tomlkit item (booleans come back as plain ``bool``)."""
    return item.unwrap() if hasattr(item, "unwrap") else item


def _update_table(table: Any, new: dict) -> None:
    """Make ``table`` (a tomlkit table) hold exactly ``new``, editing in place so the
    comments, order and formatting of unchanged keys (and of sub-tables) stay."""
    import tomlkit

    for key in [k for k in table if k not in new or new[k] is None]:
        del table[key]
    for key, value in new.items():
        if value is None:
            continue
        if isinstance(value, dict):
            if key in table and _is_table(table[key]):
                _update_table(table[key], value)
            else:
                if key in table:
                    del table[key]
                sub = tomlkit.table()
                _update_table(sub, value)
                sub.add(tomlkit.nl())
                table[key] = sub
        elif key not in table or _plain(table[key]) != value or type(_plain(table[key])) is not type(value):
            table[key] = value  # tomlkit keeps the replaced key's trailing comment


def rig_settings_to_dict(settings: RigSettings) -> dict:
    """The ``rig`` table for TOML."""
    d = settings.as_dict()
    for name in INSTRUMENT_BACKENDS:
        if not d[name]["options"]:
            del d[name]["options"]
    return {"rig": d}


def save_rig_settings(settings: RigSettings, path: str | os.PathLike) -> None:
    """Write the ``[rig]`` table into ``path``, atomically, editing the file in place:
    every comment, the order and formatting of what did not change, and the file's other
    tables (datetimes, arrays of tables, ...) are kept. Raises InputError on a file that
    is not valid TOML."""
    import tomlkit
    from tomlkit.exceptions import ParseError

    p = Path(path)
    new = rig_settings_to_dict(settings)
    _check_toml_values(new, "")
    if p.exists():
        text = p.read_text(encoding="utf-8")
        try:
            tomllib.loads(text)  # the reader's verdict: tomlkit is more lenient in places
            doc = tomlkit.parse(text)
        except (tomllib.TOMLDecodeError, ParseError) as exc:
            raise InputError("config", str(p), "valid TOML", str(exc)) from None
    else:
        doc = tomlkit.document()
    if "rig" in doc and _is_table(doc["rig"]):
        _update_table(doc["rig"], new["rig"])
    else:
        if "rig" in doc:
            del doc["rig"]
        rig = tomlkit.table()
        _update_table(rig, new["rig"])
        doc["rig"] = rig
    # Saving edits the file: replacing it is the point (atomically, never half written).
    write_text(p, tomlkit.dumps(doc), overwrite=True, field="config")
