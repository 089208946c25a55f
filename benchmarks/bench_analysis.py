"""Benchmark: analyse a 4 M-sample record (band-pass, per-cycle amplitude, step detection)
and write it to a run file. Targets: analysis < 1 s, run-file write < 0.5 s.

Prints measured figures and, as a same-process reference, the time of one plain numpy pass
over the record (``np.abs(x).sum()``) so the ratio is comparable between machines.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from afm_lab.analysis.amplitude import per_cycle_amplitude
from afm_lab.analysis.filters import bandpass
from afm_lab.analysis.steps import step_response
from afm_lab.config.limits import LAB, SCOPE_5122
from afm_lab.instruments.base import Record
from afm_lab.runfile import RunWriter, open_run

FS = SCOPE_5122.default_sample_rate_hz
F = LAB.resonance_hz
N = SCOPE_5122.max_record_samples
ANALYSIS_TARGET_S = 1.0
WRITE_TARGET_S = 0.5


def make_record(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(N) / FS
    cyc = t * F
    env = np.where(cyc < 20_000, 0.44, 0.42 + 0.02 * np.exp(-np.clip(cyc - 20_000, 0, None) / 30.0))
    return env * np.cos(2 * np.pi * F * t) + rng.normal(0.0, 0.05, N)


def best_of(fn, repeats: int = 3) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> int:
    x = make_record()
    ref_s, _ = best_of(lambda: np.abs(x).sum(), 5)

    t_filter, xf = best_of(lambda: bandpass(x, FS, F))
    t_cycles, cycles = best_of(lambda: per_cycle_amplitude(xf, FS, F))
    t_step, res = best_of(lambda: step_response(cycles.amplitude_v))
    t_total, _ = best_of(lambda: step_response(per_cycle_amplitude(bandpass(x, FS, F), FS, F).amplitude_v))

    with tempfile.TemporaryDirectory() as d:
        times = []
        for i in range(3):
            path = Path(d) / f"run{i}.h5"
            t0 = time.perf_counter()
            with RunWriter(path, settings={"drive": {"freq_hz": F}}) as run:
                run.add_record("photodiode", Record(x, FS))
            times.append(time.perf_counter() - t0)
        t_write = min(times)
        assert np.array_equal(open_run(Path(d) / "run0.h5").record().volts, x)

    print(f"record: {N} samples at {FS / 1e6:g} MS/s, {cycles.n_cycles} cycles")
    print(f"reference numpy pass     {ref_s * 1e3:8.1f} ms")
    print(f"band-pass (sosfiltfilt)  {t_filter * 1e3:8.1f} ms  ({t_filter / ref_s:6.1f} x ref)")
    print(f"per-cycle amplitude      {t_cycles * 1e3:8.1f} ms  ({t_cycles / ref_s:6.1f} x ref)")
    print(f"step detection + windows {t_step * 1e3:8.1f} ms  ({t_step / ref_s:6.1f} x ref)")
    print(f"analysis total           {t_total * 1e3:8.1f} ms  target < {ANALYSIS_TARGET_S * 1e3:.0f} ms  "
          f"{'OK' if t_total < ANALYSIS_TARGET_S else 'SLOW'}")
    print(f"run-file write (32 MB)   {t_write * 1e3:8.1f} ms  target < {WRITE_TARGET_S * 1e3:.0f} ms  "
          f"{'OK' if t_write < WRITE_TARGET_S else 'SLOW'}")
    print(f"detected step at cycle {res.step.onset_cycle} (true 20000), change {res.change:.5f} V (true 0.02)")
    return 0 if (t_total < ANALYSIS_TARGET_S and t_write < WRITE_TARGET_S) else 1


if __name__ == "__main__":
    sys.exit(main())
