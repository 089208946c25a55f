"""`afm-lab image scan|compare`: the stable JSON keys, the metrics against `afm-lab analyze
image` on the exported files, the compare table, bad input (exit 2, one line, no file)
and outputs that exist. Small scans (16 px) so the tests stay fast."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from afm_lab.experiments.imaging import COMPARE_KEYS, PNG_NAMES, SUMMARY_KEYS
from cli_run import one_json, run_cli

SMALL = ("--size-um", "2", "--pixels", "16", "--lines", "12", "--rate-hz", "5", "--feedback-rate-hz", "2k")


def test_scan_json_keys_are_the_stable_ones(capsys, tmp_path):
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--B", "2", "--setpoint-fraction", "0.7",
                             "--pitch-um", "0.5", "--out", tmp_path / "s.h5", "--json")
    assert code == 0, err
    assert err == ""  # no progress lines with --json
    s = one_json(out)
    assert list(s)[:len(SUMMARY_KEYS)] == list(SUMMARY_KEYS)
    assert set(s) - set(SUMMARY_KEYS) <= {"status", "model"}
    assert s["lines"] == 12 and s["pixels"] == 16 and s["files"] == [str(tmp_path / "s.h5")]
    for key in ("height_error_rms_nm", "edge_error_rms_nm", "trace_retrace_rms_nm", "sharpness_radius"):
        assert isinstance(s[key], float)
    with h5py.File(tmp_path / "s.h5", "r") as f:
        settings = json.loads(f.attrs["settings_json"])
    assert settings["scan"]["line_rate_hz"] == 5.0 and settings["scan"]["B"] == 2.0
    assert settings["scan"]["setpoint_fraction"] == 0.7 and settings["sample"]["pitch_um"] == 0.5


def test_scan_text_output_and_progress(capsys, tmp_path):
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--png-dir", tmp_path / "png")
    assert code == 0, err
    assert "height error RMS" in out and "sharpness radius" in out
    assert "line 12/12" in err.splitlines()[-1] and "ETA" in err
    assert len(list((tmp_path / "png").glob("*.png"))) == len(PNG_NAMES) == 6  # the phase trace too


def test_metrics_match_analyze_image_on_the_exported_files(capsys, tmp_path):
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--out", tmp_path / "s.h5", "--gwy", tmp_path / "s.gwy",
                             "--json")
    assert code == 0, err
    s = one_json(out)
    # the .gwy alone: analyze finds the height trace/retrace pair by its titles
    code, out, err = run_cli(capsys, "analyze", "image", tmp_path / "s.gwy", "--json")
    assert code == 0, err
    a = one_json(out)
    assert a["sharpness_radius"] == pytest.approx(s["sharpness_radius"], rel=1e-9)
    assert a["trace_retrace_rms"] == pytest.approx(s["trace_retrace_rms_nm"] * 1e-9, rel=1e-9, abs=1e-21)  # in m
    # the trace channel against a second export holding the retrace (`runs export`)
    code, _, err = run_cli(capsys, "runs", "export", tmp_path / "s.h5", tmp_path / "retrace.gwy", "--dataset",
                           "height_retrace")
    assert code == 0, err
    code, out, err = run_cli(capsys, "analyze", "image", tmp_path / "s.gwy", "--channel", "Height (trace)",
                             "--retrace", tmp_path / "retrace.gwy", "--json")
    assert code == 0, err
    b = one_json(out)
    assert b["sharpness_radius"] == pytest.approx(s["sharpness_radius"], rel=1e-9)
    assert b["trace_retrace_rms"] == pytest.approx(s["trace_retrace_rms_nm"] * 1e-9, rel=1e-9, abs=1e-21)


def test_scan_of_an_npy_topography(capsys, tmp_path):
    rng = np.random.default_rng(7)
    np.save(tmp_path / "topo.npy", rng.normal(0.0, 2.0, (16, 16)))
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--sample", tmp_path / "topo.npy", "--gwy",
                             tmp_path / "topo.gwy", "--json")
    assert code == 0, err
    assert one_json(out)["files"] == [str(tmp_path / "topo.gwy")]


def test_compare_prints_one_row_per_b(capsys, tmp_path):
    code, out, err = run_cli(capsys, "image", "compare", *SMALL, "--B", "0,2,10", "--out-dir", tmp_path / "cmp",
                             "--gwy", "--json")
    assert code == 0, err
    c = one_json(out)
    assert list(c) == ["rows", "files"]
    assert [r["B"] for r in c["rows"]] == [0.0, 2.0, 10.0]
    assert all(list(r) == list(COMPARE_KEYS) for r in c["rows"])
    assert len(c["files"]) == 6 and all((tmp_path / "cmp" / name).exists() for name in
                                        ("scan_B0.h5", "scan_B2.h5", "scan_B10.h5", "scan_B10.gwy"))
    code, out, err = run_cli(capsys, "image", "compare", *SMALL, "--B", "0,5")
    assert code == 0, err
    table = out.strip().splitlines()
    assert len(table) == 3 and table[0].split()[:3] == ["B", "B/Q", "sharpness"]
    assert [line.split()[0] for line in table[1:]] == ["0", "5"]


BAD = {
    "pixels": ("scan", "--pixels", "1"),
    "lines": ("scan", "--lines", "0"),
    "rate": ("scan", "--rate-hz", "0"),
    "size": ("scan", "--size-um", "-2"),
    "setpoint": ("scan", "--setpoint-fraction", "1.2"),
    "B": ("scan", "--B", "80"),
    "feedback_too_slow": ("scan", "--feedback-rate-hz", "100"),
    "model": ("scan", "--model", "exact"),
    "unknown_sample": ("scan", "--sample", "moon"),
    "missing_file": ("scan", "--sample", "missing.npy"),
    "empty_sample": ("scan", "--sample", ""),
    "sample_field_value": ("scan", "--pitch-um", "0"),
    "sample_field_text": ("scan", "--duty-cycle", "half"),
    "field_on_file": ("scan", "--sample", "TOPO", "--pitch-um", "1"),
    "nan_file": ("scan", "--sample", "NANTOPO"),
    "compare_B_range": ("compare", "--B", "0,80"),
    "compare_B_text": ("compare", "--B", "0,x"),
    "compare_B_twice": ("compare", "--B", "2,2"),
    "compare_gwy_without_dir": ("compare", "--gwy"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_exits_2_with_one_line_and_no_file(capsys, tmp_path, case):
    rng = np.random.default_rng(1)
    np.save(tmp_path / "topo.npy", rng.normal(0.0, 1.0, (8, 8)))
    nan = rng.normal(0.0, 1.0, (8, 8))
    nan[2, 2] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    command, *extra = BAD[case]
    extra = [str(tmp_path / "topo.npy") if a == "TOPO" else str(tmp_path / "nan.npy") if a == "NANTOPO" else a
             for a in extra]
    outputs = (("--out", tmp_path / "o" / "s.h5", "--gwy", tmp_path / "o" / "s.gwy") if command == "scan"
               else () if case == "compare_gwy_without_dir" else ("--out-dir", tmp_path / "o"))
    code, out, err = run_cli(capsys, "image", command, *SMALL, *extra, *outputs)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], err
    assert not (tmp_path / "o").exists()


def test_existing_outputs_are_refused_without_overwrite(capsys, tmp_path):
    (tmp_path / "s.gwy").write_bytes(b"old")
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--out", tmp_path / "s.h5", "--gwy", tmp_path / "s.gwy")
    assert code == 2 and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.h5").exists() and (tmp_path / "s.gwy").read_bytes() == b"old"
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--out", tmp_path / "s.h5", "--gwy", tmp_path / "s.gwy",
                             "--overwrite", "--json")
    assert code == 0, err
    assert (tmp_path / "s.gwy").read_bytes()[:4] == b"GWYP"
    # a run file is never overwritten
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--out", tmp_path / "s.h5", "--overwrite")
    assert code == 2 and "run file" in err
    code, out, err = run_cli(capsys, "image", "compare", *SMALL, "--B", "0,2", "--out-dir", tmp_path / "cmp")
    assert code == 0, err
    code, out, err = run_cli(capsys, "image", "compare", *SMALL, "--B", "3,2", "--out-dir", tmp_path / "cmp")
    assert code == 2 and "scan_B2.h5" in err
    assert not (tmp_path / "cmp" / "scan_B3.h5").exists()  # refused before the first scan


def test_scan_options_come_from_the_scan_descriptions():
    import argparse

    from afm_lab.cli.main import build_parser
    from afm_lab.config.params import describe
    from afm_lab.sim.imaging.settings import ScanEntries

    for command in ("scan", "compare"):
        parser = build_parser()
        for name in ("image", command):
            parser = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
        parser.populate()
        for d in describe(ScanEntries):
            action = next(a for a in parser._actions if a.dest == d.name or (d.name == "B" and a.dest == "b_values"))
            if action.dest == "b_values":  # compare: a list of B
                assert "--B" in action.option_strings
                continue
            assert d.option in action.option_strings
            assert action.help.replace("%%", "%") == d.help_text() and action.default == d.default
        rate = next(a for a in parser._actions if a.dest == "line_rate_hz")
        assert "--rate-hz" in rate.option_strings
        assert "--pitch-um" in next(a for a in parser._actions if a.dest == "sample_pitch_um").option_strings


@pytest.fixture
def ctrl_c_at_line_3(monkeypatch):
    """``scan_image`` raising KeyboardInterrupt after its third line (a Ctrl-C mid-scan)."""
    import afm_lab.experiments.imaging as imaging

    real = imaging.scan_image

    def scan(sample, entries, on_line=None, **kw):
        def line(i, r):
            on_line(i, r)
            if i == 2:
                raise KeyboardInterrupt

        return real(sample, entries, on_line=line, **kw)

    monkeypatch.setattr(imaging, "scan_image", scan)


def test_a_ctrl_c_scan_prints_its_summary_and_names_the_file_kept(capsys, tmp_path, ctrl_c_at_line_3):
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--out", tmp_path / "s.h5", "--json")
    assert code == 130, err
    s = one_json(out)
    assert s["status"] == "cancelled" and s["lines"] == 3 and s["files"] == [str(tmp_path / "s.h5")]
    with h5py.File(tmp_path / "s.h5", "r") as f:
        assert not f.attrs["complete"] and f.attrs["interrupted"]
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--out", tmp_path / "t.h5")
    assert code == 130, err
    assert out.startswith("cancelled: 3/12 lines") and f"kept the partial run file {tmp_path / 't.h5'}" in out


def test_a_ctrl_c_compare_prints_the_rows_so_far(capsys, tmp_path, ctrl_c_at_line_3):
    code, out, err = run_cli(capsys, "image", "compare", *SMALL, "--B", "0,2", "--out-dir", tmp_path / "cf", "--json")
    assert code == 130, err
    got = one_json(out)
    assert [r["B"] for r in got["rows"]] == [0.0] and got["rows"][0]["lines"] == 3
    assert got["files"] == [str(tmp_path / "cf" / "scan_B0.h5")]


def _refusal(capsys, *argv) -> str:
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, *argv)
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1, err
    return lines[0]


def test_misleading_sample_refusals_name_the_sample_and_the_cause(capsys, tmp_path):
    np.save(tmp_path / "line.npy", np.zeros(8))
    np.save(tmp_path / "stack.npy", np.zeros((2, 8, 8)))
    np.save(tmp_path / "huge.npy", np.full((8, 8), 1e300))
    from afm_lab.runfile import RunWriter

    with RunWriter(tmp_path / "run.h5") as w:
        w.add_result("x", {"a": 1})
    for name in ("line.npy", "stack.npy"):
        line = _refusal(capsys, "--sample", tmp_path / name)
        assert "--sample" in line and "--retrace" not in line and "2-D height map" in line
    line = _refusal(capsys, "--sample", tmp_path / "huge.npy")
    assert "--sample" in line and "height_nm" not in line
    line = _refusal(capsys, "--sample", tmp_path / "run.h5")
    assert "afm-lab runs export" in line and "utf-8" not in line
    line = _refusal(capsys, "--pixels", "1e308")
    assert "1e+308" in line and "0" * 20 not in line


def test_the_channel_loaded_is_recorded_and_chosen_with_channel(capsys, tmp_path):
    rng = np.random.default_rng(2)
    a, b = rng.normal(0.0, 1.0, (8, 8)), 5.0 + rng.normal(0.0, 1.0, (8, 8))
    np.savez(tmp_path / "two.npz", a=a, b=b)
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--sample", tmp_path / "two.npz", "--out",
                             tmp_path / "a.h5", "--json")
    assert code == 0, err
    code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--sample", tmp_path / "two.npz", "--channel", "b",
                             "--out", tmp_path / "b.h5", "--json")
    assert code == 0, err
    for name, channel in (("a.h5", "a"), ("b.h5", "b")):
        with h5py.File(tmp_path / name, "r") as f:
            source = json.loads(f.attrs["settings_json"])["sample"]["source"]
        assert source["file"] == str(tmp_path / "two.npz") and source["channel"] == channel
        assert source["channels"] == ["a", "b"] and source["pixels"] == [8, 8] and source["z_to_nm"] == 1.0
    line = _refusal(capsys, "--sample", tmp_path / "two.npz", "--channel", "c", "--out", tmp_path / "c.h5")
    assert "--channel" in line and "a, b" in line and not (tmp_path / "c.h5").exists()


def test_sample_option_help_shows_each_samples_default_and_limits(capsys):
    code, out, err = run_cli(capsys, "image", "scan", "--help")
    assert code == 0
    text = " ".join(out.split())
    assert "default: grating 0.02, step 0" in text  # --edge-width-um: one name, two defaults
    assert "default: grating 20, step 20; limits: grating 0 < x" in text
    assert "(default: the sample's)" not in text


def test_sigterm_mid_scan_keeps_the_lines_done_as_ctrl_c_does(capsys, tmp_path, monkeypatch):
    import os
    import signal

    import afm_lab.experiments.imaging as imaging

    real = imaging.scan_image

    def scan(sample, entries, on_line=None, **kw):
        def line(i, r):
            on_line(i, r)
            if i == 2:
                os.kill(os.getpid(), signal.SIGTERM)  # delivered to the handler before the next line

        return real(sample, entries, on_line=line, **kw)

    monkeypatch.setattr(imaging, "scan_image", scan)
    from afm_lab import interrupts

    before = signal.getsignal(signal.SIGTERM)
    try:
        code, out, err = run_cli(capsys, "image", "scan", *SMALL, "--out", tmp_path / "s.h5", "--json")
    finally:
        interrupts.clear()  # the request the handler recorded: later tests scan in this process
    assert code == 130, err
    s = one_json(out)
    assert s["status"] == "cancelled" and 3 <= s["lines"] < 12
    with h5py.File(tmp_path / "s.h5", "r") as f:
        assert not f.attrs["complete"] and f.attrs["interrupted"]
    assert signal.getsignal(signal.SIGTERM) == before
