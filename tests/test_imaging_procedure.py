"""The imaging procedure (experiments/imaging.py): samples from specs and files, the run
file read with plain h5py, the multi-channel .gwy export read back with gwyfile, PNGs,
a cancelled scan's partial lines, output paths checked before the scan, compare rows.

Small scans (16-24 px) so they stay fast; nothing here depends on the plant model's
numbers (only on shapes, units, bookkeeping and self-consistency)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

gwyfile = pytest.importorskip("gwyfile")

from afm_lab.analysis.ground_truth import image_metrics  # noqa: E402
from afm_lab.analysis.io_images import load_image  # noqa: E402
from afm_lab.errors import InputError  # noqa: E402
from afm_lab.experiments.imaging import (COMPARE_KEYS, IMAGE_TITLES, MIN_MAP_PIXELS, PNG_NAMES,  # noqa: E402
                                         SUMMARY_KEYS, compare_table, png_paths, run_compare, run_scan,
                                         sample_from_spec)
from afm_lab.runfile import RunImage, export_gwy_channels, open_run  # noqa: E402
from afm_lab.sim.imaging.samples import ArraySample, Grating  # noqa: E402
from afm_lab.sim.imaging.settings import ScanEntries  # noqa: E402

#: A small, quick scan: 2 um, 5 lines/s, a feedback rate just above one update per pixel.
SMALL = ScanEntries(size_um=2.0, pixels=16, lines=12, line_rate_hz=5.0, feedback_rate_hz=2000.0)


def height_map(ny: int = 20, nx: int = 24, seed: int = 3) -> np.ndarray:
    """A deterministic topography (nm): two bumps and a seeded roughness."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:ny, 0:nx]
    bumps = 15.0 * np.exp(-((x - nx / 3) ** 2 + (y - ny / 2) ** 2) / 12.0) + 8.0 * (x > 2 * nx / 3)
    return bumps + rng.normal(0.0, 0.5, (ny, nx))


def test_run_file_holds_images_truth_settings_and_metrics_for_plain_h5py(tmp_path):
    report = run_scan(Grating(pitch_um=0.5), SMALL, out=tmp_path / "scan.h5")
    assert report.files == [str(tmp_path / "scan.h5")]
    with h5py.File(tmp_path / "scan.h5", "r") as f:
        assert set(f["images"]) == set(IMAGE_TITLES)
        for name, title in IMAGE_TITLES.items():
            g = f["images"][name]
            assert g["data"].shape == (SMALL.lines, SMALL.pixels)
            assert g.attrs["x_real"] == pytest.approx(SMALL.size_um)
            assert g.attrs["y_real"] == pytest.approx(SMALL.size_um)
            assert g.attrs["xy_units"] == "um"
            assert g.attrs["z_units"] == ("deg" if name.startswith("phase") else "nm")
            assert g.attrs["title"] == title
        np.testing.assert_array_equal(f["images/truth/data"][()], report.result.truth_nm)
        np.testing.assert_array_equal(f["images/height_trace/data"][()], report.result.image("height", "trace"))
        settings = json.loads(f.attrs["settings_json"])
        assert settings["scan"]["pixels"] == SMALL.pixels and settings["scan"]["B"] == SMALL.B
        assert settings["sample"]["kind"] == "grating" and settings["sample"]["pitch_um"] == 0.5
        assert settings["cantilever"]["q"] == 100.0
        assert {"model", "tick_s", "free_amplitude_nm", "setpoint_nm", "resonance_hz"} <= set(settings["plant"])
        metrics = json.loads(f["results"].attrs["metrics"])
        procedure = json.loads(f["results"].attrs["procedure"])
        assert set(f["tables/psd_fast_axis"]) >= {"freq_per_um", "psd_nm2_um"}
    expected = image_metrics(report.result.image("height", "trace"), report.result.image("height", "retrace"),
                             report.result.truth_nm)
    for key, value in expected.items():
        assert metrics[key] == pytest.approx(value, nan_ok=True)
    assert metrics["lines_done"] == SMALL.lines and metrics["complete"] is True
    assert procedure["status"] == "completed"
    summary = report.summary()
    assert list(summary) == list(SUMMARY_KEYS)
    assert summary["sharpness_radius"] == pytest.approx(expected["sharpness_radius"])
    assert open_run(tmp_path / "scan.h5").images["truth"].data.shape == (SMALL.lines, SMALL.pixels)


