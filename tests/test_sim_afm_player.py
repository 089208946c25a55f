"""FGEN script player: NI-FGEN semantics on the syntax tree of afm_lab.fgen_script."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_lab.fgen_script import parse_script
from afm_lab.sim.plant.fgen_player import FgenPlayer

N = 16


def _waves():
    return {
        "A": np.full(N, 0.5),
        "B": np.linspace(-1.0, 1.0, N),
        "C": np.full(2 * N, -0.25),
    }


def _player(text: str) -> FgenPlayer:
    return FgenPlayer(parse_script(text), _waves())


def _sequence(player: FgenPlayer, n_items: int) -> list:
    """(kind, name, length) of the next n items, consuming them."""
    out = []
    for _ in range(n_items):
        it = player.item()
        out.append((it.kind, it.name, it.length))
        if not math.isfinite(it.length):
            break
        player.advance(it.remaining)
    return out


def test_generate_in_order_then_done_holding_last_sample():
    p = _player("script s\ngenerate A\ngenerate B\nend script")
    assert p.playing() == "A"
    assert _sequence(p, 3) == [("record", "A", N), ("record", "B", N), ("done", None, math.inf)]
    assert p.item().value == 1.0  # last sample of B
    assert p.playing() is None


def test_repeat_count_plays_exact_number_of_records():
    p = _player("script s\nrepeat 3\ngenerate A\nend repeat\ngenerate B\nend script")
    assert p.run_samples() == 3 * N
    assert p.repeats_ahead() == 2
    p.advance(2.5 * N)  # O(1) path over whole records, then half of the third
    assert p.playing() == "A" and p.item().offset == pytest.approx(0.5 * N)
    p.advance(0.5 * N)
    assert p.playing() == "B"


def test_repeat_until_trigger_finishes_the_current_record():
    p = _player("script s\nrepeat until scriptTrigger0\ngenerate A\nend repeat\ngenerate B\nend script")
    assert p.run_samples() == math.inf
    p.advance(5 * N + 3)  # inside the 6th record of A
    p.latch(0)
    assert p.playing() == "A"
    assert p.run_samples() == pytest.approx(N - 3)  # the switch is at the end of this record
    p.advance(N - 4)
    assert p.playing() == "A"
    p.advance(1)
    assert p.playing() == "B"
    assert p.latched() == set()  # consumed by the loop


def test_trigger_latched_before_the_loop_is_consumed_at_its_first_pass_end():
    p = _player("script s\ngenerate C\nrepeat until scriptTrigger1\ngenerate A\nend repeat\ngenerate B\nend script")
    p.latch(1)
    assert _sequence(p, 3) == [("record", "C", 2 * N), ("record", "A", N), ("record", "B", N)]


def test_burst_script_alternates_between_waveforms_on_each_trigger():
    text = ("script main\nrepeat forever\nrepeat until scriptTrigger0\ngenerate A\nend repeat\n"
            "repeat until scriptTrigger0\ngenerate B\nend repeat\nend repeat\nend script")
    p = _player(text)
    seen = []
    for _ in range(3):
        p.advance(3 * N + 1)
        p.latch(0)
        seen.append(p.playing())
        p.advance(N)
        seen.append(p.playing())
    assert seen == ["A", "B", "B", "A", "A", "B"]


def test_wait_holds_the_last_sample_then_continues():
    p = _player("script s\ngenerate B\nwait 40\ngenerate A\nend script")
    p.advance(N)
    it = p.item()
    assert (it.kind, it.length, it.value) == ("hold", 40.0, 1.0)
    assert p.playing() is None
    assert p.peek_next_value() == 0.5
    p.advance(40)
    assert p.playing() == "A"


def test_wait_until_ends_when_the_trigger_arrives_and_clear_forgets_one():
    p = _player("script s\ngenerate A\nclear scriptTrigger2\nwait until scriptTrigger2\ngenerate B\nend script")
    p.latch(2)  # sent while A plays, then cleared by 'clear' before the wait
    p.advance(N)
    assert p.item().kind == "hold" and p.item().length == math.inf
    p.advance(1000)
    assert p.item().kind == "hold"
    p.latch(2)
    assert p.playing() == "B"


def test_peek_does_not_change_the_player():
    p = _player("script s\nrepeat 2\ngenerate A\nend repeat\ngenerate B\nend script")
    assert p.peek_next_value() == -1.0  # first sample of B
    assert p.playing() == "A" and p.repeats_ahead() == 1


def test_rewritten_waveform_is_used_the_next_time_it_is_generated():
    waves = _waves()
    p = FgenPlayer(parse_script("script s\nrepeat forever\ngenerate A\ngenerate B\nend repeat\nend script"), waves)
    p.advance(N)  # now B plays
    waves["A"] = np.full(N, -0.75)
    p.advance(N)
    assert p.playing() == "A" and p.item().samples[0] == -0.75


def test_fractional_positions_accumulate_without_losing_records():
    p = _player("script s\nrepeat forever\ngenerate C\nend repeat\nend script")
    total = 0.0
    for step in np.full(100, 10.37):
        p.advance(step)
        total += step
    assert p.item().offset == pytest.approx(total % (2 * N), abs=1e-6)
