"""``afm-lab zloop --config FILE`` / ``--backend visa``: the Z loop on the benchtop rig an
in-process ``serve-sim`` serves on 127.0.0.1 (ephemeral ports, pyvisa-py), and on a
simulated rig described by a TOML file.

The wall-clock run asserts only what real time guarantees: the loop ran, and the Z it
left equals the drift the server's plant accumulated while the loop ran, with bounds
taken from the wall time the command took (not from how punctual its ticks were)."""

from __future__ import annotations

import json
import math
import time

import pytest

from afm_lab.cli.main import main
from afm_lab.cli.zloop_cmds import ZLOOP_KEYS
from afm_lab.config.limits import AWG_33500B, LAB
from afm_lab.config.settings import InstrumentSettings, RigSettings, dumps_toml
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.instruments.visa_awg import VisaAwg
from afm_lab.sim.emulators.server import SimInstrumentServers
from afm_lab.zcontrol import default_pi_gains, z_nm_per_daq_v

#: RMS photodiode volts per nm of (first-harmonic) amplitude.
V_PER_NM = 1.0 / LAB.photodiode_nm_per_v / math.sqrt(2.0)
AWG_FS = 10e6
AWG_N = 100_000  # 100 Hz resolution: the resonance is a whole number of cycles
SETTLE_S = 0.05  # cantilever (2.7 ms) and RMS converter (1 ms) settle well within


def _run(capsys, *argv) -> tuple[int, dict | None, str]:
    rc = main(["zloop", *argv])
    out, err = capsys.readouterr()
    lines = [line for line in out.splitlines() if line.strip()]
    return rc, (json.loads(lines[0]) if lines and lines[0].startswith("{") else None), err


def _visa_config(tmp_path, servers) -> str:
    res = servers.resources
    opts = {"visa_library": "@py", "timeout_s": 30.0}  # generous: a loaded machine answers late
    settings = RigSettings(InstrumentSettings("visa", res["generator"], dict(opts)),
                           InstrumentSettings("visa", res["digitizer"], dict(opts)),
                           InstrumentSettings("visa", res["daq"], dict(opts)), clock="wall")
    path = tmp_path / "rig.toml"
    path.write_text(dumps_toml({"rig": settings.as_dict()}), encoding="utf-8")
    return str(path)


def test_zloop_on_the_served_visa_rig_takes_up_the_servers_drift(servers, tmp_path, capsys):
    plant = servers.plant
    cfg = plant.config
    # The operator's set-up, through the server's own AWG: a tone at resonance, then
    # tapping at 75 % of the free amplitude with the error reading 0 there.
    wf = design_biharmonic(cfg.resonance_hz, 24.0 / cfg.drive_gain_nm_per_v, 0.0, sample_rate_hz=AWG_FS,
                           n_samples=AWG_N, fgen=AWG_33500B, name="tone")
    awg = VisaAwg(servers.resources["generator"], {"visa_library": "@py", "timeout_s": 30.0})
    try:
        awg.configure(wf.sample_rate_hz, wf.gain_v)
        awg.write_waveform(wf.name, wf.samples_norm)
        awg.write_script(burst_script([wf.name]))
        awg.initiate()
        time.sleep(SETTLE_S)
        plant.engage(0.75 * plant.amplitude_nm())
        plant.error_setpoint_v = plant.rms_amplitude_v()
        assert plant.z_command_v == 0.0
        drift_nm_per_s, duration_s, tau_s = 1.0, 2.0, 0.1
        kp, ki = default_pi_gains(filter_tau_s=tau_s)  # a loop that settles in a fraction of a second
        t0 = time.perf_counter()
        plant.set_drift_nm_per_s(drift_nm_per_s)
        try:
            rc, res, err = _run(capsys, "--config", _visa_config(tmp_path, servers), "--duration-s", str(duration_s),
                                "--filter-tau-s", str(tau_s), "--kp", str(kp), "--ki", str(ki), "--json")
            plant.set_drift_nm_per_s(0.0)
            elapsed_s = time.perf_counter() - t0
        finally:
            plant.set_drift_nm_per_s(0.0)
        assert rc == 0, err
        assert tuple(res) == ZLOOP_KEYS
        assert res["periods"] >= 10  # 2 s of a 30 ms loop: ~66 ticks unless the machine is swamped
        assert res["period_mean_s"] >= 0.5 * LAB.zloop_period_s and res["period_p99_s"] > 0
        # The loop held the gap: the Z it left (the DAQ keeps its last output) is the drift
        # accumulated between the drift's start and the last tick, which lies between
        # the run's length and the whole command's wall time. The type-1 loop's ramp
        # error (drift / (nm_per_v ki) = 0.13 nm) and the tapping slope (~1) add a little.
        z_nm = plant.z_command_v * z_nm_per_daq_v()
        margin_nm = 0.3
        assert -drift_nm_per_s * elapsed_s - margin_nm <= z_nm <= -drift_nm_per_s * duration_s * 0.95 + margin_nm
        assert res["z_travel_nm"] == pytest.approx(abs(z_nm), abs=0.05)  # from Z = 0 at the start
        # Open loop the amplitude would have fallen ~2 nm by the end (RMS ~1.2 nm).
        assert res["error_rms_v"] / V_PER_NM < 0.5
        # The served instruments were not reset on open (the drive kept playing until
        # the rig closed at the end, which switched it off as every backend does).
        assert not servers.awg.channels[1].output
    finally:
        awg.close()


