"""Ownership of a rig's resources (``instruments.ownership``): leases, borrowing,
hand-over and STOP's cancel callbacks, without instruments."""

from __future__ import annotations

import contextlib
import dataclasses
import threading

import pytest

from afm_lab.errors import Cancelled, InputError, InstrumentBusy
from afm_lab.instruments import ownership as ownership_module
from afm_lab.instruments.ownership import Ownership

#: Hang guard for joins and event waits (not a speed target).
GUARD_S = 60.0


def test_acquire_is_all_or_nothing_and_names_the_holder():
    own = Ownership()
    a = own.acquire("the approach", ("digitizer", "z"))
    with pytest.raises(InstrumentBusy, match=r"^the approach holds the digitizer \(the acquisition cannot start\)$"):
        own.acquire("the acquisition", ("generator", "digitizer"))
    assert own.holder_of("generator") is None  # nothing kept from the refused request
    a.release()
    a.release()  # harmless twice
    assert own.holders() == {}


def test_unknown_or_empty_resources_are_input_errors():
    own = Ownership()
    with pytest.raises(InputError, match="resource"):
        own.acquire("x", ("laser",))
    with pytest.raises(InputError, match="resources"):
        own.acquire("x", ())


def test_a_borrowed_lease_refuses_its_lender_and_returns_on_release():
    own = Ownership()
    loop = own.acquire("the Z loop", ("z",))
    proc = own.borrow(loop, "the freqresp")
    assert own.holder_of("z") == "the freqresp" and not loop.active
    with pytest.raises(InstrumentBusy, match="the freqresp holds .*borrowed from the Z loop"):
        loop.require("step")
    with pytest.raises(InstrumentBusy):
        own.borrow(loop, "the series")  # already lent
    proc.release()
    assert own.holder_of("z") == "the Z loop" and loop.active
    loop.require("step")


def test_a_lender_released_while_lent_takes_its_borrower_with_it():
    own = Ownership()
    loop = own.acquire("the Z loop", ("z",))
    proc = own.borrow(loop, "the freqresp")
    loop.release()
    assert proc.released and own.holders() == {}


def test_hand_over_leaves_the_resources_with_the_borrower():
    own = Ownership()
    loop = own.acquire("the Z loop", ("z",))
    proc = own.borrow(loop, "the approach")
    own.hand_over(loop)
    assert loop.released and not proc.released and proc.lender is None
    assert own.holders() == {"z": "the approach"}
    with pytest.raises(InstrumentBusy, match="the approach holds"):
        own.acquire("the Z panel", ("z",))
    proc.release()
    assert own.holders() == {}
    plain = own.acquire("the Z loop", ("z",))
    own.hand_over(plain)  # not lent: a plain release
    assert plain.released and own.holders() == {}


def test_cancel_all_asks_borrowers_first_and_keeps_going_past_a_failing_callback():
    own = Ownership()
    asked: list[str] = []

    def boom():
        asked.append("gen")
        raise RuntimeError("callback failed")

    loop = own.acquire("the Z loop", ("z",), cancel=lambda: asked.append("loop"))
    own.borrow(loop, "the series", cancel=lambda: asked.append("series"))
    own.acquire("the drive sweep", ("generator",), cancel=boom)
    holders = own.cancel_all()
    assert asked.index("series") < asked.index("loop") and "gen" in asked
    assert set(holders) == {"the Z loop", "the series", "the drive sweep"}
    assert own.holders()["z"] == "the series"  # cancel asks; it does not release


def test_a_lease_of_another_rig_cannot_be_borrowed():
    mine, other = Ownership(), Ownership()
    lease = other.acquire("the Z loop", ["z"])
    with pytest.raises(InputError, match="another rig"):
        mine.borrow(lease, "the approach")
    assert lease.active and mine.holders() == {}


def test_after_stop_a_cancelled_lease_starts_nothing_and_a_new_one_may():
    own = Ownership()
    job = own.acquire("the approach", ("generator", "positioner"), cancel=lambda: None)
    loop = own.acquire("the Z loop", ("z",), cancel=lambda: None)
    proc = own.borrow(loop, "the series")  # no cancel of its own: its lender's counts
    quiet = own.acquire("the rig check", ("digitizer",))  # no cancel: not asked
    with job.starting("the drive"):
        pass  # before STOP: allowed
    own.cancel_all()
    assert job.cancelled and loop.cancelled and not quiet.cancelled
    with pytest.raises(Cancelled, match=r"^the approach was stopped \(STOP\): the drive not started$"):
        with job.starting("the drive"):
            raise AssertionError("the block must not run")
    with pytest.raises(Cancelled, match="the series was stopped"):
        with proc.starting("the Z loop"):
            raise AssertionError("the block must not run")
    with quiet.starting("an acquisition"):
        pass
    for lease in (proc, loop, job):
        lease.release()
    again = own.acquire("the approach", ("generator",), cancel=lambda: None)
    with again.starting("the drive"):  # the operator's next job starts normally
        pass


