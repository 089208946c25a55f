"""Z-loop timing in real time (wall clock) against the virtual AFM.

Two runs of ``--duration-s`` each (default 60 s): idle, then while another thread keeps
computing 4 M-sample digitizer records at 25 MS/s. Prints the period mean, jitter
p50/p99/max (start - deadline), compute time and overruns of each, and the ratio of the
loaded p99 jitter to the idle one. Target (issue 5): p99 jitter < 2 ms, no overruns.

    .venv/bin/python benchmarks/bench_zloop.py [--duration-s 60] [--record-samples 4000000]
"""

from __future__ import annotations

import argparse
import threading
import time

from afm_lab.clock import WallClock
from afm_lab.config.limits import LAB, SCOPE_5122
from afm_lab.zcontrol import ZLoop

JITTER_TARGET_S = 2e-3


def _rig(seed: int):
    from afm_lab.instruments.rig import build_sim_rig

    return build_sim_rig(clock=WallClock(), seed=seed)


def _record_worker(rig, samples: int, stop: threading.Event, counts: dict) -> None:
    dig = rig.digitizer
    dig.configure_horizontal(SCOPE_5122.default_sample_rate_hz, samples)
    dig.configure_trigger("immediate")
    while not stop.is_set():
        t0 = time.perf_counter()
        dig.initiate()
        while dig.acquisition_status() != "complete" and not stop.is_set():
            time.sleep(0.005)
        if stop.is_set():
            dig.abort()
            break
        dig.fetch(0, samples)
        counts["records"] += 1
        counts["seconds"] += time.perf_counter() - t0


def run_case(duration_s: float, load_samples: int | None, seed: int = 0) -> dict:
    rig = _rig(seed)
    loop = ZLoop(rig)
    stop = threading.Event()
    counts = {"records": 0, "seconds": 0.0}
    worker = None
    if load_samples:
        worker = threading.Thread(target=_record_worker, args=(rig, load_samples, stop, counts), daemon=True)
        worker.start()
    loop.start()
    time.sleep(duration_s)
    report = loop.stop()
    stop.set()
    if worker is not None:
        worker.join(30.0)
    rig.close()
    return {"report": report, **counts}


def _print(label: str, res: dict) -> None:
    r = res["report"]
    print(f"{label}: ticks {r.ticks}, period mean {1e3 * r.period_mean_s:.4f} ms "
          f"(target {1e3 * LAB.zloop_period_s:.1f} ms), jitter p50 {1e3 * r.jitter_p50_s:.3f} ms, "
          f"p99 {1e3 * r.jitter_p99_s:.3f} ms, max {1e3 * r.jitter_max_s:.3f} ms, overruns {r.overruns}, "
          f"compute mean {1e6 * r.compute_mean_s:.0f} us / max {1e3 * r.compute_max_s:.2f} ms"
          + (f", digitizer records {res['records']} ({res['seconds'] / max(res['records'], 1):.2f} s each)"
             if res["records"] else "")
          + ("" if r.fault is None else f", FAULT {r.fault}"))
    ok = r.jitter_p99_s < JITTER_TARGET_S and r.overruns == 0
    print(f"  target p99 jitter < {1e3 * JITTER_TARGET_S:.0f} ms and no overruns: {'met' if ok else 'NOT met'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=60.0, help="seconds per case (default 60)")
    ap.add_argument("--record-samples", type=int, default=SCOPE_5122.max_record_samples,
                    help="digitizer record length of the load thread")
    args = ap.parse_args(argv)
    idle = run_case(args.duration_s, None)
    _print("idle", idle)
    loaded = run_case(args.duration_s, args.record_samples)
    _print(f"with {args.record_samples / 1e6:g} M-sample records", loaded)
    ri, rl = idle["report"], loaded["report"]
    if ri.jitter_p99_s > 0:
        print(f"loaded / idle p99 jitter: {rl.jitter_p99_s / ri.jitter_p99_s:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
