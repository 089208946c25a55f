"""The one registry of instrument backends: name, label, and the factory of each
instrument it has.

Settings validate against it, the rig builder opens instruments through it
(``instruments.rig.open_instrument``), the CLI takes its ``--backend`` choices from it and
the GUI its backend list and labels. Factories are ``"module:Class"`` strings so that a
backend's module (and its vendor driver, or the simulator) is imported only when an
instrument of that backend is built.

Every factory has the one constructor shape of the backend contract
(``instruments.base``): ``Class(resource, options, *, clock=..., plant=...)``.
"""

from __future__ import annotations

from dataclasses import dataclass

from afm_lab.errors import InputError

#: The instruments of a rig, in the order they are opened (and listed).
INSTRUMENTS: tuple[str, ...] = ("generator", "digitizer", "daq", "positioner")


@dataclass(frozen=True)
class BackendInfo:
    """One backend: ``name`` (``--backend``), ``label`` (GUI, status bar), ``runtime``
    (the driver stack it needs), ``factories``: instrument -> ``"module:Class"`` and
    ``option_keys``: instrument -> the keys its ``options`` table may hold (a rig file
    is checked against them when it is loaded, before any instrument is opened; each
    constructor refuses the same unknown keys, tests/test_bad_files.py compares them)."""

    name: str
    label: str
    runtime: str
    factories: dict[str, str]
    option_keys: dict[str, tuple[str, ...]]

    @property
    def instruments(self) -> tuple[str, ...]:
        return tuple(i for i in INSTRUMENTS if i in self.factories)


#: nimi-python session options (NI-FGEN, NI-SCOPE) and the options every VISA backend takes.
_NI_SESSION_OPTIONS = ("range_check", "query_instr_status", "cache", "simulate", "record_coercions", "driver_setup",
                       "interchange_check")
_VISA_OPTIONS = ("visa_library", "timeout_s", "reset")

BACKENDS: dict[str, BackendInfo] = {
    "sim": BackendInfo("sim", "virtual AFM (simulated instruments)", "virtual AFM", {
        "generator": "afm_lab.instruments.sim_fgen:SimFgen",
        "digitizer": "afm_lab.instruments.sim_scope:SimScope",
        "daq": "afm_lab.instruments.sim_daq:SimDaq",
        "positioner": "afm_lab.instruments.sim_positioner:SimPositioner",
    }, {"generator": ("memory_samples",), "digitizer": (), "daq": (), "positioner": ()}),
    "ni": BackendInfo("ni", "NI PXI (PXI-5421, PXI-5122, PXI-6221)", "NI-FGEN / NI-SCOPE / NI-DAQmx", {
        "generator": "afm_lab.instruments.ni_fgen:NiFgen",
        "digitizer": "afm_lab.instruments.ni_scope:NiScope",
        "daq": "afm_lab.instruments.ni_daq:NiDaq",
    }, {"generator": _NI_SESSION_OPTIONS, "digitizer": _NI_SESSION_OPTIONS, "daq": ("ai_range_v", "z_readback")}),
    "visa": BackendInfo("visa", "benchtop over VISA (33500B AWG, InfiniiVision X scope, U2300A DAQ)", "VISA (pyvisa)", {
        "generator": "afm_lab.instruments.visa_awg:VisaAwg",
        "digitizer": "afm_lab.instruments.visa_scope:VisaScope",
        "daq": "afm_lab.instruments.visa_daq:VisaDaq",
    }, {"generator": _VISA_OPTIONS + ("text_upload",), "digitizer": _VISA_OPTIONS,
        "daq": _VISA_OPTIONS + ("ai_range_v",)}),
}

BACKEND_NAMES: tuple[str, ...] = tuple(BACKENDS)


def backend_info(name: str) -> BackendInfo:
    """The registry entry of ``name``; InputError for an unknown backend."""
    try:
        return BACKENDS[name]
    except (KeyError, TypeError):
        raise InputError("backend", name, f"one of {list(BACKENDS)}") from None


def backends_for(instrument: str) -> tuple[str, ...]:
    """The backends that have ``instrument``."""
    return tuple(n for n, b in BACKENDS.items() if instrument in b.factories)


def factory_path(backend: str, instrument: str) -> tuple[str, str]:
    """(module, class) of ``instrument`` on ``backend``; InputError when it has none."""
    info = backend_info(backend)
    if instrument not in info.factories:
        raise InputError(f"{instrument}.backend", backend, f"one of {list(backends_for(instrument))}")
    module, _, cls = info.factories[instrument].partition(":")
    return module, cls
