"""Run files: exact round trip, atomic naming, interrupted writes, text export."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

import afm_lab
from afm_lab.errors import InputError
from afm_lab.instruments.base import Record
from afm_lab.runfile import RunWriter, export_text, journal_path, open_run, read_text_record, recover_run

SETTINGS = {
    "drive": {"freq_hz": 294_900.123456789, "A_v": 0.025, "B": 0.1, "harmonics": [1, 2], "name": "bi-harmonic"},
    "generator": {"sample_rate_hz": 100e6, "gain_v": 0.0275, "script": "repeat forever\n generate wfm0\nend repeat"},
    "digitizer": {"range_vpp": 1.0, "trigger": "immediate", "record_samples": 4_000_000},
    "zloop": {"kp": 0.0, "ki": 1.234e-5, "period_s": 0.03, "enabled": True, "filter": None},
    "plant": {"model": "dmt", "nested": {"deeper": {"q": 100, "xs_norm": 0.3633, "weird": float("nan")}}},
}


def _record(n=1000, seed=0, rate=25e6):
    rng = np.random.default_rng(seed)
    return Record(volts=rng.normal(size=n), sample_rate_hz=rate, t0_s=0.125, vertical_range_vpp=2.0,
                  channel="0", meta={"z_step_nm": 5.0})


def test_round_trip_every_dataset_and_setting_exactly(tmp_path):
    path = tmp_path / "run.h5"
    rec_a, rec_b = _record(1000, 1), _record(777, 2, rate=10e6)
    freq = np.linspace(290e3, 300e3, 101)
    amp = np.sin(freq)
    with RunWriter(path, note="B=0.1 step, tip #3 — µ", settings=SETTINGS) as run:
        run.add_record("a", rec_a, meta={"iteration": 4})
        run.add_record("b", rec_b)
        run.add_table("sweep", {"freq_hz": freq, "amplitude_v": amp, "label": np.array(["x"] * 101)},
                      units={"freq_hz": "Hz", "amplitude_v": "V"})
        run.add_result("step", {"change_v": 0.0212345678901234, "ok": True, "list": [1, 2.5]})
        run_id = run.run_id
    data = open_run(path)
    assert data.run_id == run_id and len(run_id) == 36
    assert data.software_version == afm_lab.__version__
    assert data.note == "B=0.1 step, tip #3 — µ"
    assert data.complete and data.created_utc <= data.finished_utc
    # NaN breaks ==, so compare the JSON text and the NaN separately.
    assert json.dumps(data.settings) == json.dumps(SETTINGS)
    assert np.isnan(data.settings["plant"]["nested"]["deeper"]["weird"])
    assert data.settings["drive"]["freq_hz"] == SETTINGS["drive"]["freq_hz"]
    a = data.record("a")
    assert np.array_equal(a.volts, rec_a.volts) and a.volts.dtype == rec_a.volts.dtype
    assert a.sample_rate_hz == 25e6 and a.t0_s == 0.125 and a.vertical_range_vpp == 2.0
    assert a.meta == {"z_step_nm": 5.0, "iteration": 4}
    assert np.array_equal(data.record("b").volts, rec_b.volts) and data.record("b").sample_rate_hz == 10e6
    assert np.array_equal(data.tables["sweep"]["freq_hz"], freq)
    assert list(data.tables["sweep"]) == ["freq_hz", "amplitude_v", "label"]
    assert data.table_units["sweep"]["freq_hz"] == "Hz"
    assert list(data.tables["sweep"]["label"]) == ["x"] * 101
    assert data.results["step"] == {"change_v": 0.0212345678901234, "ok": True, "list": [1, 2.5]}
    with h5py.File(path, "r") as f:  # plain HDF5 for MATLAB users: units and time base
        g = f["records/a"]  # afm_lab.run/2: an NXdata group (run/1: the dataset itself)
        assert g["volts"].attrs["units"] == "V" and g.attrs["dt_s"] == 1 / 25e6
    summary = data.summary()
    assert [r["name"] for r in summary["records"]] == ["a", "b"]
    assert summary["records"][0]["n_samples"] == 1000


def test_structured_table_and_settings_update(tmp_path):
    arr = np.zeros(3, dtype=[("x", float), ("y", int)])
    arr["x"] = [1.5, 2.5, 3.5]
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_table("t", arr)
        run.update_settings(drive={"B": 0.0})
        run.update_settings(zloop={"ki": 1.0})
        run.set_note("later note")
    data = open_run(tmp_path / "r.h5")
    assert data.settings == {"drive": {"B": 0.0}, "zloop": {"ki": 1.0}}
    assert data.note == "later note"
    assert np.array_equal(data.tables["t"]["x"], arr["x"])


def test_never_overwrites_existing_file(tmp_path):
    path = tmp_path / "run.h5"
    path.write_bytes(b"precious")
    with pytest.raises(InputError, match="refusing to overwrite"):
        RunWriter(path)
    assert path.read_bytes() == b"precious"
    with pytest.raises(InputError, match="refusing to overwrite"):
        export_text(_record(5), path)
    assert path.read_bytes() == b"precious"


def test_final_name_taken_during_run_is_not_overwritten(tmp_path):
    path = tmp_path / "run.h5"
    run = RunWriter(path)
    run.add_record("a", _record(10))
    path.write_bytes(b"someone else")
    with pytest.raises(InputError, match="refusing to overwrite"):
        run.finalize()
    assert path.read_bytes() == b"someone else"
    assert np.array_equal(open_run(run.tmp_path).record("a").volts, _record(10).volts)


def test_exception_inside_block_leaves_no_file(tmp_path):
    path = tmp_path / "run.h5"
    with pytest.raises(RuntimeError):
        with RunWriter(path) as run:
            run.add_record("a", _record(10))
            assert run.tmp_path.exists() and not path.exists()
            raise RuntimeError("crash")
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_failed_record_write_does_not_damage_earlier_records(tmp_path, monkeypatch):
    path = tmp_path / "run.h5"
    run = RunWriter(path, settings={"a": 1})
    run.add_record("first", _record(100, 1))
    real_setitem = h5py.AttributeManager.__setitem__

    def failing_setitem(self, key, value):  # dies after the data are in, mid-attributes
        if key == "channel":
            raise OSError("disk full (simulated)")
        return real_setitem(self, key, value)

    monkeypatch.setattr(h5py.AttributeManager, "__setitem__", failing_setitem)
    with pytest.raises(OSError, match="simulated"):
        run.add_record("second", _record(100, 2))
    monkeypatch.setattr(h5py.AttributeManager, "__setitem__", real_setitem)
    run.add_record("third", _record(100, 3))
    run.finalize()
    data = open_run(path)
    assert list(data.records) == ["first", "third"]
    assert np.array_equal(data.record("first").volts, _record(100, 1).volts)


def test_killed_writer_leaves_no_final_file_and_earlier_runs_intact(tmp_path):
    """A process killed (os._exit) in the middle of writing its third record: nothing under
    the final name, the earlier complete run is untouched, the flushed records of the
    interrupted run are still readable from its .part file."""
    earlier = tmp_path / "earlier.h5"
    with RunWriter(earlier, note="complete run") as run:
        run.add_record("a", _record(500, 7))
    before = earlier.read_bytes()
    target = tmp_path / "killed.h5"
    script = textwrap.dedent(f"""
        import os, numpy as np, h5py
        from afm_lab.instruments.base import Record
        from afm_lab.runfile import RunWriter
        run = RunWriter({str(target)!r}, note="will be killed")
        for i in range(2):
            run.add_record(f"r{{i}}", Record(volts=np.full(200_000, float(i)), sample_rate_hz=25e6))
        grp = run._file["records"]
        ds = grp.create_dataset("r2", shape=(200_000,), dtype=float)
        ds[:100_000] = 2.0   # half-written, never flushed
        os._exit(9)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=str(Path(__file__).resolve().parents[1]))
    assert proc.returncode == 9
    assert not target.exists()
    assert earlier.read_bytes() == before
    assert open_run(earlier).record("a").n_samples == 500
    parts = [p for p in tmp_path.iterdir() if p.name.startswith(".killed.h5.") and p.is_file()]
    assert len(parts) == 1
    assert journal_path(parts[0]).is_dir()  # the crash journal beside it
    survivor = open_run(parts[0])
    assert not survivor.complete
    assert np.array_equal(survivor.record("r0").volts, np.zeros(200_000))
    assert np.array_equal(survivor.record("r1").volts, np.ones(200_000))
    assert "r2" not in survivor.records  # half-written: never offered as data
    saved = recover_run(parts[0], tmp_path / "recovered.h5")
    rec = open_run(saved)
    assert rec.interrupted and not rec.complete
    assert rec.run_id == survivor.run_id and list(rec.records) == ["r0", "r1"]
    assert rec.results["recovered_from"]["path"] == str(parts[0])


