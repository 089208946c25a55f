"""CLI surface of the simulation subcommands (issue 2): JSON keys, exit status 2."""

import csv
import json

import pytest

from afm_lab.cli.main import main


def _run_json(capsys, argv):
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 0, err
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1  # exactly one JSON object on stdout
    return json.loads(lines[0]), err


def test_sweep_json_keys(capsys):
    obj, err = _run_json(capsys, ["sweep", "--xs", "0.5", "--B", "0", "--beta", "0.9:1.0:0.01",
                                  "--direction", "both", "--json"])
    for key in ("beta", "amplitude", "amplitude_h1", "drop_beta", "jump_beta", "periods"):
        assert key in obj
    assert len(obj["beta"]) == len(obj["amplitude"]) == len(obj["periods"]) == 22
    assert obj["drop_beta"] is None
    assert "sweep" in err  # progress on stderr


def test_sweep_lj_and_several_xs(capsys):
    obj, _ = _run_json(capsys, ["sweep", "--xs", "0.5,0.7", "--beta", "0.95:1.0:0.01", "--force", "lj",
                                "--workers", "1", "--json", "--quiet"])
    assert obj["xs"] == [0.5, 0.7] and len(obj["amplitude"]) == 2 and len(obj["amplitude"][0]) == 6


def test_sweep_general_harmonics_equal_b(capsys):
    a, _ = _run_json(capsys, ["sweep", "--xs", "0.5", "--B", "3", "--beta", "1.0:1.01:0.005", "--json", "--quiet"])
    b, _ = _run_json(capsys, ["sweep", "--xs", "0.5", "--harmonics", "1:1:0,2:3:0", "--beta", "1.0:1.01:0.005",
                              "--json", "--quiet"])
    assert a["amplitude"] == b["amplitude"]
    assert main(["sweep", "--xs", "0.5", "--harmonics", "0:1:0"]) == 2
    assert main(["sweep", "--xs", "0.5", "--harmonics", "1:x"]) == 2


def test_sensitivity_json(capsys):
    obj, _ = _run_json(capsys, ["sensitivity", "--xs", "0.8", "--B", "0", "--beta", "1.0", "--dxs", "-0.1", "--json"])
    assert set(["sensitivity", "amplitude_before", "amplitude_after"]) <= set(obj)
    assert obj["sensitivity"] == pytest.approx(1.0, abs=0.05)


def test_step_json(capsys, tmp_path):
    trace = tmp_path / "trace.csv"
    obj, _ = _run_json(capsys, ["step", "--xs", "0.5", "--B", "10", "--beta", "1.5", "--dxs", "-0.0375",
                                "--post-tau", "1200", "--trace-csv", str(trace), "--json", "--quiet"])
    assert set(["sensitivity", "amplitude_before", "amplitude_after", "settling_periods"]) <= set(obj)
    assert obj["settling_periods"] > 0 and obj["sensitivity"] > 1.5
    assert trace.read_text().startswith("tau")


@pytest.mark.parametrize("argv,needle", [
    (["sweep", "--xs", "0.5", "--B", "75"], "B=75.0 is out of range: |B| < 3Q/4 = 75"),
    (["sweep", "--xs", "0.5", "--B", "-76"], "|B| < 3Q/4"),
    (["sweep", "--xs", "0", "--beta", "1"], "xs=0.0 is out of range: a finite xs > 0"),
    (["sweep", "--xs", "0.5", "--beta", "1.1:0.9:0.01"], "the range is empty"),
    (["sweep", "--xs", "0.5", "--beta", "0:1:0.5"], "beta=0.0 is out of range: a finite beta > 0"),
    (["sensitivity", "--xs", "0.5", "--beta", "-1"], "beta=-1.0 is out of range: a finite beta > 0"),
    (["step", "--xs", "-0.2", "--beta", "1"], "xs=-0.2"),
])
def test_bad_arguments_exit_2_with_one_line(capsys, argv, needle):
    rc = main(argv + ["--json"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]


def test_figures_subset(capsys, tmp_path):
    rc = main(["figures", "--out", str(tmp_path), "--only", "3.6,4.6", "--workers", "1"])
    out, err = capsys.readouterr()
    assert rc == 0
    assert err.count("figures [") == 2  # one progress line per figure
    for name in ("fig_3_6", "fig_4_6"):
        png = tmp_path / f"{name}.png"
        assert png.stat().st_size > 20_000
        with open(tmp_path / f"{name}.csv") as fh:
            rows = list(csv.reader(fh))
        assert len(rows) > 100
    rc = main(["figures", "--out", str(tmp_path), "--only", "9.9"])
    assert rc == 2


def test_sweep_method_key_and_both_methods_agree(capsys):
    argv = ["sweep", "--xs", "0.4", "--beta", "0.95:1.05:0.01", "--json", "--quiet"]
    default, _ = _run_json(capsys, argv)
    integ, _ = _run_json(capsys, argv + ["--method", "integrate"])
    assert default["method"] == "shooting" and integ["method"] == "integrate"
    assert set(default) == set(integ)
    assert max(abs(a - b) for a, b in zip(default["amplitude"], integ["amplitude"])) < 1e-4
    assert sum(default["periods"]) < sum(integ["periods"])


BRANCH_KEYS = ("beta", "amplitude", "amplitude_h1", "stable", "multiplier_max", "folds", "period_doublings",
               "xs", "B")


def test_branches_json_keys_beta_direction(capsys):
    obj, err = _run_json(capsys, ["branches", "--xs", "0.5", "--B", "0", "--beta", "0.9:1.8", "--json"])
    for key in BRANCH_KEYS:
        assert key in obj
    n = len(obj["beta"])
    assert n == len(obj["amplitude"]) == len(obj["amplitude_h1"]) == len(obj["stable"]) == len(obj["multiplier_max"])
    assert obj["xs"] == 0.5 and obj["B"] == 0.0
    assert {f["kind"] for f in obj["folds"]} == {"drop", "jump"}
    assert all(set(f) >= {"beta", "amplitude", "kind"} for f in obj["folds"])
    assert False in obj["stable"] and True in obj["stable"]
    assert "branches" in err


def test_branches_json_keys_xs_direction(capsys):
    obj, _ = _run_json(capsys, ["branches", "--beta", "1.0", "--xs", "0.3:1.2", "--harmonics", "1:1:0,2:2:0",
                                "--json", "--quiet"])
    for key in BRANCH_KEYS:
        assert key in obj
    assert obj["beta"] == 1.0 and len(obj["xs"]) == len(obj["amplitude"]) and obj["B"] == 2.0


@pytest.mark.parametrize("argv", [["branches", "--xs", "0.5", "--beta", "1.0"],
                                  ["branches", "--xs", "0.2:0.5", "--beta", "0.9:1.0"],
                                  ["branches", "--xs", "0.5", "--beta", "1.2:0.9"]])
def test_branches_bad_ranges_exit_2(capsys, argv):
    assert main(argv) == 2
    _, err = capsys.readouterr()
    assert len([line for line in err.splitlines() if line.strip()]) == 1
