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
import socket
import threading

from afm_lab.errors import InputError, InstrumentError, InstrumentTimeout, NotConnected
from afm_lab.instruments.backend_options import check_options, check_resource, flag, positive_seconds
from afm_lab.instruments.base import Closing

#: Errors drained per check at most (an instrument's queue is 20-30 deep).
_MAX_DRAIN = 64
#: Resynchronization: how long the input must stay quiet to count as drained (s, at
#: most the I/O timeout), and how many stale lines may come before the marker's answer.
_DRAIN_QUIET_S = 0.05
_MAX_STALE_LINES = 1000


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


def _raw_socket(rm, session) -> socket.socket | None:
    """The TCP socket under a pyvisa-py raw-socket session (None for another VISA
    library), used to notice a peer that has closed the connection."""
    try:
        sock = rm.visalib.sessions[session.session].interface
    except Exception:  # noqa: BLE001 - another VISA library
        return None
    return sock if isinstance(sock, socket.socket) else None


def _socket_closed(sock: socket.socket) -> bool:
    """True when the peer has closed or reset the connection (peeks, consumes nothing)."""
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return True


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

    Stale replies: after a query timed out or was answered with something unexpected
    (``mark_stale``), the answer may still arrive and would be read as the next one.
    The next exchange therefore resynchronizes first: it discards the input until it
    has been quiet for 50 ms, then sends the marker query (``*IDN?`` once the identity
    is known, ``set_marker``) and discards lines until the marker's own answer arrives
    (InstrumentTimeout if it does not, and the session stays stale).

    A dead peer (connection closed, reset or refused): with pyvisa-py the socket is
    peeked before every exchange and after a timeout, so a closed connection raises
    ``InstrumentError`` ("connection closed") at the next exchange, or at the latest
    one I/O timeout (``timeout_s``) into an exchange that was waiting for an answer
    (pyvisa-py itself waits out the timeout on a closed socket); the session is then
    closed, later calls raise ``NotConnected`` at once.
    """

    def __init__(self, resource: str, visa_library: str = "", timeout_s: float = 5.0,
                 resource_manager=None, log=None) -> None:
        self.resource = resource
        self.lock = threading.RLock()
        self._rm, self._session = open_resource(resource, visa_library, timeout_s, resource_manager)
        self._log = log
        self.timeout_s = float(timeout_s)
        self._sock = _raw_socket(self._rm, self._session)
        self._stale = False
        self._marker: tuple[str, str] = ("*OPC?", "1")
        self._markers_unanswered = 0  # marker queries sent whose answer has not been read

    def set_marker(self, query: str, answer: str) -> None:
        """The query whose known ``answer`` ends a resynchronization (``*IDN?`` and the
        identity: no stale reply other than an identity can be taken for it)."""
        self._marker = (query, answer)

    def mark_stale(self) -> None:
        """The input may hold a reply nobody read: resynchronize before the next exchange."""
        self._stale = True

    @property
    def stale(self) -> bool:
        return self._stale

    @property
    def is_open(self) -> bool:
        return self._session is not None

    def _s(self):
        if self._session is None:
            raise NotConnected(f"VISA resource {self.resource!r} is closed")
        return self._session

    def _ready(self, what: str):
        """The session for the next exchange: the peer checked, stale input discarded."""
        session = self._s()
        self._check_alive(what)
        if self._stale:
            self._resync(session, what)
        return session

    def _check_alive(self, what: str) -> None:
        """InstrumentError (and the session closed) when the peer closed the connection."""
        if self._sock is not None and _socket_closed(self._sock):
            self.close()
            raise InstrumentError(f"{self.resource}: {what!r} failed: connection closed by the instrument")

    def _resync(self, session, what: str) -> None:
        """Discard stale input: drain until quiet, then send the marker query and read
        until the answers of every marker still unanswered (an earlier resync's that
        timed out, and this one's) have arrived."""
        pyvisa = _import_pyvisa()
        timeout_ms = session.timeout
        try:
            session.timeout = max(1, int(round(min(_DRAIN_QUIET_S, self.timeout_s) * 1000)))
            for _ in range(_MAX_STALE_LINES):
                try:
                    stale = session.read_raw()
                except pyvisa.errors.VisaIOError:
                    break  # quiet: drained
                text = stale.decode("ascii", "replace").strip()
                if text == self._marker[1] and self._markers_unanswered > 0:
                    self._markers_unanswered -= 1  # an earlier resync's marker, answered late
                self._note("< (stale, discarded) " + text[:60])
            session.timeout = timeout_ms
            query, answer = self._marker
            self._note("> " + query + " (resync)")
            session.write(query)
            self._markers_unanswered += 1
            for _ in range(_MAX_STALE_LINES):
                line = session.read().strip()
                if line == answer:
                    self._markers_unanswered -= 1
                    if self._markers_unanswered == 0:
                        self._stale = False
                        return
                    continue
                self._note("< (stale, discarded) " + line[:60])
        except Exception as exc:  # noqa: BLE001 - pyvisa raises several types here
            self._check_alive(what)
            raise self._translate(exc, f"{self._marker[0]} (resynchronizing before {what})") from None
        finally:
            session.timeout = timeout_ms
        raise InstrumentError(f"{self.resource}: no answer {self._marker[1]!r} to {self._marker[0]!r} among "
                              f"{_MAX_STALE_LINES} lines (resynchronizing before {what!r})")

    def _failed(self, exc: Exception, what: str) -> Exception:
        """The afm_lab error for a failed exchange; a timeout leaves the input stale,
        a closed peer raises at once."""
        self._check_alive(what)
        self._stale = True
        return self._translate(exc, what)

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
        session = self._ready(command)
        self._note("> " + command)
        try:
            session.write(command)
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._failed(exc, command) from None

    @_locked
    def query(self, command: str) -> str:
        session = self._ready(command)
        self._note("> " + command)
        try:
            answer = session.query(command).strip()
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._failed(exc, command) from None
        self._note("< " + answer)
        return answer

    @_locked
    def write_block(self, header: str, values, datatype: str, big_endian: bool) -> None:
        """``header`` followed by an IEEE 488.2 definite-length block of ``values``."""
        session = self._ready(header)
        self._note(f"> {header}<block of {len(values)} {datatype}>")
        try:
            session.write_binary_values(header, values, datatype=datatype, is_big_endian=big_endian)
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._failed(exc, header) from None

    @_locked
    def write_block_bytes(self, header: str, payload: bytes) -> None:
        """``header`` + an IEEE 488.2 definite-length block of ``payload`` (bytes already in
        the instrument's order) + the terminator, in one raw write (no per-value packing)."""
        session = self._ready(header)
        self._note(f"> {header}<block of {len(payload)} bytes>")
        digits = str(len(payload)).encode("ascii")
        message = b"".join((header.encode("ascii"), b"#", str(len(digits)).encode("ascii"), digits, payload, b"\n"))
        try:
            session.write_raw(message)
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._failed(exc, header) from None

    @_locked
    def query_block(self, command: str, datatype: str, big_endian: bool):
        """The definite-length block answering ``command`` as a numpy array."""
        import numpy as np

        session = self._ready(command)
        self._note("> " + command)
        try:
            data = session.query_binary_values(command, datatype=datatype, is_big_endian=big_endian,
                                               container=np.array)
        except (NotConnected, InstrumentError):
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._failed(exc, command) from None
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
                errs = self.errors()  # resynchronizes first: the late answer is discarded
            except NotConnected:
                raise
            except InstrumentError:
                errs = []
            if errs:
                raise InstrumentError(f"{self.resource}: {command!r} failed: {'; '.join(errs)}") from None
            raise timeout
        try:
            return float(answer)
        except ValueError:
            self._stale = True  # maybe an earlier query's late answer: ours may follow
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
                self._stale = True  # not an error entry: a stale reply, ours may follow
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
    ``*IDN?`` (``idn``; an answer that is not an identity, such as a server's "connection
    limit reached" line, is an InstrumentError quoting it), sends ``*RST;*CLS`` when
    ``reset``, else ``*CLS`` (errors queued before this session are not taken for its
    own), runs ``setup()`` (the backend's own configuration commands), checks the error
    queue, and closes the session again if any of that fails. The identity is the
    session's resynchronization marker (``ScpiSession.set_marker``). ``kind`` names the instrument in messages;
    ``opts`` are the checked options (``visa_options``)."""

    kind = "instrument"

    def __init__(self, resource: str, opts: dict, *, resource_manager=None, log=None, setup=None) -> None:
        self.resource = check_resource(resource, type(self).__name__)
        self.options = dict(opts)  # as opened (a Z loop's process opens its own session with them)
        self._timeout_s = float(opts["timeout_s"])
        self._io = ScpiSession(resource, opts["visa_library"], self._timeout_s, resource_manager, log)
        try:
            self.idn = self._io.query("*IDN?")
            if self.idn.count(",") < 3:  # IEEE 488.2: maker,model,serial,firmware
                raise InstrumentError(f"{resource}: *IDN? answered {self.idn[:200]!r}, not an identity")
            self._io.set_marker("*IDN?", self.idn)
            self._io.write("*RST;*CLS" if opts["reset"] else "*CLS")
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
