"""What the three NI backends share: lazy driver import, runtime detection, and the ONE
place where NI driver exceptions become afm_lab errors.

The NI Python packages (``nifgen``, ``niscope``, ``nidaqmx``) import fine without the NI
driver runtimes; what fails is opening a session. Measured with nifgen/niscope 1.5.0 and
nidaqmx 1.7.0 on a machine without the runtimes:

* ``nifgen.Session("PXI1Slot2")`` -> ``nifgen.errors.DriverNotInstalledError``
  ("The NI-FGEN runtime could not be loaded ...");
* ``niscope.Session(...)`` -> ``niscope.errors.DriverNotInstalledError``;
* ``nidaqmx.Task()`` -> ``nidaqmx.errors.DaqNotFoundError``
  ("Could not find an installation of NI-DAQmx ...").

:func:`driver_errors` turns those (and ``UnsupportedConfigurationError``, raised on
platforms NI does not support) into :class:`afm_lab.errors.DriverMissing`, whose message
names the runtime and suggests ``--backend sim``. Driver timeouts become
``InstrumentTimeout``; every other driver error becomes ``InstrumentError`` carrying the
driver's code and text. Exceptions are matched by class NAME in the driver's ``errors``
namespace, so the test fakes (which copy those names) go through the same path.
"""

from __future__ import annotations

import contextlib
import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Iterator

from afm_lab.errors import DriverMissing, InstrumentError, InstrumentTimeout, NotConnected
from afm_lab.instruments.backend_options import check_options
from afm_lab.instruments.base import Closing


@dataclass(frozen=True)
class NiDriver:
    """One NI driver: Python package, runtime name (as NI spells it) and instrument."""

    package: str
    runtime: str
    instrument: str


NIFGEN = NiDriver("nifgen", "NI-FGEN", "NI PXI-5421 waveform generator")
NISCOPE = NiDriver("niscope", "NI-SCOPE", "NI PXI-5122 digitizer")
NIDAQMX = NiDriver("nidaqmx", "NI-DAQmx", "NI PXI-6221 DAQ card")

#: Exception class names (in ``<package>.errors``) that mean "the runtime is absent".
_MISSING_RUNTIME_ERRORS = frozenset(
    {"DriverNotInstalledError", "UnsupportedConfigurationError", "DaqNotFoundError",
     "DaqNotSupportedError"}
)

#: Driver status codes that mean "timed out".
#: -1074126845: IVI_ERROR_MAX_TIME_EXCEEDED (NI-SCOPE fetch/read, NI-FGEN waits);
#: -200284 SAMPLES_NOT_YET_AVAILABLE, -200474 OPERATION_TIMED_OUT,
#: -200221 TIMEOUT_EXCEEDED (NI-DAQmx).
TIMEOUT_CODES = frozenset({-1074126845, -200284, -200474, -200221})


#: Keys of nimi-python's session ``options`` dict (``nifgen.Session(options=...)``,
#: ``niscope.Session(options=...)``), as its ``convert_init_with_options_dictionary`` maps
#: them (checked against the installed packages in tests/test_ni_real_packages.py).
NI_SESSION_OPTIONS = ("range_check", "query_instr_status", "cache", "simulate",
                      "record_coercions", "driver_setup", "interchange_check")


def session_options(options: dict | None, what: str) -> dict:
    """The nimi-python session options in ``options`` (a rig file's ``options`` table);
    InputError naming an unknown key and the allowed ones."""
    checked = check_options(options, dict.fromkeys(NI_SESSION_OPTIONS), what)
    return {k: v for k, v in checked.items() if v is not None}


def load_driver(driver: NiDriver) -> ModuleType:
    """Import the driver's Python package on first use.

    Raises ``DriverMissing`` when the package itself is not installed.
    """
    try:
        return importlib.import_module(driver.package)
    except ImportError as exc:
        raise DriverMissing(driver.runtime, driver.package, driver.instrument) from exc


def _error_code(exc: BaseException) -> int | None:
    for attr in ("code", "error_code"):
        code = getattr(exc, attr, None)
        if isinstance(code, int):
            return code
    return None


def translate(driver: NiDriver, exc: BaseException, operation: str) -> Exception:
    """The afm_lab error for a driver exception raised during ``operation``."""
    names = {cls.__name__ for cls in type(exc).__mro__}
    if names & _MISSING_RUNTIME_ERRORS:
        return DriverMissing(driver.runtime, driver.package, driver.instrument)
    code = _error_code(exc)
    text = " ".join(str(exc).split())  # the driver's text is multi-line; keep one line
    if code in TIMEOUT_CODES:
        return InstrumentTimeout(f"{driver.runtime} {operation} timed out: {text}")
    return InstrumentError(f"{driver.runtime} {operation} failed: {text}")


def _driver_error_types(module: ModuleType) -> tuple[type[BaseException], ...]:
    errors = getattr(module, "errors", None)
    base = getattr(errors, "Error", None)
    return (base,) if isinstance(base, type) else ()


@contextlib.contextmanager
def driver_errors(driver: NiDriver, module: ModuleType, operation: str) -> Iterator[None]:
    """Run driver calls; turn the driver's exceptions into afm_lab errors (see module doc)."""
    types = _driver_error_types(module)
    try:
        yield
    except types as exc:  # type: ignore[misc]
        raise translate(driver, exc, operation) from exc


def runtime_present(driver: NiDriver) -> bool:
    """True when the driver's Python package imports AND its runtime library loads.

    No session is opened and no instrument is touched. nimi-python exposes the runtime
    loader only as ``<package>._library_singleton.get()`` (it raises
    ``DriverNotInstalledError``); nidaqmx answers through the public
    ``nidaqmx.system.System.local().driver_version``.
    """
    try:
        load_driver(driver)
    except DriverMissing:
        return False
    try:
        if driver is NIDAQMX:
            importlib.import_module("nidaqmx.system").System.local().driver_version
        else:
            importlib.import_module(f"{driver.package}._library_singleton").get()
    except Exception:  # noqa: BLE001 - any failure to load means "not usable"
        return False
    return True


class NiSessionBackend(Closing):
    """Plumbing of the backends that hold one nimi-python session (``NiFgen``,
    ``NiScope``): ``_call(operation)`` wraps a driver call so its errors become afm_lab
    errors (``driver_errors``); ``_open()`` is the session, or ``NotConnected`` once
    closed. Subclasses set ``_driver`` and, in ``__init__``, ``resource``, ``_drv``
    (the driver module) and ``_session``."""

    _driver: NiDriver

    def _call(self, operation: str):
        return driver_errors(self._driver, self._drv, operation)

    def _open(self):
        if self._session is None:
            raise NotConnected(f"{self._driver.runtime} session {self.resource!r} is closed")
        return self._session
