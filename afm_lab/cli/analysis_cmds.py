"""``afm-lab analyze record|groups|image`` and ``afm-lab runs show|export|recover``.

Every unreadable or malformed input raises InputError, which ``cli/main.py`` turns into
exit status 2 with one line; nothing is ever written over an existing file.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from afm_lab.cli.common import emit_json
from afm_lab.errors import InputError, InputFileError
from afm_lab.files import RUN_FILE_HINT, check_new_file

#: Record-meta / settings keys read from run files (what writers should store).
FREQ_META_KEYS = ("freq_hz", "drive_freq_hz")
STEP_META_KEYS = ("z_step_nm", "step_nm")
#: ``runs export --format`` choices and what each can hold.
EXPORT_FORMATS = ("text", "csv", "gwy", "gsf")
EXPORT_KINDS = {"text": ("records",), "csv": ("records", "tables"), "gwy": ("images",), "gsf": ("images",)}
GROUP_KEYS = ("label", "n", "mean", "variance", "p_student", "p_welch", "change_percent", "p_dunnett", "p_holm")


def register(sub) -> None:
    """Add ``analyze`` and ``runs`` to the afm-lab parser."""
    an = sub.add_parser("analyze", help="analyse records, group tables and images")
    an_sub = an.add_subparsers(dest="analyze_command", metavar="WHAT", parser_class=type(an))
    an.set_defaults(func=lambda args: _missing(an))

    r = an_sub.add_parser("record", help="per-cycle amplitude, Z step, before/after means, sensitivity")
    r.add_argument("file", help="run file (.h5) or text record (one value per line)")
    r.add_argument("--record", help="record name inside a run file (default: the first)")
    r.add_argument("--fs", type=float, help="sample rate, Hz (text records; required there)")
    r.add_argument("--freq-hz", type=float, help="drive frequency, Hz (default: from the run, else estimated)")
    r.add_argument("--bandwidth-hz", type=float, help="band-pass width, Hz (default 20 %% of the frequency)")
    r.add_argument("--order", type=int, default=2, help="Butterworth prototype order (default 2)")
    r.add_argument("--no-filter", action="store_true", help="skip the band-pass")
    r.add_argument("--step-cycle", type=int, help="manual step onset, cycle index")
    r.add_argument("--step-time-s", type=float, help="manual step onset, seconds from the record start")
    r.add_argument("--window-cycles", type=int, help="cycles per window (default LAB.step_window_cycles)")
    r.add_argument("--settle-cycles", type=int, help="cycles skipped after the step (default: one window)")
    r.add_argument("--step-nm", type=float, help="Z step size, nm, for the sensitivity (default: from the run)")
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.set_defaults(func=cmd_analyze_record)

    g = an_sub.add_parser("groups", help="group means, variances, t-tests against the baseline (Tables 4.2-4.4)")
    g.add_argument("file", help="CSV: label column, iteration, value columns (e.g. afm_lab/data/table_4_1.csv)")
    g.add_argument("--column", default="change", help="value column (default: change)")
    g.add_argument("--label-column", help="group label column (default: the first column)")
    g.add_argument("--baseline", help="baseline group label (default: the first group)")
    g.add_argument("--json", action="store_true", help="print one JSON object")
    g.set_defaults(func=cmd_analyze_groups)

    i = an_sub.add_parser("image", help="Fourier sharpness radius (B.3) and trace/retrace RMS")
    i.add_argument("file", help="image: .gwy, .npy, .npz or a text matrix")
    i.add_argument("--retrace", help="a second file holding the retrace image")
    i.add_argument("--channel", help="channel name (.gwy/.npz; default: the first)")
    i.add_argument("--threshold", type=float, help="threshold on log(1+|F|) (default: Appendix B.3's)")
    i.add_argument("--flip-retrace", action="store_true", help="retrace lines are stored right-to-left")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=cmd_analyze_image)

    runs = sub.add_parser("runs", help="inspect and export run files")
    runs_sub = runs.add_subparsers(dest="runs_command", metavar="WHAT", parser_class=type(runs))
    runs.set_defaults(func=lambda args: _missing(runs))
    s = runs_sub.add_parser("show", help="list what a run file holds")
    s.add_argument("file")
    s.add_argument("--settings", action="store_true", help="include the full settings snapshot")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_runs_show)
    e = runs_sub.add_parser("export", help="export a record (text, CSV), a table (CSV) or an image (Gwyddion .gwy/.gsf)")
    e.add_argument("file")
    e.add_argument("out", help="output file (must not exist unless --overwrite)")
    e.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    e.add_argument("--format", choices=EXPORT_FORMATS,
                   help="text: one value per line (thesis format); csv: time_s,volts rows or a table; gwy/gsf: "
                        "an image for Gwyddion (default: from OUT's extension, else text)")
    e.add_argument("--dataset", help="record, table or image name, or records/NAME, tables/NAME, images/NAME "
                                     "(default: the first record; the first image for gwy/gsf)")
    e.add_argument("--record", help="record name (same as --dataset records/NAME)")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=cmd_runs_export)
    rc = runs_sub.add_parser("recover", help="salvage the .part file (and journal) a crash left into a run file "
                                             "marked interrupted; list and clean stale .part files")
    rc.add_argument("part", nargs="?", help="the .<name>.<id>.part file (or its .journal.part folder)")
    rc.add_argument("out", nargs="?", help="new run file (must not exist; default: the name the run was meant "
                                           "for, else <stem>.recovered.h5)")
    rc.add_argument("--folder", help="recover every stale run .part under this folder instead")
    rc.add_argument("--clean", action="store_true", help="with --folder: also delete stale .part files that are "
                                                         "not runs (interrupted exports, empty temporaries)")
    rc.add_argument("--keep", action="store_true", help="keep the .part and its journal after recovering")
    rc.add_argument("--json", action="store_true", help="print one JSON object")
    rc.set_defaults(func=cmd_runs_recover)


def _missing(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def _positive(name: str, value):
    if value is None:
        return None
    if not math.isfinite(value) or value <= 0:
        raise InputError(name, value, "> 0")
    return value


#: Extensions of run files: ``analyze record`` reads these as HDF5 whatever they hold.
RUN_FILE_EXTENSIONS = (".h5", ".hdf5", ".nxs", ".part")


def _is_run_file(path: Path) -> bool:
    if path.suffix.lower() in RUN_FILE_EXTENSIONS:
        return True
    try:
        with path.open("rb") as fh:
            return fh.read(8) == b"\x89HDF\r\n\x1a\n"
    except OSError as exc:
        raise InputFileError("file", path, "a run file or text record", exc.strerror or type(exc).__name__) from None


def _lookup(mapping: dict, keys) -> float | None:
    for k in keys:
        v = mapping.get(k) if isinstance(mapping, dict) else None
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            return float(v)
    return None


def cmd_analyze_record(args) -> int:
    from afm_lab.analysis.record import analyze_record
    from afm_lab.config.limits import LAB
    from afm_lab.runfile import open_run, read_text_record

    path = InputFileError.check_path(args.file, "file", "an existing run file (.h5) or text record")
    freq_hz = _positive("--freq-hz", args.freq_hz)
    step_nm = args.step_nm
    name = args.record
    if _is_run_file(path):
        run = open_run(path, field="file")
        rec = run.record(args.record)
        name = name or next(k for k, v in run.records.items() if v is rec)
        if freq_hz is None:
            freq_hz = _lookup(rec.meta, FREQ_META_KEYS) or _lookup(run.settings.get("drive", {}), FREQ_META_KEYS)
        if step_nm is None:
            step_nm = _lookup(rec.meta, STEP_META_KEYS)
        if args.fs is not None:
            raise InputError("--fs", args.fs, "only for text records (a run file stores its sample rate)")
    else:
        if args.fs is None:
            raise InputError("--fs", None, "the sample rate in Hz, required for a text record")
        rec = read_text_record(path, args.fs, field="file", rate_field="--fs")
    res = analyze_record(
        rec, freq_hz=freq_hz, bandwidth_hz=_positive("--bandwidth-hz", args.bandwidth_hz), order=args.order,
        apply_filter=not args.no_filter, step_cycle=args.step_cycle, step_time_s=args.step_time_s,
        window_cycles=LAB.step_window_cycles if args.window_cycles is None else args.window_cycles,
        settle_cycles=args.settle_cycles, step_nm=step_nm)
    out = {"file": str(path), "record": name} | res.as_dict()
    if args.json:
        emit_json(out)
    else:
        b, a = res.step.before, res.step.after
        print(f"{path}: {res.cycles.n_cycles} cycles at {res.freq_hz:.1f} Hz ({res.freq_source})")
        print(f"step ({res.step.step.method}) at cycle {res.step.step.onset_cycle} "
              f"= {out['step']['time_s'] * 1e3:.3f} ms")
        print(f"before: {b.mean:.6f} V  hist95 [{b.interval_hist[0]:.6f}, {b.interval_hist[1]:.6f}]  "
              f"t95 [{b.interval_t[0]:.6f}, {b.interval_t[1]:.6f}]  ({b.n_cycles} cycles)")
        print(f"after:  {a.mean:.6f} V  hist95 [{a.interval_hist[0]:.6f}, {a.interval_hist[1]:.6f}]  "
              f"t95 [{a.interval_t[0]:.6f}, {a.interval_t[1]:.6f}]  ({a.n_cycles} cycles)")
        sens = "n/a (give --step-nm)" if res.step.sensitivity is None else f"{res.step.sensitivity:.6g} V/nm"
        print(f"change: {res.step.change:.6f} V   sensitivity: {sens}")
    return 0


def cmd_analyze_groups(args) -> int:
    from afm_lab.analysis.stats import group_statistics
    from afm_lab.analysis.tables import read_group_csv

    groups = read_group_csv(args.file, value_column=args.column, label_column=args.label_column, field="file")
    result = group_statistics(groups, baseline=args.baseline)
    rows = [{k: g.as_dict()[k] for k in GROUP_KEYS} for g in result]
    if args.json:
        emit_json({"groups": rows})
    else:
        print(f"{'label':>8} {'n':>3} {'mean':>12} {'variance':>14} {'p_student':>10} {'p_welch':>10} "
              f"{'p_dunnett':>10} {'p_holm':>10} {'change %':>9}")

        def fmt(v) -> str:
            return "-" if v is None else f"{v:.4f}"

        for r in rows:
            print(f"{r['label']:>8} {r['n']:>3} {r['mean']:>12.6g} {r['variance']:>14.6g} {fmt(r['p_student']):>10} "
                  f"{fmt(r['p_welch']):>10} {fmt(r['p_dunnett']):>10} {fmt(r['p_holm']):>10} "
                  f"{r['change_percent']:>9.2f}")
        print("one-sided (group mean > baseline); p_dunnett: Dunnett many-to-one; "
              "p_holm: Welch p Holm-adjusted over the comparisons")
    return 0


def _pick_channel(img, name: str | None):
    if name is None:
        return img.first()
    if name not in img.channels:
        raise InputError("--channel", name, f"one of {list(img.channels)}")
    return img.channels[name]


def cmd_analyze_image(args) -> int:
    from afm_lab.analysis.images import THESIS_THRESHOLD, sharpness_radius, trace_retrace_rms
    from afm_lab.analysis.io_images import load_image

    if args.retrace == "":
        raise InputError("--retrace", "", "a file path (the retrace image)")
    img = load_image(args.file, field="file")
    threshold = THESIS_THRESHOLD if args.threshold is None else args.threshold
    if not math.isfinite(threshold):
        raise InputError("--threshold", args.threshold, "a finite number")
    pair = None
    if args.retrace is not None:  # an empty name is refused by load_image, not ignored
        pair = (_pick_channel(img, args.channel), load_image(args.retrace, field="--retrace").first())
    elif args.channel is None:
        pair = img.trace_retrace()
    main_image = pair[0] if pair is not None else _pick_channel(img, args.channel)
    out = {"sharpness_radius": sharpness_radius(main_image, threshold=threshold)}
    if pair is not None:
        out["trace_retrace_rms"] = trace_retrace_rms(pair[0], pair[1], flip_retrace=args.flip_retrace)[0]
    if args.json:
        emit_json(out)
    else:
        print(f"sharpness radius: {out['sharpness_radius']:.5f} (normalized frequency)")
        if "trace_retrace_rms" in out:
            print(f"trace-retrace RMS: {out['trace_retrace_rms']:.6g}")
    return 0


def cmd_runs_show(args) -> int:
    from afm_lab.runfile import open_run

    run = open_run(args.file, field="file")
    out = run.summary()
    if args.settings:
        out["settings"] = run.settings
    if args.json:
        emit_json(out)
    else:
        print(f"{out['path']}  run {out['run_id']}  afm_lab {out['software_version']}  "
              f"{'complete' if out['complete'] else 'INCOMPLETE'}")
        print(f"created {out['created_utc']}  finished {out['finished_utc'] or '-'}  ({out['format']})")
        prov = out["provenance"]
        if prov:
            commit = prov.get("git_commit")
            modified = " (modified)" if prov.get("git_dirty") else ""
            state = "no git checkout" if commit is None else commit[:12] + modified
            print(f"written by afm_lab {prov.get('software_version')} [{state}], Python {prov.get('python')}, "
                  + ", ".join(f"{k} {v}" for k, v in prov.get("packages", {}).items() if v))
        if out["note"]:
            print(f"note: {out['note']}")
        print(f"settings: {', '.join(out['settings_sections']) or '-'}")
        for r in out["records"]:
            print(f"record {r['name']}: {r['n_samples']} samples at {r['sample_rate_hz']:g} Hz "
                  f"({r['duration_s'] * 1e3:.3f} ms), range {r['vertical_range_vpp']:g} Vpp, "
                  f"stored as {out['record_storage'].get(r['name'], '?')}")
        for t in out["tables"]:
            print(f"table {t['name']}: {t['n_rows']} rows, columns {', '.join(t['columns'])}")
        for im in out["images"]:
            print(f"image {im['name']}: {im['shape'][1]} x {im['shape'][0]} px, {im['x_real']:g} x {im['y_real']:g} "
                  f"{im['xy_units']}, values in {im['z_units'] or '-'}")
        if out["results"]:
            print(f"results: {', '.join(out['results'])}")
    return 0


def _export_format(args, out_path: Path) -> str:
    if args.format:
        return args.format
    ext = out_path.suffix.lower().lstrip(".")
    return ext if ext in ("csv", "gwy", "gsf") else "text"


def _pick_dataset(run, fmt: str, name: str | None) -> tuple[str, str]:
    """(kind, name) of the dataset to export: kind is records, tables or images."""
    kinds = EXPORT_KINDS[fmt]
    held = {"records": run.records, "tables": run.tables, "images": run.images}
    if name is None:
        for kind in kinds:
            if held[kind]:
                return kind, next(iter(held[kind]))
        raise InputError("--dataset", None, f"a run with a dataset that {fmt} can hold ({' or '.join(kinds)})",
                         str(run.path))
    prefix, sep, rest = name.partition("/")
    kind, bare = (prefix, rest) if sep and prefix in held else ("", name)
    found = [k for k in ((kind,) if kind else held) if bare in held[k]]
    everything = [f"{k}/{n}" for k in held for n in held[k]]
    if not found:
        raise InputError("--dataset", name, f"one of {everything}")
    if len(found) > 1:
        raise InputError("--dataset", name, f"one of {[f'{k}/{bare}' for k in found]} (the name is ambiguous)")
    if found[0] not in kinds:
        fits = ", ".join(f for f, ks in EXPORT_KINDS.items() if found[0] in ks)
        raise InputError("--format", fmt, f"a format for {found[0]} ({fits})",
                         f"{found[0]}/{bare} cannot be written as {fmt}")
    return found[0], bare


def _not_the_input(file: str, out: str) -> None:
    """Refuse an export whose output is the run file it reads (same file under any name:
    a link, ``./``, ``..``), even with --overwrite. Raises OutputError naming ``out``."""
    import os

    from afm_lab.files import OutputError

    try:
        same = os.path.samefile(file, out)
    except (OSError, ValueError):  # either one missing (or not a path): not the same file
        same = bool(file) and os.path.abspath(file) == os.path.abspath(out)
    if same:
        raise OutputError("out", out, "a file other than the run file it exports from",
                          f"it is {file}; run files are never overwritten")


def cmd_runs_export(args) -> int:
    from afm_lab import runfile

    _not_the_input(args.file, args.out)
    out_path = check_new_file(args.out, "out", args.overwrite)  # before the run file is read; never a run file
    fmt = _export_format(args, out_path)
    if args.record is not None and args.dataset is not None:
        raise InputError("--record", args.record, "either --record or --dataset, not both")
    name = f"records/{args.record}" if args.record is not None else args.dataset
    run = runfile.open_run(args.file, field="file")
    kind, name = _pick_dataset(run, fmt, name)
    out: dict = {"format": fmt, "dataset": f"{kind}/{name}"}
    if kind == "records":
        rec = run.records[name]
        write = runfile.export_text if fmt == "text" else runfile.export_record_csv
        written = write(rec, out_path, overwrite=args.overwrite)
        out |= {"n_samples": rec.n_samples, "sample_rate_hz": rec.sample_rate_hz}
        line = (f"wrote {rec.n_samples} samples of {kind}/{name} to {written} as {fmt} "
                f"(sample rate {rec.sample_rate_hz:g} Hz)")
    elif kind == "tables":
        cols = run.tables[name]
        written = runfile.export_table_csv(cols, out_path, overwrite=args.overwrite)
        n_rows = int(len(next(iter(cols.values())))) if cols else 0
        out |= {"n_rows": n_rows, "columns": list(cols)}
        line = f"wrote {n_rows} rows of {kind}/{name} ({', '.join(cols)}) to {written}"
    else:
        im = run.images[name]
        written = (runfile.export_gwy if fmt == "gwy" else runfile.export_gsf)(im, out_path, overwrite=args.overwrite)
        out |= {"shape": list(im.data.shape), "x_real": im.x_real, "y_real": im.y_real, "xy_units": im.xy_units,
                "z_units": im.z_units}
        line = (f"wrote {kind}/{name} ({im.data.shape[1]} x {im.data.shape[0]} px, {im.x_real:g} x {im.y_real:g} "
                f"{im.xy_units}) to {written} as {fmt}")
    if args.json:
        emit_json({"file": str(written)} | out)
    else:
        print(line)
    return 0


def _recover_out(part: Path) -> Path:
    """The default output of ``runs recover PART``: the run's final name, else
    ``<stem>.recovered.h5`` beside it (InputError when both exist)."""
    from afm_lab.runfile import final_name_of_part

    final = final_name_of_part(part)
    if not final.exists():
        return final
    alt = final.with_name(f"{final.stem}.recovered.h5")
    if alt.exists():
        raise InputError("out", str(alt), "a file name that does not exist yet",
                         f"{final} and {alt.name} exist; name the output")
    return alt


def _remove_part(part: Path) -> list[str]:
    """Delete a run .part and its journal (whichever exist); returns what was removed."""
    from afm_lab.files import remove_part
    from afm_lab.runfile import journal_path, part_of_journal

    if part.is_dir():
        part = part_of_journal(part)
    return remove_part(part) + remove_part(journal_path(part))


def _recover_one(part: Path, out: Path | None, keep: bool) -> tuple[dict, list[str]]:
    from afm_lab.errors import InstrumentBusy
    from afm_lab.runfile import journal_in_use, journal_path, open_run, recover_run

    jdir = part if part.is_dir() else journal_path(part)
    if journal_in_use(jdir):
        raise InstrumentBusy("run file", "a live afm-lab writer", what=f"{part} (it is still being written)")
    target = out if out is not None else _recover_out(part)
    written = recover_run(part, target)
    data = open_run(written)
    info = {"part": str(part), "path": str(written), "records": list(data.records), "tables": list(data.tables),
            "results": sorted(data.results), "incomplete": data.results["recovered_from"]["incomplete"]}
    return info, ([] if keep else _remove_part(part))


def cmd_runs_recover(args) -> int:
    from afm_lab.runfile import NothingToRecover

    if args.folder is not None:
        if args.part is not None:
            raise InputError("part", args.part, "either PART or --folder, not both")
        return _recover_folder(args)
    if args.clean:
        raise InputError("clean", True, "only with --folder")
    if args.part is None:
        raise InputError("part", None, "a .part file to recover (or --folder DIR)")
    part = Path(args.part)
    if not part.exists():
        raise InputError("part", str(part), "an existing .part file or journal folder")
    if not part.name.endswith(".part"):
        raise InputError("part", str(part), "a hidden .<name>.<id>.part file left by a run writer")
    try:
        out = None if args.out is None else check_new_file(args.out, "out", hint=RUN_FILE_HINT)
        info, removed = _recover_one(part, out, args.keep)
    except NothingToRecover as exc:
        sys.stderr.write(f"afm-lab: error: {exc}\n")
        return 1
    if args.json:
        emit_json(info | {"removed": removed})
    else:
        print(f"recovered {len(info['records'])} records, {len(info['tables'])} tables, {len(info['results'])} "
              f"results into {info['path']} (marked interrupted)" +
              (f"; lost: {', '.join(info['incomplete'])}" if info["incomplete"] else "") +
              (f"; removed {len(removed)} temporaries" if removed else ""))
    return 0


def _recover_folder(args) -> int:
    from afm_lab.errors import AfmLabError
    from afm_lab.files import check_output_folder, remove_part, stale_parts
    from afm_lab.runfile import is_run_part, journal_in_use, journal_path, part_of_journal

    folder = Path(args.folder)
    check_output_folder(folder, "folder")
    if not folder.is_dir():
        raise InputError("folder", str(folder), "an existing folder")
    if args.out is not None:
        raise InputError("out", args.out, "no output name with --folder (each run gets its own)")
    recovered: list[dict] = []
    removed: list[str] = []
    failed: list[dict] = []
    seen: set[Path] = set()
    for p in stale_parts(folder):
        if p in seen or not (p.exists() or p.is_symlink()):
            continue
        if is_run_part(p):
            part = part_of_journal(p) if p.is_dir() else p
            seen |= {part, journal_path(part)}
            if journal_in_use(journal_path(part)):
                continue  # a live writer's
            try:
                info, gone = _recover_one(part if part.exists() else p, None, args.keep)
                recovered.append(info)
                removed += gone
            except (AfmLabError, OSError) as exc:
                failed.append({"part": str(p), "error": str(exc)})
        elif args.clean:
            try:
                removed += remove_part(p)
            except InputError as exc:
                failed.append({"part": str(p), "error": str(exc)})
    if args.json:
        emit_json({"recovered": [{k: r[k] for k in ("part", "path", "records", "tables", "results")}
                                 for r in recovered], "removed": removed, "failed": failed})
    else:
        for r in recovered:
            print(f"recovered {r['part']} -> {r['path']} ({len(r['records'])} records, {len(r['tables'])} tables)")
        for f in failed:
            print(f"failed {f['part']}: {f['error']}")
        print(f"{len(recovered)} recovered, {len(removed)} removed, {len(failed)} failed")
    return 1 if failed else 0
