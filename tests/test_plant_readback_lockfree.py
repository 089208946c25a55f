"""On a wall clock the simulated generator's read-back (``playback()``: playing, queued)
answers from the state the plant's pacer publishes: the GUI thread that reads it never
waits for an integration another thread is doing, nor integrates the lag itself."""

from __future__ import annotations

import threading
import time

from afm_lab.clock import WallClock
from afm_lab.drive import burst_script, design_biharmonic
from afm_lab.instruments.rig import build_sim_rig


def _wall_rig_playing_a():
    rig = build_sim_rig(clock=WallClock(), plant={"tail_periods": 1, "settle_tol_norm": 1e-4})
    a = design_biharmonic(295e3, 0.025, 0.0, sample_rate_hz=100e6, n_samples=100_000, name="A")
    b = design_biharmonic(295e3, 0.0125, 0.0, sample_rate_hz=100e6, n_samples=100_000, name="B")
    g = rig.generator
    g.configure(100e6, a.gain_v)
    g.write_waveform("A", a.samples_norm)
    g.write_waveform("B", b.samples_norm * (b.gain_v / a.gain_v))
    g.write_script(burst_script(["A", "B"]))
    g.initiate()
    return rig


def test_read_back_does_not_wait_for_the_plant_lock_while_the_pacer_runs():
    rig = _wall_rig_playing_a()
    try:
        plant, g = rig.plant, rig.generator
        assert plant.pacer_running
        pb = g.playback()
        assert pb.running and pb.playing == "A" and pb.queued == "B"
        held, release = threading.Event(), threading.Event()

        def hold_the_plant():  # another thread in a long integration
            with plant.lock:
                held.set()
                release.wait(5.0)

        holder = threading.Thread(target=hold_the_plant)
        holder.start()
        try:
            assert held.wait(5.0)
            t0 = time.perf_counter()
            pb = g.playback()
            took_s = time.perf_counter() - t0
            assert took_s < 0.5, took_s  # the lock is held for up to 5 s
            assert pb.running and pb.playing == "A" and pb.queued == "B"
        finally:
            release.set()
            holder.join(5.0)
    finally:
        rig.close()


def test_read_back_follows_the_trigger_once_the_plant_has_integrated_the_switch():
    rig = _wall_rig_playing_a()
    try:
        g = rig.generator
        g.send_script_trigger(0)
        deadline = time.monotonic() + 10.0
        while g.playback().playing != "B" and time.monotonic() < deadline:
            time.sleep(0.005)
        pb = g.playback()
        assert pb.running and pb.playing == "B" and pb.queued == "A"  # the burst script goes round
        g.abort()
        pb = g.playback()
        assert not pb.running and pb.playing is None
    finally:
        rig.close()


def test_capture_arrays_start_zeroed_at_every_size():
    import numpy as np

    from afm_lab.sim.plant.capture import _zeros
    for n in (0, 1, 7, 1 << 16, (1 << 16) + 3, 4_000_000):
        z = _zeros(n)
        assert z.shape == (n,) and z.dtype == np.float64 and not z.any()
