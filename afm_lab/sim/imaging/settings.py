"""The parameters of a simulated scan: one description each (``afm_lab.config.params``),
used by the CLI (``afm-lab image scan``), the GUI's Imaging panel and the validation."""

from __future__ import annotations

from dataclasses import dataclass

from afm_lab.config.limits import GAMMA_LIMIT
from afm_lab.config.params import param, validate_params
from afm_lab.errors import InputError
from afm_lab.sim.physics.drives import Drive, trajectory_drive

#: Plant models of a scan: the full cantilever integration and the envelope model.
MODELS = ("envelope", "full")

#: Size limits of a scan (pixels per line, lines): beyond them an image is not a useful
#: simulation on this machine's memory and time.
MAX_PIXELS = 4096
MAX_LINES = 4096


@dataclass(frozen=True)
class ScanEntries:
    """A raster scan of a simulated sample with amplitude feedback.

    The fast axis is x (``pixels`` per line), the slow axis y (``lines``); each line is a
    trace (x from 0 to ``size_um``) and a retrace (back), in ``1 / line_rate_hz`` seconds.
    The imaging feedback moves Z so that the first-harmonic amplitude stays at
    ``setpoint_fraction`` of the free amplitude at the operating drive."""

    size_um: float = param(2.0, unit="um", label="Scan size", help="side of the square scan", min=0.0,
                           min_inclusive=False, max=100.0, step=0.5)
    pixels: int = param(128, unit="px", label="Pixels", help="pixels per line (fast axis)", min=2, max=MAX_PIXELS)
    lines: int = param(128, unit="lines", label="Lines", help="lines per image (slow axis)", min=1, max=MAX_LINES)
    line_rate_hz: float = param(1.0, unit="Hz", label="Line rate", help="lines per second (trace + retrace)",
                                cli="rate-hz", min=0.0, min_inclusive=False, max=100.0, step=0.1)
    setpoint_fraction: float = param(0.8, unit="x A free", label="Setpoint",
                                     help="amplitude setpoint as a fraction of the free amplitude", min=0.0,
                                     min_inclusive=False, max=1.0, max_inclusive=False, step=0.05)
    kp: float = param(0.2, unit="nm/nm", label="Kp", help="proportional gain of the imaging feedback", min=0.0,
                      max=100.0, step=0.05)
    ki_per_s: float = param(3000.0, unit="1/s", label="Ki", help="integral gain of the imaging feedback", min=0.0,
                            max=1e7, step=100.0)
    feedback_rate_hz: float = param(50e3, unit="Hz", label="Feedback rate",
                                    help="update rate of the imaging feedback (whole drive periods per update)",
                                    min=1.0, max=1e6)
    beta: float = param(1.0, unit="x f0", label="Drive frequency", help="drive frequency / resonance", min=0.5,
                        max=1.5, step=0.005)
    B: float = param(0.0, unit="", label="B", help="bi-harmonic gain B (0: single harmonic; |B| < 3Q/4)",
                     min=-75.0, max=75.0, max_inclusive=False, min_inclusive=False, step=1.0)
    gamma: float | None = param(None, kind="float", unit="", label="Trajectory gamma",
                                help="trajectory-shaped drive: the valley parameter of x = sin t + gamma "
                                     "sin(2t - pi/2) (eq. 18; broad valley > 0, narrow < 0), B then unused",
                                min=-GAMMA_LIMIT, max=GAMMA_LIMIT, min_inclusive=False, max_inclusive=False,
                                none_means="the drive is cos + B cos 2 (single harmonic at B = 0)", step=0.01)
    model: str = param("envelope", unit="", label="Model",
                       help="envelope: amplitude dynamics on the steady-state surface (fast); full: the "
                            "cantilever integrated cycle by cycle (exact, slow)", choices=MODELS)


def scan_drive(entries: ScanEntries, q: float) -> Drive:
    """The drive of a scan: trajectory-shaped when ``gamma`` is set (its harmonics at
    the scan's ``beta``), else bi-harmonic of gain B (single harmonic at B = 0) for a
    cantilever of quality ``q``. Raises InputError."""
    if entries.gamma is not None:
        return trajectory_drive(entries.gamma, entries.beta, q)
    return Drive.biharmonic(entries.B, q)


def check_scan(entries: ScanEntries) -> ScanEntries:
    """Validate every field and the cross-field limits; returns ``entries``.
    Raises InputError(field, value, limit)."""
    validate_params(entries)
    if entries.gamma is not None and entries.B != 0:
        raise InputError("gamma", entries.gamma, f"either a trajectory gamma or a bi-harmonic B (B = {entries.B:g}), "
                                                 "not both")
    if entries.feedback_rate_hz > 0 and entries.pixels * entries.line_rate_hz * 2 > entries.feedback_rate_hz:
        raise InputError("feedback_rate_hz", entries.feedback_rate_hz,
                         f">= one update per pixel (2 x pixels x line rate = "
                         f"{2 * entries.pixels * entries.line_rate_hz:g} Hz)")
    return entries
