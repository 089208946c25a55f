"""The SCPI command tree and the base of the simulated instruments.

Commands are registered with SCPI spec strings such as ``[SOURce{1}]:FUNCtion:ARBitrary``:
upper-case letters are the short form (either the short or the long form is accepted,
case-insensitively, nothing in between), ``[...]`` marks an optional node and ``{1,2}``
the numeric suffixes a node accepts (no suffix = the first one). A header that matches no
command is -113; one that matches except for its suffix is -114.

``ScpiInstrument.execute(message)`` runs one program message unit by unit and returns
the response bytes (units' answers joined by ``;``, a newline at the end), or ``b""``.
Every error goes to the error queue of the session that sent the message (each
client connection of the server has its own, so one client's garbage never shows in
another's ``SYST:ERR?``; ``execute`` without a queue uses the instrument's own,
``default_errors``); a query that fails answers nothing (SCPI); after a command error
(-1xx) the rest of the message is skipped, after an execution error (-2xx) the next
unit still runs. A header without a leading colon
after ``;`` is first tried relative to the previous command's path (SCPI compound
headers), then from the root.

Handlers run under ``lock`` (one command at a time per instrument, whichever client sent
it); a handler that waits for the plant releases it with ``unlocked()``.
"""

from __future__ import annotations

import contextlib
import math
import re
import threading
from dataclasses import dataclass
from typing import Callable

from afm_lab import __version__
from afm_lab.sim.emulators.errors import ErrorQueue, ScpiError
from afm_lab.sim.emulators.parser import Param, Unit, parse_units

_NODE = re.compile(r"^([A-Z]+)([a-z]*)(?:\{([0-9,]+)\})?$")


@dataclass(frozen=True)
class _Node:
    short: str
    long: str
    optional: bool
    suffixes: tuple[int, ...]  # empty: no suffix allowed

    def match(self, token: str) -> tuple[bool, int | None, bool]:
        """(name matches, suffix value or None, suffix allowed)."""
        m = re.match(r"^([A-Z_]+?)([0-9]*)$", token)
        if not m:
            return False, None, False
        name, digits = m.group(1), m.group(2)
        if not self.suffixes and digits:
            # A name that itself ends in digits is not used by these instruments.
            return name in (self.short, self.long), None, False
        if name not in (self.short, self.long):
            return False, None, False
        if not digits:
            return True, self.suffixes[0] if self.suffixes else None, True
        value = int(digits)
        return True, value, value in self.suffixes


def _parse_spec(spec: str) -> tuple[_Node, ...]:
    nodes = []
    for part in spec.replace("[:", ":[").strip(":").split(":"):
        optional = part.startswith("[") and part.endswith("]")
        part = part.strip("[]")
        m = _NODE.match(part)
        if not m:
            raise ValueError(f"bad command spec node {part!r} in {spec!r}")
        short = m.group(1)
        long = (m.group(1) + m.group(2)).upper()
        suffixes = tuple(int(x) for x in m.group(3).split(",")) if m.group(3) else ()
        nodes.append(_Node(short, long, optional, suffixes))
    return tuple(nodes)


@dataclass
class _Command:
    spec: str
    nodes: tuple[_Node, ...]
    set_handler: Callable | None
    query_handler: Callable | None


class CommandTree:
    """Registry of commands by spec; ``resolve`` finds the command for typed mnemonics."""

    def __init__(self) -> None:
        self._commands: list[_Command] = []
        self._common: dict[str, _Command] = {}

    def add(self, spec: str, set_handler: Callable | None = None, query_handler: Callable | None = None) -> None:
        """Register a command; handlers are called as ``handler(args: Args)``."""
        if spec.startswith("*"):
            self._common[spec[1:].upper()] = _Command(spec, (), set_handler, query_handler)
            return
        self._commands.append(_Command(spec, _parse_spec(spec), set_handler, query_handler))

    @staticmethod
    def _match(nodes: tuple[_Node, ...], tokens: list[str]):
        """Suffix values per node, or "suffix" (names match, a suffix is out of range),
        or None."""
        result = None

        def walk(ni: int, ti: int, suffixes: list):
            nonlocal result
            if ni == len(nodes):
                if ti == len(tokens):
                    return list(suffixes)
                return None
            node = nodes[ni]
            if ti < len(tokens):
                ok, value, allowed = node.match(tokens[ti])
                if ok:
                    if not allowed:
                        result = "suffix"
                    else:
                        found = walk(ni + 1, ti + 1, suffixes + [value])
                        if found is not None:
                            return found
            if node.optional:
                default = node.suffixes[0] if node.suffixes else None
                return walk(ni + 1, ti, suffixes + [default])
            return None

        found = walk(0, 0, [])
        return found if found is not None else result

    def resolve(self, unit: Unit, tokens: list[str]) -> tuple[_Command, list]:
        """The command and its suffix values; ScpiError -113/-114 otherwise."""
        if unit.common:
            cmd = self._common.get(tokens[0])
            if cmd is None:
                raise ScpiError(-113, unit.header[:40])
            return cmd, []
        suffix_error = False
        for cmd in self._commands:
            found = self._match(cmd.nodes, tokens)
            if found == "suffix":
                suffix_error = True
            elif found is not None:
                return cmd, found
        raise ScpiError(-114 if suffix_error else -113, ":".join(tokens)[:40])


