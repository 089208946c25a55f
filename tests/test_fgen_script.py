"""Parser, validator, nesting rules, line-numbered errors and round trip of fgen_script."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from afm_lab.errors import InputError
from afm_lab.fgen_script import (
    ClearTrigger,
    Generate,
    Repeat,
    Script,
    ScriptSyntaxError,
    Wait,
    WaitUntil,
    format_script,
    parse_script,
    parse_scripts,
    waveform_names,
)

BURST = """script main
  repeat forever
    repeat until scriptTrigger0
      generate wfmA
    end repeat
    repeat until scriptTrigger0
      generate wfmB
    end repeat
  end repeat
end script
"""


def test_burst_script_tree():
    script = parse_script(BURST)
    assert script.name == "main" and script.line == 1
    (outer,) = script.body
    assert isinstance(outer, Repeat) and outer.forever and outer.line == 2
    first, second = outer.body
    assert first.until_trigger == 0 and first.count is None and first.line == 3
    assert first.body == (Generate("wfmA", 4),)
    assert first.body[0].line == 4
    assert second.body[0].waveform == "wfmB" and second.line == 6
    assert waveform_names(script) == {"wfmA", "wfmB"}


def test_every_statement_kind_and_case_insensitive_keywords():
    text = """SCRIPT s1
    Clear ScriptTrigger1
    REPEAT 3
        Generate Sine_1
        WAIT 128
    End Repeat
    wait UNTIL scripttrigger2
    repeat until SCRIPTTRIGGER3
        generate sine_2
    END REPEAT
    END SCRIPT"""
    script = parse_script(text)
    assert script.body[0] == ClearTrigger(1, 2)
    rep = script.body[1]
    assert rep.count == 3 and rep.until_trigger is None and not rep.forever
    assert rep.body == (Generate("Sine_1", 0), Wait(128, 0))
    assert script.body[2] == WaitUntil(2, 0) and script.body[2].line == 7
    assert script.body[3].until_trigger == 3
    # Waveform names keep their spelling.
    assert waveform_names(script) == {"Sine_1", "sine_2"}


def test_several_scripts_and_parse_script_wants_exactly_one():
    text = BURST + "\nscript other\n  generate wfmC\nend script\n"
    scripts = parse_scripts(text)
    assert [s.name for s in scripts] == ["main", "other"]
    assert scripts[1].line == 12
    with pytest.raises(ScriptSyntaxError) as info:
        parse_script(text)
    assert info.value.line == 12 and "exactly one script" in str(info.value)


@pytest.mark.parametrize(
    "text, line, expected",
    [
        ("", 1, "at least one 'script NAME"),
        ("generate x", 1, "'script NAME' before any statement"),
        ("script a\n  generate x\n", 2, "'end script' (opened on line 1)"),
        ("script a\nrepeat 2\ngenerate x\nend script", 4, "'end repeat' (opened on line 2)"),
        ("script a\nrepeat 2\ngenerate x\nend repeat\nend repeat\nend script", 5, "'end script' (opened on line 1)"),
        ("script a\nscript b\ngenerate x\nend script\nend script", 2, "scripts do not nest"),
        ("script a\nrepeat 2\nscript b\n", 3, "'end repeat'"),
        ("script a\nend script", 2, "at least one statement inside the script"),
        ("script a\nrepeat forever\nend repeat\nend script", 3, "at least one statement inside the repeat"),
        ("script a\nrepeat forever\nclear scriptTrigger0\nend repeat\nend script", 4, "'generate' or 'wait'"),
        ("script a\nrepeat until scriptTrigger0\nclear scriptTrigger1\nend repeat\nend script", 4, "'generate' or 'wait'"),
        ("script a\nrepeat forever\ngenerate x\nend repeat\ngenerate y\nend script", 5, "never run"),
        ("script a\nrepeat forever\ngenerate x\nend repeat\nrepeat 2\ngenerate y\nend repeat\nend script", 5, "never run"),
        ("script a\nrepeat 0\ngenerate x\nend repeat\nend script", 2, "whole number >= 1"),
        ("script a\nrepeat -2\ngenerate x\nend repeat\nend script", 2, "whole number >= 1"),
        ("script a\nrepeat sometimes\ngenerate x\nend repeat\nend script", 2, "'forever', a count"),
        ("script a\nrepeat\ngenerate x\nend repeat\nend script", 2, "'forever', a count"),
        ("script a\nrepeat until\ngenerate x\nend repeat\nend script", 2, "'scriptTriggerN' after 'repeat until'"),
        ("script a\nrepeat until scriptTrigger4\ngenerate x\nend repeat\nend script", 2, "scriptTrigger0..scriptTrigger3"),
        ("script a\nrepeat until trigger0\ngenerate x\nend repeat\nend script", 2, "'scriptTriggerN'"),
        ("script a\ngenerate\nend script", 2, "a waveform name"),
        ("script a\ngenerate 9lives\nend script", 2, "a waveform name"),
        ("script a\ngenerate repeat\nend script", 2, "a waveform name"),
        ("script a\ngenerate x marker0 (0)\nend script", 2, "end of line after 'generate NAME'"),
        ("script a\nwait\nend script", 2, "a sample count"),
        ("script a\nwait 0\nend script", 2, "wait length"),
        ("script a\nwait until\nend script", 2, "'scriptTriggerN' after 'wait until'"),
        ("script a\nclear\nend script", 2, "'scriptTriggerN' after 'clear'"),
        ("script a\njump x\nend script", 2, "a statement (repeat, generate"),
        ("script\ngenerate x\nend script", 1, "a script name"),
        ("script a b\ngenerate x\nend script", 1, "end of line after 'script NAME'"),
        ("script a\ngenerate x\nend script\nscript A\ngenerate y\nend script", 4, "already used on line 1"),
        ("script a\ngenerate x\nend\n", 3, "'end script'"),
    ],
)
def test_refusals_name_line_and_expectation(text, line, expected):
    with pytest.raises(ScriptSyntaxError) as info:
        parse_scripts(text)
    err = info.value
    assert isinstance(err, InputError)
    assert err.line == line
    assert expected in err.expected or expected in str(err)
    message = str(err)
    assert message.startswith(f"line {line}: expected ")
    assert "\n" not in message


def test_round_trip_of_canonical_text_is_exact():
    assert format_script(parse_script(BURST)) == BURST


def test_round_trip_normalizes_case_and_spacing():
    messy = "Script  main\n\n REPEAT   forever\n\tGENERATE  w\n END repeat\nend SCRIPT\n"
    canon = format_script(parse_script(messy))
    assert canon == "script main\n  repeat forever\n    generate w\n  end repeat\nend script\n"
    assert parse_script(canon) == parse_script(messy)


# --- property: any tree the builder makes formats to text that parses back equal -------

_names = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True).filter(
    lambda s: s.lower() not in {"script", "end", "repeat", "forever", "until", "generate", "wait", "clear"}
)
_simple = st.one_of(
    st.builds(Generate, _names, st.just(0)),
    st.builds(Wait, st.integers(1, 10**6), st.just(0)),
    st.builds(WaitUntil, st.integers(0, 3), st.just(0)),
    st.builds(ClearTrigger, st.integers(0, 3), st.just(0)),
)


def _repeat(children):
    # Every generated loop body starts with a generate so endless loops take time.
    body = st.lists(children, min_size=0, max_size=3).map(lambda b: (Generate("w", 0), *b))
    counted = st.builds(lambda b, n: Repeat(b, 0, count=n), body, st.integers(1, 1000))
    until = st.builds(lambda b, t: Repeat(b, 0, until_trigger=t), body, st.integers(0, 3))
    return st.one_of(counted, until)


_stmt = st.recursive(_simple, _repeat, max_leaves=12)


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(name=_names, body=st.lists(_stmt, min_size=1, max_size=5), forever_tail=st.booleans())
def test_round_trip_property(name, body, forever_tail):
    if forever_tail:
        body = [*body, Repeat((Generate("tail", 0),), 0)]
    script = Script(name, tuple(body), 0)
    text = format_script(script)
    again = parse_script(text)
    assert again == script
    assert format_script(again) == text
