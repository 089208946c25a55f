"""Simulated imaging speed: raster scans of a grating, trace and retrace, with each plant
model, against the physics core's own integration speed in the same run.

0. warm-up: a one-line scan with each model at B = 0, so the kernels are compiled (or
   loaded from numba's cache) before anything is timed; its time is printed.
1. ``envelope``: 256 x 256 px at 1 Hz line rate with the envelope model (target < 30 s,
   the response surface included). Scanned twice: the first (cold) scan computes the
   response surface at ``--B`` (the surface cache is an empty temporary folder and the
   in-memory cache is cleared first); the second (cached) reuses it. The target applies
   to the cold figure.
2. ``full``: 64 x 64 px with the full cantilever integration (target < 120 s) at
   ``--full-rate-hz`` line rate (default 4 Hz, the full model's recommended rate for
   64-pixel lines; printed).
3. reference: the physics core's ``SteadyStateSolver.run_periods`` at the scan's
   operating point (drive periods per second), measured before and after the scans, so
   the full model's periods per second can be read as a ratio on a loaded machine (also
   per RK4 step: the two integrate with different steps per period); and each scan's
   feedback ticks per second.

``--quick`` is a smoke run (64 lines of 64 px for the envelope model, 8 lines of 16 px
for the full one); its 256- and 64-line figures are extrapolated from the lines scanned
(a scan's time grows with its lines: the ticks per line are set by the line rate and the
feedback rate; the cold scan's surface time, cold minus cached, is added once), and the
targets are checked on the extrapolation.

Figures are printed line by line with their targets and PASS/FAIL; the last line is one
JSON object (``envelope_256_s``, ``envelope_256_cached_s``, ``full_64_s``,
``envelope_ticks_per_s``, ``full_ticks_per_s``, ``full_periods_per_s``,
``core_periods_per_s``, ``full_rate_hz``, then extra keys). Exit status 1 when a target
is missed.

    .venv/bin/python benchmarks/bench_imaging.py [--quick] [--full-rate-hz 4] [--B 10]
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

from afm_lab.config.limits import LAB
from afm_lab.sim.imaging.raster import ImageResult, scan_image, ticks_per_half_line
from afm_lab.sim.imaging.samples import Grating
from afm_lab.sim.imaging.settings import ScanEntries, check_scan
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.params import THESIS_MODEL
from afm_lab.sim.physics.steady import IntegrationSettings, SteadyStateSolver

TARGETS_S = {"envelope_256_s": 30.0, "full_64_s": 120.0}
#: Sizes the targets are stated for (pixels, lines).
ENVELOPE_SIZE = (256, 256)
FULL_SIZE = (64, 64)
#: ``--quick`` sizes (pixels, lines).
QUICK_ENVELOPE_SIZE = (64, 64)
QUICK_FULL_SIZE = (16, 8)
#: Default line rate of the full-model benchmark (Hz): the rate the full model's
#: documentation recommends for 64-pixel lines.
FULL_RATE_HZ = 4.0
#: Gap of the reference integration (units of A0): tapping at about the setpoint.
REFERENCE_XS = 0.8


def core_periods_per_s(B: float, beta: float, seconds: float) -> float:
    """Drive periods per wall second of ``SteadyStateSolver.run_periods`` at ``B``,
    ``beta`` and xs = ``REFERENCE_XS``, integrated in chunks for about ``seconds``."""
    drive = Drive.biharmonic(B, THESIS_MODEL.q)
    solver = SteadyStateSolver(THESIS_MODEL, drive)
    state = np.array([1.0, 0.0])
    solver.settle(state, beta, REFERENCE_XS)  # on the orbit before timing
    chunk, done = 2000, 0
    solver.run_periods(state, beta, REFERENCE_XS, chunk)  # compiled (or loaded from the cache) before timing
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        solver.run_periods(state, beta, REFERENCE_XS, chunk)
        done += chunk
    return done / (time.perf_counter() - t0)


def timed_scan(entries: ScanEntries) -> tuple[ImageResult, float, int]:
    """Scan the default grating; returns (result, wall s, feedback ticks)."""
    check_scan(entries)
    t0 = time.perf_counter()
    result = scan_image(Grating(), entries)
    wall = time.perf_counter() - t0
    ticks = 2 * ticks_per_half_line(entries, result.tick_s) * result.lines_done
    return result, wall, ticks


def fresh_surface_cache(folder: str) -> None:
    """Point the response surface's disk cache at ``folder`` and empty its memory cache
    (``sim.imaging.response``; nothing to do before the envelope model exists)."""
    os.environ["AFM_LAB_CACHE_DIR"] = folder
    try:
        response = importlib.import_module("afm_lab.sim.imaging.response")
    except ModuleNotFoundError:
        return
    clear = getattr(response, "clear_memory_cache", None)
    if clear is not None:
        clear()


def warm_up(base: ScanEntries) -> float:
    """One short line with each model at B = 0 (kernels compiled); returns wall s."""
    t0 = time.perf_counter()
    for model in ("envelope", "full"):
        timed_scan(replace(base, B=0.0, pixels=4, lines=1, line_rate_hz=50.0, model=model))
    return time.perf_counter() - t0


def full_steps_per_period() -> int | None:
    """RK4 steps per drive period of the full model (``models_full.STEPS_PER_PERIOD``),
    None before it exists."""
    try:
        full = importlib.import_module("afm_lab.sim.imaging.models_full")
    except ModuleNotFoundError:
        return None
    return getattr(full, "STEPS_PER_PERIOD", None)


def _verdict(key: str, value: float) -> tuple[bool, str]:
    ok = math.isfinite(value) and value < TARGETS_S[key]
    return ok, f"{'PASS' if ok else 'FAIL'}: target < {TARGETS_S[key]:g} s"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: fewer lines, figures extrapolated")
    ap.add_argument("--full-rate-hz", type=float, default=FULL_RATE_HZ,
                    help=f"line rate of the full-model scan (default {FULL_RATE_HZ:g} Hz)")
    ap.add_argument("--B", type=float, default=10.0, help="bi-harmonic gain of every scan (default 10: B/Q = 0.1)")
    ap.add_argument("--reference-s", type=float, default=5.0, help="wall seconds of each reference run")
    args = ap.parse_args(argv)

    env_px, env_lines = QUICK_ENVELOPE_SIZE if args.quick else ENVELOPE_SIZE
    full_px, full_lines = QUICK_FULL_SIZE if args.quick else FULL_SIZE
    base = ScanEntries(size_um=2.0, B=args.B)
    env_entries = replace(base, pixels=env_px, lines=env_lines, line_rate_hz=1.0, model="envelope")
    full_entries = replace(base, pixels=full_px, lines=full_lines, line_rate_hz=args.full_rate_hz, model="full")
    drive_hz = base.beta * LAB.resonance_hz

    cache = tempfile.TemporaryDirectory(prefix="bench_imaging_")
    try:
        fresh_surface_cache(cache.name)
        print(f"warm-up (kernels, B = 0 surface): {warm_up(base):.2f} s")
        ref_before = core_periods_per_s(args.B, base.beta, args.reference_s)
        print(f"reference: physics core run_periods at B = {args.B:g}, beta {base.beta:g}, xs {REFERENCE_XS:g}: "
              f"{ref_before:,.0f} periods/s")
        _, cold_s, env_ticks = timed_scan(env_entries)
        env_result, cached_s, _ = timed_scan(env_entries)
    finally:
        cache.cleanup()
    scale_env = ENVELOPE_SIZE[1] / env_lines
    env_ticks_per_s = env_ticks / cached_s
    surface_s = max(cold_s - cached_s, 0.0)
    print(f"envelope ({env_result.model}): {env_px} x {env_lines} px, 1 Hz, trace + retrace, {env_ticks:,} ticks "
          f"of {env_result.tick_s * 1e6:.0f} us: cold {cold_s:.2f} s (surface ~{surface_s:.2f} s), cached "
          f"{cached_s:.2f} s ({env_ticks_per_s:,.0f} ticks/s)")

    full_result, full_wall, full_ticks = timed_scan(full_entries)
    scale_full = FULL_SIZE[1] / full_lines
    full_ticks_per_s = full_ticks / full_wall
    full_periods_per_s = full_ticks * full_result.tick_s * drive_hz / full_wall
    print(f"full ({full_result.model}): {full_px} x {full_lines} px at {args.full_rate_hz:g} Hz line rate"
          f"{' (the default)' if args.full_rate_hz == FULL_RATE_HZ else ''}, {full_ticks:,} ticks: "
          f"{full_wall:.2f} s ({full_ticks_per_s:,.0f} ticks/s, {full_periods_per_s:,.0f} drive periods/s)")

    ref_after = core_periods_per_s(args.B, base.beta, args.reference_s)
    ref = 0.5 * (ref_before + ref_after)
    print(f"reference after the scans: {ref_after:,.0f} periods/s (mean {ref:,.0f}); full model / core: "
          f"{full_periods_per_s / ref:.3f} in periods/s")
    core_steps = IntegrationSettings().steps_per_period
    full_steps = full_steps_per_period()
    per_step = None
    if full_steps:
        per_step = full_periods_per_s * full_steps / (ref * core_steps)
        print(f"  per RK4 step (full model {full_steps} steps per period, core {core_steps}): {per_step:.3f}")

    out = {
        "envelope_256_s": surface_s + cached_s * scale_env,
        "envelope_256_cached_s": cached_s * scale_env,
        "full_64_s": full_wall * scale_full,
        "envelope_ticks_per_s": env_ticks_per_s,
        "full_ticks_per_s": full_ticks_per_s,
        "full_periods_per_s": full_periods_per_s,
        "core_periods_per_s": ref,
        "full_rate_hz": args.full_rate_hz,
        "full_over_core": full_periods_per_s / ref,
        "full_over_core_per_step": per_step,
        "full_steps_per_period": full_steps,
        "core_steps_per_period": core_steps,
        "B": args.B,
        "quick": args.quick,
        "envelope_model": env_result.model,
        "full_model": full_result.model,
        "envelope_size": [env_px, env_lines],
        "full_size": [full_px, full_lines],
        "envelope_measured_s": cold_s,
        "envelope_cached_measured_s": cached_s,
        "surface_s": surface_s,
        "full_measured_s": full_wall,
    }
    how = f" (extrapolated from {env_lines} lines)" if args.quick else ""
    ok = True
    for key, label in (("envelope_256_s", f"envelope {ENVELOPE_SIZE[0]} x {ENVELOPE_SIZE[1]} cold{how}"),
                       ("full_64_s", f"full {FULL_SIZE[0]} x {FULL_SIZE[1]}"
                                     + (f" (extrapolated from {full_lines} lines)" if args.quick else ""))):
        good, verdict = _verdict(key, out[key])
        ok &= good
        print(f"{key}: {out[key]:.2f} s, {label} ({verdict})")
    print(f"envelope_256_cached_s: {out['envelope_256_cached_s']:.2f} s (response surface and kernels reused)")
    print(json.dumps(out))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
