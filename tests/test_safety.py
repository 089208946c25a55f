"""Ownership in procedures, WITHDRAW, STOP and the safe state, on the virtual AFM.

Threads are used where two jobs must run at once; every wait is on an event (with a
generous hang guard), never a timed assertion.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

import numpy as np
import pytest

from afm_lab.acquisition import acquire_record
from afm_lab.cli.main import EXIT_BUSY, main
from afm_lab.cli.safety_cmds import WITHDRAW_KEYS
from afm_lab.clock import WallClock
from afm_lab.config.limits import SAFETY
from afm_lab.errors import Cancelled, InputError, InstrumentBusy, InstrumentError, ReadbackUnavailable
from afm_lab.experiments.approach import Approach, ApproachParams
from afm_lab.experiments.base import Context, Procedure, Progress
from afm_lab.experiments.drive_control import CANCELLED_SWITCH_EXTRA_LAG_S, DriveControl
from afm_lab.experiments.freqresp import FreqResp, FreqRespParams
from afm_lab.experiments.safety import hold_now, make_safe, stop_all, withdraw
from afm_lab.experiments.tune import Tune, TuneParams
from afm_lab.experiments.zaxis import ZAxis
from afm_lab.instruments import ownership as ownership_module
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.runfile import open_run
from afm_lab.sim.plant.config import VirtualAFMConfig
from afm_lab.zcontrol import ZLoop, z_command_limits_v, z_nm_per_daq_v

#: Hang guard for joins and event waits (not a speed target).
GUARD_S = 120.0
SMALL_TUNE = TuneParams(coarse_points=7, fine_points=7)


def _retracted_v(rig) -> float:
    return max(z_command_limits_v()[0], rig.daq.output_range_v(rig.z_channel)[0])


def _engaged_rig():
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=300.0))
    appr = Approach(ApproachParams()).run(rig)
    assert appr.completed and appr.engaged
    return rig, appr


def _record_writes(rig) -> list[float]:
    """Record every Z value written to the DAQ from now on."""
    writes: list[float] = []
    write = rig.daq.write

    def recording(channel, value_v):
        if channel == rig.z_channel:
            writes.append(float(value_v))
        return write(channel, value_v)

    rig.daq.write = recording
    return writes


# ------------------------------------------------------------------ two jobs, one rig
def test_a_second_procedure_is_refused_at_once_naming_the_running_one():
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=300.0))
    paused, resume = threading.Event(), threading.Event()

    def pause_once(fraction, status=""):
        if not paused.is_set():
            paused.set()
            assert resume.wait(GUARD_S)

    out: dict = {}

    def first():
        out["result"] = Approach(ApproachParams()).run(rig, progress=pause_once)

    t = threading.Thread(target=first)
    t.start()
    try:
        assert paused.wait(GUARD_S)
        before = rig.generator.playback()
        z_before = rig.z_output_v()
        with pytest.raises(InstrumentBusy, match="^the approach holds the ") as err:
            Tune(SMALL_TUNE).run(rig)
        assert str(err.value).count("\n") == 0 and "the tune cannot start" in str(err.value)
        assert rig.generator.playback() == before and rig.z_output_v() == z_before  # nothing was sent
        assert rig.ownership.holder_of("generator") == "the approach"
    finally:
        resume.set()
        t.join(GUARD_S)
    res = out["result"]
    assert res.completed and res.engaged and res.trace_step  # the first one's data intact
    assert rig.ownership.holders() == {"z": "the Z loop"}


def test_a_job_holding_the_generator_makes_the_tune_refuse_naming_it():
    rig = build_sim_rig()
    before = rig.generator.playback()
    with rig.lease("the drive sweep", "generator"):
        with pytest.raises(InstrumentBusy, match="the drive sweep holds the generator"):
            Tune(SMALL_TUNE).run(rig)
        assert rig.generator.playback() == before and not rig.generator.is_running()
        assert rig.ownership.holders() == {"generator": "the drive sweep"}  # the digitizer was not kept
    assert Tune(SMALL_TUNE).run(rig).completed  # free again


def test_a_procedure_borrows_a_running_loop_and_gives_it_back():
    rig, appr = _engaged_rig()
    loop = appr.zloop
    assert loop.running and rig.ownership.holder_of("z") == "the Z loop"
    seen: list[dict] = []
    params = FreqRespParams(start_hz=290e3, stop_hz=300e3, step_hz=5000.0, B_values=(0.0,),
                            free_amplitude_v=appr.free_amplitude_v, acquire_cycles=60)
    res = FreqResp(params).run(rig, progress=lambda f, s="": seen.append(rig.ownership.holders()), zloop=loop)
    assert res.completed
    assert seen and all(h == {r: "the freqresp" for r in ("generator", "digitizer", "z")} for h in seen)
    assert loop.running and rig.ownership.holders() == {"z": "the Z loop"} and loop.lease.active


def test_a_procedure_that_stops_a_borrowed_loop_keeps_z_until_it_ends():
    rig, appr = _engaged_rig()
    old = appr.zloop
    seen: list[dict] = []
    proc = Approach(ApproachParams())
    res = proc.run(rig, progress=lambda f, s="": seen.append(rig.ownership.holders()), zloop=old)
    assert res.completed and not old.running and proc.zloop is not old
    # The approach stopped the old loop at once; Z stayed the approach's the whole time.
    assert all(h.get("z") == "the approach" for h in seen)
    assert rig.ownership.holders() == {"z": "the Z loop"} and proc.zloop.lease.active


def test_a_loop_stopped_by_its_borrower_restarts_under_the_borrowers_lease():
    """A procedure that stopped the loop it borrowed (it keeps Z) may start it again:
    the loop then runs under the procedure's lease, not a second one of its own."""
    rig = build_sim_rig()
    loop = ZLoop(rig)
    loop.start()
    lease = rig.ownership.borrow(loop.lease, "the series")
    loop.stop()
    assert rig.ownership.holder_of("z") == "the series"
    loop.ensure_running()
    assert loop.running and loop.lease is lease and rig.ownership.holder_of("z") == "the series"
    loop.stop()


