"""SCPI error numbers and the instrument's error queue (``SYST:ERR?``).

The numbers and texts are the standard SCPI-1999 ones (command errors -1xx, execution
errors -2xx, device-specific -3xx, query errors -4xx). The queue is first in, first out
with a fixed depth; when it is full, the last entry is replaced by -350 "Queue overflow"
and further errors are dropped until a read makes room (SCPI-1999 vol. 2, 21.8).
"""

from __future__ import annotations

import threading
from collections import deque

#: SCPI error numbers used by the simulated instruments -> standard message.
MESSAGES = {
    0: "No error",
    -100: "Command error",
    -101: "Invalid character",
    -102: "Syntax error",
    -103: "Invalid separator",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -112: "Program mnemonic too long",
    -113: "Undefined header",
    -114: "Header suffix out of range",
    -120: "Numeric data error",
    -131: "Invalid suffix",
    -141: "Invalid character data",
    -150: "String data error",
    -151: "Invalid string data",
    -160: "Block data error",
    -161: "Invalid block data",
    -200: "Execution error",
    -221: "Settings conflict",
    -222: "Data out of range",
    -223: "Too much data",
    -224: "Illegal parameter value",
    -350: "Queue overflow",
    -363: "Input buffer overrun",
    -410: "Query INTERRUPTED",
}


class ScpiError(Exception):
    """An error a command handler reports: SCPI ``code`` and an optional ``detail``
    appended to the standard message (``-222,"Data out of range;SRAT 1e12"``)."""

    def __init__(self, code: int, detail: str = "") -> None:
        if code not in MESSAGES:
            raise ValueError(f"unknown SCPI error number {code}")
        self.code = int(code)
        self.detail = detail
        super().__init__(self.entry())

    def entry(self) -> str:
        """The text ``SYST:ERR?`` answers for this error (quotes removed from the detail)."""
        text = MESSAGES[self.code]
        if self.detail:
            text += ";" + self.detail.replace('"', "'")
        return f'{self.code},"{text}"'


class ErrorQueue:
    """Thread-safe FIFO of error entries with SCPI overflow behaviour: at most ``depth``
    entries; an error arriving at a full queue replaces the newest entry by -350."""

    def __init__(self, depth: int) -> None:
        if depth < 2:
            raise ValueError("error queue depth must be >= 2")
        self.depth = int(depth)
        self._q: deque[str] = deque()
        self._lock = threading.Lock()

    def push(self, err: ScpiError) -> None:
        """Add an error (see the class docstring for a full queue)."""
        with self._lock:
            if len(self._q) < self.depth:
                self._q.append(err.entry())
            else:
                self._q[-1] = ScpiError(-350).entry()

    def pop(self) -> str:
        """Oldest entry, or ``0,"No error"`` when empty."""
        with self._lock:
            return self._q.popleft() if self._q else '0,"No error"'

    def clear(self) -> None:
        with self._lock:
            self._q.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._q)

    def codes(self) -> list[int]:
        """Numbers of the queued errors, oldest first (for tests and logs)."""
        with self._lock:
            return [int(e.split(",", 1)[0]) for e in self._q]