def test_npy_topography_round_trips_through_scan_and_gwy_export(tmp_path):
    heights = height_map()
    np.save(tmp_path / "topo.npy", heights)
    sample = sample_from_spec(str(tmp_path / "topo.npy"), size_um=SMALL.size_um)
    assert isinstance(sample, ArraySample)
    assert sample.x_real_um == sample.y_real_um == SMALL.size_um
    np.testing.assert_array_equal(sample.heights_nm, heights)
    entries = ScanEntries(size_um=2.0, pixels=24, lines=20, line_rate_hz=5.0, feedback_rate_hz=2000.0)
    report = run_scan(sample, entries, out=tmp_path / "topo.h5", gwy=tmp_path / "topo.gwy")
    assert report.files == [str(tmp_path / "topo.h5"), str(tmp_path / "topo.gwy")]
    fields = gwyfile.util.get_datafields(gwyfile.load(str(tmp_path / "topo.gwy")))
    assert list(fields) == list(IMAGE_TITLES.values())
    truth = fields["True topography"]
    assert truth.data.shape == (entries.lines, entries.pixels)
    assert truth.xreal == pytest.approx(entries.size_um * 1e-6) and truth.yreal == pytest.approx(entries.size_um * 1e-6)
    assert truth.si_unit_xy.unitstr == "m" and truth.si_unit_z.unitstr == "m"
    assert fields["Phase (trace)"].si_unit_z.unitstr == "deg"
    np.testing.assert_allclose(truth.data, report.result.truth_nm * 1e-9, rtol=1e-12, atol=0)
    np.testing.assert_allclose(fields["Height (retrace)"].data, report.result.image("height", "retrace") * 1e-9,
                               rtol=1e-12, atol=0)
    # the truth is the loaded topography (sampled at the pixels: same grid here, up to the interpolation)
    assert np.corrcoef(truth.data.ravel(), heights.ravel())[0, 1] > 0.9
    assert truth.data.max() * 1e9 == pytest.approx(heights.max(), abs=3.0)


def test_gwy_export_is_a_sample_again_with_its_geometry_and_units(tmp_path):
    """A .gwy written by the export re-images: its first height channel (m -> nm) and real size."""
    data = height_map(8, 10)
    export_gwy_channels([RunImage(data=np.zeros_like(data), x_real=3.0, y_real=2.4, xy_units="um", z_units="deg",
                                  title="Phase"),
                         RunImage(data=data, x_real=3.0, y_real=2.4, xy_units="um", z_units="nm", title="Height")],
                        tmp_path / "two.gwy")
    sample = sample_from_spec(str(tmp_path / "two.gwy"))
    assert (sample.x_real_um, sample.y_real_um) == (pytest.approx(3.0), pytest.approx(2.4))
    np.testing.assert_allclose(sample.heights_nm, data, rtol=1e-12)
    img = load_image(tmp_path / "two.gwy")
    assert list(img.channels) == ["Phase", "Height"]


@pytest.mark.parametrize("case", ["phase_only", "nan", "tiny", "no_size", "field_on_file", "unknown_kind"])
def test_bad_samples_are_refused_naming_the_field(tmp_path, case):
    path = tmp_path / "map.npy"
    fields: dict = {"size_um": 2.0}
    spec = str(path)
    expected = "--sample"
    if case == "phase_only":
        spec = str(tmp_path / "phase.gwy")
        export_gwy_channels([RunImage(data=height_map(8, 8), x_real=1.0, y_real=1.0, xy_units="um", z_units="deg",
                                      title="Phase")], spec)
    elif case == "nan":
        h = height_map(8, 8)
        h[3, 4] = np.nan
        np.save(path, h)
    elif case == "tiny":
        np.save(path, np.ones((MIN_MAP_PIXELS - 1, 8)))
    elif case == "no_size":
        np.save(path, height_map(8, 8))
        fields = {}
        expected = "size_um"
    elif case == "field_on_file":
        np.save(path, height_map(8, 8))
        fields["pitch_um"] = 1.0
        expected = "pitch_um"
    else:
        spec = "moon"
        expected = "sample"
    with pytest.raises(InputError) as err:
        sample_from_spec(spec, **fields)
    assert err.value.field == expected
    assert "\n" not in str(err.value)


