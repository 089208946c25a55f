"""Rig builders: the simulated rig (virtual AFM + simulated instruments) and a rig from
settings that chooses ``sim``, ``ni`` or ``visa`` per instrument.

Backends are imported lazily by module name, so a missing NI runtime or a VISA backend
that is not installed only matters when it is chosen (``DriverMissing`` /
``InstrumentError`` with one clear message) or listed (``backend_table``).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging

from afm_lab.clock import VirtualClock, WallClock
from afm_lab.config.settings import INSTRUMENT_BACKENDS, RigSettings
from afm_lab.errors import InstrumentError
from typing import TYPE_CHECKING

from afm_lab.instruments.base import Rig

if TYPE_CHECKING:  # the simulator is imported only when a simulated instrument is built
    from afm_lab.sim.plant.config import VirtualAFMConfig

#: (backend, instrument) -> (module, class, runtime name). Imported only when used.
BACKEND_CLASSES = {
    ("sim", "generator"): ("afm_lab.instruments.sim_fgen", "SimFgen", "virtual AFM"),
    ("sim", "digitizer"): ("afm_lab.instruments.sim_scope", "SimScope", "virtual AFM"),
    ("sim", "daq"): ("afm_lab.instruments.sim_daq", "SimDaq", "virtual AFM"),
    ("sim", "positioner"): ("afm_lab.instruments.sim_positioner", "SimPositioner", "virtual AFM"),
    ("ni", "generator"): ("afm_lab.instruments.ni_fgen", "NiFgen", "NI-FGEN"),
    ("ni", "digitizer"): ("afm_lab.instruments.ni_scope", "NiScope", "NI-SCOPE"),
    ("ni", "daq"): ("afm_lab.instruments.ni_daq", "NiDaq", "NI-DAQmx"),
    ("visa", "generator"): ("afm_lab.instruments.visa_awg", "VisaAwg", "VISA (pyvisa)"),
    ("visa", "digitizer"): ("afm_lab.instruments.visa_scope", "VisaScope", "VISA (pyvisa)"),
    ("visa", "daq"): ("afm_lab.instruments.visa_daq", "VisaDaq", "VISA (pyvisa)"),
}


def build_sim_rig(*, clock=None, seed: int = 0, config: VirtualAFMConfig | None = None,
                  plant: dict | None = None) -> Rig:
    """A complete simulated rig: ``VirtualAFM`` plant, ``SimFgen``, ``SimScope``,
    ``SimDaq`` and ``SimPositioner`` sharing one clock (``VirtualClock`` by default).

    The plant's configuration is ``config`` if given (it keeps its own ``seed``), else
    built from ``plant``, the same field overrides as a rig file's ``[rig.plant]`` table
    (``{"demo": True}`` turns the imperfections on), seeded with ``seed``: callers above
    the instruments layer describe the plant without importing the simulator.
    ``rig.plant`` is the ``VirtualAFM`` (ground truth only). Raises InputError for an
    unknown plant field.
    """
    from afm_lab.instruments.sim_daq import SimDaq
    from afm_lab.instruments.sim_fgen import SimFgen
    from afm_lab.instruments.sim_positioner import SimPositioner
    from afm_lab.instruments.sim_scope import SimScope
    from afm_lab.sim.plant.config import plant_config_from
    from afm_lab.sim.plant.virtual_afm import VirtualAFM

    clock = clock if clock is not None else VirtualClock()
    cfg = config if config is not None else plant_config_from(plant or {}, seed)
    plant = VirtualAFM(cfg, clock)
    return Rig(
        generator=SimFgen(plant),
        digitizer=SimScope(plant),
        daq=SimDaq(plant),
        clock=clock,
        backend="sim",
        plant=plant,
        positioner=SimPositioner(plant),
    )


def _import_backend(backend: str, instrument: str):
    module_name, class_name, runtime = BACKEND_CLASSES[(backend, instrument)]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        raise InstrumentError(
            f"the {backend} backend for the {instrument} ({module_name}) is not part of this "
            f"installation; run with --backend sim to use the virtual AFM") from None
    return getattr(module, class_name)


def build_rig(settings: RigSettings | None = None, clock=None) -> Rig:
    """The rig the settings describe. Simulated instruments share one ``VirtualAFM``
    (config from ``settings.plant``); hardware ones open their resource (``ni``, ``visa``).

    The clock is ``clock`` if given, else ``VirtualClock`` for ``settings.clock ==
    "virtual"`` (only allowed when every instrument is simulated) and ``WallClock``
    otherwise. Raises ``DriverMissing`` (no NI runtime) or ``InstrumentError``; anything
    already opened is closed again first.

    A rig mixing ``visa`` with ``sim`` instruments is built as asked, with a warning: the
    simulated ones run a local virtual AFM, not the one behind the VISA servers. A rig
    without simulated instruments has no ``plant`` and no coarse ``positioner``.
    """
    settings = settings if settings is not None else RigSettings()
    settings.validate()
    if clock is None:
        virtual = settings.clock == "virtual" and settings.all_sim
        clock = VirtualClock() if virtual else WallClock()
    plant = None
    if any(getattr(settings, n).backend == "sim" for n in INSTRUMENT_BACKENDS):
        from afm_lab.sim.plant.config import plant_config_from
        from afm_lab.sim.plant.virtual_afm import VirtualAFM

        plant = VirtualAFM(plant_config_from(settings.plant, settings.seed), clock)
    opened: dict[str, object] = {}
    try:
        for name in INSTRUMENT_BACKENDS:
            inst = getattr(settings, name)
            resource = inst.resource_for(name)
            if inst.backend == "sim":
                cls = _import_backend("sim", name)
                opened[name] = cls(plant, resource=resource)
            elif inst.backend == "ni":
                cls = _import_backend("ni", name)
                kwargs = {"clock": clock} if name == "generator" else {}
                opened[name] = cls(resource, dict(inst.options), **kwargs)
            else:
                cls = _import_backend("visa", name)
                kwargs = {"clock": clock} if name == "digitizer" else {}  # Record.t0_s on the rig's clock
                opened[name] = cls(resource, **kwargs, **dict(inst.options))
    except BaseException:
        for obj in opened.values():
            try:
                obj.close()
            except Exception:  # noqa: BLE001 - the first error is the one to report
                pass
        raise
    backends = {getattr(settings, n).backend for n in INSTRUMENT_BACKENDS}
    if {"visa", "sim"} <= backends:
        logging.getLogger("afm_lab.instruments").warning(
            "rig mixes visa and sim instruments: the sim ones drive a local virtual AFM, not the "
            "one behind the VISA resources (set [rig.daq] backend = \"visa\" for serve-sim's DAQ)")
    label = backends.pop() if len(backends) == 1 else ", ".join(
        f"{n}={getattr(settings, n).backend}" for n in INSTRUMENT_BACKENDS)
    return Rig(
        generator=opened["generator"],
        digitizer=opened["digitizer"],
        daq=opened["daq"],
        clock=clock,
        backend=label,
        plant=plant,
        positioner=_import_backend("sim", "positioner")(plant) if plant is not None else None,
    )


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
    """One row per (backend, instrument): ``backend``, ``instrument``, ``module``,
    ``class``, ``runtime``, ``importable``, ``runtime_present``, ``detail``."""
    rows = []
    for (backend, instrument), (module_name, class_name, runtime) in BACKEND_CLASSES.items():
        importable, present, detail = _runtime_status(backend, module_name)
        rows.append({
            "backend": backend,
            "instrument": instrument,
            "module": module_name,
            "class": class_name,
            "runtime": runtime,
            "importable": importable,
            "runtime_present": present,
            "detail": detail,
        })
    return rows
