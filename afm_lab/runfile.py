"""HDF5 run files: one file per run, written atomically; exports (text, CSV, Gwyddion).

Layout of a run file (format ``afm_lab.run/2``; plain HDF5 readable from MATLAB
``h5read``, and NeXus-style so h5web / silx / nexpy plot records, tables and images
without knowing afm_lab)::

    /                        NX_class=NXroot, default=<the entry to show first>
                             attrs: format, run_id (uuid4), software_version, git_commit
                             ("" when unknown), git_dirty (absent when unknown),
                             provenance_json, created_utc, finished_utc, note,
                             settings_json, complete (bool: finished normally),
                             interrupted (bool: salvaged by ``recover_run``; then
                             also recovered_utc, and finished_utc stays "")
    /provenance              NX_class=NXcollection; attrs: python, <package>_version
                             (installed packages only; ``afm_lab.provenance``)
    /settings/<section>      NX_class=NXcollection; one attribute per scalar setting
                             (nested keys joined with "."; short numeric/string lists as
                             arrays); top-level scalars as attributes of /settings
    /records                 NX_class=NXentry, default=<first record>
    /records/<name>          NX_class=NXdata, signal="volts", axes="time"; attrs:
                             sample_rate_hz, dt_s, t0_s, vertical_range_vpp, channel,
                             meta_json, stored_as, written_utc (written last)
    /records/<name>/volts    the samples; units="V". From an integer digitizer: the
                             codes (uint16) with scale_factor, add_offset (V) and
                             resolution_bits, volts = add_offset + code * scale_factor
                             (the CF packing convention); otherwise float64 volts.
    /records/<name>/time     float32 seconds since t0_s of each sample (i * dt_s) with
                             add_offset = t0_s; units="s" (a plotting axis: adjacent samples
                             stay distinct up to 2^24 samples; the exact time base is
                             t0_s + i * dt_s from the group attributes)
    /tables                  NX_class=NXentry
    /tables/<name>           NX_class=NXdata (signal = 2nd numeric column, axes = 1st,
                             auxiliary_signals = the other numeric ones, unless the
                             writer names them); columns_json (column order)
    /tables/<name>/<col>     one 1-D dataset per column; attrs: units
    /images                  NX_class=NXentry
    /images/<name>           NX_class=NXdata, signal="data", axes=["y", "x"]; attrs:
                             x_real, y_real, x_offset, y_offset (xy_units), xy_units,
                             z_units, title
    /images/<name>/data      2-D float64, rows = scan lines (y); units=z_units
    /images/<name>/x, /y     pixel-centre coordinates; units=xy_units
    /results                 NX_class=NXcollection; attrs: one JSON string per result

Large datasets (>= ``COMPRESS_MIN_SAMPLES`` values: time axes, table columns, images)
are chunked and stored with the byte-shuffle + deflate filters (lossless, in every HDF5
build and MATLAB); smaller ones and record samples are contiguous: a noisy signal's
samples barely compress (float64 to ~80 %, 16-bit codes to ~58 %) and deflating a 4 M
record's codes costs ~0.5 s on a path that procedures and the GUI wait on.
``benchmarks/bench_runfile.py`` measures size and time on a 4 M record.

Integer codes. A record is stored as codes only when every sample lies exactly on a
digitizer's code grid: lo = offset_v - range/2, lsb = range / 2^bits (the convention of
``sim.plant.quantize.digitize_v``), with ``bits`` from the record meta
(``resolution_bits``) or else each known digitizer's resolution (``config.limits``) and
``offset_v`` from the meta (default 0). The writer checks that ``lo + code * lsb``
reproduces every float bit for bit, so reading gives back exactly the volts written;
anything else (no grid, NaN, a driver's own scaling) stays float64.

Older files. ``afm_lab.run/1`` files (records as one float dataset ``/records/<name>``
with the time base in its attributes, no NeXus attributes) still read with ``open_run``.

Conventions for writers (``afm-lab analyze record`` reads them): put the drive frequency
in the record meta as ``freq_hz`` (or the settings as ``drive.freq_hz``) and a Z step size
as ``z_step_nm``; settings sections are named ``drive``, ``generator``, ``digitizer``,
``zloop`` and ``plant``.

Crash safety. A ``RunWriter`` writes to a hidden temporary file in the destination
directory (``.<name>.<id8>.part``, id8 from the run id) and only gives it the final name in ``finalize``;
the final name is claimed with ``os.link`` (fails if the name exists, so an existing file
is never replaced) and the temporary name is then removed. A crash at any point leaves
no file under the final name. After every record/table/result the file is flushed
(``H5Fflush``), so a killed process leaves a ``.part`` file whose earlier items are
readable with ``open_run`` (the tests kill a writer mid-record and read it back). A
record that fails while being written (exception) is deleted again before the error
propagates, so the run can continue. Copy-on-finalize was rejected: it doubles the I/O
for 32 MB records and gains nothing over flush-per-item for the failure modes above.

The journal. HDF5 is not crash-safe between flushes (a kill in the middle of a write can
leave a file h5py cannot open), so beside the ``.part`` the writer keeps a hidden folder
``.<name>.<id8>.journal.part/`` (listed by ``afm_lab.files.stale_parts``) holding an
append-only ``journal.jsonl``: one JSON line per item (kind run/settings/note/record/
table/table_rows/image/result, name, attrs, utc and its array payloads), each written
with flush + fsync after its payloads. Payloads of more than ``JOURNAL_INLINE_MAX_VALUES``
values are ``.npy`` files written atomically (``afm_lab.files.save_npy``) before the line;
smaller ones (a table row) sit in the line (floats as their shortest round-trip text, so
exact). A record on a code grid is journalled as its uint16 codes. Every ``add_*``,
``append_rows``, ``set_settings``/``update_settings`` and ``set_note`` writes the HDF5
(then flushes) and then the journal line, and logs ``wrote <kind> <name>`` at DEBUG on
``afm_lab.runfile``: what is logged is in the journal. A torn last line (a kill while it
was written) is ignored when reading. The writer holds an OS lock on the journal while
it lives (``journal_in_use``; dropped on a kill). ``finalize`` removes the journal after
the final name is claimed; ``abort`` removes it unless ``keep_partial_on_abort``. Cost
(``benchmarks/bench_runfile.py``, 4 M samples, a shared 2-core machine): 14-bit codes
x1.1-1.25 (0.21 -> 0.24 s), float64 x1.6-2 (0.19 -> 0.31 s); a one-row append 1.6 -> 2-6
ms (the fsync).

Recovery. ``recover_run(part, path)`` copies what the HDF5 ``.part`` holds when it opens
and adds from the journal every item it lacks (everything, when the HDF5 is damaged or
gone; a table from whichever holds more rows). The new file keeps the run id and
creation time, says ``interrupted`` = True, ``complete`` = False, and carries the result
``recovered_from`` {path, created_utc, items, incomplete, sources}; it is an ordinary
afm_lab.run/2 file for ``open_run`` and plain h5py. ``afm-lab runs recover`` wraps it (one
part, or every stale part of a folder; ``--clean`` deletes stale non-run temporaries).
Exports (``export_text``, ``export_csv``, ``export_gwy``, ``export_gwy_channels``, ``export_gsf``)
use the same temporary-name-then-link path and refuse an existing target.

Settings are stored exactly as one JSON string (``settings_json``), so any JSON-able
nested dict round-trips (floats are written with ``repr`` precision; tuples come back as
lists, NaN/inf are kept); the ``/settings`` attributes are a browsable copy. Dataclass
instances, numpy values, paths and enums inside the snapshot are converted on the way
in (a dataclass becomes a dict of its fields).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import json
import logging
import math
import os
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import h5py
import numpy as np

from afm_lab.config.limits import INPUT_FILES, SCOPE_5122, SCOPE_INFINIIVISION
from afm_lab.errors import AfmLabError, InputError, InputFileError
from afm_lab.files import (PART_SUFFIX, RUN_FILE_HINT, AppendLog, OutputError, check_new_file, claim_final_name,
                           fsync_file, fsync_folder, log_in_use, make_folder, remove_part, save_npy, write_atomic)
from afm_lab.instruments.base import Record
from afm_lab.provenance import provenance

FORMAT_NAME = "afm_lab.run/2"
#: Formats ``open_run`` reads (run/1: records as plain float datasets, no NeXus attributes).
READ_FORMATS = ("afm_lab.run/1", FORMAT_NAME)
_RECORDS = "records"
_TABLES = "tables"
_IMAGES = "images"
_RESULTS = "results"
_SETTINGS = "settings"
_PROVENANCE = "provenance"

#: Datasets with at least this many values are chunked and compressed (smaller ones gain
#: little and pay the chunk index); ``benchmarks/bench_runfile.py`` has the figures.
COMPRESS_MIN_SAMPLES = 1 << 14
#: Values per chunk (2^18 = 0.5 MB of codes, 2 MB of float64; the acquisition's fetch size).
CHUNK_SAMPLES = 1 << 18
#: deflate level: level 1 compresses codes and time axes as well as level 4 (measured),
#: at about half the write time.
DEFLATE_LEVEL = 1
#: Digitizer resolutions tried when a record's meta does not name one, coarsest first.
KNOWN_DIGITIZER_BITS = tuple(sorted({SCOPE_INFINIIVISION.resolution_bits, SCOPE_5122.resolution_bits}))
#: Settings lists up to this length are copied as array attributes under /settings.
SETTINGS_ATTR_MAX_ITEMS = 1024
#: The journal's line file inside ``.<name>.<id8>.journal.part/``.
JOURNAL_LINES = "journal.jsonl"
#: Array payloads up to this many values go into the journal line itself (exact: floats
#: as their shortest round-trip text); larger ones into a ``.npy`` beside it.
JOURNAL_INLINE_MAX_VALUES = 256
#: Chunk length of table columns that grow row by row (``RunWriter.append_rows``).
ROW_CHUNK = 256

log = logging.getLogger("afm_lab.runfile")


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


def _storage_kw(n_values: int, shape: tuple | None = None) -> dict:
    """h5py ``create_dataset`` keywords: chunked + shuffle + deflate for large data."""
    if n_values < COMPRESS_MIN_SAMPLES:
        return {}
    if shape is not None and len(shape) == 2:  # images: chunks of whole rows
        rows = max(1, min(shape[0], CHUNK_SAMPLES // max(shape[1], 1)))
        chunks: tuple = (rows, shape[1])
    else:
        chunks = (min(n_values, CHUNK_SAMPLES),)
    return {"chunks": chunks, "shuffle": True, "compression": "gzip", "compression_opts": DEFLATE_LEVEL}


def code_grid(record: Record) -> tuple[np.ndarray, float, float, int] | None:
    """(codes as uint16, lsb V, lo V, bits) when every sample of ``record`` lies exactly
    on a digitizer code grid (see the module docstring), else None.

    The grid is lo = offset_v - range/2, lsb = range / 2^bits over ``record.vertical_range_vpp``;
    ``bits`` from ``record.meta["resolution_bits"]`` or each of ``KNOWN_DIGITIZER_BITS``.
    Exactness is checked: ``lo + codes * lsb`` equals the volts bit for bit.
    """
    volts = np.asarray(record.volts)
    rng = float(record.vertical_range_vpp or 0.0)
    meta = record.meta or {}
    if volts.dtype != np.float64 or volts.size == 0 or not (rng > 0 and math.isfinite(rng)):
        return None
    offset = meta.get("offset_v", 0.0)
    if isinstance(offset, bool) or not isinstance(offset, (int, float)) or not math.isfinite(offset):
        return None
    bits_meta = meta.get("resolution_bits")
    if isinstance(bits_meta, (int, np.integer)) and not isinstance(bits_meta, bool):
        candidates: tuple = (int(bits_meta),)
    else:
        candidates = KNOWN_DIGITIZER_BITS
    for bits in candidates:
        if not 1 <= bits <= 16:
            continue
        # Same expressions as the digitizer (sim.plant.quantize.digitize_v) and the reader.
        lo = float(offset) - rng / 2
        lsb = rng / 2**bits
        head = volts[:1024]
        if not np.array_equal(lo + np.round((head - lo) / lsb) * lsb, head):
            continue  # cheap rejection before the full pass
        codes_f = np.round((volts - lo) / lsb)
        if codes_f.min() < 0 or codes_f.max() > 2**bits - 1:
            continue
        if np.array_equal(lo + codes_f * lsb, volts):
            return codes_f.astype(np.uint16), lsb, lo, bits
    return None


def _settings_attr_value(value: Any) -> Any:
    """The HDF5 attribute form of one setting, or None to leave it to the JSON copy."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value) if -2**63 <= int(value) < 2**63 else None
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    if isinstance(value, enum.Enum):
        return _settings_attr_value(value.value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (list, tuple, np.ndarray)) and 0 < len(value) <= SETTINGS_ATTR_MAX_ITEMS:
        items = list(value)
        if all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
               for v in items):
            is_float = any(isinstance(v, (float, np.floating)) for v in items)
            return np.asarray(items, dtype=float if is_float else np.int64)
        if all(isinstance(v, str) for v in items):
            return np.asarray(items, dtype=h5py.string_dtype())
    return None


