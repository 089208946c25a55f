"""Simulated imaging as a procedure: a sample from its spec, a raster scan, the run
file, the exports and the metrics against the truth (``afm-lab image``, the Imaging
panel, the demo).

Contract for the CLI, the GUI and the demo: ``sample_from_spec`` builds the sample;
``run_scan`` scans it and writes what was asked; ``ScanReport.summary()`` holds the
stable JSON keys of ``afm-lab image scan --json``; ``run_compare`` scans one sample at
several B (the Table 4.5 analogue, ``compare_table``).

Height maps from files. ``.gwy`` / ``.gsf`` carry their geometry: the first channel
whose z unit is a length (m, nm, ...; or no unit) is the topography, converted to nm,
and its real size (in a length unit) is the map's size (``channel``: another channel by
its title). ``.npy``, ``.npz`` (the first array, or ``channel`` by name) and text
matrices carry none: their values are heights in nm and the map spans
the scan square (``size_um`` by ``size_um``), so a measured image re-imaged at its own
size reproduces it pixel for pixel.

The run file (``afm_lab.runfile``): settings ``scan`` (the ``ScanEntries``), ``sample``
(``as_dict()``), ``cantilever`` and ``plant`` (model, tick, free amplitude, setpoint,
resonance); images ``height_trace``, ``height_retrace``, ``error_trace``,
``error_retrace``, ``phase_trace``, ``phase_retrace`` and ``truth`` (x/y in um, z in nm
or deg; the lines scanned only: a cancelled scan stores its first ``lines_done``
rows); the table ``psd_fast_axis`` of the height trace; the table ``scan_lines``
(``LINES_TABLE``: every line's pixels as scanned, appended line by line, so a killed
run's journal keeps them and ``afm-lab runs recover`` gives them back as this table,
not as images); results ``metrics`` (``analysis.ground_truth.image_metrics`` plus
lines done and completeness) and ``procedure`` (status ``completed`` or ``cancelled``,
as every procedure writes). A scan stopped before its last line (cancel, Ctrl-C) is
finalized with ``complete`` False and ``interrupted`` True at the root.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from typing import Any
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from afm_lab import interrupts
from afm_lab.analysis.ground_truth import height_error_nm, image_metrics
from afm_lab.analysis.images import psd_fast_axis
from afm_lab.analysis.io_images import ImageSet, load_image, si_base_unit
from afm_lab.config.limits import LAB
from afm_lab.errors import InputError
from afm_lab.files import RUN_FILE_HINT, check_new_file, check_output_folder, make_folder, save_figure
from afm_lab.runfile import RunImage, RunWriter, export_gwy_channels
from afm_lab.sim.imaging.raster import CHANNELS, ImageResult, scan_image
from afm_lab.sim.imaging.samples import MAX_HEIGHT_NM, SAMPLE_CLASSES, ArraySample, Sample, make_sample
from afm_lab.sim.imaging.settings import ScanEntries, check_scan
from afm_lab.sim.physics.params import THESIS_MODEL, CantileverModel

#: Keys of ``ScanReport.summary()`` (``afm-lab image scan --json``), in order.
SUMMARY_KEYS = ("lines", "pixels", "elapsed_s", "height_error_rms_nm", "edge_error_rms_nm",
                "trace_retrace_rms_nm", "sharpness_radius", "files")

#: Keys of one row of ``run_compare`` (``afm-lab image compare --json``), in table order.
COMPARE_KEYS = ("B", "B_over_Q", "sharpness_radius", "trace_retrace_rms_nm", "height_error_rms_nm",
                "edge_error_rms_nm", "elapsed_s", "lines", "pixels", "files")

#: Smallest height map (pixels per side) a file sample may have: below it there is no
#: topography worth scanning, only an interpolated ramp.
MIN_MAP_PIXELS = 4

#: Procedure status in the run file's ``procedure`` result (as ``experiments.base``).
STATUS_COMPLETED = "completed"
STATUS_CANCELLED = "cancelled"

#: Names of the images in the run file and the ``.gwy`` export, with their titles.
IMAGE_TITLES = {
    "height_trace": "Height (trace)", "height_retrace": "Height (retrace)",
    "error_trace": "Amplitude error (trace)", "error_retrace": "Amplitude error (retrace)",
    "phase_trace": "Phase (trace)", "phase_retrace": "Phase (retrace)",
    "truth": "True topography",
}

#: The PNGs ``run_scan`` writes into ``png_dir`` (suffixes after the prefix).
PNG_NAMES = ("height_trace", "height_retrace", "truth", "height_error", "line_profile", "phase_trace")

_LENGTH_TO_NM = 1e9
_LENGTH_TO_UM = 1e6


def _is_file_spec(spec: str) -> bool:
    p = Path(spec)
    return bool(p.suffix) or os.sep in spec or "/" in spec or p.exists()


def sample_from_spec(spec: str, channel: str | None = None, **fields) -> Sample:
    """A built-in sample by name (``grating``, ...: ``samples.make_sample`` with
    ``fields``) or a height map loaded from a file path (``.gwy``, ``.gsf``, ``.npy``,
    ``.npz`` or a text matrix; see the module for units and size). A file sample takes
    the fields ``size_um`` (the real size of a map without geometry, um; required
    then) and ``channel`` (the channel title or ``.npz`` array name to scan; default
    the first height channel / array); ``second_modulus_gpa`` is refused (a file has no
    material map). What was loaded (file, channel, size, z factor to nm) is the
    sample's ``source``. Raises InputError naming ``sample`` / ``--sample``,
    ``--channel`` or the field."""
    spec = str(spec)
    if spec in SAMPLE_CLASSES or not _is_file_spec(spec):
        fields.pop("size_um", None)
        if channel is not None:
            raise InputError("--channel", channel, "a channel of a height-map file sample, not of a built-in one")
        return make_sample(spec, **fields)
    size_um = fields.pop("size_um", None)
    bad = sorted(k for k, v in fields.items() if v is not None)
    if bad:
        raise InputError(bad[0], fields[bad[0]], "not a field of a height-map file sample (it has none)")
    return _sample_from_file(Path(spec), size_um, channel)


_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_FILE_KINDS = "a height-map file (.gwy, .gsf, .npy, .npz, text)"


def _check_file_kind(path: Path) -> None:
    """Refuse, before loading, the files ``load_image`` would misread as a sample: a run
    file (HDF5) and an ``.npy`` that is not one 2-D array."""
    if not path.is_file():
        return
    with path.open("rb") as fh:
        head = fh.read(len(_HDF5_MAGIC))
    if head == _HDF5_MAGIC or path.suffix.lower() in (".h5", ".hdf5", ".nxs"):
        raise InputError("--sample", str(path), _FILE_KINDS,
                         "unsupported format (a run file: export an image first with afm-lab runs export)")
    if path.suffix.lower() == ".npy":
        try:
            with path.open("rb") as fh:
                version = np.lib.format.read_magic(fh)
                shape = (np.lib.format.read_array_header_1_0(fh) if version == (1, 0)
                         else np.lib.format.read_array_header_2_0(fh))[0]
        except (ValueError, OSError):
            return  # load_image says what is wrong with it
        if len(shape) != 2:
            raise InputError("--sample", str(path), "an .npy holding one 2-D height map (rows y, columns x, nm)",
                             f"got shape {tuple(shape)}")


def _height_channel(img: ImageSet, channel: str | None = None
                    ) -> tuple[str, np.ndarray, float, float | None, float | None]:
    """(name, heights in nm, z factor, x real um, y real um) of ``channel`` or else the
    first height channel."""
    if channel is not None and channel not in img.channels:
        raise InputError("--channel", channel, f"a channel of {img.path.name}: " + ", ".join(img.channels))
    found = []
    for name, data in img.channels.items():
        if channel is not None and name != channel:
            continue
        geom = img.geometry.get(name)
        if geom is None:
            return name, np.asarray(data, dtype=float), 1.0, None, None
        z_unit, z_factor = si_base_unit(geom.z_unit)
        found.append(f"{name}: {geom.z_unit or 'no unit'}")
        if z_unit not in ("", "m"):
            continue
        z_to_nm = 1.0 if z_unit == "" else z_factor * _LENGTH_TO_NM
        xy_unit, xy_factor = si_base_unit(geom.xy_unit)
        if xy_unit == "m":
            return name, np.asarray(data, dtype=float) * z_to_nm, z_to_nm, geom.x_real * xy_factor * _LENGTH_TO_UM, \
                geom.y_real * xy_factor * _LENGTH_TO_UM
        if xy_unit == "":
            return name, np.asarray(data, dtype=float) * z_to_nm, z_to_nm, None, None
        raise InputError("--sample", str(img.path), "a height map whose x/y size is a length",
                         f"channel {name} has x/y unit {geom.xy_unit!r}")
    raise InputError("--channel" if channel is not None else "--sample", channel or str(img.path),
                     "a height channel (z unit a length: m, nm, ...)", "found " + "; ".join(found))


def _sample_from_file(path: Path, size_um: float | None, channel: str | None = None) -> ArraySample:
    _check_file_kind(path)
    img = load_image(path, field="--sample")
    name, heights_nm, z_to_nm, x_um, y_um = _height_channel(img, channel)
    if min(heights_nm.shape) < MIN_MAP_PIXELS:
        raise InputError("--sample", str(path), f"a height map of at least {MIN_MAP_PIXELS} x {MIN_MAP_PIXELS} pixels",
                         f"channel {name} is {heights_nm.shape[1]} x {heights_nm.shape[0]}")
    bad = int(np.count_nonzero(~np.isfinite(heights_nm)))
    if bad:
        raise InputError("--sample", str(path), "a height map without NaN or infinite pixels",
                         f"channel {name} has {bad}")
    peak = float(np.max(np.abs(heights_nm)))
    if peak > MAX_HEIGHT_NM:
        raise InputError("--sample", str(path), f"heights within +-{MAX_HEIGHT_NM:g} nm (the Z range)",
                         f"channel {name} reaches {peak:.3g} nm")
    if x_um is None or y_um is None:
        if size_um is None:
            raise InputError("size_um", None, "the real size of a height map without geometry (.npy, .npz, text)")
        if not (math.isfinite(size_um) and size_um > 0):
            raise InputError("size_um", size_um, "> 0 um")
        x_um = y_um = float(size_um)
    ny, nx = heights_nm.shape
    source = {"file": str(path), "channel": name, "channels": list(img.channels), "pixels": [ny, nx],
              "z_to_nm": z_to_nm}
    return ArraySample(heights_nm, x_real_um=float(x_um), y_real_um=float(y_um), name=path.name, source=source)


@dataclass
class ScanReport:
    """What a scan gave: the images, the metrics against the truth, the files written,
    and the procedure status (``completed`` or ``cancelled``)."""

    result: ImageResult
    metrics: dict = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    status: str = STATUS_COMPLETED
    run_path: str | None = None

    def summary(self) -> dict:
        """The stable summary (``SUMMARY_KEYS``)."""
        r = self.result
        out: dict[str, Any] = {"lines": r.lines_done, "pixels": r.entries.pixels, "elapsed_s": r.elapsed_s}
        for key in SUMMARY_KEYS[3:-1]:
            out[key] = self.metrics.get(key)
        out["files"] = list(self.files)
        return out


def scan_metrics(result: ImageResult) -> dict:
    """``image_metrics`` of the lines scanned (all None before the first line), plus
    ``lines_done`` and ``complete``."""
    n = result.lines_done
    out: dict = {"height_error_rms_nm": None, "edge_error_rms_nm": None, "trace_retrace_rms_nm": None,
                 "sharpness_radius": None}
    if n >= 1:  # one line: the errors (edges too), no spectrum (image_metrics gives None)
        out.update(image_metrics(result.image("height", "trace")[:n], result.image("height", "retrace")[:n],
                                 result.truth_nm[:n]))
    out["lines_done"] = n
    out["complete"] = bool(result.complete)
    return out


def _run_images(result: ImageResult) -> dict[str, RunImage]:
    """The images of the lines scanned, as run-file / .gwy images (x/y in um)."""
    n = result.lines_done
    e = result.entries
    y_real = e.size_um * n / e.lines
    out = {}
    for key, title in IMAGE_TITLES.items():
        if key == "truth":
            data, unit = result.truth_nm[:n], "nm"
        else:
            channel = key.split("_")[0]
            data, unit = result.images[key][:n], CHANNELS[channel]
        out[key] = RunImage(data=np.array(data), x_real=e.size_um, y_real=y_real, xy_units="um", z_units=unit,
                            title=title)
    return out


def png_paths(png_dir: str | os.PathLike, prefix: str = "") -> list[Path]:
    """The PNG files ``run_scan`` writes into ``png_dir`` (``PNG_NAMES``)."""
    stem = f"{prefix}_" if prefix else ""
    return [Path(png_dir) / f"{stem}{name}.png" for name in PNG_NAMES]


def scan_settings(sample: Sample, entries: ScanEntries, result: ImageResult | None = None,
                  cantilever: CantileverModel = THESIS_MODEL, resonance_hz: float = LAB.resonance_hz) -> dict:
    """The settings snapshot of a scan's run file (sections scan, sample, cantilever, plant)."""
    plant: dict = {"model": entries.model, "resonance_hz": resonance_hz}
    if result is not None:
        plant.update(model=result.model, tick_s=result.tick_s, free_amplitude_nm=result.free_amplitude_nm,
                     setpoint_nm=result.setpoint_nm)
    return {"scan": dataclasses.asdict(entries), "sample": sample.as_dict(),
            "cantilever": dataclasses.asdict(cantilever), "plant": plant}


