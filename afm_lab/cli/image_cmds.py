"""``afm-lab image scan|compare``: simulated raster scans of known samples (or a height
map from a file) under amplitude feedback, with errors against the true topography.

The scan's options come from ``ScanEntries`` (``--size-um``, ``--pixels``, ``--lines``,
``--rate-hz``, ``--B``, ``--setpoint-fraction``, ``--model``, ...); the sample's from the
fields of the built-in samples (``samples.SAMPLE_CLASSES``: ``--step-height-nm``,
``--pitch-um``, ...), one option per field name shared by the samples that have it and
refused with one line for a sample that has no such field. Their values are finite
numbers >= 0 (sizes, counts, seeds, moduli); the sample checks its own limits."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from typing import Any

from afm_lab import interrupts
from afm_lab.cli.common import Parser, add_param_options, emit_json, params_from_args, progress_line
from afm_lab.errors import InputError

#: Progress lines per scan on stderr (at most; one per line for shorter scans).
PROGRESS_LINES = 20


def register(sub) -> None:
    """Add ``image scan`` and ``image compare`` to the afm-lab parser."""
    im = sub.add_parser("image", help="simulated imaging: raster scans of known samples against the truth")
    im_sub = im.add_subparsers(dest="image_command", metavar="WHAT", parser_class=type(im))
    im.set_defaults(func=lambda args: _missing(im))

    s = im_sub.add_parser("scan", help="scan one image -> run file (.h5), .gwy, PNGs; errors against the truth")
    s.add_argument("--out", help="run file to write (HDF5; never overwritten)")
    s.add_argument("--gwy", help="Gwyddion .gwy export of every channel and the truth")
    s.add_argument("--png-dir", help="folder for the PNGs (height trace/retrace, truth, error, line profile, phase trace)")
    _common(s, b_list=False)
    s.set_defaults(func=cmd_image_scan)

    c = im_sub.add_parser("compare", help="scan the same sample at several B: the Table 4.5 analogue")
    c.add_argument("--out-dir", help="folder for one run file per B (scan_B<B>.h5)")
    c.add_argument("--gwy", action="store_true", help="also a .gwy per B in --out-dir")
    c.add_argument("--png", action="store_true", help="also the PNGs per B in --out-dir")
    _common(c, b_list=True)
    c.set_defaults(func=cmd_image_compare)


def _missing(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def _common(p: argparse.ArgumentParser, b_list: bool) -> None:
    p.add_argument("--sample", default="grating",
                   help="a built-in sample (grating, ...) or a height-map file (.gwy, .gsf, .npy, .npz, text; "
                        "a map without geometry spans --size-um and holds nm); default grating")
    p.add_argument("--channel", metavar="NAME",
                   help="the channel (.gwy/.gsf title) or .npz array of a height-map --sample to scan "
                        "(default: the first height channel / array; the choice is stored in the run file)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing .gwy or PNG (run files: never)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    if b_list:
        p.add_argument("--B", dest="b_values", default="0,2,10", metavar="B,B,...",
                       help="bi-harmonic gains to compare, comma-separated (default 0,2,10)")
    if isinstance(p, Parser):  # added when used: the imaging modules load numpy and numba
        p.defer(lambda parser: _add_generated(parser, b_list))
    else:
        _add_generated(p, b_list)


def _add_generated(p: argparse.ArgumentParser, b_list: bool) -> None:
    from afm_lab.sim.imaging.settings import ScanEntries

    taken = add_param_options(p, ScanEntries, skip=("B",) if b_list else ())
    for name, (option, classes) in sample_options(taken).items():
        p.add_argument(option, dest=f"sample_{name}", default=None, metavar="X", help=_sample_help(name, classes))


def sample_options(taken=()) -> dict[str, tuple[str, list[str]]]:
    """Field name -> (option, the sample kinds that have it) for every field of the
    built-in samples (``SAMPLE_CLASSES``): ``--field-name``, or ``--sample-field-name``
    when a scan option (``taken``) already uses the name."""
    from afm_lab.sim.imaging.samples import SAMPLE_CLASSES

    out: dict[str, tuple[str, list[str]]] = {}
    for kind, cls in SAMPLE_CLASSES.items():
        for f in dataclasses.fields(cls):
            if f.name == "kind" or not f.init:
                continue
            if f.name not in out:
                option = f"--{f.name.replace('_', '-')}"
                out[f.name] = (f"--sample-{f.name.replace('_', '-')}" if f.name in taken else option, [])
            out[f.name][1].append(kind)
    return out


def _sample_help(name: str, kinds: list[str]) -> str:
    """The help of sample option ``name``: its label, then each sample's default and
    limits from the sample's own description ("default: grating 20, step 20; limits:
    grating 0 < x <= 3520 nm, step ..."); one limit when the samples share it."""
    from afm_lab.config.params import description
    from afm_lab.sim.imaging.samples import SAMPLE_CLASSES

    defaults, limits = [], {}
    for kind in kinds:
        d = description(SAMPLE_CLASSES[kind], name)
        defaults.append(f"{kind} {d.format(d.default) or 'unset'}")
        limits[kind] = d.limit_text()
    text = f"{_label(name)}; default: {', '.join(defaults)}"
    if len(set(limits.values())) == 1:
        only = next(iter(limits.values()))
        return text + (f"; limits: {only}" if only else "")
    return text + "; limits: " + ", ".join(f"{k} {v or 'none'}" for k, v in limits.items())


