"""Procedure results as an operator reads them: labelled rows with units and a short
summary per procedure, from one place (the GUI's results table and summary, the CLI's
human output).

A result key that is one of the procedure's parameters (``setpoint_fraction``,
``freq_hz`` of the calibration) takes its label and unit from the parameter's
description (``afm_lab.config.params``); every other key is described once in
``RESULT_KEYS``. Values are formatted with their unit (``294.900 kHz``, ``555.6 nm``,
``0.025 V``); nested values (the safe state, the frequency-response curves, the series'
groups) become sentences, never ``{}`` or a dict's text. ``--json`` output is not
touched: it keeps the result's own keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from afm_lab.config.params import Param, describe
from afm_lab.config.limits import SAFETY
from afm_lab.zcontrol import z_nm_per_daq_v


@dataclass(frozen=True)
class ResultKey:
    """How a result key is shown: label, unit (``""`` for none) and a one-line help."""

    label: str
    unit: str = ""
    help: str = ""


#: Result keys that are not parameters of the procedure reporting them.
RESULT_KEYS: dict[str, ResultKey] = {
    # every procedure (ProcedureResult)
    "status": ResultKey("status", "", "completed, cancelled or failed"),
    "message": ResultKey("message", "", "why the run ended early"),
    "run_path": ResultKey("run file", "", "the run file written"),
    "elapsed_s": ResultKey("wall time", "s", "wall-clock time of the run"),
    "rig_time_s": ResultKey("rig time", "s", "time on the rig's clock (virtual on the simulator)"),
    "safe_state": ResultKey("safe state", "", "what was done to make the rig safe when the run ended early"),
    "end_state": ResultKey("end state", "", "the safe state the command left the rig in"),
    # tune
    "f0_hz": ResultKey("resonance f0", "Hz", "resonance frequency from the fit"),
    "f0_stderr_hz": ResultKey("f0 standard error", "Hz"),
    "q": ResultKey("quality factor Q", "", "quality factor from the fit"),
    "q_stderr": ResultKey("Q standard error", ""),
    "max_reading_hz": ResultKey("largest reading at", "Hz", "sweep frequency of the largest amplitude"),
    "peak_amplitude_v": ResultKey("peak amplitude (fit)", "V"),
    "drive_v": ResultKey("drive amplitude set", "V", "drive amplitude A set for the free amplitude"),
    "drive_freq_hz": ResultKey("drive frequency set", "Hz"),
    "free_amplitude_v": ResultKey("free amplitude", "V", "amplitude far from the surface"),
    "free_amplitude_nm": ResultKey("free amplitude in nm", "nm", "amplitude far from the surface"),
    "drive_gain_nm_per_v": ResultKey("drive gain", "nm/V", "free amplitude per volt of drive at f0"),
    "span_moves": ResultKey("span moves", "", "times the sweep span moved to find the peak"),
    # calibrate
    "conversion_nm_per_v": ResultKey("amplitude conversion", "nm/V", "nm of amplitude per volt of signal"),
    "slope_v_per_nm": ResultKey("contact slope", "V/nm"),
    "slope_stderr_v_per_nm": ResultKey("slope standard error", "V/nm"),
    "fit_r2": ResultKey("fit R²", ""),
    "fit_points": ResultKey("fit points", ""),
    "contact_z_nm": ResultKey("contact at Z", "nm", "Z extension where the amplitude started to fall"),
    "coarse_moves": ResultKey("coarse moves", "", "positioner moves to find the surface"),
    # approach
    "engaged": ResultKey("engaged", "", "the Z loop holds the amplitude"),
    "stop_amplitude_v": ResultKey("amplitude at the stop", "V"),
    "stop_fraction": ResultKey("stop fraction of free", ""),
    "setpoint_amplitude_v": ResultKey("setpoint amplitude", "V"),
    "loop_amplitude_v": ResultKey("amplitude held by the loop", "V"),
    "loop_fraction": ResultKey("loop fraction of free", ""),
    "reference_v": ResultKey("loop reference", "V", "the error value the Z loop holds"),
    "error_free_v": ResultKey("error signal when free", "V"),
    "error_stop_v": ResultKey("error signal at the stop", "V"),
    "z_stop_nm": ResultKey("Z at the stop", "nm"),
    "z_loop_nm": ResultKey("Z held by the loop", "nm"),
    "coarse_steps": ResultKey("coarse steps", ""),
    "fine_steps": ResultKey("fine steps", ""),
    "positioner_travel_nm": ResultKey("positioner travel", "nm"),
    "probes": ResultKey("probes", "", "amplitude readings made"),
    # frequency response, series
    "curves": ResultKey("curve", "", "one frequency sweep"),
    "groups": ResultKey("group", "", "steps of one B/Q, compared with B = 0"),
    # a simulated scan (experiments.imaging.ScanReport.summary; the Imaging panel)
    "lines": ResultKey("lines scanned", "", "lines done (trace and retrace each)"),
    "pixels": ResultKey("pixels per line", ""),
    "height_error_rms_nm": ResultKey("height error RMS", "nm", "height image minus the truth, mean offset removed"),
    "edge_error_rms_nm": ResultKey("edge error RMS", "nm", "the height error at the sample's edges"),
    "trace_retrace_rms_nm": ResultKey("trace-retrace RMS", "nm", "RMS difference of trace and retrace heights"),
    "sharpness_radius": ResultKey("sharpness radius", "", "Fourier sharpness radius of the height image "
                                                         "(thesis B.3)"),
    "files": ResultKey("files", "", "files written"),
}

#: Keys every procedure's result has, shown after the procedure's own.
COMMON_KEYS = ("status", "message", "elapsed_s", "rig_time_s", "run_path", "safe_state", "end_state")
#: Shown for a value that was not measured (NaN, None).
NOT_MEASURED = "—"


@dataclass(frozen=True)
class ResultRow:
    """One row of a results table: the key, its label, the value with its unit, and a
    tooltip (the key's help)."""

    key: str
    label: str
    text: str
    tooltip: str = ""


def _params_class(procedure: str):
    """The parameter dataclass of a procedure name (None for an unknown one)."""
    from afm_lab.experiments.approach import ApproachParams
    from afm_lab.experiments.calibrate import CalibrateParams
    from afm_lab.experiments.freqresp import FreqRespParams
    from afm_lab.experiments.series import SeriesParams
    from afm_lab.experiments.tune import TuneParams

    return {"tune": TuneParams, "calibrate": CalibrateParams, "approach": ApproachParams,
            "freqresp": FreqRespParams, "series": SeriesParams}.get(procedure)


def key_description(procedure: str, key: str) -> ResultKey | None:
    """How ``key`` of ``procedure``'s result is shown: the parameter's description when
    the key is one of the procedure's parameters, else ``RESULT_KEYS``; None when
    neither describes it."""
    cls = _params_class(procedure)
    if cls is not None:
        params: dict[str, Param] = {d.name: d for d in describe(cls)}
        if key in params:
            d = params[key]
            return ResultKey(d.label, d.unit, d.help)
    return RESULT_KEYS.get(key)


# ----------------------------------------------------------------------------- values
def _sig(x: float, digits: int) -> str:
    return f"{x:.{digits}g}"


def format_quantity(value: Any, unit: str = "", digits: int = 4) -> str:
    """``value`` with its unit as an operator reads it: frequencies in kHz/MHz to the Hz
    (``294.900 kHz``), nm as µm from 1000 nm on, seconds as ms below 1 s and min/s from
    a minute, other units as ``digits`` significant figures (``0.025 V``); yes/no for a
    bool; ``—`` for NaN or None (not measured)."""
    if value is None:
        return NOT_MEASURED
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value} {unit}".strip()
    if not isinstance(value, float):
        return str(value)
    if not math.isfinite(value):
        return NOT_MEASURED
    a = abs(value)
    if unit == "Hz":
        if a >= 1e6:
            return f"{value / 1e6:.6f} MHz"
        if a >= 1e3:
            return f"{value / 1e3:.3f} kHz"
        return f"{_sig(value, digits)} Hz"
    if unit == "nm" and a >= 1e3:
        return f"{_sig(value / 1e3, digits)} µm"
    if unit == "s":
        if a >= 60:
            minutes, seconds = divmod(round(a), 60)
            return f"{'-' if value < 0 else ''}{minutes} min {seconds} s"
        if 0 < a < 1:
            return f"{_sig(value * 1e3, 3)} ms"
        return f"{_sig(value, 3)} s"
    return f"{_sig(value, digits)} {unit}".strip()