def test_after_stop_a_procedure_cannot_restart_the_loop_but_the_operator_can():
    rig = build_sim_rig()
    loop = ZLoop(rig)
    loop.start()
    rig.ownership.cancel_all()  # STOP
    assert not loop.running and not loop.controller.enabled
    with pytest.raises(Cancelled, match="STOP"):
        loop.ensure_running()
    loop.stop()
    loop.start()  # the operator's explicit start
    assert loop.running and rig.ownership.holder_of("z") == "the Z loop"
    loop.stop()


# ------------------------------------------------------------------ withdraw
def test_withdraw_from_engaged_retracts_at_the_slew_and_backs_the_positioner_off():
    rig, appr = _engaged_rig()
    plant = rig.plant
    assert plant.gap_nm() < plant.free_amplitude_nm  # engaged: the tip taps
    z0_v, pos0_nm = rig.z_output_v(), rig.positioner.position_nm()
    writes = _record_writes(rig)
    res = withdraw(rig, zloop=appr.zloop, slew_nm_per_s=20000.0, coarse_steps=3)
    assert not appr.zloop.running
    assert res.z_output_v == rig.z_output_v() == pytest.approx(_retracted_v(rig))
    assert res.z_extension_nm == pytest.approx(res.z_output_v * z_nm_per_daq_v())
    assert res.coarse_steps == 3
    assert rig.positioner.position_nm() == pytest.approx(pos0_nm - 3 * SAFETY.coarse_step_nm)
    assert plant.gap_nm() > plant.free_amplitude_nm > 0  # ground truth: out of contact
    # Slew-limited: no DAQ write jumps more than slew x update interval.
    max_dv = 20000.0 / z_nm_per_daq_v() * SAFETY.withdraw_update_s
    path = np.array([z0_v, *writes])
    assert len(writes) > 5 and np.max(np.abs(np.diff(path))) <= max_dv * (1 + 1e-9)
    assert np.all(np.diff(path) <= 0)  # only ever away from the sample
    assert res.elapsed_s >= (z0_v - _retracted_v(rig)) * z_nm_per_daq_v() / 20000.0 - SAFETY.withdraw_update_s


