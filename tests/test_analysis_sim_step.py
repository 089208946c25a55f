"""End to end on the virtual AFM (other areas' sim rig and drive control): a 1 nm Z step
inside a 25 MS/s record is found automatically and the single-harmonic sensitivity is
about one, as the thesis states (section 5: "approximately one" for tapping mode)."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.analysis.record import analyze_record
from afm_lab.config.limits import LAB, SCOPE_5122, Z_CHAIN
from afm_lab.experiments.drive_control import DriveControl
from afm_lab.instruments.base import Record
from afm_lab.instruments.rig import build_sim_rig


def test_step_in_a_virtual_afm_record():
    rig = build_sim_rig(seed=1)
    DriveControl(rig).set(LAB.resonance_hz, 0.025, 0.0)
    rig.clock.advance(0.005)
    rig.plant.engage(0.9 * rig.plant.free_amplitude_nm)
    fs, n, t_step_s, step_nm = SCOPE_5122.default_sample_rate_hz, 1_000_000, 0.015, 1.0
    dig = rig.digitizer
    dig.configure_vertical(4.0)
    dig.configure_horizontal(fs, n)
    dig.configure_trigger("immediate")
    dig.initiate()
    rig.clock.advance(t_step_s)
    rig.daq.write(rig.z_channel, step_nm / Z_CHAIN.piezo_sensitivity_nm_per_v / Z_CHAIN.hv_amplifier_gain)
    volts = np.concatenate([dig.fetch(o, 250_000, timeout_s=10.0) for o in range(0, n, 250_000)])
    res = analyze_record(Record(volts, fs), freq_hz=LAB.resonance_hz, step_nm=step_nm)
    assert abs(res.step.step.onset_cycle - t_step_s * LAB.resonance_hz) <= 5
    sensitivity_nm_per_nm = res.step.sensitivity * LAB.photodiode_nm_per_v
    assert sensitivity_nm_per_nm == pytest.approx(1.0, abs=0.1)
    assert res.step.change > 0  # sample towards the tip: amplitude falls
