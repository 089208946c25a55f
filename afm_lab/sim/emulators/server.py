"""Threaded raw-socket SCPI servers (the "SOCKET" VISA resource, port 5025 style).

``ScpiServer`` serves one ``ScpiInstrument`` to up to ``max_clients`` clients at once
(default ``SCPI.max_clients``, one thread each). The instrument's state is shared; every
client has its own input framing and its own error queue (a session's ``SYST:ERR?`` and
``*CLS`` see only the errors its own messages caused, so a garbage line from one client
can never be taken by another as its own). A client over the limit is sent one line
(``ERROR: ... connection limit ...``) and closed, and the refusal is logged; before
refusing, the server drops the clients that have been silent for longer than
``idle_timeout_s`` (default ``SCPI.idle_timeout_s``; closed without a message, which
a waiting client would misread as an answer), so idle connections cannot lock the
port. A client that disconnects, also in the middle of a command or block, is closed
and forgotten. Any byte sequence is survivable: framing and parse faults become SCPI
errors, an exception in a handler becomes -200, and nothing a client sends can stop
the accept loop. ``pause()`` / ``resume()`` stall and release the execution of received
messages (fault injection: a server that stops answering for a while).

``SimInstrumentServers`` puts the AWG, the oscilloscope and the DAQ (error signal in,
Z command out) in front of one ``VirtualAFM``. By default the servers bind only to 127.0.0.1; another host is refused
(``InputError``) unless ``allow_remote`` is set.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import threading
import time

from afm_lab.clock import WallClock
from afm_lab.config.limits import SCPI
from afm_lab.errors import InputError, InstrumentError
from afm_lab.sim.emulators import awg as _awg
from afm_lab.sim.emulators import daq as _daq
from afm_lab.sim.emulators import scope as _scope
from afm_lab.sim.emulators.awg import Awg33500
from afm_lab.sim.emulators.daq import BenchtopDaq
from afm_lab.sim.emulators.errors import ScpiError
from afm_lab.sim.emulators.instrument import ScpiInstrument
from afm_lab.sim.emulators.parser import Fault, MessageFramer
from afm_lab.sim.emulators.scope import InfiniiVisionScope

log = logging.getLogger("afm_lab.sim.emulators")

DEFAULT_HOST = "127.0.0.1"
#: How often blocking socket calls wake up to look at the stop flag, seconds.
_POLL_S = 0.1
_RECV_BYTES = 1 << 20  # large: a 2 MB waveform block arrives in few calls
_AWG_MEMORY = max(m.memory_samples for m in _awg.MODELS.values())
#: Text part of one program message (outside blocks), bytes: a text upload of a full
#: arbitrary memory (``DATA:ARB`` values such as ``-0.12345678901234567,``: 24 bytes each).
MAX_MESSAGE_BYTES = 24 * _AWG_MEMORY + 4096
#: Largest block accepted: a full arbitrary memory of float32 values, with room to spare.
MAX_BLOCK_BYTES = 8 * _AWG_MEMORY + 1024


def is_loopback(host: str) -> bool:
    """True when ``host`` is a loopback address, or a name all of whose addresses are
    (address literals are decided without any name lookup)."""
    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except (socket.gaierror, UnicodeError):
        return False
    addrs = {info[4][0] for info in infos}
    return bool(addrs) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addrs)


def check_host(host: str, allow_remote: bool) -> None:
    """Raise InputError for a host that is not loopback unless ``allow_remote``."""
    if not isinstance(host, str) or not host:
        raise InputError("host", host, "a host name or address")
    if not allow_remote and not is_loopback(host):
        raise InputError("host", host, "a loopback address such as 127.0.0.1",
                         "serving the virtual AFM on the network needs --allow-remote")


def _peer_gone(sock: socket.socket) -> bool:
    """True when the peer has closed the connection (peeks, consumes nothing)."""
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, socket.timeout):
        return False
    except OSError:
        return True


def check_client_limits(max_clients, idle_timeout_s) -> None:
    """InputError unless ``max_clients`` is a whole number 1..1024 and ``idle_timeout_s``
    a finite number of seconds > 0."""
    if isinstance(max_clients, bool) or not isinstance(max_clients, int) or not 1 <= max_clients <= MAX_CLIENTS:
        raise InputError("max_clients", max_clients, f"a whole number 1 .. {MAX_CLIENTS}")
    if isinstance(idle_timeout_s, bool) or not isinstance(idle_timeout_s, (int, float)) \
            or not (math.isfinite(idle_timeout_s) and idle_timeout_s > 0):
        raise InputError("idle_timeout_s", idle_timeout_s, "a finite number of seconds > 0")


#: Most clients one port may be configured to serve (one thread each).
MAX_CLIENTS = 1024


class _Client:
    def __init__(self, sock: socket.socket, addr, errors) -> None:
        self.sock = sock
        self.addr = addr
        self.errors = errors  # this session's SCPI error queue
        self.thread: threading.Thread | None = None
        self.last_active_s = time.monotonic()


class ScpiServer:
    """One instrument on one TCP port. ``port=0`` picks a free port (see ``.port``).

    Use as a context manager or call ``start()`` / ``stop()``.
    """

    def __init__(self, instrument: ScpiInstrument, host: str = DEFAULT_HOST, port: int = 0,
                 allow_remote: bool = False, max_clients: int = SCPI.max_clients, name: str = "scpi",
                 idle_timeout_s: float = SCPI.idle_timeout_s) -> None:
        check_host(host, allow_remote)
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise InputError("port", port, "0 .. 65535 (0: any free port)")
        check_client_limits(max_clients, idle_timeout_s)
        self.instrument = instrument
        self.host = host
        self.port = port
        self.max_clients = int(max_clients)
        self.idle_timeout_s = float(idle_timeout_s)
        self.name = name
        self._running = threading.Event()  # cleared by pause()
        self._running.set()
        self._listener: socket.socket | None = None
        self._stop = threading.Event()
        self._accept_thread: threading.Thread | None = None
        self._clients: set[_Client] = set()
        self._lock = threading.Lock()
        self.connections = 0  # accepted so far
        self.refused = 0  # turned away (too many clients)
        self.dropped_idle = 0  # closed after idle_timeout_s to make room

    def pause(self) -> None:
        """Stop executing received messages (they wait, in order) until ``resume()``."""
        self._running.clear()

    def resume(self) -> None:
        """Execute the messages received while paused, and go on serving."""
        self._running.set()

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._clients)

    @property
    def bound_address(self) -> tuple[str, int]:
        """The address the listening socket is bound to."""
        if self._listener is None:
            raise InstrumentError(f"{self.name} server is not running")
        return self._listener.getsockname()[:2]

    def resource(self) -> str:
        """VISA resource string of this server (``TCPIP::host::port::SOCKET``)."""
        return f"TCPIP::{self.host}::{self.port}::SOCKET"

    def start(self) -> "ScpiServer":
        """Bind, listen and start accepting; raises InstrumentError if the port is taken."""
        if self._listener is not None:
            return self
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self.host, self.port))
            sock.listen(8)
        except OSError as exc:
            sock.close()
            raise InstrumentError(f"{self.name} server cannot listen on {self.host}:{self.port}: {exc}") from None
        sock.settimeout(_POLL_S)
        self._listener = sock
        self.port = sock.getsockname()[1]
        self._stop.clear()
        self.instrument.closing.clear()
        self._accept_thread = threading.Thread(target=self._accept_loop, name=f"{self.name}-accept", daemon=True)
        self._accept_thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop accepting, close every client and join the threads."""
        self._stop.set()
        self.instrument.closing.set()
        if self._accept_thread is not None:
            self._accept_thread.join(timeout_s)
        if self._listener is not None:
            self._listener.close()
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            try:
                client.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for client in clients:
            if client.thread is not None:
                client.thread.join(timeout_s)
        self._listener = None
        self._accept_thread = None

    def __enter__(self) -> "ScpiServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ threads
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            if not self._make_room():
                self._refuse(sock, addr)
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(_POLL_S)
            client = _Client(sock, addr, self.instrument.new_error_queue())
            client.thread = threading.Thread(target=self._serve, args=(client,), daemon=True,
                                             name=f"{self.name}-client-{self.connections}")
            with self._lock:
                self._clients.add(client)
                self.connections += 1
            client.thread.start()

    def _make_room(self) -> bool:
        """True when a new client fits, after dropping the clients silent for longer
        than ``idle_timeout_s`` if the port is full."""
        with self._lock:
            if len(self._clients) < self.max_clients:
                return True
            now = time.monotonic()
            idle = [c for c in self._clients if now - c.last_active_s > self.idle_timeout_s]
            for client in idle:
                self._clients.discard(client)
        for client in idle:
            self.dropped_idle += 1
            log.warning("%s server: dropped client %s, silent for %.0f s (idle timeout %g s), to make room",
                        self.name, client.addr, now - client.last_active_s, self.idle_timeout_s)
            try:
                client.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        return bool(idle)

    def _refuse(self, sock: socket.socket, addr) -> None:
        """Tell a client over the limit so in one line, close it and log it."""
        self.refused += 1
        message = (f"ERROR: {self.name} server on port {self.port}: connection limit of {self.max_clients} "
                   f"clients reached (a client silent for {self.idle_timeout_s:g} s is dropped to make room); "
                   "connection closed")
        log.warning("%s server: refused client %s: %d clients connected (the limit)", self.name, addr,
                    self.max_clients)
        try:
            sock.settimeout(_POLL_S)
            sock.sendall(message.encode("ascii") + b"\n")
        except OSError:
            pass
        finally:
            sock.close()

    def _serve(self, client: _Client) -> None:
        framer = MessageFramer(MAX_MESSAGE_BYTES, MAX_BLOCK_BYTES)
        inst = self.instrument
        try:
            while not self._stop.is_set():
                try:
                    data = client.sock.recv(_RECV_BYTES)
                except socket.timeout:
                    continue
                if not data:
                    return  # the client closed (maybe mid-message: the partial input is dropped)
                client.last_active_s = time.monotonic()
                for item in framer.feed(data):
                    if isinstance(item, Fault):
                        client.errors.push(ScpiError(item.code, item.detail))
                        continue
                    while not self._running.wait(_POLL_S):  # paused (fault injection)
                        if self._stop.is_set():
                            return
                    try:
                        response = inst.execute(item, gone=lambda: _peer_gone(client.sock), errors=client.errors)
                    except Exception as exc:  # noqa: BLE001 - keep serving whatever happened
                        client.errors.push(ScpiError(-200, f"internal: {type(exc).__name__}"))
                        response = b""
                    if response:
                        self._send(client, response)
                    client.last_active_s = time.monotonic()
        except OSError:
            return  # reset by the peer, or shut down by stop()
        finally:
            try:
                client.sock.close()
            except OSError:
                pass
            with self._lock:
                self._clients.discard(client)

    def _send(self, client: _Client, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                sent = client.sock.send(view)
            except socket.timeout:
                continue
            view = view[sent:]


class SimInstrumentServers:
    """The virtual AFM's AWG, oscilloscope and DAQ on three ports (``awg_port``,
    ``scope_port``, ``daq_port``; 0 = any free port). ``plant`` is a ``VirtualAFM`` (one
    on a ``WallClock`` is made from ``config`` when None); all three front that one plant.

    ``daq_port=None`` means ``SCPI.daq_port``, or any free port when ``awg_port`` and
    ``scope_port`` are both 0 (set-ups that ask for ephemeral ports get one for the DAQ
    too, so they never collide on the fixed default).

    ``awg_model`` / ``scope_model`` / ``daq_model``: the model each instrument is (its
    ``*IDN?``, channels and limits): keys of ``awg.MODELS`` (33509B .. 33522B),
    ``scope.MODELS`` (DSOX1102G, DSO-X 2024A, DSOX3024T ...), ``daq.MODELS`` (U2331A ...).
    ``max_clients`` / ``idle_timeout_s``: each port's connection limit and idle time
    (``ScpiServer``)."""

    def __init__(self, plant=None, host: str = DEFAULT_HOST, awg_port: int = SCPI.awg_port,
                 scope_port: int = SCPI.scope_port, allow_remote: bool = False, config=None,
                 daq_port: int | None = None, awg_model: str = _awg.DEFAULT_MODEL,
                 scope_model: str = _scope.DEFAULT_MODEL, daq_model: str = _daq.DEFAULT_MODEL,
                 max_clients: int = SCPI.max_clients, idle_timeout_s: float = SCPI.idle_timeout_s) -> None:
        for field, value, table in (("awg_model", awg_model, _awg.MODELS), ("scope_model", scope_model,
                                    _scope.MODELS), ("daq_model", daq_model, _daq.MODELS)):
            if value not in table:
                raise InputError(field, value, f"one of {sorted(table)}")
        check_host(host, allow_remote)
        check_client_limits(max_clients, idle_timeout_s)
        if daq_port is None:
            daq_port = 0 if awg_port == 0 and scope_port == 0 else SCPI.daq_port
        if plant is None:
            from afm_lab.sim.plant.virtual_afm import VirtualAFM

            # Lazy, without a pacer: a SCPI DAQ read integrates up to its own time, so the
            # error it answers is never older than the request (the pacer's published
            # state lagged the drift by ~1 s in tests/test_visa_daq.py).
            plant = VirtualAFM(config, WallClock(), pacer=False)
        self.plant = plant
        self.awg = Awg33500(plant, awg_model)
        self.scope = InfiniiVisionScope(plant, scope_model)
        self.daq = BenchtopDaq(plant, daq_model)
        limits = {"max_clients": max_clients, "idle_timeout_s": idle_timeout_s}
        self.awg_server = ScpiServer(self.awg, host, awg_port, allow_remote, name="awg", **limits)
        self.scope_server = ScpiServer(self.scope, host, scope_port, allow_remote, name="scope", **limits)
        self.daq_server = ScpiServer(self.daq, host, daq_port, allow_remote, name="daq", **limits)

    def _servers(self) -> tuple[ScpiServer, ...]:
        return (self.awg_server, self.scope_server, self.daq_server)

    def start(self) -> "SimInstrumentServers":
        """Start the three servers (all or none: a port that is taken stops the others)."""
        started = []
        try:
            for server in self._servers():
                server.start()
                started.append(server)
        except BaseException:
            for server in reversed(started):
                server.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the servers, switch the drive off, end the acquisition and stop the plant's
        pacer thread (the Z command keeps its value)."""
        for server in reversed(self._servers()):
            server.stop()
        self.daq.close()
        self.scope.close()
        self.awg.close()
        # The plant's pacer thread (wall clock) ends with the servers: left running, every
        # stopped server set kept integrating a plant nobody reads (tests ran dozens).
        close = getattr(self.plant, "close", None)
        if callable(close):
            close()

    @property
    def resources(self) -> dict[str, str]:
        """VISA resource strings: ``{"generator": ..., "digitizer": ..., "daq": ...}``."""
        return {"generator": self.awg_server.resource(), "digitizer": self.scope_server.resource(),
                "daq": self.daq_server.resource()}

    def __enter__(self) -> "SimInstrumentServers":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