def describe_safe_state(state: dict | str | None) -> str:
    """What ``make_safe`` did (its dict), as one sentence: ``"withdrawn (Z at -1.76 µm,
    positioner 4 steps back = 1 µm), drive off, Z loop stopped (Z held), digitizer
    aborted"``; ``"nothing needed"`` when empty (the run completed)."""
    if not state:
        return "nothing needed"
    if isinstance(state, str):
        return state
    nm_per_v = z_nm_per_daq_v()
    parts: list[str] = []
    kind = state.get("safe_state")
    z_v = state.get("z_command_v")
    z_text = f"Z at {format_quantity(float(z_v) * nm_per_v, 'nm')}" if isinstance(z_v, (int, float)) else ""
    if kind == "withdraw":
        w = state.get("withdraw")
        if isinstance(w, dict):
            steps = int(w.get("coarse_steps", 0))
            z_nm = w.get("z_extension_nm")
            z_part = f"Z at {format_quantity(float(z_nm), 'nm')}" if isinstance(z_nm, (int, float)) else z_text
            back = (f"positioner {steps} steps back = {format_quantity(steps * SAFETY.coarse_step_nm, 'nm')}"
                    if steps else "positioner not moved")
            parts.append(f"withdrawn ({z_part}, {back})")
        else:
            parts.append(f"withdraw: {w}")
    elif kind == "hold":
        parts.append(f"held ({z_text or 'Z unknown'})")
    elif kind:
        parts.append(str(kind))
    drive = state.get("drive")
    if drive is not None:
        parts.append("drive off" if drive == "off" else f"drive: {drive}")
    loop = state.get("zloop")
    if loop is not None:
        parts.append({"none": "no Z loop running", "stopped, Z held": "Z loop stopped (Z held)"}.get(loop, f"Z loop: {loop}"))
    dig = state.get("digitizer")
    if dig is not None:
        parts.append("digitizer aborted" if dig == "aborted" else f"digitizer: {dig}")
    known = {"safe_state", "z_command_v", "withdraw", "drive", "zloop", "digitizer"}
    parts += [f"{k}: {v}" for k, v in state.items() if k not in known]
    return ", ".join(parts)


