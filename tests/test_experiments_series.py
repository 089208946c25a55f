"""Step-sensitivity series on the virtual AFM (issue 7, thesis section 4.3.1).

Checks: the bi-harmonic drive gives the larger amplitude change where the physics core's
sensitivity (eq. 14, same model, same true gap, same step) says it should, and the
magnitudes agree within 3 %; the group statistics are exactly the analysis module's on
the same numbers (also when recomputed from the run file). Imperfections off, short
windows (200 cycles), 3 repeats per group, to keep the test fast.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.analysis.stats import group_statistics
from afm_lab.errors import InputError
from afm_lab.experiments.approach import Approach, ApproachParams
from afm_lab.experiments.series import Series, SeriesParams
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.runfile import open_run
from afm_lab.sim.physics.steady import IntegrationSettings
from afm_lab.sim.physics.studies import sensitivity
from afm_lab.sim.plant.config import VirtualAFMConfig
from afm_lab.zcontrol import z_resolution_nm


def test_series_bi_harmonic_change_and_statistics(tmp_path):
    steps = IntegrationSettings().steps_per_period
    cfg = VirtualAFMConfig(initial_gap_nm=300.0, max_step_norm=2.0 * math.pi / steps)
    rig = build_sim_rig(config=cfg)
    appr = Approach(ApproachParams(freq_hz=294.9e3, drive_v=0.025, setpoint_fraction=0.8)).run(rig)
    proc = Series(SeriesParams(freq_hz=294.9e3, drive_v=0.025, q=100.0, b_over_q=(0.0, 0.15), repeats=3,
                               step_nm=0.75, window_cycles=200, transient_cycles=250))
    res = proc.run(rig, zloop=appr.zloop, run_path=tmp_path / "series.h5")
    assert res.completed, res.message
    # The step is a whole number of Z codes (6 x 0.122 nm).
    assert res.step_nm == pytest.approx(6 * z_resolution_nm())
    changes = res.changes_by_group()
    assert list(changes) == ["0", "0.15"] and all(len(v) == 3 for v in changes.values())
    a_free_v = appr.free_amplitude_v
    a_free_nm = a_free_v * cfg.photodiode_nm_per_v
    model = cfg.model.with_(free_amplitude_nm=a_free_nm)
    measured, core = {}, {}
    for label, b in (("0", 0.0), ("0.15", 15.0)):
        rows = [r for r in res.rows if r.B == pytest.approx(b)]
        gap = float(np.mean([r.gap_nm_true for r in rows]))
        s = sensitivity(model, beta=294.9e3 / cfg.resonance_hz, xs_norm=gap / a_free_nm,
                        dxs=-res.step_nm / a_free_nm, B=b)
        core[label] = s.amplitude_h1_before - s.amplitude_h1_after
        measured[label] = float(np.mean(changes[label])) / a_free_v
        # The step was found where the loop applied it.
        assert all(abs(r.detected_cycle - r.step_cycle) <= 3 for r in rows)
    assert core["0.15"] > core["0"]  # what the simulated physics gives here
    assert measured["0.15"] > measured["0"]
    for label in core:
        assert measured[label] == pytest.approx(core[label], rel=0.03)
    # Statistics: exactly the analysis module's on the same numbers.
    expected = [g.as_dict() for g in group_statistics(changes)]
    assert res.groups == expected
    assert res.groups[1]["p_welch"] < 0.01 and res.groups[1]["change_percent"] > 5.0
    run = open_run(res.run_path)
    table = run.tables["steps"]
    from_file: dict[str, list[float]] = {}
    for bq, ch in zip(table["b_over_q"], table["change_v"]):
        from_file.setdefault(f"{bq:g}", []).append(float(ch))
    assert [g.as_dict() for g in group_statistics(from_file)] == expected
    assert len(run.records) == 6 and run.records["bq0.15_rep03"].meta["step_nm"] == pytest.approx(res.step_nm)
    assert list(run.tables["groups"]["label"]) == ["0", "0.15"]
    # The loop is back in control with no step left over.
    assert appr.zloop.controller.step_v == 0.0 and appr.zloop.controller.enabled


def test_series_refuses_bad_requests_before_anything_moves():
    rig = build_sim_rig()
    with pytest.raises(InputError, match="repeats"):
        Series(SeriesParams(repeats=1)).run(rig)
    with pytest.raises(InputError, match="step_nm"):
        Series(SeriesParams(step_nm=0.0)).run(rig)
    with pytest.raises(InputError, match="b_over_q"):  # B = 4 Q: beyond |B| < 3Q/4
        Series(SeriesParams(b_over_q=(0.0, 4.0))).run(rig)
    with pytest.raises(InputError, match="b_over_q=0.5 .*output limit"):  # B = 0.5 Q = 500: the peak exceeds 10 V
        Series(SeriesParams(b_over_q=(0.0, 0.5), q=1000.0)).run(rig)
    with pytest.raises(InputError, match="zloop"):  # no engaged Z loop
        Series(SeriesParams(b_over_q=(0.0,))).run(rig)
    assert not rig.generator.is_running()