def _flatten(mapping: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            value = json_default(value)
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _write_settings_groups(f: h5py.File, settings: Mapping) -> None:
    """Replace ``/settings`` with one NXcollection per section holding scalar attributes."""
    if _SETTINGS in f:
        del f[_SETTINGS]
    top = f.create_group(_SETTINGS)
    top.attrs["NX_class"] = "NXcollection"
    for section, content in settings.items():
        if dataclasses.is_dataclass(content) and not isinstance(content, type):
            content = json_default(content)
        if isinstance(content, Mapping):
            gname = _safe_h5_name(str(section))
            if gname in top:  # two sections mapping to one HDF5 name ("a/b", "a_b"): JSON only
                continue
            target = top.create_group(gname)
            target.attrs["NX_class"] = "NXcollection"
            items = _flatten(content)
        else:
            target, items = top, {str(section): content}
        for key, value in items.items():
            v = _settings_attr_value(value)
            if v is None:
                continue
            if not key or key == "NX_class" or key in target.attrs:
                continue
            try:
                target.attrs[key] = v
            except Exception:  # noqa: BLE001 - e.g. over the attribute size limit, a name HDF5 refuses
                pass  # settings_json holds it exactly


def _safe_h5_name(name: str) -> str:
    name = name.replace("/", "_").replace("\x00", "_")  # HDF5 ends a name at NUL: "\x00" would be ""
    return name if name not in ("", ".", "..") else f"_{name}"


def _write_provenance(f: h5py.File) -> dict:
    prov = provenance()
    f.attrs["software_version"] = str(prov["software_version"])
    f.attrs["git_commit"] = prov["git_commit"] or ""
    if prov["git_dirty"] is not None:
        f.attrs["git_dirty"] = bool(prov["git_dirty"])
    f.attrs["provenance_json"] = json.dumps(prov)
    grp = f.create_group(_PROVENANCE)
    grp.attrs["NX_class"] = "NXcollection"
    grp.attrs["python"] = prov["python"]
    grp.attrs["python_implementation"] = prov["python_implementation"]
    for name, version in prov["packages"].items():
        if version is not None:
            grp.attrs[f"{name}_version"] = version
    return prov


def _numeric(ds_or_array) -> bool:
    return np.dtype(ds_or_array.dtype).kind in "biuf"


def journal_path(part_path: str | os.PathLike) -> Path:
    """The journal folder beside a run's ``.part`` file (``.<name>.<id8>.journal.part``)."""
    p = Path(part_path)
    stem = p.name[:-len(PART_SUFFIX)] if p.name.endswith(PART_SUFFIX) else p.name
    return p.parent / f"{stem}.journal{PART_SUFFIX}"


def _array_ref(folder: Path, seq: int, index: int, array: np.ndarray) -> dict:
    """Store one array payload: inline (small numbers/text) or as a ``.npy`` file."""
    if array.size <= JOURNAL_INLINE_MAX_VALUES and array.dtype.kind in "biufU":
        return {"dtype": array.dtype.str, "shape": list(array.shape), "values": array.ravel().tolist()}
    if array.dtype.kind == "O":
        array = array.astype(str)
    name = f"{seq:06d}_{index}.npy"
    save_npy(folder / name, array, field="run journal")  # atomic: complete before its line
    return {"npy": name}


def _load_array(folder: Path, ref: Mapping) -> np.ndarray:
    if "npy" in ref:
        return np.load(folder / str(ref["npy"]), allow_pickle=False)
    return np.asarray(ref["values"], dtype=np.dtype(ref["dtype"])).reshape(ref["shape"])


class _Journal:
    """Append-only log of what a ``RunWriter`` stored: one JSON line per item (flushed and
    fsynced), array payloads written (atomically) before their line. Read back by
    ``read_journal``; ``recover_run`` rebuilds a run from it when the HDF5 is damaged."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        try:
            folder.mkdir()
        except OSError as exc:
            raise OutputError("run journal", folder, "a folder that can be created",
                              exc.strerror or type(exc).__name__) from None
        # held (OS lock) while the writer lives: ``journal_in_use``; dropped on a kill
        self._log = AppendLog(folder / JOURNAL_LINES, field="run journal")
        self._seq = 0
        fsync_folder(folder.parent)

    def add(self, kind: str, name: str, attrs: Mapping | None = None,
            arrays: Mapping[str, np.ndarray] | None = None) -> None:
        """Append one item (``kind``: run/record/table/table_rows/image/result/settings/note)."""
        seq = self._seq
        refs = {key: _array_ref(self.folder, seq, i, np.asarray(a)) for i, (key, a) in enumerate((arrays or {}).items())}
        entry = {"seq": seq, "kind": kind, "name": name, "utc": _utc_now(), "attrs": dict(attrs or {}), "arrays": refs}
        self._log.append(json.dumps(entry, default=_json_default, allow_nan=True).encode() + b"\n")
        self._seq += 1
        log.debug("run file %s: wrote %s %s", self.folder.name, kind, name)

    def close(self) -> None:
        self._log.close()

    def remove(self) -> None:
        self.close()
        remove_part(self.folder)


@dataclass
class JournalItem:
    """One journal line read back: ``arrays`` loaded (None when a payload is missing)."""

    seq: int
    kind: str
    name: str
    attrs: dict
    arrays: dict[str, np.ndarray] | None
    utc: str = ""


def read_journal(folder: str | os.PathLike) -> tuple[list[JournalItem], int]:
    """The items of a run journal, in order, and the number of lines that could not be
    used (a torn or garbled line, a payload missing). A torn last line (a kill while it
    was written) is the expected case and is simply left out. Raises InputError when the
    folder holds no journal."""
    lines_path = Path(folder) / JOURNAL_LINES
    try:
        raw = lines_path.read_bytes()
    except OSError:
        raise InputError("run journal", str(folder), f"a folder holding {JOURNAL_LINES}") from None
    items: list[JournalItem] = []
    bad = 0
    pieces = raw.split(b"\n")
    torn = pieces.pop()  # text after the last newline: a line whose write never finished
    bad += bool(torn.strip())
    for line in pieces:
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
            refs = entry.get("arrays") or {}
            try:
                arrays: dict[str, np.ndarray] | None = {k: _load_array(Path(folder), r) for k, r in refs.items()}
            except (OSError, ValueError, KeyError, TypeError):
                arrays = None
                bad += 1
            items.append(JournalItem(int(entry["seq"]), str(entry["kind"]), str(entry["name"]),
                                     dict(entry.get("attrs") or {}), arrays, str(entry.get("utc", ""))))
        except (ValueError, KeyError, TypeError, AttributeError):
            bad += 1
    return items, bad


def _rows_to_columns(rows: Mapping[str, Any] | list) -> dict[str, np.ndarray]:
    """``append_rows`` input as equal-length 1-D columns (InputError otherwise)."""
    if isinstance(rows, (list, tuple)):
        if not rows or not all(isinstance(r, Mapping) for r in rows):
            raise InputError("rows", type(rows).__name__, "a dict of columns or a non-empty list of row dicts")
        names = list(rows[0])
        if any(list(r) != names for r in rows):
            raise InputError("rows", [sorted(r) for r in rows][:3], "rows with the same columns")
        rows = {c: [r[c] for r in rows] for c in names}
    if not isinstance(rows, Mapping) or not rows:
        raise InputError("rows", type(rows).__name__, "a dict of columns with at least one column")
    cols = {str(c): np.atleast_1d(np.asarray(v)) for c, v in rows.items()}
    if any(v.ndim != 1 for v in cols.values()) or len({v.shape[0] for v in cols.values()}) != 1 \
            or next(iter(cols.values())).shape[0] == 0:
        raise InputError("rows", {c: v.shape for c, v in cols.items()}, "1-D columns of one equal, non-zero length")
    return cols


def _h5_column(v: np.ndarray) -> np.ndarray:
    return v.astype(h5py.string_dtype()) if v.dtype.kind == "U" else v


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

    ``journal`` (default on) keeps the crash journal beside the ``.part`` file (see the
    module docstring, "Crash safety"); ``recover_run`` writes without one.
    ``created_utc`` overrides the creation time (a recovered run keeps its own).
    """

    def __init__(self, path: str | os.PathLike, note: str = "", settings: Mapping | None = None,
                 run_id: str | None = None, keep_partial_on_abort: bool = False, journal: bool = True,
                 created_utc: str | None = None) -> None:
        self.path = check_new_file(path, "run file", hint=RUN_FILE_HINT)
        make_folder(self.path.parent, "run file")
        self.run_id = run_id or str(uuid.uuid4())
        token = self.run_id.replace("-", "")[:8]
        self.tmp_path = self.path.parent / f".{self.path.name}.{token}{PART_SUFFIX}"
        while self.tmp_path.exists() or journal_path(self.tmp_path).exists():  # e.g. recovering a run under its name
            token = uuid.uuid4().hex[:8]
            self.tmp_path = self.path.parent / f".{self.path.name}.{token}{PART_SUFFIX}"
        #: The journal folder (None when written without one).
        self.journal_path: Path | None = journal_path(self.tmp_path) if journal else None
        self.keep_partial_on_abort = keep_partial_on_abort
        self._interrupted = False
        self._incomplete = False
        self._journal: _Journal | None = None
        self._growing: dict[str, tuple[list[str], dict[str, str], dict[str, h5py.Dataset]]] = {}
        try:
            self._file: h5py.File | None = h5py.File(self.tmp_path, "w-")
        except OSError as exc:
            raise OutputError("run file", self.path, "a file that can be created",
                              (str(exc).splitlines() or [type(exc).__name__])[0]) from None
        self._closed = False
        f = self._file
        f.attrs["NX_class"] = "NXroot"
        f.attrs["format"] = FORMAT_NAME
        f.attrs["run_id"] = self.run_id
        #: ``afm_lab.provenance.provenance()`` of the writing process (also in the file).
        self.provenance = _write_provenance(f)
        f.attrs["created_utc"] = created_utc or _utc_now()
        f.attrs["finished_utc"] = ""
        f.attrs["note"] = str(note)
        f.attrs["complete"] = False
        f.attrs["interrupted"] = False
        try:
            self._store_settings(dict(settings or {}))
            for name, nx_class in ((_RECORDS, "NXentry"), (_TABLES, "NXentry"), (_IMAGES, "NXentry"),
                                   (_RESULTS, "NXcollection")):
                f.create_group(name).attrs["NX_class"] = nx_class
            f.flush()
            if self.journal_path is not None:
                self._journal = _Journal(self.journal_path)
                self._journal.add("run", self.path.name, {
                    "format": FORMAT_NAME, "run_id": self.run_id, "created_utc": _attr_str(f.attrs["created_utc"]),
                    "note": str(note), "path": str(self.path), "part": self.tmp_path.name,
                    "provenance": self.provenance})
                self._journal.add("settings", "", {"json": _attr_str(f.attrs["settings_json"])})
        except BaseException:
            self.abort()
            raise

    def _log(self, kind: str, name: str, attrs: Mapping | None = None,
             arrays: Mapping[str, np.ndarray] | None = None) -> None:
        if self._journal is not None:
            self._journal.add(kind, name, attrs, arrays)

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
        self._log("note", "", {"note": str(note)})

    def _store_settings(self, settings: dict) -> None:
        f = self._f()
        text = _to_json(settings, "settings")  # raises before anything is changed
        f.attrs["settings_json"] = text
        _write_settings_groups(f, json.loads(text))

    def set_settings(self, settings: Mapping) -> None:
        """Replace the settings snapshot (any JSON-able nested dict, stored exactly)."""
        self._store_settings(dict(settings))
        f = self._f()
        f.flush()
        self._log("settings", "", {"json": _attr_str(f.attrs["settings_json"])})

    def update_settings(self, **sections: Any) -> None:
        """Set top-level sections of the snapshot (``drive=..., zloop=...``), keeping others."""
        f = self._f()
        current = json.loads(f.attrs["settings_json"])
        current.update(sections)
        self._store_settings(current)
        f.flush()
        self._log("settings", "", {"json": _attr_str(f.attrs["settings_json"])})

    def _set_default(self) -> None:
        """NeXus ``default`` chain: the root shows records, else images, else tables."""
        f = self._f()
        for entry in (_RECORDS, _IMAGES, _TABLES):
            grp = f[entry]
            if len(grp):
                f.attrs["default"] = entry
                if "default" not in grp.attrs or grp.attrs["default"] not in grp:
                    grp.attrs["default"] = next(iter(grp))
                return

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
        grid = code_grid(Record(volts, record.sample_rate_hz, record.t0_s, record.vertical_range_vpp,
                                record.channel, all_meta))
        fs = float(record.sample_rate_hz)
        try:
            g = grp.create_group(name)
            g.attrs["NX_class"] = "NXdata"
            g.attrs["signal"] = "volts"
            g.attrs["axes"] = "time"
            kw = _storage_kw(volts.size)
            if grid is not None:
                codes, lsb, lo, bits = grid
                ds = g.create_dataset("volts", data=codes)  # contiguous: see the module docstring
                ds.attrs["scale_factor"] = lsb
                ds.attrs["add_offset"] = lo
                ds.attrs["resolution_bits"] = bits
                stored_as = f"uint16 codes ({bits}-bit)"
            else:
                ds = g.create_dataset("volts", data=volts)
                stored_as = str(volts.dtype)
            # units describe the unpacked values (CF); a viewer that ignores the packing
            # shows the codes, so the label says how to get volts from them.
            ds.attrs["units"] = "V"
            ds.attrs["long_name"] = (f"channel {record.channel} (V)" if grid is None else
                                     f"channel {record.channel}: {grid[3]}-bit codes "
                                     f"(V = add_offset + code * scale_factor)")
            # float32 time since t0 (add_offset = t0_s): adjacent samples stay distinct up to
            # 2^24 samples and it compresses 30x; the exact time base is t0_s/dt_s above.
            t = g.create_dataset("time", data=(np.arange(volts.size) / fs).astype(np.float32), **kw)
            t.attrs["add_offset"] = float(record.t0_s)
            t.attrs["units"] = "s"
            t.attrs["long_name"] = "time (s)"
            g.attrs["sample_rate_hz"] = fs
            g.attrs["dt_s"] = 1.0 / fs
            g.attrs["t0_s"] = float(record.t0_s)
            g.attrs["vertical_range_vpp"] = float(record.vertical_range_vpp)
            g.attrs["channel"] = str(record.channel)
            g.attrs["meta_json"] = meta_json
            g.attrs["stored_as"] = stored_as
            g.attrs["written_utc"] = _utc_now()
        except BaseException:
            if name in grp:
                del grp[name]
            raise
        self._set_default()
        f.flush()
        attrs = {"sample_rate_hz": fs, "t0_s": float(record.t0_s), "vertical_range_vpp": float(record.vertical_range_vpp),
                 "channel": str(record.channel), "meta_json": meta_json}
        if grid is not None:  # the codes: a quarter of the bytes, the volts back bit for bit
            attrs |= {"scale_factor": grid[1], "add_offset": grid[2], "resolution_bits": grid[3]}
            self._log("record", name, attrs, {"volts": grid[0]})
        else:
            self._log("record", name, attrs, {"volts": volts})

    def add_table(self, name: str, columns: Mapping[str, Any] | np.ndarray,
                  units: Mapping[str, str] | None = None, signal: str | None = None,
                  axes: str | None = None) -> None:
        """Store a table of equal-length 1-D columns as ``/tables/<name>``.

        ``columns``: a dict name -> 1-D array, or a structured numpy array. ``units`` maps
        column names to unit strings ("" when missing). ``signal`` / ``axes``: the
        numeric columns a NeXus viewer plots (default: the second numeric column against
        the first).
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
                ds = grp.create_dataset(c, data=v, **_storage_kw(v.size))
                ds.attrs["units"] = str(units.get(c, ""))
            _table_nexus(grp, cols, signal, axes)
        except BaseException:
            if name in grp_all:
                del grp_all[name]
            raise
        self._set_default()
        f.flush()
        self._log("table", name, {"units": {c: str(units.get(c, "")) for c in cols}, "signal": signal, "axes": axes},
                  cols)

    def add_image(self, name: str, data: Any, x_real: float | None = None, y_real: float | None = None,
                  xy_units: str = "m", z_units: str = "", x_offset: float = 0.0, y_offset: float = 0.0,
                  title: str | None = None) -> None:
        """Store a 2-D image (rows = scan lines) as ``/images/<name>``.

        ``x_real`` / ``y_real``: the scan's width and height in ``xy_units`` (default one
        unit per pixel); ``x_offset`` / ``y_offset``: its origin; ``z_units``: the values'
        unit. Raises InputError for a duplicate name, non-2-D or non-finite data or a
        size that is not > 0.
        """
        f = self._f()
        _check_name(name, "image name")
        arr = np.asarray(data)
        if arr.ndim != 2 or min(arr.shape) < 1 or arr.dtype.kind not in "biuf":
            raise InputError("image", getattr(arr, "shape", None), "a numeric 2-D array")
        arr = arr.astype(np.float64)
        ny, nx = arr.shape
        x_real = float(nx if x_real is None else x_real)
        y_real = float(ny if y_real is None else y_real)
        for field_name, v in (("x_real", x_real), ("y_real", y_real)):
            if not (v > 0 and math.isfinite(v)):
                raise InputError(field_name, v, "> 0")
        for field_name, v in (("x_offset", x_offset), ("y_offset", y_offset)):
            if not math.isfinite(v):
                raise InputError(field_name, v, "a finite number")
        grp_all = f[_IMAGES]
        if name in grp_all:
            raise InputError("image name", name, "a name not used yet in this run")
        try:
            g = grp_all.create_group(name)
            g.attrs["NX_class"] = "NXdata"
            g.attrs["signal"] = "data"
            g.attrs["axes"] = np.array(["y", "x"], dtype=h5py.string_dtype())
            ds = g.create_dataset("data", data=arr, **_storage_kw(arr.size, arr.shape))
            ds.attrs["units"] = str(z_units)
            x = g.create_dataset("x", data=float(x_offset) + (np.arange(nx) + 0.5) * (x_real / nx))
            y = g.create_dataset("y", data=float(y_offset) + (np.arange(ny) + 0.5) * (y_real / ny))
            x.attrs["units"] = y.attrs["units"] = str(xy_units)
            attrs: tuple[tuple[str, float | str], ...] = (
                ("x_real", x_real), ("y_real", y_real), ("x_offset", float(x_offset)),
                ("y_offset", float(y_offset)), ("xy_units", str(xy_units)), ("z_units", str(z_units)),
                ("title", str(title if title is not None else name)))
            for key, attr_value in attrs:
                g.attrs[key] = attr_value
        except BaseException:
            if name in grp_all:
                del grp_all[name]
            raise
        self._set_default()
        f.flush()
        self._log("image", name, dict(attrs), {"data": arr})

    def add_result(self, name: str, result: Mapping) -> None:
        """Store a small JSON-able result dict under ``/results`` (replaces the same name)."""
        f = self._f()
        _check_name(name, "result name")
        if name == "NX_class":
            raise InputError("result name", name, "a name other than NX_class (the group's NeXus class)")
        text = _to_json(dict(result), "result")
        f[_RESULTS].attrs[name] = text
        f.flush()
        self._log("result", name, {"json": text})

    def append_rows(self, table: str, rows: Mapping[str, Any] | list, units: Mapping[str, str] | None = None,
                    signal: str | None = None, axes: str | None = None) -> int:
        """Append rows to ``/tables/<table>`` (created on the first call), for tables that
        grow point by point while a procedure runs; returns the table's row count.

        ``rows``: a dict column -> value (one row) or column -> 1-D values (several rows),
        or a list of such one-row dicts. The first call fixes the columns, their order and
        ``units`` / ``signal`` / ``axes``; later calls must give the same columns
        (InputError otherwise). The HDF5 columns are resizable; the journal gets only the
        new rows.
        """
        f = self._f()
        _check_name(table, "table name")
        cols = _rows_to_columns(rows)
        grp_all = f[_TABLES]
        if table not in grp_all:
            units = dict(units or {})
            try:
                grp = grp_all.create_group(table)
                grp.attrs["columns_json"] = json.dumps(list(cols))
                handles = {}
                for c, v in cols.items():
                    _check_name(c, "column name")
                    ds = handles[c] = grp.create_dataset(c, data=_h5_column(v), maxshape=(None,), chunks=(ROW_CHUNK,))
                    ds.attrs["units"] = str(units.get(c, ""))
                _table_nexus(grp, cols, signal, axes)
            except BaseException:
                if table in grp_all:
                    del grp_all[table]
                raise
            # order, units and dataset handles, so that each later append is only a resize + write
            self._growing[table] = (list(cols), {c: str(units.get(c, "")) for c in cols}, handles)
            n_total = len(next(iter(cols.values())))
            self._set_default()
        else:
            if table not in self._growing:
                self._growing[table] = self._make_growable(grp_all[table])
            order, col_units, handles = self._growing[table]
            if sorted(order) != sorted(cols):
                raise InputError("row columns", sorted(cols), f"the columns of table {table}: {order}")
            n_old = int(handles[order[0]].shape[0])
            k = len(next(iter(cols.values())))
            done: list[str] = []
            try:
                for c in order:
                    ds = handles[c]
                    ds.resize((n_old + k,))
                    done.append(c)
                    ds[n_old:] = _h5_column(cols[c])
            except BaseException:
                for c in done:  # every column keeps the same length
                    handles[c].resize((n_old,))
                raise
            n_total = n_old + k
            cols = {c: cols[c] for c in order}
            units = col_units
        f.flush()
        self._log("table_rows", table, {"units": {c: str((units or {}).get(c, "")) for c in cols},
                                        "signal": signal, "axes": axes}, cols)
        return n_total

    @staticmethod
    def _make_growable(grp: h5py.Group) -> tuple[list[str], dict[str, str], dict[str, h5py.Dataset]]:
        """Order, units and resizable dataset handles of an existing table (columns
        written whole by ``add_table`` are rewritten as resizable ones)."""
        order = json.loads(_attr_str(grp.attrs["columns_json"]))
        handles = {}
        for c in order:
            ds = grp[c]
            if ds.maxshape[0] is not None:
                old, attrs = ds[()], dict(ds.attrs)
                del grp[c]
                ds = grp.create_dataset(c, data=old, maxshape=(None,), chunks=(ROW_CHUNK,))
                ds.attrs.update(attrs)
            handles[c] = ds
        return order, {c: _attr_str(handles[c].attrs.get("units", "")) for c in order}, handles

    def result_names(self) -> list[str]:
        """Names of the results stored so far."""
        return [n for n in self._f()[_RESULTS].attrs if n != "NX_class"]

    def mark_interrupted(self) -> None:
        """Mark the run as salvaged from an interrupted one: ``finalize`` then leaves
        ``complete`` False and ``finished_utc`` empty and sets ``interrupted`` True
        (``recover_run`` uses it)."""
        f = self._f()
        self._interrupted = True
        f.attrs["interrupted"] = True
        f.flush()

    def mark_incomplete(self) -> None:
        """Mark the run as stopped before its end (a cancelled or interrupted scan):
        ``finalize`` then leaves ``complete`` False and sets ``interrupted`` True, with
        ``finished_utc`` the time it stopped."""
        f = self._f()
        self._incomplete = True
        f.attrs["interrupted"] = True
        f.flush()

    # -- ending --
    def finalize(self) -> Path:
        """Mark the run complete, close it and give it its final name; returns the path.

        Raises InputError if the final name appeared meanwhile (the run then stays at
        ``tmp_path``, nothing is overwritten).
        """
        f = self._f()
        if self._interrupted:
            f.attrs["recovered_utc"] = _utc_now()
        else:
            f.attrs["finished_utc"] = _utc_now()
        f.attrs["complete"] = not (self._interrupted or self._incomplete)
        f.close()
        self._file = None
        self._closed = True
        fsync_file(self.tmp_path)
        claim_final_name(self.tmp_path, self.path, "run file")  # on failure the journal stays too
        if self._journal is not None:
            self._journal.remove()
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
            if self._journal is not None:
                self._journal.close()
            if not self.keep_partial_on_abort:
                try:
                    os.unlink(self.tmp_path)
                except FileNotFoundError:
                    pass
                if self._journal is not None:
                    self._journal.remove()


@dataclass
class RunImage:
    """One image of a run file: ``data`` (rows = scan lines, y) and its geometry."""

    data: np.ndarray
    x_real: float
    y_real: float
    xy_units: str = "m"
    z_units: str = ""
    x_offset: float = 0.0
    y_offset: float = 0.0
    title: str = ""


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
    images: dict[str, RunImage] = field(default_factory=dict)
    #: ``afm_lab.provenance.provenance()`` of the writer ({} for afm_lab.run/1 files).
    provenance: dict = field(default_factory=dict)
    format: str = FORMAT_NAME
    #: How each record is stored ("uint16 codes (14-bit)", "float64").
    record_storage: dict[str, str] = field(default_factory=dict)
    #: True for a run salvaged by ``recover_run`` from one that was interrupted.
    interrupted: bool = False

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
            "interrupted": self.interrupted,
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
            "images": [
                {"name": n, "shape": list(im.data.shape), "x_real": im.x_real, "y_real": im.y_real,
                 "xy_units": im.xy_units, "z_units": im.z_units}
                for n, im in self.images.items()
            ],
            "format": self.format,
            "provenance": self.provenance,
            "record_storage": dict(self.record_storage),
        }


def _table_nexus(grp: h5py.Group, cols: Mapping[str, np.ndarray], signal: str | None, axes: str | None) -> None:
    numeric = [c for c, v in cols.items() if _numeric(v)]
    for field_name, col in (("signal", signal), ("axes", axes)):
        if col is not None and col not in numeric:
            raise InputError(field_name, col, f"a numeric column, one of {numeric}")
    if not numeric:
        grp.attrs["NX_class"] = "NXcollection"
        return
    if axes is None and len(numeric) >= 2 and numeric[0] != signal:
        axes = numeric[0]
    if signal is None:
        signal = next((c for c in numeric if c != axes), numeric[0])
    grp.attrs["NX_class"] = "NXdata"
    grp.attrs["signal"] = signal
    if axes is not None and axes != signal:
        grp.attrs["axes"] = axes
    aux = [c for c in numeric if c not in (signal, axes)]
    if aux:
        grp.attrs["auxiliary_signals"] = np.array(aux, dtype=h5py.string_dtype())


def _attr_str(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


#: What ``open_run`` expects (the "needs ..." of its one-line errors).
RUN_FILE_EXPECTED = "an existing file holding an afm_lab run (HDF5)"


def open_run(path: str | os.PathLike, field: str = "run file") -> RunData:
    """Read a run file (or a ``.part`` file left by a crash) into a ``RunData``.

    ``field`` names the option the path came from. Raises InputFileError (one line
    naming ``field``, the path, what was expected and what was found) when the file is
    missing, a folder, not HDF5, not a run file or damaged: a group that is a dataset,
    records of strings, a sample rate that is not a finite number > 0, a dataset larger
    than ``INPUT_FILES.max_dataset_values``.
    """
    p = InputFileError.check_path(path, field, RUN_FILE_EXPECTED)
    try:
        f = h5py.File(p, "r")
    except (OSError, ValueError) as exc:
        raise InputFileError.from_error(field, p, "an afm_lab run file (HDF5)", exc) from None
    try:
        with f:
            return _read_run(f, p)
    except InputFileError:
        raise
    except InputError as exc:  # a check of the contents (_BadRun): name the HDF5 path that is wrong
        found = f"found {exc.value!r}" if isinstance(exc.value, (int, float)) else f"found {exc.value}"
        raise InputFileError(field, p, f"{exc.field}: {exc.limit}", f"{found}; {exc.detail}" if exc.detail else found) \
            from None
    except (KeyError, OSError, ValueError, TypeError, AttributeError, IndexError, RuntimeError,
            UnicodeDecodeError) as exc:  # damaged or foreign layout
        raise InputFileError.from_error(field, p, "a readable afm_lab run file", exc) from None


class _BadRun(InputError):
    """Something in a run file is not what the format says (``open_run`` names the file)."""


def _group(f: h5py.File, name: str, required: bool = True) -> h5py.Group | None:
    obj = f.get(name)
    if obj is None and not required:
        return None
    if not isinstance(obj, h5py.Group):
        raise _BadRun(f"/{name}", "nothing" if obj is None else "a dataset", "a group")
    return obj


def _values(ds: h5py.Dataset, where: str, ndim: int) -> np.ndarray:
    """The numeric array of ``ds`` (``ndim`` dimensions), refused before reading when it
    is strings/objects or larger than ``INPUT_FILES.max_dataset_values``."""
    if not isinstance(ds, h5py.Dataset):
        raise _BadRun(where, "a group", "a dataset")
    if ds.dtype.kind not in "biuf":
        raise _BadRun(where, f"values of type {ds.dtype}", "numeric values")
    if ds.ndim != ndim:
        raise _BadRun(where, f"shape {ds.shape}", f"a {ndim}-D dataset")
    if ds.size > INPUT_FILES.max_dataset_values:
        raise _BadRun(where, f"shape {ds.shape}", f"at most {INPUT_FILES.max_dataset_values} values")
    return ds[()]


def _record_of(where: str, volts: np.ndarray, a) -> Record:
    fs = float(a["sample_rate_hz"])
    if not (math.isfinite(fs) and fs > 0):
        raise _BadRun(f"{where} sample_rate_hz", fs, "a finite sample rate > 0 Hz")
    t0 = float(a["t0_s"])
    if not math.isfinite(t0):
        raise _BadRun(f"{where} t0_s", t0, "a finite start time, s")
    meta = json.loads(_attr_str(a["meta_json"]))
    if not isinstance(meta, dict):
        raise _BadRun(f"{where} meta_json", type(meta).__name__, "a JSON object")
    return Record(volts=volts, sample_rate_hz=fs, t0_s=t0, vertical_range_vpp=float(a["vertical_range_vpp"]),
                  channel=_attr_str(a["channel"]), meta=meta)


def _read_record_v1(ds: h5py.Dataset) -> Record:
    return _record_of(ds.name, _values(ds, ds.name, 1), ds.attrs)


def _read_record_v2(g: h5py.Group) -> Record:
    a = g.attrs
    where = f"{g.name}/{_attr_str(a.get('signal', 'volts'))}"
    ds = g[_attr_str(a.get("signal", "volts"))]
    raw = _values(ds, where, 1)
    if "scale_factor" in ds.attrs:  # integer codes: the float view (the writer checked it is exact)
        volts = float(ds.attrs["add_offset"]) + raw.astype(np.float64) * float(ds.attrs["scale_factor"])
    else:
        volts = raw
    return _record_of(g.name, volts, a)


def _read_run(f: h5py.File, p: Path) -> RunData:
    fmt = _attr_str(f.attrs.get("format", ""))
    if fmt not in READ_FORMATS:
        raise _BadRun("format", fmt, f"an HDF5 file with format in {READ_FORMATS}")
    settings = json.loads(_attr_str(f.attrs["settings_json"]))
    if not isinstance(settings, dict):
        raise _BadRun("settings_json", type(settings).__name__, "a JSON object")
    data = RunData(
        path=p,
        run_id=_attr_str(f.attrs["run_id"]),
        software_version=_attr_str(f.attrs["software_version"]),
        created_utc=_attr_str(f.attrs["created_utc"]),
        finished_utc=_attr_str(f.attrs.get("finished_utc", "")),
        note=_attr_str(f.attrs.get("note", "")),
        complete=bool(f.attrs.get("complete", False)),
        interrupted=bool(f.attrs.get("interrupted", False)),
        settings=settings,
        provenance=json.loads(_attr_str(f.attrs["provenance_json"])) if "provenance_json" in f.attrs else {},
        format=fmt,
    )
    records = _group(f, _RECORDS)
    assert records is not None
    for name, obj in records.items():
        if "written_utc" not in obj.attrs:  # the last attribute add_record writes
            data.incomplete_records.append(name)
            continue
        if isinstance(obj, h5py.Dataset):  # afm_lab.run/1
            data.records[name] = _read_record_v1(obj)
            data.record_storage[name] = str(obj.dtype)
        else:
            data.records[name] = _read_record_v2(obj)
            data.record_storage[name] = _attr_str(obj.attrs.get("stored_as", ""))
    images = _group(f, _IMAGES, required=False)
    for name, g in (images.items() if images is not None else ()):
        a = g.attrs
        data.images[name] = RunImage(
            data=_values(g["data"], f"{g.name}/data", 2), x_real=float(a["x_real"]), y_real=float(a["y_real"]),
            xy_units=_attr_str(a.get("xy_units", "")), z_units=_attr_str(a.get("z_units", "")),
            x_offset=float(a.get("x_offset", 0.0)), y_offset=float(a.get("y_offset", 0.0)),
            title=_attr_str(a.get("title", name)))
    tables = _group(f, _TABLES)
    assert tables is not None
    for name, grp in tables.items():
        order = json.loads(_attr_str(grp.attrs["columns_json"]))
        cols, units = {}, {}
        for c in order:
            ds = grp[c]
            if isinstance(ds, h5py.Dataset) and h5py.check_string_dtype(ds.dtype) is not None:
                if ds.ndim != 1 or ds.size > INPUT_FILES.max_dataset_values:
                    raise _BadRun(ds.name, f"shape {ds.shape}", "a 1-D column")
                v = np.array([s.decode() if isinstance(s, bytes) else s for s in ds[()]])
            else:
                v = _values(ds, ds.name, 1)
            cols[c] = v
            units[c] = _attr_str(ds.attrs.get("units", ""))
        data.tables[name] = cols
        data.table_units[name] = units
    results = _group(f, _RESULTS)
    assert results is not None
    for name, text in results.attrs.items():
        if name == "NX_class":
            continue
        data.results[name] = json.loads(_attr_str(text))
    return data


class NothingToRecover(AfmLabError):
    """A ``.part`` (or its journal) holds nothing that can be salvaged (the CLI exits 1)."""


#: The first bytes of every HDF5 file (the superblock signature at offset 0).
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def part_of_journal(journal: str | os.PathLike) -> Path:
    """The run ``.part`` file a journal folder (``.<name>.<id8>.journal.part``) belongs to."""
    j = Path(journal)
    suffix = f".journal{PART_SUFFIX}"
    stem = j.name[:-len(suffix)] if j.name.endswith(suffix) else j.name
    return j.parent / f"{stem}{PART_SUFFIX}"


def final_name_of_part(part_path: str | os.PathLike) -> Path:
    """The final name a run ``.part`` (``.<name>.<id8>.part``) or its journal was written
    for; InputError when the name does not have that form."""
    p = Path(part_path)
    if p.name.endswith(f".journal{PART_SUFFIX}"):
        p = part_of_journal(p)
    parts = p.name.split(".")
    # "", name pieces..., id8, "part"
    if not (p.name.startswith(".") and p.name.endswith(PART_SUFFIX) and len(parts) >= 4 and parts[-2]):
        raise InputError("part", str(part_path), "a hidden .<name>.<id>.part file left by a run writer")
    return p.parent / ".".join(parts[1:-2])


def is_run_part(path: str | os.PathLike) -> bool:
    """True when ``path`` is a run writer's temporary (an HDF5 ``.part`` or a journal, or a
    ``.part`` with a journal beside it), False for other writers' temporaries."""
    p = Path(path)
    if p.is_dir():
        return (p / JOURNAL_LINES).is_file()
    if journal_path(p).is_dir():
        return True
    try:
        with open(p, "rb") as fh:
            return fh.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE
    except OSError:
        return False