def test_the_safe_state_freezes_a_loop_nobody_passed_in():
    """The approach's own loop keeps tapping after it completes (it holds Z itself now);
    make_safe without a zloop argument still finds it (Ownership.loops) and stops it
    before switching the drive off, and a withdraw does too."""
    rig, appr = _engaged_rig()
    loop = appr.zloop
    assert loop.running and rig.ownership.holder_of("z") == "the Z loop"
    done = make_safe(rig, safe_state="hold")
    assert done["zloop"] == "stopped, Z held" and not loop.running and not loop.controller.enabled
    assert rig.ownership.holder_of("z") is None and loop not in rig.ownership.loops
    loop.start()
    assert loop in rig.ownership.loops
    withdraw(rig)
    assert not loop.running and rig.z_output_v() == pytest.approx(_retracted_v(rig))


def test_a_second_withdraw_on_an_unchanged_rig_takes_no_more_coarse_steps():
    """STOP after a cancelled procedure's own withdraw: the positioner backs off once;
    after it has moved, a withdraw backs off again."""
    rig, _appr = _engaged_rig()
    pos0 = rig.positioner.position_nm()
    assert withdraw(rig, coarse_steps=2).coarse_steps == 2
    again = withdraw(rig, coarse_steps=2)
    assert again.coarse_steps == 0 and rig.positioner.position_nm() == pytest.approx(pos0 - 2 * SAFETY.coarse_step_nm)
    rig.positioner.move_nm(100.0)
    assert withdraw(rig, coarse_steps=2).coarse_steps == 2


def test_a_withdraw_holds_z_and_the_positioner_so_a_loop_cannot_undo_it():
    """While the ramp runs nobody else gets Z or the positioner; a job that held Z is
    displaced (its lease refuses to act)."""
    rig, appr = _engaged_rig()
    seen: list = []

    def during(fraction, status):
        if 0 < fraction < 1 and not seen:
            try:
                rig.lease("someone else", "z")
            except InstrumentBusy as exc:
                seen.append(str(exc))
            try:
                ZLoop(rig, initial_output_v=0.0).start()
            except InstrumentBusy as exc:
                seen.append(str(exc))

    old = rig.lease("the drive sweep", "generator")  # untouched by the withdraw
    res = withdraw(rig, slew_nm_per_s=2000.0, progress=during)
    assert seen == ["the withdraw holds the DAQ's Z channels (someone else cannot start)",
                    "the withdraw holds the DAQ's Z channels (the Z loop cannot start)"]
    assert res.z_output_v == pytest.approx(_retracted_v(rig)) and rig.z_output_v() == pytest.approx(res.z_output_v)
    assert rig.ownership.holders() == {"generator": "the drive sweep"} and old.active


def test_a_lease_seized_by_the_safe_state_refuses_to_act():
    rig = build_sim_rig()
    job = rig.lease("the approach", "z", "positioner")
    seized = rig.ownership.seize("the withdraw", ("z",))
    with pytest.raises(InstrumentBusy, match=r"the withdraw holds .*\(taken from the approach by the safe state\)"):
        job.require("the approach's next step")
    seized.release()
    job.release()  # harmless: the resources are not its any more
    assert rig.ownership.holders() == {"positioner": "the approach"} or rig.ownership.holders() == {}


def test_withdraw_on_a_daq_without_read_back_reports_what_it_wrote_and_backs_off_once(monkeypatch):
    rig = build_sim_rig()

    def cannot_tell(channel):
        raise ReadbackUnavailable("fake DAQ: no read-back")

    monkeypatch.setattr(rig.daq, "output_v", cannot_tell)
    first = withdraw(rig, coarse_steps=2)
    assert first.z_output_v == pytest.approx(_retracted_v(rig)) and first.coarse_steps == 2
    assert rig.plant.z_command_v == pytest.approx(_retracted_v(rig))
    assert make_safe(rig)["withdraw"]["coarse_steps"] == 0  # the rig is as the first left it


