"""What the VISA backends share: opening a pyvisa session on a raw socket, translating
pyvisa errors, draining the instrument's SCPI error queue, numeric queries, and the
open / closed life cycle of a backend (``ScpiBackend``: identify, reset, set up, check;
``NotConnected`` once closed).

pyvisa is imported lazily, so afm_lab works without it until a ``visa`` backend is
chosen. The VISA library is ``visa_library`` if given (``"@py"`` is pyvisa-py), else
pyvisa's default, falling back to pyvisa-py when no vendor VISA is installed.
"""

from __future__ import annotations

import functools
import threading

from afm_lab.errors import InputError, InstrumentError, InstrumentTimeout, NotConnected
from afm_lab.instruments.backend_options import check_options, check_resource, flag, positive_seconds
from afm_lab.instruments.base import Closing

#: Errors drained per check at most (an instrument's queue is 20-30 deep).
_MAX_DRAIN = 64


def _import_pyvisa():
    try:
        import pyvisa
    except ImportError:
        raise InstrumentError(
            "the visa backend needs the Python packages pyvisa and pyvisa-py "
            "(pip install pyvisa pyvisa-py), or run with --backend sim") from None
    return pyvisa


def visa_runtime_present() -> bool:
    """True when pyvisa and a VISA library for it (pyvisa-py, or a vendor VISA that
    pyvisa finds) are installed; nothing is opened."""
    import importlib.util

    if importlib.util.find_spec("pyvisa") is None:
        return False
    if importlib.util.find_spec("pyvisa_py") is not None:
        return True
    try:
        import pyvisa.util

        return bool(pyvisa.util.get_system_details().get("backends"))
    except Exception:  # noqa: BLE001 - a probe never raises
        return False


def open_resource(resource: str, visa_library: str = "", timeout_s: float = 5.0, resource_manager=None):
    """(resource_manager, session) for ``resource`` with ``\\n`` read/write terminations
    (raw SCPI sockets). Raises InstrumentError when it cannot connect.

    The resource manager is never closed here: pyvisa shares one resource-manager
    session between all its instances, so closing it would close the other backend's
    session too; closing a backend closes only its own session."""
    pyvisa = _import_pyvisa()
    rm = resource_manager
    if rm is None:
        try:
            rm = pyvisa.ResourceManager(visa_library) if visa_library else pyvisa.ResourceManager()
        except (OSError, ValueError) as exc:
            if visa_library:
                raise InstrumentError(f"VISA library {visa_library!r} is not available: {exc}") from None
            rm = pyvisa.ResourceManager("@py")
    try:
        session = rm.open_resource(resource, read_termination="\n", write_termination="\n",
                                   timeout=int(round(timeout_s * 1000)))
    except Exception as exc:  # noqa: BLE001 - pyvisa raises several types here
        raise InstrumentError(f"cannot open VISA resource {resource!r}: {exc}") from None
    if "SOCKET" in resource.upper():
        _set_nodelay(pyvisa, rm, session)
    return rm, session


def _set_nodelay(pyvisa, rm, session) -> bool:
    """Switch Nagle's algorithm off on a raw socket (best effort; True if it is off).

    Without it every "write, then query" pair waits for the peer's delayed ACK (about
    40 ms on Linux). NI-VISA has VI_ATTR_TCPIP_NODELAY on by default; pyvisa-py 0.8
    leaves it off and refuses to set it, so its socket is set directly."""
    const = pyvisa.constants
    try:
        session.set_visa_attribute(const.VI_ATTR_TCPIP_NODELAY, const.VI_TRUE)
        return True
    except Exception:  # noqa: BLE001 - not supported by this VISA library
        pass
    try:
        import socket

        sock = rm.visalib.sessions[session.session].interface
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return True
    except Exception:  # noqa: BLE001 - another VISA library: leave its default
        return False


