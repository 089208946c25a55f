"""Simulation subcommands: ``sweep``, ``branches``, ``sensitivity``, ``step``, ``figures``."""

from __future__ import annotations

import argparse
import logging
import math
import sys

import numpy as np

from afm_lab.cli.common import InvalidValue, checked, emit_json, limit_help, progress_line
from afm_lab.config.limits import SIM_INPUT, SIZES
from afm_lab.errors import InputError
from afm_lab.files import check_new_file, write_atomic
from afm_lab.sim.physics.parallel import SCHEDULER_CONNECT_TIMEOUT_S, SCHEDULER_FORM, check_scheduler_address
from afm_lab.parsing import parse_float_list, parse_range
from afm_lab.sim.physics.params import FORCE_MODELS, CantileverModel
from afm_lab.sim.physics.steady import IntegrationSettings, check_beta, check_xs
from afm_lab.sim.physics.sweep import PEAK_DXS, SWEEP_METHODS
from afm_lab.sim.physics.drives import check_b


#: The checked values of the simulation options (``--help`` shows each limit; the finer
#: lower bounds are the library's: ``IntegrationSettings``, ``check_b``).
Q = checked("q", min=0, min_inclusive=False, max=SIM_INPUT.max_q)
STEPS_PER_PERIOD = checked("steps_per_period", "int", min=SIM_INPUT.min_steps_per_period,
                           max=SIM_INPUT.max_steps_per_period)
TOL = checked("tol", min=0, min_inclusive=False, max=SIZES.max_rel_tol)
MAX_PERIODS = checked("max_periods", "int", min=1, max=SIM_INPUT.max_periods)
BETA = checked("beta", max=SIM_INPUT.max_beta)  # > 0: check_beta
DXS = checked("dxs", min=-SIM_INPUT.max_xs, max=SIM_INPUT.max_xs)
STEP_TAU = checked("step_tau", unit="tau", min=0, max=SIM_INPUT.max_trace_tau)
POST_TAU = checked("post_tau", unit="tau", min=0, min_inclusive=False, max=SIM_INPUT.max_trace_tau)
WORKERS = checked("workers", "int", min=1, max=SIZES.max_workers)
XS_LIMIT = f"a finite xs, 0 < xs <= {SIM_INPUT.max_xs:g} (normalized by A0)"


def _check_xs(xs: float, field: str = "xs") -> float:
    """``check_xs`` and the upper bound of the CLI (``SIM_INPUT.max_xs``)."""
    xs = check_xs(xs)
    if xs > SIM_INPUT.max_xs:
        raise InputError(field, xs, XS_LIMIT)
    return xs


def _check_beta(beta: float, field: str = "beta") -> float:
    beta = check_beta(beta, field)
    if beta > SIM_INPUT.max_beta:
        raise InputError(field, beta, f"a finite beta, 0 < beta <= {SIM_INPUT.max_beta:g}")
    return beta


def _add_common(p: argparse.ArgumentParser, xs_help: str) -> None:
    p.add_argument("--xs", required=True, help=f"{xs_help}; each {XS_LIMIT}")
    p.add_argument("--B", dest="b", type=checked("B"), default=0.0,
                   help="bi-harmonic second-harmonic gain B (|B| < 3Q/4; 0 = single harmonic)")
    p.add_argument("--harmonics", default=None,
                   help="general periodic drive N:AMPLITUDE:PHASE_RAD,... (amplitudes relative to A; "
                        "overrides --B), e.g. 1:1:0,3:0.5:1.57")
    p.add_argument("--force", choices=[k for k in FORCE_MODELS if k != "none"], default="dmt",
                   help="tip-sample force model (default dmt)")
    p.add_argument("--q", type=Q, default=None, help=limit_help("quality factor (default: thesis 100)", Q))
    p.add_argument("--steps-per-period", type=STEPS_PER_PERIOD, default=None,
                   help=limit_help("RK4 steps per drive period", STEPS_PER_PERIOD))
    p.add_argument("--tol", type=TOL, default=None, help=limit_help("steady-state tolerance (normalized by A0)", TOL))
    p.add_argument("--max-periods", type=MAX_PERIODS, default=None,
                   help=limit_help("give up a frequency point after this many periods", MAX_PERIODS))
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _model(args) -> CantileverModel:
    kw = {"force_model": args.force}
    if args.q is not None:
        kw["q"] = args.q
    model = CantileverModel(**kw)
    check_b(args.b, model.q)
    return model


