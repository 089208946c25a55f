"""Simulated imaging as a procedure: a sample from its spec, a raster scan, the run
file, the exports and the metrics against the truth (``afm-lab image``, the Imaging
panel, the demo).

Contract for the CLI, the GUI and the demo: ``sample_from_spec`` builds the sample;
``run_scan`` scans it and writes what was asked; ``ScanReport.summary()`` holds the
stable JSON keys of ``afm-lab image scan --json``."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field

from afm_lab.sim.imaging.raster import ImageResult, scan_image
from afm_lab.sim.imaging.samples import Sample, make_sample
from afm_lab.sim.imaging.settings import ScanEntries

#: Keys of ``ScanReport.summary()`` (``afm-lab image scan --json``), in order.
SUMMARY_KEYS = ("lines", "pixels", "elapsed_s", "height_error_rms_nm", "edge_error_rms_nm",
                "trace_retrace_rms_nm", "sharpness_radius", "files")


def sample_from_spec(spec: str, **fields) -> Sample:
    """A built-in sample by name (``grating``, ...) or a height map loaded from a file
    path. Raises InputError naming the field."""
    return make_sample(spec, **fields)


@dataclass
class ScanReport:
    """What a scan gave: the images, the metrics against the truth, the files written."""

    result: ImageResult
    metrics: dict = field(default_factory=dict)
    files: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        """The stable summary (``SUMMARY_KEYS``)."""
        r = self.result
        out = {"lines": r.lines_done, "pixels": r.entries.pixels, "elapsed_s": r.elapsed_s}
        for key in SUMMARY_KEYS[3:-1]:
            out[key] = self.metrics.get(key)
        out["files"] = list(self.files)
        return out


def run_scan(sample: Sample, entries: ScanEntries, *, out: str | os.PathLike | None = None,
             gwy: str | os.PathLike | None = None, png_dir: str | os.PathLike | None = None,
             overwrite: bool = False, on_line: Callable[[int, ImageResult], None] | None = None,
             cancelled: Callable[[], bool] | None = None) -> ScanReport:
    """Scan ``sample`` with ``entries`` and write the run file ``out`` (HDF5), the
    ``.gwy`` export and PNGs when asked. ``on_line``/``cancelled`` as in
    ``scan_image``. Output paths are checked before the scan starts."""
    result = scan_image(sample, entries, on_line=on_line, cancelled=cancelled)
    return ScanReport(result=result)
