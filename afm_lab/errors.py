"""One exception hierarchy for the whole package.

Operator input that breaks a limit raises ``LimitExceeded`` (or ``InputError`` for input
that is malformed rather than out of range) *before* anything reaches an instrument.
Instrument backends raise the ``InstrumentError`` family. The CLI turns ``InputError`` into
exit status 2 with the one-line message.
"""

from __future__ import annotations

from typing import Any


class AfmLabError(Exception):
    """Base class of every error afm_lab raises on purpose."""


class InputError(AfmLabError, ValueError):
    """A request is malformed or out of range.

    ``field`` names the offending input, ``value`` is what was given and ``limit`` says
    what is allowed (free text such as ``"|B| < 75"``). ``str(err)`` is one line.
    """

    def __init__(self, field: str, value: Any, limit: str, detail: str = "") -> None:
        self.field = field
        self.value = value
        self.limit = limit
        self.detail = detail
        msg = f"{field}={value!r} is out of range: {limit}"
        if detail:
            msg += f" ({detail})"
        super().__init__(msg)


class InstrumentError(AfmLabError):
    """Something went wrong talking to (or simulating) an instrument."""


class NotConnected(InstrumentError):
    """The instrument session is not open (or was closed)."""


class InstrumentTimeout(InstrumentError):
    """The instrument did not finish in the allowed time."""


class DriverMissing(InstrumentError):
    """The vendor driver runtime is not installed on this machine."""

    def __init__(self, runtime: str, package: str, instrument: str = "") -> None:
        self.runtime = runtime
        self.package = package
        what = f" for the {instrument}" if instrument else ""
        super().__init__(
            f"the {runtime} driver runtime{what} is not installed (Python package "
            f"'{package}' cannot reach it); install {runtime} from NI, or run with "
            f"--backend sim to use the virtual AFM"
        )


class LimitExceeded(InstrumentError, InputError):
    """A request breaks a hardware limit (output range, memory, sample quantum, ...)."""

    def __init__(self, field: str, value: Any, limit: str, detail: str = "") -> None:
        InputError.__init__(self, field, value, limit, detail)


class Cancelled(AfmLabError):
    """A procedure or acquisition was cancelled by the operator."""


class InstrumentBusy(AfmLabError):
    """An instrument is held by another job (``instruments.ownership``); nothing was sent.

    ``resource`` is what was asked for (``"digitizer"``), ``holder`` who holds it
    (``"the approach"``), ``requester`` who asked. ``str(err)`` is one line naming the
    holder: ``"the approach holds the digitizer (the acquisition cannot start)"``.
    """

    def __init__(self, resource: str, holder: str, requester: str = "", what: str = "") -> None:
        self.resource = resource
        self.holder = holder
        self.requester = requester
        msg = f"{holder} holds {what or 'the ' + resource}"
        if requester:
            msg += f" ({requester} cannot start)"
        super().__init__(msg)


class ReadbackUnavailable(InstrumentError):
    """The instrument cannot say what it is doing now (e.g. a DAQ output not written since
    the session opened on a device without an internal read-back channel)."""
