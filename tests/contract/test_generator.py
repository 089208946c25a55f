"""``WaveformGenerator``: limits refused before anything is sent, read-back of what was
applied (``configure``, ``write_waveform(info=)`` + ``initiate`` -> ``playback``),
``initiate(None)``, ``abort``."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.errors import LimitExceeded
from afm_lab.instruments import selfcheck
from afm_lab.instruments.base import Playback, WaveformGenerator

GAIN_V = 0.25
INFO_A = {"freq_hz": 295e3, "drive_v": 0.1, "B": 0.0}
INFO_B = {"freq_hz": 296e3, "drive_v": 0.1, "B": 0.5, "harmonics": [1, 2]}
BURST = """script burst
  repeat forever
    repeat until scriptTrigger0
      generate wfa
    end repeat
    repeat until scriptTrigger0
      generate wfb
    end repeat
  end repeat
end script
"""


def _rate_hz(g) -> float:
    return min(1e7, float(g.max_sample_rate_hz()))


def _samples(g, amp: float = 0.5) -> np.ndarray:
    n = selfcheck.probe_samples(g)
    return amp * np.sin(2 * np.pi * np.arange(n) / n)


def _loaded(g):
    g.configure(_rate_hz(g), GAIN_V)
    g.write_waveform("wfa", _samples(g), info=INFO_A)
    g.write_waveform("wfb", _samples(g, 0.25), info=INFO_B)
    g.write_script(BURST)
    return g


def _state(g):
    return g.sample_rate_hz(), g.gain_v(), sorted(g.waveform_names()), g.is_running()


def test_the_generator_implements_the_protocol_and_answers_its_limits(bench):
    assert isinstance(bench.rig.generator, WaveformGenerator)
    check = selfcheck.check_generator_limits(bench.rig)
    assert check.ok, check.detail


def test_configure_reads_back_what_was_applied(bench):
    g = bench.rig.generator
    g.configure(_rate_hz(g), GAIN_V)
    assert g.sample_rate_hz() == pytest.approx(_rate_hz(g), rel=1e-9)
    assert g.gain_v() == pytest.approx(GAIN_V, rel=1e-9)


def test_a_gain_or_rate_beyond_the_limits_is_refused_before_anything_is_sent(bench):
    g = bench.rig.generator
    g.configure(_rate_hz(g), GAIN_V)
    g.write_waveform("wfa", _samples(g), info=INFO_A)
    before, sent = _state(g), bench.sent()
    for fs, gain in ((_rate_hz(g), 2.0 * g.output_limit_v()), (_rate_hz(g), 0.0), (_rate_hz(g), float("nan")),
                     (2.0 * g.max_sample_rate_hz(), GAIN_V), (0.0, GAIN_V)):
        with pytest.raises(LimitExceeded):
            g.configure(fs, gain)
    assert bench.sent() == sent  # before _state: reading the state back is traffic too
    assert _state(g) == before
    assert selfcheck.check_generator_gain_limit(bench.rig).ok


def test_a_bad_waveform_is_refused_before_anything_is_sent(bench):
    g = bench.rig.generator
    g.configure(_rate_hz(g), GAIN_V)
    good = _samples(g)
    g.write_waveform("wfa", good, info=INFO_A)
    before, sent = _state(g), bench.sent()
    too_big = good.copy()
    too_big[3] = 1.5
    bad = [too_big, np.full(good.shape, np.nan), good[: max(int(g.min_waveform_samples()) - 1, 0)]]
    if g.waveform_quantum_samples() > 1:
        bad.append(good[:-1])
    for samples in bad:
        with pytest.raises(LimitExceeded):
            g.write_waveform("wfb", samples)
    assert bench.sent() == sent  # before _state: reading the state back is traffic too
    assert _state(g) == before


def test_playback_reports_what_was_written_and_started(bench):
    g = _loaded(bench.rig.generator)
    g.initiate("burst")
    pb = g.playback()
    assert isinstance(pb, Playback)
    assert pb.running and pb.script == "burst"
    assert (pb.playing, pb.playing_info) == ("wfa", INFO_A)
    assert (pb.queued, pb.queued_info) == ("wfb", INFO_B)
    assert pb.sample_rate_hz == pytest.approx(_rate_hz(g), rel=1e-9)
    assert pb.gain_v == pytest.approx(GAIN_V, rel=1e-9)
    assert g.playing() == "wfa"


def test_a_script_trigger_switches_what_playback_reports(bench):
    g = _loaded(bench.rig.generator)
    g.initiate("burst")
    g.send_script_trigger(0)
    # a trigger takes effect at the end of the current record (at once on a benchtop AWG)
    record_s = selfcheck.probe_samples(g) / _rate_hz(g)
    bench.rig.clock.sleep(3 * record_s)
    pb = g.playback()
    assert (pb.playing, pb.playing_info) == ("wfb", INFO_B)


def test_initiate_none_starts_the_script_written_last(bench):
    g = bench.rig.generator
    g.configure(_rate_hz(g), GAIN_V)
    g.write_waveform("wfa", _samples(g), info=INFO_A)
    g.write_waveform("wfb", _samples(g, 0.25), info=INFO_B)
    g.write_script(selfcheck.probe_script("wfa").replace("script wfa", "script first"))
    g.write_script(selfcheck.probe_script("wfb").replace("script wfb", "script second"))
    g.initiate(None)
    pb = g.playback()
    assert pb.running and pb.script == "second"
    assert (pb.playing, pb.playing_info) == ("wfb", INFO_B)


def test_initiate_none_without_a_script_is_refused(bench):
    g = bench.rig.generator
    g.configure(_rate_hz(g), GAIN_V)
    g.write_waveform("wfa", _samples(g), info=INFO_A)
    with pytest.raises(LimitExceeded):
        g.initiate(None)
    assert not g.is_running() and not g.playback().running


def test_initiate_none_refuses_a_script_whose_waveform_was_deleted(bench):
    g = bench.rig.generator
    g.configure(_rate_hz(g), GAIN_V)
    g.write_waveform("wfa", _samples(g), info=INFO_A)
    g.write_script(selfcheck.probe_script("wfa"))
    g.delete_waveform("wfa")
    with pytest.raises(LimitExceeded):
        g.initiate(None)
    assert not g.is_running()


def test_initiate_while_running_is_refused_and_leaves_it_running(bench):
    g = _loaded(bench.rig.generator)
    g.initiate(None)
    with pytest.raises(LimitExceeded):
        g.initiate(None)
    assert g.is_running() and g.playback().playing == "wfa"


def test_abort_is_harmless_when_stopped_and_stops_a_running_generator(bench):
    g = bench.rig.generator
    g.abort()
    g.abort()
    assert not g.is_running()
    _loaded(g).initiate(None)
    g.abort()
    pb = g.playback()
    assert not g.is_running() and not pb.running and pb.playing is None
    g.abort()


def test_the_playing_waveform_cannot_be_overwritten_or_configured_away(bench):
    g = _loaded(bench.rig.generator)
    g.initiate(None)
    before, sent = _state(g), bench.sent()
    with pytest.raises(LimitExceeded):
        g.write_waveform("wfa", _samples(g, 0.1))
    with pytest.raises(LimitExceeded):
        g.configure(_rate_hz(g), 2 * GAIN_V)
    assert bench.sent() == sent  # before _state: reading the state back is traffic too
    assert _state(g) == before


def test_deleting_a_waveform_drops_what_its_writer_declared(bench):
    g = bench.rig.generator
    g.configure(_rate_hz(g), GAIN_V)
    g.write_waveform("wfa", _samples(g), info=INFO_A)
    g.delete_waveform("wfa")
    assert "wfa" not in g.waveform_names()
    g.write_waveform("wfa", _samples(g))
    g.write_script(selfcheck.probe_script("wfa"))
    g.initiate(None)
    assert g.playback().playing_info == {}


def test_the_generator_probe_of_rig_check_passes(bench):
    check = selfcheck.check_generator_playback(bench.rig)
    assert check.ok, check.detail
    assert selfcheck.PROBE_NAME not in bench.rig.generator.waveform_names()
