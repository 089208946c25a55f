"""One exception hierarchy for the whole package.

Operator input that breaks a limit raises ``LimitExceeded`` (or ``InputError`` for input
that is malformed rather than out of range) *before* anything reaches an instrument.
Instrument backends raise the ``InstrumentError`` family. The CLI turns ``InputError`` into
exit status 2 with the one-line message.
"""

from __future__ import annotations

import os
from pathlib import Path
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

    def __reduce__(self):
        # Picklable with its fields (a refusal travels back from the Z loop's process).
        return (type(self), (self.field, self.value, self.limit, self.detail))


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
        self.instrument = instrument
        what = f" for the {instrument}" if instrument else ""
        super().__init__(
            f"the {runtime} driver runtime{what} is not installed (Python package "
            f"'{package}' cannot reach it); install {runtime} from NI, or run with "
            f"--backend sim to use the virtual AFM"
        )

    def __reduce__(self):
        return (type(self), (self.runtime, self.package, self.instrument))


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
        self.what = what
        msg = f"{holder} holds {what or 'the ' + resource}"
        if requester:
            msg += f" ({requester} cannot start)"
        super().__init__(msg)

    def __reduce__(self):
        return (type(self), (self.resource, self.holder, self.requester, self.what))


class ReadbackUnavailable(InstrumentError):
    """The instrument cannot say what it is doing now (e.g. a DAQ output not written since
    the session opened on a device without an internal read-back channel)."""


class InputFileError(InputError):
    """An input file cannot be used: missing, a folder, unreadable, not the expected
    format, or its contents break a limit. ``field`` is the option that named the file
    (``--config``, ``file``), ``value`` the path, ``limit`` what was expected and
    ``detail`` what was found. One line: ``"--config='a.toml' cannot be used: needs
    valid TOML (found binary data)"``; exit status 2 like every InputError."""

    def __init__(self, field: str, path: Any, limit: str, detail: str = "") -> None:
        super().__init__(field, str(path), limit, detail)
        # "out of range" (InputError's wording) does not fit a file
        msg = f"{field}={str(path)!r} cannot be used: needs {limit}"
        self.args = (msg + (f" ({detail})" if detail else ""),)

    def __str__(self) -> str:
        return str(self.args[0])

    @classmethod
    def check_path(cls, path: str | os.PathLike, field: str, expected: str) -> Path:
        """``path`` as a Path if it names a readable regular file; else InputFileError
        naming ``field``, the path, ``expected`` (what the file should be) and what is
        there instead (nothing, a folder, a path under a file, no read permission)."""
        p = Path(path)
        try:
            p.stat()
        except FileNotFoundError:
            raise cls(field, p, expected, "no such file") from None
        except NotADirectoryError:
            raise cls(field, p, expected, "a part of the path is a file, not a folder") from None
        except OSError as exc:
            raise cls(field, p, expected, exc.strerror or type(exc).__name__) from None
        if p.is_dir():
            raise cls(field, p, expected, "it is a folder")
        if not p.is_file():
            raise cls(field, p, expected, "not a regular file")
        if not os.access(p, os.R_OK):
            raise cls(field, p, expected, "no read permission")
        return p

    @classmethod
    def read_bytes(cls, path: str | os.PathLike, field: str, expected: str, max_bytes: int) -> bytes:
        """The bytes of the file ``path`` (``check_path``), refused when larger than
        ``max_bytes`` (before reading) or when reading fails."""
        p = cls.check_path(path, field, expected)
        try:
            size = p.stat().st_size
            if size > max_bytes:
                raise cls(field, p, f"{expected} of at most {max_bytes} bytes", f"{size} bytes")
            return p.read_bytes()
        except OSError as exc:
            raise cls(field, p, expected, exc.strerror or type(exc).__name__) from None

    @classmethod
    def from_error(cls, field: str, path: str | os.PathLike, expected: str, exc: BaseException) -> "InputFileError":
        """The InputFileError for an exception a parser raised on the file's contents:
        its first line is the detail (the exception type when it has no message)."""
        text = str(exc).strip()
        detail = text.splitlines()[0] if text else type(exc).__name__
        return cls(field, path, expected, detail)
