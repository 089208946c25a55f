"""The headless demo: the whole study against the virtual AFM, in virtual time, with
noise and drift on and a fixed seed.

tune -> calibrate -> approach -> frequency response (B = 0 and one bi-harmonic B) ->
step-sensitivity series for B/Q in {0, 0.05, 0.1, 0.15} -> simulated imaging (a
calibration grating scanned at B/Q = 0, 0.05, 0.1 as the thesis's Table 4.5, envelope
model, errors against the true topography) -> report (``report.html`` with PNG figures
and ``summary.json`` in the output directory, one run file per procedure and per image
in ``DIR/runs``, the scans' ``.gwy`` exports in ``DIR/imaging``).

``quick`` shrinks the sweeps and repeats for tests (< 1 min); the full demo keeps the
thesis's 15 repeats and 1000-cycle windows (< 5 min on a 2-core machine).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from afm_lab.config.limits import LAB
from afm_lab.errors import InputError
from afm_lab.files import (LOCK_NAME, PART_SUFFIX, FolderLock, OutputError, check_output_folder, claim_final_name,
                           make_folder, temp_name, write_json)
from afm_lab.experiments.approach import Approach, ApproachParams
from afm_lab.experiments.base import STATUS_CANCELLED, STATUS_COMPLETED, STATUS_FAILED, Progress, as_progress, make_safe
from afm_lab.experiments.calibrate import Calibrate, CalibrateParams
from afm_lab.experiments.freqresp import FreqResp, FreqRespParams
from afm_lab.experiments.series import Series, SeriesParams
from afm_lab.experiments.tune import Tune, TuneParams

#: B/Q of the step-sensitivity series (thesis Table 4.4's settings).
SERIES_B_OVER_Q = LAB.series_b_over_q

#: The bi-harmonic B of the frequency-response comparison: a small B, as in Figure 4.11,
#: whose drop frequency stays inside the sweep.
FREQRESP_B = 2.0
#: Nominal resonance entered for tuning (the cantilever box's range centre, section 3.3.2).
TUNE_NOMINAL_HZ = 300e3

#: B/Q of the imaging section: the settings of the thesis's Table 4.5
#: (``report.THESIS_TABLE_4_5_SHARPNESS``).
IMAGING_B_OVER_Q = (0.0, 0.05, 0.1)


@dataclass
class DemoSettings:
    """Everything the demo varies between quick and full."""

    quick: bool = False
    seed: int = 0
    target_free_amplitude_nm: float = LAB.free_amplitude_nm
    setpoint_fraction: float = 0.8
    freqresp_start_hz: float = 290e3
    freqresp_stop_hz: float = 385e3
    freqresp_step_hz: float = 250.0
    freqresp_distances: tuple = (0.8, 0.7)
    freqresp_acquire_cycles: int = 300
    series_repeats: int = LAB.step_repeats
    series_window_cycles: int = LAB.step_window_cycles
    series_step_nm: float = 0.75
    tune_coarse_points: int = 31
    tune_fine_points: int = 31
    #: The imaging section: a grating (``sim.imaging.samples.Grating`` defaults) scanned
    #: with the envelope model; 64 x 32 px at 1 Hz keeps it within seconds.
    imaging_b_over_q: tuple = IMAGING_B_OVER_Q
    imaging_size_um: float = 2.0
    imaging_pixels: int = 64
    imaging_lines: int = 32
    imaging_line_rate_hz: float = 1.0
    imaging_model: str = "envelope"
    #: run_scan's own PNGs per scan (five, a few seconds each here); without them the
    #: report's imaging figure shows every scan's images and profile.
    imaging_pngs: bool = False

    @classmethod
    def for_mode(cls, quick: bool, seed: int = 0) -> "DemoSettings":
        if not quick:
            return cls(quick=False, seed=seed)
        return cls(quick=True, seed=seed, freqresp_stop_hz=366e3, freqresp_step_hz=1000.0,
                   freqresp_distances=(0.8,), freqresp_acquire_cycles=150,
                   series_repeats=4, series_window_cycles=400, tune_coarse_points=15, tune_fine_points=15)


@dataclass
class DemoResult:
    """Results of every stage, the run files and the report's paths."""

    out_dir: str
    status: str = STATUS_COMPLETED
    message: str = ""
    settings: dict = field(default_factory=dict)
    results: dict = field(default_factory=dict)  # stage -> ProcedureResult
    run_files: list = field(default_factory=list)
    report_html: str | None = None
    summary_json: str | None = None
    summary: dict = field(default_factory=dict)
    elapsed_s: float = 0.0
    rig_time_s: float = 0.0
    #: Live objects for the report (not serialized): the series' step records and the loop.
    series_records: list = field(default_factory=list, repr=False)
    zloop: object = field(default=None, repr=False)
    stage_times: dict = field(default_factory=dict)  # stage -> (start, end) rig seconds
    #: The imaging section: ``status``, ``message``, ``sample`` (its as_dict),
    #: ``scans`` (one dict per B: ``B``, ``b_over_q``, ``report`` (ScanReport), ``metrics``).
    imaging: dict = field(default_factory=dict)


