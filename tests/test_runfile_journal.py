"""The run-file crash journal: one line per item beside the ``.part``, rebuilt by
``recover_run`` when the HDF5 is damaged; finalize/abort remove it."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from afm_lab.errors import InputError
from afm_lab.files import stale_parts
from afm_lab.instruments.base import Record
from afm_lab.runfile import (JOURNAL_LINES, NothingToRecover, RunWriter, final_name_of_part, journal_in_use,
                             journal_path, open_run, read_journal, recover_run)
from afm_lab.sim.plant.quantize import digitize_v


def _coded_record(n: int = 5000, seed: int = 1) -> Record:
    rng = np.random.default_rng(seed)
    volts = digitize_v(0.3 * np.sin(np.arange(n) * 0.1) + rng.normal(0, 0.01, n), 0.0, 1.0, 14)
    return Record(volts=volts, sample_rate_hz=25e6, t0_s=0.5, vertical_range_vpp=1.0, meta={"freq_hz": 3e5})


def _float_record(n: int = 3000, seed: int = 2) -> Record:
    return Record(volts=np.random.default_rng(seed).normal(0, 1, n), sample_rate_hz=1e6)


def _fill(run: RunWriter) -> None:
    run.add_record("coded", _coded_record())
    run.add_record("float", _float_record())
    run.add_table("t", {"x": np.arange(5.0), "label": np.array(list("abcde"))}, units={"x": "nm"})
    for i in range(3):
        run.append_rows("sweep", {"freq_hz": 1e5 + i, "amplitude_v": 0.1 * i, "ok": True},
                        units={"freq_hz": "Hz", "amplitude_v": "V"})
    run.append_rows("sweep", {"freq_hz": [2e5, 3e5], "amplitude_v": [np.nan, 1.0], "ok": [False, True]})
    run.add_image("img", np.arange(12.0).reshape(3, 4), x_real=2.0, y_real=1.5, xy_units="um", z_units="nm")
    run.add_result("summary", {"f0_hz": 294900.0, "q": 99.5})
    run.update_settings(drive={"freq_hz": 294900.0})
    run.set_note("half way")


def _part(run: RunWriter):
    return run.tmp_path, run.journal_path


def _kinds(folder) -> list[str]:
    items, _ = read_journal(folder)
    return [f"{i.kind}/{i.name}" for i in items]


def test_journal_holds_one_line_per_item(tmp_path):
    run = RunWriter(tmp_path / "r.h5", note="n", settings={"a": 1})
    _fill(run)
    part, jdir = _part(run)
    assert jdir.name == f".r.h5.{run.run_id[:8]}.journal.part" and part.name == f".r.h5.{run.run_id[:8]}.part"
    assert _kinds(jdir) == ["run/r.h5", "settings/", "record/coded", "record/float", "table/t",
                            "table_rows/sweep", "table_rows/sweep", "table_rows/sweep", "table_rows/sweep",
                            "image/img", "result/summary", "settings/", "note/"]
    items, bad = read_journal(jdir)
    assert bad == 0
    coded = items[2]
    assert coded.arrays["volts"].dtype == np.uint16  # codes: a quarter of the float bytes
    assert (jdir / f"{coded.seq:06d}_0.npy").is_file()
    assert items[5].arrays["freq_hz"].tolist() == [1e5]  # only the new row
    # the live writer holds the journal; stale_parts lists both temporaries once it is gone
    assert journal_in_use(jdir)
    run.abort()
    assert not part.exists() and not jdir.exists()


def test_append_rows_grows_the_hdf5_table(tmp_path):
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_table("fixed", {"a": np.arange(2)})
        assert run.append_rows("fixed", [{"a": 5}, {"a": 6}]) == 4  # an add_table table grows too
        assert run.append_rows("g", {"x": 1.0, "kind": "free"}) == 1
        assert run.append_rows("g", {"x": [2.0, 3.0], "kind": ["coarse", "fine"]}) == 3
        with pytest.raises(InputError, match="row columns"):
            run.append_rows("g", {"x": 4.0})
        with pytest.raises(InputError, match="rows"):
            run.append_rows("g", {"x": [], "kind": []})
    data = open_run(tmp_path / "r.h5")
    assert data.tables["fixed"]["a"].tolist() == [0, 1, 5, 6]
    assert data.tables["g"]["x"].tolist() == [1.0, 2.0, 3.0]
    assert data.tables["g"]["kind"].tolist() == ["free", "coarse", "fine"]
    assert data.complete and not data.interrupted


def test_finalize_removes_the_journal(tmp_path):
    with RunWriter(tmp_path / "r.h5") as run:
        _fill(run)
        jdir = run.journal_path
        assert jdir.is_dir()
    assert not jdir.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["r.h5"]


def test_abort_keeps_the_journal_when_asked(tmp_path):
    run = RunWriter(tmp_path / "r.h5", keep_partial_on_abort=True)
    run.add_result("x", {"v": 1})
    run.abort()
    assert run.tmp_path.is_file() and (run.journal_path / JOURNAL_LINES).is_file()
    assert not journal_in_use(run.journal_path)
    assert sorted(p.name for p in stale_parts(tmp_path)) == sorted([run.tmp_path.name, run.journal_path.name])


def _assert_recovered(out, expect_rows: int = 5) -> None:
    data = open_run(out)
    assert data.interrupted and not data.complete
    rec = _coded_record()
    assert np.array_equal(data.records["coded"].volts, rec.volts)
    assert data.records["coded"].meta == rec.meta and data.records["coded"].t0_s == 0.5
    assert np.array_equal(data.records["float"].volts, _float_record().volts)
    assert data.record_storage["coded"] == "uint16 codes (14-bit)"
    sweep = data.tables["sweep"]
    assert len(sweep["freq_hz"]) == expect_rows
    assert sweep["freq_hz"].tolist()[:3] == [1e5, 1e5 + 1, 1e5 + 2]
    assert data.table_units["sweep"]["freq_hz"] == "Hz"
    assert data.tables["t"]["label"].tolist() == list("abcde")
    assert np.array_equal(data.images["img"].data, np.arange(12.0).reshape(3, 4))
    assert data.images["img"].xy_units == "um"
    assert data.results["summary"] == {"f0_hz": 294900.0, "q": 99.5}
    assert data.settings == {"a": 1, "drive": {"freq_hz": 294900.0}}
    assert data.note == "half way"
    rf = data.results["recovered_from"]
    assert set(rf) >= {"path", "created_utc", "items", "incomplete"}
    assert "records/coded" in rf["items"] and "tables/sweep" in rf["items"]
    # plain h5py reads it and sees the flags
    with h5py.File(out, "r") as f:
        assert bool(f.attrs["interrupted"]) and not bool(f.attrs["complete"])
        assert f.attrs["finished_utc"] == "" and f.attrs["recovered_utc"]
        assert f["tables/sweep/freq_hz"].shape == (expect_rows,)
        json.loads(f["results"].attrs["recovered_from"])


def _killed_run(tmp_path):
    """A run left as if the process had been killed: file and journal stay."""
    run = RunWriter(tmp_path / "r.h5", note="n", settings={"a": 1}, keep_partial_on_abort=True)
    _fill(run)
    run.abort()
    return run


@pytest.mark.parametrize("damage", ["truncated", "garbage", "missing"])
def test_damaged_hdf5_is_rebuilt_from_the_journal(tmp_path, damage):
    run = _killed_run(tmp_path)
    part = run.tmp_path
    if damage == "truncated":
        data = part.read_bytes()
        part.write_bytes(data[: len(data) // 3])
    elif damage == "garbage":
        part.write_bytes(np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    else:
        part.unlink()
    with pytest.raises(InputError):
        open_run(part) if part.exists() else open_run(tmp_path / "nothing.h5")
    out = recover_run(part if damage != "missing" else run.journal_path, tmp_path / "rec.h5")
    _assert_recovered(out)
    assert open_run(out).run_id == run.run_id
    assert open_run(out).results["recovered_from"]["sources"] == ["journal"]


def test_readable_hdf5_is_copied_and_journal_fills_gaps(tmp_path):
    run = _killed_run(tmp_path)
    with h5py.File(run.tmp_path, "r+") as f:  # the HDF5 lost its last items, the journal has them
        del f["images/img"]
        f["results"].attrs.__delitem__("summary")
    out = recover_run(run.tmp_path, tmp_path / "rec.h5")
    _assert_recovered(out)
    assert open_run(out).results["recovered_from"]["sources"] == ["hdf5", "journal"]


def test_torn_last_journal_line_is_ignored(tmp_path):
    run = _killed_run(tmp_path)
    run.tmp_path.unlink()
    lines = run.journal_path / JOURNAL_LINES
    with open(lines, "ab") as fh:
        fh.write(b'{"seq": 99, "kind": "record", "name": "half", "arr')  # killed mid-line
    items, bad = read_journal(run.journal_path)
    assert bad == 1 and items[-1].kind == "note"
    out = recover_run(run.journal_path, tmp_path / "rec.h5")
    _assert_recovered(out)
    assert "half" not in open_run(out).records


def test_payload_missing_marks_the_item_incomplete(tmp_path):
    run = _killed_run(tmp_path)
    run.tmp_path.unlink()
    items, _ = read_journal(run.journal_path)
    rec = next(i for i in items if i.name == "float")
    (run.journal_path / f"{rec.seq:06d}_0.npy").unlink()
    out = recover_run(run.journal_path, tmp_path / "rec.h5")
    data = open_run(out)
    assert "float" not in data.records and "coded" in data.records
    assert "record/float" in data.results["recovered_from"]["incomplete"]


def test_nothing_to_recover(tmp_path):
    junk = tmp_path / ".x.h5.12345678.part"
    junk.write_bytes(b"")
    with pytest.raises(NothingToRecover):
        recover_run(junk, tmp_path / "out.h5")
    with pytest.raises(InputError, match="existing"):
        recover_run(tmp_path / ".gone.h5.12345678.part", tmp_path / "out.h5")
    assert not (tmp_path / "out.h5").exists()


def test_final_name_of_part(tmp_path):
    assert final_name_of_part(tmp_path / ".a.b.h5.1234abcd.part") == tmp_path / "a.b.h5"
    assert final_name_of_part(tmp_path / ".s.h5.1234abcd.journal.part") == tmp_path / "s.h5"
    assert journal_path(tmp_path / ".s.h5.1234abcd.part") == tmp_path / ".s.h5.1234abcd.journal.part"
    with pytest.raises(InputError, match="part"):
        final_name_of_part(tmp_path / "s.h5")


def test_recovering_under_the_original_name(tmp_path):
    """The default output of ``runs recover`` is the name the run was meant for: the new
    writer's temporary must not collide with the .part being read."""
    run = _killed_run(tmp_path)
    out = recover_run(run.tmp_path, final_name_of_part(run.tmp_path))
    assert out == tmp_path / "r.h5"
    _assert_recovered(out)
    assert run.tmp_path.is_file()  # the source is left for the caller to remove


