"""A bare normal-priority process waking on a 30 ms grid, nothing else: run beside a
benchmark's measured window, its lateness is the floor any normal-priority process (the
Z loop's included) gets from the machine under that load. Prints one JSON object:
``{"ticks", "period_p99_error_ms", "period_max_error_ms"}``.

    python benchmarks/_bare_probe.py SECONDS
"""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np

PERIOD_S = 0.030
SPIN_S = 0.001  # as the Z loop's clock


def main() -> int:
    seconds = float(sys.argv[1])
    wait = threading.Event()
    t0 = time.perf_counter()
    starts = []
    k = 1
    while True:
        due = t0 + k * PERIOD_S
        if due > t0 + seconds:
            break
        remaining = due - time.perf_counter()
        if remaining > SPIN_S:
            wait.wait(remaining - SPIN_S)
        while time.perf_counter() < due:
            pass
        starts.append(time.perf_counter())
        k += 1
    err_ms = np.abs(np.diff(starts) - PERIOD_S) * 1e3
    print(json.dumps({"ticks": len(starts), "period_p99_error_ms": float(np.percentile(err_ms, 99)),
                      "period_max_error_ms": float(err_ms.max())}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