def _locked(method):
    """Run a ``ScpiSession`` method under the session's lock (one exchange at a time)."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self.lock:
            return method(self, *args, **kwargs)

    return wrapper


class ScpiSession:
    """A pyvisa session with SCPI helpers that raise afm_lab errors.

    Thread-safe: every exchange (a write, a query's write and read, an error-queue
    drain) holds ``lock``, a re-entrant lock; a backend holds it around several
    exchanges that belong together (a setting and its ``SYST:ERR?`` check), so a Z-loop
    thread and a procedure's thread sharing one DAQ never read each other's answers.

    ``write``/``query``/``query_block``/``write_block`` translate pyvisa's errors
    (timeouts become ``InstrumentTimeout``, a lost connection ``InstrumentError``);
    ``check`` reads ``SYST:ERR?`` until ``0`` and raises ``InstrumentError`` listing the
    errors. ``log`` (if given) receives every line sent (``"> ..."``) and read (``"< ..."``).
    """

    def __init__(self, resource: str, visa_library: str = "", timeout_s: float = 5.0,
                 resource_manager=None, log=None) -> None:
        self.resource = resource
        self.lock = threading.RLock()
        self._rm, self._session = open_resource(resource, visa_library, timeout_s, resource_manager)
        self._log = log
        self.timeout_s = float(timeout_s)

    @property
    def is_open(self) -> bool:
        return self._session is not None

    def _s(self):
        if self._session is None:
            raise NotConnected(f"VISA resource {self.resource!r} is closed")
        return self._session

    def _translate(self, exc: Exception, what: str) -> Exception:
        pyvisa = _import_pyvisa()
        if isinstance(exc, pyvisa.errors.VisaIOError) and exc.error_code == pyvisa.constants.StatusCode.error_timeout:
            return InstrumentTimeout(f"{self.resource}: no answer to {what!r} within {self.timeout_s:g} s")
        return InstrumentError(f"{self.resource}: {what!r} failed: {exc}")

    def _note(self, text: str) -> None:
        if self._log is not None:
            self._log(text)

    @_locked
    def set_timeout(self, timeout_s: float) -> None:
        self._s().timeout = int(round(max(timeout_s, 0.001) * 1000))
        self.timeout_s = float(timeout_s)

    @_locked
    def write(self, command: str) -> None:
        self._note("> " + command)
        try:
            self._s().write(command)
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._translate(exc, command) from None

    @_locked
    def query(self, command: str) -> str:
        self._note("> " + command)
        try:
            answer = self._s().query(command).strip()
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._translate(exc, command) from None
        self._note("< " + answer)
        return answer

    @_locked
    def write_block(self, header: str, values, datatype: str, big_endian: bool) -> None:
        """``header`` followed by an IEEE 488.2 definite-length block of ``values``."""
        self._note(f"> {header}<block of {len(values)} {datatype}>")
        try:
            self._s().write_binary_values(header, values, datatype=datatype, is_big_endian=big_endian)
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._translate(exc, header) from None

    @_locked
    def write_block_bytes(self, header: str, payload: bytes) -> None:
        """``header`` + an IEEE 488.2 definite-length block of ``payload`` (bytes already in
        the instrument's order) + the terminator, in one raw write (no per-value packing)."""
        self._note(f"> {header}<block of {len(payload)} bytes>")
        digits = str(len(payload)).encode("ascii")
        message = b"".join((header.encode("ascii"), b"#", str(len(digits)).encode("ascii"), digits, payload, b"\n"))
        try:
            self._s().write_raw(message)
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._translate(exc, header) from None

    @_locked
    def query_block(self, command: str, datatype: str, big_endian: bool):
        """The definite-length block answering ``command`` as a numpy array."""
        import numpy as np

        self._note("> " + command)
        try:
            data = self._s().query_binary_values(command, datatype=datatype, is_big_endian=big_endian,
                                                 container=np.array)
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._translate(exc, command) from None
        self._note(f"< <block of {len(data)} {datatype}>")
        return data

    @_locked
    def query_float(self, command: str) -> float:
        """The number answering ``command``. InstrumentError for an answer that is not a
        number; when the instrument does not answer (a query it refused answers nothing)
        the errors it queued are raised as InstrumentError, else the InstrumentTimeout."""
        try:
            answer = self.query(command)
        except InstrumentTimeout as timeout:
            try:
                errs = self.errors()
            except InstrumentError:
                errs = []
            if errs:
                raise InstrumentError(f"{self.resource}: {command!r} failed: {'; '.join(errs)}") from None
            raise timeout
        try:
            return float(answer)
        except ValueError:
            raise InstrumentError(f"{self.resource}: {command!r} answered {answer[:60]!r}, not a number") from None

    @_locked
    def errors(self) -> list[str]:
        """Drain ``SYST:ERR?``; the entries other than ``0,...``."""
        out = []
        for _ in range(_MAX_DRAIN):
            entry = self.query("SYST:ERR?")
            code = entry.split(",", 1)[0].strip()
            try:
                if int(code) == 0:
                    break
            except ValueError:
                out.append(entry)
                break
            out.append(entry)
        return out

    @_locked
    def check(self, what: str) -> None:
        """Raise InstrumentError if the instrument queued errors (after ``what``)."""
        errs = self.errors()
        if errs:
            raise InstrumentError(f"{self.resource}: {what} failed: {'; '.join(errs)}")

    def close(self) -> None:  # not locked: closing may interrupt a thread waiting for an answer
        session, self._session = self._session, None
        if session is not None:
            try:
                session.close()
            except Exception:  # noqa: BLE001 - the connection may be gone already
                pass


#: Options every VISA backend takes (the rig file's ``options`` table), with defaults:
#: the VISA library ("" = pyvisa's default, falling back to pyvisa-py; "@py" = pyvisa-py),
#: the I/O timeout and whether to send ``*RST;*CLS`` on open.
VISA_OPTIONS = {"visa_library": "", "timeout_s": 5.0, "reset": True}


def visa_options(options: dict | None, extra: dict, what: str) -> dict:
    """``VISA_OPTIONS`` plus the backend's ``extra`` keys, updated with ``options`` and
    checked: InputError naming an unknown key (and the allowed ones) or a bad value."""
    opts = check_options(options, {**VISA_OPTIONS, **extra}, what)
    if not isinstance(opts["visa_library"], str):
        raise InputError(f"{what} options.visa_library", opts["visa_library"], "a string (\"@py\": pyvisa-py)")
    opts["timeout_s"] = positive_seconds(opts["timeout_s"], f"{what} options.timeout_s")
    flag(opts["reset"], f"{what} options.reset")
    return opts


class ScpiBackend(Closing):
    """Life cycle shared by the VISA backends: ``__init__`` opens the session, reads
    ``*IDN?`` (``idn``), sends ``*RST;*CLS`` when ``reset``, runs ``setup()`` (the
    backend's own configuration commands), checks the error queue, and closes the
    session again if any of that fails. ``kind`` names the instrument in messages;
    ``opts`` are the checked options (``visa_options``)."""

    kind = "instrument"

    def __init__(self, resource: str, opts: dict, *, resource_manager=None, log=None, setup=None) -> None:
        self.resource = check_resource(resource, type(self).__name__)
        self._timeout_s = float(opts["timeout_s"])
        self._io = ScpiSession(resource, opts["visa_library"], self._timeout_s, resource_manager, log)
        try:
            self.idn = self._io.query("*IDN?")
            if opts["reset"]:
                self._io.write("*RST;*CLS")
            if setup is not None:
                setup()
            self._io.check("open")
        except BaseException:
            self._io.close()
            raise

    def _check_open(self) -> None:
        if not self._io.is_open:
            raise NotConnected(f"{self.kind} {self.resource!r} is closed")

    def errors(self) -> list[str]:
        """Drain the instrument's error queue (``SYST:ERR?`` entries)."""
        self._check_open()
        return self._io.errors()

    def close(self) -> None:
        """Close the session (idempotent)."""
        self._io.close()