def _leftover(p: Path) -> bool:
    """True for what holds no earlier result: the lock file, a writer's hidden ``.part``
    temporary (``afm-lab runs recover`` salvages those), a folder of nothing else."""
    if p.name == LOCK_NAME or (p.name.startswith(".") and p.name.endswith(PART_SUFFIX)):
        return True
    if p.is_dir() and not p.is_symlink():
        return all(_leftover(q) for q in p.iterdir())
    return False


def check_demo_folder(out: Path, overwrite: bool = False) -> None:
    """Refuse an output folder that holds files of an earlier run (anything but the lock
    file and an interrupted run's hidden ``.part`` leftovers), unless ``overwrite``: then
    its files are replaced one by one, each atomically, and the folder itself is never
    removed or renamed. Raises OutputError (``out``)."""
    if not out.is_dir() or overwrite:
        return
    held = sorted(p.name for p in out.iterdir() if not _leftover(p))
    if held:
        raise OutputError("out", out, "a new or empty folder",
                          f"it holds an earlier run's files ({', '.join(held[:3])}{', ...' if len(held) > 3 else ''}); "
                          "pass --overwrite to replace them, or choose another folder")


def demo_rig(seed: int = 0):
    """The demo's virtual AFM: imperfections on (``demo_config``), virtual clock. The
    plant integrates with the physics core's converged step by default, so the frequency
    response can be compared with the core's sweep."""
    from afm_lab.instruments.rig import build_sim_rig

    return build_sim_rig(plant={"demo": True}, seed=seed)


def run_demo(out_dir: str | Path, quick: bool = False, seed: int = 0, progress=None,
             cancel: threading.Event | None = None, rig=None, write_report: bool = True,
             settings: DemoSettings | None = None, overwrite: bool = False) -> DemoResult:
    """Run the whole demo into the folder ``out_dir``, claimed (``FolderLock``) for the
    whole run. A folder holding an earlier run's files is refused unless ``overwrite``;
    then each file is replaced atomically when its new version is complete (run files
    too), so an interrupted run leaves the earlier files, never a half file.

    ``settings`` overrides what ``quick`` selects (tests use an even smaller demo).
    ``progress(fraction, status)`` receives overall progress; ``cancel`` stops it at the
    next cancel point (the rig is left safe, the run files written so far are valid).
    Returns a ``DemoResult``; raises OutputError (an InputError) for an unusable
    ``out_dir`` and FolderBusy (an InstrumentBusy) when another writer holds it, both
    before anything runs.
    """
    out = check_output_folder(out_dir, "out")
    with FolderLock(out, owner="afm-lab demo", requester="this demo"):
        # checked under the lock: the earlier run's files cannot change meanwhile
        check_demo_folder(out, overwrite)
        return _run_demo(out, quick, seed, progress, cancel, rig, write_report, settings, overwrite)