def test_stop_waits_for_a_start_in_progress_then_refuses_the_next(monkeypatch):
    """What a job started inside the gate went out before STOP's abort (which stops it);
    nothing goes out after: cancel_all cannot slip in between a job's check and its start."""
    _gate_wait(monkeypatch, GUARD_S)
    own = Ownership()
    job = own.acquire("the approach", ("generator",), cancel=lambda: order.append("asked"))
    order: list[str] = []
    inside, go = threading.Event(), threading.Event()

    def start():
        with job.starting("the drive"):
            inside.set()
            assert go.wait(GUARD_S)
            order.append("started")

    starter = threading.Thread(target=start)
    starter.start()
    assert inside.wait(GUARD_S)
    stopper = threading.Thread(target=own.cancel_all)
    stopper.start()
    stopper.join(0.05)
    assert stopper.is_alive() and not job.cancelled  # held at the gate (for up to GUARD_S)
    go.set()
    starter.join(GUARD_S)
    stopper.join(GUARD_S)
    assert order == ["started", "asked"] and job.cancelled
    with pytest.raises(Cancelled):
        with job.starting("the drive"):
            pass


def _gate_wait(monkeypatch, wait_s: float) -> None:
    """Set ``SAFETY.start_gate_wait_s`` as the ownership module reads it."""
    monkeypatch.setattr(ownership_module, "SAFETY", dataclasses.replace(ownership_module.SAFETY,
                                                                        start_gate_wait_s=wait_s))


@contextlib.contextmanager
def _hung_start(lease):
    """A thread inside ``lease.starting`` that does not return (an instrument that
    stopped answering) while the block runs; yields the thread, released at the end.
    Cancelled meanwhile, the start raises when it returns (kept in ``thread.refused``)."""
    inside, go = threading.Event(), threading.Event()

    def hung():
        try:
            with lease.starting("the drive"):
                inside.set()
                go.wait(GUARD_S)
        except Cancelled as exc:
            starter.refused = exc  # type: ignore[attr-defined]

    starter = threading.Thread(target=hung)
    starter.start()
    try:
        assert inside.wait(GUARD_S)
        yield starter
    finally:
        go.set()
        starter.join(GUARD_S)


def test_stop_does_not_wait_long_for_a_start_that_hangs(monkeypatch):
    _gate_wait(monkeypatch, 0.01)
    own = Ownership()
    job = own.acquire("the approach", ("generator",), cancel=lambda: None)
    with _hung_start(job) as starter:
        assert own.cancel_all() == ["the approach"]  # returns after the gate wait
        assert starter.is_alive() and job.cancelled  # not after the hung start
    assert "the drive done; nothing more starts" in str(starter.refused)


def test_a_start_does_not_wait_long_for_the_gate_another_start_holds(monkeypatch):
    _gate_wait(monkeypatch, 0.01)
    own = Ownership()
    hung = own.acquire("the tune", ("generator",), cancel=lambda: None)
    loop = own.acquire("the Z loop", ("z",), cancel=lambda: None)
    with _hung_start(hung) as starter:
        with loop.starting("closing the Z loop"):  # the GUI thread's Enable: not frozen
            pass
        assert starter.is_alive()
        own.cancel_all()
        with pytest.raises(Cancelled):  # ungated, the checks still refuse after STOP
            with loop.starting("closing the Z loop"):
                pass


def test_a_start_that_outlasts_stops_wait_undoes_itself(monkeypatch):
    _gate_wait(monkeypatch, 0.0)
    own = Ownership()
    job = own.acquire("the approach", ("generator",), cancel=lambda: None)
    undone: list[str] = []
    with pytest.raises(Cancelled, match=r"^the approach was stopped \(STOP\): the drive undone$"):
        with job.starting("the drive", undo=lambda: undone.append("drive off")):
            stop = threading.Thread(target=own.cancel_all)  # STOP, from another thread
            stop.start()
            stop.join(GUARD_S)  # it did not wait for the gate this start holds
    assert undone == ["drive off"]
    other = own.acquire("the calibrate", ("positioner",), cancel=lambda: None)
    with pytest.raises(Cancelled, match="a coarse move done; nothing more starts"):
        with other.starting("a coarse move"):  # no undo: the step stays done
            stop = threading.Thread(target=own.cancel_all)
            stop.start()
            stop.join(GUARD_S)


def test_a_seized_or_released_lease_starts_nothing_but_a_lent_one_may():
    own = Ownership()
    loop = own.acquire("the Z loop", ("z",))
    proc = own.borrow(loop, "the series")
    with loop.starting("the Z loop"):  # the borrower restarting the loop it borrowed
        pass
    own.seize("the withdraw", ("z",))
    with pytest.raises(InstrumentBusy, match="the withdraw"):
        with proc.starting("the Z loop"):
            pass
    drive = own.acquire("the drive", ("generator",))
    drive.release()
    with pytest.raises(InstrumentBusy, match="released"):
        with drive.starting("the drive"):
            pass
