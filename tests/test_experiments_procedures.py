"""Tune, force calibration and approach against the virtual AFM (issue 7 checks).

Tolerances, stated:
* tune: f0 within 1 % of the line width f0/Q and Q within 2 % of the configured values
  (noise, drift and quantization on); the free amplitude set within 1 % of the request.
* calibration: the conversion factor within 1 % of the configured photodiode nm/V.
* approach: the loop holds the requested amplitude fraction within 0.01; at no point of
  the approach does the peak DMT contact force exceed 50 nN, nor 1.1 x the force of
  steady tapping at the requested amplitude (about 38 nN in this stiff DMT model: the
  tip indents ~0.26 nm at the bottom of each swing). Pressing one 26 nm motor step too
  far would be ~200 nN of static force at k = 7.5 N/m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.errors import InputError
from afm_lab.experiments.approach import AmplitudeCollapse, Approach, ApproachParams
from afm_lab.experiments.calibrate import Calibrate, CalibrateParams, fit_contact_slope
from afm_lab.experiments.tune import Tune, TuneParams, fit_resonance, oscillator_amplitude
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.runfile import open_run
from afm_lab.sim.plant.config import VirtualAFMConfig, demo_config


def test_fit_resonance_recovers_f0_and_q_from_noisy_points():
    rng = np.random.default_rng(1)
    f = np.linspace(280e3, 300e3, 41)
    a = oscillator_amplitude(f, 291.3e3, 140.0, 0.8) + rng.normal(0, 0.004, f.size)
    fit = fit_resonance(f, a)
    assert abs(fit.f0_hz - 291.3e3) < 0.01 * 291.3e3 / 140.0
    assert fit.q == pytest.approx(140.0, rel=0.02)
    assert fit.peak_amplitude_v == pytest.approx(0.8, rel=0.01)
    # The fit is not the largest reading: the grid misses f0 by up to half a step.
    assert abs(f[np.argmax(a)] - 291.3e3) > abs(fit.f0_hz - 291.3e3)


def test_fit_resonance_refuses_too_few_points():
    with pytest.raises(InputError, match="sweep points"):
        fit_resonance([1.0, 2.0, 3.0], [1.0, 2.0, 1.0])


def test_tune_finds_configured_resonance_and_q_and_sets_free_amplitude(tmp_path):
    cfg = demo_config(seed=3, resonance_hz=287.4e3, q=80.0)
    rig = build_sim_rig(config=cfg)
    fractions = []
    res = Tune(TuneParams(nominal_hz=290e3, span_hz=24e3, coarse_points=13, fine_points=13,
                          target_free_amplitude_nm=20.0)).run(
        rig, progress=lambda f, s: fractions.append(f), run_path=tmp_path / "tune.h5")
    assert res.completed
    linewidth = 287.4e3 / 80.0
    assert abs(res.f0_hz - 287.4e3) < 0.01 * linewidth
    assert res.q == pytest.approx(80.0, rel=0.02)
    assert res.free_amplitude_nm == pytest.approx(20.0, rel=0.01)
    # Ground truth: the plant's own free amplitude of the drive now playing.
    assert rig.plant.free_amplitude_nm == pytest.approx(20.0, rel=0.01)
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    run = open_run(res.run_path)
    assert run.complete and run.results["procedure"]["status"] == "completed"
    assert run.results["tune"]["f0_hz"] == pytest.approx(res.f0_hz)
    assert run.tables["sweep"]["freq_hz"].size == 26
    assert run.settings["drive"]["drive_v"] == pytest.approx(res.drive_v)


def test_tune_refuses_bad_input_before_touching_the_generator():
    rig = build_sim_rig()
    with pytest.raises(InputError, match="span_hz"):
        Tune(TuneParams(span_hz=-5.0)).run(rig)
    with pytest.raises(InputError, match="sweep_drive_v"):
        Tune(TuneParams(sweep_drive_v=20.0)).run(rig)
    assert not rig.generator.is_running()


def test_calibration_recovers_configured_conversion_factor(tmp_path):
    cfg = demo_config(seed=5, photodiode_nm_per_v=12.0)
    rig = build_sim_rig(config=cfg)
    res = Calibrate(CalibrateParams(freq_hz=294.9e3, drive_v=0.025, photodiode_nm_per_v_guess=15.0)).run(
        rig, run_path=tmp_path / "cal.h5")
    assert res.completed
    assert res.conversion_nm_per_v == pytest.approx(12.0, rel=0.01)
    assert res.free_amplitude_nm == pytest.approx(24.0, rel=0.015)
    assert res.fit_points >= 5 and res.fit_r2 > 0.999
    # The triangle went into contact and back out; Z ends out of contact.
    assert min(res.amplitude_approach_v) < 0.2 * res.free_amplitude_v
    assert res.amplitude_retract_v[-1] > 0.95 * res.free_amplitude_v
    assert rig.plant.gap_nm() > 20.0
    run = open_run(res.run_path)
    assert set(run.tables) == {"approach", "retract"}
    assert run.results["calibration"]["conversion_nm_per_v"] == pytest.approx(res.conversion_nm_per_v)


def test_contact_fit_needs_points_in_the_contact_region():
    z = np.arange(10.0)
    with pytest.raises(InputError, match="contact region"):
        fit_contact_slope(z, np.ones(10), free_amplitude_v=1.0)


def _track_min_gap(rig, log):
    """Record the plant's closest tip approach (ground truth) after every Z command."""
    write = rig.daq.write

    def spy(channel, value_v):
        write(channel, value_v)
        if rig.plant.gap_nm() < 40.0:  # only near the surface (the orbit costs a settle)
            log.append(rig.plant.orbit()["min_gap_nm"])

    rig.daq.write = spy


