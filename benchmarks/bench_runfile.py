"""Benchmark: run-file size and write/read time of a 4 M-sample record, as stored by
``afm_lab.runfile`` (afm_lab.run/2) against the afm_lab.run/1 layout (one contiguous
float64 dataset).

Two records: a 14-bit digitizer record (the PXI-5122's code grid, stored as uint16 codes
+ compressed time axis) and a float64 record with no code grid (stored as float64).
Also the deflate level and the time-axis choice, and the cost of the crash journal
(``RunWriter(journal=...)``: each record's samples again as a ``.npy``, fsynced) on the
same records and on table rows appended one at a time. Prints figures; no pass/fail
targets except that the code record's round trip is exact.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from afm_lab.config.limits import LAB, SCOPE_5122
from afm_lab.instruments.base import Record
from afm_lab.runfile import RunWriter, open_run
from afm_lab.sim.plant.quantize import digitize_v

FS = SCOPE_5122.default_sample_rate_hz
N = SCOPE_5122.max_record_samples
RANGE_VPP = 1.0


def make_volts(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(N) / FS
    return 0.42 * np.cos(2 * np.pi * LAB.resonance_hz * t) + rng.normal(0.0, 0.002, N)


def timed(fn, repeats: int = 3):
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_record(tmp: Path, label: str, rec: Record, journal: bool = True) -> tuple[float, float, float]:
    paths = iter(tmp / f"{label}_{journal}_{i}.h5" for i in range(100))

    def write():
        p = next(paths)
        with RunWriter(p, journal=journal) as run:
            run.add_record("r", rec)
        return p

    t_w, path = timed(write)
    t_r, data = timed(lambda: open_run(path))
    assert np.array_equal(data.record().volts, rec.volts), "round trip not exact"
    return os.path.getsize(path) / 1e6, t_w, t_r


def bench_raw(tmp: Path, label: str, data: np.ndarray, **kw) -> tuple[float, float, float]:
    path = tmp / f"raw_{label}.h5"

    def write():
        with h5py.File(path, "w") as f:
            f.create_dataset("x", data=data, **kw)

    t_w, _ = timed(write)
    t_r, _ = timed(lambda: h5py.File(path, "r")["x"][()])
    return os.path.getsize(path) / 1e6, t_w, t_r


def main() -> int:
    volts = make_volts()
    coded = digitize_v(volts, 0.0, RANGE_VPP, SCOPE_5122.resolution_bits)
    print(f"4 M-sample record ({N} samples at {FS / 1e6:g} MS/s)        size MB   write s   read s")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = [
            ("run/1 layout: float64, contiguous", bench_raw(tmp, "v1", coded)),
            ("run/2: 14-bit codes + time axis (gzip 1)", bench_record(
                tmp, "codes", Record(coded, FS, vertical_range_vpp=RANGE_VPP))),
            ("run/2: float64 (no code grid) + time axis", bench_record(
                tmp, "float", Record(volts, FS, vertical_range_vpp=RANGE_VPP))),
        ]
        codes = np.round((coded + RANGE_VPP / 2) / (RANGE_VPP / 2**14)).astype(np.uint16)
        t32 = (np.arange(N) / FS).astype(np.float32)
        for level in (1, 4, 9):
            kw = dict(chunks=(1 << 18,), shuffle=True, compression="gzip", compression_opts=level)
            rows.append((f"  codes alone, shuffle+gzip {level}", bench_raw(tmp, f"c{level}", codes, **kw)))
        rows.append(("  codes alone, contiguous", bench_raw(tmp, "c0", codes)))
        kw1 = dict(chunks=(1 << 18,), shuffle=True, compression="gzip", compression_opts=1)
        rows.append(("  float64 noise, shuffle+gzip 1", bench_raw(tmp, "f1", volts, **kw1)))
        rows.append(("  time axis float32, shuffle+gzip 1", bench_raw(tmp, "t32", t32, **kw1)))
        rows.append(("  time axis float64, shuffle+gzip 1", bench_raw(tmp, "t64", 1.5 + np.arange(N) / FS, **kw1)))
        rows.append(("  time axis float64, contiguous", bench_raw(tmp, "t64c", 1.5 + np.arange(N) / FS)))
        journal_rows = []
        for label, rec in (("14-bit codes", Record(coded, FS, vertical_range_vpp=RANGE_VPP)),
                           ("float64", Record(volts, FS, vertical_range_vpp=RANGE_VPP))):
            _, t_with, _ = bench_record(tmp, f"j_{label[:2]}", rec, journal=True)
            _, t_without, _ = bench_record(tmp, f"n_{label[:2]}", rec, journal=False)
            journal_rows.append((label, t_without, t_with))
        row_costs = [(j, bench_rows(tmp, j)) for j in (False, True)]
    base = rows[0][1][0]
    for label, (size, t_w, t_r) in rows:
        print(f"{label:50s} {size:8.2f} {t_w:9.3f} {t_r:8.3f}   ({size / base:5.1%} of run/1 size)")
    print()
    print("crash journal, 4 M-sample record          write s without   with journal   ratio")
    for label, t_without, t_with in journal_rows:
        print(f"  {label:40s} {t_without:12.3f} {t_with:14.3f} {t_with / t_without:7.2f}")
    (_, t_no), (_, t_yes) = row_costs
    print(f"  append_rows, one 5-column row per call, ms  {1e3 * t_no:8.2f} {1e3 * t_yes:14.2f} {t_yes / t_no:7.2f}")
    return 0


def bench_rows(tmp: Path, journal: bool, n: int = 200) -> float:
    """Seconds per ``append_rows`` call of one 5-column row (the approach trace's shape)."""
    with RunWriter(tmp / f"rows_{journal}.h5", journal=journal) as run:
        t0 = time.perf_counter()
        for i in range(n):
            run.append_rows("trace", {"step": i, "kind": "coarse", "positioner_nm": 250.0 * i, "z_nm": 1e3,
                                      "amplitude_v": 0.4})
        return (time.perf_counter() - t0) / n


if __name__ == "__main__":
    sys.exit(main())
