"""Cancelling each procedure mid-way leaves the rig safe (Z held, drive off, Z loop
stopped and held) and the run file valid, holding the partial results (issue 7)."""

from __future__ import annotations

import threading

import pytest

from afm_lab.experiments.approach import Approach, ApproachParams
from afm_lab.experiments.base import Progress
from afm_lab.experiments.calibrate import Calibrate, CalibrateParams
from afm_lab.experiments.freqresp import FreqResp, FreqRespParams
from afm_lab.experiments.series import Series, SeriesParams
from afm_lab.experiments.tune import Tune, TuneParams
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.runfile import open_run
from afm_lab.sim.plant.config import VirtualAFMConfig


def cancel_at(event: threading.Event, fraction: float, seen: list):
    """Progress callback that asks to cancel once ``fraction`` is reached."""

    def progress(f, status=""):
        seen.append(f)
        if f >= fraction:
            event.set()

    return progress


def assert_safe_and_valid(rig, res, path, zloop=None):
    assert res.status == "cancelled"
    assert res.safe_state["drive"] == "off"
    assert not rig.generator.is_running()
    z_v = rig.daq.output_v("ao0")
    assert res.safe_state["z_command_v"] == pytest.approx(z_v)
    if zloop is not None:
        assert not zloop.running and not zloop.controller.enabled
        assert res.safe_state["zloop"] == "stopped, Z held"
    rig.clock.advance(2.0)
    assert rig.daq.output_v("ao0") == z_v  # nothing moves Z afterwards
    run = open_run(path)
    assert run.complete
    assert run.results["procedure"]["status"] == "cancelled"
    return run


@pytest.fixture()
def rig():
    return build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=300.0))


def test_cancel_tune(rig, tmp_path):
    ev, seen = threading.Event(), []
    res = Tune(TuneParams(coarse_points=11, fine_points=11)).run(rig, progress=cancel_at(ev, 0.3, seen), cancel=ev,
                                                                 run_path=tmp_path / "t.h5")
    run = assert_safe_and_valid(rig, res, tmp_path / "t.h5")
    assert 0 < len(res.freqs_hz) < 22
    assert run.tables["sweep"]["freq_hz"].size == len(res.freqs_hz)
    assert max(seen) < 1.0


def test_cancel_calibrate(rig, tmp_path):
    ev, seen = threading.Event(), []
    res = Calibrate(CalibrateParams()).run(rig, progress=cancel_at(ev, 0.5, seen), cancel=ev,
                                           run_path=tmp_path / "c.h5")
    run = assert_safe_and_valid(rig, res, tmp_path / "c.h5")
    assert 0 < len(res.z_approach_nm) and run.tables["approach"]["z_nm"].size == len(res.z_approach_nm)


def test_cancel_approach_during_the_loop_hand_over(tmp_path):
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=300.0))
    ev, seen = threading.Event(), []
    # Cancel 60 error-signal reads after the hand-over began (the loop reads one per tick).
    read, reads = rig.daq.read, []

    def counting_read(channel):
        if seen and "handing over" in seen[-1]:
            reads.append(channel)
            if len(reads) > 60:
                ev.set()
        return read(channel)

    rig.daq.read = counting_read
    proc = Approach(ApproachParams(handover_s=20.0))
    res = proc.run(rig, progress=lambda f, s="": seen.append(s), cancel=ev, run_path=tmp_path / "a.h5")
    assert proc.zloop is not None and 30 < proc.zloop.ticks < 200
    run = assert_safe_and_valid(rig, res, tmp_path / "a.h5", zloop=proc.zloop)
    assert not res.engaged and res.fine_steps >= 1
    assert run.results["approach"]["engaged"] is False
    # Z was held where the loop left it, not crashed: the tip still oscillates freely enough.
    assert rig.plant.gap_nm() > 10.0


@pytest.fixture(scope="module")
def engaged():
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=300.0))
    appr = Approach(ApproachParams()).run(rig)
    assert appr.completed
    return rig, appr


