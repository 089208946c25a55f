"""Samples the hypervisor's steal time of each CPU of this virtual machine every
``SAMPLE_S`` for SECONDS and prints one JSON object: ``{"samples", "events"}``, events
being ``[perf_counter s, cpu index, steal s]`` for each sample in which a CPU's steal
grew (``/proc/stat``, in clock ticks of ``SC_CLK_TCK``: 10 ms resolution), to set beside
late wake-ups of other processes (``time.perf_counter`` is system-wide on Linux).

    python benchmarks/_steal_probe.py SECONDS
"""

from __future__ import annotations

import json
import os
import sys
import time

SAMPLE_S = 0.005


def _steal_by_cpu() -> list[int]:
    with open("/proc/stat") as f:
        return [int(line.split()[8]) for line in f if line.startswith("cpu") and line[3].isdigit()]


def main() -> int:
    seconds = float(sys.argv[1])
    hz = os.sysconf("SC_CLK_TCK")
    try:
        last = _steal_by_cpu()
    except (OSError, ValueError, IndexError):
        print(json.dumps({"samples": 0, "events": None}))
        return 0
    events = []
    samples = 0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        time.sleep(SAMPLE_S)
        now = _steal_by_cpu()
        t = time.perf_counter()
        samples += 1
        for cpu, (a, b) in enumerate(zip(last, now)):
            if b > a:
                events.append([t, cpu, (b - a) / hz])
        last = now
    print(json.dumps({"samples": samples, "events": events}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
