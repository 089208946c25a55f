"""``afm-lab drive design`` / ``afm-lab drive plan``: JSON keys, files, exit status 2."""

from __future__ import annotations

import json

import numpy as np
import pytest

from afm_lab.cli.main import main
from afm_lab.fgen_script import parse_script, waveform_names

DESIGN = ["drive", "design", "--freq-hz", "294900", "--drive-v", "0.025", "--B", "2",
          "--fs", "100e6", "--samples", "1000000"]
KEYS = {"freq_hz", "freq_error_hz", "cycles", "samples", "peak_v", "gain_v", "max_B"}


def _json(capsys, argv):
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    return json.loads(out)


def test_design_json_has_exactly_the_issue_keys(capsys):
    result = _json(capsys, DESIGN + ["--json"])
    assert set(result) == KEYS
    assert result["freq_hz"] == 294900.0 and result["cycles"] == 2949 and result["samples"] == 1_000_000
    assert result["peak_v"] == pytest.approx(0.075) and result["gain_v"] == result["peak_v"]
    assert result["max_B"] == pytest.approx(10 / 0.025 - 1)
    assert result["freq_error_hz"] == 0.0


def test_design_script_and_out_file(capsys, tmp_path):
    path = tmp_path / "drive.npy"
    result = _json(capsys, DESIGN + ["--script", "--name", "wfmA", "--out", str(path), "--json"])
    assert set(result) == KEYS | {"script"}
    script = parse_script(result["script"])
    assert waveform_names(script) == {"wfmA", "wfmA_next"}
    samples = np.load(path)
    assert samples.shape == (1_000_000,) and samples.dtype == np.float64
    assert np.max(np.abs(samples)) == pytest.approx(1.0)


def test_design_trajectory_mode(capsys):
    result = _json(capsys, ["drive", "design", "--freq-hz", "294900", "--K-nm", "20", "--gamma", "0.1",
                            "--Q", "100", "--k", "7.5", "--drive-gain-nm-per-v", "960", "--json"])
    assert KEYS <= set(result)
    assert result["A_v"] == pytest.approx(20 / 960)
    assert result["B"] == pytest.approx(0.1 * (9 * 100**2 + 4) ** 0.5, rel=1e-6)
    assert result["B_approx"] == pytest.approx(30.0)
    assert result["A_approx_force_nN"] == pytest.approx(20 * 7.5 / 100)


def test_design_min_freq_error_and_memory_bytes(capsys):
    result = _json(capsys, ["drive", "design", "--freq-hz", "123456.7", "--drive-v", "0.1", "--fs", "10e6",
                            "--samples", "20000", "--memory-bytes", "80000", "--min-freq-error", "--json"])
    plain = _json(capsys, ["drive", "design", "--freq-hz", "123456.7", "--drive-v", "0.1", "--fs", "10e6",
                           "--samples", "20000", "--memory-bytes", "80000", "--json"])
    assert abs(result["freq_error_hz"]) < abs(plain["freq_error_hz"])
    assert result["samples"] <= 20000


def test_design_text_output(capsys):
    assert main(DESIGN) == 0
    out = capsys.readouterr().out
    assert "freq_hz: 294900.0" in out and "max_B:" in out


@pytest.mark.parametrize(
    "argv, field, limit",
    [
        (DESIGN[:6] + ["--B", "500"], "B", "-399 <= B <= 399 for A = 0.025 V"),
        (DESIGN + ["--memory-bytes", "2000000"], "samples", "largest N that fits: 500000"),
        (DESIGN[:8] + ["--samples", "1000001"], "samples", "multiple of 4"),
        (DESIGN[:6] + ["--fs", "1e9"], "fs", "<= 1e+08"),
        (["drive", "design", "--freq-hz", "294900", "--K-nm", "20", "--gamma", "0.3"], "gamma", "-0.25 < x < 0.25"),
        (["drive", "design", "--freq-hz", "294900"], "drive", "give either --drive-v"),
        (["drive", "design", "--freq-hz", "294900", "--drive-v", "1", "--K-nm", "2"], "drive", "give either"),
        (["drive", "plan", "--start-hz", "290000", "--stop-hz", "300000", "--step-hz", "10"], "step_hz", "resolution"),
        (["drive", "plan", "--start-hz", "290000", "--stop-hz", "300000", "--step-hz", "100",
          "--direction", "both"], "direction", "up, down, up-down"),
    ],
)
def test_out_of_range_exits_2_with_one_line(capsys, argv, field, limit):
    assert main(argv + ["--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"afm-lab: error: {field}=") and limit in lines[0]


def test_plan_json(capsys):
    result = _json(capsys, ["drive", "plan", "--start-hz", "290000", "--stop-hz", "300000", "--step-hz", "100",
                            "--direction", "up-down", "--json"])
    assert result["n_points"] == 201 and len(result["points"]) == 201
    assert result["direction"] == "up-down" and result["settle_cycles"] == 800
    assert {"settle_s", "acquire_s", "freq_hz", "freq_error_hz", "requested_hz"} <= set(result["points"][0])
    assert result["points"][-1]["freq_hz"] == 290000.0


def test_plan_text(capsys):
    assert main(["drive", "plan", "--start-hz", "290000", "--stop-hz", "290200", "--step-hz", "100"]) == 0
    out = capsys.readouterr().out
    assert out.count(" Hz -> ") == 3
