"""Rig builders: the simulated rig (virtual AFM + simulated instruments) and a rig from
settings that chooses a backend per instrument, both through ``open_instrument``.

The backends are the registry's (``config.backends``); each class is imported by module
name only when an instrument of its backend is built, so a missing NI runtime or a VISA
backend that is not installed only matters when it is chosen (``DriverMissing`` /
``InstrumentError`` with one clear message) or listed (``backend_table``), and
``afm_lab.sim`` is imported only when a simulated instrument is built.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from typing import Any, TYPE_CHECKING

from afm_lab.clock import VirtualClock, WallClock
from afm_lab.config.backends import BACKENDS, INSTRUMENTS, factory_path
from afm_lab.config.settings import INSTRUMENT_BACKENDS, RigSettings
from afm_lab.errors import InstrumentError
from afm_lab.instruments.base import Rig

if TYPE_CHECKING:  # the simulator is imported only when a simulated instrument is built
    from afm_lab.sim.plant.config import VirtualAFMConfig


def backend_class(backend: str, instrument: str) -> type:
    """The class of ``instrument`` on ``backend`` (``config.backends.factory_path``),
    imported now. InputError for a pair the registry does not have; InstrumentError when
    the backend's module is not part of this installation."""
    module_name, class_name = factory_path(backend, instrument)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        raise InstrumentError(
            f"the {backend} backend for the {instrument} ({module_name}) is not part of this "
            f"installation; run with --backend sim to use the virtual AFM") from None
    return getattr(module, class_name)


def open_instrument(backend: str, instrument: str, resource: str, options: dict | None = None, *,
                    clock, plant=None):
    """Open ``instrument`` (``"generator"``, ``"digitizer"``, ``"daq"``, ``"positioner"``)
    on ``backend`` with the one constructor shape of the backend contract
    (``instruments.base``): ``Class(resource, options, clock=clock, plant=plant)``.
    ``plant`` is the virtual AFM (simulated instruments need it). Raises InputError
    (unknown backend / instrument / option, no plant for a simulated one),
    ``DriverMissing`` or ``InstrumentError`` (nothing left open)."""
    cls = backend_class(backend, instrument)
    return cls(resource, dict(options or {}), clock=clock, plant=plant)


def _rig_safety(settings: RigSettings) -> dict:
    return {"safe_state": settings.safe_state, "withdraw_slew_nm_per_s": settings.withdraw_slew_nm_per_s,
            "withdraw_coarse_steps": settings.withdraw_coarse_steps}


def build_sim_rig(*, clock=None, seed: int = 0, config: VirtualAFMConfig | None = None,
                  plant: dict | None = None) -> Rig:
    """A complete simulated rig: ``VirtualAFM`` plant, ``SimFgen``, ``SimScope``,
    ``SimDaq`` and ``SimPositioner`` sharing one clock (``VirtualClock`` by default),
    opened through ``open_instrument``.

    The plant's configuration is ``config`` if given (it keeps its own ``seed``), else
    built from ``plant``, the same field overrides as a rig file's ``[rig.plant]`` table
    (``{"demo": True}`` turns the imperfections on), seeded with ``seed``: callers above
    the instruments layer describe the plant without importing the simulator.
    ``rig.plant`` is the ``VirtualAFM`` (ground truth only). Raises InputError for an
    unknown plant field.
    """
    from afm_lab.config.settings import DEFAULT_RESOURCES
    from afm_lab.sim.plant.config import plant_config_from
    from afm_lab.sim.plant.virtual_afm import VirtualAFM

    clock = clock if clock is not None else VirtualClock()
    cfg = config if config is not None else plant_config_from(plant or {}, seed)
    afm = VirtualAFM(cfg, clock)
    opened = {name: open_instrument("sim", name, DEFAULT_RESOURCES["sim"].get(name, f"sim-{name}"),
                                    clock=clock, plant=afm)
              for name in BACKENDS["sim"].instruments}
    return Rig(generator=opened["generator"], digitizer=opened["digitizer"], daq=opened["daq"], clock=clock,
               backend="sim", plant=afm, positioner=opened["positioner"])


def _close_all(opened: dict) -> None:
    for obj in opened.values():
        try:
            obj.close()
        except Exception:  # noqa: BLE001 - the first error is the one to report
            pass


def check_settings(settings: RigSettings) -> None:
    """Everything ``build_rig`` would refuse in ``settings`` before opening an instrument,
    checked without opening one: the settings (backends, option keys, types) and the
    virtual AFM's ``plant`` overrides. Raises InputError naming the key."""
    from afm_lab.sim.plant.config import plant_config_from

    settings.validate()
    plant_config_from(settings.plant, settings.seed)


