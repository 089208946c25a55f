"""The thesis's numerical figures (3.6, 3.7, 4.3-4.7) recomputed: PNG + CSV per figure.

The amplitude-response figures (3.6, 3.7, 4.4, 4.5) also show the continued branches of
periodic orbits (:mod:`.continuation`): unstable branches dashed, folds marked (drop
down-triangle, jump up-triangle), written to ``fig_X_Y_branches.csv``; ``folds`` is the
fold beta versus xs for several B (the bistability region as a map).

:func:`write_figures` computes every figure's data (the independent studies of a figure
run in parallel through :func:`afm_lab.sim.physics.parallel.run_grid`), writes ``fig_X_Y.png``
with labelled axes, units and legends, and ``fig_X_Y.csv`` with the plotted data, and
prints one progress line per figure.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import multiprocessing
import os
import sys
import time
from typing import Callable

import numpy as np

from afm_lab.files import FolderLock, check_new_file, check_output_folder, save_figure, write_atomic
from afm_lab.sim.physics import studies
from afm_lab.sim.physics.linear import free_amplitude_norm
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.parallel import default_workers, run_grid

BETA_LABEL = r"normalized drive frequency $\beta = \omega/\omega_0$"
AMP_LABEL = r"normalized amplitude $A/A_0$ (half peak-to-peak)"
XS_LABEL = r"normalized tip-sample distance $x_s/A_0$"

#: Figure numbers in the order they are written ("folds": the fold map).
FIGURES = ("3.6", "3.7", "4.3", "4.4", "4.5", "4.6", "4.7", "folds")


def _subplots(*args, figsize=None, **kw):
    """``(fig, axes)`` on a bare ``Figure`` (imported here: matplotlib only loads when a
    figure is drawn). No pyplot, so an interactive session's backend is never switched."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kw)


#: How the figure functions write (set by :func:`write_figures` for one call): may an
#: existing file be replaced (``figures --overwrite``)?
_WRITE = {"overwrite": False}


def _write_csv(path: str, header: list[str], rows) -> None:
    def fill(fh) -> None:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow(["" if v is None else (f"{v:.8g}" if isinstance(v, float) else v) for v in row])

    write_atomic(path, fill, mode="w", newline="", encoding="utf-8", overwrite=_WRITE["overwrite"], field="out")


def _save_png(fig, path_png: str) -> None:
    save_figure(fig, path_png, overwrite=_WRITE["overwrite"], field="out", dpi=110)


#: Frequencies where a study hit the max period count (filled per figure, reported).
_HITS: list[float] = []


def _note_hits(results) -> None:
    for r in results:
        if isinstance(r, studies.SweepResult):
            _HITS.extend(r.hit_max_betas)
        elif getattr(r, "hit_max_periods", False):
            _HITS.append(float(getattr(r, "beta", None) or getattr(r, "beta_peak", None) or 0.0))


def _sweep_rows(results, label_fn):
    _note_hits(results)
    rows = []
    for r in results:
        for b, a, h, s in zip(r.beta, r.amplitude, r.amplitude_h1, r.segment):
            rows.append([label_fn(r), s, float(b), float(a), float(h)])
    return rows


def _finish(fig, ax, path_png: str) -> None:
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    _save_png(fig, path_png)


def _branches(model, grid_kw, cases, beta_lo=0.9, beta_hi=1.8):
    """Continued branches for [(xs, B), ...] (in parallel, like the sweeps)."""
    from afm_lab.sim.physics.continuation import continue_branch

    tasks = [dict(model=model, parameter="beta", lo=beta_lo, hi=beta_hi, xs_norm=float(xs), B=float(b))
             for xs, b in cases]
    return run_grid(continue_branch, tasks, **grid_kw)


def _draw_branch(ax, br, color, label=None) -> None:
    """Stable parts thin solid, unstable parts dashed, folds as triangles."""
    first = True
    for stable, v, a in br.segments():
        ax.plot(v, a, "-" if stable else "--", color=color, lw=0.8 if stable else 1.0, alpha=0.8,
                label=(label if (first and label) else None))
        first = False
    for f in br.folds:
        ax.plot([f.beta], [f.amplitude], "v" if f.kind == "drop" else "^", color=color, ms=6, mec="k", mew=0.5)
    for p in br.period_doublings:
        ax.plot([p.beta], [p.amplitude], "s", color=color, ms=5, mec="k", mew=0.5)


