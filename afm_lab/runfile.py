"""HDF5 run files: one file per run, written atomically; and the thesis's text export.

Layout of a run file (all names are plain HDF5, readable from MATLAB ``h5read``)::

    /                    attrs: format, run_id (uuid4), software_version, created_utc,
                                finished_utc, note, settings_json, complete (bool)
    /records/<name>      float dataset of volts; attrs: units="V", sample_rate_hz, dt_s,
                         t0_s, vertical_range_vpp, channel, time_units="s", meta_json
    /tables/<name>/<col> one 1-D dataset per column; attrs: units; group attrs: columns_json
    /results             attrs: one JSON string per named result dict

Conventions for writers (``afm-lab analyze record`` reads them): put the drive frequency
in the record meta as ``freq_hz`` (or the settings as ``drive.freq_hz``) and a Z step size
as ``z_step_nm``; settings sections are named ``drive``, ``generator``, ``digitizer``,
``zloop`` and ``plant``.

Crash safety. A ``RunWriter`` writes to a hidden temporary file in the destination
directory (``.<name>.<uuid>.part``) and only gives it the final name in ``finalize``;
the final name is claimed with ``os.link`` (fails if the name exists, so an existing file
is never replaced) and the temporary name is then removed. A crash at any point leaves
no file under the final name. After every record/table/result the file is flushed
(``H5Fflush``), so a killed process leaves a ``.part`` file whose earlier items are
readable with ``open_run`` (the tests kill a writer mid-record and read it back). A
record that fails while being written (exception) is deleted again before the error
propagates, so the run can continue. Copy-on-finalize was rejected: it doubles the I/O
for 32 MB records and gains nothing over flush-per-item for the failure modes above.

Settings are stored as one JSON string (``settings_json``), so any JSON-able nested dict
round-trips exactly (floats are written with ``repr`` precision; tuples come back as
lists, NaN/inf are kept). Dataclass instances, numpy values, paths and enums inside the
snapshot are converted on the way in (a dataclass becomes a dict of its fields).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import json
import math
import os
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

import afm_lab
from afm_lab.errors import InputError
from afm_lab.instruments.base import Record

FORMAT_NAME = "afm_lab.run/1"
_RECORDS = "records"
_TABLES = "tables"
_RESULTS = "results"


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")


def json_default(obj: Any) -> Any:
    """``json.dumps(default=...)`` for afm_lab data: make numpy scalars/arrays, dataclass
    instances (e.g. ``CantileverModel``, the limit dataclasses), paths and enums JSON-able;
    anything else must already be (TypeError)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-able")


_json_default = json_default


def _to_json(value: Any, field_name: str) -> str:
    try:
        return json.dumps(value, default=_json_default, allow_nan=True, sort_keys=False)
    except (TypeError, ValueError) as exc:
        raise InputError(field_name, type(value).__name__, "a JSON-able value (dict/list/str/number/bool/None)", str(exc)) from None


def _check_name(name: str, field_name: str) -> str:
    if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
        raise InputError(field_name, name, "a non-empty name without '/'")
    return name


def _refuse_existing(path: Path, field_name: str = "path") -> None:
    if path.exists():
        raise InputError(field_name, str(path), "a file name that does not exist yet", "refusing to overwrite")


