"""Drive switching in procedures follows the generator's capabilities, never its backend
type: burst switching with phase-continuous scripts, restart-and-settle otherwise."""

from __future__ import annotations

import pytest

from afm_lab.errors import InputError, LimitExceeded
from afm_lab.experiments.drive_control import WAVEFORM_NAMES, DriveControl
from afm_lab.experiments.tune import Tune, TuneParams
from afm_lab.instruments.base import GeneratorCapabilities
from afm_lab.instruments.rig import build_sim_rig


def test_phase_continuous_generator_switches_at_the_record_end():
    rig = build_sim_rig()
    drive = DriveControl(rig)
    first = drive.set(294.9e3, 0.025)
    assert drive.restarts == 1 and rig.generator.playing() == WAVEFORM_NAMES[0]
    t0 = rig.clock.now()
    second = drive.set(295.9e3, 0.025)
    assert drive.switches == 1 and drive.restarts == 1
    assert rig.generator.playing() == WAVEFORM_NAMES[1]
    # The switch waited for the end of the playing record, no longer than one record.
    assert 0 < rig.clock.now() - t0 <= first.record_s * 1.2
    assert second.freq_hz == pytest.approx(295.9e3)


def test_a_larger_peak_than_the_gain_restarts_unless_headroom_was_reserved():
    rig = build_sim_rig()
    drive = DriveControl(rig)
    drive.set(294.9e3, 0.025)
    drive.set(294.9e3, 0.025, B=10.0)  # peak ~11x the gain: must reconfigure
    assert drive.restarts == 2 and drive.switches == 0
    roomy = DriveControl(build_sim_rig(), gain_headroom=12.0)
    roomy.set(294.9e3, 0.025)
    roomy.set(294.9e3, 0.025, B=10.0)
    assert roomy.restarts == 1 and roomy.switches == 1


def test_generator_without_phase_continuous_switching_restarts_and_tune_still_works():
    rig = build_sim_rig()
    rig.generator.capabilities = GeneratorCapabilities(phase_continuous_switching=False,
                                                       notes="benchtop-like test double")
    drive = DriveControl(rig)
    drive.set(294.9e3, 0.025)
    drive.set(295.9e3, 0.025)
    assert drive.restarts == 2 and drive.switches == 0
    proc = Tune(TuneParams(coarse_points=9, fine_points=9))
    res = proc.run(rig)
    assert res.completed and proc.drive.switches == 0
    assert abs(res.f0_hz - 294.9e3) < 0.01 * 294.9e3 / 100
    assert res.q == pytest.approx(100.0, rel=0.02)


def test_drive_refuses_a_peak_above_the_output_limit_before_touching_the_generator():
    rig = build_sim_rig()
    with pytest.raises(LimitExceeded, match=r"^B=10\.0 is out of range: -4 <= B <= 4 for A = 2 V"):
        DriveControl(rig).set(294.9e3, 2.0, B=10.0)
    with pytest.raises(LimitExceeded, match="peak_v"):
        DriveControl(rig).set(294.9e3, 12.0, B=0.0)
    assert not rig.generator.is_running()


def test_start_queue_switch_public_api_with_phase_continuous_switching():
    rig = build_sim_rig()
    drive = DriveControl(rig)
    assert drive.playing is None and drive.queued is None and drive.playing_slot is None
    first, second = drive.design(294.9e3, 0.025), drive.design(295.9e3, 0.0125)
    assert drive.start(first) == WAVEFORM_NAMES[0]
    assert drive.playing is first and drive.playing_slot == WAVEFORM_NAMES[0] and drive.restarts == 1
    assert drive.can_switch_continuously(second)
    slot = drive.queue(second)
    assert slot == WAVEFORM_NAMES[1] and drive.queued is second and drive.queued_slot == slot
    assert not drive.switch_restarts
    rig.clock.sleep(5 * first.record_s)  # queued only: nothing changes however long we wait
    assert rig.generator.playing() == WAVEFORM_NAMES[0] and drive.playing is first
    t0 = rig.clock.now()
    assert drive.switch() is second
    assert 0 < rig.clock.now() - t0 <= first.record_s * 1.2  # at the end of the record playing
    assert rig.generator.playing() == slot and drive.playing is second and drive.queued is None
    assert drive.switches == 1 and drive.restarts == 1
    # the next queue goes into the slot that is now idle (the first one)
    third = drive.design(294.9e3, 0.02)
    assert drive.queue(third) == WAVEFORM_NAMES[0]
    drive.stop()
    assert drive.playing is None and drive.queued is None and not rig.generator.is_running()


