"""STOP latency in real time (wall clock) against the virtual AFM.

Each repeat engages a simulated rig (``build_zloop_sim_rig``), starts the Z loop, an
acquisition thread holding the digitizer (a long record, cancel wired to its lease) and
a drive left playing, then calls ``experiments.safety.stop_all`` with ``hold`` and
prints ``hold_reached_s`` (request -> loop stopped, drive off, digitizer aborted) and
the wall time until every job had ended. Target: ``hold_reached_s`` below
``SAFETY.stop_deadline_s`` (100 ms).

    .venv/bin/python benchmarks/bench_stop.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

from afm_lab.acquisition import acquire_record
from afm_lab.clock import WallClock
from afm_lab.config.limits import SAFETY
from afm_lab.experiments.safety import stop_all
from afm_lab.zcontrol import ZLoop


def _once(seed: int) -> tuple[float, float]:
    from afm_lab.cli.zloop_cmds import build_zloop_sim_rig

    rig = build_zloop_sim_rig(WallClock(), seed=seed)
    try:
        loop = ZLoop(rig)
        loop.start()
        cancel, holding = threading.Event(), threading.Event()

        def acquisition() -> None:
            with rig.lease("the acquisition", "digitizer", cancel=cancel.set):
                holding.set()
                try:
                    acquire_record(rig.digitizer, sample_rate_hz=10e6, record_samples=4_000_000, cancel=cancel,
                                   clock=rig.clock)
                except Exception:  # noqa: BLE001 - cancelled or aborted: the expected end
                    pass

        t = threading.Thread(target=acquisition)
        t.start()
        holding.wait(30.0)
        rig.clock.sleep(0.3)  # let the loop tick and the record start
        t0 = time.perf_counter()
        done = stop_all(rig, zloop=loop, safe_state="hold")
        t.join(60.0)
        return float(done["hold_reached_s"]), time.perf_counter() - t0
    finally:
        rig.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    holds, ends = [], []
    for k in range(args.repeats):
        hold_s, end_s = _once(seed=k)
        holds.append(hold_s)
        ends.append(end_s)
        print(f"run {k}: hold reached {1e3 * hold_s:.1f} ms, every job ended {1e3 * end_s:.1f} ms")
    worst = max(holds)
    print(f"hold reached: median {1e3 * statistics.median(holds):.1f} ms, worst {1e3 * worst:.1f} ms "
          f"(target < {1e3 * SAFETY.stop_deadline_s:.0f} ms: {'met' if worst < SAFETY.stop_deadline_s else 'MISSED'})")


if __name__ == "__main__":
    main()