def test_withdraw_refuses_a_bad_slew_before_moving_anything():
    rig = build_sim_rig()
    writes = _record_writes(rig)
    with pytest.raises(InputError, match="withdraw_slew_nm_per_s"):
        withdraw(rig, slew_nm_per_s=-1.0)
    with pytest.raises(InputError, match="withdraw_coarse_steps"):
        withdraw(rig, coarse_steps=2.5)
    assert writes == []


# ------------------------------------------------------------------ STOP
class HoldDrive(Procedure):
    """A procedure that plays the drive and waits until it is cancelled."""

    name = "drive hold"
    resources = ("generator",)

    def __init__(self, started: threading.Event) -> None:
        super().__init__(None)
        self.started = started

    def execute(self, ctx):
        DriveControl(ctx.rig).set(294.9e3, 0.025, 0.0, sleep=ctx.sleep)
        self.started.set()
        while True:
            ctx.sleep(0.01)


# ------------------------------------------------------------------ nothing starts after STOP
def test_a_stop_while_a_job_loads_the_drive_leaves_it_off(monkeypatch):
    """STOP lands while the job writes the record (its longest step, before initiate):
    the drive stays off, where it used to start until the safe state's second pass."""
    rig = build_sim_rig()
    cancel = threading.Event()
    lease = rig.lease("the approach", "generator", cancel=cancel.set)
    dc = DriveControl(rig, lease=lease)
    wf = dc.design(rig.plant.config.resonance_hz, 0.1)
    write = rig.generator.write_waveform
    stops: list[dict] = []

    def write_then_stop(*args, **kwargs):
        write(*args, **kwargs)
        if not stops:
            stops.append(hold_now(rig))  # STOP, as if from the GUI thread meanwhile

    monkeypatch.setattr(rig.generator, "write_waveform", write_then_stop)
    with pytest.raises(Cancelled, match=r"the approach was stopped \(STOP\): the drive not started"):
        dc.start(wf)
    assert stops[0]["cancelled"] == ["the approach"] and cancel.is_set()
    assert not rig.generator.playback().running
    lease.release()


def test_a_drive_start_that_outlasts_stops_wait_is_switched_off_again(monkeypatch):
    """STOP's wait for the gate ran out while a slow ``initiate`` was still going (its abort
    came first): the start undoes itself when it returns."""
    monkeypatch.setattr(ownership_module, "SAFETY", dataclasses.replace(ownership_module.SAFETY,
                                                                        start_gate_wait_s=0.0))
    rig = build_sim_rig()
    lease = rig.lease("the tune", "generator", cancel=lambda: None)
    dc = DriveControl(rig, lease=lease)
    initiate = rig.generator.initiate

    def slow_initiate(*args, **kwargs):
        stop = threading.Thread(target=hold_now, args=(rig,))  # STOP, from another thread
        stop.start()
        stop.join(GUARD_S)  # it did not wait for the gate this start holds
        initiate(*args, **kwargs)

    monkeypatch.setattr(rig.generator, "initiate", slow_initiate)
    with pytest.raises(Cancelled, match="the drive undone"):
        dc.start(dc.design(rig.plant.config.resonance_hz, 0.1))
    assert not rig.generator.playback().running
    lease.release()


def _queued_switch():
    """A simulated rig's drive playing one record with the next one queued: (rig, its
    DriveControl, the slot playing, the slot queued)."""
    rig = build_sim_rig()
    dc = DriveControl(rig)
    f = rig.plant.config.resonance_hz
    dc.start(dc.design(f, 0.1))
    first = rig.generator.playing()
    return rig, dc, first, dc.queue(dc.design(f + 100.0, 0.1))


def _cancelled_sleep(dt_s):
    """The job's sleep once the operator has cancelled it."""
    raise Cancelled("cancelled by the operator")


