"""The headless demo and the experiment CLI (issue 7).

The demo runs once, through ``afm-lab demo --out DIR --quick --json``, with the quick
settings shrunk further for the test (fewer points and repeats; the stages, the B/Q set
and the report are the same). The full demo's timing is in
benchmarks/bench_experiments.py.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from afm_lab.cli.experiment_cmds import DEMO_KEYS
from afm_lab.cli.main import main
from afm_lab.errors import InputError
from afm_lab.experiments import demo as demo_mod
from afm_lab.experiments.demo import IMAGING_B_OVER_Q, SERIES_B_OVER_Q, DemoResult, DemoSettings, run_demo
from afm_lab.runfile import open_run

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


_QUICK = DemoSettings.for_mode  # the real one (the fixture patches the class attribute)


def tiny_settings(quick: bool, seed: int = 0) -> DemoSettings:
    base = _QUICK(True, seed)
    return replace(base, freqresp_start_hz=291e3, freqresp_stop_hz=363e3, freqresp_step_hz=3000.0,
                   freqresp_acquire_cycles=60, series_repeats=2, series_window_cycles=120,
                   tune_coarse_points=9, tune_fine_points=9, imaging_pixels=16, imaging_lines=6)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    mp = pytest.MonkeyPatch()
    mp.setattr(demo_mod.DemoSettings, "for_mode", staticmethod(tiny_settings))
    import io
    import sys

    buf = io.StringIO()
    mp.setattr(sys, "stdout", buf)
    try:
        rc = main(["demo", "--out", str(out), "--quick", "--seed", "7", "--json"])
    finally:
        mp.undo()
    return rc, buf.getvalue(), out


def test_demo_cli_prints_one_json_object(demo_run):
    rc, stdout, out = demo_run
    assert rc == 0
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    obj = json.loads(lines[0])
    assert tuple(obj) == DEMO_KEYS
    assert obj["status"] == "completed"
    assert Path(obj["report_html"]) == out / "report.html"
    assert obj["f0_hz"] == pytest.approx(294.9e3, abs=0.01 * 294.9e3 / 100)
    assert obj["conversion_nm_per_v"] == pytest.approx(15.0, rel=0.01)
    assert [g["label"] for g in obj["groups"]] == [f"{b:g}" for b in SERIES_B_OVER_Q]
    assert [row["b_over_q"] for row in obj["imaging"]] == list(IMAGING_B_OVER_Q)


def test_demo_report_figures_summary_and_run_files(demo_run):
    _, _, out = demo_run
    summary = json.loads((out / "summary.json").read_text())
    for key in ("resonance", "calibration", "approach", "frequency_response", "sensitivity", "imaging", "run_files",
                "figures"):
        assert key in summary
    assert summary["settings"]["seed"] == 7 and summary["settings"]["quick"] is True
    html = (out / "report.html").read_text()
    assert set(summary["figures"]) == {"tune", "calibration", "approach", "freqresp", "series", "step", "zloop",
                                       "imaging"}
    for name in summary["figures"].values():
        png = out / name
        assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000
        assert f"src='{name}'" in html
    # Stages, in order, each with a complete run file.
    names = [Path(p).name for p in summary["run_files"]]
    assert names[:5] == ["01_tune.h5", "02_calibrate.h5", "03_approach.h5", "04_freqresp.h5", "05_series.h5"]
    for p in summary["run_files"][:5]:
        run = open_run(p)
        assert run.complete and run.results["procedure"]["status"] == "completed"
        assert str(p) in html
    # Noise, drift, creep and quantization were on.
    plant = open_run(summary["run_files"][0]).settings["plant"]
    assert plant["photodiode_noise_v"] > 0 and plant["drift_nm_per_s"] > 0 and plant["quantize"] is True
    assert summary["approach"]["loop_fraction"] == pytest.approx(0.8, abs=0.02)
    curves = summary["frequency_response"]["curves"]
    assert [c["B"] for c in curves] == [0.0, demo_mod.FREQRESP_B]
    assert curves[1]["drop_freq_hz"] > curves[0]["drop_freq_hz"]
    for c in curves:
        assert abs(c["drop_freq_hz"] - c["core_drop_freq_hz"]) <= 2 * 3000.0
    groups = summary["sensitivity"]["groups"]
    assert groups[0]["p_welch"] is None
    assert groups[-1]["change_percent"] > 5.0
    assert "significant" in html and "p Welch" in html
    # Issue 18: corrected p-values decide significance and the report says which.
    assert summary["sensitivity"]["significance_p"] == "p_holm"
    assert all(("p_dunnett" in g and "p_holm" in g) for g in groups)
    for g in groups[1:]:
        assert g["significant"] == (g["p_holm"] < summary["sensitivity"]["alpha"])
    assert "Welch, Holm-adjusted" in html and "p Dunnett" in html
    # Provenance in summary.json and in every run file; quantized records stored as codes.
    from afm_lab.provenance import provenance

    assert summary["provenance"] == provenance()
    assert "commit" in html or "not a git checkout" in html
    series_run = open_run(summary["run_files"][4])  # 05_series.h5
    assert series_run.provenance == provenance()
    assert series_run.records and all(v.startswith("uint16 codes") for v in series_run.record_storage.values())


def test_demo_imaging_section_table_images_and_files(demo_run):
    _, _, out = demo_run
    summary = json.loads((out / "summary.json").read_text())
    html = (out / "report.html").read_text()
    im = summary["imaging"]
    assert im["status"] == "completed" and im["sample"]["kind"] == "grating"
    assert im["entries"]["model"] == "envelope" and im["entries"]["pixels"] == 16 and im["entries"]["lines"] == 6
    rows = im["rows"]
    # One row per Table 4.5 setting, B = B/Q x Q of the scan's cantilever (Q = 100).
    assert [r["b_over_q"] for r in rows] == list(IMAGING_B_OVER_Q)
    assert [r["B"] for r in rows] == pytest.approx([b * im["q"] for b in IMAGING_B_OVER_Q])
    assert [r["thesis_sharpness_radius"] for r in rows] == [0.0393, 0.0478, 0.07019]
    for r in rows:
        assert (r["lines"], r["pixels"]) == (6, 16) and r["complete"] is True
        assert r["model"] == "envelope"
        assert 0.0 < r["sharpness_radius"] <= 1.0
        for key in ("trace_retrace_rms_nm", "height_error_rms_nm", "edge_error_rms_nm"):
            assert r[key] is not None and 0.0 <= r[key] < 20.0  # finite, below the 20 nm step
        for f in r["files"]:
            assert Path(f).is_file()
            if f.endswith(".png"):
                assert Path(f).read_bytes()[:8] == PNG_MAGIC
            if f.endswith(".gwy"):  # Gwyddion's format, read back with gwyfile
                import gwyfile

                assert Path(f).name == f"image_B{r['B']:g}.gwy" and gwyfile.load(f)
    # The scans' run files follow the procedures' in run_files, numbered on; each holds
    # the scan and its true topography.
    scan_runs = [f for r in rows for f in r["files"] if f.endswith(".h5")]
    assert summary["run_files"][5:] == scan_runs
    assert [Path(f).name for f in scan_runs] == [f"{6 + k:02d}_image_B{r['B']:g}.h5" for k, r in enumerate(rows)]
    for f in scan_runs:
        run = open_run(f)
        assert run.complete and f in html and "truth" in run.images and "height_trace" in run.images
    # The table with the thesis's values beside it, and the figure.
    assert "Simulated imaging" in html and "Table 4.5" in html and "only the trend" in html
    for v in ("0.0393", "0.0478", "0.0702"):
        assert v in html
    assert "sharpness radius" in html and "trace-retrace RMS (nm)" in html and "edge error RMS (nm)" in html
    assert f"src='{summary['figures']['imaging']}'" in html


def _imaging_only(tmp_path, cancel=None, progress=None) -> DemoResult:
    """The demo's imaging section alone (no rig): what ``run_demo`` does after the series."""
    s = replace(tiny_settings(True), imaging_pixels=8, imaging_lines=3)
    demo = DemoResult(out_dir=str(tmp_path), settings=dict(s.__dict__))
    runs = tmp_path / "runs"
    runs.mkdir()
    import threading

    demo_mod._imaging(demo, s, tmp_path, runs, demo_mod.as_progress(progress),
                      cancel if cancel is not None else threading.Event(), overwrite=False)
    return demo


