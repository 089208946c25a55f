"""Run files others can open (afm_lab.run/2): NeXus attributes followed by a reader that
knows nothing of afm_lab, integer-code storage that round-trips exactly, settings as
plain attributes, images, and the afm_lab.run/1 fixture still reading."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from afm_lab.instruments.base import Record
from afm_lab.runfile import COMPRESS_MIN_SAMPLES, RunWriter, code_grid, open_run
from afm_lab.sim.plant.quantize import digitize_v

DATA = Path(__file__).parent / "data"


def _digitized(n, bits, range_vpp=1.0, offset_v=0.0, seed=1):
    rng = np.random.default_rng(seed)
    x = 0.3 * range_vpp * np.sin(2 * np.pi * np.arange(n) / 83.3) + offset_v + rng.normal(0, 0.002 * range_vpp, n)
    return digitize_v(x, offset_v, range_vpp, bits)


def _h5_str(v):
    return v.decode() if isinstance(v, bytes) else str(v)


def _nexus_plot_data(path):
    """A generic NeXus reader: root ``default`` -> NXentry ``default`` -> NXdata ``signal``
    and ``axes``; packed integers unpacked by the CF rule (add_offset + v * scale_factor)."""
    def unpack(ds):
        v = ds[()]
        if "scale_factor" in ds.attrs or "add_offset" in ds.attrs:
            v = ds.attrs.get("add_offset", 0.0) + v.astype(np.float64) * ds.attrs.get("scale_factor", 1.0)
        return v

    with h5py.File(path, "r") as f:
        assert _h5_str(f.attrs["NX_class"]) == "NXroot"
        entry = f[_h5_str(f.attrs["default"])]
        assert _h5_str(entry.attrs["NX_class"]) == "NXentry"
        nxdata = entry[_h5_str(entry.attrs["default"])]
        assert _h5_str(nxdata.attrs["NX_class"]) == "NXdata"
        sig = nxdata[_h5_str(nxdata.attrs["signal"])]
        axes = nxdata.attrs["axes"]
        axes = [axes] if isinstance(axes, (str, bytes)) else list(axes)
        axis = nxdata[_h5_str(axes[0])]
        return unpack(sig), _h5_str(sig.attrs["units"]), unpack(axis), _h5_str(axis.attrs["units"])


def test_generic_nexus_reader_finds_the_record_and_its_time_axis(tmp_path):
    volts = _digitized(5000, 14)
    rec = Record(volts=volts, sample_rate_hz=25e6, t0_s=0.5, vertical_range_vpp=1.0)
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_table("sweep", {"freq_hz": np.arange(3.0), "amplitude_v": np.ones(3)})
        run.add_record("photodiode", rec)
    y, y_units, t, t_units = _nexus_plot_data(tmp_path / "r.h5")
    assert np.array_equal(y, volts) and y_units == "V"
    assert t_units == "s" and t.shape == volts.shape
    assert t[0] == 0.5 and np.allclose(np.diff(t), 1 / 25e6, rtol=1e-6)
    # matplotlib can plot it as it comes (the "plots a record" check)
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    Figure().subplots().plot(t, y)


@pytest.mark.parametrize("bits,range_vpp,offset_v", [(14, 1.0, 0.0), (14, 0.2, 0.05), (8, 0.8, 0.0), (14, 20.0, -1.0)])
def test_integer_codes_round_trip_exactly(tmp_path, bits, range_vpp, offset_v):
    volts = _digitized(70_000, bits, range_vpp, offset_v)
    meta = {"offset_v": offset_v} if offset_v else {}
    rec = Record(volts=volts, sample_rate_hz=10e6, vertical_range_vpp=range_vpp, meta=meta)
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_record("r", rec)
    with h5py.File(tmp_path / "r.h5", "r") as f:
        ds = f["records/r/volts"]
        assert ds.dtype == np.uint16 and ds.attrs["resolution_bits"] == bits
        assert ds.compression is None  # samples stay contiguous (fast writes; see runfile)
        assert f["records/r/time"].compression == "gzip"  # the regular time axis compresses
        assert ds.attrs["scale_factor"] == range_vpp / 2**bits
    back = open_run(tmp_path / "r.h5")
    got = back.record("r").volts
    assert got.dtype == np.float64 and np.array_equal(got, volts)  # bit for bit
    assert back.record_storage["r"] == f"uint16 codes ({bits}-bit)"
    assert back.record("r").meta == meta


def test_resolution_from_meta_wins(tmp_path):
    volts = _digitized(2000, 16)
    assert code_grid(Record(volts, 1e6, vertical_range_vpp=1.0)) is None  # finer than the known digitizers
    grid = code_grid(Record(volts, 1e6, vertical_range_vpp=1.0, meta={"resolution_bits": 16}))
    assert grid is not None and grid[3] == 16
    # a coarser grid nests in a finer one (2^k steps): 12-bit data is stored as 14-bit codes, still exact
    assert code_grid(Record(_digitized(2000, 12), 1e6, vertical_range_vpp=1.0))[3] == 14
    rec = Record(volts, 1e6, vertical_range_vpp=1.0, meta={"resolution_bits": 16})
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_record("r", rec)
    assert np.array_equal(open_run(tmp_path / "r.h5").record().volts, volts)


@pytest.mark.parametrize("case", ["off-grid", "nan", "no-range", "float32", "out-of-range"])
def test_records_without_a_code_grid_stay_float(tmp_path, case):
    volts = _digitized(3000, 14)
    rng_vpp = 1.0
    if case == "off-grid":
        volts = volts + 1e-7
    elif case == "nan":
        volts = volts.copy()
        volts[100] = np.nan
    elif case == "no-range":
        rng_vpp = 0.0
    elif case == "float32":
        volts = volts.astype(np.float32)
    elif case == "out-of-range":
        rng_vpp = 0.5  # codes beyond 2^bits - 1
    rec = Record(volts=volts, sample_rate_hz=1e6, vertical_range_vpp=rng_vpp)
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_record("r", rec)
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert f["records/r/volts"].dtype == volts.dtype and "scale_factor" not in f["records/r/volts"].attrs
    got = open_run(tmp_path / "r.h5").record().volts
    assert got.dtype == volts.dtype and np.array_equal(got, volts, equal_nan=True)


def test_small_datasets_are_contiguous(tmp_path):
    rec = Record(volts=_digitized(COMPRESS_MIN_SAMPLES - 1, 14), sample_rate_hz=1e6, vertical_range_vpp=1.0)
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_record("r", rec)
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert f["records/r/volts"].chunks is None and f["records/r/volts"].compression is None


def test_settings_as_plain_attributes_per_section(tmp_path):
    settings = {"drive": {"freq_hz": 300e3, "B": 0.1, "enabled": True, "name": "bi",
                          "gains": [1.0, 2.5], "labels": ["a", "b"], "nested": {"deep_v": 0.5},
                          "mixed": [1, "x"], "nothing": None},
                "seed": 3, "zloop": {}}
    with RunWriter(tmp_path / "r.h5", settings=settings) as run:
        run.update_settings(zloop={"kp": 0.2})
    with h5py.File(tmp_path / "r.h5", "r") as f:
        d = f["settings/drive"].attrs
        assert d["freq_hz"] == 300e3 and d["B"] == 0.1 and bool(d["enabled"]) and d["name"] == "bi"
        assert list(d["gains"]) == [1.0, 2.5] and [_h5_str(v) for v in d["labels"]] == ["a", "b"]
        assert d["nested.deep_v"] == 0.5
        assert "mixed" not in d and "nothing" not in d  # only in settings_json
        assert f["settings"].attrs["seed"] == 3
        assert f["settings/zloop"].attrs["kp"] == 0.2
        assert _h5_str(f["settings/drive"].attrs["NX_class"]) == "NXcollection"
    assert open_run(tmp_path / "r.h5").settings == dict(settings, zloop={"kp": 0.2})


def test_tables_and_images_carry_nexus_attributes(tmp_path):
    img = np.arange(12.0).reshape(3, 4)
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_table("groups", {"label": np.array(["0", "0.1"]), "n": np.array([15, 15]),
                                 "mean": np.array([1.0, 2.0]), "variance": np.array([0.1, 0.2])},
                      units={"mean": "V"})
        run.add_table("sweep", {"freq_hz": np.arange(3.0), "amplitude_v": np.ones(3)}, signal="amplitude_v")
        run.add_image("height", img, x_real=4e-6, y_real=1.5e-6, xy_units="m", z_units="m", title="Height")
        with pytest.raises(Exception):
            run.add_table("bad", {"label": np.array(["x"])}, signal="label")
    with h5py.File(tmp_path / "r.h5", "r") as f:
        g = f["tables/groups"].attrs
        assert _h5_str(g["NX_class"]) == "NXdata" and _h5_str(g["axes"]) == "n" and _h5_str(g["signal"]) == "mean"
        assert [_h5_str(v) for v in g["auxiliary_signals"]] == ["variance"]
        assert _h5_str(f["tables/sweep"].attrs["signal"]) == "amplitude_v"
        assert _h5_str(f["tables/sweep"].attrs["axes"]) == "freq_hz"
        im = f["images/height"]
        assert _h5_str(im.attrs["NX_class"]) == "NXdata" and [_h5_str(a) for a in im.attrs["axes"]] == ["y", "x"]
        assert im["x"].shape == (4,) and im["y"].shape == (3,) and _h5_str(im["x"].attrs["units"]) == "m"
        assert im["x"][0] == pytest.approx(0.5e-6) and im["y"][-1] == pytest.approx(1.25e-6)
        assert "bad" not in f["tables"]
        assert _h5_str(f.attrs["default"]) == "images"  # no record: the image is shown first
    data = open_run(tmp_path / "r.h5")
    im = data.images["height"]
    assert np.array_equal(im.data, img)
    assert (im.x_real, im.y_real, im.z_units, im.title) == (4e-6, 1.5e-6, "m", "Height")
    assert data.summary()["images"][0]["shape"] == [3, 4]


def _fixture_volts():
    # the same numbers tests/data/run_format1.h5 was written with (afm_lab.run/1 code)
    rng = np.random.default_rng(7)
    lsb = 1.0 / 2**14
    codes = np.clip(np.round(8192 + 3000 * np.sin(2 * np.pi * np.arange(512) / 64) + rng.normal(0, 5, 512)), 0, 2**14 - 1)
    return -0.5 + codes * lsb


def test_format1_file_still_reads():
    data = open_run(DATA / "run_format1.h5")
    assert data.format == "afm_lab.run/1" and data.provenance == {} and data.complete
    rec = data.record("photodiode")
    assert np.array_equal(rec.volts, _fixture_volts())
    assert (rec.sample_rate_hz, rec.t0_s, rec.vertical_range_vpp) == (25e6, 1.5, 1.0)
    assert rec.meta == {"freq_hz": 390625.0, "partial": False, "z_step_nm": 0.75}
    assert data.settings == {"drive": {"freq_hz": 390625.0, "drive_v": 0.05, "B": 0.0},
                             "zloop": {"kp": 0.1, "ki": [1.0, 2.0]}, "note_text": "x"}
    assert list(data.tables["groups"]["label"]) == ["0", "0.03"] and data.table_units["groups"]["mean"] == "V"
    assert data.results == {"step": {"change_v": 0.021}}
    assert data.record_storage == {"photodiode": "float64"}
    json.dumps(data.summary())


def test_format1_file_recovers_into_format2(tmp_path):
    from afm_lab.runfile import recover_run

    out = recover_run(DATA / "run_format1.h5", tmp_path / "new.h5")
    data = open_run(out)
    assert data.format == "afm_lab.run/2"
    assert np.array_equal(data.record().volts, _fixture_volts())
    assert data.record_storage["photodiode"] == "uint16 codes (14-bit)"  # it was on the 14-bit grid


@pytest.mark.parametrize("offset_v", [0.0, 0.1])
def test_sim_digitizer_records_land_as_codes(tmp_path, offset_v):
    """End to end: the simulated PXI-5122 quantizes to 14 bits; the acquisition's meta
    carries the vertical offset, so the run file stores codes and reads back exactly."""
    from afm_lab.acquisition import acquire_to_run
    from afm_lab.instruments.rig import build_sim_rig

    rig = build_sim_rig(seed=1, plant={"quantize": True})
    with RunWriter(tmp_path / "sim.h5") as run:
        rec = acquire_to_run(run, "photodiode", rig.digitizer, sample_rate_hz=25e6, record_samples=20_000,
                             vertical_range_vpp=1.0, offset_v=offset_v, clock=rig.clock)
    back = open_run(tmp_path / "sim.h5")
    # (an undriven cantilever gives a flat record, which also sits on the coarser 8-bit grid)
    assert back.record_storage["photodiode"] in ("uint16 codes (14-bit)", "uint16 codes (8-bit)")
    assert np.array_equal(back.record().volts, rec.volts)