def journal_in_use(journal: str | os.PathLike) -> bool:
    """True while a live ``RunWriter`` holds the journal (its OS lock; dropped on a kill)."""
    return log_in_use(Path(journal) / JOURNAL_LINES)


def _journal_state(items: list[JournalItem]) -> dict:
    """What the journal says the run held: header, settings, note, records, tables
    (rows appended in order), images, results, and the items that cannot be used."""
    st: dict[str, Any] = {"header": {}, "settings": None, "note": None, "records": {}, "tables": {},
                          "images": {}, "results": {}, "incomplete": []}
    for it in items:
        a = it.attrs
        try:
            if it.kind == "run":
                st["header"] = a
                st["note"] = a.get("note", "")
            elif it.kind == "settings":
                st["settings"] = json.loads(a["json"])
            elif it.kind == "note":
                st["note"] = str(a["note"])
            elif it.kind == "result":
                st["results"][it.name] = json.loads(a["json"])
            elif it.arrays is None:
                st["incomplete"].append(f"{it.kind}/{it.name}")
            elif it.kind == "record":
                raw = it.arrays["volts"]
                volts = (float(a["add_offset"]) + raw.astype(np.float64) * float(a["scale_factor"])
                         if "scale_factor" in a else raw)
                st["records"][it.name] = Record(volts=volts, sample_rate_hz=float(a["sample_rate_hz"]),
                                                t0_s=float(a["t0_s"]), vertical_range_vpp=float(a["vertical_range_vpp"]),
                                                channel=str(a["channel"]), meta=json.loads(a["meta_json"]))
            elif it.kind in ("table", "table_rows"):
                old = st["tables"].get(it.name)
                if it.kind == "table_rows" and old is not None:
                    old["cols"] = {c: np.concatenate([v, it.arrays[c]]) for c, v in old["cols"].items()}
                else:
                    st["tables"][it.name] = {"cols": dict(it.arrays), "units": dict(a.get("units") or {}),
                                             "signal": a.get("signal"), "axes": a.get("axes")}
            elif it.kind == "image":
                st["images"][it.name] = RunImage(
                    data=it.arrays["data"], x_real=float(a["x_real"]), y_real=float(a["y_real"]),
                    xy_units=str(a.get("xy_units", "")), z_units=str(a.get("z_units", "")),
                    x_offset=float(a.get("x_offset", 0.0)), y_offset=float(a.get("y_offset", 0.0)),
                    title=str(a.get("title", it.name)))
        except (KeyError, ValueError, TypeError) as exc:
            log.debug("journal item %s/%s unusable: %s", it.kind, it.name, exc)
            st["incomplete"].append(f"{it.kind}/{it.name}")
    return st