def test_demo_imaging_cancelled_keeps_the_scans_done_and_reports_them(tmp_path):
    import threading

    from afm_lab.experiments.report import write_report

    cancel = threading.Event()
    seen = []

    def progress(fraction, status=""):
        seen.append(status)
        if "B = 5" in status and "line 2/" in status:
            cancel.set()  # during the second scan, after its second line

    demo = _imaging_only(tmp_path, cancel, progress)
    assert demo.status == "cancelled" and demo.message.startswith("imaging:") and "B = 5" in demo.message
    scans = demo.imaging["scans"]
    assert [sc["B"] for sc in scans] == [0.0, 5.0]
    assert scans[0]["report"].result.complete and not scans[1]["report"].result.complete
    assert scans[1]["report"].result.lines_done == 2
    assert any(st.startswith("imaging: B = 0") for st in seen)
    _, json_path, summary = write_report(tmp_path / "report", demo, rig=None)
    assert [r["complete"] for r in summary["imaging"]["rows"]] == [True, False]
    assert summary["imaging"]["status"] == "cancelled"
    html = (tmp_path / "report" / "report.html").read_text()
    assert "Imaging cancelled" in html and "imaging" in summary["figures"]


def test_demo_imaging_failure_is_the_demo_status_with_the_reason(tmp_path, monkeypatch):
    from afm_lab.experiments import imaging

    def broken(*args, **kwargs):
        raise RuntimeError("response surface unavailable")

    monkeypatch.setattr(imaging, "run_scan", broken)
    demo = _imaging_only(tmp_path)
    assert demo.status == "failed" and "imaging" in demo.message and "response surface unavailable" in demo.message
    assert demo.imaging["scans"] == [] and demo.run_files == []


