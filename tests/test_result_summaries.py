"""Procedure results as an operator reads them (``experiments.result_text``): every
result key described once (a parameter's description or ``RESULT_KEYS``), values with
units, nested values as sentences, and a summary per procedure, on real results of the
virtual AFM (virtual clock, small settings)."""

from __future__ import annotations

import dataclasses
import math
import threading

import pytest

from afm_lab.clock import VirtualClock
from afm_lab.experiments.approach import Approach, ApproachParams, ApproachResult, contact_points, contact_range_nm
from afm_lab.experiments.calibrate import CalibrateResult
from afm_lab.experiments.freqresp import FreqResp, FreqRespParams, FreqRespResult
from afm_lab.experiments.result_text import (NOT_MEASURED, RESULT_KEYS, describe_safe_state, format_quantity,
                                             key_description, result_rows, result_summary)
from afm_lab.experiments.safety import make_safe
from afm_lab.experiments.series import Series, SeriesParams, SeriesResult
from afm_lab.experiments.tune import Tune, TuneParams, TuneResult
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.sim.plant.config import VirtualAFMConfig

RESULTS = {"tune": TuneResult, "calibrate": CalibrateResult, "approach": ApproachResult,
           "freqresp": FreqRespResult, "series": SeriesResult}


def test_values_are_formatted_with_their_units():
    assert format_quantity(294_912.0, "Hz") == "294.912 kHz"
    assert format_quantity(12.3, "nm") == "12.3 nm"
    assert format_quantity(-1760.0, "nm") == "-1.76 µm"
    assert format_quantity(0.025, "V") == "0.025 V"
    assert format_quantity(0.25, "s") == "250 ms"
    assert format_quantity(125.0, "s") == "2 min 5 s"
    assert format_quantity(3, "") == "3"
    assert format_quantity(True) == "yes"
    assert format_quantity(math.nan, "V") == NOT_MEASURED
    assert format_quantity(None, "V") == NOT_MEASURED


def test_every_result_key_is_described_once():
    for name, cls in RESULTS.items():
        for f in dataclasses.fields(cls):
            if f.name in cls.ARRAY_FIELDS:
                continue
            desc = key_description(name, f.name)
            assert desc is not None, f"{name}.{f.name} has no description"
            assert desc.label and "_" not in desc.label, (name, f.name, desc.label)
    # a key that is a parameter takes the parameter's description, not a second copy
    assert key_description("approach", "setpoint_fraction").label == "setpoint"
    assert "setpoint_fraction" not in RESULT_KEYS


def test_the_safe_state_reads_as_a_sentence():
    rig = build_sim_rig()
    try:
        withdrawn = describe_safe_state(make_safe(rig, safe_state="withdraw"))
        held = describe_safe_state(make_safe(rig, safe_state="hold"))
    finally:
        rig.close()
    assert withdrawn.startswith("withdrawn (Z at -1.76 µm") and "drive off" in withdrawn
    assert "digitizer aborted" in withdrawn and "{" not in withdrawn
    assert held.startswith("held (Z at -1.76 µm)") and "drive off" in held
    assert describe_safe_state({}) == "nothing needed"


@pytest.fixture(scope="module")
def runs():
    """Tune, approach, series and a frequency response on one virtual AFM."""
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=600.0), clock=VirtualClock())
    out = {"tune": Tune(TuneParams(coarse_points=7, fine_points=7)).run(rig)}
    approach = Approach(ApproachParams(handover_s=1.0))
    out["approach"] = appr = approach.run(rig)
    out["series"] = Series(SeriesParams(b_over_q=(0.0,), repeats=2)).run(rig, zloop=appr.zloop)
    out["freqresp"] = FreqResp(FreqRespParams(start_hz=294_700, stop_hz=295_100, step_hz=200,
                                              free_amplitude_v=appr.free_amplitude_v)).run(rig, zloop=appr.zloop)
    yield out
    make_safe(rig, appr.zloop)
    rig.close()


def _rows(name, res):
    return {r.label: r.text for r in result_rows(name, res.summary())}