def _run_demo(out: Path, quick: bool, seed: int, progress, cancel: threading.Event | None, rig,
              write_report: bool, settings: DemoSettings | None, overwrite: bool) -> DemoResult:
    runs = make_folder(out / "runs", "out")
    s = settings if settings is not None else DemoSettings.for_mode(quick, seed)
    prog = as_progress(progress)
    cancel = cancel if cancel is not None else threading.Event()
    rig = rig if rig is not None else demo_rig(s.seed)
    t0 = time.perf_counter()
    rig_t0 = rig.clock.now()
    demo = DemoResult(out_dir=str(out), settings=dict(s.__dict__))
    # Each stage's share of the progress bar, from measured stage times (bench_experiments).
    if s.quick:
        shares = {"tune": (0.0, 0.05), "calibrate": (0.05, 0.15), "approach": (0.15, 0.27),
                  "freqresp": (0.27, 0.46), "series": (0.46, 0.8), "imaging": (0.8, 0.9)}
    else:
        shares = {"tune": (0.0, 0.02), "calibrate": (0.02, 0.05), "approach": (0.05, 0.08),
                  "freqresp": (0.08, 0.72), "series": (0.72, 0.9), "imaging": (0.9, 0.96)}
    zloop = None

    def stage(name: str, proc, **kw):
        lo, hi = shares[name]
        path = runs / f"{len(demo.results) + 1:02d}_{name}.h5"
        # Run files refuse an existing name; replacing an earlier run's file happens
        # once the new one is complete (a hidden name until then).
        run_path = temp_name(path) if overwrite and path.exists() else path
        t_start = rig.clock.now()
        try:
            res = proc.run(rig, progress=prog.sub(lo, hi), cancel=cancel, run_path=run_path, **kw)
        except Exception as exc:  # noqa: BLE001 - the report shows what the stages got
            res = proc.partial_result()
            res.status, res.message = "failed", f"{type(exc).__name__}: {exc}"
            res.run_path = str(run_path) if run_path.exists() else None
        if run_path != path and res.run_path == str(run_path):
            res.run_path = str(claim_final_name(run_path, path, "out", overwrite=True))
        demo.results[name] = res
        demo.stage_times[name] = (t_start, rig.clock.now())
        if res.run_path:
            demo.run_files.append(res.run_path)
        if res.status != STATUS_COMPLETED:
            demo.status, demo.message = res.status, f"{name}: {res.message}"
        return res

    try:
        tune = stage("tune", Tune(TuneParams(nominal_hz=TUNE_NOMINAL_HZ, span_hz=30e3,
                                             coarse_points=s.tune_coarse_points, fine_points=s.tune_fine_points,
                                             target_free_amplitude_nm=s.target_free_amplitude_nm)))
        if tune.completed:
            cal = stage("calibrate", Calibrate(CalibrateParams(freq_hz=tune.f0_hz, drive_v=tune.drive_v)))
        if demo.status == STATUS_COMPLETED:
            # Tuning converted nm to volts with the lab's nominal factor; now that the
            # factor is calibrated, scale the drive to the requested free amplitude.
            factor = cal.conversion_nm_per_v
            drive_v = tune.drive_v * s.target_free_amplitude_nm / (cal.free_amplitude_v * factor)
            demo.settings["drive_v"] = drive_v
            demo.settings["photodiode_nm_per_v"] = factor
            appr = stage("approach", Approach(ApproachParams(freq_hz=tune.f0_hz, drive_v=drive_v,
                                                             setpoint_fraction=s.setpoint_fraction,
                                                             photodiode_nm_per_v=factor)))
            zloop = getattr(appr, "zloop", None)
        if demo.status == STATUS_COMPLETED:
            err_slope = (appr.error_free_v - appr.error_stop_v) / (appr.free_amplitude_v - appr.stop_amplitude_v)
            stage("freqresp", FreqResp(FreqRespParams(
                start_hz=s.freqresp_start_hz, stop_hz=s.freqresp_stop_hz, step_hz=s.freqresp_step_hz,
                direction="up", drive_v=drive_v, B_values=(0.0, FREQRESP_B),
                setpoint_fractions=tuple(s.freqresp_distances), reference_hz=tune.f0_hz,
                free_amplitude_v=appr.free_amplitude_v, error_per_amplitude=err_slope,
                acquire_cycles=s.freqresp_acquire_cycles)), zloop=zloop)
        if demo.status == STATUS_COMPLETED:
            series = Series(SeriesParams(
                freq_hz=tune.f0_hz, drive_v=drive_v, q=tune.q, b_over_q=SERIES_B_OVER_Q,
                repeats=s.series_repeats, step_nm=s.series_step_nm, window_cycles=s.series_window_cycles,
                photodiode_nm_per_v=factor, save_records=True))
            stage("series", series, zloop=zloop)
            demo.series_records = series.records
    finally:
        if demo.status != STATUS_COMPLETED or cancel.is_set():
            make_safe(rig, zloop)
    if demo.status == STATUS_COMPLETED and not cancel.is_set():
        # Simulation only (no instrument): the rig stays as the series left it.
        _imaging(demo, s, out, runs, prog.sub(*shares["imaging"]), cancel, overwrite)
    demo.zloop = zloop
    demo.elapsed_s = time.perf_counter() - t0
    demo.rig_time_s = rig.clock.now() - rig_t0
    if write_report:
        from afm_lab.experiments.report import write_report as _write
        from afm_lab.runfile import json_default

        prog(0.96 if not s.quick else 0.9, "report: figures")
        demo.report_html, demo.summary_json, demo.summary = _write(out, demo, rig, overwrite=overwrite)
        demo.elapsed_s = time.perf_counter() - t0
        # elapsed_s in the summary includes the report itself (this run's own file: replaced)
        demo.summary["elapsed_s"] = demo.elapsed_s
        write_json(demo.summary_json, demo.summary, overwrite=True, field="out", default=json_default)
    prog(1.0, "demo done" if demo.status == STATUS_COMPLETED else f"demo {demo.status}")
    return demo


