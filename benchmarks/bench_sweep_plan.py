"""Sweep plan total against the time the Drive panel's sweep takes (wall clock).

Plans the Drive panel's default sweep (resonance +- 5 kHz, 10 MS/s x 100 000-sample
records) and plays it with ``drive.run_sweep`` through ``DriveControl.set`` on a
wall-clock virtual AFM, as the panel does. Prints the plan's total, the measured time,
their ratio (target within 0.8-1.2), and the per-point overhead measured beyond settle,
acquisition and one record (the figure ``drive.plan.POINT_OVERHEAD_S`` stands for). The
first run plans with that constant, each further one with what the run before measured
(as the Drive panel re-plans).

    .venv/bin/python benchmarks/bench_sweep_plan.py [--step-hz 200] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

from afm_lab.clock import WallClock
from afm_lab.config.limits import FGEN_5421, LAB
from afm_lab.drive import plan_sweep, run_sweep
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.instruments.rig import build_sim_rig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step-hz", type=float, default=200.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rate, n = FGEN_5421.max_sample_rate_hz / 10, LAB.drive_record_samples // 10
    rig = build_sim_rig(clock=WallClock())
    dc = DriveControl(rig, sample_rate_hz=rate, n_samples=n)
    plan = plan_sweep(LAB.resonance_hz - 5e3, LAB.resonance_hz + 5e3, args.step_hz, "up", sample_rate_hz=rate,
                      n_samples=n)
    dc.set(plan.points[0].requested_hz, LAB.drive_v, 0.0, sleep=rig.clock.sleep)
    for i in range(args.repeats):
        print(f"{len(plan.points)} points, record {plan.record_s * 1e3:.3g} ms, plan total {plan.total_s:.3f} s "
              f"(play {plan.play_s:.3f} s, overhead {plan.point_overhead_s * 1e3:.0f} ms/point"
              f"{', the constant' if i == 0 else ', measured by the run before'})")
        t0 = time.perf_counter()
        run_sweep(plan, lambda p: dc.set(p.requested_hz, LAB.drive_v, 0.0, sleep=rig.clock.sleep), rig.clock)
        took = time.perf_counter() - t0
        extra = max((took - plan.play_s) / len(plan.points) - plan.record_s, 0.0)
        print(f"  took {took:.3f} s, ratio to plan {took / plan.total_s:.2f}, measured overhead {extra * 1e3:.1f} ms/point")
        # As the Drive panel does: the next plan uses the overhead this sweep measured.
        plan = plan_sweep(LAB.resonance_hz - 5e3, LAB.resonance_hz + 5e3, args.step_hz, "up", sample_rate_hz=rate,
                          n_samples=n, point_overhead_s=extra)
    dc.stop()


if __name__ == "__main__":
    main()