def recover_run(part_path: str | os.PathLike, path: str | os.PathLike, note: str | None = None) -> Path:
    """Salvage a ``.part`` file left by a crash (or its journal folder) into a new run file
    at ``path``; returns the new path.

    Copies what the HDF5 ``.part`` holds when it opens, and adds from the journal every
    item the HDF5 lacks (all of them when the HDF5 is damaged or missing; a table from
    whichever holds more rows). The new file keeps the run id and creation time, has
    ``interrupted`` = True and ``complete`` = False (``complete`` means "finished
    normally"; a recovered copy of a complete run file stays complete), and the result
    ``recovered_from`` {path, created_utc, items, incomplete, sources}. ``path`` must not
    exist (OutputError). Raises InputError for a path that does not exist and
    NothingToRecover when neither the HDF5 nor a journal can be read.
    """
    given = Path(part_path)
    if given.is_dir():
        part, jdir = part_of_journal(given), given
    else:
        part, jdir = given, journal_path(given)
    if not part.exists() and not jdir.is_dir():
        raise InputError("part", str(given), "an existing .part file or journal folder")
    src: RunData | None = None
    why = ""
    if part.is_file():
        try:
            src = open_run(part)
        except InputError as exc:
            why = str(exc)
    items: list[JournalItem] = []
    bad = 0
    if (jdir / JOURNAL_LINES).is_file():
        items, bad = read_journal(jdir)
    js = _journal_state(items) if items else None
    if src is None and (js is None or not js["header"]):
        raise NothingToRecover(f"nothing to recover from {given}: " + (why or "not a run file") +
                               ("" if js is not None else "; no readable journal beside it"))
    sources, done, incomplete = [], [], []
    if src is not None:
        sources.append("hdf5")
        incomplete += [f"records/{n}" for n in src.incomplete_records]
        base: dict[str, dict[str, Any]] = {"records": dict(src.records), "tables": {n: {"cols": c, "units": src.table_units.get(n, {})}
                                                       for n, c in src.tables.items()},
                "images": dict(src.images), "results": dict(src.results)}
        settings, run_note, run_id, created = src.settings, src.note, src.run_id, src.created_utc
        interrupted = not src.complete
    else:
        assert js is not None
        h = js["header"]
        base = {"records": {}, "tables": {}, "images": {}, "results": {}}
        settings = js["settings"] if js["settings"] is not None else {}
        run_note, run_id, created = js["note"] or "", str(h.get("run_id") or uuid.uuid4()), str(h.get("created_utc", ""))
        interrupted = True
    from_journal = 0
    if js is not None:
        incomplete += [i for i in js["incomplete"] if i not in incomplete]
        for kind in ("records", "images", "results"):
            for n, v in js[kind].items():
                if n not in base[kind]:
                    base[kind][n] = v
                    from_journal += 1
                    if kind == "records":
                        incomplete = [i for i in incomplete if i != f"records/{n}"]
        for n, t in js["tables"].items():
            have = base["tables"].get(n)
            n_rows = len(next(iter(t["cols"].values()))) if t["cols"] else 0
            if have is None or not have["cols"] or n_rows > len(next(iter(have["cols"].values()))):
                base["tables"][n] = t
                from_journal += 1
    if from_journal:
        sources.append("journal")
    if bad:
        incomplete.append(f"{bad} journal line(s) unreadable (the item being written when the run stopped)")
    with RunWriter(path, note=run_note if note is None else note, settings=settings, run_id=run_id, journal=False,
                   created_utc=created or None) as run:
        if interrupted:
            run.mark_interrupted()
        for n, rec in base["records"].items():
            run.add_record(n, rec)
            done.append(f"records/{n}")
        for n, t in base["tables"].items():
            if not t["cols"]:
                continue
            run.add_table(n, t["cols"], units=t.get("units"), signal=t.get("signal"), axes=t.get("axes"))
            done.append(f"tables/{n}")
        for n, im in base["images"].items():
            run.add_image(n, im.data, x_real=im.x_real, y_real=im.y_real, xy_units=im.xy_units,
                          z_units=im.z_units, x_offset=im.x_offset, y_offset=im.y_offset, title=im.title)
            done.append(f"images/{n}")
        for n, res in base["results"].items():
            if n == "recovered_from":
                continue
            run.add_result(n, res)
            done.append(f"results/{n}")
        run.add_result("recovered_from", {"path": str(given), "created_utc": created, "items": done,
                                          "incomplete": incomplete, "sources": sources,
                                          "incomplete_records": [i.split("/", 1)[1] for i in incomplete
                                                                 if i.startswith("records/")]})
    return Path(path)


