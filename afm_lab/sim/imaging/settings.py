"""The parameters of a simulated scan: one description each (``afm_lab.config.params``),
used by the CLI (``afm-lab image scan``), the GUI's Imaging panel and the validation."""

from __future__ import annotations

from dataclasses import dataclass

from afm_lab.config.limits import GAMMA_LIMIT, SIZES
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


#: Feedback ticks per second of CPU time of the envelope model (``benchmarks/
#: bench_imaging.py``: about 10 M ticks/s cached, docs/imaging.md "Speed").
ENVELOPE_TICKS_PER_CPU_S = 1e7

#: CPU seconds per second of scan time of the full model (``benchmarks/bench_imaging.py``
#: and the physics core's figures: 1.0-1.8 s, docs/imaging_models.md "Cost").
FULL_CPU_S_PER_SCAN_S = 1.5

#: Arrays of one image size a scan holds (six images and the truth).
IMAGE_ARRAYS = 7

#: Arrays of one half line's ticks a scan holds while it scans a line (x, pixel index,
#: height, amplitude, phase, truth and their work copies: an upper bound).
TICK_ARRAYS = 8


@dataclass(frozen=True)
class ScanEstimate:
    """What a scan will cost, before any work: ``ticks`` (feedback updates, trace and
    retrace), ``memory_bytes`` (images x channels x 8 B plus one line's tick arrays),
    ``cpu_s`` (seconds of CPU, from the measured speeds above) and ``scan_s`` (the
    scan's own duration, s)."""

    ticks: int
    memory_bytes: int
    cpu_s: float
    scan_s: float


def estimate_scan(entries: ScanEntries) -> ScanEstimate:
    """The cost of scanning ``entries`` (``ScanEstimate``): every figure an estimate from
    the entries alone, none from running the model."""
    scan_s = entries.lines / entries.line_rate_hz
    half_line_ticks = max(entries.pixels, round(0.5 / entries.line_rate_hz * entries.feedback_rate_hz))
    ticks = 2 * half_line_ticks * entries.lines
    memory = 8 * (IMAGE_ARRAYS * entries.pixels * entries.lines + TICK_ARRAYS * half_line_ticks)
    cpu_s = scan_s * FULL_CPU_S_PER_SCAN_S if entries.model == "full" else ticks / ENVELOPE_TICKS_PER_CPU_S
    return ScanEstimate(ticks=int(ticks), memory_bytes=int(memory), cpu_s=float(cpu_s), scan_s=float(scan_s))


def check_scan(entries: ScanEntries) -> ScanEntries:
    """Validate every field and the cross-field limits (some feedback: kp or ki > 0;
    the ``estimate_scan`` memory within ``SIZES.max_array_bytes`` and CPU time within
    ``SIZES.max_duration_s``); returns ``entries``. Raises InputError(field, value,
    limit)."""
    validate_params(entries)
    if entries.gamma is not None and entries.B != 0:
        raise InputError("gamma", entries.gamma, f"either a trajectory gamma or a bi-harmonic B (B = {entries.B:g}), "
                                                 "not both")
    if entries.feedback_rate_hz > 0 and entries.pixels * entries.line_rate_hz * 2 > entries.feedback_rate_hz:
        raise InputError("feedback_rate_hz", entries.feedback_rate_hz,
                         f">= one update per pixel (2 x pixels x line rate = "
                         f"{2 * entries.pixels * entries.line_rate_hz:g} Hz)")
    if entries.kp == 0 and entries.ki_per_s == 0:
        raise InputError("ki_per_s", entries.ki_per_s, "kp or ki > 0 (with both 0 there is no feedback)")
    est = estimate_scan(entries)
    if est.memory_bytes > SIZES.max_array_bytes:
        raise InputError("pixels", entries.pixels,
                         f"a scan within {SIZES.max_array_bytes / 1e9:.3g} GB of arrays "
                         f"(pixels x lines {entries.pixels} x {entries.lines} needs about {est.memory_bytes / 1e9:.3g} GB)")
    if est.cpu_s > SIZES.max_duration_s:
        raise InputError("lines", entries.lines,
                         f"a scan of at most {SIZES.max_duration_s:g} s of computing (the {entries.model} model needs "
                         f"about {est.cpu_s:.3g} s for {entries.lines} lines at {entries.line_rate_hz:g} Hz)")
    return entries
