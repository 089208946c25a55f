"""Simulation studies of the Studies panel as plain data, computed in a child process.

``compute_study(spec, report, publish, cancel)`` runs one study (sweep, branches,
sensitivity, step, peak) on the physics core and returns ``Curve`` objects: arrays,
labels and a look given as plain data (``style["style"]`` is ``"solid"``, ``"dash"`` or
``"dot"``; the GUI maps it to its pens). No Qt here.

``run_in_process(spec, report, publish, cancel, name=...)`` runs ``compute_study`` in ONE
spawned child process and relays its progress and partial curves, in order, to the
caller's ``report`` / ``publish``: the Python glue between the numba kernels takes the GIL
all the time, and inside the GUI process that stalls the Z loop thread. The caller's
``cancel`` (a ``threading.Event``) is passed on to the child; a child that dies raises
``StudyProcessError`` (one line naming the study), never a hang.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from afm_lab.config.params import param
from afm_lab.errors import Cancelled, InputError, InstrumentError
from afm_lab.parsing import parse_float_list, parse_range
from afm_lab.sim.physics import studies
from afm_lab.sim.physics.drives import check_b
from afm_lab.sim.physics.linear import free_amplitude_norm
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.steady import check_beta, check_xs

#: Frequency step of the peak-sensitivity search (as in ``afm_lab.sim.physics.figures`` Fig. 4.7).
PEAK_BETA_STEP = 0.004
#: Default step in xs of the sensitivity, step and peak studies (x A0).
DEFAULT_DXS = studies.PEAK_DXS
#: Seconds a cancelled child gets to stop at its next cancel check before it is terminated.
CANCEL_GRACE_S = 3.0
#: How often the relay looks at the cancel flag and the child's health (s).
POLL_S = 0.1
#: Upper bound of progress messages per second from the child (the GUI shows 20 Hz at most).
PROGRESS_HZ = 20.0
#: Nice value of the study process: the GUI process (its Z loop) preempts it on busy cores.
STUDY_PROCESS_NICE = 5


_MODEL = CantileverModel()


@dataclass(frozen=True)
class StudyEntries:
    """Descriptions of the Studies panel's entries (``afm_lab.config.params``): its fields
    are generated from them. The limits are the sim module's (``validate_spec`` raises
    InputError naming the field); the descriptions carry defaults, units and help."""

    q: float = param(_MODEL.q, unit="", label="Q", help="quality factor Q", step=1.0)
    free_amplitude_nm: float = param(_MODEL.free_amplitude_nm, unit="nm", label="A0", help="free amplitude A0")
    xs: tuple = param((0.4,), unit="x A0", label="xs", kind="floats",
                      help="tip-sample distances in free amplitudes, comma-separated (each > 0)")
    B: tuple = param((0.0,), unit="", label="B", kind="floats",
                     help="bi-harmonic gains B, comma-separated (|B| < 3Q/4)")
    beta: str = param("0.9:1.1:0.002", unit="", label="beta",
                      help="drive frequency / resonance: START:STOP:STEP or one value")
    beta_step: float = param(1.0, unit="", label="beta (step)", help="drive frequency / resonance of the step response",
                             step=0.01)
    dxs: float = param(DEFAULT_DXS, unit="x A0", label="dxs", help="step in xs (negative: the sample rises)")


@dataclass
class Curve:
    """One plotted curve and a one-line summary for the results table.

    ``style``: ``"style"`` (``"solid"``, ``"dash"``, ``"dot"``), ``"points_only"`` (bool),
    ``"symbol"`` (a marker name); missing keys mean a solid line."""

    label: str
    x: np.ndarray
    y: np.ndarray
    x_name: str
    y_name: str
    summary: str = ""
    style: dict = field(default_factory=dict)


@dataclass
class StudySpec:
    """A validated request: what to run, with parsed values."""

    study: str
    model: CantileverModel
    xs_values: list[float]
    B_values: list[float]
    betas: np.ndarray
    direction: str
    dxs: float
    beta_step: float
    free: bool

    def n_tasks(self) -> int:
        """Number of study calls (progress is shared evenly among them)."""
        n = len(self.xs_values) * len(self.B_values)
        if self.study == "sensitivity" and self.betas.size > 1:
            n *= self.betas.size
        return n


class StudyProcessError(InstrumentError):
    """The study's child process ended without a result (killed, crashed) or raised an
    unexpected error; one line naming the study."""


def validate_spec(values: dict) -> StudySpec:
    """Parse and check the panel's entries (``q``, ``free_amplitude_nm``, ``xs``, ``B``,
    ``beta``, ``beta_step``, ``dxs``, ``study``, ``direction``, ``free``) with the sim
    module's own checks. Raises InputError naming the field."""
    model = CantileverModel(q=values["q"], free_amplitude_nm=values["free_amplitude_nm"])
    xs_values = parse_float_list(values["xs"], "xs", "x A0")  # SI prefixes as in every entry
    if not xs_values:
        raise InputError("xs", values["xs"], "one or more xs > 0, comma-separated")
    for xs in xs_values:
        check_xs(xs)
    b_values = parse_float_list(values["B"], "B", "")
    if not b_values:
        raise InputError("B", values["B"], "one or more B values, comma-separated")
    for b in b_values:
        check_b(b, model.q)
    study = values["study"]
    betas = studies.check_betas(parse_range(values["beta"], "beta"))
    beta_step = check_beta(values["beta_step"], "beta_step")
    dxs = values["dxs"]
    if study in ("sensitivity", "step", "peak"):
        if dxs == 0:
            raise InputError("dxs", dxs, "a non-zero step in xs")
        for xs in xs_values:
            if xs + dxs <= 0:
                raise InputError("dxs", dxs, f"xs + dxs > 0 (xs = {xs:g})")
    return StudySpec(study, model, xs_values, b_values, betas, values["direction"], dxs, beta_step,
                     bool(values.get("free")))


