"""Frequency sweep plans: quantized points, settle time and acquisition window per point.

Points switch at record boundaries (burst switching), so settle and acquisition times
are whole records. Each point also costs its switch-over: up to one record waiting for the
boundary, and the work of designing and writing the next record (``point_overhead_s``),
so ``SweepPlan.total_s`` is what a sweep takes, not only what it plays. The settle time is at least 8Q drive cycles: eq. 15 gives 8Q in
normalized time tau = w0 t (8Q/(2 pi) cycles); the thesis quotes 2.7 ms for Q = 100 at
294.9 kHz, which is 8Q *cycles*, so the plan uses the longer, conservative 8Q cycles.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from afm_lab.config.limits import FGEN_5421, LAB, SCOPE_5122, FgenLimits
from afm_lab.config.params import SWEEP_DIRECTIONS
from afm_lab.drive.limits import check_nyquist, check_positive, check_record_length, check_sample_rate
from afm_lab.drive.waveform import quantize_frequency
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.sim.physics.linear import settling_time_norm
from afm_lab.sim.physics.params import CantileverModel

DIRECTIONS = SWEEP_DIRECTIONS

#: Wall seconds a sweep point costs besides settle, acquisition and the record boundary:
#: design the record, write it into the idle slot, poll for the switch. Measured on the
#: wall-clock virtual AFM with the Drive panel's default 10 MS/s x 100 000-sample records
#: (``benchmarks/bench_sweep_plan.py``, 2 cores): 60 ms per point at load 2, 110-320 ms
#: at load 5-11 (about 20 ms design, 25 ms write, the rest polling the virtual card for
#: the switch). The Drive panel re-plans with what its last sweep measured.
POINT_OVERHEAD_S = 0.060


@dataclass(frozen=True)
class SweepPoint:
    """One frequency of a sweep (Hz, s, records of the drive)."""

    index: int
    leg: str  # "up" or "down"
    requested_hz: float
    freq_hz: float
    freq_error_hz: float
    cycles: int  # cycles per record
    settle_records: int
    settle_s: float
    acquire_records: int
    acquire_s: float
    acquire_samples: int  # digitizer samples covering the acquisition window
    switch_s: float = 0.0  # waiting for the record boundary (one record at most)
    overhead_s: float = 0.0  # designing and writing the record (``POINT_OVERHEAD_S``)

    @property
    def total_s(self) -> float:
        """Time the point takes: switch-over, work, settle and acquisition (s)."""
        return self.switch_s + self.overhead_s + self.settle_s + self.acquire_s


@dataclass(frozen=True)
class SweepPlan:
    """Frequency sweep with every point quantized to whole cycles per record."""

    direction: str
    start_hz: float
    stop_hz: float
    step_hz: float
    sample_rate_hz: float
    n_samples: int
    record_s: float
    resolution_hz: float
    Q: float
    settle_cycles: int
    acquire_cycles: int
    digitizer_rate_hz: float
    points: tuple[SweepPoint, ...]
    point_overhead_s: float = POINT_OVERHEAD_S

    @property
    def total_s(self) -> float:
        """Time the whole sweep takes (s): every point's ``total_s``."""
        return sum(p.total_s for p in self.points)

    @property
    def play_s(self) -> float:
        """Time the drive plays settled or acquiring (s): settle + acquire at every point."""
        return sum(p.settle_s + p.acquire_s for p in self.points)

    def remaining_s(self, points_done: int, elapsed_s: float) -> float:
        """Time left after ``points_done`` points took ``elapsed_s`` wall seconds (s): the
        plan's time for the points left, scaled by how the done ones compared with it."""
        done = self.points[:max(points_done, 0)]
        left = sum(p.total_s for p in self.points[len(done):])
        planned = sum(p.total_s for p in done)
        return left * (elapsed_s / planned if planned > 0 and elapsed_s > 0 else 1.0)

    @property
    def freqs_hz(self) -> np.ndarray:
        return np.array([p.freq_hz for p in self.points])

    def as_dict(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "points"}
        out["n_points"] = len(self.points)
        out["total_s"] = self.total_s
        out["play_s"] = self.play_s
        out["points"] = [asdict(p) for p in self.points]
        return out