def test_a_switch_cancelled_after_its_trigger_returns_once_the_new_record_plays():
    """The trigger is out when the job is cancelled: the generator switches at the record
    boundary anyway, so the job waits for it and leaves what plays (a cancelled sweep's
    last point), not a record about to change under the display."""
    rig, dc, before, nxt = _queued_switch()
    with pytest.raises(Cancelled):
        dc.switch(sleep=_cancelled_sleep)
    assert rig.generator.playing() == nxt != before
    f = rig.plant.config.resonance_hz
    assert dc.playing.freq_hz == pytest.approx(f + 100.0, abs=100.0) and dc.queued is None


def test_the_wait_for_a_cancelled_switch_ends_though_the_plant_falls_behind(monkeypatch):
    rig, dc, stuck, _ = _queued_switch()
    lag = [0.0]
    record_s = dc.current.record_s

    def falling_behind():  # a stalled plant: its lag grows faster than the wait
        lag[0] += record_s
        return lag[0]

    monkeypatch.setattr(rig, "plant_lag_s", falling_behind, raising=False)
    monkeypatch.setattr(rig.generator, "playing", lambda: stuck)  # never switches
    t0_s = rig.clock.now()
    with pytest.raises(Cancelled):
        dc.switch(sleep=_cancelled_sleep)
    # Followed for at most CANCELLED_SWITCH_EXTRA_LAG_S more than the lag it first read,
    # then given up: three records, that lag, the extra and one step.
    waited_s = rig.clock.now() - t0_s
    assert waited_s <= 3 * record_s + 1e-3 + 2 * record_s + CANCELLED_SWITCH_EXTRA_LAG_S + record_s / 8 + 1e-9


def test_the_wait_for_a_cancelled_switch_follows_a_plant_that_falls_behind_meanwhile(monkeypatch):
    """What the fresh-clone run saw: the plant fell further behind during the wait, and a
    wait bound to the lag it read first gave up just before the generator switched."""
    rig, dc, first, nxt = _queued_switch()
    record_s = dc.current.record_s
    t_lag_s = rig.clock.now() + 2 * record_s  # from here the plant is 8 records behind
    t_switch_s = rig.clock.now() + 10 * record_s  # and gets to the boundary that late
    monkeypatch.setattr(rig, "plant_lag_s", lambda: 8 * record_s if rig.clock.now() >= t_lag_s else 0.0,
                        raising=False)
    monkeypatch.setattr(rig.generator, "playing", lambda: nxt if rig.clock.now() >= t_switch_s else first)
    with pytest.raises(Cancelled):
        dc.switch(sleep=_cancelled_sleep)
    assert rig.generator.playing() == nxt and dc.queued is None  # waited for it, and follows what plays


def test_after_stop_a_job_cannot_switch_the_drive_to_its_next_record():
    rig = build_sim_rig()
    lease = rig.lease("the series", "generator", cancel=lambda: None)
    dc = DriveControl(rig, lease=lease)
    f = rig.plant.config.resonance_hz
    dc.start(dc.design(f, 0.1))
    slot = rig.generator.playing()
    assert dc.queue(dc.design(f + 100.0, 0.1)) is not None  # a phase-continuous switch
    rig.ownership.cancel_all()  # only the request to stop: the drive still plays
    with pytest.raises(Cancelled, match="the switch to the next record not started"):
        dc.switch(wait=False)
    rig.clock.advance(10 * dc.current.record_s)
    assert rig.generator.playing() == slot and dc.switches == 0
    lease.release()


def test_after_stop_a_procedure_cannot_start_its_own_z_loop():
    rig = build_sim_rig()
    lease = rig.lease("the approach", "z", cancel=lambda: None)
    loop = ZLoop(rig, lease=lease)
    rig.ownership.cancel_all()
    with pytest.raises(Cancelled, match="the Z loop not started"):
        loop.start()
    assert not loop.running and loop not in rig.ownership.loops
    lease.release()