def test_switch_without_waiting_is_followed_by_the_playing_readout():
    rig = build_sim_rig()
    drive = DriveControl(rig)
    first = drive.design(294.9e3, 0.025)
    drive.start(first)
    second = drive.design(295.9e3, 0.025)
    drive.queue(second)
    assert drive.switch(wait=False) is second
    assert drive.playing is first and drive.queued is second  # the record boundary is still ahead
    rig.clock.sleep(1.5 * first.record_s)
    assert drive.playing is second and drive.queued is None and drive.playing_slot == WAVEFORM_NAMES[1]


def test_queue_without_phase_continuous_switching_waits_and_switch_restarts():
    rig = build_sim_rig()
    rig.generator.capabilities = GeneratorCapabilities(phase_continuous_switching=False,
                                                       notes="benchtop-like test double")
    drive = DriveControl(rig)
    first, second = drive.design(294.9e3, 0.025), drive.design(295.9e3, 0.025)
    drive.start(first)
    assert not drive.can_switch_continuously(second)
    assert drive.queue(second) is None  # nothing written: the switch will restart
    assert drive.switch_restarts and drive.queued is second and drive.queued_slot is None
    assert drive.playing is first and drive.restarts == 1
    assert drive.switch() is second
    assert drive.restarts == 2 and drive.switches == 0 and drive.playing is second and drive.queued is None


def test_queue_needing_more_gain_switches_by_restart():
    rig = build_sim_rig()
    drive = DriveControl(rig)
    drive.start(drive.design(294.9e3, 0.025))
    bigger = drive.design(294.9e3, 0.025, B=10.0)
    assert drive.queue(bigger) is None and drive.switch_restarts
    drive.switch()
    assert drive.restarts == 2 and drive.playing is bigger
    assert float(rig.generator.gain_v()) >= bigger.peak_v


def test_public_api_refuses_misuse_before_touching_the_generator():
    rig = build_sim_rig()
    drive = DriveControl(rig)
    wf = drive.design(294.9e3, 0.025)
    with pytest.raises(InputError, match="queue"):
        drive.queue(wf)  # drive off: nothing to queue behind
    with pytest.raises(InputError, match="switch"):
        drive.switch()  # nothing queued
    other = DriveControl(rig, sample_rate_hz=drive.sample_rate_hz / 2).design(294.9e3, 0.025)
    with pytest.raises(InputError, match="sample_rate_hz"):
        drive.start(other)
    assert not rig.generator.is_running() and drive.restarts == 0


def test_tune_over_visa_against_serve_sim_finds_the_resonance():
    """Any backend: the benchtop AWG and scope over real pyvisa + pyvisa-py (SCPI server of
    the virtual AFM on 127.0.0.1, wall clock); switching by restart."""
    from afm_lab.config.settings import InstrumentSettings, RigSettings
    from afm_lab.instruments.rig import build_rig
    from afm_lab.sim.emulators.server import SimInstrumentServers

    srv = SimInstrumentServers(awg_port=0, scope_port=0).start()
    try:
        res = srv.resources
        settings = RigSettings(InstrumentSettings("visa", res["generator"], {"visa_library": "@py"}),
                               InstrumentSettings("visa", res["digitizer"], {"visa_library": "@py"}),
                               InstrumentSettings("sim"), clock="wall")
        rig = build_rig(settings)
        try:
            assert not rig.generator.capabilities.phase_continuous_switching
            proc = Tune(TuneParams(coarse_points=9, fine_points=9))
            out = proc.run(rig)
            assert out.completed and proc.drive.switches == 0 and proc.drive.restarts >= 18
            assert abs(out.f0_hz - 294.9e3) < 0.01 * 294.9e3 / 100
            assert out.q == pytest.approx(100.0, rel=0.02)
            assert out.free_amplitude_nm == pytest.approx(24.0, rel=0.01)
        finally:
            rig.close()
    finally:
        srv.stop()
