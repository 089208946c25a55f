"""Fault injection on a VISA DAQ served by serve-sim (real pyvisa + pyvisa-py on
127.0.0.1, wall clock): a foreign client's garbage does not stop the Z loop; a paused
server costs a timeout, then the session resynchronizes and no stale reply is read as
an answer; a killed server stops the loop within a few I/O timeouts with the controller
held. Bounds are generous multiples of the timeout, never tight timings."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from afm_lab.clock import WallClock
from afm_lab.errors import InstrumentError, InstrumentTimeout, NotConnected
from afm_lab.instruments.visa_daq import VisaDaq
from afm_lab.sim.emulators.server import SimInstrumentServers
from afm_lab.zcontrol import ZController, ZLoop

ROOT = Path(__file__).resolve().parents[1]
#: The backends' I/O timeout in these tests (s); every bound below is a multiple of it.
TIMEOUT_S = 1.0


def _daq(resource: str, rm) -> VisaDaq:
    return VisaDaq(resource, {"timeout_s": TIMEOUT_S}, resource_manager=rm)


def _rig(daq: VisaDaq) -> SimpleNamespace:
    """Just what ``ZLoop`` uses: the DAQ, its channels, a wall clock, the Z read-back."""
    return SimpleNamespace(daq=daq, error_channel="ai0", z_channel="ao0", clock=WallClock(),
                           z_output_v=lambda: daq.output_v("ao0"))


def _warm_up(daq: VisaDaq, attempts: int = 30) -> None:
    """Read until the server answers within the test's short timeout: a freshly started
    server's first answers (the plant's first integration) can take longer on a loaded
    machine, and that is not the fault these tests are about."""
    for _ in range(attempts):
        try:
            daq.read("ai0")
            return
        except InstrumentError:
            continue
    raise AssertionError("the server never answered within the timeout")


def _held_loop(daq: VisaDaq) -> ZLoop:
    """A running loop with the controller held: every tick still reads AI and writes AO
    (and checks the error queue), Z does not move."""
    _warm_up(daq)
    loop = ZLoop(_rig(daq), ZController.default())
    loop.start(enabled=False)
    return loop


def _wait_for(predicate, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_a_foreign_clients_garbage_does_not_stop_the_loop(servers, rm):
    foreign = rm.open_resource(servers.resources["daq"], read_termination="\n", write_termination="\n")
    foreign.write("HELLO")  # before the DAQ opens: not the DAQ's error either
    daq = _daq(servers.resources["daq"], rm)
    loop = _held_loop(daq)
    try:
        for _ in range(20):
            foreign.write("HELLO")  # any other local client, while the loop runs
            time.sleep(0.02)
        ticks = loop.ticks
        assert _wait_for(lambda: loop.ticks >= ticks + 5, 10 * TIMEOUT_S)
        assert loop.running and loop.fault is None
        assert foreign.query("SYST:ERR?").startswith("-113,")  # the garbage is the sender's
    finally:
        report = loop.stop()
        foreign.close()
        daq.close()
    assert report.fault is None and report.fault_info is None


def test_a_paused_server_times_out_then_no_stale_reply_is_read(servers, rm):
    daq = _daq(servers.resources["daq"], rm)
    try:
        daq.write("ao0", 1.25)
        reading_v = daq.read("ai0")
        assert reading_v != pytest.approx(1.25, abs=1e-3)  # the two answers are told apart
        servers.daq_server.pause()
        t0 = time.monotonic()
        with pytest.raises(InstrumentTimeout):
            daq.read("ai0")
        assert time.monotonic() - t0 < 3 * TIMEOUT_S  # the read, and the error check after it
        assert daq._io.stale
        servers.daq_server.resume()  # the late MEAS? answer (and the marker's) now arrive
        assert daq.output_v("ao0") == pytest.approx(1.25, abs=1e-3)  # not the stale reading
        assert not daq._io.stale
        assert daq.read("ai0") == pytest.approx(reading_v, abs=0.05)
        assert daq.errors() == []
    finally:
        daq.close()


def test_an_unexpected_reply_makes_the_session_resynchronize(servers, rm):
    daq = _daq(servers.resources["daq"], rm)
    try:
        daq.write("ao0", 0.5)
        daq._io.write("*IDN?")  # an answer nobody reads: the next query gets it first
        with pytest.raises(InstrumentError, match="not a number"):
            daq.output_v("ao0")
        assert daq._io.stale
        assert daq.output_v("ao0") == pytest.approx(0.5, abs=1e-3)  # resynchronized
    finally:
        daq.close()


def test_a_stopped_server_stops_the_loop_within_a_few_timeouts(servers, rm):
    daq = _daq(servers.resources["daq"], rm)
    loop = _held_loop(daq)
    try:
        assert _wait_for(lambda: loop.ticks >= 3, 10 * TIMEOUT_S)
        t0 = time.monotonic()
        servers.daq_server.stop()  # closes every connection, as a dying server does
        assert _wait_for(lambda: not loop.running, 3 * TIMEOUT_S)
        assert time.monotonic() - t0 < 3 * TIMEOUT_S
        fault = loop.fault_info
        assert fault is not None and "connection closed" in fault["message"]
        assert not loop.controller.enabled  # held
        with pytest.raises(NotConnected):
            daq.read("ai0")  # the session was closed: at once from now on
    finally:
        loop.stop()
        daq.close()


def test_a_server_over_its_connection_limit_is_refused_at_open_in_one_line(rm):
    srv = SimInstrumentServers(awg_port=0, scope_port=0, daq_port=0, max_clients=1).start()
    try:
        first = _daq(srv.resources["daq"], rm)
        try:
            with pytest.raises(InstrumentError) as err:
                _daq(srv.resources["daq"], rm)
            assert "connection limit" in str(err.value) and "\n" not in str(err.value)
            assert isinstance(first.output_v("ao0"), float)  # the first is still served
        finally:
            first.close()
    finally:
        srv.stop()


def test_a_killed_serve_sim_process_stops_the_loop_within_a_few_timeouts(rm):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "afm_lab", "serve-sim", "--awg-port", "0", "--scope-port", "0",
                             "--daq-port", "0", "--json"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            env=env, text=True)
    try:
        info = json.loads(proc.stdout.readline())
        daq = _daq(info["resources"]["daq"], rm)
        loop = _held_loop(daq)
        try:
            assert _wait_for(lambda: loop.ticks >= 3, 10 * TIMEOUT_S)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)
            assert _wait_for(lambda: not loop.running, 3 * TIMEOUT_S)
            assert time.monotonic() - t0 < 3 * TIMEOUT_S
            assert loop.fault_info["type"] in ("InstrumentError", "InstrumentTimeout", "NotConnected")
            assert not loop.controller.enabled
        finally:
            loop.stop()
            daq.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


def test_a_paused_server_stops_the_loop_on_a_timeout_and_the_session_recovers(servers, rm):
    daq = _daq(servers.resources["daq"], rm)
    loop = _held_loop(daq)
    try:
        assert _wait_for(lambda: loop.ticks >= 3, 10 * TIMEOUT_S)
        t0 = time.monotonic()
        servers.daq_server.pause()
        assert _wait_for(lambda: not loop.running, 4 * TIMEOUT_S)
        assert time.monotonic() - t0 < 4 * TIMEOUT_S  # the read's timeout, the resync's, the hold's
        assert loop.fault_info["type"] == "InstrumentTimeout"
        assert not loop.controller.enabled
        servers.daq_server.resume()  # the late replies arrive; none is read as an answer
        assert daq.output_v("ao0") == pytest.approx(loop.controller.last_output_v, abs=1e-3)
        assert daq.errors() == []
    finally:
        loop.stop()
        daq.close()