class Args:
    """A unit's parameters with typed accessors raising the SCPI errors."""

    def __init__(self, params: list[Param], suffixes: list, header: str) -> None:
        self.params = params
        self.suffixes = suffixes
        self.header = header

    def count(self, minimum: int, maximum: int | None = None) -> None:
        """-109 for fewer than ``minimum`` parameters, -108 for more than ``maximum``."""
        maximum = minimum if maximum is None else maximum
        if len(self.params) < minimum:
            raise ScpiError(-109, self.header)
        if len(self.params) > maximum:
            raise ScpiError(-108, self.header)

    def __len__(self) -> int:
        return len(self.params)

    def number(self, i: int, unit: str | tuple = "", special: dict | None = None) -> float:
        """Parameter ``i`` as a float; ``special`` maps character data (MIN, MAX, DEF) to
        values; a suffix of another unit class is -131, other types -104."""
        p = self.params[i]
        if p.kind == "char" and special:
            for key, value in special.items():
                if p.value in (key, key[:3]):
                    return float(value)
        if p.kind != "num":
            raise ScpiError(-104, f"{self.header}: number expected")
        units = (unit,) if isinstance(unit, str) else tuple(unit)
        if p.unit and p.unit not in units:
            raise ScpiError(-131, f"{p.unit} for {self.header}")
        return float(p.value)

    def integer(self, i: int, special: dict | None = None) -> int:
        value = self.number(i, special=special)
        if value != math.floor(value) or abs(value) > 2**53:
            raise ScpiError(-104 if abs(value) <= 2**53 else -222, f"{self.header}: whole number expected")
        return int(value)

    def boolean(self, i: int) -> bool:
        p = self.params[i]
        if p.kind == "char" and p.value in ("ON", "OFF"):
            return p.value == "ON"
        if p.kind == "num" and not p.unit:
            return round(float(p.value)) != 0
        raise ScpiError(-104 if p.kind in ("str", "block") else -224, f"{self.header}: ON|OFF|1|0")

    def choice(self, i: int, options: dict[str, str]) -> str:
        """Character data matched against ``options`` (accepted spelling -> canonical)."""
        p = self.params[i]
        if p.kind != "char":
            raise ScpiError(-104, f"{self.header}: one of {sorted(set(options.values()))}")
        if p.value not in options:
            raise ScpiError(-224, f"{self.header}: one of {sorted(set(options.values()))}")
        return options[p.value]

    def name(self, i: int) -> str:
        """Character data or a string (a waveform name)."""
        p = self.params[i]
        if p.kind not in ("char", "str"):
            raise ScpiError(-104, f"{self.header}: a name expected")
        return p.text if p.kind == "char" else str(p.value)

    def block(self, i: int) -> bytes:
        p = self.params[i]
        if p.kind != "block":
            raise ScpiError(-104, f"{self.header}: definite-length block expected")
        return p.value  # type: ignore[return-value]


def format_float(value: float) -> str:
    """Numeric response in NR3 form (``+1.000000000000000E+07``)."""
    return f"{value:+.15E}"


def definite_block(payload: bytes) -> bytes:
    """IEEE 488.2 definite-length block of ``payload``."""
    digits = str(len(payload)).encode("ascii")
    if len(digits) > 9:
        raise ScpiError(-223, "response larger than a definite block can hold")
    return b"#" + str(len(digits)).encode("ascii") + digits + payload