def test_cancel_freqresp(engaged, tmp_path):
    rig, appr = engaged
    ev, seen = threading.Event(), []
    params = FreqRespParams(start_hz=290e3, stop_hz=330e3, step_hz=2500.0, B_values=(0.0, 2.0),
                            setpoint_fractions=(0.8,), free_amplitude_v=appr.free_amplitude_v, acquire_cycles=60)
    res = FreqResp(params).run(rig, progress=cancel_at(ev, 0.6, seen), cancel=ev, run_path=tmp_path / "f.h5",
                               zloop=appr.zloop)
    run = assert_safe_and_valid(rig, res, tmp_path / "f.h5", zloop=appr.zloop)
    assert len(res.curves) == 2 and 0 < len(res.curves[1].freq_hz) < len(res.curves[0].freq_hz)
    assert set(run.tables) == {"curve0", "curve1"}


def test_cancel_series(engaged, tmp_path):
    rig, appr = engaged
    ev, seen = threading.Event(), []
    params = SeriesParams(b_over_q=(0.0, 0.1), repeats=3, window_cycles=100, transient_cycles=200)
    res = Series(params).run(rig, progress=cancel_at(ev, 0.4, seen), cancel=ev, run_path=tmp_path / "s.h5",
                             zloop=appr.zloop)
    run = assert_safe_and_valid(rig, res, tmp_path / "s.h5", zloop=appr.zloop)
    assert 0 < len(res.rows) < 6 and res.groups == []
    assert run.tables["steps"]["change_v"].size == len(res.rows)
    assert len(run.records) == len(res.rows)


def test_progress_sub_ranges_and_time_remaining():
    got = []
    ticks = iter([0.0, 1.0, 2.0, 2.0, 2.0, 2.25, 3.5])  # the parent reads the time too
    p = Progress(lambda f, s: got.append((round(f, 6), s)), time_fn=lambda: next(ticks))
    child = p.sub(0.5, 1.0)
    child(0.5, "half of the second half")
    assert got == [(0.75, "half of the second half")]
    assert child.remaining_s() == pytest.approx(1.0)  # half done after 1 s: 1 s to go
    # No report since: the estimate counts down, then says "estimating" (None), never frozen.
    assert child.remaining_s() == pytest.approx(0.75)
    assert child.remaining_s() is None
    assert Progress().remaining_s() is None


def test_ctrl_c_leaves_the_rig_safe_and_the_file_valid_then_propagates(rig, tmp_path):
    calls = []

    def interrupt(f, status=""):
        calls.append(f)
        if len(calls) == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Tune(TuneParams(coarse_points=9, fine_points=9)).run(rig, progress=interrupt, run_path=tmp_path / "k.h5")
    assert not rig.generator.is_running()
    run = open_run(tmp_path / "k.h5")
    assert run.complete and run.results["procedure"]["status"] == "cancelled"


def test_an_instrument_error_after_the_stop_is_the_cancellation(rig, tmp_path):
    """STOP sets the cancel event and aborts the instruments at once, so the call in
    progress fails (a fetch of an aborted record): the procedure ends cancelled, not
    failed, and the reason keeps the error."""
    from afm_lab.errors import InstrumentError
    from afm_lab.experiments.base import Procedure

    class AbortedMidFetch(Procedure):
        name = "aborted mid-fetch"
        resources = ("digitizer",)

        def execute(self, ctx):
            ctx.cancel.set()  # the operator's STOP ...
            raise InstrumentError("sim-scope: the record was aborted while it was being fetched")  # ... then this

    class FailsAlone(AbortedMidFetch):
        def execute(self, ctx):
            raise InstrumentError("sim-scope: a real fault")

    res = AbortedMidFetch(None).run(rig, run_path=tmp_path / "a.h5")
    assert res.status == "cancelled" and "aborted while it was being fetched" in res.message
    with pytest.raises(InstrumentError, match="a real fault"):  # a fault without a stop is raised
        FailsAlone(None).run(rig, run_path=tmp_path / "b.h5")
    assert open_run(tmp_path / "b.h5").results["procedure"]["status"] == "failed"
