"""Bad values a review found getting through (or named wrongly): each is refused with
exit status 2 and one line naming the field the operator gave, before any work starts."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from afm_lab.cli.main import main
from afm_lab.config.limits import SIM_INPUT, SIZES
from afm_lab.errors import InputError, LimitExceeded


def _one_line(capsys, argv: list[str], rc: int = 2) -> str:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own refusals
        code = exc.code
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == rc, (argv, err)
    assert len(lines) == 1, (argv, err)
    assert "Traceback" not in err and "internal error" not in err, err
    return lines[0]


# ----------------------------------------------------------------------------- plant seed
@pytest.mark.parametrize("toml, field", [
    ("[rig.plant]\nseed = -1\n", "rig.plant.seed=-1"),
    ("[rig.plant]\nseed = 99999999999999999999\n", "rig.plant.seed="),
    (f"[rig.plant]\nseed = {SIZES.max_seed + 1}\n", "rig.plant.seed="),
    (f"[rig]\nseed = {SIZES.max_seed + 1}\n", "rig.seed="),
    ("[rig.plant]\nq = -5\n", "rig.plant.q=-5"),
    ("[rig.plant]\nsurface = { kind = \"x\" }\n", "rig.plant.surface.kind="),
])
@pytest.mark.parametrize("command", [["withdraw"], ["rig", "check"], ["gui"]])
def test_a_bad_plant_value_is_refused_at_load(capsys, tmp_path, monkeypatch, toml, field, command):
    monkeypatch.setenv("QT_QPA_PLATFORM", "offscreen")
    path = tmp_path / "rig.toml"
    path.write_text(toml)
    line = _one_line(capsys, [*command, "--config", str(path)])
    assert field in line and str(path) in line


def test_the_plant_seed_range_is_the_seed_option_range():
    from afm_lab.sim.plant.config import VirtualAFMConfig, plant_config_from

    assert VirtualAFMConfig(seed=SIZES.max_seed).seed == SIZES.max_seed
    for seed in (-1, SIZES.max_seed + 1, 1.5, True):
        with pytest.raises(InputError) as err:
            VirtualAFMConfig(seed=seed)
        assert err.value.field == "seed" and str(SIZES.max_seed) in err.value.limit
    with pytest.raises(InputError) as err:
        plant_config_from({"seed": -1})
    assert err.value.field == "rig.plant.seed"


# ----------------------------------------------------------------------------- --scheduler
BAD_SCHEDULERS = ["garbage", "", "tcp://256.1.1.1:99999", "tcp://256.1.1.1:99", "tcp://host:0", "http://host:8786",
                  "tcp://:8786", "tcp://host", "tcp://[zz]:8786", "tcp://bad_host!:8786"]


@pytest.mark.parametrize("address", BAD_SCHEDULERS)
@pytest.mark.parametrize("argv", [["sweep", "--xs", "1,2", "--beta", "0.9:1.1:0.1"], ["figures", "--out", "figs"]],
                         ids=lambda a: a[0])
def test_a_malformed_scheduler_is_refused_at_parse(capsys, tmp_path, monkeypatch, address, argv):
    monkeypatch.chdir(tmp_path)
    line = _one_line(capsys, [*argv, "--scheduler", address])
    assert line.startswith(f"afm-lab: error: scheduler={address!r}") and "tcp://HOST:PORT" in line
    assert "is not used" not in line
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "tcp://[::1]:8786", "tcp://sched-1.lab.local:1",
                                     "tcp://localhost:65535"])
def test_a_well_formed_scheduler_address_passes(address):
    from afm_lab.sim.physics.parallel import check_scheduler_address

    assert check_scheduler_address(address) == address


def test_a_scheduler_that_does_not_answer_is_one_line_naming_it(capsys, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    from afm_lab.sim.physics import parallel

    monkeypatch.setattr(parallel, "SCHEDULER_CONNECT_TIMEOUT_S", 0.5)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    monkeypatch.chdir(tmp_path)
    line = _one_line(capsys, ["sweep", "--xs", "1,2", "--beta", "0.9:1.1:0.1", "--scheduler", address])
    assert line.startswith(f"afm-lab: error: scheduler={address!r}") and "answers within 0.5 s" in line


# ----------------------------------------------------------------------------- drive design
DESIGN = ["drive", "design", "--freq-hz", "300000", "--drive-v", "1"]


@pytest.mark.parametrize("args, field", [
    (["--fs", "1e-300"], "fs"), (["--fs", "1"], "fs"), (["--fs", "1e9"], "fs"),
    (["--samples", "2"], "samples"), (["--samples", "18"], "samples"),
    (["--samples", "100000000"], "samples"),
    (["--memory-bytes", "3"], "memory_bytes"), (["--memory-bytes", "63"], "memory_bytes"),
])
def test_drive_design_names_the_option(capsys, args, field):
    assert _one_line(capsys, [*DESIGN, *args]).startswith(f"afm-lab: error: {field}=")


def test_plan_names_fs(capsys):
    line = _one_line(capsys, ["drive", "plan", "--start-hz", "290000", "--stop-hz", "300000", "--step-hz", "100",
                              "--fs", "1e-300"])
    assert line.startswith("afm-lab: error: fs=")


def test_quantize_frequency_refuses_a_vanishing_rate():
    from afm_lab.drive.limits import check_sample_rate
    from afm_lab.drive.waveform import quantize_frequency

    with pytest.raises(LimitExceeded) as err:
        quantize_frequency(300e3, 1e-300, 1000)
    assert err.value.field == "sample_rate_hz"
    with pytest.raises(LimitExceeded):
        check_sample_rate(1e-300)


# ----------------------------------------------------------------------------- analysis
def test_a_3d_npy_image_is_refused(capsys, tmp_path):
    path = tmp_path / "big3d.npy"
    np.save(path, np.zeros((2, 3, 4)))
    line = _one_line(capsys, ["analyze", "image", str(path)])
    assert str(path) in line and "2-D" in line and "(2, 3, 4)" in line


def test_analyze_record_names_freq_hz(capsys, tmp_path):
    path = tmp_path / "rec.dat"
    t = np.arange(4000) / 1e6
    np.savetxt(path, np.sin(2 * np.pi * 3e4 * t))
    line = _one_line(capsys, ["analyze", "record", str(path), "--fs", "1e6", "--freq-hz", "1e308"])
    assert line.startswith("afm-lab: error: freq_hz=") and "Nyquist" in line


# ----------------------------------------------------------------------------- freqresp
@pytest.mark.parametrize("args, field", [(["--step-hz", "1e-3"], "step_hz"),
                                         (["--record-resolution-hz", "1e-3"], "record_resolution_hz")])
def test_freqresp_names_the_resolution_that_needs_too_long_a_record(capsys, tmp_path, monkeypatch, args, field):
    monkeypatch.chdir(tmp_path)
    line = _one_line(capsys, ["freqresp", *args])
    assert line.startswith(f"afm-lab: error: {field}=") and ">= " in line and "Hz" in line
    assert "n_samples" not in line


# ----------------------------------------------------------------------------- steps per period
def test_steps_per_period_has_one_limit(capsys):
    from afm_lab.cli.sim_cmds import STEPS_PER_PERIOD
    from afm_lab.sim.physics.steady import IntegrationSettings

    low = SIM_INPUT.min_steps_per_period
    assert STEPS_PER_PERIOD.limit_text.startswith(f"{low} <= x")
    IntegrationSettings(steps_per_period=low)
    with pytest.raises(InputError):
        IntegrationSettings(steps_per_period=low - 1)
    line = _one_line(capsys, ["sweep", "--xs", "1", "--steps-per-period", str(low - 1)])
    assert line.startswith("afm-lab: error: steps_per_period=") and f"{low} <= x" in line
