"""``afm-lab demo`` and the procedures one by one: ``tune``, ``calibrate``, ``approach``,
``freqresp``, ``series``.

Every command runs against the virtual AFM in virtual time (imperfections on as in the
demo, ``--ideal`` to switch them off; ``--seed`` fixes the noise), or with ``--backend
ni|visa --config FILE`` against hardware. Procedures that need an engaged tip (freqresp,
series) approach first on the same rig. Progress goes to stderr; ``--json`` prints one
JSON object on stdout: the procedure's scalar results (the keys of its result object).

Safe state. ``--safe-state hold|withdraw`` (default the rig's ``[rig] safe_state``,
``withdraw``) is what a failed or cancelled procedure leaves and what every command does
when it ends (``experiments.safety.make_safe``): ``hold`` switches the drive off and
keeps Z where it is, ``withdraw`` also retracts Z and backs the positioner off.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from afm_lab.cli.common import (
    SEED,
    Parser,
    add_param_options,
    emit_json,
    limit_help,
    param_type,
    params_from_args,
    rig_settings_from,
)
from afm_lab import interrupts
from afm_lab.config.backends import BACKEND_NAMES
from afm_lab.config.limits import SAFETY
from afm_lab.errors import InputError
from afm_lab.files import RUN_FILE_HINT, check_new_file

#: Keys of ``demo --json``.
DEMO_KEYS = ("status", "message", "out", "report_html", "summary_json", "run_files", "elapsed_s",
             "rig_time_s", "f0_hz", "q", "conversion_nm_per_v", "loop_fraction", "drop_freq_hz", "groups",
             "imaging")


def register(sub) -> None:
    """Add the experiment subcommands to the afm-lab parser."""
    p = sub.add_parser("demo", help="the whole study against the virtual AFM -> DIR/report.html")
    p.add_argument("--out", required=True,
                   help="output directory (report.html, summary.json, runs/), claimed for the run (one writer "
                        "at a time); a folder holding an earlier run's files is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing output file: the earlier run's files in --out, each one when its "
                        "new version is complete (the folder is never removed)")
    p.add_argument("--quick", action="store_true", help="smaller sweeps and series (about 1 min)")
    p.add_argument("--seed", type=SEED, default=0, help=limit_help("noise seed of the virtual AFM", SEED))
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_demo)

    for name, help_text in PROCEDURE_HELP.items():
        p = sub.add_parser(name, help=help_text)
        _common(p)
        if isinstance(p, Parser):  # added when the command is used: the procedures are slow to import
            p.defer(lambda parser, n=name: add_procedure_options(parser, n))
        else:
            add_procedure_options(p, name)
        p.set_defaults(func=_output_checked(_HANDLERS[name]))


#: The procedure commands, in help order.
PROCEDURE_HELP = {
    "tune": "find the resonance (fit of f0 and Q) and set the drive amplitude",
    "calibrate": "force calibration: amplitude vs Z, conversion factor nm/V",
    "approach": "coarse/fine approach to a fraction of the free amplitude, then the Z loop",
    "freqresp": "frequency response at held distances (approaches first)",
    "series": "step-sensitivity series over B/Q with group statistics (approaches first)",
}
#: The approach options of the commands that approach first (freqresp, series); the
#: measurement shares the drive and the conversion factor with it.
APPROACH_FIRST = ("freq_hz", "drive_v", "setpoint_fraction", "photodiode_nm_per_v")
#: Fields a command sets itself instead of taking an option: freqresp's reference is
#: ``--freq-hz`` and the free amplitude and error slope come from its approach; the series
#: keeps its records when there is a run file.
DERIVED = {"freqresp": ("reference_hz", "free_amplitude_v", "error_per_amplitude"),
           "series": ("save_records",)}


def procedure_options(name: str) -> list[tuple[type, tuple[str, ...]]]:
    """(parameter dataclass, fields given as options) of procedure command ``name``, in
    option order. An option shared by two classes (``--drive-v``) comes from the first
    and sets the field of both. Raises KeyError for an unknown command."""
    from afm_lab.config.params import describe
    from afm_lab.experiments.approach import ApproachParams

    if name == "tune":
        from afm_lab.experiments.tune import TuneParams as cls
    elif name == "calibrate":
        from afm_lab.experiments.calibrate import CalibrateParams as cls
    elif name == "approach":
        cls = ApproachParams
    elif name == "freqresp":
        from afm_lab.experiments.freqresp import FreqRespParams as cls
    elif name == "series":
        from afm_lab.experiments.series import SeriesParams as cls
    else:
        raise KeyError(name)
    out: list[tuple[type, tuple[str, ...]]] = []
    taken: set[str] = set()
    if name in ("freqresp", "series"):
        out.append((ApproachParams, APPROACH_FIRST))
        taken.update(APPROACH_FIRST)
    own = tuple(d.name for d in describe(cls) if d.name not in taken and d.name not in DERIVED.get(name, ()))
    out.append((cls, own))
    return out


def add_procedure_options(p: argparse.ArgumentParser, name: str) -> None:
    """Add the options of procedure command ``name``, generated from the parameter
    descriptions (``procedure_options``)."""
    for cls, names in procedure_options(name):
        add_param_options(p, cls, only=names)
    if name == "tune":
        import dataclasses

        from afm_lab.config.params import description
        from afm_lab.experiments.tune import TuneParams

        points = dataclasses.replace(description(TuneParams, "coarse_points"), name="points")
        p.add_argument("--points", type=param_type(points), default=None,
                       help=f"shorthand: sets both --coarse-points and --fine-points; {points.limit_text()}")


def procedure_parser(name: str) -> argparse.ArgumentParser:
    """A stand-alone parser holding only the procedure options of command ``name`` (for
    tests and documentation)."""
    p = argparse.ArgumentParser(prog=f"afm-lab {name}")
    add_procedure_options(p, name)
    return p


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default=None, choices=BACKEND_NAMES,
                   help="instrument backend (default sim; with --config it must be the config's)")
    p.add_argument("--config", default=None, help="rig settings (TOML): instruments, plant, safe state")
    p.add_argument("--seed", type=SEED, default=0, help=limit_help("sim: noise seed", SEED))
    p.add_argument("--ideal", action="store_true", help="sim: imperfections off (noise, drift, creep, quantization)")
    p.add_argument("--run-file", default=None,
                   help="write the run file here (.h5; must not exist: run files are never overwritten)")
    p.add_argument("--safe-state", default=None, choices=SAFETY.safe_states,
                   help="what a failure, a cancel and the end of the command leave: hold (drive off, Z kept) "
                        "or withdraw (also Z retracted, positioner backed off); default the rig's "
                        f"[rig] safe_state ({SAFETY.safe_state})")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _rig(args):
    """The rig: ``--config`` when given (always read; a different ``--backend`` is
    refused), else every instrument on ``--backend`` (sim: the demo's virtual AFM, or
    the ideal one with ``--ideal``)."""
    if args.config is None and args.backend in (None, "sim"):
        from afm_lab.experiments.demo import demo_rig

        if args.ideal:
            from afm_lab.instruments.rig import build_sim_rig

            return build_sim_rig(seed=args.seed)
        return demo_rig(args.seed)
    from afm_lab.instruments.rig import build_rig

    return build_rig(rig_settings_from(args))


def _progress(args, name: str):
    from afm_lab.experiments.demo import terminal_progress

    return terminal_progress()


def _run_path(args, default_name: str):
    if args.run_file is None:  # an empty name is refused below, not ignored
        return None
    return check_new_file(args.run_file, "run-file", hint=RUN_FILE_HINT)


def _output_checked(handler):
    """``handler`` with ``--run-file`` checked first (before the rig is built or anything
    moves): a bad path is one line, exit 2."""
    def run(args) -> int:
        _run_path(args, "")
        return handler(args)

    run.__doc__ = handler.__doc__
    return run


def _finish(args, result, summary: dict, name: str) -> int:
    """Print the result (``--json``: the summary's keys; else the summary lines and the
    labelled rows of ``experiments.result_text``, as the GUI shows them); the exit status."""
    if args.json:
        emit_json(summary)
    else:
        from afm_lab.experiments.result_text import result_rows, result_summary

        for line in result_summary(name, result):
            sys.stdout.write(f"{line}\n")
        for row in result_rows(name, summary):
            sys.stdout.write(f"  {row.label}: {row.text}\n")
    return 0 if result.status == "completed" else (130 if result.status == "cancelled" else 1)


def _run(args, proc, rig, name: str, **kw):
    """``proc.run(rig, ...)`` with the command's progress and safe state; a Ctrl-C still
    prints the partial result (status ``cancelled``) with ``--json`` before it goes on up
    to ``main`` (one line, exit 130)."""
    try:
        return proc.run(rig, progress=_progress(args, name), safe_state=args.safe_state, **kw)
    except KeyboardInterrupt as exc:
        got = interrupts.details(exc)
        if args.json and got is not None and got.result is not None:
            emit_json({**got.result.summary(), "end_state": got.safe_state})
        raise


def _shared_writer(args, proc, rig, run_path):
    """The run file of a command that approaches first, open from the start so the
    approach's trace is in it (and in its journal) too; None without ``--run-file``."""
    return proc.open_writer(rig, run_path) if run_path is not None else None


