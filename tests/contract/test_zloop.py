"""The Z loop starts bumplessly from the Z read back on every backend, and refuses when
the DAQ cannot tell where Z is (never assumes 0 V)."""

from __future__ import annotations

import dataclasses

import pytest

from afm_lab.errors import InputError, ReadbackUnavailable
from afm_lab.zcontrol import ZLoop

Z_V = 1.25


class _Unknowing:
    """A DAQ whose output read-back is unavailable (everything else is the real one)."""

    def __init__(self, daq) -> None:
        self._daq = daq

    def __getattr__(self, name):
        return getattr(self._daq, name)

    def output_v(self, channel):
        raise ReadbackUnavailable(f"DAQ {self._daq.resource!r} cannot read back {channel}")


def _first_ticks_hold(rig, z_v: float) -> None:
    loop = ZLoop(rig)
    assert loop.controller.last_output_v == pytest.approx(z_v, abs=1e-9)
    loop.start(enabled=False)
    try:
        loop.run_ticks(2)
    finally:
        loop.stop()
    written = loop.history()["output_v"]
    assert len(written) >= 2
    assert written[0] == pytest.approx(z_v, abs=1e-9)  # no jump at the first tick
    assert rig.z_output_v() == pytest.approx(z_v, abs=1e-3)


def test_the_loop_starts_from_the_z_read_back(bench):
    rig = bench.rig
    rig.daq.write(rig.z_channel, Z_V)
    _first_ticks_hold(rig, rig.z_output_v())


@pytest.mark.parametrize("backend", ["ni", "visa"])
def test_a_new_session_reads_back_the_output_the_card_still_has(make_bench, backend):
    bench = make_bench(backend)
    bench.rig.daq.write(bench.rig.z_channel, Z_V)
    # Outputs keep their value on close; a new session must see it. (A VISA DAQ opened
    # with its default reset is put to its power-on state: the rig file says reset = false.)
    rig = bench.reopen(**({"reset": False} if backend == "visa" else {}))
    z_v = rig.z_output_v()
    assert z_v == pytest.approx(Z_V, abs=0.01)
    _first_ticks_hold(rig, z_v)


def test_the_loop_refuses_to_start_when_z_is_unknown(bench):
    rig = bench.rig
    rig.daq.write(rig.z_channel, Z_V)
    sent = bench.sent()
    blind = dataclasses.replace(rig, daq=_Unknowing(rig.daq))
    with pytest.raises(InputError, match="initial_output_v"):
        ZLoop(blind)
    assert bench.sent() == sent
    assert rig.daq.output_v(rig.z_channel) == pytest.approx(Z_V, abs=0.01)
    assert rig.ownership.holders() == {}


def test_the_ni_loop_refuses_a_fresh_session_that_only_knows_what_it_wrote(make_bench):
    bench = make_bench("ni")
    bench.rig.daq.write(bench.rig.z_channel, Z_V)
    rig = bench.reopen(z_readback="written")
    with pytest.raises(ReadbackUnavailable):
        rig.z_output_v()
    with pytest.raises(InputError, match="initial_output_v"):
        ZLoop(rig)