def _harmonics(args, q: float | None = None):
    """Parse --harmonics into a Drive of (n, amplitude, phase_rad) terms (None when not
    given): each N a whole number 1 <= N <= the steps per period / 4 (resolved by the
    integrator), given once; amplitude and phase finite, |amplitude| below the B limit
    3Q/4 of the model (``q``). Raises InputError("harmonics")."""
    if args.harmonics is None:
        return None
    from afm_lab.sim.physics.drives import Drive, b_limit
    from afm_lab.sim.physics.params import THESIS_MODEL

    amp_limit = b_limit(THESIS_MODEL.q if q is None else q)
    n_max = (args.steps_per_period or IntegrationSettings().steps_per_period) // 4
    rule = (f"N:AMPLITUDE:PHASE_RAD terms, each N a whole number 1 <= N <= {n_max} given once, "
            f"|AMPLITUDE| < {amp_limit:g}, PHASE_RAD finite")
    terms = []
    seen: set[int] = set()
    for part in args.harmonics.split(","):
        fields = part.split(":")
        try:
            if len(fields) != 3:
                raise ValueError
            n, amp, phase = int(fields[0]), float(fields[1]), float(fields[2])
        except ValueError:
            raise InputError("harmonics", part, rule) from None
        if not (1 <= n <= n_max and n not in seen and math.isfinite(amp) and abs(amp) < amp_limit
                and math.isfinite(phase)):
            raise InputError("harmonics", part, rule)
        seen.add(n)
        terms.append((n, amp, phase))
    return Drive.from_list(terms)


def _settings(args) -> IntegrationSettings:
    kw = {}
    if args.steps_per_period is not None:
        kw["steps_per_period"] = args.steps_per_period
    if args.tol is not None:
        kw["tol"] = args.tol
    if args.max_periods is not None:
        kw["max_periods"] = args.max_periods
    return IntegrationSettings(**kw)


def _progress(prefix: str, quiet: bool = False):
    """A progress callback printing a line to stderr at every further 10 %."""
    if quiet:
        return None
    line = progress_line(prefix)
    state = {"next": 0.0}

    def report(fraction: float, status: str = "") -> None:
        if fraction >= state["next"] or fraction >= 1.0:
            state["next"] = fraction + 0.1
            line(fraction, status)

    return report


def _warn_max(hit_betas, label: str) -> None:
    if hit_betas:
        sys.stderr.write(f"afm-lab: warning: {label}: steady state not reached within --max-periods at "
                         f"{len(hit_betas)} point(s), first beta={hit_betas[0]:.4f}\n")


