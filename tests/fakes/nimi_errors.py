"""The ``errors`` module of a nimi-python driver (nifgen, niscope), for the fakes.

Each call makes new classes, so every fake driver has its own ``Error`` tree like the
real packages (an ``except nifgen.errors.Error`` never catches a NI-SCOPE error)."""

from __future__ import annotations

import types


def nimi_errors(runtime: str) -> types.SimpleNamespace:
    """Namespace with ``Error``, ``DriverError(code, description)`` (str "code: text")
    and ``DriverNotInstalledError`` for the driver named ``runtime`` ("NI-FGEN")."""

    class Error(Exception):
        __doc__ = f"Base error class for {runtime}"

    class DriverError(Error):
        def __init__(self, code, description):
            self.code = code
            self.description = description
            super().__init__(str(code) + ": " + description)

    class DriverNotInstalledError(Error):
        def __init__(self):
            super().__init__(f"The {runtime} runtime could not be loaded.")

    return types.SimpleNamespace(Error=Error, DriverError=DriverError,
                                 DriverNotInstalledError=DriverNotInstalledError)
