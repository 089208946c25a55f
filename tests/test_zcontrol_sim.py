"""The Z loop against the virtual AFM (virtual clock): drift for 10 simulated minutes,
open-loop drift-away, the operator step, saturation and recovery with anti-windup.

Every run, the 10-minute one (20 000 ticks) included, uses ``FAST_PLANT_NUMERICS`` (one
tail period, 1e-4 settle tolerance, a fraction of the cost), which
``test_fast_numerics_give_the_same_error_trace`` checks against the default numerics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.cli.zloop_cmds import SIM_SETPOINT_RATIO, build_zloop_sim_rig
from afm_lab.config.limits import LAB
from afm_lab.zcontrol import ZController, ZLoop, default_pi_gains, z_nm_per_daq_v
from afm_lab.zcontrol.summary import error_around_step

DRIFT = max(LAB.drift_nm_per_s_range)  # 0.2 nm/s, the thesis's worst case (section 2.4)
#: Photodiode RMS volts per nm of amplitude.
V_PER_NM = 1.0 / LAB.photodiode_nm_per_v / math.sqrt(2.0)
CYCLES_PER_TICK = LAB.zloop_period_s * LAB.resonance_hz


def test_engaged_rig_reads_zero_error_at_the_setpoint():
    rig = build_zloop_sim_rig()
    plant = rig.plant
    assert rig.daq.read(rig.error_channel) == pytest.approx(0.0, abs=1e-6)
    assert plant.amplitude_nm() == pytest.approx(SIM_SETPOINT_RATIO * 24.0, rel=5e-3)


def test_loop_holds_the_amplitude_for_ten_minutes_of_drift():
    # FAST_PLANT_NUMERICS (the default numerics' error trace, see
    # test_fast_numerics_give_the_same_error_trace) at about a third of the cost: the
    # bounds below are the loop's, and it meets them on these numerics too.
    rig = build_zloop_sim_rig(drift_nm_per_s=DRIFT, fast_numerics=True)
    loop = ZLoop(rig)
    rep = loop.run_for(600.0)
    h = loop.history()
    assert rep.ticks == 20_000 and rep.overruns == 0 and rep.fault is None
    # A type-1 loop follows a ramp with a constant error: the integrator must supply
    # Z at the drift rate, nm_per_v * ki * e = drift.
    _, ki = default_pi_gains()
    e_ss = DRIFT / (z_nm_per_daq_v() * ki)
    assert h["error_v"][-1] == pytest.approx(-e_ss, rel=0.03)
    # The bound reached: |error| <= 0.0135 V over the whole run (the start transient
    # overshoots e_ss = 0.0121 V by 10 %; measured 0.01328 V), i.e. the RMS amplitude
    # stays within 0.29 nm of the setpoint while 120 nm drift by.
    bound_v = 0.0135
    assert np.max(np.abs(h["error_v"])) <= bound_v
    assert bound_v / V_PER_NM < 0.29
    # After the first 30 s it sits at -e_ss: every tick within 1 %.
    steady = h["error_v"][h["t_s"] > 30.0]
    assert np.all(np.abs(steady + e_ss) < 0.01 * e_ss)
    assert rep.z_travel_nm == pytest.approx(DRIFT * 600.0, rel=0.01)  # the loop took up the drift
    assert rig.plant.amplitude_nm() == pytest.approx(SIM_SETPOINT_RATIO * 24.0, abs=0.3)


def test_without_the_loop_the_amplitude_drifts_away():
    rig = build_zloop_sim_rig(drift_nm_per_s=DRIFT)
    loop = ZLoop(rig)
    loop.hold()
    loop.run_for(30.0)
    # Open loop: amplitude falls with the gap (sensitivity ~1 in tapping).
    assert loop.history()["error_v"][-1] == pytest.approx(-DRIFT * 30.0 * V_PER_NM, rel=0.05)
    loop.run_for(50.0)
    # After 80 s (16 nm of drift onto an 18 nm amplitude) the oscillation is nearly gone:
    # the error is 50x the closed loop's bound.
    err = loop.history()["error_v"][-1]
    assert err == pytest.approx(-DRIFT * 80.0 * V_PER_NM, rel=0.05)
    assert err < -50 * 0.014
    assert np.all(loop.history()["output_v"] == 0.0)


def test_fast_numerics_give_the_same_error_trace():
    traces = []
    for fast in (True, False):
        rig = build_zloop_sim_rig(drift_nm_per_s=DRIFT, fast_numerics=fast)
        loop = ZLoop(rig)
        loop.run_for(3.0)
        traces.append(loop.history()["error_v"])
    # 3e-4 V is 6 pm of amplitude; the error itself reaches 0.012 V.
    np.testing.assert_allclose(traces[0], traces[1], atol=3e-4)
    assert np.abs(traces[1][-1]) > 20 * 3e-4


def test_step_changes_the_gap_cleanly_then_the_integrator_removes_it():
    rig = build_zloop_sim_rig()
    plant = rig.plant
    kp, ki = default_pi_gains()
    # The thesis lowers the integral gain for the step experiments (section 4.3.1).
    loop = ZLoop(rig, ZController.from_pi(0.0, ki / 10))
    loop.run_for(5.0)
    gap0, amp0 = plant.gap_nm(), plant.amplitude_nm()
    at_s = rig.clock.now()
    loop.step_nm(0.75)  # sample 0.75 nm towards the tip
    loop.run_ticks(1)
    assert plant.gap_nm() - gap0 == pytest.approx(-0.75, abs=1e-3)
    loop.run_for(0.3)
    # Amplitude change: tapping sensitivity ~1 nm per nm (B = 0), seen on the error.
    assert plant.amplitude_nm() - amp0 == pytest.approx(-0.75, abs=0.02)
    around = error_around_step(loop.history(), at_s)
    assert around["error_change_v"] / V_PER_NM == pytest.approx(-0.75, abs=0.02)
    loop.run_for(60.0)
    h = loop.history()
    after = h["t_s"] >= at_s
    z_nm = h["output_v"][after] * z_nm_per_daq_v()
    removed = (z_nm[0] - z_nm) / 0.75
    # Clean: the step stays in (less than 1 % removed) for far more than 1000 cycles.
    ticks_clean = int(np.argmax(np.abs(removed) > 0.01))
    assert ticks_clean * CYCLES_PER_TICK > 100_000  # ~27 ticks = 0.8 s = 240 000 cycles
    assert np.all(np.diff(removed) >= -1e-4)  # removed monotonically, no overshoot
    # Then the integrator takes it out: the gap is back where it was.
    assert removed[-1] > 0.98
    assert plant.gap_nm() == pytest.approx(gap0, abs=0.02)


def test_default_loop_keeps_one_full_period_of_the_step():
    rig = build_zloop_sim_rig()
    loop = ZLoop(rig)
    loop.run_for(2.0)
    loop.step_nm(0.75)
    loop.run_ticks(2)
    out = loop.history()["output_v"]
    step_v = 0.75 / z_nm_per_daq_v()
    # The Z command is constant for the whole period after the step (8800 cycles).
    assert out[-2] - out[-3] == pytest.approx(step_v, rel=1e-3)
    assert CYCLES_PER_TICK > 1000


def _saturate_and_recover(anti_windup: bool) -> dict:
    rig = build_zloop_sim_rig()
    kp, ki = default_pi_gains()
    lim = 0.05  # +/-20 nm of Z, so a 50 nm coarse move saturates it
    loop = ZLoop(rig, ZController.from_pi(kp, ki, output_limits_v=(-lim, lim), anti_windup=anti_windup))
    loop.run_for(2.0)
    rig.positioner.move_nm(-50.0)  # sample 50 nm away: free oscillation, Z runs to +lim
    loop.run_for(30.0)
    t_back = rig.clock.now()
    rig.positioner.move_nm(50.0)  # back: now 20 nm too close, the loop must retract
    loop.run_for(40.0)
    h = loop.history()
    pinned = h["saturated"][(h["t_s"] > 10.0) & (h["t_s"] < t_back)]
    after = h["t_s"] >= t_back
    t = h["t_s"][after] - t_back
    leave_s = float(t[np.argmax(h["output_v"][after] < lim - 1e-12)])
    bad = np.nonzero(np.abs(h["error_v"][after]) > 0.02)[0]
    settle_s = float(t[bad[-1] + 1])
    return {"pinned": pinned, "leave_s": leave_s, "settle_s": settle_s, "final_error_v": h["error_v"][-1],
            "max_output_v": float(np.max(np.abs(h["output_v"])))}


def test_saturation_and_recovery_with_anti_windup():
    aw = _saturate_and_recover(True)
    plain = _saturate_and_recover(False)
    for res in (aw, plain):
        assert np.all(res["pinned"])  # saturated while the sample was out of reach
        assert res["max_output_v"] <= 0.05
        assert abs(res["final_error_v"]) < 1e-3  # both get back eventually
    # Anti-windup leaves the limit as soon as the error turns; the wound-up integrator
    # keeps it pinned for seconds and settles much later.
    assert aw["leave_s"] < 0.5
    assert plain["leave_s"] > 5.0
    assert aw["settle_s"] < plain["settle_s"] - 5.0