def cmd_sweep(args) -> int:
    from afm_lab.sim.physics import studies

    model = _model(args)
    xs_list = parse_float_list(args.xs, "xs")
    if not xs_list:
        raise InputError("xs", args.xs, "one or more finite xs > 0 (normalized by A0)")
    for xs in xs_list:
        _check_xs(xs)
    betas = parse_range(args.beta, "beta", max_points=SIZES.max_points)
    studies.check_betas(betas)
    for beta in (betas.min(), betas.max()):
        _check_beta(float(beta))
    settings = _settings(args)
    harmonics = _harmonics(args, model.q)
    progress = _progress("sweep", args.quiet)
    if len(xs_list) == 1:
        if args.scheduler is not None or args.workers is not None:  # (an empty --scheduler is refused)
            # One sweep is one task: it runs here, in this process, not on the cluster.
            logging.getLogger("afm_lab.cli").warning(
                "--%s is not used for a single --xs (one sweep runs in this process); give several "
                "comma-separated xs to spread sweeps over %s", "scheduler" if args.scheduler else "workers",
                "the Dask cluster" if args.scheduler else "worker processes")
        results = [studies.amplitude_sweep(model, betas, xs_list[0], args.b, args.direction,
                                           harmonics=harmonics, settings=settings, progress=progress,
                                           method=args.method)]
    else:
        results = studies.amplitude_sweeps(model, betas, xs_list, args.b, args.direction, settings=settings,
                                           harmonics=harmonics, method=args.method,
                                           scheduler=args.scheduler, max_workers=args.workers,
                                           progress=progress)
    for r in results:
        _warn_max(r.hit_max_betas, f"sweep xs={r.xs_norm:g}")
    if args.json:
        if len(results) == 1:
            emit_json(results[0].to_json())
        else:
            keys = ("beta", "amplitude", "amplitude_h1", "drop_beta", "jump_beta", "periods",
                    "hit_max_periods", "last_high_beta", "segment")
            out = {k: [r.to_json()[k] for r in results] for k in keys}
            out.update(xs=xs_list, B=args.b, direction=args.direction, method=args.method)
            emit_json(out)
    else:
        for r in results:
            print(f"xs={r.xs_norm:g} B={r.B:g} {r.direction}: {len(r.beta)} points, "
                  f"drop_beta={r.drop_beta}, jump_beta={r.jump_beta}, periods={r.periods_total}")
            for b, a, h, s in zip(r.beta, r.amplitude, r.amplitude_h1, r.segment):
                print(f"  {s:7s} beta={b:.4f}  A/A0={a:.6f}  A1/A0={h:.6f}")
    return 0


