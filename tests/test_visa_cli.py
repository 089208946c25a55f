"""``afm-lab serve-sim``: serves on loopback until SIGTERM / Ctrl-C, refuses a non-loopback
host without --allow-remote, prints one JSON object with --json."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from afm_lab.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def _spawn(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "afm_lab", "serve-sim", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_sim_serves_pyvisa_until_signalled(sig):
    import pyvisa

    proc = _spawn("--awg-port", "0", "--scope-port", "0", "--daq-port", "0", "--json")
    try:
        info = json.loads(proc.stdout.readline())
        assert info["host"] == "127.0.0.1"
        for instrument, port in (("generator", "awg_port"), ("digitizer", "scope_port"), ("daq", "daq_port")):
            assert info["resources"][instrument] == f"TCPIP::127.0.0.1::{info[port]}::SOCKET"
        assert set(info) == {"host", "awg_port", "scope_port", "daq_port", "resources"}
        rm = pyvisa.ResourceManager("@py")
        try:
            for res in info["resources"].values():
                inst = rm.open_resource(res, read_termination="\n", write_termination="\n", timeout=10000)
                assert inst.query("*IDN?").upper().startswith("KEYSIGHT TECHNOLOGIES,")
                inst.close()
        finally:
            rm.close()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert out == ""  # the one JSON object was the only stdout
    assert "stopped" in err


def test_serve_sim_refuses_a_non_loopback_host():
    proc = _spawn("--host", "0.0.0.0", "--awg-port", "0", "--scope-port", "0")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert "host='0.0.0.0'" in err and "--allow-remote" in err
    assert len(err.strip().splitlines()) == 1


def test_serve_sim_in_process_with_duration_restores_signal_handlers(capsys):
    before = signal.getsignal(signal.SIGTERM)
    assert main(["serve-sim", "--awg-port", "0", "--scope-port", "0", "--daq-port", "0", "--duration-s", "0",
                 "--json", "--demo"]) == 0
    captured = capsys.readouterr()
    info = json.loads(captured.out)
    assert info["scope_port"] > 0 and info["daq_port"] > 0
    assert info["resources"]["daq"] == f"TCPIP::127.0.0.1::{info['daq_port']}::SOCKET"
    assert "stopped" in captured.err
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("argv, field", [
    (["--awg-port", "70000"], "awg_port"),
    (["--awg-port", "5999", "--scope-port", "5999"], "scope_port"),
    (["--duration-s", "-1"], "duration_s"),
])
def test_serve_sim_bad_options_exit_2(argv, field, capsys):
    assert main(["serve-sim", *argv]) == 2
    assert field in capsys.readouterr().err
