"""GUI event-loop latency while acquiring and sweeping (target: p99 < 50 ms).

The window runs offscreen against the virtual AFM in wall-clock time. A 5 ms QTimer
probes the event loop: its lateness (time between ticks minus 5 ms) is what an operator
feels as lag. Three phases in one process:

1. idle (reference): the window open, nothing running;
2. busy: drive on, Z loop running (charts at 10 Hz), back-to-back 4 M-sample
   acquisitions with their analysis (plots updated), the drive stepping through a sweep
   plan, and a simulation-study sweep, all at once;
3. idle again (to see the loop recover).

Prints p50 / p99 / max lateness per phase and the busy/idle ratio. Exit status 1 if the
busy p99 is 50 ms or more.

    .venv/bin/python benchmarks/bench_gui_latency.py [--busy-s 8]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _gui_load import Gui, Load, Probe, lateness_stats  # noqa: E402

TARGET_P99_MS = 50.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--busy-s", type=float, default=8.0, help="length of the busy phase (s)")
    ap.add_argument("--idle-s", type=float, default=2.0, help="length of each idle phase (s)")
    ap.add_argument("--only", default="acquire,sweep,study,zloop",
                    help="comma-separated subset of the busy load (to find what costs latency)")
    ap.add_argument("--worker-nice", type=int, default=None, help="override the worker threads' nice value")
    args = ap.parse_args()
    if args.worker_nice is not None:
        import afm_lab.ui.workers as workers

        workers.WORKER_NICE = args.worker_nice

    gui = Gui()
    if not gui.ok:
        print(f"cannot open the virtual AFM: {gui.message}")
        return 1
    window = gui.window
    probe = Probe()

    def stats(name: str, late) -> dict:
        out = lateness_stats(late)
        print(f"{name:>8}: {out['n']:5d} probes, lateness p50 {out['p50']:6.2f} ms, p99 {out['p99']:6.2f} ms, "
              f"max {out['max']:6.1f} ms")
        return out

    probe.run_for(0.5)  # warm-up (first paints, numba caches)
    idle = stats("idle", probe.run_for(args.idle_s))

    drive = window.panels["drive"]
    z = window.panels["z"]
    drive.load_next()
    while drive.playing is None:
        probe.run_for(0.05)
    load_parts = set(args.only.split(","))
    if "zloop" in load_parts:
        z.start_loop()
    load = Load(window, parts=load_parts & {"acquire", "sweep", "study"}, restart=False)
    load.start()
    cpu0, wall0 = time.thread_time(), time.perf_counter()
    busy = stats("busy", probe.run_for(args.busy_s))
    gui_cpu = (time.thread_time() - cpu0) / (time.perf_counter() - wall0)
    load.stop()
    acq = window.panels["acquisition"]
    while acq.job is not None and acq.job.is_running():
        probe.run_for(0.1)
    after = stats("after", probe.run_for(args.idle_s))
    health = z.loop.health() if z.loop is not None else {}
    probe.stop()
    gui.close()

    print(f"records acquired while busy: {load.counts['records']} x 4 M samples; Z loop ticks "
          f"{health.get('ticks', 0)}, overruns {health.get('overruns', 0)}")
    print(f"event-loop thread CPU while busy: {100 * gui_cpu:.0f} % of one core; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    ratio = busy["p99"] / max(idle["p99"], 1e-3)
    print(f"busy/idle p99 ratio: {ratio:.1f}; after/idle: {after['p99'] / max(idle['p99'], 1e-3):.1f}")
    ok = busy["p99"] < TARGET_P99_MS
    print(f"event-loop latency p99 while acquiring and sweeping: {busy['p99']:.1f} ms "
          f"({'PASS' if ok else 'FAIL'}: target < {TARGET_P99_MS:g} ms)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