def test_demo_refuses_a_folder_holding_an_earlier_run_and_renames_nothing(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    with pytest.raises(InputError, match="out=.*--overwrite"):
        run_demo(out)
    assert (out / "summary.json").read_text() == "{}"  # untouched, nothing set aside
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]
    (tmp_path / "f").write_text("a file")
    with pytest.raises(InputError, match="out"):
        run_demo(tmp_path / "f")


def test_calibrate_cli_json(capsys):
    assert main(["calibrate", "--ideal", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "completed"
    assert out["conversion_nm_per_v"] == pytest.approx(15.0, rel=0.01)
    assert "z_approach_nm" not in out


def test_procedure_cli_bad_input_is_one_line_exit_2(capsys):
    assert main(["tune", "--span-hz", "-5", "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "span_hz" in err[0]
    assert main(["series", "--repeats", "1", "--ideal", "--json"]) == 2


def test_demo_reports_a_failed_stage_and_leaves_the_rig_safe(tmp_path, monkeypatch):
    from afm_lab.experiments.approach import Approach

    def broken(self, ctx):
        raise RuntimeError("positioner jammed")

    monkeypatch.setattr(Approach, "execute", broken)
    rig = demo_mod.demo_rig(0)
    demo = run_demo(tmp_path / "d", settings=tiny_settings(True), rig=rig)
    assert not rig.generator.is_running()
    assert demo.status == "failed" and "approach" in demo.message and "jammed" in demo.message
    assert set(demo.results) == {"tune", "calibrate", "approach"}
    summary = json.loads(Path(demo.summary_json).read_text())
    assert summary["status"] == "failed" and summary["approach"]["status"] == "failed"
    assert open_run(demo.run_files[-1]).results["procedure"]["status"] == "failed"
    assert (tmp_path / "d" / "report.html").exists() and "tune" in summary["figures"]
    assert "imaging" not in summary  # the demo ends at the failed stage
