"""``afm-lab drive design`` and ``afm-lab drive plan`` (drive-signal design, sweep plans)."""

from __future__ import annotations

import argparse
import sys


from afm_lab.cli.common import InvalidValue, add_param_options, checked, emit_json, limit_help, param_type
from afm_lab.config.limits import FGEN_5421, GAMMA_LIMIT, LAB, SIZES, Z_CHAIN
from afm_lab.config.params import DRIVE_FREQ_LIMITS, SweepPlanEntries, describe
from afm_lab.errors import InputError
from afm_lab.files import check_new_file, save_npy

#: The checked values of the drive options (``--help`` shows each limit); a frequency's
#: limits are the sweep plan's descriptions' (``afm_lab.config.params``).
FREQ_HZ = dict(unit="Hz", **DRIVE_FREQ_LIMITS)
#: Memory must hold the switching buffers of the smallest waveform.
MIN_MEMORY_BYTES = FGEN_5421.buffers_for_switching * FGEN_5421.min_waveform_samples * FGEN_5421.bytes_per_sample
MEMORY_BYTES = checked("memory_bytes", "int", unit="bytes", min=MIN_MEMORY_BYTES,
                       max=FGEN_5421.largest_memory_bytes,
                       limit_note=f"({FGEN_5421.buffers_for_switching} records of the minimum "
                                  f"{FGEN_5421.min_waveform_samples} samples .. the largest memory option of the card)")
SAMPLES = checked("samples", "int", min=FGEN_5421.min_waveform_samples,
                  max=FGEN_5421.largest_memory_bytes // FGEN_5421.bytes_per_sample,
                  limit_note=f"(a multiple of {FGEN_5421.waveform_quantum_samples}; two records must fit "
                             "in --memory-bytes)")
FS = checked("fs", unit="S/s", min=FGEN_5421.min_sample_rate_hz, max=FGEN_5421.max_sample_rate_hz,
             limit_note=f"({FGEN_5421.model})")
#: The drive library's names of the values these options give (its errors are
#: reported under the option's name).
LIBRARY_FIELDS = {"n_samples": "samples", "sample_rate_hz": "fs", "memory_samples": "memory_bytes"}
#: Waveform names: what every generator backend accepts (an identifier) and short.
WAVEFORM_NAME_MAX_CHARS = 12


def _opt(parser, name: str, type_fn, text: str, **kw) -> None:
    parser.add_argument(name, type=type_fn, help=limit_help(text, type_fn), **kw)


def check_waveform_name(name: str) -> str:
    """A waveform name every backend stores: a letter, then letters, digits or ``_``,
    at most ``WAVEFORM_NAME_MAX_CHARS`` characters (``NAME_next`` is added for the burst
    script). Raises InputError("name")."""
    ok = (0 < len(name) <= WAVEFORM_NAME_MAX_CHARS and name.isascii() and name.isidentifier()
          and name[0].isalpha())
    if not ok:
        raise InputError("name", name, f"a letter, then letters, digits or _, at most {WAVEFORM_NAME_MAX_CHARS} "
                                       "characters")
    return name

#: Keys of ``drive design --json`` (stable; ``script`` only with --script).
DESIGN_KEYS = ("freq_hz", "freq_error_hz", "cycles", "samples", "peak_v", "gain_v", "max_B")
#: Extra keys of a trajectory design (exact values and the thesis's approximations).
TRAJECTORY_KEYS = ("A_v", "B", "phase1_rad", "phase2_rad", "A_approx_v", "A_approx_force_nN", "B_approx")