def test_after_stop_a_job_cannot_close_its_loop_again_nor_restart_a_borrowed_one():
    rig = build_sim_rig()
    loop = ZLoop(rig)
    loop.start(enabled=False)
    proc = rig.ownership.borrow(loop.lease, "the freqresp", cancel=lambda: None)
    own_loop = ZLoop(rig, lease=rig.lease("the approach", "generator", cancel=lambda: None))
    own_loop.hold()
    rig.ownership.cancel_all()
    with pytest.raises(Cancelled, match="closing the Z loop not started"):
        own_loop.enable()
    assert not own_loop.controller.enabled
    assert not loop.running
    with pytest.raises(Cancelled, match="the Z loop not started"):
        loop.start(enabled=False)  # the ensure_running race: past its check, then STOP
    assert not loop.running
    proc.release()
    loop.stop()
    loop.start()  # the operator's explicit start after the safe state: a fresh lease
    assert loop.running and loop.controller.enabled
    loop.stop()


def test_a_procedures_starts_refuse_after_stop_or_its_own_cancel():
    rig = build_sim_rig()
    cancel = threading.Event()
    lease = rig.lease("the approach", "positioner", cancel=cancel.set)
    ctx = Context(rig, Progress(), cancel, None, [lease])
    moved = []
    with ctx.starting("positioner", "a coarse step"):
        moved.append(1)
    cancel.set()  # the runner's cancel, before STOP reaches the ownership
    with pytest.raises(Cancelled, match="cancelled by the operator"):
        with ctx.starting("positioner", "a coarse step"):
            moved.append(2)
    cancel.clear()
    rig.ownership.cancel_all()
    with pytest.raises(Cancelled, match="a coarse step not started"):
        with ctx.starting("positioner", "a coarse step"):
            moved.append(3)
    assert moved == [1]
    with pytest.raises(InputError, match="resource"):
        ctx.starting("generator", "the drive").__enter__()
    lease.release()


def test_the_approach_starts_the_drive_its_loop_and_every_coarse_step_through_the_gate(monkeypatch):
    gated: list[tuple[str, str]] = []
    starting = ownership_module.Lease.starting

    def recording(self, action, undo=None):
        gated.append((self.holder, action))
        return starting(self, action, undo)

    monkeypatch.setattr(ownership_module.Lease, "starting", recording)
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=300.0))
    moves = []
    move = rig.positioner.move_nm
    rig.positioner.move_nm = lambda d: (moves.append(d), move(d))[1]
    appr = Approach(ApproachParams()).run(rig)
    assert appr.completed and appr.engaged and moves
    assert gated.count(("the approach", "a coarse step")) == len(moves)
    assert ("the approach", "the drive") in gated and ("the approach", "the Z loop") in gated
    appr.zloop.stop()


@pytest.mark.parametrize("safe_state", ["withdraw", "hold"])
def test_stop_all_ends_the_loop_an_acquisition_and_a_procedure(safe_state):
    rig = build_sim_rig(clock=WallClock(), config=VirtualAFMConfig(initial_gap_nm=300.0))
    ZAxis(rig).set_v(0.5)
    loop = ZLoop(rig)  # bumpless from the read-back 0.5 V
    loop.hold()
    loop.start(enabled=False)
    out: dict = {}
    drive_on = threading.Event()
    proc = HoldDrive(drive_on)

    def run_procedure():
        out["procedure"] = proc.run(rig, safe_state="hold")

    acq_cancel, acq_holding = threading.Event(), threading.Event()

    def run_acquisition():
        with rig.lease("the acquisition", "digitizer", cancel=acq_cancel.set):
            acq_holding.set()
            try:
                acquire_record(rig.digitizer, sample_rate_hz=10e6, record_samples=2_000_000,
                               cancel=acq_cancel, clock=rig.clock)
                out["acquisition"] = "completed"
            except InstrumentError as exc:
                out["acquisition"] = f"error: {exc}"
            except Exception as exc:  # noqa: BLE001 - Cancelled is the expected end
                out["acquisition"] = type(exc).__name__

    threads = [threading.Thread(target=run_procedure), threading.Thread(target=run_acquisition)]
    for t in threads:
        t.start()
    try:
        assert drive_on.wait(GUARD_S) and acq_holding.wait(GUARD_S)
        assert rig.ownership.holders() == {"z": "the Z loop", "generator": "the drive hold",
                                           "digitizer": "the acquisition"}
        assert loop.running and rig.generator.is_running()
        done = stop_all(rig, zloop=loop, safe_state=safe_state)
    finally:
        acq_cancel.set()
        for t in threads:
            t.join(GUARD_S)
    assert not any(t.is_alive() for t in threads)
    assert set(done["cancelled"]) == {"the Z loop", "the drive hold", "the acquisition"}
    assert out["procedure"].status == "cancelled"
    assert out["acquisition"] in ("AcquisitionCancelled", "completed") or out["acquisition"].startswith("error")
    assert not loop.running and not rig.generator.is_running()
    assert rig.ownership.holders() == {}
    if safe_state == "withdraw":
        assert rig.z_output_v() == pytest.approx(_retracted_v(rig))
        assert done["withdraw"]["z_output_v"] == pytest.approx(_retracted_v(rig))
    else:
        assert rig.z_output_v() == pytest.approx(0.5) and "withdraw" not in done


