"""A bare normal-priority process waking on a 30 ms grid, nothing else, run beside a
benchmark's measured window. Two kinds:

- ``plain``: no scheduling requests, a 1 ms spin before each deadline (what the Z loop
  did before ``zcontrol.sched``): what any ordinary program gets under that load;
- ``host``: the Z-loop host's requests (its session, the host's time slice, its spin and
  its pre-wake, ``zcontrol.loop_process``) and no work at all: the best the host's ticks can get
  from the machine at normal priority, the floor for the loop's own figures;
- ``fifo``: ``SCHED_FIFO`` 50, no spin (where permitted; else it says ``refused``):
  what is left when the scheduler's sharing is out of the way (the machine: hypervisor,
  kernel).

Prints one JSON object: ``{"kind", "ticks", "period_p99_error_ms", "period_max_error_ms",
"late_perf_s"}``, the last the ``time.perf_counter()`` times (system-wide on Linux) at
which it woke more than ``LATE_S`` late, to set beside another
process's late wake-ups.

    python benchmarks/_bare_probe.py SECONDS [plain|host|fifo]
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
    spin_s = PLAIN_SPIN_S
    prewake_s = 0.0
    if kind == "host":
        sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        from afm_lab.zcontrol.loop_process import HOST_OWN_SESSION, HOST_PREWAKE_S, HOST_SLICE_S, HOST_SPIN_S
        from afm_lab.zcontrol.sched import own_session, request_short_slice

        if HOST_OWN_SESSION:
            own_session()
        request_short_slice(HOST_SLICE_S)
        spin_s = HOST_SPIN_S
        prewake_s = HOST_PREWAKE_S
    elif kind == "fifo":  # not a normal-priority floor: to tell the scheduler's share from the machine's
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        except (AttributeError, OSError) as exc:  # no privilege, or not Linux
            print(json.dumps({"kind": kind, "refused": str(exc), "ticks": 0, "period_p99_error_ms": None,
                              "period_max_error_ms": None, "late_perf_s": None}))
            return 0
        spin_s = 0.0
    elif kind != "plain":
        raise SystemExit(f"kind: {kind!r}, expected plain, host or fifo")
    wait = threading.Event()
    t0 = time.perf_counter()
    starts = []
    late = []
    k = 1
    while True:
        due = t0 + k * PERIOD_S
        if due > t0 + seconds:
            break
        if prewake_s and due - time.perf_counter() > prewake_s + 0.001:
            wait.wait(due - prewake_s - time.perf_counter())
        while (remaining := due - time.perf_counter()) > spin_s:
            wait.wait(remaining - spin_s)
        while time.perf_counter() < due:
            pass
        starts.append(time.perf_counter())
        if starts[-1] - due > LATE_S:
            late.append(starts[-1])
        k += 1
    err_ms = np.abs(np.diff(starts) - PERIOD_S) * 1e3
    print(json.dumps({"kind": kind, "ticks": len(starts), "period_p99_error_ms": float(np.percentile(err_ms, 99)),
                      "period_max_error_ms": float(err_ms.max()), "late_perf_s": late}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