def _keep_partial(writer) -> None:
    """A shared run file still open when the command ends early: keep the ``.part`` and
    its journal for ``afm-lab runs recover``."""
    if writer is not None and writer.is_open:
        writer.keep_partial_on_abort = True
        writer.abort()


def _end_safe(args, rig, zloop=None) -> dict:
    """The command ends: put the rig in the chosen safe state (``--safe-state``, default
    the rig's) with ``zloop`` stopped first; what was done is the JSON's ``end_state``
    (``safe_state`` there is what a failure or cancel did, empty when completed)."""
    from afm_lab.experiments.safety import make_safe

    return make_safe(rig, zloop, args.safe_state)


def _approach_params(args):
    """The approach the approach/freqresp/series commands run, from their options."""
    from afm_lab.experiments.approach import ApproachParams

    return params_from_args(args, ApproachParams)


def _validate_approach(args, rig) -> None:
    """The approach's checks (its fields, then those that depend on the rig)."""
    from afm_lab.experiments.approach import Approach

    Approach(_approach_params(args)).validate(rig)


def _approach_first(args, rig, writer=None):
    """The approach before a measurement, into the measurement's run file (``writer``,
    left open for it) when there is one."""
    from afm_lab.experiments.approach import Approach

    res = _run(args, Approach(_approach_params(args)), rig, "approach", writer=writer, keep_open=True)
    if not res.completed:
        raise InputError("approach", res.status, "a completed approach before the measurement", res.message)
    return res