def imaging_entries(s: DemoSettings, B: float):
    """The scan entries of the demo's imaging section at the bi-harmonic gain ``B``:
    the settings' size, pixels, lines, line rate, setpoint and model, the rest the
    scan's defaults (``ScanEntries``). Raises InputError for bad settings."""
    from afm_lab.sim.imaging.settings import ScanEntries, check_scan

    return check_scan(ScanEntries(size_um=s.imaging_size_um, pixels=s.imaging_pixels, lines=s.imaging_lines,
                                  line_rate_hz=s.imaging_line_rate_hz, setpoint_fraction=s.setpoint_fraction,
                                  B=B, model=s.imaging_model))


def _imaging(demo: DemoResult, s: DemoSettings, out: Path, runs: Path, prog: Progress,
             cancel: threading.Event, overwrite: bool) -> None:
    """The imaging section: a grating scanned at each of ``s.imaging_b_over_q`` (B = B/Q
    x the scan cantilever's Q) through ``experiments.imaging.run_scan``, one run file
    each in ``runs``, its Gwyddion export in ``out/imaging/image_B<B>.gwy`` (and
    run_scan's PNGs in ``out/imaging/B<B>/`` with ``s.imaging_pngs``); the metrics
    against the truth into ``demo.imaging``. A failure or a cancel ends the section and
    sets the demo's status; the scans finished before it stay (a cancelled scan with its
    lines done)."""
    from afm_lab.analysis.ground_truth import image_metrics
    from afm_lab.experiments.imaging import run_scan, sample_from_spec
    from afm_lab.sim.physics.params import THESIS_MODEL

    sample = sample_from_spec("grating")
    info: dict = {"status": STATUS_COMPLETED, "message": "", "sample": sample.as_dict(), "q": THESIS_MODEL.q,
                  "scans": []}
    demo.imaging = info
    n = len(s.imaging_b_over_q)
    first = len(demo.results) + 1  # run files numbered on after the procedures'
    for k, b_over_q in enumerate(s.imaging_b_over_q):
        B = float(b_over_q) * THESIS_MODEL.q
        label = f"imaging: B = {B:g} (B/Q = {b_over_q:g})"
        sub = prog.sub(k / n, (k + 1) / n)
        sub(0.0, label)
        try:
            entries = imaging_entries(s, B)
            folder = make_folder(out / "imaging", "out")
            png_dir = make_folder(folder / f"B{B:g}", "out") if s.imaging_pngs else None

            def on_line(i: int, result, sub=sub, label=label, lines=entries.lines) -> None:
                sub((i + 1) / lines, f"{label}, line {i + 1}/{lines}")

            path = runs / f"{first + k:02d}_image_B{B:g}.h5"
            # Run files are never overwritten: an earlier run's is replaced once the new
            # one is complete (a hidden name until then), as the procedures' are.
            run_path = temp_name(path) if overwrite and path.exists() else path
            report = run_scan(sample, entries, out=run_path, gwy=folder / f"image_B{B:g}.gwy", png_dir=png_dir,
                              overwrite=overwrite, on_line=on_line, cancelled=cancel.is_set)
            if run_path != path and str(run_path) in map(str, report.files):
                final = str(claim_final_name(run_path, path, "out", overwrite=True))
                report.files = [final if str(f) == str(run_path) else str(f) for f in report.files]
                if getattr(report, "run_path", None) is not None:
                    setattr(report, "run_path", final)  # noqa: B010 - a field of the completed ScanReport
        except Exception as exc:  # noqa: BLE001 - the report shows what the section got
            info["status"], info["message"] = STATUS_FAILED, f"B = {B:g}: {type(exc).__name__}: {exc}"
            break
        r = report.result
        if r.lines_done == 0:
            info["status"], info["message"] = STATUS_CANCELLED, f"cancelled before B = {B:g}"
            break
        # run_scan computes the metrics; the same function fills them in if it gave none
        # (none for a scan cancelled too early for an image: the table shows "-").
        metrics = dict(report.metrics)
        if not metrics:
            try:
                metrics = image_metrics(r.image("height", "trace"), r.image("height", "retrace"), r.truth_nm)
            except InputError:
                metrics = {}
        info["scans"].append({"B": B, "b_over_q": float(b_over_q), "report": report, "metrics": metrics})
        demo.run_files += [str(f) for f in report.files if str(f).endswith(".h5")]
        if not r.complete:
            info["status"], info["message"] = STATUS_CANCELLED, f"cancelled at B = {B:g}, line {r.lines_done}"
            break
    if info["status"] != STATUS_COMPLETED:
        demo.status, demo.message = info["status"], f"imaging: {info['message']}"


def terminal_progress(stream=None, min_interval_s: float = 0.5):
    """A progress callback for the terminal: one line per stage change or at most every
    ``min_interval_s`` wall seconds, with the elapsed time and an estimate of the rest."""
    import sys

    out = stream if stream is not None else sys.stderr
    state = {"last_t": -1e9, "last_stage": None, "t0": time.perf_counter()}

    def report(fraction: float, status: str = "") -> None:
        now = time.perf_counter()
        stage = status.split(":")[0].split(" ")[0]
        if stage == state["last_stage"] and now - state["last_t"] < min_interval_s and fraction < 1.0:
            return
        state["last_t"], state["last_stage"] = now, stage
        elapsed = now - state["t0"]
        eta = f", ~{elapsed * (1 - fraction) / fraction:4.0f} s left" if fraction > 0.02 else ""
        out.write(f"[{100 * fraction:5.1f}%] {elapsed:5.1f} s{eta}  {status}\n")
        out.flush()

    return report


__all__ = ["DemoResult", "DemoSettings", "Progress", "demo_rig", "imaging_entries", "run_demo",
           "terminal_progress"]