def _write_branches_csv(path: str, branches, label_fn) -> None:
    rows = []
    for br in branches:
        for v, a, h, st, mu in zip(br.values, br.amplitude, br.amplitude_h1, br.stable, br.multiplier_max):
            rows.append([label_fn(br), "orbit", float(v), float(a), float(h), bool(st), float(mu)])
        for f in br.folds:
            rows.append([label_fn(br), f"fold_{f.kind}", f.beta, f.amplitude, None, None, None])
        for p in br.period_doublings:
            rows.append([label_fn(br), "period_doubling", p.beta, p.amplitude, None, None, None])
    _write_csv(path, ["curve", "kind", "beta", "amplitude_norm", "amplitude_h1_norm", "stable", "multiplier_max"],
               rows)


def _fold_legend(ax) -> None:
    ax.plot([], [], "k--", lw=1.0, label="unstable branch (continuation)")
    ax.plot([], [], "kv", ms=6, label="fold: drop")
    ax.plot([], [], "k^", ms=6, label="fold: jump")


# --- individual figures -------------------------------------------------------------------
def fig_3_6(model, out_dir, grid_kw):
    """Amplitude response at xs = 0.4: forward sweep (from rest at 0.9), reverse sweep
    (from rest at 1.1, i.e. on the low branch) and the free response."""
    betas = np.round(np.arange(0.9, 1.1 + 1e-9, 0.001), 6)
    tasks = [dict(model=model, betas=betas, xs_norm=0.4, direction=d) for d in ("forward", "reverse")]
    fwd, rev = run_grid(studies.amplitude_sweep, tasks, **grid_kw)
    # continued past the plotted range so the unstable branch (from the drop at ~1.4) shows
    free = free_amplitude_norm(betas, model.q, model.drive_amplitude_norm)
    fig, ax = _subplots(figsize=(7, 4.5))
    ax.plot(betas, free, "k:", label="free response (linear theory)")
    ax.plot(fwd.beta, fwd.amplitude, "-", color="tab:blue", label=r"forward sweep, $x_s=0.4$")
    ax.plot(rev.beta, rev.amplitude, ":", color="tab:red", lw=2, label=r"reverse sweep, $x_s=0.4$")
    (br,) = _branches(model, grid_kw, [(0.4, 0.0)], 0.9, 1.5)
    ax.set_xlim(0.9, 1.1)
    _draw_branch(ax, br, "tab:gray", "continued branches (stable solid)")
    _fold_legend(ax)
    _write_branches_csv(os.path.join(out_dir, "fig_3_6_branches.csv"), [br], lambda b: "xs=0.4")
    if rev.jump_beta is not None:
        ax.axvline(rev.jump_beta, color="tab:red", lw=0.8, alpha=0.5)
        ax.annotate(f"reverse jump β={rev.jump_beta:.3f}", (rev.jump_beta, 0.9), fontsize=8,
                    xytext=(5, 0), textcoords="offset points")
    ax.set_xlabel(BETA_LABEL)
    ax.set_ylabel(AMP_LABEL)
    ax.set_title(r"Fig 3.6: amplitude response at $x_s = 0.4$ (single harmonic, DMT)")
    ax.legend(loc="upper left", fontsize=8)
    _finish(fig, ax, os.path.join(out_dir, "fig_3_6.png"))
    rows = _sweep_rows([fwd, rev], lambda r: "xs=0.4")
    rows += [["free", "analytic", float(b), float(a), float(a)] for b, a in zip(betas, free)]
    _write_csv(os.path.join(out_dir, "fig_3_6.csv"), ["curve", "segment", "beta", "amplitude_norm", "amplitude_h1_norm"], rows)
    return {"drop_beta": fwd.drop_beta, "jump_beta": rev.jump_beta,
            "folds": [f"{f.kind} {f.beta:.4f}" for f in br.folds]}


