"""Frequency response on the virtual AFM against the physics core's sweep (issue 7).

Same parameters on both sides: the plant's cantilever model with its free amplitude set
to the drive's (24 nm), the plant's true gap (ground truth) as xs, beta = f / f0, and the
plant integrating with the core's 200 steps per period (at the plant's default 80 steps
the drop comes out 1-6 kHz early; that is the plant's accuracy, reported to the sim
area). Imperfections off, so the held distance does not drift.

Tolerances, stated: first-harmonic amplitude within 0.005 A0 at every point away from
the drop itself, and the same drop frequency within one frequency step (2 kHz).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.experiments.approach import Approach, ApproachParams
from afm_lab.experiments.freqresp import FreqResp, FreqRespParams, drop_index, jump_index
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.runfile import open_run
from afm_lab.sim.physics.steady import IntegrationSettings
from afm_lab.sim.physics.studies import amplitude_sweep
from afm_lab.sim.plant.config import VirtualAFMConfig

STEP_HZ = 2000.0


@pytest.fixture(scope="module")
def engaged():
    steps = IntegrationSettings().steps_per_period
    cfg = VirtualAFMConfig(initial_gap_nm=300.0, max_step_norm=2.0 * math.pi / steps)
    rig = build_sim_rig(config=cfg)
    appr = Approach(ApproachParams(freq_hz=294.9e3, drive_v=0.025, setpoint_fraction=0.8)).run(rig)
    assert appr.completed
    return rig, appr


def test_drop_and_jump_criteria():
    assert drop_index([0.8, 0.85, 0.9, 0.03, 0.02]) == 3
    assert drop_index([0.5, 0.4, 0.35]) is None
    assert jump_index([0.02, 0.03, 0.9, 0.8]) == 2


def test_frequency_response_matches_physics_core(engaged, tmp_path):
    rig, appr = engaged
    params = FreqRespParams(start_hz=292e3, stop_hz=362e3, step_hz=STEP_HZ, B_values=(0.0, 2.0),
                            setpoint_fractions=(0.8,), reference_hz=294.9e3, free_amplitude_v=appr.free_amplitude_v,
                            acquire_cycles=100)
    res = FreqResp(params).run(rig, zloop=appr.zloop, run_path=tmp_path / "fr.h5")
    assert res.completed
    cfg = rig.plant.config
    a_free_nm = appr.free_amplitude_v * cfg.photodiode_nm_per_v
    assert a_free_nm == pytest.approx(24.0, rel=5e-3)  # the plant interpolates the drive linearly: -0.3 %
    model = cfg.model.with_(free_amplitude_nm=a_free_nm)
    for curve in res.curves:
        assert all(curve.converged)
        # Burst switching: one restart (from rest) per sweep, every other change a switch.
        f = np.array(curve.freq_hz)
        meas = np.array(curve.amplitude_v) / appr.free_amplitude_v
        core = amplitude_sweep(model, f / cfg.resonance_hz, curve.gap_nm_true / a_free_nm, B=curve.B)
        assert curve.drop_freq_hz is not None and core.drop_beta is not None
        assert abs(curve.drop_freq_hz - core.drop_beta * cfg.resonance_hz) <= STEP_HZ * 1.001
        away = np.abs(f - curve.drop_freq_hz) > 1.5 * STEP_HZ
        np.testing.assert_allclose(meas[away], core.amplitude_h1[away], atol=5e-3)
    # The bi-harmonic drive keeps the high-amplitude state to a higher frequency (Fig. 4.11).
    assert res.curves[1].drop_freq_hz > res.curves[0].drop_freq_hz
    assert res.curves[0].gap_nm_true == pytest.approx(19.2, abs=0.3)
    run = open_run(res.run_path)
    assert run.complete
    assert run.tables["curve1"]["amplitude_v"] == pytest.approx(res.curves[1].amplitude_v)
    assert run.results["curve0"]["drop_freq_hz"] == res.curves[0].drop_freq_hz


def test_frequency_response_up_down_at_held_z_finds_jump(engaged):
    rig, appr = engaged
    params = FreqRespParams(start_hz=292.5e3, stop_hz=342.5e3, step_hz=2500.0, direction="up-down",
                            B_values=(0.0,), setpoint_fractions=None, acquire_cycles=60)
    proc = FreqResp(params)
    res = proc.run(rig, zloop=appr.zloop)
    assert res.completed
    c = res.curves[0]
    up_f, up_a = c.legs("up")
    down_f, down_a = c.legs("down")
    assert up_f[0] == 292.5e3 and down_f[-1] == 292.5e3 and down_f.size == up_f.size - 1
    # Reverse sweep: on the low branch down to near resonance, then the jump back up; the
    # physics core's up-then-down sweep from rest ("both") gives the same frequencies.
    cfg = rig.plant.config
    a_free_nm = appr.free_amplitude_v * cfg.photodiode_nm_per_v
    model = cfg.model.with_(free_amplitude_nm=a_free_nm)
    core = amplitude_sweep(model, up_f / cfg.resonance_hz, c.gap_nm_true / a_free_nm, direction="both")
    assert c.drop_freq_hz is not None and c.jump_freq_hz is not None
    assert c.jump_freq_hz < c.drop_freq_hz
    assert abs(c.drop_freq_hz - core.drop_beta * cfg.resonance_hz) <= 2500.0
    assert abs(c.jump_freq_hz - core.jump_beta * cfg.resonance_hz) <= 2500.0
    # One start from rest; every later frequency change was a phase-continuous burst switch.
    assert proc.drive.restarts == 1
    assert proc.drive.switches == len(c.freq_hz) - 1


def test_distance_is_set_at_the_reference_frequency_whatever_the_sweep_step(engaged):
    rig, appr = engaged
    # 4 kHz records cannot play 294.9 kHz (they would give 296 kHz, 20 % less free
    # amplitude): the distance must still be set at the reference frequency itself.
    params = FreqRespParams(start_hz=300e3, stop_hz=320e3, step_hz=4000.0, B_values=(0.0,),
                            setpoint_fractions=(0.7,), reference_hz=294.9e3,
                            free_amplitude_v=appr.free_amplitude_v, acquire_cycles=60)
    proc = FreqResp(params)
    res = proc.run(rig, zloop=appr.zloop)
    assert res.completed
    assert proc.ref_drive.current.freq_hz == pytest.approx(294.9e3)
    a_free_nm = appr.free_amplitude_v * rig.plant.config.photodiode_nm_per_v
    assert rig.plant.amplitude_nm() / a_free_nm == pytest.approx(0.7, abs=0.01)