def test_approach_stops_at_requested_amplitude_without_pressing_the_tip(tmp_path):
    cfg = VirtualAFMConfig(initial_gap_nm=1200.0)
    rig = build_sim_rig(config=cfg)
    gaps: list[float] = []
    _track_min_gap(rig, gaps)
    proc = Approach(ApproachParams(freq_hz=294.9e3, drive_v=0.025, setpoint_fraction=0.7, handover_s=10.0))
    res = proc.run(rig, run_path=tmp_path / "approach.h5")
    assert res.completed and res.engaged
    assert res.coarse_steps >= 1 and res.fine_steps >= 1
    assert res.positioner_travel_nm == pytest.approx(250.0 * res.coarse_steps + 26.0 * res.fine_steps)
    assert res.loop_fraction == pytest.approx(0.7, abs=0.01)
    assert rig.plant.amplitude_nm() / 24.0 == pytest.approx(0.7, abs=0.01)
    # Contact bound from the closest approach of every probe (ground truth).
    model = cfg.model

    def dmt_force_nn(min_gap_nm):
        indent = max(model.a0_nm - min_gap_nm, 0.0)
        return 4.0 / 3.0 * model.effective_modulus_gpa * math.sqrt(model.tip_radius_nm) * indent**1.5

    assert gaps
    peak = max(dmt_force_nn(g) for g in gaps)
    steady = dmt_force_nn(rig.plant.orbit()["min_gap_nm"])
    assert peak < 50.0
    assert peak <= 1.1 * steady
    assert proc.zloop is not None and proc.zloop.ticks > 100
    run = open_run(res.run_path)
    assert run.results["approach"]["engaged"] is True
    assert "coarse" in set(run.tables["trace"]["kind"]) and "fine" in set(run.tables["trace"]["kind"])


def test_approach_retracts_on_amplitude_collapse(tmp_path):
    # The sample rushes at the tip (5 um/s): the amplitude collapses between probes.
    rig = build_sim_rig(config=VirtualAFMConfig(initial_gap_nm=400.0, drift_nm_per_s=5000.0))
    path = tmp_path / "collapse.h5"
    with pytest.raises(AmplitudeCollapse, match="retracted"):
        Approach(ApproachParams(freq_hz=294.9e3, drive_v=0.025)).run(rig, run_path=path)
    assert rig.daq.output_v("ao0") == pytest.approx(-4.4, abs=0.01)  # Z fully retracted
    assert not rig.generator.is_running()
    run = open_run(path)
    assert run.complete and run.results["procedure"]["status"] == "failed"
    assert "AmplitudeCollapse" in run.results["procedure"]["message"]


def test_approach_needs_a_positioner():
    rig = build_sim_rig()
    rig.positioner = None
    with pytest.raises(InputError, match="positioner"):
        Approach().run(rig)


def test_procedures_are_deterministic_for_a_seed():
    def tune_once():
        rig = build_sim_rig(config=demo_config(seed=11))
        return Tune(TuneParams(coarse_points=7, fine_points=7)).run(rig).summary()

    a, b = tune_once(), tune_once()
    for key in ("f0_hz", "q", "drive_v", "free_amplitude_v"):
        assert a[key] == b[key]


def test_tune_moves_the_span_when_the_peak_is_outside_it():
    rig = build_sim_rig(config=VirtualAFMConfig(resonance_hz=301.2e3))
    res = Tune(TuneParams(nominal_hz=285e3, span_hz=20e3, coarse_points=9, fine_points=9)).run(rig)
    assert res.completed and res.span_moves == 1
    assert abs(res.f0_hz - 301.2e3) < 0.01 * 301.2e3 / 100.0


def test_tune_gives_up_with_a_clear_message_when_no_peak_is_found():
    rig = build_sim_rig(config=VirtualAFMConfig(resonance_hz=400e3))
    with pytest.raises(InputError, match="span that holds the resonance"):
        Tune(TuneParams(nominal_hz=285e3, span_hz=10e3, coarse_points=5, fine_points=5, max_span_moves=1)).run(rig)
    assert not rig.generator.is_running()


def test_every_result_summary_leaves_out_exactly_its_measured_arrays():
    """One summary rule (ProcedureResult.ARRAY_FIELDS): scalars stay, arrays go to the
    run file only."""
    from dataclasses import fields

    from afm_lab.experiments.approach import ApproachResult
    from afm_lab.experiments.calibrate import CalibrateResult
    from afm_lab.experiments.series import SeriesResult
    from afm_lab.experiments.tune import TuneResult

    for cls in (ApproachResult, CalibrateResult, TuneResult, SeriesResult):
        result = cls()
        summary = result.summary()
        names = {f.name for f in fields(cls)}
        assert cls.ARRAY_FIELDS and set(cls.ARRAY_FIELDS) <= names
        assert set(summary) == names - set(cls.ARRAY_FIELDS)
