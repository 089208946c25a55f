"""Drive design speed: how long does the next record take to design?

Designs the largest record that double-buffers in the standard 5421 memory, bi-harmonic
and trajectory-shaped, and prints the time per design, the ratio to a bare numpy cosine
sum of the same length (reference run in the same process) and the ratio to the record's
play time. The playing record repeats until the script trigger, so there is never a gap;
the design time only bounds the shortest dwell per sweep point. Also times the
record-length search over the whole memory and a 201-point sweep plan.

    .venv/bin/python benchmarks/bench_drive.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from afm_lab.config.limits import FGEN_5421, LAB
from afm_lab.drive import choose_record_length, design_biharmonic, design_trajectory, plan_sweep
from afm_lab.drive.limits import largest_record_samples


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    fs = FGEN_5421.max_sample_rate_hz
    n = largest_record_samples(FGEN_5421.memory_samples)
    f0 = LAB.resonance_hz
    record_s = n / fs

    def reference():
        t = np.arange(n) / fs
        return np.cos(2 * np.pi * f0 * t) + 2.0 * np.cos(4 * np.pi * f0 * t)

    ref = _best(reference, args.repeats)
    bi = _best(lambda: design_biharmonic(f0, LAB.drive_v, 2.0, fs, n), args.repeats)
    traj = _best(lambda: design_trajectory(20.0, 0.1, 100.0, 7.5, LAB.drive_gain_nm_per_v, f0,
                                           sample_rate_hz=fs, n_samples=n), args.repeats)
    search = _best(lambda: choose_record_length(f0 + 17.3, fs), args.repeats)
    plan = _best(lambda: plan_sweep(290e3, 300e3, 100, "up-down"), args.repeats)
    print(f"record: {n} samples at {fs:g} S/s = {record_s * 1e3:.2f} ms of play")
    print(f"numpy reference cosine sum: {ref * 1e3:8.2f} ms")
    print(f"design_biharmonic:          {bi * 1e3:8.2f} ms  ratio to reference {bi / ref:5.2f}  "
          f"ratio to play time {bi / record_s:5.2f}")
    print(f"design_trajectory:          {traj * 1e3:8.2f} ms  ratio to reference {traj / ref:5.2f}  "
          f"ratio to play time {traj / record_s:5.2f}")
    print(f"choose_record_length (all N up to {n}): {search * 1e3:8.2f} ms")
    print(f"plan_sweep 201 points: {plan * 1e3:8.2f} ms")


if __name__ == "__main__":
    main()
