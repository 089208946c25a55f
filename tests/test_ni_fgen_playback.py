"""The host-side replay of an NI-FGEN script timeline (what the PXI-5421 cannot report)."""

from __future__ import annotations

from afm_lab.fgen_script import parse_script
from afm_lab.instruments.ni_fgen_playback import PlaybackLog, finished_at, playing_at

FS = 1e6  # 1 sample = 1 us, so times below read as sample counts
LEN = {"A": 100, "B": 40, "C": 16}


def at(text, t_samples, triggers=(), start_s=5.0):
    """Waveform at ``t_samples`` after a start at ``start_s``; queries are taken a quarter
    sample late so float rounding of seconds never lands them before a boundary."""
    log = PlaybackLog(start_s=start_s, sample_rate_hz=FS)
    for index, t in triggers:
        log.add_trigger(index, start_s + t / FS)
    return playing_at(parse_script(text), LEN, log, start_s + (t_samples + 0.25) / FS)


SEQ = """script s
  generate A
  wait 50
  generate B
end script"""


def test_sequence_and_wait_and_end():
    assert at(SEQ, -1) is None
    assert at(SEQ, 0) == "A" and at(SEQ, 99.5) == "A"
    assert at(SEQ, 100) is None
    assert at(SEQ, 120) is None  # waiting: output holds
    assert at(SEQ, 150) == "B" and at(SEQ, 189) == "B"
    assert at(SEQ, 190) is None
    log = PlaybackLog(start_s=0.0, sample_rate_hz=FS)
    assert not finished_at(parse_script(SEQ), LEN, log, 189e-6)
    assert finished_at(parse_script(SEQ), LEN, log, 191e-6)


FOREVER = """script s
  repeat forever
    generate A
    generate B
  end repeat
end script"""


def test_repeat_forever_is_skipped_in_constant_time():
    # 10^12 samples in: position inside the 140-sample pass decides
    n = 140 * 10**10
    assert at(FOREVER, n + 10) == "A" and at(FOREVER, n + 120) == "B"


UNTIL = """script s
  repeat until scriptTrigger1
    generate A
  end repeat
  repeat 3
    generate C
  end repeat
  wait until scriptTrigger2
  generate B
end script"""


def test_repeat_until_finishes_the_pass_then_moves_on():
    trig = [(1, 250)]  # during the 3rd pass of A (200..300)
    assert at(UNTIL, 299, trig) == "A"
    assert at(UNTIL, 300, trig) == "C" and at(UNTIL, 347, trig) == "C"
    assert at(UNTIL, 348, trig) is None  # waiting for trigger 2
    assert at(UNTIL, 5000, trig) is None
    trig2 = trig + [(2, 1000)]
    assert at(UNTIL, 1000, trig2) == "B" and at(UNTIL, 1039, trig2) == "B"
    assert at(UNTIL, 1040, trig2) is None  # script ended


def test_trigger_latched_before_the_loop_exits_after_one_pass():
    # a trigger sent while an earlier statement runs is latched for the loop
    text = """script s
  generate B
  repeat until scriptTrigger0
    generate A
  end repeat
  generate C
end script"""
    trig = [(0, 10)]  # during B
    assert at(text, 45, trig) == "A"
    assert at(text, 140, trig) == "C"  # one pass of A only


def test_clear_forgets_a_latched_trigger():
    text = """script s
  generate B
  clear scriptTrigger0
  repeat until scriptTrigger0
    generate A
  end repeat
  generate C
end script"""
    assert at(text, 1000, [(0, 10)]) == "A"  # the trigger sent during B was cleared
    assert at(text, 545, [(0, 10), (0, 450)]) == "C"  # the next one ends the loop at 540


def test_nested_loops_with_triggers_inside_repeat_forever():
    text = """script s
  repeat forever
    repeat until scriptTrigger0
      generate A
    end repeat
    repeat until scriptTrigger0
      generate B
    end repeat
  end repeat
end script"""
    trig = [(0, 150), (0, 210), (0, 950)]
    assert at(text, 199, trig) == "A"
    assert at(text, 200, trig) == "B"  # switched at the end of A's 2nd record
    assert at(text, 230, trig) == "B"  # second trigger at 210 ends the B pass 200..240
    assert at(text, 240, trig) == "A"
    assert at(text, 960, trig) == "A"  # 3rd trigger at 950: A pass 940..1040 finishes
    assert at(text, 1040, trig) == "B"
    assert at(text, 10**9 + 5, trig) == "B"
