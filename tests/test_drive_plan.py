"""Frequency sweep plans and burst-switching scripts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.config.limits import LAB, SCOPE_5122
from afm_lab.drive import burst_script, plan_sweep
from afm_lab.errors import InputError, LimitExceeded
from afm_lab.fgen_script import Generate, Repeat, parse_script, waveform_names


def test_up_down_plan_points_are_quantized_and_ordered():
    plan = plan_sweep(290_000, 300_000, 100, "up-down", sample_rate_hz=100e6, n_samples=1_000_000, Q=100)
    freqs = plan.freqs_hz
    assert len(plan.points) == 101 + 100  # up, then down without repeating the top
    assert freqs[0] == 290_000 and freqs[100] == 300_000 and freqs[-1] == 290_000
    assert np.all(np.diff(freqs[:101]) > 0) and np.all(np.diff(freqs[100:]) < 0)
    assert [p.leg for p in plan.points[99:102]] == ["up", "up", "down"]
    for p in plan.points:
        assert p.freq_hz == p.cycles * plan.sample_rate_hz / plan.n_samples
        assert p.freq_error_hz == pytest.approx(p.freq_hz - p.requested_hz)
    assert plan.resolution_hz == 100.0 and plan.record_s == 0.01


def test_points_off_grid_carry_their_error():
    plan = plan_sweep(294_930, 295_330, 150, "up", sample_rate_hz=100e6, n_samples=1_000_000)
    assert [p.requested_hz for p in plan.points] == [294_930, 295_080, 295_230]
    assert [p.freq_hz for p in plan.points] == [294_900, 295_100, 295_200]
    assert [round(p.freq_error_hz, 6) for p in plan.points] == [-30, 20, -30]
    down = plan_sweep(294_930, 295_330, 150, "down", sample_rate_hz=100e6, n_samples=1_000_000)
    assert [p.freq_hz for p in down.points] == [295_200, 295_100, 294_900]
    assert {p.leg for p in down.points} == {"down"}


def test_settle_time_is_at_least_8Q_cycles_in_whole_records():
    # 40 000 samples at 100 MS/s = 0.4 ms records of ~118 cycles: 8Q = 800 cycles -> 7 records.
    plan = plan_sweep(294_000, 296_000, 2_500, "up", sample_rate_hz=100e6, n_samples=40_000, Q=100)
    assert plan.settle_cycles == 800
    for p in plan.points:
        assert p.settle_records * p.cycles >= 8 * plan.Q
        assert (p.settle_records - 1) * p.cycles < 8 * plan.Q
        assert p.settle_s == pytest.approx(p.settle_records * plan.record_s)
        assert p.settle_s * p.freq_hz >= 8 * plan.Q
        assert p.acquire_records * p.cycles >= plan.acquire_cycles == LAB.step_window_cycles
        assert p.acquire_samples == math.ceil(plan.acquire_cycles / p.freq_hz * SCOPE_5122.default_sample_rate_hz)
    assert plan.play_s == pytest.approx(sum(p.settle_s + p.acquire_s for p in plan.points))
    # Each point also waits up to one record for the switch and costs its design and write.
    assert plan.total_s == pytest.approx(plan.play_s + len(plan.points) * (plan.record_s + plan.point_overhead_s))
    # Higher Q settles longer.
    slow = plan_sweep(294_000, 296_000, 2_500, "up", sample_rate_hz=100e6, n_samples=40_000, Q=1000)
    assert slow.points[0].settle_records > plan.points[0].settle_records


def test_thesis_settling_numbers():
    # Eq. 15: Ts = 8Q in normalized time tau = w0 t, i.e. 8Q/(2 pi) cycles = 0.43 ms for
    # Q = 100 at 294.9 kHz. The thesis also says "800 units ... or 2.7 ms", which is 800
    # *cycles*. The plan uses the conservative 8Q cycles, matching the 2.7 ms.
    f0, q = 294.9e3, 100.0
    assert 8 * q / (2 * math.pi * f0) == pytest.approx(0.43e-3, rel=0.01)
    assert 8 * q / f0 == pytest.approx(2.7e-3, rel=0.01)
    plan = plan_sweep(f0, f0, 100, "up", sample_rate_hz=100e6, n_samples=1_000_000, Q=q)
    assert plan.points[0].settle_s >= 8 * q / f0


def test_plan_as_dict_is_json_ready():
    plan = plan_sweep(290_000, 290_200, 100, "up")
    d = plan.as_dict()
    assert d["n_points"] == 3 and len(d["points"]) == 3
    assert set(d["points"][0]) == {
        "index", "leg", "requested_hz", "freq_hz", "freq_error_hz", "cycles", "settle_records",
        "settle_s", "acquire_records", "acquire_s", "acquire_samples", "switch_s", "overhead_s",
    }
    assert d["n_samples"] == LAB.drive_record_samples


@pytest.mark.parametrize(
    "args, kwargs, field, text",
    [
        ((290e3, 300e3, 100), dict(direction="sideways"), "direction", "up, down, up-down"),
        ((300e3, 290e3, 100), {}, "stop_hz", "direction='down'"),
        ((290e3, 300e3, 0), {}, "step_hz", "> 0"),
        ((-1, 300e3, 100), {}, "start_hz", "> 0"),
        ((290e3, 300e3, 50), {}, "step_hz", "resolution fs/N = 100 Hz"),
        ((290e3, 300e3, 100), dict(n_samples=1_000_002), "n_samples", "multiple of 4"),
        ((290e3, 300e3, 100), dict(n_samples=4_000_000), "n_samples", "largest N that fits: 2097152"),
        ((290e3, 300e3, 100), dict(sample_rate_hz=2e8), "sample_rate_hz", "<= 1e+08"),
        ((20e6, 30e6, 1e6), {}, "freq_hz", "half the sample rate"),
        ((290e3, 300e3, 100), dict(Q=0), "Q", "> 0"),
        ((290e3, 300e3, 100), dict(acquire_cycles=100_000), "acquire_cycles", "4000000 sample record limit"),
        ((290e3, 300e3, 100), dict(digitizer_rate_hz=1e9), "digitizer_rate_hz", "<= 1e+08"),
    ],
)
def test_plan_refusals(args, kwargs, field, text):
    with pytest.raises(InputError) as info:
        plan_sweep(*args, **kwargs)
    assert info.value.field == field
    hardware = {"n_samples", "sample_rate_hz", "step_hz", "freq_hz", "acquire_cycles", "digitizer_rate_hz"}
    assert isinstance(info.value, LimitExceeded) == (field in hardware and "> 0" not in text)
    assert text in str(info.value) and "\n" not in str(info.value)


def test_burst_script_switches_at_triggers_round_the_list():
    text = burst_script(["wfmA", "wfmB"])
    script = parse_script(text)
    assert script.name == "main"
    (outer,) = script.body
    assert outer.forever
    assert [r.until_trigger for r in outer.body] == [0, 0]
    assert [r.body for r in outer.body] == [(Generate("wfmA", 0),), (Generate("wfmB", 0),)]
    assert "repeat until scriptTrigger0" in text and "repeat forever" in text
    three = parse_script(burst_script(["a", "b", "c"], trigger=2, script_name="sweep"))
    assert three.name == "sweep" and waveform_names(three) == {"a", "b", "c"}
    assert {r.until_trigger for r in three.body[0].body} == {2}


def test_burst_script_single_waveform_plays_forever():
    script = parse_script(burst_script(["only"]))
    assert script.body == (Repeat((Generate("only", 0),), 0),)


@pytest.mark.parametrize(
    "names, kwargs, field",
    [
        ([], {}, "waveform_names"),
        (["a", "A"], {}, "waveform_names"),
        (["a", "b"], dict(trigger=4), "trigger"),
        (["a", "b"], dict(trigger=-1), "trigger"),
        (["a", "b"], dict(trigger=True), "trigger"),
        (["a b"], {}, "script"),
        (["9x"], {}, "script"),
        (["a"], dict(script_name="end"), "script"),
    ],
)
def test_burst_script_refusals(names, kwargs, field):
    with pytest.raises(InputError) as info:
        burst_script(names, **kwargs)
    assert info.value.field == field
