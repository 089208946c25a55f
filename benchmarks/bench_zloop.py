"""Z-loop timing in real time (wall clock) against the virtual AFM.

Runs of ``--duration-s`` each (default 60 s), the loop on an engaged simulated rig with
the plant's default numerics:

* ``idle``: nothing else runs.
* ``record (separate plant)``: another thread keeps computing 4 M-sample digitizer
  records at 25 MS/s on a second virtual AFM (virtual clock, so as fast as the CPU
  allows): pure CPU / GIL load next to the loop.
* ``record (same plant)``: the digitizer of the loop's own rig records back to back (wall
  clock), so the plant integrates records while the loop reads and writes it.

On the wall clock the plant's pacer thread integrates it; the loop's DAQ calls only read
the published state and queue writes. Each case also prints the plant's largest lag
behind real time during the run (``VirtualAFM.realtime_status()["lag_s"]``, polled) and the pacer's CPU share.

Prints the period mean, jitter p50/p99/max (tick start - deadline), compute time (read +
controller + write, includes waiting for the plant lock) and overruns of each, and the
loaded / idle p99 jitter ratios. Target: p99 jitter < 2 ms and no overruns.

    .venv/bin/python benchmarks/bench_zloop.py [--duration-s 60] [--record-samples 4000000]
        [--cases idle,separate,same] [--realtime-priority 10]
"""

from __future__ import annotations

import argparse
import threading
import time

from afm_lab.clock import VirtualClock, WallClock
from afm_lab.config.limits import LAB, SCOPE_5122
from afm_lab.zcontrol import ZLoop

JITTER_TARGET_S = 2e-3
#: How often the benchmark polls the plant's lag, s.
LAG_POLL_S = 0.01


def _rig(seed: int, clock=None):
    from afm_lab.cli.zloop_cmds import build_zloop_sim_rig

    return build_zloop_sim_rig(WallClock() if clock is None else clock, seed=seed, fast_numerics=False)


def _record_worker(rig, samples: int, stop: threading.Event, counts: dict) -> None:
    """Back-to-back records: initiate, then fetch the whole record (the fetch waits on
    the rig's clock: instantly on a virtual clock, in real time on the wall clock)."""
    dig = rig.digitizer
    dig.configure_horizontal(SCOPE_5122.default_sample_rate_hz, samples)
    dig.configure_trigger("immediate")
    while not stop.is_set():
        t0 = time.perf_counter()
        dig.initiate()
        volts = dig.fetch(0, samples, timeout_s=30.0)
        assert volts.shape[0] == samples
        counts["records"] += 1
        counts["seconds"] += time.perf_counter() - t0


def run_case(duration_s: float, load_samples: int | None, same_plant: bool = False, seed: int = 0,
             realtime_priority: int | None = None) -> dict:
    rig = _rig(seed)
    loop = ZLoop(rig, realtime_priority=realtime_priority)
    stop = threading.Event()
    counts = {"records": 0, "seconds": 0.0}
    worker = None
    load_rig = None
    if load_samples:
        load_rig = rig if same_plant else _rig(seed + 1, clock=VirtualClock())
        worker = threading.Thread(target=_record_worker, args=(load_rig, load_samples, stop, counts), daemon=True)
        worker.start()
    pacer_cpu0 = _pacer_cpu_s()
    loop.start()
    lag_max_s = _watch_lag(rig.plant, duration_s)
    priority = loop.health()["thread_priority"]
    report = loop.stop()
    pacer_cpu = _pacer_cpu_s() - pacer_cpu0
    stop.set()
    if worker is not None:
        worker.join(30.0)
    rig.close()
    if load_rig is not None and load_rig is not rig:
        load_rig.close()
    return {"report": report, "priority": priority, "lag_max_s": lag_max_s,
            "pacer_cpu_share": pacer_cpu / duration_s, **counts}


def _watch_lag(plant, duration_s: float) -> float:
    """Poll the plant's lag (as the GUI does) for ``duration_s``; the largest seen, s (the
    plant's own ``lag_max_s`` also counts the set-up before the loop started)."""
    worst = 0.0
    end = time.perf_counter() + duration_s
    while time.perf_counter() < end:
        worst = max(worst, plant.realtime_status()["lag_s"])
        time.sleep(LAG_POLL_S)
    return worst


def _pacer_cpu_s() -> float:
    """CPU time (s) of the plant pacer threads alive now (Linux /proc; 0 elsewhere)."""
    import os

    from afm_lab.sim.plant.virtual_afm import PACER_THREAD_NAME

    total = 0.0
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    for th in threading.enumerate():
        if th.name != PACER_THREAD_NAME or th.native_id is None:
            continue
        try:
            with open(f"/proc/self/task/{th.native_id}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime + stime
    return total


def _print(label: str, res: dict) -> None:
    r = res["report"]
    print(f"{label} [{res['priority']}]: ticks {r.ticks}, period mean {1e3 * r.period_mean_s:.4f} ms "
          f"(target {1e3 * LAB.zloop_period_s:.1f} ms), jitter p50 {1e3 * r.jitter_p50_s:.3f} ms, "
          f"p99 {1e3 * r.jitter_p99_s:.3f} ms, max {1e3 * r.jitter_max_s:.3f} ms, overruns {r.overruns}, "
          f"compute mean {1e6 * r.compute_mean_s:.0f} us / max {1e3 * r.compute_max_s:.2f} ms"
          + (f", digitizer records {res['records']} ({res['seconds'] / max(res['records'], 1):.2f} s each)"
             if res["records"] else "")
          + ("" if r.fault is None else f", FAULT {r.fault}"))
    print(f"  plant lag max {1e3 * res['lag_max_s']:.1f} ms, pacer CPU {100 * res['pacer_cpu_share']:.0f} %")
    ok = r.jitter_p99_s < JITTER_TARGET_S and r.overruns == 0
    print(f"  target p99 jitter < {1e3 * JITTER_TARGET_S:.0f} ms and no overruns: {'met' if ok else 'NOT met'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=60.0, help="seconds per case (default 60)")
    ap.add_argument("--record-samples", type=int, default=SCOPE_5122.max_record_samples,
                    help="digitizer record length of the load thread")
    ap.add_argument("--cases", default="idle,separate,same",
                    help="comma-separated subset of idle, separate, same")
    ap.add_argument("--realtime-priority", type=int, default=None,
                    help="run the loop thread at SCHED_FIFO with this priority (1-99) if the OS allows")
    args = ap.parse_args(argv)
    cases = set(args.cases.split(","))
    mega = f"{args.record_samples / 1e6:g} M-sample"
    results = {}
    for case, label in (("idle", "idle"), ("separate", f"{mega} records, separate plant"),
                        ("same", f"{mega} records, same plant")):
        if case not in cases:
            continue
        load = None if case == "idle" else args.record_samples
        results[case] = run_case(args.duration_s, load, same_plant=case == "same",
                                 realtime_priority=args.realtime_priority)
        _print(label, results[case])
    if "idle" in results and results["idle"]["report"].jitter_p99_s > 0:
        p99_idle = results["idle"]["report"].jitter_p99_s
        for case in ("separate", "same"):
            if case in results:
                print(f"p99 jitter {case} / idle: {results[case]['report'].jitter_p99_s / p99_idle:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
