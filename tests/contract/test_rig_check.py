"""``afm-lab rig check`` and the checks it runs (``instruments.selfcheck``): every check
passes on every backend; a deliberately broken instrument fails exactly its checks."""

from __future__ import annotations

import dataclasses
import json
import socket

import pytest

from afm_lab.cli import rig_cmds
from afm_lab.cli.main import main
from afm_lab.config.settings import InstrumentSettings, RigSettings, dumps_toml
from afm_lab.errors import ReadbackUnavailable
from afm_lab.instruments import selfcheck
from afm_lab.instruments.rig import build_sim_rig

from .conftest import VISA_OPTIONS

ALL_NAMES = [check(build_sim_rig()).name for check in selfcheck.CHECKS]


def _run(capsys, *argv) -> tuple[int, dict | None, str, str]:
    rc = main(["rig", "check", *argv])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if out.startswith("{") else None), out, err


def test_every_check_passes_on_every_backend(bench):
    failed = [c for c in selfcheck.run_checks(bench.rig) if not c.ok]
    assert not failed, "\n".join(f"{c.name}: {c.detail}" for c in failed)
    assert bench.rig.ownership.holders() == {}


def test_the_checks_leave_the_rig_as_they_found_it(bench):
    rig = bench.rig
    rig.daq.write(rig.z_channel, 0.75)
    g = rig.generator
    before = (rig.z_output_v(), g.sample_rate_hz(), g.gain_v(), sorted(g.waveform_names()), g.is_running())
    selfcheck.run_checks(rig)
    after = (rig.z_output_v(), g.sample_rate_hz(), g.gain_v(), sorted(g.waveform_names()), g.is_running())
    assert after == before


def test_rig_check_on_the_sim_backend_passes(capsys):
    rc, res, _, err = _run(capsys, "--backend", "sim", "--json")
    assert rc == 0, err
    assert tuple(res) == rig_cmds.CHECK_KEYS
    assert res["backend"] == "sim"
    assert [c["name"] for c in res["checks"]] == ALL_NAMES
    assert all(c["ok"] for c in res["checks"])
    assert (res["passed"], res["failed"]) == (len(ALL_NAMES), 0)


def test_rig_check_prints_a_table_without_json(capsys):
    rc, res, out, _ = _run(capsys, "--backend", "sim")
    assert rc == 0 and res is None
    assert out.splitlines()[0] == "rig check on sim"
    assert out.splitlines()[-1] == f"{len(ALL_NAMES)} passed, 0 failed"
    assert all(name in out for name in ALL_NAMES)


def test_rig_check_on_a_served_visa_rig_passes(make_bench, tmp_path, capsys):
    bench = make_bench("visa")  # its servers; the command opens a rig of its own on them
    res = bench._context["servers"].resources
    settings = RigSettings(*(InstrumentSettings("visa", res[n], dict(VISA_OPTIONS))
                             for n in ("generator", "digitizer", "daq")), clock="wall")
    path = tmp_path / "rig.toml"
    path.write_text(dumps_toml({"rig": settings.as_dict()}), encoding="utf-8")
    rc, out, _, err = _run(capsys, "--backend", "visa", "--config", str(path), "--json")
    failed = [c for c in out["checks"] if not c["ok"]] if out else err
    assert rc == 0, failed
    assert out["backend"] == "visa" and out["failed"] == 0


def test_rig_check_refuses_bad_input_with_one_line(capsys, tmp_path):
    rc, res, _, err = _run(capsys, "--config", str(tmp_path / "missing.toml"), "--json")
    assert rc == 2 and res is None and len(err.strip().splitlines()) == 1 and "config" in err