# -- afm-lab runs recover -------------------------------------------------------------
def _cli(argv, capsys):
    from afm_lab.cli.main import main

    capsys.readouterr()
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_recover_one_part_under_its_own_name(tmp_path, capsys):
    run = _killed_run(tmp_path)
    rc, out, err = _cli(["runs", "recover", str(run.tmp_path), "--json"], capsys)
    assert rc == 0, err
    info = json.loads(out)
    assert info["path"] == str(tmp_path / "r.h5") and sorted(info["records"]) == ["coded", "float"]
    assert not run.tmp_path.exists() and not run.journal_path.exists()  # removed after the recovery
    _assert_recovered(tmp_path / "r.h5")
    # a second crash of a run with the same name: the name is taken -> <stem>.recovered.h5, --keep keeps the part
    run3 = _killed_run_named(tmp_path, "r.h5")
    rc, out, err = _cli(["runs", "recover", str(run3.tmp_path), "--keep"], capsys)
    assert rc == 0, err
    assert "r.recovered.h5" in out and "marked interrupted" in out
    assert run3.tmp_path.exists() and run3.journal_path.exists()
    _assert_recovered(tmp_path / "r.recovered.h5")
    rc, out, err = _cli(["runs", "recover", str(run3.tmp_path)], capsys)  # both names taken
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "name the output" in err


