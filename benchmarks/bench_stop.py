"""STOP in real time: how fast ``experiments.safety.stop_all`` brings a busy simulated
rig to its hold state, ends every job and withdraws.

Each run builds a wall-clock simulated rig in tapping (the Z loop's set-up), then starts
three jobs and waits until all three run:

* the Z loop (``ZLoop``, holding ``z``);
* an acquisition: a thread acquiring digitizer records back to back under
  ``rig.lease("the acquisition", "digitizer", cancel=...)``;
* a procedure through ``Procedure.run``: ``--procedure drive`` (default) is a drive
  dwell holding the generator (it plays the tapping drive until cancelled);
  ``--procedure freqresp`` runs the real ``FreqResp`` instead, borrowing the loop's Z and
  holding generator and digitizer (so the acquisition does not run beside it: the
  digitizer has one holder).

Then ``stop_all(rig, zloop=loop)`` and the measured times from the request:
``hold_reached_s`` (stop_all's own figure: loop, drive and digitizer stopped), ``ended_s``
(every job's thread has returned and released its lease), ``withdrawn_s`` (stop_all
returned with Z withdrawn). Each is printed with its ratio to
``config.limits.SAFETY.stop_deadline_s`` (the hold target; ended and withdrawn have no
target of their own, the ratio is for scale), and the hold's steps (the first call of
``cancel_all``, the generator's and the digitizer's ``abort``). ``--burn N`` runs N CPU-bound processes
beside it.

    .venv/bin/python benchmarks/bench_stop.py [--repeats 5] [--quick] [--burn 2]
        [--procedure drive|freqresp] [--record-samples 250000]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import threading
import time

from afm_lab.clock import WallClock
from afm_lab.config.limits import SAFETY, SCOPE_5122
from afm_lab.errors import Cancelled
from afm_lab.experiments.base import Procedure, ProcedureResult
from afm_lab.experiments.safety import stop_all
from afm_lab.zcontrol import ZLoop

#: How long to wait for the three jobs to be running, s.
START_TIMEOUT_S = 60.0
#: How long a job may take to end after STOP before the run counts it as hung, s.
END_TIMEOUT_S = 30.0


class DriveDwell(Procedure):
    """A procedure that plays the tapping drive until cancelled (holds the generator
    only, so it runs beside an acquisition)."""

    name = "drive dwell"
    resources = ("generator",)

    def __init__(self, playing: threading.Event) -> None:
        super().__init__(None)
        self._playing = playing

    def execute(self, ctx) -> ProcedureResult:
        from afm_lab.drive.design import design_biharmonic
        from afm_lab.drive.script import burst_script

        cfg = ctx.rig.plant.config
        wf = design_biharmonic(cfg.resonance_hz, 24.0 / cfg.drive_gain_nm_per_v, 0.0, name="dwell")
        gen = ctx.rig.generator
        gen.abort()
        gen.configure(wf.sample_rate_hz, wf.gain_v)
        gen.write_waveform(wf.name, wf.samples_norm, info=wf.info())
        gen.write_script(burst_script([wf.name], script_name="dwell"))
        gen.initiate("dwell")
        self._playing.set()
        while True:
            ctx.sleep(0.05, slice_s=0.005)  # raises Cancelled on STOP


def _acquire(rig, samples: int, running: threading.Event, ended: dict, errors: list) -> None:
    """Records back to back under the digitizer lease until STOP cancels it."""
    stop = threading.Event()
    try:
        with rig.lease("the acquisition", "digitizer", cancel=stop.set):
            dig = rig.digitizer
            dig.configure_horizontal(SCOPE_5122.default_sample_rate_hz, samples)
            dig.configure_trigger("immediate")
            while not stop.is_set():
                dig.initiate()
                running.set()
                try:
                    dig.fetch(0, samples, timeout_s=30.0)
                except Exception:  # noqa: BLE001 - an aborted record ends the fetch early
                    if not stop.is_set():
                        raise
    except Exception as exc:  # noqa: BLE001 - reported in the table
        errors.append(f"acquisition: {type(exc).__name__}: {exc}")
    finally:
        ended["acquisition"] = time.perf_counter()


def _run_procedure(proc, rig, loop, ended: dict, errors: list, outcome: dict) -> None:
    try:
        result = proc.run(rig, zloop=loop, safe_state="hold")
        outcome["status"] = result.status
    except Cancelled:
        outcome["status"] = "cancelled"
    except Exception as exc:  # noqa: BLE001
        errors.append(f"procedure: {type(exc).__name__}: {exc}")
    finally:
        ended["procedure"] = time.perf_counter()


def _timed(obj, name: str, steps: dict, label: str) -> None:
    """Time ``obj.name()`` calls into ``steps[label]`` (seconds, the first call's)."""
    call = getattr(obj, name)

    def timed(*args, **kwargs):
        t = time.perf_counter()
        try:
            return call(*args, **kwargs)
        finally:
            steps.setdefault(label, time.perf_counter() - t)

    setattr(obj, name, timed)


def _burn(stop) -> None:  # pragma: no cover - runs in a child process
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def one_run(procedure: str, record_samples: int, seed: int) -> dict:
    """One STOP on a freshly built busy rig; the measured times in seconds."""
    from afm_lab.cli.zloop_cmds import build_zloop_sim_rig

    rig = build_zloop_sim_rig(WallClock(), seed=seed, fast_numerics=False)
    errors: list[str] = []
    ended: dict[str, float] = {}
    outcome: dict = {}
    threads = []
    try:
        loop = ZLoop(rig)
        loop.start()
        started = {"loop": lambda: loop.running and loop.ticks >= 3}
        if procedure == "freqresp":
            from afm_lab.experiments.freqresp import FreqResp

            proc: Procedure = FreqResp()
            threads.append(threading.Thread(target=_run_procedure, args=(proc, rig, loop, ended, errors, outcome),
                                            name="procedure", daemon=True))
            started["procedure"] = lambda: rig.ownership.holder_of("digitizer") == proc.holder
        else:
            acq_running, playing = threading.Event(), threading.Event()
            proc = DriveDwell(playing)
            threads.append(threading.Thread(target=_acquire, args=(rig, record_samples, acq_running, ended, errors),
                                            name="acquisition", daemon=True))
            threads.append(threading.Thread(target=_run_procedure, args=(proc, rig, loop, ended, errors, outcome),
                                            name="procedure", daemon=True))
            started["acquisition"] = acq_running.is_set
            started["procedure"] = playing.is_set
        for t in threads:
            t.start()
        deadline = time.perf_counter() + START_TIMEOUT_S
        while not all(ok() for ok in started.values()):
            if errors or time.perf_counter() > deadline:
                raise RuntimeError(f"jobs did not start: {errors or [k for k, ok in started.items() if not ok()]}")
            time.sleep(0.005)
        time.sleep(0.1)  # let them all be in the middle of something
        steps: dict[str, float] = {}
        _timed(rig.ownership, "cancel_all", steps, "cancel")
        _timed(rig.generator, "abort", steps, "drive off")
        _timed(rig.digitizer, "abort", steps, "digitizer")
        t0 = time.perf_counter()
        done = stop_all(rig, zloop=loop)
        t_withdrawn = time.perf_counter()
        for t in threads:
            t.join(END_TIMEOUT_S)
        hung = [t.name for t in threads if t.is_alive()]
        ended["loop"] = t0 + done["hold_reached_s"] if not loop.running else float("inf")
        return {
            "hold_reached_s": done["hold_reached_s"],
            "ended_s": max(ended.values()) - t0 if not hung else float("inf"),
            "last_ended": max(ended, key=lambda k: ended[k]),
            "withdrawn_s": t_withdrawn - t0,
            "cancelled": done["cancelled"],
            "steps": steps,
            "withdraw": done.get("withdraw"),
            "procedure_status": outcome.get("status"),
            "held_after": rig.ownership.holders(),
            "errors": errors + [f"{name}: still running" for name in hung],
        }
    finally:
        rig.close()


def bench(procedure: str, repeats: int, record_samples: int, burn: int) -> list[dict]:
    stop = mp.Event()
    burners = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(burn)]
    for p in burners:
        p.start()
    try:
        return [one_run(procedure, record_samples, seed) for seed in range(repeats)]
    finally:
        stop.set()
        for p in burners:
            p.join(5.0)


