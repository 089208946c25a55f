"""NI-FGEN script language (the subset afm_lab uses): parser, validator, syntax tree.

The same script text drives the real PXI-5421 (written with ``write_script``) and the
simulator's generator (which walks the tree returned here), so hardware and simulation
play identical sequences.

Supported statements (keywords are case-insensitive, one statement per line)::

    script NAME            ... end script
    repeat forever         ... end repeat
    repeat N               ... end repeat      (N >= 1 passes)
    repeat until scriptTriggerN ... end repeat (trigger checked at the END of each pass)
    generate NAME
    wait N                 (N >= 1 sample clocks)
    wait until scriptTriggerN
    clear scriptTriggerN

Nesting rules checked here: ``script`` blocks are top level only and never nest; every
statement sits inside a script; every ``repeat`` is closed by ``end repeat`` inside its
own script; no block is empty; a loop that can run without end (``repeat forever`` or
``repeat until``) must contain a statement that takes time (``generate`` or ``wait``);
nothing may follow a ``repeat forever`` in the same block (it would never run).

Semantics (NI-FGEN): statements run in order; ``repeat until scriptTriggerN`` finishes
each full pass of its body before checking the trigger (burst switching: the current
record always completes); a trigger is latched when sent and cleared when consumed by
``repeat until``/``wait until`` or by ``clear``.

This module sits at the bottom layer: it imports only the standard library and
``afm_lab.errors``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from afm_lab.errors import InputError

#: The script language names scriptTrigger0 .. scriptTrigger3.
SCRIPT_TRIGGER_COUNT = 4

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_TRIGGER = re.compile(r"^scripttrigger([0-9]+)$", re.IGNORECASE)
_KEYWORDS = frozenset(
    {"script", "end", "repeat", "forever", "until", "generate", "wait", "clear"}
)


class ScriptSyntaxError(InputError):
    """A script is malformed. ``line`` is 1-based; ``expected`` says what was wanted.

    ``str(err)`` is one line: ``"line 3: expected 'end repeat' ..."``.
    """

    def __init__(self, line: int, expected: str, found: str = "") -> None:
        self.line = line
        self.expected = expected
        self.found = found
        InputError.__init__(self, "script", found, expected, detail=f"line {line}")
        msg = f"line {line}: expected {expected}"
        if found:
            msg += f", found {found!r}"
        # One-line message in the contract's form (overrides InputError's wording).
        self.args = (msg,)

    def __str__(self) -> str:
        return self.args[0]


@dataclass(frozen=True)
class Generate:
    """``generate NAME``: play the named waveform once."""

    waveform: str
    line: int = field(compare=False)


@dataclass(frozen=True)
class Wait:
    """``wait N``: hold for N sample clocks."""

    samples: int
    line: int = field(compare=False)


@dataclass(frozen=True)
class WaitUntil:
    """``wait until scriptTriggerN``: hold until trigger N is (or was) sent; consumes it."""

    trigger: int
    line: int = field(compare=False)


@dataclass(frozen=True)
class ClearTrigger:
    """``clear scriptTriggerN``: forget a latched trigger N."""

    trigger: int
    line: int = field(compare=False)


@dataclass(frozen=True)
class Repeat:
    """``repeat forever`` (count and until_trigger None), ``repeat N`` or
    ``repeat until scriptTriggerN`` around ``body``."""

    body: tuple
    line: int = field(compare=False)
    count: int | None = None
    until_trigger: int | None = None

    @property
    def forever(self) -> bool:
        """True for ``repeat forever``."""
        return self.count is None and self.until_trigger is None


@dataclass(frozen=True)
class Script:
    """``script NAME ... end script``."""

    name: str
    body: tuple
    line: int = field(compare=False)


# ----------------------------------------------------------------------------- parsing


@dataclass
class _Open:
    """A block being parsed: what opened it and the statements gathered so far."""

    kind: str  # "script" or "repeat"
    line: int
    name: str = ""
    count: int | None = None
    until_trigger: int | None = None
    body: list = field(default_factory=list)


def _trigger(token: str, line: int) -> int:
    match = _TRIGGER.match(token)
    if not match:
        raise ScriptSyntaxError(line, "'scriptTriggerN' (N = 0..3)", token)
    number = int(match.group(1))
    if number >= SCRIPT_TRIGGER_COUNT:
        raise ScriptSyntaxError(
            line, f"a trigger scriptTrigger0..scriptTrigger{SCRIPT_TRIGGER_COUNT - 1}", token
        )
    return number


def _count(token: str, line: int, what: str) -> int:
    if not token.isdigit() or int(token) < 1:
        raise ScriptSyntaxError(line, f"{what} as a whole number >= 1", token)
    return int(token)


def _name(token: str, line: int, what: str) -> str:
    if not _IDENT.match(token) or token.lower() in _KEYWORDS:
        raise ScriptSyntaxError(
            line, f"{what} (an identifier: letter or _, then letters, digits, _)", token
        )
    return token


def _no_more(tokens: list[str], used: int, line: int, statement: str) -> None:
    if len(tokens) > used:
        raise ScriptSyntaxError(line, f"end of line after {statement!r}", " ".join(tokens[used:]))


def _takes_time(body) -> bool:
    """True if running ``body`` once consumes sample clocks (generate or wait somewhere)."""
    for stmt in body:
        if isinstance(stmt, (Generate, Wait, WaitUntil)):
            return True
        if isinstance(stmt, Repeat) and _takes_time(stmt.body):
            return True
    return False


def _append(block: _Open, stmt, line: int) -> None:
    """Add ``stmt`` to ``block``, refusing anything after a ``repeat forever``."""
    if block.body and isinstance(block.body[-1], Repeat) and block.body[-1].forever:
        closer = "'end script'" if block.kind == "script" else "'end repeat'"
        raise ScriptSyntaxError(
            line,
            f"{closer} after the 'repeat forever' of line {block.body[-1].line} "
            "(statements after it never run)",
            _describe(stmt),
        )
    block.body.append(stmt)


def _describe(stmt) -> str:
    if isinstance(stmt, Repeat):
        return "repeat"
    return _format_stmt(stmt)


def parse_scripts(text: str) -> list[Script]:
    """Parse every ``script NAME ... end script`` block in ``text``.

    Raises ScriptSyntaxError (an InputError) with the 1-based line number and what was
    expected. Script names must be unique.
    """
    scripts: list[Script] = []
    stack: list[_Open] = []
    seen: dict[str, int] = {}
    last_line = 0
    for line_no, raw in enumerate(text.splitlines(), start=1):
        last_line = line_no
        tokens = raw.split()
        if not tokens:
            continue
        head = tokens[0].lower()
        if head == "script":
            if stack:
                closer = "'end repeat'" if stack[-1].kind == "repeat" else "'end script'"
                raise ScriptSyntaxError(
                    line_no,
                    f"{closer} (block opened on line {stack[-1].line}; scripts do not nest)",
                    raw.strip(),
                )
            if len(tokens) < 2:
                raise ScriptSyntaxError(line_no, "a script name after 'script'", raw.strip())
            name = _name(tokens[1], line_no, "a script name")
            _no_more(tokens, 2, line_no, "script NAME")
            if name.lower() in seen:
                raise ScriptSyntaxError(
                    line_no,
                    f"a new script name ({name!r} already used on line {seen[name.lower()]})",
                    name,
                )
            seen[name.lower()] = line_no
            stack.append(_Open("script", line_no, name=name))
            continue
        if not stack:
            raise ScriptSyntaxError(line_no, "'script NAME' before any statement", raw.strip())
        if head == "end":
            what = tokens[1].lower() if len(tokens) > 1 else ""
            block = stack[-1]
            if what != block.kind:
                raise ScriptSyntaxError(
                    line_no, f"'end {block.kind}' (opened on line {block.line})", raw.strip()
                )
            _no_more(tokens, 2, line_no, f"end {block.kind}")
            if not block.body:
                raise ScriptSyntaxError(
                    line_no, f"at least one statement inside the {block.kind} of line {block.line}",
                    raw.strip(),
                )
            stack.pop()
            if block.kind == "script":
                scripts.append(Script(block.name, tuple(block.body), block.line))
                continue
            rep = Repeat(tuple(block.body), block.line, block.count, block.until_trigger)
            if rep.count is None and not _takes_time(rep.body):
                raise ScriptSyntaxError(
                    line_no,
                    f"a 'generate' or 'wait' inside the endless repeat of line {block.line}",
                    raw.strip(),
                )
            _append(stack[-1], rep, block.line)
            continue
        if head == "repeat":
            if len(tokens) < 2:
                raise ScriptSyntaxError(
                    line_no, "'forever', a count or 'until scriptTriggerN' after 'repeat'", raw.strip()
                )
            arg = tokens[1].lower()
            block = _Open("repeat", line_no)
            if arg == "forever":
                _no_more(tokens, 2, line_no, "repeat forever")
            elif arg == "until":
                if len(tokens) < 3:
                    raise ScriptSyntaxError(line_no, "'scriptTriggerN' after 'repeat until'", raw.strip())
                block.until_trigger = _trigger(tokens[2], line_no)
                _no_more(tokens, 3, line_no, "repeat until scriptTriggerN")
            elif arg.isdigit() or arg.lstrip("-").isdigit():
                block.count = _count(tokens[1], line_no, "a repeat count")
                _no_more(tokens, 2, line_no, "repeat N")
            else:
                raise ScriptSyntaxError(
                    line_no, "'forever', a count or 'until scriptTriggerN' after 'repeat'", tokens[1]
                )
            # Refuse a block after 'repeat forever' now, with this line's number.
            parent = stack[-1]
            if parent.body and isinstance(parent.body[-1], Repeat) and parent.body[-1].forever:
                _append(parent, Repeat((), line_no), line_no)
            stack.append(block)
            continue
        if head == "generate":
            if len(tokens) < 2:
                raise ScriptSyntaxError(line_no, "a waveform name after 'generate'", raw.strip())
            stmt = Generate(_name(tokens[1], line_no, "a waveform name"), line_no)
            _no_more(tokens, 2, line_no, "generate NAME")
        elif head == "wait":
            if len(tokens) < 2:
                raise ScriptSyntaxError(
                    line_no, "a sample count or 'until scriptTriggerN' after 'wait'", raw.strip()
                )
            if tokens[1].lower() == "until":
                if len(tokens) < 3:
                    raise ScriptSyntaxError(line_no, "'scriptTriggerN' after 'wait until'", raw.strip())
                stmt = WaitUntil(_trigger(tokens[2], line_no), line_no)
                _no_more(tokens, 3, line_no, "wait until scriptTriggerN")
            else:
                stmt = Wait(_count(tokens[1], line_no, "a wait length in sample clocks"), line_no)
                _no_more(tokens, 2, line_no, "wait N")
        elif head == "clear":
            if len(tokens) < 2:
                raise ScriptSyntaxError(line_no, "'scriptTriggerN' after 'clear'", raw.strip())
            stmt = ClearTrigger(_trigger(tokens[1], line_no), line_no)
            _no_more(tokens, 2, line_no, "clear scriptTriggerN")
        else:
            raise ScriptSyntaxError(
                line_no,
                "a statement (repeat, generate, wait, clear, end repeat, end script)",
                tokens[0],
            )
        _append(stack[-1], stmt, line_no)
    if stack:
        block = stack[-1]
        raise ScriptSyntaxError(
            max(last_line, 1), f"'end {block.kind}' (opened on line {block.line}) before the end of the text"
        )
    if not scripts:
        raise ScriptSyntaxError(max(last_line, 1), "at least one 'script NAME ... end script'")
    return scripts


def parse_script(text: str) -> Script:
    """Parse text that holds exactly one script; raises ScriptSyntaxError otherwise."""
    scripts = parse_scripts(text)
    if len(scripts) != 1:
        raise ScriptSyntaxError(
            scripts[1].line, f"exactly one script (found {len(scripts)})", f"script {scripts[1].name}"
        )
    return scripts[0]


def waveform_names(script: Script) -> set[str]:
    """Every waveform name the script generates (anywhere in its tree)."""
    names: set[str] = set()

    def walk(body) -> None:
        for stmt in body:
            if isinstance(stmt, Generate):
                names.add(stmt.waveform)
            elif isinstance(stmt, Repeat):
                walk(stmt.body)

    walk(script.body)
    return names


# -------------------------------------------------------------------------- formatting


def _format_stmt(stmt) -> str:
    if isinstance(stmt, Generate):
        return f"generate {stmt.waveform}"
    if isinstance(stmt, Wait):
        return f"wait {stmt.samples}"
    if isinstance(stmt, WaitUntil):
        return f"wait until scriptTrigger{stmt.trigger}"
    if isinstance(stmt, ClearTrigger):
        return f"clear scriptTrigger{stmt.trigger}"
    if isinstance(stmt, Repeat):
        if stmt.count is not None:
            return f"repeat {stmt.count}"
        if stmt.until_trigger is not None:
            return f"repeat until scriptTrigger{stmt.until_trigger}"
        return "repeat forever"
    raise TypeError(f"not a script statement: {stmt!r}")


def format_script(script: Script) -> str:
    """Canonical text of ``script`` (two-space indents, lower-case keywords); parsing it
    gives back an equal tree."""
    lines = [f"script {script.name}"]

    def emit(body, depth: int) -> None:
        pad = "  " * depth
        for stmt in body:
            lines.append(pad + _format_stmt(stmt))
            if isinstance(stmt, Repeat):
                emit(stmt.body, depth + 1)
                lines.append(pad + "end repeat")

    emit(script.body, 1)
    lines.append("end script")
    return "\n".join(lines) + "\n"
