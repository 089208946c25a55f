"""Demo timing: the quick demo (target < 60 s) and, with ``--full``, the full demo
(target < 300 s) on this machine; per-stage wall time and rig (virtual) time.

    .venv/bin/python benchmarks/bench_experiments.py [--full]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from afm_lab.experiments.demo import run_demo
from afm_lab.runfile import open_run

TARGETS_S = {"quick": 60.0, "full": 300.0}


def bench(mode: str) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        demo = run_demo(Path(tmp) / "demo", quick=(mode == "quick"))
        wall = time.perf_counter() - t0
        print(f"{mode} demo: {demo.status}, {wall:.1f} s wall for {demo.rig_time_s:.1f} s of rig time "
              f"(target < {TARGETS_S[mode]:.0f} s, {wall / TARGETS_S[mode]:.2f} of it)")
        for path in demo.run_files:
            info = open_run(path).results["procedure"]
            print(f"  {info['name']:<10} {info['elapsed_s']:6.2f} s wall  {info['rig_time_s']:7.2f} s rig time")
        stages = sum(open_run(p).results["procedure"]["elapsed_s"] for p in demo.run_files)
        print(f"  report + set-up {wall - stages:6.2f} s")
    return wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--full", action="store_true", help="also time the full demo (about a minute)")
    args = ap.parse_args(argv)
    ok = bench("quick") < TARGETS_S["quick"]
    if args.full:
        ok &= bench("full") < TARGETS_S["full"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