def _tune(args) -> int:
    from afm_lab.experiments.tune import Tune, TuneParams

    points = {} if args.points is None else {"coarse_points": args.points, "fine_points": args.points}
    params = params_from_args(args, TuneParams, **points)
    rig = _rig(args)
    try:
        res = _run(args, Tune(params), rig, "tune", run_path=_run_path(args, "tune"))
        end = _end_safe(args, rig)
        return _finish(args, res, {**res.summary(), "end_state": end}, "tune")
    finally:
        rig.close()


def _calibrate(args) -> int:
    from afm_lab.experiments.calibrate import Calibrate, CalibrateParams

    params = params_from_args(args, CalibrateParams)
    rig = _rig(args)
    try:
        res = _run(args, Calibrate(params), rig, "calibrate", run_path=_run_path(args, "calibrate"))
        end = _end_safe(args, rig)
        return _finish(args, res, {**res.summary(), "end_state": end}, "calibrate")
    finally:
        rig.close()


def _approach(args) -> int:
    from afm_lab.experiments.approach import Approach

    params = _approach_params(args)
    rig = _rig(args)
    try:
        proc = Approach(params)
        res = _run(args, proc, rig, "approach", run_path=_run_path(args, "approach"))
        end = _end_safe(args, rig, proc.zloop)
        return _finish(args, res, {**res.summary(), "end_state": end}, "approach")
    finally:
        rig.close()


