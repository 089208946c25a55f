"""Every input file afm_lab reads, corrupted every way a clumsy or hostile user might:
each command that reads it exits 2 with exactly one line on stderr naming the file (or
the key inside it) and what is wrong, prints no traceback and writes nothing.

Formats: run files (.h5), images (.gwy, .gsf, .npy, .npz, .png, text matrices), text
records, group CSV tables and rig TOML (``--config`` of every command that takes one).
Generic variants of each: empty, random bytes (seeded), truncated, another format under
the right suffix, a folder, a missing file, a path under a regular file, no read
permission; then format-specific traps (GWY sizes and nesting, NumPy object arrays and
huge headers, HDF5 layouts, sample rates, wrong-typed TOML values, unknown option keys).

Also: ``--config`` is honoured by every command that takes it (the file's settings reach
the rig), the backend registry's option keys are the ones each constructor accepts, and
the GUI shows a corrupt run file as one status line.
"""

from __future__ import annotations

import io
import logging
import os
import re
import struct
import sys
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest

from afm_lab.analysis.io_images import gsf_bytes
from afm_lab.analysis.tables import TABLE_4_1_CSV
from afm_lab.cli.main import main
from afm_lab.config.backends import BACKENDS
from afm_lab.errors import InputError
from afm_lab.instruments.base import Record
from afm_lab.runfile import RunWriter

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from test_analysis_images import _cstr, _object, write_gwy  # noqa: E402
from test_analysis_records import FS, step_record  # noqa: E402

RNG_SEED = 1234


# ----------------------------------------------------------------------------- helpers
def _tree(root: Path) -> dict[str, int]:
    """Every file under ``root`` (hidden ones too) with its size."""
    return {str(p.relative_to(root)): (p.stat().st_size if p.is_file() else -1) for p in sorted(root.rglob("*"))}


def refused(capsys, tmp_path: Path, argv: list[str], names: tuple[str, ...]) -> str:
    """Run ``afm-lab argv`` in-process: exit 2, one stderr line naming each of ``names``,
    no traceback, nothing on stdout, no file created or changed under ``tmp_path``."""
    before = _tree(tmp_path)
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's usage errors (not expected here)
        code = exc.code
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert code == 2, (argv, code, err)
    assert len(lines) == 1, (argv, err)
    assert lines[0].startswith("afm-lab: error: "), err
    assert "Traceback" not in err and "internal error" not in err
    for name in names:
        assert name in lines[0], (name, lines[0])
    assert out == ""
    assert _tree(tmp_path) == before, argv
    return lines[0]


def _random_bytes(n: int = 512) -> bytes:
    return np.random.default_rng(RNG_SEED).bytes(n)


# ----------------------------------------------------------------------------- valid files
def _step() -> np.ndarray:
    return step_record(n_cycles=2600, step_cycle=1300, noise_v=0.01, seed=RNG_SEED)


def valid_run(path: Path) -> Path:
    rng = np.random.default_rng(RNG_SEED)
    with RunWriter(path) as run:
        run.add_record("photodiode", Record(_step(), FS, vertical_range_vpp=2.0))
        run.add_table("t", {"x": np.arange(3.0), "y": np.arange(3.0)})
        run.add_image("topo", rng.normal(size=(8, 8)), x_real=1e-6, y_real=1e-6)
    return path


def _image(seed: int = RNG_SEED) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(16, 16))


def _png_bytes() -> bytes:
    from matplotlib import image as mpimg

    buf = io.BytesIO()
    mpimg.imsave(buf, _image(), format="png", cmap="gray")
    return buf.getvalue()


def _npy_bytes(arr) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _gwy_bytes(tmp: Path) -> bytes:
    write_gwy(tmp, {"Height": _image()})
    data = tmp.read_bytes()
    tmp.unlink()
    return data


def _text_matrix() -> bytes:
    return "\n".join(" ".join(f"{v:.6f}" for v in row) for row in _image()).encode()


def _text_record() -> bytes:
    return "\n".join(f"{v:.6f}" for v in _step()).encode()


RIG_TOML = b'[rig]\nseed = 3\n[rig.plant]\nresonance_hz = 301200.0\n'

