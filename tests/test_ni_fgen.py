"""NiFgen against the nifgen fake: call sequence, rules checked before the driver, the
host-side playing-waveform bookkeeping, close/NotConnected."""

from __future__ import annotations

import numpy as np
import pytest

from afm_lab.clock import VirtualClock
from afm_lab.config.limits import FGEN_5421
from afm_lab.errors import InstrumentError, LimitExceeded, NotConnected
from afm_lab.fgen_script import ScriptSyntaxError
from afm_lab.instruments.base import WaveformGenerator
from afm_lab.instruments.ni_fgen import NiFgen
from fakes import fake_nifgen

N = 1000  # samples per record (multiple of the quantum)
FS = 100e6
BURST = """script burst
  repeat forever
    repeat until scriptTrigger0
      generate A
    end repeat
    repeat until scriptTrigger0
      generate B
    end repeat
  end repeat
end script
"""


def sine(n=N, amp=0.9):
    return amp * np.sin(2 * np.pi * np.arange(n) / n)


@pytest.fixture
def clock():
    return VirtualClock()


@pytest.fixture
def gen(clock):
    g = NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=clock)
    yield g
    g.close()


def loaded(gen):
    gen.configure(FS, 0.025)
    gen.write_waveform("A", sine())
    gen.write_waveform("B", sine(amp=0.5))
    gen.write_script(BURST)
    return gen


def dev(gen):
    return gen._session._device


def test_open_sets_script_mode_and_software_triggers(gen):
    assert isinstance(gen, WaveformGenerator)
    d = dev(gen)
    assert d.output_mode is fake_nifgen.OutputMode.SCRIPT
    assert all(t is fake_nifgen.ScriptTriggerType.SOFTWARE_EDGE for t in d.trigger_types.values())
    assert gen.capabilities.script_triggers == 4
    assert gen.capabilities.max_waveforms == fake_nifgen.MAX_NUM_WAVEFORMS


def test_memory_and_quantum_come_from_the_card(monkeypatch, clock):
    monkeypatch.setattr(fake_nifgen, "MEMORY_BYTES", 256 * 1024 * 1024)
    g = NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=clock)
    assert g.memory_samples() == 256 * 1024 * 1024 // FGEN_5421.bytes_per_sample
    assert g.waveform_quantum_samples() == FGEN_5421.waveform_quantum_samples
    assert g.min_waveform_samples() == FGEN_5421.min_waveform_samples
    assert g.max_sample_rate_hz() == FGEN_5421.max_sample_rate_hz
    assert g.output_limit_v() == FGEN_5421.output_limit_v
    g.close()


def test_configure_sets_rate_and_gain(gen):
    gen.configure(25e6, 0.5)
    assert dev(gen).arb_sample_rate == 25e6 and dev(gen).arb_gain == 0.5
    assert gen.sample_rate_hz() == 25e6 and gen.gain_v() == 0.5


@pytest.mark.parametrize("fs,gain,field", [(0, 1, "sample_rate_hz"), (2e8, 1, "sample_rate_hz"),
                                           (1e6, 0, "gain_v"), (1e6, 10.5, "gain_v"),
                                           (float("nan"), 1, "sample_rate_hz")])
def test_configure_limits_checked_before_driver(gen, fs, gain, field):
    before = list(dev(gen).log)
    with pytest.raises(LimitExceeded) as err:
        gen.configure(fs, gain)
    assert err.value.field == field
    assert dev(gen).log == before


def test_write_waveform_allocates_then_writes(gen):
    gen.write_waveform("A", sine())
    d = dev(gen)
    assert d.log[-2:] == [f"allocate A {N}", f"write A {N}@0"]
    np.testing.assert_allclose(d.waveforms["A"], sine())
    assert gen.waveform_names() == ["A"]


def test_rewrite_same_size_rewinds_instead_of_appending(gen):
    gen.write_waveform("A", sine())
    gen.write_waveform("A", sine(amp=0.1))
    d = dev(gen)
    assert d.log[-2:] == ["seek A 0", f"write A {N}@0"]
    np.testing.assert_allclose(d.waveforms["A"], sine(amp=0.1))


def test_rewrite_other_size_reallocates_when_idle(gen):
    gen.write_waveform("A", sine())
    gen.write_waveform("A", sine(2 * N))
    assert dev(gen).waveforms["A"].size == 2 * N


