"""Acquisition against the simulated digitizer of the virtual AFM (other area's backend):
the record's time base and length come through and land in a run file."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.acquisition import PartialAcquisition, acquire_to_run
from afm_lab.errors import LimitExceeded
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.runfile import RunWriter, open_run


def test_sim_digitizer_record_into_run_file(tmp_path):
    rig = build_sim_rig(seed=1)
    rig.clock.advance(0.01)
    seen = []
    with RunWriter(tmp_path / "sim.h5", settings={"digitizer": {"range_vpp": 1.0}}) as run:
        rec = acquire_to_run(run, "photodiode", rig.digitizer, meta={"freq_hz": 294.9e3}, sample_rate_hz=25e6,
                             record_samples=100_000, vertical_range_vpp=1.0, chunk_samples=40_000,
                             clock=rig.clock, progress=lambda f, s="": seen.append(f))
    assert rec.n_samples == 100_000 and rec.sample_rate_hz == 25e6
    assert rec.t0_s == pytest.approx(0.01)
    assert rig.clock.now() >= 0.01 + 100_000 / 25e6
    assert seen == [0.0, 0.4, 0.8, 1.0]
    back = open_run(tmp_path / "sim.h5").record("photodiode")
    assert np.array_equal(back.volts, rec.volts) and back.meta["freq_hz"] == 294.9e3
    assert back.t0_s == pytest.approx(0.01)


def test_sim_digitizer_limits_refused_and_short_timeout_is_partial():
    from afm_lab.acquisition import acquire_record

    rig = build_sim_rig(seed=1)
    with pytest.raises(LimitExceeded):
        acquire_record(rig.digitizer, 25e6, rig.digitizer.max_record_samples() + 1, 1.0, clock=rig.clock)
    # Skip polling: the sim's fetch then waits on the clock and refuses a wait beyond timeout.
    with pytest.raises(PartialAcquisition) as info:
        acquire_record(rig.digitizer, 1e3, 10_000, 1.0, clock=rig.clock, chunk_samples=2_000,
                       wait_for_complete=False, timeout_s=1.0)
    assert info.value.fetched_samples == 0 and "timed out" in str(info.value)