def _freqresp(args) -> int:
    from afm_lab.experiments.freqresp import FreqResp, FreqRespParams

    # Without distances the loop sets the approach's setpoint before the sweep.
    distances = params_from_args(args, FreqRespParams).setpoint_fractions or (args.setpoint_fraction,)

    def params(free_v: float, slope: float) -> FreqRespParams:
        return params_from_args(args, FreqRespParams, setpoint_fractions=distances, reference_hz=args.freq_hz,
                                drive_v=args.drive_v, free_amplitude_v=free_v, error_per_amplitude=slope)

    rig = _rig(args)
    writer = None
    try:
        _validate_approach(args, rig)  # refuse bad input before the approach moves anything
        first = FreqResp(params(1.0, 1.0))
        first.validate(rig)
        writer = _shared_writer(args, first, rig, _run_path(args, "freqresp"))
        appr = _approach_first(args, rig, writer)
        slope = (appr.error_free_v - appr.error_stop_v) / (appr.free_amplitude_v - appr.stop_amplitude_v)
        proc = FreqResp(params(appr.free_amplitude_v, slope))
        res = _run(args, proc, rig, "freqresp", writer=writer, zloop=appr.zloop)
        end = _end_safe(args, rig, appr.zloop)
        summary = {**res.summary(), "end_state": end}
        summary["curves"] = [c.to_dict() for c in res.curves]
        return _finish(args, res, summary, "freqresp")
    finally:
        _keep_partial(writer)
        rig.close()


def _series(args) -> int:
    from afm_lab.experiments.series import Series, SeriesParams

    params = params_from_args(args, SeriesParams, save_records=bool(args.run_file))
    rig = _rig(args)
    writer = None
    try:
        proc = Series(params)
        _validate_approach(args, rig)  # refuse bad input before the approach moves anything
        proc.validate(rig)
        writer = _shared_writer(args, proc, rig, _run_path(args, "series"))
        appr = _approach_first(args, rig, writer)
        res = _run(args, proc, rig, "series", writer=writer, zloop=appr.zloop)
        end = _end_safe(args, rig, appr.zloop)
        summary = {**res.summary(), "end_state": end}
        summary["changes_v"] = res.changes_by_group()
        return _finish(args, res, summary, "series")
    finally:
        _keep_partial(writer)
        rig.close()


_HANDLERS = {"tune": _tune, "calibrate": _calibrate, "approach": _approach, "freqresp": _freqresp, "series": _series}


def _demo(args) -> int:
    from afm_lab.experiments.demo import run_demo, terminal_progress

    demo = run_demo(args.out, quick=args.quick, seed=args.seed, progress=terminal_progress(),
                    overwrite=args.overwrite)
    s = demo.summary
    curves = s.get("frequency_response", {}).get("curves", [])
    out = {
        "status": demo.status,
        "message": demo.message,
        "out": str(Path(args.out)),
        "report_html": demo.report_html,
        "summary_json": demo.summary_json,
        "run_files": demo.run_files,
        "elapsed_s": demo.elapsed_s,
        "rig_time_s": demo.rig_time_s,
        "f0_hz": s.get("resonance", {}).get("f0_hz"),
        "q": s.get("resonance", {}).get("q"),
        "conversion_nm_per_v": s.get("calibration", {}).get("conversion_nm_per_v"),
        "loop_fraction": s.get("approach", {}).get("loop_fraction"),
        "drop_freq_hz": {c["label"]: c["drop_freq_hz"] for c in curves},
        "groups": s.get("sensitivity", {}).get("groups", []),
        # one row per B of the imaging section: the scan's summary keys, B, B/Q
        "imaging": s.get("imaging", {}).get("rows", []),
    }
    if args.json:
        emit_json(out)
    else:
        sys.stdout.write(f"demo {demo.status}: {demo.report_html}\n")
    return 0 if demo.status == "completed" else (130 if demo.status == "cancelled" else 1)
