"""Z loop faults and saturation: in ``zloop --json``, in the loop's telemetry, and in the
exit status (1 with one line for a fault or for Z at a limit longer than
``--max-saturation-s``). Simulated rig on a virtual clock: deterministic and fast."""

from __future__ import annotations

import json

import pytest

from afm_lab.cli import zloop_cmds
from afm_lab.cli.main import main
from afm_lab.cli.zloop_cmds import ZLOOP_KEYS
from afm_lab.config.limits import LAB
from afm_lab.errors import InstrumentError

SATURATION_KEYS = {"ticks", "fraction", "first_s", "last_s", "longest_s"}
FAULT_KEYS = {"type", "message", "tick", "t_s"}
#: Half-width of the narrowed output range (V): 10 nm/s of drift (0.025 V/s on the
#: 400 nm/V chain) pushes the command to its limit within about half a second.
NARROW_V = 0.01


def _run(capsys, *argv) -> tuple[int, dict | None, list[str]]:
    rc = main(["zloop", "--backend", "sim", "--clock", "virtual", *argv])
    out, err = capsys.readouterr()
    lines = [line for line in out.splitlines() if line.strip()]
    errors = [line for line in err.splitlines() if line.startswith("afm-lab")]
    return rc, (json.loads(lines[0]) if lines and lines[0].startswith("{") else None), errors


@pytest.fixture
def narrow_limits(monkeypatch):
    """Make the controller's output range +/-NARROW_V around the present Z, so drift
    saturates it quickly."""
    made = {}
    make, initial = zloop_cmds._controller, zloop_cmds._initial_z_v

    def controller(args):
        made["ctl"] = make(args)
        return made["ctl"]

    def initial_z_v(args, rig):
        z_v = initial(args, rig)
        made["ctl"].set_output_limits_v(z_v - NARROW_V, z_v + NARROW_V)
        return z_v

    monkeypatch.setattr(zloop_cmds, "_controller", controller)
    monkeypatch.setattr(zloop_cmds, "_initial_z_v", initial_z_v)


def test_clean_run_reports_no_fault_and_no_saturation(capsys):
    rc, res, errors = _run(capsys, "--duration-s", "1.5", "--drift-nm-per-s", "0.2", "--json")
    assert rc == 0 and errors == []
    assert tuple(res) == ZLOOP_KEYS
    assert res["fault"] is None
    assert res["saturation"] == {"ticks": 0, "fraction": 0.0, "first_s": None, "last_s": None, "longest_s": 0.0}


def test_long_saturation_is_in_the_json_and_exits_1_with_one_line(capsys, narrow_limits):
    rc, res, errors = _run(capsys, "--duration-s", "4", "--drift-nm-per-s", "10", "--json")
    assert rc == 1
    sat = res["saturation"]
    assert set(sat) == SATURATION_KEYS and res["fault"] is None
    assert 0 < sat["ticks"] < res["periods"] and sat["fraction"] == pytest.approx(sat["ticks"] / res["periods"])
    assert 0 < sat["first_s"] < sat["last_s"] < 4.0
    # Pinned from the first tick at the limit to the end: one unbroken stretch.
    assert sat["longest_s"] == pytest.approx(sat["last_s"] - sat["first_s"] + LAB.zloop_period_s)
    assert sat["longest_s"] > LAB.zloop_max_saturation_s
    assert len(errors) == 1 and "output limit" in errors[0] and "--max-saturation-s" in errors[0]


def test_saturation_shorter_than_the_allowed_time_exits_0(capsys, narrow_limits):
    rc, res, errors = _run(capsys, "--duration-s", "4", "--drift-nm-per-s", "10", "--max-saturation-s", "10",
                           "--json")
    assert rc == 0 and errors == []
    assert res["saturation"]["ticks"] > 0  # reported all the same


def test_fault_is_in_the_json_and_exits_1_with_one_line_naming_it(capsys, monkeypatch):
    build = zloop_cmds._build_rig

    def build_failing(args):
        rig = build(args)
        read, calls = rig.daq.read, []

        def read_then_fail(channel):
            calls.append(channel)
            if len(calls) > 20:
                raise InstrumentError("DAQ: connection closed by the instrument")
            return read(channel)

        rig.daq.read = read_then_fail
        return rig

    monkeypatch.setattr(zloop_cmds, "_build_rig", build_failing)
    rc, res, errors = _run(capsys, "--duration-s", "3", "--json")
    assert rc == 1
    assert tuple(res) == ZLOOP_KEYS and res["periods"] == 20
    fault = res["fault"]
    assert set(fault) == FAULT_KEYS
    assert fault["type"] == "InstrumentError" and "connection closed" in fault["message"]
    assert fault["tick"] == 20 and fault["t_s"] == pytest.approx(20 * LAB.zloop_period_s)
    assert len(errors) == 1 and "InstrumentError" in errors[0] and "tick 20" in errors[0]  # the loop's log line


def test_telemetry_api_carries_fault_and_saturation():
    from afm_lab.clock import VirtualClock
    from afm_lab.zcontrol import ZLoop

    rig = zloop_cmds.build_zloop_sim_rig(VirtualClock(), drift_nm_per_s=10.0)
    try:
        loop = ZLoop(rig)
        z_v = loop.controller.last_output_v
        loop.controller.set_output_limits_v(z_v - NARROW_V, z_v + NARROW_V)
        loop.run_for(2.0)
        status = loop.status()
        assert set(status) >= {"running", "ticks", "fault", "saturation", "health"}
        assert status["fault"] is None and status["saturation"]["ticks"] > 0
        assert loop.health()["saturation"] == status["saturation"]
        report = loop.stop()
        assert report.saturation["ticks"] == report.saturated_ticks == status["saturation"]["ticks"]
        assert report.fault_info is None
    finally:
        rig.close()
