"""`afm-lab runs export --format text|csv|gwy|gsf [--dataset]`, the .gwy reader against
files written by the `gwyfile` package, and .gwy/.gsf exports read back independently."""

import csv
import json
import struct

import numpy as np
import pytest

gwyfile = pytest.importorskip("gwyfile")
from gwyfile.objects import GwyContainer, GwyDataField, GwyObject, GwySIUnit  # noqa: E402

from afm_lab.analysis.io_images import gsf_bytes, load_image, parse_gsf, si_base_unit  # noqa: E402
from afm_lab.analysis.stats import group_statistics  # noqa: E402
from afm_lab.analysis.tables import TABLE_4_1_CSV, read_group_csv  # noqa: E402
from afm_lab.cli.main import main  # noqa: E402
from afm_lab.instruments.base import Record  # noqa: E402
from afm_lab.runfile import RunImage, RunWriter, export_gsf, export_gwy, open_run  # noqa: E402
from afm_lab.sim.plant.quantize import digitize_v  # noqa: E402


def _image(ny=6, nx=9, seed=2):
    rng = np.random.default_rng(seed)
    return rng.normal(0, 3.0, (ny, nx)) + np.linspace(0, 10, nx)[None, :]


def test_gwy_reader_honours_gwyfile_geometry_and_units(tmp_path):
    """Files written by gwyfile (not afm_lab): non-square pixels, offsets, SI units."""
    h = _image(4, 8) * 1e-9
    ph = _image(4, 8, seed=5)
    c = GwyContainer()
    c["/0/data"] = GwyDataField(h, xreal=8e-6, yreal=2e-6, xoff=1e-6, yoff=-5e-7, si_unit_xy=GwySIUnit(unitstr="m"),
                                si_unit_z=GwySIUnit(unitstr="m"))
    c["/0/data/title"] = "Height"
    c["/1/data"] = GwyDataField(ph, xreal=8e-6, yreal=2e-6, si_unit_xy=GwySIUnit(unitstr="m"),
                                si_unit_z=GwySIUnit(unitstr="deg"))
    c["/1/data/title"] = "Phase"
    p = tmp_path / "scan.gwy"
    c.tofile(str(p))
    img = load_image(p)
    assert list(img.channels) == ["Height", "Phase"]
    assert np.array_equal(img.channels["Height"], h) and np.array_equal(img.channels["Phase"], ph)
    assert img.pixel_size == pytest.approx(1e-6) and img.pixel_size_y == pytest.approx(5e-7)  # not square
    assert img.pixel_unit == "m" and img.z_unit == "m"
    g = img.geometry["Height"]
    assert (g.x_real, g.y_real, g.x_offset, g.y_offset, g.xy_unit, g.z_unit) == (8e-6, 2e-6, 1e-6, -5e-7, "m", "m")
    assert img.geometry["Phase"].z_unit == "deg"


def test_gwy_reader_defaults_without_real_size_or_units(tmp_path):
    c = GwyContainer()
    df = GwyObject("GwyDataField")  # only what a minimal writer stores
    df["xres"], df["yres"], df["data"] = 3, 2, np.arange(6.0)
    df.typecodes.update({"xres": "i", "yres": "i"})
    c["/0/data"] = df
    p = tmp_path / "min.gwy"
    c.tofile(str(p))
    img = load_image(p)
    assert img.first().shape == (2, 3) and img.pixel_size == pytest.approx(1 / 3) and img.pixel_size_y == 0.5
    assert img.pixel_unit == "" and img.z_unit == ""


def test_gwy_export_reads_back_with_gwyfile(tmp_path):
    data = _image()
    im = RunImage(data=data, x_real=4.5, y_real=1.5, xy_units="um", z_units="nm", x_offset=0.5, title="Height")
    p = export_gwy(im, tmp_path / "h.gwy")
    obj = gwyfile.load(str(p))
    fields = gwyfile.util.get_datafields(obj)
    assert list(fields) == ["Height"]
    df = fields["Height"]
    assert np.allclose(df.data, data * 1e-9, rtol=1e-15, atol=0)  # nm -> m
    assert df["xres"] == 9 and df["yres"] == 6
    assert df.xreal == pytest.approx(4.5e-6) and df.yreal == pytest.approx(1.5e-6) and df.xoff == pytest.approx(5e-7)
    assert df.si_unit_xy.unitstr == "m" and df.si_unit_z.unitstr == "m"
    with pytest.raises(Exception, match="refusing to overwrite"):
        export_gwy(im, p)


