"""A bare normal-priority process waking on a 30 ms grid, nothing else, run beside a
benchmark's measured window. Kinds:

- ``plain``: no scheduling requests, one thread, a 1 ms spin before each deadline (what
  the Z loop did before ``zcontrol.sched``): what any ordinary program gets under that
  load;
- ``host``: the Z-loop host's requests (its session, the host's time slice, its spin, its
  pre-wake and one waiting thread per CPU, ``zcontrol.loop_process``) and no work at
  all: the best the host's ticks can get from the machine at normal priority, the floor
  for the loop's own figures;
- ``single``: as ``host`` but one waiting thread (``loop_process.HOST_SPREAD`` off): what
  the spread over the CPUs buys, in the same run;
- ``fifo``: ``SCHED_FIFO`` 50, no spin (where permitted; else it says ``refused``):
  what is left when the scheduler's sharing is out of the way (the machine: hypervisor,
  kernel).

Prints one JSON object: ``{"kind", "ticks", "period_p99_error_ms", "period_max_error_ms",
"late_perf_s", "threads"}``, ``late_perf_s`` the ``time.perf_counter()`` times
(system-wide on Linux) at which it woke more than ``LATE_S`` late, to set beside another
process's late wake-ups.

    python benchmarks/_bare_probe.py SECONDS [plain|host|single|fifo]
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import numpy as np

PERIOD_S = 0.030
PLAIN_SPIN_S = 0.001
LATE_S = 0.005


def main() -> int:
    seconds = float(sys.argv[1])
    kind = sys.argv[2] if len(sys.argv) > 2 else "plain"
    spin_s, prewake_s, slice_s, spread = PLAIN_SPIN_S, 0.0, None, False
    if kind in ("host", "single"):
        sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        from afm_lab.zcontrol.loop_process import (HOST_OWN_SESSION, HOST_PREWAKE_S, HOST_SLICE_S, HOST_SPIN_S,
                                                   HOST_SPREAD)
        from afm_lab.zcontrol.sched import own_session

        if HOST_OWN_SESSION:
            own_session()
        spin_s, prewake_s, slice_s = HOST_SPIN_S, HOST_PREWAKE_S, HOST_SLICE_S
        spread = HOST_SPREAD and kind == "host"
    elif kind == "fifo":  # not a normal-priority floor: to tell the scheduler's share from the machine's
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        except (AttributeError, OSError) as exc:  # no privilege, or not Linux
            print(json.dumps({"kind": kind, "refused": str(exc), "ticks": 0, "period_p99_error_ms": None,
                              "period_max_error_ms": None, "late_perf_s": None, "threads": 0}))
            return 0
        spin_s = 0.0
    elif kind != "plain":
        raise SystemExit(f"kind: {kind!r}, expected plain, host, single or fifo")
    cpus: list[int | None] = sorted(os.sched_getaffinity(0)) if spread else [None]
    starts, late = _wake_on_grid(seconds, spin_s, prewake_s, slice_s, cpus)
    err_ms = np.abs(np.diff(starts) - PERIOD_S) * 1e3
    print(json.dumps({"kind": kind, "ticks": len(starts), "period_p99_error_ms": float(np.percentile(err_ms, 99)),
                      "period_max_error_ms": float(err_ms.max()), "late_perf_s": late, "threads": len(cpus)}))
    return 0


def _wake_on_grid(seconds: float, spin_s: float, prewake_s: float, slice_s: float | None,
                  cpus: list[int | None]) -> tuple[list[float], list[float]]:
    """Wake on the 30 ms grid for ``seconds`` in one thread per entry of ``cpus`` (pinned
    to it unless None); the first awake at a deadline takes it, as ``WallClock.every``
    does with ``spread``. Returns the wake times and those more than ``LATE_S`` late."""
    t0 = time.perf_counter() + 0.05  # every thread started before the first deadline
    lock = threading.Lock()
    taken = [0]
    starts: list[float] = []
    late: list[float] = []

    def waiter(cpu: int | None) -> None:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        if slice_s is not None:
            from afm_lab.zcontrol.sched import request_short_slice

            request_short_slice(slice_s)
        wait = threading.Event()
        k = 1
        while (due := t0 + k * PERIOD_S) <= t0 + seconds:
            if prewake_s and due - time.perf_counter() > prewake_s + 0.001:
                wait.wait(due - prewake_s - time.perf_counter())
            while (remaining := due - time.perf_counter()) > spin_s:
                wait.wait(remaining - spin_s)
            while time.perf_counter() < due:
                pass
            with lock:
                if taken[0] < k:
                    taken[0] = k
                    now = time.perf_counter()
                    starts.append(now)
                    if now - due > LATE_S:
                        late.append(now)
                k = taken[0] + 1

    threads = [threading.Thread(target=waiter, args=(cpu,)) for cpu in cpus]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return starts, late


if __name__ == "__main__":
    sys.exit(main())
