"""`afm-lab analyze record|groups|image` and `afm-lab runs show|export`: JSON keys, exit 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from afm_lab.analysis.tables import TABLE_4_1_CSV
from afm_lab.config.limits import LAB, SCOPE_5122
from afm_lab.instruments.base import Record
from afm_lab.runfile import RunWriter, export_text

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from cli_run import one_json, run_cli  # noqa: E402
from test_analysis_images import grains, write_gwy  # noqa: E402
from test_analysis_records import step_record  # noqa: E402

FS = SCOPE_5122.default_sample_rate_hz
F = LAB.resonance_hz


@pytest.fixture()
def step_run(tmp_path):
    x = step_record(n_cycles=6000, step_cycle=2500, tau_cycles=30.0, noise_v=0.02, seed=3)
    path = tmp_path / "step.h5"
    with RunWriter(path, note="cli test", settings={"drive": {"freq_hz": F}}) as run:
        run.add_record("photodiode", Record(x, FS, vertical_range_vpp=2.0), meta={"z_step_nm": 2.0})
        run.add_table("sweep", {"freq_hz": np.arange(3.0)}, units={"freq_hz": "Hz"})
        run.add_result("r", {"a": 1})
    return path, x


def test_analyze_record_run_file_json(capsys, step_run):
    path, _ = step_run
    code, out, err = run_cli(capsys, "analyze", "record", str(path), "--json")
    assert code == 0, err
    d = one_json(out)
    assert d["freq_hz"] == F and d["freq_source"] == "given" and d["record"] == "photodiode"
    assert abs(d["step"]["cycle"] - 2500) <= 20 and d["step"]["method"] == "auto"
    assert d["change_v"] == pytest.approx(0.02, rel=0.05)
    assert d["step_nm"] == 2.0 and d["sensitivity_v_per_nm"] == pytest.approx(d["change_v"] / 2.0)
    for side in ("before", "after"):
        assert set(d[side]) == {"first_cycle", "n_cycles", "mean_v", "interval_hist_v", "interval_t_v"}
    assert set(d["cycles"]) >= {"n_cycles", "mean_v", "std_v", "min_v", "max_v"}
    assert set(d["lockin"]) == {"h1", "h2"}


def test_analyze_record_text_file_with_manual_step(capsys, tmp_path, step_run):
    _, x = step_run
    txt = export_text(Record(x, FS), tmp_path / "x15.txt")
    code, out, err = run_cli(capsys, "analyze", "record", str(txt), "--fs", str(FS), "--freq-hz", str(F),
                             "--step-cycle", "2500", "--window-cycles", "800", "--json")
    assert code == 0, err
    d = one_json(out)
    assert d["step"]["method"] == "manual" and d["step"]["cycle"] == 2500
    assert d["before"]["n_cycles"] == 800 and d["sensitivity_v_per_nm"] is None
    code, out, err = run_cli(capsys, "analyze", "record", str(txt), "--fs", str(FS), "--freq-hz", str(F))
    assert code == 0 and "sensitivity: n/a" in out


def test_analyze_groups_json_keys_exact(capsys):
    code, out, err = run_cli(capsys, "analyze", "groups", str(TABLE_4_1_CSV), "--json")
    assert code == 0, err
    d = one_json(out)
    assert list(d) == ["groups"]
    assert [g["label"] for g in d["groups"]] == ["0", "0.01", "0.02", "0.03", "0.04", "0.05", "0.1", "0.15"]
    for g in d["groups"]:
        assert list(g) == ["label", "n", "mean", "variance", "p_student", "p_welch", "change_percent",
                           "p_dunnett", "p_holm"]  # issue 18 added the corrected p-values at the end
    assert d["groups"][0]["p_student"] is None and d["groups"][0]["change_percent"] == 0.0
    assert d["groups"][6]["change_percent"] == pytest.approx(1.0, abs=0.05)
    code, out, _ = run_cli(capsys, "analyze", "groups", str(TABLE_4_1_CSV), "--baseline", "0.04",
                           "--column", "change", "--json")
    d = one_json(out)
    assert d["groups"][4]["p_welch"] is None
    assert d["groups"][0]["change_percent"] == pytest.approx(21.3, abs=0.05)


def test_analyze_image_json(capsys, tmp_path):
    img = grains(128)
    np.save(tmp_path / "one.npy", img)
    code, out, err = run_cli(capsys, "analyze", "image", str(tmp_path / "one.npy"), "--json")
    assert code == 0, err
    d = one_json(out)
    assert list(d) == ["sharpness_radius"] and d["sharpness_radius"] > 0
    write_gwy(tmp_path / "scan.gwy", {"Height": img, "Height (retrace)": img + 0.5})
    code, out, _ = run_cli(capsys, "analyze", "image", str(tmp_path / "scan.gwy"), "--json")
    d = one_json(out)
    assert list(d) == ["sharpness_radius", "trace_retrace_rms"] and d["trace_retrace_rms"] == pytest.approx(0.5)
    np.save(tmp_path / "two.npy", img + 0.25)
    code, out, _ = run_cli(capsys, "analyze", "image", str(tmp_path / "one.npy"), "--retrace",
                           str(tmp_path / "two.npy"), "--json")
    assert one_json(out)["trace_retrace_rms"] == pytest.approx(0.25)


def test_runs_show_and_export(capsys, step_run, tmp_path):
    path, x = step_run
    code, out, err = run_cli(capsys, "runs", "show", str(path), "--json")
    assert code == 0, err
    d = one_json(out)
    assert d["note"] == "cli test" and d["complete"] is True and d["settings_sections"] == ["drive"]
    assert d["records"][0]["name"] == "photodiode" and d["records"][0]["n_samples"] == x.size
    assert d["tables"] == [{"name": "sweep", "columns": ["freq_hz"], "n_rows": 3}] and d["results"] == ["r"]
    code, out, _ = run_cli(capsys, "runs", "show", str(path), "--settings", "--json")
    assert one_json(out)["settings"] == {"drive": {"freq_hz": F}}
    code, out, _ = run_cli(capsys, "runs", "show", str(path))
    assert code == 0 and "record photodiode" in out
    dest = tmp_path / "out.txt"
    code, out, _ = run_cli(capsys, "runs", "export", str(path), str(dest), "--json")
    assert code == 0 and one_json(out)["n_samples"] == x.size
    assert np.array_equal(np.loadtxt(dest), x)
    before = dest.read_bytes()
    code, out, err = run_cli(capsys, "runs", "export", str(path), str(dest))
    assert code == 2 and "refusing to overwrite" in err and dest.read_bytes() == before


@pytest.mark.parametrize("make, argv", [
    (lambda d: (d / "x.h5").write_text("junk"), ["analyze", "record", "{d}/x.h5", "--json"]),
    (lambda d: None, ["analyze", "record", "{d}/missing.h5"]),
    (lambda d: (d / "x.txt").write_text("1\n2\nthree\n"), ["analyze", "record", "{d}/x.txt", "--fs", "25e6"]),
    (lambda d: (d / "x.txt").write_text("1\n2\n3\n"), ["analyze", "record", "{d}/x.txt", "--fs", "25e6",
                                                       "--freq-hz", "294900"]),
    (lambda d: (d / "x.txt").write_text("1\n2\n"), ["analyze", "record", "{d}/x.txt"]),
    (lambda d: (d / "x.txt").write_text("1\n2\n"), ["analyze", "record", "{d}/x.txt", "--fs", "abc"]),
    (lambda d: (d / "g.csv").write_text("B/Q,change\n0,0.1\n0,x\n"), ["analyze", "groups", "{d}/g.csv", "--json"]),
    (lambda d: (d / "g.csv").write_text("B/Q,change\n0,0.1\n0,0.2\n"), ["analyze", "groups", "{d}/g.csv",
                                                                       "--baseline", "9"]),
    (lambda d: (d / "g.csv").write_bytes(b"\xff\xfe\x00garbage"), ["analyze", "groups", "{d}/g.csv"]),
    (lambda d: (d / "i.gwy").write_bytes(b"GWYPxx"), ["analyze", "image", "{d}/i.gwy", "--json"]),
    (lambda d: (d / "i.txt").write_text("1 2\n3\n"), ["analyze", "image", "{d}/i.txt"]),
    (lambda d: (d / "r.h5").write_text("junk"), ["runs", "show", "{d}/r.h5", "--json"]),
])
def test_malformed_input_exits_2_with_one_line(capsys, tmp_path, make, argv):
    make(tmp_path)
    code, out, err = run_cli(capsys, *[a.format(d=tmp_path) for a in argv])
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and "error" in err


def test_console_entry_point_runs_groups():
    proc = subprocess.run([sys.executable, "-m", "afm_lab", "analyze", "groups", str(TABLE_4_1_CSV), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert len(json.loads(proc.stdout)["groups"]) == 8


def test_runs_recover(capsys, tmp_path):
    run = RunWriter(tmp_path / "crashed.h5", keep_partial_on_abort=True)
    run.add_record("a", Record(np.arange(5.0), FS))
    run.abort()
    code, out, err = run_cli(capsys, "runs", "recover", str(run.tmp_path), str(tmp_path / "saved.h5"), "--json",
                             "--keep")
    assert code == 0, err
    assert one_json(out)["records"] == ["a"]
    code, out, err = run_cli(capsys, "runs", "recover", str(run.tmp_path), str(tmp_path / "saved.h5"))
    assert code == 2 and "refusing to overwrite" in err