def compute_study(spec: StudySpec, report: Callable[[float, str], None], publish: Callable[[list[Curve]], None],
                  cancel: Any = None) -> list[Curve]:
    """Run the study; ``report(fraction, status)`` gets progress in [0, 1], ``publish``
    the curves so far after each task, ``cancel`` (anything with ``is_set()``) is checked
    between frequency points. Returns the curves; raises Cancelled, InputError."""
    curves: list[Curve] = []
    n = max(1, spec.n_tasks())
    done = [0]

    def sub(fraction: float, status: str = "") -> None:
        report((done[0] + fraction) / n, status)

    model = spec.model
    if spec.study == "sweep":
        if spec.free:
            curves.append(Curve("free response", spec.betas,
                                free_amplitude_norm(spec.betas, model.q, model.drive_amplitude_norm),
                                "beta", "A/A0", "linear cantilever, no tip-sample force", {"style": "dot"}))
        for b in spec.B_values:
            for xs in spec.xs_values:
                directions = ["forward", "reverse"] if spec.direction == "forward + reverse" else [spec.direction]
                for k, direction in enumerate(directions):
                    def part(f, status="", k=k, m=len(directions)):
                        sub((k + f) / m, status)

                    r = studies.amplitude_sweep(model, spec.betas, xs, b, direction, progress=part, cancel=cancel)
                    for seg in ("forward", "reverse"):
                        bx, amp, _ = r.segment_arrays(seg)
                        if bx.size:
                            summary = _branch_summary(seg, r.drop_beta if seg == "forward" else r.jump_beta)
                            curves.append(Curve(f"xs={xs:g} B={b:g} {seg}", bx, amp, "beta", "A/A0", summary,
                                                {"style": "solid" if seg == "forward" else "dash"}))
                done[0] += 1
                publish(list(curves))
    elif spec.study == "branches":
        lo, hi = float(np.min(spec.betas)), float(np.max(spec.betas))
        if not hi > lo:
            raise InputError("beta", f"{lo:g}", "a range START:STOP (the continuation runs from START to STOP)")
        for b in spec.B_values:
            for xs in spec.xs_values:
                br = studies.continue_branch(model, "beta", lo, hi, xs_norm=xs, B=b, progress=sub, cancel=cancel)
                curves += branch_curves(br)
                done[0] += 1
                publish(list(curves))
    elif spec.study == "sensitivity":
        by_xs = spec.betas.size == 1 and len(spec.xs_values) > 1
        if by_xs:
            beta = float(spec.betas[0])
            for b in spec.B_values:
                s_vals = []
                for xs in spec.xs_values:
                    s_vals.append(studies.sensitivity(model, beta, xs, spec.dxs, b, progress=sub,
                                                      cancel=cancel).sensitivity)
                    done[0] += 1
                    partial = curves + [Curve(f"B/Q={b / model.q:g} (B={b:g})", np.array(spec.xs_values[: len(s_vals)]),
                                              np.array(s_vals), "xs", "S")]
                    publish(partial)
                curves.append(Curve(f"B/Q={b / model.q:g} (B={b:g})", np.array(spec.xs_values), np.array(s_vals),
                                    "xs", "S", f"beta = {beta:g}, max S = {max(s_vals):.4g}"))
        else:
            for b in spec.B_values:
                for xs in spec.xs_values:
                    s_vals = []
                    for beta in spec.betas:
                        s_vals.append(studies.sensitivity(model, float(beta), xs, spec.dxs, b, progress=sub,
                                                          cancel=cancel).sensitivity)
                        done[0] += 1
                        publish(curves + [Curve(f"xs={xs:g} B={b:g}", spec.betas[: len(s_vals)],
                                                np.array(s_vals), "beta", "S")])
                    curves.append(Curve(f"xs={xs:g} B={b:g}", spec.betas, np.array(s_vals), "beta", "S",
                                        f"max S = {max(s_vals):.4g}"))
    elif spec.study == "step":
        for b in spec.B_values:
            for xs in spec.xs_values:
                r = studies.step_response(model, spec.beta_step, xs, spec.dxs, b, progress=sub, cancel=cancel)
                curves.append(Curve(f"xs={xs:g}->{xs + spec.dxs:g} B={b:g} beta={spec.beta_step:g}",
                                    r.period_tau, r.period_amplitude, "tau", "A/A0 per period",
                                    f"S = {r.sensitivity:.4g}, settling {r.settling_tau:.0f} tau "
                                    f"({r.settling_periods} periods)"))
                done[0] += 1
                publish(list(curves))
    elif spec.study == "peak":
        for b in spec.B_values:
            s_vals, xs_done = [], []
            for xs in spec.xs_values:
                p = studies.peak_sensitivity_point(model, xs, b, dxs=spec.dxs, beta_step=PEAK_BETA_STEP,
                                                   progress=sub, cancel=cancel)
                done[0] += 1
                if p.sensitivity is not None:
                    s_vals.append(p.sensitivity)
                    xs_done.append(xs)
                publish(curves + [Curve(f"B={b:g}", np.array(xs_done), np.array(s_vals), "xs", "peak S")])
            curves.append(Curve(f"B={b:g}", np.array(xs_done), np.array(s_vals), "xs", "peak S",
                                f"{len(s_vals)} of {len(spec.xs_values)} distances have a drop"))
    else:
        raise InputError("study", spec.study, "one of sweep, branches, sensitivity, step, peak")
    report(1.0, f"{len(curves)} curves")
    return curves


