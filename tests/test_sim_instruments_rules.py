"""The shared instrument rules: ``instruments.waveform_rules`` (the same bad waveform is
refused with the same field, value and limit by the simulated 5421 and the NI backend)
and ``instruments.digitizer_rules`` (likewise for the simulated 5122 and NI-SCOPE)."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.limits import AWG_33500B, FGEN_5421, SCOPE_5122
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.instruments.digitizer_rules import check_fetch_window
from afm_lab.instruments.ni_fgen import NiFgen
from afm_lab.instruments.ni_scope import NiScope
from afm_lab.instruments.rig import build_sim_rig
from afm_lab.instruments.waveform_rules import WaveformRules, check_rate_and_gain
from fakes import fake_nifgen, fake_niscope

RULES = WaveformRules.from_limits(FGEN_5421, memory_samples=2000, max_waveforms=2)


def test_rules_come_from_the_limits():
    assert (RULES.quantum_samples, RULES.min_samples) == (FGEN_5421.waveform_quantum_samples,
                                                          FGEN_5421.min_waveform_samples)
    assert WaveformRules.from_limits(AWG_33500B).memory_samples == AWG_33500B.memory_samples


@pytest.mark.parametrize("samples, field, text", [
    (np.full(16, 1.5), "samples_norm", "|x| <= 1"),
    (np.r_[np.zeros(15), np.nan], "samples_norm", "finite"),
    (np.zeros(18), "samples", "multiple of 4"),
    (np.zeros(8), "samples", ">= 16"),
])
def test_sample_rules(samples, field, text):
    with pytest.raises(LimitExceeded) as err:
        RULES.check_samples(samples)
    assert err.value.field == field and text in str(err.value)


def test_samples_must_be_one_dimensional_and_are_copied():
    with pytest.raises(InputError):
        RULES.check_samples(np.zeros((2, 16)))
    src = np.zeros(16)
    out = RULES.check_samples(src)
    assert out.dtype == np.float64 and out is not src


def test_room_count_name_and_playing_rules():
    RULES.check_room("a", 1000, 1000, {"b"})  # exactly fills the memory
    with pytest.raises(LimitExceeded, match="memory: 999 samples free of 2000"):
        RULES.check_room("a", 1000, 1001, {"b"})
    RULES.check_room("A", 16, 0, {"a", "b"})  # rewriting a stored one (case-insensitive)
    with pytest.raises(LimitExceeded) as err:
        RULES.check_room("c", 16, 0, {"a", "b"})
    assert err.value.field == "waveforms"
    with pytest.raises(LimitExceeded, match="identifier"):
        RULES.check_name("not a name")
    with pytest.raises(LimitExceeded, match="being generated"):
        RULES.check_not_playing("a", "A")
    RULES.check_not_playing("a", None)
    exact = WaveformRules(4, 16, 2000, fold_case=False)
    exact.check_not_playing("a", "A")  # NI-FGEN compares names as written


@pytest.mark.parametrize("samples", [np.full(1000, 1.5), np.zeros(1002), np.zeros(12),
                                     np.r_[np.zeros(999), np.inf], np.zeros((2, 500))])
def test_sim_and_ni_generators_refuse_alike(samples):
    sim = build_sim_rig().generator
    ni = NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=VirtualClock())
    errors = []
    for gen in (sim, ni):
        with pytest.raises(InputError) as err:
            gen.write_waveform("A", samples)
        errors.append((type(err.value), err.value.field, str(err.value)))
        assert gen.waveform_names() == []
    ni.close()
    assert errors[0] == errors[1]


# ---------------------------------------------------------------- digitizer rules
def _scopes():
    sim = build_sim_rig().digitizer
    ni = NiScope("PXI1Slot3", driver_module=fake_niscope, clock=VirtualClock())
    return sim, ni


@pytest.mark.parametrize("call, field", [
    (lambda s: s.configure_vertical(3.0, 0.0, "0"), "range_vpp"),
    (lambda s: s.configure_vertical(2.0, 1.5, "0"), "offset_v"),
    (lambda s: s.configure_vertical(2.0, float("nan"), "0"), "offset_v"),
    (lambda s: s.configure_vertical(2.0, 0.0, "7"), "channel"),
    (lambda s: s.configure_horizontal(2e8, 1000), "sample_rate_hz"),
    (lambda s: s.configure_horizontal(0.0, 1000), "sample_rate_hz"),
    (lambda s: s.configure_horizontal(1e6, SCOPE_5122.max_record_samples + 1), "record_samples"),
    (lambda s: s.configure_horizontal(1e6, 10.5), "record_samples"),
    (lambda s: s.configure_trigger("edge"), "mode"),
])
def test_sim_and_ni_digitizers_refuse_alike(call, field):
    messages = []
    for scope in _scopes():
        with pytest.raises(LimitExceeded) as err:
            call(scope)
        assert err.value.field == field
        messages.append(str(err.value))
        scope.close()
    assert messages[0] == messages[1]


def test_fetch_window_rule():
    check_fetch_window(0, 10, 10)
    with pytest.raises(LimitExceeded, match="record length"):
        check_fetch_window(5, 6, 10)
    with pytest.raises(LimitExceeded):
        check_fetch_window(-1, 2, 10)
    with pytest.raises(InputError):
        check_fetch_window(0.5, 2, 10)
    sim, ni = _scopes()
    for scope in (sim, ni):
        scope.configure_horizontal(1e6, 100)
        scope.initiate()
        with pytest.raises(LimitExceeded, match=r"offset \+ num <= 100 \(record length\)"):
            scope.fetch(50, 51)
        scope.close()


@pytest.mark.parametrize("fs, gain, field", [(0.0, 1.0, "sample_rate_hz"), (2e8, 1.0, "sample_rate_hz"),
                                             (float("nan"), 1.0, "sample_rate_hz"), (1e6, 0.0, "gain_v"),
                                             (1e6, 10.5, "gain_v"), (1e6, float("inf"), "gain_v")])
def test_sim_and_ni_generators_check_rate_and_gain_alike(fs, gain, field):
    sim = build_sim_rig().generator
    ni = NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=VirtualClock())
    messages = []
    for gen in (sim, ni):
        with pytest.raises(LimitExceeded) as err:
            gen.configure(fs, gain)
        assert err.value.field == field
        messages.append(str(err.value))
    ni.close()
    assert messages[0] == messages[1]


def test_rate_and_gain_minimums_are_inclusive():
    assert check_rate_and_gain(1.0, 0.001, 10.0, 5.0, min_sample_rate_hz=1.0, min_gain_v=0.001) == (1.0, 0.001)
    with pytest.raises(LimitExceeded, match=r"0.001 <= gain_v <= 5 V \(note\)"):
        check_rate_and_gain(1.0, 0.0009, 10.0, 5.0, min_gain_v=0.001, gain_note=" (note)")
