"""Ownership of a rig's resources (``instruments.ownership``): leases, borrowing,
hand-over and STOP's cancel callbacks, without instruments."""

from __future__ import annotations

import pytest

from afm_lab.errors import InputError, InstrumentBusy
from afm_lab.instruments.ownership import Ownership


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