def test_gsf_export_follows_the_spec(tmp_path):
    data = np.arange(12, dtype=np.float32).reshape(3, 4) * 0.25  # exact in float32
    im = RunImage(data=data.astype(float), x_real=2e-6, y_real=3e-6, xy_units="m", z_units="V", title="Error signal")
    p = export_gsf(im, tmp_path / "e.gsf")
    buf = p.read_bytes()
    assert buf.startswith(b"Gwyddion Simple Field 1.0\n")
    nul = buf.index(b"\0")
    start = len(buf) - 4 * 12
    assert start % 4 == 0 and 1 <= start - nul <= 4 and set(buf[nul:start]) == {0}
    header = dict(line.split(" = ", 1) for line in buf[:nul].decode().splitlines()[1:])
    assert header == {"XRes": "4", "YRes": "3", "XReal": "2e-06", "YReal": "3e-06", "XOffset": "0.0",
                      "YOffset": "0.0", "Title": "Error signal", "XYUnits": "m", "ZUnits": "V"}
    values = struct.unpack("<12f", buf[start:])
    assert list(values) == data.ravel().tolist()
    back, geom, title = parse_gsf(buf)
    assert np.array_equal(back, data) and geom.x_real == 2e-6 and title == "Error signal"
    img = load_image(p)
    assert img.pixel_size == pytest.approx(0.5e-6) and img.pixel_size_y == pytest.approx(1e-6) and img.z_unit == "V"


@pytest.mark.parametrize("nx", [1, 2, 3, 4, 5])
def test_gsf_padding_is_one_to_four_nuls(nx):
    buf = gsf_bytes(np.zeros((1, nx)), title="t" * nx)
    start = len(buf) - 4 * nx
    nul = buf.index(b"\0")
    assert start % 4 == 0 and 1 <= start - nul <= 4


def test_si_base_unit():
    assert si_base_unit("nm") == ("m", 1e-9) and si_base_unit("µm") == ("m", 1e-6)
    assert si_base_unit("m") == ("m", 1.0) and si_base_unit("mV") == ("V", 1e-3)
    assert si_base_unit("deg") == ("deg", 1.0) and si_base_unit("") == ("", 1.0)


@pytest.fixture
def run_path(tmp_path):
    volts = digitize_v(0.3 * np.sin(np.arange(300) / 7.0), 0.0, 1.0, 14)
    groups = read_group_csv(TABLE_4_1_CSV)
    stats = group_statistics(groups)
    path = tmp_path / "run.h5"
    with RunWriter(path) as run:
        run.add_record("photodiode", Record(volts=volts, sample_rate_hz=25e6, t0_s=0.25, vertical_range_vpp=1.0))
        run.add_table("groups", {"label": np.array([g.label for g in stats]), "n": np.array([g.n for g in stats]),
                                 "mean": np.array([g.mean for g in stats])})
        rows = [(lab, v) for lab, vs in groups.items() for v in vs]
        run.add_table("changes", {"B_Q": np.array([r[0] for r in rows]),
                                  "change": np.array([r[1] for r in rows])})
        run.add_image("height", _image(), x_real=9e-6, y_real=3e-6, xy_units="m", z_units="m", title="Height")
        run.add_image("photodiode", _image(seed=9), x_real=1.0, y_real=1.0)  # same name as the record
    return path, volts


