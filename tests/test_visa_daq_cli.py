"""``afm-lab serve-sim`` serves the DAQ next to the AWG and scope (``--daq-port``,
``resources.daq`` in the ``--json`` object), ``instruments list`` shows the VISA DAQ, and
a rig config with ``backend = "visa"`` for all three instruments opens against it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from afm_lab.cli.main import main
from afm_lab.config.settings import load_rig_settings, rig_settings_to_dict, RigSettings, save_rig_settings
from afm_lab.instruments.rig import build_rig
from afm_lab.instruments.visa_daq import VisaDaq

ROOT = Path(__file__).resolve().parents[1]


def test_serve_sim_json_names_the_daq_and_a_visa_rig_config_opens_all_three(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "afm_lab", "serve-sim", "--awg-port", "0", "--scope-port", "0",
                             "--daq-port", "0", "--json"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        info = json.loads(proc.stdout.readline())
        res = info["resources"]
        assert set(res) == {"generator", "digitizer", "daq"}
        daq_port = int(res["daq"].split("::")[2])
        assert res["daq"] == f"TCPIP::127.0.0.1::{daq_port}::SOCKET" and daq_port > 0
        assert daq_port not in (info["awg_port"], info["scope_port"])
        # The config a user writes for serve-sim: every instrument on visa.
        settings = RigSettings.with_backend("visa", clock="wall")
        for name, resource in (("generator", res["generator"]), ("digitizer", res["digitizer"]), ("daq", res["daq"])):
            inst = getattr(settings, name)
            inst.resource = resource
            inst.options = {"visa_library": "@py", "timeout_s": 30.0}  # a loaded machine answers late
        path = tmp_path / "visa_rig.toml"
        save_rig_settings(settings, path)
        assert rig_settings_to_dict(load_rig_settings(path))["rig"]["daq"]["backend"] == "visa"
        rig = build_rig(load_rig_settings(path))
        try:
            assert isinstance(rig.daq, VisaDaq) and rig.backend == "visa"
            rig.daq.write("ao0", 0.125)
            assert rig.daq.output_v("ao0") == 0.125
            assert rig.daq.read("ai0") == pytest.approx(0.0, abs=1e-6)  # setpoint 0, no drive
        finally:
            rig.close()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert out == ""
    assert "DAQ TCPIP::127.0.0.1::" in err and "stopped" in err


@pytest.mark.parametrize("argv, field", [
    (["--daq-port", "70000"], "daq_port"),
    (["--daq-port", "-1"], "daq_port"),
    (["--awg-port", "5998", "--daq-port", "5998"], "daq_port"),
    (["--scope-port", "5997", "--daq-port", "5997"], "daq_port"),
])
def test_serve_sim_bad_daq_port_exits_2(argv, field, capsys):
    assert main(["serve-sim", *argv]) == 2
    err = capsys.readouterr().err
    assert field in err and len(err.strip().splitlines()) == 1


def test_serve_sim_in_process_json_has_the_daq_resource(capsys):
    assert main(["serve-sim", "--awg-port", "0", "--scope-port", "0", "--daq-port", "0", "--duration-s", "0",
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"host", "awg_port", "scope_port", "daq_port", "resources"}
    assert doc["resources"]["daq"] == f"TCPIP::127.0.0.1::{doc['daq_port']}::SOCKET"


def test_instruments_list_shows_the_visa_daq(capsys):
    assert main(["instruments", "list", "--json"]) == 0
    rows = {(r["backend"], r["instrument"]): r for r in json.loads(capsys.readouterr().out)["backends"]}
    row = rows[("visa", "daq")]
    assert row["module"] == "afm_lab.instruments.visa_daq" and row["class"] == "VisaDaq"
    assert row["importable"] is True and row["runtime_present"] is True  # pyvisa + pyvisa-py
    assert main(["instruments", "list"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("visa") and " daq " in ln]
    assert len(lines) == 1 and "yes" in lines[0]