def test_zloop_backend_visa_refuses_a_virtual_clock_and_a_drift_before_connecting(capsys):
    # Nothing listens on the default ports here: the refusals come before any open.
    rc, res, err = _run(capsys, "--backend", "visa", "--clock", "virtual", "--json")
    assert rc == 2 and res is None and "clock" in err and len(err.strip().splitlines()) == 1
    rc, res, err = _run(capsys, "--backend", "visa", "--drift-nm-per-s", "0.2", "--json")
    assert rc == 2 and res is None and "drift_nm_per_s" in err


def test_zloop_backend_visa_without_a_server_fails_with_one_line(capsys):
    # A free port: serve-sim is not running there.
    srv = SimInstrumentServers(awg_port=0, scope_port=0, daq_port=0).start()
    res_free = srv.resources
    srv.stop()
    settings = RigSettings(*(InstrumentSettings("visa", res_free[n], {"visa_library": "@py", "timeout_s": 2.0})
                             for n in ("generator", "digitizer", "daq")), clock="wall")
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rig.toml"
        path.write_text(dumps_toml({"rig": settings.as_dict()}), encoding="utf-8")
        rc, res, err = _run(capsys, "--config", str(path), "--duration-s", "1", "--json")
    assert rc != 0 and res is None
    assert err.strip() and "Traceback" not in err


def test_zloop_config_of_a_simulated_rig_matches_backend_sim(tmp_path, capsys):
    path = tmp_path / "sim.toml"
    path.write_text('[rig]\nclock = "virtual"\nseed = 3\n[rig.plant]\ndrift_nm_per_s = 0.2\n', encoding="utf-8")
    rc, from_config, _ = _run(capsys, "--config", str(path), "--duration-s", "20", "--json")
    assert rc == 0 and tuple(from_config) == ZLOOP_KEYS
    rc, from_flags, _ = _run(capsys, "--backend", "sim", "--seed", "3", "--drift-nm-per-s", "0.2",
                             "--duration-s", "20", "--json")
    assert rc == 0
    numbers = [k for k, v in from_flags.items() if isinstance(v, (int, float))]
    # Same plant, same drift, same loop.
    assert {k: from_config[k] for k in numbers} == pytest.approx({k: from_flags[k] for k in numbers}, rel=1e-12)
    assert from_config["fault"] == from_flags["fault"] and from_config["saturation"] == from_flags["saturation"]
    # The slow default loop (2 s feedback filter) trails the ramp by about a second.
    assert from_config["z_travel_nm"] == pytest.approx(0.2 * 20, rel=0.1)
    # The command line's drift wins over the file's.
    rc, zero, _ = _run(capsys, "--config", str(path), "--drift-nm-per-s", "0", "--duration-s", "20", "--json")
    assert rc == 0 and zero["z_travel_nm"] < 0.05 * from_config["z_travel_nm"]


@pytest.mark.parametrize(
    "extra, field",
    [
        (["--backend", "ni"], "backend"),  # the file says sim
        (["--clock", "bogus"], None),  # argparse refuses it (exit 2)
    ],
)
def test_zloop_config_conflicts_exit_2(tmp_path, capsys, extra, field):
    path = tmp_path / "sim.toml"
    path.write_text("[rig]\n", encoding="utf-8")
    try:
        rc, res, err = _run(capsys, "--config", str(path), *extra, "--json")
    except SystemExit as exc:
        rc, res, err = exc.code, None, capsys.readouterr().err
    assert rc == 2 and res is None
    if field is not None:
        assert field in err and len(err.strip().splitlines()) == 1


def test_zloop_missing_or_bad_config_exits_2(tmp_path, capsys):
    rc, res, err = _run(capsys, "--config", str(tmp_path / "nope.toml"), "--json")
    assert rc == 2 and res is None and "config" in err
    bad = tmp_path / "bad.toml"
    bad.write_text('[rig.daq]\nbackend = "gpib"\n', encoding="utf-8")
    rc, res, err = _run(capsys, "--config", str(bad), "--json")
    assert rc == 2 and "rig.daq.backend" in err