def fig_3_7(model, out_dir, grid_kw):
    """Forward sweeps at several xs: the drop frequency rises as xs falls."""
    xs_values = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    betas = np.round(np.arange(0.9, 1.65 + 1e-9, 0.002), 6)
    tasks = [dict(model=model, betas=betas, xs_norm=xs, direction="forward", stop_at_drop=True) for xs in xs_values]
    res = run_grid(studies.amplitude_sweep, tasks, **grid_kw)
    fig, ax = _subplots(figsize=(7, 4.5))
    free = free_amplitude_norm(betas, model.q, model.drive_amplitude_norm)
    ax.plot(betas, free, "k:", label="free response")
    brs = _branches(model, grid_kw, [(xs, 0.0) for xs in xs_values], 0.9, 1.65)
    for r, br in zip(res, brs):
        drop = "none" if r.drop_beta is None else f"{r.drop_beta:.3f}"
        (line,) = ax.plot(r.beta, r.amplitude, label=fr"$x_s={r.xs_norm:g}$ (drop β={drop})")
        _draw_branch(ax, br, line.get_color())
    _fold_legend(ax)
    _write_branches_csv(os.path.join(out_dir, "fig_3_7_branches.csv"), brs, lambda b: f"xs={b.xs:g}")
    ax.set_xlabel(BETA_LABEL)
    ax.set_ylabel(AMP_LABEL)
    ax.set_ylim(0, 1.05)
    ax.set_title("Fig 3.7: forward sweeps at several tip-sample distances")
    ax.legend(fontsize=8, loc="upper right")
    _finish(fig, ax, os.path.join(out_dir, "fig_3_7.png"))
    _write_csv(os.path.join(out_dir, "fig_3_7.csv"), ["xs_norm", "segment", "beta", "amplitude_norm", "amplitude_h1_norm"],
               _sweep_rows(res, lambda r: r.xs_norm))
    return {"drop_beta": {r.xs_norm: r.drop_beta for r in res}}


def fig_4_3(model, out_dir, grid_kw):
    """Sensitivity at beta = 1 vs xs for several B/Q (step of -0.1 in xs)."""
    b_over_q = (0.0, 0.05, 0.1, 0.2)
    xs_values = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    tasks = [dict(model=model, beta=1.0, xs_norm=xs, dxs=-0.1, B=bq * model.q) for bq in b_over_q for xs in xs_values]
    res = run_grid(studies.sensitivity, tasks, **grid_kw)
    _note_hits(res)
    fig, ax = _subplots(figsize=(7, 4.5))
    rows = []
    for i, bq in enumerate(b_over_q):
        part = res[i * len(xs_values):(i + 1) * len(xs_values)]
        ax.plot(xs_values, [r.sensitivity for r in part], "o-", label=f"B/Q = {bq:g}")
        rows += [[bq, r.xs_norm, r.dxs, r.amplitude_before, r.amplitude_after, r.sensitivity] for r in part]
    ax.set_xlabel(XS_LABEL + r" before the step ($\Delta x_s = -0.1$)")
    ax.set_ylabel(r"sensitivity $S = \Delta(A/A_0)/\Delta x_s$ (dimensionless)")
    ax.set_title(r"Fig 4.3: sensitivity at $\beta = 1$")
    ax.legend()
    _finish(fig, ax, os.path.join(out_dir, "fig_4_3.png"))
    _write_csv(os.path.join(out_dir, "fig_4_3.csv"),
               ["B_over_Q", "xs_norm", "dxs", "amplitude_before", "amplitude_after", "sensitivity"], rows)
    return {}


def fig_4_4(model, out_dir, grid_kw):
    """Forward sweeps at xs = 0.5 for several B."""
    b_values = (0.0, 2.0, 5.0, 10.0)
    betas = np.round(np.arange(0.9, 1.8 + 1e-9, 0.002), 6)
    tasks = [dict(model=model, betas=betas, xs_norm=0.5, B=b, stop_at_drop=True) for b in b_values]
    res = run_grid(studies.amplitude_sweep, tasks, **grid_kw)
    fig, ax = _subplots(figsize=(7, 4.5))
    brs = _branches(model, grid_kw, [(0.5, b) for b in b_values], 0.9, 1.8)
    for r, br in zip(res, brs):
        drop = "none" if r.drop_beta is None else f"{r.drop_beta:.3f}"
        (line,) = ax.plot(r.beta, r.amplitude, label=f"B = {r.B:g} (drop β={drop})")
        _draw_branch(ax, br, line.get_color())
    _fold_legend(ax)
    _write_branches_csv(os.path.join(out_dir, "fig_4_4_branches.csv"), brs, lambda b: f"B={b.B:g}")
    ax.set_xlabel(BETA_LABEL)
    ax.set_ylabel(AMP_LABEL)
    ax.set_title(r"Fig 4.4: forward sweeps at $x_s = 0.5$, bi-harmonic drive")
    ax.legend(loc="upper left", fontsize=8)
    _finish(fig, ax, os.path.join(out_dir, "fig_4_4.png"))
    _write_csv(os.path.join(out_dir, "fig_4_4.csv"), ["B", "segment", "beta", "amplitude_norm", "amplitude_h1_norm"],
               _sweep_rows(res, lambda r: r.B))
    return {"drop_beta": {r.B: r.drop_beta for r in res}}