@pytest.mark.parametrize("name", ["tune", "approach", "series", "freqresp"])
def test_rows_have_labels_and_units_and_no_raw_text(runs, name):
    res = runs[name]
    assert res.completed, res.message
    rows = result_rows(name, res.summary())
    assert rows
    for r in rows:
        assert "_" not in r.label, r
        assert "{" not in r.text and "}" not in r.text and "[" not in r.text, r
    texts = {r.label: r.text for r in rows}
    assert texts["status"] == "completed" and texts["safe state"] == "nothing needed"
    assert texts["wall time"].endswith(" s") or texts["wall time"].endswith(" ms")


def test_tune_summary_gives_f0_q_and_drive(runs):
    res = runs["tune"]
    rows = _rows("tune", res)
    assert rows["resonance f0"] == format_quantity(res.f0_hz, "Hz") and rows["resonance f0"].endswith(" kHz")
    lines = result_summary("tune", res)
    assert lines[0].startswith(f"Resonance f0 = {format_quantity(res.f0_hz, 'Hz')}")
    assert f"Q = {format_quantity(res.q)}" in lines[0]
    assert "Drive set to" in lines[1] and " nm " in lines[1]


def test_approach_summary_gives_the_engage_point_steps_and_time(runs):
    res = runs["approach"]
    assert res.engaged
    rows = _rows("approach", res)
    assert rows["free amplitude"] == format_quantity(res.free_amplitude_v, "V")
    assert rows["Z held by the loop"].endswith(" nm")
    assert rows["engaged"] == "yes" and rows["setpoint"] == "0.8"
    lines = result_summary("approach", res)
    assert lines[0].startswith(f"Engaged at Z = {format_quantity(res.z_loop_nm, 'nm')}")
    assert f"{res.coarse_steps} coarse + {res.fine_steps} fine steps" in lines[1]
    assert lines[-1].startswith("Took ")


def test_the_contact_range_covers_the_engage_points(runs):
    res = runs["approach"]
    lo, hi = contact_range_nm(res)
    part = contact_points(res)
    x_loop = res.trace_positioner_nm[-1] + res.trace_z_nm[-1]
    x_stop = res.positioner_travel_nm + res.z_stop_nm
    assert lo <= x_stop <= hi and lo <= x_loop <= hi
    full = max(p + z for p, z in zip(res.trace_positioner_nm, res.trace_z_nm))
    assert hi - lo < 0.2 * full  # a zoom, not the whole approach
    assert part.stop == len(res.trace_kind) and res.trace_kind[part.start] not in ("fine", "loop")


def test_series_and_freqresp_rows_describe_their_groups_and_curves(runs):
    rows = _rows("series", runs["series"])
    assert rows["B/Q = 0"].startswith("mean change ") and "(n = 2)" in rows["B/Q = 0"]
    assert rows["Z step"].endswith(" nm")
    lines = result_summary("series", runs["series"])
    assert "2 steps in 1 group(s)" in lines[0]
    fr = runs["freqresp"]
    rows = _rows("freqresp", fr)
    curve = next(k for k in rows if k.startswith("curve 1"))
    assert "B = 0" in rows[curve] and ("no drop or jump" in rows[curve] or "drop at" in rows[curve])
    lines = result_summary("freqresp", fr)
    assert lines[0].startswith("1 curve(s)") and "peak " in lines[1] and " kHz" in lines[1]


def test_a_cancelled_approach_says_so_and_what_was_made_safe():
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=600.0), clock=VirtualClock())
    cancel = threading.Event()
    proc = Approach(ApproachParams(handover_s=1.0))

    def progress(fraction, status=""):
        if proc.partial_result().probes >= 5:
            cancel.set()

    try:
        res = proc.run(rig, progress=progress, cancel=cancel)
    finally:
        rig.close()
    assert res.status == "cancelled"
    lines = result_summary("approach", res)
    assert lines[0].startswith("Cancelled")
    assert lines[1].startswith("Rig made safe: withdrawn (Z at -1.76 µm")
    assert lines[2].startswith("Not engaged; free amplitude ")
    rows = _rows("approach", res)
    assert rows["safe state"].startswith("withdrawn (") and rows["engaged"] == "no"
