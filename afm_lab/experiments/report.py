"""The demo's report: ``DIR/report.html`` with PNG figures and ``DIR/summary.json``.

Figures are drawn on matplotlib ``Figure`` objects, never through pyplot, so importing or
running this leaves an interactive session's backend alone.

It shows the resonance found (sweep + fit), the force calibration (amplitude vs Z, the
contact-region fit), the approach trace, the frequency-response curves (with the physics
core's sweep for the same parameters overlaid when the rig is simulated: ground truth,
never used for control), one step record, the sensitivity table with significance, the
simulated images of a grating at the Table 4.5 settings with their errors against the
true topography, and the run files written.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from afm_lab.experiments.tune import oscillator_amplitude
from afm_lab.files import make_folder, save_figure, write_json, write_text
from afm_lab.provenance import provenance
from afm_lab.runfile import json_default

#: Significance level for the sensitivity table (one-sided t-test vs B = 0).
ALPHA = 0.05
#: The p-value the "significant" column uses: Welch's (no equal-variance assumption),
#: Holm-adjusted for the several B/Q settings compared with the same B = 0 baseline.
SIGNIFICANCE_KEY = "p_holm"
SIGNIFICANCE_TEST = "Welch, Holm-adjusted"


def _fmt(v, spec: str = ".4g") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def _subplots(*args, figsize=None, **kw):
    """``(fig, axes)`` on a bare ``Figure``: no pyplot, so the caller's matplotlib backend
    (an interactive session's) is never switched and no figure is left open."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kw)


#: May the report's files replace existing ones (``demo --overwrite``)? Set by
#: ``write_report`` for one call; the figure functions read it.
_WRITE = {"overwrite": False}


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    save_figure(fig, path, overwrite=_WRITE["overwrite"], field="out", dpi=110)
    return path.name


def fig_tune(res, path: Path) -> str:
    f = np.array(res.freqs_hz)
    a = np.array(res.amplitudes_v)
    fig, ax = _subplots(figsize=(6.4, 4.0))
    ax.plot(f / 1e3, a, "o", ms=4, label="measured (lock-in, V)")
    if math.isfinite(res.f0_hz):
        ff = np.linspace(f.min(), f.max(), 600)
        ax.plot(ff / 1e3, oscillator_amplitude(ff, res.f0_hz, res.q, res.peak_amplitude_v), "-",
                label=f"fit: f0 = {res.f0_hz / 1e3:.3f} kHz, Q = {res.q:.1f}")
        ax.axvline(res.f0_hz / 1e3, color="0.6", lw=0.8, ls="--")
    ax.set_xlabel("drive frequency (kHz)")
    ax.set_ylabel("photodiode amplitude (V)")
    ax.set_title(f"Tuning (sweep drive {res.sweep_drive_v * 1e3:.1f} mV)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def fig_calibration(res, path: Path) -> str:
    fig, ax = _subplots(figsize=(6.4, 4.0))
    za, aa = np.array(res.z_approach_nm), np.array(res.amplitude_approach_v)
    ax.plot(za, aa, ".-", ms=4, label="approach (extend)")
    if res.z_retract_nm:
        ax.plot(res.z_retract_nm, res.amplitude_retract_v, ".--", ms=3, label="retract")
    if math.isfinite(res.slope_v_per_nm) and res.fit_z_nm:
        zf = np.array(res.fit_z_nm)
        zz = np.linspace(zf.min() - 3, zf.max() + 3, 50)
        a_at = res.free_amplitude_v + res.slope_v_per_nm * (zz - res.contact_z_nm)
        ax.plot(zz, a_at, "k-", lw=1.2,
                label=f"contact fit: {res.slope_v_per_nm * 1e3:.2f} mV/nm -> {res.conversion_nm_per_v:.2f} nm/V")
    ax.set_xlabel("Z piezo extension (nm, towards the sample)")
    ax.set_ylabel("amplitude (V)")
    ax.set_title("Force calibration (amplitude vs Z, cf. thesis Fig. 3.12)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def fig_approach(res, path: Path) -> str:
    fig, ax1 = _subplots(figsize=(6.4, 4.0))
    step = np.array(res.trace_step)
    ax1.plot(step, np.array(res.trace_amplitude_v) / res.free_amplitude_v, ".", ms=3, color="C0")
    ax1.axhline(res.setpoint_fraction, color="C3", ls="--", lw=0.8, label=f"requested {res.setpoint_fraction:g}")
    ax1.set_xlabel("probe number")
    ax1.set_ylabel("amplitude / free amplitude", color="C0")
    ax1.set_ylim(0, 1.1)
    ax2 = ax1.twinx()
    ax2.plot(step, np.array(res.trace_positioner_nm), "-", color="C1", lw=1, label="coarse travel")
    ax2.plot(step, np.array(res.trace_z_nm), "-", color="C2", lw=0.8, label="Z extension")
    ax2.set_ylabel("nm")
    lines = ax1.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax1.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax1.legend(lines, labels, fontsize=8, loc="lower left")
    ax1.set_title(f"Approach: {res.coarse_steps} coarse + {res.fine_steps} fine steps, "
                  f"loop holds {res.loop_fraction:.3f} of free")
    return _save(fig, path)


def fig_freqresp(res, path: Path, core_curves: dict | None = None) -> str:
    fig, ax = _subplots(figsize=(7.0, 4.4))
    a_free = res.free_amplitude_v or 1.0
    for i, c in enumerate(res.curves):
        f = np.array(c.freq_hz)
        a = np.array(c.amplitude_v) / a_free
        ax.plot(f / 1e3, a, ".-", ms=3, lw=0.8, color=f"C{i}", label=f"measured {c.label}")
        if c.drop_freq_hz:
            ax.axvline(c.drop_freq_hz / 1e3, color=f"C{i}", ls=":", lw=1)
        if core_curves and i in core_curves:
            cf, ca, _, _ = core_curves[i]
            ax.plot(cf / 1e3, ca, "--", lw=1.0, color=f"C{i}", alpha=0.7, label=f"physics core {c.label}")
    ax.set_xlabel("drive frequency (kHz)")
    ax.set_ylabel("amplitude / free amplitude (first harmonic)")
    ax.set_title("Frequency response at a held distance (dotted: drop frequency)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def fig_series(res, path: Path) -> str:
    groups = res.changes_by_group()
    labels = list(groups)
    fig, ax = _subplots(figsize=(6.4, 4.0))
    for i, lab in enumerate(labels):
        v = np.array(groups[lab]) * 1e3
        ax.plot(np.full(v.size, i) + np.linspace(-0.12, 0.12, v.size), v, "o", ms=3, alpha=0.6, color=f"C{i}")
        if v.size >= 2:
            half = 1.96 * v.std(ddof=1) / math.sqrt(v.size)
            ax.errorbar(i + 0.25, v.mean(), yerr=half, fmt="s", color="k", ms=5, capsize=3)
    ax.set_xticks(range(len(labels)), [f"B/Q={lab}" for lab in labels])
    ax.set_ylabel(f"amplitude change for a {res.step_nm:.3f} nm step (mV)")
    ax.set_title("Step sensitivity (squares: mean and 95 % interval)")
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def fig_step_record(record, meta: dict, path: Path, window_cycles: int, settle_cycles: int) -> str:
    from afm_lab.analysis.record import analyze_record

    ana = analyze_record(record, freq_hz=meta["freq_hz"], step_time_s=meta["step_time_s"],
                         window_cycles=window_cycles, settle_cycles=settle_cycles)
    t = ana.cycles.time_s * 1e3
    a = ana.cycles.amplitude_v
    s = ana.step
    fig, ax = _subplots(figsize=(6.4, 4.0))
    ax.plot(t, a, "-", lw=0.6, label="per-cycle amplitude (band-passed)")
    for w, col, name in ((s.before, "C2", "before"), (s.after, "C3", "after")):
        t0 = t[w.first_cycle]
        t1 = t[min(w.first_cycle + w.n_cycles - 1, t.size - 1)]
        ax.hlines(w.mean, t0, t1, colors=col, lw=2, label=f"{name}: {w.mean:.4f} V ({w.n_cycles} cycles)")
    ax.axvline(t[s.step.onset_cycle], color="k", ls="--", lw=0.8, label="Z step")
    ax.set_xlabel("time in record (ms)")
    ax.set_ylabel("amplitude (V)")
    ax.set_title(f"One step record: B/Q = {meta['b_over_q']:g}, step {meta['step_nm']:.3f} nm (cf. Fig. 4.10)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def fig_zloop(zloop, path: Path, stage_times: dict | None = None) -> str:
    h = zloop.history()
    fig, (ax1, ax2) = _subplots(2, 1, figsize=(6.4, 4.4), sharex=True)
    for k, (name, (t0, t1)) in enumerate((stage_times or {}).items()):
        if name in ("freqresp", "series"):  # the stages the loop takes part in
            for ax in (ax1, ax2):
                ax.axvspan(t0, t1, color=f"C{k}", alpha=0.08, lw=0)
            ax2.text(0.5 * (t0 + t1), 1.0, name, transform=ax2.get_xaxis_transform(), ha="center",
                     va="top", fontsize=7, color="0.3")
    t = h["t_s"]
    ax1.plot(t, h["error_v"], lw=0.5, label="error")
    ax1.plot(t, h["filtered_error_v"], lw=1.0, label="filtered")
    ax1.axhline(zloop.controller.reference_v, color="k", lw=0.6, ls="--", label="reference")
    ax1.set_ylabel("error signal (V)")
    ax1.legend(fontsize=7)
    ax2.plot(t, h["output_v"] * zloop.controller.nm_per_v, lw=0.8, color="C2")
    ax2.set_ylabel("Z command (nm)")
    ax2.set_xlabel("rig time (s)")
    ax1.set_title(f"Z loop: {zloop.ticks} ticks of {zloop.period_s * 1e3:.0f} ms")
    return _save(fig, path)


#: The thesis's Table 4.5: Fourier sharpness radius (Appendix B.3) of its images at each
#: B/Q. A coated silicon sample, 512 lines: only the trend is comparable with the radii
#: of the demo's simulated grating.
THESIS_TABLE_4_5_SHARPNESS = {0.0: 0.03930, 0.05: 0.04780, 0.1: 0.07019}

#: Columns of the imaging table that come from a scan's metrics (``ScanReport.summary``).
IMAGING_METRICS = ("sharpness_radius", "trace_retrace_rms_nm", "height_error_rms_nm", "edge_error_rms_nm")


def fig_imaging(scans: list, path: Path) -> str:
    """One row per scan (B): the trace height image, the trace amplitude-error image
    and the middle line's profile (trace, retrace, truth)."""
    fig, axes = _subplots(len(scans), 3, figsize=(10.0, 2.9 * len(scans) + 0.4), squeeze=False)
    truth = scans[0]["report"].result.truth_nm
    finite = truth[np.isfinite(truth)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    pad = 0.15 * (hi - lo or 1.0)
    for row, scan in zip(axes, scans):
        r = scan["report"].result
        size = r.entries.size_um
        extent = (0.0, size, 0.0, size)
        title = f"B = {scan['B']:g} (B/Q = {scan['b_over_q']:g})"
        im = row[0].imshow(r.image("height", "trace"), origin="lower", extent=extent, cmap="afmhot",
                           vmin=lo - pad, vmax=hi + pad, interpolation="nearest", aspect="equal")
        fig.colorbar(im, ax=row[0], label="height (nm)")
        row[0].set_title(f"{title}: height, trace", fontsize=9)
        err = r.image("error", "trace")
        span = float(np.nanmax(np.abs(err))) if np.isfinite(err).any() else 0.0
        span = span if span > 0 else 1.0
        im = row[1].imshow(err, origin="lower", extent=extent, cmap="RdBu_r", vmin=-span, vmax=span,
                           interpolation="nearest", aspect="equal")
        fig.colorbar(im, ax=row[1], label="amplitude error (nm)")
        row[1].set_title("amplitude error, trace", fontsize=9)
        for ax in row[:2]:
            ax.set_xlabel("x (um)", fontsize=8)
            ax.set_ylabel("y (um)", fontsize=8)
        i = max(r.lines_done - 1, 0) // 2 if not r.complete else r.entries.lines // 2
        row[2].plot(r.x_um, r.truth_nm[i], "k--", lw=1.0, label="truth")
        row[2].plot(r.x_um, r.image("height", "trace")[i], "-", lw=1.0, color="C0", label="trace")
        row[2].plot(r.x_um, r.image("height", "retrace")[i], "-", lw=1.0, color="C3", alpha=0.8, label="retrace")
        row[2].set_xlabel("x (um)", fontsize=8)
        row[2].set_ylabel("height (nm)", fontsize=8)
        row[2].set_title(f"line {i + 1}: trace, retrace, truth", fontsize=9)
        row[2].legend(fontsize=7)
        row[2].grid(alpha=0.3)
    return _save(fig, path)


def imaging_summary(imaging: dict, thesis: dict) -> dict:
    """The imaging section's JSON: sample, scan settings and one row per B with the
    scan's stable summary (``ScanReport.summary``) and the thesis's Table 4.5 radius at
    that B/Q (None where it has none)."""
    rows = []
    for scan in imaging.get("scans", []):
        rep = scan["report"]
        row = {"B": scan["B"], "b_over_q": scan["b_over_q"]} | rep.summary()
        for key in IMAGING_METRICS:
            if row.get(key) is None:
                row[key] = scan["metrics"].get(key)
        row["model"] = rep.result.model
        row["complete"] = rep.result.complete
        row["thesis_sharpness_radius"] = next(
            (v for k, v in thesis.items() if math.isclose(k, scan["b_over_q"], abs_tol=1e-9)), None)
        rows.append(row)
    entries = {}
    if imaging.get("scans"):
        from dataclasses import asdict

        entries = {k: v for k, v in asdict(imaging["scans"][0]["report"].result.entries).items() if k != "B"}
    return {"status": imaging.get("status"), "message": imaging.get("message", ""),
            "sample": imaging.get("sample"), "q": imaging.get("q"), "entries": entries, "rows": rows,
            "thesis_table_4_5": [{"b_over_q": k, "sharpness_radius": v} for k, v in thesis.items()]}


def physics_core_curves(freq_result, tune, rig, at: str = "drop") -> dict:
    """The physics core's forward sweep for each measured curve, at the true gap of the
    simulated plant (ground truth), normalized by the free amplitude of the drive.

    The distance is held by holding Z, so thermal drift changes the true gap during a
    sweep; ``at="drop"`` uses the gap at the last point on the high branch (where the
    drop frequency is decided), ``at="start"`` the gap when the sweep began."""
    from afm_lab.sim.physics.studies import amplitude_sweep

    plant = getattr(rig, "plant", None)
    if plant is None:
        return {}
    cfg = plant.config
    out = {}
    for i, c in enumerate(freq_result.curves):
        if c.gap_nm_true is None or not c.freq_hz:
            continue
        a_free_nm = freq_result.free_amplitude_v * cfg.photodiode_nm_per_v
        model = cfg.model.with_(free_amplitude_nm=a_free_nm, q=cfg.q_value)
        f, _ = c.legs("up")
        if f.size < 2:
            continue
        gap = c.gap_nm_true
        if at == "drop" and c.last_high_freq_hz is not None and len(c.gap_nm_true_points) == len(c.freq_hz):
            gap = c.gap_nm_true_points[c.freq_hz.index(c.last_high_freq_hz)]
        sw = amplitude_sweep(model, f / cfg.resonance_hz, gap / a_free_nm, B=c.B)
        out[i] = (f, sw.amplitude_h1, None if sw.drop_beta is None else sw.drop_beta * cfg.resonance_hz, gap)
    return out


def _table(rows: list[list[str]], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def build_summary(demo, core_curves: dict) -> dict:
    """The JSON summary of a demo run (every number the report shows)."""
    r = demo.results
    out = {"status": demo.status, "message": demo.message, "settings": demo.settings,
           "elapsed_s": demo.elapsed_s, "rig_time_s": demo.rig_time_s, "run_files": list(demo.run_files),
           "provenance": provenance()}
    if "tune" in r:
        t = r["tune"]
        out["resonance"] = {"f0_hz": t.f0_hz, "q": t.q, "f0_stderr_hz": t.f0_stderr_hz, "q_stderr": t.q_stderr,
                            "max_reading_hz": t.max_reading_hz, "drive_v": t.drive_v,
                            "free_amplitude_nm": t.free_amplitude_nm, "status": t.status}
    if "calibrate" in r:
        c = r["calibrate"]
        out["calibration"] = {"conversion_nm_per_v": c.conversion_nm_per_v, "slope_v_per_nm": c.slope_v_per_nm,
                              "fit_r2": c.fit_r2, "fit_points": c.fit_points,
                              "free_amplitude_v": c.free_amplitude_v, "free_amplitude_nm": c.free_amplitude_nm,
                              "status": c.status}
    if "approach" in r:
        a = r["approach"]
        out["approach"] = {"engaged": a.engaged, "coarse_steps": a.coarse_steps, "fine_steps": a.fine_steps,
                           "positioner_travel_nm": a.positioner_travel_nm, "stop_fraction": a.stop_fraction,
                           "loop_fraction": a.loop_fraction, "setpoint_fraction": a.setpoint_fraction,
                           "status": a.status}
    if "freqresp" in r:
        fr = r["freqresp"]
        curves = []
        for i, c in enumerate(fr.curves):
            gaps = c.gap_nm_true_points
            entry = {"label": c.label, "B": c.B, "setpoint_fraction": c.setpoint_fraction,
                     "gap_nm_true": c.gap_nm_true,
                     "gap_drift_nm": (gaps[-1] - gaps[0]) if gaps else None, "drop_freq_hz": c.drop_freq_hz,
                     "last_high_freq_hz": c.last_high_freq_hz, "points": len(c.freq_hz),
                     "all_converged": bool(all(c.converged)) if c.converged else None,
                     "freq_hz": c.freq_hz, "amplitude_norm": (np.array(c.amplitude_v) / fr.free_amplitude_v).tolist()}
            if i in core_curves:
                f, a, drop_hz, core_gap = core_curves[i]
                entry["core_gap_nm"] = core_gap
                meas = np.array(c.legs("up")[1]) / fr.free_amplitude_v
                entry["core_amplitude_norm"] = a.tolist()
                both_high = (meas > 0.3) & (a > 0.3)  # away from the drop itself
                entry["max_abs_diff_vs_core_high_branch"] = float(np.max(np.abs(meas - a)[both_high])) if both_high.any() else None
                entry["core_drop_freq_hz"] = drop_hz
            curves.append(entry)
        out["frequency_response"] = {"status": fr.status, "curves": curves}
    if "series" in r:
        s = r["series"]
        groups = []
        n_comparisons = sum(1 for g in s.groups if g.get("p_welch") is not None)
        for g in s.groups:
            p = g.get(SIGNIFICANCE_KEY)  # corrected for the k comparisons with B = 0
            groups.append(dict(g, significant=(p is not None and p < ALPHA), probability_more_sensitive=(
                None if g["p_student"] is None else 1.0 - g["p_student"])))
        out["sensitivity"] = {"status": s.status, "step_nm": s.step_nm, "alpha": ALPHA, "groups": groups,
                              "significance_p": SIGNIFICANCE_KEY, "significance_test": SIGNIFICANCE_TEST,
                              "comparisons": n_comparisons, "changes_v": s.changes_by_group()}
    imaging = getattr(demo, "imaging", None)
    if imaging:
        out["imaging"] = imaging_summary(imaging, THESIS_TABLE_4_5_SHARPNESS)
    return out


def write_report(out_dir: str | Path, demo, rig, overwrite: bool = False) -> tuple[str, str, dict]:
    """Write figures, ``report.html`` and ``summary.json`` into ``out_dir``, each file
    atomically (an existing one is replaced only with ``overwrite``); returns (html path,
    json path, summary dict). Raises OutputError (``out``)."""
    out = make_folder(out_dir, "out")
    _WRITE["overwrite"] = overwrite
    try:
        return _write_report(out, demo, rig, overwrite)
    finally:
        _WRITE["overwrite"] = False


def _write_report(out: Path, demo, rig, overwrite: bool) -> tuple[str, str, dict]:
    r = demo.results
    figs: dict[str, str] = {}
    core = {}
    if "tune" in r and r["tune"].freqs_hz:
        figs["tune"] = fig_tune(r["tune"], out / "tune.png")
    if "calibrate" in r and r["calibrate"].z_approach_nm:
        figs["calibration"] = fig_calibration(r["calibrate"], out / "calibration.png")
    if "approach" in r and r["approach"].trace_step:
        figs["approach"] = fig_approach(r["approach"], out / "approach.png")
    if "freqresp" in r and r["freqresp"].curves:
        core = physics_core_curves(r["freqresp"], r.get("tune"), rig)
        figs["freqresp"] = fig_freqresp(r["freqresp"], out / "freqresp.png", core)
    series_proc_records = getattr(demo, "series_records", None)
    if "series" in r and r["series"].rows:
        figs["series"] = fig_series(r["series"], out / "sensitivity.png")
    if series_proc_records:
        name, rec, meta = series_proc_records[-1]
        s = demo.settings
        figs["step"] = fig_step_record(rec, meta, out / "step_record.png", s["series_window_cycles"], 300)
    zloop = getattr(demo, "zloop", None)
    if zloop is not None and zloop.ticks:
        figs["zloop"] = fig_zloop(zloop, out / "zloop.png", getattr(demo, "stage_times", None))
    scans = (getattr(demo, "imaging", None) or {}).get("scans")
    if scans:
        figs["imaging"] = fig_imaging(scans, out / "imaging.png")
    summary = build_summary(demo, core)
    summary["figures"] = figs
    json_path = write_json(out / "summary.json", summary, overwrite=overwrite, field="out", default=json_default)
    html_path = write_text(out / "report.html", _html(summary, figs), overwrite=overwrite, field="out")
    return str(html_path), str(json_path), summary


def _provenance_line(p: dict) -> str:
    if not p:
        return ""
    commit = p.get("git_commit")
    state = "not a git checkout" if commit is None else (
        f"commit {commit[:12]}" + (" (modified working tree)" if p.get("git_dirty") else ""))
    pkgs = ", ".join(f"{k} {v}" for k, v in p.get("packages", {}).items() if v is not None)
    return (f"<p>Written by afm_lab {html.escape(str(p.get('software_version')))}, {html.escape(state)}; "
            f"Python {html.escape(str(p.get('python')))}; {html.escape(pkgs)}.</p>")


def _imaging_html(im: dict, fig: str | None) -> str:
    """Section 6: the imaging table (with the thesis's Table 4.5 beside it) and figure."""
    e = im.get("entries", {})
    smp = im.get("sample") or {}
    rows = [[_fmt(r["B"], "g"), _fmt(r["b_over_q"], "g"), _fmt(r["sharpness_radius"], ".4f"),
             _fmt(r["thesis_sharpness_radius"], ".4f"), _fmt(r["trace_retrace_rms_nm"], ".3f"),
             _fmt(r["height_error_rms_nm"], ".3f"), _fmt(r["edge_error_rms_nm"], ".3f"),
             f"{r['lines']} x {r['pixels']}", _fmt(r["elapsed_s"], ".1f"), html.escape(str(r["model"]))]
            for r in im["rows"]]
    status = "" if im.get("status") == "completed" else (
        f"<p class='bad'>Imaging {html.escape(str(im.get('status')))}: {html.escape(im.get('message', ''))}</p>")
    files = [f for r in im["rows"] for f in r["files"]]
    return "\n".join([
        "<h2>6. Simulated imaging against the true topography (cf. Table 4.5)</h2>",
        f"<p>A calibration grating (step {_fmt(smp.get('step_height_nm'), 'g')} nm, pitch "
        f"{_fmt(smp.get('pitch_um'), 'g')} um, duty cycle {_fmt(smp.get('duty_cycle'), 'g')}, edges "
        f"{_fmt(smp.get('edge_width_um'), 'g')} um wide) scanned over {_fmt(e.get('size_um'), 'g')} um at "
        f"{_fmt(e.get('line_rate_hz'), 'g')} Hz line rate, trace and retrace, amplitude feedback at setpoint "
        f"{_fmt(e.get('setpoint_fraction'), 'g')} of the free amplitude (kp {_fmt(e.get('kp'), 'g')}, ki "
        f"{_fmt(e.get('ki_per_s'), 'g')} /s, {_fmt(e.get('feedback_rate_hz'), 'g')} Hz), "
        f"{html.escape(str(e.get('model', '')))} model, Q = {_fmt(im.get('q'), 'g')}. Errors are against the "
        "sample's true heights with the mean offset removed; edge error over the pixels next to the steps.</p>",
        status,
        _table(rows, ["B", "B/Q", "sharpness radius", "thesis Table 4.5 radius", "trace-retrace RMS (nm)",
                      "height error RMS (nm)", "edge error RMS (nm)", "lines x pixels", "wall time (s)", "model"]),
        "<p>The thesis's radii (Table 4.5) come from 512-line images of a coated silicon sample, not this "
        "grating: only the trend with B/Q is comparable, not the values. The radius depends on the "
        "image's content as much as on its sharpness: on a grating the feedback tracks well it is set by "
        "the grating's own spectrum, while the errors against the truth still separate the settings.</p>",
        f"<img src='{fig}' alt='simulated images'>" if fig else "",
        ("<p>Files of the scans:</p><ul>" + "".join(f"<li><code>{html.escape(str(f))}</code></li>" for f in files)
         + "</ul>") if files else ""])


def _html(summary: dict, figs: dict) -> str:
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>afm_lab demo report</title>",
             "<style>body{font-family:sans-serif;max-width:960px;margin:auto;padding:1em}"
             "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #aaa;padding:3px 8px;"
             "text-align:right}th{background:#eee}img{max-width:100%}.bad{color:#b00}</style></head><body>",
             "<h1>afm_lab headless demo (virtual AFM)</h1>",
             f"<p>Status: <b>{html.escape(summary['status'])}</b> {html.escape(summary.get('message', ''))}. "
             f"Mode: {'quick' if summary['settings'].get('quick') else 'full'}, seed {summary['settings'].get('seed')}; "
             f"{summary['rig_time_s']:.1f} s of rig (virtual) time in {summary['elapsed_s']:.1f} s of wall time. "
             "Noise, drift, creep and quantization are on.</p>",
             _provenance_line(summary.get("provenance", {}))]
    if "resonance" in summary:
        t = summary["resonance"]
        parts.append("<h2>1. Tuning</h2>" + _table([[
            _fmt(t["f0_hz"] / 1e3, ".4f"), _fmt(t["f0_stderr_hz"], ".2g"), _fmt(t["q"], ".2f"), _fmt(t["q_stderr"], ".2g"),
            _fmt(t["drive_v"] * 1e3, ".3f"), _fmt(t["free_amplitude_nm"], ".2f")]],
            ["f0 (kHz)", "+- (Hz)", "Q", "+-", "drive (mV)", "free amplitude (nm, nominal factor)"]))
    if "tune" in figs:
        parts.append(f"<img src='{figs['tune']}' alt='tuning sweep'>")
    if "calibration" in summary:
        c = summary["calibration"]
        parts.append("<h2>2. Force calibration</h2>" + _table([[
            _fmt(c["conversion_nm_per_v"], ".3f"), _fmt(c["slope_v_per_nm"] * 1e3, ".3f"), _fmt(c["fit_r2"], ".5f"),
            str(c["fit_points"]), _fmt(c["free_amplitude_v"], ".4f"), _fmt(c["free_amplitude_nm"], ".2f")]],
            ["factor (nm/V)", "slope (mV/nm)", "r^2", "points", "free amplitude (V)", "free amplitude (nm)"]))
    if "calibration" in figs:
        parts.append(f"<img src='{figs['calibration']}' alt='force calibration'>")
    if "approach" in summary:
        a = summary["approach"]
        parts.append("<h2>3. Approach and hand-over to the Z loop</h2>" + _table([[
            str(a["coarse_steps"]), str(a["fine_steps"]), _fmt(a["positioner_travel_nm"], ".0f"),
            _fmt(a["stop_fraction"], ".3f"), _fmt(a["setpoint_fraction"], ".3f"), _fmt(a["loop_fraction"], ".4f")]],
            ["coarse steps (250 nm)", "fine steps (26 nm)", "travel (nm)", "stopped at A/A0", "requested", "loop holds"]))
    if "approach" in figs:
        parts.append(f"<img src='{figs['approach']}' alt='approach'>")
    if "frequency_response" in summary:
        rows = []
        for c in summary["frequency_response"]["curves"]:
            rows.append([html.escape(c["label"]), _fmt(c["gap_nm_true"], ".2f"), _fmt(c["gap_drift_nm"], ".2f"),
                         _fmt(c.get("core_gap_nm"), ".2f"),
                         _fmt(c["drop_freq_hz"] / 1e3 if c["drop_freq_hz"] else None, ".1f"),
                         _fmt(c.get("core_drop_freq_hz", None) and c["core_drop_freq_hz"] / 1e3, ".1f"),
                         _fmt(c.get("max_abs_diff_vs_core_high_branch"), ".3f"), str(c["points"])])
        parts.append("<h2>4. Frequency response</h2><p>Z is held during each sweep, so thermal drift moves the "
                     "true gap (simulation ground truth); the physics core's sweep is run at the gap of the "
                     "last high-branch point, where the drop is decided.</p>" + _table(
            rows, ["curve", "true gap at start (nm)", "gap drift in sweep (nm)", "core run at gap (nm)", "drop (kHz)", "physics core drop (kHz)", "max |A diff| vs core, high branch (A/A0)",
                   "points"]))
    if "freqresp" in figs:
        parts.append(f"<img src='{figs['freqresp']}' alt='frequency response'>")
    if "sensitivity" in summary:
        s = summary["sensitivity"]
        rows = []
        for g in s["groups"]:
            sig = "baseline" if g["p_welch"] is None else ("yes" if g["significant"] else "<span class='bad'>no</span>")
            rows.append([html.escape(g["label"]), str(g["n"]), _fmt(g["mean"] * 1e3, ".4f"),
                         _fmt(g["variance"] * 1e6, ".3g"), _fmt(g["change_percent"], ".1f"),
                         _fmt(g["p_student"], ".2g"), _fmt(g["p_welch"], ".2g"),
                         _fmt(g.get("p_dunnett"), ".2g"), _fmt(g.get("p_holm"), ".2g"),
                         _fmt(g["probability_more_sensitive"], ".3f"), sig])
        parts.append(f"<h2>5. Step sensitivity ({s['step_nm']:.3f} nm steps, a whole number of Z codes)</h2>" + _table(
            rows, ["B/Q", "n", "mean change (mV)", "variance (mV^2)", "vs B=0 (%)", "p Student", "p Welch",
                   "p Dunnett", "p Welch-Holm", "P(more sensitive)",
                   f"significant ({s['significance_test']}, {s['comparisons']} comparisons, p < {s['alpha']:g})"]))
        parts.append("<p>p-values are one-sided (mean change greater than at B = 0). Student and Welch are "
                     "per-pair tests; Dunnett's many-to-one test and Holm's adjustment of the Welch p-values "
                     "correct for testing several B/Q against the same baseline. The significance column "
                     "uses the Holm-adjusted Welch value.</p>")
    for key, alt in (("series", "sensitivity"), ("step", "step record"), ("zloop", "Z loop")):
        if key in figs:
            parts.append(f"<img src='{figs[key]}' alt='{alt}'>")
    if "imaging" in summary:
        parts.append(_imaging_html(summary["imaging"], figs.get("imaging")))
    parts.append("<h2>Run files</h2><ul>" + "".join(
        f"<li><code>{html.escape(str(p))}</code></li>" for p in summary["run_files"]) + "</ul>")
    parts.append("<p>summary.json holds every number on this page.</p></body></html>")
    return "\n".join(parts)