def test_cancelled_scan_stores_the_lines_done_marked_cancelled(tmp_path):
    seen = []
    report = run_scan(Grating(), SMALL, out=tmp_path / "part.h5", gwy=tmp_path / "part.gwy",
                      on_line=lambda i, r: seen.append(i), cancelled=lambda: len(seen) >= 5)
    assert report.status == "cancelled" and not report.result.complete
    assert report.summary()["lines"] == 5
    with h5py.File(tmp_path / "part.h5", "r") as f:
        assert f["images/height_trace/data"].shape == (5, SMALL.pixels)
        assert f["images/truth/data"].shape == (5, SMALL.pixels)
        assert f["images/truth"].attrs["y_real"] == pytest.approx(SMALL.size_um * 5 / SMALL.lines)
        assert np.all(np.isfinite(f["images/height_retrace/data"][()]))
        assert json.loads(f["results"].attrs["procedure"])["status"] == "cancelled"
        metrics = json.loads(f["results"].attrs["metrics"])
    assert metrics["lines_done"] == 5 and metrics["complete"] is False
    assert metrics["sharpness_radius"] is not None
    assert gwyfile.util.get_datafields(gwyfile.load(str(tmp_path / "part.gwy")))["Height (trace)"].data.shape == (
        5, SMALL.pixels)


def test_output_paths_are_checked_before_the_scan(tmp_path):
    (tmp_path / "old.gwy").write_bytes(b"x")
    lines = []
    with pytest.raises(InputError) as err:
        run_scan(Grating(), SMALL, out=tmp_path / "new.h5", gwy=tmp_path / "old.gwy",
                 on_line=lambda i, r: lines.append(i))
    assert err.value.field == "gwy"
    assert lines == [] and not (tmp_path / "new.h5").exists()
    report = run_scan(Grating(), SMALL, out=tmp_path / "new.h5", gwy=tmp_path / "old.gwy", overwrite=True)
    assert (tmp_path / "old.gwy").read_bytes()[:4] == b"GWYP"
    with pytest.raises(InputError) as err:  # a run file is never replaced, even with overwrite
        run_scan(Grating(), SMALL, out=report.run_path, overwrite=True, on_line=lambda i, r: lines.append(i))
    assert err.value.field == "out" and lines == []
    with pytest.raises(InputError):  # the same file twice
        run_scan(Grating(), SMALL, out=tmp_path / "same.h5", gwy=tmp_path / "same.h5")


def test_pngs_are_written_with_the_prefix(tmp_path):
    report = run_scan(Grating(), SMALL, png_dir=tmp_path / "png", png_prefix="g")
    paths = png_paths(tmp_path / "png", "g")
    assert [p.name for p in paths] == [f"g_{n}.png" for n in PNG_NAMES]
    assert report.files == [str(p) for p in paths]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_gives_one_row_per_b_and_a_table(tmp_path):
    rows = run_compare(Grating(), SMALL, [0.0, 2.0, 10.0], out_dir=tmp_path / "cmp", gwy=True)
    assert [r["B"] for r in rows] == [0.0, 2.0, 10.0]
    assert [r["B_over_Q"] for r in rows] == pytest.approx([0.0, 0.02, 0.1])
    for r in rows:
        assert list(r) == list(COMPARE_KEYS)
        assert r["lines"] == SMALL.lines and len(r["files"]) == 2
    assert sorted(p.name for p in (tmp_path / "cmp").iterdir()) == sorted(
        f"scan_B{b}.{ext}" for b in ("0", "2", "10") for ext in ("h5", "gwy"))
    with h5py.File(tmp_path / "cmp" / "scan_B10.h5", "r") as f:
        assert json.loads(f.attrs["settings_json"])["scan"]["B"] == 10.0
    table = compare_table(rows).splitlines()
    assert len(table) == 1 + len(rows) and table[0].split()[:2] == ["B", "B/Q"]
    assert len({len(line) for line in table}) == 1  # aligned
    with pytest.raises(InputError) as err:  # every B checked before the first scan
        run_compare(Grating(), SMALL, [0.0, 80.0], out_dir=tmp_path / "cmp2")
    assert err.value.field == "B" and not (tmp_path / "cmp2").exists()


def test_ctrl_c_keeps_the_lines_done_in_the_run_file(tmp_path):
    def on_line(i, r):
        if i == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_scan(Grating(), SMALL, out=tmp_path / "int.h5", on_line=on_line)
    with h5py.File(tmp_path / "int.h5", "r") as f:
        assert f["images/height_trace/data"].shape == (3, SMALL.pixels)
        assert json.loads(f["results"].attrs["procedure"])["status"] == "cancelled"