@pytest.mark.parametrize("samples,limit_text", [
    (np.full(N, 1.5), "|x| <= 1"),
    (sine(N + 2), "multiple of 4"),
    (sine(8), ">= 16"),
    (np.full(N, np.nan), "finite"),
])
def test_waveform_rules_checked_before_driver(gen, samples, limit_text):
    before = list(dev(gen).log)
    with pytest.raises(LimitExceeded) as err:
        gen.write_waveform("A", samples)
    assert limit_text in str(err.value)
    assert dev(gen).log == before and gen.waveform_names() == []


def test_bad_waveform_name(gen):
    with pytest.raises(LimitExceeded, match="identifier"):
        gen.write_waveform("not a name", sine())


def test_memory_overflow_checked_before_driver(monkeypatch, clock):
    monkeypatch.setattr(fake_nifgen, "MEMORY_BYTES", 4 * N)  # room for 2 records
    g = NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=clock)
    g.write_waveform("A", sine())
    g.write_waveform("B", sine())
    before = list(dev(g).log)
    with pytest.raises(LimitExceeded) as err:
        g.write_waveform("C", sine())
    assert "memory" in str(err.value)
    assert dev(g).log == before
    g.close()


def test_script_must_name_written_waveforms(gen):
    gen.write_waveform("A", sine())
    with pytest.raises(LimitExceeded, match="not written: \\['B'\\]"):
        gen.write_script(BURST)
    assert not any(e.startswith("script") for e in dev(gen).log)


def test_script_syntax_error_is_input_error(gen):
    gen.write_waveform("A", sine())
    with pytest.raises(ScriptSyntaxError):
        gen.write_script("script s\n  generate A\n")


def test_initiate_sets_script_and_starts(gen):
    loaded(gen).initiate("burst")
    d = dev(gen)
    assert d.script_to_generate == "burst" and d.generating
    assert gen.is_running() and gen.playing() == "A"


def test_initiate_unknown_script(gen):
    with pytest.raises(LimitExceeded, match="a written script"):
        gen.initiate("nope")


def test_trigger_switches_at_end_of_current_record(gen, clock):
    loaded(gen).initiate()
    rec_s = N / FS
    clock.advance(3.4 * rec_s)  # inside the 4th pass of A
    gen.send_script_trigger(0)
    assert dev(gen).triggers_sent == ["ScriptTrigger0"]
    assert gen.playing() == "A"  # the current record of A still finishes
    clock.advance(0.55 * rec_s)  # 3.95 records: still A
    assert gen.playing() == "A"
    clock.advance(0.1 * rec_s)  # 4.05 records: B has started at the boundary
    assert gen.playing() == "B"
    clock.advance(100 * rec_s)
    assert gen.playing() == "B"
    gen.send_script_trigger(0)
    clock.advance(1.0 * rec_s)
    assert gen.playing() == "A"  # repeat forever: back to A


def test_two_triggers_in_one_record_latch_once(gen, clock):
    loaded(gen).initiate()
    clock.advance(0.2 * N / FS)
    gen.send_script_trigger(0)
    clock.advance(0.2 * N / FS)
    gen.send_script_trigger(0)
    clock.advance(1.0 * N / FS)
    assert gen.playing() == "B"  # one latch: B, not back to A


def test_trigger_rules(gen):
    loaded(gen)
    with pytest.raises(LimitExceeded, match="only while generating"):
        gen.send_script_trigger(0)
    gen.initiate()
    with pytest.raises(LimitExceeded):
        gen.send_script_trigger(4)


def test_cannot_rewrite_the_playing_waveform_but_can_the_other(gen, clock):
    loaded(gen).initiate()
    before = list(dev(gen).log)
    with pytest.raises(LimitExceeded, match="being output now"):
        gen.write_waveform("A", sine(amp=0.2))
    assert dev(gen).log == before
    gen.write_waveform("B", sine(amp=0.3))  # burst switching: load the next one while A plays
    np.testing.assert_allclose(dev(gen).waveforms["B"], sine(amp=0.3))


def test_no_resize_delete_script_or_configure_while_generating(gen):
    loaded(gen).initiate()
    before = list(dev(gen).log)
    with pytest.raises(LimitExceeded, match="abort"):
        gen.write_waveform("B", sine(2 * N))
    with pytest.raises(LimitExceeded, match="abort"):
        gen.delete_waveform("B")
    with pytest.raises(LimitExceeded, match="abort"):
        gen.write_script(BURST)
    with pytest.raises(LimitExceeded, match="abort"):
        gen.configure(FS, 0.1)
    with pytest.raises(LimitExceeded, match="abort"):
        gen.initiate()
    assert dev(gen).log == before