class ScpiInstrument:
    """Common commands and the execution loop; subclasses register their own commands in
    ``_register`` and reset their state in ``reset``."""

    manufacturer = "afm_lab"
    model = "SCPI instrument"
    serial = "SIM0"
    firmware = ""

    def __init__(self, error_queue_depth: int) -> None:
        self.error_queue_depth = int(error_queue_depth)
        self.default_errors = ErrorQueue(error_queue_depth)
        self.lock = threading.Lock()
        self.tree = CommandTree()
        #: (spec, "set"/"query"/"set/query", description) of every command, in the order
        #: registered: the source of docs/emulators.md.
        self.command_table: list[tuple[str, str, str]] = []
        self.closing = threading.Event()
        self.executed = 0  # units executed (with or without error), for tests and logs
        self._requester = threading.local()  # per thread: "is the sender gone?" callable
        add = self.add
        add("*IDN", None, lambda a: self._no_args(a) or self.idn(), "identity: maker,model,serial,firmware")
        add("*RST", lambda a: self._no_args(a) or self.reset(), None, "reset to the power-on defaults")
        add("*CLS", lambda a: self._no_args(a) or self.errors.clear(), None, "clear this session's error queue")
        add("*OPC", lambda a: self._no_args(a), lambda a: self._no_args(a) or self.wait_complete() or "1",
            "operation complete (the query waits for pending operations)")
        add("*WAI", lambda a: self._no_args(a) or self.wait_complete(), None, "wait for pending operations")
        add("*TST", None, lambda a: self._no_args(a) or "0", "self-test (0 = passed)")
        add("SYSTem:ERRor[:NEXT]", None, lambda a: self._no_args(a) or self.errors.pop(),
            "oldest error of this session's queue (0,\"No error\" when empty)")
        add("SYSTem:VERSion", None, lambda a: self._no_args(a) or "1999.0", "SCPI version")
        self._register()
        self.reset()

    def add(self, spec: str, set_handler: Callable | None = None, query_handler: Callable | None = None,
            what: str = "") -> None:
        """Register a command (see ``CommandTree.add``) and its row of ``command_table``."""
        self.tree.add(spec, set_handler, query_handler)
        forms = "/".join(f for f, h in (("set", set_handler), ("query", query_handler)) if h is not None)
        self.command_table.append((spec, forms, what))

    @property
    def errors(self) -> ErrorQueue:
        """The error queue of the session whose message runs in this thread (the
        instrument's ``default_errors`` outside a served session)."""
        queue = getattr(self._requester, "errors", None)
        return self.default_errors if queue is None else queue

    def new_error_queue(self) -> ErrorQueue:
        """An empty error queue of this instrument's depth (one per client session)."""
        return ErrorQueue(self.error_queue_depth)

    # -- to override ------------------------------------------------------------------
    def _register(self) -> None:
        """Register the instrument's commands on ``self.tree``."""

    def reset(self) -> None:
        """``*RST``: the instrument's default state."""

    def wait_complete(self) -> None:
        """Block (with ``unlocked``) until pending operations are done (``*OPC?``/``*WAI``)."""

    # -- helpers ----------------------------------------------------------------------
    @staticmethod
    def _no_args(args: Args) -> None:
        args.count(0)

    def idn(self) -> str:
        """``*IDN?``: manufacturer, model, serial number, firmware (IEEE 488.2 form)."""
        return f"{self.manufacturer},{self.model},{self.serial},{self.firmware or __version__}"

    @contextlib.contextmanager
    def unlocked(self):
        """Release ``lock`` inside the block (a handler waiting for the plant)."""
        self.lock.release()
        try:
            yield
        finally:
            self.lock.acquire()

    # -- execution --------------------------------------------------------------------
    def push_error(self, code: int, detail: str = "") -> None:
        self.errors.push(ScpiError(code, detail))

    def requester_gone(self) -> bool:
        """True when the client whose message is running has disconnected (waiting
        handlers give up then)."""
        check = getattr(self._requester, "gone", None)
        return bool(check()) if check is not None else False

    def execute(self, message: bytes, gone=None, errors: ErrorQueue | None = None) -> bytes:
        """Run one program message; the response line (or ``b""``). ``gone()`` (optional)
        tells whether the sender has disconnected, so a long wait can stop early;
        ``errors`` is the sender's error queue (None: ``default_errors``)."""
        self._requester.gone = gone
        self._requester.errors = errors
        responses: list[bytes] = []
        path: list[str] = []
        units = parse_units(message)
        while True:
            try:
                unit = next(units)
            except StopIteration:
                break
            except ScpiError as err:
                self.errors.push(err)
                break
            self.executed += 1
            try:
                answer = self._run_unit(unit, path)
            except ScpiError as err:
                self.errors.push(err)
                if -199 <= err.code <= -100:
                    break  # a command error discards the rest of the message (IEEE 488.2)
                continue
            except Exception as exc:  # noqa: BLE001 - a bug must not take the instrument down
                self.errors.push(ScpiError(-200, f"internal: {type(exc).__name__}: {exc}"[:200]))
                continue
            if answer is not None:
                responses.append(answer if isinstance(answer, bytes) else str(answer).encode("ascii"))
        if not responses:
            return b""
        return b";".join(responses) + b"\n"

    def _run_unit(self, unit: Unit, path: list[str]):
        cmd = suffixes = None
        if not unit.common and not unit.absolute and path:
            try:
                cmd, suffixes = self.tree.resolve(unit, path + unit.mnemonics)
                tokens = path + unit.mnemonics
            except ScpiError:
                cmd = None
        if cmd is None:
            tokens = unit.mnemonics
            cmd, suffixes = self.tree.resolve(unit, tokens)
        if not unit.common:
            path[:] = tokens[:-1]
        handler = cmd.query_handler if unit.query else cmd.set_handler
        if handler is None:
            raise ScpiError(-113, unit.header[:40] + (" has no query form" if unit.query else " is query only"))
        args = Args(unit.params, suffixes, unit.header[:40])
        with self.lock:
            if self.closing.is_set():
                raise ScpiError(-200, "instrument shutting down")
            answer = handler(args)
        return answer if unit.query else None