def _cells(column: Any, fmt: str | None) -> list[str]:
    if isinstance(column, np.ndarray) and column.dtype.kind in "biuf":
        if fmt is not None and column.dtype.kind == "f":
            return [fmt % v for v in column.tolist()]
        return list(map(repr, column.tolist()))  # shortest form that reads back exactly
    return [_csv_cell(v) for v in column]


#: Rows formatted per block of a text export: ``map(repr, ...)`` and ``str.join`` are
#: single C calls holding the GIL, so a block must stay short (4096 rows: a few ms) for
#: the GUI thread and the Z loop thread to keep running while a worker exports.
_LINE_BLOCK = 1 << 12


def _write_lines(fh, columns: list, fmt: str | None, progress: Callable[[float], None] | None = None) -> None:
    """Rows of comma-separated cells, written in blocks of ``_LINE_BLOCK`` rows;
    ``progress(fraction)`` every 64 blocks and at the end (it may raise, e.g.
    ``Cancelled``, to stop the export)."""
    n = len(columns[0])
    for k, start in enumerate(range(0, n, _LINE_BLOCK)):
        parts = [_cells(c[start:start + _LINE_BLOCK], fmt) for c in columns]
        rows = parts[0] if len(parts) == 1 else (",".join(row) for row in zip(*parts))
        fh.write("\n".join(rows))
        fh.write("\n")
        end = start + _LINE_BLOCK
        if progress is not None and (k % 64 == 63 or end >= n):
            progress(min(1.0, end / n))