def run_scan(sample: Sample, entries: ScanEntries, *, out: str | os.PathLike | None = None,
             gwy: str | os.PathLike | None = None, png_dir: str | os.PathLike | None = None,
             overwrite: bool = False, on_line: Callable[[int, ImageResult], None] | None = None,
             cancelled: Callable[[], bool] | None = None, png_prefix: str = "",
             cantilever: CantileverModel = THESIS_MODEL, resonance_hz: float = LAB.resonance_hz,
             note: str = "") -> ScanReport:
    """Scan ``sample`` with ``entries`` and write the run file ``out`` (HDF5), the
    ``.gwy`` export ``gwy`` (every channel and the truth) and the PNGs
    (``png_paths(png_dir, png_prefix)``) when asked. ``on_line``/``cancelled`` as in
    ``scan_image``; a recorded Ctrl-C (``afm_lab.interrupts``) cancels too. A cancelled
    scan writes the lines done, with status ``cancelled``.

    Every entry and every output path is checked before the scan starts: raises
    InputError (bad entries, an existing file: run files are never overwritten, the
    ``.gwy`` and PNGs only with ``overwrite``)."""
    check_scan(entries)
    out_path = check_new_file(out, "out", hint=RUN_FILE_HINT) if out is not None else None
    gwy_path = check_new_file(gwy, "gwy", overwrite=overwrite) if gwy is not None else None
    pngs: list[Path] = []
    if png_dir is not None:
        check_output_folder(png_dir, "png-dir")
        pngs = [check_new_file(p, "png-dir", overwrite=overwrite) for p in png_paths(png_dir, png_prefix)]
    targets = [p for p in (out_path, gwy_path, *pngs) if p is not None]
    if len(set(targets)) != len(targets):
        raise InputError("out", str(out), "different files for the run file, the .gwy and the PNGs")

    def stop() -> bool:
        return interrupts.requested() or (cancelled is not None and bool(cancelled()))

    latest: list[ImageResult] = []
    run = (RunWriter(out_path, note=note or f"simulated image of {sample.kind}",
                     settings=scan_settings(sample, entries, None, cantilever, resonance_hz))
           if out_path is not None else None)

    def line_done(i: int, r: ImageResult) -> None:
        if not latest:
            latest.append(r)
        if run is not None:  # journalled as scanned: a killed run keeps its lines (afm-lab runs recover)
            run.append_rows(LINES_TABLE, _line_rows(r, i), units=_LINE_UNITS)
        if on_line is not None:
            on_line(i, r)

    try:
        try:
            result = scan_image(sample, entries, cantilever=cantilever, resonance_hz=resonance_hz,
                                on_line=line_done, cancelled=stop)
        except KeyboardInterrupt as exc:  # Ctrl-C mid-line: keep the lines done in the run file, then stop
            part = latest[0] if latest else None
            kept: str | None = None
            report = None
            if part is not None:
                part.complete = False
                report = ScanReport(result=part, metrics=scan_metrics(part), status=STATUS_CANCELLED)
                if run is not None and part.lines_done:
                    kept = str(_write_run(run, sample, part, report, _run_images(part), cantilever,
                                          resonance_hz))
                    report.run_path = kept
                    report.files.append(kept)
            interrupts.attach(exc, interrupts.InterruptDetails({}, kept, report))
            raise
    except BaseException:
        if run is not None and run.is_open:
            run.keep_partial_on_abort = True  # the .part and its journal stay for `afm-lab runs recover`
            run.abort()
        raise
    report = ScanReport(result=result, metrics=scan_metrics(result),
                        status=STATUS_COMPLETED if result.complete else STATUS_CANCELLED)
    images = _run_images(result) if result.lines_done else {}
    if run is not None:
        report.run_path = str(_write_run(run, sample, result, report, images, cantilever, resonance_hz))
        report.files.append(report.run_path)
    if gwy_path is not None and images:
        report.files.append(str(export_gwy_channels(list(images.values()), gwy_path, overwrite=overwrite)))
    if pngs and images and png_dir is not None:
        make_folder(png_dir, "png-dir")
        report.files += [str(p) for p in _write_pngs(result, images, pngs, overwrite)]
    return report