def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_export_record_text_and_csv(capsys, run_path, tmp_path):
    path, volts = run_path
    code, out, err = _cli(capsys, "runs", "export", str(path), str(tmp_path / "r.txt"), "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["format"] == "text" and d["dataset"] == "records/photodiode" and d["n_samples"] == 300
    assert np.array_equal(np.loadtxt(tmp_path / "r.txt"), volts)
    code, out, err = _cli(capsys, "runs", "export", str(path), str(tmp_path / "r.csv"),
                          "--dataset", "records/photodiode", "--json")
    assert code == 0, err
    assert json.loads(out)["format"] == "csv"
    with open(tmp_path / "r.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["time_s", "volts"] and len(rows) == 301
    arr = np.array(rows[1:], dtype=float)
    assert np.array_equal(arr[:, 1], volts) and arr[0, 0] == 0.25 and arr[1, 0] == pytest.approx(0.25 + 40e-9)


def test_export_table_csv_reads_back_as_groups(capsys, run_path, tmp_path):
    path, _ = run_path
    dest = tmp_path / "changes.csv"
    code, out, err = _cli(capsys, "runs", "export", str(path), str(dest), "--dataset", "changes", "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["dataset"] == "tables/changes" and d["n_rows"] == 120 and d["columns"] == ["B_Q", "change"]
    back = read_group_csv(dest, value_column="change")
    ref = read_group_csv(TABLE_4_1_CSV)
    assert list(back) == list(ref) and all(np.array_equal(back[k], ref[k]) for k in ref)
    code, _, err = _cli(capsys, "runs", "export", str(path), str(tmp_path / "g.csv"), "--dataset", "tables/groups")
    assert code == 0, err
    assert (tmp_path / "g.csv").read_text().splitlines()[0] == "label,n,mean"


def test_export_images_gwy_and_gsf(capsys, run_path, tmp_path):
    path, _ = run_path
    code, out, err = _cli(capsys, "runs", "export", str(path), str(tmp_path / "h.gwy"), "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["format"] == "gwy" and d["dataset"] == "images/height" and d["shape"] == [6, 9]
    df = gwyfile.util.get_datafields(gwyfile.load(str(tmp_path / "h.gwy")))["Height"]
    assert np.array_equal(df.data, open_run(path).images["height"].data)
    assert (df.xreal, df.yreal, df.si_unit_xy.unitstr, df.si_unit_z.unitstr) == (9e-6, 3e-6, "m", "m")
    code, out, err = _cli(capsys, "runs", "export", str(path), str(tmp_path / "h.dat"), "--format", "gsf",
                          "--dataset", "images/height")
    assert code == 0, err
    data, geom, title = parse_gsf((tmp_path / "h.dat").read_bytes())
    assert np.array_equal(data, open_run(path).images["height"].data.astype(np.float32))
    assert (geom.x_real, geom.y_real, geom.xy_unit, title) == (9e-6, 3e-6, "m", "Height")


@pytest.mark.parametrize("argv, message", [
    (["--dataset", "photodiode"], "ambiguous"),
    (["--dataset", "nope"], "records/photodiode"),
    (["--dataset", "images/height", "--format", "csv"], "cannot be written as csv"),
    (["--dataset", "records/photodiode", "--format", "gwy"], "cannot be written as gwy"),
    (["--dataset", "tables/groups", "--format", "text"], "cannot be written as text"),
    (["--record", "photodiode", "--dataset", "photodiode"], "not both"),
])
def test_export_refuses_unclear_requests(capsys, run_path, tmp_path, argv, message):
    path, _ = run_path
    dest = tmp_path / "x.out"
    code, _, err = _cli(capsys, "runs", "export", str(path), str(dest), *argv)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not dest.exists() and not list(tmp_path.glob(".*.part"))


@pytest.mark.parametrize("name", ["x.txt", "x.csv", "x.gwy", "x.gsf"])
def test_export_never_overwrites(capsys, run_path, tmp_path, name):
    path, _ = run_path
    dest = tmp_path / name
    dest.write_bytes(b"precious")
    code, _, err = _cli(capsys, "runs", "export", str(path), str(dest))
    assert code == 2 and "refusing to overwrite" in err and dest.read_bytes() == b"precious"
    assert not list(tmp_path.glob(".*.part"))


def test_export_from_a_format1_file(capsys, tmp_path):
    from pathlib import Path

    src = Path(__file__).parent / "data" / "run_format1.h5"
    code, out, err = _cli(capsys, "runs", "export", str(src), str(tmp_path / "o.csv"), "--json")
    assert code == 0, err
    assert json.loads(out)["n_samples"] == 512


def test_runs_show_lists_images_storage_and_provenance(capsys, run_path):
    path, _ = run_path
    code, out, err = _cli(capsys, "runs", "show", str(path))
    assert code == 0, err
    assert "stored as uint16 codes (14-bit)" in out and "image height: 9 x 6 px" in out
    assert "written by afm_lab" in out and "afm_lab.run/2" in out
    code, out, err = _cli(capsys, "runs", "show", str(path), "--json")
    d = json.loads(out)
    assert d["record_storage"] == {"photodiode": "uint16 codes (14-bit)"} and d["provenance"]["packages"]["h5py"]
    assert [i["name"] for i in d["images"]] == ["height", "photodiode"]