def branch_curves(br) -> list[Curve]:
    """Curves of a continued branch: stable parts solid, unstable dashed, folds as points."""
    name = f"xs={br.xs:g} B={br.B:g}"
    curves = []
    for k, (stable, v, a) in enumerate(br.segments()):
        kind = "stable" if stable else "unstable"
        curves.append(Curve(f"{name} {kind} #{k + 1}", v, a, "beta", "A/A0",
                            f"{len(v)} orbits, |mu|max {'< 1' if stable else '> 1'}",
                            {"style": "solid" if stable else "dash"}))
    if br.folds:
        text = ", ".join(f"{f.kind} {f.beta:.4f}" for f in br.folds)
        curves.append(Curve(f"{name} folds", np.array([f.beta for f in br.folds]),
                            np.array([f.amplitude for f in br.folds]), "beta", "A/A0", f"folds: {text}",
                            {"points_only": True, "symbol": "t"}))
    if br.period_doublings:
        curves.append(Curve(f"{name} period doublings", np.array([p.beta for p in br.period_doublings]),
                            np.array([p.amplitude for p in br.period_doublings]), "beta", "A/A0",
                            f"{len(br.period_doublings)} period doubling(s)", {"points_only": True, "symbol": "s"}))
    if br.failure is not None:
        curves[-1].summary += f"; Newton failed at beta={br.failure['beta']:.4f}"
    return curves


def _branch_summary(segment: str, beta) -> str:
    what = "drop" if segment == "forward" else "jump"
    return f"{what} at beta = {beta:.4f}" if beta is not None else f"no {what} in the range"


# -- the child process --

class _ChildCancel:
    """The child's cancel flag: the parent's event, or the parent gone (an orphan stops)."""

    def __init__(self, event, parent_pid: int) -> None:
        self._event = event
        self._parent_pid = parent_pid

    def is_set(self) -> bool:
        return self._event.is_set() or os.getppid() != self._parent_pid