def _csv_cell(value: Any) -> str:
    text = value.decode() if isinstance(value, bytes) else str(value)
    if any(ch in text for ch in ',"\n\r'):
        text = '"' + text.replace('"', '""') + '"'
    return text


def export_text(record: Record, path: str | os.PathLike, fmt: str | None = None, *, overwrite: bool = False,
                progress: Callable[[float], None] | None = None) -> Path:
    """Write a record as the thesis's text format: one voltage per line, nothing else.

    By default each value is written as Python's shortest round-trip form (reads back
    bit-exactly; about 5 s for 4 M samples); ``fmt`` (e.g. ``"%.6e"``) trades exactness
    for size. Refuses to overwrite (InputError). Written to a temporary name and renamed,
    like run files. ``progress(fraction)`` is called after each block of lines (an
    exception it raises stops the export and leaves no file).
    """
    volts = np.asarray(record.volts, dtype=float).ravel()
    return write_atomic(path, lambda fh: _write_lines(fh, [volts], fmt, progress), mode="w", encoding="ascii",
                        newline="\n", overwrite=overwrite)


def export_record_csv(record: Record, path: str | os.PathLike, fmt: str | None = None, *, overwrite: bool = False) -> Path:
    """Write a record as CSV: header ``time_s,volts``, then one sample per row (time =
    t0_s + i / sample_rate_hz; values in shortest round-trip form unless ``fmt``).
    Refuses to overwrite (InputError); written atomically."""
    volts = np.asarray(record.volts, dtype=float).ravel()
    time_s = float(record.t0_s) + np.arange(volts.size) / float(record.sample_rate_hz)

    def write(fh):
        fh.write("time_s,volts\n")
        if volts.size:
            _write_lines(fh, [time_s, volts], fmt)

    return write_atomic(path, write, mode="w", encoding="ascii", newline="\n", overwrite=overwrite)


