"""Benchtop DAQ over VISA: what one Z-loop tick costs (read the error, write Z) through
pyvisa + pyvisa-py against ``serve-sim``'s DAQ, against the in-process ``SimDaq`` on the
same kind of plant (reference, same process), with the cantilever driven at resonance.

Prints the median and 99th percentile of a read, a write (with its ``SYST:ERR?``
check) and a tick, their ratio to ``SimDaq``, and the tick as a fraction of the 30 ms
loop period.

    .venv/bin/python benchmarks/bench_visa_daq.py [--ticks 300]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pyvisa

from afm_lab.clock import WallClock
from afm_lab.config.limits import AWG_33500B, LAB
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.instruments.sim_daq import SimDaq
from afm_lab.instruments.visa_awg import VisaAwg
from afm_lab.instruments.visa_daq import VisaDaq
from afm_lab.sim.plant.fgen_player import FgenPlayer
from afm_lab.sim.emulators.server import SimInstrumentServers
from afm_lab.sim.plant.virtual_afm import VirtualAFM
from afm_lab.fgen_script import parse_script


def _ticks(daq, n: int, period_s: float) -> dict[str, np.ndarray]:
    reads, writes, ticks = [], [], []
    t_next = time.perf_counter()
    for k in range(n):
        t_next += period_s
        while time.perf_counter() < t_next:
            time.sleep(min(0.001, max(0.0, t_next - time.perf_counter())))
        t0 = time.perf_counter()
        daq.read("ai0")
        t1 = time.perf_counter()
        daq.write("ao0", 1e-4 * (k % 7))
        t2 = time.perf_counter()
        reads.append(t1 - t0)
        writes.append(t2 - t1)
        ticks.append(t2 - t0)
    return {"read": np.array(reads), "write": np.array(writes), "tick": np.array(ticks)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--ticks", type=int, default=300)
    args = parser.parse_args()
    period_s = LAB.zloop_period_s
    wf = design_biharmonic(LAB.resonance_hz, LAB.drive_v, 0.0, sample_rate_hz=10e6, n_samples=100_000,
                           fgen=AWG_33500B, name="tone")

    # Reference: the in-process simulated DAQ on a driven wall-clock plant.
    plant = VirtualAFM(clock=WallClock())
    script = parse_script("script s\nrepeat forever\ngenerate tone\nend repeat\nend script")
    plant.start_generation(FgenPlayer(script, {"tone": wf.samples_norm}), wf.sample_rate_hz, wf.gain_v)
    sim = _ticks(SimDaq(plant=plant), args.ticks, period_s)

    rm = pyvisa.ResourceManager("@py")
    with SimInstrumentServers(awg_port=0, scope_port=0, daq_port=0) as srv:
        awg = VisaAwg(srv.resources["generator"], resource_manager=rm)
        awg.configure(wf.sample_rate_hz, wf.gain_v)
        awg.write_waveform(wf.name, wf.samples_norm)
        awg.write_script(burst_script([wf.name]))
        awg.initiate()
        daq = VisaDaq(srv.resources["daq"], resource_manager=rm)
        visa = _ticks(daq, args.ticks, period_s)
        daq.close()
        awg.close()
    rm.close()

    print(f"{args.ticks} ticks at {1e3 * period_s:g} ms, cantilever driven at resonance (wall clock)")
    print(f"{'':8} {'SimDaq p50':>11} {'VisaDaq p50':>12} {'p99':>9} {'ratio p50':>10}")
    for key in ("read", "write", "tick"):
        s50 = np.median(sim[key])
        v50, v99 = np.median(visa[key]), np.percentile(visa[key], 99)
        print(f"{key:8} {1e3 * s50:9.3f}ms {1e3 * v50:10.3f}ms {1e3 * v99:7.3f}ms {v50 / s50:9.1f}x")
    print(f"VISA tick p99 = {100 * np.percentile(visa['tick'], 99) / period_s:.1f} % of the loop period")


if __name__ == "__main__":
    main()