def test_duplicate_and_bad_names_rejected(tmp_path):
    with RunWriter(tmp_path / "r.h5") as run:
        run.add_record("a", _record(10))
        with pytest.raises(InputError):
            run.add_record("a", _record(10))
        with pytest.raises(InputError):
            run.add_record("x/y", _record(10))
        with pytest.raises(InputError):
            run.add_table("t", {"a": np.arange(3), "b": np.arange(4)})
        with pytest.raises(InputError):
            run.set_settings({"bad": object()})
    with pytest.raises(InputError):
        run.add_record("late", _record(10))


def test_open_run_rejects_non_run_files(tmp_path):
    with pytest.raises(InputError, match="existing file"):
        open_run(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(InputError, match="HDF5"):
        open_run(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(InputError, match="format"):
        open_run(tmp_path / "other.h5")


def test_text_export_one_value_per_line_round_trips(tmp_path):
    rec = Record(volts=np.round(np.random.default_rng(3).normal(size=1000), 6) * 1e-3, sample_rate_hz=25e6)
    out = export_text(rec, tmp_path / "x15.txt")
    lines = out.read_text().splitlines()
    assert len(lines) == 1000 and all(len(line.split()) == 1 for line in lines)
    back = read_text_record(out, 25e6)
    assert np.array_equal(back.volts, rec.volts)
    assert back.sample_rate_hz == 25e6
    (tmp_path / "bad.txt").write_text("0.1\nabc\n")
    with pytest.raises(InputError):
        read_text_record(tmp_path / "bad.txt", 25e6)
    (tmp_path / "empty.txt").write_text("")
    with pytest.raises(InputError):
        read_text_record(tmp_path / "empty.txt", 25e6)


def test_dataclass_and_numpy_settings_are_stored_as_plain_values(tmp_path):
    from afm_lab.config.limits import SCOPE_5122

    with RunWriter(tmp_path / "r.h5", settings={"digitizer_limits": SCOPE_5122, "n": np.int64(3),
                                                "v": np.array([1.5, 2.5]), "p": tmp_path}):
        pass
    s = open_run(tmp_path / "r.h5").settings
    assert s["digitizer_limits"]["max_record_samples"] == SCOPE_5122.max_record_samples
    assert s["digitizer_limits"]["vertical_ranges_vpp"] == list(SCOPE_5122.vertical_ranges_vpp)
    assert s["n"] == 3 and s["v"] == [1.5, 2.5] and s["p"] == str(tmp_path)


def test_abort_can_keep_the_partial_file_for_inspection(tmp_path):
    run = RunWriter(tmp_path / "r.h5", keep_partial_on_abort=True)
    run.add_record("a", _record(10))
    run.abort()
    assert not (tmp_path / "r.h5").exists()
    assert open_run(run.tmp_path).record("a").n_samples == 10 and not open_run(run.tmp_path).complete
    run.abort()  # idempotent
    with RunWriter(tmp_path / "s.h5") as run2:
        run2.add_record("a", _record(10))
    assert run2.close is not None and not run2.is_open


from hypothesis import HealthCheck, given, settings as hsettings, strategies as st  # noqa: E402

_json_leaf = st.none() | st.booleans() | st.integers(-2**63, 2**63 - 1) | st.floats(allow_nan=False) | st.text(max_size=20)
_json_tree = st.recursive(_json_leaf, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                          max_leaves=25)


@hsettings(max_examples=40, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(snapshot=st.dictionaries(st.text(max_size=8), _json_tree, max_size=5))
def test_any_json_settings_round_trip_exactly(tmp_path, snapshot):
    import uuid as _uuid

    path = tmp_path / f"{_uuid.uuid4().hex}.h5"
    with RunWriter(path, settings=snapshot):
        pass
    back = open_run(path).settings
    assert back == snapshot
    assert json.dumps(back) == json.dumps(snapshot)  # same key order, same float text


def test_half_written_record_is_listed_not_loaded(tmp_path):
    run = RunWriter(tmp_path / "r.h5")
    run.add_record("ok", _record(10))
    run._file["records"].create_dataset("half", data=np.zeros(5))  # as if killed before its attributes
    run._file.flush()
    data = open_run(run.tmp_path)
    assert list(data.records) == ["ok"] and data.incomplete_records == ["half"]
    assert data.summary()["incomplete_records"] == ["half"]
    run.abort()