def _print(runs: list[dict], procedure: str, burn: int) -> bool:
    deadline_s = SAFETY.stop_deadline_s
    print(f"STOP on a busy wall-clock sim rig (Z loop + "
          f"{'acquisition + drive dwell' if procedure == 'drive' else 'FreqResp borrowing the loop'}), "
          f"{burn} CPU burner(s); stop deadline {deadline_s * 1e3:.0f} ms")
    print(f"{'run':>3} {'hold ms':>8} {'x dl':>6} {'ended ms':>9} {'x dl':>6} {'withdrawn ms':>13} {'x dl':>6}  "
          "hold steps ms / last job to end / left held / errors")
    for i, r in enumerate(runs):
        print(f"{i:3d} {r['hold_reached_s'] * 1e3:8.2f} {r['hold_reached_s'] / deadline_s:6.2f} "
              f"{r['ended_s'] * 1e3:9.2f} {r['ended_s'] / deadline_s:6.2f} "
              f"{r['withdrawn_s'] * 1e3:13.2f} {r['withdrawn_s'] / deadline_s:6.2f}  "
              f"{' '.join(f'{k} {v * 1e3:.1f}' for k, v in r['steps'].items())} / "
              f"{r['last_ended']} / {r['held_after'] or 'nothing'} / {r['errors'] or 'none'}")
    for key in ("hold_reached_s", "ended_s", "withdrawn_s"):
        values = [r[key] for r in runs]
        print(f"{key:>14}: median {statistics.median(values) * 1e3:8.2f} ms, max {max(values) * 1e3:8.2f} ms "
              f"({max(values) / deadline_s:.2f} x deadline)")
    return all(r["hold_reached_s"] <= deadline_s and not r["errors"] and not r["held_after"] for r in runs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="STOPs to measure (default 5)")
    ap.add_argument("--quick", action="store_true", help="2 repeats, shorter records")
    ap.add_argument("--burn", type=int, default=0, metavar="N", help="CPU-bound processes running beside it")
    ap.add_argument("--procedure", choices=("drive", "freqresp"), default="drive",
                    help="the procedure job: a drive dwell beside an acquisition (default) or FreqResp")
    ap.add_argument("--record-samples", type=int, default=250_000,
                    help="samples per acquisition record (default 250000: 10 ms at 25 MS/s)")
    args = ap.parse_args(argv)
    repeats = 2 if args.quick else args.repeats
    samples = min(args.record_samples, 50_000) if args.quick else args.record_samples
    ok = _print(bench(args.procedure, repeats, samples, args.burn), args.procedure, args.burn)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
