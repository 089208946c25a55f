"""``afm-lab demo`` and the procedures one by one: ``tune``, ``calibrate``, ``approach``,
``freqresp``, ``series``.

Every command runs against the virtual AFM in virtual time (imperfections on as in the
demo, ``--ideal`` to switch them off; ``--seed`` fixes the noise), or with ``--backend
ni|visa --config FILE`` against hardware. Procedures that need an engaged tip (freqresp,
series) approach first on the same rig. Progress goes to stderr; ``--json`` prints one
JSON object on stdout: the procedure's scalar results (the keys of its result object).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from afm_lab.cli.common import emit_json
from afm_lab.config.limits import LAB
from afm_lab.errors import InputError
from afm_lab.parsing import parse_float_list

#: Keys of ``demo --json``.
DEMO_KEYS = ("status", "message", "out", "previous_out", "report_html", "summary_json", "run_files", "elapsed_s",
             "rig_time_s", "f0_hz", "q", "conversion_nm_per_v", "loop_fraction", "drop_freq_hz", "groups")


def register(sub) -> None:
    """Add the experiment subcommands to the afm-lab parser."""
    p = sub.add_parser("demo", help="the whole study against the virtual AFM -> DIR/report.html")
    p.add_argument("--out", required=True,
                   help="output directory (report.html, summary.json, runs/); an earlier demo there is "
                        "renamed to DIR-<timestamp>, never overwritten")
    p.add_argument("--quick", action="store_true", help="smaller sweeps and series (about 1 min)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the virtual AFM")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_demo)

    p = sub.add_parser("tune", help="find the resonance (fit of f0 and Q) and set the drive amplitude")
    _common(p)
    p.add_argument("--nominal-hz", type=float, default=LAB.resonance_hz, help="centre of the sweep (Hz)")
    p.add_argument("--span-hz", type=float, default=20e3, help="width of the coarse sweep (Hz)")
    p.add_argument("--points", type=int, default=21, help="points of the coarse and of the fine sweep")
    p.add_argument("--sweep-drive-v", type=float, default=0.01, help="drive amplitude during the sweep (V)")
    p.add_argument("--target-nm", type=float, default=LAB.free_amplitude_nm, help="requested free amplitude (nm)")
    p.add_argument("--photodiode-nm-per-v", type=float, default=LAB.photodiode_nm_per_v,
                   help="amplitude conversion factor used for --target-nm (nm/V)")
    p.set_defaults(func=_tune)

    p = sub.add_parser("calibrate", help="force calibration: amplitude vs Z, conversion factor nm/V")
    _common(p)
    _drive(p)
    p.add_argument("--ramp-step-nm", type=float, default=1.0, help="Z step of the force curve (nm)")
    p.set_defaults(func=_calibrate)

    p = sub.add_parser("approach", help="coarse/fine approach to a fraction of the free amplitude, then the Z loop")
    _common(p)
    _drive(p)
    _approach_args(p)
    p.set_defaults(func=_approach)

    p = sub.add_parser("freqresp", help="frequency response at held distances (approaches first)")
    _common(p)
    _drive(p)
    _approach_args(p)
    p.add_argument("--start-hz", type=float, default=290e3, help="first frequency (Hz)")
    p.add_argument("--stop-hz", type=float, default=340e3, help="last frequency (Hz)")
    p.add_argument("--step-hz", type=float, default=500.0, help="frequency step (Hz; the thesis uses 100)")
    p.add_argument("--direction", default="up", choices=("up", "down", "up-down"))
    p.add_argument("--B", default="0", help="bi-harmonic B values, comma-separated (eq. 22)")
    p.add_argument("--distances", default=None,
                   help="amplitude fractions the loop sets before each sweep, comma-separated "
                        "(default: the approach's setpoint)")
    p.add_argument("--acquire-cycles", type=int, default=300, help="cycles acquired per frequency")
    p.set_defaults(func=_freqresp)

    p = sub.add_parser("series", help="step-sensitivity series over B/Q with group statistics (approaches first)")
    _common(p)
    _drive(p)
    _approach_args(p)
    p.add_argument("--q", type=float, default=100.0, help="quality factor to convert B/Q to B")
    p.add_argument("--b-over-q", default=",".join(f"{b:g}" for b in LAB.series_b_over_q), help="B/Q values, comma-separated")
    p.add_argument("--repeats", type=int, default=LAB.step_repeats, help="repeats per B/Q")
    p.add_argument("--step-nm", type=float, default=0.75, help="Z step (nm, positive = towards the tip)")
    p.add_argument("--window-cycles", type=int, default=LAB.step_window_cycles,
                   help="cycles averaged before and after the step")
    p.set_defaults(func=_series)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default="sim", choices=("sim", "ni", "visa"), help="instrument backend")
    p.add_argument("--config", default=None, help="rig settings (TOML) for --backend ni|visa")
    p.add_argument("--seed", type=int, default=0, help="sim: noise seed")
    p.add_argument("--ideal", action="store_true", help="sim: imperfections off (noise, drift, creep, quantization)")
    p.add_argument("--run-file", default=None, help="write the run file here (.h5; must not exist)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _drive(p: argparse.ArgumentParser) -> None:
    p.add_argument("--freq-hz", type=float, default=LAB.resonance_hz, help="drive frequency (Hz), from tuning")
    p.add_argument("--drive-v", type=float, default=LAB.drive_v, help="drive amplitude A (V)")


def _approach_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--setpoint", type=float, default=0.8, help="amplitude fraction to stop at")
    p.add_argument("--photodiode-nm-per-v", type=float, default=LAB.photodiode_nm_per_v,
                   help="amplitude conversion factor (nm/V), from calibration")


def _rig(args):
    if args.backend == "sim":
        from afm_lab.experiments.demo import demo_rig

        if args.ideal:
            from afm_lab.instruments.rig import build_sim_rig

            return build_sim_rig(seed=args.seed)
        return demo_rig(args.seed)
    from afm_lab.config.settings import RigSettings, load_rig_settings
    from afm_lab.instruments.rig import build_rig

    settings = load_rig_settings(args.config) if args.config else RigSettings.with_backend(args.backend)
    return build_rig(settings)


def _progress(args, name: str):
    from afm_lab.experiments.demo import terminal_progress

    return terminal_progress()


def _run_path(args, default_name: str):
    if not args.run_file:
        return None
    p = Path(args.run_file)
    if p.exists():
        raise InputError("run-file", str(p), "a file name that does not exist yet", "refusing to overwrite")
    return p


def _finish(args, result, summary: dict) -> int:
    if args.json:
        emit_json(summary)
    else:
        for k, v in summary.items():
            if not isinstance(v, (list, dict)):
                sys.stdout.write(f"{k}: {v}\n")
    return 0 if result.status == "completed" else (130 if result.status == "cancelled" else 1)


def _approach_params(args):
    """The approach the approach/freqresp/series commands run, from their shared options."""
    from afm_lab.experiments.approach import ApproachParams

    return ApproachParams(freq_hz=args.freq_hz, drive_v=args.drive_v, setpoint_fraction=args.setpoint,
                          photodiode_nm_per_v=args.photodiode_nm_per_v)


def _approach_first(args, rig):
    from afm_lab.experiments.approach import Approach

    res = Approach(_approach_params(args)).run(rig, progress=_progress(args, "approach"))
    if not res.completed:
        raise InputError("approach", res.status, "a completed approach before the measurement", res.message)
    return res


def _tune(args) -> int:
    from afm_lab.experiments.tune import Tune, TuneParams

    rig = _rig(args)
    try:
        res = Tune(TuneParams(nominal_hz=args.nominal_hz, span_hz=args.span_hz, coarse_points=args.points,
                              fine_points=args.points, sweep_drive_v=args.sweep_drive_v,
                              target_free_amplitude_nm=args.target_nm,
                              photodiode_nm_per_v=args.photodiode_nm_per_v)).run(
            rig, progress=_progress(args, "tune"), run_path=_run_path(args, "tune"))
        return _finish(args, res, res.summary())
    finally:
        rig.close()


def _calibrate(args) -> int:
    from afm_lab.experiments.calibrate import Calibrate, CalibrateParams

    rig = _rig(args)
    try:
        res = Calibrate(CalibrateParams(freq_hz=args.freq_hz, drive_v=args.drive_v,
                                        ramp_step_nm=args.ramp_step_nm)).run(
            rig, progress=_progress(args, "calibrate"), run_path=_run_path(args, "calibrate"))
        return _finish(args, res, res.summary())
    finally:
        rig.close()


def _approach(args) -> int:
    from afm_lab.experiments.approach import Approach
    from afm_lab.experiments.base import make_safe

    rig = _rig(args)
    try:
        proc = Approach(_approach_params(args))
        res = proc.run(rig, progress=_progress(args, "approach"), run_path=_run_path(args, "approach"))
        make_safe(rig, proc.zloop)  # the command ends: hold Z, drive off
        return _finish(args, res, res.summary())
    finally:
        rig.close()


def _freqresp(args) -> int:
    from afm_lab.experiments.base import make_safe
    from afm_lab.experiments.freqresp import FreqResp, FreqRespParams

    rig = _rig(args)
    b_values = tuple(parse_float_list(args.B, "B"))
    try:
        distances = (tuple(parse_float_list(args.distances, "distances")) if args.distances
                     else (args.setpoint,))

        def params(free_v: float, slope: float) -> FreqRespParams:
            return FreqRespParams(start_hz=args.start_hz, stop_hz=args.stop_hz, step_hz=args.step_hz,
                                  direction=args.direction, drive_v=args.drive_v, B_values=b_values,
                                  setpoint_fractions=distances, reference_hz=args.freq_hz,
                                  free_amplitude_v=free_v, error_per_amplitude=slope,
                                  acquire_cycles=args.acquire_cycles)

        FreqResp(params(1.0, 1.0)).validate(rig)  # refuse bad input before the approach
        appr = _approach_first(args, rig)
        slope = (appr.error_free_v - appr.error_stop_v) / (appr.free_amplitude_v - appr.stop_amplitude_v)
        proc = FreqResp(params(appr.free_amplitude_v, slope))
        res = proc.run(rig, progress=_progress(args, "freqresp"), run_path=_run_path(args, "freqresp"),
                       zloop=appr.zloop)
        make_safe(rig, appr.zloop)
        summary = res.summary()
        summary["curves"] = [c.to_dict() for c in res.curves]
        return _finish(args, res, summary)
    finally:
        rig.close()


def _series(args) -> int:
    from afm_lab.experiments.base import make_safe
    from afm_lab.experiments.series import Series, SeriesParams

    rig = _rig(args)
    try:
        proc = Series(SeriesParams(freq_hz=args.freq_hz, drive_v=args.drive_v, q=args.q,
                                   b_over_q=tuple(parse_float_list(args.b_over_q, "b-over-q")),
                                   repeats=args.repeats, step_nm=args.step_nm, window_cycles=args.window_cycles,
                                   photodiode_nm_per_v=args.photodiode_nm_per_v, save_records=bool(args.run_file)))
        proc.validate(rig)  # refuse bad input before the approach moves anything
        appr = _approach_first(args, rig)
        res = proc.run(rig, progress=_progress(args, "series"), run_path=_run_path(args, "series"), zloop=appr.zloop)
        make_safe(rig, appr.zloop)
        summary = res.summary()
        summary["changes_v"] = res.changes_by_group()
        return _finish(args, res, summary)
    finally:
        rig.close()


def _demo(args) -> int:
    from afm_lab.experiments.demo import run_demo, terminal_progress

    demo = run_demo(args.out, quick=args.quick, seed=args.seed, progress=terminal_progress())
    s = demo.summary
    curves = s.get("frequency_response", {}).get("curves", [])
    out = {
        "status": demo.status,
        "message": demo.message,
        "out": str(Path(args.out)),
        "previous_out": demo.previous_out,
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
    }
    if args.json:
        emit_json(out)
    else:
        sys.stdout.write(f"demo {demo.status}: {demo.report_html}\n")
    return 0 if demo.status == "completed" else (130 if demo.status == "cancelled" else 1)
