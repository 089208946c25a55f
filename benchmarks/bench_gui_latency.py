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
import tempfile
import time

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import numpy as np  # noqa: E402

PROBE_MS = 5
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

    from PySide6.QtCore import QElapsedTimer, QEventLoop, QTimer

    from afm_lab.ui.app import ensure_app
    from afm_lab.ui.main_window import MainWindow
    from afm_lab.ui.persistence import open_settings
    from afm_lab.ui.session import Session

    app = ensure_app(offscreen=True)
    tmp = tempfile.TemporaryDirectory(prefix="afm-bench-gui-")
    session = Session.open("sim", runs_dir=os.path.join(tmp.name, "runs"))
    if not session.connected:
        print(f"cannot open the virtual AFM: {session.message}")
        return 1
    window = MainWindow(session, open_settings(os.path.join(tmp.name, "gui.ini")))
    window.resize(1280, 720)
    window.show()

    ticks: list[float] = []
    clock = QElapsedTimer()
    clock.start()
    probe = QTimer()
    probe.setInterval(PROBE_MS)
    probe.timeout.connect(lambda: ticks.append(clock.nsecsElapsed() * 1e-6))
    probe.start()

    def run_for(seconds: float) -> np.ndarray:
        """Spin the event loop for ``seconds``; returns the probe's lateness (ms)."""
        ticks.clear()
        loop = QEventLoop()
        QTimer.singleShot(int(seconds * 1000), loop.quit)
        loop.exec()
        dt = np.diff(np.array(ticks))
        return np.maximum(dt - PROBE_MS, 0.0)

    def stats(name: str, late: np.ndarray) -> dict:
        out = {"p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)),
               "max": float(late.max()), "n": int(late.size)}
        print(f"{name:>8}: {out['n']:5d} probes, lateness p50 {out['p50']:6.2f} ms, p99 {out['p99']:6.2f} ms, "
              f"max {out['max']:6.1f} ms")
        return out

    run_for(0.5)  # warm-up (first paints, numba caches)
    idle = stats("idle", run_for(args.idle_s))

    drive = window.panels["drive"]
    z = window.panels["z"]
    acq = window.panels["acquisition"]
    studies = window.panels["studies"]
    drive.load_next()
    while drive.playing is None:
        run_for(0.05)
    load = set(args.only.split(","))
    if "zloop" in load:
        z.start_loop()
    acq.f["record_samples"].set_text("4000000")
    acq.form.revalidate()
    records = {"n": 0}

    def next_record(*_a):
        if time.perf_counter() < t_end:
            records["n"] += 1
            acq.acquire()
            acq.job.done.connect(lambda: QTimer.singleShot(0, next_record))

    t_end = time.perf_counter() + args.busy_s
    window.show_panel("acquisition")
    if "acquire" in load:
        next_record()
    if "sweep" in load:
        drive.p["start_hz"].set_text("293900")
        drive.p["stop_hz"].set_text("295900")
        drive.plan_form.revalidate()
        drive.make_plan()
        drive.play_sweep()
    if "study" in load:
        studies.apply_preset("Figure 3.7: several distances")
        studies.start()
    cpu0, wall0 = time.thread_time(), time.perf_counter()
    busy = stats("busy", run_for(args.busy_s))
    gui_cpu = (time.thread_time() - cpu0) / (time.perf_counter() - wall0)
    while acq.job is not None and acq.job.is_running():
        run_for(0.1)
    after = stats("after", run_for(args.idle_s))
    health = z.loop.health() if z.loop is not None else {}
    window.close()
    tmp.cleanup()

    print(f"records acquired while busy: {records['n']} x 4 M samples; Z loop ticks {health.get('ticks', 0)}, "
          f"overruns {health.get('overruns', 0)}")
    print(f"event-loop thread CPU while busy: {100 * gui_cpu:.0f} % of one core; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    ratio = busy["p99"] / max(idle["p99"], 1e-3)
    print(f"busy/idle p99 ratio: {ratio:.1f}")
    ok = busy["p99"] < TARGET_P99_MS
    print(f"event-loop latency p99 while acquiring and sweeping: {busy['p99']:.1f} ms "
          f"({'PASS' if ok else 'FAIL'}: target < {TARGET_P99_MS:g} ms)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