def register(sub) -> None:
    """Add ``drive design`` and ``drive plan`` to the afm-lab parser."""
    drive = sub.add_parser("drive", help="design drive waveforms, sweep plans and FGEN scripts")
    drive_sub = drive.add_subparsers(dest="drive_command", metavar="SUBCOMMAND", parser_class=type(drive))
    drive.set_defaults(func=lambda args: (drive.print_help(), 2)[1])

    d = drive_sub.add_parser("design", help="design one drive record (direct A, B or a trajectory K, gamma)")
    _opt(d, "--freq-hz", checked("freq_hz", **FREQ_HZ), "requested drive frequency (Hz)", required=True)
    _opt(d, "--drive-v", checked("drive_v", unit="V", min=0, min_inclusive=False, max=FGEN_5421.output_limit_v),
         "direct design: first-harmonic amplitude A (V)")
    _opt(d, "--B", checked("B"), "direct design: 2nd-harmonic ratio B (eq. 22); 0 = tapping", default=None)
    _opt(d, "--K-nm", checked("K_nm", unit="nm", min=0, min_inclusive=False, max=Z_CHAIN.piezo_extension_nm),
         "trajectory design: free amplitude K (nm, eq. 18)")
    _opt(d, "--gamma", checked("gamma", min=-GAMMA_LIMIT, max=GAMMA_LIMIT, min_inclusive=False, max_inclusive=False),
         "trajectory design: valley parameter", default=0.0)
    # --Q, --k (--k-n-per-m), --drive-gain-nm-per-v: the Drive panel's descriptions
    # (drive.entries), added when the command is used (the drive package is slow to import).
    d.defer(lambda parser: _add_entry_options(parser, CANTILEVER_OPTIONS))
    _opt(d, "--resonance-hz", checked("resonance_hz", **FREQ_HZ), "resonance (default: the drive frequency)",
         default=None)
    _opt(d, "--fs", FS, "sample rate (S/s)", default=FGEN_5421.max_sample_rate_hz)
    _opt(d, "--samples", SAMPLES, "record length N", default=LAB.drive_record_samples)
    d.add_argument("--min-freq-error", action="store_true",
                   help="choose N <= --samples that minimizes the frequency error")
    _opt(d, "--memory-bytes", MEMORY_BYTES, "generator memory (default: the standard 5421's)",
         default=FGEN_5421.memory_bytes)
    _opt(d, "--output-limit-v", checked("output_limit_v", unit="V", min=0, min_inclusive=False,
                                        max=FGEN_5421.output_limit_v, limit_note="(the card's limit)"),
         "peak output limit (V): may lower the card's, not raise it", default=FGEN_5421.output_limit_v)
    d.add_argument("--name", default="drive", type=_waveform_name, help="waveform name (a letter, then letters, "
                   f"digits or _, at most {WAVEFORM_NAME_MAX_CHARS} characters)")
    d.add_argument("--script", action="store_true",
                   help="also emit the burst-switching script (NAME, then NAME_next on each trigger)")
    d.add_argument("--out", default=None, help="write the normalized samples to this .npy file")
    d.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.set_defaults(func=_design)

    p = drive_sub.add_parser("plan", help="plan a frequency sweep (quantized points, settle and acquire times)")
    # The Drive panel's sweep-plan fields come from the same descriptions; here the
    # frequencies are required (no default sweep) and the direction defaults.
    for d in describe(SweepPlanEntries):
        if d.kind == "str":
            p.add_argument(d.option, dest=d.name, type=param_type(d), default=d.default, help=d.help_text())
        else:
            p.add_argument(d.option, dest=d.name, type=param_type(d), required=True,
                           help=f"{d.help} [{d.unit}]; {d.limit_text()}".replace("%", "%%"))
    _opt(p, "--fs", FS, "sample rate (S/s)", default=FGEN_5421.max_sample_rate_hz)
    _opt(p, "--samples", SAMPLES, "record length N", default=LAB.drive_record_samples)
    p.defer(lambda parser: _add_entry_options(parser, ("Q",)))  # the settle time is >= 8Q cycles
    _opt(p, "--memory-bytes", MEMORY_BYTES, "generator memory (default: the standard 5421's)",
         default=FGEN_5421.memory_bytes)
    _opt(p, "--acquire-cycles", checked("acquire_cycles", "int", min=1, max=SIZES.max_count),
         "cycles acquired per point", default=LAB.step_window_cycles)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_plan)


#: Drive-panel entries ``drive design`` takes as options (the others keep the command's
#: own defaults: a required frequency, A or K choosing the design, the full-rate record).
CANTILEVER_OPTIONS = ("Q", "k_n_per_m", "drive_gain_nm_per_v")


def _add_entry_options(parser, names) -> None:
    from afm_lab.drive.entries import DriveEntries

    add_param_options(parser, DriveEntries, only=names)


def _waveform_name(text: str):
    try:
        return check_waveform_name(text)
    except InputError as err:
        return InvalidValue(err)