def _curve_text(c: dict) -> str:
    parts = [f"B = {format_quantity(float(c['B']))}" if isinstance(c.get("B"), (int, float)) else ""]
    if c.get("setpoint_fraction") is not None:
        parts.append(f"setpoint {format_quantity(float(c['setpoint_fraction']))} of free")
    if c.get("z_nm") is not None:
        parts.append(f"Z {format_quantity(float(c['z_nm']), 'nm')}")
    if c.get("gap_nm_true") is not None:
        parts.append(f"true gap {format_quantity(float(c['gap_nm_true']), 'nm')}")
    found = [f"{what} at {format_quantity(float(c[k]), 'Hz')}"
             for what, k in (("drop", "drop_freq_hz"), ("jump", "jump_freq_hz")) if c.get(k) is not None]
    parts.append(", ".join(found) if found else "no drop or jump")
    return ", ".join(p for p in parts if p)


def _group_text(g: dict) -> str:
    mean, var = g.get("mean"), g.get("variance")
    sd = math.sqrt(var) if isinstance(var, (int, float)) and var >= 0 else math.nan
    text = f"mean change {format_quantity(_float(mean), 'V')} ± {format_quantity(sd, 'V')} (n = {g.get('n')})"
    pct = g.get("change_percent")
    if isinstance(pct, (int, float)) and math.isfinite(pct) and pct != 0:
        text += f", {pct:+.3g} % vs B = 0"
    p = g.get("p_welch")
    if p is not None:
        text += f", p (Welch) = {p:.3g}"
    return text


def _float(x: Any) -> float:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan


def result_rows(procedure: str, summary: dict) -> list[ResultRow]:
    """The rows of a results table for ``summary`` (``ProcedureResult.summary()``, or
    the CLI's dict with ``end_state``): the procedure's own keys first, the common ones
    after; an empty message is left out, a list of curves or groups gives one row each,
    a key no description covers is shown as it is (tests keep every key described)."""
    own = [k for k in summary if k not in COMMON_KEYS]
    rows: list[ResultRow] = []
    for key in own + [k for k in COMMON_KEYS if k in summary]:
        value = summary[key]
        desc = key_description(procedure, key) or ResultKey(key)
        if key == "message" and not value:
            continue
        if key in ("safe_state", "end_state"):
            rows.append(ResultRow(key, desc.label, describe_safe_state(value), desc.help))
        elif key == "curves" and isinstance(value, list):
            for i, c in enumerate(value):
                if isinstance(c, dict):
                    label = f"{desc.label} {i + 1}" + (f" ({c['label']})" if c.get("label") else "")
                    rows.append(ResultRow(key, label, _curve_text(c), desc.help))
        elif key == "groups" and isinstance(value, list):
            for g in value:
                if isinstance(g, dict):
                    rows.append(ResultRow(key, f"B/Q = {g.get('label')}", _group_text(g), desc.help))
        elif isinstance(value, (list, dict)):
            continue  # measured arrays live in the run file
        elif key == "run_path" and value is None:
            rows.append(ResultRow(key, desc.label, "none written", desc.help))
        else:
            rows.append(ResultRow(key, desc.label, format_quantity(value, desc.unit), desc.help))
    return rows


# ---------------------------------------------------------------------------- summary
def _g(result, name: str, default: Any = math.nan) -> Any:
    return getattr(result, name, default)