# ------------------------------------------------------------------ faults
class FailingFetch:
    """Wraps ``rig.digitizer.fetch``: raises InstrumentError from call ``n`` on."""

    def __init__(self, rig, n: int) -> None:
        self.calls = 0
        self.n = n
        self._fetch = rig.digitizer.fetch
        rig.digitizer.fetch = self

    def __call__(self, *args, **kw):
        self.calls += 1
        if self.calls >= self.n:
            raise InstrumentError("sim-scope: fetch failed (injected)")
        return self._fetch(*args, **kw)


@pytest.mark.parametrize("safe_state", ["hold", "withdraw"])
def test_an_instrument_fault_leaves_the_configured_safe_state(safe_state, tmp_path):
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=300.0))
    rig.safe_state = safe_state  # the rig's configuration, no per-run override
    ZAxis(rig).set_v(0.4)
    fault = FailingFetch(rig, 5)
    path = tmp_path / "tune.h5"
    with pytest.raises(InstrumentError, match="injected"):
        Tune(SMALL_TUNE).run(rig, run_path=path)
    assert fault.calls >= 5
    assert not rig.generator.is_running()
    expected_v = 0.4 if safe_state == "hold" else _retracted_v(rig)
    assert rig.z_output_v() == pytest.approx(expected_v)
    run = open_run(path)
    assert run.complete and run.results["procedure"]["status"] == "failed"
    assert run.results["procedure"]["safe_state"]["safe_state"] == safe_state
    assert rig.ownership.holders() == {}


def test_a_procedure_refuses_an_unknown_safe_state_before_anything():
    rig = build_sim_rig()
    with pytest.raises(InputError, match="safe_state"):
        Tune(SMALL_TUNE).run(rig, safe_state="bogus")
    assert not rig.generator.is_running() and rig.ownership.holders() == {}


# ------------------------------------------------------------------ bumpless start
def test_the_loop_starts_bumpless_from_a_non_zero_read_back():
    rig = build_sim_rig()
    rig.daq.write(rig.z_channel, 0.7)
    writes = _record_writes(rig)
    loop = ZLoop(rig)
    loop.hold()
    loop.run_ticks(3)
    loop.stop()
    assert writes and all(w == pytest.approx(0.7) for w in writes)


def test_the_loop_refuses_to_guess_where_z_is(monkeypatch):
    rig = build_sim_rig()

    def cannot_tell(channel):
        raise ReadbackUnavailable("sim-daq: ao0 not written since the session opened")

    monkeypatch.setattr(rig.daq, "output_v", cannot_tell)
    with pytest.raises(InputError, match="initial_output_v.*z_start_v"):
        ZLoop(rig)
    with pytest.raises(ReadbackUnavailable):
        ZAxis(rig).z_v
    loop = ZLoop(rig, initial_output_v=0.2)  # a given start is taken as given
    assert loop.controller.last_output_v == pytest.approx(0.2)