def _killed_run_named(folder, name: str) -> RunWriter:
    """Like ``_killed_run`` for a final name that already exists (the writer checks it)."""
    tmp = folder / f"_{name}"
    run = RunWriter(tmp, note="n", settings={"a": 1}, keep_partial_on_abort=True)
    _fill(run)
    run.abort()
    part = folder / run.tmp_path.name.replace(f"._{name}.", f".{name}.")
    run.tmp_path.rename(part)
    run.journal_path.rename(journal_path(part))
    run.tmp_path, run.journal_path = part, journal_path(part)
    return run


@pytest.mark.parametrize("make, status, message", [
    (lambda d: d / ".missing.h5.12345678.part", 2, "existing"),
    (lambda d: (d / "plain.h5").write_bytes(b"x") and d / "plain.h5", 2, ".part"),
    (lambda d: (d / ".x.h5.12345678.part").write_bytes(b"") or d / ".x.h5.12345678.part", 1, "nothing to recover"),
])
def test_cli_recover_errors_are_one_line(tmp_path, capsys, make, status, message):
    rc, out, err = _cli(["runs", "recover", str(make(tmp_path))], capsys)
    assert rc == status
    assert len(err.strip().splitlines()) == 1 and message in err
    assert not (tmp_path / "x.h5").exists()


def test_cli_recover_folder_recovers_cleans_and_skips_live_writers(tmp_path, capsys):
    sub = tmp_path / "day1"
    sub.mkdir()
    dead = _killed_run(sub)
    live = RunWriter(tmp_path / "live.h5")
    live.add_result("x", {"v": 1})
    export_part = tmp_path / ".table.csv.1234abcd.part"
    export_part.write_text("freq_hz,amplitude_v\n1,2\n")
    empty = tmp_path / ".img.png.deadbeef.part"
    empty.write_bytes(b"")
    rc, out, err = _cli(["runs", "recover", "--folder", str(tmp_path), "--json"], capsys)
    assert rc == 0, err
    report = json.loads(out)
    assert [r["path"] for r in report["recovered"]] == [str(sub / "r.h5")]
    assert set(report["recovered"][0]) == {"part", "path", "records", "tables", "results"}
    assert sorted(report["removed"]) == sorted([str(dead.tmp_path), str(dead.journal_path)])
    assert export_part.exists() and empty.exists() and report["failed"] == []  # not without --clean
    assert live.tmp_path.exists() and live.journal_path.exists()  # a live writer's parts are left alone
    rc, out, err = _cli(["runs", "recover", "--folder", str(tmp_path), "--clean", "--json"], capsys)
    assert rc == 0, err
    report = json.loads(out)
    assert report["recovered"] == [] and sorted(report["removed"]) == sorted([str(export_part), str(empty)])
    live.finalize()
    assert open_run(tmp_path / "live.h5").complete
    _assert_recovered(sub / "r.h5")