def _label(name: str) -> str:
    """``step_height_nm`` -> "Step height [nm]" (help text), from the first sample
    that describes the field."""
    from afm_lab.config.params import describe
    from afm_lab.sim.imaging.samples import SAMPLE_CLASSES

    for cls in SAMPLE_CLASSES.values():
        for d in describe(cls):
            if d.name == name:
                return d.label + (f" [{d.unit}]" if d.unit else "")
    return name.replace("_", " ")


def _field_value(cls, name: str, option: str, text: str) -> Any:
    """The value of sample option ``option`` for sample class ``cls``: parsed and checked
    by that sample's own description of the field (SI prefixes, its unit, its limits).
    Raises InputError naming the option."""
    from afm_lab.config.params import description

    try:
        return description(cls, name).parse(text)
    except InputError as err:
        raise InputError(option, text, err.limit) from None


def sample_from_args(args):
    """The sample ``--sample`` and the sample options name. Raises InputError naming the
    option (an option the chosen sample has no field for is refused)."""
    from afm_lab.experiments.imaging import sample_from_spec
    from afm_lab.sim.imaging.samples import SAMPLE_CLASSES

    spec = args.sample
    if spec is None or not str(spec).strip():
        raise InputError("--sample", spec, "a sample name or a height-map file")
    cls = SAMPLE_CLASSES.get(spec)
    fields: dict[str, Any] = {}
    for name, (option, kinds) in sample_options(_scan_option_names()).items():
        text = getattr(args, f"sample_{name}", None)
        if text is None:
            continue
        if cls is None or spec not in kinds:
            what = f"the {spec} sample" if cls is not None else "a height-map file sample"
            raise InputError(option, text, f"an option of the {' / '.join(kinds)} sample, not of {what}")
        fields[name] = _field_value(cls, name, option, text)
    if cls is None:
        return sample_from_spec(spec, channel=args.channel, size_um=args.size_um)
    return sample_from_spec(spec, channel=args.channel, **fields)


def _scan_option_names() -> tuple[str, ...]:
    from afm_lab.config.params import describe
    from afm_lab.sim.imaging.settings import ScanEntries

    return tuple(d.name for d in describe(ScanEntries))


def _entries(args, **overrides):
    from afm_lab.sim.imaging.settings import ScanEntries, check_scan

    return check_scan(params_from_args(args, ScanEntries, **overrides))


def _progress(args, n_lines: int, what: str = "scan"):
    """``on_line`` printing a progress line with an ETA to stderr (none with --json)."""
    if args.json:
        return None
    report = progress_line(f"image {what}")
    every = max(1, math.ceil(n_lines / PROGRESS_LINES))

    def on_line(i: int, result) -> None:
        done = i + 1
        if done % every and done != n_lines:
            return
        eta = result.elapsed_s / done * (n_lines - done)
        report(done / n_lines, f"line {done}/{n_lines}, ETA {eta:.0f} s")

    return on_line