def test_zloop_cli_start_names_the_z_start_option(monkeypatch):
    from argparse import Namespace

    from afm_lab.cli.zloop_cmds import _initial_z_v

    rig = build_sim_rig()
    rig.daq.write(rig.z_channel, -0.3)
    assert _initial_z_v(Namespace(z_start_v=None), rig) == pytest.approx(-0.3)
    assert _initial_z_v(Namespace(z_start_v=-0.3005), rig) == pytest.approx(-0.3)  # agrees: the read-back
    with pytest.raises(InputError, match="z_start_v=0.25.*read-back -0.3000 V"):
        _initial_z_v(Namespace(z_start_v=0.25), rig)  # a Z jump of 220 nm: refused

    def cannot_tell(channel):
        raise ReadbackUnavailable("fake DAQ: no read-back")

    monkeypatch.setattr(rig.daq, "output_v", cannot_tell)
    with pytest.raises(InputError, match="--z-start-v"):
        _initial_z_v(Namespace(z_start_v=None), rig)
    assert _initial_z_v(Namespace(z_start_v=0.25), rig) == 0.25  # what it is for


# ------------------------------------------------------------------ CLI
def test_withdraw_cli_prints_exactly_its_keys(capsys):
    assert main(["withdraw", "--backend", "sim", "--coarse-steps", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert tuple(out) == WITHDRAW_KEYS
    assert out["coarse_steps"] == 2 and out["z_output_v"] == pytest.approx(z_command_limits_v()[0])


def test_withdraw_cli_refuses_a_bad_slew_in_one_line(capsys):
    assert main(["withdraw", "--slew-nm-per-s", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "withdraw_slew_nm_per_s" in err


def test_safe_state_option_refuses_bogus_in_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["tune", "--safe-state", "bogus"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--safe-state" in err and "bogus" in err


def test_tune_cli_with_safe_state_hold(capsys):
    assert main(["tune", "--safe-state", "hold", "--ideal", "--coarse-points", "7", "--fine-points", "7",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "completed" and out["f0_hz"] > 0


def test_busy_and_readback_errors_reach_the_user_as_one_line(monkeypatch, capsys):
    from afm_lab.cli import safety_cmds

    def busy(args):
        raise InstrumentBusy("digitizer", "the approach", "the withdraw")

    monkeypatch.setattr(safety_cmds, "_withdraw", busy)
    assert main(["withdraw"]) == EXIT_BUSY
    err = capsys.readouterr().err
    assert err == "afm-lab: busy: the approach holds the digitizer (the withdraw cannot start)\n"

    def unknown(args):
        raise ReadbackUnavailable("sim-daq: ao0 cannot be read back")

    monkeypatch.setattr(safety_cmds, "_withdraw", unknown)
    assert main(["withdraw"]) == 1
    assert capsys.readouterr().err.count("\n") == 1


def test_every_procedure_declares_what_it_uses():
    from afm_lab.experiments.calibrate import Calibrate
    from afm_lab.experiments.series import Series

    assert set(Tune.resources) == {"generator", "digitizer"}
    assert set(Approach.resources) == set(Calibrate.resources) == {"generator", "digitizer", "z", "positioner"}
    assert set(FreqResp.resources) == set(Series.resources) == {"generator", "digitizer", "z"}


def test_ctrl_c_during_a_cli_withdraw_lets_it_finish_then_exits_130(tmp_path):
    """A withdraw is not stopped halfway: SIGINT while Z ramps is noted, the withdraw ends
    at the retracted end with the back-off, the JSON says where, exit status 130."""
    import os
    import signal
    import subprocess
    import sys
    import time

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "afm_lab", "withdraw", "--backend", "sim", "--slew-nm-per-s", "100",
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    seen: list[str] = []
    reader = threading.Thread(target=lambda: seen.extend(iter(lambda: proc.stderr.read(1), "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 120
    while "withdrawing Z" not in "".join(seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out = proc.stdout.read()
    assert proc.wait(120) == 130
    reader.join(10)
    res = json.loads(out)
    assert res["z_output_v"] == pytest.approx(z_command_limits_v()[0]) and res["coarse_steps"] == SAFETY.withdraw_coarse_steps
    assert "withdraw in progress, it finishes first" in "".join(seen)
