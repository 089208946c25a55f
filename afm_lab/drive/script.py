"""NI-FGEN script text for burst switching between drive records (thesis section 3.3.3.1).

Each waveform plays record after record until a script trigger; the generator finishes
the current record, then plays the next waveform, and so on round the list forever.
While one waveform plays, another can be rewritten (double buffering).
"""

from __future__ import annotations

from typing import Iterable

from afm_lab.errors import InputError
from afm_lab.fgen_script import (
    SCRIPT_TRIGGER_COUNT,
    Generate,
    Repeat,
    Script,
    format_script,
    parse_script,
    waveform_names as script_waveform_names,
)


def burst_script(waveform_names: Iterable[str], trigger: int = 0, script_name: str = "main") -> str:
    """Script text: ``repeat forever`` around one ``repeat until scriptTrigger<trigger>`` /
    ``generate NAME`` block per waveform, in order. One name gives a plain
    ``repeat forever / generate``. The text is parsed back and checked with
    ``afm_lab.fgen_script`` before it is returned; raises InputError (ScriptSyntaxError
    for bad names)."""
    names = list(waveform_names)
    if not names:
        raise InputError("waveform_names", names, "at least one waveform name")
    if isinstance(trigger, bool) or not isinstance(trigger, int) or not 0 <= trigger < SCRIPT_TRIGGER_COUNT:
        raise InputError("trigger", trigger, f"a script trigger 0..{SCRIPT_TRIGGER_COUNT - 1}")
    if len(set(n.lower() for n in names)) != len(names):
        raise InputError("waveform_names", names, "each name once (names are case-insensitive on the card)")
    body: tuple[Generate | Repeat, ...]
    if len(names) == 1:
        body = (Generate(names[0], 0),)
    else:
        body = tuple(Repeat((Generate(n, 0),), 0, until_trigger=trigger) for n in names)
    text = format_script(Script(script_name, (Repeat(body, 0),), 0))
    parsed = parse_script(text)  # validates names and structure
    if script_waveform_names(parsed) != set(names):
        raise InputError("waveform_names", names, "valid waveform identifiers")
    return text
