"""Benchmark: the virtual AFM through the simulated instruments.

Targets: a 4 M-sample digitizer record at 25 MS/s (about 47 000 cantilever
cycles) in under 1 s; advancing the plant by 30 ms (one Z-loop period, with drift and a
small Z write each period) in under 3 ms of compute.

Records on the same plant (wall clock, as in the GUI): a thread takes 4 M-sample records
back to back while this thread reads the error signal and writes Z through the DAQ every
5 ms; the DAQ read+write latency p50/p99/max (wall time) is printed, against the same
calls with no record running and against "full-sync" reads (``plant.sync()`` before the
read: what the DAQ did before records were chunked, it waited for the record).

The record lines also print compute / record duration: above 1 the plant falls behind
real time during a record (its pacer catches up afterwards; ``realtime_status`` tells).
The same-plant DAQ figures are with the plant's pacer thread integrating (the DAQ only
reads published state and queues writes).

Times are CPU time of the calling thread (``time.thread_time``): compute, without the
waits a shared machine adds. Same-process references, so ratios compare between machines: the physics core's
``SteadyStateSolver.run_periods`` over the same number of cycles (200 steps per period),
and the same 30 ms advanced in 10 us syncs (short enough that nothing is skipped).
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from afm_lab.clock import WallClock
from afm_lab.config.limits import LAB, SCOPE_5122
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.sim.physics.drives import Drive
from afm_lab.sim.physics.steady import SteadyStateSolver
from afm_lab.sim.plant.config import VirtualAFMConfig

RECORD_TARGET_S = 1.0
ADVANCE_TARGET_S = 3e-3
N_RECORD = SCOPE_5122.max_record_samples
FS_DIG = SCOPE_5122.default_sample_rate_hz


def _rig(gen_fs: float, config: VirtualAFMConfig | None = None):
    rig = build_sim_rig(config=config)
    w = design_biharmonic(LAB.resonance_hz, 0.025, 0.0, sample_rate_hz=gen_fs,
                          n_samples=LAB.drive_record_samples if gen_fs >= 1e8 else 250_000, name="A")
    g = rig.generator
    g.configure(w.sample_rate_hz, w.gain_v)
    g.write_waveform("A", w.samples_norm)
    g.write_script(burst_script(["A"]))
    g.initiate()
    rig.clock.advance(0.01)
    rig.plant.sync()
    return rig


def bench_record(gen_fs: float) -> float:
    rig = _rig(gen_fs)
    s = rig.digitizer
    s.configure_vertical(4.0)
    s.configure_horizontal(FS_DIG, N_RECORD)
    t = time.thread_time()
    s.initiate()
    s.fetch(0, N_RECORD)
    return time.thread_time() - t


def bench_advance(n_periods: int = 300) -> tuple[np.ndarray, float, float]:
    cfg = VirtualAFMConfig(drift_nm_per_s=0.2, quantize=True)
    rig = _rig(100e6, cfg)
    plant = rig.plant
    plant.engage(0.8 * plant.free_amplitude_nm)
    plant.error_setpoint_v = plant.rms_amplitude_v()
    z_v = 0.0
    times = []
    for _ in range(n_periods):
        # CPU time of this thread: "compute", not the waits of a shared, loaded machine.
        t = time.thread_time()
        rig.clock.advance(LAB.zloop_period_s)
        err = rig.daq.read("ai0")
        z_v += 0.02 * err  # gentle integral action: error < 0 (too close) retracts
        rig.daq.write("ao0", z_v)
        times.append(time.thread_time() - t)
    # Reference: the same 30 ms integrated in full (10 us syncs are never skipped).
    t = time.thread_time()
    for _ in range(int(LAB.zloop_period_s / 1e-5)):
        rig.clock.advance(1e-5)
        plant.sync()
    full_s = time.thread_time() - t
    return np.array(times), full_s, plant.amplitude_nm() / plant.free_amplitude_nm


def bench_same_plant(records: int = 3, full_sync: bool = False, idle_s: float = 0.0) -> dict:
    """DAQ read+write latency (wall s) every 5 ms on a wall-clock rig while another
    thread takes ``records`` 4 M-sample records on the same plant (``idle_s`` > 0: no
    records, that long). ``full_sync``: sync the plant before each read (old DAQ path)."""
    rig = build_sim_rig(clock=WallClock())
    w = design_biharmonic(LAB.resonance_hz, 0.025, 0.0, sample_rate_hz=100e6,
                          n_samples=LAB.drive_record_samples, name="A")
    g = rig.generator
    g.configure(w.sample_rate_hz, w.gain_v)
    g.write_waveform("A", w.samples_norm)
    g.write_script(burst_script(["A"]))
    g.initiate()
    plant = rig.plant
    plant.engage(0.8 * plant.free_amplitude_nm)
    plant.error_setpoint_v = plant.rms_amplitude_v()
    s = rig.digitizer
    s.configure_vertical(4.0)
    s.configure_horizontal(FS_DIG, N_RECORD)
    done = threading.Event()
    record_s: list[float] = []

    def take_records():
        try:
            for _ in range(records):
                t = time.perf_counter()
                s.initiate()
                s.fetch(0, N_RECORD, timeout_s=30.0)
                record_s.append(time.perf_counter() - t)
        finally:
            done.set()

    lags, lat = [], []
    z_v = rig.daq.output_v()
    worker = threading.Thread(target=take_records, daemon=True) if not idle_s else None
    t_idle_end = time.perf_counter() + idle_s
    if worker is not None:
        worker.start()
    while not done.is_set() if worker is not None else time.perf_counter() < t_idle_end:
        t = time.perf_counter()
        if full_sync:
            plant.sync()
        err = rig.daq.read("ai0")
        rig.daq.write("ao0", z_v)
        lat.append(time.perf_counter() - t)
        lags.append(rig.clock.now() - plant.time_s)
        rig.clock.sleep(5e-3)
    if worker is not None:
        worker.join(60.0)
    assert abs(err) < 10.0
    rig.close()
    lat_a = np.array(lat)
    return {"p50": np.quantile(lat_a, 0.5), "p99": np.quantile(lat_a, 0.99), "max": lat_a.max(),
            "reads": lat_a.size, "record_s": np.mean(record_s) if record_s else 0.0,
            "lag_max": max(lags)}


def reference_cycles(cycles: int) -> float:
    solver = SteadyStateSolver(VirtualAFMConfig().model, Drive.single())
    state = np.zeros(2)
    solver.run_periods(state, 1.0, 5.0, 10)  # compile / warm
    t = time.thread_time()
    solver.run_periods(state, 1.0, 5.0, cycles)
    return time.thread_time() - t


def main() -> int:
    bench_record(25e6)  # compile and warm the kernels
    cycles = int(N_RECORD / FS_DIG * LAB.resonance_hz)
    ok = True
    ref_s = reference_cycles(cycles)
    print(f"reference: physics-core run_periods over {cycles} cycles: {ref_s * 1e3:.1f} ms")
    for gen_fs in (25e6, 100e6):
        rec_s = bench_record(gen_fs)
        ok &= rec_s < RECORD_TARGET_S
        print(f"record {N_RECORD} samples at {FS_DIG / 1e6:g} MS/s ({cycles} cycles), generator "
              f"{gen_fs / 1e6:g} MS/s: {rec_s * 1e3:.0f} ms (target < {RECORD_TARGET_S * 1e3:.0f} ms, "
              f"{rec_s / ref_s:.2f} x reference; {rec_s / (N_RECORD / FS_DIG):.2f} x real time: "
              f"on a wall clock the plant lags the clock by that factor during a record)")
    times, full_s, rel_amp = bench_advance()
    mean_s, p99_s = times.mean(), np.quantile(times, 0.99)
    ok &= p99_s < ADVANCE_TARGET_S
    print(f"advance 30 ms (drift 0.2 nm/s, Z write each period, engaged at A/A0 = {rel_amp:.2f}): "
          f"mean {mean_s * 1e3:.3f} ms, p99 {p99_s * 1e3:.3f} ms, max {times.max() * 1e3:.3f} ms "
          f"(target < {ADVANCE_TARGET_S * 1e3:.0f} ms); full integration of 30 ms: "
          f"{full_s * 1e3:.1f} ms ({full_s / mean_s:.0f} x slower)")
    idle = bench_same_plant(idle_s=0.5)
    same = bench_same_plant()
    old = bench_same_plant(full_sync=True)
    for label, r in (("no record", idle), (f"{N_RECORD / 1e6:g} M-sample records on the same plant", same),
                     ("same, full-sync reads (DAQ path before chunked records)", old)):
        extra = (f"; {r['record_s']:.2f} s per record, plant behind the clock by up to "
                 f"{r['lag_max'] * 1e3:.0f} ms" if r["record_s"] else "")
        print(f"DAQ read+write latency, {label}: p50 {r['p50'] * 1e3:.3f} ms, p99 {r['p99'] * 1e3:.3f} ms, "
              f"max {r['max'] * 1e3:.3f} ms over {r['reads']} reads{extra}")
    print(f"same-plant p99 latency / no-record p99: {same['p99'] / idle['p99']:.1f}; "
          f"full-sync p99 / chunked p99: {old['p99'] / same['p99']:.0f}")
    print("OK" if ok else "TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