#: name -> (suffix, valid bytes maker(tmp dir), commands reading it: argv makers (path, out) -> argv,
#: truncation breaks it (text formats cut at a line end stay valid))
FORMATS = {
    "run": (".h5", lambda d: valid_run(d / "v.h5").read_bytes(), [
        lambda p, o: ["runs", "show", p, "--json"],
        lambda p, o: ["runs", "export", p, o],
        lambda p, o: ["analyze", "record", p, "--json"],
    ], True),
    "gwy": (".gwy", lambda d: _gwy_bytes(d / "v.gwy"), [lambda p, o: ["analyze", "image", p, "--json"]], True),
    "gsf": (".gsf", lambda d: gsf_bytes(_image(), 1e-6, 1e-6, xy_units="m", z_units="m"),
            [lambda p, o: ["analyze", "image", p, "--json"]], True),
    "npy": (".npy", lambda d: _npy_bytes(_image()), [
        lambda p, o: ["analyze", "image", p, "--json"],
        lambda p, o: ["analyze", "image", str(Path(o).parent / "good.npy"), "--retrace", p, "--json"],
    ], True),
    "npz": (".npz", lambda d: _npz_bytes(a=_image()), [lambda p, o: ["analyze", "image", p, "--json"]], True),
    "png": (".png", lambda d: _png_bytes(), [lambda p, o: ["analyze", "image", p, "--json"]], True),
    "matrix": (".txt", lambda d: _text_matrix(), [lambda p, o: ["analyze", "image", p, "--json"]], True),
    "record": (".dat", lambda d: _text_record(), [lambda p, o: ["analyze", "record", p, "--fs", str(FS), "--json"]],
               False),
    "csv": (".csv", lambda d: TABLE_4_1_CSV.read_bytes(), [lambda p, o: ["analyze", "groups", p, "--json"]], False),
    "toml": (".toml", lambda d: RIG_TOML, [
        lambda p, o: ["rig", "check", "--config", p, "--json"],
        lambda p, o: ["zloop", "--config", p, "--duration-s", "0.1", "--json"],
        lambda p, o: ["withdraw", "--config", p, "--json"],
        lambda p, o: ["tune", "--config", p, "--json"],
        lambda p, o: ["calibrate", "--config", p, "--json"],
        lambda p, o: ["approach", "--config", p, "--json"],
        lambda p, o: ["freqresp", "--config", p, "--json"],
        lambda p, o: ["series", "--config", p, "--json"],
        lambda p, o: ["serve-sim", "--config", p, "--duration-s", "0", "--json"],
        lambda p, o: ["gui", "--config", p, "--exit-after-s", "0"],
    ], False),
}
#: What to put under the right suffix as "another format".
OTHER_FORMAT = {"run": "png", "gwy": "run", "gsf": "png", "npy": "matrix", "npz": "npy", "png": "gwy",
                "matrix": "png", "record": "png", "csv": "png", "toml": "png"}
GENERIC = ("empty", "random", "truncated", "other-format", "folder", "missing", "under-a-file", "unreadable")