def plan_sweep(
    start_hz: float,
    stop_hz: float,
    step_hz: float,
    direction: str = "up",
    sample_rate_hz: float = FGEN_5421.max_sample_rate_hz,
    n_samples: int = LAB.drive_record_samples,
    Q: float = CantileverModel.q,
    memory_samples: int | None = None,
    acquire_cycles: int = LAB.step_window_cycles,
    digitizer_rate_hz: float = SCOPE_5122.default_sample_rate_hz,
    top_harmonic: int = 2,
    fgen: FgenLimits = FGEN_5421,
    point_overhead_s: float = POINT_OVERHEAD_S,
) -> SweepPlan:
    """Plan a sweep from ``start_hz`` to ``stop_hz`` (inclusive when on the grid) in
    ``step_hz`` steps, ``direction`` "up", "down" or "up-down" (up, then back down
    without repeating the top point). Each point is quantized to the record; the step
    must be at least the record's resolution fs/N so points stay distinct. Settle time
    >= 8Q cycles (whole records); acquisition window ``acquire_cycles`` cycles (whole
    records) and the digitizer samples covering it at ``digitizer_rate_hz``; each point's
    switch-over is one record plus ``point_overhead_s`` (s, >= 0) of work."""
    if direction not in DIRECTIONS:
        raise InputError("direction", direction, f"one of {', '.join(DIRECTIONS)}")
    start = check_positive("start_hz", start_hz)
    stop = check_positive("stop_hz", stop_hz)
    step = check_positive("step_hz", step_hz)
    if stop < start:
        raise InputError("stop_hz", stop_hz, f">= start_hz={start_hz:g} (use direction='down' to sweep downwards)")
    rate = check_sample_rate(sample_rate_hz, fgen)
    n = check_record_length(n_samples, memory_samples, fgen)
    q = check_positive("Q", Q)
    acquire = int(check_positive("acquire_cycles", acquire_cycles))
    scope_rate = check_positive("digitizer_rate_hz", digitizer_rate_hz)
    overhead = float(point_overhead_s)
    if not math.isfinite(overhead) or overhead < 0:
        raise InputError("point_overhead_s", point_overhead_s, "a finite time >= 0 s")
    if scope_rate > SCOPE_5122.max_sample_rate_hz:
        raise LimitExceeded("digitizer_rate_hz", digitizer_rate_hz, f"<= {SCOPE_5122.max_sample_rate_hz:g} S/s")
    resolution = rate / n
    if step < resolution * (1 - 1e-12):
        raise LimitExceeded(
            "step_hz", step_hz, f">= the record's frequency resolution fs/N = {resolution:g} Hz"
        )
    check_nyquist(stop, top_harmonic, rate)
    count = int(math.floor((stop - start) / step + 1e-9)) + 1
    requested = start + step * np.arange(count)
    up = list(requested)
    if direction == "up":
        legs = [("up", f) for f in up]
    elif direction == "down":
        legs = [("down", f) for f in reversed(up)]
    else:
        legs = [("up", f) for f in up] + [("down", f) for f in reversed(up[:-1])]
    # >= 8Q cycles; settling_time_norm is 8Q in tau, taken here as cycles (see module doc).
    settle_cycles = int(math.ceil(settling_time_norm(q)))
    record_s = n / rate
    points = []
    for i, (leg, req) in enumerate(legs):
        freq, cycles = quantize_frequency(float(req), rate, n)
        settle_records = max(1, math.ceil(settle_cycles / cycles))
        acquire_records = max(1, math.ceil(acquire / cycles))
        acquire_s = acquire / freq
        samples = int(math.ceil(acquire_s * scope_rate))
        if samples > SCOPE_5122.max_record_samples:
            raise LimitExceeded(
                "acquire_cycles", acquire_cycles,
                f"{samples} digitizer samples at {scope_rate:g} S/s exceed the "
                f"{SCOPE_5122.max_record_samples} sample record limit",
            )
        points.append(SweepPoint(
            index=i, leg=leg, requested_hz=float(req), freq_hz=freq, freq_error_hz=freq - float(req),
            cycles=cycles, settle_records=settle_records, settle_s=settle_records * record_s,
            acquire_records=acquire_records, acquire_s=acquire_records * record_s,
            acquire_samples=samples, switch_s=record_s, overhead_s=overhead,
        ))
    return SweepPlan(
        direction=direction, start_hz=start, stop_hz=stop, step_hz=step, sample_rate_hz=rate,
        n_samples=n, record_s=record_s, resolution_hz=resolution, Q=q,
        settle_cycles=settle_cycles, acquire_cycles=acquire, digitizer_rate_hz=scope_rate,
        points=tuple(points), point_overhead_s=overhead,
    )


def run_sweep(plan: SweepPlan, set_point, clock, report=None, check=None, time_fn=None):
    """Step through ``plan``: ``set_point(point)`` switches the drive to the point (at a
    record boundary) and returns what it played; the point is then held for its settle
    + acquisition time on ``clock`` (the rig's), sleeping in slices of at most 20 ms.
    ``report(done, elapsed_s, remaining_s, point)`` is called as each point starts
    (``done`` points finished, wall seconds from ``time_fn``, ``SweepPlan.remaining_s``);
    ``check()`` between slices is the caller's cancel point. Returns the last value of
    ``set_point``."""
    time_fn = time_fn or time.perf_counter
    t0 = time_fn()
    last = None
    for i, p in enumerate(plan.points):
        if check is not None:
            check()
        if report is not None:
            elapsed = time_fn() - t0
            report(i, elapsed, plan.remaining_s(i, elapsed), p)
        last = set_point(p)
        t_end = clock.now() + p.settle_s + p.acquire_s
        while clock.now() < t_end:
            if check is not None:
                check()
            clock.sleep(min(0.02, max(0.0, t_end - clock.now())))
    if report is not None and plan.points:
        report(len(plan.points), time_fn() - t0, 0.0, plan.points[-1])
    return last