#: The run-file table of the lines as scanned (one row per pixel of each line done:
#: ``line``, ``x_um``, every image's value): appended line by line, so the journal
#: holds them when the process is killed (``afm-lab runs recover`` gives this table).
LINES_TABLE = "scan_lines"

_LINE_UNITS = {"line": "", "x_um": "um", **{k: ("nm" if k == "truth" else CHANNELS[k.split("_")[0]])
                                           for k in IMAGE_TITLES}}


def _line_rows(r: ImageResult, i: int) -> dict[str, np.ndarray]:
    """The ``LINES_TABLE`` rows of line ``i`` of ``r`` (one per pixel)."""
    rows: dict[str, np.ndarray] = {"line": np.full(r.entries.pixels, i, dtype=np.int64),
                                   "x_um": np.asarray(r.x_um, dtype=float)}
    for key in IMAGE_TITLES:
        rows[key] = np.asarray(r.truth_nm[i] if key == "truth" else r.images[key][i], dtype=float)
    return rows


def _write_run(run: RunWriter, sample: Sample, result: ImageResult, report: ScanReport,
               images: dict[str, RunImage], cantilever: CantileverModel, resonance_hz: float) -> Path:
    """Finish the run file ``run``: settings, images, PSD, results; a scan stopped
    before its last line is marked incomplete (``complete`` False, ``interrupted``
    True). Returns its final path."""
    settings = scan_settings(sample, result.entries, result, cantilever, resonance_hz)
    run.update_settings(plant=settings["plant"])
    if not result.complete:
        run.mark_incomplete()
    for name, im in images.items():
        run.add_image(name, im.data, x_real=im.x_real, y_real=im.y_real, xy_units=im.xy_units,
                      z_units=im.z_units, title=im.title)
    if result.lines_done >= 2:  # the PSD needs at least 2 x 2 pixels
        freq, psd = psd_fast_axis(images["height_trace"].data,
                                  pixel_size=result.entries.size_um / result.entries.pixels)
        run.add_table("psd_fast_axis", {"freq_per_um": freq, "psd_nm2_um": psd},
                      units={"freq_per_um": "1/um", "psd_nm2_um": "nm^2 um"})
    run.add_result("metrics", report.metrics)
    run.add_result("procedure", {"name": "image_scan", "status": report.status,
                                 "message": "" if result.complete else
                                 f"cancelled after {result.lines_done} of {result.entries.lines} lines",
                                 "elapsed_s": result.elapsed_s})
    return run.finalize()


