"""The raw-socket SCPI servers on 127.0.0.1: loopback only by default, several clients,
clients that vanish mid-command, malformed input over the wire, fuzzing, clean shutdown.
All traffic goes to 127.0.0.1."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from afm_lab.errors import InputError, InstrumentError
from afm_lab.sim.emulators.server import ScpiServer, SimInstrumentServers, check_host, is_loopback

#: How *IDN? of the served instruments begins (33500B / U2300A, InfiniiVision).
IDN_MAKERS = ("Keysight Technologies,", "KEYSIGHT TECHNOLOGIES,")

LOOPBACK = "127.0.0.1"


class RawClient:
    """A plain TCP client speaking newline-terminated SCPI."""

    def __init__(self, port: int, timeout_s: float = 5.0) -> None:
        self.sock = socket.create_connection((LOOPBACK, port), timeout=timeout_s)
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def readline(self) -> bytes:
        while b"\n" not in self.buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("server closed the connection")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return line

    def query(self, text: str) -> str:
        self.send(text.encode() + b"\n")
        return self.readline().decode()

    def errors(self) -> list[int]:
        out = []
        while True:
            code = int(self.query("SYST:ERR?").split(",")[0])
            if code == 0:
                return out
            out.append(code)

    def close(self) -> None:
        self.sock.close()


def _server_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(("awg-", "scope-", "daq-"))]


@pytest.fixture
def servers():
    srv = SimInstrumentServers(awg_port=0, scope_port=0, daq_port=0)
    srv.start()
    clients: list[RawClient] = []

    def connect(which: str = "awg") -> RawClient:
        server = {"awg": srv.awg_server, "scope": srv.scope_server, "daq": srv.daq_server}[which]
        c = RawClient(server.port)
        clients.append(c)
        return c

    srv.connect = connect
    try:
        yield srv
    finally:
        for c in clients:
            c.close()
        srv.stop()


def _wait_for(predicate, timeout_s: float = 5.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


# ----------------------------------------------------------------------------- binding
def test_servers_bind_only_to_loopback_by_default(servers):
    assert servers.awg_server.bound_address == (LOOPBACK, servers.awg_server.port)
    assert servers.scope_server.bound_address[0] == LOOPBACK
    assert servers.daq_server.bound_address == (LOOPBACK, servers.daq_server.port)
    assert servers.resources["daq"] == f"TCPIP::127.0.0.1::{servers.daq_server.port}::SOCKET"
    assert servers.resources["generator"] == f"TCPIP::127.0.0.1::{servers.awg_server.port}::SOCKET"
    assert ScpiServer.__init__.__defaults__[0] == LOOPBACK


@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.10", "::", "", "10.1.2.3"])  # literals: no lookups
def test_non_loopback_host_is_refused_without_allow_remote(host):
    with pytest.raises(InputError) as err:
        SimInstrumentServers(host=host, awg_port=0, scope_port=0)
    assert err.value.field == "host"
    with pytest.raises(InputError):
        check_host(host, allow_remote=False)


def test_loopback_names_and_allow_remote_check():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("127.5.6.7")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.10")
    check_host("192.0.2.10", allow_remote=True)  # allowed (nothing is bound here)


def test_port_in_use_is_an_instrument_error(servers):
    other = ScpiServer(servers.awg, port=servers.awg_server.port)
    with pytest.raises(InstrumentError):
        other.start()


# ----------------------------------------------------------------------------- serving
def test_several_clients_share_the_instrument_not_the_error_queue(servers):
    a, b, c = servers.connect(), servers.connect(), servers.connect("scope")
    assert a.query("*IDN?").startswith("Keysight Technologies,33522B,")
    assert c.query("*IDN?").startswith("KEYSIGHT TECHNOLOGIES,DSOX3024T,")
    assert a.query("SOUR1:VOLT 0.4;*OPC?") == "1"  # done before b asks
    assert float(b.query("SOUR1:VOLT?")) == pytest.approx(0.4)
    assert a.query("*OPC?;NOPE") == "1"
    assert b.errors() == []  # each connection has its own error queue
    assert a.errors() == [-113]
    results = []

    def worker(client):
        for _ in range(20):
            results.append(client.query("*OPC?"))

    threads = [threading.Thread(target=worker, args=(x,)) for x in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert results == ["1"] * 40
    assert _wait_for(lambda: servers.awg_server.client_count == 2)


def test_compound_query_answers_in_one_line(servers):
    a = servers.connect()
    assert a.query("*OPC?;OUTP1?;FORM:BORD?") == "1;0;NORM"


def test_client_disconnecting_mid_block_is_cleaned_up(servers):
    a = servers.connect()
    a.send(b"SOUR1:DATA:ARB:DAC half,#6100000" + bytes(5000))  # 5 kB of a 100 kB block
    assert _wait_for(lambda: servers.awg_server.client_count == 1)
    a.close()
    assert _wait_for(lambda: servers.awg_server.client_count == 0)
    b = servers.connect()
    assert b.query("DATA:VOL:CAT?") == '""'  # the half block was dropped
    b.send(b"SOUR1:VOLT 0.3;*OPC?")  # no terminator: mid-command
    b.close()
    assert _wait_for(lambda: servers.awg_server.client_count == 0)
    c = servers.connect()
    assert c.query("*IDN?").startswith(IDN_MAKERS)


def test_client_disconnecting_while_waiting_for_a_record_is_cleaned_up(servers):
    s = servers.connect("scope")
    # A 20 s record (the scope samples 200 kSa/s for 20 s; the 1000 points of the
    # transfer are computed).
    s.send(b":TIM:RANG 20;:DIG CHAN1\n")
    assert _wait_for(lambda: servers.scope.acquired is not None)
    s.send(b":WAV:DATA?\n")  # waits for the record
    time.sleep(0.2)
    s.close()
    assert _wait_for(lambda: servers.scope_server.client_count == 0, timeout_s=30.0)
    t = servers.connect("scope")
    assert t.errors() == []  # the abandoned query's -410 went to its own (closed) session
    assert t.query("*IDN?").startswith(IDN_MAKERS)


def test_wire_errors_answer_through_syst_err_and_the_connection_keeps_serving(servers):
    a = servers.connect()
    cases = [
        (b"FOO:BAR 1\n", [-113]),
        (b"SOUR1:VOLT 1e3\n", [-222]),
        (b"SOUR1:VOLT ON\n", [-104]),
        (b"SOUR1:VOLT 1,2\n", [-108]),
        (b"SOUR1:VOLT\n", [-109]),
        (b"SOUR1:DATA:ARB:DAC w,#13\n\n\n\n", [-161]),  # 3 payload bytes (all 0x0A): odd
        (b"SOUR1:DATA:ARB:DAC w,#9999999999\n", [-161]),  # longer than the input buffer
        (b"\x00\xff\xfe\x80\n", [-101]),
        (b"\n\n\n", []),
    ]
    for data, codes in cases:
        a.send(data)
        assert a.errors() == codes, data
        assert a.query("*IDN?").startswith(IDN_MAKERS)
    s = servers.connect("scope")
    s.send(b":STOP;:WAV:DATA?\n")  # stopped with nothing acquired: no answer, an error instead
    assert s.errors() == [-222]
    s.send(b":CHAN5:RANG 1\n")
    assert s.errors() == [-114]


def test_binary_block_with_terminator_bytes_over_the_wire(servers):
    a = servers.connect()
    codes = np.array([0x0A0A, 0x0A, 0x0A00, -246] * 4, dtype=">i2")
    raw = codes.tobytes()
    assert raw.count(b"\n") == 20
    msg = b"SOUR1:DATA:ARB:DAC nl," + b"#2" + str(len(raw)).encode() + raw + b"\n"
    for i in range(len(msg)):  # one byte per segment
        a.send(msg[i:i + 1])
    assert a.errors() == []
    assert a.query("DATA:VOL:CAT?") == '"nl"'
    _, stored = servers.awg.channels[1].waveforms["NL"]
    assert np.array_equal(np.round(stored * 32767), codes.astype(float))


def test_fuzz_random_bytes_and_command_lines_then_idn_answers(servers):
    rng = np.random.default_rng(20261213)
    t_end = time.monotonic() + 15.0  # bound on wall time whatever happens
    words = ["*IDN?", "*RST", "*CLS", "*OPC?", "SYST:ERR?", "FORM:BORD", "SOUR1:DATA:VOL:CLE",
             "SOUR1:DATA:ARB", "SOUR1:DATA:ARB:DAC", "SOUR1:FUNC", "SOUR1:FUNC:ARB",
             "SOUR1:FUNC:ARB:SRAT", "SOUR1:VOLT", "SOUR1:VOLT:OFFS", "OUTP1", "OUTP1?", "VOLT?",
             ":ACQ:SRAT?", ":ACQ:POIN?", ":TIM:RANG", ":TIM:SCAL", ":WAV:SOUR", ":WAV:FORM", ":WAV:BYT", ":WAV:POIN", ":WAV:PRE?",
             ":DIG", ":CHAN1:RANG", ":CHAN2:OFFS", ":OPER:COND?", "SOUR9:VOLT", "::", ";", "?",
             "MEAS?", "MEAS:VOLT:DC?", "ROUT:CHAN:RANG", "ROUT:CHAN:POL", "ROUT:SCAN", "ACQ:SRAT",
             "SOUR:VOLT", "SOUR:VOLT?", "FREQ", "BURS:STAT", "TRIG:SOUR", "*TRG", "OUTP:LOAD", ":RUN", ":STOP",
             ":SING", ":WAV:POIN:MODE", ":CHAN1:SCAL", ":CHAN1?", ":TIM?"]
    params = ["", "ON", "OFF", "NORM", "SWAP", "ARB", "SIN", "w", "w1", "CHAN1", "CHAN2", "CHAN5",
              "WORD", "BYTE", "ASC", "LSBF", "MSBF", "MAX", "MIN", "0", "-1", "1e12", "1e6", "25e6",
              "nan", "'str'", '"q', "#15ab", "#0xyz", "#H1F", "1 MHZ", "0,0,0,0,0,0,0,0",
              "0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8", "#216" + "\x0a" * 16,
              "(@101)", "(@201)", "(@101,101)", "(@101:103)", "(@", "(@201", ")", "(@1x)", "1,(@101)",
              "0.05,(@201)", "(@101),1", "((@101))", "'(@101)'"]
    # Records stay short (<= 10 ms), so no query waits long for one.
    params_for = {":TIM:RANG": ["1e-6", "1e-3", "0.01", "1e12", "-1", "0", "MAX", "ON"],
                  ":TIM:SCAL": ["1e-9", "1e-4", "1e-3", "1e3", "1.5", "CHAN1"]}
    n_bytes = n_lines = 0
    for _ in range(60):  # random byte strings, a fresh connection each
        if time.monotonic() > t_end:
            break
        c = servers.connect(["awg", "scope", "daq"][int(rng.integers(3))])
        for _ in range(int(rng.integers(1, 6))):
            blob = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
            c.send(blob)
            n_bytes += 1
        c.close()
    for which in ("awg", "scope", "daq"):
        c = servers.connect(which)
        c.sock.settimeout(10.0)
        for _ in range(150):
            if time.monotonic() > t_end:
                break
            units = []
            for _ in range(1 + int(rng.random() < 0.3)):
                word = str(rng.choice(words))
                units.append(word + " " + str(rng.choice(params_for.get(word, params))))
            line = ";".join(units)
            c.send(line.encode() + b"\n")
            n_lines += 1
        # Whatever came back, a sentinel query on the same connection answers (the
        # newlines first complete any short block a random line left open).
        c.send(b"\n" * 8 + b"*CLS;*IDN?\n")
        while not c.readline().upper().startswith(b"KEYSIGHT TECHNOLOGIES,"):
            pass
    assert n_bytes > 50 and n_lines > 300
    assert servers.daq.executed > 100  # the DAQ's command tree was exercised, not only its framing
    for which in ("awg", "scope", "daq"):
        fresh = servers.connect(which)
        assert fresh.query("*IDN?").startswith(IDN_MAKERS)
        assert fresh.query("*OPC?") == "1"


def test_stop_closes_clients_and_joins_threads():
    srv = SimInstrumentServers(awg_port=0, scope_port=0).start()
    a = RawClient(srv.awg_server.port)
    b = RawClient(srv.scope_server.port)
    d = RawClient(srv.daq_server.port)
    assert a.query("*IDN?") and b.query("*IDN?") and d.query("*IDN?")
    a.send(b"SOUR1:DATA:ARB:DAC x,#210abc")  # a block in progress
    d.send(b"SOUR:VOLT 0.1,(@2")  # a channel list in progress
    assert len(_server_threads()) >= 6
    srv.stop()
    assert _server_threads() == []
    with pytest.raises((ConnectionError, OSError)):
        a.readline()
    a.close()
    b.close()
    d.close()
    for port in (srv.awg_server.port, srv.daq_server.port):
        with pytest.raises(OSError):
            socket.create_connection((LOOPBACK, port), timeout=1.0).close()


def test_server_turns_away_clients_beyond_the_limit(servers):
    small = ScpiServer(servers.awg, port=0, max_clients=1, name="awg-small").start()
    try:
        first = RawClient(small.port)
        assert first.query("*OPC?") == "1"
        second = RawClient(small.port)
        assert "connection limit of 1 clients" in second.readline().decode()  # told, then closed
        with pytest.raises((ConnectionError, OSError)):
            second.query("*OPC?")
        assert small.refused == 1
        assert first.query("*OPC?") == "1"
        first.close()
        second.close()
    finally:
        small.stop()