def fig_4_5(model, out_dir, grid_kw):
    """Forward (0.9 -> 1.6) then reverse (1.6 -> 0.9) sweeps at several xs, B = 0 and 2."""
    xs_values = (0.3, 0.5, 0.7)
    b_values = (0.0, 2.0)
    betas = np.round(np.arange(0.9, 1.6 + 1e-9, 0.002), 6)
    tasks = [dict(model=model, betas=betas, xs_norm=xs, B=b, direction="both") for b in b_values for xs in xs_values]
    res = run_grid(studies.amplitude_sweep, tasks, **grid_kw)
    brs = _branches(model, grid_kw, [(xs, b) for b in b_values for xs in xs_values], 0.9, 1.6)
    fig, axes = _subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, b in zip(axes, b_values):
        for r, br in [(r, br) for r, br in zip(res, brs) if r.B == b]:
            fb, fa, _ = r.segment_arrays("forward")
            rb, ra, _ = r.segment_arrays("reverse")
            (line,) = ax.plot(fb, fa, "-", label=fr"$x_s={r.xs_norm:g}$ forward")
            ax.plot(rb, ra, ":", lw=2, color=line.get_color(), label=fr"$x_s={r.xs_norm:g}$ reverse")
            _draw_branch(ax, br, line.get_color())
        _fold_legend(ax)
        ax.set_xlabel(BETA_LABEL)
        ax.set_title(f"{'single harmonic (B = 0)' if b == 0 else f'bi-harmonic B = {b:g}'}")
        ax.legend(fontsize=8, loc="upper left")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(AMP_LABEL)
    fig.suptitle("Fig 4.5: forward and reverse sweeps, single vs bi-harmonic drive")
    fig.tight_layout()
    _save_png(fig, os.path.join(out_dir, "fig_4_5.png"))
    rows = _sweep_rows(res, lambda r: f"B={r.B:g};xs={r.xs_norm:g}")
    _write_csv(os.path.join(out_dir, "fig_4_5.csv"), ["curve", "segment", "beta", "amplitude_norm", "amplitude_h1_norm"], rows)
    _write_branches_csv(os.path.join(out_dir, "fig_4_5_branches.csv"), brs, lambda b: f"B={b.B:g};xs={b.xs:g}")
    return {"drop_beta": {f"B={r.B:g},xs={r.xs_norm:g}": r.drop_beta for r in res}}


def fig_4_6(model, out_dir, grid_kw):
    """Time history across a 0.75 nm step in sample height at tau ~ 1000: single harmonic
    at beta = 1.2, bi-harmonic B = 10 at beta = 1.5 (xs = 0.5)."""
    a0_nm = model.free_amplitude_nm
    dxs = -0.75 / a0_nm
    cases = [("single harmonic, β = 1.2", dict(beta=1.2, B=0.0)), ("bi-harmonic B = 10, β = 1.5", dict(beta=1.5, B=10.0))]
    tasks = [dict(model=model, xs_norm=0.5, dxs=dxs, post_tau=2000.0, trace_decimation=2, **kw) for _, kw in cases]
    res = run_grid(studies.step_response, tasks, **grid_kw)
    _note_hits(res)
    fig, axes = _subplots(2, 2, figsize=(11, 7))
    rows = []
    for col, ((title, _), r) in enumerate(zip(cases, res)):
        ax = axes[0, col]
        ax.plot(r.tau, r.x * a0_nm, lw=0.3, color="tab:blue")
        ax.axvline(r.step_tau, color="tab:red", lw=0.8, label=f"step {dxs * a0_nm:+.2f} nm in $x_s$")
        ax.set_xlabel(r"normalized time $\tau = \omega_0 t$")
        ax.set_ylabel("tip deflection x (nm)")
        ax.set_title(f"({'ab'[col]}) {title}")
        lo_nm, hi_nm = float(np.min(r.x)) * a0_nm, float(np.max(r.x)) * a0_nm
        ax.set_ylim(lo_nm - 0.05 * (hi_nm - lo_nm), hi_nm + 0.3 * (hi_nm - lo_nm))  # room for the legend
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(True, alpha=0.3)
        ax = axes[1, col]
        pp_nm = 2 * r.period_amplitude * a0_nm
        ax.plot(r.period_tau, pp_nm, ".-", ms=2, lw=0.8, label="peak-to-peak per period")
        ax.axvline(r.step_tau, color="tab:red", lw=0.8)
        ax.axvline(r.step_tau + r.settling_tau, color="k", ls=":", lw=0.8,
                   label=fr"settled (2 %) after {r.settling_tau:.0f} $\tau$")
        change = 2 * (r.amplitude_after - r.amplitude_before) * a0_nm
        ax.set_xlabel(r"normalized time $\tau = \omega_0 t$")
        ax.set_ylabel("peak-to-peak amplitude (nm)")
        ax.set_title(f"({'cd'[col]}) change {change:+.2f} nm p-p, S = {r.sensitivity:.2f}")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(True, alpha=0.3)
        rows += [[title, "period", float(t), float(a)] for t, a in zip(r.period_tau, pp_nm)]
    fig.suptitle("Fig 4.6: response to a 0.75 nm step in sample height ($x_s$ = 0.5)")
    fig.tight_layout()
    _save_png(fig, os.path.join(out_dir, "fig_4_6.png"))
    for (title, _), r in zip(cases, res):
        rows += [[title, "trace", float(t), float(x * a0_nm)] for t, x in zip(r.tau[::5], r.x[::5])]
    _write_csv(os.path.join(out_dir, "fig_4_6.csv"), ["case", "kind", "tau", "value_nm"], rows)
    return {"sensitivity": [r.sensitivity for r in res], "settling_tau": [r.settling_tau for r in res]}