def _child_main(spec: StudySpec, conn, cancel_event, parent_pid: int) -> None:
    """Entry point of the study process: messages ``(kind, ...)`` on ``conn`` in order."""
    try:
        os.nice(STUDY_PROCESS_NICE)
    except (AttributeError, OSError):  # not allowed or not POSIX: keep the default
        pass
    conn.send(("started", os.getpid()))
    pending: list[tuple | None] = [None]
    last = [0.0]

    def flush() -> None:
        if pending[0] is not None:
            conn.send(pending[0])
            pending[0] = None

    def report(fraction: float, status: str = "") -> None:
        pending[0] = ("progress", float(fraction), str(status))
        now = time.monotonic()
        if now - last[0] >= 1.0 / PROGRESS_HZ:
            last[0] = now
            flush()

    def publish(curves: list[Curve]) -> None:
        flush()  # progress first: the messages keep the order of the calls
        conn.send(("partial", curves))

    try:
        try:
            result = compute_study(spec, report, publish, _ChildCancel(cancel_event, parent_pid))
            flush()
            conn.send(("done", result))
        except Cancelled as exc:
            conn.send(("cancelled", str(exc)))
        except InputError as exc:  # rebuilt in the parent (an InputError does not pickle)
            conn.send(("input_error", exc.field, exc.value, exc.limit, exc.detail))
        except Exception as exc:  # noqa: BLE001 - reported to the parent as one line
            conn.send(("error", type(exc).__name__, " ".join(str(exc).split())))  # one line
    except OSError:  # broken pipe: the parent is gone, nobody to tell
        pass
    finally:
        conn.close()


# -- the relay in the caller's process --

def run_in_process(spec: StudySpec, report: Callable[[float, str], None], publish: Callable[[list[Curve]], None],
                   cancel: threading.Event | None = None, *, name: str = "",
                   on_started: Callable[[int], None] | None = None, grace_s: float = CANCEL_GRACE_S) -> list[Curve]:
    """Run ``compute_study(spec, ...)`` in one spawned child process and relay its
    progress and partial curves, in order, to ``report`` / ``publish`` (called on the
    caller's thread). ``on_started(pid)`` is told the child's process id. ``cancel`` set:
    the child stops at its next cancel check (terminated after ``grace_s`` s) and
    Cancelled is raised. Returns the curves. Raises Cancelled, InputError (the study's
    own), StudyProcessError (the child died or failed). The child never outlives the call.
    """
    what = f"study {name or spec.study}"
    mp = multiprocessing.get_context("spawn")
    reader, writer = mp.Pipe(duplex=False)
    stop = mp.Event()
    proc = mp.Process(target=_child_main, args=(spec, writer, stop, os.getpid()), name=f"afm-lab {what}",
                      daemon=True)  # daemon: ended by multiprocessing if this process exits first
    report(0.0, "starting the study process ...")
    proc.start()
    writer.close()  # the child holds the only writing end: its exit is EOF here
    try:
        return _relay(proc, reader, stop, report, publish, cancel, what, on_started, grace_s)
    finally:
        stop.set()
        reader.close()
        _end(proc, grace_s)


def _relay(proc, reader, stop, report, publish, cancel, what, on_started, grace_s) -> list[Curve]:
    cancel_deadline: float | None = None
    while True:
        if cancel is not None and cancel.is_set() and cancel_deadline is None:
            stop.set()
            cancel_deadline = time.monotonic() + grace_s
        if cancel_deadline is not None and time.monotonic() > cancel_deadline:
            proc.terminate()
            raise Cancelled(f"cancelled by the operator ({what}: the process was ended after {grace_s:g} s)")
        if not reader.poll(POLL_S):
            continue
        try:
            msg = reader.recv()
        except (EOFError, OSError):
            proc.join(1.0)
            if cancel_deadline is not None:
                raise Cancelled("cancelled by the operator") from None
            raise StudyProcessError(f"{what}: the study process ended without a result "
                                    f"(exit code {proc.exitcode})") from None
        kind = msg[0]
        if kind == "progress":
            report(msg[1], msg[2])
        elif kind == "partial":
            publish(msg[1])
        elif kind == "done":
            return msg[1]
        elif kind == "cancelled":
            raise Cancelled(msg[1])
        elif kind == "input_error":
            raise InputError(*msg[1:])
        elif kind == "error":
            raise StudyProcessError(f"{what} failed in the study process: {msg[1]}: {msg[2]}")
        elif kind == "started" and on_started is not None:
            on_started(msg[1])


def _end(proc, grace_s: float) -> None:
    """Join the child; terminate, then kill, one that does not end in time."""
    proc.join(grace_s)
    if proc.is_alive():
        proc.terminate()
        proc.join(2.0)
    if proc.is_alive():
        proc.kill()
        proc.join(2.0)
    if not proc.is_alive():
        proc.close()