def _unused_port() -> int:
    """A loopback port nothing listens on (bound, then closed again)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_rig_that_cannot_be_opened_is_one_failed_check_named_open(capsys):
    rc, res, _, err = _run(capsys, "--backend", "ni", "--json")  # no NI runtime on this machine
    assert rc == 1, err
    assert tuple(res) == rig_cmds.CHECK_KEYS and res["backend"] == "ni"
    assert (res["passed"], res["failed"]) == (0, 1)
    [check] = res["checks"]
    assert check["name"] == "open" and not check["ok"] and "NI-FGEN" in check["detail"]
    assert len(check["detail"].splitlines()) == 1


def test_visa_ports_where_nothing_listens_fail_the_open_check(tmp_path, capsys):
    resource = f"TCPIP::127.0.0.1::{_unused_port()}::SOCKET"
    settings = RigSettings(*(InstrumentSettings("visa", resource, dict(VISA_OPTIONS)) for _ in range(3)),
                           clock="wall")
    path = tmp_path / "rig.toml"
    path.write_text(dumps_toml({"rig": settings.as_dict()}), encoding="utf-8")
    rc, res, _, err = _run(capsys, "--config", str(path), "--json")
    assert rc == 1, err
    assert res["backend"] == "visa" and (res["passed"], res["failed"]) == (0, 1)
    assert res["checks"][0]["name"] == "open" and resource in res["checks"][0]["detail"]
    rc, res, out, _ = _run(capsys, "--config", str(path))  # the table, with that one row
    assert rc == 1 and res is None
    lines = out.splitlines()
    assert lines[0] == "rig check on visa" and lines[1].split()[:2] == ["FAIL", "open"]
    assert lines[-1] == "0 passed, 1 failed"


def test_a_bad_option_is_bad_input_not_a_failed_check(tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text('[rig.generator]\noptions = { no_such_option = 1 }\n', encoding="utf-8")
    rc, res, out, err = _run(capsys, "--config", str(path), "--json")
    assert rc == 2 and res is None and out == ""
    assert len(err.strip().splitlines()) == 1 and "no_such_option" in err


# ------------------------------------------------------------------ broken instruments
class _Proxy:
    """The real instrument with one behaviour changed."""

    def __init__(self, inst) -> None:
        self._inst = inst

    def __getattr__(self, name):
        return getattr(self._inst, name)


class GainUnchecked(_Proxy):
    def configure(self, sample_rate_hz, gain_v):  # clamps silently instead of refusing
        self._inst.configure(sample_rate_hz, min(gain_v, self._inst.output_limit_v()))


class ForgetfulPlayback(_Proxy):
    def playback(self):
        return dataclasses.replace(self._inst.playback(), playing_info={})


class RangeUnchecked(_Proxy):
    def write(self, channel, value_v):  # clamps silently instead of refusing
        lo, hi = self._inst.output_range_v(channel)
        self._inst.write(channel, min(max(value_v, lo), hi))


class NoReadback(_Proxy):
    def output_v(self, channel):
        raise ReadbackUnavailable(f"DAQ {self._inst.resource!r} cannot read back {channel}")


class RecordUnchecked(_Proxy):
    def configure_horizontal(self, sample_rate_hz, record_samples):
        self._inst.configure_horizontal(sample_rate_hz, min(record_samples, self._inst.max_record_samples()))


BROKEN = {
    "gain accepted": ("generator", GainUnchecked, {"generator gain limit"}),
    "playback forgets info": ("generator", ForgetfulPlayback, {"generator playback"}),
    "Z range accepted": ("daq", RangeUnchecked, {"daq range limit"}),
    "no Z read-back": ("daq", NoReadback, {"z read-back"}),
    "record accepted": ("digitizer", RecordUnchecked, {"digitizer record limit"}),
}


def _broken_rig(case: str):
    instrument, wrapper, _ = BROKEN[case]
    rig = build_sim_rig(seed=0)
    return dataclasses.replace(rig, **{instrument: wrapper(getattr(rig, instrument))})


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_broken_instrument_fails_exactly_its_checks(case):
    rig = _broken_rig(case)
    rig.daq.write(rig.z_channel, 0.5)
    checks = selfcheck.run_checks(rig)
    assert {c.name for c in checks if not c.ok} == BROKEN[case][2], [c for c in checks if not c.ok]
    assert rig.plant.z_command_v == 0.5  # Z was put back where it was (or never moved)
    rig.close()


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_rig_check_exits_1_naming_the_failed_checks(case, monkeypatch, capsys):
    monkeypatch.setattr(rig_cmds, "open_rig", lambda settings: _broken_rig(case))
    rc, res, _, _ = _run(capsys, "--json")
    assert rc == 1
    assert {c["name"] for c in res["checks"] if not c["ok"]} == BROKEN[case][2]
    assert (res["passed"], res["failed"]) == (len(ALL_NAMES) - 1, 1)
