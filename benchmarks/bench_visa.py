"""VISA path speed over loopback: pyvisa + pyvisa-py against ``serve-sim``'s servers.

Prints, for the same process and machine: the round trip of ``*OPC?`` through pyvisa
and through a bare socket (reference), the upload of a full 1 MSa int16 waveform
(``DATA:ARB:DAC``) and the fetch of a WORD record (``:WAV:DATA?``) as MB/s, the fetch
time as a ratio to the record's own duration, a 1 M-point arbitrary waveform through the
``VisaAwg`` backend (binary block, the default; target < 0.2 s on loopback) and as text
(``text_upload``), and a ``DriveControl`` restart (what a benchtop AWG does instead of a
phase-continuous switch).

    .venv/bin/python benchmarks/bench_visa.py [--repeats 5] [--points 1000000]
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pyvisa

from afm_lab.config.limits import AWG_33500B
from afm_lab.config.settings import InstrumentSettings, RigSettings
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.instruments.rig import build_rig
from afm_lab.instruments.visa_awg import VisaAwg
from afm_lab.sim.emulators.server import SimInstrumentServers


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _bench_backend_upload(repeats: int) -> None:
    """1 M points through ``VisaAwg.write_waveform`` (check, int16 codes, block, SYST:ERR?)
    against ``afm-lab serve-sim`` in its own process, as an instrument would be (the
    in-process servers would share this process's GIL with the client)."""
    cmd = [sys.executable, "-m", "afm_lab", "serve-sim", "--awg-port", "0", "--scope-port", "0",
           "--daq-port", "0", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        info = json.loads(proc.stdout.readline())
        rm = pyvisa.ResourceManager("@py")
        n_arb = 1_000_000
        samples = np.sin(2 * np.pi * 295 * np.arange(n_arb) / n_arb)
        target_s = 0.2
        for text in (False, True):
            backend = VisaAwg(info["resources"]["generator"], {"timeout_s": 120.0, "text_upload": text}, resource_manager=rm)

            times = []
            for _ in range(1 if text else repeats):
                t0 = time.perf_counter()
                backend.write_waveform("arb1m", samples)
                times.append(time.perf_counter() - t0)
                backend.delete_waveform("arb1m")  # (frees the memory; not part of the upload)
            t_b = min(times)
            if text:
                print(f"VisaAwg.write_waveform {n_arb} points as text (text_upload=True): {t_b:.3f} s")
            else:
                print(f"VisaAwg.write_waveform {n_arb} points, binary block (default), serve-sim in its own "
                      f"process: {t_b:.3f} s (target < {target_s:g} s: {'met' if t_b < target_s else 'NOT met'}, "
                      f"ratio {t_b / target_s:.2f})")
            backend.close()
        # (the resource manager stays open: pyvisa shares its session with main()'s)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--points", type=int, default=1_000_000, help="scope record length")
    args = parser.parse_args()
    _bench_backend_upload(args.repeats)
    with SimInstrumentServers(awg_port=0, scope_port=0) as srv:
        rm = pyvisa.ResourceManager("@py")
        opts = {"read_termination": "\n", "write_termination": "\n", "timeout": 60000}
        awg = rm.open_resource(srv.resources["generator"], **opts)
        scope = rm.open_resource(srv.resources["digitizer"], **opts)
        raw = socket.create_connection(("127.0.0.1", srv.awg_server.port))

        def raw_opc() -> None:
            raw.sendall(b"*OPC?\n")
            buf = b""
            while not buf.endswith(b"\n"):
                buf += raw.recv(64)

        n_rt = 200
        t_visa = _best(lambda: [awg.query("*OPC?") for _ in range(n_rt)], args.repeats) / n_rt
        t_raw = _best(lambda: [raw_opc() for _ in range(n_rt)], args.repeats) / n_rt
        print(f"*OPC? round trip: pyvisa {t_visa * 1e6:.0f} us, bare socket {t_raw * 1e6:.0f} us "
              f"(ratio {t_visa / t_raw:.2f})")

        codes = (np.arange(AWG_33500B.memory_samples) % 65536 - 32768).astype(np.int16)

        def upload() -> None:
            awg.write_binary_values("SOUR1:DATA:ARB:DAC big,", codes, datatype="h", is_big_endian=True)
            awg.query("*OPC?")

        t_up = _best(upload, args.repeats)
        print(f"upload {codes.size} int16 samples: {t_up * 1e3:.1f} ms ({codes.nbytes / t_up / 1e6:.1f} MB/s)")
        awg.write("DATA:VOL:CLE")

        fs = 25e6
        span = args.points / fs
        scope.write(f":TIM:REF LEFT;:TIM:RANG {span:g};:TIM:POS {span / 10:g};:WAV:POIN:MODE RAW;"
                    f":WAV:POIN {args.points};:WAV:FORM WORD;:WAV:BYT LSBF")
        record_s = args.points / fs

        def fetch() -> None:
            scope.write(":DIG CHAN1")
            scope.query_binary_values(":WAV:DATA?", datatype="H", is_big_endian=False, container=np.array)

        t_fetch = _best(fetch, args.repeats)
        print(f"digitize + fetch {args.points} WORD points ({record_s * 1e3:.0f} ms record): "
              f"{t_fetch * 1e3:.1f} ms ({2 * args.points / t_fetch / 1e6:.1f} MB/s, "
              f"{t_fetch / record_s:.2f} x the record duration)")
        raw.close()
        awg.close()
        scope.close()

        res = srv.resources
        rig = build_rig(RigSettings(InstrumentSettings("visa", res["generator"], {"visa_library": "@py"}),
                                    InstrumentSettings("visa", res["digitizer"], {"visa_library": "@py"}),
                                    InstrumentSettings("sim"), clock="wall"))
        dc = DriveControl(rig)
        freqs = iter(np.linspace(290e3, 300e3, 1000))
        t_set = _best(lambda: dc.set(next(freqs), 0.025, 0.5), args.repeats)
        print(f"DriveControl.set (restart: abort, delete, configure, upload {dc.n_samples} samples, "
              f"output on): {t_set * 1e3:.1f} ms")
        rig.close()
        rm.close()


if __name__ == "__main__":
    main()
