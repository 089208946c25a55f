"""``afm-lab zloop``: run the Z drift loop (sim, NI or VISA rig, virtual or wall clock).

The rig is ``--backend sim|ni|visa`` (every instrument on that backend, default
resources) or ``--config FILE`` (a rig TOML, ``afm_lab.config.settings``). A simulated rig
is driven and engaged here (``prepare_sim_tapping``); on hardware, including the benchtop
rig ``afm-lab serve-sim`` serves, the loop only reads the error input and writes the Z
output: the drive and the engage are the operator's.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys

from afm_lab.cli.common import SEED, add_param_options, checked, emit_json, limit_help, progress_line, rig_settings_from
from afm_lab.config.backends import BACKEND_NAMES
from afm_lab.config.limits import DAQ_6221, LAB
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.parsing import parse_float_list

#: Keys of ``zloop --json`` (stable: scripts read them); a step adds ``STEP_KEYS``.
#: ``fault``: null, or ``{"type", "message", "tick", "t_s"}``; ``saturation``: ``{"ticks",
#: "fraction", "first_s", "last_s", "longest_s"}`` (ticks at an output limit; times in s
#: since the first tick, first/last null when none): ``ZLoop`` telemetry.
#: ``period_p99_error_ms`` / ``period_max_error_ms``: |start-to-start period - nominal
#: period|, p99 and max over the run (ms). ``thread_priority``: what the loop's thread(s)
#: ran at (``ZLoop.health()``: "caller" on a virtual clock, "normal, 0.1 ms slice, woken
#: on 2 CPUs", "SCHED_FIFO 10", ...), null when the loop's process is gone.
ZLOOP_KEYS = ("error_rms_v", "z_travel_nm", "periods", "overruns", "period_mean_s", "period_p99_s",
              "period_p99_error_ms", "period_max_error_ms", "fault", "saturation", "thread_priority")
STEP_KEYS = ("amplitude_before_v", "amplitude_after_v")

#: The checked values of the plain options (``--help`` shows each limit).
DURATION_S = checked("duration_s", unit="s", min=0, min_inclusive=False, max=LAB.zloop_max_duration_s)
#: Largest drift the CLI accepts (nm/s): 50x the thesis's worst case, to stress the loop.
MAX_DRIFT_NM_PER_S = 10.0
DRIFT_NM_PER_S = checked("drift_nm_per_s", unit="nm/s", min=-MAX_DRIFT_NM_PER_S, max=MAX_DRIFT_NM_PER_S)
STEP_NM = checked("step_nm", unit="nm")  # its range (the output span in nm): checked with the rig
AT_S = checked("at_s", unit="s")
#: An RMS amplitude the error input can read: at most the DAQ's largest input range.
SETPOINT_V = checked("setpoint_v", unit="V", min=0, min_inclusive=False, max=max(DAQ_6221.ai_ranges_v),
                     limit_note="(RMS; the DAQ's largest input range)")
REALTIME_PRIORITY = checked("realtime_priority", "int", min=1, max=99, limit_note="(SCHED_FIFO)")
Z_START_V = checked("z_start_v", unit="V")  # its range (the Z output's): checked with the rig
MAX_SATURATION_S = checked("max_saturation_s", unit="s", min=0, min_inclusive=False)
POLARITY = checked("polarity", "int", choices=(1, -1))


def register(sub) -> None:
    """Add ``zloop`` to the afm-lab parser."""
    p = sub.add_parser("zloop", help="run the Z-piezo drift loop and report its error and timing")
    p.add_argument("--backend", default=None, choices=BACKEND_NAMES,
                   help="every instrument on this backend (default sim; visa: the benchtop AWG, scope and "
                        "DAQ, e.g. afm-lab serve-sim on 127.0.0.1)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="rig TOML ([rig] table: backends, resources, clock, seed, plant) instead of --backend")
    p.add_argument("--clock", default=None, choices=("virtual", "wall"),
                   help="virtual: as fast as the CPU allows; wall: real time (default: virtual for a "
                        "simulated rig, wall on hardware)")
    p.add_argument("--duration-s", type=DURATION_S, default=60.0,
                   help=limit_help("how long to run (s of the chosen clock)", DURATION_S))
    p.add_argument("--drift-nm-per-s", type=DRIFT_NM_PER_S, default=None,
                   help=limit_help("sim: thermal drift, positive = sample towards the tip (nm/s; section 2.4: "
                                   "0.01-0.2; default 0, or the config's [rig.plant] drift_nm_per_s)", DRIFT_NM_PER_S))
    # --kp --ki --num --den --period-s --filter-tau-s --reference-v: from the Z panel's
    # descriptions (zcontrol.settings), added when the command is used (the import is slow).
    p.defer(_add_controller_options)
    p.add_argument("--polarity", type=POLARITY, default=1,
                   help="+1: negative error lowers Z (retracts), the chain's sign; or -1")
    p.add_argument("--open-loop", action="store_true", help="hold the controller (drift is not corrected)")
    p.add_argument("--step-nm", type=STEP_NM, default=None,
                   help="operator Z step (nm, positive = sample towards the tip); for a clean step lower "
                        "the integral gain as the thesis does, e.g. --kp 0 --ki 0.004; |step| within the Z "
                        "output span")
    p.add_argument("--at-s", type=AT_S, default=None,
                   help="when to apply the step (s after the start; the amplitude windows before and after it "
                        "must fit in the run, the error names them; default: half-way)")
    p.add_argument("--setpoint-v", type=SETPOINT_V, default=None,
                   help=limit_help("amplitude setpoint (V RMS) to report amplitudes on hardware (sim knows its own)",
                                   SETPOINT_V))
    p.add_argument("--loop-host", default=LAB.zloop_host, choices=("auto", "process", "thread"),
                   help="wall clock: where the loop ticks: 'process' (its own process, the DAQ opened there), "
                        "'thread' (this process), 'auto' (its own process for the simulated or a VISA DAQ; "
                        f"default {LAB.zloop_host})")
    p.add_argument("--realtime-priority", type=REALTIME_PRIORITY, default=None,
                   help=limit_help("wall clock: run the loop thread at SCHED_FIFO with this priority if allowed",
                                   REALTIME_PRIORITY))
    p.add_argument("--z-start-v", type=Z_START_V, default=None,
                   help="Z command (DAQ volts) the loop takes over from, for a DAQ that cannot read its "
                        "output back (default: the read-back, bumpless)")
    p.add_argument("--seed", type=SEED, default=None,
                   help=limit_help("sim: random seed (default 0, or the config's seed)", SEED))
    p.add_argument("--plant-numerics", default="fast", choices=("fast", "default"),
                   help="sim: 'fast' = FAST_PLANT_NUMERICS (same error trace to ~1e-5 V, ~5x cheaper)")
    p.add_argument("--max-saturation-s", type=MAX_SATURATION_S, default=LAB.zloop_max_saturation_s,
                   help="exit status 1 when Z stays at an output limit longer than this (s, default "
                        f"{LAB.zloop_max_saturation_s:g})")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_zloop)


def _add_controller_options(parser) -> None:
    from afm_lab.zcontrol.settings import ZLoopSettings

    add_param_options(parser, ZLoopSettings)


def _controller(args):
    from afm_lab.zcontrol import ZController, pi_gains_or_default

    kw = dict(filter_tau_s=args.filter_tau_s, reference_v=args.reference_v, polarity=args.polarity)
    if args.num is not None or args.den is not None:
        if args.num is None or args.den is None:
            raise InputError("den" if args.den is None else "num", None, "give both --num and --den")
        if args.kp is not None or args.ki is not None:
            raise InputError("kp", args.kp, "either --kp/--ki or --num/--den, not both")
        return ZController.from_tf(parse_float_list(args.num, "num"), parse_float_list(args.den, "den"),
                                   args.period_s, **kw)
    kp, ki = pi_gains_or_default(args.kp, args.ki, filter_tau_s=args.filter_tau_s)
    return ZController.from_pi(kp, ki, args.period_s, **kw)


#: Plant numerics for long virtual-clock runs: one tail period and a looser settle test
#: (2 pm on a 20 nm orbit). The error trace agrees with the default numerics to ~1e-5 V
#: (tests/test_zcontrol_sim.py) at about a fifth of the cost per 30 ms tick.
FAST_PLANT_NUMERICS = {"tail_periods": 1, "settle_tol_norm": 1e-4}
#: Sim set-up: free amplitude (thesis section 3.3.5: about 24 nm) and the setpoint as a
#: fraction of it.
SIM_FREE_AMPLITUDE_NM = LAB.free_amplitude_nm
SIM_SETPOINT_RATIO = 0.75


def prepare_sim_tapping(rig, free_amplitude_nm: float = SIM_FREE_AMPLITUDE_NM,
                        setpoint_ratio: float = SIM_SETPOINT_RATIO) -> float:
    """Simulated rig only: drive the cantilever at resonance (single harmonic) for
    ``free_amplitude_nm``, engage it at ``setpoint_ratio`` of that amplitude
    (``VirtualAFM.engage``, a test/demo set-up) and make that RMS amplitude the error
    setpoint, so the error reads 0 V. Returns the engaged gap (nm)."""
    from afm_lab.drive.design import design_biharmonic
    from afm_lab.drive.script import burst_script

    if not (0.0 < setpoint_ratio < 1.0):
        raise InputError("setpoint_ratio", setpoint_ratio, "0 < ratio < 1")
    plant = rig.plant
    wf = design_biharmonic(plant.config.resonance_hz, free_amplitude_nm / plant.config.drive_gain_nm_per_v, 0.0,
                           name="zloop_drive")
    gen = rig.generator
    gen.configure(wf.sample_rate_hz, wf.gain_v)
    gen.write_waveform(wf.name, wf.samples_norm)
    gen.write_script(burst_script([wf.name], script_name="zloop"))
    gen.initiate("zloop")
    gap_nm = plant.engage(setpoint_ratio * plant.amplitude_nm())
    plant.error_setpoint_v = plant.rms_amplitude_v()
    return gap_nm


def build_zloop_sim_rig(clock=None, *, drift_nm_per_s: float = 0.0, seed: int = 0, fast_numerics: bool = True,
                        **config):
    """A simulated rig in tapping at the setpoint (``prepare_sim_tapping``), with drift."""
    from afm_lab.instruments.rig import build_sim_rig

    _check_drift(drift_nm_per_s)
    numerics = dict(FAST_PLANT_NUMERICS) if fast_numerics else {}
    numerics.update(config)
    return _engage_with_drift(build_sim_rig(clock=clock, plant=numerics, seed=seed), drift_nm_per_s)


def _check_drift(drift_nm_per_s: float) -> None:
    if not (math.isfinite(drift_nm_per_s) and abs(drift_nm_per_s) <= MAX_DRIFT_NM_PER_S):
        raise InputError("drift_nm_per_s", drift_nm_per_s, f"|drift| <= {MAX_DRIFT_NM_PER_S} nm/s")


def _engage_with_drift(rig, drift_nm_per_s: float):
    """``prepare_sim_tapping`` with the drift held, then the drift from the engaged state
    on; the rig is closed again if that fails."""
    try:
        rig.plant.set_drift_nm_per_s(0.0)
        prepare_sim_tapping(rig)
        rig.plant.set_drift_nm_per_s(drift_nm_per_s)  # drift starts once engaged
    except BaseException:
        rig.close()
        raise
    return rig


def _build_rig(args):
    from afm_lab.clock import VirtualClock, WallClock

    settings = rig_settings_from(args)
    simulated = settings.all_sim
    if simulated:
        clock_name = args.clock or (settings.clock if args.config is not None else "virtual")
        drift = args.drift_nm_per_s
        if drift is None:
            drift = float(settings.plant.get("drift_nm_per_s", 0.0)) if args.config is not None else 0.0
        _check_drift(drift)
    else:
        clock_name = args.clock or "wall"
        if clock_name == "virtual":
            raise InputError("clock", clock_name, "wall on hardware (a non-sim backend runs in real time)")
        if args.drift_nm_per_s is not None:
            raise InputError("drift_nm_per_s", args.drift_nm_per_s,
                             "only on a simulated rig (a served or real plant drifts where it runs)")
    clock = VirtualClock() if clock_name == "virtual" else WallClock()
    if simulated and args.config is None:
        return build_zloop_sim_rig(clock, drift_nm_per_s=drift, seed=args.seed or 0,
                                   fast_numerics=args.plant_numerics == "fast")
    from afm_lab.config.settings import INSTRUMENT_BACKENDS
    from afm_lab.instruments.rig import build_rig

    if simulated:
        if args.seed is not None:
            settings.seed = args.seed
        if args.plant_numerics == "fast":  # the config's own numerics win
            settings.plant = {**FAST_PLANT_NUMERICS, **settings.plant}
        return _engage_with_drift(build_rig(settings, clock=clock), drift)
    for name in INSTRUMENT_BACKENDS:
        inst = getattr(settings, name)
        if inst.backend == "visa":
            # No *RST on open: it would switch the operator's drive off and jump Z.
            inst.options.setdefault("reset", False)
    return build_rig(settings, clock=clock)


#: How far ``--z-start-v`` may be from a working read-back (a few DAQ codes), V.
Z_START_TOLERANCE_V = 2e-3


def _initial_z_v(args, rig) -> float:
    """Where the loop takes Z over: the DAQ's read-back of its present Z output
    (bumpless, ``Rig.z_output_v``), or ``--z-start-v`` when the DAQ cannot tell.
    InputError naming ``--z-start-v`` when it is needed and missing (never an assumed
    0 V), or when it disagrees with a working read-back (a Z jump)."""
    from afm_lab.errors import ReadbackUnavailable

    try:
        present_v = float(rig.z_output_v())
    except ReadbackUnavailable as exc:
        if args.z_start_v is not None:
            return float(args.z_start_v)
        raise InputError("z_start_v", None, "give --z-start-v VOLTS, the Z command in effect (DAQ volts)",
                         f"the DAQ cannot report its present Z output: {exc}") from None
    if args.z_start_v is not None and abs(args.z_start_v - present_v) > Z_START_TOLERANCE_V:
        # A start away from the read-back would be a Z jump on the first tick.
        raise InputError("z_start_v", args.z_start_v, f"the DAQ's read-back {present_v:.4f} V (within "
                         f"{Z_START_TOLERANCE_V * 1e3:g} mV), or leave it out: it is for a DAQ that cannot "
                         "read its output back")
    return present_v


def _setpoint_v(args, rig) -> float | None:
    if args.setpoint_v is not None:
        return args.setpoint_v
    plant = getattr(rig, "plant", None)
    value = getattr(plant, "error_setpoint_v", None) if plant is not None else None
    return None if value is None else float(value)


def _zloop(args: argparse.Namespace) -> int:
    from afm_lab.zcontrol import ProcessZLoop, new_zloop
    from afm_lab.zcontrol.summary import STEP_AFTER_S, STEP_AFTER_START_S, STEP_BEFORE_S, error_around_step

    # duration_s, seed, z_start_v, max_saturation_s, setpoint_v, step_nm: checked by
    # their option types (the Parser refuses a bad one before this runs).
    at_s = None
    if args.step_nm is not None:
        at_s = args.duration_s / 2 if args.at_s is None else args.at_s
        # The amplitudes are means over windows before and after the step: both must fit
        # in the run, refused before it starts, not after it.
        last_s = args.duration_s - (STEP_AFTER_START_S + STEP_AFTER_S)
        if not (math.isfinite(at_s) and STEP_BEFORE_S <= at_s <= last_s):
            raise InputError("at_s", at_s, f"{STEP_BEFORE_S:g} s <= at_s <= duration_s - "
                             f"{STEP_AFTER_START_S + STEP_AFTER_S:g} s ({max(last_s, 0.0):g} s): the "
                             f"amplitude windows before and after the step within the run")
    elif args.at_s is not None:
        raise InputError("at_s", args.at_s, "only with --step-nm")
    controller = _controller(args)
    rig = _build_rig(args)
    try:
        loop = new_zloop(rig, controller, host=args.loop_host, realtime_priority=args.realtime_priority,
                         initial_output_v=_initial_z_v(args, rig))
        logging.getLogger("afm_lab.zcontrol").info(
            "Z loop ticking in %s", f"its own process (pid {loop.process_pid})"
            if isinstance(loop, ProcessZLoop) else "this process")
        if args.step_nm is not None:
            # Refuse a step the output cannot take before anything runs (named in nm, as given).
            try:
                controller.check_step_v(args.step_nm / controller.nm_per_v)
            except LimitExceeded:
                span_nm = abs((controller.output_limits_v[1] - controller.output_limits_v[0]) * controller.nm_per_v)
                raise LimitExceeded("step_nm", args.step_nm, f"|step| <= {span_nm:g} nm (the Z output span)") from None
        if args.open_loop:
            loop.hold()
        report, t0_s = _run(loop, rig, args, at_s)
        result = {
            "error_rms_v": report.error_rms_v,
            "z_travel_nm": report.z_travel_nm,
            "periods": report.ticks,
            "overruns": report.overruns,
            "period_mean_s": report.period_mean_s,
            "period_p99_s": report.period_p99_s,
            "period_p99_error_ms": report.period_p99_error_ms,
            "period_max_error_ms": report.period_max_error_ms,
            "fault": report.fault_info,
            "saturation": report.saturation,
            "thread_priority": _thread_priority(loop),
        }
        if at_s is not None:
            setpoint = _setpoint_v(args, rig)
            if setpoint is None:
                raise InputError("setpoint_v", None, "give --setpoint-v to report amplitudes on hardware")
            if report.fault_info is None:
                around = error_around_step(loop.history(), t0_s + at_s)  # history: clock times
                result["amplitude_before_v"] = around["error_before_v"] + setpoint
                result["amplitude_after_v"] = around["error_after_v"] + setpoint
            else:  # the loop stopped early: the windows around the step may hold no tick
                result["amplitude_before_v"] = result["amplitude_after_v"] = None
    finally:
        rig.close()
    if args.json:
        emit_json(result)
    else:
        for key, value in result.items():
            sys.stdout.write(f"{key}: {value}\n")
    problem = _problem(report, args.max_saturation_s)
    if problem is None:
        return 0
    # The loop logs its fault as an error, shown on stderr: that is the one line, unless
    # the log level hides it.
    if report.fault_info is None or not logging.getLogger("afm_lab.zcontrol").isEnabledFor(logging.ERROR):
        sys.stderr.write(f"afm-lab: zloop: {problem}\n")
    return 1


def _problem(report, max_saturation_s: float) -> str | None:
    """One line for a fault, else for Z at an output limit longer than
    ``max_saturation_s``; None when the run is clean."""
    fault = report.fault_info
    if fault is not None:
        # A dead loop process knows neither its last tick nor its time for sure: null.
        where = ", ".join(part for part in (
            f"tick {fault['tick']}" if fault.get("tick") is not None else "",
            f"t = {fault['t_s']:.3f} s" if fault.get("t_s") is not None else "") if part)
        return f"the loop stopped on a fault{f' at {where}' if where else ''}: {fault['type']}: {fault['message']}"
    sat = report.saturation
    if sat.get("longest_s", 0.0) > max_saturation_s:
        return (f"Z stayed at an output limit for {sat['longest_s']:.3g} s (longer than --max-saturation-s "
                f"{max_saturation_s:g} s; {sat['ticks']} of {report.ticks} ticks at the limit, first at "
                f"{sat['first_s']:.3f} s, last at {sat['last_s']:.3f} s)")
    return None


def _thread_priority(loop) -> str | None:
    """What the loop's threads ran at (``health()["thread_priority"]``), None when its
    process cannot tell any more."""
    from afm_lab.errors import InstrumentError

    try:
        return loop.health().get("thread_priority")
    except InstrumentError:  # LoopProcessError: the process is gone and never told
        return None


def _run(loop, rig, args, at_s):
    """Start the loop on the rig's clock and let ``duration_s`` pass in slices (progress
    on stderr), applying the step at ``at_s``; the clock runs the ticks (the loop's own
    thread on a wall clock, inside these sleeps on a virtual one)."""
    from afm_lab.zcontrol import ProcessZLoop

    progress = progress_line("zloop")
    clock = rig.clock
    t0 = clock.now()
    marks = [(at_s, "step")] if at_s is not None else []
    marks.append((args.duration_s, "end"))
    slice_s = min(1.0, max(args.duration_s / 10, args.period_s))
    remote = isinstance(loop, ProcessZLoop)
    loop.start(enabled=not args.open_loop)
    try:
        for mark_s, what in marks:
            while clock.now() - t0 < mark_s - 1e-12 and loop.running:
                try:
                    clock.sleep_until(min(t0 + mark_s, clock.now() + slice_s))
                except Exception:
                    if loop.fault is None:
                        raise
                    break  # the loop's fault (a virtual clock raises it here): the report has it
                progress(min(1.0, (clock.now() - t0) / args.duration_s), f"t={clock.now() - t0:.1f} s")
                if remote:
                    loop.status()  # kept by the loop: the counts a report gives if its process dies
            if not loop.running:
                break
            if what == "step":
                loop.step_nm(args.step_nm)
    finally:
        report = loop.stop()
    return report, t0