def build_rig(settings: RigSettings | None = None, clock=None) -> Rig:
    """The rig the settings describe, every instrument opened with ``open_instrument``
    on its backend. Simulated instruments share one ``VirtualAFM`` (config from
    ``settings.plant``), built only when one is simulated.

    The clock is ``clock`` if given, else ``VirtualClock`` for ``settings.clock ==
    "virtual"`` (only allowed when every instrument is simulated) and ``WallClock``
    otherwise. Raises ``DriverMissing`` (no NI runtime), ``InstrumentError`` or
    ``InputError`` (a bad option); anything already opened is closed again first.

    A rig mixing ``visa`` with ``sim`` instruments is built as asked, with a warning: the
    simulated ones run a local virtual AFM, not the one behind the VISA servers. The
    coarse ``positioner`` is opened on the simulated backend when the rig has a plant
    (no hardware backend has one); a rig without simulated instruments has neither.
    ``safe_state`` and the withdraw settings come from ``settings``.
    """
    settings = settings if settings is not None else RigSettings()
    settings.validate()
    if clock is None:
        virtual = settings.clock == "virtual" and settings.all_sim
        clock = VirtualClock() if virtual else WallClock()
    chosen = {name: getattr(settings, name) for name in INSTRUMENT_BACKENDS}
    plant = None
    if any(inst.backend == "sim" for inst in chosen.values()):
        from afm_lab.sim.plant.config import plant_config_from
        from afm_lab.sim.plant.virtual_afm import VirtualAFM

        plant = VirtualAFM(plant_config_from(settings.plant, settings.seed), clock)
    opened: dict[str, Any] = {}  # instrument name -> backend object (each meets its protocol)
    try:
        for name in INSTRUMENTS:
            if name in chosen:
                inst = chosen[name]
                opened[name] = open_instrument(inst.backend, name, inst.resource_for(name), inst.options,
                                               clock=clock, plant=plant)
            elif plant is not None:  # the positioner moves the virtual AFM's sample
                opened[name] = open_instrument("sim", name, f"sim-{name}", clock=clock, plant=plant)
    except BaseException:
        _close_all(opened)
        raise
    backends = {inst.backend for inst in chosen.values()}
    if {"visa", "sim"} <= backends:
        logging.getLogger("afm_lab.instruments").warning(
            "rig mixes visa and sim instruments: the sim ones drive a local virtual AFM, not the "
            "one behind the VISA resources (set [rig.daq] backend = \"visa\" for serve-sim's DAQ)")
    label = backends.pop() if len(backends) == 1 else ", ".join(
        f"{n}={inst.backend}" for n, inst in chosen.items())
    return Rig(
        generator=opened["generator"], digitizer=opened["digitizer"], daq=opened["daq"], clock=clock,
        backend=label, plant=plant, positioner=opened.get("positioner"), **_rig_safety(settings))


def _visa_runtime() -> tuple[bool, str]:
    """pyvisa plus a VISA library: pyvisa-py (pure Python) is enough for TCPIP sockets."""
    if importlib.util.find_spec("pyvisa") is None:
        return False, "pyvisa not installed"
    if importlib.util.find_spec("pyvisa_py") is None:
        return False, "pyvisa installed, no pyvisa-py (needs NI-VISA)"
    return True, "pyvisa + pyvisa-py importable"


def _runtime_status(backend: str, module_name: str) -> tuple[bool, bool, str]:
    """(importable, runtime_present, detail) without opening anything."""
    if backend == "sim":
        return True, True, "always available"
    if importlib.util.find_spec(module_name) is None:
        if backend == "visa":
            ok, detail = _visa_runtime()
            return False, ok, f"backend module not installed; {detail}"
        return False, False, "backend module not installed"
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - report, never crash the listing
        return False, False, f"import failed: {exc}"
    probe = getattr(module, "runtime_present", None)
    if probe is not None:
        try:
            ok = bool(probe())
        except Exception as exc:  # noqa: BLE001
            return True, False, f"runtime check failed: {exc}"
        return True, ok, "runtime found" if ok else "driver runtime not found"
    if backend == "visa":
        return (True, *_visa_runtime())
    return True, False, "no runtime check"


def backend_table() -> list[dict]:
    """One row per (backend, instrument) of the registry: ``backend``, ``instrument``,
    ``module``, ``class``, ``runtime``, ``importable``, ``runtime_present``, ``detail``."""
    rows = []
    for backend, info in BACKENDS.items():
        for instrument in info.instruments:
            module_name, class_name = factory_path(backend, instrument)
            importable, present, detail = _runtime_status(backend, module_name)
            rows.append({
                "backend": backend,
                "instrument": instrument,
                "module": module_name,
                "class": class_name,
                "runtime": info.runtime,
                "importable": importable,
                "runtime_present": present,
                "detail": detail,
            })
    return rows