def export_table_csv(columns: Mapping[str, Any], path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write a table (name -> 1-D column) as CSV with a header row of the column names
    (``afm-lab analyze groups`` reads the ``groups`` table back). Numbers in shortest
    round-trip form; text quoted when needed. Refuses to overwrite; written atomically."""
    cols = {str(k): np.asarray(v) for k, v in columns.items()}
    if not cols:
        raise InputError("table", 0, "at least one column")

    def write(fh):
        fh.write(",".join(_csv_cell(c) for c in cols) + "\n")
        if len(next(iter(cols.values()))):
            _write_lines(fh, list(cols.values()), None)

    return write_atomic(path, write, mode="w", encoding="utf-8", newline="\n", overwrite=overwrite)


def _gwy_datafield(image: RunImage):
    """A ``gwyfile`` GwyDataField of ``image`` in base SI units (nm -> m, um -> m)."""
    from gwyfile.objects import GwyDataField

    from afm_lab.analysis.io_images import si_base_unit

    xy_unit, xy_factor = si_base_unit(image.xy_units)
    z_unit, z_factor = si_base_unit(image.z_units)
    data = np.ascontiguousarray(np.asarray(image.data, dtype=np.float64) * z_factor)
    return GwyDataField(data, xreal=float(image.x_real) * xy_factor, yreal=float(image.y_real) * xy_factor,
                        xoff=float(image.x_offset) * xy_factor, yoff=float(image.y_offset) * xy_factor,
                        si_unit_xy=xy_unit, si_unit_z=z_unit)


def export_gwy(image: RunImage, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write an image as a Gwyddion ``.gwy`` file (one GwyDataField channel, with its
    title, real size, offsets and SI units; prefixed units such as nm are converted to
    the base unit, as Gwyddion expects). Uses the ``gwyfile`` package. Refuses to
    overwrite; written atomically."""
    return export_gwy_channels([image], path, overwrite=overwrite)


def export_gwy_channels(images: list[RunImage], path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write several images as the channels ``/0/data``, ``/1/data``, ... of one Gwyddion
    ``.gwy`` file, in order, each with its title (``/N/data/title``; default
    ``image N``), real size, offsets and base SI units (as ``export_gwy``). Raises
    InputError for an empty list or an image that is not 2-D; refuses to overwrite;
    written atomically."""
    from gwyfile.objects import GwyContainer

    if not images:
        raise InputError("gwy channels", 0, "at least one image")
    container = GwyContainer()
    for i, image in enumerate(images):
        arr = np.asarray(image.data, dtype=float)
        if arr.ndim != 2 or min(arr.shape) < 1:
            raise InputError("gwy channel", image.title or i, "a 2-D image", f"shape {arr.shape}")
        container[f"/{i}/data/title"] = image.title or f"image {i}"
        container[f"/{i}/data"] = _gwy_datafield(image)
    return write_atomic(path, lambda fh: fh.write(b"GWYP" + container.serialize()), overwrite=overwrite)


def export_gsf(image: RunImage, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write an image as a Gwyddion Simple Field ``.gsf`` file (own writer of the
    published format: ``afm_lab.analysis.io_images.gsf_bytes``). The samples are stored
    as float32, as the format defines. Refuses to overwrite; written atomically."""
    from afm_lab.analysis.io_images import gsf_bytes, si_base_unit

    xy_unit, xy_factor = si_base_unit(image.xy_units)
    z_unit, z_factor = si_base_unit(image.z_units)
    buf = gsf_bytes(np.asarray(image.data, dtype=np.float64) * z_factor, x_real=image.x_real * xy_factor,
                    y_real=image.y_real * xy_factor, x_offset=image.x_offset * xy_factor,
                    y_offset=image.y_offset * xy_factor, xy_units=xy_unit, z_units=z_unit, title=image.title)
    return write_atomic(path, lambda fh: fh.write(buf), overwrite=overwrite)


def read_text_record(path: str | os.PathLike, sample_rate_hz: float, field: str = "text record",
                     rate_field: str = "sample_rate_hz") -> Record:
    """Read a one-value-per-line text record (thesis format) as a ``Record`` sampled at
    ``sample_rate_hz`` (Hz, within ``INPUT_FILES``' range). ``field`` / ``rate_field``
    name the options the path and the rate came from.

    Raises InputError naming ``rate_field`` for a bad rate, InputFileError naming
    ``field`` when the file is missing, a folder, unreadable, too large, empty, binary or
    holds anything but finite numbers.
    """
    lo, hi = INPUT_FILES.min_sample_rate_hz, INPUT_FILES.max_sample_rate_hz
    if isinstance(sample_rate_hz, bool) or not (math.isfinite(sample_rate_hz) and lo <= sample_rate_hz <= hi):
        raise InputError(rate_field, sample_rate_hz, f"{lo:g} <= Hz <= {hi:g}")
    expected = "a text record (one number per line)"
    raw = InputFileError.read_bytes(path, field, expected, INPUT_FILES.max_file_bytes)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputFileError(field, path, expected, f"binary data: byte {exc.start} is not UTF-8") from None
    try:
        with warnings.catch_warnings():  # an empty file is reported below, not warned about
            warnings.simplefilter("ignore", UserWarning)
            volts = np.loadtxt(text.splitlines(), dtype=float, ndmin=1)
    except ValueError as exc:
        raise InputFileError.from_error(field, path, expected, exc) from None
    if volts.ndim != 1 or volts.size == 0:
        raise InputFileError(field, path, expected, "no values" if volts.size == 0 else f"shape {volts.shape}")
    bad = int(np.count_nonzero(~np.isfinite(volts)))
    if bad:
        raise InputFileError(field, path, f"{expected}: finite values", f"{bad} NaN/inf values")
    return Record(volts=volts, sample_rate_hz=float(sample_rate_hz), meta={"source": str(path)})