def _fmt(v, spec: str = ".4g") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def cmd_image_scan(args) -> int:
    from afm_lab.experiments.imaging import run_scan

    entries = _entries(args)
    sample = sample_from_args(args)
    for name in ("out", "gwy", "png_dir"):
        if getattr(args, name) is not None and not str(getattr(args, name)).strip():
            raise InputError(f"--{name.replace('_', '-')}", getattr(args, name), "a path (an empty one names none)")
    try:
        with interrupts.sigterm_as_interrupt():  # kill (SIGTERM) keeps the lines done as Ctrl-C does
            report = run_scan(sample, entries, out=args.out, gwy=args.gwy, png_dir=args.png_dir,
                              overwrite=args.overwrite, on_line=_progress(args, entries.lines))
    except KeyboardInterrupt as exc:  # Ctrl-C: the summary of the lines done, the partial file kept
        got = interrupts.details(exc)
        if got is None or got.result is None:
            raise
        report = got.result
    s = report.summary()
    if args.json:
        out = dict(s)
        out.update(status=report.status, model=report.result.model)
        emit_json(out)
    else:
        print(f"{report.status}: {s['lines']}/{entries.lines} lines x {s['pixels']} px of {sample.kind}, "
              f"model {report.result.model}, B = {entries.B:g}, {entries.line_rate_hz:g} Hz, "
              f"{_fmt(s['elapsed_s'], '.3g')} s")
        print(f"height error RMS {_fmt(s['height_error_rms_nm'])} nm, at edges {_fmt(s['edge_error_rms_nm'])} nm; "
              f"trace-retrace RMS {_fmt(s['trace_retrace_rms_nm'])} nm; "
              f"sharpness radius {_fmt(s['sharpness_radius'], '.5f')}")
        for f in s["files"]:
            partial = report.status != "completed" and f == report.run_path
            print(f"kept the partial run file {f}" if partial else f"wrote {f}")
    return 0 if report.status == "completed" else 130


def cmd_image_compare(args) -> int:
    from afm_lab.config.params import description
    from afm_lab.experiments.imaging import check_b_values, compare_table, run_compare
    from afm_lab.parsing import parse_float_list
    from afm_lab.sim.imaging.settings import ScanEntries

    desc = description(ScanEntries, "B")
    b_values = [desc.check(b) for b in parse_float_list(str(args.b_values), "B")]
    entries = _entries(args)
    check_b_values(b_values, entries)
    if len(set(b_values)) != len(b_values):
        raise InputError("B", args.b_values, "different values (one scan and one run file per B)")
    if args.out_dir is not None and not str(args.out_dir).strip():
        raise InputError("--out-dir", args.out_dir, "a folder path (an empty one names none)")
    if (args.gwy or args.png) and args.out_dir is None:
        raise InputError("--out-dir", None, "a folder for the .gwy / PNG files (--gwy, --png)")
    sample = sample_from_args(args)
    on_line = None
    if not args.json:
        report = progress_line("image compare")
        n = len(b_values) * entries.lines
        every = max(1, math.ceil(n / PROGRESS_LINES))

        def on_line(k: int, i: int, result) -> None:
            done = k * entries.lines + i + 1
            if done % every == 0 or done == n:
                eta = result.elapsed_s / (i + 1) * (n - done)
                report(done / n, f"B = {b_values[k]:g}: line {i + 1}/{entries.lines}, ETA {eta:.0f} s")

    try:
        with interrupts.sigterm_as_interrupt():  # kill (SIGTERM) keeps the lines done as Ctrl-C does
            rows = run_compare(sample, entries, b_values, out_dir=args.out_dir, gwy=args.gwy, png=args.png,
                               overwrite=args.overwrite, on_line=on_line)
    except KeyboardInterrupt as exc:  # Ctrl-C: the rows so far, the partial file kept
        got = interrupts.details(exc)
        if got is None or not isinstance(got.result, list):
            raise
        rows = got.result
    files = [f for row in rows for f in row["files"]]
    if args.json:
        emit_json({"rows": rows, "files": files})
    else:
        print(compare_table(rows))
        for f in files:
            print(f"wrote {f}")
    complete = len(rows) == len(b_values) and all(r["lines"] == entries.lines for r in rows)
    return 0 if complete else 130
