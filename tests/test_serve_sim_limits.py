"""serve-sim's connection limits and per-connection error queues: a client over the limit
is told so in one line and closed; idle clients are dropped to make room; one client's
garbage never shows in another's ``SYST:ERR?``. All traffic goes to 127.0.0.1."""

from __future__ import annotations

import logging
import socket
import time

import pytest

from afm_lab.config.limits import SCPI
from afm_lab.errors import InputError
from afm_lab.sim.emulators.server import ScpiServer, SimInstrumentServers

LOOPBACK = "127.0.0.1"
#: The fixture's idle timeout (s): long against one exchange on a loaded machine.
IDLE_S = 1.0


class Client:
    """Newline-terminated SCPI over a plain socket."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection((LOOPBACK, port), timeout=10.0)
        self.buf = b""

    def readline(self) -> str:
        while b"\n" not in self.buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed by the server")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return line.decode()

    def query(self, text: str) -> str:
        self.sock.sendall(text.encode() + b"\n")
        return self.readline()

    def closed_by_server(self) -> bool:
        try:
            return self.sock.recv(1) == b""
        except ConnectionResetError:
            return True

    def close(self) -> None:
        self.sock.close()


def _wait_for(predicate, timeout_s: float = 10.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@pytest.fixture
def servers():
    srv = SimInstrumentServers(awg_port=0, scope_port=0, daq_port=0, max_clients=2, idle_timeout_s=IDLE_S)
    srv.start()
    clients: list[Client] = []

    def connect(which: str = "daq") -> Client:
        server = {"awg": srv.awg_server, "scope": srv.scope_server, "daq": srv.daq_server}[which]
        c = Client(server.port)
        clients.append(c)
        return c

    srv.connect = connect
    try:
        yield srv
    finally:
        for c in clients:
            c.close()
        srv.stop()


def test_defaults_come_from_the_limits():
    server = ScpiServer(SimInstrumentServers(awg_port=0, scope_port=0).daq)
    assert server.max_clients == SCPI.max_clients == 8
    assert server.idle_timeout_s == SCPI.idle_timeout_s == 60.0


@pytest.mark.parametrize(("field", "kw"), [
    ("max_clients", {"max_clients": 0}), ("max_clients", {"max_clients": 1.5}),
    ("max_clients", {"max_clients": True}), ("max_clients", {"max_clients": 10**6}),
    ("idle_timeout_s", {"idle_timeout_s": 0}), ("idle_timeout_s", {"idle_timeout_s": float("nan")}),
    ("idle_timeout_s", {"idle_timeout_s": float("inf")}), ("idle_timeout_s", {"idle_timeout_s": "5"}),
])
def test_bad_limits_are_refused_naming_the_field(field, kw):
    with pytest.raises(InputError) as err:
        SimInstrumentServers(awg_port=0, scope_port=0, **kw)
    assert err.value.field == field


def test_one_clients_garbage_never_reaches_another_clients_error_queue(servers):
    a, b = servers.connect(), servers.connect()
    a.sock.sendall(b"HELLO\n")  # a foreign client's garbage line
    assert a.query("*OPC?") == "1"
    assert b.query("SYST:ERR?").startswith("0,")  # b's queue is its own: empty
    assert a.query("SYST:ERR?").startswith("-113,")  # a sees its own error
    assert a.query("SYST:ERR?").startswith("0,")
    a.sock.sendall(b"FOO\n")
    b.query("*CLS;*OPC?")  # b's *CLS clears only b's queue
    assert a.query("SYST:ERR?").startswith("-113,")


def test_a_client_over_the_limit_gets_one_line_and_is_closed(servers, caplog):
    a, b = servers.connect(), servers.connect()
    assert a.query("*OPC?") == b.query("*OPC?") == "1"  # both active: none is idle
    with caplog.at_level(logging.WARNING, logger="afm_lab.sim.emulators"):
        c = servers.connect()
        line = c.readline()
        assert line.startswith("ERROR: daq server") and "connection limit of 2 clients" in line
        assert c.closed_by_server()
    assert servers.daq_server.refused == 1
    assert any("refused client" in r.getMessage() for r in caplog.records)
    assert a.query("*OPC?") == "1"  # the others keep being served


def test_idle_clients_are_dropped_to_make_room(servers, caplog):
    a, b = servers.connect(), servers.connect()
    assert a.query("*OPC?") == b.query("*OPC?") == "1"
    server = servers.daq_server
    # Both fall silent for longer than the idle timeout (IDLE_S); waiting is not timed.
    assert _wait_for(lambda: all(time.monotonic() - c.last_active_s > IDLE_S + 0.1 for c in list(server._clients)))
    with caplog.at_level(logging.WARNING, logger="afm_lab.sim.emulators"):
        c = servers.connect()
        assert c.query("*IDN?").startswith("Keysight Technologies,U2351A")  # admitted
    assert server.dropped_idle == 2 and server.refused == 0
    assert a.closed_by_server() and b.closed_by_server()  # closed without a message
    assert any("silent for" in r.getMessage() for r in caplog.records)


def test_an_active_client_is_not_dropped(servers):
    a, b = servers.connect(), servers.connect()
    assert a.query("*OPC?") == "1"
    server = servers.daq_server
    assert _wait_for(lambda: any(time.monotonic() - c.last_active_s > IDLE_S + 0.1 for c in list(server._clients)))
    assert b.query("*OPC?") == "1"  # b is active again, a is idle
    c = servers.connect()
    assert c.query("*OPC?") == "1"
    assert server.dropped_idle == 1
    assert b.query("*OPC?") == "1"
    assert a.closed_by_server()


def test_pause_stalls_replies_until_resume(servers):
    a = servers.connect()
    servers.daq_server.pause()
    a.sock.sendall(b"*OPC?\n")
    a.sock.settimeout(0.3)
    with pytest.raises(socket.timeout):
        a.readline()  # no answer while paused
    servers.daq_server.resume()
    a.sock.settimeout(10.0)
    assert a.readline() == "1"  # the late answer arrives after resume
