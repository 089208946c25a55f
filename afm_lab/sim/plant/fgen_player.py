"""Plays an NI-FGEN script syntax tree (``afm_lab.fgen_script``) as a sample stream.

The simulated generator hands the player the parsed ``Script`` and its live table of
waveforms; the virtual AFM asks the player what is being output (``item()``), how many
samples of the same periodic drive follow for sure (``run_samples()``), and consumes
samples (``advance(n)``). Positions are in generator samples and may be fractional (the
plant skips whole drive *periods*, which need not be whole samples).

Semantics (NI-FGEN script mode, burst switching):

* statements run in order; ``generate NAME`` outputs the waveform's samples once;
* ``repeat until scriptTriggerN`` checks its trigger at the END of each full pass, so the
  current record always completes (the switch happens on a record boundary);
* a trigger is latched when sent and cleared when consumed by ``repeat until`` /
  ``wait until`` or by ``clear``;
* ``wait N`` holds the last generated sample for N sample clocks; ``wait until`` holds it
  until the trigger arrives (the wait ends at the moment the trigger is latched);
* when the script ends the output holds the last sample and ``playing()`` is None.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from afm_lab.fgen_script import ClearTrigger, Generate, Repeat, Script, Wait, WaitUntil

#: Positions closer than this (samples) to a record end count as the end (float skips).
_EPS_SAMPLES = 1e-6


@dataclass
class _Frame:
    body: tuple
    index: int
    loop: Repeat | None
    passes_left: int | None


@dataclass(frozen=True)
class PlayItem:
    """What the generator outputs now.

    ``kind``: ``"record"`` (a waveform's samples), ``"hold"`` (a wait: constant value) or
    ``"done"`` (script finished: constant value). ``samples`` is the waveform (records
    only); ``offset`` is the position inside the item in samples; ``length`` the item's
    length in samples (``inf`` for ``wait until`` and ``done``); ``value`` the held value.
    """

    kind: str
    name: str | None
    samples: np.ndarray | None
    offset: float
    length: float
    value: float

    @property
    def remaining(self) -> float:
        return self.length - self.offset


class FgenPlayer:
    """Walks one script's tree; see the module docstring for the semantics.

    ``waveforms`` is the generator's live mapping name -> normalized samples (float64);
    a record reads its waveform when it starts, so a waveform rewritten while another one
    plays is used the next time it is generated.
    """

    def __init__(self, script: Script, waveforms: Mapping[str, np.ndarray]) -> None:
        self.script = script
        self._waveforms = waveforms
        self._frames: list[_Frame] = [_Frame(script.body, 0, None, None)]
        self._latched: set[int] = set()
        self._offset = 0.0
        self._last_value = 0.0
        self._current = None  # the statement being output (Generate/Wait/WaitUntil) or None
        self._samples: np.ndarray | None = None
        self._settle()

    # ------------------------------------------------------------------ control flow
    def _settle(self) -> None:
        """Run control statements until one that outputs samples (or the end)."""
        self._offset = 0.0
        while True:
            top = self._frames[-1]
            if top.index >= len(top.body):
                loop = top.loop
                if loop is None:
                    self._current = None
                    self._samples = None
                    return
                if loop.forever:
                    top.index = 0
                    continue
                if loop.count is not None:
                    top.passes_left -= 1
                    if top.passes_left > 0:
                        top.index = 0
                        continue
                elif loop.until_trigger in self._latched:
                    self._latched.discard(loop.until_trigger)
                else:
                    top.index = 0
                    continue
                self._frames.pop()
                self._frames[-1].index += 1
                continue
            stmt = top.body[top.index]
            if isinstance(stmt, Repeat):
                self._frames.append(_Frame(stmt.body, 0, stmt, stmt.count))
                continue
            if isinstance(stmt, ClearTrigger):
                self._latched.discard(stmt.trigger)
                top.index += 1
                continue
            if isinstance(stmt, WaitUntil):
                if stmt.trigger in self._latched:
                    self._latched.discard(stmt.trigger)
                    top.index += 1
                    continue
                self._current = stmt
                self._samples = None
                return
            if isinstance(stmt, Wait):
                self._current = stmt
                self._samples = None
                return
            if isinstance(stmt, Generate):
                self._current = stmt
                self._samples = self._waveforms[stmt.waveform]
                return
            raise TypeError(f"unknown script statement {stmt!r}")

    def _finish_item(self) -> None:
        if self._samples is not None and len(self._samples):
            self._last_value = float(self._samples[-1])
        self._frames[-1].index += 1
        self._settle()

    # ------------------------------------------------------------------ queries
    def item(self) -> PlayItem:
        """The item being output now."""
        cur = self._current
        if cur is None:
            return PlayItem("done", None, None, self._offset, math.inf, self._last_value)
        if isinstance(cur, Generate):
            n = float(len(self._samples))
            return PlayItem("record", cur.waveform, self._samples, self._offset, n, self._last_value)
        length = float(cur.samples) if isinstance(cur, Wait) else math.inf
        return PlayItem("hold", None, None, self._offset, length, self._last_value)

    def playing(self) -> str | None:
        """Name of the waveform being output (None during a wait or after the end)."""
        return self._current.waveform if isinstance(self._current, Generate) else None

    def repeats_ahead(self) -> float:
        """Whole records of the current waveform guaranteed to follow the current one
        back to back (``inf`` while an unlatched ``repeat until`` or a ``repeat forever``
        holds a lone ``generate``). 0 for anything else."""
        if not isinstance(self._current, Generate):
            return 0.0
        top = self._frames[-1]
        loop = top.loop
        if loop is None or len(top.body) != 1:
            return 0.0
        if loop.forever:
            return math.inf
        if loop.count is not None:
            return float(top.passes_left - 1)
        return 0.0 if loop.until_trigger in self._latched else math.inf

    def run_samples(self) -> float:
        """Samples from now during which the output is the current item continued (for a
        record: the same waveform repeated); the plant may skip periods inside them."""
        it = self.item()
        if it.kind != "record":
            return it.remaining
        return it.remaining + it.length * self.repeats_ahead()

    def peek_next_value(self) -> float:
        """First sample value after the current run (for interpolation across a switch)."""
        twin = copy.copy(self)
        twin._frames = [copy.copy(f) for f in self._frames]
        twin._latched = set(self._latched)
        it = twin.item()
        if it.kind == "record":
            twin._skip_whole_records(math.inf)
            twin._finish_item()
        elif it.kind == "hold" and math.isfinite(it.length):
            twin._finish_item()
        else:
            return it.value
        nxt = twin.item()
        if nxt.kind == "record" and len(nxt.samples):
            return float(nxt.samples[0])
        return nxt.value

    def position_key(self) -> tuple:
        """Where the player is in its script, record offsets aside: equal keys give equal
        ``playing()`` and ``queued()`` (a cheap test before computing ``queued`` again)."""
        return (id(self._current), tuple((f.index, f.passes_left) for f in self._frames), frozenset(self._latched))

    def queued(self) -> str | None:
        """The waveform output after the current run ends: at the next script trigger
        for a record held by ``repeat until``, else when the run ends by itself (None
        when the script ends or waits for a trigger first)."""
        if not isinstance(self._current, Generate):
            return None
        twin = copy.copy(self)
        twin._frames = [copy.copy(f) for f in self._frames]
        twin._latched = set(self._latched)
        loop = twin._frames[-1].loop
        if loop is not None and loop.until_trigger is not None:
            twin._latched.add(loop.until_trigger)
        if loop is not None and loop.forever:
            return self._current.waveform
        twin._skip_whole_records(math.inf)
        twin._finish_item()
        for _ in range(8):  # finite holds between records
            it = twin.item()
            if it.kind == "record":
                return it.name
            if it.kind == "done" or not math.isfinite(it.length):
                return None
            twin._finish_item()
        return None

    # ------------------------------------------------------------------ events
    def latch(self, trigger: int) -> None:
        """A software script trigger arrives now."""
        self._latched.add(int(trigger))
        cur = self._current
        if isinstance(cur, WaitUntil) and cur.trigger == trigger:
            self._latched.discard(trigger)
            self._frames[-1].index += 1
            self._settle()

    def latched(self) -> set[int]:
        """Triggers sent and not yet consumed."""
        return set(self._latched)

    def _skip_whole_records(self, max_records: float) -> float:
        """At the start of a record, skip up to ``max_records`` whole repeated records
        (never the last guaranteed one, so control flow still runs at its end)."""
        ahead = self.repeats_ahead()
        m = min(max_records, ahead)
        if not m > 0 or not math.isfinite(m):
            return 0.0
        m = float(math.floor(m))
        top = self._frames[-1]
        if top.loop is not None and top.loop.count is not None:
            top.passes_left -= int(m)
        return m

    def advance(self, n_samples: float) -> None:
        """Consume ``n_samples`` (may be fractional) of output."""
        n = float(n_samples)
        while n > 0:
            it = self.item()
            if not math.isfinite(it.length):
                self._offset += n
                return
            rem = it.length - self._offset
            if n < rem - _EPS_SAMPLES:
                self._offset += n
                return
            n -= rem
            if it.kind == "record" and n >= it.length - _EPS_SAMPLES:
                # Whole repeated records in O(1): keep the last one for control flow.
                whole = math.floor((n + _EPS_SAMPLES) / it.length)
                skipped = self._skip_whole_records(whole)
                n -= skipped * it.length
            self._finish_item()
            if n < _EPS_SAMPLES:
                n = 0.0
