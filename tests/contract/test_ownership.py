"""Ownership is the rig's, not the backend's: the same refusals on a rig of every backend."""

from __future__ import annotations

import pytest

from afm_lab.errors import InstrumentBusy
from afm_lab.instruments import selfcheck


def test_a_held_resource_refuses_a_second_holder_naming_the_first(bench):
    rig = bench.rig
    with rig.lease("the approach", "digitizer", "z"):
        with pytest.raises(InstrumentBusy, match="the approach holds the digitizer") as err:
            rig.lease("the acquisition", "digitizer")
        assert "the acquisition cannot start" in str(err.value)
        with pytest.raises(InstrumentBusy, match="the approach"):
            rig.lease("the Z loop", "z")
        with rig.lease("the tune", "generator"):  # other resources are independent
            assert rig.ownership.holders() == {"digitizer": "the approach", "z": "the approach",
                                               "generator": "the tune"}
    assert rig.ownership.holders() == {}


def test_all_or_nothing_and_release_twice_is_harmless(bench):
    rig = bench.rig
    held = rig.lease("the tune", "generator")
    with pytest.raises(InstrumentBusy):
        rig.lease("the series", "digitizer", "generator")
    assert rig.ownership.holder_of("digitizer") is None  # nothing taken by the refused request
    held.release()
    held.release()
    assert rig.ownership.holders() == {}


def test_a_borrowed_lease_refuses_its_lender_until_given_back(bench):
    rig = bench.rig
    loop_lease = rig.lease("the Z loop", "z")
    child = rig.ownership.borrow(loop_lease, "the approach")
    assert rig.ownership.holder_of("z") == "the approach"
    with pytest.raises(InstrumentBusy, match="the approach"):
        loop_lease.require("the Z loop's tick")
    child.release()
    loop_lease.require("the Z loop's tick")
    assert rig.ownership.holder_of("z") == "the Z loop"
    loop_lease.release()


def test_stop_asks_every_holder_to_cancel(bench):
    rig = bench.rig
    asked: list[str] = []
    with rig.lease("the acquisition", "digitizer", cancel=lambda: asked.append("acq")), \
            rig.lease("the tune", "generator", cancel=lambda: asked.append("tune")):
        assert sorted(rig.ownership.cancel_all()) == ["the acquisition", "the tune"]
    assert sorted(asked) == ["acq", "tune"]


def test_the_ownership_check_of_rig_check_passes(bench):
    check = selfcheck.check_ownership(bench.rig)
    assert check.ok, check.detail
    with bench.rig.lease("the approach", "generator"):
        check = selfcheck.check_generator_playback(bench.rig)
        assert not check.ok and "the approach holds the generator" in check.detail