class RunWriter:
    """Write one run file. Use as a context manager::

        with RunWriter("runs/step_001.h5", note="B=0, 5 nm step", settings=snapshot) as run:
            run.add_record("photodiode", record, meta={"z_step_nm": 5.0})
            run.add_table("amplitude_vs_freq", {"freq_hz": f, "amplitude_v": a},
                          units={"freq_hz": "Hz", "amplitude_v": "V"})
            run.add_result("step", {"change_v": 0.021})
        # leaving the block normally finalizes (renames) the file; an exception aborts it
        # (the temporary file is deleted, nothing appears under the final name).

    ``path`` must not exist (InputError otherwise); its directory is created if needed.
    Not thread-safe: call it from one thread (workers hand records to that thread).
    """

    def __init__(self, path: str | os.PathLike, note: str = "", settings: Mapping | None = None,
                 run_id: str | None = None, keep_partial_on_abort: bool = False) -> None:
        self.path = Path(path)
        _refuse_existing(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.run_id = run_id or str(uuid.uuid4())
        self.tmp_path = self.path.parent / f".{self.path.name}.{self.run_id[:8]}.part"
        self.keep_partial_on_abort = keep_partial_on_abort
        self._file: h5py.File | None = h5py.File(self.tmp_path, "w-")
        self._closed = False
        f = self._file
        f.attrs["format"] = FORMAT_NAME
        f.attrs["run_id"] = self.run_id
        f.attrs["software_version"] = afm_lab.__version__
        f.attrs["created_utc"] = _utc_now()
        f.attrs["finished_utc"] = ""
        f.attrs["note"] = str(note)
        f.attrs["complete"] = False
        f.attrs["settings_json"] = _to_json(dict(settings or {}), "settings")
        f.create_group(_RECORDS)
        f.create_group(_TABLES)
        f.create_group(_RESULTS)
        f.flush()

    # -- context manager --
    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.finalize()
        else:
            self.abort()

    @property
    def is_open(self) -> bool:
        return not self._closed

    def _f(self) -> h5py.File:
        if self._closed or self._file is None:
            raise InputError("run", str(self.path), "an open run", "the run was already finalized or aborted")
        return self._file

    # -- content --
    def set_note(self, note: str) -> None:
        """Replace the operator's note."""
        f = self._f()
        f.attrs["note"] = str(note)
        f.flush()

    def set_settings(self, settings: Mapping) -> None:
        """Replace the settings snapshot (any JSON-able nested dict, stored exactly)."""
        f = self._f()
        f.attrs["settings_json"] = _to_json(dict(settings), "settings")
        f.flush()

    def update_settings(self, **sections: Any) -> None:
        """Set top-level sections of the snapshot (``drive=..., zloop=...``), keeping others."""
        f = self._f()
        current = json.loads(f.attrs["settings_json"])
        current.update(sections)
        f.attrs["settings_json"] = _to_json(current, "settings")
        f.flush()

    def add_record(self, name: str, record: Record, meta: Mapping | None = None) -> None:
        """Store a digitizer record as ``/records/<name>`` (volts, units and time base).

        ``meta`` is merged over ``record.meta`` and stored as JSON. Raises InputError for a
        duplicate name or non-1-D data. If writing fails, the partial dataset is removed
        and the error propagates; earlier records are untouched.
        """
        f = self._f()
        _check_name(name, "record name")
        grp = f[_RECORDS]
        if name in grp:
            raise InputError("record name", name, "a name not used yet in this run")
        volts = np.asarray(record.volts)
        if volts.ndim != 1:
            raise InputError("record.volts", volts.shape, "a 1-D array")
        if not (record.sample_rate_hz > 0 and math.isfinite(record.sample_rate_hz)):
            raise InputError("record.sample_rate_hz", record.sample_rate_hz, "> 0")
        all_meta = dict(record.meta or {})
        all_meta.update(meta or {})
        meta_json = _to_json(all_meta, "record meta")
        try:
            ds = grp.create_dataset(name, data=volts)
            ds.attrs["units"] = "V"
            ds.attrs["time_units"] = "s"
            ds.attrs["sample_rate_hz"] = float(record.sample_rate_hz)
            ds.attrs["dt_s"] = 1.0 / float(record.sample_rate_hz)
            ds.attrs["t0_s"] = float(record.t0_s)
            ds.attrs["vertical_range_vpp"] = float(record.vertical_range_vpp)
            ds.attrs["channel"] = str(record.channel)
            ds.attrs["meta_json"] = meta_json
            ds.attrs["written_utc"] = _utc_now()
        except BaseException:
            if name in grp:
                del grp[name]
            raise
        f.flush()

    def add_table(self, name: str, columns: Mapping[str, Any] | np.ndarray,
                  units: Mapping[str, str] | None = None) -> None:
        """Store a table of equal-length 1-D columns as ``/tables/<name>``.

        ``columns``: a dict name -> 1-D array, or a structured numpy array. ``units`` maps
        column names to unit strings ("" when missing).
        """
        f = self._f()
        _check_name(name, "table name")
        if isinstance(columns, np.ndarray):
            if columns.dtype.names is None:
                raise InputError("columns", columns.dtype, "a dict of columns or a structured array")
            columns = {c: columns[c] for c in columns.dtype.names}
        cols = {str(k): np.asarray(v) for k, v in columns.items()}
        if not cols:
            raise InputError("columns", 0, "at least one column")
        lengths = {c: v.shape for c, v in cols.items()}
        if any(v.ndim != 1 for v in cols.values()) or len({v.shape[0] for v in cols.values()}) != 1:
            raise InputError("columns", lengths, "1-D columns of equal length")
        grp_all = f[_TABLES]
        if name in grp_all:
            raise InputError("table name", name, "a name not used yet in this run")
        units = dict(units or {})
        try:
            grp = grp_all.create_group(name)
            grp.attrs["columns_json"] = json.dumps(list(cols))
            for c, v in cols.items():
                _check_name(c, "column name")
                if v.dtype.kind == "U":
                    v = v.astype(h5py.string_dtype())
                ds = grp.create_dataset(c, data=v)
                ds.attrs["units"] = str(units.get(c, ""))
        except BaseException:
            if name in grp_all:
                del grp_all[name]
            raise
        f.flush()

    def add_result(self, name: str, result: Mapping) -> None:
        """Store a small JSON-able result dict under ``/results`` (replaces the same name)."""
        f = self._f()
        _check_name(name, "result name")
        f[_RESULTS].attrs[name] = _to_json(dict(result), "result")
        f.flush()

    # -- ending --
    def finalize(self) -> Path:
        """Mark the run complete, close it and give it its final name; returns the path.

        Raises InputError if the final name appeared meanwhile (the run then stays at
        ``tmp_path``, nothing is overwritten).
        """
        f = self._f()
        f.attrs["finished_utc"] = _utc_now()
        f.attrs["complete"] = True
        f.close()
        self._file = None
        self._closed = True
        try:
            os.link(self.tmp_path, self.path)  # atomic, and refuses an existing name
        except FileExistsError:
            raise InputError("path", str(self.path), "a file name that does not exist yet",
                             f"refusing to overwrite; the run is kept as {self.tmp_path}") from None
        except OSError:
            # Filesystems without hard links: check, then rename (small race accepted).
            _refuse_existing(self.path)
            os.replace(self.tmp_path, self.path)
            return self.path
        os.unlink(self.tmp_path)
        return self.path

    close = finalize

    def abort(self) -> None:
        """Close without finalizing: the temporary file is deleted (or kept when
        ``keep_partial_on_abort``); nothing appears under the final name."""
        if self._closed:
            return
        try:
            if self._file is not None:
                self._file.close()
        finally:
            self._file = None
            self._closed = True
            if not self.keep_partial_on_abort:
                try:
                    os.unlink(self.tmp_path)
                except FileNotFoundError:
                    pass


@dataclass
class RunData:
    """Everything a run file holds, loaded into memory (see ``open_run``)."""

    path: Path
    run_id: str
    software_version: str
    created_utc: str
    finished_utc: str
    note: str
    complete: bool
    settings: dict
    records: dict[str, Record] = field(default_factory=dict)
    tables: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    table_units: dict[str, dict[str, str]] = field(default_factory=dict)
    results: dict[str, dict] = field(default_factory=dict)
    #: Records whose write never finished (only in ``.part`` files left by a crash).
    incomplete_records: list[str] = field(default_factory=list)

    def record(self, name: str | None = None) -> Record:
        """The named record (or the only/first one when ``name`` is None)."""
        if not self.records:
            raise InputError("record", name, "a run with at least one record", str(self.path))
        if name is None:
            return next(iter(self.records.values()))
        if name not in self.records:
            raise InputError("record", name, f"one of {sorted(self.records)}")
        return self.records[name]

    def summary(self) -> dict:
        """What the run holds, JSON-able (used by ``afm-lab runs show``)."""
        return {
            "path": str(self.path),
            "run_id": self.run_id,
            "software_version": self.software_version,
            "created_utc": self.created_utc,
            "finished_utc": self.finished_utc,
            "complete": self.complete,
            "note": self.note,
            "settings_sections": sorted(self.settings),
            "records": [
                {"name": n, "n_samples": r.n_samples, "sample_rate_hz": r.sample_rate_hz,
                 "duration_s": r.n_samples / r.sample_rate_hz, "t0_s": r.t0_s,
                 "vertical_range_vpp": r.vertical_range_vpp, "channel": r.channel,
                 "units": "V"}
                for n, r in self.records.items()
            ],
            "tables": [
                {"name": n, "columns": list(cols), "n_rows": int(next(iter(cols.values())).shape[0]) if cols else 0}
                for n, cols in self.tables.items()
            ],
            "results": sorted(self.results),
            "incomplete_records": list(self.incomplete_records),
        }


def _attr_str(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def open_run(path: str | os.PathLike) -> RunData:
    """Read a run file (or a ``.part`` file left by a crash) into a ``RunData``.

    Raises InputError (one line) when the file is missing, not HDF5 or not a run file.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError("run file", str(p), "an existing file")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise InputError("run file", str(p), "an HDF5 run file", str(exc).splitlines()[0]) from None
    try:
        with f:
            return _read_run(f, p)
    except InputError:
        raise
    except (KeyError, OSError, ValueError, TypeError) as exc:  # damaged or foreign layout
        raise InputError("run file", str(p), "a readable afm_lab run file",
                         (str(exc).splitlines() or [type(exc).__name__])[0]) from None


def _read_run(f: h5py.File, p: Path) -> RunData:
    if _attr_str(f.attrs.get("format", "")) != FORMAT_NAME:
        raise InputError("run file", str(p), f"an HDF5 file with format={FORMAT_NAME!r}")
    data = RunData(
        path=p,
        run_id=_attr_str(f.attrs["run_id"]),
        software_version=_attr_str(f.attrs["software_version"]),
        created_utc=_attr_str(f.attrs["created_utc"]),
        finished_utc=_attr_str(f.attrs.get("finished_utc", "")),
        note=_attr_str(f.attrs.get("note", "")),
        complete=bool(f.attrs.get("complete", False)),
        settings=json.loads(_attr_str(f.attrs["settings_json"])),
    )
    for name, ds in f[_RECORDS].items():
        a = ds.attrs
        if "written_utc" not in a:  # the last attribute add_record writes
            data.incomplete_records.append(name)
            continue
        data.records[name] = Record(
            volts=ds[()], sample_rate_hz=float(a["sample_rate_hz"]), t0_s=float(a["t0_s"]),
            vertical_range_vpp=float(a["vertical_range_vpp"]), channel=_attr_str(a["channel"]),
            meta=json.loads(_attr_str(a["meta_json"])),
        )
    for name, grp in f[_TABLES].items():
        order = json.loads(_attr_str(grp.attrs["columns_json"]))
        cols, units = {}, {}
        for c in order:
            ds = grp[c]
            v = ds[()]
            if h5py.check_string_dtype(ds.dtype) is not None:
                v = np.array([s.decode() if isinstance(s, bytes) else s for s in v])
            cols[c] = v
            units[c] = _attr_str(ds.attrs.get("units", ""))
        data.tables[name] = cols
        data.table_units[name] = units
    for name, text in f[_RESULTS].attrs.items():
        data.results[name] = json.loads(_attr_str(text))
    return data


def recover_run(part_path: str | os.PathLike, path: str | os.PathLike, note: str | None = None) -> Path:
    """Salvage a ``.part`` file left by a crash into a new run file at ``path``.

    Copies the settings, every completely written record, the tables and results; keeps
    the run id; marks the result ``recovered_from`` (with the names of incomplete records
    left out). ``path`` must not exist. Returns the new path.
    """
    src = open_run(part_path)
    with RunWriter(path, note=src.note if note is None else note, settings=src.settings, run_id=src.run_id) as run:
        for name, rec in src.records.items():
            run.add_record(name, rec)
        for name, cols in src.tables.items():
            run.add_table(name, cols, units=src.table_units.get(name))
        for name, res in src.results.items():
            run.add_result(name, res)
        run.add_result("recovered_from", {"path": str(part_path), "created_utc": src.created_utc,
                                          "incomplete_records": src.incomplete_records})
    return Path(path)


def export_text(record: Record, path: str | os.PathLike, fmt: str | None = None) -> Path:
    """Write a record as the thesis's text format: one voltage per line, nothing else.

    By default each value is written as Python's shortest round-trip form (reads back
    bit-exactly; about 5 s for 4 M samples); ``fmt`` (e.g. ``"%.6e"``) trades exactness
    for size. Refuses to overwrite (InputError). Written to a temporary name and renamed,
    like run files.
    """
    p = Path(path)
    _refuse_existing(p)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.parent / f".{p.name}.{uuid.uuid4().hex[:8]}.part"
    volts = np.asarray(record.volts, dtype=float).ravel()
    try:
        with open(tmp, "w", encoding="ascii", newline="\n") as fh:
            for start in range(0, volts.size, 1 << 18):
                chunk = volts[start:start + (1 << 18)]
                lines = map(repr, chunk.tolist()) if fmt is None else (fmt % v for v in chunk.tolist())
                fh.write("\n".join(lines))
                fh.write("\n")
        try:
            os.link(tmp, p)
        except FileExistsError:
            raise InputError("path", str(p), "a file name that does not exist yet", "refusing to overwrite") from None
        except OSError:
            _refuse_existing(p)
            os.replace(tmp, p)
    finally:
        if tmp.exists():
            os.unlink(tmp)
    return p


def read_text_record(path: str | os.PathLike, sample_rate_hz: float) -> Record:
    """Read a one-value-per-line text record (thesis format) as a ``Record``.

    Raises InputError when the file is missing, empty or holds non-numbers.
    """
    p = Path(path)
    if not (sample_rate_hz > 0 and math.isfinite(sample_rate_hz)):
        raise InputError("sample_rate_hz", sample_rate_hz, "> 0")
    if not p.is_file():
        raise InputError("text record", str(p), "an existing file")
    try:
        with warnings.catch_warnings():  # an empty file is reported below, not warned about
            warnings.simplefilter("ignore", UserWarning)
            volts = np.loadtxt(p, dtype=float, ndmin=1)
    except ValueError as exc:
        raise InputError("text record", str(p), "one number per line", str(exc).splitlines()[0]) from None
    if volts.ndim != 1 or volts.size == 0:
        raise InputError("text record", str(p), "a non-empty column of numbers (one value per line)")
    return Record(volts=volts, sample_rate_hz=float(sample_rate_hz), meta={"source": str(p)})