def _as_option(exc: InputError) -> InputError:
    """``exc`` with a drive-library field renamed to its option (``n_samples`` ->
    ``samples``; ``memory_samples`` -> ``memory_bytes``, value and limit in bytes)."""
    name = LIBRARY_FIELDS.get(exc.field)
    if name is None:
        return exc
    if name == "memory_bytes":
        per = FGEN_5421.bytes_per_sample
        value = exc.value * per if isinstance(exc.value, int) else exc.value
        return type(exc)(name, value, f"{exc.limit} ({per} bytes per sample)", exc.detail)
    return type(exc)(name, exc.value, exc.limit, exc.detail)


def _memory_samples(memory_bytes: int) -> int:
    if memory_bytes <= 0:
        raise InputError("memory_bytes", memory_bytes, "a whole number of bytes > 0")
    return memory_bytes // FGEN_5421.bytes_per_sample


def _print_lines(result: dict) -> None:
    for key, value in result.items():
        if key == "script":
            sys.stdout.write("script:\n" + value)
        else:
            sys.stdout.write(f"{key}: {value}\n")


def _design(args: argparse.Namespace) -> int:
    try:
        return _design_checked(args)
    except InputError as exc:
        raise _as_option(exc) from None


def _design_checked(args: argparse.Namespace) -> int:
    from afm_lab.drive import burst_script, design_biharmonic, design_trajectory

    if args.out is not None:  # before any work: a bad (or empty) path is one line, nothing computed
        check_new_file(args.out, "out", args.overwrite)
    memory = _memory_samples(args.memory_bytes)
    common = dict(
        sample_rate_hz=args.fs, n_samples=args.samples, memory_samples=memory,
        output_limit_v=args.output_limit_v, name=args.name, minimize_freq_error=args.min_freq_error,
    )
    if (args.drive_v is None) == (args.K_nm is None):
        raise InputError("drive", "both" if args.drive_v is not None else "neither",
                         "give either --drive-v [--B] (direct) or --K-nm [--gamma] (trajectory)")
    extra: dict = {}
    if args.K_nm is not None:
        if args.B is not None:
            raise InputError("B", args.B, "not used with --K-nm (B follows from --gamma)")
        design = design_trajectory(
            args.K_nm, args.gamma, args.Q, args.k_n_per_m, args.drive_gain_nm_per_v, args.freq_hz,
            resonance_hz=args.resonance_hz, **common,
        )
        wave = design.waveform
        extra = {key: getattr(design, key) for key in TRAJECTORY_KEYS}
    else:
        wave = design_biharmonic(args.freq_hz, args.drive_v, args.B or 0.0, **common)
    result = {
        "freq_hz": wave.freq_hz,
        "freq_error_hz": wave.freq_error_hz,
        "cycles": wave.cycles,
        "samples": wave.n_samples,
        "peak_v": wave.peak_v,
        "gain_v": wave.gain_v,
        "max_B": wave.max_B,
        **extra,
    }
    if args.script:
        result["script"] = burst_script([wave.name, f"{wave.name}_next"])
    if args.out is not None:
        save_npy(args.out, wave.samples_norm, overwrite=args.overwrite, field="out")
    if args.json:
        emit_json(result)
    else:
        _print_lines(result)
    return 0


def _plan(args: argparse.Namespace) -> int:
    from afm_lab.drive import plan_sweep

    try:
        plan = plan_sweep(
            args.start_hz, args.stop_hz, args.step_hz, args.direction, sample_rate_hz=args.fs,
            n_samples=args.samples, Q=args.Q, memory_samples=_memory_samples(args.memory_bytes),
            acquire_cycles=args.acquire_cycles,
        )
    except InputError as exc:
        raise _as_option(exc) from None
    result = plan.as_dict()
    if args.json:
        emit_json(result)
    else:
        points = result.pop("points")
        _print_lines(result)
        for pt in points:
            sys.stdout.write(
                f"{pt['index']:5d} {pt['leg']:>4} {pt['requested_hz']:.3f} Hz -> {pt['freq_hz']:.3f} Hz "
                f"(error {pt['freq_error_hz']:+.3f} Hz) settle {pt['settle_s']:.6g} s acquire {pt['acquire_s']:.6g} s\n"
            )
    return 0