def test_compare_names_keep_the_decimals_and_a_clash_is_refused_before_any_scan(tmp_path):
    one = ScanEntries(size_um=2.0, pixels=16, lines=2, line_rate_hz=5.0, feedback_rate_hz=2000.0)
    run_compare(Grating(), one, [0.1, 0.2], out_dir=tmp_path / "cf")
    assert sorted(p.name for p in (tmp_path / "cf").iterdir()) == ["scan_B0.1.h5", "scan_B0.2.h5"]
    lines = []
    with pytest.raises(InputError) as err:  # both are scan_B1e-07 under %g
        run_compare(Grating(), one, [1e-7, 1.0000001e-7], out_dir=tmp_path / "cf2",
                    on_line=lambda k, i, r: lines.append(i))
    assert err.value.field == "B" and lines == [] and not (tmp_path / "cf2").exists()


def test_a_stopped_scan_file_is_marked_incomplete_and_interrupted(tmp_path):
    seen = []
    run_scan(Grating(), SMALL, out=tmp_path / "c.h5", on_line=lambda i, r: seen.append(i),
             cancelled=lambda: len(seen) >= 3)

    def on_line(i, r):
        if i == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_scan(Grating(), SMALL, out=tmp_path / "k.h5", on_line=on_line)
    for name in ("c.h5", "k.h5"):
        with h5py.File(tmp_path / name, "r") as f:
            assert not f.attrs["complete"] and f.attrs["interrupted"]
    run_scan(Grating(), SMALL, out=tmp_path / "done.h5")
    with h5py.File(tmp_path / "done.h5", "r") as f:
        assert f.attrs["complete"] and not f.attrs["interrupted"]


def test_a_killed_scan_keeps_its_lines_in_the_journal_for_recover(tmp_path):
    from afm_lab.experiments.imaging import LINES_TABLE
    from afm_lab.runfile import recover_run

    def on_line(i, r):
        if i == 3:
            raise RuntimeError("killed")  # stands for the process dying: the run file is never finished

    with pytest.raises(RuntimeError):
        run_scan(Grating(), SMALL, out=tmp_path / "kill.h5", on_line=on_line)
    assert not (tmp_path / "kill.h5").exists()
    part = next(p for p in tmp_path.iterdir() if p.name.endswith(".part"))
    run = open_run(recover_run(part, tmp_path / "back.h5"))
    table = run.tables[LINES_TABLE]
    assert sorted(set(table["line"].tolist())) == [0, 1, 2, 3]
    assert len(table["height_trace"]) == 4 * SMALL.pixels
    assert np.all(np.isfinite(table["height_trace"])) and np.all(np.isfinite(table["truth"]))


def test_a_one_line_scan_reports_the_edge_error():
    one = ScanEntries(size_um=2.0, pixels=32, lines=1, line_rate_hz=5.0, feedback_rate_hz=2000.0)
    report = run_scan(Grating(), one)
    assert report.summary()["edge_error_rms_nm"] is not None
    assert report.summary()["sharpness_radius"] is None


def test_no_feedback_and_a_scan_beyond_the_limits_are_refused_in_one_line():
    from afm_lab.sim.imaging.settings import check_scan, estimate_scan

    with pytest.raises(InputError) as err:
        check_scan(ScanEntries(kp=0.0, ki_per_s=0.0))
    assert err.value.field == "ki_per_s" and "kp or ki > 0" in str(err.value)
    check_scan(ScanEntries(kp=0.0))  # integral only: feedback
    huge = ScanEntries(pixels=4096, lines=4096, model="full", line_rate_hz=0.01)
    assert estimate_scan(huge).cpu_s > 24 * 3600
    with pytest.raises(InputError) as err:
        check_scan(huge)
    assert err.value.field == "lines" and "\n" not in str(err.value)


def test_line_profile_says_the_truth_is_shifted_and_a_phase_png_is_written(tmp_path, monkeypatch):
    import afm_lab.experiments.imaging as imaging

    legends = {}
    real = imaging.save_figure

    def save(fig, path, **kw):
        legends[path.name] = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
        legends[path.name + ":title"] = [ax.get_title() for ax in fig.axes]
        return real(fig, path, **kw)

    monkeypatch.setattr(imaging, "save_figure", save)
    run_scan(Grating(), SMALL, png_dir=tmp_path)
    assert any("mean offset" in t for t in legends["line_profile.png"])
    assert (tmp_path / "phase_trace.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert legends["phase_trace.png:title"][0].startswith("Phase (trace)")