def fig_4_7(model, out_dir, grid_kw):
    """Peak sensitivity (at the highest beta of the high-amplitude state) vs xs."""
    xs_values = (0.3, 0.4, 0.5, 0.6, 0.7)
    b_values = (0.0, 2.0, 5.0, 10.0)
    res = studies.peak_sensitivity(model, xs_values, b_values, beta_step=0.004, **grid_kw)
    _note_hits(res)
    fig, ax = _subplots(figsize=(7, 4.5))
    rows = []
    for i, b in enumerate(b_values):
        part = res[i * len(xs_values):(i + 1) * len(xs_values)]
        ax.plot([p.xs_norm for p in part], [np.nan if p.sensitivity is None else p.sensitivity for p in part],
                "o-", label=f"B = {b:g}")
        rows += [[b, p.xs_norm, p.beta_peak, p.drop_beta, p.amplitude_before, p.amplitude_after, p.sensitivity]
                 for p in part]
    ax.set_xlabel(XS_LABEL)
    ax.set_ylabel(r"peak sensitivity $S = \Delta(A/A_0)/\Delta x_s$ (dimensionless)")
    ax.set_title(r"Fig 4.7: sensitivity at the highest $\beta$ of the high-amplitude state")
    ax.legend()
    _finish(fig, ax, os.path.join(out_dir, "fig_4_7.png"))
    _write_csv(os.path.join(out_dir, "fig_4_7.csv"),
               ["B", "xs_norm", "beta_peak", "drop_beta", "amplitude_before", "amplitude_after", "sensitivity"], rows)
    return {}


def fig_folds(model, out_dir, grid_kw):
    """Fold beta versus xs for several B: where the response is bistable."""
    xs_values = (0.3, 0.4, 0.5, 0.6, 0.7)
    b_values = (0.0, 2.0, 5.0, 10.0)
    brs = _branches(model, grid_kw, [(xs, b) for b in b_values for xs in xs_values], 0.9, 2.0)
    fig, ax = _subplots(figsize=(7, 4.5))
    rows = []
    for i, b in enumerate(b_values):
        part = brs[i * len(xs_values):(i + 1) * len(xs_values)]
        # the high branch's end (largest drop beta) and the low branch's end below it
        drops = [max((f.beta for f in br.folds if f.kind == "drop"), default=np.nan) for br in part]
        jumps = [max((f.beta for f in br.folds if f.kind == "jump" and f.beta < d), default=np.nan)
                 for br, d in zip(part, drops)]
        (line,) = ax.plot(xs_values, drops, "v-", label=f"B = {b:g}: drop fold (high branch ends)")
        ax.plot(xs_values, jumps, "^--", color=line.get_color(), label=f"B = {b:g}: jump fold (low branch ends)")
        ax.fill_between(xs_values, jumps, drops, color=line.get_color(), alpha=0.08)
        for br in part:
            rows += [[b, br.xs, f.kind, f.beta, f.amplitude] for f in br.folds]
    ax.set_xlabel(XS_LABEL)
    ax.set_ylabel(r"fold frequency $\beta$")
    ax.set_title("Fold map: bistable between the jump and drop folds")
    ax.legend(fontsize=7, loc="center right")
    _finish(fig, ax, os.path.join(out_dir, "fig_folds.png"))
    _write_csv(os.path.join(out_dir, "fig_folds.csv"), ["B", "xs_norm", "kind", "beta", "amplitude_norm"], rows)
    return {"folds": len(rows)}