def _time_line(result) -> str:
    return (f"Took {format_quantity(_float(_g(result, 'elapsed_s')), 's')} "
            f"(rig time {format_quantity(_float(_g(result, 'rig_time_s')), 's')}).")


def _approach_summary(r) -> list[str]:
    nm, q = "nm", format_quantity
    travel = q(_float(r.positioner_travel_nm), nm)
    steps = f"{r.coarse_steps} coarse + {r.fine_steps} fine steps ({travel} of positioner travel), {r.probes} probes"
    if r.engaged:
        return [f"Engaged at Z = {q(_float(r.z_loop_nm), nm)}: the Z loop holds {q(_float(r.loop_fraction), digits=3)} "
                f"of the free amplitude ({q(_float(r.loop_amplitude_v), 'V')}; setpoint "
                f"{q(_float(r.setpoint_fraction), digits=3)}).",
                f"Free amplitude {q(_float(r.free_amplitude_v), 'V')}; stopped at {q(_float(r.stop_amplitude_v), 'V')} "
                f"({q(_float(r.stop_fraction), digits=3)} of free) after {steps}."]
    return [f"Not engaged; free amplitude {q(_float(r.free_amplitude_v), 'V')}; {steps} so far."]


def _tune_summary(r) -> list[str]:
    q = format_quantity
    return [f"Resonance f0 = {q(_float(r.f0_hz), 'Hz')} (± {q(_float(r.f0_stderr_hz), 'Hz')}), "
            f"Q = {q(_float(r.q))} (± {q(_float(r.q_stderr), digits=2)}).",
            f"Drive set to {q(_float(r.drive_v), 'V')} at {q(_float(r.drive_freq_hz), 'Hz')} for a free amplitude of "
            f"{q(_float(r.free_amplitude_nm), 'nm')} ({q(_float(r.free_amplitude_v), 'V')})."]


def _calibrate_summary(r) -> list[str]:
    q = format_quantity
    return [f"Amplitude conversion {q(_float(r.conversion_nm_per_v), 'nm/V')} (contact slope "
            f"{q(_float(r.slope_v_per_nm), 'V/nm')} ± {q(_float(r.slope_stderr_v_per_nm), 'V/nm', 2)}, "
            f"R² = {q(_float(_g(r, 'fit_r2')), digits=6)}, {r.fit_points} points).",
            f"Contact at Z = {q(_float(r.contact_z_nm), 'nm')}; free amplitude {q(_float(r.free_amplitude_nm), 'nm')} "
            f"({q(_float(r.free_amplitude_v), 'V')})."]


def _freqresp_summary(r) -> list[str]:
    lines = [f"{len(r.curves)} curve(s); free amplitude {format_quantity(_float(r.free_amplitude_v), 'V')}."]
    for c in r.curves:
        f = [float(x) for x in c.freq_hz]
        a = [float(x) for x in c.amplitude_v]
        n = min(len(f), len(a))
        peak = ""
        if n:
            i = max(range(n), key=lambda k: a[k])
            peak = f"peak {format_quantity(a[i], 'V')} at {format_quantity(f[i], 'Hz')}, "
        lines.append(f"{c.label}: {peak}{_curve_text(c.to_dict())}.")
    return lines


def _series_summary(r) -> list[str]:
    lines = [f"Z step {format_quantity(_float(r.step_nm), 'nm')} at {format_quantity(_float(r.freq_hz), 'Hz')}; "
             f"{len(r.rows)} steps in {len(r.groups)} group(s)."]
    lines += [f"B/Q = {g.get('label')}: {_group_text(g)}." for g in r.groups]
    return lines


_SUMMARIES = {"approach": _approach_summary, "tune": _tune_summary, "calibrate": _calibrate_summary,
              "freqresp": _freqresp_summary, "series": _series_summary}


def result_summary(procedure: str, result) -> list[str]:
    """A few lines saying what ``procedure``'s ``result`` (a ``ProcedureResult``)
    found: the approach's engage point, free amplitude, setpoint, steps and time; the
    tune's f0, Q and drive; the calibration's conversion; each frequency-response curve's
    peak, drop and jump; each series group's mean change. A run that did not complete
    says so first, with the message and what was made safe."""
    lines: list[str] = []
    status = _g(result, "status", "completed")
    if status != "completed":
        message = _g(result, "message", "")
        lines.append(f"{status.capitalize()}" + (f": {message}" if message else "") + ".")
        lines.append(f"Rig made safe: {describe_safe_state(_g(result, 'safe_state', {}))}.")
    fn = _SUMMARIES.get(procedure)
    if fn is not None:
        try:
            lines += fn(result)
        except (AttributeError, TypeError, ValueError, KeyError):  # a partial result missing a piece
            pass
    lines.append(_time_line(result))
    return lines