def test_abort_then_delete(gen):
    loaded(gen).initiate()
    gen.abort()
    assert not gen.is_running() and gen.playing() is None
    gen.delete_waveform("B")
    assert gen.waveform_names() == ["A"]
    with pytest.raises(LimitExceeded, match="deleted"):
        gen.initiate("burst")
    with pytest.raises(LimitExceeded, match="a written waveform"):
        gen.delete_waveform("B")


def test_finite_script_ends(gen, clock):
    gen.write_waveform("A", sine())
    gen.write_script("script once\n  repeat 3\n    generate A\n  end repeat\nend script\n")
    gen.initiate()
    clock.advance(2.5 * N / FS)
    assert gen.is_running() and gen.playing() == "A"
    clock.advance(1.0 * N / FS)
    assert not gen.is_running() and gen.playing() is None


def test_close_twice_and_use_after_close(gen):
    loaded(gen).initiate()
    d = dev(gen)
    gen.close()
    assert d.log[-2:] == ["abort", "close"] and not d.open  # stopped, then closed
    gen.close()  # harmless: the fake (like nifgen) would fail on a closed handle
    for call in (lambda: gen.playing(), lambda: gen.write_waveform("A", sine()),
                 lambda: gen.configure(FS, 1.0), lambda: gen.initiate(), lambda: gen.abort(),
                 lambda: gen.memory_samples(), lambda: gen.send_script_trigger(0),
                 lambda: gen.is_running(), lambda: gen.waveform_names()):
        with pytest.raises(NotConnected):
            call()


def test_driver_errors_become_instrument_errors(gen, monkeypatch):
    def boom(*a, **k):
        raise fake_nifgen.DriverError(-1074118000, "Hardware fault\nsecond line")

    monkeypatch.setattr(fake_nifgen._SessionBase, "write_script", boom)
    gen.write_waveform("A", sine())
    with pytest.raises(InstrumentError, match="NI-FGEN write script failed: -1074118000: Hardware fault second line"):
        gen.write_script("script s\n  generate A\nend script\n")


def test_exact_call_sequence_of_a_burst_switching_session(clock):
    """Protocol-level: the calls NI-FGEN receives, in order (the order the driver needs:
    SCRIPT mode before waveforms and scripts, script_to_generate before initiate)."""
    g = NiFgen("PXI1Slot2", driver_module=fake_nifgen, clock=clock)
    g.configure(FS, 0.025)
    g.write_waveform("A", sine())
    g.write_waveform("B", sine())
    g.write_script(BURST)
    g.initiate()
    clock.advance(2 * N / FS)
    g.send_script_trigger(0)
    clock.advance(1 * N / FS)
    g.write_waveform("A", sine(amp=0.2))  # A finished its record; B plays
    log = list(dev(g).log)
    g.close()
    assert log == [
        "set output_mode SCRIPT",
        *[f"set ScriptTrigger{i}.script_trigger_type SOFTWARE_EDGE" for i in range(4)],
        f"set arb_sample_rate {FS}", "set arb_gain 0.025",
        f"allocate A {N}", f"write A {N}@0", f"allocate B {N}", f"write B {N}@0",
        "script ['burst']", "set script_to_generate burst", "initiate",
        "trigger ScriptTrigger0", "seek A 0", f"write A {N}@0",
    ]


def test_drive_module_burst_script_cycles_on_hardware_backend(gen, clock):
    """The drive module's burst script text goes to the card unchanged and the host-side
    bookkeeping follows its three-buffer cycle."""
    from afm_lab.drive import burst_script

    for name in ("A", "B", "C"):
        gen.write_waveform(name, sine())
    text = burst_script(["A", "B", "C"])
    gen.write_script(text)
    assert dev(gen).scripts == {"main": ["A", "B", "C"]}
    gen.initiate("main")
    seen = [gen.playing()]
    for _ in range(4):
        clock.advance(0.5 * N / FS)
        gen.send_script_trigger(0)
        clock.advance(1.0 * N / FS)
        seen.append(gen.playing())
    assert seen == ["A", "B", "C", "A", "B"]