def _make_variant(tmp_path: Path, fmt: str, variant: str) -> Path:
    suffix, make, _, _ = FORMATS[fmt]
    scratch = tmp_path / "scratch"
    scratch.mkdir(exist_ok=True)
    path = tmp_path / f"bad{suffix}"
    if variant == "empty":
        path.write_bytes(b"")
    elif variant == "random":
        path.write_bytes(_random_bytes())
    elif variant == "truncated":
        data = make(scratch)
        path.write_bytes(data[: len(data) // 2])
    elif variant == "other-format":
        path.write_bytes(FORMATS[OTHER_FORMAT[fmt]][1](scratch))
    elif variant == "folder":
        path.mkdir()
    elif variant == "missing":
        pass
    elif variant == "under-a-file":
        (tmp_path / "plain").write_bytes(b"x")
        path = tmp_path / "plain" / f"bad{suffix}"
    elif variant == "unreadable":
        path.write_bytes(make(scratch))
        path.chmod(0)
    for p in scratch.iterdir():
        p.unlink()
    scratch.rmdir()
    return path


GENERIC_CASES = [
    pytest.param(fmt, variant, i, id=f"{fmt}-{variant}-{i}")
    for fmt, (_, _, commands, truncatable) in FORMATS.items()
    for variant in GENERIC
    if variant != "truncated" or truncatable
    for i in range(len(commands))
]


@pytest.mark.parametrize("fmt, variant, i", GENERIC_CASES)
def test_a_corrupt_input_file_is_refused_in_one_line(tmp_path, capsys, monkeypatch, fmt, variant, i):
    np.save(tmp_path / "good.npy", _image(7))  # the trace of the --retrace case
    path = _make_variant(tmp_path, fmt, variant)
    if variant == "unreadable" and os.geteuid() == 0:
        # root reads anything: show the readers what any other user sees (os.access says no)
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, *a, **k: False if (
            Path(p) == path and mode & os.R_OK) else real_access(p, mode, *a, **k))
    argv = FORMATS[fmt][2][i](str(path), str(tmp_path / "out.txt"))
    line = refused(capsys, tmp_path, argv, (str(path),))
    assert re.search(r"=('[^']*'|\S+) cannot be used: needs ", line), line


def test_the_valid_files_are_read(tmp_path, capsys):
    """The valid sides of the table work (so the refusals above are about the damage)."""
    np.save(tmp_path / "good.npy", _image(7))
    for fmt in ("run", "gwy", "gsf", "npy", "npz", "png", "matrix", "record", "csv"):
        suffix, make, commands, _ = FORMATS[fmt]
        path = tmp_path / f"ok{suffix}"
        path.write_bytes(make(tmp_path))
        for argv_of in commands:
            argv = argv_of(str(path), str(tmp_path / f"out-{fmt}.txt"))
            assert main(argv) == 0, (argv, capsys.readouterr().err)
    capsys.readouterr()


# ----------------------------------------------------------------------------- format traps
def _gwy_field(xres: int, yres: int, data: np.ndarray) -> bytes:
    field = ("object", "GwyDataField", {"xres": xres, "yres": yres, "xreal": 1e-6, "yreal": 1e-6, "data": data})
    return b"GWYP" + _object("GwyContainer", {"/0/data": field, "/0/data/title": "Height"})


def _gwy_nested(depth: int) -> bytes:
    blob = _cstr("GwyContainer") + struct.pack("<I", 0)
    for _ in range(depth):
        comp = _cstr("a") + b"o" + blob
        blob = _cstr("GwyContainer") + struct.pack("<I", len(comp)) + comp
    return b"GWYP" + blob


def _npy_header_only(shape: tuple, descr: str = "<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue() + b"\0" * 64


def _npz_of_members(**members: bytes) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            zf.writestr(name + ".npy", data)
    return buf.getvalue()


def _gsf_claiming(nx: int, ny: int) -> bytes:
    header = f"Gwyddion Simple Field 1.0\nXRes = {nx}\nYRes = {ny}\n".encode()
    return header + b"\0" * (4 - len(header) % 4) + b"\0" * 64


IMAGE_TRAPS = [
    ("gwy-xres-0", ".gwy", lambda: _gwy_field(0, 4, np.zeros(0)), "at least 2 x 2"),
    ("gwy-xres-negative", ".gwy", lambda: _gwy_field(-2, -2, np.zeros(4)), "at least 2 x 2"),
    ("gwy-huge", ".gwy", lambda: _gwy_field(100_000, 100_000, np.zeros(4)), "at most"),
    ("gwy-5000-deep", ".gwy", lambda: _gwy_nested(5000), "nested deeper"),
    ("gwy-nan", ".gwy", lambda: _gwy_field(2, 2, np.array([0.0, np.nan, 1.0, 2.0])), "finite"),
    ("gwy-no-channel", ".gwy", lambda: b"GWYP" + _object("GwyContainer", {"/0/x": 1}), "GwyDataField"),
    ("gsf-huge", ".gsf", lambda: _gsf_claiming(100_000, 100_000), "at most"),
    ("gsf-zero", ".gsf", lambda: _gsf_claiming(0, 5), "at least 2 x 2"),
    ("gsf-no-xres", ".gsf", lambda: b"Gwyddion Simple Field 1.0\nYRes = 2\n\0\0\0", "XRes"),
    ("npz-object-array", ".npz", lambda: _npz_of_members(a=np.lib.format.magic(1, 0) + b"x"), ""),
    ("npz-pickled-object", ".npz", lambda: _npz_bytes(a=np.array([{"x": 1}], dtype=object)), "numeric values"),
    ("npz-1d", ".npz", lambda: _npz_bytes(a=np.zeros(5)), "2-D"),
    ("npz-strings", ".npz", lambda: _npz_bytes(a=np.array([["a", "b"], ["c", "d"]])), "numeric values"),
    ("npz-huge-header", ".npz", lambda: _npz_of_members(a=_npy_header_only((100_000, 100_000))), "at most"),
    ("npz-empty-archive", ".npz", lambda: _npz_of_members(), "at least one 2-D array"),
    ("npy-huge-header", ".npy", lambda: _npy_header_only((100_000, 100_000)), "at most"),
    ("npy-object", ".npy", lambda: _npy_header_only((2, 2), "|O"), "numeric values"),
    ("npy-3-layers", ".npy", lambda: _npy_bytes(np.zeros((3, 4, 4))), "2-D"),
    ("matrix-ragged", ".txt", lambda: b"1 2 3\n4 5\n", ""),
    ("matrix-nan", ".txt", lambda: b"1 2\nnan 4\n", "finite"),
    ("matrix-one-row", ".txt", lambda: b"1 2 3\n", "2 x 2"),
]


@pytest.mark.parametrize("suffix, make, says", [pytest.param(s, m, w, id=n) for n, s, m, w in IMAGE_TRAPS])
def test_image_traps_are_refused_in_one_line(tmp_path, capsys, suffix, make, says):
    path = tmp_path / f"trap{suffix}"
    path.write_bytes(make())
    line = refused(capsys, tmp_path, ["analyze", "image", str(path)], (str(path), "file="))
    assert says in line


def test_the_gwy_reader_allocates_nothing_for_a_claimed_size(tmp_path):
    """A GWY array count of 2^32-1 values in a tiny file: refused before allocating."""
    from afm_lab.analysis.io_images import load_image

    comp = _cstr("data") + b"D" + struct.pack("<I", 2**32 - 1)
    body = _cstr("xres") + b"i" + struct.pack("<i", 2) + _cstr("yres") + b"i" + struct.pack("<i", 2) + comp
    field = _cstr("GwyDataField") + struct.pack("<I", len(body)) + body
    top = _cstr("/0/data") + b"o" + field
    path = tmp_path / "claim.gwy"
    path.write_bytes(b"GWYP" + _cstr("GwyContainer") + struct.pack("<I", len(top)) + top)
    with pytest.raises(InputError, match="truncated"):
        load_image(path)


def _run_edit(path: Path, edit) -> Path:
    valid_run(path)
    with h5py.File(path, "r+") as f:
        edit(f)
    return path


def _records_as_dataset(f):
    del f["records"]
    f["records"] = np.zeros(3)


def _replace_volts(value, **kw):
    """An edit replacing the record's samples by ``value`` (or a dataset made with ``kw``)."""
    def edit(f):
        g = f["records/photodiode"]
        del g["volts"]
        if kw:
            g.create_dataset("volts", **kw)
        else:
            g["volts"] = value
    return edit


def _set_attr(where: str, name: str, value):
    def edit(f):
        f[where].attrs[name] = value
    return edit


def _delete(where: str):
    def edit(f):
        del f[where]
    return edit


def _volts_a_group(f):
    g = f["records/photodiode"]
    del g["volts"]
    g.create_group("volts")


def _image_huge(f):
    g = f["images/topo"]
    del g["data"]
    g.create_dataset("data", shape=(1 << 15, 1 << 15), dtype="f8", chunks=(256, 256), compression="gzip")


RUN_TRAPS = [
    ("records-a-dataset", _records_as_dataset, "/records: a group"),
    ("tables-missing", _delete("tables"), "/tables: a group"),
    ("string-records", _replace_volts(np.array([b"x", b"y"] * 20)), "numeric values"),
    ("2-d-record", _replace_volts(np.zeros((4, 4))), "1-D"),
    ("record-is-a-group", _volts_a_group, "a dataset"),
    ("nan-sample-rate", _set_attr("records/photodiode", "sample_rate_hz", float("nan")), "sample_rate_hz"),
    ("zero-sample-rate", _set_attr("records/photodiode", "sample_rate_hz", 0.0), "sample_rate_hz"),
    ("string-sample-rate", _set_attr("records/photodiode", "sample_rate_hz", "fast"), ""),
    ("inf-t0", _set_attr("records/photodiode", "t0_s", float("inf")), "t0_s"),
    ("meta-not-json", _set_attr("records/photodiode", "meta_json", "{oops"), ""),
    ("meta-a-list", _set_attr("records/photodiode", "meta_json", "[1, 2]"), "JSON object"),
    ("settings-not-json", _set_attr("/", "settings_json", "{oops"), ""),
    ("settings-a-number", _set_attr("/", "settings_json", "5"), "JSON object"),
    ("foreign-format", _set_attr("/", "format", "someone.else/1"), "format"),
    ("no-run-id", lambda f: f.attrs.__delitem__("run_id"), ""),
    ("huge-compressed-record", _replace_volts(None, shape=(1 << 29,), dtype="f8", chunks=(1 << 16,),
                                              compression="gzip"), "at most"),
    ("huge-compressed-image", _image_huge, "at most"),
]


@pytest.mark.parametrize("edit, says", [pytest.param(e, s, id=n) for n, e, s in RUN_TRAPS])
@pytest.mark.parametrize("command", ["show", "export", "analyze"])
def test_run_file_traps_are_refused_in_one_line(tmp_path, capsys, edit, says, command):
    path = _run_edit(tmp_path / "trap.h5", edit)
    argv = {"show": ["runs", "show", str(path), "--json"],
            "export": ["runs", "export", str(path), str(tmp_path / "out.csv")],
            "analyze": ["analyze", "record", str(path), "--json"]}[command]
    line = refused(capsys, tmp_path, argv, (str(path), "file="))
    assert says in line


@pytest.mark.parametrize("fs", ["1e300", "1e-300", "0", "-1e6", "nan", "inf"])
def test_a_text_record_sample_rate_out_of_range_is_refused(tmp_path, capsys, fs):
    path = tmp_path / "rec.dat"
    path.write_bytes(_text_record())
    refused(capsys, tmp_path, ["analyze", "record", str(path), "--fs", fs], ("--fs=",))


@pytest.mark.parametrize("text, says", [("1\nnan\n2\n" * 10, "finite"), ("1\n2\nthree\n", "three"),
                                        ("1 2\n3 4\n", "")])
def test_a_text_record_with_bad_values_is_refused(tmp_path, capsys, text, says):
    path = tmp_path / "rec.dat"
    path.write_text(text)
    line = refused(capsys, tmp_path, ["analyze", "record", str(path), "--fs", "1e6"], (str(path),))
    assert says in line


def test_fs_is_refused_for_a_run_file_even_with_another_suffix(tmp_path, capsys):
    path = tmp_path / "run.bin"
    path.write_bytes(valid_run(tmp_path / "v.h5").read_bytes())
    (tmp_path / "v.h5").unlink()
    refused(capsys, tmp_path, ["analyze", "record", str(path), "--fs", "1e6"], ("--fs",))


# ----------------------------------------------------------------------------- rig TOML traps
TOML_TRAPS = [
    ("binary", _random_bytes(64), "--config="),
    ("utf-16", "[rig]\nseed = 1\n".encode("utf-16"), "--config="),
    ("seed-negative", b"[rig]\nseed = -1\n", "rig.seed"),
    ("seed-string", b'[rig]\nseed = "one"\n', "rig.seed"),
    ("empty", b"", "[rig] table"),
    ("no-rig-table", b"[zloop]\nperiod_s = 0.03\n", "[rig] table"),
    ("plant-5", b"[rig]\nplant = 5\n", "rig.plant"),
    ("options-5", b"[rig.generator]\noptions = 5\n", "rig.generator.options"),
    ("sim-option-unknown", b"[rig.generator]\noptions = { bogus = 1 }\n", "rig.generator.options.bogus"),
    ("visa-option-unknown", b'[rig.generator]\nbackend = "visa"\noptions = { bogus = 1 }\n',
     "rig.generator.options.bogus"),
    ("visa-daq-option-unknown", b'[rig.daq]\nbackend = "visa"\noptions = { timeout = 1 }\n',
     "rig.daq.options.timeout"),
    ("ni-option-unknown", b'[rig.digitizer]\nbackend = "ni"\noptions = { simulat = true }\n',
     "rig.digitizer.options.simulat"),
    ("plant-key-unknown", b"[rig.plant]\nbogus = 1\n", "rig.plant.bogus"),
    ("plant-wrong-type", b'[rig.plant]\ndrift_nm_per_s = "x"\n', "rig.plant.drift_nm_per_s"),
    ("backend-unknown", b'[rig.daq]\nbackend = "gpib"\n', "rig.daq.backend"),
    ("clock-5", b"[rig]\nclock = 5\n", "rig.clock"),
    ("rig-not-a-table", b"rig = 5\n", "rig"),
    ("bad-toml", b"[rig\n", "valid TOML"),
    ("slew-nan", b"[rig]\nwithdraw_slew_nm_per_s = nan\n", "rig.withdraw_slew_nm_per_s"),
    ("seed-huge", b"[rig]\nseed = 99999999999999\n", "rig.seed"),
    ("plant-seed-negative", b"[rig.plant]\nseed = -1\n", "rig.plant.seed"),
    ("plant-seed-huge", b"[rig.plant]\nseed = 99999999999999999999\n", "rig.plant.seed"),
    ("plant-q-negative", b"[rig.plant]\nq = -5\n", "rig.plant.q"),
    ("plant-surface-kind", b'[rig.plant]\nsurface = { kind = "x" }\n', "rig.plant.surface.kind"),
]
CONFIG_COMMANDS = [argv_of("{}", "") for argv_of in FORMATS["toml"][2]]


@pytest.mark.parametrize("data, says", [pytest.param(d, s, id=n) for n, d, s in TOML_TRAPS])
@pytest.mark.parametrize("argv", CONFIG_COMMANDS, ids=lambda a: a[0])
def test_a_bad_rig_toml_is_refused_at_load_by_every_command(tmp_path, capsys, data, says, argv):
    path = tmp_path / "rig.toml"
    path.write_bytes(data)
    line = refused(capsys, tmp_path, [str(path) if a == "{}" else a for a in argv], (str(path), says))
    assert "VisaAwg" not in line and "SimFgen" not in line  # refused by the file check, not a constructor


def test_unknown_options_are_refused_before_any_instrument_is_contacted(tmp_path, capsys, monkeypatch):
    """A visa rig whose DAQ has a bad option: nothing is opened (the generator would be
    opened first if the DAQ's constructor were the one to refuse it)."""
    import afm_lab.instruments.rig as rig_module

    opened = []
    monkeypatch.setattr(rig_module, "open_instrument", lambda *a, **k: opened.append(a) or pytest.fail("opened"))
    path = tmp_path / "rig.toml"
    path.write_text('[rig.generator]\nbackend = "visa"\n[rig.digitizer]\nbackend = "visa"\n'
                    '[rig.daq]\nbackend = "visa"\noptions = { bogus = 1 }\n')
    refused(capsys, tmp_path, ["rig", "check", "--config", str(path)], ("rig.daq.options.bogus",))
    assert opened == []


@pytest.mark.parametrize("backend, instrument", [(b, i) for b, info in BACKENDS.items() for i in info.factories])
def test_the_registry_option_keys_are_the_ones_each_constructor_takes(backend, instrument):
    """One list of option keys: the registry's (checked at load) equals what each backend
    constructor accepts (it names the allowed keys when refusing an unknown one)."""
    import importlib

    module, cls = BACKENDS[backend].factories[instrument].split(":")
    factory = getattr(importlib.import_module(module), cls)
    with pytest.raises(InputError) as info:
        factory("resource", {"__not_an_option__": 1})
    allowed = re.search(r"a known option key \(([^)]*)\)", info.value.limit)
    assert allowed is not None, info.value
    keys = set() if allowed.group(1) == "none" else set(allowed.group(1).split(", "))
    assert keys == set(BACKENDS[backend].option_keys[instrument])


# ----------------------------------------------------------------------------- --config honoured
HONOURED_TOML = ('[rig]\nseed = 5\nwithdraw_coarse_steps = 7\n[rig.generator]\noptions = { memory_samples = 4194304 }\n'
                 '[rig.plant]\nresonance_hz = 301200.0\n')


class _Built(InputError):
    """Raised where the rig would be built: the command stops there (exit 2)."""

    def __init__(self) -> None:
        super().__init__("probe", "built", "stop here")


@pytest.mark.parametrize("argv", [
    ["rig", "check"], ["zloop", "--duration-s", "0.1"], ["withdraw"], ["tune"], ["calibrate"], ["approach"],
    ["freqresp"], ["series"],
], ids=lambda a: a[0])
def test_config_settings_reach_the_rig_of_every_command(tmp_path, capsys, monkeypatch, argv):
    """The rig each command builds is the file's: its plant override, seed and backend
    options (the builder is stopped there; the end-to-end cases follow)."""
    import afm_lab.instruments.rig as rig_module

    seen = []

    def capture(settings=None, clock=None):
        seen.append(settings)
        raise _Built()

    monkeypatch.setattr(rig_module, "build_rig", capture)
    path = tmp_path / "rig.toml"
    path.write_text(HONOURED_TOML)
    assert main([*argv, "--config", str(path)]) == 2
    capsys.readouterr()
    (settings,) = seen
    assert settings.plant["resonance_hz"] == 301200.0 and settings.seed == 5
    assert settings.generator.options == {"memory_samples": 4194304}
    assert settings.withdraw_coarse_steps == 7


def test_serve_sim_serves_the_config_plant(tmp_path, capsys, monkeypatch):
    import afm_lab.sim.plant.virtual_afm as vafm

    seen = []

    class Capture:
        def __init__(self, config, clock, **options):
            seen.append(config)
            raise _Built()

    monkeypatch.setattr(vafm, "VirtualAFM", Capture)
    path = tmp_path / "rig.toml"
    path.write_text(HONOURED_TOML)
    assert main(["serve-sim", "--config", str(path), "--duration-s", "0"]) == 2
    capsys.readouterr()
    assert seen[0].resonance_hz == 301200.0


def test_gui_opens_the_config_rig(tmp_path, monkeypatch):
    """``gui --config``: the session the window gets is built from the file."""
    import afm_lab.ui.app as app

    seen = {}

    def fake_run_gui(backend=None, config_path=None, **kw):
        from afm_lab.ui.session import load_settings

        seen["settings"] = load_settings(config_path, backend)
        return 0

    monkeypatch.setattr(app, "run_gui", fake_run_gui)
    path = tmp_path / "rig.toml"
    path.write_text(HONOURED_TOML)
    assert main(["gui", "--config", str(path), "--screenshot", str(tmp_path / "s.png"), "--exit-after-s", "0"]) == 0
    assert seen["settings"].plant["resonance_hz"] == 301200.0


def test_withdraw_uses_the_config_coarse_steps(tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text(HONOURED_TOML)
    assert main(["withdraw", "--config", str(path), "--json"]) == 0
    out = capsys.readouterr().out
    assert '"coarse_steps": 7' in out


def test_tune_finds_the_config_resonance(tmp_path, capsys):
    """End to end: tune on the config's virtual AFM finds its 301.2 kHz (the built-in one
    resonates at 294.9 kHz), and the run file's settings hold the file's plant."""
    import json

    from afm_lab.runfile import open_run

    path = tmp_path / "rig.toml"
    path.write_text(HONOURED_TOML)
    run_file = tmp_path / "tune.h5"
    assert main(["tune", "--config", str(path), "--json", "--run-file", str(run_file)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["f0_hz"] == pytest.approx(301_200, rel=1e-3)
    assert open_run(run_file).complete


# ----------------------------------------------------------------------------- GUI
def test_gui_opening_a_corrupt_run_file_shows_one_status_line(qtbot, tmp_path, monkeypatch, caplog):
    from afm_lab.ui import acquisition_panel
    from afm_lab.ui.acquisition_panel import AcquisitionPanel
    from afm_lab.ui.main_window import MainWindow
    from afm_lab.ui.persistence import open_settings
    from afm_lab.ui.session import Session

    session = Session.open("sim", runs_dir=tmp_path / "runs")
    window = MainWindow(session, open_settings(str(tmp_path / "gui.ini")), panels=(("acquisition", AcquisitionPanel),))
    qtbot.addWidget(window)
    panel = window.show_panel("acquisition")
    bad = _run_edit(tmp_path / "bad.h5", _records_as_dataset)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(_random_bytes())
    messages: list[str] = []
    panel.status_message.connect(messages.append)
    with caplog.at_level(logging.ERROR):
        for path in (bad, junk, tmp_path / "missing.h5", tmp_path):
            monkeypatch.setattr(acquisition_panel.QFileDialog, "getOpenFileName",
                                staticmethod(lambda *a, p=path, **k: (str(p), "")))
            n_before = len(messages)
            panel.open_dialog()  # the file is opened on a worker: its one line comes later
            qtbot.waitUntil(lambda n=n_before: len(messages) > n, timeout=20000)
    assert len(messages) == 4
    for path, text in zip((bad, junk, tmp_path / "missing.h5", tmp_path), messages):
        assert "\n" not in text and str(path) in text and "cannot be used" in text
    assert "cannot be used" in window.statusBar().currentMessage()
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert panel.record is None
    window.close()