def _parse_lo_hi(text: str, field: str):
    """'LO:HI' -> (lo, hi) with lo < hi; raises InputError."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(field, text, "LO:HI") from None
    if not hi > lo:
        raise InputError(field, text, "LO < HI")
    return lo, hi


def cmd_branches(args) -> int:
    from afm_lab.sim.physics.continuation import continue_branch

    model = _model(args)
    if ":" in args.beta and ":" not in args.xs:
        parameter = "beta"
        lo, hi = _parse_lo_hi(args.beta, "beta")
        _check_beta(lo)
        _check_beta(hi)
        fixed = dict(xs_norm=_check_xs(_one_float(args.xs, "xs")))
    elif ":" in args.xs and ":" not in args.beta:
        parameter = "xs"
        lo, hi = _parse_lo_hi(args.xs, "xs")
        _check_xs(lo)
        _check_xs(hi)
        fixed = dict(beta=_check_beta(_one_float(args.beta, "beta")))
    else:
        raise InputError("beta/xs", f"{args.beta} / {args.xs}", "one of them LO:HI (the continued one), the other one number")
    settings = _settings(args) if (args.steps_per_period or args.tol or args.max_periods) else None
    br = continue_branch(model, parameter, lo, hi, B=args.b, harmonics=_harmonics(args, model.q), settings=settings,
                         progress=_progress("branches", args.quiet), **fixed)
    if br.failure is not None:
        f = br.failure
        sys.stderr.write(f"afm-lab: warning: branches: Newton failed at beta={f['beta']:.6g}, xs={f['xs']:.6g} "
                         f"(residual {f['residual']}); the branch ends there\n")
    if br.branch_jump_flags:
        sys.stderr.write(f"afm-lab: warning: branches: {len(br.branch_jump_flags)} step(s) flagged as a possible "
                         f"branch jump (see branch_jump_flags)\n")
    if args.json:
        emit_json(br.to_json())
    else:
        fixed_txt = f"xs={br.xs:g}" if parameter == "beta" else f"beta={br.beta:g}"
        print(f"{fixed_txt} B={br.B:g}: {len(br.values)} points, {len(br.folds)} fold(s), "
              f"{len(br.period_doublings)} period doubling(s)")
        for f in br.folds:
            print(f"  fold ({f.kind}) beta={f.beta:.6f} xs={f.xs:.6f} A/A0={f.amplitude:.6f}")
        for p in br.period_doublings:
            print(f"  period doubling beta={p.beta:.6f} xs={p.xs:.6f} A/A0={p.amplitude:.6f}")
        for v, a, st, mu in zip(br.values, br.amplitude, br.stable, br.multiplier_max):
            print(f"  {parameter}={v:.6f}  A/A0={a:.6f}  {'stable  ' if st else 'unstable'}  |mu|max={mu:.5f}")
    return 0


def _warn_prep_drop(drop_beta, beta: float) -> None:
    if drop_beta is not None:
        sys.stderr.write(f"afm-lab: warning: the preparing forward sweep fell off the high-amplitude branch "
                         f"at beta={drop_beta:.4f} (< {beta:g}); the result is on the low branch\n")


def _sens_args(args):
    model = _model(args)
    xs = _check_xs(float(_one_float(args.xs, "xs")))
    beta = _check_beta(args.beta)
    return model, xs, beta


def _one_float(text: str, field: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(field, text, "one number") from None
    if not math.isfinite(value):
        raise InputError(field, text, "one finite number")
    return value


def cmd_sensitivity(args) -> int:
    from afm_lab.sim.physics import studies

    model, xs, beta = _sens_args(args)
    res = studies.sensitivity(model, beta, xs, args.dxs, args.b, harmonics=_harmonics(args, model.q),
                              settings=_settings(args),
                              progress=_progress("sensitivity", args.quiet))
    _warn_max([beta] if res.hit_max_periods else [], "sensitivity")
    _warn_prep_drop(res.prep_drop_beta, beta)
    if args.json:
        emit_json(res.to_json())
    else:
        print(f"S={res.sensitivity:.6f}  A_before/A0={res.amplitude_before:.6f}  "
              f"A_after/A0={res.amplitude_after:.6f}")
    return 0


#: Samples of the step trace kept per RK4 step (``step_response``'s default decimation)
#: and bytes per kept sample (tau and x, float64).
TRACE_DECIMATION = 4
TRACE_BYTES_PER_SAMPLE = 16


def _check_trace_size(args, beta: float, settings: IntegrationSettings) -> None:
    """Refuse a step trace whose length (step time + trace after it) or memory is over
    the limits, estimated before anything is integrated. Raises InputError("post_tau")."""
    total_tau = args.step_tau + args.post_tau
    if total_tau > SIM_INPUT.max_trace_tau:
        raise InputError("post_tau", args.post_tau, f"step_tau + post_tau <= {SIM_INPUT.max_trace_tau:g} tau",
                         f"step_tau + post_tau = {total_tau:g}")
    periods = total_tau * beta / (2.0 * math.pi) + 1
    trace_bytes = int(periods * settings.steps_per_period / TRACE_DECIMATION * TRACE_BYTES_PER_SAMPLE)
    if trace_bytes > SIZES.max_array_bytes:
        raise InputError("post_tau", args.post_tau, f"a trace within {SIZES.max_array_bytes} bytes",
                         f"estimated {trace_bytes} bytes at {settings.steps_per_period} steps per period")


def cmd_step(args) -> int:
    from afm_lab.sim.physics import studies

    if args.trace_csv is not None:  # before the integration: a bad (or empty) path is one line
        check_new_file(args.trace_csv, "trace-csv", args.overwrite)
    model, xs, beta = _sens_args(args)
    settings = _settings(args)
    _check_trace_size(args, beta, settings)
    res = studies.step_response(model, beta, xs, args.dxs, args.b, harmonics=_harmonics(args, model.q),
                                settings=settings,
                                step_tau=args.step_tau, post_tau=args.post_tau,
                                progress=_progress("step", args.quiet))
    _warn_max([beta] if res.hit_max_periods else [], "step")
    _warn_prep_drop(res.prep_drop_beta, beta)
    if args.trace_csv is not None:
        data = np.column_stack([res.tau, res.x])
        write_atomic(args.trace_csv, lambda fh: np.savetxt(fh, data, delimiter=",", comments="",
                                                           header="tau (normalized time),x/A0 (deflection)"),
                     mode="w", encoding="utf-8", newline="\n", overwrite=args.overwrite, field="trace-csv")
    if args.json:
        emit_json(res.to_json())
    else:
        print(f"S={res.sensitivity:.6f}  A_before/A0={res.amplitude_before:.6f}  "
              f"A_after/A0={res.amplitude_after:.6f}  settling={res.settling_periods} periods "
              f"({res.settling_tau:.1f} tau)")
    return 0


def cmd_figures(args) -> int:
    from afm_lab.sim.physics.figures import FIGURES, write_figures

    only = None
    if args.only is not None:
        only = [x.strip() for x in args.only.split(",") if x.strip()]
        unknown = [x for x in only if x not in FIGURES]
        if not only or unknown:
            raise InputError("only", args.only, f"comma-separated names among {', '.join(FIGURES)}")
    paths = write_figures(args.out, only=only, scheduler=args.scheduler, max_workers=args.workers,
                          stream=sys.stderr, overwrite=args.overwrite)
    if args.json:
        emit_json({"figures": paths, "out": args.out})
    else:
        for p in paths:
            print(p)
    return 0


def _scheduler(text: str):
    """``--scheduler``: the address checked for its form at parse time (an
    ``InvalidValue`` naming scheduler otherwise, so nothing starts)."""
    try:
        return check_scheduler_address(text)
    except InputError as err:
        return InvalidValue(err)


SCHEDULER_HELP = (f"Dask scheduler address, {SCHEDULER_FORM}; refused (exit 2) when it does not answer "
                  f"within {SCHEDULER_CONNECT_TIMEOUT_S:g} s")


def register(sub) -> None:
    """Add sweep, branches, sensitivity, step and figures to the afm-lab parser."""
    p = sub.add_parser("sweep", help="amplitude response over beta (forward/reverse/both)")
    _add_common(p, "normalized offset(s) xs = gap/A0, comma-separated for several")
    p.add_argument("--beta", default="0.9:1.1:0.001", help="START:STOP:STEP of beta = omega/omega0")
    p.add_argument("--direction", choices=["forward", "reverse", "both"], default="forward")
    p.add_argument("--scheduler", type=_scheduler, default=None, metavar="ADDRESS",
                   help=f"{SCHEDULER_HELP} (used for several xs)")
    p.add_argument("--workers", type=WORKERS, default=None,
                   help=limit_help("local worker processes for several xs", WORKERS))
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--method", choices=list(SWEEP_METHODS), default="shooting",
                   help="shooting: Newton on the period map from the previous orbit (default, faster, same "
                        "branches); integrate: integrate every point to steady state")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("branches", help="periodic-orbit branches by continuation: stable and unstable, folds")
    _add_common(p, "fixed normalized offset xs, or LO:HI to continue in xs")
    p.add_argument("--beta", default="0.9:1.8", help="LO:HI of beta to continue in, or one beta with --xs LO:HI")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_branches)

    for name, helptext, func in (("sensitivity", "sensitivity S (eq. 14) by a step in xs", cmd_sensitivity),
                                 ("step", "time history of a step in sample height (Fig 4.6)", cmd_step)):
        p = sub.add_parser(name, help=helptext)
        _add_common(p, "normalized offset xs = gap/A0 before the step")
        p.add_argument("--beta", type=BETA, default=1.0, help=limit_help("drive frequency beta = omega/omega0", BETA))
        p.add_argument("--dxs", type=DXS, default=-0.1 if name == "sensitivity" else PEAK_DXS,
                       help=limit_help("step in xs (negative: sample rises towards the tip)", DXS))
        p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
        if name == "step":
            p.add_argument("--step-tau", type=STEP_TAU, default=1000.0,
                           help=limit_help("step time in the trace (tau)", STEP_TAU))
            p.add_argument("--post-tau", type=POST_TAU, default=3000.0,
                           help=limit_help("trace length after the step (tau)", POST_TAU))
            p.add_argument("--trace-csv", default=None, help="write the deflection trace to this CSV")
            p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
        p.set_defaults(func=func)

    p = sub.add_parser("figures", help="write thesis figures 3.6-4.7 and the fold map (PNG + CSV)")
    p.add_argument("--out", required=True, help="output directory (claimed for the run: one writer at a time)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files in --out (each atomically)")
    p.add_argument("--only", default=None, help="comma-separated figure numbers (or folds), e.g. 3.6,4.6,folds")
    p.add_argument("--scheduler", type=_scheduler, default=None, metavar="ADDRESS", help=SCHEDULER_HELP)
    p.add_argument("--workers", type=WORKERS, default=None, help=limit_help("local worker processes", WORKERS))
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=cmd_figures)