FIGURE_FUNCS: dict[str, Callable] = {
    "3.6": fig_3_6, "3.7": fig_3_7, "4.3": fig_4_3, "4.4": fig_4_4,
    "4.5": fig_4_5, "4.6": fig_4_6, "4.7": fig_4_7, "folds": fig_folds,
}


def _fmt(v):
    """Short text of a progress value (floats to 4 significant digits)."""
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.4g}"
    return str(v)


#: Figures that also write ``fig_X_Y_branches.csv`` (the continued branches).
BRANCH_FIGURES = ("3.6", "3.7", "4.4", "4.5")


def figure_files(name: str) -> list[str]:
    """The file names figure ``name`` writes (PNG, CSV and, for :data:`BRANCH_FIGURES`,
    the branches CSV)."""
    stem = f"fig_{name.replace('.', '_')}"
    return [f"{stem}.png", f"{stem}.csv"] + ([f"{stem}_branches.csv"] if name in BRANCH_FIGURES else [])


def write_figures(out_dir: str, *, only=None, model: CantileverModel | None = None, executor=None,
                  scheduler: str | None = None, max_workers: int | None = None, stream=None,
                  overwrite: bool = False) -> list[str]:
    """Compute and write the figures (``only``: subset of :data:`FIGURES`) into the folder
    ``out_dir``, which is claimed (``FolderLock``) for the whole call. Returns the PNG
    paths. One progress line per figure goes to ``stream`` (default stderr).

    Every file is written atomically; an existing one is refused before anything is
    computed unless ``overwrite``. Raises InputError (``only``), OutputError (``out``:
    unusable folder, existing file) or FolderBusy (another writer holds the folder)."""
    from afm_lab.errors import InputError

    names = list(FIGURES) if not only else list(only)
    for n in names:
        if n not in FIGURE_FUNCS:
            raise InputError("only", n, f"one of {', '.join(FIGURES)}")
    check_output_folder(out_dir, "out")
    with FolderLock(out_dir, owner="afm-lab figures"):
        # checked under the lock, before the (minutes of) computing
        for n in names:
            for fname in figure_files(n):
                check_new_file(os.path.join(out_dir, fname), "out", overwrite)
        _WRITE["overwrite"] = overwrite
        try:
            return _compute_and_write(out_dir, names, model, executor, scheduler, max_workers, stream)
        finally:
            _WRITE["overwrite"] = False


def _compute_and_write(out_dir: str, names: list[str], model: CantileverModel | None, executor,
                       scheduler: str | None, max_workers: int | None, stream) -> list[str]:
    model = model or CantileverModel()
    out = stream if stream is not None else sys.stderr
    own = None
    if executor in (None, "process") and scheduler is None:
        # One pool for all figures: worker start-up (imports, cached kernels) is paid once.
        own = executor = cf.ProcessPoolExecutor(max_workers or default_workers(),
                                                mp_context=multiprocessing.get_context("spawn"))
    grid_kw = dict(executor=executor, scheduler=scheduler, max_workers=max_workers)
    paths = []
    try:
        for i, name in enumerate(names):
            t0 = time.perf_counter()
            _HITS.clear()
            info = FIGURE_FUNCS[name](model, out_dir, grid_kw)
            if _HITS:
                info = dict(info, max_periods_hit=f"{len(_HITS)} point(s), first beta={_HITS[0]:.4f}")
            path = os.path.join(out_dir, f"fig_{name.replace('.', '_')}.png")
            paths.append(path)
            extra = "" if not info else " " + ", ".join(f"{k}={_fmt(v)}" for k, v in info.items())
            out.write(f"figures [{i + 1}/{len(names)}] Fig {name} -> {path} "
                      f"({time.perf_counter() - t0:.1f} s){extra}\n")
            out.flush()
    finally:
        if own is not None:
            own.shutdown(wait=True, cancel_futures=True)
    return paths