def _subplots(**kw):
    from matplotlib.figure import Figure  # Agg canvas, no pyplot: the caller's backend is left alone

    fig = Figure(figsize=(5.2, 4.2))
    return fig, fig.subplots(**kw)


def _image_png(data: np.ndarray, im: RunImage, title: str, label: str, path: Path, overwrite: bool) -> Path:
    fig, ax = _subplots()
    art = ax.imshow(data, origin="lower", extent=(0.0, im.x_real, 0.0, im.y_real), cmap="afmhot", aspect="auto",
                    interpolation="nearest")
    fig.colorbar(art, ax=ax, label=label)
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")
    ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path, overwrite=overwrite, field="png-dir", dpi=100)


def _write_pngs(result: ImageResult, images: dict[str, RunImage], paths: list[Path], overwrite: bool) -> list[Path]:
    by_name = dict(zip(PNG_NAMES, paths))
    e = result.entries
    tag = f"B = {e.B:g}, {e.line_rate_hz:g} Hz, {result.model}"
    written = []
    for name in ("height_trace", "height_retrace", "truth"):
        im = images[name]
        written.append(_image_png(im.data, im, f"{im.title} ({tag})", "height (nm)", by_name[name], overwrite))
    err = height_error_nm(images["height_trace"].data, images["truth"].data)
    written.append(_image_png(err, images["truth"], f"Height error vs truth ({tag})", "height - truth (nm)",
                              by_name["height_error"], overwrite))
    row = (result.lines_done - 1) // 2
    fig, ax = _subplots()
    offset = float(np.nanmean(images["height_trace"].data - images["truth"].data))
    for key, style in (("height_trace", "-"), ("height_retrace", "--"), ("truth", ":")):
        shift = offset if key == "truth" else 0.0  # the image's height is relative: the truth drawn at its level
        label = images[key].title + (f" + {offset:.3g} nm (the mean offset of the trace)" if key == "truth" else "")
        ax.plot(result.x_um, images[key].data[row] + shift, style, label=label)
    ax.set_xlabel("x (um)")
    ax.set_ylabel("height (nm)")
    ax.set_title(f"Line {row + 1}: trace, retrace, truth ({tag})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    written.append(save_figure(fig, by_name["line_profile"], overwrite=overwrite, field="png-dir", dpi=100))
    im = images["phase_trace"]
    written.append(_image_png(im.data, im, f"{im.title} ({tag})", "phase (deg)", by_name["phase_trace"], overwrite))
    return written


def compare_name(b: float) -> str:
    """The file stem of one B's scan in ``run_compare`` (``scan_B2``, ``scan_B-1.5``)."""
    return f"scan_B{b:g}"


def check_b_values(b_values: Sequence[float], entries: ScanEntries) -> list[ScanEntries]:
    """The entries of each B (``check_scan`` on every one). Raises InputError (``B``)."""
    if not b_values:
        raise InputError("B", "", "one or more comma-separated values")
    return [check_scan(dataclasses.replace(entries, B=float(b))) for b in b_values]


def _line_of(on_line: Callable[[int, int, ImageResult], None] | None, k: int):
    """The per-scan line callback of scan ``k`` of a comparison (None: none)."""
    if on_line is None:
        return None
    return lambda i, r: on_line(k, i, r)


def run_compare(sample: Sample, entries: ScanEntries, b_values: Sequence[float], *,
                out_dir: str | os.PathLike | None = None, gwy: bool = False, png: bool = False,
                overwrite: bool = False, on_line: Callable[[int, int, ImageResult], None] | None = None,
                cancelled: Callable[[], bool] | None = None,
                cantilever: CantileverModel = THESIS_MODEL) -> list[dict]:
    """Scan ``sample`` once per B in ``b_values`` (all other entries the same) and
    return one row per B (``COMPARE_KEYS``). With ``out_dir``: one run file per B
    (``compare_name(B).h5``), and its ``.gwy`` / PNGs when ``gwy`` / ``png``.
    ``on_line(k, i, result)``: line ``i`` of the ``k``-th scan done. Every B and every
    path is checked before the first scan; a cancel ends the set after the scan it
    stopped. Raises InputError."""
    per_b = check_b_values(b_values, entries)
    names = [compare_name(e.B) for e in per_b]
    clash = next((n for n in names if names.count(n) > 1), None)
    if clash is not None:
        same = [f"{e.B!r}" for e, n in zip(per_b, names) if n == clash]
        raise InputError("B", ",".join(same), f"B values with different file names (both give {clash})")
    plans: list[tuple[ScanEntries, Path | None]] = []
    if out_dir is not None:
        check_output_folder(out_dir, "out-dir")
        for name in names:
            check_new_file(Path(out_dir) / f"{name}.h5", "out-dir", hint=RUN_FILE_HINT)
            if gwy:
                check_new_file(Path(out_dir) / f"{name}.gwy", "out-dir", overwrite=overwrite)
            if png:
                for p in png_paths(out_dir, name):
                    check_new_file(p, "out-dir", overwrite=overwrite)
    for e, name in zip(per_b, names):
        plans.append((e, Path(out_dir) / name if out_dir is not None else None))
    rows: list[dict] = []

    def row_of(e: ScanEntries, report: ScanReport) -> dict:
        s = report.summary()
        row = {"B": e.B, "B_over_Q": e.B / cantilever.q}
        row.update({key: s[key] for key in COMPARE_KEYS if key in s})
        return {key: row[key] for key in COMPARE_KEYS}

    for k, (e, stem) in enumerate(plans):
        try:
                report = run_scan(sample, e, out=Path(f"{stem}.h5") if stem is not None else None,
                              gwy=Path(f"{stem}.gwy") if stem is not None and gwy else None,
                              png_dir=out_dir if png else None, png_prefix=compare_name(e.B),
                              overwrite=overwrite, on_line=_line_of(on_line, k), cancelled=cancelled,
                              cantilever=cantilever)
        except KeyboardInterrupt as exc:  # the rows so far (the stopped scan's too) ride on the interrupt
            got = interrupts.details(exc)
            if got is not None and isinstance(got.result, ScanReport):
                rows.append(row_of(e, got.result))
            interrupts.attach(exc, interrupts.InterruptDetails({}, got.run_path if got else None, rows))
            raise
        rows.append(row_of(e, report))
        if report.status != STATUS_COMPLETED:
            break
    return rows


#: Columns of ``compare_table``: (key, header, format).
_TABLE_COLUMNS = (("B", "B", "g"), ("B_over_Q", "B/Q", ".4g"), ("sharpness_radius", "sharpness", ".4f"),
                  ("trace_retrace_rms_nm", "trace-retrace nm", ".4g"), ("height_error_rms_nm", "height err nm", ".4g"),
                  ("edge_error_rms_nm", "edge err nm", ".4g"), ("elapsed_s", "elapsed s", ".3g"))


def compare_table(rows: list[dict]) -> str:
    """``run_compare``'s rows as an aligned text table (one line per B; ``-`` for a
    metric that is undefined)."""
    cells = [[h for _, h, _ in _TABLE_COLUMNS]]
    for row in rows:
        line = []
        for key, _, fmt in _TABLE_COLUMNS:
            v = row.get(key)
            line.append("-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt))
        cells.append(line)
    widths = [max(len(r[i]) for r in cells) for i in range(len(_TABLE_COLUMNS))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells)
